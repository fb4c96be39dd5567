"""The rod solve of ``rod_kernels.solve_rods`` spread over one thread per segment.

``solve_rods`` gives each rod one thread, which assembles the block-tridiagonal system of the
linearised XPBD step, runs the block Thomas algorithm along the rod and applies the update: a
chain of ~160 dependent 6x6 float64 block steps. On a GPU that chain is the control step's
latency, whatever the batch (about 1 ms per solve, ~100 ms per control step for the coaxial
pair), while a few environments leave almost every core idle.

Here the same system is solved with parallel cyclic reduction (PCR; Hockney 1965, Hockney and
Jesshope 1981, block form as in Hirshman et al. 2010, "BCYCLIC"): one thread per block row,
``ceil(log2 N)`` levels, each eliminating the couplings at distance ``s`` and doubling it,

    alpha_j = -A_j B_{j-s}^-1,   gamma_j = -C_j B_{j+s}^-1
    A'_j = alpha_j A_{j-s}       C'_j = gamma_j C_{j+s}
    B'_j = B_j + alpha_j C_{j-s} + gamma_j A_{j+s}
    D'_j = D_j + alpha_j D_{j-s} + gamma_j D_{j+s}

until every row is decoupled and ``dlambda_j = B_j^-1 D_j``. Rows of an SPD block-tridiagonal
matrix stay SPD under these eliminations (each B'_j is a Schur complement), so the 6x6
inverses need no pivoting, as in the Thomas path. The work is O(N log N) instead of O(N) and
every level goes through memory, so this path wins while the batch is small (latency-bound)
and loses when it is large (``SolverConfig.rod_solver = "auto"`` chooses). Assembly and the
update are the same formulas as ``solve_rods`` (shared ``wp.func``), applied per segment; the
results agree with the Thomas path to float64 round-off (tested).

The "blocks" solver keeps the per-segment assembly and update but eliminates with a twisted
(two-sided) block factorisation, two threads per rod: one runs block Thomas down from row 0,
one up from row ns - 1, they meet at the middle row m = ns / 2, which both solve from their
neighbours' results, and each substitutes back outwards (``twisted_sweep``, ``twisted_back``).
O(N) work like Thomas, half its serial chain, twice its threads.
The "twisted" solver runs the same two-sided elimination but assembles each row in the
eliminating thread (``twisted_fused_sweep``), so the 6x6 blocks never go through memory (on
the H100 the blocks solver's ``assemble_blocks`` was 126 of its ~330 ms per step at 16,384
envs); only the middle row's blocks and the update's Jacobian pieces are stored.

Storage: per segment, two sets (ping-pong) of the A, B, C, B^-1 6x6 blocks and the right-hand
side, plus the Jacobian pieces the update needs: about 2.6 KB per segment, allocated only when
the path is used.
"""

# ruff: noqa: UP018  (int(0) / float(0.0) declare mutable Warp variables)
from __future__ import annotations

import warp as wp

from endonav.devicesim.rod_kernels import (
    D0,
    D1,
    Devices,
    Layout,
    Params,
    RodArrays,
    RowJacobians,
    apply_row,
    assemble_row,
    block_jacobian,
    bottom3_d,
    coupling_to_next,
    eliminate_row,
    eliminate_with,
    inverse66_d,
    pair_lengths,
    phase_rod,
    rod_context,
    rod_step_scale,
    row_coupling,
    row_diagonal,
    schur_inverse,
    store_jacobian,
    top3_d,
    unpack_rods,
)

# no adjoint code, as in rod_kernels (why: there)
wp.set_module_options({"enable_backward": False})


@wp.func
def segment_owner(layout: Layout, dev: Devices, tid: int):
    """(environment, device, segment index j along the rod) of global segment ``tid``."""
    e = tid / layout.segments_per_env
    local = tid - e * layout.segments_per_env
    d = int(0)
    for k in range(layout.n_devices):
        if local >= dev.segment_offset[k]:
            d = k
    return e, d, local - dev.segment_offset[d]


