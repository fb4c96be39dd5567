"""Containment soak: random pushes, pulls and twists over several patients (a benchmark and a
test, ``tools/bench/sim_soak.py`` and ``tests/test_soak.py``).

Every environment draws, every ``hold`` control steps, a new action per device: translation
uniform in [-40, 40] mm/s and rotation uniform in [-180, 180] deg/s (the paper's bounds).
Episodes start like the navigation env's: with ``reset="path"`` every environment is laid
along ``centerline_path(tree, target)`` to a random centerline point, the wire over 40-90% of
that path and the catheter 10 mm behind it; ``reset="straight"`` lays them straight along the
access axis. Reported: faults (environments flagged non-finite or blown up; a faulted
environment is reset and counted; ``nonfinite_faults`` of them had non-finite positions), the
worst penetration of any vertex beyond the device's own radius (brute-force NumPy distance
every ``check_every`` steps), the same for ``segment_samples`` evenly spaced points inside every
segment (``max_segment_penetration_mm``: a chord between two contained vertices can still cut a
bend; the wire's segments with both ends carried inside the catheter apart, as
``max_carried_segment_penetration_mm``), the inserted-length range visited, the wall time per step.
"""

from __future__ import annotations

import time

import numpy as np


def load_trees(seeds, real=None, drop=()):
    """Synthetic patients by seed, and the Slicer patient in folder ``real`` if given;
    ``drop``: leave out the branches whose name contains one of these strings (e.g. "IIA",
    the internal iliacs)."""
    from types import SimpleNamespace

    from endonav.vessel_builder.synth import synth_patient

    trees = [synth_patient(int(s))[0] for s in seeds]
    if real:
        from endonav.vessel_builder.slicer import import_slicer

        trees.append(import_slicer(real)[0])
    if drop:
        trees = [SimpleNamespace(
            branches=[b for b in t.branches if not any(k in b.name for k in drop)],
            insertion_point=t.insertion_point, insertion_direction=t.insertion_direction,
            name=t.name) for t in trees]
    return trees


def random_start(tree, rng, n_devices, min_path=60.0):
    """(path polyline, inserted lengths) for one episode start along the centerline to a
    random target: the wire over 40-90% of the path, the catheter 10 mm behind it."""
    from endonav.devicesim import centerline_path

    for _ in range(100):
        br = tree.branches[int(rng.integers(len(tree.branches)))]
        target = br.points[int(rng.integers(len(br.points)))]
        path = centerline_path(tree, target=target)
        arc = float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)))
        if arc >= min_path:
            wire = float(rng.uniform(0.4, 0.9)) * arc
            return path, [wire, max(wire - 10.0, 5.0)][:n_devices]
    raise ValueError(f"no centerline path of {min_path} mm in {getattr(tree, 'name', '?')}")


