"""Procedural shapes: meshes are closed and match their parameters, collision models match
the meshes, a mug's handle hole stays open, sampling is seeded, the goal fits every object."""

from __future__ import annotations

import math

import numpy as np
import pytest

from warp_sdf.sim import shapes as S
from warp_sdf.sim.geometry import polygon_area


def _rotate(q, v):
    q = np.asarray(q, dtype=np.float64)
    u, w = q[:3], q[3]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def _primitive_sdf(prim, p):
    """Signed distance of points p (M, 3) to a box / sphere / capsule / cylinder primitive (plain numpy)."""
    pose = np.asarray(prim.pose, dtype=np.float64)
    qc = pose[3:] * np.array([-1, -1, -1, 1.0])
    local = np.stack([_rotate(qc, x - pose[:3]) for x in p])
    if prim.kind == "box":
        d = np.abs(local) - np.asarray(prim.params)
        return np.linalg.norm(np.maximum(d, 0), axis=1) + np.minimum(d.max(1), 0)
    if prim.kind == "sphere":
        return np.linalg.norm(local, axis=1) - prim.params[0]
    if prim.kind == "capsule":
        r, hh = prim.params
        z = np.clip(local[:, 2], -hh, hh)
        return np.linalg.norm(local - np.column_stack([0 * z, 0 * z, z]), axis=1) - r
    if prim.kind == "cylinder":
        r, hh = prim.params
        dr = np.hypot(local[:, 0], local[:, 1]) - r
        dz = np.abs(local[:, 2]) - hh
        return np.hypot(np.maximum(dr, 0), np.maximum(dz, 0)) + np.minimum(np.maximum(dr, dz), 0)
    raise AssertionError(prim.kind)


def _model_sdf(prims, p):
    return np.min([_primitive_sdf(pr, p) for pr in prims], axis=0)


# ---------------------------------------------------------------------------------- pushing


@pytest.mark.parametrize("kind", S.PUSH_KINDS + S.PUSH_OOD_KINDS)
def test_push_shape_mesh_is_closed_prism_of_footprint(kind):
    shape = S.sample_push_shape(7, kind=kind)
    mesh = shape.mesh()
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume == pytest.approx(shape.area * shape.height, rel=1e-9)
    np.testing.assert_allclose(mesh.bounds[:, 2], [-shape.height / 2, shape.height / 2], atol=1e-12)
    # origin at the footprint's area centroid: the mesh's centre of mass projects onto it
    np.testing.assert_allclose(mesh.center_mass, [0.0, 0.0, 0.0], atol=1e-9)
    # convex parts tile the footprint: areas add up, each part is CCW and convex
    part_areas = [polygon_area(p) for p in shape.convex_parts]
    assert all(a > 0 for a in part_areas)
    assert sum(part_areas) == pytest.approx(shape.area, rel=1e-9)
    for p in shape.convex_parts:
        e = np.roll(p, -1, 0) - p
        cross = e[:, 0] * np.roll(e[:, 1], -1) - e[:, 1] * np.roll(e[:, 0], -1)
        assert np.all(cross >= -1e-15)
    # the collision model has the mesh's volume (disjoint pieces)
    vol = 0.0
    for prim in shape.primitives:
        if prim.kind == "box":
            vol += 8 * np.prod(prim.params)
        else:
            import trimesh

            vol += trimesh.Trimesh(prim.vertices).convex_hull.volume
    assert vol == pytest.approx(mesh.volume, rel=1e-9)


def test_box_and_l_shape_geometry():
    box = S.box_shape(0.1, 0.06, 0.05)
    np.testing.assert_allclose(box.footprint.min(0), [-0.05, -0.03])
    np.testing.assert_allclose(box.footprint.max(0), [0.05, 0.03])
    assert box.primitives[0].kind == "box"
    np.testing.assert_allclose(box.primitives[0].params, [0.05, 0.03, 0.025])
    ell = S.l_shape(0.1, 0.08, 0.04, 0.03, 0.06)
    assert ell.area == pytest.approx(0.1 * 0.03 + 0.04 * 0.05)
    assert [p.kind for p in ell.primitives] == ["box", "box"]
    # centroid of the L: area-weighted mean of the two rectangles' centres
    c = (0.1 * 0.03 * np.array([0.05, 0.015]) + 0.04 * 0.05 * np.array([0.02, 0.055])) / ell.area
    np.testing.assert_allclose(ell.footprint[0], -c, atol=1e-12)


def test_push_sampling_is_seeded_and_in_range():
    a = [S.sample_push_shape(s).params for s in range(20)]
    b = [S.sample_push_shape(s).params for s in range(20)]
    assert a == b
    assert len({tuple(sorted(p.items())) for p in a}) == 20
    kinds = {S.sample_push_shape(s).kind for s in range(40)}
    assert kinds == set(S.PUSH_KINDS)
    for s in range(200):
        shape = S.sample_push_shape(s)
        ext = shape.footprint.max(0) - shape.footprint.min(0)
        assert np.all(ext >= S.PUSH_SIDE_RANGE[0] - 1e-12) and np.all(ext <= S.PUSH_SIDE_RANGE[1] + 1e-12)
    radii = np.array([S.sample_pusher_radius(s) for s in range(100)])
    assert radii.min() >= S.PUSHER_RADIUS_RANGE[0] and radii.max() <= S.PUSHER_RADIUS_RANGE[1]
    assert S.sample_pusher_radius(3) == S.sample_pusher_radius(3)


