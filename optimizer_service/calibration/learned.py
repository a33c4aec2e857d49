"""Learn the skin model's remaining error from calibration shots (``skinmodel.learned``), validate it on held-out
actuations, and keep the model in use unless the new one predicts them better; relearn it after each job with the
job's settled scans added (``refit_correction_after_job``).

Beside the rig file: ``<rig stem>.correction.npz`` (the correction) and ``<rig stem>.correction.shots.npz`` (the
actuations it was learned and validated on, with the physics' samples there, so that a refit solves the physics
only at the job's new actuations)."""

from __future__ import annotations

import io
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

import numpy as np

from shared.config import correction_path
from shared.files import write_atomic
from shared.units import MM_PER_M
from optimizer_service.calibration.fit import CalibrationError, Shot, check_shot, mean_error_mm, shots_from_run, split_runs
from optimizer_service.calibration.store import MAX_JOB_SHOTS, adoption, is_job_shot, kept_by_refit, record_refit
from optimizer_service.skinmodel.learned import DEFAULT_KIND, Correction, CorrectionError, learn, load_correction, model_key, save_correction


@dataclass
class CorrectionFit:
    """A learned correction before it is adopted: its held-out error beside the physics' and the model in use's."""

    correction: Correction
    heldout_physics_mm: float  # the physics alone
    heldout_after_mm: float  # the physics with this correction
    heldout_current_mm: float  # the model in use (the physics when no correction is)
    cpu_s: float  # of learning (the physics' solves not counted: the caller made them)
    current: Correction | None = None  # the correction in use when it was fitted

    @property
    def adopt(self) -> bool:
        return bool(np.isfinite(self.heldout_after_mm) and self.heldout_after_mm < self.heldout_current_mm)

    @property
    def chosen(self) -> Correction | None:
        """What to plan on from now: the new correction if it predicts the held-out actuations better than the
        one in use, else the one in use (None: the physics alone)."""
        return self.correction if self.adopt else self.current


def physics_points(physics, shots: list[Shot]) -> np.ndarray:
    """(N, n, 3) m: the physics' samples at each shot's measured pressures."""
    return np.array([physics.predict(s.pressure_kpa).points_m for s in shots])


def corrected_points(correction: Correction | None, physics_m: np.ndarray, shots: list[Shot]) -> np.ndarray:
    """(N, n, 3) m: the physics' samples moved by ``correction`` (unchanged without one)."""
    if correction is None:
        return physics_m
    return physics_m + np.array([correction.mean_mm(s.pressure_kpa, p) for s, p in zip(shots, physics_m)]) / MM_PER_M


def fit_correction(fit_shots: list[Shot], heldout: list[Shot], fit_physics_m: np.ndarray, held_physics_m: np.ndarray,
                   mask: np.ndarray, lo_kpa, hi_kpa, *, kind: str = DEFAULT_KIND, current: Correction | None = None,
                   meta: dict | None = None) -> CorrectionFit:
    """Learn a correction from ``fit_shots`` (the physics' samples there: ``fit_physics_m``) on the counted samples
    ``mask``; its held-out error, the physics', and that of ``current`` (the correction in use, if any, learned on
    the same physics), which it must beat to be ``chosen``."""
    if len(fit_shots) < 2 or not heldout:
        raise CalibrationError(f"need at least 2 actuations to learn from and 1 held out, have {len(fit_shots)} "
                               f"and {len(heldout)}")
    t0 = time.process_time()
    residual_mm = (np.array([s.points_m for s in fit_shots]) - fit_physics_m) * MM_PER_M
    try:
        corr = learn([s.pressure_kpa for s in fit_shots], residual_mm, lo_kpa, hi_kpa, kind=kind,
                     weights=np.asarray(mask, np.float64), physics_m=fit_physics_m, meta=dict(meta or {}, actuations_fit=len(fit_shots)))
    except CorrectionError as exc:
        raise CalibrationError(f"learned correction: {exc}") from None
    cpu_s = time.process_time() - t0
    physics, _ = mean_error_mm(held_physics_m, heldout, mask)
    after, _ = mean_error_mm(corrected_points(corr, held_physics_m, heldout), heldout, mask)
    in_use = physics if current is None else mean_error_mm(corrected_points(current, held_physics_m, heldout),
                                                           heldout, mask)[0]
    corr.meta.update(actuations_heldout=len(heldout), heldout_physics_mm=physics, heldout_mm=after)
    return CorrectionFit(corr, physics, after, in_use, cpu_s, current)


