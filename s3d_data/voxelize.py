"""Solid voxels of a prepared mesh (CONVENTIONS: voxel grid).

A cell is occupied when the surface meets it (an exact triangle/box overlap
test, so the voxels are conservative and their projection covers the rendered
silhouette) or when the outside cannot reach it.  The outside is flooded
through the free cells; cells reached only through gaps narrower than about
``2 * close_holes`` cells are then kept inside where the mesh's generalised
winding number says so.  So meshes with small holes come out solid, wide
openings such as a mug's mouth leave their cavity empty, and overlapping
closed parts need no boolean union.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

# Pairs (triangle, cell) tested per chunk; bounds peak memory at ~200 MB.
_CHUNK = 400_000
# Surfaces lying exactly on a grid plane (a box face at x = 0.25, the object's
# extreme at 0.5) are moved this fraction towards the grid's centre, so they
# count for the inner cell only, as the cell-centre rule of CONVENTIONS says.
_SHRINK = 1e-9


def surface_voxels(vertices, faces, resolution=32):
    """Cells whose closed cube the mesh surface meets.

    vertices: (V, 3) float, object frame, inside [-0.5, 0.5]^3.
    faces: (F, 3) int triangle indices.
    Returns (N, N, N) bool, indexed [x, y, z] as CONVENTIONS.
    """
    n = int(resolution)
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces, dtype=np.int64)]
    tri = (tri + 0.5) * n  # grid units: cell (i, j, k) is [i, i+1] x [j, j+1] x [k, k+1]
    tri = n / 2 + (tri - n / 2) * (1 - _SHRINK)
    grid = np.zeros((n, n, n), dtype=bool)
    if len(tri) == 0:
        return grid
    v0, v1, v2 = (np.ascontiguousarray(tri[:, k]) for k in range(3))
    low, high = np.minimum(np.minimum(v0, v1), v2), np.maximum(np.maximum(v0, v1), v2)
    lo = np.clip(np.floor(low), 0, n - 1).astype(np.int64)
    hi = np.clip(np.ceil(high) - 1, 0, n - 1).astype(np.int64)
    # A face flat on the centre plane (not moved by the shrink) has hi < lo
    # along that axis; it still meets the cell above the plane.
    hi = np.maximum(hi, lo)
    span = hi - lo + 1
    counts = span[:, 0] * span[:, 1] * span[:, 2]
    # A triangle within one cell's cube meets it (most of a fine mesh's).
    one = counts == 1
    grid[lo[one, 0], lo[one, 1], lo[one, 2]] = True
    many = np.nonzero(~one)[0]
    tests = _TriangleTests(v0[many], v1[many], v2[many], low[many], high[many], 0.5)
    lo, span, counts = lo[many], span[many], counts[many]
    start = 0
    while start < len(many):
        # Whole triangles per chunk, at least one.
        cum = np.cumsum(counts[start:])
        stop = start + max(1, int(np.searchsorted(cum, _CHUNK, side="right")))
        idx = np.arange(start, stop)
        rep = np.repeat(idx, counts[idx])
        # Offsets of each pair's cell inside its triangle's bounding box.
        local = np.arange(len(rep)) - np.repeat(np.cumsum(counts[idx]) - counts[idx], counts[idx])
        sy, sz = span[rep, 1], span[rep, 2]
        cells = lo[rep] + np.stack([local // (sy * sz), (local // sz) % sy, local % sz], axis=1)
        # Cells already marked need no test.
        new = ~grid[cells[:, 0], cells[:, 1], cells[:, 2]]
        rep, cells = rep[new], cells[new]
        c = cells[tests.overlap(rep, cells + 0.5)]
        grid[c[:, 0], c[:, 1], c[:, 2]] = True
        start = stop
    return grid


class _TriangleTests:
    """Separating-axis test (Akenine-Moller) of triangles against boxes
    [c - h, c + h]^3, with what depends on the triangle alone computed once.

    v0, v1, v2: (T, 3) corners; low, high: (T, 3) their minimum and maximum.
    """

    def __init__(self, v0, v1, v2, low, high, h):
        self.low, self.high, self.h = low, high, h
        e0, e1, e2 = v1 - v0, v2 - v1, v0 - v2
        self.normal = _cross(e0, e1)
        self.dist = _dot(self.normal, v0)
        self.radius = h * np.abs(self.normal).sum(axis=1)
        # Axes u_k x e for the box axes u_k and the edges e: (T, 9, 3).
        axes = []
        for e in (e0, e1, e2):
            zero = np.zeros(len(e))
            axes += [np.stack([zero, -e[:, 2], e[:, 1]], 1), np.stack([e[:, 2], zero, -e[:, 0]], 1),
                     np.stack([-e[:, 1], e[:, 0], zero], 1)]
        self.axes = np.stack(axes, axis=1)
        p = np.stack([np.einsum("tak,tk->ta", self.axes, v) for v in (v0, v1, v2)])
        self.pmin, self.pmax = p.min(axis=0), p.max(axis=0)
        self.axis_radius = h * np.abs(self.axes).sum(axis=2)

    def overlap(self, t, centre):
        """(P,) bool: triangle t[i] meets the box centred at centre[i] (P, 3)."""
        h = self.h
        ok = ((self.low[t] - centre <= h) & (self.high[t] - centre >= -h)).all(axis=1)
        ok &= np.abs(self.dist[t] - _dot(self.normal[t], centre)) <= self.radius[t]
        idx = np.nonzero(ok)[0]
        t, centre = t[idx], centre[idx]
        proj = np.einsum("pak,pk->pa", self.axes[t], centre)
        r = self.axis_radius[t]
        inside = ((self.pmin[t] - proj <= r) & (self.pmax[t] - proj >= -r)).all(axis=1)
        ok[idx[~inside]] = False
        return ok


def _cross(a, b):
    """Row-wise cross products of (P, 3) arrays."""
    return np.stack([a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1],
                     a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                     a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]], axis=1)


def _products(p, q):
    """(P, 3) @ (3, F) without BLAS, whose threads only contend with the
    other render workers for such thin products."""
    return np.einsum("pk,kf->pf", p, q)


def _dot(a, b):
    """Row-wise dot products of (P, 3) arrays."""
    return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2]


def outside_cells(surface, close_holes=0):
    """Cells the outside reaches without crossing surface cells.

    surface: (N, N, N) bool.  With ``close_holes = r > 0`` the outside is
    flooded by a probe r cells wide (a morphological opening of the free
    space), so it cannot pass gaps narrower than about 2r cells.
    Returns (N, N, N) bool.
    """
    r = int(close_holes)
    pad = r + 1
    padded = np.pad(surface, pad)
    cross = ndimage.generate_binary_structure(3, 1)
    wall = ndimage.binary_dilation(padded, cross, iterations=r) if r else padded
    labels, _ = ndimage.label(~wall, cross)
    outside = labels == labels[0, 0, 0]
    if r:
        outside = ndimage.binary_dilation(outside, cross, iterations=r) & ~padded
    s = slice(pad, -pad)
    return outside[s, s, s]


def winding_numbers(vertices, faces, points, chunk=2_000_000):
    """Generalised winding number (Jacobson et al. 2013) of points.

    vertices (V, 3), faces (F, 3), points (P, 3).  Returns (P,) float64: how
    often the surface wraps each point; ~1 inside a closed, outward-oriented
    part even where its surface has holes, ~0 outside.

    Each triangle (A, B, C) adds its solid angle seen from p, from
    a = A - p, b = B - p, c = C - p.  Every term is written through the
    corners and p alone (a . b = A . B - p . (A + B) + p . p, and
    a . (b x c) = A . (B x C) - p . (A x B + B x C + C x A)), so all points
    against all triangles take a few matrix products.  The expansions lose
    digits only within about 1e-7 of a corner; a point that is not in a
    surface cell is half a cell away.
    """
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces, dtype=np.int64)]
    points = np.asarray(points, dtype=np.float64)
    A, B, C = tri[:, 0], tri[:, 1], tri[:, 2]
    volume = _dot(A, _cross(B, C))                             # (F,)
    normal = (_cross(A, B) + _cross(B, C) + _cross(C, A)).T    # (3, F)
    corners = np.stack([A, B, C], axis=1)                      # (F, 3, 3)
    norms2 = (corners ** 2).sum(axis=2).T                      # (3, F): |A|^2, |B|^2, |C|^2
    pairs = np.stack([_dot(A, B), _dot(B, C), _dot(C, A)])      # (3, F)
    sums = [(A + B).T, (B + C).T, (C + A).T]
    out = np.zeros(len(points))
    step = max(1, chunk // max(1, len(tri)))
    for s in range(0, len(points), step):
        p = points[s:s + step]
        pp = _dot(p, p)[:, None]
        la, lb, lc = (np.sqrt(norms2[k] - 2.0 * _products(p, corners[:, k].T) + pp) for k in range(3))
        ab, bc, ca = (pairs[k] - _products(p, sums[k]) + pp for k in range(3))
        det = volume - _products(p, normal)
        den = la * lb * lc + ab * lc + bc * la + ca * lb
        out[s:s + step] = np.arctan2(det, den).sum(axis=1) / (2 * np.pi)
    return out


def voxelize(vertices, faces, resolution=32, close_holes=1):
    """Solid occupancy grid of a mesh in the object frame.

    vertices: (V, 3) float inside [-0.5, 0.5]^3; faces: (F, 3) int.
    close_holes: surface gaps up to about 2*close_holes cells wide are sealed.
    Returns voxels: (N, N, N) bool, indexed [x, y, z]; cell (i, j, k) is centred
    at ((i + 0.5)/N - 0.5, (j + 0.5)/N - 0.5, (k + 0.5)/N - 0.5).
    """
    surface = surface_voxels(vertices, faces, resolution)
    outside = outside_cells(surface, 0)
    if close_holes:
        # Cells the plain flood reached but a wider probe cannot: the inside of
        # a part seen through a small hole, or just a concave corner.  The
        # winding number tells them apart.
        candidates = outside & ~outside_cells(surface, close_holes)
        if candidates.any():
            idx = np.argwhere(candidates)
            w = winding_numbers(vertices, faces, (idx + 0.5) / resolution - 0.5)
            inside = idx[np.abs(w) >= 0.5]
            outside[tuple(inside.T)] = False
    return surface | ~outside


def cell_centers(resolution=32):
    """(N, N, N, 3) float64 object-frame centres of the cells."""
    c = (np.arange(resolution) + 0.5) / resolution - 0.5
    return np.stack(np.meshgrid(c, c, c, indexing="ij"), axis=-1)
