"""Datasets of ``s3d_data`` in memory, as the trainer needs them.

A dataset directory is what ``s3d-data render`` writes (CONVENTIONS.md,
"Dataset on disk").  The manifest and the shard list come from
:mod:`s3d_data.shards`; the shards themselves are read here with
:mod:`tarfile`, decoding only the members training uses (the voxels and the
chosen views' rgb, mask and camera; never the depth EXRs), which is what
:func:`s3d_data.shards.iter_views` would give for those views.
Only the chosen views are kept: ``views_per_instance`` views per model,
drawn once from (seed, model id) so that the same run always sees the same
views, whatever else is in the dataset.  Image-only datasets (masks and K
only) load with ``voxels``, ``R``, ``t``, ``azimuth`` and ``elevation`` None.
"""

from __future__ import annotations

import contextlib
import json
import math
import tarfile
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from s3d_data import shards
from s3d_data.cameras import stable_hash
from s3d_data.crop import crop_object, margin_of_fill
from s3d_data.files import file_sha256

from .projection import at_silhouette_size


class DataError(ValueError):
    """A dataset that cannot be used for training; the message says why."""


@dataclass
class DatasetInfo:
    """What the model needs to know about a dataset (from its manifest)."""

    path: Path
    category: str
    manifest: dict
    manifest_sha256: str
    image_size: int
    distance: float | None
    fov_deg: float | None
    elevation_range: tuple | None
    n_views: int
    image_only: bool
    meanshape: np.ndarray | None
    symmetry: dict | None = None
    """The manifest's ``meanshape.symmetry`` (the category's mirror plane), or
    None where the dataset records none (image-only, or rendered before it
    was recorded)."""

    @property
    def mirror_plane(self) -> str | None:
        """``"x"``, ``"z"`` or None: the category's mirror plane."""
        return (self.symmetry or {}).get("plane")


@dataclass
class ViewSet:
    """Chosen views of one split, stacked.

    rgb (M, H, W, 3) uint8; mask (M, H, W) float32; K (M, 3, 3) float32;
    R (M, 3, 3), t (M, 3), azimuth, elevation (M,) float32 or None;
    model_index (M,) long into ``voxels`` (n_models, N, N, N) bool or None;
    model_ids: list of n_models ids; view (M,) long: the view numbers.
    """

    rgb: torch.Tensor
    mask: torch.Tensor
    K: torch.Tensor
    R: torch.Tensor | None
    t: torch.Tensor | None
    azimuth: torch.Tensor | None
    elevation: torch.Tensor | None
    model_index: torch.Tensor
    voxels: torch.Tensor | None
    model_ids: list
    view: torch.Tensor

    def __len__(self):
        return self.rgb.shape[0]

    @property
    def has_pose(self):
        return self.R is not None

    @property
    def has_voxels(self):
        return self.voxels is not None

    def batch(self, index, device="cpu", silhouette_size=None, stretch=None):
        """Tensors of the views ``index`` (long tensor) on ``device``; the
        masks box-filtered to ``silhouette_size`` and K scaled to it.
        stretch: None, or (B, 2) float, each image and mask stretched by
        (sx, sy) about the principal point with K to match
        (:func:`stretch_images`) before the box filter."""
        index = torch.as_tensor(index, dtype=torch.long)
        rgb, mask, K = self.rgb[index], self.mask[index], self.K[index]
        if stretch is not None:
            rgb, mask, K = stretch_images(rgb, mask, K, stretch)
        mask, K = at_silhouette_size(mask, K, silhouette_size or self.mask.shape[-1])
        out = {"rgb": rgb, "mask": mask, "K": K, "index": index}
        for name in ("R", "t", "azimuth", "elevation"):
            value = getattr(self, name)
            if value is not None:
                out[name] = value[index]
        if self.voxels is not None:
            out["voxels"] = self.voxels[self.model_index[index]]
        return {k: (v.to(device) if torch.is_tensor(v) and k != "index" else v)
                for k, v in out.items()}


