"""Shared Warp helpers of the kernels: grid cells, interpolation, poses, and point sampling.

A body point is placed in the grid (:func:`world_cell`), the SDF is interpolated in its cell
(:func:`cell_lerp`, with the out-of-grid extension in :func:`sdf_sample`) or its adjoint is
scattered (:func:`cell_scatter`); poses become ``world_T_body`` rows (:func:`pose_row`,
:func:`pose_matrix_kernel`, which also validates them) and per-line pose sums become
``dF/dq`` (:func:`pose_grad_row`). The layout (grids, ``geo``, poses, line sums) is described
in :mod:`warp_sdf.kernels`.
"""

from typing import Any

import warp as wp

__all__ = [
    "POSE_GRAD_SIZE",
    "body_point",
    "cell_coord",
    "cell_lerp",
    "cell_scatter",
    "node_world",
    "pose_grad_row",
    "pose_matrix_kernel",
    "pose_row",
    "sample_sdf_kernel",
    "sdf_sample",
    "sdf_scatter",
    "store_pose_grad",
    "world_cell",
]

POSE_GRAD_SIZE = 12  # G (3) + M (9)


# ----------------------------------------------------------------------------- cells and sampling
@wp.func
def cell_coord(p: Any, lo: Any, h: Any, n: int):
    """Clamp p into [lo, lo + h (n-1)]; return (clamped, cell index, fraction, inside)."""
    hi = lo + h * type(p)(n - 1)
    c = wp.clamp(p, lo, hi)
    inside = type(p)(1.0)
    if p < lo or p > hi:
        inside = type(p)(0.0)
    u = (c - lo) / h
    i0 = int(wp.floor(u))
    i0 = wp.clamp(i0, 0, n - 2)
    return c, i0, u - type(p)(i0), inside


@wp.func
def cell_lerp(phi: wp.array2d(dtype=Any), row: int, base: int, f0: Any, f1: Any, f2: Any, dims: wp.vec3i, h: Any):
    """Bilinear (``dims[0] == 1``) / trilinear interpolation of phi[row] in the cell whose
    lowest node is ``base``, at fractions f: (value, and its gradient per unit length along
    the three axes, ``h`` the spacing; 0 along the degenerate axis 0 in 2D)."""
    zero = f0 * type(f0)(0.0)
    one = type(f0)(1.0)
    n2 = dims[2]
    s0 = dims[1] * n2
    val = zero
    g0 = zero
    g1 = zero
    g2 = zero
    if dims[0] == 1:
        v00 = phi[row, base]
        v01 = phi[row, base + 1]
        v10 = phi[row, base + n2]
        v11 = phi[row, base + n2 + 1]
        a0 = v00 + f2 * (v01 - v00)
        a1 = v10 + f2 * (v11 - v10)
        val = a0 + f1 * (a1 - a0)
        g1 = (a1 - a0) / h[1]
        g2 = ((one - f1) * (v01 - v00) + f1 * (v11 - v10)) / h[2]
    else:
        v000 = phi[row, base]
        v001 = phi[row, base + 1]
        v010 = phi[row, base + n2]
        v011 = phi[row, base + n2 + 1]
        v100 = phi[row, base + s0]
        v101 = phi[row, base + s0 + 1]
        v110 = phi[row, base + s0 + n2]
        v111 = phi[row, base + s0 + n2 + 1]
        # along axis 2
        a00 = v000 + f2 * (v001 - v000)
        a01 = v010 + f2 * (v011 - v010)
        a10 = v100 + f2 * (v101 - v100)
        a11 = v110 + f2 * (v111 - v110)
        # along axis 1
        b0 = a00 + f1 * (a01 - a00)
        b1 = a10 + f1 * (a11 - a10)
        val = b0 + f0 * (b1 - b0)
        g0 = (b1 - b0) / h[0]
        g1 = ((one - f0) * (a01 - a00) + f0 * (a11 - a10)) / h[1]
        g2 = ((one - f0) * ((one - f1) * (v001 - v000) + f1 * (v011 - v010))
              + f0 * ((one - f1) * (v101 - v100) + f1 * (v111 - v110))) / h[2]
    return val, g0, g1, g2


