"""Compile devicesim's Warp kernels for a GPU architecture on a machine without a GPU.

    python tools/dev.py run python tools/precompile_cuda.py --cache .cache/warp-cuda \
        [--arch 90] [--modules rod_kernels contact_kernels env pathlength rod_parallel]

Warp compiles CUDA modules with NVRTC on first use; on a fresh GPU machine that costs device
time (the H100 took 73 s for ``rod_kernels`` alone, sixth session). NVRTC also runs without a
driver, so the development machine can build the same binaries ahead of time
(``warp.compile_aot_module``) into a kernel cache laid out as Warp's own: carry that folder to
the GPU machine and point ``WARP_CACHE_PATH`` at it, and the modules load "(cached)". The
module hashes depend only on the source, Warp's version and the module options, so the cache
matches as long as the code and Warp (1.19.0 here and in the staged bundle) do. sm_90 is the
H100 and the H200. Prints a table of compile times and writes nothing outside ``--cache``.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import time

MODULES = ("rod_kernels", "contact_kernels", "env", "pathlength", "rod_parallel")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", required=True, help="kernel cache folder to fill")
    ap.add_argument("--arch", type=int, nargs="+", default=[90])
    ap.add_argument("--modules", nargs="+", default=list(MODULES), choices=MODULES)
    args = ap.parse_args(argv)
    os.makedirs(args.cache, exist_ok=True)
    import warp as wp

    wp.config.kernel_cache_dir = os.path.abspath(args.cache)
    wp.config.quiet = True
    wp.init()
    archs = wp.get_cuda_supported_archs()
    if not archs:
        print("precompile_cuda: this Warp build has no NVRTC", file=sys.stderr)
        return 1
    bad = sorted(set(args.arch) - set(archs))
    if bad:
        print(f"precompile_cuda: NVRTC cannot build {bad}; it supports {archs}",
              file=sys.stderr)
        return 1
    print("| module | arch | seconds | file |\n|---|---|---|---|")
    for name in args.modules:
        mod = importlib.import_module(f"endonav.devicesim.{name}")
        t0 = time.perf_counter()
        paths = wp.compile_aot_module(mod, arch=args.arch)
        dt = time.perf_counter() - t0
        for arch, path in zip(args.arch, paths, strict=True):
            print(f"| {name} | sm_{arch} | {dt:.1f} | {os.path.relpath(path, args.cache)} |",
                  flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
