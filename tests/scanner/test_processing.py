"""Processing steps against clouds with known answers: planes and spheres with known noise and outliers."""

import subprocess
import textwrap

import msgspec
import numpy as np
import pytest

from scanner_service.processing import (crop_mask, downsample_to_budget, estimate_normals, fuse_frames,
                                        process_cloud, remove_statistical_outliers, view_cloud)
from shared.config import ScannerConfig, load_rig
from shared.transforms import transform_points
from simulation.virtual_scanner import VirtualScanner
from tests.scanner.helpers import noise_free, plane_cloud, plane_mesh, sphere_cap
from tests.support import PYTHON, ROOT


def test_extrinsic_maps_scanner_points_into_the_mannequin_frame():
    cfg = ScannerConfig(crop=False, outlier_neighbors=0, voxel_m=0.0, max_points=0, normals_radius_m=0.0)
    # a point 0.9 m in front of the camera at the image centre is the mannequin point (0, 0.06, 0)
    out = process_cloud(np.array([[0.0, 0.0, 0.9], [0.1, 0.2, 0.8]]), cfg)
    assert out.frame_id == "mannequin"
    np.testing.assert_allclose(out.points, [[0.0, 0.06, 0.0], [0.1, -0.14, 0.1]], atol=1e-12)
    raw = process_cloud(np.array([[0.0, 0.0, 0.9]]), msgspec.structs.replace(cfg, apply_extrinsic=False))
    assert raw.frame_id == "scanner"
    np.testing.assert_allclose(raw.points, [[0.0, 0.0, 0.9]])


def test_crop_keeps_the_box_and_the_polygon():
    rng = np.random.default_rng(1)
    p = rng.uniform(-1, 1, (20_000, 3))
    box = crop_mask(p, [-0.5, -0.5, -0.5], [0.5, 0.5, 0.5])
    assert box.mean() == pytest.approx(1 / 8, abs=0.01)
    assert (np.abs(p[box]) <= 0.5).all() and (np.abs(p[~box]) > 0.5).any(axis=1).all()
    tri = [[-0.5, -0.5], [0.5, -0.5], [-0.5, 0.5]]  # half of the box's square
    both = crop_mask(p, [-0.5, -0.5, -0.5], [0.5, 0.5, 0.5], tri)
    assert both.sum() == pytest.approx(box.sum() / 2, rel=0.08)
    assert (p[both, 0] + p[both, 1] <= 1e-9).all()


def test_statistical_outlier_removal_drops_outliers_and_keeps_the_plane():
    rng = np.random.default_rng(2)
    plane = plane_cloud(30_000, rng, sigma_m=0.0002)
    outliers = plane_cloud(300, rng) + np.column_stack((np.zeros((300, 2)), rng.uniform(0.01, 0.05, 300)))
    pts = np.vstack((plane, outliers))
    kept = remove_statistical_outliers(pts, 12, 2.5)
    is_out = np.zeros(len(pts), bool)
    is_out[len(plane):] = True
    assert not is_out[kept].any()  # every outlier (>= 10 mm off a 0.2 mm plane) is gone
    assert (~is_out[kept]).sum() > 0.97 * len(plane)
    np.testing.assert_array_equal(remove_statistical_outliers(pts, 0, 2.5), np.arange(len(pts)))  # 0 = off


def test_voxel_downsampling_meets_the_point_budget():
    rng = np.random.default_rng(3)
    pts = plane_cloud(200_000, rng)
    out, voxel = downsample_to_budget(pts, 0.001, 5_000)
    assert 0.6 * 5_000 < len(out) <= 5_000
    assert voxel > 0.001  # had to grow
    # within budget already: the voxel stays as configured, and voxel averages stay on the plane
    out2, voxel2 = downsample_to_budget(pts, 0.005, 100_000)
    assert voxel2 == 0.005 and len(out2) == pytest.approx((0.3 / 0.005) ** 2, rel=0.05)
    np.testing.assert_allclose(out2[:, 2], 0.0, atol=1e-12)
    # no voxel: a seeded uniform subsample, reproducible
    a, _ = downsample_to_budget(pts, 0.0, 1_000, seed=5)
    b, _ = downsample_to_budget(pts, 0.0, 1_000, seed=5)
    assert len(a) == 1_000 and np.array_equal(a, b)