def learn_beside(rig, rig_path, fit_shots: list[Shot], heldout: list[Shot], *, kind: str = DEFAULT_KIND, plant: str = "",
                 previous: bool = True, progress=None) -> CorrectionFit:
    """Learn the correction of the model ``rig`` plans on (``SkinPredictor.for_rig``: its calibration, if any) from
    the shots, validate it on ``heldout`` against the correction beside ``rig_path`` when that one applies to this
    model (else against the physics alone), and write it there (``<rig stem>.correction.npz``, atomically) only
    when it predicts them better. ``previous``: with the actuations kept beside the correction too (earlier
    calibrations' and jobs', ``load_correction_shots``; their physics solved again if it was another model's).
    One physics solve per new shot."""
    from optimizer_service.skinmodel.predictor import SkinPredictor

    say = progress or (lambda s: None)
    physics = SkinPredictor.for_rig(rig)
    mask = counted_samples(rig)
    try:
        current, note = load_correction(rig)
    except CorrectionError as exc:  # unreadable: the new one, if better than the physics, replaces it
        current, note = None, f"{exc}: replaced if the new one predicts better than the physics"
    if note:
        say(note)
    t0 = time.process_time()
    fit_m, held_m = physics_points(physics, fit_shots), physics_points(physics, heldout)
    meta = {"model": model_key(rig), "kind": kind, "plant": plant, "created": _now()}
    if previous:
        try:
            kept = load_correction_shots(rig, rig_path)
        except CalibrationError as exc:
            kept = None
            say(f"{exc}: learning from this sequence alone")
        if kept is not None:
            same = kept.model == meta["model"]
            new = fit_shots + heldout
            kf, kfm = _unseen(kept.fit, kept.fit_physics_m if same else None, new, physics)
            kh, khm = _unseen(kept.heldout, kept.held_physics_m if same else None, new, physics)
            say(f"with {len(kf)} + {len(kh)} held-out actuations kept from earlier calibrations and jobs"
                + ("" if same else " (another model's: its physics solved again)"))
            fit_shots, fit_m = _recent(kf + fit_shots, np.concatenate([kfm, fit_m]))
            heldout, held_m = _recent(kh + heldout, np.concatenate([khm, held_m]))
    solve_s = time.process_time() - t0
    res = fit_correction(fit_shots, heldout, fit_m, held_m, mask, rig.min_kpa(), rig.max_kpa(), kind=kind,
                         current=current, meta=meta)
    what = "the correction in use" if current is not None else "the physics alone"
    say(f"learned correction ({kind}, {len(fit_shots)} actuations, {res.cpu_s:.2f} s CPU + {len(fit_shots) + len(heldout)} "
        f"physics solves {solve_s:.0f} s): held-out error {res.heldout_physics_mm:.3f} mm physics alone → "
        f"{res.heldout_after_mm:.3f} mm corrected" + (f", {res.heldout_current_mm:.3f} mm {what}" if current else ""))
    if res.adopt:
        save_correction_shots(rig_path, fit_shots, heldout, fit_m, held_m, meta["model"])
        say(f"wrote {save_correction(rig_path, res.correction)}: the model plans on it from the next job")
    else:
        say(f"learned correction not adopted: {res.heldout_after_mm:.3f} mm is not below {res.heldout_current_mm:.3f} mm "
            f"of {what}")
    return res


