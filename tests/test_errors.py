"""Bad input raises a clear ValueError / TypeError whose message names the argument,
never a crash or a silent wrong answer."""

from __future__ import annotations

import math

import pytest
import torch
import trimesh

import warp_sdf as ws
from warp_sdf import reference as R


def _op(name):
    """The public op ``ws.<name>``; a missing one fails the test (a removed API must not pass as a skip)."""
    return getattr(ws, name)


G2 = R.make_grid((12, 14), skew=True)
G3 = R.make_grid((6, 7, 8), skew=True)
BAD = (ValueError, TypeError)


def _inputs(grid, device):
    inp = R.make_inputs(grid.shape, batch=(2,), seed=1, skew=True, dtype=torch.float32, device=device)
    return inp.phi1, inp.phi2, inp.q1, inp.q2


def _bad_poses(grid, device):
    """(label, pose) pairs that must be rejected on this grid."""
    good = R.random_poses(grid, (2,), torch.Generator().manual_seed(2), dtype=torch.float32, device=device)
    wrong_size = torch.zeros(2, 7 if grid.dim == 2 else 3, device=device) + 0.1
    nan, inf = good.clone(), good.clone()
    nan[1, 0] = math.nan
    inf[0, -1] = math.inf
    cases = [("wrong size", wrong_size), ("nan", nan), ("inf", inf)]
    if grid.dim == 3:
        zero_quat = good.clone()
        zero_quat[1, 3:] = 0.0
        cases.append(("zero quaternion", zero_quat))
        nan_quat = good.clone()
        nan_quat[0, 4] = math.nan
        cases.append(("nan quaternion", nan_quat))
    else:
        nan_theta = good.clone()
        nan_theta[0, 2] = math.nan
        cases.append(("nan angle", nan_theta))
    return cases


# --------------------------------------------------------------------------- transform
@pytest.mark.parametrize("grid", [G2, G3], ids=["2d", "3d"])
def test_transform_bad_pose(device, grid):
    transform = _op("transform")
    phi = _inputs(grid, device)[0]
    for label, q in _bad_poses(grid, device):
        with pytest.raises(BAD, match=r"\bq\b"):
            transform(phi, grid, q)
        # also when q needs no gradient / when it does
        with pytest.raises(BAD, match=r"\bq\b"):
            transform(phi, grid, q.clone().requires_grad_(True))


@pytest.mark.parametrize("grid", [G2, G3], ids=["2d", "3d"])
def test_bad_pose_checks_stay_right_over_many_calls(device, grid):
    """An op reads its pose flags after it has queued its kernels (on CUDA through pinned
    slots that are reused in turn): every bad call raises, and good calls in between give
    the same values as before, for more calls than there are slots."""
    from warp_sdf import _inputs as inputs_mod

    phi, phi2, q, q2 = _inputs(grid, device)
    want_t = ws.transform(phi, grid, q)
    want_c = ws.collision(phi, phi2, grid, q1=q, q2=q2)
    bad = dict(_bad_poses(grid, device))["nan"]
    for _ in range(inputs_mod.PoseCheck._RING + 6):
        with pytest.raises(ValueError, match=r"\bq\b"):
            ws.transform(phi, grid, bad)
        with pytest.raises(ValueError, match=r"\bq2\b"):
            ws.collision(phi, phi2, grid, q1=q, q2=bad)
        assert torch.equal(ws.transform(phi, grid, q), want_t)
    assert torch.equal(ws.collision(phi, phi2, grid, q1=q, q2=q2), want_c)


def _posed_calls(grid, phi, phi2):
    """name -> op(q1, q2) for every op that takes poses; ``validate`` passed through."""
    a = 4.0 / min(grid.spacing)
    return {
        "transform": lambda q1, q2, **kw: ws.transform(phi, grid, q1, **kw),
        "collision": lambda q1, q2, **kw: ws.collision(phi, phi2, grid, sharpness=a, q1=q1, q2=q2, **kw),
        "goal": lambda q1, q2, **kw: ws.goal(phi, phi2, grid, sharpness=a, q1=q1, q2=q2, **kw),
        "contact": lambda q1, q2, **kw: ws.contact(phi, phi2, grid, q1=q1, q2=q2, **kw),
    }


