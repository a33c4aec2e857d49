"""Rig identification (optimizer_service/calibration.py) on a coarse rig: known offsets recovered, bad data
refused with a reason and an existing calibration left intact, a worse calibration not adopted, atomic write."""

from __future__ import annotations

import json
import os

import msgspec
import numpy as np
import pytest

from optimizer_service.app.calibrate import main
from optimizer_service.calibration.fit import CalibrationError, GROUPS, ParamModel, Shot, VIF_LIMIT, check_shot, design, fit, screen_outliers, shot_from_measurement
from optimizer_service.calibration.sequence import acquire
from optimizer_service.calibration.store import current, fitted_groups, load_shots, refit_after_job, save_shots, summary, write_calibration
from optimizer_service.skinmodel.predictor import calibrated_camera, calibrated_rig
from optimizer_service.plants.base import Measurement
from optimizer_service.core.sampling import Sampler
from optimizer_service.plants.sim import SimPlant
from shared.config import DEFAULT_RIG, calibration_path, load_rig
from tests.optimizer.rigs import job_run_folder

GAIN = np.array([1.04, 0.96, 1.0, 1.03])
OFFSET_KPA = np.array([0.3, -0.2, 0.0, 0.25])
MOUNT_MM = np.array([0.0, 1.5, 2.0])  # the plant's camera is this far off its configured extrinsic


def coarse(rig):
    """300 skin nodes and a 128 × 160 camera: the same physics, fast enough for a test."""
    sim = msgspec.structs.replace(rig.simulation, nodes=300)
    virtual = msgspec.structs.replace(rig.scanner.virtual, width_px=128, height_px=160)
    return msgspec.structs.replace(rig, simulation=sim, scanner=msgspec.structs.replace(rig.scanner, virtual=virtual))


def mismatched(rig):
    """The same skin read through off sensors (gain, offset) and a camera mounted off by MOUNT_MM."""
    chambers = []
    for c, g, o in zip(rig.chambers, GAIN, OFFSET_KPA):
        kpc = c.sensor.kpa_per_count
        sensor = msgspec.structs.replace(c.sensor, kpa_per_count=float(kpc / g),
                                        offset_counts=float(c.sensor.offset_counts + o / kpc))
        chambers.append(msgspec.structs.replace(c, sensor=sensor))
    ext = np.array(rig.scanner.extrinsic)
    ext[:3, 3] += MOUNT_MM / 1000.0
    return msgspec.structs.replace(rig, chambers=chambers,
                                   scanner=msgspec.structs.replace(rig.scanner, extrinsic=ext.tolist()))


@pytest.fixture(scope="module")
def setup():
    rig = coarse(load_rig())
    plant = SimPlant(rig, plant_rig=mismatched(rig), seed=3)
    a = design(rig, 6, seed=1)
    fit_shots = acquire(rig, plant, a[:4], "fit")
    held = acquire(rig, plant, a[4:], "held-out")
    result = fit(rig, fit_shots, held, groups=("sensors", "camera"), check=(), max_nfev=6)
    return rig, fit_shots, held, result


def test_recovers_known_sensor_gains_offsets_and_camera_mount(setup):
    rig, _, _, res = setup
    c = res.calibration
    np.testing.assert_allclose(c.gain, GAIN, atol=0.03)
    np.testing.assert_allclose(c.offset_kpa, OFFSET_KPA, atol=0.2)
    # the cloud is moved back by the mount's offset
    np.testing.assert_allclose(c.camera_translation_mm, -MOUNT_MM, atol=0.6)
    assert res.heldout_after_mm < res.heldout_before_mm / 3, (res.heldout_before_mm, res.heldout_after_mm)
    assert res.adopt
    assert all(len(v) for v in c.uncertainty.values())


def test_design_stays_inside_the_limits_and_spreads_each_chamber():
    rig = load_rig()
    a = design(rig, 9, seed=0)
    assert np.all(a >= rig.min_kpa()) and np.all(a <= rig.max_kpa())
    assert all(len(np.unique(np.round(a[:, i], 3))) == 9 for i in range(rig.k))


def test_worse_on_held_out_is_not_adopted(setup):
    rig, fit_shots, _, _ = setup
    # held out from a plant that IS the model: any correction learnt from the mismatched plant makes it worse
    nominal = SimPlant(rig, seed=4)
    held = acquire(rig, nominal, design(rig, 2, seed=9), "nominal")
    res = fit(rig, fit_shots, held, groups=("sensors", "camera"), check=(), max_nfev=2)
    assert res.heldout_after_mm > res.heldout_current_mm
    assert not res.adopt


