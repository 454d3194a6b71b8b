"""Tests of the analytic functionals ``ws.collision``, ``ws.goal``, ``ws.contact``.

Unfused (phi given on the grid) and fused (poses ``q1``, ``q2`` applied inside the
kernel) paths are compared with the plain-torch float64 reference, with each
other, with gradcheck / central differences, and with analytic cases.

Tolerances:

* float64 against the reference: unfused values ``rtol=1e-9``, gradients
  ``rtol=1e-7, atol=1e-7 * max|grad|``; fused (the kernel may cull nodes whose
  integrand is provably negligible) values and gradients ``rtol=1e-5, atol=1e-5 *
  max|.|``, the contract's 1e-5 relative;
* float32 against the float64 reference: values ``rtol=1e-4, atol=1e-5 *
  max|value|`` (float32 sums over the grid), gradients ``rtol=2e-3, atol=2e-3 *
  max|grad|``;
* fused against unfused, both float32: values within ``1e-5`` relative (the
  contract; ``atol=1e-5 * max|value|`` over the batch so culled tails of ~0
  items count against the batch's scale), gradients ``rtol=1e-4, atol=1e-4 *
  max|grad|``.
"""

from __future__ import annotations

import math

import pytest
import torch

import warp_sdf as ws
from warp_sdf import reference as R

NAMES = ["collision", "goal", "contact"]
REFS = {"collision": R.collision_ref, "goal": R.goal_ref, "contact": R.contact_ref}


def _op(name):
    """The public op ``ws.<name>``; a missing one fails the test (a removed API must not pass as a skip)."""
    return getattr(ws, name)


def _fn(name, impl):
    return REFS[name] if impl == "ref" else _op(name)


def _call(name, fn, phi1, phi2, grid, sharpness, q1=None, q2=None):
    if name == "contact":
        return fn(phi1, phi2, grid, q1=q1, q2=q2)
    return fn(phi1, phi2, grid, sharpness=sharpness, q1=q1, q2=q2)


def _close_poses(inp, gen, spread=0.06):
    """q2 near q1 (so the objects overlap in most batch items), as a fresh tensor."""
    q2 = inp.q2.clone()
    d = inp.grid.dim
    q2[..., :d] = inp.q1[..., :d] + (torch.rand(q2[..., :d].shape, generator=gen, dtype=torch.float64) - 0.5) * 2 * spread
    return q2


def _pose(grid, xyz, theta=0.0):
    """An SE(2) pose, or the SE(3) pose turning by theta about z."""
    if grid.dim == 2:
        return torch.tensor([xyz[0], xyz[1], theta], dtype=torch.float64)
    return torch.tensor([*xyz, 0.0, 0.0, math.sin(theta / 2), math.cos(theta / 2)], dtype=torch.float64)


# --------------------------------------------------------------------------- analytic cases
# Grids with h = 0.01 and box faces half-way between nodes, so a large sharpness
# turns the integrals into exact node counts (error ~ sigmoid(-a h / 2) per node).
GRID2 = ws.Grid(lo=(-0.5, -0.5), hi=(0.5, 0.5), shape=(101, 101))
GRID3 = ws.Grid(lo=(-0.2,) * 3, hi=(0.2,) * 3, shape=(41, 41, 41))
SHARP = 20.0 / 0.01


def _box(grid, he, centre=None):
    pts = grid.points(dtype=torch.float64)
    if centre is not None:
        pts = pts - torch.tensor(centre, dtype=torch.float64)
    return R.box_sdf_ref(pts, he)


