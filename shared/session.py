"""Zenoh sessions: config from a standard JSON5 file or localhost defaults, presence tokens, clean close.

Defaults work on one machine without multicast (unreliable in containers and on loopback): peers
connect to a router at ``tcp/127.0.0.1:7447`` (``mannequin router`` or the launcher runs it in-process)
and gossip to find each other. A Zenoh JSON5 file, when given, is used as it is.
"""

from __future__ import annotations

import argparse
import json
import threading
import time
from pathlib import Path
from typing import Callable, Iterable

import zenoh

from .config import RigConfig, ZenohConfig
from .errors import ConfigError, MannequinError, ServiceUnavailable
from .keys import Keys

DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"

# The largest message each service needs to receive (Zenoh drops larger ones before they are buffered,
# so a 16 MB payload thrown at the bridge costs it nothing). Sized from the message contracts: the bridge
# and the simulation take only small requests; the scanner takes the simulated skin (135 kB at the default
# 1500 nodes, under 2 MB at the 20,000 allowed); the optimizer takes inline target meshes and clouds;
# anything else (monitor, recorder, status) sees every key.
MIB = 1 << 20
MAX_MESSAGE_BYTES = {"bridge": 1 * MIB, "sim": 1 * MIB, "emulator": 1 * MIB, "scanner": 8 * MIB,
                     "optimizer": 256 * MIB}
DEFAULT_MAX_MESSAGE_BYTES = 256 * MIB


def make_zenoh_config(
    zc: ZenohConfig | None = None,
    *,
    config_file: str | Path | None = None,
    mode: str | None = None,
    connect: Iterable[str] | None = None,
    listen: Iterable[str] | None = None,
    base_dir: str | Path | None = None,
) -> zenoh.Config:
    """Build a ``zenoh.Config``: the JSON5 file if one is named, else the rig's fields, else defaults.

    Explicit ``mode``/``connect``/``listen`` arguments override what the file or the rig says.
    """
    zc = zc or ZenohConfig()
    path = config_file or zc.config
    if path:
        p = Path(path)
        if not p.is_absolute() and base_dir:
            p = Path(base_dir) / p
        try:
            conf = zenoh.Config.from_file(str(p))
        except Exception as exc:  # zenoh raises ZError with the parser's message
            raise ConfigError(f"{p}: not a usable Zenoh config: {exc}") from None
    else:
        conf = zenoh.Config()
        conf.insert_json5("scouting/multicast/enabled", "false")
        mode = mode or zc.mode
        connect = zc.connect if connect is None else connect
        listen = zc.listen if listen is None else listen
    try:
        if mode:
            conf.insert_json5("mode", json.dumps(mode))
        if connect is not None:
            conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
        if listen is not None:
            conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    except Exception as exc:
        raise ConfigError(f"Zenoh config: {exc}") from None
    return conf


def router_config(listen: Iterable[str] = (DEFAULT_ROUTER_ENDPOINT,)) -> zenoh.Config:
    """Config of an in-process router listening on ``listen`` (no multicast, connects to nothing)."""
    return make_zenoh_config(mode="router", connect=[], listen=list(listen))


def cap_message_size(conf: zenoh.Config, max_bytes: int) -> zenoh.Config:
    """Make ``conf`` drop received messages over ``max_bytes`` (keeps a smaller cap a config file sets)."""
    try:
        current = int(json.loads(conf.get_json("transport/link/rx/max_message_size")))
    except Exception:
        current = max_bytes
    conf.insert_json5("transport/link/rx/max_message_size", str(min(current, int(max_bytes))))
    return conf


def open_session(conf: zenoh.Config) -> zenoh.Session:
    """Open a session or raise MannequinError with Zenoh's reason (e.g. a port already in use).

    Every session (routers included) drops received messages over DEFAULT_MAX_MESSAGE_BYTES (Zenoh's own
    default is 1 GiB); a service's ServiceSession sets its own, smaller cap first.
    """
    try:
        cap_message_size(conf, DEFAULT_MAX_MESSAGE_BYTES)
    except Exception as exc:
        raise MannequinError(f"cannot open a Zenoh session: {exc}") from None
    try:
        return zenoh.open(conf)
    except Exception as exc:
        raise MannequinError(f"cannot open a Zenoh session: {exc}") from None


