"""Pictures of results, drawn with PIL alone (no matplotlib).

- :func:`render_surfaces`: images of triangle meshes through OpenCV cameras
  (CONVENTIONS, "Camera"): with the GL renderer of :mod:`s3d_data.render`
  when an offscreen backend works, else with a small painter's-algorithm
  rasteriser in PIL (flat shading), so pictures never need GL.
- :func:`prediction_grid`: rows of input | prediction | ground truth.
- :func:`azimuth_scatter`, :func:`histogram_plot`: plain, legible charts.

They return PIL images or arrays; :func:`s3d_data.files.atomic_write_png`
writes them.
"""

from __future__ import annotations

import os

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from s3d_data.render import Renderer, choose_backend

PRED_COLOR = (70, 130, 200)
GT_COLOR = (200, 120, 60)
MEAN_COLOR = (150, 150, 150)
_renderer = None          # one GL context per process, made on first use
_renderer_failed = None   # why GL could not be used (then PIL draws)


def font(size=12):
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1
        return ImageFont.load_default()


# --------------------------------------------------------------------------- surfaces

def _gl_renderer(size):
    """The process's GL renderer for ``size`` pixel images, or None."""
    global _renderer, _renderer_failed
    if os.environ.get("S3D_VIZ_RENDERER", "auto") == "pil" or _renderer_failed:
        return None
    if _renderer is not None and _renderer.image_size == size:
        return _renderer
    try:
        backend = choose_backend("auto")
        if _renderer is not None:
            _renderer.close()
        _renderer = Renderer(size, 2, backend)
    except Exception as e:  # no GL here: draw with PIL instead
        _renderer, _renderer_failed = None, str(e).splitlines()[0] if str(e) else repr(e)
        return None
    return _renderer


def renderer_name():
    """``gl (<backend>)`` or ``pil (...)``: what :func:`render_surfaces` uses."""
    if _renderer is not None:
        return f"gl ({_renderer.backend})"
    return "pil" + (f" (GL unavailable: {_renderer_failed})" if _renderer_failed else "")


def _shade_colors(vertices, faces, R, color):
    """Flat shading of the faces seen through R (camera-space normals)."""
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    n_cam = n @ np.asarray(R, np.float64).T
    light = np.array([-0.35, -0.55, -1.0])
    light /= np.linalg.norm(light)
    k = 0.35 + 0.65 * np.abs(n_cam @ light)
    return np.clip(np.asarray(color, np.float64)[None] * k[:, None], 0, 255).astype(np.uint8)


def _render_pil(vertices, faces, K, R, t, size, color, background=255):
    img = Image.new("RGB", (size, size), (background,) * 3)
    if len(faces) == 0:
        return np.asarray(img)
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    cam = V @ np.asarray(R, np.float64).T + np.asarray(t, np.float64)
    hom = cam @ np.asarray(K, np.float64).T
    z = hom[:, 2]
    uv = hom[:, :2] / np.where(np.abs(z) < 1e-9, 1e-9, z)[:, None]
    depth = cam[F, 2].mean(1)
    shade = _shade_colors(V, F, R, color)
    draw = ImageDraw.Draw(img)
    for f in np.argsort(-depth):  # far to near
        if (cam[F[f], 2] <= 1e-6).any():
            continue
        pts = [tuple(p) for p in uv[F[f]]]
        c = tuple(int(x) for x in shade[f])
        draw.polygon(pts, fill=c, outline=c)
    return np.asarray(img)


