"""Process lifecycle shared by every service: stop on SIGINT/SIGTERM, and wait without missing it."""

from __future__ import annotations

import signal
import threading


def stop_on_signals(signals=(signal.SIGINT, signal.SIGTERM)) -> threading.Event:
    """An event that SIGINT/SIGTERM set (handlers installed here, in the main thread)."""
    stop = threading.Event()
    for sig in signals:
        signal.signal(sig, lambda *_: stop.set())
    return stop


def wait_until_stopped(stop: threading.Event, poll_s: float = 0.5) -> None:
    """Block until ``stop`` is set. The wait is timed: with Zenoh's threads about, an untimed wait
    was seen never to run the SIGTERM handler (about 1 run in 5 under the launcher)."""
    while not stop.wait(poll_s):
        pass
