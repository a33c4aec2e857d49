"""``mannequin bridge`` (the firmware bridge service) and ``mannequin vent`` (bring the rig to atmosphere)."""

from __future__ import annotations

import argparse
import sys
import time

import msgspec
import zenoh

from shared.config import RIG_HELP, load_rig
from shared.errors import MannequinError
from shared.keys import Keys
from shared.session import (ServiceAbsent, ServiceSession, add_zenoh_arguments, query_until_routed,
                            zenoh_config_from_args)
from shared.lifecycle import stop_on_signals, wait_until_stopped



def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mannequin bridge", description="The firmware bridge service: serial link, "
                                "PID loop, safety supervisor and its Zenoh face.")
    p.add_argument("--rig", metavar="FILE", help=RIG_HELP)
    p.add_argument("--port", help="serial port or pyserial URL (default the rig's [serial] port)")
    p.add_argument("--rate-hz", type=float, help="control rate, 1..1000 Hz (default the rig's [control] rate_hz)")
    add_zenoh_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    from .service import BridgeService, log_to_stdout

    args = build_parser().parse_args(argv)
    if args.rate_hz is not None and not 1.0 <= args.rate_hz <= 1000.0:
        print(f"mannequin bridge: --rate-hz {args.rate_hz:g} is outside 1..1000", file=sys.stderr)
        return 2
    try:
        rig = load_rig(args.rig)
        if args.port:
            rig = msgspec.structs.replace(rig, serial=msgspec.structs.replace(rig.serial, port=args.port))
        if args.rate_hz:
            rig = msgspec.structs.replace(rig, control=msgspec.structs.replace(rig.control, rate_hz=args.rate_hz))
        conf = zenoh_config_from_args(args, rig)
        session = ServiceSession("bridge", Keys(rig.name), conf)
    except MannequinError as exc:
        print(f"mannequin bridge: {exc}", file=sys.stderr)
        return 1
    log_to_stdout()
    stop = stop_on_signals()
    service = BridgeService(rig, session).start()
    # one write: the event log lines come from other threads on the same stream
    sys.stdout.write(f"mannequin bridge: ready, rig {rig.name}, port {rig.serial.port}, {rig.control.rate_hz:g} Hz, "
                     f"{rig.k} chambers\n")
    sys.stdout.flush()
    try:
        wait_until_stopped(stop)
    finally:
        service.close()
    return 0


# ----------------------------------------------------------------------------------------------------

def build_vent_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="mannequin vent",
        description="Bring every chamber of the rig to atmosphere, from any bridge mode (a fault included), "
                    "cancel the running job so that it does not pressurise the rig again, and wait until "
                    "the bridge reports every chamber vented.")
    p.add_argument("--rig", metavar="FILE", help=RIG_HELP)
    p.add_argument("--reason", default="operator request", help="why, for the bridge's log (default: %(default)s)")
    p.add_argument("--timeout", type=float, default=30.0,
                   help="seconds to wait for the bridge to answer and the chambers to vent (default %(default)s)")
    p.add_argument("--no-wait", action="store_true", help="return once the bridge accepted the vent")
    p.add_argument("--keep-job", action="store_true", help="do not cancel the optimizer's running job")
    add_zenoh_arguments(p)
    return p


PRESENCE_LISTEN_S = 1.0  # as `mannequin status` listens: then a vent nobody answers says no bridge is up


def send_vent(session, keys: Keys, req, deadline: float):
    """Send the vent until the bridge answers (a just-opened session may not have its routes yet); the
    bridge's reply, or None at the deadline. With no ``health/bridge`` token after PRESENCE_LISTEN_S of
    listening (``mannequin status``'s look) ServiceAbsent is raised at once: no bridge is up to vent."""
    from shared import messages as m
    from shared.session import services_present

    r = query_until_routed(session, keys.bridge_vent, m.encode(req), timeout_s=deadline - time.monotonic(),
                           retry_s=0.2, query_timeout_s=5.0,
                           present=lambda: "bridge" in services_present(session, keys, PRESENCE_LISTEN_S))
    if r is None:
        return None
    if r.ok is None:
        raise MannequinError(f"the bridge answered with an error: {r.err.payload.to_bytes().decode(errors='replace')}")
    return m.decode(r.ok.payload.to_bytes(), m.SetpointReply)


