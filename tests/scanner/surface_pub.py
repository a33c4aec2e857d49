"""Test helper process: publishes a SimSurface of the bundled core mesh on sim/surface (stands in for `mannequin sim`).

``--shift-mm D`` moves the surface D mm along +z (towards the scanner) when the process gets SIGUSR1
(it prints the time), so a capture after that time must see the moved surface. ``--garbage N`` first publishes N undecodable
payloads (the scanner must reject them and keep going).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time

import numpy as np

from shared import messages as msg
from shared.config import ZenohConfig
from shared.geometry import bodies_dir, load_mesh
from shared.keys import Keys
from shared.session import ServiceSession, make_zenoh_config


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("endpoint")
    p.add_argument("--rig", default="sim")
    p.add_argument("--rate", type=float, default=20.0)
    p.add_argument("--shift-mm", type=float, default=0.0)
    p.add_argument("--garbage", type=int, default=0)
    args = p.parse_args(argv)
    mesh = load_mesh(bodies_dir() / "mannequin_base_roi.ply")
    keys = Keys(args.rig)
    stop = threading.Event()
    shift = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    signal.signal(signal.SIGUSR1, lambda *_: shift.set())
    with ServiceSession("surface-pub", keys, make_zenoh_config(ZenohConfig(connect=[args.endpoint]))) as s:
        pub = s.track(s.session.declare_publisher(keys.sim_surface))
        print("surface-pub ready", flush=True)
        seq = 0
        shifted = False
        while not stop.wait(1.0 / args.rate):
            if seq < args.garbage:
                pub.put(b"\x93not a surface")
                seq += 1
                continue
            now = time.time_ns()
            v = mesh.vertices
            if shift.is_set():
                v = v + np.array([0.0, 0.0, args.shift_mm * 1e-3])
                if not shifted:
                    print(f"surface-pub shifted at {now}", flush=True)
                    shifted = True
            m = msg.MeshData(vertices=msg.NDArray.from_numpy(v), triangles=msg.NDArray.from_numpy(mesh.triangles),
                             name="core")
            pub.put(msg.encode(msg.SimSurface(seq=seq, stamp_ns=now, mesh=m, pressure_kpa=[0.0] * 4)))
            seq += 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
