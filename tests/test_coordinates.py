"""Body-local coordinates: a scene far from the world origin computes what it computes
at the origin (README: coordinates).

The two fault tests go through the scene file's existing keys (body centres, wall
points), so they run unchanged on the code before local coordinates; what they read
there is recorded beside each assertion.
"""

import numpy as np
import pytest

import voxcol
from voxcol import Body, Material, lattice
from voxcol.body import reference_point, signed_volume
from voxcol.model import Model
from voxcol.scene import load_scene, scene_origin

SHIFT = 1.0  # [m] on every axis: "scanner coordinates"

EXPANDER = """
name = "lone_expander"
[simulation]
integrator = "implicit"
gravity = [0.0, 0.0, 0.0]
frames = 1
substeps = 1
[materials.silicone]
youngs_modulus = 0.3e6
density = 1100.0
[bodies.expander]   # implant_inflate's
shape = "expander"
base_width_mm = 120.0
projection_mm = 60.0
fill_volume_ml = 450.0
initial_fill_ml = 180.0
material = "silicone"
spacing = 0.004
shell_layers = 1
[drivers.fill]
type = "inflation"
body = "expander"
times = [0.0]
volumes_ml = [180.0]
bulk_modulus = 2.0e6
"""

LATTICE = """
name = "fine_lattice"
[simulation]
integrator = "implicit"
gravity = [0.0, 0.0, 0.0]
frames = 1
substeps = 1
[materials.fat]     # the bundled scenes' fat
poisson_ratio = 0.45
youngs_modulus = 3.25e3
density = 1000.0
[bodies.tissue]     # a 0.5 mm lattice, 20 x 20 x 10 cells
shape = "slab"
size = [0.01, 0.01, 0.005]
spacing = 0.0005
layers = [{ thickness = 0.005, material = "fat" }]
fix = ["bottom"]
"""


def world_at(tmp_path, text, body, shift):
    path = tmp_path / "scene.toml"
    path.write_text(text)
    return load_scene(path, overrides=[f"bodies.{body}.center=[{shift}, {shift}, {shift}]"]).build()


def fill_at_rest(world, target_over_rest=1.01):
    """(cavity volume [m^3] as the fill kernel sums it, its pressure [Pa], the float64
    volume of the stored lattice [m^3]) with the target 1 % above the rest volume."""
    e, fill = world.bodies["expander"], world.expanders["expander"]
    rest = signed_volume(e.positions.numpy().astype(np.float64), lattice.cavity_triangles(e))
    fill.schedule = voxcol.drivers.FillSchedule([0.0], [target_over_rest * rest])
    e.forces.zero_()
    fill.add_forces()
    return fill.volume, fill.pressure, rest


def test_cavity_volume_far_from_the_origin(tmp_path):
    """Fault 1 of issue 14: the fill volume summed in absolute float32 coordinates."""
    v_origin, p_origin, exact = fill_at_rest(world_at(tmp_path, EXPANDER, "expander", 0.0))
    v_far, p_far, _ = fill_at_rest(world_at(tmp_path, EXPANDER, "expander", SHIFT))
    p_exact = 2.0e6 * 0.01 / 1.01  # K (V_t - V) / V_t [Pa]
    # The reference: the float64 volume of the lattice at the origin (178.846 ml;
    # 178.864 ml since issue 15 shaped the shell by its projection), whose float32
    # positions are within 4e-9 m of the built ones. Measured at the origin, and now
    # at (1, 1, 1) m, 1.7e-7 (3.0e-6 on the new shell): float32's rounding of the sum.
    assert v_origin == pytest.approx(exact, rel=1e-5)
    # The code before local coordinates read 178.564 ml at (1, 1, 1) m (-1.6e-3) and a
    # fill pressure of 22.93 kPa instead of 19.80 kPa (+16 %).
    assert v_far == pytest.approx(exact, rel=1e-5)
    # Measured 2e-5 (the volume's rounding times V/(V_t - V) = 100) at both places.
    assert p_origin == pytest.approx(p_exact, rel=1e-3)
    assert p_far == pytest.approx(p_exact, rel=1e-3)


def unloaded_force_over_weight(world) -> float:
    """Largest net force on a free vertex of the lattice as built, over its weight."""
    b = world.bodies["tissue"]
    f = world.simulator.global_forces()
    free = b.inv_masses.numpy() > 0.0
    return float(np.max(np.linalg.norm(f[free], axis=1) / (9.81 * b.masses_np[free])))


