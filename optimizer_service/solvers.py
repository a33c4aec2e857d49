"""The deformation-control solvers (docs/design.md §6): gds, hybrid (HybridDefSolver) and the incremental baseline.

Each solver is a step machine with an ask/tell interface: :meth:`Solver.ask` names the next actuation
(a :class:`Trial`), :meth:`Solver.tell` hands back what the scan of it gave (an :class:`Observation`:
the samples and the measured pressures). The solver never touches a plant, never sleeps and never
talks to Zenoh; :func:`run` is the loop that pairs it with a plant. Because everything a solver
decides follows from the observations it was told, feeding a logged list of observations back
(:func:`replay`) rebuilds its state exactly, without repeating an actuation: that is how a crashed
job resumes.

Every trial lies inside the chamber limits (checked here before it is asked for; plants check again).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Callable, Iterable

import numpy as np

from optimizer_service.objective import Evaluation, Objective
from optimizer_service.plant import LimitError, Plant
from optimizer_service.pose import PoseEstimator
from optimizer_service.sampling import Sampler
from shared.config import OptimizerConfig
from shared.errors import MannequinError
from shared.registry import SOLVERS

# A measured shape replaces the accepted point in a result only when its D is lower by more than this
# share of the accepted point's D (or, for the residual solvers, their noise floor if larger): below it,
# noise and the pose fitted to the accepted point decide, and the result would jump between pressures.
BEST_TIE_FRACTION = 0.02


class ReplayMismatch(MannequinError):
    """A logged actuation differs from what the solver asks for while replaying: the log is not its own."""


@dataclass(frozen=True)
class SolverOptions:
    """Parameters of the solvers; defaults from the rig's [optimizer] section (see shared.config)."""

    delta_kpa: float = 1.0  # forward-difference step Δ
    broyden_lambda: float = 0.1
    tau: float = 0.01
    max_steps: int = 25  # i_max: GDS steps + Broyden steps
    cond_max: float = 1e6
    line_step_kpa: float = 4.0  # first line-search step (largest pressure change), then adapted
    min_step_kpa: float = 0.125  # the line search gives up below this
    response_min_mm: float = 1.0  # a probe moving its region's samples less than this saw no response
    incremental_step: float = 1.0  # baseline step, in units of Δ
    icp: bool = True  # re-estimate the pose before every GDS step (ablation: False)
    broyden: bool = True  # hybrid only (ablation)
    align: str = "auto"  # initial alignment: auto | given | coarse (see PoseEstimator.coarse_align)
    max_actuations: int = 0  # actuation budget (0: none)
    probe_kpa: float = 2.0  # lm: forward-difference probe per chamber
    model_step_kpa: float = 0.25  # model: finite-difference step on the skin model
    plan_iters: int = 12  # model: Gauss-Newton iterations of the first plan (on the model, no actuation)
    replan_iters: int = 3  # model: iterations of each corrected re-plan

    @classmethod
    def from_config(cls, cfg: OptimizerConfig, **overrides) -> "SolverOptions":
        base = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cls) if hasattr(cfg, f.name)}
        base.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**base)


@dataclass(frozen=True)
class Trial:
    """An actuation the solver wants: pressures (kPa), why ("base", "probe", "line", "broyden", ...)."""

    a_kpa: np.ndarray
    kind: str
    step: int


@dataclass(frozen=True)
class Observation:
    """The scan-derived values of one actuation: samples (n, 3), their normals, measured pressures."""

    points_m: np.ndarray
    normals: np.ndarray
    pressure_kpa: np.ndarray
    noise_mm: float = float("nan")  # per-axis noise of the samples, from two halves of the scan (see observe)
    # the samples (and normals) of a second capture at the same setpoint (see observe), or None
    repeat_points_m: np.ndarray | None = None
    repeat_normals: np.ndarray | None = None


