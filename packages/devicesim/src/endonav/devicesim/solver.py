"""The solver: advances every environment by one control step, with substeps.

Per substep (each line one kernel launch over all environments):
  1. advance_and_resample  push/pull and twist the proximal end; place the vertices on the
                           new inserted length (densest at the tips)
  2. predict               explicit prediction of positions and orientations, damping
  3. repeat ``iterations`` times:
       solve_rods          direct block-tridiagonal XPBD solve of each rod (or, with
                           SolverConfig.rod_solver "pcr"/"blocks", rod_parallel's
                           assemble_blocks, then pcr_level x ceil(log2 N) + pcr_finish
                           or twisted_sweep + twisted_back, then apply_updates)
       find_contacts       planes for points that came near the wall during the solve
       contain_vertices    vessel wall + Coulomb friction
       contain_midpoints   (even, odd) segments may not cut the wall either (their
                           midpoints, more points on long segments: chord_points),
                           then each vertex they moved back behind its own plane
       (with a coaxial pair: solve_rods for the catheter, carry_inner, solve_rods for
       the wire's free part)
       carry_inner         the wire inside the catheter rides on its centreline (one
                           combined rod there; also once before the first iteration)
  4. restore_lengths       (length_passes > 0) segment-length limits one thread per rod,
                           then find_contacts (only the moved points), contain_vertices,
                           contain_midpoints, carry_inner again
  5. update_velocities     v = dx / dt, omega from dq; fault flags (non-finite, speed,
                           stretch beyond max_substep_stretch)
After the last substep: check_stretch (stretch at or beyond max_stretch flags the env).

The launch sequence is fixed, so ``capture_graph`` can record a whole control step.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor, wait
from dataclasses import dataclass

import numpy as np
import warp as wp

from endonav.devicesim import contact_kernels as ck
from endonav.devicesim import rod_kernels as rk
from endonav.devicesim import rod_parallel as rp
from endonav.devicesim.model import Control, Model, State, env_slice

CONTROL_DT = 1.0 / 7.5  # paper: about 7.5 Hz control
GRAPHS_KEPT = 4  # CPU step graphs kept per solver (one per State, Control and dt seen last)


@dataclass(frozen=True)
class SolverConfig:
    substeps: int = 20
    iterations: int = 2
    damping: float = 10.0  # 1/s on linear velocity (blood)
    angular_damping: float = 50.0  # 1/s
    max_speed: float = 1.0e4  # mm/s: a vertex faster than this flags its environment
    # segment length / rest length: at or beyond max_stretch at the end of a control step, or
    # max_substep_stretch inside it, flags the environment. A tip vertex projected back out
    # of the wall stretches its segment to 1.5-3x for a substep or two, and the rod restores
    # it (README, Faults): flagging those at 1.5 reset healthy episodes. Sixth session: with
    # the damped step below, what is left at a step's end is such a transient on the wire's
    # free part (1.5-2.3x on 6% of the scripted pair's A2L env-steps); 2.5 lets those run on
    max_stretch: float = 2.5
    max_substep_stretch: float = 4.0
    # how strongly a vertex touching the wall is held along the wall normal inside the rod
    # solve (constraint filtering: inverse mass w (I - beta n n^T)); 1.0 made the linearised
    # system blow up at the first contact, 0.9 measured best (README, Wall)
    contact_filter: float = 0.9
    # the hold of the inner device of a coaxial pair (the wire) where it differs (None: the
    # same). Its free part beyond the catheter is a short lever for which a stiff hold is
    # still well conditioned: 0.999 made the scripted pair's A2 episodes last 4.4 s before
    # their fault instead of 0.8 s; with max_step and max_stretch 2.5 the default since the
    # sixth session (README, Faults: the three together took the pair's faults to ~0)
    inner_contact_filter: float | None = 0.999
    # s: after a reset a rod's rest shape moves from the shape it was laid in to its own over
    # this time (relax_envs; a laid rod springing back in one substep tore segments: README)
    shape_relax_time: float = 0.5
    # the per-rod linear solve: "thomas" (one thread per rod assembles, eliminates and applies,
    # O(N): best on the CPU), "pcr" (parallel cyclic reduction, one thread per segment,
    # O(N log N): lower latency while the batch leaves the GPU idle; rod_parallel.py),
    # "blocks" (assembly and update one thread per segment, the elimination a two-sided
    # block Thomas, two threads per rod, each half the rod), "twisted" (the same two-sided
    # elimination assembling its rows in registers as it goes, no 6x6 blocks through memory;
    # before the seventh session its CUDA module took minutes to compile) or "auto" (on a
    # CUDA device pcr up to pcr_max_envs environments, blocks up to blocks_max_envs, thomas
    # above; thomas on the CPU: choose_rod_solver). Same results to round-off (tested).
    rod_solver: str = "auto"
    # symmetric Gauss-Seidel sweeps of segment-length limits (+-5%) after the last wall
    # projection of each substep, then one more projection (contact_kernels.restore_lengths;
    # 0: none). The projection moves vertices one by one and left tip segments up to 3x (or
    # 0.36x) their length for a substep; 3 took the soak's wire faults from 5 to 1 per 2400
    # env-steps (README, Soak)
    length_passes: int = 3
    pcr_max_envs: int = 1024  # H100: pcr 1.3x (wire) and 1.05x (pair) faster at 1024 envs
    # H100, wire (fifth session): blocks 1.64x thomas at 4096 envs, 0.85x at 16,384
    blocks_max_envs: int = 4096
    # mm: the damped step. One rod solve is a Newton step of the linearised constraints; from
    # a bent, wall-pressed state it swung the coaxial wire's free tip 5-12 mm through the
    # wall in one iteration, and the projection back tore the tip segment. The inner
    # device's whole update (every dlambda) is scaled so that no vertex moves more than this
    # per solve (rod_kernels.rod_step_scale); the rest comes in the next iterations and
    # substeps (0.5 mm per 1/300 s is 150 mm/s, ~4x the fastest commanded push). Other rods
    # are not damped: on every rod it kept the quasi-static beam tests' solves from undoing
    # their large predictions (the beam tore). 0: off
    max_step: float = 0.5
    # how the Thomas solver applies its update: "inline" (the rod's thread walks the rod once
    # more, recomputing each row's Jacobians: best on the CPU), "parallel" (the rows'
    # Jacobian pieces are stored during the elimination and the update is applied one thread
    # per segment, as the twisted solvers do: the rod's serial chain loses its third pass) or
    # "auto" (parallel on a CUDA device, inline on the CPU). Same numbers either way (tested)
    thomas_apply: str = "auto"
    # threads per block of the kernels that run one (or two) threads per rod: solve_rods,
    # the twisted sweeps, advance_and_resample, restore_lengths, step_scales. 0: the largest
    # power of two from 32 to 256 that still gives every multiprocessor of the GPU a block
    # (Warp's default of 256 put 16,384 rods on 64 of an H100's 132 SMs, 4096 on 16)
    rod_block_dim: int = 0
    # the points of each segment kept inside the wall besides its ends: the midpoint, and on
    # a segment longer than twice chord_spacing (mm) 3, 7, ... evenly spaced ones, at most
    # chord_points (1, 3, 7 or 15). The shafts' segments are 5-8 mm long once 600-850 mm are
    # inserted, and a chord held at its ends and midpoint still cut a bend or a carina by up
    # to 1.8 mm between them (eighth session, README Soak); 1: the midpoint only
    chord_points: int = 3
    chord_spacing: float = 2.0
    # also keep each segment's crease point inside: where the nearest tube changes along it,
    # the point between where the two tubes are equally far (contact_kernels.find_creases):
    # evenly spaced chord points miss the inner corner of a junction or a sharp bend
    crease_points: bool = True
    # skip the wall query of a point whose last query, less lipschitz times the distance it
    # has moved since, still puts it beyond CONTACT_RANGE (contact_kernels.find_contacts):
    # the same planes for about half the queries of a navigating pair
    known_clearance: bool = True
    # CPU only: Warp runs a CPU launch on one thread, so a CPU model of several environments
    # is stepped as this many shards of environments (contiguous ranges, each replaying its
    # own step graph) on as many threads; every kernel works on one environment at a time,
    # so the states are the same bit for bit. 0: one per core this process may use (at most
    # OMP_NUM_THREADS where set; cpu_thread_count) and at most one per environment; 1: every
    # environment in one launch per kernel
    cpu_threads: int = 0

    def __post_init__(self) -> None:
        if self.rod_solver not in ("auto", "thomas", "pcr", "blocks", "twisted"):
            raise ValueError(f"SolverConfig: rod_solver = {self.rod_solver!r} must be 'auto', "
                             "'thomas', 'pcr', 'blocks' or 'twisted'")
        if self.thomas_apply not in ("auto", "inline", "parallel"):
            raise ValueError(f"SolverConfig: thomas_apply = {self.thomas_apply!r} must be 'auto', "
                             "'inline' or 'parallel'")
        if int(self.length_passes) < 0:
            raise ValueError("SolverConfig: length_passes must be >= 0")
        if int(self.cpu_threads) < 0:
            raise ValueError(f"SolverConfig: cpu_threads = {self.cpu_threads} must be >= 0 "
                             "(0: one per core)")
        if not (self.rod_block_dim == 0 or 32 <= self.rod_block_dim <= 1024):
            raise ValueError(f"SolverConfig: rod_block_dim = {self.rod_block_dim} must be 0 "
                             "(auto) or 32..1024")
        if self.chord_points not in (1, 3, 7, 15):
            raise ValueError(f"SolverConfig: chord_points = {self.chord_points} must be 1, 3, 7 "
                             "or 15 (the midpoint and 2^k - 1 evenly spaced points)")
        if not (math.isfinite(float(self.chord_spacing)) and self.chord_spacing > 0):
            raise ValueError(f"SolverConfig: chord_spacing = {self.chord_spacing!r} must be a "
                             "positive length in mm")
        for key in ("pcr_max_envs", "blocks_max_envs"):
            if int(getattr(self, key)) < 0:
                raise ValueError(f"SolverConfig: {key} must be >= 0")
        for key in ("substeps", "iterations"):
            if int(getattr(self, key)) < 1:
                raise ValueError(f"SolverConfig: {key} must be >= 1")
        for key in ("damping", "angular_damping", "max_speed", "max_stretch",
                    "max_substep_stretch", "shape_relax_time", "max_step"):
            v = float(getattr(self, key))
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"SolverConfig: {key} = {v!r} must be finite and >= 0")
        for key in ("contact_filter", "inner_contact_filter"):
            v = getattr(self, key)
            if v is not None and not (math.isfinite(float(v)) and 0.0 <= float(v) <= 1.0):
                raise ValueError(f"SolverConfig: {key} = {v!r} must be in [0, 1]")
        if not 1.0 < self.max_stretch <= self.max_substep_stretch:
            raise ValueError(f"SolverConfig: need 1 < max_stretch ({self.max_stretch}) <= "
                             f"max_substep_stretch ({self.max_substep_stretch})")


    @classmethod
    def from_overrides(cls, pairs) -> SolverConfig:
        """The defaults with ``KEY=VALUE`` strings applied (command lines: ``--solver
        contact_filter=0.99 substeps=30``); an unknown key or a bad value raises ValueError."""
        over = {}
        for kv in pairs or ():
            key, sep, val = str(kv).partition("=")
            if not sep or key not in cls.__dataclass_fields__:
                raise ValueError(f"SolverConfig: {kv!r} is not KEY=VALUE with KEY one of "
                                 f"{', '.join(cls.__dataclass_fields__)}")
            default = getattr(cls(), key)
            typ = float if default is None else type(default)
            try:
                if typ is bool:  # bool("0") is True
                    flag = {"1": True, "true": True, "0": False, "false": False}
                    if val.lower() not in flag:
                        raise ValueError
                    over[key] = flag[val.lower()]
                else:
                    over[key] = typ(val)
            except ValueError:
                raise ValueError(f"SolverConfig: {key} = {val!r} is not a {typ.__name__}") \
                    from None
        return cls(**over)


def choose_rod_solver(config: SolverConfig, n_envs: int, cuda: bool) -> str:
    """What ``rod_solver="auto"`` runs for ``n_envs`` environments (BENCHMARKS.md, H100): on a
    GPU the latency-bound small batches take PCR (one thread per segment), the middle sizes the
    two-sided block factorisation (two threads per rod), large ones Thomas (one thread per rod,
    O(N) work through registers); the CPU always takes Thomas (PCR was 6x slower there)."""
    if config.rod_solver != "auto":
        return config.rod_solver
    if not cuda:
        return "thomas"
    if n_envs <= config.pcr_max_envs:
        return "pcr"
    if n_envs <= config.blocks_max_envs:
        return "blocks"
    return "thomas"


def rod_block_dim(config: SolverConfig, n_threads: int, sm_count: int) -> int:
    """Threads per block for a per-rod kernel of ``n_threads`` threads on a GPU of
    ``sm_count`` multiprocessors (SolverConfig.rod_block_dim; 0 picks it): a rod's solve is
    one long serial chain, so the blocks should spread over every SM rather than fill a few."""
    if config.rod_block_dim:
        return int(config.rod_block_dim)
    block = 256
    while block > 32 and n_threads < block * max(sm_count, 1):
        block //= 2
    return block


def cpu_thread_count(config: SolverConfig) -> int:
    """The threads a CPU step may use: SolverConfig.cpu_threads, or for 0 the cores this
    process may run on, at most OMP_NUM_THREADS where that is set (Ray sets it to a task's
    CPUs, so parallel workers do not oversubscribe the machine)."""
    if config.cpu_threads:
        return int(config.cpu_threads)
    cores = (len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
             else os.cpu_count() or 1)
    omp = os.environ.get("OMP_NUM_THREADS", "").strip()
    if omp.isdigit() and int(omp) > 0:
        cores = min(cores, int(omp))
    return max(1, cores)


def kept_for(kept: list, key: tuple, make):
    """The value kept in ``kept`` (newest first, at most GRAPHS_KEPT of (state, control, dt,
    value)) for ``key`` = (state, control, dt), matched by identity; made by ``make()`` and
    kept if there is none (the oldest dropped)."""
    s, control, dt = key
    i = next((i for i, r in enumerate(kept)
              if r[0] is s and r[1] is control and r[2] == dt), None)
    if i is None:
        value = make()
        del kept[GRAPHS_KEPT - 1:]
        kept.insert(0, (s, control, dt, value))
    else:
        kept.insert(0, kept.pop(i))
    return kept[0][3]


@dataclass(frozen=True)
class WallLoads:
    """The wall's load on each rod after a step (``SolverCosseratDirect.wall_loads``), one
    entry per (env, device), env-major: the largest wall force on one piece of the rod (pieces
    of at least ``window`` mm from the tip), the sum over its touching pieces, the distal
    piece's (forces in g mm / s^2 = 1e-6 N), and the deepest vertex beyond the wall (mm, >=
    0)."""

    peak: wp.array
    total: wp.array
    tip: wp.array
    penetration: wp.array


class SolverCosseratDirect:
    """Cosserat rods by XPBD with a direct per-rod solve, wall contact and coaxial coupling."""

    def __init__(self, model: Model, config: SolverConfig | None = None) -> None:
        self.model = model
        self.config = config or SolverConfig()
        m = model
        with wp.ScopedDevice(m.device):
            nv = m.n_envs * m.vertices_per_env
            ns = m.n_envs * m.segments_per_env
            self._x = wp.zeros(nv, dtype=wp.vec3)
            self._v = wp.zeros(nv, dtype=wp.vec3)
            self._u = wp.zeros(nv, dtype=float)
            self._q = wp.zeros(ns, dtype=wp.quat)
            self._w = wp.zeros(ns, dtype=wp.vec3)
            self._x_prev = wp.zeros(nv, dtype=wp.vec3)
            self._moved = wp.zeros(nv, dtype=wp.int32)  # restore_lengths -> find_contacts
            self._q_prev = wp.zeros(ns, dtype=wp.quat)
            self._lam = wp.zeros(ns, dtype=wp.spatial_vectord)
            self._g = wp.zeros(ns, dtype=wp.spatial_matrixd)
            self._y = wp.zeros(ns, dtype=wp.spatial_vectord)
            self._contact_normal = wp.zeros(nv, dtype=wp.vec3)
            self._vertex_plane = wp.zeros(nv, dtype=wp.vec4)
            # chord_points planes per segment (find_contacts)
            self._segment_plane = wp.zeros(nv * self.config.chord_points, dtype=wp.vec4)
            self._crease_plane = wp.zeros(nv, dtype=wp.vec4)  # one crease point per segment
            self._crease_t = wp.zeros(nv, dtype=float)
            # nearest tube of each vertex and midpoint (find_contacts -> find_creases; -2: not
            # queried)
            self._vertex_tube = wp.full(nv, -2, dtype=wp.int32)
            self._mid_tube = wp.full(nv, -2, dtype=wp.int32)
            # the last query of each vertex and chord point: (position, clearance there);
            # clearance 0 (nothing known) to begin with (SolverConfig.known_clearance)
            self._vertex_known = wp.zeros(nv, dtype=wp.vec4)
            self._segment_known = wp.zeros(nv * self.config.chord_points, dtype=wp.vec4)
            self._slaved = wp.zeros(nv, dtype=wp.int32)
            # the wall's corrections of each vertex over a control step (wall_loads)
            self._wall_push = wp.zeros(nv, dtype=wp.vec3)
        self._rods = None  # (arrays, RodArrays) of the last solve (_rod_arrays)
        self._loads: WallLoads | None = None  # wall_loads' outputs
        cfg = self.config
        self.rod_solver = cfg.rod_solver
        if self.rod_solver == "auto":
            self.rod_solver = choose_rod_solver(cfg, m.n_envs, wp.get_device(m.device).is_cuda)
        cuda = wp.get_device(m.device).is_cuda
        self._sms = wp.get_device(m.device).sm_count if cuda else 1
        self._rod_block = rod_block_dim(cfg, m.n_envs * m.n_devices, self._sms)
        self._split_apply = self.rod_solver == "thomas" and (
            cfg.thomas_apply == "parallel" or (cfg.thomas_apply == "auto" and cuda))
        with wp.ScopedDevice(m.device):
            # per row: the Jacobian pieces the one-thread-per-segment update reads (a dummy of
            # one row where nothing reads them); per rod: the damped-step factor
            # (rp.step_scales, SolverConfig.max_step)
            rows = ns if (self._split_apply or self.rod_solver != "thomas") else 1
            self._jac = rk.RowJacobians()
            self._jac.js = wp.zeros(rows, dtype=wp.mat33d)
            self._jac.ba = wp.zeros(rows, dtype=wp.mat33d)
            self._jac.bb = wp.zeros(rows, dtype=wp.mat33d)
            self._jac.inv_l = wp.zeros(rows, dtype=wp.float64)
            self._scale = wp.ones(m.n_envs * m.n_devices, dtype=wp.float64)
        if self.rod_solver in ("pcr", "blocks", "twisted"):
            self._pcr_levels = max(1, math.ceil(math.log2(
                max(dv.n_vertices - 1 for dv in m.devices))))
            with wp.ScopedDevice(m.device):
                # two sets (ping-pong) of A, B, C, D, B^-1; "blocks" uses B, C, D of the first
                kinds = (wp.spatial_matrixd, wp.spatial_matrixd, wp.spatial_matrixd,
                         wp.spatial_vectord, wp.spatial_matrixd)
                used = ((lambda k, t: True) if self.rod_solver == "pcr"
                        else (lambda k, t: k == 0 and t in (1, 2, 3)))
                self._pcr = [tuple(wp.zeros(ns if used(k, t) else 1, dtype=kind)
                                   for t, kind in enumerate(kinds)) for k in range(2)]
        self._params_dt = None
        self._params = None
        # CPU: the step's captured graphs, newest first, as (state, control, dt, graph); a
        # few are kept so that a caller ping-ponging two States replays rather than recaptures
        self._recorded: list[tuple] = []
        # CPU: solvers of contiguous ranges of environments whose arrays are views of this
        # one's, stepped on threads (SolverConfig.cpu_threads); the State / Control views
        # they step, newest first, as (state, control, 0.0, [(state view, control view)])
        self._shards: list[SolverCosseratDirect] = []
        self._shard_views: list[tuple] = []
        self._pool: tuple[int, ThreadPoolExecutor] | None = None  # (process id, pool)
        threads = min(cpu_thread_count(cfg), m.n_envs)
        if not cuda and threads > 1:
            bounds = [m.n_envs * i // threads for i in range(threads + 1)]
            self._shards = [self._view(bounds[i], bounds[i + 1]) for i in range(threads)]

    @property
    def cpu_shards(self) -> int:
        """How many shards of environments (threads) a CPU step runs (1 on a GPU)."""
        return max(1, len(self._shards))

    def _view(self, lo: int, hi: int) -> SolverCosseratDirect:
        """A solver of environments ``lo:hi`` whose arrays are views of this one's (a
        one-item array is a placeholder nothing reads: shared)."""
        n = self.model.n_envs

        def view(a):
            return a if a.shape[0] == 1 else env_slice(a, n, lo, hi)

        child = object.__new__(SolverCosseratDirect)
        child.__dict__.update({k: view(v) if isinstance(v, wp.array) else v
                               for k, v in self.__dict__.items()})
        child.model = self.model.shard(lo, hi)
        child._range = (lo, hi)
        child._jac = rk.RowJacobians()
        for name in rk.RowJacobians.vars:
            setattr(child._jac, name, view(getattr(self._jac, name)))
        if hasattr(self, "_pcr"):
            child._pcr = [tuple(view(a) for a in arrays) for arrays in self._pcr]
        child._params, child._params_dt, child._rods = None, None, None
        child._recorded, child._shards, child._shard_views = [], [], []
        return child

    def params(self, dt_sub: float) -> rk.Params:
        if self._params_dt != dt_sub:
            p = rk.Params()
            p.dt = float(dt_sub)
            p.damping = self.config.damping
            p.angular_damping = self.config.angular_damping
            p.gravity = wp.vec3(*self.model.gravity)
            p.max_speed = self.config.max_speed
            p.max_stretch = self.config.max_substep_stretch
            p.contact_filter = self.config.contact_filter
            inner_hold = self.config.inner_contact_filter
            p.inner_contact_filter = (self.config.contact_filter if inner_hold is None
                                      else inner_hold)
            inner, outer = (self.model.coaxial[:2] if self.model.coaxial is not None
                            else (-1, -1))
            p.coax_inner = int(inner)
            p.coax_outer = int(outer)
            relax = self.config.shape_relax_time
            p.shape_rate = 1.0e9 if relax <= 0 else 1.0 / relax
            p.max_step = float(self.config.max_step)
            self._params, self._params_dt = p, dt_sub
        return self._params

    def step(self, state_in: State, state_out: State, control: Control,
             dt: float = CONTROL_DT) -> None:
        """Advance by ``dt`` (one control step). ``state_in`` and ``state_out`` may be the same
        object; otherwise state_in is copied to state_out first."""
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"step: dt = {dt!r} must be a positive number")
        if state_out is not state_in:
            state_out.assign(state_in)
        dt_sub = dt / self.config.substeps
        s = state_out
        device = wp.get_device(self.model.device)
        if device.is_cuda or device.is_capturing:  # (inside a caller's capture: its graph)
            self._launch_step(s, control, self.params(dt_sub), wp.launch)
            return
        # CPU: launching from Python costs ~2.5 us a kernel even with the arguments packed
        # (recorded launches, until the tenth session), ~620 launches per step of a pair; so
        # the step is captured once (for these State, Control and dt) as a Warp CPU graph,
        # whose replay runs the same kernels in the same order from C++ (pair 1.3x); the last
        # GRAPHS_KEPT are kept (state_in -> state_out ping-pong between two States replays).
        # With shards each replays its own graph on its own thread (the replay releases the
        # GIL); captures stay on this thread, one at a time
        if not self._shards:
            wp.capture_launch(self._cpu_graph(s, control, dt_sub))
            return
        graphs = [shard._cpu_graph(sv, cv, dt_sub)
                  for shard, (sv, cv) in zip(self._shards, self._views(s, control), strict=True)]
        if self._pool is None or self._pool[0] != os.getpid():  # (a forked child has no threads)
            self._pool = (os.getpid(),
                          ThreadPoolExecutor(len(graphs) - 1, thread_name_prefix="devicesim"))
        running = [self._pool[1].submit(wp.capture_launch, g) for g in graphs[1:]]
        try:
            wp.capture_launch(graphs[0])
        finally:
            wait(running)  # no shard still running when step returns or raises
        for job in running:
            job.result()

    def _cpu_graph(self, s: State, control: Control, dt_sub: float):
        """The CPU graph of one in-place control step of ``s`` (captured on first use)."""
        def capture():
            with wp.ScopedCapture(device=wp.get_device(self.model.device)) as cap:
                self._launch_step(s, control, self.params(dt_sub), wp.launch)
            return cap.graph

        return kept_for(self._recorded, (s, control, dt_sub), capture)

    def _views(self, s: State, control: Control) -> list[tuple[State, Control]]:
        """Each shard's views of ``s`` and ``control`` (the same objects for the same arrays,
        so that the shards' graphs replay)."""
        n = self.model.n_envs
        return kept_for(self._shard_views, (s, control, 0.0), lambda: [
            (s.shard(*shard._range), control.shard(n, *shard._range)) for shard in self._shards])

    def _launch_step(self, s: State, control: Control, p, launch) -> None:
        """Every launch of one control step, in order, through ``launch``."""
        m = self.model
        launch(ck.clear_wall_push, m.n_envs * m.vertices_per_env, device=m.device,
               inputs=[self._wall_push])
        for _ in range(self.config.substeps):
            self._substep(s, control, p, launch)
        self._check_stretch(s, launch)

    def _check_stretch(self, s: State, launch) -> None:
        """The end-of-step stretch check (``SolverConfig.max_stretch``)."""
        m = self.model
        launch(rk.check_stretch, m.n_envs * m.vertices_per_env, device=m.device, inputs=[
            m.layout, m.dev, float(self.config.max_stretch), s.positions, s.material_coords,
            s.fault])

    def _substep(self, s: State, control: Control, p, launch) -> None:
        """The launches of one substep, in order, through ``launch`` (wp.launch or a recorder)."""
        m = self.model
        n_rods = m.n_envs * m.n_devices
        n_vert = m.n_envs * m.vertices_per_env
        dev = m.device
        launch(rk.advance_and_resample, n_rods, device=dev, block_dim=self._rod_block, inputs=[
            m.layout, m.dev, p, m.env_insertion_point, m.env_insertion_frame,
            control.translation_speed, control.rotation_speed, s.fault,
            s.inserted_length, s.rotation, s.positions, s.velocities, s.orientations,
            s.angular_velocities, s.material_coords,
            self._x, self._v, self._q, self._w, self._u, s.tip_shape])
        launch(rk.predict, n_vert, device=dev, inputs=[
            m.layout, m.dev, p, s.fault, control.tip_force, self._x, self._v, self._q,
            self._w, self._u, s.positions, self._x_prev, s.orientations, self._q_prev,
            s.material_coords, self._lam])
        walled = len(m.vasculatures) > 0
        self._carry_inner(s, launch)  # first: find_contacts skips the carried wire vertices
        if walled:
            self._find_contacts(s, self._x_prev, 0, launch)
        phases = (0,) if m.coaxial is None else (1, 2)
        for _ in range(self.config.iterations):
            for phase in phases:
                self._solve_rods(s, p, phase, launch)
                if phase == 1:
                    self._carry_inner(s, launch)  # the catheter moved: carry the wire with it
            if walled:
                self._contain(s, launch)
            self._carry_inner(s, launch)
        if walled and self.config.length_passes > 0:
            launch(ck.restore_lengths, n_rods, device=dev, block_dim=self._rod_block, inputs=[
                m.layout, m.dev, s.fault, s.material_coords, self._slaved, self._vertex_plane,
                self._contact_normal, s.positions, int(self.config.length_passes),
                self._moved, self._wall_push])
            self._contain(s, launch, refresh=2)  # planes of the points it moved
            self._carry_inner(s, launch)
        launch(rk.update_velocities, n_vert, device=dev, inputs=[
            m.layout, m.dev, p, s.positions, self._x_prev, s.orientations, self._q_prev,
            s.material_coords, s.velocities, s.angular_velocities, s.fault])

    def _contain(self, s: State, launch, refresh: int = 1) -> None:
        """Contact planes at the current positions (``refresh`` 2: only where restore_lengths
        moved points), then vertices and segment midpoints back inside them (with friction)."""
        m = self.model
        n_vert, dev = m.n_envs * m.vertices_per_env, m.device
        self._find_contacts(s, s.positions, refresh, launch)
        launch(ck.contain_vertices, n_vert, device=dev, inputs=[
            m.layout, m.dev, s.fault, m.friction, self._vertex_plane, self._x_prev,
            s.positions, self._contact_normal, self._wall_push])
        for parity in (0, 1):  # then the vertices they moved back behind their own planes
            launch(ck.contain_midpoints, n_vert, device=dev, inputs=[
                m.layout, m.dev, s.fault, parity, self._segment_plane, s.positions,
                self._contact_normal, s.material_coords, self.config.chord_points,
                self.config.chord_spacing, self._vertex_plane, int(self.config.crease_points),
                self._crease_plane, self._crease_t, self._wall_push])

    def _find_contacts(self, s: State, x, refresh: int, launch) -> None:
        """Contact planes of the points at ``x`` (find_contacts, then find_creases where
        ``crease_points`` is on)."""
        m = self.model
        n_vert, dev = m.n_envs * m.vertices_per_env, m.device
        crease = self.config.crease_points
        launch(ck.find_contacts, n_vert, device=dev, inputs=[
            m.layout, m.dev, m.walls, s.fault, x, self._vertex_plane, self._segment_plane,
            self._contact_normal, refresh, self._moved, self._slaved, s.material_coords,
            self.config.chord_points, self.config.chord_spacing, self._vertex_tube,
            self._mid_tube, int(self.config.known_clearance), self._vertex_known,
            self._segment_known])
        if crease:
            launch(ck.find_creases, n_vert, device=dev, inputs=[
                m.layout, m.dev, m.walls, s.fault, x, refresh, self._moved, self._slaved,
                self._vertex_plane, self._segment_plane, s.material_coords,
                self.config.chord_points, self.config.chord_spacing, self._vertex_tube,
                self._mid_tube, self._crease_plane, self._crease_t])

    def _solve_rods(self, s: State, p, phase: int, launch) -> None:
        """One XPBD iteration of every rod of ``phase``: the Thomas kernel, the PCR chain, or
        the twisted factorisation on assembled blocks ("blocks") or assembling as it goes
        ("twisted")."""
        m = self.model
        dev = m.device
        rods = self._rod_arrays(s)
        n_seg = m.n_envs * m.segments_per_env
        # the phase's rods only (rod_kernels.phase_rod): all, all but the inner device, or it
        n_rods = m.n_envs * {0: m.n_devices, 1: m.n_devices - 1, 2: 1}[phase]
        block = rod_block_dim(self.config, n_rods, self._sms)
        block2 = rod_block_dim(self.config, 2 * n_rods, self._sms)
        if self.rod_solver == "thomas":
            kernel = rk.solve_rods_split if self._split_apply else rk.solve_rods
            launch(kernel, n_rods, device=dev, block_dim=block,
                   inputs=[m.layout, m.dev, p, s.fault, rods, self._g, self._y, phase,
                           self._jac])
            if self._split_apply:
                self._apply_rows(s, p, phase, rods, launch, n_rods, block)
            return
        sets, jac = self._pcr, self._jac
        a0, b0, c0, d0, binv0 = sets[0]
        pcr = self.rod_solver == "pcr"
        rods2 = 2 * n_rods
        if self.rod_solver == "twisted":
            launch(rp.twisted_fused_sweep, rods2, device=dev, block_dim=block2,
                   inputs=[m.layout, m.dev, p, s.fault, rods, phase, b0, c0, d0, self._g, jac])
        else:
            launch(rp.assemble_blocks, n_seg, device=dev, inputs=[
                m.layout, m.dev, p, s.fault, rods, phase, b0, c0, d0, binv0, jac, int(pcr)])
        if pcr:
            for level in range(self._pcr_levels):
                launch(rp.pcr_level, n_seg, device=dev, inputs=[
                    m.layout, m.dev, p, s.fault, phase, 1 << level, int(level == 0),
                    *sets[level % 2], *sets[(level + 1) % 2]])
            last = sets[self._pcr_levels % 2]
            launch(rp.pcr_finish, n_seg, device=dev, inputs=[
                m.layout, m.dev, p, s.fault, phase, last[3], last[4], self._y])
        elif self.rod_solver == "blocks":
            launch(rp.twisted_sweep, rods2, device=dev, block_dim=block2, inputs=[
                m.layout, m.dev, p, s.fault, phase, b0, c0, d0, self._g])
        if not pcr:
            launch(rp.twisted_back, rods2, device=dev, block_dim=block2, inputs=[
                m.layout, m.dev, p, s.fault, phase, b0, c0, d0, self._g, self._y])
        self._apply_rows(s, p, phase, rods, launch, n_rods, block)

    def _apply_rows(self, s: State, p, phase: int, rods: rk.RodArrays, launch, n_rods: int,
                    block: int) -> None:
        """The update from the solved dlambda (``self._y``) and the stored Jacobian pieces, one
        thread per segment, after each of the phase's ``n_rods`` rods' damped-step factor
        (SolverConfig.max_step)."""
        m = self.model
        if self.config.max_step > 0:
            launch(rp.step_scales, n_rods, device=m.device, block_dim=block,
                   inputs=[m.layout, m.dev, p, s.fault, rods, phase, self._y, self._scale])
        launch(rp.apply_updates, m.n_envs * m.segments_per_env, device=m.device, inputs=[
            m.layout, m.dev, p, s.fault, s.inserted_length, s.material_coords, s.positions,
            s.orientations, self._contact_normal, self._slaved, phase, self._y, self._jac,
            self._lam, self._scale, self._wall_push])

    def _rod_arrays(self, s: State) -> rk.RodArrays:
        """The rod-solve kernels' arrays of State ``s`` (built again only when one of them is
        another array object than last time)."""
        arrays = (self.model.env_insertion_frame, s.rotation, s.material_coords, s.positions,
                  s.orientations, self._lam, self._contact_normal, s.inserted_length,
                  self._slaved, s.tip_shape, s.laid_rest, self._wall_push)
        cached = self._rods
        if cached is not None and all(a is b for a, b in zip(cached[0], arrays, strict=True)):
            return cached[1]
        r = rk.RodArrays()
        (r.insertion_frame, r.rotation, r.u, r.x, r.q, r.lam, r.contact_normal, r.inserted,
         r.slaved, r.tip_shape, r.laid_rest, r.wall_push) = arrays
        self._rods = (arrays, r)
        return r

    def _carry_inner(self, s: State, launch=wp.launch) -> None:
        m = self.model
        if m.coaxial is None:
            return
        inner, outer, _ = m.coaxial
        launch(ck.carry_inner, m.n_envs * m.devices[inner].n_vertices, device=m.device,
               inputs=[m.layout, m.dev, s.fault, inner, outer, s.inserted_length, s.rotation,
                       s.material_coords, s.positions, s.orientations, self._slaved])

    def wall_loads(self, state: State, control: Control, dt: float = CONTROL_DT,
                   window: float = 3.0, stream=None) -> WallLoads:
        """The vessel wall's load on every rod after the last ``step(state, ..., dt)``
        (contact_kernels.wall_loads: quasi-static resultant wall forces on pieces of at least
        ``window`` mm, from the last substep's multipliers; forces in g mm / s^2 = 1e-6 N,
        lengths in mm), as arrays [n_envs *
        n_devices] owned by the solver and overwritten by the next call. One launch, no host
        sync (on ``stream`` where given)."""
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"wall_loads: dt = {dt!r} must be a positive number")
        if not (math.isfinite(window) and window > 0):
            raise ValueError(f"wall_loads: window = {window!r} must be a positive length in "
                             "mm")
        m = self.model
        if self._loads is None:
            with wp.ScopedDevice(m.device):
                self._loads = WallLoads(*(wp.zeros(m.n_envs * m.n_devices, dtype=float)
                                          for _ in range(4)))
        out = self._loads
        dt_sub = dt / self.config.substeps
        wp.launch(ck.wall_loads, m.n_envs * m.n_devices, device=m.device, stream=stream,
                  inputs=[m.layout, m.dev, self.params(dt_sub), m.walls, state.fault,
                          state.inserted_length, state.material_coords, state.positions,
                          self._slaved, self._vertex_plane, self._wall_push,
                          float(1.0 / (self.config.substeps * dt_sub * dt_sub)),
                          float(window), out.peak, out.total, out.tip, out.penetration])
        return out

    def capture_graph(self, state: State, control: Control, dt: float = CONTROL_DT):
        """Record one in-place control step as a graph (a CUDA graph, or on the CPU Warp's CPU
        graph, which ``step`` also uses there); replay with ``wp.capture_launch``."""
        dev = wp.get_device(self.model.device)
        self.step(state, state, control, dt)  # compile and warm up outside the capture
        with wp.ScopedCapture(device=dev) as capture:
            self.step(state, state, control, dt)
        return capture.graph


