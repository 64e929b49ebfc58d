from pathlib import Path

import pytest

from s3d_data.specs import RenderSpec, SpecError, load_spec, spec_from_dict

SPECS = sorted(Path(__file__).resolve().parents[2].joinpath("render_specs").glob("*.toml"))


@pytest.mark.parametrize("path", SPECS, ids=lambda p: p.name)
def test_committed_specs_load(path):
    spec = load_spec(path)
    assert spec.category == path.stem
    assert spec.image.size == 64 and spec.voxels.resolution == 32
    assert spec.camera.n_views == 24 and spec.camera.azimuth_step_deg == 15


def _write(tmp_path, text):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("text, needle", [
    ('[camera]\nfovv = 50\n', r"bad.toml: \[camera\] fovv: unknown key; allowed keys: distance, fov_deg"),
    ('colour = 1\n', r"bad.toml: colour: unknown key"),
    ('[image]\nsize = 3\n', r"bad.toml: \[image\] size = 3 is out of range; allowed 8 <= size <= 1024"),
    ('[image]\nsize = "64"\n', r"\[image\] size = '64': expected int"),
    ('[image]\nsupersample = 2.5\n', r"\[image\] supersample = 2.5: expected int"),
    ('[image]\nbackground = [1, 1]\n', r"\[image\] background = \[1, 1\]: expected a list of 3"),
    ('[image]\nbackground = [1, 2, 1]\n', r"background\[1\] = 2.0 is out of range"),
    ('[splits]\ntrain = 0.9\n', r"train \+ val \+ test = 1.1"),
    ('[camera]\nfov_deg = 28\n', r"fov_deg = 28 at distance = 2 cannot see a whole model .*need fov_deg >= 28.96 "
                                 r"\(the whole cube \[-0.5, 0.5\]\^3: 51.32\)"),
    ('[camera]\nelevation_min_deg = 50\n', r"elevation_min_deg = 50.0 is above"),
    ('[source]\ntype = "shapenet"\n', r"\[source\] type = 'shapenet': allowed values are 'procedural'"),
    ('camera = 3\n', r"\[camera\]: expected a table, got 3"),
    ('[voxels\nresolution = 32\n', r"bad.toml: not valid TOML"),
    ('[voxels]\nresolution = nan\n', r"resolution = nan: expected int"),
    ('[camera]\ndistance = inf\n', r"distance = inf: expected float"),
])
def test_spec_errors_name_file_key_and_range(tmp_path, text, needle):
    with pytest.raises(SpecError, match=needle):
        load_spec(_write(tmp_path, text))


def test_missing_file(tmp_path):
    with pytest.raises(SpecError, match="nope.toml: no such spec file"):
        load_spec(tmp_path / "nope.toml")


def test_defaults_roundtrip_and_digest():
    spec = spec_from_dict({"category": "mug", "camera": {"distance": 2.5, "fov_deg": 45}})
    assert spec.camera.distance == 2.5 and isinstance(spec.camera.fov_deg, float)
    assert spec_from_dict(spec.to_dict()) == spec
    assert spec.digest() == spec_from_dict(spec.to_dict()).digest()
    assert spec.digest() != RenderSpec().digest()
    with pytest.raises(Exception):
        spec.seed = 3  # frozen



class _Rendered(Exception):
    """Raised by the stub renderer: the model passed the reach check."""


class _StubRenderer:
    def render_images(self, *args, **kwargs):
        raise _Rendered


def test_a_narrow_fov_loads_and_rejects_only_the_models_it_clips(monkeypatch):
    """fov 30 at d = 2 sees radius 0.518 about the centre: a model that reaches
    farther is rejected before any GL work, with the fov that keeps it."""
    import trimesh
    from s3d_data import cameras, pipeline
    from s3d_data.sources import MeshRef

    spec = spec_from_dict({"category": "box", "camera": {"fov_deg": 30.0}})
    assert cameras.view_radius(2.0, 30.0) == pytest.approx(0.5176, abs=1e-4)
    assert cameras.fov_for_radius(2.0, cameras.view_radius(2.0, 30.0)) == pytest.approx(30.0)
    ref = MeshRef("m0", "box", "folder", path="box.obj")
    # longest side 1 after normalisation: reaches 0.505, then 0.714
    monkeypatch.setattr(pipeline.meshes, "load",
                        lambda ref, spec: (trimesh.creation.box((1.0, 0.1, 0.1)), {}))
    with pytest.raises(_Rendered):
        pipeline.render_model(ref, spec, _StubRenderer())
    monkeypatch.setattr(pipeline.meshes, "load",
                        lambda ref, spec: (trimesh.creation.box((1.0, 1.0, 0.2)), {}))
    out = pipeline.render_model(ref, spec, _StubRenderer())
    assert out.result.error.startswith("reaches 0.714 from its centre, beyond the 0.518")
    assert out.result.error.endswith("fov_deg >= 41.9 keeps it")
    assert out.result.file == "box.obj" and out.images == ()
