#!/usr/bin/env python
"""Speed of endonav.agents' TD-MPC2 on one GPU (issue 5's benchmark; not a test).

    PYTHONPATH=packages/agents/src python tools/bench/agents_speed.py --out results.json

Measures, for the paper's 5M model (obs 18 and action 4: endonav's navigation task shapes):
  1. gradient updates per second at batch 1024, horizon 3 (eager, torch.compile, and
     torch.compile with CUDA graphs; with and without the LSTM embedder; fp32 and TF32 matmuls);
  2. MPPI time per control step (512 samples, 6 iterations, 64 elites, 24 policy trajectories,
     horizon 3) for 1, 64 and 1024 environments at once;
  3. environment steps per second of the whole training loop at UTD 1 (plan, step, store,
     update), on a null environment of the same shapes, so the figure is the agent's alone.
Each section stops early rather than overrun --budget seconds in total.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import time

import numpy as np
import torch

from endonav.agents.buffer import ReplayBuffer
from endonav.agents.config import TDMPC2Config
from endonav.agents.tdmpc2 import TDMPC2

OBS, ACT, EP_LEN = 18, 4, 200


def card_name() -> str:
    try:
        return subprocess.run(
            ["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return torch.cuda.get_device_name() if torch.cuda.is_available() else platform.processor()


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def synthetic_buffer(n: int, device) -> ReplayBuffer:
    buf = ReplayBuffer(OBS, ACT, capacity=n, device=device, seed=0)
    rng = np.random.default_rng(0)
    envs = 50
    for _ in range(n // envs):
        o = rng.normal(size=(envs, OBS)).astype(np.float32)
        buf.add(
            o,
            rng.uniform(-1, 1, (envs, ACT)),
            rng.normal(size=envs),
            o,
            np.zeros(envs, bool),
            np.zeros(envs, bool),
        )
        if buf._stage_len.max() == EP_LEN:
            buf.flush()
    return buf


def bench_updates(cfg, buf, device, warmup, iters):
    agent = TDMPC2(cfg, OBS, ACT, EP_LEN, device)
    t0 = time.perf_counter()
    for _ in range(warmup):
        agent.update(buf)
    sync(device)
    warm_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(iters):
        out = agent.update(buf)
    sync(device)
    dt = time.perf_counter() - t0
    return {
        "updates_per_s": iters / dt,
        "warmup_s": warm_s,
        "iters": iters,
        "total_loss": float(out["total_loss"]),
        "params": agent.model.total_params,
    }


def bench_mppi(cfg, device, num_envs, iters):
    agent = TDMPC2(cfg, OBS, ACT, EP_LEN, device)
    state = agent.new_acting_state(num_envs)
    obs = np.random.default_rng(0).normal(size=(num_envs, OBS)).astype(np.float32)
    first = np.ones(num_envs, bool)
    for _ in range(3):
        agent.act(obs, first, state)
        first[:] = False
    sync(device)
    t0 = time.perf_counter()
    for _ in range(iters):
        agent.act(obs, first, state)
    sync(device)
    return {
        "num_envs": num_envs,
        "ms_per_control_step": 1e3 * (time.perf_counter() - t0) / iters,
        "mean_horizon": float(state.last_horizon.float().mean()),
    }


def bench_loop(cfg, device, steps):
    """act -> (null) env step -> store -> one update, as the trainer does at UTD 1."""
    agent = TDMPC2(cfg, OBS, ACT, EP_LEN, device)
    buf = synthetic_buffer(20_000, device)
    state = agent.new_acting_state(1)
    rng = np.random.default_rng(1)
    obs, first, t = rng.normal(size=(1, OBS)).astype(np.float32), np.ones(1, bool), 0
    for i in range(steps + 20):
        if i == 20:
            sync(device)
            t0 = time.perf_counter()
        a = agent.act(obs, first, state)
        nxt = rng.normal(size=(1, OBS)).astype(np.float32)
        t += 1
        end = np.array([t % EP_LEN == 0])
        buf.add(obs, a, rng.normal(size=1), nxt, np.zeros(1, bool), end)
        agent.update(buf)
        obs, first = nxt, end
    sync(device)
    return {"env_steps_per_s": steps / (time.perf_counter() - t0), "steps": steps, "utd": 1}


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--out", default="agents_speed.json")
    p.add_argument("--budget", type=float, default=300.0, help="seconds for everything")
    p.add_argument("--iters", type=int, default=200)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--quick", action="store_true", help="tiny settings (a CPU smoke test)")
    args = p.parse_args()
    device = torch.device(args.device)
    start = time.perf_counter()
    res = {"device": card_name(), "torch": torch.__version__, "sections": {}}

    def left():
        return args.budget - (time.perf_counter() - start)

    def save():
        with open(args.out, "w") as f:
            json.dump(res, f, indent=1)
        print(json.dumps(res["sections"], indent=1), flush=True)

    base = TDMPC2Config()  # the paper's 5M model, batch 1024, horizon 3, LSTM embedder
    iters, warm = args.iters, 20
    if args.quick:
        base = base.replace(
            enc_dim=32,
            mlp_dim=32,
            latent_dim=32,
            batch_size=32,
            num_samples=64,
            num_elites=8,
            num_pi_trajs=4,
        )
        iters, warm = 5, 2
    buf = synthetic_buffer(20_000, device)
    ups = res["sections"].setdefault("updates", {})
    variants = [
        ("eager_fp32_lstm", {}, "highest"),
        ("eager_tf32_lstm", {}, "high"),
        ("compile_cudagraphs_tf32_lstm", {"compile": True}, "high"),
        ("eager_tf32_nolstm", {"lstm_dim": 0}, "high"),
        ("compile_cudagraphs_fp32_lstm", {"compile": True}, "highest"),
    ]
    for i, (name, change, precision) in enumerate(variants):
        if left() < (150 if i < 3 else 200):  # leave time for MPPI and the loop
            ups[name] = "skipped (time budget)"
            continue
        torch.set_float32_matmul_precision(precision)
        try:
            ups[name] = bench_updates(
                base.replace(**change),
                buf,
                device,
                warm * (5 if change.get("compile") else 1),
                iters,
            )
        except Exception as err:  # report and carry on with the rest
            ups[name] = f"failed: {type(err).__name__}: {str(err)[:300]}"
        save()
    torch.set_float32_matmul_precision("high")
    mp = res["sections"].setdefault("mppi", {})
    for n in (1, 64, 1024):
        if left() < 20:
            mp[str(n)] = "skipped (time budget)"
            continue
        mp[str(n)] = bench_mppi(base, device, n, 20 if n < 1024 else 5)
        save()
    if left() > 20:
        res["sections"]["training_loop"] = bench_loop(base, device, 100 if not args.quick else 5)
    res["wall_s"] = time.perf_counter() - start
    save()


if __name__ == "__main__":
    main()
