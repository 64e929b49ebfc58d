"""Metrics of shape and viewpoint: one definition each, for the evaluation
protocol (``s3d-eval``) and the validation during training alike.

Every function takes numpy arrays, or torch tensors: the validation's fast
path, which stays on the training device and keeps the network's float32;
the two give the same numbers up to rounding.  Where the arithmetic differs
between the two (the trace of R_pred R_gt^T), the torch form is the one the
training log has always used, so logged runs stay comparable.  The one
difference beyond rounding: :func:`median` of an even number of values is
numpy's mean of the two middle ones for arrays, torch's lower one for
tensors (the training log's, again).

The protocol (Mees et al., IROS 2019, and issue 8):

- Shape: mean voxel IoU of ``occupancy > threshold`` against the
  ground-truth voxels.  The threshold is chosen on the **val** split (a
  sweep over :data:`DEFAULT_THRESHOLDS`, best mean IoU) and then applied
  unchanged to the test split: :func:`threshold_on_val`.  Never choose it
  on the split that is reported.  The validation during training sweeps the
  coarser :data:`VALIDATION_THRESHOLDS`.
- Pose: geodesic distance ``arccos((trace(R_pred^T R_gt) - 1) / 2)`` in
  degrees (:func:`rotation_error_deg`), summarised as the median (Med-Err)
  and the share under 30 deg (Acc pi/6) by :func:`pose_summary`.
- Surfaces: the paper's symmetric Hausdorff distance, which is a *mean*
  distance: each direction is the mean distance from the points of one cloud
  to the nearest point of the other, and the two directions are averaged
  (:func:`mean_hausdorff`).  The clouds are sampled uniformly by area from
  the marching-cubes surfaces of the grids (:func:`surface_points`), in the
  units of the normalised object (longest side 1); multiply by the object's
  size in metres times 1000 for millimetres.
"""

from __future__ import annotations

import math
import sys

import numpy as np
from scipy.ndimage import map_coordinates
from scipy.spatial import cKDTree

from s3d_data.cameras import project_points, rotation_from_angles
from s3d_data.meanshape import occupancy_surface

DEFAULT_THRESHOLDS = tuple(round(0.05 * i, 2) for i in range(1, 20))
"""Thresholds of the protocol's sweep: 0.05, 0.10, ..., 0.95."""

VALIDATION_THRESHOLDS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7)
"""The validation's sweep during training: seven thresholds (each one more
pass over the val grids every ``val_every`` steps), enough to see where the
protocol's choice will fall."""

ACC_DEG = 30.0
"""The angle of Acc pi/6."""

DEFAULT_POINTS = 8192
"""Points per surface: two independent samplings of one surface are then
about 0.007 apart (0.2 cells of a 32^3 grid), the sampling floor."""


def _xp(x):
    """numpy, or torch for a tensor (already loaded then: never load it here)."""
    return sys.modules["torch"] if type(x).__module__.startswith("torch") else np


def _f64(x):
    return x.double() if _xp(x) is not np else np.asarray(x, np.float64)


def median(x) -> float:
    """The median of the values of ``x``: numpy's for arrays (the mean of
    the two middle values of an even count), torch's for tensors (the lower
    of the two)."""
    return float(x.median()) if _xp(x) is not np else float(np.median(x))


# --------------------------------------------------------------------------- shape

def soft_iou(a, b):
    """Soft IoU ``sum(min) / sum(max)`` per item of (B, ...) values in
    [0, 1] (1 where both are empty).  Returns (B,)."""
    xp = _xp(a)
    a, b = a.reshape(len(a), -1), b.reshape(len(b), -1)
    if xp is not np:
        a, b = a.float(), b.float()
    inter = xp.minimum(a, b).sum(1)
    union = xp.maximum(a, b).sum(1)
    return xp.where(union > 0, inter / union.clip(min=1e-12), 1.0)


