"""Torsion inside a vessel: turning the proximal end turns the tip, with and without friction.

What the physics does (measured when this test was written; docs/devicesim/validation_extras.md):
friction acts on vertex positions only, so a shaft turning about its own axis (its vertices
stay put) feels none; only the angled tip, whose vertices swing round the lumen, does. The
tip's pointing direction lags the commanded angle during a turn, mostly through the curved
tip's preference for the bend plane (a whip, present with mu = 0 too), and friction adds a
few degrees to that lag and leaves a residual below a degree at rest.
"""

from dataclasses import replace

import numpy as np
from devicesim_helpers import bend_tube

from endonav.devicesim import (
    CONTROL_DT,
    GUIDEWIRE_0035,
    ModelBuilder,
    SolverCosseratDirect,
    TubeSet,
    reset_envs,
)


def _qmul(a, b):
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def twist_deg(q_ref, q):
    """Rotation of segment frame q about its own d3 relative to q_ref (swing-twist split)."""
    r = _qmul(np.array([-q_ref[0], -q_ref[1], -q_ref[2], q_ref[3]]), q)
    return np.degrees(2.0 * np.arctan2(r[2], r[3]))


def model_in(pts, radius, dv, mu, gravity=(0.0, 0.0, 0.0)):
    tube = TubeSet.from_polyline(pts, np.full(len(pts), radius))
    b = ModelBuilder([dv], friction=mu, gravity=gravity)
    b.add_envs([b.add_vasculature(tube)])
    return tube, b.finalize("cpu")


def test_straight_rod_resting_on_a_tube_wall_with_friction_turns_its_tip_with_the_hub():
    """A straight-tipped wire lying on the floor of a straight 4 mm tube (gravity presses it
    onto the wall, mu = 0.1): 90 degrees at the hub turn the tip 90 degrees once settled."""
    pts = np.stack([np.arange(0.0, 201.0, 2.0), np.zeros(101), np.zeros(101)], 1)
    dv = replace(GUIDEWIRE_0035, tip_arcs=())
    tube, model = model_in(pts, 2.0, dv, mu=0.1, gravity=(0.0, -9810.0, 0.0))
    state, control = model.state(), model.control()
    reset_envs(model, state, inserted_length=[100.0], path_points=pts)
    solver = SolverCosseratDirect(model)
    for _ in range(20):
        solver.step(state, state, control)
    x = state.positions.numpy()
    gap = tube.signed_distance(x[:-1]) + dv.radius  # clamp vertex excluded: it is on the axis
    assert (gap > -0.02).sum() > 0.5 * len(gap)  # most of the wire touches the wall
    assert gap.max() < 0.01
    q0 = state.orientations.numpy().copy()
    turn = 90.0
    steps = 4
    control.rotation_speed.assign(np.array([np.radians(turn) / (steps * CONTROL_DT)], np.float32))
    for _ in range(steps):
        solver.step(state, state, control)
    control.rotation_speed.assign(np.zeros(1, np.float32))
    for _ in range(20):
        solver.step(state, state, control)
    assert state.fault.numpy()[0] == 0
    assert abs(np.degrees(state.rotation.numpy()[0]) - turn) < 1e-3
    q = state.orientations.numpy()
    assert abs(twist_deg(q0[0], q[0]) - turn) < 1.0  # the tip segment
    assert abs(twist_deg(q0[-1], q[-1]) - turn) < 1.0  # the proximal segment


def _pointing(x, k):
    """Axis at vertex k (towards the tip) and the unit direction the angled tip points to,
    normal to that axis."""
    t = x[k] - x[k + 2]
    t /= np.linalg.norm(t)
    v = x[0] - x[k]
    v -= (v @ t) * t
    return t, v / np.linalg.norm(v)


def turn_angled_tip_in_bend(mu, turn_deg=360.0, speed_deg=180.0, settle=20):
    """The catalogue wire (45 degree tip over 3 mm) laid 70 mm into the 6 mm tube's 90 degree
    bend (tip in the bend), settled, then turned by ``turn_deg`` at the hub. Returns per
    control step: commanded angle, twist of the segment 5 mm from the tip, and the (unwrapped)
    angle the tip's pointing direction turned about the local axis; plus the worst
    penetration beyond the wire radius."""
    pts, radii = bend_tube()
    tube, model = model_in(pts, float(radii[0]), GUIDEWIRE_0035, mu)
    state, control = model.state(), model.control()
    reset_envs(model, state, inserted_length=[70.0], path_points=pts)
    solver = SolverCosseratDirect(model)
    for _ in range(settle):
        solver.step(state, state, control)
    k = int(np.searchsorted(state.material_coords.numpy(), 5.0))
    q0 = state.orientations.numpy()[k].copy()
    _, v0 = _pointing(state.positions.numpy(), k)
    steps = int(round(turn_deg / (speed_deg * CONTROL_DT)))
    control.rotation_speed.assign(np.array([np.radians(speed_deg)], np.float32))
    rows, worst, prev, acc = [], -np.inf, 0.0, 0.0
    for s in range(steps + settle):
        if s == steps:
            control.rotation_speed.assign(np.zeros(1, np.float32))
        solver.step(state, state, control)
        assert state.fault.numpy()[0] == 0
        x = state.positions.numpy()
        worst = max(worst, (tube.signed_distance(x) + GUIDEWIRE_0035.radius).max())
        t, v = _pointing(x, k)
        ref = v0 - (v0 @ t) * t
        ref /= np.linalg.norm(ref)
        a = np.degrees(np.arctan2(np.cross(ref, v) @ t, ref @ v))
        acc += (a - prev + 180.0) % 360.0 - 180.0
        prev = a
        rows.append(
            (
                np.degrees(state.rotation.numpy()[0]),
                twist_deg(q0, state.orientations.numpy()[k]),
                acc,
            )
        )
    rows = np.array(rows)
    rows[:, 1] = np.degrees(np.unwrap(np.radians(rows[:, 1])))
    return rows, steps, worst


def test_angled_tip_in_a_bend_follows_the_hub_and_friction_adds_lag():
    runs = {mu: turn_angled_tip_in_bend(mu) for mu in (0.0, 0.1, 0.3)}
    lag_during, lag_final = {}, {}
    for mu, (rows, steps, worst) in runs.items():
        assert worst < 0.05  # inside the lumen throughout
        commanded, shaft, pointing = rows.T
        assert abs(commanded[-1] - 360.0) < 1e-2
        # the shaft 5 mm behind the tip carries the turn: within a few degrees while
        # turning (the curved rod's whip), exactly at rest
        assert np.abs(commanded - shaft).max() < 5.0
        assert abs(commanded[-1] - shaft[-1]) < 0.1
        lag_during[mu] = np.abs(commanded[:steps] - pointing[:steps]).max()
        lag_final[mu] = abs(commanded[-1] - pointing[-1])
    # mu = 0: the tip points where the hub says once at rest
    assert lag_final[0.0] < 1.0
    # friction: the pointing lag during the turn does not shrink, and grows from 0 to 0.3
    # (measured 39 / 44 / 48 degrees, the bulk of it is the whip at mu = 0)
    assert lag_during[0.1] >= lag_during[0.0] - 0.5
    assert lag_during[0.3] > lag_during[0.0] + 2.0
    # ... and the tip still ends within 2 degrees of the commanded 360 after settling
    # (measured 0.00 / 0.18 / 0.73)
    assert lag_final[0.3] >= lag_final[0.0]
    assert lag_final[0.1] < 2.0 and lag_final[0.3] < 2.0
