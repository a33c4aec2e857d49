"""First-order settling of the visible skin shape towards the equilibrium, with optional backlash."""

from __future__ import annotations

import numpy as np


class Settling:
    """Visible shape that lags the equilibrium with time constant tau_s (in simulated seconds).

    Pure and clock-free: call step(dt_s) or advance_to(t_s) with wall time; time_scale multiplies it
    (simulated seconds per wall second), so tests and demos can run faster than the rig. The optional
    hysteresis is a play operator per node: the visible shape moves only once the lagged shape is
    more than hysteresis_m away from it, like silicone that sticks before it follows.
    """

    def __init__(
        self,
        initial_nodes_m: np.ndarray,
        tau_s: float = 3.0,
        time_scale: float = 1.0,
        hysteresis_m: float = 0.0,
        tol_m: float = 2e-4,
    ) -> None:
        if tau_s < 0 or time_scale <= 0 or hysteresis_m < 0 or tol_m <= 0:
            raise ValueError("need tau_s >= 0, time_scale > 0, hysteresis_m >= 0, tol_m > 0")
        x = np.array(initial_nodes_m, dtype=np.float64)
        self.tau_s = float(tau_s)
        self.time_scale = float(time_scale)
        self.hysteresis_m = float(hysteresis_m)
        self.tol_m = float(tol_m)
        self._target = x.copy()
        self._lagged = x.copy()
        self._visible = x.copy()
        self._t_s: float | None = None

    @property
    def visible_m(self) -> np.ndarray:
        """The shape a scanner sees now (a copy)."""
        return self._visible.copy()

    @property
    def target_m(self) -> np.ndarray:
        return self._target.copy()

    def set_target(self, nodes_m: np.ndarray) -> None:
        """New equilibrium shape (same shape as the initial nodes)."""
        nodes_m = np.asarray(nodes_m, dtype=np.float64)
        if nodes_m.shape != self._target.shape:
            raise ValueError(f"target shape {nodes_m.shape} != {self._target.shape}")
        self._target = nodes_m.copy()

    def step(self, dt_s: float) -> np.ndarray:
        """Advance by dt_s wall seconds; returns the visible shape."""
        if dt_s < 0:
            raise ValueError("dt_s must be >= 0")
        sim_dt = dt_s * self.time_scale
        keep = 0.0 if self.tau_s == 0 else float(np.exp(-sim_dt / self.tau_s))
        self._lagged = self._target + (self._lagged - self._target) * keep
        if self.hysteresis_m > 0:
            d = self._lagged - self._visible
            n = np.linalg.norm(d, axis=-1, keepdims=True)
            excess = np.maximum(n - self.hysteresis_m, 0.0)
            self._visible = self._visible + d * np.where(n > 0, excess / np.where(n > 0, n, 1.0), 0.0)
        else:
            self._visible = self._lagged.copy()
        return self.visible_m

    def advance_to(self, t_s: float) -> np.ndarray:
        """Advance to the monotonic wall time t_s (the first call only sets the clock)."""
        if self._t_s is not None:
            if t_s < self._t_s:
                raise ValueError("time went backwards")
            self.step(t_s - self._t_s)
        self._t_s = float(t_s)
        return self.visible_m

    def error_m(self) -> float:
        """Largest node distance between the visible and the target shape."""
        return float(np.max(np.linalg.norm(self._target - self._visible, axis=-1), initial=0.0))

    def settled(self) -> bool:
        """Visible shape within tol_m (plus the hysteresis play) of the equilibrium."""
        return self.error_m() <= self.tol_m + self.hysteresis_m

    def time_to_settle_s(self, from_error_m: float) -> float:
        """Wall seconds a first-order lag needs to shrink from_error_m to the tolerance."""
        if from_error_m <= self.tol_m or self.tau_s == 0:
            return 0.0
        return self.tau_s * float(np.log(from_error_m / self.tol_m)) / self.time_scale
