"""Training end to end on a small rendered mug set: smoke run, exact resume,
the CLI's errors, the 3D-supervised baseline, fine-tuning on image-only data."""

import json
import shutil

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from s3d_model.cli import train_main
from s3d_model.run import load_checkpoint, model_from_checkpoint
from s3d_model.validation import History, check_collapse, collapse_judged
from s3d_model.trainer import train
from s3d_model.config import preset


def _metrics(run):
    return [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines()]


def _cli(*args):
    result = CliRunner().invoke(train_main, [str(a) for a in args])
    text = result.output + (getattr(result, "stderr", "") or "")
    return result.exit_code, text


def test_smoke_run_end_to_end(mug_dataset, tmp_path):
    run = tmp_path / "run"
    code, out = _cli(mug_dataset, "--out", run, "--config", "smoke", "--quiet", "--device", "cpu")
    assert code == 0, out
    lines = _metrics(run)
    cfg = preset("smoke")
    assert [d["step"] for d in lines] == list(range(1, cfg.steps + 1))  # smoke logs every step
    assert {d["stage"] for d in lines} == {1, 2}
    assert all({"step", "loss", "stage", "lr"} <= d.keys() for d in lines)
    assert lines[0]["lr_decoder"] == 0.0 and lines[-1]["lr_decoder"] > 0
    val = [d for d in lines if "val_sil_iou" in d]
    assert [d["step"] for d in val] == [3, 6]
    for key in ("val_iou", "val_pose_err_deg", "val_pose_acc_pi6", "val_meanshape_iou",
                "val_meanshape_sil_iou"):
        assert np.isfinite(val[-1][key]), key
    text = (run / "config.toml").read_text()
    manifest_sha = __import__("hashlib").sha256((mug_dataset / "manifest.json").read_bytes()).hexdigest()
    assert f'manifest_sha256 = "{manifest_sha}"' in text and "[run.versions]" in text
    assert (run / "val" / "step-0000006.png").is_file()
    from PIL import Image
    w, h = Image.open(run / "val" / "step-0000006.png").size
    assert w == 4 * 64 and h % 64 == 0 and 64 <= h <= 8 * 64
    ckpt = load_checkpoint(run)
    assert ckpt["step"] == cfg.steps
    assert {"model", "optimizer", "scheduler", "sampler", "rng", "run", "history"} <= ckpt.keys()
    assert ckpt["run"].config == cfg and ckpt["run"].camera.fov_deg == 52.0
    model = model_from_checkpoint(ckpt)
    assert model(torch.zeros(1, 64, 64, 3, dtype=torch.uint8))["voxels"].shape == (1, 32, 32, 32)
    summary = json.loads((run / "summary.json").read_text())
    assert summary["status"] == "finished" and summary["step"] == cfg.steps
    # 6 steps are too few to judge a collapse: no warning, a note instead
    assert summary["warnings"] == [] and "warning" not in out
    assert "no collapse check" in out and "too few to judge" in out
    for key in ("iou_best", "iou_best_threshold", "meanshape_iou_best", "pose_selector_err_deg",
                "pose_silhouette_err_deg", "pose_mirror_frac"):
        assert key in summary["val"], key
    assert not list(run.glob(".*tmp*"))  # atomic writes leave nothing behind


