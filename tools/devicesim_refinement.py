"""Refinement study of devicesim: the same insertion with 60, 120 (catalogue) and 240 vertices.

    python tools/devicesim_refinement.py [--patient 0] [--branch aorta_abdominal] \
        [--case patient:145:45 --case patient:185:30 --case tube:20:40] [--speed 20] \
        [--vertices 60 120 240] [--json docs/devicesim/refinement.json] \
        [--png docs/img/devicesim_refinement.png]

The guidewire (catalogue ``guidewire_0035``, mu = 0.1, default SolverConfig) is laid along
``centerline_path(tree, branch=...)`` of a synthetic patient (``vessel_builder.synth``) to
the case's start (mm) and pushed at ``--speed`` mm/s for the case's steps (control steps of
1/7.5 s); the tip position is recorded after every step. A refined device is the catalogue
entry with ``n_vertices`` scaled by k and ``h_tip``, ``h_shaft`` divided by k (same spacing
law, k times finer). Reported per pair (coarse vs 120, 240 vs 120): max and mean distance
between the tip positions of the same step, the tip's travel, and faults. A ``tube`` case
pushes through the simple 90 degree bend tube of the tests instead of the patient. A run
that faults is compared over the steps before its fault.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from dataclasses import replace
from datetime import UTC, datetime
from pathlib import Path

import numpy as np


def bend_tube_path():
    """Straight 40 mm, a 90 degree bend of centreline radius 30 mm, straight 90 mm; r = 3."""
    pts = [[x, 0.0, 0.0] for x in np.arange(0.0, 40.0, 1.0)]
    for a in np.linspace(0.0, np.pi / 2, 48):
        pts.append([40.0 + 30.0 * np.sin(a), 30.0 - 30.0 * np.cos(a), 0.0])
    pts += [[70.0, y, 0.0] for y in np.arange(31.0, 120.0, 1.0)]
    return np.array(pts), 3.0


def refined(spec, n_vertices):
    """The catalogue device with ``n_vertices`` and the spacing law scaled to match."""
    k = n_vertices / spec.n_vertices
    return replace(spec, n_vertices=int(n_vertices), h_tip=spec.h_tip / k, h_shaft=spec.h_shaft / k)


def run_insertion(spec, tubes, path, start, speed, steps, friction=0.1):
    """Tip position (steps + 1, 3) of one push; also the fault step (or None) and seconds."""
    from endonav.devicesim import ModelBuilder, SolverCosseratDirect, reset_envs

    b = ModelBuilder([spec], friction=friction)
    b.add_envs([b.add_vasculature(tubes)])
    model = b.finalize("cpu")
    state, control = model.state(), model.control()
    reset_envs(model, state, inserted_length=[start], path_points=path)
    solver = SolverCosseratDirect(model)
    control.translation_speed.assign(np.array([speed], np.float32))
    tips = [state.positions.numpy()[0].copy()]
    worst = -np.inf
    fault_step = None
    t0 = time.perf_counter()
    for s in range(steps):
        solver.step(state, state, control)
        if state.fault.numpy()[0] != 0:
            fault_step = s
            break
        x = state.positions.numpy()
        tips.append(x[0].copy())
        worst = max(worst, float((tubes.signed_distance(x) + spec.radius).max()))
    return np.array(tips), fault_step, time.perf_counter() - t0, worst


def compare(a, b):
    n = min(len(a), len(b))
    d = np.linalg.norm(a[:n] - b[:n], axis=1)
    return float(d.max()), float(d.mean()), n


DEFAULT_CASES = ("patient:145:45", "patient:185:30", "tube:20:40")


def _code_version():
    """git HEAD and the devicesim sources that differ from it (the numbers depend on them)."""
    import subprocess

    def git(*a):
        try:
            return subprocess.run(
                ["git", *a],
                capture_output=True,
                text=True,
                timeout=10,
                cwd=Path(__file__).resolve().parent,
            ).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return "?"

    return dict(
        head=git("rev-parse", "--short", "HEAD"),
        devicesim_src_modified=git(
            "status", "--porcelain", "--", "../packages/devicesim/src"
        ).splitlines(),
    )


def parse_case(text):
    """``where:start_mm:steps`` with where = patient or tube."""
    parts = text.split(":")
    if len(parts) != 3 or parts[0] not in ("patient", "tube"):
        raise SystemExit(
            f"devicesim_refinement: bad --case {text!r}; use patient:START:STEPS "
            "or tube:START:STEPS"
        )
    return parts[0], float(parts[1]), int(parts[2])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--patient", type=int, default=0)
    ap.add_argument("--branch", default="aorta_abdominal")
    ap.add_argument(
        "--case",
        action="append",
        default=None,
        help="where:start_mm:steps, repeatable (default: " + " ".join(DEFAULT_CASES) + ")",
    )
    ap.add_argument("--speed", type=float, default=20.0, help="push speed, mm/s")
    ap.add_argument("--friction", type=float, default=0.1)
    ap.add_argument("--vertices", type=int, nargs="+", default=[60, 120, 240])
    ap.add_argument("--json", default="docs/devicesim/refinement.json")
    ap.add_argument("--png", default="docs/img/devicesim_refinement.png")
    args = ap.parse_args(argv)
    if 120 not in args.vertices:
        raise SystemExit("devicesim_refinement: --vertices must include the catalogue's 120")
    cases = [parse_case(c) for c in (args.case or DEFAULT_CASES)]

    import warp as wp

    wp.config.quiet = True
    from endonav.devicesim import GUIDEWIRE_0035, TubeSet, centerline_path

    geometry = {}
    if any(c[0] == "patient" for c in cases):
        from endonav.vessel_builder.synth import synth_patient

        tree = synth_patient(args.patient)[0]
        geometry["patient"] = (
            TubeSet.from_vessel_tree(tree),
            centerline_path(tree, branch=args.branch),
            f"synthetic patient {args.patient}, centerline_path to the end of {args.branch}",
        )
    if any(c[0] == "tube" for c in cases):
        path, radius = bend_tube_path()
        geometry["tube"] = (
            TubeSet.from_polyline(path, np.full(len(path), radius)),
            path,
            "bend tube (the tests' bend_tube: 90 deg, centreline radius 30 mm, r = 3 mm)",
        )

    results = []
    for where, start, steps in cases:
        tubes, path, label = geometry[where]
        arc = float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)))
        end = start + args.speed * steps / 7.5
        if where == "patient" and end > arc + 1e-6:
            raise SystemExit(
                f"devicesim_refinement: the push ends at {end:.0f} mm but the path "
                f"is only {arc:.0f} mm long; lower the steps or --speed"
            )
        print(f"\n{label}: start {start:g} mm, {args.speed:g} mm/s, {steps} steps", flush=True)
        runs = {}
        for n in args.vertices:
            spec = refined(GUIDEWIRE_0035, n)
            tips, fault, secs, worst = run_insertion(
                spec, tubes, path, start, args.speed, steps, args.friction
            )
            runs[n] = dict(
                tips=tips,
                fault_step=fault,
                seconds=secs,
                worst_penetration=worst,
                h_tip=spec.h_tip,
                h_shaft=spec.h_shaft,
            )
            fault_text = (
                "no fault"
                if fault is None
                else (
                    f"FAULT in step {fault} "
                    f"(inserted {start + args.speed * (fault + 1) / 7.5:.0f} mm)"
                )
            )
            print(
                f"  {n:4d} vertices (h_tip {spec.h_tip:.3g}, h_shaft {spec.h_shaft:.3g} mm): "
                f"{fault_text}, {secs:.1f} s, worst penetration {worst:.3f} mm",
                flush=True,
            )
        ref = runs[120]["tips"]
        travel = float(np.sum(np.linalg.norm(np.diff(ref, axis=0), axis=1)))
        rows = []
        for n in args.vertices:
            if n == 120:
                continue
            dmax, dmean, m = compare(runs[n]["tips"], ref)
            rows.append(
                dict(
                    pair=f"{n} vs 120",
                    vertices=n,
                    steps_compared=m - 1,
                    max_mm=dmax,
                    mean_mm=dmean,
                    max_pct_travel=100 * dmax / travel,
                    final_mm=float(np.linalg.norm(runs[n]["tips"][m - 1] - ref[m - 1])),
                )
            )
        results.append(
            dict(
                where=where,
                label=label,
                start=start,
                steps=steps,
                path=path,
                runs=runs,
                rows=rows,
                travel=travel,
            )
        )

    print(
        "\n| case | pair | steps compared | tip travel (mm) | max distance (mm) | mean (mm) "
        "| final (mm) | max / travel | faults |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in results:
        faults = (
            ", ".join(
                f"{n}: step {v['fault_step']}"
                for n, v in r["runs"].items()
                if v["fault_step"] is not None
            )
            or "none"
        )
        for row in r["rows"]:
            print(
                f"| {r['where']} from {r['start']:g} mm, {r['steps']} steps | {row['pair']} | "
                f"{row['steps_compared']} | {r['travel']:.1f} | {row['max_mm']:.3f} | "
                f"{row['mean_mm']:.3f} | {row['final_mm']:.3f} | "
                f"{row['max_pct_travel']:.2f}% | {faults} |"
            )

    out = dict(
        what="devicesim refinement study: tip path of one push with different vertex counts",
        command="python tools/devicesim_refinement.py " + " ".join(argv or []),
        date=datetime.now(UTC).isoformat(timespec="seconds"),
        machine=f"CPU ({platform.processor() or platform.machine()})",
        code=_code_version(),
        speed_mm_s=args.speed,
        friction=args.friction,
        control_dt=1 / 7.5,
        solver="SolverConfig() (20 substeps x 2 iterations)",
        cases=[
            dict(
                where=r["label"],
                start_mm=r["start"],
                steps=r["steps"],
                tip_travel_120_mm=r["travel"],
                comparisons=r["rows"],
                runs={
                    str(n): dict(
                        fault_step=v["fault_step"],
                        seconds=v["seconds"],
                        worst_penetration_mm=v["worst_penetration"],
                        h_tip=v["h_tip"],
                        h_shaft=v["h_shaft"],
                        tip_path=np.round(v["tips"], 4).tolist(),
                    )
                    for n, v in r["runs"].items()
                },
            )
            for r in results
        ],
    )
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(out, indent=1))
    print("wrote", args.json)
    plot(results, args, Path(args.png))


def plot(results, args, png):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    styles = {60: ("tab:green", "--"), 120: ("black", "-"), 240: ("tab:red", ":")}
    fig, axes = plt.subplots(len(results), 2, figsize=(11, 4.2 * len(results)), squeeze=False)
    for (ax_path, ax_d), r in zip(axes, results, strict=True):
        ref = r["runs"][120]["tips"]
        spread = ref.max(0) - ref.min(0)
        a0, a1 = np.argsort(spread)[::-1][:2]
        path = r["path"]
        show = path[np.min(np.linalg.norm(path[:, None] - ref[None], axis=2), axis=1) < 15]
        ax_path.plot(show[:, a0], show[:, a1], color="0.85", lw=8, label="centerline", zorder=0)
        for n, v in r["runs"].items():
            c, ls = styles.get(n, ("tab:blue", "-."))
            t = v["tips"]
            lab = f"{n} vertices" + (
                "" if v["fault_step"] is None else f" (fault, step {v['fault_step']})"
            )
            ax_path.plot(t[:, a0], t[:, a1], ls, color=c, lw=1.6, label=lab)
            if v["fault_step"] is not None:
                ax_path.plot(t[-1, a0], t[-1, a1], "x", color=c, ms=9)
        ax_path.set_xlabel(f"{'xyz'[a0]} (mm)")
        ax_path.set_ylabel(f"{'xyz'[a1]} (mm)")
        ax_path.set_aspect("equal", adjustable="datalim")
        ax_path.legend(fontsize=7)
        ax_path.set_title(f"{r['where']}: tip paths, start {r['start']:g} mm", fontsize=9)
        for n, v in r["runs"].items():
            if n == 120:
                continue
            m = min(len(v["tips"]), len(ref))
            d = np.linalg.norm(v["tips"][:m] - ref[:m], axis=1)
            ax_d.plot(
                np.arange(m) / 7.5, d, color=styles.get(n, ("tab:blue",))[0], label=f"{n} vs 120"
            )
        ax_d.set_xlabel("time (s)")
        ax_d.set_ylabel("tip distance to the 120-vertex run (mm)")
        ax_d.legend(fontsize=7)
        ax_d.set_title(f"{r['label']}, push {args.speed:g} mm/s", fontsize=8)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=100)
    plt.close(fig)
    print("wrote", png)


if __name__ == "__main__":
    main()
