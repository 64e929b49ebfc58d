"""Mesh sources: detection, model ids, frames, loading of good and bad files,
and the command line on trees the tests write (ShapeNet v1/v2, mixed folder)."""

import dataclasses
import io
import json
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from s3d_data import binvox, meshes, shards, sources
from s3d_data.frame import normalize
from s3d_data.meshes import MeshError
from s3d_data.specs import RenderSpec, RepairSpec, SourceSpec
from s3d_data.voxelize import voxelize

ROOT = Path(__file__).resolve().parents[2]
HASHES = ["1a2b3c4d5e6f708192a3b4c5d6e7f801", "9f8e7d6c5b4a39281706f5e4d3c2b1a0",
          "c0ffee00c0ffee00c0ffee00c0ffee00"]


# ---------------------------------------------------------------- writers

def box(lo, hi):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    m = trimesh.creation.box(extents=hi - lo)
    m.apply_translation((lo + hi) / 2)
    return m


ARROW = [([-0.1, 0.0, -0.1], [0.1, 1.0, 0.1]),     # post
         ([-0.05, 0.8, -0.6], [0.05, 0.9, -0.1]),  # nose, front
         ([0.1, 0.0, -0.05], [0.4, 0.1, 0.05])]    # foot, +x


def arrow_v2():
    """An asymmetric model in ShapeNet v2 coordinates (up +y, front -z): a
    post, a nose pointing to the front (-z) near the top, a foot to +x."""
    return trimesh.util.concatenate([box(lo, hi) for lo, hi in ARROW])


def to_v1(mesh):
    """The same model in ShapeNet v1 coordinates (up +y, front +x)."""
    out = mesh.copy()
    T = np.eye(4)
    T[:3, :3] = meshes.FRAMES["shapenet-v1"][0].T
    out.apply_transform(T)
    return out


def obj_text(mesh, uv=None, mtllib=None, usemtl=None, header=False):
    lines = []
    if header:
        lines += [f"# Vertices: {len(mesh.vertices)}", f"# Faces: {len(mesh.faces)}"]
    if mtllib:
        lines.append(f"mtllib {mtllib}")
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in mesh.vertices]
    if uv is not None:
        lines += [f"vt {u:.6f} {v:.6f}" for u, v in uv]
    if usemtl:
        lines.append(f"usemtl {usemtl}")
    if uv is not None:
        lines += ["f " + " ".join(f"{i + 1}/{i + 1}" for i in f) for f in mesh.faces]
    else:
        lines += ["f " + " ".join(str(i + 1) for i in f) for f in mesh.faces]
    return "\n".join(lines) + "\n"


