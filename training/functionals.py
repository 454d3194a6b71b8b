"""H_F (paper eq. 5): the learned dynamics as a differentiable constraint functional.

    H_F(phi1_{t-l:t}, phi2_{t-l:t}) = integral over X of (phi1_t(x) - F[phi1_{t-l:t-1}, phi2_{t-l:t}](x))^2 dx

approximated on X_h as the sum over the grid nodes times ``grid.cell_volume``
[m^2 * m^2 in 2D]. Zero when the motion of the object (phi1) is what the model
predicts from the pusher's motion (phi2). The training loss is the same residual
as a mean over the nodes (``H_F / (node_count * cell_volume)``, see
:func:`dynamics_loss`).

Two forms:

* :func:`h_f` takes the posed SDFs on X_h (what the planner has after its own
  ``ws.transform`` calls);
* :func:`h_f_poses` takes the poses ``q1_{t-1}, q1_t, q2_{t-1}, q2_t`` and the
  body-frame SDFs and renders through ``ws.transform``, so ``d H_F / d q`` reaches
  every pose (and the body-frame SDFs). Both are batched: one value per problem.
"""

from __future__ import annotations

import torch

import warp_sdf as ws

__all__ = ["h_f", "h_f_poses", "dynamics_loss", "model_inputs", "pusher_pose"]


def _with_time(phi: torch.Tensor, grid: ws.Grid, name: str) -> torch.Tensor:
    """``(B, H, W)`` -> ``(B, 1, H, W)``; ``(B, k, H, W)`` unchanged."""
    grid.check_sdf(phi, name)
    if phi.dim() == grid.dim + 1:
        return phi.unsqueeze(1)
    if phi.dim() == grid.dim + 2:
        return phi
    raise ValueError(f"{name} must be (B, H, W) or (B, k, H, W), got shape {tuple(phi.shape)}")


def model_inputs(phi1_prev: torch.Tensor, phi2_prev: torch.Tensor, phi2: torch.Tensor,
                 grid: ws.Grid) -> dict[str, torch.Tensor]:
    """The input dict of an SDF dynamics model (see :mod:`warp_sdf.training.models`).

    Args:
        phi1_prev: object SDFs at t-l..t-1, ``(B, H, W)`` (l = 1) or ``(B, l, H, W)`` [m].
        phi2_prev: pusher SDFs at t-l..t-1, same layout [m].
        phi2: pusher SDF at t, ``(B, H, W)`` [m].
        grid: X_h.
    Returns:
        ``{"object_sdf": (B, l, H, W), "pusher_sdf": (B, l+1, H, W),
        "object_occupancy", "pusher_occupancy"}`` (occupancy = 1 inside, 0 outside;
        it has no gradient).
    """
    o = _with_time(phi1_prev, grid, "phi1_prev")
    p = torch.cat([_with_time(phi2_prev, grid, "phi2_prev"), _with_time(phi2, grid, "phi2")], dim=1)
    return {
        "object_sdf": o,
        "pusher_sdf": p,
        "object_occupancy": (o.detach() < 0).to(o.dtype),
        "pusher_occupancy": (p.detach() < 0).to(p.dtype),
    }


def h_f(model: torch.nn.Module, phi1_prev: torch.Tensor, phi1: torch.Tensor, phi2_prev: torch.Tensor,
        phi2: torch.Tensor, grid: ws.Grid) -> torch.Tensor:
    """H_F of eq. (5) from the four posed SDFs, batched and differentiable.

    Args:
        model: an SDF-input dynamics model (:class:`~warp_sdf.training.models.DynamicsUNet`
            with ``representation="sdf"`` or ``"occupancy"``, or the identity); its
            parameters are not changed. Point-cloud models need points, not SDFs.
        phi1_prev: object at t-1, ``(B, H, W)``, or t-l..t-1 as ``(B, l, H, W)`` [m].
        phi1: object at t, ``(B, H, W)`` [m].
        phi2_prev: pusher at t-1 (or t-l..t-1), like ``phi1_prev`` [m].
        phi2: pusher at t, ``(B, H, W)`` [m].
        grid: the 2D grid X_h of all four SDFs.
    Returns:
        ``(B,)`` [m^4 in 2D: m^2 squared error times m^2 area]; differentiable in all
        four SDFs (through the model) and in the model's parameters.
    """
    grid.check_sdf(phi1, "phi1")
    pred = model(model_inputs(phi1_prev, phi2_prev, phi2, grid))
    return (phi1 - pred).square().flatten(1).sum(dim=1) * grid.cell_volume


