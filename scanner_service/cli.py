"""``mannequin scanner``: run the scanner service on a rig (source, processing, scanner/cloud, captures)."""

from __future__ import annotations

import argparse
import sys

from shared.config import RIG_HELP, load_rig
from shared.errors import MannequinError
from shared.session import add_zenoh_arguments, zenoh_config_from_args
from shared.lifecycle import stop_on_signals, wait_until_stopped


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mannequin scanner", description=__doc__)
    p.add_argument("--rig", metavar="FILE", help=RIG_HELP)
    p.add_argument("--source", choices=["virtual", "replay", "watch", "realsense"],
                   help="override [scanner].source")
    p.add_argument("--replay", metavar="PATH", help="replay this folder or file (implies --source replay)")
    p.add_argument("--once", action="store_true", help="replay: play the files once instead of looping")
    p.add_argument("--watch", metavar="DIR", help="watch this folder (implies --source watch)")
    p.add_argument("--rate", type=float, metavar="HZ", help="override [scanner].rate_hz")
    add_zenoh_arguments(p)
    return p


def _rig_with_overrides(args):
    import msgspec

    rig = load_rig(args.rig)
    sc = rig.scanner
    changes = {}
    if args.replay:
        changes.update(source="replay", replay_path=args.replay, replay_files=[])
    if args.watch:
        changes.update(source="watch", watch_dir=args.watch)
    if args.source:
        changes["source"] = args.source
    if args.once:
        changes["replay_loop"] = False
    if args.rate is not None:
        if not (0 < args.rate <= 100):
            raise MannequinError(f"--rate {args.rate} is outside (0, 100] Hz")
        changes["rate_hz"] = args.rate
    if changes:
        # Paths given on the command line are relative to the current folder, not to the rig file.
        from pathlib import Path

        for key in ("replay_path", "watch_dir"):
            if key in changes:
                changes[key] = str(Path(changes[key]).resolve())
        rig = msgspec.structs.replace(rig, scanner=msgspec.structs.replace(sc, **changes))
    return rig


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        rig = _rig_with_overrides(args)
        conf = zenoh_config_from_args(args, rig)
        from .service import ScannerService

        service = ScannerService(rig, conf)
    except MannequinError as exc:
        print(f"mannequin scanner: {exc}", file=sys.stderr)
        return 1
    stop = stop_on_signals()
    try:
        service.start()
        print(f"mannequin scanner: ready, rig {rig.name}, source {service.source.description()}", flush=True)
        wait_until_stopped(stop)
    finally:
        service.close()
    return 0