def png_bytes(rgb, size=8):
    img = np.zeros((size, size, 3), np.uint8)
    img[: size // 2] = rgb
    img[size // 2:] = [255 - c for c in rgb]
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return buf.getvalue()


def write_textured_obj(folder: Path, name: str, mesh, texture="tex.png", write_texture=True,
                       texture_dir=None):
    """obj + mtl (+ texture in texture_dir, default the obj's folder)."""
    folder.mkdir(parents=True, exist_ok=True)
    xz = mesh.vertices[:, [0, 2]]
    uv = (xz - xz.min(axis=0)) / np.ptp(xz, axis=0)
    (folder / f"{name}.obj").write_text(obj_text(mesh, uv, mtllib=f"{name}.mtl", usemtl="skin"))
    (folder / f"{name}.mtl").write_text(f"newmtl skin\nKd 0.9 0.5 0.2\nmap_Kd {texture}\n")
    if write_texture:
        tdir = texture_dir or folder
        target = (folder / texture) if texture_dir is None else tdir / Path(texture).name
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(png_bytes((200, 30, 40)))


def shapenet_tree(root: Path, version: str, models=None):
    """A fake ShapeNetCore tree: mugs (arrows) and one airplane."""
    models = models or {HASHES[0]: arrow_v2(), HASHES[1]: box([0, 0, 0], [1, 0.5, 0.3])}
    for i, (h, mesh) in enumerate(models.items()):
        m = mesh if version == "v2" else to_v1(mesh)
        if version == "v2":
            d = root / "03797390" / h / "models"
            write_textured_obj(d, "model_normalized", m, texture="../images/texture0.png",
                               texture_dir=root / "03797390" / h / "images")
        else:
            d = root / "03797390" / h
            d.mkdir(parents=True, exist_ok=True)
            (d / "model.obj").write_text(obj_text(m))
    plane = root / "02691156" / HASHES[2] / ("models" if version == "v2" else "")
    plane.mkdir(parents=True, exist_ok=True)
    name = "model_normalized.obj" if version == "v2" else "model.obj"
    (plane / name).write_text(obj_text(box([0, 0, 0], [1, 0.2, 1])))
    return root


def spec_for(path, category="mug", type="auto", count=1000, **kw):
    return RenderSpec(category=category, source=SourceSpec(type=type, path=str(path), count=count),
                      **kw)


GOOD = {  # model id -> file, in the mixed folder
    "a-textured": "a/textured.obj", "b-model": "b/model.obj", "c-model": "c/model.obj",
    "sphere": "sphere.ply", "cylinder": "cylinder.stl", "torus": "torus.off",
    "capsule": "capsule.glb", "missing_texture": "missing.texture.obj",
}
BAD = {  # model id -> (file, words in the reason)
    "empty": ("empty.obj", "empty file"),
    "truncated": ("truncated.obj", "truncated"),
    "nan": ("nan.obj", "nan"),
    "flat": ("flat.obj", "flat"),
    "corrupt": ("corrupt.ply", "not a ply"),
    "notmesh": ("notmesh.stl", "not an stl"),
}


def mixed_folder(root: Path):
    """Good models of every format, and broken files of every kind."""
    root.mkdir(parents=True, exist_ok=True)
    write_textured_obj(root / "a", "textured", box([0, 0, 0], [1, 0.6, 0.4]))
    (root / "b").mkdir()
    (root / "b" / "model.obj").write_text(obj_text(trimesh.creation.icosphere(2)))
    (root / "c").mkdir()
    (root / "c" / "model.obj").write_text(obj_text(arrow_v2()))
    sphere = trimesh.creation.uv_sphere(count=[16, 16])
    sphere.visual.vertex_colors = np.tile([40, 160, 220, 255], (len(sphere.vertices), 1))
    (root / "sphere.ply").write_bytes(sphere.export(file_type="ply"))
    (root / "cylinder.stl").write_bytes(trimesh.creation.cylinder(0.3, 1.0).export(file_type="stl"))
    (root / "torus.off").write_text(trimesh.creation.annulus(0.2, 0.5, 0.3).export(file_type="off"))
    cap = trimesh.creation.capsule(0.6, 0.2)
    cap.visual.face_colors = np.tile([250, 200, 0, 255], (len(cap.faces), 1))
    (root / "capsule.glb").write_bytes(cap.export(file_type="glb"))
    write_textured_obj(root, "missing.texture", box([0, 0, 0], [0.5, 1, 0.5]),
                       texture="gone.png", write_texture=False)
    # Broken files.
    (root / "empty.obj").write_bytes(b"")
    full = obj_text(trimesh.creation.icosphere(1))
    (root / "truncated.obj").write_text(full[: int(len(full) * 0.7)].rstrip("\n")[:-2])
    nan = trimesh.creation.icosphere(1)
    nan.vertices[:10] = np.nan
    (root / "nan.obj").write_text(obj_text(nan))
    flat = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], [[0, 1, 2], [0, 2, 3]])
    (root / "flat.obj").write_text(obj_text(flat))
    (root / "corrupt.ply").write_bytes(b"\x13\x37" + bytes(range(256)) * 4)
    (root / "notmesh.stl").write_bytes(png_bytes((1, 2, 3)))
    (root / "README.txt").write_text("not a mesh, not listed")
    return root


def load_ok(ref, spec):
    mesh, info = meshes.load(ref, spec)
    return normalize(mesh)[0], info


# ---------------------------------------------------------------- taxonomy

def test_taxonomy_has_the_55_shapenetcore_synsets():
    tax = sources.taxonomy()
    assert len(tax) == 55 and len(set(tax.values())) == 55
    for name, syn in [("chair", "03001627"), ("airplane", "02691156"), ("mug", "03797390"),
                      ("table", "04379243"), ("car", "02958343"), ("bottle", "02876657")]:
        assert tax[name] == syn and sources.synset_of(name) == syn
        assert sources.category_of(syn) == name
    assert sources.synset_of("03797390") == "03797390"
    assert sources.synset_of("motorcycle") == sources.synset_of("motorbike") == "03790512"
    assert sources.synset_of("unicorn") is None


# ---------------------------------------------------------------- detection, ids

