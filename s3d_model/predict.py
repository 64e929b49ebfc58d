"""``s3d-predict``: shape and viewpoint of the object in an image.

Input: a rendered view at the network's size (64 x 64, used as is), or a
photo of any size with a mask of the object (a separate image of the same
size, the photo's alpha channel, or ``auto``: :func:`auto_mask`, for an
object on a plain background).  A folder of photos (and one of masks) is
predicted image by image: a bad pair is reported by name and the rest
complete.  From Python: ``load_predictor(run).predict(rgb, mask)``.  With a
mask the image goes through :func:`s3d_data.crop.crop_object`, the crop
``s3d-data images`` makes for fine-tuning: composited onto white (the renders'
background), cropped to a square around the mask's bounding box so that the
object fills ``fill`` of the side (the paper's way of cancelling the
translation of real images; ``fill`` defaults to the run's
:func:`s3d_model.evaluate.input_fill`: its ``[data] crop_fill`` when it
trained on crops, else how much of a rendered view its mean shape fills) and
resampled to the network's input.

Output directory::

    voxels.npy    (N, N, N) float32 occupancy, before thresholding
    mesh.obj      marching-cubes surface at the threshold (object frame, y up)
    mesh.ply      the same mesh (ASCII PLY)
    points.ply    points sampled uniformly on that surface; with --size-m in
                  metres (the object's longest side = size_m), else normalised
                  units (longest side 1); the meshes use the same units
    pose.json     azimuth, elevation (degrees), R (OpenCV, x_cam = R x_obj + t),
                  t, K, the hypotheses, threshold, units, fit_steps (the
                  steps of the shape's fit to the mask; 0 without a mask),
                  fit_stretch (the shape's stretch along x, y, z: the
                  fit's, ``[model] fit_scale_lr``, from the network's,
                  ``stretch_head``; null without either),
                  fit_stretch_axes (``xyz``, or ``width``: x and z tied)
                  and network_stretch (the network's; null without a head)
    preview.png   input | network input | surface from the predicted view, +90, +180 deg

The camera (K from the field of view, the distance), the mean shape and
the test-time pose choice and fit of the shape to the mask (``[model]
fit_steps``) come from the run record in the checkpoint
(:mod:`s3d_model.run`), so a run predicts the same wherever it is copied.
The threshold is ``--threshold``, else the one ``s3d-eval`` chose on val
and stored with the run (``RUN_DIR/threshold.json``), else 0.5.  Every
input is read and checked before anything is written; each output
directory is written under a temporary name and renamed, so it is either
complete or absent.
"""

from __future__ import annotations

import io
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image, UnidentifiedImageError
from scipy import ndimage
from tqdm import tqdm

from s3d_data.crop import crop_object, margin_of_fill
from s3d_data.files import atomic_write_bytes, png_bytes, staged_dir

from . import metrics as E
from . import viz
from .evaluate import (EvalError, device_of, input_fill, input_intrinsics, open_run,
                       override_test_time)
from .run import RunRecord

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
MASK_MARKS = (".mask", "_mask", "-mask")
DEFAULT_POINTS = 4096
DEFAULT_THRESHOLD = 0.5
"""The voxel threshold of a run that s3d-eval has not evaluated."""


class PredictError(ValueError):
    """Input that cannot be predicted from; the message says why."""


