"""The ``mannequin`` command."""

import subprocess

from shared.cli import COMMANDS, load_command
from tests.support import ROOT, mannequin


def run(*args, timeout=60):
    return subprocess.run(mannequin(*args), cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def test_help_lists_every_command():
    out = run("--help")
    assert out.returncode == 0
    for name in COMMANDS:
        assert f"  {name} " in out.stdout


def test_every_command_loads():
    for name in COMMANDS:
        assert callable(load_command(name)), name


def test_unknown_command_is_an_error():
    out = run("fly")
    assert out.returncode == 2 and "invalid choice" in out.stderr


def test_status_reports_without_services(router):
    out = run("status", "--connect", router, "--timeout", "0.5")
    assert out.returncode == 1, out.stderr  # no service answered: a script can tell
    assert "rig 'sim': 0 service(s) present" in out.stdout and "Traceback" not in out.stderr


def test_ctrl_c_while_a_command_loads_is_exit_130_without_a_traceback(monkeypatch, capsys):
    # a subcommand's imports (open3d, zenoh) take up to a second: Ctrl-C then came before any handler
    import shared.cli

    def interrupted(name):
        raise KeyboardInterrupt

    monkeypatch.setattr(shared.cli, "load_command", interrupted)
    assert shared.cli.main(["status"]) == 130
    assert "Traceback" not in capsys.readouterr().err
