"""The scanner service end to end: real processes (router, scanner, surface publisher, subscribers) over Zenoh."""

from __future__ import annotations

import re
import signal
import threading
import time

import numpy as np
import pytest
import zenoh

from scanner_service import client
from scanner_service.processing import view_cloud
from scanner_service.service import LIVE_VOXEL_M, live_budget
from shared import messages as msg
from shared.config import ZenohConfig, load_rig
from shared.geometry import bodies_dir, load_mesh, load_point_cloud, save_point_cloud
from shared.keys import Keys
from shared.session import make_zenoh_config
from simulation.virtual_scanner import VirtualScanner
from tests.scanner.helpers import write_rig
from tests.support import PYTHON, Proc, mannequin, wait_until

RIG = "scantest"
JOB_GAP_S = 5.0  # between two captures of a job an actuation settles for seconds
RATE_HZ = 5.0
LINE = re.compile(r"frame seq=(\d+) stamp=(\d+) n=(\d+) normals=(\w+) frame_id=(\w+) source=(\w+) "
                  r"zmean=(\S+) age_ms=(\S+) mono=(\S+)")
SCANNER = f'rate_hz = {RATE_HZ}\nstall_s = 1.0\nretry_min_s = 0.2\nretry_max_s = 1.0\nmax_points = 20000\n'
VIRTUAL = "width_px = 240\nheight_px = 300\n"


@pytest.fixture
def session(router):
    s = zenoh.open(make_zenoh_config(ZenohConfig(connect=[router])))
    yield s
    s.close()


class EventLog:
    """Events on scanner/events, collected by a callback that only appends (no Zenoh inside)."""

    def __init__(self, session, keys):
        self.events: list[msg.Event] = []
        self._lock = threading.Lock()
        self.sub = session.declare_subscriber(keys.scanner_events, self._on)

    def _on(self, sample):
        ev = msg.decode(sample.payload.to_bytes(), msg.Event)
        with self._lock:
            self.events.append(ev)

    def find(self, code: str, text: str = ""):
        with self._lock:
            return [e for e in self.events if e.code == code and text in e.message]


def frames_of(proc: Proc) -> list[dict]:
    out = []
    for m in LINE.finditer(proc.output):
        seq, stamp, n, normals, frame_id, source, zmean, age, mono = m.groups()
        out.append(dict(seq=int(seq), stamp=int(stamp), n=int(n), normals=normals == "True", frame_id=frame_id,
                        source=source, zmean=float(zmean), age_ms=float(age), mono=float(mono)))
    return out


def rate_of(frames: list[dict]) -> float:
    """Frames per second received over the given frames."""
    return (len(frames) - 1) / (frames[-1]["mono"] - frames[0]["mono"])


def assert_paced(session, keys, sub: Proc, n: int = 10) -> list[dict]:
    """The stream keeps its rate's clock over the next ``n`` frames at ``sub``; returns those frames.

    What a loaded machine cannot change: frames come no faster than ``rate_hz``, and every tick of the
    rate is accounted for, published or counted as a drop (a tick the source skipped when late, a frame
    the processing had no time for) or as unwatched. How many of the ticks become frames on a busy
    2-core machine is a figure for bench/scanner.py, not a pass condition."""
    first = client.status(session, keys)
    seen = len(frames_of(sub))
    wait_until(lambda: len(frames_of(sub)) >= seen + n, 60, f"{n} more clouds at the subscriber")
    last = client.status(session, keys)
    frames = frames_of(sub)[seen:]
    assert rate_of(frames) <= RATE_HZ * 1.25, frames
    ticks = sum(last.info[c] - first.info[c] for c in ("published", "drops", "idle_ticks", "unwatched"))
    window_s = (last.stamp_ns - first.stamp_ns) / 1e9  # the service's clock when it read its counters
    # a frame in the processing at either end, and the skip count updated at the next frame: 3 ticks
    assert ticks == pytest.approx(RATE_HZ * window_s, abs=3), (first.info, last.info, window_s)
    return frames


def start(args, name, tmp_path, ready):
    p = Proc(args, name, tmp_path)
    p.wait_for(ready, 40)
    return p


