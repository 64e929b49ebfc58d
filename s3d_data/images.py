"""Datasets from photographs: what ``s3d-data images`` builds (CONVENTIONS:
"Image-only datasets").

Two kinds of input:

- photos with object masks (e.g. from an off-the-shelf segmenter), matched
  by file stem: ``IMAGES_DIR/a/IMG.jpg`` <-> ``MASKS_DIR/a/IMG.png``;
- Pix3D (``--pix3d pix3d.json``, IMAGES_DIR being the Pix3D root): its
  annotations of one category, filtered as the paper does (no truncated or
  occluded objects, in-plane rotation at most 10 degrees); where a model file
  is present, the sample also gets the model's voxels and the annotated pose.

Every object becomes one sample with one view (``00``) in the shard format
of rendered datasets.  A photo-and-mask sample is composited onto white by
its mask, cropped to its mask's bounding box plus a margin (square, centred,
white outside the photo) and rescaled: :func:`s3d_data.crop.crop_object`,
the crop ``s3d-predict`` makes, which cancels the translation; its ``camera.json`` holds ``K``
only, the fixed intrinsics the network projects with.  A Pix3D sample with
its model is instead framed from the pose (the photo re-projected through a
virtual camera that looks at the object's centre and sees it at the network's
distance), so its stored K, R, t are those the network assumes.
docs/IMAGES.md has the crop, the cameras and the Pix3D conversion in full.

Bad input (a photo without a mask, a mask of another size, an empty mask, an
unreadable file, a broken annotation or model) is rejected with the file and
a one-line reason; the rest completes.
"""

from __future__ import annotations

import hashlib
import json
import math
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import numpy as np
from PIL import Image, ImageOps
from tqdm import tqdm

from . import cameras, meshes, shards
from .agreement import agreement, voxel_silhouette
from .crop import (BACKGROUND, DEFAULT_MARGIN, SUPERSAMPLE, composite, crop_object, fill_of_margin,
                   mask_bbox, warp)
from .dataset import PARTIAL, chunk_slots, finalize, write_slot
from .frame import normalize
from .pipeline import Sample, split_of
from .sources import MeshRef, SourceError, _unique_ids, folder_model_id, safe_id
from .specs import RenderSpec, SourceSpec
from .voxelize import voxelize

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
"""Files of IMAGES_DIR taken as photos (case-insensitive); others are ignored."""
MASK_EXTENSIONS = (".png", ".bmp", ".tif", ".tiff", ".webp", ".jpg", ".jpeg")
"""A photo's mask is ``MASKS_DIR/<same relative path>.png``, else the first
of these extensions that exists."""
MAX_INPLANE_DEG = 10.0
"""Pix3D filter: annotations with a larger in-plane rotation are dropped."""
PIX3D_SENSOR_MM = 32.0
"""Pix3D's sensor width: f_pixels = focal_length_mm / 32 * image width."""
PIX3D_TO_OPENCV = np.diag([-1.0, -1.0, 1.0])
"""Pix3D's camera frame (x left, y up, z forward) -> OpenCV (x right, y down, z forward)."""
ROTATION_TOLERANCE = 0.05
"""Largest entry-wise distance of ``rot_mat`` from its nearest rotation."""


class ImageSourceError(SourceError):
    """Input that cannot be used at all (missing or empty folder, unreadable
    annotation file, nothing usable left): reported before anything is written."""

    def __init__(self, message, rejected=()):
        super().__init__(message)
        self.rejected = list(rejected)


class BadInput(ValueError):
    """One photo, mask, annotation or model that cannot be used."""

    def __init__(self, reason, file=None):
        super().__init__(reason)
        self.reason = reason
        self.file = file


def _one_line(e) -> str:
    return (" ".join(str(e).split()) or type(e).__name__)[:200]


# ---------------------------------------------------------------- the network's camera

def network_camera(size: int = 64) -> dict:
    """The camera the network projects with (the default render spec's):
    K (3, 3) for ``size`` pixels at its field of view, distance, fov and the
    elevation range of the renders."""
    c = RenderSpec().camera
    return {"K": cameras.intrinsics(size, c.fov_deg), "distance": float(c.distance),
            "fov_deg": float(c.fov_deg),
            "elevation_range": (float(c.elevation_min_deg), float(c.elevation_max_deg))}


# ---------------------------------------------------------------- reading

def _open(path: Path, what: str, rel: str):
    try:
        img = Image.open(path)
        img.load()
    except FileNotFoundError:
        raise BadInput(f"{what} not found", rel) from None
    except Exception as e:  # PIL raises many types for broken files
        raise BadInput(f"unreadable {what} ({_one_line(e)})", rel) from None
    return img


