"""One model end to end: load, normalise, voxelise, render, check, encode.

Executors (``executors.py``) run this over many models; ``dataset.py`` turns
the results into shards, mean shape and manifest."""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import numpy as np

from . import agreement as agree
from . import binvox, cameras, meshes, shards, sources
from .frame import normalize, stretch, stretch_factors
from .render import Renderer
from .specs import RenderSpec
from .voxelize import voxelize

STAGES = ("load", "repair", "voxelize", "render", "agreement", "encode", "write")


def split_of(model_id: str, splits) -> str:
    """Split of a model from a stable hash of its id (never per view)."""
    u = cameras.stable_hash("split:" + model_id) / 2.0**64
    if u < splits.train:
        return "train"
    if u < splits.train + splits.val:
        return "val"
    return "test"


def view_cameras(spec: RenderSpec, model_id: str):
    """Azimuths, elevations (V,) degrees, K (3, 3), Rs (V, 3, 3), ts (V, 3) of a model."""
    c = spec.camera
    azs, els = cameras.view_angles(spec.seed, model_id, c.n_views, c.azimuth_step_deg,
                                   (c.elevation_min_deg, c.elevation_max_deg))
    K = cameras.intrinsics(spec.image.size, c.fov_deg)
    Rs, ts = zip(*(cameras.extrinsics(a, e, c.distance) for a, e in zip(azs, els)))
    return azs, els, K, np.stack(Rs), np.stack(ts)


def render_options(spec: RenderSpec) -> dict:
    """The keyword arguments of :meth:`Renderer.render_images` that a spec
    fixes: background, lights and clip planes."""
    c, img, light = spec.camera, spec.image, spec.lighting
    return dict(background=img.background, ambient=light.ambient,
                key_intensity=light.key_intensity, fill_intensity=light.fill_intensity,
                znear=c.znear, zfar=c.distance + 1.0, light_frame=light.frame)


@dataclass
class Sample:
    """One model (or photograph) made into a shard sample, or rejected."""

    model_id: str
    split: str
    files: dict | None = None
    """Shard members {name: bytes}; None if it was rejected."""
    error: str | None = None
    """One-line reason it was rejected."""
    file: str | None = None
    """Source file of a rejected sample, as the source names it."""


@dataclass
class ModelResult(Sample):
    """What a render worker returns for one model."""

    iou: list = field(default_factory=list)
    coverage: list = field(default_factory=list)
    flagged: bool = False
    repair: dict | None = None
    """What mesh repair changed (from the loader), for the manifest."""
    warnings: list = field(default_factory=list)
    binvox: dict | None = None
    """IoU with the source's ``*.solid.binvox``, where it has one."""
    frame: dict | None = None
    """The rotation into the object frame and where it came from (mesh files)."""
    times: dict = field(default_factory=dict)
    """Seconds per stage (STAGES)."""


def process_model(ref: sources.MeshRef, spec: RenderSpec, renderer: Renderer) -> ModelResult:
    """Load, normalise, render, voxelise and check one model.

    A problem with the model itself becomes ``error`` (the run goes on);
    a GL failure raises :class:`RenderError` (the run cannot go on).
    """
    return finish_model(render_model(ref, spec, renderer))


@dataclass
class RenderedModel:
    """A model between the two halves of :func:`process_model`: what the GL
    context made of it (:func:`render_model`), before the numpy work on it
    (:func:`finish_model`); the render benchmark profiles the halves."""

    spec: RenderSpec
    ref: sources.MeshRef
    result: ModelResult
    mesh: object = None
    """The prepared trimesh (object frame); None if loading failed."""
    info: dict = field(default_factory=dict)
    scale: float = 1.0
    translation: np.ndarray | None = None
    cameras: tuple = ()
    """azimuths, elevations (V,) degrees, K (3, 3), Rs (V, 3, 3), ts (V, 3)."""
    images: tuple = ()
    """rgb (V, H, W, 3) uint8, mask (V, H, W) float32 (8-bit steps), depth (V, H, W) float32."""


def _record_failure(res: ModelResult, e: Exception, path):
    """A model that could not be made: its reason and file on ``res``."""
    if isinstance(e, meshes.MeshError):
        res.error, res.file = e.reason, e.file or path
    else:  # trimesh's and numpy's errors on broken input
        res.error, res.file = f"{type(e).__name__}: {e}", path


