"""Learned correction benchmark: held-out prediction error against the number of measured actuations.

On each plant (the plain sim as a sanity case, ``--variants`` the cable-net family, ``variant_rig(model rig,
seed)``) and for each data size n: a fresh in-process plant (``SimPlant``, its hysteresis and scanner noise)
is driven through the designed sequence ``calibration.fit.design(rig, n, seed)`` and then through the same
``--heldout`` pressure vectors (a Latin hypercube over the chambers' whole range, another seed); the model
(deploy/rigs/sim.toml at ``--nodes``) predicts the held-out samples as

- ``physics``: the rig's skin model as written;
- ``fitted``: the parameter fit of ``mannequin calibrate`` on the n shots (``--fit-sizes`` only: it costs
  ~20 model solves per shot and Jacobian);
- ``learned:<kind>``: the physics plus a correction (``skinmodel.learned``) learned from the n shots;
- ``fitted+response``: the parameter fit plus the default correction learned on its residuals.

Errors: mean over the held-out shots of the mean distance over the counted samples (where the core faces the
scanner, ``facing_samples``), mm, against the plant's noisy scans and against its noise-free, history-free
truth (``SkinPredictor.for_plant``). One JSON per plant in OUT; ``table`` prints them.

    nice .venv/bin/python bench/learned.py run --plants sim --variants 1-4 --sizes 5,9,14,20 --nodes 600 --out /tmp/learned
    .venv/bin/python bench/learned.py table /tmp/learned
    .venv/bin/python bench/learned.py table /tmp/learned --compact physics,fitted,learned:response

A plant whose JSON is in OUT is not run again; the shots of each (plant, n) are kept in OUT/data and reused, so
a second run with other ``--kinds`` or ``--fit-sizes`` into a new OUT whose ``data`` links to the first's
measures no plant again.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import msgspec
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.seeds import parse_seeds  # noqa: E402
from optimizer_service.calibration.fit import Shot, design, facing_samples, fit, mean_error_mm  # noqa: E402
from optimizer_service.calibration.learned import corrected_points, fit_correction, physics_points  # noqa: E402
from optimizer_service.plants.sim import SimPlant  # noqa: E402
from optimizer_service.skinmodel.learned import DEFAULT_KIND, KINDS  # noqa: E402
from optimizer_service.skinmodel.predictor import SkinPredictor  # noqa: E402
from optimizer_service.core.sampling import Sampler  # noqa: E402
from shared.config import load_rig  # noqa: E402
from simulation.cablenet.rigs import variant_rig  # noqa: E402
from simulation.world import mannequin_for  # noqa: E402

HELDOUT_SEED_OFFSET = 1000  # the held-out design's seed: another Latin hypercube than any fit sequence's


def heldout_design(rig, n: int, seed: int) -> np.ndarray:
    """n pressure vectors over each chamber's whole range (0–100 %, wider than the fit design's 20–95 %)."""
    from scipy.stats import qmc

    lo, hi = rig.min_kpa(), rig.max_kpa()
    a = lo + (hi - lo) * qmc.LatinHypercube(d=rig.k, seed=seed + HELDOUT_SEED_OFFSET).random(n)
    for row in a:
        rig.check_pressures(row, what="held-out actuation")
    return a


def at_nodes(rig, nodes: int):
    return msgspec.structs.replace(rig, simulation=msgspec.structs.replace(rig.simulation, nodes=int(nodes)),
                                   calibration=None)


def measure(plant, sampler, pressures, tag: str) -> list[Shot]:
    shots = []
    for i, a in enumerate(pressures):
        m = plant.actuate(a)
        s = sampler.sample(np.asarray(m.points_m, np.float64))
        shots.append(Shot(np.asarray(m.pressure_kpa, np.float64), s.points_m, f"{tag} {i + 1}"))
    return shots


def run_plant(args, shipped, name: str, plant_rig, out: Path) -> dict:
    path = out / f"{name}.json"
    if path.exists():
        return json.loads(path.read_text())
    wall0, cpu0 = time.perf_counter(), time.process_time()
    reused = []
    model = at_nodes(shipped, args.nodes)
    physics = SkinPredictor(model)
    truth = SkinPredictor.for_plant(shipped, plant_rig)
    mask = facing_samples(shipped, mannequin_for(model))
    sampler = Sampler(shipped.roi)
    lo, hi = shipped.min_kpa(), shipped.max_kpa()
    held_a = heldout_design(shipped, args.heldout, args.seed)
    truth_held = np.array([truth.predict(a).points_m for a in held_a])
    truth_shots = [Shot(a, p, f"truth {i + 1}") for i, (a, p) in enumerate(zip(held_a, truth_held))]
    phys_held = physics_points(physics, truth_shots)
    kinds = [k for k in args.kinds.split(",") if k]
    fit_sizes = {int(x) for x in args.fit_sizes.split(",") if x}
    rows = []
    for n in (int(x) for x in args.sizes.split(",")):
        data = out / "data" / f"{name}-n{n}.npz"  # the shots and the physics there, to try other corrections on
        if data.exists():
            with np.load(data) as z:
                fit_shots = [Shot(a, p, f"fit {i + 1}") for i, (a, p) in enumerate(zip(z["fit_a"], z["fit_m"]))]
                held = [Shot(a, p, f"held-out {i + 1}") for i, (a, p) in enumerate(zip(z["held_a"], z["held_m"]))]
                phys_fit = z["phys_fit"]
            reused.append(n)
        else:
            plant = SimPlant(shipped, plant_rig=plant_rig, seed=args.seed + n)
            fit_shots = measure(plant, sampler, design(shipped, n, args.seed), "fit")
            held = measure(plant, sampler, held_a, "held-out")
            phys_fit = physics_points(physics, fit_shots)
            data.parent.mkdir(exist_ok=True)
            np.savez_compressed(data, fit_a=[s.pressure_kpa for s in fit_shots], fit_m=[s.points_m for s in fit_shots],
                                held_a=[s.pressure_kpa for s in held], held_m=[s.points_m for s in held],
                                phys_fit=phys_fit, phys_held=phys_held, truth_held=truth_held, mask=mask)
        # held-out shots carry the pressures the plant measured; the truth is at the same setpoints
        models: dict[str, tuple[np.ndarray, float]] = {"physics": (phys_held, 0.0)}
        for kind in kinds:
            cf = fit_correction(fit_shots, held, phys_fit, phys_held, mask, lo, hi, kind=kind)
            models[f"learned:{kind}"] = (corrected_points(cf.correction, phys_held, held), cf.cpu_s)
        if n in fit_sizes:
            t0 = time.process_time()
            res = fit(model, fit_shots, held, nodes=args.nodes, max_nfev=args.max_evals)
            fit_cpu = time.process_time() - t0
            cal_rig = msgspec.structs.replace(model, calibration=res.calibration)
            cal = SkinPredictor.for_rig(cal_rig)
            cal_held = physics_points(cal, held)
            models["fitted"] = (cal_held, fit_cpu)
            cf = fit_correction(fit_shots, held, physics_points(cal, fit_shots), cal_held, mask, lo, hi)
            models[f"fitted+{DEFAULT_KIND}"] = (corrected_points(cf.correction, cal_held, held), fit_cpu + cf.cpu_s)
        for label, (pred, cpu_s) in models.items():
            scan_mm = mean_error_mm(pred, held, mask)[0]
            truth_mm = mean_error_mm(pred, truth_shots, mask)[0]
            rows.append({"n": n, "model": label, "scan_mm": scan_mm, "truth_mm": truth_mm, "cpu_s": cpu_s})
            print(f"{name:12s} n={n:2d} {label:18s} scan {scan_mm:6.3f} mm  truth {truth_mm:6.3f} mm  "
                  f"cpu {cpu_s:7.2f} s", flush=True)
    # the floor: a perfect model of the plant's truth against its scans (noise, hysteresis, drift)
    floor = mean_error_mm(truth_held, held, mask)[0]
    result = {"plant": name, "rows": rows, "scan_floor_mm": floor, "nodes": args.nodes, "heldout": args.heldout,
              "seed": args.seed, "load_average": os.getloadavg(), "samples_counted": int(mask.sum()),
              "wall_s": time.perf_counter() - wall0, "cpu_s": time.process_time() - cpu0, "shots_reused_n": reused}
    path.write_text(json.dumps(result, indent=1))
    return result



def run(args) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    shipped = load_rig(ROOT / "deploy" / "rigs" / "sim.toml")
    plants = {}
    for p in filter(None, args.plants.split(",")):
        if p != "sim":
            raise SystemExit(f"--plants: only 'sim' (the model rig as its own plant), not {p!r}")
        plants["sim"] = shipped
    for seed in parse_seeds(args.variants):
        plants[f"cablenet-{seed}"] = variant_rig(shipped, seed)
    for name, plant_rig in plants.items():
        res = run_plant(args, shipped, name, plant_rig, out)
        if "wall_s" not in res:
            print(f"{name}: already in {out}", flush=True)
        else:
            print(f"{name}: {res['wall_s']:.0f} s wall, {res['cpu_s']:.0f} s CPU, load {res['load_average'][0]:.1f}"
                  + (f", shots of n = {res['shots_reused_n']} reused" if res["shots_reused_n"] else ""), flush=True)
    return 0


def table(dirs) -> int:
    results = [json.loads(p.read_text()) for d in dirs for p in sorted(Path(d).glob("*.json"))]
    sizes = sorted({r["n"] for res in results for r in res["rows"]})
    print("| plant | model | " + " | ".join(f"n = {n}" for n in sizes) + " | scan floor |")
    print("| --- | --- | " + " | ".join("---:" for _ in sizes) + " | ---: |")
    for res in results:
        labels = list(dict.fromkeys(r["model"] for r in res["rows"]))
        for label in labels:
            cells = []
            for n in sizes:
                r = [x for x in res["rows"] if x["n"] == n and x["model"] == label]
                cells.append(f"{r[0]['scan_mm']:.2f} / {r[0]['truth_mm']:.2f}" if r else "")
            print(f"| {res['plant']} | {label} | " + " | ".join(cells) + f" | {res['scan_floor_mm']:.2f} |")
    return 0


def merged(dirs) -> dict[str, dict]:
    """Each plant's results over ``dirs``: rows by (n, model), a later directory's replacing an earlier one's."""
    plants: dict[str, dict] = {}
    for d in dirs:
        for p in sorted(Path(d).glob("*.json")):
            res = json.loads(p.read_text())
            into = plants.setdefault(res["plant"], {"rows": {}, "scan_floor_mm": res["scan_floor_mm"]})
            into["rows"].update({(r["n"], r["model"]): r for r in res["rows"]})
    return plants


