"""The RealSense source on a recording: the SDK's software device writes synthetic depth of a known surface
(a paraboloid in the mannequin frame, seen through a tilted extrinsic, with the depth intrinsics of a D435
at 848x480) and the source plays it back through the SDK's playback, filters and deprojection.

The SDK (2.59 here) records ROS 2 bags (SQLite, ``.db3``): ``rs.recorder`` refuses a ``.bag`` name
("Output file must have .db3 extension"), so the recording here is a ``.db3``.
"""

from __future__ import annotations

import sys
import threading

import msgspec
import numpy as np
import pytest

from scanner_service.processing import process_cloud
from scanner_service.sources import RealSenseSource, SourceError, SourceFinished, make_source
from shared.config import load_rig
from shared.transforms import make_transform, rotation_about

if sys.platform == "darwin":  # no pyrealsense2 wheel on PyPI for macOS
    rs = pytest.importorskip("pyrealsense2")
else:
    import pyrealsense2 as rs

W, H = 848, 480
FX = FY = 424.9  # D435 depth stream at 848x480 (its depth intrinsics come as Brown-Conrady, zero coefficients)
PPX, PPY = 423.0, 238.5
Z0_M, K_PER_M = 0.10, 0.5  # the surface: z = Z0 - K (x² + y²) in the mannequin frame
FRAMES = 8
r = msgspec.structs.replace


def surface_z(x, y):
    return Z0_M - K_PER_M * (x * x + y * y)


def extrinsic() -> np.ndarray:
    """The rig's default scanner pose, tilted 4° about y and 3° about x and shifted 12 mm in x."""
    base = np.asarray(load_rig().scanner.extrinsic, dtype=float)
    tilt = make_transform(rotation_about([0, 1, 0], np.radians(4)) @ rotation_about([1, 0, 0], np.radians(3)),
                          [0.012, 0.0, 0.0])
    return tilt @ base


def synthetic_depth_mm(ext: np.ndarray, rng, noise_mm: float = 0.4) -> np.ndarray:
    """Depth image (uint16 mm) of the surface, ray-cast exactly from the camera through every pixel."""
    u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    d_cam = np.stack([(u - PPX) / FX, (v - PPY) / FY, np.ones_like(u)], axis=-1)  # z = 1: t is the depth
    d = d_cam @ ext[:3, :3].T
    c = ext[:3, 3]
    a = K_PER_M * (d[..., 0] ** 2 + d[..., 1] ** 2)
    b = d[..., 2] + 2 * K_PER_M * (c[0] * d[..., 0] + c[1] * d[..., 1])
    cc = c[2] - Z0_M + K_PER_M * (c[0] ** 2 + c[1] ** 2)
    disc2 = b * b - 4 * a * cc
    hit = disc2 >= 0  # a ray that misses the surface has no depth (0, as the SDK marks it)
    disc = np.sqrt(np.where(hit, disc2, 0.0))
    t = np.where(a > 1e-12, (-b - disc) / (2 * np.maximum(a, 1e-12)), -cc / b)
    depth_mm = np.where(hit, t * 1000.0 + rng.normal(0.0, noise_mm, t.shape), 0.0)
    return np.clip(np.round(depth_mm), 0, 65535).astype(np.uint16)


def write_recording(path, frames: list[np.ndarray]) -> None:
    """Record depth frames with the SDK's software device (a D435-like depth sensor) into ``path``."""
    dev = rs.software_device()
    sensor = dev.add_sensor("Stereo Module")
    intr = rs.intrinsics()
    intr.width, intr.height, intr.ppx, intr.ppy, intr.fx, intr.fy = W, H, PPX, PPY, FX, FY
    intr.model, intr.coeffs = rs.distortion.brown_conrady, [0.0] * 5
    vs = rs.video_stream()
    vs.type, vs.index, vs.uid, vs.width, vs.height, vs.fps, vs.bpp = rs.stream.depth, 0, 0, W, H, 30, 2
    vs.fmt, vs.intrinsics = rs.format.z16, intr
    profile = sensor.add_video_stream(vs)
    sensor.add_read_only_option(rs.option.depth_units, 0.001)
    dev.create_matcher(rs.matchers.default)
    recorder = rs.recorder(str(path), dev)
    queue = rs.frame_queue(4)
    sensor.open(profile)
    sensor.start(queue)
    for i, depth in enumerate(frames):
        f = rs.software_video_frame()
        f.pixels, f.bpp, f.stride = depth, 2, W * 2
        f.timestamp, f.domain, f.frame_number = i * 1000.0 / 30, rs.timestamp_domain.hardware_clock, i
        f.profile = profile.as_video_stream_profile()
        sensor.on_video_frame(f)
        queue.wait_for_frame(2000)  # the recorder has it once the frame went through the sensor
    sensor.stop()
    sensor.close()
    del recorder  # closing the recorder writes the file out


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    rng = np.random.default_rng(7)
    ext = extrinsic()
    frames = [synthetic_depth_mm(ext, rng) for _ in range(FRAMES)]
    hole = (slice(200, 212), slice(400, 412))  # a 12 x 12 px dropout in every frame
    for f in frames:
        f[hole] = 0
    path = tmp_path_factory.mktemp("realsense") / "surface.db3"
    write_recording(path, frames)
    return path, ext, int(np.count_nonzero(frames[-1]))


