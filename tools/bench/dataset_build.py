#!/usr/bin/env python3
"""Benchmark: wall time to build an N-patient synthetic dataset (paper: 40) on this machine.

    python3 tools/dev.py run python tools/bench/dataset_build.py [--patients 40] [--workers 2]
        [--json out/bench/dataset_build.json]

Prints a table (total, per patient: synth+fusion+regions+mesh+USD) and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from datetime import date
from pathlib import Path

from endonav.vessel_builder.dataset import build_dataset


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--patients", type=int, default=40)
    ap.add_argument("--workers", type=int, default=os.cpu_count())
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--segments", type=int, default=16)
    ap.add_argument("--json", default="out/bench/dataset_build.json")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        m = build_dataset(Path(tmp) / "ds", patients=args.patients, seed=args.seed,
                          workers=args.workers, segments_per_circle=args.segments)
        wall = time.perf_counter() - t0
    per = [p["seconds"] for p in m["patients"]]
    result = {"date": date.today().isoformat(),
              "machine": platform.processor() or platform.machine(),
              "cpus": os.cpu_count(), "patients": args.patients, "workers": args.workers,
              "segments_per_circle": args.segments, "wall_s": round(wall, 2),
              "per_patient_median_s": round(statistics.median(per), 3),
              "per_patient_max_s": round(max(per), 3),
              "mean_branches": statistics.mean(p["branches"] for p in m["patients"])}
    print(f"{'patients':>9} {'workers':>8} {'wall s':>8} {'median s/patient':>17} {'max s':>7}")
    med, mx = result["per_patient_median_s"], result["per_patient_max_s"]
    print(f"{args.patients:>9} {args.workers:>8} {wall:>8.1f} {med:>17.2f} {mx:>7.2f}")
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    print(f"-> {out}")


if __name__ == "__main__":
    main()
