"""An emulated OpenPneu board: its ASCII command set, a PID per channel on the board, our syringe pneumatics.

:class:`OpenPneuBoard` is pure (bytes in, bytes out, simulated time advanced by the caller), like
:class:`~simulation.emulator.Firmware`, and :class:`OpenPneuEmulator` puts it on a real pty through the
same :class:`~simulation.emulator.Emulator` thread (so silence, corruption and a vanishing port are
injected the same way). The board has no watchdog and no emergency-stop latch, as documented: a host
that stops talking leaves every loop holding its target. Replies to instructions outside the table,
and to lines that do not parse, are ``ERR`` (assumed; PROTOCOL.md says which parts are sourced).
"""

from __future__ import annotations

import re

import numpy as np

from firmware_bridge.control import PidBank
from firmware_bridge.openpneu import EOL, MAX_LINE
from shared.config import RigConfig

from .emulator import Emulator, Firmware, pneumatic_params
from .pneumatics import Pneumatics

BOARD_ADDRESS = 1
_CH = r"(\d{1,2})"
_NUM = r"(-?\d+(?:\.\d+)?)"
_RULES = [(re.compile(rx), name) for rx, name in (
    (r"^AT$", "at"), (r"^AT\+ADD$", "add"), (rf"^AT\+SADD=(\d{{1,3}})$", "sadd"), (r"^AT\+RST$", "rst"),
    (rf"^PREAD={_CH}$", "pread"), (rf"^VON={_CH}$", "von"), (rf"^VOFF={_CH}$", "voff"),
    (rf"^PSPEED={_CH},{_NUM}$", "pspeed"), (r"^CON:ALL$", "con_all"), (rf"^CON={_CH}$", "con"),
    (r"^COFF:ALL$", "coff_all"), (rf"^COFF={_CH}$", "coff"), (rf"^PSET={_CH},{_NUM}$", "pset"),
    (rf"^PSET:({_NUM[1:-1]}(?:,{_NUM[1:-1]})*);$", "pset_all"))]


