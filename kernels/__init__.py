"""Warp kernels of the SDF core (pure Warp, no torch); the autograd wiring lives in ``warp_sdf``.

One module per concern, each its own Warp module:

* :mod:`~warp_sdf.kernels.sampling`: grid cells, interpolation and its adjoint, poses (rows,
  validation, gradients), sampling at points;
* :mod:`~warp_sdf.kernels.transform`: the transform kernels (scalar and corner-quad forward,
  adjoint) and their launch sizing;
* :mod:`~warp_sdf.kernels.pairs`: the pair functionals (collision, goal, contact) with their
  culling boxes and per-item reductions;
* :mod:`~warp_sdf.kernels.mesh`: the mesh SDF.

Every kernel but the mesh one is generic over the scalar type (float32 / float64) and
written with hand-derived adjoints, so all are ``enable_backward=False``. Importing this
package declares both overloads of every generic kernel (:data:`OVERLOADS`), so that each
module compiles once per device.

Internal geometry (one layout for 2D and 3D):

* Grids are 3D with node counts ``dims = (n0, n1, n2)``; a 2D grid ``(nx, ny)``
  is stored as ``(1, nx, ny)``: its world point ``(x, y)`` is ``(0, x, y)`` and
  axis 0 is degenerate (bilinear interpolation in axes 1, 2).
* ``geo = [lo0, lo1, lo2, h0, h1, h2, ...]``: lower corner and node spacing, then the
  spacing ratios ``h_c / h_a`` (9, row-major in (a, c)) and ``1 / h_a`` (3) that
  ``transform.cell_run`` uses instead of dividing.
* A node ``(i, j, k)`` has flat index ``(i * n1 + j) * n2 + k``.
* An SDF batch is a 2D array ``phi[row, node]``; ``phi_idx[b]`` maps a batch
  item to its row, so broadcasting one SDF against many poses copies nothing.
* A pose is 12 numbers ``[R (3x3 row-major), r (3)]``, the rotation and
  translation of ``world_T_body``; a world point x samples the body SDF at
  ``p = R^T (x - r)``.
* Out-of-grid extension: ``phi(p) = interp(clamp(p)) + |p - clamp(p)|``.

Pose gradients are accumulated per *line* (fixed ``i, j``, all ``k`` in a box),
written to a partial buffer ``(B, L, ...)`` and summed by ``pairs.sum_lines_kernel``, so the
reduction needs no atomics and is deterministic. For a per-point weight
``c = dF/dphi(p)`` and body-frame SDF gradient ``g = grad phi(p)``, the line
accumulates ``G = sum c g`` (3) and ``M = sum c x g^T`` (9, row-major); then
``dF/dR = M - r G^T`` and ``dF/dr = -R G``.
"""

from typing import Any

import warp as wp

from warp_sdf.kernels.mesh import mesh_sdf_kernel
from warp_sdf.kernels.pairs import (
    MODE_COLLISION,
    MODE_CONTACT,
    MODE_GOAL,
    box_kernel,
    integrate_pair_backward_kernel,
    integrate_pair_kernel,
    min_bound_kernel,
    min_node_kernel,
    min_pair_kernel,
    sum_lines_kernel,
)
from warp_sdf.kernels.sampling import POSE_GRAD_SIZE, pose_matrix_kernel, sample_sdf_kernel
from warp_sdf.kernels.transform import (
    make_quads_kernel,
    quad_count,
    transform_quads_kernel,
    transform_rcp,
    transform_sdf_backward_kernel,
    transform_sdf_kernel,
    transform_threads,
)

__all__ = [
    "MODE_COLLISION",
    "MODE_CONTACT",
    "MODE_GOAL",
    "OVERLOADS",
    "POSE_GRAD_SIZE",
    "box_kernel",
    "integrate_pair_backward_kernel",
    "integrate_pair_kernel",
    "make_quads_kernel",
    "mesh_sdf_kernel",
    "min_bound_kernel",
    "min_node_kernel",
    "min_pair_kernel",
    "pose_matrix_kernel",
    "quad_count",
    "sample_sdf_kernel",
    "sum_lines_kernel",
    "transform_quads_kernel",
    "transform_rcp",
    "transform_sdf_backward_kernel",
    "transform_sdf_kernel",
    "transform_threads",
]

#: The generic kernels, each declared for float32 and float64 below.
GENERIC_KERNELS = (
    transform_sdf_kernel,
    transform_sdf_backward_kernel,
    sample_sdf_kernel,
    integrate_pair_kernel,
    integrate_pair_backward_kernel,
    min_pair_kernel,
    pose_matrix_kernel,
    box_kernel,
    sum_lines_kernel,
    min_bound_kernel,
    min_node_kernel,
)

#: (kernel key, scalar type) -> the concrete overload, launched directly with array
#: descriptors (skips per-launch type inference).
OVERLOADS = {}


def _declare_overloads():
    """Declare the float32 and float64 overloads of every generic kernel up front.

    Without this, each overload first used adds to its module and changes its hash, so
    the module would compile again for every new combination of dtypes met at run time;
    declared here, at import, before any launch, each module compiles once per device.
    """
    for kernel in GENERIC_KERNELS:
        for scalar in (wp.float32, wp.float64):
            types = {}
            for arg in kernel.adj.args:
                t = arg.type
                if wp.types.is_array(t) and t.dtype is Any:
                    types[arg.label] = wp.array(dtype=scalar, ndim=t.ndim)
                elif t is Any:
                    types[arg.label] = scalar
            OVERLOADS[(kernel.key, scalar)] = wp.overload(kernel, types)


_declare_overloads()
