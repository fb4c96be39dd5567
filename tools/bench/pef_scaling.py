#!/usr/bin/env python
"""Scaling of pef's executors on one machine (issue 7, as far as one machine allows).

Runs the base layer of a pyramid (or the whole pyramid: --scope pyramid) several times, each in
a fresh experiment root, with the local executor and with the Ray executor at 1, 2, 4 ... nodes
at a time (CPU: each node asks for num_cpus/k CPUs; GPU: for 1/k of the GPU, fractional
resources, k nodes sharing one card). For each setting: wall time, speed-up and efficiency
against the 1-worker Ray run (else the local run), the nodes' own wall times, GPU utilisation
and memory sampled by `nvidia-smi -lms 500` during the setting, and whether every node's
results (checkpoint tensors, replay buffer columns, evaluation log without its timings) equal
those of the reference run with the same seeds. Prints a table and writes JSON.

    # CPU, stand-in environment (tests/tiny.toml: 2 x 2 -> base layer 4 nodes):
    python tools/bench/pef_scaling.py --workers 1 2 --out out/pef_scaling_cpu.json
    # GPU (one card), the reduced Train10 config's first 2 vasculatures (10 base nodes):
    python tools/bench/pef_scaling.py --config train10_reduced --vasculatures 2 --gpu \
        --workers 1 2 4 --local --out $OUT/scaling.json

Not a test; nothing here is asserted. A node's seed depends only on its configuration set, so
the nodes of a subset (--vasculatures N) are the same nodes (same hashes) as in the full
experiment.
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import json
import os
import platform
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve()
TINY = HERE.parents[2] / "packages" / "pef" / "tests" / "tiny.toml"


# --- GPU sampling -----------------------------------------------------------------------------
class GpuSampler:
    """`nvidia-smi --query-gpu=timestamp,utilization.gpu,memory.used -lms 500` into a CSV file
    in the background; `window(t0, t1)` summarises the samples taken between two times."""

    def __init__(self, path: str | Path, period_ms: int = 500):
        self.path = Path(path)
        self.samples: list[tuple[float, float, float]] = []
        self._proc = None
        self._thread = None
        try:
            self._proc = subprocess.Popen(
                ["nvidia-smi", "--query-gpu=utilization.gpu,memory.used",
                 "--format=csv,noheader,nounits", f"-lms={period_ms}"],
                stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        except OSError:
            return
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    @property
    def available(self) -> bool:
        return self._proc is not None

    def _read(self) -> None:
        with open(self.path, "w") as f:
            f.write("unix_time,utilization_gpu_pct,memory_used_mib\n")
            for line in self._proc.stdout:
                try:
                    util, mem = (float(x) for x in line.strip().split(",")[:2])
                except ValueError:
                    continue
                t = time.time()
                self.samples.append((t, util, mem))
                f.write(f"{t:.3f},{util:.0f},{mem:.0f}\n")
                f.flush()

    def window(self, t0: float, t1: float) -> dict | None:
        s = [x for x in self.samples if t0 <= x[0] <= t1]
        if not s:
            return None
        u, m = np.array([x[1] for x in s]), np.array([x[2] for x in s])
        return {"samples": len(s), "util_mean_pct": float(u.mean()),
                "util_p90_pct": float(np.percentile(u, 90)), "util_max_pct": float(u.max()),
                "memory_max_mib": float(m.max())}

    def close(self) -> None:
        if self._proc is not None:
            self._proc.terminate()
            try:
                self._proc.wait(5)
            except subprocess.TimeoutExpired:
                self._proc.kill()


# --- node results -----------------------------------------------------------------------------
def _tensor_items(tree, prefix=""):
    if isinstance(tree, dict):
        for k in sorted(tree):
            yield from _tensor_items(tree[k], f"{prefix}/{k}")
    elif isinstance(tree, list | tuple):
        for i, v in enumerate(tree):
            yield from _tensor_items(v, f"{prefix}/{i}")
    else:
        yield prefix, tree


def result_digest(node_dir: Path) -> dict:
    """Digests of what a node computed: checkpoint tensors, buffer columns, and the evaluation
    log without its wall-clock field (train_s)."""
    from endonav.agents.buffer import ReplayBuffer
    from endonav.agents.checkpoint import load_state

    h = hashlib.sha256()
    for name, v in _tensor_items(load_state(node_dir / "checkpoint")):
        h.update(name.encode())
        if hasattr(v, "numpy"):
            a = v.detach().cpu().contiguous().numpy()
            h.update(str(a.dtype).encode() + str(a.shape).encode() + a.tobytes())
        else:
            h.update(json.dumps(v, sort_keys=True, default=str).encode())
    ckpt = h.hexdigest()[:16]
    h = hashlib.sha256()
    buf = ReplayBuffer.load(node_dir / "buffer")
    for field in ("obs", "action", "reward", "next_obs", "terminated", "task_id"):
        a = np.ascontiguousarray(buf.column(field))
        h.update(field.encode() + a.tobytes())
    log = json.loads((node_dir / "eval_log.json").read_text())
    stripped = [{k: v for k, v in r.items() if k != "train_s"} for r in log]
    return {"checkpoint": ckpt, "buffer": h.hexdigest()[:16],
            "eval_log": hashlib.sha256(json.dumps(stripped, sort_keys=True).encode()
                                       ).hexdigest()[:16],
            "best_sr": max(r["sr"] for r in log)}


# --- the experiment ---------------------------------------------------------------------------
def load_raw(config: str) -> dict:
    from endonav.pef.experiment import config_path

    if config == "tiny":
        return tomllib.loads(TINY.read_text())
    return tomllib.loads(config_path(config).read_text())


def subset(raw: dict, vasculatures: int | None, tasks: int | None) -> dict:
    """The config with only the first `vasculatures` values of the first dimension (and the
    first `tasks` of the task dimension: changes the agent's task count, hence every hash)."""
    from endonav.pef.experiment import _values

    raw = copy.deepcopy(raw)
    dims = raw["pyramid"]["dimensions"]
    for i, d in enumerate(dims):
        vals = _values(d, d["name"], "bench")
        n = vasculatures if i == 0 else (tasks if d["name"] == raw["pyramid"].get(
            "task_dimension") else None)
        dims[i] = {"name": d["name"], "values": vals[:n] if n else vals}
    return raw


def base_nodes(exp, max_nodes: int | None = None) -> list:
    from endonav.pef.runner import unique_nodes

    return [n for n in unique_nodes(exp) if n.layer == 0][:max_nodes]


def base_jobs(exp, root: Path, device: str, threads: int, max_nodes: int | None = None):
    from endonav.pef.runner import job_for

    return [job_for(exp, n, root, device, threads) for n in base_nodes(exp, max_nodes)]


def run_setting(exp, root: Path, executor_name: str, k: int, args, sampler) -> dict:
    """One timed run in a fresh root: the base layer's jobs at once, or the whole pyramid."""
    from endonav.pef.executors import LocalExecutor, RayExecutor
    from endonav.pef.runner import run_nodes, unique_nodes

    finished: dict[str, float] = {}
    t_start = [0.0]

    def on_result(r):
        finished[r.hash] = time.time() - t_start[0]

    setup0 = time.time()
    if executor_name == "local":
        ex = LocalExecutor(on_result=on_result)
    else:
        kw = {"object_store_memory": 256 * 1024 * 1024}
        if args.gpu:
            ex = RayExecutor(num_cpus=args.num_cpus, num_gpus=args.num_gpus, gpus_per_node=1.0 / k,
                             cpus_per_node=1, on_result=on_result, init_kwargs=kw)
        else:
            ex = RayExecutor(num_cpus=args.num_cpus, num_gpus=0, gpus_per_node=0,
                             cpus_per_node=args.num_cpus / k, on_result=on_result,
                             init_kwargs=kw)
    setup_s = time.time() - setup0
    device = "cuda" if args.gpu else "cpu"
    try:
        t_start[0] = time.time()
        if args.scope == "base":
            jobs = base_jobs(exp, root, device, args.threads, args.max_nodes)
            results = (ex.run(jobs) if executor_name == "local" else ex.run_graph(jobs, {}))
            failed = {r.hash: r.error for r in results if not r.ok}
        else:
            try:
                run_nodes(exp, root, executor=ex, device=device, torch_threads=args.threads,
                          log=lambda s: None)
                failed = {}
            except Exception as err:  # RunError: keep the timings of what finished
                failed = {"run": str(err)}
        wall = time.time() - t_start[0]
    finally:
        ex.close()
    nodes = unique_nodes(exp) if args.scope == "pyramid" else base_nodes(exp, args.max_nodes)
    per_node, digests = {}, {}
    for n in nodes:
        d = root / "nodes" / n.hash
        if (d / "DONE.json").is_file():
            meta = json.loads((d / "metadata.json").read_text())
            per_node[n.hash] = {"label": n.label, "layer": n.layer, "wall_s": meta["wall_s"],
                                "env_steps": meta["env_steps"],
                                "finished_at_s": finished.get(n.hash)}
            digests[n.hash] = result_digest(d)
    base_done = [v["finished_at_s"] for v in per_node.values()
                 if v["layer"] == 0 and v["finished_at_s"] is not None]
    return {"executor": executor_name, "workers": k, "wall_s": wall, "setup_s": setup_s,
            "base_layer_wall_s": max(base_done) if base_done else None,
            "nodes": len(per_node), "failed": failed, "per_node": per_node, "digests": digests,
            "node_wall_sum_s": sum(v["wall_s"] for v in per_node.values()),
            "gpu": sampler.window(t_start[0], t_start[0] + wall) if sampler else None}


def compare(ref: dict, other: dict) -> dict:
    keys = sorted(set(ref["digests"]) | set(other["digests"]))
    same = [h for h in keys if ref["digests"].get(h) == other["digests"].get(h)]
    diff = {h: {f: [ref["digests"].get(h, {}).get(f), other["digests"].get(h, {}).get(f)]
                for f in ("checkpoint", "buffer", "eval_log", "best_sr")
                if ref["digests"].get(h, {}).get(f) != other["digests"].get(h, {}).get(f)}
            for h in keys if h not in same}
    return {"equal_nodes": len(same), "nodes": len(keys), "differences": diff}


def table(rows: list[dict], ref: dict) -> str:
    out = ["| executor | nodes at a time | nodes | wall (s) | base layer (s) | speed-up | "
           "efficiency | GPU util mean / p90 (%) | GPU mem max (MiB) | results equal to ref |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        sp = ref["wall_s"] / r["wall_s"] if r["wall_s"] else float("nan")
        g = r.get("gpu") or {}
        util = (f"{g['util_mean_pct']:.0f} / {g['util_p90_pct']:.0f}" if g else "-")
        mem = f"{g['memory_max_mib']:.0f}" if g else "-"
        eq = r.get("equal_to_ref", {})
        out.append(f"| {r['executor']} | {r['workers']} | {r['nodes']} | {r['wall_s']:.1f} | "
                   f"{(r['base_layer_wall_s'] or 0):.1f} | {sp:.2f} | {sp / r['workers']:.2f} | "
                   f"{util} | {mem} | {eq.get('equal_nodes', '-')}/{eq.get('nodes', '-')} |")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="tiny",
                    help="'tiny' (tests/tiny.toml, stand-in env), a shipped config or a TOML")
    ap.add_argument("--vasculatures", type=int, help="keep the first N vasculatures")
    ap.add_argument("--tasks", type=int, help="keep the first N tasks (changes every hash)")
    ap.add_argument("--overrides", help="a JSON file of config overrides (merged in first)")
    ap.add_argument("--steps", type=int, help="override [training] steps (and eval_interval)")
    ap.add_argument("--workers", type=int, nargs="*", default=[1, 2],
                    help="Ray settings, run in this order (the 1-worker one is the reference)")
    ap.add_argument("--max-nodes", type=int, help="base scope: only the first N base nodes")
    ap.add_argument("--local", action="store_true", help="also run the local executor (last)")
    ap.add_argument("--gpu", action="store_true", help="nodes on cuda, 1/k GPU each")
    ap.add_argument("--num-cpus", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--num-gpus", type=int, default=1,
                    help="GPUs Ray may use (--gpu): k nodes per GPU run on all of them")
    ap.add_argument("--threads", type=int, default=1, help="torch threads per node")
    ap.add_argument("--scope", choices=("base", "pyramid"), default="base")
    ap.add_argument("--deadline", type=float, default=None,
                    help="skip settings that would end later than this many seconds from now")
    ap.add_argument("--root", help="where the experiment roots go (default: a temp dir)")
    ap.add_argument("--reference-root", help="an earlier run's root with the same nodes: "
                    "compare against its node results too")
    ap.add_argument("--gpu-log", help="nvidia-smi samples CSV (default: next to --out)")
    ap.add_argument("--out", help="JSON results")
    args = ap.parse_args(argv)
    os.environ.setdefault("PYTHONHASHSEED", "0")
    os.environ.setdefault("OMP_NUM_THREADS", "1")

    from endonav.pef.experiment import experiment_from_dict

    raw = load_raw(args.config)
    if args.overrides:
        from endonav.pef.experiment import _merge

        raw = _merge(raw, json.loads(Path(args.overrides).read_text()))
    if args.vasculatures or args.tasks:
        raw = subset(raw, args.vasculatures, args.tasks)
    if args.steps:
        raw["training"]["steps"] = args.steps
        raw["training"]["eval_interval"] = args.steps
    if not args.gpu:
        raw.setdefault("env", {}).setdefault("kwargs", {})
        if raw["env"]["kwargs"].get("device") == "cuda":
            raw["env"]["kwargs"]["device"] = "cpu"
    exp = experiment_from_dict(raw, path=args.config)
    t_begin = time.time()
    base = Path(args.root) if args.root else Path(tempfile.mkdtemp(prefix="pef-scaling-"))
    base.mkdir(parents=True, exist_ok=True)
    gpu_log = args.gpu_log or (str(Path(args.out).with_suffix(".gpu.csv")) if args.out
                               else str(base / "gpu.csv"))
    sampler = GpuSampler(gpu_log) if args.gpu else None
    settings = [("ray", k) for k in args.workers] + ([("local", 1)] if args.local else [])
    rows: list[dict] = []
    est = None  # seconds a 1-worker setting took: later settings are estimated from it
    for name, k in settings:
        if args.deadline is not None and est is not None:
            left = args.deadline - (time.time() - t_begin)
            if est / k + 15 > left:
                print(f"skipping {name} x{k}: about {est / k + 15:.0f} s needed, {left:.0f} left",
                      flush=True)
                continue
        root = base / f"{name}-{k}"
        print(f"running {name} with {k} node(s) at a time -> {root}", flush=True)
        r = run_setting(exp, root, name, k, args, sampler)
        rows.append(r)
        if est is None or (name == "ray" and k == 1):
            est = r["wall_s"] * k
        print(f"  wall {r['wall_s']:.1f} s, {r['nodes']} nodes, failed {len(r['failed'])}",
              flush=True)
    if sampler:
        sampler.close()
    if not rows:
        print("no setting ran", file=sys.stderr)
        return 1
    ref = next((r for r in rows if r["executor"] == "ray" and r["workers"] == 1), rows[0])
    for r in rows:
        r["equal_to_ref"] = compare(ref, r)
    external = None
    if args.reference_root:
        ext = {"digests": {}}
        for h in ref["digests"]:
            d = Path(args.reference_root) / "nodes" / h
            if (d / "DONE.json").is_file():
                ext["digests"][h] = result_digest(d)
        external = {f"{r['executor']}-{r['workers']}": compare(ext, r) for r in rows}
    doc = {"config": args.config, "scope": args.scope, "vasculatures": args.vasculatures,
           "steps_per_node": int(raw["training"]["steps"]), "gpu": args.gpu,
           "card": _card() if args.gpu else None, "cpus": os.cpu_count(),
           "num_cpus_for_ray": args.num_cpus, "host": platform.node(),
           "load_average": os.getloadavg(),
           "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
           "reference": f"{ref['executor']} x{ref['workers']}", "settings": rows,
           "equal_to_reference_root": external, "command": " ".join(sys.argv)}
    print(table(rows, ref))
    if external:
        print("against", args.reference_root, json.dumps(
            {k: f"{v['equal_nodes']}/{v['nodes']}" for k, v in external.items()}))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(doc, indent=1))
    return 0


def _card() -> str | None:
    try:
        return subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"],
                              capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.TimeoutExpired):
        return None


if __name__ == "__main__":
    sys.exit(main())
