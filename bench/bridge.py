"""Firmware-bridge benchmarks: loop jitter under CPU load, setpoint round trip over Zenoh, noisy-line soak.

    .venv/bin/python bench/bridge.py [--seconds 4] [--soak-s 30] [--queries 200]

The emulator runs as its own process (``mannequin emulator``) so it does not share the bridge's GIL.
Baselines are taken in the same run: jitter without the load process, and a plain Zenoh get on an
empty queryable next to the setpoint query. Prints a Markdown section for docs/BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import msgspec
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from firmware_bridge.bridge import Bridge  # noqa: E402
from shared import messages as m  # noqa: E402
from shared.config import ZenohConfig, load_rig  # noqa: E402
from shared.keys import Keys  # noqa: E402
from shared.session import ServiceSession, make_zenoh_config  # noqa: E402
from tests.support import Proc, free_tcp_port, mannequin, wait_until  # noqa: E402

BUSY = "import time\nend = time.monotonic() + {s}\nwhile time.monotonic() < end: pass\n"
EMPTY_QUERYABLE = """
import sys, zenoh
from shared.config import ZenohConfig
from shared.session import make_zenoh_config
with zenoh.open(make_zenoh_config(ZenohConfig(connect=[sys.argv[1]]))) as z:
    q = z.declare_queryable(sys.argv[2], zenoh.handlers.FifoChannel(64))
    print("empty ready", flush=True)
    for query in q:
        with query:
            query.reply(query.key_expr, b"")
