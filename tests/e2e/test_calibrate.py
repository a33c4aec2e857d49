"""``mannequin calibrate`` against the running virtual rig over Zenoh (sim, bridge, scanner, optimizer as processes).

The sim runs the test rig (pre-stretch 1.03, 600 nodes); bridge, scanner, optimizer and calibrate run a
copy of it with a wrong pre-stretch (1.07) and refits after jobs on, so a calibration has something to
find and the optimizer plans on it. Few actuations, a coarse model: the sequence, its progress and how it
ends (vented, exit codes, the calibration kept or untouched), the optimizer picking the calibration up and
refitting after a job are what is tested here; the fit's accuracy is tests/optimizer/calibration/test_calibration.py's.
"""

from __future__ import annotations

import json
import re
import signal
from pathlib import Path

import numpy as np
import pytest

from optimizer_service.calibration.learned import correction_shots_path
from shared import messages as msg
from shared.config import calibration_path, correction_path, load_rig
from tests.e2e.stack import LocalStack, Progress, submit, write_test_rig
from tests.optimizer.rigs import write_correction
from tests.support import Proc, mannequin, wait_until

pytestmark = pytest.mark.slow

ARGS = ("--actuations", "3", "--holdout", "1", "--nodes", "300", "--no-footprints", "--max-evals", "3")


def write_model(plant_path, name: str, *, pause_timeout_s: float = 90.0):
    """The plant's rig file with a wrong pre-stretch, refits after jobs on, shorter waits for a settled shape."""
    text = plant_path.read_text().replace("[simulation]\n", "[simulation]\nprestretch = 1.07\n", 1)
    text = text.replace("pause_timeout_s = 90.0", f"pause_timeout_s = {pause_timeout_s}\nshape_timeout_s = 20.0\n"
                        "refit_calibration = true")
    path = plant_path.with_name(name)
    path.write_text(text)
    return path


class PlantStack(LocalStack):
    """The sim on the plant's rig file, every other service on the model's."""

    def __init__(self, plant_path, *args):
        super().__init__(*args)
        self.plant_path = plant_path

    def start(self, name: str, timeout_s: float = 90.0) -> Proc:
        model, self.rig_path = self.rig_path, self.plant_path if name == "sim" else self.rig_path
        try:
            return super().start(name, timeout_s)
        finally:
            self.rig_path = model


@pytest.fixture(scope="module")
def make_stack():
    def make(folder, endpoint):
        write_test_rig(folder, nodes=600)  # a coarser sim: its equilibrium keeps up with the scans under load
        return PlantStack(folder / "rig.toml", write_model(folder / "rig.toml", "model.toml"), endpoint, folder)

    return make


@pytest.fixture(scope="module")
def model_rig(stack):
    return stack.rig_path


def calibrate(stack, model_rig, name: str, *extra: str) -> Proc:
    return Proc(mannequin("calibrate", "--rig", str(model_rig), "--connect", stack.endpoint, *ARGS, *extra), name,
                stack.log_dir)


def bridge_measured_kpa(client, keys) -> np.ndarray:
    sub = client.declare_subscriber(keys.bridge_state)
    try:
        sample = wait_until(sub.try_recv, 10, "a bridge state")
        return np.asarray(msg.decode(sample.payload.to_bytes(), msg.BridgeState).measured_kpa)
    finally:
        sub.undeclare()


