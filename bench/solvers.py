"""Solver benchmark scored against the best reachable, on plants that are not the solver's model.

Not a timed test. The optimizer models with the rig file ``--rig`` (deploy/rigs/sim.toml); the plant it
drives (``SimPlant`` with ``plant_rig``) takes its physics, pressure sensors and camera pose from a
mismatch rig (deploy/rigs/sim-mismatch*.toml). For every plant × body the best reachable error is
computed on the *plant's* truth (``mannequin reach`` with ``SkinPredictor.for_plant``: a benchmark may
look at the plant, a solver never does); for every solver, each actuation's pressures are scored on
the same truth (noise-free, at the best pose the solver's pose mode allows), so the running best can
be compared with the best reachable actuation by actuation. One JSON row per case goes into OUT.

    .venv/bin/python bench/solvers.py make-reach                      # data/bodies/reach_* (once)
    .venv/bin/python bench/solvers.py run --plants sim-mismatch --bodies dev_01,reach_m1 --solvers model,lm --out /tmp/b
    .venv/bin/python bench/solvers.py table /tmp/b

The structurally different plant family: ``--variants 1-20`` adds the cable-net test plants
(``simulation.cablenet``, ``variant_rig(model rig, seed)``: another physics, seeded structure) and
``--plants sim`` the plain model-as-plant; each variant also gets ``--reach-targets`` reachable targets
made on its own truth at known setpoints (``reach_t1``…, written to OUT/targets). ``--jobs SECONDS``
stops starting new cases after that much wall time; a run resumes where it stopped (one file per case):

    .venv/bin/python bench/solvers.py run --plants sim --variants 1-20 --bodies dev_01,dev_02,dev_03 \
        --reach-targets 2 --solvers model,lm,dfols,hybrid --jobs 3600 --out /tmp/family
    .venv/bin/python bench/solvers.py table /tmp/family
    .venv/bin/python bench/solvers.py weight --bodies dev_01,dev_03,reach_m1 --out /tmp/w   # the ϖ ablation
    .venv/bin/python bench/solvers.py weight-table /tmp/w

DFO-LS (residuals) and Py-BOBYQA (D) minimise the same pose-optimal objective as our solvers (the
pose fitted within its bounds at every evaluation, no actuation), from the same start (zero), with
the variables scaled to the pressure range (``scaling_within_bounds``), a starting trust radius of a
quarter of the range and a fixed budget (they have no stopping rule of their own).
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

from bench.seeds import parse_seeds  # noqa: E402
from optimizer_service.jobs.driver import drive  # noqa: E402
from optimizer_service.skinmodel.predictor import SkinPredictor  # noqa: E402
from optimizer_service.skinmodel.reach import best_reachable  # noqa: E402
from optimizer_service.core.residuals import PoseParams, fit_pose  # noqa: E402
from optimizer_service.plants.sim import SimPlant  # noqa: E402
from optimizer_service.plants.base import observe
from optimizer_service.solvers.registry import setup_solver  # noqa: E402
from shared.config import load_rig  # noqa: E402
from shared.geometry import Mesh, bodies_dir, load_mesh, save_mesh  # noqa: E402
from simulation.cablenet.rigs import variant_rig  # noqa: E402

HARDWARE_S_PER_ACTUATION = 12.5
# On a reachable target the best reachable is a few hundredths of a millimetre (the plant's mesh against
# the sampler's spline), so "1.05×" alone would ask for micrometres, below what a scan resolves (the
# measured sample noise is 0.03–0.07 mm per axis). The table also counts a solver within f× when it is
# within f·best + ALLOW_MM; both columns are shown.
ALLOW_MM = 0.02
RIGS = ROOT / "deploy" / "rigs"
# Reachable targets: each mismatch plant's skin at these setpoints (the answer is known; none near zero).
REACH_SETPOINTS = [[6.3, 4.6, 7.4, 5.7], [4.0, 8.0, 5.0, 3.5], [8.5, 3.5, 3.5, 7.0], [5.0, 6.0, 8.5, 4.5]]
REACH_PLANTS = {"m": "sim-mismatch", "s": "sim-mismatch-strong"}
REACH_SPAN = (0.3, 0.75)  # a rig of another chamber count: seeded setpoints within this share of each range


def reach_setpoints(rig, n: int) -> list[list[float]]:
    """The first ``n`` known setpoints of reachable targets: REACH_SETPOINTS on a four-chamber rig (the tables'
    targets), else seeded draws within REACH_SPAN of each chamber's range (target i: seed i)."""
    if rig.k == len(REACH_SETPOINTS[0]):
        return REACH_SETPOINTS[:n]
    lo, hi = rig.min_kpa(), rig.max_kpa()
    return [(lo + (hi - lo) * np.random.default_rng(i).uniform(*REACH_SPAN, rig.k)).round(1).tolist()
            for i in range(1, n + 1)]
BUDGET = {"model": 20, "lm": 30, "hybrid": 60, "gds": 60, "incremental": 60, "dfols": 30, "bobyqa": 30}


def rig_path(name: str) -> Path:
    p = Path(name)
    return p if p.suffix == ".toml" else RIGS / f"{name}.toml"


def reach_manifest() -> dict:
    p = bodies_dir() / "reach_manifest.json"
    return json.loads(p.read_text()) if p.exists() else {}


def load_target(body: str) -> Mesh:
    p = bodies_dir() / f"{body}_roi.ply"
    if not p.exists():
        p = bodies_dir() / f"{body}.ply"
    return load_mesh(p, units="m")


# ---- reachable targets ---------------------------------------------------------------------------------

