"""A rig's calibration on disk: the TOML beside the rig file, the shots it was fitted on, its summary, the
refit after a job (keeps the previous calibration unless the held-out error improves).
"""

from __future__ import annotations

import math
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

import msgspec
import numpy as np

from shared.config import Calibration, RigConfig, calibration_path
from shared.errors import MannequinError
from shared.files import atomic_path, write_atomic
from optimizer_service.calibration.fit import CANDIDATES, CalibrationError, Fit, GROUPS, Shot, check_shot, facing_samples, fit, heldout_error_of, shots_from_run, split_runs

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
    lines = ["# written by `mannequin calibrate` (optimizer_service/calibration/); loaded with its rig file", ""]
    tables = {k: d.pop(k) for k in ("uncertainty", "conditioning")}
    lines += [f"{k} = {_toml_value(v)}" for k, v in d.items()]
    for name, table in tables.items():
        lines += ["", f"[{name}]"] + [f"{_toml_value(k)} = {_toml_value(v)}" for k, v in table.items()]
    return "\n".join(lines) + "\n"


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
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=90)
    finally:
        plt.close(fig)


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
    """:func:`summary` of the calibration beside ``rig_path`` as it is now, and a line on the learned correction
    beside it (``correction_summary``); one that does not load is named."""
    from shared.errors import ConfigError

    from optimizer_service.skinmodel.learned import correction_summary

    try:
        now, _ = current(rig, rig_path)
    except ConfigError as exc:
        return f"model: {exc}"
    return f"{summary(now)}\n{correction_summary(now)}"


def current(rig: RigConfig, rig_path: str | Path | None) -> tuple[RigConfig, str]:
    """The rig with its calibration file as it is *now* (a service loaded its rig at start; a calibration
    written since applies from the next job) and what changed, "" if nothing; no file means the rig file
    as written. A file that does not load raises ConfigError naming it: what plans on the model is
    refused with it until it is fixed (a model nobody can read is not quietly replaced by another)."""
    from shared.config import DEFAULT_RIG, with_calibration

    path = Path(rig_path) if rig_path else DEFAULT_RIG
    now = with_calibration(msgspec.structs.replace(rig, calibration=None), path)
    if (msgspec.to_builtins(now.calibration) == msgspec.to_builtins(rig.calibration)
            and now.correction_file == rig.correction_file):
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
    n = rig.roi.n_samples
    shots = [Shot(p[i], pts[i], str(src[i])) for i in range(len(p))]
    for s in shots:
        check_shot(rig, s, n)
    return [s for s, h in zip(shots, held) if not h], [s for s, h in zip(shots, held) if h]


def is_job_shot(s: Shot) -> bool:
    return " actuation " in s.source and not s.source.startswith(("fit ", "held-out "))


def kept_by_refit(shots: list[Shot], most: int = MAX_JOB_SHOTS) -> list[int]:
    """Indices of the ``shots`` a refit keeps: every designed one, and the latest ``most`` of the jobs' (the oldest
    jobs' go first once there are too many)."""
    jobs = [i for i, s in enumerate(shots) if is_job_shot(s)]
    return [i for i, s in enumerate(shots) if not is_job_shot(s)] + (jobs[-most:] if most > 0 else [])


def fitted_groups(cal: Calibration | None) -> tuple[str, ...]:
    """The parameter groups a calibration was fitted with (from its uncertainty table), GROUPS without one."""
    if cal is None or not cal.uncertainty:
        return GROUPS
    marks = {"prestretch": "prestretch", "sensors": "gain", "footprints": "dx_mm", "camera": "rot_deg"}
    return tuple(g for g in GROUPS if marks[g] in cal.uncertainty) or GROUPS


def record_refit(run_dir: str | Path, key: str, entry: dict, attempt: Callable[[dict], None]) -> dict:
    """Run one refit after a job: ``attempt(entry)`` fills ``entry`` (its ``why`` included); refused data, a model
    that fails or a bug become ``why`` ("not refitted: …") instead of an exception, so the job service's thread
    carries on and the model in use is untouched. ``entry`` (with wall and CPU seconds) is written into the job's
    result.json under ``key`` and returned."""
    from optimizer_service.jobs.runlog import RunFolder

    t0, c0 = time.perf_counter(), time.thread_time()
    try:
        attempt(entry)
    except MannequinError as exc:  # CalibrationError, a run folder that does not read, a model that fails
        entry["why"] = f"not refitted: {exc}"
    except Exception as exc:  # a bug must not take the job service's thread down: the entry says what happened
        entry["why"] = f"not refitted: internal error: {type(exc).__name__}: {exc}"
    entry["wall_s"], entry["cpu_s"] = time.perf_counter() - t0, time.thread_time() - c0
    run = RunFolder(run_dir)
    try:
        run.write_result((run.result() or {}) | {key: entry})
    except (MannequinError, OSError) as exc:
        entry["why"] += f" (result.json not updated: {exc})"
    return entry


def adoption(adopt: bool, in_use_mm: float, refit_mm: float, refit: str, in_use: str) -> str:
    """The ``why`` of a refit that ran: what the next job plans on, and the held-out errors that decided it."""
    if adopt:
        return f"held-out error {in_use_mm:.3f} → {refit_mm:.3f} mm: the next job plans on the {refit}"
    return f"not adopted: held-out error {refit_mm:.3f} mm is not below {in_use_mm:.3f} mm of the {in_use}"


def refit_after_job(rig: RigConfig, rig_path: str | Path, run_dir: str | Path, *, groups=None,
                    max_nfev: int = 8, progress: Callable[[str], None] | None = None) -> dict:
    """Refit the calibration with a finished job's log added to the data it was fitted on; adopt it only when it
    predicts the held-out actuations (every third of the job's among them) better than the calibration in use.

    ``rig`` is the rig the job ran with (its calibration, if any, is the one in use). Returns the report's
    ``refit`` entry, also written into the job's result.json: the model's prediction error for the job's first
    planned actuation before and after, the held-out errors, adopted or not and why. Never raises for refused
    data or a failed fit (``record_refit``): the entry says why and the calibration in use is untouched.
    """
    from simulation.world import mannequin_for

    from optimizer_service.skinmodel.predictor import calibrated_rig

    say = progress or (lambda s: None)
    cal = rig.calibration

    def attempt(entry: dict) -> None:
        n = rig.roi.n_samples
        job = shots_from_run(rig, run_dir, n)
        old_fit, old_held = load_shots(rig, rig_path)
        jf, jh = split_runs(job)
        kept_fit = [old_fit[i] for i in kept_by_refit(old_fit)]
        fit_shots, held = kept_fit + jf, old_held + jh
        if len(fit_shots) < 2 or not held:
            raise CalibrationError(f"too little data to refit ({len(fit_shots)} to fit, {len(held)} held out)")
        nodes = cal.nodes if cal is not None else None
        check = tuple(c for c in CANDIDATES if cal is None or c not in cal.dropped)
        say(f"refit: {len(fit_shots)} actuations to fit ({len(jf)} from {Path(run_dir).name}), {len(held)} held out")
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
        entry["why"] = adoption(res.adopt, res.heldout_current_mm, res.heldout_after_mm, "refitted model", "model in use")

    entry = record_refit(run_dir, "refit", {"adopted": False, "calibration": str(calibration_path(rig_path))}, attempt)
    first = "" if "first_actuation_before_mm" not in entry else (
        f"; prediction error at the job's first actuation {entry['first_actuation_before_mm']:.3f} mm before, "
        f"{entry['first_actuation_after_mm']:.3f} mm after the refit")
    say(f"refit: {entry['why']}{first}")
    return entry
