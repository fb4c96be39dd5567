"""Warp kernels of the contacts: vessel-wall containment with Coulomb friction, and the
coaxial coupling that carries the guidewire inside the catheter as one combined rod.

Both are position-based projections (Mueller et al. 2007, Macklin et al. 2014 for the
friction): after the rod solve, every vertex and every chord point of a segment (its midpoint,
more on a long segment) whose distance to the wall is less than the device radius is moved
back along the wall normal; the tangential motion
of the substep is then cancelled up to mu times that correction (static friction) or reduced
by it (kinetic friction).
"""

# ruff: noqa: UP018  (int(0) / float(0.0) declare mutable Warp variables)
from __future__ import annotations

import warp as wp

from endonav.devicesim.rod_kernels import (
    Devices,
    Layout,
    Params,
    carried_mass_factor,
    device_of,
    pair_lengths,
    vertex_mass,
    vertex_owner,
)

# no adjoint code, as in rod_kernels (why: there)
wp.set_module_options({"enable_backward": False})

DEEP_INSIDE = -1
CONTACT_SKIN = wp.constant(0.02)  # mm: a vertex this close to the wall counts as touching
CONTACT_RANGE = wp.constant(1.0)  # mm: points this close at a substep start get a contact plane
# mm: a plane that says a point is this much farther inside than the wall really is has gone
# stale (the point slid along a tightly curved wall) and is replaced
STALE_PLANE = wp.constant(0.1)
# tubes whose axes are closer to parallel than this get no crease point between them
CREASE_ANGLE = 20.0  # degrees
CREASE_COS = wp.constant(0.9396926)  # cos(CREASE_ANGLE)


@wp.struct
class Walls:
    """All vasculatures of a model, packed: tubes, grids and the env -> vasculature map."""

    env_vasculature: wp.array(dtype=wp.int32)  # -1: no wall (free space)
    tube_p0: wp.array(dtype=wp.vec3)
    tube_p1: wp.array(dtype=wp.vec3)
    tube_r0: wp.array(dtype=float)
    tube_r1: wp.array(dtype=float)
    tube_start: wp.array(dtype=wp.int32)  # per vasculature
    tube_count: wp.array(dtype=wp.int32)
    grid_origin: wp.array(dtype=wp.vec3)
    grid_dims: wp.array(dtype=wp.vec3i)
    grid_cell_size: wp.array(dtype=float)
    grid_cell_start: wp.array(dtype=wp.int32)  # offset of the vasculature's cells
    grid_item_start: wp.array(dtype=wp.int32)  # offset of the vasculature's items
    # per cell (count or DEEP_INSIDE, offset of its items): one load per query
    cells: wp.array(dtype=wp.vec2i)
    # per item (distance at its cell's centre, tube index as a float, exact below 2^24): a
    # cell's items are contiguous and sorted by the former
    items: wp.array(dtype=wp.vec2)
    friction: float
    # mm: a point in a DEEP_INSIDE cell is at least this far inside the wall (the grid's margin)
    deep_margin: float
    # per vasculature: a bound on how fast the union's signed distance changes along any path
    # (>= 1.1; a tube whose radius changes by s per mm of axis has sqrt(1 + s^2))
    lipschitz: wp.array(dtype=float)


@wp.func
def tube_sd(walls: Walls, k: int, p: wp.vec3):
    """Signed distance of p to tube k (the wall queries' inner loop: no normal)."""
    a = walls.tube_p0[k]
    e = walls.tube_p1[k] - a
    t = wp.clamp(wp.dot(p - a, e) / wp.max(wp.dot(e, e), 1.0e-12), 0.0, 1.0)
    return wp.length(p - (a + t * e)) - (walls.tube_r0[k] + t * (walls.tube_r1[k]
                                                                 - walls.tube_r0[k]))


@wp.func
def tube_distance(walls: Walls, k: int, p: wp.vec3):
    """(outward normal, signed distance) of p to tube k, packed in a vec4."""
    a = walls.tube_p0[k]
    e = walls.tube_p1[k] - a
    t = wp.clamp(wp.dot(p - a, e) / wp.max(wp.dot(e, e), 1.0e-12), 0.0, 1.0)
    off = p - (a + t * e)
    dist = wp.length(off)
    nrm = wp.vec3(0.0)
    if dist > 1.0e-9:
        nrm = off / dist
    else:
        # on the axis: any direction normal to it
        nrm = wp.normalize(wp.cross(e, wp.vec3(0.577, 0.577, 0.577)))
    return wp.vec4(nrm[0], nrm[1], nrm[2],
                   dist - (walls.tube_r0[k] + t * (walls.tube_r1[k] - walls.tube_r0[k])))


