"""The dataset format: WebDataset-style tar shards, the manifest, and the
reader.

Layout and fields are fixed by CONVENTIONS.md.  Writers validate what they
are given (dtype, shape, range) and raise ``ValueError`` naming the field and
the value; shards and the manifest are written atomically
(:func:`s3d_data.files.atomic_write_bytes`), so a dataset directory never
holds a half-written file under its final name.  Encoding is deterministic:
the same arrays give the same bytes.
"""

from __future__ import annotations

import hashlib
import io
import json
import tarfile
from pathlib import Path

import numpy as np
import OpenEXR
from PIL import Image

from .files import atomic_write_bytes, png_bytes

FORMAT = "s3d-dataset/2"
"""The manifest's ``format`` (docs/FORMAT.md, Changes)."""
MANIFEST = "manifest.json"
SHARD_DIR = "shards"
SPLITS = ("train", "val", "test")


class DatasetError(ValueError):
    """A dataset directory or file that cannot be read; the message says why."""


# ---------------------------------------------------------------- encoding

def _check(name, arr, dtype, shape=None, lo=None, hi=None):
    arr = np.asarray(arr)
    if arr.dtype != dtype:
        raise ValueError(f"{name}: expected dtype {np.dtype(dtype)}, got {arr.dtype}")
    if shape is not None and (arr.ndim != len(shape) or any(s is not None and s != a
                                                            for s, a in zip(shape, arr.shape))):
        raise ValueError(f"{name}: expected shape {shape}, got {arr.shape}")
    if arr.dtype.kind == "f" and not np.isfinite(arr).all():
        raise ValueError(f"{name}: contains NaN or infinite values")
    if lo is not None and arr.size and arr.min() < lo:
        raise ValueError(f"{name}: values must be >= {lo}, got min {arr.min()}")
    if hi is not None and arr.size and arr.max() > hi:
        raise ValueError(f"{name}: values must be <= {hi}, got max {arr.max()}")
    return arr


def encode_png(image):
    """PNG bytes of an (H, W) or (H, W, 3) uint8 array (as every PNG we write)."""
    return png_bytes(image)


def decode_png(data):
    return np.asarray(Image.open(io.BytesIO(data)))


def encode_exr(depth):
    """Single-channel (``Z``) float32 ZIP-compressed EXR bytes of (H, W) depth."""
    buf = io.BytesIO()
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(header, {"Z": np.ascontiguousarray(depth, dtype=np.float32)}).write(buf)
    return buf.getvalue()


def decode_exr(data):
    channels = OpenEXR.File(io.BytesIO(data)).channels()
    name = "Z" if "Z" in channels else next(iter(channels))
    return np.asarray(channels[name].pixels, dtype=np.float32)


def encode_npy(array):
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(array), allow_pickle=False)
    return buf.getvalue()


def decode_npy(data):
    return np.load(io.BytesIO(data), allow_pickle=False)


def encode_json(obj):
    return (json.dumps(obj, indent=1, sort_keys=True) + "\n").encode()


def encode_sample(model_id, voxels, views, meta):
    """The files of one shard sample (one model).

    model_id: key, no dots or slashes.
    voxels: (N, N, N) bool, indexed [x, y, z]; None for an image-only sample
    (no ``voxels.npy``).
    views: list of dicts with rgb (H, W, 3) uint8, mask (H, W) float32 in [0, 1],
    depth (H, W) float32 >= 0, azimuth_deg, elevation_deg (float), K (3, 3),
    R (3, 3), t (3,).  rgb, mask and K are required; depth, the angles (both
    or neither) and R, t (both or neither) may be missing or None, and are
    then left out (image-only datasets: ``camera.json`` holds K only).
    meta: JSON-able dict stored as ``meta.json``.
    Returns {member name: bytes}, names ``<model_id>.<field>``.
    """
    if not model_id or any(c in model_id for c in "./\\") or model_id != model_id.strip():
        raise ValueError(f"model id {model_id!r}: must be non-empty, without dots, slashes or spaces at the ends")
    files = {}
    if voxels is not None:
        voxels = _check("voxels", voxels, bool, (None, None, None))
        files["voxels.npy"] = encode_npy(voxels)
    files["meta.json"] = encode_json(meta)
    if len(views) > 100:
        raise ValueError(f"views: at most 100 per model, got {len(views)}")
    for v, view in enumerate(views):
        rgb = _check(f"view {v} rgb", view["rgb"], np.uint8, (None, None, 3))
        h, w = rgb.shape[:2]
        mask = _check(f"view {v} mask", view["mask"], np.float32, (h, w), 0.0, 1.0)
        depth = view.get("depth")
        if depth is not None:
            depth = _check(f"view {v} depth", depth, np.float32, (h, w), 0.0)
        camera = {}
        for a, b in (("azimuth_deg", "elevation_deg"), ("R", "t")):
            if (view.get(a) is None) != (view.get(b) is None):
                raise ValueError(f"view {v}: {a} and {b} go together (give both or neither)")
        if view.get("azimuth_deg") is not None:
            camera["azimuth_deg"] = float(view["azimuth_deg"])
            camera["elevation_deg"] = float(view["elevation_deg"])
        camera["K"] = _check(f"view {v} K", np.asarray(view["K"], dtype=np.float64), np.float64, (3, 3)).tolist()
        if view.get("R") is not None:
            camera["R"] = _check(f"view {v} R", np.asarray(view["R"], dtype=np.float64), np.float64, (3, 3)).tolist()
            camera["t"] = _check(f"view {v} t", np.asarray(view["t"], dtype=np.float64), np.float64, (3,)).tolist()
        files[f"{v:02d}.rgb.png"] = encode_png(rgb)
        files[f"{v:02d}.mask.png"] = encode_png(np.rint(mask * 255).astype(np.uint8))
        if depth is not None:
            files[f"{v:02d}.depth.exr"] = encode_exr(depth)
        files[f"{v:02d}.camera.json"] = encode_json(camera)
    return {f"{model_id}.{name}": data for name, data in files.items()}


