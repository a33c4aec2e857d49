"""Rig identification (``mannequin calibrate``): fit the skin model's parameters to measured samples.

A real rig differs from its model: the skin's stiffness and pre-tension, where each chamber pushes,
the pressure sensors, the scanner mount. From actuations with known pressures and measured samples
(a designed sequence on a plant, and/or the logs of finished jobs) this fits, by bounded least squares
(scipy ``least_squares``, trf), the model's samples to the measured ones, validates on held-out
actuations, and keeps the result beside the rig file (``<rig stem>.calibration.toml``), which
``shared.config.load_rig`` attaches and the ``model`` solver plans on (``SkinPredictor.for_rig``).

Parameters (``PARAMS``): pre-stretch, per chamber a pressure gain and offset (true = (a − offset)/gain),
per chamber a footprint shift (dx, dy) mm, and a rigid correction of the mapped cloud (rotation
vector deg, translation mm). Two more candidates are checked first and left at the model's value when
the other columns explain theirs (variance inflation > ``VIF_LIMIT``): the membrane thickness (μ·t scales
the whole response like a common gain, the equilibrium depends on pressure / (μ·t): dropped on both
mismatch plants) and the opening pressure (offset + gain · opening enters the load, but the ramp's shape
tells them apart: kept). ``conditioning`` reports the variance inflation of every parameter. Samples
count only where the core faces the scanner (``facing_samples``).

Pure but for ``rig_plant`` (the command's default plant: the running rig over Zenoh, a ``ServicePlant``,
imported only when used); in-process the plant is whatever ``optimizer_service.plant.load_plant`` builds.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

import msgspec
import numpy as np

from shared.cliargs import writable_folder
from shared.config import Calibration, RIG_HELP, RigConfig, calibration_path
from shared.errors import MannequinError

# prior 1-sigma (also the least-squares variable scale) and bounds, per parameter kind
PRIOR = {"thickness_mm": 0.3,  # thickness: relative (30 %)
         "prestretch": 0.03, "opening_pressure_kpa": 0.5, "gain": 0.05, "offset_kpa": 0.5,
         "fp_mm": 8.0, "cam_deg": 1.0, "cam_mm": 4.0}
FD_STEP = {"thickness_mm": 0.3, "prestretch": 0.005, "opening_pressure_kpa": 0.25, "pressure_kpa": 0.25,
           "fp_mm": 3.0, "cam_deg": 0.1, "cam_mm": 0.5}
GROUPS = ("prestretch", "sensors", "footprints", "camera")  # what is fitted by default
CANDIDATES = ("thickness_mm", "opening_pressure_kpa")  # checked for identifiability, then left out
VIF_LIMIT = 100.0  # a parameter whose column the others explain to 99.5 % is not identifiable
MIN_PROJECTED = 0.5  # share of samples that must lie on measured points (a scan mostly missing is refused)
MIN_FACING = 0.6  # samples count where the core faces the scanner (normal z ≥ this): off the flanks, where
# the scan sees past the body and the spline extrapolates (errors of 5–25 mm there even when plant = model)


class CalibrationError(MannequinError):
    """Calibration data refused (with the reason), or a fit that cannot be done."""


@dataclass(frozen=True)
class Shot:
    """One actuation used for calibration: measured pressures (kPa) and the measured samples (n, 3) m."""

    pressure_kpa: np.ndarray
    points_m: np.ndarray
    source: str


@dataclass
class Fit:
    """A fitted calibration before it is adopted: parameters, errors, the per-sample error maps."""

    calibration: Calibration
    names: list[str]
    x: np.ndarray
    sigma: np.ndarray
    heldout_before_mm: float
    heldout_after_mm: float
    heldout_current_mm: float  # of the calibration in use (the uncalibrated model when there is none)
    fit_before_mm: float
    fit_after_mm: float
    err_before_mm: np.ndarray  # (n,) mean over held-out shots of |pred − meas|, per sample
    err_after_mm: np.ndarray
    wall_s: float
    solves: int

    @property
    def adopt(self) -> bool:
        return bool(np.isfinite(self.heldout_after_mm) and self.heldout_after_mm < self.heldout_current_mm)


# ---- data ----------------------------------------------------------------------------------------------

def check_shot(rig: RigConfig, shot: Shot, n_samples: int) -> None:
    """Refuse a shot that cannot be used, naming it and why."""
    p = np.asarray(shot.pressure_kpa, np.float64)
    if p.shape != (rig.k,):
        raise CalibrationError(f"{shot.source}: {p.size} pressures, rig {rig.name!r} has {rig.k} chambers")
    if not np.all(np.isfinite(p)):
        raise CalibrationError(f"{shot.source}: pressure not finite ({p.tolist()} kPa)")
    pts = np.asarray(shot.points_m)
    if pts.shape != (n_samples, 3):
        raise CalibrationError(f"{shot.source}: {pts.shape[0]} samples, the rig's grid has {n_samples}")
    if not np.all(np.isfinite(pts)):
        raise CalibrationError(f"{shot.source}: samples not finite")


def shot_from_measurement(rig: RigConfig, sampler, measurement, source: str) -> Shot:
    """A plant's measurement → a shot; a scan mostly missing (few samples on measured points) is refused."""
    from optimizer_service.sampling import SamplingError

    try:
        s = sampler.sample(np.asarray(measurement.points_m, np.float64))
    except SamplingError as exc:
        raise CalibrationError(f"{source}: scan unusable: {exc}") from None
    share = float(np.mean(s.projected))
    if share < MIN_PROJECTED:
        raise CalibrationError(f"{source}: scan mostly missing (only {share:.0%} of the samples lie on measured "
                               f"points, need {MIN_PROJECTED:.0%})")
    shot = Shot(np.asarray(measurement.pressure_kpa, np.float64), s.points_m, source)
    check_shot(rig, shot, len(s.points_m))
    return shot


def shots_from_run(rig: RigConfig, path: str | Path, n_samples: int) -> list[Shot]:
    """Every actuation of a finished job's run folder; a log from another rig is refused."""
    from optimizer_service.runlog import RunFolder

    run = RunFolder(path)
    logged_rig = run.rig()
    if logged_rig.name != rig.name or logged_rig.chamber_names != rig.chamber_names:
        raise CalibrationError(f"{path}: log from another rig ({logged_rig.name!r}, chambers "
                               f"{logged_rig.chamber_names}; this rig is {rig.name!r}, {rig.chamber_names})")
    if msgspec.to_builtins(logged_rig.roi) != msgspec.to_builtins(rig.roi):
        raise CalibrationError(f"{path}: log from another rig (its [roi] differs, its samples lie elsewhere)")
    shots = []
    for act in run.actuations():
        shot = Shot(act.obs.pressure_kpa, act.obs.points_m, f"{path} actuation {act.actuation}")
        check_shot(rig, shot, n_samples)
        shots.append(shot)
    if not shots:
        raise CalibrationError(f"{path}: the log holds no actuation")
    return shots


