"""The five navigation subtasks as a batched Gymnasium vector environment on torch tensors.

    env = NavVecEnv(patients, num_envs=1024, split="train", seed=0, device="cuda:0")
    obs, info = env.reset()
    obs, reward, terminated, truncated, info = env.step(actions)    # torch tensors [E, ...]

**Action** (4 numbers in [-1, 1], clipped): guidewire translation, guidewire rotation,
catheter translation, catheter rotation, scaled to +-40 mm/s and +-180 deg/s (paper,
"Testbed"). In the wire-only mode the two catheter numbers are ignored.

**Observation**: see :mod:`endonav.devicesim.observation` (18 numbers in [-1, 1]).

**Reward** (eq. R): ``-0.00015 - 0.001 * (pathlength_t - pathlength_{t-1}) + 1 on success``,
pathlength in mm along the centerlines (:mod:`endonav.devicesim.pathlength`).

**Success** (terminated): the guidewire tip within the local vessel *diameter* of the target
(Euclidean distance <= 2 x the centerline radius at the target).

**Truncation**: after ``max_steps`` steps (200 for "train", about 27 s; 450 for "eval" and
"test", about 60 s; control rate 7.5 Hz) and at once when the physics flags a fault in that
sub-environment (``info["fault"]``; its state is frozen by the solver, so its last
observation and pathlength are kept and the step's reward is the time penalty only).

**Autoreset** (gymnasium ``AutoresetMode.SAME_STEP``): when sub-environment ``e`` terminates
or is truncated, the same ``step()`` starts its next episode and returns that episode's
first observation in ``obs[e]``; the last observation of the ended episode is in
``info["final_obs"][e]`` and its info in ``info["final_info"][key][e]`` (masks
``info["_final_obs"]`` and ``info["_final_info"]`` mark the rows that ended; both keys are
present only on steps where some episode ended). ``reward``, ``terminated`` and ``truncated``
belong to the ended episode. Every other info entry describes the *current* episode (after any
autoreset).

**Info** (tensors [E]): ``success``, ``distance`` (pathlength now, mm: d_T for the path
ratio), ``initial_distance`` (d_0), ``path_ratio`` (100 (d_0 - d) / d_0), ``procedure_time_s``
(steps x 1/7.5 s), ``steps``, ``fault``, ``task_id``, ``config_index``, ``patient``,
``target_index`` and ``success_lower_branch`` (A2L/A2R: the tip has entered the CCA's entry
region or reached the target; other tasks: equal to ``success``); and the episode's safety
metrics from the solver's wall loads (devicesim README, Safety metrics): ``wall_force_peak_N``
(and per device ``wall_force_peak_guidewire_N``, ``wall_force_peak_catheter_N``),
``wall_force_mean_N``, ``wall_load_mean_N``, ``tip_force_peak_N``, ``time_above_force_s``,
``penetration_max_mm``, ``fault_count`` and ``success_safe`` (success with the tip force never
above ``NavConfig.tip_force_limit_N`` and no fault); ``wall_force_step_N`` and
``tip_force_step_N`` are the last step's largest wall force and tip force; the former, times
``NavConfig.wall_force_reward_weight`` > 0 (per N; default 0: the paper's reward), is
subtracted from the reward.

**Episodes** (:mod:`endonav.devicesim.tasks`): each reset of sub-environment ``e`` draws its
next episode from ``(seed, e, counter)``; ``reset(options={"episodes": [...]})`` queues fixed
episodes (an evaluation plan) that sub-environments take in order as they reset
(``plan_index`` tells which), and ``reset(options={"reset_mask": mask})`` restarts only the
masked ones. The devices are placed along the centerline path from the insertion to the start
point (the wire tip on it, the catheter ``catheter_behind_mm`` behind it), straight tips, and
left to settle (``NavConfig.settle_steps`` zero-action control steps, taken once per start
point when the environment is built: a bank of ``start_positions`` settled starts per start
region and augmentation copy, copied into the State on reset).

**On the device**: starting episodes needs no host work (except while a plan is queued). The
draws are a counter hash that torch evaluates for all sub-environments at once, bit for bit
equal to ``EpisodeSampler.episode`` on the host; :class:`EpisodeTables` (built once) holds the
path polylines, the start-draw -> path-arc knots and the target rows per (configuration,
target, variant); :func:`lay_rods_kernel` lays the rods along the paths, matching the NumPy
reference :func:`rods_along_paths`. A step makes one host sync (whether any episode ended, for
the ``final_obs`` keys); ``episodes`` rebuilds :class:`Episode` objects on the host for
inspection only.
"""

from __future__ import annotations

import dataclasses
import math
import weakref
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
import torch
import warp as wp
from gymnasium.vector import AutoresetMode

from endonav.devicesim.devices import GUIDEWIRE_0035, MP_CATHETER_0441, DeviceSpec
from endonav.devicesim.model import ModelBuilder, frame_for_direction
from endonav.devicesim.observation import (
    OBS_SIZE,
    TRACKED_MM,
    Fluoroscope,
    observation,
    points_along,
)
from endonav.devicesim.pathlength import CenterlineGraph, PathLengthTables
from endonav.devicesim.rod_kernels import (
    capture_laid_rest,
    material_coordinate_d,
    spacing_law,
)
from endonav.devicesim.solver import CONTROL_DT, SolverConfig, SolverCosseratDirect
from endonav.devicesim.tasks import (
    Episode,
    EpisodeSampler,
    Location,
    NavPatient,
    TargetSet,
    build_target_set,
    episode_bits,
    episode_key,
)

# no adjoint code, as in rod_kernels (why: there)
wp.set_module_options({"enable_backward": False})

# paper, "Testbed": action bounds
MAX_TRANSLATION_MM_S = 40.0
MAX_ROTATION_DEG_S = 180.0
# paper, eq. (R)
STEP_PENALTY = 0.00015
PATHLENGTH_WEIGHT = 0.001
SUCCESS_REWARD = 1.0
# paper: 200 steps (~27 s) training timeout, 450 steps (~60 s) evaluation limit
TRAIN_STEPS = 200
EVAL_STEPS = 450
MAX_ENTRY_INTERVALS = 4


@dataclass(frozen=True)
class NavConfig:
    """How the environment is simulated (defaults: the paper's devices and limits)."""

    devices: str = "wire"  # "wire" or "wire+catheter" (coaxial); see the README's status note
    max_steps: int | None = None  # None: TRAIN_STEPS for "train", EVAL_STEPS otherwise
    view: object = "AP"  # C-arm view of the observation: "AP", "LAT" or (lao_deg, cranial_deg)
    variants: int = 4  # augmentation copies per patient (training only)
    catheter_behind_mm: float = 10.0  # catheter tip this far behind the wire tip at the start
    # episode starts (README, Navigation environments): the devices laid along the centerline
    # relax for this many zero-action control steps before the first observation (0: start
    # from the laid shape), from a bank of settled shapes built with the environment at
    # ``start_positions`` points per start region and augmentation copy
    settle_steps: int = 6
    start_positions: int = 8
    friction: float = 0.1
    solver: SolverConfig = field(default_factory=SolverConfig)
    use_graph: bool = True  # replay the physics step as a CUDA graph (GPU only)
    # safety metrics (README, Safety metrics): the distal length of the guidewire whose wall
    # force is its tip force, and the length of the pieces the wall force is resolved on (mm)
    tip_length_mm: float = 3.0
    # "safe success": success with no tip force above this and no fault (N; README: 0.4 N,
    # the top of the 10-40 gf contact-force range used clinically with force-sensing
    # catheters)
    tip_force_limit_N: float = 0.4
    # time_above_force_s counts the steps in which any piece of any device is pressed harder
    wall_force_threshold_N: float = 0.4
    # optional safety-shaped reward: minus this times the step's largest wall force (per N;
    # 0, the default, keeps the paper's reward)
    wall_force_reward_weight: float = 0.0

    def __post_init__(self) -> None:
        for key in ("tip_length_mm", "tip_force_limit_N", "wall_force_threshold_N"):
            v = getattr(self, key)
            if not (isinstance(v, (int, float)) and math.isfinite(float(v)) and v > 0):
                raise ValueError(f"NavConfig: {key} = {v!r} must be a positive number")
        for key, lo in (("settle_steps", 0), ("start_positions", 1)):
            v = getattr(self, key)
            if not (isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= lo):
                raise ValueError(f"NavConfig: {key} = {v!r} must be an int >= {lo}")
        w = self.wall_force_reward_weight
        if not (isinstance(w, (int, float)) and math.isfinite(float(w)) and w >= 0):
            raise ValueError(f"NavConfig: wall_force_reward_weight = {w!r} must be a number >= 0")

    def device_specs(self) -> tuple[DeviceSpec, ...]:
        if self.devices == "wire":
            return (GUIDEWIRE_0035,)
        if self.devices == "wire+catheter":
            return (GUIDEWIRE_0035, MP_CATHETER_0441)
        raise ValueError(f"NavConfig.devices must be 'wire' or 'wire+catheter', not "
                         f"{self.devices!r}")


