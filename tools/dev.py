#!/usr/bin/env python3
"""endonav developer entry point: sets itself up, then runs the demo, the tests or a benchmark.

Needs nothing but Python 3.11+. On first use it creates ``.venv/`` in the repository root and
installs every package under ``packages/`` (editable, with its test extras); it reinstalls only
when a ``pyproject.toml`` changes.

    python3 tools/dev.py demo          # the shipped controller in the simulator (CPU only)
    python3 tools/dev.py demo --help   # its options (--out, --patients, --planner, ...)
    python3 tools/dev.py test          # every test (CPU); extra arguments go to pytest
    python3 tools/dev.py test --slow   # also the slow learning checks
    python3 tools/dev.py run CMD ...   # run any command inside the environment
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
VENV = ROOT / ".venv"
# Dependency order: vessel_builder <- devicesim <- pef -> agents.
PACKAGES = ["vessel_builder", "devicesim", "agents", "pef"]
# The CPU build of torch that these machines keep on local disk; a looser pin can pull a
# multi-GB CUDA build. Every package's requirement is satisfiable by this version.
TORCH_PIN = "torch==2.13.0"


def _python() -> Path:
    return VENV / ("Scripts/python.exe" if os.name == "nt" else "bin/python")


def _present_packages() -> list[Path]:
    found = [ROOT / "packages" / p for p in PACKAGES]
    # A package is installed once it has both a manifest and source code.
    return [p for p in found if (p / "pyproject.toml").exists() and (p / "src").is_dir()]


def _fingerprint(pkgs: list[Path]) -> str:
    h = hashlib.sha256()
    for f in [Path(__file__), *[p / "pyproject.toml" for p in pkgs]]:
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def _needs_torch(pkgs: list[Path]) -> bool:
    return any("torch" in (p / "pyproject.toml").read_text() for p in pkgs)


def ensure_env() -> Path:
    """Create the virtual environment and install the packages if anything changed."""
    pkgs = _present_packages()
    stamp = VENV / ".endonav-installed"
    want = _fingerprint(pkgs)
    if stamp.exists() and stamp.read_text() == want and _python().exists():
        return _python()
    if not _python().exists():
        print(f"[dev] creating virtual environment in {VENV}", flush=True)
        venv.EnvBuilder(with_pip=True, clear=False).create(VENV)
    py = str(_python())
    pip = [py, "-m", "pip", "install", "--disable-pip-version-check", "-q"]
    if _needs_torch(pkgs):
        print(f"[dev] installing {TORCH_PIN}", flush=True)
        subprocess.run([*pip, TORCH_PIN], check=True)
    specs = [f"{p}[test]" for p in pkgs]
    print(f"[dev] installing {', '.join(p.name for p in pkgs)} (editable)", flush=True)
    subprocess.run([*pip, *[a for s in specs for a in ("-e", s)]], check=True)
    stamp.write_text(want)
    return _python()


def _env() -> dict[str, str]:
    env = dict(os.environ)
    # Keep Warp's kernel cache inside the checkout so CI reuses it within one run.
    env.setdefault("WARP_CACHE_PATH", str(ROOT / ".cache" / "warp"))
    env.setdefault("MPLBACKEND", "Agg")
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def main(argv: list[str]) -> int:
    if not argv or argv[0] in {"-h", "--help", "help"}:
        print(__doc__)
        return 0
    cmd, rest = argv[0], argv[1:]
    py = str(ensure_env())
    if cmd == "setup":
        return 0
    if cmd == "demo":
        # the shipped TD-MPC2 controller on three of its training patients (built here, ~5 s
        # each), one episode per patient and task in the simulator, its SR/PT/PR table and
        # an animated picture of one episode (endonav.pef.showcase); arguments go to it
        return subprocess.call([py, "-m", "endonav.pef.showcase", *rest], cwd=ROOT, env=_env())
    if cmd == "test":
        args = list(rest)
        if "--slow" in args:
            args.remove("--slow")
        else:
            args = ["-m", "not slow", *args]
        return subprocess.call([py, "-m", "pytest", *args], cwd=ROOT, env=_env())
    if cmd == "run":
        path = f"{_python().parent}{os.pathsep}{os.environ.get('PATH', '')}"
        argv = [py, *rest] if rest and rest[0].endswith(".py") else rest
        return subprocess.call(argv, cwd=ROOT, env={**_env(), "PATH": path})
    print(f"dev.py: unknown command {cmd!r}; see `python3 tools/dev.py --help`", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