@wp.func
def skip_segment(params: Params, fault: wp.array(dtype=wp.int32), e: int, d: int, phase: int):
    """The solve_rods rules: faulted environments rest; phase 1 all but the inner device,
    phase 2 only the inner one (the wire's free part after the catheter moved)."""
    if fault[e] != 0:
        return True
    if phase == 1 and d == params.coax_inner:
        return True
    if phase == 2 and d != params.coax_inner:
        return True
    return False


@wp.kernel
def assemble_blocks(
    layout: Layout,
    dev: Devices,
    params: Params,
    fault: wp.array(dtype=wp.int32),
    rods: RodArrays,
    phase: int,
    diag: wp.array(dtype=wp.spatial_matrixd),
    upper: wp.array(dtype=wp.spatial_matrixd),
    rhs: wp.array(dtype=wp.spatial_vectord),
    diag_inv: wp.array(dtype=wp.spatial_matrixd),
    jac: RowJacobians,
    want_inverse: int,
):
    """Row j of the system (diagonal block, the block coupling it to row j + 1, right-hand
    side), exactly as ``solve_rods`` builds it, and the Jacobian pieces of the update;
    ``want_inverse``: also the diagonal block's inverse (PCR's first level needs it)."""
    tid = wp.tid()
    e, d, j = segment_owner(layout, dev, tid)
    if skip_segment(params, fault, e, d, phase):
        return
    insertion_frame, rotation, u, x, q, lam, contact_normal, inserted, slaved, tip_shape, \
        laid_rest = unpack_rods(rods)
    n = dev.n_vertices[d]
    rod = e * layout.n_devices + d
    vb = e * layout.vertices_per_env + dev.vertex_offset[d]
    sb = e * layout.segments_per_env + dev.segment_offset[d]
    pin_q, l_in, l_out, shape, inner_shape = rod_context(layout, params, insertion_frame,
                                                         rotation, inserted, tip_shape, e, rod)
    cur = block_jacobian(dev, d, params, x, q, u, vb, sb, j, n, pin_q, l_in, l_out, shape,
                         inner_shape, laid_rest)
    a_jj, b_j, u_j = assemble_row(dev, d, params, x, q, u, lam, contact_normal, slaved,
                                  laid_rest, vb, sb, j, n, pin_q, l_in, l_out, shape,
                                  inner_shape, cur)
    rhs[tid] = b_j
    diag[tid] = a_jj
    upper[tid] = u_j
    if want_inverse != 0:
        diag_inv[tid] = inverse66_d(a_jj)
    store_jacobian(cur, tid, jac)