def reset_envs(model: Model, state: State, envs=None, inserted_length=None,
               path_points=None) -> None:
    """Put the chosen environments (all if None) back to the start, inserted by
    ``inserted_length`` (per device, mm; the model's defaults if None). Other environments
    are untouched.

    Without ``path_points`` the devices lie straight along the access axis (fine for short
    insertions). With ``path_points`` -- one (k, 3) polyline from the insertion point along
    the lumen (e.g. ``centerline_path(tree, target)``), or a list of one per reset env --
    every device is laid along it to its inserted length ("pre-insert both devices along the
    centerline path to point P"); the path must be at least as long as the longest
    insertion. Either way the laid shape is the rods' rest shape at first; they relax to their
    own over ``SolverConfig.shape_relax_time`` (:func:`relax_envs`)."""
    e = model.n_envs
    mask = _env_mask(model, envs, "reset_envs")
    lengths = model.initial_inserted if inserted_length is None else np.asarray(
        inserted_length, dtype=np.float64)
    lengths = np.broadcast_to(lengths, (model.n_devices,))
    for dv, ell in zip(model.devices, lengths, strict=True):
        if not (math.isfinite(float(ell)) and dv.min_inserted_length <= ell <= dv.length):
            raise ValueError(f"reset_envs: inserted length {ell!r} mm for {dv.name!r} is outside "
                             f"[{dv.min_inserted_length}, {dv.length}]")
    per_rod = np.tile(lengths.astype(np.float32), e)
    with wp.ScopedDevice(model.device):
        wp.launch(rk.reset_rods, e * model.n_devices, inputs=[
            model.layout, model.dev, wp.array(mask, dtype=wp.int32),
            wp.array(per_rod, dtype=float), model.env_insertion_point,
            model.env_insertion_frame, state.inserted_length, state.rotation, state.positions,
            state.velocities, state.orientations, state.angular_velocities,
            state.material_coords, state.fault, state.tip_shape])
    if path_points is not None:
        chosen = np.flatnonzero(mask)
        if isinstance(path_points, np.ndarray) and path_points.ndim == 2:
            paths = [path_points] * len(chosen)
        else:
            paths = list(path_points)
            if len(paths) != len(chosen):
                raise ValueError(f"reset_envs: {len(paths)} paths for {len(chosen)} envs")
        _lay_along(model, state, chosen, paths)
    relax_envs(model, state, mask.astype(bool))