def _now() -> str:
    return datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def counted_samples(rig) -> np.ndarray:
    """(n,) bool: the samples a correction is learned and scored on (where the core faces the scanner)."""
    from optimizer_service.calibration.fit import facing_samples
    from optimizer_service.skinmodel.predictor import calibrated_rig
    from simulation.world import mannequin_for

    return facing_samples(rig, mannequin_for(calibrated_rig(rig)))


# ---- the data a correction was learned on, beside it ------------------------------------------------------

def correction_shots_path(rig_path: str | Path) -> Path:
    """``<rig stem>.correction.shots.npz``: the actuations the correction beside the rig file was learned and
    validated on, with the physics' samples at each."""
    return correction_path(rig_path).with_suffix(".shots.npz")


@dataclass
class CorrectionData:
    """What a correction was learned (``fit``) and validated (``heldout``) on, the physics' samples (N, n, 3) m at
    each, and the model (``model_key``) those samples are of."""

    fit: list[Shot]
    heldout: list[Shot]
    fit_physics_m: np.ndarray
    held_physics_m: np.ndarray
    model: str


def save_correction_shots(rig_path, fit_shots: list[Shot], heldout: list[Shot], fit_physics_m, held_physics_m,
                          model: str) -> Path:
    """Keep the correction's data beside it (atomically)."""
    shots = list(fit_shots) + list(heldout)
    buf = io.BytesIO()
    np.savez_compressed(buf, pressure_kpa=np.array([s.pressure_kpa for s in shots], np.float64),
                        points_m=np.array([s.points_m for s in shots], np.float64),
                        physics_m=np.concatenate([np.asarray(fit_physics_m, np.float64).reshape(len(fit_shots), -1, 3),
                                                  np.asarray(held_physics_m, np.float64).reshape(len(heldout), -1, 3)]),
                        heldout=np.array([False] * len(fit_shots) + [True] * len(heldout)),
                        source=np.array([s.source for s in shots], dtype=str), model=np.array(model))
    path = correction_shots_path(rig_path)
    write_atomic(path, buf.getvalue())
    return path


def load_correction_shots(rig, rig_path) -> CorrectionData | None:
    """The data kept beside the rig's correction; None when there is none. A file that does not read, or holds
    shots this rig cannot have measured, raises CalibrationError naming it."""
    path = correction_shots_path(rig_path)
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            p, pts, phys, held = z["pressure_kpa"], z["points_m"], z["physics_m"], z["heldout"]
            src, model = z["source"], str(z["model"])
    except (OSError, ValueError, KeyError) as exc:
        raise CalibrationError(f"{path}: unreadable: {exc}") from None
    n = rig.roi.n_samples
    if not (len(p) == len(pts) == len(phys) == len(held) == len(src)) or phys.shape[1:] != (n, 3) \
            or not np.all(np.isfinite(phys)):
        raise CalibrationError(f"{path}: arrays of inconsistent shape or not finite")
    shots = [Shot(p[i], pts[i], str(src[i])) for i in range(len(p))]
    for s in shots:
        check_shot(rig, s, n)
    held = held.astype(bool)
    return CorrectionData([s for s, h in zip(shots, held) if not h], [s for s, h in zip(shots, held) if h],
                          phys[~held], phys[held], model)


# ---- the refit after a job --------------------------------------------------------------------------------

def _unseen(shots: list[Shot], physics_m, new: list[Shot], physics) -> tuple[list[Shot], np.ndarray]:
    """The kept ``shots`` that are not among ``new`` (the same measurement passed again), with the physics' samples
    (``physics_m``, or solved again when None: another model's)."""
    keep = [i for i, s in enumerate(shots) if not any(np.array_equal(s.pressure_kpa, t.pressure_kpa)
                                                       and np.array_equal(s.points_m, t.points_m) for t in new)]
    chosen = [shots[i] for i in keep]
    n = len(shots[0].points_m) if shots else 0
    if physics_m is None:
        return chosen, physics_points(physics, chosen).reshape(len(chosen), n, 3)
    return chosen, np.asarray(physics_m)[keep].reshape(len(chosen), n, 3)


