"""Scene files: validation names the file, the key and the problem; overrides; hashing."""

import pytest

from voxcol.scene import bundled_scenes, load_scene, parse_override
from voxcol.schema import SceneError, reference_markdown

MINIMAL = """
name = "mini"
[simulation]
frame_rate = 50.0
substeps = 50
frames = 2
[materials.soft]
youngs_modulus = 2000.0
[bodies.block]
shape = "slab"
size = [0.02, 0.02, 0.01]
spacing = 0.005
layers = [{ thickness = 0.01, material = "soft" }]
fix = ["bottom"]
"""


def write(tmp_path, text, name="scene.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_bundled_scenes_load_by_name():
    assert {"cylinder_press", "implant_inflate"} <= set(bundled_scenes())
    for name in bundled_scenes():
        scene = load_scene(name)
        assert scene.name == name and scene.description


def test_minimal_scene_defaults(tmp_path):
    scene = load_scene(write(tmp_path, MINIMAL))
    assert scene.dt == pytest.approx(1 / 2500)
    assert scene.config["simulation"]["gravity"] == (0.0, 0.0, -9.81)
    assert scene.config["bodies"]["block"]["neighbourhood"] == 26
    assert scene.output_paths()[0].name == "mini.usdc"


@pytest.mark.parametrize("edit,key,problem", [
    (("frame_rate = 50.0", "frame_rte = 50.0"), "simulation.frame_rte", 'unknown key (did you mean "frame_rate"?)'),
    (("substeps = 50", "substeps = 2.5"), "simulation.substeps", "must be an integer"),
    (("substeps = 50", "substeps = 0"), "simulation.substeps", "must be >= 1"),
    (("youngs_modulus = 2000.0", "youngs_modulus = -1.0"), "materials.soft.youngs_modulus", "must be > 0"),
    (("youngs_modulus = 2000.0", "youngs_modulus = nan"), "materials.soft.youngs_modulus", "must be finite"),
    (("spacing = 0.005", "spacing = 0.0"), "bodies.block.spacing", "must be > 0"),
    (('shape = "slab"', 'shape = "slob"'), "bodies.block.shape", 'did you mean "slab"'),
    (('material = "soft"', 'material = "sfot"'), "bodies.block.layers[0].material", "unknown material 'sfot'"),
    (('fix = ["bottom"]', 'fix = ["botom"]'), "bodies.block.fix", 'unknown vertex set'),
    (("size = [0.02, 0.02, 0.01]", "size = [0.02, 0.02]"), "bodies.block.size", "must be a list of 3 numbers"),
    (("size = [0.02, 0.02, 0.01]", ""), "bodies.block.size", "missing required key"),
    (("[simulation]", "[simulaton]"), "simulaton", 'did you mean "simulation"'),
    (("thickness = 0.01", "thickness = 0.03"), "bodies.block.layers", "thicknesses sum to"),
])
def test_bad_values_name_the_file_key_and_problem(tmp_path, edit, key, problem):
    path = write(tmp_path, MINIMAL.replace(*edit))
    with pytest.raises(SceneError) as info:
        load_scene(path)
    e = info.value
    assert e.source == str(path)
    assert e.key == key
    assert problem in e.problem
    assert str(e).startswith(f"{path}: {key}: ")


def test_invalid_toml_and_missing_file(tmp_path):
    with pytest.raises(SceneError, match="not valid TOML"):
        load_scene(write(tmp_path, "name = \n"))
    with pytest.raises(SceneError, match="file not found"):
        load_scene(tmp_path / "nope.toml")
    with pytest.raises(SceneError, match="no such scene file or bundled scene .*did you mean \"cylinder_press\""):
        load_scene("cylinder_pres")


def test_overrides_are_validated_like_the_file(tmp_path):
    path = write(tmp_path, MINIMAL)
    scene = load_scene(path, ["simulation.frames=7", "bodies.block.neighbourhood=18"])
    assert scene.simulation["frames"] == 7
    assert scene.config["bodies"]["block"]["neighbourhood"] == 18
    assert scene.content_hash != load_scene(path).content_hash
    with pytest.raises(SceneError, match="simulation.frames: must be >= 1"):
        load_scene(path, ["simulation.frames=0"])
    with pytest.raises(SceneError, match="unknown key"):
        load_scene(path, ["simulation.franes=3"])
    with pytest.raises(SceneError, match="expected KEY=VALUE"):
        load_scene(path, ["simulation.frames"])
    assert parse_override("collisions.x.eliminator=normal") == (["collisions", "x", "eliminator"], "normal")
    assert parse_override("simulation.gravity=[0, 0, 0]")[1] == [0, 0, 0]


def test_same_content_same_hash(tmp_path):
    a = load_scene(write(tmp_path, MINIMAL, "a.toml"))
    b = load_scene(write(tmp_path, MINIMAL + "\n# a comment changes nothing\n", "b.toml"))
    assert a.content_hash == b.content_hash


def test_reference_lists_every_key():
    text = reference_markdown()
    for key in ("frame_rate", "substeps", "youngs_modulus", "base_width_mm", "eliminator", "bulk_modulus", "pocket"):
        assert f"`{key}`" in text


def test_readme_carries_the_current_reference():
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    assert reference_markdown() in readme, "regenerate the README's reference: python -m voxcol.schema"


def test_readme_test_command_is_what_ci_runs():
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    command = ('python3 -m venv .venv && .venv/bin/pip install -e ".[test]" && '
               '.venv/bin/pytest -n auto --dist loadgroup --no-loadscope-reorder')
    assert command in (root / "README.md").read_text()
    assert (root / ".ci" / "run").read_text().strip().splitlines()[-1] == command


def test_readme_prose_states_the_schema_defaults():
    """The defaults the README's prose names are the schema's (it once said
    coarse_refresh = 4 while the default was 8)."""
    import re
    from pathlib import Path

    from voxcol.schema import SIMULATION

    text = " ".join((Path(__file__).resolve().parents[1] / "README.md").read_text().split())
    stated = {
        "coarse_refresh": r"`simulation\.coarse_refresh` = (\d+) frames",
        "coarse": r"aggregate of (\d+)×\d+×\d+ lattice spacings",
        "tolerance": r"`simulation\.tolerance` \(relative CG residual, default ([\de.-]+)\)",
        "max_iterations": r"`simulation\.max_iterations` \((\d+)\)",
        "equilibrium_step": r"\(`equilibrium_step`, ([\d.]+) s\)",
        "equilibrium_tolerance": r"`equilibrium_tolerance` \(([\de.-]+) N\)",
        "equilibrium_max_steps": r"`equilibrium_max_steps` \((\d+)\)",
        "equilibrium_step_tolerance": r"`equilibrium_step_tolerance` where that is set \(default ([\de.-]+) m",
    }
    for key, pattern in stated.items():
        found = re.search(pattern, text)
        assert found, f"README no longer states {key} as {pattern!r}"
        assert float(found.group(1)) == SIMULATION[key].default, (key, found.group(1), SIMULATION[key].default)


def test_a_cylinder_edge_radius_beyond_its_radius_is_refused_naming_the_body():
    scene = load_scene("cylinder_press", overrides=["bodies.indenter.edge_radius=0.011", "bodies.tissue.size=[0.03, 0.03, 0.01]",
                                                    "bodies.tissue.layers=[{thickness = 0.01, material = \"fat\"}]"])
    with pytest.raises(SceneError, match="edge_radius must not exceed the radius") as info:
        scene.build()
    assert info.value.key == "bodies.indenter"
    with pytest.raises(SceneError, match="must be >= 0"):
        load_scene("cylinder_press", overrides=["bodies.indenter.edge_radius=-0.001"])


def test_auto_preconditioner_is_the_multigrid_for_load_steps_only():
    """simulation.preconditioner = "auto" (the default): the V-cycle where quasi_static,
    the two-level method for time steps; a preconditioner named is kept either way."""
    from voxcol.scene import load_scene, resolved_preconditioner

    def resolved(*overrides):
        return resolved_preconditioner(load_scene("cylinder_press", list(overrides)).simulation)

    assert load_scene("cylinder_press").simulation["preconditioner"] == "auto"
    assert resolved() == "two_level"
    assert resolved("simulation.quasi_static=true") == "multigrid"
    assert resolved("simulation.quasi_static=true", "simulation.preconditioner=two_level") == "two_level"
    assert resolved("simulation.preconditioner=jacobi") == "jacobi"


def test_an_a_thickness_above_the_thickness_is_refused_by_key():
    """A's vertices act within at most B's thickness: a scene asking more is refused
    when it is built, naming the key and both values (no output: nothing is written
    before the build)."""
    scene = load_scene("cylinder_press", ["collisions.press.a_thickness=0.0003"])
    with pytest.raises(SceneError) as info:
        scene.build("cpu")
    assert info.value.key == "collisions.press.a_thickness"
    assert "0.0003 m exceeds the pair's thickness 0.0002 m" in info.value.problem


def test_an_unset_a_thickness_is_half_the_thickness_and_zero_is_refused_by_key():
    """A scene that leaves ``collisions.NAME.a_thickness`` out gets delta / 2 (the
    rule's default, ``surface.A_THICKNESS_FRACTION``), one that sets it gets its value
    (= thickness: one thickness both ways), and 0, a band that holds nothing, is
    refused naming the key and the value."""
    from pathlib import Path

    mini = Path(__file__).parent / "data" / "mini.toml"
    surface = ["collisions.touch.eliminator=surface", "collisions.touch.thickness=0.0004"]
    assert load_scene(mini, surface).config["collisions"]["touch"]["a_thickness"] is None
    el = load_scene(mini, surface).build("cpu").collisions["touch"].eliminator
    assert (el.thickness, el.a_thickness) == (0.0004, 0.0002)
    el = load_scene(mini, surface + ["collisions.touch.a_thickness=0.0004"]).build("cpu").collisions["touch"].eliminator
    assert (el.thickness, el.a_thickness) == (0.0004, 0.0004)
    with pytest.raises(SceneError) as info:
        load_scene(mini, surface + ["collisions.touch.a_thickness=0.0"])
    assert info.value.key == "collisions.touch.a_thickness"
    assert info.value.problem == "must be > 0, got 0.0"
