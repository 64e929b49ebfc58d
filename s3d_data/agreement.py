"""Voxel/mask agreement: project stored voxels through stored cameras.

This is an independent check of the frames: it uses only K, R, t and the
voxel indexing of CONVENTIONS (no GL), so a wrong axis, flip or scale in the
renderer shows as low coverage at once.  The silhouette of the solid voxels
is the union of the projections of its exposed cell faces; each face is a
convex quad, filled at the same sample positions the supersampled render
uses, so conservative voxels cover the rendered mask completely.  Faces are
merged into rectangles first (the projection of a rectangle is the union of
its faces' projections) and filled by runs of samples along their longer
side in the image, all views at once.
"""

from __future__ import annotations

import numpy as np

from .cameras import project_points, scale_intrinsics
from .render import block_sum

# (quad, row) pairs handled at once: bounds memory at a few tens of MB.
_ROWS_PER_BLOCK = 1 << 17
# Tolerance of the inside-an-edge test, in the edge function's units (about
# sample distance times edge length): samples on an edge two faces share
# count for both.
_EDGE_EPS = 1e-9


def _open_sides(voxels):
    """Yield (axis, side, open) per face direction: open (N, N, N) bool marks
    the occupied cells whose face on that side (0: towards -axis) is exposed."""
    occ = np.asarray(voxels, dtype=bool)
    padded = np.pad(occ, 1)
    for axis in range(3):
        for side in (0, 1):
            shift = [slice(1, -1)] * 3
            shift[axis] = slice(2, None) if side else slice(0, -2)
            yield axis, side, occ & ~padded[tuple(shift)]


def _corners(axis, side, lo, hi, n):
    """Object-frame corners (F, 4, 3), in order around each face, and
    normals (F, 3) of axis-aligned rectangles on the cell planes.

    lo, hi: (F, 3) int cell ranges [lo, hi) (hi unused along ``axis``: the
    face lies at lo + side there)."""
    others = [a for a in range(3) if a != axis]
    corners = np.repeat(lo[:, None, :].astype(np.float64), 4, axis=1)
    corners[:, :, axis] += side
    for k, (a, b) in enumerate(((0, 0), (1, 0), (1, 1), (0, 1))):
        corners[:, k, others[0]] = (hi if a else lo)[:, others[0]]
        corners[:, k, others[1]] = (hi if b else lo)[:, others[1]]
    normal = np.zeros((len(lo), 3))
    normal[:, axis] = 1.0 if side else -1.0
    return corners / n - 0.5, normal


def _faces(voxels, merge):
    parts = []
    n = np.asarray(voxels).shape[0]
    for axis, side, open_side in _open_sides(voxels):
        if merge:
            lo, hi = _rectangles(open_side, axis)
        else:
            lo = np.argwhere(open_side)
            hi = lo + 1
        if len(lo):
            parts.append(_corners(axis, side, lo, hi, n))
    if not parts:
        return np.zeros((0, 4, 3)), np.zeros((0, 3))
    return np.concatenate([q for q, _ in parts]), np.concatenate([m for _, m in parts])


def exposed_faces(voxels, with_normals=False):
    """Corners of the cell faces between occupied and empty cells.

    voxels: (N, N, N) bool, indexed [x, y, z].
    Returns (F, 4, 3) float64 object-frame corners, in order around each face,
    and with ``with_normals`` also (F, 3) outward unit normals.
    """
    quads, normals = _faces(voxels, merge=False)
    return (quads, normals) if with_normals else quads


def exposed_rectangles(voxels):
    """The exposed cell faces (:func:`exposed_faces`) merged into rectangles,
    each a maximal run of faces along one in-plane axis, stacked over equal
    runs along the other: the same surface in a few times fewer pieces.

    Returns corners (F, 4, 3) float64 and outward normals (F, 3).
    """
    return _faces(voxels, merge=True)


