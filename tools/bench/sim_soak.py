"""Containment soak of devicesim: random pushes, pulls and twists over several patients.

    python tools/bench/sim_soak.py --steps 2000 --patients 0 1 2 --real --envs-per-patient 2 \
        [--devices wire|wire+catheter] [--device cpu] [--out soak.json]

What it does and reports: `endonav.devicesim.soak` (the same function runs as a test,
packages/devicesim/tests/test_soak.py). `--real` adds the stEVE patient (data/stEVE_bench_dualdevicenav).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import warp as wp

from endonav.devicesim.soak import load_trees, soak

REAL_PATIENT = str(Path(__file__).resolve().parents[2] / "data"
                   / "stEVE_bench_dualdevicenav" / "Centrelines_comb")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--patients", type=int, nargs="*", default=[0, 1, 2])
    ap.add_argument("--real", action="store_true", help="add the stEVE real patient")
    ap.add_argument("--envs-per-patient", type=int, default=2)
    ap.add_argument("--devices", choices=["wire", "wire+catheter"], default="wire+catheter")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--hold", type=int, default=5)
    ap.add_argument("--check-every", type=int, default=1)
    ap.add_argument("--max-inserted", type=float, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--drop", nargs="*", default=[], help="leave out branches named like these")
    ap.add_argument("--friction", type=float, default=0.1)
    ap.add_argument("--substeps", type=int, default=None)
    ap.add_argument("--iterations", type=int, default=None)
    ap.add_argument("--reset", choices=["path", "straight"], default="path")
    ap.add_argument("--contact-filter", type=float, default=None)
    ap.add_argument("--damping", type=float, default=None, help="1/s, linear (SolverConfig)")
    ap.add_argument("--max-stretch", type=float, default=None,
                    help="segment length / rest length that flags a fault (SolverConfig)")
    ap.add_argument("--length-passes", type=int, default=None,
                    help="SolverConfig.length_passes (pairs of segment-length passes)")
    ap.add_argument("--solver", nargs="*", default=[], metavar="KEY=VALUE",
                    help="more SolverConfig overrides, applied last (e.g. max_step=0)")
    ap.add_argument("--segment-samples", type=int, default=3,
                    help="points checked inside every segment besides the vertices")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    wp.config.quiet = True
    from endonav.devicesim import SolverConfig

    trees = load_trees(args.patients, REAL_PATIENT if args.real else None, args.drop)
    base = SolverConfig()
    config = SolverConfig(substeps=args.substeps or base.substeps,
                          iterations=args.iterations or base.iterations,
                          contact_filter=(base.contact_filter if args.contact_filter is None
                                          else args.contact_filter),
                          damping=base.damping if args.damping is None else args.damping,
                          angular_damping=max(base.angular_damping, args.damping or 0.0),
                          max_stretch=(base.max_stretch if args.max_stretch is None
                                       else args.max_stretch),
                          length_passes=(base.length_passes if args.length_passes is None
                                         else args.length_passes))
    if args.solver:
        import dataclasses

        try:
            extra = SolverConfig.from_overrides(args.solver)
        except ValueError as exc:
            ap.error(f"--solver: {exc}")
        config = dataclasses.replace(config, **{
            k: getattr(extra, k) for k in (kv.partition("=")[0] for kv in args.solver)})
    result = soak(trees, args.steps, args.envs_per_patient, args.devices, args.device,
                  args.seed, args.hold, args.check_every, config=config,
                  max_inserted=args.max_inserted, friction=args.friction, reset=args.reset,
                  segment_samples=args.segment_samples)
    print(json.dumps(result, indent=1))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
