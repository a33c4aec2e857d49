"""Open-loop shaping (``solvers.openloop``): one actuation planned on the learned model, no scan unless verified.

On a coarse copy of the virtual rig (300 skin nodes, a 160 × 200 px camera, 4 plan iterations) with a learned
correction beside its rig file, learned from the model's own predictions plus seeded noise (so it moves the
physics by little and states a small uncertainty): what is tested is the one-step machine, the plant's
apply-without-scan, the refusal without a correction and the job's run folder; the correction's accuracy is
tests/optimizer/skinmodel/test_learned.py's, the job over Zenoh tests/e2e/test_calibrate.py's.
"""

from __future__ import annotations

import numpy as np
import pytest

from optimizer_service.calibration.fit import CalibrationError, shots_from_run
from optimizer_service.jobs.driver import drive
from optimizer_service.jobs.job import Job, JobError
from optimizer_service.jobs.report import job_result
from optimizer_service.jobs.runlog import JobSpec, RunFolder
from optimizer_service.plants.sim import SimPlant
from optimizer_service.skinmodel.predictor import SkinPredictor
from optimizer_service.skinmodel.reach import plan_open_loop
from optimizer_service.solvers.base import Observation, replay
from optimizer_service.solvers.openloop import OPEN_LOOP_KIND, VERIFIED_KIND, OpenLoopSolver
from optimizer_service.solvers.registry import setup_solver
from shared import messages as msg
from shared.config import RIGS_DIR, load_rig
from shared.errors import LimitError
from shared.geometry import Mesh
from tests.optimizer.rigs import write_correction

A_TARGET = np.array([6.0, 4.5, 7.0, 7.5])


def write_rig(folder, name: str = "coarse.toml"):
    text = (RIGS_DIR / "sim.toml").read_text().replace("[simulation]\n", "[simulation]\nnodes = 300\n")
    text += "\n[scanner.virtual]\nwidth_px = 160\nheight_px = 200\n\n[optimizer]\nplan_iters = 4\n"
    path = folder / name
    path.write_text(text)
    return path


class CountingPlant(SimPlant):
    """The simulated rig, counting its scanned actuations, its actuations without a scan and its captures."""

    def __init__(self, *args, **kw):
        super().__init__(*args, **kw)
        self.scanned = self.applied = self.captures = 0

    def _actuate(self, a_kpa):
        self.scanned += 1
        return super()._actuate(a_kpa)

    def _apply(self, a_kpa):
        self.applied += 1
        return super()._apply(a_kpa)

    def _capture(self, *args, **kw):
        self.captures += 1
        return super()._capture(*args, **kw)


@pytest.fixture(scope="module")
def learned(tmp_path_factory):
    """(rig with its correction, rig path, target: the model's own skin at A_TARGET, the plan on it)."""
    folder = tmp_path_factory.mktemp("openloop")
    path = write_rig(folder)
    write_correction(path)
    rig = load_rig(path, calibration=True)
    state = SkinPredictor(rig).skin.solve(A_TARGET)
    target = Mesh(state.nodes_m.copy(), state.triangles.astype(np.int32), "own_skin")
    return rig, path, target, plan_open_loop(rig, target, pose_mode="fixed")


def solver_on(learned, verify: bool) -> tuple[OpenLoopSolver, object]:
    rig, _, target, plan = learned
    solver, sampler = setup_solver(rig, target, open_loop=True, verify_scan=verify, pose_mode="fixed")
    assert isinstance(solver, OpenLoopSolver)
    return OpenLoopSolver(solver.objective, solver.pose, rig.min_kpa(), rig.max_kpa(), np.zeros(rig.k),
                          solver.options, plan=lambda: plan, verify=verify), sampler


def test_refused_in_one_sentence_without_a_correction(tmp_path, learned):
    rig = load_rig(write_rig(tmp_path), calibration=True)
    with pytest.raises(ValueError, match=r"no learned correction .*`mannequin calibrate --correction`"):
        setup_solver(rig, learned[2], open_loop=True)
    spec = JobSpec(job_id="j", target_name="own_skin", open_loop=True)
    with pytest.raises(JobError, match="mannequin calibrate --correction"):
        Job(rig, spec, learned[2], RunFolder.create(tmp_path / "runs", spec, rig, learned[2]), SimPlant(rig))
    with pytest.raises(ValueError, match="verify_scan"):
        msg.JobSubmit(target_path="body.ply", verify_scan=True)


