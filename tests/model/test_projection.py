"""The torch camera and the differentiable projection against CONVENTIONS."""

import numpy as np
import pytest
import torch

from s3d_data import cameras
from s3d_model.projection import (extrinsics, fit_silhouette_size, intrinsics, pixel_rays,
                                  project_points, project_silhouette, rotation_from_angles,
                                  rotation_from_cos_sin, sample_occupancy, scale_intrinsics)

K64 = cameras.intrinsics(64, 52.0)


def _t(x, dtype=torch.float64):
    return torch.as_tensor(np.asarray(x), dtype=dtype)


def test_rotation_matches_numpy():
    rng = np.random.default_rng(0)
    az, el = rng.uniform(-400, 400, 50), rng.uniform(-89, 89, 50)
    R = rotation_from_angles(_t(az), _t(el)).numpy()
    np.testing.assert_allclose(R, cameras.rotation_from_angles(az, el), atol=1e-12)
    R2 = rotation_from_cos_sin(_t(np.cos(np.radians(az))) * 3.0, _t(np.sin(np.radians(az))) * 3.0,
                               _t(el)).numpy()
    np.testing.assert_allclose(R2, R, atol=1e-12)
    # look_at agrees too (the definition behind the closed form)
    for a, e in zip(az[:5], el[:5]):
        Rl, tl = cameras.look_at(cameras.camera_center(a, e, 2.0))
        Rt, tt = extrinsics(_t(a), _t(e), 2.0)
        np.testing.assert_allclose(Rt.numpy(), Rl, atol=1e-12)
        np.testing.assert_allclose(tt.numpy(), tl, atol=1e-12)


def test_intrinsics_and_points_match_numpy():
    np.testing.assert_allclose(intrinsics(64, 52.0, torch.float64).numpy(), K64)
    np.testing.assert_allclose(scale_intrinsics(_t(K64), 0.5).numpy(), cameras.scale_intrinsics(K64, 0.5))
    rng = np.random.default_rng(1)
    pts = rng.uniform(-0.5, 0.5, (20, 3))
    R, t = cameras.extrinsics(30.0, 20.0, 2.0)
    uv, z = cameras.project_points(pts, K64, R, t)
    uv_t, z_t = project_points(_t(pts)[None], _t(K64)[None], _t(R)[None], _t(t)[None])
    np.testing.assert_allclose(uv_t[0].numpy(), uv, atol=1e-9)
    np.testing.assert_allclose(z_t[0].numpy(), z, atol=1e-9)


def test_pixel_rays_pass_through_pixel_centres():
    R, t = cameras.extrinsics(200.0, 35.0, 2.0)
    origin, d = pixel_rays(_t(K64)[None], _t(R)[None], _t(t)[None], 64)
    np.testing.assert_allclose(origin[0].numpy(), cameras.camera_center(200.0, 35.0, 2.0), atol=1e-12)
    pts = (origin[:, None] + 1.7 * d)[0].numpy()          # camera depth 1.7
    uv, z = cameras.project_points(pts, K64, R, t)
    np.testing.assert_allclose(z, 1.7, atol=1e-9)
    v, u = np.divmod(np.arange(64 * 64), 64)
    np.testing.assert_allclose(uv, np.stack([u + 0.5, v + 0.5], 1), atol=1e-9)


def test_sample_occupancy_indexing():
    """voxels[i, j, k] is read at the cell centre ((i+.5)/N-.5, ...), so the
    (W, H, D) order of grid_sample is handled."""
    N = 8
    vox = torch.zeros(1, N, N, N, dtype=torch.float64)
    vox[0, 1, 5, 6] = 1.0
    centre = torch.tensor([[(1.5) / N - 0.5, 5.5 / N - 0.5, 6.5 / N - 0.5]], dtype=torch.float64)
    assert sample_occupancy(vox, centre[None])[0, 0] == pytest.approx(1.0)
    swapped = centre.flip(-1)
    assert sample_occupancy(vox, swapped[None])[0, 0] == pytest.approx(0.0)
    outside = torch.tensor([[[0.6, 0.0, 0.0]]], dtype=torch.float64)
    assert sample_occupancy(torch.ones(1, N, N, N, dtype=torch.float64), outside)[0, 0] == 0.0


