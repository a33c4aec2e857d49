"""File sources without Zenoh: replay order, looping, corrupt files; watch with partial and temp files; RealSense absence."""

import os
import threading

import msgspec
import numpy as np
import pytest

from scanner_service.sources import RealSenseSource, ReplaySource, SourceError, SourceFinished, WatchSource
from shared.config import RigConfig, ScannerConfig
from shared.geometry import save_point_cloud
from tests.support import wait_until


def rig_with(**scanner) -> RigConfig:
    return RigConfig(scanner=ScannerConfig(**scanner))


def scan_file(path, z_m: float, n: int = 500):
    rng = np.random.default_rng(int(z_m * 1000))
    pts = np.column_stack((rng.uniform(-0.1, 0.1, (n, 2)), np.full(n, z_m)))
    save_point_cloud(path, pts)
    return path


class Errors(list):
    def __call__(self, code, message):
        self.append((code, message))


def collect(source, stop, n, timeout_s=10.0):
    """Run source.frames in a thread; return the first n frames (stop set afterwards)."""
    out, failure = [], []

    def run():
        try:
            for f in source.frames(stop):
                out.append(f)
                if len(out) >= n:
                    break
        except Exception as exc:  # handed to the test
            failure.append(exc)

    th = threading.Thread(target=run, daemon=True)
    th.start()
    th.join(timeout_s)
    stop.set()
    th.join(5)
    return out, failure


def test_replay_plays_files_in_order_skips_a_corrupt_one_and_loops(tmp_path):
    for i, z in enumerate([0.7, 0.8, 0.9]):
        scan_file(tmp_path / f"scan_{i}.ply", z)
    (tmp_path / "scan_1b.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 99\nend_header\n\x00")
    (tmp_path / "notes.txt").write_text("not a scan")
    errors = Errors()
    src = ReplaySource(rig_with(source="replay", replay_path=str(tmp_path), rate_hz=50.0), errors)
    src.open()
    assert [f.name for f in src.files] == ["scan_0.ply", "scan_1.ply", "scan_1b.ply", "scan_2.ply"]
    frames, failure = collect(src, threading.Event(), 7)
    assert not failure
    assert [f.label for f in frames] == ["scan_0.ply", "scan_1.ply", "scan_2.ply"] * 2 + ["scan_0.ply"]
    np.testing.assert_allclose([f.points[0, 2] for f in frames[:3]], [0.7, 0.8, 0.9], atol=1e-6)
    assert len(errors) == 1 and errors[0][0] == "corrupt_file" and "scan_1b.ply" in errors[0][1]
    stamps = [f.stamp_ns for f in frames]
    assert stamps == sorted(stamps)
    # at 50 Hz, 7 frames span about 6 periods
    assert (stamps[-1] - stamps[0]) / 1e9 == pytest.approx(6 / 50, abs=0.08)


def test_replay_once_finishes(tmp_path):
    files = [str(scan_file(tmp_path / f"s{i}.pcd", 0.8 + i / 100)) for i in range(2)]
    src = ReplaySource(rig_with(source="replay", replay_files=files, replay_loop=False, rate_hz=100.0), Errors())
    src.open()
    got = []
    with pytest.raises(SourceFinished, match="2 files once"):
        for f in src.frames(threading.Event()):
            got.append(f.label)
    assert got == ["s0.pcd", "s1.pcd"]


def test_replay_with_nothing_to_play_is_a_clear_error(tmp_path):
    with pytest.raises(SourceError, match="no PLY/PCD/OBJ files"):
        ReplaySource(rig_with(source="replay", replay_path=str(tmp_path)), Errors()).open()
    with pytest.raises(SourceError, match="replay_path"):
        ReplaySource(rig_with(source="replay"), Errors()).open()
    bad = tmp_path / "bad.ply"
    bad.write_text("garbage")
    errors = Errors()
    src = ReplaySource(rig_with(source="replay", replay_path=str(bad), rate_hz=100.0), errors)
    src.open()
    with pytest.raises(SourceError, match="none of the 1 files"):
        next(src.frames(threading.Event()))
    assert "bad.ply" in errors[0][1]


class PollCounter(threading.Event):
    """The stop event handed to ``frames``: a source waits on it once per poll, so it counts the polls."""

    def __init__(self):
        super().__init__()
        self.polls = 0
        self._cond = threading.Condition()

    def wait(self, timeout=None):
        stopped = super().wait(timeout)
        with self._cond:
            self.polls += 1
            self._cond.notify_all()
        return stopped

    def after_polls(self, n: int, timeout_s: float = 5.0) -> None:
        """Return once the source has polled ``n`` more times (it has looked at the folder since now)."""
        with self._cond:
            target = self.polls + n
            if not self._cond.wait_for(lambda: self.polls >= target, timeout_s):
                raise AssertionError(f"the watch source did not poll {n} times within {timeout_s} s")


