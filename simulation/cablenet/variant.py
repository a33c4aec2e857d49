"""Structural variants of the cable-net plant, drawn from a seed (seed 0: the nominal net).

A variant is what differs between real rigs built to one drawing: how much of the skin is bonded and
where (border bands, quilting spots, seams between chambers), the footprints' shape, place, size and
edge, whether an overlapping chamber sits on, beside or under its neighbours, the pre-tension and the
stitches' hold-down (the pressure where the skin lifts), strain stiffening or softening, uneven wall
thickness, each chamber's valve curve, chambers wired to other channels, and pressure hysteresis with
a slow drift. Pure: the seed gives the same variant on every machine (``numpy.random.default_rng``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

NOMINAL_SEED = 0

# ranges the seeded draws come from (uniform unless said); each is a plausible spread of hand-built rigs
# E·t of the nominal skin (silicone ~200 kPa × 6 mm): 40 mm peak lift with one chamber at 10 kPa, as the
# rig's own model is calibrated (43-51 mm, docs/skin.md), so bodies ask the same pressures of both
STIFFNESS_N_PER_M = 1200.0
STIFFNESS_SCALE = (0.6, 1.6)
PRESTRETCH_AROUND = (1.0, 1.08)  # horizontal fibres (round the torso)
PRESTRETCH_UP = (1.0, 1.02)  # vertical fibres
STIFFENING = (-2.0, 4.0)  # β of the fibre law: < 0 softens, > 0 stiffens
THICKNESS_UNEVEN = (0.0, 0.35)  # amplitude of the log-thickness field
BENDING_SCALE = (0.3, 3.0)  # log-uniform
HOLD_KPA = (0.0, 2.0)  # stitches' hold-down pressure
HOLD_UNEVEN = (0.0, 0.6)  # its relative spread over the skin
BORDER_BAND_M = (0.005, 0.03)  # bonded band at each side of the patch
SPOTS = (0, 6)  # quilting spots bonded to the core
SPOT_RADIUS_M = (0.004, 0.012)
SEAM_BONDED_P = 0.5  # chance that the seam between two neighbouring chambers is glued down
FOOTPRINT_SHIFT_M = 0.015
FOOTPRINT_SCALE = (0.85, 1.15)
FOOTPRINT_CORNER = (2.5, 12.0)  # superellipse exponent (2: an ellipse, large: the polygon's box)
POLYGON_P = 0.3  # chance that a footprint keeps its polygon exactly
EDGE_M = (0.004, 0.03)  # width of the footprint's edge ramp: sharp ↔ soft
STACKING = ("stacked", "beside", "sum")
STACK_NORM = (4.0, 12.0)  # exponent of the smooth max where stacked chambers overlap
VALVE_DEADBAND_KPA = (0.0, 1.5)
VALVE_EXPONENT = (0.8, 1.3)
VALVE_GAIN = (0.85, 1.15)
PERMUTE_P = 0.2  # chance that two channels are wired to each other's chambers
HYSTERESIS_KPA = (0.0, 0.3)  # half-width of the pressure play
DRIFT = (-0.03, 0.03)  # relative change of every chamber's pressure after many loadings
DRIFT_LOADINGS = 30.0  # loadings (actuations) for 63 % of the drift
SENSOR_GAIN = (0.94, 1.06)
SENSOR_OFFSET_KPA = (-0.5, 0.5)


@dataclass(frozen=True)
class Footprint:
    """How one chamber's footprint departs from its rig-file polygon (lengths in metres)."""

    shift_m: tuple[float, float] = (0.0, 0.0)
    scale: tuple[float, float] = (1.0, 1.0)
    corner: float | None = None  # superellipse exponent over the polygon's box; None: the polygon itself
    edge_m: float = 0.008