@wp.kernel
def pcr_level(
    layout: Layout,
    dev: Devices,
    params: Params,
    fault: wp.array(dtype=wp.int32),
    phase: int,
    stride: int,
    first: int,
    a_in: wp.array(dtype=wp.spatial_matrixd),
    b_in: wp.array(dtype=wp.spatial_matrixd),
    c_in: wp.array(dtype=wp.spatial_matrixd),
    d_in: wp.array(dtype=wp.spatial_vectord),
    binv_in: wp.array(dtype=wp.spatial_matrixd),
    a_out: wp.array(dtype=wp.spatial_matrixd),
    b_out: wp.array(dtype=wp.spatial_matrixd),
    c_out: wp.array(dtype=wp.spatial_matrixd),
    d_out: wp.array(dtype=wp.spatial_vectord),
    binv_out: wp.array(dtype=wp.spatial_matrixd),
):
    """One PCR level at distance ``stride``. ``first``: the lower blocks are not stored yet;
    the system is symmetric, so A_j = C_{j-1}^T."""
    tid = wp.tid()
    e, d, j = segment_owner(layout, dev, tid)
    if skip_segment(params, fault, e, d, phase):
        return
    ns = dev.n_vertices[d] - 1
    s = stride
    b = b_in[tid]
    rhs = d_in[tid]
    a_new = wp.spatial_matrixd()
    c_new = wp.spatial_matrixd()
    if j - s >= 0:
        a_j = wp.spatial_matrixd()
        a_m = wp.spatial_matrixd()  # A_{j-s}
        if first != 0:
            a_j = wp.transpose(c_in[tid - 1])
            if j - s - 1 >= 0:
                a_m = wp.transpose(c_in[tid - s - 1])
        else:
            a_j = a_in[tid]
            a_m = a_in[tid - s]
        alpha = -(a_j * binv_in[tid - s])
        a_new = alpha * a_m
        b = b + alpha * c_in[tid - s]
        rhs = rhs + alpha * d_in[tid - s]
    if j + s < ns:
        a_p = wp.spatial_matrixd()  # A_{j+s}
        if first != 0:
            a_p = wp.transpose(c_in[tid + s - 1])
        else:
            a_p = a_in[tid + s]
        gamma = -(c_in[tid] * binv_in[tid + s])
        c_new = gamma * c_in[tid + s]
        b = b + gamma * a_p
        rhs = rhs + gamma * d_in[tid + s]
    a_out[tid] = a_new
    b_out[tid] = b
    c_out[tid] = c_new
    d_out[tid] = rhs
    binv_out[tid] = inverse66_d(b)


@wp.kernel
def pcr_finish(
    layout: Layout,
    dev: Devices,
    params: Params,
    fault: wp.array(dtype=wp.int32),
    phase: int,
    d_in: wp.array(dtype=wp.spatial_vectord),
    binv_in: wp.array(dtype=wp.spatial_matrixd),
    dlam: wp.array(dtype=wp.spatial_vectord),
):
    """Every row decoupled: dlambda_j = B_j^-1 D_j (lambda += dlambda in apply_updates)."""
    tid = wp.tid()
    e, d, j = segment_owner(layout, dev, tid)
    if skip_segment(params, fault, e, d, phase):
        return
    dlam[tid] = binv_in[tid] * d_in[tid]


@wp.func
def twisted_thread(layout: Layout, dev: Devices, params: Params, tid: int, phase: int):
    """Thread ``tid`` of the two-per-rod kernels, two threads per rod of ``phase``
    (rod_kernels.phase_rod): (environment, device, side 0/1, rows ns, middle row m = ns / 2,
    first row's index sb)."""
    k = tid / 2
    e, d = phase_rod(layout, params, k, phase)
    ns = dev.n_vertices[d] - 1
    return e, d, tid - 2 * k, ns, ns / 2, e * layout.segments_per_env + dev.segment_offset[d]


@wp.func
def twisted_middle(sb: int, ns: int,
                   diag: wp.array(dtype=wp.spatial_matrixd),
                   upper: wp.array(dtype=wp.spatial_matrixd),
                   rhs: wp.array(dtype=wp.spatial_vectord),
                   scratch_g: wp.array(dtype=wp.spatial_matrixd)):
    """dlambda of the middle row m = ns / 2 from the two sweeps' rows m - 1 and m + 1 (their
    y and z are in ``rhs``, row m still holds D_m):
    (B_m - A_m G_{m-1} - C_m H_{m+1}) x_m = D_m - A_m y_{m-1} - C_m z_{m+1}."""
    m = ns / 2
    s_mat = diag[sb + m]
    r = rhs[sb + m]
    if m > 0:
        a_m = wp.transpose(upper[sb + m - 1])
        s_mat = s_mat - a_m * scratch_g[sb + m - 1]
        r = r - a_m * rhs[sb + m - 1]
    if m + 1 < ns:
        c_m = upper[sb + m]
        s_mat = s_mat - c_m * scratch_g[sb + m + 1]
        r = r - c_m * rhs[sb + m + 1]
    return inverse66_d(s_mat) * r