@wp.func
def wall_hit(walls: Walls, g: int, p: wp.vec3):
    """(vec4 hit, nearest tube) of point p in vasculature g: the signed distance to the union
    of its tubes with the outward normal, and the index of the nearest tube (-1 where the
    point's grid cell is known to be deep inside: sd = -1e9 then). The grid walk compares
    distances only (tube_sd), in the cell's order, and stops where no later item can be nearer;
    the normal is that of the nearest tube, computed once."""
    origin = walls.grid_origin[g]
    h = walls.grid_cell_size[g]
    dims = walls.grid_dims[g]
    rel = (p - origin) / h
    ci = int(wp.floor(rel[0]))
    cj = int(wp.floor(rel[1]))
    ck = int(wp.floor(rel[2]))
    best = float(1.0e30)
    best_k = int(-1)
    scan = True
    if ci >= 0 and cj >= 0 and ck >= 0 and ci < dims[0] and cj < dims[1] and ck < dims[2]:
        cell = walls.grid_cell_start[g] + (ci * dims[1] + cj) * dims[2] + ck
        cell_info = walls.cells[cell]
        count = cell_info[0]
        if count == DEEP_INSIDE:
            return wp.vec4(0.0, 0.0, 0.0, -1.0e9), int(-1)
        if count > 0:
            scan = False
            begin = walls.grid_item_start[g] + cell_info[1]
            centre = origin + h * wp.vec3(float(ci) + 0.5, float(cj) + 0.5, float(ck) + 0.5)
            # an item's distance here is at least its distance at the centre less lipschitz
            # times |p - centre| (1 um to spare for round-off); the items come in increasing
            # order of the former, so the first whose bound exceeds the best ends the walk
            reach = walls.lipschitz[g] * wp.length(p - centre) + 1.0e-3
            for m in range(count):
                item = walls.items[begin + m]
                if item[0] - reach > best:
                    break
                k = walls.tube_start[g] + int(item[1])
                d = tube_sd(walls, k, p)
                if d < best or (d == best and k < best_k):  # ties: the lowest index, as a scan
                    best = d
                    best_k = k
    if scan:
        # escaped or outside the grid: brute force over this vasculature's tubes
        for m in range(walls.tube_count[g]):
            k = walls.tube_start[g] + m
            d = tube_sd(walls, k, p)
            if d < best:
                best = d
                best_k = k
    if best_k < 0:  # a vasculature without tubes
        return wp.vec4(0.0, 0.0, 0.0, 1.0e30), best_k
    return tube_distance(walls, best_k, p), best_k


@wp.func
def clearance(walls: Walls, hit: wp.vec4, radius: float):
    """How far inside the wall a point with wall query ``hit`` is (device radius included): a
    lower bound, ``deep_margin`` - radius, where the query only knows the point is deep."""
    sd = hit[3]
    if sd <= -1.0e8:
        sd = -walls.deep_margin
    return -(sd + radius)


@wp.func
def tube_gap(walls: Walls, i: int, j: int, q: wp.vec3):
    """Signed distance of q to tube i less that to tube j."""
    return tube_distance(walls, i, q)[3] - tube_distance(walls, j, q)[3]


@wp.func
def tubes_cross(walls: Walls, i: int, j: int):
    """Whether tubes i and j are distinct and their axes more than CREASE_ANGLE apart (only
    such a pair can have a crease point between them)."""
    if i < 0 or j < 0 or i == j:
        return False
    ei = walls.tube_p1[i] - walls.tube_p0[i]
    ej = walls.tube_p1[j] - walls.tube_p0[j]
    return wp.dot(ei, ej) <= CREASE_COS * wp.sqrt(wp.dot(ei, ei) * wp.dot(ej, ej))


@wp.func
def tube_crossing(walls: Walls, i: int, j: int, a: wp.vec3, b: wp.vec3, t0: float,
                  t1: float, radius: float):
    """Where along the chord a + t (b - a), t0 <= t <= t1, tube i (the nearer at t0) and tube j
    (the nearer at t1) are equally far. Each tube's signed distance is about convex along a
    line, so it lies below its chord between t0 and t1; the smaller of the two chords peaks
    where they cross, which bounds the union's distance (device radius included) over [t0,
    t1] and is the first guess of the crossing, refined by 4 regula falsi steps (Illinois: a
    bracket end kept twice has its value halved), so the point moves smoothly with the
    segment. Returns t = -1 where the bound puts the whole of [t0, t1] CONTACT_RANGE inside,
    or where the tubes' axes are within CREASE_ANGLE of parallel (consecutive tubes of a
    smooth vessel: their crease is a sagitta the chord points cover, and skipping them halves
    the crease points' cost)."""
    if not tubes_cross(walls, i, j):
        return float(-1.0)  # nearly parallel: a shallow crease at most
    qa = a + t0 * (b - a)
    qb = a + t1 * (b - a)
    fi0 = tube_distance(walls, i, qa)[3]
    fj0 = tube_distance(walls, j, qa)[3]
    fi1 = tube_distance(walls, i, qb)[3]
    fj1 = tube_distance(walls, j, qb)[3]
    g_lo = fi0 - fj0
    g_hi = fi1 - fj1
    if not (g_lo <= 0.0 and g_hi > g_lo):
        return float(-1.0)
    s = wp.clamp(-g_lo / (g_hi - g_lo), 0.0, 1.0)
    if fi0 + s * (fi1 - fi0) + radius <= -CONTACT_RANGE:  # the bound
        return float(-1.0)
    lo = t0
    hi = t1
    side = int(0)
    for _ in range(4):
        t = lo + (hi - lo) * wp.clamp(-g_lo / wp.max(g_hi - g_lo, 1.0e-20), 0.0, 1.0)
        g_t = tube_gap(walls, i, j, a + t * (b - a))
        if g_t <= 0.0:
            lo = t
            g_lo = g_t
            if side == -1:
                g_hi = 0.5 * g_hi
            side = -1
        else:
            hi = t
            g_hi = g_t
            if side == 1:
                g_lo = 0.5 * g_lo
            side = 1
    return lo + (hi - lo) * wp.clamp(-g_lo / wp.max(g_hi - g_lo, 1.0e-20), 0.0, 1.0)