def design(rig: RigConfig, n: int, seed: int = 0) -> np.ndarray:
    """n pressure vectors spread over 20–95 % of each chamber's range (Latin hypercube: every chamber sees
    n distinct levels, which separates its gain from its offset), checked against the limits."""
    from scipy.stats import qmc

    lo, hi = rig.min_kpa(), rig.max_kpa()
    u = qmc.LatinHypercube(d=rig.k, seed=seed).random(n)
    a = lo + (hi - lo) * (0.2 + 0.75 * u)
    for row in a:
        rig.check_pressures(row, what="calibration actuation")  # never outside the limits
    return a


# ---- the model as a function of the parameters ---------------------------------------------------------

class ParamModel:
    """The rig's skin model with its parameters as a vector: predictions of every shot and their Jacobian.

    One skin mesh (footprints change only which triangles a chamber loads), warm starts per shot, the
    Jacobian by forward differences with the chain rule for gains and offsets (one solve per chamber
    per shot serves both) and re-sampling only for the cloud correction.
    """

    def __init__(self, rig: RigConfig, *, nodes: int | None = None, groups=GROUPS, candidates=()) -> None:
        from optimizer_service.model import SkinPredictor
        from simulation.world import mannequin_for, skin_params

        self.rig = rig
        base = rig if nodes is None else msgspec.structs.replace(
            rig, simulation=msgspec.structs.replace(rig.simulation, nodes=int(nodes)), calibration=None)
        base = msgspec.structs.replace(base, calibration=None)
        self.base_rig = base
        self.pred = SkinPredictor(base)  # scanner, belief extrinsic, sampler and core of the model
        self.mannequin = mannequin_for(base)
        self.params0 = skin_params(base)
        k = rig.k
        names, x0, scale, lo, hi = [], [], [], [], []

        def add(name, v, s, lo_, hi_):
            names.append(name), x0.append(v), scale.append(s), lo.append(lo_), hi.append(hi_)

        sim = base.simulation
        if "thickness_mm" in candidates:
            add("thickness_mm", sim.thickness_mm, PRIOR["thickness_mm"] * sim.thickness_mm,
                0.5 * sim.thickness_mm, 2.0 * sim.thickness_mm)
        if "opening_pressure_kpa" in candidates:
            add("opening_pressure_kpa", sim.opening_pressure_kpa, PRIOR["opening_pressure_kpa"], 0.0, 6.0)
        if "prestretch" in groups:
            add("prestretch", sim.prestretch, PRIOR["prestretch"], 1.0, 1.15)
        if "sensors" in groups:
            for c in rig.chambers:
                add(f"gain[{c.name}]", 1.0, PRIOR["gain"], 0.7, 1.4)
            for c in rig.chambers:
                add(f"offset_kpa[{c.name}]", 0.0, PRIOR["offset_kpa"], -2.0, 2.0)
        if "footprints" in groups:
            for c in rig.chambers:
                add(f"dx_mm[{c.name}]", 0.0, PRIOR["fp_mm"], -25.0, 25.0)
                add(f"dy_mm[{c.name}]", 0.0, PRIOR["fp_mm"], -25.0, 25.0)
        if "camera" in groups:
            for ax in "xyz":
                add(f"rot_deg[{ax}]", 0.0, PRIOR["cam_deg"], -3.0, 3.0)
            for ax in "xyz":
                add(f"trans_mm[{ax}]", 0.0, PRIOR["cam_mm"], -15.0, 15.0)
        self.names = names
        self.x0 = np.array(x0)
        self.scale = np.array(scale)
        self.lo, self.hi = np.array(lo), np.array(hi)
        self.k = k
        self._skins: dict[tuple, object] = {}
        self._warm: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.solves = 0
        self.mask = facing_samples(rig, self.mannequin)

    # parameter views ----------------------------------------------------------------------------------
    def _get(self, x, name, default):
        return float(x[self.names.index(name)]) if name in self.names else default

    def sensors(self, x) -> tuple[np.ndarray, np.ndarray]:
        g = np.array([self._get(x, f"gain[{c.name}]", 1.0) for c in self.rig.chambers])
        o = np.array([self._get(x, f"offset_kpa[{c.name}]", 0.0) for c in self.rig.chambers])
        return g, o

    def material(self, x) -> tuple[float, float, float]:
        sim = self.base_rig.simulation
        return (self._get(x, "thickness_mm", sim.thickness_mm), self._get(x, "prestretch", sim.prestretch),
                self._get(x, "opening_pressure_kpa", sim.opening_pressure_kpa))

    def shifts_mm(self, x) -> np.ndarray:
        return np.array([[self._get(x, f"dx_mm[{c.name}]", 0.0), self._get(x, f"dy_mm[{c.name}]", 0.0)]
                         for c in self.rig.chambers])

    def correction(self, x) -> np.ndarray:
        from scipy.spatial.transform import Rotation

        t = np.eye(4)
        t[:3, :3] = Rotation.from_rotvec(np.radians([self._get(x, f"rot_deg[{a}]", 0.0) for a in "xyz"])).as_matrix()
        t[:3, 3] = np.array([self._get(x, f"trans_mm[{a}]", 0.0) for a in "xyz"]) / 1000.0
        return t

    # predictions --------------------------------------------------------------------------------------
    def skin(self, material, shifts_mm):
        """The skin model for these material values and footprint shifts (cached; the mesh is shared)."""
        from simulation.mannequin import ChamberSpec, _coverage
        from simulation.skin import SkinModel

        key = (tuple(np.round(material, 9)), tuple(np.round(np.ravel(shifts_mm), 9)))
        if key not in self._skins:
            if len(self._skins) > 64:
                self._skins.clear()
            m = self.mannequin
            if np.any(shifts_mm):
                (x0, x1), (y0, y1) = self.rig.roi.x_range_m, self.rig.roi.y_range_m
                specs = tuple(ChamberSpec(c.name, tuple((u + dx / 1000.0 / (x1 - x0), v + dy / 1000.0 / (y1 - y0))
                                                        for u, v in c.polygon_uv))
                              for c, (dx, dy) in zip(m.chambers, shifts_mm))
                sets, weights = _coverage(specs, m.node_uv, m.triangles)
                m = dataclasses.replace(m, chambers=specs, coverage_sets=sets, coverage_weights=weights)
            t_mm, pre, p_open = material
            prm = dataclasses.replace(self.params0, thickness_m=t_mm / 1000.0, pre_stretch=pre,
                                      opening_pressure_kpa=p_open)
            self._skins[key] = SkinModel(m, prm)
        return self._skins[key]

    def _solve(self, skin, j: int, true_kpa: np.ndarray, keep: bool) -> np.ndarray:
        from simulation.skin import SkinSolveError

        warm = self._warm.get(j)
        if warm is not None:
            skin._last_x, skin._last_p = warm
        else:
            skin.reset()
        try:
            state = skin.solve(np.maximum(true_kpa, 0.0))
        except SkinSolveError as exc:
            raise CalibrationError(f"skin model did not settle at {np.round(true_kpa, 3).tolist()} kPa: {exc}") from None
        self.solves += 1
        if keep:
            self._warm[j] = (state.nodes_m, state.pressure_kpa)
        return state.nodes_m

    def cloud(self, nodes_m: np.ndarray) -> np.ndarray:
        """Noise-free scan of skin + core, mapped with the configured extrinsic (mannequin frame)."""
        p = self.pred
        verts = np.vstack((nodes_m, p._core_v))
        tris = np.vstack((p.skin.triangles, p._core_t + len(nodes_m)))
        raw = p._scanner.scan(verts, tris, frame=0)
        return raw @ p._belief[:3, :3].T + p._belief[:3, 3]

    def samples(self, cloud_m: np.ndarray, corr: np.ndarray) -> np.ndarray:
        return self.pred.sampler.sample(cloud_m @ corr[:3, :3].T + corr[:3, 3]).points_m

    def predict(self, x, shots: list[Shot], keep: bool = True, offset: int = 0) -> tuple[np.ndarray, list]:
        """(samples (N, n, 3) m, clouds) of every shot at parameters x."""
        skin = self.skin(self.material(x), self.shifts_mm(x))
        g, o = self.sensors(x)
        corr = self.correction(x)
        out, clouds = [], []
        for j, s in enumerate(shots):
            nodes = self._solve(skin, offset + j, (s.pressure_kpa - o) / g, keep)
            c = self.cloud(nodes)
            clouds.append(c)
            out.append(self.samples(c, corr))
        return np.array(out), clouds

    def jacobian(self, x, shots: list[Shot], base: np.ndarray, clouds: list,
                 progress: Callable[[str], None] | None = None) -> np.ndarray:
        """∂(samples, mm)/∂x: (N·n·3, p) by forward differences on the model."""
        say = progress or (lambda s: None)
        n_rows = base.size
        jac = np.zeros((n_rows, len(x)))
        mat, shifts = self.material(x), self.shifts_mm(x)
        g, o = self.sensors(x)
        corr = self.correction(x)
        t0 = time.perf_counter()

        def fd_skin(skin, h, true_fn):
            col = []
            for j, s in enumerate(shots):
                nodes = self._solve(skin, j, true_fn(j, s), keep=False)
                col.append(self.samples(self.cloud(nodes), corr))
            return (np.array(col) - base).ravel() * 1000.0 / h

        for i, name in enumerate(self.names):
            if name in ("thickness_mm", "prestretch", "opening_pressure_kpa"):
                h = FD_STEP[name]
                m2 = list(mat)
                m2[("thickness_mm", "prestretch", "opening_pressure_kpa").index(name)] += h
                jac[:, i] = fd_skin(self.skin(tuple(m2), shifts), h, lambda j, s: (s.pressure_kpa - o) / g)
            elif name.startswith(("dx_mm[", "dy_mm[")):
                c = [ch.name for ch in self.rig.chambers].index(name[6:-1])
                h = FD_STEP["fp_mm"]
                s2 = shifts.copy()
                s2[c, 0 if name.startswith("dx") else 1] += h
                jac[:, i] = fd_skin(self.skin(mat, s2), h, lambda j, s: (s.pressure_kpa - o) / g)
            elif name.startswith(("rot_deg[", "trans_mm[")):
                h = FD_STEP["cam_deg" if name.startswith("rot") else "cam_mm"]
                x2 = np.array(x, float)
                x2[i] += h
                c2 = self.correction(x2)
                col = np.array([self.samples(cl, c2) for cl in clouds])
                jac[:, i] = (col - base).ravel() * 1000.0 / h
        if any(n.startswith("gain[") for n in self.names):
            skin = self.skin(mat, shifts)
            h = FD_STEP["pressure_kpa"]
            for c, ch in enumerate(self.rig.chambers):
                e = np.zeros(self.k)
                e[c] = h
                dsdp = fd_skin(skin, h, lambda j, s: (s.pressure_kpa - o) / g + e).reshape(len(shots), -1)
                a = np.array([s.pressure_kpa[c] for s in shots])
                dg = -(a - o[c]) / g[c] ** 2  # ∂true/∂gain, per shot
                jac[:, self.names.index(f"gain[{ch.name}]")] = (dsdp * dg[:, None]).ravel()
                jac[:, self.names.index(f"offset_kpa[{ch.name}]")] = (dsdp * (-1.0 / g[c])).ravel()
        say(f"Jacobian {n_rows} × {len(x)} in {time.perf_counter() - t0:.0f} s")
        return jac


