"""Process lifecycle: a service stops on SIGINT/SIGTERM and waits without missing it; a client that owns a
job turns every way it can be stopped (a signal, its output closed) into a cancel (``OwnerStop``)."""

from __future__ import annotations

import errno
import os
import select
import signal
import stat
import sys
import threading
import time
from typing import Callable


# How often a SignalStop's wait looks at its flag.
STOP_POLL_S = 0.05


class SignalStop:
    """A stop flag with :class:`threading.Event`'s interface that a signal handler may set.

    ``threading.Event`` cannot be set from a handler: the handler runs in the main thread between two of
    its bytecodes, and when those were inside ``Event.wait`` (holding the event's lock) ``set`` waits for
    that lock for ever. Seen: a service stuck in ``Event.set`` under its own ``wait``, never stopping on
    SIGTERM, about 1 run in 10 (tests/deploy/test_launcher.py, the launcher SIGKILLed). Here no method
    takes a lock: setting is one assignment, and ``wait`` polls every STOP_POLL_S. ``received`` lists the
    signals that came, in order (Ctrl-C's exit status is 130, a service manager's SIGTERM a clean 0).
    """

    def __init__(self):
        self._flag = False
        self.received: list[int] = []

    def set(self) -> None:
        self._flag = True

    def is_set(self) -> bool:
        return self._flag

    def wait(self, timeout: float | None = None) -> bool:
        """True once set; False if ``timeout`` seconds passed first."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self._flag:
            left = STOP_POLL_S if deadline is None else min(deadline - time.monotonic(), STOP_POLL_S)
            if left <= 0:
                return False
            time.sleep(left)
        return True

    def on_signal(self, signum, _frame=None) -> None:
        self.received.append(signum)
        self._flag = True


def stop_on_signals(signals=(signal.SIGINT, signal.SIGTERM)) -> SignalStop:
    """An event that SIGINT/SIGTERM set (handlers installed here, in the main thread)."""
    stop = SignalStop()
    for sig in signals:
        signal.signal(sig, stop.on_signal)
    return stop


def wait_until_stopped(stop: SignalStop | threading.Event, poll_s: float = 0.5) -> None:
    """Block until ``stop`` is set. The wait is timed: with Zenoh's threads about, an untimed wait
    was seen never to run the SIGTERM handler (about 1 run in 5 under the launcher)."""
    while not stop.wait(poll_s):
        pass


# ----------------------------------------------------------------------------------------------------
# a command-line client that owns a job: every way it can be stopped is a cancel, never a silent exit

EXIT_OUTPUT_CLOSED = 128 + signal.SIGPIPE  # 141: what a shell reports for a writer whose reader went away
OWNER_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
_CLOSED_ERRNOS = (errno.EPIPE, errno.EIO)  # a reader gone (pipe), a terminal gone (hang-up)


def silence_output(stream) -> None:
    """Point ``stream``'s file descriptor at /dev/null: what is still buffered, and all later output, goes
    nowhere instead of raising again (Python docs, signal module, "Note on SIGPIPE")."""
    try:
        fd = stream.fileno()
    except (AttributeError, OSError, ValueError):  # not a real file (a test's capture)
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, fd)
    finally:
        os.close(devnull)


class ClosedSafeStream:
    """A text stream whose writes and flushes report a closed reader to ``on_closed`` instead of raising."""

    def __init__(self, stream, on_closed: Callable[[], None]):
        self._stream, self._on_closed = stream, on_closed

    def _guard(self, fn, *args):
        try:
            return fn(*args)
        except OSError as exc:
            if not (isinstance(exc, BrokenPipeError) or exc.errno in _CLOSED_ERRNOS):
                raise
            silence_output(self._stream)
            self._on_closed()
            return None

    def write(self, text: str):
        return self._guard(self._stream.write, text)

    def flush(self) -> None:
        self._guard(self._stream.flush)

    def __getattr__(self, name: str):  # fileno, isatty, encoding, ...: the stream's own
        return getattr(self._stream, name)


class OwnerStop:
    """Why a client that owns a job must stop early: SIGINT, SIGTERM, SIGHUP, or its output closed.

    ``install()`` (main thread) replaces the signals' handlers with ones that only record, so no
    exception lands inside a Zenoh call, and wraps stdout and stderr so that a write to a closed pipe
    or a hung-up terminal records the stop (``EXIT_OUTPUT_CLOSED``) and the client carries on silently.
    The client's loop checks ``requested`` (``check_output()`` also notices a pipe whose reader went
    while nothing was written), cancels its job, waits for the rig to be brought to rest and exits with
    ``exit_code``: 128 + the signal's number (130 for Ctrl-C, 143 SIGTERM, 129 SIGHUP), 141 for the pipe.
    """

    def __init__(self) -> None:
        self.event = SignalStop()  # set from its handlers: a threading.Event there can deadlock (SignalStop)
        self.reason: int | None = None  # the first signal's number, or SIGPIPE for closed output
        self.signals = 0
        # True while no job is owned (starting a stack, a computation): a signal then also raises
        # KeyboardInterrupt in the main thread, the quickest way out of work with nothing to cancel
        self.interrupt = False
        self._saved: dict = {}

    @property
    def requested(self) -> bool:
        return self.event.is_set()

    @property
    def exit_code(self) -> int | None:
        return None if self.reason is None else 128 + self.reason

    def what(self) -> str:
        if self.reason is None:
            return ""
        if self.reason == signal.SIGPIPE:
            return "output closed"
        return "Ctrl-C" if self.reason == signal.SIGINT else signal.Signals(self.reason).name

    def _record(self, reason: int) -> None:
        if self.reason is None:
            self.reason = reason
        self.event.set()

    def _on_signal(self, signum, _frame) -> None:
        self.signals += 1
        self._record(signum)
        if self.interrupt:
            raise KeyboardInterrupt

    def output_closed(self) -> None:
        self._record(signal.SIGPIPE)

    def check_output(self) -> bool:
        """True (and the stop recorded) once stdout is a pipe with no reader left, written to or not."""
        if self.reason == signal.SIGPIPE:
            return True
        try:
            fd = sys.stdout.fileno()
            if not stat.S_ISFIFO(os.fstat(fd).st_mode):
                return False
            poller = select.poll()
            poller.register(fd, 0)  # POLLERR is always reported: the pipe's read end is closed
            gone = any(ev & select.POLLERR for _, ev in poller.poll(0))
        except (AttributeError, OSError, ValueError):
            return False
        if gone:
            silence_output(sys.stdout)
            self.output_closed()
        return gone

    def install(self) -> "OwnerStop":
        for sig in OWNER_SIGNALS:
            self._saved[sig] = signal.signal(sig, self._on_signal)
        self._saved["streams"] = (sys.stdout, sys.stderr)
        sys.stdout = ClosedSafeStream(sys.stdout, self.output_closed)
        sys.stderr = ClosedSafeStream(sys.stderr, self.output_closed)
        return self

    def uninstall(self) -> None:
        """The previous handlers and streams back (a closed one already points at /dev/null)."""
        for sig in OWNER_SIGNALS:
            if sig in self._saved:
                signal.signal(sig, self._saved.pop(sig))
        if "streams" in self._saved:
            out, err = self._saved.pop("streams")
            if isinstance(sys.stdout, ClosedSafeStream):
                sys.stdout = out
            if isinstance(sys.stderr, ClosedSafeStream):
                sys.stderr = err

    def __enter__(self) -> "OwnerStop":
        return self.install()

    def __exit__(self, *exc) -> None:
        self.uninstall()
