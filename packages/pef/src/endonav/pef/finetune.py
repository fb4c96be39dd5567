"""Fine-tuning (paper section "Fine-tuning"): a copy of the generalist keeps training on one
patient-specific vasculature, for all subtasks or one side, under a budget of environment steps
and/or minutes, with no hyperparameter change. It is evaluated before training (the
generalist's own SR on that patient) and at intervals; the SR-versus-steps curve and the
per-task heatmap are the paper's fine-tuning figures.

    <root>/finetune/<hash>/    hash of the source node's outputs, configurations, budget, seed
      spec.json, eval_log.json, metrics.json, metadata.json, DONE.json
      checkpoint/              best-SR agent;  final_checkpoint/: the agent at the budget
      sr_vs_steps.png, sr_heatmap.png

The source is the generalist of ``method``; by default the ``[finetune] method`` of the config,
else the first pyramid method with the adaptive planning horizon (the model the paper
fine-tunes), else the first pyramid method.

The vasculature is a patient id of the dataset, or a patient file: a vessel-builder
``.usd``/``.usda``/``.usdc`` file or a folder of 3D Slicer ``*.mrk.json`` curves (a value with
a USD suffix or a ``/``). A file's checksum is part of the hash. On the navigation environment
(``endonav.devicesim.env:make_env`` or ``endonav.pef.patient_cache:make_env``) fine-tuning runs
on ``endonav.pef.patient_cache:make_finetune_env``: training episodes go to ten targets per
branch drawn afresh over the patient's finish regions, the evaluations to the patient's test
targets (for an unseen Train30-Test10 patient and a patient file: ten per branch, the ones the
Train30-Test10 evaluation uses), so the model never trains on the targets it is scored on.
Other environment factories get the vasculature value as is.

``metrics.json`` holds SR, PT and PR (mean, std, episodes) per task and over all tasks of the
generalist and of the agent at the budget, run on the same test episodes (those of the
periodic evaluation), the two-sided independent-samples t-tests of after against before per
task and over all tasks (every episode of every task pooled), and the episodes.

Choices (the paper is silent): the copy starts with an empty replay (its own fresh experience
of the patient), acts with its policy from the first step (no random seed steps) and learns once
a batch is collected; it trains to the budget (no stop at 100% SR); minutes count training
only, not the evaluations; the best-SR checkpoint is chosen on the test targets (the
SR-versus-steps curve is on them), the final checkpoint is the one the budget gives."""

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
from .evaluation import compare, metrics, run_episodes
from .experiment import Experiment, ExperimentError
from .hashing import digest, seed_from, sha256_file
from .node import NodeStore, write_json_atomic
from .patient_cache import (
    FINETUNE_FACTORY,
    NAV_FACTORIES,
    check_patient_file,
    is_patient_file,
    read_patient_file,
)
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


def default_method(exp: Experiment) -> str:
    """The method whose generalist is fine-tuned by default (module docstring)."""
    name = exp.raw.get("finetune", {}).get("method")
    pyramids = [m for m in exp.methods if m.kind == "pyramid"]
    if name is not None:
        if name not in {m.name for m in pyramids}:
            raise ExperimentError(f"{exp.path}: [finetune] method {name!r} is not a pyramid "
                                  f"method (those: {[m.name for m in pyramids]})")
        return name
    if not pyramids:
        raise ExperimentError(f"{exp.path}: fine-tuning needs a pyramid method")
    ah = [m for m in pyramids if exp.agent_for(m)["config"].get("adaptive_horizon")]
    return (ah or pyramids)[0].name