def stretch_images(rgb, mask, K, stretch):
    """Images and masks stretched along the image's axes about the principal
    point, and the camera that makes the stretch exact.

    rgb (B, H, W, 3) uint8, mask (B, H, W) float in [0, 1], K (B, 3, 3);
    stretch (B, 2) float (sx, sy) > 0.  A pixel at u goes to
    cx + sx (u - cx) (v likewise with sy), so K' = S K, S that map (fx and fy times
    sx and sy, the principal point kept): K', R, t project the object exactly onto the
    stretched mask (the silhouette loss stays exact), while the image shows
    an object taller or wider than it is.  Bilinear; what comes from outside
    the frame repeats the border (the background).  Returns (rgb, mask, K)
    of the input's dtypes and shapes.
    """
    B, H, W = mask.shape
    s = torch.as_tensor(stretch, dtype=torch.float32)
    K = K.clone().float()
    # Normalised grid coordinates of the principal point (pixel [u, u+1)).
    c = torch.stack([2 * K[:, 0, 2] / W - 1, 2 * K[:, 1, 2] / H - 1], dim=1)     # (B, 2)
    ys = (torch.arange(H, dtype=torch.float32) + 0.5) * 2 / H - 1
    xs = (torch.arange(W, dtype=torch.float32) + 0.5) * 2 / W - 1
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    out = torch.stack([gx, gy], dim=-1)[None]                                   # (1, H, W, 2)
    src = c[:, None, None] + (out - c[:, None, None]) / s[:, None, None]
    img = torch.cat([rgb.float().permute(0, 3, 1, 2), mask.float()[:, None]], dim=1)
    warped = F.grid_sample(img, src, mode="bilinear", padding_mode="border", align_corners=False)
    rgb_out = warped[:, :3].round().clamp(0, 255).to(rgb.dtype).permute(0, 2, 3, 1).contiguous()
    mask_out = warped[:, 3].clamp(0, 1).to(mask.dtype)
    K[:, 0, 0] *= s[:, 0]
    K[:, 1, 1] *= s[:, 1]
    K[:, 0, 1] *= s[:, 0]
    return rgb_out, mask_out, K


def stretch_draw(n, max_log_aspect, rng, keep="area"):
    """(n, 2) float32 stretches (sx, sy) of aspect sy/sx = exp(a), a drawn
    uniformly in [-max_log_aspect, max_log_aspect] from ``rng`` (a
    :class:`numpy.random.Generator`).  keep: ``"area"``, (exp(-a/2),
    exp(a/2)); ``"longest"``, the longer axis kept at 1 and the other shrunk,
    (min(1, exp(-a)), min(1, exp(a))), as a mesh stretched and normalised
    again to a longest side of 1 (CONVENTIONS) would look, never leaving the
    frame."""
    a = rng.uniform(-max_log_aspect, max_log_aspect, size=n)
    if keep == "area":
        s = np.stack([np.exp(-a / 2), np.exp(a / 2)], axis=1)
    elif keep == "longest":
        s = np.minimum(1.0, np.stack([np.exp(-a), np.exp(a)], axis=1))
    else:
        raise ValueError(f"stretch_draw: keep {keep!r}")
    return torch.from_numpy(s.astype(np.float32))


def crop_views(views: ViewSet, fill: float, camera: str = "kept") -> ViewSet:
    """The views as photos reach the network: each image and mask through
    :func:`s3d_data.crop.crop_object` at ``fill`` (the crop ``s3d-predict``
    and ``s3d-data images`` make), rgb (M, H, W, 3) uint8 and mask
    (M, H, W) float32 replaced, R, t and the voxels kept.

    camera: ``"kept"`` keeps K, as ``s3d-predict`` does with a photo whose
    camera it does not know (K then no longer projects the object onto the
    cropped mask); ``"cropped"`` maps it through the crop, K' = H^-1 K with
    H the crop's output-to-image pixel map, so K', R, t project the object
    exactly onto the cropped mask (what ``[data] crop_fill`` trains with).
    Raises :class:`DataError` naming a view whose mask is empty.
    """
    if camera not in ("kept", "cropped"):
        raise ValueError(f"crop_views: camera {camera!r}")
    rgb, mask = views.rgb.numpy(), views.mask.numpy()
    out_rgb, out_mask = np.empty_like(rgb), np.empty_like(mask)
    K = views.K.clone()
    margin = margin_of_fill(fill)
    for i in range(len(rgb)):
        if not (mask[i] >= 0.5).any():
            who = views.model_ids[int(views.model_index[i])]
            raise DataError(f"view {int(views.view[i])} of {who} has an empty mask, so there "
                            "is nothing to crop around")
        out_rgb[i], out_mask[i], crop = crop_object(rgb[i], mask[i], rgb.shape[1], margin)
        if camera == "cropped":
            H = torch.tensor(crop["H"], dtype=torch.float64)
            K[i] = (torch.linalg.inv(H) @ views.K[i].double()).float()
    return replace(views, rgb=torch.from_numpy(out_rgb), mask=torch.from_numpy(out_mask), K=K)


