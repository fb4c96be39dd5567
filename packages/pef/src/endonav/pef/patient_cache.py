"""Patients without USD: a JSON copy of the centerline trees and task regions of a vessel-builder
dataset, and an environment factory that reads it.

The navigation environment (``endonav.devicesim.env:make_env``) reads patients through
``endonav.vessel_builder.dataset.Dataset.load``, i.e. from ``.usdc`` files with ``pxr``
(usd-core) and ``trimesh``, which a machine without those packages (the GPU machine) lacks, and
the meshes make a 40-patient dataset 44 MB. The navigation environment needs only each
patient's tree and task regions, so

    python tools/pef_patient_cache.py out/ds40 --out out/ds40-lite --split Train10-Test0

writes a *lite* dataset folder: the original ``dataset.json`` (manifest: seed, patients, splits,
unchanged) and ``patients-lite/<id>.json`` for the exported patients (trees and regions, floats
written exactly: ``repr`` round-trips float64). ``make_env`` below is the same factory as
devicesim's, reading a lite folder's JSON when it has the patient and the USD file otherwise, so
the same configurations give the same environment either way (tested).

Factory: ``endonav.pef.patient_cache:make_env`` with devicesim's keyword arguments."""

from __future__ import annotations

import json
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

LITE_DIR = "patients-lite"
LITE_FORMAT = "endonav-pef-patient-lite/1"


class PatientCacheError(ValueError):
    """A lite dataset folder or one of its patient files is missing or malformed."""


@dataclass(frozen=True)
class LitePatient:
    """What the navigation environment reads of a patient: the tree and the task regions."""

    tree: object  # endonav.vessel_builder.tree.VesselTree
    regions: dict


def _tree_to_json(tree) -> dict:
    return {
        "name": tree.name, "metadata": dict(tree.metadata),
        "frame": {"system": tree.frame.system, "superior": list(tree.frame.superior),
                  "left": list(tree.frame.left), "anterior": list(tree.frame.anterior)},
        "nodes": np.asarray(tree.nodes).tolist(),
        "insertion_point": np.asarray(tree.insertion_point).tolist(),
        "insertion_direction": np.asarray(tree.insertion_direction).tolist(),
        "branches": [{"name": b.name, "label": b.label, "points": np.asarray(b.points).tolist(),
                      "radii": np.asarray(b.radii).tolist(), "start_node": int(b.start_node),
                      "end_node": int(b.end_node)} for b in tree.branches],
    }


def _tree_from_json(d: dict, where: str):
    from endonav.vessel_builder.tree import Branch, CoordinateFrame, TreeError, VesselTree

    try:
        f = d["frame"]
        frame = CoordinateFrame(f["system"], tuple(f["superior"]), tuple(f["left"]),
                                tuple(f["anterior"]))
        branches = tuple(Branch(b["name"], b["label"], np.array(b["points"], np.float64),
                                np.array(b["radii"], np.float64), int(b["start_node"]),
                                int(b["end_node"])) for b in d["branches"])
        return VesselTree(branches=branches, nodes=np.array(d["nodes"], np.float64),
                          insertion_point=np.array(d["insertion_point"], np.float64),
                          insertion_direction=np.array(d["insertion_direction"], np.float64),
                          frame=frame, name=d["name"], metadata=d["metadata"])
    except (KeyError, TypeError, TreeError) as err:
        raise PatientCacheError(f"{where}: not a lite patient tree ({err})") from None


def _regions_to_json(regions: Mapping) -> dict:
    out = {}
    for key, r in regions.items():
        out[key] = {"task": r.task, **{part: [[iv.branch, iv.s0, iv.s1] for iv in getattr(r, part)]
                                       for part in ("start", "finish", "entry")}}
    return out


def _regions_from_json(d: dict, where: str) -> dict:
    from endonav.vessel_builder.regions import Interval, TaskRegion

    try:
        return {key: TaskRegion(task=r["task"], **{
            part: tuple(Interval(str(b), float(s0), float(s1)) for b, s0, s1 in r[part])
            for part in ("start", "finish", "entry")}) for key, r in d.items()}
    except (KeyError, TypeError, ValueError) as err:
        raise PatientCacheError(f"{where}: not lite task regions ({err})") from None


