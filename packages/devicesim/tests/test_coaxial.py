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