@dataclass
class Predictor:
    """A run ready to predict: its network, its record and the choices of
    this prediction (threshold, crop fill)."""

    model: object
    record: RunRecord
    step: int
    run_dir: Path
    device: object
    threshold: float
    threshold_source: str
    fill: float
    K: np.ndarray
    """(3, 3) intrinsics assumed for the network's input image, which the
    re-projection pose choice projects through
    (:func:`s3d_model.evaluate.input_intrinsics` at ``fill``)."""

    @property
    def image_size(self) -> int:
        return self.record.camera.image_size

    @property
    def distance(self) -> float:
        return self.record.camera.distance

    def predict(self, rgb, mask=None, size_m=None, n_points=DEFAULT_POINTS, seed=0) -> dict:
        """Shape and viewpoint of one image, as ``s3d-predict`` writes them.

        rgb: (H, W, 3) uint8, any size (a photo needs a mask; a square
        rendered view may go in without one); mask: (H, W) float in [0, 1],
        ``"auto"`` (:func:`auto_mask`, an object on a plain background) or
        None.  Returns {"occupancy": (N, N, N) float32 indexed [x, y, z],
        "vertices": (V, 3), "faces": (F, 3), "points": (n_points, 3) (metres
        with ``size_m``, else normalised units), "pose": the dict of
        pose.json, "network_input": (S, S, 3) uint8}.
        """
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise PredictError(f"rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
        if isinstance(mask, str):
            if mask != "auto":
                raise PredictError(f"mask {mask!r}: give an array, 'auto' or None")
            mask = auto_mask(rgb)
        elif mask is not None:
            mask = np.clip(np.asarray(mask, dtype=np.float32), 0.0, 1.0)
            if mask.shape != rgb.shape[:2]:
                raise PredictError(f"the mask is {mask.shape} but the image {rgb.shape[:2]}")
            if not (mask > 0.5).any():
                raise PredictError("the mask is empty (no pixel above 0.5)")
        net, net_mask, info = prepare_input(rgb, mask, self.image_size, self.fill)
        res = run_network(self, net[None], None if net_mask is None else net_mask[None])[0]
        out = prediction_of(res, self, info, size_m, n_points, seed)
        out["network_input"] = net
        return out


# --------------------------------------------------------------------------- run

def load_predictor(run_dir, device="auto", threshold=None, fill=None, fit=None) -> Predictor:
    """The run ``run_dir`` (or its checkpoint file) ready to predict; fit:
    the test-time fit of another config (a preset or TOML file, its
    ``[model] fit_*`` keys) or ``"none"``, instead of the run's own (None)."""
    try:
        dev = device_of(device)
        ckpt, record, model = open_run(run_dir, dev)
        override_test_time(model, record, run_dir, fit=fit)
    except EvalError as e:
        raise PredictError(str(e)) from None
    if threshold is not None:
        th, src = float(threshold), "--threshold"
    elif record.threshold is not None:
        th, src = record.threshold, "s3d-eval (chosen on val)"
    else:
        th, src = DEFAULT_THRESHOLD, "default"
    if fill is None:
        fill = input_fill(model, record)
    return Predictor(model=model, record=record, step=int(ckpt["step"]), run_dir=Path(run_dir),
                     device=dev, threshold=th, threshold_source=src, fill=float(fill),
                     K=input_intrinsics(model, record, fill))


# --------------------------------------------------------------------------- input

def _read(path, what, convert):
    """``convert`` (PIL image -> arrays) of the image file ``path``;
    :class:`PredictError` naming ``what`` for a missing or unreadable file."""
    path = Path(path)
    if not path.is_file():
        raise PredictError(f"{path}: no such {what} file")
    try:
        with Image.open(path) as im:
            im.load()
            return convert(im)
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as e:
        raise PredictError(f"{path}: cannot read the {what} ({e})") from None


def _rgb_and_alpha(im):
    has_alpha = im.mode in ("RGBA", "LA", "PA") or (im.mode == "P" and "transparency" in im.info)
    rgb = np.asarray(im.convert("RGB"), dtype=np.uint8)
    alpha = None
    if has_alpha:
        a = np.asarray(im.convert("RGBA"), dtype=np.uint8)[..., 3]
        if a.min() < 255:
            alpha = a.astype(np.float32) / 255.0
    return rgb, alpha


def read_image(path):
    """(rgb (H, W, 3) uint8, alpha (H, W) float32 in [0, 1] or None)."""
    rgb, alpha = _read(path, "image", _rgb_and_alpha)
    if rgb.shape[0] < 2 or rgb.shape[1] < 2:
        raise PredictError(f"{path}: the image is only {rgb.shape[1]}x{rgb.shape[0]} pixels")
    return rgb, alpha


def _mask_values(im):
    if im.mode in ("RGBA", "LA") and np.asarray(im.getchannel("A")).min() < 255:
        return np.asarray(im.getchannel("A"), dtype=np.float32) / 255.0
    if im.mode in ("I", "I;16", "F"):
        m = np.asarray(im, dtype=np.float32)
        return m / max(float(m.max()), 1.0) if m.max() > 1 else m
    return np.asarray(im.convert("L"), dtype=np.float32) / 255.0


def read_mask(path, shape):
    """Mask (H, W) float32 in [0, 1] of an image of ``shape`` (H, W)."""
    m = _read(path, "mask", _mask_values)
    if m.shape != tuple(shape):
        raise PredictError(f"{path}: the mask is {m.shape[1]}x{m.shape[0]} but the image is "
                           f"{shape[1]}x{shape[0]}; they must be the same size")
    if not (m > 0.5).any():
        raise PredictError(f"{path}: the mask is empty (no pixel above 0.5)")
    return np.clip(m, 0.0, 1.0)


def _resize(img, size):
    """A square uint8 image resized to size x size (box-filtered when shrinking)."""
    im = Image.fromarray(img)
    method = Image.BOX if im.width >= size else Image.BICUBIC
    return np.asarray(im.resize((size, size), method))


AUTO_BORDER = 0.04
"""``--mask auto``: the share of each image side whose outer strip is the
background sample."""
AUTO_PLAIN_MAX = 0.06
"""``--mask auto`` refuses a border whose colours spread more than this (the
90th percentile of their distance to the border's median colour, RGB in
[0, 1]): not a plain background."""
AUTO_MIN_DISTANCE = 0.12
"""The least colour distance from the background that counts as object."""


def auto_mask(rgb) -> np.ndarray:
    """Mask of an object on a plain background, from a colour model of the
    image's border: the border strip (``AUTO_BORDER`` of each side) gives the
    background's median colour c and spread d90 (the 90th percentile of
    |x - c| over the strip); a pixel is object where |x - c| > max(3 d90,
    ``AUTO_MIN_DISTANCE``).  The largest connected part, holes filled, is
    the mask.

    rgb: (H, W, 3) uint8.  Returns (H, W) float32 in {0, 1}.  Raises
    :class:`PredictError` where the border is not plain (d90 >
    ``AUTO_PLAIN_MAX``) or nothing stands out from it.
    """
    x = np.asarray(rgb, dtype=np.float32) / 255.0
    H, W = x.shape[:2]
    b = max(1, int(round(AUTO_BORDER * min(H, W))))
    strip = np.concatenate([x[:b].reshape(-1, 3), x[-b:].reshape(-1, 3),
                            x[:, :b].reshape(-1, 3), x[:, -b:].reshape(-1, 3)])
    c = np.median(strip, axis=0)
    d90 = float(np.percentile(np.linalg.norm(strip - c, axis=1), 90))
    if d90 > AUTO_PLAIN_MAX:
        raise PredictError(f"--mask auto: the image's border is not a plain background (its "
                           f"colours spread {d90:.2f} > {AUTO_PLAIN_MAX}); give a mask image "
                           f"(--mask FILE or a folder of masks)")
    fg = np.linalg.norm(x - c, axis=2) > max(3.0 * d90, AUTO_MIN_DISTANCE)
    labels, n = ndimage.label(fg)
    if n == 0:
        raise PredictError("--mask auto: nothing in the image stands out from its border's "
                           "colour; give a mask image")
    sizes = ndimage.sum(fg, labels, index=np.arange(1, n + 1))
    part = labels == (1 + int(np.argmax(sizes)))
    return ndimage.binary_fill_holes(part).astype(np.float32)


def prepare_input(rgb, mask, size, fill=None):
    """(network input (size, size, 3) uint8, its mask (size, size) float32
    or None, how it was made (dict)).

    rgb (H, W, 3) uint8; mask (H, W) in [0, 1] or None.
    Without a mask the image must be square (a rendered view; resized if it
    is not ``size``).  With one: :func:`s3d_data.crop.crop_object`, the crop
    ``s3d-data images`` makes (background to white, square crop centred on
    the mask's bounding box, which fills ``fill`` of its side, white beyond
    the image, resampled to ``size``).
    """
    H, W = rgb.shape[:2]
    if mask is None:
        if H != W:
            raise PredictError(f"the image is {W}x{H}: a photo needs --mask MASK (or an alpha "
                               f"channel); only a square rendered view can go in as it is")
        out = rgb if H == size else _resize(rgb, size)
        return out, None, {"mode": "as-is" if H == size else "resized", "size": [W, H]}
    if fill is None:
        raise ValueError("prepare_input: a photo with a mask needs the crop's fill")
    if not 0.05 <= fill <= 1.0:
        raise PredictError(f"--fill {fill}: must be between 0.05 and 1")
    net, net_mask, crop = crop_object(rgb, mask.astype(np.float32), size, margin_of_fill(fill))
    (u, v), side = crop["origin"], crop["side"]
    return net, net_mask, {"mode": "cropped", "size": [W, H], "bbox_xyxy": crop["bbox"],
                           "crop_xywh": [u, v, side, side], "fill": float(fill)}


def _is_mask_name(p: Path):
    stem = p.name[: -len(p.suffix)] if p.suffix else p.name
    return any(stem.endswith(m) for m in MASK_MARKS)


def _mask_candidates(image: Path, mask_dir: Path):
    stem = image.name[: -len(image.suffix)]
    bases = [stem] + ([stem[:-4]] if stem.endswith(".rgb") else [])
    names = []
    for b in bases:
        names += [b + mark for mark in MASK_MARKS]
    if mask_dir != image.parent:
        names = [stem] + names
    for name in names:
        for ext in IMAGE_EXTS:
            p = mask_dir / (name + ext)
            if p.is_file() and p != image:
                return p
    return None


@dataclass(frozen=True)
class NoMask:
    """The mask of an image that a given masks folder does not have."""

    folder: Path


def collect_inputs(image, mask=None):
    """[(image path, its mask)] for a file or a folder of images; a mask is
    a path, ``"auto"`` (:func:`auto_mask`), :class:`NoMask` (a masks folder
    was given but holds none for the image) or None (none asked for).

    A folder: every image in it (sorted) that is not itself a mask
    (``*.mask.*``, ``*_mask.*``, ``*-mask.*``); each image's mask is
    ``<stem>.mask.png`` (or ``_mask``, ``-mask``, any image extension) beside
    it, or in the folder ``--mask`` (also plain ``<stem>.<ext>`` there).
    """
    image = Path(image)
    auto = mask is not None and str(mask) == "auto"
    if image.is_dir():
        if mask is not None and not auto and not Path(mask).is_dir():
            raise PredictError(f"{mask}: with a folder of images, --mask must be a folder of "
                               "masks (or auto)")
        files = sorted(p for p in image.iterdir()
                       if p.is_file() and p.suffix.lower() in IMAGE_EXTS and not _is_mask_name(p))
        if not files:
            raise PredictError(f"{image}: no images ({', '.join(IMAGE_EXTS)}) in the folder")
        if auto:
            return [(p, "auto") for p in files]
        if mask is None:
            return [(p, _mask_candidates(p, image)) for p in files]
        return [(p, _mask_candidates(p, Path(mask)) or NoMask(Path(mask))) for p in files]
    if not image.exists():
        raise PredictError(f"{image}: no such image file")
    if auto:
        return [(image, "auto")]
    if mask is not None and Path(mask).is_dir():
        raise PredictError(f"{mask}: is a folder; give the mask image of {image.name}")
    return [(image, Path(mask) if mask is not None else None)]


def load_input(image, mask, predictor: Predictor):
    """(network input, its mask or None, original rgb, preparation info) of
    an image and its mask (as :func:`collect_inputs` gives them)."""
    rgb, alpha = read_image(image)
    if isinstance(mask, NoMask):
        raise PredictError(f"{image}: no mask in {mask.folder} (looked for "
                           f"{Path(image).stem}{{,{','.join(MASK_MARKS)}}}.png and the other "
                           f"image extensions)")
    if mask == "auto":
        try:
            m = auto_mask(rgb)
        except PredictError as e:
            raise PredictError(f"{image}: {e}") from None
    else:
        m = read_mask(mask, rgb.shape[:2]) if mask is not None else alpha
    if m is not None and mask is None and not (m > 0.5).any():
        raise PredictError(f"{image}: the alpha channel (used as the mask) is empty")
    try:
        net, net_mask, info = prepare_input(rgb, m, predictor.image_size, predictor.fill)
    except PredictError as e:
        raise PredictError(f"{image}: {e}") from None
    info.update(image=str(image), mask="auto (border colour)" if mask == "auto" else
                str(mask) if mask is not None else
                ("alpha channel" if m is not None else None))
    return net, net_mask, rgb, info


# --------------------------------------------------------------------------- prediction

def run_network(predictor: Predictor, net_rgb, net_mask=None):
    """Predictions for inputs (B, S, S, 3) uint8 (and their masks (B, S, S),
    which let a run with ``pose_select = "silhouette"`` choose the pose by
    re-projection): list of dicts."""
    model, dev, record = predictor.model, predictor.device, predictor.record
    x = torch.from_numpy(np.array(net_rgb, dtype=np.uint8)).to(dev)
    mask = K = None
    if net_mask is not None:
        mask = torch.from_numpy(np.array(net_mask, dtype=np.float32)).to(dev)
        K = torch.as_tensor(predictor.K, dtype=torch.float32, device=dev).expand(len(x), 3, 3)
    with torch.no_grad():
        out = model.infer(x, mask, K, predictor.distance, record.silhouette_size,
                          record.depth_samples)
    sel, hyp = out.pose(), out.hypotheses
    V = out.voxels.cpu().numpy()
    probs = (torch.softmax(hyp["logits"], -1).cpu().numpy() if hyp["logits"] is not None
             else np.ones((len(V), 1)))
    results = []
    for i in range(len(V)):
        hyps = [{"azimuth_deg": float(hyp["azimuth"][i, h]),
                 "elevation_deg": float(hyp["elevation"][i, h]),
                 "probability": float(probs[i, h])} for h in range(hyp["azimuth"].shape[1])]
        results.append({"occupancy": V[i].astype(np.float32),
                        "azimuth": float(sel["azimuth"][i]),
                        "elevation": float(sel["elevation"][i]),
                        "R": sel["R"][i].double().cpu().numpy(), "hypotheses": hyps,
                        "fit_steps": (model.cfg.fit_steps
                                            if out.network_voxels is not None else 0),
                        "fit_stretch": (None if out.fitted_scale is None else
                                        [float(v) for v in out.fitted_scale[i]]),
                        "fit_stretch_axes": _stretch_axes(model, out),
                        "network_stretch": (None if out.network_scale is None else
                                            [float(v) for v in out.network_scale[i]])})
    return results


def _stretch_axes(model, out):
    """The axes of the shape's stretch (pose.json's ``fit_stretch_axes``):
    the fit's where it stretched, else the network's stretch head's."""
    if out.fitted_scale is None:
        return None
    fitted = out.network_voxels is not None and model.cfg.fit_scale_lr > 0
    return model.fit_scale_axes if fitted else model.stretch_head.axes


# --------------------------------------------------------------------------- files

def obj_text(vertices, faces):
    lines = ["# s3d-predict: marching-cubes surface, object frame (y up)"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    return "\n".join(lines) + "\n"


def ply_text(vertices, faces=None, comment="s3d-predict"):
    V = np.asarray(vertices, np.float64).reshape(-1, 3)
    lines = ["ply", "format ascii 1.0", f"comment {comment}", f"element vertex {len(V)}",
             "property float x", "property float y", "property float z"]
    if faces is not None:
        lines += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
    lines.append("end_header")
    lines += [f"{x:.6f} {y:.6f} {z:.6f}" for x, y, z in V]
    if faces is not None:
        lines += [f"3 {a} {b} {c}" for a, b, c in faces]
    return "\n".join(lines) + "\n"


def preview_image(orig_rgb, net_rgb, result, predictor, surface, title):
    tile = 128
    K = predictor.K.copy()
    K[:2] *= tile / predictor.image_size
    t = np.array([0.0, 0.0, predictor.distance])
    az, el = result["azimuth"], result["elevation"]
    Rs = np.stack([result["R"], E.rotations(az + 90.0, el), E.rotations(az + 180.0, el)])
    imgs = viz.render_surfaces([surface] * 3, K, Rs, t, tile)
    im = Image.fromarray(orig_rgb)
    k = tile / max(im.width, im.height)
    im = im.resize((max(1, round(im.width * k)), max(1, round(im.height * k))),
                   Image.NEAREST if k > 1 else Image.BOX)
    orig = np.full((tile, tile, 3), 255, np.uint8)
    a = np.asarray(im.convert("RGB"))
    oy, ox = (tile - a.shape[0]) // 2, (tile - a.shape[1]) // 2
    orig[oy:oy + a.shape[0], ox:ox + a.shape[1]] = a
    tiles = np.stack([orig, viz.upscale(net_rgb, tile), *imgs])[None]
    return viz.label_grid(tiles, ["image", "network input", "predicted view", "+90 az",
                                  "+180 az"], title=title, tile=tile)


def _write_dir(out_dir: Path, files: dict):
    """Write ``files`` {name: bytes} into ``out_dir`` all or nothing (a
    staged folder beside it, moved into place when complete)."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise PredictError(f"{out_dir}: exists and is not a directory")
    with staged_dir(out_dir) as stage:
        for name, data in files.items():
            atomic_write_bytes(stage / name, data)


def prediction_of(result, predictor: Predictor, info, size_m=None, n_points=DEFAULT_POINTS,
                  seed=0) -> dict:
    """{"occupancy", "vertices", "faces", "points", "pose"} of one network
    result (see :meth:`Predictor.predict`)."""
    th = predictor.threshold
    verts, faces = E.surface_mesh(result["occupancy"], th)
    scale = float(size_m) if size_m else 1.0
    pts = E.sample_surface(verts, faces, n_points, seed) * scale
    pose = {
        "azimuth_deg": result["azimuth"], "elevation_deg": result["elevation"],
        "R": np.asarray(result["R"]).tolist(), "t": [0.0, 0.0, predictor.distance],
        "K": predictor.K.tolist(),
        "convention": "OpenCV camera (x right, y down, z forward): x_cam = R @ x_obj + t; "
                      "object frame y up, normalised to longest side 1 (CONVENTIONS.md). "
                      "t is the rendered camera's; for a cropped photo only R is meaningful.",
        "hypotheses": result["hypotheses"],
        "threshold": th, "threshold_source": predictor.threshold_source,
        "fit_steps": result.get("fit_steps", 0),
        "fit_stretch": result.get("fit_stretch"),
        "fit_stretch_axes": result.get("fit_stretch_axes"),
        "network_stretch": result.get("network_stretch"),
        "units": "m" if size_m else "normalised (longest side 1)",
        "size_m": float(size_m) if size_m else None,
        "n_vertices": int(len(verts)), "n_faces": int(len(faces)), "n_points": int(len(pts)),
        "input": info, "run": str(predictor.run_dir), "step": predictor.step,
        "fov_deg": predictor.record.camera.fov_deg,
    }
    return {"occupancy": result["occupancy"], "vertices": verts * scale, "faces": faces,
            "points": pts, "pose": pose}


def outputs_of(result, predictor: Predictor, net_rgb, orig_rgb, info, size_m=None,
               n_points=DEFAULT_POINTS, seed=0, preview=True):
    """({file name: bytes}, pose) of one prediction (see the module docstring)."""
    p = prediction_of(result, predictor, info, size_m, n_points, seed)
    buf = io.BytesIO()
    np.save(buf, p["occupancy"].astype(np.float32), allow_pickle=False)
    files = {
        "voxels.npy": buf.getvalue(),
        "mesh.obj": obj_text(p["vertices"], p["faces"]).encode(),
        "mesh.ply": ply_text(p["vertices"], p["faces"]).encode(),
        "points.ply": ply_text(p["points"], None, "s3d-predict surface points").encode(),
        "pose.json": (json.dumps(p["pose"], indent=1) + "\n").encode(),
    }
    if preview:
        scale = float(size_m) if size_m else 1.0
        title = (f"{Path(info['image']).name}: az {result['azimuth']:.1f} deg, el "
                 f"{result['elevation']:.1f} deg; surface at {predictor.threshold:g}")
        img = preview_image(orig_rgb, net_rgb, result, predictor,
                            (p["vertices"] / scale, p["faces"]), title)
        files["preview.png"] = png_bytes(img)
    return files, p["pose"]


def default_out(image: Path, batch: bool) -> Path:
    image = Path(image)
    name = image.name if batch else image.name[: -len(image.suffix)] if image.suffix else image.name
    return Path.cwd() / f"{name}.s3d"


def predict(run_dir, image, mask=None, out=None, *, size_m=None, threshold=None, fill=None,
            n_points=DEFAULT_POINTS, device="auto", preview=True, progress=False, log=None,
            fit=None):
    """Predict for an image or a folder of images; returns ([(out dir,
    pose)], [(image, reason)] of the images that could not be predicted).

    One image: any problem is a :class:`PredictError` before anything is
    written.  A folder: each image that cannot be read or has no usable mask
    (none, empty, another size, unreadable) is listed with its reason while
    the others complete; their outputs go to ``out/<image stem>/``.  The
    arguments themselves (the run, the folders, the options) are checked
    before any image is.  mask: a path, a folder of masks, ``"auto"`` or None;
    fit: another config's test-time fit, or ``"none"`` (:func:`load_predictor`).
    """
    log = log or (lambda msg: None)
    if size_m is not None and not (size_m > 0 and math.isfinite(size_m)):
        raise PredictError(f"--size-m {size_m}: must be a positive number of metres")
    if threshold is not None and not 0.0 < threshold < 1.0:
        raise PredictError(f"--threshold {threshold}: must be between 0 and 1")
    if n_points < 1:
        raise PredictError(f"--points {n_points}: must be at least 1")
    run = Path(run_dir)
    if not run.exists():
        raise PredictError(f"{run}: no such run directory")
    batch = Path(image).is_dir()
    pairs = collect_inputs(image, mask)
    predictor = load_predictor(run, device, threshold, fill, fit)
    out = Path(out) if out is not None else default_out(Path(image), batch)
    stems = [p.name[: -len(p.suffix)] for p, _ in pairs]
    if batch and len(set(stems)) != len(stems):
        dup = sorted({s for s in stems if stems.count(s) > 1})
        raise PredictError(f"{image}: several images named {dup[0]}.*; outputs would collide")
    dirs = [out / s for s in stems] if batch else [out]
    for d in dirs:
        if d.exists() and not d.is_dir():
            raise PredictError(f"{d}: exists and is not a directory")
    done, failed = [], []
    bar = tqdm(total=len(pairs), desc="s3d-predict", unit="image",
               disable=not (progress and batch), leave=False)
    for (img, m), d in zip(pairs, dirs):
        try:
            net, net_mask, orig, info = load_input(img, m, predictor)
        except PredictError as e:
            if not batch:
                raise
            failed.append((img, str(e)))
            bar.update(1)
            continue
        # One at a time: masks are optional per image.
        res = run_network(predictor, net[None], None if net_mask is None else net_mask[None])[0]
        files, pose = outputs_of(res, predictor, net, orig, info, size_m, n_points,
                                 preview=preview)
        _write_dir(d, files)
        if pose["n_faces"] == 0:
            log(f"s3d-predict: warning: {info['image']}: no voxel reaches the threshold "
                f"{predictor.threshold:g}; the meshes and points are empty")
        done.append((d, pose))
        bar.update(1)
    bar.close()
    return done, failed