@wp.func
def crease_plane_at(walls: Walls, g: int, i: int, j: int, q: wp.vec3, radius: float):
    """(plane, depth) at crease point q of tubes i and j: the plane through their crease line
    normal to the bisector of their outward normals, n = (n_i + n_j) / |n_i + n_j| and n . p
    <= n . q - depth / cos(half their angle), depth = q's distance beyond both walls (device
    radius included). The half-space lies inside the union of the two tubes and turns
    smoothly with q (the nearer tube's own plane would flip between the two where they are
    equally far). Where a third tube is nearer at q, its plane; where the two face each other
    (|n_i + n_j| < 0.5), the union's."""
    h_i = tube_distance(walls, i, q)
    h_j = tube_distance(walls, j, q)
    full, k = wall_hit(walls, g, q)
    if k < 0:
        return wp.vec4(0.0), float(-1.0e30)
    nf = wp.vec3(full[0], full[1], full[2])
    own = wp.vec4(nf[0], nf[1], nf[2], wp.dot(nf, q) - full[3] - radius)
    if full[3] < wp.min(h_i[3], h_j[3]) - 1.0e-4:
        return own, full[3] + radius
    s = wp.vec3(h_i[0] + h_j[0], h_i[1] + h_j[1], h_i[2] + h_j[2])
    ls = wp.length(s)
    if ls < 0.5:
        return own, full[3] + radius
    n = s / ls
    depth = wp.max(h_i[3], h_j[3]) + radius
    return wp.vec4(n[0], n[1], n[2], wp.dot(n, q) - depth * 2.0 / ls), depth


@wp.func
def known_far(known: wp.vec4, q: wp.vec3, lip: float):
    """Lower bound on the clearance of point q from a point whose clearance was measured
    (``known``: its position, and the clearance there), and whether it puts q beyond
    CONTACT_RANGE (with 1 um to spare for round-off)."""
    lb = known[3] - lip * wp.length(q - wp.vec3(known[0], known[1], known[2]))
    return lb, lb > CONTACT_RANGE + 1.0e-3


@wp.kernel
def find_contacts(
    layout: Layout,
    dev: Devices,
    walls: Walls,
    fault: wp.array(dtype=wp.int32),
    x_start: wp.array(dtype=wp.vec3),
    vertex_plane: wp.array(dtype=wp.vec4),
    segment_plane: wp.array(dtype=wp.vec4),
    contact_normal: wp.array(dtype=wp.vec3),
    refresh: int,
    moved: wp.array(dtype=wp.int32),
    slaved: wp.array(dtype=wp.int32),
    u: wp.array(dtype=float),
    chord_points: int,
    chord_spacing: float,
    vertex_tube: wp.array(dtype=wp.int32),
    mid_tube: wp.array(dtype=wp.int32),
    use_known: int,
    vertex_known: wp.array(dtype=wp.vec4),
    segment_known: wp.array(dtype=wp.vec4),
):
    """Contact generation, once per substep from the positions at its start: every vertex and
    every chord point of a segment (its midpoint, and on a segment longer than twice
    ``chord_spacing`` more: ``chord_count``) within ``CONTACT_RANGE`` of the wall gets the
    wall's tangent plane there, (n, c) with the condition n . p <= c (n outward, the device
    radius included); the chord points' planes are ``segment_plane[tid * chord_points + j]``.
    Within the substep the iterations keep the rod on the inner side of these planes. One
    fixed plane per point per substep means a point in the crease where two tubes meet does
    not flip between their normals from one iteration to the next (it did, and jammed).

    With ``refresh`` = 1 (after every rod solve of the substep) the points are looked at again
    from their current positions: a point that has no plane yet gets one, and a plane that
    has gone stale -- it puts the point ``STALE_PLANE`` farther inside than the wall really is,
    because the point slid along a tightly curved wall -- is replaced (in a 1.5 mm tube the
    angled tip left the lumen by 2.3 mm while turning with the first-plane-only rule; 0.16
    mm with this one; 0.05 mm staleness gave 0.08 mm but twice the soak's faults). Otherwise:
    a quasi-static rod can move millimetres in one substep (a catheter tip laid straight
    springs to its 40 degree curve: 5.8 mm in 1/150 s) and would otherwise cross a wall it
    was more than ``CONTACT_RANGE`` from at the substep's start (it did: 1.3 mm outside, then
    a fault). A plane is otherwise kept. ``refresh`` = 2 does the same for the points that
    restore_lengths moved (``moved``: a vertex, and the midpoint of a segment with a moved end)
    and skips the rest.

    Wire vertices carried on the catheter's centreline (``slaved``, set by carry_inner before
    this) get no vertex plane, and a segment with both ends carried no midpoint plane:
    carry_inner puts them back after every projection, so their wall queries (a third of a
    navigating pair's) were spent for nothing, and projecting a carried end moved the free
    vertex next to it off the catheter's line.

    Known clearances (``use_known``, SolverConfig.known_clearance): every query leaves its
    point and the clearance there in ``vertex_known[tid]`` / ``segment_known[tid *
    chord_points + j]``; a later query of the same point is skipped where that record, less
    ``walls.lipschitz`` times the distance moved since, still puts it beyond CONTACT_RANGE --
    the query would have given it no plane and changed none. Same planes, same trajectories
    (tested); about half a navigating pair's queries are of points 1-4 mm inside the wall.

    Writes the nearest tube of every queried vertex and midpoint (``vertex_tube``, -2 where
    not queried; ``mid_tube``, -2 where not queried) for find_creases.
    """
    tid = wp.tid()
    e = tid / layout.vertices_per_env
    g = walls.env_vasculature[e]
    if refresh == 2:
        # vertex tid's plane and its segment's (tid, tid + 1) midpoint plane
        if moved[tid] == 0 and (tid + 1 >= moved.shape[0] or moved[tid + 1] == 0):
            return
    has_vertex_plane = False
    sp = tid * chord_points
    if refresh == 0:
        vertex_plane[tid] = wp.vec4(0.0)
        for j in range(chord_points):
            segment_plane[sp + j] = wp.vec4(0.0)
        contact_normal[tid] = wp.vec3(0.0)
    else:
        has_vertex_plane = has_plane(vertex_plane[tid])
    if g < 0 or fault[e] != 0:
        return
    local = tid - e * layout.vertices_per_env
    d = device_of(layout, dev, local)
    i = local - dev.vertex_offset[d]
    n = dev.n_vertices[d]
    radius = dev.radius[d]
    lip = walls.lipschitz[g]
    p = x_start[tid]
    clear_a = float(-1.0e30)  # clearance of the segment's end a (unknown where carried)
    if i < n - 1:
        if slaved[tid] != 0:
            vertex_plane[tid] = wp.vec4(0.0)
            contact_normal[tid] = wp.vec3(0.0)
            vertex_tube[tid] = -2  # not queried
            if slaved[tid + 1] != 0:
                for j in range(chord_points):
                    segment_plane[sp + j] = wp.vec4(0.0)
                return
        else:
            lb, far = known_far(vertex_known[tid], p, lip)
            if use_known != 0 and far:
                clear_a = lb
                vertex_tube[tid] = -2
            else:
                hit, k_a = wall_hit(walls, g, p)
                vertex_tube[tid] = k_a
                clear_a = clearance(walls, hit, radius)
                vertex_known[tid] = wp.vec4(p[0], p[1], p[2], clear_a)
                if hit[3] + radius > -CONTACT_RANGE:
                    vertex_plane[tid] = plane_for(hit, p, radius, vertex_plane[tid],
                                                  has_vertex_plane)
                    if hit[3] + radius > -CONTACT_SKIN and refresh == 0:  # refresh 0: new plane
                        contact_normal[tid] = wp.vec3(hit[0], hit[1], hit[2])
        b = x_start[tid + 1]
        seg = wp.length(b - p)
        m = chord_count(u[tid + 1] - u[tid], chord_spacing, chord_points)
        # the midpoint first (point m / 2), then the others, each only if the clearances of
        # the midpoint and of end a, less lipschitz times its distance from them, do not
        # already put it CONTACT_RANGE inside
        clear_mid = float(0.0)
        for k in range(m):
            j = (k + m / 2) % m
            t = float(j + 1) / float(m + 1)
            if k > 0 and (clear_mid - lip * wp.abs(t - 0.5) * seg > CONTACT_RANGE
                          or clear_a - lip * t * seg > CONTACT_RANGE):
                continue
            q = p + t * (b - p)
            lb_q, far_q = known_far(segment_known[sp + j], q, lip)
            if use_known != 0 and far_q:
                if k == 0:
                    clear_mid = lb_q
                    mid_tube[tid] = -2
                continue
            hit, k_q = wall_hit(walls, g, q)
            c_q = clearance(walls, hit, radius)
            segment_known[sp + j] = wp.vec4(q[0], q[1], q[2], c_q)
            if k == 0:
                mid_tube[tid] = k_q
                clear_mid = c_q
            if hit[3] + radius > -CONTACT_RANGE:
                segment_plane[sp + j] = plane_for(hit, q, radius, segment_plane[sp + j],
                                                  has_plane(segment_plane[sp + j]))