def facing_samples(rig: RigConfig, mannequin) -> np.ndarray:
    """(n,) bool: samples over the skin patch where the core faces the scanner (nearest rest node's normal)."""
    from scipy.spatial import cKDTree

    from optimizer_service.sampling import sample_grid_uv

    dist, idx = cKDTree(mannequin.node_uv).query(sample_grid_uv(rig.roi))
    return (mannequin.rest_normals[idx, 2] >= MIN_FACING) & (dist < 0.06)


def conditioning(jac: np.ndarray, scale: np.ndarray, names: list[str]) -> dict[str, float]:
    """Variance inflation of each parameter (1: orthogonal to the others; large: the others explain it)
    and the condition number of the column-normalised Jacobian."""
    j = jac * scale
    norms = np.linalg.norm(j, axis=0)
    out = {}
    if np.any(norms <= 1e-12):
        for n, v in zip(names, norms):
            if v <= 1e-12:
                out[n] = float("inf")
        keep = norms > 1e-12
    else:
        keep = np.ones(len(names), bool)
    jn = j[:, keep] / norms[keep]
    sv = np.linalg.svd(jn, compute_uv=False)
    inv = np.linalg.pinv(jn.T @ jn)
    for n, v in zip([n for n, k in zip(names, keep) if k], np.diag(inv)):
        out[n] = float(v)
    out["condition_number"] = float(sv[0] / max(sv[-1], 1e-300))
    return out


def mean_error_mm(pred: np.ndarray, shots: list[Shot], mask: np.ndarray) -> tuple[float, np.ndarray]:
    """(mean distance predicted–measured over the counted samples of all shots, per-sample mean) in mm."""
    meas = np.array([s.points_m for s in shots])
    d = np.linalg.norm(pred - meas, axis=2) * 1000.0
    per = d.mean(axis=0)
    return float(per[mask].mean()), np.where(mask, per, np.nan)


# ---- the fit -------------------------------------------------------------------------------------------

OUTLIER_FACTOR = 3.0  # a shot this many times farther from the model than the median shot ...
OUTLIER_MIN_MM = 2.0  # ... and at least this far is not a skin the model describes