def _file_digest(p: Path) -> str:
    if p.is_file():
        return sha256_file(p)
    return digest({f.name: sha256_file(f) for f in sorted(p.glob("*.mrk.json"))})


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
    vfile = None
    if is_patient_file(vasculature):
        p = check_patient_file(vasculature)
        read_patient_file(p)  # a bad file fails here, before any training
        vasculature, vfile = str(p), {"path": str(p), "sha256": _file_digest(p)}
    method = method or default_method(exp)
    source = final_node(exp, method)
    bad = store.verify(source.hash)
    if bad:
        raise RunError(f"method {method}: generalist {source.hash} is not usable ({bad}); "
                       "run `pef run` first")
    confs = finetune_configurations(exp, vasculature, side)
    tr = source.spec["training"]
    factory = source.spec["env"]["factory"]
    if factory in NAV_FACTORIES:
        factory = FINETUNE_FACTORY
    elif vfile is not None:
        raise RunError(f"{vasculature}: a patient file needs the navigation environment "
                       f"({' or '.join(NAV_FACTORIES)}); method {method} trained on {factory}")
    env = {"factory": factory, "kwargs": source.spec["env"]["kwargs"]}
    # a file's seed follows its content, not where it lies
    seed_key = confs if vfile is None else [{**c, "vasculature": vfile["sha256"]} for c in confs]
    spec = {"format": "endonav-pef-finetune/1", "source": source.hash,
            "source_outputs": store.output_digest(source.hash), "configurations": confs,
            "steps": int(cfg["steps"]), "minutes": cfg["minutes"],
            "eval_interval": int(cfg["eval_interval"]), "eval_episodes": int(cfg["eval_episodes"]),
            "num_envs": tr["num_envs"], "eval_num_envs": tr["eval_num_envs"],
            "env": env, "source_env": source.spec["env"], "method": method,
            "vasculature_file": vfile, "seed": seed_from(exp.seed, "finetune", seed_key)}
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
    # the generalist and the final agent on the same test episodes, kept for the statistics
    generalist, _ = agents.load_checkpoint(store.path(source.hash) / "checkpoint", dev)
    n_eval = int(spec["eval_episodes"])
    before = run_episodes(generalist, eval_env, n_eval, seed + 7919)
    after = run_episodes(agent, eval_env, n_eval, seed + 7919)
    eval_env.close()
    names = {c["task_id"]: c[exp.pyramid.task_dimension] for c in spec["configurations"]}
    for row in res.log:  # task names instead of ids, for the figures and the reader
        row["per_task"] = {names[int(k)]: v for k, v in row["per_task"].items()}
    write_json_atomic(out / "eval_log.json", res.log)
    write_json_atomic(out / "metrics.json",
                      finetune_metrics(before, after, names, spec, res.env_steps))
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


def finetune_metrics(before: list, after: list, names: dict[int, str], spec: dict,
                     env_steps: int) -> dict:
    """SR, PT and PR (mean, std, episodes) per task and over all tasks of the generalist
    ("before") and of the fine-tuned agent at the budget ("after") on the same test episodes
    (the seeds of the periodic evaluation: they repeat its first and last rows), with two-sided
    independent-samples t-tests after vs before per task and over all tasks pooled (every
    episode of every task), and the episodes themselves."""
    def summary(eps: list) -> dict:
        tasks = sorted({e.task_id for e in eps})
        return {"all": metrics(eps).to_json(),
                "per_task": {names[t]: metrics([e for e in eps if e.task_id == t]).to_json()
                             for t in tasks}}

    tasks = sorted({e.task_id for e in before} | {e.task_id for e in after})
    tests = {names[t]: compare([e for e in after if e.task_id == t],
                               [e for e in before if e.task_id == t]) for t in tasks}
    return {"format": "endonav-pef-finetune-metrics/2", "method": spec["method"],
            "vasculature": sorted({str(c.get("vasculature")) for c in spec["configurations"]}),
            "episodes_per_evaluation": spec["eval_episodes"], "seed": spec["seed"],
            "env_factory": spec["env"]["factory"],
            "before": {"env_steps": 0, **summary(before)},
            "after": {"env_steps": int(env_steps), **summary(after)},
            "t_tests": {"per_task": tests, "all": compare(after, before)},
            "episodes": {"before": [e.to_json() for e in before],
                         "after": [e.to_json() for e in after]}}
