"""Train one TD-MPC2 (or SAC) agent on navigation subtasks with N parallel environments through
the shared training loop, resumably, and write its learning curve.

    python tools/train_nav.py --data out/ds40-lite --task A1 --num-envs 1024 \
        --out runs/a1 --minutes 8 [--device cuda] [--set batch_size=4096 ...]

The configurations are (vasculature, task) pairs over the training vasculatures of
`--split` (Train10-Test0: ten patients); training episodes use augmentation and the 200-step
timeout, evaluations the held-out test targets and the 450-step limit (the paper's protocol).
`--data` is a vessel-builder dataset or its lite copy (tools/pef_patient_cache.py). A run
checkpoints at the end of every segment (`--segment` env steps: agent, optimisers, replay,
loop counters, RNG) into OUT/checkpoint and continues from there when started again with the
same OUT, so a run spread over several calls gives the run an uninterrupted call would.
`--minutes` bounds this call's training time (the run stops at a segment end past it).
OUT/curve.json holds every evaluation (SR, PT, PR, training-episode SR and return) against env
steps and training seconds; tools/plot_nav_curves.py draws it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import torch

from endonav.agents.buffer import ReplayBuffer, _atomic_dir
from endonav.agents.checkpoint import load_state, save_state
from endonav.agents.train import _parse_overrides, check_config, make_agent
from endonav.agents.config import SACConfig, TDMPC2Config
from endonav.pef.training import LoopSettings, make_loop

TASKS = ("A1", "A2L", "A2R", "A3L", "A3R")
# the paper's TD-MPC2 (5M, MPPI 512 x 6, H 3) with the episodic head; batch and UTD chosen for
# thousands of envs (the same samples per env step at a much lower update count)
NAV_TDMPC2 = {"episodic": True, "batch_size": 4096, "utd": 1 / 64, "seed_steps": 20_000,
              "buffer_size": 4_000_000, "amp": "bf16"}


STAND_IN = "stand-in"  # --data value: pef's 2D point-reaching stand-in (ten vasculatures)


def configurations(data: str, split: str, tasks: list[str], count: int | None) -> list[dict]:
    if data == STAND_IN:
        ids = [f"v{i}" for i in range(count or 10)]
        return [{"vasculature": v, "task": t, "task_id": TASKS.index(t)} for t in tasks
                for v in ids]
    from endonav.pef.patient_cache import LiteDataset

    try:
        ds = LiteDataset(data)
        ids = ds.split(split, "train")
    except Exception:  # a full vessel-builder dataset
        from endonav.vessel_builder.dataset import Dataset

        ids = Dataset.open(data).split(split, "train")
    ids = sorted(ids)[:count] if count else sorted(ids)
    return [{"vasculature": v, "task": t, "task_id": TASKS.index(t)} for t in tasks for v in ids]


def factory(data: str):
    if data == STAND_IN:
        from endonav.pef.stand_in import make_env

        return make_env
    if (Path(data) / "patients-lite").is_dir():
        from endonav.pef.patient_cache import make_env
    else:
        from endonav.devicesim.env import make_env
    return make_env


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True)
    p.add_argument("--split", default="Train10-Test0")
    p.add_argument("--task", nargs="+", default=["A1"], choices=TASKS)
    p.add_argument("--vasculatures", type=int, default=None, help="first K training patients")
    p.add_argument("--algo", choices=["tdmpc2", "sac"], default="tdmpc2")
    p.add_argument("--num-envs", type=int, default=1024)
    p.add_argument("--eval-envs", type=int, default=100)
    p.add_argument("--eval-episodes", type=int, default=100)
    p.add_argument("--eval-interval", type=int, default=200_000)
    p.add_argument("--segment", type=int, default=200_000, help="env steps per checkpoint")
    p.add_argument("--steps", type=int, default=50_000_000, help="env-step budget of the run")
    p.add_argument("--minutes", type=float, default=8.0, help="training time of this call")
    p.add_argument("--devices", default="wire+catheter")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--stand-in", action="append", default=[], metavar="KEY=VALUE",
                   help="PointReachVectorEnv settings with --data stand-in (radius, distance, "
                        "speed)")
    p.add_argument("--policy", choices=["agent", "random", "scripted"], default="agent",
                   help="random / scripted: evaluate that reference policy with the same "
                        "protocol (OUT/reference-POLICY.json) instead of training")
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.backends.cuda.matmul.allow_tf32 = True  # float32 matmuls of the updates on tensor cores
    torch.backends.cudnn.allow_tf32 = True
    base = TDMPC2Config.for_model_size(5, **NAV_TDMPC2) if args.algo == "tdmpc2" else SACConfig()
    cfg = _parse_overrides(args.set, base)
    if args.algo == "tdmpc2" and len(args.task) > 1:
        cfg = cfg.replace(num_tasks=len(TASKS))
    configs = configurations(args.data, args.split, args.task, args.vasculatures)
    make_env = factory(args.data)
    kw = ({k: float(v) for k, v in (a.split("=", 1) for a in args.stand_in)}
          if args.data == STAND_IN else
          {"dataset": args.data, "device": args.device, "devices": args.devices})
    t0 = time.time()
    eval_env = make_env(configs, "test", args.seed + 1, args.eval_envs, **kw)
    if args.policy != "agent":  # no training environment
        return reference(args, out, eval_env, time.time() - t0)
    env = make_env(configs, "train", args.seed, args.num_envs, **kw)
    build_s = time.time() - t0
    obs_dim = int(env.single_observation_space.shape[0])
    act_dim = int(env.single_action_space.shape[0])
    agent = make_agent(args.algo, obs_dim, act_dim, 200, cfg, args.device)
    ckpt = out / "checkpoint"
    log: list[dict] = []
    if (ckpt / "state").exists():
        tree = load_state(ckpt / "state")
        check_config(ckpt, tree["config"], dataclasses.asdict(agent.cfg))
        agent.load_state_dict(tree["agent"])
        buffer = ReplayBuffer.load(ckpt / "buffer", device=args.device)
        log = list(tree["log"])
    else:
        tree = None
        buffer = ReplayBuffer(obs_dim, act_dim, cfg.buffer_size, args.device, seed=args.seed)

    def save_best(env_steps: int, sr: float) -> None:
        save_state(out / "best", {"algo": args.algo, "config": dataclasses.asdict(agent.cfg),
                                  "agent": agent.state_dict(),
                                  "extra": {"env_steps": env_steps, "sr": sr}})

    deadline = time.time() + 60 * args.minutes

    def segment_end(loop) -> None:
        t = time.time()
        with _atomic_dir(ckpt) as tmp:
            save_state(tmp / "state", {"algo": args.algo, "config": dataclasses.asdict(agent.cfg),
                                       "agent": agent.state_dict(), "loop": loop.state_dict(),
                                       "log": log})
            buffer.save(tmp / "buffer")
        write_curve(out, args, log, cfg)
        print(f"[train_nav] checkpoint at {loop.state.env_steps} env steps "
              f"({time.time() - t:.1f} s)", flush=True)
        if time.time() > deadline:
            loop.stop_requested = True  # end the call here (the next call resumes)

    settings = LoopSettings(steps=args.steps, eval_interval=args.eval_interval,
                            eval_episodes=args.eval_episodes, stop_success_rate=101.0,
                            seed_steps=agent.seed_steps if tree is None else 0,
                            pretrain_updates=64, checkpoint_interval=args.segment,
                            eval_at_start=True)
    loop = make_loop(agent, env, eval_env, buffer, settings, args.seed, args.seed + 7919,
                     save_best, log, on_segment_end=segment_end)
    if tree is not None:
        loop.load_state_dict(tree["loop"])
        loop.s.seed_steps = agent.seed_steps
        print(f"[train_nav] resumed at {loop.state.env_steps} env steps", flush=True)
    print(f"[train_nav] {len(configs)} configurations, {args.num_envs} envs, built in "
          f"{build_s:.1f} s; {args.algo}", flush=True)
    t = time.time()
    steps0 = loop.state.env_steps
    loop.run()
    wall = time.time() - t
    rate = (loop.state.env_steps - steps0) / max(wall, 1e-9)
    print(f"[train_nav] {loop.state.env_steps - steps0} env steps in {wall:.0f} s "
          f"({rate:.0f} env steps/s, evaluations included); best SR "
          f"{max((r['sr'] for r in log), default=None)}", flush=True)
    write_curve(out, args, log, cfg)
    return 0


class ReferencePolicy:
    """A reference policy (devicesim.scripted: random or scripted) behind the agents' acting
    interface, so that it is evaluated by the same `run_episodes` as a trained agent."""

    def __init__(self, name: str, tenv, seed: int) -> None:
        self.name, self.tenv = name, tenv
        self.device = tenv.device
        self.gen = torch.Generator(device="cpu").manual_seed(seed)
        if name == "scripted":
            from endonav.devicesim.scripted import ScriptedPolicy

            if tenv.native is None:
                raise SystemExit("--policy scripted needs the navigation environment "
                                 "(a vessel-builder dataset or its lite copy)")
            self.scripted = ScriptedPolicy(seed=seed)

    def new_acting_state(self, n: int) -> None:
        return None

    def act(self, obs, first, state, task=None, eval_mode=True) -> torch.Tensor:
        if self.name == "scripted":
            return self.scripted(obs, self.tenv.native).to(self.device)
        a = torch.rand((self.tenv.num_envs, self.tenv.action_dim), generator=self.gen)
        return (a * 2.0 - 1.0).to(self.device)


def reference(args, out: Path, eval_env, build_s: float) -> int:
    """Evaluate the random or scripted policy on the held-out evaluation episodes."""
    from endonav.agents.loop import TorchVecEnv
    from endonav.pef.training import evaluate_now

    tenv = TorchVecEnv(eval_env, args.device)
    t = time.time()
    row = evaluate_now(ReferencePolicy(args.policy, tenv, args.seed), tenv, args.eval_episodes,
                       args.seed + 7919)
    doc = {"task": args.task, "policy": args.policy, "devices": args.devices,
           "split": args.split, "episodes": args.eval_episodes, "seed": args.seed,
           "card": torch.cuda.get_device_name() if torch.cuda.is_available() else "cpu",
           "seconds": round(time.time() - t, 1), **row}
    (out / f"reference-{args.policy}.json").write_text(json.dumps(doc, indent=1))
    print(f"[train_nav] {args.policy} policy on {args.task}: SR {row['sr']} "
          f"(built in {build_s:.1f} s, evaluated in {doc['seconds']} s)", flush=True)
    return 0


def write_curve(out: Path, args, log: list[dict], cfg) -> None:
    doc = {"task": args.task, "algo": args.algo, "num_envs": args.num_envs,
           "devices": args.devices, "split": args.split, "seed": args.seed,
           "card": torch.cuda.get_device_name() if torch.cuda.is_available() else "cpu",
           "config": dataclasses.asdict(cfg), "curve": log}
    (out / "curve.json").write_text(json.dumps(doc, indent=1))


if __name__ == "__main__":
    sys.exit(main())
