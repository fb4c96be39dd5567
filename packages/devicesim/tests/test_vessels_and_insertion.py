"""Insertion through the access point, containment in the tube union, batching and faults."""

import os
from dataclasses import replace

import numpy as np
import pytest
import warp as wp
from devicesim_helpers import beam, bend_tube

from endonav.devicesim import (
    GUIDEWIRE_0035,
    MP_CATHETER_0441,
    ModelBuilder,
    SolverConfig,
    SolverCosseratDirect,
    TubeSet,
    build_grid,
    device,
    reset_envs,
)
from endonav.devicesim import contact_kernels as ck
from endonav.devicesim import rod_kernels as rk
from endonav.devicesim.solver import CONTROL_DT, cpu_thread_count


def y_tree():
    """A parent tube splitting into two children at (60, 0, 0): a small bifurcation."""
    parent = np.stack([np.arange(0.0, 61.0, 1.0), np.zeros(61), np.zeros(61)], 1)
    s = np.arange(1.0, 81.0, 1.0)
    up = np.stack([60 + s * np.cos(0.5), s * np.sin(0.5), np.zeros_like(s)], 1)
    down = np.stack([60 + s * np.cos(-0.7), s * np.sin(-0.7), np.zeros_like(s)], 1)
    p0 = np.concatenate([parent[:-1], np.vstack([parent[-1], up[:-1]]),
                         np.vstack([parent[-1], down[:-1]])])
    p1 = np.concatenate([parent[1:], up, down])
    r0 = np.concatenate([np.full(60, 4.0), np.full(80, 3.0), np.full(80, 2.5)])
    return TubeSet(p0, p1, r0, r0.copy(), parent[0], np.array([1.0, 0.0, 0.0]), "y")


def test_grid_query_matches_brute_force_distance():
    tubes = y_tree()
    grid = build_grid(tubes, margin=1.0, cell_size=2.0)
    rng = np.random.default_rng(0)
    pts = rng.uniform([-5, -50, -8], [130, 60, 8], size=(8000, 3))
    sd = tubes.signed_distance(pts)
    # a point near the wall must find the true nearest tube among its cell's candidates
    cell = np.floor((pts - grid.origin) / grid.cell_size).astype(int)
    inside_grid = np.all((cell >= 0) & (cell < grid.dims), axis=1)
    flat = (cell[:, 0] * grid.dims[1] + cell[:, 1]) * grid.dims[2] + cell[:, 2]
    checked = 0
    for i in np.flatnonzero(inside_grid & (np.abs(sd) < 1.0)):
        c = flat[i]
        count = grid.cell_count[c]
        assert count != -1, "a cell near the wall was marked deep inside"
        if count == 0:
            continue
        items = grid.items[grid.cell_begin[c]:grid.cell_begin[c] + count]
        sub = TubeSet(tubes.p0[items], tubes.p1[items], tubes.r0[items], tubes.r1[items],
                      tubes.insertion_point, tubes.insertion_direction)
        assert abs(sub.signed_distance(pts[i:i + 1])[0] - sd[i]) < 1e-9
        checked += 1
    assert checked > 200
    # deep-inside cells really are inside by the margin
    deep = inside_grid & (grid.cell_count[np.clip(flat, 0, len(grid.cell_count) - 1)] == -1)
    assert np.all(sd[deep] < -1.0)



@wp.kernel
def _query_walls(walls: ck.Walls, pts: wp.array(dtype=wp.vec3), hit: wp.array(dtype=wp.vec4),
                 nearest: wp.array(dtype=wp.int32)):
    i = wp.tid()
    h, k = ck.wall_hit(walls, 0, pts[i])
    hit[i] = h
    nearest[i] = k


def test_the_wall_query_stops_early_and_still_finds_the_nearest_tube():
    """Each cell lists its tubes in increasing order of their distance at the cell's centre
    (``item_sd``), and wall_hit stops at the first whose bound (that distance less lipschitz
    times the point's distance from the centre) exceeds the best so far. Over 6000 random
    points of the Y tree near its wall the query returns the brute-force distance and normal
    (float32: 2e-5 mm) and a tube that is a nearest one, and the early stop skipped about
    half of the listed tubes (an exact count from NumPy, same rule: 13,737 of 27,775)."""
    tubes = y_tree()
    grid = build_grid(tubes, margin=1.0, cell_size=2.0)
    starts = grid.cell_begin[grid.cell_count > 0]
    ends = starts + grid.cell_count[grid.cell_count > 0]
    for a, b in zip(starts, ends, strict=True):
        assert np.all(np.diff(grid.item_sd[a:b]) >= 0)
    b = ModelBuilder([GUIDEWIRE_0035])
    b.add_envs([b.add_vasculature(tubes)])
    model = b.finalize("cpu")
    rng = np.random.default_rng(1)
    pts = rng.uniform([-5, -50, -8], [130, 60, 8], size=(40000, 3))
    sd = tubes.signed_distance(pts)
    pts = pts[np.abs(sd) < 1.5][:6000]
    sd = sd[np.abs(sd) < 1.5][:6000]
    hit, nearest = wp.zeros(len(pts), dtype=wp.vec4), wp.zeros(len(pts), dtype=wp.int32)
    wp.launch(_query_walls, len(pts), inputs=[model.walls, wp.array(pts.astype(np.float32),
                                                                     dtype=wp.vec3), hit,
                                               nearest])
    hit, nearest = hit.numpy(), nearest.numpy()
    assert np.abs(hit[:, 3] - sd).max() < 2e-5
    from endonav.devicesim.vessels import _tube_sd

    own = _tube_sd(pts, tubes.p0[nearest], tubes.p1[nearest], tubes.r0[nearest], tubes.r1[nearest])
    assert np.abs(own - sd).max() < 2e-5  # the tube returned is a nearest one
    eps = 1e-3
    step = (pts[:1] + eps * hit[:1, :3].astype(np.float64))
    assert tubes.signed_distance(step)[0] - sd[0] == pytest.approx(eps, rel=1e-2)  # the normal
    # the tubes the early stop looked at, counted with the kernel's rule in NumPy
    h = grid.cell_size
    cell = np.floor((pts - grid.origin) / h).astype(int)
    flat = (cell[:, 0] * grid.dims[1] + cell[:, 1]) * grid.dims[2] + cell[:, 2]
    lip = float(model.walls.lipschitz.numpy()[0])
    listed = looked = 0
    for i, c in enumerate(flat):
        n = grid.cell_count[c]
        if n <= 0:
            continue
        reach = lip * np.linalg.norm(pts[i] - (grid.origin + (cell[i] + 0.5) * h)) + 1e-3
        items = grid.items[grid.cell_begin[c]:grid.cell_begin[c] + n]
        d = _tube_sd(pts[i], tubes.p0[items], tubes.p1[items], tubes.r0[items], tubes.r1[items])
        best = np.inf
        for m in range(n):
            if grid.item_sd[grid.cell_begin[c] + m] - reach > best:
                break
            best = min(best, d[m])
            looked += 1
        assert best == pytest.approx(d.min(), abs=1e-9)
        listed += n
    print("looked at", looked, "of", listed, "listed tubes")
    assert looked < 0.7 * listed, (looked, listed)

def push(model, steps, speed=40.0, rotation=0.0, config=None):
    state = model.state()
    control = model.control()
    nd = model.n_devices
    control.translation_speed.assign(np.full(model.n_envs * nd, speed, np.float32))
    control.rotation_speed.assign(np.full(model.n_envs * nd, rotation, np.float32))
    solver = SolverCosseratDirect(model, config)
    track = []
    for _ in range(steps):
        solver.step(state, state, control)
        track.append(state.positions.numpy().copy())
    return state, np.array(track)


def test_a_pushed_wire_follows_a_bend_and_stays_in_the_lumen():
    pts, radii = bend_tube()
    tube = TubeSet.from_polyline(pts, radii)
    b = ModelBuilder([GUIDEWIRE_0035], initial_inserted=[20.0], friction=0.1)
    b.add_envs([b.add_vasculature(tube)])
    model = b.finalize("cpu")
    state, track = push(model, 22)  # 20 -> 137 mm, around the bend
    assert state.fault.numpy()[0] == 0
    assert np.all(np.isfinite(track))
    assert abs(state.inserted_length.numpy()[0] - (20 + 22 * 40 / 7.5)) < 1e-2
    # every vertex of every step inside the lumen, up to 0.05 mm
    worst = max((tube.signed_distance(x) + GUIDEWIRE_0035.radius).max() for x in track)
    assert worst < 0.05
    # the tip went round the 90 degree bend: it now points along +y
    tip, behind = track[-1][0], track[-1][5]
    assert tip[1] > 40.0 and (tip - behind)[1] / np.linalg.norm(tip - behind) > 0.8


