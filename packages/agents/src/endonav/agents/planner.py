"""MPPI planning in the latent space of the world model, and the adaptive planning horizon.

Equation names are the paper's (section "TD-MPC2" and "Adaptive horizon"):
  eq. (mppi_return)  G = sum_h gamma^h r(z_h, a_h) + gamma^H Q-bar(z_H, a~pi(z_H))
  eq. (mppi_weights) s = exp(beta (G - G_max)), w = s / sum_elites s
  eq. (mppi_update)  mu = sum w a, v = sum w (a - mu)^2, sigma = clip(sqrt v, sigma_min, sigma_max)
  eq. (sigma)        sigma_bar = mean of the final sigma over the current horizon and action dims
  eq. (H)            dH = ceil(alpha [sigma_bar / tau - 1]_+), H_next = min(H_max, H_base + dH)

Everything is batched over environments: every tensor leads with [E] (environments), and each
environment may plan with its own horizon H_e. One set of forward passes serves all of them: the
rollout runs to max_e H_e, rewards past an environment's own horizon are masked out and its
terminal value is read at its own H_e.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .config import TDMPC2Config


@dataclass
class PlanResult:
    action: torch.Tensor  # [E, A], the first action of the chosen elite (plus noise if training)
    mean: torch.Tensor  # [E, H_cap, A], the final proposal mean (zero past each env's horizon)
    std: torch.Tensor  # [E, H_cap, A], the final proposal std (zero past each env's horizon)
    sigma_bar: torch.Tensor  # [E], eq. (sigma)


def mppi_return(
    model,
    z: torch.Tensor,
    actions: torch.Tensor,
    horizon: torch.Tensor,
    discount: float,
    task: torch.Tensor | None = None,
) -> torch.Tensor:
    """eq. (mppi_return): predicted return of each candidate sequence.

    z [E, N, L] start latents, actions [E, N, H, A] with H = max(horizon), horizon [E].
    Returns G [E, N]."""
    H = actions.shape[2]
    valid = torch.arange(H, device=z.device) < horizon[:, None]  # [E, H]: h < H_e
    G = torch.zeros(z.shape[:2], device=z.device, dtype=torch.float32)
    episodic = getattr(model, "_termination", None) is not None
    alive = torch.ones_like(G)  # 0 once a predicted terminal state was passed (episodic)
    z_terminal = z
    for h in range(H):
        r = model.reward_value(z, actions[:, :, h], task)  # r_eta(z_h, a_h)
        G = G + (discount**h) * r * valid[:, h, None] * alive
        z = model.next(z, actions[:, :, h], task)  # z_{h+1} = d(z_h, a_h)
        z_terminal = torch.where((horizon == h + 1)[:, None, None], z, z_terminal)
        if episodic:  # ref `episodic`: nothing is added after a predicted termination
            ended = (model.termination(z, task) > 0.5) & valid[:, h, None]
            alive = alive * (~ended).to(alive.dtype)
    a_terminal = model.pi(z_terminal, task)[0]  # a~ ~ pi(. | z_H)
    q_terminal = model.Q(z_terminal, a_terminal, task, return_type="avg")  # Q-bar: mean of 2
    return G + torch.pow(discount, horizon.to(G.dtype))[:, None] * q_terminal * alive


def mppi_update(
    G: torch.Tensor,
    actions: torch.Tensor,
    num_elites: int,
    temperature: float,
    min_std: float,
    max_std: float,
):
    """eqs. (mppi_weights) and (mppi_update) for one iteration.

    G [E, N], actions [E, N, H, A]. Returns (mean [E, H, A], std [E, H, A], elite index
    [E, num_elites], elite weights w [E, num_elites])."""
    G_elite, elite = torch.topk(G, num_elites, dim=1)  # the elite set E_t^(j)
    elite_actions = torch.take_along_dim(actions, elite[:, :, None, None], dim=1)
    s = torch.exp(temperature * (G_elite - G_elite.max(dim=1, keepdim=True).values))  # weights
    w = s / s.sum(dim=1, keepdim=True)
    w4 = w[:, :, None, None]
    mean = (w4 * elite_actions).sum(dim=1)  # mu^(j+1)
    var = (w4 * (elite_actions - mean[:, None]) ** 2).sum(dim=1)  # v^(j+1)
    std = torch.clamp(torch.sqrt(var), min_std, max_std)  # sigma^(j+1)
    return mean, std, elite, w


def adaptive_horizon(
    sigma_bar: torch.Tensor, h_base: int, h_max: int, tau: float, alpha: float
) -> torch.Tensor:
    """eq. (H): the horizon for the next control step from the residual dispersion."""
    dH = torch.ceil(alpha * torch.clamp(sigma_bar / tau - 1.0, min=0.0))
    return torch.clamp(h_base + dH, max=h_max).long()


def sigma_bar_of(std: torch.Tensor, horizon: torch.Tensor) -> torch.Tensor:
    """eq. (sigma): mean final std over h < H_e and every action dim. std [E, H, A] -> [E]."""
    valid = (torch.arange(std.shape[1], device=std.device) < horizon[:, None]).to(std.dtype)
    return (std * valid[:, :, None]).sum(dim=(1, 2)) / (horizon.to(std.dtype) * std.shape[2])


@torch.no_grad()
def plan(
    model,
    z: torch.Tensor,
    horizon: torch.Tensor,
    prev_mean: torch.Tensor,
    first: torch.Tensor,
    cfg: TDMPC2Config,
    discount: float,
    task: torch.Tensor | None = None,
    eval_mode: bool = False,
    max_horizon: int | None = None,
) -> PlanResult:
    """MPPI with a policy prior, for E environments at once.

    z [E, L] latents of the current observations; horizon [E] the horizon H_t of each env;
    prev_mean [E, H_cap, A] the previous step's final mean; first [E] True where an episode
    just started (no warm start). `max_horizon` must be `max(horizon)` when given: passing it
    avoids the device-to-host read (which a CUDA graph capture does not allow)."""
    E, A, H_cap = z.shape[0], model.action_dim, prev_mean.shape[1]
    H = int(horizon.max()) if max_horizon is None else int(max_horizon)
    N, N_pi, K = cfg.num_samples, cfg.num_pi_trajs, cfg.iterations
    task_en = None if task is None else task[:, None]  # broadcast over samples

    # N_pi candidates roll out the policy prior through the latent dynamics.
    z_pi = z[:, None].expand(E, N_pi, z.shape[-1])
    pi_actions = torch.empty(E, N_pi, H, A, device=z.device)
    for h in range(H):
        pi_actions[:, :, h] = model.pi(z_pi, task_en)[0]
        if h < H - 1:
            z_pi = model.next(z_pi, pi_actions[:, :, h], task_en)

    # Proposal: the previous mean shifted forward one step (warm start), sigma_max everywhere.
    mean = torch.zeros(E, H, A, device=z.device)
    shifted = prev_mean[:, 1 : H + 1]
    mean[:, : shifted.shape[1]] = torch.where(first[:, None, None], 0.0, shifted)
    std = torch.full((E, H, A), cfg.max_std, device=z.device)
    z_n = z[:, None].expand(E, N, z.shape[-1])

    for _ in range(K):
        noise = torch.randn(E, N - N_pi, H, A, device=z.device)
        sampled = (mean[:, None] + std[:, None] * noise).clamp(-1.0, 1.0)  # bounded actions
        actions = torch.cat([pi_actions, sampled], dim=1)  # [E, N, H, A]
        G = mppi_return(model, z_n, actions, horizon, discount, task_en).nan_to_num(0.0)
        mean, std, elite, w = mppi_update(
            G, actions, cfg.num_elites, cfg.temperature, cfg.min_std, cfg.max_std
        )

    # Pick one elite sequence with probability w (eq. mppi_weights); apply its first action.
    chosen = sample_categorical(w)  # [E, 1]
    seq = torch.take_along_dim(actions, torch.take_along_dim(elite, chosen, 1)[:, :, None, None], 1)
    action = seq[:, 0, 0]
    if not eval_mode:
        action = action + std[:, 0] * torch.randn(E, A, device=z.device)  # exploration
    sigma_bar = sigma_bar_of(std, horizon)
    valid = (torch.arange(H, device=z.device) < horizon[:, None])[:, :, None]
    out_mean = torch.zeros(E, H_cap, A, device=z.device)
    out_std = torch.zeros(E, H_cap, A, device=z.device)
    out_mean[:, :H] = mean * valid
    out_std[:, :H] = std * valid
    return PlanResult(action.clamp(-1.0, 1.0), out_mean, out_std, sigma_bar)


def sample_categorical(w: torch.Tensor) -> torch.Tensor:
    """One index per row drawn with probability w [E, n] -> [E, 1].

    The same draw as `torch.multinomial(w, 1)` (whose one-sample path is exactly this
    exponential race, argmax w / q with q ~ Exp(1)), without the validity checks that read the
    device from the host and so cannot be captured in a CUDA graph."""
    q = torch.empty_like(w).exponential_(1)
    return (w / q).argmax(dim=-1, keepdim=True)


def discount_for(episode_length: int, cfg: TDMPC2Config) -> float:
    """ref heuristic: gamma grows with the episode length, clipped to [0.95, 0.995]."""
    if cfg.discount is not None:
        return cfg.discount
    frac = episode_length / cfg.discount_denom
    return min(max((frac - 1) / frac, cfg.discount_min), cfg.discount_max)


__all__ = [
    "PlanResult",
    "adaptive_horizon",
    "discount_for",
    "mppi_return",
    "mppi_update",
    "plan",
    "sample_categorical",
    "sigma_bar_of",
]
