"""A job's run folder: everything needed to inspect it or resume it after a crash.

::

    RUN_DIR/
      job.json          what was asked (solver, options, initial pressures, pose mode, seed)
      rig.json          the rig configuration the job ran with
      target.ply        the target mesh (metres, the frame it was given in)
      actuations.jsonl  one line per actuation, appended and flushed to disk before the next one
      result.json       the final result (absent while running or after a crash)
      events.log        human-readable notes (pauses, faults)
      model/            the files the rig's skin model reads (core meshes, the learned correction), so
                        that a solver that plans on the model replays from the folder alone

A line is written only after its actuation's scan was evaluated, and is flushed and fsync'ed, so a
``kill -9`` loses at most the actuation in flight. A torn last line (a crash or a full disk mid-write)
is ignored on reading, cut off by a failing append itself, and cut off on resuming (``recover_log``,
said in events.log and the job's events) before anything is appended. Every other file is written
atomically (``shared.files``: a temporary file, fsync, rename, fsync of the folder). Floats are
written with Python's shortest round-trip repr, so replaying the log gives the solver bit-identical
observations.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import msgspec
import numpy as np

from shared.config import RigConfig
from shared.errors import MannequinError
from shared.registry import DEFAULT_SOLVER
from shared.files import atomic_path, fsync_dir, write_atomic
from shared.geometry import Mesh, load_mesh, save_mesh
from shared.units import now_ns

from optimizer_service.solvers.base import Observation, Record


LOG = "actuations.jsonl"
REGISTRATION = "registration.json"  # how a target cut from a full-body scan was registered
TAIL_CHUNK_BYTES = 1 << 16  # the log's tail is searched backwards for its last newline in chunks of this
MODEL_DIR = "model/"
MODEL_FILES = ("core_full_mesh", "core_roi_mesh")  # what simulation.world's skin model reads from disk
CORRECTION_FILE = "correction.npz"  # model/ copy of the learned correction the job plans on (rig.correction_file)


class RunFolderError(MannequinError):
    """A run folder that is missing pieces or holds something we cannot read (names the file)."""


class JobSpec(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    """What a job was asked to do (``job.json``)."""

    job_id: str
    target_name: str
    solver: str = DEFAULT_SOLVER
    options: dict[str, bool | int | float | str] = {}
    initial_kpa: list[float] | None = None
    max_steps: int | None = None
    pose_mode: str | None = None
    seed: int = 0
    created_ns: int = 0
    reach: bool = False  # compute the best reachable (mannequin reach) before the job
    open_loop: bool = False  # one actuation planned on the learned model, no scan (solvers.openloop) ...
    verify_scan: bool = False  # ... but one verification scan of it


Vector = list[float]
Points = list[list[float]]


class LogLine(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    """The schema of one line of ``actuations.jsonl``: the trial, its observation and what it scored."""

    actuation: int
    step: int
    kind: str
    a_kpa: Vector
    pressure_kpa: Vector
    points_m: Points
    normals: Points
    noise_mm: float | None = None  # the observation's sample noise; None: unknown
    repeat_points_m: Points | None = None
    repeat_normals: Points | None = None
    D: float
    mean_err_mm: float
    max_err_mm: float
    pose: Points
    stamp_ns: int = 0  # when it was logged (0: not known)

    @classmethod
    def of(cls, rec: Record, stamp_ns: int) -> "LogLine":
        o = rec.obs
        return cls(actuation=rec.actuation, step=rec.step, kind=rec.kind, a_kpa=_floats(rec.a_kpa),
                   pressure_kpa=_floats(o.pressure_kpa), points_m=_floats(o.points_m), normals=_floats(o.normals),
                   noise_mm=float(o.noise_mm) if np.isfinite(o.noise_mm) else None,
                   repeat_points_m=None if o.repeat_points_m is None else _floats(o.repeat_points_m),
                   repeat_normals=None if o.repeat_normals is None else _floats(o.repeat_normals),
                   D=float(rec.D), mean_err_mm=float(rec.mean_err_mm), max_err_mm=float(rec.max_err_mm),
                   pose=_floats(rec.pose), stamp_ns=int(stamp_ns))

    def logged(self) -> "LoggedActuation":
        arr = lambda x: None if x is None else np.asarray(x, np.float64)  # noqa: E731
        obs = Observation(arr(self.points_m), arr(self.normals), arr(self.pressure_kpa),
                          float("nan") if self.noise_mm is None else self.noise_mm,
                          arr(self.repeat_points_m), arr(self.repeat_normals))
        return LoggedActuation(self.actuation, self.step, self.kind, arr(self.a_kpa), obs, self.D, self.mean_err_mm,
                               self.max_err_mm)


LOG_ENCODER = msgspec.json.Encoder()
LOG_DECODER = msgspec.json.Decoder(LogLine)


@dataclass(frozen=True)
class LoggedActuation:
    """One line of ``actuations.jsonl``, decoded."""

    actuation: int
    step: int
    kind: str
    a_kpa: np.ndarray
    obs: Observation
    D: float
    mean_err_mm: float
    max_err_mm: float


def _floats(a) -> list:
    return np.asarray(a, dtype=np.float64).tolist()


class RunFolder:
    """Writes and reads one job's run folder."""

    def __init__(self, path: str | Path):
        self.path = Path(path)

    # -- writing --------------------------------------------------------------------------------------
    @classmethod
    def create(cls, root: str | Path, spec: JobSpec, rig: RigConfig, target: Mesh) -> "RunFolder":
        path = Path(root) / spec.job_id
        path.mkdir(parents=True, exist_ok=False)
        run = cls(path)
        run._write_json("job.json", msgspec.to_builtins(spec))
        run._write_json("rig.json", msgspec.to_builtins(run._keep_model_files(rig)))
        with atomic_path(path / "target.ply") as tmp:
            save_mesh(tmp, target)
        (path / LOG).touch()
        fsync_dir(path)
        fsync_dir(path.parent)  # the folder itself
        return run

    def _keep(self, src: Path, name: str) -> str:
        (self.path / MODEL_DIR).mkdir(exist_ok=True)
        with atomic_path(self.path / MODEL_DIR / name) as tmp:
            shutil.copyfile(src, tmp)
        return f"{MODEL_DIR}{name}"

    def _keep_model_files(self, rig: RigConfig) -> RigConfig:
        """Copy the files the skin model reads (its meshes, the learned correction) into model/ and point the saved
        rig at them (relative)."""
        changes = {}
        for field in MODEL_FILES:
            src = rig.resolve(getattr(rig.simulation, field))
            if src.is_file():
                changes[field] = self._keep(src, f"{field}{src.suffix}")
        if changes:
            rig = msgspec.structs.replace(rig, simulation=msgspec.structs.replace(rig.simulation, **changes))
        if rig.correction_file:  # read when the job plans on the model: the job plans on this copy
            rig = msgspec.structs.replace(rig, correction_file=self._keep(Path(rig.correction_file), CORRECTION_FILE))
        return rig

    def _write_json(self, name: str, obj) -> None:
        write_atomic(self.path / name, json.dumps(obj, indent=1))  # a reader never sees half a file

    def append(self, rec: Record) -> None:
        """Append one actuation and force it to disk before returning.

        A write that fails part-way (a full disk) is cut back off before the error goes on, so the log
        never holds half a line that the next append would run into.
        """
        line = LogLine.of(rec, now_ns())
        if not all(np.isfinite((line.D, line.mean_err_mm, line.max_err_mm))):
            raise RunFolderError(f"actuation {rec.actuation}: D or the errors are not finite; not logged")
        data = memoryview(LOG_ENCODER.encode(line) + b"\n")
        fd = os.open(self.path / LOG, os.O_WRONLY | os.O_APPEND)
        try:
            start = os.fstat(fd).st_size
            try:
                while data:
                    data = data[os.write(fd, data):]
                os.fsync(fd)
            except BaseException:
                with contextlib.suppress(OSError):
                    os.ftruncate(fd, start)
                raise
        finally:
            os.close(fd)

    def recover_log(self) -> str | None:
        """Cut a torn last line off the log (a write cut short by a crash or a full disk), so that appends
        go on from the last whole line; returns what was cut, for the job's events, or None."""
        p = self.path / LOG
        if not p.exists():
            raise RunFolderError(f"{p}: missing (is {self.path} a run folder?)")
        with open(p, "r+b") as f:
            size = f.seek(0, os.SEEK_END)
            keep = 0
            pos = size
            while pos > 0:
                step = min(TAIL_CHUNK_BYTES, pos)
                pos -= step
                f.seek(pos)
                newline = f.read(step).rfind(b"\n")
                if newline >= 0:
                    keep = pos + newline + 1
                    break
            if keep == size:
                return None
            f.seek(0)
            whole = f.read(keep).count(b"\n")
            f.truncate(keep)
            f.flush()
            os.fsync(f.fileno())
        return (f"{LOG}: cut a torn last line ({size - keep} bytes after line {whole}, a write cut short by a "
                f"crash or a full disk); the log goes on from its {whole} whole lines")

    def note(self, text: str) -> None:
        """A line of events.log; a note that cannot be written (a full disk) is said on stderr, never raised:
        it must not stop a job from bringing the rig to rest."""
        try:
            with open(self.path / "events.log", "a") as f:
                f.write(f"{now_ns()} {text}\n")
        except OSError as exc:
            print(f"mannequin optimizer: {self.path / 'events.log'}: not written ({exc}): {text}",
                  file=sys.stderr, flush=True)

    def write_result(self, result: dict) -> None:
        self._write_json("result.json", result)

    def write_registration(self, registration_json: str | None) -> Path | None:
        """Keep the target's registration (``targets.loading.registration_json``: JSON text) beside the
        result; nothing for a target that already was an RoI (None)."""
        if registration_json is None:
            return None
        self.path.mkdir(parents=True, exist_ok=True)
        write_atomic(self.path / REGISTRATION, json.dumps(json.loads(registration_json), indent=1))
        return self.path / REGISTRATION

    # -- reading --------------------------------------------------------------------------------------
    def spec(self) -> JobSpec:
        return msgspec.convert(self._read_json("job.json"), JobSpec)

    def rig(self) -> RigConfig:
        """The rig the job started with; its model files are the folder's own copies (wherever it is now)."""
        try:
            rig = msgspec.convert(self._read_json("rig.json"), RigConfig)
        except msgspec.ValidationError as exc:
            raise RunFolderError(f"{self.path / 'rig.json'}: {exc}") from None
        kept = {f: str(self.path.resolve() / getattr(rig.simulation, f)) for f in MODEL_FILES
                if getattr(rig.simulation, f).startswith(MODEL_DIR)}
        for field, p in kept.items():
            if not Path(p).is_file():
                raise RunFolderError(f"{p}: missing (the skin model's `simulation.{field}` of this run)")
        if kept:
            rig = msgspec.structs.replace(rig, simulation=msgspec.structs.replace(rig.simulation, **kept))
        if rig.correction_file:
            corr = self.path.resolve() / rig.correction_file
            if not corr.is_file():
                raise RunFolderError(f"{corr}: missing (the learned correction this run planned on)")
            rig = msgspec.structs.replace(rig, correction_file=str(corr))
        return rig

    def target(self) -> Mesh:
        return load_mesh(self.path / "target.ply", units="m")

    def result(self) -> dict | None:
        return self._read_json("result.json") if (self.path / "result.json").exists() else None

    def registration(self) -> dict | None:
        """The target's registration, or None for a target that was an RoI already."""
        return self._read_json(REGISTRATION) if (self.path / REGISTRATION).exists() else None

    def _read_json(self, name: str):
        p = self.path / name
        try:
            return json.loads(p.read_text())
        except FileNotFoundError:
            raise RunFolderError(f"{p}: missing (is {self.path} a run folder?)") from None
        except json.JSONDecodeError as exc:
            raise RunFolderError(f"{p}: not valid JSON: {exc}") from None

    def actuations(self) -> list[LoggedActuation]:
        """Every complete line of the log, in order; a torn last line is dropped."""
        p = self.path / LOG
        if not p.exists():
            raise RunFolderError(f"{p}: missing (is {self.path} a run folder?)")
        out: list[LoggedActuation] = []
        lines = p.read_text().split("\n")
        for i, line in enumerate(lines):
            if not line.strip():
                continue
            try:
                out.append(LOG_DECODER.decode(line).logged())
            except msgspec.ValidationError as exc:  # whole JSON with a wrong value: damaged, never torn
                raise RunFolderError(f"{p}: line {i + 1} is damaged: {exc}") from None
            except msgspec.DecodeError as exc:
                if i >= len(lines) - 2:  # the last line: torn by a crash mid-write
                    break
                raise RunFolderError(f"{p}: line {i + 1} is damaged: {exc}") from None
            if out[-1].actuation != len(out):
                raise RunFolderError(f"{p}: line {i + 1} holds actuation {out[-1].actuation}, expected {len(out)}")
        return out
