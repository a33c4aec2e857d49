"""The README's set-up from a fresh clone: a new virtual environment, then the test command passes.

The inner run is a subset of the suite (it cannot be this very test again); CI itself runs the
whole suite from a fresh clone of main.
"""

import os
import shutil
import subprocess

import pytest

from tests.support import ROOT

# A new venv installs every dependency (minutes on a loaded machine): the suite's 600 s per test would
# cut this test off before its own timeouts could say which step hung.
CLONE_TIMEOUT_S, RUN_TIMEOUT_S = 120, 900
pytestmark = [pytest.mark.setup, pytest.mark.slow, pytest.mark.timeout(CLONE_TIMEOUT_S + RUN_TIMEOUT_S + 60)]


@pytest.mark.skipif(shutil.which("git") is None or not (ROOT / ".git").exists(), reason="needs a git checkout")
def test_fresh_clone_sets_itself_up_and_passes(tmp_path):
    clone = tmp_path / "clone"
    subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True, timeout=CLONE_TIMEOUT_S)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("VIRTUAL_ENV", "PYTHONPATH"))}
    env["MANNEQUIN_VENV"] = str(tmp_path / "venv")
    # pip's byte-compiling of every installed package is a third of the set-up's CPU (59 -> 40 s measured)
    # and not what is tested here: the modules the run imports are compiled as they are imported
    env["PIP_NO_COMPILE"] = "1"
    env["PATH"] = os.pathsep.join(p for p in env.get("PATH", "").split(os.pathsep) if ".venv" not in p)
    # -n 0: three small files gain nothing from workers (the CI run itself shows the workers set up)
    out = subprocess.run(["./run", "test", "-q", "-n", "0", "-p", "no:cacheprovider", "tests/test_cli.py",
                          "tests/test_config.py", "tests/test_messages.py"],
                         cwd=clone, env=env, capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert " passed" in out.stdout
    assert (tmp_path / "venv" / "bin" / "mannequin").exists()