def test_bad_data_is_refused_with_a_reason(setup, tmp_path):
    rig, fit_shots, held, _ = setup
    n = len(fit_shots[0].points_m)
    bad = Shot(np.array([1.0, np.nan, 2.0, 3.0]), fit_shots[0].points_m, "shot 1")
    with pytest.raises(CalibrationError, match="shot 1: pressure not finite"):
        check_shot(rig, bad, n)
    with pytest.raises(CalibrationError, match="need at least 2"):
        fit(rig, fit_shots[:1], held)
    # a scan with most of its points missing (only a strip of the RoI seen)
    pts = SimPlant(rig, seed=5).actuate(np.full(rig.k, 5.0)).points_m
    strip = pts[pts[:, 0] > 0.08]
    with pytest.raises(CalibrationError, match="mostly missing|scan unusable"):
        shot_from_measurement(rig, Sampler(rig.roi), Measurement(strip, None, np.full(4, 5.0), np.full(4, 5.0)),
                                  "scan 1")


def test_refused_logs_leave_an_existing_calibration_untouched(setup, tmp_path, capsys):
    rig, fit_shots, _, res = setup
    rig_file = tmp_path / "lab.toml"
    rig_file.write_bytes(DEFAULT_RIG.read_bytes())
    written = write_calibration(rig_file, res.calibration)
    assert written == tmp_path / "lab.calibration.toml"
    before = written.read_bytes()
    pts = fit_shots[0].points_m
    other = job_run_folder(tmp_path / "other", msgspec.structs.replace(rig, rig=msgspec.structs.replace(rig.rig, name="lab2")),
                        [1.0] * 4, pts)
    nan = job_run_folder(tmp_path / "nan", rig, [1.0, float("nan"), 1.0, 1.0], pts)
    for folder, why in ((other, "log from another rig"), (nan, "line 1 is damaged: Expected `float`, got `null` - at `$.pressure_kpa[1]`")):
        assert main(["--rig", str(rig_file), "--from-runs", str(folder)]) == 2
        err = capsys.readouterr().err.strip()
        assert why in err and len(err.splitlines()) == 1, err
        assert written.read_bytes() == before


def test_write_is_atomic_and_the_rig_loads_it(setup, tmp_path, monkeypatch):
    _, _, _, res = setup
    rig_file = tmp_path / "sim.toml"
    rig_file.write_bytes(DEFAULT_RIG.read_bytes())
    assert load_rig(rig_file, calibration=True).calibration is None  # no file: the rig as written
    write_calibration(rig_file, res.calibration)
    loaded = load_rig(rig_file, calibration=True)
    assert loaded.calibration.gain == pytest.approx(res.calibration.gain)
    before = calibration_path(rig_file).read_bytes()

    def crash(src, dst):
        raise OSError("disk pulled")

    monkeypatch.setattr(os, "replace", crash)
    changed = msgspec.structs.replace(res.calibration, gain=[1.0] * 4)
    with pytest.raises(OSError):
        write_calibration(rig_file, changed)
    monkeypatch.undo()
    assert calibration_path(rig_file).read_bytes() == before
    assert load_rig(rig_file, calibration=True).calibration.gain == pytest.approx(res.calibration.gain)


def test_calibrated_model_applies_skin_fields_footprints_and_camera(setup):
    rig, _, _, res = setup
    c = msgspec.structs.replace(res.calibration, footprint_shift_mm=[[3.0, 0.0], [0.0, -3.2], [0.0, 0.0], [0.0, 0.0]],
                                prestretch=1.05, camera_rotvec_deg=[0.0, 0.0, 0.0])
    r = msgspec.structs.replace(rig, calibration=c)
    m = calibrated_rig(r)
    assert m.simulation.prestretch == 1.05 and m.simulation.nodes == c.nodes
    du = np.array(m.chambers[0].footprint_uv)[:, 0] - np.array(rig.chambers[0].footprint_uv)[:, 0]
    np.testing.assert_allclose(du, 0.003 / 0.30)
    # the camera sits where the corrected cloud comes from: T⁻¹·B with T a pure translation here
    cam = calibrated_camera(r)
    np.testing.assert_allclose(cam[:3, 3] - rig.scanner.extrinsic_np()[:3, 3], -np.array(c.camera_translation_mm) / 1000.0)
    assert "held-out error" in summary(r)
    assert fitted_groups(res.calibration) == ("sensors", "camera")  # what a refit fits again
    assert fitted_groups(None) == GROUPS