def plant_order(name: str) -> tuple[str, int]:
    """"sim" first, then the variants by seed (cablenet-2 before cablenet-10)."""
    stem, _, seed = name.rpartition("-")
    return (stem, int(seed)) if seed.isdigit() else ("", 0)


def compact(dirs, models: list[str]) -> int:
    """One row per plant, errors against the truth (mm): ``physics`` once (it does not depend on n: the same
    held-out setpoints), every other model at each n it was measured at; a last row gives each column's range."""
    plants = merged(dirs)
    names = sorted(plants, key=plant_order)
    cols = []
    for m in models:
        sizes = sorted({n for p in plants.values() for (n, label) in p["rows"] if label == m})
        cols += [(m, max(sizes))] if m == "physics" and sizes else [(m, n) for n in sizes]
    head = [m if m == "physics" else f"{m.removeprefix('learned:')} {n}" for m, n in cols]
    print("| plant | " + " | ".join(head) + " | scan floor |")
    print("| --- | " + " | ".join("---:" for _ in cols) + " | ---: |")
    values: dict[tuple[str, int], list[float]] = {c: [] for c in cols}
    for name in names:
        cells = []
        for c in cols:
            r = plants[name]["rows"].get((c[1], c[0]))
            if r is not None:
                values[c].append(r["truth_mm"])
            cells.append(f"{r['truth_mm']:.2f}" if r else "")
        print(f"| {name} | " + " | ".join(cells) + f" | {plants[name]['scan_floor_mm']:.2f} |")
    print("| range | " + " | ".join(f"{min(v):.2f}–{max(v):.2f} ({len(v)})" if v else "" for v in values.values())
          + " | |")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("--plants", default="sim")
    r.add_argument("--variants", default="1-4", help="cable-net plants by seed, e.g. 1-4")
    r.add_argument("--sizes", default="5,9,14,20")
    r.add_argument("--fit-sizes", default="", help="sizes at which the parameter fit runs too (costly)")
    r.add_argument("--kinds", default=",".join(KINDS))
    r.add_argument("--heldout", type=int, default=8)
    r.add_argument("--nodes", type=int, default=600)
    r.add_argument("--max-evals", type=int, default=8)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--out", required=True)
    t = sub.add_parser("table")
    t.add_argument("dirs", nargs="+")
    t.add_argument("--compact", metavar="MODELS", default="",
                   help="one row per plant, truth errors of these models, e.g. physics,fitted,learned:response "
                        "(a plant in several DIRS: the later's rows win)")
    args = p.parse_args(argv)
    if args.cmd == "run":
        return run(args)
    return compact(args.dirs, args.compact.split(",")) if args.compact else table(args.dirs)


if __name__ == "__main__":
    sys.exit(main())
