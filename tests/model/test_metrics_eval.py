"""The metrics (s3d_model.metrics) on hand-built cases, arrays and tensors alike."""

import math

import numpy as np
import pytest
import torch

from s3d_data.cameras import rotation_from_angles
from s3d_model import metrics as M

N = 32


def box(lo, hi, n=N):
    g = np.zeros((n, n, n), bool)
    g[lo:hi, lo:hi, lo:hi] = True
    return g


# --------------------------------------------------------------------------- IoU

def test_iou_of_known_grids():
    a = np.zeros((N, N, N), np.float32)
    b = np.zeros((N, N, N), bool)
    a[0:2, 0:2, 0:2] = 0.9           # 8 cells
    b[1:3, 0:2, 0:2] = True          # 8 cells, 4 shared
    assert M.voxel_iou(a, b, 0.5) == pytest.approx(4 / 12)
    assert M.voxel_iou(a, b, 0.95) == 0.0            # nothing predicted, 8 true
    assert M.voxel_iou(np.zeros_like(a), np.zeros_like(b)) == 1.0  # both empty
    assert M.voxel_iou(b.astype(np.float32), b, 0.5) == 1.0
    # "> threshold": a value equal to the threshold is empty
    assert M.voxel_iou(np.full((N, N, N), 0.5, np.float32), np.ones((N, N, N), bool), 0.5) == 0.0
    # batched, and the same as the torch metric of s3d_model.metrics
    batch = np.stack([a, b.astype(np.float32) * 0.7])
    tgt = np.stack([b, b])
    np.testing.assert_allclose(M.voxel_iou(batch, tgt, 0.5), [4 / 12, 1.0])
    np.testing.assert_allclose(
        M.voxel_iou(batch, tgt, 0.5),
        M.voxel_iou(torch.from_numpy(batch), torch.from_numpy(tgt), 0.5).numpy(), rtol=1e-6)


def test_sweep_and_choice():
    # occupancy 0.2 on the true 16^3 box, 0.6 on a shell around it
    gt = box(8, 24)
    pred = np.where(box(6, 26), 0.6, 0.0).astype(np.float32)
    pred[gt] = 0.2
    sweep = M.iou_sweep(pred[None], gt[None], (0.1, 0.3, 0.7))
    assert sweep[0.1] == pytest.approx(16 ** 3 / 20 ** 3)
    assert sweep[0.3] == 0.0 and sweep[0.7] == 0.0
    th, _ = M.choose_threshold(pred[None], gt[None], (0.1, 0.3, 0.7))
    assert th == 0.1
    # ties go to the threshold nearest 0.5
    th, _ = M.choose_threshold(gt[None].astype(np.float32), gt[None], (0.2, 0.45, 0.6, 0.9))
    assert th == 0.45
    assert M.DEFAULT_THRESHOLDS[0] == 0.05 and M.DEFAULT_THRESHOLDS[-1] == 0.95
    assert len(M.DEFAULT_THRESHOLDS) == 19
    # the validation's sweeps pick by the same rule
    assert M.best_threshold({0.2: 0.5, 0.3: 0.5, 0.7: 0.1}) == (0.3, 0.5)


def test_threshold_is_chosen_on_val_not_test():
    """Val's best threshold is 0.3, test's would be 0.7: the protocol must use
    0.3 on test (and so report less than test's own best)."""
    gt = box(8, 24)
    ring = box(6, 26) & ~gt
    # val: the object at 0.4, a halo of false positives at 0.2 -> best in (0.2, 0.4)
    val = np.where(gt, 0.4, np.where(ring, 0.2, 0.0)).astype(np.float32)
    # test: the object at 0.8, a halo at 0.6 -> best in (0.6, 0.8)
    test = np.where(gt, 0.8, np.where(ring, 0.6, 0.0)).astype(np.float32)
    ths = (0.3, 0.5, 0.7)
    res = M.threshold_on_val(val[None], gt[None], test[None], gt[None], ths)
    assert res["threshold"] == 0.3
    assert res["val_iou"] == 1.0
    assert M.choose_threshold(test[None], gt[None], ths)[0] == 0.7  # what test would pick
    assert res["test_iou"] == pytest.approx(16 ** 3 / 20 ** 3)      # 0.3 keeps the halo
    assert res["test_iou"] < M.iou_sweep(test[None], gt[None], ths)[0.7]
    np.testing.assert_allclose(res["test_per_item"], [res["test_iou"]])


# --------------------------------------------------------------------------- pose

