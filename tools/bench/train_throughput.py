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

`--set KEY=VALUE` overrides the TD-MPC2 config (e.g. `amp=bf16`, `adaptive_horizon=false`,
`num_samples=256`); `--tf32` lets float32 matmuls use tensor cores. `--profile S` then runs the
loop S more seconds with a device synchronisation around each phase (planning, env step,
replay insertion, updates) and reports each phase's milliseconds per vector step: a breakdown
of where the time goes (the synchronisations cost a little overlap, so the phases sum to
slightly more than the unprofiled step).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from train_nav import NAV_TDMPC2, STAND_IN, configurations, factory  # noqa: E402

from endonav.agents.buffer import ReplayBuffer  # noqa: E402
from endonav.agents.config import SACConfig, TDMPC2Config  # noqa: E402
from endonav.agents.loop import LoopSettings, TorchVecEnv, TrainingLoop  # noqa: E402
from endonav.agents.train import _parse_overrides, make_agent  # noqa: E402


class PhaseTimer:
    """Wraps callables so that each call is timed between two device synchronisations."""

    def __init__(self, device: str) -> None:
        self.cuda = device.startswith("cuda")
        self.total: dict[str, float] = {}
        self.on = False

    def wrap(self, name: str, fn):
        def timed(*a, **k):
            if not self.on:
                return fn(*a, **k)
            self.sync()
            t = time.perf_counter()
            out = fn(*a, **k)
            self.sync()
            self.total[name] = self.total.get(name, 0.0) + time.perf_counter() - t
            return out
        return timed

    def sync(self) -> None:
        if self.cuda:
            torch.cuda.synchronize()


def measure(args, algo: str, n: int) -> dict:
    configs = configurations(args.data, "Train10-Test0", [args.task], None)
    kw = {} if args.data == STAND_IN else {"dataset": args.data, "device": args.device,
                                           "devices": args.devices}
    env = factory(args.data)(configs, "train", 0, n, **kw)
    if algo == "tdmpc2":
        cfg = TDMPC2Config.for_model_size(5, **{**NAV_TDMPC2, "adaptive_horizon": True,
                                                "batch_size": args.batch, "utd": args.utd,
                                                "amp": args.amp})
        cfg = _parse_overrides(args.set, cfg)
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
           "utd": args.utd, "seconds": wall, "amp": cfg.amp if algo == "tdmpc2" else None,
           "set": list(args.set) if algo == "tdmpc2" else [], "tf32": args.tf32}
    if args.profile > 0:
        row["profile_ms_per_vector_step"] = profile(loop, agent, tenv, buf, n, args)
    env.close()
    return row


def profile(loop, agent, tenv, buf, n: int, args) -> dict:
    """Milliseconds per vector step of each phase (module docstring)."""
    timer = PhaseTimer(args.device)
    agent.act = timer.wrap("plan", agent.act)
    agent.update = timer.wrap("update", agent.update)
    tenv.step = timer.wrap("env", tenv.step)
    buf.add = timer.wrap("insert", buf.add)
    timer.sync()
    timer.on = True
    t0, steps0 = time.perf_counter(), loop.state.env_steps
    while time.perf_counter() - t0 < args.profile:
        loop.run(until=loop.state.env_steps + n)
    timer.sync()
    vec = max((loop.state.env_steps - steps0) // n, 1)
    out = {k: 1e3 * v / vec for k, v in timer.total.items()}
    out["step"] = 1e3 * (time.perf_counter() - t0) / vec
    out["other"] = out["step"] - sum(v for k, v in out.items() if k != "step")
    return out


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
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="TD-MPC2 config overrides")
    p.add_argument("--tf32", action="store_true", help="float32 matmuls on tensor cores")
    p.add_argument("--profile", type=float, default=0.0, metavar="S",
                   help="then S seconds of per-phase timing")
    p.add_argument("--devices", default="wire+catheter")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    torch.backends.cuda.matmul.allow_tf32 = args.tf32
    torch.backends.cudnn.allow_tf32 = args.tf32
    card = torch.cuda.get_device_name() if args.device.startswith("cuda") else "cpu"
    rows = []
    print(f"card {card}; {args.devices}; batch {args.batch}, utd {args.utd}; amp {args.amp}, "
          f"tf32 {args.tf32}, set {' '.join(args.set) or '-'}", flush=True)
    print(f"{'algo':>7} {'envs':>6} {'env steps/s':>12} {'updates/s':>10}", flush=True)
    for algo in args.algo:
        for n in args.num_envs:
            r = measure(args, algo, n)
            rows.append(r)
            prof = r.get("profile_ms_per_vector_step")
            phases = "" if not prof else "  ms/vector step: " + ", ".join(
                f"{k} {v:.1f}" for k, v in prof.items())
            print(f"{algo:>7} {n:>6} {r['env_steps_per_s']:>12.1f} {r['updates_per_s']:>10.1f}"
                  f"{phases}", flush=True)
            if args.out:
                Path(args.out).write_text(json.dumps({"card": card, "devices": args.devices,
                                                      "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
