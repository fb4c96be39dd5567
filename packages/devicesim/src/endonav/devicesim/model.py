"""Model (built once), State (changes every step) and Control (what the user commands),
shaped like Newton's: a ``ModelBuilder`` assembles vasculatures and devices into Warp arrays.

Every array is batched environment-first and flat in Warp; ``State.torch()`` gives views of
shape [env, ...] that share memory with Warp (no copies).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
import warp as wp

from endonav.devicesim.contact_kernels import Walls
from endonav.devicesim.devices import MAX_TIP_ARCS, DeviceSpec
from endonav.devicesim.rod_kernels import Devices, Layout
from endonav.devicesim.vessels import TubeGrid, TubeSet, build_grid, lipschitz_bound


def env_slice(array: wp.array, n_envs: int, lo: int, hi: int) -> wp.array:
    """The view of environments ``lo:hi`` of an environment-first array of ``n_envs``
    environments (shared memory, no copy)."""
    per_env, rest = divmod(array.shape[0], n_envs)
    if rest or per_env == 0:
        raise ValueError(f"env_slice: an array of {array.shape[0]} items is not laid out per "
                         f"environment for {n_envs} environments")
    return array[lo * per_env:hi * per_env]


def _check_env_range(who: str, n_envs: int, lo: int, hi: int) -> None:
    if not (0 <= lo < hi <= n_envs):
        raise ValueError(f"{who}: environments {lo}:{hi} are not a non-empty range of "
                         f"0:{n_envs}")


def frame_for_direction(direction: np.ndarray) -> np.ndarray:
    """Quaternion (x, y, z, w) rotating e3 onto ``direction`` by the smallest rotation."""
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    z = np.array([0.0, 0.0, 1.0])
    c = float(np.dot(z, d))
    if c < -1.0 + 1e-9:
        return np.array([1.0, 0.0, 0.0, 0.0])
    axis = np.cross(z, d)
    s = math.sqrt(2.0 * (1.0 + c))
    return np.array([axis[0] / s, axis[1] / s, axis[2] / s, 0.5 * s])


@dataclass
class Control:
    """Commands per environment and device: arrays of shape [env * n_devices]."""

    translation_speed: wp.array  # mm/s, + pushes in
    rotation_speed: wp.array  # rad/s about the device axis, at the proximal end
    tip_force: wp.array  # g mm/s^2 (uN) on the distal vertex: a probe load for validation

    def torch(self) -> dict:
        return {k: wp.to_torch(getattr(self, k)) for k in ("translation_speed",
                                                            "rotation_speed", "tip_force")}

    def shard(self, n_envs: int, lo: int, hi: int) -> Control:
        """Environments ``lo:hi`` (of ``n_envs``) as a Control whose arrays are views of these."""
        _check_env_range("Control.shard", n_envs, lo, hi)
        return Control(*(env_slice(getattr(self, f.name), n_envs, lo, hi)
                         for f in dataclasses.fields(self)))


@dataclass
class State:
    """Rod configuration of every environment."""

    positions: wp.array  # vec3 [env * vertices_per_env]
    velocities: wp.array  # vec3
    orientations: wp.array  # quat (x, y, z, w) [env * segments_per_env]
    angular_velocities: wp.array  # vec3, body frame
    material_coords: wp.array  # float [env * vertices_per_env], mm from each device's tip
    inserted_length: wp.array  # float [env * n_devices]
    rotation: wp.array  # float [env * n_devices], rad turned at the proximal end
    fault: wp.array  # int32 [env]: 1 = non-finite or blown up; frozen until reset
    # float [env * n_devices] in [0, 1]: how much of its tip's rest curvature each rod has;
    # a reset lays rods straight and sets 0, the solver brings it back to 1
    # (SolverConfig.shape_relax_time)
    tip_shape: wp.array = None
    # quat [env * segments_per_env]: the rest bend a reset laid each joint in (see tip_shape)
    laid_rest: wp.array = None
    n_envs: int = 0
    vertices_per_env: int = 0
    segments_per_env: int = 0
    n_devices: int = 0

    def torch(self) -> dict:
        """Zero-copy torch views shaped [env, ...]."""
        e = self.n_envs
        return {
            "positions": wp.to_torch(self.positions).view(e, self.vertices_per_env, 3),
            "velocities": wp.to_torch(self.velocities).view(e, self.vertices_per_env, 3),
            "orientations": wp.to_torch(self.orientations).view(e, self.segments_per_env, 4),
            "material_coords": wp.to_torch(self.material_coords).view(e, -1),
            "inserted_length": wp.to_torch(self.inserted_length).view(e, self.n_devices),
            "rotation": wp.to_torch(self.rotation).view(e, self.n_devices),
            "fault": wp.to_torch(self.fault),
            "tip_shape": wp.to_torch(self.tip_shape).view(e, self.n_devices),
        }

    def shard(self, lo: int, hi: int) -> State:
        """Environments ``lo:hi`` as a State whose arrays are views of these (no copy)."""
        _check_env_range("State.shard", self.n_envs, lo, hi)
        views = {f.name: env_slice(getattr(self, f.name), self.n_envs, lo, hi)
                 for f in dataclasses.fields(self) if isinstance(getattr(self, f.name), wp.array)}
        return dataclasses.replace(self, n_envs=hi - lo, **views)

    def assign(self, other: State) -> None:
        for name in ("positions", "velocities", "orientations", "angular_velocities",
                     "material_coords", "inserted_length", "rotation", "fault", "tip_shape",
                     "laid_rest"):
            wp.copy(getattr(self, name), getattr(other, name))


@dataclass
class Model:
    """Static description: devices, vasculatures and which environment holds which."""

    devices: tuple[DeviceSpec, ...]
    n_envs: int
    layout: Layout
    dev: Devices
    walls: Walls
    env_insertion_point: wp.array
    env_insertion_frame: wp.array
    vasculatures: tuple[TubeSet, ...]
    grids: tuple[TubeGrid, ...]
    env_vasculature: np.ndarray
    initial_inserted: np.ndarray  # [n_devices] mm, used by reset
    coaxial: tuple[int, int, float] | None  # (inner, outer, clearance) or None
    friction: float
    gravity: tuple[float, float, float]
    device: str
    vertex_offsets: tuple[int, ...] = field(default_factory=tuple)
    segment_offsets: tuple[int, ...] = field(default_factory=tuple)

    @property
    def n_devices(self) -> int:
        return len(self.devices)

    @property
    def vertices_per_env(self) -> int:
        return self.layout.vertices_per_env

    @property
    def segments_per_env(self) -> int:
        return self.layout.segments_per_env

    def state(self, reset: bool = True) -> State:
        e, nv, ns, nd = self.n_envs, self.vertices_per_env, self.segments_per_env, self.n_devices
        with wp.ScopedDevice(self.device):
            st = State(
                positions=wp.zeros(e * nv, dtype=wp.vec3),
                velocities=wp.zeros(e * nv, dtype=wp.vec3),
                orientations=wp.zeros(e * ns, dtype=wp.quat),
                angular_velocities=wp.zeros(e * ns, dtype=wp.vec3),
                material_coords=wp.zeros(e * nv, dtype=float),
                inserted_length=wp.zeros(e * nd, dtype=float),
                rotation=wp.zeros(e * nd, dtype=float),
                fault=wp.zeros(e, dtype=wp.int32),
                tip_shape=wp.ones(e * nd, dtype=float),
                laid_rest=wp.array(np.tile([0.0, 0.0, 0.0, 1.0], (e * ns, 1)), dtype=wp.quat),
                n_envs=e, vertices_per_env=nv, segments_per_env=ns, n_devices=nd,
            )
        if reset:
            from endonav.devicesim.solver import reset_envs

            reset_envs(self, st)
        return st

    def control(self) -> Control:
        e, nd = self.n_envs, self.n_devices
        with wp.ScopedDevice(self.device):
            return Control(wp.zeros(e * nd, dtype=float), wp.zeros(e * nd, dtype=float),
                           wp.zeros(e * nd, dtype=wp.vec3))

    def shard(self, lo: int, hi: int) -> Model:
        """Environments ``lo:hi`` as a Model of their own: the per-environment arrays are views
        of these, the devices and vasculatures are shared. A solver on it steps those
        environments of a State's ``shard`` exactly as the whole model's solver does (every
        kernel works on one environment at a time), which is how the CPU step runs shards on
        threads (SolverConfig.cpu_threads)."""
        _check_env_range("Model.shard", self.n_envs, lo, hi)
        walls = Walls()
        walls.assign(self.walls)
        walls.env_vasculature = env_slice(self.walls.env_vasculature, self.n_envs, lo, hi)
        return dataclasses.replace(
            self, n_envs=hi - lo, walls=walls,
            env_insertion_point=env_slice(self.env_insertion_point, self.n_envs, lo, hi),
            env_insertion_frame=env_slice(self.env_insertion_frame, self.n_envs, lo, hi),
            env_vasculature=self.env_vasculature[lo:hi])

    def with_envs(self, n_envs: int) -> Model:
        """A Model of ``n_envs`` environments over the same devices and vasculatures (shared,
        not copied), every environment on this model's first environment's vasculature and
        insertion: a cheap second model, e.g. to prepare many starts in one batch."""
        if not (isinstance(n_envs, (int, np.integer)) and n_envs >= 1):
            raise ValueError(f"Model.with_envs: n_envs = {n_envs!r} must be an int >= 1")
        n = int(n_envs)
        walls = Walls()
        walls.assign(self.walls)
        with wp.ScopedDevice(self.device):
            walls.env_vasculature = wp.array(np.full(n, self.env_vasculature[0], np.int32),
                                             dtype=wp.int32)
            point = self.env_insertion_point.numpy()[:1]
            frame = self.env_insertion_frame.numpy()[:1]
            return dataclasses.replace(
                self, n_envs=n, walls=walls,
                env_insertion_point=wp.array(np.repeat(point, n, axis=0), dtype=wp.vec3),
                env_insertion_frame=wp.array(np.repeat(frame, n, axis=0), dtype=wp.quat),
                env_vasculature=np.full(n, self.env_vasculature[0], np.int32))

    def device_slice(self, d: int) -> slice:
        """Vertex slice of device d inside one environment's block."""
        return slice(self.vertex_offsets[d], self.vertex_offsets[d] + self.devices[d].n_vertices)


