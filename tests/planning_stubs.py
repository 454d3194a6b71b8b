"""Test-only stand-ins for the learned pushing model (never used by shipped code).

:class:`PushAlongStub` is an analytic quasi-static pushing model computed from the SDFs
alone, as a learned model would be: the pusher's displacement d is the change of its
soft centroid; its penetration into the object before the step is ``-gap`` with
``gap`` a soft minimum of ``phi1_{t-1} + phi2_t`` (about the signed distance between the
object before the step and the pusher after it); the object is translated along d by
that penetration (smoothed), so that the pusher ends touching it. No rotation, no
dragging: a pusher moving past the object tangentially does not move it.
Translation-equivariant and differentiable in its inputs.
"""

from __future__ import annotations

import torch
from torch.nn import functional as F


class PushAlongStub:
    """phi1_t(x) = phi1_{t-1}(x - s u): s the smoothed penetration of the pusher at t into the object at t-1,
    u the unit vector from the pusher's centroid to the object's.

    Args:
        grid: the 2D grid of the SDFs (node-centred).
        tau: soft-minimum temperature [m].
        width: smoothing of max(0, penetration) [m].
    """

    def __init__(self, grid, tau: float = 1e-3, width: float = 1e-3):
        self.grid = grid
        self.tau, self.width = tau, width
        self.calls = 0
        self.samples = 0
        self._const = {}  # (dtype, device) -> _constants

    def _centroid(self, phi):
        a = 4.0 / min(self.grid.spacing)
        w = torch.sigmoid(-a * phi)
        pts = self._constants(phi.dtype, phi.device)[0]
        return (w[..., None] * pts).sum((1, 2)) / w.sum((1, 2))[:, None]

    def _constants(self, dtype, device):
        """The grid's nodes (H, W, 2) ([i, j] = (x_i, y_j)) and its corners on ``device``, made once (a tensor made
        from host values at every call is a host-to-device copy, which a CUDA graph capture refuses)."""
        key = (dtype, str(device))
        cache = self._const
        if key not in cache:
            cache[key] = (self.grid.points(device=device, dtype=dtype),
                          torch.tensor(self.grid.lo, dtype=dtype, device=device),
                          torch.tensor(self.grid.hi, dtype=dtype, device=device))
        return cache[key]

    def gap(self, phi1_prev, phi2):
        """(B,) soft minimum of phi1_prev + phi2 [m]: about their signed distance."""
        s = (phi1_prev + phi2).flatten(1)
        return -self.tau * torch.logsumexp(-s / self.tau, dim=1)

    def __call__(self, phi1_prev, phi2_prev, phi2):
        self.calls += 1
        self.samples += phi1_prev.shape[0]
        u = self._centroid(phi1_prev) - self._centroid(phi2)
        depth = self.width * F.softplus(-self.gap(phi1_prev, phi2) / self.width)
        shift = depth[:, None] * u / (u.norm(dim=1, keepdim=True) + 1e-6)  # (B, 2)
        pts, lo, hi = self._constants(phi1_prev.dtype, phi1_prev.device)
        src = pts[None] - shift[:, None, None, :]
        u = 2 * (src - lo) / (hi - lo) - 1  # (B, H, W, 2) in [-1, 1] per axis (x, y)
        # grid_sample indexes (width, height) = (last axis, first axis) = (y, x)
        g = torch.stack([u[..., 1], u[..., 0]], dim=-1)
        out = F.grid_sample(phi1_prev[:, None], g, mode="bilinear", padding_mode="border", align_corners=True)[:, 0]
        # outside the grid the SDF continues as phi(clamp(p)) + |p - clamp(p)| (the grid convention)
        outside = (src - torch.minimum(torch.maximum(src, lo), hi)).norm(dim=-1)
        return out + outside


class HangTargetStub(torch.nn.Module):
    """A stand-in for the hang success model: success where the mug's soft centroid is near ``target``.

    ``logit = gain * (1 - |c - target|^2 / radius^2)``, ``c`` the centroid of
    ``sigmoid(-phi_mug / 5 mm)`` over the (centred) grid nodes: differentiable in the mug's
    pose through the rendered SDF, like the CNN, and blind to the hook (the planner's
    H_coll keeps the mug off it).
    """

    representation = "sdf"

    def __init__(self, grid, target, radius: float = 0.02, gain: float = 4.0):
        super().__init__()
        self.register_buffer("points", grid.points())
        self.register_buffer("target", torch.as_tensor(target, dtype=torch.float32))
        self.radius, self.gain = radius, gain

    def forward(self, inputs):
        phi = inputs["mug_sdf"]
        w = torch.sigmoid(-phi / 0.005)
        c = (w[..., None] * self.points).sum((1, 2, 3)) / w.sum((1, 2, 3))[:, None]
        d2 = ((c - self.target) ** 2).sum(-1)
        return self.gain * (1.0 - d2 / self.radius ** 2)
