import numpy as np
import pytest

from s3d_data import cameras
from s3d_data.agreement import (agreement, agreements, exposed_faces, exposed_rectangles,
                                voxel_silhouette, voxel_silhouettes)
from s3d_data.render import downsample
from s3d_data.voxelize import voxelize

from ..conftest import box_mesh


def test_exposed_faces_counts():
    one = np.zeros((4, 4, 4), bool)
    one[1, 1, 1] = True
    assert exposed_faces(one).shape == (6, 4, 3)
    one[2, 1, 1] = True
    assert exposed_faces(one).shape == (10, 4, 3)
    q = exposed_faces(one)
    assert q.min() == pytest.approx(1 / 4 - 0.5) and q.max() == pytest.approx(3 / 4 - 0.5)


def _random_grid(seed, n=12):
    rng = np.random.default_rng(seed)
    vox = np.zeros((n, n, n), bool)
    for _ in range(6):  # a few overlapping boxes: walls, steps and holes
        lo = rng.integers(0, n - 2, 3)
        vox[tuple(slice(a, a + int(rng.integers(1, n - a))) for a in lo)] = True
    vox &= rng.random(vox.shape) > 0.1
    return vox


def _cells_of_faces(quads, normals, n):
    """The unit faces of rectangles, as a set of (axis, plane, i, j) cell faces."""
    out = set()
    for q, m in zip(quads, normals):
        axis = int(np.argmax(np.abs(m)))
        others = [a for a in range(3) if a != axis]
        g = np.rint((q + 0.5) * n).astype(int)
        lo, hi = g.min(axis=0), g.max(axis=0)
        for i in range(lo[others[0]], hi[others[0]]):
            for j in range(lo[others[1]], hi[others[1]]):
                out.add((axis, int(m[axis]), int(g[0, axis]), i, j))
    return out


@pytest.mark.parametrize("seed", range(4))
def test_rectangles_cover_exactly_the_exposed_faces(seed):
    vox = _random_grid(seed)
    rects, rect_normals = exposed_rectangles(vox)
    faces, face_normals = exposed_faces(vox, with_normals=True)
    assert len(rects) < len(faces)
    got, want = _cells_of_faces(rects, rect_normals, 12), _cells_of_faces(faces, face_normals, 12)
    assert got == want
    # A partition: no face twice.
    areas = [np.prod(np.ptp(np.rint((q + 0.5) * 12), axis=0)[np.abs(m) == 0]) for q, m in zip(rects, rect_normals)]
    assert sum(areas) == len(faces)


def _brute_silhouette(vox, K, R, t, size, ss):
    """Samples inside any front-facing unit face, each tested directly."""
    S = size * ss
    quads, normals = exposed_faces(vox, with_normals=True)
    centre = -R.T @ t
    quads = quads[np.einsum("fi,fi->f", normals, centre - quads[:, 0]) > 0]
    Ks = cameras.scale_intrinsics(K, ss)
    uv = cameras.project_points(quads.reshape(-1, 3), Ks, R, t)[0].reshape(-1, 4, 2) - 0.5
    c, r = np.meshgrid(np.arange(S), np.arange(S))
    hits = np.zeros((S, S), bool)
    def cross(a, b):
        return a[0] * b[1] - a[1] * b[0]

    for q in uv:
        area = cross(q[1] - q[0], q[2] - q[0]) + cross(q[2] - q[0], q[3] - q[0])
        if abs(area) > 1e-12:  # an edge-on face covers nothing its neighbours do not
            edges = [cross(q[(e + 1) % 4] - q[e], (c - q[e, 0], r - q[e, 1])) for e in range(4)]
            hits |= np.all([x * np.sign(area) >= -1e-9 for x in edges], axis=0)
    return hits.reshape(size, ss, size, ss).mean(axis=(1, 3))


def test_silhouettes_equal_the_sample_by_sample_definition():
    vox = _random_grid(7, n=10)
    K = cameras.intrinsics(32, 52.0)
    views = [(0.0, 0.0), (37.0, 25.0), (300.0, 40.0), (90.0, 5.0)]
    Rs, ts = map(np.stack, zip(*(cameras.extrinsics(a, e, 2.0) for a, e in views)))
    sils = voxel_silhouettes(vox, K, Rs, ts, 32, 4)
    for v in range(len(views)):
        np.testing.assert_array_equal(sils[v], _brute_silhouette(vox, K, Rs[v], ts[v], 32, 4))


