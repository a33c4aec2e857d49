"""Rig variants the optimizer's tests share."""

from __future__ import annotations

import json

import msgspec
import numpy as np


def coarse_rig(rig, nodes: int):
    """``rig`` with a coarser skin (``nodes``) and a 160 × 200 virtual camera: the same physics, cheap to solve."""
    virtual = msgspec.structs.replace(rig.scanner.virtual, width_px=160, height_px=200)
    return msgspec.structs.replace(rig, scanner=msgspec.structs.replace(rig.scanner, virtual=virtual),
                                   simulation=msgspec.structs.replace(rig.simulation, nodes=nodes))


CORRECTION_NOISE_MM = 0.05  # the seeded residuals write_correction learns from


def write_correction(rig_path, n: int = 4, seed: int = 0):
    """A learned correction beside ``rig_path`` (for its model as it is now: its calibration, if any), learned from
    the physics' own samples at ``n`` seeded pressures plus noise: it moves the physics by little and states a
    small uncertainty. Cheap (n physics solves); for what needs a correction to exist, not for its accuracy."""
    from optimizer_service.skinmodel.learned import learn, model_key, save_correction
    from optimizer_service.skinmodel.predictor import SkinPredictor
    from shared.config import load_rig

    rig = load_rig(rig_path, calibration=True)
    physics = SkinPredictor.for_rig(rig)
    rng = np.random.default_rng(seed)
    lo, hi = rig.min_kpa(), rig.max_kpa()
    a = lo + (hi - lo) * rng.uniform(0.2, 0.9, (n, rig.k))
    p = np.array([physics.predict(x).points_m for x in a])
    corr = learn(a, rng.normal(0.0, CORRECTION_NOISE_MM, p.shape), lo, hi, physics_m=p, meta={"model": model_key(rig)})
    return save_correction(rig_path, corr)


def job_run_folder(path, rig, pressure_kpa, points_m, more=()):
    """A run folder as a job leaves it: rig.json and one log line per (pressures, samples)."""
    path.mkdir()
    (path / "rig.json").write_text(json.dumps(msgspec.to_builtins(rig)))
    lines = []
    for i, (p, pts) in enumerate([(pressure_kpa, points_m), *more]):
        lines.append(msgspec.json.encode({"actuation": i + 1, "step": 0, "kind": "plan", "a_kpa": [1.0] * rig.k,
                                 "pressure_kpa": np.asarray(p, np.float64).tolist(), "points_m": np.asarray(pts).tolist(),
                                 "normals": np.zeros_like(pts).tolist(), "noise_mm": None, "D": 1.0,
                                 "mean_err_mm": 1.0, "max_err_mm": 1.0, "pose": np.eye(4).tolist()}).decode())
    (path / "actuations.jsonl").write_text("\n".join(lines) + "\n")  # NaN written as null, as msgspec writes it
    return path
