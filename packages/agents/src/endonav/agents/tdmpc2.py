"""The TD-MPC2 agent: acting by MPPI (with the adaptive horizon), and the model update.

The update follows the TD-MPC2 reference line by line: a latent rollout over `horizon` steps with
joint-embedding consistency, two-hot reward and value losses weighted rho^t, TD targets from the
EMA target Qs with the policy prior's action, then a policy update on detached latents against
scaled Q with a small entropy bonus, then the EMA step.

On a GPU (`cfg.cuda_graph`, the default) the whole update is one CUDA graph: the sampled batch is
copied into static input buffers, and forward, both backward passes, gradient clipping, both
fused Adam steps (`capturable=True`) and the EMA step replay with a single launch; the losses
come back as device tensors. Each MPPI plan shape (number of environments, horizon, eval mode) is
captured the same way. The graphs run the same code as the eager path (`_update`, `_plan_body`);
on the CPU that code simply runs eagerly.

`cfg.amp = "bf16"` (opt-in) runs the forward passes of `_update` and of the planner under
`torch.autocast(bfloat16)`; the backward passes, the optimiser steps, the losses' reductions and
the EMA run outside it in float32. The autocast context is entered inside `_update` and
`_plan_body`, so torch.compile and the CUDA graphs capture it like any other code."""

from __future__ import annotations

import contextlib
import warnings

import torch
import torch.nn.functional as F

from .acting import ObservationWindow, as_tensor, like_input
from .buffer import ReplayBuffer
from .config import TDMPC2Config
from .layers import upcast
from .planner import adaptive_horizon, discount_for, plan
from .twohot import soft_ce
from .world_model import WorldModel


class RunningScale(torch.nn.Module):
    """EMA of the 5-95 percentile range of Q (at least 1) that normalises the policy loss."""

    def __init__(self, tau: float):
        super().__init__()
        self.tau = tau
        self.register_buffer("value", torch.ones(()))
        # the quantiles as a device tensor (a host list would be a copy inside a CUDA graph)
        self.register_buffer("_q", torch.tensor([0.05, 0.95]), persistent=False)

    def update(self, q: torch.Tensor) -> None:
        lo, hi = torch.quantile(q.detach().flatten().float(), self._q)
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


LOSS_KEYS = (
    "consistency_loss",
    "reward_loss",
    "value_loss",
    "pi_loss",
    "total_loss",
    "termination_loss",
    "grad_norm",
    "pi_scale",
)
GRAPH_WARMUP = 2  # eager updates (on a side stream) before the update graph is captured