# ---------------------------------------------------------------------------------------------
# placing a rod along a centerline path (the physics' reset puts devices straight on the access
# axis; until it offers pre-insertion to a point, this writes the State directly). The NumPy
# functions are the reference; the environment uses lay_rods_kernel below.


def material_coordinates(spec: DeviceSpec, inserted) -> np.ndarray:
    """The solver's vertex distribution (rod_kernels.spacing_for), tip first, for one inserted
    length or an array of them ([k] -> [k, n]). Any consistent distribution would do: the
    solver resamples every substep."""
    ell = np.atleast_1d(np.asarray(inserted, dtype=np.float64))
    n = spec.n_vertices
    segs = n - 1
    a, ramp, hs = spec.h_tip, spec.ramp_length, spec.h_shaft

    def phi(a_, b, h_shaft, u):
        b_safe = np.maximum(b, 1e-12)
        ramp_part = np.log1p(b_safe * np.minimum(u, ramp) / a_) / b_safe
        curved = np.where(u <= ramp, ramp_part, ramp_part + (u - ramp) / h_shaft)
        return np.where(b <= 1e-9, u / a_, curved)

    def phi_inv(a_, b, h_shaft, p):
        b_safe = np.maximum(b, 1e-12)
        p_ramp = np.log1p(b_safe * ramp / a_) / b_safe
        inside = a_ * np.expm1(b_safe * np.minimum(p, p_ramp)) / b_safe
        curved = np.where(p <= p_ramp, inside, ramp + (p - p_ramp) * h_shaft)
        return np.where(b <= 1e-9, p * a_, curved)

    total = phi(a, (hs - a) / ramp, hs, ell)
    lo, hi = np.full_like(ell, a), np.full_like(ell, hs)
    for _ in range(40):  # lower h_shaft until the n vertices fit (a short insertion)
        mid = 0.5 * (lo + hi)
        over = phi(a, (mid - a) / ramp, mid, ell) > segs
        lo, hi = np.where(over, mid, lo), np.where(over, hi, mid)
    h2 = np.where(total >= segs, hs, 0.5 * (lo + hi))
    sc = phi(a, (h2 - a) / ramp, h2, ell) / segs
    i = np.arange(n, dtype=np.float64)[None]
    u = phi_inv((a * sc)[:, None], ((h2 - a) * sc / ramp)[:, None], (h2 * sc)[:, None], i)
    u = np.minimum(u, ell[:, None])
    uniform = ell <= segs * a
    u[uniform] = np.linspace(0.0, 1.0, n)[None] * ell[uniform, None]
    u[:, -1] = ell
    return u[0] if np.ndim(inserted) == 0 else u


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of quaternions (..., 4) stored (x, y, z, w)."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz],
                    axis=-1)


