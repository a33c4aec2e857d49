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


STATUS_KEYS = {"sim": "sim_status", "bridge": "bridge_status", "scanner": "scanner_status",
               "optimizer": "optimizer_status"}


def health_line(service: str, info: dict) -> str:
    """One line of what matters most about a service, from its status reply."""
    if service == "bridge":
        faults = ", ".join(info.get("faults", {})) or "none"
        sp = info.get("setpoint_kpa") or []
        return f"mode {info.get('mode')}, faults {faults}, setpoint {[round(x, 2) for x in sp]} kPa"
    if service == "scanner":
        return (f"{info.get('source')} at {info.get('rate_achieved_hz', 0):.1f}/{info.get('rate_hz', 0):g} Hz, "
                f"drops {info.get('drops', 0)}" + (f", last error: {info['last_error']}" if info.get("last_error")
                                                     else ""))
    if service == "sim":
        tp = info.get("true_pressure_kpa") or []
        return f"true pressure {[round(x, 2) for x in tp]} kPa, {info.get('solves', 0)} skin solves"
    if service == "optimizer":
        job = info.get("job")
        if not job:
            return "idle"
        return f"job {job['job_id']} {job['state']}, {job['actuations']} actuations, mean error " \
               f"{job['mean_err_mm'] if job['mean_err_mm'] is None else round(job['mean_err_mm'], 2)} mm"
    return ""


def service_health(session, keys: Keys, names: list[str], timeout_s: float) -> dict[str, str]:
    """Ask each present service with a status key for its status; a silent one says so."""
    from shared import messages as msg
    from shared.errors import PayloadError

    out = {}
    for name in names:
        attr = STATUS_KEYS.get(name)
        if attr is None:
            continue
        replies = list(session.get(getattr(keys, attr), timeout=timeout_s))
        ok = [r.ok for r in replies if r.ok is not None]
        if not ok:
            out[name] = "present, but its status query got no answer"
            continue
        try:
            out[name] = health_line(name, msg.decode(ok[0].payload.to_bytes(), msg.ServiceStatus).info)
        except PayloadError as exc:
            out[name] = f"bad status reply: {exc}"
    return out


def report(names: list[str], rig: str, health: dict[str, str] | None = None, out=sys.stdout) -> None:
    health = health or {}
    print(f"rig {rig!r}: {len(names)} service(s) present", file=out)
    width = max(len(n) for n in set(KNOWN_SERVICES) | set(names))
    for service in sorted(set(KNOWN_SERVICES) | set(names)):
        mark = "up  " if service in names else "--  "
        line = f"  {mark}{service:<{width}}"
        if service in health:
            line += f"  {health[service]}"
        print(line.rstrip(), file=out)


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
            health = service_health(s.session, keys, names, max(args.timeout, 2.0))
    except MannequinError as exc:
        print(f"mannequin status: {exc}", file=sys.stderr)
        return 1
    finally:
        if router is not None:
            router.close()
    report(names, rig.name, health)
    return 0
