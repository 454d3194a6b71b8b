"""The mesh SDF kernel: exact signed distance of grid nodes to a triangle mesh (``sdf_mesh``)."""

import warp as wp

__all__ = ["mesh_sdf_kernel"]


@wp.kernel(enable_backward=False)
def mesh_sdf_kernel(mesh: wp.uint64, points: wp.array(dtype=wp.vec3), max_dist: float, out: wp.array(dtype=float)):
    """Signed distance to a mesh: exact closest-point distance, sign from the winding number."""
    tid = wp.tid()
    p = points[tid]
    q = wp.mesh_query_point_sign_winding_number(mesh, p, max_dist, 2.0, 0.5)
    d = max_dist
    if q.result:
        c = wp.mesh_eval_position(mesh, q.face, q.u, q.v)
        d = wp.length(p - c) * q.sign
    out[tid] = d

