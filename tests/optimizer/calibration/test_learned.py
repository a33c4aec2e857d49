"""The learned correction fitted from a plant's shots (optimizer_service/calibration/learned.py) on a coarse
cable-net variant: the held-out error falls with the data, a refit that predicts worse keeps the model in use,
the correction kept beside the rig file is what the model plans on (only while it applies to that model), a
job's scans relearn it, and a job's run folder keeps the copy it planned on."""

from __future__ import annotations

import json
import shutil

import msgspec
import numpy as np
import pytest

from optimizer_service.calibration.fit import design, facing_samples, mean_error_mm, split_runs
from optimizer_service.calibration.learned import (correction_shots_path, fit_correction, learn_beside,
                                                   load_correction_shots, physics_points, refit_correction_after_job)
from optimizer_service.calibration.store import file_summary
from optimizer_service.jobs.runlog import JobSpec, RunFolder
from optimizer_service.calibration.sequence import acquire
from optimizer_service.plants.sim import SimPlant
from optimizer_service.skinmodel.learned import (CorrectedPredictor, CorrectionError, load_correction, model_report,
                                                 predictor_for_rig, save_correction)
from optimizer_service.skinmodel.predictor import SkinPredictor
from shared.config import DEFAULT_RIG, Calibration, calibration_path, correction_path, load_rig
from shared.errors import MannequinError
from shared.geometry import Mesh
from tests.optimizer.rigs import job_run_folder
from simulation.cablenet.rigs import variant_rig
from simulation.world import mannequin_for

VARIANT = 1
N_DESIGN = 12
FEW = 3


def coarse(rig):
    """300 skin nodes and a 128 × 160 camera: fast enough for a test."""
    sim = msgspec.structs.replace(rig.simulation, nodes=300)
    virtual = msgspec.structs.replace(rig.scanner.virtual, width_px=128, height_px=160)
    return msgspec.structs.replace(rig, simulation=sim, scanner=msgspec.structs.replace(rig.scanner, virtual=virtual))


@pytest.fixture(scope="module")
def family():
    """A designed sequence and held-out actuations on cable-net variant 1, and the model's physics at each."""
    rig = coarse(load_rig())
    plant = SimPlant(rig, plant_rig=variant_rig(rig, VARIANT), seed=2)
    a = design(rig, N_DESIGN + 4, seed=0)
    fit_shots = acquire(rig, plant, a[:N_DESIGN], "fit")
    held = acquire(rig, plant, a[N_DESIGN:], "held-out")
    physics = SkinPredictor(rig)
    mask = facing_samples(rig, mannequin_for(rig))
    return rig, fit_shots, held, physics_points(physics, fit_shots), physics_points(physics, held), mask


def test_heldout_error_falls_with_data_on_a_family_variant(family):
    rig, fit_shots, held, pf, ph, mask = family
    lo, hi = rig.min_kpa(), rig.max_kpa()
    few = fit_correction(fit_shots[:FEW], held, pf[:FEW], ph, mask, lo, hi)
    many = fit_correction(fit_shots, held, pf, ph, mask, lo, hi)
    assert few.heldout_physics_mm == many.heldout_physics_mm > 3.0  # a plant built differently from its model
    assert many.heldout_after_mm < few.heldout_after_mm < few.heldout_physics_mm
    assert many.heldout_after_mm < 0.4 * many.heldout_physics_mm
    assert many.adopt and many.chosen is many.correction


def test_a_refit_that_predicts_worse_keeps_the_model_in_use(family):
    rig, fit_shots, held, pf, ph, mask = family
    lo, hi = rig.min_kpa(), rig.max_kpa()
    in_use = fit_correction(fit_shots, held, pf, ph, mask, lo, hi).correction
    worse = fit_correction(fit_shots[:FEW], held, pf[:FEW], ph, mask, lo, hi, current=in_use)
    assert worse.heldout_after_mm > worse.heldout_current_mm
    assert not worse.adopt and worse.chosen is in_use
    better = fit_correction(fit_shots, held, pf, ph, mask, lo, hi,
                            current=fit_correction(fit_shots[:FEW], held, pf[:FEW], ph, mask, lo, hi).correction)
    assert better.adopt and better.chosen is better.correction