def test_resume_reproduces_the_losses_exactly(mug_dataset, tmp_path):
    full = train(mug_dataset, tmp_path / "full", "smoke", progress=False)
    assert full["status"] == "finished"
    part = train(mug_dataset, tmp_path / "part", "smoke", progress=False, stop_after=4)
    assert part["status"] == "stopped" and part["step"] == 4
    assert load_checkpoint(tmp_path / "part")["step"] == 4
    code, out = _cli(mug_dataset, "--out", tmp_path / "part", "--resume", "--quiet")
    assert code == 0, out
    a, b = _metrics(tmp_path / "full"), _metrics(tmp_path / "part")
    assert [d["step"] for d in a] == [d["step"] for d in b]
    for x, y in zip(a, b):
        for key in x:
            if key.startswith(("loss", "val_", "selector", "lr")):
                assert x[key] == y[key], (x["step"], key, x[key], y[key])
    wa = load_checkpoint(tmp_path / "full")["model"]
    wb = load_checkpoint(tmp_path / "part")["model"]
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_aspect_jitter_trains_on_stretched_views_and_resumes_exactly(mug_dataset, tmp_path):
    path, off = tmp_path / "aspect.toml", tmp_path / "off.toml"
    path.write_text('base = "smoke"\n[data]\naspect_jitter = 0.5\n')
    off.write_text('base = "smoke"\n[data]\naspect_jitter = 0.0\n')
    full = train(mug_dataset, tmp_path / "full", path, progress=False)
    plain = train(mug_dataset, tmp_path / "plain", off, progress=False)
    assert full["status"] == plain["status"] == "finished"
    a, p = _metrics(tmp_path / "full"), _metrics(tmp_path / "plain")
    assert a[0]["loss"] != p[0]["loss"]                  # the views were stretched
    train(mug_dataset, tmp_path / "part", path, progress=False, stop_after=4)
    train(mug_dataset, tmp_path / "part", path, progress=False, resume=True)
    b = _metrics(tmp_path / "part")
    assert [x["loss"] for x in a] == [x["loss"] for x in b]  # drawn from (seed, step)


def test_resume_can_extend_the_run(mug_dataset, tmp_path):
    run = tmp_path / "run"
    train(mug_dataset, run, "smoke", progress=False, steps=4)
    code, out = _cli(mug_dataset, "--out", run, "--resume", "--steps", 5, "--quiet")
    assert code == 0, out
    assert [d["step"] for d in _metrics(run)] == [1, 2, 3, 4, 5]
    assert 'steps = 5' in (run / "config.toml").read_text()


@pytest.mark.parametrize("case", ["missing", "not_dataset", "exists", "bad_key", "no_ckpt",
                                  "resume_other_config", "voxel_size", "no_meanshape",
                                  "bad_init", "cuda"])
def test_user_mistakes_get_a_message_not_a_traceback(case, mug_dataset, tmp_path):
    out_dir = tmp_path / "run"
    args = [mug_dataset, "--out", out_dir, "--config", "smoke", "--quiet"]
    if case == "missing":
        args[0] = tmp_path / "nothing"
        expect = "no such dataset directory"
    elif case == "not_dataset":
        args[0] = tmp_path
        expect = "no manifest.json"
    elif case == "exists":
        out_dir.mkdir()
        (out_dir / "x").write_text("")
        expect = "already exists"
    elif case == "bad_key":
        bad = tmp_path / "bad.toml"
        bad.write_text('base = "smoke"\n[model]\nwidht = 2.0\n')
        args[4] = bad
        expect = "[model] widht: unknown key"
    elif case == "no_ckpt":
        args.append("--resume")
        expect = "no checkpoint.pt to resume"
    elif case == "resume_other_config":
        train(mug_dataset, out_dir, "smoke", progress=False, steps=2)
        args[4] = "cpu"
        args.append("--resume")
        expect = "started with another config"
    elif case in ("voxel_size", "no_meanshape"):
        copy = tmp_path / "data" / "mug"
        shutil.copytree(mug_dataset, copy)
        if case == "voxel_size":
            np.save(copy / "meanshape.npy", np.zeros((16, 16, 16), np.float32))
            expect = "voxel size is 16"
        else:
            (copy / "meanshape.npy").unlink()
            expect = "no meanshape.npy"
        args[0] = copy
    elif case == "bad_init":
        junk = tmp_path / "junk.pt"
        junk.write_bytes(b"not a checkpoint")
        args += ["--init", junk]
        expect = "not a readable checkpoint"
    else:
        args += ["--device", "cuda"]
        if torch.cuda.is_available():
            pytest.skip("CUDA is available here")
        expect = "no CUDA device"
    code, out = _cli(*args)
    assert code == 2, out
    assert expect in out, out
    assert "Traceback" not in out


@pytest.mark.parametrize("voxel_loss, stretch_head", [("bce", "none"), ("iou", "none"),
                                                       ("bce", "auto")])
