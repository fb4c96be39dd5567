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

import dataclasses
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

    @property
    def ids(self) -> list[str]:
        return self._ds.ids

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


# --- fine-tuning on one patient -----------------------------------------------------------------

FINETUNE_FACTORY = "endonav.pef.patient_cache:make_finetune_env"
NAV_FACTORIES = ("endonav.devicesim.env:make_env", "endonav.pef.patient_cache:make_env")
PATIENT_FILE_SUFFIXES = (".usd", ".usda", ".usdc")
FINETUNE_TARGET_KEY = "finetune"


def is_patient_file(value: str) -> bool:
    """A vasculature value names a patient file (rather than a dataset id) when it ends with a
    USD suffix or holds a path separator (a folder of Slicer curves: ``./curves``, ``/data/p7``)."""
    v = str(value)
    return v.lower().endswith(PATIENT_FILE_SUFFIXES) or "/" in v or "\\" in v


def check_patient_file(path: str | Path) -> Path:
    """The file or folder ``path`` is present and of a kind :func:`read_patient_file` reads;
    returns it resolved. Raises :class:`PatientCacheError` naming it otherwise."""
    p = Path(path)
    if not p.exists():
        raise PatientCacheError(f"{p}: no such patient file or folder")
    if p.is_dir():
        if not any(p.glob("*.mrk.json")):
            raise PatientCacheError(f"{p}: a folder, but it holds no 3D Slicer *.mrk.json curves")
    elif not p.name.lower().endswith(PATIENT_FILE_SUFFIXES):
        raise PatientCacheError(f"{p}: not a patient file (a vessel-builder "
                                f"{'/'.join(PATIENT_FILE_SUFFIXES)} file or a folder of 3D "
                                "Slicer *.mrk.json curves is expected)")
    return p.resolve()


def read_patient_file(path: str | Path) -> LitePatient:
    """A patient-specific vasculature from a vessel-builder USD file or a folder of 3D Slicer
    curves (joined by ``vessel_builder.slicer.import_slicer``); task regions from the file, or
    derived from the labels when it has none. Problems raise :class:`PatientCacheError`."""
    from endonav.vessel_builder.regions import task_regions
    from endonav.vessel_builder.tree import TreeError

    p = check_patient_file(path)
    try:
        if p.is_dir():
            from endonav.vessel_builder.slicer import import_slicer

            tree, _report = import_slicer(p)
            regions = {}
        else:
            from endonav.vessel_builder.usd import read_patient

            pat = read_patient(p)
            tree, regions = pat.tree, dict(pat.regions or {})
        if not regions:
            regions = task_regions(tree)
    except TreeError as err:
        msg = str(err)
        raise PatientCacheError(msg if str(p) in msg else f"{p}: {msg}") from None
    if not regions:
        raise PatientCacheError(f"{p}: the vasculature has none of the navigation subtasks")
    return LitePatient(tree, regions)


def finetune_targets(patients: Mapping, seed: int, test_targets) -> object:
    """The fine-tuning target set (a devicesim ``TargetSet``) of ``patients`` (id -> an object
    with ``regions``): per patient and subtask, the *test* targets are ``test_targets``' (those
    the patient is evaluated on, unchanged), the *training* targets ten fresh targets drawn over
    the finish region the same way (``draw_targets``) from ``(seed, patient, subtask,
    "finetune")``: fine-tuning trains on the patient's vasculature, never on the targets it is
    evaluated on."""
    from endonav.devicesim.tasks import TASKS, TargetSet, _key, draw_targets

    out = TargetSet(int(seed))
    for pid, pat in patients.items():
        out.targets[pid] = {}
        for task, region in pat.regions.items():
            rng = np.random.default_rng([int(seed), _key(pid), TASKS.index(task),
                                         _key(FINETUNE_TARGET_KEY)])
            out.targets[pid][task] = {"train": draw_targets(region, rng),
                                      "test": test_targets.get(pid, task, "test")}
    return out


def make_finetune_env(configurations: Sequence[Mapping], split: str, seed: int, num_envs: int,
                      dataset: str | None = None, train_steps: int | None = None,
                      eval_steps: int | None = None, augment: Sequence[float] = (0.7, 1.3),
                      device: str = "cpu", devices: str = "wire", variants: int = 4):
    """The navigation environment for fine-tuning on one patient (same arguments as
    :func:`make_env`). Each configuration's ``vasculature`` is a patient id of ``dataset`` or a
    patient file (:func:`is_patient_file`). Test targets: a dataset patient's own test targets
    (all ten per branch for an unseen Train30-Test10 patient), a file patient's ten per branch
    drawn as for an unseen patient (keyed by its tree's name); training targets:
    :func:`finetune_targets`."""
    from endonav.devicesim import env as nav
    from endonav.devicesim.tasks import NavPatient, TargetSet, build_target_set

    ds = LiteDataset(dataset) if dataset is not None else None
    ds_seed = int(ds.manifest.get("seed", 0)) if ds is not None else 0
    train_steps = nav.TRAIN_STEPS if train_steps is None else int(train_steps)
    eval_steps = nav.EVAL_STEPS if eval_steps is None else int(eval_steps)
    ids = sorted({str(c["vasculature"]) for c in configurations})
    loaded: dict[str, LitePatient] = {}
    for pid in ids:
        if is_patient_file(pid):
            loaded[pid] = read_patient_file(pid)
        elif ds is None:
            raise PatientCacheError(f"vasculature {pid!r} is neither a patient file nor, "
                                    "without a dataset in [env.kwargs], a dataset id")
        elif pid not in ds.ids:
            raise PatientCacheError(f"{ds.root}: no patient {pid!r} (patients: {ds.ids}; a "
                                    f"patient file ends with {'/'.join(PATIENT_FILE_SUFFIXES)})")
        else:
            loaded[pid] = ds.load(pid)
    # draws (targets, augmentation) are keyed by a file patient's tree name, so that they follow
    # the file's content, not where it lies
    names = {pid: (str(p.tree.name or Path(pid).stem) if is_patient_file(pid) else pid)
             for pid, p in loaded.items()}
    n_var = int(variants) if split == "train" else 0
    factors = tuple(float(x) for x in augment)
    patients = [dataclasses.replace(NavPatient.make(names[pid], p.tree, p.regions or None, n_var,
                                                    ds_seed, factors), id=pid)
                for pid, p in loaded.items()]
    unseen = set(ds.split("Train30-Test10", "test")) if ds is not None else set()
    tests, by_name = {}, {}
    for p in patients:
        name = names[p.id]
        one = build_target_set({name: (p.tree, p.regions)}, ds_seed,
                               [name] if (is_patient_file(p.id) or p.id in unseen) else [])
        tests[name] = one.targets[name]
        by_name[name] = p
    drawn = finetune_targets(by_name, ds_seed, TargetSet(ds_seed, tests))
    targets = TargetSet(ds_seed, {pid: drawn.targets[names[pid]] for pid in loaded})
    cfg = nav.NavConfig(devices=devices, max_steps=train_steps if split == "train" else eval_steps,
                        variants=n_var)
    env = nav.NavVecEnv(patients, num_envs, split, seed, targets, configurations, device, cfg)
    return nav.TorchToNumpyVecEnv(env)
