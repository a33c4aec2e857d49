"""Scanner sources behind one small interface: ``open()``, ``frames(stop)``, ``close()``, ``description()``.

``frames`` yields :class:`RawFrame` (scanner-frame points) at the source's own pace and raises
:class:`SourceError` when the source fails or stalls; the service then reports it and reopens the
source with back-off. A bad item that does not stop the source (a corrupt file) goes to ``on_error``
and is skipped. Sources never touch Zenoh: the virtual source reads the newest surface through a
callable the service feeds from its ``sim/surface`` subscription.
"""

from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, Protocol

import numpy as np

from shared.config import RigConfig
from shared.errors import GeometryError, MannequinError
from shared.geometry import load_point_cloud

SCAN_SUFFIXES = {".ply", ".pcd", ".obj"}

ErrorSink = Callable[[str, str], None]  # (code, message)


class SourceError(MannequinError):
    """A source that failed or stalled; the service reopens it after a back-off."""


class SourceFinished(MannequinError):
    """A source that has nothing more to give (a replay played once)."""


@dataclass
class RawFrame:
    """One scan as the scanner delivered it: points (N, 3) float64 in the scanner frame.

    ``stamp_ns`` is the capture time: when the scanned shape held (virtual: the surface's stamp;
    replay: playback time; watch: the file's modification time).
    """

    points: np.ndarray
    stamp_ns: int
    label: str = ""  # file name, surface seq, ...


class Source(Protocol):
    name: str

    def open(self) -> None: ...

    def frames(self, stop: threading.Event) -> Iterator[RawFrame]: ...

    def close(self) -> None: ...

    def description(self) -> str: ...


class _Ticker:
    """Deadlines at a fixed rate; when late by more than a period it skips ticks (and counts them)."""

    def __init__(self, rate_hz: float):
        self.period_s = 1.0 / rate_hz
        self.next = time.monotonic()
        self.skipped = 0

    def wait(self, stop: threading.Event) -> bool:
        """Sleep until the next tick; False if ``stop`` was set meanwhile."""
        now = time.monotonic()
        if now - self.next > self.period_s:
            missed = int((now - self.next) / self.period_s)
            self.skipped += missed
            self.next += missed * self.period_s
        delay = self.next - now
        self.next += self.period_s
        return not stop.wait(delay) if delay > 0 else not stop.is_set()


def _load_scan(path: Path) -> np.ndarray:
    """Points of a scan file in metres; GeometryError names the file on anything unreadable."""
    try:
        pts, _ = load_point_cloud(path)
    except GeometryError:
        raise
    except Exception as exc:  # Open3D and the OS raise their own types on odd files
        raise GeometryError(f"{path}: cannot read scan: {exc}") from None
    return pts


# ----------------------------------------------------------------------------------------------------

class VirtualSource:
    """Ray-casts the newest simulated surface at ``rate_hz`` with :class:`VirtualScanner`.

    ``latest_surface()`` returns the newest ``SimSurface`` (or None); a surface older than ``stall_s``
    or none at all is a stall (raised as SourceError, so the service reports and retries). ``wanted()``
    (None: always) says whether anyone needs frames now: a ray-cast costs ~40 ms of CPU, and a real camera
    streams by itself but this one would render for nobody (37 % of a core on an idle stack); ticks
    without demand render nothing.
    """

    name = "virtual"

    def __init__(self, rig: RigConfig, latest_surface: Callable[[], object | None], on_error: ErrorSink,
                 wanted: Callable[[], bool] | None = None):
        from simulation.virtual_scanner import VirtualScanner

        self.cfg = rig.scanner
        self.latest_surface = latest_surface
        self.wanted = wanted
        self.idle_ticks = 0
        self.on_error = on_error
        self.scanner = VirtualScanner(self.cfg)
        self.ticker = _Ticker(self.cfg.rate_hz)
        self._mesh_seq = None
        self._mesh = None
        self._frame = 0  # the noise draw of the next frame, carried across a close and re-open
        self._closed = False

    def open(self) -> None:
        self.ticker = _Ticker(self.cfg.rate_hz)
        if self._closed:
            from simulation.virtual_scanner import VirtualScanner

            self.scanner = VirtualScanner(self.cfg)
            self._closed = False

    def frames(self, stop: threading.Event) -> Iterator[RawFrame]:
        last_new = time.monotonic()
        while self.ticker.wait(stop):
            surface = self.latest_surface()
            if surface is not None and surface.seq != self._mesh_seq:
                self._mesh_seq = surface.seq
                self._mesh = (surface.mesh.vertices.to_numpy(), surface.mesh.triangles.to_numpy(), surface.stamp_ns)
                last_new = time.monotonic()
            if time.monotonic() - last_new > self.cfg.stall_s:
                what = "no surface" if self._mesh is None else "no new surface"
                raise SourceError(f"virtual: {what} on sim/surface for {self.cfg.stall_s:g} s "
                                  f"(is `mannequin sim` running?)")
            if self._mesh is None:
                continue  # still waiting for the first surface
            if self.wanted is not None and not self.wanted():
                self.idle_ticks += 1
                continue
            v, t, stamp_ns = self._mesh
            try:
                points = self.scanner.scan(v, t, frame=self._frame)
            except RuntimeError:
                if self._closed:  # closed under a thread the service's close() did not wait out
                    return
                raise
            self._frame += 1
            yield RawFrame(points, stamp_ns, f"surface {self._mesh_seq}")

    def close(self) -> None:
        """Free the ray-caster's Open3D memory (one tensor left at exit makes the process exit 1)."""
        self._closed = True
        self.scanner.close()

    def description(self) -> str:
        n = self.cfg.virtual
        return (f"virtual scanner {n.width_px}x{n.height_px} px, fov {n.fov_deg:g} deg, "
                f"noise {n.depth_noise_mm:g} mm, on sim/surface at {self.cfg.rate_hz:g} Hz")


