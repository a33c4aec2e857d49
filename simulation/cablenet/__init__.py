"""An independent test plant: a pre-tensioned cable net over the core, in seeded structural variants."""

from simulation.cablenet.fields import NetFields, build_fields
from simulation.cablenet.grid import CoreGrid, build_grid, read_core
from simulation.cablenet.history import ChamberHistory
from simulation.cablenet.net import CableNetSkin
from simulation.cablenet.variant import NOMINAL_SEED, Footprint, NetVariant, draw_variant

__all__ = [
    "CableNetSkin",
    "ChamberHistory",
    "CoreGrid",
    "Footprint",
    "NOMINAL_SEED",
    "NetFields",
    "NetVariant",
    "build_fields",
    "build_grid",
    "draw_variant",
    "read_core",
]