def _env_mask(model: Model, envs, who: str) -> np.ndarray:
    """int32 [n_envs] mask from None (all), a boolean mask or environment indices."""
    e = model.n_envs
    mask = np.zeros(e, dtype=np.int32)
    if envs is None:
        mask[:] = 1
        return mask
    idx = np.asarray(envs).reshape(-1)
    if idx.dtype == bool:
        if idx.shape != (e,):
            raise ValueError(f"{who}: boolean mask must have {e} entries")
        mask[idx] = 1
    else:
        if np.any((idx < 0) | (idx >= e)):
            raise ValueError(f"{who}: environment index out of range 0..{e - 1}")
        mask[idx.astype(np.int64)] = 1
    return mask


def relax_envs(model: Model, state: State, envs=None) -> None:
    """Declare the rods of ``envs`` (indices or a boolean mask; all if None) at rest in
    their current shape: the solver then moves each rod's rest shape from this one to the
    device's own over ``SolverConfig.shape_relax_time`` (default 0.5 s, ~4 control steps).
    :func:`reset_envs` calls it; call it after writing ``State`` positions and orientations
    yourself (e.g. devices laid along a path by other code). Without it a rod laid along a
    curved path springs towards its straight rest shape in the first substep (millimetres in
    1/150 s) and can tear its distal segments."""
    e = model.n_envs
    mask = _env_mask(model, envs, "relax_envs")
    with wp.ScopedDevice(model.device):
        wp.launch(rk.capture_laid_rest, e * model.n_devices, inputs=[
            model.layout, model.dev, wp.array(mask, dtype=wp.int32),
            model.env_insertion_frame, state.rotation, state.orientations, state.laid_rest,
            state.tip_shape])


