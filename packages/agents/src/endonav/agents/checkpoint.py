"""Pickle-free state files: nested dicts/lists of tensors and plain values are split into a
safetensors file (every tensor) and a JSON skeleton (everything else, with tensor references).

    <path>/tensors.safetensors   flat {"a/b/0/c": tensor}
    <path>/state.json            {"format": ..., "tree": <nested structure>}

A tensor in the tree is stored as {"__tensor__": "a/b/0/c"}; dict keys are kept as strings with
their original type recorded (optimiser state dicts are keyed by int)."""

from __future__ import annotations

import json
import os
import shutil
import uuid
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

FORMAT = "endonav-state"
VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint on disk is missing, malformed or does not match the agent."""


def _flatten(obj: Any, key: str, tensors: dict[str, torch.Tensor]) -> Any:
    if isinstance(obj, torch.Tensor):
        tensors[key] = obj.detach().cpu().clone().contiguous()
        return {"__tensor__": key}
    if isinstance(obj, dict):
        items = [
            [type(k).__name__, str(k), _flatten(v, f"{key}/{k}", tensors)] for k, v in obj.items()
        ]
        return {"__dict__": items}
    if isinstance(obj, (list, tuple)):
        return {"__list__": [_flatten(v, f"{key}/{i}", tensors) for i, v in enumerate(obj)]}
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise TypeError(f"cannot store {type(obj).__name__} at {key!r} without pickling")


def _unflatten(node: Any, tensors: dict[str, torch.Tensor], path: Path) -> Any:
    if isinstance(node, dict):
        if "__tensor__" in node:
            if node["__tensor__"] not in tensors:
                raise CheckpointError(f"{path}: tensor {node['__tensor__']!r} missing")
            return tensors[node["__tensor__"]]
        if "__dict__" in node:
            kinds = {"int": int, "str": str, "float": float, "bool": lambda s: s == "True"}
            return {kinds[t](k): _unflatten(v, tensors, path) for t, k, v in node["__dict__"]}
        if "__list__" in node:
            return [_unflatten(v, tensors, path) for v in node["__list__"]]
    return node


def save_state(path: str | os.PathLike, tree: dict) -> Path:
    """Write `tree` atomically as a state directory."""
    path = Path(path)
    tensors: dict[str, torch.Tensor] = {}
    skeleton = _flatten(tree, "", tensors)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        save_file(tensors, str(tmp / "tensors.safetensors"))
        (tmp / "state.json").write_text(
            json.dumps({"format": FORMAT, "version": VERSION, "tree": skeleton})
        )
        if path.exists():
            old = path.parent / f".{path.name}.old-{uuid.uuid4().hex[:8]}"
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old)
        else:
            os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


def load_state(path: str | os.PathLike) -> dict:
    path = Path(path)
    meta, tens = path / "state.json", path / "tensors.safetensors"
    for f in (meta, tens):
        if not f.is_file():
            raise CheckpointError(f"{path}: missing {f.name}")
    try:
        doc = json.loads(meta.read_text())
    except json.JSONDecodeError as err:
        raise CheckpointError(f"{meta}: not valid JSON ({err})") from None
    if doc.get("format") != FORMAT or doc.get("version") != VERSION:
        raise CheckpointError(f"{meta}: not an {FORMAT} v{VERSION} file")
    try:
        tensors = load_file(str(tens))
    except Exception as err:
        raise CheckpointError(f"{tens}: unreadable safetensors file ({err})") from None
    return _unflatten(doc["tree"], tensors, path)