def test_voxel_supervised_baseline_runs(mug_dataset, tmp_path, voxel_loss, stretch_head):
    cfg = preset("smoke")
    cfg = cfg.replace(supervision="voxels", pose_steps=0, steps=4, val_every=4,
                      voxel_loss=voxel_loss, model=cfg.model.replace(stretch_head=stretch_head))
    s = train(mug_dataset, tmp_path / "run", cfg, progress=False)
    lines = _metrics(tmp_path / "run")
    assert s["status"] == "finished" and "loss_voxels" in lines[0] and "loss_pose" in lines[0]
    assert lines[-1]["loss_voxels"] < lines[0]["loss_voxels"]
    assert ("stretch_abs_log" in lines[-1]) == (stretch_head != "none")


def test_init_fine_tunes_on_an_image_only_dataset(mug_dataset, image_only_dataset, tmp_path):
    base = tmp_path / "base"
    train(mug_dataset, base, "smoke", progress=False, steps=3)
    code, out = _cli(image_only_dataset, "--out", tmp_path / "ft", "--config", "smoke",
                     "--init", base, "--steps", 3, "--quiet")
    assert code == 0, out
    lines = _metrics(tmp_path / "ft")
    assert "val_sil_iou" in lines[-1] and "val_pose_err_deg" not in lines[-1]
    ckpt = load_checkpoint(tmp_path / "ft")
    record = ckpt["run"]
    assert record.init == str(base) and record.camera.distance == 2.0
    np.testing.assert_array_equal(load_checkpoint(base)["run"].meanshape, record.meanshape)
    # without --init an image-only set cannot be trained (no mean shape, no distance)
    code, out = _cli(image_only_dataset, "--out", tmp_path / "ft2", "--config", "smoke", "--quiet")
    assert code == 2 and "--init" in out, out
    # and the 3D-supervised baseline needs voxels and cameras
    vox_cfg = tmp_path / "vox.toml"
    vox_cfg.write_text('base = "smoke"\nsupervision = "voxels"\n')
    code, out = _cli(image_only_dataset, "--out", tmp_path / "ft3", "--config", vox_cfg, "--init",
                     base, "--quiet")
    assert code == 2 and "needs a dataset with voxels" in out, out


def test_collapse_detection():
    cfg = preset("cpu")
    h = History(loss_ema=0.05)
    assert check_collapse(h, {"az_spread_deg": 5.0, "true_az_spread_deg": 120.0}, 10, cfg) == []
    assert check_collapse(h, {"az_spread_deg": 90.0, "pose_err_deg": 20.0}, 500, cfg) == []
    h.loss_ema = 0.02
    found = check_collapse(h, {"az_spread_deg": 80.0, "pose_err_deg": 50.0}, 2600, cfg)
    assert len(found) == 1 and "rose from 20.0 deg" in found[0]
    found = check_collapse(h, {"az_spread_deg": 10.0, "true_az_spread_deg": 120.0}, 2700, cfg)
    assert len(found) == 1 and "spread only 10.0" in found[0]
    found = check_collapse(h, {"az_spread_deg": 90.0, "iou": 0.25, "meanshape_iou": 0.31},
                           cfg.pose_steps + 1, cfg)
    assert len(found) == 1 and "below the mean shape" in found[0]
    assert len(h.warnings) == 3


def test_no_collapse_judged_before_collapse_min_steps():
    cfg = preset("smoke").replace(steps=300, pose_steps=3)
    assert collapse_judged(preset("smoke")) is not None and collapse_judged(cfg) is None
    h = History(loss_ema=0.05)
    narrow = {"az_spread_deg": 2.0, "true_az_spread_deg": 120.0, "pose_err_deg": 90.0}
    assert check_collapse(h, narrow, 6, cfg) == []  # past the 3 pose steps, but too early
    assert len(check_collapse(h, narrow, cfg.collapse_min_steps, cfg)) == 1


def test_pose_select_silhouette_trains_and_validates(mug_dataset, tmp_path):
    path = tmp_path / "sel.toml"
    path.write_text('base = "smoke"\nsteps = 2\npose_steps = 1\nval_every = 2\n'
                    '[model]\npose_select = "silhouette"\n')
    s = train(mug_dataset, tmp_path / "run", path, progress=False)
    assert s["status"] == "finished"
    assert s["val"]["pose_err_deg"] == s["val"]["pose_silhouette_err_deg"]
    assert model_from_checkpoint(tmp_path / "run").cfg.pose_select == "silhouette"


