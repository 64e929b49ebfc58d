"""Orientation proposals for a folder of meshes (``s3d-data orient``): for
each mesh, the rotation into the object frame (y up, front -z) under which
it looks most like its category's procedural models, written as an
orientation file (:mod:`s3d_data.orientation`) for a person to check
against a contact sheet.

How a proposal is made (docs/SOURCES.md has the measurements):

1. Candidate frames: the file's own axes, the file's axes turned about y
   to the surface's dominant wall directions, the principal axes of the
   surface (area-weighted), and for each of the six largest faces of the
   convex hull (a flat base, a seat, a floor contact) the frame with that
   face's normal as one axis and the principal axes of the rest in its plane.
2. The mesh is normalised and voxelised (32^3) in each frame; each of the
   24 axis-permutation rotations of that grid is scored by its largest IoU
   with the solid voxels of procedural models of the category, so the
   category's shape picks the up axis and front: a chair's back, a mug's
   handle on +x, an airplane's fin at the back.
3. Per category (:data:`RULES`, each measured on real meshes): only
   rotations on which the object stands are kept (:func:`standing_margin`:
   not a mug on its side, not a chair on its head); a flat base at the
   bottom adds to a mug's score (:func:`flat_base`: the base, not the rim);
   a chair's back and an airplane's fin lie behind (:func:`top_behind`
   helps choose the front about the chosen up).
4. A file whose own +y (in one of the two file frames) scores within
   :data:`KEEP_UP` of the best keeps it as up (most files are already y
   up); a rotation within 5 degrees of an axis permutation is snapped to
   it, any other is levelled, turned to stand on the convex-hull face under
   it (:func:`_level`), and a mug's then turned (up to 60 degrees) to put
   its handle on +x.

Each entry's note gives the match and two margins: how much better the
chosen up axis scored than the best other one, and the chosen front than
the best other front about the same up; a small margin (:data:`DOUBTFUL`)
marks the entry for checking.
"""

from __future__ import annotations

import itertools
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from PIL import Image, ImageDraw
from scipy.spatial import ConvexHull, QhullError
from tqdm import tqdm

from . import cameras, meshes, procedural, sources
from .files import atomic_write_bytes, atomic_write_text, package_versions, png_bytes
from .frame import normalize
from .orientation import entry_lines, orientation_text, rotation_from_axes
from .render import Renderer
from .specs import RenderSpec, SourceSpec
from .voxelize import voxelize

RESOLUTION = 32
"""Voxel grid of the comparison (cells per side)."""
EXEMPLARS = 40
"""Procedural models of the category compared with (:func:`exemplar_grids`)."""
WIDER = {
    "mug": {"height": (0.3, 3.0)},
    "chair": {"seat_height": (0.38, 0.9), "back_height": (0.28, 1.1), "seat_width": (0.38, 1.0)},
}
"""Overrides drawn for half of the exemplars (generator units): squat and
tall mugs; bar-height, tall-backed and wide chairs."""
EXEMPLAR_SEED = 1
KEEP_UP = 0.15
"""A file's own +y stays up when its best score is within this fraction of the best."""
LEVEL_DEG = 12.0
LEVEL_AREA = 0.03
"""A proposal not on the file's axes is turned (by up to LEVEL_DEG degrees)
to stand on the largest convex-hull face under it of at least LEVEL_AREA of
the hull's area."""
SNAP_DEG = 5.0
"""A proposal within this angle of an axis permutation becomes that permutation."""
STAND_DEG = 8.0
STAND_MARGIN = 0.02
"""An object stands when its centre projects at least STAND_MARGIN of its
size inside the support of the hull faces within STAND_DEG of facing down."""
RULES = {
    "mug": {"stands": True, "flat_base": 1.0, "handle_x": True},
    "chair": {"stands": True, "top_behind": 1.0},
    "airplane": {"top_behind": 1.0},
    "stool": {"stands": True},
    "table": {"stands": True},
    "car": {"stands": True},
}
"""Per category: ``stands`` keeps only proposals on which the object stands
(an airplane without its gear stands on nothing, so it has none);
``flat_base``: the weight of :func:`flat_base` added to the match;
``top_behind``: that of :func:`top_behind` added when choosing the front
about the chosen up; ``handle_x``: a proposal off the file's axes is
turned about up to put the handle on +x (:func:`_handle_to_x`)."""
DOUBTFUL = 0.02
"""Margins (IoU) below this mark an entry for checking."""
SHEET_VIEWS = ((180.0, 20.0), (90.0, 15.0))
"""(azimuth, elevation) of the sheet's views, degrees: the front towards the
viewer (CONVENTIONS: az = 180 faces the object's front, -z), then the side
from +x (the front to the right)."""


