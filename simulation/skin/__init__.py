"""Hyperelastic skin of the virtual rig: Ogden membrane over the rigid core, inflated by chambers."""

from simulation.skin.model import SkinModel, SkinSolveError, SkinState, skin_surface_mesh
from simulation.skin.params import SkinParams
from simulation.skin.analysis import (
    Reach,
    off_diagonal_share,
    region_displacement_m,
    region_jacobian,
    signed_gap_to_core_m,
    target_beyond_skin,
)

__all__ = [
    "Reach",
    "off_diagonal_share",
    "region_displacement_m",
    "region_jacobian",
    "signed_gap_to_core_m",
    "target_beyond_skin",
    "SkinModel",
    "SkinParams",
    "SkinSolveError",
    "SkinState",
    "skin_surface_mesh",
]