def test_calibrate_over_zenoh_settles_scans_vents_and_keeps_the_calibration(stack, client, keys, model_rig):
    p = calibrate(stack, model_rig, "calibrate-1", "--correction")
    code = p.popen.wait(600)
    out = p.output
    assert code == 0, out[-3000:]
    for line in ("fit 1/3: a = ", "fit 3/3", "held-out 1/1", "sequence done: rig vented"):
        assert line in out, out[-3000:]
    # then the learned correction on the calibrated model, from the same actuations (adopted or not: it says which)
    assert re.search(r"learned correction \(response, [23] actuations, .*held-out error [0-9.]+ mm physics alone", out), out[-3000:]
    cal = load_rig(model_rig, calibration=True).calibration
    # a scan of a skin that had not settled (the sim's equilibrium late under load) is left out, and says so
    left_out = out.count("mannequin calibrate: left out ")
    assert cal is not None and cal.nodes == 300, out[-3000:]
    assert cal.actuations_fit + cal.actuations_heldout + left_out == 4 and cal.actuations_fit >= 2, out[-3000:]
    assert cal.heldout_after_mm < cal.heldout_before_mm, out[-3000:]
    assert calibration_path(model_rig).with_suffix(".png").is_file()
    rig = load_rig(model_rig)
    assert np.max(np.abs(bridge_measured_kpa(client, keys))) <= rig.jobs.rest_tol_kpa
    # mannequin status shows the calibration's age and held-out error
    status = Proc(mannequin("status", "--rig", str(model_rig), "--connect", stack.endpoint), "status", stack.log_dir)
    assert status.popen.wait(60) == 0, status.output
    assert f"held-out error {cal.heldout_after_mm:.2f} mm" in status.output and "h old" in status.output
    assert "learned correction: " in status.output, status.output
    # the jobs below test the parameter refit, which runs only while no learned correction is in use
    correction_path(model_rig).unlink(missing_ok=True)
    correction_shots_path(model_rig).unlink(missing_ok=True)


def test_ctrl_c_vents_the_rig_leaves_the_calibration_and_exits_130(stack, client, keys, model_rig):
    before = calibration_path(model_rig).read_bytes()
    p = calibrate(stack, model_rig, "calibrate-2")
    p.wait_for(r"fit 1/3: a = ", 300)
    p.signal(signal.SIGINT)
    assert p.popen.wait(120) == 130, p.output[-3000:]
    assert "cancelled: rig vented" in p.output and "left as it was" in p.output, p.output[-3000:]
    assert calibration_path(model_rig).read_bytes() == before
    assert np.max(np.abs(bridge_measured_kpa(client, keys))) <= load_rig(stack.rig_path).jobs.rest_tol_kpa


def test_a_killed_scanner_ends_it_with_the_reason_and_the_rig_vented(stack, client, keys, model_rig):
    impatient = write_model(stack.plant_path, "impatient.toml", pause_timeout_s=6.0)  # fails 6 s after the scanner went
    calibration_path(impatient).write_bytes(calibration_path(model_rig).read_bytes())
    before = calibration_path(impatient).read_bytes()
    p = calibrate(stack, impatient, "calibrate-3")
    try:
        p.wait_for(r"fit 1/3: a = ", 300)
        stack.kill("scanner")
        assert p.popen.wait(180) == 1, p.output[-3000:]
    finally:
        if "scanner" not in stack.procs:
            stack.start("scanner")
    last = p.output.splitlines()[-1]
    assert last.startswith("mannequin calibrate: failed: scanner") and "rig vented" in last, p.output[-3000:]
    assert calibration_path(impatient).read_bytes() == before
    assert np.max(np.abs(bridge_measured_kpa(client, keys))) <= load_rig(stack.rig_path).jobs.rest_tol_kpa


def test_the_next_job_plans_on_the_calibration_and_refits_it_after(stack, client, keys, model_rig):
    """The optimizer started before the calibration existed: its next job re-reads it, and after the job the
    service refits it with the job's log ([jobs] refit_calibration) and writes the before/after into the report."""
    before = calibration_path(model_rig).read_bytes()
    p = Progress(client, keys)
    try:
        # two actuations are data enough for a refit (what is tested here); the default's convergence is test_end_to_end's
        reply = submit(client, keys, solver=None, options={"max_actuations": 2})
        assert reply.ok, reply.reason
        res = wait_until(lambda: p.result(reply.job.job_id), 400, "the job's result")
    finally:
        p.close()
    assert res.state == "done" and res.actuations >= 1, res.reason
    stack.procs["optimizer"].wait_for(r"model calibration reloaded: model: calibrated", 5)
    result_json = Path(res.run_dir) / "result.json"
    refit = wait_until(lambda: json.loads(result_json.read_text()).get("refit"), 400, "the refit in result.json")
    assert refit["first_actuation_before_mm"] > 0 and refit["first_actuation_after_mm"] > 0, refit
    job_fit = res.actuations - res.actuations // 3  # every third of the job's actuations is held out
    assert 2 <= refit["actuations_fit"] <= 3 + job_fit, refit
    assert (calibration_path(model_rig).read_bytes() != before) == refit["adopted"], refit
    stack.procs["optimizer"].wait_for(r"refit: .*prediction error at the job's first actuation", 30)