def _quat_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotations taking unit vectors a to b (..., 3) -> (..., 4)."""
    c = np.sum(a * b, axis=-1)
    axis = np.cross(a, b)
    s = np.sqrt(np.maximum(2.0 * (1.0 + c), 1e-18))
    q = np.concatenate([axis / s[..., None], 0.5 * s[..., None]], axis=-1)
    flip = c < -1.0 + 1e-9  # opposite: a half turn about any perpendicular axis
    if np.any(flip):
        perp = np.cross(a[flip], [1.0, 0.0, 0.0])
        weak = np.linalg.norm(perp, axis=-1) < 1e-6
        perp[weak] = np.cross(a[flip][weak], [0.0, 1.0, 0.0])
        perp /= np.linalg.norm(perp, axis=-1, keepdims=True)
        q[flip] = np.concatenate([perp, np.zeros((len(perp), 1))], axis=-1)
    return q


def _rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    qv = np.concatenate([v, np.zeros(v.shape[:-1] + (1,))], axis=-1)
    conj = q * np.array([-1.0, -1.0, -1.0, 1.0])
    return _quat_mul(_quat_mul(q, qv), conj)[..., :3]


def rods_along_paths(paths, spec: DeviceSpec, inserted: np.ndarray, frames: np.ndarray):
    """``spec`` inserted ``inserted[k]`` mm along ``paths[k]`` (polylines starting at the
    insertion point), for k rods at once: vertices [k, n, 3] (tip first), material coordinates
    [k, n] and segment quaternions [k, n - 1, 4]. The frames are parallel-transported from the
    insertion frames ``frames`` [k, 4], so the rods carry no twist."""
    inserted = np.asarray(inserted, dtype=np.float64).reshape(-1)
    u = material_coordinates(spec, inserted)
    k, n = u.shape
    x = np.zeros((k, n, 3))
    for r, path in enumerate(paths):
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
        a = np.clip(inserted[r] - u[r], 0.0, arc[-1])  # arc from the insertion point
        x[r] = np.stack([np.interp(a, arc, path[:, c]) for c in range(3)], axis=1)
    q = np.zeros((k, n - 1, 4))
    qk = np.asarray(frames, dtype=np.float64).reshape(k, 4)
    prev = _rotate(qk, np.broadcast_to([0.0, 0.0, 1.0], (k, 3)))
    for j in range(n - 2, -1, -1):
        d = x[:, j] - x[:, j + 1]
        ln = np.linalg.norm(d, axis=1, keepdims=True)
        d = np.where(ln < 1e-9, prev, d / np.maximum(ln, 1e-12))
        qk = _quat_mul(_quat_between(prev, d), qk)
        qk /= np.linalg.norm(qk, axis=1, keepdims=True)
        q[:, j] = qk
        prev = d
    return x, u, q


def rod_along_path(path: np.ndarray, spec: DeviceSpec, inserted: float,
                   insertion_frame: np.ndarray):
    """One rod of :func:`rods_along_paths`."""
    x, u, q = rods_along_paths([path], spec, [inserted], np.asarray(insertion_frame)[None])
    return x[0], u[0], q[0]


# ---------------------------------------------------------------------------------------------
# the same placement on the device: one thread per (environment, device) lays the rod along
# its environment's path polyline (a table built once), so a reset needs no host round trip.
# float64 inside, as the NumPy reference above.

_F64 = wp.float64


@wp.func
def _qmul(a: wp.vec4d, b: wp.vec4d):
    return wp.vec4d(a[3] * b[0] + a[0] * b[3] + a[1] * b[2] - a[2] * b[1],
                    a[3] * b[1] - a[0] * b[2] + a[1] * b[3] + a[2] * b[0],
                    a[3] * b[2] + a[0] * b[1] - a[1] * b[0] + a[2] * b[3],
                    a[3] * b[3] - a[0] * b[0] - a[1] * b[1] - a[2] * b[2])


@wp.func
def _qbetween(a: wp.vec3d, b: wp.vec3d):
    c = wp.dot(a, b)
    if c < _F64(-1.0) + _F64(1.0e-9):  # opposite: a half turn about a perpendicular axis
        perp = wp.cross(a, wp.vec3d(_F64(1.0), _F64(0.0), _F64(0.0)))
        if wp.length(perp) < _F64(1.0e-6):
            perp = wp.cross(a, wp.vec3d(_F64(0.0), _F64(1.0), _F64(0.0)))
        perp = wp.normalize(perp)
        return wp.vec4d(perp[0], perp[1], perp[2], _F64(0.0))
    ax = wp.cross(a, b)
    s = wp.sqrt(wp.max(_F64(2.0) * (_F64(1.0) + c), _F64(1.0e-18)))
    return wp.vec4d(ax[0] / s, ax[1] / s, ax[2] / s, _F64(0.5) * s)


@wp.func
def _along(first: int, count: int, arc: wp.array(dtype=wp.float64),
           pts: wp.array(dtype=wp.vec3d), s: wp.float64):
    """The point at arc length ``s`` along polyline ``first .. first + count - 1``."""
    lo = int(first)
    hi = int(first + count - 1)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if arc[mid] <= s:
            lo = mid
        else:
            hi = mid
    span = arc[lo + 1] - arc[lo]
    t = _F64(0.0)
    if span > _F64(1.0e-12):
        t = wp.clamp((s - arc[lo]) / span, _F64(0.0), _F64(1.0))
    return pts[lo] + t * (pts[lo + 1] - pts[lo])


@wp.kernel
def lay_rods_kernel(
    mask: wp.array(dtype=wp.int32),  # [env]: 1 = lay this environment's rods
    env_path: wp.array(dtype=wp.int32),  # [env] polyline index
    env_arc: wp.array(dtype=wp.float64),  # [env] arc of the start point along it (mm)
    path_first: wp.array(dtype=wp.int32),
    path_count: wp.array(dtype=wp.int32),
    path_arc: wp.array(dtype=wp.float64),
    path_pts: wp.array(dtype=wp.vec3d),
    frames: wp.array(dtype=wp.quat),  # [env] insertion frames
    dev_int: wp.array2d(dtype=wp.int32),  # [device]: n_vertices, vertex offset, segment offset
    dev_f: wp.array2d(dtype=wp.float64),  # [device]: h_tip, h_shaft, ramp, min, max, behind
    n_dev: int,
    vpe: int,
    spe: int,
    positions: wp.array(dtype=wp.vec3),
    velocities: wp.array(dtype=wp.vec3),
    orientations: wp.array(dtype=wp.quat),
    angular_velocities: wp.array(dtype=wp.vec3),
    material_coords: wp.array(dtype=float),
    inserted_length: wp.array(dtype=float),
    rotation: wp.array(dtype=float),
    fault: wp.array(dtype=wp.int32),
):
    tid = wp.tid()
    e = tid // n_dev
    d = tid - e * n_dev
    if mask[e] == 0:
        return
    n = dev_int[d, 0]
    vb = e * vpe + dev_int[d, 1]
    sb = e * spe + dev_int[d, 2]
    a = dev_f[d, 0]
    hs = dev_f[d, 1]
    ramp = dev_f[d, 2]
    length = env_arc[e]
    ell = wp.clamp(length - dev_f[d, 5], dev_f[d, 3], dev_f[d, 4])
    law = spacing_law(a, ramp, hs, False, n, ell)
    p = env_path[e]
    first = path_first[p]
    count = path_count[p]
    fq = frames[e]
    qk = wp.vec4d(_F64(fq[0]), _F64(fq[1]), _F64(fq[2]), _F64(fq[3]))
    # prev = the clamp frame's e3
    conj = wp.vec4d(-qk[0], -qk[1], -qk[2], qk[3])
    e3 = _qmul(_qmul(qk, wp.vec4d(_F64(0.0), _F64(0.0), _F64(1.0), _F64(0.0))), conj)
    prev = wp.vec3d(e3[0], e3[1], e3[2])
    x_next = wp.vec3d()
    for jj in range(n):
        j = n - 1 - jj  # from the clamp towards the tip
        u = material_coordinate_d(law, j, n, ell)
        x = _along(first, count, path_arc, path_pts, wp.clamp(ell - u, _F64(0.0), length))
        positions[vb + j] = wp.vec3(float(x[0]), float(x[1]), float(x[2]))
        velocities[vb + j] = wp.vec3(0.0, 0.0, 0.0)
        material_coords[vb + j] = float(u)
        if j < n - 1:
            dv = wp.vec3d(x - x_next)
            ln = wp.length(dv)
            if ln < _F64(1.0e-9):
                dv = prev
            else:
                dv = dv / wp.max(ln, _F64(1.0e-12))
            qk = _qmul(_qbetween(prev, dv), qk)
            qk = qk / wp.length(qk)
            orientations[sb + j] = wp.quat(float(qk[0]), float(qk[1]), float(qk[2]),
                                           float(qk[3]))
            angular_velocities[sb + j] = wp.vec3(0.0, 0.0, 0.0)
            prev = dv
        x_next = x
    inserted_length[e * n_dev + d] = float(ell)
    rotation[e * n_dev + d] = 0.0
    if d == 0:
        fault[e] = 0




def _on_tree(tree, other_tree, branch: str, s: np.ndarray) -> np.ndarray:
    """:meth:`Location.on` for many arc lengths of one branch at once."""
    a = tree.branch(branch).arc_length
    b = other_tree.branch(branch).arc_length
    i = np.clip(np.searchsorted(a, s, side="right") - 1, 0, len(a) - 2)
    t = (s - a[i]) / np.maximum(a[i + 1] - a[i], 1e-12)
    return b[i] + t * (b[i + 1] - b[i])


class EpisodeTables:
    """Everything an episode start needs, per (configuration, variant) and (configuration,
    target, variant), as device tensors built once, so that starting episodes is gathers on
    the device (:meth:`NavVecEnv._begin`).

    - **paths**: per (vasculature g, start branch) the centerline polyline from the insertion
      point to the branch's end (``CenterlineGraph.path_points``), flat float64, with its
      cumulative arc; a start at arc ``s`` of that branch (stretched tree) lies ``A0 + s``
      along it, and the rods are laid on its prefix (:func:`lay_rods_kernel`);
    - **start knots**: per (configuration, variant) the map from the start draw ``u`` in [0, 1)
      (a fraction of the start region's arc length on the unstretched tree, as
      :func:`tasks.locate_in_region`) to (path, arc along it). It is piecewise linear with
      breaks at the region's interval ends and the branch's sample points (``Location.on``
      maps each centerline segment affinely), so knots there make the table exact;
    - **targets**: per (configuration, target, variant) the target branch (global), arc, node
      distance row ``T``, point, radius and its image position; **entry** intervals per
      (configuration, variant); per configuration its task id, patient and counts.
    """

    def __init__(self, env: NavVecEnv) -> None:
        dev = env.torch_device
        sampler, tables = env.sampler, env.tables
        cfgs = sampler.configurations
        self.n_var = np.array([len(env.patients[c["patient"]].variants) if sampler.augment
                               else 1 for c in cfgs], np.int64)
        self.n_targets = np.array([len(t) for t in sampler.target_lists], np.int64)
        self.start_base = np.concatenate([[0], np.cumsum(self.n_var)[:-1]]).astype(np.int64)
        self.target_base = np.concatenate(
            [[0], np.cumsum(self.n_var * self.n_targets)[:-1]]).astype(np.int64)
        self._paths: dict[tuple[int, str], tuple[int, float]] = {}
        pts, arcs = [], []
        knots = []  # per start row: (u, arc, path)
        n_rows = int(self.n_var.sum())
        entry = np.full((n_rows, MAX_ENTRY_INTERVALS, 3), -1.0, np.float32)
        n_t = int((self.n_var * self.n_targets).sum())
        t_branch = np.zeros(n_t, np.int32)
        t_s = np.zeros(n_t, np.float32)
        t_T = np.zeros((n_t, tables.max_nodes), np.float32)
        t_point = np.zeros((n_t, 3), np.float32)
        t_radius = np.zeros(n_t, np.float32)
        t_graph = np.zeros(n_t, np.int64)
        self.graph_of = np.zeros(n_rows, np.int64)
        self.env = weakref.proxy(env)  # no reference cycle: the env's memory goes with it
        for ci, c in enumerate(cfgs):
            pat = env.patients[c["patient"]]
            region = pat.regions[c["task"]]
            lengths = np.array([iv.length for iv in region.start], np.float64)
            total = float(lengths.sum())
            edges = np.concatenate([[0.0], np.cumsum(lengths)])
            for v in range(int(self.n_var[ci])):
                row = int(self.start_base[ci]) + v
                g = env._vasc_offset[c["patient"]] + v
                tree, graph = env.trees[g], env.graphs[g]
                self.graph_of[row] = g
                ku, kl, kp = [], [], []
                for j, iv in enumerate(region.start):
                    arc = pat.tree.branch(iv.branch).arc_length
                    s = np.concatenate([[iv.s0], arc[(arc > iv.s0) & (arc < iv.s1)], [iv.s1]])
                    pid, a0 = self._path(g, iv.branch, pts, arcs)
                    ku.append((edges[j] + s - iv.s0) / total)
                    kl.append(a0 + _on_tree(pat.tree, tree, iv.branch, s))
                    kp.append(np.full(len(s), pid))
                knots.append((np.concatenate(ku), np.concatenate(kl), np.concatenate(kp)))
                for j, iv in enumerate(region.entry[:MAX_ENTRY_INTERVALS]):
                    s0 = Location(iv.branch, iv.s0).on(pat.tree, tree).s
                    s1 = Location(iv.branch, iv.s1).on(pat.tree, tree).s
                    entry[row, j] = (tables.branch_offset[g] + graph.branch_index(iv.branch),
                                     s0, s1)
                for ti, loc in enumerate(sampler.target_lists[ci]):
                    r = int(self.target_base[ci]) + ti * int(self.n_var[ci]) + v
                    target = loc.on(pat.tree, tree)
                    bi = graph.branch_index(target.branch)
                    t_branch[r] = tables.branch_offset[g] + bi
                    t_s[r] = target.s
                    t_T[r] = tables.target_row(g, bi, target.s)
                    t_point[r] = target.point(tree)
                    t_radius[r] = target.radius(tree)
                    t_graph[r] = g
        k_max = max(len(k[0]) for k in knots)
        knot_u = np.full((n_rows, k_max), np.inf)
        knot_arc = np.zeros((n_rows, k_max))
        knot_path = np.zeros((n_rows, k_max), np.int64)
        knot_n = np.zeros(n_rows, np.int64)
        for r, (u, a, pid) in enumerate(knots):
            knot_u[r, :len(u)], knot_arc[r, :len(u)], knot_path[r, :len(u)] = u, a, pid
            knot_u[r, len(u):] = np.inf
            knot_n[r] = len(u)

        def T(x, dtype=None):
            return torch.as_tensor(np.ascontiguousarray(x), device=dev, dtype=dtype)

        counts = [len(x) for x in pts]
        self.path_first = T(np.concatenate([[0], np.cumsum(counts)[:-1]]), torch.int32)
        self.path_count = T(counts, torch.int32)
        self.path_pts = T(np.concatenate(pts), torch.float64)
        self.path_arc = T(np.concatenate(arcs), torch.float64)
        self.knot_u, self.knot_arc = T(knot_u), T(knot_arc)
        self.knot_path, self.knot_n = T(knot_path), T(knot_n)
        self.entry = T(entry)
        self.has_entry = T([len(env.patients[c["patient"]].regions[c["task"]].entry) > 0
                            for c in cfgs])
        self.t_branch, self.t_s, self.t_T = T(t_branch), T(t_s), T(t_T)
        self.t_point, self.t_radius = T(t_point), T(t_radius)
        self.t_goal = env.fluoro(self.t_point.unsqueeze(1), T(t_graph))
        self.c_task = T([c["task_id"] for c in cfgs], torch.int64)
        self.c_patient = T([c["patient"] for c in cfgs], torch.int64)
        self.c_vasc = T([env._vasc_offset[c["patient"]] for c in cfgs], torch.int64)
        self.c_n_var = T(self.n_var)
        self.c_n_targets = T(self.n_targets)
        self.c_start_base = T(self.start_base)
        self.c_target_base = T(self.target_base)
        self.g_point = T(np.array([t.insertion_point for t in env.trees]), torch.float32)
        self.g_frame = T(np.array([frame_for_direction(t.insertion_direction)
                                   for t in env.trees]), torch.float32)
        self.n_configurations = len(cfgs)

    def _path(self, g: int, branch: str, pts: list, arcs: list) -> tuple[int, float]:
        key = (g, branch)
        if key not in self._paths:
            env = self.env
            graph = env.graphs[g]
            bi = graph.branch_index(branch)
            path = graph.path_points(bi, float(graph.branch_length[bi]))
            ip = np.asarray(env.trees[g].insertion_point, np.float64)
            if np.linalg.norm(path[0] - ip) > 1e-6:
                path = np.vstack([ip, path])
            arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0),
                                                                  axis=1))])
            pts.append(path)
            arcs.append(arc)
            self._paths[key] = (len(pts) - 1, float(arc[-1] - graph.branch_length[bi]))
        return self._paths[key]

    def start_arc(self, srow: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(path index, arc along it) of start draws ``u`` in [0, 1) of start rows ``srow``
        (device tensors of one shape [N]): the knots' piecewise-linear map."""
        ku = self.knot_u[srow]
        j = (torch.searchsorted(ku, u.unsqueeze(1), right=True) - 1).clamp_min(0)
        j = torch.minimum(j, (self.knot_n[srow] - 2).unsqueeze(1))
        u0, u1 = ku.gather(1, j), ku.gather(1, j + 1)
        ka = self.knot_arc[srow]
        a0, a1 = ka.gather(1, j), ka.gather(1, j + 1)
        t = torch.where(u1 > u0, (u.unsqueeze(1) - u0) / (u1 - u0), 0.0).clamp(0.0, 1.0)
        arc = (a0 + t * (a1 - a0)).squeeze(1)
        return self.knot_path[srow].gather(1, j).squeeze(1), arc

    def start_of(self, ep: Episode) -> tuple[int, float]:
        """(path index, arc along it) of a given episode's start (host; queued episodes)."""
        env = self.env
        pat = env.patients[ep.patient]
        g = env._vasc_offset[ep.patient] + (ep.variant if env.sampler.augment else 0)
        if (g, ep.start.branch) not in self._paths:
            starts = sorted({b for (gg, b) in self._paths if gg == g})
            raise ValueError(f"NavVecEnv: episode start on branch {ep.start.branch!r} is not in "
                             f"a start region of patient {pat.id!r} (start branches {starts})")
        pid, a0 = self._paths[(g, ep.start.branch)]
        return pid, a0 + ep.start.on(pat.tree, env.trees[g]).s


