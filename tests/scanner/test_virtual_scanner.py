"""The virtual scanner against meshes with known answers: a plane at a known depth and the bundled core."""

import numpy as np
import pytest

from shared.geometry import bodies_dir, load_mesh
from simulation.virtual_scanner import VirtualScanner, camera_rays
from tests.scanner.helpers import noise_free, plane_mesh

DEPTH_M = 0.9  # the default extrinsic puts the camera 0.9 m in front of the mannequin plane z = 0


def test_rays_are_a_pinhole_looking_along_plus_z():
    cfg = noise_free().virtual
    d = camera_rays(cfg)
    assert d.shape == (cfg.height_px, cfg.width_px, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-12)
    assert (d[..., 2] > 0).all()
    # x grows to the right, y downwards; the vertical field of view is fov_deg
    assert d[0, -1, 0] > 0 > d[0, 0, 0] and d[-1, 0, 1] > 0 > d[0, 0, 1]
    top, bottom = d[0, cfg.width_px // 2], d[-1, cfg.width_px // 2]
    fov = np.degrees(np.arctan2(-top[1], top[2]) + np.arctan2(bottom[1], bottom[2]))
    assert fov == pytest.approx(cfg.fov_deg, abs=0.2)


def test_exact_plane_lands_at_its_depth_in_the_scanner_frame_and_on_it_in_the_mannequin_frame():
    s = VirtualScanner(noise_free())
    pts = s.scan(*plane_mesh(0.0))
    assert len(pts) == s.n_rays  # the plane fills the image
    np.testing.assert_allclose(pts[:, 2], DEPTH_M, atol=1e-5)
    m = s.to_mannequin(pts)
    np.testing.assert_allclose(m[:, 2], 0.0, atol=1e-5)
    # the camera sits at y = 0.06 m, so the image centre is there
    assert np.median(m[:, 1]) == pytest.approx(0.06, abs=2e-3)


@pytest.mark.parametrize("sigma_mm", [0.1, 0.3])
def test_depth_noise_has_the_configured_sigma(sigma_mm):
    s = VirtualScanner(noise_free(depth_noise_mm=sigma_mm))
    depth = s.scan(*plane_mesh(0.0))[:, 2]
    assert np.std(depth - DEPTH_M) * 1e3 == pytest.approx(sigma_mm, rel=0.05)
    assert abs(np.mean(depth - DEPTH_M)) < 2e-5


def test_dropouts_holes_and_outliers_have_the_configured_sizes():
    v, t = plane_mesh(0.0)
    full = VirtualScanner(noise_free()).scan(v, t)
    drop = VirtualScanner(noise_free(dropout=0.1)).scan(v, t)
    assert len(drop) / len(full) == pytest.approx(0.9, abs=0.01)

    holes = VirtualScanner(noise_free(holes=3, hole_radius_mm=12.0)).scan(v, t)
    lost = len(full) - len(holes)
    pixel_area = (DEPTH_M / (200 / np.tan(np.radians(17.5)))) ** 2  # at the image centre
    one_hole = np.pi * 0.012 ** 2 / pixel_area
    assert 1.5 * one_hole < lost < 3.6 * one_hole  # three discs (they may overlap a little)

    out = VirtualScanner(noise_free(outliers=0.01)).scan(v, t)
    far = np.abs(out[:, 2] - DEPTH_M) > 0.005
    assert far.mean() == pytest.approx(0.01, abs=0.003)
    assert np.abs(out[~far, 2] - DEPTH_M).max() < 1e-5  # everything else untouched


def test_frames_are_reproducible_and_differ_from_each_other():
    v, t = plane_mesh(0.0)
    cfg = noise_free(depth_noise_mm=0.2, dropout=0.02, holes=3, outliers=0.001)
    a, b = VirtualScanner(cfg), VirtualScanner(cfg)
    f0, f1 = a.scan(v, t), a.scan(v, t)
    np.testing.assert_array_equal(f0, b.scan(v, t, frame=0))
    np.testing.assert_array_equal(f1, b.scan(v, t, frame=1))
    assert len(f0) != len(f1) or not np.array_equal(f0, f1)
    other_seed = VirtualScanner(cfg, seed=8).scan(v, t, frame=0)
    assert len(other_seed) != len(f0) or not np.array_equal(other_seed, f0)


def test_scene_is_reused_for_the_same_mesh_and_rebuilt_when_it_moves():
    s = VirtualScanner(noise_free())
    v, t = plane_mesh(0.0)
    s.scan(v, t)
    scene = s._scene
    s.scan(v.copy(), t.copy())
    assert s._scene is scene
    moved = v + [0.0, 0.0, 0.01]  # 10 mm towards the scanner
    depth = s.scan(moved, t)[:, 2]
    assert s._scene is not scene
    np.testing.assert_allclose(depth, DEPTH_M - 0.01, atol=1e-5)


def test_core_mesh_scan_lies_on_the_core():
    import open3d as o3d

    mesh = load_mesh(bodies_dir() / "mannequin_base_roi.ply")
    s = VirtualScanner(noise_free(depth_noise_mm=0.2))
    pts = s.to_mannequin(s.scan_mesh(mesh))
    assert 20_000 < len(pts) < s.n_rays
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
    dist = scene.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()
    assert np.median(dist) < 2e-4 and dist.max() < 1.5e-3  # within noise (0.2 mm along the ray)
    # only the front of the body is seen: every point faces the scanner
    assert pts[:, 2].min() > mesh.vertices[:, 2].min() - 1e-3


@pytest.mark.parametrize("bad, match", [
    ((np.full((3, 3), np.nan), np.array([[0, 1, 2]])), "NaN"),
    ((np.zeros((3, 3)), np.array([[0, 1, 5]])), "vertex that does not exist"),
    ((np.zeros((3, 2)), np.array([[0, 1, 2]])), "vertices"),
])
def test_bad_meshes_are_refused(bad, match):
    with pytest.raises(ValueError, match=match):
        VirtualScanner(noise_free()).scan(*bad)
