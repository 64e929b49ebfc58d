"""The object frame of CONVENTIONS.md: every source's meshes turned into it
(y up, front -z) and normalised (bounding box centred at the origin, longest
side 1, so the mesh lies in [-0.5, 0.5]^3)."""

from __future__ import annotations

import numpy as np
import trimesh

from .cameras import stable_hash


def stretch_factors(seed: int, model_id: str, max_log: float) -> np.ndarray:
    """Per-axis stretch of one model: (3,) float64 factors exp(u), u uniform
    in [-max_log, max_log], drawn from (seed, model id) alone, so every
    worker, re-run and subset draws the same; ones where max_log is 0."""
    if max_log <= 0:
        return np.ones(3)
    rng = np.random.default_rng([int(seed), stable_hash("stretch:" + model_id)])
    return np.exp(rng.uniform(-max_log, max_log, 3))


def stretch(mesh: trimesh.Trimesh, factors) -> trimesh.Trimesh:
    """A copy of ``mesh`` scaled by ``factors`` (3,) along x, y, z about the origin."""
    out = mesh.copy()
    out.apply_transform(np.diag([*np.asarray(factors, float), 1.0]))
    return out


def normalize(mesh: trimesh.Trimesh):
    """Centre the bounding box at the origin and scale its longest side to 1.

    Returns (normalised copy, scale, translation) with
    ``x_normalised = scale * x + translation``; raises ValueError for an empty
    or flat-to-a-point mesh.
    """
    if len(mesh.vertices) == 0 or len(mesh.faces) == 0:
        raise ValueError("mesh has no faces")
    lo, hi = mesh.bounds
    if not np.isfinite(lo).all() or not np.isfinite(hi).all():
        raise ValueError("mesh has NaN or infinite vertex coordinates")
    extent = float((hi - lo).max())
    if extent <= 0:
        raise ValueError("mesh has zero size (all vertices coincide)")
    scale = 1.0 / extent
    translation = -scale * (lo + hi) / 2.0
    out = mesh.copy()
    out.apply_transform(np.diag([scale, scale, scale, 1.0]))
    out.apply_translation(translation)
    return out, scale, translation


# x_oriented = ROTATION @ x_file, per source kind (docs/SOURCES.md), with
# the line meta.json records as where the rotation came from.  An
# orientation file's entry replaces it for its model (s3d_data.orientation).
FRAMES = {
    # ShapeNetCore v2 model_normalized.obj: up +y, front -z: our frame as is.
    "shapenet-v2": (np.eye(3), "ShapeNetCore v2 default: up +y, front -z (the object frame); "
                               "unchanged"),
    # ShapeNetCore v1 model.obj: up +y, front +x.  A +90 degree turn about y
    # takes +x to -z: (x, y, z) -> (z, y, -x).
    "shapenet-v1": (np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]),
                    "ShapeNetCore v1 default: up +y, front +x; turned +90 deg about y to front -z"),
    # Plain folders: no convention to go by; taken as they are.
    "folder": (np.eye(3), "folder default: taken as y up, front -z; unchanged"),
}


def frame_rotation(source: str) -> np.ndarray:
    """(3, 3) default rotation from a source kind's file coordinates into our frame."""
    return FRAMES.get(source, FRAMES["folder"])[0]