def live_zmean(points_scanner_m, rig) -> float:
    """Mean z of a raw frame as the service's live cloud shows it (the same processing)."""
    cfg = rig.scanner
    return float(view_cloud(points_scanner_m, cfg, voxel_m=LIVE_VOXEL_M, max_points=live_budget(cfg.max_points))
                 .points[:, 2].mean())


def expected_zmean(rig_path) -> float:
    """Mean z of the core as the scanner service should publish it (same scanner, same processing)."""
    rig = load_rig(rig_path)
    mesh = load_mesh(bodies_dir() / "mannequin_base_roi.ply")
    return live_zmean(VirtualScanner(rig.scanner).scan_mesh(mesh), rig)


def test_virtual_source_end_to_end(router, session, tmp_path):
    rig = write_rig(tmp_path / "rig.toml", RIG, SCANNER, VIRTUAL)
    keys = Keys(RIG)
    events = EventLog(session, keys)
    procs = []
    try:
        scanner = start(mannequin("scanner", "--rig", str(rig), "--connect", router), "scanner", tmp_path,
                        r"mannequin scanner: ready")
        procs.append(scanner)
        # no surface yet: reported on events and in status, and the service keeps answering
        wait_until(lambda: len(events.find("source_failed", "no surface")) >= 2, 15, "two 'no surface' events")
        fails = events.find("source_failed", "no surface")
        assert (fails[1].stamp_ns - fails[0].stamp_ns) / 1e9 >= 1.0  # each attempt waits stall_s for a surface
        st = client.status(session, keys)
        assert st.info["source"] == "virtual" and st.info["frames"] == 0 and "no surface" in st.info["last_error"]

        pub = start([PYTHON, "-m", "tests.scanner.surface_pub", router, "--rig", RIG, "--garbage", "40"],
                    "surface_pub", tmp_path, "surface-pub ready")
        procs.append(pub)
        sub = start([PYTHON, "-m", "tests.scanner.cloud_sub", router, "--rig", RIG], "cloud_sub", tmp_path,
                    "cloud-sub ready")
        procs.append(sub)
        wait_until(lambda: len(frames_of(sub)) >= 2, 30, "clouds at the subscriber")
        frames = assert_paced(session, keys, sub)
        # the garbage surfaces were rejected with a reason naming the message, and did not stop the service
        bad = events.find("bad_surface")
        assert bad and "SimSurface" in bad[0].message and bad[0].kind == "rejected"
        zmean = expected_zmean(rig)
        for f in frames:
            assert f["frame_id"] == "mannequin" and f["source"] == "virtual" and f["normals"]
            assert 5_000 < f["n"] <= 20_000
            assert f["zmean"] == pytest.approx(zmean, abs=0.001)  # the core, seen through noise
        seqs = [f["seq"] for f in frames]
        assert seqs == sorted(seqs)
        st = client.status(session, keys).info
        assert st["state"] == "running" and st["published"] >= 12
        assert 0 < st["rate_achieved_hz"] <= RATE_HZ * 1.25
        assert {"drops", "frames", "last_error", "description"} <= set(st)
        assert scanner.stop() == 0, scanner.output
    finally:
        events.sub.undeclare()
        for p in reversed(procs):
            p.stop()


def depth_change_m(before: np.ndarray, after: np.ndarray) -> float:
    """Median z change at the same (x, y) over the middle of the body (nearest neighbour in x, y)."""
    from scipy.spatial import cKDTree

    mid = after[(np.abs(after[:, 0]) < 0.06) & (np.abs(after[:, 1] - 0.06) < 0.06)]
    _, i = cKDTree(before[:, :2]).query(mid[:, :2])
    return float(np.median(mid[:, 2] - before[i, 2]))