@wp.func
def crease_point(walls: Walls, g: int, tid: int, a: wp.vec3, b: wp.vec3, k_a: int, k_mid: int,
                 k_b: int, radius: float, crease_plane: wp.array(dtype=wp.vec4),
                 crease_t: wp.array(dtype=float)):
    """The crease point of segment (a, b) for find_creases: the tube crossing between a and
    the midpoint or between the midpoint and b (whichever lies farther out) where the nearest
    tube changes, and its plane (crease_plane_at) if it is within CONTACT_RANGE of the wall;
    otherwise none."""
    best_t = float(-1.0)
    best = wp.vec4(0.0)
    best_depth = float(-1.0e30)
    if k_a >= 0 and k_a != k_mid:
        t = tube_crossing(walls, k_a, k_mid, a, b, 0.0, 0.5, radius)
        if t >= 0.0:
            plane, depth = crease_plane_at(walls, g, k_a, k_mid, a + t * (b - a), radius)
            if depth > best_depth:
                best, best_depth, best_t = plane, depth, t
    if k_b >= 0 and k_b != k_mid:
        t = tube_crossing(walls, k_mid, k_b, a, b, 0.5, 1.0, radius)
        if t >= 0.0:
            plane, depth = crease_plane_at(walls, g, k_mid, k_b, a + t * (b - a), radius)
            if depth > best_depth:
                best, best_depth, best_t = plane, depth, t
    if best_t >= 0.0 and best_depth > -CONTACT_RANGE:
        crease_plane[tid] = best
        crease_t[tid] = wp.clamp(best_t, 0.0625, 0.9375)  # a pinned end moves depth / (1 - t)
    else:
        crease_plane[tid] = wp.vec4(0.0)


@wp.func
def nearest_tube(walls: Walls, g: int, recorded: int, p: wp.vec3):
    """The nearest tube find_contacts recorded for point p, or where it did not query p (-2:
    carried, known to be far from the wall, or a proximal end) one looked up here."""
    if recorded != -2:
        return recorded
    hit, k = wall_hit(walls, g, p)
    return k


