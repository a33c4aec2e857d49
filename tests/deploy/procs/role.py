"""A process playing one role on a lab network, for the access-control, TLS and namespace tests.

``listen``: the bridge's Zenoh face in miniature: a subscriber and a queryable on ``bridge/setpoint``
and a queryable on ``bridge/vent`` that print who sent what. ``command``: put a setpoint, then query
it, then ask for a vent, and print what came back.
The Zenoh config is one of deploy/zenoh/*.json5 with ``--set KEY=JSON5`` overrides (endpoints, users,
certificate paths), the way a lab machine would use it.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

import zenoh

from shared import messages
from shared.keys import Keys
from shared.lifecycle import SignalStop
from shared.session import ServiceSession, make_zenoh_config, services_present


def _config(args) -> zenoh.Config:
    conf = make_zenoh_config(config_file=args.config, connect=args.connect)
    for item in args.set or []:
        key, _, value = item.partition("=")
        conf.insert_json5(key, value)
    return conf


def listen(args, keys: Keys) -> int:
    stop = SignalStop()  # set from a signal handler: not a threading.Event (shared.lifecycle)
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    with ServiceSession(args.role, keys, _config(args)) as s:
        sub = s.track(s.session.declare_subscriber(keys.bridge_setpoint))
        qbl = s.track(s.session.declare_queryable(keys.bridge_setpoint))
        vent = s.track(s.session.declare_queryable(keys.bridge_vent))

        def puts():
            for sample in sub:
                req = messages.decode(sample.payload.to_bytes(), messages.SetpointRequest)
                print(f"put from={req.source} kpa={req.pressure_kpa}", flush=True)

        def queries():
            for query in qbl:
                with query:
                    req = messages.decode(query.payload.to_bytes(), messages.SetpointRequest)
                    print(f"query from={req.source} key={query.key_expr}", flush=True)
                    reply = messages.SetpointReply(accepted=True, request_id=req.request_id)
                    query.reply(keys.bridge_setpoint, messages.encode(reply))

        def vents():
            for query in vent:
                with query:
                    req = messages.decode(query.payload.to_bytes(), messages.VentRequest)
                    print(f"vent from={req.source}", flush=True)
                    query.reply(keys.bridge_vent, messages.encode(messages.SetpointReply(accepted=True)))

        for target in (puts, queries, vents):
            threading.Thread(target=target, daemon=True).start()
        print(f"mannequin {args.role}: ready", flush=True)
        while not stop.wait(0.5):  # a timeout: the main thread must wake to run signal handlers
            pass
    return 0


def command(args, keys: Keys) -> int:
    try:
        s = ServiceSession(args.role, keys, _config(args))
    except Exception as exc:
        print(f"connect failed: {exc}", flush=True)
        return 2
    with s:
        print("connected", flush=True)
        print(f"present={','.join(services_present(s.session, keys, 2.0))}", flush=True)
        kpa = [float(x) for x in args.kpa.split(",")]
        req = messages.SetpointRequest(pressure_kpa=kpa, source=args.role, request_id="r1")
        s.session.put(keys.bridge_setpoint, messages.encode(req))
        # a query travels the same link after the put: once it is answered (or refused), the router
        # has already routed (or dropped) the put
        for selector in (keys.bridge_setpoint, keys.all):
            replies = [r for r in s.session.get(selector, payload=messages.encode(req), timeout=3.0) if r.ok]
            print(f"query {selector.rsplit('/', 1)[-1]} replies={len(replies)}", flush=True)
            for r in replies:
                rep = messages.decode(r.ok.payload.to_bytes(), messages.SetpointReply)
                print(f"reply accepted={rep.accepted} reason={rep.reason!r}", flush=True)
        vent = messages.VentRequest(source=args.role, reason="acl test")
        replies = [r for r in s.session.get(keys.bridge_vent, payload=messages.encode(vent), timeout=3.0) if r.ok]
        print(f"query vent replies={len(replies)}", flush=True)
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="role")
    p.add_argument("action", choices=["listen", "command"])
    p.add_argument("role")
    p.add_argument("--config", required=True)
    p.add_argument("--connect", action="append")
    p.add_argument("--set", action="append", metavar="KEY=JSON5")
    p.add_argument("--rig-name", default="sim")
    p.add_argument("--kpa", default="1.0,2.0", help="setpoint to send, comma-separated kPa")
    args = p.parse_args(argv)
    keys = Keys(args.rig_name)
    return listen(args, keys) if args.action == "listen" else command(args, keys)


if __name__ == "__main__":
    sys.exit(main())
