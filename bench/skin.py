"""Benchmark of the skin model: solve times, robustness, calibration and coupling (Markdown table)."""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import numpy as np

from simulation.mannequin import BODIES_DIR, PatchSpec, build_mannequin
from simulation.skin import (
    SkinModel,
    SkinParams,
    SkinSolveError,
    off_diagonal_share,
    region_displacement_m,
    region_jacobian,
    target_beyond_skin,
)


def numpy_baseline_s(reps: int = 15) -> float:
    """Median time of a fixed numpy workload, to turn times into machine-independent ratios."""
    rng = np.random.default_rng(0)
    a = rng.normal(size=(300, 300))
    v = rng.normal(size=200_000)
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        np.linalg.solve(a @ a.T + 300 * np.eye(300), a[:, 0])
        np.sort(v)
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def robustness(model: SkinModel, limits_kpa: np.ndarray, n: int, seed: int, step_kpa: float) -> dict:
    """Solve n random pressure vectors from rest, then n warm re-solves after changes of +-step_kpa."""
    rng = np.random.default_rng(seed)
    k = len(limits_kpa)
    out = {}
    t_rest, it_rest, fail_rest = [], [], 0
    for p in rng.uniform(0, limits_kpa, size=(n, k)):
        t = time.perf_counter()
        try:
            it_rest.append(model.solve(p, warm=False).iterations)
        except SkinSolveError:
            fail_rest += 1
        t_rest.append(time.perf_counter() - t)
    model.solve(rng.uniform(0, limits_kpa), warm=False)
    p = rng.uniform(0, limits_kpa)
    t_warm, it_warm, fail_warm = [], [], 0
    for _ in range(n):
        p = np.clip(p + rng.uniform(-step_kpa, step_kpa, size=k), 0, limits_kpa)
        t = time.perf_counter()
        try:
            it_warm.append(model.solve(p, warm=True).iterations)
        except SkinSolveError:
            fail_warm += 1
            model.reset()
        t_warm.append(time.perf_counter() - t)
    for name, ts, its, fails in (("rest", t_rest, it_rest, fail_rest), ("warm", t_warm, it_warm, fail_warm)):
        out[name] = dict(
            median_s=float(np.median(ts)),
            p90_s=float(np.percentile(ts, 90)),
            iters_mean=float(np.mean(its)) if its else float("nan"),
            iters_max=int(max(its)) if its else -1,
            failures=fails,
            n=n,
        )
    return out