@wp.kernel
def find_creases(
    layout: Layout,
    dev: Devices,
    walls: Walls,
    fault: wp.array(dtype=wp.int32),
    x: wp.array(dtype=wp.vec3),
    refresh: int,
    moved: wp.array(dtype=wp.int32),
    slaved: wp.array(dtype=wp.int32),
    vertex_plane: wp.array(dtype=wp.vec4),
    segment_plane: wp.array(dtype=wp.vec4),
    u: wp.array(dtype=float),
    chord_points: int,
    chord_spacing: float,
    vertex_tube: wp.array(dtype=wp.int32),
    mid_tube: wp.array(dtype=wp.int32),
    crease_plane: wp.array(dtype=wp.vec4),
    crease_t: wp.array(dtype=float),
):
    """Crease points (``SolverConfig.crease_points``), launched after every find_contacts with
    its ``refresh``: each segment near the wall gets a plane at its crease point
    (``crease_plane[tid]``, at ``crease_t[tid]`` along it): where the nearest tube changes
    between its end a, its midpoint and its end b, the point between them where the two tubes
    are equally far (``tube_crossing``), with the plane through their crease line
    (``crease_plane_at``), kept once set through the substep like the other planes (at
    refresh 1 only segments without one are looked at; refresh 2: those restore_lengths
    moved). Each tube's signed distance is about convex along a chord, so between points
    inside the union the chord leaves it only near such a crossing: a chord across the inner
    corner of a junction or of a sharp bend, where evenly spaced points miss the corner (a
    catheter segment of 4 mm had its ends and midpoint inside and a point at a quarter 0.57
    mm beyond the wall, eighth-session soak). The tubes nearest to the ends and the midpoint
    come from find_contacts (-2: not queried there, looked up here). A kernel of its
    own: with this code inside find_contacts, the CPU build's find_contacts ran ~25% slower
    even with the crease points off; a segment shorter than 4 CONTACT_RANGE whose ends and
    midpoint all lack planes is skipped."""
    tid = wp.tid()
    e = tid / layout.vertices_per_env
    g = walls.env_vasculature[e]
    if refresh == 0:
        crease_plane[tid] = wp.vec4(0.0)
    elif refresh == 1 and has_plane(crease_plane[tid]):
        return
    elif refresh == 2 and moved[tid] == 0 and (tid + 1 >= moved.shape[0]
                                                or moved[tid + 1] == 0):
        return
    if g < 0 or fault[e] != 0:
        return
    local = tid - e * layout.vertices_per_env
    d = device_of(layout, dev, local)
    i = local - dev.vertex_offset[d]
    if i >= dev.n_vertices[d] - 1:
        return
    if slaved[tid] != 0 and slaved[tid + 1] != 0:  # carried on the catheter's axis
        crease_plane[tid] = wp.vec4(0.0)
        return
    radius = dev.radius[d]
    a = x[tid]
    b = x[tid + 1]
    seg = wp.length(b - a)
    # find_contacts gave a plane to every point within CONTACT_RANGE of the wall: with none at
    # either end (a carried end counts as near) nor at the midpoint, the union's distance (1-
    # Lipschitz) keeps every point of a segment shorter than 4 CONTACT_RANGE inside
    m = chord_count(u[tid + 1] - u[tid], chord_spacing, chord_points)
    if (seg < 4.0 * CONTACT_RANGE and not has_plane(segment_plane[tid * chord_points + m / 2])
            and not has_plane(vertex_plane[tid]) and slaved[tid] == 0
            and not has_plane(vertex_plane[tid + 1]) and slaved[tid + 1] == 0):
        crease_plane[tid] = wp.vec4(0.0)
        return
    k_mid = nearest_tube(walls, g, mid_tube[tid], 0.5 * (a + b))
    if k_mid < 0:  # deep inside
        crease_plane[tid] = wp.vec4(0.0)
        return
    k_a = nearest_tube(walls, g, vertex_tube[tid], a)
    k_b = nearest_tube(walls, g, vertex_tube[tid + 1], b)  # (-2 also at the proximal end)
    if tubes_cross(walls, k_a, k_mid) or tubes_cross(walls, k_mid, k_b):
        crease_point(walls, g, tid, a, b, k_a, k_mid, k_b, radius, crease_plane, crease_t)
    else:  # (tested here: crease_point is not inlined, and most segments have no crease)
        crease_plane[tid] = wp.vec4(0.0)


@wp.func
def chord_count(rest: float, spacing: float, max_points: int):
    """How many chord points of a segment of rest length ``rest`` are kept inside the wall:
    1 (the midpoint), or 2^k - 1 evenly spaced ones (k >= 2) so that none is more than
    ``spacing`` from the next, at most ``max_points``."""
    m = int(1)
    while 2 * m + 1 <= max_points and rest > float(m + 1) * spacing:
        m = 2 * m + 1
    return m


@wp.func
def has_plane(plane: wp.vec4):
    return plane[0] * plane[0] + plane[1] * plane[1] + plane[2] * plane[2] > 0.5


@wp.func
def plane_for(hit: wp.vec4, q: wp.vec3, radius: float, plane: wp.vec4, has_plane: bool):
    """The contact plane of point q: the wall's tangent plane from ``hit`` (outward normal,
    signed distance) with the device radius, unless q already has a ``plane`` that is not
    stale (it does not put q ``STALE_PLANE`` farther inside than the wall really is)."""
    nrm = wp.vec3(hit[0], hit[1], hit[2])
    if has_plane and not (
            hit[3] + radius > wp.dot(wp.vec3(plane[0], plane[1], plane[2]), q) - plane[3]
            + STALE_PLANE):
        return plane
    return wp.vec4(nrm[0], nrm[1], nrm[2], wp.dot(nrm, q) - hit[3] - radius)