@pytest.mark.parametrize("impl", ["warp", "ref"])
@pytest.mark.parametrize("fused", [False, True])
@pytest.mark.parametrize("dim", [2, 3])
def test_collision_of_overlapping_boxes_is_overlap_area(impl, device, fused, dim):
    fn = _fn("collision", impl)
    if dim == 2:
        grid = GRID2
        he1, he2, c2 = (0.155, 0.105), (0.085, 0.125), (0.1, 0.05)  # box 2 turned by 90 deg
        expected = 0.18 * 0.14  # x in [-0.025, 0.155], y in [-0.035, 0.105]
    else:
        grid = GRID3
        he1, he2, c2 = (0.095, 0.065, 0.055), (0.045, 0.075, 0.035), (0.06, 0.03, -0.04)
        expected = 0.11 * 0.08 * 0.05  # x [-0.015, 0.095], y [-0.015, 0.065], z [-0.055, -0.005]
    phi1 = _box(grid, he1).to(device)
    if fused:  # box 2 in its body frame, turned by 90 degrees and shifted by whole cells
        phi2 = _box(grid, he2).to(device)
        q2 = _pose(grid, c2, math.pi / 2).to(device)
    else:
        he2_world = (he2[1], he2[0]) + tuple(he2[2:])
        phi2, q2 = _box(grid, he2_world, c2).to(device), None
    for dtype in (torch.float64, torch.float32):
        val = fn(phi1.to(dtype), phi2.to(dtype), grid, sharpness=SHARP, q2=None if q2 is None else q2.to(dtype))
        assert val.shape == ()
        torch.testing.assert_close(val.double().cpu(), torch.tensor(expected, dtype=torch.float64), rtol=2e-3, atol=0)


@pytest.mark.parametrize("impl", ["warp", "ref"])
@pytest.mark.parametrize("fused", [False, True])
def test_goal_inside_zero_outside_area(impl, device, fused):
    """goal ~ 0 with the object inside the region, and the object's area outside the region otherwise."""
    fn = _fn("goal", impl)
    grid = GRID2
    region = _box(grid, (0.155, 0.155)).to(device)
    he = (0.05, 0.035)
    # faces of the region and of the half-out object sit half-way between nodes
    cases = [
        ((0.02, -0.03), 0.0),  # inside
        ((0.155, 0.0), 0.05 * 0.07),  # x in [0.105, 0.205]: [0.155, 0.205] sticks out
        ((0.305, 0.3), 0.1 * 0.07),  # entirely outside
    ]
    obj_area = 0.1 * 0.07
    for centre, expected in cases:
        if fused:
            phi1, q1 = _box(grid, he).to(device), _pose(grid, centre).to(device)
        else:
            phi1, q1 = _box(grid, he, centre).to(device), None
        val = fn(phi1, region, grid, sharpness=SHARP, q1=q1)
        torch.testing.assert_close(
            val.double().cpu(), torch.tensor(expected, dtype=torch.float64), rtol=2e-3, atol=1e-4 * obj_area
        )


@pytest.mark.parametrize("impl", ["warp", "ref"])
@pytest.mark.parametrize("fused", [False, True])
@pytest.mark.parametrize("dim", [2, 3])
def test_contact_of_separated_boxes_is_gap(impl, device, fused, dim):
    """contact = min |phi1| + |phi2| equals the gap between two separated boxes within one cell."""
    fn = _fn("contact", impl)
    grid = GRID2 if dim == 2 else GRID3
    h = grid.spacing[0]
    gap = 0.0734 if dim == 2 else 0.0437
    if dim == 2:
        he1, he2 = (0.1, 0.05), (0.06, 0.04)
        c2 = (he1[0] + gap + he2[0], 0.023)
    else:
        he1, he2 = (0.05, 0.04, 0.03), (0.03, 0.02, 0.05)
        c2 = (0.011, -0.007, -(he1[2] + gap + he2[2]))  # below box 1, along z
    phi1 = _box(grid, he1).to(device)
    if fused:
        phi2, q2 = _box(grid, he2).to(device), _pose(grid, c2).to(device)
    else:
        phi2, q2 = _box(grid, he2, c2).to(device), None
    val = fn(phi1, phi2, grid, q2=q2)
    assert abs(float(val) - gap) <= h, (float(val), gap)
    assert float(val) >= gap - 1e-6  # |phi1| + |phi2| >= gap everywhere (triangle inequality)