def test_goal_region_fits_every_in_distribution_object():
    goal = S.goal_region(seed=5)
    assert np.all(np.abs(np.asarray(goal.center)) <= 0.35 - 2 * goal.half_extent + 1e-12)
    for s in range(300):
        shape = S.sample_push_shape(s)
        mid = 0.5 * (shape.footprint.min(0) + shape.footprint.max(0))  # bounding-box centre, body frame
        assert goal.contains(shape, (goal.center[0] - mid[0], goal.center[1] - mid[1], 0.0))
    # and the largest box still fits at a small yaw, not at 45 degrees
    big = S.box_shape(0.12, 0.12)
    assert goal.contains(big, (*goal.center, math.radians(10)))
    assert not goal.contains(big, (*goal.center, math.radians(45)))
    np.testing.assert_allclose(S.goal_region(center=(0.1, -0.05)).polygon.mean(0), [0.1, -0.05])


def test_shape_arguments_are_checked():
    with pytest.raises(ValueError, match="size_x"):
        S.box_shape(-0.1, 0.05)
    with pytest.raises(ValueError, match="arm_x"):
        S.l_shape(0.1, 0.1, 0.12, 0.03)
    with pytest.raises(ValueError, match="kind"):
        S.sample_push_shape(0, kind="sphere")
    with pytest.raises(TypeError, match="seed"):
        S.sample_mug("abc")
    with pytest.raises(ValueError, match="family"):
        S.sample_hook(0, family="spiral")
    with pytest.raises(ValueError, match="wall_thickness"):
        S.MugShape(0.03, 0.08, 0.04, 0.02, 0.005, 1.5, 0.0)
    # handles: a tube as thick as the arc, ends off the body, no hole between arc and wall
    with pytest.raises(ValueError, match="handle_tube_radius"):
        S.MugShape(0.04, 0.09, 0.005, 0.03, 0.031, 1.5, 0.0)
    with pytest.raises(ValueError, match="must lie on the body"):
        S.MugShape(0.04, 0.09, 0.005, 0.03, 0.005, 1.5, 0.03)
    with pytest.raises(ValueError, match="no hole"):
        S.MugShape(0.04, 0.09, 0.005, 0.01, 0.005, 0.5, 0.0)
    # every sampled mug has a hole (the widest disk through it is at most hole_width across)
    assert min(S.sample_mug(i).hole_width for i in range(200)) > 0.004


# ---------------------------------------------------------------------------------- mugs and hooks