@wp.func
def cell_scatter(grad_phi: wp.array2d(dtype=Any), row: int, base: int, f0: Any, f1: Any, f2: Any, dims: wp.vec3i,
                 w: Any):
    """Add w times :func:`cell_lerp`'s interpolation weights to grad_phi[row] (atomic: rows may
    be shared by several batch items)."""
    one = type(f0)(1.0)
    n2 = dims[2]
    s0 = dims[1] * n2
    if dims[0] == 1:
        wp.atomic_add(grad_phi, row, base, w * (one - f1) * (one - f2))
        wp.atomic_add(grad_phi, row, base + 1, w * (one - f1) * f2)
        wp.atomic_add(grad_phi, row, base + n2, w * f1 * (one - f2))
        wp.atomic_add(grad_phi, row, base + n2 + 1, w * f1 * f2)
    else:
        w0 = w * (one - f0)
        w1 = w * f0
        wp.atomic_add(grad_phi, row, base, w0 * (one - f1) * (one - f2))
        wp.atomic_add(grad_phi, row, base + 1, w0 * (one - f1) * f2)
        wp.atomic_add(grad_phi, row, base + n2, w0 * f1 * (one - f2))
        wp.atomic_add(grad_phi, row, base + n2 + 1, w0 * f1 * f2)
        wp.atomic_add(grad_phi, row, base + s0, w1 * (one - f1) * (one - f2))
        wp.atomic_add(grad_phi, row, base + s0 + 1, w1 * (one - f1) * f2)
        wp.atomic_add(grad_phi, row, base + s0 + n2, w1 * f1 * (one - f2))
        wp.atomic_add(grad_phi, row, base + s0 + n2 + 1, w1 * f1 * f2)


@wp.func
def world_cell(p0: Any, p1: Any, p2: Any, geo: wp.array(dtype=Any), dims: wp.vec3i):
    """Body point p (world units) in the grid: (clamp(p), lowest node of its cell, fractions,
    inside flags per axis); axis 0 of a 2D grid is fixed at lo0."""
    zero = type(p0)(0.0)
    c1, j, f1, in1 = cell_coord(p1, geo[1], geo[4], dims[1])
    c2, k, f2, in2 = cell_coord(p2, geo[2], geo[5], dims[2])
    c0 = geo[0]
    i = int(0)
    f0 = zero
    in0 = zero
    if dims[0] != 1:
        cc0, ii, ff0, ii0 = cell_coord(p0, geo[0], geo[3], dims[0])
        c0 = cc0
        i = ii
        f0 = ff0
        in0 = ii0
    return wp.vector(c0, c1, c2), (i * dims[1] + j) * dims[2] + k, wp.vector(f0, f1, f2), wp.vector(in0, in1, in2)


@wp.func
def sdf_sample(
    phi: wp.array2d(dtype=Any), row: int, p0: Any, p1: Any, p2: Any, geo: wp.array(dtype=Any), dims: wp.vec3i
):
    """Value and gradient (body frame) of the extended, interpolated SDF at p."""
    c, base, f, inside = world_cell(p0, p1, p2, geo, dims)
    val, g0, g1, g2 = cell_lerp(phi, row, base, f[0], f[1], f[2], dims, wp.vector(geo[3], geo[4], geo[5]))
    g0 = inside[0] * g0
    g1 = inside[1] * g1
    g2 = inside[2] * g2
    d0 = p0 - c[0]
    d1 = p1 - c[1]
    d2 = p2 - c[2]
    dn = wp.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    if dn > type(p0)(0.0):
        val = val + dn
        g0 = g0 + d0 / dn
        g1 = g1 + d1 / dn
        g2 = g2 + d2 / dn
    return val, g0, g1, g2


@wp.func
def sdf_scatter(
    grad_phi: wp.array2d(dtype=Any),
    row: int,
    p0: Any,
    p1: Any,
    p2: Any,
    geo: wp.array(dtype=Any),
    dims: wp.vec3i,
    w: Any,
):
    """Add w * d(sample)/d(phi[node]) to grad_phi (the interpolation weights at clamp(p))."""
    c, base, f, inside = world_cell(p0, p1, p2, geo, dims)
    cell_scatter(grad_phi, row, base, f[0], f[1], f[2], dims, w)


@wp.func
def body_point(pose: wp.array2d(dtype=Any), b: int, x0: Any, x1: Any, x2: Any):
    """p = R^T (x - r) for pose row b."""
    y0 = x0 - pose[b, 9]
    y1 = x1 - pose[b, 10]
    y2 = x2 - pose[b, 11]
    p0 = pose[b, 0] * y0 + pose[b, 3] * y1 + pose[b, 6] * y2
    p1 = pose[b, 1] * y0 + pose[b, 4] * y1 + pose[b, 7] * y2
    p2 = pose[b, 2] * y0 + pose[b, 5] * y1 + pose[b, 8] * y2
    return p0, p1, p2


