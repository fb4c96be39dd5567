"""Small builders shared by the tests: straight beams in free space and tubes."""

from dataclasses import replace

import numpy as np

from endonav.devicesim import GUIDEWIRE_0035, ModelBuilder, SolverConfig, SolverCosseratDirect


def beam(n_vertices=21, length=50.0, tip_arcs=(), friction=0.0, **spec):
    """A clamped guidewire-section beam of the given free length along +x, no wall (``spec``:
    more DeviceSpec fields)."""
    dv = replace(GUIDEWIRE_0035, name="beam", tip_arcs=tip_arcs, n_vertices=n_vertices,
                 min_inserted_length=1.0, **spec)
    b = ModelBuilder([dv], initial_inserted=[length], uniform_spacing=True, friction=friction)
    b.add_free_envs(1, insertion_direction=(1.0, 0.0, 0.0))
    model = b.finalize("cpu")
    return dv, model


def settle(model, state, control, steps, dt=0.5, substeps=10, iterations=2, damping=50.0):
    """Quasi-static relaxation: large substeps make each one close to a static solve."""
    solver = SolverCosseratDirect(model, SolverConfig(substeps=substeps, iterations=iterations,
                                                      damping=damping, angular_damping=damping))
    for _ in range(steps):
        solver.step(state, state, control, dt=dt)
    return state


def bend_tube(radius=3.0):
    """Straight 40 mm, a 90 degree bend of centreline radius 30 mm, straight 90 mm (in xy)."""
    pts = [[x, 0.0, 0.0] for x in np.arange(0.0, 40.0, 1.0)]
    for a in np.linspace(0.0, np.pi / 2, 48):
        pts.append([40.0 + 30.0 * np.sin(a), 30.0 - 30.0 * np.cos(a), 0.0])
    pts += [[70.0, y, 0.0] for y in np.arange(31.0, 120.0, 1.0)]
    pts = np.array(pts)
    return pts, np.full(len(pts), radius)
