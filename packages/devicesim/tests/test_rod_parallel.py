"""The two-sided block elimination of the "blocks" rod solver against a dense solve."""

import dataclasses

import numpy as np
import warp as wp
from devicesim_helpers import bend_tube

from endonav.devicesim import GUIDEWIRE_0035, MP_CATHETER_0441, ModelBuilder, TubeSet
from endonav.devicesim import rod_kernels as rk
from endonav.devicesim import rod_parallel as rp


def test_twisted_elimination_solves_random_block_tridiagonal_systems():
    """twisted_sweep + twisted_back solve A dlambda = D for symmetric positive definite
    block-tridiagonal A (6x6 blocks) of every rod, whatever the parity of its row count
    (2, 3, 4 and 7 segments), to float64 round-off (lambda += dlambda is apply_updates')."""
    tube = TubeSet.from_polyline(*bend_tube())
    rng = np.random.default_rng(3)
    for n_a, n_b in ((3, 4), (5, 8)):
        devs = [dataclasses.replace(GUIDEWIRE_0035, n_vertices=n_a),
                dataclasses.replace(MP_CATHETER_0441, n_vertices=n_b)]
        b = ModelBuilder(devs)
        b.add_envs([b.add_vasculature(tube)] * 2)
        m = b.finalize("cpu")
        n_seg = m.n_envs * m.segments_per_env
        diag = np.zeros((n_seg, 6, 6))
        upper = np.zeros((n_seg, 6, 6))
        rhs = rng.normal(size=(n_seg, 6))
        rods = []
        for e in range(m.n_envs):
            for d, dv in enumerate(devs):
                ns = dv.n_vertices - 1
                sb = e * m.segments_per_env + int(m.dev.segment_offset.numpy()[d])
                for j in range(ns):
                    g = rng.normal(size=(6, 6))
                    diag[sb + j] = g @ g.T + 14.0 * np.eye(6)
                    if j + 1 < ns:
                        upper[sb + j] = rng.normal(size=(6, 6))
                rods.append((sb, ns))
        arrays = [wp.array(a, dtype=t) for a, t in ((diag, wp.spatial_matrixd),
                                                    (upper, wp.spatial_matrixd),
                                                    (rhs, wp.spatial_vectord))]
        scratch = wp.zeros(n_seg, dtype=wp.spatial_matrixd)
        dlam = wp.zeros(n_seg, dtype=wp.spatial_vectord)
        p = rk.Params()
        p.coax_inner = -1
        p.coax_outer = -1
        fault = wp.zeros(m.n_envs, dtype=wp.int32)
        common = [m.layout, m.dev, p, fault, 0, *arrays, scratch]
        n_threads = 2 * m.n_envs * m.n_devices
        wp.launch(rp.twisted_sweep, n_threads, inputs=common, device="cpu")
        wp.launch(rp.twisted_back, n_threads, inputs=[*common, dlam], device="cpu")
        got = dlam.numpy()
        for sb, ns in rods:
            a = np.zeros((6 * ns, 6 * ns))
            for j in range(ns):
                a[6 * j:6 * j + 6, 6 * j:6 * j + 6] = diag[sb + j]
                if j + 1 < ns:
                    a[6 * j:6 * j + 6, 6 * j + 6:6 * j + 12] = upper[sb + j]
                    a[6 * j + 6:6 * j + 12, 6 * j:6 * j + 6] = upper[sb + j].T
            want = np.linalg.solve(a, rhs[sb:sb + ns].ravel()).reshape(ns, 6)
            np.testing.assert_allclose(got[sb:sb + ns], want, rtol=0, atol=1e-12)


def test_auto_picks_the_solver_measured_fastest_for_the_batch():
    """rod_solver="auto" (BENCHMARKS.md, H100): PCR up to pcr_max_envs on a GPU, the twisted
    block solver up to blocks_max_envs, Thomas above and always on the CPU; an explicit choice
    is kept."""
    from endonav.devicesim.solver import SolverConfig, choose_rod_solver

    auto = SolverConfig()
    picks = {n: choose_rod_solver(auto, n, cuda=True) for n in (1, 1024, 1025, 4096, 4097, 16384)}
    assert picks == {1: "pcr", 1024: "pcr", 1025: "blocks", 4096: "blocks", 4097: "thomas",
                     16384: "thomas"}
    assert {choose_rod_solver(auto, n, cuda=False) for n in (1, 4096, 16384)} == {"thomas"}
    assert choose_rod_solver(SolverConfig(rod_solver="pcr"), 16384, cuda=True) == "pcr"
    none = SolverConfig(pcr_max_envs=0, blocks_max_envs=0)
    assert choose_rod_solver(none, 1, cuda=True) == "thomas"


@wp.kernel
def _phase_rods_of(layout: rk.Layout, params: rk.Params, phase: int,
                   out: wp.array(dtype=wp.vec2i)):
    e, d = rk.phase_rod(layout, params, wp.tid(), phase)
    out[wp.tid()] = wp.vec2i(e, d)


def test_each_rod_solve_phase_launches_exactly_its_rods():
    """rod_kernels.phase_rod: with 3 devices per env and the coaxial inner device 1, phase 0
    lists every (env, device) once, phase 1 every one but device 1, phase 2 only device 1,
    in env order (one thread each: no idle lanes in the pair's two solves)."""
    layout = rk.Layout()
    layout.n_devices = 3
    params = rk.Params()
    params.coax_inner = 1
    params.coax_outer = 2
    n_envs = 4
    want = {0: [(e, d) for e in range(n_envs) for d in range(3)],
            1: [(e, d) for e in range(n_envs) for d in (0, 2)],
            2: [(e, 1) for e in range(n_envs)]}
    for phase, rods in want.items():
        out = wp.zeros(len(rods), dtype=wp.vec2i, device="cpu")
        wp.launch(_phase_rods_of, len(rods), inputs=[layout, params, phase, out], device="cpu")
        assert [tuple(int(v) for v in r) for r in out.numpy()] == rods


@wp.kernel
def _active_rows(params: rk.Params, slaved: wp.array(dtype=wp.int32), d: int, n: int,
                 out: wp.array(dtype=wp.int32)):
    out[0] = rk.active_rows(params, slaved, d, 0, n)


def test_the_inner_devices_solve_stops_after_its_last_free_vertex():
    """``active_rows``: the Thomas solve of a coaxial pair's inner device covers rows 0..f, f
    its last vertex not carried inside the outer one (row j couples vertices j, j+1 and
    frames j, j+1, so every row past f is immobile and decoupled); every row of any other
    device. Patterns of 7 vertices (6 rows), 1 = carried."""
    params = rk.Params()
    params.coax_inner = 0
    cases = [([0, 0, 0, 1, 1, 1, 1], 0, 3), ([0] * 7, 0, 6), ([1] * 7, 0, 0),
             ([0, 1, 1, 0, 1, 1, 1], 0, 4), ([0, 0, 0, 0, 0, 0, 1], 0, 6),
             ([0, 0, 0, 1, 1, 1, 1], 1, 6)]
    for pattern, d, rows in cases:
        out = wp.zeros(1, dtype=wp.int32)
        wp.launch(_active_rows, 1, inputs=[params, wp.array(pattern, dtype=wp.int32), d, 7,
                                           out])
        assert int(out.numpy()[0]) == rows, (pattern, d)
