"""Cloud processing, pure (Open3D/numpy, no Zenoh): extrinsic → RoI crop → outlier removal → voxel budget → normals.

Each step is switched by ``[scanner]`` (``apply_extrinsic``, ``crop``, ``outlier_neighbors = 0``,
``voxel_m = 0`` / ``max_points = 0``, ``normals_radius_m = 0`` turn a step off). ``process_cloud`` is
what a measurement gets; ``view_cloud`` the live view, at a view's spacing. Also here: fusing n raw
frames of a fixed scanner into one (per-pixel median or mean on a depth grid), for captures.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from shared.config import ScannerConfig
from shared.transforms import transform_points

# Voxel-size retries when a voxel size leaves more points than the budget.
_BUDGET_TRIES = 6
# Neighbours per normal fit: 16 fits a plane well and costs half of 30 (the 2 cores are shared).
NORMALS_MAX_NN = 16


@dataclass
class Processed:
    """A processed cloud: points (N, 3) float64, unit normals or None, its frame and per-step counts."""

    points: np.ndarray
    normals: np.ndarray | None
    frame_id: str
    counts: dict[str, int] = field(default_factory=dict)
    voxel_m: float = 0.0


def _o3d_cloud(points: np.ndarray):
    import open3d as o3d

    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))


def crop_mask(points_m: np.ndarray, lo_m, hi_m, polygon_xy_m=None) -> np.ndarray:
    """Boolean mask of points inside the box [lo, hi] and, if given, inside the (x, y) polygon."""
    p = np.asarray(points_m)
    mask = np.all((p >= np.asarray(lo_m)) & (p <= np.asarray(hi_m)), axis=1)
    if polygon_xy_m is not None and len(polygon_xy_m) >= 3 and mask.any():
        from matplotlib.path import Path as PolyPath

        inside = PolyPath(np.asarray(polygon_xy_m, dtype=np.float64)).contains_points(p[mask, :2])
        mask[np.flatnonzero(mask)[~inside]] = False
    return mask


def remove_statistical_outliers(points_m: np.ndarray, neighbors: int, std_ratio: float) -> np.ndarray:
    """Indices of points kept by Open3D's statistical outlier removal (mean neighbour distance test)."""
    if neighbors <= 0 or len(points_m) <= neighbors:
        return np.arange(len(points_m))
    _, kept = _o3d_cloud(points_m).remove_statistical_outlier(nb_neighbors=int(neighbors), std_ratio=float(std_ratio))
    return np.asarray(kept, dtype=np.int64)


def downsample_to_budget(points_m: np.ndarray, voxel_m: float, max_points: int,
                         seed: int = 0) -> tuple[np.ndarray, float]:
    """Voxel-average the cloud at ``voxel_m``, growing the voxel until at most ``max_points`` remain.

    A surface cloud's count falls with the square of the voxel size, so each retry scales the voxel by
    sqrt(count / budget). If retries do not reach the budget, a seeded uniform subsample finishes it.
    Returns (points, voxel size used; 0 when no voxel step ran).
    """
    pts = np.asarray(points_m, dtype=np.float64)
    used = 0.0
    if voxel_m > 0 and len(pts):
        voxel = float(voxel_m)
        out = np.asarray(_o3d_cloud(pts).voxel_down_sample(voxel).points)
        for _ in range(_BUDGET_TRIES):
            if not max_points or len(out) <= max_points:
                break
            voxel *= math.sqrt(len(out) / max_points) * 1.02
            out = np.asarray(_o3d_cloud(pts).voxel_down_sample(voxel).points)
        pts, used = out, voxel
    if max_points and len(pts) > max_points:
        keep = np.sort(np.random.default_rng(seed).choice(len(pts), size=max_points, replace=False))
        pts = pts[keep]
    return pts, used


def estimate_normals(points_m: np.ndarray, radius_m: float, viewpoint_m) -> np.ndarray:
    """Unit normals from local PCA (radius search, at most NORMALS_MAX_NN neighbours), oriented towards the viewpoint."""
    import open3d as o3d

    c = _o3d_cloud(points_m)
    c.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=float(radius_m), max_nn=NORMALS_MAX_NN))
    c.orient_normals_towards_camera_location(np.asarray(viewpoint_m, dtype=np.float64))
    return np.asarray(c.normals, dtype=np.float64)


def _in_roi(points_scanner_m: np.ndarray, cfg: ScannerConfig) -> tuple[np.ndarray, dict[str, int], str, np.ndarray]:
    """The finite points, in the mannequin frame (if configured) and cropped: (points, counts, frame id, viewpoint)."""
    pts = np.asarray(points_scanner_m, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"a cloud must have shape (N, 3), got {pts.shape}")
    pts = pts[np.isfinite(pts).all(axis=1)]
    counts = {"raw": len(pts)}
    frame_id = "scanner"
    viewpoint = np.zeros(3)
    if cfg.apply_extrinsic:
        ext = cfg.extrinsic_np()
        pts = transform_points(ext, pts)
        viewpoint = ext[:3, 3].copy()
        frame_id = "mannequin"
    if cfg.crop:
        pts = pts[crop_mask(pts, cfg.crop_min_m, cfg.crop_max_m, cfg.crop_polygon_m or None)]
        counts["cropped"] = len(pts)
    return pts, counts, frame_id, viewpoint


def _normals(pts: np.ndarray, cfg: ScannerConfig, viewpoint: np.ndarray) -> np.ndarray | None:
    return estimate_normals(pts, cfg.normals_radius_m, viewpoint) if cfg.normals_radius_m > 0 and len(pts) >= 3 \
        else None


