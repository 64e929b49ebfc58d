"""`s3d-data images`: photos + masks and Pix3D annotations -> datasets of the
shard format (CONVENTIONS: image-only datasets), and fine-tuning on them."""

import hashlib
import json
import math
import os
import subprocess
import sys
import tarfile
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image, ImageDraw

from s3d_data import shards
from s3d_data.agreement import agreement, voxel_silhouette
from s3d_data.cameras import intrinsics
from s3d_data.crop import crop_transform, mask_bbox, warp
from s3d_data.images import angles_from_rotation, build_images
from s3d_data.pipeline import split_of
from s3d_data.specs import SplitSpec

from ..conftest import skip_or_fail

ROOT = Path(__file__).resolve().parents[2]
K_NET = intrinsics(64, 52.0)


def s3d_data(*args):
    return subprocess.run([sys.executable, "-m", "s3d_data.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=300)


def background(w, h, seed):
    """A photo-like background: smooth colour gradients, stripes and noise."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w] / max(w, h)
    base = np.stack([120 + 80 * np.sin(6 * xx + seed), 110 + 70 * np.cos(5 * yy),
                     100 + 60 * np.sin(4 * (xx + yy))], -1)
    stripes = 25 * (np.sin(40 * xx + 13 * yy) > 0.3)[..., None]
    noise = rng.normal(0, 18, (h, w, 3))
    return np.clip(base + stripes + noise, 0, 255).astype(np.uint8)


def draw_object(w, h, box, seed):
    """Photo and mask of a textured blob (ellipse + handle) filling ``box``."""
    x0, y0, x1, y1 = box
    photo = Image.fromarray(background(w, h, seed))
    mask = Image.new("L", (w, h), 0)
    for img, fill in ((photo, (200, 60, 40)), (mask, 255)):
        d = ImageDraw.Draw(img)
        d.ellipse([x0, y0 + 0.15 * (y1 - y0), x0 + 0.75 * (x1 - x0), y1], fill=fill)
        d.rectangle([x0 + 0.7 * (x1 - x0), y0, x1, y0 + 0.5 * (y1 - y0)], fill=fill)
    rgb = np.asarray(photo).copy()
    m = np.asarray(mask) > 0
    rng = np.random.default_rng(seed + 1)
    rgb[m] = np.clip(rgb[m].astype(int) + rng.integers(-30, 30, (m.sum(), 3)), 0, 255)
    return Image.fromarray(rgb.astype(np.uint8)), mask


# Objects off-centre and at several scales; (w, h, box); box is exclusive
# (pixels x0..x1-1, y0..y1-1 after PIL's inclusive drawing).
PHOTOS = {
    "IMG_0001": (200, 150, (10, 20, 70, 100)),     # small, left
    "IMG_0002": (200, 150, (100, 5, 195, 140)),    # large, right, tall
    "IMG_0003": (160, 240, (40, 150, 120, 200)),   # wide, near the bottom
    "img.0004 copy": (180, 120, (2, 2, 60, 40)),   # dots and spaces in the name, top left
    "IMG_0005": (220, 160, (150, 100, 219, 159)),  # touches the right/bottom border
}


@pytest.fixture(scope="module")
def photo_tree(tmp_path_factory):
    """IMAGES/ and MASKS/ with good photos and one of each kind of bad input."""
    tmp = tmp_path_factory.mktemp("photos")
    images, masks = tmp / "images", tmp / "masks"
    images.mkdir()
    masks.mkdir()
    boxes = {}
    for i, (stem, (w, h, box)) in enumerate(PHOTOS.items()):
        photo, mask = draw_object(w, h, box, seed=i)
        photo.save(images / f"{stem}.jpg", quality=92)
        mask.save(masks / f"{stem}.png")
        boxes[stem] = mask_bbox(np.asarray(mask) / 255.0)
    # bad input: no mask; a mask of another size; an empty mask; an unreadable file
    draw_object(100, 80, (10, 10, 50, 50), 9)[0].save(images / "no_mask.jpg")
    photo, mask = draw_object(100, 80, (10, 10, 50, 50), 10)
    photo.save(images / "small_mask.png")
    mask.resize((50, 40)).save(masks / "small_mask.png")
    photo.save(images / "empty_mask.png")
    Image.new("L", (100, 80), 0).save(masks / "empty_mask.png")
    (images / "broken.jpg").write_bytes(b"\xff\xd8\xff\xe0 not really a jpeg")
    draw_object(100, 80, (10, 10, 50, 50), 11)[1].save(masks / "broken.png")
    (images / "notes.txt").write_text("not an image; ignored")
    return images, masks, boxes


@pytest.fixture(scope="module")
def photo_dataset(photo_tree, tmp_path_factory):
    images, masks, boxes = photo_tree
    out = tmp_path_factory.mktemp("out")
    proc = s3d_data("images", images, "--mask", masks, "--category", "mug", "--out", out,
                    "--quiet")
    return out / "mug", proc, boxes


def test_photos_become_cropped_image_only_samples(photo_dataset):
    ds, proc, boxes = photo_dataset
    assert proc.returncode == 1, proc.stderr  # some inputs were rejected
    assert "Traceback" not in proc.stderr
    assert "mug: 5 samples" in proc.stdout and "4 rejected" in proc.stdout
    views = {v["model_id"]: v for v in shards.iter_views(ds)}
    assert sorted(views) == ["IMG_0001", "IMG_0002", "IMG_0003", "IMG_0005", "img_0004_copy"]
    side = 64 / 1.7  # the longer side fills the frame up to the default 0.35 margins
    for key, v in views.items():
        assert v["rgb"].shape == (64, 64, 3) and v["rgb"].dtype == np.uint8
        assert v["mask"].shape == (64, 64) and v["mask"].dtype == np.float32
        assert v["voxels"] is None and v["depth"] is None and v["R"] is None and v["t"] is None
        assert v["azimuth"] is None and v["elevation"] is None and v["view"] == 0
        np.testing.assert_allclose(v["K"], K_NET)
        assert v["category"] == "mug" and v["split"] == split_of(key, SplitSpec())
        u0, v0, u1, v1 = mask_bbox(v["mask"])
        # centred, and the longer side spans 64 / (1 + 2 * margin) pixels
        assert abs((u0 + u1) / 2 - 32) <= 1.0 and abs((v0 + v1) / 2 - 32) <= 1.0, key
        assert abs(max(u1 - u0, v1 - v0) - side) <= 1.5, (key, u1 - u0, v1 - v0)
        # the aspect ratio of the object is kept
        stem = "img.0004 copy" if key == "img_0004_copy" else key
        b = boxes[stem]
        ratio = (b[2] - b[0]) / (b[3] - b[1])
        assert abs((u1 - u0) / (v1 - v0) - ratio) < 0.12, key
        # the object is where the mask says: the mask's pixels are the red object's
        on = v["mask"] > 0.9
        assert v["rgb"][on][:, 0].mean() > v["rgb"][on][:, 2].mean() + 80
    # IMG_0005 touches the photo's border: the crop runs off the photo, white there.
    v = views["IMG_0005"]
    assert (v["rgb"][:, -3:] == 255).all() and (v["mask"][:, -3:] == 0).all()


def test_fill_sets_the_crop_and_excludes_margin(photo_tree, tmp_path):
    images, masks, _ = photo_tree
    both = s3d_data("images", images, "--mask", masks, "--category", "mug", "--out", tmp_path,
                    "--margin", "0.3", "--fill", "0.5", "--quiet")
    assert both.returncode == 2 and "not both" in both.stderr and not (tmp_path / "mug").exists()
    proc = s3d_data("images", images, "--mask", masks, "--category", "mug", "--out", tmp_path,
                    "--fill", "0.5", "--quiet")
    assert proc.returncode == 1, proc.stderr
    views = list(shards.iter_views(tmp_path / "mug"))
    assert len(views) == 5
    for v in views:
        u0, v0, u1, v1 = mask_bbox(v["mask"])
        assert abs(max(u1 - u0, v1 - v0) - 32) <= 1.5         # the box fills half the side
        assert (v["rgb"][v["mask"] == 0] == 255).all()       # the photo's background is white


def test_shard_members_and_manifest(photo_dataset, photo_tree, tmp_path):
    ds, proc, _ = photo_dataset
    m = shards.read_manifest(ds)
    assert m["format"] == shards.FORMAT == "s3d-dataset/2"
    assert m["image_only"] is True and m["category"] == "mug"
    assert m["spec"]["camera"]["distance"] == 2.0 and m["spec"]["camera"]["fov_deg"] == 52.0
    assert m["spec"]["image"]["size"] == 64 and m["spec"]["crop"]["margin"] == 0.35
    assert m["spec"]["source"]["type"] == "photos" and m["versions"]["pillow"]
    assert sum(m["counts"].values()) == 5 and m["meanshape"] is None
    assert not (ds / "meanshape.npy").exists()
    reasons = {r["model_id"]: r["reason"] for r in m["rejected"]}
    assert reasons.keys() == {"no_mask", "small_mask", "empty_mask", "broken"}
    assert reasons["no_mask"].startswith("no mask (looked for")
    assert reasons["small_mask"] == "mask is 50x40 but the image is 100x80"
    assert reasons["empty_mask"].startswith("empty mask")
    assert reasons["broken"].startswith("unreadable image")
    assert all("\n" not in r["reason"] and r["file"] for r in m["rejected"])
    for key in reasons:
        assert f"rejected {key}" in proc.stderr
    assert m["models"]["IMG_0005"]["mask_touches_border"] is True
    assert sorted(p.name for p in (ds / "shards").iterdir()) == sorted(
        Path(e["path"]).name for e in m["shards"])
    for e in m["shards"]:
        path = ds / e["path"]
        assert path.name.startswith(e["split"] + "-") and path.name.endswith(".tar")
        assert hashlib.sha256(path.read_bytes()).hexdigest() == e["sha256"]
        with tarfile.open(path) as tar:
            names = tar.getnames()
            for key in {n.split(".")[0] for n in names}:
                assert sorted(n for n in names if n.startswith(key + ".")) == [
                    f"{key}.00.camera.json", f"{key}.00.mask.png", f"{key}.00.rgb.png",
                    f"{key}.meta.json"]
                cam = json.loads(tar.extractfile(f"{key}.00.camera.json").read())
                assert list(cam) == ["K"]
    assert m["models"]["IMG_0001"]["image"] == "IMG_0001.jpg"  # relative to IMAGES_DIR
    # The same command again gives the same bytes; so does the same tree elsewhere.
    images, masks, _ = photo_tree
    before = {p.name: p.read_bytes() for p in (ds / "shards").iterdir()}
    proc = s3d_data("images", images, "--masks", masks, "--category", "mug", "--out", ds.parent,
                    "--quiet")
    assert proc.returncode == 1
    assert {p.name: p.read_bytes() for p in (ds / "shards").iterdir()} == before
    import shutil
    shutil.copytree(images.parent, tmp_path / "copy")
    build_images(tmp_path / "copy" / "images", tmp_path / "o", "mug",
                 masks_dir=tmp_path / "copy" / "masks", progress=False)
    assert {p.name: p.read_bytes() for p in (tmp_path / "o/mug/shards").iterdir()} == before


def test_missing_or_empty_input_writes_nothing(tmp_path, photo_tree):
    images, masks, _ = photo_tree
    out = tmp_path / "out"
    proc = s3d_data("images", tmp_path / "nope", "--masks", masks, "--category", "mug",
                    "--out", out)
    assert proc.returncode == 2 and "no such images folder" in proc.stderr
    (tmp_path / "empty").mkdir()
    proc = s3d_data("images", tmp_path / "empty", "--masks", masks, "--category", "mug",
                    "--out", out)
    assert proc.returncode == 2 and "no images" in proc.stderr
    proc = s3d_data("images", images, "--category", "mug", "--out", out)
    assert proc.returncode == 2 and "--mask" in proc.stderr
    # nothing usable: every photo rejected -> exit 2, the reasons shown, nothing written
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "x.jpg").write_bytes(b"junk")
    proc = s3d_data("images", tmp_path / "bad", "--masks", masks, "--category", "mug",
                    "--out", out)
    assert proc.returncode == 2 and "rejected x" in proc.stderr and "none of the 1" in proc.stderr
    assert "Traceback" not in proc.stderr and not out.exists()


def test_refuses_to_replace_a_rendered_dataset(tmp_path, photo_tree):
    images, masks, _ = photo_tree
    ds = tmp_path / "mug"
    ds.mkdir()
    shards.write_manifest(ds, {"format": "s3d-dataset/1", "spec": {"source": {"type": "procedural"}}})
    with pytest.raises(shards.DatasetError, match="rendered dataset"):
        build_images(images, tmp_path, "mug", masks_dir=masks, progress=False)
    summary = build_images(images, tmp_path, "mug", masks_dir=masks, overwrite=True,
                           progress=False, margin=0.3)
    assert summary.samples == 5
    v = next(shards.iter_views(ds))
    u0, v0, u1, v1 = mask_bbox(v["mask"])
    assert abs(max(u1 - u0, v1 - v0) - 64 / 1.6) <= 1.5


def test_warp_of_a_large_photo_is_antialiased():
    # A 1-pixel checkerboard seen through a 10x reduction averages to grey.
    W = 1280
    board = ((np.indices((W, W)).sum(0) % 2) * 255).astype(np.uint8)
    rgb = Image.fromarray(np.repeat(board[..., None], 3, -1))
    mask = np.ones((W, W), np.float32)
    H = crop_transform((0, 0, W, W), 0.0, 64)
    out, m = warp(rgb, mask, H, 64)
    assert abs(out.mean() - 127.5) < 3 and out.std() < 3
    assert (m == 1).all()


def test_image_only_samples_encode_and_decode():
    rgb = np.zeros((8, 8, 3), np.uint8)
    mask = np.ones((8, 8), np.float32)
    files = shards.encode_sample("p1", None, [{"rgb": rgb, "mask": mask, "K": K_NET}], {"a": 1})
    assert sorted(files) == ["p1.00.camera.json", "p1.00.mask.png", "p1.00.rgb.png", "p1.meta.json"]
    assert json.loads(files["p1.00.camera.json"]) == {"K": K_NET.tolist()}
    s = shards.decode_sample("p1", {k.split(".", 1)[1]: v for k, v in files.items()})
    assert s["voxels"] is None and s["views"][0]["R"] is None and s["views"][0]["depth"] is None
    with pytest.raises(ValueError, match="R and t go together"):
        shards.encode_sample("p1", None, [{"rgb": rgb, "mask": mask, "K": K_NET, "R": np.eye(3)}], {})


def test_mask_formats():
    from s3d_data.images import mask_array
    a = np.zeros((4, 6), np.uint8)
    a[1:3, 2:5] = 1
    for img in (Image.fromarray(a), Image.fromarray(a * 255), Image.fromarray(a.astype(bool)),
                Image.fromarray(a).convert("P"),
                Image.merge("RGBA", [Image.fromarray(np.full((4, 6), 9, np.uint8))] * 3
                            + [Image.fromarray(a * 255)])):
        got = mask_array(img)
        assert got.dtype == np.float32 and mask_bbox(got) == (2, 1, 5, 3), img.mode


# ---------------------------------------------------------------- Pix3D

W3, H3 = 320, 240


def rot_x(deg):
    a = math.radians(deg)
    return np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])


def rot_y(deg):
    a = math.radians(deg)
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def mug_model():
    """A procedural mug (its handle, on +x, breaks the mirror symmetry) in
    'model' units: not centred, not of unit size."""
    from s3d_data import procedural
    mesh, _ = procedural.generate("mug", 0, 1)
    mesh = trimesh.Trimesh(mesh.vertices, mesh.faces)
    mesh.apply_scale(0.8)
    mesh.apply_translation([0.1, 0.3, -0.05])
    return mesh


def pix3d_render(mesh, R, t, focal_mm, seed):
    """Photo and mask of ``mesh`` under a Pix3D annotation, computed the way
    Pix3D defines it (its camera: x left, y up, z forward, f = focal/32 * W),
    independently of s3d_data: painter's algorithm over the triangles."""
    f = focal_mm / 32.0 * W3
    X = mesh.vertices @ np.asarray(R).T + np.asarray(t)
    u = W3 / 2 - f * X[:, 0] / X[:, 2]
    v = H3 / 2 - f * X[:, 1] / X[:, 2]
    photo = Image.fromarray(background(W3, H3, seed))
    mask = Image.new("L", (W3, H3), 0)
    dp, dm = ImageDraw.Draw(photo), ImageDraw.Draw(mask)
    tri = mesh.faces
    normals = mesh.face_normals @ np.asarray(R).T
    shade = 0.35 + 0.65 * np.abs(normals @ np.array([0.3, 0.5, -0.8]) / np.linalg.norm([0.3, 0.5, -0.8]))
    for i in np.argsort(-X[tri, 2].mean(1)):  # far to near
        pts = [(float(u[k]), float(v[k])) for k in tri[i]]
        c = tuple(int(x * shade[i]) for x in (90, 160, 230))
        dp.polygon(pts, fill=c)
        dm.polygon(pts, fill=255)
    return photo, mask


# (name, yaw, tilt, t, focal mm, flags)
# (name, yaw, tilt, where the model's centre is in Pix3D's camera frame, focal
# length in mm, other fields).  A negative tilt turns the object's top towards
# Pix3D's camera (x left, y up, z forward): the camera looks down on it, so
# the elevation is positive.  Off-centre (the photo is 320 x 240), all inside.
ANNOTATIONS = [
    ("0001", 30, -15, (0.35, -0.1, 3.0), 35, {}),
    ("0002", -120, -25, (-0.45, 0.15, 4.2), 40, {}),
    ("0003", 200, -5, (0.0, 0.1, 2.6), 30, {}),
    ("0004", 60, -10, (0.2, 0.0, 2.8), 35, {"truncated": True}),
    ("0005", 60, -10, (0.2, 0.0, 2.8), 35, {"occluded": True}),
    ("0006", 60, -10, (0.2, 0.0, 2.8), 35, {"inplane_rotation": math.radians(14)}),
    ("0007", 80, -20, (-0.2, 0.1, 3.0), 35, {"model": "model/chair/absent/model.obj"}),
]


@pytest.fixture(scope="module")
def pix3d_tree(tmp_path_factory):
    root = tmp_path_factory.mktemp("pix3d")
    for d in ("img/chair", "mask/chair", "model/chair/ikea", "img/sofa", "mask/sofa"):
        (root / d).mkdir(parents=True)
    mesh = mug_model()
    (root / "model/chair/ikea/model.obj").write_text(mesh.export(file_type="obj"))
    anns = []
    for name, yaw, tilt, pos, focal, flags in ANNOTATIONS:
        R = rot_x(tilt) @ rot_y(yaw)
        t = np.asarray(pos) - R @ mesh.bounds.mean(axis=0)
        photo, mask = pix3d_render(mesh, R, t, focal, seed=int(name))
        photo.save(root / f"img/chair/{name}.jpg", quality=95)
        mask.save(root / f"mask/chair/{name}.png")
        ann = {"img": f"img/chair/{name}.jpg", "mask": f"mask/chair/{name}.png",
               "model": "model/chair/ikea/model.obj", "category": "chair",
               "rot_mat": R.tolist(), "trans_mat": t.tolist(), "focal_length": focal,
               "img_size": [W3, H3], "bbox": [0, 0, W3, H3], "truncated": False,
               "occluded": False, "inplane_rotation": 0.0}
        ann.update(flags)
        anns.append(ann)
    sofa = dict(anns[0], img="img/sofa/0001.jpg", mask="mask/sofa/0001.png", category="sofa")
    anns.append(sofa)
    (root / "pix3d.json").write_text(json.dumps(anns))
    return root, mesh


@pytest.fixture(scope="module")
def pix3d_dataset(pix3d_tree, tmp_path_factory):
    root, mesh = pix3d_tree
    out = tmp_path_factory.mktemp("p3out")
    proc = s3d_data("images", root, "--pix3d", root / "pix3d.json", "--category", "chair",
                    "--out", out, "--quiet")
    assert proc.returncode == 0, proc.stderr
    return out / "chair", proc, mesh


def test_pix3d_filter(pix3d_dataset):
    ds, proc, _ = pix3d_dataset
    m = shards.read_manifest(ds)
    assert m["rejected"] == []
    assert {f["file"]: f["reason"] for f in m["filtered"]} == {
        "img/chair/0004.jpg": "truncated", "img/chair/0005.jpg": "occluded",
        "img/chair/0006.jpg": "in-plane rotation 14.0 deg > 10 deg"}
    assert m["spec"]["source"]["other_category"] == 1
    assert sorted(m["models"]) == ["img-chair-0001", "img-chair-0002", "img-chair-0003",
                                   "img-chair-0007"]
    assert "4 samples" in proc.stdout and "3 with model and pose" in proc.stdout
    # Splits per 3D model (all photos of one model share a split), not per photo.
    splits = {m["models"][k]["split"] for k in ("img-chair-0001", "img-chair-0002", "img-chair-0003")}
    assert splits == {split_of("model-chair-ikea-model", SplitSpec())}
    # The photo whose model file is absent is image-only.
    v = next(v for v in shards.iter_views(ds) if v["model_id"] == "img-chair-0007")
    assert v["voxels"] is None and v["R"] is None and v["t"] is None
    np.testing.assert_allclose(v["K"], K_NET)
    assert m["models"]["img-chair-0007"]["model_file"] == "absent"
    assert m["image_only"] is True


def test_pix3d_poses_match_the_annotations(pix3d_dataset):
    ds, _, mesh = pix3d_dataset
    m = shards.read_manifest(ds)
    lo, hi = mesh.bounds
    scale = 1.0 / (hi - lo).max()
    centre = (lo + hi) / 2
    anns = {a[0]: a for a in ANNOTATIONS}
    samples = {s["model_id"]: s for s in shards.iter_samples(ds)}
    posed = [k for k in samples if samples[k]["voxels"] is not None]
    assert sorted(posed) == ["img-chair-0001", "img-chair-0002", "img-chair-0003"]
    for key in posed:
        s = samples[key]
        view, meta = s["views"][0], s["meta"]
        name, yaw, tilt, pos, focal, _ = anns[key.rsplit("-", 1)[1]]
        R_p = rot_x(tilt) @ rot_y(yaw)
        t = np.asarray(pos) - R_p @ centre
        np.testing.assert_allclose(meta["pix3d"]["trans_mat"], t)
        K, R, t_st = view["K"], view["R"], view["t"]
        np.testing.assert_allclose(K, K_NET)
        np.testing.assert_allclose(t_st, [0, 0, 2.0])
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(R) > 0
        # The camera centre seen from the object, from the annotation alone:
        # Pix3D's camera sits at x = -R_p^T t in model units; in object units
        # (x_obj = scale * (x - centre)) its direction and distance are these.
        C = scale * (-R_p.T @ np.asarray(t) - centre)
        C_stored = -R.T @ t_st
        cos = C @ C_stored / np.linalg.norm(C) / np.linalg.norm(C_stored)
        assert math.degrees(math.acos(min(1.0, cos))) < 0.01, key
        assert abs(meta["pose"]["distance"] - np.linalg.norm(C)) < 1e-6
        az = math.degrees(math.atan2(C[0], C[2])) % 360
        el = math.degrees(math.asin(C[1] / np.linalg.norm(C)))
        assert abs((view["azimuth"] - az + 180) % 360 - 180) < 1e-6 and abs(view["elevation"] - el) < 1e-6
        assert (view["azimuth"], view["elevation"]) == pytest.approx(angles_from_rotation(R)[:2])
        # Upright mugs seen from above: the object's up (+y) points up in the
        # image (camera y is down) and the elevation is positive.
        assert R[1] @ [0, 1, 0] < -0.8 and view["elevation"] > 0
        # The stored voxels through the stored camera cover the stored crop's mask.
        mask = view["mask"]
        iou, cov = agreement(mask, voxel_silhouette(s["voxels"], K, R, t_st, 64, 4))
        assert iou > 0.75 and cov > 0.95, (key, iou, cov)
        # Exactly, through the virtual camera of meta.json.
        pose = meta["pose"]
        iou_x, cov_x = agreement(mask, voxel_silhouette(s["voxels"], np.array(pose["K_exact"]), R,
                                                        np.array(pose["t_exact"]), 64, 4))
        assert iou_x > 0.8 and cov_x > 0.98, (key, iou_x, cov_x)
        assert m["models"][key]["iou_exact"] == pytest.approx(iou_x, abs=1e-4)
        # Mirror check: the handle (+x) lands on the side of the object the
        # annotation puts it in the photo (Pix3D: u = cx - f X / Z).
        handle = np.array([hi[0], centre[1], centre[2]])
        x_cam = R @ (scale * (handle - centre)) + t_st
        X_h, X_c = R_p @ handle + np.asarray(t), R_p @ centre + np.asarray(t)
        side_photo = np.sign(-(X_h[0] / X_h[2] - X_c[0] / X_c[2]))
        assert np.sign(x_cam[0] / x_cam[2]) == side_photo, key
    agree = m["agreement"]
    assert agree["samples"] == 3 and agree["median_iou_exact"] > 0.8
    # The photos of the one model share a split; the mean shape is its voxels
    # if that split is train.
    if m["counts"]["train"] and m["models"]["img-chair-0001"]["split"] == "train":
        np.testing.assert_array_equal(np.load(ds / "meanshape.npy"),
                                      samples["img-chair-0001"]["voxels"].astype(np.float32))


def test_pix3d_bad_annotations(tmp_path, pix3d_tree):
    root, _ = pix3d_tree
    anns = json.loads((root / "pix3d.json").read_text())
    bad = [dict(anns[0], img="img/chair/missing.jpg"),
           dict(anns[1], rot_mat=[[2, 0, 0], [0, 1, 0], [0, 0, 1]]),
           dict(anns[2], img="../outside.jpg"),
           "not an annotation",
           dict(anns[2], img_size=[100, 100])]
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    proc = s3d_data("images", root, "--pix3d", tmp_path / "bad.json", "--category", "chair",
                    "--out", tmp_path / "out", "--quiet")
    assert proc.returncode == 2, proc.stderr  # nothing usable
    for text in ("image not found", "rot_mat is not a rotation", "outside the Pix3D root",
                 "annotation without img", "annotation's img_size is 100x100"):
        assert text in proc.stderr, text
    assert not (tmp_path / "out").exists()
    (tmp_path / "sofa.json").write_text(json.dumps([anns[-1]]))
    proc = s3d_data("images", root, "--pix3d", tmp_path / "sofa.json", "--category", "chair",
                    "--out", tmp_path / "out")
    assert proc.returncode == 2 and "no annotations of category 'chair'" in proc.stderr
    proc = s3d_data("images", root, "--pix3d", tmp_path / "nope.json", "--category", "chair",
                    "--out", tmp_path / "out")
    assert proc.returncode == 2 and "no such annotation file" in proc.stderr


# ---------------------------------------------------------------- fine-tuning

@pytest.mark.gl
def test_trainer_fine_tunes_on_photos(tmp_path):
    """Renders of a tiny mug set, composited onto textured backgrounds off-centre
    and at several scales, become a photo dataset; a smoke model trained on the
    renders fine-tunes on it with --init."""
    from s3d_data.render import RenderError, choose_backend
    try:
        backend = choose_backend("auto")
    except RenderError as e:
        skip_or_fail(f"no offscreen GL backend: {e}")
    spec = (ROOT / "render_specs" / "mug.toml").read_text()
    spec = spec.replace("count = 2000", "count = 6").replace("n_views = 24", "n_views = 2")
    (tmp_path / "mug.toml").write_text(spec)
    env = dict(os.environ, OMP_NUM_THREADS="1")
    run = lambda *a: subprocess.run([sys.executable, *map(str, a)], capture_output=True,
                                    text=True, env=env, timeout=600)
    proc = run("-m", "s3d_data.cli", "render", tmp_path / "mug.toml", "--out", tmp_path / "r",
               "--backend", backend, "--quiet")
    assert proc.returncode == 0, proc.stderr
    rendered = tmp_path / "r" / "mug"
    images, masks = tmp_path / "photos", tmp_path / "masks"
    images.mkdir()
    masks.mkdir()
    rng = np.random.default_rng(0)
    for i, v in enumerate(shards.iter_views(rendered)):
        w, h = 240, 180
        scale = rng.uniform(1.5, 3.0)
        s = int(64 * scale)
        x0, y0 = int(rng.integers(0, w - s)), int(rng.integers(0, h - s // 2))
        rgb = Image.fromarray(v["rgb"]).resize((s, s), Image.BILINEAR)
        m = Image.fromarray(np.rint(v["mask"] * 255).astype(np.uint8)).resize((s, s), Image.BILINEAR)
        photo = Image.fromarray(background(w, h, i))
        photo.paste(rgb, (x0, y0), m)
        full = Image.new("L", (w, h), 0)
        full.paste(m, (x0, y0))
        photo.save(images / f"cam_{i:03d}.jpg", quality=90)
        full.point(lambda x: 255 if x >= 128 else 0).save(masks / f"cam_{i:03d}.png")
    proc = run("-m", "s3d_data.cli", "images", images, "--masks", masks, "--category", "mug",
               "--out", tmp_path / "p", "--quiet")
    assert proc.returncode == 0, proc.stderr
    photos = tmp_path / "p" / "mug"
    assert shards.read_manifest(photos)["counts"]["train"] > 0
    proc = run("-m", "s3d_model.cli", rendered, "--out", tmp_path / "base", "--config", "smoke",
               "--steps", 2, "--device", "cpu", "--quiet")
    assert proc.returncode == 0, proc.stderr
    proc = run("-m", "s3d_model.cli", photos, "--out", tmp_path / "ft", "--config", "smoke",
               "--init", tmp_path / "base", "--steps", 2, "--device", "cpu", "--quiet")
    assert proc.returncode == 0, proc.stderr
    lines = [json.loads(ln) for ln in (tmp_path / "ft" / "metrics.jsonl").read_text().splitlines()]
    assert [d["step"] for d in lines] == [1, 2] and all(math.isfinite(d["loss"]) for d in lines)
