"""A recorded host session against the emulated firmware: what tests/simulation/test_pneumatics.py replays.

``drive(rig)`` plays a fixed, seeded command script into :class:`simulation.emulator.Firmware` (sans-I/O)
the way the bridge would, as frames: a handshake, then motor commands at 30 Hz with random piecewise-constant
duties (pushes into stall and into both limit switches, pulls below atmosphere), a squeeze, a silence that
trips the watchdog, an emergency stop and its reset. It returns the true pressures after every command
and the SHA-256 of every byte the firmware sent (its reports carry the noisy counts, positions, limit
switches and faults). ``python -m tests.simulation.firmware_trace FILE`` records them into FILE (.npz); the
file in data/ was recorded with the numpy pneumatics of 7d4317d.
"""

from __future__ import annotations

import hashlib
import sys

import msgspec
import numpy as np

from firmware_bridge import protocol as p
from shared.config import RigConfig, load_rig

HOST_HZ = 30.0
SCRIPT_S = 24.0
SEED = 7
K_VARIANTS = (4, 2, 6)  # chamber counts the trace covers (the sim rig has 4)


def rig_with_k(k: int) -> RigConfig:
    """The sim rig with k chambers (copies of its first one on channels 0..k-1)."""
    rig = load_rig()
    r = msgspec.structs.replace
    c0 = rig.chambers[0]
    return r(rig, chambers=[r(c0, name=f"c{i}", channel=i) for i in range(k)])


def _script(k: int, rng: np.random.Generator) -> list[tuple[float, np.ndarray]]:
    """(duration s, duty per channel) segments."""
    segs = [(2.5, np.ones(k)), (1.0, -np.ones(k))]  # into stall, then back down
    t = sum(s for s, _ in segs)
    while t < SCRIPT_S:
        d = rng.uniform(-1.0, 1.0, k)
        d[rng.random(k) < 0.2] = 0.0
        d[rng.random(k) < 0.15] = rng.choice([-1.0, 1.0])
        s = float(rng.uniform(0.1, 1.5))
        segs.append((s, d))
        t += s
    segs.append((4.0, -np.ones(k)))  # every plunger against its retracted switch
    segs.append((5.0, np.ones(k)))  # and against the extended one (or stalled)
    return segs


def drive(rig: RigConfig) -> dict[str, np.ndarray]:
    from simulation.emulator import Firmware

    k = rig.k
    fw = Firmware(rig)
    host = p.FrameEncoder()
    rng = np.random.default_rng(SEED + k)
    period = 1.0 / HOST_HZ
    out = bytearray()
    pressures = []

    def run(dt: float) -> None:
        fw.advance(dt)
        out.extend(fw.take_output())
        pressures.append(fw.true_pressures_kpa())

    fw.receive(host.encode(p.Hello()))
    fw.receive(host.encode(p.Config(250, 10_000)))
    run(period)
    n = 0
    for seconds, duty in _script(k, rng):
        for _ in range(max(1, round(seconds / period))):
            n += 1
            if n == 200:
                fw.inject_overpressure(k - 1, 30.0)
            if n == 300:
                fw.receive(host.encode(p.Estop(True)))
            if n == 330:
                fw.receive(host.encode(p.Estop(False)))
            if 400 <= n < 415:  # half a second without a command: the watchdog trips
                run(period)
                continue
            fw.receive(host.encode(p.MotorCommand.from_duty(duty)))
            run(period)
    return {"pressure_kpa": np.array(pressures),
            "output_sha256": np.array(hashlib.sha256(out).hexdigest())}


def record(path: str) -> None:
    arrays = {}
    for k in K_VARIANTS:
        for name, a in drive(rig_with_k(k)).items():
            arrays[f"k{k}_{name}"] = a
    np.savez_compressed(path, **arrays)


if __name__ == "__main__":
    record(sys.argv[1])
