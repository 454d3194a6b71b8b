"""Warp kernels of the SDF core: sampling, rigid-transform resampling, fused functionals.

Pure Warp, no torch. Every kernel here is generic over the scalar type
(float32 / float64: Warp instantiates one overload per dtype on first launch)
and written with hand-derived adjoints, so all kernels are
``enable_backward=False``; the autograd wiring lives in ``warp_sdf/ops.py``.

Internal geometry (one layout for 2D and 3D):

* Grids are 3D with node counts ``dims = (n0, n1, n2)``; a 2D grid ``(nx, ny)``
  is stored as ``(1, nx, ny)``: its world point ``(x, y)`` is ``(0, x, y)`` and
  axis 0 is degenerate (bilinear interpolation in axes 1, 2).
* ``geo = [lo0, lo1, lo2, h0, h1, h2, ...]``: lower corner and node spacing, then the
  spacing ratios ``h_c / h_a`` (9, row-major in (a, c)) and ``1 / h_a`` (3) that
  :func:`cell_run` uses instead of dividing.
* A node ``(i, j, k)`` has flat index ``(i * n1 + j) * n2 + k``.
* An SDF batch is a 2D array ``phi[row, node]``; ``phi_idx[b]`` maps a batch
  item to its row, so broadcasting one SDF against many poses copies nothing.
* A pose is 12 numbers ``[R (3x3 row-major), r (3)]``, the rotation and
  translation of ``world_T_body``; a world point x samples the body SDF at
  ``p = R^T (x - r)``.
* Out-of-grid extension: ``phi(p) = interp(clamp(p)) + |p - clamp(p)|``.

Pose gradients are accumulated per *line* (fixed ``i, j``, all ``k`` in a box),
written to a partial buffer ``(B, L, ...)`` and summed by the caller, so the
reduction needs no atomics and is deterministic. For a per-point weight
``c = dF/dphi(p)`` and body-frame SDF gradient ``g = grad phi(p)``, the line
accumulates ``G = sum c g`` (3) and ``M = sum c x g^T`` (9, row-major); then
``dF/dR = M - r G^T`` and ``dF/dr = -R G``.
"""

from typing import Any

import warp as wp

__all__ = [
    "RUN_LENGTH",
    "quad_count",
    "transform_sdf_kernel",
    "transform_threads",
    "transform_rcp",
    "make_quads_kernel",
    "transform_quads_kernel",
    "transform_sdf_backward_kernel",
    "integrate_pair_kernel",
    "integrate_pair_backward_kernel",
    "min_pair_kernel",
    "sample_sdf_kernel",
    "mesh_sdf_kernel",
    "pose_matrix_kernel",
    "box_kernel",
    "sum_lines_kernel",
    "min_bound_kernel",
    "min_node_kernel",
    "MODE_COLLISION",
    "MODE_GOAL",
    "MODE_CONTACT",
    "POSE_GRAD_SIZE",
]

MODE_COLLISION = wp.constant(0)
MODE_GOAL = wp.constant(1)
MODE_CONTACT = wp.constant(2)
POSE_GRAD_SIZE = 12  # G (3) + M (9)


@wp.func
def sigmoid(z: Any):
    # branch form: exp never overflows, so adjoints stay finite for large |z|
    one = type(z)(1.0)
    if z >= type(z)(0.0):
        return one / (one + wp.exp(-z))
    e = wp.exp(z)
    return e / (one + e)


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


RUN_LENGTH = 8  # output nodes per thread of the transform kernels (a run along one axis)


@wp.func
def div_rcp(a: int, d: int, rd: wp.float64):
    """(a // d, a % d) for 0 <= a < 2^31 and d >= 1, given rd = 1 / d in float64 (from the host,
    :func:`transform_rcp`): a multiply and one correction, instead of an integer division (on
    CUDA a division by a value not known at compile time is a ~25-instruction routine, and a
    transform thread's setup needed three). Exact: the product is within a relative 2^-52 of
    a / d, while a / d, unless it is an integer, lies a relative 1 / a > 2^-31 above the
    integer below it and as far under the one above, so truncating gives floor(a / d); when d
    divides a, the product may fall just under and truncate one low (d = 49, a = 49), and
    then the remainder is d."""
    q = int(wp.float64(a) * rd)
    r = a - q * d
    if r >= d:
        q += 1
        r -= d
    return q, r