def test_single_voxel_appears_where_numpy_projects_it():
    N = 16
    vox = np.zeros((N, N, N), bool)
    vox[12, 3, 9] = True
    centre = (np.array([12, 3, 9]) + 0.5) / N - 0.5
    for az, el in [(0.0, 0.0), (75.0, 30.0), (250.0, 10.0)]:
        R, t = cameras.extrinsics(az, el, 2.0)
        uv, _ = cameras.project_points(centre[None], K64, R, t)
        u, v = uv[0]
        sil = project_silhouette(_t(vox)[None], _t(K64)[None], _t(R)[None], _t(t)[None], 64, 64)[0]
        row, col = np.unravel_index(int(sil.argmax()), sil.shape)
        assert abs(col + 0.5 - u) <= 1.0 and abs(row + 0.5 - v) <= 1.0
        # and the numpy reference silhouette of the cell covers that pixel
        from s3d_data.agreement import voxel_silhouette
        assert voxel_silhouette(vox, K64, R, t, 64)[row, col] > 0


def test_empty_full_and_missing_rays():
    K = _t(K64)[None].float()
    R, t = extrinsics(torch.tensor([10.0]), torch.tensor([20.0]), 2.0)
    assert project_silhouette(torch.zeros(1, 8, 8, 8), K, R, t, 64, 16).max() == 0
    full = project_silhouette(torch.ones(1, 8, 8, 8), K, R, t, 64, 16)[0]
    assert full[32, 32] == pytest.approx(1.0)
    assert full[0, 0] == 0  # the corner ray misses the cube at this distance
    assert 0.1 < full.mean() < 0.6


def test_gradcheck_voxels_and_rotation():
    torch.manual_seed(0)
    vox = torch.rand(2, 4, 4, 4, dtype=torch.float64, requires_grad=True)
    K = _t(cameras.intrinsics(5, 60.0))[None].expand(2, 3, 3).contiguous()
    R = torch.stack([_t(cameras.rotation_from_angles(a, e)) for a, e in [(20.0, 15.0), (130.0, 35.0)]])
    R = (R + 0.01 * torch.randn(2, 3, 3, dtype=torch.float64)).requires_grad_(True)
    t = _t([[0.0, 0.0, 1.6], [0.0, 0.0, 1.6]])

    def f(v, r):
        return project_silhouette(v, K, r, t, 5, depth_samples=7)

    assert torch.autograd.gradcheck(f, (vox, R), eps=1e-6, atol=1e-5)


def _asymmetric_shape(N=32):
    """A body at the centre and an arm on +x (like a mug's handle)."""
    vox = torch.zeros(N, N, N, dtype=torch.float64)
    vox[10:22, 6:26, 10:22] = 1.0
    vox[22:29, 12:20, 14:18] = 1.0
    return vox


@pytest.mark.parametrize("start,sign", [(18.0, -1), (42.0, 1)])
def test_azimuth_gradient_points_to_the_true_pose(start, sign):
    vox = _asymmetric_shape()[None]
    K = _t(cameras.intrinsics(32, 52.0))[None]
    t = _t([[0.0, 0.0, 2.0]])
    target = project_silhouette(vox, K, rotation_from_angles(_t([30.0]), _t([20.0])), t, 32, 64)
    az = _t([start]).requires_grad_(True)
    pred = project_silhouette(vox, K, rotation_from_angles(az, _t([20.0])), t, 32, 64)
    ((pred - target) ** 2).mean().backward()
    assert az.grad.item() * sign > 0, az.grad  # gradient descent moves az towards 30


def test_elevation_gradient_points_to_the_true_pose():
    vox = _asymmetric_shape()[None]
    K = _t(cameras.intrinsics(32, 52.0))[None]
    t = _t([[0.0, 0.0, 2.0]])
    target = project_silhouette(vox, K, rotation_from_angles(_t([60.0]), _t([25.0])), t, 32, 64)
    el = _t([10.0]).requires_grad_(True)
    pred = project_silhouette(vox, K, rotation_from_angles(_t([60.0]), el), t, 32, 64)
    ((pred - target) ** 2).mean().backward()
    assert el.grad.item() < 0


def test_chunked_equals_whole():
    torch.manual_seed(1)
    vox = torch.rand(2, 8, 8, 8)
    K = _t(K64)[None].expand(2, 3, 3).float()
    R, t = extrinsics(torch.tensor([5.0, 300.0]), torch.tensor([0.0, 40.0]), 2.0)
    a = project_silhouette(vox, K, R, t, 16 * 4, 12)
    b = project_silhouette(vox, K, R, t, 16 * 4, 12, chunk_pixels=700)
    torch.testing.assert_close(a, b)