def voxel_iou(pred, target, threshold=0.5):
    """IoU of ``pred > threshold`` against ``target`` (non-zero = occupied)
    per item.

    pred: (B, N, N, N) (or (N, N, N)) occupancy; target: the same shape.
    Returns (B,) (a float for a single grid), float64 for arrays, float32
    for tensors; 1 where both are empty.
    """
    xp = _xp(pred)
    single = pred.ndim == 3
    p = (pred > threshold).reshape(1 if single else len(pred), -1)
    t = (target != 0).reshape(p.shape)
    inter, union = (p & t).sum(1), (p | t).sum(1)
    iou = xp.where(union > 0, inter / union.clip(min=1), 1.0)
    return float(iou[0]) if single else iou


def iou_sweep(pred, target, thresholds=DEFAULT_THRESHOLDS):
    """Mean voxel IoU at each threshold: dict threshold -> mean IoU."""
    return {float(th): float(voxel_iou(pred, target, th).mean()) for th in thresholds}


def best_threshold(sweep):
    """(threshold, IoU) of the best entry of an :func:`iou_sweep` dict; ties
    go to the threshold nearest 0.5 (then the lower one)."""
    if not sweep:
        raise ValueError("best_threshold: no thresholds")
    best = max(sweep.values())
    tied = [float(th) for th, v in sweep.items() if v >= best - 1e-12]
    th = min(tied, key=lambda t: (abs(t - 0.5), t))
    return th, float(sweep[th])


def choose_threshold(pred, target, thresholds=DEFAULT_THRESHOLDS):
    """The threshold with the best mean IoU of ``pred`` against ``target``
    (:func:`best_threshold`).  Returns (threshold, sweep)."""
    sweep = iou_sweep(pred, target, thresholds)
    return best_threshold(sweep)[0], sweep


def threshold_on_val(val_pred, val_target, test_pred, test_target,
                     thresholds=DEFAULT_THRESHOLDS):
    """The protocol: choose the threshold on val, apply it unchanged to test.

    Returns dict ``threshold``, ``val_sweep`` (threshold -> mean val IoU),
    ``val_iou`` (at the threshold), ``test_iou`` (mean) and
    ``test_per_item`` ((B,) IoUs of the test items).
    """
    th, sweep = choose_threshold(val_pred, val_target, thresholds)
    per = voxel_iou(test_pred, test_target, th)
    return {"threshold": th, "val_sweep": sweep, "val_iou": sweep[th],
            "test_iou": float(np.mean(per)), "test_per_item": per}


# --------------------------------------------------------------------------- pose

def rotation_error_deg(R_pred, R_gt):
    """Geodesic angle ``arccos((trace(R_pred^T R_gt) - 1) / 2)`` in degrees.

    R_pred, R_gt: (..., 3, 3).  Returns (...,) in [0, 180]: float64 for
    arrays (a float for single matrices), R_pred's dtype for tensors.
    """
    xp = _xp(R_pred)
    if xp is np:
        tr = np.einsum("...ij,...ij->...", _f64(R_pred), _f64(R_gt))  # trace(A^T B)
    else:
        rel = R_pred.double() @ R_gt.double().transpose(-1, -2)
        tr = rel.diagonal(dim1=-2, dim2=-1).sum(-1)
    err = xp.rad2deg(xp.arccos(((tr - 1.0) / 2.0).clip(-1.0, 1.0)))
    if xp is not np:
        return err.to(R_pred.dtype)
    return float(err) if np.ndim(err) == 0 else err


def azimuth_error_deg(az_pred, az_gt):
    """Absolute azimuth difference on the circle, degrees in [0, 180]."""
    xp = _xp(az_pred)
    if xp is np:
        az_pred, az_gt = _f64(az_pred), _f64(az_gt)
    d = xp.remainder(az_pred - az_gt, 360.0)
    return xp.minimum(d, 360.0 - d)


