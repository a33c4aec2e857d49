"""A learned correction on top of the rig's physics: what the skin model still gets wrong, as a function of the pressures.

The physics (``SkinPredictor``, calibrated or not) predicts the samples p(a). On a rig built differently
from its model no choice of the model's parameters removes the error: the residual e(a) = measured − p(a)
is a displacement field that moves with the pressures. ``Correction`` learns it from measured actuations,
with u = (a − lo) / (hi − lo) ∈ [0, 1]^k the pressures normalised to the rig's box, as the sum of

- a **response map** (kinds ``response``, ``response+gp``; the default, docs/optimizer.md says why): per
  sample coordinate c an affine function of the physics' own prediction of that coordinate and of the
  pressures, δ_c = α_c + β_c (p_c(a) − p̄_c) + γ_cᵀ(u − ½), by ridge regression with one λ for all
  coordinates chosen by leave-one-out. The physics carries the shape of the response (where a chamber
  lifts the skin, its opening, the coupling); the data rescale and shift it where the rig differs;
- **Gaussian processes** over u (kinds ``gp``, ``gp-pca``, ``response+gp`` on what the map leaves):
  δ = Σ_j t_j(u) κ_j(u)ᵀ W_j, W_j = (K_j + g_j I)⁻¹ Y_j B_j, a squared-exponential kernel shared by all
  coordinates (``gp``, kernel ridge) or one per principal component of the residuals (``gp-pca``), the
  length ℓ (at most the box's side) and noise ratio g by the marginal likelihood; t_j the trust (below);
- ``affine`` (a Bayesian linear map of u) and ``constant`` (the mean residual), the baselines.

Never an extrapolation: a GP's prior mean is zero and its mean is weighed by its trust
t = κᵀ(K + gI)⁻¹κ ∈ [0, 1] (the share of the prior variance the data explain), so away from the measured
pressures it fades to the physics while ``std_mm`` grows to the residual's spread, and the GP sum is bounded
softly per coordinate (b·tanh(δ/b), b 1.5× the largest residual the data showed there) where a kernel
regression could overshoot between the data; the response map is affine in the physics' own (bounded)
prediction, its ridge λ chosen by leave-one-out, and its stated uncertainty grows away from the data.
``CorrectedPredictor`` wraps a physics predictor with it (``predict``, ``jacobian`` as ``SkinPredictor``;
the correction costs microseconds, its derivative is analytic given the physics' own). Pure numpy.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from shared.errors import MannequinError
from shared.units import MM_PER_M

KINDS = ("response", "response+gp", "gp", "gp-pca", "affine", "constant")
DEFAULT_KIND = "response"
RIDGE_GRID = np.geomspace(1e-4, 1e4, 33)  # λ of the response map (its variables are mm and box units)
# hyperparameter grids: ℓ in units of the pressure box's side, g = noise variance / signal variance. ℓ stays
# within the box's side, so that across the box a correction learned in one corner fades (the marginal
# likelihood picked 1.0-1.2 on a cable-net variant from 5 shots: the cap costs nothing there)
LENGTH_GRID = np.geomspace(0.15, 1.0, 12)
NOISE_GRID = np.geomspace(1e-4, 3.0, 16)
PCA_ENERGY = 0.995  # gp-pca keeps the components that hold this share of the residuals' energy ...
PCA_MAX_RANK = 8  # ... at most this many
JITTER = 1e-9
BOUND_FACTOR = 1.5  # a GP's δ never exceeds this times the largest residual seen at a coordinate (soft, tanh);
# not the response map's: held out over the whole range (the design covers 20-95 %), a bound of 1.5× (2.5×)
# the residuals seen raised its error on a cable-net variant from 5 shots from 1.39 to 1.70 (1.44) mm
BOUND_FLOOR_MM = 0.1  # ... nor less than this, so a coordinate the data left near zero can still move a little
GATED = ("rbf",)  # kernels whose mean is multiplied by the trust 1 − (posterior variance / prior variance)
FORMAT = 1  # of the .npz a correction is kept in


class CorrectionError(MannequinError):
    """A correction that cannot be learned from the data given, or a file that does not hold one."""


def _kernel(kind: str, u: np.ndarray, v: np.ndarray, length: float) -> np.ndarray:
    """κ(u_i, v_j) (len(u), len(v)) on normalised pressures."""
    if kind == "rbf":
        d2 = np.sum((u[:, None, :] - v[None, :, :]) ** 2, axis=2)
        return np.exp(-0.5 * d2 / length ** 2)
    if kind == "affine":
        return 1.0 + (u - 0.5) @ (v - 0.5).T / length ** 2
    if kind == "constant":
        return np.ones((len(u), len(v)))
    raise ValueError(f"unknown kernel {kind!r}")


def _kernel_grad(kind: str, u: np.ndarray, v: np.ndarray, length: float) -> np.ndarray:
    """∂κ(u, v_j)/∂u (len(v), k) at one point u (k,)."""
    if kind == "rbf":
        diff = u[None, :] - v
        return -np.exp(-0.5 * np.sum(diff ** 2, axis=1) / length ** 2)[:, None] * diff / length ** 2
    if kind == "affine":
        return (v - 0.5) / length ** 2
    return np.zeros_like(v)


def _select(kind: str, u: np.ndarray, y: np.ndarray, weights: np.ndarray) -> tuple[float, float, float]:
    """(ℓ, g, s²) maximising the marginal likelihood of the outputs y (N, m), each column an independent draw
    of one GP with kernel s²(κ + gI), weighted by ``weights`` (m,); a grid search (few points, few parameters)."""
    n = len(u)
    m_eff = float(weights.sum())
    lengths = LENGTH_GRID if kind in ("rbf", "affine") else np.array([1.0])
    best = (np.inf, 1.0, 1.0, 1.0)
    yw = y * np.sqrt(weights)[None, :]
    gram = yw @ yw.T  # (N, N): Σ_c w_c y_c y_cᵀ
    for length in lengths:
        r = _kernel(kind, u, u, length)
        for g in NOISE_GRID:
            try:
                c = np.linalg.cholesky(r + (g + JITTER) * np.eye(n))
            except np.linalg.LinAlgError:
                continue
            ci = np.linalg.inv(c)
            quad = float(np.sum((ci @ gram) * ci))  # tr((K+gI)⁻¹ Σ w y yᵀ)
            s2 = quad / (n * m_eff)
            if not s2 > 0:
                continue
            logdet = 2.0 * float(np.sum(np.log(np.diag(c))))
            nll = 0.5 * m_eff * (n * np.log(s2) + logdet)
            if nll < best[0]:
                best = (nll, float(length), float(g), s2)
    if not np.isfinite(best[0]):
        raise CorrectionError("no kernel hyperparameters fit the residuals (are they all zero or not finite?)")
    return best[1], best[2], best[3]


@dataclass(frozen=True)
class Correction:
    """δ(a) (n, 3) mm learned from residuals at measured pressures; see the module docstring for the model.

    The response map (``resp_coef`` (3n, 2 + k): α, β, γ per coordinate, about ``resp_pbar_mm``; ``resp_cov``
    (3n, 2 + k, 2 + k) its coefficients' posterior covariance in units of ``resp_var`` (3n,) mm², the
    leave-one-out residual variance; all empty when the kind has none). GP component j: kernel
    ``kernels[j]``, length ``lengths[j]``, weights ``weights[j]`` (N, 3n) mm, the inverse ``kinv[j]`` of its
    (κ + gI) and the prior variance ``out_var[j]`` (3n,) mm² of every coordinate it explains. ``bound_mm``
    (3n,) the GP sum's soft bound; ``meta`` what it was learned from (JSON-able).
    """

    kind: str
    lo_kpa: np.ndarray
    hi_kpa: np.ndarray
    a_kpa: np.ndarray
    resp_coef: np.ndarray
    resp_pbar_mm: np.ndarray
    resp_cov: np.ndarray
    resp_var: np.ndarray
    kernels: tuple[str, ...]
    lengths: np.ndarray
    noise: np.ndarray
    weights: np.ndarray
    kinv: np.ndarray
    out_var: np.ndarray
    bound_mm: np.ndarray
    meta: dict = field(default_factory=dict)

    ARRAYS = ("lo_kpa", "hi_kpa", "a_kpa", "resp_coef", "resp_pbar_mm", "resp_cov", "resp_var", "lengths", "noise",
              "weights", "kinv", "out_var", "bound_mm")

    @property
    def n_data(self) -> int:
        return len(self.a_kpa)

    @property
    def n_samples(self) -> int:
        return self.bound_mm.size // 3

    @property
    def uses_physics(self) -> bool:
        """Whether δ depends on the physics' prediction (the response map): then pass it to ``mean_mm``."""
        return self.resp_coef.size > 0

    def _u(self, a_kpa) -> np.ndarray:
        a = np.asarray(a_kpa, np.float64)
        if a.shape != self.lo_kpa.shape:
            raise CorrectionError(f"{a.size} pressures, the correction was learned on {self.lo_kpa.size} chambers")
        return (a - self.lo_kpa) / (self.hi_kpa - self.lo_kpa)

    def _train_u(self) -> np.ndarray:
        return (self.a_kpa - self.lo_kpa) / (self.hi_kpa - self.lo_kpa)

    def _features(self, u, physics_m) -> np.ndarray:
        """(3n, 2 + k) the response map's regressors at one point."""
        if physics_m is None:
            raise CorrectionError("this correction maps the physics' prediction: pass it (physics_m)")
        p = np.asarray(physics_m, np.float64).ravel() * MM_PER_M
        if p.size != self.bound_mm.size:
            raise CorrectionError(f"physics prediction of {p.size // 3} samples, the correction has {self.n_samples}")
        m = p.size
        return np.hstack((np.ones((m, 1)), (p - self.resp_pbar_mm)[:, None], np.tile(u - 0.5, (m, 1))))

    def _raw(self, a_kpa, physics_m, dphysics=None, grad: bool = False):
        """(response map (3n,), GP sum before its soft bound (3n,), their derivatives (3n, k) in u or None);
        ``dphysics`` (n, 3, k) m/kPa."""
        u, ut = self._u(a_kpa), self._train_u()
        m = self.bound_mm.size
        resp, gp = np.zeros(m), np.zeros(m)
        d_resp = np.zeros((m, len(u))) if grad else None
        d_gp = np.zeros((m, len(u))) if grad else None
        if self.uses_physics:
            resp += np.einsum("cp,cp->c", self._features(u, physics_m), self.resp_coef)
            if grad:
                d_resp += self.resp_coef[:, 2:]
                if dphysics is not None:  # β · ∂p/∂u
                    dp_u = np.asarray(dphysics, np.float64).reshape(m, -1) * MM_PER_M * (self.hi_kpa - self.lo_kpa)
                    d_resp += self.resp_coef[:, 1:2] * dp_u
        for j, kern in enumerate(self.kernels):
            length = float(self.lengths[j])
            kv = _kernel(kern, u[None, :], ut, length)[0]
            mean = kv @ self.weights[j]
            trust = float(kv @ self.kinv[j] @ kv) if kern in GATED else 1.0
            gp += trust * mean
            if grad:
                dk = _kernel_grad(kern, u, ut, length)  # (N, k)
                d_gp += trust * (self.weights[j].T @ dk)
                if kern in GATED:
                    d_gp += np.outer(mean, 2.0 * (self.kinv[j] @ kv) @ dk)
        return resp, gp, d_resp, d_gp

    def mean_mm(self, a_kpa, physics_m=None) -> np.ndarray:
        """δ(a) (n, 3) mm; ``physics_m`` (n, 3) the physics' samples at a (needed when ``uses_physics``)."""
        resp, gp, _, _ = self._raw(a_kpa, physics_m)
        return (resp + self.bound_mm * np.tanh(gp / self.bound_mm)).reshape(-1, 3)

    def grad_mm(self, a_kpa, physics_m=None, dphysics=None) -> np.ndarray:
        """∂δ/∂a (n, 3, k) mm/kPa, analytic given the physics' ∂p/∂a ``dphysics`` (n, 3, k) m/kPa (the response
        map's share through the physics is left out without it)."""
        _, gp, d_resp, d_gp = self._raw(a_kpa, physics_m, dphysics, grad=True)
        jac = (d_resp + d_gp / np.cosh(gp / self.bound_mm)[:, None] ** 2) / (self.hi_kpa - self.lo_kpa)[None, :]
        return jac.reshape(-1, 3, self.lo_kpa.size)

    def std_mm(self, a_kpa, physics_m=None) -> np.ndarray:
        """(n,) mm: the posterior standard deviation of δ at each sample (its three coordinates together): small
        near the data, the residual's prior spread far from it (a GP's), growing with the distance from the data
        in the physics' prediction (the response map's)."""
        u, ut = self._u(a_kpa), self._train_u()
        var = np.zeros(self.bound_mm.size)
        if self.uses_physics:
            x = self._features(u, physics_m)
            var += self.resp_var * np.einsum("cp,cpq,cq->c", x, self.resp_cov, x)
        for j, kern in enumerate(self.kernels):
            kv = _kernel(kern, u[None, :], ut, float(self.lengths[j]))[0]
            prior = float(_kernel(kern, u[None, :], u[None, :], float(self.lengths[j]))[0, 0])
            var += self.out_var[j] * max(prior - float(kv @ self.kinv[j] @ kv), 0.0)
        return np.sqrt(var.reshape(-1, 3).sum(axis=1))

    # ---- on disk ---------------------------------------------------------------------------------------
    def to_bytes(self) -> bytes:
        buf = io.BytesIO()
        np.savez_compressed(buf, format=np.array(FORMAT), kind=np.array(self.kind),
                            kernels=np.array(self.kernels, dtype=str), meta=np.array(json.dumps(self.meta)),
                            **{name: getattr(self, name) for name in self.ARRAYS})
        return buf.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes, what: str = "correction") -> "Correction":
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as z:
                if int(z["format"]) != FORMAT:
                    raise CorrectionError(f"{what}: format {int(z['format'])}, this version reads {FORMAT}")
                c = cls(kind=str(z["kind"]), kernels=tuple(str(s) for s in z["kernels"]),
                        meta=json.loads(str(z["meta"])), **{name: z[name] for name in cls.ARRAYS})
        except (OSError, ValueError, KeyError, json.JSONDecodeError) as exc:
            raise CorrectionError(f"{what}: unreadable: {exc}") from None
        n, k = c.a_kpa.shape if c.a_kpa.ndim == 2 else (0, 0)
        m, j = c.bound_mm.size, len(c.kernels)
        ok = (c.kind in KINDS and k > 0 and m > 0 and m % 3 == 0 and c.lo_kpa.shape == (k,) and c.hi_kpa.shape == (k,)
              and np.all(c.hi_kpa > c.lo_kpa) and np.all(c.bound_mm > 0)
              and (c.resp_coef.size == 0 or (c.resp_coef.shape == (m, 2 + k) and c.resp_pbar_mm.shape == (m,)
                                             and c.resp_cov.shape == (m, 2 + k, 2 + k) and c.resp_var.shape == (m,)))
              and c.weights.shape == (j, n, m) and c.kinv.shape == (j, n, n) and c.out_var.shape == (j, m)
              and c.lengths.shape == (j,) and all(np.all(np.isfinite(getattr(c, x))) for x in cls.ARRAYS))
        if not ok:
            raise CorrectionError(f"{what}: arrays of inconsistent shape or not finite")
        return c