class OpenPneuBoard:
    """The board: parses instruction lines, runs its PIDs at the physics step, answers one line each."""

    def __init__(self, rig: RigConfig, seed: int | None = None):
        cfg = rig.emulator
        self.cfg = cfg
        self.k = rig.k
        self.plant = Pneumatics(self.k, pneumatic_params(cfg))
        self.rng = np.random.default_rng(cfg.seed if seed is None else seed)
        self.pid = PidBank.for_rig(rig.chambers, rig.control)  # one loop per channel, each reset on its own
        self.pid.reset(np.zeros(self.k))
        self.address = BOARD_ADDRESS
        self.time_us = 0
        self.pid_on = np.zeros(self.k, dtype=bool)
        self.target_kpa = np.zeros(self.k)
        self.flow = np.ones(self.k)  # PSPEED, as a share of the full motor speed
        self.valve = np.zeros(self.k, dtype=bool)  # VON/VOFF: kept (the syringe model has no valves)
        self.duty = np.zeros(self.k)
        # the board's own sensors read this much at atmosphere (its calibration error; host zeroing removes it)
        self.sensor_error_kpa = cfg.sensor_offset_error_counts * np.array([c.sensor.kpa_per_count for c in rig.chambers])
        self._sensed = self.sensor_error_kpa.copy()
        self._buf = bytearray()
        self._discarding = False
        self._out = bytearray()
        self.silent = False
        self.estop = False  # the board has none: always False (the host latches)
        self.watchdog_tripped = False  # the board has none either
        self.commands_received = 0
        self._rx_errors = 0
        self.first_nonpositive_after_us: int | None = None  # first command after an injection that pushes nowhere
        self._watch_from_us: int | None = None

    # -- host input ---------------------------------------------------------------------------------
    def receive(self, data: bytes) -> None:
        start = 0
        while True:
            end = data.find(b"\n", start)
            if end < 0:
                part = data[start:]
                if not self._discarding:
                    if len(self._buf) + len(part) > MAX_LINE:
                        self._buf.clear()
                        self._discarding = True
                    else:
                        self._buf += part
                return
            part = data[start:end]
            start = end + 1
            if self._discarding:
                self._discarding = False
                self._buf.clear()
                self._rx_errors += 1
                self._reply("ERR")
                continue
            line = bytes(self._buf + part).strip()
            self._buf.clear()
            if line:
                self._handle(line)

    def _handle(self, raw: bytes) -> None:
        try:
            line = raw.decode("ascii")
        except UnicodeDecodeError:
            line = ""
        for rx, name in _RULES:
            m = rx.match(line)
            if m:
                reply = getattr(self, f"_do_{name}")(*m.groups())
                if reply is not None:
                    self.commands_received += 1
                    self._reply(reply)
                    self._check_watch()
                    return
                break
        self._rx_errors += 1
        self._reply("ERR")

    def _channel(self, text: str) -> int | None:
        c = int(text)
        return c if 0 <= c < self.k else None

    def _do_at(self):
        return "OK"

    def _do_add(self):
        return f"ADD={self.address:02d}"

    def _do_sadd(self, a):
        self.address = int(a)
        return f"SADD={self.address:02d}"

    def _do_rst(self):
        self.pid_on[:] = False
        self.target_kpa[:] = 0.0
        self.duty[:] = 0.0
        self.flow[:] = 1.0
        return "OK"

    def _do_pread(self, c):
        c = self._channel(c)
        return None if c is None else f"Val={self._sensed[c]:.2f}"

    def _do_von(self, c):
        c = self._channel(c)
        if c is not None:
            self.valve[c] = True
            return "OK"

    def _do_voff(self, c):
        c = self._channel(c)
        if c is not None:
            self.valve[c] = False
            return "OK"

    def _do_pspeed(self, c, v):
        c, v = self._channel(c), float(v)
        if c is not None and 0.0 <= v <= 100.0:
            self.flow[c] = v / 100.0
            return "OK"

    def _switch(self, channels, on: bool) -> None:
        for c in channels:
            if on and not self.pid_on[c]:  # bumpless start of this channel's loop
                self.pid.integral[c] = 0.0
                self.pid._d_filt[c] = 0.0
                self.pid._prev_meas[c] = self._sensed[c]
            self.pid_on[c] = on
            if not on:
                self.duty[c] = 0.0

    def _do_con_all(self):
        self._switch(range(self.k), True)
        return "ALL ON"

    def _do_con(self, c):
        c = self._channel(c)
        if c is not None:
            self._switch([c], True)
            return "ON"

    def _do_coff_all(self):
        self._switch(range(self.k), False)
        return "ALL OFF"

    def _do_coff(self, c):
        c = self._channel(c)
        if c is not None:
            self._switch([c], False)
            return "OFF"

    def _do_pset(self, c, v):
        c, v = self._channel(c), float(v)
        if c is not None:
            self.target_kpa[c] = v
            return f"{c:02d}={v:.2f}"

    def _do_pset_all(self, values):
        vals = [float(x) for x in values.split(",")]
        if len(vals) != self.k:
            return None
        self.target_kpa[:] = vals
        return "OK"

    def _check_watch(self) -> None:
        if self._watch_from_us is not None and self.first_nonpositive_after_us is None \
                and not np.any(self.pid_on & (self.target_kpa > 0)):
            self.first_nonpositive_after_us = self.time_us

    def _reply(self, text: str) -> None:
        if not self.silent:
            self._out += text.encode("ascii") + EOL

    # -- time, output, truth and fault injection: as our firmware's emulator ---------------------------
    advance = Firmware.advance
    take_output = Firmware.take_output
    true_pressures_kpa = Firmware.true_pressures_kpa
    inject_overpressure = Firmware.inject_overpressure

    def due_in_s(self) -> float:
        """The board sends only in answer to a line: nothing of its own is ever due."""
        return float("inf")

    def _tick(self, step_us: int) -> None:
        dt = step_us * 1e-6
        true = self.plant.pressure_kpa
        noise = self.rng.normal(0.0, self.cfg.noise_kpa, self.k) if self.cfg.noise_kpa else 0.0
        self._sensed = true + noise + self.sensor_error_kpa
        if self.pid_on.any():
            u = self.pid.update(self.target_kpa, self._sensed, dt)
            self.duty = np.where(self.pid_on, np.clip(u, -self.flow, self.flow), 0.0)
        lo, hi = self.plant.limits()
        duty = np.where((lo & (self.duty < 0)) | (hi & (self.duty > 0)), 0.0, self.duty)
        self.plant.step(duty, dt)
        self.time_us += step_us


class OpenPneuEmulator(Emulator):
    """The OpenPneu board on a pty, in its own thread (the same fault injection as our firmware's emulator)."""

    def __init__(self, rig: RigConfig, *, seed: int | None = None, **kw):
        super().__init__(rig, seed=seed, **kw)
        self.firmware = OpenPneuBoard(rig, seed)

    def status(self) -> dict:
        with self._lock:
            b = self.firmware
            return {"device": "openpneu", "sim_time_s": b.time_us * 1e-6, "pty": self._pty_path,
                    "link": str(self.link_path), "commands": b.commands_received, "rx_errors": b._rx_errors,
                    "pid_on": b.pid_on.tolist(), "target_kpa": b.target_kpa.round(3).tolist(),
                    "bytes_corrupted": self.bytes_corrupted, "bytes_dropped": self.bytes_dropped,
                    "true_kpa": [round(float(x), 3) for x in b.true_pressures_kpa()]}


def make_emulator(rig: RigConfig, **kw) -> Emulator:
    """The emulator of the rig's ``[serial] device``."""
    return OpenPneuEmulator(rig, **kw) if rig.serial.device == "openpneu" else Emulator(rig, **kw)
