"""The ``warp-sdf`` command line.

Each subcommand lives in the module that implements it and exposes two
functions, ``add_arguments(parser)`` and ``run(args) -> int``; this file only
routes, importing the module lazily so that ``warp-sdf --help`` stays fast and
``import warp_sdf`` never pulls in newton or rerun.
"""

from __future__ import annotations

import argparse
import importlib
import sys

__all__ = ["main"]

# (command, subcommand) -> module implementing add_arguments / run
_ROUTES: dict[tuple[str, str | None], tuple[str, str]] = {
    ("bench", "kernels"): ("warp_sdf.bench_kernels", "Benchmark the Warp kernels against the plain-torch reference."),
    ("bench", "sim"): ("warp_sdf.sim.bench", "Benchmark simulated scene-seconds per wall-second in Newton."),
    ("datagen", "push"): ("warp_sdf.sim.datagen", "Generate the pushing dataset in Newton."),
    ("datagen", "hang"): ("warp_sdf.sim.datagen", "Generate the mug-hanging dataset in Newton."),
    ("check", "push"): ("warp_sdf.sim.check", "Execute a pusher trajectory open-loop and report goal coverage."),
    ("check", "hang"): ("warp_sdf.sim.check", "Drop a mug from a pose and report hang success."),
}


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="warp-sdf", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    groups: dict[str, argparse._SubParsersAction] = {}
    for (cmd, sub), (module, help_text) in _ROUTES.items():
        if cmd not in groups:
            p = commands.add_parser(cmd, help=f"{cmd} subcommands")
            groups[cmd] = p.add_subparsers(dest="subcommand", required=True)
        groups[cmd].add_parser(sub, help=help_text, description=help_text, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    route = tuple(argv[:2])
    if len(route) < 2 or route not in _ROUTES:
        # no (or an unknown) subcommand: let the top-level parser print help or the error
        _build_parser().parse_args(argv)
        return 2
    module_name, help_text = _ROUTES[route]
    module = importlib.import_module(module_name)
    parser = argparse.ArgumentParser(prog=f"warp-sdf {route[0]} {route[1]}", description=help_text)
    module.add_arguments(parser, route[1])
    args = parser.parse_args(argv[2:])
    args.command, args.subcommand = route
    return int(module.run(args) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
