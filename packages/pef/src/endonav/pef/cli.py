"""pef: run, inspect, evaluate and report Progressive Experience Fusion experiments.

    pef run CONFIG [--root DIR] [--executor local|ray] [--ray-address A] [--dry-run]
    pef status CONFIG [--root DIR] [--verify]
    pef evaluate CONFIG [--root DIR]
    pef report CONFIG [--root DIR]
    pef finetune CONFIG --vasculature ID|FILE [--side all|left|right] [--steps N] [--minutes M]
    pef configs                 (list the shipped configs)

CONFIG is a shipped config name (demo, train10_test0, train30_test10) or a TOML file. The
experiment root defaults to runs/<experiment name> in the current directory. A reader that
stops early (`pef status CONFIG --json | head -1`) ends the command quietly, exit status 1."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from .experiment import ExperimentError, load_experiment, shipped_configs
from .runner import RunError, evaluate, load_evaluations, run_nodes, status, unique_nodes, waves


def _root(args, exp) -> Path:
    return Path(args.root) if args.root else Path("runs") / exp.name


class _Console:
    """rich output without markup surprises: node hashes in [brackets] are printed as is."""

    def __init__(self):
        from rich.console import Console

        self._c = Console(highlight=False, soft_wrap=True)

    def print(self, *objs, **kw):
        from rich.markup import escape

        self._c.print(*(escape(o) if isinstance(o, str) else o for o in objs), **kw)


def _console():
    return _Console()


def measure_throughput(exp, seconds: float = 5.0, device: str = "auto") -> float:
    """Environment steps per second of a node's training loop (acting with the first method's
    agent, one update per step at its UTD), measured on this machine for `seconds`."""
    import numpy as np
    import torch

    from . import agent as agents
    from .envs import make_env

    if device == "cpu" or (device == "auto" and not torch.cuda.is_available()):
        torch.set_num_threads(1)  # as nodes train on the CPU
    m = exp.methods[0]
    node = next(n for n in exp.plan() if n.method == m.name)
    tr = node.spec["training"]
    env = make_env(exp.env_factory, node.spec["configurations"], "train", 0, tr["num_envs"],
                   exp.env_kwargs)
    dev = torch.device("cuda" if device == "auto" and torch.cuda.is_available() else
                       ("cpu" if device == "auto" else device))
    kind = node.spec["agent"]["kind"]
    cfg = agents.agent_config(kind, node.spec["agent"]["config"])
    agent = agents.build_agent(kind, cfg, env.single_observation_space.shape[0],
                               env.single_action_space.shape[0], tr["episode_length"], dev)
    buf = agents.new_buffer(agent, 100_000, 0)
    obs, info = env.reset(seed=0)
    st = agent.new_acting_state(env.num_envs)
    first = np.ones(env.num_envs, bool)
    multi = agents.uses_task(agent)
    steps, t0, due = 0, None, 0.0
    while t0 is None or time.time() - t0 < seconds:
        a = agent.act(obs, first, st, task=np.asarray(info["task_id"]) if multi else None)
        nxt, r, term, trunc, info2 = env.step(a)
        ended = np.asarray(term) | np.asarray(trunc)
        succ = np.array(nxt, copy=True)
        if ended.any():
            succ[ended] = np.asarray(info2["final_obs"])[ended]
        buf.add(obs, a, r, succ, term, trunc, task_id=np.asarray(info["task_id"]))
        obs, first, info = nxt, ended, info2
        if len(buf) >= cfg.batch_size:
            due += cfg.utd * env.num_envs
            for _ in range(int(due)):
                agent.update(buf)
            due -= int(due)
            if t0 is None:  # start the clock once updates run
                t0 = time.time()
                steps = 0
        steps += env.num_envs
        if t0 is None and steps > 50 * cfg.batch_size:
            t0 = time.time()
    env.close()
    return steps / (time.time() - t0)


def cmd_run(args) -> int:
    exp = load_experiment(args.config)
    root = _root(args, exp)
    con = _console()
    if args.dry_run:
        return dry_run(exp, root, args, con)
    executor = None
    if args.executor == "ray":
        import torch

        from .executors import RayExecutor

        gpus = args.gpus_per_node
        if gpus is None:
            gpus = 1.0 if torch.cuda.is_available() else 0.0
        executor = RayExecutor(address=args.ray_address, gpus_per_node=gpus,
                               cpus_per_node=args.cpus_per_node)
    try:
        res = run_nodes(exp, root, executor, device=args.device, torch_threads=args.threads,
                        log=con.print)
    finally:
        if executor is not None:
            executor.close()
    con.print(f"nodes: {len(res.trained)} trained, {len(res.skipped)} already done "
              f"({res.wall_s:.0f} s)")
    if args.no_report:
        return 0
    evaluate(exp, root, device=args.device, log=con.print)
    return _report(exp, root, con)


def dry_run(exp, root, args, con) -> int:
    from .node import NodeStore

    nodes = unique_nodes(exp)
    store = NodeStore(root)
    total = sum(n.steps for n in nodes)
    todo = [n for n in nodes if store.state(n.hash, n.parents, verify=False).status != "done"]
    con.print(f"{exp.name} ({exp.path}), root {root}")
    for m in exp.methods:
        mine = [n for n in nodes if n.method == m.name]
        top = max(n.layer for n in mine)
        sizes = [sum(1 for n in mine if n.layer == li) for li in range(top + 1)]
        con.print(f"method {m.name} ({m.kind}, {m.agent}): layer sizes "
                  f"{tuple(sizes)}, {len(mine)} nodes")
        for n in mine:
            parents = f" <- {len(n.parents)} parents" if n.parents else ""
            con.print(f"  L{n.layer} [{n.hash}] {n.label}: {len(n.spec['configurations'])} "
                      f"configurations, {n.steps:.3g} steps{parents}")
    rate = args.throughput
    if rate is None:
        try:
            rate = measure_throughput(exp, seconds=args.measure_seconds, device=args.device)
            con.print(f"measured throughput: {rate:.1f} env steps/s on this machine")
        except Exception as err:  # e.g. the environment's package is not built yet
            con.print(f"throughput not measured ({type(err).__name__}: {err}); pass --throughput")
    todo_steps = sum(n.steps for n in todo)
    con.print(f"total: {len(nodes)} nodes, {total:.4g} environment steps "
              f"({len(todo)} nodes, {todo_steps:.4g} steps still to train)")
    if rate:
        serial = todo_steps / rate
        parallel = 0.0
        for w in waves(todo):  # a wave's nodes share the workers; the next wave waits for it
            steps = [n.steps for n in w]
            parallel += max(max(steps), sum(steps) / args.workers) / rate
        con.print(f"projected: {serial / 3600:.2f} h on one worker, about {parallel / 3600:.2f} h "
                  f"on {args.workers} workers (stopping at 100% SR shortens both)")
    return 0


def _report(exp, root, con) -> int:
    from .report import build_report, environment_description, markdown_table, metric_table

    evals = load_evaluations(root, exp)
    paths = build_report(exp, root, evals)
    tasks = list(next(iter(evals.values()))["metrics"])
    header, rows, bold = metric_table(evals, tasks, "sr", "max")
    con.print(f"produced by {environment_description(exp.env_factory, exp.env_kwargs)}; "
              f"1 training run per method (seed {exp.seed}); Mean pools all episodes")
    con.print("Success rate (%):")
    print(markdown_table(header, rows, bold))
    for k, p in paths.items():
        con.print(f"{k}: {p}")
    return 0


def cmd_status(args) -> int:
    exp = load_experiment(args.config)
    root = _root(args, exp)
    rows = status(exp, root, verify=args.verify)
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    from rich.table import Table

    t = Table(title=f"{exp.name} ({root})")
    for c in ("method", "layer", "node", "hash", "status", "detail"):
        t.add_column(c)
    for r in rows:
        detail = r["reason"]
        if r["status"] == "running":
            detail = f"{100 * r['progress']:.0f}% of {r['steps']:.3g} steps"
        elif r["status"] == "done":
            detail = f"best SR {r['best_sr']:.0f}%, {r['env_steps_per_s']:.1f} steps/s"
        t.add_row(r["method"], str(r["layer"]), r["label"], r["hash"], r["status"], detail)
    con = _console()
    con.print(t)
    counts = {s: sum(r["status"] == s for r in rows) for s in
              ("done", "running", "pending", "stale", "corrupt")}
    con.print(", ".join(f"{v} {k}" for k, v in counts.items()))
    return 0


def cmd_evaluate(args) -> int:
    exp = load_experiment(args.config)
    evaluate(exp, _root(args, exp), device=args.device, log=_console().print)
    return 0


def cmd_report(args) -> int:
    exp = load_experiment(args.config)
    return _report(exp, _root(args, exp), _console())


def cmd_finetune(args) -> int:
    from .finetune import finetune

    exp = load_experiment(args.config)
    con = _console()
    out = finetune(exp, _root(args, exp), args.vasculature, side=args.side, steps=args.steps,
                   minutes=args.minutes, eval_interval=args.eval_interval,
                   eval_episodes=args.eval_episodes, method=args.method, device=args.device,
                   log=con.print)
    log = json.loads((out / "eval_log.json").read_text())
    tasks = list(log[0]["per_task"])
    print("| steps | SR (%) | " + " | ".join(tasks) + " |")
    print("|---|---|" + "---|" * len(tasks))
    for r in log:
        print(f"| {r['env_steps']} | {r['sr']:.1f} | " + " | ".join(
            f"{r['per_task'][t]['sr']:.1f}" for t in tasks) + " |")
    con.print(f"outputs: {out} (metrics.json, sr_vs_steps.png, sr_heatmap.png, checkpoint/, "
              "final_checkpoint/)")
    return 0


def cmd_configs(args) -> int:
    for name in shipped_configs():
        print(name)
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="pef", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)

    def common(sp):
        sp.add_argument("config", help="shipped config name or TOML file")
        sp.add_argument("--root", default=None, help="experiment folder (runs/<name>)")
        sp.add_argument("--device", default="auto", help="auto, cpu or cuda[:i]")

    r = sub.add_parser("run", help="train the pyramid and baselines, evaluate, report")
    common(r)
    r.add_argument("--executor", choices=["local", "ray"], default="local")
    r.add_argument("--ray-address", default=None, help="Ray cluster (default: start a local one)")
    r.add_argument("--gpus-per-node", type=float, default=None,
                   help="GPUs per node task (default: 1 if CUDA is available, else 0)")
    r.add_argument("--cpus-per-node", type=float, default=1.0)
    r.add_argument("--threads", type=int, default=0, help="torch threads per node (0: default)")
    r.add_argument("--dry-run", action="store_true", help="print the node graph, steps, time")
    r.add_argument("--throughput", type=float, default=None, help="env steps/s for --dry-run")
    r.add_argument("--measure-seconds", type=float, default=5.0)
    r.add_argument("--workers", type=int, default=1, help="parallel workers for --dry-run")
    r.add_argument("--no-report", action="store_true", help="train only")
    r.set_defaults(fn=cmd_run)
    s = sub.add_parser("status", help="nodes done, running, pending (with progress)")
    common(s)
    s.add_argument("--verify", action="store_true", help="check every checksum")
    s.add_argument("--json", action="store_true")
    s.set_defaults(fn=cmd_status)
    e = sub.add_parser("evaluate", help="evaluate every method's final agent on the test split")
    common(e)
    e.set_defaults(fn=cmd_evaluate)
    rep = sub.add_parser("report", help="tables (Markdown, LaTeX) and figures")
    common(rep)
    rep.set_defaults(fn=cmd_report)
    f = sub.add_parser("finetune", help="fine-tune a copy of the generalist on one vasculature")
    common(f)
    f.add_argument("--vasculature", required=True,
                   help="a dataset patient id, a vessel-builder .usd/.usda/.usdc file or a "
                        "folder of 3D Slicer *.mrk.json curves")
    f.add_argument("--side", choices=["all", "left", "right"], default="all",
                   help="left: A1, A2L, A3L; right: A1, A2R, A3R")
    f.add_argument("--steps", type=int, default=None, help="step budget (default 1e5)")
    f.add_argument("--minutes", type=float, default=None, help="training wall-clock budget")
    f.add_argument("--eval-interval", type=int, default=None, help="default 1e4 steps")
    f.add_argument("--eval-episodes", type=int, default=None, help="default 50")
    f.add_argument("--method", default=None,
                   help="whose generalist (default: [finetune] method, else the first pyramid "
                        "method with the adaptive horizon, else the first pyramid method)")
    f.set_defaults(fn=cmd_finetune)
    c = sub.add_parser("configs", help="list the shipped configs")
    c.set_defaults(fn=cmd_configs)
    args = p.parse_args(argv)
    try:
        rc = args.fn(args)
        sys.stdout.flush()  # a closed pipe shows here, inside the handler, not at exit
        return rc
    except BrokenPipeError:
        _quiet_stdout()
        return 1
    except (ExperimentError, RunError, ValueError, RuntimeError) as err:
        print(f"pef: {err}", file=sys.stderr)
        return 1


def _quiet_stdout() -> None:
    """The reader of stdout has gone (``pef status --json | head -1``): point stdout at devnull
    so that the interpreter's last flush at exit finds nothing to write and prints no
    traceback (Python docs, signal module, "Note on SIGPIPE")."""
    import os

    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError, AttributeError):  # stdout without a file descriptor
        pass


if __name__ == "__main__":
    sys.exit(main())