def test_capture_after_time_fusion_timeout_and_bad_requests(router, session, tmp_path):
    rig = write_rig(tmp_path / "rig.toml", RIG, SCANNER, VIRTUAL)
    keys = Keys(RIG)
    procs = []
    try:
        pub = start([PYTHON, "-m", "tests.scanner.surface_pub", router, "--rig", RIG, "--shift-mm", "10"],
                    "surface_pub", tmp_path, "surface-pub ready")
        procs.append(pub)
        scanner = start(mannequin("scanner", "--rig", str(rig), "--connect", router), "scanner", tmp_path,
                        r"mannequin scanner: ready")
        procs.append(scanner)
        first = client.capture(session, keys, timeout_s=20)
        assert first.ok, first.reason

        # a capture asked now for a time in the future waits for it
        future_ns = time.time_ns() + 1_500_000_000
        r = client.capture(session, keys, future_ns, timeout_s=10)
        assert r.ok, r.reason
        assert r.frame.stamp_ns > future_ns and time.time_ns() > future_ns

        # move the surface 10 mm towards the scanner: a capture after that moment sees it moved
        pub.signal(signal.SIGUSR1)
        shifted_ns = int(pub.wait_for(r"surface-pub shifted at (\d+)", 10).group(1))
        r = client.capture(session, keys, shifted_ns, n_frames=3, timeout_s=10)
        assert r.ok, r.reason
        assert r.frame.fused_from == 3 and r.frame.stamp_ns > shifted_ns and r.frame.frame_id == "mannequin"
        assert r.frame.normals is not None and r.frame.normals.shape == r.frame.points.shape
        assert depth_change_m(first.frame.points_np(), r.frame.points_np()) == pytest.approx(0.010, abs=0.0005)
        # a client that does not read normals can go without them
        bare = client.capture(session, keys, shifted_ns, n_frames=3, timeout_s=10, normals=False)
        assert bare.ok and bare.frame.normals is None and bare.frame.fused_from == 3, bare.reason
        assert depth_change_m(first.frame.points_np(), bare.frame.points_np()) == pytest.approx(0.010, abs=0.0005)

        # nothing after the requested time within the timeout: a clear refusal, quickly
        t0 = time.monotonic()
        r = client.capture(session, keys, time.time_ns() + 2 * 10**9, timeout_s=0.5)
        assert not r.ok and "within 0.5 s" in r.reason and r.frame is None
        assert time.monotonic() - t0 < 5

        # nonsense fields are rejected with a reason naming the field (validation runs on decode)
        for payload, field in [(msg.encode(msg.CaptureRequest(after_ns=0, n_frames=0)), "n_frames"),
                               (msg.encode(msg.CaptureRequest(after_ns=0, timeout_s=-1.0)), "timeout_s"),
                               (msg.encode(msg.CaptureRequest(after_ns=0, fuse="max")), "fuse"),
                               (b"\xc1garbage", "does not decode")]:
            replies = list(session.get(keys.scanner_capture, payload=payload, timeout=10))
            reply = msg.decode(replies[0].ok.payload.to_bytes(), msg.CaptureReply)
            assert not reply.ok and field in reply.reason, reply.reason
        st = client.status(session, keys).info
        assert st["captures_ok"] == 4 and st["captures_failed"] == 5
        assert client.capture(session, keys, timeout_s=10).ok  # still serving

        # nobody watches the live cloud: once the capture is served the source stops rendering, well before
        # a job's next capture (the actuation settles in between)
        idle = client.status(session, keys).info["idle_ticks"]
        wait_until(lambda: client.status(session, keys).info["idle_ticks"] > idle + 2, JOB_GAP_S,
                   "the virtual source idle after the capture")
        frames = client.status(session, keys).info["frames"]
        idle = client.status(session, keys).info["idle_ticks"]
        wait_until(lambda: client.status(session, keys).info["idle_ticks"] > idle + 2, JOB_GAP_S, "more idle ticks")
        assert client.status(session, keys).info["frames"] == frames  # idle: nothing rendered
    finally:
        for p in reversed(procs):
            p.stop()


