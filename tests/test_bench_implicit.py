"""The implicit benchmark's pieces run and measure what they say (not their timings)."""

import numpy as np
import pytest

from voxcol.bench import implicit as bench_implicit


def test_force_error_is_relative_to_each_frame_over_5_percent_of_the_peak():
    ref = {"rows": [{"force_z_N": f} for f in (0.0, 0.01, 1.0, 2.0)]}
    other = {"rows": [{"force_z_N": f} for f in (5.0, 0.5, 1.1, 1.9)]}
    assert bench_implicit.force_error(ref, other) == pytest.approx(0.1)  # frames 0, 1 are below 5 % of 2 N


@pytest.mark.slow
def test_press_fill_and_quasi_static_runs_report_their_measures():
    press = bench_implicit.press_run("implicit", 3, frames=2)
    assert press["substeps"] == 3 and len(press["rows"]) == 2 and press["real_time_factor"] > 0
    assert all(r["converged"] for r in press["rows"])
    for r in press["rows"]:  # the scene's path: 0.5 mm in the first 0.1 s, exactly
        assert r["depth_m"] == pytest.approx(0.005 * r["time_s"], rel=1e-12)
    fill = bench_implicit.fill_run("implicit", 10, frames=1)
    row = fill["rows"][0]
    # Measured 2.2e-6 short of the target; CG stops at a 1e-3 relative residual, so
    # another device's solve may land anywhere within about that.
    assert row["volume_m3"] == pytest.approx(row["target_m3"], rel=1e-3)
    qs = bench_implicit.quasi_static_run("cylinder_press", frames=1)
    assert qs["load_steps"] == 1 and np.isfinite(qs["final_residual_N"]) and qs["wall_s"] > 0


def test_bench_implicit_command_passes_the_reference_cache(monkeypatch):
    """``voxcol bench implicit --cache FILE`` (the README's way to reuse the explicit
    press reference) reaches the bench; without it none is used."""
    from voxcol import cli
    from voxcol.bench import implicit as bench_implicit

    seen = []
    monkeypatch.setattr(bench_implicit, "run", lambda **kw: seen.append(kw))
    assert cli.main(["bench", "implicit", "--cache", "docs/bench/press_explicit_line_rule.json", "--no-fill"]) == 0
    assert cli.main(["bench", "implicit", "--frames", "4"]) == 0
    assert seen[0]["cache"] == "docs/bench/press_explicit_line_rule.json" and seen[0]["fill"] is False
    assert seen[1]["cache"] is None and seen[1]["frames"] == 4