def test_environments_are_independent_and_a_fault_is_reset_alone():
    pts, radii = bend_tube()
    b = ModelBuilder([GUIDEWIRE_0035], initial_inserted=[20.0])
    v0 = b.add_vasculature(TubeSet.from_polyline(pts, radii))
    v1 = b.add_vasculature(y_tree())
    b.add_envs([v0, v1, v0])
    model = b.finalize("cpu")
    state, track = push(model, 12)  # tip at 84 mm: in the bend of one, past the fork of other
    x = track[-1].reshape(3, -1, 3)
    # env 0 and env 2 hold the same patient and commands: identical; env 1 differs
    assert np.array_equal(x[0], x[2])
    assert not np.allclose(x[0], x[1])
    # poison env 1: it is flagged and frozen, the others go on
    pos = state.positions.numpy()
    pos[model.vertices_per_env + 3] = np.nan
    state.positions.assign(pos)
    solver = SolverCosseratDirect(model)
    control = model.control()
    control.translation_speed.assign(np.full(3, 40.0, np.float32))
    solver.step(state, state, control)
    assert list(state.fault.numpy()) == [0, 1, 0]
    assert np.all(np.isfinite(state.positions.numpy().reshape(3, -1, 3)[[0, 2]]))
    reset_envs(model, state, envs=[1])
    assert list(state.fault.numpy()) == [0, 0, 0]
    assert np.all(np.isfinite(state.positions.numpy()))
    assert state.inserted_length.numpy()[1] == pytest.approx(20.0)
    assert state.inserted_length.numpy()[0] > 80.0


def test_stretch_flags_at_the_step_end_or_beyond_the_substep_limit():
    """SolverConfig.max_stretch (2.5) is checked at the end of a control step
    (rod_kernels.check_stretch), max_substep_stretch (4.0) inside it (update_velocities):
    one wire segment of env 1 stretched to 3x is flagged by the end-of-step check but not by
    a substep's; 4.5x is flagged by both; env 0 (at rest) never; max_stretch must lie in
    (1, max_substep_stretch]."""
    b = ModelBuilder([GUIDEWIRE_0035], initial_inserted=[20.0])
    b.add_envs([b.add_vasculature(TubeSet.from_polyline(*bend_tube()))] * 2)
    model = b.finalize("cpu")
    solver = SolverCosseratDirect(model)
    nv = model.vertices_per_env
    for factor, substep_flags in ((3.0, False), (4.5, True)):
        state = model.state()
        reset_envs(model, state)
        x = state.positions.numpy()
        u = state.material_coords.numpy()
        k = nv + 5  # env 1, segment 5: move the distal part of the rod along the segment
        seg = x[k + 1] - x[k]
        shift = seg / np.linalg.norm(seg) * (factor - 1.0) * (u[k + 1] - u[k])
        x[nv:k + 1] -= shift
        state.positions.assign(x)
        stretched = np.linalg.norm(x[k + 1] - x[k]) / (u[k + 1] - u[k])
        assert stretched == pytest.approx(factor, rel=1e-4)
        p = solver.params((1.0 / 7.5) / solver.config.substeps)
        wp.launch(rk.update_velocities, model.n_envs * nv, device="cpu", inputs=[
            model.layout, model.dev, p, state.positions, state.positions, state.orientations,
            state.orientations, state.material_coords, state.velocities,
            state.angular_velocities, state.fault])
        assert list(state.fault.numpy()) == [0, int(substep_flags)]
        solver._check_stretch(state, wp.launch)
        assert list(state.fault.numpy()) == [0, 1]
    for bad in ({"max_stretch": 1.0}, {"max_stretch": 5.0}, {"max_substep_stretch": 1.2}):
        with pytest.raises(ValueError, match="max_stretch"):
            SolverConfig(**bad)


def test_torch_views_share_memory_with_warp():
    b = ModelBuilder([GUIDEWIRE_0035], initial_inserted=[20.0])
    b.add_free_envs(2)
    model = b.finalize("cpu")
    state = model.state()
    views = state.torch()
    assert tuple(views["positions"].shape) == (2, GUIDEWIRE_0035.n_vertices, 3)
    views["positions"][1, 0, 2] = 123.0
    assert state.positions.numpy()[GUIDEWIRE_0035.n_vertices, 2] == 123.0


def test_bad_input_gets_one_clear_error():
    with pytest.raises(KeyError, match="unknown device 'j_wire'"):
        device("j_wire")
    with pytest.raises(ValueError, match=r"radius r0\[1\]"):
        TubeSet.from_polyline([[0, 0, 0], [1, 0, 0], [2, 0, 0]], [1.0, np.nan, 1.0])
    fat = replace(GUIDEWIRE_0035, outer_diameter=1.2)
    with pytest.raises(ValueError, match="does not fit the lumen"):
        b = ModelBuilder([fat, MP_CATHETER_0441])
        b.add_free_envs(1)
        b.finalize("cpu")
    with pytest.raises(ValueError, match="invalid young_modulus"):
        replace(GUIDEWIRE_0035, young_modulus=float("nan"))
    with pytest.raises(ValueError, match="substeps"):
        SolverConfig(substeps=0)
    with pytest.raises(ValueError, match="length_passes"):
        SolverConfig(length_passes=-1)
    with pytest.raises(ValueError, match="pcr_max_envs"):
        SolverConfig(pcr_max_envs=-5)
    with pytest.raises(ValueError, match="blocks_max_envs"):
        SolverConfig(blocks_max_envs=-1)
    assert SolverConfig.from_overrides(["contact_filter=0.99", "substeps=30"]) == \
        SolverConfig(contact_filter=0.99, substeps=30)
    assert SolverConfig.from_overrides(["inner_contact_filter=0.999"]).inner_contact_filter \
        == 0.999
    with pytest.raises(ValueError, match=r"inner_contact_filter = 1.5 must be in \[0, 1\]"):
        SolverConfig(inner_contact_filter=1.5)
    with pytest.raises(ValueError, match="'beta=1' is not KEY=VALUE"):
        SolverConfig.from_overrides(["beta=1"])
    with pytest.raises(ValueError, match="substeps = '2.5' is not a int"):
        SolverConfig.from_overrides(["substeps=2.5"])
    # a flag reads 0 / 1 / false / true (bool("0") would be True)
    assert not SolverConfig.from_overrides(["crease_points=0"]).crease_points
    assert SolverConfig.from_overrides(["crease_points=True"]).crease_points
    with pytest.raises(ValueError, match="crease_points = 'off' is not a bool"):
        SolverConfig.from_overrides(["crease_points=off"])
    with pytest.raises(ValueError, match="max_step = -1.0 must be finite and >= 0"):
        SolverConfig(max_step=-1.0)
    with pytest.raises(ValueError, match="guidewire_0035.*invalid soft_tip_scale"):
        replace(GUIDEWIRE_0035, soft_tip_length=10.0, soft_tip_scale=0.0)
    with pytest.raises(ValueError, match="invalid soft_tip_ramp"):
        replace(GUIDEWIRE_0035, soft_tip_ramp=float("nan"))


