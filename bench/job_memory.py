"""Resident memory per job, in-process: the job service's code path (Job → driver.drive) against a SimPlant.

N jobs back to back, each like the soak's (dev_01, the default solver, one step from 3 kPa), run the way
the service runs them (``--thread per-job``: a new thread per job) or on one long-lived worker thread
(``--thread worker``) or on the main thread (``--thread main``). After each job: RSS (/proc/self/statm),
the Python heap (tracemalloc, ``--tracemalloc``), glibc's arena statistics (mallinfo2) and, with
``--trim``, RSS again after ``malloc_trim(0)``. ``--release`` ends each job the way the job service does
(``service.release_job``: the job's state dropped, a full collection); ``--gc`` only collects.
``--nodes``/``--camera`` make the rig coarse (cheap).

    nice -n 15 .venv/bin/python bench/job_memory.py --jobs 8 --thread per-job --nodes 300 --camera 128 160
    nice -n 15 .venv/bin/python bench/job_memory.py --jobs 8 --thread per-job --nodes 300 --camera 128 160 --release
    MALLOC_ARENA_MAX=2 nice -n 15 .venv/bin/python bench/job_memory.py --jobs 6 --nodes 300 --camera 128 160
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import json
import os
import queue
import sys
import tempfile
import threading
import time
import tracemalloc
from pathlib import Path

import msgspec

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from optimizer_service.cli import resolve_target  # noqa: E402
from optimizer_service.jobs import Job  # noqa: E402
from optimizer_service.runlog import JobSpec, RunFolder  # noqa: E402
from optimizer_service.service import release_job  # noqa: E402
from optimizer_service.sim_plant import SimPlant  # noqa: E402
from shared.config import load_rig  # noqa: E402
from shared.geometry import load_mesh  # noqa: E402

PAGE = os.sysconf("SC_PAGE_SIZE")
LIBC = ctypes.CDLL("libc.so.6")


class MallInfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                                  "fsmblks", "uordblks", "fordblks", "keepcost")]


LIBC.mallinfo2.restype = MallInfo2


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * PAGE / 1e6


def malloc_stats() -> dict:
    """glibc's view: bytes in the heaps (main + thread arenas), in use, free inside them, mmapped."""
    m = LIBC.mallinfo2()
    return {"heap_mb": m.arena / 1e6, "in_use_mb": m.uordblks / 1e6, "free_mb": m.fordblks / 1e6,
            "mmap_mb": m.hblkhd / 1e6}


def coarse(rig, nodes: int | None, camera: tuple[int, int] | None):
    sim = rig.simulation if nodes is None else msgspec.structs.replace(rig.simulation, nodes=nodes)
    virtual = rig.scanner.virtual
    if camera is not None:
        virtual = msgspec.structs.replace(virtual, width_px=camera[0], height_px=camera[1])
    return msgspec.structs.replace(rig, simulation=sim,
                                   scanner=msgspec.structs.replace(rig.scanner, virtual=virtual))


def one_job(rig, target, root: Path, i: int, solver: str, figures: bool, release: bool) -> str:
    """One job as the service runs it; ``release``: end it as the service does (``service.release_job``)."""
    spec = JobSpec(job_id=f"mem-{i}", target_name="dev_01", solver=solver, max_steps=1, initial_kpa=[3.0] * rig.k)
    run = RunFolder.create(root, spec, rig, target)
    plant = SimPlant(rig, seed=i)
    job = Job(rig, spec, target, run, plant, figures=figures)
    try:
        state = job.run().state
    finally:
        plant.close()
    if release:
        release_job(job)
    return state


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--jobs", type=int, default=12)
    ap.add_argument("--thread", choices=("per-job", "worker", "main"), default="per-job")
    ap.add_argument("--solver", default="model")
    ap.add_argument("--nodes", type=int, default=None, help="skin nodes (default: the rig's)")
    ap.add_argument("--camera", type=int, nargs=2, default=None, metavar=("W", "H"))
    ap.add_argument("--no-figures", action="store_true")
    ap.add_argument("--release", action="store_true",
                    help="end each job as the job service does (release its state, full collection)")
    ap.add_argument("--trim", action="store_true", help="malloc_trim(0) after each job (RSS before and after)")
    ap.add_argument("--gc", action="store_true", help="gc.collect() after each job")
    ap.add_argument("--tracemalloc", action="store_true")
    ap.add_argument("--out", type=Path, default=None, help="JSON of the per-job rows")
    args = ap.parse_args(argv)

    rig = coarse(load_rig(), args.nodes, tuple(args.camera) if args.camera else None)
    target = load_mesh(resolve_target("dev_01"))
    root = Path(tempfile.mkdtemp(prefix="jobmem-"))
    if args.tracemalloc:
        tracemalloc.start(1)
    rows = []
    snap0 = None
    work: queue.Queue = queue.Queue()
    results: list = []

    def worker():  # one long-lived thread runs every job
        while (item := work.get()) is not None:
            results.append(item())
            work.task_done()

    if args.thread == "worker":
        threading.Thread(target=worker, daemon=True, name="job-worker").start()
    print(f"pid {os.getpid()} MALLOC_ARENA_MAX={os.environ.get('MALLOC_ARENA_MAX', '')} thread={args.thread} "
          f"release={args.release} gc={args.gc} "
          f"nodes={rig.simulation.nodes} camera={rig.scanner.virtual.width_px}x{rig.scanner.virtual.height_px}",
          flush=True)
    base = rss_mb()
    for i in range(args.jobs):
        t0 = time.monotonic()
        fn = lambda i=i: one_job(rig, target, root, i, args.solver, not args.no_figures, args.release)  # noqa: E731
        if args.thread == "main":
            results.append(fn())
        elif args.thread == "per-job":
            t = threading.Thread(target=lambda: results.append(fn()), name=f"job-{i}", daemon=True)
            t.start()
            t.join()
        else:
            work.put(fn)
            work.join()
        if args.gc:
            gc.collect()
        row = {"job": i + 1, "state": results[-1], "wall_s": round(time.monotonic() - t0, 1),
               "rss_mb": round(rss_mb(), 1), "threads": threading.active_count(), **{
                   k: round(v, 1) for k, v in malloc_stats().items()}}
        if args.tracemalloc:
            cur, _peak = tracemalloc.get_traced_memory()
            row["py_heap_mb"] = round(cur / 1e6, 2)
            snap = tracemalloc.take_snapshot()
            if snap0 is not None and i == args.jobs - 1:
                top = snap.compare_to(snap0, "lineno")[:8]
                row["py_growth_top"] = [str(s) for s in top]
            if i == 1:
                snap0 = snap
        if args.trim:
            LIBC.malloc_trim(0)
            row["rss_after_trim_mb"] = round(rss_mb(), 1)
        rows.append(row)
        print(json.dumps({k: v for k, v in row.items() if k != "py_growth_top"}), flush=True)
    work.put(None)
    if rows and "py_growth_top" in rows[-1]:
        print("Python-level growth, job 2 → last:\n  " + "\n  ".join(rows[-1]["py_growth_top"]))
    first, last = rows[min(1, len(rows) - 1)], rows[-1]
    per_job = (last["rss_mb"] - first["rss_mb"]) / max(1, last["job"] - first["job"])
    print(f"RSS before the first job {base:.0f} MB; after job {first['job']} {first['rss_mb']:.0f} MB; "
          f"after job {last['job']} {last['rss_mb']:.0f} MB: {per_job:+.1f} MB per job after the second")
    if args.out:
        args.out.write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()}, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