def _to_rgb(img):
    """RGB PIL image of any mode (alpha composited on white, 16-bit scaled)."""
    if img.mode in ("I;16", "I;16B", "I;16L", "I", "F"):
        a = np.asarray(img, dtype=np.float64)
        top = 255.0 if a.max() <= 255 else (65535.0 if a.max() <= 65535 else a.max())
        a = np.clip(np.rint(a / top * 255), 0, 255).astype(np.uint8)
        return Image.fromarray(a).convert("RGB")
    if img.mode in ("RGBA", "LA", "PA") or (img.mode == "P" and "transparency" in img.info):
        rgba = img.convert("RGBA")
        white = Image.new("RGBA", rgba.size, (*BACKGROUND, 255))
        return Image.alpha_composite(white, rgba).convert("RGB")
    return img.convert("RGB")


def mask_array(img) -> np.ndarray:
    """(H, W) float32 in [0, 1] of a mask image: 8-bit grey /255 (0/1 masks
    are read as 0/255), palette indices other than 0 as 1, the alpha channel
    where there is one that is not opaque everywhere, 16-bit values /65535."""
    mode = img.mode
    if mode == "1":
        return np.asarray(img, dtype=np.float32)
    if mode == "P":
        return (np.asarray(img) != 0).astype(np.float32)
    if mode in ("I;16", "I;16B", "I;16L", "I", "F"):
        a = np.asarray(img, dtype=np.float64)
        top = a.max()
        if top <= 1:
            return a.astype(np.float32)
        return np.clip(a / (255.0 if top <= 255 else 65535.0 if top <= 65535 else top),
                       0, 1).astype(np.float32)
    if "A" in img.getbands():
        alpha = np.asarray(img.getchannel("A"))
        if alpha.min() < 255:
            return alpha.astype(np.float32) / 255.0
    a = np.asarray(img.convert("L"), dtype=np.float32)
    if a.max() <= 1:  # a 0/1 mask saved as 8-bit
        return a
    return a / 255.0


def read_pair(photo_path: Path, mask_path: Path, photo_rel: str, mask_rel: str):
    """(RGB PIL image, (H, W) float32 mask) of a photo and its mask; BadInput
    if either is unreadable, the sizes differ or the mask is empty.

    The photo is turned upright by its EXIF orientation unless only the
    unturned photo matches the mask's size (a segmenter that ignored EXIF)."""
    photo = _open(photo_path, "image", photo_rel)
    mask_img = _open(mask_path, "mask", mask_rel)
    try:
        upright = ImageOps.exif_transpose(photo)
    except Exception:
        upright = photo
    if upright.size != mask_img.size and photo.size == mask_img.size:
        upright = photo
    if upright.size != mask_img.size:
        w, h = mask_img.size
        W, H = upright.size
        raise BadInput(f"mask is {w}x{h} but the image is {W}x{H}", mask_rel)
    try:
        rgb = _to_rgb(upright)
        mask = mask_array(mask_img)
    except Exception as e:
        raise BadInput(f"unreadable image data ({_one_line(e)})", photo_rel) from None
    if mask_bbox(mask) is None:
        raise BadInput("empty mask (no pixel is at least half covered)", mask_rel)
    return rgb, mask


# ---------------------------------------------------------------- Pix3D geometry

def nearest_rotation(M, what="rot_mat"):
    """The rotation nearest to a 3x3 matrix (SVD); BadInput for a reflection
    or a matrix farther than ROTATION_TOLERANCE from any rotation."""
    M = np.asarray(M, dtype=np.float64)
    if M.shape != (3, 3) or not np.isfinite(M).all():
        raise BadInput(f"{what} is not a finite 3x3 matrix")
    U, _, Vt = np.linalg.svd(M)
    R = U @ Vt
    if np.linalg.det(R) < 0:
        raise BadInput(f"{what} is a reflection (determinant < 0), not a rotation")
    off = float(np.abs(M - R).max())
    if off > ROTATION_TOLERANCE:
        raise BadInput(f"{what} is not a rotation (entries off by up to {off:.3f})")
    return R


