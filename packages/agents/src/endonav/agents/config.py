"""Every hyperparameter of the two agents, with its source.

`TDMPC2Config` defaults are the paper's (Robertshaw et al., "Progressive Experience Fusion ...",
section "TD-MPC2"): the 5M-parameter TD-MPC2 model, replay capacity 1e7, batch 1024, MPPI with
512 samples / 6 iterations / 64 elites / 24 policy trajectories / horizon 3, and the adaptive
horizon with tau = 0.2 and H_base = 3. Where the paper is silent the TD-MPC2 reference defaults
(nicklashansen/tdmpc2, `config.yaml`) are used and the comment says "ref". Where neither says
anything the comment says "endonav choice".
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

# TD-MPC2 model sizes (ref `common/parser.py` MODEL_SIZE); the key is millions of parameters.
MODEL_SIZES: dict[int, dict[str, int]] = {
    1: {"enc_dim": 256, "mlp_dim": 384, "latent_dim": 128, "num_enc_layers": 2, "num_q": 2},
    5: {"enc_dim": 256, "mlp_dim": 512, "latent_dim": 512, "num_enc_layers": 2, "num_q": 5},
    19: {"enc_dim": 1024, "mlp_dim": 1024, "latent_dim": 768, "num_enc_layers": 3, "num_q": 5},
    48: {"enc_dim": 1792, "mlp_dim": 1792, "latent_dim": 768, "num_enc_layers": 4, "num_q": 5},
    317: {"enc_dim": 4096, "mlp_dim": 4096, "latent_dim": 1376, "num_enc_layers": 5, "num_q": 8},
}

AMP_MODES = ("off", "bf16")  # TDMPC2Config.amp: float32 throughout, or bf16 autocast forwards


@dataclass
class TDMPC2Config:
    # --- architecture: the paper's 5M configuration -------------------------------------
    enc_dim: int = 256
    mlp_dim: int = 512
    latent_dim: int = 512
    num_enc_layers: int = 2
    num_q: int = 5
    simnorm_dim: int = 8
    num_bins: int = 101  # two-hot discrete regression of reward and value, in symlog space
    vmin: float = -10.0  # ref: symlog range of the bins
    vmax: float = 10.0
    dropout: float = 0.01  # ref: dropout in the first layer of each Q-function
    num_tasks: int = 1  # > 1 switches on the learned task embedding (multi-task agent)
    task_dim: int = 96  # ref: size of the task embedding
    # LSTM observation embedder in front of the encoder (paper: "An LSTM-based observation
    # embedder was additionally used"); size and window are an endonav choice, 0 switches it off.
    lstm_dim: int = 128
    lstm_window: int = 8  # observations the LSTM sees when embedding o_t (o_{t-7} .. o_t)

    # --- optimisation --------------------------------------------------------------------
    batch_size: int = 1024  # paper (ref: 256)
    buffer_size: int = 10_000_000  # paper (ref: 1e6)
    lr: float = 3e-4  # ref
    enc_lr_scale: float = 0.3  # ref: encoder (and LSTM, task embedding) learn 0.3x slower
    grad_clip_norm: float = 20.0  # ref
    rho: float = 0.5  # ref: temporal weight rho^t of the multi-step losses
    consistency_coef: float = 20.0  # ref
    reward_coef: float = 0.1  # ref
    value_coef: float = 0.1  # ref
    entropy_coef: float = 1e-4  # ref
    tau: float = 0.01  # ref: EMA rate of the target Q-functions (and of the Q scale)
    log_std_min: float = -10.0  # ref
    log_std_max: float = 2.0  # ref
    discount_denom: float = 5.0  # ref: gamma = clip((L/5 - 1)/(L/5), 0.95, 0.995) ...
    discount_min: float = 0.95  # ... for an episode length L
    discount_max: float = 0.995
    discount: float | None = None  # set to override the heuristic above
    seed_steps: int | None = None  # ref: max(1000, 5 * episode_length) random steps
    utd: float = 1.0  # gradient updates per environment step (ref: 1)
    # Episodic tasks (ref `episodic`): a termination head trained on the terminal flags, and
    # MPPI adds no reward or value after a state it predicts terminal. On for navigation.
    episodic: bool = False
    termination_coef: float = 1.0  # ref

    # --- planning: MPPI (paper eqs. mppi_return .. mppi_update) ----------------------------
    mpc: bool = True  # False acts with the policy prior alone
    iterations: int = 6  # K
    num_samples: int = 512  # N
    num_elites: int = 64  # E
    num_pi_trajs: int = 24  # N_pi
    horizon: int = 3  # H_base
    min_std: float = 0.05  # sigma_min (ref)
    max_std: float = 2.0  # sigma_max (ref)
    temperature: float = 0.5  # beta (ref)

    # --- adaptive horizon (paper eqs. sigma and H) ------------------------------------------
    adaptive_horizon: bool = False  # False is base TD-MPC2 (fixed H_base)
    horizon_tau: float = 0.2  # tau, the residual-dispersion threshold (paper)
    horizon_alpha: float = 1.0  # alpha (paper leaves it open; endonav choice)
    horizon_max: int = 8  # H_max (paper leaves it open; endonav choice)

    # --- speed ---------------------------------------------------------------------------------
    # On a GPU, capture the whole gradient update (sampled batch copied into static buffers,
    # forward, backward, both Adam steps, EMA) and each MPPI plan shape as one CUDA graph each
    # (endonav choice; ignored on the CPU, where the same code runs eagerly).
    cuda_graph: bool = True
    compile: bool = False  # torch.compile the update (inside the CUDA graph when cuda_graph)
    # Mixed precision (endonav choice, opt-in): "bf16" runs the forward passes of the update and
    # of the MPPI planner under torch.autocast(bfloat16) (matmuls, LSTM in bf16); parameters,
    # optimiser state, LayerNorm + Mish, SimNorm, two-hot softmaxes, losses and the EMA stay in
    # float32. "off" is plain float32. Unlike the two above it changes the numbers, so it is part
    # of the learning config that checkpoints record (a checkpoint without it ran with "off").
    amp: str = "off"

    def __post_init__(self) -> None:
        if self.num_elites > self.num_samples:
            raise ValueError(f"num_elites={self.num_elites} > num_samples={self.num_samples}")
        if self.num_pi_trajs >= self.num_samples:
            raise ValueError("num_pi_trajs must leave some Gaussian samples")
        if self.latent_dim % self.simnorm_dim:
            raise ValueError(f"latent_dim={self.latent_dim} not divisible by simnorm_dim")
        if self.horizon < 1 or self.horizon_max < self.horizon:
            raise ValueError("need 1 <= horizon (H_base) <= horizon_max")
        if self.amp not in AMP_MODES:
            raise ValueError(
                f"TDMPC2Config.amp={self.amp!r}: must be one of {', '.join(map(repr, AMP_MODES))}"
            )

    @property
    def max_plan_horizon(self) -> int:
        """Longest horizon MPPI can be asked for (H_max if adaptive, else H_base)."""
        return self.horizon_max if self.adaptive_horizon else self.horizon

    @classmethod
    def for_model_size(cls, size: int, **overrides) -> TDMPC2Config:
        if size not in MODEL_SIZES:
            raise ValueError(f"model size {size} not in {sorted(MODEL_SIZES)}")
        return cls(**{**MODEL_SIZES[size], **overrides})

    def replace(self, **changes) -> TDMPC2Config:
        return dataclasses.replace(self, **changes)


@dataclass
class SACConfig:
    """SAC with an LSTM embedder (stEVE baseline). Values: CleanRL `sac_continuous_action.py`
    unless noted; LSTM size and window are an endonav choice (the paper does not give them)."""

    hidden_dims: list[int] = field(default_factory=lambda: [256, 256])
    lstm_dim: int = 64  # 0 switches the embedder off
    lstm_window: int = 8
    gamma: float = 0.99
    tau: float = 0.005  # target critic EMA
    batch_size: int = 256
    buffer_size: int = 1_000_000
    policy_lr: float = 3e-4
    q_lr: float = 1e-3
    policy_frequency: int = 2  # delayed actor updates (each does policy_frequency steps)
    target_network_frequency: int = 1
    alpha: float = 0.2  # initial entropy temperature
    autotune: bool = True  # automatic entropy tuning to target entropy -|A|
    learning_starts: int = 5000  # random steps before learning
    utd: float = 1.0
    log_std_min: float = -5.0
    log_std_max: float = 2.0

    def replace(self, **changes) -> SACConfig:
        return dataclasses.replace(self, **changes)
