"""The microcontroller emulator: the firmware of PROTOCOL.md on top of the syringe pneumatics, behind a pty.

:class:`Firmware` is pure (bytes in, bytes out, simulated time advanced by the caller), so tests can
drive it without a port. :class:`Emulator` runs it in a thread on a pty pair whose slave end is linked
at the rig's ``serial.port`` path; the rig process (``mannequin sim``) creates one in-process, reads
``true_pressures_kpa()`` each tick, and tests use its fault-injection methods.
"""

from __future__ import annotations

import errno
import os
import select
import threading
import time
import tty
from pathlib import Path

import numpy as np

from firmware_bridge import protocol as p
from shared import priority
from shared.config import EmulatorConfig, RigConfig

from .pneumatics import ATM_KPA, PneumaticParams, Pneumatics

FIRMWARE_VERSION = (0, 3, 1)
DEFAULT_WATCHDOG_MS = 250
MAX_CATCH_UP_S = 0.05  # wall seconds of simulated time run at once after the emulator thread was late
# The thread sleeps until the firmware next has something to send (a report, the watchdog's deadline) or
# the host writes, at most this long. The physics runs in its fixed steps, in a batch at each wake-up, up to
# the moment a command arrives, and the command acts from then on. A wake-up per physics step (500 per
# second, 1,500 at 3x) cost a stack at rest ~12 % of a core, and in one process with the bridge the
# wake-ups' turns at the GIL delayed its loop: at load 8 the 3x tracking test overshot 4-6 % (the bound
# is 5 %) with the bridge's own ticks at most 13 ms late.
MAX_SLEEP_S = 0.02


def pneumatic_params(cfg: EmulatorConfig) -> PneumaticParams:
    return PneumaticParams(
        syringe_ml=cfg.syringe_ml, stroke_mm=cfg.stroke_mm, dead_ml=cfg.dead_ml, tube_ml=cfg.tube_ml,
        chamber_ml=cfg.chamber_ml, compliance_ml_per_kpa=cfg.compliance_ml_per_kpa,
        motor_speed_mm_s=cfg.motor_speed_mm_s, motor_tau_s=cfg.motor_tau_s, stall_kpa=cfg.stall_kpa,
        leak_tau_s=cfg.leak_tau_s, home_fraction=cfg.home_fraction)


