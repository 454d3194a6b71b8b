"""Simulation in the loop: Newton scenes (CPU device), task settings, dataset generation and reading, plan checking.

Imported lazily: ``import warp_sdf`` does not import newton; ``from warp_sdf import sim``
does not either until a scene is built.
"""

from __future__ import annotations

import importlib

# public name -> submodule of warp_sdf.sim that defines it
_EXPORTS = {
    # scenes.py
    "push_episode": "scenes",
    "push_episodes": "scenes",
    "hang_test": "scenes",
    "hang_tests": "scenes",
    "PushSceneConfig": "scenes",
    "PushBatch": "scenes",
    "HangResult": "scenes",
    "HangSceneConfig": "scenes",
    # shapes.py
    "PushShape": "shapes",
    "MugShape": "shapes",
    "HookShape": "shapes",
    "sample_push_shape": "shapes",
    "sample_pusher_radius": "shapes",
    "sample_mug": "shapes",
    "sample_hook": "shapes",
    "goal_region": "shapes",
    "GoalRegion": "shapes",
    "handle_threaded": "scenes",
    # tasks.py
    "PushTask": "tasks",
    "HangTask": "tasks",
    "mug_grid_pose": "tasks",
    "mug_centred_pose": "tasks",
    # check.py
    "check_push_plan": "check",
    "check_hang_plan": "check",
    "goal_coverage": "check",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        module = importlib.import_module(f"warp_sdf.sim.{_EXPORTS[name]}")
        return getattr(module, name)
    raise AttributeError(f"module 'warp_sdf.sim' has no attribute {name!r}")


def __dir__():
    return __all__