"""


def rig_with(port: str, rate_hz: float):
    rig = load_rig()
    r = msgspec.structs.replace
    return r(rig, serial=r(rig.serial, port=port, reconnect_s=0.05), control=r(rig.control, rate_hz=rate_hz))


def jitter(link: str, rate_hz: float, seconds: float, load: bool) -> dict:
    busy = subprocess.Popen([sys.executable, "-c", BUSY.format(s=seconds + 2)]) if load else None
    try:
        b = Bridge(rig_with(link, rate_hz)).start()
        wait_until(lambda: b.supervisor.mode == "inactive", 10, "handshake")
        ok, why, _ = b.request_setpoint([8.0, 6.0, 4.0, 9.0])
        assert ok, why
        b.jitter_s.clear()
        t0 = time.monotonic()
        ticks0 = b.counters["ticks"]
        time.sleep(seconds)
        late = np.array(b.jitter_s) * 1e3
        out = {"p50": np.percentile(late, 50), "p99": np.percentile(late, 99), "max": late.max(),
               "rate": (b.counters["ticks"] - ticks0) / (time.monotonic() - t0), "overruns": b.counters["overruns"],
               "mode": b.supervisor.mode}
        b.stop()
        return out
    finally:
        if busy is not None:
            busy.kill()
            busy.wait()


def rtt(router: str, link: str, n: int, tmp: Path) -> tuple[np.ndarray, np.ndarray]:
    keys = Keys("sim")
    bridge = Proc(mannequin("bridge", "--port", link, "--connect", router), "bench-bridge", tmp)
    empty_key = keys.root + "/bench/empty"
    empty = Proc([sys.executable, "-c", EMPTY_QUERYABLE, router, empty_key], "bench-empty", tmp)
    try:
        bridge.wait_for("mannequin bridge: ready", 30)
        empty.wait_for("empty ready", 30)
        with ServiceSession("bench", keys, make_zenoh_config(ZenohConfig(connect=[router]))) as ss:
            z = ss.session  # its setpoints name its liveliness token (the bridge holds them while it lives)

            def get(key, payload):
                t = time.perf_counter()
                replies = [r for r in z.get(key, payload=payload, timeout=5) if r.ok is not None]
                assert replies, key
                return time.perf_counter() - t, replies[0].ok.payload.to_bytes()

            def inactive():
                replies = [r for r in z.get(keys.bridge_status, timeout=1) if r.ok is not None]
                return replies and m.decode(replies[0].ok.payload.to_bytes(), m.ServiceStatus).info["mode"] == "inactive"

            wait_until(inactive, 20, "bridge inactive")
            a, b = [], []
            for i in range(n):  # interleaved, so both see the same machine load
                dt, _ = get(empty_key, b"")
                a.append(dt)
                dt, payload = get(keys.bridge_setpoint, m.encode(m.SetpointRequest(pressure_kpa=[5.0 + i % 5] * 4,
                                                                                  source=ss.service)))
                assert m.decode(payload, m.SetpointReply).accepted
                b.append(dt)
        return np.array(a) * 1e3, np.array(b) * 1e3
    finally:
        bridge.stop()
        empty.stop()


def soak(tmp: Path, seconds: float, rate: float) -> dict:
    link = str(tmp / "noisy-tty")
    emu = Proc(mannequin("emulator", "--no-zenoh", "--link", link, "--corrupt", str(rate)), "bench-noisy", tmp)
    try:
        emu.wait_for("mannequin emulator: ready", 30)
        events = []
        b = Bridge(rig_with(link, 30.0), on_event=events.append).start()
        wait_until(lambda: b.supervisor.mode == "inactive", 10, "handshake on a noisy line")
        assert b.request_setpoint([8.0, 6.0, 4.0, 9.0])[0]
        modes = {}
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            modes[b.supervisor.mode] = modes.get(b.supervisor.mode, 0) + 1
            time.sleep(0.1)
        st = b.link.stats()
        b.stop()
        return {"stats": st, "modes": modes, "faults": sorted({e.code for e in events if e.kind == "fault"}),
                "counters": dict(b.counters)}
    finally:
        emu.stop()


def main() -> int:
    ap = argparse.ArgumentParser(prog="bench/bridge.py", description=__doc__)
    ap.add_argument("--seconds", type=float, default=4.0, help="per jitter run")
    ap.add_argument("--soak-s", type=float, default=30.0)
    ap.add_argument("--corrupt", type=float, default=1e-3, help="bit-flip probability per byte in the soak")
    ap.add_argument("--queries", type=int, default=200)
    args = ap.parse_args()
    cpu = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")), "?")
    lines = ["## Firmware bridge (bench/bridge.py)", "",
             f"Command: `{' '.join(['.venv/bin/python', 'bench/bridge.py'] + sys.argv[1:])}`; machine: nproc "
             f"{os.cpu_count()}, {cpu}, Python {platform.python_version()}; the 2 cores were shared with other "
             "engineers' work at the time, so read ratios, not absolute values.", ""]
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        link = str(tmp / "tty")
        emu = Proc(mannequin("emulator", "--no-zenoh", "--link", link), "bench-emulator", tmp)
        emu.wait_for("mannequin emulator: ready", 30)
        try:
            lines += [f"Control-loop tick lateness (ms after its deadline), {args.seconds:g} s per run, emulator in its "
                      "own process, a busy-loop process loading one core in the loaded runs:", "",
                      "| rate | load | p50 | p99 | max | achieved Hz | overruns | p99 loaded / unloaded |",
                      "| --- | --- | --- | --- | --- | --- | --- | --- |"]
            for rate in (30.0, 100.0, 200.0):
                base = jitter(link, rate, args.seconds, False)
                loaded = jitter(link, rate, args.seconds, True)
                for name, r in (("none", base), ("1 busy core", loaded)):
                    ratio = f"{loaded['p99'] / max(base['p99'], 1e-6):.2f}" if r is loaded else ""
                    lines.append(f"| {rate:g} Hz | {name} | {r['p50']:.3f} | {r['p99']:.3f} | {r['max']:.2f} | "
                                 f"{r['rate']:.1f} | {r['overruns']} | {ratio} |")
            port = free_tcp_port()
            router_ep = f"tcp/127.0.0.1:{port}"
            router = Proc(mannequin("router", "--listen", router_ep), "bench-router", tmp)
            router.wait_for("mannequin router: ready", 20)
            try:
                a, b = rtt(router_ep, link, args.queries, tmp)
            finally:
                router.stop()
            lines += ["", f"Round trip of {args.queries} queries through a router on 127.0.0.1 (ms), interleaved:", "",
                      "| query | p50 | p99 | p50 ratio |", "| --- | --- | --- | --- |",
                      f"| baseline: get on an empty queryable | {np.percentile(a, 50):.3f} | {np.percentile(a, 99):.3f} | 1.00 |",
                      f"| bridge/setpoint (decode, check, reply) | {np.percentile(b, 50):.3f} | {np.percentile(b, 99):.3f} | "
                      f"{np.percentile(b, 50) / np.percentile(a, 50):.2f} |"]
        finally:
            emu.stop()
        s = soak(tmp, args.soak_s, args.corrupt)
        st = s["stats"]
        lines += ["", f"Noisy-line soak: {args.soak_s:g} s at 30 Hz, the emulator flipping one bit in a byte with "
                  f"probability {args.corrupt:g}: {st['frames']} frames decoded, {st['crc_errors']} CRC errors, "
                  f"{st['frame_errors']} other frame errors, {st['overruns']} overruns, {st['seq_gaps']} frames lost "
                  f"(sequence gaps, ratio {st['seq_gaps'] / max(st['frames'] + st['seq_gaps'], 1):.4f}), "
                  f"{st['reconnects']} reconnects; faults raised: {s['faults'] or 'none'}; mode samples {s['modes']}.", ""]
    text = "\n".join(lines)
    print(text)
    bench = ROOT / "docs" / "BENCHMARKS.md"
    if not bench.exists():
        bench.write_text("# Benchmarks\n\n")
    with open(bench, "a") as f:
        f.write("\n" + text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