# ---------------------------------------------------------------------------------------------


# environments per round when the start bank is settled on a model of its own (env.py
# _settle_starts): one round for most single-task configurations on a GPU
SETTLE_BATCH = 1024


class _Rods:
    """A model's per-environment arrays as the environment's start code uses them: State and
    Control, torch views of the insertion and vasculature per environment, the laying
    kernel's inputs, and every per-environment State array as a [E, -1] view."""

    def __init__(self, env: NavVecEnv, model, state=None, control=None) -> None:
        e, dev = model.n_envs, env.torch_device
        self.model = model
        self.state = state if state is not None else model.state(reset=False)
        self.control = control if control is not None else model.control()
        st = self.state
        self.views = [wp.to_torch(getattr(st, f.name)).view(e, -1)
                      for f in dataclasses.fields(st) if isinstance(getattr(st, f.name), wp.array)]
        ct = self.control.torch()
        self.ctl_t = ct["translation_speed"].view(e, len(env.specs))
        self.ctl_r = ct["rotation_speed"].view(e, len(env.specs))
        self.env_vasc = wp.to_torch(model.walls.env_vasculature)
        self.ins_point = wp.to_torch(model.env_insertion_point).view(e, 3)
        self.ins_frame = wp.to_torch(model.env_insertion_frame).view(e, 4)
        self.fault = wp.to_torch(st.fault)
        self.lay_mask = torch.zeros(e, dtype=torch.int32, device=dev)
        self.lay_path = torch.zeros(e, dtype=torch.int32, device=dev)
        self.lay_arc = torch.zeros(e, dtype=torch.float64, device=dev)
        tb, (dev_int, dev_f) = env.ep_tables, env._lay_keep
        wpa = wp.from_torch
        self.lay_inputs = [
            wpa(self.lay_mask), wpa(self.lay_path), wpa(self.lay_arc),
            wpa(tb.path_first), wpa(tb.path_count), wpa(tb.path_arc),
            wpa(tb.path_pts, dtype=wp.vec3d), model.env_insertion_frame, wpa(dev_int),
            wpa(dev_f), len(env.specs), model.vertices_per_env, model.segments_per_env,
            st.positions, st.velocities, st.orientations, st.angular_velocities,
            st.material_coords, st.inserted_length, st.rotation, st.fault]
        self._keep = tb  # the tables the kernel inputs view