@dataclass(frozen=True)
class Record:
    """One actuation in a solver's history (D, d and errors under the pose at the time)."""

    actuation: int  # 1-based
    step: int
    kind: str
    a_kpa: np.ndarray
    obs: Observation
    D: float
    d: np.ndarray
    mean_err_mm: float
    max_err_mm: float
    pose: np.ndarray


class BudgetUsed(Exception):
    """The actuation budget is spent: raised inside a step machine, it ends the solve (see ``_advance``)."""


def pinv_guarded(jac: np.ndarray, cond_max: float) -> np.ndarray:
    """Pseudo-inverse by SVD; singular values below s_max / cond_max are treated as zero."""
    u, s, vt = np.linalg.svd(jac)
    if s.size == 0 or s[0] <= 0:
        return np.zeros(jac.T.shape)
    keep = s >= s[0] / cond_max
    inv = np.where(keep, 1.0 / np.where(keep, s, 1.0), 0.0)
    return (vt.T * inv) @ u.T


def broyden_inverse_update(h: np.ndarray, da: np.ndarray, dd: np.ndarray) -> np.ndarray:
    """Good-Broyden rank-one update of the inverse Jacobian: H ← H + (Δa − HΔd) Δaᵀ H / (Δaᵀ H Δd).

    Satisfies the secant condition H_new Δd = Δa; a near-zero denominator leaves H unchanged.
    """
    hdd = h @ dd
    denom = float(da @ hdd)
    if abs(denom) <= 1e-12 * np.linalg.norm(da) * np.linalg.norm(hdd) or denom == 0.0:
        return h
    return h + np.outer(da - hdd, da @ h) / denom


