"""shared.priority: the control loop's thread gets real time where allowed, and falls back cleanly where not.

The fall-back runs in a child process that has given up the right to real time: ``RLIMIT_RTPRIO`` and
``RLIMIT_NICE`` 0 and, when the tests run as root, a switch to an unprivileged user (root's
CAP_SYS_NICE ignores the limits).
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading

import pytest

from shared import priority
from tests.support import ROOT

NOBODY = 65534

WITHOUT_RIGHTS = f"""
import os, resource, sys, threading
sys.path.insert(0, {str(ROOT)!r})
from shared import priority
resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
resource.setrlimit(resource.RLIMIT_NICE, (0, 0))
if os.geteuid() == 0:
    os.setgid({NOBODY})
    os.setuid({NOBODY})
out = [str(os.getpriority(os.PRIO_PROCESS, 0))]
t = threading.Thread(target=lambda: out.extend([priority.realtime(), priority.current(), priority.background(),
                                                priority.current()]))
t.start(); t.join()
print("\\n".join(out + [priority.current()]))
"""


def test_without_the_rights_the_loop_stays_normal_and_says_why():
    proc = subprocess.run([sys.executable, "-c", WITHOUT_RIGHTS], capture_output=True, text=True, timeout=60,
                          cwd="/")
    assert proc.returncode == 0, proc.stderr
    start, said, during, background, after, main = proc.stdout.splitlines()  # start: the nice it inherited
    assert said.startswith("no real-time priority (Operation not permitted) and no raised nice "
                           f"(Permission denied): normal priority (nice {start})"), said
    assert during == f"SCHED_OTHER nice {start}"
    lowered = max(int(start), priority.BACKGROUND_NICE)
    assert background == f"background priority: nice {lowered}" and after == f"SCHED_OTHER nice {lowered}"
    assert main == f"SCHED_OTHER nice {start}"  # only the calling thread changed


def _in_thread(fn):
    out = []
    t = threading.Thread(target=lambda: out.append((fn(), priority.current())))
    t.start()
    t.join()
    return out[0]


@pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="no sched_setscheduler here")
def test_with_the_rights_the_calling_thread_alone_is_real_time():
    try:
        limit = __import__("resource").getrlimit(__import__("resource").RLIMIT_RTPRIO)[0]
    except (ImportError, ValueError):
        limit = 0
    said, now = _in_thread(priority.realtime)
    if os.geteuid() != 0 and limit < priority.RT_PRIORITY:
        assert said.startswith("no real-time priority"), said  # this machine gives no rights: the fall-back
        return
    assert said == f"real-time priority: SCHED_FIFO {priority.RT_PRIORITY}"
    assert now == f"SCHED_FIFO {priority.RT_PRIORITY}"
    assert priority.current().startswith("SCHED_OTHER")  # the test's own thread is untouched
