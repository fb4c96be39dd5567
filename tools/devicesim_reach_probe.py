"""Is a subtask reachable at all in the simulator? Random open-loop actions from its start.

    python tools/devicesim_reach_probe.py --patient patient_001 --task A2L --envs 64 --steps 150 \
        [--devices wire|wire+catheter] [--dataset out/ds40] [--json OUT]

Runs ``--envs`` copies of one (patient, subtask) of the Train10-Test0 test split on the CPU,
each with its own random actions (all four action numbers uniform in [-1, 1], redrawn every
``--hold`` control steps; the wire's push drawn from [-0.4, 1] so that the devices advance on
average), autoreset as in training, and reports which branches each environment's wire tip
ever visited, the successes and the faults. The scripted policy (``endonav.devicesim.scripted``)
answers "can a sensible policy do it"; this answers "does any motion get there", without the
policy's assumptions. Experiment code for the A2L / A2R question (devicesim README).
"""

from __future__ import annotations

import argparse
import json
import time
from collections import Counter

import numpy as np
import torch


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", default="out/ds40")
    ap.add_argument("--patient", default="patient_001")
    ap.add_argument("--task", default="A2L", choices=["A1", "A2L", "A2R", "A3L", "A3R"])
    ap.add_argument("--devices", default="wire", choices=["wire", "wire+catheter"])
    ap.add_argument("--envs", type=int, default=64)
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--hold", type=int, default=5, help="control steps per random draw")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--solver", nargs="*", default=[], metavar="KEY=VALUE",
                    help="SolverConfig overrides, e.g. length_passes=6 substeps=30")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    import warp as wp

    wp.config.quiet = True
    from endonav.devicesim.env import NavConfig, dataset_env
    from endonav.devicesim.solver import SolverConfig

    try:
        solver = SolverConfig.from_overrides(args.solver)
    except ValueError as exc:
        ap.error(f"--solver: {exc}")
    over = {k: getattr(solver, k) for k in (kv.partition("=")[0] for kv in args.solver)}
    n = args.envs
    env = dataset_env(args.dataset, "Train10-Test0", "test", n, "test", 0, "cpu",
                      NavConfig(devices=args.devices, max_steps=args.steps,
                                solver=solver),
                      configurations=[{"vasculature": args.patient, "task": args.task}] * n)
    names = [nm for g in env.graphs for nm in g.branch_names]
    env.reset(seed=0)
    rng = np.random.default_rng(args.seed)
    visited = [set() for _ in range(n)]
    successes = faults = episodes = 0
    t0 = time.time()
    a = np.zeros((n, env.single_action_space.shape[0]), np.float32)
    for k in range(args.steps):
        if k % args.hold == 0:
            a = rng.uniform(-1.0, 1.0, a.shape).astype(np.float32)
            a[:, 0] = rng.uniform(-0.4, 1.0, n)
        _, _, term, trunc, info = env.step(torch.as_tensor(a))
        for e in range(n):
            visited[e].add(names[int(env._loc_branch[e])])
        done = (term | trunc).numpy()
        if done.any():
            episodes += int(done.sum())
            successes += int(term.numpy().sum())
            faults += int(np.asarray(info["final_info"]["fault"])[done].sum())
    counts = Counter(b for s in visited for b in s)
    res = {"patient": args.patient, "task": args.task, "devices": args.devices, "envs": n,
           "solver": over,
           "steps": args.steps, "hold": args.hold, "seed": args.seed,
           "wall_s": round(time.time() - t0, 1), "episodes_ended": episodes,
           "successes": successes, "faults": faults,
           "envs_whose_tip_visited": dict(counts.most_common())}
    print(json.dumps(res, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