def process_cloud(points_scanner_m: np.ndarray, cfg: ScannerConfig, *, seed: int = 0,
                  max_points: int | None = None) -> Processed:
    """Run the configured steps, in order, on one raw scanner-frame cloud (what a measurement gets).

    ``max_points`` (None: ``cfg.max_points``) is the point budget of this cloud; the voxel grows until
    the budget holds. The outlier test sees every cropped point, before voxel averaging merges flying
    pixels into surface points.
    """
    pts, counts, frame_id, viewpoint = _in_roi(points_scanner_m, cfg)
    pts = pts[remove_statistical_outliers(pts, cfg.outlier_neighbors, cfg.outlier_std_ratio)]
    counts["inliers"] = len(pts)
    budget = cfg.max_points if max_points is None else int(max_points)
    pts, voxel = downsample_to_budget(pts, cfg.voxel_m, budget, seed)
    counts["downsampled"] = len(pts)
    return Processed(pts, _normals(pts, cfg, viewpoint), frame_id, counts, voxel)


def view_cloud(points_scanner_m: np.ndarray, cfg: ScannerConfig, *, voxel_m: float, max_points: int,
               seed: int = 0) -> Processed:
    """The live view of one raw frame: voxels of ``voxel_m`` (at least ``cfg.voxel_m``) first, then the
    outlier test and the normals on the view's points, at most ``max_points``.

    A view is drawn, not measured, so it is cut to a view's spacing before the two neighbour searches
    that cost most of process_cloud's time (docs/BENCHMARKS.md, "scanner3"). Averaged voxels
    leave flying pixels on their own; the test still drops most of them (a few per frame stay where
    process_cloud keeps none).
    """
    pts, counts, frame_id, viewpoint = _in_roi(points_scanner_m, cfg)
    pts, voxel = downsample_to_budget(pts, max(float(voxel_m), cfg.voxel_m), int(max_points), seed)
    counts["downsampled"] = len(pts)
    pts = pts[remove_statistical_outliers(pts, cfg.outlier_neighbors, cfg.outlier_std_ratio)]
    counts["inliers"] = len(pts)
    return Processed(pts, _normals(pts, cfg, viewpoint), frame_id, counts, voxel)


# ----------------------------------------------------------------------------------------------------
# fusion of n frames from a fixed scanner

def fuse_frames(frames_scanner_m: list[np.ndarray], cell_m: float = 0.001, how: str = "median",
                min_share: float = 0.5) -> np.ndarray:
    """Fuse raw scanner-frame clouds of a still scene into one, per pixel of a virtual depth grid.

    Points are binned by viewing direction (x/z, y/z) on a grid whose cells are ``cell_m`` wide at the
    clouds' median depth, i.e. a depth image. Per frame a cell's points are averaged; across frames
    each coordinate takes the median (robust to outliers and flying pixels) or the mean (lower noise,
    not robust). A cell seen in fewer than ``min_share`` of the frames is dropped (it was an outlier or
    a dropout edge); a hole in one frame is filled by the others. No registration: the scanner is fixed.
    """
    if how not in ("median", "mean"):
        raise ValueError(f"fuse must be 'median' or 'mean', got {how!r}")
    frames = [np.asarray(f, dtype=np.float64) for f in frames_scanner_m]
    if not frames:
        raise ValueError("fuse_frames needs at least one frame")
    if len(frames) == 1:
        return frames[0]
    n = len(frames)
    pts = np.concatenate(frames)
    which = np.repeat(np.arange(n), [len(f) for f in frames])
    ok = np.isfinite(pts).all(axis=1) & (pts[:, 2] > 1e-6)
    pts, which = pts[ok], which[ok]
    if not len(pts):
        return np.empty((0, 3))
    cell_angle = cell_m / float(np.median(pts[:, 2]))
    ij = np.floor(pts[:, :2] / pts[:, 2:3] / cell_angle).astype(np.int64)
    ij -= ij.min(axis=0)
    # one int64 key per cell, row-major like the (i, j) pairs: np.unique(axis=0) on the pairs sorted
    # them as void records, 0.5 s of a capture's CPU
    _, cell = np.unique(ij[:, 0] * (int(ij[:, 1].max()) + 1) + ij[:, 1], return_inverse=True)
    cell = cell.reshape(-1)
    n_cells = int(cell.max()) + 1
    slot = cell * n + which  # one (cell, frame) pair
    count = np.bincount(slot, minlength=n_cells * n).reshape(n_cells, n)
    per = np.stack([np.bincount(slot, weights=pts[:, k], minlength=n_cells * n) for k in range(3)], axis=-1)
    per = per.reshape(n_cells, n, 3)
    seen = count > 0
    per[seen] /= count[seen][:, None]
    per[~seen] = np.nan
    keep = seen.sum(axis=1) >= max(1, math.ceil(min_share * n))
    per = per[keep]
    return _nanmedian_frames(per, seen[keep]) if how == "median" else np.nanmean(per, axis=1)


def _nanmedian_frames(per: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """``np.nanmedian(per, axis=1)`` of (cells, frames, 3) values, NaN where a frame did not see the
    cell, every cell seen at least once; by one sort (NaN sorts last) instead of nanmedian's masked
    arrays."""
    ordered = np.sort(per, axis=1)
    seen_n = seen.sum(axis=1)
    lo = ((seen_n - 1) // 2)[:, None, None]
    hi = (seen_n // 2)[:, None, None]
    lo_v = np.take_along_axis(ordered, np.broadcast_to(lo, (len(per), 1, 3)), axis=1)[:, 0]
    hi_v = np.take_along_axis(ordered, np.broadcast_to(hi, (len(per), 1, 3)), axis=1)[:, 0]
    return (lo_v + hi_v) / 2.0
