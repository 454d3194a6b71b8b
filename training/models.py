"""Learned pushing dynamics in SDF space (paper sec. 5.1, eq. 3-4) and its baselines.

Every model maps the observations of one sample to the predicted SDF of the
pushed object at time t on the grid X_h, so that every row of Table 2 is the
RMSE of the same quantity:

* :class:`DynamicsUNet` with ``form="flow"`` (F_flow, eq. 4):
  ``phi1_t = phi1_{t-1} + F_theta(phi1_{t-l:t-1}, phi2_{t-l:t})``;
* :class:`DynamicsUNet` with ``form="direct"`` (F, eq. 3): the network's output is
  ``phi1_t`` itself;
* :class:`DynamicsUNet` with ``representation="occupancy"``: the same network on the
  SDFs' signs (1 inside, 0 outside) instead of the SDFs; direct form, because adding
  a flow to ``phi1_{t-1}`` would hand the SDF to a model that must not see it;
* :class:`PointNetDynamics`: a PointNet encoder over surface points of both objects
  (fixed count per object and time) and a convolutional decoder to the SDF on X_h;
* :class:`IdentityDynamics`: ``phi1_t = phi1_{t-1}`` (the last row of Table 2);
* :class:`RigidDynamics` (F_rigid, not in the paper): the same inputs as F_flow, a
  convolutional encoder that predicts the object's rigid step (translation of its
  centroid, rotation about it), and ``phi1_{t-1}`` moved by that step with the transform
  kernel. Its prediction is a rigid SDF by construction. Why: the paper's models learn
  the translation of a push but hardly its rotation (measured here: a rotation gain of
  0.1, where 1 is the simulator's; ``warp-sdf eval dynamics`` reports it), because a
  rotation changes an SDF only near the surface and the grid-wide loss of eq. (5) barely
  sees it; with three outputs the same loss has nothing else to spend itself on.

Inputs are dicts of tensors (see :func:`warp_sdf.training.data.render_push_batch`):
``object_sdf`` ``(B, l, H, W)`` (times t-l..t-1), ``pusher_sdf`` ``(B, l+1, H, W)``
(t-l..t), ``object_occupancy`` / ``pusher_occupancy`` likewise, ``object_points``
``(B, l, M, 2)``, ``pusher_points`` ``(B, l+1, M, 2)``; all in world coordinates of
X_h [m]. Each model returns ``(B, H, W)`` [m]. The output is an SDF sampled on the
grid nodes; query it anywhere with ``ws.sample`` (bilinear, the grid convention).

The U-Net is fully convolutional (same weights at every cell; the input is padded to
a multiple of ``2**levels`` by replication and cropped back), so it works wherever the
objects are in X_h and on any grid size. Group normalisation, not batch norm: the
planner calls it on batches of any size, and DDP needs no synchronised statistics.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

__all__ = [
    "MODEL_KINDS",
    "DynamicsUNet",
    "PointNetDynamics",
    "IdentityDynamics",
    "RigidDynamics",
    "build_dynamics_model",
    "parameter_count",
]

#: ``--model`` choices of ``warp-sdf train dynamics`` (identity is eval-only: nothing to train).
MODEL_KINDS = ("flow", "direct", "occupancy", "pointcloud", "rigid")


def parameter_count(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def _groups(channels: int) -> int:
    for g in (8, 4, 2, 1):
        if channels % g == 0:
            return g
    return 1


class _ConvBlock(nn.Sequential):
    """Two 3x3 convolutions, each followed by GroupNorm and SiLU."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__(
            nn.Conv2d(c_in, c_out, 3, padding=1),
            nn.GroupNorm(_groups(c_out), c_out),
            nn.SiLU(),
            nn.Conv2d(c_out, c_out, 3, padding=1),
            nn.GroupNorm(_groups(c_out), c_out),
            nn.SiLU(),
        )


class _UNet2d(nn.Module):
    """A plain U-Net: ``len(channels) - 1`` 2x poolings, skip connections, 1x1 head."""

    def __init__(self, c_in: int, c_out: int, channels: tuple[int, ...]):
        super().__init__()
        if len(channels) < 2:
            raise ValueError(f"channels needs at least two levels, got {channels}")
        self.down = nn.ModuleList()
        c = c_in
        for ch in channels:
            self.down.append(_ConvBlock(c, ch))
            c = ch
        self.up = nn.ModuleList()
        self.fuse = nn.ModuleList()
        for ch in reversed(channels[:-1]):
            self.up.append(nn.ConvTranspose2d(c, ch, 2, stride=2))
            self.fuse.append(_ConvBlock(2 * ch, ch))
            c = ch
        self.head = nn.Conv2d(c, c_out, 1)
        self.levels = len(channels) - 1

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        H, W = x.shape[-2:]
        m = 2**self.levels
        ph, pw = (-H) % m, (-W) % m
        if ph or pw:
            x = F.pad(x, (0, pw, 0, ph), mode="replicate")
        skips = []
        for i, block in enumerate(self.down):
            x = block(x)
            if i < self.levels:
                skips.append(x)
                x = F.max_pool2d(x, 2)
        for up, fuse in zip(self.up, self.fuse):
            x = up(x)
            x = fuse(torch.cat([x, skips.pop()], dim=1))
        return self.head(x)[..., :H, :W]


