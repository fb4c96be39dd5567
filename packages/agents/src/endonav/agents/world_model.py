"""TD-MPC2's implicit world model: encoder, latent dynamics, reward head, Q ensemble with an
EMA target, and a tanh-Gaussian policy prior, plus the paper's optional LSTM observation
embedder and a task embedding for multi-task agents. One class of small modules; each method is
one term of the paper's / TD-MPC2's notation (h, d, R, Q, pi)."""

from __future__ import annotations

import copy
import math

import torch
import torch.nn as nn

from .config import TDMPC2Config
from .layers import LSTMEmbedder, QEnsemble, SimNorm, init_weights, mlp, upcast
from .twohot import two_hot_inv


class WorldModel(nn.Module):
    def __init__(self, cfg: TDMPC2Config, obs_dim: int, action_dim: int):
        super().__init__()
        self.cfg, self.obs_dim, self.action_dim = cfg, obs_dim, action_dim
        task_dim = cfg.task_dim if cfg.num_tasks > 1 else 0
        self._task_emb = nn.Embedding(cfg.num_tasks, task_dim, max_norm=1) if task_dim else None
        self._embedder = LSTMEmbedder(obs_dim, cfg.lstm_dim) if cfg.lstm_dim > 0 else None
        enc_in = obs_dim + cfg.lstm_dim + task_dim
        za, bins = cfg.latent_dim + action_dim + task_dim, cfg.num_bins
        self._encoder = mlp(
            enc_in,
            max(cfg.num_enc_layers - 1, 1) * [cfg.enc_dim],
            cfg.latent_dim,
            out_act=SimNorm(cfg.simnorm_dim),
        )
        self._dynamics = mlp(
            za, 2 * [cfg.mlp_dim], cfg.latent_dim, out_act=SimNorm(cfg.simnorm_dim)
        )
        self._reward = mlp(za, 2 * [cfg.mlp_dim], bins)
        self._pi = mlp(cfg.latent_dim + task_dim, 2 * [cfg.mlp_dim], 2 * action_dim)
        self._Qs = QEnsemble(cfg.num_q, za, cfg.mlp_dim, bins, cfg.dropout)
        self._termination = (
            mlp(cfg.latent_dim + task_dim, 2 * [cfg.mlp_dim], 1) if cfg.episodic else None
        )
        self.apply(init_weights)
        nn.init.zeros_(self._reward[-1].weight)  # ref: reward head starts at zero
        self._target_Qs = copy.deepcopy(self._Qs).requires_grad_(False)

    # --- parameters, grouped as the optimisers need them ------------------------------------
    def encoder_parameters(self) -> list[nn.Parameter]:
        mods = [self._encoder, self._embedder, self._task_emb]
        return [p for m in mods if m is not None for p in m.parameters()]

    def model_parameters(self) -> list[nn.Parameter]:
        """Everything the world-model loss trains except the encoder group."""
        term = [] if self._termination is None else list(self._termination.parameters())
        return [*self._dynamics.parameters(), *self._reward.parameters(), *term,
                *self._Qs.parameters()]

    @property
    def total_params(self) -> int:
        """Trainable parameters (the target Qs are not counted, as in the reference)."""
        return sum(p.numel() for p in self.parameters() if p.requires_grad)

    def train(self, mode: bool = True):
        super().train(mode)
        self._target_Qs.train(False)  # the target network never uses dropout
        return self

    @torch.no_grad()
    def soft_update_target_Q(self) -> None:
        """Polyak averaging of the target Q-functions (ref tau = 0.01)."""
        torch._foreach_lerp_(
            list(self._target_Qs.parameters()), list(self._Qs.parameters()), self.cfg.tau
        )

    # --- the model's terms ---------------------------------------------------------------------
    def _with_task(self, x: torch.Tensor, task: torch.Tensor | None) -> torch.Tensor:
        if self._task_emb is None:
            return x
        if task is None:
            raise ValueError("a multi-task world model needs task ids")
        emb = self._task_emb(task.long()).expand(*x.shape[:-1], -1)
        return torch.cat([x, emb], dim=-1)

    def observe(self, obs_seq: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        """Encoder inputs for the observations at positions `pos` [B, K] of the windows
        `obs_seq` [B, T, obs_dim]: the observation itself, and (if configured) the LSTM feature
        summarising the window up to and including it. Returns [B, K, obs_dim + lstm_dim]."""
        index = pos.unsqueeze(-1)
        obs = torch.take_along_dim(obs_seq, index, dim=1)
        if self._embedder is None:
            return obs
        feat = torch.take_along_dim(self._embedder(obs_seq), index, dim=1)
        return torch.cat([obs, feat], dim=-1)

    def encode(self, x: torch.Tensor, task: torch.Tensor | None = None) -> torch.Tensor:
        """h: encoder input -> latent z (SimNorm)."""
        return self._encoder(self._with_task(x, task))

    def next(self, z: torch.Tensor, a: torch.Tensor, task: torch.Tensor | None = None):
        """d: latent dynamics z' = d(z, a)."""
        return self._dynamics(self._with_task(torch.cat([z, a], dim=-1), task))

    def reward(self, z: torch.Tensor, a: torch.Tensor, task: torch.Tensor | None = None):
        """R: reward logits over the two-hot bins."""
        return self._reward(self._with_task(torch.cat([z, a], dim=-1), task))

    def reward_value(self, z, a, task=None) -> torch.Tensor:
        """r_eta(z, a) as a scalar [...]."""
        c = self.cfg
        return two_hot_inv(self.reward(z, a, task), c.num_bins, c.vmin, c.vmax)

    def termination(self, z: torch.Tensor, task: torch.Tensor | None = None,
                    logits: bool = False) -> torch.Tensor:
        """The predicted probability (or logit) that latent z is a terminal state [...]."""
        if self._termination is None:
            raise ValueError("termination head needs TDMPC2Config.episodic = True")
        out = upcast(self._termination(self._with_task(z, task))).squeeze(-1)
        return out if logits else torch.sigmoid(out)

    def pi(self, z: torch.Tensor, task: torch.Tensor | None = None):
        """pi_xi: tanh-squashed Gaussian policy prior. Returns (action, mean action, log_prob),
        in float32 (the head's output is cast: the tanh / log-prob maths is not done in bf16)."""
        mu, log_std = upcast(self._pi(self._with_task(z, task))).chunk(2, dim=-1)
        lo, hi = self.cfg.log_std_min, self.cfg.log_std_max
        log_std = lo + 0.5 * (hi - lo) * (torch.tanh(log_std) + 1)  # ref: bounded log std
        eps = torch.randn_like(mu)
        pre_tanh = mu + eps * log_std.exp()
        log_prob = (-0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        action = torch.tanh(pre_tanh)
        log_prob = log_prob - torch.log(torch.relu(1 - action.pow(2)) + 1e-6).sum(-1)
        return action, torch.tanh(mu), log_prob

    def Q(
        self, z, a, task=None, return_type: str = "min", target: bool = False, detach: bool = False
    ) -> torch.Tensor:
        """Q_psi. `all`: logits of every member [num_q, ..., bins]; `min` / `avg`: the min or
        the mean of two randomly chosen members, as scalars [...] (the paper's Q-bar is `avg`)."""
        x = self._with_task(torch.cat([z, a], dim=-1), task)
        qnet = self._target_Qs if target else self._Qs
        if return_type == "all":
            return qnet(x, detach=detach)
        pair = torch.rand(self.cfg.num_q, device=z.device).argsort()[:2]
        c = self.cfg
        q = two_hot_inv(qnet(x, detach=detach, members=pair), c.num_bins, c.vmin, c.vmax)
        if return_type == "min":
            return q.min(0).values
        if return_type == "avg":
            return q.mean(0)
        raise ValueError(f"unknown return_type {return_type!r}")