def test_crop_fill_trains_on_crops_and_eval_and_predict_crop_as_it_did(mug_dataset, tmp_path):
    from s3d_model.evaluate import evaluate
    from s3d_model.predict import load_predictor
    path = tmp_path / "crop.toml"
    path.write_text('base = "smoke"\nsteps = 2\npose_steps = 1\nval_every = 2\n'
                    '[data]\ncrop_fill = 0.8\n[model]\npose_select = "silhouette"\n')
    s = train(mug_dataset, tmp_path / "run", path, progress=False)
    assert s["status"] == "finished" and s["val"]["sil_iou"] > 0
    [r] = evaluate([tmp_path / "run"], [mug_dataset], tmp_path / "eval", device="cpu",
                   pictures=False, log=lambda m: None)
    assert r["crop_fill"] == 0.8 and r["crop_camera"] == "cropped"
    assert r["visual_hull_iou"] == r["visual_hull_iou"]  # K' projects: the hull is measured
    [r] = evaluate([tmp_path / "run"], [mug_dataset], tmp_path / "eval-photo", device="cpu",
                   pictures=False, crop=True, log=lambda m: None)
    assert r["crop_camera"] == "photo" and r["visual_hull_iou"] != r["visual_hull_iou"]
    p = load_predictor(tmp_path / "run", device="cpu")
    assert p.fill == 0.8 and p.K[0, 0] > p.record.camera.K()[0, 0]


def test_stop_on_collapse_exits_with_status_3(mug_dataset, tmp_path):
    cfg = tmp_path / "c.toml"
    # an untrained head predicts nearly one azimuth: past the pose stage this is a collapse
    cfg.write_text('base = "smoke"\nsteps = 2\npose_steps = 0\nval_every = 1\n'
                   'stop_on_collapse = true\ncollapse_min_spread_deg = 1.0\n'
                   'collapse_min_steps = 0\n'
                   '[model]\npose_hypotheses = 1\n')
    code, out = _cli(mug_dataset, "--out", tmp_path / "run", "--config", cfg, "--quiet")
    assert code == 3, out
    assert "pose collapse" in out
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["status"] == "collapsed"


def test_voxel_term_iou_is_zero_on_the_truth_and_counts_thin_parts():
    from s3d_model.losses import voxel_term
    truth = torch.zeros(2, 8, 8, 8)
    truth[0, 2:6, 2:6, 2:6] = 1  # a block
    truth[1, 4, 1:7, 4] = 1  # a one-voxel rod
    assert float(voxel_term(truth, truth, "iou")) == pytest.approx(0.0, abs=1e-6)
    blur = torch.full_like(truth, 0.05)
    # The empty prediction loses the rod whole under IoU; BCE barely notices it.
    rod_only = lambda kind: float(voxel_term(blur[1:], truth[1:], kind))
    assert rod_only("iou") > 0.9 and rod_only("bce") < 0.2
    assert float(voxel_term(blur, truth, "bce+iou")) == pytest.approx(
        float(voxel_term(blur, truth, "bce")) + float(voxel_term(blur, truth, "iou")), rel=1e-6)