class NavVecEnv(gym.vector.VectorEnv):
    """Batched navigation subtasks on devicesim (module docstring)."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "control_dt": CONTROL_DT,
                "render_modes": []}

    def __init__(self, patients: Sequence[NavPatient], num_envs: int = 1, split: str = "train",
                 seed: int = 0, targets: TargetSet | None = None,
                 configurations: Sequence[Mapping] | None = None, device: str = "cpu",
                 config: NavConfig | None = None, unseen: Sequence[str] = ()) -> None:
        self.config = config or NavConfig()
        self.split = split
        self.num_envs = int(num_envs)
        if self.num_envs < 1:
            raise ValueError("NavVecEnv: num_envs must be >= 1")
        self.patients = list(patients)
        if not self.patients:
            raise ValueError("NavVecEnv: at least one patient is needed")
        self.targets = targets or build_target_set(
            {p.id: (p.tree, p.regions) for p in self.patients}, seed, unseen)
        bins = self.config.start_positions if self.config.settle_steps else 0
        self.sampler = EpisodeSampler(self.patients, self.targets, split, seed, self.num_envs,
                                      configurations, start_bins=bins)
        self.max_steps = int(self.config.max_steps or (TRAIN_STEPS if split == "train"
                                                         else EVAL_STEPS))
        self.device = str(wp.get_device(device))
        self.torch_device = torch.device(self.device)
        self.specs = self.config.device_specs()
        self.single_observation_space = gym.spaces.Box(-1.0, 1.0, (OBS_SIZE,), np.float32)
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, (4,), np.float32)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space,
                                                              self.num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space,
                                                         self.num_envs)
        self._build_physics()
        self._allocate()
        self._plan: list[Episode] = []
        self._next_plan = 0
        self._env_seed.fill_(int(seed))
        self._needs_reset = True
        if self._stream is not None:  # tables were built on torch's stream; ours reads them
            torch.cuda.synchronize(self.torch_device)
        self._bank = None
        if self.config.settle_steps:
            with self._torch_stream():
                self._settle_starts()

    # -------------------------------------------------------------------- construction
    def _build_physics(self) -> None:
        cfg = self.config
        use_variants = self.sampler.augment
        trees, patient_of, self._vasc_offset = [], [], []
        for i, p in enumerate(self.patients):
            self._vasc_offset.append(len(trees))
            pool = p.variants if (use_variants and len(p.variants) > 1) else p.variants[:1]
            trees.extend(pool)
            patient_of.extend([i] * len(pool))
        self.trees = trees
        self.graphs = [CenterlineGraph.from_tree(t) for t in trees]
        b = ModelBuilder(self.specs, coaxial=len(self.specs) > 1, friction=cfg.friction,
                         initial_inserted=[max(s.min_inserted_length, 20.0) for s in self.specs])
        ids = [b.add_vasculature(t) for t in trees]
        b.add_envs([ids[0]] * self.num_envs)
        self.model = b.finalize(self.device)
        self.state = self.model.state()
        self.control = self.model.control()
        self.solver = SolverCosseratDirect(self.model, cfg.solver)
        self.tables = PathLengthTables(self.graphs, self.device)
        self.fluoro = Fluoroscope(trees, patient_of, cfg.view, self.torch_device)
        self._graph = None
        self._stream = None
        if wp.get_device(self.device).is_cuda:
            self._stream = wp.get_stream(self.device)
            if cfg.use_graph:
                self._graph = self.solver.capture_graph(self.state, self.control)

    def _allocate(self) -> None:
        e, dev = self.num_envs, self.torch_device
        st = self.state.torch()
        self._pos = st["positions"]
        self._mat = st["material_coords"]
        self._vel = st["velocities"]
        self._quat = st["orientations"]
        self._omega = wp.to_torch(self.state.angular_velocities).view(e, -1, 3)
        self._ins = st["inserted_length"]
        self._rot = st["rotation"]
        self._fault = st["fault"]
        ct = self.control.torch()
        self._ctl_t = ct["translation_speed"].view(e, len(self.specs))
        self._ctl_r = ct["rotation_speed"].view(e, len(self.specs))
        self._env_vasc = wp.to_torch(self.model.walls.env_vasculature)
        self._ins_point = wp.to_torch(self.model.env_insertion_point).view(e, 3)
        self._ins_frame = wp.to_torch(self.model.env_insertion_frame).view(e, 4)
        nw = self.specs[0].n_vertices
        self._wire = slice(self.model.vertex_offsets[0], self.model.vertex_offsets[0] + nw)

        def zeros(*shape, dtype=torch.float32):
            return torch.zeros(shape, dtype=dtype, device=dev)

        self._tip = zeros(e, 3)
        self._loc_branch = zeros(e, dtype=torch.int32)
        self._loc_s = zeros(e)
        self._loc_r = zeros(e)
        self._pathlength = zeros(e)
        self._target_branch = zeros(e, dtype=torch.int32)
        self._target_s = zeros(e)
        self._target_T = zeros(e, self.tables.max_nodes)
        self._target_point = zeros(e, 3)
        self._target_radius = zeros(e)
        self._goal = zeros(e, 2)
        self._entry = torch.full((e, MAX_ENTRY_INTERVALS, 3), -1.0, device=dev)
        self._p_prev = zeros(e, 2 * len(TRACKED_MM))
        self._a_prev = zeros(e, 4)
        self._d_prev = zeros(e)
        self._d0 = zeros(e)
        self._steps = zeros(e, dtype=torch.int64)
        self._success = zeros(e, dtype=torch.bool)
        self._entered = zeros(e, dtype=torch.bool)
        self._task_id = zeros(e, dtype=torch.int64)
        self._config_index = zeros(e, dtype=torch.int64)
        self._patient = zeros(e, dtype=torch.int64)
        self._target_index = zeros(e, dtype=torch.int64)
        self._has_entry = zeros(e, dtype=torch.bool)
        # per-episode safety metrics (internal units: g mm / s^2 = 1e-6 N, mm)
        nd = len(self.specs)
        self._ep_wall_peak = zeros(e, nd)
        self._ep_wall_sum = zeros(e)  # sum over the steps of the step's largest piece force
        self._ep_load_sum = zeros(e)  # sum over the steps of the step's total wall load
        self._ep_tip_peak = zeros(e)
        self._ep_above = zeros(e, dtype=torch.int64)
        self._ep_pen = zeros(e)
        self._ep_faults = zeros(e, dtype=torch.int64)
        self._loads_views = None  # (WallLoads, its torch views [E, devices])
        self._step_force = zeros(e)  # the last step's largest piece force
        self._step_tip = zeros(e)  # the last step's guidewire tip force
        wpa = wp.from_torch
        self._wp_tip = wpa(self._tip, dtype=wp.vec3)
        self._wp = [wpa(t) for t in (self._env_vasc, self._target_branch, self._target_s)]
        self._wp_T = wpa(self._target_T)
        self._wp_out = [wpa(t) for t in (self._loc_branch, self._loc_s, self._loc_r,
                                         self._pathlength)]
        # episodes on the device: seeds, counters, the queued plan's index, and the start table
        self._env_ids = torch.arange(e, dtype=torch.int64, device=dev)
        self._env_seed = zeros(e, dtype=torch.int64)
        self._counter = zeros(e, dtype=torch.int64)
        self._started = zeros(e, dtype=torch.bool)
        self.plan_index = torch.full((e,), -1, dtype=torch.int64, device=dev)
        self.ep_tables = EpisodeTables(self)
        tb, m = self.ep_tables, self.model
        dev_int = torch.tensor([[s.n_vertices, m.vertex_offsets[d], m.segment_offsets[d]]
                                for d, s in enumerate(self.specs)], dtype=torch.int32, device=dev)
        dev_f = torch.tensor([[s.h_tip, s.h_shaft, s.ramp_length, s.min_inserted_length,
                               s.length, self.config.catheter_behind_mm if d > 0 else 0.0]
                              for d, s in enumerate(self.specs)], dtype=torch.float64,
                             device=dev)
        self._lay_keep = (dev_int, dev_f)
        self._rods = _Rods(self, m, self.state, self.control)

    # -------------------------------------------------------------------- helpers
    def _torch_stream(self):
        if self._stream is None:
            return _null()
        return torch.cuda.stream(wp.stream_to_torch(self._stream))

    def _measure(self, only_laid: bool = False) -> torch.Tensor:
        """Tracked points -> normalised p_t [E, 6]; tip location and pathlength (in place).
        ``only_laid``: the pathlength kernel skips all but the envs the last _begin started
        (the others' tips have not moved since the step's first measurement)."""
        pts = points_along(self._pos[:, self._wire], self._mat[:, self._wire])
        self._tip.copy_(pts[:, 0])
        self.tables.launch(self._wp_tip, self._wp[0], self._wp[1], self._wp[2], self._wp_T,
                           *self._wp_out, stream=self._stream,
                           mask=self._rods.lay_inputs[0] if only_laid else None)
        return self.fluoro(pts, self._env_vasc.long())

    def _in_entry(self) -> torch.Tensor:
        b = self._loc_branch.float().unsqueeze(1)
        s = self._loc_s.unsqueeze(1)
        ent = self._entry
        return ((ent[..., 0] == b) & (s >= ent[..., 1]) & (s <= ent[..., 2])).any(dim=1)

    def _info(self) -> dict:
        d0 = self._d0.clamp_min(1e-6)
        lower = torch.where(self._has_entry, self._entered | self._success, self._success)
        return {
            "success": self._success.clone(),
            "distance": self._d_prev.clone(),
            "initial_distance": self._d0.clone(),
            "path_ratio": 100.0 * (self._d0 - self._d_prev) / d0,
            "procedure_time_s": self._steps.to(torch.float32) * CONTROL_DT,
            "steps": self._steps.clone(),
            "fault": self._fault.to(torch.bool).clone(),
            "task_id": self._task_id.clone(),
            "config_index": self._config_index.clone(),
            "patient": self._patient.clone(),
            "target_index": self._target_index.clone(),
            "success_lower_branch": lower,
            **self._safety_info(),
        }

    def _safety_info(self) -> dict:
        """The episode's safety metrics (README, Safety metrics), tensors [E]."""
        micro = 1.0e-6  # g mm / s^2 -> N
        cfg = self.config
        tip = self._ep_tip_peak * micro
        fault_count = self._ep_faults.clone()
        steps = self._steps.clamp_min(1).to(torch.float32)
        out = {
            "wall_force_peak_N": self._ep_wall_peak.amax(dim=1) * micro,
            "wall_force_mean_N": self._ep_wall_sum / steps * micro,
            "wall_load_mean_N": self._ep_load_sum / steps * micro,
            "tip_force_peak_N": tip,
            "time_above_force_s": self._ep_above.to(torch.float32) * CONTROL_DT,
            "penetration_max_mm": self._ep_pen.clone(),
            "wall_force_step_N": self._step_force * micro,
            "tip_force_step_N": self._step_tip * micro,
            "fault_count": fault_count,
            "success_safe": self._success & (tip <= cfg.tip_force_limit_N)
            & (fault_count == 0),
        }
        for d, role in enumerate(("guidewire", "catheter")[:len(self.specs)]):
            out[f"wall_force_peak_{role}_N"] = self._ep_wall_peak[:, d] * micro
        return out

    def _accumulate_safety(self) -> None:
        """Fold the step's wall loads into the episode's metrics, on the device."""
        e, nd = self.num_envs, len(self.specs)
        loads = self.solver.wall_loads(self.state, self.control, CONTROL_DT,
                                       self.config.tip_length_mm, stream=self._stream)
        if self._loads_views is None or self._loads_views[0] is not loads:
            # the solver reuses its arrays: torch views made once (no per-step conversion)
            self._loads_views = (loads, *(wp.to_torch(a).view(e, nd) for a in (
                loads.peak, loads.total, loads.tip, loads.penetration)))
        _, peak, total, tip, pen = self._loads_views
        total = total.sum(dim=1)
        tip = tip[:, 0]  # the guidewire's distal piece
        pen = pen.amax(dim=1)
        torch.maximum(self._ep_wall_peak, peak, out=self._ep_wall_peak)
        self._step_force.copy_(peak.amax(dim=1))
        self._ep_wall_sum += self._step_force
        self._ep_load_sum += total
        torch.maximum(self._ep_tip_peak, tip, out=self._ep_tip_peak)
        self._step_tip.copy_(tip)
        self._ep_above += (peak.amax(dim=1) > self.config.wall_force_threshold_N * 1.0e6).to(
            torch.int64)
        torch.maximum(self._ep_pen, pen, out=self._ep_pen)
        self._ep_faults += (self._fault != 0).to(torch.int64)

    # -------------------------------------------------------------------- episodes
    @property
    def episodes(self) -> list[Episode | None]:
        """Every sub-environment's current episode as an :class:`Episode` (None before the
        first reset). For inspection: it copies the episode counters to the host (a sync) and
        rebuilds drawn episodes with :meth:`EpisodeSampler.episode`, so do not call it per
        step on a big batch; ``plan_index`` and the ``info`` tensors are the device-side view."""
        counter = self._counter.cpu().numpy()
        plan = self.plan_index.cpu().numpy()
        seeds = self._env_seed.cpu().numpy()
        started = self._started.cpu().numpy()
        out: list[Episode | None] = []
        for e in range(self.num_envs):
            if not started[e]:
                out.append(None)
            elif plan[e] >= 0:
                out.append(self._plan[int(plan[e])])
            else:
                out.append(self.sampler.episode(e, int(counter[e]) - 1, int(seeds[e])))
        return out

    def _where(self, dst: torch.Tensor, mask: torch.Tensor, value) -> None:
        """``dst[mask] = value[mask]`` in place without a host sync (a boolean index would
        count the mask on the host)."""
        m = mask.view(-1, *([1] * (dst.dim() - 1)))
        if torch.is_tensor(value):
            dst.copy_(torch.where(m, value.to(dst.dtype), dst))
        else:  # a Python scalar: no host-to-device copy (that would sync the stream)
            dst.masked_fill_(m, value)

    def _begin(self, mask: torch.Tensor) -> None:
        """Start the next episode of the sub-environments in ``mask`` (bool [E], on the
        device): queued episodes first (host: only while a plan is queued), the others drawn
        on the device from ``(seed, env, counter)`` (:func:`tasks.episode_bits`, the same
        draws as ``sampler.episode``), then one pass of gathers from :class:`EpisodeTables`,
        masked writes and :func:`lay_rods_kernel`. No host round trip without a queue."""
        tb = self.ep_tables
        e = self._env_ids
        k = self._counter
        seed = self._env_seed
        ci = (e + k * self.num_envs) % tb.n_configurations
        key = episode_key(seed, e, k)
        u = episode_bits(seed, e, k, 0, key).to(torch.float64) / 2.0**32
        ti = (episode_bits(seed, e, k, 1, key) * tb.c_n_targets[ci]) >> 32
        nv = tb.c_n_var[ci]
        if self.sampler.augment:
            bits = episode_bits(seed, e, k, 2, key)
            v = torch.where(nv > 1, 1 + ((bits * (nv - 1)) >> 32), 0)
        else:
            v = torch.zeros_like(ci)
        srow = tb.c_start_base[ci] + v
        bins = self.sampler.start_bins
        if bins:  # the start part, as EpisodeSampler.start_bin
            kb = (episode_bits(seed, e, k, 0, key) * bins) >> 32
            u = (kb.to(torch.float64) + 0.5) / bins
        pid, arc = tb.start_arc(srow, u)
        drawn = mask
        plan_idx = torch.full_like(ci, -1)
        if self._next_plan < len(self._plan):  # an evaluation plan: host, in env order
            envs = np.flatnonzero(mask.cpu().numpy())[:len(self._plan) - self._next_plan]
            if len(envs):
                rows = []
                for i, env_i in enumerate(envs):
                    j_plan = self._next_plan + i
                    ep = self._plan[j_plan]
                    c = self.sampler.configurations[ep.config_index]
                    var = ep.variant if self.sampler.augment else 0
                    if (ep.target != self.sampler.target_lists[ep.config_index][ep.target_index]
                            or not 0 <= var < tb.n_var[ep.config_index]
                            or ep.patient != c["patient"]):
                        raise ValueError(f"NavVecEnv: queued episode {j_plan} ({ep}) does not "
                                         "match the sampler's configurations and targets")
                    p, a = tb.start_of(ep)
                    b = -1
                    if self._bank is not None:  # the bank's settled start nearest to it
                        row = int(tb.start_base[ep.config_index]) + var
                        b = row * bins + int(np.argmin(np.abs(self._bank_arc[row] - a)))
                    rows.append((env_i, ep.config_index, ep.target_index, var, p, a, j_plan,
                                 b))
                self._next_plan += len(envs)
                h = np.array(rows, dtype=np.float64)
                idx = torch.as_tensor(h[:, 0].astype(np.int64), device=self.torch_device)

                def put(x, col):
                    x = x.clone()
                    x[idx] = torch.as_tensor(h[:, col], device=x.device).to(x.dtype)
                    return x

                ci, ti, v, pid, arc, plan_idx = (put(ci, 1), put(ti, 2), put(v, 3),
                                                 put(pid, 4), put(arc, 5), put(plan_idx, 6))
                srow = tb.c_start_base[ci] + v
                if self._bank is not None:
                    kb = put(srow * bins + kb, 7) - srow * bins
                drawn = mask & (plan_idx < 0)
        trow = tb.c_target_base[ci] + ti * tb.c_n_var[ci] + v
        g = tb.c_vasc[ci] + v
        self._where(self._env_vasc, mask, g)
        self._where(self._ins_point, mask, tb.g_point[g])
        self._where(self._ins_frame, mask, tb.g_frame[g])
        self._where(self._target_branch, mask, tb.t_branch[trow])
        self._where(self._target_s, mask, tb.t_s[trow])
        self._where(self._target_T, mask, tb.t_T[trow])
        self._where(self._target_point, mask, tb.t_point[trow])
        self._where(self._target_radius, mask, tb.t_radius[trow])
        self._where(self._goal, mask, tb.t_goal[trow])
        self._where(self._entry, mask, tb.entry[srow])
        self._where(self._has_entry, mask, tb.has_entry[ci])
        self._where(self._task_id, mask, tb.c_task[ci])
        self._where(self._config_index, mask, ci)
        self._where(self._patient, mask, tb.c_patient[ci])
        self._where(self._target_index, mask, ti)
        self._where(self.plan_index, mask, plan_idx)
        self._where(self._steps, mask, 0)
        self._where(self._success, mask, False)
        for acc in (self._ep_wall_peak, self._ep_wall_sum, self._ep_load_sum, self._ep_tip_peak,
                    self._ep_above, self._ep_pen, self._ep_faults, self._step_force,
                    self._step_tip):
            self._where(acc, mask, 0)
        self._where(self._entered, mask, False)
        self._where(self._a_prev, mask, 0.0)
        self._started |= mask
        self._counter += drawn.to(torch.int64)
        if self._bank is None:
            self._lay(mask, pid, arc)
        else:
            self._rods.lay_mask.copy_(mask)
            b = (srow * bins + kb).clamp(0, self._bank[0].shape[0] - 1)
            for view, bank in zip(self._rods.views, self._bank, strict=True):
                view.copy_(torch.where(mask.unsqueeze(1), bank[b], view))

    def _lay(self, mask: torch.Tensor, pid: torch.Tensor, arc: torch.Tensor,
             rods: _Rods | None = None) -> None:
        """Lay the rods of the envs in ``mask`` along path ``pid`` to arc ``arc``
        (:func:`lay_rods_kernel`), at rest in that shape (``relax_envs``); ``rods``: another
        model's arrays (the start bank's), else the environment's own."""
        r = rods or self._rods
        r.lay_mask.copy_(mask)
        r.lay_path.copy_(pid)
        r.lay_arc.copy_(arc)
        wp.launch(lay_rods_kernel, dim=r.model.n_envs * len(self.specs), device=self.device,
                  stream=self._stream, inputs=r.lay_inputs)
        # the laid shape is the rods' rest shape at first; they relax to their own over
        # SolverConfig.shape_relax_time (endonav.devicesim.solver.relax_envs)
        m, st = r.model, r.state
        wp.launch(capture_laid_rest, dim=m.n_envs * len(self.specs), device=self.device,
                  stream=self._stream, inputs=[
                      m.layout, m.dev, r.lay_inputs[0], m.env_insertion_frame, st.rotation,
                      st.orientations, st.laid_rest, st.tip_shape])

    def _physics_step(self) -> None:
        if self._graph is not None:
            wp.capture_launch(self._graph, stream=self._stream)
        else:
            self.solver.step(self.state, self.state, self.control, CONTROL_DT)

    def _settle_starts(self) -> None:
        """The bank of settled starts: for every start row (configuration, variant) and each of
        the sampler's ``start_bins`` start points, the rods laid along the centerline and left
        ``settle_steps`` zero-action control steps to relax, kept as a copy of every
        per-environment array of the State. Settled in rounds of ``num_envs`` on the
        environment's own model, or, where that is fewer than ``SETTLE_BATCH`` and fewer than
        the starts, on a second model of up to ``SETTLE_BATCH`` environments over the same
        vasculatures. A start that faults while settling keeps its laid shape (counted in
        ``start_faults``)."""
        tb, bins = self.ep_tables, self.sampler.start_bins
        n_rows = int(tb.n_var.sum())
        total = n_rows * bins
        dev = self.torch_device
        row = torch.arange(total, device=dev) // bins
        u = ((torch.arange(total, device=dev) % bins).to(torch.float64) + 0.5) / bins
        pid_all, arc_all = tb.start_arc(row, u)
        g_all = torch.as_tensor(tb.graph_of, device=dev)[row]
        rods, step = self._rods, self._physics_step
        batch = min(total, SETTLE_BATCH)
        if self.num_envs < batch:
            rods = _Rods(self, self.model.with_envs(batch))
            solver = SolverCosseratDirect(rods.model, self.config.solver)

            def step():
                solver.step(rods.state, rods.state, rods.control, CONTROL_DT)
        self._bank = [torch.empty((total, v.shape[1]), dtype=v.dtype, device=dev)
                      for v in rods.views]
        e = rods.model.n_envs
        ids = torch.arange(e, device=dev)
        faults = 0
        for lo in range(0, total, e):
            n = min(e, total - lo)
            mask = ids < n
            idx = (lo + ids).clamp_max(total - 1)
            g = g_all[idx]
            self._where(rods.env_vasc, mask, g.to(rods.env_vasc.dtype))
            self._where(rods.ins_point, mask, tb.g_point[g])
            self._where(rods.ins_frame, mask, tb.g_frame[g])
            self._lay(mask, pid_all[idx], arc_all[idx], rods)
            self._where(rods.fault, ~mask, 1)  # envs past the last start: frozen
            laid = [v[:n].clone() for v in rods.views]
            rods.ctl_t.zero_()
            rods.ctl_r.zero_()
            for _ in range(self.config.settle_steps):
                step()
            bad = rods.fault[:n].to(torch.bool).unsqueeze(1)
            faults += int(bad.sum())
            for view, bank, lv in zip(rods.views, self._bank, laid, strict=True):
                bank[lo:lo + n] = torch.where(bad, lv, view[:n])
        self._fault.zero_()
        self.start_faults = faults
        self._bank_arc = arc_all.view(n_rows, bins).cpu().numpy()

    def _first_observation(self, mask: torch.Tensor, p_t: torch.Tensor) -> None:
        """After _begin + _measure: d_0 and p_{t-1} of the new episodes."""
        self._where(self._d0, mask, self._pathlength)
        self._where(self._d_prev, mask, self._pathlength)
        self._where(self._p_prev, mask, p_t)

    # -------------------------------------------------------------------- gymnasium API
    def reset(self, *, seed: int | Sequence[int] | None = None,
              options: Mapping | None = None):
        """Start new episodes: all sub-environments, or ``options["reset_mask"]``'s.

        ``seed`` (int, or one per sub-environment) restarts the episode counters, so the same
        seed gives the same episodes. ``options["episodes"]``: a list of :class:`Episode`
        (e.g. ``sampler.schedule(n)``) taken in order by the sub-environments as they reset,
        before any drawn episode; ``plan_index[e]`` is then the list index of the episode
        sub-environment ``e`` runs (-1 for a drawn one).
        """
        options = dict(options or {})
        self._sync_in()
        with self._torch_stream():
            if seed is not None:
                seeds = np.broadcast_to(np.asarray(seed, dtype=np.int64), (self.num_envs,))
                self._env_seed.copy_(torch.as_tensor(seeds.copy(), device=self.torch_device))
                self._counter.zero_()
                self.sampler.seed = int(seeds[0])
            if "episodes" in options:
                self._plan = list(options["episodes"])
                self._next_plan = 0
            m = options.get("reset_mask")
            if m is None:
                mask = torch.ones(self.num_envs, dtype=torch.bool, device=self.torch_device)
            else:
                mask = torch.as_tensor(np.asarray(m, dtype=bool).reshape(self.num_envs),
                                       device=self.torch_device)
            self._begin(mask)
            p_t = self._measure()
            self._first_observation(mask, p_t)
            obs = observation(p_t, self._p_prev, self._goal, self._a_prev)
            info = self._info()
        self._needs_reset = False
        self._sync_out()
        return obs, info

    def step(self, actions):
        """One control step of every sub-environment (module docstring). The only host sync
        is the check whether any episode ended (``final_obs`` keys); resets are on the device
        (host work only while an evaluation plan is queued)."""
        if self._needs_reset:
            raise RuntimeError("NavVecEnv.step() before reset()")
        self._sync_in()
        with self._torch_stream():
            a = torch.as_tensor(actions, dtype=torch.float32, device=self.torch_device)
            a = a.reshape(self.num_envs, 4).clamp(-1.0, 1.0)
            rot = math.radians(MAX_ROTATION_DEG_S)
            self._ctl_t[:, 0] = a[:, 0] * MAX_TRANSLATION_MM_S
            self._ctl_r[:, 0] = a[:, 1] * rot
            if len(self.specs) > 1:
                self._ctl_t[:, 1] = a[:, 2] * MAX_TRANSLATION_MM_S
                self._ctl_r[:, 1] = a[:, 3] * rot
        self._physics_step()
        with self._torch_stream():
            self._accumulate_safety()
            fault = self._fault.to(torch.bool)
            p_new = self._measure()
            pl = torch.where(fault, self._d_prev, self._pathlength)
            p_t = torch.where(fault.unsqueeze(1), self._p_prev, p_new)
            reached = (~fault) & ((self._tip - self._target_point).norm(dim=1)
                                  <= 2.0 * self._target_radius)
            # eq. (R)
            reward = (-STEP_PENALTY - PATHLENGTH_WEIGHT * (pl - self._d_prev)
                      + SUCCESS_REWARD * reached.to(torch.float32))
            if self.config.wall_force_reward_weight > 0:  # optional safety shaping
                reward = reward - self.config.wall_force_reward_weight * 1.0e-6 * self._step_force
            self._steps += 1
            self._success |= reached
            self._entered |= self._in_entry() & ~fault
            terminated = reached
            truncated = (~reached) & (fault | (self._steps >= self.max_steps))
            obs = observation(p_t, self._p_prev, self._goal, a)
            self._p_prev.copy_(p_t)
            self._a_prev.copy_(a)
            self._d_prev.copy_(pl)
            info = self._info()
            done = terminated | truncated
            if bool(done.any()):  # the step's one host sync
                info["final_obs"] = obs.clone()
                info["_final_obs"] = done.clone()
                info["final_info"] = {k: v.clone() for k, v in info.items()
                                      if not k.startswith("final") and not k.startswith("_")}
                info["_final_info"] = done.clone()
                self._begin(done)
                p_new = self._measure(only_laid=True)
                self._first_observation(done, p_new)
                fresh = observation(self._p_prev, self._p_prev, self._goal, self._a_prev)
                obs = torch.where(done.unsqueeze(1), fresh, obs)
                for k, v in self._info().items():
                    info[k] = v
        self._sync_out()
        return obs, reward, terminated, truncated, info

    def _sync_in(self) -> None:
        """Our stream waits for the caller's torch stream (actions made there), no host sync."""
        if self._stream is not None:
            wp.stream_to_torch(self._stream).wait_stream(
                torch.cuda.current_stream(self.torch_device))

    def _sync_out(self) -> None:
        if self._stream is not None:
            torch.cuda.current_stream(self.torch_device).wait_stream(
                wp.stream_to_torch(self._stream))

    # -------------------------------------------------------------------- inspection
    def devices_now(self, env: int) -> list[np.ndarray]:
        """Polylines (tip first) of every device of sub-environment ``env`` (for pictures)."""
        pos = self._pos[env].detach().cpu().numpy()
        out = []
        for d, spec in enumerate(self.specs):
            o = self.model.vertex_offsets[d]
            out.append(pos[o:o + spec.n_vertices])
        return out

    def tree_of(self, env: int):
        """The (possibly stretched) tree sub-environment ``env`` navigates now."""
        return self.trees[int(self._env_vasc[env])]

    def close_extras(self, **kwargs) -> None:
        self._graph = None