def _rig(path, ext, **rs_kw):
    rig = load_rig()
    sc = rig.scanner
    return r(rig, scanner=r(sc, source="realsense", rate_hz=100.0, extrinsic=ext.tolist(),
                            realsense=r(sc.realsense, recording=str(path), frame_timeout_s=0.5, **rs_kw)))


def _play(rig) -> list[np.ndarray]:
    src = make_source(rig, on_error=lambda code, msg: None)
    assert isinstance(src, RealSenseSource)
    src.open()
    out = []
    try:
        with pytest.raises(SourceFinished):
            for frame in src.frames(threading.Event()):
                out.append(frame.points)
    finally:
        src.close()
    return out


def test_recording_plays_back_onto_the_known_surface_in_the_mannequin_frame(recording):
    path, ext, _ = recording
    rig = _rig(path, ext)  # the default chain: decimation 2, threshold, temporal, hole filling
    clouds = _play(rig)
    assert len(clouds) == FRAMES
    cfg = r(rig.scanner, outlier_neighbors=0, voxel_m=0.0, max_points=0, normals_radius_m=0.0)
    res_mm = []
    for pts in clouds:
        assert len(pts) <= (W // 2) * (H // 2)  # decimation 2 (intrinsics scaled by the SDK)
        out = process_cloud(pts, cfg)
        assert out.frame_id == "mannequin" and len(out.points) > 8_000  # ~106 x 100 px of RoI after decimation
        p = out.points
        res_mm.append((p[:, 2] - surface_z(p[:, 0], p[:, 1])) * 1000.0)
    last = np.abs(res_mm[-1])
    print(f"realsense playback: {len(clouds[-1])} points, RoI residual mean {last.mean():.3f} mm, "
          f"p99 {np.percentile(last, 99):.3f} mm, max {last.max():.3f} mm")
    assert last.mean() < 1.0 and np.percentile(last, 99) < 2.5  # 1 mm depth steps, 0.4 mm noise, 2x2 median
    # the same points without the extrinsic miss the surface by far: the frame mapping is what fits
    raw = clouds[-1]
    assert np.abs((raw[:, 2] - surface_z(raw[:, 0], raw[:, 1]))).mean() > 0.3


def test_the_rig_file_sets_the_sdk_filters(recording):
    path, ext, valid_px = recording
    far = dict(decimation=1, temporal=False, depth_max_m=5.0)  # keep every pixel the surface gives
    holes = _play(_rig(path, ext, hole_filling=-1, **far))[-1]
    filled = _play(_rig(path, ext, hole_filling=1, **far))[-1]
    assert len(holes) == valid_px  # one point per valid pixel: the 12 x 12 px dropout stays a hole
    assert len(filled) >= valid_px + 144  # filled from around
    smoothed = _play(_rig(path, ext, hole_filling=-1, spatial=True, **far))[-1]
    shift_mm = (smoothed[:, 2] - holes[:, 2]) * 1000
    print(f"spatial filter on the curved surface: depth shift median {np.median(shift_mm):.2f} mm, "
          f"p99 {np.percentile(shift_mm, 99):.2f} mm")
    assert np.abs(shift_mm).max() > 0  # it ran
    src = RealSenseSource(_rig(path, ext, decimation=3, spatial=True, spatial_alpha=0.3, temporal_delta=40.0),
                          lambda *a: None)
    names = [type(f).__name__ for f in src.build_filters(rs)]
    assert names == ["decimation_filter", "threshold_filter", "disparity_transform", "spatial_filter",
                     "temporal_filter", "disparity_transform", "hole_filling_filter"]
    dec, _, _, spatial, temporal, _, _ = src.build_filters(rs)
    assert dec.get_option(rs.option.filter_magnitude) == 3
    assert spatial.get_option(rs.option.filter_smooth_alpha) == pytest.approx(0.3)
    assert temporal.get_option(rs.option.filter_smooth_delta) == pytest.approx(40.0)


def test_a_missing_recording_is_one_clear_error(tmp_path):
    src = RealSenseSource(_rig(tmp_path / "nope.db3", extrinsic()), lambda *a: None)
    with pytest.raises(SourceError, match="nope.db3 does not exist"):
        src.open()
