"""Fixtures of the model tests: one thread, a small rendered mug dataset
made with the real `s3d-data render` CLI (skipped without a GL backend), and
a `smoke` run trained on it."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
REQUIRE_GL = os.environ.get("S3D_REQUIRE_GL") == "1"
N_MUGS = 28  # ids 0..27: 23 train, 3 val (15, 24, 27), 2 test


@pytest.fixture(autouse=True)
def _one_thread():
    import torch
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _skip_or_fail(reason):
    if REQUIRE_GL:
        pytest.fail(f"S3D_REQUIRE_GL=1 but {reason}")
    pytest.skip(reason)


@pytest.fixture(scope="session")
def mug_dataset(tmp_path_factory):
    """Dataset directory of N_MUGS procedural mugs (24 views each)."""
    from s3d_data.render import RenderError, choose_backend
    try:
        backend = choose_backend("auto")
    except RenderError as e:
        _skip_or_fail(f"no offscreen GL backend: {e}")
    out = tmp_path_factory.mktemp("mugs")
    cmd = [sys.executable, "-c", "from s3d_data.cli import main; main()", "render",
           str(REPO / "render_specs" / "mug.toml"), "--out", str(out), "--limit", str(N_MUGS),
           "--workers", "1", "--backend", backend, "--quiet"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=900)
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["?"]
        if "GL" in proc.stderr or "backend" in proc.stderr:
            _skip_or_fail(f"s3d-data render could not render: {tail[0]}")
        raise RuntimeError(f"s3d-data render failed ({proc.returncode}): {proc.stderr}")
    path = out / "mug"
    assert (path / "manifest.json").is_file() and (path / "meanshape.npy").is_file()
    return path


@pytest.fixture(scope="session")
def smoke_run(mug_dataset, tmp_path_factory):
    """A `smoke` run on the mug fixture, trained once per session."""
    from s3d_model.trainer import train
    run = tmp_path_factory.getbasetemp() / "eval-smoke-run"
    if not (run / "summary.json").is_file():
        train(mug_dataset, run, "smoke", progress=False, device="cpu", log=lambda m: None)
    return run


@pytest.fixture(scope="session")
def image_only_dataset(mug_dataset, tmp_path_factory):
    """An image-only dataset (rgb, mask, K; no voxels, no pose) made from the
    mugs' view 0, written with s3d_data.shards' encoders as CONVENTIONS
    "Image-only datasets" describes."""
    import json

    import numpy as np
    from s3d_data import shards

    out = tmp_path_factory.mktemp("photos") / "mug"
    (out / "shards").mkdir(parents=True)
    samples = {"train": [], "val": []}
    for v in shards.iter_views(mug_dataset):
        if v["view"] != 0 or v["split"] not in samples:
            continue
        key = "photo" + v["model_id"].replace("-", "")
        files = {
            f"{key}.meta.json": shards.encode_json({"category": "mug", "split": v["split"]}),
            f"{key}.00.rgb.png": shards.encode_png(v["rgb"]),
            f"{key}.00.mask.png": shards.encode_png(np.rint(v["mask"] * 255).astype(np.uint8)),
            f"{key}.00.camera.json": shards.encode_json({"K": v["K"].tolist()}),
        }
        samples[v["split"]].append(files)
    entries = []
    for split, items in samples.items():
        name = shards.shard_name(split, 0)
        sha = shards.write_shard(out / "shards" / name, items)
        entries.append({"path": f"shards/{name}", "split": split, "models": len(items), "sha256": sha})
    manifest = {"category": "mug", "image_only": True, "spec": {"image": {"size": 64}},
                "counts": {k: len(v) for k, v in samples.items()}, "shards": entries}
    shards.write_manifest(out, manifest)
    assert json.loads((out / "manifest.json").read_text())["image_only"]
    return out
