"""Client side of the scanner service: ask for a capture or for the status (used by the optimizer and tests)."""

from __future__ import annotations

import time

import zenoh

from shared import messages as msg
from shared.errors import MannequinError, ServiceUnavailable
from shared.keys import Keys
from shared.session import ServiceAbsent, query_until_routed, services_present

# Extra time a querier waits beyond the capture's own timeout, for processing and transfer.
REPLY_MARGIN_S = 10.0
# A query that finds no route comes back empty at once; an absent scanner is reported this soon.
FIRST_CONTACT_S = 5.0
ROUTE_RETRY_S = 0.1  # pause before asking again when the query found no queryable


def capture(session: zenoh.Session, keys: Keys, after_ns: int | None = None, *, n_frames: int = 1,
            timeout_s: float = 10.0, fuse: str = "median", requester: str = "",
            normals: bool = True) -> msg.CaptureReply:
    """A frame captured after ``after_ns`` (default: now), fused from ``n_frames``, with normals unless
    ``normals`` is False.

    Asked with congestion control BLOCK, so the (large) reply is not dropped under load. Raises
    MannequinError for a request the scanner would refuse (checked here, before anything is sent) and
    ServiceUnavailable when no scanner answers; a scanner's refusal comes back as ``ok=False``.
    """
    if not 0 < timeout_s <= msg.CAPTURE_TIMEOUT_MAX_S:
        raise MannequinError(f"capture timeout {timeout_s:g} s is outside (0, {msg.CAPTURE_TIMEOUT_MAX_S:g}] s "
                             "(the scanner refuses longer waits)")
    if not 1 <= n_frames <= 64:
        raise MannequinError(f"capture of {n_frames} frames is outside 1..64")
    request = msg.CaptureRequest(after_ns=time.time_ns() if after_ns is None else int(after_ns),
                                 n_frames=n_frames, timeout_s=timeout_s, fuse=fuse, requester=requester,
                                 normals=normals)
    return _ask(session, keys, keys.scanner_capture, msg.encode(request), msg.CaptureReply,
                timeout_s + REPLY_MARGIN_S)


def status(session: zenoh.Session, keys: Keys, timeout_s: float = 5.0) -> msg.ServiceStatus:
    """The scanner's ServiceStatus (source, rate achieved, frames, drops, last error)."""
    return _ask(session, keys, keys.scanner_status, None, msg.ServiceStatus, timeout_s)


def _ask(session, keys: Keys, key: str, payload: bytes | None, type_, timeout_s: float):
    """One reply of the scanner to a query on ``key``, within ``timeout_s``.

    A session opened a moment ago (peer mode) may not know the scanner's queryable yet, so an unanswered
    query is asked again (``query_until_routed``). An absent scanner (no health token) is reported after
    FIRST_CONTACT_S, not at the end.
    """
    try:
        reply = query_until_routed(session, key, payload, timeout_s=timeout_s, retry_s=ROUTE_RETRY_S,
                                   congestion_control=zenoh.CongestionControl.BLOCK,
                                   present=lambda: "scanner" in services_present(session, keys, 1.0),
                                   present_after_s=min(FIRST_CONTACT_S - 1.0, timeout_s / 2))
    except ServiceAbsent:
        raise ServiceUnavailable(f"no scanner service on rig {keys.rig!r} (no health/scanner token): "
                                 "start it (mannequin up, or mannequin scanner)") from None
    if reply is None:
        raise ServiceUnavailable(f"{key}: the scanner is present but no query sent within {timeout_s:g} s got "
                                 "a reply (no route to its queryable yet, or its replies were lost)")
    if reply.ok is not None:
        return msg.decode(reply.ok.payload.to_bytes(), type_)
    err = reply.err.payload.to_bytes().decode(errors="replace") if reply.err is not None else "?"
    if err.strip().lower() == "timeout":
        raise ServiceUnavailable(f"{key}: the scanner received the query but gave no reply within "
                                 f"{timeout_s:g} s")
    raise ServiceUnavailable(f"{key}: error reply: {err}")
