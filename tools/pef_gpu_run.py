#!/usr/bin/env python
"""One GPU command for issues 6 and 7: the reduced Train10-Test0 pyramid on the navigation
environment, its evaluation and report, the throughput figures behind the paper-scale
projection, and the executor-scaling measurement, each phase inside a wall-clock budget, with
everything that comes back written under --out.

    python tools/pef_gpu_run.py --out $OUT --budget 420
    python tools/pef_gpu_run.py --out $OUT --summarize      # after a kill: what finished

Phases:
  probe      card, packages; builds one base node's environments twice (the first build
             compiles the Warp kernels) and times the parts of a node's loop for the reduced
             agent and for the paper's (TD-MPC2 5M, batch 1024, MPPI 512 x 6, UTD 1): env step,
             MPPI act, gradient update; throughput = n / (t_env + t_act + n * utd * t_update)
  pyramid    `train10_reduced` (56 nodes) with the Ray executor, --parallel nodes sharing the
             GPU (1/k GPU each), or the local executor (--executor local or no Ray); the step
             budget per node is the config's unless --fit picks one from the probe's timings
  evaluate   final evaluation (test split) and report (report.md, figures)
  scaling    tools/bench/pef_scaling.py on the first 2 vasculatures' base nodes (10 nodes, the
             same hashes as in the pyramid) at 1, 2, 4 nodes per GPU (Ray) and local, compared
             with the pyramid's own nodes
GPU utilisation is sampled with nvidia-smi every 500 ms throughout (gpu_util.csv).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import shutil
import subprocess
import sys
import time
import traceback
from pathlib import Path

T0 = time.time()
REPO = Path(__file__).resolve().parents[1]
CONFIG = "train10_reduced"
STEP_MENU = (384, 768, 1536, 3072, 6144, 12288)


def log(msg: str, out: Path | None = None) -> None:
    line = f"[{time.time() - T0:6.1f} s] {msg}"
    print(line, flush=True)
    if out is not None:
        with open(out / "log.txt", "a") as f:
            f.write(line + "\n")


def card() -> str:
    try:
        return subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"],
                              capture_output=True, text=True, timeout=20).stdout.strip()
    except (OSError, subprocess.TimeoutExpired):
        return "no nvidia-smi"


def load_bench():
    spec = importlib.util.spec_from_file_location("pef_scaling",
                                                  REPO / "tools" / "bench" / "pef_scaling.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# --- probe: the parts of a node's loop ----------------------------------------------------------
def _sync():
    import torch

    if torch.cuda.is_available():
        torch.cuda.synchronize()


def time_loop_parts(exp, node, num_envs: int, device: str, agent_table: dict | None = None,
                    reps: int = 10) -> dict:
    """Seconds per env step, per MPPI act and per gradient update for `node`'s environment and
    agent (or the agent config `agent_table`) at `num_envs` environments."""
    import numpy as np
    import torch

    from endonav.pef import agent as agents
    from endonav.pef.envs import make_env

    tr = node.spec["training"]
    kind = node.spec["agent"]["kind"]
    table = agent_table if agent_table is not None else node.spec["agent"]["config"]
    t = time.time()
    env = make_env(exp.env_factory, node.spec["configurations"], "train", 0, num_envs,
                   exp.env_kwargs)
    build_s = time.time() - t
    obs_dim = env.single_observation_space.shape[0]
    act_dim = env.single_action_space.shape[0]
    cfg = agents.agent_config(kind, table)
    agent = agents.build_agent(kind, cfg, obs_dim, act_dim, tr["episode_length"],
                               torch.device(device))
    rng = np.random.default_rng(0)
    obs, info = env.reset(seed=0)
    task = np.asarray(info["task_id"])
    st = agent.new_acting_state(num_envs)
    first = np.ones(num_envs, bool)
    for _ in range(2):  # warm-up (CUDA graph capture of this plan shape, kernels)
        a = agent.act(obs, first, st, task=task)
        obs, *_ = env.step(a)
        first[:] = False
    _sync()
    t = time.time()
    for _ in range(reps):
        a = agent.act(obs, first, st, task=task)
    _sync()
    act_s = (time.time() - t) / reps
    t = time.time()
    for _ in range(reps):
        obs, *_ = env.step(rng.uniform(-1, 1, (num_envs, act_dim)).astype(np.float32))
    _sync()
    env_s = (time.time() - t) / reps
    env.close()
    # a replay of random transitions (an update's cost does not depend on the values)
    buf = agents.new_buffer(agent, 4096, 0)
    n_fake, length = 32, max(40, cfg.batch_size // 32 + 8)
    o = rng.normal(size=(n_fake, obs_dim)).astype(np.float32)
    for i in range(length):
        o2 = rng.normal(size=(n_fake, obs_dim)).astype(np.float32)
        buf.add(o, rng.uniform(-1, 1, (n_fake, act_dim)).astype(np.float32),
                rng.normal(size=n_fake).astype(np.float32), o2, np.zeros(n_fake, bool),
                np.full(n_fake, i == length - 1),
                task_id=rng.integers(0, max(1, cfg.num_tasks), n_fake))
        o = o2
    for _ in range(6):  # warm-up and graph capture
        agent.update(buf)
    _sync()
    t = time.time()
    for _ in range(reps):
        agent.update(buf)
    _sync()
    upd_s = (time.time() - t) / reps
    utd = float(cfg.utd)
    rate = num_envs / (env_s + act_s + num_envs * utd * upd_s)
    return {"num_envs": num_envs, "env_build_s": build_s, "env_step_s": env_s, "act_s": act_s,
            "update_s": upd_s, "utd": utd, "batch_size": cfg.batch_size,
            "params": sum(p.numel() for p in agent.model.parameters())
            if hasattr(agent, "model") else None, "env_steps_per_s": rate}


def probe(exp, args, out: Path) -> dict:
    import torch

    from endonav.pef.experiment import load_experiment
    from endonav.pef.runner import unique_nodes

    res: dict = {"card": card(), "torch": torch.__version__, "cuda": torch.cuda.is_available(),
                 "python": platform.python_version(), "host_cpus": os.cpu_count()}
    try:
        import ray

        res["ray"] = ray.__version__
    except ImportError as err:
        res["ray"] = f"missing ({err})"
    import warp

    res["warp"] = warp.__version__
    base = next(n for n in unique_nodes(exp) if n.layer == 0)
    n = int(base.spec["training"]["num_envs"])
    device = "cuda" if torch.cuda.is_available() else "cpu"
    t = time.time()
    res["reduced_first"] = time_loop_parts(exp, base, n, device, reps=3)  # compiles kernels
    res["first_call_s"] = time.time() - t
    log(f"probe: first build+loop parts {res['first_call_s']:.1f} s", out)
    res["reduced"] = time_loop_parts(exp, base, n, device)
    log(f"probe reduced: {json.dumps(res['reduced'])}", out)
    # the paper's agent on the same environment (train10_test0's agent table)
    paper_exp = load_experiment("train10_test0")
    paper = paper_exp.agent_for(paper_exp.methods[0])["config"]
    for ne in args.paper_envs if res["cuda"] else ():  # the 5M model is too slow for a CPU check
        try:
            res[f"paper_{ne}"] = time_loop_parts(exp, base, ne, device, agent_table=paper, reps=5)
            log(f"probe paper model, {ne} env(s): {json.dumps(res[f'paper_{ne}'])}", out)
        except Exception as err:  # keep going: the pyramid matters more
            res[f"paper_{ne}"] = {"error": f"{type(err).__name__}: {err}"}
            log(f"probe paper model failed: {traceback.format_exc(limit=3)}", out)
    return res


def node_seconds(parts: dict, steps: int, tr: dict, eval_steps: int, build_s: float) -> float:
    """A base node's expected wall time from the probe's parts (eval envs step like training
    ones; every evaluation episode runs to the limit, as a failing policy does)."""
    n = int(tr["num_envs"])
    control = steps / n
    updates = steps * parts["utd"] + int(tr.get("pretrain_updates") or 0)
    evals = max(1, steps // int(tr["eval_interval"]))
    return (2 * build_s + control * (parts["env_step_s"] + parts["act_s"])
            + updates * parts["update_s"] + evals * eval_steps * (parts["env_step_s"]
                                                                  + parts["act_s"]))


# --- the pyramid --------------------------------------------------------------------------------
def open_executor(args, out: Path, on_result):
    """The Ray executor (k nodes sharing the GPU) if Ray starts, else the local one."""
    from endonav.pef.executors import LocalExecutor, RayExecutor

    if args.executor == "ray":
        try:
            import torch

            gpus = 1 if torch.cuda.is_available() else 0
            ex = RayExecutor(num_cpus=os.cpu_count(), num_gpus=gpus,
                             gpus_per_node=1.0 / args.parallel if gpus else 0,
                             cpus_per_node=1 if gpus else os.cpu_count() / args.parallel,
                             on_result=on_result,
                             init_kwargs={"object_store_memory": 1024 ** 3})
            return ex, "ray", args.parallel
        except Exception as err:  # noqa: BLE001 - any failure to start Ray: run locally
            log(f"Ray did not start ({type(err).__name__}: {err}); local executor", out)
    return LocalExecutor(on_result=on_result), "local", 1


def run_pyramid(exp, root: Path, ex, executor_name: str, k: int, out: Path, sampler,
                finished: dict, clock: list) -> dict:
    from endonav.pef.runner import RunError, run_nodes, unique_nodes

    nodes = {n.hash: n for n in unique_nodes(exp)}
    clock[0] = time.time()
    t_start = clock[0]
    error = None
    try:
        res = run_nodes(exp, root, executor=ex, device="auto", torch_threads=1,
                        log=lambda s: None)
        trained = len(res.trained)
    except RunError as err:
        error, trained = str(err), None
    finally:
        ex.close()
    wall = time.time() - t_start
    layer_done = {}
    for h, t in finished.items():
        li = nodes[h].layer if h in nodes else -1
        layer_done[li] = max(layer_done.get(li, 0.0), t)
    return {"executor": executor_name, "parallel": k, "wall_s": wall, "trained": trained,
            "error": error, "layer_finished_at_s": {str(k_): v for k_, v in
                                                   sorted(layer_done.items())},
            "gpu": sampler.window(t_start, t_start + wall) if sampler else None}


def pyramid_seconds(parts: dict, steps: int, tr: dict, eval_steps: int, k_eff: float,
                    eval_tasks: int = 5, patients: int = 10) -> float:
    """The pyramid's expected wall time: 50 base nodes k_eff at a time, then one round of
    the 5 specialists and the generalist (each builds its environments over 10 patients),
    then the final evaluation (per task: one test env over the patients, to the limit)."""
    trn = dict(tr, eval_interval=steps)
    build = parts["env_build_s"]
    base = node_seconds(parts, steps, trn, eval_steps, build)
    upper = node_seconds(parts, steps, trn, eval_steps, build * patients)
    final = eval_tasks * (build * patients + eval_steps * (parts["env_step_s"] + parts["act_s"]))
    return 50 * base / k_eff + 2 * upper + final


def summarize(exp, root: Path, out: Path) -> dict:
    """Node rows (status, SR, wall, steps/s) and the evaluation table, from the root's files."""
    from endonav.pef.runner import status

    rows = status(exp, root, verify=False) if root.exists() else []
    doc = {"nodes": rows,
           "done": sum(r["status"] == "done" for r in rows), "total": len(rows)}
    ev = root / "evaluations" / "pef.json"
    if ev.is_file():
        e = json.loads(ev.read_text())
        doc["evaluation"] = {"metrics": e["metrics"], "wall_s": e["wall_s"], "device": e["device"]}
    rep = root / "report" / "report.md"
    if rep.is_file():
        shutil.copyfile(rep, out / "report.md")
    fig = root / "report" / "figures" / "training_curves.png"
    if fig.is_file():
        shutil.copyfile(fig, out / "training_curves.png")
    return doc


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--root", default="/tmp/pef-runs/train10_reduced")
    ap.add_argument("--budget", type=float, default=420.0, help="seconds for everything")
    ap.add_argument("--executor", choices=("ray", "local"), default="ray")
    ap.add_argument("--parallel", type=int, default=8, help="Ray: nodes sharing the GPU")
    ap.add_argument("--fit", type=float, default=None,
                    help="pick the per-node step budget so the pyramid should take this many s")
    ap.add_argument("--steps", type=int, default=None, help="per-node step budget override")
    ap.add_argument("--scaling-workers", type=int, nargs="+", default=[1, 4, 2])
    ap.add_argument("--scaling-nodes", type=int, default=8, help="base nodes per setting")
    ap.add_argument("--scaling-local", type=int, default=1, help="0: no local setting")
    ap.add_argument("--paper-envs", type=int, nargs="*", default=[1, 32],
                    help="environment counts of the paper-model probe")
    ap.add_argument("--scaling-reserve", type=float, default=120.0,
                    help="seconds --fit leaves for the scaling phase")
    ap.add_argument("--skip", nargs="*", default=[], help="phases to skip")
    ap.add_argument("--summarize", action="store_true", help="only write summary.json")
    ap.add_argument("--smoke", action="store_true",
                    help="CPU check of the whole script: 1 vasculature x 2 tasks, tiny budgets")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("PYTHONHASHSEED", "0")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from endonav.pef.experiment import load_experiment

    state_f = out / "summary.json"
    state = json.loads(state_f.read_text()) if state_f.is_file() else {}
    overrides = state.get("overrides", {})
    if not args.summarize:
        overrides = {}
        if args.smoke:
            overrides = {
                "env": {"kwargs": {"device": "cpu", "eval_steps": 20}},
                "pyramid": {"dimensions": [{"name": "vasculature", "values": ["patient_001"]},
                                           {"name": "task", "values": ["A1", "A2L"]}]},
                "training": {"steps": 64, "eval_interval": 64, "num_envs": 4,
                             "eval_num_envs": 2, "eval_episodes": 2, "pretrain_updates": 2},
                "agents": {"tdmpc2": {"batch_size": 16, "seed_steps": 32}},
                "evaluation": {"episodes": 2, "num_envs": 2}}
        if args.steps:
            overrides.setdefault("training", {}).update(steps=args.steps,
                                                        eval_interval=args.steps)
    exp = load_experiment(CONFIG, overrides or None)
    root = Path(args.root)

    def save():
        state["overrides"] = overrides
        state["elapsed_s"] = time.time() - T0
        state_f.write_text(json.dumps(state, indent=1, default=str))

    if args.summarize:
        state["result"] = summarize(exp, root, out)
        save()
        log(f"summary: {state['result']['done']}/{state['result']['total']} nodes done", out)
        return 0

    bench = load_bench()
    sampler = bench.GpuSampler(out / "gpu_util.csv")
    state.update(date_utc=time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
                 command=" ".join(sys.argv), card=card(), budget_s=args.budget)
    log(f"card: {state['card']}", out)
    save()
    try:
        if "probe" not in args.skip:
            try:
                state["probe"] = probe(exp, args, out)
            except Exception:
                import dataclasses

                from endonav.agents.config import TDMPC2Config

                if "cuda_graph" not in {f.name for f in dataclasses.fields(TDMPC2Config)}:
                    raise
                log(f"probe failed, again without CUDA graphs: {traceback.format_exc(limit=4)}",
                    out)
                overrides.setdefault("agents", {}).setdefault("tdmpc2", {})["cuda_graph"] = False
                exp = load_experiment(CONFIG, overrides)
                state["probe"] = probe(exp, args, out)
            save()
        finished: dict[str, float] = {}
        clock = [time.time()]
        plan = {n.hash: n for n in exp.plan()}

        def on_result(r):
            finished[r.hash] = time.time() - clock[0]
            n = plan.get(r.hash)
            sm = r.summary or {}
            log(f"  {'ok' if r.ok else 'FAILED'} L{n.layer if n else '?'} "
                f"{n.label if n else r.hash} at {finished[r.hash]:.1f} s"
                + (f": SR {sm.get('best_sr', 0):.0f}%, {sm.get('wall_s', 0):.1f} s" if r.ok
                   else f": {(r.error or '').strip().splitlines()[-1:]}"), out)

        ex, ex_name, k = open_executor(args, out, on_result)
        state["executor"] = {"name": ex_name, "parallel": k}
        if args.fit and "probe" in state and not args.steps and not args.smoke:
            tr = exp.plan()[0].spec["training"]
            parts = state["probe"]["reduced"]
            eval_steps = int(exp.env_kwargs.get("eval_steps", 100))
            k_eff = max(1.0, k / 2)
            target = min(args.fit, args.budget - (time.time() - T0) - args.scaling_reserve - 20)
            best = STEP_MENU[0]
            for st in STEP_MENU:
                est = pyramid_seconds(parts, st, tr, eval_steps, k_eff)
                log(f"fit: {st} steps/node -> about {est:.0f} s (target {target:.0f} s)", out)
                if est <= target:
                    best = st
            overrides.setdefault("training", {}).update(steps=best, eval_interval=best)
            seed = int(exp.plan()[0].spec["agent"]["config"].get("seed_steps") or 0)
            if seed > best // 2:  # leave half of a node's budget to the policy
                overrides.setdefault("agents", {}).setdefault("tdmpc2", {})["seed_steps"] = (
                    best // 2)
            exp = load_experiment(CONFIG, overrides)
            plan.clear()
            plan.update({n.hash: n for n in exp.plan()})
            state["fit"] = {"steps": best, "target_s": target, "k_eff": k_eff}
            log(f"fit: {best} env steps per node", out)
        state["config_used"] = {
            "config": CONFIG, "overrides": overrides,
            "training": exp.plan()[0].spec["training"], "env": [exp.env_factory, exp.env_kwargs],
            "agent": exp.plan()[0].spec["agent"]}
        save()
        if "pyramid" not in args.skip:
            log(f"pyramid: {len(exp.plan())} nodes, executor {ex_name} x{k}", out)
            state["pyramid"] = run_pyramid(exp, root, ex, ex_name, k, out, sampler, finished,
                                           clock)
            log(f"pyramid: {state['pyramid']['wall_s']:.1f} s, error: "
                f"{state['pyramid']['error']}", out)
            save()
        else:
            ex.close()
        if "evaluate" not in args.skip and not (state.get("pyramid") or {}).get("error"):
            from endonav.pef.report import build_report
            from endonav.pef.runner import evaluate, load_evaluations

            t = time.time()
            evaluate(exp, root, device="auto", log=lambda s: log(s, out))
            state["evaluate_s"] = time.time() - t
            build_report(exp, root, load_evaluations(root, exp))
            state["report_s"] = time.time() - t - state["evaluate_s"]
            save()
        left = args.budget - (time.time() - T0)
        if "scaling" not in args.skip and left > 60:
            log(f"scaling: {left:.0f} s left", out)
            workers = args.scaling_workers if state["executor"]["name"] == "ray" else []
            cmd = ["--config", CONFIG, "--vasculatures", "1" if args.smoke else "2",
                   "--max-nodes", str(args.scaling_nodes), "--workers", *map(str, workers),
                   *(["--local"] if args.scaling_local else []), "--threads", "1",
                   "--deadline", str(left - 10), "--root", "/tmp/pef-scaling",
                   "--reference-root", str(root), "--out", str(out / "scaling.json"),
                   "--gpu-log", str(out / "scaling_gpu.csv")]
            if overrides:
                ov = Path("/tmp/pef-scaling-overrides.json")
                ov.write_text(json.dumps(overrides))
                cmd += ["--overrides", str(ov)]
            import torch

            if torch.cuda.is_available():
                cmd.append("--gpu")
            sampler.close()  # the benchmark samples on its own
            sampler = None
            bench.main(cmd)
    except Exception:
        state["error"] = traceback.format_exc(limit=6)
        log(f"error: {state['error']}", out)
    finally:
        if sampler:
            sampler.close()
        state["result"] = summarize(exp, root, out)
        save()
        log(f"done: {state['result']['done']}/{state['result']['total']} nodes", out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