def centerline_path(tree, target=None, branch: str | None = None,
                    smooth: float = 3.0) -> np.ndarray:
    """The centerline polyline (k, 3) from the insertion point to ``target`` (a point, snapped
    to the nearest centerline point) or to the end of ``branch``, following the tree from
    its root: what ``reset_envs(path_points=...)`` lays the devices along. With ``smooth`` >
    0 (mm) the corners at branch junctions are rounded inside the lumen
    (:func:`endonav.devicesim.paths.smooth_path`); 0 gives the raw centerline points."""
    branches = list(tree.branches)
    if branch is None:
        if target is None:
            raise ValueError("centerline_path: give a target point or a branch name")
        target = np.asarray(target, dtype=np.float64).reshape(3)
        best = (np.inf, None, 0)
        for b in branches:
            dist = np.linalg.norm(np.asarray(b.points) - target, axis=1)
            k = int(np.argmin(dist))
            if dist[k] < best[0]:
                best = (float(dist[k]), b.name, k)
        branch, last = best[1], best[2]
    else:
        last = None
    chain = tree.path_from_root(branch)
    pts = [np.asarray(tree.insertion_point, dtype=np.float64)[None]]
    for b in chain:
        p = np.asarray(b.points, dtype=np.float64)
        if b is chain[-1] and last is not None:
            p = p[: last + 1]
        pts.append(p)
    path = np.concatenate(pts)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(path, axis=0), axis=1) > 1e-9])
    path = path[keep]
    if smooth > 0 and len(path) > 2:
        from endonav.devicesim.paths import smooth_path
        from endonav.devicesim.vessels import TubeSet

        has_radii = all(getattr(b, "radii", None) is not None for b in branches)
        path = smooth_path(path, getattr(tree, "insertion_direction", None), sigma=smooth,
                           tubes=TubeSet.from_vessel_tree(tree) if has_radii else None)
    return path