def render(model: SkinModel, vectors: list[np.ndarray], path: Path) -> None:
    """Front views of the skin at a few pressure vectors, colour = displacement in mm."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.tri import Triangulation

    names = model.mannequin.chamber_names
    fig, axes = plt.subplots(1, len(vectors), figsize=(4.2 * len(vectors), 5.2), constrained_layout=True)
    states = [model.solve(p, warm=False) for p in vectors]
    vmax = max(s.max_displacement_m for s in states) * 1e3
    for ax, p, st in zip(np.atleast_1d(axes), vectors, states):
        xy = model.rest_nodes_m[:, :2]
        tri = Triangulation(xy[:, 0] * 100, xy[:, 1] * 100, model.triangles)
        im = ax.tripcolor(tri, st.displacement_m * 1e3, shading="gouraud", cmap="viridis", vmin=0, vmax=vmax)
        ax.triplot(tri, color="k", lw=0.1, alpha=0.3)
        for ch in model.mannequin.chambers:
            poly = model.mannequin.domain.to_xy(np.asarray(ch.polygon_uv + ch.polygon_uv[:1])) * 100
            ax.plot(poly[:, 0], poly[:, 1], "w--", lw=0.8)
        ax.set_aspect("equal")
        ax.set_xlabel("x [cm] (body left →)")
        ax.set_title("\n".join(f"{n} {v:.0f} kPa" for n, v in zip(names, p)) + f"\npeak {st.max_displacement_m * 1e3:.0f} mm", fontsize=8)
    np.atleast_1d(axes)[0].set_ylabel("y [cm] (up)")
    fig.colorbar(im, ax=axes, label="displacement [mm]", shrink=0.8)
    fig.savefig(path, dpi=110)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--nodes", type=int, nargs="+", default=[1000, 1500, 3000])
    ap.add_argument("--default-nodes", type=int, default=1500)
    ap.add_argument("--samples", type=int, default=200, help="random pressure vectors at the default resolution")
    ap.add_argument("--other-samples", type=int, default=60, help="random pressure vectors at the other resolutions")
    ap.add_argument("--max-kpa", type=float, default=10.0, help="chamber limit used for every chamber")
    ap.add_argument("--warm-step-kpa", type=float, default=3.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--plot", type=Path, default=None, help="write the inflated-skin picture here")
    args = ap.parse_args(argv)

    base_s = numpy_baseline_s()
    cpu = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")), platform.processor())
    import os

    print(f"machine: nproc={os.cpu_count()}, CPU {cpu}; numpy baseline {base_s * 1e3:.1f} ms\n")
    print("| nodes | samples | from rest median / p90 s | warm median / p90 s | rest / warm iters (mean, max) | failures rest / warm | rest/baseline | warm/baseline | projected / steepest steps, load-stepped solves |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    models = {}
    for n in args.nodes:
        m = build_mannequin(patch=PatchSpec(n_nodes=n))
        model = SkinModel(m, SkinParams())
        models[n] = model
        k = m.n_chambers
        limits = np.full(k, args.max_kpa)
        samples = args.samples if n == args.default_nodes else args.other_samples
        r = robustness(model, limits, samples, args.seed, args.warm_step_kpa)
        a, w = r["rest"], r["warm"]
        print(
            f"| {len(m.rest_nodes_m)} | {samples} | {a['median_s']:.3f} / {a['p90_s']:.3f} | {w['median_s']:.3f} / {w['p90_s']:.3f} "
            f"| {a['iters_mean']:.1f}, {a['iters_max']} / {w['iters_mean']:.1f}, {w['iters_max']} | {a['failures']} / {w['failures']} "
            f"| {a['median_s'] / base_s:.0f}x | {w['median_s'] / base_s:.0f}x "
            f"| {model.stats['projected_steps']} / {model.stats['steepest_steps']}, {model.stats['load_stepped_solves']} |",
            flush=True,
        )

    model = models.get(args.default_nodes) or SkinModel(build_mannequin(patch=PatchSpec(n_nodes=args.default_nodes)))
    names = model.mannequin.chamber_names
    k = len(names)
    print("\n| chamber | limit kPa | peak at limit mm | peak at half mm | half / full | region disp at limit mm |")
    print("| --- | --- | --- | --- | --- | --- |")
    for c in range(k):
        full, half = np.zeros(k), np.zeros(k)
        full[c], half[c] = args.max_kpa, args.max_kpa / 2
        sf = model.solve(full, warm=False)
        sh = model.solve(half, warm=False)
        rd = region_displacement_m(model, sf)[c]
        print(f"| {names[c]} | {args.max_kpa:.1f} | {sf.max_displacement_m * 1e3:.1f} | {sh.max_displacement_m * 1e3:.1f} "
              f"| {sh.max_displacement_m / sf.max_displacement_m:.2f} | {rd * 1e3:.1f} |")
    all_full = model.solve(np.full(k, args.max_kpa), warm=False)
    print(f"\nall chambers at the limit: peak {all_full.max_displacement_m * 1e3:.1f} mm")

    print("\n| operating point kPa | off-diagonal share of d(region disp)/d(pressure) | Jacobian mm/kPa (rows: region, cols: chamber) |")
    print("| --- | --- | --- |")
    for level in (0.4, 0.6, 0.8):
        p0 = np.full(k, level * args.max_kpa)
        jac = region_jacobian(model, p0)
        rows = "; ".join(" ".join(f"{v * 1e3:.2f}" for v in row) for row in jac)
        print(f"| {p0[0]:.0f} each | {off_diagonal_share(jac):.2f} | {rows} |")

    print("\n| target body | share of target RoI beyond the fully inflated skin | beyond the core at rest | off the core silhouette | p95 / max beyond mm |")
    print("| --- | --- | --- | --- | --- |")
    rest = model.solve(np.zeros(k), warm=False)
    full = model.solve(np.full(k, args.max_kpa), warm=False)
    for f in sorted(BODIES_DIR.glob("dev_0*_roi.ply")):
        r = target_beyond_skin(model, full, f)
        r0 = target_beyond_skin(model, rest, f)
        print(f"| {r.body.removesuffix('_roi')} | {r.share_beyond:.2f} | {r0.share_beyond:.2f} | {r.share_off_core:.2f} | {r.p95_beyond_mm:.0f} / {r.max_beyond_mm:.0f} |")

    if args.plot:
        vecs = [np.zeros(k), np.array([10.0, 0, 0, 0])[:k], np.array([0, 10.0, 10.0, 0])[:k], np.array([4.0, 6.0, 6.0, 10.0])[:k], np.full(k, 10.0)]
        render(model, vecs, args.plot)
        print(f"\npicture: {args.plot}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