@wp.kernel
def twisted_sweep(
    layout: Layout,
    dev: Devices,
    params: Params,
    fault: wp.array(dtype=wp.int32),
    phase: int,
    diag: wp.array(dtype=wp.spatial_matrixd),
    upper: wp.array(dtype=wp.spatial_matrixd),
    rhs: wp.array(dtype=wp.spatial_vectord),
    scratch_g: wp.array(dtype=wp.spatial_matrixd),
):
    """The elimination half of the "blocks" rod solver: two threads per rod, a twisted
    (two-sided) block factorisation. Side 0 eliminates rows 0 .. m-1 downwards (block Thomas:
    G_j = Bt_j^-1 C_j, y_j = Bt_j^-1 (D_j - A_j y_{j-1})), side 1 rows ns-1 .. m+1 upwards
    (H_j = Bb_j^-1 A_j, z_j = Bb_j^-1 (D_j - C_j z_{j+1})), m = ns / 2, so the serial chain is
    half the rod. Each stores G or H into ``scratch_g`` and y or z over D in ``rhs`` at its
    own rows (row j's D is read only by the thread that overwrites it, just before); row m is
    left alone."""
    e, d, side, ns, m, sb = twisted_thread(layout, dev, params, wp.tid(), phase)
    if fault[e] != 0:  # the thread is the phase's already (phase_rod)
        return
    p_prev = wp.spatial_matrixd()
    v_prev = wp.spatial_vectord()
    count = m
    if side == 1:
        count = ns - 1 - m
    for k in range(count):
        j = k  # side 0 walks down, side 1 up; "fwd" couples row j to the next one
        fwd = upper[sb + j]
        if side == 1:  # (A_j = C_{j-1}^T = upper[j-1]^T)
            j = ns - 1 - k
            fwd = wp.transpose(upper[sb + j - 1])
        g, y, p_prev, v_prev = eliminate_row(diag[sb + j], rhs[sb + j], p_prev, v_prev, fwd)
        scratch_g[sb + j] = g
        rhs[sb + j] = y


