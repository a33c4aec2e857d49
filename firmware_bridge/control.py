"""Pure control math of the bridge: sensor calibration, the per-chamber PID bank and the settled detector.

No clock of its own: every update takes ``dt_s`` (the bridge passes the MCU's report spacing, so the
loop is exact in the microcontroller's — or the simulation's — time base, and tests run in simulated
time). Follows ros2_controllers' pid_controller: derivative on measurement, output and integral clamps,
conditional integration against windup, reset to the measured value on activation (bumpless).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from shared.config import Chamber, ControlConfig, PidGains


class Calibration:
    """Raw ADC counts → kPa gauge per chamber: ``(counts - offset_counts) * kpa_per_count``."""

    def __init__(self, chambers: Sequence[Chamber]):
        self.offset_counts = np.array([c.sensor.offset_counts for c in chambers], dtype=np.float64)
        self.kpa_per_count = np.array([c.sensor.kpa_per_count for c in chambers], dtype=np.float64)

    def to_kpa(self, counts) -> np.ndarray:
        return (np.asarray(counts, dtype=np.float64) - self.offset_counts) * self.kpa_per_count

    def zero(self, counts_at_atmosphere) -> np.ndarray:
        """Take the mean reading at atmosphere as the new offsets (returns them)."""
        c = np.asarray(counts_at_atmosphere, dtype=np.float64)
        if c.shape != self.offset_counts.shape or not np.isfinite(c).all():
            raise ValueError(f"zeroing needs {self.offset_counts.size} finite readings, got {c!r}")
        self.offset_counts = c.copy()
        return self.offset_counts.copy()


class PidBank:
    """One PID per chamber, vectorised; output is motor duty in [-output_limit, output_limit]."""

    def __init__(self, gains: Sequence[PidGains], control: ControlConfig):
        self.kp = np.array([g.kp for g in gains], dtype=np.float64)
        self.ki = np.array([g.ki for g in gains], dtype=np.float64)
        self.kd = np.array([g.kd for g in gains], dtype=np.float64)
        self.output_limit = control.output_limit
        self.integral_limit = control.integral_limit
        self.derivative_filter_s = control.derivative_filter_s
        k = len(gains)
        self.integral = np.zeros(k)
        self._prev_meas: np.ndarray | None = None
        self._d_filt = np.zeros(k)

    @classmethod
    def for_rig(cls, chambers: Sequence[Chamber], control: ControlConfig) -> "PidBank":
        """Per-chamber gains where a chamber has its own ``[chambers.pid]``, the rig's ``[control.pid]`` else."""
        return cls([c.pid or control.pid for c in chambers], control)

    def reset(self, measured_kpa) -> None:
        """Bumpless start: no integral, and the derivative starts from the measured value (no kick)."""
        self.integral[:] = 0.0
        self._d_filt[:] = 0.0
        self._prev_meas = np.array(measured_kpa, dtype=np.float64)

    def update(self, setpoint_kpa, measured_kpa, dt_s: float) -> np.ndarray:
        """One step; raises ValueError (and changes nothing) unless inputs are finite and dt_s > 0."""
        sp = np.asarray(setpoint_kpa, dtype=np.float64)
        y = np.asarray(measured_kpa, dtype=np.float64)
        if not (np.isfinite(sp).all() and np.isfinite(y).all() and np.isfinite(dt_s) and dt_s > 0):
            raise ValueError(f"PID refuses setpoint {sp}, measurement {y}, dt {dt_s}")
        if self._prev_meas is None:
            self.reset(y)
        e = sp - y
        d_meas = (y - self._prev_meas) / dt_s
        alpha = dt_s / (self.derivative_filter_s + dt_s)
        self._d_filt += alpha * (d_meas - self._d_filt)
        self._prev_meas = y.copy()
        p_term = self.kp * e
        d_term = -self.kd * self._d_filt
        candidate = np.clip(self.integral + self.ki * e * dt_s, -self.integral_limit, self.integral_limit)
        u_try = p_term + candidate + d_term
        # conditional integration: hold the integral while the output saturates in the error's direction
        winding = (np.abs(u_try) > self.output_limit) & (np.sign(u_try) == np.sign(e))
        self.integral = np.where(winding, self.integral, candidate)
        return np.clip(p_term + self.integral + d_term, -self.output_limit, self.output_limit)


class SettledDetector:
    """Settled once every chamber has stayed within ``tol_kpa`` of its setpoint for ``dwell_s``."""

    def __init__(self, tol_kpa: float, dwell_s: float):
        self.tol_kpa = tol_kpa
        self.dwell_s = dwell_s
        self.inside_s = 0.0
        self.settled = False

    def reset(self) -> None:
        self.inside_s = 0.0
        self.settled = False

    def update(self, setpoint_kpa, measured_kpa, dt_s: float) -> bool:
        err = np.abs(np.asarray(setpoint_kpa, dtype=np.float64) - np.asarray(measured_kpa, dtype=np.float64))
        if np.all(err <= self.tol_kpa):
            self.inside_s += dt_s
        else:
            self.inside_s = 0.0
        self.settled = self.inside_s >= self.dwell_s
        return self.settled
