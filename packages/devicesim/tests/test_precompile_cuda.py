"""tools/precompile_cuda.py: CUDA binaries built without a GPU land where Warp's kernel cache
looks for them (``<cache>/<version>/wp_<module>_<hash>/...sm90.cubin``)."""

import runpy
import subprocess
import sys
from pathlib import Path

import pytest
import warp as wp

TOOL = Path(__file__).resolve().parents[3] / "tools" / "precompile_cuda.py"


def kernel_resources(path):
    return runpy.run_path(str(TOOL))["kernel_resources"](path)


def test_kernel_resources_names_a_file_that_is_not_a_cubin(tmp_path):
    bad = tmp_path / "x.cubin"
    bad.write_bytes(b"not an elf file at all")
    with pytest.raises(ValueError, match=r"x\.cubin: not an ELF64 file"):
        kernel_resources(str(bad))


def run(*args):
    return subprocess.run([sys.executable, str(TOOL), *args], capture_output=True, text=True,
                          timeout=300)


def test_precompile_writes_an_sm90_cubin_into_a_warp_kernel_cache(tmp_path):
    if not wp.get_cuda_supported_archs():  # this Warp build has no NVRTC: the tool says so
        res = run("--cache", str(tmp_path), "--modules", "pathlength")
        assert res.returncode == 1 and "no NVRTC" in res.stderr
        return
    res = run("--cache", str(tmp_path), "--modules", "pathlength", "--resources")
    assert res.returncode == 0, res.stderr
    cubins = list((tmp_path / wp.config.version).glob(
        "wp_endonav.devicesim.pathlength_*/wp_endonav.devicesim.pathlength_*.sm90.cubin"))
    assert len(cubins) == 1 and cubins[0].stat().st_size > 1000
    assert cubins[0].parent.name in res.stdout  # the table names what it wrote
    assert cubins[0].with_suffix("").with_suffix(".meta").exists()
    # --resources: registers and stack frame of the module's one kernel, from the cubin
    res_table = kernel_resources(str(cubins[0]))
    assert list(res_table) == [k for k in res_table if k.startswith("locate_and_measure_")]
    regs = res_table[next(iter(res_table))]["registers"]
    assert 1 <= regs <= 255 and f"| {next(iter(res_table))} | {regs} |" in res.stdout
    bad = run("--cache", str(tmp_path), "--arch", "12", "--modules", "pathlength")
    assert bad.returncode == 1 and "cannot build [12]" in bad.stderr
