"""Shape jobs: a solver, a plant and a run folder, run to the end or resumed from the folder's log.

Pure of Zenoh: the plant is whatever is passed in (``ServicePlant`` in the job service, ``SimPlant``
in tests), progress goes to a callback. Resuming replays the logged observations into a fresh
solver (``solvers.replay``), so no finished actuation is repeated.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from dataclasses import dataclass
from typing import Callable

import msgspec

from shared import messages as msg
from shared.config import RigConfig
from shared.errors import MannequinError
from shared.registry import DEFAULT_SOLVER, SOLVERS
from shared.geometry import Mesh
from shared.units import now_ns

from optimizer_service.jobs.driver import drive
from optimizer_service.plants.base import Plant
from optimizer_service.jobs.report import job_result, progress_message, write_report
from optimizer_service.jobs.runlog import JobSpec, RunFolder
from optimizer_service.core.sampling import Sampler
from optimizer_service.solvers.base import Record, Solver, SolverOptions, replay
from optimizer_service.skinmodel.learned import model_report
from optimizer_service.solvers.registry import setup_solver


class JobError(MannequinError):
    """A job request that cannot be run (bad options, a target outside the reachable frame, ...)."""


@dataclass
class SolveSetup:
    """Everything a solve needs besides the plant."""

    solver: Solver
    sampler: Sampler


def build_solve(rig: RigConfig, target_mesh: Mesh, solver_name: str = DEFAULT_SOLVER, options: dict | None = None,
                initial_kpa=None, max_steps: int | None = None, pose_mode: str | None = None,
                open_loop: bool = False, verify_scan: bool = False) -> SolveSetup:
    """The same solver set-up as ``mannequin solve`` (``solvers.setup_solver``), with the job's options checked."""
    known = {f.name for f in dataclasses.fields(SolverOptions)}
    unknown = sorted(set(options or {}) - known)
    if unknown:
        raise JobError(f"unknown solver option(s) {unknown}; known: {sorted(known)}")
    if solver_name not in SOLVERS:
        raise JobError(f"solver {solver_name!r} is not one of {SOLVERS}")
    try:
        solver, sampler = setup_solver(rig, target_mesh, solver=solver_name, pose_mode=pose_mode,
                                       initial_kpa=initial_kpa, open_loop=open_loop, verify_scan=verify_scan,
                                       **{**(options or {}), "max_steps": max_steps})
    except (TypeError, ValueError) as exc:
        raise JobError(f"cannot set up the solver: {exc}") from None
    return SolveSetup(solver, sampler)


def empty_result(job_id: str, *, state: str, solver: str, wall_s: float, run_dir: str, reason: str,
                 rest: str = "") -> msg.JobResult:
    """The result of a job that ended before its first measurement."""
    return msg.JobResult(job_id=job_id, state=state, solver=solver, actuations=0, steps=0, wall_s=wall_s,
                         reason=msg.bounded_text(reason), run_dir=run_dir, rest=msg.bounded_text(rest))