def resolve_dataset_dir(path) -> Path:
    """The dataset directory (holding manifest.json) for ``path``: the
    directory itself, or its only sub-directory with a manifest (so
    ``s3d-train data`` works for ``s3d-data render --out data``)."""
    path = Path(path)
    if not path.exists():
        raise DataError(f"{path}: no such dataset directory")
    if not path.is_dir():
        raise DataError(f"{path}: not a directory (give the dataset directory, "
                        "e.g. data/mug)")
    if (path / "manifest.json").is_file():
        return path
    subs = sorted(p for p in path.iterdir() if (p / "manifest.json").is_file())
    if len(subs) == 1:
        return subs[0]
    if subs:
        raise DataError(f"{path} holds several datasets ({', '.join(p.name for p in subs)}); "
                        "give one of them")
    raise DataError(f"{path}: no manifest.json; is it a dataset directory made by "
                    "`s3d-data render`?")


def dataset_info(path, require_meanshape=True) -> DatasetInfo:
    """Read and check a dataset's manifest (and mean shape)."""
    path = resolve_dataset_dir(path)
    try:
        manifest = shards.read_manifest(path)
    except ValueError as e:
        raise DataError(str(e)) from None
    if not isinstance(manifest, dict):
        raise DataError(f"{path / 'manifest.json'}: not a JSON object")
    spec = manifest.get("spec") or {}
    image = spec.get("image") or {}
    camera = spec.get("camera") or {}
    image_only = bool(manifest.get("image_only", False)) or not camera.get("distance")
    if not isinstance(image.get("size"), int):
        raise DataError(f"{path / 'manifest.json'}: the spec gives no image size (spec.image.size)")
    size = image["size"]
    el = None
    if "elevation_min_deg" in camera and "elevation_max_deg" in camera:
        el = (float(camera["elevation_min_deg"]), float(camera["elevation_max_deg"]))
    meanshape = None
    ms_path = path / "meanshape.npy"
    if ms_path.is_file():
        try:
            meanshape = np.load(ms_path).astype(np.float32)
        except (OSError, ValueError) as e:
            raise DataError(f"{ms_path}: unreadable mean shape ({e})") from None
        if meanshape.ndim != 3 or len(set(meanshape.shape)) != 1:
            raise DataError(f"{ms_path}: expected an (N, N, N) grid, got {meanshape.shape}")
        if not np.isfinite(meanshape).all() or meanshape.min() < 0 or meanshape.max() > 1:
            raise DataError(f"{ms_path}: values must be finite and in [0, 1]")
    elif require_meanshape and not image_only:
        raise DataError(f"{path}: no meanshape.npy (run `s3d-data meanshape {path}`)")
    return DatasetInfo(
        path=path, category=str(manifest.get("category", spec.get("category", path.name))),
        manifest=manifest, manifest_sha256=file_sha256(path / "manifest.json"), image_size=size,
        distance=float(camera["distance"]) if camera.get("distance") else None,
        fov_deg=float(camera["fov_deg"]) if camera.get("fov_deg") else None,
        elevation_range=el, n_views=int(camera.get("n_views", 1) or 1),
        image_only=image_only, meanshape=meanshape,
        symmetry=(manifest.get("meanshape") or {}).get("symmetry"))


def choose_views(available, k, seed, model_id):
    """``k`` of the view numbers ``available``, drawn from (seed, model id)
    alone (so a model keeps its views whatever else is loaded)."""
    h = stable_hash(model_id)
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, int(seed) >> 32, h & 0xFFFFFFFF, h >> 32])
    available = sorted(available)
    pick = rng.permutation(len(available))[:k]
    return sorted(available[i] for i in pick)


