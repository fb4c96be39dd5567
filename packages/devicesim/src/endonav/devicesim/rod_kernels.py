"""Warp kernels of the Cosserat rod: insertion and resampling, prediction, the direct XPBD solve.

Discrete rod (Kugelstadt and Schoemer 2016, "Position and orientation based Cosserat rods"):
vertices ``x_i`` (i = 0 at the distal tip, N-1 at the insertion point) and one quaternion
``q_j`` per segment j = [x_j, x_{j+1}]. Its director d3 = q e3 q* points towards the tip.

Constraints (XPBD, Macklin et al. 2016), per segment j:
  stretch-shear  C_s = (x_j - x_{j+1}) / l_j - d3(q_j)              compliance 1 / (E A l_j)
  bend-twist     C_b = sign * Im(q_j* q_{j+1}) - Im(r0_j)           compliance l_m / (4 K)
with K = diag(EI, EI, GJ) in the material frame and r0_j the rest relative rotation from the
tip's rest curvature. The Darboux vector is Omega = 2 Im(q_j* q_{j+1}) / l_m, so the energy
1/2 l_m Omega^T K Omega is 1/2 C^T (4 K / l_m) C.

Instead of Gauss-Seidel over single constraints, every iteration solves the whole rod's
linearised system (J W J^T + alpha / dt^2) dlambda = -C - alpha lambda / dt^2 exactly: ordered
by segment, the (stretch_j, bend_j) 6x6 blocks form a block-tridiagonal matrix, solved by the
block Thomas algorithm in O(N) per rod (Deul, Kugelstadt, Weiler and Bender 2018, "Direct
position-based solver for stiff rods"). One thread owns one rod; one launch covers all rods of
all environments.
"""

# ruff: noqa: UP018  (int(0) / float(0.0) declare mutable Warp variables)
from __future__ import annotations

import warp as wp

# no Warp autodiff in endonav: without the adjoint code the modules compile several times
# faster (seventh session, 2-core CPU: rod_kernels NVRTC sm_90 42 -> 4.4 s, clang 12 -> 4.7 s;
# rod_parallel NVRTC 215 -> 11.5 s)
wp.set_module_options({"enable_backward": False})

MAX_TIP_ARCS = 4


@wp.struct
class Devices:
    """Per-device constants (index d), shared by every environment."""

    n_vertices: wp.array(dtype=wp.int32)
    vertex_offset: wp.array(dtype=wp.int32)  # within one environment
    segment_offset: wp.array(dtype=wp.int32)
    radius: wp.array(dtype=float)
    axial_stiffness: wp.array(dtype=float)  # E A
    bending_stiffness: wp.array(dtype=float)  # E I
    torsional_stiffness: wp.array(dtype=float)  # G J
    mass_per_length: wp.array(dtype=float)  # rho A + the blood moving with it
    fluid_area_mass: wp.array(dtype=float)  # rho_f A: the lumen blood a wire displaces
    inertia_per_length: wp.array(dtype=float)  # rho I (about d1, d2; 2 rho I about d3)
    h_tip: wp.array(dtype=float)
    h_shaft: wp.array(dtype=float)
    ramp_length: wp.array(dtype=float)
    min_inserted: wp.array(dtype=float)
    max_inserted: wp.array(dtype=float)
    arc_u0: wp.array(dtype=float)  # [d * MAX_TIP_ARCS + k]
    arc_u1: wp.array(dtype=float)
    arc_curvature: wp.array(dtype=float)
    uniform_spacing: wp.array(dtype=wp.int32)  # 1: ignore the tip grading (validation rods)
    soft_length: wp.array(dtype=float)  # soft distal section (DeviceSpec.soft_tip_*)
    soft_scale: wp.array(dtype=float)
    soft_ramp: wp.array(dtype=float)


@wp.struct
class Layout:
    n_devices: int
    vertices_per_env: int
    segments_per_env: int


@wp.struct
class Params:
    dt: float  # substep
    damping: float  # 1/s, linear velocity ("blood")
    angular_damping: float  # 1/s
    gravity: wp.vec3
    max_speed: float  # mm/s: faster than this is a fault
    max_stretch: float  # segment length / rest length beyond this in a substep: a fault
    contact_filter: float  # 0..1: how much a touching vertex is held along the wall normal
    inner_contact_filter: float  # the same for the inner device of a coaxial pair (the wire)
    coax_inner: int  # device running inside the other (the wire), -1: no coaxial pair
    coax_outer: int  # the device around it (the catheter)
    shape_rate: float  # 1/s: how fast a reset rod's tip regains its rest curvature
    max_step: float  # mm: largest vertex move of one rod solve (the step is scaled); <= 0: off


# ---------------------------------------------------------------------------------------------
# small algebra


@wp.func
def d1_of(q: wp.quat):
    return wp.quat_rotate(q, wp.vec3(1.0, 0.0, 0.0))


@wp.func
def d2_of(q: wp.quat):
    return wp.quat_rotate(q, wp.vec3(0.0, 1.0, 0.0))


@wp.func
def d3_of(q: wp.quat):
    return wp.quat_rotate(q, wp.vec3(0.0, 0.0, 1.0))


@wp.func
def rotate_body(q: wp.quat, dtheta: wp.vec3):
    """q composed with the body-frame rotation vector dtheta (exponential map)."""
    angle = wp.length(dtheta)
    if angle < 1.0e-12:
        return q
    return wp.normalize(q * wp.quat_from_axis_angle(dtheta / angle, angle))


# ---------------------------------------------------------------------------------------------
# device description: rest shape and vertex distribution


@wp.func
def tip_turning(dev: Devices, d: int, u: float):
    """Integrated rest curvature (rad) from the distal tip to material coordinate u."""
    k_total = float(0.0)
    for k in range(MAX_TIP_ARCS):
        i = d * MAX_TIP_ARCS + k
        a = dev.arc_u0[i]
        b = dev.arc_u1[i]
        if b > a:
            k_total += dev.arc_curvature[i] * wp.max(0.0, wp.min(u, b) - a)
    return k_total


@wp.func
def stiffness_scale(dev: Devices, d: int, u: float):
    """EI and GJ at material coordinate u relative to the shaft's (DeviceSpec.stiffness_scale):
    soft_scale over the distal soft_length, rising linearly to 1 over soft_ramp."""
    if dev.soft_length[d] <= 0.0:
        return 1.0
    t = wp.clamp((u - dev.soft_length[d]) / dev.soft_ramp[d], 0.0, 1.0)
    return dev.soft_scale[d] + (1.0 - dev.soft_scale[d]) * t


@wp.func
def log1p_d(x: wp.float64):
    """log(1 + x) without the cancellation of 1 + x for small x."""
    if wp.abs(x) < wp.float64(1.0e-4):
        return x * (wp.float64(1.0) - x * (wp.float64(0.5) - x / wp.float64(3.0)))
    return wp.log(wp.float64(1.0) + x)


@wp.func
def expm1_d(x: wp.float64):
    """exp(x) - 1 without the cancellation for small x."""
    if wp.abs(x) < wp.float64(1.0e-4):
        return x * (wp.float64(1.0) + x * (wp.float64(0.5) + x / wp.float64(6.0)))
    return wp.exp(x) - wp.float64(1.0)