def soak(trees, steps, envs_per_patient=2, devices="wire+catheter", device="cpu", seed=0,
         hold=5, check_every=1, initial=(40.0, 30.0), config=None, max_inserted=None,
         friction=0.1, reset="path", segment_samples=3, log=print):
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

    def restart(envs):
        if reset != "path":
            reset_envs(model, state, envs=envs, inserted_length=list(initial[:nd]))
            return
        for e in envs:
            path, lengths = random_start(trees[env_vasc[e]], rng, nd)
            reset_envs(model, state, envs=[e], inserted_length=lengths, path_points=path)

    restart(range(ne))
    radius = np.concatenate([np.full(dv.n_vertices, dv.radius) for dv in devs])
    names = [getattr(t, "name", "?") for t in trees]
    fault_log = []
    faults = 0
    nonfinite = 0
    worst = 0.0
    worst_where = None
    seg_worst = {"free": (0.0, None), "carried": (0.0, None)}  # (mm, where)
    # interior sample points of every segment (not across two devices' slices)
    frac = np.arange(1, segment_samples + 1) / (segment_samples + 1.0)
    seg_a = np.concatenate([np.arange(model.device_slice(d).start,
                                      model.device_slice(d).stop - 1) for d in range(nd)])
    seg_dev = np.concatenate([np.full(dv.n_vertices - 1, d) for d, dv in enumerate(devs)])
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
            x = state.positions.numpy().reshape(ne, -1, 3)
            u = state.material_coords.numpy().reshape(ne, -1)
            for e in bad:
                why = []
                for d, dv in enumerate(devs):
                    sl = model.device_slice(d)
                    strain = np.linalg.norm(np.diff(x[e, sl], axis=0), axis=1) / np.diff(
                        u[e, sl])
                    if not np.any(np.isfinite(strain)):
                        why.append(f"{dv.name}: non-finite")
                        continue
                    why.append(f"{dv.name}: max stretch {np.nanmax(strain):.2f} at segment "
                               f"{int(np.nanargmax(strain))}")
                log(f"step {step}: fault in env {e} ({names[env_vasc[e]]}) inserted "
                      f"{state.inserted_length.numpy().reshape(ne, nd)[e].tolist()}; "
                    + "; ".join(why))
            nonfinite += int(np.sum(~np.isfinite(x[bad]).all(axis=(1, 2))))
            fault_log.extend(int(e) for e in bad)
            restart(bad)
            continue
        ins = state.inserted_length.numpy()
        lo_len, hi_len = min(lo_len, ins.min()), max(hi_len, ins.max())
        if step % check_every == 0:
            x = state.positions.numpy().reshape(ne, model.vertices_per_env, 3)
            slaved_all = solver._slaved.numpy().reshape(ne, -1)  # wire vertices carried
            for e in range(ne):
                pen = tubes[env_vasc[e]].signed_distance(x[e, :radius.size]) + radius
                k = int(np.argmax(pen))
                if pen[k] > worst:
                    worst = float(pen[k])
                    d = int(np.searchsorted(np.cumsum([dv.n_vertices for dv in devs]), k,
                                            side="right"))
                    worst_where = {"step": step, "env": e, "vertex": k, "device": devs[d].name,
                                   # a wire vertex carried inside the catheter (on its axis)
                                   "carried": bool(slaved_all[e, k]),
                                   "inserted": ins.reshape(ne, nd)[e].tolist()}
                if segment_samples:
                    a, b = x[e, seg_a], x[e, seg_a + 1]
                    pts = a[:, None] + frac[None, :, None] * (b - a)[:, None]
                    r = np.array([dv.radius for dv in devs])[seg_dev]
                    pen = (tubes[env_vasc[e]].signed_distance(pts.reshape(-1, 3)).reshape(
                        len(seg_a), -1) + r[:, None]).max(axis=1)
                    slaved = slaved_all[e]
                    # a wire segment with both ends carried on the catheter's axis: its chord
                    # crosses the catheter's bends inside it (the wire there is the catheter's
                    # shape, one combined rod), so it is reported apart
                    carried = (slaved[seg_a] != 0) & (slaved[seg_a + 1] != 0)
                    for key, sel in (("free", ~carried), ("carried", carried)):
                        if not sel.any():
                            continue
                        k = int(np.flatnonzero(sel)[np.argmax(pen[sel])])
                        if pen[k] > seg_worst[key][0]:
                            d = int(seg_dev[k])
                            seg_worst[key] = (float(pen[k]), {
                                "step": step, "env": e, "device": devs[d].name,
                                "segment": int(seg_a[k] - model.device_slice(d).start),
                                "length_mm": float(np.linalg.norm(b[k] - a[k])),
                                "inserted": ins.reshape(ne, nd)[e].tolist()})
    elapsed = time.perf_counter() - t0
    per_patient = {names[v]: sum(env_vasc[e] == v for e in fault_log) for v in ids}
    return {"steps": steps, "envs": ne, "patients": names, "reset": reset,
            "faults_per_patient": per_patient,
            "devices": devices, "config": repr(solver.config), "faults": faults,
            "nonfinite_faults": nonfinite,
            "max_penetration_mm": worst,
            "worst": worst_where,
            "max_segment_penetration_mm": seg_worst["free"][0],
            "worst_segment": seg_worst["free"][1],
            "max_carried_segment_penetration_mm": seg_worst["carried"][0],
            "worst_carried_segment": seg_worst["carried"][1],
            "inserted_range_mm": [float(lo_len), float(hi_len)],
            "seconds_per_control_step": elapsed / steps}
