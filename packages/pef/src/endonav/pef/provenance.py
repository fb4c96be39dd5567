"""What produced a result: the code version (git describe and a digest of the sources) and
the device."""

from __future__ import annotations

import functools
import hashlib
import platform
import subprocess
from collections.abc import Iterable
from pathlib import Path

import torch


def source_digest(roots: Iterable[str | Path]) -> str:
    """First 12 hex digits of the SHA-256 of every ``*.py`` file under ``roots`` (their paths
    relative to their root, then their bytes, in sorted order): the same sources give the
    same digest on any machine, whatever the checkout's git state."""
    h = hashlib.sha256()
    for root in sorted(Path(r) for r in roots):
        for f in sorted(root.rglob("*.py")):
            h.update(f.relative_to(root).as_posix().encode() + b"\0")
            h.update(f.read_bytes() + b"\0")
    return h.hexdigest()[:12]


@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """`git describe --always --dirty --tags` of the checkout holding this file ("unknown"
    without one) and the digest of the installed endonav packages' sources, e.g.
    ``ff4b32b (sources 3fa2...)``. The digest identifies the code where git cannot: a copy of
    the tree on another machine (the GPU machines' copies carry a stale git base and report
    it "-dirty") or an installed wheel."""
    import endonav

    try:
        out = subprocess.run(["git", "describe", "--always", "--dirty", "--tags"],
                             cwd=Path(__file__).resolve().parent, capture_output=True, text=True,
                             timeout=10)
        described = out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        described = "unknown"
    return f"{described} (sources {source_digest(endonav.__path__)})"


def device_name(device: torch.device | str | None = None) -> str:
    device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"CPU ({platform.processor() or platform.machine()}, {torch.get_num_threads()} threads)"
