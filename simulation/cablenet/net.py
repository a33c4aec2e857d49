"""A pre-tensioned cable net over the rigid core, each node lifting along the core's normal.

Total potential of the normal lifts w (m) of the free grid nodes, minimised by Newton's method:

    Π(w) = Σ_f k_f A_f Ψ(L_f(w)/L0_f − 1) + ½ wᵀ K_b w − Σ_i (p_i − h_i) A_i w_i + ½ Σ_i c A_i min(w_i, 0)²

- fibres f join grid neighbours (along the rows, up the columns and both diagonals); L_f is the 3-D
  distance between the lifted nodes X + w n, L0_f the rest length shortened by the pre-stretch (the net
  is pulled round the torso). Ψ is a tension-mostly fibre law: Ψ'(e) = e + β e² (β > 0, stiffening) or
  e / (1 − β e) (β < 0, softening) in tension, a small slack stiffness in compression (a thin skin wrinkles).
- K_b: bending, a discrete Laplacian squared on the grid (D = E·t·t²/12 with the variant's scale).
- p_i: the chambers' pressure as a dead load along the core normal, each node feeling its chambers
  through their footprint weights; h_i the stitches' hold-down. Over a convex core the pre-tension
  holds the net down too (tension × curvature), so where the skin lifts depends on the place.
- contact: a penalty on lifts below the core; bonded nodes are fixed at w = 0.

It is not ``simulation.skin``: another discretisation (a structured grid, one unknown per node),
another formulation (a fibre network with dead normal loads, not a finite-element membrane with gas
work) and another material law. It answers the same calls as ``SkinModel`` (``solve``, ``reset``,
``rest_nodes_m``, ``triangles``, ``core_mesh``) and returns the same ``SkinState``.
"""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from simulation.skin import SkinSolveError, SkinState

from .fields import NetFields
from .grid import CoreGrid
from .variant import NetVariant

SLACK_STIFFNESS = 0.02  # compression stiffness of a fibre relative to tension
DIAGONAL_SHARE = 0.5  # area share of each diagonal fibre family
POISSON = 0.45
YOUNG_PA = 200e3  # silicone's modulus: turns the net's E·t into a wall thickness for its bending stiffness
VALVE_REF_KPA = 10.0  # the valve curve is a power law about this pressure
VALVE_SMOOTH_KPA = 0.5  # width of the rounded dead band
MAX_STEP_M = 0.01  # Newton step cap per node
STEP_ATOL_M = 1e-9
ARMIJO = 1e-4
LINE_SEARCH_HALVINGS = 40
REGULARISATION = 1e-9  # relative diagonal shift that keeps the tangent factorisable


def _smooth_ramp(z: np.ndarray, width: float) -> np.ndarray:
    h = 0.5 * width
    return np.where(z <= -h, 0.0, np.where(z >= h, z, (z + h) ** 2 / (2 * width)))


