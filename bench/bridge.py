"""Firmware-bridge benchmarks: loop jitter under CPU load, setpoint round trip over Zenoh, noisy-line soak.

    .venv/bin/python bench/bridge.py [--seconds 4] [--soak-s 30] [--queries 200]
    .venv/bin/python bench/bridge.py --priority [--seconds 30] [--rate 100] [--busy-cores 2] [--planning]
    .venv/bin/python bench/bridge.py --steps [--gains 0.5,0.03,0.01 0.5,0.1,0] [--runs 3] [--device openpneu]

``--priority`` measures only the control loop's tick lateness with every core kept busy (``--busy-cores``
spinning processes, and with ``--planning`` a process doing the optimizer's model planning: ``mannequin
solve --solver model`` in a loop), before and after the priority change in the same run: the loop at
the thread's normal scheduling, then at ``shared.priority.realtime``; the last row also runs the
emulator (the stand-in for the microcontroller, which has a CPU of its own) at real time. It prints
its table and does not append to docs/BENCHMARKS.md.

``--steps`` runs the step sequences of tests/bridge/test_closed_loop.py (and one with 2-6 kPa steps down and
the vents from 3-9 kPa) for each of ``--gains`` (kp,ki,kd), at real time and 30 Hz and at 3x and 100 Hz,
``--runs`` times, and prints per gains and rate the largest overshoot (% of the step and kPa, from the
emulator's record of the true pressure at every physics step) and settling time; it does not append either.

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
from shared import messages as m, priority  # noqa: E402
from shared.config import ZenohConfig, load_rig  # noqa: E402
from shared.registry import DEVICES  # noqa: E402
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


SPIN = "while 1: pass"
PLANNING = "import subprocess, sys\nwhile 1: subprocess.run(sys.argv[1:], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)\n"
RT_CMD = ["chrt", "-f", "10"]  # the emulator at SCHED_FIFO 10, like the bridge's loop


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


def _loaded_run(link: str, rate_hz: float, seconds: float, realtime: bool) -> dict:
    """Tick lateness and missed reports of one bridge run (the caller provides the load)."""
    b = Bridge(rig_with(link, rate_hz), realtime_loop=realtime).start()
    try:
        wait_until(lambda: b.supervisor.mode == "inactive", 30, "handshake")
        ok, why, _ = b.request_setpoint([8.0, 6.0, 4.0, 9.0])
        assert ok, why
        time.sleep(1.0)  # settle into the rate before counting
        with b._lock:
            b.jitter_s.clear()
            c0, s0 = dict(b.counters), b.link.stats()
        time.sleep(seconds)
        with b._lock:
            late = np.array(b.jitter_s) * 1e3
            c1, s1 = dict(b.counters), b.link.stats()
        faults = sorted(b.supervisor.faults)
        got = b.priority
    finally:
        b.stop()
    d = {k: c1[k] - c0[k] for k in ("ticks", "overruns", "reports", "blind_ticks")}
    return {"p50": np.percentile(late, 50), "p99": np.percentile(late, 99), "max": late.max(),
            "over_2ms": int(np.sum(late > 2.0)), "ticks": d["ticks"], "overruns": d["overruns"],
            "reports": d["reports"], "blind": d["blind_ticks"], "lost": s1["seq_gaps"] - s0["seq_gaps"],
            "drops": s1["queue_drops"] - s0["queue_drops"], "faults": faults, "priority": got}


def priority_table(tmp: Path, rate_hz: float, seconds: float, cores: int, planning: bool) -> list[str]:
    """Tick lateness at ``rate_hz`` idle, then with every core busy before and after the priority change."""
    def emulator(rt: bool, name: str) -> Proc:
        link = str(tmp / f"{name}-tty")
        emu = Proc((RT_CMD if rt else []) + mannequin("emulator", "--no-zenoh", "--link", link), name, tmp)
        emu.wait_for("mannequin emulator: ready", 60)
        emu.link = link
        return emu

    def load(nice: int) -> list[subprocess.Popen]:
        procs = [subprocess.Popen([sys.executable, "-c", SPIN]) for _ in range(cores)]
        if planning:
            out = tmp / f"planning-{len(list(tmp.glob('planning-*')))}"
            argv = ["nice", "-n", str(nice), sys.executable, "-c", PLANNING] + mannequin(
                "solve", "dev_01", "--solver", "model", "--no-figures", "--out", str(out))
            procs.append(subprocess.Popen(argv, cwd=ROOT, start_new_session=True))
        return procs

    def stop(procs):
        for pr in procs:
            try:
                os.killpg(pr.pid, 9) if pr.args[0] == "nice" else pr.kill()
            except ProcessLookupError:
                pass
            pr.wait()

    what = f"{cores} spinning processes" + (" + model planning" if planning else "")
    rows = []
    runs = [("idle (no load process)", False, False, None, 0),
            (f"{what}: before (normal priority)", False, False, True, 0),
            (f"{what}: after (loop SCHED_FIFO, planning nice +{priority.BACKGROUND_NICE})", True, False, True,
             priority.BACKGROUND_NICE),
            (f"{what}: after, emulator at SCHED_FIFO too", True, True, True, priority.BACKGROUND_NICE)]
    for i, (name, rt, emu_rt, loaded, nice) in enumerate(runs):
        emu = emulator(emu_rt, f"prio-emu-{i}")
        procs = load(nice) if loaded else []
        try:
            if procs:
                time.sleep(2.0)  # let the planning process get going
            r = _loaded_run(emu.link, rate_hz, seconds, rt)
            load1 = os.getloadavg()[0]
        finally:
            stop(procs)
            emu.stop()
        rows.append(f"| {name} | {r['p50']:.3f} | {r['p99']:.3f} | {r['max']:.2f} | {r['over_2ms']} | {r['ticks']} | "
                    f"{r['overruns']} | {r['lost'] + r['drops']} | {r['blind']} | {', '.join(r['faults']) or 'none'} | "
                    f"{load1:.1f} | {r['priority']} |")
        print(rows[-1], flush=True)
    return [f"Control-loop tick lateness at {rate_hz:g} Hz (ms after its deadline), {seconds:g} s per row, emulator in "
            "its own process; missed reports = reports the emulator sent that the bridge never took (sequence gaps "
            "+ queue drops); blind ticks = ticks with no new report:", "",
            "| run | p50 | p99 | max | ticks > 2 ms | ticks | overruns | missed reports | blind ticks | faults | "
            "load (1 min) | loop priority |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"] + rows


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


STEP_SEQUENCE = ([0.9, 0.6, 0.3, 1.0], [0.3, 0.9, 0.7, 0.5], [0.0, 0.0, 0.0, 0.0],  # the test's, then
                 [0.3, 0.5, 0.7, 0.9], [0.9, 0.7, 0.5, 0.3], [0.0, 0.0, 0.0, 0.0])  # as fractions of the limits
STEP_RATES = ((1.0, 30.0), (3.0, 100.0))  # (time scale, control rate in simulated Hz)


def step_table(gains: list[str], runs: int, device: str) -> list[str]:
    """Largest overshoot and settling of STEP_SEQUENCE per gains and rate, emulator and bridge in-process."""
    from simulation.openpneu_emulator import make_emulator
    from tests.bridge.conftest import Recorder, make_rig
    from tests.bridge.test_closed_loop import _step

    r = msgspec.structs.replace
    lines = ["| kp, ki, kd | time scale, rate | steps | max overshoot % | max overshoot kPa | its step | "
             "max settling s |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for g in gains:
        kp, ki, kd = (float(x) for x in g.split(","))
        for scale, rate in STEP_RATES:
            worst, worst_kpa, settle, n = (0.0, ""), 0.0, 0.0, 0
            for _ in range(runs):
                with tempfile.TemporaryDirectory() as d:
                    rig = make_rig(Path(d), rate_hz=rate / scale, time_scale=scale)
                    rig = r(rig, serial=r(rig.serial, device=device),
                            control=r(rig.control, pid=r(rig.control.pid, kp=kp, ki=ki, kd=kd)))
                    emu = make_emulator(rig, realtime=True).start()
                    b = Bridge(rig, on_state=(rec := Recorder()).state, on_event=rec.event).start()
                    try:
                        wait_until(lambda: b.supervisor.mode == "inactive", 20, "handshake")
                        for frac in STEP_SEQUENCE:
                            before = emu.true_pressures_kpa()
                            sp = [float(x) for x in np.round(np.asarray(frac) * rig.max_kpa(), 3)]
                            o, s = _step(emu, b, rec, sp, 60)
                            size = np.abs(np.asarray(sp) - before)
                            i = int(np.argmax(o))
                            if o[i] > worst[0]:
                                worst = (float(o[i]), f"{before[i]:.0f} → {sp[i]:g} kPa")
                            worst_kpa = max(worst_kpa, float(np.max(o * size / 100)))
                            settle, n = max(settle, float(np.max(s))), n + 1
                    finally:
                        b.stop()
                        emu.stop()
            lines.append(f"| {kp:g}, {ki:g}, {kd:g} | {scale:g}x, {rate:g} Hz | {n} | {worst[0]:.2f} | "
                         f"{worst_kpa:.3f} | {worst[1]} | {settle:.2f} |")
            print(lines[-1], flush=True)
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(prog="bench/bridge.py", description=__doc__)
    ap.add_argument("--seconds", type=float, default=4.0, help="per jitter run")
    ap.add_argument("--soak-s", type=float, default=30.0)
    ap.add_argument("--corrupt", type=float, default=1e-3, help="bit-flip probability per byte in the soak")
    ap.add_argument("--queries", type=int, default=200)
    ap.add_argument("--priority", action="store_true", help="only the tick lateness before/after the priority change")
    ap.add_argument("--rate", type=float, default=100.0, help="control rate of --priority (Hz)")
    ap.add_argument("--busy-cores", type=int, default=os.cpu_count() or 2, help="spinning processes of --priority")
    ap.add_argument("--planning", action="store_true", help="--priority: add a process doing model planning")
    ap.add_argument("--steps", action="store_true", help="only the step responses per --gains")
    ap.add_argument("--gains", nargs="+", default=["0.5,0.03,0.01", "0.5,0.1,0"], help="--steps: kp,ki,kd each")
    ap.add_argument("--runs", type=int, default=3, help="--steps: runs of the sequence per gains and rate")
    ap.add_argument("--device", choices=DEVICES, default=DEVICES[0], help="--steps: the emulated board")
    args = ap.parse_args()
    cpu = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")), "?")
    if args.steps:
        lines = step_table(args.gains, args.runs, args.device)
        print(f"\nCommand: `{' '.join(['.venv/bin/python', 'bench/bridge.py'] + sys.argv[1:])}`; machine: nproc "
              f"{os.cpu_count()}, {cpu}, Python {platform.python_version()}, load before {os.getloadavg()}\n")
        print("\n".join(lines))
        return 0
    if args.priority:
        with tempfile.TemporaryDirectory() as d:
            lines = priority_table(Path(d), args.rate, args.seconds, args.busy_cores, args.planning)
        print(f"\nCommand: `{' '.join(['.venv/bin/python', 'bench/bridge.py'] + sys.argv[1:])}`; machine: nproc "
              f"{os.cpu_count()}, {cpu}, Python {platform.python_version()}, load before {os.getloadavg()}\n")
        print("\n".join(lines))
        return 0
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
