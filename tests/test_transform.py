"""Tests of ``ws.transform`` (T(q)[phi] on the same grid) against the plain-torch reference.

Every check that makes sense for both is run on the Warp op (``impl="warp"``) and
on the reference (``impl="ref"``), so the reference is validated on its own
against analytic fields rather than trusted.

Tolerances (stated once, used below):

* float64 against the float64 reference: values ``atol=1e-10``, gradients
  w.r.t. phi ``atol=1e-10 * max|grad|``, w.r.t. q ``rtol=1e-8, atol=1e-8 * max|grad|``;
* float32 against the float64 reference on the same (float32-rounded) inputs:
  values ``atol=2e-6`` (phi is O(0.5) m), gradients w.r.t. phi ``atol=3e-5 *
  max|grad|`` (a node's gradient sums up to thousands of weights; torch's own
  float32 grid_sample is off by as much),
  w.r.t. q ``rtol=1e-3, atol=1e-3 * max|grad|`` (float32 sums over the grid,
  and a sample within ~1e-7 of a cell face may land in the other cell).
"""

from __future__ import annotations

import itertools
import math

import pytest
import torch

import warp_sdf as ws
from warp_sdf import reference as R


# --------------------------------------------------------------------------- helpers
def _op(name):
    """The public op ``ws.<name>``; a missing one fails the test (a removed API must not pass as a skip)."""
    return getattr(ws, name)


@pytest.fixture(params=["warp", "ref"])
def impl(request):
    """The transform under test: the Warp op or the reference."""
    return R.transform_ref if request.param == "ref" else _op("transform")


@pytest.fixture(params=["warp", "ref"])
def impl_name(request):
    return request.param


