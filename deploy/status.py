"""``mannequin status``: which services of a rig are present on the Zenoh network (liveliness)."""

from __future__ import annotations

import argparse
import sys

from shared.config import load_rig
from shared.errors import MannequinError
from shared.keys import Keys
from shared.session import (DEFAULT_ROUTER_ENDPOINT, ServiceSession, add_zenoh_arguments, open_session,
                            router_config, services_present, zenoh_config_from_args)

KNOWN_SERVICES = ("sim", "bridge", "scanner", "optimizer")


def build_parser(prog: str = "mannequin status") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=__doc__)
    p.add_argument("--rig", metavar="FILE", help="rig config (default deploy/rigs/sim.toml)")
    p.add_argument("--timeout", type=float, default=1.0, help="seconds to wait for liveliness replies")
    p.add_argument("--local-router", action="store_true",
                   help=f"also run a router in-process on {DEFAULT_ROUTER_ENDPOINT} (when none is running)")
    add_zenoh_arguments(p)
    return p


def report(names: list[str], rig: str, out=sys.stdout) -> None:
    print(f"rig {rig!r}: {len(names)} service(s) present", file=out)
    for service in sorted(set(KNOWN_SERVICES) | set(names)):
        mark = "up  " if service in names else "--  "
        print(f"  {mark}{service}", file=out)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    router = None
    try:
        rig = load_rig(args.rig)
        keys = Keys(rig.name)
        if args.local_router:
            router = open_session(router_config())
        with ServiceSession("status", keys, zenoh_config_from_args(args, rig)) as s:
            names = [n for n in services_present(s.session, keys, args.timeout) if n != "status"]
    except MannequinError as exc:
        print(f"mannequin status: {exc}", file=sys.stderr)
        return 1
    finally:
        if router is not None:
            router.close()
    report(names, rig.name)
    return 0
