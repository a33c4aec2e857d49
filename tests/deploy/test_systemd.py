"""The systemd units name real subcommands and configs, and systemd-analyze accepts them."""

from __future__ import annotations

import configparser
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from shared.cli import COMMANDS
from tests.support import ROOT

UNITS = ROOT / "deploy" / "systemd"
SERVICES = ("sim", "bridge", "scanner", "optimizer")


def _unit(path: Path) -> configparser.ConfigParser:
    cp = configparser.ConfigParser(strict=False, interpolation=None)
    cp.optionxform = str
    cp.read(path)
    return cp


def test_units_run_existing_subcommands_and_configs():
    for path in sorted(UNITS.glob("*.service")):
        argv = shlex.split(_unit(path)["Service"]["ExecStart"])
        assert argv[0] == "/opt/mannequin/.venv/bin/mannequin", path.name
        command = argv[1]
        if command == "%i":
            assert all(s in COMMANDS for s in SERVICES)
        else:
            assert command in COMMANDS, f"{path.name}: no subcommand {command!r}"
        for arg in argv:
            if arg.startswith("/etc/mannequin/zenoh/") and "%i" not in arg:
                assert (ROOT / "deploy" / "zenoh" / Path(arg).name).exists(), f"{path.name}: {arg}"
    assert _unit(UNITS / "mannequin@.service")["Service"]["KillMode"] == "control-group"


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is missing")
def test_systemd_analyze_verify(tmp_path):
    exe = Path(sys.executable).parent / "mannequin"
    for path in UNITS.glob("*.service"):
        text = path.read_text().replace("/opt/mannequin/.venv/bin/mannequin", str(exe))
        names = [f"mannequin@{s}.service" for s in SERVICES] if path.name == "mannequin@.service" else [path.name]
        for name in names:
            (tmp_path / name).write_text(text)
    for drop_in in UNITS.glob("*.service.d"):  # verify reads the drop-ins beside the units
        shutil.copytree(drop_in, tmp_path / drop_in.name)
    units = sorted(str(p) for p in tmp_path.glob("*.service"))
    proc = subprocess.run(["systemd-analyze", "verify", "--man=no", *units], capture_output=True, text=True,
                          timeout=60)
    problems = [line for line in (proc.stdout + proc.stderr).splitlines()
                if "mannequin" in line and "network-online.target" not in line]
    assert proc.returncode == 0 and not problems, proc.stdout + proc.stderr


def test_the_bridge_may_raise_its_loop_to_real_time_and_the_optimizer_runs_below_normal():
    """The limits the bridge's loop needs for shared.priority.realtime, in both ways to run it."""
    from shared import priority

    bridge = _unit(UNITS / "mannequin@bridge.service.d" / "priority.conf")["Service"]
    stack = _unit(UNITS / "mannequin-stack.service")["Service"]
    for unit in (bridge, stack):
        assert int(unit["LimitRTPRIO"]) >= priority.RT_PRIORITY
        assert int(unit["LimitNICE"]) <= priority.RAISED_NICE  # "-10": the nice value the fall-back asks for
    assert bridge["CPUSchedulingPolicy"] == "other" and int(bridge["Nice"]) < 0  # real time: the loop thread only
    optimizer = _unit(UNITS / "mannequin@optimizer.service.d" / "priority.conf")["Service"]
    assert optimizer["CPUSchedulingPolicy"] == "batch" and 0 < int(optimizer["Nice"]) <= priority.BACKGROUND_NICE
    assert int(optimizer["CPUWeight"]) < 100  # between units (cgroups) only the weight counts, not Nice=


def _environment(path: Path) -> dict[str, str]:
    """Every ``Environment=NAME=VALUE`` of a unit (configparser keeps only the last of repeated keys)."""
    env = {}
    for line in path.read_text().splitlines():
        if line.startswith("Environment="):
            for item in shlex.split(line.partition("=")[2]):
                name, _, value = item.partition("=")
                env[name] = value
    return env


def test_the_units_that_run_the_optimizer_give_its_run_folders_a_writable_home(monkeypatch):
    """The service user has no home (useradd -r) and ProtectHome=yes hides /home: the default run folder
    ~/.local/share/mannequin/runs could not be made and the optimizer exited 1 at every start."""
    from shared.config import user_runs_dir

    for name in ("mannequin@.service", "mannequin-stack.service"):  # %i is optimizer too; up runs it
        service = _unit(UNITS / name)["Service"]
        assert service["ProtectHome"] == "yes" and service["User"] == "mannequin", name
        state = Path("/var/lib") / service["StateDirectory"]  # made and owned by User= before ExecStart
        env = _environment(UNITS / name)
        assert "XDG_DATA_HOME" in env, f"{name}: run folders would go to the service user's missing home"
        monkeypatch.setenv("XDG_DATA_HOME", env["XDG_DATA_HOME"])
        assert user_runs_dir().is_relative_to(state), (name, user_runs_dir())