class Solver:
    """Base: the ask/tell machinery, measuring, re-posing and the result."""

    name = "base"
    # whether observe() measures the samples' noise for this solver (two more samplings per scan)
    measures_noise = False

    def __init__(self, objective: Objective, pose: PoseEstimator, min_kpa, max_kpa, initial_kpa,
                 options: SolverOptions = SolverOptions()) -> None:
        self.objective = objective
        self.pose = pose
        self.lo = np.asarray(min_kpa, np.float64)
        self.hi = np.asarray(max_kpa, np.float64)
        a0 = np.asarray(initial_kpa, np.float64)
        if a0.shape != self.lo.shape or np.any(a0 < self.lo) or np.any(a0 > self.hi) or not np.all(np.isfinite(a0)):
            raise LimitError(f"initial pressures {a0.tolist()} are outside the limits "
                             f"[{self.lo.tolist()}, {self.hi.tolist()}] kPa")
        self.a0 = a0
        self.options = options
        self.history: list[Record] = []
        self.steps = 0
        self.broyden_steps = 0
        self.reason = ""
        self.base: Record | None = None  # current accepted point
        self.base_eval: Evaluation | None = None
        self._t_last = options.line_step_kpa  # line-search start, adapted to the last accepted step
        self._delta = options.delta_kpa  # probe step; halved (down to Δ/4) when a step finds no descent
        self._flat_shift = False  # the last GDS step moved through a flat (unresponsive) pressure range
        self._gen = self._run()
        # Work between actuations that can take long (the model solver's planning) asks this whether a
        # stop was requested; driver.drive sets it to its should_stop.
        self.interrupt: Callable[[], bool] = lambda: False
        self._pending: Trial | None = None
        self._started = False
        self.done = False

    @property
    def k(self) -> int:
        return len(self.lo)

    # ---- ask / tell ------------------------------------------------------------------------------
    def ask(self) -> Trial | None:
        """The next actuation to perform, or None when the solver has finished."""
        if not self._started:
            self._started = True
            self._advance(None)
        return self._pending

    def tell(self, obs: Observation) -> Record:
        """Hand back the observation of the trial from :meth:`ask`; returns its history record."""
        if self._pending is None:
            raise RuntimeError("tell() without a pending trial")
        self._advance(obs)
        return self.history[-1]

    def _advance(self, obs: Observation | None) -> None:
        try:
            self._pending = next(self._gen) if obs is None else self._gen.send(obs)
        except StopIteration:
            self._pending, self.done = None, True
        except BudgetUsed:
            self._pending, self.done = None, True
            self.reason = self.reason or f"actuation budget of {self.options.max_actuations} used"

    # ---- helpers for the step machines -------------------------------------------------------------
    def _measure(self, a_kpa: np.ndarray, kind: str, before_evaluation: Callable | None = None):
        """Generator: ask for ``a_kpa``, evaluate what comes back under the current pose, keep the record.

        ``before_evaluation(obs)`` runs first (the initial alignment needs the first scan).
        """
        a = np.asarray(a_kpa, np.float64)
        if np.any(a < self.lo) or np.any(a > self.hi) or not np.all(np.isfinite(a)):
            raise LimitError(f"solver {self.name} produced a trial outside the limits: {a.tolist()}")
        if self.options.max_actuations and len(self.history) >= self.options.max_actuations:
            raise BudgetUsed
        obs = yield Trial(a.copy(), kind, self.steps)
        if before_evaluation is not None:
            before_evaluation(obs)
        ev = self.objective.evaluate(obs.points_m, obs.normals, self.pose.pose)
        rec = Record(actuation=len(self.history) + 1, step=self.steps, kind=kind, a_kpa=a.copy(), obs=obs,
                     D=ev.D, d=ev.d, mean_err_mm=ev.mean_err_mm, max_err_mm=ev.max_err_mm, pose=self.pose.pose.copy())
        self.history.append(rec)
        return rec

    def _evaluate(self, rec: Record) -> Evaluation:
        return self.objective.evaluate(rec.obs.points_m, rec.obs.normals, self.pose.pose)

    def _accept(self, rec: Record, ev: Evaluation | None = None) -> None:
        self.base = rec
        self.base_eval = ev or self._evaluate(rec)

    def _start(self):
        """Generator: measure the initial point and align the target to it."""
        def align(obs: Observation) -> None:
            if self.options.align != "given":
                self.pose.coarse_align(obs.points_m, rule=self.options.align)
            self.objective.restrict_to_target(self.pose.pose)

        rec = yield from self._measure(self.a0, "base", before_evaluation=align)
        self._accept(rec)

    def _repose(self) -> None:
        if self.options.icp and self.pose.mode != "fixed":
            self.pose.update(self.base.obs.points_m[self.objective.mask])
            self._accept(self.base)

    def _responded(self, base: Record, probe: Record, chamber: int) -> bool:
        """Did the probe move the samples of this chamber's region measurably (not a flat response)?

        The threshold scales with the probe's size: response_min_mm is for a change of Δ.
        """
        region = self.objective.weights[:, chamber] > 0
        disp = np.linalg.norm(probe.obs.points_m - base.obs.points_m, axis=1)
        dp = float(np.max(np.abs(probe.a_kpa - base.a_kpa)))
        return float(disp[region].mean()) * 1000.0 > self.options.response_min_mm * min(1.0, dp / self.options.delta_kpa)

    def _max_step(self, a: np.ndarray, s: np.ndarray) -> float:
        """Largest t with lo <= a + t·s <= hi."""
        t = math.inf
        for ai, si, lo, hi in zip(a, s, self.lo, self.hi):
            if si > 0:
                t = min(t, (hi - ai) / si)
            elif si < 0:
                t = min(t, (lo - ai) / si)
        return max(t, 0.0)

    def _inside(self, a: np.ndarray) -> np.ndarray:
        """Round-off guard only: trials are computed to lie inside; this removes 1e-15 excursions."""
        return np.minimum(np.maximum(a, self.lo), self.hi)

    # ---- a GDS step ---------------------------------------------------------------------------
    def _gds_step(self):
        """Generator: forward differences (k probes, growing through flat response), then a bounded line search.

        Returns (improved, jacobian of d). The best point seen in the step becomes the new base.
        """
        base, ev0 = self.base, self.base_eval
        d_entry = ev0.D
        jac = np.zeros((self.objective.k, self.k))
        grad = np.zeros(self.k)
        best, best_ev = None, None
        self._flat_shift = False
        for i in range(self.k):
            while True:
                a = base.a_kpa
                h = self._delta
                if a[i] + h <= self.hi[i]:
                    hs = h
                elif a[i] - h >= self.lo[i]:
                    hs = -h
                else:  # the chamber's range is narrower than the probe: use what is left
                    hs = self.hi[i] - a[i] if self.hi[i] - a[i] >= a[i] - self.lo[i] else self.lo[i] - a[i]
                if hs == 0.0:
                    break
                ap = a.copy()
                ap[i] += hs
                rec = yield from self._measure(self._inside(ap), "probe")
                ev = self._evaluate(rec)
                if best is None or ev.D < best_ev.D:
                    best, best_ev = rec, ev
                # A flat response (pre-tensioned skin below its opening pressure) is no gradient, and
                # no reason to stop: the probe point is as good as the base, so move the base there
                # and probe again from it, until the skin lifts (then the difference is over Δ at the onset).
                if hs > 0 and not self._responded(base, rec, i) and rec.a_kpa[i] < self.hi[i]:
                    base, ev0 = rec, ev
                    self._flat_shift = True
                    continue
                break
            if hs != 0.0:
                jac[:, i] = (ev.d - ev0.d) / hs
                grad[i] = (ev.D - ev0.D) / hs
        if self._flat_shift:
            self._accept(base, ev0)
        a = base.a_kpa
        s = -grad
        # Do not push against a limit the point already sits on.
        s[(a >= self.hi) & (s > 0)] = 0.0
        s[(a <= self.lo) & (s < 0)] = 0.0
        if not np.any(s):
            self._take_best(best, best_ev)
            return self.base_eval.D < d_entry, jac
        s = s / np.max(np.abs(s))
        t_max = self._max_step(a, s)
        t = min(self._t_last, t_max)
        found = None
        if t > 0:
            rec = yield from self._measure(self._inside(a + t * s), "line")
            ev = self._evaluate(rec)
            if ev.D < ev0.D:
                found = (t, rec, ev)
                while t < t_max:
                    t2 = min(2.0 * t, t_max)
                    rec = yield from self._measure(self._inside(a + t2 * s), "line")
                    ev = self._evaluate(rec)
                    if ev.D >= found[2].D:
                        break
                    t, found = t2, (t2, rec, ev)
            else:
                while t / 2.0 >= self.options.min_step_kpa:
                    t /= 2.0
                    rec = yield from self._measure(self._inside(a + t * s), "line")
                    ev = self._evaluate(rec)
                    if ev.D < ev0.D:
                        found = (t, rec, ev)
                        break
        if found is not None:
            self._t_last = max(found[0], self.options.min_step_kpa)
            if best is None or found[2].D <= best_ev.D:
                best, best_ev = found[1], found[2]
        self._take_best(best, best_ev)
        return self.base_eval.D < d_entry, jac

    def _take_best(self, rec: Record | None, ev: Evaluation | None) -> bool:
        if rec is not None and ev.D < self.base_eval.D:
            self._accept(rec, ev)
            return True
        return False

    def _converged(self, d_prev: float) -> bool:
        d_new = self.base_eval.D
        return d_new > 0 and abs(d_prev - d_new) / d_new <= self.options.tau

    def _run(self):
        raise NotImplementedError
        yield  # pragma: no cover

    # ---- result ------------------------------------------------------------------------------
    def _tie_mm2(self, ev: Evaluation) -> float:
        """Two shapes whose D differ by less than this are a tie (scan noise, the pose fitted to one)."""
        return BEST_TIE_FRACTION * ev.D

    def _best_measured(self) -> tuple[Record, Evaluation]:
        """The accepted point, or a measured one that came clearly closer under the final pose: a stop
        (the budget, Ctrl-C) can cut a solver off with a better probe not yet taken up, and what a solve
        reports is the best shape the rig showed. A tie keeps the accepted point."""
        best, best_ev = self.base, self.base_eval
        bar = best_ev.D - self._tie_mm2(best_ev)
        for rec in self.history:
            if rec is not self.base:
                ev = self._evaluate(rec)
                if ev.D < min(bar, best_ev.D):
                    best, best_ev = rec, ev
        return best, best_ev

    def result(self) -> "SolveResult":
        if self.base is None:
            raise RuntimeError("the solver has not measured anything yet")
        best, ev = self._best_measured()
        given = self.objective.evaluate(best.obs.points_m, best.obs.normals, np.eye(4))
        return SolveResult(solver=self.name, a_opt_kpa=best.a_kpa.copy(), evaluation=ev,
                           given_frame=given, pose=self.pose.pose.copy(), pose_mode=self.pose.mode,
                           pose_bound_hit=bool(self.pose.bound_hit), steps=self.steps,
                           broyden_steps=self.broyden_steps, actuations=len(self.history),
                           history=list(self.history), reason=self.reason, icp=list(self.pose.history),
                           best=best)