def _bridge_status(client, keys) -> dict:
    replies = [r for r in client.get(keys.bridge_status, timeout=10) if r.ok is not None]
    return msg.decode(replies[0].ok.payload.to_bytes(), msg.ServiceStatus).info


def _scanner_status(client, keys) -> dict:
    replies = [r for r in client.get(keys.scanner_status, timeout=10) if r.ok is not None]
    return msg.decode(replies[0].ok.payload.to_bytes(), msg.ServiceStatus).info


def test_an_open_loop_job_actuates_once_scans_only_to_verify_and_vents(stack, client, keys, model_rig):
    """Refused without a learned correction; with one (written here for the model as it is now), one accepted
    setpoint, then the vent; no capture unless --verify asks for one settled scan, and only that scan is data for
    the refit after the job (this correction keeps no data: the refit says so and leaves it)."""
    correction_path(model_rig).unlink(missing_ok=True)
    reply = submit(client, keys, solver=None, open_loop=True, pose_mode="fixed")
    assert not reply.ok and "mannequin calibrate --correction" in reply.reason, reply.reason
    write_correction(model_rig)
    tol = load_rig(stack.rig_path).jobs.rest_tol_kpa
    for verify in (False, True):
        bridge, scanner = _bridge_status(client, keys)["counters"], _scanner_status(client, keys)
        p = Progress(client, keys)
        try:
            reply = submit(client, keys, solver=None, open_loop=True, verify_scan=verify, pose_mode="fixed")
            assert reply.ok, reply.reason
            res = wait_until(lambda: p.result(reply.job.job_id), 400, "the open-loop job's result")
        finally:
            p.close()
        assert res.state == "done" and res.actuations == 1 and res.open_loop and res.verified == verify, res.reason
        assert res.predicted_mean_err_mm > 0 and res.predicted_std_mm > 0 and res.rest.startswith("vented"), res
        assert (res.mean_err_mm is not None) == verify, res
        after_bridge, after_scanner = _bridge_status(client, keys)["counters"], _scanner_status(client, keys)
        assert after_bridge["accepted_setpoints"] - bridge["accepted_setpoints"] == 1
        assert after_bridge["vents"] - bridge["vents"] == 1
        captures = after_scanner["captures_ok"] - scanner["captures_ok"]
        assert captures >= 2 if verify else captures == 0  # a settled scan: captures until two agree
        assert np.max(np.abs(bridge_measured_kpa(client, keys))) <= tol
        report = json.loads((Path(res.run_dir) / "result.json").read_text())["model"]
        assert report["correction"]["kind"] == "response" and report["correction"]["actuations_fit"] == 4, report
    stack.procs["optimizer"].wait_for(r"correction refit: not refitted: .*correction\.shots\.npz: missing", 60)


def test_kill_9_of_calibrate_vents_the_rig_and_an_optimizer_restart_during_it_does_not(stack, client, keys, model_rig):
    """The calibration's setpoints are its own (source client-calibrate, its session's token): the bridge holds
    them through an optimizer restart and vents them when calibrate dies. Last in the module: the restarted
    optimizer has the calibration from its start (the test above needs one started before it existed)."""
    written = calibration_path(model_rig)
    before = written.read_bytes() if written.is_file() else None
    p = calibrate(stack, model_rig, "calibrate-kill")
    try:
        p.wait_for(r"fit 1/3: a = ", 300)
        stack.kill("optimizer")  # kill -9 and a restart, as the launcher would do
        stack.start("optimizer")
        p.wait_for(r"fit 2/3: a = ", 300)  # not vented under it: the sequence carries on
        wait_until(lambda: _bridge_status(client, keys)["setpoint_source"] == "client-calibrate"
                   and max(_bridge_status(client, keys)["setpoint_kpa"]) > 0, 60, "calibrate's third setpoint in force")
    finally:
        p.signal(signal.SIGKILL)  # a crash: no vent of its own
        p.popen.wait(10)
    stack.procs["bridge"].wait_for(r"client-calibrate vanished \(its liveliness token went away\)", 30)
    tol = load_rig(stack.rig_path).jobs.rest_tol_kpa
    wait_until(lambda: np.max(np.abs(bridge_measured_kpa(client, keys))) <= tol, 60, "the rig vented")
    assert (written.read_bytes() if written.is_file() else None) == before
