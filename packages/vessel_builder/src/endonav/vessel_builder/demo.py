"""The demo: build a small synthetic dataset, print its summary, render its patients to PNG.

    python -m endonav.vessel_builder.demo --out out/demo [--patients 4] [--seed 0]

Runs on the CPU in well under a minute with nothing downloaded.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

from .dataset import Dataset, build_dataset
from .render import render_patient
from .tree import TreeError


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="out/demo")
    ap.add_argument("--patients", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    console = Console()
    if not console.is_terminal:  # logs and CI: wide enough for the table
        console = Console(width=120)
    out = Path(args.out)
    data = out / "dataset"
    if data.exists():
        shutil.rmtree(data)  # the demo owns this folder; a rerun starts afresh
    t0 = time.perf_counter()
    try:
        with console.status(f"building {args.patients} synthetic patients"):
            build_dataset(data, patients=args.patients, seed=args.seed)
        ds = Dataset.open(data)
    except TreeError as e:
        console.print(f"[red]demo failed:[/red] {e}")
        return 2
    table = Table(title=f"endonav demo dataset ({data})")
    for col in ("patient", "arch", "bovine", "branches", "centerline mm", "lumen ml",
                "fusion scale", "tasks", "picture"):
        table.add_column(col, no_wrap=True)
    for row in ds.manifest["patients"]:
        patient = ds.load(row["id"])
        png = out / f"{row['id']}.png"
        render_patient(patient.tree, png, regions=patient.regions)
        table.add_row(row["id"], str(row["arch_type"]), str(row["bovine"]),
                      str(row["branches"]), f"{row['centerline_mm']:.0f}",
                      f"{row['mesh_volume_mm3'] / 1000:.0f}", f"{row['fusion_scale']:.3f}",
                      f"{len(row['tasks'])}/5", png.name)
    console.print(table)
    for name, parts in ds.manifest["splits"].items():
        console.print(f"{name}: train {parts['train']}  test {parts['test']}")
    console.print(f"pictures in {out}/; done in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
