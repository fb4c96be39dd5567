"""Datasets: a folder of fused synthetic patients (USD) and a manifest naming the splits.

Layout of a dataset folder::

    dataset.json          the manifest (written last, atomically: no manifest, no dataset)
    patient_000.usdc      one patient each: tree, lumen mesh, task regions
    ...

The manifest (``format: "endonav-dataset/1"``) holds the dataset seed, per patient its file,
seed, SHA-256 checksum and a summary (arch type, bovine, fusion scale, centerline length, mesh
volume), and the paper's two splits (MISSION.md, "The simulated patient"):

* ``Train10-Test0``: 10 patients, trained and tested on (targets differ, chosen by devicesim);
* ``Train30-Test10``: those 10 plus 20 more for training, and 10 unseen patients for testing.

For ``N != 40`` the split sizes scale with ``N`` (at least one patient each). Which patients go
where is a permutation drawn from the dataset seed. Patient seeds come from
``numpy.random.SeedSequence(seed)``, so the same seed gives the same patients, bit for bit.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import os
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .tree import TreeError

FORMAT = "endonav-dataset/1"
MANIFEST = "dataset.json"
PAPER_PATIENTS = 40


class DatasetError(TreeError):
    """A dataset folder or manifest is missing, malformed or fails its checksums."""


def sha256_file(path: Path) -> str:
    """Hex SHA-256 of a file's bytes (streamed)."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def patient_seeds(seed: int, n: int) -> list[int]:
    """Independent per-patient seeds derived from the dataset seed."""
    return [int(s) for s in np.random.SeedSequence(seed).generate_state(n, dtype=np.uint32)]


def split_sizes(n: int) -> dict[str, int]:
    """Patients in Train10, Train30 and Test10 for a dataset of ``n`` (10/30/10 at n = 40)."""
    if n < 2:
        raise DatasetError(f"a dataset needs at least 2 patients (to train and unseen), got {n}")
    test = max(1, round(n * 10 / PAPER_PATIENTS))
    train30 = n - test
    train10 = max(1, min(train30, round(n * 10 / PAPER_PATIENTS)))
    return {"train10": train10, "train30": train30, "test10": test}


def make_splits(seed: int, ids: list[str]) -> dict[str, dict[str, list[str]]]:
    sizes = split_sizes(len(ids))
    perm = [ids[i] for i in np.random.default_rng(seed).permutation(len(ids))]
    train30 = perm[: sizes["train30"]]
    train10 = train30[: sizes["train10"]]
    test10 = perm[sizes["train30"]:]
    return {"Train10-Test0": {"train": sorted(train10), "test": sorted(train10)},
            "Train30-Test10": {"train": sorted(train30), "test": sorted(test10)}}


def _build_one(args: tuple[int, int, Path, int, float]) -> dict:
    """Build, mesh and write one patient (runs in a worker process)."""
    index, pseed, out, segments, max_edge = args
    from .mesh import lumen_mesh
    from .regions import task_regions
    from .synth import synth_patient
    from .usd import write_patient

    t0 = time.perf_counter()
    tree, report = synth_patient(pseed)
    regions = task_regions(tree)
    mesh = lumen_mesh(tree, segments_per_circle=segments, max_edge_mm=max_edge)
    name = f"patient_{index:03d}"
    path = out / f"{name}.usdc"
    tmp = out / f".{name}.tmp.usdc"
    write_patient(tmp, tree, mesh=mesh, regions=regions)
    os.replace(tmp, path)
    meta = tree.metadata
    return {"id": name, "file": path.name, "seed": pseed, "sha256": sha256_file(path),
            "arch_type": meta.get("arch_type"), "bovine": meta.get("bovine"),
            "fusion_scale": getattr(report, "scale", None), "branches": len(tree.branches),
            "centerline_mm": round(tree.total_length, 3),
            "mesh_volume_mm3": round(float(mesh.volume), 3), "tasks": list(regions),
            "seconds": round(time.perf_counter() - t0, 3)}


def check_output(out: Path, patients: int, overwrite: bool) -> None:
    """Refuse impossible sizes and folders that already hold something (before any work)."""
    if patients < 2:
        raise DatasetError(f"{out}: a dataset needs at least 2 patients, got {patients}")
    if out.exists() and not out.is_dir():
        raise DatasetError(f"{out}: exists and is not a folder")
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise DatasetError(f"{out}: folder is not empty (pass overwrite=True / --overwrite to "
                           "replace its dataset)")


