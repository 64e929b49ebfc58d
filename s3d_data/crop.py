"""Framing an object in an image as the network sees it: one crop for every
way an image comes in (``s3d-data images`` building a fine-tuning dataset,
``s3d-predict`` and ``load_predictor(run).predict`` on a photo), so that a
photo is framed the same when a model learns from it and when it predicts.

The photo is composited onto the renders' white background by its mask,
cropped to a square centred on the mask's bounding box whose side is
``(1 + 2 margin)`` times the box's longer side (the box fills
``fill = 1 / (1 + 2 margin)`` of it; white beyond the photo) and resampled to
``size`` pixels with SUPERSAMPLE x SUPERSAMPLE samples per pixel, the photo
first box-reduced near one photo pixel per sample so a large photo does not
alias.  Arrays in, arrays out, no I/O.
"""

from __future__ import annotations

import math

import numpy as np
from PIL import Image

SUPERSAMPLE = 4
"""Samples per output pixel side, as the renders' default ``supersample``."""
BACKGROUND = (255, 255, 255)
"""The renders' white background: behind the object and outside the photo."""
DEFAULT_MARGIN = 0.35
"""``s3d-data images``' crop margin on each side, as a fraction of the mask's
bounding box's longer side (the box fills 1 / 1.7 = 0.59 of the crop)."""


def fill_of_margin(margin: float) -> float:
    """The share of the crop's side that the mask's bounding box fills."""
    return 1.0 / (1.0 + 2.0 * float(margin))


def margin_of_fill(fill: float) -> float:
    """The margin whose crop the bounding box fills ``fill`` (0, 1] of."""
    return (1.0 / float(fill) - 1.0) / 2.0


def mask_bbox(mask: np.ndarray):
    """Bounding box (u0, v0, u1, v1) in continuous pixel coordinates of the
    pixels with mask >= 0.5 (pixel (v, u) covers [u, u+1) x [v, v+1)); None
    for an empty mask."""
    on = mask >= 0.5
    rows = np.flatnonzero(on.any(axis=1))
    if not len(rows):
        return None
    cols = np.flatnonzero(on.any(axis=0))
    return (int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1)


def crop_transform(bbox, margin: float, size: int) -> np.ndarray:
    """3x3 map from output pixel coordinates to photo pixel coordinates of the
    square crop centred on ``bbox`` (u0, v0, u1, v1) whose side is
    ``(1 + 2 margin) * max(width, height)``, rescaled to ``size`` pixels."""
    u0, v0, u1, v1 = bbox
    side = (1.0 + 2.0 * margin) * max(u1 - u0, v1 - v0)
    s = side / size
    cu, cv = (u0 + u1) / 2.0, (v0 + v1) / 2.0
    return np.array([[s, 0.0, cu - side / 2.0], [0.0, s, cv - side / 2.0], [0.0, 0.0, 1.0]])


def _sample_points(H, size, supersample):
    n = size * supersample
    g = (np.arange(n) + 0.5) / supersample
    qu, qv = np.meshgrid(g, g)  # [row, column]: qu is the column (u) coordinate
    q = np.stack([qu.ravel(), qv.ravel(), np.ones(n * n)])
    p = np.asarray(H, dtype=np.float64) @ q
    w = p[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x, y = p[0] / w, p[1] / w
    return x, y, w > 0


def _local_scale(H, size, supersample):
    """Photo pixels per output sample near the output's centre."""
    c = size / 2.0
    d = 1.0 / supersample
    pts = np.array([[c, c, 1.0], [c + d, c, 1.0], [c, c + d, 1.0]]).T
    p = np.asarray(H, dtype=np.float64) @ pts
    p = p[:2] / p[2]
    J = np.stack([p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]], axis=1)
    return math.sqrt(abs(np.linalg.det(J)))


def _bilinear(arr, x, y):
    """Bilinear samples of arr (h, w, c) at continuous pixel coordinates x, y
    (pixel centres at integer + 0.5), edges clamped."""
    h, w = arr.shape[:2]
    fx = np.clip(x - 0.5, 0, w - 1)
    fy = np.clip(y - 0.5, 0, h - 1)
    x0 = np.floor(fx).astype(np.int64)
    y0 = np.floor(fy).astype(np.int64)
    x1 = np.minimum(x0 + 1, w - 1)
    y1 = np.minimum(y0 + 1, h - 1)
    ax = (fx - x0)[:, None]
    ay = (fy - y0)[:, None]
    return ((arr[y0, x0] * (1 - ax) + arr[y0, x1] * ax) * (1 - ay)
            + (arr[y1, x0] * (1 - ax) + arr[y1, x1] * ax) * ay)