def pose_summary(err_deg):
    """Med-Err (:func:`median`), Acc pi/6 (share of errors < 30 deg) and the
    mean of (N,) errors; NaN for none."""
    err = _f64(err_deg).reshape(-1)
    if len(err) == 0:
        return {"median_deg": math.nan, "acc_pi6": math.nan, "mean_deg": math.nan}
    return {"median_deg": median(err), "acc_pi6": float((err < ACC_DEG).sum()) / len(err),
            "mean_deg": float(err.mean())}


def pose_failures(err_deg, az_pred, az_gt, tol=ACC_DEG):
    """How the wrong poses are wrong, as shares of all views: ``wrong``
    (geodesic error >= tol), ``mirror`` (wrong, and the azimuth within tol of
    the mirror -az of the truth: the left/right ambiguity of near-symmetric
    silhouettes) and ``flip`` (wrong, not mirror, azimuth within tol of
    az + 180: front/back).  NaN for no views."""
    err = _f64(err_deg).reshape(-1)
    n = len(err)
    if n == 0:
        return {"wrong": math.nan, "mirror": math.nan, "flip": math.nan}
    az_pred, az_gt = _f64(az_pred).reshape(-1), _f64(az_gt).reshape(-1)
    wrong = err >= tol
    mirror = azimuth_error_deg(az_pred, -az_gt) < tol
    flip = azimuth_error_deg(az_pred, az_gt + 180.0) < tol
    return {"wrong": float(wrong.sum()) / n, "mirror": float((wrong & mirror).sum()) / n,
            "flip": float((wrong & flip & ~mirror).sum()) / n}


def circular_spread_deg(az_deg):
    """Circular standard deviation of azimuths, degrees: 0 for identical
    angles, 26 for a uniform spread over 90 deg, and at most 213 (the mean
    resultant length is clipped at 1e-3; evenly spread angles reach it)."""
    xp = _xp(az_deg)
    a = xp.deg2rad(_f64(az_deg))
    r = float(xp.sqrt(xp.cos(a).mean() ** 2 + xp.sin(a).mean() ** 2).clip(1e-3, 1.0))
    return float(math.degrees(math.sqrt(max(0.0, -2.0 * math.log(r)))))


def rotations(azimuth_deg, elevation_deg):
    """R (..., 3, 3) of views (az, el) (CONVENTIONS, "Camera")."""
    return rotation_from_angles(azimuth_deg, elevation_deg)


def best_constant_pose(R_val, elevation_range, az_step=15.0, n_el=5):
    """The single pose (az, el) with the lowest median error on ``R_val``
    (N, 3, 3), searched on a grid over the azimuths and ``elevation_range``
    (lo, hi) degrees: the pose floor, chosen on val like the threshold.
    Returns (azimuth_deg, elevation_deg)."""
    R_val = np.asarray(R_val, dtype=np.float64)
    lo, hi = float(elevation_range[0]), float(elevation_range[1])
    best = None
    for az in np.arange(0.0, 360.0, az_step):
        for el in np.linspace(lo, hi, n_el):
            med = float(np.median(rotation_error_deg(rotations(az, el)[None], R_val)))
            if best is None or med < best[0] - 1e-12:
                best = (med, float(az), float(el))
    return best[1], best[2]


# --------------------------------------------------------------------------- surfaces

def surface_mesh(grid, level=0.5):
    """Marching-cubes surface of an occupancy grid at ``level``, in the
    object frame (cell centres as CONVENTIONS).  Returns (vertices (V, 3),
    faces (F, 3)); empty when no cell reaches ``level`` or all do."""
    return occupancy_surface(np.asarray(grid, dtype=np.float32), level=level)


def sample_surface(vertices, faces, n=DEFAULT_POINTS, seed=0):
    """``n`` points drawn uniformly by area from a triangle mesh (seeded).
    Returns (n, 3) float64, or (0, 3) for a mesh without area."""
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces, dtype=np.int64)
    if len(F) == 0:
        return np.zeros((0, 3))
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    total = area.sum()
    if not np.isfinite(total) or total <= 0:
        return np.zeros((0, 3))
    rng = np.random.default_rng(seed)
    tri = rng.choice(len(F), size=n, p=area / total)
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    return a[tri] + u[:, None] * (b[tri] - a[tri]) + v[:, None] * (c[tri] - a[tri])


