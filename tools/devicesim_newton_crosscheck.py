"""Cross-check of devicesim's rod against Newton's own rods (``ModelBuilder.add_rod`` +
``SolverVBD``) and the analytic values, on the CPU.

    python tools/devicesim_newton_crosscheck.py [--segments 20] [--json OUT.json]

Cases (the guidewire's section: EI = 1.32e6 g mm^3/s^2, GJ from E, nu = 0.33; free space):

* cantilever: a 50 mm rod clamped at one end, a transverse tip load F giving 1% L tip
  deflection: tip deflection vs F L^3 / (3 EI);
* twist: the clamped end turned by 90 degrees, free tip: tip twist vs 90 degrees.

devicesim: ``endonav.devicesim`` with ``uniform_spacing`` (``segments`` + 1 vertices), settled
quasi-statically as in its tests. Newton: a chain of ``segments`` + 1 capsule bodies (rod
joints with section rigidities, stiffness R / L_dual per joint), the first body kinematic
(zero mass), so the clamp is at the joint between the first and the second body and the free
length is ``segments`` capsules; the tip force goes on the last body with the torque that
moves it from the body's centre to the tip node; bend/twist damping 0.3 s times the joint
stiffness (overdamped, so the run settles to the static answer). Newton runs in devicesim's
units (mm, g, s): in SI, finalize's inertia validation raises the capsules' inertia
(~6e-12 kg m^2) to 1e-6 and the rod barely moves in seconds. The discrete chain of rigid
links with springs EI / h has its own exact tip deflection, F h^3 n (n + 1) (2n + 1) / (6 EI),
printed alongside. Not included: a tip torque (devicesim has no torque input; in Newton a
constant tip torque on ``body_f`` twisted this rod without stopping, not understood; see
docs/devicesim/validation_extras.md).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

LENGTH_MM = 50.0


def _rotate(q, v):
    q = np.asarray(q, dtype=np.float64)
    w, r = q[3], q[:3]
    return (w * w - r @ r) * v + 2.0 * (r @ v) * r + 2.0 * w * np.cross(r, v)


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


def _twist_deg(q_ref, q, axis_in_ref=(0.0, 0.0, 1.0)):
    """Rotation of q relative to q_ref about ``axis_in_ref`` (a body axis of q_ref), by the
    swing-twist split, degrees."""
    r = _qmul(np.array([-q_ref[0], -q_ref[1], -q_ref[2], q_ref[3]]), np.asarray(q, float))
    a = np.asarray(axis_in_ref, dtype=np.float64)
    return math.degrees(2.0 * math.atan2(float(r[:3] @ a), float(r[3])))


def section():
    from endonav.devicesim import GUIDEWIRE_0035 as g

    return dict(
        EI=g.bending_stiffness,
        GJ=g.torsional_stiffness,
        EA=g.axial_stiffness,
        kGA=0.9 * g.shear_modulus * g.area,
        radius=g.radius,
        density=g.density,
        spec=g,
    )


def devicesim_cantilever(segments, force):
    """Tip deflection (mm) of devicesim's clamped rod under a transverse tip load."""
    from dataclasses import replace

    from endonav.devicesim import ModelBuilder, SolverConfig, SolverCosseratDirect

    sec = section()
    dv = replace(
        sec["spec"], name="beam", tip_arcs=(), n_vertices=segments + 1, min_inserted_length=1.0
    )
    b = ModelBuilder([dv], initial_inserted=[LENGTH_MM], uniform_spacing=True, friction=0.0)
    b.add_free_envs(1, insertion_direction=(1.0, 0.0, 0.0))
    model = b.finalize("cpu")
    state, control = model.state(), model.control()
    control.tip_force.assign(np.array([[0.0, -force, 0.0]], dtype=np.float32))
    solver = SolverCosseratDirect(
        model, SolverConfig(substeps=10, iterations=2, damping=50.0, angular_damping=50.0)
    )
    for _ in range(30):
        solver.step(state, state, control, dt=0.5)
    x = state.positions.numpy()
    if state.fault.numpy()[0] != 0 or not np.all(np.isfinite(x)):
        raise RuntimeError("devicesim cantilever faulted")
    return float(-x[0][1])


def devicesim_twist(segments, turn_rad):
    """Tip twist (deg) of devicesim's rod after the proximal end turned by ``turn_rad``."""
    from dataclasses import replace

    from endonav.devicesim import ModelBuilder, SolverConfig, SolverCosseratDirect

    sec = section()
    dv = replace(
        sec["spec"], name="beam", tip_arcs=(), n_vertices=segments + 1, min_inserted_length=1.0
    )
    b = ModelBuilder([dv], initial_inserted=[LENGTH_MM], uniform_spacing=True, friction=0.0)
    b.add_free_envs(1, insertion_direction=(1.0, 0.0, 0.0))
    model = b.finalize("cpu")
    state, control = model.state(), model.control()
    q0 = state.orientations.numpy()[0].copy()
    solver = SolverCosseratDirect(
        model, SolverConfig(substeps=10, iterations=2, damping=50.0, angular_damping=50.0)
    )
    control.rotation_speed.assign(np.array([turn_rad / 0.5], dtype=np.float32))
    solver.step(state, state, control, dt=0.5)
    control.rotation_speed.assign(np.zeros(1, dtype=np.float32))
    for _ in range(20):
        solver.step(state, state, control, dt=0.5)
    return _twist_deg(q0, state.orientations.numpy()[0])


