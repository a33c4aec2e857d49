"""``mannequin sim``: the virtual rig process — emulated microcontroller on a pty, skin model, ``sim/surface``.

The emulator runs in a thread behind a real pty (the bridge opens it like hardware); each tick the
true chamber pressures drive the skin equilibrium and its settling lag, and the visible skin is
published on ``sim/surface`` for the scanner service's virtual source. ``sim/surface`` and
``sim/status`` also answer queries.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time

import numpy as np
import zenoh

from shared import messages as msg
from shared.config import RIG_HELP, load_rig
from shared.errors import MannequinError
from shared.keys import Keys
from shared.session import ServiceSession, add_zenoh_arguments, zenoh_config_from_args
from shared.units import now_ns
from shared.lifecycle import stop_on_signals

from .emulator import Emulator
from .openpneu_emulator import make_emulator
from .rig import VirtualWorld, WorldSnapshot


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mannequin sim", description=__doc__)
    p.add_argument("--rig", metavar="FILE", help=RIG_HELP)
    p.add_argument("--link", metavar="PATH", help="symlink to create at the pty (default: the rig's [serial] port)")
    p.add_argument("--time-scale", type=float,
                   help="speed-up of the skin's settling lag (default [simulation].time_scale)")
    p.add_argument("--emulator-time-scale", type=float,
                   help="speed-up of the pneumatics (default [emulator].time_scale)")
    add_zenoh_arguments(p)
    return p


def core_in_view(rig, model, margin_m: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """The part of the rigid core near the scanner's crop box (vertices, triangles re-indexed).

    A scanner sees the core wherever the skin patch does not cover it (e.g. beside the slim
    waist); without it the scan has no data there and the surface fit extrapolates.
    """
    v, t = (np.asarray(a) for a in model.core_mesh())
    lo = np.asarray(rig.scanner.crop_min_m) - margin_m
    hi = np.asarray(rig.scanner.crop_max_m) + margin_m
    keep = np.all((v[t] >= lo) & (v[t] <= hi), axis=(1, 2))
    t = t[keep]
    used, inverse = np.unique(t, return_inverse=True)
    return np.asarray(v[used], np.float64), inverse.reshape(t.shape).astype(np.int32)


def surface_message(seq: int, snap: WorldSnapshot, name: str,
                    core: tuple[np.ndarray, np.ndarray] | None = None) -> msg.SimSurface:
    """The visible surface: the skin, and the core where it shows (the skin is never inside the core)."""
    v, t = snap.vertices_m, np.asarray(snap.triangles, np.int32)
    if core is not None:
        v, t = np.vstack((v, core[0])), np.vstack((t, core[1] + len(snap.vertices_m)))
    mesh = msg.MeshData(vertices=msg.NDArray.from_numpy(v), triangles=msg.NDArray.from_numpy(t), name=name)
    # stamped when the shape held: while a re-solve is pending, at the moment the
    # pressures left the last equilibrium, so a capture "after" a settle never sees the shape from before it
    late_ns = int(max(snap.sim_time_s - snap.valid_s, 0.0) * 1e9) if np.isfinite(snap.valid_s) else 0
    return msg.SimSurface(seq=seq, stamp_ns=now_ns() - late_ns, mesh=mesh,
                          pressure_kpa=[float(x) for x in snap.pressure_kpa], settled=snap.settled)


class SimService:
    """Wires the emulator and the world to Zenoh; ``run()`` ticks until ``stop`` is set."""

    def __init__(self, rig, session: ServiceSession, emulator: Emulator, world: VirtualWorld):
        self.rig, self.ss, self.emu, self.world = rig, session, emulator, world
        self.keys = session.keys
        s = session.session
        self.pub = session.track(s.declare_publisher(self.keys.sim_surface,
                                                     congestion_control=zenoh.CongestionControl.DROP))
        self.q_surface = session.track(s.declare_queryable(self.keys.sim_surface))
        self.q_status = session.track(s.declare_queryable(self.keys.sim_status))
        self.seq = 0
        self.core = core_in_view(rig, world.model)
        self.last: msg.SimSurface | None = None
        self.overruns = 0

    def tick(self) -> None:
        snap = self.world.update(self.emu.true_pressures_kpa(), time.monotonic())
        self.last = surface_message(self.seq, snap, "skin+core", self.core)
        self.pub.put(msg.encode(self.last))
        self.seq += 1

    def answer_queries(self) -> None:
        # Queries come from FIFO channels on this thread: never reply from inside a Zenoh callback.
        while (q := self.q_surface.try_recv()) is not None:
            with q:
                if self.last is None:
                    q.reply_err(b"no surface yet")
                else:
                    q.reply(self.keys.sim_surface, msg.encode(self.last))
        while (q := self.q_status.try_recv()) is not None:
            with q:
                q.reply(self.keys.sim_status, msg.encode(self.status()))

    def status(self) -> msg.ServiceStatus:
        w = self.world
        return msg.ServiceStatus(service="sim", rig=self.rig.name, stamp_ns=now_ns(), info={
            "pty": self.emu.pty_path, "link": str(self.emu.link_path), "skin_nodes": int(w.model.n_nodes),
            "true_pressure_kpa": [float(x) for x in self.emu.true_pressures_kpa()],
            "solves": w.solves, "failed_solves": w.failed_solves, "last_solve_s": w.last_solve_s,
            "last_error": w.last_error, "surfaces": self.seq, "tick_overruns": self.overruns,
            "skin_time_scale": self.rig.simulation.time_scale, "emulator_time_scale": self.emu.time_scale,
            "emulator": self.emu.status()})

    def run(self, stop: threading.Event) -> None:
        period_s = 1.0 / self.rig.simulation.surface_rate_hz
        next_t = time.monotonic()
        while not stop.is_set():
            self.tick()
            self.answer_queries()
            next_t += period_s
            delay = next_t - time.monotonic()
            if delay < 0:  # a skin re-solve took longer than a period: skip ahead, do not burst
                self.overruns += 1
                next_t = time.monotonic()
                delay = 0.0
            stop.wait(delay)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    session = emu = world = None
    try:
        rig = load_rig(args.rig)
        if args.time_scale is not None:
            if not args.time_scale > 0:
                raise MannequinError(f"--time-scale must be > 0, got {args.time_scale}")
            import msgspec
            rig = msgspec.structs.replace(rig, simulation=msgspec.structs.replace(
                rig.simulation, time_scale=args.time_scale))
        world = VirtualWorld(rig, background=True)
        session = ServiceSession("sim", Keys(rig.name), zenoh_config_from_args(args, rig))
        emu = make_emulator(rig, link_path=args.link, time_scale=args.emulator_time_scale, realtime=True).start()
        service = SimService(rig, session, emu, world)
    except (MannequinError, OSError, ValueError) as exc:
        print(f"mannequin sim: {exc}", file=sys.stderr)
        if emu is not None:
            emu.stop()
        if world is not None:
            world.close()
        if session is not None:
            session.close()
        return 1
    stop = stop_on_signals()
    print(f"mannequin sim: ready, pty {emu.pty_path} linked at {emu.link_path}, {world.model.n_nodes} skin nodes, "
          f"{rig.k} chambers, skin lag x{rig.simulation.time_scale:g}, pneumatics x{emu.time_scale:g}", flush=True)
    try:
        service.run(stop)
    finally:
        emu.stop()
        world.close()
        session.close()
    return 0
