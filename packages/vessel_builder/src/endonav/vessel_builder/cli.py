"""``vessel-builder``: the command line of endonav.vessel_builder.

    vessel-builder import-slicer DIR --out P.usda      Slicer curves -> patient
                   [--labels infer|none|FILE] [--insertion CURVE]
    vessel-builder synth --seed S --out P.usda         synthetic fused patient
    vessel-builder dataset --patients N --seed S --out DIR
    vessel-builder info P.usda                         JSON summary
    vessel-builder render P.usda --out P.png           fluoroscopy-like picture
    vessel-builder export P.usda --out P.obj|P.stl     lumen mesh for other tools

Every failure caused by the input exits with status 2 and one line on stderr naming the file and
the problem. Warnings (no labels inferred, no task regions) are one line on stderr.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .tree import TreeError


def _write(path: Path, tree, mesh, regions, overwrite: bool) -> None:
    from .usd import write_patient

    if path.exists() and not overwrite:
        raise TreeError(f"{path}: already exists (pass --overwrite to replace it)")
    path.parent.mkdir(parents=True, exist_ok=True)
    write_patient(path, tree, mesh=mesh, regions=regions)


def _warn(parts: list[str]) -> None:
    """One warning line on stderr for everything worth saying about one command."""
    if parts:
        print(f"vessel-builder: warning: {'; '.join(parts)}", file=sys.stderr)


def _mesh_and_regions(tree, args, warnings: list[str] | None = None):
    """The lumen mesh (unless ``--no-mesh``) and the task regions; when the labels give no
    regions the reason is added to ``warnings`` (printed here if it is None)."""
    from .mesh import lumen_mesh
    from .regions import task_regions

    mesh = lumen_mesh(tree, segments_per_circle=args.segments) if not args.no_mesh else None
    try:
        regions = task_regions(tree)
    except TreeError as e:
        regions = {}
        if warnings is None:
            _warn([f"no task regions ({e})"])
        else:
            warnings.append(f"no task regions ({e})")
    return mesh, regions


def cmd_import_slicer(args) -> int:
    from .slicer import import_slicer

    tree, report = import_slicer(args.dir, tolerance_mm=args.tolerance, insertion=args.insertion,
                                 labels=args.labels)
    warnings = list(report.warnings)
    mesh, regions = _mesh_and_regions(tree, args, warnings)
    _write(Path(args.out), tree, mesh, regions, args.overwrite)
    _warn(warnings)
    summary = report.as_dict()
    summary["warnings"] = warnings
    summary["out"] = args.out
    summary["tasks"] = list(regions)
    print(json.dumps(summary, indent=1))
    return 0


def cmd_synth(args) -> int:
    from .synth import synth_patient

    tree, report = synth_patient(args.seed)
    mesh, regions = _mesh_and_regions(tree, args)
    _write(Path(args.out), tree, mesh, regions, args.overwrite)
    print(json.dumps({"out": args.out, "seed": args.seed, "branches": len(tree.branches),
                      "fusion_scale": getattr(report, "scale", None), "tasks": list(regions)}))
    return 0


def cmd_dataset(args) -> int:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

    from .dataset import build_dataset, check_output

    check_output(Path(args.out), args.patients, args.overwrite)
    with Progress("[progress.description]{task.description}", BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), transient=False) as bar:
        task = bar.add_task("building patients", total=args.patients)
        manifest = build_dataset(args.out, patients=args.patients, seed=args.seed,
                                 workers=args.workers, segments_per_circle=args.segments,
                                 overwrite=args.overwrite,
                                 progress=lambda done, total: bar.update(task, completed=done))
    b = manifest["build"]
    print(f"{len(manifest['patients'])} patients in {b['seconds']:.1f} s with {b['workers']} "
          f"workers -> {args.out}/dataset.json")
    for name, parts in manifest["splits"].items():
        print(f"  {name}: train {len(parts['train'])}, test {len(parts['test'])}")
    return 0


def _tasks_note(tree, regions) -> str | None:
    """Why tasks are missing from a patient file (None when it has all five)."""
    from .regions import TASKS, task_regions

    missing = [t for t in TASKS if t not in regions]
    if not missing:
        return None
    what = "no task regions" if len(missing) == len(TASKS) else f"no {', '.join(missing)}"
    try:
        derivable = [t for t in task_regions(tree) if t in missing]
    except TreeError as e:
        return f"{what}: {e}"
    if derivable:
        return f"{what} in the file (the labels would give {', '.join(derivable)})"
    return f"{what}: the labels have no vessels for them"


def patient_info(path: Path) -> dict:
    """The summary `vessel-builder info` prints; ``missing_tasks`` and ``tasks_note`` say which
    task regions the patient lacks and why (a patient without the arch labels has none)."""
    from .mesh import lumen_mesh
    from .regions import TASKS
    from .usd import read_patient

    p = read_patient(path)
    tree = p.tree
    mesh, computed = p.mesh, False
    if mesh is None:
        mesh, computed = lumen_mesh(tree), True
    return {
        "file": str(path), "name": tree.name, "branches": len(tree.branches),
        "labels": tree.labels,
        "branch_labels": {b.name: b.label for b in tree.branches},
        "total_centerline_length_mm": round(tree.total_length, 3),
        "insertion_point_mm": [round(float(x), 3) for x in tree.insertion_point],
        "insertion_direction": [round(float(x), 6) for x in tree.insertion_direction],
        "frame": {"system": tree.frame.system, "superior": tree.frame.superior,
                  "left": tree.frame.left, "anterior": tree.frame.anterior},
        "mesh": {"stored": not computed, "watertight": bool(mesh.is_watertight),
                 "volume_mm3": round(float(mesh.volume), 3), "faces": int(len(mesh.faces))},
        "tasks": {t: {"start": [[iv.branch, round(iv.s0, 3), round(iv.s1, 3)] for iv in r.start],
                      "finish": [[iv.branch, round(iv.s0, 3), round(iv.s1, 3)] for iv in r.finish]}
                  for t, r in p.regions.items()},
        "missing_tasks": [t for t in TASKS if t not in p.regions],
        "tasks_note": _tasks_note(tree, p.regions),
        "metadata": tree.metadata,
    }


def cmd_info(args) -> int:
    print(json.dumps(patient_info(Path(args.patient)), indent=1, default=str))
    return 0


def cmd_render(args) -> int:
    from .render import render_patient
    from .usd import read_patient

    p = read_patient(Path(args.patient))
    render_patient(p.tree, args.out, regions=p.regions, view=args.view)
    print(args.out)
    return 0


def cmd_export(args) -> int:
    from .mesh import lumen_mesh
    from .usd import export_mesh, read_patient

    p = read_patient(Path(args.patient))
    mesh = p.mesh if p.mesh is not None else lumen_mesh(p.tree)
    out = Path(args.out)
    if out.suffix.lower() not in (".obj", ".stl"):
        raise TreeError(f"{out}: export writes .obj or .stl, not {out.suffix or 'no suffix'!r}")
    if out.exists() and not args.overwrite:
        raise TreeError(f"{out}: already exists (pass --overwrite to replace it)")
    export_mesh(mesh, out)
    print(args.out)
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="vessel-builder", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="command", required=True)

    def common(p, mesh=True):
        p.add_argument("--overwrite", action="store_true", help="replace an existing output")
        if mesh:
            p.add_argument("--segments", type=int, default=24, help="mesh points per circle")
            p.add_argument("--no-mesh", action="store_true", help="store no lumen mesh")

    p = sub.add_parser("import-slicer", help="join 3D Slicer curves (*.mrk.json) into a patient")
    p.add_argument("dir")
    p.add_argument("--out", required=True)
    p.add_argument("--tolerance", type=float, default=1.0, help="end matching distance, mm")
    p.add_argument("--insertion", default=None, help="curve whose free end is the access")
    p.add_argument("--labels", default="infer", metavar="infer|none|FILE",
                   help="labels from the file names and inferred (infer, the default), none "
                        "(every branch 'other'), or a JSON/TOML file mapping curve names to "
                        "labels (the rest inferred)")
    common(p)
    p.set_defaults(fn=cmd_import_slicer)

    p = sub.add_parser("synth", help="a synthetic fused patient from a seed")
    p.add_argument("--seed", type=int, required=True)
    p.add_argument("--out", required=True)
    common(p)
    p.set_defaults(fn=cmd_synth)

    p = sub.add_parser("dataset", help="N fused synthetic patients and a manifest with splits")
    p.add_argument("--patients", type=int, default=40)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True)
    p.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    p.add_argument("--segments", type=int, default=16, help="mesh points per circle")
    p.add_argument("--overwrite", action="store_true")
    p.set_defaults(fn=cmd_dataset)

    p = sub.add_parser("info", help="JSON summary of a patient")
    p.add_argument("patient")
    p.set_defaults(fn=cmd_info)

    p = sub.add_parser("render", help="fluoroscopy-like PNG of a patient")
    p.add_argument("patient")
    p.add_argument("--out", required=True)
    p.add_argument("--view", default="AP", choices=["AP", "LAT"])
    p.set_defaults(fn=cmd_render)

    p = sub.add_parser("export", help="write the lumen mesh as OBJ or STL")
    p.add_argument("patient")
    p.add_argument("--out", required=True)
    p.add_argument("--overwrite", action="store_true")
    p.set_defaults(fn=cmd_export)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.fn(args)
    except (TreeError, OSError) as e:
        print(f"vessel-builder: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
