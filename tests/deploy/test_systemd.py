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
