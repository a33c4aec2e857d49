"""CPU of the virtual rig at rest and at work: the emulator's firmware, the emulator beside a bridge, a stack.

    .venv/bin/python bench/stack_cpu.py --base DIR [--seconds 20] [--rounds 2] [--stack] [--job]

Every row runs the code of this checkout ("new") and of ``--base`` ("old", a checkout of the code before
the change, e.g. ``git archive 7d4317d shared simulation firmware_bridge deploy/rigs | tar -x -C DIR``),
alternating, ``--rounds`` times; the processes run from that folder, so they import its code. CPU is
user + system seconds of the process (``/proc/PID/stat``), not wall time.

- *firmware*: ``Firmware.advance`` (sans-I/O) in a fresh process, CPU per simulated second, at rest (no
  host: a report every 10 ms) and the recorded host session of tests/simulation/firmware_trace.py (motor
  commands at 30 Hz), for 4 and 8 channels.
- *emulator + bridge*: ``mannequin emulator --no-zenoh`` on its pty, the bridge core (``Bridge``, no Zenoh)
  in this process at 30 Hz: the emulator process's share of a core over ``--seconds`` with the bridge
  inactive (a stack at rest), then tracking a step sequence.
- ``--stack``: router + sim + bridge + scanner + optimizer of the e2e tests' rig (tests/e2e/stack.py),
  idle, every process's share of a core over ``--seconds`` (a process with its children: the sim's skin worker).
- ``--job``: the same stack runs one job of the e2e tests (hybrid, one step, at most 4 actuations from
  3 kPa everywhere): every service's CPU seconds over the job, and the job's wall time.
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

from tests.support import PYTHON, Proc, free_tcp_port, mannequin, wait_until  # noqa: E402

TCK = os.sysconf("SC_CLK_TCK")
FIRMWARE = """
import importlib.util, sys, time
spec = importlib.util.spec_from_file_location("firmware_trace", sys.argv[3])  # this checkout's, on either code
trace = importlib.util.module_from_spec(spec)
spec.loader.exec_module(trace)
drive, rig_with_k = trace.drive, trace.rig_with_k
from simulation.emulator import Firmware
k, seconds = int(sys.argv[1]), float(sys.argv[2])
fw = Firmware(rig_with_k(k))
t = time.process_time()
fw.advance(seconds)
rest = (time.process_time() - t) / seconds
t = time.process_time()
n = len(drive(rig_with_k(k))["pressure_kpa"])
print(rest, (time.process_time() - t) / (n / 30.0))
"""
STEPS = ([4.0, 2.0, 6.0, 1.0], [8.0, 8.0, 8.0, 8.0], [2.0, 5.0, 0.0, 9.0], [0.0, 0.0, 0.0, 0.0])


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process and its living descendants (the sim's skin worker)."""
    stats = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                f = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            stats[int(entry.name)] = (int(f[1]), (int(f[11]) + int(f[12])) / TCK)
    tree, grew = {pid}, True
    while grew:
        more = {p for p, (parent, _) in stats.items() if parent in tree} - tree
        tree |= more
        grew = bool(more)
    return sum(stats[p][1] for p in tree if p in stats)


def firmware_row(code: Path, k: int, seconds: float) -> tuple[float, float]:
    env = {**os.environ, "PYTHONPATH": f"{code}:{ROOT}"}
    trace = ROOT / "tests" / "simulation" / "firmware_trace.py"
    out = subprocess.run([PYTHON, "-c", FIRMWARE, str(k), str(seconds), str(trace)], cwd=code, env=env, check=True,
                         capture_output=True, text=True).stdout.split()
    return float(out[0]), float(out[1])


def emulator_row(code: Path, tmp: Path, seconds: float, name: str) -> tuple[float, float]:
    """(share of a core at rest, share while tracking steps) of the emulator process beside a bridge."""
    from firmware_bridge.bridge import Bridge
    from shared.config import load_rig

    link = str(tmp / f"tty-{name}")
    emu = Proc(mannequin("emulator", "--no-zenoh", "--link", link), name, tmp, cwd=code,
               env={"PYTHONPATH": f"{code}:{ROOT}"})
    emu.wait_for("mannequin emulator: ready", 60)
    rig = load_rig()
    r = msgspec.structs.replace
    rig = r(rig, serial=r(rig.serial, port=link))
    b = Bridge(rig).start()
    try:
        wait_until(lambda: b.supervisor.mode == "inactive", 30, "handshake")
        time.sleep(1.0)
        c0 = cpu_s(emu.popen.pid)
        time.sleep(seconds)
        rest = (cpu_s(emu.popen.pid) - c0) / seconds
        c0, t0 = cpu_s(emu.popen.pid), time.monotonic()
        for sp in STEPS:
            ok, why, _ = b.request_setpoint(sp)
            assert ok, why
            time.sleep(seconds / len(STEPS))
        active = (cpu_s(emu.popen.pid) - c0) / (time.monotonic() - t0)
    finally:
        b.stop()
        emu.stop()
    return rest, active