def render_surfaces(meshes, K, R, t, size=128, colors=None):
    """Images (len(meshes), size, size, 3) uint8 of meshes, white background.

    meshes: list of (vertices (V, 3), faces (F, 3)) in the object frame.
    K: (3, 3) intrinsics for a ``size``-pixel image; R: (3, 3) or one per
    mesh (L, 3, 3); t: (3,) or (L, 3).  colors: one RGB per mesh.
    """
    L = len(meshes)
    R = np.broadcast_to(np.asarray(R, np.float64), (L, 3, 3))
    t = np.broadcast_to(np.asarray(t, np.float64), (L, 3))
    colors = colors or [PRED_COLOR] * L
    out = np.full((L, size, size, 3), 255, np.uint8)
    gl = _gl_renderer(size)
    for i, ((verts, faces), c) in enumerate(zip(meshes, colors)):
        if len(faces) == 0:
            continue
        if gl is not None:
            try:
                out[i] = gl.surface_views(verts, faces, c, K, R[i][None], t[i][None])[0]
                continue
            except Exception as e:  # a broken context: draw the rest with PIL
                global _renderer_failed
                _renderer_failed = str(e).splitlines()[0] if str(e) else repr(e)
                gl = None
        out[i] = _render_pil(verts, faces, K, R[i], t[i], size, c)
    return out


def upscale(img, size):
    """Nearest-neighbour upscale of an (H, W[, 3]) uint8 image to size x size."""
    im = Image.fromarray(np.ascontiguousarray(img))
    if im.mode != "RGB":
        im = im.convert("RGB")
    return np.asarray(im.resize((size, size), Image.NEAREST))