class _null:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


# ---------------------------------------------------------------------------------------------
# factories


def synthetic_patients(seeds: Sequence[int] = (0,), variants: int = 0,
                       seed: int = 0) -> list[NavPatient]:
    """Patients from ``vessel_builder.synth`` (for tests, demos and the default single env)."""
    from endonav.vessel_builder.synth import synth_patient

    return [NavPatient.make(f"synth_{s}", synth_patient(int(s))[0], None, variants, seed)
            for s in seeds]


def dataset_env(dataset: str, split_name: str = "Train10-Test0", part: str = "train",
                num_envs: int = 1, split: str | None = None, seed: int = 0,
                device: str = "cpu", config: NavConfig | None = None,
                configurations: Sequence[Mapping] | None = None) -> NavVecEnv:
    """A vector env over ``part`` ("train"/"test") of a dataset split; ``split`` (the episode
    kind: train/eval/test) defaults to ``part``. Target sets follow tasks' dataset rules: the
    patients of Train30-Test10's test part are unseen (ten test targets per branch)."""
    from endonav.devicesim.tasks import load_patients
    from endonav.vessel_builder.dataset import Dataset

    ds = Dataset.open(dataset)
    config = config or NavConfig()
    ids = ds.split(split_name, part)
    split = split or part
    variants = config.variants if split == "train" else 0
    patients = load_patients(ds, ids, variants)
    unseen = ds.split("Train30-Test10", "test")
    targets = build_target_set({p.id: (p.tree, p.regions) for p in patients},
                               int(ds.manifest.get("seed", 0)), unseen)
    return NavVecEnv(patients, num_envs, split, seed, targets, configurations, device, config)


