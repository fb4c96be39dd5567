"""A thin adapter over `endonav.agents`: build an agent from a kind and a config table, save and
load its checkpoint (pickle-free state directories), make or load its replay buffer.

pef trains through this file only, so a change in the agents API is absorbed here."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from endonav.agents.buffer import ReplayBuffer, read_manifest
from endonav.agents.checkpoint import load_state, save_state
from endonav.agents.config import SACConfig, TDMPC2Config
from endonav.agents.sac import SAC
from endonav.agents.tdmpc2 import TDMPC2

AGENT_KINDS = ("tdmpc2", "sac")


class AgentSpecError(ValueError):
    """An agent kind or config table names something the agents package does not have."""


def agent_config(kind: str, table: Mapping[str, Any], num_tasks: int = 1):
    """The full config dataclass for `kind` from a (partial) table of overrides. For TD-MPC2 a
    `model_size` key picks the reference size table first; `num_tasks` is set by the pyramid
    unless the table gives it."""
    table = dict(table)
    if kind == "tdmpc2":
        fields = {f.name for f in dataclasses.fields(TDMPC2Config)}
        size = table.pop("model_size", None)
        table.setdefault("num_tasks", num_tasks)
        _check(kind, table, fields)
        return (TDMPC2Config.for_model_size(int(size), **table) if size is not None
                else TDMPC2Config(**table))
    if kind == "sac":
        table.pop("num_tasks", None)  # SAC sees the target in its observation, no embedding
        _check(kind, table, {f.name for f in dataclasses.fields(SACConfig)})
        return SACConfig(**table)
    raise AgentSpecError(f"agent kind {kind!r} is not one of {AGENT_KINDS}")


def _check(kind: str, table: Mapping, fields: set[str]) -> None:
    unknown = sorted(set(table) - fields)
    if unknown:
        raise AgentSpecError(f"[agents.{kind}]: unknown settings {unknown}")


def config_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)


def build_agent(kind: str, cfg, obs_dim: int, action_dim: int, episode_length: int,
                device: str | torch.device):
    cls = {"tdmpc2": TDMPC2, "sac": SAC}[kind]
    return cls(cfg, obs_dim, action_dim, episode_length, device=device)


def uses_task(agent) -> bool:
    return isinstance(agent, TDMPC2) and agent.cfg.num_tasks > 1


def buffer_capacity(agent) -> int:
    return int(agent.cfg.buffer_size)


def new_buffer(agent, capacity: int, seed: int) -> ReplayBuffer:
    """Storage on the GPU when it fits (half the free memory), else pinned host memory."""
    return ReplayBuffer(agent.obs_dim, agent.action_dim, capacity, device="auto", seed=seed)


def load_buffer(path: Path, capacity: int, seed: int) -> ReplayBuffer:
    return ReplayBuffer.load(path, capacity=capacity, device="auto", seed=seed, verify=True)


def buffer_size_on_disk(path: Path) -> int:
    return int(read_manifest(path)["num_transitions"])


def save_checkpoint(path: Path, kind: str, agent, cfg, obs_dim: int, action_dim: int,
                    episode_length: int, extra: Mapping[str, Any]) -> Path:
    tree = {"kind": kind, "config": config_dict(cfg), "obs_dim": obs_dim,
            "action_dim": action_dim, "episode_length": episode_length,
            "agent": agent.state_dict(), "extra": dict(extra)}
    return save_state(path, tree)


def load_checkpoint(path: Path, device: str | torch.device = "cpu"):
    """(agent, tree) from a checkpoint written by `save_checkpoint`."""
    tree = load_state(path)
    kind = tree["kind"]
    cls = {"tdmpc2": TDMPC2Config, "sac": SACConfig}[kind]
    cfg = cls(**tree["config"])
    agent = build_agent(kind, cfg, int(tree["obs_dim"]), int(tree["action_dim"]),
                        int(tree["episode_length"]), device)
    agent.load_state_dict(_to_device(tree["agent"], agent.device))
    return agent, tree


def _to_device(obj, device):
    if isinstance(obj, torch.Tensor):
        return obj.to(device)
    if isinstance(obj, dict):
        return {k: _to_device(v, device) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_to_device(v, device) for v in obj]
    return obj
