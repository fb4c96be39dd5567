r"""Training loop for either agent on a Gymnasium vector environment, and its command line:

    python -m endonav.agents.train --algo {tdmpc2,sac} --env Pendulum-v1 \
        --steps N --seed S --out DIR

writes DIR/curve.csv and DIR/curve.json (evaluation and training returns against environment
steps), DIR/checkpoint/ (agent, optimisers, replay buffer, counters, RNG states: resumable with
--resume) and DIR/buffer/ (the post-training replay buffer, ready for `fuse`).

Reading order: `Trainer.run` is the loop (act, step, store, update, evaluate, checkpoint)."""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from .buffer import ReplayBuffer, _atomic_dir
from .checkpoint import CheckpointError, load_state, save_state
from .config import SACConfig, TDMPC2Config
from .loop import LoopSettings, TorchVecEnv, TrainingLoop, run_episodes
from .sac import SAC
from .tdmpc2 import TDMPC2

EVAL_SEED_OFFSET = 10**6


def make_vector_env(env_id: str, num_envs: int, **env_kwargs) -> gym.vector.VectorEnv:
    """A synchronous vector env that autoresets in SAME_STEP mode (the training loop's
    interface: `endonav.agents.loop`)."""
    return gym.make_vec(
        env_id,
        num_envs=num_envs,
        vectorization_mode="sync",
        vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP},
        **env_kwargs,
    )


def make_agent(
    algo: str,
    obs_dim: int,
    action_dim: int,
    episode_length: int,
    cfg: TDMPC2Config | SACConfig | None = None,
    device: str = "cpu",
):
    if algo == "tdmpc2":
        return TDMPC2(cfg or TDMPC2Config(), obs_dim, action_dim, episode_length, device)
    if algo == "sac":
        return SAC(cfg or SACConfig(), obs_dim, action_dim, episode_length, device)
    raise ValueError(f"unknown algorithm {algo!r} (tdmpc2 or sac)")