def screen_outliers(model: "ParamModel", fit_shots: list[Shot], heldout: list[Shot],
                    say: Callable[[str], None]) -> tuple[list[Shot], list[Shot]]:
    """Leave out shots far from the uncalibrated model's prediction compared with the others (a scan taken
    before the skin had settled, someone in front of the scanner): least squares would bend every parameter
    towards them. Refuses, naming them, when too few shots are left."""
    shots = list(fit_shots) + list(heldout)
    pred, _ = model.predict(model.x0, shots, keep=False)
    err = np.array([mean_error_mm(pred[i:i + 1], [s], model.mask)[0] for i, s in enumerate(shots)])
    limit = max(OUTLIER_FACTOR * float(np.median(err)), OUTLIER_MIN_MM)
    bad = {i for i, e in enumerate(err) if e > limit}
    for i in sorted(bad):
        say(f"left out {shots[i].source}: its samples lie {err[i]:.2f} mm from the model's prediction, the median "
            f"shot's {np.median(err):.2f} mm (a scan of a skin that had not settled?)")
    keep_fit = [s for i, s in enumerate(fit_shots) if i not in bad]
    keep_held = [s for i, s in enumerate(heldout) if i + len(fit_shots) not in bad]
    if bad and (len(keep_fit) < 2 or not keep_held):
        raise CalibrationError("too few consistent actuations left ("
                               + ", ".join(f"{shots[i].source} {err[i]:.1f} mm from the model" for i in sorted(bad))
                               + f", the median {np.median(err):.2f} mm)")
    return keep_fit, keep_held


def fit(rig: RigConfig, fit_shots: list[Shot], heldout: list[Shot], *, nodes: int | None = None,
        groups=GROUPS, check=CANDIDATES, max_nfev: int = 8, refresh: int = 3, plant: str = "", runs=(),
        progress: Callable[[str], None] | None = None, vif_limit: float = VIF_LIMIT) -> Fit:
    """Fit the parameters to ``fit_shots``, validate on ``heldout``; nothing is written."""
    from scipy.optimize import least_squares

    from shared import priority

    priority.background()  # the fit is heavy and not urgent: never ahead of the bridge or the services' I/O
    say = progress or (lambda s: None)
    t_start = time.perf_counter()
    if len(fit_shots) < 2 or not heldout:
        raise CalibrationError(f"need at least 2 actuations to fit and 1 held out, have {len(fit_shots)} and "
                               f"{len(heldout)}")
    n_samples = int(np.prod(rig.roi.sample_grid))
    for s in list(fit_shots) + list(heldout):
        check_shot(rig, s, n_samples)
    # identifiability: the candidates' columns beside the fitted ones, at the model's values; the same
    # Jacobian (its kept columns: a fixed parameter does not change the others' derivatives) starts the fit
    probe = ParamModel(rig, nodes=nodes, groups=groups, candidates=check)
    fit_shots, heldout = screen_outliers(probe, fit_shots, heldout, say)
    base0, clouds0 = probe.predict(probe.x0, fit_shots)
    jac0 = probe.jacobian(probe.x0, fit_shots, base0, clouds0, say)
    cond = conditioning(jac0[np.repeat(np.tile(probe.mask, len(fit_shots)), 3)], probe.scale, probe.names)
    kept = [c for c in check if cond.get(c, math.inf) <= vif_limit]
    dropped = [c for c in check if c not in kept]
    if check:
        say("conditioning (variance inflation): " + ", ".join(f"{n} {v:.3g}" for n, v in cond.items()))
    model = ParamModel(rig, nodes=nodes, groups=groups, candidates=kept) if dropped else probe
    jac0 = jac0[:, [probe.names.index(n) for n in model.names]]
    rows = np.repeat(np.tile(model.mask, len(fit_shots)), 3)  # residual rows of the counted samples
    meas = np.array([s.points_m for s in fit_shots]).ravel()[rows] * 1000.0
    jac0 = jac0[rows]
    prior_w = 0.1 * math.sqrt(meas.size)  # a one-sigma prior step costs like 0.1 mm RMS over all samples
    prior_rows = prior_w * np.diag(1.0 / model.scale)
    cache: dict[bytes, tuple] = {}
    last = {"x": np.array(model.x0, float), "r": base0.ravel()[rows] * 1000.0 - meas, "J": jac0, "age": 0}

    def predicted(x):
        key = np.asarray(x).tobytes()
        if key not in cache:
            cache.clear()
            cache[key] = model.predict(x, fit_shots)
        return cache[key]

    def fun(x):
        base, _ = predicted(x)
        r = base.ravel()[rows] * 1000.0 - meas
        say(f"fit: mean error {np.mean(np.linalg.norm(r.reshape(-1, 3), axis=1)):.3f} mm")
        return np.concatenate((r, prior_w * (x - model.x0) / model.scale))

    def jac(x):
        """Finite differences every ``refresh`` calls, Broyden's rank-one update in between (a Jacobian
        costs one skin solve per shot and parameter; the update costs nothing)."""
        base, clouds = predicted(x)
        r = base.ravel()[rows] * 1000.0 - meas
        dx = np.asarray(x) - last["x"]
        if not np.any(dx):
            j = last["J"]
        elif last["age"] + 1 < refresh:
            j = last["J"] + np.outer(r - last["r"] - last["J"] @ dx, dx) / float(dx @ dx)
            last["age"] += 1
        else:
            j = model.jacobian(x, fit_shots, base, clouds, say)[rows]
            last["age"] = 0
        last.update(x=np.array(x, float), r=r, J=j)
        return np.vstack((j, prior_rows))

    res = least_squares(fun, model.x0, jac=jac, bounds=(model.lo, model.hi), x_scale=model.scale, method="trf",
                        max_nfev=max_nfev, xtol=1e-3, ftol=1e-4)
    solves = probe.solves if model is probe else probe.solves + model.solves
    x = res.x
    m_rows = meas.size
    dof = max(m_rows - len(x), 1)
    s2 = float(np.sum(res.fun[:m_rows] ** 2)) / dof
    try:
        cov = s2 * np.linalg.inv(res.jac.T @ res.jac)
        sigma = np.sqrt(np.maximum(np.diag(cov), 0.0))
    except np.linalg.LinAlgError:
        sigma = np.full(len(x), np.nan)
    fit_before, _ = mean_error_mm(model.predict(model.x0, fit_shots)[0], fit_shots, model.mask)
    fit_after, _ = mean_error_mm(model.predict(x, fit_shots)[0], fit_shots, model.mask)
    off = len(fit_shots)
    before, err_b = mean_error_mm(model.predict(model.x0, heldout, offset=off)[0], heldout, model.mask)
    after, err_a = mean_error_mm(model.predict(x, heldout, offset=off)[0], heldout, model.mask)
    current = before
    if rig.calibration is not None:  # the calibration in use is the bar a new one must clear
        current = heldout_error_of(rig, heldout, model.mask)
    say(f"held-out mean error: uncalibrated {before:.3f} mm, calibrated {after:.3f} mm"
        + (f", calibration in use {current:.3f} mm" if rig.calibration is not None else ""))
    cal = to_calibration(rig, model, x, sigma, cond, dropped, fit_after, before, after, len(fit_shots), len(heldout),
                         plant, list(runs))
    return Fit(cal, model.names, x, sigma, before, after, current, fit_before, fit_after, err_b, err_a,
               time.perf_counter() - t_start, solves)


