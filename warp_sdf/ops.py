"""Differentiable SDF ops: rigid transforms, sampling, and the analytic functionals (paper section 6).

This module is the ops' one public import path (also re-exported by :mod:`warp_sdf`); they
are implemented in internal modules, one per concern:

* :mod:`warp_sdf._inputs`: validation of the arguments, flattening of batches to SDF rows,
  poses to ``world_T_body`` rows (and the check of their values), and the reduction of
  per-line pose sums to ``dF/dq``;
* :mod:`warp_sdf._transform`: :func:`transform` and its launch;
* :mod:`warp_sdf._sample`: :func:`sample`;
* :mod:`warp_sdf._functionals`: :func:`collision`, :func:`goal`, :func:`contact`.

Each public function validates its inputs, flattens batches to rows, and calls a private
``torch.autograd.Function`` that launches the Warp kernels of :mod:`warp_sdf.kernels`. A
call costs a handful of launches and one device sync (the pose kernel validates the poses
and the caller reads its flags; ``validate=False`` skips that sync for poses checked
once), so the ops stay cheap inside a planner's loop on the GPU too. Poses are turned into
``world_T_body`` rows by a kernel; the kernels sum ``dF/dR``, ``dF/dr`` per grid line, and
one more kernel maps those through the pose parameterisation (SE(2) angle; SE(3)
quaternion and its normalisation) to ``dF/dq``.
"""

from __future__ import annotations

from warp_sdf._functionals import CULL_EPS, collision, contact, goal
from warp_sdf._sample import resample, sample
from warp_sdf._transform import transform

__all__ = ["transform", "collision", "goal", "contact", "sample", "resample", "CULL_EPS"]