class GdsSolver(Solver):
    """Plain gradient descent: ICP, GDS step, stop at |ΔD|/D <= τ or after i_max steps."""

    name = "gds"
    use_broyden = False

    def _run(self):
        yield from self._start()
        while self.steps < self.options.max_steps:
            if self.steps:
                # ICP after every descent step; not before the first one, where a flat, unpressurised
                # skin would drag a bounded pose to its bound for nothing.
                self._repose()
            d_prev = self.base_eval.D
            self.steps += 1
            improved, jac = yield from self._gds_step()
            if not improved:
                # Forward differences over Δ see the curvature of a narrow valley as slope; a finer
                # probe (still well above scan noise) often finds the way on.
                if self._delta / 2 >= self.options.delta_kpa / 4 - 1e-12:
                    self._delta /= 2
                    continue
                self.reason = "no descent along the gradient (line search exhausted)"
                return
            if self._converged(d_prev):
                self.reason = f"converged: |ΔD|/D <= τ = {self.options.tau:g}"
                return
            if self.use_broyden and self.options.broyden:
                yield from self._broyden(jac)
        self.reason = self.reason or f"step limit i_max = {self.options.max_steps} reached"

    def _broyden(self, jac: np.ndarray):
        """Generator: a ← a − λ J⁻¹ d while D keeps falling (one actuation each), rank-one updates of J⁻¹."""
        h = pinv_guarded(jac, self.options.cond_max)
        while self.steps < self.options.max_steps:
            a = self.base.a_kpa
            step = -self.options.broyden_lambda * (h @ self.base_eval.d)
            # A chamber at a limit that the step pushes further out stays put; the others still move.
            step[((a >= self.hi) & (step > 0)) | ((a <= self.lo) & (step < 0))] = 0.0
            if not np.any(step):
                return
            frac = min(1.0, self._max_step(a, step))  # keep the whole trial inside the limits
            if frac * np.max(np.abs(step)) < 1e-6:
                return
            self.steps += 1
            self.broyden_steps += 1
            rec = yield from self._measure(self._inside(a + frac * step), "broyden")
            ev = self._evaluate(rec)
            if ev.D >= self.base_eval.D:
                return  # D rose: keep the last good a, next a GDS step
            h = broyden_inverse_update(h, rec.a_kpa - a, ev.d - self.base_eval.d)
            self._accept(rec, ev)


