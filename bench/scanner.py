"""Scanner service benchmark: CloudFrame publish→receive latency and sustained rate between two processes
(against the same bytes sent raw with a plain Zenoh put), and processing time per frame.

    .venv/bin/python bench/scanner.py [--sizes 50000 200000 500000] [--out docs/BENCHMARKS.md]

Ours: a CloudFrame (float32 points + normals) encoded with msgspec, put with congestion control DROP,
decoded (with its validation) at the receiver. Baseline: the same array bytes behind an 8-byte send
stamp, put with plain Zenoh and viewed with ``np.frombuffer``. Latency: 30 frames at 4 Hz (no queueing),
send stamp → received and decoded. Rate: 40 frames back to back, frames received per second.
Processing: ``process_cloud`` with the sim rig's settings on a noisy core-mesh cloud of each size,
against one Open3D voxel downsampling of the same cloud (a step every pipeline pays) as baseline.
``--stages``: per-stage wall and CPU time on a frame of the virtual scanner
(the sim rig's camera on the core), its ray-cast, the fusion of 3 frames a capture does, the live view's
path and the library alternatives tried. ``--accuracy``: processed scans of a sphere (1 % flying
pixels) against the sphere.

``--load``: a scanner service with the virtual source (surfaces from tests/scanner/surface_pub.py,
a router between them), captures of 3 fused frames back to back, then with two spinning processes
(``python3 -c 'while 1: pass'``, killed afterwards), then again without: capture latency, captures per
second, the frames per second the scanner acquired and the scanner process's CPU seconds. ``--gap S``
pauses between captures (a job's actuation settling in between). ``--code DIR`` runs the scanner from
another checkout (e.g. the code before a change) for a same-run comparison.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgspec
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from shared import messages as msg  # noqa: E402
from shared.config import load_rig  # noqa: E402
from shared.keys import Keys  # noqa: E402

OURS, RAW = Keys("bench").scanner_cloud, Keys("benchraw").scanner_cloud
LAT_N, LAT_HZ, RATE_N = 30, 4.0, 40
SPHERE_FLYING = 0.01  # --accuracy: share of flying pixels, ten times the sim rig's
SPHERE_RESOLUTION = 200  # --accuracy: facets of the sphere mesh (chord error ~12 um at 0.1 m)


def _conf(listen=None, connect=None):
    from shared.session import make_zenoh_config

    return make_zenoh_config(mode="peer", listen=listen or [], connect=connect or [])


def receiver(endpoint: str, mode: str, expect: int) -> int:
    """Child: count frames of one mode, print latencies and timings as JSON."""
    import zenoh

    s = zenoh.open(_conf(listen=[endpoint]))
    sub = s.declare_subscriber(OURS if mode == "ours" else RAW, zenoh.handlers.FifoChannel(256))
    print("ready", flush=True)
    lat_ms, t_recv, decode_ms = [], [], []
    done = threading.Event()

    def loop():
        while not done.is_set():
            sample = sub.try_recv()
            if sample is None:
                time.sleep(0.0005)
                continue
            t_dec = time.perf_counter()
            data = sample.payload.to_bytes()
            if mode == "ours":
                f = msg.decode(data, msg.CloudFrame)
                _ = f.points_np(), f.normals_np()
                stamp = f.stamp_ns
            else:
                stamp = int.from_bytes(data[:8], "little")
                _ = np.frombuffer(data, dtype=np.float32, offset=8)
            now = time.time_ns()
            decode_ms.append((time.perf_counter() - t_dec) * 1e3)
            lat_ms.append((now - stamp) / 1e6)
            t_recv.append(time.monotonic())
            if len(lat_ms) >= expect:
                done.set()

    th = threading.Thread(target=loop, daemon=True)
    th.start()
    last = -1
    while not done.wait(3.0):  # quit 3 s after the last frame when some were dropped
        if len(lat_ms) == last:
            break
        last = len(lat_ms)
    done.set()
    th.join(2)
    print(json.dumps({"lat_ms": lat_ms, "t": t_recv, "decode_ms": decode_ms}), flush=True)
    sub.undeclare()
    s.close()
    return 0


def cloud_of(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3)).astype(np.float32) * 0.1
    nrm = p / np.linalg.norm(p, axis=1, keepdims=True)
    return p, nrm.astype(np.float32)


def run_pair(n: int, mode: str, phase: str) -> dict:
    """One receiver process; this process sends LAT_N frames at LAT_HZ or RATE_N back to back."""
    import zenoh

    from tests.support import free_tcp_port

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    count = LAT_N if phase == "latency" else RATE_N
    child = subprocess.Popen([sys.executable, __file__, "--recv", endpoint, mode, str(count)], cwd=ROOT,
                             stdout=subprocess.PIPE, text=True)
    assert child.stdout.readline().strip() == "ready"
    s = zenoh.open(_conf(connect=[endpoint]))
    pub = s.declare_publisher(OURS if mode == "ours" else RAW, congestion_control=zenoh.CongestionControl.DROP)
    deadline = time.monotonic() + 10
    while not pub.matching_status.matching and time.monotonic() < deadline:
        time.sleep(0.01)
    points, normals = cloud_of(n)
    raw_body = points.tobytes() + normals.tobytes()
    t0 = time.monotonic()
    encode_ms = []
    encoder = msg.BufferedEncoder()  # as the scanner service's live stream encodes
    for i in range(count):
        t_enc = time.perf_counter()
        if mode == "ours":
            frame = msg.CloudFrame(seq=i, stamp_ns=time.time_ns(), frame_id="mannequin", source="bench",
                                   points=msg.NDArray.from_numpy(points), normals=msg.NDArray.from_numpy(normals))
            payload = encoder.encode(frame)
        else:
            payload = time.time_ns().to_bytes(8, "little") + raw_body
        encode_ms.append((time.perf_counter() - t_enc) * 1e3)
        pub.put(payload)
        if phase == "latency":
            time.sleep(max(0.0, t0 + (i + 1) / LAT_HZ - time.monotonic()))
    out = json.loads(child.stdout.readline())
    child.wait(20)
    pub.undeclare()
    s.close()
    lat, t = np.array(out["lat_ms"]), np.array(out["t"])
    res = {"received": len(lat), "sent": count, "encode_ms": float(np.median(encode_ms)),
           "decode_ms": float(np.median(out["decode_ms"])) if out["decode_ms"] else float("nan")}
    if phase == "latency" and len(lat):
        res.update(p50_ms=float(np.percentile(lat, 50)), p99_ms=float(np.percentile(lat, 99)))
    elif len(t) > 1:
        res.update(fps=float((len(t) - 1) / (t[-1] - t[0])))
    return res


def processing_times(n: int, reps: int = 3) -> tuple[float, float]:
    """(process_cloud ms, baseline voxel downsampling ms), medians, on a noisy core-mesh cloud of n points."""
    import open3d as o3d

    from scanner_service.processing import process_cloud
    from shared.geometry import bodies_dir, invert_transform, load_mesh, transform_points

    rig = load_rig()
    mesh = load_mesh(bodies_dir() / "mannequin_base_roi.ply").to_open3d()
    pts = np.asarray(mesh.sample_points_uniformly(n).points)
    rng = np.random.default_rng(1)
    pts = pts + rng.normal(0, 0.0002, pts.shape)
    raw = transform_points(invert_transform(rig.scanner.extrinsic_np()), pts)
    ours, base = [], []
    process_cloud(raw, rig.scanner)  # warm
    for _ in range(reps):
        t = time.perf_counter()
        process_cloud(raw, rig.scanner)
        ours.append(time.perf_counter() - t)
        t = time.perf_counter()
        o3d.geometry.PointCloud(o3d.utility.Vector3dVector(raw)).voxel_down_sample(rig.scanner.voxel_m)
        base.append(time.perf_counter() - t)
    return float(np.median(ours)) * 1e3, float(np.median(base)) * 1e3


class _Clock:
    """Wall and CPU (this process, all threads) milliseconds since the last ``lap``."""

    def __init__(self):
        self.t = (time.perf_counter(), time.process_time())

    def lap(self) -> tuple[float, float]:
        now = (time.perf_counter(), time.process_time())
        out = ((now[0] - self.t[0]) * 1e3, (now[1] - self.t[1]) * 1e3)
        self.t = now
        return out


def stage_times(reps: int = 5) -> dict[str, tuple[float, float]]:
    """Median (wall ms, CPU ms) per stage on frames of the virtual scanner looking at the core mesh, with
    the library alternatives measured for the two neighbour searches and the voxel step."""
    import open3d as o3d
    from scipy.spatial import cKDTree

    from scanner_service.processing import (crop_mask, downsample_to_budget, estimate_normals, fuse_frames,
                                            process_cloud, remove_statistical_outliers, view_cloud)
    from scanner_service.service import FUSE_CELL_M, LIVE_MAX_POINTS, LIVE_VOXEL_M
    from shared.geometry import bodies_dir, load_mesh
    from shared.transforms import transform_points
    from simulation.virtual_scanner import VirtualScanner

    cfg = load_rig().scanner
    plant_cfg = msgspec.structs.replace(cfg, normals_radius_m=0.0)  # SimPlant's: no normals
    mesh = load_mesh(bodies_dir() / "mannequin_base_roi.ply")
    scanner = VirtualScanner(cfg)
    scanner.scan_mesh(mesh)  # builds the scene
    eye = cfg.extrinsic_np()[:3, 3]
    rows: dict[str, list] = {}
    counts = []

    def add(name, value):
        rows.setdefault(name, []).append(value)

    def tensor(p):
        return o3d.t.geometry.PointCloud(o3d.core.Tensor(np.ascontiguousarray(p)))

    for i in range(reps):
        c = _Clock()
        raw = scanner.scan_mesh(mesh, frame=i)
        add("virtual scanner frame (ray-cast + noise)", c.lap())
        frames = [raw, scanner.scan_mesh(mesh, frame=reps + 2 * i), scanner.scan_mesh(mesh, frame=reps + 2 * i + 1)]
        c.lap()
        fused = fuse_frames(frames, FUSE_CELL_M, "median")
        add("fuse 3 frames (a capture)", c.lap())
        process_cloud(fused, cfg, seed=i)
        add("process_cloud of the fused cloud (a capture)", c.lap())
        process_cloud(fused, plant_cfg, seed=i)
        add("process_cloud of the fused cloud without normals (a capture asked without)", c.lap())
        o3d.geometry.PointCloud(o3d.utility.Vector3dVector(raw)).voxel_down_sample(cfg.voxel_m)
        add("baseline: voxel downsampling of the raw frame", c.lap())
        process_cloud(raw, cfg, seed=i)
        add("process_cloud of a raw frame", c.lap())
        process_cloud(raw, plant_cfg, seed=i)
        add("process_cloud without normals (SimPlant's scan)", c.lap())
        view_cloud(raw, cfg, voxel_m=LIVE_VOXEL_M, max_points=LIVE_MAX_POINTS, seed=i)
        add(f"view_cloud (the live view, {LIVE_VOXEL_M * 1e3:g} mm voxels)", c.lap())
        pts = transform_points(cfg.extrinsic_np(), raw)
        pts = pts[crop_mask(pts, cfg.crop_min_m, cfg.crop_max_m)]
        add("  extrinsic + crop", c.lap())
        cropped = pts
        pts = pts[remove_statistical_outliers(pts, cfg.outlier_neighbors, cfg.outlier_std_ratio)]
        add("  process_cloud: outlier removal (Open3D, every cropped point)", c.lap())
        inliers = pts
        pts, _ = downsample_to_budget(pts, cfg.voxel_m, cfg.max_points, i)
        add("  process_cloud: voxel budget", c.lap())
        estimate_normals(pts, cfg.normals_radius_m, eye)
        add("  process_cloud: normals (Open3D, budgeted points)", c.lap())
        budgeted = pts
        view, _ = downsample_to_budget(cropped, LIVE_VOXEL_M, LIVE_MAX_POINTS, i)
        add("  view_cloud: voxels", c.lap())
        view = view[remove_statistical_outliers(view, cfg.outlier_neighbors, cfg.outlier_std_ratio)]
        add("  view_cloud: outlier removal (the view's points)", c.lap())
        estimate_normals(view, cfg.normals_radius_m, eye)
        add("  view_cloud: normals", c.lap())
        tensor(cropped).remove_statistical_outliers(cfg.outlier_neighbors, cfg.outlier_std_ratio)
        add("  tried: outlier removal, Open3D tensor API", c.lap())
        d, _ = cKDTree(cropped).query(cropped, k=cfg.outlier_neighbors, workers=2)
        mean_d = d.mean(axis=1)
        _ = mean_d < mean_d.mean() + cfg.outlier_std_ratio * mean_d.std(ddof=1)
        add("  tried: outlier removal, scipy cKDTree (workers=2)", c.lap())
        tensor(inliers).voxel_down_sample(cfg.voxel_m)
        add("  tried: voxel, Open3D tensor API", c.lap())
        tensor(budgeted).estimate_normals(max_nn=16, radius=cfg.normals_radius_m)
        add("  tried: normals, Open3D tensor API", c.lap())
        counts.append((len(raw), len(cropped), len(budgeted), len(view)))
    print("points (medians): raw {}, cropped {}, budgeted {}, view {}".format(*np.median(counts, axis=0).astype(int)))
    return {k: tuple(np.median(np.array(v), axis=0)) for k, v in rows.items()}


def sphere_accuracy(frames: int = 3, radius_m: float = 0.1) -> list[dict]:
    """Processed scans of a sphere (the sim rig's camera, 1 % flying pixels) against the sphere itself:
    distance of the points to it, normal angle to the radius, points more than 1 mm off."""
    import open3d as o3d

    from scanner_service.processing import fuse_frames, process_cloud, view_cloud
    from scanner_service.service import FUSE_CELL_M, LIVE_MAX_POINTS, LIVE_VOXEL_M
    from simulation.virtual_scanner import VirtualScanner

    rig = load_rig().scanner
    cfg = msgspec.structs.replace(rig, virtual=msgspec.structs.replace(rig.virtual, outliers=SPHERE_FLYING))
    centre = np.array([0.0, 0.06, 0.15])  # mannequin frame, inside the crop box, 0.75 m below the scanner
    sphere = o3d.geometry.TriangleMesh.create_sphere(radius_m, resolution=SPHERE_RESOLUTION).translate(centre)
    v, t = np.asarray(sphere.vertices), np.asarray(sphere.triangles)
    scanner = VirtualScanner(cfg)
    view = f"view_cloud, raw frame ({LIVE_VOXEL_M * 1e3:g} mm voxels: the live view)"
    before = f"process_cloud, raw frame, budget {LIVE_MAX_POINTS:,} (the live view before)"
    runs = {"process_cloud, raw frame": [], "process_cloud, 3-frame median capture": [], before: [], view: []}
    for f in range(frames):
        raw = scanner.scan(v, t, frame=f)
        fused = fuse_frames([raw] + [scanner.scan(v, t, frame=frames + 2 * f + k) for k in range(2)], FUSE_CELL_M)
        runs["process_cloud, raw frame"].append(process_cloud(raw, cfg, seed=f))
        runs["process_cloud, 3-frame median capture"].append(process_cloud(fused, cfg, seed=f))
        runs[before].append(process_cloud(raw, cfg, seed=f, max_points=LIVE_MAX_POINTS))
        runs[view].append(view_cloud(raw, cfg, voxel_m=LIVE_VOXEL_M, max_points=LIVE_MAX_POINTS, seed=f))
    out = []
    for name, clouds in runs.items():
        p = np.vstack([c.points for c in clouds])
        n = np.vstack([c.normals for c in clouds])
        r = p - centre
        dist = np.abs(np.linalg.norm(r, axis=1) - radius_m)
        cos = np.einsum("ij,ij->i", n, r / np.linalg.norm(r, axis=1, keepdims=True))
        angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
        out.append({"run": name, "points": len(p) // frames, "median_um": float(np.median(dist)) * 1e6,
                    "normal_p50_deg": float(np.median(angle)), "normal_p90_deg": float(np.percentile(angle, 90)),
                    "off_1mm_pct": float((dist > 0.001).mean()) * 100})
    return out


def _spinners(n: int) -> list[subprocess.Popen]:
    return [subprocess.Popen(["python3", "-c", "while 1: pass"]) for _ in range(n)]


def _cpu_s(pid: int) -> float:
    """CPU seconds (user + system) a process has used so far."""
    import os

    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def capture_load(code: Path, captures: int = 8, n_frames: int = 3, gap_s: float = 0.0) -> list[dict]:
    """Phases idle / two spinners / idle again against one scanner service with the virtual source;
    ``gap_s`` between captures (a job's actuation settling in between)."""
    import os
    import tempfile

    import zenoh

    from scanner_service import client
    from tests.scanner.helpers import write_rig
    from tests.support import PYTHON, Proc, free_tcp_port, mannequin

    tmp = Path(tempfile.mkdtemp(prefix="bench-scanner-"))
    rig_name = "benchscan"
    rig_path = write_rig(tmp / "rig.toml", rig_name)  # the default scanner: 10 Hz, 320 x 400 px
    env = dict(os.environ, PYTHONPATH=str(code))
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    procs = [Proc(mannequin("router", "--listen", endpoint), "router", tmp, env=env, cwd=code)]
    procs[0].wait_for(r"mannequin router: ready", 30)
    procs.append(Proc([PYTHON, "-m", "tests.scanner.surface_pub", endpoint, "--rig", rig_name], "surface_pub", tmp,
                      env=env, cwd=code))
    procs[-1].wait_for("surface-pub ready", 30)
    procs.append(Proc(mannequin("scanner", "--rig", str(rig_path), "--connect", endpoint), "scanner", tmp,
                      env=env, cwd=code))
    procs[-1].wait_for(r"mannequin scanner: ready", 60)
    keys = Keys(rig_name)
    session = zenoh.open(_conf(connect=[endpoint]))
    out = []
    try:
        client.capture(session, keys, n_frames=n_frames, timeout_s=30.0, requester="optimizer")  # warm
        for phase, spin in (("idle", 0), ("two spinners", 2), ("idle again", 0)):
            spinners = _spinners(spin)
            try:
                time.sleep(2.0)  # let the spinners take their share
                st0, t0, cpu0 = client.status(session, keys).info, time.monotonic(), _cpu_s(procs[-1].popen.pid)
                lat, failed = [], 0
                for i in range(captures):
                    if i and gap_s:
                        time.sleep(gap_s)
                    t = time.monotonic()
                    reply = client.capture(session, keys, n_frames=n_frames, timeout_s=30.0, requester="optimizer")
                    if reply.ok:
                        lat.append(time.monotonic() - t)
                    else:
                        failed += 1
                st1, t1, cpu1 = client.status(session, keys).info, time.monotonic(), _cpu_s(procs[-1].popen.pid)
                load = os.getloadavg()[0]
            finally:
                for sp in spinners:
                    sp.kill()
                    sp.wait()
            out.append({"phase": phase, "captures": len(lat), "failed": failed,
                        "p50_s": float(np.median(lat)) if lat else float("nan"),
                        "max_s": float(np.max(lat)) if lat else float("nan"),
                        "captures_per_s": len(lat) / (t1 - t0),
                        "frames_per_s": (st1["frames"] - st0["frames"]) / (t1 - t0), "load": load,
                        "scanner_cpu_s": cpu1 - cpu0, "frames": st1["frames"] - st0["frames"]})
            print(json.dumps(out[-1]), flush=True)
    finally:
        session.close()
        for p in reversed(procs):
            p.stop()
    return out


def machine() -> str:
    cpu = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                if line.startswith("model name")), platform.processor())
    import os

    return f"nproc {os.cpu_count()}, {cpu}, load average {os.getloadavg()[0]:.2f} at start"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="bench/scanner.py", description=__doc__.splitlines()[0])
    p.add_argument("--recv", nargs=3, metavar=("ENDPOINT", "MODE", "COUNT"), help=argparse.SUPPRESS)
    p.add_argument("--sizes", type=int, nargs="+", default=[50_000, 200_000, 500_000])
    p.add_argument("--out", help="append the results to this Markdown file")
    p.add_argument("--stages", action="store_true", help="per-stage times on virtual scanner frames, then exit")
    p.add_argument("--accuracy", action="store_true", help="processed scans of a sphere against the sphere, then exit")
    p.add_argument("--load", action="store_true", help="captures with and without two spinning processes, then exit")
    p.add_argument("--code", type=Path, default=ROOT, help="--load: the checkout the scanner service runs from")
    p.add_argument("--gap", type=float, default=0.0, metavar="S", help="--load: seconds between captures")
    p.add_argument("--captures", type=int, default=8, help="--load: captures per phase")
    p.add_argument("--transport-only", action="store_true", help="leave out the processing columns")
    args = p.parse_args(argv)
    if args.recv:
        return receiver(args.recv[0], args.recv[1], int(args.recv[2]))
    if args.stages:
        print(f"Machine: {machine()}")
        times = stage_times()
        base = times["baseline: voxel downsampling of the raw frame"][1]
        print("| stage | wall ms | CPU ms | CPU / baseline |\n| --- | --- | --- | --- |")
        for name, (wall, cpu) in times.items():
            print(f"| {name} | {wall:.1f} | {cpu:.1f} | {cpu / base:.1f}x |")
        return 0
    if args.accuracy:
        print(f"Machine: {machine()}")
        print("| run | points | median distance um | normal error p50 / p90 deg | points > 1 mm off |")
        print("| --- | --- | --- | --- | --- |")
        for r in sphere_accuracy():
            print(f"| {r['run']} | {r['points']:,} | {r['median_um']:.0f} | {r['normal_p50_deg']:.2f} / "
                  f"{r['normal_p90_deg']:.2f} | {r['off_1mm_pct']:.3f} % |")
        return 0
    if args.load:
        print(f"Machine: {machine()}; scanner code: {args.code}")
        rows = capture_load(args.code.resolve(), args.captures, gap_s=args.gap)
        print("| phase | load avg | captures ok / failed | latency p50 / max s | captures/s | frames/s acquired "
              "| scanner CPU s | frames |")
        print("| --- | --- | --- | --- | --- | --- | --- | --- |")
        for r in rows:
            print(f"| {r['phase']} | {r['load']:.1f} | {r['captures']} / {r['failed']} | {r['p50_s']:.2f} / "
                  f"{r['max_s']:.2f} | {r['captures_per_s']:.2f} | {r['frames_per_s']:.1f} | "
                  f"{r['scanner_cpu_s']:.1f} | {r['frames']} |")
        return 0
    rows = []
    for n in args.sizes:
        r = {m: {ph: run_pair(n, m, ph) for ph in ("latency", "rate")} for m in ("ours", "raw")}
        proc_ms, base_ms = (float("nan"),) * 2 if args.transport_only else processing_times(n)
        rows.append((n, r, proc_ms, base_ms))
        print(n, json.dumps(r), f"processing {proc_ms:.1f} ms, voxel baseline {base_ms:.1f} ms", flush=True)
    lines = ["", "## Scanner service (bench/scanner.py)", "",
             f"Command: `{' '.join(['.venv/bin/python', 'bench/scanner.py'] + (argv if argv is not None else sys.argv[1:]))}`  ",
             f"Machine: {machine()}; the 2 cores were shared with other engineers' work during the run, so "
             "read the ratios, not the absolute times.  ",
             "Transport: two processes, peer to peer on 127.0.0.1; CloudFrame = float32 points + normals "
             "(24 B/point), msgspec-encoded, decoded and validated at the receiver; baseline = the same bytes "
             "put raw with plain Zenoh. Latency: 30 frames at 4 Hz; rate: 40 frames back to back (DROP).", "",
             "| points | MB | ours p50 / p99 ms | raw p50 / p99 ms | p50 ratio | encode ms ours / raw "
             "| receive+decode ms ours / raw | ours fps | raw fps | fps ratio | received ours / raw "
             "| processing ms | voxel baseline ms | processing / baseline |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for n, r, proc_ms, base_ms in rows:
        o, w = r["ours"], r["raw"]
        lines.append(
            f"| {n:,} | {n * 24 / 1e6:.1f} | {o['latency'].get('p50_ms', float('nan')):.1f} / "
            f"{o['latency'].get('p99_ms', float('nan')):.1f} | {w['latency'].get('p50_ms', float('nan')):.1f} / "
            f"{w['latency'].get('p99_ms', float('nan')):.1f} | "
            f"{o['latency'].get('p50_ms', np.nan) / w['latency'].get('p50_ms', np.nan):.2f}x | "
            f"{o['latency']['encode_ms']:.1f} / {w['latency']['encode_ms']:.1f} | "
            f"{o['latency']['decode_ms']:.1f} / {w['latency']['decode_ms']:.1f} | "
            f"{o['rate'].get('fps', float('nan')):.1f} | {w['rate'].get('fps', float('nan')):.1f} | "
            f"{o['rate'].get('fps', np.nan) / w['rate'].get('fps', np.nan):.2f} | "
            f"{o['rate']['received']}/{o['rate']['sent']} / {w['rate']['received']}/{w['rate']['sent']} | "
            f"{proc_ms:.0f} | {base_ms:.0f} | {proc_ms / base_ms:.1f}x |")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        out = Path(args.out)
        if not out.exists():
            out.write_text("# Benchmarks\n")
        with out.open("a") as fh:
            fh.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