def _split_index(info: DatasetInfo, split, stack):
    """Member headers of the split's shards, without reading any data:
    {model_id: (tarfile, {field: TarInfo})}.  Keys and fields as CONVENTIONS
    ("Dataset on disk"): member ``<model_id>.<field>``, the key has no dots."""
    try:
        paths = shards.shard_paths(info.path, split)
    except ValueError as e:  # DatasetError
        raise DataError(str(e)) from None
    index: dict[str, tuple] = {}
    for path in paths:
        try:
            tar = stack.enter_context(tarfile.open(path, "r:"))
            for member in tar:
                if not member.isfile():
                    continue
                key, _, fld = member.name.partition(".")
                if not fld:
                    continue
                entry = index.setdefault(key, (tar, {}))
                if entry[0] is not tar:
                    raise DataError(f"{path}: model {key} is also in another shard")
                entry[1][fld] = member
        except (OSError, tarfile.TarError) as e:
            raise DataError(f"{path}: cannot read shard ({e})") from None
    return index


def _read(tar, member):
    try:
        return tar.extractfile(member).read()
    except (OSError, tarfile.TarError) as e:
        raise DataError(f"{tar.name}: cannot read {member.name} ({e})") from None


def _decode(what, fn, data):
    try:
        return fn(data)
    except Exception as e:  # PIL, numpy and json raise many types
        raise DataError(f"{what}: cannot decode ({e})") from None


def _view_numbers(fields):
    """The views of a sample: numbers VV with a ``VV.rgb.png`` member."""
    out = []
    for f in fields:
        head, _, rest = f.partition(".")
        if rest == "rgb.png" and head.isdigit():
            out.append(int(head))
    return sorted(out)


def load_voxels(info: DatasetInfo, split) -> np.ndarray | None:
    """(M, N, N, N) bool: the voxels of every model of ``split``, by model id,
    indexed [x, y, z] (no view is decoded); None for a dataset with masks only.
    Raises :class:`DataError` as :func:`load_views`."""
    out = []
    with contextlib.ExitStack() as stack:
        index = _split_index(info, split, stack)
        if not index:
            raise DataError(f"{info.path}: the {split} split is empty")
        for mid in sorted(index):
            tar, fields = index[mid]
            if "voxels.npy" not in fields:
                return None
            out.append(np.array(_decode(f"{mid} voxels.npy", shards.decode_npy,
                                        _read(tar, fields["voxels.npy"])), dtype=bool))
    return np.stack(out)


