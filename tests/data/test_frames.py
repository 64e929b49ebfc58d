"""Every source in one object frame (CONVENTIONS: y up, front -z): one
procedural chair put through the procedural source, a ShapeNet-v2-layout
tree holding it as ``model_normalized.obj``, a plain folder, and a plain
folder holding it lying on its back with an orientation file, renders the
same mask at az = 0 (the camera on +z, behind the chair)."""

import shutil

import numpy as np
import pytest

from s3d_data import pipeline, procedural, shards, sources
from s3d_data.orientation import rotation_from_axes
from s3d_data.specs import CameraSpec, RenderSpec, SourceSpec

HASH = "5e2f10c4a1b3d6e7f8091a2b3c4d5e6f"
MODEL = procedural.model_id("chair", 0)


def spec_of(source, **kw):
    camera = CameraSpec(n_views=2, azimuth_step_deg=180.0, elevation_min_deg=15.0,
                        elevation_max_deg=15.0)
    return RenderSpec(category="chair", camera=camera, source=source, **kw)


def write_sources(tmp_path):
    """{name: spec} of the four sources, each holding the same chair."""
    flat = tmp_path / "folder"
    (obj,) = procedural.export("chair", 1, flat)
    mtl = obj.with_suffix(".mtl")
    v2 = tmp_path / "v2" / "03001627" / HASH / "models"
    v2.mkdir(parents=True)
    shutil.copy(obj, v2 / "model_normalized.obj")
    shutil.copy(mtl, v2 / mtl.name)
    lying = tmp_path / "lying"
    lying.mkdir()
    # The chair on its back: the file's +z is its up, the file's +y its front.
    R = rotation_from_axes([0, 0, 1], [0, 1, 0])
    lines = []
    for line in obj.read_text().splitlines():
        if line.startswith("v "):
            x = R.T @ np.array([float(c) for c in line.split()[1:4]])
            line = f"v {x[0]:.7f} {x[1]:.7f} {x[2]:.7f}"
        lines.append(line)
    (lying / obj.name).write_text("\n".join(lines) + "\n")
    shutil.copy(mtl, lying / mtl.name)
    (lying / "orientation.toml").write_text(f'[models.{MODEL}]\nup = "+z"\nfront = "+y"\n')
    return {
        "procedural": spec_of(SourceSpec(type="procedural", count=1)),
        "shapenet-v2": spec_of(SourceSpec(type="auto", path=str(tmp_path / "v2"))),
        "folder": spec_of(SourceSpec(type="auto", path=str(flat))),
        "folder + orientation file": spec_of(SourceSpec(type="auto", path=str(lying))),
    }


@pytest.mark.gl
def test_one_chair_from_every_source_has_one_azimuth_origin(tmp_path, renderer):
    masks = {}
    for name, spec in write_sources(tmp_path).items():
        spec = sources.pin_orientation(spec)
        (ref,) = sources.list_models(spec)
        assert ref.source == name.split(" ")[0]
        res = pipeline.process_model(ref, spec, renderer)
        assert res.error is None, (name, res.error)
        fields = {k.split(".", 1)[1]: v for k, v in res.files.items()}
        views = shards.decode_sample(ref.model_id, fields)["views"]
        assert [v["azimuth"] for v in views] == [0.0, 180.0]
        masks[name] = [v["mask"] for v in views]
        if name == "folder + orientation file":
            assert res.frame["from"].startswith("orientation file ")
    base = masks.pop("procedural")
    for name, got in masks.items():
        for v in range(2):
            iou = np.minimum(base[v], got[v]).sum() / np.maximum(base[v], got[v]).sum()
            assert iou > 0.99, (name, v, iou)
    # The two views differ (the chair is not symmetric front to back), so
    # agreeing at az = 0 is agreeing on the azimuth origin.
    iou = np.minimum(base[0], np.fliplr(base[1])).sum() / np.maximum(base[0],
                                                                     np.fliplr(base[1])).sum()
    assert iou < 0.95
