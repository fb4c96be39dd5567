"""Containment soak of devicesim: random pushes, pulls and twists over several patients.

    python tools/bench/sim_soak.py --steps 2000 --patients 0 1 2 --real --envs-per-patient 2 \
        [--devices wire|wire+catheter] [--device cpu] [--out soak.json]

Every environment draws, every ``--hold`` control steps, a new action per device: translation
uniform in [-40, 40] mm/s and rotation uniform in [-180, 180] deg/s (the paper's bounds).
Reported: faults (environments flagged non-finite or blown up; a faulted environment is reset
and counted), the worst penetration of any vertex beyond the device's own radius (checked with
the brute-force NumPy distance every ``--check-every`` steps), the inserted-length range
visited, and the wall time per control step.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import warp as wp

REAL_PATIENT = "/work/shared/data/stEVE_bench_dualdevicenav/Centrelines_comb"


def load_trees(seeds, real, drop=()):
    """Synthetic patients by seed (and the real one); ``drop``: leave out the branches whose
    name contains one of these strings (e.g. "IIA", the internal iliacs: see the README)."""
    from types import SimpleNamespace

    from endonav.vessel_builder.synth import synth_patient

    trees = [synth_patient(int(s))[0] for s in seeds]
    if real:
        from endonav.vessel_builder.slicer import import_slicer

        trees.append(import_slicer(REAL_PATIENT)[0])
    if drop:
        trees = [SimpleNamespace(
            branches=[b for b in t.branches if not any(k in b.name for k in drop)],
            insertion_point=t.insertion_point, insertion_direction=t.insertion_direction,
            name=t.name) for t in trees]
    return trees


def soak(trees, steps, envs_per_patient=2, devices="wire+catheter", device="cpu", seed=0,
         hold=5, check_every=1, initial=(40.0, 30.0), config=None, max_inserted=None,
         friction=0.1):
    from endonav.devicesim import (
        GUIDEWIRE_0035,
        MP_CATHETER_0441,
        ModelBuilder,
        SolverCosseratDirect,
        TubeSet,
        reset_envs,
    )

    devs = [GUIDEWIRE_0035] if devices == "wire" else [GUIDEWIRE_0035, MP_CATHETER_0441]
    nd = len(devs)
    b = ModelBuilder(devs, initial_inserted=list(initial[:nd]), friction=friction)
    tubes = [TubeSet.from_vessel_tree(t) for t in trees]
    ids = [b.add_vasculature(t) for t in tubes]
    env_vasc = [i for i in ids for _ in range(envs_per_patient)]
    b.add_envs(env_vasc)
    model = b.finalize(device)
    solver = SolverCosseratDirect(model, config)
    state = model.state()
    control = model.control()
    rng = np.random.default_rng(seed)
    ne = model.n_envs
    radius = np.concatenate([np.full(dv.n_vertices, dv.radius) for dv in devs])
    faults = 0
    worst = 0.0
    worst_where = None
    lo_len, hi_len = np.inf, 0.0
    t0 = time.perf_counter()
    for step in range(steps):
        if step % hold == 0:
            speed = rng.uniform(-40.0, 40.0, (ne, nd))
            turn = np.radians(rng.uniform(-180.0, 180.0, (ne, nd)))
            ins = state.inserted_length.numpy().reshape(ne, nd)
            if max_inserted is not None:  # keep the soak inside the modelled anatomy
                speed = np.where(ins > max_inserted, -np.abs(speed), speed)
            control.translation_speed.assign(speed.reshape(-1).astype(np.float32))
            control.rotation_speed.assign(turn.reshape(-1).astype(np.float32))
        solver.step(state, state, control)
        fault = state.fault.numpy()
        if fault.any():
            bad = np.flatnonzero(fault)
            faults += len(bad)
            print(f"step {step}: fault in envs {bad.tolist()} inserted "
                  f"{state.inserted_length.numpy().reshape(ne, nd)[bad].tolist()}", flush=True)
            reset_envs(model, state, envs=bad, inserted_length=list(initial[:nd]))
            continue
        ins = state.inserted_length.numpy()
        lo_len, hi_len = min(lo_len, ins.min()), max(hi_len, ins.max())
        if step % check_every == 0:
            x = state.positions.numpy().reshape(ne, model.vertices_per_env, 3)
            for e in range(ne):
                pen = tubes[env_vasc[e]].signed_distance(x[e, :radius.size]) + radius
                k = int(np.argmax(pen))
                if pen[k] > worst:
                    worst = float(pen[k])
                    worst_where = {"step": step, "env": e, "vertex": k,
                                   "inserted": ins.reshape(ne, nd)[e].tolist()}
    elapsed = time.perf_counter() - t0
    names = [getattr(t, "name", "?") for t in trees]
    return {"steps": steps, "envs": ne, "patients": names,
            "devices": devices, "config": repr(solver.config), "faults": faults,
            "max_penetration_mm": worst,
            "worst": worst_where, "inserted_range_mm": [float(lo_len), float(hi_len)],
            "seconds_per_control_step": elapsed / steps}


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
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    wp.config.quiet = True
    from endonav.devicesim import SolverConfig

    trees = load_trees(args.patients, args.real, args.drop)
    base = SolverConfig()
    config = SolverConfig(substeps=args.substeps or base.substeps,
                          iterations=args.iterations or base.iterations)
    result = soak(trees, args.steps, args.envs_per_patient, args.devices, args.device,
                  args.seed, args.hold, args.check_every, config=config,
                  max_inserted=args.max_inserted, friction=args.friction)
    print(json.dumps(result, indent=1))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
