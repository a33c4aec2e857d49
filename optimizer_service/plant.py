"""The one interface through which solvers see the mannequin: actuate, wait until settled, scan.

A plant is anything that can take a pressure vector (kPa, inside the rig's limits), bring the skin
there, wait until it has settled and return a scan of it. The solvers never sleep, never talk to
Zenoh and never touch a device; they only see :class:`Measurement`s. That is what lets one solver
run unchanged in-process against the simulation (:class:`optimizer_service.sim_plant.SimPlant`),
and against the distributed rig over Zenoh (:class:`optimizer_service.service_plant.ServicePlant`); a
resumed job feeds its log to the solver without any plant (:func:`optimizer_service.solvers.replay`).

Writing a plant: subclass :class:`Plant`, take ``(rig, **options)`` in ``__init__`` and implement
``_actuate(a_kpa) -> Measurement``; :meth:`Plant.actuate` checks the limits and counts for you.
``--plant package.module:Class`` loads such a class (:func:`load_plant`).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass

import numpy as np

from shared.config import RigConfig
from shared.errors import MannequinError


class PlantError(MannequinError):
    """A plant that cannot be loaded, or that failed to actuate or scan."""


class LimitError(PlantError, ValueError):
    """An actuation vector outside the chambers' limits: rejected, never clamped."""


@dataclass(frozen=True)
class Measurement:
    """What one settled actuation yields: a scan in the mannequin frame and the measured pressures.

    ``repeat_points_m``: another capture of the same settled skin, with no actuation between (the
    rig's settling check ends with two captures that agree; a simulated plant scans twice). The
    scatter between the two is the scan noise the solvers' stop and acceptance rules use; a plant
    that has no second capture leaves it None.
    """

    points_m: np.ndarray  # (N, 3) float64, mannequin frame
    normals: np.ndarray | None  # (N, 3) unit normals, or None when the scanner gives none
    pressure_kpa: np.ndarray  # (k,) measured pressures once settled
    setpoint_kpa: np.ndarray  # (k,) what was asked for
    repeat_points_m: np.ndarray | None = None  # (M, 3) a second capture at the same setpoint, or None
    repeat_normals: np.ndarray | None = None  # (M, 3) its normals, or None

    def __post_init__(self) -> None:
        p = np.asarray(self.points_m)
        if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
            raise PlantError(f"scan has shape {p.shape}, expected (N, 3) with N > 0")
        if self.normals is not None and np.asarray(self.normals).shape != p.shape:
            raise PlantError(f"scan normals have shape {np.asarray(self.normals).shape}, points {p.shape}")
        if self.repeat_points_m is not None:
            q = np.asarray(self.repeat_points_m)
            if q.ndim != 2 or q.shape[1] != 3 or len(q) == 0:
                raise PlantError(f"repeat scan has shape {q.shape}, expected (M, 3) with M > 0")
            if self.repeat_normals is not None and np.asarray(self.repeat_normals).shape != q.shape:
                raise PlantError(f"repeat scan normals have shape {np.asarray(self.repeat_normals).shape}, "
                                 f"points {q.shape}")


class Plant:
    """Base of every plant: limit check (reject, never clamp) and the actuation count."""

    def __init__(self, rig: RigConfig) -> None:
        self.rig = rig
        self.actuations = 0

    @property
    def min_kpa(self) -> np.ndarray:
        return self.rig.min_kpa()

    @property
    def max_kpa(self) -> np.ndarray:
        return self.rig.max_kpa()

    def actuate(self, a_kpa) -> Measurement:
        """Apply ``a_kpa``, wait until settled, scan. Raises :class:`LimitError` for a vector outside limits."""
        try:
            a = self.rig.check_pressures(a_kpa, what="actuation")
        except ValueError as exc:
            raise LimitError(str(exc)) from None
        self.actuations += 1
        return self._actuate(a.copy())

    def _actuate(self, a_kpa: np.ndarray) -> Measurement:
        raise NotImplementedError

    # A chamber goes down when its setpoint falls by more than this: float round-off is not a move.
    DOWN_KPA = 1e-9

    def _approach_point(self, a_kpa: np.ndarray, last_kpa: np.ndarray | None, undershoot_kpa: float) -> np.ndarray | None:
        """Where ``a_kpa`` approached from below passes first (``[jobs] approach_undershoot_kpa``): every
        chamber going down from ``last_kpa`` ``undershoot_kpa`` below its new setpoint, never below its lower
        limit, the others at their setpoint; None when nothing needs it (off, no last setpoint, none goes down)."""
        if undershoot_kpa <= 0 or last_kpa is None:
            return None
        down = a_kpa < last_kpa - self.DOWN_KPA
        if not np.any(down):
            return None
        return np.where(down, np.maximum(a_kpa - undershoot_kpa, self.min_kpa), a_kpa)

    def close(self) -> None:
        """Release whatever the plant holds (a session, a device); the base holds nothing."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def load_plant(spec: str, rig: RigConfig, **options) -> Plant:
    """``"sim"`` → the in-process simulation; ``"package.module:Class"`` → ``Class(rig, **options)``."""
    if spec == "sim":
        from optimizer_service.sim_plant import SimPlant

        return SimPlant(rig, **options)
    module_name, sep, class_name = spec.partition(":")
    if not sep or not module_name or not class_name:
        raise PlantError(f"plant {spec!r}: expected 'sim' or 'package.module:Class'")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise PlantError(f"plant {spec!r}: cannot import {module_name!r}: {exc}") from None
    cls = getattr(module, class_name, None)
    if cls is None:
        raise PlantError(f"plant {spec!r}: module {module_name!r} has no {class_name!r}")
    plant = cls(rig, **options)
    for attr in ("actuate", "actuations"):
        if not hasattr(plant, attr):
            raise PlantError(f"plant {spec!r}: {class_name} lacks `{attr}` (see docs/optimizer.md)")
    return plant