def test_refit_after_a_job_replaces_a_poor_calibration_and_reports_the_first_actuation(setup, tmp_path):
    """[jobs] refit_calibration: the job's log joins the kept shots; the report gets the model's prediction
    error at the job's first actuation before and after, and the refit is adopted only because it is better."""
    rig, fit_shots, held, res = setup
    rig_file = tmp_path / "lab.toml"
    rig_file.write_bytes(DEFAULT_RIG.read_bytes())
    poor = msgspec.structs.replace(res.calibration, gain=[1.0] * 4, offset_kpa=[0.0] * 4,
                                   camera_translation_mm=[0.0, 0.0, 0.0], heldout_after_mm=99.0)
    write_calibration(rig_file, poor)
    save_shots(rig_file, fit_shots[:3], held[:1])
    run = job_run_folder(tmp_path / "job-1", rig, held[1].pressure_kpa, held[1].points_m,
                      more=[(s.pressure_kpa, s.points_m) for s in fit_shots[3:]] + [(held[0].pressure_kpa, held[0].points_m)])
    (run / "result.json").write_text(json.dumps({"state": "done"}))
    entry = refit_after_job(msgspec.structs.replace(rig, calibration=poor), rig_file, run,
                                groups=("sensors", "camera"), max_nfev=3)
    assert entry["adopted"], entry
    assert entry["first_actuation_after_mm"] < entry["first_actuation_before_mm"] / 2, entry
    assert entry["heldout_refit_mm"] < entry["heldout_in_use_mm"]
    assert json.loads((run / "result.json").read_text())["refit"]["adopted"] is True
    kept = load_rig(rig_file, calibration=True).calibration
    np.testing.assert_allclose(kept.gain, GAIN, atol=0.05)
    assert str(run) in kept.runs
    f, h = load_shots(rig, rig_file)
    assert len(f) == 3 + 2 and len(h) == 1 + 1  # the job's third actuation is held out
    # a service that loaded the rig before sees the new calibration at its next job
    now, changed = current(msgspec.structs.replace(rig, calibration=poor), rig_file)
    assert now.calibration.gain == pytest.approx(kept.gain) and changed.startswith("model calibration reloaded")
    assert current(now, rig_file) == (now, "")


def test_refit_refuses_another_rigs_log_and_leaves_the_calibration(setup, tmp_path):
    rig, fit_shots, _, res = setup
    rig_file = tmp_path / "lab.toml"
    rig_file.write_bytes(DEFAULT_RIG.read_bytes())
    written = write_calibration(rig_file, res.calibration)
    before = written.read_bytes()
    other = job_run_folder(tmp_path / "other", msgspec.structs.replace(rig, rig=msgspec.structs.replace(rig.rig, name="lab2")),
                        [1.0] * 4, fit_shots[0].points_m)
    entry = refit_after_job(msgspec.structs.replace(rig, calibration=res.calibration), rig_file, other)
    assert not entry["adopted"] and "log from another rig" in entry["why"]
    assert written.read_bytes() == before


def test_a_scan_of_an_unsettled_skin_is_left_out_and_too_few_left_is_refused(setup):
    rig, fit_shots, held, _ = setup
    rest = SimPlant(rig, seed=6).actuate(np.zeros(rig.k))
    samples = Sampler(rig.roi).sample(rest.points_m).points_m
    stale = Shot(fit_shots[0].pressure_kpa, samples, "fit actuation 9")  # the rest shape, sent as inflated
    model = ParamModel(rig, groups=("sensors", "camera"))
    said = []
    f, h = screen_outliers(model, fit_shots + [stale], held, said.append)
    assert [s.source for s in f] == [s.source for s in fit_shots] and len(h) == len(held)
    assert len(said) == 1 and said[0].startswith("left out fit actuation 9"), said
    with pytest.raises(CalibrationError, match="too few consistent actuations left .*fit actuation 9"):
        screen_outliers(model, fit_shots[:1] + [stale], held, said.append)


def test_no_drop_fits_a_candidate_the_conditioning_check_would_leave_out(setup):
    rig, fit_shots, held, _ = setup
    res = fit(rig, fit_shots, held, groups=("sensors",), check=("thickness_mm",), max_nfev=2,
                  vif_limit=float("inf"))
    assert "thickness_mm" in res.names and not res.calibration.dropped
    assert res.calibration.conditioning["thickness_mm"] > VIF_LIMIT  # the check alone would have dropped it


def test_a_plant_that_does_not_load_is_a_bad_argument_and_nothing_is_written(tmp_path, capsys):
    rig_file = tmp_path / "lab.toml"
    rig_file.write_bytes(DEFAULT_RIG.read_bytes())
    assert main(["--rig", str(rig_file), "--plant", "no_such_pkg.mod:Plant", "--actuations", "2"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("mannequin calibrate: plant 'no_such_pkg.mod:Plant': cannot import") and "\n" not in err, err
    assert not (tmp_path / "lab.calibration.toml").exists()