@wp.func
def store_pose_grad(partial: wp.array3d(dtype=Any), b: int, line: int, offset: int, G: Any, M: Any):
    """Write a line's pose sums G (3) and M (3x3, row-major) into partial[b, line, offset:offset+12]."""
    for r in range(3):
        partial[b, line, offset + r] = G[r]
        for c in range(3):
            partial[b, line, offset + 3 + 3 * r + c] = M[r, c]


@wp.func
def node_world(geo: wp.array(dtype=Any), i: int, j: int, k: int):
    return geo[0] + geo[3] * type(geo[0])(i), geo[1] + geo[4] * type(geo[0])(j), geo[2] + geo[5] * type(geo[0])(k)



@wp.kernel(enable_backward=False)
def sample_sdf_kernel(
    phi: wp.array2d(dtype=Any),
    phi_idx: wp.array(dtype=wp.int32),
    points: wp.array3d(dtype=Any),
    geo: wp.array(dtype=Any),
    dims: wp.vec3i,
    out: wp.array3d(dtype=Any),
):
    """out[b, m] = (value, g0, g1, g2) of SDF row phi_idx[b] at body point points[b, m]."""
    b, m = wp.tid()
    v, g0, g1, g2 = sdf_sample(phi, phi_idx[b], points[b, m, 0], points[b, m, 1], points[b, m, 2], geo, dims)
    out[b, m, 0] = v
    out[b, m, 1] = g0
    out[b, m, 2] = g1
    out[b, m, 3] = g2



# ----------------------------------------------------------------------------- poses
@wp.func
def pose_row(q: wp.array2d(dtype=Any), b: int, se3: int, out: wp.array2d(dtype=Any), flags: wp.array(dtype=wp.int32), slot: int):
    """Pose q[b] (3 | 7) -> out[b] = [R (9), r (3)]; sets validation bits in flags[slot] (and
    writes the identity for a bad pose)."""
    bad = int(0)
    for m in range(q.shape[1]):
        v = q[b, m]
        if not wp.isfinite(v):
            bad = bad | 1
    if se3 != 0:
        if q[b, 3] * q[b, 3] + q[b, 4] * q[b, 4] + q[b, 5] * q[b, 5] + q[b, 6] * q[b, 6] < type(q[b, 0])(1.0e-24):
            bad = bad | 2
    if bad != 0:
        wp.atomic_or(flags, slot, bad)
    zero = type(q[b, 0])(0.0)
    one = type(q[b, 0])(1.0)
    two = type(q[b, 0])(2.0)
    if se3 == 0:
        c = wp.cos(q[b, 2])
        s = wp.sin(q[b, 2])
        out[b, 0] = one
        out[b, 1] = zero
        out[b, 2] = zero
        out[b, 3] = zero
        out[b, 4] = c
        out[b, 5] = -s
        out[b, 6] = zero
        out[b, 7] = s
        out[b, 8] = c
        out[b, 9] = zero
        out[b, 10] = q[b, 0]
        out[b, 11] = q[b, 1]
    else:
        n = wp.sqrt(q[b, 3] * q[b, 3] + q[b, 4] * q[b, 4] + q[b, 5] * q[b, 5] + q[b, 6] * q[b, 6])
        x = q[b, 3] / n
        y = q[b, 4] / n
        z = q[b, 5] / n
        w = q[b, 6] / n
        out[b, 0] = one - two * (y * y + z * z)
        out[b, 1] = two * (x * y - z * w)
        out[b, 2] = two * (x * z + y * w)
        out[b, 3] = two * (x * y + z * w)
        out[b, 4] = one - two * (x * x + z * z)
        out[b, 5] = two * (y * z - x * w)
        out[b, 6] = two * (x * z - y * w)
        out[b, 7] = two * (y * z + x * w)
        out[b, 8] = one - two * (x * x + y * y)
        out[b, 9] = q[b, 0]
        out[b, 10] = q[b, 1]
        out[b, 11] = q[b, 2]
    if bad != 0:
        # the caller raises once it reads the flags, maybe after later launches have read
        # this row: an identity row keeps those launches' indices in bounds
        for m in range(12):
            out[b, m] = zero
        out[b, 0] = one
        out[b, 4] = one
        out[b, 8] = one