@wp.kernel
def twisted_fused_sweep(
    layout: Layout,
    dev: Devices,
    params: Params,
    fault: wp.array(dtype=wp.int32),
    rods: RodArrays,
    phase: int,
    diag: wp.array(dtype=wp.spatial_matrixd),
    upper: wp.array(dtype=wp.spatial_matrixd),
    rhs: wp.array(dtype=wp.spatial_vectord),
    scratch_g: wp.array(dtype=wp.spatial_matrixd),
    jac: RowJacobians,
):
    """The "twisted" rod solver's first kernel: ``twisted_sweep`` with the rows assembled on
    the fly in registers (as ``solve_rods`` does) instead of read from ``assemble_blocks``'
    6x6 blocks in memory. Side 0 assembles and eliminates rows 0 .. m-1 downwards and
    assembles row m, leaving its D, B and both couplings where ``twisted_middle`` reads them;
    side 1 assembles and eliminates rows ns-1 .. m+1 upwards (row j needs the coupling to
    row j - 1, so it assembles row j - 1 one step ahead). Both store the Jacobian pieces of
    their rows for apply_updates. Then ``twisted_back`` and ``apply_updates`` as for
    "blocks"."""
    e, d, side, ns, m, sb = twisted_thread(layout, dev, params, wp.tid(), phase)
    if fault[e] != 0:  # the thread is the phase's already (phase_rod)
        return
    insertion_frame, rotation, u, x, q, lam, contact_normal, inserted, slaved, tip_shape, \
        laid_rest = unpack_rods(rods)
    n = dev.n_vertices[d]
    rod = e * layout.n_devices + d
    vb = e * layout.vertices_per_env + dev.vertex_offset[d]
    pin_q, l_in, l_out, shape, inner_shape = rod_context(layout, params, insertion_frame,
                                                         rotation, inserted, tip_shape, e, rod)
    p_prev = wp.spatial_matrixd()
    v_prev = wp.spatial_vectord()
    # each row's Jacobians are computed where they are needed rather than carried (and the
    # coupling once S^-1 is formed), as in solve_rods: far fewer registers spilled
    if side == 0:
        for j in range(m):
            cur = block_jacobian(dev, d, params, x, q, u, vb, sb, j, n, pin_q, l_in, l_out,
                                 shape, inner_shape, laid_rest)
            store_jacobian(cur, sb + j, jac)
            a_j, b_j = row_diagonal(dev, d, params, u, lam, contact_normal, slaved, vb, sb, j,
                                    n, l_in, l_out, cur)
            f_j, r_j = schur_inverse(a_j, b_j, p_prev, v_prev)
            u_j = coupling_to_next(dev, d, params, x, q, u, contact_normal, slaved, laid_rest,
                                   vb, sb, j, n, pin_q, l_in, l_out, shape, inner_shape, cur)
            g, y, p_prev, v_prev = eliminate_with(f_j, r_j, u_j)
            scratch_g[sb + j] = g
            rhs[sb + j] = y
            if j == m - 1:
                upper[sb + j] = u_j
        cur = block_jacobian(dev, d, params, x, q, u, vb, sb, m, n, pin_q, l_in, l_out,
                             shape, inner_shape, laid_rest)
        store_jacobian(cur, sb + m, jac)
        a_m, b_m, u_m = assemble_row(dev, d, params, x, q, u, lam, contact_normal, slaved,
                                     laid_rest, vb, sb, m, n, pin_q, l_in, l_out, shape,
                                     inner_shape, cur)
        diag[sb + m] = a_m
        rhs[sb + m] = b_m
        upper[sb + m] = u_m
        return
    for k in range(ns - 1 - m):
        j = ns - 1 - k
        cur = block_jacobian(dev, d, params, x, q, u, vb, sb, j, n, pin_q, l_in, l_out,
                             shape, inner_shape, laid_rest)
        store_jacobian(cur, sb + j, jac)
        a_j, b_j = row_diagonal(dev, d, params, u, lam, contact_normal, slaved, vb, sb, j, n,
                                l_in, l_out, cur)
        f_j, r_j = schur_inverse(a_j, b_j, p_prev, v_prev)
        # fwd: the coupling to row j - 1, the next one up
        prev = block_jacobian(dev, d, params, x, q, u, vb, sb, j - 1, n, pin_q, l_in, l_out,
                              shape, inner_shape, laid_rest)
        fwd = wp.transpose(row_coupling(dev, d, params, u, contact_normal, slaved, vb, j - 1, n,
                                        l_in, l_out, prev, cur))
        g, y, p_prev, v_prev = eliminate_with(f_j, r_j, fwd)
        scratch_g[sb + j] = g
        rhs[sb + j] = y


@wp.kernel
def twisted_back(
    layout: Layout,
    dev: Devices,
    params: Params,
    fault: wp.array(dtype=wp.int32),
    phase: int,
    diag: wp.array(dtype=wp.spatial_matrixd),
    upper: wp.array(dtype=wp.spatial_matrixd),
    rhs: wp.array(dtype=wp.spatial_vectord),
    scratch_g: wp.array(dtype=wp.spatial_matrixd),
    dlam: wp.array(dtype=wp.spatial_vectord),
):
    """The substitution half, two threads per rod: each solves the middle row (the same
    numbers on both sides), then side 0 walks back up (x_j = y_j - G_j x_{j+1}) and side 1
    down (x_j = z_j - H_j x_{j-1}); dlambda into ``dlam`` (lambda += dlambda in apply_updates).
    Nothing read here is written here, so the two sides need no ordering. Side 0 owns the
    middle row."""
    e, d, side, ns, m, sb = twisted_thread(layout, dev, params, wp.tid(), phase)
    if fault[e] != 0:  # the thread is the phase's already (phase_rod)
        return
    x_mid = twisted_middle(sb, ns, diag, upper, rhs, scratch_g)
    x_next = x_mid
    count = m
    if side == 1:
        count = ns - 1 - m
    for k in range(count):
        j = m - 1 - k  # side 0 walks up from the middle, side 1 down
        if side == 1:
            j = m + 1 + k
        x_j = rhs[sb + j] - scratch_g[sb + j] * x_next
        dlam[sb + j] = x_j
        x_next = x_j
    if side == 0:
        dlam[sb + m] = x_mid