def _rectangles(open_side, axis):
    """Rectangles [lo, hi) of cells covering the True cells of ``open_side``
    (N, N, N) exactly, on the planes across ``axis``."""
    # Runs along y on upright planes (a run of a wall's faces), along x on
    # level ones; then equal runs on consecutive lines join.
    along = 1 if axis != 1 else 0
    line = 3 - axis - along
    m = np.moveaxis(open_side, (axis, line, along), (0, 1, 2))
    edges = np.diff(np.pad(m, ((0, 0), (0, 0), (1, 1))).view(np.int8), axis=2)
    plane, row, start = np.nonzero(edges == 1)
    stop = np.nonzero(edges == -1)[2]  # the k-th run's end: same order as its start
    order = np.lexsort((row, stop, start, plane))
    plane, row, start, stop = plane[order], row[order], start[order], stop[order]
    new = np.ones(len(row), dtype=bool)
    new[1:] = ((plane[1:] != plane[:-1]) | (start[1:] != start[:-1]) | (stop[1:] != stop[:-1])
               | (row[1:] != row[:-1] + 1))
    first = np.nonzero(new)[0]
    last = np.append(first[1:], len(row)) - 1
    lo = np.zeros((len(first), 3), np.int64)
    hi = np.zeros((len(first), 3), np.int64)
    lo[:, axis], hi[:, axis] = plane[first], plane[first] + 1
    lo[:, line], hi[:, line] = row[first], row[last] + 1
    lo[:, along], hi[:, along] = start[first], stop[first]
    return lo, hi


