"""Fine-tuning (paper section "Fine-tuning"): a copy of the generalist keeps training on one
patient-specific vasculature, for all subtasks or one side, under a budget of environment steps
and/or minutes, with no hyperparameter change. It is evaluated before training (the
generalist's own SR on that patient) and at intervals; the SR-versus-steps curve and the
per-task heatmap are the paper's fine-tuning figures.

    <root>/finetune/<hash>/    hash of the source node's outputs, configurations, budget, seed
      spec.json, eval_log.json, metadata.json, DONE.json
      checkpoint/              best-SR agent;  final_checkpoint/: the agent at the budget
      sr_vs_steps.png, sr_heatmap.png

Choices (the paper is silent): the copy starts with an empty replay (its own fresh experience
of the patient), acts with its policy from the first step (no random seed steps) and learns once
a batch is collected; it trains to the budget (no stop at 100% SR); minutes count training
only, not the evaluations. The vasculature value is handed to the environment factory as is
(a dataset id, or a USD / Slicer-import path, as the navigation environment accepts)."""

from __future__ import annotations

import os
import shutil
import time
import uuid
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from . import agent as agents
from .envs import make_env
from .experiment import Experiment, ExperimentError
from .hashing import digest, seed_from, sha256_file
from .node import NodeStore, write_json_atomic
from .provenance import code_version, device_name
from .runner import RunError, final_node
from .training import LoopSettings, train_loop

SIDES = {"left": ("A1", "A2L", "A3L"), "right": ("A1", "A2R", "A3R")}
DEFAULTS = {"steps": 100_000, "minutes": None, "eval_interval": 10_000, "eval_episodes": 50,
            "dimension": "vasculature"}


def finetune_configurations(exp: Experiment, vasculature: str, side: str = "all") -> list[dict]:
    pyr = exp.pyramid
    if pyr.task_dimension is None:
        raise ExperimentError(f"{exp.path}: fine-tuning needs a task dimension")
    dim = exp.raw.get("finetune", {}).get("dimension", DEFAULTS["dimension"])
    if dim not in pyr.names or len(pyr.names) != 2:
        raise ExperimentError(f"{exp.path}: fine-tuning varies dimension {dim!r} of a "
                              f"two-dimensional pyramid; this one has {list(pyr.names)}")
    tasks = pyr.dimensions[pyr.names.index(pyr.task_dimension)].values
    if side != "all":
        if side not in SIDES:
            raise ExperimentError(f"side {side!r} is not 'all', 'left' or 'right'")
        tasks = tuple(t for t in tasks if t in SIDES[side])
    out = []
    for t in tasks:
        values = {dim: vasculature, pyr.task_dimension: t}
        config = tuple(values[n] for n in pyr.names)
        out.append({**values, "task_id": pyr.task_id(config)})
    return out


def finetune(exp: Experiment, root: str | Path, vasculature: str, side: str = "all",
             steps: int | None = None, minutes: float | None = None,
             eval_interval: int | None = None, eval_episodes: int | None = None,
             method: str | None = None, device: str = "auto", torch_threads: int = 0,
             log: Callable[[str], None] = print) -> Path:
    """Fine-tune a copy of `method`'s generalist; returns its folder (cached by hash)."""
    root = Path(root)
    store = NodeStore(root)
    cfg = {**DEFAULTS, **exp.raw.get("finetune", {})}
    for k, v in (("steps", steps), ("minutes", minutes), ("eval_interval", eval_interval),
                 ("eval_episodes", eval_episodes)):
        if v is not None:
            cfg[k] = v
    method = method or next(m.name for m in exp.methods if m.kind == "pyramid")
    source = final_node(exp, method)
    bad = store.verify(source.hash)
    if bad:
        raise RunError(f"method {method}: generalist {source.hash} is not usable ({bad}); "
                       "run `pef run` first")
    confs = finetune_configurations(exp, vasculature, side)
    tr = source.spec["training"]
    spec = {"format": "endonav-pef-finetune/1", "source": source.hash,
            "source_outputs": store.output_digest(source.hash), "configurations": confs,
            "steps": int(cfg["steps"]), "minutes": cfg["minutes"],
            "eval_interval": int(cfg["eval_interval"]), "eval_episodes": int(cfg["eval_episodes"]),
            "num_envs": tr["num_envs"], "eval_num_envs": tr["eval_num_envs"],
            "env": source.spec["env"], "seed": seed_from(exp.seed, "finetune", confs)}
    h = digest(spec)
    base = root / "finetune"
    final = base / h
    if (final / "DONE.json").is_file():
        log(f"fine-tuning {vasculature} ({side}) [{h}] already done")
        return final
    base.mkdir(parents=True, exist_ok=True)
    for old in base.glob(f".{h}.tmp-*"):
        shutil.rmtree(old, ignore_errors=True)
    tmp = base / f".{h}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        _finetune(spec, source, store, tmp, exp, device, torch_threads)
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log(f"fine-tuned {vasculature} ({side}) [{h}]")
    return final