@pytest.mark.parametrize("impl", ["warp", "ref"])
def test_contact_gradient_is_the_minimising_node(impl, device):
    """d contact / d phi is sign(phi_i(x*)) at the minimising node x* and zero elsewhere."""
    fn = _fn("contact", impl)
    inp = R.make_inputs((20, 22), seed=41, skew=True)
    grid = inp.grid
    phi1 = inp.phi1.to(device).requires_grad_(True)
    phi2 = R.transform_ref(inp.phi2, grid, inp.q2).detach().to(device).requires_grad_(True)
    val = fn(phi1, phi2, grid)
    val.backward()
    s = (phi1.detach().abs() + phi2.detach().abs()).flatten()
    k = int(torch.argmin(s))
    torch.testing.assert_close(val.detach(), s[k], rtol=0, atol=1e-12)
    for phi in (phi1, phi2):
        expected = torch.zeros_like(s)
        expected[k] = torch.sign(phi.detach().flatten()[k])
        torch.testing.assert_close(phi.grad.flatten(), expected, rtol=0, atol=1e-12)


# --------------------------------------------------------------------------- against the reference
# (grid shape, phi batch, q batch, skewed grid)
CASES = [
    ((30, 36), (), (4,), True),
    ((24, 24), (3,), (3,), False),
    ((20, 18), (2, 1), (3,), True),
    ((12, 14, 10), (), (2,), True),
    ((10, 10, 10), (2, 1), (3,), False),
    ((32, 30), (), (512,), True),  # a large batch of poses
]