def test_watch_takes_only_new_complete_files(tmp_path):
    scan_file(tmp_path / "old.ply", 0.5)  # there before the service: not a new scan
    errors = Errors()
    settle_s = 0.5
    src = WatchSource(rig_with(source="watch", watch_dir=str(tmp_path), watch_settle_s=settle_s), errors, poll_s=0.02)
    src.open()
    stop = PollCounter()
    frames = []

    def run():
        for f in src.frames(stop):
            frames.append(f)

    th = threading.Thread(target=run, daemon=True)
    th.start()
    try:
        # 1. a vendor writing to a temp name, then renaming: only the final name counts
        tmp = tmp_path / "scan_a.ply.part"
        tmp.write_bytes(scan_file(tmp_path / "staging.xyz.ply", 0.8).read_bytes())
        os.rename(tmp_path / "staging.xyz.ply", tmp_path / ".staging")  # hidden files are ignored too
        # a complete scan written after them settles and arrives: by then the temp and the hidden file
        # have held still for longer than watch_settle_s, and must still have been ignored
        scan_file(tmp_path / "scan_0.ply", 0.6)
        wait_until(lambda: len(frames) == 1, 5, "scan_0 as a frame")
        assert [f.label for f in frames] == ["scan_0.ply"]
        frames.clear()
        os.rename(tmp, tmp_path / "scan_a.ply")
        wait_until(lambda: len(frames) == 1, 5, "scan_a as a frame")
        assert frames[0].label == "scan_a.ply"
        np.testing.assert_allclose(frames[0].points[:, 2], 0.8, atol=1e-6)
        assert frames[0].stamp_ns == (tmp_path / "scan_a.ply").stat().st_mtime_ns

        # 2. a file written in pieces, the next piece once the source has seen the last (sooner than
        # watch_settle_s): read once it is whole, never before
        whole = scan_file(tmp_path / "whole.ply", 0.9).read_bytes()
        (tmp_path / "whole.ply").unlink()
        target = tmp_path / "scan_b.ply"
        with open(target, "wb") as fh:
            for i in range(0, len(whole), len(whole) // 4 + 1):
                fh.write(whole[i:i + len(whole) // 4 + 1])
                fh.flush()
                stop.after_polls(2)
                assert len(frames) == 1, "read before it was complete"
        wait_until(lambda: len(frames) == 2, 5, "scan_b as a frame")
        assert frames[1].label == "scan_b.ply" and len(frames[1].points) == 500

        # 3. a corrupt export is reported by name and skipped; the next good one still arrives
        (tmp_path / "scan_c.ply").write_bytes(b"ply\ngarbage")
        scan_file(tmp_path / "scan_d.ply", 0.7)
        wait_until(lambda: len(frames) == 3, 5, "scan_d as a frame")
        assert frames[2].label == "scan_d.ply"
        assert [c for c, _ in errors] == ["corrupt_file"] and "scan_c.ply" in errors[0][1]
    finally:
        stop.set()
        th.join(5)
    assert not th.is_alive()


def test_watch_without_a_folder_is_a_clear_error(tmp_path):
    with pytest.raises(SourceError, match="not a folder"):
        WatchSource(rig_with(source="watch", watch_dir=str(tmp_path / "nope")), Errors()).open()
    with pytest.raises(SourceError, match="watch_dir"):
        WatchSource(rig_with(source="watch"), Errors()).open()


def test_realsense_absence_is_a_clear_message_not_an_import_error():
    # No camera here (and maybe no pyrealsense2): open() must say which, as a SourceError.
    with pytest.raises(SourceError, match=r"^realsense: (no RealSense camera found|pyrealsense2 is not installed)"):
        RealSenseSource(rig_with(source="realsense"), Errors()).open()
    assert "first found" in RealSenseSource(rig_with(source="realsense"), Errors()).description()


def test_rig_config_rejects_bad_scanner_fields():
    for bad in ({"crop_polygon_m": [[0, 0], [1, 1]]}, {"retry_min_s": 5.0, "retry_max_s": 1.0}):
        with pytest.raises(msgspec.ValidationError):
            msgspec.convert({"scanner": bad}, RigConfig)


def test_the_virtual_source_renders_only_while_frames_are_wanted():
    from scanner_service.sources import VirtualSource
    from shared import messages as msg

    v = np.array([[-0.3, -0.3, 0.0], [0.3, -0.3, 0.0], [0.3, 0.3, 0.0], [-0.3, 0.3, 0.0]])
    t = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)
    mesh = msg.MeshData(vertices=msg.NDArray.from_numpy(v), triangles=msg.NDArray.from_numpy(t))
    surface = msg.SimSurface(seq=1, stamp_ns=5, mesh=mesh, pressure_kpa=[0.0] * 4)
    wanted = threading.Event()
    src = VirtualSource(rig_with(source="virtual", rate_hz=50.0, stall_s=60.0), lambda: surface, Errors(),
                        wanted.is_set)
    src.open()
    frames, stop = [], threading.Event()
    th = threading.Thread(target=lambda: frames.extend(f for f in src.frames(stop)), daemon=True)
    th.start()
    try:
        wait_until(lambda: src.idle_ticks >= 10, 10, "idle ticks")  # 50 Hz: ticks go by, nothing is cast
        assert frames == []
        wanted.set()
        wait_until(lambda: len(frames) >= 3, 10, "frames once wanted")
        assert all(f.stamp_ns == 5 for f in frames)  # the surface's own stamp, not the time it was cast
    finally:
        stop.set()
        th.join(5)
