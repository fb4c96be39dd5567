"""Soft actor-critic with an LSTM observation embedder: the SAC baseline of the paper (stEVE).

Twin Q-functions with EMA targets, a tanh-Gaussian policy, automatic entropy tuning towards
-|A|, and the mean action at evaluation. Each network embeds a window of the episode's recent
observations with its own LSTM and concatenates the feature with the current observation.
Hyperparameters and update order follow CleanRL's `sac_continuous_action.py`."""

from __future__ import annotations

import copy
import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from .acting import ObservationWindow, as_tensor, like_input
from .buffer import ReplayBuffer
from .config import SACConfig
from .layers import LSTMEmbedder


def _mlp(in_dim: int, hidden: list[int], out_dim: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for h in hidden:
        layers += [nn.Linear(in_dim, h), nn.ReLU()]
        in_dim = h
    return nn.Sequential(*layers, nn.Linear(in_dim, out_dim))


class _Embedded(nn.Module):
    """o_t and (optionally) the LSTM feature of the window up to o_t."""

    def __init__(self, obs_dim: int, lstm_dim: int):
        super().__init__()
        self.embedder = LSTMEmbedder(obs_dim, lstm_dim) if lstm_dim > 0 else None
        self.out_dim = obs_dim + lstm_dim

    def forward(self, obs_seq: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        index = pos.unsqueeze(-1)
        obs = torch.take_along_dim(obs_seq, index, dim=1)
        if self.embedder is not None:
            obs = torch.cat([obs, torch.take_along_dim(self.embedder(obs_seq), index, 1)], -1)
        return obs  # [B, K, obs_dim + lstm_dim]


class Actor(nn.Module):
    def __init__(self, cfg: SACConfig, obs_dim: int, action_dim: int):
        super().__init__()
        self.embed = _Embedded(obs_dim, cfg.lstm_dim)
        self.net = _mlp(self.embed.out_dim, cfg.hidden_dims, 2 * action_dim)
        self.log_std_min, self.log_std_max = cfg.log_std_min, cfg.log_std_max

    def forward(self, obs_seq, pos):
        """Returns (sampled action, log prob, mean action), actions in [-1, 1]."""
        mean, log_std = self.net(self.embed(obs_seq, pos)).chunk(2, dim=-1)
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (
            torch.tanh(log_std) + 1
        )
        std = log_std.exp()
        pre = mean + std * torch.randn_like(mean)
        action = torch.tanh(pre)
        log_prob = (-0.5 * ((pre - mean) / std).pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(
            -1
        )
        log_prob = log_prob - torch.log(1 - action.pow(2) + 1e-6).sum(-1)
        return action, log_prob, torch.tanh(mean)


class Critic(nn.Module):
    def __init__(self, cfg: SACConfig, obs_dim: int, action_dim: int):
        super().__init__()
        self.embed = _Embedded(obs_dim, cfg.lstm_dim)
        self.net = _mlp(self.embed.out_dim + action_dim, cfg.hidden_dims, 1)

    def forward(self, obs_seq, pos, action):
        return self.net(torch.cat([self.embed(obs_seq, pos), action], -1)).squeeze(-1)


class SACActingState:
    def __init__(self, agent: SAC, num_envs: int):
        self.window = ObservationWindow(
            num_envs, agent.obs_dim, agent.cfg.lstm_window, agent.device
        )

    def state_dict(self) -> dict:
        return {"window": self.window.state_dict()}

    def load_state_dict(self, s: dict) -> None:
        self.window.load_state_dict(s["window"])


class SAC:
    name = "sac"

    def __init__(
        self,
        cfg: SACConfig,
        obs_dim: int,
        action_dim: int,
        episode_length: int,
        device: str | torch.device = "cpu",
    ):
        self.cfg, self.obs_dim, self.action_dim = cfg, obs_dim, action_dim
        self.device = torch.device(device)
        self.episode_length = episode_length
        self.actor = Actor(cfg, obs_dim, action_dim).to(self.device)
        self.q1, self.q2 = (Critic(cfg, obs_dim, action_dim).to(self.device) for _ in range(2))
        self.q1_target = copy.deepcopy(self.q1).requires_grad_(False)
        self.q2_target = copy.deepcopy(self.q2).requires_grad_(False)
        self.q_optim = torch.optim.Adam([*self.q1.parameters(), *self.q2.parameters()], lr=cfg.q_lr)
        self.actor_optim = torch.optim.Adam(self.actor.parameters(), lr=cfg.policy_lr)
        self.target_entropy = -float(action_dim)
        self.log_alpha = torch.tensor(math.log(cfg.alpha), device=self.device, requires_grad=True)
        self.alpha_optim = torch.optim.Adam([self.log_alpha], lr=cfg.q_lr)
        self.num_updates = 0

    @property
    def seed_steps(self) -> int:
        return self.cfg.learning_starts

    @property
    def history(self) -> int:
        return self.cfg.lstm_window - 1 if self.cfg.lstm_dim > 0 else 0

    def new_acting_state(self, num_envs: int) -> SACActingState:
        return SACActingState(self, num_envs)

    @torch.no_grad()
    def act(self, obs, first, state: SACActingState, task=None, eval_mode: bool = False):
        given = obs
        obs = as_tensor(obs, torch.float32, self.device)
        first = as_tensor(first, torch.bool, self.device)
        seq, pos = state.window.push(obs, first)
        action, _, mean = self.actor(seq, pos)
        return like_input((mean if eval_mode else action)[:, 0], given)

    def update(self, buffer: ReplayBuffer) -> dict[str, float]:
        c = self.cfg
        b = buffer.sample(c.batch_size, 1, self.history)
        obs_seq, dev = b.obs_seq.to(self.device), self.device
        pos0, pos1 = b.pos[:, :1].to(dev), b.pos[:, 1:2].to(dev)
        action, reward = b.action[0].to(dev)[:, None], b.reward[0].to(dev)[:, None]
        not_done = 1.0 - b.terminated[0].to(dev).float()[:, None]
        alpha = self.log_alpha.exp().detach()
        with torch.no_grad():
            a_next, logp_next, _ = self.actor(obs_seq, pos1)
            q_next = (
                torch.min(
                    self.q1_target(obs_seq, pos1, a_next), self.q2_target(obs_seq, pos1, a_next)
                )
                - alpha * logp_next
            )
            target = reward + not_done * c.gamma * q_next
        q_loss = F.mse_loss(self.q1(obs_seq, pos0, action), target) + F.mse_loss(
            self.q2(obs_seq, pos0, action), target
        )
        self.q_optim.zero_grad()
        q_loss.backward()
        self.q_optim.step()
        info = {"q_loss": q_loss.detach(), "alpha": alpha}
        if self.num_updates % c.policy_frequency == 0:  # delayed, several actor steps (CleanRL)
            for _ in range(c.policy_frequency):
                a, logp, _ = self.actor(obs_seq, pos0)
                q = torch.min(self.q1(obs_seq, pos0, a), self.q2(obs_seq, pos0, a))
                actor_loss = (self.log_alpha.exp().detach() * logp - q).mean()
                self.actor_optim.zero_grad()
                actor_loss.backward()
                self.actor_optim.step()
                if c.autotune:
                    alpha_loss = (
                        -self.log_alpha.exp() * (logp.detach() + self.target_entropy)
                    ).mean()
                    self.alpha_optim.zero_grad()
                    alpha_loss.backward()
                    self.alpha_optim.step()
            info["actor_loss"] = actor_loss.detach()
        if self.num_updates % c.target_network_frequency == 0:
            with torch.no_grad():
                for net, tgt in ((self.q1, self.q1_target), (self.q2, self.q2_target)):
                    torch._foreach_lerp_(list(tgt.parameters()), list(net.parameters()), c.tau)
        self.num_updates += 1
        return info

    def state_dict(self) -> dict:
        return {
            "actor": self.actor.state_dict(),
            "q1": self.q1.state_dict(),
            "q2": self.q2.state_dict(),
            "q1_target": self.q1_target.state_dict(),
            "q2_target": self.q2_target.state_dict(),
            "q_optim": self.q_optim.state_dict(),
            "actor_optim": self.actor_optim.state_dict(),
            "alpha_optim": self.alpha_optim.state_dict(),
            "log_alpha": self.log_alpha.detach(),
            "num_updates": self.num_updates,
        }

    def load_state_dict(self, s: dict) -> None:
        for k in ("actor", "q1", "q2", "q1_target", "q2_target"):
            getattr(self, k).load_state_dict(s[k])
        for k in ("q_optim", "actor_optim", "alpha_optim"):
            getattr(self, k).load_state_dict(s[k])
        with torch.no_grad():
            self.log_alpha.copy_(s["log_alpha"])
        self.num_updates = int(s["num_updates"])