class DynamicsUNet(nn.Module):
    """F_flow / F on the 2D grid: a U-Net over the stacked observations.

    Args:
        history: l, the number of past object observations (paper: 1).
        form: ``"flow"`` (eq. 4) or ``"direct"`` (eq. 3).
        representation: ``"sdf"`` or ``"occupancy"`` (occupancy requires ``form="direct"``).
        channels: U-Net widths per level; the default has 4 poolings (140 -> 9 cells at
            the bottleneck, a receptive field spanning the grid) and about 0.49 M parameters.
        sdf_scale: SDFs are divided by this before the network and its output is
            multiplied by it [m]; it only conditions the optimisation.
    """

    def __init__(self, history: int = 1, form: str = "flow", representation: str = "sdf",
                 channels: tuple[int, ...] = (16, 32, 48, 64, 96), sdf_scale: float = 0.1):
        super().__init__()
        if form not in ("flow", "direct"):
            raise ValueError(f"form must be 'flow' or 'direct', got {form!r}")
        if representation not in ("sdf", "occupancy"):
            raise ValueError(f"representation must be 'sdf' or 'occupancy', got {representation!r}")
        if representation == "occupancy" and form == "flow":
            raise ValueError("the occupancy model predicts the SDF directly (form='direct'): a flow would add "
                             "phi1_{t-1}, the SDF it must not see")
        if history < 1:
            raise ValueError(f"history must be >= 1, got {history}")
        self.history, self.form, self.representation = int(history), form, representation
        self.sdf_scale = float(sdf_scale)
        self.net = _UNet2d(2 * self.history + 1, 1, tuple(int(c) for c in channels))
        if form == "flow":  # start at the identity model (zero flow), the baseline it must beat
            nn.init.zeros_(self.net.head.weight)
            nn.init.zeros_(self.net.head.bias)

    def forward(self, inputs: dict[str, torch.Tensor]) -> torch.Tensor:
        if self.representation == "sdf":
            x = torch.cat([inputs["object_sdf"], inputs["pusher_sdf"]], dim=1) / self.sdf_scale
        else:
            x = torch.cat([inputs["object_occupancy"], inputs["pusher_occupancy"]], dim=1)
        out = self.net(x)[:, 0] * self.sdf_scale
        if self.form == "flow":
            out = inputs["object_sdf"][:, -1] + out
        return out