def test_ground_truth_projection_matches_rendered_masks(mug_dataset):
    """Projecting the stored voxels through the stored K, R, t reproduces the
    rendered masks (CONVENTIONS end to end): median soft IoU >= 0.8."""
    from s3d_data import shards
    from s3d_model.metrics import soft_iou

    vox, K, R, t, masks = [], [], [], [], []
    for view in shards.iter_views(mug_dataset, "train"):
        if view["view"] % 5:
            continue
        vox.append(torch.from_numpy(view["voxels"].astype(np.float32)))
        K.append(_t(view["K"], torch.float32))
        R.append(_t(view["R"], torch.float32))
        t.append(_t(view["t"], torch.float32))
        masks.append(torch.from_numpy(np.array(view["mask"])))
    sil = project_silhouette(torch.stack(vox), torch.stack(K), torch.stack(R), torch.stack(t),
                             64, depth_samples=64)
    iou = soft_iou(sil, torch.stack(masks))
    assert len(iou) >= 50
    assert float(iou.median()) >= 0.8, float(iou.median())
    # the same voxels mirrored in x (handle on the wrong side) agree much less:
    # the check can fail
    mirrored = soft_iou(project_silhouette(torch.stack(vox).flip(1), torch.stack(K), torch.stack(R),
                                           torch.stack(t), 64, depth_samples=64), torch.stack(masks))
    assert float(mirrored.median()) < float(iou.median()) - 0.1


def test_drc_rays_stop_with_the_probability_of_their_samples():
    # a uniform grid of occupancy p: a ray crossing the cube sees S samples of p
    R, t = extrinsics(torch.tensor([0.0]), torch.tensor([0.0]), 2.0)
    K = intrinsics(16, 40.0)[None]
    V = torch.full((1, 32, 32, 32), 0.1)
    drc = project_silhouette(V, K, R, t, 16, 32, ray="drc")
    mx = project_silhouette(V, K, R, t, 16, 32)
    centre = drc[0, 8, 8]
    assert torch.isclose(centre, torch.tensor(1 - 0.9 ** 32), atol=1e-4)
    assert torch.allclose(mx[0, 8, 8], torch.tensor(0.1))
    # every cell along the central ray gets a gradient, not only the largest sample's
    reached = {}
    for ray in ("drc", "max"):
        V = torch.full((1, 32, 32, 32), 0.1, requires_grad=True)
        project_silhouette(V, K, R, t, 16, 32, ray=ray)[0, 8, 8].backward()
        reached[ray] = int((V.grad[0].sum((0, 1)) > 0).sum())
    assert reached["drc"] == 32 and reached["max"] < 16
    with pytest.raises(ValueError, match="ray"):
        project_silhouette(V, K, R, t, 16, 32, ray="mean")


def test_a_stretched_projection_is_the_projection_of_the_stretched_grid():
    from s3d_model.fitting import stretch
    from s3d_model.projection import camera_translation, intrinsics, rotation_from_angles
    V = torch.zeros(2, 32, 32, 32)
    V[:, 8:24, 10:22, 12:20] = 1.0
    s = torch.tensor([[0.6, 1.3, 0.8], [1.2, 0.7, 1.0]])
    K = intrinsics(32, 40.0).expand(2, 3, 3)
    R = rotation_from_angles(torch.tensor([30.0, 200.0]), torch.tensor([20.0, 5.0]))
    t = camera_translation(2, 2.0)
    direct = project_silhouette(V, K, R, t, 32, 64, scale=s)
    resampled = project_silhouette(stretch(V, torch.log(s)), K, R, t, 32, 64)
    plain = project_silhouette(V, K, R, t, 32, 64)
    assert (direct - resampled).abs().mean() < 0.01      # one interpolation fewer, that is all
    assert (direct - plain).abs().mean() > 0.03


@pytest.mark.parametrize("fit_size, H, expect", [
    (0, 64, 32),     # 0: the run's silhouette size
    (64, 64, 64), (64, 128, 64),
    (64, 96, 48),    # 64 does not divide 96: the largest size below it that does
    (24, 64, 16), (256, 64, 64), (4, 64, 8)])
def test_the_fit_size_is_the_finest_the_masks_allow(fit_size, H, expect):
    size = fit_silhouette_size(fit_size, 32, H)
    assert size == expect and H % size == 0
