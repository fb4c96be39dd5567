"""Shared fixtures: the real stEVE benchmark patient (data/stEVE_bench_dualdevicenav) and curves."""

import json
from pathlib import Path

import numpy as np
import pytest

# shipped in the repository (data/stEVE_bench_dualdevicenav, MIT licence)
STEVE = (Path(__file__).resolve().parents[3] / "data" / "stEVE_bench_dualdevicenav"
         / "Centrelines_comb")


@pytest.fixture(scope="session")
def steve_dir() -> Path:
    assert STEVE.is_dir(), f"the stEVE benchmark centerlines are expected at {STEVE}"
    return STEVE


@pytest.fixture(scope="session")
def steve_tree(steve_dir):
    from endonav.vessel_builder.slicer import import_slicer

    return import_slicer(steve_dir)


def _write_curve(path: Path, points, radii, system="LPS", units="mm", radius=True) -> Path:
    """Write a minimal but valid Slicer markups curve file."""
    doc = {"@schema": "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/"
                      "Markups/Resources/Schema/markups-schema-v1.0.3.json#",
           "markups": [{"type": "Curve", "coordinateSystem": system, "coordinateUnits": units,
                        "controlPoints": [{"id": str(i + 1), "position": list(map(float, p))}
                                          for i, p in enumerate(np.asarray(points))],
                        "measurements": ([{"name": "Radius", "units": "mm",
                                           "controlPointValues": list(map(float, radii))}]
                                         if radius else [])}]}
    path.write_text(json.dumps(doc))
    return path


@pytest.fixture(scope="session")
def write_curve():
    """``write_curve(path, points, radii, system="LPS", units="mm", radius=True)``."""
    return _write_curve
