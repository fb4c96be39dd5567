#!/usr/bin/env python3
"""Render the pictures in docs/vasculatures.md: the stEVE patient and synthetic variants.

    python3 tools/dev.py run python tools/render_gallery.py [--out docs/img]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from endonav.vessel_builder.regions import task_regions
from endonav.vessel_builder.render import render_patient
from endonav.vessel_builder.slicer import import_slicer
from endonav.vessel_builder.synth import synth_patient

STEVE = (Path(__file__).resolve().parents[1] / "data" / "stEVE_bench_dualdevicenav"
         / "Centrelines_comb")

VARIANTS = {  # name: (seed, neck overrides, title)
    "synth_type1": (11, {"arch_type": "I"}, "seed 11, type I arch"),
    "synth_type3_bovine": (12, {"arch_type": "III", "bovine": True}, "seed 12, type III, bovine"),
    "synth_tortuous": (13, {"arch_type": "II", "lica_tortuosity": "coil",
                            "rica_tortuosity": "kink", "lva_from_arch": True},
                       "seed 13, LICA coil, RICA kink, LVA off the arch"),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="docs/img")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tree, _ = import_slicer(STEVE)
    regions = task_regions(tree)
    render_patient(tree, out / "steve_ap.png", regions=regions, size_px=700,
                   title="stEVE patient (AP)")
    render_patient(tree, out / "steve_lao35.png", regions=regions, view=(35.0, 0.0), size_px=700,
                   title="stEVE patient (LAO 35)")
    for name, (seed, over, title) in VARIANTS.items():
        t, rep = synth_patient(seed, neck_overrides=over)
        render_patient(t, out / f"{name}.png", regions=task_regions(t), size_px=700, title=title)
        print(name, f"fusion scale {rep.scale:.3f}")


if __name__ == "__main__":
    main()
