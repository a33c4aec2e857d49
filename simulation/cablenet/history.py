"""Pressure hysteresis and slow drift of a plant's chambers: what a loading's history does to it.

A truth (``SkinPredictor.for_plant``) is the history-free response; the rig's own loadings (the sim
process re-solving, ``SimPlant`` actuating) pass their true pressures through this first. Per chamber a
play operator of half-width ``h`` (the bladder sticks: it follows a rising pressure ``h`` behind and a
falling one ``h`` ahead), then a gain that creeps from 1 to ``1 + drift`` over the loadings (63 % after
``DRIFT_LOADINGS``), as silicone does in its first hours of use.
"""

from __future__ import annotations

import numpy as np

from .variant import DRIFT_LOADINGS, NetVariant


class ChamberHistory:
    """Stateful: ``apply`` once per loading, in the order the rig sees them."""

    def __init__(self, play_kpa: np.ndarray, drift: np.ndarray) -> None:
        self.play_kpa = np.asarray(play_kpa, np.float64)
        self.drift = np.asarray(drift, np.float64)
        if np.any(self.play_kpa < 0):
            raise ValueError("hysteresis play must be >= 0 kPa")
        self._state = np.zeros_like(self.play_kpa)
        self.loadings = 0

    @classmethod
    def of(cls, variant: NetVariant, k: int) -> "ChamberHistory":
        return cls(variant.per_chamber(variant.hysteresis_kpa, k, 0.0), variant.per_chamber(variant.drift, k, 0.0))

    @property
    def active(self) -> bool:
        return bool(np.any(self.play_kpa > 0) or np.any(self.drift != 0))

    def apply(self, true_kpa) -> np.ndarray:
        """The pressure the chambers act with at this loading (kPa, never below zero)."""
        p = np.asarray(true_kpa, np.float64)
        self._state = np.clip(self._state, p - self.play_kpa, p + self.play_kpa)
        gain = 1.0 + self.drift * (1.0 - np.exp(-self.loadings / DRIFT_LOADINGS))
        self.loadings += 1
        return np.maximum(self._state * gain, 0.0)
