"""Analytic beam results that the discrete Cosserat rod must reproduce."""

import numpy as np
from devicesim_helpers import beam, settle
from scipy.integrate import quad, solve_bvp


def tip_under_load(n_vertices, length, force, steps=30, **spec):
    dv, model = beam(n_vertices, length, **spec)
    state = model.state()
    control = model.control()
    control.tip_force.assign(np.array([force], dtype=np.float32))
    settle(model, state, control, steps)
    x = state.positions.numpy()
    assert np.all(np.isfinite(x)) and state.fault.numpy()[0] == 0
    return dv, x[0]


def test_cantilever_small_deflection_matches_F_L3_over_3EI():
    length = 50.0
    dv, _ = beam()
    ei = dv.bending_stiffness
    force = 0.01 * 3.0 * ei / length**2  # tip deflection 1% of the length
    _, tip = tip_under_load(21, length, [0.0, -force, 0.0])
    analytic = force * length**3 / (3.0 * ei)
    assert abs(-tip[1] - analytic) / analytic < 0.02


def test_cantilever_with_a_soft_distal_section_matches_the_integral_of_the_moment():
    """A soft tip (DeviceSpec.soft_tip_*: EI x 0.1 over the distal 25 mm, back to the shaft's
    over 5 mm) under a small tip load F deflects by F * integral of u^2 / EI(u) du (unit-load
    method, u from the tip), here 2.1 times the uniform beam's F L^3 / (3 EI)."""
    length = 50.0
    soft = {"soft_tip_length": 25.0, "soft_tip_scale": 0.1, "soft_tip_ramp": 5.0}
    dv, _ = beam(41, length, **soft)
    ei = dv.bending_stiffness
    force = 0.004 * 3.0 * ei / length**2
    _, tip = tip_under_load(41, length, [0.0, -force, 0.0], steps=40, **soft)
    analytic = force * quad(lambda u: u * u / (ei * dv.stiffness_scale(u)), 0.0, length,
                            points=[25.0, 30.0])[0]
    assert analytic / (force * length**3 / (3.0 * ei)) > 2.0
    assert abs(-tip[1] - analytic) / analytic < 0.03


def elastica_tip(load_parameter):
    """Clamped-free elastica under a dead tip load P (theta'' = -P/EI cos theta), shooting-free
    collocation with scipy; returns the tip (x, y) / L, y downwards positive."""
    k = load_parameter  # P L^2 / EI

    def rhs(s, y):
        theta, kappa, xx, yy = y
        return np.vstack([kappa, -k * np.cos(theta), np.cos(theta), np.sin(theta)])

    def bc(ya, yb):
        return np.array([ya[0], yb[1], ya[2], ya[3]])

    s = np.linspace(0.0, 1.0, 200)
    guess = np.zeros((4, s.size))
    guess[2] = s
    sol = solve_bvp(rhs, bc, s, guess, tol=1e-8, max_nodes=100000)
    assert sol.success
    return sol.y[2, -1], sol.y[3, -1]


def test_large_deflection_matches_the_elastica():
    length = 50.0
    dv, _ = beam()
    ei = dv.bending_stiffness
    k = 3.0  # P L^2 / EI: the tip drops by about 0.6 L
    force = k * ei / length**2
    _, tip = tip_under_load(41, length, [0.0, -force, 0.0], steps=60)
    ref_x, ref_y = elastica_tip(k)
    assert ref_y > 0.5  # a genuinely large deflection
    err = np.hypot(tip[0] / length - ref_x, -tip[1] / length - ref_y) / np.hypot(ref_x, ref_y)
    assert err < 0.03, (tip / length, ref_x, ref_y)


def test_clamped_free_euler_buckling_load():
    """Below pi^2 EI / (4 L^2) a slightly perturbed column stays nearly straight; 5% above it
    buckles to a large deflection."""
    length = 50.0
    dv, _ = beam()
    ei = dv.bending_stiffness
    p_cr = np.pi**2 * ei / (4.0 * length**2)
    perturbation = 1e-4 * p_cr
    sway = {}
    for ratio in (0.95, 1.05):
        _, tip = tip_under_load(21, length, [-ratio * p_cr, -perturbation, 0.0], steps=150)
        sway[ratio] = -tip[1] / length
    # linear amplification below the load: 1e-4 * (L^2/(3 EI/ P_cr)) / (1 - 0.95) ~ 5e-4 L
    assert sway[0.95] < 0.01
    assert sway[1.05] > 0.1


def test_twisting_the_proximal_end_turns_the_tip_by_the_same_angle():
    length = 50.0
    dv, model = beam(21, length)
    state = model.state()
    control = model.control()
    turn = np.pi / 2
    control.rotation_speed.assign(np.array([turn / 0.5], dtype=np.float32))
    settle(model, state, control, 1, dt=0.5)  # 90 degrees in 0.5 s
    control.rotation_speed.assign(np.zeros(1, dtype=np.float32))
    settle(model, state, control, 20)
    q = state.orientations.numpy()[0]  # tip segment (x, y, z, w)
    # the tip's material d1 in the cross-section plane, against the clamp frame's d1
    w, v = q[3], q[:3]
    d1 = (w * w - v @ v) * np.array([1.0, 0, 0]) + 2 * (v @ [1.0, 0, 0]) * v \
        + 2 * w * np.cross(v, [1.0, 0, 0])
    q0 = model.env_insertion_frame.numpy()[0]
    w0, v0 = q0[3], q0[:3]
    d1_0 = (w0 * w0 - v0 @ v0) * np.array([1.0, 0, 0]) + 2 * (v0 @ [1.0, 0, 0]) * v0 \
        + 2 * w0 * np.cross(v0, [1.0, 0, 0])
    angle = np.arccos(np.clip(d1 @ d1_0, -1, 1))
    assert abs(angle - turn) < np.radians(1.0)
    assert abs(state.rotation.numpy()[0] - turn) < 1e-5
