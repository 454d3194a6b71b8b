"""The pair functionals' kernels: collision, goal and contact sums over grid nodes, fused with
the poses of their operands, the culling boxes that bound their work, and the per-item
reductions of their per-line partial sums.

Each work row is a segment of a grid line (:func:`pair_line`), clipped to both operands'
posed body boxes (:func:`line_range`, boxes from :func:`box_kernel`); at each node the
operands are sampled (:func:`pair_node`, which also skips nodes whose integrand is provably
negligible) and :func:`integrand` gives the value and its derivatives. Partial sums per row
are reduced per item by :func:`sum_lines_kernel` (value, pose gradients) or, for contact's
minimum, by :func:`min_bound_kernel` / :func:`min_node_kernel`.
"""

from typing import Any

import warp as wp

from warp_sdf.kernels.sampling import (
    body_point,
    node_world,
    pose_grad_row,
    sdf_sample,
    sdf_scatter,
    store_pose_grad,
)

__all__ = [
    "MODE_COLLISION",
    "MODE_CONTACT",
    "MODE_GOAL",
    "box_kernel",
    "integrate_pair_backward_kernel",
    "integrate_pair_kernel",
    "min_bound_kernel",
    "min_node_kernel",
    "min_pair_kernel",
    "sum_lines_kernel",
]

#: The integrand of a pair kernel (its ``mode`` argument): sigmoid(-a phi1) sigmoid(-a phi2),
#: sigmoid(-a phi1) sigmoid(a phi2), |phi1| + |phi2|.
MODE_COLLISION = wp.constant(0)
MODE_GOAL = wp.constant(1)
MODE_CONTACT = wp.constant(2)


@wp.func
def sigmoid(z: Any):
    # branch form: exp never overflows, so adjoints stay finite for large |z|
    one = type(z)(1.0)
    if z >= type(z)(0.0):
        return one / (one + wp.exp(-z))
    e = wp.exp(z)
    return e / (one + e)


# ----------------------------------------------------------------------------- pair kernels
@wp.func
def line_range(
    cull: int,
    pose: wp.array2d(dtype=Any),
    body: wp.array3d(dtype=Any),
    which: int,
    b: int,
    x0: Any,
    x1: Any,
    geo: wp.array(dtype=Any),
    k0: int,
    k1: int,
):
    """Clip the line x(k) = (x0, x1, lo2 + k h2), k in [k0, k1), to the posed body box.

    body[which, b] = [lo (3), hi (3)] is a box in the body frame outside which the
    operand is provably above the cull threshold; along the line the body
    point p(k) = R^T (x(k) - r) moves linearly, so each body axis bounds k to a
    slab, as in ray-box clipping. No-op when cull == 0.
    """
    if cull == 0:
        return k0, k1
    lo2 = geo[2]
    h2 = geo[5]
    pa0, pa1, pa2 = body_point(pose, b, x0, x1, lo2)
    kmin = type(x0)(k0)
    kmax = type(x0)(k1 - 1)
    for m in range(3):
        pm = pa0
        if m == 1:
            pm = pa1
        if m == 2:
            pm = pa2
        d = h2 * pose[b, 6 + m]  # d p_m / dk = h2 * (R^T e2)_m = h2 * R[2, m]
        slack = type(x0)(1.0e-6) * (wp.abs(body[which, b, 3 + m] - body[which, b, m]) + h2)
        lo = body[which, b, m] - slack
        hi = body[which, b, 3 + m] + slack
        if wp.abs(d) < type(x0)(1.0e-20):
            if pm < lo or pm > hi:
                return k0, k0
        else:
            ta = (lo - pm) / d
            tb = (hi - pm) / d
            kmin = wp.max(kmin, wp.min(ta, tb))
            kmax = wp.min(kmax, wp.max(ta, tb))
    if kmax < kmin:
        return k0, k0
    return wp.max(k0, int(wp.ceil(kmin))), wp.min(k1, int(wp.floor(kmax)) + 1)


