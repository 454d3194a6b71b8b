"""Write a mug mesh built outside warp-sdf's procedural family, and a hook mesh, for `plan hang`.

    python examples/foreign_mug.py OUT_DIR
    warp-sdf plan hang --mug-mesh OUT_DIR/mug.obj --hook-mesh OUT_DIR/hook.stl

The mug is a revolved cup profile (trimesh.creation.revolve) with a handle of ten overlapping
capsules: a different construction from `warp_sdf.sim.MugShape` (marching cubes of an analytic
SDF), with self-intersecting parts, as meshes from elsewhere often have (`ws.sdf_mesh` signs
them by winding number; the drop test voxelises them into boxes). Units: metres, the mug's
frame: body axis = z through the origin, handle towards +x. The hook is a procedural one in
the hooks' frame (post on the z axis, ground z = 0, bar towards +x).
"""

import sys
from pathlib import Path

import numpy as np
import trimesh


def foreign_mug(radius=0.04, height=0.095, wall=0.005, handle_arc=0.03, handle_tube=0.0055) -> trimesh.Trimesh:
    R, H, w = radius, height, wall
    profile = np.array([[0, -H / 2], [R, -H / 2], [R, H / 2], [R - w, H / 2], [R - w, -H / 2 + w], [0, -H / 2 + w]])
    parts = [trimesh.creation.revolve(profile, sections=48)]
    th = np.linspace(-1.45, 1.45, 10)
    pts = np.stack([R - 0.004 + handle_arc * np.cos(th), np.zeros_like(th), handle_arc * np.sin(th)], 1)
    for p, q in zip(pts[:-1], pts[1:]):
        d = q - p
        cap = trimesh.creation.capsule(height=float(np.linalg.norm(d)), radius=handle_tube, count=[12, 12])
        cap.apply_transform(trimesh.geometry.align_vectors([0, 0, 1.0], d / np.linalg.norm(d)))
        cap.apply_translation((p + q) / 2)
        parts.append(cap)
    return trimesh.util.concatenate(parts)


def main(out: str) -> None:
    from warp_sdf import sim

    d = Path(out)
    d.mkdir(parents=True, exist_ok=True)
    foreign_mug().export(d / "mug.obj")
    sim.sample_hook(np.random.default_rng(11)).mesh().export(d / "hook.stl")
    print(f"wrote {d / 'mug.obj'} and {d / 'hook.stl'}")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "out/meshes")