# The vertex distribution is computed in float64 with log1p / expm1: just past the length at
# which it stops being uniform the ramp's slope b is tiny, and log(1 + b u / a) / b in float32
# lost every digit (the catheter's vertices at 79.5 mm came out at 0, 0, 0, 3, 3, 3 mm; the
# zero-length tip segment's zero mass made the next prediction non-finite).
@wp.func
def spacing_phi(a: wp.float64, b: wp.float64, ramp: wp.float64, h_shaft: wp.float64,
                u: wp.float64):
    """Phi(u) = int_0^u du / h(u), h = a + b u up to the ramp's end, h_shaft after."""
    if b <= wp.float64(1.0e-12):
        return u / a
    if u <= ramp:
        return log1p_d(b * u / a) / b
    return log1p_d(b * ramp / a) / b + (u - ramp) / h_shaft


@wp.func
def spacing_phi_inverse(a: wp.float64, b: wp.float64, ramp: wp.float64, h_shaft: wp.float64,
                        phi: wp.float64):
    if b <= wp.float64(1.0e-12):
        return phi * a
    phi_ramp = log1p_d(b * ramp / a) / b
    if phi <= phi_ramp:
        return a * expm1_d(b * phi) / b
    return ramp + (phi - phi_ramp) * h_shaft


@wp.func
def spacing_law(a: wp.float64, ramp: wp.float64, hs: wp.float64, uniform: bool, n: int,
                ell: wp.float64):
    """Spacing law (h_tip, slope, ramp, h_shaft) placing n vertices on the inserted length
    ``ell`` for a device of tip spacing ``a``, ramp length and shaft spacing ``hs``.

    The spacing grows linearly from h_tip at the tip to h_shaft at ramp_length, then stays.
    A long insertion scales every spacing up by the same factor; a short one lowers h_shaft
    first (bisection), and only when even a uniform h_tip is too coarse (or ``uniform``) does it
    go uniform. The NumPy reference is env.material_coordinates."""
    segs = wp.float64(float(n - 1))
    zero = wp.float64(0.0)
    if uniform or ell <= segs * a:
        h = ell / segs
        return wp.vec4d(h, zero, ramp, h)
    phi = spacing_phi(a, (hs - a) / ramp, ramp, hs, ell)
    if phi >= segs:
        sc = phi / segs
        return wp.vec4d(a * sc, (hs - a) * sc / ramp, ramp, hs * sc)
    lo = a
    hi = hs
    for _it in range(50):
        mid = wp.float64(0.5) * (lo + hi)
        if spacing_phi(a, (mid - a) / ramp, ramp, mid, ell) > segs:
            lo = mid
        else:
            hi = mid
    hs2 = wp.float64(0.5) * (lo + hi)
    # exact fit of the last little mismatch by a uniform scale
    sc = spacing_phi(a, (hs2 - a) / ramp, ramp, hs2, ell) / segs
    return wp.vec4d(a * sc, (hs2 - a) * sc / ramp, ramp, hs2 * sc)


@wp.func
def spacing_for(dev: Devices, d: int, n: int, inserted: float):
    """spacing_law of device d of the catalogue at inserted length ``inserted``."""
    return spacing_law(wp.float64(dev.h_tip[d]), wp.float64(dev.ramp_length[d]),
                       wp.float64(dev.h_shaft[d]), dev.uniform_spacing[d] != 0, n,
                       wp.float64(inserted))


@wp.func
def material_coordinate_d(law: wp.vec4d, i: int, n: int, ell: wp.float64):
    """Material coordinate (mm from the tip, float64) of vertex i of n under a spacing law."""
    if i >= n - 1:
        return ell
    u = spacing_phi_inverse(law[0], law[1], law[2], law[3], wp.float64(float(i)))
    return wp.min(u, ell)


@wp.func
def material_coordinate(law: wp.vec4d, i: int, n: int, inserted: float):
    """Material coordinate (mm from the tip) of vertex i of n under a spacing law."""
    if i >= n - 1:
        return inserted
    return wp.min(float(material_coordinate_d(law, i, n, wp.float64(inserted))), inserted)


@wp.func
def device_of(layout: Layout, dev: Devices, local: int):
    """Device index of vertex ``local`` (counted within its environment)."""
    d = int(0)
    for k in range(layout.n_devices):
        if local >= dev.vertex_offset[k]:
            d = k
    return d


@wp.func
def vertex_owner(layout: Layout, dev: Devices, tid: int):
    """(environment, device, vertex index i along the rod) of global vertex ``tid``."""
    e = tid / layout.vertices_per_env
    local = tid - e * layout.vertices_per_env
    d = device_of(layout, dev, local)
    return e, d, local - dev.vertex_offset[d]


@wp.func
def segment_stretch(x: wp.array(dtype=wp.vec3), u: wp.array(dtype=float), tid: int):
    """Length of segment (tid, tid + 1) over its rest length."""
    return wp.length(x[tid + 1] - x[tid]) / (u[tid + 1] - u[tid])


@wp.func
def vertex_mass(dev: Devices, d: int, u: wp.array(dtype=float), base: int, i: int, n: int):
    length = float(0.0)
    if i > 0:
        length += 0.5 * (u[base + i] - u[base + i - 1])
    if i < n - 1:
        length += 0.5 * (u[base + i + 1] - u[base + i])
    return dev.mass_per_length[d] * length


# ---------------------------------------------------------------------------------------------
# insertion, rotation and resampling (one thread per rod)


@wp.func
def hermite(p0: wp.vec3, p1: wp.vec3, m0: wp.vec3, m1: wp.vec3, t: float):
    t2 = t * t
    t3 = t2 * t
    return ((2.0 * t3 - 3.0 * t2 + 1.0) * p0 + (t3 - 2.0 * t2 + t) * m0
            + (-2.0 * t3 + 3.0 * t2) * p1 + (t3 - t2) * m1)


@wp.func
def vertex_tangent(q: wp.array(dtype=wp.quat), sbase: int, i: int, n: int):
    """Unit tangent (towards the tip) at vertex i from the adjacent segments' d3."""
    if i == 0:
        return d3_of(q[sbase])
    if i == n - 1:
        return d3_of(q[sbase + n - 2])
    return wp.normalize(d3_of(q[sbase + i - 1]) + d3_of(q[sbase + i]))


@wp.func
def nlerp(a: wp.quat, b: wp.quat, t: float):
    s = 1.0
    if wp.dot(a, b) < 0.0:
        s = -1.0
    return wp.normalize((1.0 - t) * a + (t * s) * b)