def _axis_rotations():
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            R = np.zeros((3, 3))
            R[np.arange(3), perm] = signs
            if np.linalg.det(R) > 0:
                out.append(R)
    return np.stack(out)


AXIS_ROTATIONS = _axis_rotations()
"""(24, 3, 3) the proper rotations that permute and flip the axes."""


@dataclass(frozen=True)
class Proposal:
    """The proposed orientation of one mesh."""

    rotation: np.ndarray
    """(3, 3) ``x_object = rotation @ x_loaded``."""
    score: float
    """Largest voxel IoU with a procedural model of the category (for mugs
    plus :func:`flat_base`)."""
    up_margin: float
    """Score minus the best score with another up axis (> 30 degrees away)."""
    front_margin: float
    """Score minus the best score with the same up and another front."""
    frame: str
    """The candidate frame it came from: file axes, principal axes, hull face."""

    @property
    def doubtful(self) -> bool:
        return min(self.up_margin, self.front_margin) < DOUBTFUL

    def note(self) -> str:
        check = "; check it" if self.doubtful else ""
        return (f"proposed from the {self.frame}: match {self.score:.3f}, up margin "
                f"{self.up_margin:.3f}, front margin {self.front_margin:.3f}{check}")


# ---------------------------------------------------------------- core (arrays)

def _proper(F):
    F = np.array(F, dtype=np.float64)
    if np.linalg.det(F) < 0:
        F[2] *= -1
    return F


def _principal_axes(centers, areas, normal=None):
    """(3, 3) rows: principal axes (largest spread first) of area-weighted
    points; with ``normal``, the first two lie in its plane and the third is it."""
    mu = (centers * areas[:, None]).sum(0) / areas.sum()
    d = centers - mu
    if normal is not None:
        d = d - np.outer(d @ normal, normal)
    w, V = np.linalg.eigh((d.T * areas) @ d)
    axes = V[:, ::-1].T
    if normal is not None:
        x = axes[0] - normal * (axes[0] @ normal)
        x /= np.linalg.norm(x)
        axes = np.stack([x, np.cross(normal, x), normal])
    return _proper(axes)


def candidate_frames(mesh: trimesh.Trimesh, hull_faces: int = 6):
    """[(name, (3, 3) frame)]: the file axes, the principal axes, a frame
    per large convex-hull face and the file axes turned to the walls
    (:func:`_turned_about_y`), without frames an axis permutation of an
    earlier one (within 3 degrees).  A frame's rows are its axes."""
    centers, areas = mesh.triangles_center, mesh.area_faces
    found = [("file axes", np.eye(3)), ("principal axes", _principal_axes(centers, areas))]
    try:
        hull = mesh.convex_hull
        order = np.argsort(-hull.facets_area)[:hull_faces]
        for i in order:
            n = hull.facets_normal[i] / np.linalg.norm(hull.facets_normal[i])
            found.append(("hull face", _principal_axes(centers, areas, n)))
    except Exception:  # a degenerate hull (qhull fails in many ways): no such frames
        pass
    found.append(("file's y axis, turned to its walls", _turned_about_y(mesh)))
    out = []
    for name, F in found:
        if not any(_near_axis_rotation(F @ G.T, 3.0) is not None for _, G in out):
            out.append((name, F))
    return out