def _volume_by_voxels(sdf_fn, lo, hi, h):
    axes = [np.arange(lo[i] + h / 2, hi[i], h) for i in range(3)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    return float((sdf_fn(pts) < 0).sum()) * h**3


def test_mug_mesh_is_closed_and_matches_analytic_sdf():
    mug = S.sample_mug(11)
    mesh = mug.mesh()
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert len(mesh.split(only_watertight=False)) == 1
    b = mug.bounds
    np.testing.assert_allclose(mesh.bounds, b, atol=mug.mesh_spacing)
    ref = _volume_by_voxels(mug.sdf_points, b[0] - 0.002, b[1] + 0.002, 0.0006)
    assert mesh.volume == pytest.approx(ref, rel=0.03)
    # mesh vertices lie on the analytic zero level set (marching cubes error < one cell)
    d = mug.sdf_points(mesh.vertices[::50])
    assert np.abs(d).max() < mug.mesh_spacing


def _hole_point(mug):
    c = mug.handle_center
    x_in = c[0] + mug.handle_arc_radius - mug.handle_tube_radius  # inner edge of the handle
    return np.array([0.5 * (mug.body_radius + x_in), 0.0, c[2]])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_mug_handle_hole_stays_open_in_mesh_and_collision_model(seed):
    mug = S.sample_mug(seed)
    p = _hole_point(mug)[None]
    clearance = 0.5 * (mug.handle_center[0] + mug.handle_arc_radius - mug.handle_tube_radius - mug.body_radius)
    assert mug.sdf_points(p)[0] == pytest.approx(clearance, abs=1e-9)
    assert not mug.mesh().contains(p)[0]
    assert mug.mesh().convex_hull.contains(p)[0]  # a single hull would fill the hole
    assert _model_sdf(mug.primitives, p)[0] > 0.8 * clearance
    # the collision model agrees with the analytic SDF on the mesh surface (within the
    # polygonal wall's and the capsule chain's approximation error)
    v = mug.mesh().vertices[::40]
    polygon_err = mug.body_radius * (1 / math.cos(math.pi / mug.wall_segments) - 1)
    chord_err = mug.handle_arc_radius * (1 - math.cos(mug.handle_half_angle / mug.handle_segments))
    bound = polygon_err + chord_err + mug.mesh_spacing
    assert np.abs(_model_sdf(mug.primitives, v)).max() < bound


@pytest.mark.parametrize("family", S.HOOK_FAMILIES)
def test_hook_mesh_and_primitives_agree(family):
    hook = S.sample_hook(3, family=family)
    mesh = hook.mesh()
    assert mesh.is_watertight and len(mesh.split(only_watertight=False)) == 1
    assert mesh.bounds[0, 2] == pytest.approx(0.0, abs=hook.mesh_spacing)  # stands on the ground
    v = mesh.vertices[::30]
    v = v[v[:, 2] > 2 * hook.mesh_spacing]  # the post is cut flat at the ground, the capsule is not
    # capsules are exact: the collision model is the analytic shape
    np.testing.assert_allclose(_model_sdf(hook.primitives, v), hook.sdf_points(v), atol=1e-9)
    assert np.abs(hook.sdf_points(v)).max() < hook.mesh_spacing
    pl = hook.bar_polyline()
    np.testing.assert_allclose(pl[0], [0.0, 0.0, hook.bar_height])
    seg = np.linalg.norm(np.diff(pl, axis=0), axis=1).sum()
    expected = hook.bar_length + (hook.tip_length if family == "angled" else 0.0)
    assert seg == pytest.approx(expected, rel=1e-9)
    if family != "straight":  # the tip turns up beyond the straight bar's direction
        d_last = pl[-1] - pl[-2]
        assert math.atan2(d_last[2], d_last[0]) > hook.bar_tilt + 0.2


def test_mug_and_hook_sampling_is_seeded():
    assert S.sample_mug(4).to_dict() == S.sample_mug(4).to_dict()
    assert S.sample_mug(4).to_dict() != S.sample_mug(5).to_dict()
    assert S.sample_hook(4).to_dict() == S.sample_hook(4).to_dict()
    fams = {S.sample_hook(s).family for s in range(30)}
    assert fams == set(S.HOOK_FAMILIES)
    for s in range(50):
        m = S.sample_mug(s)
        hp = m.handle_points(32)
        # the handle stays within the body's height
        assert hp[:, 2].max() + m.handle_tube_radius <= m.body_height / 2 + 1e-9
        assert hp[:, 2].min() - m.handle_tube_radius >= -m.body_height / 2 - 1e-9


# ---------------------------------------------------------------------------------- SDFs from the kernel core


def _require_sdf_mesh():
    import warp_sdf

    if not hasattr(warp_sdf, "sdf_mesh"):
        pytest.skip("warp_sdf.sdf_mesh not available yet (kernel core)")
    return warp_sdf


def test_push_shape_sdf_on_task_grid_matches_box_distance():
    ws = _require_sdf_mesh()
    grid = ws.Grid(lo=(-0.35, -0.35), hi=(0.35, 0.35), shape=(140, 140))
    box = S.box_shape(0.1, 0.06, 0.06)
    phi = box.sdf(grid).detach().cpu().double().numpy()
    pts = grid.points().detach().cpu().double().numpy().reshape(-1, 2)
    d = np.abs(pts) - np.array([0.05, 0.03])
    ref = np.linalg.norm(np.maximum(d, 0), axis=1) + np.minimum(d.max(1), 0)
    np.testing.assert_allclose(phi.reshape(-1), ref, atol=1e-5)


def test_mug_sdf_on_3d_grid_matches_analytic():
    ws = _require_sdf_mesh()
    mug = S.sample_mug(2)
    grid = ws.Grid(lo=(-0.08, -0.08, -0.08), hi=(0.08, 0.08, 0.08), shape=(24, 24, 24))
    phi = mug.sdf(grid).detach().cpu().double().numpy().reshape(-1)
    pts = grid.points().detach().cpu().double().numpy().reshape(-1, 3)
    ref = mug.sdf_points(pts)
    # The analytic CSG field (max for the cup's cavity) has the exact zero set but only bounds
    # the distance from below; the mesh SDF is the distance to the marching-cubes surface,
    # which lies within one cell of the zero set.
    h = mug.mesh_spacing
    clear = np.abs(ref) > 2 * h
    assert np.all(np.sign(phi[clear]) == np.sign(ref[clear]))
    out = ref > 0
    assert np.all(phi[out] >= ref[out] - h)
    near = np.abs(ref) < 0.004
    np.testing.assert_allclose(phi[near], ref[near], atol=h + 1e-3)


def test_goal_region_sdf_is_the_shifted_square():
    ws = _require_sdf_mesh()
    grid = ws.Grid(lo=(-0.35, -0.35), hi=(0.35, 0.35), shape=(140, 140))
    goal = S.goal_region(center=(0.1, -0.05))
    phi = goal.sdf(grid).detach().cpu().double().numpy().reshape(-1)
    pts = grid.points().detach().cpu().double().numpy().reshape(-1, 2)
    d = np.abs(pts - np.array([0.1, -0.05])) - goal.half_extent
    ref = np.linalg.norm(np.maximum(d, 0), axis=1) + np.minimum(d.max(1), 0)
    np.testing.assert_allclose(phi, ref, atol=1e-6)
