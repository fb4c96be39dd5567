"""Wall loads (SolverCosseratDirect.wall_loads) against a load known in closed form."""

from dataclasses import replace

import numpy as np
import pytest
import warp as wp

from endonav.devicesim import GUIDEWIRE_0035, ModelBuilder, SolverConfig, SolverCosseratDirect
from endonav.devicesim.vessels import TubeSet

LENGTH = 100.0
GAP = 0.3  # mm between the wire and the wall when on the tube's axis
G = 98_100.0  # mm/s^2 (10 g): the wire sags onto the wall within a few steps


def _wire_in_a_horizontal_tube(device="cpu"):
    """A straight clamped wire section of LENGTH mm (1.25 mm segments) on the axis of a long
    straight tube along +x, gravity along -y; and the same wire in free space."""
    dv = replace(GUIDEWIRE_0035, name="rod", tip_arcs=(), n_vertices=81, min_inserted_length=1.0)
    pts = np.stack([np.linspace(0.0, 130.0, 131), np.zeros(131), np.zeros(131)], 1)
    b = ModelBuilder([dv], initial_inserted=[LENGTH], uniform_spacing=True, friction=0.0,
                     gravity=(0.0, -G, 0.0))
    tube = TubeSet.from_polyline(pts, np.full(len(pts), dv.radius + GAP))
    b.add_envs([b.add_vasculature(tube)])
    b.add_free_envs(1)
    return dv, b.finalize(device)


def test_the_free_end_of_a_wire_lying_on_the_wall_presses_with_its_weight():
    """The wire sags onto the bottom of the tube: a clamped beam at height GAP over a rigid
    floor is suspended over (72 EI GAP / w)^(1/4) ~ 22 mm (w its weight per mm) and lies on
    the floor beyond. There the beam is straight, so the floor carries exactly the weight,
    and the distal piece (vertices 0-2, 3.125 mm of wire) presses with its own weight; in
    free space nothing touches."""
    dv, model = _wire_in_a_horizontal_tube()
    mpl = float(model.dev.mass_per_length.numpy()[0])  # g/mm, as the solver weighs it
    w = mpl * G
    assert (72.0 * dv.bending_stiffness * GAP / w) ** 0.25 < 0.5 * LENGTH
    state, control = model.state(), model.control()
    solver = SolverCosseratDirect(model, SolverConfig())
    for _ in range(30):
        solver.step(state, state, control)
    assert state.fault.numpy().tolist() == [0, 0]
    loads = solver.wall_loads(state, control, window=3.0)
    tip, peak, total = loads.tip.numpy(), loads.peak.numpy(), loads.total.numpy()
    expected = w * 3.125
    assert abs(tip[0] - expected) / expected < 0.05, (tip[0], expected)
    assert total[0] >= peak[0] >= tip[0] > 0.0
    assert 0.0 <= loads.penetration.numpy()[0] < 0.2  # mm
    assert tip[1] == peak[1] == total[1] == loads.penetration.numpy()[1] == 0.0


def test_a_wire_clear_of_the_wall_reports_zero_load():
    _, model = _wire_in_a_horizontal_tube()
    model = replace(model, gravity=(0.0, 0.0, 0.0))
    state, control = model.state(), model.control()
    solver = SolverCosseratDirect(model, SolverConfig())
    for _ in range(3):
        solver.step(state, state, control)
    loads = solver.wall_loads(state, control)
    for arr in (loads.peak, loads.total, loads.tip, loads.penetration):
        assert np.all(arr.numpy() == 0.0)


def test_wall_loads_rejects_bad_arguments():
    _, model = _wire_in_a_horizontal_tube()
    solver = SolverCosseratDirect(model, SolverConfig())
    with pytest.raises(ValueError, match="window"):
        solver.wall_loads(model.state(), model.control(), window=0.0)
    with pytest.raises(ValueError, match="dt"):
        solver.wall_loads(model.state(), model.control(), dt=float("nan"))


@pytest.mark.skipif(not wp.is_cuda_available(), reason="needs a CUDA device")
def test_the_gpu_reports_the_cpu_loads():
    """The sagging wire on a GPU (its rod solver there: "pcr", whose update adds the wall
    hold's share in rod_parallel.apply_updates) reports the CPU's wall loads."""
    out = {}
    for device in ("cpu", "cuda:0"):
        _, model = _wire_in_a_horizontal_tube(device)
        state, control = model.state(), model.control()
        solver = SolverCosseratDirect(model, SolverConfig())
        for _ in range(30):
            solver.step(state, state, control)
        loads = solver.wall_loads(state, control, window=3.0)
        out[device] = {k: getattr(loads, k).numpy().copy()
                       for k in ("peak", "total", "tip", "penetration")}
        assert state.fault.numpy().tolist() == [0, 0]
    # the distal piece lies straight on the floor on both; the suspended span's contact
    # pattern may differ with the solvers' round-off, so the sums are compared loosely
    assert np.allclose(out["cuda:0"]["tip"], out["cpu"]["tip"], rtol=0.01, atol=1.0), out
    for k in ("peak", "total"):
        assert np.allclose(out["cuda:0"][k], out["cpu"][k], rtol=0.1, atol=1.0), (k, out)
    assert np.allclose(out["cuda:0"]["penetration"], out["cpu"]["penetration"], atol=0.05)