def heldout_error_of(rig: RigConfig, shots: list[Shot], mask: np.ndarray) -> float:
    """Mean prediction error (mm) of the rig's own model (calibrated or not) on these shots."""
    from optimizer_service.model import SkinPredictor

    pred = SkinPredictor.for_rig(rig)
    return mean_error_mm(np.array([pred.predict(s.pressure_kpa).points_m for s in shots]), shots, mask)[0]


def to_calibration(rig, model: ParamModel, x, sigma, cond, dropped, fit_mm, before, after, n_fit, n_held, plant,
                   runs) -> Calibration:
    t_mm, pre, p_open = model.material(x)
    g, o = model.sensors(x)
    shifts = model.shifts_mm(x)
    unc: dict[str, list[float]] = {}
    for name, s in zip(model.names, sigma):
        kind = name.split("[")[0]
        unc.setdefault(kind, []).append(float(s))
    return Calibration(
        rig=rig.name, chambers=rig.chamber_names, created=datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        nodes=model.base_rig.simulation.nodes, thickness_mm=t_mm, prestretch=pre, opening_pressure_kpa=p_open,
        gain=g.tolist(), offset_kpa=o.tolist(), footprint_shift_mm=shifts.tolist(),
        camera_rotvec_deg=[model._get(x, f"rot_deg[{a}]", 0.0) for a in "xyz"],
        camera_translation_mm=[model._get(x, f"trans_mm[{a}]", 0.0) for a in "xyz"],
        fit_mean_mm=float(fit_mm), heldout_before_mm=float(before), heldout_after_mm=float(after),
        actuations_fit=int(n_fit), actuations_heldout=int(n_held), plant=plant, runs=[str(r) for r in runs],
        dropped=list(dropped), samples_used=int(model.mask.sum()), uncertainty=unc, conditioning={k: float(v) for k, v in cond.items()})


# ---- writing -------------------------------------------------------------------------------------------

def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        f = float(v)
        return "nan" if math.isnan(f) else ("inf" if f > 0 else "-inf") if math.isinf(f) else repr(round(f, 9))
    if isinstance(v, str):
        return msgspec.json.encode(v).decode()  # a JSON string is a valid TOML basic string
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(e) for e in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def calibration_toml(cal: Calibration) -> str:
    """The calibration as TOML text (flat keys, then the two tables)."""
    d = msgspec.to_builtins(cal)
    lines = ["# written by `mannequin calibrate` (optimizer_service/calibration.py); loaded with its rig file", ""]
    tables = {k: d.pop(k) for k in ("uncertainty", "conditioning")}
    lines += [f"{k} = {_toml_value(v)}" for k, v in d.items()]
    for name, table in tables.items():
        lines += ["", f"[{name}]"] + [f"{_toml_value(k)} = {_toml_value(v)}" for k, v in table.items()]
    return "\n".join(lines) + "\n"


def write_atomic(path: Path, data: bytes) -> None:
    """Write via a temporary file, fsync, rename: a reader sees the old file or the new one, never half."""
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def write_calibration(rig_path: str | Path, cal: Calibration) -> Path:
    """``<rig stem>.calibration.toml`` beside the rig file, atomically; read back to check it loads."""
    path = calibration_path(rig_path)
    text = calibration_toml(cal)
    msgspec.toml.decode(text.encode(), type=Calibration)  # never write what load_rig would refuse
    write_atomic(path, text.encode())
    return path


def error_figure(result: Fit, rig: RigConfig, path: Path) -> None:
    """Per-sample held-out prediction error before / after, on the sample grid (mm, one colour scale)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    nu, nv = rig.roi.sample_grid  # grid index = iu · nv + iv
    vmax = float(np.nanpercentile(result.err_before_mm, 99))
    fig, axes = plt.subplots(1, 2, figsize=(8, 4.6), constrained_layout=True)
    for ax, err, title in ((axes[0], result.err_before_mm, f"before: mean {result.heldout_before_mm:.2f} mm"),
                           (axes[1], result.err_after_mm, f"after: mean {result.heldout_after_mm:.2f} mm")):
        grid = err.reshape(nu, nv).T if err.size == nu * nv else err[None, :]
        im = ax.imshow(grid, origin="lower", vmin=0.0, vmax=vmax, cmap="magma", aspect="auto",
                       extent=(0, 1, 0, 1))
        ax.set_title(title)
        ax.set_xlabel("u")
    axes[0].set_ylabel("v")
    fig.colorbar(im, ax=axes, label="held-out prediction error per sample, mm")
    fig.suptitle(f"rig {rig.name!r}: skin model vs measured samples ({result.calibration.actuations_heldout} held out)")
    tmp = path.with_name(f".{path.stem}.tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, path)


def summary(rig: RigConfig, now: datetime | None = None) -> str:
    """One line for ``mannequin status``: the calibration's age and held-out error, or that there is none."""
    cal = rig.calibration
    if cal is None:
        return "model: uncalibrated (mannequin calibrate)"
    try:
        made = datetime.strptime(cal.created, "%Y-%m-%dT%H:%M:%SZ").replace(tzinfo=timezone.utc)
        age_h = ((now or datetime.now(timezone.utc)) - made).total_seconds() / 3600.0
        age = f"{age_h:.1f} h old" if age_h < 48 else f"{age_h / 24:.0f} days old"
    except ValueError:
        age = "age unknown"
    return (f"model: calibrated {cal.created} ({age}), held-out error {cal.heldout_after_mm:.2f} mm "
            f"(uncalibrated {cal.heldout_before_mm:.2f} mm)")


def file_summary(rig: RigConfig, rig_path: str | Path | None) -> str:
    """:func:`summary` of the calibration beside ``rig_path`` as it is now; one that does not load is named."""
    from shared.errors import ConfigError

    try:
        now, _ = current(rig, rig_path)
    except ConfigError as exc:
        return f"model: {exc}"
    return summary(now)


