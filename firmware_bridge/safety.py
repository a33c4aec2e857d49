"""The safety supervisor: lifecycle modes, faults and the duty that is actually allowed, independent of the PID.

Lifecycle after ros2_control's hardware components: ``unconfigured`` (no firmware handshake yet; while the
port has never opened the bridge is waiting for the device, which is no fault) →
``inactive`` (link up, states readable, motors stopped) → ``active`` (a setpoint was accepted, the PID
drives the motors). ``fault`` and ``estop`` are separate states; entering either leaves ``active`` and
stops the motors (or vents an over-pressured chamber). Pure: the bridge feeds it facts each tick.

Venting (``bridge/vent``) is allowed from every mode, faulted included: a fault latches the controller
(no setpoint moves the rig) but never blocks bringing the chambers back to atmosphere. The syringes are
the only way air leaves a chamber, so venting drives each plunger back, proportionally to the measured
gauge pressure, until every chamber reads ~0 kPa (:func:`vent_duty`).

Faults and how they clear:
- ``overpressure:<chamber>`` (measured > hard_max_kpa): latched; that chamber vents while above its
  max_kpa; cleared by an explicit reset once every chamber is below its hard maximum.
- ``estop``: latched; cleared by an explicit reset.
- ``link_lost`` (a link that was open went away), ``stale_reports``, ``crc_storm``, ``firmware_watchdog``,
  ``firmware:...``: clear by themselves when the condition goes away; the bridge then comes back
  ``inactive`` (a new setpoint is needed to move again, so nothing restarts on its own after a link failure).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.config import RigConfig

LATCHED_PREFIXES = ("overpressure:",)
VENT_RAMP_KPA = 3.0  # full retract above this gauge pressure, proportional below (no overshoot into vacuum)
VENT_TOL_KPA = 0.15  # a chamber within this of atmosphere counts as vented (≈ 5 ADC counts of noise)


def vent_duty(measured_kpa: np.ndarray, vent_duty_max: float, tol_kpa: float = VENT_TOL_KPA,
              ramp_kpa: float = VENT_RAMP_KPA) -> np.ndarray:
    """Motor duty that brings every chamber to 0 kPa gauge: retract when above, push back when below."""
    p = np.asarray(measured_kpa, dtype=np.float64)
    limit = abs(vent_duty_max)
    duty = np.clip(-p / ramp_kpa, -limit, limit)
    duty[np.abs(p) <= tol_kpa] = 0.0
    duty[~np.isfinite(p)] = 0.0
    return duty


@dataclass(frozen=True)
class SafetyEvent:
    """Something the bridge publishes on ``bridge/events``."""

    kind: str  # fault, fault_cleared, mode, rejected, info, warning
    code: str
    message: str
    severity: str = "info"


class Supervisor:
    """Holds mode and active faults; decides the duty that goes to the firmware."""

    def __init__(self, rig: RigConfig):
        self.rig = rig
        self.hard_max_kpa = rig.hard_max_kpa()
        self.max_kpa = rig.max_kpa()
        self.vent_duty = rig.safety.vent_duty
        self.configured = False
        self.active = False
        self.estop = False
        self.estop_source = ""  # who engaged the emergency stop in force, and why (a job's failure names them)
        self.estop_reason = ""
        self.faults: dict[str, str] = {}
        self.waiting = ""  # what an unconfigured bridge waits for (a device not there yet), "" if nothing
        self._events: list[SafetyEvent] = []
        self._last_mode = self.mode

    # -- state --------------------------------------------------------------------------------------
    @property
    def mode(self) -> str:
        if self.estop:
            return "estop"
        if self.faults:
            return "fault"
        if not self.configured:
            return "unconfigured"
        return "active" if self.active else "inactive"

    def take_events(self) -> list[SafetyEvent]:
        mode = self.mode
        if mode != self._last_mode:
            self._events.append(SafetyEvent("mode", mode, f"mode {self._last_mode} → {mode}",
                                            "warning" if mode in ("fault", "estop") else "info"))
            self._last_mode = mode
        out, self._events = self._events, []
        return out

    def note(self, event: SafetyEvent) -> None:
        """Queue an event that is not a fault or a mode change (the bridge publishes it with the next tick's)."""
        self._events.append(event)

    def raise_fault(self, code: str, message: str, severity: str = "error") -> None:
        if code not in self.faults:
            self.faults[code] = message
            self._events.append(SafetyEvent("fault", code, message, severity))
        self.active = False  # leaving active stops the motors

    def clear_fault(self, code: str, message: str = "") -> None:
        if code in self.faults:
            del self.faults[code]
            self._events.append(SafetyEvent("fault_cleared", code, message or f"{code} cleared"))

    def set_condition(self, code: str, present: bool, message: str) -> None:
        """A self-clearing fault: raised while ``present``, cleared when it goes away."""
        if present:
            self.raise_fault(code, message)
        else:
            self.clear_fault(code)

    # -- link ---------------------------------------------------------------------------------------
    def link_configured(self, ok: bool) -> None:
        if ok and not self.configured:
            self._events.append(SafetyEvent("info", "configured", "firmware handshake done"))
        if not ok:
            self.active = False
        self.configured = ok

    def set_waiting(self, text: str) -> None:
        """What the bridge waits for before its first handshake (no fault: the device has not appeared yet)."""
        self.waiting = text

    # -- setpoints ----------------------------------------------------------------------------------
    def check_setpoint(self, pressure_kpa) -> tuple[bool, str]:
        """Accept (True, "") or reject with the reason; never clamps."""
        try:
            self.rig.check_pressures(pressure_kpa, what="setpoint")
        except ValueError as exc:
            return False, str(exc)
        mode = self.mode
        if mode in ("estop", "fault", "unconfigured"):
            why = "; ".join(f"{k}: {v}" for k, v in self.faults.items()) if self.faults else ""
            if mode == "unconfigured" and self.waiting:
                why = self.waiting
            return False, f"bridge is {mode}" + (f" ({why})" if why else "") + ", setpoint not applied"
        return True, ""

    def activate(self) -> None:
        if self.mode in ("inactive", "active"):
            self.active = True

    def deactivate(self) -> None:
        self.active = False

    # -- per-tick checks ----------------------------------------------------------------------------
    def check_pressures(self, measured_kpa: np.ndarray) -> list[int]:
        """Raise an over-pressure fault for every chamber above its hard maximum; returns their indices."""
        over = np.flatnonzero(np.asarray(measured_kpa) > self.hard_max_kpa)
        for i in over:
            c = self.rig.chambers[i]
            self.raise_fault(f"overpressure:{c.name}",
                             f"chamber {c.name!r} measured {measured_kpa[i]:.2f} kPa above its hard maximum "
                             f"{c.hard_max_kpa} kPa: venting", "critical")
        return [int(i) for i in over]

    def allowed_duty(self, pid_duty: np.ndarray | None, measured_kpa: np.ndarray | None) -> np.ndarray:
        """The duty to send: the PID's when active, else zeros, with over-pressured chambers venting."""
        k = self.rig.k
        if self.mode == "active" and pid_duty is not None:
            duty = np.asarray(pid_duty, dtype=np.float64).copy()
        else:
            duty = np.zeros(k)
        if self.estop:
            return np.zeros(k)  # the firmware refuses commands while estopped anyway
        if measured_kpa is not None:
            for i, c in enumerate(self.rig.chambers):
                if f"overpressure:{c.name}" in self.faults:
                    duty[i] = self.vent_duty if measured_kpa[i] > c.max_kpa else 0.0
        return duty

    # -- estop and reset ----------------------------------------------------------------------------
    def engage_estop(self, source: str, reason: str) -> None:
        if not self.estop:
            self.estop = True
            self.estop_source, self.estop_reason = source or "unknown", reason
            self.active = False
            self._events.append(SafetyEvent("fault", "estop", f"emergency stop engaged by {source or 'unknown'}"
                                            + (f": {reason}" if reason else ""), "critical"))

    def reset(self, measured_kpa: np.ndarray | None, source: str) -> tuple[bool, str]:
        """Clear the estop and latched faults; refused while a chamber is still above its hard maximum."""
        if measured_kpa is not None and np.any(np.asarray(measured_kpa) > self.hard_max_kpa):
            return False, "a chamber is still above its hard maximum: reset refused"
        if self.estop:
            self.estop = False
            self.estop_source = self.estop_reason = ""
            self._events.append(SafetyEvent("fault_cleared", "estop", f"emergency stop reset by {source or 'unknown'}"))
        for code in [c for c in self.faults if c.startswith(LATCHED_PREFIXES)]:
            self.clear_fault(code, f"{code} reset by {source or 'unknown'}")
        return True, ""
