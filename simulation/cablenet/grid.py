"""A structured grid over the rigid core: rows of equal height, columns equally spaced in arc length.

The cable net's own discretisation (independent of ``simulation.mannequin``'s hexagonal remesh): for
each row height y the core's front contour is ray-cast along -z and cut where the core turns away
from the scanner; every row gets the same number of nodes, evenly spaced along its contour, so node
(i, j) has the neighbours (i±1, j) and (i, j±1). Normals come from the grid's own tangents.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

# ray casting along -z from this height (m), above every core point
_RAY_ORIGIN_Z_M = 2.0
# sampling step of a row's contour before it is resampled onto the grid (m)
_CONTOUR_STEP_M = 5e-4


@dataclass(frozen=True, eq=False)
class CoreGrid:
    """Grid nodes on the core (row-major, ``index = j * nx + i``), their normals and the core mesh."""

    nx: int  # nodes per row (across the body)
    ny: int  # rows (bottom to top)
    rest_m: np.ndarray  # (N, 3) nodes on the core
    normals: np.ndarray  # (N, 3) unit outward normals
    xy_m: np.ndarray  # (N, 2) planar position (x, y)
    triangles: np.ndarray  # (T, 3) two per grid cell, counter-clockwise seen from +z
    node_area_m2: np.ndarray  # (N,) surface area each node stands for
    core_vertices_m: np.ndarray
    core_triangles: np.ndarray

    @property
    def n(self) -> int:
        return len(self.rest_m)

    def index(self, i: np.ndarray, j: np.ndarray) -> np.ndarray:
        return np.asarray(j) * self.nx + np.asarray(i)


def _scene(vertices: np.ndarray, triangles: np.ndarray):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(triangles.astype(np.uint32)))
    return scene


def _cast_down(scene, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Surface height z and the face normal's z under each (x, y) (NaN where the ray misses)."""
    import open3d as o3d

    rays = np.zeros((len(xy), 6), np.float32)
    rays[:, :2] = xy
    rays[:, 2] = _RAY_ORIGIN_Z_M
    rays[:, 5] = -1.0
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    t = ans["t_hit"].numpy().astype(np.float64)
    nz = ans["primitive_normals"].numpy()[:, 2].astype(np.float64)
    hit = np.isfinite(t)
    return np.where(hit, _RAY_ORIGIN_Z_M - t, np.nan), np.where(hit, np.abs(nz), 0.0)


def _row(scene, y: float, x_lim: float, min_normal_z: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The usable front contour at height y: x, z and arc length, contiguous around x = 0."""
    x = np.arange(-x_lim, x_lim + _CONTOUR_STEP_M / 2, _CONTOUR_STEP_M)
    z, nz = _cast_down(scene, np.column_stack([x, np.full_like(x, y)]))
    ok = np.isfinite(z) & (nz >= min_normal_z)
    steep = np.abs(np.diff(np.nan_to_num(z))) > _CONTOUR_STEP_M / max(min_normal_z, 1e-3)
    joined = ok[:-1] & ok[1:] & ~steep
    mid = int(np.argmin(np.abs(x)))
    if not ok[mid]:
        raise ValueError(f"the core is not under x = 0 at y = {y:.3f} m")
    lo = mid
    while lo > 0 and joined[lo - 1]:
        lo -= 1
    hi = mid
    while hi < len(x) - 1 and joined[hi]:
        hi += 1
    xs, zs = x[lo:hi + 1], z[lo:hi + 1]
    s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(xs), np.diff(zs)))])
    return xs, zs, s


def build_grid(core_vertices_m: np.ndarray, core_triangles: np.ndarray, *, x_range_m, y_range_m, n_nodes: int,
               y_margin_m: float, lateral_margin_m: float, min_normal_z: float) -> CoreGrid:
    """Grid of about ``n_nodes`` nodes over the core's front between the RoI's rows ± ``y_margin_m``."""
    scene = _scene(core_vertices_m, core_triangles)
    x_lim = max(abs(x_range_m[0]), abs(x_range_m[1])) + lateral_margin_m
    y_lo, y_hi = y_range_m[0] - y_margin_m, y_range_m[1] + y_margin_m
    probe = [_row(scene, float(y), x_lim, min_normal_z)[2][-1] for y in np.linspace(y_lo, y_hi, 9)]
    width = float(np.mean(probe))
    ny = max(4, int(round(np.sqrt(n_nodes * (y_hi - y_lo) / width))))
    nx = max(4, int(round(n_nodes / ny)))
    rest = np.empty((ny, nx, 3))
    for j, y in enumerate(np.linspace(y_lo, y_hi, ny)):
        xs, zs, s = _row(scene, float(y), x_lim, min_normal_z)
        sg = np.linspace(0.0, s[-1], nx)
        rest[j, :, 0] = np.interp(sg, s, xs)
        rest[j, :, 1] = y
        rest[j, :, 2] = np.interp(sg, s, zs)
    normals = _grid_normals(rest)
    tris = _grid_triangles(nx, ny)
    flat = rest.reshape(-1, 3)
    area = _node_areas(flat, tris)
    return CoreGrid(nx=nx, ny=ny, rest_m=flat, normals=normals.reshape(-1, 3), xy_m=flat[:, :2].copy(),
                    triangles=tris, node_area_m2=area, core_vertices_m=core_vertices_m, core_triangles=core_triangles)


def _grid_normals(rest: np.ndarray) -> np.ndarray:
    """Unit normals from central differences of the grid (one-sided at its border), facing +z."""
    t_i = np.gradient(rest, axis=1)
    t_j = np.gradient(rest, axis=0)
    n = np.cross(t_i, t_j)
    n *= np.sign(n[..., 2:3] + 1e-300)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def _grid_triangles(nx: int, ny: int) -> np.ndarray:
    """Two triangles per cell, the diagonals alternating like a chequerboard (no preferred direction)."""
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1))
    i, j = i.ravel(), j.ravel()
    a, b, c, d = j * nx + i, j * nx + i + 1, (j + 1) * nx + i + 1, (j + 1) * nx + i
    even = (i + j) % 2 == 0
    t1 = np.where(even[:, None], np.column_stack([a, b, c]), np.column_stack([a, b, d]))
    t2 = np.where(even[:, None], np.column_stack([a, c, d]), np.column_stack([b, c, d]))
    return np.vstack([t1, t2]).astype(np.int64)  # x right, y up: (a, b, c) runs counter-clockwise from +z


def _node_areas(x: np.ndarray, tris: np.ndarray) -> np.ndarray:
    e = np.cross(x[tris[:, 1]] - x[tris[:, 0]], x[tris[:, 2]] - x[tris[:, 0]])
    area = 0.5 * np.linalg.norm(e, axis=1)
    return np.bincount(tris.ravel(), np.repeat(area / 3.0, 3), minlength=len(x))


def read_core(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (m) and triangles of a PLY core mesh."""
    from simulation.mannequin import read_mesh

    return read_mesh(path)