def test_normals_of_a_sphere_are_radial_and_face_the_scanner():
    rng = np.random.default_rng(4)
    centre = np.array([0.0, 0.06, 0.0])
    pts = sphere_cap(40_000, rng, 0.1, centre)
    pts += rng.normal(0, 0.0001, pts.shape)  # 0.1 mm noise
    n = estimate_normals(pts, 0.01, viewpoint_m=[0.0, 0.06, 0.9])
    radial = (pts - centre) / np.linalg.norm(pts - centre, axis=1, keepdims=True)
    cos = np.einsum("ij,ij->i", n, radial)
    assert np.median(np.degrees(np.arccos(np.clip(cos, -1, 1)))) < 3.0
    visible = np.einsum("ij,ij->i", np.array([0.0, 0.06, 0.9]) - pts, radial) > 0
    assert (cos[visible] > 0.5).mean() > 0.99  # where the scanner sees the sphere: outwards, towards it


def test_full_pipeline_on_a_noisy_scanned_plane():
    cfg = msgspec.structs.replace(ScannerConfig(), virtual=noise_free(depth_noise_mm=0.2, outliers=0.01).virtual,
                                  max_points=20_000)
    s = VirtualScanner(cfg)
    raw = s.scan(*plane_mesh(0.0))
    out = process_cloud(raw, cfg)
    assert out.frame_id == "mannequin"
    assert out.counts["raw"] == len(raw) > out.counts["cropped"] > out.counts["inliers"] >= out.counts["downsampled"]
    assert len(out.points) <= 20_000
    lo, hi = np.array(cfg.crop_min_m), np.array(cfg.crop_max_m)
    assert ((out.points >= lo) & (out.points <= hi)).all()
    assert np.abs(out.points[:, 2]).max() < 0.002  # outliers (10-120 mm off) removed
    assert np.median(out.normals[:, 2]) > 0.999  # towards the scanner at +z


def test_a_smaller_budget_for_one_cloud():
    rng = np.random.default_rng(6)
    cfg = ScannerConfig(apply_extrinsic=False, crop=False, max_points=20_000)
    pts = plane_cloud(60_000, rng, sigma_m=0.0002)
    full, small = process_cloud(pts, cfg), process_cloud(pts, cfg, max_points=5_000)
    assert 15_000 < len(full.points) <= 20_000 and 3_000 < len(small.points) <= 5_000
    assert small.voxel_m > full.voxel_m and len(small.normals) == len(small.points)


def test_the_live_view_is_a_coarser_cloud_of_the_same_surface():
    cfg = msgspec.structs.replace(ScannerConfig(), virtual=noise_free(depth_noise_mm=0.2, outliers=0.001).virtual)
    raw = VirtualScanner(cfg).scan(*plane_mesh(0.0))
    full = process_cloud(raw, cfg)
    view = view_cloud(raw, cfg, voxel_m=0.004, max_points=20_000)
    assert view.frame_id == "mannequin" and view.voxel_m == 0.004
    assert 0.2 * len(full.points) < len(view.points) < 0.35 * len(full.points)  # 4 mm voxels against 2 mm ones
    lo, hi = np.array(cfg.crop_min_m), np.array(cfg.crop_max_m)
    assert ((view.points >= lo) & (view.points <= hi)).all()
    # flying pixels (10-120 mm off the plane; 61 in the crop): only a few of the nearest stay in the view
    off = np.abs(view.points[:, 2])
    assert (off > 0.002).sum() <= 10 and off.max() < 0.02
    assert np.abs(full.points[:, 2]).max() < 0.002  # a measurement keeps none
    assert np.median(view.normals[:, 2]) > 0.999 and len(view.normals) == len(view.points)
    # never finer than the rig's voxel, and the budget still holds
    assert view_cloud(raw, cfg, voxel_m=0.0, max_points=20_000).voxel_m >= cfg.voxel_m
    assert len(view_cloud(raw, cfg, voxel_m=0.004, max_points=2_000).points) <= 2_000


