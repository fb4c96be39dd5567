"""Navigation env steps per second against the raw physics, same model, same card.

    python tools/bench/env_throughput.py --device cuda:0 --envs 1024 4096 --out env.json

Every sub-environment navigates a synthetic patient (vessel_builder.synth, --patients seeds)
with the guidewire (--devices) under a constant push-and-turn action. Measured per row:

- ``physics``: the solver's captured control step alone (``wp.capture_launch``), what
  tools/bench/sim_throughput.py measures;
- ``env``: ``NavVecEnv.step`` -- action scaling, the physics step, tracked points, projection,
  the pathlength kernel, reward, success, truncation, info, autoreset of ended episodes;
- ``ratio`` = env / physics (issue 4 asks >= 0.8 at 4096 envs on the H100), and the resets per
  step (a fault truncates and resets at once, so a faulting physics costs host-side resets).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import time

import torch
import warp as wp


def card_name() -> str:
    try:
        return subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"],
                              capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "cpu"


def run(n, args, patients):
    from endonav.devicesim.env import NavConfig, NavVecEnv

    t0 = time.perf_counter()
    env = NavVecEnv(patients, n, "eval", 0, device=args.device,
                    config=NavConfig(devices=args.devices))
    build_s = time.perf_counter() - t0
    dev = wp.get_device(args.device)
    act = torch.tensor([0.5, 0.25, 0.4, 0.0], device=env.torch_device).repeat(n, 1)
    env.reset(seed=0)
    env.step(act)
    wp.synchronize_device(dev)
    # raw physics on the same state
    t0 = time.perf_counter()
    for _ in range(args.steps):
        if env._graph is not None:
            wp.capture_launch(env._graph)
        else:
            env.solver.step(env.state, env.state, env.control)
    wp.synchronize_device(dev)
    physics = n * args.steps / (time.perf_counter() - t0)
    faulty_physics = float(env._fault.float().mean())
    env.reset(seed=0)
    wp.synchronize_device(dev)
    resets = 0
    t0 = time.perf_counter()
    for _ in range(args.steps):
        _, _, te, tr, _ = env.step(act)
        resets += int((te | tr).sum())
    if dev.is_cuda:
        torch.cuda.synchronize()
    wp.synchronize_device(dev)
    full = n * args.steps / (time.perf_counter() - t0)
    row = {"envs": n, "steps": args.steps, "build_s": round(build_s, 2),
           "physics_steps_per_s": physics, "env_steps_per_s": full, "ratio": full / physics,
           "resets_per_step": resets / args.steps, "faulty_after_physics": faulty_physics}
    print(f"{n:6d} envs  physics {physics:10.1f}/s  env {full:10.1f}/s  ratio {full / physics:.3f}"
          f"  resets/step {resets / args.steps:.1f}", flush=True)
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--envs", type=int, nargs="+", default=[64, 1024, 4096])
    ap.add_argument("--devices", choices=["wire", "wire+catheter"], default="wire")
    ap.add_argument("--patients", type=int, default=2)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    wp.config.quiet = True
    wp.init()
    from endonav.devicesim.env import synthetic_patients

    patients = synthetic_patients(range(args.patients))
    rows = [run(n, args, patients) for n in args.envs]
    result = {"device": args.device, "card": card_name(), "devices": args.devices,
              "warp": wp.config.version, "torch": torch.__version__,
              "date": time.strftime("%Y-%m-%d"), "rows": rows}
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
