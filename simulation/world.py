"""The virtual rig's physics built from a rig config: mannequin patch, skin model, settling lag.

One place maps ``[simulation]``, ``[roi]`` and the chambers of a :class:`RigConfig` onto the skin
model's own parameter types, so the rig process (``mannequin sim``), the optimizer's in-process
``SimPlant`` and a plant's truth (``SkinPredictor.for_plant``) run exactly the same physics.
``[simulation] physics`` picks it: ``ogden`` (``simulation.skin``, the rig's own model) or ``cablenet``
(``simulation.cablenet``, the independent test plant, its structure drawn from ``variant_seed``).
"""

from __future__ import annotations

from functools import lru_cache
from typing import TYPE_CHECKING

import msgspec
import numpy as np

from shared.config import RigConfig

from .mannequin import ChamberSpec, Mannequin, PatchSpec, UVDomain, build_mannequin
from .settling import Settling
from .skin import SkinModel, SkinParams

# The cable net's Newton caps each node's step at 10 mm and converges linearly near full inflation on its
# softer variants: variant 12 with every chamber at its limit, from rest, takes 91 iterations, past the
# skin model's 60 ([simulation] newton_max_iter), which then failed the benchmark's best reachable.
CABLENET_MIN_NEWTON_ITER = 200

if TYPE_CHECKING:
    from .cablenet import CableNetSkin, ChamberHistory


def skin_params(rig: RigConfig) -> SkinParams:
    s = rig.simulation
    return SkinParams(
        shear_modulus_kpa=s.shear_modulus_kpa, ogden_alpha=s.ogden_alpha, thickness_m=s.thickness_mm / 1000.0,
        pre_stretch=s.prestretch, opening_pressure_kpa=s.opening_pressure_kpa,
        opening_smoothing_kpa=s.opening_smoothing_kpa, layer_smoothing_kpa=s.layer_smoothing_kpa,
        contact_stiffness_kpa_per_mm=s.contact_stiffness_kpa_per_mm, newton_max_iter=s.newton_max_iter,
        residual_rtol=s.residual_rtol)


def chamber_specs(rig: RigConfig) -> tuple[ChamberSpec, ...]:
    return tuple(ChamberSpec(c.name, tuple((float(u), float(v)) for u, v in c.footprint_uv)) for c in rig.chambers)


def patch_spec(rig: RigConfig) -> PatchSpec:
    s = rig.simulation
    return PatchSpec(n_nodes=s.nodes, free_margin_m=s.free_margin_m, bond_band_m=s.bond_band_m,
                     lateral_margin_m=s.lateral_margin_m, min_normal_z=s.min_normal_z)


def uv_domain(rig: RigConfig) -> UVDomain:
    return UVDomain(x_range_m=tuple(rig.roi.x_range_m), y_range_m=tuple(rig.roi.y_range_m))


@lru_cache(maxsize=4)
def _mannequin_cached(rig_json: bytes) -> Mannequin:
    rig = msgspec.json.decode(rig_json, type=RigConfig)
    return build_mannequin(chambers=chamber_specs(rig), patch=patch_spec(rig), domain=uv_domain(rig),
                           core_path=rig.path("simulation.core_full_mesh"),
                           roi_path=rig.path("simulation.core_roi_mesh"))


def mannequin_for(rig: RigConfig) -> Mannequin:
    """The remeshed skin patch of this rig (cached per process: remeshing takes a moment)."""
    rig_json = msgspec.json.encode(rig)
    return _mannequin_cached(rig_json)


@lru_cache(maxsize=4)
def _grid_cached(rig_json: bytes):
    from .cablenet import build_grid, read_core

    rig = msgspec.json.decode(rig_json, type=RigConfig)
    s = rig.simulation
    core_v, core_t = read_core(rig.path("simulation.core_full_mesh"))
    return build_grid(core_v, core_t, x_range_m=tuple(rig.roi.x_range_m), y_range_m=tuple(rig.roi.y_range_m),
                      n_nodes=s.nodes, y_margin_m=s.free_margin_m + s.bond_band_m,
                      lateral_margin_m=s.lateral_margin_m, min_normal_z=s.min_normal_z)


def _grid_key(rig: RigConfig) -> bytes:
    """What the cable net's grid depends on (so variants of one rig share it)."""
    s = rig.simulation
    key = msgspec.structs.replace(rig, chambers=rig.chambers[:1], calibration=None,
                                  simulation=msgspec.structs.replace(s, variant_seed=0, seed=0))
    return msgspec.json.encode(key)


def cable_net_for(rig: RigConfig) -> "CableNetSkin":
    """A fresh cable-net plant of this rig and its ``variant_seed``."""
    from .cablenet import CableNetSkin, build_fields, draw_variant

    s = rig.simulation
    grid = _grid_cached(_grid_key(rig))
    dom = uv_domain(rig)
    polygons = [dom.to_xy(np.asarray(c.footprint_uv, np.float64)) for c in rig.chambers]
    variant = draw_variant(s.variant_seed, rig.k)
    return CableNetSkin(grid, build_fields(grid, variant, polygons), variant,
                        contact_kpa_per_mm=s.contact_stiffness_kpa_per_mm,
                        newton_max_iter=max(s.newton_max_iter, CABLENET_MIN_NEWTON_ITER), residual_rtol=s.residual_rtol)


def skin_model_for(rig: RigConfig) -> "SkinModel | CableNetSkin":
    """A fresh skin model of this rig's physics (its own warm-start state)."""
    if rig.simulation.physics == "cablenet":
        return cable_net_for(rig)
    return SkinModel(mannequin_for(rig), skin_params(rig))


def chamber_history_for(rig: RigConfig) -> "ChamberHistory | None":
    """The pressure hysteresis and drift of this rig's plant, applied where the rig loads it (the sim process,
    ``SimPlant``), not in a truth; None when it has none."""
    if rig.simulation.physics != "cablenet":
        return None
    from .cablenet import ChamberHistory, draw_variant

    history = ChamberHistory.of(draw_variant(rig.simulation.variant_seed, rig.k), rig.k)
    return history if history.active else None


def settling_for(rig: RigConfig, model) -> Settling:
    s = rig.simulation
    return Settling(model.rest_nodes_m, tau_s=s.settle_tau_s, time_scale=s.time_scale,
                    hysteresis_m=s.hysteresis_mm / 1000.0)