@wp.kernel
def contain_vertices(
    layout: Layout,
    dev: Devices,
    fault: wp.array(dtype=wp.int32),
    friction: float,
    vertex_plane: wp.array(dtype=wp.vec4),
    x_prev: wp.array(dtype=wp.vec3),
    x: wp.array(dtype=wp.vec3),
    contact_normal: wp.array(dtype=wp.vec3),
    wall_push: wp.array(dtype=wp.vec3),
):
    """Keep every vertex on the inner side of its contact plane, with Coulomb friction.
    Records the normal of touching vertices (zero elsewhere) for the next rod solve, which
    then holds them along it; adds the move to ``wall_push`` (wall_loads)."""
    tid = wp.tid()
    e = tid / layout.vertices_per_env
    if fault[e] != 0:
        return
    pl = vertex_plane[tid]
    nrm = wp.vec3(pl[0], pl[1], pl[2])
    contact_normal[tid] = wp.vec3(0.0)
    if wp.length_sq(nrm) < 0.5:
        return
    p = x[tid]
    depth = wp.dot(nrm, p) - pl[3]
    # Coulomb friction may cancel mu times this contact's normal correction (the projection
    # depth) of the tangential motion. The rod solve's held-back normal motion is not
    # counted: it pinned resting shafts (README, Wall)
    push = float(0.0)
    if depth > -CONTACT_SKIN:
        contact_normal[tid] = nrm
    if depth > 0.0:
        p = p - depth * nrm
        push = depth
    if push > 0.0 and depth > -CONTACT_SKIN:
        disp = p - x_prev[tid]
        tang = disp - wp.dot(disp, nrm) * nrm
        tl = wp.length(tang)
        limit = friction * push
        if tl <= limit:
            p = p - tang
        else:
            p = p - (limit / tl) * tang
    wall_push[tid] = wall_push[tid] + (p - x[tid])
    x[tid] = p


@wp.kernel
def contain_midpoints(
    layout: Layout,
    dev: Devices,
    fault: wp.array(dtype=wp.int32),
    parity: int,
    segment_plane: wp.array(dtype=wp.vec4),
    x: wp.array(dtype=wp.vec3),
    contact_normal: wp.array(dtype=wp.vec3),
    u: wp.array(dtype=float),
    chord_points: int,
    chord_spacing: float,
    vertex_plane: wp.array(dtype=wp.vec4),
    crease: int,
    crease_plane: wp.array(dtype=wp.vec4),
    crease_t: wp.array(dtype=float),
    wall_push: wp.array(dtype=wp.vec3),
):
    """Keep the chord points of every segment inside too (its midpoint, more on a long
    segment: find_contacts), so no segment cuts a bend or a carina. A point at t along the
    segment that is ``depth`` beyond its plane moves its ends by depth (1 - t) / s and depth t /
    s along the normal, s = (1 - t)^2 + t^2 (the point then moves by depth: equal masses), or
    only the distal end, by depth / (1 - t), where the proximal one is pinned; the points of one
    segment in turn. Launched twice (even, odd segments) so that no two threads move the same
    vertex. The chord projections move vertices along the chord point's normal, which pushed a
    shaft vertex 1.2 mm out through its own wall in the soak, so each vertex is then put back
    behind its own plane (projection only: contain_vertices applied the friction) by the last
    thread that moves it: the odd segment's thread for both its ends, segment 0's for the
    tip. With ``crease`` = 1 the segment's crease point (find_contacts) is kept inside its
    plane the same way, after the chord points."""
    tid = wp.tid()
    e, d, i = vertex_owner(layout, dev, tid)
    if fault[e] != 0:
        return
    n = dev.n_vertices[d]
    if i >= n - 1 or (i % 2) != parity:
        return
    m = chord_count(u[tid + 1] - u[tid], chord_spacing, chord_points)
    pinned = i == n - 2
    for j in range(m):
        chord_point_inside(tid, float(j + 1) / float(m + 1),
                           segment_plane[tid * chord_points + j], pinned, x, contact_normal,
                           wall_push)
    if crease != 0:
        chord_point_inside(tid, crease_t[tid], crease_plane[tid], pinned, x, contact_normal,
                           wall_push)
    if parity == 1:
        behind_plane(tid, vertex_plane, x, contact_normal, wall_push)
        behind_plane(tid + 1, vertex_plane, x, contact_normal, wall_push)
    elif i == 0:
        behind_plane(tid, vertex_plane, x, contact_normal, wall_push)


@wp.func
def chord_point_inside(tid: int, t: float, pl: wp.vec4, pinned: bool,
                       x: wp.array(dtype=wp.vec3), contact_normal: wp.array(dtype=wp.vec3),
                       wall_push: wp.array(dtype=wp.vec3)):
    """The point at t along segment (tid, tid + 1) back behind its plane ``pl`` (if it has
    one) by moving the segment's ends along the normal (contain_midpoints); ``pinned``: the
    proximal end stays."""
    nrm = wp.vec3(pl[0], pl[1], pl[2])
    if wp.length_sq(nrm) > 0.5:
        a = x[tid]
        b = x[tid + 1]
        depth = wp.dot(nrm, a + t * (b - a)) - pl[3]
        if depth > -CONTACT_SKIN:
            contact_normal[tid] = nrm
            contact_normal[tid + 1] = nrm
        if depth > 0.0:
            if pinned:
                x[tid] = a - (depth / (1.0 - t)) * nrm  # b is pinned
                wall_push[tid] = wall_push[tid] - (depth / (1.0 - t)) * nrm
            else:
                s = (1.0 - t) * (1.0 - t) + t * t
                x[tid] = a - (depth * (1.0 - t) / s) * nrm
                x[tid + 1] = b - (depth * t / s) * nrm
                wall_push[tid] = wall_push[tid] - (depth * (1.0 - t) / s) * nrm
                wall_push[tid + 1] = wall_push[tid + 1] - (depth * t / s) * nrm