def test_rotation_error_of_known_rotations():
    R = rotation_from_angles
    assert M.rotation_error_deg(R(30, 20), R(30, 20)) == pytest.approx(0, abs=1e-6)
    # azimuth wrap-around: 350 and 10 are 20 deg apart, at elevation 0
    assert M.rotation_error_deg(R(350, 0), R(10, 0)) == pytest.approx(20)
    assert M.rotation_error_deg(R(-5, 0), R(355, 0)) == pytest.approx(0, abs=1e-6)
    assert M.rotation_error_deg(R(0, 0), R(180, 0)) == pytest.approx(180)
    assert M.rotation_error_deg(R(0, 0), R(0, 30)) == pytest.approx(30)
    # the formula arccos((tr(R_pred^T R_gt) - 1) / 2) for a rotation by theta about any axis
    rng = np.random.default_rng(0)
    for theta in (1.0, 45.0, 90.0, 179.0):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        th = math.radians(theta)
        Q = np.eye(3) + math.sin(th) * Kx + (1 - math.cos(th)) * Kx @ Kx
        A = R(rng.uniform(0, 360), rng.uniform(0, 40))
        assert M.rotation_error_deg(Q @ A, A) == pytest.approx(theta, abs=1e-6)
    # batched, and as the torch metric of s3d_model.metrics
    az = np.array([0.0, 350.0, 90.0, 200.0])
    el = np.array([0.0, 10.0, 40.0, 5.0])
    a, b = R(az, el), R(np.remainder(az + [20, 20, 180, 0], 360), el)
    got = M.rotation_error_deg(a, b)
    ref = M.rotation_error_deg(torch.from_numpy(a), torch.from_numpy(b)).numpy()
    np.testing.assert_allclose(got, ref, atol=1e-6)
    # the same elevation: the relative rotation is about world y, by the azimuth step
    np.testing.assert_allclose(got, [20.0, 20.0, 180.0, 0.0], atol=1e-6)


def test_azimuth_error_wraps():
    np.testing.assert_allclose(M.azimuth_error_deg([359.0, 1.0, 90.0, 0.0, -10.0],
                                                   [1.0, 359.0, 270.0, 720.0, 350.0]),
                               [2.0, 2.0, 180.0, 0.0, 0.0], atol=1e-9)


def test_one_definition_for_arrays_and_tensors():
    err = np.array([10.0, 20.0, 29.9, 30.0, 100.0, 3.0])
    a, t = M.pose_summary(err), M.pose_summary(torch.from_numpy(err))
    assert a["acc_pi6"] == t["acc_pi6"] and a["mean_deg"] == pytest.approx(t["mean_deg"])
    # the median of an even count: numpy's mean of the middle two, torch's lower one
    assert a["median_deg"] == pytest.approx(24.95) and t["median_deg"] == 20.0
    az, gt = np.array([10.0, 300.0, 200.0]), np.array([12.0, 60.0, 20.0])
    assert M.pose_failures(err[:3] * 6, az, gt) == M.pose_failures(
        torch.from_numpy(err[:3] * 6), torch.from_numpy(az), torch.from_numpy(gt))
    assert M.circular_spread_deg(az) == pytest.approx(M.circular_spread_deg(torch.from_numpy(az)))
    masks = np.random.default_rng(0).random((3, 8, 8))
    other = masks[::-1].copy()
    np.testing.assert_allclose(M.soft_iou(masks, other),
                               M.soft_iou(torch.from_numpy(masks), torch.from_numpy(other))
                               .numpy(), rtol=1e-6)


def test_pose_summary_and_failures():
    s = M.pose_summary([10.0, 20.0, 29.9, 30.0, 100.0])
    assert s["median_deg"] == 29.9 and s["acc_pi6"] == pytest.approx(0.6)
    assert s["mean_deg"] == pytest.approx(np.mean([10, 20, 29.9, 30, 100]))
    # view 0 right; view 1 mirrored (az 300 for 60); view 2 flipped (az 200 for 20)
    err = np.array([5.0, 120.0, 180.0])
    f = M.pose_failures(err, [10.0, 300.0, 200.0], [12.0, 60.0, 20.0])
    assert f == {"wrong": pytest.approx(2 / 3), "mirror": pytest.approx(1 / 3),
                 "flip": pytest.approx(1 / 3)}


def test_best_constant_pose_is_chosen_on_the_given_rotations():
    Rs = rotation_from_angles(np.full(5, 90.0), np.full(5, 20.0))
    assert M.best_constant_pose(Rs, (0.0, 40.0)) == (90.0, 20.0)


