"""Open-loop shaping benchmark: one actuation planned on the learned model, against the best reachable.

On each cable-net variant (``variant_rig(model rig, seed)``, a plant built differently from its model) and for each
data size n: a fresh in-process plant (``SimPlant``: hysteresis, scanner noise) is driven through the designed
sequence ``calibration.fit.design(rig, n, seed)`` and ``--heldout`` held-out vectors (bench/learned.py's), the
default correction is learned on the model's physics (no parameter fit), and an open-loop solve
(``solvers.openloop``, ``--verify``: its one actuation scanned) runs on a fresh plant. Scored on the plant's
noise-free truth at the actuated setpoint (bench/solvers.py's ``Truth``) against the best reachable on that truth
(``mannequin reach`` with ``SkinPredictor.for_plant``): the ratio is the issue's figure (goal ≤ 1.1×). One JSON per
variant in OUT.

    nice .venv/bin/python bench/openloop.py --variants 1-2 --sizes 9,20 --nodes 300 --out /tmp/openloop
    .venv/bin/python bench/openloop.py --table --out /tmp/openloop
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.learned import at_nodes, heldout_design, measure  # noqa: E402
from bench.seeds import parse_seeds  # noqa: E402
from bench.solvers import Truth, load_target, reach_row  # noqa: E402
from optimizer_service.calibration.fit import design, facing_samples  # noqa: E402
from optimizer_service.calibration.learned import fit_correction, physics_points  # noqa: E402
from optimizer_service.core.sampling import Sampler  # noqa: E402
from optimizer_service.jobs.driver import drive  # noqa: E402
from optimizer_service.jobs.report import job_result  # noqa: E402
from optimizer_service.plants.sim import SimPlant  # noqa: E402
from optimizer_service.skinmodel.learned import CorrectedPredictor  # noqa: E402
from optimizer_service.skinmodel.predictor import SkinPredictor  # noqa: E402
from optimizer_service.solvers.registry import setup_solver  # noqa: E402
from shared.config import load_rig  # noqa: E402
from simulation.cablenet.rigs import variant_rig  # noqa: E402
from simulation.world import mannequin_for  # noqa: E402

SOLVE_SEED_OFFSET = 500  # the open-loop solve's plant: another noise draw than the data's


def learn_correction(shipped, model, plant_rig, physics, n: int, seed: int, heldout: int):
    """The default correction (``calibration.learned.fit_correction``) learned on ``physics`` from a fresh plant
    of ``plant_rig`` (noise seed ``seed + n``) driven through ``design(shipped, n, seed)``, ``heldout`` held out."""
    sampler = Sampler(shipped.roi)
    plant = SimPlant(model, plant_rig=plant_rig, seed=seed + n)
    fit_shots = measure(plant, sampler, design(shipped, n, seed), "fit")
    held = measure(plant, sampler, heldout_design(shipped, heldout, seed), "held-out")
    mask = facing_samples(shipped, mannequin_for(model))
    return fit_correction(fit_shots, held, physics_points(physics, fit_shots), physics_points(physics, held), mask,
                          shipped.min_kpa(), shipped.max_kpa())


def run_variant(args, shipped, seed: int, out: Path) -> dict:
    name = f"cablenet{seed}"
    path = out / f"{name}.json"
    if path.exists():
        return json.loads(path.read_text())
    plant_rig = variant_rig(shipped, seed)
    model = at_nodes(shipped, args.nodes)
    mesh = load_target(args.body)
    best = reach_row(model, plant_rig, name, args.body, mesh, out, pose_mode=args.pose_mode)
    physics = SkinPredictor(model)
    rows = []
    for n in (int(x) for x in args.sizes.split(",")):
        t0 = time.perf_counter()
        cf = learn_correction(shipped, model, plant_rig, physics, n, args.seed, args.heldout)
        predictor = CorrectedPredictor(physics, cf.correction)
        solver, sampler = setup_solver(model, mesh, open_loop=True, verify_scan=True, predictor=predictor,
                                       pose_mode=args.pose_mode)
        o = drive(solver, SimPlant(model, plant_rig=plant_rig, seed=args.seed + SOLVE_SEED_OFFSET + n), sampler)
        res = job_result(o.result, job_id=name, wall_s=0.0)
        objective = solver.objective
        centre = physics.predict(np.zeros(model.k)).points_m[objective.mask].mean(axis=0)
        true_mean, true_max = Truth(model, plant_rig, objective, o.result.pose_mode, centre).error_mm(o.result.a_opt_kpa)
        row = {"n": n, "heldout_physics_mm": cf.heldout_physics_mm, "heldout_learned_mm": cf.heldout_after_mm,
               "predicted_mean_mm": res.predicted_mean_err_mm, "predicted_std_mm": res.predicted_std_mm,
               "measured_mean_mm": res.mean_err_mm, "true_mean_mm": true_mean, "true_max_mm": true_max,
               "best_reachable_mm": best["mean_mm"], "ratio": true_mean / best["mean_mm"],
               "a_kpa": [float(x) for x in o.result.a_opt_kpa], "wall_s": time.perf_counter() - t0}
        rows.append(row)
        print(f"{name} n={n:2d} held-out {cf.heldout_physics_mm:.2f}→{cf.heldout_after_mm:.2f} mm; predicted "
              f"{row['predicted_mean_mm']:.2f} ± {row['predicted_std_mm']:.2f}, measured {row['measured_mean_mm']:.2f}, "
              f"truth {true_mean:.2f} mm; best {best['mean_mm']:.2f} mm: {row['ratio']:.3f}x ({row['wall_s']:.0f} s)",
              flush=True)
    result = {"plant": name, "body": args.body, "pose_mode": args.pose_mode, "nodes": args.nodes, "rows": rows,
              "best": best, "load_average": os.getloadavg()}
    path.write_text(json.dumps(result, indent=1))
    return result


def variant_order(path: Path) -> int:
    return int(path.stem.removeprefix("cablenet"))


def table(out: Path) -> int:
    """One row per variant of OUT: the best reachable, then for each n the correction's held-out error (physics →
    learned), the predicted error ± its std against the truth's at the actuated setpoint, and the ratio; a last
    row with each n's ratios (range, median, how many within the issue's 1.1×)."""
    results = [json.loads(p.read_text()) for p in sorted(out.glob("cablenet*.json"), key=variant_order)]
    sizes = sorted({r["n"] for res in results for r in res["rows"]})
    print("| plant | best reachable, mm | " + " | ".join(
        f"n = {n}: held-out, mm | predicted → truth, mm | ratio" for n in sizes) + " |")
    print("| --- | ---: | " + " | ".join("--- | --- | ---:" for _ in sizes) + " |")
    ratios: dict[int, list[float]] = {n: [] for n in sizes}
    for res in results:
        rows = {r["n"]: r for r in res["rows"]}
        cells = []
        for n in sizes:
            r = rows.get(n)
            if r is None:
                cells += ["", "", ""]
                continue
            ratios[n].append(r["ratio"])
            cells += [f"{r['heldout_physics_mm']:.2f} → {r['heldout_learned_mm']:.2f}",
                      f"{r['predicted_mean_mm']:.2f} ± {r['predicted_std_mm']:.2f} → {r['true_mean_mm']:.2f}",
                      f"{r['ratio']:.3f}"]
        print(f"| cablenet-{variant_order(Path(res['plant']))} | {res['best']['mean_mm']:.2f} | "
              + " | ".join(cells) + " |")
    cells = []
    for n in sizes:
        v = ratios[n]
        cells += ["", "", f"{min(v):.3f}–{max(v):.3f}, median {float(np.median(v)):.3f}, "
                          f"≤ 1.1× {sum(x <= 1.1 for x in v)}/{len(v)}" if v else ""]
    print("| range | | " + " | ".join(cells) + " |")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--variants", default="1", help="cable-net variant seeds, e.g. 1-4")
    p.add_argument("--sizes", default="9,20", help="learned actuations")
    p.add_argument("--heldout", type=int, default=4)
    p.add_argument("--nodes", type=int, default=300)
    p.add_argument("--body", default="dev_01")
    p.add_argument("--pose-mode", default="fixed")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="/tmp/openloop")
    p.add_argument("--table", action="store_true", help="print the table of the JSONs in OUT, run nothing")
    args = p.parse_args(argv)
    out = Path(args.out)
    if args.table:
        return table(out)
    out.mkdir(parents=True, exist_ok=True)
    shipped = load_rig(ROOT / "deploy" / "rigs" / "sim.toml")
    for seed in parse_seeds(args.variants):
        run_variant(args, shipped, seed, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
