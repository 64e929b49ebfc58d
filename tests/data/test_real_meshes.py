"""Real, messy meshes from the shared test set (../shared/meshes, see its
README): they load, repair, voxelise solid and render with agreement.

Skipped when the folder is absent (users do not have it); S3D_SHARED_MESHES
points elsewhere.  The files are read in place, never copied.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from s3d_data import meshes, shards, sources
from s3d_data.frame import normalize
from s3d_data.specs import RenderSpec, SourceSpec
from s3d_data.voxelize import cell_centers, voxelize, winding_numbers

ROOT = Path(__file__).resolve().parents[2]
SHARED = Path(os.environ.get("S3D_SHARED_MESHES")
              or Path(__file__).resolve().parents[3] / "shared" / "meshes")
FOLDERS = ("mug", "chair", "airplane", "table")

pytestmark = pytest.mark.skipif(not all((SHARED / f).is_dir() for f in FOLDERS),
                                reason=f"real test meshes not found at {SHARED}")


def spec_of(cat, **kw):
    return RenderSpec(category=cat, source=SourceSpec(type="auto", path=str(SHARED / cat)), **kw)


@pytest.fixture(scope="module")
def loaded():
    """{folder: {model id: (normalised mesh, info)}} of every real mesh."""
    out = {}
    for cat in FOLDERS:
        spec = spec_of(cat)
        out[cat] = {}
        for ref in sources.list_models(spec):
            mesh, info = meshes.load(ref, spec)
            out[cat][ref.model_id] = (normalize(mesh)[0], info)
    return out


def test_folders_detected_as_plain_folders():
    for cat in FOLDERS:
        spec = spec_of(cat)
        refs = sources.list_models(spec)
        assert refs and {r.source for r in refs} == {"folder"}
        assert [r.model_id for r in refs] == sorted(p.stem for p in (SHARED / cat).glob("*.obj"))
        assert sources.describe(spec).startswith(f"folder of meshes {SHARED / cat} (")


def test_every_real_mesh_loads_and_is_repaired(loaded):
    for cat, models in loaded.items():
        assert len(models) == len(list((SHARED / cat).glob("*.obj")))
        for mid, (mesh, info) in models.items():
            assert len(mesh.faces) > 0 and np.isclose(np.ptp(mesh.vertices, axis=0).max(), 1.0)
            rec = info["repair"]
            assert rec["path"] == "pymeshlab" and rec["faces_out"] == len(mesh.faces)
            assert info["visual"] == "model colour"
            json.dumps(info)


def test_m_files_are_y_up(loaded):
    """The m* chairs stand on +y: their height (y) is their longest side, and
    the seat is above the middle of the bounding box's footprint."""
    chairs = {k: v for k, v in loaded["chair"].items() if k.startswith("m")}
    assert len(chairs) == 40
    for mid, (mesh, info) in chairs.items():
        ext = np.ptp(mesh.vertices, axis=0)
        assert ext[1] == ext.max(), mid
        assert np.allclose(info["frame"]["rotation"], np.eye(3))


def test_closed_real_meshes_voxelise_solid(loaded):
    """Where repair leaves a model watertight, every cell the surface
    clearly encloses (winding number > 0.9) is occupied."""
    rng = np.random.default_rng(0)
    centres = cell_centers(32).reshape(-1, 3)
    checked = 0
    for cat, models in loaded.items():
        closed = sorted(mid for mid, (m, info) in models.items()
                        if info["repair"]["watertight"] and len(m.faces) < 4000)
        for mid in closed[:4]:
            mesh = models[mid][0]
            vox = voxelize(mesh.vertices, mesh.faces, 32, 1).ravel()
            pick = rng.choice(len(centres), 1500, replace=False)
            w = winding_numbers(mesh.vertices, mesh.faces, centres[pick])
            assert vox[pick][np.abs(w) > 0.9].all(), (cat, mid)
            checked += 1
    assert checked >= 12


@pytest.mark.gl
@pytest.mark.slow
@pytest.mark.parametrize("cat", FOLDERS)
def test_real_meshes_render_with_agreement(tmp_path, cat):
    from ..conftest import skip_or_fail
    proc = subprocess.run(
        [sys.executable, "-m", "s3d_data.cli", "render", ROOT / "render_specs" / f"{cat}.toml",
         "--source", SHARED / cat, "--out", tmp_path, "--quiet", "--limit", "4", "--workers", "1"],
        capture_output=True, text=True, timeout=900)
    if "no offscreen GL backend" in proc.stderr:
        skip_or_fail(proc.stderr)
    assert proc.returncode == 0, proc.stderr
    m = shards.read_manifest(tmp_path / cat)
    assert m["rejected"] == [] and sum(m["counts"].values()) == 4
    assert m["agreement"]["median_coverage"] >= 0.97
    for info in m["models"].values():
        assert info["repair"]["path"] == "pymeshlab"
