"""The two tasks' fixed settings and frame rules, shared by data generation, checks, training and planning.

Hang frame rule (docs/datasets.md, "hang"). A hang scene stores the hook's SDF in
world coordinates on the scene grid X_h = [lo, hi] (centre ``c``) and the mug's
SDF in the mug's own frame on X_h shifted by ``-c`` (:func:`mug_body_grid`),
i.e. the mug observed at pose ``(c, I)``. The mug at a world pose
``q = (r, R)`` is rendered on X_h, node for node beside the hook, by the
same-grid transform with

* :func:`mug_grid_pose`: ``q' = (r - R c, R)`` on the scene grid itself,
  ``T(q')[sdf_mug](x) = sdf_mug(R^T (x - r) + c)``; or
* :func:`mug_centred_pose`: ``q'' = (r - c, R)`` on the centred grid
  ``[lo - c, hi - c]`` (the same nodes, shifted by ``-c``). Every scene of a
  task has the same centred grid, so a batch of scenes renders with one
  :class:`warp_sdf.Grid` in one :func:`warp_sdf.transform` call.

Both helpers take numpy arrays or torch tensors (differentiable in the pose)
with any leading batch dimensions.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = [
    "mug_grid_pose",
    "mug_centred_pose",
    "mug_body_grid",
]


# ---------------------------------------------------------------------------- hang frame rule


def _is_torch(x) -> bool:
    return type(x).__module__.startswith("torch")


def _split_pose(mug_pose, grid_lo, grid_hi):
    """(position (..., 3), unit quaternion (..., 4), quaternion as given, grid centre (..., 3), torch?)."""
    torch_in = any(_is_torch(v) for v in (mug_pose, grid_lo, grid_hi))
    if torch_in:
        import torch

        q = mug_pose if _is_torch(mug_pose) else torch.as_tensor(np.asarray(mug_pose))
        lo = torch.as_tensor(grid_lo, dtype=q.dtype, device=q.device)
        hi = torch.as_tensor(grid_hi, dtype=q.dtype, device=q.device)
        norm = torch.linalg.vector_norm(q[..., 3:], dim=-1, keepdim=True)
    else:
        q = np.asarray(mug_pose, dtype=np.result_type(np.asarray(mug_pose).dtype, np.float32))
        lo = np.asarray(grid_lo, dtype=q.dtype)
        hi = np.asarray(grid_hi, dtype=q.dtype)
        norm = np.linalg.norm(q[..., 3:], axis=-1, keepdims=True)
    if q.shape[-1:] != (7,):
        raise ValueError(f"mug_pose must be (..., 7) [x, y, z, qx, qy, qz, qw], got shape {tuple(q.shape)}")
    if lo.shape[-1:] != (3,) or hi.shape[-1:] != (3,):
        raise ValueError(f"grid_lo and grid_hi must be (..., 3) [m], got {tuple(lo.shape)} and {tuple(hi.shape)}")
    return q[..., :3], q[..., 3:] / norm, q[..., 3:], 0.5 * (lo + hi), torch_in


def _rotate(quat, v, torch_in: bool):
    """Rotate (..., 3) vectors by (..., 4) unit quaternions (x, y, z, w)."""
    if torch_in:
        import torch

        u, w = quat[..., :3], quat[..., 3:]
        u, v = torch.broadcast_tensors(u, v)
        t = 2.0 * torch.linalg.cross(u, v, dim=-1)
        return v + w * t + torch.linalg.cross(u, t, dim=-1)
    u, w = quat[..., :3], quat[..., 3:]
    u, v = np.broadcast_arrays(u, v)
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def _pose(position, quat, torch_in: bool):
    """(..., 7) from a (..., 3) position and a (..., 4) quaternion, broadcasting their batch dimensions."""
    if torch_in:
        import torch

        shape = torch.broadcast_shapes(position.shape[:-1], quat.shape[:-1])
        return torch.cat([position.expand(*shape, 3), quat.expand(*shape, 4)], dim=-1)
    shape = np.broadcast_shapes(position.shape[:-1], quat.shape[:-1])
    return np.concatenate([np.broadcast_to(position, (*shape, 3)), np.broadcast_to(quat, (*shape, 4))], axis=-1)


def mug_grid_pose(mug_pose, grid_lo, grid_hi):
    """The pose that renders a stored ``sdf_mug`` at world pose ``mug_pose`` on its scene grid.

    ``T(q')[sdf_mug](x) = sdf_mug(R^T (x - r) + c)`` with ``q' = (r - R c, R)``,
    ``c = (grid_lo + grid_hi) / 2``: use it as ``ws.transform(sdf_mug,
    ws.Grid(grid_lo, grid_hi, shape), mug_grid_pose(q, grid_lo, grid_hi))``.

    Args:
        mug_pose: (..., 7) world pose of the mug's frame [x, y, z, qx, qy, qz, qw]
            (the quaternion need not be unit: it is normalised for ``R c`` as
            :func:`warp_sdf.transform` normalises it).
        grid_lo, grid_hi: (..., 3) the scene grid's corners [m] (``scene.grid_lo`` / ``grid_hi``).
    Returns:
        (..., 7) pose on the scene grid, same type (numpy or torch, differentiable
        in ``mug_pose``) and dtype as ``mug_pose``; the quaternion is passed through.
    """
    r, unit, quat, c, torch_in = _split_pose(mug_pose, grid_lo, grid_hi)
    return _pose(r - _rotate(unit, c, torch_in), quat, torch_in)


def mug_centred_pose(mug_pose, grid_lo, grid_hi):
    """The pose that renders a stored ``sdf_mug`` at ``mug_pose`` on the centred grid ``[lo - c, hi - c]``.

    ``q'' = (r - c, R)``. The centred grid (:func:`mug_body_grid`) is the same for
    every scene of a task, so one ``ws.transform`` call renders a batch of scenes;
    node ``i`` of the result is node ``i`` of the scene grid (where the hook's SDF
    is stored).

    Args:
        mug_pose: (..., 7) world pose of the mug's frame.
        grid_lo, grid_hi: (..., 3) the scene grid's corners [m].
    Returns:
        (..., 7) pose on the centred grid, numpy or torch like ``mug_pose``.
    """
    r, _, quat, c, torch_in = _split_pose(mug_pose, grid_lo, grid_hi)
    return _pose(r - c, quat, torch_in)


def mug_body_grid(grid_lo, grid_hi, shape) -> Any:
    """The centred grid ``[lo - c, hi - c]`` on which ``sdf_mug`` is stored (a :class:`warp_sdf.Grid`).

    Args:
        grid_lo, grid_hi: (3,) the scene grid's corners [m].
        shape: its node counts.
    """
    import warp_sdf as ws

    lo = np.asarray(grid_lo, np.float64)
    hi = np.asarray(grid_hi, np.float64)
    c = 0.5 * (lo + hi)
    return ws.Grid(tuple(lo - c), tuple(hi - c), tuple(int(v) for v in shape))
