"""Scanner service benchmark: CloudFrame publish→receive latency and sustained rate between two processes
(against the same bytes sent raw with a plain Zenoh put), and processing time per frame.

    .venv/bin/python bench/scanner.py [--sizes 50000 200000 500000] [--out docs/BENCHMARKS.md]

Ours: a CloudFrame (float32 points + normals) encoded with msgspec, put with congestion control DROP,
decoded (with its validation) at the receiver. Baseline: the same array bytes behind an 8-byte send
stamp, put with plain Zenoh and viewed with ``np.frombuffer``. Latency: 30 frames at 4 Hz (no queueing),
send stamp → received and decoded. Rate: 40 frames back to back, frames received per second.
Processing: ``process_cloud`` with the sim rig's settings on a noisy core-mesh cloud of each size,
against one Open3D voxel downsampling of the same cloud (a step every pipeline pays) as baseline.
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

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from shared import messages as msg  # noqa: E402
from shared.config import load_rig  # noqa: E402
from shared.keys import Keys  # noqa: E402

OURS, RAW = Keys("bench").scanner_cloud, Keys("benchraw").scanner_cloud
LAT_N, LAT_HZ, RATE_N = 30, 4.0, 40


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
    for i in range(count):
        t_enc = time.perf_counter()
        if mode == "ours":
            frame = msg.CloudFrame(seq=i, stamp_ns=time.time_ns(), frame_id="mannequin", source="bench",
                                   points=msg.NDArray.from_numpy(points), normals=msg.NDArray.from_numpy(normals))
            payload = msg.encode(frame)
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
    for _ in range(reps):
        t = time.perf_counter()
        process_cloud(raw, rig.scanner)
        ours.append(time.perf_counter() - t)
        t = time.perf_counter()
        o3d.geometry.PointCloud(o3d.utility.Vector3dVector(raw)).voxel_down_sample(rig.scanner.voxel_m)
        base.append(time.perf_counter() - t)
    return float(np.median(ours)) * 1e3, float(np.median(base)) * 1e3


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
    args = p.parse_args(argv)
    if args.recv:
        return receiver(args.recv[0], args.recv[1], int(args.recv[2]))
    rows = []
    for n in args.sizes:
        r = {m: {ph: run_pair(n, m, ph) for ph in ("latency", "rate")} for m in ("ours", "raw")}
        proc_ms, base_ms = processing_times(n)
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
