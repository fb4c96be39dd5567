"""Export a trained TD-MPC2 navigation agent as a compact acting-only controller.

    python tools/export_controller.py RUN/best --out packages/pef/src/endonav/pef/controllers/NAME \
        --data out/ds40 --command "python tools/train_nav.py ..." [--dtype float16|bfloat16] \
        [--policy-only] [--tasks A1 A2L ...]

RUN/best is the ``save_state`` folder tools/train_nav.py writes for its best evaluation. Writes
NAME.safetensors (the world model's acting weights in 16-bit floats: no target Qs, no
optimisers) and NAME.json (config, observation and action sizes, tasks, devices, the weights'
SHA-256, training provenance from RUN/curve.json, and with --data the training dataset's seed,
split and its training patients' checksums, which the demo checks its rebuilt patients
against). ``--policy-only`` keeps only what the policy prior needs (no MPPI; about a seventh of
the size). The format is described in ``endonav.pef.controller``.
"""

from __future__ import annotations

import argparse
import sys

from endonav.pef.controller import DTYPES, TASKS, ControllerError, export_controller


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("best", help="a train_nav run's best/ folder")
    p.add_argument("--out", required=True, help="output stem (NAME: NAME.json + .safetensors)")
    p.add_argument("--data", default=None, help="the training dataset (records its checksums)")
    p.add_argument("--command", default=None, help="the training command, as recorded")
    p.add_argument("--dtype", choices=sorted(DTYPES), default="float16")
    p.add_argument("--policy-only", action="store_true")
    p.add_argument("--tasks", nargs="+", choices=TASKS, default=None,
                   help="trained tasks (default: from RUN/curve.json)")
    p.add_argument("--devices", default=None, help="default: from RUN/curve.json")
    args = p.parse_args(argv)
    try:
        weights, meta = export_controller(args.best, args.out, dtype=args.dtype,
                                          policy_only=args.policy_only, data=args.data,
                                          command=args.command, tasks=args.tasks,
                                          devices=args.devices)
    except ControllerError as err:
        print(f"export_controller: {err}", file=sys.stderr)
        return 2
    print(f"wrote {weights} ({weights.stat().st_size / 1e6:.1f} MB) and {meta}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
