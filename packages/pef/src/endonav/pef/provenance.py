"""What produced a result: the code version (git describe) and the device."""

from __future__ import annotations

import functools
import platform
import subprocess
from pathlib import Path

import torch


@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """`git describe --always --dirty --tags` of the checkout holding this file, or "unknown"."""
    try:
        out = subprocess.run(["git", "describe", "--always", "--dirty", "--tags"],
                             cwd=Path(__file__).resolve().parent, capture_output=True, text=True,
                             timeout=10)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() or "unknown"


def device_name(device: torch.device | str | None = None) -> str:
    device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"CPU ({platform.processor() or platform.machine()}, {torch.get_num_threads()} threads)"
