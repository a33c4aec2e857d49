"""``mannequin status``: which services of a rig are present on the Zenoh network (liveliness).

Exits 0 when at least one service answered, 1 when none did (saying whether a Zenoh router answered,
which tells "no stack running" from "the stack is not reachable from here"), 2 on a bad argument.
"""

from __future__ import annotations

import argparse
import sys

from shared.config import RIG_HELP, load_rig
from shared.errors import MannequinError
from shared.keys import Keys
from shared.session import (DEFAULT_ROUTER_ENDPOINT, ServiceSession, add_zenoh_arguments, open_session,
                            query_until_routed, router_config, services_present, zenoh_config_from_args)

KNOWN_SERVICES = ("sim", "bridge", "scanner", "optimizer")
# what a present token without a status key is, in a word (a newcomer saw "up  launcher" unexplained)
ROLES = {"launcher": "mannequin up, supervising the services"}


def build_parser(prog: str = "mannequin status") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rig", metavar="FILE", help=RIG_HELP)
    p.add_argument("--timeout", type=_seconds, default=1.0, metavar="S",
                   help="seconds to wait for liveliness replies, 0.1..60")
    p.add_argument("--local-router", action="store_true",
                   help="also run a router in-process where the rig file's services connect (its first [zenoh] "
                        f"connect endpoint, {DEFAULT_ROUTER_ENDPOINT} in the bundled rigs), when none is running")
    add_zenoh_arguments(p)
    return p


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not 0.1 <= value <= 60:
        raise argparse.ArgumentTypeError(f"must be in 0.1..60 s, got {text}")
    return value


def _transient(name: str) -> bool:
    """Command-line clients (run, vent, status itself) hold a token for a moment: not services."""
    return name in ("status", "vent") or name.startswith("client-")


def _mm(x) -> str:
    return "n/a" if x is None else f"{x:.2f} mm"


STATUS_KEYS = {"sim": "sim_status", "bridge": "bridge_status", "scanner": "scanner_status",
               "optimizer": "optimizer_status"}


def scanner_line(info: dict) -> str:
    """The scanner's rate, what it skipped, the state of its source when it does not run, and its last error.

    The error is called the last, not an earlier one, also while the source runs: the scanner sets it while
    running too (a failed frame, a bad sim/surface, a corrupt file) and its status carries no time of it."""
    if info.get("watched") is False:  # the live cloud is processed only for a subscriber
        rate = f"{info.get('rate_hz', 0):g} Hz, live cloud idle (no subscriber; captures answered)"
    else:
        rate = f"{info.get('rate_achieved_hz', 0):.1f}/{info.get('rate_hz', 0):g} Hz"
    state = info.get("state", "")
    line = f"{info.get('source')} at {rate}" + ("" if state in ("running", "") else f", source {state}")
    if drops := info.get("drops", 0):
        line += f", {drops} frames skipped to keep up (a newer frame came before one was processed)"
    if last := info.get("last_error"):
        line += f", last error: {last}"
    return line


def health_line(service: str, info: dict) -> str:
    """One line of what matters most about a service, from its status reply."""
    if service == "bridge":
        faults = ", ".join(info.get("faults", {})) or "none"
        sp = info.get("setpoint_kpa") or []
        line = f"mode {info.get('mode')}, faults {faults}, setpoint {[round(x, 2) for x in sp]} kPa"
        return line + (f" ({info['waiting']})" if info.get("waiting") else "")
    if service == "scanner":
        return scanner_line(info)
    if service == "sim":
        tp = info.get("true_pressure_kpa") or []
        return f"true pressure {[round(x, 2) for x in tp]} kPa, {info.get('solves', 0)} skin solves"
    if service == "optimizer":
        job = info.get("job")
        if not job:
            return "idle"
        line = f"job {job['job_id']} {job['state']}, {job['actuations']} actuations"
        if job.get("mean_err_mm") is not None:
            line += f", mean error {_mm(job['mean_err_mm'])}"
        if job.get("message"):
            line += f" ({job['message']})"
        return line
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
        reply = query_until_routed(session, getattr(keys, attr), timeout_s=timeout_s)  # a new session's route race
        if reply is None or reply.ok is None:
            out[name] = "present, but its status query got no answer"
            continue
        try:
            out[name] = health_line(name, msg.decode(reply.ok.payload.to_bytes(), msg.ServiceStatus).info)
        except PayloadError as exc:
            out[name] = f"bad status reply: {exc}"
    return out


def report(names: list[str], rig: str, health: dict[str, str] | None = None, out=None,
           routers: int | None = None) -> None:
    health = health or {}
    out = out or sys.stdout
    where = "" if routers is None else (f", {routers} Zenoh router(s) answered" if routers else
                                        ", no Zenoh router answered (is `mannequin up` running, is --connect right?)")
    print(f"rig {rig!r}: {len(names)} service(s) present{where}", file=out)
    width = max(len(n) for n in set(KNOWN_SERVICES) | set(names))
    for service in sorted(set(KNOWN_SERVICES) | set(names)):
        mark = "up  " if service in names else "--  "
        line = f"  {mark}{service:<{width}}"
        if service in health:
            line += f"  {health[service]}"
        elif service in names and service in ROLES:
            line += f"  {ROLES[service]}"
        print(line.rstrip(), file=out)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    router = None
    try:
        rig = load_rig(args.rig)
        keys = Keys(rig.name)
        if args.local_router:
            from .launcher import rig_endpoint

            router = open_session(router_config([rig_endpoint(rig)]))
        with ServiceSession("status", keys, zenoh_config_from_args(args, rig)) as s:
            names = [n for n in services_present(s.session, keys, args.timeout) if not _transient(n)]
            health = service_health(s.session, keys, names, max(args.timeout, 2.0))
            routers = len(list(s.session.info.routers_zid()))
    except MannequinError as exc:
        print(f"mannequin status: {exc}", file=sys.stderr)
        return 1
    finally:
        if router is not None:
            router.close()
    report(names, rig.name, health, routers=routers)
    from optimizer_service.calibration.store import file_summary  # the model beside this rig file: age, errors, data

    for line in file_summary(rig, args.rig).splitlines():
        print(f"  {line}")
    if not names:
        print("mannequin status: no service answered; start the stack with `mannequin up`", file=sys.stderr)
        return 1
    return 0