class ModelBuilder:
    """Assembles devices and vasculatures, then ``finalize()`` packs them into Warp arrays.

    >>> b = ModelBuilder([GUIDEWIRE_0035, MP_CATHETER_0441])
    >>> v = b.add_vasculature(TubeSet.from_vessel_tree(tree))
    >>> b.add_envs([v] * 64)
    >>> model = b.finalize("cuda:0")
    """

    def __init__(self, devices, *, coaxial: bool = True, friction: float = 0.1,
                 gravity=(0.0, 0.0, 0.0), grid_cell_size: float = 2.0,
                 initial_inserted=None, uniform_spacing: bool = False) -> None:
        devices = tuple(devices)
        if not devices:
            raise ValueError("ModelBuilder: at least one device is needed")
        for dv in devices:
            if not isinstance(dv, DeviceSpec):
                raise TypeError(f"ModelBuilder: {dv!r} is not a DeviceSpec")
        if not (math.isfinite(friction) and friction >= 0):
            raise ValueError(f"ModelBuilder: friction coefficient {friction!r} must be >= 0")
        if not all(math.isfinite(g) for g in gravity):
            raise ValueError(f"ModelBuilder: gravity {gravity!r} is not finite")
        self.devices = devices
        self.coaxial = coaxial and len(devices) >= 2
        self.friction = float(friction)
        self.gravity = tuple(float(g) for g in gravity)
        self.grid_cell_size = grid_cell_size
        self.uniform_spacing = uniform_spacing
        if initial_inserted is None:
            initial_inserted = [max(dv.min_inserted_length, 20.0) for dv in devices]
        self.initial_inserted = np.asarray(initial_inserted, dtype=np.float64)
        if self.initial_inserted.shape != (len(devices),):
            raise ValueError("ModelBuilder: initial_inserted needs one length per device")
        self.vasculatures: list[TubeSet] = []
        self.env_vasc: list[int] = []
        self.env_free: list[tuple[np.ndarray, np.ndarray]] = []

    def add_vasculature(self, tubes) -> int:
        """Add a TubeSet (or a VesselTree) and return its index."""
        if not isinstance(tubes, TubeSet):
            tubes = TubeSet.from_vessel_tree(tubes)
        self.vasculatures.append(tubes)
        return len(self.vasculatures) - 1

    def add_envs(self, vasculatures) -> None:
        """One environment per entry, holding that vasculature index."""
        for v in vasculatures:
            v = int(v)
            if not 0 <= v < len(self.vasculatures):
                raise ValueError(f"ModelBuilder.add_envs: unknown vasculature index {v}")
            self.env_vasc.append(v)
            t = self.vasculatures[v]
            self.env_free.append((t.insertion_point, t.insertion_direction))

    def add_free_envs(self, count: int, insertion_point=(0.0, 0.0, 0.0),
                      insertion_direction=(1.0, 0.0, 0.0)) -> None:
        """Environments without a wall (validation: beams in free space)."""
        p = np.asarray(insertion_point, dtype=np.float64)
        dvec = np.asarray(insertion_direction, dtype=np.float64)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(dvec))):
            raise ValueError("ModelBuilder.add_free_envs: non-finite insertion point/direction")
        dvec = dvec / np.linalg.norm(dvec)
        for _ in range(int(count)):
            self.env_vasc.append(-1)
            self.env_free.append((p, dvec))

    def finalize(self, device: str | None = None) -> Model:
        if not self.env_vasc:
            raise ValueError("ModelBuilder.finalize: no environments were added")
        device = str(wp.get_device(device))
        devs = self.devices
        nd = len(devs)
        nv = [dv.n_vertices for dv in devs]
        v_off = np.concatenate([[0], np.cumsum(nv)[:-1]]).astype(np.int32)
        s_off = np.concatenate([[0], np.cumsum([n - 1 for n in nv])[:-1]]).astype(np.int32)
        layout = Layout()
        layout.n_devices = nd
        layout.vertices_per_env = int(sum(nv))
        layout.segments_per_env = int(sum(n - 1 for n in nv))

        arc_u0 = np.zeros(nd * MAX_TIP_ARCS)
        arc_u1 = np.zeros(nd * MAX_TIP_ARCS)
        arc_k = np.zeros(nd * MAX_TIP_ARCS)
        for d, dv in enumerate(devs):
            for k, arc in enumerate(dv.tip_arcs):
                arc_u0[d * MAX_TIP_ARCS + k] = arc.u_start
                arc_u1[d * MAX_TIP_ARCS + k] = arc.u_end
                arc_k[d * MAX_TIP_ARCS + k] = arc.curvature

        def f32(values):
            return wp.array(np.asarray(values, dtype=np.float32), dtype=float, device=device)

        def i32(values):
            return wp.array(np.asarray(values, dtype=np.int32), dtype=wp.int32, device=device)

        dstruct = Devices()
        dstruct.n_vertices = i32(nv)
        dstruct.vertex_offset = i32(v_off)
        dstruct.segment_offset = i32(s_off)
        dstruct.radius = f32([dv.radius for dv in devs])
        dstruct.axial_stiffness = f32([dv.axial_stiffness for dv in devs])
        dstruct.bending_stiffness = f32([dv.bending_stiffness for dv in devs])
        dstruct.torsional_stiffness = f32([dv.torsional_stiffness for dv in devs])
        dstruct.mass_per_length = f32([dv.effective_mass_per_length for dv in devs])
        dstruct.fluid_area_mass = f32([dv.fluid_density * dv.area for dv in devs])
        dstruct.inertia_per_length = f32([dv.density * dv.second_moment for dv in devs])
        dstruct.h_tip = f32([dv.h_tip for dv in devs])
        dstruct.h_shaft = f32([dv.h_shaft for dv in devs])
        dstruct.ramp_length = f32([dv.ramp_length for dv in devs])
        dstruct.min_inserted = f32([dv.min_inserted_length for dv in devs])
        dstruct.max_inserted = f32([dv.length for dv in devs])
        dstruct.arc_u0 = f32(arc_u0)
        dstruct.arc_u1 = f32(arc_u1)
        dstruct.arc_curvature = f32(arc_k)
        dstruct.uniform_spacing = i32([int(self.uniform_spacing)] * nd)
        dstruct.soft_length = f32([dv.soft_tip_length for dv in devs])
        dstruct.soft_scale = f32([dv.soft_tip_scale for dv in devs])
        dstruct.soft_ramp = f32([dv.soft_tip_ramp for dv in devs])

        margin = max(dv.radius for dv in devs) + 0.5
        grids = tuple(build_grid(t, margin, self.grid_cell_size) for t in self.vasculatures)
        walls = Walls()
        walls.env_vasculature = i32(self.env_vasc)
        if self.vasculatures:
            tp0 = np.concatenate([t.p0 for t in self.vasculatures])
            tp1 = np.concatenate([t.p1 for t in self.vasculatures])
            tr0 = np.concatenate([t.r0 for t in self.vasculatures])
            tr1 = np.concatenate([t.r1 for t in self.vasculatures])
            counts = [t.n_segments for t in self.vasculatures]
            cells = [len(gr.cell_count) for gr in grids]
            nitems = [len(gr.items) for gr in grids]
            walls.tube_p0 = wp.array(tp0.astype(np.float32), dtype=wp.vec3, device=device)
            walls.tube_p1 = wp.array(tp1.astype(np.float32), dtype=wp.vec3, device=device)
            walls.tube_r0 = f32(tr0)
            walls.tube_r1 = f32(tr1)
            walls.tube_start = i32(np.concatenate([[0], np.cumsum(counts)[:-1]]))
            walls.tube_count = i32(counts)
            walls.grid_origin = wp.array(np.array([gr.origin for gr in grids], np.float32),
                                         dtype=wp.vec3, device=device)
            walls.grid_dims = wp.array(np.array([gr.dims for gr in grids], np.int32),
                                       dtype=wp.vec3i, device=device)
            walls.grid_cell_size = f32([gr.cell_size for gr in grids])
            walls.grid_cell_start = i32(np.concatenate([[0], np.cumsum(cells)[:-1]]))
            walls.grid_item_start = i32(np.concatenate([[0], np.cumsum(nitems)[:-1]]))
            walls.cells = wp.array(np.stack([np.concatenate([gr.cell_count for gr in grids]),
                                             np.concatenate([gr.cell_begin for gr in grids])],
                                            axis=1).astype(np.int32), dtype=wp.vec2i,
                                   device=device)
            items = np.concatenate([np.stack([gr.item_sd, gr.items.astype(np.float32)], axis=1)
                                    for gr in grids])
            if max(counts) >= 2 ** 24:
                raise ValueError(f"ModelBuilder: a vasculature of {max(counts)} tubes; the wall "
                                 "grid indexes at most 2^24 (float32 items)")
            walls.items = wp.array(items if len(items) else np.zeros((1, 2), np.float32),
                                   dtype=wp.vec2, device=device)
        else:
            zf = f32(np.zeros(1))
            zi = i32(np.zeros(1))
            walls.tube_p0 = wp.zeros(1, dtype=wp.vec3, device=device)
            walls.tube_p1 = wp.zeros(1, dtype=wp.vec3, device=device)
            walls.tube_r0 = zf
            walls.tube_r1 = zf
            walls.tube_start = zi
            walls.tube_count = zi
            walls.grid_origin = wp.zeros(1, dtype=wp.vec3, device=device)
            walls.grid_dims = wp.zeros(1, dtype=wp.vec3i, device=device)
            walls.grid_cell_size = f32(np.ones(1))
            walls.grid_cell_start = zi
            walls.grid_item_start = zi
            walls.cells = wp.zeros(1, dtype=wp.vec2i, device=device)
            walls.items = wp.zeros(1, dtype=wp.vec2, device=device)
        walls.friction = self.friction
        walls.deep_margin = float(margin)
        walls.lipschitz = f32([lipschitz_bound(t) for t in self.vasculatures] or [1.1])

        points = np.array([p for p, _ in self.env_free], dtype=np.float32)
        frames = np.array([frame_for_direction(dd) for _, dd in self.env_free], np.float32)
        coax = None
        if self.coaxial:
            inner, outer = 0, 1
            clearance = 0.5 * devs[outer].inner_diameter - devs[inner].radius
            if clearance < 0:
                raise ValueError(f"ModelBuilder: {devs[inner].name!r} (outer diameter "
                                 f"{devs[inner].outer_diameter} mm) does not fit the lumen of "
                                 f"{devs[outer].name!r} ({devs[outer].inner_diameter} mm)")
            coax = (inner, outer, float(clearance))
        return Model(
            devices=devs, n_envs=len(self.env_vasc), layout=layout, dev=dstruct, walls=walls,
            env_insertion_point=wp.array(points, dtype=wp.vec3, device=device),
            env_insertion_frame=wp.array(frames, dtype=wp.quat, device=device),
            vasculatures=tuple(self.vasculatures), grids=grids,
            env_vasculature=np.asarray(self.env_vasc, dtype=np.int32),
            initial_inserted=self.initial_inserted, coaxial=coax, friction=self.friction,
            gravity=self.gravity, device=device, vertex_offsets=tuple(int(o) for o in v_off),
            segment_offsets=tuple(int(o) for o in s_off),
        )