def test_replay_source_end_to_end_skips_a_corrupt_file(router, session, tmp_path):
    scans = tmp_path / "scans"
    scans.mkdir()
    rig_path = write_rig(tmp_path / "rig.toml", RIG, SCANNER + f'replay_path = "{scans}"\nsource = "replay"\n',
                         VIRTUAL)
    rig = load_rig(rig_path)
    mesh = load_mesh(bodies_dir() / "mannequin_base_roi.ply")
    vs = VirtualScanner(rig.scanner)
    for i, dz in enumerate([0.0, 0.005, 0.010]):  # three poses of the core, 5 mm apart, in the scanner frame
        save_point_cloud(scans / f"scan_{i}.ply", vs.scan(mesh.vertices + [0, 0, dz], mesh.triangles))
    (scans / "scan_1x.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 5\nend_header\n1 2\n")
    keys = Keys(RIG)
    events = EventLog(session, keys)
    procs = []
    try:
        sub = start([PYTHON, "-m", "tests.scanner.cloud_sub", router, "--rig", RIG], "cloud_sub", tmp_path,
                    "cloud-sub ready")
        procs.append(sub)
        scanner = start(mannequin("scanner", "--rig", str(rig_path), "--connect", router), "scanner", tmp_path,
                        r"mannequin scanner: ready")
        procs.append(scanner)
        wait_until(lambda: len(frames_of(sub)) >= 1, 30, "replayed clouds")
        frames = assert_paced(session, keys, sub, 9)
        assert all(f["source"] == "replay" and f["frame_id"] == "mannequin" and f["normals"] for f in frames)
        # the three good files come round in order (seq counts acquired frames): recognise each frame's
        # file by its mean depth, 5 mm apart, as processed here from the same file
        expected = np.array([live_zmean(load_point_cloud(scans / f"scan_{i}.ply")[0], rig) for i in range(3)])
        for f in frames:
            err = np.abs(expected - f["zmean"])
            assert err.min() < 0.001 and int(err.argmin()) == (f["seq"] - 1) % 3, (f, expected)
        bad = events.find("corrupt_file")
        assert len(bad) == 1 and "scan_1x.ply" in bad[0].message
        assert scanner.stop() == 0
    finally:
        events.sub.undeclare()
        for p in reversed(procs):
            p.stop()


def test_watch_source_publishes_each_new_scan_once(router, session, tmp_path):
    inbox = tmp_path / "inbox"
    inbox.mkdir()
    rig_path = write_rig(tmp_path / "rig.toml", RIG, SCANNER + "watch_settle_s = 0.2\n", VIRTUAL)
    rig = load_rig(rig_path)
    mesh = load_mesh(bodies_dir() / "mannequin_base_roi.ply")
    keys = Keys(RIG)
    procs = []
    try:
        sub = start([PYTHON, "-m", "tests.scanner.cloud_sub", router, "--rig", RIG], "cloud_sub", tmp_path,
                    "cloud-sub ready")
        procs.append(sub)
        scanner = start(mannequin("scanner", "--rig", str(rig_path), "--connect", router, "--watch", str(inbox)),
                        "scanner", tmp_path, r"mannequin scanner: ready")
        procs.append(scanner)
        # each file is published once: one that comes before the scanner's publisher sees the subscriber
        # is processed for nobody (counted "unwatched") and never sent again
        wait_until(lambda: client.status(session, keys).info["watched"], 10, "the scanner to see the cloud subscriber")
        before = time.time_ns()
        save_point_cloud(inbox / "export_001.ply", VirtualScanner(rig.scanner).scan_mesh(mesh))
        r = client.capture(session, keys, before, timeout_s=10)
        assert r.ok and r.frame.source == "watch"
        assert r.frame.stamp_ns == (inbox / "export_001.ply").stat().st_mtime_ns
        wait_until(lambda: len(frames_of(sub)) >= 1, 10, "the watched scan on scanner/cloud")
        save_point_cloud(inbox / "export_002.pcd", VirtualScanner(rig.scanner).scan_mesh(mesh))
        wait_until(lambda: len(frames_of(sub)) >= 2, 10, "the second watched scan")
        assert client.status(session, keys).info["frames"] == 2  # each scan once, not per poll
        assert [f["seq"] for f in frames_of(sub)] == [1, 2]
    finally:
        for p in reversed(procs):
            p.stop()


