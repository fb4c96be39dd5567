"""The paper's tables and figures from the evaluations of an experiment's methods.

Tables (Markdown and LaTeX): one per metric, rows = tasks, then "Mean" (the paper's "mean
SR"), columns = methods, cells "mean ± std", the best per row in bold (SR and PR: highest, PT:
lowest); then two-sided Student t-tests between the compared methods, per task and metric, and
"all tasks".

The Mean row and the "all tasks" t-test pool every evaluation episode of every task (the
paper's mean over tasks): SR over all episodes' 0/100 success indicators, PT over the
successful episodes of all tasks, PR over the failed ones; mean ± std are those of the pooled
values. With the protocol's equal number of episodes per task the pooled SR is the mean of the
task SRs; PT and PR weight each task by its successes (failures). Where a method has no
episodes recorded, the Mean row is the mean of its task means, without a spread.

Every report states which environment produced it (the stand-in or the devicesim simulator,
with the dataset and devices), the number of evaluation episodes per task and method, and the
number of training runs (seeds) per method. With one training run per method, the t-tests
compare the evaluation episodes of one trained agent each (SR: 0/100 outcomes): the report
says so beside the p-values, since they do not cover the spread between training runs.
Figures (PNG, matplotlib Agg): SR per task per method, and each method's evaluation SR against
environment steps for every node of its pyramid. Every report records the config, the code
version (git describe) and the device."""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .evaluation import (
    _mean_std,
    compare,
    path_ratios,
    procedure_times,
    success_indicators,
)
from .experiment import Experiment
from .node import NodeStore
from .provenance import code_version

METRICS = (("sr", "SR (%)", "max"), ("pt", "PT (s)", "min"), ("pr", "PR (%)", "max"))
STAND_IN_FACTORY = "endonav.pef.stand_in:make_env"
SIMULATOR_FACTORIES = ("endonav.devicesim.env:make_env", "endonav.pef.patient_cache:make_env",
                       "endonav.pef.patient_cache:make_finetune_env")
POOLED = {"sr": success_indicators, "pt": procedure_times, "pr": path_ratios}


def environment_description(factory: str, kwargs: dict) -> str:
    """Which environment produced the numbers, in words."""
    if factory == STAND_IN_FACTORY:
        return (f"the stand-in environment (`{factory}`: a point-mass toy, not the navigation "
                "simulator)")
    if factory in SIMULATOR_FACTORIES:
        parts = [f"devices `{kwargs.get('devices', 'wire')}`"]
        if kwargs.get("dataset"):
            parts.insert(0, f"dataset `{kwargs['dataset']}`")
        return f"the devicesim navigation simulator (`{factory}`; {', '.join(parts)})"
    return f"the environment of `{factory}`"


def episode_counts(evals: dict[str, dict], tasks: Sequence[str]) -> dict[str, dict[str, int]]:
    """Evaluation episodes per method and task."""
    return {m: {t: int(e["metrics"].get(t, {}).get("episodes", len(e.get("episodes", {}).get(
        t, [])))) for t in tasks} for m, e in evals.items()}


def pooled_episodes(e: dict, tasks: Sequence[str]) -> list | None:
    """All evaluation episodes of all tasks of one method (None if none are recorded)."""
    eps = e.get("episodes")
    if not eps:
        return None
    return [x for t in tasks for x in eps.get(t, [])]


def _fmt(mean: float | None, std: float | None, digits: int = 1) -> str:
    if mean is None or (isinstance(mean, float) and math.isnan(mean)):
        return "–"
    return f"{mean:.{digits}f} ± {std:.{digits}f}" if std is not None else f"{mean:.{digits}f}"


def best_columns(values: Sequence[float | None], better: str) -> set[int]:
    """Indices of the best value(s) of a row (ties all bold); None values never win."""
    vals = [(i, v) for i, v in enumerate(values) if v is not None and not math.isnan(v)]
    if not vals:
        return set()
    target = (max if better == "max" else min)(v for _, v in vals)
    return {i for i, v in vals if abs(v - target) <= 1e-9}


