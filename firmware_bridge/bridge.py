"""The bridge core: firmware handshake, the control tick (PID + supervisor) and its fixed-rate thread. No Zenoh.

``Bridge.tick()`` is one control period: drain the link's frames, convert the newest sensor report
to kPa, let the supervisor check it, run the PID when active (or the vent law while venting), send one
MOTOR_COMMAND, and build the :class:`~shared.messages.BridgeState`. ``Bridge.start()`` runs ticks at ``control.rate_hz`` on its own
thread and hands every state and event to the callbacks (the Zenoh face publishes them). That thread
asks for real-time priority (:func:`shared.priority.realtime`), as do the link's threads that feed it,
and says what it got (``loop_priority``).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Callable

import numpy as np

from shared import priority
from shared.config import RigConfig
from shared.messages import (PRESSURE_WIRE_MAX_KPA, PRESSURE_WIRE_MIN_KPA, REFUSED_WHILE_VENTING, BridgeState, Event,
                             bounded_name, bounded_text)

from . import protocol as p
from .control import Calibration, PidBank, SettledDetector
from .safety import VENT_TOL_KPA, SafetyEvent, Supervisor, vent_duty
from .openpneu_link import make_link
from .transport import SerialLink

SERVICE = "bridge"
VENT_DWELL_S = 0.3  # every chamber within VENT_TOL_KPA of atmosphere this long: vented
VENT_SLOW_S = 30.0  # a vent still going after this long is reported (and carries on)


class _Vent:
    """A vent in progress: who asked, why, since when, and how long every chamber has read ~0 kPa."""

    def __init__(self, source: str, reason: str, started_s: float):
        self.source, self.reason, self.started_s = source, reason, started_s
        self.inside_s = 0.0
        self.last_s: float | None = None
        self.slow_reported = False
        self.limit_reported: set[int] = set()


class Bridge:
    """Host side of the microcontroller link for one rig."""

    def __init__(self, rig: RigConfig, link: SerialLink | None = None, *,
                 on_state: Callable[[BridgeState], None] | None = None,
                 on_event: Callable[[Event], None] | None = None, realtime_loop: bool = True):
        self.rig = rig
        self.k = rig.k
        self.link = link or make_link(rig, realtime_loop)  # [serial] device picks the backend
        self.on_state = on_state
        self.on_event = on_event
        self.realtime_loop = realtime_loop  # False: loop and link keep their scheduling (bench/bridge.py's baseline)
        self.period_s = 1.0 / rig.control.rate_hz
        self.calibration = Calibration(rig.chambers)
        self.pid = PidBank.for_rig(rig.chambers, rig.control)
        self.settled = SettledDetector(rig.control.settle_tol_kpa, rig.control.settle_dwell_s)
        self.supervisor = Supervisor(rig)
        self._channels = np.array([c.channel for c in rig.chambers])
        self._lock = threading.Lock()  # requests from other threads vs the tick
        self._pending_setpoint: np.ndarray | None = None
        self._pending_source = ""
        self._pending_estop: tuple[str, str, str] | None = None  # (action, source, reason)
        self.setpoint = np.zeros(self.k)
        self.setpoint_source = ""  # who sent the setpoint in force (the service vents if it vanishes)
        self._vent: _Vent | None = None
        self.measured: np.ndarray | None = None
        self.duty = np.zeros(self.k)
        self.seq = 0
        self.info: p.Info | None = None
        self._gen = -1
        self._handshake = "hello"  # hello → config → done
        self._waiting_reason = ""  # the open error last reported while waiting for the device
        self._last_handshake_send = -1e9
        self._config_seq: int | None = None
        self._estop_sent_seq: int | None = None
        self._estop_sent_value: bool | None = None  # an ack of an older ESTOP must not confirm a newer one
        self._estop_acked = True
        self._estop_last_send = -1e9
        self._stale_ticks = 0
        self._last_report_s: float | None = None  # host time of the last tick that got a report
        self._last_report_us: int | None = None
        self._mcu_status = 0
        self._limits = np.zeros(self.k, dtype=np.int64)  # limit-switch bits of the newest report
        self._crc_window: deque[tuple[float, int]] = deque()
        self.counters = {"ticks": 0, "overruns": 0, "reports": 0, "mcu_faults": 0, "rejected_setpoints": 0,
                         "accepted_setpoints": 0, "bad_payloads": 0, "vents": 0, "blind_ticks": 0}
        self.jitter_s: deque[float] = deque(maxlen=100_000)  # tick start lateness (bench)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.last_state: BridgeState | None = None
        self.priority = ""  # what scheduling the loop thread got (shared.priority), once it runs

    # -- requests from other threads (the Zenoh face) -----------------------------------------------
    def request_setpoint(self, pressure_kpa, source: str = "") -> tuple[bool, str, list[float]]:
        """Accept or reject a setpoint now; an accepted one takes effect at the next tick."""
        with self._lock:
            ok, reason = self.supervisor.check_setpoint(pressure_kpa)
            if ok and self._vent is not None:
                ok, reason = False, (f"{REFUSED_WHILE_VENTING} (asked by {self._vent.source or 'unknown'}): no "
                                     "setpoint is applied until every chamber is at atmosphere")
            if ok:
                self._pending_setpoint = np.asarray(pressure_kpa, dtype=np.float64).copy()
                self._pending_source = source
                self.counters["accepted_setpoints"] += 1
                return True, "", [float(x) for x in self._pending_setpoint]
            self.counters["rejected_setpoints"] += 1
            return False, reason, []

    def request_estop(self, action: str, source: str = "", reason: str = "") -> tuple[bool, bool, str]:
        """Engage or reset; returns (ok, engaged after the request, reason)."""
        with self._lock:
            if action == "engage":
                self.supervisor.engage_estop(source, reason)
                self._estop_acked = False
                self._estop_last_send = -1e9  # tell the firmware at the next tick
                return True, True, ""
            ok, why = self.supervisor.reset(self.measured, source)
            if ok:
                self._estop_acked = False
                self._estop_last_send = -1e9  # tell the firmware at the next tick
            return ok, self.supervisor.estop, why

    def request_vent(self, source: str = "", reason: str = "") -> tuple[bool, str]:
        """Bring every chamber to atmosphere from any mode (faulted included); returns (accepted, note).

        The setpoint in force becomes zero and the PID stops; setpoints are refused until the vent is done.
        Under an emergency stop the firmware holds the motors: the vent then starts once the stop is reset.
        """
        now_s = time.monotonic()
        with self._lock:
            self.counters["vents"] += 1
            mode_before = self.supervisor.mode
            self._pending_setpoint = None
            self.setpoint = np.zeros(self.k)
            self.setpoint_source = ""
            self.supervisor.deactivate()
            self.settled.reset()
            again = self._vent is not None
            if not again:
                self._vent = _Vent(source, reason, now_s)
            if self.supervisor.estop:
                note = "the emergency stop holds the motors: the chambers vent once it is reset"
            elif not (self.link.connected and self._handshake == "done"):
                note = "the serial link is down: the chambers vent once it is back"
            else:
                note = "every chamber is being brought to atmosphere"
            self._emit_later(SafetyEvent("info", "vent", f"vent {'repeated' if again else 'requested'} by "
                                         f"{source or 'unknown'}" + (f" ({reason})" if reason else "")
                                         + f" in mode {mode_before}: {note}", "warning"))
        return True, note

    @property
    def venting(self) -> bool:
        return self._vent is not None

    def status(self) -> dict:
        with self._lock:
            info = None if self.info is None else {
                "firmware_version": self.info.firmware_version, "protocol": self.info.protocol,
                "n_channels": self.info.n_channels, "adc_bits": self.info.adc_bits,
                "sensor_range_pa": [self.info.sensor_min_pa, self.info.sensor_max_pa],
                "watchdog_ms": self.info.watchdog_ms}
            j = np.asarray(self.jitter_s) if self.jitter_s else np.zeros(1)
            return {"mode": self.supervisor.mode, "faults": dict(self.supervisor.faults), "firmware": info,
                    "waiting": self.supervisor.waiting, "loop_priority": self.priority,
                    "rate_hz": self.rig.control.rate_hz, "chambers": self.rig.chamber_names,
                    "port": self.rig.serial.port, "link": self.link.stats(), "counters": dict(self.counters),
                    "tick_late_ms": {"p50": float(np.percentile(j, 50) * 1e3), "p99": float(np.percentile(j, 99) * 1e3),
                                     "max": float(j.max() * 1e3)},
                    "calibration_offset_counts": self.calibration.offset_counts.tolist(),
                    "setpoint_kpa": self.setpoint.tolist(), "setpoint_source": self.setpoint_source,
                    "venting": None if self._vent is None else {"source": self._vent.source,
                                                                "reason": self._vent.reason}}

    def count_bad_payload(self, what: str, error: str) -> None:
        """A malformed request on the bus: counted and published as an event (the loop carries on)."""
        with self._lock:
            self.counters["bad_payloads"] += 1
        self._emit(SafetyEvent("rejected", "bad_payload", f"{what}: {error}", "warning"))

    # -- the tick -----------------------------------------------------------------------------------
    def tick(self, now_s: float | None = None) -> BridgeState:
        now_s = time.monotonic() if now_s is None else now_s
        sup = self.supervisor
        with self._lock:
            self.counters["ticks"] += 1
            self._link_housekeeping(now_s)
            reports = self._drain()
            self._check_crc_storm(now_s)
            dt_s = self._take_reports(reports, now_s)
            if self.measured is not None and reports:
                worst = np.max([self.calibration.to_kpa(self._counts(r)) for r in reports], axis=0)
                sup.check_pressures(worst)
            self._apply_requests(now_s)
            pid_duty = None
            if sup.mode == "active" and self.measured is not None and dt_s is not None:
                try:
                    pid_duty = self.pid.update(self.setpoint, self.measured, dt_s)
                except ValueError as exc:
                    sup.raise_fault("bad_measurement", str(exc))
            elif sup.mode == "active":
                # no new report this tick (not yet stale): hold the last command for a moment, then stop
                blind_s = now_s - (self._last_report_s if self._last_report_s is not None else now_s)
                pid_duty = self.duty if blind_s <= self.rig.safety.blind_hold_s else np.zeros(self.k)
            duty = sup.allowed_duty(pid_duty, self.measured)
            if self._vent is not None:
                duty = self._vent_step(now_s, duty, fresh=bool(reports))
            if sup.mode == "active" and self.measured is not None and dt_s is not None:
                self.settled.update(self.setpoint, self.measured, dt_s)
            elif sup.mode != "active":
                self.settled.reset()
            if self._handshake == "done" and self.link.connected:
                if not self.link.send(self._command(duty)):
                    duty = np.zeros(self.k)
            self.duty = duty
            state = self._state(now_s)
            events = sup.take_events()
        for ev in events:
            self._emit(ev)
        self.last_state = state
        if self.on_state is not None:
            self.on_state(state)
        return state

    def _vent_step(self, now_s: float, duty: np.ndarray, fresh: bool) -> np.ndarray:
        """The duty while venting: the vent law on a fresh measurement, else motors stopped."""
        v, sup = self._vent, self.supervisor
        dt_s = 0.0 if v.last_s is None else max(now_s - v.last_s, 0.0)
        v.last_s = now_s
        if sup.estop or self.measured is None or not (self.link.connected and self._handshake == "done"):
            v.inside_s = 0.0
            return np.zeros(self.k)
        if not fresh:
            return np.zeros(self.k)  # no report this tick: do not retract blind
        worst = float(np.max(np.abs(self.measured)))
        v.inside_s = v.inside_s + dt_s if worst <= VENT_TOL_KPA else 0.0
        took_s = now_s - v.started_s
        if v.inside_s >= VENT_DWELL_S:
            self._vent = None
            self._emit_later(SafetyEvent("info", "vented", f"vented: every chamber within {VENT_TOL_KPA:g} kPa of "
                                         f"atmosphere (largest {worst:.2f} kPa) after {took_s:.1f} s"))
            return np.zeros(self.k)
        stuck = np.flatnonzero((self._limits & p.LIMIT_RETRACTED).astype(bool) & (self.measured > VENT_TOL_KPA))
        for i in stuck:
            if int(i) not in v.limit_reported:
                v.limit_reported.add(int(i))
                self._emit_later(SafetyEvent(
                    "warning", "vent_limit", f"chamber {self.rig.chambers[i].name!r} is at its retracted limit at "
                    f"{self.measured[i]:.2f} kPa: its syringe cannot take more air out (it holds more gas than at "
                    "power-up); the leak or a manual valve must do the rest", "warning"))
        if took_s > VENT_SLOW_S and not v.slow_reported:
            v.slow_reported = True
            self._emit_later(SafetyEvent("warning", "vent_slow", f"still venting after {took_s:.0f} s: chamber "
                                         f"pressures {np.round(self.measured, 2).tolist()} kPa", "warning"))
        return vent_duty(self.measured, sup.vent_duty)

    def _link_housekeeping(self, now_s: float) -> None:
        """Handshake on every new connection; a link that was open and went away is ``link_lost``.

        A port that never opened yet is no fault: the bridge waits for the device (``unconfigured``,
        saying so once per distinct reason), as at a stack's start before the emulator made its pty.
        """
        sup, link = self.supervisor, self.link
        sup.set_condition("link_lost", not link.connected and link.generation > 0,
                          f"serial link to {self.rig.serial.port} lost: {link.last_error or 'not open'}")
        if not link.connected:
            sup.link_configured(False)
            if link.generation == 0:
                self._waiting_for_device()
            return
        sup.set_waiting("")
        if link.generation != self._gen:  # a new connection: handshake again
            self._gen = link.generation
            self._handshake = "hello"
            self._last_handshake_send = -1e9
            self._last_report_us = None
            self._last_report_s = None
            self._stale_ticks = 0
            sup.link_configured(False)
            self._estop_acked = False  # tell the (maybe rebooted) firmware whether it is stopped
        retry = self.rig.serial.hello_retry_s
        if self._handshake == "hello" and now_s - self._last_handshake_send > retry:
            self.link.send(p.Hello())
            self._last_handshake_send = now_s
        elif self._handshake == "config" and now_s - self._last_handshake_send > retry:
            period_us = int(1e6 / (self.rig.control.rate_hz * self.rig.control.reports_per_tick))
            self._config_seq = self.link.encoder.seq
            self.link.send(p.Config(self.rig.safety.firmware_watchdog_ms, max(1000, period_us)))
            self._last_handshake_send = now_s
        if self._handshake == "done" and not self._estop_acked and now_s - self._estop_last_send > retry:
            self._estop_sent_seq = self.link.encoder.seq
            self._estop_sent_value = sup.estop
            self.link.send(p.Estop(sup.estop))
            self._estop_last_send = now_s

    def _waiting_for_device(self) -> None:
        why = self.link.last_error if self.link.started else ""
        text = f"waiting for the device on {self.rig.serial.port}" + (f" ({why})" if why else "") + \
            f"; trying every {self.rig.serial.reconnect_s:g} s"
        if why and why != self._waiting_reason:  # the reader thread has tried the port at least once
            self._waiting_reason = why
            self._emit_later(SafetyEvent("info", "waiting_for_device", text))
        self.supervisor.set_waiting(text)

    def _drain(self) -> list[p.SensorReport]:
        sup = self.supervisor
        reports = []
        for frame in self.link.take_frames():
            m = frame.message
            if isinstance(m, p.SensorReport):
                if len(m.channels) > int(self._channels.max()):
                    reports.append(m)
            elif isinstance(m, p.Info):
                if m.n_channels <= int(self._channels.max()):
                    sup.raise_fault("firmware_channels", f"firmware has {m.n_channels} channels, rig "
                                    f"{self.rig.name!r} uses channel {int(self._channels.max())}")
                    continue
                sup.clear_fault("firmware_channels")
                self.info = m
                if self._handshake == "done":  # unasked INFO: the firmware restarted and lost its CONFIG
                    sup.link_configured(False)
                self._handshake = "config"
                self._last_handshake_send = -1e9
            elif isinstance(m, p.Ack):
                if m.acked_type == p.Config.TYPE and self._handshake == "config" and m.acked_seq == self._config_seq:
                    if m.status == p.ACK_OK:
                        self._handshake = "done"
                        sup.link_configured(True)
                    else:
                        sup.raise_fault("firmware_config", f"firmware refused CONFIG (status {m.status})")
                elif m.acked_type == p.Estop.TYPE and m.acked_seq == self._estop_sent_seq:
                    # an engage acked after a reset was requested: the reset still has to go out
                    self._estop_acked = self._estop_sent_value == sup.estop
            elif isinstance(m, p.Fault):
                self.counters["mcu_faults"] += 1
                self._emit_later(SafetyEvent("warning", f"firmware_{m.name}",
                                             f"firmware reports {m.name} fault (channel {m.channel}, detail {m.detail})",
                                             "warning"))
        return reports

    def _emit_later(self, ev: SafetyEvent) -> None:
        self.supervisor.note(ev)

    def _check_crc_storm(self, now_s: float) -> None:
        errors = self.link.decoder.stats.crc_errors
        self._crc_window.append((now_s, errors))
        while self._crc_window and now_s - self._crc_window[0][0] > 1.0:
            self._crc_window.popleft()
        rate = errors - self._crc_window[0][1]
        limit = self.rig.safety.crc_storm_per_s
        sup = self.supervisor
        if rate >= limit:
            sup.raise_fault("crc_storm", f"{rate} CRC errors in the last second (limit {limit}/s): link unusable")
        elif "crc_storm" in sup.faults and rate < limit // 2:
            sup.clear_fault("crc_storm")

    def _counts(self, r: p.SensorReport) -> np.ndarray:
        return np.array([r.channels[c].adc for c in self._channels], dtype=np.float64)

    def _take_reports(self, reports: list[p.SensorReport], now_s: float) -> float | None:
        """Newest report → measured kPa; returns the MCU-time dt since the last used report (None if none).

        Staleness is measured in time, not ticks: a machine busy for a moment delays reports by up to a
        few hundred ms (bench/report_gaps.py), which must not fault; a hung MCU or a dead line does.
        """
        sup = self.supervisor
        if not reports:
            if self._handshake == "done":
                self._stale_ticks += 1
                self.counters["blind_ticks"] += 1  # a tick with no new sensor report
                if self._last_report_s is None:
                    self._last_report_s = now_s
                gap_s = now_s - self._last_report_s
                limit_s = self.rig.safety.stale_report_s
                if gap_s >= limit_s:
                    sup.raise_fault("stale_reports", f"no sensor report for {gap_s * 1e3:.0f} ms "
                                    f"(limit {limit_s * 1e3:.0f} ms)")
            return None
        self.counters["reports"] += len(reports)
        self._stale_ticks = 0
        self._last_report_s = now_s
        if "stale_reports" in sup.faults and self._handshake == "done":
            sup.clear_fault("stale_reports", "sensor reports flow again")
        r = reports[-1]
        self.measured = self.calibration.to_kpa(self._counts(r))
        self._mcu_status = r.status
        self._limits = np.array([r.channels[c].limits for c in self._channels], dtype=np.int64)
        sup.set_condition("firmware_watchdog", bool(r.status & p.STATUS_WATCHDOG_TRIPPED) and self._handshake == "done"
                          and not sup.estop, "firmware watchdog tripped: it got no command in time")
        dt = None
        if self._last_report_us is not None:
            dt_us = (r.mcu_time_us - self._last_report_us) & 0xFFFFFFFF
            dt = dt_us * 1e-6 if 0 < dt_us < 1_000_000 else None
        self._last_report_us = r.mcu_time_us
        return dt

    def _apply_requests(self, now_s: float) -> None:
        sp = self._pending_setpoint
        if sp is None:
            return
        self._pending_setpoint = None
        ok, _ = self.supervisor.check_setpoint(sp)  # the mode may have changed since the request
        if not ok:
            return
        was_active = self.supervisor.mode == "active"
        self.setpoint = sp
        self.setpoint_source = self._pending_source
        self.settled.reset()
        if not was_active:
            self.pid.reset(self.measured if self.measured is not None else np.zeros(self.k))
            self.supervisor.activate()

    def _command(self, duty: np.ndarray):
        """MOTOR_COMMAND for our firmware; a board with its own pressure loop gets targets instead of duty."""
        if getattr(self.link, "board_pid", False):
            return self.link.targets(duty, self.setpoint, self.supervisor.mode == "active")
        return p.MotorCommand.from_duty(self._to_channels(duty))

    def _to_channels(self, duty: np.ndarray) -> list[float]:
        n = max(self.info.n_channels if self.info is not None else 0, int(self._channels.max()) + 1)
        out = [0.0] * n
        for i, c in enumerate(self._channels):
            out[c] = float(duty[i])
        return out

    def _state(self, now_s: float) -> BridgeState:
        sup = self.supervisor
        meas = self.measured if self.measured is not None else np.zeros(self.k)
        meas = np.clip(np.nan_to_num(meas), PRESSURE_WIRE_MIN_KPA, PRESSURE_WIRE_MAX_KPA)  # display only
        self.seq += 1
        return BridgeState(seq=self.seq, stamp_ns=time.time_ns(), mono_ns=int(now_s * 1e9), mode=sup.mode,
                           measured_kpa=[float(x) for x in meas], setpoint_kpa=[float(x) for x in self.setpoint],
                           duty=[float(x) for x in self.duty], settled=bool(self.settled.settled and sup.mode == "active"),
                           faults=sorted(sup.faults), link_up=self.link.connected and self._handshake == "done",
                           estop_source=bounded_name(sup.estop_source), estop_reason=bounded_text(sup.estop_reason))

    def _emit(self, ev: SafetyEvent) -> None:
        if self.on_event is not None:
            # bounded here: a reason from outside (an estop's) must not make an event nobody can decode
            self.on_event(Event(stamp_ns=time.time_ns(), service=SERVICE, kind=ev.kind, code=bounded_name(ev.code),
                                message=bounded_text(ev.message), severity=ev.severity))

    # -- the loop thread ----------------------------------------------------------------------------
    def start(self) -> "Bridge":
        if self._thread is None:
            if not self.link.started:
                self.link.start()
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="bridge-loop", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the loop; the last command sent is zeros (leaving active stops the motors)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5)
            self._thread = None
        if self.link.connected and self._handshake == "done":
            self.link.send(p.MotorCommand.from_duty([0.0] * len(self._to_channels(np.zeros(self.k)))))
        self.link.stop()

    def _run(self) -> None:
        # never fails: the loop runs at whatever the system allowed
        self.priority = priority.realtime() if self.realtime_loop else f"left as it was: {priority.current()}"
        with self._lock:
            self._emit_later(SafetyEvent("info", "loop_priority", f"control loop at {self.rig.control.rate_hz:g} Hz, "
                                         f"{self.priority}"))
        next_t = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            late = now - next_t
            self.jitter_s.append(max(late, 0.0))
            if late > self.period_s:  # missed at least one whole period: count it, do not burst to catch up
                self.counters["overruns"] += int(late // self.period_s)
                next_t = now
            try:
                self.tick(now)
            except Exception as exc:  # a bug must not leave motors running: stop them and say why
                with self._lock:
                    self.supervisor.raise_fault("internal", f"control tick failed: {exc!r}")
                if self.link.connected:
                    self.link.send(p.MotorCommand.from_duty([0.0] * len(self._to_channels(np.zeros(self.k)))))
            next_t += self.period_s
            delay = next_t - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