@wp.kernel
def advance_and_resample(
    layout: Layout,
    dev: Devices,
    params: Params,
    insertion_point: wp.array(dtype=wp.vec3),
    insertion_frame: wp.array(dtype=wp.quat),
    translation_speed: wp.array(dtype=float),
    rotation_speed: wp.array(dtype=float),
    fault: wp.array(dtype=wp.int32),
    inserted: wp.array(dtype=float),
    rotation: wp.array(dtype=float),
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    q: wp.array(dtype=wp.quat),
    w: wp.array(dtype=wp.vec3),
    u: wp.array(dtype=float),
    # out: resampled configuration
    x_new: wp.array(dtype=wp.vec3),
    v_new: wp.array(dtype=wp.vec3),
    q_new: wp.array(dtype=wp.quat),
    w_new: wp.array(dtype=wp.vec3),
    u_new: wp.array(dtype=float),
    tip_shape: wp.array(dtype=float),
):
    """Push/pull and twist the proximal end, then place the N vertices on the new inserted
    length (densest at the tip), interpolating the current shape along the material. A rod
    laid straight by a reset regains its tip's rest curvature at ``params.shape_rate``."""
    rod = wp.tid()
    e = rod / layout.n_devices
    d = rod - e * layout.n_devices
    if fault[e] != 0:
        return
    n = dev.n_vertices[d]
    vb = e * layout.vertices_per_env + dev.vertex_offset[d]
    sb = e * layout.segments_per_env + dev.segment_offset[d]
    length_old = u[vb + n - 1]
    length = wp.clamp(inserted[rod] + translation_speed[rod] * params.dt,
                      dev.min_inserted[d], dev.max_inserted[d])
    angle = rotation[rod] + rotation_speed[rod] * params.dt
    inserted[rod] = length
    rotation[rod] = angle
    tip_shape[rod] = wp.min(1.0, tip_shape[rod] + params.shape_rate * params.dt)
    pin = insertion_point[e]
    access = wp.quat_rotate(insertion_frame[e], wp.vec3(0.0, 0.0, 1.0))

    # vertices
    law = spacing_for(dev, d, n, length)
    k = int(0)
    for i in range(n):
        ui = material_coordinate(law, i, n, length)
        u_new[vb + i] = ui
        if i == n - 1:
            x_new[vb + i] = pin
            v_new[vb + i] = wp.vec3(0.0)
        elif ui >= length_old:
            # material that was outside the patient, on the access axis
            x_new[vb + i] = pin - (ui - length_old) * access
            v_new[vb + i] = wp.vec3(0.0)
        else:
            while k < n - 2 and u[vb + k + 1] < ui:
                k += 1
            ua = u[vb + k]
            ub = u[vb + k + 1]
            t = wp.clamp((ui - ua) / wp.max(ub - ua, 1.0e-9), 0.0, 1.0)
            xa = x[vb + k]
            xb = x[vb + k + 1]
            chord = wp.length(xb - xa)
            ta = vertex_tangent(q, sb, k, n)
            tb = vertex_tangent(q, sb, k + 1, n)
            # going from vertex k to k+1 is going away from the tip: -tangent
            x_new[vb + i] = hermite(xa, xb, -chord * ta, -chord * tb, t)
            v_new[vb + i] = (1.0 - t) * v[vb + k] + t * v[vb + k + 1]
    # segments: interpolate orientation between the old segment midpoints
    k = int(0)
    for j in range(n - 1):
        mid = 0.5 * (u_new[vb + j] + u_new[vb + j + 1])
        while k < n - 3 and 0.5 * (u[vb + k + 1] + u[vb + k + 2]) < mid:
            k += 1
        ma = 0.5 * (u[vb + k] + u[vb + k + 1])
        mb = 0.5 * (u[vb + k + 1] + u[vb + k + 2])
        t = wp.clamp((mid - ma) / wp.max(mb - ma, 1.0e-9), 0.0, 1.0)
        if n - 2 == 0:
            t = 0.0
        kb = wp.min(k + 1, n - 2)
        q_new[sb + j] = nlerp(q[sb + k], q[sb + kb], t)
        w_new[sb + j] = (1.0 - t) * w[sb + k] + t * w[sb + kb]


# ---------------------------------------------------------------------------------------------
# prediction (one thread per vertex; the thread also owns segment i if there is one)


@wp.kernel
def predict(
    layout: Layout,
    dev: Devices,
    params: Params,
    fault: wp.array(dtype=wp.int32),
    tip_force: wp.array(dtype=wp.vec3),
    x_in: wp.array(dtype=wp.vec3),
    v_in: wp.array(dtype=wp.vec3),
    q_in: wp.array(dtype=wp.quat),
    w_in: wp.array(dtype=wp.vec3),
    u_in: wp.array(dtype=float),
    x: wp.array(dtype=wp.vec3),
    x_prev: wp.array(dtype=wp.vec3),
    q: wp.array(dtype=wp.quat),
    q_prev: wp.array(dtype=wp.quat),
    u: wp.array(dtype=float),
    lam: wp.array(dtype=wp.spatial_vectord),
):
    tid = wp.tid()
    e, d, i = vertex_owner(layout, dev, tid)
    if fault[e] != 0:
        return
    n = dev.n_vertices[d]
    vb = e * layout.vertices_per_env + dev.vertex_offset[d]
    u[tid] = u_in[tid]
    xs = x_in[tid]
    x_prev[tid] = xs
    if i == n - 1:
        x[tid] = xs  # the pinned proximal end (placed by advance_and_resample)
    else:
        # damp the old velocity, not the new impulse: the equilibrium must not depend on it
        vel = v_in[tid] * wp.exp(-params.damping * params.dt) + params.dt * params.gravity
        if i == 0:
            vel += params.dt * tip_force[e * layout.n_devices + d] / vertex_mass(
                dev, d, u_in, vb, i, n)
        x[tid] = xs + params.dt * vel
    if i < n - 1:
        s = e * layout.segments_per_env + dev.segment_offset[d] + i
        qs = q_in[s]
        q_prev[s] = qs
        lam[s] = wp.spatial_vectord()
        om = w_in[s] * wp.exp(-params.angular_damping * params.dt)
        q[s] = rotate_body(qs, params.dt * om)


# ---------------------------------------------------------------------------------------------
# the direct solve (one thread per rod), in double precision: the bending part of a long chain
# has a condition number growing like (L / h)^4, beyond what float32 can carry.

F64 = wp.float64
D0 = wp.constant(wp.float64(0.0))
D_HALF = wp.constant(wp.float64(0.5))
D1 = wp.constant(wp.float64(1.0))
D4 = wp.constant(wp.float64(4.0))


@wp.func
def skew_d(a: wp.vec3d):
    return wp.mat33d(D0, -a[2], a[1], a[2], D0, -a[0], -a[1], a[0], D0)


@wp.func
def block66_d(a: wp.mat33d, b: wp.mat33d, c: wp.mat33d, d: wp.mat33d):
    """[[a, b], [c, d]] as a 6x6 matrix."""
    m = wp.spatial_matrixd()
    for i in range(3):
        for j in range(3):
            m[i, j] = a[i, j]
            m[i, j + 3] = b[i, j]
            m[i + 3, j] = c[i, j]
            m[i + 3, j + 3] = d[i, j]
    return m


@wp.func
def sub33_d(m: wp.spatial_matrixd, r: int, c: int):
    return wp.mat33d(m[r, c], m[r, c + 1], m[r, c + 2],
                     m[r + 1, c], m[r + 1, c + 1], m[r + 1, c + 2],
                     m[r + 2, c], m[r + 2, c + 1], m[r + 2, c + 2])


