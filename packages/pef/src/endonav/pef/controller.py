"""Shipped controllers: a trained TD-MPC2 agent reduced to what acting needs, in two files.

    <name>.safetensors   the world model's acting weights, float16 (or bfloat16)
    <name>.json          format, agent config, observation / action sizes, tasks, devices,
                         the weights file's SHA-256 and where the agent came from (training
                         run, dataset and its patients' checksums)

Acting needs the LSTM embedder, the encoder, the task embedding, the policy prior and, for
MPPI, the latent dynamics, the reward head, the termination head and the Q ensemble. The EMA
target Qs, the optimisers and the running Q scale are training state and are not stored
(``policy_only`` also drops the planning modules: such a controller acts with the policy prior
alone). :func:`export_controller` writes the pair from a ``save_state`` folder of the form
``tools/train_nav.py`` writes as ``best/``; :func:`load_controller` reads it back into a
float32 :class:`~endonav.agents.tdmpc2.TDMPC2` on the CPU (or another device). Every problem
with the files is a :class:`ControllerError` naming the file and what is wrong.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import hashlib
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

FORMAT = "endonav-controller/1"
TASKS = ("A1", "A2L", "A2R", "A3L", "A3R")  # task ids of a multi-task agent (train_nav's order)
EPISODE_LENGTH = 200  # the training timeout train_nav builds its agents with (sets the discount)
# world-model modules by use; `_target_Qs` (training only) is never stored
PRIOR_MODULES = ("_task_emb", "_embedder", "_encoder", "_pi")
PLANNING_MODULES = ("_dynamics", "_reward", "_termination", "_Qs")
DTYPES = {"float16": torch.float16, "bfloat16": torch.bfloat16}
REQUIRED = ("format", "algo", "config", "obs_dim", "act_dim", "tasks", "weights")


class ControllerError(ValueError):
    """A controller file is missing, malformed, or does not match its description."""


def controller_paths(path: str | os.PathLike) -> tuple[Path, Path]:
    """(weights, description) of a controller given either file or their common stem."""
    p = Path(path)
    stem = p.with_suffix("") if p.suffix in (".json", ".safetensors") else p
    return stem.with_name(stem.name + ".safetensors"), stem.with_name(stem.name + ".json")


def _sha256(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def _module(key: str) -> str:
    return key.split(".", 1)[0]


def acting_weights(model_state: Mapping[str, torch.Tensor], policy_only: bool = False
                   ) -> dict[str, torch.Tensor]:
    """The tensors of a world model's state dict that acting needs (see the module docstring)."""
    keep = PRIOR_MODULES if policy_only else PRIOR_MODULES + PLANNING_MODULES
    return {k: v for k, v in model_state.items() if _module(k) in keep}


def dims_of(model_state: Mapping[str, torch.Tensor], cfg) -> tuple[int, int]:
    """(obs_dim, act_dim) of a world model's state dict: the encoder's input is the observation,
    the LSTM feature and the task embedding; the policy head gives a mean and a std per action."""
    try:
        enc_in = int(model_state["_encoder.0.weight"].shape[1])
        last = max(int(k.split(".")[1]) for k in model_state
                   if k.startswith("_pi.") and k.endswith(".weight") and
                   model_state[k].dim() == 2)
        act2 = int(model_state[f"_pi.{last}.weight"].shape[0])
    except (KeyError, ValueError, IndexError) as err:
        raise ControllerError(f"not a TD-MPC2 world model state (no encoder or policy head: "
                              f"{err})") from None
    task_dim = cfg.task_dim if cfg.num_tasks > 1 else 0
    return enc_in - cfg.lstm_dim - task_dim, act2 // 2


