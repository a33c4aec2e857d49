"""Solver benchmark on the in-process simulated rig (SimPlant): gds, hybrid, incremental, ablations, DFO-LS, Py-BOBYQA.

Not a timed test. Each case is one solve from the rig's defaults against a bundled body; one JSON row per
case goes into OUT (so the bench can run in pieces, in the background), and ``table`` turns the rows into
the Markdown table of docs/BENCHMARKS.md.

    .venv/bin/python bench/solvers.py run --bodies dev_01,dev_02,dev_03,dev_04 --cases core --out /tmp/bench
    .venv/bin/python bench/solvers.py run --bodies dev_03 --cases ablation,misaligned,init --out /tmp/bench
    .venv/bin/python bench/solvers.py table /tmp/bench

Cases: core = gds, hybrid, incremental ×1.0/1.5/2.0 Δ, DFO-LS and Py-BOBYQA (same actuation budget as the
hybrid on that body); ablation = hybrid without ICP, without the normal term, with λ = 1; misaligned =
hybrid on the target rotated 20° and shifted 5 cm; init = hybrid from 40 % and 80 % of full actuation;
core_w0 = core with the normal term off (ϖ = 0). Any case name + "@w0" runs with ϖ = 0.
Bodies reach_a/b/c are reachable targets: the simulated skin at known pressures (REACH_KPA).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import msgspec
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from optimizer_service.sim_plant import SimPlant  # noqa: E402
from optimizer_service.solvers import observe, run, setup_solver  # noqa: E402
from shared.config import load_rig  # noqa: E402
from shared.geometry import bodies_dir, invert_transform, load_mesh, make_transform, pose_delta, rotation_about  # noqa: E402

CASES = {
    "core": ["gds", "hybrid", "incremental_1.0", "incremental_1.5", "incremental_2.0", "dfols", "bobyqa"],
    "ablation": ["hybrid_noicp", "hybrid_nonormal", "hybrid_lambda1"],
    "misaligned": ["hybrid_misaligned"],
    "init": ["hybrid_init40", "hybrid_init80"],
}
# the same without the normal term (ϖ = 0): on the bundled bodies the normal term dominates D
CASES["core_w0"] = [f"{c}@w0" for c in CASES["core"]]


class TimedPlant:
    """Wraps a plant: time spent actuating/scanning (the stand-in for the rig's settling time) and trials."""

    def __init__(self, plant):
        self.plant = plant
        self.plant_s = 0.0
        self.trials = []

    @property
    def actuations(self):
        return self.plant.actuations

    def actuate(self, a):
        t = time.perf_counter()
        self.trials.append(np.array(a, float))
        m = self.plant.actuate(a)
        self.plant_s += time.perf_counter() - t
        return m


def _waist_eta(ev, weights, rig) -> float:
    """Mean normal deviation η over the samples of the waist regions (the ablation's figure)."""
    sel = np.zeros(len(ev.eta), bool)
    for i, n in enumerate(rig.chamber_names):
        if "waist" in n:
            sel |= weights[:, i] > 0
    sel &= ev.mask
    return float(ev.eta[sel].mean()) if sel.any() else float("nan")


# Reachable targets: the simulated skin itself at known pressures (the solution is known).
REACH_KPA = {"reach_a": [6.3, 4.6, 7.4, 5.7], "reach_b": [3.5, 8.0, 5.0, 2.5], "reach_c": [8.5, 3.0, 3.0, 7.0]}


def load_target(body: str, rig):
    """A bundled body's RoI mesh, or a reachable target (reach_a/b/c: the skin at REACH_KPA)."""
    if body in REACH_KPA:
        from shared.geometry import Mesh

        v, t = SimPlant(rig, seed=999).skin_mesh(np.array(REACH_KPA[body]))
        return Mesh(v.copy(), t.astype(np.int32), body)
    return load_mesh(bodies_dir() / f"{body}_roi.ply")


def solve_case(case: str, body: str, rig, out: Path, seed: int) -> dict:
    row = _solve_case(case, body, rig, out, seed)
    if body in REACH_KPA:
        row["a_err_kpa"] = float(np.max(np.abs(np.array(row["a_opt_kpa"]) - REACH_KPA[body])))
    return row


def _solve_case(case: str, body: str, rig, out: Path, seed: int) -> dict:
    if case.endswith("@w0"):
        rig = msgspec.structs.replace(rig, optimizer=msgspec.structs.replace(rig.optimizer, normal_weight=0.0))
        row = _solve_case(case[:-3], body, rig, out, seed)
        row["case"] = case
        return row
    mesh = load_target(body, rig)
    plant = TimedPlant(SimPlant(rig, seed=seed))
    full = rig.max_kpa()
    kw: dict = {}
    solver_name, extra = case, {}
    if case.startswith("incremental_"):
        solver_name, kw["incremental_step"] = "incremental", float(case.split("_")[1])
    elif case == "hybrid_noicp":
        solver_name, kw["icp"] = "hybrid", False
    elif case == "hybrid_nonormal":
        solver_name = "hybrid"
        rig = msgspec.structs.replace(rig, optimizer=msgspec.structs.replace(rig.optimizer, normal_weight=0.0))
    elif case == "hybrid_lambda1":
        solver_name, kw["broyden_lambda"] = "hybrid", 1.0
    elif case == "hybrid_misaligned":
        solver_name = "hybrid"
        c = mesh.vertices.mean(axis=0)
        r = rotation_about([0.3, 1.0, 0.2], np.radians(20.0))
        moved = make_transform(r, c - r @ c + np.array([0.03, -0.03, 0.028]))  # 20°, 5 cm
        mesh = mesh.transformed(moved)
        extra["truth_pose"] = invert_transform(moved)
    elif case.startswith("hybrid_init"):
        solver_name, kw["initial_kpa"] = "hybrid", full * float(case[len("hybrid_init"):]) / 100.0
    if solver_name in ("dfols", "bobyqa"):
        suffix = "@w0" if rig.optimizer.normal_weight == 0.0 else ""
        return _dfo_case(solver_name, body, rig, mesh, plant, out, suffix)
    t0 = time.perf_counter()
    solver, sampler = setup_solver(rig, mesh, solver=solver_name, **kw)
    res = run(solver, plant, sampler)
    wall = time.perf_counter() - t0
    row = _row(case, body, res.steps, res.actuations, res.broyden_steps, res.evaluation, res.given_frame, wall,
               plant.plant_s, res.reason, res.a_opt_kpa, rig, plant.trials)
    row["eta_waist"] = _waist_eta(res.evaluation, solver.objective.weights, rig)
    row["kinds"] = {k: sum(h.kind == k for h in res.history) for k in ("base", "probe", "line", "broyden", "incremental")}
    row["pose_bound_hit"] = res.pose_bound_hit
    rot, trans = pose_delta(res.pose)
    row["pose_from_given"] = [rot, trans]
    if "truth_pose" in extra:
        row["pose_error_vs_truth"] = list(pose_delta(res.pose @ invert_transform(extra["truth_pose"])))
    return row


def _row(case, body, steps, actuations, broyden, ev, given, wall, plant_s, reason, a_opt, rig, trials) -> dict:
    t = np.array(trials)
    inside = bool(np.all(t >= rig.min_kpa() - 1e-12) and np.all(t <= rig.max_kpa() + 1e-12))
    return {"case": case, "body": body, "steps": steps, "actuations": actuations, "broyden": broyden,
            "mean_mm": ev.mean_err_mm, "max_mm": ev.max_err_mm, "given_mean_mm": given.mean_err_mm,
            "given_max_mm": given.max_err_mm, "D": ev.D, "wall_s": wall, "plant_s": plant_s,
            "reason": reason, "a_opt_kpa": [float(x) for x in a_opt], "trials_inside_limits": inside}


def _dfo_case(name, body, rig, mesh, plant, out: Path, suffix: str = "") -> dict:
    """DFO-LS (residuals) or Py-BOBYQA (D) with the hybrid's actuation budget, fixed (given) pose."""
    hyb = out / f"{body}__hybrid{suffix}.json"
    budget = json.loads(hyb.read_text())["actuations"] if hyb.exists() else 60
    solver, sampler = setup_solver(rig, mesh, solver="gds", pose_mode="fixed")
    obj = solver.objective
    obj.restrict_to_target(np.eye(4))
    lo, hi = rig.min_kpa(), rig.max_kpa()
    w = np.sqrt(obj.normal_weight)
    best = {"D": np.inf}

    def measure(a):
        a = np.asarray(a, float)
        if np.any(a < lo - 1e-9) or np.any(a > hi + 1e-9):
            raise AssertionError(f"{name} proposed {a.tolist()} outside the limits")
        a = np.minimum(np.maximum(a, lo), hi)  # round-off only (checked above): both keep to the bounds
        o = observe(sampler, plant.actuate(a))
        ev = obj.evaluate(o.points_m, o.normals, np.eye(4))
        if ev.D < best["D"]:
            best.update(D=ev.D, ev=ev, a=a.copy())
        return o, ev

    def resid(a):
        o, ev = measure(a)
        m = obj.mask
        _, nc = obj.target.closest(o.points_m)
        r = np.concatenate([(o.points_m - ev.closest_m)[m].ravel(), (w * (o.normals - nc))[m].ravel()])
        return r

    def scalar(a):
        return measure(a)[1].D

    a0 = np.zeros(rig.k)
    t0 = time.perf_counter()
    if name == "dfols":
        import dfols

        sol = dfols.solve(resid, a0, bounds=(lo, hi), maxfun=budget, scaling_within_bounds=True,
                          user_params={"logging.save_diagnostic_info": False})
    else:
        import pybobyqa

        sol = pybobyqa.solve(scalar, a0, bounds=(lo, hi), maxfun=budget, scaling_within_bounds=True, seek_global_minimum=False)
    wall = time.perf_counter() - t0
    ev = best["ev"]
    given = ev  # fixed pose: the given frame
    row = _row(name, body, 0, plant.actuations, 0, ev, given, wall, plant.plant_s,
               f"{sol.msg}", best["a"], rig, plant.trials)
    row["budget"] = budget
    return row


def cmd_run(args) -> int:
    rig = load_rig(args.rig)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cases = [c for group in args.cases.split(",") for c in CASES.get(group, [group])]
    for body in args.bodies.split(","):
        for case in cases:
            path = out / f"{body}__{case}.json"
            if path.exists() and not args.force:
                continue
            row = solve_case(case, body, rig, out, args.seed)
            path.write_text(json.dumps(row, indent=1))
            print(f"{body:7s} {case:18s} act {row['actuations']:4d} steps {row['steps']:3d} mean {row['mean_mm']:6.2f} "
                  f"max {row['max_mm']:6.2f} given {row['given_mean_mm']:6.2f}/{row['given_max_mm']:6.2f} mm "
                  f"{row['wall_s']:6.1f} s  {row['reason']}", flush=True)
    return 0


def cmd_table(args) -> int:
    rows = [json.loads(p.read_text()) for p in sorted(Path(args.out).glob("*.json"))]
    order = [c for g in CASES.values() for c in g]
    order += [c + "@w0" for c in order if not c.endswith("@w0")]
    rows.sort(key=lambda r: (r["body"], order.index(r["case"]) if r["case"] in order else 99))
    gds = {r["body"]: r for r in rows if r["case"] == "gds"}
    print("| body | case | steps | actuations | Broyden | mean / max error mm (estimated pose) | "
          "mean / max mm (given frame) | wall s | wall / gds | note |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        base = gds.get(r["body"])
        ratio = f"{r['wall_s'] / base['wall_s']:.2f}" if base else "—"
        note = []
        if "eta_waist" in r and r["case"] in ("hybrid", "hybrid_nonormal", "hybrid@w0"):
            note.append(f"η waist {r['eta_waist']:.4f}")
        if "pose_error_vs_truth" in r:
            note.append("pose error vs truth {:.1f}° {:.1f} mm".format(*r["pose_error_vs_truth"]))
        if r.get("pose_bound_hit"):
            note.append("bound hit")
        if "a_err_kpa" in r:
            note.append(f"max pressure error {r['a_err_kpa']:.2f} kPa")
        if "budget" in r:
            note.append(f"budget {r['budget']}")
        if not r["trials_inside_limits"]:
            note.append("TRIAL OUTSIDE LIMITS")
        print(f"| {r['body']} | {r['case']} | {r['steps'] or '—'} | {r['actuations']} | {r['broyden'] or '—'} | "
              f"{r['mean_mm']:.2f} / {r['max_mm']:.2f} | {r['given_mean_mm']:.2f} / {r['given_max_mm']:.2f} | "
              f"{r['wall_s']:.1f} | {ratio} | {'; '.join(note)} |")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="bench/solvers.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("--bodies", default="dev_01,dev_02,dev_03,dev_04")
    r.add_argument("--cases", default="core")
    r.add_argument("--out", default="/tmp/mannequin-bench-solvers")
    r.add_argument("--rig", default=None)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--force", action="store_true")
    t = sub.add_parser("table")
    t.add_argument("out")
    args = p.parse_args(argv)
    return cmd_run(args) if args.cmd == "run" else cmd_table(args)


if __name__ == "__main__":
    sys.exit(main())