@wp.func
def run_start(t: int, dims: wp.vec3i, run: int, rcp: wp.vec3d):
    """First output node (i, j, k) of thread t's run, and the run's length (0: nothing to do).

    Threads come in tiles of 64 that cover 8 x 8 nodes in axes (1, 2) (a warp: 4 x 8), so
    that a warp's gathers land in a compact, rotated patch of phi while its stores stay in
    whole 32-byte sectors. Inside a tile each quarter-warp (8 threads) covers a 2 x 4 block
    rather than a row of 8: its 16-byte gathers touch fewer cache lines under a rotation
    (H100, 3D 64^3 batch 64, with bricked quads: 0.094 against 0.096 ms). A thread walks
    ``run`` nodes: along axis 0 in steps of 1 on a 3D grid; along axis 1 in steps of 8 on a
    2D grid (its tile then covers 8 runs x 8 nodes). See :func:`transform_threads`; ``rcp``
    is :func:`transform_rcp`'s (the divisions go through :func:`div_rcp`)."""
    n0 = dims[0]
    n1 = dims[1]
    n2 = dims[2]
    r = t & 63
    tl = t >> 6
    qw = r >> 3  # quarter-warp 0..7 of the tile: a 2 x 4 block
    rj = 2 * (qw >> 1) + ((r >> 2) & 1)
    rk = 4 * (qw & 1) + (r & 3)
    nt2 = (n2 + 7) >> 3
    rest, tk = div_rcp(tl, nt2, rcp[1])
    k = tk * 8 + rk
    i = int(0)
    j = int(0)
    count = int(0)
    if n0 == 1:
        j = rest * 8 * run + rj
        if j < n1:
            count = wp.min(((n1 - 1 - j) >> 3) + 1, run)
    else:
        nt1 = (n1 + 7) >> 3
        ti, tj = div_rcp(rest, nt1, rcp[2])
        j = tj * 8 + rj
        i = ti * run
        if j < n1:
            count = wp.min(n0 - i, run)
    if k >= n2:
        count = 0
    return i, j, k, count


@wp.func
def cell_run(pose: wp.array2d(dtype=Any), b: int, geo: wp.array(dtype=Any), i: int, j: int, k: int, step: int,
             axis: int):
    """Node (i, j, k)'s body point in cell units, ``u = (R^T (x - r) - lo) / h``, and its change per
    run step (``step`` nodes along ``axis``, 0, 1 or 2). Written as ``u = A idx + c`` with
    ``A[a, c] = R[c, a] h_c / h_a``, so the identity pose gives the node indices exactly."""
    y0 = geo[0] - pose[b, 9]
    y1 = geo[1] - pose[b, 10]
    y2 = geo[2] - pose[b, 11]
    fi = type(y0)(i)
    fj = type(y0)(j)
    fk = type(y0)(k)
    fs = type(y0)(step)
    u = wp.vector(y0, y0, y0)
    d = wp.vector(y0, y0, y0)
    for a in range(3):
        # geo[6 + 3a + c] = h_c / h_a and geo[15 + a] = 1 / h_a (ops' geo_array): no divisions
        A0 = pose[b, a] * geo[6 + 3 * a]
        A1 = pose[b, 3 + a] * geo[7 + 3 * a]
        A2 = pose[b, 6 + a] * geo[8 + 3 * a]
        c = (pose[b, a] * y0 + pose[b, 3 + a] * y1 + pose[b, 6 + a] * y2 - geo[a]) * geo[15 + a]
        u[a] = A0 * fi + A1 * fj + A2 * fk + c
        da = A0
        if axis == 1:
            da = A1
        elif axis == 2:
            da = A2
        d[a] = da * fs
    return u, d


@wp.func
def cell_axis(u: Any, n: int):
    """u (cell units) clamped into the grid: (cell index in [0, n - 2], fraction, u - clamp(u))."""
    cu = wp.clamp(u, type(u)(0.0), type(u)(n - 1))
    c = wp.min(int(cu), n - 2)
    return c, cu - type(u)(c), u - cu


@wp.func
def outside_distance(v: Any, e0: Any, e1: Any, e2: Any, h: Any):
    """v + |p - clamp(p)| from the clamped-off parts e (cell units) and the spacing h (a
    3-vector, read from ``geo`` once per thread: the compiler can't hoist array loads past
    the output stores): the out-of-grid extension."""
    w0 = e0 * h[0]
    w1 = e1 * h[1]
    w2 = e2 * h[2]
    ee = w0 * w0 + w1 * w1 + w2 * w2
    if ee > type(v)(0.0):
        return v + wp.sqrt(ee)
    return v