def surface_points(grid, level=0.5, n=DEFAULT_POINTS, seed=0):
    """Point cloud of the marching-cubes surface of ``grid`` at ``level``
    (normalised object units).  (0, 3) when the surface is empty."""
    return sample_surface(*surface_mesh(grid, level), n=n, seed=seed)


def directed_mean_distance(a, b):
    """Mean over the points of ``a`` (P, 3) of the distance to the nearest
    point of ``b`` (Q, 3)."""
    a, b = np.asarray(a, np.float64).reshape(-1, 3), np.asarray(b, np.float64).reshape(-1, 3)
    if len(a) == 0:
        return 0.0
    if len(b) == 0:
        return math.inf
    d, _ = cKDTree(b).query(a, k=1)
    return float(np.mean(d))


def mean_hausdorff(a, b):
    """The paper's symmetric Hausdorff distance between point clouds:
    ``(mean_a min_b |a - b| + mean_b min_a |a - b|) / 2``.

    0 for two empty clouds, NaN when exactly one is empty (no surface to
    compare; counted separately by the report)."""
    a, b = np.asarray(a, np.float64).reshape(-1, 3), np.asarray(b, np.float64).reshape(-1, 3)
    if len(a) == 0 and len(b) == 0:
        return 0.0
    if len(a) == 0 or len(b) == 0:
        return math.nan
    return 0.5 * (directed_mean_distance(a, b) + directed_mean_distance(b, a))


def grid_hausdorff(pred, target, threshold=0.5, n=DEFAULT_POINTS, seed=0):
    """:func:`mean_hausdorff` between the surfaces of ``pred`` at
    ``threshold`` and of ``target`` (bool voxels) at 0.5."""
    return mean_hausdorff(surface_points(pred, threshold, n, seed),
                          surface_points(np.asarray(target, np.float32), 0.5, n, seed + 1))


# --------------------------------------------------------------------------- spread, carving

def shape_spread(grids) -> float:
    """How alike a set of shapes is: the mean voxel IoU over all pairs of
    (M, N, N, N) bool grids (1.0 when all are the same, as the mean shape
    given for every input; NaN for fewer than two)."""
    g = np.asarray(grids, dtype=bool).reshape(len(grids), -1).astype(np.float32)
    if len(g) < 2:
        return math.nan
    inter = g @ g.T
    count = g.sum(1)
    union = count[:, None] + count[None] - inter
    iou = np.where(union > 0, inter / np.maximum(union, 1.0), 1.0)
    return float(iou[np.triu_indices(len(g), 1)].mean())


def cell_centres(n: int) -> np.ndarray:
    """(n^3, 3) object-frame centres of the cells of an n^3 grid, in the
    order of ``grid.reshape(-1)`` ([x, y, z], CONVENTIONS)."""
    c = (np.arange(n) + 0.5) / n - 0.5
    return np.stack(np.meshgrid(c, c, c, indexing="ij"), -1).reshape(-1, 3)


