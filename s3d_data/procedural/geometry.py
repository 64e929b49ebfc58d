"""Closed building blocks for procedural models (y up).

Every function returns a watertight, outward-oriented ``trimesh.Trimesh``
with one RGBA face colour, so a model is a concatenation of closed parts
(overlaps allowed: the voxeliser and the renderer need no boolean union).
"""

from __future__ import annotations

import numpy as np
import trimesh


def _finish(vertices, faces, color):
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
    mesh.fix_normals()  # outward orientation; cheap on one closed part
    paint(mesh, color)
    return mesh


def paint(mesh, color):
    """Set every face of ``mesh`` to ``color``: (3,) or (4,) floats in [0, 1]."""
    rgba = np.ones(4)
    rgba[: len(color)] = color
    mesh.visual.face_colors = np.tile(np.round(rgba * 255).astype(np.uint8), (len(mesh.faces), 1))
    return mesh


def lathe(profile, color, sections=48):
    """Solid of revolution about the y axis.

    profile: (P, 2) (radius, y) points of a closed outline traversed once;
    points with radius 0 lie on the axis and become single vertices, every
    other point a ring of ``sections`` vertices.  The outline must start and
    end on the axis (r = 0), so the surface is closed.
    """
    profile = np.asarray(profile, dtype=np.float64)
    if profile[0, 0] != 0 or profile[-1, 0] != 0:
        raise ValueError("lathe: the profile must start and end on the axis (radius 0)")
    theta = np.linspace(0, 2 * np.pi, sections, endpoint=False)
    verts, rings = [], []
    for r, y in profile:
        if r == 0:
            rings.append([len(verts)])
            verts.append([0.0, y, 0.0])
        else:
            rings.append(list(range(len(verts), len(verts) + sections)))
            verts.extend(np.stack([r * np.sin(theta), np.full(sections, y), r * np.cos(theta)], 1))
    faces = []
    for a, b in zip(rings[:-1], rings[1:]):
        for s in range(sections):
            s1 = (s + 1) % sections
            if len(a) == 1 and len(b) > 1:
                faces.append([a[0], b[s], b[s1]])
            elif len(b) == 1 and len(a) > 1:
                faces.append([a[s], b[0], a[s1]])
            elif len(a) > 1:
                faces.append([a[s], b[s], b[s1]])
                faces.append([a[s], b[s1], a[s1]])
    return _finish(np.asarray(verts), np.asarray(faces), color)


