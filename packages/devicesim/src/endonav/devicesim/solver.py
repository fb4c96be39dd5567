"""The solver: advances every environment by one control step, with substeps.

Per substep (each line one kernel launch over all environments):
  1. advance_and_resample  push/pull and twist the proximal end; place the vertices on the
                           new inserted length (densest at the tips)
  2. predict               explicit prediction of positions and orientations, damping
  3. repeat ``iterations`` times:
       solve_rods          direct block-tridiagonal XPBD solve of each rod
       couple_coaxial      wire inside the catheter lumen
       contain_vertices    vessel wall + Coulomb friction
       contain_midpoints   (even, odd) segments may not cut the wall either
  4. update_velocities     v = dx / dt, omega from dq; fault flags

The launch sequence is fixed, so ``capture_graph`` can record a whole control step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import warp as wp

from endonav.devicesim import contact_kernels as ck
from endonav.devicesim import rod_kernels as rk
from endonav.devicesim.model import Control, Model, State

CONTROL_DT = 1.0 / 7.5  # paper: about 7.5 Hz control


@dataclass(frozen=True)
class SolverConfig:
    substeps: int = 20
    iterations: int = 2
    damping: float = 10.0  # 1/s on linear velocity (blood)
    angular_damping: float = 50.0  # 1/s
    max_speed: float = 1.0e4  # mm/s: a vertex faster than this flags its environment
    max_stretch: float = 1.5  # segment length / rest length beyond this flags it
    contact_filter: float = 0.0  # hold touching vertices along the wall normal in the rod solve

    def __post_init__(self) -> None:
        for key in ("substeps", "iterations"):
            if int(getattr(self, key)) < 1:
                raise ValueError(f"SolverConfig: {key} must be >= 1")
        for key in ("damping", "angular_damping", "max_speed", "max_stretch"):
            v = float(getattr(self, key))
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"SolverConfig: {key} = {v!r} must be finite and >= 0")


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
            self._q_prev = wp.zeros(ns, dtype=wp.quat)
            self._lam = wp.zeros(ns, dtype=wp.spatial_vectord)
            self._g = wp.zeros(ns, dtype=wp.spatial_matrixd)
            self._y = wp.zeros(ns, dtype=wp.spatial_vectord)
            self._contact_normal = wp.zeros(nv, dtype=wp.vec3)
        self._params_dt = None
        self._params = None

    def params(self, dt_sub: float) -> rk.Params:
        if self._params_dt != dt_sub:
            p = rk.Params()
            p.dt = float(dt_sub)
            p.damping = self.config.damping
            p.angular_damping = self.config.angular_damping
            p.gravity = wp.vec3(*self.model.gravity)
            p.max_speed = self.config.max_speed
            p.max_stretch = self.config.max_stretch
            p.contact_filter = self.config.contact_filter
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
        m = self.model
        p = self.params(dt / self.config.substeps)
        s = state_out
        n_rods = m.n_envs * m.n_devices
        n_vert = m.n_envs * m.vertices_per_env
        dev = m.device
        for _ in range(self.config.substeps):
            wp.launch(rk.advance_and_resample, n_rods, device=dev, inputs=[
                m.layout, m.dev, p, m.env_insertion_point, m.env_insertion_frame,
                control.translation_speed, control.rotation_speed, s.fault,
                s.inserted_length, s.rotation, s.positions, s.velocities, s.orientations,
                s.angular_velocities, s.material_coords,
                self._x, self._v, self._q, self._w, self._u])
            wp.launch(rk.predict, n_vert, device=dev, inputs=[
                m.layout, m.dev, p, s.fault, control.tip_force, self._x, self._v, self._q,
                self._w, self._u, s.positions, self._x_prev, s.orientations, self._q_prev,
                s.material_coords, self._lam])
            for _ in range(self.config.iterations):
                wp.launch(rk.solve_rods, n_rods, device=dev, inputs=[
                    m.layout, m.dev, p, s.fault, m.env_insertion_frame, s.rotation,
                    s.material_coords, s.positions, s.orientations, self._lam,
                    self._contact_normal, self._g, self._y])
                if m.coaxial is not None:
                    inner, outer, clearance = m.coaxial
                    wp.launch(ck.couple_coaxial, m.n_envs, device=dev, inputs=[
                        m.layout, m.dev, s.fault, inner, outer, clearance, s.inserted_length,
                        s.material_coords, s.positions])
                if len(m.vasculatures):
                    wp.launch(ck.contain_vertices, n_vert, device=dev, inputs=[
                        m.layout, m.dev, m.walls, s.fault, self._x_prev, s.positions,
                        self._contact_normal])
                    for parity in (0, 1):
                        wp.launch(ck.contain_midpoints, n_vert, device=dev, inputs=[
                            m.layout, m.dev, m.walls, s.fault, parity, s.positions,
                            self._contact_normal])
            wp.launch(rk.update_velocities, n_vert, device=dev, inputs=[
                m.layout, m.dev, p, s.positions, self._x_prev, s.orientations, self._q_prev,
                s.material_coords, s.velocities, s.angular_velocities, s.fault])

    def capture_graph(self, state: State, control: Control, dt: float = CONTROL_DT):
        """Record one in-place control step as a CUDA graph; replay with ``wp.capture_launch``."""
        dev = wp.get_device(self.model.device)
        if not dev.is_cuda:
            raise RuntimeError("capture_graph needs a CUDA device; call step() on the CPU")
        self.step(state, state, control, dt)  # compile and warm up outside the capture
        with wp.ScopedCapture(device=dev) as capture:
            self.step(state, state, control, dt)
        return capture.graph


def reset_envs(model: Model, state: State, envs=None, inserted_length=None) -> None:
    """Put the chosen environments (all if None) back to the start: devices straight along
    the access axis (tips relax to their rest shape in the first steps), inserted by
    ``inserted_length`` (per device, mm; the model's defaults if None). Other environments
    are untouched."""
    e = model.n_envs
    mask = np.zeros(e, dtype=np.int32)
    if envs is None:
        mask[:] = 1
    else:
        idx = np.asarray(envs).reshape(-1)
        if idx.dtype == bool:
            if idx.shape != (e,):
                raise ValueError(f"reset_envs: boolean mask must have {e} entries")
            mask[idx] = 1
        else:
            if np.any((idx < 0) | (idx >= e)):
                raise ValueError(f"reset_envs: environment index out of range 0..{e - 1}")
            mask[idx.astype(np.int64)] = 1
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
            state.material_coords, state.fault])