def visual_hull(meanshape, masks, K, R, t) -> np.ndarray:
    """The single-view visual hull of the mean shape: for each view, the mean
    shape with every cell whose centre projects outside the view's mask
    (below 0.5, or off the image) set to 0 -- what one silhouette tells
    through the true camera, without learning across instances.

    meanshape: (N, N, N) float in [0, 1]; masks (B, H, W) in [0, 1]; K, R
    (B, 3, 3), t (B, 3) of the views.  Returns (B, N, N, N) float32.
    """
    ms = np.asarray(meanshape, dtype=np.float32)
    n = ms.shape[0]
    pts = cell_centres(n)
    masks = np.asarray(masks)
    H, W = masks.shape[-2:]
    out = np.empty((len(masks),) + ms.shape, dtype=np.float32)
    for i in range(len(masks)):
        uv, z = project_points(pts, np.asarray(K[i], np.float64), np.asarray(R[i], np.float64),
                               np.asarray(t[i], np.float64))
        u, v = np.floor(uv[:, 0]).astype(np.int64), np.floor(uv[:, 1]).astype(np.int64)
        seen = (u >= 0) & (u < W) & (v >= 0) & (v < H) & (z > 0)
        keep = np.zeros(len(pts), dtype=bool)
        keep[seen] = masks[i][v[seen], u[seen]] >= 0.5
        out[i] = np.where(keep.reshape(ms.shape), ms, 0.0)
    return out


# --------------------------------------------------------------------------- symmetry-aware pose

SYMMETRY_MIN_IOU = 0.95
"""A transform is a symmetry of an object where its voxels after the
transform keep this IoU with themselves."""
SYMMETRY_STEP_DEG = 15.0
"""The rotations about the up axis tried: multiples of this (the views' azimuth step)."""
MIRROR_FLIPS = {"x": np.diag([-1.0, 1.0, 1.0]), "z": np.diag([1.0, 1.0, -1.0])}
"""The reflection of each mirror plane (x = 0, z = 0) in the object frame."""
_IMAGE_FLIP = np.diag([-1.0, 1.0, 1.0])


