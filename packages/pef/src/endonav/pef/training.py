"""pef's use of the shared training loop (`endonav.agents.loop.TrainingLoop`) for pyramid nodes
and fine-tuning: act in a vector environment, store transitions, update at the update-to-data
ratio, evaluate every `eval_interval` environment steps (and at the end), keep the best-SR
checkpoint, and stop at the step budget, the wall-clock budget or `stop_success_rate`."""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from endonav.agents.loop import LoopSettings as AgentLoopSettings
from endonav.agents.loop import TorchVecEnv, TrainingLoop

from . import agent as agents
from .evaluation import metrics, run_episodes


@dataclass
class LoopSettings:
    steps: int  # environment-step budget
    eval_interval: int
    eval_episodes: int
    stop_success_rate: float = 100.0
    seed_steps: int = 0  # random-action steps before acting with the policy
    pretrain_updates: int = 0  # one burst of updates when learning starts
    max_seconds: float | None = None  # wall-clock budget (fine-tuning), None: no limit
    eval_at_start: bool = False  # also evaluate before any training (fine-tuning: the baseline)
    utd: float | None = None  # updates per env step summed over envs (None: the agent's)
    checkpoint_interval: int = 0  # env steps per segment; a resumable checkpoint after each


@dataclass
class LoopResult:
    log: list[dict]
    env_steps: int
    updates: int
    train_seconds: float


def evaluate_now(agent, eval_env, episodes: int, seed: int) -> dict:
    eps = run_episodes(agent, eval_env, episodes, seed)
    per_task = {str(t): metrics([e for e in eps if e.task_id == t]).to_json()
                for t in sorted({e.task_id for e in eps})}
    return {**metrics(eps).to_json(), "per_task": per_task}


def make_loop(agent, env, eval_env, buffer, s: LoopSettings, seed: int, eval_seed: int,
              save_best: Callable[[int, float], None], log: list[dict],
              progress_file: Path | None = None, progress: dict | None = None,
              on_segment_end: Callable[[TrainingLoop], None] | None = None) -> TrainingLoop:
    """The shared loop wired for a node: SR evaluations appended to `log` (the best saved by
    `save_best`), progress.json refreshed every 2 s."""
    device = getattr(agent, "device", "cpu")
    tenv = TorchVecEnv(env, device)
    teval = TorchVecEnv(eval_env, device)
    progress = dict(progress or {})
    last = [time.time()]

    def evaluate(loop: TrainingLoop) -> float:
        row = evaluate_now(agent, teval, s.eval_episodes, eval_seed)
        st = loop.state
        log.append({"env_steps": st.env_steps, "updates": st.updates,
                    "train_s": st.train_seconds, **loop.take_stats(), **row})
        best = max((r["sr"] for r in log[:-1]), default=-1.0)
        if row["sr"] > best:  # keep the best-SR checkpoint (paper, section "Evaluation")
            save_best(st.env_steps, row["sr"])
        return row["sr"]

    def report(loop: TrainingLoop) -> None:
        if progress_file is None or time.time() - last[0] <= 2.0:
            return
        best = max((r["sr"] for r in log), default=None)
        progress.update(env_steps=loop.state.env_steps, best_sr=best, updated=time.time(),
                        pid=os.getpid(), host=socket.gethostname())
        from .node import write_json_atomic

        write_json_atomic(progress_file, progress)
        last[0] = time.time()

    settings = AgentLoopSettings(
        steps=int(s.steps), eval_interval=int(s.eval_interval), seed_steps=int(s.seed_steps),
        pretrain_updates=int(s.pretrain_updates),
        utd=float(s.utd if s.utd is not None else agent.cfg.utd),
        max_seconds=s.max_seconds, eval_at_start=s.eval_at_start,
        checkpoint_interval=int(s.checkpoint_interval),
        stop_score=float(s.stop_success_rate))
    loop = TrainingLoop(agent, tenv, buffer, settings, seed, evaluate=evaluate,
                        on_segment_end=on_segment_end, progress=report,
                        task_from_info=agents.uses_task(agent))
    loop.min_size = min(agent.cfg.batch_size, buffer.capacity)
    return loop


def train_loop(agent, env, eval_env, buffer, s: LoopSettings, rng: np.random.Generator,
               seed: int, eval_seed: int, save_best: Callable[[int, float], None],
               progress_file: Path | None = None, progress: dict | None = None) -> LoopResult:
    """Train one agent to its budget through the shared loop (not resumable: see node.py for
    the resumable form). `rng` is unused (kept for callers); the loop's generators are torch's."""
    log: list[dict] = []
    loop = make_loop(agent, env, eval_env, buffer, s, seed, eval_seed, save_best, log,
                     progress_file, progress)
    loop.run()
    st = loop.state
    return LoopResult(log, st.env_steps, st.updates, st.train_seconds)
