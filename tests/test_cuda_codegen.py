"""Every Warp module of voxcol compiles for CUDA, on a machine without a GPU.

The CPU suite never runs CUDA codegen, so a kernel that only builds on the CPU (a
host-only builtin, a construct NVRTC rejects) would pass every other test and fail on
the first GPU. Warp ships NVRTC, so each module is compiled ahead of time to PTX for
sm_80 (A100) and sm_90 (H100), and the PTX must hold one entry point per kernel.

Modules are found, not listed: every submodule of ``voxcol.kernels`` and of ``voxcol``
is imported and kept if Warp registered kernels under its name. A second, independent
scan of the source text for ``@wp.kernel`` checks that none was missed.
"""

import importlib
import inspect
import pkgutil
import re

import pytest
import warp as wp

import voxcol
import voxcol.kernels

ARCHS = (80, 90)  # A100, H100


def _voxcol_modules():
    """Every importable voxcol module. ``voxcol.kernels`` is walked on its own: it is
    installed from the top-level kernels/ folder, so it need not sit under voxcol's path."""
    names = set()
    for package in (voxcol, voxcol.kernels):
        for info in pkgutil.walk_packages(package.__path__, package.__name__ + "."):
            if not info.name.endswith(".__main__"):  # importing it would run the CLI
                names.add(info.name)
    return {name: importlib.import_module(name) for name in sorted(names)}


MODULES = _voxcol_modules()
KERNEL_MODULES = [name for name in MODULES if wp.get_module(name).kernels]


def test_every_module_defining_a_kernel_is_compiled():
    # The Warp registry and the source text are two independent views: a module whose
    # kernels Warp files elsewhere (or never registers) would escape the compile test.
    in_source = {name for name, module in MODULES.items()
                 if re.search(r"^\s*@wp\.kernel\b|\bwp\.kernel\(", inspect.getsource(module), re.M)}
    assert in_source, "no module defines a kernel: the scan is broken"
    assert "voxcol.kernels.implicit" in in_source  # positive control of the scan
    assert in_source == set(KERNEL_MODULES)


@pytest.mark.parametrize("arch", ARCHS)
@pytest.mark.parametrize("name", KERNEL_MODULES)
def test_module_compiles_to_ptx(name, arch, tmp_path):
    try:
        paths = wp.compile_aot_module(name, arch=arch, module_dir=tmp_path, use_ptx=True)
    except Exception as exc:  # codegen and NVRTC failures both raise; name the culprit
        pytest.fail(f"{name} does not compile for CUDA sm_{arch}: {type(exc).__name__}: {exc}")
    (ptx,) = paths
    text = ptx.read_text(errors="replace")
    # Kernel entry points are named <key>_<hash>_cuda_kernel_forward; a kernel that
    # codegen silently dropped (a generic one without overloads) would be missing here.
    entries = set(re.findall(r"\.entry\s+(\w+?)_[0-9a-f]{8}_cuda_kernel_forward\b", text))
    assert entries == set(wp.get_module(name).kernels), f"{name} sm_{arch}: PTX entry points differ"
