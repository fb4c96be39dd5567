"""Small building blocks of the TD-MPC2 world model: LayerNorm + Mish MLPs, SimNorm, a
vectorised ensemble of Q-functions, and the LSTM observation embedder."""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F


def upcast(x: torch.Tensor) -> torch.Tensor:
    """Low-precision floats (bf16 / fp16: autocast outputs) -> float32; others unchanged (a
    float32 or float64 tensor is returned as it is, so the float32 path computes exactly what it
    did without mixed precision)."""
    return x.float() if x.dtype in (torch.bfloat16, torch.float16) else x


class SimNorm(nn.Module):
    """Simplicial normalisation: softmax over groups of `group` latent dimensions, so the
    latent is a concatenation of points on simplices (TD-MPC2, after Lavoie et al. 2022).
    Computed in float32 (also under bf16 autocast, which would otherwise keep a bf16 input)."""

    def __init__(self, group: int):
        super().__init__()
        self.group = group

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shape = x.shape
        return F.softmax(upcast(x).view(*shape[:-1], -1, self.group), dim=-1).view(shape)


class NormedLinear(nn.Linear):
    """Linear -> (dropout) -> LayerNorm -> activation (Mish unless given). Under bf16 autocast
    the Linear runs in bf16 and LayerNorm + activation in float32 (as CUDA autocast does with
    layer_norm; the explicit cast makes CPU autocast do the same)."""

    def __init__(
        self, in_dim: int, out_dim: int, dropout: float = 0.0, act: nn.Module | None = None
    ):
        super().__init__(in_dim, out_dim)
        self.ln = nn.LayerNorm(out_dim)
        self.act = act if act is not None else nn.Mish()
        self.dropout = nn.Dropout(dropout) if dropout else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = super().forward(x)
        if self.dropout is not None:
            x = self.dropout(x)
        return self.act(self.ln(upcast(x)))


def mlp(
    in_dim: int,
    hidden: list[int],
    out_dim: int,
    out_act: nn.Module | None = None,
    dropout: float = 0.0,
) -> nn.Sequential:
    """TD-MPC2's MLP: NormedLinear hidden layers (dropout in the first only); the last layer is
    plain Linear, or NormedLinear with `out_act` (e.g. SimNorm for latents)."""
    dims = [in_dim, *hidden]
    layers: list[nn.Module] = [
        NormedLinear(dims[i], dims[i + 1], dropout=dropout if i == 0 else 0.0)
        for i in range(len(hidden))
    ]
    layers.append(
        NormedLinear(dims[-1], out_dim, act=out_act) if out_act else nn.Linear(dims[-1], out_dim)
    )
    return nn.Sequential(*layers)


def init_weights(module: nn.Module) -> None:
    """TD-MPC2 initialisation: truncated normal (std 0.02) weights, zero biases."""
    if isinstance(module, nn.Linear):
        nn.init.trunc_normal_(module.weight, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.Embedding):
        nn.init.uniform_(module.weight, -0.02, 0.02)


class EnsembleLinear(nn.Module):
    """`n` independent linear layers applied as one batched matmul: [n, B, in] -> [n, B, out]."""

    def __init__(self, n: int, in_dim: int, out_dim: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(n, in_dim, out_dim))
        self.bias = nn.Parameter(torch.zeros(n, 1, out_dim))
        nn.init.trunc_normal_(self.weight, std=0.02)

    def forward(self, x: torch.Tensor, detach: bool = False, members=None) -> torch.Tensor:
        w, b = (self.weight.detach(), self.bias.detach()) if detach else (self.weight, self.bias)
        if members is not None:
            w, b = w[members], b[members]
        return torch.baddbmm(b, x, w)


class QEnsemble(nn.Module):
    """`num_q` Q-functions of TD-MPC2's shape (two NormedLinear layers, dropout in the first,
    linear head over value bins), evaluated together. Input [..., in] -> logits [num_q, ..., out].
    `detach=True` evaluates with detached weights (the policy loss must not train the critics)."""

    def __init__(self, num_q: int, in_dim: int, hidden: int, out_dim: int, dropout: float):
        super().__init__()
        self.num_q = num_q
        self.l1, self.l2 = (
            EnsembleLinear(num_q, in_dim, hidden),
            EnsembleLinear(num_q, hidden, hidden),
        )
        self.ln1_w, self.ln1_b = (
            nn.Parameter(torch.ones(num_q, 1, hidden)),
            nn.Parameter(torch.zeros(num_q, 1, hidden)),
        )
        self.ln2_w, self.ln2_b = (
            nn.Parameter(torch.ones(num_q, 1, hidden)),
            nn.Parameter(torch.zeros(num_q, 1, hidden)),
        )
        self.head = EnsembleLinear(num_q, hidden, out_dim)
        nn.init.zeros_(self.head.weight)  # ref: Q heads start at zero
        self.dropout = dropout

    def _norm_act(self, x, w, b, detach, members):
        if detach:
            w, b = w.detach(), b.detach()
        if members is not None:
            w, b = w[members], b[members]
        x = upcast(x)  # bf16 autocast: the baddbmm is bf16, LayerNorm + Mish stay float32
        return F.mish(F.layer_norm(x, x.shape[-1:]) * w + b)

    def forward(
        self, x: torch.Tensor, detach: bool = False, members: torch.Tensor | None = None
    ) -> torch.Tensor:
        """`members` (indices) evaluates only those Q-functions."""
        lead = x.shape[:-1]
        n = self.num_q if members is None else len(members)
        x = x.reshape(1, -1, x.shape[-1]).expand(n, -1, -1)
        x = self.l1(x, detach, members)
        x = F.dropout(x, self.dropout, self.training)
        x = self._norm_act(x, self.ln1_w, self.ln1_b, detach, members)
        x = self._norm_act(self.l2(x, detach, members), self.ln2_w, self.ln2_b, detach, members)
        x = self.head(x, detach, members)
        return x.reshape(n, *lead, x.shape[-1])


class LSTMEmbedder(nn.Module):
    """LSTM over an observation window. `forward(seq [B, T, D]) -> features [B, T, F]`; the
    feature at position t summarises seq[:, :t+1] (causal), so right padding is harmless."""

    def __init__(self, obs_dim: int, hidden: int):
        super().__init__()
        self.lstm = nn.LSTM(obs_dim, hidden, batch_first=True)
        self.out_dim = hidden
        for name, p in self.lstm.named_parameters():  # standard uniform init, forget bias 1
            if "weight" in name:
                nn.init.uniform_(p, -1 / math.sqrt(hidden), 1 / math.sqrt(hidden))
            else:
                nn.init.zeros_(p)
                if "bias_ih" in name:
                    p.data[hidden : 2 * hidden] = 1.0

    def forward(self, seq: torch.Tensor) -> torch.Tensor:
        # float32 also under bf16 autocast (TDMPC2Config.amp): CUDA autocast runs an LSTM in
        # float16 whatever the autocast dtype, and that float16 output among the bf16 matmuls
        # made torch.compile fail on the H100 ("Unexpected floating ScalarType in
        # at::autocast::prioritize"); the LSTM is small, and the observations it reads keep
        # their float32 precision (bf16 would round image coordinates to ~1 mm)
        with torch.autocast(device_type=seq.device.type, enabled=False):
            return self.lstm(upcast(seq))[0]
