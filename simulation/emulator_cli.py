"""``mannequin emulator``: only the microcontroller emulator, on a pty linked at the rig's serial port path.

Our firmware, or an OpenPneu board when the rig says ``[serial] device = "openpneu"``.
"""

from __future__ import annotations

import argparse
import sys

from shared.config import RIG_HELP, load_rig
from shared.errors import MannequinError
from shared.keys import Keys
from shared.session import ServiceSession, add_zenoh_arguments, zenoh_config_from_args
from shared.lifecycle import stop_on_signals, wait_until_stopped

from .openpneu_emulator import make_emulator


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mannequin emulator", description=__doc__)
    p.add_argument("--rig", metavar="FILE", help=RIG_HELP)
    p.add_argument("--link", metavar="PATH", help="symlink to create at the pty (default: the rig's [serial] port)")
    p.add_argument("--time-scale", type=float, help="simulated seconds per wall second (default from the rig)")
    p.add_argument("--seed", type=int, help="random seed (default from the rig)")
    p.add_argument("--corrupt", type=float, default=0.0, metavar="RATE",
                   help="flip a bit in each transmitted byte with this probability (noisy line)")
    p.add_argument("--no-zenoh", action="store_true", help="do not join Zenoh (no health token)")
    add_zenoh_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    session = None
    try:
        rig = load_rig(args.rig)
        if args.time_scale is not None and not 0 < args.time_scale <= 100:
            raise MannequinError(f"--time-scale {args.time_scale} is outside (0, 100]")
        if not 0.0 <= args.corrupt <= 1.0:
            raise MannequinError(f"--corrupt {args.corrupt} is outside [0, 1]")
        if not args.no_zenoh:
            session = ServiceSession("emulator", Keys(rig.name), zenoh_config_from_args(args, rig))
        emu = make_emulator(rig, link_path=args.link, time_scale=args.time_scale, seed=args.seed)
        emu.corrupt_bytes(args.corrupt)
        emu.start()
    except (MannequinError, OSError) as exc:
        print(f"mannequin emulator: {exc}", file=sys.stderr)
        if session is not None:
            session.close()
        return 1
    stop = stop_on_signals()
    print(f"mannequin emulator: ready, pty {emu.pty_path} linked at {emu.link_path}, {rig.k} channels, "
          f"time scale {emu.time_scale:g}", flush=True)
    try:
        wait_until_stopped(stop)
    finally:
        emu.stop()
        if session is not None:
            session.close()
    return 0