class Firmware:
    """The MCU: parses host frames, runs the watchdog, steps the physics, emits reports (sans-I/O)."""

    def __init__(self, rig: RigConfig, seed: int | None = None):
        cfg = rig.emulator
        self.cfg = cfg
        self.k = rig.k
        self.plant = Pneumatics(self.k, pneumatic_params(cfg))
        self.rng = np.random.default_rng(cfg.seed if seed is None else seed)
        self.adc_max = (1 << cfg.adc_bits) - 1
        cal = [c.sensor for c in rig.chambers]
        self._offset = np.array([c.offset_counts for c in cal]) + cfg.sensor_offset_error_counts
        self._gain = np.array([c.kpa_per_count for c in cal])
        self.decoder = p.FrameDecoder()
        self.encoder = p.FrameEncoder()
        self.time_us = 0
        self.duty = np.zeros(self.k)
        self.watchdog_ms = DEFAULT_WATCHDOG_MS
        self.report_period_us = cfg.report_period_us
        self.configured = False
        self.estop = False
        self.watchdog_tripped = False
        self._armed = False  # watchdog arms with the first motor command
        self._last_feed_us = 0
        self._next_report_us = 0
        self.rx_errors = 0  # frames that failed to decode (sent back in every SensorReport)
        self._limits_prev = [0] * self.k
        self._out = bytearray()
        self.silent = False
        self.commands_received = 0
        self.last_command_us: int | None = None
        self.first_nonpositive_after_us: int | None = None  # see watch_for_stop()
        self._watch_from_us: int | None = None

    # -- host input ---------------------------------------------------------------------------------
    def receive(self, data: bytes) -> None:
        for item in self.decoder.feed(data):
            if isinstance(item, p.FrameError):
                self.rx_errors += 1
                continue
            self._handle(item)

    def _handle(self, frame: p.Frame) -> None:
        m = frame.message
        if isinstance(m, p.Hello):
            self._send(p.Info(p.PROTOCOL_VERSION, *FIRMWARE_VERSION, self.k, self.cfg.adc_bits, self.watchdog_ms,
                              *self._sensor_range_pa(), self.report_period_us))
        elif isinstance(m, p.Config):
            if 10 <= m.watchdog_ms <= 10_000 and 1000 <= m.report_period_us <= 1_000_000:
                self.watchdog_ms, self.report_period_us = m.watchdog_ms, m.report_period_us
                self.configured = True
                self._send(p.Ack(frame.seq, m.TYPE, p.ACK_OK))
            else:
                self._send(p.Ack(frame.seq, m.TYPE, p.ACK_BAD_VALUE))
        elif isinstance(m, p.MotorCommand):
            if len(m.duty_q15) != self.k:
                self._send(p.Ack(frame.seq, m.TYPE, p.ACK_BAD_LENGTH))
                return
            self._feed()
            if self.estop:
                self._send(p.Ack(frame.seq, m.TYPE, p.ACK_ESTOPPED))
                return
            self.duty = np.array(m.duty, dtype=np.float64)
            self.commands_received += 1
            self.last_command_us = self.time_us
            if self._watch_from_us is not None and self.first_nonpositive_after_us is None \
                    and np.all(self.duty <= 0):
                self.first_nonpositive_after_us = self.time_us
        elif isinstance(m, p.Heartbeat):
            self._feed()
        elif isinstance(m, p.Estop):
            if m.engage and not self.estop:
                self.duty[:] = 0.0
                self._send(p.Fault(self.time_us, p.FAULT_ESTOP, 0xFF, 1))
            elif not m.engage and self.estop:  # PROTOCOL.md: a reset is announced too (detail 0)
                self._send(p.Fault(self.time_us, p.FAULT_ESTOP, 0xFF, 0))
            self.estop = m.engage
            self._send(p.Ack(frame.seq, m.TYPE, p.ACK_OK))
        else:
            self._send(p.Ack(frame.seq, m.TYPE, p.ACK_UNKNOWN_TYPE))

    def _feed(self) -> None:
        self._armed = True
        self._last_feed_us = self.time_us
        self.watchdog_tripped = False

    def _sensor_range_pa(self) -> tuple[int, int]:
        lo = (0 - self._offset[0]) * self._gain[0] * 1000.0
        hi = (self.adc_max - self._offset[0]) * self._gain[0] * 1000.0
        return int(round(lo)), int(round(hi))

    # -- time ---------------------------------------------------------------------------------------
    def advance(self, dt_s: float) -> None:
        """Advance simulated time by ``dt_s`` in fixed physics steps (a remainder carries over)."""
        step_us = int(round(self.cfg.physics_dt_s * 1e6))
        end_us = self.time_us + int(round(dt_s * 1e6))
        while self.time_us + step_us <= end_us:
            self._tick(step_us)

    def due_in_s(self) -> float:
        """Simulated seconds until the firmware next sends on its own: the next report, or the watchdog's trip."""
        due_us = self._next_report_us - self.time_us
        if self._armed and not self.watchdog_tripped:
            due_us = min(due_us, self._last_feed_us + self.watchdog_ms * 1000 - self.time_us)
        return max(due_us, 0) * 1e-6

    def _tick(self, step_us: int) -> None:
        if self._armed and not self.watchdog_tripped and self.time_us - self._last_feed_us > self.watchdog_ms * 1000:
            self.watchdog_tripped = True
            self.duty[:] = 0.0
            self._send(p.Fault(self.time_us, p.FAULT_WATCHDOG, 0xFF, self.watchdog_ms))
        plant = self.plant
        lo, hi = plant.limit_flags()  # a closed switch cuts the motor's drive further into it
        plant.step([0.0 if (d < 0 and a) or (d > 0 and b) else d for d, a, b in zip(self.duty.tolist(), lo, hi)],
                   step_us * 1e-6)
        self.time_us += step_us
        lo, hi = plant.limit_flags()
        limits = [a * p.LIMIT_RETRACTED + b * p.LIMIT_EXTENDED for a, b in zip(lo, hi)]
        for ch, (now, before) in enumerate(zip(limits, self._limits_prev)):
            if now & ~before:
                self._send(p.Fault(self.time_us, p.FAULT_LIMIT, ch, now))
        self._limits_prev = limits
        if self.time_us >= self._next_report_us:
            self._next_report_us = self.time_us + self.report_period_us
            self._send(self._report(limits))

    def _report(self, limits: list[int]) -> p.SensorReport:
        true = self.plant.pressure_kpa
        noisy = true + self.rng.normal(0.0, self.cfg.noise_kpa, self.k) if self.cfg.noise_kpa else true
        counts = np.clip(np.round(self._offset + noisy / self._gain), 0, self.adc_max).astype(int)
        pos = np.round(self.plant.position * 65535).astype(int)
        status = ((p.STATUS_WATCHDOG_TRIPPED if self.watchdog_tripped else 0)
                  | (p.STATUS_ESTOP_LATCHED if self.estop else 0) | (p.STATUS_CONFIGURED if self.configured else 0))
        faults = np.where((counts == 0) | (counts == self.adc_max), p.CH_FAULT_SENSOR, 0)
        chans = tuple(p.ChannelReport(int(counts[i]), int(pos[i]), int(limits[i]), int(faults[i]))
                      for i in range(self.k))
        return p.SensorReport(self.time_us, status, self.rx_errors, chans)

    # -- output -------------------------------------------------------------------------------------
    def _send(self, message) -> None:
        wire = self.encoder.encode(message)
        if not self.silent:
            self._out += wire

    def take_output(self) -> bytes:
        out = bytes(self._out)
        self._out.clear()
        return out

    # -- fault injection and truth ------------------------------------------------------------------
    def true_pressures_kpa(self) -> np.ndarray:
        return self.plant.pressure_kpa

    def inject_overpressure(self, channel: int, pressure_kpa: float) -> None:
        if not 0 <= channel < self.k:
            raise ValueError(f"channel {channel} does not exist (0..{self.k - 1})")
        self.plant.set_pressure(channel, pressure_kpa)
        self._watch_from_us = self.time_us
        self.first_nonpositive_after_us = None


