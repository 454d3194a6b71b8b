"""Headless rerun recordings (.rrd) of scenes, SDF observations, contacts and scalars.

No viewer is spawned: a recording is a :class:`rerun.RecordingStream` whose sink
is a file (``rec.save(path)``); open it later with ``rerun FILE.rrd``. rerun is
imported inside the functions, so ``import warp_sdf`` does not need it.

Entity layout used by datagen and plan checking (``<p>`` is a scene prefix such
as ``push/scene_0003``)::

    config                       static TextDocument: the resolved job config (JSON)
    <p>/world/object             Transform3D per step (SE(2) lifted to z-rotation, or SE(3))
    <p>/world/object/mesh        static Mesh3D in the body frame
    <p>/world/pusher             Transform3D per step;  .../mesh static Mesh3D
    <p>/world/goal               static LineStrips3D (goal polygon outline)
    <p>/sdf/object               Image (float32 SDF values [m], T(q_t)[phi_0] on the grid)
    <p>/sdf/pusher               Image, likewise
    <p>/contact                  Scalars: 1 when object and pusher touch, else 0
    <p>/plots/<name>             Scalars: x, y, theta, coverage, success ...

Timeline ``step`` (sequence) for per-step data. :func:`read_recording` loads a
recording back into plain Python (entity path -> component -> list of rows), which
the tests use for round trips.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

__all__ = [
    "new_recording",
    "log_config",
    "log_mesh",
    "log_pose",
    "log_sdf_image",
    "log_scalar",
    "log_contact",
    "log_polygon",
    "render_sdf_2d",
    "record_push_episode",
    "record_hang_scene",
    "read_recording",
]


def new_recording(path, application_id: str = "warp_sdf", recording_id: str | None = None, config=None):
    """Create a recording that streams to the file ``path`` (.rrd), no viewer.

    Args:
        path: output file; parent directories are created.
        application_id: rerun application id.
        recording_id: stable id (e.g. derived from the seed) or None for a random one.
        config: optional resolved config (dataclass or mapping), logged at ``config``.
    Returns:
        ``rerun.RecordingStream``; call ``rec.flush()`` (or let it go) when done.
    """
    import rerun as rr

    path = Path(path)
    if path.suffix != ".rrd":
        raise ValueError(f"path must end in .rrd, got {str(path)!r}")
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream(application_id, recording_id=recording_id)
    rec.save(str(path))
    if config is not None:
        log_config(rec, config)
    return rec


def log_config(rec, config, entity: str = "config") -> None:
    """Log a config (dataclass or mapping) as a static JSON text document."""
    import dataclasses

    import rerun as rr

    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        config = dataclasses.asdict(config)
    text = json.dumps(config, indent=1, sort_keys=True, default=lambda o: np.asarray(o).tolist())
    rec.log(entity, rr.TextDocument(text, media_type="text/plain"), static=True)


def _set_step(rec, step):
    if step is not None:
        rec.set_time("step", sequence=int(step))


def log_mesh(rec, entity: str, mesh, color=None) -> None:
    """Log a trimesh mesh (body frame) statically at ``entity``.

    Args:
        mesh: trimesh.Trimesh, or a pair (vertices (V, 3) [m], faces (F, 3) int).
        color: optional RGB(A) 0..255 applied to every vertex.
    """
    import rerun as rr

    if isinstance(mesh, tuple):
        verts, faces = mesh
    else:
        verts, faces = mesh.vertices, mesh.faces
    verts = np.asarray(verts, dtype=np.float32)
    faces = np.asarray(faces, dtype=np.uint32)
    kwargs = {}
    if color is not None:
        kwargs["vertex_colors"] = np.tile(np.asarray(color, dtype=np.uint8), (len(verts), 1))
    rec.log(entity, rr.Mesh3D(vertex_positions=verts, triangle_indices=faces, **kwargs), static=True)


def _pose_to_transform(pose):
    import rerun as rr

    q = np.asarray(pose, dtype=np.float64)
    if q.shape == (3,):
        half = 0.5 * q[2]
        return rr.Transform3D(translation=[q[0], q[1], 0.0],
                              quaternion=rr.Quaternion(xyzw=[0.0, 0.0, math.sin(half), math.cos(half)]))
    if q.shape == (7,):
        return rr.Transform3D(translation=q[:3], quaternion=rr.Quaternion(xyzw=q[3:]))
    raise ValueError(f"pose must be SE(2) [x, y, theta] or SE(3) [x, y, z, qx, qy, qz, qw], got shape {q.shape}")


def log_pose(rec, entity: str, pose, step: int | None = None, z: float = 0.0) -> None:
    """Log a pose as a Transform3D. SE(2) poses are lifted to a rotation about z at height ``z`` [m]."""
    _set_step(rec, step)
    q = np.asarray(pose, dtype=np.float64)
    if q.shape == (3,) and z:
        half = 0.5 * q[2]
        q = np.array([q[0], q[1], z, 0.0, 0.0, math.sin(half), math.cos(half)])
    rec.log(entity, _pose_to_transform(q))


def log_sdf_image(rec, entity: str, phi, step: int | None = None) -> None:
    """Log a 2D SDF sampled on a grid as a float32 image.

    Args:
        phi: (nx, ny) SDF values [m] indexed ``phi[i, j]`` with i along x (grid
            convention). The image is transposed so rows run along y.
    """
    import rerun as rr

    a = phi.detach().cpu().numpy() if hasattr(phi, "detach") else np.asarray(phi)
    if a.ndim != 2:
        raise ValueError(f"phi must be a 2D array (nx, ny), got shape {a.shape}")
    _set_step(rec, step)
    rec.log(entity, rr.Image(np.ascontiguousarray(a.T.astype(np.float32))))


def log_scalar(rec, entity: str, value: float, step: int | None = None) -> None:
    """Log one scalar sample at ``entity`` (a plot series)."""
    import rerun as rr

    _set_step(rec, step)
    rec.log(entity, rr.Scalars([float(value)]))


def log_contact(rec, entity: str, touching: bool, step: int | None = None, point=None) -> None:
    """Log a contact flag as a 0/1 scalar, and the contact point (3,) [m] when given."""
    import rerun as rr

    log_scalar(rec, entity, 1.0 if touching else 0.0, step)
    if point is not None:
        rec.log(entity + "/point", rr.Points3D([np.asarray(point, dtype=np.float32)], radii=0.004))


def log_polygon(rec, entity: str, polygon, z: float = 0.0, color=(40, 200, 80)) -> None:
    """Log a closed 2D polygon (n, 2) [m] as a static line strip at height ``z``."""
    import rerun as rr

    p = np.asarray(polygon, dtype=np.float32)
    strip = np.concatenate([p, p[:1]], axis=0)
    strip = np.concatenate([strip, np.full((len(strip), 1), z, np.float32)], axis=1)
    rec.log(entity, rr.LineStrips3D([strip], colors=[color]), static=True)


def render_sdf_2d(phi0, grid, pose) -> np.ndarray:
    """Render the observation T(q)[phi_0] on ``grid`` for an SE(2) pose.

    Uses ``warp_sdf.transform`` (the kernel core).

    Args:
        phi0: (nx, ny) body-frame SDF [m] on ``grid``.
        grid: 2D :class:`warp_sdf.Grid`.
        pose: SE(2) [x, y, theta] [m, rad].
    Returns:
        (nx, ny) float32 array [m].
    """
    import torch

    import warp_sdf as ws

    phi_t = torch.as_tensor(np.asarray(phi0), dtype=torch.float32)
    q = torch.as_tensor(np.asarray(pose, dtype=np.float32))
    with torch.no_grad():
        out = ws.transform(phi_t, grid, q)
    return out.detach().cpu().numpy().astype(np.float32)


def record_push_episode(rec, prefix: str, scene: Mapping[str, Any], grid=None, object_mesh=None,
                        pusher_radius: float | None = None, goal_polygon=None, image_every: int = 1,
                        extra_scalars: Mapping[str, Sequence[float]] | None = None) -> None:
    """Log one pushing episode: meshes, poses over time, SDF images, contact, plots.

    Args:
        rec: recording from :func:`new_recording`.
        prefix: entity prefix, e.g. ``"push/scene_0003"``.
        scene: mapping with ``object_pose`` (T, 3), ``pusher_xy`` (T, 2), optional
            ``contact`` (T,) bool, ``sdf_object`` / ``sdf_pusher`` (nx, ny) body-frame SDFs.
        grid: the 2D grid the SDFs live on (needed for images).
        object_mesh: trimesh.Trimesh of the object (body frame), optional.
        pusher_radius: [m], for the pusher sphere mesh.
        goal_polygon: (m, 2) world polygon [m], optional.
        image_every: log SDF images every this many steps (images dominate file size).
        extra_scalars: name -> (T,) series logged under ``<prefix>/plots/<name>``.
    """
    obj = np.asarray(scene["object_pose"], dtype=np.float64)
    pxy = np.asarray(scene["pusher_xy"], dtype=np.float64)
    if obj.ndim != 2 or obj.shape[1] != 3:
        raise ValueError(f"scene['object_pose'] must be (T, 3), got {obj.shape}")
    if pxy.shape != (len(obj), 2):
        raise ValueError(f"scene['pusher_xy'] must be ({len(obj)}, 2), got {pxy.shape}")
    contact = scene.get("contact")
    if object_mesh is not None:
        log_mesh(rec, f"{prefix}/world/object/mesh", object_mesh, color=(90, 170, 230))
    if pusher_radius is not None:
        import trimesh

        log_mesh(rec, f"{prefix}/world/pusher/mesh", trimesh.creation.icosphere(2, radius=float(pusher_radius)),
                 color=(240, 200, 40))
    if goal_polygon is not None:
        log_polygon(rec, f"{prefix}/world/goal", goal_polygon)
    phi_o = scene.get("sdf_object")
    phi_p = scene.get("sdf_pusher")
    for t in range(len(obj)):
        log_pose(rec, f"{prefix}/world/object", obj[t], step=t)
        log_pose(rec, f"{prefix}/world/pusher", np.array([pxy[t, 0], pxy[t, 1], 0.0]), step=t,
                 z=float(pusher_radius) if pusher_radius else 0.0)
        log_scalar(rec, f"{prefix}/plots/x", obj[t, 0], step=t)
        log_scalar(rec, f"{prefix}/plots/y", obj[t, 1], step=t)
        log_scalar(rec, f"{prefix}/plots/theta", obj[t, 2], step=t)
        if contact is not None:
            log_contact(rec, f"{prefix}/contact", bool(contact[t]), step=t)
        if extra_scalars:
            for name, series in extra_scalars.items():
                log_scalar(rec, f"{prefix}/plots/{name}", series[t], step=t)
        if grid is not None and t % max(1, int(image_every)) == 0:
            if phi_o is not None:
                log_sdf_image(rec, f"{prefix}/sdf/object", render_sdf_2d(phi_o, grid, obj[t]), step=t)
            if phi_p is not None:
                log_sdf_image(rec, f"{prefix}/sdf/pusher", render_sdf_2d(phi_p, grid, [pxy[t, 0], pxy[t, 1], 0.0]),
                              step=t)


def record_hang_scene(rec, prefix: str, mug_mesh, hook_mesh, mug_poses, success=None, collision_free=None,
                      final_poses=None) -> None:
    """Log a hanging scene: the hook, and the mug at each labelled pose (one per step).

    Args:
        mug_mesh, hook_mesh: trimesh meshes; the hook in world coordinates, the mug in its frame.
        mug_poses: (P, 7) SE(3) start poses [m, xyzw quaternion].
        success, collision_free: optional (P,) bool labels, logged as 0/1 scalars.
        final_poses: optional (P, 7) poses after the drop, logged at ``<prefix>/world/mug_final``.
    """
    poses = np.asarray(mug_poses, dtype=np.float64).reshape(-1, 7)
    log_mesh(rec, f"{prefix}/world/hook/mesh", hook_mesh, color=(160, 160, 160))
    log_mesh(rec, f"{prefix}/world/mug/mesh", mug_mesh, color=(220, 90, 60))
    if final_poses is not None:
        log_mesh(rec, f"{prefix}/world/mug_final/mesh", mug_mesh, color=(90, 200, 90))
    for k, q in enumerate(poses):
        log_pose(rec, f"{prefix}/world/mug", q, step=k)
        if final_poses is not None:
            log_pose(rec, f"{prefix}/world/mug_final", np.asarray(final_poses)[k], step=k)
        if success is not None:
            log_scalar(rec, f"{prefix}/plots/success", float(bool(success[k])), step=k)
        if collision_free is not None:
            log_scalar(rec, f"{prefix}/plots/collision_free", float(bool(collision_free[k])), step=k)


def read_recording(path) -> dict[str, dict[str, list]]:
    """Load an .rrd file back: entity path -> column name -> list of row values.

    Column names are rerun's (``"Scalars:scalars"``, ``"Transform3D:translation"``,
    ``"Image:buffer"``, ``"step"`` ...); rows of chunks of the same entity are
    concatenated in file order. Uses ``rerun.chunk.RrdReader``.
    """
    from rerun.chunk import RrdReader

    out: dict[str, dict[str, list]] = {}
    for chunk in RrdReader(str(path)).stream():
        batch = chunk.to_record_batch()
        cols = out.setdefault(chunk.entity_path, {})
        for name in batch.schema.names:
            if name in ("log_time", "rerun.controls.RowId"):
                continue  # nanosecond timestamps / ids: not useful and not all convertible
            cols.setdefault(name, []).extend(batch.column(name).to_pylist())
    return out