@pytest.mark.parametrize("version", ["v1", "v2"])
def test_shapenet_root_detected_and_ids_are_hashes(tmp_path, version):
    root = shapenet_tree(tmp_path / "sn", version)
    spec = spec_for(root)
    refs = sources.list_models(spec)
    assert [r.model_id for r in refs] == sorted(HASHES[:2])
    assert {r.source for r in refs} == {f"shapenet-{version}"}
    f = "models/model_normalized.obj" if version == "v2" else "model.obj"
    assert refs[0].path == f"03797390/{refs[0].model_id}/{f}"
    line = sources.describe(spec)
    assert line.startswith(f"ShapeNetCore {version} root") and "03797390 (mug): 2 models" in line
    # The airplane synset for an airplane spec; explicit type works too.
    planes = sources.list_models(spec_for(root, "airplane", type=f"shapenet-{version}"))
    assert [r.model_id for r in planes] == [HASHES[2]]
    # The other version's type is refused.
    other = "v1" if version == "v2" else "v2"
    with pytest.raises(sources.SourceError, match=f"not a ShapeNetCore {other}"):
        sources.list_models(spec_for(root, type=f"shapenet-{other}"))
    # A category the root lacks, and one ShapeNet does not know.
    with pytest.raises(sources.SourceError, match="no synset folder 04379243.*holds: 02691156"):
        sources.list_models(spec_for(root, "table"))
    with pytest.raises(sources.SourceError, match="no ShapeNetCore synset"):
        sources.list_models(spec_for(root, "unicorn"))


@pytest.mark.parametrize("version", ["v1", "v2"])
def test_single_synset_folder(tmp_path, version):
    root = shapenet_tree(tmp_path / "sn", version)
    spec = spec_for(root / "03797390")
    refs = sources.list_models(spec)
    assert [r.model_id for r in refs] == sorted(HASHES[:2])
    assert refs[0].source == f"shapenet-{version}" and not refs[0].path.startswith("03797390")
    assert sources.describe(spec).startswith(f"ShapeNetCore {version} synset folder 03797390 (mug)")
    assert sources.list_models(dataclasses.replace(
        spec, source=dataclasses.replace(spec.source, type="synset"))) == refs
    with pytest.raises(sources.SourceError, match="synset 03797390 \\(mug\\), but the spec's "
                                                  "category is chair"):
        sources.list_models(spec_for(root / "03797390", "chair"))


def test_folder_ids_from_relative_paths(tmp_path):
    root = mixed_folder(tmp_path / "mixed")
    (root / "b-model.obj").write_text((root / "b" / "model.obj").read_text())
    (root / "a" / "textured.ply").write_bytes(trimesh.creation.box().export(file_type="ply"))
    (root / ".hidden").mkdir()
    (root / ".hidden" / "skip.obj").write_text("v 0 0 0\n")
    spec = spec_for(root)
    refs = sources.list_models(spec)
    ids = [r.model_id for r in refs]
    assert ids == sorted(ids) and len(set(ids)) == len(ids)
    assert all("." not in i and "/" not in i for i in ids)
    by_path = {r.path: r.model_id for r in refs}
    # Two model.obj in two folders are two models.
    assert by_path["c/model.obj"] == "c-model" and by_path["sphere.ply"] == "sphere"
    assert by_path["missing.texture.obj"] == "missing_texture"
    # Colliding ids get a hash of the path: b/model.obj vs b-model.obj, textured.obj vs .ply.
    for a, b, base in [("b/model.obj", "b-model.obj", "b-model"),
                       ("a/textured.obj", "a/textured.ply", "a-textured")]:
        assert by_path[a].startswith(base + "-") and by_path[b].startswith(base + "-")
        assert by_path[a] != by_path[b] and len(by_path[a]) == len(base) + 9
    assert not any(p.startswith(".hidden") or p.endswith(".txt") for p in by_path)
    assert {r.source for r in refs} == {"folder"}
    # Stable: the same tree lists the same ids; count takes the first ones.
    assert sources.list_models(spec) == refs
    assert sources.list_models(spec_for(root, count=3)) == refs[:3]
    assert sources.describe(spec_for(root, count=3)).startswith(f"folder of meshes {root} (")
    assert "taking the first 3 by id" in sources.describe(spec_for(root, count=3))


def test_user_folder_of_model_obj_is_not_taken_for_shapenet_v1(tmp_path):
    root = tmp_path / "mine"
    for name in ("red chair", "blue_chair"):
        (root / name).mkdir(parents=True)
        (root / name / "model.obj").write_text(obj_text(box([0, 0, 0], [1, 2, 1])))
    refs = sources.list_models(spec_for(root))
    assert [r.model_id for r in refs] == ["blue_chair-model", "red_chair-model"]
    assert {r.source for r in refs} == {"folder"}


