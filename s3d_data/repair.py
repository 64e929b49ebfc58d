"""Mesh clean-up of real meshes before voxelising and rendering.

:func:`repair` runs, in this order:

1. merge vertices: exact duplicates, then vertices closer than
   ``merge_tolerance`` times the bounding-box diagonal;
2. drop duplicate faces (the same three vertices in any order);
3. drop zero-area faces (including faces left with a repeated vertex);
4. drop unreferenced vertices;
5. orient faces coherently (neighbours across a manifold edge traverse it in
   opposite directions; each connected part keeps the winding most of its
   faces had), then flip each closed part whose signed volume is negative,
   so closed parts face outward (open parts keep their majority winding).

Steps 1-4 run in pymeshlab for meshes with vertex or face colours (or none);
for textured meshes they run in numpy (vertices merge only where their UV
coordinates agree too, so seams and textures survive), because pymeshlab's
mesh exchange would drop the texture.  Step 5 is ours (numpy/scipy) for both.
The record says which path ran (``path``) and how many elements each step
changed.  Everything is deterministic: the same mesh gives the same result.
"""

from __future__ import annotations

import numpy as np
import trimesh
from scipy import sparse
from scipy.sparse import csgraph
from scipy.spatial import cKDTree

# A face is "zero-area" below this fraction of the squared bounding-box diagonal.
ZERO_AREA = 1e-14


def repair(mesh: trimesh.Trimesh, merge_tolerance: float = 1e-6):
    """Cleaned copy of ``mesh`` and a JSON-able record of what changed.

    merge_tolerance: vertices closer than this fraction of the bounding-box
    diagonal merge (0: only exact duplicates).
    Returns (mesh, record); record keys: path, vertices_in/out, faces_in/out,
    merged_vertices, duplicate_faces, zero_area_faces, unreferenced_vertices,
    flipped_faces, inverted_parts, parts, non_orientable_parts, boundary_edges,
    non_manifold_edges, watertight.
    """
    textured = _is_textured(mesh)
    record = {"path": "numpy (textured: keeps UVs)" if textured else "pymeshlab",
              "vertices_in": int(len(mesh.vertices)), "faces_in": int(len(mesh.faces))}
    if textured:
        out = _clean_numpy(mesh, merge_tolerance, record)
    else:
        out = _clean_pymeshlab(mesh, merge_tolerance, record)
    if len(out.faces):
        faces, orient = orient_faces(out.vertices, out.faces)
        record.update(orient)
        out = _with_faces(out, faces)
    record["vertices_out"] = int(len(out.vertices))
    record["faces_out"] = int(len(out.faces))
    return out, record


def _is_textured(mesh) -> bool:
    v = mesh.visual
    return (getattr(v, "kind", None) == "texture" and getattr(v, "uv", None) is not None
            and len(v.uv) == len(mesh.vertices))


def _diag(vertices) -> float:
    if not len(vertices):
        return 0.0
    return float(np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0)))


def _with_faces(mesh, faces):
    """``mesh`` with new faces of the same vertices (visuals kept)."""
    v = mesh.visual
    if getattr(v, "kind", None) == "face":
        return trimesh.Trimesh(mesh.vertices, faces, face_colors=v.face_colors, process=False)
    out = mesh.copy()
    out.faces = faces
    return out


# ---------------------------------------------------------------- pymeshlab path

def _clean_pymeshlab(mesh, tol, record):
    # Here, not at the top: pymeshlab takes a second to load, and procedural
    # datasets (never repaired) do not need it.
    import pymeshlab as ml
    kind = getattr(mesh.visual, "kind", None)
    kw = {}
    if kind == "vertex":
        kw["v_color_matrix"] = np.asarray(mesh.visual.vertex_colors, np.float64) / 255.0
    elif kind == "face":
        kw["f_color_matrix"] = np.asarray(mesh.visual.face_colors, np.float64) / 255.0
    m = ml.Mesh(vertex_matrix=np.asarray(mesh.vertices, np.float64),
                face_matrix=np.asarray(mesh.faces, np.int32), **kw)
    ms = ml.MeshSet()
    ms.add_mesh(m)

    def counts():
        c = ms.current_mesh()
        return c.vertex_number(), c.face_number()

    v0, f0 = counts()
    ms.meshing_remove_duplicate_vertices()
    diag = _diag(mesh.vertices)
    if tol > 0 and diag > 0:
        # An absolute distance: PercentageValue loses precision at 1e-4 %.
        absolute = getattr(ml, "PureValue", None) or ml.AbsoluteValue
        ms.meshing_merge_close_vertices(threshold=absolute(tol * diag))
    v1, f1 = counts()
    ms.meshing_remove_duplicate_faces()
    v2, f2 = counts()
    ms.meshing_remove_null_faces()
    v3, f3 = counts()
    ms.meshing_remove_unreferenced_vertices()
    v4, f4 = counts()
    record.update(merged_vertices=v0 - v1, duplicate_faces=f1 - f2,
                  zero_area_faces=(f0 - f1) + (f2 - f3), unreferenced_vertices=v3 - v4)
    c = ms.current_mesh()
    verts = np.array(c.vertex_matrix(), dtype=np.float64)
    faces = np.array(c.face_matrix(), dtype=np.int64).reshape(-1, 3)
    if kind == "vertex":
        vc = np.round(np.clip(c.vertex_color_matrix(), 0, 1) * 255).astype(np.uint8)
        return trimesh.Trimesh(verts, faces, vertex_colors=vc, process=False)
    if kind == "face":
        fc = np.round(np.clip(c.face_color_matrix(), 0, 1) * 255).astype(np.uint8)
        return trimesh.Trimesh(verts, faces, face_colors=fc, process=False)
    return trimesh.Trimesh(verts, faces, process=False)