@wp.func
def box_lines(box: wp.array2d(dtype=wp.int32), b: int, stride: int):
    """Number of lines (every stride-th i and j) of item b's box; 0 for an empty box."""
    ni = (box[b, 1] - box[b, 0] + stride - 1) // stride
    nj = (box[b, 3] - box[b, 2] + stride - 1) // stride
    if ni <= 0 or nj <= 0 or box[b, 5] <= box[b, 4]:
        return 0
    return ni * nj


@wp.func
def pair_line(
    box: wp.array2d(dtype=wp.int32),
    b: int,
    row: int,
    stride: int,
    segs: int,
    cull1: int,
    pose1: wp.array2d(dtype=Any),
    cull2: int,
    pose2: wp.array2d(dtype=Any),
    body: wp.array3d(dtype=Any),
    geo: wp.array(dtype=Any),
):
    """Work row ``row < box_lines(box, b, stride) * segs`` of item b's box: (i, j, k_start, k_end).

    Row r is segment r % segs of line r // segs: each line (every stride-th i, j) is cut
    into ``segs`` equal runs of k (more threads for the GPU; 1 on the CPU). k_start..k_end
    (half-open, step ``stride``, aligned to the box start) is that run clipped to both
    operands' posed body boxes body[0, b], body[1, b]; k_end <= k_start when it is
    clipped away.
    """
    line = row // segs
    seg = row % segs
    i0 = box[b, 0]
    j0 = box[b, 2]
    k0 = box[b, 4]
    k1 = box[b, 5]
    nj = (box[b, 3] - j0 + stride - 1) // stride
    i = i0 + (line // nj) * stride
    j = j0 + (line % nj) * stride
    nk = (k1 - k0 + stride - 1) // stride  # nodes of the line
    per = (nk + segs - 1) // segs  # nodes per segment
    sa = wp.min(k0 + seg * per * stride, k1)  # a segment past the end is empty
    sb = wp.min(k1, sa + per * stride)
    xa0, xa1, xa2 = node_world(geo, i, j, 0)
    ka, kb = line_range(cull1, pose1, body, 0, b, xa0, xa1, geo, sa, sb)
    kc, kd = line_range(cull2, pose2, body, 1, b, xa0, xa1, geo, ka, kb)
    ks = sa + ((kc - sa + stride - 1) // stride) * stride
    return i, j, ks, kd


@wp.func
def posed_value(
    phi: wp.array2d(dtype=Any),
    row: int,
    posed: int,
    pose: wp.array2d(dtype=Any),
    b: int,
    n: int,
    x0: Any,
    x1: Any,
    x2: Any,
    geo: wp.array(dtype=Any),
    dims: wp.vec3i,
):
    """Value and body gradient of one operand at world node x (index n); unposed: the node value."""
    zero = type(x0)(0.0)
    if posed == 0:
        return phi[row, n], zero, zero, zero, x0, x1, x2
    p0, p1, p2 = body_point(pose, b, x0, x1, x2)
    v, g0, g1, g2 = sdf_sample(phi, row, p0, p1, p2, geo, dims)
    return v, g0, g1, g2, p0, p1, p2


@wp.func
def negligible(mode: int, which: int, v: Any, skip: Any):
    """Whether operand ``which`` at value v makes the integrand provably < CULL_EPS.

    skip = log(1/CULL_EPS - 1) / a: sigmoid(-a v) < CULL_EPS for v > skip (the object
    factors), sigmoid(a v) < CULL_EPS for v < -skip (the goal-region factor).
    """
    if mode == MODE_CONTACT:
        return False
    if which == 1 or mode == MODE_COLLISION:
        return v > skip
    return v < -skip


@wp.func
def pair_node(
    mode: int,
    phi1: wp.array2d(dtype=Any),
    r1: int,
    posed1: int,
    pose1: wp.array2d(dtype=Any),
    phi2: wp.array2d(dtype=Any),
    r2: int,
    posed2: int,
    pose2: wp.array2d(dtype=Any),
    b: int,
    n: int,
    x0: Any,
    x1: Any,
    x2: Any,
    geo: wp.array(dtype=Any),
    dims: wp.vec3i,
    skip: Any,
):
    """Both operands at world node x (index n), unless the integrand there is provably below
    CULL_EPS (:func:`negligible`): (live, v1, g1, p1, v2, g2, p2), the values, body gradients
    and body points of :func:`posed_value` (g and p as 3-vectors); live is 0 for a skipped
    node (the rest then zero). The cheap factor is tested first (an unposed operand is one
    read), then the posed one, so a skipped node costs as little as it can."""
    zero = type(x0)(0.0)
    z3 = wp.vector(zero, zero, zero)
    if posed2 == 0:
        if negligible(mode, 2, phi2[r2, n], skip):
            return 0, zero, z3, z3, zero, z3, z3
    v1, a0, a1, a2, p10, p11, p12 = posed_value(phi1, r1, posed1, pose1, b, n, x0, x1, x2, geo, dims)
    if negligible(mode, 1, v1, skip):
        return 0, zero, z3, z3, zero, z3, z3
    v2, c0, c1, c2, p20, p21, p22 = posed_value(phi2, r2, posed2, pose2, b, n, x0, x1, x2, geo, dims)
    if posed2 != 0:
        if negligible(mode, 2, v2, skip):
            return 0, zero, z3, z3, zero, z3, z3
    return 1, v1, wp.vector(a0, a1, a2), wp.vector(p10, p11, p12), v2, wp.vector(c0, c1, c2), wp.vector(p20, p21, p22)


@wp.func
def integrand(mode: int, v1: Any, v2: Any, a: Any):
    """(f, df/dv1, df/dv2) of the pair integrand."""
    one = type(v1)(1.0)
    if mode == MODE_CONTACT:
        s1 = one
        s2 = one
        if v1 < type(v1)(0.0):
            s1 = -one
        if v2 < type(v1)(0.0):
            s2 = -one
        return wp.abs(v1) + wp.abs(v2), s1, s2
    A = sigmoid(-a * v1)
    if mode == MODE_COLLISION:
        B = sigmoid(-a * v2)
        return A * B, -a * A * (one - A) * B, -a * B * (one - B) * A
    C = sigmoid(a * v2)
    return A * C, -a * A * (one - A) * C, a * C * (one - C) * A


@wp.kernel(enable_backward=False)
def integrate_pair_kernel(
    phi1: wp.array2d(dtype=Any),
    idx1: wp.array(dtype=wp.int32),
    pose1: wp.array2d(dtype=Any),
    posed1: int,
    phi2: wp.array2d(dtype=Any),
    idx2: wp.array(dtype=wp.int32),
    pose2: wp.array2d(dtype=Any),
    posed2: int,
    geo: wp.array(dtype=Any),
    dims: wp.vec3i,
    box: wp.array2d(dtype=wp.int32),
    segs: int,
    body: wp.array3d(dtype=Any),
    cull1: int,
    cull2: int,
    mode: int,
    sharpness: Any,
    skip: Any,
    want_grad: int,
    partial: wp.array3d(dtype=Any),
):
    """Sum of the pair integrand over the nodes of box[b] = [i0, i1, j0, j1, k0, k1) (half-open).

    One thread per work row (a segment of a line (i, j) of the box, :func:`pair_line`);
    partial[b, row] receives [sum f, G1 (3), M1 (9), G2 (3), M2 (9)] (the pose sums
    only when want_grad), zeros for a row clipped away, so every row of the box is
    written (the caller sums them with :func:`sum_lines_kernel`). Rows past the box
    exit at once.
    """
    b, line = wp.tid()
    if line >= box_lines(box, b, 1) * segs:
        return
    i, j, kc, kd = pair_line(box, b, line, 1, segs, cull1, pose1, cull2, pose2, body, geo)
    n1 = dims[1]
    n2 = dims[2]
    r1 = idx1[b]
    r2 = idx2[b]
    zero = type(sharpness)(0.0)
    acc = zero
    G1 = wp.vector(zero, zero, zero)
    M1 = wp.outer(G1, G1)
    G2 = wp.vector(zero, zero, zero)
    M2 = wp.outer(G2, G2)
    for k in range(kc, kd):
        n = (i * n1 + j) * n2 + k
        x0, x1, x2 = node_world(geo, i, j, k)
        live, v1, g1, p1, v2, g2, p2 = pair_node(mode, phi1, r1, posed1, pose1, phi2, r2, posed2, pose2, b, n,
                                                 x0, x1, x2, geo, dims, skip)
        if live == 0:
            continue
        f, d1, d2 = integrand(mode, v1, v2, sharpness)
        acc += f
        if want_grad != 0:
            xv = wp.vector(x0, x1, x2)
            if posed1 != 0:
                gv1 = d1 * g1
                G1 += gv1
                M1 += wp.outer(xv, gv1)
            if posed2 != 0:
                gv2 = d2 * g2
                G2 += gv2
                M2 += wp.outer(xv, gv2)
    partial[b, line, 0] = acc
    if want_grad != 0:
        store_pose_grad(partial, b, line, 1, G1, M1)
        store_pose_grad(partial, b, line, 13, G2, M2)


@wp.kernel(enable_backward=False)
def integrate_pair_backward_kernel(
    phi1: wp.array2d(dtype=Any),
    idx1: wp.array(dtype=wp.int32),
    pose1: wp.array2d(dtype=Any),
    posed1: int,
    phi2: wp.array2d(dtype=Any),
    idx2: wp.array(dtype=wp.int32),
    pose2: wp.array2d(dtype=Any),
    posed2: int,
    geo: wp.array(dtype=Any),
    dims: wp.vec3i,
    box: wp.array2d(dtype=wp.int32),
    segs: int,
    body: wp.array3d(dtype=Any),
    cull1: int,
    cull2: int,
    mode: int,
    sharpness: Any,
    skip: Any,
    grad_value: wp.array(dtype=Any),
    want1: int,
    want2: int,
    grad_phi1: wp.array2d(dtype=Any),
    grad_phi2: wp.array2d(dtype=Any),
):
    """Adjoint of integrate_pair_kernel with respect to the SDF values.

    grad_value[b] already includes the cell volume. A posed operand scatters
    through its interpolation weights; an unposed one adds to its node.
    """
    b, line = wp.tid()
    if line >= box_lines(box, b, 1) * segs:
        return
    i, j, kc, kd = pair_line(box, b, line, 1, segs, cull1, pose1, cull2, pose2, body, geo)
    n1 = dims[1]
    n2 = dims[2]
    r1 = idx1[b]
    r2 = idx2[b]
    gv = grad_value[b]
    for k in range(kc, kd):
        n = (i * n1 + j) * n2 + k
        x0, x1, x2 = node_world(geo, i, j, k)
        live, v1, g1, p1, v2, g2, p2 = pair_node(mode, phi1, r1, posed1, pose1, phi2, r2, posed2, pose2, b, n,
                                                 x0, x1, x2, geo, dims, skip)
        if live == 0:
            continue
        f, d1, d2 = integrand(mode, v1, v2, sharpness)
        if want1 != 0:
            if posed1 != 0:
                sdf_scatter(grad_phi1, r1, p1[0], p1[1], p1[2], geo, dims, gv * d1)
            else:
                wp.atomic_add(grad_phi1, r1, n, gv * d1)
        if want2 != 0:
            if posed2 != 0:
                sdf_scatter(grad_phi2, r2, p2[0], p2[1], p2[2], geo, dims, gv * d2)
            else:
                wp.atomic_add(grad_phi2, r2, n, gv * d2)


@wp.kernel(enable_backward=False)
def min_pair_kernel(
    phi1: wp.array2d(dtype=Any),
    idx1: wp.array(dtype=wp.int32),
    pose1: wp.array2d(dtype=Any),
    posed1: int,
    phi2: wp.array2d(dtype=Any),
    idx2: wp.array(dtype=wp.int32),
    pose2: wp.array2d(dtype=Any),
    posed2: int,
    geo: wp.array(dtype=Any),
    dims: wp.vec3i,
    box: wp.array2d(dtype=wp.int32),
    segs: int,
    body: wp.array3d(dtype=Any),
    cull1: int,
    cull2: int,
    stride: int,
    line_min: wp.array2d(dtype=Any),
    line_arg: wp.array2d(dtype=wp.int32),
):
    """Per line of box[b] (every stride-th node per axis): min of |phi1'| + |phi2'| and its node index.

    A line clipped away gets (1e38, -1); every line of the box is written (the caller
    reduces them with :func:`min_rows`).
    """
    b, line = wp.tid()
    if line >= box_lines(box, b, stride) * segs:
        return
    i, j, ks, kd = pair_line(box, b, line, stride, segs, cull1, pose1, cull2, pose2, body, geo)
    n1 = dims[1]
    n2 = dims[2]
    r1 = idx1[b]
    r2 = idx2[b]
    best = type(geo[0])(1.0e38)
    arg = int(-1)
    for kk in range(ks, kd, stride):
        n = (i * n1 + j) * n2 + kk
        x0, x1, x2 = node_world(geo, i, j, kk)
        v1, a0, a1, a2, p10, p11, p12 = posed_value(phi1, r1, posed1, pose1, b, n, x0, x1, x2, geo, dims)
        v2, b0, b1, b2, p20, p21, p22 = posed_value(phi2, r2, posed2, pose2, b, n, x0, x1, x2, geo, dims)
        u = wp.abs(v1) + wp.abs(v2)
        if u < best:
            best = u
            arg = n
    line_min[b, line] = best
    line_arg[b, line] = arg



# ----------------------------------------------------------------------------- culling boxes
@wp.func
def shrink_to_support(
    profile: wp.array2d(dtype=Any),
    row: int,
    pose: wp.array2d(dtype=Any),
    t: Any,
    geo: wp.array(dtype=Any),
    dims: wp.vec3i,
    box: wp.array2d(dtype=wp.int32),
    body: wp.array3d(dtype=Any),
    which: int,
    b: int,
):
    """Shrink box[b] (half-open node ranges, world grid) to where the operand posed by
    pose[b] can be below t, and write its body-frame box to body[which, b].

    profile[row] holds, per axis d and node slab s along d, the minimum of the
    SDF over that slab (axes concatenated: n0, then n1, then n2 entries). A
    value below t at p needs a node below t within one cell of clamp(p)
    (interpolation is a convex combination), and past the grid border the
    extension adds |p - clamp(p)|, so p lies within t - min(phi) of the grid.
    Posed, the body box's world AABB intersects box[b]. An operand never below t
    empties box[b].
    """
    offset = int(0)
    empty = int(0)
    blo = wp.vector(geo[0], geo[1], geo[2])
    bhi = wp.vector(geo[0], geo[1], geo[2])
    rmin = profile[row, 0]
    for s in range(dims[0]):
        rmin = wp.min(rmin, profile[row, s])
    ext = wp.max(t - rmin, type(t)(0.0))
    for d in range(3):
        n = dims[d]
        first = n
        last = int(-1)
        for s in range(n):
            if profile[row, offset + s] < t:
                if first == n:
                    first = s
                last = s
        offset += n
        lo = geo[d]
        h = geo[3 + d]
        if last < first:
            empty = 1
        elif n > 1:
            blo[d] = lo + h * type(t)(first - 1)
            bhi[d] = lo + h * type(t)(last + 1)
            if first == 0:
                blo[d] = blo[d] - ext
            if last == n - 1:
                bhi[d] = bhi[d] + ext
    for d in range(3):
        body[which, b, d] = blo[d]
        body[which, b, 3 + d] = bhi[d]
    if empty != 0:
        box[b, 1] = box[b, 0]
        box[b, 3] = box[b, 2]
        box[b, 5] = box[b, 4]
    else:
        for d in range(3):
            wc = pose[b, 9 + d]
            we = type(t)(0.0)
            for m in range(3):
                cm = type(t)(0.5) * (blo[m] + bhi[m])
                em = type(t)(0.5) * (bhi[m] - blo[m])
                wc += pose[b, 3 * d + m] * cm
                we += wp.abs(pose[b, 3 * d + m]) * em
            if dims[d] > 1:
                i_lo = wp.max(int(wp.floor((wc - we - geo[d]) / geo[3 + d])), 0)
                i_hi = wp.min(int(wp.ceil((wc + we - geo[d]) / geo[3 + d])) + 1, dims[d])
                a0 = wp.max(box[b, 2 * d], i_lo)
                a1 = wp.min(box[b, 2 * d + 1], i_hi)
                box[b, 2 * d] = a0
                box[b, 2 * d + 1] = wp.max(a1, a0)


@wp.func
def support_box(
    profile1: wp.array2d(dtype=Any),
    idx1: wp.array(dtype=wp.int32),
    pose1: wp.array2d(dtype=Any),
    t1: Any,
    cull1: int,
    profile2: wp.array2d(dtype=Any),
    idx2: wp.array(dtype=wp.int32),
    pose2: wp.array2d(dtype=Any),
    t2: Any,
    cull2: int,
    geo: wp.array(dtype=Any),
    dims: wp.vec3i,
    box: wp.array2d(dtype=wp.int32),
    body: wp.array3d(dtype=Any),
    b: int,
):
    """box[b] = the whole grid, shrunk (:func:`shrink_to_support`) to where posed operand 1 can
    be below t1 (if cull1) and operand 2 below t2 (if cull2); their body-frame boxes go to
    body[0, b] and body[1, b]."""
    box[b, 0] = 0
    box[b, 1] = dims[0]
    box[b, 2] = 0
    box[b, 3] = dims[1]
    box[b, 4] = 0
    box[b, 5] = dims[2]
    if cull1 != 0:
        shrink_to_support(profile1, idx1[b], pose1, t1, geo, dims, box, body, 0, b)
    if cull2 != 0:
        shrink_to_support(profile2, idx2[b], pose2, t2, geo, dims, box, body, 1, b)


@wp.kernel(enable_backward=False)
def box_kernel(
    profile1: wp.array2d(dtype=Any),
    idx1: wp.array(dtype=wp.int32),
    pose1: wp.array2d(dtype=Any),
    threshold1: wp.array(dtype=Any),
    cull1: int,
    profile2: wp.array2d(dtype=Any),
    idx2: wp.array(dtype=wp.int32),
    pose2: wp.array2d(dtype=Any),
    threshold2: wp.array(dtype=Any),
    cull2: int,
    geo: wp.array(dtype=Any),
    dims: wp.vec3i,
    box: wp.array2d(dtype=wp.int32),
    body: wp.array3d(dtype=Any),
):
    """:func:`support_box` at thresholds threshold1[b], threshold2[b]. One thread per item."""
    b = wp.tid()
    support_box(profile1, idx1, pose1, threshold1[b], cull1, profile2, idx2, pose2, threshold2[b], cull2, geo, dims,
                box, body, b)



# ----------------------------------------------------------------------------- per-item reductions
#: float64 accumulators of one partial row (value + two operands' G, M)
vec25d = wp.types.vector(length=25, dtype=wp.float64)


@wp.func
def partial_G(tot: vec25d, col: int, like: Any):
    return wp.vector(type(like)(tot[col]), type(like)(tot[col + 1]), type(like)(tot[col + 2]))


@wp.func
def partial_M(tot: vec25d, col: int, like: Any):
    o = col + 3
    return wp.matrix(
        type(like)(tot[o + 0]), type(like)(tot[o + 1]), type(like)(tot[o + 2]),
        type(like)(tot[o + 3]), type(like)(tot[o + 4]), type(like)(tot[o + 5]),
        type(like)(tot[o + 6]), type(like)(tot[o + 7]), type(like)(tot[o + 8]),
        shape=(3, 3),
    )


@wp.kernel(enable_backward=False)
def sum_lines_kernel(
    partial: wp.array3d(dtype=Any),
    box: wp.array2d(dtype=wp.int32),
    segs: int,
    value_col: int,
    q1: wp.array2d(dtype=Any),
    pose1: wp.array2d(dtype=Any),
    col1: int,
    q2: wp.array2d(dtype=Any),
    pose2: wp.array2d(dtype=Any),
    col2: int,
    se3: int,
    scale: Any,
    value: wp.array(dtype=Any),
    dq1: wp.array2d(dtype=Any),
    dq2: wp.array2d(dtype=Any),
):
    """Per item, sum partial[b, row, :] over the work rows of box[b] (lines x segs, in float64) and finish:
    value[b] = scale * sum[value_col]; dq1[b] (dq2[b]) = scale * dF/dq of the pose whose
    G, M sums start at column col1 (col2), via :func:`pose_grad_row`. A negative column
    skips that output.

    Tiled: one block per item (launch dim (B, block_dim)); each thread sums every
    block_dim-th line, then a block reduction (``wp.tile_sum``, fixed order) adds the
    threads' sums, so the result is deterministic. On the CPU block_dim is 1.
    """
    b, lane = wp.tid()
    C = partial.shape[2]
    lines = box_lines(box, b, 1) * segs
    acc = vec25d()
    for line in range(lane, lines, wp.block_dim()):
        for c in range(C):
            acc[c] += wp.float64(partial[b, line, c])
    # every thread reads the sum: extracting from a tile is a block-wide barrier on CUDA
    tot = wp.tile_sum(wp.tile(acc, preserve_type=True))[0]
    if lane == 0:
        if value_col >= 0:
            value[b] = scale * type(scale)(tot[value_col])
        if col1 >= 0:
            pose_grad_row(q1, pose1, b, partial_G(tot, col1, scale), partial_M(tot, col1, scale), se3, scale, dq1)
        if col2 >= 0:
            pose_grad_row(q2, pose2, b, partial_G(tot, col2, scale), partial_M(tot, col2, scale), se3, scale, dq2)


@wp.func
def min_rows(line_min: wp.array2d(dtype=Any), line_arg: wp.array2d(dtype=wp.int32), b: int, rows: int, lane: int):
    """Block reduction of item b's first ``rows`` row minima: (min, node of the min). Ties go
    to the smallest node index among the threads' first minima (deterministic); node is
    2147483647 when no row has a node. Every thread of the block must call it."""
    best = type(line_min[b, 0])(1.0e38)
    arg = int(2147483647)
    for line in range(lane, rows, wp.block_dim()):
        v = line_min[b, line]
        if v < best:
            best = v
            arg = line_arg[b, line]
    gbest = wp.tile_min(wp.tile(best))[0]
    cand = int(2147483647)
    if best == gbest:
        cand = arg
    node = wp.tile_min(wp.tile(cand))[0]
    return gbest, node


@wp.kernel(enable_backward=False)
def min_bound_kernel(
    line_min: wp.array2d(dtype=Any),
    line_arg: wp.array2d(dtype=wp.int32),
    box_in: wp.array2d(dtype=wp.int32),
    stride: int,
    segs: int,
    slack_abs: Any,
    slack_rel: Any,
    profile1: wp.array2d(dtype=Any),
    idx1: wp.array(dtype=wp.int32),
    pose1: wp.array2d(dtype=Any),
    cull1: int,
    profile2: wp.array2d(dtype=Any),
    idx2: wp.array(dtype=wp.int32),
    pose2: wp.array2d(dtype=Any),
    cull2: int,
    geo: wp.array(dtype=Any),
    dims: wp.vec3i,
    box: wp.array2d(dtype=wp.int32),
    body: wp.array3d(dtype=Any),
):
    """Contact's coarse pass, finished per item: U = min of the rows of box_in[b] + slack_abs +
    slack_rel |min| bounds the exact minimum, and box[b] = the grid shrunk to where posed
    operand 1 (if cull1) and operand 2 (if cull2) can be below U (:func:`support_box`). Tiled: one block per item (launch dim (B, block_dim))."""
    b, lane = wp.tid()
    gbest, node = min_rows(line_min, line_arg, b, box_lines(box_in, b, stride) * segs, lane)
    if lane == 0:
        t = gbest + slack_abs + slack_rel * wp.abs(gbest)
        support_box(profile1, idx1, pose1, t, cull1, profile2, idx2, pose2, t, cull2, geo, dims, box, body, b)


@wp.kernel(enable_backward=False)
def min_node_kernel(
    line_min: wp.array2d(dtype=Any),
    line_arg: wp.array2d(dtype=wp.int32),
    box: wp.array2d(dtype=wp.int32),
    segs: int,
    phi1: wp.array2d(dtype=Any),
    idx1: wp.array(dtype=wp.int32),
    pose1: wp.array2d(dtype=Any),
    posed1: int,
    phi2: wp.array2d(dtype=Any),
    idx2: wp.array(dtype=wp.int32),
    pose2: wp.array2d(dtype=Any),
    posed2: int,
    geo: wp.array(dtype=Any),
    dims: wp.vec3i,
    q1: wp.array2d(dtype=Any),
    want1: int,
    q2: wp.array2d(dtype=Any),
    want2: int,
    se3: int,
    node_box: wp.array2d(dtype=wp.int32),
    value: wp.array(dtype=Any),
    dq1: wp.array2d(dtype=Any),
    dq2: wp.array2d(dtype=Any),
):
    """Contact's exact pass, finished per item: the argmin node x* of the rows of box[b], its
    one-node box node_box[b] (for the phi adjoint), value[b] = |phi1'(x*)| + |phi2'(x*)|, and
    dq1[b], dq2[b] (if want1 / want2) = the pose gradients of that term (sign(phi_i') times
    the SDF gradient, through :func:`pose_grad_row`), the same sums as
    :func:`integrate_pair_kernel` over the node box. Tiled like :func:`min_bound_kernel`."""
    b, lane = wp.tid()
    gbest, node = min_rows(line_min, line_arg, b, box_lines(box, b, 1) * segs, lane)
    if lane == 0:
        if node < 0 or node == 2147483647:
            node = 0
        n1 = dims[1]
        n2 = dims[2]
        k = node % n2
        j = (node // n2) % n1
        i = node // (n1 * n2)
        node_box[b, 0] = i
        node_box[b, 1] = i + 1
        node_box[b, 2] = j
        node_box[b, 3] = j + 1
        node_box[b, 4] = k
        node_box[b, 5] = k + 1
        x0, x1, x2 = node_world(geo, i, j, k)
        v1, a0, a1, a2, p10, p11, p12 = posed_value(phi1, idx1[b], posed1, pose1, b, node, x0, x1, x2, geo, dims)
        v2, c0, c1, c2, p20, p21, p22 = posed_value(phi2, idx2[b], posed2, pose2, b, node, x0, x1, x2, geo, dims)
        f, d1, d2 = integrand(MODE_CONTACT, v1, v2, v1)
        value[b] = f
        xv = wp.vector(x0, x1, x2)
        one = type(v1)(1.0)
        if want1 != 0:
            G1 = d1 * wp.vector(a0, a1, a2)
            pose_grad_row(q1, pose1, b, G1, wp.outer(xv, G1), se3, one, dq1)
        if want2 != 0:
            G2 = d2 * wp.vector(c0, c1, c2)
            pose_grad_row(q2, pose2, b, G2, wp.outer(xv, G2), se3, one, dq2)