def _inputs(shape, phi_batch, q_batch, skew):
    seed = (hash((shape, phi_batch, q_batch)) % 10_000) + 7
    inp = R.make_inputs(shape, batch=q_batch, seed=seed, phi_batch=phi_batch, skew=skew)
    gen = torch.Generator().manual_seed(seed)
    return inp, _close_poses(inp, gen), gen


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("shape, phi_batch, q_batch, skew", CASES)
@pytest.mark.parametrize("fused", [False, True])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_matches_reference(device, name, shape, phi_batch, q_batch, skew, fused, dtype):
    fn = _op(name)
    inp, q2, gen = _inputs(shape, phi_batch, q_batch, skew)
    grid = inp.grid
    # explicit sharpness on some cases, the default 4 / min(spacing) on others
    sharpness = None if len(q_batch) == 1 else 2.5 / min(grid.spacing)
    if fused:
        phi1, phi2, q1 = inp.phi1, inp.phi2, inp.q1
    else:  # pre-posed fields (e.g. a network's output) with the batch in phi
        phi1 = R.transform_ref(inp.phi1, grid, inp.q1)
        phi2 = R.transform_ref(inp.phi2, grid, q2)
        q1 = q2 = None

    def kt(t):
        return None if t is None else t.to(device, dtype).requires_grad_(True)

    args_k = [kt(t) for t in (phi1, phi2, q1, q2)]
    out = _call(name, fn, args_k[0], args_k[1], grid, sharpness, args_k[2], args_k[3])
    args_r = [None if t is None else t.detach().double().cpu().requires_grad_(True) for t in args_k]
    ref = _call(name, REFS[name], args_r[0], args_r[1], grid, sharpness, args_r[2], args_r[3])
    assert out.dtype == dtype and out.shape == ref.shape
    w = torch.rand(ref.shape, generator=gen, dtype=torch.float64) + 0.5
    (out * w.to(device, dtype)).sum().backward()
    (ref * w).sum().backward()

    f64 = dtype == torch.float64
    scale = float(ref.detach().abs().max())
    assert scale > 0
    if f64:
        vtol, vatol, tol = (1e-5, 1e-5, 1e-5) if fused else (1e-9, 1e-12, 1e-7)
    else:
        vtol, vatol, tol = 1e-4, 1e-5, 2e-3
    torch.testing.assert_close(out.detach().double().cpu(), ref.detach(), rtol=vtol, atol=vatol * scale)
    for a_k, a_r, label in zip(args_k, args_r, ("phi1", "phi2", "q1", "q2")):
        if a_k is None:
            continue
        g = a_r.grad
        torch.testing.assert_close(
            a_k.grad.double().cpu(), g, rtol=tol, atol=tol * float(g.abs().max()) + 1e-300, msg=lambda m: f"{label}: {m}"
        )


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("shape, batch", [((140, 140), (8,)), ((32, 32, 32), (2,))])
def test_fused_equals_unfused(device, name, shape, batch):
    """The fused path (poses inside the kernel, culled) equals transform-then-functional
    within 1e-5 relative, for values and (1e-4) for gradients w.r.t. the poses and SDFs;
    one object partly leaves the grid."""
    fn, transform = _op(name), _op("transform")
    inp = R.make_inputs(shape, batch=batch, seed=51, phi_batch=(), dtype=torch.float32)
    gen = torch.Generator().manual_seed(52)
    q2 = _close_poses(inp, gen).float()
    q1 = inp.q1.clone()
    q1[0, 0] = inp.grid.hi[0] - 0.02  # straddles the border
    grid = inp.grid
    phis = [inp.phi1.to(device), inp.phi2.to(device)]
    qs = [q1.to(device), q2.to(device)]

    def run(fused):
        p = [t.clone().requires_grad_(True) for t in phis]
        q = [t.clone().requires_grad_(True) for t in qs]
        if fused:
            out = _call(name, fn, p[0], p[1], grid, None, q[0], q[1])
        else:
            out = _call(name, fn, transform(p[0], grid, q[0]), transform(p[1], grid, q[1]), grid, None)
        out.sum().backward()
        return out.detach(), [t.grad for t in p + q]

    v_f, g_f = run(True)
    v_u, g_u = run(False)
    scale = float(v_u.abs().max())
    assert scale > 0
    torch.testing.assert_close(v_f, v_u, rtol=1e-5, atol=1e-5 * scale)
    for a, b, label in zip(g_f, g_u, ("phi1", "phi2", "q1", "q2")):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4 * float(b.abs().max()), msg=lambda m: f"{label}: {m}")


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("shape", [(40, 44), (14, 12, 16)])
def test_fused_object_far_outside_grid(device, name, shape):
    """Poses that put object 1 partly or wholly outside the grid (up to 0.6 m beyond its
    border): fused equals unfused and the float64 reference, values and pose gradients,
    within 1e-5 relative to the batch's largest value, or to one cell (cell volume for
    the integrals, spacing for contact) where everything is ~0."""
    fn, transform = _op(name), _op("transform")
    inp = R.make_inputs(shape, batch=(3,), seed=91, phi_batch=())
    grid = inp.grid
    q1 = inp.q1.clone()
    q1[0, 0] = grid.hi[0] + 0.6  # far outside
    q1[1, 1] = grid.lo[1] - 0.05  # just outside
    q1[2, : grid.dim] = torch.tensor(grid.hi) - 0.01  # on a corner
    phi1, phi2 = inp.phi1.to(device), inp.phi2.to(device)

    def grads(fused, impl):
        q = q1.clone().to(device).requires_grad_(True)
        if impl == "ref":
            out = _call(name, REFS[name], phi1, phi2, grid, None, q, inp.q2.to(device))
        elif fused:
            out = _call(name, fn, phi1, phi2, grid, None, q, inp.q2.to(device))
        else:
            out = _call(name, fn, transform(phi1, grid, q), transform(phi2, grid, inp.q2.to(device)), grid, None)
        out.sum().backward()
        return out.detach(), q.grad

    (v_f, g_f), (v_u, g_u), (v_r, g_r) = grads(True, "warp"), grads(False, "warp"), grads(None, "ref")
    floor = min(grid.spacing) if name == "contact" else grid.cell_volume
    scale = max(float(v_r.abs().max()), floor)
    gscale = max(float(g_r.abs().max()), floor)
    for v, g in ((v_f, g_f), (v_u, g_u)):
        torch.testing.assert_close(v, v_r, rtol=1e-5, atol=1e-5 * scale)
        torch.testing.assert_close(g, g_r, rtol=1e-5, atol=1e-5 * gscale)