@wp.kernel
def step_scales(
    layout: Layout,
    dev: Devices,
    params: Params,
    fault: wp.array(dtype=wp.int32),
    rods: RodArrays,
    phase: int,
    dlam: wp.array(dtype=wp.spatial_vectord),
    scale: wp.array(dtype=wp.float64),
):
    """Each rod's damped-step factor (``rod_kernels.rod_step_scale``, SolverConfig.max_step)
    from its solved dlambda, for apply_updates. One thread per rod."""
    e, d = phase_rod(layout, params, wp.tid(), phase)
    if fault[e] != 0:
        return
    l_in, l_out = pair_lengths(layout, params, rods.inserted, e)
    scale[e * layout.n_devices + d] = rod_step_scale(
        dev, d, params, rods.u, rods.contact_normal, rods.slaved,
        e * layout.vertices_per_env + dev.vertex_offset[d],
        e * layout.segments_per_env + dev.segment_offset[d], dev.n_vertices[d], l_in, l_out,
        dlam)


@wp.kernel
def apply_updates(
    layout: Layout,
    dev: Devices,
    params: Params,
    fault: wp.array(dtype=wp.int32),
    inserted: wp.array(dtype=float),
    u: wp.array(dtype=float),
    x: wp.array(dtype=wp.vec3),
    q: wp.array(dtype=wp.quat),
    contact_normal: wp.array(dtype=wp.vec3),
    slaved: wp.array(dtype=wp.int32),
    phase: int,
    dlam: wp.array(dtype=wp.spatial_vectord),
    jac: RowJacobians,
    lam: wp.array(dtype=wp.spatial_vectord),
    scale: wp.array(dtype=wp.float64),
    wall_push: wp.array(dtype=wp.vec3),
):
    """dx = W J^T dlambda for vertex j and dtheta = W_theta J^T dlambda for segment j, with
    the wall's hold of ``solve_rods`` (the proximal vertex stays pinned), dlambda scaled by
    the rod's damped-step factor (step_scales); lambda += the scaled dlambda."""
    tid = wp.tid()
    e, d, j = segment_owner(layout, dev, tid)
    if skip_segment(params, fault, e, d, phase):
        return
    n = dev.n_vertices[d]
    vb = e * layout.vertices_per_env + dev.vertex_offset[d]
    sb = e * layout.segments_per_env + dev.segment_offset[d]
    l_in, l_out = pair_lengths(layout, params, inserted, e)
    f = D1
    if params.max_step > 0.0:
        f = scale[e * layout.n_devices + d]
    dl = f * dlam[tid]
    lam[tid] = lam[tid] + dl
    inv_l_prev = D0
    dls_prev = wp.vec3d()
    dlb_prev = wp.vec3d()
    bb_prev = wp.mat33d()
    if j > 0:
        inv_l_prev = jac.inv_l[tid - 1]
        dls_prev = f * top3_d(dlam[tid - 1])
        dlb_prev = f * bottom3_d(dlam[tid - 1])
        bb_prev = jac.bb[tid - 1]
    apply_row(dev, d, params, u, x, q, contact_normal, slaved, vb, sb, j, n, l_in, l_out,
              jac.inv_l[tid], jac.js[tid], jac.ba[tid], dl, inv_l_prev, dls_prev, dlb_prev,
              bb_prev, wall_push)
