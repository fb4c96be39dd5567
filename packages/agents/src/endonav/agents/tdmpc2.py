"""The TD-MPC2 agent: acting by MPPI (with the adaptive horizon), and the model update.

The update follows the TD-MPC2 reference line by line: a latent rollout over `horizon` steps with
joint-embedding consistency, two-hot reward and value losses weighted rho^t, TD targets from the
EMA target Qs with the policy prior's action, then a policy update on detached latents against
scaled Q with a small entropy bonus, then the EMA step."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from .acting import ObservationWindow
from .buffer import ReplayBuffer
from .config import TDMPC2Config
from .planner import adaptive_horizon, discount_for, plan
from .twohot import soft_ce
from .world_model import WorldModel


class RunningScale(torch.nn.Module):
    """EMA of the 5-95 percentile range of Q (at least 1) that normalises the policy loss."""

    def __init__(self, tau: float):
        super().__init__()
        self.tau = tau
        self.register_buffer("value", torch.ones(()))

    def update(self, q: torch.Tensor) -> None:
        lo, hi = torch.quantile(q.detach().flatten().float(), q.new_tensor([0.05, 0.95]))
        self.value.lerp_(torch.clamp(hi - lo, min=1.0), self.tau)


class TDMPC2ActingState:
    """What one set of environments needs between control steps."""

    def __init__(self, agent: TDMPC2, num_envs: int):
        c, dev = agent.cfg, agent.device
        self.window = ObservationWindow(num_envs, agent.obs_dim, c.lstm_window, dev)
        self.prev_mean = torch.zeros(num_envs, c.max_plan_horizon, agent.action_dim, device=dev)
        self.horizon = torch.full((num_envs,), c.horizon, dtype=torch.long, device=dev)
        self.sigma_bar = torch.zeros(num_envs, device=dev)
        self.last_horizon = self.horizon.clone()  # the horizon each env planned with last step

    def state_dict(self) -> dict:
        return {
            "window": self.window.state_dict(),
            "prev_mean": self.prev_mean,
            "horizon": self.horizon,
            "sigma_bar": self.sigma_bar,
        }

    def load_state_dict(self, s: dict) -> None:
        self.window.load_state_dict(s["window"])
        for k in ("prev_mean", "horizon", "sigma_bar"):
            getattr(self, k).copy_(s[k])


class TDMPC2:
    name = "tdmpc2"

    def __init__(
        self,
        cfg: TDMPC2Config,
        obs_dim: int,
        action_dim: int,
        episode_length: int,
        device: str | torch.device = "cpu",
    ):
        self.cfg, self.obs_dim, self.action_dim = cfg, obs_dim, action_dim
        self.device = torch.device(device)
        self.episode_length = episode_length
        self.discount = discount_for(episode_length, cfg)
        self.model = WorldModel(cfg, obs_dim, action_dim).to(self.device)
        capturable = self.device.type == "cuda"
        self.optim = torch.optim.Adam(
            [
                {"params": self.model.encoder_parameters(), "lr": cfg.lr * cfg.enc_lr_scale},
                {"params": self.model.model_parameters()},
            ],
            lr=cfg.lr,
            capturable=capturable,
        )
        self.pi_optim = torch.optim.Adam(
            self.model._pi.parameters(), lr=cfg.lr, eps=1e-5, capturable=capturable
        )
        self.scale = RunningScale(cfg.tau).to(self.device)
        self.model.eval()
        self.num_updates = 0
        self._update_fn = self._update
        if cfg.compile:
            mode = "reduce-overhead" if self.device.type == "cuda" else None
            self._update_fn = torch.compile(self._update, mode=mode)

    @property
    def seed_steps(self) -> int:
        c = self.cfg
        return c.seed_steps if c.seed_steps is not None else max(1000, 5 * self.episode_length)

    @property
    def history(self) -> int:
        """Observations before o_0 that training sequences carry for the LSTM (burn-in)."""
        return self.cfg.lstm_window - 1 if self.cfg.lstm_dim > 0 else 0

    # --- acting ------------------------------------------------------------------------------
    def new_acting_state(self, num_envs: int) -> TDMPC2ActingState:
        return TDMPC2ActingState(self, num_envs)

    @torch.no_grad()
    def act(self, obs, first, state: TDMPC2ActingState, task=None, eval_mode: bool = False):
        """Actions in [-1, 1]^A for a batch of environments. `first[e]` marks the first
        observation of an episode: the horizon resets to H_base and the warm start is dropped."""
        c = self.cfg
        obs = torch.as_tensor(np.asarray(obs), dtype=torch.float32, device=self.device)
        first = torch.as_tensor(np.asarray(first), dtype=torch.bool, device=self.device)
        task = (
            None if task is None else torch.as_tensor(np.asarray(task), device=self.device).long()
        )
        seq, pos = state.window.push(obs, first)
        z = self.model.encode(self.model.observe(seq, pos)[:, 0], task)
        if not c.mpc:
            a, mean_a, _ = self.model.pi(z, task)
            return (mean_a if eval_mode else a).cpu().numpy()
        state.horizon = torch.where(first, c.horizon, state.horizon)  # H_0 = H_base
        result = plan(
            self.model, z, state.horizon, state.prev_mean, first, c, self.discount, task, eval_mode
        )
        state.prev_mean = result.mean
        state.sigma_bar = result.sigma_bar
        state.last_horizon = state.horizon.clone()
        if c.adaptive_horizon:  # eq. (H): the horizon of the next control step
            state.horizon = adaptive_horizon(
                result.sigma_bar, c.horizon, c.horizon_max, c.horizon_tau, c.horizon_alpha
            )
        return result.action.cpu().numpy()

    # --- learning ------------------------------------------------------------------------------
    def update(self, buffer: ReplayBuffer) -> dict[str, float]:
        c = self.cfg
        b = buffer.sample(c.batch_size, c.horizon, self.history)
        dev = self.device
        self.model.train()
        if self.cfg.compile and dev.type == "cuda":
            torch.compiler.cudagraph_mark_step_begin()
        out = self._update_fn(
            b.obs_seq.to(dev, non_blocking=True),
            b.pos.to(dev),
            b.action.to(dev),
            b.reward.to(dev),
            b.terminated.to(dev),
            b.task.to(dev) if c.num_tasks > 1 else None,
        )
        self.model.eval()
        self.num_updates += 1
        return out

    def _update(self, obs_seq, pos, action, reward, terminated, task):
        c, m = self.cfg, self.model
        H = action.shape[0]
        rho = c.rho ** torch.arange(H, device=action.device, dtype=torch.float32)
        x = m.observe(obs_seq, pos).transpose(0, 1)  # [H+1, B, in]: encoder inputs of o_0..o_H
        with torch.no_grad():  # targets: encodings of o_1..o_H and TD targets
            next_z = m.encode(x[1:].detach(), task)
            a_next = m.pi(next_z, task)[0]
            q_next = m.Q(next_z, a_next, task, return_type="min", target=True)
            td_target = reward + self.discount * (1.0 - terminated.float()) * q_next

        # latent rollout from o_0 with the recorded actions
        z = m.encode(x[0], task)
        zs = [z]
        consistency = 0.0
        for t in range(H):
            z = m.next(z, action[t], task)
            consistency = consistency + F.mse_loss(z, next_z[t]) * rho[t]
            zs.append(z)
        zs = torch.stack(zs)  # [H+1, B, L]
        q_logits = m.Q(zs[:-1], action, task, return_type="all")  # [num_q, H, B, bins]
        r_logits = m.reward(zs[:-1], action, task)  # [H, B, bins]
        bins = (c.num_bins, c.vmin, c.vmax)
        reward_loss = (soft_ce(r_logits, reward, *bins).mean(-1) * rho).sum() / H
        value_loss = (
            soft_ce(q_logits, td_target.unsqueeze(0).expand_as(q_logits[..., 0]), *bins).mean(-1)
            * rho
        ).sum() / (H * c.num_q)
        consistency = consistency / H
        total = (
            c.consistency_coef * consistency
            + c.reward_coef * reward_loss
            + c.value_coef * value_loss
        )
        total.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(
            [p for g in self.optim.param_groups for p in g["params"]], c.grad_clip_norm
        )
        self.optim.step()
        self.optim.zero_grad(set_to_none=True)

        # policy prior: maximise scaled Q (critics detached) plus a small entropy bonus
        zs = zs.detach()
        a, _, log_pi = m.pi(zs, task)
        q = m.Q(zs, a, task, return_type="avg", detach=True)  # [H+1, B]
        self.scale.update(q[0])
        q = q / self.scale.value
        rho_pi = c.rho ** torch.arange(H + 1, device=q.device, dtype=torch.float32)
        pi_loss = ((c.entropy_coef * log_pi - q).mean(-1) * rho_pi).mean()
        pi_loss.backward()
        torch.nn.utils.clip_grad_norm_(m._pi.parameters(), c.grad_clip_norm)
        self.pi_optim.step()
        self.pi_optim.zero_grad(set_to_none=True)
        m.soft_update_target_Q()
        return {
            "consistency_loss": consistency.detach(),
            "reward_loss": reward_loss.detach(),
            "value_loss": value_loss.detach(),
            "pi_loss": pi_loss.detach(),
            "total_loss": total.detach(),
            "grad_norm": grad_norm.detach(),
            "pi_scale": self.scale.value.detach().clone(),
        }

    # --- state ---------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "model": self.model.state_dict(),
            "optim": self.optim.state_dict(),
            "pi_optim": self.pi_optim.state_dict(),
            "scale": self.scale.state_dict(),
            "num_updates": self.num_updates,
        }

    def load_state_dict(self, state: dict) -> None:
        self.model.load_state_dict(state["model"])
        self.optim.load_state_dict(state["optim"])
        self.pi_optim.load_state_dict(state["pi_optim"])
        self.scale.load_state_dict(state["scale"])
        self.num_updates = int(state["num_updates"])
