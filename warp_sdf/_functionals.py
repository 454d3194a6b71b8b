"""The pair functionals of paper section 6: ``collision``, ``goal`` and ``contact``, fused with
the poses of their operands (internal; public through :mod:`warp_sdf.ops`). The kernels are
:mod:`warp_sdf.kernels.pairs`."""

from __future__ import annotations

import math

import numpy as np
import torch

from warp_sdf import _warp
from warp_sdf._inputs import (
    PoseCheck,
    broadcast_batches,
    check_grid,
    check_pose,
    check_same_device,
    check_sdf,
    check_sharpness,
    constant,
    derived,
    flat_poses,
    full_box,
    internal_layout,
    leading_shape,
    pose_rows,
    rows_and_index,
    sum_lines,
)
from warp_sdf.grid import Grid

__all__ = ["CULL_EPS", "SEGMENT_NODES", "collision", "contact", "goal"]


#: A node is skipped by the fused collision / goal kernels only when its sigmoid
#: factor is provably below this value (so is its integrand, which is a product
#: with another factor in [0, 1]). A culled sum therefore differs from the full
#: one by less than CULL_EPS * (number of nodes) * cell_volume.
CULL_EPS = 1e-9
_CULL_Z = math.log(1.0 / CULL_EPS - 1.0)  # sigmoid(-z) = CULL_EPS


def _profiles(phi, rows, dims):
    """Per row, the minimum of the SDF over each node slab of each axis: (R, n0 + n1 + n2)."""

    def build():
        vol = rows.detach().reshape(-1, *dims)
        return torch.cat([vol.amin(dim=(2, 3)), vol.amin(dim=(1, 3)), vol.amin(dim=(1, 2))], dim=1).contiguous()

    return derived(phi, "profiles", dims, build)


#: Nodes per work row of the fused kernels, per device type: each grid line is cut into runs
#: of about this many nodes so that a batch keeps enough threads in flight on a GPU; on the
#: CPU (absent here) a line is one row.
SEGMENT_NODES = {"cuda": 32}

