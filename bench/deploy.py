"""Deploy tooling costs: recorder throughput against a bare subscriber, monitor model cost, launcher start/stop.

    .venv/bin/python bench/deploy.py [--states 20000] [--clouds 200] [--repeat 3]

Every figure comes with a same-run baseline, so the ratios mean something on a shared machine:
- recorder: `mannequin record --count N` vs a bare Zenoh subscriber process that only counts N messages,
  both timed from the first put to the process's exit (BLOCK congestion: nothing is dropped);
- monitor: MonitorModel.feed per message vs msgspec decode alone; render (text) per frame;
- launcher: Stack start → ready → stop of 4 stand-in services vs one bare `python -c "import zenoh"`.
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zenoh

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from deploy.launcher import ServiceSpec, Stack  # noqa: E402
from deploy.monitor import MonitorModel, render_text  # noqa: E402
from shared import messages as m  # noqa: E402
from shared.config import load_rig  # noqa: E402
from shared.keys import Keys  # noqa: E402
from shared.session import make_zenoh_config, open_session, router_config  # noqa: E402

KEYS = Keys("sim")
PY = sys.executable

COUNTER = """
import sys, threading, zenoh
n, ep = int(sys.argv[1]), sys.argv[2]
c = zenoh.Config(); c.insert_json5("mode", '"client"'); c.insert_json5("connect/endpoints", f'["{ep}"]')
c.insert_json5("scouting/multicast/enabled", "false")
done = threading.Event(); count = [0]
def cb(s):
    count[0] += 1
    if count[0] >= n: done.set()
with zenoh.open(c) as s:
    sub = s.declare_subscriber(sys.argv[3], cb)
    print("mannequin counter: ready", flush=True)
    done.wait(float(sys.argv[4]))
    sub.undeclare()
