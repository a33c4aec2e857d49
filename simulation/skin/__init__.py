"""Hyperelastic skin of the virtual rig: Ogden membrane over the rigid core, inflated by chambers."""

from simulation.skin.model import SkinModel, SkinSolveError, SkinState, skin_surface_mesh
from simulation.skin.params import SkinParams

__all__ = ["SkinModel", "SkinParams", "SkinSolveError", "SkinState", "skin_surface_mesh"]