class _Pair:
    """Validated, flattened operands of a pair functional, and the culling boxes of the fused path."""

    def __init__(self, phi1, phi2, grid, q1, q2, names, validate=True):
        n1, n2 = names
        check_grid(grid)
        check_sdf(grid, phi1, n1)
        check_sdf(grid, phi2, n2)
        if phi1.dtype != phi2.dtype:
            raise TypeError(f"{n1} and {n2} must have the same dtype, got {phi1.dtype} and {phi2.dtype}")
        if q1 is not None:
            check_pose(q1, grid, "q1")
        if q2 is not None:
            check_pose(q2, grid, "q2")
        check_same_device(**{n1: phi1, n2: phi2, "q1": q1, "q2": q2})
        shapes = {n1: leading_shape(phi1, grid.dim), n2: leading_shape(phi2, grid.dim)}
        shapes.update({n: leading_shape(q, 1) for n, q in (("q1", q1), ("q2", q2)) if q is not None})
        self.batch = broadcast_batches(**shapes)
        self.B = math.prod(self.batch)
        self.grid = grid
        self.phi = (phi1, phi2)
        self.dtype, self.device = phi1.dtype, phi1.device
        self.rows1, self.idx1 = rows_and_index(phi1, grid, self.batch)
        self.rows2, self.idx2 = rows_and_index(phi2, grid, self.batch)
        self.rows1, self.rows2 = self.rows1.contiguous(), self.rows2.contiguous()
        P = grid.pose_size()
        self.q1 = flat_poses(q1, self.dtype, self.batch, P) if q1 is not None else None
        self.q2 = flat_poses(q2, self.dtype, self.batch, P) if q2 is not None else None
        posed = [(n, q) for n, q in (("q1", self.q1), ("q2", self.q2)) if q is not None]
        rows, self.check = [], PoseCheck(None, ())
        if posed:
            rows, self.check = pose_rows(grid, [n for n, _ in posed], *[q.detach() for _, q in posed],
                                         validate=validate)
        got = dict(zip([n for n, _ in posed], rows))
        self.pose1, self.pose2 = got.get("q1"), got.get("q2")
        self.dims, geo = internal_layout(grid)
        self.geo = _warp.geo_array(geo, phi1)
        self._dummy_pose = constant("pose", (1, 12), 0.0, self.device, self.dtype)

    def operand(self, which):
        """(rows, idx, pose-or-dummy, posed flag) of operand 1 or 2, as the kernels take them."""
        rows, idx, pose = (self.rows1, self.idx1, self.pose1) if which == 1 else (self.rows2, self.idx2, self.pose2)
        return [rows, idx, pose if pose is not None else self._dummy_pose, int(pose is not None)]

    def full_box(self):
        """(B, 6) node box of the whole grid (cached, read-only)."""
        return full_box(self.B, self.dims, self.device)

    def support(self, which, culled):
        """(min profiles or a placeholder, idx, pose-or-dummy) of operand ``which``, as the
        box-shrinking kernels take them."""
        rows, idx, pose, _ = self.operand(which)
        prof = _profiles(self.phi[which - 1], rows, self.dims) if culled else \
            constant("profile", (1, 1), 0.0, self.device, self.dtype)
        return [prof, idx, pose]

    def cull(self, threshold1=None, threshold2=None, skip=float("inf")):
        """The (box, :class:`_Cull`) of the fused path: the grid shrunk (one ``box_kernel``
        launch) to where posed operand 1 can be below ``threshold1`` and operand 2 below
        ``threshold2`` (floats, (B,) tensors or None for no culling on that operand), and
        their body-frame boxes for per-line clipping. See ``shrink_to_support`` for why
        nothing that could pass is dropped."""
        if threshold1 is None and threshold2 is None:
            return self.full_box(), _Cull(self, skip=skip)
        box = torch.empty((self.B, 6), device=self.device, dtype=torch.int32)
        body = torch.empty((2, self.B, 6), device=self.device, dtype=self.dtype)
        args = []
        for which, thr in ((1, threshold1), (2, threshold2)):
            if thr is None:
                args += [*self.support(which, False), constant("threshold", (1,), 0.0, self.device, self.dtype), 0]
                continue
            if not self.operand(which)[3]:
                raise AssertionError("culling needs a posed operand")
            if isinstance(thr, torch.Tensor):
                thr = thr.detach().to(self.dtype).contiguous()
            else:
                thr = constant("threshold", (self.B,), thr, self.device, self.dtype)
            args += [*self.support(which, True), thr, 1]
        if self.B:
            _warp.launch(
                _warp.kernels().box_kernel, self.B,
                [*args, self.geo, _warp.wp().vec3i(*self.dims), box, body], self.device,
            )
        return box, _Cull(self, body, int(threshold1 is not None), int(threshold2 is not None), skip)

    def segments(self, stride=1):
        """Work rows per grid line (``pair_line``): runs of about ``SEGMENT_NODES`` nodes on the
        device types that list it, else 1 (the whole line)."""
        per = SEGMENT_NODES.get(self.device.type)
        if not per:
            return 1
        return max(1, -(-(-(-self.dims[2] // stride)) // per))

    def line_count(self, box, stride=1, segs=1):
        """Threads (work rows) per item: the exact maximum on the CPU, the whole grid on CUDA
        (no host sync)."""
        if box.device.type == "cpu":
            if box.shape[0] == 0:
                return 1
            b = box.numpy()
            ni = np.maximum((b[:, 1] - b[:, 0] + stride - 1) // stride, 0)
            nj = np.maximum((b[:, 3] - b[:, 2] + stride - 1) // stride, 0)
            return max(int((ni * nj).max()), 1) * segs
        return -(-self.dims[0] // stride) * -(-self.dims[1] // stride) * segs


class _Cull:
    """Where the kernels may skip work: per-item body boxes of the posed operands (clip each
    grid line to them; ``body`` is (2, B, 6)) and a value above which operand 1 makes the
    integrand negligible."""

    def __init__(self, pair, body=None, cull1=0, cull2=0, skip=float("inf")):
        self.body = body if body is not None else constant("body", (2, 1, 6), 0.0, pair.device, pair.dtype)
        self.cull1, self.cull2 = int(cull1), int(cull2)
        self.skip = min(float(skip), 1e30)

    def args(self):
        return [self.body, self.cull1, self.cull2]


class _Integrate(torch.autograd.Function):
    """Value and pose gradient in one pass; backward rescales them and launches the phi adjoint."""

    @staticmethod
    def forward(ctx, rows1, rows2, qf1, qf2, pair, box, cull, mode, sharpness, scale, pre=None):
        ctx.save_for_backward(box)
        ctx.pair, ctx.cull, ctx.mode, ctx.sharpness, ctx.scale = pair, cull, mode, sharpness, scale
        if pre is not None:  # value and pose gradients already computed (contact's exact pass)
            value, ctx.g1, ctx.g2 = pre
            return value
        wp = _warp.wp()
        K = _warp.kernels()
        B = pair.B
        want1 = qf1 is not None and ctx.needs_input_grad[2]
        want2 = qf2 is not None and ctx.needs_input_grad[3]
        want_pose = want1 or want2
        segs = pair.segments()
        lines = pair.line_count(box, 1, segs)
        # every work row of each item's box is written by the kernel (zeros where clipped away)
        partial = torch.empty((B, lines, 25 if want_pose else 1), device=pair.device, dtype=pair.dtype)
        if B > 0:
            _warp.launch(
                K.integrate_pair_kernel,
                (B, lines),
                [
                    *pair.operand(1), *pair.operand(2), pair.geo, wp.vec3i(*pair.dims), box, segs, *cull.args(),
                    int(mode), _warp.scalar(sharpness, pair.dtype), _warp.scalar(cull.skip, pair.dtype),
                    int(want_pose), partial,
                ],
                pair.device,
            )
        grads = [(qf1.detach(), pair.pose1, 1) if want1 else None, (qf2.detach(), pair.pose2, 13) if want2 else None]
        value, ctx.g1, ctx.g2 = sum_lines(partial, box, segs, 0, grads, pair.grid.dim == 3, scale, pair.dtype,
                                           pair.device)
        return value

    @staticmethod
    def backward(ctx, grad_value):
        wp = _warp.wp()
        K = _warp.kernels()
        (box,) = ctx.saved_tensors
        pair = ctx.pair
        grad_value = grad_value.contiguous()
        want1, want2 = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        grad_rows1 = grad_rows2 = None
        if (want1 or want2) and pair.B > 0:
            g1 = torch.zeros_like(pair.rows1) if want1 else pair.rows1.new_zeros((1, 1))
            g2 = torch.zeros_like(pair.rows2) if want2 else pair.rows2.new_zeros((1, 1))
            gv = (grad_value * ctx.scale).to(pair.dtype).contiguous()
            segs = pair.segments()
            _warp.launch(
                K.integrate_pair_backward_kernel,
                (pair.B, pair.line_count(box, 1, segs)),
                [
                    *pair.operand(1), *pair.operand(2), pair.geo, wp.vec3i(*pair.dims), box, segs, *ctx.cull.args(),
                    int(ctx.mode), _warp.scalar(ctx.sharpness, pair.dtype), _warp.scalar(ctx.cull.skip, pair.dtype),
                    gv, int(want1), int(want2), g1, g2,
                ],
                pair.device,
            )
            grad_rows1 = g1 if want1 else None
            grad_rows2 = g2 if want2 else None
        gp1 = grad_value[:, None] * ctx.g1 if ctx.g1 is not None and ctx.needs_input_grad[2] else None
        gp2 = grad_value[:, None] * ctx.g2 if ctx.g2 is not None and ctx.needs_input_grad[3] else None
        return grad_rows1, grad_rows2, gp1, gp2, None, None, None, None, None, None, None


def _integral(mode, phi1, phi2, grid, sharpness, q1, q2, names, validate):
    """collision (``mode`` = ``kernels.MODE_COLLISION``) or goal (``MODE_GOAL``), fused."""
    a = check_sharpness(sharpness, grid)
    pair = _Pair(phi1, phi2, grid, q1, q2, names, validate)
    # Cull on the posed operands: where phi_i' >= delta its sigmoid factor is < CULL_EPS.
    # (Not on a posed goal region: its factor sigmoid(a phi_goal) is ~1 outside it.)
    delta = _CULL_Z / a
    thr1 = delta if q1 is not None else None
    thr2 = delta if q2 is not None and mode == _warp.kernels().MODE_COLLISION else None
    box, cull = pair.cull(thr1, thr2, skip=delta if q1 is not None or q2 is not None else float("inf"))
    value = _Integrate.apply(pair.rows1, pair.rows2, pair.q1, pair.q2, pair, box, cull, mode, a, grid.cell_volume)
    pair.check()
    return value if value.shape == pair.batch else value.reshape(pair.batch)


def collision(phi1, phi2, grid: Grid, sharpness=None, q1=None, q2=None, validate: bool = True) -> torch.Tensor:
    """Pair collision H_coll (paper eq. 7): ``cell_volume * sum_x sigmoid(-a phi1'(x)) sigmoid(-a phi2'(x))``.

    ``phi_i' = T(q_i)[phi_i]`` when ``q_i`` is given (posed inside the kernel,
    nothing materialised), else ``phi_i``. With a pose, the kernel visits only
    the box of nodes where that operand's sigmoid can exceed :data:`CULL_EPS`.

    Backward: value and ``d/dR, d/dr`` of each pose come from the forward launch
    (fused value + gradient, line sums without atomics) and backward only
    rescales them; gradients to ``phi1``/``phi2`` come from an adjoint launch
    over the same box that scatters through the interpolation weights.
    Differentiable in ``phi1``, ``phi2``, ``q1``, ``q2``.

    Args:
        phi1, phi2: ``(*B, *grid.shape)`` SDFs [m] (broadcast against each other and the poses).
        grid: the grid of both SDFs.
        sharpness: sigmoid slope a [1/m], > 0; default ``4 / min(grid.spacing)``.
        q1, q2: optional poses ``(*B, 3|7)`` applied to phi1 / phi2.
        validate: check the pose values as :func:`~warp_sdf.ops.transform` does (one host
            sync per call); ``False`` skips the check for poses checked once before.
    Returns:
        ``(*B,)`` overlap [m^2 in 2D, m^3 in 3D].
    """
    return _integral(_warp.kernels().MODE_COLLISION, phi1, phi2, grid, sharpness, q1, q2, ("phi1", "phi2"), validate)


def goal(phi1, phi_goal, grid: Grid, sharpness=None, q1=None, q2=None, validate: bool = True) -> torch.Tensor:
    """Goal region H_g (paper eq. 8): ``cell_volume * sum_x sigmoid(-a phi1'(x)) sigmoid(a phi_goal'(x))``.

    The part of the object outside the goal region. ``q2`` poses the goal
    region. The fused path culls on the object (``q1``) only. Backward as in
    :func:`collision`.

    Args:
        phi1: ``(*B, *grid.shape)`` object SDF [m].
        phi_goal: ``(*B, *grid.shape)`` goal-region SDF [m].
        sharpness: sigmoid slope a [1/m], > 0; default ``4 / min(grid.spacing)``.
        q1, q2: optional poses of the object / the goal region.
        validate: check the pose values as :func:`~warp_sdf.ops.transform` does (one host
            sync per call); ``False`` skips the check for poses checked once before.
    Returns:
        ``(*B,)`` [m^2 in 2D, m^3 in 3D].
    """
    return _integral(_warp.kernels().MODE_GOAL, phi1, phi_goal, grid, sharpness, q1, q2, ("phi1", "phi_goal"),
                     validate)


def contact(phi1, phi2, grid: Grid, q1=None, q2=None, validate: bool = True) -> torch.Tensor:
    """Point of contact H_PoC (paper eq. 9): ``min_x |phi1'(x)| + |phi2'(x)|`` over the grid nodes.

    A hard minimum. Its gradient is the gradient of the minimising node's term
    ``|phi1'(x*)| + |phi2'(x*)|`` (exact wherever the minimiser is unique, which
    is almost everywhere; at ties the smallest node index among the minima is taken). The
    search runs in Warp without gradients; on the fused path a stride-4 pass gives an
    upper bound U and the exact pass then visits only the box where both
    ``phi_i' <= U`` can hold. The exact pass's reduction kernel also evaluates the
    value and the pose gradients at x*; gradients to ``phi1``/``phi2`` come from the
    adjoint launch of :func:`collision` over the one-node box. Differentiable in
    ``phi1``, ``phi2``, ``q1``, ``q2``.

    Args:
        phi1, phi2: ``(*B, *grid.shape)`` SDFs [m].
        q1, q2: optional poses ``(*B, 3|7)``.
        validate: check the pose values as :func:`~warp_sdf.ops.transform` does (one host
            sync per call); ``False`` skips the check for poses checked once before.
    Returns:
        ``(*B,)`` [m].
    """
    pair = _Pair(phi1, phi2, grid, q1, q2, ("phi1", "phi2"), validate)
    box, cull = pair.full_box(), _Cull(pair)
    if q1 is not None or q2 is not None:
        # stride-4 pass: an upper bound U (+ rounding slack), and the box where both can be <= U
        box, cull = _min_bound(pair, box, stride=4)
    pre, node_box = _min_node(pair, box, cull)
    value = _Integrate.apply(pair.rows1, pair.rows2, pair.q1, pair.q2, pair, node_box, _Cull(pair),
                             _warp.kernels().MODE_CONTACT, 1.0, 1.0, pre)
    pair.check()
    return value if value.shape == pair.batch else value.reshape(pair.batch)


def _min_rows(pair, box, cull, stride, segs):
    """Per work row of box (every stride-th node), the min of |phi1'| + |phi2'| and its node."""
    lines = pair.line_count(box, stride, segs)
    line_min = torch.empty((pair.B, lines), device=pair.device, dtype=pair.dtype)  # every box row is written
    line_arg = torch.empty((pair.B, lines), device=pair.device, dtype=torch.int32)
    _warp.launch(
        _warp.kernels().min_pair_kernel,
        (pair.B, lines),
        [*pair.operand(1), *pair.operand(2), pair.geo, _warp.wp().vec3i(*pair.dims), box, segs, *cull.args(),
         int(stride), line_min, line_arg],
        pair.device,
    )
    return line_min, line_arg


def _min_bound(pair, box, stride):
    """Contact's coarse pass: the bound U over every stride-th node of box and the (box, cull)
    where posed operands can be <= U, in two launches (``min_pair_kernel``, ``min_bound_kernel``)."""
    out = torch.empty((pair.B, 6), device=pair.device, dtype=torch.int32)
    body = torch.empty((2, pair.B, 6), device=pair.device, dtype=pair.dtype)
    if pair.B == 0:
        return out, _Cull(pair)
    segs = pair.segments(stride)
    line_min, line_arg = _min_rows(pair, box, _Cull(pair), stride, segs)
    args = []
    for which in (1, 2):
        posed = pair.operand(which)[3]
        args += [*pair.support(which, bool(posed)), posed]
    slack = 1e-5 * max(pair.grid.spacing)
    _warp.launch(
        _warp.kernels().min_bound_kernel, pair.B,
        [line_min, line_arg, box, int(stride), segs, _warp.scalar(slack, pair.dtype), _warp.scalar(1e-6, pair.dtype),
         *args, pair.geo, _warp.wp().vec3i(*pair.dims), out, body],
        pair.device, tiled=True,
    )
    return out, _Cull(pair, body, pair.operand(1)[3], pair.operand(2)[3])


def _min_node(pair, box, cull):
    """Contact's exact pass over box: ((value, dq1, dq2), node box of the argmin) per item, in two
    launches (``min_pair_kernel``, ``min_node_kernel``); dq_i is None for an unposed operand."""
    node_box = torch.empty((pair.B, 6), device=pair.device, dtype=torch.int32)
    value = torch.empty(pair.B, device=pair.device, dtype=pair.dtype)
    dqs, args = [], []
    for q, pose in ((pair.q1, pair.pose1), (pair.q2, pair.pose2)):
        if q is None:
            dqs.append(None)
            args += [constant("q", (1, 7), 0.0, pair.device, pair.dtype), 0]
        else:
            dqs.append(torch.empty_like(q))
            args += [q.detach(), 1]
    if pair.B:
        segs = pair.segments()
        line_min, line_arg = _min_rows(pair, box, cull, 1, segs)
        dummy = constant("dq", (1, 7), 0.0, pair.device, pair.dtype)
        _warp.launch(
            _warp.kernels().min_node_kernel, pair.B,
            [line_min, line_arg, box, segs, *pair.operand(1), *pair.operand(2), pair.geo,
             _warp.wp().vec3i(*pair.dims), *args, int(pair.grid.dim == 3), node_box, value,
             dqs[0] if dqs[0] is not None else dummy, dqs[1] if dqs[1] is not None else dummy],
            pair.device, tiled=True,
        )
    return (value, dqs[0], dqs[1]), node_box