def write_controller(out: str | os.PathLike, cfg, model_state: Mapping[str, torch.Tensor],
                     obs_dim: int, act_dim: int, tasks: list[str], *, devices: str,
                     episode_length: int = EPISODE_LENGTH, dtype: str = "float16",
                     policy_only: bool = False, training: Mapping | None = None,
                     dataset: Mapping | None = None) -> tuple[Path, Path]:
    """Write a controller (weights + description) from an agent config and its world model's
    state dict. Returns (weights path, description path)."""
    if dtype not in DTYPES:
        raise ControllerError(f"dtype {dtype!r} is not one of {sorted(DTYPES)}")
    from safetensors.torch import save_file

    weights_path, meta_path = controller_paths(out)
    weights_path.parent.mkdir(parents=True, exist_ok=True)
    tensors = {k: (v.detach().to("cpu", DTYPES[dtype]) if v.is_floating_point() else
                   v.detach().cpu()).contiguous()
               for k, v in acting_weights(model_state, policy_only).items()}
    tmp = weights_path.with_name(f".{weights_path.name}.tmp")
    save_file(tensors, str(tmp), metadata={"format": FORMAT})
    os.chmod(tmp, 0o644)
    os.replace(tmp, weights_path)
    meta = {
        "format": FORMAT,
        "algo": "tdmpc2",
        "config": dataclasses.asdict(cfg),
        "obs_dim": int(obs_dim),
        "act_dim": int(act_dim),
        "episode_length": int(episode_length),
        "tasks": list(tasks),
        "task_ids": list(TASKS),
        "devices": devices,
        "policy_only": bool(policy_only),
        "weights": {"file": weights_path.name, "dtype": dtype, "sha256": _sha256(weights_path),
                    "parameters": int(sum(t.numel() for t in tensors.values())),
                    "bytes": weights_path.stat().st_size},
        "training": dict(training or {}),
        "dataset": None if dataset is None else dict(dataset),
        "exported": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
    }
    tmp = meta_path.with_name(f".{meta_path.name}.tmp")
    tmp.write_text(json.dumps(meta, indent=1))
    os.replace(tmp, meta_path)
    return weights_path, meta_path


def dataset_provenance(data: str | os.PathLike, split: str = "Train10-Test0") -> dict:
    """What a controller records of its training dataset: seed, size, split, build settings and
    the id, seed and SHA-256 of each training patient (so the demo can rebuild and check them)."""
    from endonav.vessel_builder.dataset import Dataset

    ds = Dataset.open(data)
    train = set(ds.split(split, "train"))
    rows = [{"id": p["id"], "seed": p["seed"], "sha256": p["sha256"]}
            for p in ds.manifest["patients"] if p["id"] in train]
    return {"path": str(data), "format": ds.manifest["format"], "seed": ds.manifest["seed"],
            "patients": len(ds.manifest["patients"]), "split": split,
            "build": {k: ds.manifest.get("build", {}).get(k)
                      for k in ("segments_per_circle", "max_edge_mm")},
            "splits": ds.manifest["splits"], "train": rows}