@dataclass(frozen=True)
class NetVariant:
    """One structural variant of the cable-net plant."""

    seed: int = NOMINAL_SEED
    stiffness_n_per_m: float = STIFFNESS_N_PER_M
    prestretch_around: float = 1.04
    prestretch_up: float = 1.0
    stiffening: float = 0.0
    thickness_uneven: float = 0.0
    bending_scale: float = 1.0
    hold_kpa: float = 1.0
    hold_uneven: float = 0.0
    border_band_m: tuple[float, float, float, float] = (0.015, 0.015, 0.015, 0.015)  # bottom, top, right, left
    spots: tuple[tuple[float, float, float], ...] = ()  # (x, y, radius) m
    seams_bonded: tuple[tuple[int, int], ...] = ()  # chamber pairs whose seam is glued
    footprints: tuple[Footprint, ...] = ()  # per chamber; empty: every polygon as written
    stacking: str = "stacked"
    stack_norm: float = 8.0
    valve_deadband_kpa: tuple[float, ...] = ()  # per chamber; empty: none
    valve_exponent: tuple[float, ...] = ()
    valve_gain: tuple[float, ...] = ()
    wiring: tuple[int, ...] = ()  # chamber c is driven by channel wiring[c]; empty: the identity
    hysteresis_kpa: tuple[float, ...] = ()
    drift: tuple[float, ...] = ()
    field_seed: int = 0  # of the thickness and hold-down fields
    sensor_gain: tuple[float, ...] = ()  # for the plant rig file (``variant_rig``)
    sensor_offset_kpa: tuple[float, ...] = ()
    notes: tuple[str, ...] = field(default=(), compare=False)

    def __post_init__(self) -> None:
        if self.stacking not in STACKING:
            raise ValueError(f"stacking must be one of {STACKING}, got {self.stacking!r}")
        if self.stiffness_n_per_m <= 0 or self.bending_scale <= 0:
            raise ValueError("stiffness and bending scale must be positive")
        if not (1.0 <= self.prestretch_around < 1.5 and 1.0 <= self.prestretch_up < 1.5):
            raise ValueError("pre-stretches must be in [1, 1.5)")
        if self.stiffening <= -10 or self.hold_kpa < 0 or not 0 <= self.hold_uneven < 1:
            raise ValueError("stiffening > -10, hold_kpa >= 0 and hold_uneven in [0, 1) are required")

    def per_chamber(self, values: tuple[float, ...], k: int, default: float) -> np.ndarray:
        return np.asarray(values, np.float64) if values else np.full(k, default)

    def wiring_for(self, k: int) -> np.ndarray:
        return np.asarray(self.wiring, np.int64) if self.wiring else np.arange(k)


def draw_variant(seed: int, k: int) -> NetVariant:
    """The variant of ``seed`` for a rig of ``k`` chambers (seed 0: the nominal net, nothing drawn)."""
    if seed < 0:
        raise ValueError(f"variant seed must be >= 0, got {seed}")
    if seed == NOMINAL_SEED:
        return NetVariant()
    rng = np.random.default_rng([seed, k])
    u = rng.uniform
    notes = []
    stacking = str(rng.choice(STACKING))
    footprints = []
    for _ in range(k):
        corner = None if rng.random() < POLYGON_P else float(u(*FOOTPRINT_CORNER))
        footprints.append(Footprint(shift_m=(float(u(-1, 1) * FOOTPRINT_SHIFT_M), float(u(-1, 1) * FOOTPRINT_SHIFT_M)),
                                    scale=(float(u(*FOOTPRINT_SCALE)), float(u(*FOOTPRINT_SCALE))), corner=corner,
                                    edge_m=float(np.exp(u(*np.log(EDGE_M))))))
    wiring = np.arange(k)
    if k >= 2 and rng.random() < PERMUTE_P:
        a, b = rng.choice(k, 2, replace=False)
        wiring[[a, b]] = wiring[[b, a]]
        notes.append(f"channels {a} and {b} swapped")
    seams = tuple((a, b) for a in range(k) for b in range(a + 1, k) if rng.random() < SEAM_BONDED_P)
    n_spots = int(rng.integers(SPOTS[0], SPOTS[1] + 1))
    spots = tuple((float(u(-0.12, 0.12)), float(u(-0.09, 0.21)), float(u(*SPOT_RADIUS_M))) for _ in range(n_spots))
    return NetVariant(
        seed=seed, stiffness_n_per_m=STIFFNESS_N_PER_M * float(u(*STIFFNESS_SCALE)),
        prestretch_around=float(u(*PRESTRETCH_AROUND)), prestretch_up=float(u(*PRESTRETCH_UP)),
        stiffening=float(u(*STIFFENING)), thickness_uneven=float(u(*THICKNESS_UNEVEN)),
        bending_scale=float(np.exp(u(*np.log(BENDING_SCALE)))), hold_kpa=float(u(*HOLD_KPA)),
        hold_uneven=float(u(*HOLD_UNEVEN)), border_band_m=tuple(float(u(*BORDER_BAND_M)) for _ in range(4)),
        spots=spots, seams_bonded=seams, footprints=tuple(footprints), stacking=stacking,
        stack_norm=float(u(*STACK_NORM)),
        valve_deadband_kpa=tuple(float(x) for x in u(*VALVE_DEADBAND_KPA, k)),
        valve_exponent=tuple(float(x) for x in u(*VALVE_EXPONENT, k)),
        valve_gain=tuple(float(x) for x in u(*VALVE_GAIN, k)), wiring=tuple(int(x) for x in wiring),
        hysteresis_kpa=tuple(float(x) for x in u(*HYSTERESIS_KPA, k)), drift=tuple(float(x) for x in u(*DRIFT, k)),
        field_seed=int(rng.integers(2**31)), sensor_gain=tuple(float(x) for x in u(*SENSOR_GAIN, k)),
        sensor_offset_kpa=tuple(float(x) for x in u(*SENSOR_OFFSET_KPA, k)), notes=tuple(notes))
