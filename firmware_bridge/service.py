"""The bridge's Zenoh face: bridge/state and bridge/events out, setpoint/estop/vent/status queries in.

Queries and estop puts arrive on FIFO channels and are served on our own threads (never inside a
Zenoh callback). Every malformed payload gets one clear error — in the reply and as an Event — is
counted, and the control loop keeps running. Every event is also a line of the bridge's log (stdout).

The service watches the liveliness tokens of the rig: a setpoint's ``source`` names its sender's token
(``health/<source>``), and when the sender of the setpoint in force loses it (it crashed or its machine
left the network), or never shows one, the bridge vents the rig instead of holding the last pressures
(``owner.py`` has the rule).
"""

from __future__ import annotations

import logging
import queue
import sys
import threading
import time

import zenoh

from shared import messages as m
from shared.config import RigConfig
from shared.errors import PayloadError
from shared.session import ServiceSession

from .bridge import SERVICE, Bridge
from .owner import OWNER_GRACE_S, Owners, refusal

log = logging.getLogger("mannequin.bridge")


def log_to_stdout() -> None:
    """Bridge events as timestamped lines on stdout (the launcher keeps them in bridge.log)."""
    if not log.handlers:
        handler = logging.StreamHandler(sys.stdout)
        handler.setFormatter(logging.Formatter("%(asctime)s bridge %(levelname)s %(message)s"))
        log.addHandler(handler)
        log.setLevel(logging.INFO)
        log.propagate = False


OWNER_CHECK_S = 0.1  # between liveliness changes, the owner of the setpoint in force is checked this often

_LEVELS = {"debug": logging.DEBUG, "info": logging.INFO, "warning": logging.WARNING, "error": logging.ERROR,
           "critical": logging.CRITICAL}