def rotation_about_up(angle_deg) -> np.ndarray:
    """(3, 3) rotation by ``angle_deg`` about +y (right-handed)."""
    a = math.radians(angle_deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def transform_voxels(voxels, A) -> np.ndarray:
    """(N, N, N) bool grid of the object ``voxels`` (bool, [x, y, z]) mapped
    by the linear map ``A`` (3, 3) about the centre: cell c is occupied when
    A^-1 c falls in an occupied cell (nearest cell: at 32^3 a round object
    rotated by 30 or 45 degrees keeps an IoU of 0.955 with itself, trilinear
    resampling erodes it to 0.948)."""
    g = np.asarray(voxels, dtype=np.float32)
    n = g.shape[0]
    src = cell_centres(n) @ np.linalg.inv(A).T              # A^-1 c per cell centre
    idx = (src + 0.5) * n - 0.5                              # continuous cell indices
    out = map_coordinates(g, idx.T, order=0, mode="constant", cval=0.0)
    return out.reshape(g.shape) >= 0.5


def symmetry_set(voxels, mirror_plane=None, min_iou=SYMMETRY_MIN_IOU,
                 step_deg=SYMMETRY_STEP_DEG) -> list:
    """The symmetries of one object: every (angle, mirrored) whose transform
    -- the rotation by ``angle`` degrees (a multiple of ``step_deg``) about
    +y, after the reflection about ``mirror_plane`` when ``mirrored`` (only
    with a plane) -- maps ``voxels`` (N, N, N) bool onto themselves with an
    IoU of at least ``min_iou``.  Always holds (0.0, False)."""
    v = np.asarray(voxels, dtype=bool)
    found = [(0.0, False)]
    flips = [False] + ([True] if mirror_plane is not None else [])
    for mirrored in flips:
        F = MIRROR_FLIPS[mirror_plane] if mirrored else np.eye(3)
        for k in range(int(round(360.0 / step_deg))):
            angle = k * step_deg
            if angle == 0.0 and not mirrored:
                continue
            w = transform_voxels(v, rotation_about_up(angle) @ F)
            union = np.logical_or(v, w).sum()
            if union and np.logical_and(v, w).sum() / union >= min_iou:
                found.append((angle, mirrored))
    return found


def equivalent_rotations(R_gt, symmetries, mirror_plane=None) -> np.ndarray:
    """(S, 3, 3) the true rotations that an object's ``symmetries``
    (:func:`symmetry_set`) make as good as ``R_gt`` (3, 3): R_gt Q for a
    rotation Q about the up axis that maps the object onto itself (the
    same image), and F R_gt M Q for a mirror M composed with one, F the
    image's left-right flip (the mirror image of the same image: its
    camera is R_gt's reflected in the plane, e.g. az -> -az for x = 0)."""
    R_gt = np.asarray(R_gt, dtype=np.float64)
    out = []
    for angle, mirrored in symmetries:
        Q = rotation_about_up(angle)
        out.append(_IMAGE_FLIP @ R_gt @ MIRROR_FLIPS[mirror_plane] @ Q if mirrored
                   else R_gt @ Q)
    return np.stack(out)


def symmetric_rotation_error_deg(R_pred, R_gt, symmetries, mirror_plane=None) -> float:
    """The symmetry-aware pose error: the smallest geodesic error of
    ``R_pred`` (3, 3) over the rotations :func:`equivalent_rotations` makes
    equivalent to ``R_gt``; the plain error for an object without symmetries."""
    return float(np.min(rotation_error_deg(np.asarray(R_pred, np.float64)[None],
                                           equivalent_rotations(R_gt, symmetries, mirror_plane))))


# --------------------------------------------------------------------------- silhouette-aware pose

def silhouette_equivalent_angles(voxels, K, R, t, image_size, min_iou=SYMMETRY_MIN_IOU,
                                 step_deg=SYMMETRY_STEP_DEG) -> list:
    """The rotations about +y that one view's silhouette cannot tell from
    none: every angle (a multiple of ``step_deg``, degrees) after which the
    object's silhouette through the camera keeps an IoU of at least
    ``min_iou`` with its silhouette at the true pose.  Always holds 0.0.

    voxels: (N, N, N) bool, the true grid, indexed [x, y, z]; K (3, 3) for an
    image of ``image_size`` pixels, R (3, 3), t (3,): the view's true camera
    (CONVENTIONS).  Silhouettes are :func:`s3d_model.projection.project_silhouette`'s
    at ``image_size`` px, 2 N samples per ray, above 0.5.  A 3D symmetry
    (:func:`symmetry_set`) gives the same silhouette from every view; this
    holds per view, so it also counts what one view hides (a mug's handle
    behind its body, a handle too thin for the image)."""
    # here: the rest of this module runs on numpy alone
    import torch
    from .projection import project_silhouette

    angles = [k * step_deg for k in range(int(round(360.0 / step_deg)))]
    Q = torch.tensor(np.stack([rotation_about_up(a) for a in angles]), dtype=torch.float32)
    n, m = np.shape(voxels)[0], len(angles)
    v = torch.as_tensor(np.asarray(voxels), dtype=torch.float32)[None].expand(m, n, n, n)
    Ks = torch.as_tensor(np.asarray(K, np.float32))[None].expand(m, 3, 3)
    Rs = torch.as_tensor(np.asarray(R, np.float32))[None] @ Q
    ts = torch.as_tensor(np.asarray(t, np.float32))[None].expand(m, 3)
    with torch.no_grad():
        sil = project_silhouette(v, Ks, Rs, ts, int(image_size), 2 * n) > 0.5
    inter = (sil & sil[:1]).flatten(1).sum(1)
    union = (sil | sil[:1]).flatten(1).sum(1)
    keep = (inter >= min_iou * union) & (union > 0)
    return [0.0] + [a for a, k in zip(angles[1:], keep[1:].tolist()) if k]


def silhouette_rotation_error_deg(R_pred, R_gt, angles) -> float:
    """The silhouette-aware pose error: the smallest geodesic error of
    ``R_pred`` (3, 3) over ``R_gt Q``, Q the rotations about +y by
    ``angles`` (:func:`silhouette_equivalent_angles`) -- the poses whose
    silhouette of the true object is the input's."""
    Req = np.stack([np.asarray(R_gt, np.float64) @ rotation_about_up(a) for a in angles])
    return float(np.min(rotation_error_deg(np.asarray(R_pred, np.float64)[None], Req)))