class ReplaySource:
    """Plays scan files (PLY/PCD/OBJ) back at ``rate_hz``, looped or once; corrupt files are skipped."""

    name = "replay"

    def __init__(self, rig: RigConfig, on_error: ErrorSink):
        self.cfg = rig.scanner
        self.rig = rig
        self.on_error = on_error
        self.files: list[Path] = []

    def _list(self) -> list[Path]:
        if self.cfg.replay_files:
            return [self.rig.resolve(f) for f in self.cfg.replay_files]
        if not self.cfg.replay_path:
            raise SourceError("replay: set [scanner].replay_path (a folder or file) or replay_files")
        p = self.rig.resolve(self.cfg.replay_path)
        if p.is_dir():
            return sorted(f for f in p.iterdir() if f.suffix.lower() in SCAN_SUFFIXES and f.is_file())
        if p.is_file():
            return [p]
        raise SourceError(f"replay: {p} is neither a folder nor a file")

    def open(self) -> None:
        self.files = self._list()
        if not self.files:
            raise SourceError(f"replay: no PLY/PCD/OBJ files in {self.cfg.replay_path}")

    def frames(self, stop: threading.Event) -> Iterator[RawFrame]:
        ticker = self.ticker = _Ticker(self.cfg.rate_hz)  # the service reads its skipped ticks
        bad: set[Path] = set()
        while True:
            good = 0
            for f in self.files:
                if f in bad:
                    continue
                try:
                    pts = _load_scan(f)
                except GeometryError as exc:
                    bad.add(f)  # reported once, then left out of the loop
                    self.on_error("corrupt_file", f"replay: skipped {f.name}: {exc}")
                    continue
                good += 1
                if not ticker.wait(stop):
                    return
                yield RawFrame(pts, time.time_ns(), f.name)
            if good == 0:
                raise SourceError(f"replay: none of the {len(self.files)} files is readable")
            if not self.cfg.replay_loop:
                raise SourceFinished(f"replay: played {good} files once")

    def close(self) -> None:
        pass

    def description(self) -> str:
        where = f"{len(self.cfg.replay_files)} files" if self.cfg.replay_files else self.cfg.replay_path
        return f"replay of {where} at {self.cfg.rate_hz:g} Hz, {'looped' if self.cfg.replay_loop else 'once'}"