class BridgeService:
    """A running Bridge with its Zenoh declarations; ``close()`` stops the motors and the session."""

    def __init__(self, rig: RigConfig, session: ServiceSession, bridge: Bridge | None = None):
        self.rig = rig
        self.ss = session
        keys = session.keys
        z = session.session
        self._state_pub = session.track(z.declare_publisher(keys.bridge_state,
                                                            congestion_control=zenoh.CongestionControl.DROP))
        self._event_pub = session.track(z.declare_publisher(keys.bridge_events,
                                                            congestion_control=zenoh.CongestionControl.BLOCK))
        self._events_lock = threading.Lock()
        self.bridge = bridge or Bridge(rig)
        self.bridge.on_state = self._publish_state
        self.bridge.on_event = self._publish_event
        self._threads: list[threading.Thread] = []
        self._closing = False
        self._last_failure: dict[str, str] = {}
        handlers = [
            (keys.bridge_setpoint, self._on_setpoint),
            (keys.bridge_estop, self._on_estop_query),
            (keys.bridge_status, self._on_status),
            (keys.bridge_vent, self._on_vent),
        ]
        self._queryables = [session.track(z.declare_queryable(k, zenoh.handlers.FifoChannel(64)))
                            for k, _ in handlers]
        self._estop_sub = session.track(z.declare_subscriber(keys.bridge_estop, zenoh.handlers.FifoChannel(64)))
        for q, (_, fn) in zip(self._queryables, handlers):
            self._spawn(self._serve_queries, q, fn)
        self._spawn(self._serve_estop_puts)
        self.owners = Owners(OWNER_GRACE_S)
        self._token_changes: queue.SimpleQueue = queue.SimpleQueue()  # the callback only queues (no Zenoh calls)
        self._tokens = session.track(z.liveliness().declare_subscriber(keys.health_all, self._token_changes.put,
                                                                       history=True))
        self._spawn(self._watch_liveliness)

    def _spawn(self, target, *args) -> None:
        t = threading.Thread(target=target, args=args, daemon=True, name=f"bridge-{target.__name__}")
        t.start()
        self._threads.append(t)

    def start(self) -> "BridgeService":
        self.bridge.start()
        return self

    def close(self) -> None:
        self._closing = True
        self.bridge.stop()
        self.ss.close()  # undeclares the queryables: their channels end and the threads return
        for t in self._threads:
            t.join(2)

    def _failed(self, what: str, exc: BaseException) -> None:
        """Log a Zenoh call that failed, unless the session is closing (then it is expected); once per run."""
        text = f"{type(exc).__name__}: {exc}"
        if not self._closing and self._last_failure.get(what) != text:
            self._last_failure[what] = text
            log.warning("%s failed: %s", what, text)

    # -- out ----------------------------------------------------------------------------------------
    def _publish_state(self, state: m.BridgeState) -> None:
        try:
            self._state_pub.put(m.encode(state))
            self._last_failure.pop("bridge/state put", None)
        except Exception as exc:  # the loop must keep ticking (and keep the rig safe) whatever Zenoh does
            self._failed("bridge/state put", exc)

    def _publish_event(self, event: m.Event) -> None:
        log.log(_LEVELS.get(event.severity, logging.INFO), "%s %s: %s", event.kind, event.code, event.message)
        try:
            with self._events_lock:
                self._event_pub.put(m.encode(event))
        except Exception as exc:  # logged above in any case
            self._failed("bridge/events put", exc)

    # -- in -----------------------------------------------------------------------------------------
    def _serve_queries(self, queryable, fn) -> None:
        try:
            for query in queryable:
                with query:  # leaving the block finalises the query: the querier stops waiting
                    try:
                        reply = fn(query)
                    except Exception as exc:  # a bug in one request must not take the service down
                        log.exception("%s: internal error on %s", fn.__name__, query.key_expr)
                        reply = None
                        try:
                            query.reply_err(f"internal error: {exc!r}".encode())
                        except Exception as reply_exc:
                            self._failed(f"{fn.__name__} error reply", reply_exc)
                    if reply is not None:
                        try:
                            query.reply(query.key_expr, m.encode(reply))
                        except Exception as exc:
                            self._failed(f"{fn.__name__} reply", exc)
        except Exception as exc:  # the channel ends when close() undeclares it
            self._failed(f"{fn.__name__} queries", exc)

    def _payload(self, query) -> bytes:
        return b"" if query.payload is None else query.payload.to_bytes()

    def _on_setpoint(self, query) -> m.SetpointReply:
        try:
            req = m.decode(self._payload(query), m.SetpointRequest)
        except PayloadError as exc:
            self.bridge.count_bad_payload("bridge/setpoint", str(exc))
            return m.SetpointReply(accepted=False, reason=str(exc))
        if why := refusal(req.source, self.ss.keys):
            ok, reason, sp = False, why, []
        else:
            ok, reason, sp = self.bridge.request_setpoint(req.pressure_kpa, req.source)
        if not ok:
            self._publish_event(m.Event(stamp_ns=time.time_ns(), service=SERVICE, kind="rejected",
                                        code="setpoint_rejected", message=m.bounded_text(f"from {req.source or '?'}: "
                                                                                         f"{reason}"),
                                        severity="warning"))
        elif req.source not in self.owners.present:  # taken: its token may still be on its way
            reason = (f"accepted, but no liveliness token health/{req.source} is present: the rig is vented unless "
                      f"it appears within {OWNER_GRACE_S:g} s")
            self._publish_event(m.Event(stamp_ns=time.time_ns(), service=SERVICE, kind="warning", code="owner_unseen",
                                        message=reason, severity="warning"))
        return m.SetpointReply(accepted=ok, reason=reason, request_id=req.request_id, setpoint_kpa=sp)

    def _estop(self, payload: bytes, where: str) -> m.EstopReply:
        try:
            req = m.decode(payload, m.EstopRequest) if payload else m.EstopRequest()
        except PayloadError as exc:
            self.bridge.count_bad_payload(where, str(exc))
            return m.EstopReply(engaged=self.bridge.supervisor.estop, ok=False, reason=str(exc))
        ok, engaged, reason = self.bridge.request_estop(req.action, req.source, req.reason)
        return m.EstopReply(engaged=engaged, ok=ok, reason=reason)

    def _on_estop_query(self, query) -> m.EstopReply:
        return self._estop(self._payload(query), "bridge/estop query")

    def _serve_estop_puts(self) -> None:
        try:
            for sample in self._estop_sub:
                self._estop(sample.payload.to_bytes(), "bridge/estop put")
        except Exception as exc:  # the channel ends when close() undeclares it
            self._failed("bridge/estop puts", exc)

    def _on_vent(self, query) -> m.SetpointReply:
        payload = self._payload(query)
        try:
            req = m.decode(payload, m.VentRequest) if payload else m.VentRequest()
        except PayloadError as exc:
            # a vent is never refused for its wording: the rig is vented and the bad payload reported
            self.bridge.count_bad_payload("bridge/vent", str(exc))
            req = m.VentRequest(reason="request did not decode")
        ok, note = self.bridge.request_vent(req.source, req.reason)
        return m.SetpointReply(accepted=ok, reason=note, setpoint_kpa=[0.0] * self.rig.k)

    # -- presence -----------------------------------------------------------------------------------
    def _watch_liveliness(self) -> None:
        """Token changes in, and a vent when the owner of the setpoint in force is not present (owner.py)."""
        while not self._closing:
            try:
                sample = self._token_changes.get(timeout=OWNER_CHECK_S)
            except queue.Empty:
                sample = None
            try:
                if sample is not None:
                    try:
                        name = self.ss.keys.service_of_health_key(str(sample.key_expr))
                    except ValueError:
                        continue
                    self.owners.token(name, sample.kind == zenoh.SampleKind.PUT)
                self.check_owner()
            except Exception as exc:  # a bug here must not end the watch: said once, and it carries on
                self._failed("the watch of the setpoint owner's liveliness", exc)

    def check_owner(self) -> None:
        """Vent if the sender of the setpoint in force lost its liveliness token, or never showed one."""
        b = self.bridge
        owner = b.setpoint_source
        why = self.owners.check(owner, time.monotonic())
        if why:
            b.request_vent(SERVICE, f"{why} while its setpoint {[round(float(x), 2) for x in b.setpoint]} kPa "
                                    "was in force")

    def _on_status(self, query) -> m.ServiceStatus:
        info = self.bridge.status()
        info["rig_file_chambers"] = [{"name": c.name, "channel": c.channel, "min_kpa": c.min_kpa,
                                      "max_kpa": c.max_kpa, "hard_max_kpa": c.hard_max_kpa}
                                     for c in self.rig.chambers]
        info["safety"] = {"firmware_watchdog_ms": self.rig.safety.firmware_watchdog_ms,
                          "stale_report_s": self.rig.safety.stale_report_s,
                          "crc_storm_per_s": self.rig.safety.crc_storm_per_s}
        return m.ServiceStatus(service=SERVICE, rig=self.rig.name, stamp_ns=time.time_ns(), info=info)