def render_model(ref: sources.MeshRef, spec: RenderSpec, renderer: Renderer) -> RenderedModel:
    """The half of :func:`process_model` that needs the GL context: load,
    normalise and render the views."""
    res = ModelResult(ref.model_id, split_of(ref.model_id, spec.splits))
    out = RenderedModel(spec, ref, res)
    t = time.perf_counter()
    try:
        mesh, info = meshes.load(ref, spec)
        res.repair, res.warnings = info.get("repair"), list(info.get("warnings", []))
        res.frame = info.get("frame")
        if spec.augment.stretch > 0:
            factors = stretch_factors(spec.seed, ref.model_id, spec.augment.stretch)
            mesh = stretch(mesh, factors)
            info["stretch"] = [float(x) for x in factors]
        out.mesh, out.scale, out.translation = normalize(mesh)
    except (meshes.MeshError, ValueError, IndexError) as e:
        _record_failure(res, e, ref.path)
        return out
    # The loader times its repair step; load is the rest.
    res.times["repair"] = float(info.pop("repair_seconds", 0.0))
    res.times["load"] = time.perf_counter() - t - res.times["repair"]
    out.info = info

    c = spec.camera
    reach = float(np.sqrt((out.mesh.vertices ** 2).sum(1).max()))
    seen = cameras.view_radius(c.distance, c.fov_deg)
    if reach > seen:
        res.error = (f"reaches {reach:.3f} from its centre, beyond the {seen:.3f} that every view "
                     f"sees at [camera] fov_deg = {c.fov_deg:g}, distance = {c.distance:g}: its "
                     f"masks would be clipped; fov_deg >= "
                     f"{math.ceil(10 * cameras.fov_for_radius(c.distance, reach)) / 10:g} keeps it")
        res.file = ref.path
        return out
    t = time.perf_counter()
    out.cameras = azs, els, K, Rs, ts = view_cameras(spec, ref.model_id)
    rgb, mask, depth = renderer.render_images(out.mesh, K, Rs, ts, **render_options(spec))
    # Check what is stored: the 8-bit mask.
    out.images = rgb, (np.rint(mask * 255) / 255).astype(np.float32), depth
    res.times["render"] = time.perf_counter() - t
    return out


def finish_model(model: RenderedModel) -> ModelResult:
    """The numpy half of :func:`process_model`: voxelise, check the voxels
    against the masks, encode the sample."""
    spec, ref, res, mesh = model.spec, model.ref, model.result, model.mesh
    if res.error is not None:
        return res
    t = time.perf_counter()
    try:
        vox = voxelize(mesh.vertices, mesh.faces, spec.voxels.resolution, spec.voxels.close_holes)
        if not vox.any():
            raise meshes.MeshError("voxelises to an empty grid")
        # ShapeNet's own solid voxels, where shipped: how well ours agree.
        res.binvox = binvox.agreement_for(spec, model.info, model.scale, model.translation, vox)
    except (meshes.MeshError, ValueError, IndexError) as e:
        _record_failure(res, e, ref.path)
        return res
    res.times["voxelize"] = time.perf_counter() - t

    t = time.perf_counter()
    img = spec.image
    azs, els, K, Rs, ts = model.cameras
    rgb, mask, depth = model.images
    iou, cov = agree.agreements(mask, agree.voxel_silhouettes(vox, K, Rs, ts, img.size,
                                                              img.supersample))
    res.iou = [round(float(x), 4) for x in iou]
    res.coverage = [round(float(x), 4) for x in cov]
    res.flagged = bool(np.median(res.iou) < spec.agreement.min_iou
                       or np.median(res.coverage) < spec.agreement.min_coverage)
    res.times["agreement"] = time.perf_counter() - t

    t = time.perf_counter()
    scale, translation = model.scale, model.translation
    meta = {
        "model_id": ref.model_id, "category": ref.category, "split": res.split,
        **model.info,
        "normalization": {"scale": float(scale), "translation": [float(x) for x in translation],
                          "note": ("x_object = scale * (stretch * x_source) + translation"
                                   if "stretch" in model.info else
                                   "x_object = scale * x_source + translation")},
        "n_views": len(Rs), "image_size": img.size, "voxel_resolution": spec.voxels.resolution,
        "agreement": {"iou": res.iou, "coverage": res.coverage, "flagged": res.flagged},
    }
    if res.binvox is not None:
        meta["binvox_agreement"] = res.binvox
    views = [{"rgb": rgb[v], "mask": mask[v], "depth": depth[v], "azimuth_deg": azs[v],
              "elevation_deg": els[v], "K": K, "R": Rs[v], "t": ts[v]} for v in range(len(Rs))]
    res.files = shards.encode_sample(ref.model_id, vox, views, meta)
    res.times["encode"] = time.perf_counter() - t
    return res


def resolve_spec(spec: RenderSpec, limit=None, seed=None, source=None,
                 orientation=None) -> RenderSpec:
    """``spec`` with command-line overrides applied (what the manifest records).

    source: a folder of meshes; replaces the spec's source (kind detected).
    orientation: an orientation file for it (``[source] orientation``).
    """
    if source is not None:
        spec = dataclasses.replace(spec, source=dataclasses.replace(
            spec.source, type="auto", path=str(source)))
    if orientation is not None:
        spec = dataclasses.replace(spec, source=dataclasses.replace(
            spec.source, orientation=str(orientation), orientation_sha256=""))
    if limit is not None:
        if limit < 1:
            raise ValueError(f"--limit must be at least 1, got {limit}")
        spec = dataclasses.replace(spec, source=dataclasses.replace(
            spec.source, count=min(spec.source.count, limit)))
    if seed is not None:
        if seed < 0:
            raise ValueError(f"--seed must be >= 0, got {seed}")
        spec = dataclasses.replace(spec, seed=seed)
    return spec
