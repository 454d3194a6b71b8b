"""What the planner probes in this folder share: one push scene and the planner's config from the command line
(``--model --select --shoot --seed --index --kind --threads --json``), and a stack of named stages that wrapped
functions push while they run (``plan_op_count.py``, ``cache_churn.py``)."""

from __future__ import annotations

import argparse
import functools


def add_scene_arguments(ap: argparse.ArgumentParser, threads: int) -> None:
    """The scene and planner options (the default rule's shooting unless --select violation)."""
    ap.add_argument("--model", default=None)
    ap.add_argument("--select", default=None, choices=["rollout", "violation"])
    ap.add_argument("--shoot", type=int, default=None)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--index", type=int, default=0)
    ap.add_argument("--kind", default="box", choices=["box", "l_shape"])
    ap.add_argument("--threads", type=int, default=threads)
    ap.add_argument("--json", default=None)


def select_and_shoot(args) -> tuple:
    """``(select, shoot)``: the arguments', or the commands' defaults."""
    from warp_sdf.planning.commands import DEFAULT_SELECT, DEFAULT_SHOOT

    select = args.select or DEFAULT_SELECT
    return select, args.shoot if args.shoot is not None else (DEFAULT_SHOOT if select == "rollout" else 0)


class Stages:
    """The stage now running (:attr:`now`, ``"other"`` outside every wrapped function)."""

    def __init__(self):
        self._stack = ["other"]

    @property
    def now(self) -> str:
        return self._stack[-1]

    def wrap(self, name: str, f):
        """``f``, with stage ``name`` pushed while it runs."""
        @functools.wraps(f)
        def g(*a, **k):
            self._stack.append(name)
            try:
                return f(*a, **k)
            finally:
                self._stack.pop()
        return g