def _turned_about_y(mesh):
    """The file frame turned about its y axis so that the dominant directions
    of the surface's horizontal normals (walls, a chair's back) lie along x
    and z: for files that are y up but turned by an odd angle."""
    n, a = mesh.face_normals, mesh.area_faces
    side = np.abs(n[:, 1]) < 0.3
    q = 4 * np.arctan2(n[side, 0], n[side, 2])
    turn = np.arctan2((a[side] * np.sin(q)).sum(), (a[side] * np.cos(q)).sum()) / 4
    c, s = np.cos(turn), np.sin(turn)
    return np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])


def _near_axis_rotation(R, deg):
    """The axis permutation within ``deg`` degrees of rotation R, or None."""
    cos = (np.trace(AXIS_ROTATIONS @ np.asarray(R).T, axis1=1, axis2=2) - 1) / 2
    best = int(np.argmax(cos))
    return AXIS_ROTATIONS[best] if cos[best] >= np.cos(np.radians(deg)) else None


def rotate_grid(grid, R):
    """A voxel grid (N, N, N), indexed [x, y, z], under the axis permutation
    R (one of :data:`AXIS_ROTATIONS`): ``out[R @ p] = grid[p]`` for cell centres p."""
    perm = [int(np.flatnonzero(R[i])[0]) for i in range(3)]
    out = np.transpose(grid, perm)
    flips = tuple(i for i in range(3) if R[i, perm[i]] < 0)
    return np.flip(out, axis=flips) if flips else out


def solid(mesh, resolution=RESOLUTION):
    """(N, N, N) bool solid voxels of ``mesh`` after normalising it."""
    m = normalize(mesh)[0]
    return voxelize(m.vertices, m.faces, resolution, 1)


def exemplar_grids(category: str, count: int = EXEMPLARS, resolution: int = RESOLUTION):
    """(count, N, N, N) bool solid voxels of procedural models of ``category``
    in the object frame: half of them the catalogue's (seed 0, indices
    0, 1, ...), half, for the categories of :data:`WIDER`, drawn with wider
    proportions than the catalogue's (real meshes go beyond it)."""
    wide = WIDER.get(category)
    n_wide = count // 2 if wide else 0
    grids = [solid(procedural.generate(category, 0, i)[0], resolution)
             for i in range(count - n_wide)]
    module = getattr(procedural, category)
    for i in range(n_wide):
        rng = np.random.default_rng([EXEMPLAR_SEED, i])
        overrides = {k: float(rng.uniform(lo, hi)) for k, (lo, hi) in wide.items()}
        mesh, _ = module.generate(np.random.default_rng([EXEMPLAR_SEED, i, 1]), overrides=overrides)
        grids.append(solid(mesh, resolution))
    return np.stack(grids)


def _angle(a, b):
    return float(np.degrees(np.arccos(np.clip(np.dot(a, b), -1.0, 1.0))))


