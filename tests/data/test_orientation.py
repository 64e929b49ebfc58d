"""Orientation files: the format and its checks, and the loader applying and
recording them (sources, meshes, the manifest)."""

import json

import numpy as np
import pytest

from s3d_data import meshes, orientation, sources
from s3d_data.frame import normalize
from s3d_data.orientation import OrientationError, read_orientation, rotation_from_axes
from s3d_data.specs import RenderSpec, SourceSpec

from .test_sources import arrow_v2, obj_text

# The arrow (up +y, nose to -z, foot to +x) written lying on its back: the
# file's +z is its up and the file's +y its front.
LYING = rotation_from_axes([0, 0, 1], [0, 1, 0])


def write(path, text):
    path.write_text(text)
    return path


def folder_of_arrows(root, lying=("lying",), upright=("upright",)):
    """A folder with the arrow as it is and turned by LYING.T (so LYING brings it back)."""
    root.mkdir(parents=True, exist_ok=True)
    for name in upright:
        (root / f"{name}.obj").write_text(obj_text(arrow_v2()))
    for name in lying:
        m = arrow_v2()
        T = np.eye(4)
        T[:3, :3] = LYING.T
        m.apply_transform(T)
        (root / f"{name}.obj").write_text(obj_text(m))
    return root


def spec_for(root, **kw):
    return RenderSpec(category="mug", source=SourceSpec(type="auto", path=str(root), **kw))


# ---------------------------------------------------------------- the format

def test_rotation_from_axes_takes_up_to_y_and_front_to_minus_z():
    R = rotation_from_axes([0, 0, 1], [0, 1, 0])
    assert np.allclose(R @ [0, 0, 1], [0, 1, 0]) and np.allclose(R @ [0, 1, 0], [0, 0, -1])
    assert np.isclose(np.linalg.det(R), 1.0) and np.allclose(R @ R.T, np.eye(3))
    # Any vectors: normalised, front made exactly perpendicular.
    R2 = rotation_from_axes([0, 2, 0.01], [0, 0.01, -3])
    assert np.allclose(R2, np.eye(3), atol=0.01)


def test_entries_of_every_kind(tmp_path):
    path = write(tmp_path / "o.toml", f'''
format = "{orientation.FORMAT}"
[models.a]
up = "+z"
front = "+y"
note = "lying on its back"
[models.b]
up = [0, 1, 0]
front = [0.0, 0.02, -1]
[models.c]
rotation = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]
[models.d]
skip = "  torn   in two "
''')
    got = read_orientation(path)
    assert set(got) == {"a", "b", "c", "d"}
    assert np.allclose(got["a"].matrix(), LYING)
    assert got["a"].origin == f"{path} [models.a] (up +z, front +y)"
    assert np.allclose(got["b"].matrix(), np.eye(3), atol=0.03)
    assert np.allclose(got["b"].matrix() @ got["b"].matrix().T, np.eye(3))
    assert np.allclose(got["c"].matrix(), [[0, 0, 1], [0, 1, 0], [-1, 0, 0]])
    assert got["d"].skip == "torn in two" and got["d"].rotation is None