def _response_map(u: np.ndarray, p_mm: np.ndarray, y: np.ndarray, weights: np.ndarray):
    """Ridge per coordinate of y (N, m) on [1, p − p̄, u − ½] (the intercept free), one λ for all coordinates
    by the weighted leave-one-out error. Returns (coef (m, P), p̄ (m,), cov (m, P, P) = A⁻¹, LOO variance (m,),
    in-sample fit (N, m))."""
    n, m = y.shape
    pbar = p_mm.mean(axis=0)
    x = np.zeros((m, n, 2 + u.shape[1]))
    x[:, :, 0] = 1.0
    x[:, :, 1] = (p_mm - pbar).T
    x[:, :, 2:] = (u - 0.5)[None]
    xtx = np.einsum("cnp,cnq->cpq", x, x)
    xty = np.einsum("cnp,nc->cp", x, y)
    best = None
    for lam in RIDGE_GRID:
        pen = lam * np.eye(x.shape[2])
        pen[0, 0] = JITTER
        ainv = np.linalg.inv(xtx + pen)
        coef = np.einsum("cpq,cq->cp", ainv, xty)
        fitted = np.einsum("cnp,cp->nc", x, coef)
        lev = np.einsum("cnp,cpq,cnq->nc", x, ainv, x)
        loo = (y - fitted) / np.maximum(1.0 - lev, 1e-6)
        score = float(np.sum(weights[None, :] * loo ** 2))
        if best is None or score < best[0]:
            best = (score, coef, ainv, np.mean(loo ** 2, axis=0), fitted)
    _, coef, ainv, loo_var, fitted = best
    return coef, pbar, ainv, loo_var, fitted