def metric_table(evals: dict[str, dict], tasks: Sequence[str], metric: str, better: str
                 ) -> tuple[list[str], list[list[str]], list[set[int]]]:
    """(header, rows of cell texts, bold column indices per row) for one metric."""
    methods = list(evals)
    header = ["Task", *[evals[m].get("label", m) for m in methods]]
    rows, bold = [], []
    for t in tasks:
        cells = [evals[m]["metrics"].get(t, {}) for m in methods]
        means = [c.get(metric) for c in cells]
        rows.append([t, *[_fmt(c.get(metric), c.get(f"{metric}_std")) for c in cells]])
        bold.append(best_columns(means, better))
    # extra success measures (e.g. A2L lower / upper branch) as SR rows
    if metric == "sr":
        for t in tasks:
            names = sorted({k for m in methods for k in evals[m]["metrics"].get(t, {}).get(
                "extra_sr", {})})
            for name in names:
                means = [evals[m]["metrics"].get(t, {}).get("extra_sr", {}).get(name)
                         for m in methods]
                rows.append([f"{t} ({name.replace('_', ' ')})",
                             *[_fmt(v, None) for v in means]])
                bold.append(best_columns(means, better))
    means, cells = [], []
    for m in methods:
        pooled = pooled_episodes(evals[m], tasks)
        if pooled is not None:  # module docstring: all episodes of all tasks pooled
            mean, std = _mean_std(POOLED[metric](pooled))
        else:
            vals = [evals[m]["metrics"].get(t, {}).get(metric) for t in tasks]
            vals = [v for v in vals if v is not None]
            mean, std = (float(np.mean(vals)) if vals else None), None
        means.append(mean)
        cells.append(_fmt(mean, std))
    rows.append(["Mean", *cells])
    bold.append(best_columns(means, better))
    return header, rows, bold