class HybridSolver(GdsSolver):
    """HybridDefSolver: ICP → GDS step → τ test → Broyden steps while D falls → repeat."""

    name = "hybrid"
    use_broyden = True


class IncrementalSolver(Solver):
    """Conventional baseline: per chamber, step by s = incremental_step·Δ where that region's error falls.

    Fixed pose (the initial alignment). A step that the skin does not respond to (flat, below the
    opening pressure) is taken upwards anyway, so the baseline does not stall at zero pressure.
    """

    name = "incremental"

    def _run(self):
        yield from self._start()
        s = self.options.incremental_step * self.options.delta_kpa
        direction = np.ones(self.k)
        while self.steps < self.options.max_steps:
            self.steps += 1
            moved = False
            for i in range(self.k):
                for sign in (direction[i], -direction[i]):
                    a = self.base.a_kpa.copy()
                    target = min(max(a[i] + sign * s, self.lo[i]), self.hi[i])
                    if target == a[i]:
                        continue
                    a[i] = target
                    rec = yield from self._measure(a, "incremental")
                    ev = self._evaluate(rec)
                    flat = not self._responded(self.base, rec, i)
                    if ev.d[i] < self.base_eval.d[i] and not flat or (flat and sign > 0):
                        self._accept(rec, ev)
                        direction[i] = sign
                        moved = True
                        break
            if not moved:
                self.reason = "no chamber step reduces its region error"
                return
        self.reason = f"step limit {self.options.max_steps} reached"