def _identity(grid, dtype=torch.float64, device="cpu"):
    q = [0.0, 0.0, 0.0] if grid.dim == 2 else [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
    return torch.tensor(q, dtype=dtype, device=device)


def _min_face_distance(grid, q):
    """Smallest distance, in cells, of any sample point R^T (x - r) to a cell face."""
    idx = grid.world_to_index(R.pose_points_ref(grid, q.detach().double().cpu()))
    return float((idx - torch.round(idx)).abs().min())


def _poses_away_from_faces(grid, batch, gen, margin, scale=1.0):
    """Random poses (translation scaled by ``scale``) whose samples stay ``margin`` cells from faces."""
    for _ in range(200):
        q = R.random_poses(grid, batch, gen)
        q[..., : grid.dim] *= scale
        if grid.dim == 3:  # unnormalised quaternions: the op normalises
            q[..., 3:] *= 0.5 + 1.5 * torch.rand(q.shape[:-1] + (1,), generator=gen, dtype=torch.float64)
        if _min_face_distance(grid, q) > margin:
            return q
    raise RuntimeError("no pose away from cell faces found")


def _multilinear(p):
    """A (bi/tri)linear field: interpolation on any grid reproduces it exactly."""
    if p.shape[-1] == 2:
        x, y = p.unbind(-1)
        return 0.3 + 0.5 * x - 0.7 * y + 1.3 * x * y
    x, y, z = p.unbind(-1)
    return 0.1 + x - 2 * y + 0.5 * z + x * y - 3 * y * z + 2 * x * z + 5 * x * y * z


def _extended(grid, f, p):
    """f(clamp(p)) + |p - clamp(p)|: the out-of-grid extension applied to an analytic field."""
    lo = torch.tensor(grid.lo, dtype=p.dtype, device=p.device)
    hi = torch.tensor(grid.hi, dtype=p.dtype, device=p.device)
    pc = torch.clamp(p, min=lo, max=hi)
    return f(pc) + torch.linalg.vector_norm(p - pc, dim=-1)


# --------------------------------------------------------------------------- analytic cases
@pytest.mark.parametrize("shape", [(13, 17), (7, 9, 11)])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_multilinear_field_exact_with_extension(impl, device, shape, dtype):
    """T(q)[f] = f(clamp(p)) + |p - clamp(p)| exactly for a multilinear f, on all nodes
    (poses move part of the field out of the grid), and so is its gradient w.r.t. q."""
    grid = R.make_grid(shape, skew=True)
    gen = torch.Generator().manual_seed(11)
    q = R.random_poses(grid, (3,), gen)
    q[0, : grid.dim] *= 3.0  # push most of the object out of the grid
    if grid.dim == 3:
        q[..., 3:] *= 1.7  # unnormalised
    phi = _multilinear(grid.points(dtype=torch.float64))
    w = torch.rand((3, *shape), generator=gen, dtype=torch.float64) - 0.5

    q_t = q.to(device, dtype).requires_grad_(True)
    out = impl(phi.to(device, dtype), grid, q_t)
    (out * w.to(device, dtype)).sum().backward()

    q_e = q_t.detach().double().cpu().requires_grad_(True)
    expected = _extended(grid, _multilinear, R.pose_points_ref(grid, q_e))
    (expected * w).sum().backward()

    atol = 1e-10 if dtype == torch.float64 else 3e-6
    torch.testing.assert_close(out.detach().double().cpu(), expected.detach(), rtol=0, atol=atol)
    g, ge = q_t.grad.double().cpu(), q_e.grad
    gtol = 1e-8 if dtype == torch.float64 else 1e-3
    torch.testing.assert_close(g, ge, rtol=gtol, atol=gtol * float(ge.abs().max()))


@pytest.mark.parametrize("shape", [(16, 21), (6, 7, 8)])
def test_identity_is_exact_on_nodes(impl, device, shape):
    grid = R.make_grid(shape, skew=True)
    inp = R.make_inputs(shape, batch=(2,), seed=3, skew=True)
    for dtype, atol in [(torch.float64, 1e-12), (torch.float32, 1e-6)]:
        phi = inp.phi1.to(device, dtype)
        out = impl(phi, grid, _identity(grid, dtype, device))
        torch.testing.assert_close(out, phi, rtol=0, atol=atol)


QUARTER_TURNS_3D = [
    # (axis, half-extents permutation: new half extents = he[perm])
    ("z", (1, 0, 2)),
    ("x", (0, 2, 1)),
    ("y", (2, 1, 0)),
]


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_quarter_turn_of_box_is_exact_2d(impl, device, dtype):
    """On a square grid symmetric about the origin, nodes turn onto nodes, so a 90-degree
    turn of the box (a, b) is exactly the box (b, a)."""
    grid = ws.Grid(lo=(-0.3, -0.3), hi=(0.3, 0.3), shape=(31, 31))
    pts = grid.points(dtype=torch.float64)
    he = (0.11, 0.05)
    phi = R.box_sdf_ref(pts, he)
    expected = R.box_sdf_ref(pts, he[::-1])
    for theta in (math.pi / 2, -math.pi / 2):
        q = torch.tensor([0.0, 0.0, theta], dtype=dtype, device=device)
        out = impl(phi.to(device, dtype), grid, q)
        atol = 1e-12 if dtype == torch.float64 else 1e-6
        torch.testing.assert_close(out.double().cpu(), expected, rtol=0, atol=atol)


@pytest.mark.parametrize("axis, perm", QUARTER_TURNS_3D)
def test_quarter_turn_of_box_is_exact_3d(impl, device, axis, perm):
    grid = ws.Grid(lo=(-0.3,) * 3, hi=(0.3,) * 3, shape=(15, 15, 15))
    pts = grid.points(dtype=torch.float64)
    he = (0.12, 0.07, 0.03)
    phi = R.box_sdf_ref(pts, he)
    expected = R.box_sdf_ref(pts, tuple(he[i] for i in perm))
    s = math.sqrt(0.5)
    quat = {"x": [s, 0, 0, s], "y": [0, s, 0, s], "z": [0, 0, s, s]}[axis]
    for dtype, atol in [(torch.float64, 1e-12), (torch.float32, 1e-6)]:
        q = torch.tensor([0.0, 0.0, 0.0, *quat], dtype=dtype, device=device)
        out = impl(phi.to(device, dtype), grid, q)
        torch.testing.assert_close(out.double().cpu(), expected, rtol=0, atol=atol)


def test_translation_by_whole_cells_shifts_nodes(impl, device):
    """A shift by (3, -2) cells moves node values by (3, -2) indices where the source is inside."""
    grid = R.make_grid((20, 24), skew=True)
    hx, hy = grid.spacing
    inp = R.make_inputs((20, 24), seed=5, skew=True)
    phi = inp.phi1.to(device)
    q = torch.tensor([3 * hx, -2 * hy, 0.0], dtype=torch.float64, device=device)
    out = impl(phi, grid, q)
    # out[i, j] = phi[i - 3, j + 2]
    torch.testing.assert_close(out[3:, :-2], phi[:-3, 2:], rtol=0, atol=1e-12)


def test_se3_about_z_matches_se2_per_slice(device):
    """A 3D turn about z (with an in-plane shift) acts on every z-slice like the 2D transform."""
    transform = _op("transform")
    grid3 = R.make_grid((12, 14, 5), skew=True)
    grid2 = ws.Grid(lo=grid3.lo[:2], hi=grid3.hi[:2], shape=grid3.shape[:2])
    phi3 = R.make_inputs(grid3.shape, seed=8, skew=True).phi1.to(device)
    theta, x, y = 0.7, 0.04, -0.03
    q3 = torch.tensor([x, y, 0.0, 0.0, 0.0, math.sin(theta / 2), math.cos(theta / 2)], dtype=torch.float64, device=device)
    q2 = torch.tensor([x, y, theta], dtype=torch.float64, device=device)
    out3 = transform(phi3, grid3, q3)
    out2 = transform(phi3.movedim(-1, 0), grid2, q2)  # batch of 5 z-slices
    torch.testing.assert_close(out3, out2.movedim(0, -1), rtol=0, atol=1e-10)


def test_quaternion_is_normalised_inside(impl, device):
    """Scaling the quaternion (or flipping its sign) leaves T(q) unchanged, and the
    gradient w.r.t. the quaternion is orthogonal to it (it flows through the normalisation)."""
    inp = R.make_inputs((8, 9, 10), batch=(3,), seed=4, phi_batch=(), skew=True)
    phi = inp.phi1.to(device)
    q = inp.q1.to(device)
    base = impl(phi, inp.grid, q)
    for c in (0.3, 2.5, -1.0):
        scaled = q.clone()
        scaled[..., 3:] *= c
        torch.testing.assert_close(impl(phi, inp.grid, scaled), base, rtol=0, atol=1e-11)
    q_s = q.clone()
    q_s[..., 3:] *= torch.tensor([0.5, 1.0, 3.0], dtype=q.dtype, device=device)[:, None]
    q_s.requires_grad_(True)
    w = torch.rand(base.shape, generator=torch.Generator().manual_seed(1), dtype=torch.float64).to(device)
    (impl(phi, inp.grid, q_s) * w).sum().backward()
    radial = (q_s.grad[..., 3:] * q_s.detach()[..., 3:]).sum(-1)
    tangential = q_s.grad[..., 3:].norm(dim=-1) * q_s.detach()[..., 3:].norm(dim=-1)
    assert bool((tangential > 1e-3).all()), tangential
    torch.testing.assert_close(radial, torch.zeros_like(radial), rtol=0, atol=1e-9 * float(tangential.max()))


# --------------------------------------------------------------------------- against the reference
# (grid shape, phi batch, q batch, skewed grid)
RANDOM_CASES = [
    ((17, 23), (), (5,), True),  # a batch of poses against one SDF
    ((40, 32), (3,), (3,), False),  # a batch of SDFs with a batch of poses
    ((12, 14), (2, 1), (3,), True),  # broadcasting -> (2, 3)
    ((64, 64), (), (), False),  # no batch
    ((140, 140), (), (16,), False),  # the paper's 2D grid
    ((32, 30), (), (1024,), True),  # a large batch of poses
    ((9, 11, 13), (), (4,), True),
    ((16, 12, 10), (2,), (2,), False),
    ((8, 9, 10), (3,), (2, 1), True),  # broadcasting -> (2, 3)
    ((40, 36, 32), (2,), (2,), True),
]


@pytest.mark.parametrize("shape, phi_batch, q_batch, skew", RANDOM_CASES)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_transform_matches_reference(device, shape, phi_batch, q_batch, skew, dtype):
    transform = _op("transform")
    seed = hash((shape, phi_batch, q_batch)) % 10_000
    inp = R.make_inputs(shape, batch=q_batch, seed=seed, phi_batch=phi_batch, skew=skew)
    gen = torch.Generator().manual_seed(seed + 1)
    q = inp.q1.clone()
    if inp.grid.dim == 3:
        q[..., 3:] *= 0.5 + 1.5 * torch.rand(q.shape[:-1] + (1,), generator=gen, dtype=torch.float64)
    batch = torch.broadcast_shapes(phi_batch, q_batch)
    w = torch.rand((*batch, *shape), generator=gen, dtype=torch.float64) - 0.5

    phi_k = inp.phi1.to(device, dtype).requires_grad_(True)
    q_k = q.to(device, dtype).requires_grad_(True)
    out = transform(phi_k, inp.grid, q_k)
    assert out.dtype == dtype and out.device.type == torch.device(device).type
    (out * w.to(device, dtype)).sum().backward()

    phi_r = phi_k.detach().double().cpu().requires_grad_(True)
    q_r = q_k.detach().double().cpu().requires_grad_(True)
    ref = R.transform_ref(phi_r, inp.grid, q_r)
    (ref * w).sum().backward()

    f64 = dtype == torch.float64
    torch.testing.assert_close(out.detach().double().cpu(), ref.detach(), rtol=0, atol=1e-10 if f64 else 2e-6)
    gphi = float(phi_r.grad.abs().max())
    torch.testing.assert_close(phi_k.grad.double().cpu(), phi_r.grad, rtol=0, atol=(1e-10 if f64 else 3e-5) * gphi)
    gq = q_r.grad
    tol = 1e-8 if f64 else 1e-3
    torch.testing.assert_close(q_k.grad.double().cpu(), gq, rtol=tol, atol=tol * float(gq.abs().max()))


# --------------------------------------------------------------------------- gradcheck, differences
@pytest.mark.parametrize("shape", [(5, 6), (4, 5, 6)])
def test_gradcheck(impl_name, device, shape):
    """torch.autograd.gradcheck in float64 w.r.t. q and phi, poses chosen so no sample
    sits within 2e-3 cells of a cell face (interpolation gradients jump there)."""
    grid = R.make_grid(shape, extent=0.3, skew=True)
    gen = torch.Generator().manual_seed(21)
    q = _poses_away_from_faces(grid, (2,), gen, margin=2e-3).to(device).requires_grad_(True)
    phi = (R.random_sdf(grid, 2, gen) + 0.01 * torch.randn((2, *shape), generator=gen, dtype=torch.float64))
    phi = phi.to(device).requires_grad_(True)
    impl = R.transform_ref if impl_name == "ref" else _op("transform")
    # the reference is plain autograd: a fast (random-direction) gradcheck suffices there
    fast = impl_name == "ref"
    # CUDA's grid_sample backward (the reference) and Warp's atomic scatter add in a
    # varying order: allow round-off-level non-determinism there
    nondet = 1e-10 if device == "cuda" else 0.0
    assert torch.autograd.gradcheck(
        lambda p, qq: impl(p, grid, qq), (phi, q), eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=fast, nondet_tol=nondet
    )


@pytest.mark.parametrize("shape", [(24, 20), (10, 12, 9)])
def test_central_differences_wrt_pose(impl, device, shape):
    """d/dq sum(w * T(q)[phi]) against central differences (step 1e-6, float64), with
    poses whose samples stay >= 1e-4 cells from faces so no sample changes cell."""
    grid = R.make_grid(shape, skew=True)
    gen = torch.Generator().manual_seed(31)
    q = _poses_away_from_faces(grid, (), gen, margin=1e-4).to(device)
    phi = R.random_sdf(grid, 1, gen)[0].to(device)
    w = (torch.rand(shape, generator=gen, dtype=torch.float64) - 0.5).to(device)

    def loss(qq):
        return (impl(phi, grid, qq) * w).sum()

    q_g = q.clone().requires_grad_(True)
    loss(q_g).backward()
    eps = 1e-6
    fd = torch.empty_like(q)
    with torch.no_grad():
        for n in range(q.numel()):
            dq = torch.zeros_like(q)
            dq[n] = eps
            fd[n] = (loss(q + dq) - loss(q - dq)) / (2 * eps)
    torch.testing.assert_close(q_g.grad, fd, rtol=1e-5, atol=1e-6 * float(fd.abs().max()))


@pytest.mark.parametrize("shape", [(18, 22), (8, 10, 9)])
def test_non_contiguous_inputs(device, shape):
    """Strided / expanded / sliced phi and q (as a network or an optimiser may hand over)
    give the same values and gradients as contiguous copies."""
    transform = _op("transform")
    inp = R.make_inputs(shape, batch=(4,), seed=13, phi_batch=(), skew=True)
    grid = inp.grid
    big = torch.zeros((2, *[2 * n for n in shape]), dtype=torch.float64)
    sl = (0,) + tuple(slice(None, None, 2) for _ in shape)
    big[sl] = inp.phi1
    wide = torch.zeros(4, 2 * inp.q1.shape[-1], dtype=torch.float64)
    wide[:, ::2] = inp.q1
    w = torch.rand((4, *shape), generator=torch.Generator().manual_seed(2), dtype=torch.float64).to(device)
    variants = {
        "sliced phi": (lambda: big.to(device)[sl], lambda: inp.q1.to(device)),
        "expanded phi": (lambda: inp.phi1.to(device).expand(4, *shape), lambda: inp.q1.to(device)),
        "strided q": (lambda: inp.phi1.to(device), lambda: wide.to(device)[:, ::2]),
        "transposed q": (lambda: inp.phi1.to(device), lambda: inp.q1.t().contiguous().t().to(device)),
    }
    ref = R.transform_ref(inp.phi1, grid, inp.q1)
    for label, (make_phi, make_q) in variants.items():
        phi, q = make_phi(), make_q()
        assert not (phi.is_contiguous() and q.is_contiguous()) or label == "transposed q", label
        phi_l, q_l = phi.detach().requires_grad_(True), q.detach().requires_grad_(True)
        out = transform(phi_l, grid, q_l)
        torch.testing.assert_close(out.cpu(), ref, rtol=0, atol=1e-10, msg=lambda m: f"{label}: {m}")
        (out * w).sum().backward()
        phi_c = phi.detach().contiguous().requires_grad_(True)
        q_c = q.detach().contiguous().requires_grad_(True)
        (transform(phi_c, grid, q_c) * w).sum().backward()
        torch.testing.assert_close(phi_l.grad, phi_c.grad, rtol=1e-12, atol=1e-12, msg=lambda m: f"{label}: {m}")
        torch.testing.assert_close(q_l.grad, q_c.grad, rtol=1e-10, atol=1e-12, msg=lambda m: f"{label}: {m}")


def test_gradient_to_one_input_only(device):
    """Gradients flow when only phi (a network output) or only q (a planner) requires them."""
    transform = _op("transform")
    inp = R.make_inputs((15, 17), batch=(3,), seed=17, skew=True)
    grid = inp.grid
    w = torch.rand((3, 15, 17), generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    phi_r = inp.phi1.clone().requires_grad_(True)
    q_r = inp.q1.clone().requires_grad_(True)
    (R.transform_ref(phi_r, grid, q_r) * w).sum().backward()
    phi = inp.phi1.to(device).requires_grad_(True)
    (transform(phi, grid, inp.q1.to(device)) * w.to(device)).sum().backward()
    torch.testing.assert_close(phi.grad.cpu(), phi_r.grad, rtol=0, atol=1e-10)
    q = inp.q1.to(device).requires_grad_(True)
    (transform(inp.phi1.to(device), grid, q) * w.to(device)).sum().backward()
    torch.testing.assert_close(q.grad.cpu(), q_r.grad, rtol=1e-8, atol=1e-9 * float(q_r.grad.abs().max()))


@pytest.mark.parametrize("shape, phi_batch, q_batch", [((17, 23), (), (5,)), ((12, 14), (2, 1), (3,)), ((9, 11, 13), (3,), (2, 1))])
def test_reference_transform_equals_sampling_at_pose_points(shape, phi_batch, q_batch):
    """The reference's fast path (normalised affine coordinates) equals the plain
    sample-at-R^T(x - r) path, values and gradients."""
    inp = R.make_inputs(shape, batch=q_batch, phi_batch=phi_batch, seed=23, skew=True)
    batch = torch.broadcast_shapes(phi_batch, q_batch)
    q = (inp.q1 * 1.3).requires_grad_(True)
    phi = inp.phi1.clone().requires_grad_(True)
    w = torch.rand((*batch, *shape), generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    a = R.transform_ref(phi, inp.grid, q)
    ga = torch.autograd.grad((a * w).sum(), (phi, q))
    phi_b = phi.reshape((1,) * (len(batch) - len(phi_batch)) + tuple(phi.shape))
    b = R.sample_ref(phi_b, inp.grid, R.pose_points_ref(inp.grid, q.expand(*batch, q.shape[-1])))
    gb = torch.autograd.grad((b * w).sum(), (phi, q))
    torch.testing.assert_close(a, b, rtol=0, atol=1e-13)
    for x, y in zip(ga, gb):
        torch.testing.assert_close(x, y, rtol=1e-10, atol=1e-12)


def test_recorded_launches_keep_no_tensors_alive():
    # the first launch of a signature is recorded for replay: the record must hold raw
    # descriptors only, or the first call's buffers (outputs, per-line sums) would stay
    # allocated until the next call of that signature
    import gc
    import weakref

    from warp_sdf import _warp

    _warp._LAUNCHES.clear()
    grid = ws.Grid((-1.0, -1.0), (1.0, 1.0), (9, 11))
    phi = torch.randn(3, 9, 11, dtype=torch.float64)
    q = torch.tensor([[0.1, -0.2, 0.3], [0.0, 0.1, -1.0], [0.2, 0.2, 2.0]], dtype=torch.float64)
    out = ws.transform(phi, grid, q)
    expected = R.transform_ref(phi, grid, q)
    torch.testing.assert_close(out, expected, rtol=1e-12, atol=1e-12)
    refs = [weakref.ref(out), weakref.ref(phi)]
    del out, phi
    gc.collect()
    assert all(r() is None for r in refs)
    # nor any view of their storage (from_torch's descriptors keep a detached view alive)
    for cmd in _warp._LAUNCHES.values():
        for p in list(cmd.params) + list(cmd.fwd_args or []):
            assert not isinstance(getattr(p, "_ref", None), torch.Tensor)
    # a replay with other tensors of the same signature gives their result
    phi2 = torch.randn(3, 9, 11, dtype=torch.float64)
    torch.testing.assert_close(ws.transform(phi2, grid, q), R.transform_ref(phi2, grid, q), rtol=1e-12, atol=1e-12)


def test_recorded_launch_signatures_separate_wp_array_dtypes():
    # wp.array arguments are part of a record's signature by dtype and rank: a float32
    # launch must not be replayed for float64 arrays of the same kernel
    import numpy as np
    import warp as wp

    from warp_sdf import _warp

    K = _warp.kernels()
    cpu = torch.device("cpu")
    for dtype in (wp.float32, wp.float64, wp.float32):
        q = wp.array(np.array([[0.1, 0.2, 0.5]]), dtype=dtype)
        out = wp.zeros((1, 12), dtype=dtype)
        flags = wp.zeros(2, dtype=wp.int32)
        _warp.launch(K.pose_matrix_kernel, (1, 1), [q, q, 0, out, out, flags], cpu)
        rows = out.numpy()[0]
        np.testing.assert_allclose(rows[[4, 5, 7, 8, 10, 11]],
                                   [math.cos(0.5), -math.sin(0.5), math.sin(0.5), math.cos(0.5), 0.1, 0.2], rtol=1e-6)


@pytest.mark.parametrize("shape", [(33, 29), (12, 10, 14), (11, 9, 13)])  # odd sides: padded bricks
def test_corner_quad_path_is_bit_identical_and_follows_edits(device, shape, monkeypatch):
    # float32 SDFs that serve many poses are read through corner quads; the result must
    # equal the scalar gather exactly, and an edit of phi, even one that bypasses the
    # version counter, must be seen
    from warp_sdf import _transform as T

    inp = R.make_inputs(shape, batch=(9,), seed=3, phi_batch=(), skew=True)
    phi = inp.phi1.to(device, torch.float32).clone()
    # the random poses put most runs of nodes partly outside the grid; near-identity ones
    # (and the identity) keep most runs inside, where the quad kernel skips the clamps
    near = inp.q1.clone()
    near[:, : inp.grid.dim] *= 0.02
    near[:, inp.grid.dim: near.shape[1] - (inp.grid.dim == 3)] *= 0.05  # theta, or (qx, qy, qz)
    ident = torch.zeros_like(near[:1])
    if inp.grid.dim == 3:
        ident[0, 6] = 1.0
    q = torch.cat([inp.q1, near, ident]).to(device, torch.float32)
    calls = []
    build = T.build_quads
    monkeypatch.setattr(T, "build_quads", lambda *a: calls.append(1) or build(*a))
    monkeypatch.setattr(T, "QUAD_REUSE", {torch.device(device).type: 4})
    monkeypatch.setattr(T, "QUAD_MIN_OUTPUTS", 0)  # these grids are below the default
    with torch.no_grad():
        quad = ws.transform(phi, inp.grid, q)
        assert calls  # the quad path ran
        monkeypatch.setattr(T, "QUAD_REUSE", {})
        scalar = ws.transform(phi, inp.grid, q)
        # bit-identical on the CPU; on CUDA the compiler fuses multiply-adds differently in the
        # two kernels (seen: 3 of 31920 values 1 ulp apart, out of the grid), so allow 2 ulps of |phi|
        tol = 0.0 if torch.device(device).type == "cpu" else 2.4e-7
        torch.testing.assert_close(quad, scalar, rtol=0, atol=tol)
        torch.testing.assert_close(quad[-1], phi, rtol=0, atol=0)  # the identity, exact on nodes
        monkeypatch.setattr(T, "QUAD_REUSE", {torch.device(device).type: 4})
        phi.data.mul_(2.0)
        edited = ws.transform(phi, inp.grid, q)
        monkeypatch.setattr(T, "QUAD_REUSE", {})
        torch.testing.assert_close(edited, ws.transform(phi, inp.grid, q), rtol=0, atol=2 * tol)
    assert not torch.equal(edited, quad)


@pytest.mark.parametrize("shape", [(31, 27), (11, 9, 13)])
def test_corner_quads_of_several_sdfs(device, shape, monkeypatch):
    # a batch of SDFs, each posed several times: every row of quads (its own stride in the
    # bricked layout, odd sides padded) must serve its own poses
    from warp_sdf import _transform as T

    inp = R.make_inputs(shape, batch=(4, 10), phi_batch=(4, 1), seed=5, skew=True)
    phi = inp.phi1.to(device, torch.float32)
    q = inp.q1.to(device, torch.float32)
    monkeypatch.setattr(T, "QUAD_REUSE", {torch.device(device).type: 4})
    monkeypatch.setattr(T, "QUAD_MIN_OUTPUTS", 0)
    calls = []
    build = T.build_quads
    monkeypatch.setattr(T, "build_quads", lambda *a: calls.append(a[0].shape[0]) or build(*a))
    with torch.no_grad():
        quad = ws.transform(phi, inp.grid, q)
        assert calls == [4]  # four rows of quads
        expected = R.transform_ref(phi.double().cpu(), inp.grid, q.double().cpu())
        torch.testing.assert_close(quad.double().cpu(), expected, rtol=0, atol=2e-6)
        monkeypatch.setattr(T, "QUAD_REUSE", {})
        scalar = ws.transform(phi, inp.grid, q)
    tol = 0.0 if torch.device(device).type == "cpu" else 2.4e-7
    torch.testing.assert_close(quad, scalar, rtol=0, atol=tol)


@pytest.mark.parametrize("shape", [(37, 23), (13, 10, 19)])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_every_run_length_matches_the_reference(device, shape, dtype):
    # the kernels walk runs of nodes per thread (_transform.TRANSFORM_RUN); grids whose sides are
    # not multiples of the run or of the 8 x 8 thread tiles leave partial runs and tiles.
    # Each launch writes into NaN (with a guard row after the batch), so a node that is
    # missed or written twice out of place shows; float32 runs both the scalar and the
    # corner-quad kernel
    from warp_sdf._bench_api import transform_case

    inp = R.make_inputs(shape, batch=(5,), phi_batch=(), seed=7, skew=True)
    grid = inp.grid
    phi, q = inp.phi1.to(device, dtype), inp.q1.to(device, dtype)
    q[0, : grid.dim] *= 3.0  # mostly out of the grid: the extension
    expected = R.transform_ref(phi.double().cpu(), grid, q.double().cpu()).reshape(5, -1)
    case = transform_case(phi, grid, q).without_quads()
    # corner quads: in 3D in 2 x 2 x 2 bricks, which odd sides pad
    cases = [case] + ([case.with_quads()] if dtype == torch.float32 else [])
    atol = 1e-10 if dtype == torch.float64 else 2e-6
    for c, run in itertools.product(cases, (1, 3, 8, 16, 32)):
        out = torch.full((6, grid.node_count), math.nan, device=device, dtype=dtype)
        c.launch(out[:5], run=run)
        what = f"run {run}, {'quads' if c.quads is not None else 'scalar'}"
        assert torch.isnan(out[5]).all(), what  # nothing past the batch
        torch.testing.assert_close(out[:5].double().cpu(), expected, rtol=0, atol=atol, msg=what)


def test_division_by_reciprocal_is_exact(device):
    # run_start / run_setup divide thread indices by launch constants through a float64
    # reciprocal and one correction (kernels.transform.div_rcp): exact for 0 <= a < 2^31,
    # checked here next to every multiple it could round across, up to the largest index
    import numpy as np
    import warp as wp

    from warp_sdf import _warp

    _warp.wp()
    from warp_sdf.kernels import transform as K

    @wp.kernel
    def div_k(a: wp.array(dtype=int), d: wp.array(dtype=int), rd: wp.array(dtype=wp.float64),
              q: wp.array(dtype=int), r: wp.array(dtype=int)):
        t = wp.tid()
        qq, rr = K.div_rcp(a[t], d[t], rd[t])
        q[t] = qq
        r[t] = rr

    top = 2**31 - 1
    rng = np.random.default_rng(0)
    ds, as_ = [], []
    # (49, 103, 107: a = k d gives a product just under k, so the correction step is needed)
    for d in [1, 2, 3, 7, 8, 18, 49, 64, 103, 107, 1152, 16384, 2**20 + 1, 3 * 2**20 - 7, 2**30, 2**30 + 3, top]:
        ks = np.unique(np.concatenate([np.arange(0, 4), rng.integers(0, top // d + 1, 64), [top // d]]))
        for a in np.concatenate([ks * d - 2, ks * d - 1, ks * d, ks * d + 1, ks * d + 2, [top]]):
            if 0 <= a <= top:
                ds.append(d)
                as_.append(int(a))
    a = np.array(as_, dtype=np.int64)
    d = np.array(ds, dtype=np.int64)
    dev = _warp.wp_device(torch.device(device))
    arrs = [wp.array(a.astype(np.int32), dtype=int, device=dev), wp.array(d.astype(np.int32), dtype=int, device=dev),
            wp.array(1.0 / d.astype(np.float64), dtype=wp.float64, device=dev)]
    q, r = (wp.zeros(len(a), dtype=int, device=dev) for _ in range(2))
    wp.launch(div_k, len(a), arrs + [q, r], device=dev)
    np.testing.assert_array_equal(q.numpy(), a // d)
    np.testing.assert_array_equal(r.numpy(), a % d)


def test_transform_batch_in_chunks(device, monkeypatch):
    # a 1D launch has at most 2^31 threads (_transform.LAUNCH_MAX_THREADS): a larger batch goes
    # in chunks, which must give the same result as one launch (here with a tiny limit)
    from warp_sdf import _transform as T
    from warp_sdf import _warp

    inp = R.make_inputs((21, 18), batch=(7,), phi_batch=(), seed=2, skew=True)
    whole = ws.transform(inp.phi1.to(device), inp.grid, inp.q1.to(device))
    per_item = _warp.kernels().transform_threads((1, 21, 18), T.transform_run(torch.device(device).type, (1, 21, 18)))
    monkeypatch.setattr(T, "LAUNCH_MAX_THREADS", 2 * per_item + 5)  # chunks of 2 items
    chunked = ws.transform(inp.phi1.to(device), inp.grid, inp.q1.to(device))
    assert torch.equal(whole, chunked)