print(f"received {count[0]}", flush=True)
"""


def machine() -> str:
    model = next((line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name")),
                 platform.processor())
    return f"nproc {os.cpu_count()}, {model}"


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def payloads(n_states: int, n_clouds: int) -> list[tuple[str, bytes]]:
    rng = np.random.default_rng(0)
    out = []
    for i in range(n_states):
        st = m.BridgeState(seq=i, stamp_ns=i, mono_ns=i, mode="active", measured_kpa=rng.uniform(0, 10, 4).tolist(),
                           setpoint_kpa=[5.0] * 4, duty=[0.1] * 4)
        out.append((KEYS.bridge_state, m.encode(st)))
    pts = rng.normal(size=(30_000, 3)).astype(np.float32)  # what the virtual scanner sends after downsampling
    for i in range(n_clouds):
        cf = m.CloudFrame(seq=i, stamp_ns=i, frame_id="mannequin", source="bench", points=m.NDArray.from_numpy(pts))
        out.append((KEYS.scanner_cloud, m.encode(cf)))
    return out


def time_consumer(argv: list[str], msgs, endpoint: str) -> tuple[float, int]:
    """Seconds from the first put until the consumer process has exited, and how many it received."""
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    for line in proc.stdout:
        if ": ready" in line:
            break
    conf = make_zenoh_config(mode="client", connect=[endpoint], listen=[])
    with open_session(conf) as s:
        pubs = {k: s.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK) for k in {k for k, _ in msgs}}
        deadline = time.monotonic() + 20
        while not all(p.matching_status for p in pubs.values()):
            if time.monotonic() > deadline:
                raise SystemExit("consumer never subscribed")
            time.sleep(0.01)
        t0 = time.perf_counter()
        for key, payload in msgs:
            pubs[key].put(payload)
        rest = proc.stdout.read()  # until the consumer exits (it has a deadline of its own)
        proc.wait()
        dt = time.perf_counter() - t0
        for p in pubs.values():
            p.undeclare()
    if proc.returncode != 0:
        raise SystemExit(f"consumer exited {proc.returncode}: {rest}")
    got = re.search(r"(?:received|wrote) (\d+)", rest)
    return dt, int(got.group(1)) if got else -1


def bench_recorder(n_states: int, n_clouds: int, repeat: int) -> list[str]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_session(router_config([endpoint]))
    rows = []
    try:
        for label, msgs in (("bridge/state", payloads(n_states, 0)), ("scanner/cloud, 30k points", payloads(0, n_clouds))):
            n = len(msgs)
            label = f"{label} ({sum(len(p) for _, p in msgs) / n / 1e3:.2f} kB each)"
            mb = sum(len(p) for _, p in msgs) / 1e6
            base, rec, lost = [], [], [0, 0]
            with tempfile.TemporaryDirectory() as tmp:
                for _ in range(repeat):
                    dt, got = time_consumer([PY, "-c", COUNTER, str(n), endpoint, KEYS.all, "60"], msgs, endpoint)
                    base.append(dt)
                    lost[0] += n - got
                    dt, got = time_consumer([PY, "-m", "shared.cli", "record", f"{tmp}/b.mcap", "--connect", endpoint,
                                             "--mode", "client", "--count", str(n), "--duration", "60"], msgs, endpoint)
                    rec.append(dt)
                    lost[1] += n - got
                size = os.path.getsize(f"{tmp}/b.mcap") / 1e6
            b, r = statistics.median(base), statistics.median(rec)
            rows.append(f"| {label} | {n} | {mb:.1f} | {n / b:,.0f} msg/s | {n / r:,.0f} msg/s ({mb / r:.1f} MB/s) | "
                        f"{r / b:.2f}x | {size:.1f} | {lost[0]} / {lost[1]} |")
    finally:
        router.close()
    return rows


def bench_monitor(repeat: int) -> list[str]:
    rig = load_rig()
    msgs = payloads(3000, 100)
    states = [p for k, p in msgs if k == KEYS.bridge_state]
    clouds = [p for k, p in msgs if k == KEYS.scanner_cloud]
    rows = []
    per_msg = {}
    for label, key, batch, type_ in (("bridge/state", KEYS.bridge_state, states, m.BridgeState),
                                     ("scanner/cloud", KEYS.scanner_cloud, clouds, m.CloudFrame)):
        base, feed = [], []
        for p in batch:  # warm-up: first-touch costs go to neither side
            m.decode(p, type_)
        for _ in range(repeat):
            t0 = time.perf_counter()
            for p in batch:
                m.decode(p, type_)
            base.append((time.perf_counter() - t0) / len(batch))
            model = MonitorModel(rig)
            t0 = time.perf_counter()
            for i, p in enumerate(batch):
                model.feed(key, p, i * 0.03)
            feed.append((time.perf_counter() - t0) / len(batch))
        b, f = statistics.median(base), statistics.median(feed)
        per_msg[label] = f
        rows.append(f"| feed {label} | {f * 1e6:.1f} µs | decode alone {b * 1e6:.1f} µs | {f / b:.2f}x |")
    model = MonitorModel(rig)
    for i, p in enumerate(states[:100]):
        model.feed(KEYS.bridge_state, p, i * 0.03)
    t = []
    for _ in range(max(repeat, 5) * 4):
        t0 = time.perf_counter()
        render_text(model)
        t.append(time.perf_counter() - t0)
    r = statistics.median(t)
    rows.append(f"| render one frame (text, 110 cols) | {r * 1e3:.2f} ms | | |")
    live = 30 * per_msg["bridge/state"] + 10 * per_msg["scanner/cloud"] + 4 * r
    rows.append(f"| live rig (30 Hz state, 10 Hz clouds, 4 Hz redraw) | {live * 100:.1f} % of a core | | |")
    return rows


def bench_launcher(repeat: int) -> list[str]:
    rig = load_rig()
    base, ready, stop = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(repeat):
            t0 = time.perf_counter()
            subprocess.run([PY, "-c", "import zenoh"], check=True)
            base.append(time.perf_counter() - t0)
            endpoint = f"tcp/127.0.0.1:{free_port()}"
            specs = [ServiceSpec(name=f"svc{j}", argv=(PY, "-m", "tests.deploy.procs.fake_service", f"svc{j}",
                                                        "--connect", endpoint, "--state", f"{tmp}/{i}-{j}.jsonl"))
                     for j in range(4)]
            stack = Stack(rig, endpoint=endpoint, services=specs, log_dir=f"{tmp}/logs", out=None)
            t0 = time.perf_counter()
            stack.start()
            if not stack.wait_ready(60):
                raise SystemExit(f"not ready: {stack.states()}")
            t1 = time.perf_counter()
            stack.stop()
            t2 = time.perf_counter()
            ready.append(t1 - t0)
            stop.append(t2 - t1)
    b = statistics.median(base)
    return [f"| start 4 services → all ready (line + liveliness) | {statistics.median(ready):.2f} s | "
            f"bare `python -c 'import zenoh'` {b:.2f} s | {statistics.median(ready) / b:.1f}x |",
            f"| stop all (SIGTERM, clean exit) | {statistics.median(stop):.2f} s | | {statistics.median(stop) / b:.1f}x |"]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--states", type=int, default=20_000)
    p.add_argument("--clouds", type=int, default=200)
    p.add_argument("--repeat", type=int, default=3)
    args = p.parse_args(argv)
    print(f"machine: {machine()}")
    print("\nrecorder (median of %d)\n" % args.repeat)
    print("| stream | messages | MB | bare subscriber | mannequin record | record / bare time | file MB | "
          "lost bare / record (all runs) |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for row in bench_recorder(args.states, args.clouds, args.repeat):
        print(row, flush=True)
    print("\nmonitor model (median of %d)\n" % args.repeat)
    print("| what | per message / frame | baseline | ratio |")
    print("| --- | --- | --- | --- |")
    for row in bench_monitor(args.repeat):
        print(row, flush=True)
    print("\nlauncher (median of %d)\n" % args.repeat)
    print("| what | time | baseline | ratio |")
    print("| --- | --- | --- | --- |")
    for row in bench_launcher(args.repeat):
        print(row, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