class PointNetDynamics(nn.Module):
    """Point-cloud baseline: PointNet encoder (shared MLP + max pool) and a conv decoder to X_h.

    Each point carries its world coordinates divided by the grid half-extent and a
    one-hot tag of its cloud (object at t-l..t-1, pusher at t-l..t). The global
    feature is mapped to a coarse ``C x ceil(H/2^k) x ceil(W/2^k)`` map, upsampled k
    times by transposed convolutions and cropped to ``H x W``. The output is the SDF
    of the object at t (direct form: the model never sees an SDF).

    Args:
        grid_shape: (H, W) nodes of X_h.
        grid_lo, grid_hi: corners of X_h [m], to normalise coordinates.
        history: l.
        feature: width of the global feature.
        decoder_channels: widths of the decoder, coarse to fine (one upsampling each
            after the first).
        sdf_scale: output scale [m].
    """

    def __init__(self, grid_shape: tuple[int, int], grid_lo: tuple[float, float], grid_hi: tuple[float, float],
                 history: int = 1, feature: int = 256, decoder_channels: tuple[int, ...] = (96, 64, 48, 32, 16),
                 sdf_scale: float = 0.1):
        super().__init__()
        self.history = int(history)
        self.clouds = 2 * self.history + 1
        self.grid_shape = tuple(int(s) for s in grid_shape)
        centre = [(a + b) / 2 for a, b in zip(grid_lo, grid_hi)]
        half = [(b - a) / 2 for a, b in zip(grid_lo, grid_hi)]
        self.register_buffer("centre", torch.tensor(centre, dtype=torch.float32), persistent=False)
        self.register_buffer("half_extent", torch.tensor(half, dtype=torch.float32), persistent=False)
        self.sdf_scale = float(sdf_scale)
        c_in = 2 + self.clouds
        self.encoder = nn.Sequential(
            nn.Linear(c_in, 64), nn.SiLU(), nn.Linear(64, 128), nn.SiLU(), nn.Linear(128, feature),
        )
        chans = tuple(int(c) for c in decoder_channels)
        self.ups = len(chans) - 1
        m = 2**self.ups
        self.coarse = (math.ceil(self.grid_shape[0] / m), math.ceil(self.grid_shape[1] / m))
        self.to_map = nn.Linear(feature, chans[0] * self.coarse[0] * self.coarse[1])
        layers: list[nn.Module] = []
        for a, b in zip(chans[:-1], chans[1:]):
            layers += [nn.ConvTranspose2d(a, b, 2, stride=2), nn.GroupNorm(_groups(b), b), nn.SiLU(),
                       nn.Conv2d(b, b, 3, padding=1), nn.GroupNorm(_groups(b), b), nn.SiLU()]
        layers.append(nn.Conv2d(chans[-1], 1, 1))
        self.decoder = nn.Sequential(*layers)
        self.chans0 = chans[0]

    def forward(self, inputs: dict[str, torch.Tensor]) -> torch.Tensor:
        pts = torch.cat([inputs["object_points"], inputs["pusher_points"]], dim=1)  # (B, clouds, M, 2)
        B, K, M, _ = pts.shape
        if K != self.clouds:
            raise ValueError(f"expected {self.clouds} point clouds (history {self.history}), got {K}")
        xy = (pts - self.centre.to(pts.dtype)) / self.half_extent.to(pts.dtype)
        tag = torch.eye(K, dtype=pts.dtype, device=pts.device)[None, :, None, :].expand(B, K, M, K)
        feat = self.encoder(torch.cat([xy, tag], dim=-1).reshape(B, K * M, 2 + K)).amax(dim=1)
        x = self.to_map(feat).reshape(B, self.chans0, *self.coarse)
        out = self.decoder(x)[:, 0, : self.grid_shape[0], : self.grid_shape[1]]
        return out * self.sdf_scale