@wp.func
def behind_plane(v: int, vertex_plane: wp.array(dtype=wp.vec4), x: wp.array(dtype=wp.vec3),
                 contact_normal: wp.array(dtype=wp.vec3), wall_push: wp.array(dtype=wp.vec3)):
    """Vertex v back on the inner side of its own contact plane (if it has one), its normal
    recorded when it touches."""
    pl = vertex_plane[v]
    nrm = wp.vec3(pl[0], pl[1], pl[2])
    if wp.length_sq(nrm) > 0.5:
        depth = wp.dot(nrm, x[v]) - pl[3]
        if depth > -CONTACT_SKIN:
            contact_normal[v] = nrm
        if depth > 0.0:
            x[v] = x[v] - depth * nrm
            wall_push[v] = wall_push[v] - depth * nrm


@wp.func
def segment_at(u: wp.array(dtype=float), vb: int, n: int, uq: float):
    """Index k of the segment [u_k, u_{k+1}] holding material coordinate uq (binary search)."""
    lo = int(0)
    hi = n - 1
    while hi - lo > 1:
        mid = (lo + hi) / 2
        if u[vb + mid] <= uq:
            lo = mid
        else:
            hi = mid
    return lo


@wp.kernel
def carry_inner(
    layout: Layout,
    dev: Devices,
    fault: wp.array(dtype=wp.int32),
    inner: int,
    outer: int,
    inserted: wp.array(dtype=float),
    rotation: wp.array(dtype=float),
    u: wp.array(dtype=float),
    x: wp.array(dtype=wp.vec3),
    q: wp.array(dtype=wp.quat),
    slaved: wp.array(dtype=wp.int32),
):
    """Coaxial devices as one combined rod where both are inside: every vertex of the inner
    device (the wire) that lies inside the outer one (the catheter) is put on the catheter's
    centreline at the same arc length from the insertion point (both enter on one axis), and
    each such segment takes the catheter's frame turned by the wire's own rotation relative to
    the catheter (the wire turns freely in the lumen). Flagged vertices and segments have no
    mobility in the wire's rod solve; the catheter's solve carries their bending stiffness
    and rest curvature (block_jacobian). One thread per inner-device vertex."""
    tid = wp.tid()
    ni = dev.n_vertices[inner]
    e = tid / ni
    i = tid - e * ni
    if fault[e] != 0:
        return
    ib = e * layout.vertices_per_env + dev.vertex_offset[inner]
    ob = e * layout.vertices_per_env + dev.vertex_offset[outer]
    sib = e * layout.segments_per_env + dev.segment_offset[inner]
    sob = e * layout.segments_per_env + dev.segment_offset[outer]
    no = dev.n_vertices[outer]
    li = inserted[e * layout.n_devices + inner]
    lo = inserted[e * layout.n_devices + outer]
    shift = li - lo  # inner material coordinate minus the outer one at the same point
    uc = u[ib + i] - shift
    if uc < u[ob]:  # beyond the outer device's tip: a free rod
        slaved[ib + i] = 0
        return
    slaved[ib + i] = 1
    k = segment_at(u, ob, no, uc)
    t = wp.clamp((uc - u[ob + k]) / wp.max(u[ob + k + 1] - u[ob + k], 1.0e-9), 0.0, 1.0)
    x[ib + i] = (1.0 - t) * x[ob + k] + t * x[ob + k + 1]
    if i < ni - 1:
        um = 0.5 * (u[ib + i] + u[ib + i + 1]) - shift
        km = segment_at(u, ob, no, um)
        turn = rotation[e * layout.n_devices + inner] - rotation[e * layout.n_devices + outer]
        q[sib + i] = q[sob + km] * wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), turn)


LENGTH_BAND = wp.constant(0.05)  # restore_lengths leaves strains within +-5% to the rod solve


@wp.func
def _length_move(v: int, vertex_plane: wp.array(dtype=wp.vec4),
                 contact_normal: wp.array(dtype=wp.vec3), x: wp.array(dtype=wp.vec3),
                 corr: wp.vec3, wall_push: wp.array(dtype=wp.vec3)):
    """Move vertex v by ``corr``, but not into the wall it touches and not out of its plane."""
    nrm = contact_normal[v]
    c = corr
    if wp.length_sq(nrm) > 0.5:
        c = c - wp.max(wp.dot(c, nrm), 0.0) * nrm
    q = x[v] + c
    pl = vertex_plane[v]
    pn = wp.vec3(pl[0], pl[1], pl[2])
    if wp.length_sq(pn) > 0.5:
        depth = wp.dot(pn, q) - pl[3]
        if depth > 0.0:
            q = q - depth * pn
    wall_push[v] = wall_push[v] + (q - x[v] - corr)  # what the wall took from the move
    x[v] = q


@wp.func
def _inv_mass_free(dev: Devices, d: int, u: wp.array(dtype=float), vb: int, i: int, n: int,
                   slaved: wp.array(dtype=wp.int32)):
    if i >= n - 1 or slaved[vb + i] != 0:
        return 0.0
    return 1.0 / vertex_mass(dev, d, u, vb, i, n)