def voxel_silhouettes(voxels, K, Rs, ts, image_size, supersample=4):
    """Fraction of each pixel covered by the projection of the occupied cells,
    for several views of one grid.

    voxels: (N, N, N) bool; K (3, 3); Rs (V, 3, 3), ts (V, 3) as CONVENTIONS;
    image_size: H = W of the image K belongs to; supersample: samples per
    pixel side, at the centres of a regular sub-grid.
    Returns (V, H, W) float32 in [0, 1].
    """
    S = image_size * supersample
    quads, normals = exposed_rectangles(voxels)
    Ks = scale_intrinsics(K, supersample)
    hits = np.zeros(len(Rs) * S * S, dtype=bool)
    us, vs, views = [], [], []
    for v, (R, t) in enumerate(zip(Rs, ts)):
        # Only faces turned towards the camera: a ray into the solid enters
        # through one of them.
        centre = -np.asarray(R).T @ np.asarray(t)
        front = np.einsum("fi,fi->f", normals, centre - quads[:, 0]) > 0
        uv, z = project_points(quads[front].reshape(-1, 3), Ks, R, t)
        if (z <= 0).any():
            raise ValueError("voxel_silhouettes: part of the voxel grid is behind the camera")
        us.append(uv[:, 0].reshape(-1, 4))
        vs.append(uv[:, 1].reshape(-1, 4))
        views.append(np.full(len(us[-1]), v))
    if quads.size:
        u, w, view = np.concatenate(us).T, np.concatenate(vs).T, np.concatenate(views)
        # Fill each quad by runs along its longer side in the image: fewer runs.
        tall = (w.max(axis=0) - w.min(axis=0)) > (u.max(axis=0) - u.min(axis=0))
        line, first, count = _runs(u[:, ~tall], w[:, ~tall], view[~tall], S)
        _set_runs(hits, line * S + first, count, 1)
        line, first, count = _runs(w[:, tall], u[:, tall], view[tall], S)
        _set_runs(hits, (line // S) * S * S + first * S + line % S, count, S)
    n = supersample * supersample
    counts = block_sum(hits.reshape(len(Rs), S, S), supersample, np.uint16)
    return (counts / np.float32(n)).astype(np.float32)


def voxel_silhouette(voxels, K, R, t, image_size, supersample=4):
    """One view of :func:`voxel_silhouettes`: (H, W) float32 in [0, 1]."""
    return voxel_silhouettes(voxels, K, np.asarray(R)[None], np.asarray(t)[None],
                             image_size, supersample)[0]


def _runs(u, v, view, S):
    """Sample runs inside convex quads, row by row.

    u, v: (4, F) corner columns and rows (continuous; sample (c, r) centred
    at (c + 0.5, r + 0.5)), in order around each quad; view: (F,) its view.
    Returns (line, first, count) per run: line = view * S + row, the first
    column and the number of samples.  A sample is inside when it is on the
    inner side of all four edges, up to _EDGE_EPS (so an edge two faces share
    covers its samples for both); per quad row the inside samples are one run,
    whose ends each edge bounds in closed form.
    """
    # Shift so samples sit at integers.
    u, v = u - 0.5, v - 0.5
    area2 = (u[1] - u[0]) * (v[2] - v[0]) - (u[2] - u[0]) * (v[1] - v[0])
    area2 += (u[2] - u[0]) * (v[3] - v[0]) - (u[3] - u[0]) * (v[2] - v[0])
    keep = np.abs(area2) > 1e-12  # edge-on faces: their neighbours cover them
    lo_u = np.clip(np.ceil(u.min(axis=0)), 0, S)
    hi_u = np.clip(np.floor(u.max(axis=0)), -1, S - 1)
    lo_v = np.clip(np.ceil(v.min(axis=0)), 0, S)
    hi_v = np.clip(np.floor(v.max(axis=0)), -1, S - 1)
    keep &= (hi_u >= lo_u) & (hi_v >= lo_v)
    u, v, view, sign = u[:, keep], v[:, keep], view[keep], np.sign(area2[keep])
    lo_u, hi_u, lo_v, hi_v = lo_u[keep], hi_u[keep], lo_v[keep], hi_v[keep]
    rows = (hi_v - lo_v + 1).astype(np.int64)
    # Quads in blocks of up to twice the shortest one's height (so the
    # (quad, row) blocks pad little) and of bounded size.
    order = np.argsort(rows, kind="stable")
    rows_sorted = rows[order]
    lines, firsts, counts = [], [], []
    begin = 0
    while begin < len(order):
        low = rows_sorted[begin]
        end = min(int(np.searchsorted(rows_sorted, 2 * low, side="right")),
                  begin + max(1, _ROWS_PER_BLOCK // (2 * low)))
        sel = order[begin:end]
        begin = end
        r = lo_v[sel][:, None] + np.arange(rows_sorted[end - 1])[None, :]  # (F, R) rows
        c0 = np.repeat(lo_u[sel][:, None], r.shape[1], axis=1)
        c1 = np.repeat(hi_u[sel][:, None], r.shape[1], axis=1)
        c1[r > hi_v[sel][:, None]] = -1  # padding rows: empty
        s = sign[sel][:, None]
        for e in range(4):
            ax, ay = u[e, sel][:, None], v[e, sel][:, None]
            dx, dy = u[(e + 1) % 4, sel][:, None] - ax, v[(e + 1) % 4, sel][:, None] - ay
            # Inside this edge: (dx (r - ay) - dy (c - ax)) s >= -eps, linear in c.
            t1 = s * (dx * (r - ay)) + _EDGE_EPS
            sdy = s * dy
            with np.errstate(divide="ignore", invalid="ignore"):
                bound = ax + t1 / sdy
            c1 = np.where(sdy > 0, np.minimum(c1, np.floor(np.minimum(bound, S))), c1)
            c0 = np.where(sdy < 0, np.maximum(c0, np.ceil(np.maximum(bound, -1))), c0)
            c1 = np.where((sdy == 0) & (t1 < 0), -1, c1)
        run = c1 >= c0
        lines.append((view[sel][:, None] * S + r)[run])
        firsts.append(c0[run])
        counts.append((c1 - c0 + 1)[run])
    if not lines:
        return (np.zeros(0, np.int64),) * 3
    return tuple(np.concatenate(x).astype(np.int64) for x in (lines, firsts, counts))


def _set_runs(flat, start, count, step):
    """flat[start + step * k] = True for k < count, per run."""
    total = int(count.sum())
    if not total:
        return
    offset = np.arange(total) - np.repeat(np.cumsum(count) - count, count)
    flat[np.repeat(start, count) + step * offset] = True


def agreements(masks, silhouettes):
    """Soft IoU and coverage of masks by projected silhouettes, per view.

    masks, silhouettes: (V, H, W) float in [0, 1].
    Returns (iou, coverage), each (V,) float64: ``sum(min) / sum(max)`` and
    ``sum(min) / sum(mask)`` per view; 1.0 where a denominator is 0.
    """
    m = np.asarray(masks, dtype=np.float64).reshape(len(masks), -1)
    s = np.asarray(silhouettes, dtype=np.float64).reshape(len(masks), -1)
    inter = np.minimum(m, s).sum(axis=1)
    union = np.maximum(m, s).sum(axis=1)
    total = m.sum(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        iou = np.where(union > 0, inter / union, 1.0)
        coverage = np.where(total > 0, inter / total, 1.0)
    return iou, coverage


def agreement(mask, silhouette):
    """One view of :func:`agreements`: (iou, coverage) floats for (H, W) arrays."""
    iou, coverage = agreements(np.asarray(mask)[None], np.asarray(silhouette)[None])
    return float(iou[0]), float(coverage[0])
