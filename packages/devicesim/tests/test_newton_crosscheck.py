"""devicesim's rod against Newton's own rods (add_rod + SolverVBD) and the analytic cantilever.

Marked slow (``python3 tools/dev.py test --slow``): Newton's VBD kernels take about a minute
to compile on a cold Warp cache on the 2-core CPU, and the converged Newton cantilever alone
takes ~20 s warm. The full table (20 segments) is ``tools/devicesim_newton_crosscheck.py``.
"""

import math
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[3] / "tools"))

pytestmark = pytest.mark.slow


def test_cantilever_and_twist_agree_with_newton_and_the_analytic_values():
    import devicesim_newton_crosscheck as nc

    segments = 10
    sec = nc.section()
    ei = sec["EI"]
    force = 0.01 * 3.0 * ei / nc.LENGTH_MM**2
    analytic = force * nc.LENGTH_MM**3 / (3.0 * ei)
    h = nc.LENGTH_MM / segments
    chain = force * h**3 * segments * (segments + 1) * (2 * segments + 1) / (6.0 * ei)

    ours = nc.devicesim_cantilever(segments, force)
    assert abs(ours - analytic) / analytic < 0.02

    history, _ = nc.newton_cantilever(segments, force, seconds=2.0, dt=2e-3)
    newton = history[-1]
    # settled: the last two samples (0.25 s apart) agree
    assert abs(history[-1] - history[-2]) < 1e-3 * newton
    # Newton's rigid-link chain is exact for its own discretisation (springs EI / h, the
    # clamp a full joint): F h^3 n (n + 1) (2n + 1) / (6 EI), +15.5% over F L^3 / 3EI at n = 10
    assert abs(newton - chain) / chain < 0.01
    assert abs(newton - analytic) > 5 * abs(ours - analytic)

    assert abs(nc.devicesim_twist(segments, math.pi / 2) - 90.0) < 1.0
    assert abs(nc.newton_twist(segments, math.pi / 2, seconds=1.0, dt=2e-3) - 90.0) < 1.0