def test_unusable_sources_raise_before_work(tmp_path):
    with pytest.raises(sources.SourceError, match="does not exist"):
        sources.list_models(spec_for(tmp_path / "nothere"))
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "notes.txt").write_text("hello")
    with pytest.raises(sources.SourceError, match="no meshes .* found under"):
        sources.list_models(spec_for(tmp_path / "empty"))
    (tmp_path / "file.obj").write_text("v 0 0 0\n")
    with pytest.raises(sources.SourceError, match="is not a folder"):
        sources.list_models(spec_for(tmp_path / "file.obj"))
    with pytest.raises(sources.SourceError, match="needs a path"):
        sources.list_models(spec_for(""))
    with pytest.raises(sources.SourceError, match="no procedural generator"):
        sources.list_models(RenderSpec(category="bottle"))
    assert sources.describe(RenderSpec(category="mug", source=SourceSpec(count=5))) == \
        "procedural mug generator (seed 0): 5 models"


# ---------------------------------------------------------------- frames

def test_v1_and_v2_models_come_out_in_our_frame(tmp_path):
    """The arrow, written in each version's coordinates, loads the same:
    up +y, nose to the front (-z, ShapeNet v2's front), foot to +x."""
    loaded = {}
    for version in ("v1", "v2"):
        root = shapenet_tree(tmp_path / version, version)
        spec = spec_for(root)
        ref = next(r for r in sources.list_models(spec) if r.model_id == HASHES[0])
        mesh, info = load_ok(ref, spec)
        loaded[version] = mesh
        assert np.allclose(info["frame"]["rotation"], meshes.frame_rotation(f"shapenet-{version}"))
        v = mesh.vertices
        nose = v[v[:, 2] < v[:, 2].min() + 0.05]
        foot = v[v[:, 0] > v[:, 0].max() - 0.05]
        assert nose[:, 1].min() > 0.2, "the nose sits near the top (+y up)"
        top = v[v[:, 1] > v[:, 1].max() - 0.01]
        assert abs(nose[:, 0].mean() - top[:, 0].mean()) < 0.01, "the nose points along -z"
        assert foot[:, 1].max() < -0.3, "the foot is at the bottom, on +x"
        assert foot[:, 0].mean() > top[:, 0].mean() + 0.3
    a = loaded["v1"].vertices
    b = loaded["v2"].vertices
    key = lambda x: x[np.lexsort(np.round(x, 5).T)]  # noqa: E731
    assert np.allclose(key(a), key(b), atol=1e-5)


# ---------------------------------------------------------------- loading

def test_mixed_folder_loads_good_models_and_rejects_bad_ones(tmp_path):
    root = mixed_folder(tmp_path / "mixed")
    spec = spec_for(root)
    refs = {r.model_id: r for r in sources.list_models(spec)}
    assert set(refs) == set(GOOD) | set(BAD)
    for mid, rel in GOOD.items():
        assert refs[mid].path == rel
        mesh, info = load_ok(refs[mid], spec)
        assert len(mesh.faces) > 0 and info["file"] == rel
        assert np.isclose(np.ptp(mesh.vertices, axis=0).max(), 1.0)
        assert info["repair"]["path"] in ("pymeshlab", "numpy (textured: keeps UVs)")
        json.dumps(info)
    for mid, (rel, words) in BAD.items():
        with pytest.raises(MeshError) as e:
            meshes.load(refs[mid], spec)
        assert e.value.file == rel
        assert words in e.value.reason.lower(), (mid, e.value.reason)
        assert "\n" not in e.value.reason and len(e.value.reason) < 200