class WatchSource:
    """Turns each new, complete scan file in ``watch_dir`` into a frame (vendor software exports there).

    A file counts as complete once its size and mtime have held for ``watch_settle_s`` and its name
    has none of ``watch_ignore_suffixes``; files present at start are taken as old and not replayed.
    """

    name = "watch"

    def __init__(self, rig: RigConfig, on_error: ErrorSink, poll_s: float = 0.05):
        self.cfg = rig.scanner
        self.rig = rig
        self.on_error = on_error
        self.poll_s = poll_s
        self.dir = rig.resolve(self.cfg.watch_dir) if self.cfg.watch_dir else None
        self._done: set[str] = set()
        self._started = False

    def open(self) -> None:
        if self.dir is None:
            raise SourceError("watch: set [scanner].watch_dir")
        if not self.dir.is_dir():
            raise SourceError(f"watch: {self.dir} is not a folder")
        if not self._started:  # on a reopen after a fault, keep what was already seen
            self._done = {e.name for e in os.scandir(self.dir)}
            self._started = True

    def _candidates(self) -> dict[str, tuple[int, int]]:
        ignore = tuple(s.lower() for s in self.cfg.watch_ignore_suffixes)
        out = {}
        try:
            entries = list(os.scandir(self.dir))
        except OSError as exc:
            raise SourceError(f"watch: cannot list {self.dir}: {exc.strerror or exc}") from None
        for e in entries:
            name = e.name
            low = name.lower()
            if name in self._done or name.startswith(".") or low.endswith(ignore) \
                    or Path(low).suffix not in SCAN_SUFFIXES:
                continue
            try:
                st = e.stat()
            except FileNotFoundError:  # renamed away between listing and stat
                continue
            if e.is_file():
                out[name] = (st.st_size, st.st_mtime_ns)
        return out

    def frames(self, stop: threading.Event) -> Iterator[RawFrame]:
        pending: dict[str, tuple[tuple[int, int], float]] = {}  # name -> (size, mtime), since (monotonic)
        while not stop.wait(self.poll_s):
            now = time.monotonic()
            seen = self._candidates()
            for name in list(pending):
                if name not in seen:
                    del pending[name]
            ready = []
            for name, sig in seen.items():
                old = pending.get(name)
                if old is None or old[0] != sig:
                    pending[name] = (sig, now)
                elif sig[0] > 0 and now - old[1] >= self.cfg.watch_settle_s:
                    ready.append((sig[1], name))
            for mtime_ns, name in sorted(ready):
                del pending[name]
                self._done.add(name)
                try:
                    pts = _load_scan(self.dir / name)
                except GeometryError as exc:
                    self.on_error("corrupt_file", f"watch: skipped {name}: {exc}")
                    continue
                yield RawFrame(pts, mtime_ns, name)

    def close(self) -> None:
        pass

    def description(self) -> str:
        return f"watching {self.dir} (complete after {self.cfg.watch_settle_s:g} s unchanged)"


