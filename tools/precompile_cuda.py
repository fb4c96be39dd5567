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

``--resources`` also prints each kernel's registers per thread and stack frame (bytes per
thread: local arrays and registers spilled beyond the 255 a thread may hold), read from the
cubin's ``.nv.info`` section (EIATTR_REGCOUNT, EIATTR_FRAME_SIZE): the GPU-less proxy used in
the seventh session to take the Thomas kernel's frame from 1912 to 392 bytes.
"""

from __future__ import annotations

import argparse
import importlib
import os
import struct
import sys
import time

MODULES = ("rod_kernels", "contact_kernels", "env", "pathlength", "rod_parallel")
# .nv.info attributes (EIFMT_SVAL records of (function symbol, value)) and what they count
EIATTR = {0x2F: "registers", 0x11: "frame_bytes"}


def kernel_resources(cubin: str) -> dict[str, dict[str, int]]:
    """{kernel: {"registers": r, "frame_bytes": f}} for the forward kernels of a cubin (an
    ELF64 file; the per-function attributes are records in its ``.nv.info`` section)."""
    with open(cubin, "rb") as f:
        data = f.read()
    if data[:4] != b"\x7fELF" or data[4] != 2:
        raise ValueError(f"{cubin}: not an ELF64 file")
    shoff, = struct.unpack_from("<Q", data, 0x28)
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", data, 0x3A)
    secs = [struct.unpack_from("<IIQQQQII", data, shoff + i * shentsize) for i in range(shnum)]

    def cstr(off: int) -> str:
        return data[off:data.index(b"\0", off)].decode()

    names = [cstr(secs[shstrndx][4] + s[0]) for s in secs]
    symtab = secs[names.index(".symtab")]
    strtab_off = secs[symtab[6]][4]
    symbols = [cstr(strtab_off + struct.unpack_from("<I", data, symtab[4] + 24 * k)[0])
               for k in range(symtab[5] // 24)]
    info = secs[names.index(".nv.info")]
    out: dict[str, dict[str, int]] = {}
    p, end = info[4], info[4] + info[5]
    while p < end:
        fmt, attr = data[p], data[p + 1]
        if fmt != 0x04:  # EIFMT_NVAL / BVAL / HVAL: 4 bytes in all
            p += 4
            continue
        size, = struct.unpack_from("<H", data, p + 2)
        if attr in EIATTR and size == 8:
            sym, value = struct.unpack_from("<II", data, p + 4)
            name = symbols[sym]
            if name.endswith("_cuda_kernel_forward"):
                out.setdefault(name[:-len("_cuda_kernel_forward")], {})[EIATTR[attr]] = value
        p += 4 + size
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", required=True, help="kernel cache folder to fill")
    ap.add_argument("--arch", type=int, nargs="+", default=[90])
    ap.add_argument("--modules", nargs="+", default=list(MODULES), choices=MODULES)
    ap.add_argument("--resources", action="store_true",
                    help="also print registers and stack frame per kernel")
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
    built = []
    for name in args.modules:
        mod = importlib.import_module(f"endonav.devicesim.{name}")
        t0 = time.perf_counter()
        paths = wp.compile_aot_module(mod, arch=args.arch)
        dt = time.perf_counter() - t0
        for arch, path in zip(args.arch, paths, strict=True):
            print(f"| {name} | sm_{arch} | {dt:.1f} | {os.path.relpath(path, args.cache)} |",
                  flush=True)
            built.append(path)
    if args.resources:
        print("\n| kernel | registers | stack frame (bytes) |\n|---|---|---|")
        for path in built:
            for kernel, res in sorted(kernel_resources(path).items()):
                print(f"| {kernel} | {res.get('registers', '-')} | {res.get('frame_bytes', 0)} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