@pytest.mark.parametrize("grid", [G2, G3], ids=["2d", "3d"])
def test_validate_false_gives_identical_values_and_gradients(device, grid):
    """``validate=False`` only skips reading the pose flags: on good poses every op gives the
    same values and the same gradients (phi and both poses) bit for bit, while the default
    still raises for a bad pose, and an unchecked bad pose is computed at the identity."""
    phi, phi2, q1, q2 = _inputs(grid, device)
    phi = phi.double()
    phi2 = phi2.double()
    q1, q2 = q1.double(), q2.double()
    bad = dict(_bad_poses(grid, device))["nan"].double()
    ident = torch.zeros_like(q1)
    if grid.dim == 3:
        ident[:, 6] = 1.0
    for name in ("transform", "collision", "goal", "contact"):
        results = []
        for validate in (True, False):
            p = phi.clone().requires_grad_(True)
            a, b = q1.clone().requires_grad_(True), q2.clone().requires_grad_(True)
            call = _posed_calls(grid, p, phi2)[name]
            v = call(a, b, validate=validate)
            w = torch.linspace(1.0, 2.0, v.numel(), dtype=v.dtype, device=device).reshape(v.shape)
            (v * w).sum().backward()
            results.append((v.detach(), p.grad, a.grad, b.grad if name != "transform" else torch.zeros(1)))
        for x, y in zip(*results):
            assert torch.equal(x, y), name
        calls = _posed_calls(grid, phi, phi2)
        with pytest.raises(ValueError, match=r"\bq1?\b"):
            calls[name](bad, q2)
        # unchecked, the NaN pose (item 1) is computed at the identity, the good item as before
        unchecked = calls[name](bad, q2, validate=False)
        fixed = bad.clone()
        fixed[1] = ident[1]
        assert torch.equal(unchecked, calls[name](fixed, q2)), name


def test_slot_ring_never_shares_a_pending_slot():
    """The pinned flag slots of the deferred pose checks (``_inputs.SlotRing``): a slot is never
    handed to two pending checks, however many are pending; released slots come back."""
    from warp_sdf import _inputs as inputs_mod

    made = []
    ring = inputs_mod.SlotRing(2, lambda: made.append(object()) or made[-1])
    taken = [ring.acquire() for _ in range(4)]
    slots = [s for _, s in taken]
    assert len({id(s) for s in slots}) == 4  # two from the ring, two fresh
    assert [i is None for i, _ in taken] == [False, False, True, True]
    ring.release(taken[0][0])
    i, s = ring.acquire()
    assert i == taken[0][0] and s is slots[0]
    for i, _ in taken[1:]:
        ring.release(i)


def test_sdf_dtype_must_be_a_kernel_dtype(device):
    phi, phi2, q, q2 = _inputs(G2, device)
    for bad in (torch.float16, torch.bfloat16):
        with pytest.raises(TypeError, match=r"\bphi\b.*float32 or float64"):
            ws.transform(phi.to(bad), G2, q)
        with pytest.raises(TypeError, match=r"phi1.*float32 or float64"):
            ws.collision(phi.to(bad), phi2.to(bad), G2, q1=q)


@pytest.mark.parametrize("grid", [G2, G3], ids=["2d", "3d"])
def test_bad_pose_rows_are_identity(device, grid):
    """Kernels launched before the flags are read see the identity for a bad pose, not its
    NaN / infinite / unnormalisable values, so their indices stay in bounds."""
    from warp_sdf import _inputs as inputs_mod

    eye = torch.tensor([1.0, 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0], device=device)
    for label, q in _bad_poses(grid, device):
        if label == "wrong size":
            continue
        (rows,), check = inputs_mod.pose_rows(grid, ["q"], q)
        bad_rows = ~torch.isfinite(q).all(-1)
        if grid.dim == 3:
            bad_rows |= q[:, 3:].abs().sum(-1) == 0
        assert bad_rows.any(), label
        assert torch.equal(rows[bad_rows], eye.expand(int(bad_rows.sum()), 12)), label
        assert torch.isfinite(rows).all(), label
        with pytest.raises(ValueError, match=r"\bq\b"):
            check()


