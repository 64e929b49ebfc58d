"""Per-category mean shape: the mean of the train split's voxel grids
(``meanshape.npy``), its surface (``meanshape.obj``) and a picture of it
(``meanshape.png``)."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import trimesh
from skimage.measure import marching_cubes

from . import cameras, shards
from .files import atomic_write_bytes
from .render import Renderer
from .specs import CameraSpec

MEANSHAPE = "meanshape.npy"


class MeanShapeAccumulator:
    """Running mean of (N, N, N) bool voxel grids (float64 sum, no I/O)."""

    def __init__(self, resolution=32):
        self.sum = np.zeros((resolution,) * 3, dtype=np.float64)
        self.count = 0

    def add(self, voxels):
        voxels = np.asarray(voxels)
        if voxels.shape != self.sum.shape:
            raise ValueError(f"voxels: expected shape {self.sum.shape}, got {voxels.shape}")
        self.sum += voxels
        self.count += 1

    def value(self):
        """(N, N, N) float32 in [0, 1]; ValueError if nothing was added."""
        if not self.count:
            raise ValueError("mean shape of no models: the train split is empty")
        return (self.sum / self.count).astype(np.float32)


def mean_shape(grids):
    """Mean of an iterable of (N, N, N) bool grids: (N, N, N) float32 in [0, 1]."""
    grids = iter(grids)
    first = np.asarray(next(grids))
    acc = MeanShapeAccumulator(first.shape[0])
    acc.add(first)
    for g in grids:
        acc.add(g)
    return acc.value()


MIRROR_MIN_IOU = 0.9
"""A category has a mirror plane where its mean shape's soft IoU with its
mirror image about that plane reaches this."""
MIRROR_PLANES = {"x": 0, "z": 2}
"""The candidate planes x = 0 (left/right of a front facing -z) and z = 0
(front/back), and the voxel axis ([x, y, z]) each flips."""


def mirror_symmetry(meanshape, min_iou=MIRROR_MIN_IOU) -> dict:
    """The category's mirror plane, measured on its mean shape.

    meanshape: (N, N, N) float in [0, 1], indexed [x, y, z].  For each plane
    of :data:`MIRROR_PLANES` the soft IoU sum(min(V, MV)) / sum(max(V, MV))
    of the mean shape V with its mirror image MV; the plane is the one that
    keeps the mean shape best, if it reaches ``min_iou``, else None.
    Returns {"plane": "x" | "z" | None, "mirror_iou": {plane: IoU}, "min_iou"}.
    """
    v = np.asarray(meanshape, dtype=np.float64)
    ious = {}
    for name, axis in MIRROR_PLANES.items():
        m = np.flip(v, axis)
        union = np.maximum(v, m).sum()
        ious[name] = round(float(np.minimum(v, m).sum() / union) if union > 0 else 1.0, 4)
    best = max(ious, key=ious.get)
    return {"plane": best if ious[best] >= min_iou else None, "mirror_iou": ious,
            "min_iou": float(min_iou)}


def shape_basis(grids, meanshape, k: int) -> np.ndarray:
    """The category's first ``k`` modes of shape: principal components of
    voxel grids about the mean shape, each scaled by its standard deviation
    over the grids, so that a grid's coefficients c (projection on a mode
    divided by its squared norm) have unit variance.

    grids: (M, N, N, N) bool (the train split's voxels); meanshape: (N, N, N)
    float, their mean.  Returns (min(k, M), N, N, N) float32 B with
    V ~ meanshape + sum_k c_k B_k; the sign of each mode is fixed (its
    largest entry positive), so the same grids give the same bytes.
    """
    g = np.asarray(grids)
    n = g.shape[-1]
    X = g.reshape(len(g), -1).astype(np.float64) - np.asarray(meanshape, np.float64).reshape(1, -1)
    # The modes from the small M x M Gram matrix: M is far below N^3.
    w, U = np.linalg.eigh(X @ X.T)
    order = np.argsort(w)[::-1][:min(int(k), len(g))]
    w, U = np.clip(w[order], 0.0, None), U[:, order]
    modes = (U.T @ X) / np.sqrt(np.maximum(w, 1e-12))[:, None]      # unit-norm directions
    modes *= np.where(np.abs(modes.max(1)) >= np.abs(modes.min(1)), 1.0, -1.0)[:, None]
    B = modes * np.sqrt(w / len(g))[:, None]
    return B.reshape(-1, n, n, n).astype(np.float32)


def occupied_extent(grid) -> np.ndarray | None:
    """(3,) int: the size in cells along x, y, z of the box around the
    occupied cells of ``grid`` (N, N, N) bool, indexed [x, y, z]; None where
    nothing is occupied."""
    occ = np.argwhere(grid)
    return None if len(occ) == 0 else occ.max(0) - occ.min(0) + 1


def align_extents(grids) -> np.ndarray:
    """Voxel grids stretched to one proportion: each grid scaled about the
    cube's centre along x, y and z (trilinear) so that the box around its
    occupied cells has the median size over the grids along each axis.

    grids: (M, N, N, N) bool, indexed [x, y, z] (objects centred in the
    cube, as the pipeline normalises them).  Returns (M, N, N, N) float32 in
    [0, 1]; an empty grid stays empty.  The mean of the result is a
    template of the category's parts at its median proportions, which a
    per-image stretch (``[model] stretch_head``) then fits to each object's
    own: the plain mean of objects of many proportions is a blur that fits
    none of them.
    """
    from scipy.ndimage import affine_transform  # only the aligned template needs it
    g = np.asarray(grids, dtype=bool)
    if g.ndim != 4:
        raise ValueError(f"align_extents: grids are {g.shape}, not (M, N, N, N)")
    extents = [occupied_extent(x) for x in g]
    known = np.array([e for e in extents if e is not None], np.float64)
    out = np.zeros(g.shape, np.float32)
    if not len(known):
        return out
    target = np.median(known, 0)
    centre = (g.shape[-1] - 1) / 2.0
    for i, (grid, ext) in enumerate(zip(g, extents)):
        if ext is None:
            continue
        inv = ext / target        # output cell o reads input cell centre + (o - centre) / s
        out[i] = affine_transform(grid.astype(np.float32), inv, offset=centre - centre * inv,
                                  order=1, mode="constant", cval=0.0)
    return np.clip(out, 0.0, 1.0)


def width_coupling(grids) -> float | None:
    """How far a category's depth follows its width, measured on its voxels.

    grids: (M, N, N, N) bool (the train split's voxels), indexed [x, y, z]
    (CONVENTIONS: y up, front -z).  For each non-empty grid the extents of
    its occupied box along x and along z, in cells; the coupling is the
    correlation over the grids of log(x extent) with log(z extent), in
    [-1, 1]: near 1 where a wider instance is also a deeper one (a mug's
    round body, a chair's seat), low or negative where width and depth are
    drawn apart (an airplane's span and length).  None where it cannot be
    measured: fewer than 3 non-empty grids, or an extent that never varies.
    """
    g = np.asarray(grids, dtype=bool)
    if g.ndim != 4:
        raise ValueError(f"width_coupling: grids are {g.shape}, not (M, N, N, N)")
    extents = [e for e in map(occupied_extent, g) if e is not None]
    logs = [np.log(e[[0, 2]]) for e in extents]
    if len(logs) < 3:
        return None
    L = np.array(logs, dtype=np.float64)
    if (L.std(0) < 1e-9).any():
        return None
    return round(float(np.corrcoef(L[:, 0], L[:, 1])[0, 1]), 4)


def front_side_iou(grids) -> float | None:
    """How alike a category looks from the front and from the side,
    measured on its voxels.

    grids: (M, N, N, N) bool (the train split's voxels), indexed [x, y, z]
    (CONVENTIONS: y up, front -z).  For each non-empty grid, the IoU of its
    silhouette seen along z (the [x, y] outline) with its silhouette seen
    along x (the [z, y] outline); the mean over the grids, in [0, 1]: near 1
    where the side shows what the front does (a mug's round body: one view
    cannot tell its depth from its width), low where it shows other parts
    (a chair's seat and legs, an airplane's length).  None without a
    non-empty grid.
    """
    g = np.asarray(grids, dtype=bool)
    if g.ndim != 4:
        raise ValueError(f"front_side_iou: grids are {g.shape}, not (M, N, N, N)")
    g = g[g.any(axis=(1, 2, 3))]
    if not len(g):
        return None
    front = g.any(axis=3)                         # (M, x, y)
    side = g.any(axis=1)                          # (M, y, z) -> compared as (M, z, y)
    side = side.transpose(0, 2, 1)
    inter = (front & side).sum(axis=(1, 2))
    union = (front | side).sum(axis=(1, 2))
    return round(float(np.mean(inter / union)), 4)


def occupancy_surface(grid, level=0.5):
    """Marching-cubes surface of an occupancy grid in the object frame.

    grid: (N, N, N) float in [0, 1], indexed [x, y, z] (CONVENTIONS).
    Returns (vertices (V, 3) float64, faces (F, 3) int64), outward oriented;
    empty arrays if no cell reaches ``level``.
    """
    grid = np.asarray(grid, dtype=np.float32)
    n = grid.shape[0]
    if grid.max() < level or grid.min() >= level:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    # Pad so surfaces touching the grid's border close.
    verts, faces, _, _ = marching_cubes(np.pad(grid, 1), level=level)
    verts = (verts - 1 + 0.5) / n - 0.5
    # skimage orients faces towards increasing values (inwards): flip them.
    return verts.astype(np.float64), faces[:, ::-1].astype(np.int64)


def meanshape_surface(value, backend: str = "auto", views: int = 4):
    """The surface of a mean shape and its picture, or None if it is empty.

    value: (N, N, N) float in [0, 1], indexed [x, y, z].  Returns (level,
    OBJ bytes, PNG bytes of ``views`` rendered views): marching cubes at 0.5,
    or at half the maximum where nothing reaches 0.5 (a varied category).
    """
    level = 0.5 if value.max() >= 0.5 else round(float(value.max()) / 2, 3)
    verts, faces = occupancy_surface(value, level)
    if not len(faces):
        return None
    strip = render_turntable(verts, faces, backend=backend, views=views)
    obj = trimesh.Trimesh(verts, faces, process=False).export(file_type="obj")
    return level, obj.encode(), shards.encode_png(strip)


def render_turntable(vertices, faces, backend="auto", views=4, size=128, elevation=20.0,
                     color=(0.7, 0.7, 0.75)):
    """(size, views * size, 3) uint8 strip of a surface seen from ``views``
    azimuths at ``elevation`` degrees, through the default camera of the
    render specs (:class:`~s3d_data.specs.CameraSpec`); color: RGB in [0, 1]."""
    cam = CameraSpec()
    azs = np.arange(views) * 360.0 / views + 30.0
    K = cameras.intrinsics(size, cam.fov_deg)
    Rs, ts = zip(*(cameras.extrinsics(a, elevation, cam.distance) for a in azs))
    renderer = Renderer(size, 2, backend)
    try:
        rgb = renderer.surface_views(vertices, faces, np.asarray(color) * 255, K, np.stack(Rs),
                                     np.stack(ts), smooth=True, zfar=cam.distance + 1.0)
    finally:
        renderer.close()
    return np.concatenate(list(rgb), axis=1)


# ---------------------------------------------------------------- files

def write_meanshape(dataset_dir: Path, mean: MeanShapeAccumulator) -> dict:
    """Write ``meanshape.npy`` atomically; returns its manifest entry, with
    the category's mirror plane (:func:`mirror_symmetry`, ``symmetry``)."""
    value = mean.value()
    data = shards.encode_npy(value)
    atomic_write_bytes(Path(dataset_dir) / MEANSHAPE, data)
    return {"path": MEANSHAPE, "train_models": mean.count,
            "sha256": hashlib.sha256(data).hexdigest(), "symmetry": mirror_symmetry(value)}


def meanshape_dataset(dataset_dir, backend: str = "auto", views: int = 4) -> dict:
    """Recompute a dataset's mean shape from its train shards and write
    ``meanshape.npy``, ``meanshape.obj`` (marching cubes at 0.5, or at half
    the maximum where nothing reaches 0.5; the entry's ``level``) and
    ``meanshape.png`` (``views`` rendered views of that surface).

    Returns {"path", "train_models", "sha256", "obj", "png"} as stored in the manifest.
    """
    dataset_dir = Path(dataset_dir)
    manifest = shards.read_manifest(dataset_dir)
    mean = MeanShapeAccumulator(manifest["spec"]["voxels"]["resolution"])
    for sample in shards.iter_samples(dataset_dir, "train"):
        mean.add(sample["voxels"])
    if not mean.count:
        raise shards.DatasetError(f"{dataset_dir}: the train split is empty; render more models")
    entry = write_meanshape(dataset_dir, mean)
    pictured = meanshape_surface(mean.value(), backend=backend, views=views)
    if pictured is not None:
        level, obj, png = pictured
        entry["level"] = level
        atomic_write_bytes(dataset_dir / "meanshape.obj", obj)
        entry["obj"] = "meanshape.obj"
        atomic_write_bytes(dataset_dir / "meanshape.png", png)
        entry["png"] = "meanshape.png"
    manifest["meanshape"] = entry
    shards.write_manifest(dataset_dir, manifest)
    return entry
