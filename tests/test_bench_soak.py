"""The soak benchmark's measurements and its report (not a long run: see the README)."""

import mmap
import os

from voxcol.bench import soak


def test_probes_see_what_they_measure(tmp_path):
    before = soak.open_handles()
    with open(tmp_path / "f", "w"):
        assert soak.open_handles() == before + 1
    assert soak.open_handles() == before
    rss = soak.rss_mib()
    # 64 MiB of fresh anonymous pages, each touched: a numpy array could come from a heap
    # the allocator had kept resident after earlier tests (under xdist a worker at 928 MiB
    # showed +0.0 MiB for np.ones of 64 MiB), a new mapping cannot.
    size = 64 * 2**20
    block = mmap.mmap(-1, size)
    for offset in range(0, size, mmap.PAGESIZE):
        block[offset] = 1
    # Measured +64.0 MiB; 48 leaves room for pages the allocator had already mapped.
    assert soak.rss_mib() - rss > 48
    block.close()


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