class Trainer:
    """One training run on a Gymnasium task: the environments, the agent, its replay buffer
    and the shared `TrainingLoop`, plus the curve and checkpoint files."""

    def __init__(
        self,
        algo: str,
        env_id: str,
        seed: int,
        out: str | Path,
        num_envs: int = 1,
        cfg: TDMPC2Config | SACConfig | None = None,
        eval_every: int = 2000,
        eval_episodes: int = 10,
        device: str = "cpu",
        buffer_device: str = "auto",
        log=print,
        env_kwargs: dict | None = None,
        task_ids: np.ndarray | None = None,
        init_buffer: str | Path | None = None,
        checkpoint_every: int = 0,
    ):
        """`task_ids` [num_envs]: the task (configuration) id of each environment, passed to the
        agent and stored with every transition. `init_buffer`: a saved (e.g. fused) buffer that
        initialises the replay (PEF: a layer's agent starts from its children's fusion).
        `checkpoint_every` (env steps, 0: only when asked): the loop's segment length; a
        checkpoint is written at the end of each segment."""
        self.algo, self.env_id, self.seed, self.out = algo, env_id, seed, Path(out)
        self.num_envs, self.eval_every, self.eval_episodes = num_envs, eval_every, eval_episodes
        self.log = log
        self.env_kwargs = dict(env_kwargs or {})
        torch.manual_seed(seed)
        self.device = torch.device(device)
        self.envs = TorchVecEnv(make_vector_env(env_id, num_envs, **self.env_kwargs), device)
        obs_dim, action_dim = self.envs.obs_dim, self.envs.action_dim
        self.episode_length = (
            self.env_kwargs.get("max_episode_steps") or gym.spec(env_id).max_episode_steps or 1000
        )
        self.agent = make_agent(algo, obs_dim, action_dim, self.episode_length, cfg, device)
        if init_buffer is not None:
            self.buffer = ReplayBuffer.load(
                init_buffer, capacity=self.agent.cfg.buffer_size, device=buffer_device, seed=seed
            )
        else:
            self.buffer = ReplayBuffer(
                obs_dim, action_dim, self.agent.cfg.buffer_size, buffer_device, seed=seed
            )
        if (self.buffer.obs_dim, self.buffer.action_dim) != (obs_dim, action_dim):
            raise ValueError(f"{init_buffer}: buffer spaces do not match {env_id}'s")
        self.task_ids = None if task_ids is None else np.asarray(task_ids, np.int32)
        self.curve: list[dict] = []
        self.solved = False
        self.target_return: float | None = None
        settings = LoopSettings(
            steps=0, eval_interval=eval_every, seed_steps=self.agent.seed_steps,
            pretrain_updates=self.agent.seed_steps if algo == "tdmpc2" else 0,
            utd=float(self.agent.cfg.utd), eval_at_start=True,
            checkpoint_interval=checkpoint_every)
        self.loop = TrainingLoop(
            self.agent, self.envs, self.buffer, settings, seed, evaluate=self._evaluate,
            on_segment_end=(lambda _: self.save_checkpoint()) if checkpoint_every else None,
            on_episodes=self._episodes, task_ids=self.task_ids)

    @property
    def step(self) -> int:
        """Environment steps taken (summed over environments)."""
        return self.loop.state.env_steps

    @property
    def acting(self):
        return self.loop.acting

    # --- the loop --------------------------------------------------------------------------------
    def run(self, total_steps: int, progress=None, target_return: float | None = None) -> None:
        """Train until `total_steps` environment steps (or until an evaluation's mean return
        exceeds `target_return`)."""
        self.target_return = target_return
        self.loop.s.steps = int(total_steps)
        self.loop.s.stop_score = None
        self.loop.progress = None if progress is None else (lambda lp: progress(lp.state.env_steps))
        why = self.loop.run()
        self.solved = why == "stop_score"

    def _episodes(self, loop, returns, lengths, done) -> None:
        d = done.cpu().numpy()
        if d.any():
            r, n = returns.cpu().numpy(), lengths.cpu().numpy()
            for e in np.flatnonzero(d):
                self._record(train_return=float(r[e]), train_length=int(n[e]))

    def _record(self, **row) -> None:
        self.curve.append({"step": self.step, **row})

    def _evaluate(self, loop) -> float:
        score = self.evaluate()
        if self.target_return is not None and score > self.target_return:
            loop.stopped = True
        return score

    def evaluate(self) -> float:
        """Mean return over `eval_episodes` episodes (mean action / eval-mode planning), all
        environments in one batch, with fixed seeds so evaluations are comparable."""
        n = self.eval_episodes
        envs = TorchVecEnv(make_vector_env(self.env_id, n, **self.env_kwargs), self.device)
        tasks = None if self.task_ids is None else np.resize(self.task_ids, n)
        eps = run_episodes(self.agent, envs, n, self.seed + EVAL_SEED_OFFSET, task_ids=tasks)
        envs.close()
        total = np.array([e["return"] for e in eps])
        mean = float(total.mean())
        hz = self.loop.take_stats()["mean_horizon"]
        self._record(eval_return=mean, eval_return_std=float(total.std()), mean_horizon=hz)
        self.log(f"step {self.step:>8d}  eval return {mean:9.2f} ± {total.std():.2f}")
        return mean

    # --- files ---------------------------------------------------------------------------------
    def write_curve(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        keys = [
            "step",
            "eval_return",
            "eval_return_std",
            "mean_horizon",
            "train_return",
            "train_length",
        ]
        with open(self.out / "curve.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=keys)
            w.writeheader()
            w.writerows(self.curve)
        meta = {
            "algo": self.algo,
            "env": self.env_id,
            "seed": self.seed,
            "steps": self.step,
            "num_envs": self.num_envs,
            "config": dataclasses.asdict(self.agent.cfg),
            "curve": self.curve,
        }
        (self.out / "curve.json").write_text(json.dumps(meta, indent=1))

    def save_checkpoint(self, path: str | Path | None = None) -> Path:
        """Everything needed to continue the run: agent, optimisers, replay buffer (with its
        in-flight fragments), loop counters and RNG states. It ends the loop's segment: the
        next step begins a new one (environments reset with the segment's seed), which is what
        a run resumed from this checkpoint does too."""
        path = Path(path or self.out / "checkpoint")
        self.loop.segment_open = False
        tree = {
            "algo": self.algo,
            "env": self.env_id,
            "seed": self.seed,
            "config": dataclasses.asdict(self.agent.cfg),
            "agent": self.agent.state_dict(),
            "trainer": {"loop": self.loop.state_dict(), "curve": self.curve},
        }
        with _atomic_dir(path) as tmp:  # state and buffer replace the old checkpoint together
            save_state(tmp / "state", tree)
            self.buffer.save(tmp / "buffer")
        return path

    def load_checkpoint(self, path: str | Path) -> None:
        path = Path(path)
        tree = load_state(path / "state")
        if (tree["algo"], tree["env"]) != (self.algo, self.env_id):
            raise CheckpointError(
                f"{path}: holds a {tree['algo']} run on {tree['env']}, not "
                f"{self.algo} on {self.env_id}"
            )
        check_config(path, tree["config"], dataclasses.asdict(self.agent.cfg))
        self.agent.load_state_dict(tree["agent"])
        self.curve = list(tree["trainer"]["curve"])
        self.buffer = ReplayBuffer.load(
            path / "buffer", capacity=self.buffer.capacity, device=self.buffer.device
        )
        self.loop.buffer = self.buffer
        self.loop.load_state_dict(tree["trainer"]["loop"])


def check_config(path, saved: dict, current: dict) -> None:
    """Refuse a checkpoint whose learning config differs from the agent's (naming the keys)."""
    saved = _saved_config(saved, current)
    if _learning_config(saved) != _learning_config(current):
        diff = sorted(
            k for k in _learning_config({**saved, **current}) if saved.get(k) != current.get(k)
        )
        raise CheckpointError(f"{path}: its config differs from the agent's ({', '.join(diff)})")


SPEED_ONLY_FIELDS = ("compile", "cuda_graph")  # how the update runs, not what it computes
# Learning fields added after checkpoints were first written, with the value that a checkpoint
# without them ran with (so such a checkpoint loads into an agent with that value).
ADDED_FIELDS = {"amp": "off", "episodic": False, "termination_coef": 1.0}


def _learning_config(cfg: dict) -> dict:
    """A config without the speed-only switches: a checkpoint resumes with or without CUDA
    graphs / torch.compile, and checkpoints written before a switch existed still load."""
    return {k: v for k, v in cfg.items() if k not in SPEED_ONLY_FIELDS}


def _saved_config(saved: dict, current: dict) -> dict:
    """A checkpoint's config with the fields it predates filled in (`ADDED_FIELDS`), for those
    fields the current agent's config has (SAC has no `amp`)."""
    return {**{k: v for k, v in ADDED_FIELDS.items() if k in current}, **saved}


def _parse_overrides(pairs: list[str], cfg):
    fields = {f.name: f for f in dataclasses.fields(cfg)}
    changes = {}
    for pair in pairs:
        key, _, value = pair.partition("=")
        if key not in fields:
            raise SystemExit(f"--set {pair}: {type(cfg).__name__} has no field {key!r}")
        current = getattr(cfg, key)
        changes[key] = json.loads(value) if not isinstance(current, str) else value
    return cfg.replace(**changes)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(
        prog="python -m endonav.agents.train",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--algo", choices=["tdmpc2", "sac"], required=True)
    p.add_argument("--env", default="Pendulum-v1")
    p.add_argument("--steps", type=int, required=True, help="environment steps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True)
    p.add_argument("--num-envs", type=int, default=1)
    p.add_argument("--model-size", type=int, default=5, help="TD-MPC2 size (1, 5, 19, 48, 317)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config field, e.g. --set batch_size=256 (repeatable)",
    )
    p.add_argument("--eval-every", type=int, default=2000)
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--checkpoint-every", type=int, default=0, help="0: only at the end")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint")
    p.add_argument("--device", default="cpu")
    p.add_argument("--buffer-device", default="auto", help="auto: GPU if it fits, else host")
    p.add_argument("--init-buffer", default=None, help="start from this saved (fused) buffer")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: default)")
    p.add_argument(
        "--stop-at-return",
        type=float,
        default=None,
        help="stop once an evaluation's mean return exceeds this",
    )
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = TDMPC2Config.for_model_size(args.model_size) if args.algo == "tdmpc2" else SACConfig()
    cfg = _parse_overrides(args.set, cfg)
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    progress = Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total} steps"),
        TimeRemainingColumn(),
    )
    with progress:
        trainer = Trainer(
            args.algo,
            args.env,
            args.seed,
            args.out,
            args.num_envs,
            cfg,
            args.eval_every,
            args.eval_episodes,
            args.device,
            buffer_device=args.buffer_device,
            log=progress.console.print,
            init_buffer=args.init_buffer,
            checkpoint_every=args.checkpoint_every,
        )
        if args.resume:
            trainer.load_checkpoint(Path(args.out) / "checkpoint")
        bar = progress.add_task(
            f"{args.algo} {args.env} seed {args.seed}", total=args.steps, completed=trainer.step
        )
        start = time.time()
        trainer.run(
            args.steps,
            progress=lambda s: progress.update(bar, completed=s),
            target_return=args.stop_at_return,
        )
        wall = time.time() - start
        trainer.write_curve()
        trainer.save_checkpoint()
    trainer.buffer.flush()
    trainer.buffer.save(Path(args.out) / "buffer")
    evals = [r["eval_return"] for r in trainer.curve if "eval_return" in r]
    summary = {
        "algo": args.algo,
        "env": args.env,
        "seed": args.seed,
        "steps": trainer.step,
        "final_eval_return": evals[-1] if evals else None,
        "best_eval_return": max(evals) if evals else None,
        "wall_s": wall,
        "solved": trainer.solved,
        "stop_at_return": args.stop_at_return,
    }
    (Path(args.out) / "summary.json").write_text(json.dumps(summary, indent=1))
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