class Job:
    """One shape job: runs in the caller's thread (``run()``), cancellable from any thread."""

    def __init__(self, rig: RigConfig, spec: JobSpec, target: Mesh, run: RunFolder, plant: Plant,
                 on_progress: Callable[[msg.JobProgress], None] | None = None,
                 on_note: Callable[[str], None] | None = None, figures: bool = True):
        self.rig, self.spec, self.run_folder, self.plant = rig, spec, run, plant
        self.target = target
        self.setup = build_solve(rig, target, spec.solver, spec.options, spec.initial_kpa, spec.max_steps,
                                 spec.pose_mode, open_loop=spec.open_loop, verify_scan=spec.verify_scan)
        self.on_progress = on_progress or (lambda p: None)
        self.on_note = on_note or (lambda s: None)
        self.figures = figures  # the report's PNGs (error map, convergence, pressures) in the run folder
        self._cancel = threading.Event()
        self.state = "queued"
        self.message = ""
        self.last: Record | None = None
        self.replayed = 0
        self.started_ns = now_ns()
        self.ended_ns = 0
        self.result: msg.JobResult | None = None
        self._final_counts: tuple[int, int] | None = None  # (actuations, steps) once released

    @classmethod
    def from_run_folder(cls, run: RunFolder, live_rig: RigConfig, plant: Plant, **kw) -> "Job":
        """The job of a run folder, set up from the folder alone (job.json, rig.json, target.ply), not resumed yet.

        The solver gets the rig the job started with (its options, limits and model), so replay asks for
        exactly what the log holds even if the service's rig file changed since. The rig it will drive
        must still be that rig: same name and chambers (names, channels, limits), else JobError.
        """
        saved = run.rig()
        if saved.name != live_rig.name:
            raise JobError(f"{run.path} ran on rig {saved.name!r}, this service drives rig {live_rig.name!r}")
        ours = [(c.name, c.channel, c.min_kpa, c.max_kpa) for c in live_rig.chambers]
        theirs = [(c.name, c.channel, c.min_kpa, c.max_kpa) for c in saved.chambers]
        if ours != theirs:
            raise JobError(f"{run.path}: the rig's chambers changed since the job started "
                           f"(rig.json: {theirs}; now: {ours}); start a new job instead")
        return cls(saved, run.spec(), run.target(), run, plant, **kw)

    @property
    def solver(self) -> Solver:
        return self.setup.solver

    def cancel(self) -> None:
        self._cancel.set()

    @property
    def cancelled(self) -> bool:
        return self._cancel.is_set()

    def resume(self) -> int:
        """Replay the run folder's log into the solver; returns how many actuations were replayed.

        A torn last line (the previous run stopped mid-write: a crash, a full disk) is cut off first, and
        the note says so, so that this run's appends start on a line of their own.
        """
        if (cut := self.run_folder.recover_log()) is not None:
            self.note(cut)
        logged = self.run_folder.actuations()
        self.replayed = replay(self.solver, ((la.a_kpa, la.obs) for la in logged))
        if self.solver.history:
            self.last = self.solver.history[-1]
        self.run_folder.note(f"resumed after {self.replayed} logged actuations")
        return self.replayed

    def release(self) -> None:
        """Drop what only the run needed (solver, sampler, plant, target) once it has ended; status() still answers.

        A job's objects hold reference cycles (the solver is a generator bound to itself, the model
        solver's closures, matplotlib's figures, the plant's callbacks), so only the interpreter's full
        collection frees them; a long-lived service runs that one rarely. The job service calls this,
        then ``gc.collect()``, when a job's thread ends (bench/job_memory.py measures why).
        """
        if self.setup is not None:
            self._final_counts = (len(self.setup.solver.history), self.setup.solver.steps)
        self.setup = self.plant = self.target = None
        self.last = None if self.last is None else dataclasses.replace(self.last, obs=None)

    def status(self) -> msg.JobStatus:
        last = self.last
        actuations, steps = self._final_counts or (len(self.solver.history), self.solver.steps)
        return msg.JobStatus(job_id=self.spec.job_id, state=self.state, solver=self.spec.solver,
                             target_name=self.spec.target_name, actuations=actuations,
                             steps=steps, D=None if last is None else float(last.D),
                             mean_err_mm=None if last is None else float(last.mean_err_mm),
                             max_err_mm=None if last is None else float(last.max_err_mm),
                             message=msg.bounded_text(self.message),
                             run_dir=str(self.run_folder.path), started_ns=self.started_ns, ended_ns=self.ended_ns)

    def note(self, text: str) -> None:
        self.message = text
        self.run_folder.note(text)
        self.on_note(text)

    def _best_reachable(self):
        """``mannequin reach`` on the rig's model for this target (no actuation); None if it cannot."""
        from optimizer_service.skinmodel.reach import best_reachable

        self.note("computing the best reachable error on the rig's model (no actuation)")
        try:
            reach = best_reachable(self.rig, self.target, pose_mode=self.solver.pose.mode)
        except MannequinError as exc:
            self.note(f"best reachable not computed: {exc}")
            return None
        self.note(f"best reachable on the rig's model: mean {reach.mean_err_mm:.2f} mm "
                  f"({reach.model_solves} model solves, {reach.wall_s:.0f} s)")
        return reach

    def run(self) -> msg.JobResult:
        """Drive the solver (``driver.drive``) until it finishes, the job is cancelled or the rig fails.

        However it ends, the rig is brought to rest and result.json and the JobResult say how it was left.
        """
        t0 = time.monotonic()
        self.state = "running"

        def record(rec: Record) -> None:
            self.run_folder.append(rec)  # on disk before anyone hears of it
            self.last = rec
            self.on_progress(progress_message(rec, job_id=self.spec.job_id, stamp_ns=now_ns()))

        reach = self._best_reachable() if self.spec.reach else None
        out = drive(self.solver, self.plant, self.setup.sampler, on_record=record, should_stop=self._cancel.is_set,
                    on_end=lambda state, why: self.note(f"{state} ({why}): bringing the rig to rest"))
        state, reason = out.state, out.reason
        wall_s = time.monotonic() - t0
        self.state = state
        self.ended_ns = now_ns()
        self.note(f"{state}: {reason}; rig {out.rest}")
        run_dir = str(self.run_folder.path)
        extra = {"replayed_actuations": self.replayed, "target": self.spec.target_name, "rest": out.rest,
                 "model": model_report(self.rig)}  # the model's held-out errors and data, whichever solver ran
        best_mm = None
        if reach is not None:
            best_mm = float(reach.mean_err_mm)
            extra["reach"] = {k: v for k, v in reach.to_dict().items() if k != "zones"} | {
                "zones": {z: {kk: vv for kk, vv in d.items() if kk != "mask"} for z, d in reach.zones.items()}}
        if out.result is not None:
            res = out.result
            self.result = msgspec.structs.replace(
                job_result(res, job_id=self.spec.job_id, wall_s=wall_s, run_dir=run_dir, state=state),
                reason=msg.bounded_text(reason), rest=msg.bounded_text(out.rest), best_reachable_mm=best_mm)
            write_report(self.run_folder.path, res, job_id=self.spec.job_id, wall_s=wall_s, state=state,
                         chamber_names=self.rig.chamber_names, extra=extra | {"reason": reason}, figures=self.figures,
                         best_reachable_mm=best_mm, limits_kpa=(self.rig.min_kpa(), self.rig.max_kpa()))
        else:
            self.result = empty_result(self.spec.job_id, state=state, solver=self.spec.solver, wall_s=wall_s,
                                       run_dir=run_dir, reason=reason, rest=out.rest)
            self.run_folder.write_result(msg.to_builtins(self.result) | extra)
        self.message = reason
        return self.result
