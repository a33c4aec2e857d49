"""Pneumatics of the virtual rig: DC-motor-driven syringes, isothermal gas, compliant chambers, a leak.

Pure numpy over all channels at once; the emulator steps it at a fixed physics step. Per channel:

- the motor's plunger speed follows ``duty * speed * (1 - p/stall)`` with a first-order lag (the load
  of the gas slows a pushing motor), the plunger stops at both limit switches;
- the gas in syringe + tube + chamber is isothermal: ``p_abs * V = m`` (``m`` in kPa·mL is the amount
  of gas), the chamber volume grows with pressure ``V_ch = V0 + C * p`` (rigid when below atmosphere);
- a small leak: ``dm/dt = -p * V_ref / tau_leak`` (at a fixed volume the pressure decays with
  ``tau_leak``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.units import ATMOSPHERE_KPA as ATM_KPA


@dataclass(frozen=True)
class PneumaticParams:
    """Physical constants of one syringe channel (the same for every channel)."""

    syringe_ml: float = 100.0
    stroke_mm: float = 100.0
    dead_ml: float = 5.0
    tube_ml: float = 10.0
    chamber_ml: float = 100.0
    compliance_ml_per_kpa: float = 1.5
    motor_speed_mm_s: float = 40.0
    motor_tau_s: float = 0.05
    stall_kpa: float = 80.0
    leak_tau_s: float = 300.0
    home_fraction: float = 0.2  # plunger position at power-up (room to retract and vent)

    def __post_init__(self) -> None:
        for name in ("syringe_ml", "stroke_mm", "chamber_ml", "motor_speed_mm_s", "stall_kpa", "leak_tau_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"pneumatics: `{name}` must be > 0")
        if not 0.0 <= self.home_fraction <= 1.0:
            raise ValueError("pneumatics: `home_fraction` must be in [0, 1]")


class Pneumatics:
    """State and step of k channels; positions as fractions of the stroke (0 retracted, 1 pushed in)."""

    def __init__(self, k: int, params: PneumaticParams = PneumaticParams()):
        self.k = k
        self.params = params
        self.position = np.full(k, params.home_fraction)
        self.speed = np.zeros(k)  # stroke fractions per second
        self._v_ref = self._rigid_volume(self.position) + params.chamber_ml
        self.gas = ATM_KPA * self._v_ref  # at atmosphere
        self._pressure = np.zeros(k)
        self.reset_extremes()

    def _rigid_volume(self, position: np.ndarray) -> np.ndarray:
        p = self.params
        return p.dead_ml + p.syringe_ml * (1.0 - position) + p.tube_ml

    def _solve_pressure(self) -> np.ndarray:
        """Gauge pressure from the gas amount and the plunger position (root of the isothermal quadratic)."""
        p = self.params
        vr = self._rigid_volume(self.position) + p.chamber_ml
        c = p.compliance_ml_per_kpa
        b = vr - c * ATM_KPA
        pa = (-b + np.sqrt(b * b + 4.0 * c * self.gas)) / (2.0 * c) if c > 0 else self.gas / vr
        rigid = self.gas / vr
        return np.where(pa >= ATM_KPA, pa, rigid) - ATM_KPA

    @property
    def pressure_kpa(self) -> np.ndarray:
        """True gauge pressure of every chamber (a copy)."""
        return self._pressure.copy()

    def _update_pressure(self) -> None:
        self._pressure = self._solve_pressure()
        np.minimum(self._low, self._pressure, out=self._low)
        np.maximum(self._high, self._pressure, out=self._high)

    def reset_extremes(self) -> None:
        """Start a new record of the lowest and highest true pressure (see :meth:`extremes_kpa`)."""
        self._low = self._pressure.copy()
        self._high = self._pressure.copy()

    def extremes_kpa(self) -> tuple[np.ndarray, np.ndarray]:
        """(lowest, highest) true gauge pressure of every chamber at any physics step since the last
        :meth:`reset_extremes` (copies): a step response's true peak, not a sample of it."""
        return self._low.copy(), self._high.copy()

    def volume_ml(self) -> np.ndarray:
        p = self.params
        return self._rigid_volume(self.position) + p.chamber_ml + p.compliance_ml_per_kpa * np.maximum(self._pressure, 0)

    def limits(self) -> tuple[np.ndarray, np.ndarray]:
        """(retracted switch closed, extended switch closed) per channel."""
        return self.position <= 1e-9, self.position >= 1.0 - 1e-9

    def step(self, duty: np.ndarray, dt_s: float) -> None:
        """Advance by ``dt_s`` seconds with motor duties in [-1, 1] held constant."""
        p = self.params
        duty = np.clip(np.asarray(duty, dtype=np.float64), -1.0, 1.0)  # the H-bridge cannot do more
        load = np.clip(1.0 - np.maximum(self._pressure, 0.0) / p.stall_kpa, 0.0, 1.0)
        target = duty * (p.motor_speed_mm_s / p.stroke_mm) * np.where(duty > 0, load, 1.0)
        self.speed += (target - self.speed) * (1.0 - math.exp(-dt_s / p.motor_tau_s))
        self.position = self.position + self.speed * dt_s
        hit_low, hit_high = self.position <= 0.0, self.position >= 1.0
        self.speed[(hit_low & (self.speed < 0)) | (hit_high & (self.speed > 0))] = 0.0
        self.position = np.clip(self.position, 0.0, 1.0)
        self.gas -= self._pressure * self._v_ref / p.leak_tau_s * dt_s
        self._update_pressure()

    def set_pressure(self, channel: int, pressure_kpa: float) -> None:
        """Force one chamber to a pressure by adding or removing gas (fault injection: a squeeze)."""
        p = self.params
        vr = self._rigid_volume(self.position[channel]) + p.chamber_ml
        v = vr + p.compliance_ml_per_kpa * max(pressure_kpa, 0.0)
        self.gas[channel] = (pressure_kpa + ATM_KPA) * v
        self._update_pressure()