def build_dataset(out: str | Path, patients: int = PAPER_PATIENTS, seed: int = 0,
                  workers: int | None = None, segments_per_circle: int = 16,
                  max_edge_mm: float = 4.0, overwrite: bool = False,
                  progress: Callable[[int, int], None] | None = None) -> dict:
    """Build ``patients`` fused synthetic patients into ``out`` and write the manifest.

    ``workers`` processes build patients in parallel (default: every core). An existing
    dataset or a non-empty folder is an error unless ``overwrite=True``. ``progress(done,
    total)`` is called as patients finish. Returns the manifest.
    """
    out = Path(out)
    check_output(out, patients, overwrite)
    out.mkdir(parents=True, exist_ok=True)
    if overwrite:
        for f in out.glob("patient_*.usdc"):
            f.unlink()
        (out / MANIFEST).unlink(missing_ok=True)
    seeds = patient_seeds(seed, patients)
    jobs = [(i, s, out, segments_per_circle, max_edge_mm) for i, s in enumerate(seeds)]
    workers = max(1, min(workers or os.cpu_count() or 1, patients))
    t0 = time.perf_counter()
    rows: list[dict] = []
    if workers == 1:
        for j in jobs:
            rows.append(_build_one(j))
            if progress:
                progress(len(rows), patients)
    else:
        ctx = mp.get_context("fork" if os.name == "posix" else "spawn")
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
            for row in pool.map(_build_one, jobs):
                rows.append(row)
                if progress:
                    progress(len(rows), patients)
    ids = [r["id"] for r in rows]
    manifest = {"format": FORMAT, "seed": seed, "patients": rows,
                "splits": make_splits(seed, ids),
                "build": {"seconds": round(time.perf_counter() - t0, 2), "workers": workers,
                          "segments_per_circle": segments_per_circle, "max_edge_mm": max_edge_mm}}
    tmp = out / f".{MANIFEST}.tmp"
    tmp.write_text(json.dumps(manifest, indent=1))
    os.replace(tmp, out / MANIFEST)
    return manifest


@dataclass(frozen=True)
class Dataset:
    """An opened dataset folder: its manifest, splits and patients."""

    root: Path
    manifest: dict

    @classmethod
    def open(cls, root: str | Path) -> Dataset:
        root = Path(root)
        f = root / MANIFEST
        if not f.is_file():
            raise DatasetError(f"{root}: no {MANIFEST} (not a dataset, or its build did not "
                               "finish)")
        try:
            m = json.loads(f.read_text())
        except json.JSONDecodeError as e:
            raise DatasetError(f"{f}: not valid JSON ({e})") from None
        if not isinstance(m, dict) or m.get("format") != FORMAT:
            raise DatasetError(f"{f}: format is {m.get('format') if isinstance(m, dict) else m!r}, "
                               f"expected {FORMAT!r}")
        for key in ("patients", "splits"):
            if key not in m:
                raise DatasetError(f"{f}: missing {key!r}")
        return cls(root, m)

    @property
    def ids(self) -> list[str]:
        return [p["id"] for p in self.manifest["patients"]]

    def split(self, name: str, part: str) -> list[str]:
        """Patient ids of ``part`` ("train" or "test") of split ``name`` (e.g. "Train30-Test10")."""
        splits = self.manifest["splits"]
        if name not in splits or part not in splits[name]:
            raise DatasetError(f"{self.root}: no split {name!r}/{part!r}; splits are "
                               f"{ {k: list(v) for k, v in splits.items()} }")
        return list(splits[name][part])

    def path(self, pid: str) -> Path:
        for p in self.manifest["patients"]:
            if p["id"] == pid:
                return self.root / p["file"]
        raise DatasetError(f"{self.root}: no patient {pid!r}")

    def verify(self, pid: str) -> Path:
        """The patient's file, after checking it against the manifest's checksum."""
        path = self.path(pid)
        want = next(p["sha256"] for p in self.manifest["patients"] if p["id"] == pid)
        if not path.is_file():
            raise DatasetError(f"{path}: listed in the manifest but missing")
        if sha256_file(path) != want:
            raise DatasetError(f"{path}: checksum does not match the manifest (file changed or "
                               "corrupted)")
        return path

    def load(self, pid: str):
        """Read patient ``pid`` (verified) as :class:`~endonav.vessel_builder.usd.Patient`."""
        from .usd import read_patient

        return read_patient(self.verify(pid))