def pusher_pose(q2: torch.Tensor) -> torch.Tensor:
    """An SE(2) pose ``(..., 3)`` for the pusher from ``(..., 2)`` centres (theta 0) or ``(..., 3)`` poses."""
    if q2.shape[-1] == 2:
        return torch.cat([q2, torch.zeros_like(q2[..., :1])], dim=-1)
    if q2.shape[-1] == 3:
        return q2
    raise ValueError(f"a pusher pose must be (..., 2) [x, y] or (..., 3) [x, y, theta], got {tuple(q2.shape)}")


def h_f_poses(model: torch.nn.Module, sdf_object: torch.Tensor, sdf_pusher: torch.Tensor, q1_prev: torch.Tensor,
              q1: torch.Tensor, q2_prev: torch.Tensor, q2: torch.Tensor, grid: ws.Grid) -> torch.Tensor:
    """H_F of eq. (5) from poses and body-frame SDFs, rendered with ``ws.transform``.

    ``phi1_s = T(q1_s)[sdf_object]``, ``phi2_s = T(q2_s)[sdf_pusher]`` on X_h, then
    :func:`h_f`. Gradients flow to every pose (through the transform's Warp adjoint)
    and to the body-frame SDFs.

    Args:
        model: as in :func:`h_f`.
        sdf_object: ``(B, H, W)`` or ``(H, W)`` body-frame object SDF [m].
        sdf_pusher: ``(B, H, W)`` or ``(H, W)`` body-frame pusher SDF [m].
        q1_prev: object pose at t-1 ``(B, 3)``, or t-l..t-1 as ``(B, l, 3)`` [m, rad].
        q1: object pose at t ``(B, 3)``.
        q2_prev: pusher at t-1 ``(B, 2|3)`` or ``(B, l, 2|3)`` (theta ignored by a disc).
        q2: pusher at t ``(B, 2|3)``.
        grid: the 2D grid X_h.
    Returns:
        ``(B,)``, as :func:`h_f`.
    """
    if q1_prev.dim() == 2:
        q1_prev = q1_prev.unsqueeze(1)
    q2_prev = pusher_pose(q2_prev)
    if q2_prev.dim() == 2:
        q2_prev = q2_prev.unsqueeze(1)
    sdf_object = sdf_object if sdf_object.dim() == grid.dim + 1 else sdf_object.unsqueeze(0)
    sdf_pusher = sdf_pusher if sdf_pusher.dim() == grid.dim + 1 else sdf_pusher.unsqueeze(0)
    q_obj = torch.cat([q1_prev, q1.unsqueeze(1)], dim=1)  # (B, l+1, 3)
    q_push = torch.cat([q2_prev, pusher_pose(q2).unsqueeze(1)], dim=1)
    phi_obj = ws.transform(sdf_object.unsqueeze(1), grid, q_obj)  # (B, l+1, H, W)
    phi_push = ws.transform(sdf_pusher.unsqueeze(1), grid, q_push)
    return h_f(model, phi_obj[:, :-1], phi_obj[:, -1], phi_push[:, :-1], phi_push[:, -1], grid)


def dynamics_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """The training loss: eq. (5) averaged over nodes and batch, in mm^2.

    ``mean_b mean_x (phi1_t(x) - F[...](x))^2 * 1e6``, i.e. ``H_F / |X_h|`` in mm^2
    averaged over the batch (|X_h| = node_count * cell_volume); its square root is
    the RMSE [mm] that Table 2 reports. Millimetres keep the loss near 1, where
    Adam's epsilon is negligible.

    Args:
        pred, target: ``(B, H, W)`` [m].
    Returns:
        scalar [mm^2].
    """
    return (pred - target).square().mean() * 1e6
