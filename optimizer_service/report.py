"""Reports of a solve: result.json (a superset of shared.messages.JobResult) and PNG figures (matplotlib Agg).

Every file is written atomically (``shared.files``): on a full disk or a crash a report is whole or absent,
never a 0-byte result.json that a resume would refuse.
"""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from optimizer_service.solvers import SolveResult
from shared.files import atomic_path, write_atomic
from shared.messages import JobProgress, JobResult, to_builtins

FIGURE_DPI = 110
FIGURE_THREAD = ThreadPoolExecutor(1, thread_name_prefix="report-figures")


def progress_message(rec, *, job_id: str, stamp_ns: int) -> JobProgress:
    """The ``optimizer/progress`` message of one actuation record (for the job service)."""
    return JobProgress(job_id=job_id, stamp_ns=int(stamp_ns), actuation=rec.actuation, step=rec.step, kind=rec.kind,
                       a_kpa=[float(x) for x in rec.a_kpa], D=float(rec.D), mean_err_mm=float(rec.mean_err_mm),
                       max_err_mm=float(rec.max_err_mm), d=[float(x) for x in rec.d],
                       pose=[float(x) for x in np.asarray(rec.pose).ravel()])


def job_result(res: SolveResult, *, job_id: str, wall_s: float, run_dir: str = "", state: str = "done") -> JobResult:
    """The bus/result message of a finished (or stopped) solve."""
    return JobResult(
        job_id=job_id, state=state, solver=res.solver, actuations=res.actuations, steps=res.steps,
        broyden_steps=res.broyden_steps, a_opt_kpa=[float(x) for x in res.a_opt_kpa],
        pose=[float(x) for x in np.asarray(res.pose).ravel()], pose_mode=res.pose_mode,
        pose_bound_hit=res.pose_bound_hit, mean_err_mm=res.mean_err_mm, max_err_mm=res.max_err_mm,
        mean_err_given_frame_mm=res.given_frame.mean_err_mm, max_err_given_frame_mm=res.given_frame.max_err_mm,
        D=res.D, D_history=[float(h.D) for h in res.history],
        mean_err_history_mm=[float(h.mean_err_mm) for h in res.history], wall_s=float(wall_s),
        reason=res.reason, run_dir=run_dir)


def result_dict(res: SolveResult, *, job_id: str, wall_s: float, run_dir: str = "", state: str = "done",
                chamber_names=(), extra: dict | None = None) -> dict:
    """JobResult's fields plus what a lab engineer wants to look at afterwards."""
    out = to_builtins(job_result(res, job_id=job_id, wall_s=wall_s, run_dir=run_dir, state=state))
    counts, edges = res.evaluation.eta_histogram()
    out.update({
        "chambers": list(chamber_names),
        "samples_used": int(res.evaluation.mask.sum()),
        "samples_total": int(res.evaluation.mask.size),
        "d": [float(x) for x in res.evaluation.d],
        "D_given_frame": float(res.given_frame.D),
        "eta_histogram": {"edges": [float(e) for e in edges], "counts": [int(c) for c in counts]},
        "eta_mean": float(res.evaluation.eta[res.evaluation.mask].mean()),
        "history": [{"actuation": h.actuation, "step": h.step, "kind": h.kind,
                     "a_kpa": [float(x) for x in h.a_kpa], "measured_kpa": [float(x) for x in h.obs.pressure_kpa],
                     "D": float(h.D), "d": [float(x) for x in h.d], "mean_err_mm": float(h.mean_err_mm),
                     "max_err_mm": float(h.max_err_mm)} for h in res.history],
        "icp": [{"kind": r.kind, "fitness_before": r.fitness_before, "rmse_before_mm": r.rmse_before_m * 1000,
                 "fitness_after": r.fitness_after, "rmse_after_mm": r.rmse_after_m * 1000,
                 "bound_hit": r.bound_hit} for r in res.icp],
    })
    if res.extra:
        out["solver_figures"] = res.extra  # noise floor, model solves, predicted vs measured gain per actuation
    if extra:
        out.update(extra)
    return out


