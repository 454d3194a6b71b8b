"""Kinematic success models for mug hanging (paper sec. 5.2, 7.1): one logit per configuration.

Every model maps one configuration (the mug posed on the scene grid X_h beside the
hook) to a logit ``s``; ``p(success) = sigmoid(s)`` and the functional the planner
uses is ``H_hang = -log p = softplus(-s)`` (:func:`warp_sdf.training.hang.h_hang`).

* :class:`HangCNN` with ``representation="sdf"``: a 3D CNN on the two-channel
  input (posed mug SDF, hook SDF) on the 48^3 grid;
* :class:`HangCNN` with ``representation="occupancy"``: the same network on the
  SDFs' signs (1 inside, 0 outside), computed inside the model from the same SDFs
  (so it has no pose gradient: its H is piecewise constant in the pose);
* :class:`HangPointNet`: a PointNet (shared per-point MLP, max pool, MLP head) on
  surface points of the posed mug and of the hook (inside X_h), each point tagged
  with its object.

Inputs are dicts of tensors (:func:`warp_sdf.training.hang.render_hang_batch`):
``mug_sdf`` and ``hook_sdf`` ``(B, *grid.shape)`` [m] on the scene grid (node
``[i, j, k]`` at ``lo + (i, j, k) * spacing``), or ``mug_points`` / ``hook_points``
``(B, M, 3)`` [m] in world coordinates relative to the grid centre (the CNN's
grid is centred on the hook's pose region, so this is the same frame). Each
model returns ``(B,)`` logits.

Group normalisation, not batch norm: the planner calls the model on batches of any
size (one restart too), and DDP needs no synchronised statistics.
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = [
    "HANG_MODEL_KINDS",
    "HANG_REPRESENTATION",
    "HangCNN",
    "HangPointNet",
    "build_hang_model",
]

#: ``--model`` choices of ``warp-sdf train hang``
HANG_MODEL_KINDS = ("sdf", "occupancy", "pointcloud")

#: input each model kind is given (``render_hang_batch`` representations)
HANG_REPRESENTATION = {"sdf": "sdf", "occupancy": "sdf", "pointcloud": "points"}


def _groups(channels: int) -> int:
    for g in (8, 4, 2, 1):
        if channels % g == 0:
            return g
    return 1


def _conv(c_in: int, c_out: int, stride: int) -> list[nn.Module]:
    return [nn.Conv3d(c_in, c_out, 3, stride=stride, padding=1), nn.GroupNorm(_groups(c_out), c_out), nn.SiLU()]


class HangCNN(nn.Module):
    """3D CNN on (mug, hook) grids -> logit.

    Level ``i`` halves the resolution with a stride-2 3x3x3 convolution to
    ``channels[i]`` channels; every level but the first adds a stride-1 convolution
    (the first works at the finest resolution, where a second convolution would
    dominate the cost). 48^3 -> 24 -> 12 -> 6 -> 3 with the default four levels;
    an adaptive average pool to ``pool^3`` cells then an MLP give the logit, so the
    network runs on any grid size (the small preset's 20^3 too).

    Args:
        representation: ``"sdf"`` (inputs divided by ``sdf_scale``) or ``"occupancy"``
            (1 where the SDF is negative, else 0).
        channels: widths per level.
        hidden: width of the MLP head.
        pool: cells per axis after the adaptive pool.
        sdf_scale: SDFs are divided by this [m] (conditioning only).
        truncation: 0 for the plain scaled SDF; else a smooth truncated SDF,
            ``tanh(sdf / truncation)`` (dimensionless, in (-1, 1)): the far field
            saturates while the gradient stays nonzero everywhere (``representation="sdf"`` only).
    """

    def __init__(self, representation: str = "sdf", channels: tuple[int, ...] = (16, 32, 64, 64), hidden: int = 64,
                 pool: int = 3, sdf_scale: float = 0.05, truncation: float = 0.0):
        super().__init__()
        if representation not in ("sdf", "occupancy"):
            raise ValueError(f"representation must be 'sdf' or 'occupancy', got {representation!r}")
        if not truncation >= 0.0:
            raise ValueError(f"truncation must be >= 0 [m], got {truncation!r}")
        if truncation and representation != "sdf":
            raise ValueError("truncation applies to the sdf representation only")
        self.truncation = float(truncation)
        channels = tuple(int(c) for c in channels)
        if not channels:
            raise ValueError("channels needs at least one level")
        self.representation, self.sdf_scale, self.pool = representation, float(sdf_scale), int(pool)
        layers: list[nn.Module] = []
        c = 2
        for i, ch in enumerate(channels):
            layers += _conv(c, ch, 2)
            if i > 0:
                layers += _conv(ch, ch, 1)
            c = ch
        self.features = nn.Sequential(*layers)
        self.head = nn.Sequential(nn.AdaptiveAvgPool3d(self.pool), nn.Flatten(),
                                  nn.Linear(c * self.pool**3, int(hidden)), nn.SiLU(), nn.Linear(int(hidden), 1))

    def encode(self, mug_sdf: torch.Tensor, hook_sdf: torch.Tensor) -> torch.Tensor:
        """The network input ``(B, 2, D, H, W)`` from the two SDFs ``(B, D, H, W)`` [m]."""
        x = torch.stack(torch.broadcast_tensors(mug_sdf, hook_sdf), dim=1)
        if self.representation == "occupancy":
            return (x.detach() < 0).to(x.dtype)
        if self.truncation:
            return torch.tanh(x / self.truncation)
        return x / self.sdf_scale

    def forward(self, inputs: dict[str, torch.Tensor]) -> torch.Tensor:
        x = self.encode(inputs["mug_sdf"], inputs["hook_sdf"])
        return self.head(self.features(x))[:, 0]


class HangPointNet(nn.Module):
    """Point-cloud baseline: PointNet over the mug's and the hook's surface points -> logit.

    Each point carries its coordinates relative to the grid centre divided by the
    grid half extent, and a one-hot tag (mug, hook). A shared MLP, a max pool over
    all points of both clouds and an MLP head give the logit.

    Args:
        half_extent: half side of X_h [m] (coordinates are divided by it).
        feature: width of the pooled feature.
        hidden: width of the head.
    """

    def __init__(self, half_extent: float, feature: int = 256, hidden: int = 128):
        super().__init__()
        self.half_extent = float(half_extent)
        f = int(feature)
        self.point_mlp = nn.Sequential(nn.Linear(5, 64), nn.SiLU(), nn.Linear(64, 128), nn.SiLU(), nn.Linear(128, f))
        self.head = nn.Sequential(nn.Linear(f, int(hidden)), nn.SiLU(), nn.Linear(int(hidden), 1))

    def forward(self, inputs: dict[str, torch.Tensor]) -> torch.Tensor:
        mug, hook = inputs["mug_points"], inputs["hook_points"]
        B = mug.shape[0]
        tag_m = torch.tensor([1.0, 0.0], dtype=mug.dtype, device=mug.device).expand(B, mug.shape[1], 2)
        tag_h = torch.tensor([0.0, 1.0], dtype=hook.dtype, device=hook.device).expand(B, hook.shape[1], 2)
        pts = torch.cat([torch.cat([mug / self.half_extent, tag_m], -1), torch.cat([hook / self.half_extent, tag_h], -1)], 1)
        return self.head(self.point_mlp(pts).amax(dim=1))[:, 0]


def build_hang_model(kind: str, half_extent: float, channels: tuple[int, ...] | None = None, hidden: int | None = None,
                     point_feature: int = 256, truncation: float = 0.0) -> nn.Module:
    """The model of ``--model kind``.

    Args:
        kind: one of :data:`HANG_MODEL_KINDS`.
        half_extent: half side of X_h [m] (the point-cloud model's coordinate scale).
        channels: CNN widths per level (sdf, occupancy); None for the default.
        hidden: head width; None for the model's default.
        point_feature: PointNet pooled feature width.
        truncation: the sdf model's smooth truncation [m] (0: off; see :class:`HangCNN`).
    """
    kw = {} if hidden is None else {"hidden": int(hidden)}
    if truncation and kind != "sdf":
        raise ValueError(f"truncation applies to the sdf model only, not {kind!r}")
    if kind in ("sdf", "occupancy"):
        if channels:
            kw["channels"] = tuple(channels)
        return HangCNN(kind, truncation=float(truncation), **kw)
    if kind == "pointcloud":
        return HangPointNet(half_extent, feature=point_feature, **kw)
    raise ValueError(f"model must be one of {HANG_MODEL_KINDS}, got {kind!r}")
