"""``mannequin scanner-calibrate``: the scanner → mannequin extrinsic from one scan of the rig at zero pressure.

At zero pressure the skin lies on the rigid core, whose mesh is known, so one scan of it fixes the
scanner's pose: point-to-plane ICP (Open3D) of the scan, in the scanner frame, against the core mesh,
started from the rig's current extrinsic and refined coarse to fine. Fitness and RMSE before and
after are printed with the change, and the result as the ``[scanner] extrinsic`` to put in the rig
file (``--write`` puts it there). The scan comes from a file (points in the scanner frame, e.g. the vendor software's export) or
from the running scanner service (one capture, mapped back to the scanner frame with the current
extrinsic). :func:`calibrate_extrinsic` is the pure part.

A scan of an inflated skin would move the extrinsic by the skin's lift, so a capture is taken only when
the rig is vented: the bridge's ``bridge/state`` shows every chamber within ``VENTED_TOL_KPA`` of 0, no
setpoint above it, and no job is queued, running or paused (:func:`not_vented` decides). A scan from a
file has no rig to ask: it is taken as a zero-pressure scan, and the command says so.
"""

from __future__ import annotations

import argparse
import queue
import re
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from shared.cli import one_line_error
from shared.config import RIG_HELP, RigConfig, load_rig
from shared.errors import MannequinError
from shared.transforms import invert_transform, pose_delta, transform_points

# Correspondence distances of the coarse-to-fine passes (metres): the first catches an extrinsic a few
# centimetres and degrees off, the last is about the scanner's noise.
PASSES_M = (0.04, 0.015, 0.006, 0.003)
TARGET_POINTS = 200_000  # core mesh samples (with normals) the scan is registered against
SOURCE_VOXEL_M = 0.003

# A chamber reading within this of 0 kPa gauge counts as vented: as ``mannequin doctor``'s sensors-zeroed
# check (deploy/doctor.py ZERO_TOL_KPA), so a rig that passes it reads vented here; far below the skin's
# opening pressure (2 kPa), under which the skin lies on the core.
VENTED_TOL_KPA = 0.3
STATE_WINDOW_S = 0.5  # bridge states averaged per chamber (sensor noise) before the capture
STATE_WAIT_S = 5.0  # how long to wait for the bridge's first state
JOB_QUERY_S = 10.0  # how long the optimizer has to say whether a job runs (a loaded machine answers late)
ACTIVE_JOB_STATES = ("queued", "running", "paused")


@dataclass
class CalibrationResult:
    """The new extrinsic (scanner → mannequin) and the registration's quality on record."""

    extrinsic: np.ndarray
    guess: np.ndarray
    n_points: int
    fitness_before: float
    rmse_before_m: float
    fitness_after: float
    rmse_after_m: float
    history: list[tuple[float, float, float]] = field(default_factory=list)  # (max distance, fitness, rmse)

    @property
    def change(self) -> tuple[float, float]:
        """(rotation in degrees, translation in mm) from the guess to the result."""
        return pose_delta(invert_transform(self.guess) @ self.extrinsic)


def _core_target(vertices_m: np.ndarray, triangles: np.ndarray, seed: int):
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(vertices_m, dtype=np.float64)),
                                     o3d.utility.Vector3iVector(np.asarray(triangles, dtype=np.int32)))
    mesh.compute_triangle_normals()
    o3d.utility.random.seed(seed)
    return mesh.sample_points_uniformly(TARGET_POINTS, use_triangle_normal=True)