@wp.kernel
def restore_lengths(
    layout: Layout,
    dev: Devices,
    fault: wp.array(dtype=wp.int32),
    u: wp.array(dtype=float),
    slaved: wp.array(dtype=wp.int32),
    vertex_plane: wp.array(dtype=wp.vec4),
    contact_normal: wp.array(dtype=wp.vec3),
    x: wp.array(dtype=wp.vec3),
    passes: int,
    moved: wp.array(dtype=wp.int32),
    wall_push: wp.array(dtype=wp.vec3),
):
    """Segment-length limits after the wall projection (one thread per rod, ``passes``
    symmetric Gauss-Seidel sweeps, tip to hub and back; PBD, mass-weighted). The projection
    moves each vertex on its own and can leave a tip segment several times (or a fraction of)
    its rest length for a substep; a segment strained beyond +-LENGTH_BAND is pulled back to
    the band, one inside it is left to the rod solve. A vertex touching the wall may move away
    from it and along it, not into it, and no vertex leaves its contact plane; the pinned
    proximal vertex and carried (slaved) vertices stay."""
    rod = wp.tid()
    e = rod / layout.n_devices
    d = rod - e * layout.n_devices
    if fault[e] != 0:
        return
    n = dev.n_vertices[d]
    vb = e * layout.vertices_per_env + dev.vertex_offset[d]
    for i in range(n):
        moved[vb + i] = 0
    for _ in range(passes):
        changed = int(0)
        for sweep in range(2):
            for k in range(n - 1):
                j = k
                if sweep == 1:
                    j = n - 2 - k
                rest = u[vb + j + 1] - u[vb + j]
                delta = x[vb + j] - x[vb + j + 1]
                length = wp.length(delta)
                excess = float(0.0)
                if length > (1.0 + LENGTH_BAND) * rest:
                    excess = length - (1.0 + LENGTH_BAND) * rest
                if length < (1.0 - LENGTH_BAND) * rest:
                    excess = length - (1.0 - LENGTH_BAND) * rest
                if excess != 0.0 and length > 1.0e-9:
                    w_a = _inv_mass_free(dev, d, u, vb, j, n, slaved)
                    w_b = _inv_mass_free(dev, d, u, vb, j + 1, n, slaved)
                    if w_a + w_b > 0.0:
                        moved[vb + j] = 1
                        moved[vb + j + 1] = 1
                        changed = 1
                        g = (excess / (length * (w_a + w_b))) * delta
                        _length_move(vb + j, vertex_plane, contact_normal, x, -w_a * g,
                                     wall_push)
                        _length_move(vb + j + 1, vertex_plane, contact_normal, x, w_b * g,
                                     wall_push)
        if changed == 0:
            break  # every segment within the band: nothing for the other passes to do


@wp.kernel
def clear_wall_push(wall_push: wp.array(dtype=wp.vec3)):
    """Zero the wall's displacements at the start of a control step."""
    wall_push[wp.tid()] = wp.vec3(0.0)


@wp.kernel
def wall_loads(
    layout: Layout,
    dev: Devices,
    params: Params,
    walls: Walls,
    fault: wp.array(dtype=wp.int32),
    inserted: wp.array(dtype=float),
    u: wp.array(dtype=float),
    x: wp.array(dtype=wp.vec3),
    slaved: wp.array(dtype=wp.int32),
    vertex_plane: wp.array(dtype=wp.vec4),
    wall_push: wp.array(dtype=wp.vec3),
    impulse_scale: float,
    window: float,
    peak: wp.array(dtype=float),
    total: wp.array(dtype=float),
    tip: wp.array(dtype=float),
    penetration: wp.array(dtype=float),
):
    """The wall's load on every rod over the last control step, one thread per rod (units:
    g mm / s^2 = 1e-6 N, mm). Every wall correction of a vertex in the step -- the
    projections' moves (with friction), the share of the rod solve's moves that the wall hold
    took away, what restore_lengths was not allowed to move into the wall -- is summed in
    ``wall_push``; a position correction dx in a substep of length h is an impulse m dx / h,
    so the step's mean wall force on the vertex is m sum(dx) / (substeps h^2)
    (``impulse_scale`` = 1 / (substeps h^2), m with the carried wire where the catheter
    carries it). The rod is cut into pieces of at least ``window`` mm from the distal tip and
    the force on a piece is the magnitude of the sum over its vertices (single vertices are
    not resolved: neighbours' corrections alternate as the hold and the chord-point
    projections share a contact between them). Vertices carried on the catheter's axis
    (``slaved``) count nothing: their loads are the catheter's. Per rod: the largest piece
    force (``peak``), their sum (``total``), the distal piece's (``tip``), and the deepest a
    vertex with a contact plane lies beyond the wall at the step's end, device radius
    included (``penetration``, >= 0). An environment without walls or with a fault reports
    zeros."""
    rod = wp.tid()
    e = rod / layout.n_devices
    d = rod - e * layout.n_devices
    peak[rod] = 0.0
    total[rod] = 0.0
    tip[rod] = 0.0
    penetration[rod] = 0.0
    g = walls.env_vasculature[e]
    if g < 0 or fault[e] != 0:
        return
    n = dev.n_vertices[d]
    vb = e * layout.vertices_per_env + dev.vertex_offset[d]
    radius = dev.radius[d]
    l_in, l_out = pair_lengths(layout, params, inserted, e)
    u_start = u[vb]
    acc = wp.vec3(0.0)
    first = int(1)
    f_peak = float(0.0)
    f_sum = float(0.0)
    depth = float(0.0)
    for i in range(n - 1):
        v = vb + i
        if slaved[v] == 0:
            m = vertex_mass(dev, d, u, vb, i, n) * carried_mass_factor(dev, params, d, u[v],
                                                                       l_in, l_out)
            acc += (m * impulse_scale) * wall_push[v]
            if has_plane(vertex_plane[v]):
                hit, k = wall_hit(walls, g, x[v])
                if k >= 0:
                    depth = wp.max(depth, hit[3] + radius)
        if u[v + 1] - u_start >= window or i == n - 2:
            f = wp.length(acc)
            f_peak = wp.max(f_peak, f)
            f_sum += f
            if first != 0:
                tip[rod] = f
            first = 0
            u_start = u[v + 1]
            acc = wp.vec3(0.0)
    peak[rod] = f_peak
    total[rod] = f_sum
    penetration[rod] = depth