def learn(a_kpa, residual_mm, lo_kpa, hi_kpa, *, kind: str = DEFAULT_KIND, weights=None, physics_m=None,
          meta: dict | None = None) -> Correction:
    """Learn δ from residuals ``residual_mm`` (N, n, 3) = measured − physics at pressures ``a_kpa`` (N, k).

    ``physics_m`` (N, n, 3): the physics' samples there (the response map's regressor; its kinds need it).
    ``weights`` (n,) ≥ 0 weigh the samples in choosing the hyperparameters and the basis (the calibration's
    counted samples: 1, the flanks where the scan sees past the body: 0); every sample gets a correction.
    """
    if kind not in KINDS:
        raise CorrectionError(f"unknown correction kind {kind!r} (one of {', '.join(KINDS)})")
    a = np.asarray(a_kpa, np.float64)
    res = np.asarray(residual_mm, np.float64)
    lo, hi = np.asarray(lo_kpa, np.float64), np.asarray(hi_kpa, np.float64)
    if a.ndim != 2 or res.ndim != 3 or res.shape[0] != a.shape[0] or res.shape[2] != 3 or lo.shape != (a.shape[1],):
        raise CorrectionError(f"pressures {a.shape} and residuals {res.shape} do not match")
    n_data, n_samples = res.shape[:2]
    if n_data < 2:
        raise CorrectionError(f"need at least 2 measured actuations to learn a correction, have {n_data}")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(res))):
        raise CorrectionError("pressures or residuals not finite")
    w = np.ones(n_samples) if weights is None else np.asarray(weights, np.float64)
    if w.shape != (n_samples,) or np.any(w < 0) or not w.sum() > 0:
        raise CorrectionError(f"sample weights must be ({n_samples},), ≥ 0, not all 0")
    w3 = np.repeat(w, 3)
    u = (a - lo) / (hi - lo)
    y = res.reshape(n_data, -1)
    m, k = y.shape[1], a.shape[1]
    resp = (np.zeros((0, 2 + k)), np.zeros(0), np.zeros((0, 2 + k, 2 + k)), np.zeros(0))
    rest = y
    if kind.startswith("response"):
        p = None if physics_m is None else np.asarray(physics_m, np.float64)
        if p is None or p.shape != res.shape or not np.all(np.isfinite(p)):
            raise CorrectionError(f"the {kind!r} correction needs the physics' samples at every actuation, "
                                  f"{res.shape}")
        coef, pbar, cov, loo_var, fitted = _response_map(u, p.reshape(n_data, -1) * MM_PER_M, y, w3)
        resp = (coef, pbar, cov, loo_var)
        rest = y - fitted
    kernels, lengths, noise, wts, kinvs, out_var = [], [], [], [], [], []

    def component(kern, yj, wj, basis=None):
        length, g, s2 = _select(kern, u, yj, wj)
        kinv = np.linalg.inv(_kernel(kern, u, u, length) + (g + JITTER) * np.eye(n_data))
        alpha = kinv @ yj  # (N, m_j)
        var_j = np.einsum("nc,nc->c", yj, alpha) / n_data  # per-output signal variance s_c²
        if basis is None:
            wts.append(alpha)
            out_var.append(var_j)
        else:
            wts.append(alpha @ basis)
            out_var.append(float(var_j[0]) * basis[0] ** 2)
        kernels.append(kern), lengths.append(length), noise.append(g), kinvs.append(kinv)

    if kind == "gp-pca":
        yw = y * np.sqrt(w3)[None, :]
        uu, s, _ = np.linalg.svd(yw, full_matrices=False)
        share = np.cumsum(s ** 2) / max(float(np.sum(s ** 2)), 1e-300)
        rank = int(min(np.searchsorted(share, PCA_ENERGY) + 1, PCA_MAX_RANK, np.sum(s > 1e-9 * s[0])))
        for j in range(rank):
            coef_j = uu[:, j] * s[j]  # (N,) the component's coefficient per actuation
            basis = (coef_j @ y / (s[j] ** 2))[None, :]  # (1, 3n): its field over every sample, flanks included
            component("rbf", coef_j[:, None], np.ones(1), basis)
    elif kind != "response":
        component({"gp": "rbf", "response+gp": "rbf", "affine": "affine", "constant": "constant"}[kind], rest, w3)
    empty = (np.zeros(0), np.zeros(0), np.zeros((0, n_data, m)), np.zeros((0, n_data, n_data)), np.zeros((0, m)))
    arrays = empty if not kernels else (np.array(lengths), np.array(noise), np.array(wts), np.array(kinvs),
                                        np.array(out_var))
    return Correction(kind=kind, lo_kpa=lo, hi_kpa=hi, a_kpa=a.copy(), resp_coef=resp[0], resp_pbar_mm=resp[1],
                      resp_cov=resp[2], resp_var=resp[3], kernels=tuple(kernels), lengths=arrays[0], noise=arrays[1],
                      weights=arrays[2], kinv=arrays[3], out_var=arrays[4],
                      bound_mm=np.maximum(BOUND_FACTOR * np.abs(y).max(axis=0), BOUND_FLOOR_MM), meta=dict(meta or {}))


