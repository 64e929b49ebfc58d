"""Render specs: what determines a dataset, declared with the settings kit
(:mod:`s3d_data.settings`) and loaded from ``render_specs/*.toml``.

A spec fully determines a dataset: together with the package versions it is
written into every ``manifest.json``, so training and evaluation read exactly
what produced the data.  Loading rejects unknown keys, wrong types and values
out of range with a :class:`SpecError` naming the file, the key and what is
allowed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from .cameras import fov_for_radius, view_radius
from .settings import Settings, SettingsError, setting, table

class SpecError(SettingsError):
    """A spec file or value that cannot be used; the message says where and why."""


class _Spec(Settings):
    error = SpecError


@dataclass(frozen=True)
class SourceSpec(_Spec):
    """Where the meshes come from."""

    type: str = setting("procedural", choices=("procedural", "auto", "shapenet-v1",
                                               "shapenet-v2", "synset", "folder"))
    """Mesh source kind. ``procedural``: generated from (seed, index), ids
    ``proc-<category>-<index:06d>``; ``auto``: detect the kind of the folder
    ``path`` (ShapeNetCore v1/v2 root, one synset folder, or a plain folder of
    meshes); or name one of those kinds: ``shapenet-v2``
    (``<synset>/<model>/models/model_normalized.obj``), ``shapenet-v1``
    (``<synset>/<model>/model.obj``), both taking the synset of ``category``
    (``s3d_data/taxonomy.json``) and the model hashes as ids; ``synset`` (one
    synset folder of either version); ``folder`` (searched recursively for
    .obj, .off, .ply, .stl, .glb, .gltf; ids from the relative path).  See
    docs/SOURCES.md."""
    path: str = setting("")
    """Root folder of a mesh source on disk (relative paths are relative to
    the working directory); unused for ``procedural``.  Nothing outside it is
    read: material, texture and buffer paths leading elsewhere are refused."""
    orientation: str = setting("")
    """Orientation file (docs/SOURCES.md): per model, the rotation from its
    mesh file into the object frame (y up, front -z), or a reason to leave
    it out; relative paths are relative to the working directory.  Empty:
    the source folder's ``orientation.toml`` where it has one; ``"none"``:
    no file (each source kind's default rotation).  Not for ``procedural``."""
    orientation_sha256: str = setting("")
    """sha256 of the orientation file's bytes.  Filled in when a run starts,
    so the manifest's spec names the exact file and an edited file makes
    another spec (a resumed run never mixes two); where given, the file
    must have it."""
    count: int = setting(1000, 1, 10_000_000)
    """Number of models to take from the source, in model-id order
    (``--limit`` lowers it)."""
    time_limit_s: float = setting(120.0, 1.0, 86400.0)
    """Seconds one model may take end to end before it is rejected."""


@dataclass(frozen=True)
class RepairSpec(_Spec):
    """Mesh clean-up before voxelising and rendering (real meshes)."""

    enabled: bool = setting(True)
    """Run the repair steps (merge close vertices; drop duplicate, zero-area
    and unreferenced elements; orient faces coherently, closed parts
    outward: ``s3d_data.repair``); a record of what changed goes into the
    manifest.  Procedural models are never repaired."""
    merge_tolerance: float = setting(1e-6, 0.0, 0.1)
    """Vertices closer than this fraction of the bounding-box diagonal merge
    (0: only exact duplicates)."""


@dataclass(frozen=True)
class ImageSpec(_Spec):
    """Output images."""

    size: int = setting(64, 8, 1024)
    """Width and height of the stored images, pixels."""
    supersample: int = setting(4, 1, 16)
    """Render at ``size * supersample`` and box-filter down: the mask is the
    covered fraction of ``supersample**2`` samples per pixel."""
    background: tuple = setting((1.0, 1.0, 1.0), 0.0, 1.0)
    """RGB background colour, linear [0, 1] per channel."""


@dataclass(frozen=True)
class CameraSpec(_Spec):
    """Viewpoints (see CONVENTIONS: camera)."""

    distance: float = setting(2.0, 0.9, 100.0)
    """Camera distance ``d`` from the object's centre, object units (the
    object fits in [-0.5, 0.5]^3)."""
    fov_deg: float = setting(52.0, 1.0, 170.0)
    """Full field of view of the stored image, degrees (square pixels).  The
    default sees the whole object cube [-0.5, 0.5]^3 from every view at
    distance 2 (51.3 degrees are enough); a smaller one makes the objects fill
    more of the image, and a model that reaches beyond what every view sees
    (:func:`s3d_data.cameras.view_radius`) is rejected with the fov it needs."""
    n_views: int = setting(24, 1, 360)
    """Views per model; view v has azimuth ``v * azimuth_step_deg``."""
    azimuth_step_deg: float = setting(15.0, 0.0, 360.0)
    """Azimuth increment between consecutive views, degrees."""
    elevation_min_deg: float = setting(0.0, -89.0, 89.0)
    """Lower bound of the uniform elevation draw, degrees."""
    elevation_max_deg: float = setting(40.0, -89.0, 89.0)
    """Upper bound of the uniform elevation draw, degrees."""
    znear: float = setting(0.05, 1e-4, 10.0)
    """Near clipping plane of the renderer, object units."""


@dataclass(frozen=True)
class LightingSpec(_Spec):
    """Lights: a key and a fill, attached to the camera (every view lit
    alike) or fixed to the object (``frame``)."""

    ambient: float = setting(0.35, 0.0, 10.0)
    """Ambient light intensity (grey)."""
    key_intensity: float = setting(2.5, 0.0, 100.0)
    """Directional key light intensity, shining from above-left of the camera."""
    fill_intensity: float = setting(1.0, 0.0, 100.0)
    """Directional fill light intensity, shining from the right of the camera."""
    frame: str = setting("camera", choices=("camera", "object"))
    """Where the lights are fixed: ``camera``, moving with every view, so
    each view is lit alike; ``object``, fixed in the object frame where the
    camera's lights are for the view from the front (azimuth 180°, the −z
    side of CONVENTIONS, elevation 30°), so the shading tells the front
    from the back (a view from behind sees the back in the fill and the
    ambient light only)."""


@dataclass(frozen=True)
class VoxelSpec(_Spec):
    """Solid voxel ground truth (see CONVENTIONS: voxel grid)."""

    resolution: int = setting(32, 4, 256)
    """Grid size N of the (N, N, N) occupancy grid."""
    close_holes: int = setting(1, 0, 8)
    """Surface gaps up to about ``2 * close_holes`` cells wide are sealed
    before the interior is filled; wider openings (a mug's mouth) stay open."""


@dataclass(frozen=True)
class SplitSpec(_Spec):
    """Per-model split fractions, assigned from a stable hash of the id."""

    train: float = setting(0.8, 0.0, 1.0)
    """Fraction of models in the train split (the mean shape's; the three
    fractions add up to 1)."""
    val: float = setting(0.1, 0.0, 1.0)
    """Fraction of models in the val split."""
    test: float = setting(0.1, 0.0, 1.0)
    """Fraction of models in the test split."""


@dataclass(frozen=True)
class ShardSpec(_Spec):
    """Shard files."""

    models_per_shard: int = setting(64, 1, 100_000)
    """Samples (models) per tar shard."""


@dataclass(frozen=True)
class AgreementSpec(_Spec):
    """Voxel/mask agreement check: a model below either threshold (median over
    its views) is flagged in the manifest."""

    min_iou: float = setting(0.6, 0.0, 1.0)
    """Minimum median IoU between projected voxels and mask."""
    min_coverage: float = setting(0.95, 0.0, 1.0)
    """Minimum median fraction of the mask covered by the projected voxels."""


@dataclass(frozen=True)
class AugmentSpec(_Spec):
    """Changes made to every model before it is normalised, drawn per model."""

    stretch: float = setting(0.0, 0.0, 2.0)
    """Largest |log| of a per-axis stretch: each model's x, y and z are scaled
    by exp(u), u uniform in [-stretch, stretch] per axis, drawn from (seed,
    model id) (:func:`s3d_data.frame.stretch_factors`), before the model is
    normalised to a longest side of 1, so a dataset holds proportions its
    source does not make.  0: off (every model as its source makes it).  The
    factors go into each sample's ``meta.json`` (``stretch``)."""


@dataclass(frozen=True)
class RenderSpec(_Spec):
    """Everything that determines a rendered dataset."""

    category: str = setting("mug")
    """Category name; also the dataset's folder name under ``--out``."""
    seed: int = setting(0, 0, 2**63 - 1)
    """Seed of every random draw (meshes, colours, elevations)."""
    source: SourceSpec = table(SourceSpec)
    repair: RepairSpec = table(RepairSpec)
    image: ImageSpec = table(ImageSpec)
    camera: CameraSpec = table(CameraSpec)
    lighting: LightingSpec = table(LightingSpec)
    voxels: VoxelSpec = table(VoxelSpec)
    splits: SplitSpec = table(SplitSpec)
    shards: ShardSpec = table(ShardSpec)
    agreement: AgreementSpec = table(AgreementSpec)
    augment: AugmentSpec = table(AugmentSpec)

    def check(self) -> None:
        s = self.splits
        total = s.train + s.val + s.test
        if abs(total - 1.0) > 1e-6:
            raise SpecError(f"[splits] train + val + test = {total:g}; they must add up to 1")
        c = self.camera
        if c.elevation_min_deg > c.elevation_max_deg:
            raise SpecError(f"[camera] elevation_min_deg = {c.elevation_min_deg} is above "
                            f"elevation_max_deg = {c.elevation_max_deg}")
        # Every normalised model (longest side 1) reaches at least 0.5 from its
        # centre; each model's own reach is checked when it is rendered.
        radius = math.sqrt(3) / 2
        if c.distance <= radius or view_radius(c.distance, c.fov_deg) < 0.5:
            raise SpecError(
                f"[camera] fov_deg = {c.fov_deg:g} at distance = {c.distance:g} cannot see a "
                f"whole model (longest side 1, so at least 0.5 from its centre); need fov_deg "
                f">= {fov_for_radius(c.distance, 0.5):.2f} (the whole cube [-0.5, 0.5]^3: "
                f"{fov_for_radius(c.distance, radius):.2f}) or a larger distance")
        if c.znear >= c.distance - radius:
            raise SpecError(f"[camera] znear = {c.znear:g} cuts into the object cube; "
                            f"it must be below distance - 0.866 = {c.distance - radius:.3f}")
        if not self.category or not self.category.replace("_", "").replace("-", "").isalnum():
            raise SpecError(f"category = {self.category!r}: use letters, digits, '-' and '_'")


def spec_from_dict(data: dict, origin: str = "<spec>") -> RenderSpec:
    """A :class:`RenderSpec` from nested plain data, every value checked;
    origin: named in error messages (usually the TOML file's path)."""
    return RenderSpec.from_dict(data, origin)


def load_spec(path: str | Path) -> RenderSpec:
    """Load a render spec from a TOML file.

    Raises :class:`SpecError` (a ValueError) naming the file for a missing or
    unreadable file, bad TOML, unknown keys, wrong types or values out of range.
    """
    return RenderSpec.load(path, "spec")