def test_default_sharpness_is_4_over_spacing(device):
    fn = _op("collision")
    inp = R.make_inputs((25, 31), seed=61, skew=True)
    grid = inp.grid
    phi2 = R.transform_ref(inp.phi2, grid, inp.q1 * 0.2)
    phi1, phi2 = inp.phi1.to(device), phi2.to(device)
    for g in (fn, _op("goal")):
        a = g(phi1, phi2, grid, sharpness=4.0 / min(grid.spacing))
        torch.testing.assert_close(g(phi1, phi2, grid), a, rtol=1e-12, atol=0)
        assert abs(float(g(phi1, phi2, grid, sharpness=2.0 / min(grid.spacing))) - float(a)) > 1e-3 * float(a)


# --------------------------------------------------------------------------- gradcheck, differences
def _away_from_faces(grid, q, margin):
    if q is None:
        return True
    idx = grid.world_to_index(R.pose_points_ref(grid, q))
    return float((idx - torch.round(idx)).abs().min()) > margin


@pytest.mark.parametrize("impl", ["warp", "ref"])
@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("shape", [(6, 7), (4, 5, 4)])
@pytest.mark.parametrize("fused", [False, True])
def test_gradcheck(impl, device, name, shape, fused):
    """gradcheck in float64 w.r.t. phi1, phi2 and (fused) q1, q2; samples >= 2e-3 cells
    from faces; for contact, a unique minimiser with a margin and |phi| away from 0."""
    fn = _fn(name, impl)
    grid = R.make_grid(shape, extent=0.3, skew=True)
    gen = torch.Generator().manual_seed(71)
    sharp = 2.0 / min(grid.spacing)  # a moderate sharpness keeps the Jacobian well scaled
    for _ in range(500):
        phi1 = R.random_sdf(grid, 2, gen) + 0.01 * torch.randn((2, *shape), generator=gen, dtype=torch.float64)
        phi2 = R.random_sdf(grid, 2, gen) + 0.01 * torch.randn((2, *shape), generator=gen, dtype=torch.float64)
        if fused:
            q1 = R.random_poses(grid, (2,), gen) * 0.5
            q2 = R.random_poses(grid, (2,), gen) * 0.5
            if grid.dim == 3:  # keep quaternions of O(1) norm after the 0.5
                q1[..., 3:] *= 2
        else:
            q1 = q2 = None
        if not (_away_from_faces(grid, q1, 2e-3) and _away_from_faces(grid, q2, 2e-3)):
            continue
        if name == "contact":
            p1, p2 = R.transform_ref(phi1, grid, q1), R.transform_ref(phi2, grid, q2)
            s = (p1.abs() + p2.abs()).flatten(1)
            top2 = torch.topk(s, 2, largest=False).values
            k = s.argmin(1)
            near0 = torch.minimum(p1.flatten(1).abs(), p2.flatten(1).abs()).gather(1, k[:, None])
            if float((top2[:, 1] - top2[:, 0]).min()) < 1e-3 or float(near0.min()) < 1e-3:
                continue
        break
    else:
        raise RuntimeError("no suitable inputs")
    args = [t.to(device).requires_grad_(True) for t in (phi1, phi2, q1, q2) if t is not None]

    def f(*a):
        qq = (a[2], a[3]) if fused else (None, None)
        return _call(name, fn, a[0], a[1], grid, sharp, *qq)

    # the reference is plain autograd: a fast (random-direction) gradcheck suffices there
    fast = impl == "ref"
    # on CUDA, grid_sample's backward (the reference) and the phi adjoints scatter with
    # atomic adds, whose summation order varies between runs: allow float64 rounding
    nondet = 1e-10 if args[0].device.type == "cuda" else 0.0
    assert torch.autograd.gradcheck(f, tuple(args), eps=1e-6, atol=1e-7, rtol=1e-4, fast_mode=fast, nondet_tol=nondet)


