"""Tests of the analytic and mesh SDFs (``ws.sdf_*``) against exact reference formulas.

Tolerances: analytic SDFs (float32 by default) ``atol=2e-6`` against the float64
formulas of :mod:`warp_sdf.reference` (``1e-12`` with ``dtype=torch.float64``);
mesh SDFs (Warp mesh queries in float32) ``atol=2e-5`` against exact distances.
Signs of mesh SDFs are checked at nodes more than one cell from the surface.
"""

from __future__ import annotations


import numpy as np
import pytest
import torch
import trimesh

import warp_sdf as ws
from warp_sdf import reference as R


def _op(name):
    """The public op ``ws.<name>``; a missing one fails the test (a removed API must not pass as a skip)."""
    return getattr(ws, name)


GRID2 = R.make_grid((41, 47), extent=0.2, skew=True)
GRID3 = R.make_grid((19, 21, 23), extent=0.2, skew=True)

# (name, kwargs, reference on 3D points)
SHAPES = [
    ("sdf_sphere", dict(radius=0.09), lambda p: R.sphere_sdf_ref(p, 0.09)),
    ("sdf_cylinder", dict(radius=0.07, half_height=0.05), lambda p: R.cylinder_sdf_ref(p, 0.07, 0.05)),
    ("sdf_capsule", dict(radius=0.04, half_length=0.08), lambda p: R.capsule_sdf_ref(p, 0.04, 0.08)),
    ("sdf_torus", dict(major_radius=0.1, minor_radius=0.03), lambda p: R.torus_sdf_ref(p, 0.1, 0.03)),
    ("sdf_box", dict(half_extents=(0.11, 0.06, 0.04)), lambda p: R.box_sdf_ref(p, (0.11, 0.06, 0.04))),
]


@pytest.mark.parametrize("name, kwargs, ref", SHAPES, ids=[s[0] for s in SHAPES])
@pytest.mark.parametrize("where", ["3d", "2d_z0", "2d_z"])
def test_analytic_sdf_matches_formula(device, name, kwargs, ref, where):
    """3D grids, and on 2D grids the slice z = plane_z of the 3D shape."""
    fn = _op(name)
    grid = GRID3 if where == "3d" else GRID2
    plane_z = 0.027 if where == "2d_z" else 0.0
    expected = ref(R.grid_points3(grid, plane_z))
    extra = {} if where == "2d_z0" else {"plane_z": plane_z} if grid.dim == 2 else {}
    out = fn(grid, **kwargs, device=device, **extra)
    assert out.dtype == torch.float32 and out.shape == grid.shape and out.device.type == torch.device(device).type
    torch.testing.assert_close(out.double().cpu(), expected, rtol=0, atol=2e-6)
    out64 = fn(grid, **kwargs, device=device, dtype=torch.float64, **extra)
    assert out64.dtype == torch.float64
    torch.testing.assert_close(out64.cpu(), expected, rtol=0, atol=1e-12)
    assert float(expected.min()) < 0 < float(expected.max())  # the shape really cuts the grid


def test_box_2d_half_extents(device):
    """Two half extents on a 2D grid give the rectangle; three, the slice of the 3D box
    (positive everywhere when the plane misses the box)."""
    fn = _op("sdf_box")
    pts = GRID2.points(dtype=torch.float64)
    torch.testing.assert_close(
        fn(GRID2, (0.1, 0.05), device=device, dtype=torch.float64).cpu(), R.box_sdf_ref(pts, (0.1, 0.05)), rtol=0, atol=1e-12
    )
    for z in (0.02, 0.07):
        expected = R.box_sdf_ref(R.grid_points3(GRID2, z), (0.1, 0.05, 0.04))
        out = fn(GRID2, (0.1, 0.05, 0.04), plane_z=z, device=device, dtype=torch.float64).cpu()
        torch.testing.assert_close(out, expected, rtol=0, atol=1e-12)
    assert float(fn(GRID2, (0.1, 0.05, 0.04), plane_z=0.07).min()) > 0