def standing_margin(hull, center, down, size):
    """How far inside its support the object stands with ``down`` (a unit
    direction) towards the floor: the support polygon is the convex hull of
    the hull's points on faces facing ``down`` (within :data:`STAND_DEG`)
    that lie within 3 % of ``size`` of the lowest, and the margin is the
    distance, as a fraction of ``size``, from ``center``'s projection to its
    nearest edge; negative when outside or on a point or line contact (a
    cylinder on its side)."""
    sel = hull.face_normals @ down > np.cos(np.radians(STAND_DEG))
    if not sel.any():
        return -1.0
    pts = hull.vertices[np.unique(hull.faces[sel])]
    h = pts @ down
    pts = pts[h >= h.max() - 0.03 * size]
    e1 = np.cross(down, [1.0, 0.0, 0.0] if abs(down[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    basis = np.stack([e1, np.cross(down, e1)])
    flat = pts @ basis.T
    if len(flat) < 3 or np.linalg.matrix_rank(flat - flat.mean(0), tol=1e-3 * size) < 2:
        return -1.0
    try:
        eq = ConvexHull(flat).equations
    except QhullError:
        return -1.0
    c = basis @ center
    return float(-(eq[:, :2] @ c + eq[:, 2]).max() / size)


def flat_base(mesh, down, size):
    """Fraction of the surface area on faces facing ``down`` (either way,
    within 15 degrees) that lie within 2 % of ``size`` of the lowest point:
    a mug's base, not its rim."""
    n = mesh.face_normals
    c = mesh.triangles_center @ down
    sel = (np.abs(n @ down) > np.cos(np.radians(15))) & (c >= c.max() - 0.02 * size)
    return float(mesh.area_faces[sel].sum() / mesh.area_faces.sum())


def top_behind(mesh, R, size):
    """How far behind (towards +z of the object frame, as a fraction of
    ``size``) the top quarter of ``mesh``'s height lies from its middle,
    under rotation R (rows: the object's axes in mesh coordinates): a
    chair's back, an airplane's fin."""
    c = mesh.triangles_center
    a = mesh.area_faces
    h = c @ R[1]
    top = h >= h.min() + 0.75 * (h.max() - h.min())
    if not top.any():
        return 0.0
    z = c @ R[2]
    return float(((z[top] * a[top]).sum() / a[top].sum() - (z * a).sum() / a.sum()) / size)


def propose(mesh: trimesh.Trimesh, exemplars, category: str) -> Proposal:
    """The :class:`Proposal` for ``mesh`` (in its loaded coordinates) as a
    ``category`` model, against ``exemplars`` ((K, N, N, N) bool,
    :func:`exemplar_grids`) and the category's :data:`RULES`."""
    rules = RULES.get(category, {})
    ex = exemplars.reshape(len(exemplars), -1).astype(np.float32)
    ex_size = ex.sum(axis=1)
    scored = []  # (score, frame name, rotation)
    for name, F in candidate_frames(mesh):
        framed = mesh.copy()
        T = np.eye(4)
        T[:3, :3] = F
        framed.apply_transform(T)
        grid = solid(framed, exemplars.shape[1])
        for Q in AXIS_ROTATIONS:
            v = rotate_grid(grid, Q).reshape(-1).astype(np.float32)
            inter = ex @ v
            iou = inter / np.maximum(ex_size + v.sum() - inter, 1.0)
            scored.append((float(iou.max()), name, Q @ F))
    size = float(np.ptp(mesh.vertices, axis=0).max())
    if rules.get("flat_base"):
        w = rules["flat_base"]
        scored = [(sc + w * flat_base(mesh, -R[1], size), name, R) for sc, name, R in scored]
    scored.sort(key=lambda s: -s[0])
    pool = scored
    if rules.get("stands"):
        pool = _standing(mesh, scored, size) or scored
    best = pool[0]
    as_is = [s for s in pool if s[1].startswith("file") and s[2][1, 1] > 0.99]
    if as_is and as_is[0][0] >= best[0] * (1 - KEEP_UP):
        best = as_is[0]
    if rules.get("top_behind"):
        # The up and the frame stay; of its quarter turns about up, the
        # asymmetry term helps choose the front.
        w = rules["top_behind"]
        same_up = [s for s in pool if np.abs(s[2][1] - best[2][1]).max() < 1e-9]
        best = max(same_up, key=lambda s: s[0] + w * top_behind(mesh, s[2], size))
    score, name, R = best
    snapped = _near_axis_rotation(R, SNAP_DEG)
    R = snapped if snapped is not None else _level(mesh, R)
    if rules.get("handle_x") and snapped is None:
        R = _handle_to_x(mesh, R, size)
    other_up = [s[0] for s in pool if _angle(s[2][1], R[1]) > 30]
    other_front = [s[0] for s in pool if _angle(s[2][1], R[1]) < 15
                   and _angle(s[2][2], R[2]) > 30]
    return Proposal(R, score, score - max(other_up, default=0.0),
                    score - max(other_front, default=0.0), name)


def _standing(mesh, scored, size):
    """The scored rotations on which ``mesh`` stands (none if its hull fails)."""
    try:
        hull = mesh.convex_hull
    except Exception:  # a degenerate hull (qhull fails in many ways): no test
        return []
    center = (mesh.triangles_center * mesh.area_faces[:, None]).sum(0) / mesh.area_faces.sum()
    return [s for s in scored if standing_margin(hull, center, -s[2][1], size) >= STAND_MARGIN]


def _handle_to_x(mesh, R, size):
    """R turned about its up axis (by at most 60 degrees) to put a mug's
    handle on +x: the handle is what reaches furthest from the body's axis,
    so it lies where the vertices within 90 % of the largest horizontal
    distance from the surface's centroid are."""
    c, a = mesh.triangles_center @ R.T, mesh.area_faces
    v = mesh.vertices @ R.T
    flat = (v - (c * a[:, None]).sum(0) / a.sum())[:, [0, 2]]
    r = np.hypot(flat[:, 0], flat[:, 1])
    d = flat[r >= 0.9 * r.max()].mean(axis=0)
    t = np.arctan2(d[1], d[0])  # the turn about y taking (cos t, 0, sin t) to +x
    if np.hypot(*d) < 0.1 * size or abs(t) > np.radians(60):
        return R
    turn = np.array([[np.cos(t), 0.0, np.sin(t)], [0.0, 1.0, 0.0], [-np.sin(t), 0.0, np.cos(t)]])
    return turn @ R


def _level(mesh, R):
    """R with its up turned (by at most :data:`LEVEL_DEG`) to stand on the
    largest convex-hull face under it, as the object would stand on a floor."""
    try:
        hull = mesh.convex_hull
        normals, areas = hull.facets_normal, hull.facets_area
    except Exception:  # a degenerate hull: keep R
        return R
    if not len(areas):
        return R
    down = -R[1]
    cos = normals @ down / np.linalg.norm(normals, axis=1)
    ok = (cos > np.cos(np.radians(LEVEL_DEG))) & (areas >= LEVEL_AREA * areas.sum())
    if not ok.any():
        return R
    n = normals[np.flatnonzero(ok)[np.argmax(areas[ok])]]
    return rotation_from_axes(-n, -R[2])


# ---------------------------------------------------------------- contact sheet

def sheet_tile(renderer: Renderer, mesh, label: str, flagged: bool):
    """(H, W, 3) uint8: ``mesh`` (object frame, normalised here) from the
    :data:`SHEET_VIEWS`, side by side, under a strip with ``label`` (red
    when ``flagged``)."""
    m = normalize(mesh)[0]
    size = renderer.image_size
    K = cameras.intrinsics(size, 52.0)
    Rs, ts = zip(*(cameras.extrinsics(a, e, 2.0) for a, e in SHEET_VIEWS))
    rgb = renderer.surface_views(m.vertices, m.faces, (176, 150, 120), K, np.stack(Rs),
                                 np.stack(ts), zfar=3.0)
    views = np.concatenate(list(rgb), axis=1)
    strip = Image.new("RGB", (views.shape[1], 14), (255, 255, 255))
    ImageDraw.Draw(strip).text((3, 1), label, fill=(200, 0, 0) if flagged else (0, 0, 0))
    return np.concatenate([np.asarray(strip), views], axis=0)


def grid_sheet(tiles, columns: int = 6, gap: int = 4):
    """Tiles of one shape laid out in rows of ``columns``, white gaps."""
    h, w = tiles[0].shape[:2]
    rows = -(-len(tiles) // columns)
    sheet = np.full((rows * (h + gap), columns * (w + gap), 3), 255, np.uint8)
    for i, t in enumerate(tiles):
        r, c = divmod(i, columns)
        sheet[r * (h + gap):r * (h + gap) + h, c * (w + gap):c * (w + gap) + w] = t
    return sheet


# ---------------------------------------------------------------- the command

@dataclass
class OrientSummary:
    """What :func:`orient_folder` did."""

    out: Path
    sheet: Path
    proposed: int
    doubtful: list
    """Model ids whose margins are small (check those first)."""
    failed: list
    """(model id, reason) of meshes that could not be loaded."""

    def line(self) -> str:
        return (f"{self.proposed} proposals -> {self.out} ({len(self.doubtful)} to check first, "
                f"marked 'check it'); {len(self.failed)} not loaded; contact sheet -> {self.sheet}")


def orient_folder(folder, category: str, out=None, sheet=None, *, overwrite: bool = False,
                  progress: bool = True, backend: str = "auto", announce=None) -> OrientSummary:
    """Propose an orientation file for the meshes of ``folder`` (any mesh
    source) as models of ``category`` (a procedural category): write it to
    ``out`` (default ``folder/orientation.toml``) and a contact sheet of every
    mesh after its proposed rotation to ``sheet`` (default: ``out`` with
    ``.png``).  Existing files are kept unless ``overwrite``; raises
    :class:`s3d_data.sources.SourceError` for an unusable folder or category,
    FileExistsError for a file that exists."""
    if category not in procedural.categories():
        raise sources.SourceError(f"category {category!r}: orient compares with procedural "
                                  f"models; give one of {', '.join(procedural.categories())}")
    folder = Path(folder)
    out = Path(out) if out is not None else folder / "orientation.toml"
    sheet = Path(sheet) if sheet is not None else out.with_suffix(".png")
    for path in (out, sheet):
        if path.exists() and not overwrite:
            raise FileExistsError(f"{path} exists; pass --overwrite to replace it")
    spec = RenderSpec(category=category, source=SourceSpec(type="auto", path=str(folder),
                                                           orientation="none", count=10_000_000))
    refs, description = sources.list_and_describe(spec)
    if announce is not None:
        announce(f"{description}; matching against {EXEMPLARS} procedural {category} models")
    exemplars = exemplar_grids(category)
    renderer = Renderer(128, 2, backend)
    entries, tiles, doubtful, failed = [], [], [], []
    try:
        for ref in tqdm(refs, desc="orient", unit="model", disable=not progress,
                        dynamic_ncols=True, file=sys.stderr):
            try:
                mesh, _ = meshes.load(ref, spec)
            except meshes.MeshError as e:
                failed.append((ref.model_id, e.reason))
                continue
            p = propose(mesh, exemplars, category)
            # Directions in the file's coordinates (the loader applied its default rotation).
            R = p.rotation @ meshes.model_rotation(ref)[0]
            entries.append(entry_lines(ref.model_id, up=R[1], front=-R[2], note=p.note()))
            if p.doubtful:
                doubtful.append(ref.model_id)
            turned = mesh.copy()
            T = np.eye(4)
            T[:3, :3] = p.rotation
            turned.apply_transform(T)
            tiles.append(sheet_tile(renderer, turned, ref.model_id + (" ?" if p.doubtful else ""),
                                    p.doubtful))
    finally:
        renderer.close()
    if not entries:
        raise sources.SourceError(f"no mesh of {folder} could be loaded: " + "; ".join(
            f"{mid}: {why}" for mid, why in failed[:3]))
    header = [f"Orientation proposals by s3d-data orient (s3d {package_versions(['s3d'])['s3d']}) "
              f"for {folder} as {category} models.",
              "Check every entry against the contact sheet "
              f"{sheet.name}: left, the front view (az 180);",
              "right, the side view from +x (the front to the right).  Entries whose note says",
              "'check it' have small margins.  Fix an entry by editing up/front (file directions),",
              "or leave a model out with skip = \"reason\"."]
    header += [f"not proposed: {mid}: {why}" for mid, why in failed]
    atomic_write_bytes(sheet, png_bytes(grid_sheet(tiles)))
    atomic_write_text(out, orientation_text(entries, header))
    return OrientSummary(out, sheet, len(entries), doubtful, failed)