@pytest.mark.parametrize("impl", ["warp", "ref"])
@pytest.mark.parametrize("name", ["collision", "goal"])
def test_central_differences_fused_pose(impl, device, name):
    """d H / d q1 of the fused path against central differences on a 48 x 40 grid (float64,
    step 1e-6), pose samples >= 1e-4 cells from faces."""
    fn = _fn(name, impl)
    gen = torch.Generator().manual_seed(81)
    inp = R.make_inputs((48, 40), seed=81, skew=True)
    grid = inp.grid
    for _ in range(200):
        q1 = R.random_poses(grid, (), gen) * 0.3
        if _away_from_faces(grid, q1, 1e-4):
            break
    phi1, phi2 = inp.phi1.to(device), inp.phi2.to(device)
    q1 = q1.to(device)
    q2 = torch.tensor([0.01, -0.02, 0.3], dtype=torch.float64, device=device)
    q_g = q1.clone().requires_grad_(True)
    fn(phi1, phi2, grid, q1=q_g, q2=q2).backward()
    eps = 1e-6
    fd = torch.empty_like(q1)
    with torch.no_grad():
        for n in range(3):
            dq = torch.zeros_like(q1)
            dq[n] = eps
            fd[n] = (fn(phi1, phi2, grid, q1=q1 + dq, q2=q2) - fn(phi1, phi2, grid, q1=q1 - dq, q2=q2)) / (2 * eps)
    assert float(fd.abs().max()) > 1e-4
    torch.testing.assert_close(q_g.grad, fd, rtol=1e-5, atol=1e-6 * float(fd.abs().max()))


@pytest.mark.parametrize("name", NAMES)
def test_non_contiguous_inputs(device, name):
    """Expanded phi (stride 0), sliced phi and strided poses, fused and unfused, match the reference."""
    fn = _op(name)
    inp = R.make_inputs((26, 22), batch=(3,), seed=101, phi_batch=(), skew=True)
    grid = inp.grid
    gen = torch.Generator().manual_seed(102)
    q2 = _close_poses(inp, gen)
    big = torch.zeros(52, 44, dtype=torch.float64)
    big[::2, ::2] = inp.phi2
    wide = torch.zeros(3, 6, dtype=torch.float64)
    wide[:, 1::2] = inp.q1
    phi1 = inp.phi1.to(device).expand(3, *grid.shape)
    phi2 = big.to(device)[::2, ::2]
    q1 = wide.to(device)[:, 1::2]
    assert not (phi1.is_contiguous() or phi2.is_contiguous() or q1.is_contiguous())
    for fused in (False, True):
        if fused:
            out = _call(name, fn, phi1, phi2, grid, None, q1, q2.to(device))
            ref = _call(name, REFS[name], inp.phi1, inp.phi2, grid, None, inp.q1, q2)
        else:
            out = _call(name, fn, phi1, phi2, grid, None)
            ref = _call(name, REFS[name], inp.phi1.expand(3, *grid.shape), inp.phi2, grid, None)
        torch.testing.assert_close(out.cpu(), ref, rtol=1e-5, atol=1e-5 * float(ref.abs().max()))


@pytest.mark.parametrize("name", ["collision", "goal"])
@pytest.mark.parametrize("shape", [(60, 52), (20, 18, 22)])
@pytest.mark.parametrize("cells", [0.2, 1.0, 50.0])
def test_fused_culling_across_sharpness(device, name, shape, cells):
    """The fused path's culling must follow the sharpness: a soft sigmoid (0.2 / h, its
    tail reaches across the grid) and a very sharp one (50 / h) both match the
    float64 reference within 1e-5 relative, values and pose gradients."""
    fn = _op(name)
    inp = R.make_inputs(shape, batch=(3,), seed=111, phi_batch=(), skew=True)
    grid = inp.grid
    a = cells / min(grid.spacing)
    q2 = _close_poses(inp, torch.Generator().manual_seed(112))
    q_k = inp.q1.clone().to(device).requires_grad_(True)
    out = fn(inp.phi1.to(device), inp.phi2.to(device), grid, sharpness=a, q1=q_k, q2=q2.to(device))
    out.sum().backward()
    q_r = inp.q1.clone().requires_grad_(True)
    ref = REFS[name](inp.phi1, inp.phi2, grid, sharpness=a, q1=q_r, q2=q2)
    ref.sum().backward()
    torch.testing.assert_close(out.detach().cpu(), ref.detach(), rtol=1e-5, atol=1e-5 * float(ref.abs().max()))
    g = q_r.grad
    torch.testing.assert_close(q_k.grad.cpu(), g, rtol=1e-5, atol=1e-5 * float(g.abs().max()))


