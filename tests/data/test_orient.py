"""``s3d-data orient``: proposals for procedural meshes turned on purpose
recover their turns; the command writes a file the loader reads back and a
contact sheet, and refuses to overwrite or to guess."""

import numpy as np
import pytest
from PIL import Image

from s3d_data import meshes, orient, procedural, sources
from s3d_data.frame import normalize
from s3d_data.orientation import read_orientation, rotation_from_axes
from s3d_data.specs import RenderSpec, SourceSpec

from .test_sources import s3d_data as run

# x_file = TURNS[i] @ x_object: on its back, upside down, on its side, and
# an arbitrary turn (so no file axis is the up axis).
TURNS = [rotation_from_axes([0, 0, 1], [0, 1, 0]).T,
         rotation_from_axes([0, -1, 0], [0, 0, 1]).T,
         rotation_from_axes([1, 0, 0], [0, 0, -1]).T,
         rotation_from_axes([0.3, 0.9, -0.3], [0.2, 0.25, 0.95]).T]
# Models not among the exemplars orient compares with (indices 0..39).
MODELS = {"chair": (101, 102, 103, 104), "mug": (101, 102, 103, 104)}


def turned_folder(root, category):
    """Procedural models of ``category`` written turned by TURNS; {id: turn}."""
    root.mkdir(parents=True)
    turns = {}
    for index, turn in zip(MODELS[category], TURNS):
        mesh = normalize(procedural.generate(category, 0, index)[0])[0]
        T = np.eye(4)
        T[:3, :3] = turn
        mesh.apply_transform(T)
        mid = procedural.model_id(category, index)
        procedural.write_mesh(mesh, root, mid)
        turns[mid] = turn
    return turns


def angle(a, b):
    return np.degrees(np.arccos(np.clip(np.dot(a, b), -1, 1)))


def test_axis_rotations_and_grid_turns():
    assert len(orient.AXIS_ROTATIONS) == 24
    assert len({tuple(R.ravel()) for R in orient.AXIS_ROTATIONS}) == 24
    grid = np.zeros((4, 4, 4), bool)
    grid[3, 0, 1] = True  # the cell centred at p
    p = (np.array([3, 0, 1]) + 0.5) / 4 - 0.5
    for R in orient.AXIS_ROTATIONS:
        q = R @ p
        want = tuple(np.floor((q + 0.5) * 4).astype(int))
        assert orient.rotate_grid(grid, R)[want]


@pytest.mark.parametrize("category", ["chair", "mug"])
def test_proposals_undo_the_turns(tmp_path, category):
    turns = turned_folder(tmp_path / category, category)
    exemplars = orient.exemplar_grids(category, count=16)
    spec = RenderSpec(category=category, source=SourceSpec(type="auto", path=str(tmp_path / category)))
    for ref in sources.list_models(spec):
        mesh, _ = meshes.load(ref, spec)
        p = orient.propose(mesh, exemplars, category)
        truth = turns[ref.model_id].T  # x_object = truth @ x_file
        assert angle(p.rotation[1], truth[1]) < 8, (ref.model_id, p)
        assert angle(p.rotation[2], truth[2]) < 20, (ref.model_id, p)
        assert 0 < p.score <= 1 and p.up_margin >= 0 and p.front_margin >= 0


@pytest.mark.gl
@pytest.mark.slow
def test_cli_writes_a_file_the_loader_applies_and_a_sheet(tmp_path):
    from ..conftest import skip_or_fail
    folder = tmp_path / "chair"
    turns = turned_folder(folder, "chair")
    proc = run("orient", folder, "--quiet")
    if "no offscreen GL backend" in proc.stderr:
        skip_or_fail(proc.stderr)
    assert proc.returncode == 0, proc.stderr
    out, sheet = folder / "orientation.toml", folder / "orientation.png"
    assert f"4 proposals -> {out}" in proc.stdout and str(sheet) in proc.stdout
    entries = read_orientation(out)
    assert set(entries) == set(turns)
    assert all("proposed from the" in line for line in out.read_text().splitlines()
               if line.startswith("note"))
    w, h = Image.open(sheet).size
    assert (w, h) == (6 * (2 * 128 + 4), 14 + 128 + 4)  # one row of six tiles: two views, a label
    # Found beside the folder, the file turns every model back upright.
    spec = sources.pin_orientation(RenderSpec(category="chair",
                                              source=SourceSpec(type="auto", path=str(folder))))
    for ref in sources.list_models(spec):
        R = np.asarray(ref.orientation.rotation)
        assert angle(R[1], turns[ref.model_id].T[1]) < 8
    # Never overwritten without --overwrite, never a traceback.
    before = out.read_bytes()
    proc = run("orient", folder, "--quiet")
    assert proc.returncode == 2 and "exists; pass --overwrite" in proc.stderr
    assert "Traceback" not in proc.stderr and out.read_bytes() == before
    proc = run("orient", folder, "--quiet", "--category", "bottle")
    assert proc.returncode == 2 and "give one of airplane, car, chair" in proc.stderr
    proc = run("orient", tmp_path / "missing", "--category", "chair", "--quiet")
    assert proc.returncode == 2 and "does not exist" in proc.stderr
    other = tmp_path / "elsewhere" / "chairs.toml"
    proc = run("orient", folder, "--out", other, "--overwrite", "--quiet")
    assert proc.returncode == 0 and other.is_file() and other.with_suffix(".png").is_file()