@wp.func
def inverse66_d(m: wp.spatial_matrixd):
    """Inverse of an SPD 6x6 matrix through its 3x3 Schur complement."""
    p_inv = wp.inverse(sub33_d(m, 0, 0))
    q = sub33_d(m, 0, 3)
    r = sub33_d(m, 3, 0)
    s_inv = wp.inverse(sub33_d(m, 3, 3) - r * p_inv * q)
    pq = p_inv * q
    rp = r * p_inv
    return block66_d(p_inv + pq * s_inv * rp, -(pq * s_inv), -(s_inv * rp), s_inv)


@wp.func
def schur_inverse(diag: wp.spatial_matrixd, rhs: wp.spatial_vectord, p_prev: wp.spatial_matrixd,
                  v_prev: wp.spatial_vectord):
    """First half of a block Thomas step: S^-1 and r for S = B - P', r = D - v' (P' = K G'
    and v' = K y' from the row eliminated before, K its coupling to this row; zeros before
    the first row, which leave B and D exactly as they are). No branch for the first row: on
    sm_90 it kept both versions of S alive and doubled solve_rods' spill frame (392 -> 184
    bytes without it)."""
    return inverse66_d(diag - p_prev), rhs - v_prev


@wp.func
def eliminate_with(dinv: wp.spatial_matrixd, r: wp.spatial_vectord, fwd: wp.spatial_matrixd):
    """Second half: G = S^-1 F and y = S^-1 r (F = ``fwd``, the coupling to the next row),
    and the next row's corrections P = F^T G, v = F^T y (its coupling back to this row is
    F^T). Returns (G, y, P, v). Forming P and v here rather than in the next step keeps one
    6x6 block fewer alive across the loop (G' and F' are not carried)."""
    g = dinv * fwd
    y = dinv * r
    ft = wp.transpose(fwd)
    return g, y, ft * g, ft * y


@wp.func
def eliminate_row(diag: wp.spatial_matrixd, rhs: wp.spatial_vectord, p_prev: wp.spatial_matrixd,
                  v_prev: wp.spatial_vectord, fwd: wp.spatial_matrixd):
    """One block Thomas step (schur_inverse, then eliminate_with): (G, y, P, v)."""
    dinv, r = schur_inverse(diag, rhs, p_prev, v_prev)
    return eliminate_with(dinv, r, fwd)


@wp.func
def top3_d(v: wp.spatial_vectord):
    return wp.vec3d(v[0], v[1], v[2])


@wp.func
def bottom3_d(v: wp.spatial_vectord):
    return wp.vec3d(v[3], v[4], v[5])


@wp.func
def stack6_d(a: wp.vec3d, b: wp.vec3d):
    return wp.spatial_vectord(a[0], a[1], a[2], b[0], b[1], b[2])


@wp.struct
class RodArrays:
    """What a rod solve reads and writes besides its scratch (one per State and solver): the
    arguments the Thomas kernel and rod_parallel's assembling kernels share."""

    insertion_frame: wp.array(dtype=wp.quat)
    rotation: wp.array(dtype=float)
    u: wp.array(dtype=float)  # material coordinates
    x: wp.array(dtype=wp.vec3)
    q: wp.array(dtype=wp.quat)
    lam: wp.array(dtype=wp.spatial_vectord)
    contact_normal: wp.array(dtype=wp.vec3)
    inserted: wp.array(dtype=float)
    slaved: wp.array(dtype=wp.int32)
    tip_shape: wp.array(dtype=float)
    laid_rest: wp.array(dtype=wp.quat)
    # per vertex: the wall's displacements of it over the control step (the hold's share of
    # the solve's moves here; the projections' in contact_kernels), for wall_loads
    wall_push: wp.array(dtype=wp.vec3)


@wp.func
def unpack_rods(r: RodArrays):
    return (r.insertion_frame, r.rotation, r.u, r.x, r.q, r.lam, r.contact_normal, r.inserted,
            r.slaved, r.tip_shape, r.laid_rest)


@wp.struct
class BlockJacobian:
    c_s: wp.vec3d  # stretch-shear violation
    c_b: wp.vec3d  # bend-twist violation
    js: wp.mat33d  # d C_s / d theta_j
    ba: wp.mat33d  # d C_b / d theta_j
    bb: wp.mat33d  # d C_b / d theta_{j+1}
    inv_l: wp.float64
    alpha_s: wp.float64  # compliance / dt^2
    alpha_b: wp.vec3d


@wp.struct
class RowJacobians:
    """Per block row, the Jacobian pieces the update needs (written where the row is
    assembled, read by apply_updates)."""

    js: wp.array(dtype=wp.mat33d)
    ba: wp.array(dtype=wp.mat33d)
    bb: wp.array(dtype=wp.mat33d)
    inv_l: wp.array(dtype=wp.float64)


@wp.func
def store_jacobian(cur: BlockJacobian, k: int, jac: RowJacobians):
    """Row k's Jacobian pieces for apply_updates."""
    jac.js[k] = cur.js
    jac.ba[k] = cur.ba
    jac.bb[k] = cur.bb
    jac.inv_l[k] = cur.inv_l


@wp.func
def block_jacobian(dev: Devices, d: int, params: Params, x: wp.array(dtype=wp.vec3),
                   q: wp.array(dtype=wp.quat), u: wp.array(dtype=float), vb: int, sb: int,
                   j: int, n: int, pin_q: wp.quat, inner_inserted: float,
                   outer_inserted: float, shape: float, inner_shape: float,
                   laid: wp.array(dtype=wp.quat)):
    """Violations and Jacobians of block j. The last block bends against the clamp frame at
    the insertion point (a ghost segment outside the patient, of zero length and infinite
    inertia), so that the clamp sits at the proximal vertex itself."""
    bj = BlockJacobian()
    l_j = F64(u[vb + j + 1] - u[vb + j])
    qj = wp.quatd(q[sb + j])
    bj.inv_l = D1 / l_j
    bj.c_s = (wp.vec3d(x[vb + j]) - wp.vec3d(x[vb + j + 1])) * bj.inv_l \
        - wp.quat_rotate(qj, wp.vec3d(D0, D0, D1))
    d1 = wp.quat_rotate(qj, wp.vec3d(D1, D0, D0))
    d2 = wp.quat_rotate(qj, wp.vec3d(D0, D1, D0))
    bj.js = wp.mat33d(d2[0], -d1[0], D0, d2[1], -d1[1], D0, d2[2], -d1[2], D0)
    dt2 = F64(params.dt) * F64(params.dt)
    bj.alpha_s = D1 / (F64(dev.axial_stiffness[d]) * l_j * dt2)
    l_k = float(0.0)
    q_k = pin_q
    if j < n - 2:
        l_k = u[vb + j + 2] - u[vb + j + 1]
        q_k = q[sb + j + 1]
    l_m = D_HALF * (l_j + F64(l_k))
    m_j = u[vb + j] + 0.5 * float(l_j)
    m_k = u[vb + j + 1] + 0.5 * l_k
    soft = F64(stiffness_scale(dev, d, u[vb + j + 1]))  # at the joint between j and j + 1
    ei = F64(dev.bending_stiffness[d]) * soft
    gj = F64(dev.torsional_stiffness[d]) * soft
    phi = shape * (tip_turning(dev, d, m_k) - tip_turning(dev, d, m_j))
    if d == params.coax_outer and inner_inserted - (outer_inserted - u[vb + j + 1]) > 0.0:
        # the inner device runs through this joint: one combined rod (SOFA BeamAdapter's
        # InterventionalRadiologyController). Two coincident rods forced onto one centerline
        # are in equilibrium with EI_c + EI_w and the stiffness-weighted rest curvature
        # (EI_c k_c + EI_w k_w) / (EI_c + EI_w). The inner material point at the same arc from
        # the insertion point is u_w = u_c + (L_w - L_c).
        di = params.coax_inner
        shift = inner_inserted - outer_inserted
        ei_w = F64(dev.bending_stiffness[di]) * F64(stiffness_scale(dev, di,
                                                                    u[vb + j + 1] + shift))
        phi_w = inner_shape * (tip_turning(dev, di, m_k + shift)
                               - tip_turning(dev, di, wp.max(m_j + shift, 0.0)))
        phi = float((ei * F64(phi) + ei_w * F64(phi_w)) / (ei + ei_w))
        ei = ei + ei_w
    r0 = wp.quatd(wp.quat_from_axis_angle(wp.vec3(1.0, 0.0, 0.0), phi))
    if shape < 1.0:
        # after a reset the rod starts at rest in the shape it was laid in and moves to its
        # own rest shape as ``shape`` goes 0 -> 1 (relax_envs)
        lr = wp.quatd(laid[sb + j])
        if wp.dot(lr, r0) < D0:
            lr = -lr
        r0 = wp.normalize(F64(1.0 - shape) * lr + F64(shape) * r0)
    r = wp.quat_inverse(qj) * wp.quatd(q_k)
    sgn = D1
    if wp.dot(r, r0) < D0:
        sgn = -D1
    rv = wp.vec3d(r[0], r[1], r[2])
    bj.c_b = sgn * rv - wp.vec3d(r0[0], r0[1], r0[2])
    eye = wp.identity(n=3, dtype=wp.float64)
    bj.ba = (-D_HALF * sgn) * (r[3] * eye - skew_d(rv))
    bj.bb = (D_HALF * sgn) * (r[3] * eye + skew_d(rv))
    bj.alpha_b = wp.vec3d(l_m / (D4 * ei * dt2), l_m / (D4 * ei * dt2), l_m / (D4 * gj * dt2))
    return bj


