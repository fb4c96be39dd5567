"""Write a lite copy (trees and task regions as JSON, no USD, no meshes) of a vessel-builder
dataset's patients, for machines without usd-core/trimesh (see endonav.pef.patient_cache).

    python tools/pef_patient_cache.py out/ds40 --out out/ds40-lite --split Train10-Test0
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", help="a vessel-builder dataset folder (with dataset.json)")
    ap.add_argument("--out", required=True, help="the lite folder to write")
    ap.add_argument("--split", help="export only this split's part (e.g. Train10-Test0)")
    ap.add_argument("--part", default="train", help="train or test (with --split)")
    ap.add_argument("--ids", nargs="*", help="export only these patient ids")
    args = ap.parse_args(argv)
    from endonav.pef.patient_cache import PatientCacheError, export_patients
    from endonav.vessel_builder.dataset import DatasetError

    try:
        ids = export_patients(args.dataset, args.out, ids=args.ids, split=args.split,
                              part=args.part)
    except (PatientCacheError, DatasetError) as err:
        print(f"pef_patient_cache: {err}", file=sys.stderr)
        return 2
    size = sum(f.stat().st_size for f in Path(args.out).rglob("*") if f.is_file())
    print(f"{len(ids)} patients -> {args.out} ({size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
