"""Closed-loop shaping on the learned model: the default solver's actuations to 1.05× of the best reachable.

On each cable-net variant (``variant_rig(model rig, seed)``) the default correction is learned from n designed
actuations of a fresh plant (bench/openloop.py's ``learn_correction``: ``design(rig, n, seed)`` and ``--heldout``
held out, no parameter fit). Then, for each target, the ``model`` solver runs closed loop (its measured stop,
bench/solvers.py's budget, ``--pose-mode``) on a fresh plant of the variant (one noise draw for every solve of
the variant), planning on

- ``physics``: the rig's skin model alone (``SkinPredictor``), the same run's baseline;
- ``learned n``: the physics plus the correction learned from n actuations (``CorrectedPredictor``).

Each solve is bench/solvers.py's ``solve_row``: every actuation scored on the plant's noise-free truth; "to
1.05×" is the first actuation whose running best is within 1.05× best reachable + ALLOW_MM (``first_within``).
One JSON per variant, target and model in OUT; ``table`` prints them.

    nice .venv/bin/python bench/closedloop.py run --variants 1-4 --bodies dev_01,dev_03 --sizes 9,20 --out /tmp/closedloop
    .venv/bin/python bench/closedloop.py table /tmp/closedloop
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.learned import at_nodes  # noqa: E402
from bench.openloop import SOLVE_SEED_OFFSET, learn_correction  # noqa: E402
from bench.seeds import parse_seeds  # noqa: E402
from bench.solvers import ALLOW_MM, BUDGET, first_within, load_target, reach_row, solve_row, variant_targets  # noqa: E402
from optimizer_service.skinmodel.learned import CorrectedPredictor  # noqa: E402
from optimizer_service.skinmodel.predictor import SkinPredictor  # noqa: E402
from shared.config import load_rig  # noqa: E402
from simulation.cablenet.rigs import variant_rig  # noqa: E402

SOLVER = "model"
WITHIN = 1.05  # the bar: actuations until the truth is within this times the best reachable (+ ALLOW_MM)
PHYSICS = "physics"


def label(n: int | None) -> str:
    return PHYSICS if n is None else f"learned{n}"


def to_within(row: dict) -> int | None:
    """The first actuation whose running best (truth) is within WITHIN × best reachable + ALLOW_MM."""
    return first_within(row["true_errors_mm"], WITHIN * row["best_reachable_mm"] + ALLOW_MM)


def counted(row: dict) -> int:
    """``to_within`` for a median: a target never brought within counts as the budget + 1 (bench/solvers.py's rule)."""
    w = to_within(row)
    return w if w is not None else row["budget"] + 1


def run_variant(args, shipped, seed: int, out: Path) -> None:
    name = f"cablenet-{seed}"
    plant_rig = variant_rig(shipped, seed)
    model = at_nodes(shipped, args.nodes)
    sizes = [int(x) for x in args.sizes.split(",") if x]
    targets = [(b, load_target(b), None) for b in args.bodies.split(",") if b]
    targets += [(t, mesh, a) for t, (mesh, a) in variant_targets(model, plant_rig, name, args.reach_targets, out).items()]
    corrections: dict[int, object] = {}  # learned once per variant and size, for every target
    for body, mesh, setpoint in targets:
        for n in [None, *sizes]:
            path = out / f"closed__{name}__{body}__{label(n)}.json"
            if path.exists():
                continue
            best = reach_row(model, plant_rig, name, body, mesh, out, pose_mode=args.pose_mode)
            physics = SkinPredictor(model)  # a fresh one per solve: its skin solves are warm-started
            extra: dict = {"model": label(n), "n": n}
            predictor = physics
            if n is not None:
                if n not in corrections:
                    corrections[n] = learn_correction(shipped, model, plant_rig, SkinPredictor(model), n, args.seed,
                                                      args.heldout)
                cf = corrections[n]
                predictor = CorrectedPredictor(physics, cf.correction)
                extra.update(heldout_physics_mm=cf.heldout_physics_mm, heldout_learned_mm=cf.heldout_after_mm)
            row = solve_row(SOLVER, model, plant_rig, name, body, mesh, best, args.seed + SOLVE_SEED_OFFSET,
                            args.pose_mode, setpoint, predictor=predictor)
            row.update(extra, nodes=args.nodes, load_average=os.getloadavg())
            path.write_text(json.dumps(row, indent=1))
            print(f"{name} {body:9s} {label(n):9s} act {row['actuations']:2d} to {WITHIN}x+{ALLOW_MM} "
                  f"{to_within(row)} ratio {row['ratio']:.3f} (best {row['best_reachable_mm']:.3f} mm) cpu "
                  f"{row['compute_cpu_s']:.0f} s: {row['reason'][:90]}", flush=True)


def run(args) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    shipped = load_rig(ROOT / "deploy" / "rigs" / "sim.toml")
    for seed in parse_seeds(args.variants):
        run_variant(args, shipped, seed, out)
    return 0


def table(dirs) -> int:
    rows = [json.loads(p.read_text()) for d in dirs for p in sorted(Path(d).glob("closed__*.json"))]
    if not rows:
        print(f"bench/closedloop.py: no closed__*.json results in {', '.join(map(str, dirs))}", file=sys.stderr)
        return 2
    models = sorted({r["model"] for r in rows}, key=lambda m: -1 if m == PHYSICS else int(m[len("learned"):]))
    cases: dict[tuple[str, str], dict] = {}
    for r in rows:
        cases.setdefault((r["plant"], r["body"]), {})[r["model"]] = r
    print(f"| plant | target | best reachable mm | model | to {WITHIN}× + {ALLOW_MM} mm | final ratio | actuations "
          "(budget) | planning CPU s | stop |")
    print("| --- | --- | ---: | --- | ---: | ---: | ---: | ---: | --- |")
    for (plant, body), by in sorted(cases.items(), key=lambda kv: (int(kv[0][0].split("-")[1]), kv[0][1])):
        for m in models:
            if m not in by:
                continue
            r = by[m]
            w = to_within(r)
            print(f"| {plant} | {body} | {r['best_reachable_mm']:.3f} | {m} | {'—' if w is None else w} | "
                  f"{r['ratio']:.3f} | {r['actuations']} ({r['budget']}) | {r['compute_cpu_s']:.0f} | "
                  f"{r['reason'][:70]} |")
    print()
    print(f"| targets | model | cases | median actuations to {WITHIN}× + {ALLOW_MM} mm | reached it | median final "
          "ratio | final ≤ 1.05× | median actuations used | median planning CPU s | to 1.05× fewer / same / more "
          "than physics (same case) |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for kind in ("bodies", "reachable"):
        for m in models:
            rs = [r for r in rows if r["model"] == m and r["body"].startswith("reach") == (kind == "reachable")]
            if not rs:
                continue
            base = [cases[(r["plant"], r["body"])].get(PHYSICS) for r in rs]
            diff = [np.sign(counted(r) - counted(b)) for r, b in zip(rs, base) if b is not None]
            vs = "—" if m == PHYSICS else f"{diff.count(-1)} / {diff.count(0)} / {diff.count(1)}"
            print(f"| {kind} | {m} | {len(rs)} | {np.median([counted(r) for r in rs]):.1f} | "
                  f"{sum(to_within(r) is not None for r in rs)}/{len(rs)} | {np.median([r['ratio'] for r in rs]):.3f} | "
                  f"{sum(r['ratio'] <= WITHIN for r in rs)}/{len(rs)} | {np.median([r['actuations'] for r in rs]):.1f} | "
                  f"{np.median([r['compute_cpu_s'] for r in rs]):.0f} | {vs} |")
    print(f"\nA target never brought within the bound counts as the budget + 1 ({BUDGET[SOLVER] + 1}) in the medians.")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="bench/closedloop.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("--variants", default="1", help="cable-net variant seeds, e.g. 1-4")
    r.add_argument("--bodies", default="dev_01,dev_03")
    r.add_argument("--reach-targets", type=int, default=0, help="reachable targets per variant (bench/solvers.py's)")
    r.add_argument("--sizes", default="9,20", help="learned actuations")
    r.add_argument("--heldout", type=int, default=4)
    r.add_argument("--nodes", type=int, default=300)
    r.add_argument("--pose-mode", choices=["free", "bounded", "fixed"], default="fixed")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--out", required=True)
    t = sub.add_parser("table")
    t.add_argument("dirs", nargs="+")
    args = p.parse_args(argv)
    return run(args) if args.cmd == "run" else table(args.dirs)


if __name__ == "__main__":
    sys.exit(main())