@wp.func
def run_setup(tg: int, per_item: int, rcp: wp.vec3d, dims: wp.vec3i, run: int, pose: wp.array2d(dtype=Any),
              geo: wp.array(dtype=Any)):
    """Thread ``tg`` of a forward transform launch: (item b, run length (0: nothing to do),
    first output node n, node step, the run's start and step in cell units (:func:`cell_run`))."""
    b, t = div_rcp(tg, per_item, rcp[0])
    i, j, k, count = run_start(t, dims, run, rcp)
    n1 = dims[1]
    n2 = dims[2]
    axis = int(0)
    step = int(1)
    nstep = n1 * n2
    if dims[0] == 1:
        axis = 1
        step = 8
        nstep = 8 * n2
    u, d = cell_run(pose, b, geo, i, j, k, step, axis)
    return b, count, (i * n1 + j) * n2 + k, nstep, u, d


@wp.func
def run_cell(u: Any, d: Any, s: int, dims: wp.vec3i):
    """Step ``s`` of a run (start u, step d, cell units): (lowest node of its cell, fractions,
    clamped-off parts; both 0 along axis 0 of a 2D grid), see :func:`cell_axis`."""
    fs = type(u[0])(s)
    zero = u[0] * type(u[0])(0.0)
    c1, f1, e1 = cell_axis(u[1] + fs * d[1], dims[1])
    c2, f2, e2 = cell_axis(u[2] + fs * d[2], dims[2])
    c0 = int(0)
    f0 = zero
    e0 = zero
    if dims[0] != 1:
        cc0, ff0, ee0 = cell_axis(u[0] + fs * d[0], dims[0])
        c0 = cc0
        f0 = ff0
        e0 = ee0
    return (c0 * dims[1] + c1) * dims[2] + c2, wp.vector(f0, f1, f2), wp.vector(e0, e1, e2)


# ----------------------------------------------------------------------------- transform
@wp.kernel(enable_backward=False)
def transform_sdf_kernel(
    phi: wp.array2d(dtype=Any),
    phi_idx: wp.array(dtype=wp.int32),
    pose: wp.array2d(dtype=Any),
    geo: wp.array(dtype=Any),
    dims: wp.vec3i,
    run: int,
    per_item: int,
    rcp: wp.vec3d,
    out: wp.array2d(dtype=Any),
):
    """out[b, n] = phi_{phi_idx[b]}(R_b^T (x_n - r_b)), with the out-of-grid extension.

    One thread per run of ``run`` output nodes (:func:`run_start`): the pose is turned
    into cell units once per thread (:func:`cell_run`), and each node then costs three
    multiply-adds to place, the clamp, eight loads (four in 2D) and the interpolation.
    1D launch of ``B * per_item`` threads (:func:`transform_threads`), so finding a
    thread's item and node takes 32-bit arithmetic and float64 reciprocals (:func:`div_rcp`)
    only, no integer division."""
    b, count, n, nstep, u, d = run_setup(wp.tid(), per_item, rcp, dims, run, pose, geo)
    h = wp.vector(geo[3], geo[4], geo[5])
    row = phi_idx[b]
    for s in range(count):
        base, f, e = run_cell(u, d, s, dims)
        val, g0, g1, g2 = cell_lerp(phi, row, base, f[0], f[1], f[2], dims, h)
        out[b, n + s * nstep] = outside_distance(val, e[0], e[1], e[2], h)