def test_a_stalled_subscriber_does_not_slow_the_stream(router, session, tmp_path):
    rig = write_rig(tmp_path / "rig.toml", RIG, SCANNER, VIRTUAL)
    keys = Keys(RIG)
    procs = []
    try:
        pub = start([PYTHON, "-m", "tests.scanner.surface_pub", router, "--rig", RIG], "surface_pub", tmp_path,
                    "surface-pub ready")
        procs.append(pub)
        fast = start([PYTHON, "-m", "tests.scanner.cloud_sub", router, "--rig", RIG, "--name", "fast"], "fast",
                     tmp_path, "fast ready")
        slow = start([PYTHON, "-m", "tests.scanner.cloud_sub", router, "--rig", RIG, "--name", "slow"], "slow",
                     tmp_path, "slow ready")
        procs += [fast, slow]
        scanner = start(mannequin("scanner", "--rig", str(rig), "--connect", router), "scanner", tmp_path,
                        r"mannequin scanner: ready")
        procs.append(scanner)
        wait_until(lambda: len(frames_of(slow)) >= 3 and len(frames_of(fast)) >= 3, 30, "clouds at both")
        slow.signal(signal.SIGSTOP)  # a consumer that stops reading altogether
        during = assert_paced(session, keys, fast, 15)  # the stream kept its clock: no tick waited for it
        assert [f["seq"] for f in during] == sorted(f["seq"] for f in during)
        assert client.status(session, keys).info["state"] == "running"
        slow.signal(signal.SIGCONT)
        # the slow one is soon back on fresh frames: nothing piled up for it
        n_slow = len(frames_of(slow))
        wait_until(lambda: any(f["age_ms"] < 1000 for f in frames_of(slow)[n_slow:]), 10,
                   "a fresh frame at the resumed subscriber")
        late = frames_of(slow)[n_slow:]
        assert len(late) < 15
    finally:
        for p in reversed(procs):
            p.signal(signal.SIGCONT)
            p.stop()


def test_a_failing_source_is_reported_retried_with_back_off_and_recovers(router, session, tmp_path):
    scans = tmp_path / "later"  # does not exist yet: the replay source fails until it does
    rig_path = write_rig(tmp_path / "rig.toml", RIG, SCANNER + f'replay_path = "{scans}"\nsource = "replay"\n',
                         VIRTUAL)
    keys = Keys(RIG)
    events = EventLog(session, keys)
    procs = []
    try:
        scanner = start(mannequin("scanner", "--rig", str(rig_path), "--connect", router), "scanner", tmp_path,
                        r"mannequin scanner: ready")
        procs.append(scanner)
        # the schedule from the service's own log: its first events may go out before this test's subscriber
        # is routed to it (the events seen here then start at 0.4 s)
        logged = lambda: [float(w) for w in re.findall(r"error: .*retrying in (\S+) s", scanner.output)]  # noqa: E731
        wait_until(lambda: len(logged()) >= 3, 20, "three failed attempts in the scanner's log")
        assert logged()[:3] == [0.2, 0.4, 0.8]  # doubling from retry_min_s
        wait_until(lambda: len(events.find("source_failed")) >= 3, 20, "three failed attempts on scanner/events")
        fails = events.find("source_failed")
        assert "neither a folder nor a file" in fails[0].message and str(scans) in fails[0].message
        # each attempt waited at least what its event announced (consecutive events: only the first may be missed)
        waits = [float(re.search(r"retrying in (\S+) s", e.message).group(1)) for e in fails]
        gaps_s = np.diff([e.stamp_ns for e in fails]) / 1e9
        assert (gaps_s >= np.array(waits[:-1]) * 0.9).all(), (waits, gaps_s)
        st = client.status(session, keys).info  # answering while the source is down
        assert st["state"] == "retrying" and "neither a folder" in st["last_error"]
        r = client.capture(session, keys, timeout_s=0.3)
        assert not r.ok and "retrying" in r.reason

        scans.mkdir()
        mesh = load_mesh(bodies_dir() / "mannequin_base_roi.ply")
        save_point_cloud(scans / "a.ply", VirtualScanner(load_rig(rig_path).scanner).scan_mesh(mesh))
        r = client.capture(session, keys, timeout_s=15)
        assert r.ok and r.frame.source == "replay", r.reason
        assert client.status(session, keys).info["state"] == "running"
        assert scanner.stop() == 0
    finally:
        events.sub.undeclare()
        for p in reversed(procs):
            p.stop()

