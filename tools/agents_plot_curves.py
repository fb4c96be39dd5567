#!/usr/bin/env python
"""Plot learning curves written by `python -m endonav.agents.train` (curve.json files).

python tools/agents_plot_curves.py runs/pendulum/*/curve.json --out pendulum.png --threshold -200
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("curves", nargs="+", type=Path)
    p.add_argument("--out", type=Path, default=Path("curves.png"))
    p.add_argument("--threshold", type=float, default=None)
    p.add_argument("--title", default="Pendulum-v1: mean return of 10 evaluation episodes")
    args = p.parse_args()
    fig, ax = plt.subplots(figsize=(7, 4.2))
    colours = {"tdmpc2": "tab:blue", "sac": "tab:orange"}
    for path in sorted(args.curves):
        run = json.loads(path.read_text())
        rows = [r for r in run["curve"] if "eval_return" in r]
        steps = [r["step"] for r in rows]
        ret = [r["eval_return"] for r in rows]
        ax.plot(
            steps,
            ret,
            marker="o",
            ms=3,
            color=colours.get(run["algo"]),
            label=f"{run['algo']} seed {run['seed']} ({path.parent.name})",
            alpha=0.85,
            ls="--" if "cpu" in path.parent.name and run["algo"] == "tdmpc2" else "-",
        )
        train = [r for r in run["curve"] if "train_return" in r]
        ax.plot(
            [r["step"] for r in train],
            [r["train_return"] for r in train],
            lw=0.6,
            color=colours.get(run["algo"], "grey"),
            alpha=0.25,
        )
    if args.threshold is not None:
        ax.axhline(args.threshold, color="k", ls="--", lw=1, label=f"threshold {args.threshold:g}")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("return")
    ax.set_title(args.title)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(args.out, dpi=120)
    print(args.out)


if __name__ == "__main__":
    main()