def _tiles(dims):
    """8 x 8 thread tiles along axes 1 and 2 of internal grid dims (:func:`run_start`)."""
    return -(-int(dims[1]) // 8), -(-int(dims[2]) // 8)


def transform_threads(dims, run: int = RUN_LENGTH) -> int:
    """Threads per item of the transform kernels on internal grid dims (n0, n1, n2)."""
    n0, n1 = int(dims[0]), int(dims[1])
    nt1, nt2 = _tiles(dims)
    if n0 == 1:
        return 64 * nt2 * -(-n1 // (8 * run))
    return 64 * nt2 * nt1 * -(-n0 // run)


def transform_rcp(dims, per_item: int):
    """The reciprocals :func:`run_start` divides by, in float64: (1 / per_item, 1 / tiles
    along axis 2, 1 / tiles along axis 1) (:func:`div_rcp`)."""
    nt1, nt2 = _tiles(dims)
    return (1.0 / per_item, 1.0 / nt2, 1.0 / nt1)


def quad_count(dims) -> int:
    """Corner quads per SDF row on internal grid dims: one per node in 2D; in 3D, bricks of
    2 x 2 x 2 nodes (:func:`brick_index`), each axis padded to even."""
    n0, n1, n2 = (int(d) for d in dims)
    if n0 == 1:
        return n1 * n2
    return 8 * -(-n0 // 2) * -(-n1 // 2) * -(-n2 // 2)


@wp.func
def brick_strides(dims: wp.vec3i):
    """(s0, s1): quads per brick slab (axes 1, 2) and per brick row (axis 2) of a 3D grid."""
    s1 = ((dims[2] + 1) >> 1) << 3
    return ((dims[1] + 1) >> 1) * s1, s1


@wp.func
def brick_index(i: int, j: int, k: int, s0: int, s1: int):
    """Where node (i, j, k)'s quad lies in a 3D row: brick ``(i/2, j/2, k/2)`` (row-major over
    bricks, strides from :func:`brick_strides`), then ``(i%2, j%2, k%2)`` inside it; written
    with ``a % 2 = a - 2 (a / 2)``, one shift and one multiply-add per axis. A brick is 8
    quads, 128 bytes: one cache line, which a rotated gather of a warp then touches fewer
    of than node order's lines of 8 quads along axis 2 (H100, 3D 64^3 batch 64: 0.094
    against 0.104 ms)."""
    return (i >> 1) * (s0 - 8) + i * 4 + (j >> 1) * (s1 - 4) + j * 2 + (k >> 1) * 6 + k


@wp.func
def brick_slab(i: int, s0: int):
    """Offset from node (i, j, k)'s quad to node (i + 1, j, k)'s (:func:`brick_index`)."""
    return 4 + (i & 1) * (s0 - 8)


@wp.kernel(enable_backward=False)
def make_quads_kernel(phi: wp.array2d(dtype=wp.float32), dims: wp.vec3i, quads: wp.array2d(dtype=wp.vec4)):
    """The corner quad of node n, (phi[n], phi[n + (0,0,1)], phi[n + (0,1,0)], phi[n + (0,1,1)]):
    the four corners in axes 1, 2 of the cell at n (clamped at the far faces, which no cell
    reads), at n in 2D and at :func:`brick_index` in 3D (the bricks' padding is never
    read). One thread per (row, node). float32 only (a vec4 is 16 bytes: one load)."""
    row, n = wp.tid()
    n1 = dims[1]
    n2 = dims[2]
    k = n % n2
    j = (n // n2) % n1
    i = n // (n1 * n2)
    k1 = wp.min(k + 1, n2 - 1)
    j1 = wp.min(j + 1, n1 - 1)
    at = n
    if dims[0] != 1:
        s0, s1 = brick_strides(dims)
        at = brick_index(i, j, k, s0, s1)
    quads[row, at] = wp.vec4(
        phi[row, n], phi[row, (i * n1 + j) * n2 + k1], phi[row, (i * n1 + j1) * n2 + k], phi[row, (i * n1 + j1) * n2 + k1]
    )


_LOAD_QUAD = """
    // the row's start in 64 bits (found once per thread: row and count are loop-invariant),
    // then a 32-bit node offset, one wide multiply-add per load
    const float* r = reinterpret_cast<const float*>(q.data) + 4 * static_cast<size_t>(row) * static_cast<size_t>(count);
#if defined(__CUDA_ARCH__)
    const float4 v = __ldg(reinterpret_cast<const float4*>(r) + node);
    return wp::vec_t<4, float>(v.x, v.y, v.z, v.w);
#else
    const float* p = r + 4 * static_cast<long long>(node);
    return wp::vec_t<4, float>(p[0], p[1], p[2], p[3]);
#endif
"""


@wp.func_native(_LOAD_QUAD)
def load_quad(q: wp.array(dtype=wp.float32), row: int, count: int, node: int) -> wp.vec4:
    """Quad ``node`` of SDF row ``row`` (``count`` nodes per row) from a flat float32 array of
    quads, as one 16-byte load (``float4`` through the read-only cache on CUDA); the offset is
    computed in 64 bits, since ``rows * nodes * 4`` may pass 2^31. A ``wp.vec4`` element read
    would compile to four 4-byte loads, since Warp aligns vectors to their scalar only; the
    array must be contiguous and 16-byte aligned (``ops.transform_launch`` checks)."""
    ...


# float32 cell lookup without type conversions, for the quad kernel: on CUDA a float <-> int
# conversion issues at 16 per clock per SM, an eighth of the float32 rate, and the plain
# lookup (cell_axis) needs two per axis per node. For 0 <= x < 2^23, adding 2^23 rounding
# down gives 2^23 + floor(x) exactly; its bits are 0x4B000000 + floor(x). On the CPU:
# floorf. Both are exact, so the results are bit-identical to cell_axis.
_FLOOR_F32 = """
#if defined(__CUDA_ARCH__)
    return __fadd_rd(x, 8388608.0f) - 8388608.0f;
#else
    return wp::floor(x);
#endif
"""
_FLOOR_I32 = """
#if defined(__CUDA_ARCH__)
    return __float_as_int(__fadd_rd(x, 8388608.0f)) - 0x4B000000;
#else
    return static_cast<int>(wp::floor(x));
#endif
"""
_STORE_F32 = """
    reinterpret_cast<float*>(reinterpret_cast<char*>(out.data) + static_cast<size_t>(b) * out.strides[0])[n] = v;
"""


@wp.func_native(_FLOOR_F32)
def floor_f32(x: wp.float32) -> wp.float32:
    """floor(x) for 0 <= x < 2^23, without a conversion instruction on CUDA (an exact
    round-down add of 2^23)."""
    ...


@wp.func_native(_FLOOR_I32)
def floor_i32(x: wp.float32) -> int:
    """int(floor(x)) for 0 <= x < 2^23, without a conversion instruction on CUDA (the bits of
    the round-down sum x + 2^23)."""
    ...


@wp.func_native(_STORE_F32)
def store_f32(out: wp.array2d(dtype=wp.float32), b: int, n: int, v: wp.float32):
    """out[b, n] = v for an array with contiguous rows (``ops.transform_launch`` checks): no
    negative-index wrap, and the row's address is found once per thread."""
    ...


@wp.func
def quad_axis(u: wp.float32, top: wp.float32, last: int, lastf: wp.float32):
    """:func:`cell_axis` for float32 without conversions: (cell index, fraction, u - clamp(u)),
    ``top = n - 1``, ``last = n - 2`` (also as a float, ``lastf``)."""
    cu = wp.clamp(u, 0.0, top)
    return wp.min(floor_i32(cu), last), cu - wp.min(floor_f32(cu), lastf), u - cu


@wp.func
def quad_axis_inside(u: wp.float32):
    """:func:`quad_axis` for a u inside the grid (:func:`run_inside`): (cell index, fraction)."""
    return floor_i32(u), u - floor_f32(u)


@wp.func
def run_inside(u: Any, d: Any, count: int, dims: wp.vec3i):
    """Whether every node of a run lies inside the grid, at least ``1e-3`` cell from its faces
    (cell units; axis 0 of a 2D grid is not looked at): such a run needs no clamp and no
    out-of-grid extension. A run is a segment, and ``u + s d`` is monotone in s, so its two
    ends decide; the margin covers the loop computing a node an ulp off the ends computed
    here (a fused multiply-add in one place and not in the other)."""
    last = type(u[0])(count - 1)
    lo = type(u[0])(1.0e-3)
    ok = count > 0
    for a in range(3):
        if a > 0 or dims[0] != 1:
            v0 = u[a]
            v1 = u[a] + last * d[a]
            if wp.min(v0, v1) < lo or wp.max(v0, v1) > type(v0)(dims[a] - 1) - lo:
                ok = False
    return ok


@wp.func
def quad_bilerp(q: wp.vec4, f1: wp.float32, f2: wp.float32):
    """Bilinear interpolation of a corner quad (v00, v01, v10, v11) at fractions f1 (axis 1),
    f2 (axis 2), in :func:`cell_lerp`'s order."""
    a0 = q[0] + f2 * (q[1] - q[0])
    a1 = q[2] + f2 * (q[3] - q[2])
    return a0 + f1 * (a1 - a0)


@wp.func
def quads_trilerp(q: wp.vec4, w: wp.vec4, f0: wp.float32, f1: wp.float32, f2: wp.float32):
    """Trilinear interpolation from a cell's corner quads at i (q) and i + 1 (w), in
    :func:`cell_lerp`'s order."""
    b0 = quad_bilerp(q, f1, f2)
    b1 = quad_bilerp(w, f1, f2)
    return b0 + f0 * (b1 - b0)


@wp.func
def quad_lerp3(quads: wp.array(dtype=wp.float32), row: int, nodes: int, base: int, slab: int, f0: wp.float32,
               f1: wp.float32, f2: wp.float32):
    """Trilinear interpolation from the two corner quads (slabs ``base``, ``base + slab``) of a cell."""
    return quads_trilerp(load_quad(quads, row, nodes, base), load_quad(quads, row, nodes, base + slab), f0, f1, f2)


@wp.func
def quad_lerp2(quads: wp.array(dtype=wp.float32), row: int, nodes: int, base: int, f1: wp.float32, f2: wp.float32):
    """Bilinear interpolation from a cell's corner quad."""
    return quad_bilerp(load_quad(quads, row, nodes, base), f1, f2)


# its own Warp module: launched at ops.TRANSFORM_BLOCK threads per block, which Warp builds
# as a separate copy of the module, so the rest of this module is not built twice. No
# grid-stride loop (one thread per launch index, which ops.transform_launch keeps under
# 2^31): its 64-bit index and loop took ptxas to 64 registers per thread, without it 48
# (10 blocks of 128 per SM instead of 8)
@wp.kernel(enable_backward=False, module="unique", grid_stride=False)
def transform_quads_kernel(
    quads: wp.array(dtype=wp.float32),
    phi_idx: wp.array(dtype=wp.int32),
    pose: wp.array2d(dtype=wp.float32),
    geo: wp.array(dtype=wp.float32),
    dims: wp.vec3i,
    run: int,
    per_item: int,
    rcp: wp.vec3d,
    out: wp.array2d(dtype=wp.float32),
):
    """:func:`transform_sdf_kernel` reading corner quads (:func:`make_quads_kernel`, here as one
    flat float32 array ``(R * quad_count * 4,)``, bricked in 3D): one 16-byte load per cell
    slab (2 in 3D, 1 in 2D, :func:`load_quad`) instead of 4 scalar loads each, with the same
    arithmetic in the same order, so the result is bit-identical on the CPU (on CUDA the
    compiler may fuse a multiply-add differently: seen 1 ulp). Same launch and runs.

    Made for throughput, since it carries the large batches: the cell lookup has no type
    conversions (:func:`quad_axis`), a run wholly inside the grid (:func:`run_inside`, most
    runs) skips the clamps and the extension, the run's node offset and its float step
    count are carried from node to node, and the 2D / 3D choice is made once per thread."""
    b, count, n, nstep, u, d = run_setup(wp.tid(), per_item, rcp, dims, run, pose, geo)
    h = wp.vec3(geo[3], geo[4], geo[5])
    row = phi_idx[b]
    n1 = dims[1]
    n2 = dims[2]
    # quads per row (quad_count) and the 3D brick strides, found before the 2D / 3D branch:
    # set inside the 3D branch they took ptxas from 64 to 96 registers per thread (5 blocks
    # of 128 per SM instead of 8; H100, 3D 64^3 batch 64: 0.107 against 0.092 ms)
    s0, s1 = brick_strides(dims)
    nodes = n1 * n2
    if dims[0] != 1:
        nodes = 8 * ((dims[0] + 1) >> 1) * (s0 >> 3)
    top1 = float(n1 - 1)
    top2 = float(n2 - 1)
    fs = float(0.0)
    o = n
    if dims[0] == 1:
        if run_inside(u, d, count, dims):
            for s in range(count):
                c1, f1 = quad_axis_inside(u[1] + fs * d[1])
                c2, f2 = quad_axis_inside(u[2] + fs * d[2])
                store_f32(out, b, o, quad_lerp2(quads, row, nodes, c1 * n2 + c2, f1, f2))
                fs += 1.0
                o += nstep
        else:
            for s in range(count):
                c1, f1, e1 = quad_axis(u[1] + fs * d[1], top1, n1 - 2, top1 - 1.0)
                c2, f2, e2 = quad_axis(u[2] + fs * d[2], top2, n2 - 2, top2 - 1.0)
                val = quad_lerp2(quads, row, nodes, c1 * n2 + c2, f1, f2)
                store_f32(out, b, o, outside_distance(val, 0.0, e1, e2, h))
                fs += 1.0
                o += nstep
    else:
        top0 = float(dims[0] - 1)
        if run_inside(u, d, count, dims):
            for s in range(count):
                c0, f0 = quad_axis_inside(u[0] + fs * d[0])
                c1, f1 = quad_axis_inside(u[1] + fs * d[1])
                c2, f2 = quad_axis_inside(u[2] + fs * d[2])
                val = quad_lerp3(quads, row, nodes, brick_index(c0, c1, c2, s0, s1), brick_slab(c0, s0), f0, f1, f2)
                store_f32(out, b, o, val)
                fs += 1.0
                o += nstep
        else:
            for s in range(count):
                c0, f0, e0 = quad_axis(u[0] + fs * d[0], top0, dims[0] - 2, top0 - 1.0)
                c1, f1, e1 = quad_axis(u[1] + fs * d[1], top1, n1 - 2, top1 - 1.0)
                c2, f2, e2 = quad_axis(u[2] + fs * d[2], top2, n2 - 2, top2 - 1.0)
                val = quad_lerp3(quads, row, nodes, brick_index(c0, c1, c2, s0, s1), brick_slab(c0, s0), f0, f1, f2)
                store_f32(out, b, o, outside_distance(val, e0, e1, e2, h))
                fs += 1.0
                o += nstep


@wp.kernel(enable_backward=False)
def transform_sdf_backward_kernel(
    phi: wp.array2d(dtype=Any),
    phi_idx: wp.array(dtype=wp.int32),
    pose: wp.array2d(dtype=Any),
    geo: wp.array(dtype=Any),
    dims: wp.vec3i,
    grad_out: wp.array2d(dtype=Any),
    want_phi: int,
    want_pose: int,
    grad_phi: wp.array2d(dtype=Any),
    partial: wp.array3d(dtype=Any),
):
    """Adjoint of the transform kernels: one thread per line (i, j) of the output grid.

    Walks the line in cell units as the forward does (:func:`cell_run` along axis 2), so
    each node's cell, fractions and clamped-off parts are found once and serve both
    adjoints: it scatters grad_out into grad_phi through the interpolation weights
    (atomic, rows may be shared by several b) and accumulates the pose-gradient sums G, M
    of this line (body-frame SDF gradient, with the extension's ``(p - clamp p) / |.|``)
    into partial[b, line].
    """
    b, line = wp.tid()
    n1 = dims[1]
    n2 = dims[2]
    i = line // n1
    j = line % n1
    row = phi_idx[b]
    zero = type(geo[0])(0.0)
    G = wp.vector(zero, zero, zero)
    M = wp.outer(G, G)
    u, d = cell_run(pose, b, geo, i, j, 0, 1, 2)
    h = wp.vector(geo[3], geo[4], geo[5])
    x0, x1, x2_0 = node_world(geo, i, j, 0)
    for k in range(n2):
        c = grad_out[b, (i * n1 + j) * n2 + k]
        if c != zero:
            base, f, e = run_cell(u, d, k, dims)
            if want_pose != 0:
                v, g0, g1, g2 = cell_lerp(phi, row, base, f[0], f[1], f[2], dims, h)
                # the interpolant's slope only along axes where p is inside; the extension's outside
                if e[0] != zero:
                    g0 = zero
                if e[1] != zero:
                    g1 = zero
                if e[2] != zero:
                    g2 = zero
                w0 = e[0] * h[0]
                w1 = e[1] * h[1]
                w2 = e[2] * h[2]
                dn = wp.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
                if dn > zero:
                    g0 = g0 + w0 / dn
                    g1 = g1 + w1 / dn
                    g2 = g2 + w2 / dn
                gv = c * wp.vector(g0, g1, g2)
                G += gv
                M += wp.outer(wp.vector(x0, x1, x2_0 + h[2] * type(zero)(k)), gv)
            if want_phi != 0:
                cell_scatter(grad_phi, row, base, f[0], f[1], f[2], dims, c)
    if want_pose != 0:
        store_pose_grad(partial, b, line, 0, G, M)


# ----------------------------------------------------------------------------- point sampling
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


# ----------------------------------------------------------------------------- pair functionals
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
        # An integrand below CULL_EPS is skipped: test the cheap factor first (an unposed
        # operand is one read), then the posed one.
        if posed2 == 0:
            if negligible(mode, 2, phi2[r2, n], skip):
                continue
        v1, a0, a1, a2, p10, p11, p12 = posed_value(phi1, r1, posed1, pose1, b, n, x0, x1, x2, geo, dims)
        if negligible(mode, 1, v1, skip):
            continue
        v2, b0, b1, b2, p20, p21, p22 = posed_value(phi2, r2, posed2, pose2, b, n, x0, x1, x2, geo, dims)
        if posed2 != 0:
            if negligible(mode, 2, v2, skip):
                continue
        f, d1, d2 = integrand(mode, v1, v2, sharpness)
        acc += f
        if want_grad != 0:
            xv = wp.vector(x0, x1, x2)
            if posed1 != 0:
                gv1 = d1 * wp.vector(a0, a1, a2)
                G1 += gv1
                M1 += wp.outer(xv, gv1)
            if posed2 != 0:
                gv2 = d2 * wp.vector(b0, b1, b2)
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
        # An integrand below CULL_EPS is skipped: test the cheap factor first (an unposed
        # operand is one read), then the posed one.
        if posed2 == 0:
            if negligible(mode, 2, phi2[r2, n], skip):
                continue
        v1, a0, a1, a2, p10, p11, p12 = posed_value(phi1, r1, posed1, pose1, b, n, x0, x1, x2, geo, dims)
        if negligible(mode, 1, v1, skip):
            continue
        v2, b0, b1, b2, p20, p21, p22 = posed_value(phi2, r2, posed2, pose2, b, n, x0, x1, x2, geo, dims)
        if posed2 != 0:
            if negligible(mode, 2, v2, skip):
                continue
        f, d1, d2 = integrand(mode, v1, v2, sharpness)
        if want1 != 0:
            if posed1 != 0:
                sdf_scatter(grad_phi1, r1, p10, p11, p12, geo, dims, gv * d1)
            else:
                wp.atomic_add(grad_phi1, r1, n, gv * d1)
        if want2 != 0:
            if posed2 != 0:
                sdf_scatter(grad_phi2, r2, p20, p21, p22, geo, dims, gv * d2)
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


# ----------------------------------------------------------------------------- meshes
@wp.kernel(enable_backward=False)
def mesh_sdf_kernel(mesh: wp.uint64, points: wp.array(dtype=wp.vec3), max_dist: float, out: wp.array(dtype=float)):
    """Signed distance to a mesh: exact closest-point distance, sign from the winding number."""
    tid = wp.tid()
    p = points[tid]
    q = wp.mesh_query_point_sign_winding_number(mesh, p, max_dist, 2.0, 0.5)
    d = max_dist
    if q.result:
        c = wp.mesh_eval_position(mesh, q.face, q.u, q.v)
        d = wp.length(p - c) * q.sign
    out[tid] = d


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


# ----------------------------------------------------------------------------- overloads
#: (kernel key, scalar type) -> the concrete overload, launched directly with array
#: descriptors (skips per-launch type inference).
OVERLOADS = {}


def _declare_overloads():
    """Declare the float32 and float64 overloads of every generic kernel up front.

    Without this, each overload first used adds to the module and changes its
    hash, so the module would compile again for every new combination of
    dtypes met at run time; declared here, it compiles once per device.
    """
    for kernel in (
        transform_sdf_kernel,
        transform_sdf_backward_kernel,
        sample_sdf_kernel,
        integrate_pair_kernel,
        integrate_pair_backward_kernel,
        min_pair_kernel,
        pose_matrix_kernel,
        box_kernel,
        sum_lines_kernel,
        min_bound_kernel,
        min_node_kernel,
    ):
        for scalar in (wp.float32, wp.float64):
            types = {}
            for arg in kernel.adj.args:
                t = arg.type
                if wp.types.is_array(t) and t.dtype is Any:
                    types[arg.label] = wp.array(dtype=scalar, ndim=t.ndim)
                elif t is Any:
                    types[arg.label] = scalar
            OVERLOADS[(kernel.key, scalar)] = wp.overload(kernel, types)


_declare_overloads()
