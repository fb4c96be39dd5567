"""Running an experiment: the node graph in waves (a node runs once its parents are done),
resumable; the final evaluation of every method; progress and status.

Rerunning after a crash, a kill -9 or an edited later layer trains only nodes that are missing,
fail their checksums, or are stale (a parent was retrained since); a node cut while training
with `checkpoint_interval` set continues from its last segment (see node.py)."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch

from . import agent as agents
from .envs import make_env
from .evaluation import Episode, metrics, run_episodes
from .executors import JobResult, LocalExecutor
from .experiment import Experiment, PlannedNode
from .hashing import digest, seed_from
from .node import NodeStore, write_json_atomic
from .provenance import code_version, device_name


class RunError(RuntimeError):
    """Some nodes failed; the finished ones are kept and a rerun resumes from them."""


@dataclass
class RunResult:
    trained: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    blocked: list[str] = field(default_factory=list)
    wall_s: float = 0.0


def unique_nodes(exp: Experiment) -> list[PlannedNode]:
    """The plan with nodes shared between methods (same hash) listed once."""
    seen, out = set(), []
    for n in exp.plan():
        if n.hash not in seen:
            seen.add(n.hash)
            out.append(n)
    return out


def waves(nodes: list[PlannedNode]) -> list[list[PlannedNode]]:
    """Nodes grouped by depth: wave k holds the nodes whose parents are all in earlier waves."""
    depth: dict[str, int] = {}
    for n in nodes:  # the plan lists parents first
        depth[n.hash] = 1 + max((depth[p] for p in n.parents), default=-1)
    out: list[list[PlannedNode]] = [[] for _ in range(max(depth.values(), default=-1) + 1)]
    for n in nodes:
        out[depth[n.hash]].append(n)
    return out


def job_for(exp: Experiment, node: PlannedNode, root: Path, device: str = "auto",
            torch_threads: int = 0) -> dict:
    return {"spec": node.spec, "hash": node.hash, "root": str(root),
            "label": f"{node.method} L{node.layer} {node.label}", "device": device,
            "torch_threads": torch_threads}


def run_nodes(exp: Experiment, root: str | Path, executor=None, device: str = "auto",
              torch_threads: int = 0, log: Callable[[str], None] = print) -> RunResult:
    """Train every node of every method that is not already done."""
    if exp.has_placeholders:
        raise RunError(f"{exp.path}: a dimension's dataset is not built yet (placeholder "
                       "values); build it with `vessel-builder dataset` first")
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    (root / "experiment.toml").write_text(exp.source)
    executor = executor or LocalExecutor()
    store = NodeStore(root)
    nodes = unique_nodes(exp)
    write_json_atomic(root / "plan.json", [
        {"method": n.method, "layer": n.layer, "index": n.index, "label": n.label,
         "hash": n.hash, "parents": n.parents, "steps": n.steps} for n in nodes])
    res, t0 = RunResult(), time.time()
    bad: set[str] = set()
    if executor_runs_graphs(executor):
        _run_graph(exp, nodes, store, executor, root, device, torch_threads, res, bad, log)
    for k, wave in enumerate([] if executor_runs_graphs(executor) else waves(nodes)):
        jobs = []
        for n in wave:
            if any(p in bad for p in n.parents):
                res.blocked.append(n.hash)
                bad.add(n.hash)
                continue
            st = store.state(n.hash, n.parents)
            if st.status == "done":
                res.skipped.append(n.hash)
                continue
            if st.status in ("corrupt", "stale"):
                log(f"retraining {n.method} L{n.layer} {n.label} [{n.hash}]: {st.reason}")
            jobs.append(job_for(exp, n, root, device, torch_threads))
        if not jobs:
            continue
        log(f"wave {k}: training {len(jobs)} node(s) with the {executor.name} executor")
        for r in executor.run(jobs):
            _record(res, r, bad, log)
    res.wall_s = time.time() - t0
    if res.failed:
        msg = "\n".join(f"  {h}: {e.strip().splitlines()[-1]}" for h, e in res.failed.items())
        raise RunError(f"{len(res.failed)} node(s) failed ({len(res.blocked)} blocked behind "
                       f"them); finished nodes are kept, rerun to resume:\n{msg}")
    return res


def executor_runs_graphs(executor) -> bool:
    return bool(getattr(executor, "runs_graphs", False))


def _run_graph(exp, nodes, store, executor, root, device, torch_threads, res, bad, log):
    """Submit the whole graph at once: a node starts as soon as its own parents are done (not
    the whole previous layer). A node that is done now but has an ancestor to train is
    submitted too: when it runs, train_node finds it done or, if that ancestor changed, stale."""
    todo, deps = [], {}
    for n in nodes:  # parents first
        st = store.state(n.hash, n.parents)
        if st.status == "done" and not any(p in deps for p in n.parents):
            res.skipped.append(n.hash)
            continue
        if st.status in ("corrupt", "stale"):
            log(f"retraining {n.method} L{n.layer} {n.label} [{n.hash}]: {st.reason}")
        deps[n.hash] = [p for p in n.parents if p in deps or p in {m.hash for m in todo}]
        todo.append(n)
    if not todo:
        return
    log(f"training up to {len(todo)} node(s) as a task graph with the {executor.name} executor")
    jobs = [job_for(exp, n, root, device, torch_threads) for n in todo]
    for r in executor.run_graph(jobs, deps):
        _record(res, r, bad, log)


def _record(res: RunResult, r: JobResult, bad: set[str], log) -> None:
    if r.blocked:
        res.blocked.append(r.hash)
        bad.add(r.hash)
        return
    if not r.ok:
        res.failed[r.hash] = r.error
        bad.add(r.hash)
        log(f"node {r.hash} failed:\n{r.error}")
        return
    (res.trained if r.summary.get("trained") else res.skipped).append(r.hash)
    s = r.summary
    log(f"  done {s['label']} [{r.hash}]: best SR {s['best_sr']:.1f}% at {s['best_at']} steps, "
        f"{s['env_steps']} steps in {s['wall_s']:.1f} s")


# --- status ---------------------------------------------------------------------------------------
def status(exp: Experiment, root: str | Path, verify: bool = False) -> list[dict]:
    store = NodeStore(root)
    rows = []
    for n in unique_nodes(exp):
        st = store.state(n.hash, n.parents, verify=verify)
        row = {"method": n.method, "layer": n.layer, "label": n.label, "hash": n.hash,
               "status": st.status, "reason": st.reason, "steps": n.steps}
        if st.progress is not None:  # running, or pending with a resumable checkpoint
            row["progress"] = st.progress.get("env_steps", 0) / max(n.steps, 1)
        if st.status == "done":
            meta = json.loads((store.path(n.hash) / "metadata.json").read_text())
            row.update(best_sr=meta["best_sr"], env_steps_per_s=meta["env_steps_per_s"],
                       wall_s=meta["wall_s"])
        rows.append(row)
    return rows


# --- final evaluation ---------------------------------------------------------------------------
def final_node(exp: Experiment, method: str) -> PlannedNode:
    return next(n for n in exp.plan() if n.method == method and n.final)


def task_groups(exp: Experiment) -> dict[str, list]:
    """Test configurations grouped by task (the task dimension's value), in declared order."""
    pyr = exp.test_pyramid()
    if pyr.task_dimension is None:
        return {"all": pyr.base_configurations()}
    i = pyr.names.index(pyr.task_dimension)
    groups: dict[str, list] = {v: [] for v in pyr.dimensions[i].values}
    for c in pyr.base_configurations():
        groups[c[i]].append(c)
    return groups


def evaluate(exp: Experiment, root: str | Path, device: str = "auto",
             methods: list[str] | None = None, log: Callable[[str], None] = print) -> dict:
    """Evaluate each method's final agent on the test configurations, task by task, with the
    same seeds (so the same targets) for every method. Results are cached by a digest of the
    node's outputs and the evaluation settings."""
    root = Path(root)
    store = NodeStore(root)
    out_dir = root / "evaluations"
    out_dir.mkdir(parents=True, exist_ok=True)
    dev = torch.device("cuda" if device == "auto" and torch.cuda.is_available() else
                       ("cpu" if device == "auto" else device))
    ev = exp.evaluation
    pyr = exp.test_pyramid()
    groups = task_groups(exp)
    results = {}
    for m in exp.methods:
        if methods and m.name not in methods:
            continue
        node = final_node(exp, m.name)
        bad = store.verify(node.hash)
        if bad:
            raise RunError(f"method {m.name}: final node {node.hash} is not usable ({bad}); "
                           "run `pef run` first")
        key = digest({"node": store.output_digest(node.hash), "evaluation": ev,
                      "values": [list(d.values) for d in pyr.dimensions],
                      "env": [exp.env_factory, exp.env_kwargs], "seed": exp.seed})
        path = out_dir / f"{m.name}.json"
        if path.is_file() and json.loads(path.read_text()).get("key") == key:
            results[m.name] = path
            continue
        agent, _ = agents.load_checkpoint(store.path(node.hash) / "checkpoint", dev)
        t0 = time.time()
        episodes, per_task = {}, {}
        for task, configs in groups.items():
            seed = seed_from(exp.seed, "test", task)
            torch.manual_seed(seed)
            env = make_env(exp.env_factory, [pyr.env_configuration(c) for c in configs],
                           ev["split"], seed, int(ev["num_envs"]), exp.env_kwargs)
            eps = run_episodes(agent, env, int(ev["episodes"]), seed)
            env.close()
            episodes[task] = [e.to_json() for e in eps]
            per_task[task] = metrics(eps).to_json()
        doc = {"key": key, "method": m.name, "label": m.label, "node": node.hash,
               "episodes": episodes, "metrics": per_task, "evaluation": ev,
               "wall_s": time.time() - t0, "device": device_name(dev),
               "code_version": code_version()}
        write_json_atomic(path, doc)
        log(f"evaluated {m.name}: " + ", ".join(
            f"{t} SR {v['sr']:.0f}%" for t, v in per_task.items()))
        results[m.name] = path
    return results


def load_evaluations(root: str | Path, exp: Experiment) -> dict[str, dict]:
    out = {}
    for m in exp.methods:
        p = Path(root) / "evaluations" / f"{m.name}.json"
        if p.is_file():
            doc = json.loads(p.read_text())
            doc["episodes"] = {t: [Episode.from_json(e) for e in v]
                               for t, v in doc["episodes"].items()}
            out[m.name] = doc
    return out