class CableNetSkin:
    """The cable-net plant of one rig and variant (same interface as ``simulation.skin.SkinModel``)."""

    def __init__(self, grid: CoreGrid, fields: NetFields, variant: NetVariant, *, contact_kpa_per_mm: float = 300.0,
                 newton_max_iter: int = 60, residual_rtol: float = 1e-7) -> None:
        self.grid, self.fields, self.variant = grid, fields, variant
        self.k = fields.weight.shape[1]
        self.newton_max_iter = newton_max_iter
        self.residual_rtol = residual_rtol
        self._c = contact_kpa_per_mm * 1e6
        x, n = grid.rest_m, grid.normals
        self._x, self._n, self._area = x, n, grid.node_area_m2
        nx, ny = grid.nx, grid.ny
        idx = np.arange(grid.n).reshape(ny, nx)
        pairs = {"around": (idx[:, :-1], idx[:, 1:]), "up": (idx[:-1, :], idx[1:, :]),
                 "diag": (idx[:-1, :-1], idx[1:, 1:]), "anti": (idx[:-1, 1:], idx[1:, :-1])}
        lam_d = float(np.sqrt(0.5 * (variant.prestretch_around**2 + variant.prestretch_up**2)))
        stretch = {"around": variant.prestretch_around, "up": variant.prestretch_up, "diag": lam_d, "anti": lam_d}
        share = {"around": 1.0, "up": 1.0, "diag": DIAGONAL_SHARE, "anti": DIAGONAL_SHARE}
        a, b, lam, w = [], [], [], []
        for name, (pa, pb) in pairs.items():
            a.append(pa.ravel())
            b.append(pb.ravel())
            lam.append(np.full(pa.size, stretch[name]))
            w.append(np.full(pa.size, share[name]))
        self._ea, self._eb = np.concatenate(a), np.concatenate(b)
        lam, w = np.concatenate(lam), np.concatenate(w)
        self._L0 = np.linalg.norm(x[self._eb] - x[self._ea], axis=1) / lam
        thick = 0.5 * (fields.thickness[self._ea] + fields.thickness[self._eb])
        self._kA = variant.stiffness_n_per_m * thick * w * 0.5 * (self._area[self._ea] + self._area[self._eb])

        free = np.flatnonzero(~fields.bonded)
        self._free = free
        self._to_free = np.full(grid.n, -1)
        self._to_free[free] = np.arange(len(free))
        self._nf = len(free)
        fa, fb = self._to_free[self._ea], self._to_free[self._eb]
        rows = np.stack([fa, fa, fb, fb], axis=1)
        cols = np.stack([fa, fb, fa, fb], axis=1)
        self._hmask = (rows >= 0) & (cols >= 0)
        self._hrows, self._hcols = rows[self._hmask], cols[self._hmask]
        self._kb = self._bending_matrix(variant)[free][:, free].tocsc()
        self._last_w: np.ndarray | None = None
        self.stats = {"newton_steps": 0, "solves": 0}

    # ----- the SkinModel interface ------------------------------------------------------------------
    @property
    def rest_nodes_m(self) -> np.ndarray:
        return self._x

    @property
    def triangles(self) -> np.ndarray:
        return self.grid.triangles

    @property
    def rest_normals(self) -> np.ndarray:
        return self._n

    @property
    def n_nodes(self) -> int:
        return self.grid.n

    def core_mesh(self) -> tuple[np.ndarray, np.ndarray]:
        return self.grid.core_vertices_m, self.grid.core_triangles

    def reset(self) -> None:
        """Forget the warm-start state."""
        self._last_w = None

    # ----- loads ------------------------------------------------------------------------------------
    def chamber_pressures_kpa(self, pressure_kpa) -> np.ndarray:
        """(k,) pressure inside each chamber's bladder: its channel's pressure through its valve curve."""
        p = np.asarray(pressure_kpa, dtype=np.float64)
        if p.shape != (self.k,):
            raise ValueError(f"pressure_kpa must have shape ({self.k},), got {p.shape}")
        if not np.all(np.isfinite(p)):
            raise ValueError("pressure_kpa must be finite")
        v = self.variant
        p = p[v.wiring_for(self.k)]
        s = _smooth_ramp(p - v.per_chamber(v.valve_deadband_kpa, self.k, 0.0), VALVE_SMOOTH_KPA)
        return v.per_chamber(v.valve_gain, self.k, 1.0) * VALVE_REF_KPA * (s / VALVE_REF_KPA) ** v.per_chamber(
            v.valve_exponent, self.k, 1.0)

    def node_pressures_pa(self, pressure_kpa) -> np.ndarray:
        """(N,) pressure each node feels: its chambers by footprint weight, combined by the stacking rule."""
        pc = self.chamber_pressures_kpa(pressure_kpa) * 1e3
        contrib = self.fields.weight * pc[None, :]
        if self.variant.stacking == "stacked":  # the bladder on top is squeezed flat: a smooth max
            q = self.variant.stack_norm
            peak = np.max(contrib, axis=1, keepdims=True)
            safe = np.where(peak > 0, peak, 1.0)
            smax = safe[:, 0] * np.sum((contrib / safe) ** q, axis=1) ** (1.0 / q)
            return np.where(self.fields.overlap_top, np.where(peak[:, 0] > 0, smax, 0.0), contrib.sum(axis=1))
        return contrib.sum(axis=1)

    # ----- energy -----------------------------------------------------------------------------------
    def _bending_matrix(self, variant: NetVariant) -> sp.csr_matrix:
        """K_b = D Lᵀ diag(A) L with L the grid's second differences along rows and columns."""
        g = self.grid
        x = self._x.reshape(g.ny, g.nx, 3)
        idx = np.arange(g.n).reshape(g.ny, g.nx)
        rows, cols, vals = [], [], []
        for axis in (0, 1):
            lo = [slice(None)] * 2
            mid = [slice(None)] * 2
            hi = [slice(None)] * 2
            lo[axis], mid[axis], hi[axis] = slice(0, -2), slice(1, -1), slice(2, None)
            h1 = np.linalg.norm(x[tuple(mid)] - x[tuple(lo)], axis=-1)
            h2 = np.linalg.norm(x[tuple(hi)] - x[tuple(mid)], axis=-1)
            c = 2.0 / (h1 + h2)
            r = idx[tuple(mid)].ravel() + axis * g.n  # one row per node and direction
            for part, wgt in ((lo, c / h1), (mid, -c * (1 / h1 + 1 / h2)), (hi, c / h2)):
                rows.append(r)
                cols.append(idx[tuple(part)].ravel())
                vals.append(wgt.ravel())
        lap = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(2 * g.n, g.n))
        t = variant.stiffness_n_per_m / YOUNG_PA
        d = variant.bending_scale * variant.stiffness_n_per_m * t**2 / (12 * (1 - POISSON**2))
        area = np.concatenate([self._area, self._area]) * np.concatenate([self.fields.thickness**3] * 2)
        return (lap.T @ sp.diags(d * area) @ lap).tocsr()

    def _fibres(self, w: np.ndarray, want: int):
        x = self._x + w[:, None] * self._n
        d = x[self._eb] - x[self._ea]
        L = np.linalg.norm(d, axis=1)
        e = L / self._L0 - 1.0
        beta = self.variant.stiffening
        t = e > 0
        et = np.where(t, e, 0.0)
        ec = np.where(t, 0.0, e)
        if beta >= 0:
            psi = et**2 / 2 + beta * et**3 / 3
            dpsi = et + beta * et**2
            d2psi = np.where(t, 1.0 + 2 * beta * et, SLACK_STIFFNESS)
        else:
            a = -beta
            psi = et / a - np.log1p(a * et) / a**2
            dpsi = et / (1 + a * et)
            d2psi = np.where(t, 1.0 / (1 + a * et) ** 2, SLACK_STIFFNESS)
        psi = psi + SLACK_STIFFNESS * ec**2 / 2
        dpsi = dpsi + SLACK_STIFFNESS * ec
        energy = float(np.dot(self._kA, psi))
        if want == 0:
            return energy, None, None
        dhat = d / L[:, None]
        ga = -np.einsum("ij,ij->i", dhat, self._n[self._ea])  # dL/dw_a
        gb = np.einsum("ij,ij->i", dhat, self._n[self._eb])
        coef = self._kA * dpsi / self._L0
        grad = np.bincount(self._ea, coef * ga, minlength=self.grid.n) + np.bincount(self._eb, coef * gb,
                                                                                        minlength=self.grid.n)
        if want == 1:
            return energy, grad, None
        mat = self._kA * d2psi / self._L0**2
        geo = np.where(dpsi > 0, coef, 0.0) / L  # compressed fibres: the geometric term is left out (PSD)
        nab = -np.einsum("ij,ij->i", self._n[self._ea], self._n[self._eb])
        h_aa = mat * ga * ga + geo * (1 - ga * ga)
        h_bb = mat * gb * gb + geo * (1 - gb * gb)
        h_ab = mat * ga * gb + geo * (nab - ga * gb)
        blocks = np.stack([h_aa, h_ab, h_ab, h_bb], axis=1)
        return energy, grad, blocks

    def energy(self, w_free: np.ndarray, load: np.ndarray, want: int = 2):
        """Π at these free lifts; want >= 1 adds the gradient, want >= 2 the sparse tangent (free dofs)."""
        w = np.zeros(self.grid.n)
        w[self._free] = w_free
        e_f, g_f, blocks = self._fibres(w, want)
        kbw = self._kb @ w_free
        pen = np.minimum(w_free, 0.0)
        ca = self._c * self._area[self._free]
        energy = e_f + 0.5 * float(w_free @ kbw) - float(load @ w_free) + 0.5 * float(np.dot(ca, pen * pen))
        if want == 0:
            return energy
        grad = g_f[self._free] + kbw - load + ca * pen
        if want == 1:
            return energy, grad
        h = sp.coo_matrix((blocks[self._hmask], (self._hrows, self._hcols)), shape=(self._nf, self._nf)).tocsc()
        h = h + self._kb + sp.diags(ca * (w_free <= 0.0))
        return energy, grad, h

    # ----- solve ------------------------------------------------------------------------------------
    def solve(self, pressure_kpa, warm: bool = True) -> SkinState:
        """Equilibrium at these channel pressures (kPa), from the last solution if warm, else from rest."""
        t0 = time.perf_counter()
        p = np.asarray(pressure_kpa, dtype=np.float64)
        p_node = self.node_pressures_pa(p)
        load = ((p_node - self.fields.hold_pa) * self._area)[self._free]
        w0 = self._last_w if (warm and self._last_w is not None) else np.zeros(self._nf)
        fscale = max(float(np.max(p_node, initial=0.0)), 1e3) * float(np.mean(self._area))
        w_free, iters, res = self._newton(w0, load, fscale)
        self._last_w = w_free
        self.stats["solves"] += 1
        w = np.zeros(self.grid.n)
        w[self._free] = w_free
        nodes = self._x + w[:, None] * self._n
        return SkinState(pressure_kpa=p.copy(), nodes_m=nodes, triangles=self.grid.triangles,
                         displacement_m=np.abs(w), normal_displacement_m=w, iterations=iters, converged=True,
                         residual=res, solve_time_s=time.perf_counter() - t0)

    def _solve_tangent(self, h: sp.spmatrix, rhs: np.ndarray) -> np.ndarray:
        """The tangent is symmetric positive definite (every term is convex or made so): LU without pivoting.

        Not a banded LAPACK Cholesky, although the grid keeps the tangent within two rows of the diagonal:
        OpenBLAS's threads made that 100× slower on a loaded 2-core machine.
        """
        shift = REGULARISATION * max(float(h.diagonal().max()), 1e-12)
        a = (h + sp.diags(np.full(self._nf, shift))).tocsc()
        return splu(a, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True}).solve(rhs)

    def _newton(self, w: np.ndarray, load: np.ndarray, fscale: float) -> tuple[np.ndarray, int, float]:
        w = w.copy()
        res = np.inf
        for it in range(1, self.newton_max_iter + 1):
            e, g, h = self.energy(w, load, 2)
            res = float(np.max(np.abs(g), initial=0.0)) / fscale
            if res <= self.residual_rtol:
                return w, it - 1, res
            try:
                d = self._solve_tangent(h, -g)
            except RuntimeError as exc:
                raise SkinSolveError(f"cable net tangent is singular at iteration {it}: {exc}") from None
            self.stats["newton_steps"] += 1
            step = float(np.max(np.abs(d), initial=0.0))
            alpha = min(1.0, MAX_STEP_M / step) if step > 0 else 1.0
            slope = float(d @ g)
            for _ in range(LINE_SEARCH_HALVINGS):
                wt = w + alpha * d
                if self.energy(wt, load, 0) <= e + ARMIJO * alpha * slope + 1e-14 * max(abs(e), 1e-9):
                    break
                alpha *= 0.5
            else:
                raise SkinSolveError(f"cable net line search failed at iteration {it} (residual {res:.3g})")
            w = wt
            if alpha * step < STEP_ATOL_M:
                _, g2 = self.energy(w, load, 1)
                res = float(np.max(np.abs(g2), initial=0.0)) / fscale
                if res <= 1e3 * self.residual_rtol:
                    return w, it, res
        raise SkinSolveError(f"cable net did not converge in {self.newton_max_iter} iterations (residual {res:.3g})")