# ---- the physics with the correction -----------------------------------------------------------------

def grid_normals(points_m: np.ndarray, grid: tuple[int, int], like: np.ndarray) -> np.ndarray:
    """Unit normals of the sample grid's surface (central differences along u and v), on ``like``'s side."""
    nu, nv = grid
    p = points_m.reshape(nu, nv, 3)
    n = np.cross(np.gradient(p, axis=0), np.gradient(p, axis=1)).reshape(-1, 3)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-15)
    return np.where(np.sum(n * like, axis=1, keepdims=True) < 0, -n, n)


class CorrectedPredictor:
    """A physics predictor (``SkinPredictor``) with a learned correction: the same ``predict``/``jacobian``.

    Points are p(a) + δ(a); normals turn with the corrected grid: n + (ñ(p + δ) − ñ(p)), ñ the sample grid's
    own normals, renormalised. Only the physics costs solves (``solves``, ``compute_s`` are its own).
    """

    def __init__(self, physics, correction: Correction) -> None:
        if correction.lo_kpa.shape != (physics.k,):
            raise CorrectionError(f"correction learned on {correction.lo_kpa.size} chambers, the rig has {physics.k}")
        self.physics = physics
        self.correction = correction
        self._last: tuple[bytes, object] | None = None  # the last physics prediction: a Jacobian's base
        self.grid = tuple(physics.sampler.roi.sample_grid)  # the physics' own sampler: the grid it predicts on
        if correction.n_samples != self.grid[0] * self.grid[1]:
            raise CorrectionError(f"correction learned on {correction.n_samples} samples, the rig's grid has "
                                  f"{self.grid[0] * self.grid[1]}")

    @property
    def k(self) -> int:
        return self.physics.k

    @property
    def rig(self):
        return self.physics.rig

    @property
    def skin(self):
        return self.physics.skin

    @property
    def sampler(self):
        return self.physics.sampler

    @property
    def solves(self) -> int:
        return self.physics.solves

    @property
    def compute_s(self) -> float:
        return self.physics.compute_s

    def true_pressure_kpa(self, a_kpa) -> np.ndarray:
        return self.physics.true_pressure_kpa(a_kpa)

    def std_mm(self, a_kpa) -> np.ndarray:
        """(n,) mm: the correction's stated uncertainty at ``a_kpa`` (one physics solve when the correction maps it)."""
        physics = self.physics.predict(a_kpa).points_m if self.correction.uses_physics else None
        return self.correction.std_mm(a_kpa, physics)

    def _corrected(self, a, points_m, normals, delta_m):
        from optimizer_service.skinmodel.predictor import Prediction

        moved = points_m + delta_m
        turn = grid_normals(moved, self.grid, normals) - grid_normals(points_m, self.grid, normals)
        n = normals + turn
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-15)
        return Prediction(np.array(a, np.float64), moved, n)

    def predict(self, a_kpa):
        """The physics' samples at ``a_kpa`` moved by the learned correction (one physics solve)."""
        a = np.asarray(a_kpa, np.float64)
        p = self.physics.predict(a)
        self._last = (a.tobytes(), p)
        return self._corrected(a, p.points_m, p.normals, self.correction.mean_mm(a, p.points_m) / MM_PER_M)

    def jacobian(self, a_kpa, step_kpa: float = 0.25, base=None, hi=None):
        """(prediction at a, ∂p/∂a (n, 3, k) m/kPa, ∂n/∂a (n, 3, k)): the physics' forward differences plus the
        correction's analytic derivative; the normals' by the same step along the linearised points. ``base``
        (a corrected prediction at a) saves the physics' base solve when it was this predictor's last."""
        a = np.asarray(a_kpa, np.float64)
        phys_base = None
        if base is not None and self._last is not None and self._last[0] == a.tobytes():
            phys_base = self._last[1]
        p0, dp, dn = self.physics.jacobian(a, step_kpa, base=phys_base, hi=hi)
        delta = self.correction.mean_mm(a, p0.points_m) / MM_PER_M
        ddelta = self.correction.grad_mm(a, p0.points_m, dp) / MM_PER_M
        c0 = self._corrected(a, p0.points_m, p0.normals, delta)
        dp_c = dp + ddelta
        dn_c = np.zeros_like(dn)
        for i in range(self.k):
            ci = self._corrected(a, p0.points_m + step_kpa * dp[:, :, i], p0.normals + step_kpa * dn[:, :, i],
                                 delta + step_kpa * ddelta[:, :, i])
            dn_c[:, :, i] = (ci.normals - c0.normals) / step_kpa
        return c0, dp_c, dn_c