def test_the_correction_beside_the_rig_file_is_what_the_model_plans_on(family, tmp_path):
    rig, fit_shots, held, pf, ph, mask = family
    rig_file = tmp_path / "sim.toml"
    shutil.copyfile(DEFAULT_RIG, rig_file)
    loaded = lambda: coarse(load_rig(rig_file, calibration=True))  # noqa: E731  (as the optimizer loads it, coarse)
    assert not loaded().correction_file and isinstance(predictor_for_rig(loaded()), SkinPredictor)
    first = learn_beside(loaded(), rig_file, fit_shots, held)
    path = correction_path(rig_file)
    assert first.adopt and path.is_file() and loaded().correction_file == str(path.resolve())
    pred = predictor_for_rig(loaded())
    assert isinstance(pred, CorrectedPredictor)
    physics = SkinPredictor(rig)
    for s in held[:2]:  # it plans on the physics plus the correction, which predicts the held-out scans better
        base = physics.predict(s.pressure_kpa).points_m
        p = pred.predict(s.pressure_kpa).points_m
        np.testing.assert_allclose((p - base) * 1000.0, first.correction.mean_mm(s.pressure_kpa, base), atol=1e-9)
    assert mean_error_mm(physics_points(pred, held), held, mask)[0] == pytest.approx(first.heldout_after_mm)
    # a refit from less data predicts worse: the file is left as it was
    before = path.read_bytes()
    worse = learn_beside(loaded(), rig_file, fit_shots[:FEW], held, previous=False)
    assert not worse.adopt and worse.heldout_current_mm == pytest.approx(first.heldout_after_mm)
    assert path.read_bytes() == before
    # a new calibration learns with the actuations kept from the earlier one (the same ones passed again count once)
    said = []
    again = learn_beside(loaded(), rig_file, held[:1] + fit_shots[:FEW], held[1:], progress=said.append)
    assert again.correction.n_data == N_DESIGN + 1 and again.correction.meta["actuations_heldout"] == len(held) - 1, said
    assert f"with {N_DESIGN - FEW} + 0 held-out actuations kept from earlier calibrations" in " ".join(said), said
    # on another model (a calibration adopted since) it no longer applies: the physics alone, and why
    cal = msgspec.convert({"rig": rig.name, "chambers": rig.chamber_names, "nodes": 300, "created": "2026-01-01T00:00:00Z",
                           "gain": [1.0] * rig.k, "offset_kpa": [0.0] * rig.k, "footprint_shift_mm": [[0.0, 0.0]] * rig.k,
                           "fit_mean_mm": 0.5, "heldout_before_mm": 1.0, "heldout_after_mm": 0.5},
                          Calibration)
    other = msgspec.structs.replace(loaded(), calibration=cal)
    corr, note = load_correction(other)
    assert corr is None and "another model" in note
    assert isinstance(predictor_for_rig(other), SkinPredictor)
    path.write_bytes(b"garbage")
    with pytest.raises(CorrectionError, match="unreadable"):
        predictor_for_rig(loaded())


def test_a_job_relearns_the_correction_from_its_scans_and_a_worse_one_is_not_adopted(family, tmp_path):
    """[jobs] refit_correction: the job's settled scans join the data kept beside the correction (every third
    held out); the physics is solved only at the job's actuations; adopted only when it predicts better."""
    rig, fit_shots, held, pf, ph, mask = family
    rig_file = tmp_path / "lab.toml"
    shutil.copyfile(DEFAULT_RIG, rig_file)
    loaded = lambda: coarse(load_rig(rig_file, calibration=True))  # noqa: E731
    first = learn_beside(loaded(), rig_file, fit_shots[:FEW], held)  # from few actuations: room to improve
    assert first.adopt
    kept = load_correction_shots(loaded(), rig_file)
    assert [s.source for s in kept.fit] == [s.source for s in fit_shots[:FEW]] and len(kept.heldout) == len(held)
    np.testing.assert_allclose(kept.fit_physics_m, pf[:FEW])
    np.testing.assert_allclose(kept.held_physics_m, ph)
    job = fit_shots[FEW:]  # a job's settled scans on the same plant
    run = job_run_folder(tmp_path / "job-1", rig, job[0].pressure_kpa, job[0].points_m,
                         more=[(s.pressure_kpa, s.points_m) for s in job[1:]])
    (run / "result.json").write_text(json.dumps({"state": "done"}))
    entry = refit_correction_after_job(loaded(), rig_file, run)
    job_fit, job_held = split_runs(job)
    assert entry["adopted"], entry
    assert entry["heldout_refit_mm"] < entry["heldout_in_use_mm"] < entry["heldout_physics_mm"], entry
    assert (entry["actuations_fit"], entry["actuations_heldout"]) == (FEW + len(job_fit), len(held) + len(job_held))
    assert json.loads((run / "result.json").read_text())["refit_correction"]["adopted"] is True
    report = model_report(loaded())["correction"]
    assert report["actuations_fit"] == FEW + len(job_fit) and report["from_jobs"] == len(job_fit), report
    assert report["heldout_mm"] == pytest.approx(entry["heldout_refit_mm"])
    line = file_summary(loaded(), rig_file).splitlines()[1]  # mannequin status's line
    assert line.startswith("learned correction: response") and f"{entry['heldout_refit_mm']:.2f} mm" in line, line
    assert f"{len(job_fit)} of them from jobs" in line, line
    # a job whose scans are off (a bumped scanner: every sample 20 mm away) would teach it wrong: kept as it was
    before = correction_path(rig_file).read_bytes(), correction_shots_path(rig_file).read_bytes()
    bumped = job_run_folder(tmp_path / "job-2", rig, held[0].pressure_kpa, held[0].points_m + [0.0, 0.0, 0.02],
                            more=[(held[1].pressure_kpa, held[1].points_m + [0.0, 0.0, 0.02])])
    worse = refit_correction_after_job(loaded(), rig_file, bumped)
    assert not worse["adopted"] and worse["why"].startswith("not adopted"), worse
    assert worse["heldout_refit_mm"] > worse["heldout_in_use_mm"], worse
    assert (correction_path(rig_file).read_bytes(), correction_shots_path(rig_file).read_bytes()) == before