@pytest.mark.parametrize("where", ["2d", "3d", "2d_slice"])
def test_l_shape(device, where):
    """Exact outside; inside negative and between the exact SDF and the union-of-boxes bound."""
    fn = _op("sdf_l_shape")
    size, t = (0.22, 0.16), 0.05
    if where == "2d":
        grid, height, plane_z, kw = GRID2, None, 0.0, {}
    elif where == "3d":
        grid, height, plane_z, kw = GRID3, 0.08, 0.0, {"height": 0.08}
    else:
        grid, height, plane_z, kw = GRID2, 0.08, 0.03, {"height": 0.08, "plane_z": 0.03}
    pts = R.grid_points3(grid, plane_z)
    exact = R.l_shape_sdf_ref(pts, size, t, height)
    # union of the two arm boxes, the bound a min() of box SDFs gives inside
    sx, sy = size
    arm_x = R.box_sdf_ref(pts[..., :2] - torch.tensor([0.0, -sy / 2 + t / 2], dtype=torch.float64), (sx / 2, t / 2))
    arm_y = R.box_sdf_ref(pts[..., :2] - torch.tensor([-sx / 2 + t / 2, 0.0], dtype=torch.float64), (t / 2, sy / 2))
    bound = torch.minimum(arm_x, arm_y)
    if height is not None:
        zoff = pts[..., 2].abs() - height / 2
        bound = torch.maximum(bound, zoff)
    out = fn(grid, size, t, device=device, dtype=torch.float64, **kw).cpu()
    outside = exact > 0
    inside = exact < 0
    assert int(inside.sum()) > 20 and int(outside.sum()) > 20
    torch.testing.assert_close(out[outside], exact[outside], rtol=0, atol=1e-12)
    assert bool((out[inside] < 0).all())
    assert bool((out[inside] >= exact[inside] - 1e-12).all()) and bool((out[inside] <= bound[inside] + 1e-12).all())


def test_csg_ops(device):
    for name in ("sdf_union", "sdf_intersection", "sdf_difference"):
        _op(name)
    pts = R.grid_points3(GRID3).to(device)
    a = R.sphere_sdf_ref(pts, 0.08)
    b = R.box_sdf_ref(pts - torch.tensor([0.05, 0.0, 0.0], dtype=torch.float64, device=device), (0.06, 0.05, 0.04))
    torch.testing.assert_close(ws.sdf_union(a, b), torch.minimum(a, b), rtol=0, atol=0)
    torch.testing.assert_close(ws.sdf_intersection(a, b), torch.maximum(a, b), rtol=0, atol=0)
    torch.testing.assert_close(ws.sdf_difference(a, b), torch.maximum(a, -b), rtol=0, atol=0)
    # the difference keeps the part of the sphere outside the box: the node at (-0.06, 0, 0)
    i = GRID3.nearest_index(torch.tensor([-0.06, 0.0, 0.0], dtype=torch.float64))
    assert float(ws.sdf_difference(a, b)[tuple(i.tolist())]) < 0
    assert float(ws.sdf_difference(a, b)[tuple(GRID3.nearest_index(torch.tensor([0.05, 0.0, 0.0])).tolist())]) > 0


# --------------------------------------------------------------------------- meshes
BOX_EXTENTS = (0.2, 0.14, 0.1)


def _mesh_sdf(grid, mesh, device, plane_z=0.0):
    fn = _op("sdf_mesh")
    kw = {"plane_z": plane_z} if grid.dim == 2 else {}
    out = fn(grid, mesh, device=device, **kw)
    assert out.shape == grid.shape and out.dtype == torch.float32
    return out.double().cpu()


def _udf(points, mesh):
    return R.mesh_udf_ref(
        points, torch.as_tensor(mesh.vertices, dtype=torch.float64), torch.as_tensor(mesh.faces), chunk=512
    )


def _posed_box_mesh():
    """A box mesh turned and shifted, and the body-frame points of the 3D grid nodes."""
    mesh = trimesh.creation.box(extents=BOX_EXTENTS)
    world_T_body = trimesh.transformations.euler_matrix(0.3, -0.5, 0.8)
    world_T_body[:3, 3] = [0.013, -0.021, 0.008]
    mesh.apply_transform(world_T_body)
    return mesh, torch.as_tensor(world_T_body, dtype=torch.float64)


@pytest.mark.parametrize("dim", [3, 2])
def test_mesh_box_matches_analytic(device, dim):
    mesh, world_T_body = _posed_box_mesh()
    grid = GRID3 if dim == 3 else GRID2
    pts = R.grid_points3(grid, 0.011)
    body = (pts - world_T_body[:3, 3]) @ world_T_body[:3, :3]  # R^T (x - t)
    expected = R.box_sdf_ref(body, tuple(e / 2 for e in BOX_EXTENTS))
    out = _mesh_sdf(grid, mesh, device, plane_z=0.011)
    torch.testing.assert_close(out, expected, rtol=0, atol=2e-5)


