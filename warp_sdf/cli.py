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
        sp = groups[cmd].add_parser(sub, help=help_text, description=help_text)
        sp.set_defaults(_module=module)
        # argument definitions are cheap to import only for the chosen subcommand
        sp.set_defaults(_needs_args=True)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = _build_parser()
    # Parse once to find the route, then again with the module's own arguments.
    known, _ = parser.parse_known_args(argv)
    module = importlib.import_module(known._module)
    parser = argparse.ArgumentParser(prog=f"warp-sdf {known.command} {known.subcommand}",
                                     description=_ROUTES[(known.command, known.subcommand)][1])
    module.add_arguments(parser, known.subcommand)
    args = parser.parse_args(argv[2:])
    args.subcommand = known.subcommand
    return int(module.run(args) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