def export_patients(dataset: str | Path, out: str | Path, ids: Sequence[str] | None = None,
                    split: str | None = None, part: str = "train") -> list[str]:
    """Write the lite copy of patients ``ids`` (or of ``split``/``part``, or all) of the
    vessel-builder dataset ``dataset`` into folder ``out``; returns the ids written. Needs the
    packages that read the USD files (usd-core, trimesh)."""
    from endonav.vessel_builder.dataset import Dataset

    ds = Dataset.open(dataset)
    if ids is None:
        ids = ds.split(split, part) if split else ds.ids
    out = Path(out)
    if out.resolve() == Path(dataset).resolve():
        raise PatientCacheError(f"{out}: the lite copy must not be written into the dataset "
                                "itself")
    (out / LITE_DIR).mkdir(parents=True, exist_ok=True)
    shutil.copyfile(Path(dataset) / "dataset.json", out / "dataset.json")
    for pid in ids:
        pat = ds.load(pid)
        doc = {"format": LITE_FORMAT, "id": pid, "tree": _tree_to_json(pat.tree),
               "regions": _regions_to_json(pat.regions or {})}
        tmp = out / LITE_DIR / f".{pid}.json.tmp"
        tmp.write_text(json.dumps(doc))
        tmp.replace(out / LITE_DIR / f"{pid}.json")
    return list(ids)


class LiteDataset:
    """A dataset folder read for the navigation environment: the manifest, and each patient
    from ``patients-lite/<id>.json`` when present, else from its USD file (vessel_builder)."""

    def __init__(self, root: str | Path):
        from endonav.vessel_builder.dataset import Dataset

        self._ds = Dataset.open(root)
        self.root = Path(root)
        self.manifest = self._ds.manifest

    def split(self, name: str, part: str) -> list[str]:
        return self._ds.split(name, part)

    def load(self, pid: str) -> LitePatient:
        f = self.root / LITE_DIR / f"{pid}.json"
        if not f.is_file():
            if not self._ds.path(pid).is_file():
                raise PatientCacheError(f"{f}: no lite copy of patient {pid!r}, and its USD "
                                        f"file {self._ds.path(pid)} is missing too")
            pat = self._ds.load(pid)
            return LitePatient(pat.tree, pat.regions)
        try:
            doc = json.loads(f.read_text())
        except json.JSONDecodeError as err:
            raise PatientCacheError(f"{f}: not valid JSON ({err})") from None
        if not isinstance(doc, dict) or doc.get("format") != LITE_FORMAT or doc.get("id") != pid:
            raise PatientCacheError(f"{f}: not a lite patient file for {pid!r} (format "
                                    f"{LITE_FORMAT!r} expected)")
        return LitePatient(_tree_from_json(doc["tree"], str(f)),
                           _regions_from_json(doc["regions"], str(f)))


def make_env(configurations: Sequence[Mapping], split: str, seed: int, num_envs: int,
             dataset: str, train_steps: int | None = None, eval_steps: int | None = None,
             augment: Sequence[float] = (0.7, 1.3), device: str = "cpu", devices: str = "wire",
             variants: int = 4):
    """``endonav.devicesim.env:make_env`` reading patients through :class:`LiteDataset` (same
    arguments and defaults, same environment)."""
    from endonav.devicesim import env as nav
    from endonav.devicesim.tasks import build_target_set, load_patients

    ds = LiteDataset(dataset)
    train_steps = nav.TRAIN_STEPS if train_steps is None else int(train_steps)
    eval_steps = nav.EVAL_STEPS if eval_steps is None else int(eval_steps)
    ids = sorted({str(c["vasculature"]) for c in configurations})
    n_var = int(variants) if split == "train" else 0
    patients = load_patients(ds, ids, n_var, tuple(float(x) for x in augment))
    targets = build_target_set({p.id: (p.tree, p.regions) for p in patients},
                               int(ds.manifest.get("seed", 0)), ds.split("Train30-Test10", "test"))
    cfg = nav.NavConfig(devices=devices, max_steps=train_steps if split == "train" else eval_steps,
                        variants=n_var)
    env = nav.NavVecEnv(patients, num_envs, split, seed, targets, configurations, device, cfg)
    return nav.TorchToNumpyVecEnv(env)