def test_unloaded_lattice_far_from_the_origin(tmp_path):
    """Fault 2 of issue 14: rest lengths and volumes from float64 positions that the
    float32 arrays do not hold. The lattice as built must be at rest."""
    at_origin = unloaded_force_over_weight(world_at(tmp_path, LATTICE, "tissue", 0.0))
    far = unloaded_force_over_weight(world_at(tmp_path, LATTICE, "tissue", SHIFT))
    off_centre = unloaded_force_over_weight(world_at(tmp_path, LATTICE, "tissue", SHIFT + 0.06))
    # The code before local coordinates: 1.18 vertex weights at (1, 1, 1) m (5.5e-3 at
    # the origin). Local coordinates with rest lengths and volumes from the float64
    # positions: 5.5e-3 at both, but 0.089 at 6 cm from the scene's origin (1.06 m).
    # From the stored float32 values: 1.0e-3, 1.0e-3 and 1.2e-3 (the force kernels' own
    # float32 arithmetic); the bound is 4x the largest.
    assert at_origin < 5e-3
    assert far < 5e-3
    assert off_centre < 5e-3


@pytest.mark.parametrize("scene_name", ["cylinder_press", "ball_press",
                                        # its mound is 160 mm, 64 cells of 2.5 mm, across: moved by 1 m it read
                                        # 64.0000000001, and the grid's count put the lattice half a cell off
                                        # (31 294 cells against 31 218) until the count ignored that rounding
                                        pytest.param("planning_teardrop", marks=pytest.mark.slow)])
def test_translate_moves_the_world_not_the_local_coordinates(scene_name):
    """ball_press's ball is a mesh read in world coordinates (its origin comes from the
    mesh's box): moved, it must still be stored as unmoved: bit for bit for an analytic
    body, within float32 rounding of the local values for a mesh body."""
    base = load_scene(scene_name).build()
    moved = load_scene(scene_name, overrides=[f"translate=[{SHIFT}, {SHIFT}, {SHIFT}]"]).build()
    assert base.origin.tolist() == [0.0, 0.0, 0.0]
    assert moved.origin.tolist() == [SHIFT] * 3
    for name, b in base.bodies.items():
        m = moved.bodies[name]
        assert m.origin.tolist() == [SHIFT] * 3 and m.model.origin.tolist() == [SHIFT] * 3
        # The same local float32 values (the builders' float64 centres differ by the
        # float64 rounding of c + 1 - 1, far below float32's step). A mesh body's
        # builder sends its points through float32 surface queries many times over (the
        # pillow's relaxation: 8 smoothing rounds, then the guard's): a rare float32
        # rounding that the 1e-16 m difference tips one way, spread by the smoothing to
        # its neighbours, leaves ball_press's ball at most 3.7e-9 m (2 float32 steps at
        # 14 mm) off in 635 of 9528 coordinates. 4 steps of the largest local coordinate
        # allow that and no more: a float32 computation at the world scale would be 64x.
        x_m, x_b = m.positions.numpy(), b.positions.numpy()
        r_m, r_b = m.springs.rest_length.numpy(), b.springs.rest_length.numpy()
        if getattr(b, "mesh_report", None) is None:
            np.testing.assert_array_equal(x_m, x_b)
            np.testing.assert_array_equal(r_m, r_b)
        else:
            step = np.spacing(np.float32(np.abs(x_b).max()))
            assert np.abs(x_m - x_b).max() <= 4 * step
            assert np.abs(r_m - r_b).max() <= 4 * step
            # The imported surface in the same vertex order (the merge keyed vertices at 1e-9
            # of the largest coordinate: moved, 17 of the ball's 114 came out reordered, 41 mm apart).
            im_m, im_b = m.imported_surface, b.imported_surface
            assert np.array_equal(im_m.triangles, im_b.triangles)
            assert np.abs(im_m.rest - im_b.rest).max() < 1e-12  # measured 1.8e-16 m, float64 rounding of c + 1 - 1
    # The content hash sees the key only when it moves something.
    assert load_scene(scene_name, overrides=["translate=[0, 0, 0]"]).content_hash == \
        load_scene(scene_name).content_hash
    assert moved.scene.content_hash != base.scene.content_hash


