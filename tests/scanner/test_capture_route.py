"""A capture from a session that has no route to the scanner yet (real router, real in-process scanner service).

Not timing-sensitive, so outside tests/scanner/test_service.py (whose stream-rate tests run last, on one worker).
"""

from __future__ import annotations

import time

import pytest
import zenoh

from scanner_service import client
from shared.config import ZenohConfig, load_rig
from shared.geometry import bodies_dir, load_mesh, save_point_cloud
from shared.keys import Keys
from shared.session import make_zenoh_config
from simulation.virtual_scanner import VirtualScanner
from tests.scanner.helpers import write_rig

SCANNER = 'rate_hz = 5.0\nstall_s = 1.0\nretry_min_s = 0.2\nretry_max_s = 1.0\nmax_points = 20000\n'
VIRTUAL = "width_px = 240\nheight_px = 300\n"


def test_a_capture_asked_before_the_route_exists_waits_for_it(router, tmp_path, monkeypatch):
    """A just-opened peer session knows no queryable yet: Zenoh ends the query at once, unanswered (what
    scanner-calibrate and doctor met). The client asks again until the scanner is reached; with no scanner
    at all it names the missing service soon, not after the whole timeout."""
    from concurrent.futures import ThreadPoolExecutor

    from scanner_service.service import ScannerService
    from shared.errors import ServiceUnavailable

    scans = tmp_path / "scans"
    scans.mkdir()
    rig_path = write_rig(tmp_path / "rig.toml", "routetest", SCANNER + f'replay_path = "{scans}"\nsource = "replay"\n',
                         VIRTUAL)
    rig = load_rig(rig_path)
    mesh = load_mesh(bodies_dir() / "mannequin_base_roi.ply")
    save_point_cloud(scans / "scan_0.ply", VirtualScanner(rig.scanner).scan(mesh.vertices, mesh.triangles))
    keys = Keys(rig.name)
    conf = lambda: make_zenoh_config(ZenohConfig(connect=[router]))  # noqa: E731 (peer mode, as the rigs)

    with monkeypatch.context() as patch, zenoh.open(conf()) as s:
        patch.setattr(client, "FIRST_CONTACT_S", 2.0)  # the default 5 s, shorter for the test
        t0 = time.monotonic()
        with pytest.raises(ServiceUnavailable, match="no scanner service on rig 'routetest'"):
            client.capture(s, keys, timeout_s=20)
        # that sentence comes only from the presence check (after FIRST_CONTACT_S), never at the deadline: and
        # before the whole 20 s wait, however loaded the machine
        assert time.monotonic() - t0 < 20

    with zenoh.open(conf()) as s, ThreadPoolExecutor(1) as pool:
        asked = pool.submit(client.capture, s, keys, timeout_s=20)  # sent before any scanner exists
        service = ScannerService(rig, conf())
        try:
            service.start()
            reply = asked.result(40)
        finally:
            service.close()
    assert reply.ok and reply.frame is not None and reply.frame.source == "replay", reply.reason