class RealSenseSource:
    """Intel RealSense depth camera through pyrealsense2 (the optional extra ``realsense``), or its recording.

    Each depth frame goes through the SDK's post-processing chain as the rig file sets it (decimation →
    threshold → depth-to-disparity → spatial → temporal → disparity-to-depth → hole filling, the order the
    SDK documents) and becomes points with the SDK's own deprojection (``rs.pointcloud``, the frame's
    intrinsics after decimation). Points are in the camera's depth frame (x right, y down, z forward):
    our scanner frame. Tested on recordings the SDK's software device writes; never run against a camera
    here.
    """

    name = "realsense"

    def __init__(self, rig: RigConfig, on_error: ErrorSink):
        self.cfg = rig.scanner
        self.rs_cfg = rig.scanner.realsense
        self.rig = rig
        self.on_error = on_error
        self.pipeline = None
        self.filters: list = []
        self._pc = None
        self.intrinsics = None
        self.recording: Path | None = rig.resolve(self.rs_cfg.recording) if self.rs_cfg.recording else None

    def _sdk(self):
        try:
            import pyrealsense2 as rs
        except ImportError:
            raise SourceError("realsense: pyrealsense2 is not installed (pip install 'soft-mannequin[realsense]')") \
                from None
        return rs

    def build_filters(self, rs) -> list:
        """The post-processing chain of the rig's ``[scanner.realsense]``, in the SDK's recommended order."""
        c = self.rs_cfg
        out = []
        if c.decimation > 1:
            f = rs.decimation_filter()
            f.set_option(rs.option.filter_magnitude, c.decimation)
            out.append(f)
        f = rs.threshold_filter()
        f.set_option(rs.option.min_distance, c.depth_min_m)
        f.set_option(rs.option.max_distance, c.depth_max_m)
        out.append(f)
        smooth = c.spatial or c.temporal
        if smooth and c.disparity:
            out.append(rs.disparity_transform(True))
        if c.spatial:
            f = rs.spatial_filter()
            f.set_option(rs.option.filter_smooth_alpha, c.spatial_alpha)
            f.set_option(rs.option.filter_smooth_delta, c.spatial_delta)
            f.set_option(rs.option.filter_magnitude, c.spatial_iterations)
            out.append(f)
        if c.temporal:
            f = rs.temporal_filter()
            f.set_option(rs.option.filter_smooth_alpha, c.temporal_alpha)
            f.set_option(rs.option.filter_smooth_delta, c.temporal_delta)
            out.append(f)
        if smooth and c.disparity:
            out.append(rs.disparity_transform(False))
        if c.hole_filling >= 0:
            out.append(rs.hole_filling_filter(c.hole_filling))
        return out

    def open(self) -> None:
        rs = self._sdk()
        c = self.rs_cfg
        config = rs.config()
        if self.recording is not None:
            if not self.recording.is_file():
                raise SourceError(f"realsense: recording {self.recording} does not exist")
            config.enable_device_from_file(str(self.recording), repeat_playback=False)
        else:
            if len(rs.context().query_devices()) == 0:
                raise SourceError("realsense: no RealSense camera found (is it plugged in, and is the udev rule "
                                  "installed?)")
            if c.serial:
                config.enable_device(c.serial)
            config.enable_stream(rs.stream.depth, c.width_px, c.height_px, rs.format.z16, c.fps)
        self.pipeline = rs.pipeline()
        try:
            profile = self.pipeline.start(config)
        except RuntimeError as exc:
            self.pipeline = None
            raise SourceError(f"realsense: cannot start the depth stream: {exc}") from None
        device = profile.get_device()
        if self.recording is not None:
            device.as_playback().set_real_time(c.recording_real_time)
        elif self.cfg.realsense_config:
            path = self.rig.resolve(self.cfg.realsense_config)
            try:
                rs.rs400_advanced_mode(device).load_json(path.read_text())
            except (OSError, RuntimeError) as exc:
                self.close()
                raise SourceError(f"realsense: cannot load preset {path}: {exc}") from None
        self.intrinsics = profile.get_stream(rs.stream.depth).as_video_stream_profile().get_intrinsics()
        self.filters = self.build_filters(rs)
        self._pc = rs.pointcloud()

    def points(self, depth_frame) -> np.ndarray:
        """One depth frame → (N, 3) float64 points in metres, camera frame (zero depth dropped)."""
        for f in self.filters:
            depth_frame = f.process(depth_frame)
        cloud = self._pc.calculate(depth_frame)
        v = np.asanyarray(cloud.get_vertices()).view(np.float32).reshape(-1, 3)
        return v[v[:, 2] > 0].astype(np.float64)

    def frames(self, stop: threading.Event) -> Iterator[RawFrame]:
        ticker = _Ticker(self.cfg.rate_hz)
        timeout_ms = int(self.rs_cfg.frame_timeout_s * 1000)
        while ticker.wait(stop):
            ok, frames = self.pipeline.try_wait_for_frames(timeout_ms)
            if not ok:
                if self.recording is not None:
                    raise SourceFinished(f"realsense: recording {self.recording.name} played to its end")
                raise SourceError(f"realsense: no depth frame for {self.rs_cfg.frame_timeout_s:g} s")
            depth = frames.get_depth_frame()
            if not depth:
                continue
            yield RawFrame(self.points(depth), time.time_ns(), f"realsense frame {depth.get_frame_number()}")

    def close(self) -> None:
        if self.pipeline is not None:
            try:
                self.pipeline.stop()
            except RuntimeError:  # already stopped or unplugged: nothing to release
                pass
            self.pipeline = None

    def description(self) -> str:
        c = self.rs_cfg
        what = f"recording {self.recording}" if self.recording is not None else \
            f"camera {c.serial or '(first found)'} {c.width_px}x{c.height_px} @ {c.fps} fps"
        return f"Intel RealSense {what}, decimation {c.decimation}, at {self.cfg.rate_hz:g} Hz"


def make_source(rig: RigConfig, on_error: ErrorSink, latest_surface: Callable[[], object | None] | None = None,
                wanted: Callable[[], bool] | None = None) -> Source:
    """The source named by ``[scanner].source`` (``wanted``: the virtual source renders only while true)."""
    kind = rig.scanner.source
    if kind == "virtual":
        if latest_surface is None:
            raise ValueError("the virtual source needs latest_surface (the service's sim/surface feed)")
        return VirtualSource(rig, latest_surface, on_error, wanted)
    if kind == "replay":
        return ReplaySource(rig, on_error)
    if kind == "watch":
        return WatchSource(rig, on_error)
    if kind == "realsense":
        return RealSenseSource(rig, on_error)
    raise ValueError(f"unknown scanner source {kind!r}")