class Emulator:
    """The firmware on a pty, in its own thread, with simulated time ``time_scale`` × the wall clock.

    ``start()`` opens the pty (linked at ``link_path``, default the rig's ``serial.port``), ``stop()``
    closes it. All public methods are thread-safe.
    """

    def __init__(self, rig: RigConfig, *, link_path: str | os.PathLike | None = None,
                 time_scale: float | None = None, seed: int | None = None, realtime: bool = False):
        self.rig = rig
        # realtime: the thread asks for real-time priority (shared.priority), as a microcontroller has a CPU
        # of its own: on a busy host a starved thread pauses the simulated world while the host's loop runs on
        self.realtime = realtime
        self.priority = ""  # what scheduling the thread got, once it runs
        self.time_scale = rig.emulator.time_scale if time_scale is None else float(time_scale)
        if not self.time_scale > 0:
            raise ValueError(f"time_scale must be > 0, got {time_scale}")
        self.link_path = Path(link_path if link_path is not None else rig.serial.port)
        self.firmware = Firmware(rig, seed)
        self._rng = np.random.default_rng((rig.emulator.seed if seed is None else seed) + 1)
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._master: int | None = None
        self._slave: int | None = None
        self._pty_path: str | None = None
        self._corrupt_rate = 0.0
        self._silent_until: float | None = None  # monotonic deadline; inf = until resume()
        self.bytes_corrupted = 0
        self.bytes_dropped = 0
        self.frames_out = 0
        self.starved_s = 0.0  # wall time the world was paused because this thread did not run

    # -- lifecycle ----------------------------------------------------------------------------------
    def start(self) -> "Emulator":
        with self._lock:
            self._open_pty()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5)
        with self._lock:
            self._close_pty()

    def __enter__(self) -> "Emulator":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def pty_path(self) -> str | None:
        """The pty slave device the bridge opens (also reachable through ``link_path``)."""
        with self._lock:
            return self._pty_path

    @property
    def sim_time_s(self) -> float:
        with self._lock:
            return self.firmware.time_us * 1e-6

    # -- the thread ---------------------------------------------------------------------------------
    def _run(self) -> None:
        self.priority = priority.realtime() if self.realtime else priority.current()
        wall0 = time.monotonic()
        sim0_us = self.firmware.time_us
        step_s = self.rig.emulator.physics_dt_s
        while not self._stop.is_set():
            with self._lock:
                master = self._master
                sleep_s = min(max(self.firmware.due_in_s(), step_s) / self.time_scale, MAX_SLEEP_S)
            r = []
            if master is not None:
                try:
                    r, _, _ = select.select([master], [], [], sleep_s)
                except (OSError, ValueError):  # closed under us by close_port()
                    r = []
            else:
                self._stop.wait(0.01)
            if r:  # the physics first catches up: the command acts from now on
                sim0_us = self._advance(wall0, sim0_us)
                self._read(master)
            sim0_us = self._advance(wall0, sim0_us)
            with self._lock:
                out = self.firmware.take_output()
                if out and self._master is not None:
                    self._write(self._corrupt(out))

    def _advance(self, wall0: float, sim0_us: int) -> int:
        """Run the firmware's time up to the wall clock; returns the (possibly shifted) time origin."""
        now = time.monotonic()
        with self._lock:
            fw = self.firmware
            target_us = sim0_us + int((now - wall0) * self.time_scale * 1e6)
            if self._silent_until is not None and now >= self._silent_until:
                self._silent_until = None
            fw.silent = self._silent_until is not None
            lag_s = (target_us - fw.time_us) * 1e-6
            cap_s = MAX_CATCH_UP_S * self.time_scale
            if lag_s > cap_s:
                # starved of CPU (a real MCU never is): the world pauses instead of running the
                # missed time at once on the commands that waited in the pty. Catching up would
                # trip the firmware watchdog on a host that did send in time.
                sim0_us -= int((lag_s - cap_s) * 1e6)
                self.starved_s += (lag_s - cap_s) / self.time_scale
                lag_s = cap_s
            fw.advance(max(lag_s, 0.0))
        return sim0_us

    def _read(self, master: int) -> None:
        try:
            data = os.read(master, 4096)
        except OSError as exc:
            if exc.errno in (errno.EAGAIN, errno.EIO, errno.EBADF):
                return  # nobody on the other end, or closed by close_port()
            raise
        with self._lock:
            self.firmware.receive(data)

    def _write(self, data: bytes) -> None:
        self.frames_out += data.count(0)
        try:
            n = os.write(self._master, data)
            self.bytes_dropped += len(data) - n
        except OSError as exc:
            if exc.errno not in (errno.EAGAIN, errno.EIO, errno.EBADF):
                raise
            self.bytes_dropped += len(data)  # a UART with nobody listening loses its bytes too

    def _corrupt(self, data: bytes) -> bytes:
        if self._corrupt_rate <= 0:
            return data
        buf = np.frombuffer(data, dtype=np.uint8).copy()
        hit = self._rng.random(buf.size) < self._corrupt_rate
        n = int(hit.sum())
        if n:
            buf[hit] ^= (1 << self._rng.integers(0, 8, n)).astype(np.uint8)
            self.bytes_corrupted += n
        return buf.tobytes()

    # -- pty ----------------------------------------------------------------------------------------
    def _open_pty(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line discipline: bytes pass unchanged
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self._pty_path = os.ttyname(slave)
        self.link_path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.link_path.with_name(f".{self.link_path.name}.{os.getpid()}.tmp")
        if tmp.is_symlink() or tmp.exists():
            tmp.unlink()
        os.symlink(self._pty_path, tmp)
        os.replace(tmp, self.link_path)  # atomic: a bridge never sees a half-made link

    def _close_pty(self) -> None:
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None
        self._pty_path = None
        try:
            if self.link_path.is_symlink():
                self.link_path.unlink()
        except OSError:
            pass

    # -- public: truth and fault injection ----------------------------------------------------------
    def true_pressures_kpa(self) -> np.ndarray:
        """True gauge pressure of every chamber, kPa, in chamber order (a copy)."""
        with self._lock:
            return self.firmware.true_pressures_kpa()

    def take_true_extremes_kpa(self) -> tuple[np.ndarray, np.ndarray]:
        """(lowest, highest) true pressure of every chamber at any physics step since the last call (or the
        start), and a new record from now: recorded in the emulator's own steps, so a step response's peak
        does not depend on when a reader's thread ran."""
        with self._lock:
            plant = self.firmware.plant
            out = plant.extremes_kpa()
            plant.reset_extremes()
            return out

    def duty(self) -> np.ndarray:
        """The duty the firmware is applying now."""
        with self._lock:
            return self.firmware.duty.copy()

    def inject_overpressure(self, channel: int, pressure_kpa: float) -> None:
        """Force chamber ``channel`` (index in chamber order) to ``pressure_kpa`` now, as if squeezed."""
        with self._lock:
            self.firmware.inject_overpressure(channel, pressure_kpa)

    def go_silent(self, seconds: float | None = None) -> None:
        """Stop transmitting (a hung MCU's UART) for ``seconds`` of wall time, or until ``resume()``."""
        with self._lock:
            self._silent_until = float("inf") if seconds is None else time.monotonic() + seconds

    def resume(self) -> None:
        with self._lock:
            self._silent_until = None

    def corrupt_bytes(self, rate: float) -> None:
        """Flip one random bit in each transmitted byte with probability ``rate`` (0 turns it off)."""
        if not 0.0 <= rate <= 1.0:
            raise ValueError(f"corruption rate {rate} is not in [0, 1]")
        with self._lock:
            self._corrupt_rate = float(rate)

    def close_port(self) -> None:
        """The device disappears: the pty closes and the link is removed (the MCU keeps running)."""
        with self._lock:
            self._close_pty()

    def reopen_port(self) -> None:
        """The device comes back on a new pty behind the same link path."""
        with self._lock:
            if self._master is None:
                self._open_pty()

    def status(self) -> dict:
        with self._lock:
            fw = self.firmware
            return {"sim_time_s": fw.time_us * 1e-6, "pty": self._pty_path, "link": str(self.link_path),
                    "commands": fw.commands_received, "rx_errors": fw.rx_errors, "estop": fw.estop,
                    "watchdog_tripped": fw.watchdog_tripped, "frames_out": self.frames_out,
                    "bytes_corrupted": self.bytes_corrupted, "bytes_dropped": self.bytes_dropped,
                    "starved_s": round(self.starved_s, 3), "priority": self.priority,
                    "true_kpa": [round(float(x), 3) for x in fw.true_pressures_kpa()]}


__all__ = ["ATM_KPA", "Emulator", "Firmware"]