def test_mesh_sphere_matches_analytic(device):
    """An icosphere is within its sag of the sphere; its |SDF| is the exact distance to
    its triangles, and the sign that of the sphere away from the surface."""
    radius = 0.12
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=radius)
    sag = radius - float(np.linalg.norm(mesh.triangles_center, axis=1).min())
    assert sag < 0.01 * radius
    grid = GRID3
    pts = R.grid_points3(grid)
    out = _mesh_sdf(grid, mesh, device)
    torch.testing.assert_close(out, R.sphere_sdf_ref(pts, radius), rtol=0, atol=sag + 2e-5)
    # brute force over 1280 faces: on a seeded random third of the nodes
    sel = torch.randperm(out.numel(), generator=torch.Generator().manual_seed(5))[: out.numel() // 3]
    flat = pts.reshape(-1, 3)[sel]
    torch.testing.assert_close(out.flatten()[sel].abs(), _udf(flat, mesh), rtol=0, atol=2e-5)


def _check_sign(out, expected, mask, margin):
    sel = mask & (expected.abs() > margin)
    assert int((sel & (expected < 0)).sum()) > 10 and int((sel & (expected > 0)).sum()) > 10
    wrong = sel & ((out < 0) != (expected < 0))
    assert int(wrong.sum()) == 0, f"{int(wrong.sum())} of {int(sel.sum())} nodes have the wrong sign"


def _open_box():
    mesh = trimesh.creation.box(extents=BOX_EXTENTS)
    keep = ~(mesh.face_normals[:, 0] > 0.9)
    assert int((~keep).sum()) == 2
    open_box = trimesh.Trimesh(mesh.vertices, mesh.faces[keep], process=False)
    assert not open_box.is_watertight
    return open_box


def test_mesh_open_box_keeps_inside_negative(device):
    """A box with its +x face removed: nodes inside the box in its half away from the hole
    stay negative, outside nodes there stay positive."""
    grid = GRID3
    pts = R.grid_points3(grid)
    out = _mesh_sdf(grid, _open_box(), device)
    expected = R.box_sdf_ref(pts, tuple(e / 2 for e in BOX_EXTENTS))
    _check_sign(out, expected, pts[..., 0] <= 0.0, max(grid.spacing))


def test_mesh_open_box_distance_is_to_its_triangles(device):
    """|SDF| of the open box is the exact distance to the triangles it has (not to the
    missing face): the brute-force reference, which trimesh's closest_point agrees with."""
    open_box = _open_box()
    faces_before, verts_before = open_box.faces.copy(), open_box.vertices.copy()
    grid = GRID3
    pts = R.grid_points3(grid)
    out = _mesh_sdf(grid, open_box, device)
    assert np.array_equal(open_box.faces, faces_before) and np.array_equal(open_box.vertices, verts_before)
    udf = _udf(pts, open_box)
    probe = (12, 8, 8)  # inside, 0.033 from the missing face, 0.043 from the nearest real one
    _, d_trimesh, _ = trimesh.proximity.closest_point(open_box, pts[probe][None].numpy())
    assert abs(float(udf[probe]) - float(d_trimesh[0])) < 1e-9
    torch.testing.assert_close(out.abs(), udf, rtol=0, atol=2e-5)


@pytest.mark.parametrize("overlap", [False, True])
def test_mesh_several_bodies(device, overlap):
    """Two boxes in one mesh (disjoint, or overlapping): the sign is that of their union
    away from the surfaces; |SDF| is the distance to the nearest triangle of either."""
    he_a, he_b = (0.06, 0.05, 0.04), (0.04, 0.06, 0.05)
    ca, cb = (-0.08, 0.0, 0.0), ((0.08, 0.02, 0.01) if not overlap else (-0.03, 0.03, 0.01))
    a = trimesh.creation.box(extents=[2 * e for e in he_a])
    a.apply_translation(ca)
    b = trimesh.creation.box(extents=[2 * e for e in he_b])
    b.apply_translation(cb)
    mesh = trimesh.Trimesh(np.vstack([a.vertices, b.vertices]), np.vstack([a.faces, b.faces + len(a.vertices)]), process=False)
    grid = GRID3
    pts = R.grid_points3(grid)
    out = _mesh_sdf(grid, mesh, device)
    torch.testing.assert_close(out.abs(), _udf(pts, mesh), rtol=0, atol=2e-5)
    union = torch.minimum(
        R.box_sdf_ref(pts - torch.tensor(ca, dtype=torch.float64), he_a),
        R.box_sdf_ref(pts - torch.tensor(cb, dtype=torch.float64), he_b),
    )
    _check_sign(out, union, torch.ones_like(union, dtype=torch.bool), max(grid.spacing))
    if not overlap:  # disjoint bodies: the union of exact SDFs is exact
        torch.testing.assert_close(out, union, rtol=0, atol=2e-5)


@pytest.mark.parametrize("soup", [False, True], ids=["indexed", "soup"])
@pytest.mark.parametrize("flipped", ["some", "all"])
def test_mesh_inconsistent_winding(device, flipped, soup):
    """Faces with reversed winding (some of them, or all: an inside-out mesh) leave the SDF
    of the box unchanged; also for a triangle soup (every face with its own three
    vertices, as an STL file holds them, no shared vertex indices)."""
    mesh, world_T_body = _posed_box_mesh()
    if soup:
        verts, faces = mesh.triangles.reshape(-1, 3), np.arange(3 * len(mesh.faces)).reshape(-1, 3)
    else:
        verts, faces = mesh.vertices, mesh.faces.copy()
    idx = np.array([0, 3, 4, 9]) if flipped == "some" else np.arange(len(faces))
    faces[idx] = faces[idx][:, ::-1]
    bad = trimesh.Trimesh(verts, faces, process=False)
    grid = GRID3
    pts = R.grid_points3(grid)
    body = (pts - world_T_body[:3, 3]) @ world_T_body[:3, :3]
    expected = R.box_sdf_ref(body, tuple(e / 2 for e in BOX_EXTENTS))
    out = _mesh_sdf(grid, bad, device)
    torch.testing.assert_close(out.abs(), expected.abs(), rtol=0, atol=2e-5)
    _check_sign(out, expected, torch.ones_like(expected, dtype=torch.bool), max(grid.spacing))


def test_mesh_soup_consistent(device):
    """A consistently wound triangle soup (no shared vertices) gives the box SDF."""
    mesh, world_T_body = _posed_box_mesh()
    soup = trimesh.Trimesh(mesh.triangles.reshape(-1, 3), np.arange(3 * len(mesh.faces)).reshape(-1, 3), process=False)
    pts = R.grid_points3(GRID3)
    body = (pts - world_T_body[:3, 3]) @ world_T_body[:3, :3]
    expected = R.box_sdf_ref(body, tuple(e / 2 for e in BOX_EXTENTS))
    torch.testing.assert_close(_mesh_sdf(GRID3, soup, device), expected, rtol=0, atol=2e-5)


def test_mesh_hollow_body_keeps_its_cavity(device):
    """A watertight hollow box: an outward outer shell and an inward-facing inner shell
    (two components, consistently oriented, positive volume). The cavity is outside
    (positive): orientation repair must not turn the inner shell outward and fill it."""
    outer = trimesh.creation.box(extents=(0.3, 0.26, 0.24))
    inner = trimesh.creation.box(extents=(0.18, 0.14, 0.12))
    mesh = trimesh.Trimesh(
        np.vstack([outer.vertices, inner.vertices]),
        np.vstack([outer.faces, inner.faces[:, ::-1] + len(outer.vertices)]),
        process=False,
    )
    assert mesh.is_watertight and mesh.volume > 0
    pts = R.grid_points3(GRID3)
    expected = torch.maximum(R.box_sdf_ref(pts, (0.15, 0.13, 0.12)), -R.box_sdf_ref(pts, (0.09, 0.07, 0.06)))
    out = _mesh_sdf(GRID3, mesh, device)
    torch.testing.assert_close(out.abs(), expected.abs(), rtol=0, atol=2e-5)
    _check_sign(out, expected, torch.ones_like(expected, dtype=torch.bool), max(GRID3.spacing))


def test_mesh_degenerate_and_duplicate_faces(device):
    """Zero-area faces (on the box's edges) and a duplicated face change nothing."""
    box = trimesh.creation.box(extents=BOX_EXTENTS)
    edge = box.edges_unique[0]
    extra = np.array([[edge[0], edge[0], edge[1]], [edge[1], edge[1], edge[1]], box.faces[3]])
    mesh = trimesh.Trimesh(box.vertices, np.vstack([box.faces, extra]), process=False)
    pts = R.grid_points3(GRID3)
    expected = R.box_sdf_ref(pts, tuple(e / 2 for e in BOX_EXTENTS))
    torch.testing.assert_close(_mesh_sdf(GRID3, mesh, device), expected, rtol=0, atol=2e-5)


def test_reference_mesh_helpers_on_a_box():
    """The brute-force mesh distance and winding number of the reference, on a closed box."""
    mesh = trimesh.creation.box(extents=BOX_EXTENTS)
    pts = R.grid_points3(R.make_grid((9, 10, 11), extent=0.2, skew=True))
    expected = R.box_sdf_ref(pts, tuple(e / 2 for e in BOX_EXTENTS))
    torch.testing.assert_close(_udf(pts, mesh), expected.abs(), rtol=0, atol=1e-12)
    w = R.mesh_winding_ref(pts, torch.as_tensor(mesh.vertices), torch.as_tensor(mesh.faces))
    far = expected.abs() > 1e-6
    torch.testing.assert_close(w[far], (expected[far] < 0).double(), rtol=0, atol=1e-9)