def test_visuals_kept_or_assigned(tmp_path):
    root = mixed_folder(tmp_path / "mixed")
    spec = spec_for(root)
    refs = {r.model_id: r for r in sources.list_models(spec)}
    tex, info = meshes.load(refs["a-textured"], spec)
    assert tex.visual.kind == "texture" and info["visual"] == "texture"
    assert tex.visual.material.image.size == (8, 8) and "warnings" not in info
    assert info["repair"]["path"] == "numpy (textured: keeps UVs)"
    ply, info = meshes.load(refs["sphere"], spec)
    assert info["visual"] == "vertex colours"
    assert (ply.visual.vertex_colors[:, :3] == [40, 160, 220]).all()
    glb, info = meshes.load(refs["capsule"], spec)  # glTF stores colours per vertex
    assert info["visual"] == "vertex colours"
    assert (glb.visual.vertex_colors[:, :3] == [250, 200, 0]).all()
    # No colour: the model's colour from (seed, id), the same every time.
    stl, info = meshes.load(refs["cylinder"], spec)
    assert info["visual"] == "model colour"
    want = meshes.model_color(spec.seed, "cylinder")
    assert (stl.visual.face_colors == want).all()
    assert (meshes.model_color(spec.seed, "cylinder") == want).all()
    assert not (meshes.model_color(1, "cylinder") == want).all()
    assert not (meshes.model_color(spec.seed, "torus") == want).all()
    # Missing texture: a warning, the material colour (Kd 0.9 0.5 0.2).
    miss, info = meshes.load(refs["missing_texture"], spec)
    assert info["warnings"] == ["texture 'gone.png' of material 'skin' not loaded; "
                                "rendered with the material colour"]
    assert info["visual"] == "face colours"
    assert (miss.visual.face_colors[0, :3] == [230, 128, 51]).all()


def test_multipart_scene_is_merged_with_transforms(tmp_path):
    a = box([0, 0, 0], [1, 1, 1])
    a.visual.face_colors = np.tile([255, 0, 0, 255], (12, 1))
    b = box([0, 0, 0], [1, 1, 1])
    b.visual.face_colors = np.tile([0, 0, 255, 255], (12, 1))
    scene = trimesh.Scene()
    scene.add_geometry(a, node_name="a", geom_name="a")
    shift = np.eye(4)
    shift[:3, 3] = [3, 0, 0]
    scene.add_geometry(b, node_name="b", geom_name="b", transform=shift)
    scene.add_geometry(a, node_name="c", geom_name="a", transform=shift @ shift)  # instance
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "scene.glb").write_bytes(scene.export(file_type="glb"))
    spec = spec_for(tmp_path / "s")
    (ref,) = sources.list_models(spec)
    mesh, info = meshes.load(ref, spec)
    assert info["parts"] == 3 and len(mesh.faces) == 36
    assert np.allclose(mesh.bounds, [[0, 0, 0], [7, 1, 1]])
    colours = {tuple(c[:3]) for c in mesh.visual.face_colors}
    assert colours == {(255, 0, 0), (0, 0, 255)}


def test_paths_never_leave_the_source_tree(tmp_path):
    secret = tmp_path / "secret.png"
    secret.write_bytes(png_bytes((0, 255, 0)))
    root = tmp_path / "tree"
    sub = root / "m"
    sub.mkdir(parents=True)
    mesh = box([0, 0, 0], [1, 1, 1])
    uv = mesh.vertices[:, :2]
    for name, target in [("up", "../../secret.png"), ("absolute", str(secret)),
                         ("windows", "C:\\models\\secret.png")]:
        (sub / f"{name}.obj").write_text(obj_text(mesh, uv, mtllib=f"{name}.mtl", usemtl="m"))
        (sub / f"{name}.mtl").write_text(f"newmtl m\nKd 0.5 0.5 0.5\nmap_Kd {target}\n")
    # An mtllib outside the tree, and a mesh file that is a link to outside.
    (sub / "mtlout.obj").write_text(obj_text(mesh, mtllib="../../outside.mtl"))
    (tmp_path / "outside.mtl").write_text("newmtl m\nKd 1 0 0\n")
    (root / "link.obj").symlink_to(tmp_path / "elsewhere.obj")
    (tmp_path / "elsewhere.obj").write_text(obj_text(mesh))
    spec = spec_for(root)
    refs = {r.model_id: r for r in sources.list_models(spec)}
    for name in ("m-up", "m-absolute", "m-windows"):
        m, info = meshes.load(refs[name], spec)
        assert m.visual.kind != "texture", name
        assert any("outside the source tree" in w or "not found" in w
                   for w in info["warnings"]), info
    m, info = meshes.load(refs["m-mtlout"], spec)
    assert info["visual"] == "model colour"
    assert "material library '../../outside.mtl' points outside the source tree; not read" \
        in info["warnings"]
    with pytest.raises(MeshError, match="outside the source tree"):
        meshes.load(refs["link"], spec)
    # A texture beside the mesh under the name of an outside path is used.
    (sub / "secret.png").write_bytes(png_bytes((0, 0, 255)))
    m, info = meshes.load(refs["m-up"], spec)
    assert m.visual.kind == "texture"
    assert info["warnings"] == ["file '../../secret.png' points outside the source tree; "
                                "read 'm/secret.png' instead"]


