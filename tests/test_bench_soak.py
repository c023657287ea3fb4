"""The soak benchmark's measurements and its report (not a long run: see the README)."""

import os

import numpy as np

from voxcol.bench import soak


def test_probes_see_what_they_measure(tmp_path):
    before = soak.open_handles()
    with open(tmp_path / "f", "w"):
        assert soak.open_handles() == before + 1
    assert soak.open_handles() == before
    rss = soak.rss_mib()
    block = np.ones(64 * 2**20 // 8)  # 64 MiB, touched
    # Measured +64.0 MiB; 48 leaves room for pages the allocator had already mapped.
    assert soak.rss_mib() - rss > 48
    del block


def test_short_soak_reports_and_is_inconclusive(device):
    lines = []
    result = soak.soak(frames=20, every=10, device=device, out=lines.append)
    assert [s.frame for s in result.samples] == [1, 10, 20]
    assert result.status == "completed" and result.frames == 20
    # 20 frames never fill the USD writer's 16 MiB buffer: no verdict on memory.
    assert not result.autosaved_by_mid and not result.flat
    assert lines[-1].startswith("verdict: INCONCLUSIVE")
    # The CSV has a header and 20 rows; the USD holds 21 samples of two meshes.
    assert result.csv_bytes > 20 * 100 and result.usd_bytes > 21 * 1000
    assert all(s.handles == result.samples[0].handles for s in result.samples)
    folder = lines[0].rsplit(" output in ", 1)[1]
    assert folder and not os.path.exists(folder)  # the run's files are gone with it