def test_devices_pre_inserted_along_a_centerline_path_lie_in_the_lumen():
    """reset_envs(path_points=...) lays each device along the path to its inserted length."""
    from endonav.devicesim import centerline_path

    pts, radii = bend_tube()
    tube = TubeSet.from_polyline(pts, radii)
    b = ModelBuilder([GUIDEWIRE_0035, MP_CATHETER_0441], coaxial=False)
    b.add_envs([b.add_vasculature(tube)] * 2)
    model = b.finalize("cpu")
    state = model.state()
    reset_envs(model, state, envs=[1], inserted_length=[120.0, 100.0], path_points=pts)
    x = state.positions.numpy().reshape(2, model.vertices_per_env, 3)
    assert np.allclose(state.inserted_length.numpy().reshape(2, 2)[1], [120.0, 100.0])
    wire = x[1, model.device_slice(0)]
    # the tip sits 120 mm along the path: past the 90 degree bend, on the +y leg
    arc = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    expect = np.array([np.interp(120.0, arc, pts[:, k]) for k in range(3)])
    assert np.linalg.norm(wire[0] - expect) < 1e-3
    assert (tube.signed_distance(x[1]) + MP_CATHETER_0441.radius).max() < 0.0
    # env 0 was not touched (still straight on the access axis)
    assert np.allclose(x[0, model.device_slice(0)][:, 1:], 0.0, atol=1e-5)
    with pytest.raises(ValueError, match="only"):
        reset_envs(model, state, envs=[0], inserted_length=[500.0, 100.0], path_points=pts)
    # centerline_path of a one-branch tree to a point: the polyline up to the nearest point
    from types import SimpleNamespace

    br = SimpleNamespace(name="b", points=pts)
    tree = SimpleNamespace(branches=[br], insertion_point=pts[0],
                           path_from_root=lambda name: [br])
    path = centerline_path(tree, target=pts[60] + 0.1, smooth=0)
    assert len(path) == 61 and np.allclose(path[-1], pts[60])


