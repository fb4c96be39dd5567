"""USD episode export: time-sampled device curves that read back exactly."""

import numpy as np
import pytest
from devicesim_helpers import bend_tube

from endonav.devicesim import (
    GUIDEWIRE_0035,
    MP_CATHETER_0441,
    ModelBuilder,
    SolverCosseratDirect,
    TubeSet,
)
from endonav.devicesim.usd_episode import read_episode, write_episode


def short_episode(steps=4):
    pts, radii = bend_tube()
    tube = TubeSet.from_polyline(pts, radii)
    b = ModelBuilder([GUIDEWIRE_0035, MP_CATHETER_0441], initial_inserted=[25.0, 20.0])
    b.add_envs([b.add_vasculature(tube)])
    model = b.finalize("cpu")
    state, control = model.state(), model.control()
    control.translation_speed.assign(np.array([40.0, 30.0], np.float32))
    solver = SolverCosseratDirect(model)
    frames = []
    for _ in range(steps):
        solver.step(state, state, control)
        x = state.positions.numpy()
        frames.append([x[model.device_slice(d)].copy() for d in range(model.n_devices)])
    return model, tube, frames


@pytest.mark.parametrize("suffix", [".usda", ".usdc"])
def test_episode_round_trips_every_time_sample_exactly(tmp_path, suffix):
    from pxr import Usd, UsdGeom

    model, tube, frames = short_episode()
    path = write_episode(
        tmp_path / f"ep{suffix}", frames, model.devices, vasculature=tube, vertices=True
    )
    back = read_episode(path)
    assert back["fps"] == 7.5
    assert back["times"] == [0.0, 1.0, 2.0, 3.0]
    assert set(back["devices"]) == {"guidewire_0035", "mp_catheter_0441"}
    for d, dv in enumerate(model.devices):
        got = back["devices"][dv.name]
        want = np.stack([f[d] for f in frames]).astype(np.float32)
        assert got["positions"].shape == (4, dv.n_vertices, 3)
        assert np.array_equal(got["positions"], want)
        assert got["outer_diameter"] == dv.outer_diameter
    # the frames differ (the devices moved), so the samples are not one value repeated
    assert not np.array_equal(frames[0][0], frames[-1][0])
    stage = Usd.Stage.Open(str(path))
    assert stage.GetEndTimeCode() == 3 and UsdGeom.GetStageMetersPerUnit(stage) == 0.001
    wire = UsdGeom.BasisCurves.Get(stage, "/Episode/Devices/guidewire_0035")
    assert list(wire.GetWidthsAttr().Get()) == [pytest.approx(GUIDEWIRE_0035.outer_diameter)]
    assert list(wire.GetCurveVertexCountsAttr().Get()) == [GUIDEWIRE_0035.n_vertices]
    dots = UsdGeom.Points.Get(stage, "/Episode/Devices/guidewire_0035_vertices")
    assert np.array_equal(np.asarray(dots.GetPointsAttr().Get(2)), frames[2][0].astype(np.float32))
    lumen = UsdGeom.BasisCurves.Get(stage, "/Episode/Vasculature/Centerlines")
    assert len(lumen.GetCurveVertexCountsAttr().Get()) == tube.n_segments
    assert np.allclose(np.asarray(lumen.GetWidthsAttr().Get())[:2], 2 * tube.r0[0])


def test_bad_episode_input_gets_a_named_error(tmp_path):
    model, tube, frames = short_episode(steps=2)
    with pytest.raises(ValueError, match=r"bad\.txt.*extension"):
        write_episode(tmp_path / "bad.txt", frames, model.devices)
    broken = [list(f) for f in frames]
    broken[1][0] = broken[1][0].copy()
    broken[1][0][3] = np.nan
    with pytest.raises(ValueError, match=r"guidewire_0035.*non-finite.*frame 1"):
        write_episode(tmp_path / "nan.usda", broken, model.devices)
    with pytest.raises(ValueError, match="frame 1 has 1 devices"):
        write_episode(tmp_path / "short.usda", [frames[0], frames[1][:1]], model.devices[:2])
    with pytest.raises(FileNotFoundError, match="missing.usda"):
        read_episode(tmp_path / "missing.usda")