def test_no_state_carried_between_calls(device):
    """Results do not depend on earlier calls: a fused goal with the object deep inside the
    region (value ~0), then goal and collision calls, fused and unfused, on fresh and on
    reused tensors, and a random interleaving of ops and shapes, each against the reference."""
    fns = {n: _op(n) for n in NAMES}
    grid = GRID2
    region = _box(grid, (0.155, 0.155)).to(device)
    body = _box(grid, (0.05, 0.035)).to(device)
    inside = _pose(grid, (0.02, -0.03)).to(device)
    outside = _pose(grid, (0.305, 0.3)).to(device)
    world_outside = _box(grid, (0.05, 0.035), (0.305, 0.3)).to(device)

    def check(name, phi1, phi2, q1=None):
        out = _call(name, fns[name], phi1, phi2, grid, SHARP, q1)
        ref = _call(name, REFS[name], phi1.cpu(), phi2.cpu(), grid, SHARP, None if q1 is None else q1.cpu())
        torch.testing.assert_close(out.cpu(), ref, rtol=1e-5, atol=1e-5 * grid.cell_volume)

    check("goal", body, region, inside)
    check("goal", body, region, outside)
    check("goal", body.clone(), region.clone(), outside)
    check("goal", world_outside, region)
    check("collision", world_outside, region)
    check("contact", world_outside, region)

    # a seeded random interleaving of ops, shapes, dtypes, fused and unfused
    gen = torch.Generator().manual_seed(121)
    setups = [R.make_inputs(s, batch=(2,), seed=122 + i, phi_batch=()) for i, s in enumerate([(30, 26), (12, 10, 14)])]
    for _ in range(24):
        inp = setups[int(torch.randint(2, (), generator=gen))]
        name = NAMES[int(torch.randint(3, (), generator=gen))]
        fused = bool(torch.randint(2, (), generator=gen))
        scale = 0.3 + 1.4 * float(torch.rand((), generator=gen))
        q1 = inp.q1.clone()
        q1[..., : inp.grid.dim] *= scale
        a = (1.0 + 9.0 * float(torch.rand((), generator=gen))) / min(inp.grid.spacing)
        if fused:
            args_k = (inp.phi1.to(device), inp.phi2.to(device), inp.grid, a, q1.to(device), inp.q2.to(device))
            args_r = (inp.phi1, inp.phi2, inp.grid, a, q1, inp.q2)
        else:
            p1, p2 = R.transform_ref(inp.phi1, inp.grid, q1), R.transform_ref(inp.phi2, inp.grid, inp.q2)
            args_k = (p1.to(device), p2.to(device), inp.grid, a)
            args_r = (p1, p2, inp.grid, a)
        out = _call(name, fns[name], *args_k)
        ref = _call(name, REFS[name], *args_r)
        floor = min(inp.grid.spacing) if name == "contact" else inp.grid.cell_volume
        torch.testing.assert_close(
            out.cpu(), ref, rtol=1e-5, atol=1e-5 * max(float(ref.abs().max()), floor), msg=lambda m: f"{name} fused={fused}: {m}"
        )


@pytest.mark.parametrize("name, posed", [("goal", (False, True)), ("goal", (True, False)), ("collision", (False, True)),
                                         ("collision", (False, False))])