def test_smooth_path_rounds_a_junction_corner_inside_the_lumen():
    """A T-junction path (straight, then a 90 degree corner) comes back with the corner rounded,
    every point `clearance` inside the lumen, the start kept and the length nearly kept."""
    from endonav.devicesim import smooth_path

    leg1 = np.stack([np.arange(0.0, 50.0, 1.0), np.zeros(50), np.zeros(50)], 1)
    leg2 = np.stack([np.full(50, 50.0), np.arange(0.0, 50.0, 1.0), np.zeros(50)], 1)
    raw = np.vstack([leg1, leg2])
    p0 = np.vstack([leg1[:-1], leg2[:-1]])
    p1 = np.vstack([leg1[1:], leg2[1:]])
    r = np.full(len(p0), 4.0)
    tubes = TubeSet(p0, p1, r, r.copy(), raw[0], np.array([1.0, 0.0, 0.0]), "corner")
    out = smooth_path(raw, [1.0, 0.0, 0.0], sigma=3.0, tubes=tubes, clearance=0.6)
    t = np.diff(out, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    turn = np.degrees(np.arccos(np.clip((t[1:] * t[:-1]).sum(1), -1.0, 1.0)))
    assert turn.max() < 10.0  # the raw path turns 90 degrees at one point
    assert np.allclose(out[0], raw[0])
    assert tubes.signed_distance(out[1:]).max() < -0.6
    raw_len = np.linalg.norm(np.diff(raw, axis=0), axis=1).sum()
    assert raw_len - 3.0 < np.linalg.norm(np.diff(out, axis=0), axis=1).sum() <= raw_len
    # a tube too narrow for any rounding: the raw corner is kept (resampled)
    thin = TubeSet(p0, p1, np.full(len(p0), 0.7), np.full(len(p0), 0.7), raw[0],
                   np.array([1.0, 0.0, 0.0]), "thin")
    kept = smooth_path(raw, [1.0, 0.0, 0.0], sigma=3.0, tubes=thin, clearance=0.6)
    assert np.min(np.linalg.norm(kept - [50.0, 0.0, 0.0], axis=1)) < 1e-9
    with pytest.raises(ValueError, match="polyline"):
        smooth_path(np.array([[0.0, 0.0, np.nan], [1.0, 0.0, 0.0]]))


def test_a_rod_laid_along_a_bend_starts_at_rest_and_relaxes_to_its_own_shape():
    """reset_envs(path_points=...) declares the laid shape the rest shape (relax_envs): in free
    space the first substep barely moves the rod (its rest shape moves 1/75 of the way);
    after SolverConfig.shape_relax_time the rest shape is the device's own (tip_shape 1) and
    the wire has sprung straight. With shape_relax_time = 0 the same reset springs at once."""
    pts, _ = bend_tube()
    moved = {}
    for relax in (0.5, 0.0):
        b = ModelBuilder([GUIDEWIRE_0035])
        b.add_free_envs(1, insertion_direction=(1.0, 0.0, 0.0))
        model = b.finalize("cpu")
        state = model.state()
        reset_envs(model, state, inserted_length=[120.0], path_points=pts)
        assert state.tip_shape.numpy()[0] == 0.0
        x0 = state.positions.numpy().copy()
        solver = SolverCosseratDirect(model, SolverConfig(shape_relax_time=relax))
        solver.step(state, state, model.control(), dt=1.0 / 150.0)
        moved[relax] = np.abs(state.positions.numpy() - x0).max()
        if relax > 0:
            for _ in range(8):  # 8 control steps = 1.07 s > 0.5 s
                solver.step(state, state, model.control())
            assert state.tip_shape.numpy()[0] == 1.0
            assert state.fault.numpy()[0] == 0
            x = state.positions.numpy()
            chord = np.linalg.norm(x[0] - x[-1])
            assert chord > 0.9 * 120.0  # a 90 degree bend of the laid path is gone
    print("first-substep motion (mm), relaxed / at once:", moved[0.5], moved[0.0])
    assert moved[0.5] < 0.05  # the rest shape moved 1/75 of the way in 1/150 s
    assert moved[0.0] > 100 * moved[0.5]


@pytest.mark.parametrize("mu", [0.0, 0.1])
def test_angled_tip_turning_in_a_narrow_bent_tube_stays_in_the_lumen(mu):
    """A 1.5 mm tube (an ICA is 2-2.5 mm) with a 90 degree bend of centreline radius 15 mm:
    the wire (45 degree tip) laid 70 mm along it rests 10 control steps, then turns at 180
    deg/s for 20. No vertex goes more than 0.2 mm beyond its radius (measured 0.16; with
    contact planes taken only once per point per substep it went 2.3 mm out, unflagged)."""
    rc, r = 15.0, 1.5
    pts = [[x, 0.0, 0.0] for x in np.arange(0.0, 40.0, 1.0)]
    pts += [[40.0 + rc * np.sin(a), rc - rc * np.cos(a), 0.0]
            for a in np.linspace(0.0, np.pi / 2, 23)]
    pts += [[40.0 + rc, y, 0.0] for y in np.arange(rc + 1.0, rc + 90.0, 1.0)]
    pts = np.array(pts)
    tube = TubeSet.from_polyline(pts, np.full(len(pts), r))
    b = ModelBuilder([GUIDEWIRE_0035], friction=mu)
    b.add_envs([b.add_vasculature(tube)])
    model = b.finalize("cpu")
    state, control = model.state(), model.control()
    reset_envs(model, state, inserted_length=[70.0], path_points=pts)
    solver = SolverCosseratDirect(model)
    worst = 0.0
    for k in range(30):
        if k == 10:
            control.rotation_speed.assign(np.array([np.pi], np.float32))
        solver.step(state, state, control)
        x = state.positions.numpy()
        worst = max(worst, float((tube.signed_distance(x) + GUIDEWIRE_0035.radius).max()))
    assert state.fault.numpy()[0] == 0
    assert worst < 0.2
    assert abs(state.rotation.numpy()[0] - 20 * np.pi * (1 / 7.5)) < 1e-3


def pair_in_bend(config=None):
    """Two envs of wire + catheter laid 90 / 70 mm into the bend tube, pushed and turned by
    fixed mixed actions: (model, state, control, solver)."""
    pts, radii = bend_tube()
    tube = TubeSet.from_polyline(pts, radii)
    b = ModelBuilder([GUIDEWIRE_0035, MP_CATHETER_0441])
    b.add_envs([b.add_vasculature(tube)] * 2)
    model = b.finalize("cpu")
    state, control = model.state(), model.control()
    reset_envs(model, state, inserted_length=[90.0, 70.0], path_points=pts)
    control.translation_speed.assign(np.array([30.0, 20.0, -10.0, 25.0], np.float32))
    control.rotation_speed.assign(np.array([1.0, -2.0, 3.0, 0.5], np.float32))
    return model, state, control, SolverCosseratDirect(model, config)


def test_the_cpu_graph_steps_equal_direct_launches_bit_for_bit():
    """On the CPU ``step`` captures a control step once as a Warp CPU graph and replays it;
    ``capture_graph`` hands out such a graph, and a step issued inside a caller's own capture
    goes into that graph. All three give the same state, bit for bit, as launching every
    kernel anew from Python (wire + catheter in the bend tube, 3 control steps, the control
    changed between steps through the same arrays)."""
    out = {}
    for mode in ("direct", "step", "capture_graph", "outer_capture"):
        model, state, control, solver = pair_in_bend(SolverConfig(cpu_threads=1))
        p = solver.params((1.0 / 7.5) / solver.config.substeps)
        graph = None  # every mode takes one step first (capture_graph's warm-up), a capture none
        if mode == "direct":
            solver._launch_step(state, control, p, wp.launch)
        elif mode == "step":
            solver.step(state, state, control)
        elif mode == "capture_graph":
            graph = solver.capture_graph(state, control)
        else:
            solver.step(state, state, control)
            with wp.ScopedCapture(device="cpu") as capture:
                solver.step(state, state, control)
            graph = capture.graph
        for k in range(3):
            control.rotation_speed.assign(np.full(2, 0.5 * k, np.float32))
            if mode == "direct":
                solver._launch_step(state, control, p, wp.launch)
            elif graph is None:
                solver.step(state, state, control)
            else:
                wp.capture_launch(graph)
        out[mode] = [state.positions.numpy(), state.orientations.numpy(),
                     state.inserted_length.numpy(), state.rotation.numpy(), state.fault.numpy()]
    assert isinstance(solver._recorded[0][3], type(graph))  # the step's own CPU graph
    for mode in ("step", "capture_graph", "outer_capture"):
        for a, b in zip(out["direct"], out[mode], strict=True):
            assert np.array_equal(a, b), mode
    assert np.abs(out["direct"][3]).max() > 0  # the rotation did change


def test_ping_ponging_two_states_replays_two_cpu_graphs(monkeypatch):
    """Stepping state_in -> state_out between two States (Newton's double-buffer habit)
    captures one CPU graph per State and then replays them: 6 steps, 2 captures, and the
    state equals in-place stepping bit for bit."""
    model, state, control, solver = pair_in_bend()
    for _ in range(6):
        solver.step(state, state, control)
    ref = [state.positions.numpy(), state.orientations.numpy(), state.rotation.numpy()]
    captures = []
    real = wp.ScopedCapture

    def counting(*args, **kwargs):
        captures.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(wp, "ScopedCapture", counting)
    model, a, control, solver = pair_in_bend(SolverConfig(cpu_threads=1))
    b = model.state()
    for _ in range(3):
        solver.step(a, b, control)
        solver.step(b, a, control)
    assert len(captures) == 2
    got = [a.positions.numpy(), a.orientations.numpy(), a.rotation.numpy()]
    for x, y in zip(ref, got, strict=True):
        assert np.array_equal(x, y)


STATE_FIELDS = ("positions", "velocities", "orientations", "angular_velocities",
                "material_coords", "inserted_length", "rotation", "fault", "tip_shape",
                "laid_rest")


def test_cpu_threads_step_shards_of_envs_bit_for_bit_like_one_launch_each():
    """SolverConfig.cpu_threads: a CPU model of 5 pair envs (two bend tubes of different
    radii and one env in free space) stepped as 3 shards of envs on 3 threads (0:1, 1:3, 3:5,
    each a Model / State / Control view of the same memory) ends every State field equal, bit
    for bit, to the same model stepped with one launch per kernel: 6 control steps with the
    controls changed between them, one env reset on the whole model half-way (the shards see
    it through their views), and the last two steps ping-ponged into a second State."""
    pts, _ = bend_tube()
    out = []
    for threads in (1, 3):
        b = ModelBuilder([GUIDEWIRE_0035, MP_CATHETER_0441])
        wide = b.add_vasculature(TubeSet.from_polyline(*bend_tube(3.0)))
        narrow = b.add_vasculature(TubeSet.from_polyline(*bend_tube(2.5)))
        b.add_envs([wide, narrow, wide, narrow])
        b.add_free_envs(1)
        model = b.finalize("cpu")
        state, control = model.state(), model.control()
        reset_envs(model, state, inserted_length=[90.0, 70.0], path_points=pts)
        solver = SolverCosseratDirect(model, SolverConfig(cpu_threads=threads))
        assert [sh.model.n_envs for sh in solver._shards] == ([] if threads == 1 else [1, 2, 2])
        assert solver.cpu_shards == threads
        rng = np.random.default_rng(7)
        other = model.state()
        for k in range(6):
            control.translation_speed.assign(rng.uniform(-20, 40, 10).astype(np.float32))
            control.rotation_speed.assign(rng.uniform(-3, 3, 10).astype(np.float32))
            if k == 3:
                reset_envs(model, state, envs=[2], inserted_length=[80.0, 60.0],
                           path_points=pts)
            if k < 4:
                solver.step(state, state, control)
            else:
                solver.step(state, other, control)
                state, other = other, state
        out.append({f: getattr(state, f).numpy() for f in STATE_FIELDS})
    assert not out[0]["fault"].any()
    assert np.abs(out[0]["inserted_length"] - np.tile([90.0, 70.0], 5)).max() > 1.0  # moved
    for f in STATE_FIELDS:
        assert np.array_equal(out[0][f], out[1][f]), f


@pytest.mark.skipif(not hasattr(os, "fork"), reason="fork is POSIX-only")
def test_a_forked_child_steps_a_sharded_model_with_threads_of_its_own():
    """A forked process has none of its parent's threads: a solver that stepped on threads
    before the fork still steps in the child (it starts its own pool) instead of waiting
    forever for the parent's, and the child's state equals the parent's next step."""
    import time

    model, state, control, solver = pair_in_bend(SolverConfig(cpu_threads=2))
    assert solver.cpu_shards == 2
    solver.step(state, state, control)
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: one step, its positions to the parent, and out
        os.close(r)
        try:
            solver.step(state, state, control)
            os.write(w, state.positions.numpy().tobytes())
        finally:
            os._exit(0)
    os.close(w)
    deadline = time.monotonic() + 120.0
    while os.waitpid(pid, os.WNOHANG) == (0, 0):
        if time.monotonic() > deadline:
            os.kill(pid, 9)
            os.waitpid(pid, 0)
            pytest.fail("the forked child did not finish its step")
        time.sleep(0.05)
    with os.fdopen(r, "rb") as f:
        child = np.frombuffer(f.read(), dtype=np.float32)
    solver.step(state, state, control)
    assert np.array_equal(child, state.positions.numpy().ravel())


def test_cpu_threads_follow_the_config_then_omp_num_threads(monkeypatch):
    """cpu_threads > 0 is taken as it is; 0 takes the process's cores, at most
    OMP_NUM_THREADS (what Ray sets for a task); one env is never sharded; < 0 is refused."""
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    assert cpu_thread_count(SolverConfig(cpu_threads=3)) == 3
    assert cpu_thread_count(SolverConfig()) == 1
    assert pair_in_bend()[3].cpu_shards == 1  # 2 envs, but one thread allowed
    monkeypatch.delenv("OMP_NUM_THREADS")
    assert cpu_thread_count(SolverConfig()) == len(os.sched_getaffinity(0))
    b = ModelBuilder([GUIDEWIRE_0035])
    b.add_free_envs(1)
    assert SolverCosseratDirect(b.finalize("cpu"), SolverConfig(cpu_threads=4)).cpu_shards == 1
    with pytest.raises(ValueError, match="cpu_threads"):
        SolverConfig(cpu_threads=-1)


@pytest.mark.parametrize("case", ["soft_hold", "defaults", "damped"])
def test_parallel_cyclic_reduction_solves_the_same_rods_as_the_thomas_algorithm(case):
    """SolverConfig.rod_solver = "pcr" (one thread per segment, rod_parallel.py), "blocks" (parallel
    assembly and update around a serial elimination), "twisted" (the same elimination assembling
    as it goes) and "thomas" (one thread per rod) solve the same block-tridiagonal systems
    (Thomas only the wire's rows up to its last free vertex, rk.active_rows; the others all
    119): along the Thomas trajectory of wire + catheter pushed and turned round the bend tube
    (100 substeps, 5 control steps), every solver starts each substep from the same state and
    ends it within float32 round-off (positions ~100 mm: 1 ulp = 7.6e-6 mm), with the same
    contacts and no fault. Blocks and twisted: 1 ulp in positions and quaternions (bounds 2e-5
    mm, 1e-6), the same contact flags. PCR: "soft_hold", the wire held at the wall like the
    catheter (0.9), and "damped", max_step 0.02 mm (it binds: the rods end 1.6 mm from where
    they do without), measured 1.5e-5 mm / 7.8e-6 (bounds 1e-4, 1e-4), the same contacts;
    "defaults", the wire's stiff hold (0.999), where PCR's eliminations lose more digits: 7.2e-4
    mm / 6.3e-3 (bounds 1e-3, 1e-2) and one vertex of 560 on the other side of the 0.02 mm
    contact skin in one substep (bound 1). (Compared after 5 whole steps instead, the
    trajectories part by up to 0.24 mm from PCR's round-off: a segment-length limit or a damped
    step that binds in one and not the other turns a 1e-4 mm difference into 0.1 mm in a
    substep.) The crease points are off here: which two tubes a segment's crease lies between is
    a discrete choice (the nearest tube at its ends and midpoint), so a 1 ulp difference can
    move the crease point along the segment and, where it binds, turn round-off into 4e-4 mm in
    a substep; that is the contact's, not the rod solvers'."""
    kw = {"soft_hold": {"inner_contact_filter": None, "max_step": 0.0}, "defaults": {},
          "damped": {"inner_contact_filter": None, "max_step": 0.02}}[case]
    sims = {mode: pair_in_bend(SolverConfig(rod_solver=mode, crease_points=False, **kw))
            for mode in ("thomas", "pcr", "blocks", "twisted")}
    for mode, sim in sims.items():
        assert sim[3].rod_solver == mode
    model, state, control, solver = sims["thomas"]
    p = solver.params((1.0 / 7.5) / solver.config.substeps)
    worst = {mode: [0.0, 0.0, 0] for mode in sims}  # |dx|, |dq|, contact flags that differ
    for _ in range(5 * solver.config.substeps):
        start = {f: getattr(state, f).numpy().copy() for f in STATE_FIELDS}
        solver._substep(state, control, p, wp.launch)
        x0, q0 = state.positions.numpy(), state.orientations.numpy()
        c0 = np.linalg.norm(solver._contact_normal.numpy(), axis=1) > 0.5
        assert not state.fault.numpy().any()
        for mode in ("pcr", "blocks", "twisted"):
            _, st, ctl, sol = sims[mode]
            for f in STATE_FIELDS:
                getattr(st, f).assign(start[f])
            sol._substep(st, ctl, p, wp.launch)
            worst[mode][0] = max(worst[mode][0], np.abs(st.positions.numpy() - x0).max())
            worst[mode][1] = max(worst[mode][1], np.abs(st.orientations.numpy() - q0).max())
            assert not st.fault.numpy().any(), mode
            flips = np.sum((np.linalg.norm(sol._contact_normal.numpy(), axis=1) > 0.5) != c0)
            worst[mode][2] = max(worst[mode][2], int(flips))
    for mode in ("blocks", "twisted"):
        assert worst[mode][0] < 2e-5 and worst[mode][1] < 1e-6, (mode, worst[mode])
        assert worst[mode][2] == 0, mode
    bound = (1e-3, 1e-2, 1) if case == "defaults" else (1e-4, 1e-4, 0)
    assert worst["pcr"][0] < bound[0] and worst["pcr"][1] < bound[1], worst["pcr"]
    assert worst["pcr"][2] <= bound[2], worst["pcr"]
    if case == "damped":
        x_damped = state.positions.numpy()
        model, state, control, solver = pair_in_bend(SolverConfig(**{**kw, "max_step": 0.0}))
        for _ in range(5):
            solver.step(state, state, control)
        assert np.abs(state.positions.numpy() - x_damped).max() > 0.5
    # "auto" keeps the Thomas path on the CPU; a bad name is refused
    b = ModelBuilder([GUIDEWIRE_0035])
    b.add_envs([b.add_vasculature(TubeSet.from_polyline(*bend_tube()))])
    assert SolverCosseratDirect(b.finalize("cpu")).rod_solver == "thomas"
    with pytest.raises(ValueError, match="rod_solver"):
        SolverConfig(rod_solver="cholesky")


@pytest.mark.parametrize("case", ["defaults", "damped"])
def test_thomas_applies_the_same_update_inline_and_one_thread_per_segment(case):
    """SolverConfig.thomas_apply: "parallel" (the rows' Jacobian pieces stored during the
    elimination, the update applied by rod_parallel.apply_updates after step_scales, as on a
    GPU) moves the wire + catheter round the bend tube exactly as "inline" (the rod's thread
    recomputing the Jacobians): positions, quaternions and multipliers bit for bit after 4
    control steps, with and without a binding damped step."""
    kw = {"defaults": {}, "damped": {"inner_contact_filter": None, "max_step": 0.02}}[case]
    out = []
    for mode in ("inline", "parallel"):
        model, state, control, solver = pair_in_bend(
            SolverConfig(rod_solver="thomas", thomas_apply=mode, **kw))
        assert solver._split_apply == (mode == "parallel")
        for _ in range(4):
            solver.step(state, state, control)
        out.append((state.positions.numpy(), state.orientations.numpy(), solver._lam.numpy()))
    for a, b in zip(*out, strict=True):
        assert np.array_equal(a, b)
    with pytest.raises(ValueError, match="thomas_apply"):
        SolverConfig(thomas_apply="sometimes")


def test_per_rod_kernels_spread_their_blocks_over_every_multiprocessor():
    """rod_block_dim (SolverConfig.rod_block_dim = 0): the largest power of two from 32 to 256
    that still gives each of the GPU's SMs a block, so that the per-rod serial chains run on
    all of them (an H100 has 132: 16,384 rods in blocks of 64, 4096 of 32); a set value is
    kept, a bad one refused."""
    from endonav.devicesim.solver import rod_block_dim

    auto = SolverConfig()
    assert rod_block_dim(auto, 16384, 132) == 64  # 256 blocks; 128 threads would give 128
    assert rod_block_dim(auto, 32768, 132) == 128
    assert rod_block_dim(auto, 4096, 132) == 32  # fewer rods than 32 per SM: the floor
    assert rod_block_dim(auto, 1_000_000, 132) == 256
    assert rod_block_dim(SolverConfig(rod_block_dim=128), 16384, 132) == 128
    for bad in (16, 2048):
        with pytest.raises(ValueError, match="rod_block_dim"):
            SolverConfig(rod_block_dim=bad)


@pytest.mark.parametrize("mode", ["thomas", "pcr"])
def test_the_damped_step_caps_the_inner_wire_move_of_one_solve(mode):
    """SolverConfig.max_step: the coaxial wire's free 21 mm bent 1 mm out of shape at the tip
    (linearly to 0 over 10 vertices) is pulled back by one phase-2 rod solve by 0.86 mm at the
    worst vertex undamped; with max_step 0.1 no vertex moves more than 0.1 mm (the Thomas
    kernel and the per-rod step_scales kernel of the parallel path), and the catheter, not
    solved in phase 2, does not move at all."""
    moves = {}
    for max_step in (0.0, 0.1):
        model, state, control, solver = pair_in_bend(SolverConfig(rod_solver=mode,
                                                                  max_step=max_step))
        solver.step(state, state, control)
        nv = model.vertices_per_env
        x = state.positions.numpy().copy()  # a copy: on the CPU numpy() is a view
        for e in range(model.n_envs):
            x[e * nv:e * nv + 10, 2] += np.linspace(1.0, 0.1, 10, dtype=np.float32)
        state.positions.assign(x)
        solver._solve_rods(state, solver.params(CONTROL_DT / solver.config.substeps), 2,
                           wp.launch)
        d = np.linalg.norm(state.positions.numpy() - x, axis=1).reshape(model.n_envs, nv)
        wire = model.devices[0].n_vertices
        assert d[:, wire:].max() == 0.0
        moves[max_step] = d[:, :wire].max()
    assert moves[0.0] > 0.5
    assert 0.099 < moves[0.1] <= 0.1 + 1e-5


def test_length_passes_restore_a_segment_the_wall_projection_stretched():
    """contact_kernels.restore_lengths (SolverConfig.length_passes): a wire's tip vertex moved
    sideways by 0.6 mm (its 0.5 mm segment stretched 2.3x, as a lone wall projection can leave
    it) comes back to the +-5% band (contact_kernels.LENGTH_BAND; the rod solve does the
    rest) after 3 symmetric Gauss-Seidel sweeps; the pinned
    proximal vertex does not move; a vertex touching the wall (normal +y) is never moved
    further into it (+y), while it may slide and move away."""
    from endonav.devicesim import contact_kernels as ck

    pts, radii = bend_tube()
    b = ModelBuilder([GUIDEWIRE_0035])
    b.add_envs([b.add_vasculature(TubeSet.from_polyline(pts, radii))])
    model = b.finalize("cpu")
    state = model.state()
    reset_envs(model, state, inserted_length=[30.0])
    x0 = state.positions.numpy().copy()
    u = state.material_coords.numpy()
    rest = np.diff(u)
    nv = len(x0)
    for touching in (False, True):
        x = x0.copy()
        x[0] += np.array([0.0, 0.6, 0.0], np.float32)
        assert np.linalg.norm(x[1] - x[0]) / rest[0] > 2.0
        normal = np.zeros((nv, 3), np.float32)
        if touching:
            normal[1] = (0.0, 1.0, 0.0)  # vertex 1 rests on a wall above it
        pos = wp.array(x, dtype=wp.vec3)
        args = [model.layout, model.dev, state.fault, state.material_coords,
                wp.zeros(nv, dtype=wp.int32), wp.zeros(nv, dtype=wp.vec4),
                wp.array(normal, dtype=wp.vec3), pos, 1, wp.zeros(nv, dtype=wp.int32),
                wp.zeros(nv, dtype=wp.vec3)]
        ys = [x[1, 1]]
        for _ in range(3):  # SolverConfig.length_passes = 3, one sweep pair at a time
            wp.launch(ck.restore_lengths, 1, inputs=args)
            ys.append(pos.numpy()[1, 1])
        out = pos.numpy()
        lengths = np.linalg.norm(np.diff(out, axis=0), axis=1)
        assert np.abs(lengths / rest - 1.0).max() < 0.06
        assert np.array_equal(out[-1], x0[-1])
        if touching:
            assert max(ys) <= ys[0] + 1e-6  # vertex 1 never moved towards its wall
        else:
            assert ys[-1] > ys[0] + 1e-3  # free, it is pulled towards the displaced tip


@pytest.mark.parametrize("spacing", [2.0, 5.0])
def test_a_chord_point_beyond_its_plane_moves_the_segment_ends_by_hand_computed_amounts(
        spacing):
    """contact_kernels.contain_midpoints on a 3-vertex rod with 8 mm segments along +x: with
    ``chord_spacing`` 2 mm each segment keeps 3 chord points (t = 1/4, 1/2, 3/4), with 5 mm only
    its midpoint; the first plane of segment 0 (y <= -0.3) then binds the point at t = 1/4 (or
    1/2), 0.3 mm beyond it, and the ends move by 0.3 (1 - t) / s and 0.3 t / s along -y, s = (1 -
    t)^2 + t^2, which puts that point on its plane; segment 1 ends at the pinned proximal vertex,
    so its last point's plane (0.2 mm beyond) moves only vertex 1, by 0.2 / (1 - t)."""
    from endonav.devicesim import contact_kernels as ck

    dv, model = beam(n_vertices=3, length=16.0)
    state = model.state()
    x0 = state.positions.numpy().copy()
    assert np.allclose(np.diff(x0[:, 0]), -8.0, atol=1e-4)  # vertex 0 is the free end
    m, t0 = (3, 0.25) if spacing == 2.0 else (1, 0.5)
    planes = np.zeros((3 * 3, 4), np.float32)
    planes[0] = (0.0, 1.0, 0.0, -0.3)  # segment 0, its first chord point
    x_last = x0[1] + (m / (m + 1)) * (x0[2] - x0[1])
    planes[3 + m - 1] = (0.0, 0.0, 1.0, x_last[2] - 0.2)  # segment 1, its last point
    pos = wp.array(x0, dtype=wp.vec3)
    normal = wp.zeros(3, dtype=wp.vec3)
    for parity in (0, 1):
        wp.launch(ck.contain_midpoints, 3, inputs=[
            model.layout, model.dev, state.fault, parity, wp.array(planes, dtype=wp.vec4), pos,
            normal, state.material_coords, 3, spacing, wp.zeros(3, dtype=wp.vec4),
            0, wp.zeros(3, dtype=wp.vec4), wp.zeros(3, dtype=float), wp.zeros(3, dtype=wp.vec3)])
    out = pos.numpy()
    s = (1 - t0) ** 2 + t0 ** 2
    t1 = m / (m + 1)
    assert out[0, 1] == pytest.approx(x0[0, 1] - 0.3 * (1 - t0) / s, abs=1e-5)
    assert out[1, 1] == pytest.approx(x0[1, 1] - 0.3 * t0 / s, abs=1e-5)
    assert (out[0] + t0 * (out[1] - out[0]))[1] == pytest.approx(-0.3, abs=1e-5)
    assert out[1, 2] == pytest.approx(x0[1, 2] - 0.2 / (1 - t1), abs=1e-5)
    assert np.array_equal(out[2], x0[2])  # pinned
    # the touching points' normals go to both ends (segment 1, launched second, last)
    assert np.array_equal(normal.numpy(), [[0, 1, 0], [0, 0, 1], [0, 0, 1]])
    # with a vertex plane on vertex 0 (x <= x0 - 0.1) and one on vertex 1 (y >= -0.05: the
    # chord projection pushes it to y = -0.3 t / s), each is put back on its plane afterwards
    vplanes = np.zeros((3, 4), np.float32)
    vplanes[0] = (1.0, 0.0, 0.0, x0[0, 0] - 0.1)
    vplanes[1] = (0.0, -1.0, 0.0, 0.05)
    pos = wp.array(x0, dtype=wp.vec3)
    normal = wp.zeros(3, dtype=wp.vec3)
    for parity in (0, 1):
        wp.launch(ck.contain_midpoints, 3, inputs=[
            model.layout, model.dev, state.fault, parity, wp.array(planes, dtype=wp.vec4), pos,
            normal, state.material_coords, 3, spacing, wp.array(vplanes, dtype=wp.vec4),
            0, wp.zeros(3, dtype=wp.vec4), wp.zeros(3, dtype=float), wp.zeros(3, dtype=wp.vec3)])
    out = pos.numpy()
    assert out[0, 0] == pytest.approx(x0[0, 0] - 0.1, abs=1e-5)
    assert out[1, 1] == pytest.approx(-0.05, abs=1e-5)
    assert np.array_equal(normal.numpy()[1], [0, -1, 0])


def test_a_segment_across_the_inner_corner_of_a_bend_gets_its_crease_point_inside():
    """Two tubes of radius 1.5 mm meeting at a 60 degree bend (axes A along +x to the origin, B
    from it at 60 degrees): segment 0 of a 3-vertex wire runs from B (vertex 0) to A (vertex 1)
    past the inner corner, with both ends and its midpoint inside and a point near a quarter of
    it 0.97 mm beyond the wall. find_creases puts its crease point where the two
    tubes are equally far (the root of their axis-distance difference, SciPy's brentq), with
    the plane through the crease line normal to the bisector of the two walls' normals ((0, 1,
    0) and (-sin 60, cos 60, 0)): n = (-1/2, sqrt(3)/2, 0), and the point d / cos 30 beyond it
    where it is d beyond both walls; contain_midpoints then moves the segment's ends along the
    plane normal by depth (1 - t) / s and depth t / s, s = (1 - t)^2 + t^2, which puts the
    crease point on its plane. Without find_creases and with contain_midpoints' ``crease`` 0
    nothing is set or moved."""
    from scipy.optimize import brentq

    from endonav.devicesim import contact_kernels as ck

    axes = np.array([[-30.0, 0.0, 0.0], [0.0, 0.0, 0.0], [15.0, 15.0 * np.sqrt(3.0), 0.0]])
    tube = TubeSet.from_polyline(axes, np.full(3, 1.5))
    dv = replace(GUIDEWIRE_0035, name="coarse", n_vertices=3, tip_arcs=())
    b = ModelBuilder([dv], initial_inserted=[20.0], uniform_spacing=True)
    b.add_envs([b.add_vasculature(tube)])
    model = b.finalize("cpu")
    state = model.state()
    known = (wp.zeros(3, dtype=wp.vec4), wp.zeros(3, dtype=wp.vec4))  # (not read: use_known 0)
    x0 = np.array([[1.443, 2.9, 0.0], [-10.0, -0.9, 0.0], [-22.0, -0.9, 0.0]], np.float32)
    t = np.linspace(0.0, 1.0, 401)
    pen = tube.signed_distance(x0[0] + t[:, None] * (x0[1] - x0[0])) + dv.radius
    assert pen[0] < 0 and pen[200] < 0 and pen[-1] < 0 and pen.max() > 0.9

    def axis_distance(p, a, c):
        e = c - a
        return np.linalg.norm(p - (a + np.clip((p - a) @ e / (e @ e), 0.0, 1.0) * e))

    def point(s):
        return x0[0] + s * (x0[1] - x0[0])

    root = brentq(lambda s: axis_distance(point(s), *axes[1:]) - axis_distance(point(s), *axes[:2]),
                  0.0, 0.5)
    for crease in (0, 1):
        pos = wp.array(x0, dtype=wp.vec3)
        planes = [wp.zeros(3, dtype=wp.vec4) for _ in range(3)]  # vertex, chord, crease
        crease_t = wp.zeros(3, dtype=float)
        normal = wp.zeros(3, dtype=wp.vec3)
        none = wp.zeros(3, dtype=wp.int32)
        tubes = (wp.full(3, -2, dtype=wp.int32), wp.full(3, -2, dtype=wp.int32))
        wp.launch(ck.find_contacts, 3, inputs=[
            model.layout, model.dev, model.walls, state.fault, pos, planes[0], planes[1], normal,
            0, none, none, state.material_coords, 1, 2.0, *tubes, 0, *known])
        if crease:
            wp.launch(ck.find_creases, 3, inputs=[
                model.layout, model.dev, model.walls, state.fault, pos, 0, none, none,
                planes[0], planes[1], state.material_coords, 1, 2.0, *tubes, planes[2],
                crease_t])
        cp, ct = planes[2].numpy()[0], float(crease_t.numpy()[0])
        if crease == 0:
            assert not cp.any() and ct == 0.0
        else:
            assert ct == pytest.approx(root, abs=2e-3)
            q = point(ct)
            depth = float(cp[:3] @ q - cp[3])
            assert np.allclose(cp[:3], [-0.5, np.sqrt(3.0) / 2, 0.0], atol=1e-6)
            beyond = tube.signed_distance(q[None])[0] + dv.radius
            assert beyond > 0.9
            assert depth == pytest.approx(beyond / np.cos(np.radians(30.0)), abs=1e-4)
        none = [wp.zeros(3, dtype=wp.vec4) for _ in range(2)]  # only the crease plane binds
        for parity in (0, 1):
            wp.launch(ck.contain_midpoints, 3, inputs=[
                model.layout, model.dev, state.fault, parity, none[0], pos, normal,
                state.material_coords, 1, 2.0, none[1], crease, planes[2], crease_t,
                wp.zeros(3, dtype=wp.vec3)])
        out = pos.numpy()
        if crease == 0:
            assert np.array_equal(out, x0)
            continue
        s = (1.0 - ct) ** 2 + ct ** 2
        assert np.allclose(out[0], x0[0] - depth * (1.0 - ct) / s * cp[:3], atol=1e-5)
        assert np.allclose(out[1], x0[1] - depth * ct / s * cp[:3], atol=1e-5)
        assert np.array_equal(out[2], x0[2])
        assert float(cp[:3] @ (out[0] + ct * (out[1] - out[0])) - cp[3]) == pytest.approx(
            0.0, abs=1e-5)
    # two tubes within CREASE_ANGLE (20 degrees) of parallel get no crease point between them:
    # a 10 degree bend, a segment from one to the other along the inner wall
    ten = np.radians(10.0)
    bent = np.array([[-30.0, 0.0, 0.0], [0.0, 0.0, 0.0], [30 * np.cos(ten), 30 * np.sin(ten), 0]])
    b = ModelBuilder([dv], initial_inserted=[20.0], uniform_spacing=True)
    b.add_envs([b.add_vasculature(TubeSet.from_polyline(bent, np.full(3, 1.5)))])
    model = b.finalize("cpu")
    state = model.state()
    x1 = np.array([[8.0, 1.0 + 8.0 * np.tan(ten), 0.0], [-8.0, 1.0, 0.0], [-20.0, 1.0, 0.0]],
                  np.float32)
    planes = [wp.zeros(3, dtype=wp.vec4) for _ in range(3)]
    x1 = wp.array(x1, dtype=wp.vec3)
    none = wp.zeros(3, dtype=wp.int32)
    tubes = (wp.full(3, -2, dtype=wp.int32), wp.full(3, -2, dtype=wp.int32))
    wp.launch(ck.find_contacts, 3, inputs=[
        model.layout, model.dev, model.walls, state.fault, x1, planes[0], planes[1],
        wp.zeros(3, dtype=wp.vec3), 0, none, none, state.material_coords, 1, 2.0, *tubes, 0,
        *known])
    wp.launch(ck.find_creases, 3, inputs=[
        model.layout, model.dev, model.walls, state.fault, x1, 0, none, none, planes[0],
        planes[1], state.material_coords, 1, 2.0, *tubes, planes[2], wp.zeros(3, dtype=float)])
    assert planes[1].numpy()[0].any()  # the midpoint is within reach of the wall
    assert not planes[2].numpy()[0].any()


def test_long_segments_keep_their_chord_points_in_a_tight_bend():
    """A straight-tipped wire of 15 vertices spread evenly over its inserted length (segments
    up to 10.6 mm) pushed 20 -> 148 mm through a 90 degree bend of 6 mm centreline radius in a
    1.5 mm tube: with the midpoint alone contained (``chord_points`` 1, no crease points) the
    chords between the contained points cut the inner wall by more than 0.4 mm (measured 0.51);
    with 3 points per long segment (the default) no point along any segment (15 per segment
    checked) is more than 0.2 mm beyond the wall (measured 0.14). The crease points
    (``crease_points``, the default; off in those two) do about as well with the midpoint
    alone (measured 0.18 mm; 0.14 with 3 chord points too: the picture of
    tools/devicesim_chord_picture.py)."""
    rb = 6.0
    pts = [[x, 0.0, 0.0] for x in np.arange(0.0, 40.0, 0.5)]
    pts += [[40.0 + rb * np.sin(a), rb - rb * np.cos(a), 0.0]
            for a in np.linspace(0.0, np.pi / 2, 40)[1:]]
    pts += [[40.0 + rb, y, 0.0] for y in np.arange(rb + 0.5, rb + 80.0, 0.5)]
    pts = np.array(pts)
    tube = TubeSet.from_polyline(pts, np.full(len(pts), 1.5))
    dv = replace(GUIDEWIRE_0035, name="coarse", n_vertices=15, tip_arcs=())
    frac = np.linspace(0.0, 1.0, 17)[1:-1]
    worst = {}
    for chord_points, crease in ((1, False), (3, False), (1, True), (3, True)):
        b = ModelBuilder([dv], initial_inserted=[20.0], uniform_spacing=True, friction=0.1)
        b.add_envs([b.add_vasculature(tube)])
        model = b.finalize("cpu")
        state, track = push(model, 24, config=SolverConfig(chord_points=chord_points,
                                                             crease_points=crease))
        assert state.fault.numpy()[0] == 0
        assert state.inserted_length.numpy()[0] == pytest.approx(20 + 24 * 40 / 7.5, abs=0.01)
        chords = track[:, :-1, None] + frac[None, None, :, None] * np.diff(track, axis=1)[
            :, :, None]
        worst[chord_points, crease] = (tube.signed_distance(chords.reshape(-1, 3))
                                       + dv.radius).max()
    assert worst[1, False] > 0.4
    assert worst[3, False] < 0.2
    assert worst[1, True] < 0.2 and worst[3, True] < 0.2


@wp.kernel
def _distribution_kernel(dev: rk.Devices, d: int, n: int, lengths: wp.array(dtype=float),
                         u: wp.array2d(dtype=float)):
    k = wp.tid()
    law = rk.spacing_for(dev, d, n, lengths[k])
    for i in range(n):
        u[k, i] = rk.material_coordinate(law, i, n, lengths[k])


def test_the_kernels_vertex_distribution_matches_the_float64_reference_at_every_length():
    """rod_kernels.spacing_for / material_coordinate (every substep's resampling) against the
    NumPy float64 reference (env.material_coordinates) for both catalogue devices over their
    whole insertion range, densest just past the length at which the distribution stops being
    uniform ((n - 1) h_tip: 59.5 mm for the wire, 79.5 mm for the catheter). There the ramp's
    slope is tiny and log(1 + b u / a) / b in float32 lost every digit: the catheter's vertices
    at 79.5 mm came out at 0, 0, 0, 3, 3, 3, ... mm, a zero-length tip segment whose zero mass
    made the next prediction non-finite (the eighth session's soak, seed 2)."""
    from endonav.devicesim.env import material_coordinates

    b = ModelBuilder([GUIDEWIRE_0035, MP_CATHETER_0441])
    b.add_free_envs(1)
    model = b.finalize("cpu")
    for d, dv in enumerate((GUIDEWIRE_0035, MP_CATHETER_0441)):
        knee = (dv.n_vertices - 1) * dv.h_tip
        lengths = np.concatenate([
            knee + np.geomspace(1e-5, 5.0, 200), knee - np.geomspace(1e-5, 5.0, 20),
            np.linspace(dv.min_inserted_length, dv.length, 300)])
        lengths = lengths.astype(np.float32)
        out = wp.zeros((len(lengths), dv.n_vertices), dtype=float)
        wp.launch(_distribution_kernel, len(lengths), inputs=[
            model.dev, d, dv.n_vertices, wp.array(lengths, dtype=float), out])
        u = out.numpy()
        ref = material_coordinates(dv, lengths.astype(np.float64))
        # float32 output: ~1e-7 of the length
        assert np.all(np.abs(u - ref) < 1e-3 + 1e-6 * lengths[:, None])
        seg = np.diff(u, axis=1)
        # no degenerate segment: none shorter than h_tip, or than a uniform spread when short
        shortest = np.minimum(dv.h_tip, lengths / (dv.n_vertices - 1))
        assert np.all(seg.min(axis=1) > 0.999 * shortest)


def test_the_lipschitz_bound_holds_for_a_tapering_tube_and_is_nearly_reached():
    """``lipschitz_bound``: a cone whose radius falls 3 -> 1 mm over 4 mm of axis (s = 0.5)
    gives sqrt(1.25); over 2000 random pairs of points near it the signed distance changes by
    at most that times their distance, and within 1% of it for some pair (a bound, not a
    guess); a cylinder gives the floor of 1.1 (the grid's own slack, taper_lipschitz, 1)."""
    from endonav.devicesim.vessels import lipschitz_bound, taper_lipschitz

    cone = TubeSet.from_polyline(np.array([[0.0, 0, 0], [4.0, 0, 0]]), np.array([3.0, 1.0]))
    bound = lipschitz_bound(cone)
    assert bound == pytest.approx(np.sqrt(1.25), rel=1e-12)
    rng = np.random.default_rng(0)
    p = rng.uniform([0.5, -4, -4], [3.5, 4, 4], (2000, 3))
    q = p + rng.normal(size=(2000, 3)) * 0.01
    rate = np.abs(cone.signed_distance(p) - cone.signed_distance(q)) / np.linalg.norm(p - q,
                                                                                     axis=1)
    assert rate.max() <= bound * (1 + 1e-6)
    assert rate.max() > 0.99 * bound
    straight = TubeSet.from_polyline(np.array([[0.0, 0, 0], [9.0, 0, 0]]), np.full(2, 2.0))
    assert lipschitz_bound(straight) == 1.1 and taper_lipschitz(straight) == 1.0


def test_a_chord_point_next_to_a_deep_midpoint_is_still_queried():
    """A wide tube (radius 6 mm, x < 4) narrowing over a cone to 1.5 mm (x > 10): segment 0
    of a wire runs 44 mm from the narrow part (end a at x = 22, 1 mm off the axis: 0.056 mm
    from the wall) to the wide part; its midpoint (x = 0, 5 mm inside) lies in a grid cell
    marked deep inside, for which the query only knows "more than the grid margin inside".
    The chord point at a quarter (x = 11, in the narrow part, as near the wall as end a) must
    still be queried and get the narrow tube's wall plane: a deep midpoint's clearance is the
    margin less the radius (0.5 mm), not the 1e9 the query returns (before the tenth session
    its neighbours were skipped as if a billion mm inside). The point at three quarters (x =
    -11) and the deep midpoint get none."""
    from endonav.devicesim import contact_kernels as ck

    axis = np.array([[-40.0, 0, 0], [4.0, 0, 0], [10.0, 0, 0], [60.0, 0, 0]])
    tube = TubeSet.from_polyline(axis, np.array([6.0, 6.0, 1.5, 1.5]))
    dv = replace(GUIDEWIRE_0035, name="coarse", n_vertices=3, tip_arcs=())
    b = ModelBuilder([dv], initial_inserted=[88.0], uniform_spacing=True)
    b.add_envs([b.add_vasculature(tube)])
    model = b.finalize("cpu")
    state = model.state()
    reset_envs(model, state)  # material coordinates: segments of 44 mm, 3 chord points each
    assert np.allclose(np.diff(state.material_coords.numpy()), 44.0)
    x = wp.array(np.array([[22.0, 1.0, 0.0], [-22.0, 1.0, 0.0], [-30.0, 1.0, 0.0]],
                          np.float32), dtype=wp.vec3)
    assert tube.signed_distance(np.array([[11.0, 1.0, 0.0]]))[0] == pytest.approx(-0.5)
    planes = (wp.zeros(3, dtype=wp.vec4), wp.zeros(9, dtype=wp.vec4))
    tubes = (wp.full(3, -2, dtype=wp.int32), wp.full(3, -2, dtype=wp.int32))
    none = wp.zeros(3, dtype=wp.int32)
    wp.launch(ck.find_contacts, 3, inputs=[
        model.layout, model.dev, model.walls, state.fault, x, planes[0], planes[1],
        wp.zeros(3, dtype=wp.vec3), 0, none, none, state.material_coords, 3, 2.0, *tubes, 1,
        wp.zeros(3, dtype=wp.vec4), wp.zeros(9, dtype=wp.vec4)])
    assert tubes[1].numpy()[0] == -1  # the midpoint's cell is deep inside
    chord = planes[1].numpy()[:3]  # t = 1/4, 1/2, 3/4
    assert np.allclose(chord[0], [0.0, 1.0, 0.0, 1.5 - dv.radius], atol=1e-6)
    assert not chord[1].any() and not chord[2].any()
    assert np.allclose(planes[0].numpy()[0], [0.0, 1.0, 0.0, 1.5 - dv.radius], atol=1e-6)


def test_known_clearances_skip_queries_and_change_no_step():
    """SolverConfig.known_clearance: a point whose last wall query, less lipschitz times the
    distance it has moved since, still puts it beyond CONTACT_RANGE is not queried again. Wire
    and catheter pushed and turned for 20 control steps through synthetic patient 0 give
    bit-identical positions and orientations with and without it, while with it queries of
    free vertices were skipped (vertex_tube -2 after a step; none without)."""
    from endonav.devicesim.soak import load_trees, random_start

    tree = load_trees([0])[0]
    runs = {}
    for known in (False, True):
        b = ModelBuilder([GUIDEWIRE_0035, MP_CATHETER_0441])
        b.add_envs([b.add_vasculature(TubeSet.from_vessel_tree(tree))])
        model = b.finalize("cpu")
        state = model.state()
        path, lengths = random_start(tree, np.random.default_rng(3), 2)
        reset_envs(model, state, envs=[0], inserted_length=lengths, path_points=path)
        solver = SolverCosseratDirect(model, SolverConfig(known_clearance=known))
        control = model.control()
        control.translation_speed.assign(np.array([30.0, 20.0], np.float32))
        control.rotation_speed.assign(np.array([1.5, -1.0], np.float32))
        queried = np.ones(model.vertices_per_env, bool)  # the proximal ends never are
        queried[[model.device_slice(d).stop - 1 for d in range(2)]] = False
        skipped = 0
        for _ in range(20):
            solver.step(state, state, control)
            free = (solver._slaved.numpy() == 0) & queried
            skipped += int(np.sum(free & (solver._vertex_tube.numpy() == -2)))
        assert not state.fault.numpy().any()
        runs[known] = (state.positions.numpy(), state.orientations.numpy(), skipped)
    assert np.array_equal(runs[False][0], runs[True][0])
    assert np.array_equal(runs[False][1], runs[True][1])
    assert runs[False][2] == 0 and runs[True][2] > 100, (runs[False][2], runs[True][2])