class Stack:
    """Router and the four services of the e2e tests' rig, run from ``code``."""

    def __init__(self, code: Path, tmp: Path):
        from tests.e2e.stack import SERVICES, write_test_rig

        folder = Path(tempfile.mkdtemp(dir=tmp))
        env = {"PYTHONPATH": f"{code}:{ROOT}"}
        self.endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        self.rig = write_test_rig(folder)
        self.procs = {"router": Proc(mannequin("router", "--listen", self.endpoint), "router", folder, cwd=code,
                                     env=env)}
        try:
            self.procs["router"].wait_for("mannequin router: ready", 20)
            for name in SERVICES:
                self.procs[name] = Proc(mannequin(name, "--rig", str(self.rig), "--connect", self.endpoint), name,
                                        folder, cwd=code, env=env)
                self.procs[name].wait_for(rf"mannequin {name}: ready", 120)
        except BaseException:
            self.stop()
            raise
        time.sleep(3.0)

    def cpu(self) -> dict[str, float]:
        return {n: cpu_s(p.popen.pid) for n, p in self.procs.items()}

    def stop(self) -> None:
        for p in reversed(list(self.procs.values())):
            p.stop()


def stack_row(code: Path, tmp: Path, seconds: float) -> dict[str, float]:
    stack = Stack(code, tmp)
    try:
        c0 = stack.cpu()
        time.sleep(seconds)
        return {n: (c - c0[n]) / seconds for n, c in stack.cpu().items()}
    finally:
        stack.stop()


def job_row(code: Path, tmp: Path) -> dict[str, float]:
    """CPU seconds of every service over one job, and the job's wall time (key "wall")."""
    from shared.config import ZenohConfig, load_rig
    from shared.keys import Keys
    from shared.session import make_zenoh_config, open_session
    from tests.e2e.stack import OPEN, Progress, submit

    stack = Stack(code, tmp)
    try:
        client = open_session(make_zenoh_config(ZenohConfig(connect=[stack.endpoint])))
        keys = Keys(load_rig(stack.rig).name)
        progress = Progress(client, keys)
        try:
            c0, t0 = stack.cpu(), time.monotonic()
            reply = submit(client, keys, max_steps=1, initial_kpa=OPEN, options={"max_actuations": 4})
            assert reply.ok, reply.reason
            res = wait_until(lambda: progress.result(reply.job.job_id), 300, "the job's result")
            assert res.state == "done", res.reason
            out = {n: c - c0[n] for n, c in stack.cpu().items()}
            out["wall"] = time.monotonic() - t0
            return out
        finally:
            progress.close()
            client.close()
    finally:
        stack.stop()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", type=Path, required=True, help="checkout of the old code")
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--stack", action="store_true")
    ap.add_argument("--job", action="store_true")
    args = ap.parse_args()
    codes = {"old": args.base.resolve(), "new": ROOT}
    lines = [f"{platform.node()}: nproc {os.cpu_count()}, load {os.getloadavg()[0]:.2f} at the start"]
    fw = {(c, k): [] for c in codes for k in (4, 8)}
    emu = {c: [] for c in codes}
    stack = {c: [] for c in codes}
    job = {c: [] for c in codes}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for i in range(args.rounds):
            for c, code in codes.items():
                for k in (4, 8):
                    fw[c, k].append(firmware_row(code, k, args.seconds))
                emu[c].append(emulator_row(code, tmp, args.seconds, f"emu-{c}-{i}"))
                if args.stack:
                    stack[c].append(stack_row(code, tmp, args.seconds))
                if args.job:
                    job[c].append(job_row(code, tmp))
                print(c, i, fw[c, 4][-1], emu[c][-1], stack[c][-1:], job[c][-1:], flush=True)
    med = lambda rows, j: float(np.median([row[j] for row in rows]))  # noqa: E731
    lines += ["", f"Median of {args.rounds} rounds; ratio = old / new.", "",
              "| what | old | new | ratio |", "| --- | --- | --- | --- |"]
    for k in (4, 8):
        for j, what in enumerate(("at rest (reports every 10 ms)", "recorded host session")):
            o, n = med(fw["old", k], j) * 1e3, med(fw["new", k], j) * 1e3
            lines.append(f"| firmware, {k} channels, {what}: CPU ms per simulated s | {o:.1f} | {n:.1f} | {o / n:.2f} |")
    for j, what in enumerate(("bridge inactive", "bridge tracking steps")):
        o, n = med(emu["old"], j) * 100, med(emu["new"], j) * 100
        lines.append(f"| emulator process beside a 30 Hz bridge, {what}: % of a core | {o:.1f} | {n:.1f} | {o / n:.2f} |")
    if args.stack:
        for name in stack["old"][0]:
            o = float(np.median([row[name] for row in stack["old"]])) * 100
            n = float(np.median([row[name] for row in stack["new"]])) * 100
            lines.append(f"| idle stack, {name}: % of a core | {o:.1f} | {n:.1f} | {o / n if n else float('nan'):.2f} |")
    if args.job:
        for name in job["old"][0]:
            o = float(np.median([row[name] for row in job["old"]]))
            n = float(np.median([row[name] for row in job["new"]]))
            what = "job wall time, s" if name == "wall" else f"job, {name}: CPU s"
            lines.append(f"| {what} | {o:.2f} | {n:.2f} | {o / n if n else float('nan'):.2f} |")
    lines.append(f"\nload {os.getloadavg()[0]:.2f} at the end")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