def test_mesh_report_names_its_hausdorff_point_in_world_coordinates(triangle_distances):
    """The run summary's mesh line says where the Hausdorff distance is, for the user
    to find on the scan: in world coordinates, a metre out when the scene is. The
    reference: that point lies on one of the two surfaces (the lattice's outer surface,
    the imported mesh), each placed in the world by ``origin`` + its local points, and
    the other surface's distance from it is the report's Hausdorff distance."""
    ball = load_scene("ball_press", overrides=[f"translate=[{SHIFT}, {SHIFT}, {SHIFT}]"]).build().bodies["ball"]
    report, at = ball.mesh_report, np.asarray(ball.mesh_report.hausdorff_at)
    lattice_world = ball.origin + ball.rest_positions.numpy().astype(np.float64)
    imported_world = ball.origin + ball.imported_surface.rest
    off = [triangle_distances(at, lattice_world[ball.outer_surface_triangles_np]).min(),
           triangle_distances(at, imported_world[ball.imported_surface.triangles]).min()]
    # Measured: 0 from the imported mesh (one of its vertices), 0.3823 mm from the lattice
    # (1.1e-6 relative to the report's, whose queries are float32 about the box centre);
    # before this, the body-local point: 1.69 m from both.
    assert min(off) < 1e-9 and max(off) == pytest.approx(report.hausdorff, rel=1e-4)
    assert "at ({:.1f}, {:.1f}, {:.1f}) mm".format(*(round(c, 1) + 0.0 for c in at * 1e3)) in report.line()
    assert at.min() > 0.9 * SHIFT  # world, not local: a 50 mm ball about (1, 1, 1) m


def test_a_wall_is_given_in_world_coordinates():
    """The chest wall moves with the scene: its kernels get the local point."""
    world = load_scene("implant_inflate", overrides=[f"translate=[{SHIFT}, {SHIFT}, {SHIFT}]"]).build()
    wall = world.walls["chest"]
    assert wall.point.tolist() == [SHIFT] * 3
    w = wall.wall_arrays()
    assert np.asarray(w.point).tolist() == [0.0, 0.0, 0.0]


def test_reference_points():
    rng = np.random.default_rng(1)
    x = rng.uniform(-0.03, 0.05, size=(200, 3))  # a box 8 cm wide around the origin
    assert reference_point(x).tolist() == [0.0, 0.0, 0.0]
    # Moved by a multiple of its step (0.125 m), it moves by exactly that.
    assert reference_point(x + 1.0).tolist() == [1.0, 1.0, 1.0]
    assert np.all(np.abs(reference_point(x + [0.3, -2.2, 7.0]) - (x + [0.3, -2.2, 7.0]).mean(axis=0)) <= 0.125)
    assert scene_origin([[1.0, 1.0, 1.0], [1.0, 1.0, 1.013]]).tolist() == [1.0, 1.0, 1.0]
    assert scene_origin([[0.0, 0.0, 0.0], [0.0, 0.0, 0.05]]).tolist() == [0.0, 0.0, 0.0]


def hex_grid(n=2, h=0.01):
    """Vertices [m] and bit-ordered cells of an n^3 block of cubes of side h [m]."""
    ijk = np.stack(np.meshgrid(*[np.arange(n + 1)] * 3, indexing="ij"), -1).reshape(-1, 3)
    vid = np.arange(len(ijk)).reshape(n + 1, n + 1, n + 1)
    c = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), -1).reshape(-1, 3)
    corners = [vid[c[:, 0] + (b & 1), c[:, 1] + (b >> 1 & 1), c[:, 2] + (b >> 2 & 1)] for b in range(8)]
    return ijk * h, np.stack(corners, axis=1)


def test_from_hex_mesh_stores_offsets_from_its_origin():
    v, c = hex_grid()
    near = Body.from_hex_mesh(v, c, Material(), spacing=0.01, name="near")
    far = Body.from_hex_mesh(v + 1.0, c, Material(), spacing=0.01, origin=(1.0, 1.0, 1.0), name="far")
    np.testing.assert_array_equal(far.positions.numpy(), near.positions.numpy())
    np.testing.assert_array_equal(far.springs.rest_length.numpy(), near.springs.rest_length.numpy())
    assert far.origin.tolist() == [1.0, 1.0, 1.0] and near.origin.tolist() == [0.0, 0.0, 0.0]
    with pytest.raises(ValueError, match="one origin"):
        Model([near, far])


def test_usd_holds_world_coordinates(tmp_path):
    """The reader of the USD sees the user's coordinates in ``points``."""
    pytest.importorskip("pxr")
    from pxr import Usd, UsdGeom

    from voxcol.usd_writer import UsdWriter

    v, c = hex_grid()
    body = Body.from_hex_mesh(v + 1.0, c, Material(), spacing=0.01, origin=(1.0, 1.0, 1.0), name="b")
    path = tmp_path / "far.usda"
    with UsdWriter(path, [body], frame_rate=10.0) as w:
        w.write_frame(0)
    stage = Usd.Stage.Open(str(path))  # held: a prim outlives no stage
    mesh = UsdGeom.Mesh.Get(stage, "/World/b")
    points = np.asarray(mesh.GetPointsAttr().Get(0), dtype=np.float64)
    expected = 1.0 + body.positions.numpy().astype(np.float64)[body.surface_vertices_np]
    # One rounding to the file's float32 at 1 m: half an ulp, 6e-8 m.
    np.testing.assert_allclose(points, expected, rtol=0, atol=6e-8)
    assert points.min() > 0.99  # world, not local