@pytest.mark.parametrize("grid", [G2, G3], ids=["2d", "3d"])
def test_transform_bad_phi(device, grid):
    transform = _op("transform")
    phi, _, q, _ = _inputs(grid, device)
    wrong_shape = torch.rand(2, *[n + 1 for n in grid.shape], device=device)
    transposed = phi.transpose(-1, -2).contiguous()
    too_few_dims = torch.rand(grid.shape[1:], device=device)
    for bad in (wrong_shape, transposed, too_few_dims):
        with pytest.raises(BAD, match=r"\bphi\b"):
            transform(bad, grid, q)
    with pytest.raises(TypeError, match=r"\bphi\b"):
        transform(phi.cpu().numpy(), grid, q)
    with pytest.raises(TypeError, match=r"\bphi\b"):
        transform(phi.to(torch.int32), grid, q)


def test_transform_unbroadcastable_batches(device):
    transform = _op("transform")
    phi, _, _, _ = _inputs(G2, device)  # batch (2,)
    q = R.random_poses(G2, (3,), torch.Generator().manual_seed(3), dtype=torch.float32, device=device)
    with pytest.raises(BAD, match=r"\bphi\b|\bq\b"):
        transform(phi, G2, q)


def test_transform_mixed_devices_meta():
    """A tensor on another device (here torch's 'meta' device, present on every machine)."""
    transform = _op("transform")
    phi, _, q, _ = _inputs(G2, "cpu")
    with pytest.raises(BAD, match=r"\bphi\b|\bq\b"):
        transform(phi.to("meta"), G2, q)
    with pytest.raises(BAD, match=r"\bphi\b|\bq\b"):
        transform(phi, G2, q.to("meta"))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device for a second device")
def test_mixed_devices_cuda():
    transform, collision = _op("transform"), _op("collision")
    phi1, phi2, q1, q2 = _inputs(G2, "cpu")
    with pytest.raises(BAD, match=r"\bphi\b|\bq\b"):
        transform(phi1.cuda(), G2, q1)
    with pytest.raises(BAD, match=r"\bphi\b|\bq\b"):
        transform(phi1, G2, q1.cuda())
    with pytest.raises(BAD, match=r"phi1|phi2"):
        collision(phi1.cuda(), phi2, G2)
    with pytest.raises(BAD, match=r"q1|q2|phi1|phi2"):
        collision(phi1, phi2, G2, q1=q1.cuda())


# --------------------------------------------------------------------------- functionals
FUNCS = ["collision", "goal", "contact"]
SECOND = {"collision": "phi2", "goal": "phi_goal", "contact": "phi2"}


def _call(name, fn, phi1, phi2, grid, q1=None, q2=None, **kw):
    return fn(phi1, phi2, grid, q1=q1, q2=q2, **kw)


@pytest.mark.parametrize("name", FUNCS)
@pytest.mark.parametrize("grid", [G2, G3], ids=["2d", "3d"])
def test_functional_bad_pose(device, name, grid):
    fn = _op(name)
    phi1, phi2, q1, q2 = _inputs(grid, device)
    for label, q in _bad_poses(grid, device):
        with pytest.raises(BAD, match=r"\bq1\b"):
            _call(name, fn, phi1, phi2, grid, q1=q, q2=q2)
        with pytest.raises(BAD, match=r"\bq2\b"):
            _call(name, fn, phi1, phi2, grid, q1=q1, q2=q)
        with pytest.raises(BAD, match=r"\bq2\b"):
            _call(name, fn, phi1, phi2, grid, q2=q.clone().requires_grad_(True))