def _recent(shots: list[Shot], physics_m: np.ndarray) -> tuple[list[Shot], np.ndarray]:
    """The shots a refit keeps (``store.kept_by_refit``) and the physics' samples at each."""
    keep = kept_by_refit(shots)
    return [shots[i] for i in keep], physics_m[keep].reshape(len(keep), *physics_m.shape[1:])


def refit_correction_after_job(rig, rig_path: str | Path, run_dir: str | Path, *,
                               progress: Callable[[str], None] | None = None) -> dict:
    """Relearn the rig's learned correction with a finished job's settled scans added to the data it was learned
    on (every third of the job's held out with the correction's own held-out actuations); adopt it only when it
    predicts them better than the correction in use, else keep that one.

    ``rig``: the rig as it is now (``load_rig(path, calibration=True)``: its correction file is the one in use).
    Solves the physics only at the job's actuations (the rest are kept beside the correction). Returns the
    report's ``refit_correction`` entry, also written into the job's result.json; never raises for refused
    data or a failed fit: the entry says why and the correction in use is untouched.
    """
    from optimizer_service.skinmodel.predictor import SkinPredictor

    say = progress or (lambda s: None)

    def attempt(entry: dict) -> None:
        try:
            current, note = load_correction(rig)
        except CorrectionError as exc:
            raise CalibrationError(str(exc)) from None
        if current is None:
            raise CalibrationError(note or "no learned correction in use (mannequin calibrate --correction)")
        kept = load_correction_shots(rig, rig_path)
        if kept is None or kept.model != model_key(rig):
            raise CalibrationError(f"{correction_shots_path(rig_path)}: "
                                   + ("missing" if kept is None else "kept for another model of the rig")
                                   + " (mannequin calibrate --correction keeps the data a refit starts from)")
        job = shots_from_run(rig, run_dir, rig.roi.n_samples)
        job_m = physics_points(SkinPredictor.for_rig(rig), job)
        jf, jh = split_runs(list(range(len(job))))
        fit_shots, fit_m = _recent(kept.fit + [job[i] for i in jf],
                                   np.concatenate([kept.fit_physics_m, job_m[jf]]))
        held, held_m = _recent(kept.heldout + [job[i] for i in jh],
                               np.concatenate([kept.held_physics_m, job_m[jh]]))
        say(f"correction refit: {len(fit_shots)} actuations to learn from ({len(jf)} from {Path(run_dir).name}), "
            f"{len(held)} held out")
        meta = dict(current.meta, created=_now(), runs=[*current.meta.get("runs", []), str(run_dir)][-MAX_JOB_SHOTS:],
                    from_jobs=sum(is_job_shot(s) for s in fit_shots))
        res = fit_correction(fit_shots, held, fit_m, held_m, counted_samples(rig), rig.min_kpa(), rig.max_kpa(),
                             kind=current.kind, current=current, meta=meta)
        entry.update(heldout_in_use_mm=res.heldout_current_mm, heldout_refit_mm=res.heldout_after_mm,
                     heldout_physics_mm=res.heldout_physics_mm, actuations_fit=len(fit_shots),
                     actuations_heldout=len(held), from_job=len(job), adopted=res.adopt)
        if res.adopt:
            save_correction_shots(rig_path, fit_shots, held, fit_m, held_m, kept.model)
            save_correction(rig_path, res.correction)
        entry["why"] = adoption(res.adopt, res.heldout_current_mm, res.heldout_after_mm, "relearned correction",
                                "correction in use")

    entry = record_refit(run_dir, "refit_correction", {"adopted": False, "correction": str(correction_path(rig_path))},
                         attempt)
    say(f"correction refit: {entry['why']} ({entry['wall_s']:.1f} s)")
    return entry