# --------------------------------------------------------------------------- Hausdorff

def test_mean_hausdorff_of_known_clouds():
    a = np.array([[0.0, 0.0, 0.0]])
    b = np.array([[1.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    # a -> b: 1; b -> a: (1 + 3) / 2 = 2; the paper's symmetric mean: 1.5
    # (the classical max-Hausdorff would be 3)
    assert M.directed_mean_distance(a, b) == 1.0
    assert M.directed_mean_distance(b, a) == 2.0
    assert M.mean_hausdorff(a, b) == 1.5 == M.mean_hausdorff(b, a)
    assert M.mean_hausdorff(b, b) == 0.0
    # a unit grid against itself shifted by 0.5 along x
    g = np.stack(np.meshgrid(*[np.arange(4.0)] * 3, indexing="ij"), -1).reshape(-1, 3)
    assert M.mean_hausdorff(g, g + [0.5, 0, 0]) == pytest.approx(0.5)
    assert M.mean_hausdorff(np.zeros((0, 3)), np.zeros((0, 3))) == 0.0
    assert math.isnan(M.mean_hausdorff(a, np.zeros((0, 3))))


def test_surface_points_of_a_box_and_grid_hausdorff():
    big, small = box(8, 24), box(12, 20)     # [-0.25, 0.25]^3 and [-0.125, 0.125]^3
    pts = M.surface_points(big.astype(np.float32), 0.5, 4000, seed=1)
    assert pts.shape == (4000, 3)
    inf = np.abs(pts).max(1)
    assert inf.max() <= 0.25 + 1e-9 and np.median(inf) == pytest.approx(0.25, abs=1e-9)
    # from the small box every point is 0.125 from the big one's face (a little less at
    # the bevelled edges); from the big box's face borders the nearest point of the
    # small box is farther (up to 0.125 * sqrt(3) at the corners): the mean lies between
    d = M.grid_hausdorff(big.astype(np.float32), small, 0.5, n=4000)
    assert 0.125 < d < 0.15
    assert M.directed_mean_distance(M.surface_points(small.astype(np.float32), 0.5, 4000),
                                    pts) == pytest.approx(0.125, abs=0.005)
    # the same surface sampled twice: the sampling floor, about 0.2 cells at 8192 points
    assert M.grid_hausdorff(big.astype(np.float32), big, 0.5) < 0.01
    # no cell above the threshold: no surface, NaN (reported as a count)
    assert math.isnan(M.grid_hausdorff(np.zeros((N, N, N), np.float32), big, 0.5))
    # the same seed, the same points
    np.testing.assert_array_equal(pts, M.surface_points(big.astype(np.float32), 0.5, 4000, 1))


def test_charts_and_pil_surfaces_draw():
    from s3d_model import viz
    img = viz.error_histogram(np.array([5.0, 40.0, 170.0]))
    assert img.size[0] > 300 and img.getbbox() is not None
    assert viz.azimuth_scatter([10.0, 200.0], [12.0, 160.0]).size == (400, 400)
    assert viz.elevation_histogram([10.0], [12.0], (0, 40)).size[1] > 200
    from s3d_data.cameras import extrinsics, intrinsics
    R, t = extrinsics(30.0, 20.0, 2.0)
    mesh = M.surface_mesh(box(8, 24).astype(np.float32), 0.5)
    im = viz._render_pil(*mesh, intrinsics(64, 52.0), R, t, 64, viz.PRED_COLOR)
    covered = (im < 250).any(-1)
    assert 0.1 < covered.mean() < 0.6 and not covered[0].any()   # the box, centred


# --------------------------------------------------------------------------- spread, hull, symmetry

def _grid(fn, n=32):
    c = (np.arange(n) + 0.5) / n - 0.5
    x, y, z = np.meshgrid(c, c, c, indexing="ij")
    return fn(x, y, z)


def test_shape_spread_is_one_for_one_shape_and_lower_for_many():
    box = _grid(lambda x, y, z: (abs(x) < 0.3) & (abs(y) < 0.3) & (abs(z) < 0.3))
    thin = _grid(lambda x, y, z: (abs(x) < 0.1) & (abs(y) < 0.3) & (abs(z) < 0.3))
    assert M.shape_spread(np.stack([box, box, box])) == 1.0
    s = M.shape_spread(np.stack([box, thin]))
    assert abs(s - thin.sum() / box.sum()) < 1e-6
    assert np.isnan(M.shape_spread(box[None]))


def test_the_visual_hull_keeps_what_projects_into_the_mask():
    from s3d_data.cameras import extrinsics, intrinsics
    full = np.ones((32, 32, 32), np.float32) * 0.8
    K = intrinsics(32, 52.0)
    R, t = extrinsics(0.0, 0.0, 2.0)     # camera on +z: the mask constrains x and y
    mask = np.zeros((32, 32), np.float32)
    mask[:, 16:] = 1.0                   # the right half of the image: x > 0
    hull = M.visual_hull(full, mask[None], K[None], R[None], t[None])[0]
    x = _grid(lambda x, y, z: x)
    assert (hull[x > 0.05] == 0.8).all() and (hull[x < -0.05] == 0).all()


def test_symmetry_sets_and_the_symmetric_error():
    from s3d_data.cameras import rotation_from_angles
    box = _grid(lambda x, y, z: (abs(x) < 0.4) & (abs(y) < 0.3) & (abs(z) < 0.2))
    cyl = _grid(lambda x, y, z: (x ** 2 + z ** 2 < 0.16) & (abs(y) < 0.4))
    mug = _grid(lambda x, y, z: (x ** 2 + z ** 2 < 0.04) & (abs(y) < 0.4))
    handle = mug | _grid(lambda x, y, z: (x > 0.15) & (x < 0.45) & (abs(y) < 0.3) & (abs(z) < 0.08))
    assert sorted(M.symmetry_set(box, "x")) == [(0.0, False), (0.0, True), (180.0, False),
                                                (180.0, True)]
    assert len(M.symmetry_set(cyl)) == 24                       # every 15 deg
    assert M.symmetry_set(handle, "z") == [(0.0, False), (0.0, True)]
    # the mirror about x = 0 makes az and -az equivalent; about z = 0, az and 180 - az
    R = rotation_from_angles(30.0, 20.0)
    for plane, az in (("x", -30.0), ("z", 150.0)):
        eq = M.equivalent_rotations(R, [(0.0, False), (0.0, True)], plane)
        np.testing.assert_allclose(eq[1], rotation_from_angles(az, 20.0), atol=1e-12)
        assert M.symmetric_rotation_error_deg(rotation_from_angles(az, 20.0), R,
                                              [(0.0, False), (0.0, True)], plane) < 1e-5
    # a box's 180 deg turn is forgiven; az 30 has the equivalents 210, -30 and 150,
    # so az 90 is 60 deg from the nearest
    sym = M.symmetry_set(box, "x")
    assert M.symmetric_rotation_error_deg(rotation_from_angles(210.0, 20.0), R, sym, "x") < 1e-5
    assert abs(M.symmetric_rotation_error_deg(rotation_from_angles(90.0, 20.0), R, sym, "x")
               - 60.0) < 1e-6


def test_silhouette_equivalents_and_the_silhouette_aware_error():
    from s3d_data.cameras import extrinsics, intrinsics
    K = intrinsics(64, 52.0)
    cyl = _grid(lambda x, y, z: (x ** 2 + z ** 2 < 0.16) & (abs(y) < 0.4))
    mug = _grid(lambda x, y, z: (x ** 2 + z ** 2 < 0.04) & (abs(y) < 0.4))
    handle = mug | _grid(lambda x, y, z: (x > 0.15) & (x < 0.45) & (abs(y) < 0.3) & (abs(z) < 0.08))
    R, t = extrinsics(30.0, 20.0, 2.0)
    assert M.silhouette_equivalent_angles(cyl, K, R, t, 64) == [15.0 * k for k in range(24)]
    # the handle seen in profile tells every turn apart; pointing along the view
    # (hidden in front of or behind the body) it cannot tell the half turn
    side = extrinsics(45.0, 0.0, 2.0)
    along = extrinsics(90.0, 0.0, 2.0)
    assert M.silhouette_equivalent_angles(handle, K, *side, 64) == [0.0]
    angles = M.silhouette_equivalent_angles(handle, K, *along, 64)
    assert 180.0 in angles and 90.0 not in angles
    turned = along[0] @ M.rotation_about_up(180.0)
    assert M.rotation_error_deg(turned, along[0]) == pytest.approx(180.0, abs=1e-6)
    assert M.silhouette_rotation_error_deg(turned, along[0], angles) < 1e-5
    assert M.silhouette_rotation_error_deg(turned, side[0], [0.0]) == pytest.approx(
        M.rotation_error_deg(turned, side[0]), abs=1e-9)