def current(rig: RigConfig, rig_path: str | Path | None) -> tuple[RigConfig, str]:
    """The rig with its calibration file as it is *now* (a service loaded its rig at start; a calibration
    written since applies from the next job) and what changed, "" if nothing; no file means the rig file
    as written. A file that does not load raises ConfigError naming it: what plans on the model is
    refused with it until it is fixed (a model nobody can read is not quietly replaced by another)."""
    from shared.config import DEFAULT_RIG, with_calibration

    path = Path(rig_path) if rig_path else DEFAULT_RIG
    now = with_calibration(msgspec.structs.replace(rig, calibration=None), path)
    if msgspec.to_builtins(now.calibration) == msgspec.to_builtins(rig.calibration):
        return rig, ""
    return now, f"model calibration reloaded: {summary(now)}"


# ---- the shots a calibration was fitted on, and the refit after a job -------------------------------------

MAX_JOB_SHOTS = 30  # a refit keeps the designed sequence and at most this many actuations of recent jobs


def shots_path(rig_path: str | Path) -> Path:
    """``<rig stem>.calibration.shots.npz``: the actuations the calibration beside it was fitted and validated on."""
    return calibration_path(rig_path).with_suffix(".shots.npz")


def save_shots(rig_path: str | Path, fit_shots: list[Shot], heldout: list[Shot]) -> Path:
    """Keep the shots with the calibration (atomically), so that a refit starts from all the data, not one job's."""
    import io

    shots = list(fit_shots) + list(heldout)
    buf = io.BytesIO()
    np.savez_compressed(buf, pressure_kpa=np.array([s.pressure_kpa for s in shots], np.float64),
                        points_m=np.array([s.points_m for s in shots], np.float64),
                        heldout=np.array([False] * len(fit_shots) + [True] * len(heldout)),
                        source=np.array([s.source for s in shots], dtype=str))
    path = shots_path(rig_path)
    write_atomic(path, buf.getvalue())
    return path


def load_shots(rig: RigConfig, rig_path: str | Path) -> tuple[list[Shot], list[Shot]]:
    """(fit, held-out) shots kept beside the rig's calibration; none when there is no file; bad ones refused."""
    path = shots_path(rig_path)
    if not path.is_file():
        return [], []
    try:
        with np.load(path, allow_pickle=False) as z:
            p, pts, held, src = z["pressure_kpa"], z["points_m"], z["heldout"], z["source"]
    except (OSError, ValueError, KeyError) as exc:
        raise CalibrationError(f"{path}: unreadable: {exc}") from None
    n = int(np.prod(rig.roi.sample_grid))
    shots = [Shot(p[i], pts[i], str(src[i])) for i in range(len(p))]
    for s in shots:
        check_shot(rig, s, n)
    return [s for s, h in zip(shots, held) if not h], [s for s, h in zip(shots, held) if h]


def _is_job_shot(s: Shot) -> bool:
    return " actuation " in s.source and not s.source.startswith(("fit ", "held-out "))


def fitted_groups(cal: Calibration | None) -> tuple[str, ...]:
    """The parameter groups a calibration was fitted with (from its uncertainty table), GROUPS without one."""
    if cal is None or not cal.uncertainty:
        return GROUPS
    marks = {"prestretch": "prestretch", "sensors": "gain", "footprints": "dx_mm", "camera": "rot_deg"}
    return tuple(g for g in GROUPS if marks[g] in cal.uncertainty) or GROUPS


def refit_after_job(rig: RigConfig, rig_path: str | Path, run_dir: str | Path, *, groups=None,
                    max_nfev: int = 8, progress: Callable[[str], None] | None = None) -> dict:
    """Refit the calibration with a finished job's log added to the data it was fitted on; adopt it only when it
    predicts the held-out actuations (every third of the job's among them) better than the calibration in use.

    ``rig`` is the rig the job ran with (its calibration, if any, is the one in use). Returns the report's
    ``refit`` entry, also written into the job's result.json: the model's prediction error for the job's first
    planned actuation before and after, the held-out errors, adopted or not and why. Never raises for refused
    data or a failed fit: the entry says why and the calibration in use is untouched.
    """
    from optimizer_service.runlog import RunFolder
    from simulation.world import mannequin_for

    from .model import calibrated_rig

    say = progress or (lambda s: None)
    t0 = time.perf_counter()
    run = RunFolder(run_dir)
    cal = rig.calibration
    entry: dict = {"adopted": False, "calibration": str(calibration_path(rig_path))}
    try:
        n = int(np.prod(rig.roi.sample_grid))
        job = shots_from_run(rig, run_dir, n)
        old_fit, old_held = load_shots(rig, rig_path)
        jf, jh = split_runs(job)
        # the oldest jobs' shots go first once there are too many (the designed sequence stays)
        kept_fit = [s for s in old_fit if not _is_job_shot(s)] + [s for s in old_fit if _is_job_shot(s)][-MAX_JOB_SHOTS:]
        fit_shots, held = kept_fit + jf, old_held + jh
        if len(fit_shots) < 2 or not held:
            raise CalibrationError(f"too little data to refit ({len(fit_shots)} to fit, {len(held)} held out)")
        nodes = cal.nodes if cal is not None else None
        check = tuple(c for c in CANDIDATES if cal is None or c not in cal.dropped)
        say(f"refit: {len(fit_shots)} actuations to fit ({len(jf)} from {run.path.name}), {len(held)} held out")
        res = fit(rig, fit_shots, held, nodes=nodes, groups=groups or fitted_groups(cal), check=check, max_nfev=max_nfev,
                  plant=cal.plant if cal is not None else "", runs=[*(cal.runs if cal is not None else []), str(run_dir)],
                  progress=say)
        base = msgspec.structs.replace(rig, simulation=msgspec.structs.replace(
            rig.simulation, nodes=res.calibration.nodes), calibration=None)
        mask = facing_samples(rig, mannequin_for(calibrated_rig(base)))
        first = job[:1]
        new_rig = msgspec.structs.replace(rig, calibration=res.calibration)
        entry.update(first_actuation_before_mm=heldout_error_of(rig, first, mask),
                     first_actuation_after_mm=heldout_error_of(new_rig, first, mask),
                     heldout_in_use_mm=res.heldout_current_mm, heldout_refit_mm=res.heldout_after_mm,
                     actuations_fit=len(fit_shots), actuations_heldout=len(held), adopted=res.adopt)
        if res.adopt:
            write_calibration(rig_path, res.calibration)
            save_shots(rig_path, fit_shots, held)
            entry["why"] = (f"held-out error {res.heldout_current_mm:.3f} → {res.heldout_after_mm:.3f} mm: "
                            "the next job plans on the refitted model")
        else:
            entry["why"] = (f"not adopted: held-out error {res.heldout_after_mm:.3f} mm is not below "
                            f"{res.heldout_current_mm:.3f} mm of the model in use")
    except MannequinError as exc:  # CalibrationError, a run folder that does not read, a model that fails
        entry["why"] = f"not refitted: {exc}"
    except Exception as exc:  # a bug must not take the job service's thread down: the entry says what happened
        entry["why"] = f"not refitted: internal error: {type(exc).__name__}: {exc}"
    entry["wall_s"] = time.perf_counter() - t0
    try:
        result = run.result() or {}
        run.write_result(result | {"refit": entry})
    except (MannequinError, OSError) as exc:
        entry["why"] += f" (result.json not updated: {exc})"
    first = "" if "first_actuation_before_mm" not in entry else (
        f"; prediction error at the job's first actuation {entry['first_actuation_before_mm']:.3f} mm before, "
        f"{entry['first_actuation_after_mm']:.3f} mm after the refit")
    say(f"refit: {entry['why']}{first}")
    return entry