def test_the_stretch_head_learns_the_height_the_masks_show_in_stage_1():
    """Masks of a cylinder 1.4 times as tall as the mean shape's, seen at the
    true pose (``[data] pose = "true"``): stage-1 steps of the silhouette
    loss (the shape frozen) teach the stretch head that height, the width
    left as it is."""
    import math

    import numpy as np
    import torch

    from s3d_model import network
    from s3d_model.config import preset
    from s3d_model.losses import silhouette_loss
    from s3d_model.projection import extrinsics, intrinsics, project_silhouette

    g = (np.arange(32) + 0.5) / 32 - 0.5
    x, y, z = np.meshgrid(g, g, g, indexing="ij")

    def cylinder(h):
        return ((np.sqrt(x ** 2 + z ** 2) < 0.25) & (np.abs(y) < h)).astype(np.float32)
    cfg = preset("smoke")
    cfg = cfg.replace(stretch_prior=1e-3, lr_pose=0.05,
                      model=cfg.model.replace(stretch_head="width", pose_hypotheses=1),
                      data=cfg.data.replace(pose="true"))
    model = network.build_model(cfg, cylinder(0.2), (0.0, 40.0), 64,
                                basis=np.zeros((4, 32, 32, 32), np.float32))
    az, el = torch.tensor([0.0, 50.0, 120.0, 200.0]), torch.tensor([10.0, 20.0, 30.0, 15.0])
    R, t = extrinsics(az, el, 2.0)
    K = intrinsics(16, 52.0).expand(4, 3, 3).clone()
    mask = project_silhouette(torch.from_numpy(cylinder(0.28)).expand(4, -1, -1, -1), K, R, t,
                              16, 32)
    batch = {"rgb": torch.zeros(4, 64, 64, 3, dtype=torch.uint8), "mask": mask, "K": K,
             "R": R, "azimuth": az, "elevation": el}
    opt = torch.optim.Adam(model.param_groups()["pose"], lr=0.05)
    for _ in range(60):
        loss, parts = silhouette_loss(model, batch, cfg, 1, 2.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert "stretch_abs_log" in parts
    s = model.infer(batch["rgb"]).network_scale
    # where the loss is lowest among stretches of the mean shape, 0.05 apart
    V = model.meanshape.expand(4, -1, -1, -1)
    grid = [(w, h) for w in np.arange(0.8, 1.21, 0.05) for h in np.arange(1.0, 1.81, 0.05)]
    best = min(grid, key=lambda wh: float(((project_silhouette(
        V, K, R, t, 16, 32, scale=torch.tensor([[wh[0], wh[1], wh[0]]] * 4)) - mask) ** 2).mean()))
    assert best[1] > 1.3   # the masks ask for a taller template
    assert torch.allclose(s[:, 1], torch.tensor(best[1]).float(), atol=0.05), (s, best)
    assert torch.allclose(s[:, 0], torch.tensor(best[0]).float(), atol=0.05), (s, best)


def test_the_aligned_template_is_the_mean_of_the_train_voxels_at_one_proportion(mug_dataset,
                                                                               tmp_path):
    from s3d_data.meanshape import align_extents
    from s3d_model.config import ConfigError
    from s3d_model.data import dataset_info, load_views
    cfg = preset("smoke")
    with pytest.raises(ConfigError, match="stretch_head"):
        cfg.replace(model=cfg.model.replace(template="aligned"))
    cfg = cfg.replace(steps=2, pose_steps=1, val_every=2, checkpoint_every=2,
                      model=cfg.model.replace(template="aligned", stretch_head="auto"))
    train(mug_dataset, tmp_path / "run", cfg, progress=False)
    record = load_checkpoint(tmp_path / "run")["run"]
    grids = load_views(dataset_info(mug_dataset), "train", 1, 0).voxels.numpy()
    np.testing.assert_allclose(record.meanshape, align_extents(grids).mean(0), atol=1e-6)
    assert not np.allclose(record.meanshape, np.load(mug_dataset / "meanshape.npy"), atol=0.05)


@pytest.mark.parametrize("key", ["mirror", "fit_free_mirror"])
def test_a_mirror_needs_the_datasets_plane(key, tmp_path):
    from types import SimpleNamespace

    from s3d_model.trainer import TrainError, _basis_and_plane
    cfg = preset("smoke")
    cfg = cfg.replace(basis_prior=0.0,
                      model=cfg.model.replace(basis_size=0, free_residual=True, fit_steps=0,
                                              **{key: True}))
    info = SimpleNamespace(path=tmp_path, mirror_plane=None,
                           symmetry={"mirror_iou": {"x": 0.6, "z": 0.5}, "min_iou": 0.9})
    with pytest.raises(TrainError, match=f"{key} = true needs the category's mirror plane"):
        _basis_and_plane(info, cfg, None, np.zeros((32, 32, 32), np.float32), None, None)
    info.mirror_plane = "x"
    _, plane = _basis_and_plane(info, cfg, None, np.zeros((32, 32, 32), np.float32), None, None)
    assert plane == "x"