def tube(path, radius, color, sides=16, aspect=1.0):
    """A closed tube swept along a polyline, with flat end caps.

    path: (P, 3) centre-line points, P >= 2.
    radius: cross-section radius; ``aspect`` stretches it along the
    direction perpendicular to the path's plane (elliptic cross-sections).
    """
    path = np.asarray(path, dtype=np.float64)
    tang = np.gradient(path, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    # A rotation-minimising frame, started from any normal of the first tangent.
    ref = np.array([0.0, 0.0, 1.0]) if abs(tang[0, 2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    normal = np.cross(tang[0], ref)
    normal /= np.linalg.norm(normal)
    theta = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    verts = []
    for p, tg in zip(path, tang):
        normal = normal - tg * np.dot(normal, tg)
        normal /= np.linalg.norm(normal)
        binormal = np.cross(tg, normal)
        ring = p + radius * (np.cos(theta)[:, None] * normal + aspect * np.sin(theta)[:, None] * binormal)
        verts.extend(ring)
    n = len(path)
    faces = []
    for i in range(n - 1):
        for s in range(sides):
            a, b = i * sides + s, i * sides + (s + 1) % sides
            faces.append([a, b, b + sides])
            faces.append([a, b + sides, a + sides])
    c0, c1 = len(verts), len(verts) + 1
    verts.extend([path[0], path[-1]])
    for s in range(sides):
        faces.append([c0, (s + 1) % sides, s])
        last = (n - 1) * sides
        faces.append([c1, last + s, last + (s + 1) % sides])
    return _finish(np.asarray(verts), np.asarray(faces), color)


def box(center, size, color):
    """Axis-aligned box: center (3,), size (3,) full extents."""
    mesh = trimesh.creation.box(extents=size)
    mesh.apply_translation(center)
    return paint(mesh, color)


def cylinder(p0, p1, radius, color, sections=24):
    """Closed cylinder between the points p0 and p1."""
    mesh = trimesh.creation.cylinder(radius=radius, segment=np.array([p0, p1], dtype=np.float64),
                                     sections=sections)
    return paint(mesh, color)


def combine(parts):
    """Concatenate closed parts into one mesh, keeping their face colours."""
    return trimesh.util.concatenate(parts)


def jitter_color(rng, base, spread=0.08):
    """``base`` RGB moved by up to ``spread`` per channel, kept in [0, 1]."""
    return np.clip(np.asarray(base, dtype=np.float64) + rng.uniform(-spread, spread, 3), 0, 1)


# ----------------------------------------------------------------------------
# More closed parts: lofts, prisms, wings, spheres; transforms; named assembly.

def _ring_normal_ok(ring, center):
    """True when the closed planar-ish polygon ``ring`` is star-shaped about
    ``center`` (every edge turns the same way), so a fan cap is valid."""
    a = ring - center
    b = np.roll(a, -1, axis=0)
    cross = np.cross(a, b)
    ref = cross.sum(axis=0)
    norm = np.linalg.norm(ref)
    if norm == 0:
        return False
    return bool((cross @ (ref / norm) > 0).all())


def loft(rings, color):
    """Closed solid through a sequence of cross-section rings.

    rings: list of (P, 3) arrays with the same P (P >= 3), each a closed
    polygon traversed in the same rotational sense; the first and the last
    may instead be a single point (shape (1, 3)), which closes that end to a
    tip.  Ends that are full rings are capped with a fan from the ring's
    centroid, so they must be star-shaped about it (checked).
    """
    rings = [np.asarray(r, dtype=np.float64).reshape(-1, 3) for r in rings]
    if len(rings) < 2:
        raise ValueError("loft: needs at least two rings")
    sizes = {len(r) for r in rings if len(r) > 1}
    if len(sizes) != 1 or any(len(r) == 1 for r in rings[1:-1]):
        raise ValueError("loft: inner rings must all have the same number (>= 3) of points")
    P = sizes.pop()
    if P < 3:
        raise ValueError("loft: rings need at least 3 points")
    verts, idx = [], []
    for r in rings:
        idx.append(list(range(len(verts), len(verts) + len(r))))
        verts.extend(r)
    faces = []
    for a, b in zip(idx[:-1], idx[1:]):
        for s in range(P):
            s1 = (s + 1) % P
            if len(a) == 1:
                faces.append([a[0], b[s1], b[s]])
            elif len(b) == 1:
                faces.append([a[s], a[s1], b[0]])
            else:
                faces.append([a[s], a[s1], b[s1]])
                faces.append([a[s], b[s1], b[s]])
    for end, ring_idx, flip in ((rings[0], idx[0], True), (rings[-1], idx[-1], False)):
        if len(end) == 1:
            continue
        c = end.mean(axis=0)
        if not _ring_normal_ok(end, c):
            raise ValueError("loft: an end ring is not star-shaped about its centroid")
        ci = len(verts)
        verts.append(c)
        for s in range(P):
            s1 = (s + 1) % P
            tri = [ci, ring_idx[s1], ring_idx[s]] if flip else [ci, ring_idx[s], ring_idx[s1]]
            faces.append(tri)
    return _finish(np.asarray(verts), np.asarray(faces), color)


# Which world axes the two outline coordinates map to, per extrusion axis.
_PLANE = {0: (2, 1), 1: (0, 2), 2: (0, 1)}


def _embed(outline, axis, level):
    outline = np.asarray(outline, dtype=np.float64)
    pts = np.zeros((len(outline), 3))
    a, b = _PLANE[axis]
    pts[:, a], pts[:, b] = outline[:, 0], outline[:, 1]
    pts[:, axis] = level
    return pts


def prism(outline, start, stop, color, axis=0):
    """A polygon extruded along a world axis.

    outline: (P, 2) closed polygon, star-shaped about its vertex centroid, in
    the plane of the other two axes: (z, y) for axis 0 (x), (x, z) for axis 1
    (y), (x, y) for axis 2 (z).  start, stop: extent along ``axis``.
    """
    return loft([_embed(outline, axis, start), _embed(outline, axis, stop)], color)


def ellipse(n, rx, ry, center=(0.0, 0.0)):
    """(n, 2) points of an ellipse, counter-clockwise from angle 0."""
    q = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([center[0] + rx * np.cos(q), center[1] + ry * np.sin(q)], 1)


def airfoil(n, chord, thickness):
    """(2n - 2, 2) closed symmetric airfoil outline (NACA 00xx shape, closed
    trailing edge): coordinates (c, h) with the leading edge at c = 0 and the
    trailing edge at c = -chord (so a wing whose chord runs along z has its
    leading edge towards +z); ``thickness`` is the full maximum thickness."""
    s = (1 - np.cos(np.linspace(0, np.pi, n))) / 2
    yt = 0.2969 * np.sqrt(s) - 0.1260 * s - 0.3516 * s**2 + 0.2843 * s**3 - 0.1036 * s**4
    yt *= (thickness / 2) / yt.max()
    upper = np.stack([-s * chord, yt], 1)
    lower = np.stack([-s * chord, -yt], 1)[-2:0:-1]
    return np.concatenate([upper, lower])


def rounded_rect(width, height, radius, n=4, center=(0.0, 0.0)):
    """(4n, 2) outline of a rectangle with rounded corners (convex)."""
    radius = min(radius, width / 2 * 0.999, height / 2 * 0.999)
    hx, hy = width / 2 - radius, height / 2 - radius
    pts = []
    for k, (sx, sy) in enumerate(((1, 1), (-1, 1), (-1, -1), (1, -1))):
        q = np.linspace(0, np.pi / 2, n) + k * np.pi / 2
        pts.extend(np.stack([sx * hx + radius * np.cos(q), sy * hy + radius * np.sin(q)], 1))
    return np.asarray(pts) + np.asarray(center)


def sphere(center, radius, color, subdivisions=2):
    """Closed icosphere."""
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    mesh.apply_translation(center)
    return paint(mesh, color)


def transformed(mesh, matrix):
    """``mesh`` moved by a 4x4 rigid transform (in place; returned)."""
    mesh.apply_transform(matrix)
    return mesh


def rotation(axis, angle, point=(0.0, 0.0, 0.0)):
    """4x4 rotation by ``angle`` radians about ``axis`` through ``point``."""
    return trimesh.transformations.rotation_matrix(angle, axis, point)


def assemble(parts):
    """Concatenate (role, mesh) pairs grouped by role.

    Returns (mesh, ranges): ranges maps each role, in order of first
    appearance, to [first_face, stop_face) of its faces in ``mesh``.
    """
    order = []
    groups = {}
    for role, mesh in parts:
        if role not in groups:
            order.append(role)
            groups[role] = []
        groups[role].append(mesh)
    meshes, ranges, start = [], {}, 0
    for role in order:
        n = sum(len(m.faces) for m in groups[role])
        ranges[role] = [start, start + n]
        start += n
        meshes.extend(groups[role])
    return combine(meshes), ranges


def post(bottom, top, size_bottom, size_top, color, round_section=False, sides=16):
    """A straight leg or column between two points, with horizontal end faces
    (it stands flat on the floor however it leans).

    bottom, top: (3,) centres of the end faces (top above bottom).
    size_bottom, size_top: full side (square) or diameter (round) at each end.
    """
    bottom = np.asarray(bottom, dtype=np.float64)
    top = np.asarray(top, dtype=np.float64)
    if round_section:
        unit = ellipse(sides, 0.5, 0.5)
    else:
        unit = np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]])
    rings = []
    for c, s in ((bottom, size_bottom), (top, size_top)):
        ring = np.zeros((len(unit), 3))
        ring[:, 0] = c[0] + s * unit[:, 0]
        ring[:, 2] = c[2] + s * unit[:, 1]
        ring[:, 1] = c[1]
        rings.append(ring)
    return loft(rings, color)


