"""Helpers of the deploy tests: fake-service commands, process liveness."""

from __future__ import annotations

import json
from pathlib import Path

from deploy.launcher import ServiceSpec
from tests.support import PYTHON

FAKE = ["-m", "tests.deploy.procs.fake_service"]


def fake_spec(name: str, endpoint: str, state: Path, *extra: str, **kw) -> ServiceSpec:
    return ServiceSpec(name=name, argv=(PYTHON, *FAKE, name, "--connect", endpoint, "--state", str(state), *extra),
                       **kw)


def starts(state: Path) -> list[dict]:
    """The records the fake service wrote, one per start."""
    if not state.exists():
        return []
    return [json.loads(line) for line in state.read_text().splitlines() if line.strip()]


def pid_alive(pid: int) -> bool:
    """True if the process exists and is not a zombie."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"
