"""Mesh repair: what each step changes, its record, visuals kept, determinism,
and solid voxels for meshes that stay open after repair."""

import numpy as np
import pytest
import trimesh
from PIL import Image

from s3d_data.frame import normalize
from s3d_data.repair import orient_faces, repair
from s3d_data.voxelize import voxelize, winding_numbers


def soup(mesh):
    """Every face with its own three vertices (as STL files store them)."""
    v = mesh.vertices[mesh.faces].reshape(-1, 3)
    return trimesh.Trimesh(v, np.arange(len(v)).reshape(-1, 3), process=False)


def box():
    return trimesh.creation.box()


def consistent_and_outward(mesh):
    m = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    return m.is_winding_consistent and m.volume > 0


def test_merges_duplicate_and_close_vertices():
    s = soup(box())
    rng = np.random.default_rng(0)
    noisy = s.copy()
    noisy.vertices = s.vertices + rng.uniform(-1e-9, 1e-9, s.vertices.shape)
    out, rec = repair(noisy, merge_tolerance=1e-6)
    assert rec["path"] == "pymeshlab"
    assert len(out.vertices) == 8 and rec["merged_vertices"] == 36 - 8
    assert rec["watertight"] and rec["parts"] == 1 and rec["closed_parts"] == 1
    assert rec["vertices_in"] == 36 and rec["vertices_out"] == 8 and rec["faces_out"] == 12
    # Tolerance 0: only exact duplicates merge, the noisy ones stay apart.
    out0, rec0 = repair(noisy, merge_tolerance=0.0)
    assert len(out0.vertices) > 8 and not rec0["watertight"]
    exact, rec_exact = repair(s, merge_tolerance=0.0)
    assert len(exact.vertices) == 8 and rec_exact["merged_vertices"] == 28


def test_drops_duplicate_zero_area_and_unreferenced():
    b = box()
    v = np.vstack([b.vertices, 7.0 + np.arange(15.0).reshape(5, 3)])  # 5 unreferenced
    extra = [b.faces[0], b.faces[0][::-1], b.faces[3][[1, 2, 0]],  # duplicates, any order
             [0, 0, 1], [2, 5, 5]]                                # repeated vertex
    m = trimesh.Trimesh(v, np.vstack([b.faces, extra]), process=False)
    # A collinear (zero-area) face on three new vertices along an edge.
    e0, e1 = b.vertices[0], b.vertices[1]
    line = np.array([e0, (e0 + e1) / 2, e1])
    m = trimesh.Trimesh(np.vstack([m.vertices, line]),
                        np.vstack([m.faces, [[len(v), len(v) + 1, len(v) + 2]]]), process=False)
    out, rec = repair(m, merge_tolerance=1e-6)
    assert rec["duplicate_faces"] == 3
    assert rec["zero_area_faces"] == 3
    assert len(out.faces) == 12 and len(out.vertices) == 8
    # The 5 stray vertices and the midpoint of the collinear face; its ends
    # duplicate box corners and merge.
    assert rec["unreferenced_vertices"] == 6 and rec["merged_vertices"] == 2
    assert consistent_and_outward(out)


def test_orientation_made_coherent_and_outward():
    b = box()
    flip = np.zeros(12, bool)
    flip[[1, 4, 7, 10]] = True
    faces = b.faces.copy()
    faces[flip] = faces[flip][:, ::-1]
    out, rec = repair(trimesh.Trimesh(b.vertices, faces, process=False))
    assert consistent_and_outward(out)
    assert rec["flipped_faces"] == 4 and rec["inverted_parts"] == 0
    # A closed part wound inside-out turns outward whole.
    inside_out = trimesh.Trimesh(b.vertices, b.faces[:, ::-1], process=False)
    out, rec = repair(inside_out)
    assert consistent_and_outward(out) and rec["inverted_parts"] == 1
    assert rec["flipped_faces"] == 12
    # Two parts: each on its own.
    two = trimesh.util.concatenate([inside_out, b.copy().apply_translation([3, 0, 0])])
    out, rec = repair(two)
    assert rec["parts"] == 2 and rec["inverted_parts"] == 1 and rec["flipped_faces"] == 12


def test_open_part_keeps_its_majority_winding():
    """A mug's separate inner wall faces inward; making it 'outward' would
    fill the cavity.  An open part keeps the winding most of its faces have."""
    outer = trimesh.creation.cylinder(radius=0.5, height=1.0, sections=32)
    inner = trimesh.creation.cylinder(radius=0.4, height=0.9, sections=32)
    inner.apply_translation([0, 0, 0.06])
    # The inner wall: the inner cylinder without its top cap, facing inward.
    top = inner.face_normals[:, 2] > 0.9
    inner_wall = trimesh.Trimesh(inner.vertices, inner.faces[~top][:, ::-1], process=False)
    # One stray face wound the other way.
    faces = inner_wall.faces.copy()
    faces[0] = faces[0][::-1]
    inner_wall = trimesh.Trimesh(inner_wall.vertices, faces, process=False)
    # The outer shell: no top cap either (the rim is left out: an open mug).
    outer_top = outer.face_normals[:, 2] > 0.9
    outer_wall = trimesh.Trimesh(outer.vertices, outer.faces[~outer_top], process=False)
    mug = trimesh.util.concatenate([outer_wall, inner_wall])
    out, rec = repair(mug)
    assert rec["parts"] == 2 and rec["closed_parts"] == 0 and rec["inverted_parts"] == 0
    assert rec["flipped_faces"] == 1
    # Winding number in the cavity: outside (~0), in the wall: inside (~1).
    w = winding_numbers(out.vertices, out.faces, [[0, 0, 0.2], [0.45, 0, 0]])
    assert abs(w[0]) < 0.5 and w[1] > 0.5


