"""The one training loop of endonav: N parallel environments, batched end to end on one device.

Both `endonav.agents.train` (Gymnasium tasks such as Pendulum-v1) and every pef node (the
navigation env, the stand-in) train through `TrainingLoop`, so what the Pendulum check validates
is what the pyramid runs.

Per control step the loop acts for all N environments in one batched call (MPPI for TD-MPC2,
the actor for SAC), steps the vector env, inserts the N transitions into the replay buffer on
its device, and runs `utd * N` gradient updates (the update-to-data ratio counts updates per
environment step summed over environments, so 1024 envs at utd 1/64 make 16 updates a step).
With a torch-native vector env (`endonav.devicesim.env.NavVecEnv` on a GPU) observations,
rewards and actions stay device tensors throughout; NumPy vector envs (Gymnasium's) are
converted at the env boundary only.

Environments must autoreset in Gymnasium's SAME_STEP mode (the final observation of an ended
episode in `info["final_obs"]`). Terminated transitions are stored as terminal, truncated ones
(time limits, faults) are bootstrapped.

**Segments and resumption.** A run is cut into segments of `checkpoint_interval` environment
steps. A segment begins by flushing the in-flight episode fragments into the buffer (as
truncated) and resetting every environment with a seed derived from (seed, segment index); it
ends with a checkpoint. A run resumed from a checkpoint therefore continues exactly as the
uninterrupted run does (bit for bit on the CPU, where every kernel is deterministic), whatever
state the environments' internals were in when the process stopped."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
import torch


def segment_seed(seed: int, segment: int) -> int:
    """The reset seed of segment `segment` of a run seeded `seed`."""
    return int(np.random.SeedSequence([seed, segment, 0x5E6]).generate_state(1)[0] >> 1)


class TorchVecEnv:
    """A SAME_STEP-autoresetting Gymnasium vector env seen through device tensors.

    A torch-native env (one with a `torch_device`, such as NavVecEnv, also when wrapped in
    `TorchToNumpyVecEnv`) is used directly: no copies. Any other vector env is stepped with
    NumPy actions and its outputs moved to `device`. Actions come in [-1, 1] and are mapped to
    the env's action bounds."""

    def __init__(self, env: gym.vector.VectorEnv, device: str | torch.device = "cpu"):
        self.env = env
        self.device = torch.device(device)
        native = env if hasattr(env, "torch_device") else getattr(env, "env", None)
        self.native = native if hasattr(native, "torch_device") else None
        mode = getattr(env, "metadata", {}).get("autoreset_mode")
        if mode is not None and mode != gym.vector.AutoresetMode.SAME_STEP:
            raise ValueError(
                f"{type(env).__name__}: the training loop needs autoreset_mode SAME_STEP, "
                f"not {mode}"
            )
        self.num_envs = int(env.num_envs)
        space = env.single_action_space
        self.obs_dim = int(np.prod(env.single_observation_space.shape))
        self.action_dim = int(np.prod(space.shape))
        low, high = space.low.astype(np.float32), space.high.astype(np.float32)
        self._identity = bool(np.all(low == -1.0) and np.all(high == 1.0))
        self._low = torch.as_tensor(low, device=self.device)
        self._high = torch.as_tensor(high, device=self.device)
        self.metadata = getattr(env, "metadata", {})

    def _t(self, x, dtype=None) -> torch.Tensor:
        t = x if torch.is_tensor(x) else torch.as_tensor(np.asarray(x))
        return t.to(self.device, dtype) if dtype is not None else t.to(self.device)

    def _info(self, info: Mapping) -> dict:
        out = {}
        for k, v in info.items():
            if isinstance(v, Mapping):
                out[k] = self._info(v)
            elif torch.is_tensor(v) or (isinstance(v, np.ndarray) and v.dtype != object):
                out[k] = self._t(v)
        return out

    def reset(self, seed: int | None = None) -> tuple[torch.Tensor, dict]:
        target = self.native if self.native is not None else self.env
        obs, info = target.reset(seed=seed)
        return self._t(obs, torch.float32).reshape(self.num_envs, -1), self._info(info)

    def step(self, action: torch.Tensor):
        """(next_obs, reward, terminated, truncated, successor, info): `successor` is the true
        next observation (the final one where an episode ended), `next_obs` the first of the
        next episode there."""
        action = self._t(action, torch.float32)
        a = action if self._identity else self._low + (action + 1.0) * 0.5 * (self._high -
                                                                              self._low)
        if self.native is not None:
            obs, r, te, tr, info = self.native.step(a)
        else:
            obs, r, te, tr, info = self.env.step(a.detach().cpu().numpy())
        obs = self._t(obs, torch.float32).reshape(self.num_envs, -1)
        te, tr = self._t(te, torch.bool), self._t(tr, torch.bool)
        info = self._info(info)
        successor = obs
        if "final_obs" in info:
            done = (te | tr)[:, None]
            successor = torch.where(done, info["final_obs"].float().reshape(obs.shape), obs)
        return obs, self._t(r, torch.float32), te, tr, successor, info

    def close(self) -> None:
        self.env.close()