def test_check_bytes_names_the_problem():
    good = obj_text(trimesh.creation.icosphere(1), header=True)
    meshes.check_bytes(good.encode(), ".obj")
    cut = good[: good.rfind("\nf ")] + "\n"  # cut at a line end: only the header tells
    with pytest.raises(MeshError, match="truncated: the header announces"):
        meshes.check_bytes(cut.encode(), ".obj")
    with pytest.raises(MeshError, match="face refers to vertex 99"):
        meshes.check_bytes(b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 99\n", ".obj")
    with pytest.raises(MeshError, match="binary data"):
        meshes.check_bytes(png_bytes((1, 2, 3)), ".obj")
    with pytest.raises(MeshError, match="no 'v' or 'f'"):
        meshes.check_bytes(b"hello\nworld\n", ".obj")
    with pytest.raises(MeshError, match="no faces"):
        meshes.check_bytes(b"v 0 0 0\nv 1 0 0\n", ".obj")
    ply = trimesh.creation.box().export(file_type="ply")
    with pytest.raises(MeshError, match="truncated"):
        meshes.check_bytes(ply[: len(ply) - 40], ".ply")
    stl = trimesh.creation.box().export(file_type="stl")
    meshes.check_bytes(stl, ".stl")
    with pytest.raises(MeshError, match="truncated: binary STL"):
        meshes.check_bytes(stl[:-20], ".stl")
    bad = bytearray(stl)
    bad[84 + 12: 84 + 16] = struct.pack("<f", float("nan"))
    with pytest.raises(MeshError, match="NaN"):
        meshes.check_bytes(bytes(bad), ".stl")
    off = trimesh.creation.box().export(file_type="off")
    with pytest.raises(MeshError, match="truncated"):
        meshes.check_bytes(off[: len(off) // 2].encode(), ".off")
    glb = trimesh.creation.box().export(file_type="glb")
    with pytest.raises(MeshError, match="truncated: GLB"):
        meshes.check_bytes(glb[: len(glb) // 2], ".glb")
    with pytest.raises(MeshError, match="not a GLB"):
        meshes.check_bytes(b"x" * 100, ".glb")
    with pytest.raises(MeshError, match="not a glTF"):
        meshes.check_bytes(b"{not json", ".gltf")


def test_degenerate_meshes_rejected(tmp_path):
    line = trimesh.Trimesh([[0, 0, 0], [1, 1, 1], [2, 2, 2], [3, 3, 3]], [[0, 1, 2], [1, 2, 3]],
                           process=False)
    with pytest.raises(MeshError, match="zero area"):
        meshes.check_volume(line)
    tilted = trimesh.Trimesh([[0, 0, 0], [1, 1, 0], [1, 1, 1], [0, 0, 1]], [[0, 1, 2], [0, 2, 3]],
                             process=False)
    with pytest.raises(MeshError, match="flat"):
        meshes.check_volume(tilted)
    meshes.check_volume(box([0, 0, 0], [1, 1, 0.001]))  # thin, not flat


# ---------------------------------------------------------------- binvox

def test_binvox_round_trip_and_agreement(tmp_path):
    """A binvox file in v1 file coordinates, read and brought into our grid,
    agrees with our voxels of the loaded model."""
    root = shapenet_tree(tmp_path / "sn", "v1")
    spec = spec_for(root)
    ref = next(r for r in sources.list_models(spec) if r.model_id == HASHES[0])
    file_mesh = trimesh.load(root / ref.path, force="mesh")
    # A solid binvox of the file's model: 128^3 over its bounding cube, in
    # v1 file coordinates, filled from the arrow's boxes (v2 = R @ v1).
    lo, hi = file_mesh.bounds
    size = float((hi - lo).max()) * 1.02
    corner = (lo + hi) / 2 - size / 2
    d = 128
    axes = [corner[i] + (np.arange(d) + 0.5) / d * size for i in range(3)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    v2 = pts @ meshes.FRAMES["shapenet-v1"][0].T
    occ = np.zeros(len(pts), bool)
    for blo, bhi in ARROW:
        occ |= ((v2 >= blo) & (v2 <= bhi)).all(axis=1)
    occ = occ.reshape(d, d, d)
    data = binvox.encode(occ, corner, size)
    assert data.startswith(b"#binvox 1\ndim 128 128 128\n")
    bv = binvox.read(data)
    assert (bv.voxels == occ).all() and np.allclose(bv.translate, corner) and bv.scale == size
    # Storage order: y runs fastest, then z, then x.
    one = np.zeros((2, 3, 4), bool)
    one[1, 2, 3] = True
    raw = binvox.encode(one)
    body = np.repeat(*[np.frombuffer(raw[raw.index(b"data\n") + 5:], np.uint8)[i::2]
                       for i in (0, 1)])
    assert np.flatnonzero(body) == [1 * 4 * 3 + 3 * 3 + 2]
    assert (binvox.read(raw).voxels == one).all()
    (root / ref.path).with_name("model.solid.binvox").write_bytes(data)

    mesh, info = meshes.load(ref, spec)
    assert info["binvox"] == ref.path.replace("model.obj", "model.solid.binvox")
    norm, scale, translation = normalize(mesh)
    ours = voxelize(norm.vertices, norm.faces, 32, 1)
    result = binvox.agreement_for(spec, info, scale, translation, ours)
    assert result["iou"] > 0.8, result
    # Without the frame rotation they disagree: the check sees a wrong axis.
    wrong = binvox.compare(bv, binvox.model_to_object(None, scale, translation), ours)
    assert result["iou"] - wrong["iou"] > 0.2, (result, wrong)
    # Through the pipeline: per model in the manifest and meta.json, and a median.
    from s3d_data.dataset import render_dataset
    render_dataset(spec, tmp_path / "out", progress=False)
    manifest = shards.read_manifest(tmp_path / "out" / "mug")
    assert manifest["binvox_agreement"]["models"] == 1
    assert manifest["binvox_agreement"]["median_iou"] == pytest.approx(result["iou"])
    assert manifest["models"][HASHES[0]]["binvox"]["iou"] == result["iou"]
    with pytest.raises(binvox.BinvoxError, match="truncated"):
        binvox.read(data[:-1])
    with pytest.raises(binvox.BinvoxError, match="not a binvox"):
        binvox.read(b"hello")


# ---------------------------------------------------------------- command line

def s3d_data(*args):
    return subprocess.run([sys.executable, "-m", "s3d_data.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=900)


@pytest.mark.gl
@pytest.mark.slow
def test_cli_mixed_folder_rejects_bad_files_and_renders_the_rest(tmp_path):
    from ..conftest import skip_or_fail
    tree = mixed_folder(tmp_path / "tree")
    out = tmp_path / "out"
    proc = s3d_data("render", ROOT / "render_specs" / "mug.toml", "--source", tree,
                    "--out", out, "--quiet")
    if "no offscreen GL backend" in proc.stderr:
        skip_or_fail(proc.stderr)
    assert proc.returncode == 1, proc.stderr
    m = shards.read_manifest(out / "mug")
    rejected = {r["model_id"]: r for r in m["rejected"]}
    assert set(rejected) == set(BAD)
    for mid, (rel, words) in BAD.items():
        assert rejected[mid]["file"] == rel and words in rejected[mid]["reason"].lower()
        assert "\n" not in rejected[mid]["reason"]
        assert any(ln.startswith(f"rejected {mid}") and rejected[mid]["reason"] in ln
                   for ln in proc.stderr.splitlines())
    assert set(m["models"]) == set(GOOD) and sum(m["counts"].values()) == len(GOOD)
    assert m["models"]["missing_texture"]["warnings"][0].startswith("texture 'gone.png'")
    assert m["models"]["a-textured"]["repair"]["path"].startswith("numpy")
    assert m["models"]["sphere"]["repair"]["path"] == "pymeshlab"
    assert m["agreement"]["median_coverage"] >= 0.97, m["agreement"]
    assert m["spec"]["source"] == {"type": "auto", "path": str(tree), "orientation": "",
                                   "orientation_sha256": "", "count": 2000, "time_limit_s": 120.0}
    frame = m["models"]["c-model"]["frame"]
    assert frame["rotation"] == np.eye(3).tolist() and frame["from"].startswith("folder default")
    views = list(shards.iter_views(out / "mug"))
    assert {v["model_id"] for v in views} == set(GOOD) and len(views) == 24 * len(GOOD)
    # The textured box shows its texture (red and its complement, cyan), not
    # grey and not its material colour (orange).
    px = np.concatenate([v["rgb"][v["mask"] > 0.99] for v in views
                         if v["model_id"] == "a-textured"]).astype(int)
    assert (px[:, 0] - px[:, 2]).max() > 60 and (px[:, 2] - px[:, 0]).max() > 60


@pytest.mark.gl
def test_cli_source_without_meshes_exits_2_and_writes_nothing(tmp_path):
    (tmp_path / "nomeshes").mkdir()
    (tmp_path / "nomeshes" / "notes.txt").write_text("no meshes here")
    out = tmp_path / "out"
    proc = s3d_data("render", ROOT / "render_specs" / "mug.toml", "--source",
                    tmp_path / "nomeshes", "--out", out, "--quiet")
    assert proc.returncode == 2, proc.stderr
    assert "error: no meshes" in proc.stderr and str(tmp_path / "nomeshes") in proc.stderr
    assert not out.exists()
    proc = s3d_data("render", ROOT / "render_specs" / "mug.toml", "--source",
                    tmp_path / "missing", "--out", out, "--quiet")
    assert proc.returncode == 2 and "does not exist" in proc.stderr
    assert not out.exists()


@pytest.mark.gl
@pytest.mark.slow
def test_cli_shapenet_v2_tree(tmp_path):
    from ..conftest import skip_or_fail
    root = shapenet_tree(tmp_path / "sn", "v2")
    out = tmp_path / "out"
    proc = s3d_data("render", ROOT / "render_specs" / "mug.toml", "--source", root,
                    "--out", out, "--quiet")
    if "no offscreen GL backend" in proc.stderr:
        skip_or_fail(proc.stderr)
    assert proc.returncode == 0, proc.stderr
    m = shards.read_manifest(out / "mug")
    assert set(m["models"]) == set(HASHES[:2]) and m["rejected"] == []
    assert m["agreement"]["median_coverage"] >= 0.97
    (sample,) = [s for s in shards.iter_samples(out / "mug") if s["model_id"] == HASHES[0]]
    assert sample["meta"]["source"] == "shapenet-v2"
    assert sample["meta"]["visual"] == "texture"


def test_gltf_buffers_read_inside_the_tree_only(tmp_path):
    files = trimesh.creation.box().export(file_type="gltf")
    doc = json.loads(files["model.gltf"])
    root = tmp_path / "tree"
    (root / "ok").mkdir(parents=True)
    (root / "out").mkdir()
    for name, data in files.items():
        (root / "ok" / name).write_bytes(data)
    # The same glTF with its first buffer outside the tree (present there).
    (tmp_path / "gltf_buffer_0.bin").write_bytes(files["gltf_buffer_0.bin"])
    doc["buffers"][0]["uri"] = "../../gltf_buffer_0.bin"
    (root / "out" / "model.gltf").write_text(json.dumps(doc))
    (root / "out" / "gltf_buffer_1.bin").write_bytes(files["gltf_buffer_1.bin"])
    spec = spec_for(root)
    refs = {r.model_id: r for r in sources.list_models(spec)}
    mesh, info = meshes.load(refs["ok-model"], spec)
    assert len(mesh.faces) == 12 and "warnings" not in info
    with pytest.raises(MeshError, match="'../../gltf_buffer_0.bin' points outside the source tree"):
        meshes.load(refs["out-model"], spec)


def test_shapenet_v2_texture_in_images_folder_is_read(tmp_path):
    root = shapenet_tree(tmp_path / "sn", "v2")
    spec = spec_for(root)
    ref = next(r for r in sources.list_models(spec) if r.model_id == HASHES[0])
    mesh, info = meshes.load(ref, spec)
    assert info["visual"] == "texture" and "warnings" not in info
    assert info["source"] == "shapenet-v2" and info["repair"]["path"].startswith("numpy")
    assert info["repair_seconds"] >= 0


def test_repair_can_be_disabled(tmp_path):
    root = mixed_folder(tmp_path / "mixed")
    spec = spec_for(root, repair=RepairSpec(enabled=False))
    ref = next(r for r in sources.list_models(spec) if r.model_id == "cylinder")
    mesh, info = meshes.load(ref, spec)
    assert "repair" not in info and "repair_seconds" not in info
    stl = trimesh.load(root / "cylinder.stl", force="mesh", process=False)
    assert len(mesh.vertices) == len(stl.vertices)  # STL soup: nothing merged


def test_unreadable_texture_is_a_warning(tmp_path):
    root = tmp_path / "t"
    write_textured_obj(root, "broken", box([0, 0, 0], [1, 1, 1]))
    png = (root / "tex.png").read_bytes()
    (root / "tex.png").write_bytes(png[: len(png) // 2])  # a truncated PNG
    spec = spec_for(root)
    (ref,) = sources.list_models(spec)
    mesh, info = meshes.load(ref, spec)
    assert info["visual"] == "face colours"
    assert len(info["warnings"]) == 1 and "unreadable" in info["warnings"][0]