# ---- beside the rig file ------------------------------------------------------------------------------

def model_key(rig) -> str:
    """What physics a correction was learned on: the rig, its chambers, its mesh and the calibration in use.
    A correction learned on another (a new calibration was adopted since) no longer applies."""
    cal = rig.calibration
    return json.dumps({"rig": rig.name, "chambers": rig.chamber_names,
                       "nodes": cal.nodes if cal is not None else rig.simulation.nodes,
                       "calibration": cal.created if cal is not None else ""}, sort_keys=True)


def load_correction(rig) -> tuple[Correction | None, str]:
    """(the correction beside the rig file that applies to its model, or None; a sentence when one is there but
    does not apply). ``rig`` from ``load_rig(path, calibration=True)``. A file that does not read raises
    CorrectionError naming it."""
    if not rig.correction_file:
        return None, ""
    path = Path(rig.correction_file)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise CorrectionError(f"learned correction {path}: cannot read: {exc.strerror or exc}") from None
    corr = Correction.from_bytes(data, f"learned correction {path}")
    if corr.meta.get("model") != model_key(rig):
        return None, (f"learned correction {path} was learned on another model of the rig (a calibration adopted "
                      "since?): planning on the physics alone until `mannequin calibrate --correction` learns a new one")
    if corr.lo_kpa.size != rig.k or corr.n_samples != rig.roi.n_samples:
        raise CorrectionError(f"learned correction {path}: {corr.lo_kpa.size} chambers and {corr.n_samples} samples, "
                              f"the rig has {rig.k} and {rig.roi.n_samples}")
    return corr, ""