def _cancel_running_job(session, keys: Keys) -> str:
    from shared import messages as m
    from shared.session import ServiceAbsent, services_present

    try:
        r = query_until_routed(session, keys.optimizer_jobs, m.encode(m.JobStatusQuery()), timeout_s=2.0,
                               present=lambda: "optimizer" in services_present(session, keys, 1.0))
    except ServiceAbsent:  # no optimizer: no job to cancel
        return ""
    if r is None or r.ok is None:
        return ""
    reply = m.decode(r.ok.payload.to_bytes(), m.JobReply)
    if not (reply.ok and reply.job and reply.job.state in ("queued", "running", "paused")):
        return ""
    for c in session.get(keys.optimizer_jobs, payload=m.encode(m.JobCancel(job_id=reply.job.job_id)), timeout=5.0):
        return f"cancelled job {reply.job.job_id}" if c.ok is not None else ""
    return ""


def vent_main(argv: list[str] | None = None) -> int:
    from shared import messages as m
    from shared.errors import PayloadError

    prog = "mannequin vent"
    args = build_vent_parser().parse_args(argv)
    if not 0.5 <= args.timeout <= 3600:
        print(f"{prog}: --timeout {args.timeout:g} is outside 0.5..3600 s", file=sys.stderr)
        return 2
    try:
        rig = load_rig(args.rig)
        keys = Keys(rig.name)
        with ServiceSession("vent", keys, zenoh_config_from_args(args, rig)) as ss:
            z = ss.session

            states = z.declare_subscriber(keys.bridge_state, zenoh.handlers.RingChannel(1))  # the newest only
            events = z.declare_subscriber(keys.bridge_events, zenoh.handlers.FifoChannel(256))
            deadline = time.monotonic() + args.timeout
            try:
                reply = send_vent(z, keys, m.VentRequest(source="operator", reason=args.reason), deadline)
            except ServiceAbsent:
                print(f"{prog}: no bridge present on rig {rig.name!r} (no health/bridge token; is `mannequin up` "
                      "running, is --connect right?)", file=sys.stderr)
                return 1
            if reply is None:
                print(f"{prog}: no bridge answered on {keys.bridge_vent} within {args.timeout:g} s "
                      "(is `mannequin up` running?)", file=sys.stderr)
                return 1
            print(f"{prog}: accepted: {reply.reason}", flush=True)
            if not args.keep_job:
                note = _cancel_running_job(z, keys)
                if note:
                    print(f"{prog}: {note}", flush=True)
            if args.no_wait:
                return 0
            worst = None
            while time.monotonic() < deadline:
                if (sample := states.try_recv()) is not None:
                    try:
                        worst = max(abs(x) for x in m.decode(sample.payload.to_bytes(), m.BridgeState).measured_kpa)
                    except PayloadError:
                        pass
                sample = events.try_recv()
                if sample is None:
                    time.sleep(0.02)
                    continue
                try:
                    ev = m.decode(sample.payload.to_bytes(), m.Event)
                except PayloadError:
                    continue
                if ev.code == "vented":
                    print(f"{prog}: {ev.message}", flush=True)
                    return 0
                if ev.code in ("vent_limit", "vent_slow") or ev.kind == "fault":
                    print(f"{prog}: bridge: {ev.message}", flush=True)
            print(f"{prog}: not vented within {args.timeout:g} s (largest chamber pressure "
                  f"{'unknown' if worst is None else f'{worst:.2f} kPa'}); the bridge keeps venting", file=sys.stderr)
            return 1
    except MannequinError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 1