def calibrate_extrinsic(points_scanner_m: np.ndarray, core_vertices_m: np.ndarray, core_triangles: np.ndarray,
                        guess: np.ndarray, *, seed: int = 0) -> CalibrationResult:
    """Register a zero-pressure scan (scanner frame) onto the core mesh (mannequin frame), from ``guess``."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    pts = np.asarray(points_scanner_m, dtype=np.float64)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) < 500:
        raise MannequinError(f"scanner-calibrate: the scan has {len(pts)} points, at least 500 are needed")
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).voxel_down_sample(SOURCE_VOXEL_M)
    target = _core_target(core_vertices_m, core_triangles, seed)
    guess = np.asarray(guess, dtype=np.float64)
    before = reg.evaluate_registration(source, target, PASSES_M[-1], guess)
    current = guess.copy()
    history = []
    for dist in PASSES_M:
        res = reg.registration_icp(source, target, dist, current, reg.TransformationEstimationPointToPlane(),
                                   reg.ICPConvergenceCriteria(relative_fitness=1e-7, relative_rmse=1e-7,
                                                              max_iteration=60))
        current = np.asarray(res.transformation)
        history.append((dist, float(res.fitness), float(res.inlier_rmse)))
    after = reg.evaluate_registration(source, target, PASSES_M[-1], current)
    return CalibrationResult(current, guess, len(source.points), float(before.fitness), float(before.inlier_rmse),
                             float(after.fitness), float(after.inlier_rmse), history)


# ----------------------------------------------------------------------------------------------------

def _scan_from_file(path: str) -> np.ndarray:
    from shared.geometry import load_point_cloud

    pts, _ = load_point_cloud(path, units="m")
    return pts


class RigNotVented(MannequinError):
    """The rig is (or may be) under pressure: no zero-pressure scan can be taken now."""


def not_vented(states, job, chamber_names: Sequence[str], tol_kpa: float = VENTED_TOL_KPA) -> str | None:
    """Why the rig does not count as vented, or None when it does.

    ``states`` are the bridge's ``BridgeState`` messages of a short window (the mean of each chamber is
    compared, so one noisy reading does not decide); ``job`` is the optimizer's current ``JobStatus``
    (None: no optimizer, or no job). Setpoints count too: any state of the window in which the bridge
    was active with a setpoint above the tolerance means the rig is being inflated.
    """
    if job is not None and job.state in ACTIVE_JOB_STATES:
        return (f"job {job.job_id} is {job.state}: it moves the chambers; cancel it and vent the rig first "
                "(mannequin vent)")
    if not states:
        return "no bridge state arrived, so nothing says the rig is vented"
    mean = np.mean([s.measured_kpa for s in states], axis=0)
    held = [s.setpoint_kpa for s in states if s.mode == "active" and max(abs(x) for x in s.setpoint_kpa) > tol_kpa]
    names = list(chamber_names) if len(chamber_names) == len(mean) else [f"channel {i}" for i in range(len(mean))]
    over = [f"{n} {p:.2f} kPa" for n, p in zip(names, mean) if abs(p) > tol_kpa]
    if over:
        return (f"the chambers are not vented ({', '.join(over)}; vented is within {tol_kpa:g} kPa of 0): "
                "vent the rig first (mannequin vent)")
    if held:
        setpoint = ", ".join(f"{n} {p:.2f}" for n, p in zip(names, held[-1]))
        return f"the bridge holds a setpoint ({setpoint} kPa): vent the rig first (mannequin vent)"
    return None


def _current_job(session, keys):
    """The optimizer's current job (None: no optimizer, or it knows no job); raises if it does not answer."""
    from shared import messages as m
    from shared.session import ServiceAbsent, query_until_routed, services_present

    try:
        r = query_until_routed(session, keys.optimizer_jobs, m.encode(m.JobStatusQuery()), timeout_s=JOB_QUERY_S,
                               present=lambda: "optimizer" in services_present(session, keys, 1.0))
    except ServiceAbsent:
        return None
    if r is None or r.ok is None:
        raise RigNotVented(f"the optimizer is present but did not say within {JOB_QUERY_S:g} s whether a job runs")
    reply = m.decode(r.ok.payload.to_bytes(), m.JobReply)
    return reply.job if reply.ok else None


def _states(inbox: queue.Queue) -> list:
    from shared import messages as m
    from shared.errors import PayloadError

    out = []
    while True:
        try:
            payload = inbox.get_nowait()
        except queue.Empty:
            return out
        try:
            out.append(m.decode(payload, m.BridgeState))
        except PayloadError:
            continue


def _scan_from_service(rig: RigConfig, args) -> np.ndarray:
    from shared.keys import Keys
    from shared.session import ServiceSession, zenoh_config_from_args

    from .client import capture

    keys = Keys(rig.name)
    inbox: queue.Queue[bytes] = queue.Queue()  # the callback only enqueues; decoding happens here
    with ServiceSession("scanner-calibrate", keys, zenoh_config_from_args(args, rig)) as session:
        session.track(session.session.declare_subscriber(keys.bridge_state,
                                                         lambda s: inbox.put(s.payload.to_bytes())))
        job = _current_job(session.session, keys)
        states: list = []
        first_by = time.monotonic() + STATE_WAIT_S
        window_end = None
        while time.monotonic() < (window_end or first_by):
            states += _states(inbox)
            if states and window_end is None:
                window_end = time.monotonic() + STATE_WINDOW_S
            time.sleep(0.02)
        if not states:
            raise RigNotVented(f"no bridge state on {keys.bridge_state} within {STATE_WAIT_S:g} s, so nothing says "
                               "the rig is vented: start the bridge (mannequin up), or scan the vented rig to a "
                               "file and pass --scan FILE")
        if why := not_vented(states, job, rig.chamber_names):
            raise RigNotVented(f"refused: {why}")
        reply = capture(session.session, keys, n_frames=args.frames, timeout_s=args.timeout,
                        requester="scanner-calibrate")
        if why := not_vented(states[-1:] + _states(inbox), None, rig.chamber_names):  # a job could start meanwhile
            raise RigNotVented(f"refused: the rig moved during the capture: {why}")
    if not reply.ok or reply.frame is None:
        raise MannequinError(f"the scanner refused the capture: {reply.reason}")
    pts = reply.frame.points_np().astype(np.float64)
    if reply.frame.frame_id == "mannequin":  # back to the scanner frame with the extrinsic that put it there
        pts = transform_points(invert_transform(rig.scanner.extrinsic_np()), pts)
    return pts