def frame_values(result, keys):
    return {k: np.array([row[k] for row in result.metrics]) for k in keys}


# implant_inflate at test_run's coarse 6 mm lattice: what is checked, the same local
# float32 values wherever the scene sits, does not depend on the spacing, and the
# bundled 4 mm lattice cost 140 s a run for 2 frames on the loaded machine. At 6 mm the
# pocket touches by frame 2 (measured with main's expander of 21 Dec: 8 contacts,
# -3.4 mN; the scene before it touched from frame 1, 12 contacts).
COARSE_FILL = ["bodies.expander.spacing=0.006", "bodies.tissue.spacing=0.006", "collisions.pocket.radius=0.006"]


@pytest.mark.slow
@pytest.mark.parametrize("scene, frames, overrides, keys, tolerance, points_atol", [
    # tolerance: relative, per metric; points_atol [m]: the USD points (the file's float32 at 1 m: half an
    # ulp, 6e-8 m, on top of the original's)
    # 5 frames: the indenter touches in frame 3 (0.1 s) and presses 1.7 mm by frame 5.
    ("cylinder_press", 5, [],
     ["press.force_on_a_z_N", "press.force_on_a_x_N", "press.force_on_a_y_N", "press.contacts"], 1e-4, 1.2e-7),
    # 2 frames: the fill pushes from the start (180 ml targeted) and the pocket touches.
    ("implant_inflate", 2, COARSE_FILL,
     ["pocket.contacts", "pocket.force_on_a_z_N", "fill.volume_ml", "fill.pressure_Pa", "chest.force_z_N"], 1e-4, 1.2e-7),
    # 1 frame: both bodies from mesh files, the pocket in contact from the first frame. The
    # builders' float32 queries leave some local values a float32 step or two apart (see
    # test_translate_moves_the_world_not_the_local_coordinates), and CG's 1e-3 residual
    # carries that to 1.7e-4 of the pocket force (measured; the fill 1.2e-7, the contacts
    # equal), and the USD points to 4.6e-7 m. Before the grid's count ignored a shift's
    # rounding, the lattice lay half a cell off: 171 against 186 contacts, the pocket force
    # 1.3e-2 apart.
    ("planning_teardrop", 1, [],
     ["pocket.contacts", "pocket.force_on_a_z_N", "fill.volume_ml", "fill.pressure_Pa", "chest.force_z_N"], 1e-3, 1e-6),
])
def test_shifted_bundled_scene_gives_the_same_results(tmp_path, scene, frames, overrides, keys, tolerance, points_atol):
    """Issue 14, done when: the copy moved by (1, 1, 1) m gives the same reaction
    force and fill volume per frame, within 1e-4 relative."""
    from pxr import Usd, UsdGeom

    from voxcol.runner import run_scene

    base = run_scene(scene, usd=tmp_path / "base.usdc", frames=frames, overrides=overrides)
    moved = run_scene(scene, usd=tmp_path / "moved.usdc", frames=frames,
                      overrides=[*overrides, f"translate=[{SHIFT}, {SHIFT}, {SHIFT}]"])
    a, b = frame_values(base, keys), frame_values(moved, keys)
    for k in keys:
        # Relative to the run's largest value (a force is 0 before contact). Measured:
        # identical for the analytic scenes (the local float32 values are the same, so is
        # every operation); for the mesh scene see its tolerance above.
        scale = max(np.abs(a[k]).max(), 1e-30)
        assert np.abs(b[k] - a[k]).max() <= tolerance * scale, (k, a[k], b[k])
    assert a[keys[0]].any()  # a positive control: a contact to compare (a force, contacts)
    for name in base.world.bodies:
        stage_a = Usd.Stage.Open(str(tmp_path / "base.usdc"))
        stage_b = Usd.Stage.Open(str(tmp_path / "moved.usdc"))
        pa = np.asarray(UsdGeom.Mesh.Get(stage_a, f"/World/{name}").GetPointsAttr().Get(frames), dtype=np.float64)
        pb = np.asarray(UsdGeom.Mesh.Get(stage_b, f"/World/{name}").GetPointsAttr().Get(frames), dtype=np.float64)
        np.testing.assert_allclose(pb - SHIFT, pa, rtol=0, atol=points_atol)