@wp.func
def inverse_inertia(dev: Devices, d: int, u: wp.array(dtype=float), vb: int, j: int, n: int,
                    slaved: wp.array(dtype=wp.int32)):
    """Body-frame inverse rotational inertia of segment j (zero for the clamp frame and for a
    segment of the inner device lying inside the outer one: it is carried by it)."""
    if j >= n - 1:
        return wp.mat33d()
    if slaved[vb + j] != 0 and slaved[vb + j + 1] != 0:
        return wp.mat33d()
    inertia = F64(dev.inertia_per_length[d]) * F64(u[vb + j + 1] - u[vb + j])
    return wp.mat33d(D1 / inertia, D0, D0, D0, D1 / inertia, D0, D0, D0, D_HALF / inertia)


@wp.func
def carried_mass_factor(dev: Devices, params: Params, d: int, u_i: float, l_in: float,
                        l_out: float):
    """Mass of the outer device's vertex relative to its own: where the inner device is
    inside, the combined rod carries the wire too (in place of the lumen's blood)."""
    if d != params.coax_outer or l_in - (l_out - u_i) <= 0.0:
        return 1.0
    di = params.coax_inner
    own = dev.mass_per_length[d]
    # the wire's own added mass and the lumen blood it displaces are both not carried
    return (own + dev.mass_per_length[di] - 2.0 * dev.fluid_area_mass[di]) / own


@wp.func
def wall_hold(params: Params, d: int):
    """How strongly device d's touching vertices are held along the wall normal in the solve
    (SolverConfig.contact_filter, or inner_contact_filter for the wire of a coaxial pair)."""
    if d == params.coax_inner:
        return params.inner_contact_filter
    return params.contact_filter


@wp.func
def inverse_mass(dev: Devices, d: int, u: wp.array(dtype=float), vb: int, i: int, n: int,
                 contact_normal: wp.array(dtype=wp.vec3), beta: float,
                 slaved: wp.array(dtype=wp.int32), carried: float):
    """Inverse mass matrix of vertex i (zero for the pinned proximal one). With beta > 0 a
    vertex touching the wall is held along the wall normal inside the rod solve (constraint
    filtering, Baraff and Witkin 1998)."""
    if i >= n - 1 or slaved[vb + i] != 0:
        return wp.mat33d()
    nrm = wp.vec3d(contact_normal[vb + i])
    w = D1 / F64(vertex_mass(dev, d, u, vb, i, n) * carried)
    return w * (wp.identity(n=3, dtype=wp.float64) - F64(beta) * wp.outer(nrm, nrm))


@wp.func
def phase_rod(layout: Layout, params: Params, k: int, phase: int):
    """(environment, device) of the k-th rod a rod-solve ``phase`` works on: phase 0 every rod,
    1 all but the coaxial inner device, 2 only the inner device (``phase_rods`` counts them).
    Launching only the phase's rods keeps a coaxial pair's warps full (with one thread per rod
    of every device, half of each warp returned at once in phases 1 and 2)."""
    nd = layout.n_devices
    if phase == 1:
        e = k / (nd - 1)
        d = k - e * (nd - 1)
        if d >= params.coax_inner:
            d = d + 1
        return e, d
    if phase == 2:
        return k, params.coax_inner
    e = k / nd
    return e, k - e * nd


@wp.func
def pair_lengths(layout: Layout, params: Params, inserted: wp.array(dtype=float), e: int):
    """The inner and outer device's inserted lengths of env e (zeros without a pair)."""
    l_in = float(0.0)
    l_out = float(0.0)
    if params.coax_inner >= 0:
        l_in = inserted[e * layout.n_devices + params.coax_inner]
        l_out = inserted[e * layout.n_devices + params.coax_outer]
    return l_in, l_out


@wp.func
def rod_context(layout: Layout, params: Params, insertion_frame: wp.array(dtype=wp.quat),
                rotation: wp.array(dtype=float), inserted: wp.array(dtype=float),
                tip_shape: wp.array(dtype=float), e: int, rod: int):
    """What a rod's rows need besides its own arrays: the clamp frame at the insertion point
    (turned by the hub rotation), the inner and outer device's inserted lengths (0 without a
    coaxial pair), the rod's and the inner device's tip-shape ramps."""
    pin_q = insertion_frame[e] * wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), rotation[rod])
    l_in, l_out = pair_lengths(layout, params, inserted, e)
    inner_shape = float(1.0)
    if params.coax_inner >= 0:
        inner_shape = tip_shape[e * layout.n_devices + params.coax_inner]
    return pin_q, l_in, l_out, tip_shape[rod], inner_shape