def export_controller(best: str | os.PathLike, out: str | os.PathLike, *,
                      dtype: str = "float16", policy_only: bool = False,
                      data: str | os.PathLike | None = None, command: str | None = None,
                      tasks: list[str] | None = None, devices: str | None = None
                      ) -> tuple[Path, Path]:
    """A controller from a ``save_state`` folder holding ``{"algo": "tdmpc2", "config": ...,
    "agent": TDMPC2.state_dict(), "extra": {...}}`` (train_nav's ``best/``). The run's
    ``curve.json`` beside it, if present, gives the trained tasks, devices, card and curve;
    ``data`` (the training dataset) adds its patients' checksums; ``command`` is recorded as
    the training command."""
    from endonav.agents.checkpoint import CheckpointError, load_state

    best = Path(best)
    try:
        tree = load_state(best)
    except CheckpointError as err:
        raise ControllerError(str(err)) from None
    if tree.get("algo") != "tdmpc2":
        raise ControllerError(f"{best}: algo is {tree.get('algo')!r}; only TD-MPC2 agents can "
                              "be exported as controllers")
    for key in ("config", "agent"):
        if key not in tree:
            raise ControllerError(f"{best}: no {key!r} in the saved state")
    cfg = _config(tree["config"], best)
    if not isinstance(tree["agent"], Mapping) or "model" not in tree["agent"]:
        raise ControllerError(f"{best}: 'agent' holds no world model state ('model')")
    state = tree["agent"]["model"]
    obs_dim, act_dim = dims_of(state, cfg)
    from endonav.agents.world_model import WorldModel

    try:  # the shapes must be those of the config
        WorldModel(cfg, obs_dim, act_dim).load_state_dict(state, strict=True)
    except RuntimeError as err:
        raise ControllerError(f"{best}: the world model does not match its config: "
                              f"{str(err).splitlines()[0]}") from None
    curve_file = best.parent / "curve.json"
    run: dict[str, Any] = {}
    if curve_file.is_file():
        try:
            run = json.loads(curve_file.read_text())
        except json.JSONDecodeError as err:
            raise ControllerError(f"{curve_file}: not valid JSON ({err})") from None
    extra = dict(tree.get("extra") or {})
    curve = list(run.get("curve") or [])
    at_best = [r for r in curve if r.get("env_steps") == extra.get("env_steps")]
    training = {
        "env_steps": extra.get("env_steps"), "sr": extra.get("sr"),
        "eval": at_best[-1] if at_best else None,
        "card": run.get("card"), "num_envs": run.get("num_envs"), "split": run.get("split"),
        "seed": run.get("seed"), "command": command, "run": str(best.parent),
        "date": _dt.datetime.fromtimestamp((best / "state.json").stat().st_mtime,
                                           _dt.UTC).isoformat(timespec="seconds"),
        "updates": tree["agent"].get("num_updates"),
    }
    trained = list(tasks or run.get("task") or [])
    if not trained:
        raise ControllerError(f"{best}: which tasks it was trained on is unknown (no "
                              f"{curve_file.name} beside it); pass tasks")
    unknown = [t for t in trained if t not in TASKS]
    if unknown:
        raise ControllerError(f"{best}: unknown tasks {unknown} (tasks are {list(TASKS)})")
    ds = None if data is None else dataset_provenance(data, run.get("split") or "Train10-Test0")
    return write_controller(out, cfg, state, obs_dim, act_dim, trained,
                            devices=devices or run.get("devices") or "wire+catheter",
                            dtype=dtype, policy_only=policy_only, training=training,
                            dataset=ds)


def _config(table: Any, where: Path):
    from endonav.agents.config import TDMPC2Config

    if not isinstance(table, Mapping):
        raise ControllerError(f"{where}: 'config' is not a table")
    fields = {f.name for f in dataclasses.fields(TDMPC2Config)}
    unknown = sorted(set(table) - fields)
    if unknown:
        raise ControllerError(f"{where}: config has settings this TD-MPC2 does not know: "
                              f"{unknown}")
    try:
        return TDMPC2Config(**table)
    except (TypeError, ValueError) as err:
        raise ControllerError(f"{where}: invalid config ({err})") from None


@dataclass
class Controller:
    """A loaded controller: the agent (eval mode, float32) and its description."""

    agent: Any
    meta: dict
    path: Path

    @property
    def name(self) -> str:
        return self.path.stem

    @property
    def tasks(self) -> list[str]:
        return list(self.meta["tasks"])

    @property
    def devices(self) -> str:
        return str(self.meta.get("devices", "wire+catheter"))

    @property
    def multi_task(self) -> bool:
        return self.agent.cfg.num_tasks > 1