class NewtonRod:
    """A clamped straight rod along +x in Newton (SI units), root body kinematic."""

    def __init__(self, segments, damping_time=0.3):
        import newton
        import warp as wp

        sec = section()
        self.h = LENGTH_MM / segments
        n_bodies = segments + 1
        length = self.h * n_bodies
        # devicesim's units (mm, g, s; force in uN): Newton's rod is unit-agnostic without
        # gravity, and in SI the capsules' inertia (~6e-12 kg m^2) is raised to 1e-6 by
        # finalize's inertia validation, which slows the rod's dynamics by orders of magnitude
        self.ei = sec["EI"]
        self.gj = sec["GJ"]
        builder = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
        # the clamp joint sits at x = 0: the kinematic root capsule spans [-h, 0]
        rod = newton.Rod.create_straight(
            start=wp.vec3(-self.h, 0.0, 0.0),
            direction=wp.vec3(1.0, 0.0, 0.0),
            length=length,
            segment_count=n_bodies,
            radius=sec["radius"],
            stretch_rigidity=sec["EA"],
            shear_rigidity=sec["kGA"],
            bend_rigidity=self.ei,
            twist_rigidity=self.gj,
        )
        k_bend = self.ei / self.h
        k_twist = self.gj / self.h
        cfg = newton.ModelBuilder.ShapeConfig(density=sec["density"])
        bodies, _ = builder.add_rod(
            rod=rod,
            cfg=cfg,
            bend_damping=damping_time * k_bend,
            twist_damping=damping_time * k_twist,
            label="beam",
        )
        self.bodies = list(bodies)
        root = self.bodies[0]
        builder.body_mass[root] = 0.0
        builder.body_inv_mass[root] = 0.0
        builder.body_inertia[root] = wp.mat33(0.0)
        builder.body_inv_inertia[root] = wp.mat33(0.0)
        builder.color()
        self.model = builder.finalize(device="cpu")
        self.solver = newton.solvers.SolverVBD(self.model, iterations=20)
        self.s0, self.s1 = self.model.state(), self.model.state()
        self.control = self.model.control()
        self.q_rest = self.s0.body_q.numpy().copy()
        self.wp = wp

    def tip_node(self):
        q = self.s0.body_q.numpy()[self.bodies[-1]]
        return q[:3] + _rotate(q[3:7], np.array([0.0, 0.0, 0.5 * self.h]))

    def run(self, seconds, dt, wrench=None, root_q=None):
        """Advance; ``wrench`` (6,) world (force, torque) on the last body's centre."""
        wp = self.wp
        f = np.zeros((self.model.body_count, 6), dtype=np.float32)
        if wrench is not None:
            f[self.bodies[-1]] = wrench
        f_wp = wp.array(f, dtype=wp.spatial_vector, device="cpu")
        if root_q is not None:
            for s in (self.s0, self.s1):
                bq = s.body_q.numpy()
                bq[self.bodies[0]] = root_q
                s.body_q.assign(bq)
        for _ in range(int(round(seconds / dt))):
            self.s0.clear_forces()
            self.s0.body_f.assign(f_wp)
            self.solver.step(self.s0, self.s1, self.control, None, dt)
            self.s0, self.s1 = self.s1, self.s0
        q = self.s0.body_q.numpy()
        if not np.all(np.isfinite(q)):
            raise RuntimeError("Newton rod went non-finite")
        return q


def newton_cantilever(segments, force_uN, seconds, dt):
    rod = NewtonRod(segments)
    f = force_uN
    # a force at the tip node = the force at the last body's centre plus its moment arm
    q_last = rod.q_rest[rod.bodies[-1]]
    arm = _rotate(q_last[3:7], np.array([0.0, 0.0, 0.5 * rod.h]))
    force = np.array([0.0, -f, 0.0])
    wrench = np.concatenate([force, np.cross(arm, force)])
    tip0 = rod.tip_node().copy()
    history = []
    t0 = time.perf_counter()
    for _ in range(8):
        rod.run(seconds / 8, dt, wrench)
        history.append(float(-(rod.tip_node() - tip0)[1]))
    return history, time.perf_counter() - t0