def model_report(rig) -> dict:
    """What the rig's model is and how well it predicts, for a job's report and ``mannequin status``: the
    calibration's and the learned correction's held-out errors and how many actuations each has seen (None where
    there is none; ``note`` says why a correction beside the rig file is not used)."""
    cal = rig.calibration
    out: dict = {"calibration": None if cal is None else {
        "created": cal.created, "heldout_mm": cal.heldout_after_mm, "heldout_uncalibrated_mm": cal.heldout_before_mm,
        "actuations_fit": cal.actuations_fit, "actuations_heldout": cal.actuations_heldout},
        "correction": None, "note": ""}
    try:
        corr, out["note"] = load_correction(rig)
    except CorrectionError as exc:
        corr, out["note"] = None, str(exc)
    if corr is not None:
        m = corr.meta
        out["correction"] = {"kind": corr.kind, "created": m.get("created", ""), "heldout_mm": m.get("heldout_mm"),
                             "heldout_physics_mm": m.get("heldout_physics_mm"), "actuations_fit": corr.n_data,
                             "actuations_heldout": m.get("actuations_heldout", 0), "from_jobs": m.get("from_jobs", 0)}
    return out


def correction_summary(rig) -> str:
    """One line for ``mannequin status``: the learned correction's held-out error and data, or why there is none."""
    c = model_report(rig)
    if (corr := c["correction"]) is None:
        return f"learned correction: {c['note'] or 'none (mannequin calibrate --correction)'}"
    jobs = f", {corr['from_jobs']} of them from jobs" if corr["from_jobs"] else ""
    return (f"learned correction: {corr['kind']} {corr['created']}, held-out error {corr['heldout_mm']:.2f} mm "
            f"(physics alone {corr['heldout_physics_mm']:.2f} mm) over {corr['actuations_heldout']} actuations, "
            f"learned from {corr['actuations_fit']}{jobs}")


def predictor_for_rig(rig):
    """What plans on the rig's model: ``SkinPredictor.for_rig`` (calibrated when the rig has a calibration), with
    the learned correction beside the rig file when there is one that applies to it."""
    from optimizer_service.skinmodel.predictor import SkinPredictor

    physics = SkinPredictor.for_rig(rig)
    corr, _ = load_correction(rig)
    return physics if corr is None else CorrectedPredictor(physics, corr)


def save_correction(rig_path, correction: Correction) -> Path:
    """``<rig stem>.correction.npz`` beside the rig file, atomically; read back first (never write what does not load)."""
    from shared.config import correction_path
    from shared.files import write_atomic

    data = correction.to_bytes()
    Correction.from_bytes(data)
    path = correction_path(rig_path)
    write_atomic(path, data)
    return path
