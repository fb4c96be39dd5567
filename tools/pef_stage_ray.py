"""Carry Ray to the GPU machine, which has no Ray and cannot download: a slim Ray (no Java jars,
no dashboard web client, no rllib/data/serve/llm/tune/train/air: ~139 MB unpacked, 29 MB as
tar.xz) plus the one dependency the GPU image lacks (jsonschema and its three helpers), split in
two pieces so that each fits beside one of the warp pieces under the 64 MiB carry limit.

Here (needs pip and the wheel index; writes the ignored folder .whl-pef/):
    python3 tools/pef_stage_ray.py pack --ray 2.61.0
GPU run 1 (with .device/part1):   python3 tools/pef_stage_ray.py keep          (piece a -> /tmp)
GPU run 2 (with .device/part2):   python3 tools/pef_stage_ray.py install       (-> /tmp/pef-ray)
    then put /tmp/pef-ray on PYTHONPATH (Ray's workers inherit the driver's environment).
"""

from __future__ import annotations

import argparse
import hashlib
import io
import lzma
import shutil
import subprocess
import sys
import tarfile
import tempfile
import zipfile
from pathlib import Path

STAGE = Path(".whl-pef")
KEEP = Path("/tmp/pef-stage")
SITE = Path("/tmp/pef-ray")
DROP = ["jars", "dashboard/client", "rllib", "data", "serve", "llm", "tune", "train", "air"]
DEPS = ["jsonschema==4.26.0", "referencing==0.37.0", "rpds-py==2026.9.1",
        "jsonschema-specifications==2025.9.1"]
PLATFORMS = ["manylinux2014_x86_64", "manylinux_2_17_x86_64", "manylinux_2_28_x86_64"]
PIECE_A = 14_000_000  # bytes of the first piece (beside warp's 45 MB part1)


def _download(spec: list[str], dest: Path) -> None:
    cmd = [sys.executable, "-m", "pip", "download", "-q", "--no-deps", "--only-binary=:all:",
           "--python-version", "3.12", "--implementation", "cp", "-d", str(dest)]
    for p in PLATFORMS:
        cmd += ["--platform", p]
    subprocess.run(cmd + spec, check=True)


def pack(version: str) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        _download([f"ray=={version}"], tmp / "whl")
        _download(DEPS, tmp / "deps")
        whl = next((tmp / "whl").glob("ray-*.whl"))
        tree = tmp / "tree"
        with zipfile.ZipFile(whl) as z:
            z.extractall(tree)
            for info in z.infolist():  # zipfile drops the mode bits: raylet, gcs_server are +x
                mode = (info.external_attr >> 16) & 0o777
                if mode and not info.is_dir():
                    (tree / info.filename).chmod(mode)
        for d in DROP:
            shutil.rmtree(tree / "ray" / d, ignore_errors=True)
        buf = io.BytesIO()
        with tarfile.open(fileobj=buf, mode="w") as tar:
            for p in sorted(tree.iterdir()):
                tar.add(p, arcname=p.name)
            for w in sorted((tmp / "deps").glob("*.whl")):
                tar.add(w, arcname=f"deps/{w.name}")
        data = lzma.compress(buf.getvalue(), preset=6)
    shutil.rmtree(STAGE / "a", ignore_errors=True)
    shutil.rmtree(STAGE / "b", ignore_errors=True)
    (STAGE / "a").mkdir(parents=True)
    (STAGE / "b").mkdir(parents=True)
    (STAGE / "a" / "ray.1").write_bytes(data[:PIECE_A])
    (STAGE / "b" / "ray.2").write_bytes(data[PIECE_A:])
    (STAGE / "b" / "ray.sha256").write_text(hashlib.sha256(data).hexdigest() + "\n")
    (STAGE / "b" / "ray.version").write_text(version + "\n")
    print(f"ray {version} slim: {len(data) / 1e6:.1f} MB in .whl-pef/a ({PIECE_A / 1e6:.0f} MB) "
          f"and .whl-pef/b")


def keep() -> None:
    KEEP.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(STAGE / "a" / "ray.1", KEEP / "ray.1")
    print(f"ray piece 1 kept in {KEEP}")


def install() -> None:
    if (SITE / ".ok").is_file():
        print(f"ray already in {SITE}")
        return
    first = KEEP / "ray.1"
    if not first.is_file():
        sys.exit(f"pef_stage_ray: {first} missing: run `pef_stage_ray.py keep` (carrying "
                 ".whl-pef/a) first, on the same warm machine")
    data = first.read_bytes() + (STAGE / "b" / "ray.2").read_bytes()
    want = (STAGE / "b" / "ray.sha256").read_text().split()[0]
    if hashlib.sha256(data).hexdigest() != want:
        sys.exit("pef_stage_ray: checksum mismatch of the two pieces: pack again")
    SITE.mkdir(parents=True, exist_ok=True)
    with tarfile.open(fileobj=io.BytesIO(lzma.decompress(data))) as tar:
        tar.extractall(SITE, filter="data")
    wheels = sorted(str(w) for w in (SITE / "deps").glob("*.whl"))
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-index", "--no-deps",
                    "--no-compile", "--target", str(SITE), *wheels], check=True)
    (SITE / ".ok").touch()
    print(f"ray installed in {SITE}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("pack")
    p.add_argument("--ray", default="2.61.0")
    sub.add_parser("keep")
    sub.add_parser("install")
    args = ap.parse_args(argv)
    {"pack": lambda: pack(args.ray), "keep": keep, "install": install}[args.cmd]()
    return 0


if __name__ == "__main__":
    sys.exit(main())
