"""Scheduling priority of the calling thread: real time for the control loop, below normal for heavy work.

On Linux scheduling policy and nice value belong to each thread, so these change only the thread that
calls them (a process's other threads, Zenoh's included, keep theirs). Neither ever raises: what the
system allowed is returned as a sentence for the caller's log.

- :func:`realtime`: ``SCHED_FIFO`` at a modest priority; without the right to (no ``CAP_SYS_NICE`` and
  ``RLIMIT_RTPRIO`` below it) a raised nice value; without that either, the thread stays as it was.
  deploy/README.md says what a lab PC needs (``LimitRTPRIO=`` in the unit, or ``rtprio`` in
  /etc/security/limits.conf for the group that runs it).
- :func:`background`: nice :data:`BACKGROUND_NICE` for the optimizer's job thread (model planning,
  report pictures) and calibration fits, so they yield the cores to the services' I/O.
"""

from __future__ import annotations

import os
import threading

RT_PRIORITY = 10  # SCHED_FIFO 1..99: above every normal thread, well below the kernel's own (threaded IRQs at 50)
RAISED_NICE = -10  # the fallback of the control loop without real-time rights
BACKGROUND_NICE = 5  # heavy work: yields to normal threads (a third of their share), still gets idle cores


def _tid() -> int:
    return threading.get_native_id()


def _nice() -> int:
    return os.getpriority(os.PRIO_PROCESS, _tid())


def realtime(priority: int = RT_PRIORITY) -> str:
    """Make the calling thread ``SCHED_FIFO`` at ``priority``, else raise its nice value; say which."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))  # 0: the calling thread
        return f"real-time priority: SCHED_FIFO {priority}"
    except (AttributeError, OSError) as exc:  # no such call (not Linux), or no right to it
        rt_error = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
    try:
        os.setpriority(os.PRIO_PROCESS, _tid(), RAISED_NICE)
        return f"no real-time priority ({rt_error}): nice {_nice()} instead"
    except (AttributeError, OSError) as exc:
        why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
    try:
        now = f"nice {_nice()}"
    except (AttributeError, OSError):
        now = "unchanged"
    return (f"no real-time priority ({rt_error}) and no raised nice ({why}): normal priority ({now}); see "
            "deploy/README.md, 'Priority'")


def background(nice: int = BACKGROUND_NICE) -> str:
    """Lower the calling thread to nice ``nice`` (never raises it: lowering needs no right, undoing does)."""
    try:
        before = _nice()
        if before < nice:
            os.setpriority(os.PRIO_PROCESS, _tid(), nice)
        return f"background priority: nice {_nice()}"
    except (AttributeError, OSError) as exc:
        return f"background priority not set ({exc})"


def current() -> str:
    """The calling thread's policy and nice value, e.g. ``SCHED_FIFO 10`` or ``SCHED_OTHER nice 10``."""
    try:
        policy = os.sched_getscheduler(0)
        if policy in (os.SCHED_FIFO, os.SCHED_RR):
            name = "SCHED_FIFO" if policy == os.SCHED_FIFO else "SCHED_RR"
            return f"{name} {os.sched_getparam(0).sched_priority}"
        return f"SCHED_OTHER nice {_nice()}"
    except (AttributeError, OSError) as exc:
        return f"unknown ({exc})"