def test_silhouette_of_full_cube_matches_hand_projection():
    vox = np.zeros((32, 32, 32), bool)
    vox[8:24, 8:24, 8:24] = True  # the cube [-0.25, 0.25]^3
    K = cameras.intrinsics(64, 52.0)
    R, t = cameras.extrinsics(0.0, 0.0, 2.0)
    sil = voxel_silhouette(vox, K, R, t, 64, 4)
    # Seen face-on, the silhouette is the front face, at z = 1.75.
    half = 0.25 * K[0, 0] / 1.75
    assert sil.sum() == pytest.approx((2 * half) ** 2, rel=0.03)
    assert sil[32, 32] == 1 and sil[0, 0] == 0
    assert sil[32, int(32 + half) + 2] == 0 and sil[32, int(32 + half) - 2] == 1


def test_agreement_metric():
    m = np.zeros((4, 4), np.float32)
    m[:2, :2] = 1
    s = np.zeros((4, 4), np.float32)
    s[:2, :] = 1
    iou, cov = agreement(m, s)
    assert iou == pytest.approx(0.5) and cov == 1.0
    assert agreement(np.zeros((2, 2)), np.zeros((2, 2))) == (1.0, 1.0)
    # All views at once, the same numbers as one at a time.
    rng = np.random.default_rng(1)
    masks, sils = rng.random((5, 8, 8)), rng.random((5, 8, 8))
    masks[2] = sils[2] = 0
    iou, cov = agreements(masks, sils)
    assert [(float(a), float(b)) for a, b in zip(iou, cov)] == [agreement(m, x) for m, x in zip(masks, sils)]
    assert iou[2] == cov[2] == 1.0


@pytest.mark.gl
def test_box_voxels_agree_with_rendered_mask(renderer):
    box = box_mesh([-0.25] * 3, [0.25] * 3)
    vox = voxelize(box.vertices, box.faces, 32)
    K = cameras.intrinsics(64, 52.0)
    for az, el in [(0, 0), (35, 20), (290, 40)]:
        R, t = cameras.extrinsics(az, el, 2.0)
        color, depth = renderer.render(box, K, R[None], t[None], zfar=3.0)
        _, mask, _ = downsample(color, depth, 4)
        iou, cov = agreement(mask[0], voxel_silhouette(vox, K, R, t, 64, 4))
        assert iou > 0.97 and cov > 0.99, (az, el, iou, cov)


@pytest.mark.gl
def test_mug_agreement_and_frame_errors_show(renderer, mug):
    vox = voxelize(mug.vertices, mug.faces, 32)
    K = cameras.intrinsics(64, 52.0)
    azs, els = cameras.view_angles(0, "proc-mug-000001")
    Rs, ts = zip(*(cameras.extrinsics(a, e, 2.0) for a, e in zip(azs, els)))
    color, depth = renderer.render(mug, K, np.stack(Rs), np.stack(ts), zfar=3.0)
    _, masks, _ = downsample(color, depth, 4)
    good = np.array([agreement(masks[v], voxel_silhouette(vox, K, Rs[v], ts[v], 64, 4))
                     for v in range(24)])
    assert np.median(good[:, 0]) >= 0.8 and np.median(good[:, 1]) >= 0.97
    # Mirrored voxels (a frame error: x flipped) lose the handle's side.
    flipped = np.array([agreement(masks[v], voxel_silhouette(vox[::-1], K, Rs[v], ts[v], 64, 4))
                        for v in range(24)])
    assert np.median(flipped[:, 1]) < np.median(good[:, 1]) - 0.03
    # Swapping y and z (a y-up/z-up mix-up) is caught at once.
    swapped = np.array([agreement(masks[v], voxel_silhouette(vox.transpose(0, 2, 1), K, Rs[v], ts[v], 64, 4))
                        for v in range(24)])
    assert np.median(swapped[:, 1]) < 0.9