def pix3d_camera(ann, width, height, scale, translation):
    """The annotated camera of a Pix3D object in our conventions, before any crop.

    Pix3D: ``X = rot_mat @ x_model + trans_mat`` in a camera frame with x
    left, y up, z forward (its Blender camera at the origin, turned 180 deg
    about y), ``f = focal_length / 32 * width`` pixels, principal point at
    the image centre.  Our object frame: ``x_obj = scale * x_model + translation``
    (:func:`s3d_data.frame.normalize`).  Returns K_full (3, 3) of the photo
    and R0 (3, 3), t0 (3,) with ``x_cam = R0 @ x_obj + t0`` in OpenCV axes,
    in object units (the camera frame scaled by ``scale``, which leaves the
    projection unchanged).
    """
    Rp = nearest_rotation(ann["rot_mat"])
    tp = np.asarray(ann["trans_mat"], dtype=np.float64).reshape(-1)
    if tp.shape != (3,) or not np.isfinite(tp).all():
        raise BadInput("trans_mat is not 3 finite numbers")
    focal = float(ann["focal_length"])
    if not math.isfinite(focal) or focal <= 0:
        raise BadInput(f"focal_length {focal} is not a positive number")
    f = focal / PIX3D_SENSOR_MM * width
    K_full = np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])
    c = np.asarray(translation, dtype=np.float64)
    R0 = PIX3D_TO_OPENCV @ Rp
    t0 = PIX3D_TO_OPENCV @ (scale * tp - Rp @ c)
    return K_full, R0, t0


def rotation_to_axis(a):
    """The smallest rotation taking the unit vector ``a`` to +z."""
    a = np.asarray(a, dtype=np.float64)
    a = a / np.linalg.norm(a)
    b = np.array([0.0, 0.0, 1.0])
    v = np.cross(a, b)
    s, c = np.linalg.norm(v), float(a @ b)
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        return np.diag([1.0, -1.0, -1.0])
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx * ((1 - c) / s ** 2)


def rectify(K_full, R0, t0, size, net):
    """Frame an object from its pose as the network would see it.

    A virtual camera at the photo's camera centre is turned (R_v, the
    smallest rotation) so that its axis passes through the object's centre;
    its focal length ``f_v = f_net * D / d`` (D = |t0|, d the network's
    distance) makes the object as large as at distance d through the
    network's K.  Returns a dict: H (output pixel -> photo pixel), R (R_v @
    R0), D, K_exact (f_v, principal point at the centre).  K_exact, R and
    t = (0, 0, D) map object points onto the output pixels exactly; the
    network's K, R and t = (0, 0, d) do so to first order about the centre.
    """
    D = float(np.linalg.norm(t0))
    Rv = rotation_to_axis(t0)
    f_net = float(net["K"][0, 0])
    f_v = f_net * D / net["distance"]
    K_exact = np.array([[f_v, 0.0, size / 2.0], [0.0, f_v, size / 2.0], [0.0, 0.0, 1.0]])
    H = np.asarray(K_full) @ Rv.T @ np.linalg.inv(K_exact)
    return {"H": H, "R": Rv @ np.asarray(R0), "D": D, "K_exact": K_exact, "R_v": Rv}


def angles_from_rotation(R):
    """(azimuth, elevation, roll) in degrees of a camera rotation whose axis
    passes through the object's centre (t = (0, 0, D)): the camera centre
    direction ``-R[2]`` gives azimuth and elevation as CONVENTIONS defines
    them, roll is the turn about the axis left over:
    ``R = Rz(roll) @ cameras.rotation_from_angles(az, el)``."""
    R = np.asarray(R, dtype=np.float64)
    C = -R[2]
    az = math.degrees(math.atan2(C[0], C[2])) % 360.0
    el = math.degrees(math.atan2(C[1], math.hypot(C[0], C[2])))
    M = R @ cameras.rotation_from_angles(az, el).T
    roll = math.degrees(math.atan2(M[1, 0], M[0, 0]))
    return az, el, roll


# ---------------------------------------------------------------- inputs

@dataclass
class Item:
    """One object to turn into a sample."""

    key: str
    photo: Path
    photo_rel: str
    """Relative to IMAGES_DIR (the Pix3D root): what meta.json records."""
    mask: Path | None
    """None where no mask was found."""
    mask_rel: str
    """Relative to MASKS_DIR (the Pix3D root)."""
    split_id: str
    """The id its split is drawn from (the key, or Pix3D's model path)."""
    ann: dict | None = None
    model_rel: str | None = None
    photo_shown: str = ""
    """The photo's path as the user named it (for messages)."""
    mask_shown: str = ""


def _is_under(path: Path, folder: Path) -> bool:
    try:
        path.resolve().relative_to(folder.resolve())
        return True
    except (ValueError, OSError):
        return False


def _find_mask(masks_dir: Path, rel: PurePosixPath):
    base = masks_dir / rel.parent
    for ext in MASK_EXTENSIONS:
        for cand in (base / (rel.stem + ext), base / (rel.stem + ext.upper())):
            if cand.is_file():
                return cand
    return None


