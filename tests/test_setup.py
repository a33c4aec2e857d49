"""The README's set-up from a fresh clone: a new virtual environment, then the test command passes.

The inner run is a subset of the suite (it cannot be this very test again); CI itself runs the
whole suite from a fresh clone of main.
"""

import os
import shutil
import subprocess

import pytest

from tests.support import ROOT

pytestmark = [pytest.mark.setup, pytest.mark.slow]


@pytest.mark.skipif(shutil.which("git") is None or not (ROOT / ".git").exists(), reason="needs a git checkout")
def test_fresh_clone_sets_itself_up_and_passes(tmp_path):
    clone = tmp_path / "clone"
    subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True, timeout=120)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("VIRTUAL_ENV", "PYTHONPATH"))}
    env["MANNEQUIN_VENV"] = str(tmp_path / "venv")
    env["PATH"] = os.pathsep.join(p for p in env.get("PATH", "").split(os.pathsep) if ".venv" not in p)
    out = subprocess.run(["./run", "test", "-q", "-p", "no:cacheprovider", "tests/test_cli.py",
                          "tests/test_config.py", "tests/test_messages.py"],
                         cwd=clone, env=env, capture_output=True, text=True, timeout=1500)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert " passed" in out.stdout
    assert (tmp_path / "venv" / "bin" / "mannequin").exists()