@pytest.mark.parametrize("name", FUNCS)
def test_functional_bad_phi(device, name):
    fn = _op(name)
    phi1, phi2, q1, q2 = _inputs(G2, device)
    wrong = torch.rand(2, 13, 14, device=device)
    with pytest.raises(BAD, match=r"\bphi1\b"):
        fn(wrong, phi2, G2)
    with pytest.raises(BAD, match=rf"\b{SECOND[name]}\b"):
        fn(phi1, wrong, G2)
    with pytest.raises(BAD, match=r"\bphi1\b"):
        fn(wrong, phi2, G2, q1=q1, q2=q2)  # fused path too
    with pytest.raises(BAD, match=rf"\b{SECOND[name]}\b"):
        fn(phi1, wrong.transpose(-1, -2), G2, q1=q1, q2=q2)
    phi3 = _inputs(G3, device)[0]
    with pytest.raises(BAD, match=r"\bphi1\b|\bphi2\b|\bphi_goal\b"):
        fn(phi3, phi3, G2)


@pytest.mark.parametrize("name", FUNCS)
def test_functional_mixed_devices_meta(name):
    fn = _op(name)
    phi1, phi2, q1, q2 = _inputs(G2, "cpu")
    with pytest.raises(BAD, match=r"phi1|phi2|phi_goal"):
        fn(phi1, phi2.to("meta"), G2)
    with pytest.raises(BAD, match=r"q1|q2|phi1|phi2|phi_goal"):
        fn(phi1, phi2, G2, q1=q1.to("meta"))


@pytest.mark.parametrize("name", ["collision", "goal"])
@pytest.mark.parametrize("sharpness", [0.0, -3.0, math.nan, torch.tensor(-1.0)])
def test_non_positive_sharpness(device, name, sharpness):
    fn = _op(name)
    phi1, phi2, q1, q2 = _inputs(G2, device)
    with pytest.raises(BAD, match="sharpness"):
        fn(phi1, phi2, G2, sharpness=sharpness)
    with pytest.raises(BAD, match="sharpness"):
        fn(phi1, phi2, G2, sharpness=sharpness, q1=q1, q2=q2)


@pytest.mark.parametrize("name", ["collision", "goal"])
def test_non_numeric_sharpness(device, name):
    fn = _op(name)
    phi1, phi2, _, _ = _inputs(G2, device)
    with pytest.raises(BAD, match="sharpness"):
        fn(phi1, phi2, G2, sharpness="sharp")


# --------------------------------------------------------------------------- meshes
def test_sdf_mesh_empty(device):
    sdf_mesh = _op("sdf_mesh")
    with pytest.raises(ValueError, match="mesh"):
        sdf_mesh(G3, trimesh.Trimesh(), device=device)
    with pytest.raises(ValueError, match="mesh"):
        sdf_mesh(G2, trimesh.Trimesh(vertices=[[0, 0, 0], [1, 0, 0], [0, 1, 0]], faces=[]), device=device)


def test_sdf_mesh_not_a_mesh(device):
    sdf_mesh = _op("sdf_mesh")
    with pytest.raises(TypeError, match="mesh"):
        sdf_mesh(G3, [[0, 0, 0], [1, 0, 0], [0, 1, 0]], device=device)


@pytest.mark.parametrize("name", FUNCS)
def test_functional_unbroadcastable_batches(device, name):
    """Batch shapes that do not broadcast (phi1 (2,) with phi2 (3,), or phi (2,) with q1 (3,))."""
    fn = _op(name)
    phi1, phi2, q1, _ = _inputs(G2, device)  # batch (2,)
    other = R.make_inputs(G2.shape, batch=(3,), seed=4, skew=True, dtype=torch.float32, device=device)
    with pytest.raises(BAD, match=rf"phi1|{SECOND[name]}"):
        fn(phi1, other.phi2, G2)
    with pytest.raises(BAD, match=rf"q1|phi1|{SECOND[name]}"):
        fn(phi1, phi2, G2, q1=other.q1)