@pytest.mark.parametrize("body, words", [
    ('[models.a]\nup = "+z"\n', r"\[models.a\]: up needs front"),
    ('[models.a]\nfront = "+z"\n', r"\[models.a\]: front needs up"),
    ('[models.a]\nup = "+z"\nfront = "-z"\n', r"\[models.a\] front: 0.0 degrees from up"),
    ('[models.a]\nup = "+z"\nfront = [0, 0.2, 1]\n', r"front: 11.3 degrees from up"),
    ('[models.a]\nup = "+w"\nfront = "+x"\n', r"\[models.a\] up = '\+w': expected one of"),
    ('[models.a]\nup = [0, 0, 0]\nfront = "+x"\n', r"up = \[0, 0, 0\]: not a direction"),
    ('[models.a]\nup = [0, 1]\nfront = "+x"\n', r"up = \[0, 1\]: expected one of"),
    ('[models.a]\nup = "+y"\nfront = "-z"\nrotation = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]\n',
     r"give up and front, or rotation, or skip \(found front, rotation, up\)"),
    ('[models.a]\nrotation = [[1, 0, 0], [0, 1, 0], [0, 0, -1]]\n', r"rotation: a mirror"),
    ('[models.a]\nrotation = [[1, 0, 0], [0, 2, 0], [0, 0, 1]]\n', r"rotation: not a rotation"),
    ('[models.a]\nrotation = [[1, 0, 0], [0, 1, 0]]\n', r"rotation: expected three rows"),
    ('[models.a]\nskip = ""\n', r"\[models.a\] skip: expected the reason"),
    ('[models.a]\nup = "+y"\nfront = "-z"\nflip = true\n', r"\[models.a\] flip: unknown key"),
    ('[models.a]\nnote = 3\nskip = "x"\n', r"\[models.a\] note: expected a string"),
    ('[models]\na = 3\n', r"\[models.a\]: expected a table"),
    ('format = "s3d-orientation/9"\n[models.a]\nskip = "x"\n', r"format = 's3d-orientation/9'"),
    ('[model.a]\nskip = "x"\n', r"model: unknown key; allowed keys: format, models"),
    ('format = "s3d-orientation/1"\n', r"no \[models.<id>\] tables"),
    ('[models.a\nskip = "x"\n', r"not valid TOML"),
])
def test_bad_entries_are_refused_with_file_key_and_reason(tmp_path, body, words):
    path = write(tmp_path / "bad.toml", body)
    with pytest.raises(OrientationError, match=words) as e:
        read_orientation(path)
    assert str(e.value).startswith(str(path))
    with pytest.raises(OrientationError, match="no such orientation file"):
        read_orientation(tmp_path / "missing.toml")


def test_written_files_read_back(tmp_path):
    entries = [orientation.entry_lines("a", up=[0, 0, 1], front=[0, 1, 0], note='say "hi"'),
               orientation.entry_lines("b", up=[0.6, 0.8, 0], front=[0, 0, -1]),
               orientation.entry_lines("c", skip="broken")]
    path = write(tmp_path / "o.toml", orientation.orientation_text(entries, ["made here", ""]))
    got = read_orientation(path)
    assert np.allclose(got["a"].matrix(), LYING)
    assert np.allclose(got["b"].matrix() @ [0.6, 0.8, 0], [0, 1, 0], atol=1e-4)
    assert got["c"].skip == "broken"
    assert path.read_text().startswith("# made here\n#\nformat = ")


# ---------------------------------------------------------------- the loader

def test_file_beside_the_folder_is_applied_and_recorded(tmp_path):
    root = folder_of_arrows(tmp_path / "f", lying=("lying", "broken"))
    write(root / "orientation.toml", '[models.lying]\nup = "+z"\nfront = "+y"\n'
                                     '[models.broken]\nskip = "two parts, no up"\n')
    spec = spec_for(root)
    refs = {r.model_id: r for r in sources.list_models(spec)}
    assert refs["upright"].orientation is None
    assert "orientation file" in sources.describe(spec) and "2 of 3 models (1 left out)" in \
        sources.describe(spec)
    upright, info_u = meshes.load(refs["upright"], spec)
    lying, info_l = meshes.load(refs["lying"], spec)
    assert np.allclose(normalize(lying)[0].vertices, normalize(upright)[0].vertices, atol=1e-5)
    assert np.allclose(info_l["frame"]["rotation"], LYING)
    assert info_l["frame"]["from"] == (f"orientation file {root / 'orientation.toml'} "
                                       "[models.lying] (up +z, front +y)")
    assert info_u["frame"]["from"].startswith("folder default")
    json.dumps(info_l)
    with pytest.raises(meshes.MeshError, match="left out by the orientation file: two parts"):
        meshes.load(refs["broken"], spec)


