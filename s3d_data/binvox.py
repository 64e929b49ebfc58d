"""ShapeNet's voxelisations (``*.solid.binvox``): read, bring into our grid,
compare with our voxels.  Pure numpy.

The binvox format (Patrick Min's ``binvox``): an ASCII header ::

    #binvox 1
    dim D0 D1 D2
    translate tx ty tz
    scale s
    data

then run-length pairs of bytes ``(value, count)``.  The voxels are stored in
``x, z, y`` order (y runs fastest, then z, then x): reshaped to
``(Dx, Dz, Dy)`` the array is indexed ``[x, z, y]`` (``dim`` lists the x, y, z
sizes; ShapeNet's grids are cubes).  Voxel ``(i, j, k)`` (x, y, z) covers the
cube of side ``s / D`` whose centre, in the model's own coordinates, is
``translate + (index + 0.5) / D * s`` (D = the largest of the dims).

Our grid is the one of CONVENTIONS: ``(N, N, N)`` indexed ``[x, y, z]`` over
``[-0.5, 0.5]^3`` of the object frame.  A binvox file is in the coordinates
of the mesh file it was made from, so bringing it into our grid needs the
loader's frame rotation and the normalisation (see :func:`model_to_object`).
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np


class BinvoxError(ValueError):
    """A file that is not a readable binvox file."""


@dataclass
class Binvox:
    """A binvox voxel grid in the coordinates of its model."""

    voxels: np.ndarray
    """(D0, D1, D2) bool, indexed [x, y, z] (already reordered from the file's x, z, y)."""
    translate: np.ndarray
    """(3,) float: model coordinates of the grid's corner."""
    scale: float
    """Side of the whole grid in model units."""

    @property
    def dims(self):
        return tuple(int(d) for d in self.voxels.shape)

    def voxel_size(self) -> float:
        return self.scale / max(self.dims)

    def centers(self, idx=None) -> np.ndarray:
        """Model coordinates of voxel centres (all occupied ones by default),
        (M, 3) for index rows ``idx`` (M, 3) of [x, y, z]."""
        if idx is None:
            idx = np.argwhere(self.voxels)
        return self.translate + (np.asarray(idx, np.float64) + 0.5) * self.voxel_size()


def read(source) -> Binvox:
    """Read a binvox file: a path, bytes or a binary file object."""
    if isinstance(source, (str, Path)):
        data = Path(source).read_bytes()
    elif isinstance(source, (bytes, bytearray)):
        data = bytes(source)
    else:
        data = source.read()
    f = io.BytesIO(data)
    first = f.readline().strip()
    if not first.startswith(b"#binvox"):
        raise BinvoxError("not a binvox file (no '#binvox' header)")
    dims = translate = scale = None
    while True:
        line = f.readline()
        if not line:
            raise BinvoxError("binvox header has no 'data' line")
        words = line.strip().split()
        if not words:
            continue
        key = words[0].lower()
        try:
            if key == b"data":
                break
            if key == b"dim":
                dims = tuple(int(w) for w in words[1:4])
            elif key == b"translate":
                translate = np.array([float(w) for w in words[1:4]])
            elif key == b"scale":
                scale = float(words[1])
        except (ValueError, IndexError):
            raise BinvoxError(f"bad binvox header line {line.strip()!r}") from None
    if dims is None or len(dims) != 3 or min(dims) < 1:
        raise BinvoxError("binvox header has no valid 'dim' line")
    translate = np.zeros(3) if translate is None else translate
    scale = 1.0 if scale is None else scale
    raw = np.frombuffer(f.read(), dtype=np.uint8)
    if len(raw) % 2:
        raise BinvoxError("binvox data is truncated (odd number of run-length bytes)")
    values, counts = raw[0::2], raw[1::2].astype(np.int64)
    total = int(np.prod(dims))
    if counts.sum() != total:
        raise BinvoxError(f"binvox data holds {int(counts.sum())} voxels, header says {total}")
    flat = np.repeat(values > 0, counts)
    # 'dim' lists the x, y, z sizes (ShapeNet's grids are cubes); the data
    # runs y fastest, then z, then x.
    vox = flat.reshape(dims[0], dims[2], dims[1]).transpose(0, 2, 1)  # [x, z, y] -> [x, y, z]
    return Binvox(np.ascontiguousarray(vox), translate, scale)


def encode(voxels, translate=(0.0, 0.0, 0.0), scale=1.0) -> bytes:
    """Bytes of a binvox file of ``voxels`` ((D, D, D) bool indexed [x, y, z])."""
    vox = np.asarray(voxels, dtype=bool)
    if vox.ndim != 3:
        raise ValueError("voxels must be 3-D")
    order = vox.transpose(0, 2, 1).ravel()  # file order: x, z, y (y fastest)
    out = bytearray()
    d = vox.shape
    out += f"#binvox 1\ndim {d[0]} {d[1]} {d[2]}\n".encode()
    t = [float(x) for x in translate]
    out += f"translate {t[0]!r} {t[1]!r} {t[2]!r}\nscale {float(scale)!r}\ndata\n".encode()
    if len(order):
        change = np.flatnonzero(order[1:] != order[:-1]) + 1
        starts = np.concatenate([[0], change])
        lengths = np.diff(np.concatenate([starts, [len(order)]]))
        for s, n in zip(starts, lengths):
            v = int(order[s])
            while n > 0:
                step = min(int(n), 255)
                out += bytes((v, step))
                n -= step
    return bytes(out)


def write(path, voxels, translate=(0.0, 0.0, 0.0), scale=1.0) -> None:
    """Write ``voxels`` ((D, D, D) bool, [x, y, z]) as a binvox file."""
    Path(path).write_bytes(encode(voxels, translate, scale))


def model_to_object(rotation=None, scale=1.0, translation=(0.0, 0.0, 0.0)) -> np.ndarray:
    """(4, 4) map from a mesh file's coordinates to the object frame:
    ``x_object = scale * (rotation @ x_file) + translation`` (the loader's
    ``info["frame"]["rotation"]`` and the normalisation of ``meta.json``)."""
    m = np.eye(4)
    m[:3, :3] = float(scale) * (np.eye(3) if rotation is None else np.asarray(rotation, float))
    m[:3, 3] = translation
    return m


def to_grid(bv: Binvox, transform, resolution=32, rule="overlap") -> np.ndarray:
    """A binvox grid in our (N, N, N) object-frame grid.

    transform: (4, 4) from the binvox model's coordinates to the object frame
    (:func:`model_to_object`).  rule ``overlap``: a cell is occupied when an
    occupied binvox voxel overlaps its interior (conservative, like our
    surface cells); ``center``: when the cell centre lies in an occupied
    binvox voxel.  Occupied voxels outside [-0.5, 0.5]^3 are dropped.
    Returns (N, N, N) bool indexed [x, y, z].
    """
    n = int(resolution)
    T = np.asarray(transform, dtype=np.float64)
    grid = np.zeros((n, n, n), dtype=bool)
    idx = np.argwhere(bv.voxels)
    if rule == "center":
        c = (np.arange(n) + 0.5) / n - 0.5
        pts = np.stack(np.meshgrid(c, c, c, indexing="ij"), -1).reshape(-1, 3)
        inv = np.linalg.inv(T)
        model = pts @ inv[:3, :3].T + inv[:3, 3]
        v = np.floor((model - bv.translate) / bv.voxel_size()).astype(np.int64)
        ok = ((v >= 0) & (v < np.array(bv.dims))).all(axis=1)
        hit = np.zeros(len(pts), bool)
        hit[ok] = bv.voxels[v[ok, 0], v[ok, 1], v[ok, 2]]
        return hit.reshape(n, n, n)
    if rule != "overlap":
        raise ValueError(f"rule must be 'overlap' or 'center', got {rule!r}")
    if not len(idx):
        return grid
    # Corners of each occupied voxel in the object frame, in grid units.
    h = bv.voxel_size()
    lo_model = bv.translate + idx * h
    corners = np.stack([lo_model + np.array(o) * h for o in np.ndindex(2, 2, 2)], axis=1)
    obj = corners @ T[:3, :3].T + T[:3, 3]
    g = (obj + 0.5) * n
    lo, hi = g.min(axis=1), g.max(axis=1)
    eps = 1e-9
    i0 = np.clip(np.floor(lo + eps), 0, n).astype(np.int64)
    i1 = np.clip(np.ceil(hi - eps), 0, n).astype(np.int64)  # exclusive
    span = np.maximum(i1 - i0, 0)
    keep = (span > 0).all(axis=1)
    i0, span = i0[keep], span[keep]
    if not len(i0):
        return grid
    # Most voxels are smaller than a cell: span is 1 or 2 per axis.
    for s in np.unique(span, axis=0):
        rows = (span == s).all(axis=1)
        base = i0[rows]
        for o in np.ndindex(*s):
            c = base + np.array(o)
            grid[c[:, 0], c[:, 1], c[:, 2]] = True
    return grid


def iou(a, b) -> float:
    """Intersection over union of two boolean grids (1.0 when both are empty)."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    union = np.logical_or(a, b).sum()
    return 1.0 if union == 0 else float(np.logical_and(a, b).sum() / union)


def compare(bv: Binvox, transform, voxels, rule="overlap") -> dict:
    """Agreement of a binvox grid with our voxels ((N, N, N) bool):
    {"iou", "binvox_cells", "our_cells", "dims", "rule"}."""
    voxels = np.asarray(voxels, bool)
    theirs = to_grid(bv, transform, voxels.shape[0], rule)
    return {"iou": round(iou(theirs, voxels), 4), "binvox_cells": int(theirs.sum()),
            "our_cells": int(voxels.sum()), "dims": list(bv.dims), "rule": rule}


def agreement_for(spec, info, scale, translation, voxels):
    """Binvox agreement of one model as the pipeline has it, or None.

    info: the loader's info dict (``info["binvox"]`` is the file, relative to
    the source root, that :func:`s3d_data.meshes.load` found beside a
    ShapeNet model; ``info["frame"]["rotation"]`` its frame rotation,
    ``info["stretch"]`` the (3,) stretch of ``[augment]`` where there is one);
    scale, translation: from :func:`s3d_data.frame.normalize`.
    Returns :func:`compare`'s dict plus ``file``, or {"file", "error"} for
    an unreadable file.
    """
    rel = info.get("binvox")
    if not rel:
        return None
    path = Path(spec.source.path) / rel
    rotation = info.get("frame", {}).get("rotation")
    try:
        bv = read(path)
    except (OSError, BinvoxError) as e:
        return {"file": rel, "error": str(e)}
    if "stretch" in info:  # [augment] stretch, applied after the frame rotation
        rotation = np.diag(info["stretch"]) @ (np.eye(3) if rotation is None
                                               else np.asarray(rotation, float))
    out = compare(bv, model_to_object(rotation, scale, translation), voxels)
    out["file"] = rel
    return out