def write_report(out_dir: Path, res: SolveResult, *, job_id: str, wall_s: float, state: str = "done",
                 chamber_names=(), extra: dict | None = None, figures: bool = True,
                 best_reachable_mm: float | None = None) -> Path:
    """Write DIR/result.json (and the PNGs); returns the path of result.json.

    ``best_reachable_mm`` (``mannequin reach``) is drawn as a line on the convergence picture.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    data = result_dict(res, job_id=job_id, wall_s=wall_s, run_dir=str(out_dir), state=state,
                       chamber_names=chamber_names, extra=extra)
    path = out_dir / "result.json"
    write_atomic(path, json.dumps(data, indent=1) + "\n")
    if figures:
        write_figures(out_dir, res, chamber_names, best_reachable_mm)
    return path


def save_figure(fig, path: Path, dpi: int = FIGURE_DPI) -> None:
    """Save a matplotlib figure atomically and close it (also when the save fails)."""
    import matplotlib.pyplot as plt

    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=dpi)
    finally:
        plt.close(fig)


def write_figures(out_dir: Path, res: SolveResult, chamber_names=(), best_reachable_mm: float | None = None) -> list[Path]:
    """error_map.png (final surface coloured by error, mm), convergence.png, pressures.png.

    Drawn on one long-lived thread (``FIGURE_THREAD``), whichever thread asks: matplotlib caches its
    FreeType fonts per font file *and thread* (up to 64), so every job's own thread loaded and kept
    its own copies (the job service held 7 of DejaVuSans.ttf open after 40 jobs).
    """
    return FIGURE_THREAD.submit(_draw_figures, out_dir, res, chamber_names, best_reachable_mm).result()


def _draw_figures(out_dir: Path, res: SolveResult, chamber_names, best_reachable_mm) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    pts = (res.best or res.history[-1]).obs.points_m
    ev = res.evaluation
    m = ev.mask
    fig, ax = plt.subplots(figsize=(5.2, 5.2))
    sc = ax.scatter(pts[m, 0] * 1000, pts[m, 1] * 1000, c=ev.err_m[m] * 1000, cmap="viridis", s=28, marker="s")
    ax.scatter(pts[~m, 0] * 1000, pts[~m, 1] * 1000, c="lightgrey", s=8, marker="x", label="off the target")
    fig.colorbar(sc, ax=ax, label="|p − c| (mm)")
    ax.set_xlabel("x (mm, body's left →)")
    ax.set_ylabel("y (mm, up)")
    ax.set_aspect("equal")
    ax.set_title(f"{res.solver}: mean {ev.mean_err_mm:.2f} mm, max {ev.max_err_mm:.2f} mm\n"
                 f"under the {res.pose_mode} pose{' (bound hit)' if res.pose_bound_hit else ''}; "
                 f"given frame mean {res.given_frame.mean_err_mm:.2f} mm", fontsize=9)
    if (~m).any():
        ax.legend(loc="lower right", fontsize=7)
    fig.tight_layout()
    paths.append(out_dir / "error_map.png")
    save_figure(fig, paths[-1])

    n = np.arange(1, len(res.history) + 1)
    from matplotlib.ticker import MaxNLocator

    fig, ax1 = plt.subplots(figsize=(6.8, 4.0))
    mean = [h.mean_err_mm for h in res.history]
    lines = ax1.plot(n, mean, "o-", ms=3, color="tab:blue", label="mean error (mm)")
    best = np.minimum.accumulate(mean)
    lines += ax1.plot(n, best, "-", lw=2.2, alpha=0.35, color="tab:blue", label="best so far (mm)")
    if best_reachable_mm is not None:
        lines.append(ax1.axhline(best_reachable_mm, color="tab:green", ls="--",
                                 label=f"best reachable {best_reachable_mm:.2f} mm (mannequin reach)"))
    ax1.set_xlabel("actuation")
    ax1.set_ylabel("mean error (mm)")
    ax1.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax1.set_ylim(bottom=0)
    ax2 = ax1.twinx()
    lines += ax2.plot(n, [h.D for h in res.history], "s:", ms=3, color="tab:orange", label="D (mm², right)")
    ax2.set_yscale("log")
    ax2.set_ylabel("D (mm², log scale)")
    from matplotlib.ticker import LogLocator, ScalarFormatter

    ax2.yaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    ax2.yaxis.set_major_formatter(ScalarFormatter())
    for kind, marker in (("broyden", "^"), ("line", "v"), ("probe", "x")):
        sel = [i for i, h in enumerate(res.history) if h.kind == kind]
        if sel:
            lines += ax1.plot(n[sel], [mean[i] for i in sel], marker, ms=6, mfc="none", color="k", ls="",
                              label=f"{kind} actuation")
    moved = [i for i in range(1, len(res.history))
             if not np.allclose(res.history[i].pose, res.history[i - 1].pose, atol=1e-6)]
    for j, i in enumerate(moved):
        line = ax1.axvline(n[i], color="grey", lw=0.7, ls="-.", label="pose re-estimated" if j == 0 else None)
        if j == 0:
            lines.append(line)
    ax1.legend(handles=lines, loc="upper right", fontsize=7)
    ax1.set_title(f"{res.solver}: {res.actuations} actuations, {res.steps} steps"
                  + (f" ({res.broyden_steps} Broyden)" if res.broyden_steps else ""))
    fig.tight_layout()
    paths.append(out_dir / "convergence.png")
    save_figure(fig, paths[-1])

    a = np.array([h.a_kpa for h in res.history])
    steps = np.array([h.step for h in res.history])
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    names = list(chamber_names) or [f"chamber {i}" for i in range(a.shape[1])]
    for i in range(a.shape[1]):
        ax.plot(n, a[:, i], ".-", label=names[i])
    for s in np.flatnonzero(np.diff(steps)) + 1:
        ax.axvline(n[s] - 0.5, color="lightgrey", lw=0.6, zorder=0)
    ax.set_xlabel("actuation (grey lines: a new step begins)")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_ylabel("pressure (kPa)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    paths.append(out_dir / "pressures.png")
    save_figure(fig, paths[-1])
    return paths
