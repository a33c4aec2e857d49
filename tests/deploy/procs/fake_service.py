"""A stand-in service for launcher tests: declares health/NAME, prints its ready line, optionally misbehaves.

It does what a real service does at the edges the launcher sees (liveliness token, ready line, exit 0
on SIGTERM) and can crash the first N times, ignore SIGTERM, or leave a grandchild process behind.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from shared.keys import Keys
from shared.lifecycle import SignalStop
from shared.session import ServiceSession, make_zenoh_config


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="fake_service")
    p.add_argument("name")
    p.add_argument("--connect", required=True)
    p.add_argument("--rig-name", default="sim")
    p.add_argument("--state", required=True, help="JSON-lines file: one record per start")
    p.add_argument("--crash-times", type=int, default=0, help="exit 3 on the first N starts")
    p.add_argument("--crash-after-s", type=float, default=0.0, help="how long to live before such a crash")
    p.add_argument("--ignore-term", action="store_true", help="ignore SIGTERM (the launcher must SIGKILL)")
    p.add_argument("--grandchild", action="store_true", help="start a long-lived child process of our own")
    p.add_argument("--chatter", type=int, default=0, help="print this many 100-byte lines once ready")
    p.add_argument("--stop-takes", type=float, default=0.0, help="seconds between SIGTERM and the exit")
    p.add_argument("--stopped", help="file to write the monotonic time of the exit into")
    args = p.parse_args(argv)

    state = Path(args.state)
    start_no = (len(state.read_text().splitlines()) if state.exists() else 0) + 1
    grandchild = None
    if args.grandchild:
        grandchild = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(3600)"])
    with state.open("a") as f:
        f.write(json.dumps({"start": start_no, "pid": os.getpid(), "t": time.monotonic(),
                            "grandchild": grandchild.pid if grandchild else None}) + "\n")

    stop = SignalStop()  # set from a signal handler: not a threading.Event (shared.lifecycle)
    signal.signal(signal.SIGTERM, signal.SIG_IGN if args.ignore_term else (lambda *_: stop.set()))
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    conf = make_zenoh_config(mode="client", connect=[args.connect], listen=[])
    with ServiceSession(args.name, Keys(args.rig_name), conf):
        if start_no <= args.crash_times:
            stop.wait(args.crash_after_s)
            print(f"{args.name}: crashing on purpose (start {start_no})", flush=True)
            os._exit(3)
        print(f"mannequin {args.name}: ready (start {start_no})", flush=True)
        for i in range(args.chatter):
            print(f"chatter {i:06d} " + "x" * 84, flush=True)
        if args.chatter:
            print("chatter done", flush=True)
        while not stop.wait(0.5):  # a timeout: the main thread must wake to run signal handlers
            pass
        time.sleep(args.stop_takes)  # a service finishing its work (the optimizer's job bringing the rig to rest)
    if args.stopped:
        Path(args.stopped).write_text(repr(time.monotonic()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
