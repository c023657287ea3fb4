"""The collision benchmark's methods agree pair for pair (its timings are not tested)."""

from voxcol.bench import collision as bench_collision


def test_uniform_points_all_methods_find_the_same_pairs(device):
    row = bench_collision.bench_size(3000, repeats=1, device=device)
    assert row["identical"] and row["pairs"] > 3000
    assert {"voxel", "hashgrid", "brute"} <= row.keys()


def test_scene_surfaces_all_methods_find_the_same_pairs(device):
    row = bench_collision.bench_scene("cylinder_press", repeats=1, device=device)
    assert row["identical"] and row["pairs"] > 100
    assert row["n_a"] < row["n_b"]  # the indenter's surface against the tissue's


def test_too_few_repeats_is_one_line_and_exit_2(capsys):
    from voxcol.cli import main

    assert main(["bench", "collision", "--repeats", "3"]) == 2  # it once ended in a ValueError traceback
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["voxcol: error: --repeats: bench collision shows the median of at least 5 runs, got 3"]
