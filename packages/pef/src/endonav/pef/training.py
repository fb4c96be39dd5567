"""The training loop shared by pyramid nodes and fine-tuning: act in a vector environment, store
transitions, update at the agent's update-to-data ratio, evaluate every `eval_interval`
environment steps (and at the end), keep the best-SR checkpoint, and stop at the step budget,
the wall-clock budget or `stop_success_rate`."""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import agent as agents
from .envs import check_info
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


def train_loop(agent, env, eval_env, buffer, s: LoopSettings, rng: np.random.Generator,
               seed: int, eval_seed: int, save_best: Callable[[int, float], None],
               progress_file: Path | None = None, progress: dict | None = None) -> LoopResult:
    t0 = time.time()
    eval_time = 0.0  # evaluation is not training time (the paper's fine-tuning minutes)
    n, act_dim = env.num_envs, int(env.single_action_space.shape[0])
    multi = agents.uses_task(agent)
    obs, info = env.reset(seed=seed)
    check_info(info, n, "reset()")
    task = np.asarray(info["task_id"])
    first = np.ones(n, bool)
    acting = agent.new_acting_state(n)
    min_size = min(agent.cfg.batch_size, buffer.capacity)
    pretrained, due = False, 0.0
    env_steps, next_eval, updates = 0, int(s.eval_interval), 0
    best_sr, log = -1.0, []
    progress = dict(progress or {})
    last_progress = time.time()

    def evaluate():
        nonlocal best_sr, eval_time
        te = time.time()
        row = evaluate_now(agent, eval_env, s.eval_episodes, eval_seed)
        eval_time += time.time() - te
        log.append({"env_steps": env_steps, "updates": updates,
                    "train_s": time.time() - t0 - eval_time, **row})
        if row["sr"] > best_sr:  # keep the best-SR checkpoint (paper, section "Evaluation")
            best_sr = row["sr"]
            save_best(env_steps, row["sr"])
        return row["sr"]

    if s.eval_at_start:
        evaluate()
    while env_steps < s.steps:
        if s.max_seconds is not None and time.time() - t0 - eval_time >= s.max_seconds:
            break
        if env_steps < s.seed_steps:
            action = rng.uniform(-1.0, 1.0, (n, act_dim)).astype(np.float32)
        else:
            action = agent.act(obs, first, acting, task=task if multi else None)
        next_obs, reward, terminated, truncated, info = env.step(action)
        ended = np.asarray(terminated) | np.asarray(truncated)
        successor = next_obs
        if ended.any():  # SAME_STEP autoreset: the true successor is the final observation
            successor = np.array(next_obs, copy=True)
            successor[ended] = np.asarray(info["final_obs"])[ended]
        buffer.add(obs, action, reward, successor, terminated, truncated, task_id=task)
        obs, first, task = next_obs, ended, np.asarray(info["task_id"])
        env_steps += n
        if env_steps >= s.seed_steps and len(buffer) >= min_size:
            if not pretrained:  # ref TD-MPC2: one burst of updates on the seed (or fused) data
                k, pretrained = max(s.pretrain_updates, 1), True
            else:
                due += agent.cfg.utd * n
                k = int(due)
                due -= k
            for _ in range(k):
                agent.update(buffer)
            updates += k
        if env_steps >= next_eval or env_steps >= s.steps:
            sr = evaluate()
            while next_eval <= env_steps:
                next_eval += int(s.eval_interval)
            if sr >= float(s.stop_success_rate):
                break
        if progress_file is not None and time.time() - last_progress > 2.0:
            progress.update(env_steps=env_steps, best_sr=best_sr if best_sr >= 0 else None,
                            updated=time.time(), pid=os.getpid(), host=socket.gethostname())
            from .node import write_json_atomic

            write_json_atomic(progress_file, progress)
            last_progress = time.time()
    if not log or log[-1]["env_steps"] != env_steps:  # stopped by the clock: a last evaluation
        evaluate()
    return LoopResult(log, env_steps, updates, time.time() - t0 - eval_time)
