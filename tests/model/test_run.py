"""A run is self-contained: its checkpoint's run record (camera, mean shape,
config) and the threshold s3d-eval stored with it make a copied run predict
the same bytes without its dataset, for the default camera and another one;
a checkpoint lacking part of the record is refused by name."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner
from PIL import Image

from s3d_data import shards
from s3d_data.meanshape import front_side_iou, width_coupling
from s3d_model.cli import predict_main
from s3d_model.evaluate import evaluate
from s3d_model.predict import predict
from s3d_model.data import dataset_info, load_voxels
from s3d_model.run import FORMAT_BEFORE_COUPLING, THRESHOLD, RunError, load_checkpoint
from s3d_model.trainer import train

REPO = Path(__file__).resolve().parents[2]


def _render_other_camera(out: Path, backend_env) -> Path:
    """8 mugs seen from 2.6 units through a 40 deg lens (the default: 2.0, 52 deg)."""
    spec = (REPO / "render_specs" / "mug.toml").read_text()
    spec = spec.replace("distance = 2.0", "distance = 2.6").replace("fov_deg = 52.0",
                                                                     "fov_deg = 40.0")
    assert "distance = 2.6" in spec and "fov_deg = 40.0" in spec
    out.mkdir(parents=True)
    (out / "mug.toml").write_text(spec)
    cmd = [sys.executable, "-c", "from s3d_data.cli import main; main()", "render",
           str(out / "mug.toml"), "--out", str(out), "--limit", "8", "--workers", "1", "--quiet"]
    subprocess.run(cmd, check=True, capture_output=True, env=backend_env, timeout=900)
    return out / "mug"


def _inputs(data: Path, folder: Path):
    view = next(shards.iter_views(data, "train"))
    folder.mkdir()
    Image.fromarray(view["rgb"]).save(folder / "view.png")
    Image.fromarray((view["mask"] * 255).round().astype("uint8")).save(folder / "view.mask.png")
    return folder / "view.png", folder / "view.mask.png"


def _outputs(folder: Path):
    files = {p.name: p.read_bytes() for p in sorted(folder.iterdir())}
    pose = json.loads(files.pop("pose.json"))
    return files, pose


@pytest.mark.parametrize("camera", ["default", "other"])
def test_a_moved_run_predicts_the_same_without_its_dataset(camera, mug_dataset, tmp_path):
    data = tmp_path / "data" / "mug"
    if camera == "default":
        shutil.copytree(mug_dataset, data)
        config = "smoke"
    else:
        data = _render_other_camera(tmp_path / "data", dict(os.environ, OMP_NUM_THREADS="1"))
        config = tmp_path / "sel.toml"  # the re-projection choice: K and distance matter
        config.write_text('base = "smoke"\n[model]\npose_select = "silhouette"\n')
    run = tmp_path / "run"
    train(data, run, config, progress=False, device="cpu", log=lambda m: None)
    if camera == "default":  # the threshold goes with the run, wherever the report goes
        evaluate([run], [data], tmp_path / "elsewhere", views_per_instance=1, device="cpu",
                 n_points=64, pictures=False, log=lambda m: None)
        assert (run / THRESHOLD).is_file() and not (run / "eval").exists()
    image, mask = _inputs(data, tmp_path / "in")
    predict(run, image, mask, tmp_path / "a", device="cpu")
    moved = tmp_path / "elsewhere-too" / "run"
    shutil.copytree(run, moved)
    shutil.rmtree(tmp_path / "data")
    predict(moved, image, mask, tmp_path / "b", device="cpu")

    files_a, pose_a = _outputs(tmp_path / "a")
    files_b, pose_b = _outputs(tmp_path / "b")
    assert files_a == files_b  # voxels.npy, meshes, points, preview: the same bytes
    assert pose_a.pop("run") == str(run) and pose_b.pop("run") == str(moved)
    assert pose_a == pose_b
    if camera == "default":
        assert pose_b["threshold_source"] == "s3d-eval (chosen on val)"
        assert pose_b["fov_deg"] == 52.0 and pose_b["t"] == [0.0, 0.0, 2.0]
    else:
        assert pose_b["threshold_source"] == "default"
        assert pose_b["fov_deg"] == 40.0 and pose_b["t"] == [0.0, 0.0, 2.6]


def test_a_checkpoint_without_part_of_its_record_is_refused_by_name(mug_dataset, tmp_path):
    run = tmp_path / "run"
    train(mug_dataset, run, "smoke", progress=False, device="cpu", steps=1, log=lambda m: None)
    ckpt = torch.load(run / "checkpoint.pt", weights_only=False)
    image = tmp_path / "x.png"
    Image.new("RGB", (64, 64), (255, 255, 255)).save(image)
    for broken, name in [("fov_deg", "fov_deg"), ("camera", "'camera'"), ("run", "'run'"),
                         ("format", "s3d-train-checkpoint/1")]:
        bad = {**ckpt, "run": {**ckpt["run"], "camera": dict(ckpt["run"]["camera"])}}
        if broken == "fov_deg":
            del bad["run"]["camera"]["fov_deg"]
        elif broken == "camera":
            del bad["run"]["camera"]
        elif broken == "run":
            del bad["run"]
        else:
            bad = {k: v for k, v in ckpt.items() if k != "run"}
            bad["format"] = "s3d-train-checkpoint/1"
        folder = tmp_path / f"without-{broken}"
        folder.mkdir()
        torch.save(bad, folder / "checkpoint.pt")
        with pytest.raises(RunError, match=name):
            load_checkpoint(folder)
        result = CliRunner().invoke(predict_main, [str(folder), str(image), "--out",
                                                   str(tmp_path / "out"), "--device", "cpu"])
        assert result.exit_code == 2 and name.strip("'") in result.output, result.output
        assert "Traceback" not in result.output


def test_a_run_records_its_categorys_width_coupling_and_older_records_are_measured(
        mug_dataset, tmp_path):
    data = tmp_path / "data" / "mug"
    shutil.copytree(mug_dataset, data)
    run = tmp_path / "run"
    train(data, run, "smoke", progress=False, device="cpu", steps=1, log=lambda m: None)
    ckpt = torch.load(run / "checkpoint.pt", weights_only=False)
    want = width_coupling(load_voxels(dataset_info(data), "train"))
    assert want is not None and ckpt["run"]["width_coupling"] == want
    assert load_checkpoint(run)["run"].width_coupling == want
    sides = front_side_iou(load_voxels(dataset_info(data), "train"))
    assert sides is not None and ckpt["run"]["front_side_iou"] == sides
    assert load_checkpoint(run)["run"].front_side_iou == sides
    # a record of before the front/side IoU: loaded as it was, "auto" reading the coupling alone
    older = {**ckpt, "run": {k: v for k, v in ckpt["run"].items() if k != "front_side_iou"}}
    (tmp_path / "older").mkdir()
    torch.save(older, tmp_path / "older" / "checkpoint.pt")
    assert load_checkpoint(tmp_path / "older")["run"].front_side_iou is None
    torch.save({**ckpt, "run": {**ckpt["run"], "front_side_iou": -0.5}},
               tmp_path / "older" / "checkpoint.pt")
    with pytest.raises(RunError, match="front_side_iou"):
        load_checkpoint(tmp_path / "older")
    # a record of before the coupling: measured on its training dataset while that is there
    old = {**ckpt, "format": FORMAT_BEFORE_COUPLING,
           "run": {k: v for k, v in ckpt["run"].items() if k != "width_coupling"}}
    (tmp_path / "old").mkdir()
    torch.save(old, tmp_path / "old" / "checkpoint.pt")
    assert load_checkpoint(tmp_path / "old")["run"].width_coupling == want
    shutil.rmtree(tmp_path / "data")
    assert load_checkpoint(tmp_path / "old")["run"].width_coupling is None
    bad = {**ckpt, "run": {**ckpt["run"], "width_coupling": 2.0}}
    torch.save(bad, tmp_path / "old" / "checkpoint.pt")
    with pytest.raises(RunError, match="width_coupling"):
        load_checkpoint(tmp_path / "old")
