"""Plot learning curves written by tools/train_nav.py: success rate on the held-out test targets
(evaluation) and on the training episodes against environment steps and training seconds.

    python tools/plot_nav_curves.py runs/a1/curve.json runs/a3l/curve.json --out curves.png
"""

from __future__ import annotations

import argparse
import json

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("curves", nargs="+")
    p.add_argument("--out", required=True)
    p.add_argument("--title", default="")
    args = p.parse_args(argv)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for path in args.curves:
        d = json.loads(open(path).read())
        rows = d["curve"]
        label = "+".join(d["task"]) + f" ({d['num_envs']} envs)"
        steps = [r["env_steps"] for r in rows]
        secs = [r["train_s"] for r in rows]
        for ax, x in zip(axes, (steps, secs), strict=True):
            line, = ax.plot(x, [r["sr"] for r in rows], "o-", label=f"{label}: held-out targets")
            ax.plot(x, [r["train_sr"] for r in rows], "s--", color=line.get_color(), alpha=0.6,
                    label=f"{label}: training episodes")
    axes[0].set_xlabel("environment steps")
    axes[1].set_xlabel("training seconds (evaluations excluded)")
    axes[0].set_ylabel("success rate (%)")
    for ax in axes:
        ax.set_ylim(0, 105)
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=8, loc="lower right")
    fig.suptitle(args.title)
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