def newton_twist(segments, turn_rad, seconds, dt):
    rod = NewtonRod(segments)
    root = rod.q_rest[rod.bodies[0]].copy()
    qturn = np.array([math.sin(turn_rad / 2), 0.0, 0.0, math.cos(turn_rad / 2)])  # about +x
    ramp = 10
    for k in range(1, ramp + 1):  # turn the root over the first 10% of the time
        a = turn_rad * k / ramp
        qk = np.array([math.sin(a / 2), 0.0, 0.0, math.cos(a / 2)])
        rq = root.copy()
        rq[3:7] = _qmul(qk, root[3:7])
        rod.run(0.1 * seconds / ramp, dt, root_q=rq)
    rq = root.copy()
    rq[3:7] = _qmul(qturn, root[3:7])
    q = rod.run(0.9 * seconds, dt, root_q=rq)
    return _twist_deg(rod.q_rest[rod.bodies[-1]][3:7], q[rod.bodies[-1]][3:7])


def crosscheck(segments=20, newton_seconds=4.0, newton_dt=1e-3):
    sec = section()
    ei = sec["EI"]
    force = 0.01 * 3.0 * ei / LENGTH_MM**2
    analytic = force * LENGTH_MM**3 / (3.0 * ei)
    n, h = segments, LENGTH_MM / segments
    chain = force * h**3 * n * (n + 1) * (2 * n + 1) / (6.0 * ei)
    t0 = time.perf_counter()
    ds_defl = devicesim_cantilever(segments, force)
    ds_twist = devicesim_twist(segments, math.pi / 2)
    t_ds = time.perf_counter() - t0
    nw_hist, t_nw = newton_cantilever(segments, force, newton_seconds, newton_dt)
    t0 = time.perf_counter()
    nw_twist = newton_twist(segments, math.pi / 2, newton_seconds / 2, newton_dt)
    t_nw += time.perf_counter() - t0
    rows = [
        dict(
            case="cantilever tip deflection (mm)",
            analytic=analytic,
            devicesim=ds_defl,
            newton=nw_hist[-1],
            newton_discrete_chain=chain,
            devicesim_err_pct=100 * (ds_defl - analytic) / analytic,
            newton_err_pct=100 * (nw_hist[-1] - analytic) / analytic,
            newton_settling=nw_hist,
        ),
        dict(
            case="twist 90 deg at the clamp, tip twist (deg)",
            analytic=90.0,
            devicesim=ds_twist,
            newton=nw_twist,
            devicesim_err_pct=100 * (ds_twist - 90) / 90,
            newton_err_pct=100 * (nw_twist - 90) / 90,
        ),
    ]
    return dict(
        what="devicesim vs Newton SolverVBD rods vs analytic, free-space clamped rod",
        date=datetime.now(UTC).isoformat(timespec="seconds"),
        machine="CPU",
        setup=dict(
            length_mm=LENGTH_MM,
            segments=segments,
            EI_g_mm3_s2=ei,
            GJ=sec["GJ"],
            tip_force_uN=force,
            newton_seconds=newton_seconds,
            newton_dt=newton_dt,
            newton_iterations=20,
            newton_damping="bend/twist damping = 0.3 s x k (overdamped: quasi-static)",
        ),
        seconds=dict(devicesim=t_ds, newton=t_nw),
        rows=rows,
    )


def print_table(result):
    print("| case | analytic | devicesim | err | Newton VBD | err |")
    print("|---|---|---|---|---|---|")
    for r in result["rows"]:
        ds = "-" if r["devicesim"] is None else f"{r['devicesim']:.4g}"
        dse = "-" if r["devicesim_err_pct"] is None else f"{r['devicesim_err_pct']:+.2f}%"
        print(
            f"| {r['case']} | {r['analytic']:.4g} | {ds} | {dse} | {r['newton']:.4g} | "
            f"{r['newton_err_pct']:+.2f}% |"
        )
    c = result["rows"][0]
    print(
        f"Newton's discrete chain (rigid links, springs EI/h) predicts "
        f"{c['newton_discrete_chain']:.4g} mm; Newton's deflection over the run: "
        + ", ".join(f"{v:.4g}" for v in c["newton_settling"])
    )
    print(
        f"wall time: devicesim {result['seconds']['devicesim']:.1f} s, "
        f"Newton {result['seconds']['newton']:.1f} s"
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--segments", type=int, default=20)
    ap.add_argument("--newton-seconds", type=float, default=4.0)
    ap.add_argument("--newton-dt", type=float, default=1e-3)
    ap.add_argument("--json", default="docs/devicesim/newton_crosscheck.json")
    args = ap.parse_args(argv)
    import warp as wp

    wp.config.quiet = True
    result = crosscheck(args.segments, args.newton_seconds, args.newton_dt)
    result["command"] = "python tools/devicesim_newton_crosscheck.py " + " ".join(argv or [])
    print_table(result)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(result, indent=1))
    print("wrote", args.json)


if __name__ == "__main__":
    main()