def _quat_mul(a, b):
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz], -1)


def _quat_between(a, b):
    """Smallest rotation (x, y, z, w) taking unit vector a onto unit vector b."""
    c = float(np.dot(a, b))
    axis = np.cross(a, b)
    if c < -1.0 + 1e-9:
        perp = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(perp) < 1e-6:
            perp = np.cross(a, [0.0, 1.0, 0.0])
        perp /= np.linalg.norm(perp)
        return np.array([perp[0], perp[1], perp[2], 0.0])
    s = np.sqrt(2.0 * (1.0 + c))
    return np.array([axis[0] / s, axis[1] / s, axis[2] / s, 0.5 * s])


def _lay_along(model: Model, state: State, envs: np.ndarray, paths) -> None:
    """Place every device of ``envs`` along its env's path polyline (from the insertion
    point), by arc length; frames by parallel transport from the clamp frame."""
    x = state.positions.numpy()
    q = state.orientations.numpy()
    u = state.material_coords.numpy()
    frames = model.env_insertion_frame.numpy()
    nv, ns = model.vertices_per_env, model.segments_per_env
    for e, path in zip(envs, paths, strict=True):
        path = np.asarray(path, dtype=np.float64)
        if path.ndim != 2 or path.shape[1] != 3 or len(path) < 2 or not np.all(
                np.isfinite(path)):
            raise ValueError(f"reset_envs: path_points for env {e} must be a finite (k >= 2, 3) "
                             "polyline starting at the insertion point")
        seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
        arc = np.concatenate([[0.0], np.cumsum(seg)])
        ins = np.asarray(model.env_insertion_point.numpy()[e], dtype=np.float64)
        if np.linalg.norm(path[0] - ins) > 1.0:
            raise ValueError(f"reset_envs: path_points for env {e} start {path[0]} is not at the "
                             f"insertion point {ins}")
        for d, dv in enumerate(model.devices):
            vs = e * nv + model.vertex_offsets[d]
            ss = e * ns + model.segment_offsets[d]
            n = dv.n_vertices
            uu = u[vs:vs + n].astype(np.float64)
            length = uu[-1]
            if length > arc[-1] + 1e-3:
                raise ValueError(f"reset_envs: {dv.name!r} inserted {length:.1f} mm but the path "
                                 f"of env {e} is only {arc[-1]:.1f} mm long")
            a = length - uu  # arc from the insertion point, tip first
            pts = np.stack([np.interp(a, arc, path[:, k]) for k in range(3)], 1)
            pts[-1] = ins
            x[vs:vs + n] = pts
            qk = frames[e].astype(np.float64)
            d3 = np.array([0.0, 0.0, 1.0])
            prev = _rotate(qk, d3)
            for j in range(n - 2, -1, -1):  # from the clamp towards the tip
                t = pts[j] - pts[j + 1]
                t /= max(np.linalg.norm(t), 1e-12)
                qk = _quat_mul(_quat_between(prev, t), qk)
                qk /= np.linalg.norm(qk)
                prev = t
                q[ss + j] = qk
    state.positions.assign(x)
    state.orientations.assign(q)


def _rotate(qv, v):
    w, r = qv[3], qv[:3]
    return (w * w - r @ r) * v + 2.0 * (r @ v) * r + 2.0 * w * np.cross(r, v)