def write_extrinsic(rig_path: Path, extrinsic: np.ndarray) -> Path:
    """Set ``[scanner] extrinsic`` in the rig file (a .bak copy is kept); checked by reading it back."""
    from shared.config import parse_rig

    text = rig_path.read_text()
    rows = ", ".join("[" + ", ".join(f"{x:.6f}" for x in row) + "]" for row in extrinsic)
    line = f"extrinsic = [{rows}]"
    head = re.search(r"(?m)^\[scanner\]\s*$", text)
    if head is None:
        new = text.rstrip("\n") + f"\n\n[scanner]\n{line}\n"
    else:
        nxt = re.search(r"(?m)^\[", text[head.end():])
        end = head.end() + (nxt.start() if nxt else len(text) - head.end())
        table = text[head.end():end]
        old = re.search(r"(?ms)^extrinsic\s*=\s*\[.*?\]\s*,?\s*\]", table)  # one line or several
        table = (table[:old.start()] + line + table[old.end():]) if old else ("\n" + line + table)
        new = text[:head.end()] + table + text[end:]
    got = parse_rig(new, source=str(rig_path), base_dir=rig_path.parent).scanner.extrinsic_np()
    if not np.allclose(got, extrinsic, atol=1e-6):
        raise MannequinError(f"{rig_path}: the extrinsic did not land where expected; file left unchanged")
    backup = rig_path.with_suffix(rig_path.suffix + ".bak")
    shutil.copy2(rig_path, backup)
    rig_path.write_text(new)
    return backup


def _toml(t: np.ndarray) -> str:
    rows = ",\n".join("    [" + ", ".join(f"{x:.6f}" for x in row) + "]" for row in t)
    return f"[scanner]\nextrinsic = [\n{rows},\n]"


class _Parser(argparse.ArgumentParser):
    error = one_line_error  # one line, exit 2, also when main() is called without the dispatcher


def build_parser() -> argparse.ArgumentParser:
    from shared.cli import count, number
    from shared.messages import CAPTURE_TIMEOUT_MAX_S
    from shared.session import add_zenoh_arguments

    p = _Parser(prog="mannequin scanner-calibrate", description=__doc__.split("\n\n")[0],
                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rig", metavar="FILE", help=RIG_HELP)
    p.add_argument("--scan", metavar="FILE", help="a zero-pressure scan in the scanner frame (PLY/PCD, metres), taken "
                                                   "as it is (no rig to ask whether it was vented); default: one "
                                                   "capture from the running scanner service, refused unless the "
                                                   f"bridge reads every chamber within {VENTED_TOL_KPA:g} kPa of 0 "
                                                   "and no job runs")
    p.add_argument("--write", action="store_true", help="write the result into the rig file (keeps a .bak copy)")
    p.add_argument("--frames", type=count(1, 64), default=3, help="frames fused for the capture (1..64, default 3)")
    p.add_argument("--timeout", type=number(0.0, CAPTURE_TIMEOUT_MAX_S, above=True, what="seconds"), default=10.0,
                   metavar="S", help=f"capture timeout in seconds (at most {CAPTURE_TIMEOUT_MAX_S:g}, default 10)")
    add_zenoh_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        from shared.config import DEFAULT_RIG
        from simulation.mannequin import read_mesh

        rig_path = Path(args.rig) if args.rig else DEFAULT_RIG
        rig = load_rig(rig_path)

        core = rig.resolve(rig.simulation.core_full_mesh)
        try:
            verts, tris = read_mesh(core)
        except (OSError, FileNotFoundError, RuntimeError) as exc:
            raise MannequinError(f"cannot read the core mesh {core}: {exc}") from None
        if args.scan:
            pts = _scan_from_file(args.scan)
            print(f"{args.scan}: taken as a zero-pressure scan (a file: no rig to ask whether it was vented)")
        else:
            try:
                pts = _scan_from_service(rig, args)
            except MannequinError as exc:  # the stack, not the arguments: exit 1
                print(f"mannequin scanner-calibrate: {exc}", file=sys.stderr)
                return 1
        res = calibrate_extrinsic(pts, verts, tris, rig.scanner.extrinsic_np())
        backup = write_extrinsic(rig_path, res.extrinsic) if args.write else None
    except (MannequinError, OSError) as exc:
        print(f"mannequin scanner-calibrate: {exc}", file=sys.stderr)
        return 2
    deg, mm = res.change
    print(f"scan: {res.n_points} points after a {SOURCE_VOXEL_M * 1000:g} mm voxel grid; core mesh {core.name}")
    print(f"before: fitness {res.fitness_before:.3f}, RMSE {res.rmse_before_m * 1000:.2f} mm "
          f"(within {PASSES_M[-1] * 1000:g} mm)")
    print(f"after:  fitness {res.fitness_after:.3f}, RMSE {res.rmse_after_m * 1000:.2f} mm")
    print(f"change from the rig file's extrinsic: {deg:.3f} deg, {mm:.2f} mm")
    if res.fitness_after < 0.5:
        print("warning: under half the scan lies on the core after registration; check that the rig is at "
              "zero pressure and the scan shows the core", file=sys.stderr)
    if backup is not None:
        print(f"written to {rig_path} (old file: {backup.name}); restart the scanner service to use it")
    else:
        print("put this in the rig file (or run again with --write):\n" + _toml(res.extrinsic))
    return 0