def test_process_rejects_a_cloud_of_the_wrong_shape():
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        process_cloud(np.zeros((5, 2)), ScannerConfig())


def test_median_fusion_lowers_noise_and_removes_outliers():
    cfg = noise_free(depth_noise_mm=0.3, outliers=0.005, dropout=0.05)
    s = VirtualScanner(cfg)
    v, t = plane_mesh(0.0)
    frames = [s.scan(v, t) for _ in range(7)]
    one = frames[0]
    fused = fuse_frames(frames, 0.0015, "median")
    # flat-plane depths in the scanner frame are 0.9 / cos(angle off axis); compare along the ray
    def depth_error(p):
        return transform_points(cfg.extrinsic_np(), p)[:, 2]
    e1, ef = depth_error(one), depth_error(fused)
    assert np.abs(e1).max() > 0.009  # the single frame has outliers
    assert np.abs(ef).max() < 0.003  # the median has none
    assert np.std(ef) < 0.6 * np.std(e1[np.abs(e1) < 0.003])
    full = VirtualScanner(noise_free()).scan(v, t)
    cells = len(fuse_frames([full, full], 0.0015, "median"))  # cells of a frame without dropouts
    assert len(fused) > 0.99 * cells  # dropouts of single frames are filled by the others


def test_mean_fusion_averages_noise():
    cfg = noise_free(depth_noise_mm=0.3)
    s = VirtualScanner(cfg)
    v, t = plane_mesh(0.0)
    frames = [s.scan(v, t) for _ in range(4)]
    fused = fuse_frames(frames, 0.0015, "mean")
    z = transform_points(cfg.extrinsic_np(), fused)[:, 2]
    assert np.std(z) == pytest.approx(0.0003 / 2, rel=0.1)  # sigma / sqrt(4)
    with pytest.raises(ValueError, match="fuse"):
        fuse_frames(frames, 0.0015, "max")


def test_fusion_median_by_one_sort_equals_nanmedian():
    from scanner_service.processing import _nanmedian_frames

    rng = np.random.default_rng(8)
    for frames in (2, 3, 4, 7):
        per = rng.normal(size=(500, frames, 3))
        seen = rng.random((500, frames)) < 0.7
        seen[:, 0] |= ~seen.any(axis=1)  # every cell seen at least once
        per[~seen] = np.nan
        np.testing.assert_allclose(_nanmedian_frames(per, seen), np.nanmedian(per, axis=1), rtol=0, atol=1e-15)


def test_a_closed_virtual_scanner_leaves_no_open3d_memory_for_the_exit_status(tmp_path):
    """Open3D exits 1 at the end of a process that still holds one of its tensors (the scanner service,
    SIGTERMed on a loaded machine, with a daemon thread still referencing its ray-caster: series run 2 of
    session 7). close() frees them; the service's source calls it."""
    script = tmp_path / "hold.py"
    script.write_text(textwrap.dedent("""
        import sys, threading, time
        import numpy as np
        from shared.config import load_rig
        from simulation.virtual_scanner import VirtualScanner
        scanner = VirtualScanner(load_rig().scanner)
        scanner.scan(np.array([[0, 0, 0.0], [1, 0, 0], [0, 1, 0]]), np.array([[0, 1, 2]]))
        if sys.argv[1] == "close":
            scanner.close()
        threading.Thread(target=lambda held=scanner: time.sleep(60), daemon=True).start()  # alive at exit
    """))
    codes = {how: subprocess.run([PYTHON, str(script), how], cwd=ROOT, capture_output=True, text=True, timeout=120)
             for how in ("keep", "close")}
    assert codes["keep"].returncode == 1 and "Memory Statistics" in codes["keep"].stdout + codes["keep"].stderr, \
        "Open3D no longer exits 1 on a tensor held at exit: the pitfall in docs/pitfalls.md may be gone"
    assert codes["close"].returncode == 0, codes["close"].stdout + codes["close"].stderr
    closed = VirtualScanner(load_rig().scanner)
    closed.close()
    with pytest.raises(RuntimeError, match="after close"):
        closed.scan(np.array([[0, 0, 0.0], [1, 0, 0], [0, 1, 0]]), np.array([[0, 1, 2]]))