def label_grid(tiles, col_labels, row_labels=None, title=None, tile=128):
    """A grid picture: tiles (rows, cols, tile, tile, 3) uint8 with column
    headers, optional per-row labels (left) and a title."""
    tiles = np.asarray(tiles)
    rows, cols = tiles.shape[:2]
    f = font(12)
    head = 20 + (18 if title else 0)
    left = 0
    if row_labels:
        probe = ImageDraw.Draw(Image.new("RGB", (1, 1)))
        left = max(int(probe.textlength(line, font=f))
                   for s in row_labels for line in (s.splitlines() or [""])) + 10
    W, H = left + cols * tile + (cols - 1) * 2, head + rows * (tile + 2)
    img = Image.new("RGB", (W, H), (255, 255, 255))
    d = ImageDraw.Draw(img)
    if title:
        d.text((4, 2), title, fill=(0, 0, 0), font=font(13))
    for c, lab in enumerate(col_labels):
        x = left + c * (tile + 2)
        d.text((x + 3, head - 17), lab, fill=(0, 0, 0), font=f)
    for r in range(rows):
        y = head + r * (tile + 2)
        if row_labels:
            n = max(1, len(row_labels[r].splitlines()))
            d.multiline_text((3, y + tile // 2 - 8 * n), row_labels[r], fill=(0, 0, 0), font=f,
                             spacing=3)
        for c in range(cols):
            x = left + c * (tile + 2)
            img.paste(Image.fromarray(np.ascontiguousarray(tiles[r, c])), (x, y))
            d.rectangle([x - 1, y - 1, x + tile, y + tile], outline=(210, 210, 210))
    return img


def prediction_grid(rows, tile=128, title=None):
    """Input | prediction | ground truth, from the input view and one other.

    rows: dicts with ``rgb`` (H, W, 3) uint8, ``pred`` and ``gt`` meshes
    (vertices, faces), ``K`` (3, 3) of the input image (H pixels), ``R``,
    ``t`` (the input camera), ``R_other`` (the other view), ``label``.
    Returns a PIL image.
    """
    tiles, labels = [], []
    for r in rows:
        H = r["rgb"].shape[0]
        K = np.asarray(r["K"], np.float64).copy()
        K[:2] *= tile / H
        imgs = render_surfaces([r["pred"], r["gt"], r["pred"], r["gt"]], K,
                               np.stack([r["R"], r["R"], r["R_other"], r["R_other"]]), r["t"],
                               size=tile, colors=[PRED_COLOR, GT_COLOR, PRED_COLOR, GT_COLOR])
        tiles.append([upscale(r["rgb"], tile), *imgs])
        labels.append(r.get("label", ""))
    cols = ["input", "prediction", "ground truth", "prediction (+90 az)",
            "ground truth (+90 az)"]
    return label_grid(np.asarray(tiles), cols, labels if any(labels) else None, title, tile)


# --------------------------------------------------------------------------- charts

class Chart:
    """A plot area with linear axes, ticks and labels, drawn with PIL."""

    def __init__(self, xlim, ylim, title="", xlabel="", ylabel="", size=(420, 340),
                 xticks=None, yticks=None):
        self.img = Image.new("RGB", size, (255, 255, 255))
        self.d = ImageDraw.Draw(self.img)
        self.f = font(11)
        W, H = size
        self.box = (58, 28, W - 14, H - 44)  # left, top, right, bottom
        self.xlim, self.ylim = xlim, ylim
        x0, y0, x1, y1 = self.box
        self.d.rectangle([x0, y0, x1, y1], outline=(0, 0, 0))
        self.d.text((x0, 6), title, fill=(0, 0, 0), font=font(13))
        tw = self.d.textlength(xlabel, font=self.f)
        self.d.text(((x0 + x1 - tw) / 2, H - 18), xlabel, fill=(0, 0, 0), font=self.f)
        self._vertical_text(ylabel, 4, (y0 + y1) / 2)
        for v in (xticks if xticks is not None else np.linspace(*xlim, 5)):
            x = self.px(v, ylim[0])[0]
            self.d.line([x, y1, x, y1 + 4], fill=(0, 0, 0))
            s = _fmt(v)
            self.d.text((x - self.d.textlength(s, font=self.f) / 2, y1 + 6), s, fill=(0, 0, 0),
                        font=self.f)
        for v in (yticks if yticks is not None else np.linspace(*ylim, 5)):
            y = self.px(xlim[0], v)[1]
            self.d.line([x0 - 4, y, x0, y], fill=(0, 0, 0))
            s = _fmt(v)
            self.d.text((x0 - 7 - self.d.textlength(s, font=self.f), y - 6), s, fill=(0, 0, 0),
                        font=self.f)
        self._legend = []

    def _vertical_text(self, text, x, ycenter):
        if not text:
            return
        w = int(self.d.textlength(text, font=self.f)) + 4
        tmp = Image.new("RGB", (w, 14), (255, 255, 255))
        ImageDraw.Draw(tmp).text((2, 0), text, fill=(0, 0, 0), font=self.f)
        tmp = tmp.rotate(90, expand=True)
        self.img.paste(tmp, (int(x), int(ycenter - w / 2)))

    def px(self, x, y):
        x0, y0, x1, y1 = self.box
        fx = (x - self.xlim[0]) / (self.xlim[1] - self.xlim[0])
        fy = (y - self.ylim[0]) / (self.ylim[1] - self.ylim[0])
        return x0 + fx * (x1 - x0), y1 - fy * (y1 - y0)

    def line(self, xs, ys, color=(0, 0, 0), width=1, dash=0):
        pts = [self.px(x, y) for x, y in zip(xs, ys)]
        if not dash:
            self.d.line(pts, fill=color, width=width)
            return
        for (xa, ya), (xb, yb) in zip(pts[:-1], pts[1:]):
            n = max(1, int(np.hypot(xb - xa, yb - ya) / dash))
            for i in range(0, n, 2):
                a, b = i / n, min(1.0, (i + 1) / n)
                self.d.line([(xa + a * (xb - xa), ya + a * (yb - ya)),
                             (xa + b * (xb - xa), ya + b * (yb - ya))], fill=color, width=width)

    def points(self, xs, ys, color=PRED_COLOR, r=2.5):
        for x, y in zip(xs, ys):
            u, v = self.px(x, y)
            self.d.ellipse([u - r, v - r, u + r, v + r], fill=color)

    def bars(self, edges, counts, color=PRED_COLOR, offset=0.0, width=1.0):
        """Histogram bars; offset/width as fractions of a bin (side by side)."""
        for lo, hi, c in zip(edges[:-1], edges[1:], counts):
            if c <= 0:
                continue
            a = lo + (hi - lo) * offset
            b = a + (hi - lo) * width
            (u0, v0), (u1, v1) = self.px(a, c), self.px(b, self.ylim[0])
            self.d.rectangle([u0 + 0.5, v0, u1 - 0.5, v1], fill=color, outline=(40, 40, 40))

    def legend(self, label, color):
        self._legend.append((label, color))

    def image(self):
        x0, y0, x1, _ = self.box
        y = y0 + 6
        for label, color in self._legend:
            w = self.d.textlength(label, font=self.f)
            x = x1 - w - 24
            self.d.rectangle([x, y + 2, x + 10, y + 10], fill=color)
            self.d.text((x + 14, y), label, fill=(0, 0, 0), font=self.f)
            y += 15
        return self.img


def _fmt(v):
    v = float(v) + 0.0  # no "-0"
    return f"{v:g}" if abs(v) >= 0.01 or v == 0 else f"{v:.2g}"


def _nice_max(n):
    if n <= 5:
        return 5
    step = 10 ** np.floor(np.log10(n))
    for m in (1, 2, 2.5, 5, 10):
        if m * step >= n:
            return float(m * step)
    return float(n)


def azimuth_scatter(az_pred, az_gt, title="Predicted vs true azimuth"):
    """Scatter of predicted against true azimuth (degrees), with the diagonal
    (correct) and the mirror az_pred = 360 - az_gt (dashed)."""
    ticks = [0, 90, 180, 270, 360]
    c = Chart((0, 360), (0, 360), title, "true azimuth (deg)", "predicted azimuth (deg)",
              size=(400, 400), xticks=ticks, yticks=ticks)
    c.line([0, 360], [0, 360], (160, 160, 160))
    c.line([0, 360], [360, 0], (200, 160, 160), dash=5)
    c.points(np.remainder(az_gt, 360), np.remainder(az_pred, 360))
    c.legend("views", PRED_COLOR)
    c.legend("mirror -az (dashed)", (200, 160, 160))
    return c.image()


def histogram_plot(series, edges, title, xlabel, ylabel="views", vlines=(), xticks=None):
    """Side-by-side histograms: series = [(label, values, color), ...]."""
    edges = np.asarray(edges, np.float64)
    counts = [np.histogram(np.asarray(v, np.float64), bins=edges)[0] for _, v, _ in series]
    top = _nice_max(max([int(c.max()) for c in counts if c.size] + [1]))
    c = Chart((edges[0], edges[-1]), (0, top), title, xlabel, ylabel,
              xticks=np.linspace(edges[0], edges[-1], 5) if xticks is None else xticks,
              yticks=np.linspace(0, top, 6))
    k = len(series)
    for i, ((label, _, color), cnt) in enumerate(zip(series, counts)):
        c.bars(edges, cnt, color, offset=0.1 + 0.8 * i / k, width=0.8 / k)
        c.legend(f"{label} (n={int(cnt.sum())})", color)
    for x, label in vlines:
        c.line([x, x], [0, top], (200, 40, 40), dash=4)
        u, v = c.px(x, top)
        c.d.text((u + 3, v + 2), label, fill=(200, 40, 40), font=c.f)
    return c.image()


def elevation_histogram(el_pred, el_gt, elevation_range):
    lo, hi = float(elevation_range[0]), float(elevation_range[1])
    pad = max(1.0, 0.1 * (hi - lo))
    edges = np.linspace(lo - pad, hi + pad, 13)
    step = 10.0 if hi - lo >= 20 else 5.0
    ticks = np.arange(np.ceil(edges[0] / step) * step, edges[-1] + 1e-9, step)
    return histogram_plot([("predicted", el_pred, PRED_COLOR), ("true", el_gt, GT_COLOR)],
                          edges, "Elevation: predicted and true", "elevation (deg)",
                          xticks=ticks)


def error_histogram(err_deg, title="Pose error (geodesic)"):
    return histogram_plot([("views", err_deg, PRED_COLOR)], np.arange(0, 181, 10), title,
                          "rotation error (deg)", vlines=[(30.0, "pi/6")],
                          xticks=[0, 30, 60, 90, 120, 150, 180])