@wp.kernel(enable_backward=False)
def pose_matrix_kernel(
    q1: wp.array2d(dtype=Any),
    q2: wp.array2d(dtype=Any),
    se3: int,
    out1: wp.array2d(dtype=Any),
    out2: wp.array2d(dtype=Any),
    flags: wp.array(dtype=wp.int32),
):
    """Poses q1, q2 (B, 3 | 7) -> world_T_body rows [R (9), r (3)] in the internal 3D layout.

    Launch dim (operands, B): row 0 converts q1 into out1, row 1 (if launched) q2
    into out2, so both operands of a pair cost one launch. SE(2) [x, y, theta]
    rotates about the degenerate axis 0 and translates by (0, x, y); SE(3)
    [x, y, z, qx, qy, qz, qw] normalises the quaternion. The same pass validates:
    flags[operand] gets bit 1 for a NaN / infinite entry, bit 2 for a zero
    quaternion (read by the caller with one sync for all poses).
    """
    which, b = wp.tid()
    if which == 0:
        pose_row(q1, b, se3, out1, flags, 0)
    else:
        pose_row(q2, b, se3, out2, flags, 1)


@wp.func
def pose_grad_row(
    q: wp.array2d(dtype=Any), pose: wp.array2d(dtype=Any), b: int, G: Any, M: Any, se3: int, scale: Any,
    dq: wp.array2d(dtype=Any),
):
    """dq[b] = scale * dF/dq from the line sums G = sum c g (3) and M = sum c x g^T (3x3).

    dF/dR = M - r G^T and dF/dr = -R G, then the chain rule through the
    parameterisation: dR/dtheta for SE(2); for SE(3) dR/dQ of the unit
    quaternion and the projection (I - Q Q^T) / |u| of its normalisation.
    """
    G0 = G[0]
    G1 = G[1]
    G2 = G[2]
    r0 = pose[b, 9]
    r1 = pose[b, 10]
    r2 = pose[b, 11]
    # dR[j][i] = M[j][i] - r_j G_i
    d00 = M[0, 0] - r0 * G0
    d01 = M[0, 1] - r0 * G1
    d02 = M[0, 2] - r0 * G2
    d10 = M[1, 0] - r1 * G0
    d11 = M[1, 1] - r1 * G1
    d12 = M[1, 2] - r1 * G2
    d20 = M[2, 0] - r2 * G0
    d21 = M[2, 1] - r2 * G1
    d22 = M[2, 2] - r2 * G2
    # dr_j = -sum_i R[j][i] G_i
    e0 = -(pose[b, 0] * G0 + pose[b, 1] * G1 + pose[b, 2] * G2)
    e1 = -(pose[b, 3] * G0 + pose[b, 4] * G1 + pose[b, 5] * G2)
    e2 = -(pose[b, 6] * G0 + pose[b, 7] * G1 + pose[b, 8] * G2)
    if se3 == 0:
        c = pose[b, 4]
        s = pose[b, 7]
        dq[b, 0] = scale * e1
        dq[b, 1] = scale * e2
        dq[b, 2] = scale * (-s * d11 - c * d12 + c * d21 - s * d22)
    else:
        two = type(G0)(2.0)
        n = wp.sqrt(q[b, 3] * q[b, 3] + q[b, 4] * q[b, 4] + q[b, 5] * q[b, 5] + q[b, 6] * q[b, 6])
        x = q[b, 3] / n
        y = q[b, 4] / n
        z = q[b, 5] / n
        w = q[b, 6] / n
        gx = two * (y * d01 + z * d02 + y * d10 - two * x * d11 - w * d12 + z * d20 + w * d21 - two * x * d22)
        gy = two * (-two * y * d00 + x * d01 + w * d02 + x * d10 + z * d12 - w * d20 + z * d21 - two * y * d22)
        gz = two * (-two * z * d00 - w * d01 + x * d02 + w * d10 - two * z * d11 + y * d12 + x * d20 + y * d21)
        gw = two * (-z * d01 + y * d02 + z * d10 - x * d12 - y * d20 + x * d21)
        proj = x * gx + y * gy + z * gz + w * gw
        dq[b, 0] = scale * e0
        dq[b, 1] = scale * e1
        dq[b, 2] = scale * e2
        dq[b, 3] = scale * (gx - x * proj) / n
        dq[b, 4] = scale * (gy - y * proj) / n
        dq[b, 5] = scale * (gz - z * proj) / n
        dq[b, 6] = scale * (gw - w * proj) / n