def warp(rgb, mask, H, size: int = 64, supersample: int = SUPERSAMPLE):
    """Resample a photo and its mask through ``H`` (output pixel coordinates
    -> photo pixel coordinates, 3x3, projective).

    rgb: RGB PIL image (W x H) or (H, W, 3) uint8 array; mask: (H, W)
    float32 in [0, 1].
    Each output pixel is the mean of ``supersample**2`` bilinear samples at
    sub-pixel centres; the photo is first box-reduced by the integer factor
    that brings it near one photo pixel per sample (no aliasing from large
    photos).  Outside the photo: white, mask 0.
    Returns rgb (size, size, 3) uint8 and mask (size, size) float32.
    """
    if isinstance(rgb, np.ndarray):
        rgb = Image.fromarray(rgb)
    W, Hh = rgb.size
    x, y, front = _sample_points(H, size, supersample)
    inside = front & (x >= 0) & (x < W) & (y >= 0) & (y < Hh)
    n = size * supersample
    out = np.empty((n * n, 4), dtype=np.float32)
    out[:, :3] = BACKGROUND
    out[:, 3] = 0.0
    if inside.any():
        k = max(1, int(_local_scale(H, size, supersample)))
        xs, ys = x[inside], y[inside]
        left = max(0, int(math.floor(xs.min())) - 2 * k)
        top = max(0, int(math.floor(ys.min())) - 2 * k)
        right = min(W, int(math.ceil(xs.max())) + 2 * k)
        bottom = min(Hh, int(math.ceil(ys.max())) + 2 * k)
        box = (left, top, right, bottom)
        m8 = Image.fromarray(np.rint(np.clip(mask, 0, 1) * 255).astype(np.uint8))
        part_rgb, part_m = rgb.crop(box), m8.crop(box)
        if k > 1:
            part_rgb, part_m = part_rgb.reduce(k), part_m.reduce(k)
        arr = np.concatenate([np.asarray(part_rgb, dtype=np.float32),
                              np.asarray(part_m, dtype=np.float32)[..., None] / 255.0], axis=2)
        out[inside] = _bilinear(arr, (xs - left) / k, (ys - top) / k)
    blocks = out.reshape(size, supersample, size, supersample, 4).mean(axis=(1, 3))
    rgb_out = np.clip(np.rint(blocks[..., :3]), 0, 255).astype(np.uint8)
    mask_out = np.clip(blocks[..., 3], 0.0, 1.0).astype(np.float32)
    # Store what the file holds: the 8-bit mask.
    mask_out = (np.rint(mask_out * 255) / 255).astype(np.float32)
    return rgb_out, mask_out


def composite(rgb, mask, background=BACKGROUND) -> np.ndarray:
    """The photo on ``background`` by its mask: rgb * m + background * (1 - m).

    rgb: (H, W, 3) uint8 array or RGB PIL image; mask: (H, W) float in
    [0, 1].  Returns (H, W, 3) uint8."""
    x = np.asarray(rgb, dtype=np.float32)
    m = np.clip(np.asarray(mask, dtype=np.float32), 0.0, 1.0)[..., None]
    out = x * m + np.asarray(background, np.float32) * (1.0 - m)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def crop_object(rgb, mask, size: int, margin: float = DEFAULT_MARGIN,
                supersample: int = SUPERSAMPLE):
    """The object of a photo framed as the network's input (module docstring).

    rgb: (H, W, 3) uint8 array or RGB PIL image; mask: (H, W) float32 in
    [0, 1], not empty; size: output pixels per side; margin: >= 0.
    Returns rgb (size, size, 3) uint8, mask (size, size) float32 and the crop
    (dict: rule, margin, fill, bbox (u0, v0, u1, v1) photo pixels, side and
    origin (u, v) of the square in photo pixels, H the 3x3 map from output to
    photo pixel coordinates).
    """
    bbox = mask_bbox(np.asarray(mask))
    if bbox is None:
        raise ValueError("crop_object: the mask is empty (no pixel is at least half covered)")
    H = crop_transform(bbox, margin, size)
    out_rgb, out_mask = warp(composite(rgb, mask), mask, H, size, supersample)
    crop = {"rule": "mask bbox + margin", "margin": float(margin),
            "fill": fill_of_margin(margin), "bbox": [int(b) for b in bbox],
            "side": float(H[0, 0] * size), "origin": [float(H[0, 2]), float(H[1, 2])],
            "H": H.tolist()}
    return out_rgb, out_mask, crop