def test_one_step_machine_asks_once_without_a_scan_and_replays(learned):
    rig, _, _, plan = learned
    solver, _ = solver_on(learned, verify=False)
    trial = solver.ask()
    assert trial.scan is False and trial.kind == OPEN_LOOP_KIND
    np.testing.assert_array_equal(trial.a_kpa, plan.a_kpa)
    rec = solver.tell(Observation.unscanned(trial.a_kpa))
    assert solver.ask() is None and solver.done and len(solver.history) == 1
    # no scan: the record holds the prediction, at the pose the plan placed the target at
    np.testing.assert_array_equal(rec.obs.points_m, plan.points_m)
    assert rec.mean_err_mm == pytest.approx(plan.reach.mean_err_mm, rel=1e-4)
    res = solver.result()
    ol = res.extra["open_loop"]
    assert ol["predicted_mean_err_mm"] == pytest.approx(plan.reach.mean_err_mm, rel=1e-4)
    assert 0 < ol["predicted_std_mm"] <= ol["predicted_std_max_mm"] and ol["measured_mean_err_mm"] is None
    # the logged observation replays into a fresh solver, which then asks for nothing more
    again, _ = solver_on(learned, verify=False)
    assert replay(again, [(rec.a_kpa, rec.obs)]) == 1 and again.ask() is None
    assert again.result().extra["open_loop"] == ol


def test_a_plan_outside_the_limits_is_refused(learned):
    rig, _, _, plan = learned
    solver, _ = solver_on(learned, verify=False)
    bad = type(plan)(**{**plan.__dict__, "a_kpa": rig.max_kpa() + 1.0})
    solver = OpenLoopSolver(solver.objective, solver.pose, rig.min_kpa(), rig.max_kpa(), np.zeros(rig.k),
                            solver.options, plan=lambda: bad)
    with pytest.raises(LimitError, match="outside the limits"):
        solver.ask()


@pytest.mark.parametrize("verify", [False, True])
def test_the_plant_actuates_once_and_scans_only_to_verify(learned, verify):
    rig, _, _, plan = learned
    solver, sampler = solver_on(learned, verify=verify)
    plant = CountingPlant(rig, seed=3)
    out = drive(solver, plant, sampler)
    assert out.state == "done" and out.actuations == plant.actuations == 1, out.reason
    assert (plant.applied, plant.scanned) == ((0, 1) if verify else (1, 0))
    assert plant.captures == (2 if verify else 0)  # the sim's one settled scan is two captures of it
    summary = job_result(out.result, job_id="j", wall_s=0.0)
    assert summary.open_loop and summary.verified == verify and summary.predicted_std_mm > 0
    assert summary.predicted_mean_err_mm == pytest.approx(plan.reach.mean_err_mm, rel=1e-4)
    if verify:  # the plant is the model's physics: the scan shows what was predicted, within the scan's noise
        assert out.result.history[0].kind == VERIFIED_KIND
        assert abs(summary.mean_err_mm - summary.predicted_mean_err_mm) < 0.5, summary
    else:
        assert summary.mean_err_mm is None and summary.D is None and summary.D_history == []


def test_the_logged_prediction_is_never_taken_for_a_scan(learned, tmp_path):
    """A run folder of an unscanned open-loop job holds the prediction: a refit or --from-runs leaves it out."""
    rig, _, target, _ = learned
    solver, _ = solver_on(learned, verify=False)
    rec = solver.tell(Observation.unscanned(solver.ask().a_kpa))
    spec = JobSpec(job_id="ol", target_name="own_skin", pose_mode="fixed", open_loop=True)
    run = RunFolder.create(tmp_path / "runs", spec, rig, target)
    run.append(rec)
    assert [a.kind for a in RunFolder(run.path).actuations()] == [OPEN_LOOP_KIND] and RunFolder(run.path).spec().open_loop
    with pytest.raises(CalibrationError, match="no scanned actuation"):
        shots_from_run(rig, run.path, rig.roi.n_samples)