def test_fused_calls_skip_negligible_nodes(monkeypatch, name, posed):
    # any pose makes a call fused: its kernel skips nodes whose sigmoid factor is below
    # CULL_EPS (skip = log(1/CULL_EPS - 1) / a), also when no operand's box is culled
    # (a posed goal region alone); an unposed call sums every node (the full-grid value)
    from warp_sdf import _functionals as ops

    seen = []
    apply = ops._Integrate.apply
    monkeypatch.setattr(ops._Integrate, "apply", lambda *a: seen.append(a[6].skip) or apply(*a))
    inp = R.make_inputs((20, 22), batch=(3,), seed=5, phi_batch=())
    a = 4.0 / min(inp.grid.spacing)
    q1 = inp.q1 if posed[0] else None
    q2 = inp.q2 if posed[1] else None
    getattr(ws, name)(inp.phi1, inp.phi2, inp.grid, sharpness=a, q1=q1, q2=q2)
    expect = ops._CULL_Z / a if any(posed) else 1e30
    assert seen == [pytest.approx(expect)]


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("shape, per", [((37, 41), 5), ((14, 12, 23), 4), ((14, 12, 23), 100)])
def test_line_segments_change_nothing(monkeypatch, name, shape, per):
    # on a GPU each grid line is cut into runs of SEGMENT_NODES nodes (more threads); forced
    # here on the CPU, values and pose / phi gradients equal those of whole lines (float64:
    # only the summation order changes)
    from warp_sdf import _functionals as ops

    inp = R.make_inputs(shape, batch=(4,), seed=11, phi_batch=())
    gen = torch.Generator().manual_seed(12)
    a = 4.0 / min(inp.grid.spacing)
    q2 = _close_poses(inp, gen)
    results = []
    for segment in (None, per):
        monkeypatch.setitem(ops.SEGMENT_NODES, "cpu", segment)
        phi1 = inp.phi1.clone().requires_grad_(True)
        q1 = inp.q1.clone().requires_grad_(True)
        q2s = q2.clone().requires_grad_(True)
        v = _call(name, _op(name), phi1, inp.phi2, inp.grid, a, q1=q1, q2=q2s)
        v.sum().backward()
        results.append((v.detach(), q1.grad, q2s.grad, phi1.grad))
    for x, y in zip(*results):
        torch.testing.assert_close(y, x, rtol=1e-10, atol=1e-12 * float(x.abs().max()))


def test_op_caches_take_and_drop_nothing_while_a_cuda_graph_is_captured(monkeypatch):
    """The ops' caches (index rows, constants, grid geometry, data derived from an SDF) during a CUDA graph capture:
    no entry made (it would live in the graph's pool and dangle once the graph is gone) and none dropped by a full
    cache (a graph holds the entries' raw pointers); outside a capture they fill and start again as before, and
    cached_tensors() lists what a graph keeps alive. (The capture itself is CUDA's: `_warp.capturing` is forced
    here; tests/test_planning_push.py replays a real graph across an eviction on a card.)"""
    from warp_sdf import _inputs, _warp

    grid = ws.Grid((-0.1, -0.1), (0.1, 0.1), (18, 16))
    phi = ws.sdf_box(grid, half_extents=(0.03, 0.02))

    def ops(b):
        q = torch.zeros(b, 3, dtype=torch.float32)
        ws.transform(phi, grid, q)
        ws.collision(phi, phi, grid, q1=q, q2=q)

    caches = (_inputs._INDEX_CACHE, _inputs._CONSTANTS, _warp._GEO, _inputs._DERIVED)
    for c in caches:  # (other tests' entries would hide the misses below; caches refill as needed)
        c.clear()
    ops(13)
    kept = _inputs.cached_tensors()
    assert kept and all(isinstance(t, torch.Tensor) for t in kept)
    before = [dict(c) for c in caches]
    for key in range(_inputs._CACHE_LIMIT - len(_inputs._INDEX_CACHE)):  # full: the next miss would start it again
        _inputs._INDEX_CACHE[("filler", key)] = torch.zeros(1)
    full = dict(_inputs._INDEX_CACHE)
    monkeypatch.setattr(_warp, "capturing", lambda device: True)
    ops(17)  # new batch shapes: misses in the index and constant caches
    assert _inputs._INDEX_CACHE == full and [dict(c) for c in caches[1:]] == before[1:]
    monkeypatch.setattr(_warp, "capturing", lambda device: False)
    ops(17)  # outside a capture: the full cache starts again with the new entry
    assert len(_inputs._INDEX_CACHE) < _inputs._CACHE_LIMIT and ("filler", 0) not in _inputs._INDEX_CACHE
    assert len(_inputs._CONSTANTS) > len(before[1])
