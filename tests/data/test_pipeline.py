"""End to end through the ``s3d-data`` command line, as a user runs it."""

import hashlib
import io
import json
import os
import subprocess
import sys
import tarfile
from pathlib import Path

import numpy as np
import pytest

from s3d_data import shards
from s3d_data.pipeline import split_of
from s3d_data.specs import SplitSpec

from ..conftest import skip_or_fail

ROOT = Path(__file__).resolve().parents[2]
SPEC = (ROOT / "render_specs" / "mug.toml").read_text()

pytestmark = pytest.mark.gl


def s3d_data(*args, check=None, env=None):
    """Run the CLI; env: variables to set (None: to unset) over this process's."""
    proc = subprocess.run([sys.executable, "-m", "s3d_data.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=900,
                          env=None if env is None else {
                              k: v for k, v in {**os.environ, **env}.items() if v is not None})
    if check is not None and proc.returncode != check:
        raise AssertionError(f"exit {proc.returncode}, wanted {check}\n{proc.stdout}\n{proc.stderr}")
    return proc


def small_spec(tmp, count=8, per_shard=3, seed=0):
    text = SPEC.replace("count = 2000", f"count = {count}")
    text = text.replace("models_per_shard = 64", f"models_per_shard = {per_shard}")
    text = text.replace("seed = 0", f"seed = {seed}")
    path = Path(tmp) / f"mug-{count}-{per_shard}-{seed}.toml"
    path.write_text(text)
    return path


@pytest.fixture(scope="session")
def dataset(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("render")
    proc = s3d_data("render", small_spec(tmp), "--out", tmp / "out", "--quiet")
    if proc.returncode != 0 and "no offscreen GL backend" in proc.stderr:
        skip_or_fail(proc.stderr)
    assert proc.returncode == 0, proc.stderr
    return tmp / "out" / "mug", proc


def test_layout_and_manifest(dataset):
    ds, proc = dataset
    assert "mug: 8 models, 192 views, 0 rejected" in proc.stdout
    m = shards.read_manifest(ds)
    assert m["spec"]["source"]["count"] == 8 and m["seed"] == 0
    assert m["versions"]["trimesh"] and m["versions"]["pyrender"] == "0.1.45"
    assert m["backend"] in ("egl", "osmesa") and m["rejected"] == []
    assert sum(m["counts"].values()) == 8
    for entry in m["shards"]:
        path = ds / entry["path"]
        assert path.name.startswith(entry["split"] + "-") and path.suffix == ".tar"
        assert hashlib.sha256(path.read_bytes()).hexdigest() == entry["sha256"]
    assert sorted(p.name for p in (ds / "shards").iterdir()) == sorted(
        Path(e["path"]).name for e in m["shards"])
    assert (ds / "meanshape.npy").is_file()
    # Splits per model from the id's hash.
    for mid, info in m["models"].items():
        assert info["split"] == split_of(mid, SplitSpec())
        assert len(info["iou"]) == len(info["coverage"]) == 24
    # The agreement check on procedural mugs.
    assert m["agreement"]["median_iou"] >= 0.8
    assert m["agreement"]["median_coverage"] >= 0.97
    assert m["flagged"] == []


def test_views_follow_conventions(dataset):
    ds, _ = dataset
    views = list(shards.iter_views(ds, "train"))
    assert views and all(v["split"] == "train" for v in views)
    v = views[5]
    assert v["rgb"].shape == (64, 64, 3) and v["mask"].shape == (64, 64)
    assert v["depth"].dtype == np.float32 and v["voxels"].shape == (32, 32, 32)
    assert v["azimuth"] == 75.0 and 0 <= v["elevation"] <= 40
    from s3d_data.cameras import extrinsics, intrinsics
    R, t = extrinsics(v["azimuth"], v["elevation"], 2.0)
    np.testing.assert_allclose(v["R"], R, atol=1e-12)
    np.testing.assert_allclose(v["K"], intrinsics(64, 52.0))


def test_meanshape_is_mean_of_train_voxels(dataset):
    ds, _ = dataset
    m = shards.read_manifest(ds)
    grids = []
    for e in m["shards"]:
        if e["split"] != "train":
            continue
        with tarfile.open(ds / e["path"]) as tar:
            for name in tar.getnames():
                if name.endswith(".voxels.npy"):
                    grids.append(np.load(io.BytesIO(tar.extractfile(name).read())))
    expected = np.mean(np.stack(grids).astype(np.float64), axis=0).astype(np.float32)
    got = np.load(ds / "meanshape.npy")
    assert got.dtype == np.float32 and got.shape == (32, 32, 32)
    np.testing.assert_allclose(got, expected, atol=1e-7)
    assert m["meanshape"]["train_models"] == len(grids) == m["counts"]["train"]

    proc = s3d_data("meanshape", ds, check=0)
    assert f"mean of {len(grids)} train models" in proc.stdout
    np.testing.assert_allclose(np.load(ds / "meanshape.npy"), expected, atol=1e-7)
    for name in ("meanshape.png", "meanshape.obj"):
        assert (ds / name).stat().st_size > 0
    assert shards.read_manifest(ds)["meanshape"]["png"] == "meanshape.png"


def test_inspect_sheet(dataset, tmp_path):
    ds, _ = dataset
    out = tmp_path / "sheet.png"
    s3d_data("inspect", ds, "--out", out, "--models", 3, "--views", "0,6", check=0)
    from PIL import Image
    img = np.asarray(Image.open(out))
    assert img.shape == (3 * 194, 2 * 194, 3)
    # Both outlines are drawn.
    assert (img == [40, 200, 60]).all(-1).any() and (img == [230, 30, 30]).all(-1).any()


def test_rerun_and_refusals(dataset, tmp_path):
    ds, _ = dataset
    spec = small_spec(ds.parent.parent)
    proc = s3d_data("render", spec, "--out", ds.parent, "--quiet", check=0)
    assert "already complete" in proc.stdout
    proc = s3d_data("render", spec, "--out", ds.parent, "--seed", 5, "--quiet", check=2)
    assert "already holds a dataset made from another spec" in proc.stderr
    assert "Traceback" not in proc.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text(SPEC.replace("fov_deg = 52.0", "fov_deg = 5000.0"))
    proc = s3d_data("render", bad, "--out", tmp_path, check=2)
    assert "bad.toml: [camera] fov_deg = 5000.0 is out of range" in proc.stderr
    assert "Traceback" not in proc.stderr and not (tmp_path / "mug").exists()
    proc = s3d_data("meanshape", tmp_path, check=2)
    assert "no manifest" in proc.stderr
    proc = s3d_data("render", tmp_path / "missing.toml", check=2)
    assert "no such spec file" in proc.stderr


def test_workers_give_identical_bytes(tmp_path):
    spec = small_spec(tmp_path, count=4, per_shard=2, seed=3)
    s3d_data("render", spec, "--out", tmp_path / "w1", "--quiet", check=0)
    s3d_data("render", spec, "--out", tmp_path / "w2", "--workers", 2, "--quiet", check=0)
    a = json.loads((tmp_path / "w1/mug/manifest.json").read_text())
    b = json.loads((tmp_path / "w2/mug/manifest.json").read_text())
    assert a["shards"] == b["shards"]
    for e in a["shards"]:
        assert (tmp_path / "w1/mug" / e["path"]).read_bytes() == (tmp_path / "w2/mug" / e["path"]).read_bytes()


_START_METHOD = """
import sys, threading, time
from s3d_data.executors import _context
print(_context().get_start_method())
if sys.argv[1] == "thread":
    threading.Thread(target=time.sleep, args=(2,), daemon=True).start()
else:
    import os; os.environ["PYOPENGL_PLATFORM"] = "osmesa"; import OpenGL
print(_context().get_start_method())
"""


@pytest.mark.parametrize("reason", ["thread", "gl"])
def test_workers_fork_only_when_safe(reason):
    """A fresh process forks its workers; one with another thread or a bound
    GL platform starts them from the fork server."""
    out = subprocess.run([sys.executable, "-c", _START_METHOD, reason], capture_output=True,
                         text=True, timeout=120, check=True).stdout.split()
    assert out == ["fork", "forkserver"]


_BOUND_GL_RENDER = """
import os, sys
from s3d_data import dataset
from s3d_data.pipeline import resolve_spec
from s3d_data.specs import load_spec
if __name__ == "__main__":
    os.environ["PYOPENGL_PLATFORM"] = "osmesa"
    import OpenGL.GL  # this process has bound a platform: workers must not inherit it
    dataset.render_dataset(resolve_spec(load_spec(sys.argv[1])), sys.argv[2], workers=2,
                           backend=sys.argv[3], progress=False)
    import multiprocessing
    assert not multiprocessing.active_children(), "a worker outlived render_dataset"
"""


def test_render_from_a_process_with_gl_bound(tmp_path):
    """Workers started from the fork server (this process has GL bound) give
    the bytes the command line's forked workers give, and none outlives the
    call."""
    spec = small_spec(tmp_path, count=4, per_shard=2, seed=3)
    first = s3d_data("render", spec, "--out", tmp_path / "cli", "--workers", 2, "--quiet", check=0)
    backend = shards.read_manifest(tmp_path / "cli/mug")["backend"]
    script = tmp_path / "bound.py"
    script.write_text(_BOUND_GL_RENDER)
    proc = subprocess.run([sys.executable, str(script), str(spec), str(tmp_path / "lib"), backend],
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr + first.stderr
    a = shards.read_manifest(tmp_path / "cli/mug")
    b = shards.read_manifest(tmp_path / "lib/mug")
    assert b["backend"] == backend and a["shards"] == b["shards"]


def test_auto_backend_falls_back_in_the_workers(tmp_path):
    """``--backend auto`` with no working EGL (no EGL vendor library) renders
    on OSMesa with no probe process; ``--backend egl`` then fails cleanly."""
    spec = small_spec(tmp_path, count=2, per_shard=8)
    # (an earlier test in this process may have fixed PYOPENGL_PLATFORM, which
    # auto would honour)
    no_egl = {"__EGL_VENDOR_LIBRARY_FILENAMES": str(tmp_path / "none.json"),
              "PYOPENGL_PLATFORM": None}
    proc = s3d_data("render", spec, "--out", tmp_path / "auto", "--quiet", env=no_egl)
    if proc.returncode != 0 and "no offscreen GL backend" in proc.stderr:
        skip_or_fail(proc.stderr)
    assert proc.returncode == 0, proc.stderr
    backend = shards.read_manifest(tmp_path / "auto/mug")["backend"]
    if backend == "egl":
        pytest.skip("EGL here does not use glvnd's vendor files: cannot switch it off")
    assert backend == "osmesa"
    proc = s3d_data("render", spec, "--out", tmp_path / "egl", "--backend", "egl", "--quiet",
                    env=no_egl, check=2)
    assert "could not start" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "egl/mug/manifest.json").exists()


def test_osmesa_backend_end_to_end(tmp_path):
    spec = small_spec(tmp_path, count=3, per_shard=8)
    proc = s3d_data("render", spec, "--out", tmp_path, "--backend", "osmesa", "--quiet")
    if proc.returncode != 0 and "osmesa" in proc.stderr.lower():
        skip_or_fail(proc.stderr)
    assert proc.returncode == 0, proc.stderr
    m = shards.read_manifest(tmp_path / "mug")
    assert m["backend"] == "osmesa" and m["agreement"]["median_coverage"] >= 0.97


def test_augment_stretch_changes_proportions_as_drawn(dataset, tmp_path):
    from s3d_data.frame import stretch_factors
    spec = small_spec(tmp_path, count=8)
    spec.write_text(spec.read_text() + "\n[augment]\nstretch = 0.69\n")
    s3d_data("render", spec, "--out", tmp_path / "st", "--quiet", check=0)
    plain = {s["model_id"]: s for s in shards.iter_samples(dataset[0])}
    stretched = list(shards.iter_samples(tmp_path / "st" / "mug"))
    assert len(stretched) == len(plain) == 8
    assert shards.read_manifest(tmp_path / "st" / "mug")["spec"]["augment"]["stretch"] == 0.69
    ratios = []
    for s in stretched:
        f = stretch_factors(0, s["model_id"], 0.69)
        np.testing.assert_allclose(s["meta"]["stretch"], f)
        assert np.all((f >= np.exp(-0.69)) & (f <= np.exp(0.69)))
        # The occupied box's proportions follow the factors (to a voxel or two).
        def extent(v):
            return np.array([np.ptp(np.nonzero(v.any(axis=tuple({0, 1, 2} - {a})))[0]) + 1
                             for a in range(3)], float)
        a, b = extent(plain[s["model_id"]]["voxels"]), extent(s["voxels"])
        np.testing.assert_allclose(b / b.max(), f * a / (f * a).max(), atol=0.1)
        ratios.append(b / a)
    # Not the identity: the draws move the proportions.
    assert np.ptp(np.log(np.stack(ratios)), axis=1).max() > 0.3
    assert stretch_factors(0, "x", 0.0).tolist() == [1.0, 1.0, 1.0]
    assert stretch_factors(1, "x", 0.5).tolist() != stretch_factors(0, "x", 0.5).tolist()


def test_the_command_exits_with_its_status_after_the_exit_handlers(tmp_path):
    """``s3d-data`` leaves without the interpreter's teardown
    (:func:`s3d_data.cli.entry`): the atexit handlers still run, what it
    printed is all there, and the exit status is the command's."""
    flag = tmp_path / "ran"
    code = (f"import atexit, sys; atexit.register(lambda: open({str(flag)!r}, 'w').write('ran')); "
            "from s3d_data.cli import entry; sys.argv = ['s3d-data'] + sys.argv[1:]; entry()")
    for args, status, says in ((["--version"], 0, "version"),
                               (["render", str(tmp_path / "none.toml")], 2, "error: ")):
        flag.unlink(missing_ok=True)
        proc = subprocess.run([sys.executable, "-c", code, *args], capture_output=True,
                              text=True, timeout=120)
        assert proc.returncode == status, proc.stderr
        assert says in proc.stdout + proc.stderr
        assert flag.read_text() == "ran"
