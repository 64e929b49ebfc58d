"""s3d data toolkit: mesh sets in, rendered training data out (CONVENTIONS.md).

The public API, re-exported here (each name loads its module on first use,
so ``import s3d_data`` stays light and ``s3d_data.cameras`` needs no GL or
mesh library):

- specs: :class:`RenderSpec`, :func:`load_spec`, :func:`spec_from_dict`,
  :func:`resolve_spec` (command-line overrides), :class:`SpecError`;
- datasets: :func:`render_dataset`, :func:`merge_parts`, :func:`build_images`
  (photographs, Pix3D), :func:`meanshape_dataset`, :func:`meanshape_surface`;
- a category's statistics from its voxels: :func:`shape_basis` (modes about
  the mean shape), :func:`width_coupling` (how far depth follows width),
  :func:`front_side_iou` (how alike the front and the side look), :func:`occupied_extent`,
  :func:`align_extents` (grids stretched to the median proportions);
- photos: :func:`crop_object` (the one crop of ``s3d-data images`` and ``s3d-predict``);
- reading: :func:`iter_views`, :func:`iter_samples`, :func:`read_manifest`,
  :class:`DatasetError`;
- geometry: :func:`camera_center`, :func:`look_at`, :func:`rotation_from_angles`,
  :func:`extrinsics`, :func:`intrinsics`, :func:`normalize` (the object frame),
  :func:`stretch_factors` (``[augment] stretch``);
- rendering: :class:`Renderer`, :func:`choose_backend`, :class:`RenderError`;
- sources: :func:`list_models`, :class:`MeshRef`, :class:`SourceError`,
  :class:`MeshError`, the procedural catalogue (:func:`generate`,
  :func:`export`, :func:`categories`).
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "RenderSpec": "specs", "load_spec": "specs", "spec_from_dict": "specs",
    "SpecError": "specs", "resolve_spec": "pipeline",
    "render_dataset": "dataset", "merge_parts": "dataset", "RenderSummary": "dataset",
    "build_images": "images", "crop_object": "crop", "meanshape_dataset": "meanshape",
    "meanshape_surface": "meanshape", "shape_basis": "meanshape", "width_coupling": "meanshape",
    "front_side_iou": "meanshape",
    "occupied_extent": "meanshape", "align_extents": "meanshape",
    "iter_views": "shards", "iter_samples": "shards", "read_manifest": "shards",
    "DatasetError": "shards",
    "camera_center": "cameras", "look_at": "cameras", "rotation_from_angles": "cameras",
    "extrinsics": "cameras", "intrinsics": "cameras", "normalize": "frame",
    "stretch_factors": "frame",
    "Renderer": "render", "choose_backend": "render", "RenderError": "render",
    "list_models": "sources", "MeshRef": "sources", "SourceError": "sources",
    "MeshError": "meshes",
    "generate": "procedural", "export": "procedural", "categories": "procedural",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 's3d_data' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return __all__
