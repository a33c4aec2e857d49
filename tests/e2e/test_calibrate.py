"""``mannequin calibrate`` against the running virtual rig over Zenoh (sim, bridge, scanner, optimizer as processes).

The model to calibrate is a copy of the stack's rig file with a wrong pre-stretch (1.07, the skin the
sim runs has 1.03) and a coarse mesh, so a calibration has something to find; the copy also waits
only a few seconds for a missing service. Few actuations: the sequence, its progress and how it ends
(vented, exit codes, the calibration kept or untouched) are what is tested here; the fit's accuracy is
tests/optimizer/test_calibration.py's.
"""

from __future__ import annotations

import signal

import numpy as np
import pytest

from shared import messages as msg
from shared.config import calibration_path, load_rig
from tests.support import Proc, mannequin, wait_until

pytestmark = pytest.mark.slow

ARGS = ("--actuations", "2", "--holdout", "1", "--nodes", "300", "--no-footprints", "--max-evals", "3")


def write_model(stack, name: str, *, pause_timeout_s: float = 90.0):
    text = stack.rig_path.read_text().replace("[simulation]\n", "[simulation]\nprestretch = 1.07\n", 1)
    text = text.replace("pause_timeout_s = 90.0", f"pause_timeout_s = {pause_timeout_s}\nshape_timeout_s = 20.0")
    path = stack.rig_path.with_name(name)
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def model_rig(stack):
    return write_model(stack, "model.toml")


def calibrate(stack, model_rig, name: str) -> Proc:
    return Proc(mannequin("calibrate", "--rig", str(model_rig), "--connect", stack.endpoint, *ARGS), name, stack.log_dir)


def bridge_measured_kpa(client, keys) -> np.ndarray:
    sub = client.declare_subscriber(keys.bridge_state)
    try:
        sample = wait_until(sub.try_recv, 10, "a bridge state")
        return np.asarray(msg.decode(sample.payload.to_bytes(), msg.BridgeState).measured_kpa)
    finally:
        sub.undeclare()


def test_calibrate_over_zenoh_settles_scans_vents_and_keeps_the_calibration(stack, client, keys, model_rig):
    p = calibrate(stack, model_rig, "calibrate-1")
    code = p.popen.wait(600)
    out = p.output
    assert code == 0, out[-3000:]
    for line in ("fit 1/2: a = ", "fit 2/2", "held-out 1/1", "sequence done: rig vented"):
        assert line in out, out[-3000:]
    cal = load_rig(model_rig).calibration
    assert cal is not None and cal.nodes == 300 and cal.actuations_fit == 2 and cal.actuations_heldout == 1
    assert cal.heldout_after_mm < cal.heldout_before_mm
    assert calibration_path(model_rig).with_suffix(".png").is_file()
    rig = load_rig(stack.rig_path)
    assert np.max(np.abs(bridge_measured_kpa(client, keys))) <= rig.jobs.rest_tol_kpa
    # mannequin status shows the calibration's age and held-out error
    status = Proc(mannequin("status", "--rig", str(model_rig), "--connect", stack.endpoint), "status", stack.log_dir)
    assert status.popen.wait(60) == 0, status.output
    assert f"held-out error {cal.heldout_after_mm:.2f} mm" in status.output and "h old" in status.output


def test_ctrl_c_vents_the_rig_leaves_the_calibration_and_exits_130(stack, client, keys, model_rig):
    before = calibration_path(model_rig).read_bytes()
    p = calibrate(stack, model_rig, "calibrate-2")
    p.wait_for(r"fit 1/2: a = ", 300)
    p.signal(signal.SIGINT)
    assert p.popen.wait(120) == 130, p.output[-3000:]
    assert "cancelled: rig vented" in p.output and "left as it was" in p.output, p.output[-3000:]
    assert calibration_path(model_rig).read_bytes() == before
    assert np.max(np.abs(bridge_measured_kpa(client, keys))) <= load_rig(stack.rig_path).jobs.rest_tol_kpa


def test_a_killed_scanner_ends_it_with_the_reason_and_the_rig_vented(stack, client, keys, model_rig):
    impatient = write_model(stack, "impatient.toml", pause_timeout_s=6.0)  # fails 6 s after the scanner went
    calibration_path(impatient).write_bytes(calibration_path(model_rig).read_bytes())
    before = calibration_path(impatient).read_bytes()
    p = calibrate(stack, impatient, "calibrate-3")
    try:
        p.wait_for(r"fit 1/2: a = ", 300)
        stack.kill("scanner")
        assert p.popen.wait(180) == 1, p.output[-3000:]
    finally:
        if "scanner" not in stack.procs:
            stack.start("scanner")
    last = p.output.splitlines()[-1]
    assert last.startswith("mannequin calibrate: failed: scanner") and "rig vented" in last, p.output[-3000:]
    assert calibration_path(impatient).read_bytes() == before
    assert np.max(np.abs(bridge_measured_kpa(client, keys))) <= load_rig(stack.rig_path).jobs.rest_tol_kpa
