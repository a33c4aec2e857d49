"""``mannequin scanner-calibrate`` on the virtual rig: a zero-pressure scan recovers a known extrinsic offset."""

from __future__ import annotations

import msgspec
import numpy as np
import pytest

from scanner_service.calibrate import calibrate_extrinsic, main
from shared.config import load_rig
from shared.geometry import save_point_cloud
from shared.transforms import invert_transform, make_transform, pose_delta, rotation_about
from simulation.mannequin import read_mesh
from simulation.virtual_scanner import VirtualScanner

r = msgspec.structs.replace


@pytest.fixture(scope="module")
def rig_scan():
    """The sim rig, its core mesh, and one zero-pressure scan (scanner frame) with the true extrinsic.

    At zero pressure the skin lies on the core (stitched on with pre-tension), so the scan is the core's."""
    rig = load_rig()
    verts, tris = read_mesh(rig.resolve(rig.simulation.core_full_mesh))
    scan = VirtualScanner(rig.scanner, seed=3).scan(verts, tris, frame=0)
    return rig, verts, tris, scan


def _offset(t_true, deg, axis, mm):
    off = make_transform(rotation_about(axis, np.radians(deg)), np.asarray(mm) / 1000.0)
    return off @ t_true


@pytest.mark.parametrize("deg, axis, mm", [(3.0, [1, 0.4, 0.2], [20.0, -25.0, 15.0])])
def test_a_known_extrinsic_offset_is_recovered(rig_scan, deg, axis, mm):
    rig, verts, tris, scan = rig_scan
    truth = rig.scanner.extrinsic_np()
    guess = _offset(truth, deg, np.asarray(axis) / np.linalg.norm(axis), mm)
    res = calibrate_extrinsic(scan, verts, tris, guess)
    err_deg, err_mm = pose_delta(invert_transform(truth) @ res.extrinsic)
    print(f"offset {deg} deg / {np.linalg.norm(mm):.1f} mm → error {err_deg:.3f} deg, {err_mm:.2f} mm; "
          f"RMSE {res.rmse_before_m * 1000:.2f} → {res.rmse_after_m * 1000:.2f} mm, "
          f"fitness {res.fitness_before:.2f} → {res.fitness_after:.2f}")
    assert err_deg <= 0.5 and err_mm <= 2.0
    assert res.fitness_after > res.fitness_before and res.rmse_after_m < res.rmse_before_m


def test_the_command_prints_the_extrinsic_to_use(rig_scan, tmp_path, capsys):
    rig, _, _, scan = rig_scan
    truth = rig.scanner.extrinsic_np()
    guess = _offset(truth, 2.5, [0, 0, 1], [10.0, 10.0, 10.0])
    text = (load_rig.__globals__["DEFAULT_RIG"]).read_text()
    rig_file = tmp_path / "rig.toml"
    rows = ", ".join("[" + ", ".join(repr(float(x)) for x in row) + "]" for row in guess)
    rig_file.write_text(text.replace("[scanner]\n", f"[scanner]\nextrinsic = [{rows}]\n", 1))
    (tmp_path / "scan.ply").parent.mkdir(exist_ok=True)
    save_point_cloud(tmp_path / "scan.ply", scan)
    base = ["--rig", str(rig_file), "--scan", str(tmp_path / "scan.ply")]
    # relative paths in the rig file resolve against its folder: point the core mesh at the repo's
    rig_file.write_text(rig_file.read_text().replace("[simulation]\n", "[simulation]\ncore_full_mesh = \""
                                                     + str(rig.resolve(rig.simulation.core_full_mesh)) + "\"\n", 1))
    assert main(base) == 0
    out = capsys.readouterr().out
    assert "change from the rig file's extrinsic: 2.5" in out and "[scanner]\nextrinsic = [" in out
    assert "taken as a zero-pressure scan (a file: no rig to ask whether it was vented)" in out
    block = out.split("extrinsic = [\n", 1)[1].split("\n]", 1)[0]
    got = np.array([[float(x) for x in line.strip(" [],").split(",")] for line in block.splitlines()])
    err_deg, err_mm = pose_delta(invert_transform(truth) @ got)
    assert err_deg <= 0.5 and err_mm <= 2.0
    assert main(base + ["--write"]) == 0
    written = load_rig(rig_file).scanner.extrinsic_np()
    np.testing.assert_allclose(written, got, atol=1e-6)
    assert (tmp_path / "rig.toml.bak").read_text().count("extrinsic = [") == 1
    assert load_rig(rig_file).chambers == rig.chambers  # nothing else changed


def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys):
    (tmp_path / "few.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                                      "property float z\nend_header\n0 0 1\n0 1 1\n1 0 1\n")
    assert main(["--scan", str(tmp_path / "few.ply")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "at least 500" in err[0]
    assert main(["--scan", str(tmp_path / "missing.ply")]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def _state(measured, setpoint=(0.0, 0.0, 0.0, 0.0), mode="inactive"):
    from shared import messages as m

    return m.BridgeState(seq=0, stamp_ns=1, mono_ns=1, mode=mode, measured_kpa=list(measured),
                         setpoint_kpa=list(setpoint), duty=[0.0] * len(measured))


def test_only_a_vented_rig_without_a_job_counts_as_vented():
    from scanner_service.calibrate import VENTED_TOL_KPA, not_vented
    from shared import messages as m

    names = ["chest", "upper_waist", "lower_waist", "belly"]
    noisy = [_state([0.1, -0.2, 0.25, 0.0]), _state([-0.1, 0.2, 0.2, 0.05])]  # within the tolerance on average
    assert not_vented(noisy, None, names) is None
    held = [_state([2.0, 2.01, 0.0, 0.0], [2.0, 2.0, 0.0, 0.0], "active")] * 3
    why = not_vented(held, None, names)
    assert why and "chest 2.00 kPa" in why and "upper_waist 2.01 kPa" in why and "lower_waist" not in why
    assert f"within {VENTED_TOL_KPA:g} kPa" in why and "mannequin vent" in why
    # zero pressure, but a setpoint on its way up, or a job that will move the rig
    rising = [_state([0.0] * 4, [2.0, 2.0, 0.0, 0.0], "active")]
    assert "holds a setpoint (chest 2.00" in not_vented(rising, None, names)
    started = noisy + rising + [_state([0.05] * 4, [0.0] * 4, "inactive")]  # a job began within the window
    assert "holds a setpoint (chest 2.00" in not_vented(started, None, names)
    job = m.JobStatus(job_id="j7", state="running")
    assert "job j7 is running" in not_vented(noisy, job, names)
    assert not_vented(noisy, m.JobStatus(job_id="j6", state="done"), names) is None
    assert "no bridge state" in not_vented([], None, names)