@wp.func
def row_diagonal(dev: Devices, d: int, params: Params, u: wp.array(dtype=float),
                 lam: wp.array(dtype=wp.spatial_vectord),
                 contact_normal: wp.array(dtype=wp.vec3), slaved: wp.array(dtype=wp.int32),
                 vb: int, sb: int, j: int, n: int, l_in: float, l_out: float,
                 cur: BlockJacobian):
    """Row j's 6x6 diagonal block and right-hand side from its Jacobians ``cur``."""
    beta = wall_hold(params, d)
    eye = wp.identity(n=3, dtype=wp.float64)
    wt_j = inverse_inertia(dev, d, u, vb, j, n, slaved)
    wt_k = inverse_inertia(dev, d, u, vb, j + 1, n, slaved)
    w_j = inverse_mass(dev, d, u, vb, j, n, contact_normal, beta, slaved,
                       carried_mass_factor(dev, params, d, u[vb + j], l_in, l_out))
    w_k = inverse_mass(dev, d, u, vb, j + 1, n, contact_normal, beta, slaved,
                       carried_mass_factor(dev, params, d, u[vb + j + 1], l_in, l_out))
    ss = (cur.inv_l * cur.inv_l) * (w_j + w_k) + cur.alpha_s * eye \
        + cur.js * wt_j * wp.transpose(cur.js)
    sbm = cur.js * wt_j * wp.transpose(cur.ba)
    bbm = cur.ba * wt_j * wp.transpose(cur.ba) + cur.bb * wt_k * wp.transpose(cur.bb) \
        + wp.diag(cur.alpha_b)
    lam_j = lam[sb + j]
    b_j = stack6_d(-cur.c_s - cur.alpha_s * top3_d(lam_j),
                   -cur.c_b - wp.cw_mul(cur.alpha_b, bottom3_d(lam_j)))
    return block66_d(ss, sbm, wp.transpose(sbm), bbm), b_j


@wp.func
def row_coupling(dev: Devices, d: int, params: Params, u: wp.array(dtype=float),
                 contact_normal: wp.array(dtype=wp.vec3), slaved: wp.array(dtype=wp.int32),
                 vb: int, j: int, n: int, l_in: float, l_out: float, cur: BlockJacobian,
                 nxt: BlockJacobian):
    """The 6x6 block coupling row j to row j + 1 from their Jacobians ``cur`` and ``nxt``."""
    wt_k = inverse_inertia(dev, d, u, vb, j + 1, n, slaved)
    w_k = inverse_mass(dev, d, u, vb, j + 1, n, contact_normal, wall_hold(params, d), slaved,
                       carried_mass_factor(dev, params, d, u[vb + j + 1], l_in, l_out))
    return block66_d((-cur.inv_l * nxt.inv_l) * w_k, wp.mat33d(),
                     cur.bb * wt_k * wp.transpose(nxt.js),
                     cur.bb * wt_k * wp.transpose(nxt.ba))


@wp.func
def coupling_to_next(dev: Devices, d: int, params: Params, x: wp.array(dtype=wp.vec3),
                     q: wp.array(dtype=wp.quat), u: wp.array(dtype=float),
                     contact_normal: wp.array(dtype=wp.vec3), slaved: wp.array(dtype=wp.int32),
                     laid: wp.array(dtype=wp.quat), vb: int, sb: int, j: int, n: int,
                     pin_q: wp.quat, l_in: float, l_out: float, shape: float,
                     inner_shape: float, cur: BlockJacobian):
    """row_coupling of row j (Jacobians ``cur``) to row j + 1, whose Jacobians are computed
    here; zero for the last row."""
    if j + 1 >= n - 1:
        return wp.spatial_matrixd()
    nxt = block_jacobian(dev, d, params, x, q, u, vb, sb, j + 1, n, pin_q, l_in, l_out,
                         shape, inner_shape, laid)
    return row_coupling(dev, d, params, u, contact_normal, slaved, vb, j, n, l_in, l_out, cur,
                        nxt)


@wp.func
def assemble_row(dev: Devices, d: int, params: Params, x: wp.array(dtype=wp.vec3),
                 q: wp.array(dtype=wp.quat), u: wp.array(dtype=float),
                 lam: wp.array(dtype=wp.spatial_vectord),
                 contact_normal: wp.array(dtype=wp.vec3), slaved: wp.array(dtype=wp.int32),
                 laid: wp.array(dtype=wp.quat), vb: int, sb: int, j: int, n: int,
                 pin_q: wp.quat, l_in: float, l_out: float, shape: float, inner_shape: float,
                 cur: BlockJacobian):
    """Row j of the rod's system from its Jacobians ``cur``: the 6x6 diagonal block, the
    right-hand side and the block coupling it to row j + 1 (zero for the last row). Shared
    by the one-thread-per-segment assembly and the twisted solver (rod_parallel.py)."""
    a_jj, b_j = row_diagonal(dev, d, params, u, lam, contact_normal, slaved, vb, sb, j, n,
                             l_in, l_out, cur)
    u_j = coupling_to_next(dev, d, params, x, q, u, contact_normal, slaved, laid, vb, sb, j, n,
                           pin_q, l_in, l_out, shape, inner_shape, cur)
    return a_jj, b_j, u_j


@wp.func
def vertex_move(dev: Devices, d: int, params: Params, u: wp.array(dtype=float),
                contact_normal: wp.array(dtype=wp.vec3), slaved: wp.array(dtype=wp.int32),
                vb: int, j: int, n: int, l_in: float, l_out: float, inv_l: wp.float64,
                dls: wp.vec3d, inv_l_prev: wp.float64, dls_prev: wp.vec3d):
    """dx of vertex j from the stretch parts of rows j and j - 1: the unconstrained update,
    less the wall's held part of it (zero for a carried or pinned-by-slaving vertex)."""
    w_free = D1 / F64(vertex_mass(dev, d, u, vb, j, n) * carried_mass_factor(
        dev, params, d, u[vb + j], l_in, l_out))
    if slaved[vb + j] != 0:
        w_free = D0
    beta = wall_hold(params, d)
    nrm = wp.vec3d(contact_normal[vb + j])
    dx = w_free * (inv_l * dls - inv_l_prev * dls_prev)
    if beta > 0.0 and wp.length_sq(nrm) > D_HALF:
        dx = dx - F64(beta) * wp.dot(nrm, dx) * nrm
    return dx


@wp.func
def apply_row(dev: Devices, d: int, params: Params, u: wp.array(dtype=float),
              x: wp.array(dtype=wp.vec3), q: wp.array(dtype=wp.quat),
              contact_normal: wp.array(dtype=wp.vec3), slaved: wp.array(dtype=wp.int32),
              vb: int, sb: int, j: int, n: int, l_in: float, l_out: float,
              inv_l: wp.float64, js: wp.mat33d, ba: wp.mat33d, dl: wp.spatial_vectord,
              inv_l_prev: wp.float64, dls_prev: wp.vec3d, dlb_prev: wp.vec3d,
              bb_prev: wp.mat33d, wall_push: wp.array(dtype=wp.vec3)):
    """dx = W J^T dlambda for vertex j and dtheta = W_theta J^T dlambda for segment j, from row
    j's Jacobians and solution and row j - 1's (zeros for j = 0), with the wall's hold (the
    normal frozen as in the solve). There is no release here: contain_vertices sets every
    vertex's contact normal before the next solve (a release written here was never read:
    removing it left runs bit-identical; a unilateral release that contain_vertices did read,
    tried in the sixth session, changed nothing measurable on the scripted A2L pair)."""
    dls = top3_d(dl)
    dlb = bottom3_d(dl)
    dx = vertex_move(dev, d, params, u, contact_normal, slaved, vb, j, n, l_in, l_out, inv_l,
                     dls, inv_l_prev, dls_prev)
    x[vb + j] = x[vb + j] + wp.vec3(dx)
    beta = wall_hold(params, d)
    if beta > 0.0 and beta < 1.0 and slaved[vb + j] == 0:
        nrm = contact_normal[vb + j]
        if wp.length_sq(nrm) > 0.5:
            # the hold removed beta (n . dx_free) n, dx = dx_free - that: the wall's share
            held = F64(beta / (1.0 - beta)) * wp.dot(wp.vec3d(nrm), dx)
            wall_push[vb + j] = wall_push[vb + j] - wp.vec3(held * wp.vec3d(nrm))
    wt_j = inverse_inertia(dev, d, u, vb, j, n, slaved)
    dth = wt_j * (wp.transpose(js) * dls + wp.transpose(ba) * dlb
                  + wp.transpose(bb_prev) * dlb_prev)
    q[sb + j] = rotate_body(q[sb + j], wp.vec3(dth))


