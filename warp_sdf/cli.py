"""The ``warp-sdf`` command line.

Each subcommand lives in the module that implements it and exposes two
functions, ``add_arguments(parser, subcommand)`` and ``run(args) -> int``; this file
only routes, importing the module lazily so that ``warp-sdf --help`` stays fast and
``import warp_sdf`` never pulls in newton or rerun.

Errors a user can cause print one line and a non-zero exit status, never a traceback:

* 2: usage (a bad flag, a missing or malformed input file, an input the command cannot
  use: :class:`warp_sdf.errors.UsageError`);
* 1: the job failed (any other :class:`warp_sdf.errors.WarpSdfError`);
* 130: interrupted (Ctrl-C); commands that resume say so.

``--debug`` (or ``WARP_SDF_DEBUG=1``) shows the traceback instead; ``--verbose`` (or
``WARP_SDF_VERBOSE=1``) keeps Warp's start-up banner and module-load lines, which are
hidden by default.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import importlib.util
import json
import os
import sys

__all__ = ["main", "entry", "ROUTES"]

# (command, subcommand) -> (module implementing add_arguments / run, help, resumable); a command
# without subcommands (demo) has the subcommand ""
ROUTES: dict[tuple[str, str], tuple[str, str, bool]] = {
    ("demo", ""): ("warp_sdf.demo", "The main job: plan a push with the shipped model, execute it in Newton, "
                   "record it.", False),
    ("datagen", "push"): ("warp_sdf.sim.datagen", "Generate the pushing dataset in Newton.", True),
    ("datagen", "hang"): ("warp_sdf.sim.datagen", "Generate the mug-hanging dataset in Newton.", True),
    ("train", "dynamics"): ("warp_sdf.training.train", "Train the SDF-space pushing dynamics (F_flow, F, baselines).", True),
    ("train", "hang"): ("warp_sdf.training.train", "Train the mug-hanging success model H_hang and its baselines.", True),
    ("eval", "dynamics"): ("warp_sdf.training.evaluate", "One-step prediction error of a dynamics checkpoint (Table 2).", False),
    ("eval", "hang"): ("warp_sdf.training.evaluate", "Classifier metrics of a hang checkpoint.", False),
    ("plan", "push"): ("warp_sdf.planning.commands", "Plan a push with the learned dynamics and execute it in Newton.", False),
    ("eval", "push-plan"): ("warp_sdf.planning.evaluate", "Plan and execute generated push scenes (paper Fig. 3).",
                            True),
    ("plan", "hang"): ("warp_sdf.planning.hang_commands", "Plan a mug pose with the learned H_hang and drop-test it "
                       "in Newton.", False),
    ("eval", "hang-plan"): ("warp_sdf.planning.hang_commands", "Plan and drop-test hang scenes (paper Table 1).", True),
    ("check", "push"): ("warp_sdf.sim.check", "Execute a pusher trajectory open-loop and report goal coverage.", False),
    ("check", "hang"): ("warp_sdf.sim.check", "Drop a mug from a pose and report hang success.", False),
    ("bench", "kernels"): ("warp_sdf.bench_kernels", "Benchmark the Warp kernels against the plain-torch reference.", False),
    ("bench", "sim"): ("warp_sdf.sim.bench", "Benchmark simulated scene-seconds per wall-second in Newton.", False),
    ("bench", "plan"): ("warp_sdf.planning.bench", "Benchmark the planners (--task push|hang): wall time per scene and its split.",
                        False),
    ("bench", "train"): ("warp_sdf.training.bench", "Benchmark training throughput and where its time goes.", False),
}

DEBUG_ENV = "WARP_SDF_DEBUG"
_EXIT_USAGE, _EXIT_FAILED, _EXIT_INTERRUPTED = 2, 1, 130


def _importable(module: str) -> bool:
    if module in sys.modules:
        return True
    try:
        return importlib.util.find_spec(module) is not None
    except (ModuleNotFoundError, ValueError):
        return False


def _missing_module_message(module: str) -> str:
    package = module.rsplit(".", 1)[0] if module.count(".") > 1 else module
    return (f"this installation lacks {package} (an editable install made before that package existed?); "
            f"reinstall from the checkout with `python3 -m pip install -e .`")


def _build_parser(routes) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="warp-sdf", description="Manipulation planning with learned functionals of signed-distance fields: "
        "generate data in Newton, train the models, plan pushes and mug hanging, check plans, benchmark.",
        epilog="Start with `warp-sdf demo`. `warp-sdf COMMAND SUBCOMMAND --help` for each job. "
               "Global flags (after the subcommand): --debug, --verbose.")
    commands = parser.add_subparsers(dest="command", required=True)
    groups: dict[str, argparse._SubParsersAction] = {}
    for (cmd, sub), (_module, help_text, _resumable) in routes.items():
        if not sub:
            commands.add_parser(cmd, help=help_text, description=help_text, add_help=False)
            continue
        if cmd not in groups:
            subs = " | ".join(s for (c, s) in routes if c == cmd)
            p = commands.add_parser(cmd, help=f"{cmd} {subs}")
            groups[cmd] = p.add_subparsers(dest="subcommand", required=True)
        groups[cmd].add_parser(sub, help=help_text, description=help_text, add_help=False)
    return parser


def _describe_os_error(exc: OSError) -> str:
    """One line naming the path and what to do, for the OS errors ordinary mistakes raise."""
    path = exc.filename if exc.filename is not None else "?"
    if isinstance(exc, FileNotFoundError):
        return f"{path}: no such file or directory"
    if isinstance(exc, NotADirectoryError):
        return f"{path}: a part of this path is a file, not a directory (choose another path)"
    if isinstance(exc, IsADirectoryError):
        return f"{path}: is a directory, a file was expected"
    if isinstance(exc, PermissionError):
        return f"{path}: permission denied"
    if exc.errno == errno.ENOSPC:
        return f"{path}: no space left on the device (free some space and rerun the same command)"
    return f"{path}: {exc.strerror or exc}"


def _fail(prog: str, message: str, status: int) -> int:
    print(f"{prog}: error: {message}", file=sys.stderr)
    return status


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    routes = ROUTES
    route = tuple(argv[:2])
    if argv and (argv[0], "") in routes:
        route = (argv[0], "")
    if len(route) < 2 or route not in routes:
        # no (or an unknown) subcommand: let the top-level parser print help or the error
        _build_parser(routes).parse_args(argv)
        return _EXIT_USAGE
    module_name, help_text, resumable = routes[route]
    prog = " ".join(["warp-sdf", *[r for r in route if r]])
    if not _importable(module_name):
        return _fail(prog, _missing_module_message(module_name), _EXIT_FAILED)
    parser = argparse.ArgumentParser(prog=prog, description=help_text)
    parser.add_argument("--debug", action="store_true",
                        help=f"show the full traceback of an error (or set {DEBUG_ENV}=1)")
    parser.add_argument("--verbose", action="store_true",
                        help="show Warp's start-up banner and module-load lines (or set WARP_SDF_VERBOSE=1)")
    module = importlib.import_module(module_name)
    module.add_arguments(parser, route[1])
    args = parser.parse_args(argv[1 if not route[1] else 2:])
    args.command, args.subcommand = route
    from warp_sdf._quiet import VERBOSE_ENV, env_flag

    debug = args.debug or env_flag(DEBUG_ENV)
    if args.verbose:
        os.environ[VERBOSE_ENV] = "1"  # inherited by worker processes
    if debug:
        return int(module.run(args) or 0)
    from warp_sdf.errors import UsageError, WarpSdfError

    try:
        from warp_sdf._quiet import init_warp

        init_warp()
        return int(module.run(args) or 0)
    except KeyboardInterrupt:
        hint = "; rerun the same command to resume" if resumable else ""
        print(f"\n{prog}: interrupted{hint}", file=sys.stderr)
        return _EXIT_INTERRUPTED
    except UsageError as exc:
        return _fail(prog, str(exc), _EXIT_USAGE)
    except WarpSdfError as exc:
        return _fail(prog, str(exc), _EXIT_FAILED)
    except json.JSONDecodeError as exc:  # a JSON input that the module did not name
        return _fail(prog, f"malformed JSON ({exc.msg} at line {exc.lineno} column {exc.colno})", _EXIT_USAGE)
    except OSError as exc:
        if exc.filename is None:
            raise
        return _fail(prog, _describe_os_error(exc), _EXIT_USAGE if exc.errno != errno.ENOSPC else _EXIT_FAILED)


def entry() -> None:
    """The console script (and ``python -m warp_sdf.cli``): :func:`main`, then exit.

    A process in which training started a ``torch.distributed`` process group (a ``torchrun``
    rank) exits with ``os._exit`` after flushing its streams, so that torch's collective worker
    threads, still alive, cannot abort it during interpreter shutdown (see
    ``warp_sdf.training.train.started_process_group``). Files are closed by then: checkpoints are
    written atomically, the CSV per row, the rerun recording flushed.
    """
    rc = main()
    train_module = sys.modules.get("warp_sdf.training.train")
    if train_module is not None and getattr(train_module, "started_process_group", False):
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(rc)
    sys.exit(rc)


if __name__ == "__main__":  # pragma: no cover
    entry()