def test_spec_names_the_file_none_turns_it_off_and_the_sha_pins_it(tmp_path):
    root = folder_of_arrows(tmp_path / "f")
    beside = write(root / "orientation.toml", '[models.lying]\nskip = "beside"\n')
    other = write(tmp_path / "mine.toml", '[models.lying]\nup = "+z"\nfront = "+y"\n')
    assert sources.orientation_path(spec_for(root)) == beside
    assert sources.orientation_path(spec_for(root, orientation=str(other))) == other
    assert sources.orientation_path(spec_for(root, orientation="none")) is None
    refs = {r.model_id: r for r in sources.list_models(spec_for(root, orientation="none"))}
    assert refs["lying"].orientation is None
    pinned = sources.pin_orientation(spec_for(root, orientation=str(other)))
    assert pinned.source.orientation == str(other)
    assert len(pinned.source.orientation_sha256) == 64
    assert pinned.digest() != spec_for(root, orientation=str(other)).digest()
    assert sources.pin_orientation(pinned) == pinned
    # Found beside the folder, the pinned spec names it.
    assert sources.pin_orientation(spec_for(root)).source.orientation == str(beside)
    # An edited file no longer matches the spec that pinned it.
    write(other, '[models.lying]\nup = "+z"\nfront = "-y"\n')
    with pytest.raises(sources.SourceError, match="it was edited since"):
        sources.pin_orientation(pinned)
    with pytest.raises(sources.SourceError, match="it was edited since"):
        sources.list_models(pinned)


def test_unusable_orientation_files_stop_before_work(tmp_path):
    root = folder_of_arrows(tmp_path / "f")
    with pytest.raises(sources.SourceError, match="orientation file .*nothere.toml does not exist"):
        sources.list_models(spec_for(root, orientation=str(tmp_path / "nothere.toml")))
    write(root / "orientation.toml", '[models.lyin]\nskip = "typo"\n')
    with pytest.raises(sources.SourceError, match=r"\[models.lyin\]: no such model in the source"):
        sources.list_models(spec_for(root))
    write(root / "orientation.toml", '[models.lying]\nup = "+z"\n')
    with pytest.raises(sources.SourceError, match=r"orientation.toml: \[models.lying\]: up needs"):
        sources.list_models(spec_for(root))
    proc = RenderSpec(category="mug", source=SourceSpec(orientation=str(root / "orientation.toml")))
    with pytest.raises(sources.SourceError, match="an orientation file is for mesh sources"):
        sources.list_models(proc)
    with pytest.raises(sources.SourceError, match="an orientation file is for mesh sources"):
        sources.pin_orientation(proc)


def test_shapenet_v1_entry_replaces_the_default_rotation(tmp_path):
    from .test_sources import HASHES, shapenet_tree
    root = shapenet_tree(tmp_path / "sn", "v1")
    write(root / "orientation.toml", f'[models.{HASHES[0]}]\nup = "+y"\nfront = "-z"\n')
    spec = spec_for(root)
    ref = next(r for r in sources.list_models(spec) if r.model_id == HASHES[0])
    _, info = meshes.load(ref, spec)
    assert np.allclose(info["frame"]["rotation"], np.eye(3))  # the entry, not v1's default turn
    other = next(r for r in sources.list_models(spec) if r.model_id == HASHES[1])
    assert np.allclose(meshes.load(other, spec)[1]["frame"]["rotation"],
                       meshes.frame_rotation("shapenet-v1"))


def test_refs_with_orientations_pickle_for_workers(tmp_path):
    import pickle
    root = folder_of_arrows(tmp_path / "f")
    write(root / "orientation.toml", '[models.lying]\nup = "+z"\nfront = "+y"\n')
    refs = sources.list_models(spec_for(root))
    assert any(r.orientation is not None for r in refs)
    assert pickle.loads(pickle.dumps(refs)) == refs