@wp.func
def rod_step_scale(dev: Devices, d: int, params: Params, u: wp.array(dtype=float),
                   contact_normal: wp.array(dtype=wp.vec3), slaved: wp.array(dtype=wp.int32),
                   vb: int, sb: int, n: int, l_in: float, l_out: float,
                   dlam: wp.array(dtype=wp.spatial_vectord)):
    """The damped step of one rod solve (SolverConfig.max_step): 1, or max_step over the
    largest vertex move of the undamped update, so that the whole update (every dlambda,
    hence every dx and dtheta) is scaled by one factor and no vertex moves further."""
    if params.max_step <= 0.0 or d != params.coax_inner:
        return D1
    big = D0
    inv_lp = D0
    dlsp = wp.vec3d()
    for j in range(n - 1):
        inv_lj = D1 / F64(u[vb + j + 1] - u[vb + j])
        dlsj = top3_d(dlam[sb + j])
        big = wp.max(big, wp.length(vertex_move(dev, d, params, u, contact_normal, slaved,
                                                vb, j, n, l_in, l_out, inv_lj, dlsj, inv_lp,
                                                dlsp)))
        inv_lp = inv_lj
        dlsp = dlsj
    if big > F64(params.max_step):
        return F64(params.max_step) / big
    return D1


@wp.func
def active_rows(params: Params, slaved: wp.array(dtype=wp.int32), d: int, vb: int, n: int):
    """How many leading rows of rod d's system can move anything: all n - 1, except for the
    inner device of a coaxial pair, whose part carried inside the outer one (slaved vertices,
    and the segments between them, have no mobility) ends in rows that touch only immobile
    vertices and frames. Row j couples x_j, x_j+1, theta_j and theta_j+1, so every row past the
    last free vertex f is immobile and decoupled (its coupling to row f is exactly zero):
    solving rows 0..f alone gives the same dlambda there, bit for bit, and the wire's solve
    shrinks to its free part (a navigating pair's: tens of rows of 119)."""
    ns = n - 1
    if d != params.coax_inner:
        return ns
    last_free = int(-1)
    for k in range(n):
        i = n - 1 - k
        if slaved[vb + i] == 0:
            last_free = i
            break
    return wp.min(last_free + 1, ns)


def _solve_rods_kernel(split: bool):
    """``solve_rods`` (split False) or ``solve_rods_split`` (True) as its own kernel: a flag
    known at compile time leaves the other path's registers out (sm_90 stack frame 192 bytes
    for the split kernel against 280 with a runtime flag)."""

    def solve_rods(
        layout: Layout,
        dev: Devices,
        params: Params,
        fault: wp.array(dtype=wp.int32),
        rods: RodArrays,
        scratch_g: wp.array(dtype=wp.spatial_matrixd),
        scratch_y: wp.array(dtype=wp.spatial_vectord),
        phase: int,
        jac: RowJacobians,
    ):
        """One XPBD iteration for a whole rod: assemble and solve the block-tridiagonal
        system (block Thomas algorithm), then apply dx = W J^T dlambda, dtheta = W_theta J^T
        dlambda. ``phase`` 0 solves every rod; with a coaxial pair, 1 solves all but the inner
        device and 2 only the inner one, so that the wire's free part is solved after the
        catheter that carries the rest of it has moved (one thread per rod of the phase:
        phase_rod). With ``split`` the rows' Jacobian pieces go to ``jac`` and the kernel ends
        with dlambda in ``scratch_y``: the update is then applied one thread per segment
        (rod_parallel.step_scales, apply_updates; SolverConfig.thomas_apply), taking the apply
        loop off the rod's serial chain. Same numbers either way. The inner device of a
        coaxial pair solves only its rows up to its last free vertex (active_rows; the rest
        get dlambda 0: they move nothing either way)."""
        e, d = phase_rod(layout, params, wp.tid(), phase)
        if fault[e] != 0:
            return
        rod = e * layout.n_devices + d
        insertion_frame, rotation, u, x, q, lam, contact_normal, inserted, slaved, tip_shape, \
            laid_rest = unpack_rods(rods)
        n = dev.n_vertices[d]
        ns = n - 1
        vb = e * layout.vertices_per_env + dev.vertex_offset[d]
        sb = e * layout.segments_per_env + dev.segment_offset[d]
        pin_q, l_in, l_out, shape, inner_shape = rod_context(layout, params, insertion_frame,
                                                             rotation, inserted, tip_shape, e, rod)

        rows = active_rows(params, slaved, d, vb, n)
        p_prev = wp.spatial_matrixd()  # U_{j-1}^T G_{j-1}
        v_prev = wp.spatial_vectord()  # U_{j-1}^T y_{j-1}
        for j in range(rows):
            # row j's Jacobians are computed again here rather than carried from the row before,
            # and the coupling only once S^-1 is formed: with the Schur corrections formed one
            # step early (eliminate_with) that took this kernel's stack frame on sm_90 (spilled
            # registers, at 255 per thread) from 1912 to 392 bytes, and dropping the first-row
            # branch (schur_inverse) to 184 (seventh session; the frame is read from the cubin's
            # .nv.info, tools/precompile_cuda.py --resources)
            cur = block_jacobian(dev, d, params, x, q, u, vb, sb, j, n, pin_q, l_in, l_out,
                                 shape, inner_shape, laid_rest)
            a_jj, b_j = row_diagonal(dev, d, params, u, lam, contact_normal, slaved, vb, sb, j, n,
                                     l_in, l_out, cur)
            dinv, r_j = schur_inverse(a_jj, b_j, p_prev, v_prev)
            u_j = coupling_to_next(dev, d, params, x, q, u, contact_normal, slaved, laid_rest, vb,
                                   sb, j, n, pin_q, l_in, l_out, shape, inner_shape, cur)
            g_j, y_j, p_prev, v_prev = eliminate_with(dinv, r_j, u_j)
            scratch_g[sb + j] = g_j
            scratch_y[sb + j] = y_j
            if wp.static(split):
                store_jacobian(cur, sb + j, jac)
        for j in range(rows, ns):  # immobile rows: no update (the step scale and apply read 0)
            scratch_y[sb + j] = wp.spatial_vectord()
        # back substitution: dlambda_j = y_j - G_j dlambda_{j+1}
        if rows > 0:
            dl_next = scratch_y[sb + rows - 1]
            for jj in range(rows - 1):
                j = rows - 2 - jj
                dl = scratch_y[sb + j] - scratch_g[sb + j] * dl_next
                scratch_y[sb + j] = dl
                dl_next = dl
        if wp.static(split):
            return
        scale = rod_step_scale(dev, d, params, u, contact_normal, slaved, vb, sb, n, l_in, l_out,
                               scratch_y)
        # apply the update; Jacobians of block j are taken before q_j moves
        bb_prev = wp.mat33d()
        dlb_prev = wp.vec3d()
        dls_prev = wp.vec3d()
        inv_l_prev = D0
        for j in range(rows):
            bj = block_jacobian(dev, d, params, x, q, u, vb, sb, j, n, pin_q, l_in, l_out,
                                shape, inner_shape, laid_rest)
            dl = scale * scratch_y[sb + j]
            lam[sb + j] = lam[sb + j] + dl
            apply_row(dev, d, params, u, x, q, contact_normal, slaved, vb, sb, j, n, l_in, l_out,
                      bj.inv_l, bj.js, bj.ba, dl, inv_l_prev, dls_prev, dlb_prev, bb_prev,
                      rods.wall_push)
            bb_prev = bj.bb
            dlb_prev = bottom3_d(dl)
            dls_prev = top3_d(dl)
            inv_l_prev = bj.inv_l
        # the proximal vertex is pinned (inverse mass 0): nothing to apply there

    return wp.kernel(solve_rods, name="solve_rods_split" if split else "solve_rods")


