"""Chamber pressure as gas work: pressure times the volume of the prism between core and skin."""

from __future__ import annotations

import numpy as np

# Slots 0..2: skin nodes a, b, c (variables); 3..5: the same nodes on the core (fixed).
# Signed prism volume by the divergence theorem: top (skin) + bottom (core, reversed) + three side
# quads, each split along both diagonals and averaged so that neighbouring prisms cancel exactly.
_TERMS: list[tuple[float, tuple[int, int, int]]] = [(1.0, (0, 1, 2)), (-1.0, (3, 4, 5))]
for _i, _j in ((0, 1), (1, 2), (2, 0)):
    _I, _J = _i + 3, _j + 3
    for _t in ((_I, _J, _j), (_I, _j, _i), (_I, _J, _i), (_J, _j, _i)):
        _TERMS.append((0.5, _t))


def _skew(v: np.ndarray) -> np.ndarray:
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:  # faster than np.cross on (n, 3)
    out = np.empty_like(u)
    out[:, 0] = u[:, 1] * v[:, 2] - u[:, 2] * v[:, 1]
    out[:, 1] = u[:, 2] * v[:, 0] - u[:, 0] * v[:, 2]
    out[:, 2] = u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]
    return out


def prism_volumes(x: np.ndarray, rest: np.ndarray, tris: np.ndarray, want_hessian: bool = True):
    """Signed volumes (T,) between each core triangle and its skin triangle, with d/dx (T, 9) and d2/dx2."""
    pts = np.concatenate([x[tris], rest[tris]], axis=1)  # (T, 6, 3)
    vol = np.zeros(len(tris))
    grad = np.zeros((len(tris), 3, 3))
    hess = np.zeros((len(tris), 3, 3, 3, 3)) if want_hessian else None
    for w, (p, q, r) in _TERMS:
        P, Q, R = pts[:, p], pts[:, q], pts[:, r]
        c = w / 6.0
        qr = _cross(Q, R)
        vol += c * (P[:, 0] * qr[:, 0] + P[:, 1] * qr[:, 1] + P[:, 2] * qr[:, 2])
        if p < 3:
            grad[:, p] += c * qr
        for slot, (u, v) in ((q, (R, P)), (r, (P, Q))):
            if slot < 3:
                grad[:, slot] += c * _cross(u, v)
        if want_hessian:
            # d2/dP dQ of P.(Q x R) = -skew(R), and cyclically.
            for s1, s2, third in ((p, q, R), (q, r, P), (r, p, Q)):
                if s1 < 3 and s2 < 3:
                    blk = -c * _skew(third)
                    hess[:, s1, :, s2, :] += blk
                    hess[:, s2, :, s1, :] += np.swapaxes(blk, 1, 2)
    if want_hessian:
        hess = hess.reshape(len(tris), 9, 9)
    return vol, grad.reshape(len(tris), 9), hess


def ramp(p_kpa: np.ndarray, threshold_kpa: float, width_kpa: float) -> np.ndarray:
    """C1 ramp max(p - threshold, 0), rounded over +-width/2: the stitched skin's opening pressure."""
    z = np.asarray(p_kpa, dtype=np.float64) - threshold_kpa
    if width_kpa <= 0:
        return np.maximum(z, 0.0)
    h = 0.5 * width_kpa
    return np.where(z <= -h, 0.0, np.where(z >= h, z, (z + h) ** 2 / (2 * width_kpa)))


def smooth_max(a: np.ndarray, b: np.ndarray, width_kpa: float) -> np.ndarray:
    """max(a, b) of non-negative pressures, exact when |a - b| >= w, C1 blend inside.

    The width shrinks to the smaller pressure, so a chamber at zero never adds load.
    """
    w = np.minimum(width_kpa, np.minimum(a, b))
    if np.all(w <= 0):
        return np.maximum(a, b)
    d = a - b
    ws = np.where(w > 0, w, 1.0)
    blend = 0.5 * (a + b) + (d * d + ws**2) / (4 * ws)
    return np.where(np.abs(d) >= w, np.maximum(a, b), blend)


def covering_pressures(p_eff_kpa: np.ndarray, sets: np.ndarray, width_kpa: float) -> np.ndarray:
    """Pressure under each covering set of chambers (S,): the smooth max of the stacked chambers.

    Stacked bladders: where the lower chamber is at the higher pressure it squeezes the upper one
    flat against the skin, so the skin sees whichever pressure is higher.
    """
    out = np.zeros(len(sets))
    for s, members in enumerate(sets):
        vals = p_eff_kpa[members]
        if len(vals):
            acc = vals[0]
            for v in vals[1:]:
                acc = smooth_max(acc, v, width_kpa)
            out[s] = acc
    return out
