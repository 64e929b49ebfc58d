"""Kill-safety, resume, parts + merge and executors, all compared byte for
byte with an uninterrupted single run."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from s3d_data import shards
from s3d_data.dataset import part_of, plan_slots, parse_part
from s3d_data.specs import load_spec

from .test_pipeline import s3d_data, small_spec

pytestmark = pytest.mark.gl


def tree_bytes(ds: Path):
    """Every file of a finished dataset (relative path -> bytes)."""
    return {str(p.relative_to(ds)): p.read_bytes() for p in sorted(ds.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ref")
    spec = small_spec(tmp, count=10, per_shard=2, seed=11)
    s3d_data("render", spec, "--out", tmp / "out", "--quiet", check=0)
    return spec, tmp / "out" / "mug"


def test_plan_and_parts_cover_every_model_once():
    spec = load_spec(Path(__file__).resolve().parents[2] / "render_specs" / "mug.toml")
    from s3d_data.sources import list_models
    slots = plan_slots(spec, list_models(spec)[:50])
    ids = [r.model_id for sl in slots for r in sl.items]
    assert sorted(ids) == sorted(set(ids)) and len(ids) == 50
    parts = [part_of(slots, (i, 3)) for i in (1, 2, 3)]
    assert sorted(sl.name for p in parts for sl in p) == sorted(sl.name for sl in slots)
    assert parse_part("2/3") == (2, 3)
    for bad in ("0/2", "3/2", "x", "1/0"):
        with pytest.raises(ValueError, match="--part"):
            parse_part(bad)


def _render_until(spec, out, slots):
    """``s3d-data render --workers 2`` in its own process group (SIGINT at its
    default, as in a terminal), returned once ``slots`` slots are finished."""
    cmd = [sys.executable, "-m", "s3d_data.cli", "render", str(spec), "--out", str(out),
           "--quiet", "--workers", "2"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    partial = out / "mug" / ".partial"
    deadline = time.time() + 300
    while time.time() < deadline and len(list(partial.glob("*.tar.json"))) < slots:
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before it could be stopped"
    return proc, partial


def test_sigkill_then_resume_is_byte_identical(reference, tmp_path):
    spec, ref_ds = reference
    out = tmp_path / "out"
    proc, partial = _render_until(spec, out, 2)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    done_before = len(list(partial.glob("*.tar.json")))
    assert not (out / "mug" / "manifest.json").exists()
    again = s3d_data("render", spec, "--out", out, "--quiet", check=0)
    assert "more were already done" in again.stdout
    assert done_before >= 2
    assert tree_bytes(out / "mug") == tree_bytes(ref_ds)


def test_ctrl_c_stops_workers_cleanly_then_resume_is_byte_identical(reference, tmp_path):
    """Ctrl-C (SIGINT to the whole process group, as a terminal sends it):
    exit 130 with one line, no worker traceback, no process left behind."""
    spec, ref_ds = reference
    out = tmp_path / "out"
    proc, _ = _render_until(spec, out, 1)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err, err
    time.sleep(0.5)
    with pytest.raises(ProcessLookupError):
        os.killpg(proc.pid, 0)  # no worker outlived the run
    s3d_data("render", spec, "--out", out, "--quiet", check=0)
    assert tree_bytes(out / "mug") == tree_bytes(ref_ds)


def test_parts_then_merge_equal_single_run(reference, tmp_path):
    spec, ref_ds = reference
    p1 = s3d_data("render", spec, "--out", tmp_path / "p1", "--part", "1/2", "--quiet", check=0)
    assert "belong to other parts" in p1.stdout
    s3d_data("render", spec, "--out", tmp_path / "p2", "--part", "2/2", "--quiet", check=0)
    assert not (tmp_path / "p1" / "mug" / "manifest.json").exists()
    proc = s3d_data("merge", tmp_path / "p1" / "mug", check=2)
    assert "shards are missing from the parts" in proc.stderr
    s3d_data("merge", tmp_path / "p1" / "mug", tmp_path / "p2" / "mug", "--out", tmp_path / "m", check=0)
    assert tree_bytes(tmp_path / "m" / "mug") == tree_bytes(ref_ds)
    # Parts sharing one folder: the last to finish writes the manifest.
    s3d_data("render", spec, "--out", tmp_path / "shared", "--part", "2/2", "--quiet", check=0)
    s3d_data("render", spec, "--out", tmp_path / "shared", "--part", "1/2", "--quiet", check=0)
    assert tree_bytes(tmp_path / "shared" / "mug") == tree_bytes(ref_ds)


def test_ray_executor_on_local_instance(reference, tmp_path):
    pytest.importorskip("ray")
    spec, ref_ds = reference
    proc = s3d_data("render", spec, "--out", tmp_path, "--executor", "ray", "--workers", "2",
                    "--quiet")
    assert proc.returncode == 0, proc.stderr
    assert tree_bytes(tmp_path / "mug") == tree_bytes(ref_ds)


def test_unfinished_run_of_another_spec_is_refused(reference, tmp_path):
    spec, _ = reference
    s3d_data("render", spec, "--out", tmp_path, "--part", "1/2", "--quiet", check=0)
    proc = s3d_data("render", spec, "--out", tmp_path, "--seed", "3", "--quiet", check=2)
    assert "unfinished run of another spec" in proc.stderr
    assert shards.MANIFEST not in os.listdir(tmp_path / "mug")


def test_model_over_the_time_limit_is_rejected_and_the_run_goes_on(tmp_path):
    import trimesh
    src = tmp_path / "meshes"
    src.mkdir()
    # ~1.3M faces: far past the limit; the box far within it, even on a busy machine.
    trimesh.creation.icosphere(subdivisions=8, radius=0.4).export(src / "big.ply")
    trimesh.creation.box((0.5, 0.3, 0.2)).export(src / "small.ply")
    spec = small_spec(tmp_path)
    spec.write_text(spec.read_text().replace('type = "procedural"', 'type = "procedural"\ntime_limit_s = 4'))
    proc = s3d_data("render", spec, "--source", src, "--out", tmp_path / "out", "--quiet", check=1)
    assert "rejected big (big.ply): took longer than the time limit of 4 s" in proc.stderr
    m = shards.read_manifest(tmp_path / "out" / "mug")
    assert list(m["models"]) == ["small"]
    assert m["rejected"] == [{"model_id": "big", "file": "big.ply",
                              "reason": "took longer than the time limit of 4 s"}]


def test_mirror_symmetry_finds_the_plane_of_a_mean_shape():
    from s3d_data.meanshape import mirror_symmetry
    n = 32
    c = (np.arange(n) + 0.5) / n - 0.5
    x, y, z = np.meshgrid(c, c, c, indexing="ij")
    mug = ((x ** 2 + z ** 2 < 0.05) | ((x > 0.2) & (x < 0.45) & (abs(z) < 0.05))).astype(np.float32)
    s = mirror_symmetry(mug)
    assert s["plane"] == "z" and s["mirror_iou"]["z"] == 1.0 and s["mirror_iou"]["x"] < 0.9
    lopsided = ((x > 0.1) & (z > 0.1)).astype(np.float32)
    assert mirror_symmetry(lopsided)["plane"] is None


def test_width_coupling_says_whether_depth_follows_width():
    from s3d_data.meanshape import width_coupling
    rng = np.random.default_rng(0)
    n = 32

    def boxes(widths, depths, height=20):
        g = np.zeros((len(widths), n, n, n), bool)
        for i, (w, d) in enumerate(zip(widths, depths)):
            g[i, (n - w) // 2:(n - w) // 2 + w, :height, (n - d) // 2:(n - d) // 2 + d] = True
        return g

    w = rng.integers(8, 30, 40)
    round_ones = boxes(w, w)                                   # a mug's body: depth = width
    assert width_coupling(round_ones) == 1.0
    drawn_apart = boxes(w, rng.integers(8, 30, 40))            # span and length drawn apart
    assert abs(width_coupling(drawn_apart)) < 0.4
    assert width_coupling(boxes(w, 38 - w)) < -0.9             # a longest side held at 1
    empty = np.zeros((1, n, n, n), bool)
    assert width_coupling(np.concatenate([round_ones[:3], empty])) == 1.0   # empty grids skipped
    assert width_coupling(round_ones[:2]) is None              # too few to measure
    assert width_coupling(boxes(w, np.full(40, 12))) is None   # a depth that never varies


def test_front_side_iou_says_whether_the_side_shows_other_parts_than_the_front():
    from s3d_data.meanshape import front_side_iou
    n = 32
    c = (np.arange(n) + 0.5) / n - 0.5
    x, y, z = np.meshgrid(c, c, c, indexing="ij")
    body = (x ** 2 + z ** 2 < 0.09) & (np.abs(y) < 0.3)        # round: the side is the front
    assert front_side_iou(body[None]) == 1.0
    # a seat and a back behind it (+z; the front is -z): from the side an L, from the front a block
    chair = ((np.abs(y + 0.05) < 0.04) | ((z > 0.3) & (y > -0.05))) & (np.abs(x) < 0.35) \
        & (np.abs(z) < 0.35) & (y < 0.45)
    sides = front_side_iou(chair[None])
    assert sides is not None and sides < 0.6
    empty = np.zeros((n, n, n), bool)
    assert front_side_iou(np.stack([body, empty])) == 1.0        # empty grids skipped
    assert front_side_iou(empty[None]) is None
    with pytest.raises(ValueError, match="front_side_iou"):
        front_side_iou(body)


def test_aligned_grids_have_the_median_box_and_their_mean_is_sharp():
    from s3d_data.meanshape import align_extents, occupied_extent
    n = 32
    g = (np.arange(n) + 0.5) / n - 0.5
    x, y, z = np.meshgrid(g, g, g, indexing="ij")

    def cylinder(r, h):
        return (np.sqrt(x ** 2 + z ** 2) < r) & (np.abs(y) < h)
    grids = np.stack([cylinder(0.2, 0.2), cylinder(0.3, 0.3), cylinder(0.25, 0.45),
                      np.zeros((n, n, n), bool)])
    out = align_extents(grids)
    assert out.shape == grids.shape and out.dtype == np.float32
    # the median box of the three: 16 x 20 x 16 cells, each grid on it; the empty one stays
    assert [occupied_extent(a > 0.5).tolist() for a in out[:3]] == [[16, 20, 16]] * 3
    assert not out[3].any()
    # the plain mean of the three is a blur; the aligned mean is nearly the one cylinder
    plain, aligned = grids[:3].mean(0), out[:3].mean(0)
    assert ((aligned > 0.1) & (aligned < 0.9)).sum() < 0.5 * ((plain > 0.1) & (plain < 0.9)).sum()


def test_shape_basis_modes_have_unit_variance_coefficients():
    from s3d_data.meanshape import mean_shape, shape_basis
    rng = np.random.default_rng(0)
    grids = rng.random((20, 8, 8, 8)) < 0.3
    mean = mean_shape(grids)
    B = shape_basis(grids, mean, 5)
    assert B.shape == (5, 8, 8, 8) and B.dtype == np.float32
    flat = B.reshape(5, -1).astype(np.float64)
    gram = flat @ flat.T
    assert np.allclose(gram - np.diag(np.diag(gram)), 0, atol=1e-5)      # orthogonal modes
    X = grids.reshape(20, -1) - mean.reshape(1, -1)
    coeff = X @ flat.T / np.diag(gram)
    np.testing.assert_allclose((coeff ** 2).mean(0), 1.0, rtol=1e-4)   # unit variance
    assert np.array_equal(B, shape_basis(grids, mean, 5))                # same bytes
    assert shape_basis(grids, mean, 50).shape[0] == 20                   # at most M modes
