"""Known-answer geometry for the scanner tests: planes and spheres as meshes or clouds, and rig files."""

from __future__ import annotations

from pathlib import Path

import msgspec
import numpy as np

from shared.config import RigConfig, ScannerConfig, VirtualScannerConfig


def plane_mesh(z_m: float = 0.0, half_m: float = 0.4, n: int = 20):
    """A square grid mesh in the mannequin plane z = z_m, facing +z (the scanner)."""
    x = np.linspace(-half_m, half_m, n + 1)
    xx, yy = np.meshgrid(x, x + 0.06)
    v = np.column_stack((xx.ravel(), yy.ravel(), np.full(xx.size, z_m)))
    i = np.arange(n)
    a = (i[:, None] * (n + 1) + i[None, :]).ravel()
    t = np.vstack((np.column_stack((a, a + 1, a + n + 2)), np.column_stack((a, a + n + 2, a + n + 1))))
    return v, t.astype(np.int32)


def noise_free(**changes) -> ScannerConfig:
    """Scanner config whose virtual scanner is exact unless ``changes`` say otherwise."""
    v = VirtualScannerConfig(depth_noise_mm=0.0, dropout=0.0, holes=0, outliers=0.0, seed=7)
    return ScannerConfig(virtual=msgspec.structs.replace(v, **changes))


def plane_cloud(n: int, rng: np.random.Generator, z_m: float = 0.0, sigma_m: float = 0.0, half_m: float = 0.15):
    x = rng.uniform(-half_m, half_m, (n, 2))
    return np.column_stack((x, z_m + rng.normal(0, sigma_m, n)))


def sphere_cap(n: int, rng: np.random.Generator, radius_m: float, centre_m) -> np.ndarray:
    """Points on the half of a sphere that faces +z."""
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d[:, 2] = np.abs(d[:, 2])
    return np.asarray(centre_m) + radius_m * d


def write_rig(path: Path, name: str = "scantest", scanner: str = "", virtual: str = "") -> Path:
    """A rig TOML with only [rig], [scanner] and [scanner.virtual] given (everything else default)."""
    text = f'[rig]\nname = "{name}"\n\n[scanner]\n{scanner}\n\n[scanner.virtual]\n{virtual}\n'
    path.write_text(text)
    msgspec.toml.decode(text, type=RigConfig)  # fail here, not in the child, on a typo
    return path
