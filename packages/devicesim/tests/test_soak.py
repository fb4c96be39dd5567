"""Containment soak in the default suite: thousands of random-action control steps over three
synthetic patients (issue 3's "no non-finite value and no vertex outside the lumen beyond a
stated tolerance"). Faulted environments (a segment torn beyond 1.5x: the known failure when a
tip is pushed head-on into the wall, devicesim README "Soak") are flagged, reset and counted;
the count is bounded so that a regression shows."""

import numpy as np
import pytest

from endonav.devicesim.soak import load_trees, soak

TOLERANCE_MM = 0.2  # vertex beyond its device radius, brute-force distance (measured 0.086)
# a point along a segment (3 per segment; not the wire's segments carried inside the catheter,
# whose chords cross the catheter's own bends), with the crease points (ninth session)
SEGMENT_TOLERANCE_MM = 0.35  # 12-seed soak (sim_soak.py): 0.31 at worst


@pytest.fixture(scope="module")
def trees():
    return load_trees([0, 1, 2])


@pytest.mark.parametrize("devices, steps, max_faults", [
    ("wire", 800, 4),            # 2400 env-steps; measured 1 (5 before the length limits)
    ("wire+catheter", 300, 8),   # 900 env-steps; measured 1 (seventh session), 4 earlier
])
def test_random_soak_stays_in_the_lumen_and_finite(trees, devices, steps, max_faults):
    lines = []
    res = soak(trees, steps, envs_per_patient=1, devices=devices, device="cpu", seed=0,
               check_every=5, log=lines.append)
    assert res["envs"] * steps >= 900
    assert res["nonfinite_faults"] == 0, lines
    assert res["max_penetration_mm"] < TOLERANCE_MM, res["worst"]
    assert res["max_segment_penetration_mm"] < SEGMENT_TOLERANCE_MM, res["worst_segment"]
    if res["worst"] is not None:  # some vertex touched the wall: where
        assert res["worst"]["device"] in {"guidewire_0035", "mp_catheter_0441"}
        assert res["worst"]["carried"] in (False, devices == "wire+catheter")
    print(devices, "faults", res["faults"], "of", res["envs"] * steps, "worst mm",
          round(res["max_penetration_mm"], 4), "segment",
          round(res["max_segment_penetration_mm"], 4), "s/step",
          round(res["seconds_per_control_step"], 4))
    assert res["faults"] <= max_faults, lines
    lo, hi = res["inserted_range_mm"]
    assert np.isfinite(lo) and hi - lo > 100.0  # the soak did travel