class _PlanGraph:
    """Static inputs, outputs and the CUDA graph of one MPPI plan shape."""

    def __init__(self, inputs: tuple):
        self.inputs = tuple(None if x is None else x.clone() for x in inputs)
        self.graph: torch.cuda.CUDAGraph | None | bool = None  # False: capture failed
        self.outputs: tuple | None = None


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
        # on a GPU: one fused Adam kernel per step, its state on the device (graph-capturable)
        capturable = self.device.type == "cuda"
        fused = True if capturable else None
        self.optim = torch.optim.Adam(
            [
                {"params": self.model.encoder_parameters(), "lr": cfg.lr * cfg.enc_lr_scale},
                {"params": self.model.model_parameters()},
            ],
            lr=cfg.lr,
            capturable=capturable,
            fused=fused,
        )
        self.pi_optim = torch.optim.Adam(
            self.model._pi.parameters(), lr=cfg.lr, eps=1e-5, capturable=capturable, fused=fused
        )
        self.scale = RunningScale(cfg.tau).to(self.device)
        self.model.eval()
        self.num_updates = 0
        # CUDA graphs: `use_graph` on the CPU runs the graphed path's code eagerly (tests).
        self.use_graph = bool(cfg.cuda_graph and self.device.type == "cuda")
        self.graph_error: str | None = None  # why capture failed (then the update is eager)
        self._static: tuple | None = None  # static batch buffers the update graph reads
        self._graph: torch.cuda.CUDAGraph | None = None
        self._graph_out: torch.Tensor | None = None  # [len(LOSS_KEYS)] written by the graph
        self._warm = 0
        self._plan_graphs: dict[tuple, _PlanGraph] = {}
        self._update_fn = self._update
        if cfg.compile:  # inside our own graph: plain inductor kernels, no cudagraph trees
            cuda = self.device.type == "cuda"
            mode = "reduce-overhead" if cuda and not self.use_graph else None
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
        given = obs
        obs = as_tensor(obs, torch.float32, self.device)
        first = as_tensor(first, torch.bool, self.device)
        task = None if task is None else as_tensor(task, torch.long, self.device)
        seq, pos = state.window.push(obs, first)
        if not c.mpc:
            with self._amp():
                z = self.model.encode(self.model.observe(seq, pos)[:, 0], task)
                a, mean_a, _ = self.model.pi(z, task)
            return like_input(mean_a if eval_mode else a, given)
        state.horizon = torch.where(first, c.horizon, state.horizon)  # H_0 = H_base
        inputs = (seq, pos, state.horizon, state.prev_mean, first, task)
        if self.use_graph:
            action, mean, sigma_bar = self._plan_graphed(inputs, eval_mode)
        else:
            action, mean, sigma_bar = self._plan_body(inputs, eval_mode, None)
        state.prev_mean = mean
        state.sigma_bar = sigma_bar
        state.last_horizon = state.horizon.clone()
        if c.adaptive_horizon:  # eq. (H): the horizon of the next control step
            state.horizon = adaptive_horizon(
                sigma_bar, c.horizon, c.horizon_max, c.horizon_tau, c.horizon_alpha
            )
        return like_input(action, given)

    def _plan_body(self, inputs: tuple, eval_mode: bool, max_horizon: int | None):
        """Encode o_t and plan: (action [E, A], final mean [E, H_cap, A], sigma_bar [E])."""
        seq, pos, horizon, prev_mean, first, task = inputs
        m, c = self.model, self.cfg
        with self._amp():  # the latents, returns and MPPI statistics come out in float32
            z = m.encode(m.observe(seq, pos)[:, 0], task)
            r = plan(
                m, z, horizon, prev_mean, first, c, self.discount, task, eval_mode, max_horizon
            )
        return r.action, r.mean, r.sigma_bar

    def _amp(self):
        """The autocast context of the forward passes (`cfg.amp`); a no-op when "off"."""
        if self.cfg.amp == "bf16":
            return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def _plan_graphed(self, inputs: tuple, eval_mode: bool):
        """`_plan_body` through one CUDA graph per (envs, horizon, eval mode, tasks): the first
        call of a shape runs eagerly (warm-up), the second captures, later ones replay."""
        H = int(inputs[2].max())  # the rollout length fixes the graph (one host read per step)
        if self.device.type != "cuda":
            return self._plan_body(inputs, eval_mode, H)
        key = (inputs[0].shape[0], H, bool(eval_mode), inputs[5] is not None)
        entry = self._plan_graphs.get(key)
        if entry is None:  # warm-up: eager, on a side stream
            self._plan_graphs[key] = entry = _PlanGraph(inputs)
            return self._on_side_stream(lambda: self._plan_body(entry.inputs, eval_mode, H))
        for dst, src in zip(entry.inputs, inputs, strict=True):
            if dst is not None:
                dst.copy_(src)
        if entry.graph is False:  # capture failed for this shape: eager
            return self._plan_body(entry.inputs, eval_mode, H)
        if entry.graph is None:
            graph = torch.cuda.CUDAGraph()
            try:
                with torch.cuda.graph(graph):
                    entry.outputs = self._plan_body(entry.inputs, eval_mode, H)
            except Exception as err:
                entry.graph = False
                self.graph_error = f"plan {key}: {type(err).__name__}: {err}"
                warnings.warn(f"MPPI plan not graphed, running eagerly: {err}", stacklevel=3)
                torch.cuda.synchronize(self.device)
                return self._plan_body(entry.inputs, eval_mode, H)
            entry.graph = graph
        entry.graph.replay()
        return tuple(o.clone() for o in entry.outputs)

    def _on_side_stream(self, fn):
        """Run `fn` on a side stream and wait for it (CUDA graph warm-up, as the docs ask)."""
        stream = torch.cuda.Stream(self.device)
        stream.wait_stream(torch.cuda.current_stream(self.device))
        with torch.cuda.stream(stream):
            out = fn()
        torch.cuda.synchronize(self.device)  # rare: nothing crosses streams unfinished
        return out

    # --- learning ------------------------------------------------------------------------------
    def update(self, buffer: ReplayBuffer) -> dict[str, torch.Tensor]:
        """One gradient update on a batch sampled from `buffer`. Returns the losses (keys
        `LOSS_KEYS`) as 0-d tensors on the agent's device: `float()` them only when needed,
        since that waits for the GPU."""
        c = self.cfg
        b = buffer.sample(c.batch_size, c.horizon, self.history)
        batch = (
            b.obs_seq,
            b.pos,
            b.action,
            b.reward,
            b.terminated,
            b.task if c.num_tasks > 1 else None,
        )
        if self.use_graph:
            out = self._update_graphed(batch)
        else:
            dev = self.device
            self.model.train()
            if c.compile and dev.type == "cuda":
                torch.compiler.cudagraph_mark_step_begin()
            out = self._update_fn(*(None if x is None else x.to(dev) for x in batch))
            self.model.eval()
        self.num_updates += 1
        return out

    def _update_graphed(self, batch: tuple) -> dict[str, torch.Tensor]:
        """The update through static input buffers: eager warm-up updates, then one capture,
        then a replay per call. Every call is exactly one gradient update."""
        if self._static is None:
            self._static = tuple(
                None if x is None else torch.empty_like(x, device=self.device) for x in batch
            )
        for dst, src in zip(self._static, batch, strict=True):
            if dst is not None:
                dst.copy_(src, non_blocking=True)
        if self.device.type != "cuda":  # the graph's code, eagerly
            return dict(zip(LOSS_KEYS, self._graph_body().unbind(0), strict=True))
        if self._graph is None:
            if self._warm < GRAPH_WARMUP:  # Adam's state and the libraries' handles exist after
                self._warm += 1
                stats = self._on_side_stream(self._graph_body)
                return dict(zip(LOSS_KEYS, stats.unbind(0), strict=True))
            if not self._capture_update():
                return dict(zip(LOSS_KEYS, self._graph_body().unbind(0), strict=True))
        self._graph.replay()
        return dict(zip(LOSS_KEYS, self._graph_out.clone().unbind(0), strict=True))

    def _graph_body(self) -> torch.Tensor:
        """What the update graph holds: `_update` on the static batch, losses stacked."""
        self.model.train()
        try:
            out = self._update_fn(*self._static)
        finally:
            self.model.eval()
        return torch.stack([out[k].float() for k in LOSS_KEYS])

    def _capture_update(self) -> bool:
        """Capture `_graph_body`; if that fails with cuDNN's LSTM, once more with the native
        LSTM kernels; if that fails too, fall back to eager updates for good (and say why)."""
        attempts = [False, True] if self.model._embedder is not None else [False]
        errors = []
        for no_cudnn in attempts:
            graph = torch.cuda.CUDAGraph()
            try:
                with torch.backends.cudnn.flags(enabled=not no_cudnn), torch.cuda.graph(graph):
                    self._graph_out = self._graph_body()
            except Exception as err:
                errors.append(
                    f"{'native' if no_cudnn else 'cuDNN'} LSTM: {type(err).__name__}: {err}"
                )
                self.optim.zero_grad(set_to_none=True)
                self.pi_optim.zero_grad(set_to_none=True)
                self._graph_out = None
                torch.cuda.synchronize(self.device)
                continue
            self._graph = graph
            self.graph_error = "; ".join(errors) or None  # (what the first attempt said)
            return True
        self.use_graph = False
        self.graph_error = "; ".join(errors)
        warnings.warn(f"TD-MPC2 update not graphed, running eagerly: {errors}", stacklevel=3)
        return False

    def reset_graphs(self) -> None:
        """Forget the captured graphs (they hold the optimisers' state tensors by address)."""
        self._graph, self._graph_out, self._warm = None, None, 0
        self._plan_graphs.clear()

    def _update(self, obs_seq, pos, action, reward, terminated, task):
        c, m = self.cfg, self.model
        H = action.shape[0]
        rho = c.rho ** torch.arange(H, device=action.device, dtype=torch.float32)
        # cfg.amp: the forward passes in bf16 autocast. What leaves this block in float32:
        # latents (SimNorm), TD targets (two-hot decoding), the consistency MSE; the logits may
        # be bf16 and are cast by soft_ce. Backward, optimiser steps and EMA run outside it.
        with self._amp():
            x = m.observe(obs_seq, pos).transpose(0, 1)  # [H+1, B, in]: inputs of o_0..o_H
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
                consistency = consistency + F.mse_loss(upcast(z), upcast(next_z[t])) * rho[t]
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
        termination_loss = torch.zeros((), device=action.device)
        if c.episodic:  # ref: BCE of the termination logits of z_1..z_H against the flags
            with self._amp():
                logits = m.termination(zs[1:], task, logits=True)
            termination_loss = F.binary_cross_entropy_with_logits(
                logits.float(), terminated.float()
            )
            total = total + c.termination_coef * termination_loss
        total.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(
            [p for g in self.optim.param_groups for p in g["params"]], c.grad_clip_norm
        )
        self.optim.step()
        self.optim.zero_grad(set_to_none=True)

        # policy prior: maximise scaled Q (critics detached) plus a small entropy bonus
        zs = zs.detach()
        with self._amp():
            a, _, log_pi = m.pi(zs, task)
            q = m.Q(zs, a, task, return_type="avg", detach=True)  # [H+1, B], float32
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
            "termination_loss": termination_loss.detach(),
            "grad_norm": grad_norm.detach(),
            "pi_scale": self.scale.value.detach().clone(),
        }

    # --- state ---------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Everything a resumed run needs: the world model, both optimisers, the Q scale, the
        update count and the gradients an update leaves behind ("grads": the policy loss
        reaches the task embedding, as in the reference, and its gradient adds to the next
        world-model update; no optimiser step clears it)."""
        return {
            "model": self.model.state_dict(),
            "optim": self.optim.state_dict(),
            "pi_optim": self.pi_optim.state_dict(),
            "scale": self.scale.state_dict(),
            "num_updates": self.num_updates,
            "grads": {k: p.grad.detach().clone() for k, p in self.model.named_parameters()
                      if p.grad is not None},
        }

    def load_state_dict(self, state: dict) -> None:
        """The inverse of `state_dict` (a state without "grads" leaves no gradients)."""
        self.model.load_state_dict(state["model"])
        params = dict(self.model.named_parameters())
        grads = dict(state.get("grads") or {})
        unknown = sorted(set(grads) - set(params))
        if unknown:
            raise ValueError(f"TD-MPC2 state: gradients of parameters the model lacks: {unknown}")
        for k, p in params.items():
            p.grad = grads[k].to(p.device, p.dtype).clone() if k in grads else None
        self.optim.load_state_dict(state["optim"])
        self.pi_optim.load_state_dict(state["pi_optim"])
        self.scale.load_state_dict(state["scale"])
        self.num_updates = int(state["num_updates"])
        cuda = self.device.type == "cuda"
        for opt in (self.optim, self.pi_optim):  # a checkpoint may come from the other device
            for g in opt.param_groups:
                g["capturable"], g["fused"], g["foreach"] = cuda, (True if cuda else None), None
            for p, st in opt.state.items():
                if torch.is_tensor(st.get("step")):
                    st["step"] = st["step"].to(p.device if cuda else "cpu", torch.float32)
        self.reset_graphs()  # Adam's state tensors were replaced: capture again