# ---------------------------------------------------------------- numpy path

def _merge_map(vertices, uv, tol_abs):
    """(V,) index of the vertex each vertex merges into (the lowest index of
    its group): equal position (within ``tol_abs``) and equal UV."""
    n = len(vertices)
    key = np.hstack([vertices, uv]) if uv is not None else vertices
    # Exact duplicates first.
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    rep = first[inverse.ravel()]
    if tol_abs > 0 and n > 1:
        uniq = np.unique(rep)
        tree = cKDTree(vertices[uniq])
        pairs = tree.query_pairs(tol_abs, output_type="ndarray")
        if len(pairs):
            a, b = uniq[pairs[:, 0]], uniq[pairs[:, 1]]
            if uv is not None:
                same = np.all(uv[a] == uv[b], axis=1)
                a, b = a[same], b[same]
            if len(a):
                g = sparse.coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n))
                _, labels = csgraph.connected_components(g, directed=False)
                # Lowest index per label among the representatives.
                low = np.full(labels.max() + 1, n, dtype=np.int64)
                np.minimum.at(low, labels[uniq], uniq)
                rep = low[labels[rep]]
    return rep


def _clean_numpy(mesh, tol, record):
    verts = np.asarray(mesh.vertices, np.float64)
    faces = np.asarray(mesh.faces, np.int64)
    uv = np.asarray(mesh.visual.uv, np.float64)
    diag = _diag(verts)
    rep = _merge_map(verts, uv, tol * diag)
    record["merged_vertices"] = int(len(verts) - len(np.unique(rep)))
    faces = rep[faces]
    # Duplicate faces: same vertex set, any order; keep the first.
    _, first = np.unique(np.sort(faces, axis=1), axis=0, return_index=True)
    keep = np.zeros(len(faces), bool)
    keep[first] = True
    record["duplicate_faces"] = int((~keep).sum())
    faces = faces[keep]
    # Zero-area faces.
    tri = verts[faces]
    area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    degenerate = ((faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2])
                  | (faces[:, 0] == faces[:, 2]) | (area2 <= 2 * ZERO_AREA * diag * diag))
    record["zero_area_faces"] = int(degenerate.sum())
    faces = faces[~degenerate]
    # Unreferenced vertices (merged-away ones count as merged, not here).
    used = np.zeros(len(verts), bool)
    used[faces.ravel()] = True
    alive = np.zeros(len(verts), bool)
    alive[np.unique(rep)] = True
    record["unreferenced_vertices"] = int((alive & ~used).sum())
    new_index = np.cumsum(used) - 1
    out = trimesh.Trimesh(verts[used], new_index[faces], process=False,
                          visual=trimesh.visual.TextureVisuals(uv=uv[used],
                                                               material=mesh.visual.material))
    return out


# ---------------------------------------------------------------- orientation

def orient_faces(vertices, faces):
    """Faces re-wound coherently and outward, and a record of the changes.

    Neighbouring faces (across an edge shared by exactly two faces, vertices
    compared by position so texture seams do not cut parts apart) are made to
    traverse the edge in opposite directions, each connected part keeping the
    winding most of its faces had; then a closed part (no boundary or
    non-manifold edge) whose signed volume is negative is flipped whole.
    Open parts are not turned "outward": their outside is unknown, and a
    separate inner wall (a mug's) rightly faces inward.  Non-orientable
    parts (a Moebius strip) keep their faces as they were.
    Returns (faces (F, 3), {flipped_faces, inverted_parts, parts,
    closed_parts, non_orientable_parts, boundary_edges, non_manifold_edges,
    watertight}).
    """
    vertices = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64)
    edges = _edge_groups(vertices, faces)
    labels, n_parts, flip, bad_parts = _coherent_flips(edges, len(faces))
    out = faces.copy()
    out[flip] = out[flip][:, [0, 2, 1]]
    # Closed parts (every edge shared by exactly two of its faces) face
    # outward: positive signed volume.  Open parts keep their majority
    # winding: their "outside" is unknown (a mug's separate inner wall faces
    # inwards, correctly).
    closed, inverted = _inverted_parts(vertices, out, edges, labels, n_parts, bad_parts)
    inv_faces = inverted[labels]
    out[inv_faces] = out[inv_faces][:, [0, 2, 1]]
    changed = flip ^ inv_faces
    sizes = edges["sizes"]
    boundary = int((sizes == 1).sum())
    non_manifold = int((sizes > 2).sum())
    return out, {
        "flipped_faces": int(changed.sum()),
        "inverted_parts": int(inverted.sum()),
        "parts": int(n_parts),
        "closed_parts": int(closed.sum()),
        "non_orientable_parts": int(len(bad_parts)),
        "boundary_edges": boundary,
        "non_manifold_edges": non_manifold,
        "watertight": bool(boundary == 0 and non_manifold == 0),
    }