def test_without_kept_data_or_a_correction_the_refit_says_why_and_writes_nothing(family, tmp_path):
    rig, fit_shots, held, *_ = family
    rig_file = tmp_path / "lab.toml"
    shutil.copyfile(DEFAULT_RIG, rig_file)
    loaded = lambda: coarse(load_rig(rig_file, calibration=True))  # noqa: E731
    run = job_run_folder(tmp_path / "job", rig, fit_shots[0].pressure_kpa, fit_shots[0].points_m)
    none = refit_correction_after_job(loaded(), rig_file, run)
    assert not none["adopted"] and "no learned correction" in none["why"], none
    learn_beside(loaded(), rig_file, fit_shots, held)
    correction_shots_path(rig_file).unlink()
    before = correction_path(rig_file).read_bytes()
    missing = refit_correction_after_job(loaded(), rig_file, run)
    assert not missing["adopted"] and "correction.shots.npz: missing" in missing["why"], missing
    assert correction_path(rig_file).read_bytes() == before and not correction_shots_path(rig_file).exists()


def test_a_run_folder_keeps_the_correction_its_job_plans_on(family, tmp_path):
    """A resumed job replays on the correction it started with, not one learned since."""
    rig, fit_shots, held, *_ = family
    rig_file = tmp_path / "lab.toml"
    shutil.copyfile(DEFAULT_RIG, rig_file)
    learn_beside(coarse(load_rig(rig_file, calibration=True)), rig_file, fit_shots, held)
    started = coarse(load_rig(rig_file, calibration=True))
    planned_on = correction_path(rig_file).read_bytes()
    spec = JobSpec(job_id="j", target_name="t")
    target = Mesh(np.zeros((3, 3)), np.array([[0, 1, 2]], np.int32), "t")
    run = RunFolder.create(tmp_path / "runs", spec, started, target)
    assert json.loads((run.path / "rig.json").read_text())["correction_file"] == "model/correction.npz"
    since = learn_beside(coarse(load_rig(rig_file, calibration=True)), rig_file, fit_shots[:FEW], held[:1],
                         previous=False)
    save_correction(rig_file, since.correction)  # another correction beside the rig file since the job started
    assert correction_path(rig_file).read_bytes() != planned_on
    again = RunFolder(run.path).rig()
    assert again.correction_file == str((run.path / "model" / "correction.npz").resolve())
    assert open(again.correction_file, "rb").read() == planned_on
    (run.path / "model" / "correction.npz").unlink()
    with pytest.raises(MannequinError, match="missing .the learned correction this run planned on"):
        RunFolder(run.path).rig()


def test_calibrate_correction_only_learns_it_without_a_parameter_fit(tmp_path, capsys):
    """`mannequin calibrate --correction-only` in-process against a cable-net plant: the designed sequence, then
    the correction on the model as it is (no Jacobian, no calibration file), kept with its data."""
    from optimizer_service.app.calibrate import main
    from simulation.cablenet.rigs import variant_rig_text

    rig_file = tmp_path / "coarse.toml"
    rig_file.write_text(DEFAULT_RIG.read_text().replace("[simulation]\n", "[simulation]\nnodes = 300\n")
                        + "\n[scanner.virtual]\nwidth_px = 160\nheight_px = 200\n")
    plant_file = tmp_path / "plant.toml"
    plant_file.write_text(variant_rig_text(VARIANT, rig_file))
    args = ["--rig", str(rig_file), "--plant-rig", str(plant_file), "--actuations", "5", "--holdout", "2"]
    with pytest.raises(SystemExit) as bad:
        main([*args, "--correction-only", "--nodes", "600"])
    assert bad.value.code == 2 and "--correction-only leaves out" in capsys.readouterr().err
    assert main([*args, "--correction-only"]) == 0
    out = capsys.readouterr().out
    assert "designed sequence: 5 actuations to fit, 2 held out" in out and "Jacobian" not in out, out
    assert not calibration_path(rig_file).exists()
    report = model_report(load_rig(rig_file, calibration=True))["correction"]
    assert report["actuations_fit"] == 5 and report["actuations_heldout"] == 2, report
    assert report["heldout_mm"] < 0.5 * report["heldout_physics_mm"], report
    assert len(load_correction_shots(load_rig(rig_file, calibration=True), rig_file).fit) == 5