def markdown_table(header: list[str], rows: list[list[str]], bold: list[set[int]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r, b in zip(rows, bold, strict=True):
        cells = [r[0], *[f"**{c}**" if i in b else c for i, c in enumerate(r[1:])]]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _tex(s: str) -> str:
    return (s.replace("\\", r"\textbackslash{}").replace("_", r"\_").replace("%", r"\%")
            .replace("&", r"\&").replace("#", r"\#").replace("±", r"$\pm$")
            .replace("–", "--"))


def latex_table(header: list[str], rows: list[list[str]], bold: list[set[int]],
                caption: str) -> str:
    cols = "l" + "c" * (len(header) - 1)
    out = [r"\begin{table}[tb]", r"\centering", rf"\caption{{{_tex(caption)}}}",
           rf"\begin{{tabular}}{{{cols}}}", r"\hline",
           " & ".join(_tex(h) for h in header) + r" \\", r"\hline"]
    for r, b in zip(rows, bold, strict=True):
        cells = [_tex(r[0]), *[rf"\textbf{{{_tex(c)}}}" if i in b else _tex(c)
                               for i, c in enumerate(r[1:])]]
        out.append(" & ".join(cells) + r" \\")
    out += [r"\hline", r"\end{tabular}", r"\end{table}"]
    return "\n".join(out)


def t_test_rows(evals: dict[str, dict], tasks: Sequence[str], pairs: Sequence[Sequence[str]]
                ) -> tuple[list[str], list[list[str]]]:
    header = ["Comparison", "Task", "SR p", "PT p", "PR p"]
    rows = []
    for a, b in pairs:
        if a not in evals or b not in evals:
            continue
        for t in tasks:
            ea, eb = evals[a]["episodes"].get(t, []), evals[b]["episodes"].get(t, [])
            c = compare(ea, eb)
            rows.append([f"{a} vs {b}", t, *[_p(c[k]) for k in ("sr", "pt", "pr")]])
        if len(tasks) > 1:  # module docstring: every episode of every task pooled
            c = compare(pooled_episodes(evals[a], tasks) or [],
                        pooled_episodes(evals[b], tasks) or [])
            rows.append([f"{a} vs {b}", "all tasks", *[_p(c[k]) for k in ("sr", "pt", "pr")]])
    return header, rows


def _p(res: dict) -> str:
    p = res["p"]
    return "–" if math.isnan(p) else f"{p:.3g}{'*' if res['significant'] else ''}"


POOLED_NOTE = ("Independent samples, equal variances; per task on that task's episodes, "
               "\"all tasks\" on every episode of every task pooled.")
ONE_RUN_CAVEAT = (POOLED_NOTE + " **One training run per method:** these p-values compare "
                  "the evaluation episodes of one trained agent each (SR: 0/100 outcomes per "
                  "episode); they say how sure the difference between these two agents is, not "
                  "between the methods over training seeds.")


def build_report(exp: Experiment, root: str | Path, evals: dict[str, dict]) -> dict[str, Path]:
    """Write report.md, report.tex, figures/*.png and provenance.json under <root>/report."""
    root = Path(root)
    out = root / "report"
    (out / "figures").mkdir(parents=True, exist_ok=True)
    if not evals:
        raise ValueError(f"{root}: no evaluations yet; run `pef evaluate` first")
    tasks = list(next(iter(evals.values()))["metrics"])
    pairs = exp.report.get("compare") or [[list(evals)[0], m] for m in list(evals)[1:]]
    devices = sorted({e["device"] for e in evals.values()})
    prov = {"experiment": exp.name, "config": exp.path, "code_version": code_version(),
            "evaluated_on": devices, "evaluation": exp.evaluation,
            "created": time.strftime("%Y-%m-%d %H:%M:%S"),
            "methods": {m: {"node": e["node"], "code_version": e["code_version"]}
                        for m, e in evals.items()}}
    env = environment_description(exp.env_factory, exp.env_kwargs)
    counts = episode_counts(evals, tasks)
    n = sorted({c for per in counts.values() for c in per.values()})
    episodes = (f"{n[0]} evaluation episodes per task and method" if len(n) == 1 else
                "evaluation episodes per task and method: " + "; ".join(
                    f"{m} " + ", ".join(f"{t} {c}" for t, c in per.items())
                    for m, per in counts.items()))
    runs = {m: 1 for m in evals}  # one training run (node set) per method and experiment seed
    seeds = f"1 training run (seed) per method, experiment seed {exp.seed}"
    prov.update(environment={"factory": exp.env_factory, "kwargs": exp.env_kwargs,
                             "description": env},
                episodes=counts, training_runs=runs, experiment_seed=exp.seed)
    md = [f"# {exp.name}: results", "",
          f"Produced by {env}. Config `{exp.path}`, code `{prov['code_version']}`, evaluated on "
          f"{', '.join(devices)}; {episodes} (split `{exp.evaluation['split']}`); {seeds}. "
          "Cells: mean ± std over episodes; Mean: all episodes of all tasks pooled (SR over "
          "all, PT over the successful, PR over the failed). Best per row in bold.", ""]
    tex = [f"% {exp.name}: code {prov['code_version']}, device {', '.join(devices)}",
           f"% produced by {env}; {episodes}; {seeds}"]
    for metric, title, better in METRICS:
        header, rows, bold = metric_table(evals, tasks, metric, better)
        md += [f"## {title}", "", markdown_table(header, rows, bold), ""]
        tex += [latex_table(header, rows, bold, f"{exp.name}: {title}"), ""]
    header, rows = t_test_rows(evals, tasks, pairs)
    if rows:
        md += ["## Two-sided Student t-tests (p; * p < 0.05)", "",
               ONE_RUN_CAVEAT if max(runs.values()) == 1 else POOLED_NOTE, "",
               markdown_table(header, rows, [set()] * len(rows)), ""]
        tex += [f"% {ONE_RUN_CAVEAT if max(runs.values()) == 1 else POOLED_NOTE}",
                latex_table(header, rows, [set()] * len(rows), f"{exp.name}: t-tests"), ""]
    figures = {"sr_per_task": out / "figures" / "sr_per_task.png",
               "training_curves": out / "figures" / "training_curves.png"}
    plot_sr_per_task(evals, tasks, figures["sr_per_task"])
    plot_training_curves(exp, root, figures["training_curves"])
    md += ["## Figures", "", "![SR per task](figures/sr_per_task.png)", "",
           "![Training curves](figures/training_curves.png)", "",
           "## Config", "", "```toml", exp.source.strip(), "```", ""]
    paths = {"markdown": out / "report.md", "latex": out / "report.tex",
             "provenance": out / "provenance.json", **figures}
    paths["markdown"].write_text("\n".join(md))
    paths["latex"].write_text("\n".join(tex))
    paths["provenance"].write_text(json.dumps(prov, indent=1))
    return paths


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_sr_per_task(evals: dict[str, dict], tasks: Sequence[str], path: Path) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(1.2 + 1.1 * len(tasks), 3.2))
    width = 0.8 / max(len(evals), 1)
    x = np.arange(len(tasks))
    for k, (m, e) in enumerate(evals.items()):
        sr = [success_indicators(e["episodes"].get(t, [])).mean() if e["episodes"].get(t)
              else 0.0 for t in tasks]
        ax.bar(x + (k - (len(evals) - 1) / 2) * width, sr, width, label=e.get("label", m))
    ax.set_xticks(x, tasks)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_training_curves(exp: Experiment, root: Path, path: Path) -> None:
    plt = _plt()
    store = NodeStore(root)
    methods = [m.name for m in exp.methods]
    labels = {m.name: m.label for m in exp.methods}
    fig, axes = plt.subplots(1, len(methods), figsize=(3.2 * len(methods), 2.8), squeeze=False)
    colors = plt.get_cmap("viridis")
    for ax, m in zip(axes[0], methods, strict=True):
        nodes = [n for n in exp.plan() if n.method == m]
        top = max(n.layer for n in nodes) or 1
        for n in nodes:
            f = store.path(n.hash) / "eval_log.json"
            if not f.is_file():
                continue
            log = json.loads(f.read_text())
            ax.plot([r["env_steps"] for r in log], [r["sr"] for r in log], marker=".",
                    color=colors(n.layer / top), alpha=0.4 if n.layer == 0 else 0.9,
                    lw=1 if n.layer == 0 else 2)
        for layer in sorted({n.layer for n in nodes}):
            ax.plot([], [], color=colors(layer / top), label=f"layer {layer}")
        ax.legend(fontsize=7)
        ax.set_title(labels[m], fontsize=9)
        ax.set_xlabel("environment steps")
        ax.set_ylabel("eval SR (%)")
        ax.set_ylim(-2, 102)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_finetune(log: list[dict], curve: Path, heatmap: Path, title: str = "") -> None:
    """The paper's fine-tuning figures: SR against fine-tuning steps (overall and per task),
    and a task x steps heatmap of SR."""
    plt = _plt()
    steps = [r["env_steps"] for r in log]
    tasks = list(log[0]["per_task"])
    fig, ax = plt.subplots(figsize=(4.5, 3.0))
    ax.plot(steps, [r["sr"] for r in log], marker="o", lw=2, color="k", label="all tasks")
    for t in tasks:
        ax.plot(steps, [r["per_task"].get(t, {}).get("sr", np.nan) for r in log], marker=".",
                lw=1, label=t)
    ax.set_xlabel("fine-tuning environment steps")
    ax.set_ylabel("SR (%)")
    ax.set_ylim(-2, 102)
    ax.set_title(f"fine-tuning {title}".strip(), fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(curve, dpi=120)
    plt.close(fig)
    grid = np.array([[r["per_task"].get(t, {}).get("sr", np.nan) for r in log] for t in tasks])
    fig, ax = plt.subplots(figsize=(1.5 + 0.7 * len(steps), 0.8 + 0.45 * len(tasks)))
    im = ax.imshow(grid, vmin=0, vmax=100, cmap="viridis", aspect="auto")
    for i in range(grid.shape[0]):
        for j in range(grid.shape[1]):
            ax.text(j, i, f"{grid[i, j]:.0f}", ha="center", va="center", fontsize=7,
                    color="w" if grid[i, j] < 60 else "k")
    ax.set_xticks(range(len(steps)), [f"{s:.3g}" for s in steps], fontsize=7)
    ax.set_yticks(range(len(tasks)), tasks, fontsize=7)
    ax.set_xlabel("fine-tuning environment steps")
    fig.colorbar(im, ax=ax, label="SR (%)")
    fig.tight_layout()
    fig.savefig(heatmap, dpi=120)
    plt.close(fig)
