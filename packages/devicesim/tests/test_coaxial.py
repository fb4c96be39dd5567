"""The guidewire inside the catheter: one combined rod where both are inside."""

import numpy as np
from devicesim_helpers import settle

from endonav.devicesim import GUIDEWIRE_0035, MP_CATHETER_0441, ModelBuilder, reset_envs


def catheter_tip_turning(wire_inserted, catheter_inserted=100.0):
    """Angle (deg) between the catheter's distal segment and its shaft 40 mm from the tip,
    settled in free space with the wire inserted by ``wire_inserted``."""
    b = ModelBuilder([GUIDEWIRE_0035, MP_CATHETER_0441], friction=0.0)
    b.add_free_envs(1, insertion_direction=(1.0, 0.0, 0.0))
    model = b.finalize("cpu")
    state = model.state(reset=False)
    reset_envs(model, state, inserted_length=[wire_inserted, catheter_inserted])
    control = model.control()
    settle(model, state, control, steps=20, dt=0.2)
    assert state.fault.numpy()[0] == 0
    x = state.positions.numpy()
    u = state.material_coords.numpy()
    cat = model.device_slice(1)
    xc, uc = x[cat], u[cat]
    tip = xc[0] - xc[1]
    k = int(np.searchsorted(uc, 40.0))
    shaft = xc[k] - xc[k + 1]
    cos = tip @ shaft / (np.linalg.norm(tip) * np.linalg.norm(shaft))
    wire = x[model.device_slice(0)]
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))), wire, xc, uc


def test_the_catheter_tip_straightens_as_the_wire_is_advanced_inside_it():
    ei_c = MP_CATHETER_0441.bending_stiffness
    ei_w = GUIDEWIRE_0035.bending_stiffness
    # wire tip 50 mm behind the catheter tip: the catheter keeps its own 40 degree curve
    behind, _, _, _ = catheter_tip_turning(50.0)
    assert abs(behind - 40.0) < 2.0
    # wire 10 and 30 mm past the catheter tip: its straight shaft fills the curve, and two
    # rods on one centreline settle at the stiffness-weighted rest curvature (20 degrees
    # here: the catalogue's wire and catheter are equally stiff)
    expect = 40.0 * ei_c / (ei_c + ei_w)
    for wire_inserted in (110.0, 130.0):
        through, _, _, _ = catheter_tip_turning(wire_inserted)
        assert abs(through - expect) < 0.05 * expect
    # and the wire lies on the catheter's centreline where both are inside
    _, wire, xc, uc = catheter_tip_turning(130.0)
    assert np.all(np.isfinite(wire))
    inside = wire[-60:]  # proximal wire vertices, all inside the catheter
    d = np.min(np.linalg.norm(inside[:, None] - xc[None], axis=2), axis=1)
    assert d.max() < 8.0  # on a catheter chord (vertex spacing up to 8 mm)


def test_wire_and_catheter_pushed_round_a_bend_stay_in_the_lumen_and_together():
    """Both pushed at 40 mm/s round the 90 degree bend, then the wire alone leads on."""
    from devicesim_helpers import bend_tube

    from endonav.devicesim import SolverCosseratDirect, TubeSet

    pts, radii = bend_tube()
    tube = TubeSet.from_polyline(pts, radii)
    b = ModelBuilder([GUIDEWIRE_0035, MP_CATHETER_0441], initial_inserted=[25.0, 20.0],
                     friction=0.1)
    b.add_envs([b.add_vasculature(tube)])
    model = b.finalize("cpu")
    state = model.state()
    control = model.control()
    solver = SolverCosseratDirect(model)
    worst = 0.0
    for step in range(24):
        speed = [40.0, 40.0] if step < 16 else [40.0, 0.0]  # catheter parks at ~105 mm
        control.translation_speed.assign(np.array(speed, np.float32))
        solver.step(state, state, control)
        assert state.fault.numpy()[0] == 0
        x = state.positions.numpy()
        for d, dv in enumerate(model.devices):
            worst = max(worst, (tube.signed_distance(x[model.device_slice(d)])
                                + dv.radius).max())
    assert worst < 0.05
    wire_len, cat_len = state.inserted_length.numpy()
    assert wire_len > cat_len + 30.0  # the wire leads out of the catheter
    # where both are inside, the wire rides on the catheter's centreline (its chords)
    x = state.positions.numpy()
    u = state.material_coords.numpy()
    wire, cat = x[model.device_slice(0)], x[model.device_slice(1)]
    inside = (wire_len - u[model.device_slice(0)]) < cat_len - 1.0
    a, e = cat[:-1], cat[1:] - cat[:-1]
    t = np.clip(np.einsum("wsk,sk->ws", wire[inside][:, None] - a[None], e)
                / np.einsum("sk,sk->s", e, e)[None], 0.0, 1.0)
    gap = np.linalg.norm(wire[inside][:, None] - (a[None] + t[..., None] * e[None]), axis=2)
    assert inside.sum() > 50 and gap.min(axis=1).max() < 1e-3