def make_solver(name: str, objective: Objective, pose: PoseEstimator, min_kpa, max_kpa, initial_kpa,
                options: SolverOptions, predictor=None) -> Solver:
    """A solver by name (shared.registry.SOLVERS). The incremental baseline keeps the pose fixed;
    ``model`` needs ``predictor``, the rig's skin model (optimizer_service.model.SkinPredictor)."""
    classes = solver_classes()
    if name not in classes:
        raise ValueError(f"solver {name!r} is not one of {', '.join(SOLVERS)}")
    if name == "incremental":
        options = dataclasses.replace(options, icp=False)
    extra = {"predictor": predictor} if name == "model" else {}
    return classes[name](objective, pose, min_kpa, max_kpa, initial_kpa, options, **extra)


def solver_classes() -> dict[str, type]:
    """Name → class for every solver of shared.registry (a test checks the two lists agree)."""
    from optimizer_service.residual import LmSolver, ModelSolver

    return {c.name: c for c in (ModelSolver, LmSolver, HybridSolver, GdsSolver, IncrementalSolver)}


@dataclass
class SolveResult:
    """What a solve ends with: the best pressures, errors under the estimated and the given pose, history."""

    solver: str
    a_opt_kpa: np.ndarray
    evaluation: Evaluation
    given_frame: Evaluation
    pose: np.ndarray
    pose_mode: str
    pose_bound_hit: bool
    steps: int
    broyden_steps: int
    actuations: int
    history: list[Record]
    reason: str
    icp: list = field(default_factory=list)
    best: Record | None = None  # the record of a_opt (its samples are the final surface)
    extra: dict = field(default_factory=dict)  # solver-specific figures (noise floor, model solves, predictions)

    @property
    def D(self) -> float:
        return self.evaluation.D

    @property
    def mean_err_mm(self) -> float:
        return self.evaluation.mean_err_mm

    @property
    def max_err_mm(self) -> float:
        return self.evaluation.max_err_mm


def observe(sampler: Sampler, measurement, noise: bool = True) -> Observation:
    """A plant's measurement → the solver's observation (samples, measured pressures, sample noise).

    The noise of the samples is measured, not assumed: the scan's points are split at random (seeded)
    into two halves, each half is sampled on its own, and the spread of the differences (robust: MAD)
    gives the per-axis noise of a sample from the whole scan (each half has twice its variance). That
    split shares the scan's holes and flanks, so it cannot see them; a second capture at the same
    setpoint (``measurement.repeat_points_m``) is sampled too, and the solvers take the scatter of D
    between the two captures as the noise of their stop and acceptance rules.
    """
    pts = np.asarray(measurement.points_m, np.float64)
    s = sampler.sample(pts, measurement.normals)
    sigma = float("nan")
    again = None
    repeat = getattr(measurement, "repeat_points_m", None)
    if noise and repeat is not None:
        try:
            again = sampler.sample(np.asarray(repeat, np.float64), getattr(measurement, "repeat_normals", None))
        except MannequinError:
            again = None  # a capture too thin to sample: no scatter from this actuation
    if noise:
        half = np.random.default_rng(12345).random(len(pts)) < 0.5
        try:
            s1, s2 = sampler.sample(pts[half]), sampler.sample(pts[~half])
            both = s1.projected & s2.projected
            if both.sum() >= 10:
                diff = (s1.points_m[both] - s2.points_m[both])[:, 2] * 1000.0
                sigma = float(1.4826 * np.median(np.abs(diff - np.median(diff))) / 2.0)
        except MannequinError:
            pass  # too few points for halves: the noise stays unknown (nan), solvers then use no floor
    return Observation(s.points_m, s.normals, np.asarray(measurement.pressure_kpa, np.float64), sigma,
                       None if again is None else again.points_m, None if again is None else again.normals)


