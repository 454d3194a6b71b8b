"""The transform kernels: an SDF resampled under a rigid pose, forward and adjoint.

Two forward kernels compute the same values. :func:`transform_sdf_kernel` is the readable
one (float32 and float64, scalar loads); :func:`transform_quads_kernel` is the fast one for
large float32 batches, reading precomputed corner quads (:func:`make_quads_kernel`) with one
16-byte load per cell slab, bit-identical to the scalar kernel on the CPU. Both give each
thread a run of output nodes (:func:`run_start`, :func:`run_setup`); the host helpers
:func:`transform_threads`, :func:`transform_rcp` and :func:`quad_count` size their launch.
:func:`transform_sdf_backward_kernel` is the adjoint of both. The kernel is frozen: its
performance target is met (docs/benchmarks.md).
"""

from typing import Any

import warp as wp

from warp_sdf.kernels.sampling import cell_lerp, cell_scatter, node_world, store_pose_grad

__all__ = [
    "make_quads_kernel",
    "quad_count",
    "transform_quads_kernel",
    "transform_rcp",
    "transform_sdf_backward_kernel",
    "transform_sdf_kernel",
    "transform_threads",
]


# ----------------------------------------------------------------------------- runs of output nodes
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
    rather than a row of 8: its 16-byte gathers touch fewer cache lines under a rotation.
    A thread walks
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
        # geo[6 + 3a + c] = h_c / h_a and geo[15 + a] = 1 / h_a (_warp.geo_array): no divisions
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



# ----------------------------------------------------------------------------- scalar kernel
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


def transform_threads(dims, run: int) -> int:
    """Threads per item of the transform kernels on internal grid dims (n0, n1, n2), at ``run``
    output nodes per thread."""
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
    of than node order's lines of 8 quads along axis 2."""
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
    array must be contiguous and 16-byte aligned (``transform_launch`` checks)."""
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
    """out[b, n] = v for an array with contiguous rows (``transform_launch`` checks): no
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


# its own Warp module: launched at TRANSFORM_BLOCK threads per block (warp_sdf._transform),
# which Warp builds as a separate copy of the module, so the rest of this module is not
# built twice. No grid-stride loop (one thread per launch index, which transform_launch
# keeps under 2^31): its 64-bit index and loop cost ptxas 16 registers per thread, and
# fewer registers keep more blocks per SM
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
    # set inside the 3D branch they raise ptxas's register count by half (fewer blocks per SM)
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

    Walks its line along axis 2 in cell units (:func:`cell_run`), so each node's cell,
    fractions and clamped-off parts are found once and serve both adjoints: it scatters grad_out into grad_phi through the interpolation weights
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

