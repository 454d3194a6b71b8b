"""The command line as a user meets it: one line per ordinary mistake, exit statuses, quiet Warp."""

import os
import subprocess
import sys
import types

import pytest

from warp_sdf import cli
from warp_sdf.errors import UsageError, WarpSdfError


def _fake_route(monkeypatch, run, resumable=True):
    """Route ``warp-sdf fake job`` to a module whose ``run`` is ``run`` (the CLI's own
    handling is under test here, not a job)."""
    module = types.ModuleType("warp_sdf_fake_job")
    module.add_arguments = lambda parser, sub: parser.add_argument("--x", default="1")
    module.run = run
    monkeypatch.setitem(sys.modules, "warp_sdf_fake_job", module)
    monkeypatch.setitem(cli.ROUTES, ("fake", "job"), ("warp_sdf_fake_job", "a fake job", resumable))


@pytest.mark.parametrize(
    "exc, status, text",
    [
        (UsageError("scene.json: the goal is smaller than the object"), 2, "scene.json: the goal is smaller"),
        (WarpSdfError("shard-00003.npz: checksum mismatch"), 1, "shard-00003.npz: checksum mismatch"),
        (FileNotFoundError(2, "No such file or directory", "plan.json"), 2, "plan.json: no such file"),
        (NotADirectoryError(20, "Not a directory", "out/file/x"), 2, "out/file/x: a part of this path is a file"),
        (KeyboardInterrupt(), 130, "interrupted; rerun the same command to resume"),
    ],
)
def test_errors_are_one_line_with_status(monkeypatch, capsys, exc, status, text):
    def run(args):
        raise exc

    _fake_route(monkeypatch, run)
    assert cli.main(["fake", "job"]) == status
    err = capsys.readouterr().err
    assert text in err
    assert "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_interrupt_of_a_job_that_does_not_resume(monkeypatch, capsys):
    def run(args):
        raise KeyboardInterrupt

    _fake_route(monkeypatch, run, resumable=False)
    assert cli.main(["fake", "job"]) == 130
    err = capsys.readouterr().err
    assert "interrupted" in err and "resume" not in err


def test_debug_shows_the_traceback(monkeypatch):
    def run(args):
        raise UsageError("bad scene")

    _fake_route(monkeypatch, run)
    with pytest.raises(UsageError, match="bad scene"):
        cli.main(["fake", "job", "--debug"])
    monkeypatch.setenv(cli.DEBUG_ENV, "1")
    with pytest.raises(UsageError, match="bad scene"):
        cli.main(["fake", "job"])


def test_a_bug_is_not_hidden(monkeypatch):
    def run(args):
        raise ZeroDivisionError("a real bug")

    _fake_route(monkeypatch, run)
    with pytest.raises(ZeroDivisionError):
        cli.main(["fake", "job"])


def test_status_of_a_successful_job_and_of_usage(monkeypatch, capsys):
    _fake_route(monkeypatch, lambda args: 0 if args.x == "1" else 3)
    assert cli.main(["fake", "job"]) == 0
    assert cli.main(["fake", "job", "--x", "2"]) == 3
    with pytest.raises(SystemExit) as info:
        cli.main(["fake", "job", "--no-such-flag"])
    assert info.value.code == 2
    with pytest.raises(SystemExit) as info:
        cli.main(["no-such-command", "x"])
    assert info.value.code == 2


def test_every_route_has_its_module():
    """A route whose module is gone would vanish from --help silently: every route's module
    must be importable."""
    missing = [route for route, (module, _h, _r) in cli.ROUTES.items()
               if not cli._importable(module)]
    assert missing == []


def test_a_route_whose_package_is_not_installed_says_how_to_fix_it(monkeypatch, capsys):
    """A stale editable install (made before a package existed) shows every command in --help, and
    the missing one answers with a line naming the package and the reinstall, not argparse's
    'invalid choice'."""
    monkeypatch.setitem(cli.ROUTES, ("fake", "job"), ("warp_sdf.no_such_package.jobs", "a fake job", False))
    assert cli.main(["fake", "job"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "warp_sdf.no_such_package" in err[0] and "pip install -e ." in err[0]
    with pytest.raises(SystemExit):
        cli.main(["--help"])
    assert "fake" in capsys.readouterr().out


def test_missing_plan_file_in_a_real_process(tmp_path):
    """A real process: a missing plan gives one line naming it, status 2, and no Warp
    start-up noise (banner, CUDA driver warning) on stderr."""
    env = {k: v for k, v in os.environ.items() if k not in ("WARP_SDF_VERBOSE", cli.DEBUG_ENV)}
    missing = tmp_path / "nope.json"
    proc = subprocess.run([sys.executable, "-m", "warp_sdf.cli", "check", "push", "--plan", str(missing)],
                          capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert str(missing) in lines[0]
    assert "Warp" not in proc.stderr and "CUDA" not in proc.stderr


def test_entry_ends_a_process_group_rank_without_interpreter_shutdown(monkeypatch):
    """The console script exits with main()'s status; after training started a torch.distributed
    process group it exits through os._exit (torch's collective threads, still alive, can abort
    a process during interpreter shutdown), with the same status and its output flushed."""
    from warp_sdf.training import train as train_module

    _fake_route(monkeypatch, lambda args: int(args.x))
    monkeypatch.setattr(sys, "argv", ["warp-sdf", "fake", "job", "--x", "3"])
    hard = []
    monkeypatch.setattr(os, "_exit", lambda code: hard.append(code))
    monkeypatch.setattr(train_module, "started_process_group", False)
    with pytest.raises(SystemExit) as info:
        cli.entry()
    assert info.value.code == 3 and hard == []
    monkeypatch.setattr(train_module, "started_process_group", True)
    with pytest.raises(SystemExit):  # the patched os._exit returns; sys.exit follows it
        cli.entry()
    assert hard == [3]
