"""The paper's evaluation table: success rate, procedure time and path ratio per subtask.

    python -m endonav.devicesim.evaluate --dataset DIR --split {train,test} \
        --policy {random,scripted} --episodes N --json OUT

Metrics (paper, "Evaluation"): SR = % of episodes reaching the target; PT = seconds to the
target, over successful episodes; PR = 100 (d_0 - d_T) / d_0 over *failed* episodes (d along
the centerlines). Mean and standard deviation (ddof 1; NaN with fewer than two values) per
subtask; A2L's *lower branch* SR (any entry into the LCCA) is a further row. Beside SR: the
*safe* SR (success with the guidewire's tip force never above ``NavConfig.tip_force_limit_N``
and no fault) and, over all episodes, the peak wall and tip forces (N) and the worst
penetration (mm) (devicesim README, Safety metrics). Episodes come from
a fixed plan (``EpisodeSampler.schedule``): N per subtask, cycling over the split's patients and
their targets, so every policy meets the same episodes; a sub-environment that finishes a
planned episode takes the next one, and episodes past the plan are not counted.
``--split train`` evaluates the training patients on their training targets (the periodic
evaluation: no augmentation, 450 steps); ``--split test`` the split's test patients on test
targets (Train10-Test0: the same 10 patients, five other targets; Train30-Test10: ten unseen
patients, ten targets per branch).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from collections.abc import Callable

import numpy as np

from endonav.devicesim.env import NavConfig, NavVecEnv, dataset_env
from endonav.vessel_builder.regions import TASKS


def _stats(values) -> dict:
    a = np.asarray(values, dtype=np.float64)
    mean = float(a.mean()) if len(a) else math.nan
    std = float(a.std(ddof=1)) if len(a) > 1 else math.nan
    return {"mean": mean, "std": std, "n": int(len(a))}


def evaluate(policy: Callable, env: NavVecEnv, episodes: int, seed: int = 0,
             max_env_steps: int | None = None) -> dict:
    """Run ``episodes`` planned episodes per subtask; returns per task ``success_rate``,
    ``procedure_time_s``, ``path_ratio`` (each mean/std/n) and the per-episode records."""
    plan = env.sampler.schedule(episodes, seed)
    records: dict[int, dict] = {}
    obs, _ = env.reset(seed=seed, options={"episodes": plan})
    limit = max_env_steps or (len(plan) // env.num_envs + 2) * (env.max_steps + 1)
    for _ in range(limit):
        if len(records) == len(plan):
            break
        running = env.plan_index.clone()  # which planned episode each env runs (-1: none)
        obs, _, _, _, info = env.step(policy(obs, env))
        if "final_info" not in info:
            continue
        fin = {k: v.detach().cpu().numpy() for k, v in info["final_info"].items()}
        running = running.cpu().numpy()
        for e in np.flatnonzero(info["_final_info"].cpu().numpy()):
            j = int(running[e])
            if j < 0:
                continue
            ep = plan[j]
            records[j] = {"task": ep.task, "patient": env.patients[ep.patient].id,
                          "target_index": ep.target_index, "success": bool(fin["success"][e]),
                          "lower_branch": bool(fin["success_lower_branch"][e]),
                          "procedure_time_s": float(fin["procedure_time_s"][e]),
                          "path_ratio": float(fin["path_ratio"][e]),
                          "fault": bool(fin["fault"][e]),
                          "success_safe": bool(fin["success_safe"][e]),
                          "wall_force_peak_N": float(fin["wall_force_peak_N"][e]),
                          "wall_force_mean_N": float(fin["wall_force_mean_N"][e]),
                          "tip_force_peak_N": float(fin["tip_force_peak_N"][e]),
                          "time_above_force_s": float(fin["time_above_force_s"][e]),
                          "penetration_max_mm": float(fin["penetration_max_mm"][e]),
                          "initial_distance": float(fin["initial_distance"][e]),
                          "distance": float(fin["distance"][e])}
    table = {}
    rows = [records[j] for j in sorted(records)]
    for task in TASKS:
        rs = [r for r in rows if r["task"] == task]
        if not rs:
            continue
        ok = [r for r in rs if r["success"]]
        bad = [r for r in rs if not r["success"]]
        table[task] = {
            "success_rate": _stats([100.0 * r["success"] for r in rs]),
            "safe_success_rate": _stats([100.0 * r["success_safe"] for r in rs]),
            "wall_force_peak_N": _stats([r["wall_force_peak_N"] for r in rs]),
            "tip_force_peak_N": _stats([r["tip_force_peak_N"] for r in rs]),
            "time_above_force_s": _stats([r["time_above_force_s"] for r in rs]),
            "penetration_max_mm": _stats([r["penetration_max_mm"] for r in rs]),
            "procedure_time_s": _stats([r["procedure_time_s"] for r in ok]),
            "path_ratio": _stats([r["path_ratio"] for r in bad]),
            "faults": int(sum(r["fault"] for r in rs)),
            "episodes": len(rs),
        }
        if task == "A2L":
            table["A2L lower branch"] = {
                "success_rate": _stats([100.0 * r["lower_branch"] for r in rs]),
                "episodes": len(rs)}
    return {"tasks": table, "episodes": rows, "planned": len(plan), "finished": len(rows)}


def format_table(result: dict) -> str:
    def cell(st):
        if st is None or st["n"] == 0:
            return "-"
        return f"{st['mean']:.1f} +- {st['std']:.1f}" if st["n"] > 1 else f"{st['mean']:.1f}"

    def fcell(st):  # forces: three decimals (N)
        if st is None or st["n"] == 0:
            return "-"
        return f"{st['mean']:.3f}"

    lines = [f"{'task':<18}{'SR %':>16}{'safe SR %':>16}{'PT s':>16}{'PR %':>16}"
             f"{'wall N':>9}{'tip N':>9}{'faults':>8}{'n':>5}"]
    for task, row in result["tasks"].items():
        lines.append(f"{task:<18}{cell(row['success_rate']):>16}"
                     f"{cell(row.get('safe_success_rate')):>16}"
                     f"{cell(row.get('procedure_time_s')):>16}{cell(row.get('path_ratio')):>16}"
                     f"{fcell(row.get('wall_force_peak_N')):>9}"
                     f"{fcell(row.get('tip_force_peak_N')):>9}"
                     f"{row.get('faults', ''):>8}{row['episodes']:>5}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m endonav.devicesim.evaluate",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--split", choices=["train", "test"], default="test")
    ap.add_argument("--split-name", default="Train10-Test0",
                    choices=["Train10-Test0", "Train30-Test10"])
    ap.add_argument("--policy", choices=["random", "scripted"], default="scripted")
    ap.add_argument("--episodes", type=int, default=10, help="per subtask")
    ap.add_argument("--num-envs", type=int, default=5)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--devices", choices=["wire", "wire+catheter"], default="wire")
    ap.add_argument("--max-steps", type=int, default=None, help="default 450")
    ap.add_argument("--iterations", type=int, default=None,
                    help="solver iterations per substep (default SolverConfig's)")
    ap.add_argument("--solver", nargs="*", default=[], metavar="KEY=VALUE",
                    help="SolverConfig overrides, e.g. contact_filter=0.99 substeps=30")
    ap.add_argument("--tasks", nargs="*", default=None, choices=list(TASKS),
                    help="only these subtasks (default all five)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    import warp as wp

    wp.config.quiet = True
    from endonav.devicesim.scripted import RandomPolicy, ScriptedPolicy
    from endonav.devicesim.solver import SolverConfig

    overrides = list(args.solver) + ([] if args.iterations is None
                                     else [f"iterations={args.iterations}"])
    try:
        solver = SolverConfig.from_overrides(overrides)
    except ValueError as exc:
        ap.error(f"--solver: {exc}")
    configurations = None
    if args.tasks:
        from endonav.vessel_builder.dataset import Dataset

        ids = Dataset.open(args.dataset).split(args.split_name, args.split)
        configurations = [{"vasculature": p, "task": t} for p in ids for t in args.tasks]

    t0 = time.perf_counter()
    env = dataset_env(args.dataset, args.split_name, args.split, args.num_envs,
                      "eval" if args.split == "train" else "test", args.seed, args.device,
                      NavConfig(devices=args.devices, max_steps=args.max_steps, solver=solver),
                      configurations=configurations)
    policy = RandomPolicy(args.seed) if args.policy == "random" else ScriptedPolicy()
    result = evaluate(policy, env, args.episodes, args.seed)
    result.update({"policy": args.policy, "split": args.split, "split_name": args.split_name,
                   "dataset": str(args.dataset), "devices": args.devices,
                   "substeps": solver.substeps, "iterations": solver.iterations,
                   "solver": dataclasses.asdict(solver),
                   "seconds": round(time.perf_counter() - t0, 1),
                   "targets": json.loads(env.targets.to_json())})
    print(format_table(result))
    if args.json:
        keys = ("success_rate", "safe_success_rate", "procedure_time_s", "path_ratio",
                "wall_force_peak_N", "tip_force_peak_N", "time_above_force_s",
                "penetration_max_mm")
        out = {task: {k: row[k] for k in keys if k in row}
               for task, row in result["tasks"].items()}
        result["table"] = out
        with open(args.json, "w") as f:
            json.dump({**out, "_run": result}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
