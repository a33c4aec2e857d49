"""Fixtures of the C firmware tests: one host build per session (in a temporary directory, so engineers
running the suite side by side in one working tree never share build outputs)."""

from __future__ import annotations

import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.support import ROOT

FIRMWARE = ROOT / "firmware_bridge" / "firmware"


@dataclass(frozen=True)
class FirmwareBuild:
    """Where the host build put its executables."""

    dir: Path

    def make(self, *targets: str, timeout_s: float = 240) -> subprocess.CompletedProcess:
        return run_make(self.dir, *targets, timeout_s=timeout_s)

    @property
    def host(self) -> Path:  # the firmware on the simulated rig, under ASan/UBSan
        return self.dir / "mannequin-fw-host-san"

    @property
    def codec(self) -> Path:
        return self.dir / "fw-codec"


def run_make(build_dir: Path, *targets: str, timeout_s: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run(["make", "-j2", "-C", str(FIRMWARE), f"BUILD={build_dir}", *targets],
                          capture_output=True, text=True, timeout=timeout_s)


def need_toolchain() -> None:
    missing = [t for t in ("make", "cc") if shutil.which(t) is None]
    if missing:
        pytest.skip(f"no C toolchain ({', '.join(missing)} not found): ./run installs gcc and make from its apt list")


@pytest.fixture(scope="session")
def firmware_build(tmp_path_factory) -> FirmwareBuild:
    """Build the sanitized host firmware and the codec tool once."""
    need_toolchain()
    build = FirmwareBuild(tmp_path_factory.mktemp("firmware-build"))
    r = build.make("host-san", "codec-tool")
    assert r.returncode == 0, f"host firmware build failed:\n{r.stdout[-4000:]}\n{r.stderr[-4000:]}"
    return build
