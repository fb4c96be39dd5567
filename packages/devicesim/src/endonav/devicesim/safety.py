"""The wall force along one episode: a trace of the step forces and a figure of them.

    trace = force_trace(env, policy, env_index=0)      # dict of NumPy arrays, one row a step
    plot_force_trace(trace, "forces.png")

Each row is one control step of sub-environment ``env_index``'s first episode after a reset,
until it ends: ``time_s``, ``inserted_mm`` (the guidewire's inserted length), ``distance_mm``
(tip to target along the centerlines), ``wall_force_N`` (the step's largest wall force on any
piece of any device) and ``tip_force_N`` (the guidewire's distal piece); README, Safety
metrics, says how they are measured. The last row's ``inserted_mm`` is the step before's (the
autoreset has laid the next episode's devices by then). ``final`` holds the ended episode's
safety info (None if it did not end within ``steps``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from endonav.devicesim.env import CONTROL_DT


def force_trace(env, policy, env_index: int = 0, steps: int | None = None) -> dict:
    """Reset ``env``, run ``policy`` and record sub-environment ``env_index`` each step until
    its episode ends (or ``steps``)."""
    if not 0 <= int(env_index) < env.num_envs:
        raise ValueError(f"force_trace: env_index {env_index} is not in 0..{env.num_envs - 1}")
    obs, _ = env.reset()
    rows, final = [], None
    inserted = float(env._ins[env_index, 0])
    for k in range(steps or env.max_steps):
        obs, _, te, tr, info = env.step(policy(obs, env))
        ended = bool(te[env_index] | tr[env_index])
        src = info["final_info"] if ended else info
        if not ended:  # (once ended, the autoreset has laid the next episode's devices)
            inserted = float(env._ins[env_index, 0])
        rows.append(((k + 1) * CONTROL_DT, inserted,
                     float(src["distance"][env_index]),
                     float(src["wall_force_step_N"][env_index]),
                     float(src["tip_force_step_N"][env_index])))
        if ended:
            final = {key: float(v[env_index]) for key, v in info["final_info"].items()
                     if key.startswith(("wall_", "tip_", "time_above", "penetration", "fault",
                                        "success"))}
            break
    a = np.asarray(rows, dtype=np.float64).reshape(-1, 5)
    keys = ("time_s", "inserted_mm", "distance_mm", "wall_force_N", "tip_force_N")
    return {**{k: a[:, i] for i, k in enumerate(keys)}, "final": final}


def plot_force_trace(trace: dict, path, tip_force_limit_N: float | None = None) -> Path:
    """The trace's wall and tip forces against the guidewire's inserted length (top) and the
    distance to the target (bottom) as a PNG at ``path``; a dashed line at the limit."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if len(trace["time_s"]) == 0:
        raise ValueError("plot_force_trace: the trace has no steps")
    fig, (ax, bx) = plt.subplots(2, 1, figsize=(6.4, 5.2), sharex=True)
    x = trace["inserted_mm"]
    ax.plot(x, trace["wall_force_N"], label="largest wall force")
    ax.plot(x, trace["tip_force_N"], label="tip force")
    if tip_force_limit_N is not None:
        ax.axhline(tip_force_limit_N, ls="--", c="k", lw=0.8, label="tip force limit")
    ax.set_ylabel("force (N)")
    ax.legend(fontsize=8)
    bx.plot(x, trace["distance_mm"], c="C2")
    bx.set_ylabel("distance to target (mm)")
    bx.set_xlabel("guidewire inserted (mm)")
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out