# ---- acquisition and the command -----------------------------------------------------------------------

class Cancelled(MannequinError):
    """The designed sequence was stopped (Ctrl-C, SIGTERM) before it was complete."""


def acquire(rig: RigConfig, plant, pressures: np.ndarray, tag: str,
            progress: Callable[[str], None] | None = None,
            should_stop: Callable[[], bool] | None = None) -> list[Shot]:
    """Actuate each vector on the plant (settled and scanned), returning the shots; bad scans are refused.

    ``should_stop`` is checked before every actuation; a plant that gives up because of the stop (a wait
    abandoned) is a cancel too, as in ``driver.drive``. The caller brings the rig to rest.
    """
    from optimizer_service.sampling import Sampler

    say = progress or (lambda s: None)
    stop = should_stop or (lambda: False)
    sampler = Sampler(rig.roi)
    shots = []
    for i, a in enumerate(pressures):
        if stop():
            raise Cancelled(f"stopped before {tag} actuation {i + 1}/{len(pressures)}")
        t0 = time.perf_counter()
        try:
            m = plant.actuate(a)
        except MannequinError as exc:
            if stop():
                raise Cancelled(f"stopped during {tag} actuation {i + 1}/{len(pressures)} ({exc})") from None
            raise
        shots.append(shot_from_measurement(rig, sampler, m, f"{tag} actuation {i + 1}"))
        say(f"{tag} {i + 1}/{len(pressures)}: a = {np.round(a, 2).tolist()} kPa, measured "
            f"{np.round(m.pressure_kpa, 2).tolist()} kPa, settled and scanned in {time.perf_counter() - t0:.1f} s")
    return shots


def rig_plant(rig: RigConfig, args, say: Callable[[str], None], should_stop: Callable[[], bool]):
    """The running rig over Zenoh (``mannequin up --rig R``) as a plant: a ``ServicePlant``, so each actuation
    is acknowledged, settled and scanned exactly like a job's. Refuses when the bridge or the scanner is absent,
    or when the optimizer is running a job (two drivers of one rig)."""
    from shared import messages as msg
    from shared.errors import PayloadError, ServiceUnavailable
    from shared.keys import Keys
    from shared.session import (ServiceAbsent, ServiceSession, query_until_routed, services_present,
                                zenoh_config_from_args)

    from .service_plant import ServicePlant, services_missing

    keys = Keys(rig.name)
    ss = ServiceSession("client-calibrate", keys, zenoh_config_from_args(args, rig))
    try:
        missing = services_missing(ss.session, keys, timeout_s=2.0)
        if missing:
            raise ServiceUnavailable(f"rig {rig.name!r}: service(s) not present: {', '.join(missing)} "
                                     f"(is `mannequin up --rig ...` running, is --connect right?)")
        try:  # a new session's first query may find no route yet: asked again, not taken for "no job"
            r = query_until_routed(ss.session, keys.optimizer_status, timeout_s=2.0,
                                   present=lambda: "optimizer" in services_present(ss.session, keys, 1.0))
        except ServiceAbsent:  # no optimizer: no job to collide with
            r = None
        job = {}
        if r is not None and r.ok is not None:
            try:
                job = msg.decode(r.ok.payload.to_bytes(), msg.ServiceStatus).info.get("job") or {}
            except PayloadError:
                pass
        if job.get("state") in ("queued", "running", "paused"):
            raise ServiceUnavailable(f"the optimizer is running job {job.get('job_id')} on rig {rig.name!r}: "
                                     "calibrate once it has ended (or cancel it)")
        plant = ServicePlant(rig, ss, on_wait=lambda why: say(why or "resumed"), should_stop=should_stop)
    except BaseException:
        ss.close()
        raise
    close = plant.close

    def close_all() -> None:
        close()
        ss.close()

    plant.close = close_all
    return plant


def run_sequence(rig: RigConfig, plant, pressures: np.ndarray, n_fit: int, say: Callable[[str], None],
                 should_stop: Callable[[], bool]) -> tuple[list[Shot], list[Shot], str]:
    """The designed sequence on the plant; however it ends, the rig is brought to rest (``driver.rest_plant``,
    vented over Zenoh) and the plant closed. Returns (fit shots, held-out shots, how the rig was left); an
    exception carries the rest in ``exc.rest``."""
    from .driver import NO_REST, rest_plant

    try:
        fit_shots = acquire(rig, plant, pressures[:n_fit], "fit", say, should_stop)
        held = acquire(rig, plant, pressures[n_fit:], "held-out", say, should_stop)
    except BaseException as exc:
        if callable(getattr(plant, "rest", None)):
            say("bringing the rig to rest ...")
        rest = rest_plant(plant)
        if rest != NO_REST:  # a plant that holds pressure: say how it was left, in the error line too
            exc.rest = rest
            say(f"rig {rest}")
        plant.close()
        raise
    rest = rest_plant(plant)
    plant.close()
    return fit_shots, held, rest


def split_runs(shots: list[Shot]) -> tuple[list[Shot], list[Shot]]:
    """Every third logged actuation is held out (deterministic)."""
    return [s for i, s in enumerate(shots) if i % 3 != 2], [s for i, s in enumerate(shots) if i % 3 == 2]


