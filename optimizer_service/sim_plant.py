"""SimPlant: the virtual rig in-process — skin model equilibrium, virtual scanner, the rig's cloud processing.

Settling is instantaneous: the skin model's quasi-static equilibrium is the settled shape (the
settling lag only matters to the live rig, where "wait until settled" is real). The scan goes
through the same steps as on the rig: the virtual scanner ray-casts skin + core in the scanner
frame, then ``scanner_service.processing`` applies the extrinsic, crop, outlier removal and voxel
budget. Physics comes from ``simulation.world`` so it is the same as ``mannequin sim`` runs.
"""

from __future__ import annotations

import msgspec
import numpy as np

from optimizer_service.plant import Measurement, Plant, PlantError
from shared.config import RigConfig


class SimPlant(Plant):
    """In-process simulated rig. ``nodes`` overrides the skin resolution (coarse meshes for tests)."""

    def __init__(self, rig: RigConfig, *, seed: int | None = None, nodes: int | None = None,
                 scanner_normals: bool = False) -> None:
        from scanner_service.processing import process_cloud
        from simulation.virtual_scanner import VirtualScanner
        from simulation.world import skin_model_for

        if nodes is not None:
            rig = msgspec.structs.replace(rig, simulation=msgspec.structs.replace(rig.simulation, nodes=int(nodes)))
        scanner_cfg = rig.scanner
        if not scanner_normals:  # the optimizer takes its normals from the B-spline fit
            scanner_cfg = msgspec.structs.replace(scanner_cfg, normals_radius_m=0.0)
        super().__init__(rig)
        self.seed = rig.simulation.seed if seed is None else int(seed)
        self.skin = skin_model_for(rig)
        self.scanner = VirtualScanner(scanner_cfg, seed=self.seed)
        self._scanner_cfg = scanner_cfg
        self._process = process_cloud
        core_v, core_t = self.skin.core_mesh()
        self._core_v = np.asarray(core_v, np.float64)
        self._core_t = np.asarray(core_t, np.int64)
        self.last_state = None

    def skin_mesh(self, a_kpa) -> tuple[np.ndarray, np.ndarray]:
        """The settled skin at ``a_kpa`` (vertices m, triangles), without scanning (truth, for tests)."""
        state = self.skin.solve(np.asarray(a_kpa, np.float64))
        self.last_state = state
        return state.nodes_m, state.triangles

    def _actuate(self, a_kpa: np.ndarray) -> Measurement:
        from simulation.skin import SkinSolveError

        try:
            v, t = self.skin_mesh(a_kpa)
        except SkinSolveError as exc:
            raise PlantError(f"skin model did not settle at {a_kpa.tolist()} kPa: {exc}") from None
        # Skin in front of the core; rays beside the skin patch see the core, as on the rig.
        verts = np.vstack((v, self._core_v))
        tris = np.vstack((t, self._core_t + len(v)))
        raw = self.scanner.scan(verts, tris, frame=self.actuations)
        cloud = self._process(raw, self._scanner_cfg, seed=self.seed + self.actuations)
        if cloud.frame_id != "mannequin":
            raise PlantError("scanner processing left the cloud in the scanner frame (apply_extrinsic is off)")
        return Measurement(points_m=cloud.points, normals=cloud.normals, pressure_kpa=a_kpa.copy(),
                           setpoint_kpa=a_kpa.copy())