def read_description(path: str | os.PathLike) -> dict:
    """The controller's JSON description, checked for its format and required keys."""
    weights_path, meta_path = controller_paths(path)
    if not meta_path.is_file():
        raise ControllerError(f"{meta_path}: no such controller description (a controller is "
                              f"<name>.json + <name>.safetensors, written by "
                              "tools/export_controller.py)")
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as err:
        raise ControllerError(f"{meta_path}: not valid JSON ({err})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        got = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise ControllerError(f"{meta_path}: format is {got!r}, expected {FORMAT!r}")
    missing = [k for k in REQUIRED if k not in meta]
    if missing:
        raise ControllerError(f"{meta_path}: missing {missing}")
    if meta["algo"] != "tdmpc2":
        raise ControllerError(f"{meta_path}: algo {meta['algo']!r} is not 'tdmpc2'")
    return meta


def load_controller(path: str | os.PathLike, device: str = "cpu", **planner) -> Controller:
    """Load a controller into a float32 TD-MPC2 agent in eval mode. ``planner`` overrides
    acting settings of the config (``mpc=False`` acts with the policy prior; ``num_samples``,
    ``iterations``, ``num_elites``, ``num_pi_trajs``, ``horizon`` shape MPPI)."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    from endonav.agents.tdmpc2 import TDMPC2

    weights_path, meta_path = controller_paths(path)
    meta = read_description(path)
    cfg = _config(meta["config"], meta_path)
    acting = {"mpc", "num_samples", "iterations", "num_elites", "num_pi_trajs", "horizon",
              "adaptive_horizon", "horizon_max", "temperature"}
    bad = sorted(set(planner) - acting)
    if bad:
        raise ValueError(f"load_controller: {bad} are not acting settings ({sorted(acting)})")
    try:
        cfg = cfg.replace(amp="off", cuda_graph=False, compile=False, **planner)
    except ValueError as err:
        raise ValueError(f"load_controller: planner settings {planner}: {err}") from None
    if meta.get("policy_only") and cfg.mpc:
        raise ControllerError(f"{meta_path}: a policy-only controller (no world model for "
                              "MPPI) acts with mpc=False only")
    if not weights_path.is_file():
        raise ControllerError(f"{weights_path}: missing (the weights {meta_path.name} "
                              "describes)")
    want = meta["weights"].get("sha256") if isinstance(meta["weights"], Mapping) else None
    if want and _sha256(weights_path) != want:
        raise ControllerError(f"{weights_path}: SHA-256 does not match {meta_path.name} "
                              "(file changed or from another export)")
    try:
        tensors = load_file(str(weights_path))
    except (SafetensorError, OSError, ValueError) as err:
        raise ControllerError(f"{weights_path}: unreadable safetensors file ({err})") from None
    try:
        obs_dim, act_dim = int(meta["obs_dim"]), int(meta["act_dim"])
        episode_length = int(meta.get("episode_length", EPISODE_LENGTH))
    except (TypeError, ValueError) as err:
        raise ControllerError(f"{meta_path}: obs_dim / act_dim / episode_length: {err}") from None
    agent = TDMPC2(cfg, obs_dim, act_dim, episode_length, device)
    model = agent.model
    expected = acting_weights(model.state_dict(), bool(meta.get("policy_only")))
    missing = sorted(set(expected) - set(tensors))
    extra = sorted(set(tensors) - set(expected))
    if missing or extra:
        raise ControllerError(f"{weights_path}: tensors do not match the config in "
                              f"{meta_path.name}: missing {missing[:5]}"
                              f"{'...' if len(missing) > 5 else ''}, unexpected {extra[:5]}")
    for k, v in tensors.items():
        if tuple(v.shape) != tuple(expected[k].shape):
            raise ControllerError(f"{weights_path}: tensor {k!r} has shape {tuple(v.shape)}, "
                                  f"the config needs {tuple(expected[k].shape)}")
    full = model.state_dict()
    with torch.no_grad():
        for k, v in tensors.items():
            full[k].copy_(v.to(full[k].dtype))
        if not meta.get("policy_only"):  # unused when acting; kept equal to the online Qs
            model._target_Qs.load_state_dict(model._Qs.state_dict())
    model.eval()
    return Controller(agent, meta, meta_path)