class TorchToNumpyVecEnv(gym.vector.VectorWrapper):
    """NumPy in, NumPy out (info arrays too), for agents that do not speak torch."""

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        return _np(obs), _np(info)

    def step(self, actions):
        obs, r, te, tr, info = self.env.step(np.asarray(actions, dtype=np.float32))
        return _np(obs), _np(r), _np(te), _np(tr), _np(info)


def _np(x):
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    if isinstance(x, dict):
        return {k: _np(v) for k, v in x.items()}
    return x


def make_env(configurations: Sequence[Mapping], split: str, seed: int, num_envs: int,
             dataset: str, train_steps: int = TRAIN_STEPS, eval_steps: int = EVAL_STEPS,
             augment: Sequence[float] = (0.7, 1.3), device: str = "cpu",
             devices: str = "wire", variants: int = 4) -> gym.vector.VectorEnv:
    """pef's environment factory (``endonav.pef.envs``): NumPy in and out."""
    from endonav.devicesim.tasks import load_patients
    from endonav.vessel_builder.dataset import Dataset

    ds = Dataset.open(dataset)
    ids = sorted({str(c["vasculature"]) for c in configurations})
    n_var = int(variants) if split == "train" else 0
    patients = load_patients(ds, ids, n_var, tuple(float(x) for x in augment))
    targets = build_target_set({p.id: (p.tree, p.regions) for p in patients},
                               int(ds.manifest.get("seed", 0)), ds.split("Train30-Test10",
                                                                         "test"))
    cfg = NavConfig(devices=devices, max_steps=train_steps if split == "train" else eval_steps,
                    variants=n_var)
    env = NavVecEnv(patients, num_envs, split, seed, targets, configurations, device, cfg)
    return TorchToNumpyVecEnv(env)


