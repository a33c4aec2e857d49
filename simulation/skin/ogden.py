"""Incompressible one-term Ogden membrane on linear triangles: energy, gradient and Hessian."""

from __future__ import annotations

import numpy as np

# F = Ds @ G with Ds = [x_b - x_a, x_c - x_a]; B maps the 9 nodal dofs to the 6 entries of F (row-major 3x2).


def reference_frames(rest: np.ndarray, tris: np.ndarray, pre_stretch: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-triangle G (2x2, includes the pre-stretch) and stress-free area (m^2).

    The pre-stretch is uniaxial and circumferential (horizontal, around the torso): stretch l along
    the section, l^-1/2 across it, so the vertical stress at rest is zero. The skin then hugs the
    horizontally convex core with a contact pressure (tension x curvature) without bridging the
    vertically concave waist, as a sleeve pulled over the core would.
    """
    xa, xb, xc = (rest[tris[:, k]] for k in range(3))
    e1 = xb - xa
    n = np.cross(e1, xc - xa)
    area = 0.5 * np.linalg.norm(n, axis=1)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    e2 = np.cross(n, e1)
    dm = np.empty((len(tris), 2, 2))
    for j, d in enumerate((xb - xa, xc - xa)):
        dm[:, 0, j] = np.einsum("ij,ij->i", d, e1)
        dm[:, 1, j] = np.einsum("ij,ij->i", d, e2)
    circ = np.cross(np.array([0.0, 1.0, 0.0]), n)
    circ /= np.maximum(np.linalg.norm(circ, axis=1, keepdims=True), 1e-12)
    c_loc = np.stack([np.einsum("ij,ij->i", circ, e1), np.einsum("ij,ij->i", circ, e2)], axis=-1)
    c_loc /= np.linalg.norm(c_loc, axis=1, keepdims=True)
    v_loc = np.stack([-c_loc[:, 1], c_loc[:, 0]], axis=-1)
    u = pre_stretch * c_loc[:, :, None] * c_loc[:, None, :] + pre_stretch**-0.5 * v_loc[:, :, None] * v_loc[:, None, :]
    g = np.matmul(np.linalg.inv(dm), u)
    return g, area / pre_stretch**0.5


def dof_map(g: np.ndarray) -> np.ndarray:
    """(T, 6, 9) matrix with vec(F) = B @ [x_a, x_b, x_c]."""
    t = len(g)
    # dF[i, j] = sum_k dDs[i, k] G[k, j]; dDs[:, 0] = db - da, dDs[:, 1] = dc - da.
    w = np.empty((t, 3, 2))  # weight of node a, b, c on column j of F
    w[:, 1, :] = g[:, 0, :]
    w[:, 2, :] = g[:, 1, :]
    w[:, 0, :] = -(g[:, 0, :] + g[:, 1, :])
    b = np.zeros((t, 6, 9))
    for i in range(3):
        for j in range(2):
            for node in range(3):
                b[:, 2 * i + j, 3 * node + i] = w[:, node, j]
    return b


def _principal(c11, c22, c12):
    """Eigenvalues e1 >= e2 and unit eigenvector of e1 of symmetric 2x2 matrices."""
    mean = 0.5 * (c11 + c22)
    rad = np.sqrt(0.25 * (c11 - c22) ** 2 + c12**2)
    e1, e2 = mean + rad, mean - rad
    # Eigenvector of e1: choose the better-conditioned of two formulas.
    va = np.stack([c12, e1 - c11], axis=-1)
    vb = np.stack([e1 - c22, c12], axis=-1)
    use_b = np.abs(e1 - c22) > np.abs(e1 - c11)
    v = np.where(use_b[:, None], vb, va)
    nv = np.linalg.norm(v, axis=1)
    iso = nv < 1e-300
    v[iso] = [1.0, 0.0]
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return e1, e2, v


def ogden_membrane(
    x: np.ndarray,
    tris: np.ndarray,
    b: np.ndarray,
    vol0: np.ndarray,
    mu_pa: float,
    alpha: float,
    want_hessian: bool = True,
):
    """Elastic energy (J), per-element gradients (T, 9) and Hessians (T, 9, 9).

    vol0 is the stress-free volume of each element (area * thickness). The energy per unit volume is
    W = 2 mu / alpha^2 (l1^a + l2^a + l3^a - 3) with l3 = 1 / (l1 l2) (plane stress, incompressible).
    """
    xe = x[tris].reshape(len(tris), 9, 1)
    f = np.matmul(b, xe).reshape(-1, 3, 2)
    c = np.matmul(np.swapaxes(f, 1, 2), f)
    e1, e2, v1 = _principal(c[:, 0, 0], c[:, 1, 1], c[:, 0, 1])
    e1 = np.maximum(e1, 1e-12)
    e2 = np.maximum(e2, 1e-12)
    a = 0.5 * alpha
    k = 2.0 * mu_pa / alpha**2
    p1, p2 = e1**a, e2**a
    p3 = (e1 * e2) ** (-a)
    energy_density = k * (p1 + p2 + p3 - 3.0)
    energy = float(np.dot(vol0, energy_density))
    w1 = k * a * (p1 - p3) / e1
    w2 = k * a * (p2 - p3) / e2
    # S = 2 (w1 n1 n1^T + w2 n2 n2^T), n2 = perp(n1)
    n1 = v1
    n2 = np.stack([-v1[:, 1], v1[:, 0]], axis=-1)
    m1 = n1[:, :, None] * n1[:, None, :]
    m2 = n2[:, :, None] * n2[:, None, :]
    s = 2.0 * (w1[:, None, None] * m1 + w2[:, None, None] * m2)
    pk = np.matmul(f, s) * vol0[:, None, None]  # dE/dF (3x2)
    grad = np.matmul(pk.reshape(-1, 1, 6), b)[:, 0, :]
    if not want_hessian:
        return energy, grad, None
    w11 = k * (a * (a - 1) * p1 + a * (a + 1) * p3) / e1**2
    w22 = k * (a * (a - 1) * p2 + a * (a + 1) * p3) / e2**2
    w12 = k * a * a * p3 / (e1 * e2)
    gap = e1 - e2
    close = gap <= 1e-6 * (e1 + e2)
    q = np.where(close, w11 - w12, (w1 - w2) / np.where(close, 1.0, gap))
    # d2E/dF2 [dF, dF'] = vol0 * (tr(dF S dF'^T) + 1/2 dC : dS(dC')); built on the 6 unit directions.
    eye6 = np.eye(6).reshape(6, 3, 2)
    # dC for each unit dF, directly in the eigenbasis: R^T (dF^T F + F^T dF) R with R = [n1 n2].
    r = np.stack([n1, n2], axis=-1)  # (T, 2, 2)
    fr = np.matmul(f, r)  # (T, 3, 2)
    er = np.matmul(eye6[None], r[:, None])  # (T, 6, 3, 2): dF R
    cl = np.matmul(np.swapaxes(er, 2, 3), fr[:, None])
    cl = cl + np.swapaxes(cl, 2, 3)
    ds11 = 2 * (w11[:, None] * cl[:, :, 0, 0] + w12[:, None] * cl[:, :, 1, 1])
    ds22 = 2 * (w12[:, None] * cl[:, :, 0, 0] + w22[:, None] * cl[:, :, 1, 1])
    ds12 = 2 * q[:, None] * cl[:, :, 0, 1]
    # Material part: 1/2 dC_m : dS_n, evaluated in the eigenbasis.
    hmat = 0.5 * (
        cl[:, :, 0, 0, None] * ds11[:, None, :]
        + cl[:, :, 1, 1, None] * ds22[:, None, :]
        + 2 * cl[:, :, 0, 1, None] * ds12[:, None, :]
    )
    # Geometric part: tr(dF_m S dF_n^T) = delta_ik S_jl for dF_m = e_i e_j^T, dF_n = e_k e_l^T.
    hgeo = np.zeros((len(s), 3, 2, 3, 2))
    for i in range(3):
        hgeo[:, i, :, i, :] = s
    hf = (hmat + hgeo.reshape(-1, 6, 6)) * vol0[:, None, None]
    hess = np.matmul(np.swapaxes(b, 1, 2), np.matmul(hf, b))
    return energy, grad, hess


def principal_stretches(x: np.ndarray, tris: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """In-plane principal stretches (l1 >= l2) of each element, including the pre-stretch."""
    xe = x[tris].reshape(len(tris), 9)
    f = np.einsum("tij,tj->ti", b, xe).reshape(-1, 3, 2)
    c = np.einsum("tki,tkj->tij", f, f)
    e1, e2, _ = _principal(c[:, 0, 0], c[:, 1, 1], c[:, 0, 1])
    return np.sqrt(np.maximum(e1, 0)), np.sqrt(np.maximum(e2, 0))


def project_psd(hess: np.ndarray, floor: float = 0.0) -> np.ndarray:
    """Clamp each element Hessian's negative eigenvalues to floor (a convex, safe fallback)."""
    w, v = np.linalg.eigh(hess)
    w = np.maximum(w, floor)
    return np.einsum("tij,tj,tkj->tik", v, w, v)