# ---------------------------------------------------------------- writing

def write_shard(path, samples):
    """Write a tar shard atomically and return its sha256 (hex).

    samples: iterable of {member name: bytes} dicts (see :func:`encode_sample`),
    written in order with fixed metadata (mtime 0, mode 0644, owner 0) so the
    same samples always give the same bytes.
    """
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.PAX_FORMAT) as tar:
        for files in samples:
            for name, data in files.items():
                info = tarfile.TarInfo(name)
                info.size = len(data)
                info.mtime = 0
                info.mode = 0o644
                info.uid = info.gid = 0
                info.uname = info.gname = ""
                tar.addfile(info, io.BytesIO(data))
    blob = buf.getvalue()
    atomic_write_bytes(path, blob)
    return hashlib.sha256(blob).hexdigest()


def write_manifest(dataset_dir, manifest):
    atomic_write_bytes(Path(dataset_dir) / MANIFEST, encode_json(manifest))


def shard_name(split, index):
    return f"{split}-{index:05d}.tar"


# ---------------------------------------------------------------- reading

def read_manifest(dataset_dir):
    """The dataset's manifest as a dict; :class:`DatasetError` if absent or broken."""
    path = Path(dataset_dir) / MANIFEST
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise DatasetError(f"{path}: no manifest; is {dataset_dir} a dataset directory "
                           "(made by `s3d-data render`)?") from None
    except (OSError, json.JSONDecodeError) as e:
        raise DatasetError(f"{path}: unreadable manifest ({e})") from None


def iter_members(tar_path):
    """Yield (key, {field: bytes}) per sample, in file order."""
    try:
        tar = tarfile.open(tar_path, "r")
    except (OSError, tarfile.TarError) as e:
        raise DatasetError(f"{tar_path}: cannot open shard ({e})") from None
    with tar:
        key, fields = None, {}
        for member in tar:
            if not member.isfile():
                continue
            k, _, fld = member.name.partition(".")
            if k != key:
                if key is not None:
                    yield key, fields
                key, fields = k, {}
            fields[fld] = tar.extractfile(member).read()
        if key is not None:
            yield key, fields


def decode_sample(key, fields):
    """Arrays of one sample: dict with model_id, meta, voxels (or None) and
    ``views``, a list of per-view dicts (rgb, mask, depth, camera fields)."""
    meta = json.loads(fields["meta.json"]) if "meta.json" in fields else {}
    voxels = decode_npy(fields["voxels.npy"]).astype(bool) if "voxels.npy" in fields else None
    n_views = len({f.split(".")[0] for f in fields if f[:2].isdigit()})
    views = []
    for v in range(n_views):
        p = f"{v:02d}."
        cam = json.loads(fields[p + "camera.json"]) if p + "camera.json" in fields else {}
        rgb = decode_png(fields[p + "rgb.png"]) if p + "rgb.png" in fields else None
        mask = (decode_png(fields[p + "mask.png"]).astype(np.float32) / 255.0
                if p + "mask.png" in fields else None)
        depth = decode_exr(fields[p + "depth.exr"]) if p + "depth.exr" in fields else None
        views.append({
            "view": v, "rgb": rgb, "mask": mask, "depth": depth,
            "azimuth": cam.get("azimuth_deg"), "elevation": cam.get("elevation_deg"),
            "K": np.asarray(cam["K"], dtype=np.float64) if "K" in cam else None,
            "R": np.asarray(cam["R"], dtype=np.float64) if "R" in cam else None,
            "t": np.asarray(cam["t"], dtype=np.float64) if "t" in cam else None,
        })
    return {"model_id": key, "meta": meta, "voxels": voxels, "views": views}


def shard_paths(dataset_dir, split=None):
    """Shard paths listed in the manifest, optionally of one split, in order."""
    dataset_dir = Path(dataset_dir)
    manifest = read_manifest(dataset_dir)
    paths = []
    for entry in manifest.get("shards", []):
        if split is None or entry["split"] == split:
            path = dataset_dir / entry["path"]
            if not path.is_file():
                raise DatasetError(f"{path}: listed in the manifest but missing")
            paths.append(path)
    return paths


def iter_samples(dataset_dir, split=None):
    """Yield one decoded sample per model (see :func:`decode_sample`), with
    ``category`` and ``split`` added from the meta/manifest."""
    manifest = read_manifest(dataset_dir)
    for path in shard_paths(dataset_dir, split):
        shard_split = path.name.rsplit("-", 1)[0]
        for key, fields in iter_members(path):
            sample = decode_sample(key, fields)
            sample["category"] = sample["meta"].get("category", manifest.get("category"))
            sample["split"] = sample["meta"].get("split", shard_split)
            yield sample


def iter_views(dataset_dir, split=None):
    """Yield one dict per view of the dataset (CONVENTIONS: reader API).

    Keys: model_id, category, split, view, rgb (H, W, 3) uint8, mask (H, W)
    float32 in [0, 1], depth (H, W) float32, azimuth, elevation (degrees), K,
    R (3, 3), t (3,) float64, voxels ((N, N, N) bool, shared by the views of a
    model).  Absent fields (image-only datasets) are None.
    """
    for sample in iter_samples(dataset_dir, split):
        for view in sample["views"]:
            yield {"model_id": sample["model_id"], "category": sample["category"],
                   "split": sample["split"], "voxels": sample["voxels"], **view}
