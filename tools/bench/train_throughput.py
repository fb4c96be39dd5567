"""Training throughput of one node: environment steps per second of the shared training loop
*including* planning and gradient updates, on the wire + catheter pair in real patients.

    python tools/bench/train_throughput.py --data out/ds40-lite --num-envs 1 64 256 1024 \
        --algo tdmpc2 sac --seconds 30 --out bench_train.json [--device cuda]

TD-MPC2 is the paper's (5M parameters, MPPI 512 samples x 6 iterations, 64 elites, horizon 3,
adaptive horizon, LSTM embedder, episodic head) at the batch size and UTD given by
`--batch` / `--utd` (the UTD counts updates per env step summed over environments); SAC is the
agents' default SAC-LSTM at the same UTD. Each row first fills the replay with random actions
(`--warmup` vector steps, untimed), then runs the loop (act, env step, replay insertion, updates)
for `--seconds` and counts env steps. The table goes to stdout, rows and the card to --out.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from train_nav import NAV_TDMPC2, configurations, factory  # noqa: E402

from endonav.agents.buffer import ReplayBuffer  # noqa: E402
from endonav.agents.config import SACConfig, TDMPC2Config  # noqa: E402
from endonav.agents.loop import LoopSettings, TorchVecEnv, TrainingLoop  # noqa: E402
from endonav.agents.train import make_agent  # noqa: E402


def measure(args, algo: str, n: int) -> dict:
    configs = configurations(args.data, "Train10-Test0", [args.task], None)
    env = factory(args.data)(configs, "train", 0, n, dataset=args.data, device=args.device,
                             devices=args.devices)
    if algo == "tdmpc2":
        cfg = TDMPC2Config.for_model_size(5, **{**NAV_TDMPC2, "adaptive_horizon": True,
                                                "batch_size": args.batch, "utd": args.utd,
                                                "amp": args.amp})
    else:
        cfg = SACConfig(utd=args.utd, batch_size=args.batch)
    tenv = TorchVecEnv(env, args.device)
    agent = make_agent(algo, tenv.obs_dim, tenv.action_dim, 200, cfg, args.device)
    buf = ReplayBuffer(tenv.obs_dim, tenv.action_dim, 1_000_000, args.device)
    warm = args.warmup * n
    s = LoopSettings(steps=10**12, eval_interval=10**12, seed_steps=warm, pretrain_updates=4,
                     utd=args.utd)
    loop = TrainingLoop(agent, tenv, buf, s, 0)
    loop.run(until=warm + 3 * n)  # random fill, then compile/capture the plan and update graphs
    if args.device.startswith("cuda"):
        torch.cuda.synchronize()
    t0, steps0, upd0 = time.time(), loop.state.env_steps, loop.state.updates
    while time.time() - t0 < args.seconds:
        loop.run(until=loop.state.env_steps + n)
    if args.device.startswith("cuda"):
        torch.cuda.synchronize()
    wall = time.time() - t0
    steps = loop.state.env_steps - steps0
    row = {"algo": algo, "num_envs": n, "env_steps_per_s": steps / wall,
           "updates_per_s": (loop.state.updates - upd0) / wall, "batch_size": args.batch,
           "utd": args.utd, "seconds": wall, "amp": args.amp if algo == "tdmpc2" else None}
    env.close()
    return row


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True)
    p.add_argument("--task", default="A1")
    p.add_argument("--num-envs", type=int, nargs="+", default=[1, 64, 256, 1024])
    p.add_argument("--algo", nargs="+", default=["tdmpc2", "sac"])
    p.add_argument("--seconds", type=float, default=30.0)
    p.add_argument("--warmup", type=int, default=30, help="random vector steps before timing")
    p.add_argument("--batch", type=int, default=NAV_TDMPC2["batch_size"])
    p.add_argument("--utd", type=float, default=NAV_TDMPC2["utd"])
    p.add_argument("--amp", default="off")
    p.add_argument("--devices", default="wire+catheter")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    card = torch.cuda.get_device_name() if args.device.startswith("cuda") else "cpu"
    rows = []
    print(f"card {card}; {args.devices}; batch {args.batch}, utd {args.utd}", flush=True)
    print(f"{'algo':>7} {'envs':>6} {'env steps/s':>12} {'updates/s':>10}", flush=True)
    for algo in args.algo:
        for n in args.num_envs:
            r = measure(args, algo, n)
            rows.append(r)
            print(f"{algo:>7} {n:>6} {r['env_steps_per_s']:>12.1f} {r['updates_per_s']:>10.1f}",
                  flush=True)
            if args.out:
                Path(args.out).write_text(json.dumps({"card": card, "devices": args.devices,
                                                      "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
