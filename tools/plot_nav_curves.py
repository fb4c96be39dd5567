"""Plot learning curves written by tools/train_nav.py: success rate on the held-out test targets
(evaluation) and on the training episodes against environment steps and training seconds.

    python tools/plot_nav_curves.py runs/a1/curve.json runs/a3l/curve.json --out curves.png \
        [--reference runs/ref/reference-scripted.json runs/ref/reference-random.json]

A multi-task curve is drawn per task (held-out SR of each task). `--reference` adds the SR of
a reference policy (train_nav.py --policy random|scripted, the same evaluation) for each task
drawn, as a horizontal line.
"""

from __future__ import annotations

import argparse
import json

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

TASKS = ("A1", "A2L", "A2R", "A3L", "A3R")  # train_nav's task ids


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("curves", nargs="+")
    p.add_argument("--out", required=True)
    p.add_argument("--title", default="")
    p.add_argument("--reference", nargs="*", default=[], help="reference-POLICY.json files")
    args = p.parse_args(argv)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5), sharey=True)
    drawn: dict[str, str] = {}  # task -> colour
    for path in args.curves:
        d = json.loads(open(path).read())
        rows = d["curve"]
        steps = [r["env_steps"] for r in rows]
        secs = [r["train_s"] for r in rows]
        tasks = list(d["task"])
        label = "+".join(tasks) + f" ({d['num_envs']} envs)"
        for ax, x in zip(axes, (steps, secs), strict=True):
            if len(tasks) == 1:
                line, = ax.plot(x, [r["sr"] for r in rows], "o-",
                                label=f"{label}: held-out targets")
                drawn.setdefault(tasks[0], line.get_color())
            else:
                for t in tasks:
                    k = str(TASKS.index(t))
                    line, = ax.plot(x, [r["per_task"].get(k, {}).get("sr") for r in rows], "o-",
                                    label=f"{t} in {label}: held-out targets")
                    drawn.setdefault(t, line.get_color())
            tr = [(xi, r["train_sr"]) for xi, r in zip(x, rows, strict=True)
                  if r.get("train_sr") is not None]
            if tr:
                ax.plot(*zip(*tr, strict=True), "s--", color="grey" if len(tasks) > 1 else
                        line.get_color(), alpha=0.6, label=f"{label}: training episodes")
    for j, path in enumerate(args.reference):
        ref = json.loads(open(path).read())
        for i, (t, colour) in enumerate(drawn.items()):
            row = ref.get("per_task", {}).get(str(TASKS.index(t)))
            if row is None:
                continue
            for ax in axes:
                ax.axhline(row["sr"], color=colour, lw=1, ls=":" if ref["policy"] == "random"
                           else "-.", alpha=0.8)
            axes[0].annotate(f"{ref['policy']} {t} {row['sr']:.0f}%", (0, row["sr"]),
                             xycoords=("axes fraction", "data"), fontsize=7, color=colour, xytext=(4 + 62 * i, 2 + 9 * j),
                             textcoords="offset points")
    axes[0].set_xlabel("environment steps")
    axes[1].set_xlabel("training seconds (evaluations excluded)")
    axes[0].set_ylabel("success rate (%)")
    for ax in axes:
        ax.set_ylim(0, 105)
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=7, loc="center right")
    fig.suptitle(args.title)
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
