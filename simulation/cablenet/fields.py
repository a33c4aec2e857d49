"""Per-node fields of a variant on its grid: bonded nodes, footprint weights, hold-down, wall thickness."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from matplotlib.path import Path as PolygonPath

from .grid import CoreGrid
from .variant import Footprint, NetVariant

# seams: only chambers this close to each other (m) have a seam between them
SEAM_MAX_GAP_M = 0.03
# a pair of footprints overlaps where both weights exceed this (the smaller one then lies on top)
OVERLAP_WEIGHT = 0.5
# smooth random fields: Gaussian bumps of these widths (m)
FIELD_BUMPS = 6
FIELD_WIDTH_M = (0.03, 0.08)


@dataclass(frozen=True, eq=False)
class NetFields:
    bonded: np.ndarray  # (N,) bool
    weight: np.ndarray  # (N, k) share of each chamber's pressure a node feels, in [0, 1]
    overlap_top: np.ndarray  # (N,) bool: node under a stacked pair (for the stacking rule)
    hold_pa: np.ndarray  # (N,) stitches' hold-down
    thickness: np.ndarray  # (N,) relative wall thickness


def _polygon_sd(xy: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Signed distance (m) of points to a polygon: positive inside."""
    a = poly
    b = np.roll(poly, -1, axis=0)
    ab = b - a
    t = np.clip(np.einsum("nkd,kd->nk", xy[:, None, :] - a[None], ab) / np.einsum("kd,kd->k", ab, ab), 0.0, 1.0)
    near = a[None] + t[..., None] * ab[None]
    dist = np.min(np.linalg.norm(xy[:, None, :] - near, axis=2), axis=1)
    inside = PolygonPath(poly).contains_points(xy)
    return np.where(inside, dist, -dist)


def _superellipse_sd(xy: np.ndarray, centre: np.ndarray, half: np.ndarray, q: float) -> np.ndarray:
    """Signed distance (first order) to the superellipse |x/a|^q + |y/b|^q = 1: positive inside."""
    r = np.abs(xy - centre) / half
    r = np.maximum(r, 1e-12)
    f = np.sum(r**q, axis=1) ** (1.0 / q)
    grad = f[:, None] ** (1.0 - q) * r ** (q - 1.0) / half
    return (1.0 - f) / np.maximum(np.linalg.norm(grad, axis=1), 1e-12)


def footprint_sd(xy: np.ndarray, polygon_xy: np.ndarray, fp: Footprint) -> np.ndarray:
    """Signed distance to a chamber's footprint as this variant builds it (shifted, scaled, reshaped)."""
    centre = polygon_xy.mean(axis=0)
    poly = centre + (polygon_xy - centre) * np.asarray(fp.scale) + np.asarray(fp.shift_m)
    if fp.corner is None:
        return _polygon_sd(xy, poly)
    lo, hi = poly.min(axis=0), poly.max(axis=0)
    return _superellipse_sd(xy, 0.5 * (lo + hi), 0.5 * (hi - lo), fp.corner)


def smoothstep(t: np.ndarray) -> np.ndarray:
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def smooth_field(xy: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A smooth random field in [-1, 1] over the points (a few Gaussian bumps of either sign)."""
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    out = np.zeros(len(xy))
    for _ in range(FIELD_BUMPS):
        c = rng.uniform(lo, hi)
        w = rng.uniform(*FIELD_WIDTH_M)
        out += rng.choice([-1.0, 1.0]) * np.exp(-np.sum((xy - c) ** 2, axis=1) / (2 * w * w))
    return out / max(float(np.max(np.abs(out))), 1e-12)


def _row_arc(grid: CoreGrid) -> np.ndarray:
    """(N,) arc length of each node from its row's right end (x low), and (N,) to its left end."""
    x = grid.rest_m.reshape(grid.ny, grid.nx, 3)
    seg = np.linalg.norm(np.diff(x, axis=1), axis=2)
    s = np.concatenate([np.zeros((grid.ny, 1)), np.cumsum(seg, axis=1)], axis=1)
    return s.ravel(), (s[:, -1:] - s).ravel()


def build_fields(grid: CoreGrid, variant: NetVariant, chambers_xy: list[np.ndarray]) -> NetFields:
    """The variant's fields on the grid; ``chambers_xy`` are the rig's footprint polygons in metres."""
    k = len(chambers_xy)
    xy = grid.xy_m
    fps = variant.footprints or tuple(Footprint() for _ in range(k))
    if len(fps) != k:
        raise ValueError(f"variant has {len(fps)} footprints, the rig {k} chambers")
    sd = np.column_stack([footprint_sd(xy, chambers_xy[c], fps[c]) for c in range(k)])
    weight = np.column_stack([smoothstep(0.5 + sd[:, c] / fps[c].edge_m) for c in range(k)])
    area = weight.sum(axis=0)
    overlap_top = np.zeros(len(xy), bool)
    for a in range(k):
        for b in range(a + 1, k):
            both = (weight[:, a] > OVERLAP_WEIGHT) & (weight[:, b] > OVERLAP_WEIGHT)
            if not both.any():
                continue
            top, low = (a, b) if area[a] <= area[b] else (b, a)
            overlap_top |= both
            if variant.stacking == "beside":  # the lower chamber is cut round the upper one
                weight[:, low] *= 1.0 - weight[:, top]

    bonded = np.zeros(grid.n, bool)
    j = np.repeat(np.arange(grid.ny), grid.nx)
    i = np.tile(np.arange(grid.nx), grid.ny)
    bonded |= (i == 0) | (i == grid.nx - 1) | (j == 0) | (j == grid.ny - 1)  # the patch's edge, always
    y = xy[:, 1]
    bottom, top_, right, left = variant.border_band_m
    from_right, from_left = _row_arc(grid)
    bonded |= (y - y.min() < bottom) | (y.max() - y < top_) | (from_right < right) | (from_left < left)
    for sx, sy, r in variant.spots:
        bonded |= np.hypot(xy[:, 0] - sx, xy[:, 1] - sy) <= r
    spacing = float(np.sqrt(np.mean(grid.node_area_m2)))
    for a, b in variant.seams_bonded:
        outside = (sd[:, a] < 0) & (sd[:, b] < 0)
        if not outside.any():
            continue
        gap = -sd[:, a] - sd[:, b]
        g0 = float(gap[outside].min())
        if g0 <= SEAM_MAX_GAP_M:
            bonded |= outside & (gap <= g0 + 1.5 * spacing)

    rng = np.random.default_rng(variant.field_seed)
    thickness = np.exp(variant.thickness_uneven * smooth_field(xy, rng))
    hold = variant.hold_kpa * 1e3 * (1.0 + variant.hold_uneven * smooth_field(xy, rng))
    return NetFields(bonded=bonded, weight=weight, overlap_top=overlap_top, hold_pa=hold, thickness=thickness)
