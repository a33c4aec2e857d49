"""The serial link: pyserial ``serial_for_url`` with one reader thread, bounded queues, automatic reconnect.

Like pyserial's ``threaded.ReaderThread`` one thread owns reading; a port error of any kind closes the
port, counts a disconnect and the thread reopens ``port`` every ``reconnect_s`` (a symlink that points
at a new pty, a USB device that re-enumerates under the same name). Frames go into a bounded deque the
control loop drains each tick; a full deque drops the oldest (counted).

Writes go through :func:`write_all`, not pyserial's ``Serial.write``: pyserial 3.5 compares its write
timeout with the clock *after* a complete ``os.write``, so a writer held off the CPU or the GIL for
longer than the timeout was told "Write timeout" for bytes that had all gone out (issue 25). What the
timeout is for is a line that takes no bytes (a stalled adapter, a far end that stopped reading until
the buffer filled): ``write_all`` faults only when the kernel itself saw the port not writable for
``[serial] write_timeout_s`` (a ``select`` that timed out), which a scheduling stall cannot fake.
"""

from __future__ import annotations

import os
import select
import threading
import time
from collections import deque

import serial

from shared import priority
from shared.config import SerialConfig

from . import protocol as p

RX_QUEUE_FRAMES = 256


def _raw_fd(port) -> int | None:
    """The non-blocking file descriptor under ``port`` (a device or pty), or None (a pyserial URL)."""
    try:
        fd = port.fileno()
    except (AttributeError, OSError, ValueError):  # loop://, socket://: no fd of a serial device
        return None
    return fd if isinstance(fd, int) and not os.get_blocking(fd) else None


def write_all(port, data: bytes, stall_s: float) -> None:
    """Write every byte of ``data``; ``SerialTimeoutException`` only if the line took no byte for ``stall_s``.

    Progress is judged by the kernel: a short write or EAGAIN waits in ``select`` for the port to take
    bytes again, and only a ``select`` that ran out is a stall. A thread delayed after (or between) its
    writes is not. Ports without a device fd (pyserial URLs) use their own ``write``.
    """
    fd = _raw_fd(port)
    if fd is None:
        port.write(data)
        return
    view = memoryview(data)
    total = len(view)
    while view:
        try:
            n = os.write(fd, view)
        except BlockingIOError:
            n = 0
        if n:
            view = view[n:]
            continue
        _, ready, _ = select.select([], [fd], [], stall_s)
        if not ready:
            raise serial.SerialTimeoutException(f"line stalled: it took no byte for {stall_s * 1e3:.0f} ms "
                                                f"({total - len(view)} of {total} bytes written)")


class SerialLink:
    """A self-reconnecting framed serial link (thread-safe ``send``/``take_frames``)."""

    def __init__(self, cfg: SerialConfig, realtime: bool = True):
        self.cfg = cfg
        # the reader feeds the control loop: real time like it, or a GIL it holds while a busy machine keeps
        # it off the CPU would hold the loop up too (a priority inversion)
        self.realtime = realtime
        self.priority = ""
        self.decoder = p.FrameDecoder()
        self.encoder = p.FrameEncoder()
        self._frames: deque[p.Frame] = deque(maxlen=RX_QUEUE_FRAMES)
        self._lock = threading.Lock()  # frames, counters
        self._write_lock = threading.Lock()  # the port object against close
        self._port: serial.SerialBase | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.generation = 0  # +1 on every successful open
        self.reconnects = 0
        self.disconnects = 0
        self.queue_drops = 0
        self.write_errors = 0
        self.frames_sent = 0
        self.last_error = ""
        self.last_frame_mono = 0.0

    # -- lifecycle ----------------------------------------------------------------------------------
    def start(self) -> "SerialLink":
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="serial-reader", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._close("stopped")
        if self._thread is not None:
            self._thread.join(5)

    @property
    def started(self) -> bool:
        """Whether ``start()`` ran (its reader thread owns the port until ``stop()``)."""
        return self._thread is not None

    @property
    def connected(self) -> bool:
        return self._port is not None

    # -- I/O ----------------------------------------------------------------------------------------
    def send(self, message: p.MessageType) -> bool:
        """Encode and write one message; False (and the link is dropped) if the port fails."""
        with self._write_lock:
            port = self._port
            if port is None:
                return False
            wire = self.encoder.encode(message)
            try:
                write_all(port, wire, self.cfg.write_timeout_s)
                self.frames_sent += 1
                return True
            except (serial.SerialException, serial.SerialTimeoutException, OSError, TypeError) as exc:
                self.write_errors += 1
                err = f"write failed: {exc}"
        self._close(err)
        return False

    def take_frames(self) -> list[p.Frame]:
        with self._lock:
            out = list(self._frames)
            self._frames.clear()
            return out

    def stats(self) -> dict:
        s = self.decoder.stats
        with self._lock:
            return {"frames": s.frames, "bytes": s.bytes, "crc_errors": s.crc_errors, "frame_errors": s.other_errors,
                    "overruns": s.overruns, "seq_gaps": s.seq_gaps, "reconnects": self.reconnects,
                    "disconnects": self.disconnects, "queue_drops": self.queue_drops,
                    "write_errors": self.write_errors, "frames_sent": self.frames_sent,
                    "connected": self.connected, "last_error": self.last_error, "reader_priority": self.priority}

    # -- the reader thread --------------------------------------------------------------------------
    def _open(self) -> bool:
        try:
            # exclusive: a second bridge (or mannequin doctor's own handshake) on a port one already holds
            # is refused instead of splitting its bytes (flock; pyserial URLs like loop:// ignore it)
            port = serial.serial_for_url(self.cfg.port, baudrate=self.cfg.baud, timeout=self.cfg.timeout_s,
                                         write_timeout=self.cfg.write_timeout_s, exclusive=True)
            port.reset_input_buffer()
        except (serial.SerialException, OSError, ValueError) as exc:
            self.last_error = f"cannot open {self.cfg.port}: {exc}"
            return False
        with self._lock:
            self.decoder.reset()
            self._frames.clear()
        with self._write_lock:
            self._port = port
        if self.generation > 0:
            self.reconnects += 1
        self.generation += 1
        return True

    def _close(self, reason: str) -> None:
        with self._write_lock:
            port, self._port = self._port, None
        if port is not None:
            self.disconnects += 1
            self.last_error = reason
            try:
                port.close()
            except Exception:  # closing a port whose device vanished: nothing more to release
                pass

    def _run(self) -> None:
        if self.realtime:
            self.priority = priority.realtime()
        while not self._stop.is_set():
            port = self._port
            if port is None:
                if not self._open():
                    self._stop.wait(self.cfg.reconnect_s)
                continue
            try:
                data = port.read(max(1, min(port.in_waiting, 4096)))
            except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
                # TypeError/AttributeError: pyserial's fd vanished under a concurrent close()
                if not self._stop.is_set():
                    self._close(f"read failed: {exc}")
                continue
            if not data:
                continue
            with self._lock:
                for item in self.decoder.feed(data):
                    if isinstance(item, p.Frame):
                        if len(self._frames) == self._frames.maxlen:
                            self.queue_drops += 1
                        self._frames.append(item)
                        self.last_frame_mono = time.monotonic()
