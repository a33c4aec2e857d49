"""Two separate processes exchange a message over Zenoh on localhost, through a router process."""

import subprocess

from tests.support import PYTHON, ROOT, Proc


def test_ping_pong_between_processes(router, tmp_path):
    pong = Proc([PYTHON, "-m", "tests.procs.ping_pong", "pong", router], "pong", tmp_path)
    try:
        pong.wait_for("pong ready", 20)
        out = subprocess.run([PYTHON, "-m", "tests.procs.ping_pong", "ping", router], cwd=ROOT,
                             capture_output=True, text=True, timeout=30)
        assert out.returncode == 0, out.stderr
        assert out.stdout.strip() == "pong:ping"
    finally:
        pong.stop()