def load_views(info: DatasetInfo, split, views_per_instance=1, seed=0, max_models=0,
               progress=None) -> ViewSet:
    """The chosen views of ``split`` (``train``/``val``/``test``) in memory.

    Reads the shards listed in the manifest for ``split`` with :mod:`tarfile`
    and decodes only what training uses: ``voxels.npy`` and, of the chosen
    views, ``VV.rgb.png``, ``VV.mask.png`` and ``VV.camera.json`` (depth
    EXRs and the other views are never decoded).
    max_models: keep only the first this many models (by id); 0 = all.
    progress: optional callable(n_models_read) for a progress display.
    Raises :class:`DataError` when the split is empty or the views disagree
    with the manifest (image size, voxel size).
    """
    rgb, mask, K, R, t, az, el, midx, vox, vnum = [], [], [], [], [], [], [], [], [], []
    has_pose = has_vox = True
    n = info.meanshape.shape[0] if info.meanshape is not None else None
    with contextlib.ExitStack() as stack:
        index = _split_index(info, split, stack)
        ids = sorted(index)
        if max_models:
            ids = ids[:max_models]
        if not ids:
            raise DataError(f"{info.path}: the {split} split is empty")
        for m, mid in enumerate(ids):
            tar, fields = index[mid]
            if progress:
                progress(m + 1)
            available = _view_numbers(fields)
            if not available:
                raise DataError(f"{mid}: no views (no VV.rgb.png members)")
            chosen = choose_views(available, min(views_per_instance, len(available)), seed, mid)
            if "voxels.npy" in fields:
                voxels = _decode(f"{mid} voxels.npy", shards.decode_npy,
                                 _read(tar, fields["voxels.npy"]))
                if n is not None and voxels.shape != (n, n, n):
                    raise DataError(f"{mid}: voxels are {voxels.shape} but the mean shape is "
                                    f"{(n, n, n)}")
                vox.append(torch.from_numpy(np.array(voxels, dtype=bool)))
            else:
                has_vox = False
            for v in chosen:
                p = f"{v:02d}."
                if p + "mask.png" not in fields or p + "camera.json" not in fields:
                    raise DataError(f"{mid} view {v}: needs rgb, mask and K")
                image = _decode(f"{mid} {p}rgb.png", shards.decode_png,
                                _read(tar, fields[p + "rgb.png"]))
                m8 = _decode(f"{mid} {p}mask.png", shards.decode_png,
                             _read(tar, fields[p + "mask.png"]))
                cam = _decode(f"{mid} {p}camera.json", json.loads,
                              _read(tar, fields[p + "camera.json"]))
                if "K" not in cam:
                    raise DataError(f"{mid} view {v}: needs rgb, mask and K")
                if image.ndim != 3 or image.shape[:2] != (info.image_size, info.image_size):
                    raise DataError(f"{mid} view {v}: image is {image.shape[:2]}, the manifest "
                                    f"says {info.image_size}")
                if m8.ndim == 3:  # a mask saved with colour channels
                    m8 = m8[..., 0]
                rgb.append(torch.from_numpy(np.array(image[..., :3], dtype=np.uint8)))
                mask.append(torch.from_numpy(m8.astype(np.float32) / 255.0))
                K.append(torch.tensor(cam["K"], dtype=torch.float32))
                if "R" in cam and "t" in cam and "azimuth_deg" in cam:
                    R.append(torch.tensor(cam["R"], dtype=torch.float32))
                    t.append(torch.tensor(cam["t"], dtype=torch.float32))
                    az.append(float(cam["azimuth_deg"]))
                    el.append(float(cam["elevation_deg"]))
                else:
                    has_pose = False
                midx.append(m)
                vnum.append(v)
    return ViewSet(
        rgb=torch.stack(rgb), mask=torch.stack(mask), K=torch.stack(K),
        R=torch.stack(R) if has_pose else None, t=torch.stack(t) if has_pose else None,
        azimuth=torch.tensor(az, dtype=torch.float32) if has_pose else None,
        elevation=torch.tensor(el, dtype=torch.float32) if has_pose else None,
        model_index=torch.tensor(midx, dtype=torch.long),
        voxels=torch.stack(vox) if has_vox and vox else None,
        model_ids=ids, view=torch.tensor(vnum, dtype=torch.long))


class EpochSampler:
    """Batches of view indices: a fresh permutation every epoch from its own
    generator.  Its whole state (generator, permutation, position) is
    saved in checkpoints, so a resumed run draws the same batches."""

    def __init__(self, n, batch_size, seed):
        self.n, self.batch_size = int(n), int(batch_size)
        self.gen = torch.Generator().manual_seed(int(seed))
        self.perm = torch.randperm(self.n, generator=self.gen)
        self.pos = 0

    def next(self):
        """Indices (batch_size,) long; wraps into a new epoch as needed (a
        batch larger than the set repeats views)."""
        out = []
        need = self.batch_size
        while need:
            if self.pos >= self.n:
                self.perm = torch.randperm(self.n, generator=self.gen)
                self.pos = 0
            take = self.perm[self.pos:self.pos + need]
            self.pos += len(take)
            need -= len(take)
            out.append(take)
        return torch.cat(out)

    def state_dict(self):
        return {"gen": self.gen.get_state(), "perm": self.perm.clone(), "pos": self.pos,
                "n": self.n}

    def load_state_dict(self, state):
        if int(state["n"]) != self.n:
            raise DataError(f"the checkpoint's sampler covers {state['n']} views but the "
                            f"training set now has {self.n}; the dataset changed")
        self.gen.set_state(state["gen"])
        self.perm = state["perm"].clone()
        self.pos = int(state["pos"])


def batches(n, batch_size):
    """Consecutive index ranges covering 0..n-1."""
    for start in range(0, n, batch_size):
        yield torch.arange(start, min(n, start + batch_size))


def ceil_div(a, b):
    return int(math.ceil(a / b))