def cmd_make_reach(args) -> int:
    model = load_rig(rig_path(args.rig))
    manifest = {"what": "reachable targets: the skin of a mismatch plant rig at known setpoints (bench/solvers.py "
                        "make-reach); a solver driving that plant through the model rig should find the setpoint",
                "model_rig": "deploy/rigs/sim.toml", "bodies": {}}
    for tag, plant_name in REACH_PLANTS.items():
        plant = load_rig(rig_path(plant_name))
        truth = SkinPredictor.for_plant(model, plant)
        for i, a in enumerate(REACH_SETPOINTS, 1):
            state = truth.skin.solve(truth.true_pressure_kpa(a), warm=False)
            name = f"reach_{tag}{i}"
            save_mesh(bodies_dir() / f"{name}.ply", Mesh(state.nodes_m.copy(), state.triangles.astype(np.int32), name))
            manifest["bodies"][name] = {"plant_rig": f"deploy/rigs/{plant_name}.toml", "setpoint_kpa": a,
                                        "true_pressure_kpa": [float(x) for x in truth.true_pressure_kpa(a)]}
            print(f"{name}: {plant_name} at {a} kPa ({len(state.nodes_m)} nodes)", flush=True)
    (bodies_dir() / "reach_manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    return 0


# ---- scoring on the plant's truth ------------------------------------------------------------------

class Truth:
    """The plant's noise-free samples at a setpoint, scored against the target at the best allowed pose."""

    def __init__(self, model_rig, plant_rig, objective, pose_mode: str, centre_m) -> None:
        self.predictor = SkinPredictor.for_plant(model_rig, plant_rig)
        self.objective = objective
        cfg = model_rig.optimizer
        self.params = PoseParams(np.eye(4), np.asarray(centre_m), pose_mode, np.radians(cfg.pose_bound_deg),
                                 float(cfg.pose_bound_mm))

    def evaluation(self, a_kpa):
        p = self.predictor.predict(a_kpa)
        return fit_pose(self.objective, p.points_m, p.normals, self.params, np.zeros(6), iters=10)[1]

    def error_mm(self, a_kpa) -> tuple[float, float]:
        ev = self.evaluation(a_kpa)
        return ev.mean_err_mm, ev.max_err_mm


def d_scores(truth: Truth, a_opt, best: dict) -> dict:
    """The objective the solvers minimise, D (positions and normals), on the plant's truth at the solver's
    result and at the best reachable's pressures, scored by the same objective and pose: √(D / D_best)
    is the solver's ratio in what it was asked to minimise (in the units of an rms error)."""
    d_opt, d_best = truth.evaluation(a_opt).D, truth.evaluation(best["a_kpa"]).D
    return {"true_D_mm2": d_opt, "best_D_mm2": d_best,
            "ratio_D": float(np.sqrt(d_opt / d_best)) if d_best > 0 else float("nan")}


def held_kpa(sim: SimPlant, a_opt) -> np.ndarray:
    """The setpoint the skin acts with when the rig, vented at the end of the job, is driven to the result
    again (the customer's fitting, from rest), as measured pressures: on a plant with hysteresis and drift
    the bladders then lag by their play and act with the gain the job's loadings have crept to. The truth
    scores a setpoint history-free; this is the shape the result actually gives. Moves the plant's history."""
    a_opt = np.asarray(a_opt, np.float64)
    if sim.history is None:
        return a_opt
    sim.history.apply(np.zeros_like(a_opt))  # vented: every chamber at atmosphere
    acting = sim.history.apply(sim.true_pressure_kpa(a_opt))
    return sim.gain * acting + sim.offset_kpa


def first_within(errors: list[float], limit: float) -> int | None:
    best = np.minimum.accumulate(errors)
    hit = np.flatnonzero(best <= limit)
    return int(hit[0]) + 1 if len(hit) else None


def reach_row(model_rig, plant_rig, plant_name: str, body: str, mesh: Mesh, out: Path, pose_mode=None) -> dict:
    path = out / f"reach__{plant_name}__{body}.json"
    if path.exists():
        return json.loads(path.read_text())
    res = best_reachable(model_rig, mesh, predictor=SkinPredictor.for_plant(model_rig, plant_rig), pose_mode=pose_mode)
    row = {"plant": plant_name, "body": body, "mean_mm": res.mean_err_mm, "max_mm": res.max_err_mm,
           "a_kpa": [float(x) for x in res.a_kpa], "wall_s": res.wall_s, "model_solves": res.model_solves,
           "zones": {k: {kk: vv for kk, vv in v.items() if kk != "mask"} for k, v in res.zones.items()}}
    path.write_text(json.dumps(row, indent=1))
    print(f"{plant_name:20s} {body:9s} best reachable mean {res.mean_err_mm:.3f} max {res.max_err_mm:.2f} mm "
          f"at {np.round(res.a_kpa, 2).tolist()} ({res.wall_s:.0f} s)", flush=True)
    return row


class TimedPlant:
    """Wraps a plant: time spent in it (the stand-in for the rig's settling) and the trials asked."""

    def __init__(self, plant):
        self.plant, self.plant_s, self.plant_cpu_s, self.trials = plant, 0.0, 0.0, []

    @property
    def actuations(self):
        return self.plant.actuations

    def actuate(self, a):
        t, cpu = time.perf_counter(), time.process_time()
        self.trials.append(np.array(a, float))
        m = self.plant.actuate(a)
        self.plant_s += time.perf_counter() - t
        self.plant_cpu_s += time.process_time() - cpu
        return m


def solve_row(solver_name: str, model_rig, plant_rig, plant_name: str, body: str, mesh: Mesh, best: dict,
              seed: int, pose_mode=None, setpoint_kpa=None, history: bool = True, undershoot_kpa: float = 0.0,
              predictor=None) -> dict:
    """One solve of ``solver_name`` on a fresh plant, scored on its truth. ``predictor``: what ``model`` plans on
    (default: the rig's own, ``predictor_for_rig``)."""
    sim = SimPlant(model_rig, plant_rig=plant_rig, seed=seed, undershoot_kpa=undershoot_kpa)
    if not history:  # the plant without its pressure hysteresis and drift: it then answers as its truth does
        sim.history = None
    plant = TimedPlant(sim)
    budget = BUDGET.get(solver_name, 60)
    t0, cpu0 = time.perf_counter(), time.process_time()
    base_solver = "gds" if solver_name in ("dfols", "bobyqa") else solver_name
    kw = {"incremental_step": 1.5} if solver_name == "incremental" else {}
    solver, sampler = setup_solver(model_rig, mesh, solver=base_solver, max_actuations=budget, pose_mode=pose_mode,
                                   predictor=predictor, **kw)
    if solver_name in ("dfols", "bobyqa"):
        measured, state, reason, pose_mode = _dfo(solver_name, solver, sampler, plant, model_rig, budget)
        a_opt = measured["a"]
    else:
        out = drive(solver, plant, sampler)
        res = out.result
        state, reason, a_opt, pose_mode = out.state, out.reason, res.a_opt_kpa, res.pose_mode
        measured = {"mean": res.mean_err_mm, "max": res.max_err_mm, "extra": res.extra,
                    "kinds": [h.kind for h in res.history], "D": [h.D for h in res.history]}
    wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    objective = solver.objective
    if not objective.mask.any():
        objective.restrict_to_target(np.eye(4))
    centre = SkinPredictor(model_rig).predict(np.zeros(model_rig.k)).points_m[objective.mask].mean(axis=0)
    truth = Truth(model_rig, plant_rig, objective, pose_mode, centre)
    errors = [truth.error_mm(a)[0] for a in plant.trials]
    final_mean, final_max = truth.error_mm(a_opt)
    b = best["mean_mm"]
    trials = np.array(plant.trials)
    row = {"plant": plant_name, "body": body, "solver": solver_name, "state": state, "reason": reason,
           "undershoot_kpa": undershoot_kpa,
           "actuations": len(plant.trials), "budget": budget, "pose_mode": pose_mode,
           "a_opt_kpa": [float(x) for x in a_opt], "true_mean_mm": final_mean, "true_max_mm": final_max,
           "measured_mean_mm": measured["mean"], "measured_max_mm": measured["max"], "best_reachable_mm": b,
           "ratio": final_mean / b if b > 0 else float("nan"), "true_errors_mm": errors,
           "to_1.10": first_within(errors, 1.10 * b), "to_1.05": first_within(errors, 1.05 * b),
           "wall_s": wall, "plant_s": plant.plant_s, "compute_s": wall - plant.plant_s,
           "compute_cpu_s": cpu - plant.plant_cpu_s,
           "hardware_s": len(plant.trials) * HARDWARE_S_PER_ACTUATION + (wall - plant.plant_s),
           "trials_inside_limits": bool(np.all(trials >= model_rig.min_kpa() - 1e-12)
                                        and np.all(trials <= model_rig.max_kpa() + 1e-12))}
    row.update(d_scores(truth, a_opt, best))
    held_mean, _ = truth.error_mm(held_kpa(sim, a_opt))
    row.update({"held_mean_mm": held_mean, "held_ratio": held_mean / b if b > 0 else float("nan"),
                "trials_kpa": trials.tolist()})
    if setpoint_kpa is None:
        setpoint_kpa = reach_manifest().get("bodies", {}).get(body, {}).get("setpoint_kpa")
    if setpoint_kpa is not None:
        row["a_err_kpa"] = float(np.max(np.abs(np.array(a_opt) - setpoint_kpa)))
    if measured.get("extra"):
        row["model_solves"] = measured["extra"].get("model_solves", 0)
        row["noise_mm"] = measured["extra"].get("noise_mm")
        row["scan_noise_mm"] = measured["extra"].get("scan_noise_mm")  # σ from the scatter between two captures
        row["gains"] = measured["extra"].get("predicted")  # per step: the predicted and the measured gain of D
        row["model_match"] = measured["extra"].get("model_match")  # the model's mismatch where a stop was weighed
    if measured.get("kinds"):  # what each actuation was for, and its D as measured under the pose of its time
        row["kinds"], row["measured_D_mm2"] = measured["kinds"], measured["D"]
    return row


def _dfo(name, solver, sampler, plant, rig, budget):
    """DFO-LS / Py-BOBYQA on the pose-optimal residual (the pose fitted at every evaluation)."""
    obj = solver.objective
    obj.restrict_to_target(np.eye(4))
    lo, hi = rig.min_kpa(), rig.max_kpa()
    params = None
    best = {"D": np.inf}

    def resid(a):
        nonlocal params
        a = np.asarray(a, float)
        if np.any(a < lo - 1e-9) or np.any(a > hi + 1e-9):
            raise AssertionError(f"{name} proposed {a.tolist()} outside the limits")
        a = np.minimum(np.maximum(a, lo), hi)  # round-off only (checked above)
        o = observe(sampler, plant.actuate(a), noise=False)
        if params is None:
            params = PoseParams(np.eye(4), o.points_m[obj.mask].mean(axis=0), solver.pose.mode,
                                np.radians(rig.optimizer.pose_bound_deg), rig.optimizer.pose_bound_mm)
        _, ev = fit_pose(obj, o.points_m, o.normals, params, np.zeros(6))
        if ev.D < best["D"]:
            best.update(D=ev.D, ev=ev, a=a.copy())
        return ev.r

    a0 = np.zeros(rig.k)
    state, reason = "done", ""
    try:
        if name == "dfols":
            import dfols

            sol = dfols.solve(resid, a0, bounds=(lo, hi), maxfun=budget, rhobeg=0.25, scaling_within_bounds=True)
        else:
            import pybobyqa

            sol = pybobyqa.solve(lambda a: float(np.sum(resid(a) ** 2)), a0,
                                 bounds=(lo, hi), maxfun=budget, rhobeg=0.25, scaling_within_bounds=True,
                                 seek_global_minimum=False)
        reason = str(sol.msg)
    except Exception as exc:  # a library failing mid-run is recorded, not hidden
        state, reason = "failed", f"{type(exc).__name__}: {exc}"
    if "ev" not in best:  # the library failed before its first evaluation: nothing was measured
        return {"mean": float("nan"), "max": float("nan"), "a": a0}, "failed", reason, solver.pose.mode
    ev = best["ev"]
    return {"mean": ev.mean_err_mm, "max": ev.max_err_mm, "a": best["a"]}, state, reason, solver.pose.mode



def variant_targets(model_rig, plant_rig, plant_name: str, n: int, out: Path) -> dict[str, tuple[Mesh, list]]:
    """Reachable targets of a variant: its own truth's skin at the first ``n`` REACH_SETPOINTS (cached in OUT)."""
    folder = out / "targets"
    folder.mkdir(exist_ok=True)
    truth = None
    targets = {}
    for i, a in enumerate(reach_setpoints(model_rig, n), 1):
        name = f"reach_t{i}"
        path = folder / f"{plant_name}__{name}.ply"
        if not path.exists():
            truth = truth or SkinPredictor.for_plant(model_rig, plant_rig)
            state = truth.skin.solve(truth.true_pressure_kpa(a), warm=False)
            save_mesh(path, Mesh(state.nodes_m.copy(), state.triangles.astype(np.int32), name))
        targets[name] = (load_mesh(path, units="m"), a)
    return targets


def plant_cases(args, model_rig, out: Path) -> list[tuple[str, object, list[tuple[str, Mesh, list | None]]]]:
    """(plant name, plant rig, [(body, mesh, known setpoint or None)]) for every plant of the run."""
    bodies = [b for b in args.bodies.split(",") if b]
    cases = []
    for plant_name in filter(None, args.plants.split(",")):
        plant_rig = load_rig(rig_path(plant_name))
        mine = []
        for body in bodies:
            reach = reach_manifest().get("bodies", {}).get(body)
            if body.startswith("reach_") and (reach is None or reach["plant_rig"] != f"deploy/rigs/{plant_name}.toml"):
                continue  # a reachable target belongs to its own plant
            mine.append((body, load_target(body), None))
        cases.append((plant_name, plant_rig, mine))
    for seed in parse_seeds(args.variants):
        plant_name = f"cablenet-{seed}"
        plant_rig = variant_rig(model_rig, seed)
        mine = [(b, load_target(b), None) for b in bodies if not b.startswith("reach_")]
        mine += [(name, mesh, a) for name, (mesh, a) in
                 variant_targets(model_rig, plant_rig, plant_name, args.reach_targets, out).items()]
        cases.append((plant_name, plant_rig, mine))
    return cases


# The benchmark's outside solvers and the module each needs (the ``bench`` extra of pyproject.toml).
LIBRARIES = {"dfols": ("dfols", "DFO-LS"), "bobyqa": ("pybobyqa", "Py-BOBYQA")}


def missing_library(solver_names) -> str:
    """One line naming the first outside solver whose library is not installed, or ''."""
    import importlib.util

    for name in solver_names:
        module, package = LIBRARIES.get(name, (None, None))
        if module and importlib.util.find_spec(module) is None:
            return (f"bench/solvers.py: solver {name!r} needs {package} (module {module!r}), which is not installed: "
                    "pip install -e '.[bench]'")
    return ""


def cmd_run(args) -> int:
    missing = missing_library(args.solvers.split(","))
    if missing:
        print(missing, file=sys.stderr)
        return 2
    model_rig = load_rig(rig_path(args.rig), calibration=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    for plant_name, plant_rig, bodies in plant_cases(args, model_rig, out):
        for body, mesh, setpoint in bodies:
            todo = [s for s in args.solvers.split(",")
                    if args.force or not (out / f"solve__{plant_name}__{body}__{s}.json").exists()]
            if not todo:
                continue
            if args.jobs is not None and time.perf_counter() - t_start > args.jobs:
                print(f"--jobs {args.jobs:g} s spent: stopping; run again to go on", flush=True)
                return 0
            best = reach_row(model_rig, plant_rig, plant_name, body, mesh, out, args.pose_mode)
            for solver_name in todo:
                path = out / f"solve__{plant_name}__{body}__{solver_name}.json"
                row = solve_row(solver_name, model_rig, plant_rig, plant_name, body, mesh, best, args.seed,
                                args.pose_mode, setpoint, history=not args.no_history,
                                undershoot_kpa=args.undershoot)
                path.write_text(json.dumps(row, indent=1))
                print(f"{plant_name:20s} {body:9s} {solver_name:11s} act {row['actuations']:3d} true mean "
                      f"{row['true_mean_mm']:6.3f} ({row['ratio']:.3f}x best {row['best_reachable_mm']:.3f}) "
                      f"to 1.10x {row['to_1.10']} to 1.05x {row['to_1.05']}  {row['wall_s']:.0f} s  {row['reason']}",
                      flush=True)
    return 0


def truth_for_row(model_rig, out: Path, row: dict, cache: dict | None = None) -> Truth:
    """The truth a result row was scored on (its plant, target and pose mode), built again; with ``cache``,
    once per plant, target and pose mode (the solvers of one case share it)."""
    key = (str(out), row["plant"], row["body"], row["pose_mode"])
    if cache is not None and key in cache:
        return cache[key]
    truth = _build_truth(model_rig, out, row)
    if cache is not None:
        cache[key] = truth
    return truth


def best_for_row(out: Path, row: dict) -> dict:
    """The best reachable row of a result's plant and target."""
    return json.loads((out / f"reach__{row['plant']}__{row['body']}.json").read_text())


def _build_truth(model_rig, out: Path, row: dict) -> Truth:
    plant = row["plant"]
    plant_rig = (variant_rig(model_rig, int(plant.split("-", 1)[1])) if plant.startswith("cablenet-")
                 else load_rig(rig_path(plant)))
    ply = out / "targets" / f"{plant}__{row['body']}.ply"
    mesh = load_mesh(ply, units="m") if ply.exists() else load_target(row["body"])
    solver, _ = setup_solver(model_rig, mesh, solver="lm", pose_mode=row["pose_mode"])
    objective = solver.objective
    objective.restrict_to_target(np.eye(4))
    centre = SkinPredictor(model_rig).predict(np.zeros(model_rig.k)).points_m[objective.mask].mean(axis=0)
    return Truth(model_rig, plant_rig, objective, row["pose_mode"], centre)


def cmd_rescore(args) -> int:
    """Add the D scores (``d_scores``) to result rows written before they were recorded."""
    model_rig = load_rig(rig_path(args.rig), calibration=True)
    truths: dict = {}  # one truth per plant, target and pose mode
    for d in args.out:
        out = Path(d)
        for path in sorted(out.glob("solve__*.json")):
            row = json.loads(path.read_text())
            if "ratio_D" in row:
                continue
            truth = truth_for_row(model_rig, out, row, truths)
            best = best_for_row(out, row)
            row.update(d_scores(truth, row["a_opt_kpa"], best))
            path.write_text(json.dumps(row, indent=1))
            print(f"{path.name}: √(D/D_best) {row['ratio_D']:.3f} (mean-error ratio {row['ratio']:.3f})", flush=True)
    return 0


def cmd_floors(args) -> int:
    """Reachable targets: what the 1.05× bar on the mean error asks of D, in the scan's noise floors.

    For each result row, the truth along the straight line from the best reachable's pressures to the
    solver's result: where the mean error first reaches 1.05× the best (bisection), the excess of D over
    the best there, against the noise floor of D at the best (``noise_floor_mm2`` with the job's split-scan
    σ, and with its two-capture σ). A bar below one floor is one no measurement of D can confirm."""
    from optimizer_service.core.residuals import noise_floor_mm2

    model_rig = load_rig(rig_path(args.rig), calibration=True)
    truths: dict = {}  # one truth per plant, target and pose mode
    print("| plant | target | solver | ratio (mean error) | √(D/D best) | D − D best at the result mm² | "
          "D − D best at 1.05× mm² | noise floor split / two captures mm² | the 1.05× bar in split floors |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    bars = []
    for d in args.out:
        out = Path(d)
        for path in sorted(out.glob("solve__*__reach_*.json")):
            row = json.loads(path.read_text())
            if row["solver"] not in args.solvers.split(","):
                continue
            truth = truth_for_row(model_rig, out, row, truths)
            best = best_for_row(out, row)
            a_best, a_opt = np.array(best["a_kpa"]), np.array(row["a_opt_kpa"])
            ev_best = truth.evaluation(a_best)
            bar_mm = 1.05 * ev_best.mean_err_mm
            d_bar = float("nan")
            if row["ratio"] > 1.05:
                lo_t, hi_t = 0.0, 1.0  # mean error ≤ bar at lo_t, > bar at hi_t
                for _ in range(args.bisections):
                    t = 0.5 * (lo_t + hi_t)
                    if truth.evaluation(a_best + t * (a_opt - a_best)).mean_err_mm <= bar_mm:
                        lo_t = t
                    else:
                        hi_t = t
                d_bar = truth.evaluation(a_best + hi_t * (a_opt - a_best)).D - ev_best.D
            split = noise_floor_mm2(ev_best, row.get("noise_mm") or float("nan"))
            pair = noise_floor_mm2(ev_best, row.get("scan_noise_mm") or float("nan"))
            if np.isfinite(d_bar) and split > 0:
                bars.append(d_bar / split)
            print(f"| {row['plant']} | {row['body']} | {row['solver']} | {row['ratio']:.3f} | {row['ratio_D']:.3f} | "
                  f"{row['true_D_mm2'] - row['best_D_mm2']:.2f} | {_fmt(d_bar if np.isfinite(d_bar) else None)} | "
                  f"{split:.2f} / {_fmt(pair if pair > 0 else None)} | "
                  f"{_fmt(d_bar / split if np.isfinite(d_bar) and split > 0 else None)} |", flush=True)
    if bars:
        print(f"\nThe 1.05× bar in split-scan noise floors of D: median {np.median(bars):.2f}, "
              f"range {min(bars):.2f}–{max(bars):.2f} over {len(bars)} results above it.")
    return 0


def cmd_gap(args) -> int:
    """At a result, what one Gauss–Newton step on the plant's truth (its Jacobian by differences of
    ``--h`` kPa) would still gain in D: a gain far above the noise floor that the solver's own prediction
    did not see says its slope there was wrong, not that the rig could not tell."""
    from optimizer_service.core.residuals import bounded_gn_step

    out = Path(args.out)
    missing = [c for c in args.cases if not (out / f"solve__{c}.json").exists()]
    if missing:
        print(f"bench/solvers.py gap: no result {', '.join(missing)} in {out} (cases are named "
              "PLANT__TARGET__SOLVER, as its solve__*.json files)", file=sys.stderr)
        return 2
    model_rig = load_rig(rig_path(args.rig), calibration=True)
    truths: dict = {}  # one truth per plant, target and pose mode
    for case in args.cases:
        row = json.loads((out / f"solve__{case}.json").read_text())
        truth = truth_for_row(model_rig, out, row, truths)
        best = best_for_row(out, row)
        a = np.array(row["a_opt_kpa"])
        ev = truth.evaluation(a)
        jac = np.column_stack([(truth.evaluation(a + args.h * e).r - ev.r) / args.h for e in np.eye(len(a))])
        step, pred = bounded_gn_step(jac, ev.r, model_rig.min_kpa() - a, model_rig.max_kpa() - a,
                                     np.sqrt((jac ** 2).sum(axis=0)), mu=1e-4)
        ev2 = truth.evaluation(a + step[: len(a)])
        last = (row.get("reason") or "")[:60]
        print(f"{case}: D {ev.D:.2f} mm² at the result, {truth.evaluation(best['a_kpa']).D:.2f} at the best reachable; "
              f"a truth Gauss-Newton step {np.round(step[: len(a)], 2).tolist()} kPa gains {ev.D - ev2.D:.2f} mm² "
              f"(mean {ev.mean_err_mm:.3f} -> {ev2.mean_err_mm:.3f} mm, best {best['mean_mm']:.3f}); the solver "
              f"stopped on: {last}", flush=True)
    return 0


def _fmt(x, spec=".2f"):
    return "—" if x is None else format(x, spec)


def _within(r: dict, f: float) -> int | None:
    return first_within(r["true_errors_mm"], f * r["best_reachable_mm"] + ALLOW_MM)


def cmd_table(args) -> int:
    rows = _rows_or_none(args.out)
    if rows is None:
        return 2
    order = list(BUDGET)
    rows.sort(key=lambda r: (r["plant"], not r["body"].startswith("reach"), r["body"], order.index(r["solver"])))
    print("| plant | body | solver | actuations (budget) | best reachable mm | final mean / max mm (plant truth) "
          f"| ratio | held ratio | to 1.10× | to 1.05× | to 1.05× + {ALLOW_MM} mm | pressure error kPa | hardware min | note |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        note = []
        if not r["trials_inside_limits"]:
            note.append("TRIAL OUTSIDE LIMITS")
        if r["state"] != "done":
            note.append(r["state"])
        if r.get("model_solves"):
            note.append(f"{r['model_solves']} model solves")
        print(f"| {r['plant']} | {r['body']} | {r['solver']} | {r['actuations']} ({r['budget']}) | "
              f"{r['best_reachable_mm']:.3f} | {r['true_mean_mm']:.3f} / {r['true_max_mm']:.2f} | {r['ratio']:.3f} | "
              f"{_fmt(r.get('held_ratio'), '.3f')} | {_fmt(r['to_1.10'], 'd')} | {_fmt(r['to_1.05'], 'd')} | {_fmt(_within(r, 1.05), 'd')} | "
              f"{_fmt(r.get('a_err_kpa'))} | "
              f"{r['hardware_s'] / 60:.1f} | {'; '.join(note)} |")
    print()
    print(f"| plant | targets | solver | median actuations to 1.05× + {ALLOW_MM} mm | reached it | median to 1.05× | "
          "median to 1.10× | median actuations used | median ratio | median hardware min |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    groups = {}
    for r in rows:
        kind = "reachable" if r["body"].startswith("reach") else "bodies"
        groups.setdefault((r["plant"], kind, r["solver"]), []).append(r)
    for (plant, kind, solver), rs in sorted(groups.items(), key=lambda kv: (kv[0][0], kv[0][1], order.index(kv[0][2]))):
        # a target never reached counts as the budget + 1 (it is worse than any that were)
        to105 = [r["to_1.05"] if r["to_1.05"] is not None else r["budget"] + 1 for r in rs]
        to110 = [r["to_1.10"] if r["to_1.10"] is not None else r["budget"] + 1 for r in rs]
        allow = [w if (w := _within(r, 1.05)) is not None else r["budget"] + 1 for r in rs]
        print(f"| {plant} | {kind} ({len(rs)}) | {solver} | {np.median(allow):.1f} | "
              f"{sum(_within(r, 1.05) is not None for r in rs)}/{len(rs)} | {np.median(to105):.1f} | "
              f"{np.median(to110):.1f} | {np.median([r['actuations'] for r in rs]):.1f} | "
              f"{np.median([r['ratio'] for r in rs]):.3f} | {np.median([r['hardware_s'] for r in rs]) / 60:.1f} |")
    print("\nA target a solver never brought within the bound counts as its budget + 1 in the medians.")
    family = [r for r in rows if r["plant"].startswith("cablenet-")]
    if family:
        print()
        family_table(family, order)
    return 0


def _rows_or_none(folders) -> list[dict] | None:
    rows = [json.loads(p.read_text()) for d in folders for p in sorted(Path(d).glob("solve__*.json"))]
    if not rows:
        print(f"bench/solvers.py: no solve__*.json results in {', '.join(map(str, folders))}", file=sys.stderr)
        return None
    return rows


def cmd_cases(args) -> int:
    """One line per plant and target, a column per solver: actuations, ratio, held ratio (the plant-family table's
    every case, compact)."""
    rows = _rows_or_none(args.out)
    if rows is None:
        return 2
    order = [s for s in BUDGET if any(r["solver"] == s for r in rows)]
    cases: dict[tuple[str, str], dict] = {}
    for r in rows:
        cases.setdefault((r["plant"], r["body"]), {})[r["solver"]] = r
    key = lambda c: (c[0] != "sim", int(c[0].split("-")[1]) if c[0].startswith("cablenet-") else 0, c[1])  # noqa: E731
    print("| plant | target | best reachable mm | " + " | ".join(f"{s}: actuations, ratio, held" for s in order) + " |")
    print("| --- | --- | --- | " + " | ".join("---" for _ in order) + " |")
    for c in sorted(cases, key=key):
        by = cases[c]
        best = next(iter(by.values()))["best_reachable_mm"]
        cells = [f"{by[s]['actuations']}, {by[s]['ratio']:.3f}, {_fmt(by[s].get('held_ratio'), '.3f')}" if s in by else "—"
                 for s in order]
        print(f"| {c[0]} | {c[1]} | {best:.3f} | " + " | ".join(cells) + " |")
    return 0


def _after_final(r: dict) -> int:
    """Actuations a job spent after its running best first came within 1 % of its final error (truth)."""
    best = np.minimum.accumulate(r["true_errors_mm"])
    hit = np.flatnonzero(best <= 1.01 * r["true_mean_mm"])
    return r["actuations"] - (int(hit[0]) + 1 if len(hit) else r["actuations"])


def family_table(rows: list[dict], order: list[str]) -> None:
    """One line per solver and target kind over the whole plant family: the plant-family table."""
    print(f"| targets | solver | cases | median actuations to 1.05× + {ALLOW_MM} mm | reached it | "
          "median to 1.05× | median actuations used | median used after the final error was first seen (±1 %) | final ≤ 1.05× | median ratio | worst ratio (case) | median held ratio | held ≤ 1.05 | "
          "median √(D/D best) | worst √(D/D best) | "
          "median scan noise mm (split / two captures) | median rig min | worst rig min |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    groups = {}
    for r in rows:
        kind = "reachable" if r["body"].startswith("reach") else "bodies"
        groups.setdefault((kind, r["solver"]), []).append(r)
    for (kind, solver), rs in sorted(groups.items(), key=lambda kv: (kv[0][0], order.index(kv[0][1]))):
        allow = [w if (w := _within(r, 1.05)) is not None else r["budget"] + 1 for r in rs]
        to105 = [r["to_1.05"] if r["to_1.05"] is not None else r["budget"] + 1 for r in rs]
        worst = max(rs, key=lambda r: r["ratio"])
        noise = [r["noise_mm"] for r in rs if r.get("noise_mm") is not None]
        pair = [r["scan_noise_mm"] for r in rs if r.get("scan_noise_mm") is not None and np.isfinite(r["scan_noise_mm"])]
        rd = [r["ratio_D"] for r in rs if r.get("ratio_D") is not None]
        held = [r["held_ratio"] for r in rs if r.get("held_ratio") is not None]
        rig_min = [r["hardware_s"] / 60 for r in rs]
        print(f"| {kind} | {solver} | {len(rs)} ({len({r['plant'] for r in rs})} plants) | {np.median(allow):.1f} | "
              f"{sum(_within(r, 1.05) is not None for r in rs)}/{len(rs)} | {np.median(to105):.1f} | "
              f"{np.median([r['actuations'] for r in rs]):.1f} | {np.median([_after_final(r) for r in rs]):.1f} | "
              f"{sum(r['ratio'] <= 1.05 for r in rs)}/{len(rs)} | "
              f"{np.median([r['ratio'] for r in rs]):.3f} | {worst['ratio']:.3f} ({worst['plant']} {worst['body']}) | "
              f"{_fmt(float(np.median(held)) if held else None, '.3f')} | {sum(h <= 1.05 for h in held)}/{len(held)} | "
              f"{_fmt(float(np.median(rd)) if rd else None, '.3f')} | {_fmt(max(rd) if rd else None, '.3f')} | "
              f"{_fmt(float(np.median(noise)) if noise else None, '.3f')} / "
              f"{_fmt(float(np.median(pair)) if pair else None, '.3f')} | {np.median(rig_min):.1f} | "
              f"{max(rig_min):.1f} |")


# ---- the ϖ ablation ---------------------------------------------------------------------------------

def cmd_weight(args) -> int:
    """Best reachable on the model for each ϖ: mean/max error and the waist's normal deviation η."""
    base = load_rig(rig_path(args.rig))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for w in [float(x) for x in args.weights.split(",")]:
        rig = msgspec.structs.replace(base, optimizer=msgspec.structs.replace(base.optimizer, normal_weight=w))
        for body in args.bodies.split(","):
            path = out / f"weight__{w:g}__{body}.json"
            if path.exists():
                continue
            mesh = load_target(body)
            res = best_reachable(rig, mesh)
            ev = res.evaluation
            from optimizer_service.core.objective import region_weights
            from optimizer_service.core.sampling import sample_grid_uv

            wts = region_weights(sample_grid_uv(rig.roi), rig.chambers)
            waist = np.zeros(len(ev.eta), bool)
            for i, n in enumerate(rig.chamber_names):
                if "waist" in n:
                    waist |= wts[:, i] > 0
            waist &= ev.mask
            row = {"weight": w, "body": body, "mean_mm": res.mean_err_mm, "max_mm": res.max_err_mm,
                   "eta_waist": float(ev.eta[waist].mean()), "a_kpa": [float(x) for x in res.a_kpa],
                   "normal_share": float(np.sum(ev.r.reshape(-1, 6)[:, 3:] ** 2) / max(ev.D, 1e-12)),
                   "wall_s": res.wall_s}
            path.write_text(json.dumps(row, indent=1))
            print(f"ϖ={w:<6g} {body:9s} mean {res.mean_err_mm:.3f} max {res.max_err_mm:.2f} η waist "
                  f"{row['eta_waist']:.5f} a={np.round(res.a_kpa, 2).tolist()} normal share {row['normal_share']:.4f}",
                  flush=True)
    return 0


def cmd_weight_table(args) -> int:
    rows = [json.loads(p.read_text()) for p in sorted(Path(args.out).glob("weight__*.json"))]
    rows.sort(key=lambda r: (r["body"], r["weight"]))
    print("| body | ϖ (mm²) | best reachable mean / max mm | η waist (mean 1 − n·n) | normal share of D | "
          "pressures kPa |")
    print("| --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['body']} | {r['weight']:g} | {r['mean_mm']:.3f} / {r['max_mm']:.2f} | {r['eta_waist']:.5f} | "
              f"{r['normal_share']:.4f} | {', '.join(f'{x:.2f}' for x in r['a_kpa'])} |")
    return 0


def _non_negative(text: str) -> float:
    x = float(text)
    if not x >= 0.0:
        raise argparse.ArgumentTypeError(f"must be >= 0 kPa, got {text}")
    return x


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="bench/solvers.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    m = sub.add_parser("make-reach")
    m.add_argument("--rig", default="sim")
    r = sub.add_parser("run")
    r.add_argument("--rig", default="sim", help="the optimizer's model rig")
    r.add_argument("--plants", default="sim-mismatch,sim-mismatch-strong")
    r.add_argument("--bodies", default="reach_m1,reach_m2,reach_m3,reach_m4,reach_s1,reach_s2,reach_s3,reach_s4,"
                                       "dev_01,dev_02,dev_03,dev_04,dev_05,dev_06,dev_07,dev_08")
    r.add_argument("--variants", default="", help="cable-net test plants by seed, e.g. 1-20 (simulation/cablenet)")
    r.add_argument("--reach-targets", type=int, default=2, choices=range(0, len(REACH_SETPOINTS) + 1),
                   help="reachable targets made on each variant at known setpoints")
    r.add_argument("--jobs", type=float, default=None, metavar="SECONDS",
                   help="start no new case after this much wall time (a re-run goes on where it stopped)")
    r.add_argument("--no-history", action="store_true",
                   help="the plants without their pressure hysteresis and drift (use another --out)")
    r.add_argument("--undershoot", type=_non_negative, default=0.0, metavar="KPA",
                   help="approach every setpoint from below: a chamber going down passes KPA below it first "
                        "(SimPlant undershoot_kpa; use another --out)")
    r.add_argument("--solvers", default=",".join(BUDGET))
    r.add_argument("--out", default="/tmp/mannequin-bench-solvers")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--force", action="store_true")
    r.add_argument("--pose-mode", choices=["free", "bounded", "fixed"], default=None,
                   help="every solve's and best reachable's pose (default: the rig's, bounded)")
    t = sub.add_parser("table")
    t.add_argument("out", nargs="+", help="one or more result folders")
    rs = sub.add_parser("rescore", help="add the D scores to rows written without them")
    rs.add_argument("out", nargs="+")
    rs.add_argument("--rig", default="sim")
    gp = sub.add_parser("gap", help="what a Gauss-Newton step on the truth would still gain at a result")
    gp.add_argument("out")
    gp.add_argument("cases", nargs="+", help="PLANT__TARGET__SOLVER, as the result files are named")
    gp.add_argument("--rig", default="sim")
    gp.add_argument("--h", type=float, default=0.1, help="difference step, kPa")
    cs = sub.add_parser("cases", help="every case on one line, a column per solver")
    cs.add_argument("out", nargs="+")
    fl = sub.add_parser("floors", help="reachable targets: the 1.05× bar on the mean error in noise floors of D")
    fl.add_argument("out", nargs="+")
    fl.add_argument("--rig", default="sim")
    fl.add_argument("--solvers", default="model,lm,dfols,hybrid")
    fl.add_argument("--bisections", type=int, default=7)
    w = sub.add_parser("weight")
    w.add_argument("--rig", default="sim")
    w.add_argument("--weights", default="0,0.003,0.3,3,30")
    w.add_argument("--bodies", default="dev_01,dev_02,dev_03,dev_04,reach_m1,reach_m2")
    w.add_argument("--out", default="/tmp/mannequin-bench-weight")
    wt = sub.add_parser("weight-table")
    wt.add_argument("out")
    args = p.parse_args(argv)
    return {"make-reach": cmd_make_reach, "run": cmd_run, "table": cmd_table, "rescore": cmd_rescore,
            "floors": cmd_floors, "cases": cmd_cases, "gap": cmd_gap, "weight": cmd_weight, "weight-table": cmd_weight_table}[args.cmd](args)


if __name__ == "__main__":
    sys.exit(main())