@dataclass
class LoopSettings:
    steps: int  # environment-step budget (summed over environments)
    eval_interval: int  # environment steps between evaluations
    seed_steps: int = 0  # uniform random actions before acting with the agent
    pretrain_updates: int = 0  # one burst of updates when learning starts (ref TD-MPC2)
    utd: float = 1.0  # gradient updates per environment step, summed over environments
    max_seconds: float | None = None  # training wall-clock budget (evaluations not counted)
    eval_at_start: bool = False
    checkpoint_interval: int = 0  # environment steps per segment (0: one segment)
    stop_score: float | None = None  # stop once an evaluation's score reaches this

    def __post_init__(self) -> None:
        for name in ("steps", "eval_interval", "seed_steps", "pretrain_updates",
                     "checkpoint_interval"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or v < 0:
                raise ValueError(f"LoopSettings.{name} = {v!r}: must be an integer >= 0")
        if self.eval_interval <= 0:
            raise ValueError(f"LoopSettings.eval_interval = {self.eval_interval}: must be > 0")
        if not (isinstance(self.utd, (int, float)) and math.isfinite(self.utd) and self.utd > 0):
            raise ValueError(f"LoopSettings.utd = {self.utd!r}: must be a number > 0")


@dataclass
class LoopState:
    """Counters of a run (all host values: the checkpoint's `trainer` part)."""

    env_steps: int = 0
    updates: int = 0
    due: float = 0.0
    pretrained: bool = False
    next_eval: int = 0
    segment: int = -1  # index of the latest segment begun (-1: none)
    train_seconds: float = 0.0
    horizon: list = field(default_factory=lambda: [0.0, 0])  # sum and count of plan horizons


class TrainingLoop:
    """Owns one run's stepping: agent, torch vector env, replay buffer and counters.

    `evaluate(loop) -> score` is called every `eval_interval` steps (and at the end);
    `on_segment_end(loop)` after each segment (write a checkpoint there);
    `on_episodes(loop, returns, lengths, done)`
    (optional) sees the returns of every finished training episode (a host read per step:
    for small runs); `progress(loop)` after each step."""

    def __init__(self, agent, env: TorchVecEnv, buffer, settings: LoopSettings, seed: int,
                 evaluate: Callable[[TrainingLoop], float] | None = None,
                 on_segment_end: Callable[[TrainingLoop], None] | None = None,
                 on_episodes: Callable | None = None, progress: Callable | None = None,
                 task_from_info: bool = False, task_ids=None):
        self.agent, self.env, self.buffer, self.s, self.seed = agent, env, buffer, settings, seed
        self.evaluate_fn, self.on_segment_end = evaluate, on_segment_end
        self.on_episodes, self.progress = on_episodes, progress
        self.device = torch.device(getattr(agent, "device", "cpu"))
        self.task_from_info = task_from_info
        n = env.num_envs
        self.fixed_task = None if task_ids is None else torch.as_tensor(
            np.asarray(task_ids), device=self.device).long().reshape(n)
        self.state = LoopState(next_eval=0 if settings.eval_at_start else settings.eval_interval)
        self.acting = agent.new_acting_state(n)
        self.min_size = 1
        self.stopped = False  # an evaluation reached stop_score
        self.stop_requested = False  # set by a hook (e.g. at a segment end): return, no evaluation
        self.last_losses: dict | None = None
        self.best_score = -math.inf
        # device accumulators of the training episodes (read at evaluations: no per-step sync)
        self.ep_return = torch.zeros(n, device=self.device)
        self.ep_len = torch.zeros(n, dtype=torch.long, device=self.device)
        self.stats = torch.zeros(3, device=self.device)  # episodes, sum of returns, successes
        self.obs = self.first = self.task = None
        self._last_eval = -1  # env step of the latest evaluation
        self.segment_open = False
        self._segment_end = 0

    # --- segments -----------------------------------------------------------------------------
    def _begin_segment(self, k: int) -> None:
        """Segment k: cut in-flight episodes (stored as truncated), reset every environment
        with the segment's seed, and run to the next multiple of `checkpoint_interval`."""
        ci, steps = self.s.checkpoint_interval, self.state.env_steps
        self._segment_end = (1 << 62) if ci <= 0 else (steps // ci + 1) * ci
        self.segment_open = True
        self.buffer.flush()
        obs, info = self.env.reset(seed=segment_seed(self.seed, k))
        self.obs = obs
        self.first = torch.ones(self.env.num_envs, dtype=torch.bool, device=self.device)
        self.task = self._task(info)
        self.ep_return.zero_()
        self.ep_len.zero_()
        self.state.segment = k

    def _task(self, info: Mapping):
        if self.fixed_task is not None:
            return self.fixed_task
        if self.task_from_info and "task_id" in info:
            return info["task_id"].to(self.device).long()
        return None

    # --- the loop ------------------------------------------------------------------------------
    def run(self, until: int | None = None) -> str:
        """Step until the budget (or `until` env steps) is reached; returns why it stopped:
        "budget", "until", "stop_score", "clock" or "requested" (a hook set `stop_requested`;
        the run returns at once, without a last evaluation, and a later `run` goes on from
        there). Evaluates at every `eval_interval` and once more when the budget is reached."""
        st, s = self.state, self.s
        agent, n = self.agent, self.env.num_envs
        until = s.steps if until is None else min(until, s.steps)
        clock = [time.time(), 0.0]  # start of this stretch, evaluation time in it

        def bank() -> None:
            st.train_seconds += time.time() - clock[0] - clock[1]
            clock[0], clock[1] = time.time(), 0.0

        while True:
            due = st.env_steps >= st.next_eval or (st.env_steps >= s.steps and
                                                   self._last_eval != st.env_steps)
            if due and self.evaluate_fn is not None and self._last_eval != st.env_steps:
                clock[1] += self._evaluate()
                while st.next_eval <= st.env_steps:
                    st.next_eval += s.eval_interval
                if self.stopped:
                    bank()
                    return "stop_score"
            if st.env_steps >= until:
                bank()
                return "budget" if st.env_steps >= s.steps else "until"
            if s.max_seconds is not None and (st.train_seconds + time.time() - clock[0] -
                                              clock[1]) >= s.max_seconds:
                bank()
                if self._last_eval != st.env_steps:  # stopped by the clock: a last evaluation
                    self._evaluate()
                return "clock"
            if not self.segment_open:
                self._begin_segment(st.segment + 1)
            self._step(agent, n)
            if st.env_steps >= self._segment_end:
                self.segment_open = False
                if self.on_segment_end is not None:
                    bank()
                    self.on_segment_end(self)
                    clock[0] = time.time()
            if self.stop_requested:
                self.stop_requested = False
                bank()
                return "requested"
            if self.progress is not None:
                self.progress(self)

    def _step(self, agent, n: int) -> None:
        st, s = self.state, self.s
        if st.env_steps < s.seed_steps:
            action = torch.rand(n, agent.action_dim, device=self.device) * 2.0 - 1.0
        else:
            action = agent.act(self.obs, self.first, self.acting, task=self.task)
            h = getattr(self.acting, "last_horizon", None)
            if h is not None:  # the horizon each env planned with (a device sum, read lazily)
                st.horizon[0] = st.horizon[0] + h.float().sum()
                st.horizon[1] += n
        obs, reward, term, trunc, successor, info = self.env.step(action)
        self.buffer.add(self.obs, action, reward, successor, term, trunc,
                        None if self.task is None else self.task)
        done = term | trunc
        self.ep_return += reward.to(self.ep_return.device)
        self.ep_len += 1
        success = info.get("final_info", {}).get("success")
        succ = term if success is None else success.to(self.device).bool() & done
        self.stats += torch.stack([done.sum(), (self.ep_return * done).sum(),
                                   succ.sum()]).float()
        st.env_steps += n
        if self.on_episodes is not None:
            self.on_episodes(self, self.ep_return, self.ep_len, done)
        self.ep_return.masked_fill_(done, 0.0)
        self.ep_len.masked_fill_(done, 0)
        self.obs, self.first = obs, done
        task = self._task(info)
        if task is not None:
            self.task = task
        if st.env_steps >= s.seed_steps:
            if not st.pretrained:
                if len(self.buffer) < self.min_size:
                    return
                k, st.pretrained = max(s.pretrain_updates, 1), True
            else:
                st.due += s.utd * n
                k = int(st.due)
                st.due -= k
            for _ in range(k):
                self.last_losses = agent.update(self.buffer)
            st.updates += k

    def _evaluate(self) -> float:
        if self.evaluate_fn is None:
            return 0.0
        t0 = time.time()
        self._last_eval = self.state.env_steps
        score = self.evaluate_fn(self)
        self.best_score = max(self.best_score, score)
        if self.s.stop_score is not None and score >= self.s.stop_score:
            self.stopped = True
        return time.time() - t0

    def take_stats(self) -> dict:
        """Training-episode statistics since the last call (one host read), and the mean plan
        horizon."""
        ep, ret, succ = (float(x) for x in self.stats.cpu())
        self.stats.zero_()
        h_sum, h_n = self.state.horizon
        self.state.horizon = [0.0, 0]
        return {"train_episodes": int(ep), "train_return": ret / ep if ep else None,
                "train_sr": 100.0 * succ / ep if ep else None,
                "mean_horizon": float(h_sum) / h_n if h_n else None}

    # --- state ---------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        st = self.state
        rng = {"cpu": torch.get_rng_state()}
        if self.device.type == "cuda":
            rng["cuda"] = torch.cuda.get_rng_state(self.device)
        return {"env_steps": st.env_steps, "updates": st.updates, "due": st.due,
                "pretrained": st.pretrained, "next_eval": st.next_eval, "segment": st.segment,
                "train_seconds": st.train_seconds,
                "horizon": [float(st.horizon[0]), int(st.horizon[1])],
                "best_score": self.best_score if math.isfinite(self.best_score) else None,
                "last_eval": self._last_eval,
                "stats": self.stats.cpu(), "acting": self.acting.state_dict(), "rng": rng}

    def load_state_dict(self, d: Mapping) -> None:
        st = self.state
        st.env_steps, st.updates, st.due = int(d["env_steps"]), int(d["updates"]), float(d["due"])
        st.pretrained, st.next_eval = bool(d["pretrained"]), int(d["next_eval"])
        st.segment = int(d["segment"])
        self.segment_open = False  # the next segment begins with a reset
        st.train_seconds = float(d["train_seconds"])
        st.horizon = list(d["horizon"])
        self.best_score = -math.inf if d.get("best_score") is None else float(d["best_score"])
        self._last_eval = int(d.get("last_eval", -1))
        self.stats.copy_(d["stats"].to(self.device))
        self.acting.load_state_dict({k: _to(v, self.device) for k, v in d["acting"].items()})
        torch.set_rng_state(d["rng"]["cpu"].cpu())
        if "cuda" in d["rng"] and self.device.type == "cuda":
            torch.cuda.set_rng_state(d["rng"]["cuda"].cpu(), self.device)


def _to(v, device):
    if torch.is_tensor(v):
        return v.to(device)
    if isinstance(v, Mapping):
        return {k: _to(x, device) for k, x in v.items()}
    return v


# --- evaluation -----------------------------------------------------------------------------
def run_episodes(agent, env: TorchVecEnv, episodes: int, seed: int,
                 task_from_info: bool = False, task_ids=None) -> list[dict]:
    """Run exactly `episodes` evaluation episodes (the agent in eval mode) on a SAME_STEP
    vector env: sub-environment e runs its own fixed quota, and its steps after the quota are
    ignored (its later episodes are neither counted nor waited for). Torch's generators are
    seeded with `seed` and restored afterwards. Returns one dict per episode: "env", "return",
    "steps" and the final info's values of that episode (floats)."""
    device = torch.device(getattr(agent, "device", "cpu"))
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        torch.manual_seed(seed)
        return _run_episodes(agent, env, episodes, seed, task_from_info, task_ids)


def _run_episodes(agent, env, episodes, seed, task_from_info, task_ids) -> list[dict]:
    n = env.num_envs
    quota = np.full(n, episodes // n)
    quota[: episodes % n] += 1
    finished = np.zeros(n, np.int64)
    obs, info = env.reset(seed=seed)
    dev = torch.device(getattr(agent, "device", "cpu"))
    fixed = None if task_ids is None else torch.as_tensor(np.asarray(task_ids),
                                                          device=dev).long().reshape(n)

    def task_of(info):
        if fixed is not None:
            return fixed
        return info["task_id"].to(dev).long() if task_from_info and "task_id" in info else None

    task = task_of(info)
    state = agent.new_acting_state(n)
    first = torch.ones(n, dtype=torch.bool, device=dev)
    ret = torch.zeros(n, dtype=torch.float64, device=env.device)
    steps = np.zeros(n, np.int64)
    out: list[dict] = []
    while (finished < quota).any():
        action = agent.act(obs, first, state, task=task, eval_mode=True)
        obs, r, term, trunc, _, info = env.step(action)
        ret += r.to(ret.dtype)
        steps += 1
        done = (term | trunc).cpu().numpy()
        if done.any():
            fin = info.get("final_info")
            rets = ret.cpu().numpy()
            rows = {k: v.cpu().numpy() for k, v in (fin or {}).items()
                    if torch.is_tensor(v) and tuple(v.shape) == (n,)}
            for e in np.flatnonzero(done):
                if finished[e] < quota[e]:
                    out.append({"env": int(e), "return": float(rets[e]), "steps": int(steps[e]),
                                **{k: v[e].item() for k, v in rows.items()}})
                finished[e] += 1
            steps[done] = 0
            ret.masked_fill_(torch.as_tensor(done, device=ret.device), 0.0)
        first = torch.as_tensor(done, device=dev)
        t = task_of(info)
        if t is not None:
            task = t
    return out
