"""``mannequin optimizer``: the job service on ``optimizer/jobs`` (submit, cancel, status, resume).

One job at a time per rig; a second submit is refused with the running job's id. Each job runs in
its own thread against the rig through a :class:`ServicePlant`, writes its run folder as it goes
(``optimizer_service.jobs.runlog``) and publishes a :class:`JobProgress` per actuation and a final
:class:`JobResult` on ``optimizer/progress``. Requests are taken from a FIFO channel on the main
thread, never answered inside a Zenoh callback.
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import sys
import threading
import uuid
from pathlib import Path

import msgspec
import zenoh

from shared import messages as msg, priority
from shared.cliargs import run_folder_problem
from shared.config import DEFAULT_RIG, RIG_HELP, RigConfig, load_rig, with_calibration
from shared.errors import ConfigError, GeometryError, MannequinError, PayloadError
from shared.geometry import Mesh, load_mesh
from shared.keys import Keys
from shared.session import ServiceSession, add_zenoh_arguments, zenoh_config_from_args
from shared.units import now_ns
from shared.lifecycle import stop_on_signals

from optimizer_service.jobs.job import Job
from optimizer_service.jobs.runlog import JobSpec, RunFolder
from optimizer_service.plants.service import REQUIRED_SERVICES, ServicePlant

PRESENCE_GRACE_S = 2.0  # how long a submit waits for a required service's liveliness token to arrive

SERVICE = "optimizer"
MODEL_SOLVER = "model"  # the solver that plans on the rig's skin model (shared/registry.py)


def new_job_id() -> str:
    return f"job-{now_ns() // 1_000_000_000}-{uuid.uuid4().hex[:6]}"


def _malloc_trim():
    """glibc's ``malloc_trim`` (None elsewhere: musl, macOS). Looked up in the process's own symbols:
    ``ctypes.util.find_library`` would run ``ldconfig`` in a child process at every import."""
    try:
        return getattr(ctypes.CDLL(None), "malloc_trim", None)
    except OSError:
        return None


_MALLOC_TRIM = _malloc_trim()


def trim_heap() -> None:
    """Give the free pages inside glibc's heaps (every thread's arena) back to the system.

    Memory a job freed stays in the heaps of the threads that allocated it (the job's own thread,
    Zenoh's), reusable but resident: the optimizer grew to a plateau over its first jobs, its live
    memory flat (docs/BENCHMARKS.md, optimizer memory over 50 jobs).
    """
    if _MALLOC_TRIM is not None:
        _MALLOC_TRIM(0)


def release_job(job: Job) -> int:
    """Free a finished job's memory (its status stays); returns the unreachable objects collected.

    A job's objects are cyclic garbage once it ends, and only the interpreter's full collection frees
    them: rare in a long-lived process, so each job's tens of MB stayed (docs/BENCHMARKS.md, soak).
    What was freed then goes back to the system (``trim_heap``).
    """
    job.release()
    collected = gc.collect()
    trim_heap()
    return collected


def plans_on_the_model(req: msg.JobSubmit, rig: RigConfig) -> bool:
    """Whether a job reads the rig's skin model: the model solver, open loop, a best reachable first, a refit after it."""
    return req.solver == MODEL_SOLVER or req.open_loop or req.reach or rig.jobs.refit_calibration


class _ResumeFailed(Exception):
    """A run folder's log did not replay into its solver (job thread only)."""


class OptimizerService:
    """The Zenoh face of the jobs; ``serve(stop)`` answers requests until ``stop`` is set."""

    def __init__(self, rig: RigConfig, ss: ServiceSession, run_root: Path):
        self.rig, self.ss, self.keys = rig, ss, ss.keys
        self.run_root = run_root
        s = ss.session
        self.jobs_q = ss.track(s.declare_queryable(self.keys.optimizer_jobs))
        self.status_q = ss.track(s.declare_queryable(self.keys.optimizer_status))
        self.progress = ss.track(s.declare_publisher(self.keys.optimizer_progress,
                                                     congestion_control=zenoh.CongestionControl.BLOCK))
        self.events = ss.track(s.declare_publisher(self.keys.optimizer_events))
        self.rig_path: Path | None = None  # set by main: its calibration file is re-read before every job
        self.job: Job | None = None
        self.thread: threading.Thread | None = None
        self._published: str | None = None  # id of the last job whose result was published
        self._refit_lock = threading.Lock()
        self.rejected = 0
        # who is present, kept from liveliness as it changes: a submit needs no second of listening
        self.present: set[str] = set()
        self._present_cond = threading.Condition()  # notified as tokens come and go
        ss.track(s.liveliness().declare_subscriber(self.keys.health_all, self._on_token, history=True))

    def _on_token(self, sample) -> None:  # a Zenoh callback: only updates the set
        try:
            name = self.keys.service_of_health_key(str(sample.key_expr))
        except ValueError:
            return
        with self._present_cond:
            (self.present.add if sample.kind == zenoh.SampleKind.PUT else self.present.discard)(name)
            self._present_cond.notify_all()

    # -- requests -----------------------------------------------------------------------------------
    def serve(self, stop: threading.Event) -> None:
        while not stop.is_set():
            query = self.jobs_q.try_recv()
            if query is None:
                q = self.status_q.try_recv()
                if q is not None:
                    with q:
                        q.reply(self.keys.optimizer_status, msg.encode(self.status()))
                    continue
                stop.wait(0.02)
                continue
            with query:
                try:
                    reply = self.handle(query.payload.to_bytes() if query.payload is not None else b"")
                except Exception as exc:  # a bug in one request must not take the service down
                    reply = self._refuse(f"internal error: {type(exc).__name__}: {exc}")
                query.reply(self.keys.optimizer_jobs, msg.encode(reply))
        if self.job is not None and self.thread is not None and self.thread.is_alive():
            self.job.cancel()
            self.thread.join(30)

    def handle(self, payload: bytes) -> msg.JobReply:
        try:
            request = msg.decode(payload, msg.JobRequest)
        except PayloadError as exc:
            return self._refuse(str(exc))
        match request:
            case msg.JobSubmit():
                return self.submit(request)
            case msg.JobResume():
                return self.resume(request)
            case msg.JobCancel(job_id=job_id):
                if self.job is None or (job_id and job_id != self.job.spec.job_id):
                    return self._refuse(f"no job {job_id or '(current)'} to cancel")
                self.job.cancel()
                return msg.JobReply(ok=True, job=self.job.status())
            case msg.JobStatusQuery(job_id=job_id):
                if self.job is None or (job_id and job_id != self.job.spec.job_id):
                    return self._refuse(f"no job {job_id or '(current)'} known to this service")
                published = self._published == self.job.spec.job_id
                return msg.JobReply(ok=True, job=self.job.status(), result=self.job.result if published else None)
        return self._refuse(f"unhandled request {type(request).__name__}")

    def _refuse(self, reason: str) -> msg.JobReply:
        reason = msg.bounded_text(reason)  # it may quote a client's path or payload: keep it decodable
        self.rejected += 1
        self.events.put(msg.encode(msg.Event(stamp_ns=now_ns(), service=SERVICE, kind="rejected", code="job_request",
                                             message=reason, severity="warning")))
        return msg.JobReply(ok=False, reason=reason)

    def _busy(self) -> str | None:
        # A job whose result is out is over (its thread only prints after that): the next may start.
        if self.thread is not None and self.thread.is_alive() and self.job is not None \
                and self._published != self.job.spec.job_id:
            what = self.job.state if self.job.state in ("queued", "running", "paused") else \
                f"{self.job.state}, still writing its report"
            return f"busy: job {self.job.spec.job_id} is {what} (one job at a time per rig)"
        # A token may still be on its way (a fresh session's liveliness history arrives after its first
        # queries can: docs/pitfalls.md, the route race): a missing service gets PRESENCE_GRACE_S to show.
        with self._present_cond:
            self._present_cond.wait_for(lambda: self.present.issuperset(REQUIRED_SERVICES), PRESENCE_GRACE_S)
            missing = [n for n in REQUIRED_SERVICES if n not in self.present]
        if missing:
            return f"service(s) not present: {', '.join(missing)}"
        return None

    def submit(self, req: msg.JobSubmit) -> msg.JobReply:
        if (why := self._busy()) is not None:
            return self._refuse(why)
        try:
            if req.target is not None:
                target = Mesh.from_message(req.target)
            else:
                target = load_mesh(req.target_path)
        except (GeometryError, OSError, ValueError) as exc:  # ValueError: a path with a NUL byte
            return self._refuse(f"target: {exc}")
        if req.initial_kpa is not None:
            try:
                self.rig.check_pressures(req.initial_kpa, what="initial actuation")
            except ValueError as exc:
                return self._refuse(str(exc))
        if self.rig_path is not None:  # a `mannequin calibrate` since the start applies from this job on
            from optimizer_service.calibration.store import current

            try:
                self.rig, changed = current(self.rig, self.rig_path)
            except ConfigError as exc:  # the model file is ours to report; a job that does not plan on it runs
                if plans_on_the_model(req, self.rig):
                    return self._refuse(f"cannot start the job: {exc}")
                self.rig, changed = msgspec.structs.replace(self.rig, calibration=None), ""
            if changed:
                print(f"mannequin optimizer: {changed}", flush=True)
        if req.open_loop:
            from optimizer_service.skinmodel.learned import CorrectionError
            from optimizer_service.skinmodel.reach import no_correction_reason

            try:
                why = no_correction_reason(self.rig)
            except CorrectionError as exc:  # a correction file that does not read
                why = str(exc)
            if why:
                return self._refuse(why)
        spec = JobSpec(job_id=new_job_id(), target_name=req.target_name or target.name or "target",
                       solver=req.solver, options=dict(req.options), initial_kpa=req.initial_kpa,
                       max_steps=req.max_steps, pose_mode=req.pose_mode, seed=req.seed, created_ns=now_ns(),
                       reach=req.reach, open_loop=req.open_loop, verify_scan=req.verify_scan)
        try:
            run = RunFolder.create(self.run_root, spec, self.rig, target)
            if req.target_registration is not None:  # the target was cut from a full-body scan
                run.write_registration(req.target_registration)
            return self._start(spec, target, run, resume=False)
        except (MannequinError, OSError) as exc:
            return self._refuse(f"cannot start the job: {exc}")

    def resume(self, req: msg.JobResume) -> msg.JobReply:
        if (why := self._busy()) is not None:
            return self._refuse(why)
        try:
            run = RunFolder(req.run_dir)
            if run.result() is not None and run.result().get("state") == "done":
                return self._refuse(f"{req.run_dir}: the job already finished (result.json says done)")
            return self._start(run.spec(), None, run, resume=True)
        except (MannequinError, OSError, ValueError) as exc:
            return self._refuse(f"cannot resume {req.run_dir}: {exc}")

    def _start(self, spec: JobSpec, target: Mesh | None, run: RunFolder, *, resume: bool) -> msg.JobReply:
        plant = ServicePlant(self.rig, self.ss)
        publish = lambda p: self.progress.put(msg.encode(p))  # noqa: E731
        try:
            note = lambda text: self._job_event(spec.job_id, text)  # noqa: E731
            if resume:  # everything the replay needs comes from the run folder (its rig.json, not ours)
                job = Job.from_run_folder(run, self.rig, plant, on_progress=publish, on_note=note)
            else:  # it plans on the run folder's copy of the learned correction, as a resume of it will
                rig = msgspec.structs.replace(self.rig, correction_file=run.rig().correction_file)
                job = Job(rig, spec, target, run, plant, on_progress=publish, on_note=note)
            plant.on_wait = lambda why: job.note(why or "resumed")  # pauses (and their end) show in the status
            plant.should_stop = lambda: job.cancelled
        except BaseException:
            plant.close()
            raise
        self.job = job
        # The replay runs in the job's thread: a solver that plans on its model replays its plans too, which
        # takes longer than a request may wait for its reply.
        self.thread = threading.Thread(target=self._run, args=(job, plant, resume), name=f"job-{spec.job_id}",
                                       daemon=True)
        self.thread.start()
        return msg.JobReply(ok=True, job=job.status())

    def _job_event(self, job_id: str, text: str) -> None:
        """A job's note (a pause, its end, a bridge that came back) on optimizer/events as well as in events.log."""
        try:
            self.events.put(msg.encode(msg.Event(stamp_ns=now_ns(), service=SERVICE, kind="info", code="job_note",
                                                 message=msg.bounded_text(f"job {job_id}: {text}"))))
        except Exception:  # the session is closing: events.log still has it
            pass

    def _run(self, job: Job, plant: ServicePlant, resume: bool = False) -> None:
        priority.background()  # model planning and report pictures: below normal, the control loop goes first
        try:
            try:
                if resume:
                    job.resume()  # replays the log: no actuation is repeated
            except MannequinError as exc:  # a log that is not this job's: nothing was actuated
                job.state, job.message = "failed", f"cannot resume {job.run_folder.path}: {exc}"
                raise _ResumeFailed(job.message) from None
            result = job.run()
        except _ResumeFailed as exc:
            result = msg.JobResult(job_id=job.spec.job_id, state="failed", solver=job.spec.solver, actuations=0,
                                   steps=0, reason=msg.bounded_text(str(exc)), run_dir=str(job.run_folder.path))
        except Exception as exc:  # a bug must not leave the job 'running' forever: record and report it
            job.state = "failed"
            job.message = f"internal error: {type(exc).__name__}: {exc}"
            result = msg.JobResult(job_id=job.spec.job_id, state="failed", solver=job.spec.solver,
                                   actuations=len(job.solver.history), steps=job.solver.steps,
                                   reason=msg.bounded_text(job.message),
                                   run_dir=str(job.run_folder.path))
        finally:
            plant.close()
        job.result = result  # a status query answers with it from now on (a resume that failed in replay too)
        self._published = job.spec.job_id  # before the result goes out: whoever hears it may submit at once
        self.progress.put(msg.encode(result))
        print(f"mannequin optimizer: job {job.spec.job_id} {result.state} after {result.actuations} actuations"
              f"{': ' + result.reason if result.reason else ''}", flush=True)
        try:
            scanned = not (job.spec.open_loop and not job.spec.verify_scan)  # an unscanned open loop measured nothing
            if self.rig_path is not None and result.actuations and scanned:
                self._refit(job)
        finally:
            release_job(job)

    def _refit(self, job: Job) -> None:
        """After a job (its result is out: the next job may already run), relearn the rig's model with the job's
        settled scans: the learned correction when one is in use ([jobs] refit_correction, on by default), else
        the parameters ([jobs] refit_calibration, opt-in). Either is adopted only when it predicts held-out
        actuations better; the next job plans on what is beside the rig file then."""
        from optimizer_service.calibration.store import current

        say = lambda text: print(f"mannequin optimizer: {text}", flush=True)  # noqa: E731
        with self._refit_lock:  # one refit at a time writes the files beside the rig
            try:
                now, _ = current(job.rig, self.rig_path)  # the model as it is now (a calibrate since the job started)
            except ConfigError as exc:
                say(f"no refit: {exc}")
                return
            if now.correction_file:
                if job.rig.jobs.refit_correction:
                    from optimizer_service.calibration.learned import refit_correction_after_job

                    refit_correction_after_job(now, self.rig_path, job.run_folder.path, progress=say)
                if job.rig.jobs.refit_calibration:
                    say("parameter refit skipped: a learned correction is in use, and a new calibration would "
                        "leave it behind (mannequin calibrate --correction relearns both)")
            elif job.rig.jobs.refit_calibration:
                from optimizer_service.calibration.store import refit_after_job

                refit_after_job(now, self.rig_path, job.run_folder.path, progress=say)

    def status(self) -> msg.ServiceStatus:
        info = {"run_root": str(self.run_root), "rejected": self.rejected}
        if self.job is not None:
            info["job"] = msg.to_builtins(self.job.status())
        return msg.ServiceStatus(service=SERVICE, rig=self.rig.name, stamp_ns=now_ns(), info=info)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mannequin optimizer", description=(
        "Run the optimizer's job service: it takes shape jobs (mannequin run, resume), one at a time per rig, "
        "drives the rig through the bridge and the scanner, writes each job's run folder as it goes and "
        "publishes its progress."))
    p.add_argument("--rig", metavar="FILE", help=RIG_HELP)
    p.add_argument("--runs", metavar="DIR", help="where run folders go (default: the rig's [jobs] run_dir, "
                                                 "else the per-user data folder ~/.local/share/mannequin/runs)")
    add_zenoh_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        rig = load_rig(args.rig)
        rig_path = Path(args.rig) if args.rig else DEFAULT_RIG
        try:
            rig = with_calibration(rig, rig_path)
        except ConfigError as exc:  # said now; every job that plans on the model is refused with it
            print(f"mannequin optimizer: {exc}: jobs that plan on the skin model are refused until it loads",
                  file=sys.stderr, flush=True)
        given = Path(args.runs).expanduser().resolve() if args.runs else None
        if problem := run_folder_problem(rig, given, option="--runs"):  # not a bare [Errno 13] from mkdir
            raise ConfigError(problem)
        run_root = given or rig.runs_dir(rig.jobs.run_dir)
        run_root.mkdir(parents=True, exist_ok=True)
        ss = ServiceSession(SERVICE, Keys(rig.name), zenoh_config_from_args(args, rig))
        service = OptimizerService(rig, ss, run_root)
        service.rig_path = rig_path
    except (MannequinError, OSError) as exc:
        print(f"mannequin optimizer: {exc}", file=sys.stderr)
        return 1
    stop = stop_on_signals()
    print(f"mannequin optimizer: ready, rig {rig.name!r}, run folders in {run_root}", flush=True)
    try:
        service.serve(stop)
    finally:
        ss.close()
    return 0