solve_rods = _solve_rods_kernel(False)
solve_rods_split = _solve_rods_kernel(True)


# ---------------------------------------------------------------------------------------------
# velocities and faults (one thread per vertex)


@wp.kernel
def update_velocities(
    layout: Layout,
    dev: Devices,
    params: Params,
    x: wp.array(dtype=wp.vec3),
    x_prev: wp.array(dtype=wp.vec3),
    q: wp.array(dtype=wp.quat),
    q_prev: wp.array(dtype=wp.quat),
    u: wp.array(dtype=float),
    v: wp.array(dtype=wp.vec3),
    w: wp.array(dtype=wp.vec3),
    fault: wp.array(dtype=wp.int32),
):
    tid = wp.tid()
    e, d, i = vertex_owner(layout, dev, tid)
    if fault[e] != 0:
        return
    n = dev.n_vertices[d]
    vel = (x[tid] - x_prev[tid]) / params.dt
    v[tid] = vel
    bad = not (wp.isfinite(vel) and wp.length(vel) < params.max_speed)
    if i < n - 1:
        s = e * layout.segments_per_env + dev.segment_offset[d] + i
        r = wp.quat_inverse(q_prev[s]) * q[s]
        sgn = 1.0
        if r[3] < 0.0:
            sgn = -1.0
        w[s] = (2.0 * sgn / params.dt) * wp.vec3(r[0], r[1], r[2])
        stretch = segment_stretch(x, u, tid)
        if not (wp.isfinite(q[s]) and stretch < params.max_stretch):
            bad = True
    if bad:
        fault[e] = 1


@wp.kernel
def check_stretch(
    layout: Layout,
    dev: Devices,
    limit: float,
    x: wp.array(dtype=wp.vec3),
    u: wp.array(dtype=float),
    fault: wp.array(dtype=wp.int32),
):
    """At the end of a control step: an environment with a segment stretched to ``limit``
    times its rest length or more is flagged (SolverConfig.max_stretch; within the step only
    ``max_substep_stretch`` flags, in update_velocities). One thread per vertex."""
    tid = wp.tid()
    e, d, i = vertex_owner(layout, dev, tid)
    if fault[e] != 0:
        return
    if i < dev.n_vertices[d] - 1:
        if not (segment_stretch(x, u, tid) < limit):
            fault[e] = 1


# ---------------------------------------------------------------------------------------------
# reset (one thread per rod): straight along the access axis


@wp.kernel
def reset_rods(
    layout: Layout,
    dev: Devices,
    mask: wp.array(dtype=wp.int32),
    length: wp.array(dtype=float),
    insertion_point: wp.array(dtype=wp.vec3),
    insertion_frame: wp.array(dtype=wp.quat),
    inserted: wp.array(dtype=float),
    rotation: wp.array(dtype=float),
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    q: wp.array(dtype=wp.quat),
    w: wp.array(dtype=wp.vec3),
    u: wp.array(dtype=float),
    fault: wp.array(dtype=wp.int32),
    tip_shape: wp.array(dtype=float),
):
    rod = wp.tid()
    e = rod / layout.n_devices
    d = rod - e * layout.n_devices
    if mask[e] == 0:
        return
    tip_shape[rod] = 0.0  # laid straight: the rest curvature comes back over the next steps
    n = dev.n_vertices[d]
    vb = e * layout.vertices_per_env + dev.vertex_offset[d]
    sb = e * layout.segments_per_env + dev.segment_offset[d]
    ell = wp.clamp(length[rod], dev.min_inserted[d], dev.max_inserted[d])
    inserted[rod] = ell
    rotation[rod] = 0.0
    law = spacing_for(dev, d, n, ell)
    for i in range(n):
        u[vb + i] = material_coordinate(law, i, n, ell)
        v[vb + i] = wp.vec3(0.0)
    # straight along the access axis: the tip relaxes to its rest shape inside the lumen
    # (placing the curved rest shape directly could put it through the wall)
    qk = insertion_frame[e]
    x[vb + n - 1] = insertion_point[e]
    for jj in range(n - 1):
        j = n - 2 - jj
        q[sb + j] = qk
        w[sb + j] = wp.vec3(0.0)
        x[vb + j] = x[vb + j + 1] + (u[vb + j + 1] - u[vb + j]) * d3_of(qk)
    if d == 0:
        fault[e] = 0


@wp.kernel
def capture_laid_rest(
    layout: Layout,
    dev: Devices,
    mask: wp.array(dtype=wp.int32),
    insertion_frame: wp.array(dtype=wp.quat),
    rotation: wp.array(dtype=float),
    q: wp.array(dtype=wp.quat),
    laid_rest: wp.array(dtype=wp.quat),
    tip_shape: wp.array(dtype=float),
):
    """Take the current shape of every rod of the masked environments as its rest shape
    (``laid_rest``, the relative rotation of consecutive segments; the last one against the
    clamp frame) and set ``tip_shape`` to 0, so that the solver moves the rod from it to the
    device's own rest shape over ``SolverConfig.shape_relax_time``. One thread per rod."""
    rod = wp.tid()
    e = rod / layout.n_devices
    d = rod - e * layout.n_devices
    if mask[e] == 0:
        return
    n = dev.n_vertices[d]
    sb = e * layout.segments_per_env + dev.segment_offset[d]
    pin_q = insertion_frame[e] * wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), rotation[rod])
    for j in range(n - 1):
        q_k = pin_q
        if j < n - 2:
            q_k = q[sb + j + 1]
        laid_rest[sb + j] = wp.normalize(wp.quat_inverse(q[sb + j]) * q_k)
    tip_shape[rod] = 0.0