class ServiceSession:
    """A Zenoh session of one named service with its liveliness token ``health/<service>``.

    Use as a context manager; ``close()`` is idempotent and undeclares everything it declared.
    """

    def __init__(self, service: str, keys: Keys, conf: zenoh.Config):
        self.service = service
        self.keys = keys
        self.session = open_session(cap_message_size(conf, MAX_MESSAGE_BYTES.get(service, DEFAULT_MAX_MESSAGE_BYTES)))
        self._lock = threading.Lock()
        self._closed = False
        self._declared: list = []
        try:
            self.token = self.session.liveliness().declare_token(keys.health(service))
        except Exception:
            self.session.close()
            raise
        self._declared.append(self.token)

    def track(self, entity):
        """Remember a declared publisher/subscriber/queryable so close() undeclares it first."""
        self._declared.append(entity)
        return entity

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except Exception:  # already undeclared or session gone: nothing left to release
                pass
        self._declared.clear()
        self.session.close()

    def __enter__(self) -> "ServiceSession":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def services_present(session: zenoh.Session, keys: Keys, timeout_s: float = 1.0) -> list[str]:
    """Names of the services whose liveliness token of this rig is alive, sorted.

    Listens for ``timeout_s`` with a history subscriber instead of one liveliness query: a session
    opened a moment ago may not have its routes yet, and a query sent then comes back empty at once.
    """
    names: set[str] = set()
    sub = session.liveliness().declare_subscriber(keys.health_all, history=True)
    try:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            sample = sub.try_recv()
            if sample is None:
                time.sleep(0.01)
                continue
            try:
                name = keys.service_of_health_key(str(sample.key_expr))
            except ValueError:
                continue
            if sample.kind == zenoh.SampleKind.PUT:
                names.add(name)
            else:
                names.discard(name)
    finally:
        sub.undeclare()
    return sorted(names)


class ServiceAbsent(ServiceUnavailable):
    """``query_until_routed`` gave up early: its presence check found no service to answer."""


def query_until_routed(session: zenoh.Session, key: str, payload: bytes | None = None, *, timeout_s: float,
                       retry_s: float = 0.1, query_timeout_s: float | None = None,
                       present: Callable[[], bool] | None = None, present_after_s: float = 0.0,
                       congestion_control: zenoh.CongestionControl | None = None) -> zenoh.Reply | None:
    """The first reply to a query on ``key`` (ok or error, Zenoh's ``Timeout`` included), or None when no
    query got any reply within ``timeout_s``.

    In peer mode a session opened a moment ago may not have its route to a queryable yet: Zenoh then ends
    the query at once with no reply, and nothing reached the service. Such a query is sent again after
    ``retry_s`` until the deadline; a query that got a reply is not repeated. Each query may wait up to
    ``query_timeout_s`` (default: the time left), so a matched service has that long to answer.
    ``present`` (e.g. a look for the service's liveliness token, ``services_present``) is asked once, when
    no reply came within ``present_after_s``; False raises ServiceAbsent then, not at the deadline.
    """
    deadline = time.monotonic() + timeout_s
    present_at = time.monotonic() + present_after_s
    options = {} if congestion_control is None else {"congestion_control": congestion_control}
    while True:
        left = deadline - time.monotonic()
        wait_s = left if query_timeout_s is None else min(left, query_timeout_s)
        for reply in session.get(key, payload=payload, timeout=max(wait_s, 0.1), **options):
            return reply
        if present is not None and time.monotonic() >= present_at:
            if not present():
                raise ServiceAbsent(f"{key}: no service present to answer")
            present = None
        if time.monotonic() >= deadline:
            return None
        time.sleep(retry_s)


# ----------------------------------------------------------------------------------------------------
# command-line flags shared by every service

def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    """The Zenoh flags every service takes."""
    g = parser.add_argument_group("zenoh")
    g.add_argument("--zenoh-config", metavar="FILE", help="standard Zenoh JSON5 config file (wins over the rig's)")
    g.add_argument("--connect", metavar="ENDPOINT", action="append",
                   help=f"endpoint to connect to (repeatable; default from the rig, {DEFAULT_ROUTER_ENDPOINT})")
    g.add_argument("--listen", metavar="ENDPOINT", action="append", help="endpoint to listen on (repeatable)")
    g.add_argument("--mode", choices=["peer", "client", "router"], help="Zenoh mode (default from the rig: peer)")


def zenoh_config_from_args(args: argparse.Namespace, rig: RigConfig | None = None) -> zenoh.Config:
    """A ``zenoh.Config`` from the shared flags, falling back to the rig's ``[zenoh]`` table."""
    zc = rig.zenoh if rig is not None else ZenohConfig()
    return make_zenoh_config(
        zc,
        config_file=getattr(args, "zenoh_config", None),
        mode=getattr(args, "mode", None),
        connect=getattr(args, "connect", None),
        listen=getattr(args, "listen", None),
        base_dir=(rig.base_dir or None) if rig is not None else None,
    )