def photo_items(images_dir: Path, masks_dir: Path, exclude=()):
    """Items of a photos folder (recursively; hidden files and ``exclude``
    folders skipped), keys from the relative path without extension."""
    if not images_dir.is_dir():
        raise ImageSourceError(f"{images_dir}: no such images folder")
    if not masks_dir.is_dir():
        raise ImageSourceError(f"{masks_dir}: no such masks folder")
    skip = [masks_dir, *exclude]
    rels = []
    for p in sorted(images_dir.rglob("*")):
        rel = p.relative_to(images_dir)
        if any(part.startswith(".") for part in rel.parts) or not p.is_file():
            continue
        if p.suffix.lower() not in IMAGE_EXTENSIONS:
            continue
        if any(_is_under(p, s) for s in skip):
            continue
        rels.append(rel.as_posix())
    if not rels:
        raise ImageSourceError(f"{images_dir}: no images ({', '.join(IMAGE_EXTENSIONS)})")
    ids = _unique_ids(rels)
    items = []
    for rel in rels:
        prel = PurePosixPath(rel)
        mask = _find_mask(masks_dir, prel)
        mrel = (prel.with_suffix(".png") if mask is None
                else PurePosixPath(mask.relative_to(masks_dir).as_posix())).as_posix()
        items.append(Item(ids[rel], images_dir / rel, rel, mask, mrel, ids[rel],
                          photo_shown=str(images_dir / rel), mask_shown=str(masks_dir / mrel)))
    return items


_PIX3D_KEYS = ("img", "mask", "category")
_POSE_KEYS = ("rot_mat", "trans_mat", "focal_length")


def _flag(ann, name):
    v = ann.get(name, False)
    return bool(v) and v not in ("0", "false", "False")


def _inside_root(root: Path, rel: str) -> Path:
    p = PurePosixPath(str(rel).replace("\\", "/"))
    if p.is_absolute() or ".." in p.parts:
        raise BadInput(f"path {rel!r} leads outside the Pix3D root")
    return root / p


