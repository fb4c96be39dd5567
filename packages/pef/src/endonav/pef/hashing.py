"""Content hashes of what determines a result: canonical JSON, then sha256.

A node's folder is named by `digest(spec)`: the same configurations, parents, hyperparameters
and seed always give the same name, and any change to them gives another."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any


def canonical_json(obj: Any) -> str:
    """JSON with sorted keys and no whitespace; floats that are whole numbers stay floats."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True,
                      allow_nan=False)


def digest(obj: Any, length: int = 16) -> str:
    """Hex sha256 of the canonical JSON of `obj`, cut to `length` characters."""
    return hashlib.sha256(canonical_json(obj).encode()).hexdigest()[:length]


def seed_from(*parts: Any) -> int:
    """A 31-bit seed from anything JSON can hold (stable across processes and machines)."""
    h = hashlib.sha256(canonical_json(list(parts)).encode()).hexdigest()
    return int(h[:8], 16) & 0x7FFFFFFF


def sha256_file(path: Path) -> str:
    """Hex SHA-256 of a file's bytes (streamed)."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()