def _finetune(spec, source, store, out: Path, exp: Experiment, device: str, threads: int):
    dev = torch.device("cuda" if device == "auto" and torch.cuda.is_available() else
                       ("cpu" if device == "auto" else device))
    if threads == 0 and dev.type == "cpu":
        threads = 1
    if threads:
        torch.set_num_threads(threads)
    seed = int(spec["seed"])
    torch.manual_seed(seed)
    write_json_atomic(out / "spec.json", spec)
    agent, tree = agents.load_checkpoint(store.path(source.hash) / "checkpoint", dev)  # a copy
    kind, cfg = tree["kind"], agent.cfg
    env_spec = spec["env"]
    env = make_env(env_spec["factory"], spec["configurations"], "train", seed, spec["num_envs"],
                   env_spec["kwargs"])
    eval_env = make_env(env_spec["factory"], spec["configurations"], "test", seed + 1,
                        spec["eval_num_envs"], env_spec["kwargs"])
    buffer = agents.new_buffer(agent, max(int(spec["steps"]), cfg.batch_size), seed)
    settings = LoopSettings(
        steps=int(spec["steps"]), eval_interval=int(spec["eval_interval"]),
        eval_episodes=int(spec["eval_episodes"]), stop_success_rate=float("inf"),
        seed_steps=0, pretrain_updates=0,
        max_seconds=None if spec["minutes"] is None else 60.0 * float(spec["minutes"]),
        eval_at_start=True)
    obs_dim, act_dim = int(tree["obs_dim"]), int(tree["action_dim"])
    episode_length = int(tree["episode_length"])

    def save(path: Path, env_steps: int, sr: float) -> None:
        agents.save_checkpoint(path, kind, agent, cfg, obs_dim, act_dim, episode_length,
                               {"env_steps": env_steps, "sr": sr, "finetuned_from": source.hash})

    res = train_loop(agent, env, eval_env, buffer, settings, np.random.default_rng(seed), seed,
                     seed + 7919, lambda s, sr: save(out / "checkpoint", s, sr))
    save(out / "final_checkpoint", res.env_steps, res.log[-1]["sr"])
    env.close()
    eval_env.close()
    names = {c["task_id"]: c[exp.pyramid.task_dimension] for c in spec["configurations"]}
    for row in res.log:  # task names instead of ids, for the figures and the reader
        row["per_task"] = {names[int(k)]: v for k, v in row["per_task"].items()}
    write_json_atomic(out / "eval_log.json", res.log)
    from .report import plot_finetune

    plot_finetune(res.log, out / "sr_vs_steps.png", out / "sr_heatmap.png",
                  title=", ".join(sorted({c[k] for c in spec["configurations"] for k in c
                                          if k not in ("task_id", exp.pyramid.task_dimension)})))
    meta = {"source": source.hash, "env_steps": res.env_steps, "updates": res.updates,
            "train_s": res.train_seconds, "env_steps_per_s": res.env_steps / max(
                res.train_seconds, 1e-9), "sr_before": res.log[0]["sr"],
            "sr_after": res.log[-1]["sr"], "device": device_name(dev),
            "code_version": code_version(), "finished": time.time()}
    write_json_atomic(out / "metadata.json", meta)
    files = {str(f.relative_to(out)): sha256_file(f) for f in sorted(out.rglob("*"))
             if f.is_file()}
    write_json_atomic(out / "DONE.json", {"files": files, "spec": digest(spec)})