def calibrate_parser():
    import argparse

    from shared.cliargs import int_at_least
    from shared.config import DEFAULT_RIG
    from shared.session import add_zenoh_arguments

    p = argparse.ArgumentParser(
        prog="mannequin calibrate",
        description="Fit the rig's skin model to the rig (bounded least squares of model samples against measured "
                    "samples), validate it on held-out actuations and keep it beside the rig file as "
                    "<rig stem>.calibration.toml when it predicts them better. By default against the running rig "
                    "over Zenoh (mannequin up --rig FILE): each designed actuation is settled and scanned like a "
                    "job's, and the rig is vented at the end. Ctrl-C (SIGTERM, SIGHUP, the output closed) vents the "
                    "rig and leaves any existing calibration as it was (exit 128 + the signal: 130 for Ctrl-C).")
    p.add_argument("--rig", default=str(DEFAULT_RIG), help=RIG_HELP + ": the model to calibrate, and its limits")
    p.add_argument("--plant", default=None,
                   help="'zenoh' (the running rig, the default), 'sim' (in-process simulated rig, the default with "
                        "--plant-rig) or package.module:Class; none with only --from-runs")
    p.add_argument("--plant-rig", metavar="FILE", default=None,
                   help="sim plant: its physics, sensors and camera pose from this rig file")
    p.add_argument("--actuations", type=int_at_least(0), default=None,
                   help="designed actuations to fit on (default: 2k + 1 with a plant, 0 with only --from-runs)")
    p.add_argument("--holdout", type=int_at_least(1), default=None,
                   help="designed actuations held out for validation (default: max(2, actuations // 3))")
    p.add_argument("--from-runs", nargs="+", metavar="DIR", default=[], help="run folders of finished jobs to use")
    p.add_argument("--nodes", type=int_at_least(100), default=None,
                   help="skin mesh resolution of the calibrated model (default: the rig's)")
    p.add_argument("--no-footprints", action="store_true", help="do not fit the chambers' footprint shifts")
    p.add_argument("--max-evals", type=int_at_least(2), default=8, help="least-squares evaluations at most")
    p.add_argument("--no-drop", action="store_true",
                   help="fit the thickness and the opening pressure even when the conditioning check would leave them "
                        "at the model's value (their weak prior still bounds them)")
    p.add_argument("--seed", type=int_at_least(0), default=0, help="seed of the design and of the plant's noise")
    add_zenoh_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    import sys

    from optimizer_service.driver import NO_REST
    from optimizer_service.plant import load_plant
    from shared.config import load_rig
    from shared.lifecycle import OwnerStop

    parser = calibrate_parser()
    args = parser.parse_args(argv)
    say = lambda s: print(f"mannequin calibrate: {s}", flush=True)  # noqa: E731
    untouched = "any existing calibration is left as it was"
    # set-up errors (bad arguments, a rig file that does not load, refused data) are exit 2, before any actuation
    try:
        rig = load_rig(args.rig, calibration=True)
        args.rig = str(Path(args.rig).expanduser().resolve())  # the files kept beside it are printed in full
        spec = args.plant or ("sim" if args.plant_rig else None)
        if args.plant_rig and spec != "sim":
            parser.error("--plant-rig is for the sim plant (an outside plant or the Zenoh rig brings its own physics)")
        use_plant = spec is not None or not args.from_runs
        n_fit = args.actuations if args.actuations is not None else (2 * rig.k + 1 if use_plant else 0)
        if n_fit and not use_plant:
            use_plant = True
        spec = spec or "zenoh"
        n_held = args.holdout if args.holdout is not None else max(2, n_fit // 3)
        keep = calibration_path(args.rig)  # checked before the sequence: a calibration takes many actuations
        if why := writable_folder(keep.parent):
            raise MannequinError(f"--rig {args.rig}: the calibration is kept beside it as {keep}, but {why}; "
                                 "copy the rig file to a folder you can write")
        n_samples = int(np.prod(rig.roi.sample_grid))
        fit_shots, held = [], []
        for d in args.from_runs:
            f, h = split_runs(shots_from_run(rig, d, n_samples))
            fit_shots += f
            held += h
            say(f"{d}: {len(f)} actuations to fit, {len(h)} held out")
        pressures = design(rig, n_fit + n_held, args.seed) if use_plant and n_fit else None
    except CalibrationError as exc:
        print(f"mannequin calibrate: refused: {exc} ({untouched})", file=sys.stderr)
        return 2
    except (MannequinError, ValueError, OSError) as exc:
        print(f"mannequin calibrate: {exc}", file=sys.stderr)
        return 2
    plant_name = ""
    # Ctrl-C, SIGTERM, SIGHUP or the output closed during the sequence: finish the wait, vent, exit 128 + n
    stop = OwnerStop().install()
    should_stop = lambda: stop.check_output() or stop.requested  # noqa: E731
    try:
        if pressures is not None:
            if spec == "zenoh":
                plant_name = f"rig {rig.name!r} over Zenoh"
                plant = rig_plant(rig, args, say, should_stop)
            else:
                options = {"seed": args.seed}
                if spec == "sim" and args.plant_rig:
                    options["plant_rig"] = load_rig(args.plant_rig)
                plant_name = spec + (f" ({Path(args.plant_rig).name})" if args.plant_rig else "")
                plant = load_plant(spec, rig, **options)
            say(f"designed sequence: {n_fit} actuations to fit, {n_held} held out, on {plant_name}")
            f, h, rest = run_sequence(rig, plant, pressures, n_fit, say, should_stop)
            fit_shots += f
            held += h
            if rest != NO_REST:
                say(f"sequence done: rig {rest}")
        # the fit only computes (the rig is at rest): a signal now simply ends it
        if stop.requested:
            raise KeyboardInterrupt
        stop.interrupt = True
        groups = tuple(g for g in GROUPS if not (g == "footprints" and args.no_footprints))
        result = fit(rig, fit_shots, held, nodes=args.nodes, groups=groups, max_nfev=args.max_evals,
                     plant=plant_name, runs=args.from_runs, progress=say,
                     vif_limit=math.inf if args.no_drop else VIF_LIMIT)
    except (Cancelled, KeyboardInterrupt) as exc:
        rest = getattr(exc, "rest", "")
        print(f"mannequin calibrate: cancelled{': rig ' + rest if rest else ''}; {untouched}", file=sys.stderr)
        return stop.exit_code or 130
    except CalibrationError as exc:
        rest = getattr(exc, "rest", "")
        print(f"mannequin calibrate: refused: {exc}{'; rig ' + rest if rest else ''} ({untouched})", file=sys.stderr)
        return 2
    except (MannequinError, OSError) as exc:
        rest = getattr(exc, "rest", "")
        print(f"mannequin calibrate: failed: {exc}{'; rig ' + rest if rest else ''}; {untouched}", file=sys.stderr)
        return 1
    finally:
        stop.uninstall()
    cal = result.calibration
    for name, x, s in zip(result.names, result.x, result.sigma):
        say(f"  {name:24s} {x:9.4f} ± {s:.4f}")
    if cal.dropped:
        say(f"left at the model's value (not identifiable from scans): {', '.join(cal.dropped)}")
    png = calibration_path(args.rig).with_suffix(".png")
    error_figure(result, rig, png)
    if not result.adopt:
        say(f"not adopted: held-out error {result.heldout_after_mm:.3f} mm is not below {result.heldout_current_mm:.3f} "
            f"mm of the model in use; {calibration_path(args.rig)} left as it was (picture: {png})")
        return 1
    path = write_calibration(args.rig, cal)
    save_shots(args.rig, fit_shots, held)  # a refit after a job starts from these
    say(f"held-out error {result.heldout_before_mm:.3f} → {result.heldout_after_mm:.3f} mm "
        f"({result.heldout_before_mm / max(result.heldout_after_mm, 1e-9):.1f}× lower); wrote {path} and {png} "
        f"({result.solves} model solves, {result.wall_s:.0f} s)")
    return 0
