"""Measure pef's node training loop throughput (environment steps per second, acting with
MPPI and updating at UTD 1) with the paper's TD-MPC2 (5M parameters, batch 1024, MPPI 512
samples x 6 iterations, horizon 3) on the stand-in environment, whose own step costs nothing:
an upper bound for a node's rate before the guidewire simulation is added.

    python tools/pef_throughput.py --seconds 45 --num-envs 1 16 [--device cuda]
"""

from __future__ import annotations

import argparse
import json

import torch

from endonav.pef.cli import measure_throughput
from endonav.pef.experiment import load_experiment
from endonav.pef.provenance import device_name

PAPER_AGENT = {"model_size": 5, "batch_size": 1024, "buffer_size": 10_000_000,
               "seed_steps": 1000}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--seconds", type=float, default=45.0)
    p.add_argument("--num-envs", type=int, nargs="+", default=[1])
    p.add_argument("--device", default="auto")
    p.add_argument("--adaptive-horizon", action="store_true")
    args = p.parse_args()
    rows = []
    for n in args.num_envs:
        agent = {**PAPER_AGENT, "adaptive_horizon": args.adaptive_horizon}
        exp = load_experiment("demo", overrides={
            "agents": {"tdmpc2": agent}, "training": {"num_envs": n},
            "env": {"kwargs": {"train_steps": 200, "eval_steps": 450}}})
        exp.agents["tdmpc2"] = agent  # replace the demo's tiny agent whole
        rate = measure_throughput(exp, seconds=args.seconds, device=args.device)
        rows.append({"num_envs": n, "env_steps_per_s": rate})
        print(json.dumps(rows[-1]), flush=True)
    dev = torch.device("cuda" if args.device == "auto" and torch.cuda.is_available() else
                       ("cpu" if args.device == "auto" else args.device))
    print(json.dumps({"device": device_name(dev), "torch": torch.__version__, "rows": rows}))


if __name__ == "__main__":
    main()
