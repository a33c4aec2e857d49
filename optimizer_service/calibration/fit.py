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
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

import msgspec
import numpy as np

from shared.config import Calibration, RigConfig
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
    from optimizer_service.core.sampling import SamplingError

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
    """Every scanned actuation of a finished job's run folder (an open-loop job's unscanned one logs the model's
    prediction, not a measurement: left out); a log from another rig is refused."""
    from optimizer_service.jobs.runlog import RunFolder
    from optimizer_service.solvers.openloop import OPEN_LOOP_KIND

    run = RunFolder(path)
    logged_rig = run.rig()
    if logged_rig.name != rig.name or logged_rig.chamber_names != rig.chamber_names:
        raise CalibrationError(f"{path}: log from another rig ({logged_rig.name!r}, chambers "
                               f"{logged_rig.chamber_names}; this rig is {rig.name!r}, {rig.chamber_names})")
    if msgspec.to_builtins(logged_rig.roi) != msgspec.to_builtins(rig.roi):
        raise CalibrationError(f"{path}: log from another rig (its [roi] differs, its samples lie elsewhere)")
    shots = []
    for act in run.actuations():
        if act.kind == OPEN_LOOP_KIND:
            continue
        shot = Shot(act.obs.pressure_kpa, act.obs.points_m, f"{path} actuation {act.actuation}")
        check_shot(rig, shot, n_samples)
        shots.append(shot)
    if not shots:
        raise CalibrationError(f"{path}: the log holds no scanned actuation")
    return shots


def split_runs(shots: list[Shot]) -> tuple[list[Shot], list[Shot]]:
    """Every third logged actuation is held out (deterministic)."""
    return [s for i, s in enumerate(shots) if i % 3 != 2], [s for i, s in enumerate(shots) if i % 3 == 2]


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
        from optimizer_service.skinmodel.predictor import SkinPredictor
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
                from optimizer_service.skinmodel.predictor import shifted_footprint_uv

                specs = tuple(ChamberSpec(c.name, tuple(map(tuple, shifted_footprint_uv(c.polygon_uv, shift, self.rig.roi))))
                              for c, shift in zip(m.chambers, shifts_mm))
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
            skin.warm_start(*warm)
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
        return self.pred.cloud(nodes_m, self.pred.skin.triangles)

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

    from optimizer_service.core.sampling import sample_grid_uv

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
    n_samples = rig.roi.n_samples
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
    from optimizer_service.skinmodel.predictor import SkinPredictor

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
