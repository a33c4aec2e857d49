"""Client side of the scanner service: ask for a capture or for the status (used by the optimizer and tests)."""

from __future__ import annotations

import time

import zenoh

from shared import messages as msg
from shared.errors import PayloadError, ServiceUnavailable
from shared.keys import Keys

# Extra time a querier waits beyond the capture's own timeout, for processing and transfer.
REPLY_MARGIN_S = 10.0


def capture(session: zenoh.Session, keys: Keys, after_ns: int | None = None, *, n_frames: int = 1,
            timeout_s: float = 10.0, fuse: str = "median") -> msg.CaptureReply:
    """A frame captured after ``after_ns`` (default: now), fused from ``n_frames``.

    Asked with congestion control BLOCK, so the (large) reply is not dropped under load. Raises
    ServiceUnavailable when no scanner answers; a scanner's refusal comes back as ``ok=False``.
    """
    request = msg.CaptureRequest(after_ns=time.time_ns() if after_ns is None else int(after_ns),
                                 n_frames=n_frames, timeout_s=timeout_s, fuse=fuse)
    return _ask(session, keys.scanner_capture, msg.encode(request), msg.CaptureReply, timeout_s + REPLY_MARGIN_S)


def status(session: zenoh.Session, keys: Keys, timeout_s: float = 5.0) -> msg.ServiceStatus:
    """The scanner's ServiceStatus (source, rate achieved, frames, drops, last error)."""
    return _ask(session, keys.scanner_status, None, msg.ServiceStatus, timeout_s)


def _ask(session, key: str, payload: bytes | None, type_, timeout_s: float):
    replies = session.get(key, payload=payload, timeout=timeout_s,
                          congestion_control=zenoh.CongestionControl.BLOCK)
    for reply in replies:
        if reply.ok is not None:
            try:
                return msg.decode(reply.ok.payload.to_bytes(), type_)
            except PayloadError:
                raise
        err = reply.err.payload.to_bytes().decode(errors="replace") if reply.err is not None else "?"
        raise ServiceUnavailable(f"{key}: error reply: {err}")
    raise ServiceUnavailable(f"{key}: no scanner answered within {timeout_s:g} s")