def run(solver: Solver, plant: Plant, sampler: Sampler, on_record: Callable[[Record], None] | None = None,
        should_stop: Callable[[], bool] | None = None) -> SolveResult:
    """Drive a solver against a plant until it finishes (or ``should_stop()``); returns its result."""
    while (trial := solver.ask()) is not None:
        if should_stop is not None and should_stop():
            solver.reason = "stopped"
            break
        rec = solver.tell(observe(sampler, plant.actuate(trial.a_kpa), noise=solver.measures_noise))
        if on_record is not None:
            on_record(rec)
    return solver.result()


def replay(solver: Solver, log: Iterable[tuple[np.ndarray, Observation]], atol_kpa: float = 1e-6) -> int:
    """Feed logged (a_kpa, observation) pairs back into a fresh solver; returns how many were replayed.

    Afterwards ``solver.ask()`` names the first actuation the log does not hold. Raises
    :class:`ReplayMismatch` if the solver asks for something else than the log did (another target,
    other options, or a log from another solver).
    """
    n = 0
    for a_logged, obs in log:
        trial = solver.ask()
        if trial is None:
            raise ReplayMismatch(f"log holds more actuations than the solver asks for (stopped after {n})")
        if not np.allclose(trial.a_kpa, a_logged, atol=atol_kpa, rtol=0):
            raise ReplayMismatch(f"actuation {n + 1}: solver asks for {np.round(trial.a_kpa, 6).tolist()} kPa, "
                                 f"log holds {np.round(np.asarray(a_logged), 6).tolist()} kPa")
        solver.tell(obs)
        n += 1
    return n


def setup_solver(rig, target_mesh, *, solver: str | None = None, pose_mode: str | None = None,
                 initial_kpa=None, predictor=None, **overrides) -> tuple[Solver, Sampler]:
    """Everything a solve needs from a rig and a target mesh: (solver, sampler), defaults from ``rig.optimizer``.

    ``overrides`` are :class:`SolverOptions` fields (``None`` keeps the rig's value). ``model`` plans on
    ``predictor`` (default: the rig file's own skin model).
    """
    from optimizer_service.objective import Target

    cfg = rig.optimizer
    name = solver or cfg.solver
    sampler = Sampler(rig.roi)
    target = Target(target_mesh)
    objective = Objective(target, rig.chambers, sampler.grid_uv, cfg.normal_weight,
                          grid_xy_m=rig.roi.from_uv(sampler.grid_uv))
    pose = PoseEstimator.for_target(target, mode=pose_mode or cfg.pose_mode, bound_deg=cfg.pose_bound_deg,
                                    bound_mm=cfg.pose_bound_mm)
    a0 = np.zeros(rig.k) if initial_kpa is None else np.asarray(initial_kpa, np.float64)
    options = SolverOptions.from_config(cfg, **overrides)
    if name == "model" and predictor is None:
        from optimizer_service.model import SkinPredictor

        # built when the solver first runs (in the job's thread), not while a request waits for its reply
        predictor = lambda: SkinPredictor.for_rig(rig)  # noqa: E731  (calibrated when the rig has a calibration)
    return make_solver(name, objective, pose, rig.min_kpa(), rig.max_kpa(), a0, options, predictor), sampler