def rotate_2d(v: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """``(B, 2)`` vectors ``v`` rotated by ``angle`` ``(B,)`` [rad]."""
    cos, sin = torch.cos(angle), torch.sin(angle)
    return torch.stack([cos * v[:, 0] - sin * v[:, 1], sin * v[:, 0] + cos * v[:, 1]], dim=1)


class IdentityDynamics(nn.Module):
    """``phi1_t = phi1_{t-1}``: the baseline row of Table 2 (no parameters)."""

    def __init__(self, history: int = 1):
        super().__init__()
        self.history = int(history)

    def forward(self, inputs: dict[str, torch.Tensor]) -> torch.Tensor:
        return inputs["object_sdf"][:, -1]


class RigidDynamics(nn.Module):
    """F_rigid: the object at t as ``phi1_{t-1}`` moved by a predicted rigid step (see the module docstring).

    The encoder (``len(channels)`` convolution blocks, a 2x max pooling between them) reads
    the same stacked SDFs as F_flow; its last map is pooled over space (mean and max: the
    motion does not depend on where in X_h the push happens) and a small MLP gives
    ``(u_x, u_y, delta)``: the centroid's translation (units of ``step_scale`` m) and the
    rotation about it (units of ``rotation_scale`` rad). The centroid ``c`` is that of the
    soft inside ``sigmoid(-phi1_{t-1} / (spacing / 2))``. The output is
    ``T(q)[phi1_{t-1}]`` with ``q = (c + u - R(delta) c, delta)`` (``warp_sdf.transform``,
    bilinear on the grid, clamped outside it), differentiable in the inputs and the weights.
    The MLP's last layer starts at zero: the untrained model is the identity.

    Args:
        grid_lo, grid_hi, grid_shape: the grid the model works on.
        history: l (the step is predicted from all of them; the last one is moved).
        channels: encoder widths per level.
        hidden: MLP width.
        sdf_scale: input SDFs are divided by this [m].
        step_scale, rotation_scale: units of the outputs.
    """

    def __init__(self, grid_lo, grid_hi, grid_shape, history: int = 1, channels: tuple[int, ...] = (16, 32, 48, 64),
                 hidden: int = 128, sdf_scale: float = 0.1, step_scale: float = 0.02, rotation_scale: float = 0.1):
        super().__init__()
        import warp_sdf as ws

        if history < 1:
            raise ValueError(f"history must be >= 1, got {history}")
        if len(channels) < 2:
            raise ValueError(f"channels needs at least two levels, got {channels}")
        self.history = int(history)
        self.grid = ws.Grid(tuple(float(v) for v in grid_lo), tuple(float(v) for v in grid_hi),
                            tuple(int(v) for v in grid_shape))
        self.sdf_scale, self.step_scale, self.rotation_scale = float(sdf_scale), float(step_scale), float(rotation_scale)
        blocks, c = [], 2 * self.history + 1
        for ch in channels:
            blocks.append(_ConvBlock(c, int(ch)))
            c = int(ch)
        self.blocks = nn.ModuleList(blocks)
        self.head = nn.Sequential(nn.Linear(2 * c, hidden), nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU(),
                                  nn.Linear(hidden, 3))
        nn.init.zeros_(self.head[-1].weight)
        nn.init.zeros_(self.head[-1].bias)

    def step(self, inputs: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """``(u (B, 2) [m], delta (B,) [rad])``: the predicted step of the centroid."""
        x = torch.cat([inputs["object_sdf"], inputs["pusher_sdf"]], dim=1) / self.sdf_scale
        for i, block in enumerate(self.blocks):
            x = block(x)
            if i < len(self.blocks) - 1:
                x = F.max_pool2d(x, 2, ceil_mode=True)
        z = self.head(torch.cat([x.mean(dim=(2, 3)), x.amax(dim=(2, 3))], dim=1))
        return z[:, :2] * self.step_scale, z[:, 2] * self.rotation_scale

    def centroid(self, phi: torch.Tensor) -> torch.Tensor:
        """``(B, 2)``: centroid of the soft inside of ``phi`` ``(B, H, W)`` [m]."""
        pts = self.grid.points(device=phi.device, dtype=phi.dtype)  # (H, W, 2)
        w = torch.sigmoid(-phi / (0.5 * min(self.grid.spacing)))
        return (w[..., None] * pts).sum(dim=(1, 2)) / w.sum(dim=(1, 2)).clamp_min(1e-12)[:, None]

    def forward(self, inputs: dict[str, torch.Tensor], with_step: bool = False):
        """The predicted SDF at t ``(B, H, W)``; with ``with_step``, ``(sdf, u, delta, centroid)`` (a training
        loss on the step goes through here, so DDP sees one forward)."""
        phi = inputs["object_sdf"][:, -1]
        u, delta = self.step(inputs)
        c = self.centroid(phi)
        out = self.move(phi, u, delta, c)
        return (out, u, delta, c) if with_step else out

    def move(self, phi: torch.Tensor, u: torch.Tensor, delta: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """``phi`` ``(B, H, W)`` moved by the step ``(u, delta)`` of the point ``c`` (the output of forward)."""
        import warp_sdf as ws

        q = torch.cat([c + u.to(c.dtype) - rotate_2d(c, delta), delta[:, None].to(c.dtype)], dim=1)
        return ws.transform(phi.contiguous(), self.grid, q, validate=False)  # q: the network's step, no host sync


def build_dynamics_model(kind: str, grid_lo, grid_hi, grid_shape, history: int = 1,
                         channels: tuple[int, ...] | None = None, point_feature: int = 256) -> nn.Module:
    """The model of ``--model kind`` for a grid.

    Args:
        kind: one of :data:`MODEL_KINDS` or ``"identity"``.
        grid_lo, grid_hi, grid_shape: X_h.
        history: l.
        channels: U-Net widths (flow/direct/occupancy) or decoder widths (pointcloud);
            None for the defaults.
        point_feature: global feature width of the PointNet.
    """
    kw = {} if channels is None else {"channels": tuple(channels)}
    if kind == "flow":
        return DynamicsUNet(history, "flow", "sdf", **kw)
    if kind == "direct":
        return DynamicsUNet(history, "direct", "sdf", **kw)
    if kind == "occupancy":
        return DynamicsUNet(history, "direct", "occupancy", **kw)
    if kind == "pointcloud":
        kw = {} if channels is None else {"decoder_channels": tuple(channels)}
        return PointNetDynamics(tuple(grid_shape), tuple(grid_lo), tuple(grid_hi), history, feature=point_feature, **kw)
    if kind == "rigid":
        return RigidDynamics(grid_lo, grid_hi, grid_shape, history, **kw)
    if kind == "identity":
        return IdentityDynamics(history)
    raise ValueError(f"model must be one of {MODEL_KINDS + ('identity',)}, got {kind!r}")