def pix3d_items(root: Path, json_path: Path, category: str):
    """(items, filtered, rejected, counts) of a Pix3D annotation file.

    Keeps the annotations of ``category`` that are neither truncated nor
    occluded and whose ``inplane_rotation`` (radians, as Pix3D stores it)
    is at most MAX_INPLANE_DEG; filtered: [{file, reason}] of the others of
    the category; counts: {"other_category", "annotations"}.
    """
    if not root.is_dir():
        raise ImageSourceError(f"{root}: no such Pix3D root folder")
    try:
        data = json.loads(Path(json_path).read_text())
    except FileNotFoundError:
        raise ImageSourceError(f"{json_path}: no such annotation file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ImageSourceError(f"{json_path}: unreadable annotation file ({_one_line(e)})") from None
    if not isinstance(data, list):
        raise ImageSourceError(f"{json_path}: not a list of annotations (Pix3D's pix3d.json format)")
    kept, filtered, rejected = [], [], []
    other = of_category = 0
    cats = set()
    for i, ann in enumerate(data):
        where = f"{Path(json_path).name}[{i}]"
        if not isinstance(ann, dict) or any(not isinstance(ann.get(k), str) for k in _PIX3D_KEYS):
            rejected.append({"model_id": None, "file": where,
                             "reason": "annotation without img, mask and category strings"})
            continue
        cats.add(ann["category"])
        if ann["category"] != category:
            other += 1
            continue
        of_category += 1
        img = ann["img"]
        if _flag(ann, "truncated"):
            filtered.append({"file": img, "reason": "truncated"})
            continue
        if _flag(ann, "occluded"):
            filtered.append({"file": img, "reason": "occluded"})
            continue
        try:
            rot = abs(math.degrees(float(ann.get("inplane_rotation", 0.0) or 0.0)))
        except (TypeError, ValueError):
            rejected.append({"model_id": None, "file": img,
                             "reason": f"inplane_rotation {ann.get('inplane_rotation')!r} is not a number"})
            continue
        if rot > MAX_INPLANE_DEG:
            filtered.append({"file": img, "reason": f"in-plane rotation {rot:.1f} deg > "
                                                    f"{MAX_INPLANE_DEG:g} deg"})
            continue
        kept.append(ann)
    if not of_category:
        listed = ", ".join(sorted(cats)) or "none"
        raise ImageSourceError(f"{json_path}: no annotations of category {category!r} "
                               f"(categories there: {listed})")
    rels = [ann["img"] for ann in kept]
    ids = _unique_ids(rels) if rels else {}
    items = []
    for ann in kept:
        key = ids[ann["img"]]
        model = ann.get("model") if isinstance(ann.get("model"), str) and ann.get("model") else None
        try:
            photo = _inside_root(root, ann["img"])
            mask = _inside_root(root, ann["mask"])
        except BadInput as e:
            rejected.append({"model_id": key, "file": ann["img"], "reason": e.reason})
            continue
        split_id = folder_model_id(model) if model else key
        items.append(Item(key, photo, ann["img"], mask, ann["mask"], split_id, ann=ann,
                          model_rel=model, photo_shown=ann["img"], mask_shown=ann["mask"]))
    return items, filtered, rejected, {"other_category": other, "annotations": len(data)}


# ---------------------------------------------------------------- models

class _Models:
    """Pix3D models loaded once each: {model path: (voxels, scale, translation, info)}
    or the BadInput that made it unusable; None where the file is absent."""

    def __init__(self, root: Path, category: str, resolution: int, close_holes: int):
        self.root = root
        self.spec = RenderSpec(category=category,
                               source=SourceSpec(type="folder", path=str(root)))
        self.resolution, self.close_holes = resolution, close_holes
        self.cache = {}

    def get(self, rel: str):
        if rel not in self.cache:
            self.cache[rel] = self._load(rel)
        out = self.cache[rel]
        if isinstance(out, BadInput):
            raise out
        return out

    def _load(self, rel):
        try:
            path = _inside_root(self.root, rel)
        except BadInput as e:
            return BadInput(e.reason, rel)
        if not path.is_file():
            return None
        ref = MeshRef(model_id=folder_model_id(rel), category=self.spec.category,
                      source="folder", path=PurePosixPath(rel.replace("\\", "/")).as_posix())
        try:
            mesh, info = meshes.load(ref, self.spec)
            info.pop("repair_seconds", None)
            mesh, scale, translation = normalize(mesh)
            vox = voxelize(mesh.vertices, mesh.faces, self.resolution, self.close_holes)
        except meshes.MeshError as e:
            return BadInput(f"model: {e.reason}", e.file or rel)
        except (ValueError, IndexError) as e:
            return BadInput(f"model: {_one_line(e)}", rel)
        if not vox.any():
            return BadInput("model voxelises to an empty grid", rel)
        return vox, float(scale), np.asarray(translation, dtype=np.float64), info


# ---------------------------------------------------------------- one sample

@dataclass
class SampleResult(Sample):
    """One photograph (or Pix3D annotation) made into a sample, or rejected."""

    info: dict = field(default_factory=dict)
    """Its entry of the manifest's ``models``."""
    voxels: np.ndarray | None = None
    """(N, N, N) bool of a Pix3D sample with its model, else None."""


def _photo_sample(item, split, category):
    """Read a photo and its mask; (photo, mask, meta, manifest info)."""
    if item.mask is None:
        raise BadInput(f"no mask (looked for {item.mask_shown})", item.photo_shown)
    rgb_img, mask_full = read_pair(item.photo, item.mask, item.photo_shown, item.mask_shown)
    bbox = mask_bbox(mask_full)
    W, Hh = rgb_img.size
    touches = bbox[0] == 0 or bbox[1] == 0 or bbox[2] == W or bbox[3] == Hh
    meta = {"model_id": item.key, "category": category, "split": split,
            "source": "pix3d" if item.ann is not None else "photo",
            "image": item.photo_rel, "mask": item.mask_rel, "photo_size": [W, Hh],
            "n_views": 1}
    info = {"image": item.photo_rel, "mask": item.mask_rel, "voxels": False, "pose": False}
    if touches:
        info["mask_touches_border"] = True
        meta["mask_touches_border"] = True
    return rgb_img, mask_full, meta, info


def make_sample(item: Item, category: str, size: int, margin: float, splits, net,
                models: _Models | None = None) -> SampleResult:
    """One item -> shard files (or the reason it is rejected)."""
    split = split_of(item.split_id, splits)
    res = SampleResult(item.key, split)
    try:
        res.files, res.info, res.voxels = _sample(item, split, category, size, margin, net, models)
    except BadInput as e:
        res.error, res.file = e.reason, e.file or item.photo_shown
    return res


def _sample(item, split, category, size, margin, net, models):
    rgb_img, mask_full, meta, info = _photo_sample(item, split, category)
    meta["image_size"] = size
    view = {"K": net["K"]}
    voxels = None
    if item.ann is not None:
        meta["pix3d"] = {k: item.ann.get(k) for k in (
            "img", "mask", "model", "category", "rot_mat", "trans_mat", "focal_length",
            "img_size", "bbox", "truncated", "occluded", "inplane_rotation") if k in item.ann}
        W, Hh = rgb_img.size
        size_ann = item.ann.get("img_size")
        if (isinstance(size_ann, (list, tuple)) and len(size_ann) == 2
                and [int(x) for x in size_ann] != [W, Hh]):
            raise BadInput(f"image is {W}x{Hh} but the annotation's img_size is "
                           f"{size_ann[0]}x{size_ann[1]}", item.photo_shown)
        loaded = models.get(item.model_rel) if (models is not None and item.model_rel) else None
        if loaded is None:
            meta["model_file"] = "absent" if item.model_rel else "none named"
            info["model_file"] = meta["model_file"]
        else:
            voxels = _posed(item, loaded, meta, info, view, rgb_img, mask_full, size, net)
    if voxels is None:
        view["rgb"], view["mask"], meta["crop"] = crop_object(rgb_img, mask_full, size, margin)
    files = shards.encode_sample(item.key, voxels, [view], meta)
    return files, info, voxels


def _posed(item, loaded, meta, info, view, rgb_img, mask_full, size, net):
    """Fill a Pix3D sample with its model's voxels and the annotated pose."""
    vox, scale, translation, mesh_info = loaded
    missing = [k for k in _POSE_KEYS if k not in item.ann]
    if missing:
        raise BadInput(f"annotation without {', '.join(missing)}", item.photo_shown)
    W, Hh = rgb_img.size
    try:
        K_full, R0, t0 = pix3d_camera(item.ann, W, Hh, scale, translation)
    except BadInput as e:
        raise BadInput(e.reason, item.photo_shown) from None
    except (TypeError, ValueError) as e:
        raise BadInput(f"bad pose annotation ({_one_line(e)})", item.photo_shown) from None
    if t0[2] <= 0:
        raise BadInput("the annotated pose puts the object behind the camera", item.photo_shown)
    if np.linalg.norm(t0) <= math.sqrt(3) / 2 + 1e-3:
        raise BadInput("the annotated camera lies inside the object's bounding sphere",
                       item.photo_shown)
    rect = rectify(K_full, R0, t0, size, net)
    rgb, mask = warp(composite(rgb_img, mask_full), mask_full, rect["H"], size)
    R = rect["R"]
    az, el, roll = angles_from_rotation(R)
    t = np.array([0.0, 0.0, net["distance"]])
    view.update(rgb=rgb, mask=mask, R=R, t=t, azimuth_deg=az, elevation_deg=el)
    t_exact = np.array([0.0, 0.0, rect["D"]])
    iou, cov = agreement(mask, voxel_silhouette(vox, net["K"], R, t, size, SUPERSAMPLE))
    iou_x, cov_x = agreement(mask, voxel_silhouette(vox, rect["K_exact"], R, t_exact, size,
                                                    SUPERSAMPLE))
    meta["crop"] = {"rule": "pose (virtual camera at the object's centre)", "H": rect["H"].tolist()}
    meta.update({
        **{k: v for k, v in mesh_info.items() if k != "source"},
        "model_file": item.model_rel,
        "normalization": {"scale": scale, "translation": translation.tolist(),
                          "note": "x_object = scale * x_model + translation"},
        "voxel_resolution": int(vox.shape[0]),
        "pose": {
            "K_photo": K_full.tolist(), "R_photo": R0.tolist(), "t_photo": t0.tolist(),
            "note_photo": "x_cam = R_photo @ x_object + t_photo (OpenCV, object units) "
                          "projects through K_photo onto the photo's pixels",
            "R_virtual": rect["R_v"].tolist(),
            "K_exact": rect["K_exact"].tolist(), "t_exact": t_exact.tolist(),
            "note_exact": "K_exact, R (camera.json) and t_exact map object points onto the "
                          "stored pixels exactly; camera.json's K and t = (0, 0, d) are the "
                          "network's, exact to first order about the object's centre",
            "distance": rect["D"], "roll_deg": roll,
        },
        "agreement": {"iou": round(iou, 4), "coverage": round(cov, 4),
                      "iou_exact": round(iou_x, 4), "coverage_exact": round(cov_x, 4)},
    })
    thresholds = RenderSpec().agreement
    flagged = bool(iou_x < thresholds.min_iou or cov_x < thresholds.min_coverage)
    meta["agreement"]["flagged"] = flagged
    info.update({"voxels": True, "pose": True, "model_file": item.model_rel, "flagged": flagged,
                 "azimuth_deg": round(az, 3), "elevation_deg": round(el, 3),
                 "roll_deg": round(roll, 3), "distance": round(rect["D"], 4),
                 "iou": round(iou, 4), "coverage": round(cov, 4),
                 "iou_exact": round(iou_x, 4), "coverage_exact": round(cov_x, 4)})
    return vox


# ---------------------------------------------------------------- the dataset

@dataclass
class ImagesSummary:
    """Outcome of :func:`build_images`."""

    dataset_dir: Path
    samples: int
    counts: dict
    rejected: list
    filtered: list
    posed: int
    seconds: float
    other_category: int = 0

    def line(self) -> str:
        counts = ", ".join(f"{s} {self.counts.get(s, 0)}" for s in shards.SPLITS)
        extra = ""
        if self.filtered or self.other_category:
            extra = f", {len(self.filtered)} filtered"
        if self.posed:
            extra += f", {self.posed} with model and pose"
        return (f"{self.dataset_dir.name}: {self.samples} samples ({counts}), "
                f"{len(self.rejected)} rejected{extra}, {self.seconds:.1f} s -> {self.dataset_dir}")


def _params(category, size, margin, source):
    spec = RenderSpec(category=category)
    net = network_camera(size)
    d = spec.to_dict()
    return {
        "category": category,
        "source": source,
        "image": {"size": size, "supersample": SUPERSAMPLE, "background": [1.0, 1.0, 1.0]},
        "camera": {"distance": net["distance"], "fov_deg": net["fov_deg"], "n_views": 1,
                   "elevation_min_deg": net["elevation_range"][0],
                   "elevation_max_deg": net["elevation_range"][1],
                   "K": net["K"].tolist(),
                   "note": "the network's camera (the default render spec's); K is every "
                           "sample's camera.json K"},
        "crop": {"margin": margin, "fill": fill_of_margin(margin), "supersample": SUPERSAMPLE,
                 "background": "white behind the object (composited by its mask), as the "
                               "renders' and s3d-predict's"},
        "voxels": d["voxels"],
        "splits": d["splits"],
        "shards": d["shards"],
    }


def _prepare_out(dataset_dir: Path, overwrite: bool):
    """Refuse to replace a rendered dataset (or an unfinished render) without
    --overwrite; then an empty shard folder (stale temporary files removed)."""
    man = dataset_dir / shards.MANIFEST
    if man.is_file() and not overwrite:
        try:
            old = json.loads(man.read_text())
        except (OSError, json.JSONDecodeError):
            old = {}
        kind = ((old.get("spec") or {}).get("source") or {}).get("type")
        if kind not in ("photos", "pix3d"):
            raise shards.DatasetError(f"{dataset_dir} holds a rendered dataset; pass --overwrite "
                                      "to replace it, or choose another --out")
    if (dataset_dir / PARTIAL).is_dir():
        if not overwrite:
            raise shards.DatasetError(f"{dataset_dir} holds an unfinished render; pass "
                                      "--overwrite to discard it, or choose another --out")
        shutil.rmtree(dataset_dir / PARTIAL)
    (dataset_dir / shards.SHARD_DIR).mkdir(parents=True, exist_ok=True)
    for stale in (dataset_dir / shards.SHARD_DIR).glob(".*.tmp-*"):
        stale.unlink(missing_ok=True)


def _inputs(images_dir: Path, out_dir: Path, category: str, masks_dir, pix3d):
    """(items, the manifest's source entry, inputs rejected already,
    filtered annotations, annotations of other categories)."""
    if pix3d is not None:
        items, filtered, rejected, counts = pix3d_items(images_dir, Path(pix3d), category)
        source = {"type": "pix3d", "root": str(images_dir), "annotations": str(pix3d),
                  "filter": {"truncated": False, "occluded": False,
                             "max_inplane_rotation_deg": MAX_INPLANE_DEG},
                  "annotations_total": counts["annotations"],
                  "other_category": counts["other_category"]}
        return items, source, rejected, filtered, counts["other_category"]
    if masks_dir is None:
        raise ImageSourceError("--mask MASKS_DIR is needed (or --pix3d pix3d.json)")
    items = photo_items(images_dir, Path(masks_dir), exclude=[out_dir])
    return items, {"type": "photos", "images": str(images_dir), "masks": str(masks_dir)}, [], [], 0


def _pix3d_agreement(posed) -> dict:
    """The manifest's ``agreement`` of the Pix3D samples with a model."""
    thresholds = RenderSpec().agreement

    def median(key):
        values = [r.info[key] for r in posed]
        return float(np.median(values)) if values else None

    return {
        "samples": len(posed),
        "min_iou": thresholds.min_iou, "min_coverage": thresholds.min_coverage,
        "median_iou": median("iou"), "median_coverage": median("coverage"),
        "median_iou_exact": median("iou_exact"),
        "median_coverage_exact": median("coverage_exact"),
        "definition": "Pix3D samples with a model: soft IoU sum(min)/sum(max) and coverage "
                      "sum(min)/sum(mask) between the stored mask and the stored voxels "
                      "projected through camera.json's K, R, t (and, _exact, through "
                      "meta.json's pose.K_exact, R, pose.t_exact); a sample whose exact "
                      "IoU or coverage is under min_iou / min_coverage is flagged",
    }


def _manifest_fields(params: dict, ok, rejected, filtered, pix3d: bool) -> dict:
    """What a photographs dataset's manifest holds besides :func:`finalize`'s part."""
    posed = [r for r in ok if r.info.get("pose")]
    with_mean = any(r.split == "train" and r.voxels is not None for r in ok)
    fields = {
        "image_only": len(posed) < len(ok) or not with_mean,
        "category": params["category"],
        "spec": params,
        "spec_sha256": hashlib.sha256(json.dumps(params, sort_keys=True).encode()).hexdigest(),
        "backend": None,
        "gl_renderer": None,
        "views_per_model": 1,
        "rejected": rejected,
        "filtered": filtered,
        "flagged": sorted(r.model_id for r in posed if r.info.get("flagged")),
    }
    if pix3d:
        fields["agreement"] = _pix3d_agreement(posed)
    return fields


def _write_shards(dataset_dir: Path, ok, per_shard: int) -> list:
    """Shards of the samples ``ok``; returns the slot records :func:`finalize` reads."""
    records = []
    for slot in chunk_slots([(r.split, r.model_id, r) for r in ok], per_shard):
        entry = write_slot(dataset_dir, slot, [r.files for r in slot.items])
        records.append({"shard": entry, "models": {
            r.model_id: {"split": slot.split, "shard": slot.name, **r.info} for r in slot.items}})
    return records


def build_images(images_dir, out_dir, category: str, masks_dir=None, pix3d=None,
                 margin: float = DEFAULT_MARGIN, size: int = 64, overwrite: bool = False,
                 progress: bool = True) -> ImagesSummary:
    """Build ``out_dir/<category>/`` from photos and masks, or from Pix3D.

    images_dir: the photos (with ``masks_dir``), or the Pix3D root (with
    ``pix3d``, the path of its ``pix3d.json``).
    margin: the crop's margin on each side, as a fraction of the mask's
    bounding box's longer side.  size: output pixels per side.
    Raises :class:`ImageSourceError` (nothing written) for a missing or empty
    input, or when no sample could be made; otherwise writes shards, the mean
    shape (where train samples have voxels) and the manifest, and returns the
    summary; ``summary.rejected`` lists what could not be used and why.
    """
    start = time.perf_counter()
    images_dir, out_dir = Path(images_dir), Path(out_dir)
    if not category or safe_id(category) != category:
        raise ImageSourceError(f"category {category!r}: use letters, digits, '-' and '_' only")
    if not 0 <= margin <= 10:
        raise ImageSourceError(f"margin {margin}: must be in [0, 10]")
    if not 8 <= size <= 1024:
        raise ImageSourceError(f"size {size}: must be in [8, 1024]")
    items, source, rejected, filtered, other = _inputs(images_dir, out_dir, category, masks_dir,
                                                       pix3d)
    spec = RenderSpec(category=category)
    models = None
    if pix3d is not None:
        models = _Models(images_dir, category, spec.voxels.resolution, spec.voxels.close_holes)
    net = network_camera(size)
    results = []
    with tqdm(total=len(items), desc=category, unit="photo", disable=not progress,
              dynamic_ncols=True, file=sys.stderr) as bar:
        for item in sorted(items, key=lambda it: it.key):
            results.append(make_sample(item, category, size, margin, spec.splits, net, models))
            bar.update(1)
    ok = [r for r in results if r.error is None]
    rejected = rejected + [{"model_id": r.model_id, "file": r.file, "reason": r.error}
                           for r in results if r.error is not None]
    rejected.sort(key=lambda r: (r["model_id"] or "", r["file"] or ""))
    if not ok:
        raise ImageSourceError(
            f"{images_dir}: none of the {len(items)} "
            f"{'annotations left after the filter' if pix3d is not None else 'photos'} "
            "could be used" + (f" ({len(filtered)} filtered)" if filtered else ""), rejected)

    dataset_dir = out_dir / category
    _prepare_out(dataset_dir, overwrite)
    records = _write_shards(dataset_dir, ok, spec.shards.models_per_shard)
    fields = _manifest_fields(_params(category, size, margin, source), ok, rejected, filtered,
                              pix3d is not None)
    manifest = finalize(dataset_dir, records, spec.voxels.resolution, fields)
    return ImagesSummary(dataset_dir, len(ok), manifest["counts"], rejected, filtered,
                         sum(1 for r in ok if r.info.get("pose")), time.perf_counter() - start,
                         other_category=other)