def _edge_groups(vertices, faces):
    """The faces' directed edges grouped by undirected edge, vertices
    compared by position: dict of ``face_of`` (3F,) the face of each edge,
    ``forward`` (3F,) whether it runs from the lower vertex, ``order`` the
    edges sorted by (edge, face), ``start`` (3F,) the first of each group in
    that order, ``group`` (3F,) its group and ``sizes`` the faces per group."""
    _, topo = np.unique(vertices, axis=0, return_inverse=True)
    tf = topo.ravel()[faces]
    a = tf.reshape(-1)
    b = tf[:, [1, 2, 0]].reshape(-1)
    face_of = np.repeat(np.arange(len(faces)), 3)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    order = np.lexsort((face_of, hi, lo))
    lo_s, hi_s = lo[order], hi[order]
    start = np.ones(len(order), bool)
    start[1:] = (lo_s[1:] != lo_s[:-1]) | (hi_s[1:] != hi_s[:-1])
    group = np.cumsum(start) - 1
    return {"face_of": face_of, "forward": a < b, "order": order, "start": start,
            "group": group, "sizes": np.bincount(group)}


def _coherent_flips(edges, nf):
    """(part label per face, number of parts, faces to flip so that every
    part's faces agree with the majority winding of that part, labels of
    the non-orientable parts, which are left as they are)."""
    face_of, forward, order = edges["face_of"], edges["forward"], edges["order"]
    pair = edges["sizes"][edges["group"]] == 2
    # Indices (into order) of the first and second edge of each manifold pair.
    first = np.flatnonzero(pair & edges["start"])
    second = first + 1
    f1, f2 = face_of[order[first]], face_of[order[second]]
    # Same direction on both faces: one of them must flip.
    w = (forward[order[first]] == forward[order[second]]).astype(np.int64)
    valid = f1 != f2
    f1, f2, w = f1[valid], f2[valid], w[valid]
    n_parts, labels = csgraph.connected_components(
        sparse.coo_matrix((np.ones(len(f1)), (f1, f2)), shape=(nf, nf)), directed=False)
    # Parity by a doubled graph: node f + p * nf; an edge joins (f1, p) with (f2, p ^ w).
    rows = np.concatenate([f1, f1 + nf])
    cols = np.concatenate([f2 + w * nf, f2 + (1 - w) * nf])
    _, lab2 = csgraph.connected_components(
        sparse.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(2 * nf, 2 * nf)),
        directed=False)
    root = np.full(n_parts, nf, dtype=np.int64)
    np.minimum.at(root, labels, np.arange(nf))
    root_of = root[labels]
    non_orientable = lab2[:nf] == lab2[nf:]
    flip = lab2[:nf] != lab2[root_of]
    bad_parts = np.unique(labels[non_orientable])
    flip[np.isin(labels, bad_parts)] = False
    # Per part, keep the winding most of its faces already have.
    part_size = np.bincount(labels, minlength=n_parts)
    flipped = np.bincount(labels, weights=flip, minlength=n_parts)
    swap = flipped * 2 > part_size
    flip ^= swap[labels]
    return labels, n_parts, flip, bad_parts


def _inverted_parts(vertices, faces, edges, labels, n_parts, bad_parts):
    """(closed (n_parts,) bool, inverted (n_parts,) bool): the parts without
    boundary or non-manifold edges, and those of them whose signed volume
    is negative."""
    open_edge = np.flatnonzero(edges["sizes"] != 2)
    touching = edges["face_of"][edges["order"][np.isin(edges["group"], open_edge)]]
    closed = np.ones(n_parts, bool)
    closed[np.unique(labels[touching])] = False
    closed[bad_parts] = False
    tri = vertices[faces]
    part_size = np.bincount(labels, minlength=n_parts)
    cent = np.zeros((n_parts, 3))
    np.add.at(cent, labels, tri.mean(axis=1))
    cent /= part_size[:, None]
    rel = tri - cent[labels][:, None, :]
    vol = np.einsum("ij,ij->i", rel[:, 0], np.cross(rel[:, 1], rel[:, 2])) / 6.0
    part_vol = np.bincount(labels, weights=vol, minlength=n_parts)
    return closed, closed & (part_vol < 0)
