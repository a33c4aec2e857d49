"""``mannequin bridge``: the firmware bridge service (serial link, PID loop, safety supervisor, Zenoh face)."""

from __future__ import annotations

import argparse
import sys

import msgspec

from shared.config import load_rig
from shared.errors import MannequinError
from shared.keys import Keys
from shared.session import ServiceSession, add_zenoh_arguments, zenoh_config_from_args
from shared.lifecycle import stop_on_signals, wait_until_stopped

from .service import BridgeService


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mannequin bridge", description=__doc__)
    p.add_argument("--rig", metavar="FILE", help="rig config (default deploy/rigs/sim.toml)")
    p.add_argument("--port", help="serial port or pyserial URL (overrides the rig's [serial] port)")
    p.add_argument("--rate-hz", type=float, help="control rate (overrides the rig's [control] rate_hz)")
    add_zenoh_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        rig = load_rig(args.rig)
        if args.port:
            rig = msgspec.structs.replace(rig, serial=msgspec.structs.replace(rig.serial, port=args.port))
        if args.rate_hz:
            if not 1.0 <= args.rate_hz <= 1000.0:
                raise MannequinError(f"--rate-hz {args.rate_hz} is outside 1..1000")
            rig = msgspec.structs.replace(rig, control=msgspec.structs.replace(rig.control, rate_hz=args.rate_hz))
        conf = zenoh_config_from_args(args, rig)
        session = ServiceSession("bridge", Keys(rig.name), conf)
    except MannequinError as exc:
        print(f"mannequin bridge: {exc}", file=sys.stderr)
        return 1
    stop = stop_on_signals()
    service = BridgeService(rig, session).start()
    print(f"mannequin bridge: ready, rig {rig.name}, port {rig.serial.port}, {rig.control.rate_hz:g} Hz, "
          f"{rig.k} chambers", flush=True)
    try:
        wait_until_stopped(stop)
    finally:
        service.close()
    return 0