def test_non_orientable_part_left_alone():
    n = 24
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = []
    for s in (-0.2, 0.2):
        ring.append(np.stack([(1 + s * np.cos(t / 2)) * np.cos(t),
                              (1 + s * np.cos(t / 2)) * np.sin(t), s * np.sin(t / 2)], 1))
    v = np.vstack(ring)
    faces = []
    for i in range(n):
        j = (i + 1) % n
        a, b = i, n + i
        c, d = (j, n + j) if j else (n + j, j)  # the half twist
        faces += [[a, c, b], [b, c, d]]
    strip = trimesh.Trimesh(v, faces, process=False)
    out, info = orient_faces(strip.vertices, strip.faces)
    assert info["non_orientable_parts"] == 1
    assert (out == strip.faces).all() and info["flipped_faces"] == 0


def test_textured_mesh_keeps_uvs_and_texture():
    b = box()
    # A textured box with UV seams: one vertex per face corner.
    s = soup(b)
    uv = np.tile([[0, 0], [1, 0], [1, 1]], (12, 1)).astype(float) * 0.5
    uv[18:] += 0.5  # half of the faces use another part of the texture
    img = Image.fromarray((np.arange(48).reshape(4, 4, 3) * 5).astype(np.uint8))
    mat = trimesh.visual.material.SimpleMaterial(image=img)
    tex = trimesh.Trimesh(s.vertices, s.faces, process=False,
                          visual=trimesh.visual.TextureVisuals(uv=uv, material=mat))
    corner_uv = uv[tex.faces]
    out, rec = repair(tex)
    assert rec["path"].startswith("numpy")
    assert out.visual.kind == "texture"
    assert (np.asarray(out.visual.material.image) == np.asarray(img)).all()
    # Each kept face has the UVs it had; vertices merged only where UVs agree.
    kept_uv = out.visual.uv[out.faces]
    assert len(out.faces) == 12
    assert sorted(map(tuple, np.round(kept_uv.reshape(-1, 6), 6))) == sorted(
        map(tuple, np.round(corner_uv.reshape(-1, 6), 6))) or rec["flipped_faces"] > 0
    assert 8 < len(out.vertices) < 36
    key = np.hstack([out.vertices, out.visual.uv])
    assert len(np.unique(key, axis=0)) == len(out.vertices)


def test_colours_kept_through_pymeshlab():
    b = box()
    fc = np.tile([10, 20, 30, 255], (12, 1)).astype(np.uint8)
    fc[5] = [200, 0, 0, 255]
    faces = np.vstack([b.faces, b.faces[7]])  # a duplicate face
    fcol = np.vstack([fc, fc[7]])
    m = trimesh.Trimesh(b.vertices, faces, face_colors=fcol, process=False)
    out, rec = repair(m)
    assert rec["path"] == "pymeshlab" and rec["duplicate_faces"] == 1
    assert out.visual.kind == "face"
    assert (out.visual.face_colors == fc).all()
    vc = np.tile([0, 100, 200, 255], (8, 1)).astype(np.uint8)
    vc[3] = [255, 255, 0, 255]
    m = trimesh.Trimesh(b.vertices, b.faces, vertex_colors=vc, process=False)
    out, _ = repair(m)
    assert out.visual.kind == "vertex" and (out.visual.vertex_colors == vc).all()


def test_repair_is_deterministic():
    rng = np.random.default_rng(3)
    m = soup(trimesh.creation.icosphere(2))
    m.vertices += rng.normal(0, 1e-8, m.vertices.shape)
    f = m.faces.copy()
    flip = rng.random(len(f)) < 0.3
    f[flip] = f[flip][:, ::-1]
    m = trimesh.Trimesh(m.vertices, f, process=False)
    a, ra = repair(m, 1e-6)
    b, rb = repair(m.copy(), 1e-6)
    assert ra == rb
    assert (a.faces == b.faces).all() and (a.vertices == b.vertices).all()
    assert consistent_and_outward(a) and ra["watertight"]


@pytest.mark.parametrize("gap", [1e-3, 5e-3])
def test_voxels_stay_solid_when_repair_leaves_gaps(gap):
    """Faces pulled apart by small gaps (wider than the merge tolerance) stay
    non-watertight after repair; the voxels must still be solid."""
    sphere = trimesh.creation.icosphere(3)
    s = soup(sphere)
    centres = s.triangles_center
    v = s.vertices.reshape(-1, 3, 3)
    v = centres[:, None] + (v - centres[:, None]) * (1 - gap * 20)
    opened = trimesh.Trimesh(v.reshape(-1, 3), s.faces, process=False)
    fixed, rec = repair(opened, 1e-6)
    assert not rec["watertight"] and rec["boundary_edges"] > 0
    norm, _, _ = normalize(fixed)
    vox = voxelize(norm.vertices, norm.faces, 32, 1)
    ref, _, _ = normalize(sphere)
    want = voxelize(ref.vertices, ref.faces, 32, 1)
    assert vox[16, 16, 16] and vox[8:24, 8:24, 8:24].mean() > 0.95
    assert abs(int(vox.sum()) - int(want.sum())) < 0.05 * want.sum()
