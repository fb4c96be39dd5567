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
region or reached the target; other tasks: equal to ``success``).

**Episodes** (:mod:`endonav.devicesim.tasks`): each reset of sub-environment ``e`` draws its
next episode from ``(seed, e, counter)``; ``reset(options={"episodes": [...]})`` queues fixed
episodes (an evaluation plan) that sub-environments take in order as they reset, and
``reset(options={"reset_mask": mask})`` restarts only the masked ones. The devices are placed
along the centerline path from the insertion to the start point (the wire tip on it, the
catheter ``catheter_behind_mm`` behind it), straight tips, at rest.
"""

from __future__ import annotations

import math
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
from endonav.devicesim.solver import CONTROL_DT, SolverConfig, SolverCosseratDirect
from endonav.devicesim.tasks import (
    Episode,
    EpisodeSampler,
    Location,
    NavPatient,
    TargetSet,
    build_target_set,
)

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
    friction: float = 0.1
    solver: SolverConfig = field(default_factory=SolverConfig)
    use_graph: bool = True  # replay the physics step as a CUDA graph (GPU only)

    def device_specs(self) -> tuple[DeviceSpec, ...]:
        if self.devices == "wire":
            return (GUIDEWIRE_0035,)
        if self.devices == "wire+catheter":
            return (GUIDEWIRE_0035, MP_CATHETER_0441)
        raise ValueError(f"NavConfig.devices must be 'wire' or 'wire+catheter', not "
                         f"{self.devices!r}")


# ---------------------------------------------------------------------------------------------
# placing a rod along a centerline path (the physics' reset puts devices straight on the access
# axis; until it offers pre-insertion to a point, this writes the State directly)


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
        self.sampler = EpisodeSampler(self.patients, self.targets, split, seed, self.num_envs,
                                      configurations)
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
        self._queue: list[Episode] = []
        self._env_seed = np.full(self.num_envs, int(seed), dtype=np.int64)
        self._counter = np.zeros(self.num_envs, dtype=np.int64)
        self.episodes: list[Episode | None] = [None] * self.num_envs
        self._needs_reset = True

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
        wpa = wp.from_torch
        self._wp_tip = wpa(self._tip, dtype=wp.vec3)
        self._wp = [wpa(t) for t in (self._env_vasc, self._target_branch, self._target_s)]
        self._wp_T = wpa(self._target_T)
        self._wp_out = [wpa(t) for t in (self._loc_branch, self._loc_s, self._loc_r,
                                         self._pathlength)]

    # -------------------------------------------------------------------- helpers
    def _torch_stream(self):
        if self._stream is None:
            return _null()
        return torch.cuda.stream(wp.stream_to_torch(self._stream))

    def _measure(self) -> torch.Tensor:
        """Tracked points -> normalised p_t [E, 6]; tip location and pathlength (in place)."""
        pts = points_along(self._pos[:, self._wire], self._mat[:, self._wire])
        self._tip.copy_(pts[:, 0])
        self.tables.launch(self._wp_tip, self._wp[0], self._wp[1], self._wp[2], self._wp_T,
                           *self._wp_out, stream=self._stream)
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
        }

    # -------------------------------------------------------------------- episodes
    def _begin(self, envs: np.ndarray) -> None:
        """Start the next episode of sub-environments ``envs`` (host-side preparation, then one
        indexed write per tensor)."""
        envs = np.asarray(envs, dtype=np.int64).reshape(-1)
        if len(envs) == 0:
            return
        k = len(envs)
        nd = len(self.specs)
        offs = self.model.vertex_offsets
        soffs = self.model.segment_offsets
        nvpe, nspe = self.model.vertices_per_env, self.model.segments_per_env
        pos = np.zeros((k, nvpe, 3), np.float32)
        mat = np.zeros((k, nvpe), np.float32)
        quat = np.zeros((k, nspe, 4), np.float32)
        ins = np.zeros((k, nd), np.float32)
        vasc = np.zeros(k, np.int32)
        ipt = np.zeros((k, 3), np.float32)
        ifr = np.zeros((k, 4), np.float32)
        tb = np.zeros(k, np.int32)
        ts = np.zeros(k, np.float32)
        tT = np.zeros((k, self.tables.max_nodes), np.float32)
        tpt = np.zeros((k, 3), np.float32)
        trad = np.zeros(k, np.float32)
        entry = np.full((k, MAX_ENTRY_INTERVALS, 3), -1.0, np.float32)
        has_entry = np.zeros(k, bool)
        meta = np.zeros((k, 4), np.int64)
        paths = []
        for i, e in enumerate(envs):
            ep = self._queue.pop(0) if self._queue else self.sampler.episode(
                int(e), int(self._counter[e]))
            if ep.env >= 0:
                self._counter[e] += 1
            self.episodes[e] = ep
            pat = self.patients[ep.patient]
            variant = ep.variant if self.sampler.augment else 0
            g = self._vasc_offset[ep.patient] + variant
            tree = self.trees[g]
            graph = self.graphs[g]
            start = ep.start.on(pat.tree, tree)
            target = ep.target.on(pat.tree, tree)
            path = graph.path_points(graph.branch_index(start.branch), start.s)
            ip = np.asarray(tree.insertion_point, np.float64)
            if np.linalg.norm(path[0] - ip) > 1e-6:
                path = np.vstack([ip, path])
            frame = frame_for_direction(tree.insertion_direction)
            length = float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())
            paths.append(path)
            for d, spec in enumerate(self.specs):
                ell = length - (self.config.catheter_behind_mm if d > 0 else 0.0)
                ins[i, d] = float(np.clip(ell, spec.min_inserted_length, spec.length))
            vasc[i] = g
            ipt[i] = ip
            ifr[i] = frame
            bi = graph.branch_index(target.branch)
            tb[i] = self.tables.branch_offset[g] + bi
            ts[i] = target.s
            tT[i] = self.tables.target_row(g, bi, target.s)
            tpt[i] = target.point(tree)
            trad[i] = target.radius(tree)
            region = pat.regions[ep.task]
            for j, iv in enumerate(region.entry[:MAX_ENTRY_INTERVALS]):
                s0 = Location(iv.branch, iv.s0).on(pat.tree, tree).s  # stretched with the tree
                s1 = Location(iv.branch, iv.s1).on(pat.tree, tree).s
                entry[i, j] = (self.tables.branch_offset[g] + graph.branch_index(iv.branch),
                               s0, s1)
                has_entry[i] = True
            meta[i] = (ep.task_id, ep.config_index, ep.patient, ep.target_index)
        for d, spec in enumerate(self.specs):  # all rods of one device at once
            x, u, q = rods_along_paths(paths, spec, ins[:, d], ifr)
            n = spec.n_vertices
            pos[:, offs[d]:offs[d] + n] = x
            mat[:, offs[d]:offs[d] + n] = u
            quat[:, soffs[d]:soffs[d] + n - 1] = q
        dev = self.torch_device
        idx = torch.as_tensor(envs, device=dev)

        def put(dst, values):
            dst[idx] = torch.as_tensor(values, device=dev).to(dst.dtype)

        put(self._pos, pos)
        put(self._mat, mat)
        put(self._quat, quat)
        put(self._ins, ins)
        self._vel[idx] = 0.0
        self._omega[idx] = 0.0
        self._rot[idx] = 0.0
        self._fault[idx] = 0
        put(self._env_vasc, vasc)
        put(self._ins_point, ipt)
        put(self._ins_frame, ifr)
        put(self._target_branch, tb)
        put(self._target_s, ts)
        put(self._target_T, tT)
        put(self._target_point, tpt)
        put(self._target_radius, trad)
        put(self._entry, entry)
        put(self._has_entry, has_entry)
        put(self._task_id, meta[:, 0])
        put(self._config_index, meta[:, 1])
        put(self._patient, meta[:, 2])
        put(self._target_index, meta[:, 3])
        self._steps[idx] = 0
        self._success[idx] = False
        self._entered[idx] = False
        self._a_prev[idx] = 0.0
        g = self._env_vasc.long()
        self._goal[idx] = self.fluoro(self._target_point.unsqueeze(1), g)[idx]

    def _first_observation(self, envs: torch.Tensor, p_t: torch.Tensor) -> None:
        """After _begin + _measure: d_0 and p_{t-1} of the new episodes."""
        self._d0[envs] = self._pathlength[envs]
        self._d_prev[envs] = self._pathlength[envs]
        self._p_prev[envs] = p_t[envs]

    # -------------------------------------------------------------------- gymnasium API
    def reset(self, *, seed: int | Sequence[int] | None = None,
              options: Mapping | None = None):
        """Start new episodes: all sub-environments, or ``options["reset_mask"]``'s.

        ``seed`` (int, or one per sub-environment) restarts the episode counters, so the same
        seed gives the same episodes. ``options["episodes"]``: a list of :class:`Episode`
        (e.g. ``sampler.schedule(n)``) taken in order by the sub-environments as they reset,
        before any drawn episode.
        """
        options = dict(options or {})
        if seed is not None:
            seeds = np.broadcast_to(np.asarray(seed, dtype=np.int64), (self.num_envs,))
            self._env_seed[:] = seeds
            self._counter[:] = 0
            self.sampler.seed = int(seeds[0])
        if "episodes" in options:
            self._queue = list(options["episodes"])
        mask = options.get("reset_mask")
        envs = (np.arange(self.num_envs) if mask is None
                else np.flatnonzero(np.asarray(mask, dtype=bool)))
        with self._torch_stream():
            self._begin_with_seeds(envs)
            p_t = self._measure()
            idx = torch.as_tensor(envs, device=self.torch_device)
            self._first_observation(idx, p_t)
            obs = observation(p_t, self._p_prev, self._goal, self._a_prev)
            info = self._info()
        self._needs_reset = False
        self._sync_out()
        return obs, info

    def _begin_with_seeds(self, envs: np.ndarray) -> None:
        # per-env seeds: the sampler draws from (seed_e, e, counter)
        if np.all(self._env_seed == self._env_seed[0]):
            self.sampler.seed = int(self._env_seed[0])
            self._begin(envs)
            return
        for e in envs:
            self.sampler.seed = int(self._env_seed[e])
            self._begin(np.array([e]))

    def step(self, actions):
        if self._needs_reset:
            raise RuntimeError("NavVecEnv.step() before reset()")
        a = torch.as_tensor(actions, dtype=torch.float32, device=self.torch_device)
        a = a.reshape(self.num_envs, 4).clamp(-1.0, 1.0)
        with self._torch_stream():
            rot = math.radians(MAX_ROTATION_DEG_S)
            self._ctl_t[:, 0] = a[:, 0] * MAX_TRANSLATION_MM_S
            self._ctl_r[:, 0] = a[:, 1] * rot
            if len(self.specs) > 1:
                self._ctl_t[:, 1] = a[:, 2] * MAX_TRANSLATION_MM_S
                self._ctl_r[:, 1] = a[:, 3] * rot
        if self._graph is not None:
            wp.capture_launch(self._graph, stream=self._stream)
        else:
            self.solver.step(self.state, self.state, self.control, CONTROL_DT)
        with self._torch_stream():
            fault = self._fault.to(torch.bool)
            p_new = self._measure()
            pl = torch.where(fault, self._d_prev, self._pathlength)
            p_t = torch.where(fault.unsqueeze(1), self._p_prev, p_new)
            reached = (~fault) & ((self._tip - self._target_point).norm(dim=1)
                                  <= 2.0 * self._target_radius)
            # eq. (R)
            reward = (-STEP_PENALTY - PATHLENGTH_WEIGHT * (pl - self._d_prev)
                      + SUCCESS_REWARD * reached.to(torch.float32))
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
            ended = np.flatnonzero(done.cpu().numpy())
            if len(ended):
                info["final_obs"] = obs.clone()
                info["_final_obs"] = done.clone()
                info["final_info"] = {k: v.clone() for k, v in info.items()
                                      if not k.startswith("final") and not k.startswith("_")}
                info["_final_info"] = done.clone()
                self._begin_with_seeds(ended)
                p_new = self._measure()
                idx = torch.as_tensor(ended, device=self.torch_device)
                self._first_observation(idx, p_new)
                fresh = observation(self._p_prev, self._p_prev, self._goal, self._a_prev)
                obs[idx] = fresh[idx]
                for k, v in self._info().items():
                    info[k] = v
        self._sync_out()
        return obs, reward, terminated, truncated, info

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

    Registered as ``endonav/Navigation-v0`` (``gymnasium.make("endonav.devicesim.env:
    endonav/Navigation-v0")`` imports this module first). Without ``patients`` it navigates
    synthetic patient 0. No autoreset: after an episode ends call ``reset()``.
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


gym.register(id="endonav/Navigation-v0", entry_point="endonav.devicesim.env:NavEnv",
             disable_env_checker=False)
