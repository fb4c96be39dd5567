"""Per-environment acting state shared by the agents: the observation window the LSTM
embedder sees, and (for TD-MPC2) the warm-start mean and the current planning horizon."""

from __future__ import annotations

import numpy as np
import torch


def as_tensor(x, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """A tensor on `device` from a tensor (no copy if already there) or an array."""
    if torch.is_tensor(x):
        return x.to(device=device, dtype=dtype)
    return torch.as_tensor(np.asarray(x), dtype=dtype, device=device)


def like_input(action: torch.Tensor, obs):
    """Actions as the caller gave observations: a tensor for a tensor, else a NumPy array."""
    return action if torch.is_tensor(obs) else action.cpu().numpy()


class ObservationWindow:
    """The last `window` observations of each environment's current episode, left-aligned:
    seq[e, :length[e]] holds o_{t-length+1} .. o_t. Mirrors ReplayBuffer.sample(history=...)."""

    def __init__(self, num_envs: int, obs_dim: int, window: int, device: torch.device):
        self.window = max(window, 1)
        self.seq = torch.zeros(num_envs, self.window, obs_dim, device=device)
        self.length = torch.zeros(num_envs, dtype=torch.long, device=device)

    def push(self, obs: torch.Tensor, first: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Append o_t (after clearing environments whose episode just started); returns the
        window and the position of o_t in it, [E, 1]."""
        self.length = torch.where(first, 0, self.length)
        full = self.length >= self.window
        # drop the oldest observation of full windows (no host read of `full`: no GPU sync)
        self.seq.copy_(torch.where(full[:, None, None], torch.roll(self.seq, -1, 1), self.seq))
        self.length = torch.where(full, self.window - 1, self.length)
        self.seq[torch.arange(len(obs), device=obs.device), self.length] = obs
        self.length = self.length + 1
        return self.seq, (self.length - 1)[:, None]

    def state_dict(self) -> dict:
        return {"seq": self.seq, "length": self.length}

    def load_state_dict(self, state: dict) -> None:
        self.seq.copy_(state["seq"])
        self.length.copy_(state["length"])