def fillet_path(points, radius, n=6):
    """A polyline with its inner corners rounded (quadratic Bezier arcs that
    start ``radius`` before and end ``radius`` after each corner)."""
    pts = np.asarray(points, dtype=np.float64)
    out = [pts[0]]
    for i in range(1, len(pts) - 1):
        a, b, c = pts[i - 1], pts[i], pts[i + 1]
        da = a - b
        dc = c - b
        ra = min(radius, np.linalg.norm(da) / 2)
        rc = min(radius, np.linalg.norm(dc) / 2)
        p0 = b + da / np.linalg.norm(da) * ra
        p2 = b + dc / np.linalg.norm(dc) * rc
        for t in np.linspace(0, 1, n):
            out.append((1 - t) ** 2 * p0 + 2 * (1 - t) * t * b + t ** 2 * p2)
    out.append(pts[-1])
    return np.asarray(out)


def pick(rng, options, weights=None):
    """One of ``options`` (a tuple of names), optionally weighted."""
    if weights is None:
        return options[int(rng.integers(len(options)))]
    w = np.asarray(weights, dtype=np.float64)
    return options[int(rng.choice(len(options), p=w / w.sum()))]


def jsonable(value):
    """``value`` with numpy scalars and arrays turned into plain Python
    (dicts, lists, floats, ints, bools, strings), for JSON."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [jsonable(v) for v in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value)
    return value


def turn_to_front(mesh):
    """``mesh`` (in place; returned) turned 180 degrees about the y axis:
    ``(x, y, z) -> (-x, y, -z)``.  The recipes build a model with its front
    towards +z; this turns it to face -z, the object frame's front
    (CONVENTIONS: ShapeNetCore v2's), seen by the az = 180 camera."""
    mesh.apply_transform(np.diag([-1.0, 1.0, -1.0, 1.0]))
    return mesh


class Draws:
    """The drawn values of one model, with a caller's overrides.

    ``rng`` draws every value as usual; a value named in ``overrides`` is
    drawn too (so the other values stay what they would have been) and
    then replaced by the override.  Values derived from an overridden one
    follow it (a mug's wall, drawn as a fraction of its radius, scales
    with an overridden radius).

    allowed: {name: (lo, hi)} for numbers (the generator's units, as in its
    params) or {name: (style, ...)} for styles.  Unknown names, values of
    the wrong type or out of range raise ValueError at once; :meth:`finish`
    raises for overrides the model never used (a taper for a straight body).
    """

    def __init__(self, rng, overrides, allowed: dict):
        self.rng = rng
        self.overrides = dict(overrides or {})
        self.used = set()
        for key, value in self.overrides.items():
            if key not in allowed:
                raise ValueError(f"unknown override {key!r}; allowed: {', '.join(allowed)}")
            rule = allowed[key]
            if isinstance(rule[0], str):
                if value not in rule:
                    raise ValueError(f"override {key} = {value!r}: allowed values are "
                                     f"{', '.join(map(repr, rule))}")
                continue
            lo, hi = rule
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer,
                                                                 np.floating)):
                raise ValueError(f"override {key} = {value!r}: expected a number")
            if not np.isfinite(value) or not lo <= value <= hi:
                raise ValueError(f"override {key} = {value!r} is out of range; "
                                 f"allowed {lo} <= {key} <= {hi}")

    def value(self, key, drawn):
        """``drawn``, or the override of ``key``."""
        if key in self.overrides:
            self.used.add(key)
            value = self.overrides[key]
            return value if isinstance(value, str) else float(value)
        return drawn

    def uniform(self, key, lo, hi):
        """rng.uniform(lo, hi), or the override of ``key``."""
        return self.value(key, self.rng.uniform(lo, hi))

    def pick(self, key, options, weights=None):
        """:func:`pick` of ``options``, or the override of ``key``."""
        return self.value(key, pick(self.rng, options, weights))

    def given(self, key) -> bool:
        """Whether ``key`` is overridden."""
        return key in self.overrides

    def finish(self, params):
        """Raise ValueError for overrides this model did not use."""
        unused = sorted(set(self.overrides) - self.used)
        if unused:
            styles = ", ".join(f"{k} {v!r}" for k, v in params.items() if isinstance(v, str))
            raise ValueError(f"override {', '.join(unused)} not used by this model ({styles}); "
                             "override the style it belongs to as well")