# ---------------------------------------------------------------------------------------------
# single environment


class NavEnv(gym.Env):
    """One navigation environment (NumPy), a view of a one-wide :class:`NavVecEnv`.

    Registered as ``endonav/Navigation-v0`` by ``import endonav.devicesim`` (which importing
    this module implies); ``gymnasium.make`` passes its keyword arguments to this constructor.
    Without ``patients`` it navigates synthetic patient 0. No autoreset: after an episode ends
    call ``reset()``.
    """

    metadata = {"render_modes": [], "control_dt": CONTROL_DT}

    def __init__(self, patients: Sequence[NavPatient] | None = None, split: str = "train",
                 seed: int = 0, config: NavConfig | None = None, device: str = "cpu",
                 configurations: Sequence[Mapping] | None = None) -> None:
        self.vec = NavVecEnv(patients or synthetic_patients((0,)), 1, split, seed, None,
                             configurations, device, config)
        self.observation_space = self.vec.single_observation_space
        self.action_space = self.vec.single_action_space

    def reset(self, *, seed: int | None = None, options: Mapping | None = None):
        super().reset(seed=seed)
        obs, info = self.vec.reset(seed=seed, options=options)
        return _np(obs)[0], _row(info)

    def step(self, action):
        obs, r, te, tr, info = self.vec.step(np.asarray(action, np.float32).reshape(1, 4))
        if "final_obs" in info:
            obs = info["final_obs"]
            info = dict(info["final_info"])
        return (_np(obs)[0], float(_np(r)[0]), bool(_np(te)[0]), bool(_np(tr)[0]), _row(info))


def _row(info: Mapping) -> dict:
    out = {}
    for k, v in info.items():
        if k.startswith("_") or k.startswith("final"):
            continue
        a = _np(v)
        out[k] = a[0].item() if isinstance(a, np.ndarray) else a
    return out

