"""Test helper process: subscribes to scanner/cloud and prints one line per frame (seq, stamp, points, age).

``--hold-s S`` sleeps S seconds after each frame (a slow consumer; a RingChannel of one keeps only the
newest frame meanwhile, so the lines show whether old frames piled up anywhere).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time

import zenoh

from shared import messages as msg
from shared.config import ZenohConfig
from shared.errors import PayloadError
from shared.keys import Keys
from shared.session import ServiceSession, make_zenoh_config


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("endpoint")
    p.add_argument("--rig", default="sim")
    p.add_argument("--hold-s", type=float, default=0.0)
    p.add_argument("--name", default="cloud-sub")
    args = p.parse_args(argv)
    keys = Keys(args.rig)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with ServiceSession(args.name, keys, make_zenoh_config(ZenohConfig(connect=[args.endpoint]))) as s:
        sub = s.track(s.session.declare_subscriber(keys.scanner_cloud, zenoh.handlers.RingChannel(1)))
        print(f"{args.name} ready", flush=True)
        while not stop.is_set():
            sample = sub.try_recv()
            if sample is None:
                stop.wait(0.005)
                continue
            try:
                f = msg.decode(sample.payload.to_bytes(), msg.CloudFrame)
            except PayloadError as exc:
                print(f"bad frame: {exc}", flush=True)
                continue
            pts = f.points_np()
            z = float(pts[:, 2].mean()) if len(pts) else float("nan")
            age_ms = (time.time_ns() - f.stamp_ns) / 1e6
            print(f"frame seq={f.seq} stamp={f.stamp_ns} n={len(pts)} normals={f.normals is not None} "
                  f"frame_id={f.frame_id} source={f.source} zmean={z:.5f} age_ms={age_ms:.1f} mono={time.monotonic():.4f}",
                  flush=True)
            if args.hold_s:
                stop.wait(args.hold_s)
    return 0


if __name__ == "__main__":
    sys.exit(main())
