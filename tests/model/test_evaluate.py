"""s3d-eval end to end: a smoke model trained once, evaluated with the
paper's protocol; the numbers re-computed from the files it writes."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from s3d_model import metrics as E
from s3d_model.cli import eval_main
from s3d_model.fitting import scale_axes
from s3d_model.run import CHECKPOINT, load_checkpoint

REPORT_KEYS = {"iou", "iou_threshold", "meanshape_iou", "pose_median_deg", "pose_acc_pi6",
               "hausdorff", "n_instances", "n_views", "config", "dataset_sha256"}
NPZ_KEYS = {"model_id", "view", "occupancy", "azimuth", "elevation", "azimuth_gt",
            "elevation_gt"}


def _cli(*args):
    result = CliRunner().invoke(eval_main, [str(a) for a in args])
    return result.exit_code, result.output  # click >= 8.2: stdout and stderr interleaved


def _gt(mug_dataset):
    from s3d_data import shards
    return {s["model_id"]: s["voxels"] for s in shards.iter_samples(mug_dataset)}


@pytest.fixture(scope="module")
def report_dir(smoke_run, mug_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("eval") / "report"
    code, text = _cli(smoke_run, "--data", mug_dataset.parent, "--out", out, "--size-m", "0.1",
                      "--device", "cpu")
    assert code == 0, text
    assert "IoU" in text and "Med-Err" in text
    return out


def test_report_has_the_protocols_numbers(report_dir, mug_dataset, smoke_run):
    rep = json.loads((report_dir / "report.json").read_text())
    # the threshold chosen on val goes with the run, though the report went elsewhere
    stored = json.loads((smoke_run / "threshold.json").read_text())
    assert stored["threshold"] == rep["iou_threshold"] and stored["chosen_on"] == "val"
    assert REPORT_KEYS <= rep.keys()
    manifest = json.loads((mug_dataset / "manifest.json").read_text())
    assert rep["n_instances"] == manifest["counts"]["test"]
    assert rep["n_views"] == 2 * rep["n_instances"]                      # two views each
    assert rep["n_val_views"] == 2 * manifest["counts"]["val"]
    import hashlib
    assert rep["dataset_sha256"] == hashlib.sha256(
        (mug_dataset / "manifest.json").read_bytes()).hexdigest()
    assert rep["config"]["name"] == "smoke" and rep["dataset"]["same_as_training"]
    assert rep["iou_threshold_source"] == "val"
    assert rep["hausdorff_mm"] == pytest.approx(rep["hausdorff"] * 100.0)
    assert 0 <= rep["iou"] <= 1 and 0 <= rep["meanshape_iou"] <= 1
    assert 0 <= rep["pose_median_deg"] <= 180 and 0 <= rep["pose_acc_pi6"] <= 1
    # the headline is after the smoke preset's test-time fit; the chosen
    # hypothesis before it is its choice's row
    choice = rep["pose_select"]
    assert rep["fit_steps"] == 3 and rep["fit_source"] == "the run's config"
    assert rep["pose_median_deg_by_choice"][choice] == rep["pose_median_deg_network"]
    assert rep["pose_acc_pi6_by_choice"][choice] == rep["pose_acc_pi6_network"]
    assert rep["pose_acc_pi6_by_choice"].keys() == rep["pose_median_deg_by_choice"].keys()
    assert 0 < rep["hausdorff"] < 0.5
    md = (report_dir / "report.md").read_text()
    for s in ("Table 1", "Table 2", "Mean shape", "Constant pose", "Med-Err", "Acc π/6",
              "| mug |", "mm"):
        assert s in md, s
    for png in ("examples.png", "azimuth_scatter.png", "elevation_hist.png",
                "pose_error_hist.png"):
        from PIL import Image
        with Image.open(report_dir / png) as im:
            assert im.format == "PNG" and im.size[0] >= 300
    assert not list(report_dir.glob(".*tmp*")) and not list(report_dir.parent.glob(".*tmp*"))


def test_numbers_can_be_recomputed_from_the_predictions(report_dir, mug_dataset):
    rep = json.loads((report_dir / "report.json").read_text())
    gt = _gt(mug_dataset)
    P = np.load(report_dir / "predictions.npz")
    PV = np.load(report_dir / "predictions_val.npz")
    assert NPZ_KEYS <= set(P.files) and NPZ_KEYS <= set(PV.files)
    M = rep["n_views"]
    assert P["occupancy"].shape == (M, 32, 32, 32) and P["occupancy"].dtype == np.float32
    assert len(set(P["model_id"])) == rep["n_instances"]
    assert not set(P["model_id"]) & set(PV["model_id"])                  # test vs val models
    # the threshold is the best of the sweep on VAL (from predictions_val.npz) ...
    val_gt = np.stack([gt[m] for m in PV["model_id"]])
    th, _ = E.choose_threshold(PV["occupancy"], val_gt)
    assert rep["iou_threshold"] == th
    # ... applied unchanged to test
    test_gt = np.stack([gt[m] for m in P["model_id"]])
    assert rep["iou"] == pytest.approx(float(np.mean(E.voxel_iou(P["occupancy"], test_gt, th))))
    # the mean shape, thresholded the same way on val
    ms = np.load(mug_dataset / "meanshape.npy")
    ms_th, _ = E.choose_threshold(np.broadcast_to(ms, val_gt.shape), val_gt)
    assert rep["meanshape_iou_threshold"] == ms_th
    assert rep["meanshape_iou"] == pytest.approx(
        float(np.mean(E.voxel_iou(np.broadcast_to(ms, test_gt.shape), test_gt, ms_th))))
    # pose from the angles in degrees
    err = E.rotation_error_deg(E.rotations(P["azimuth"], P["elevation"]),
                               E.rotations(P["azimuth_gt"], P["elevation_gt"]))
    assert rep["pose_median_deg"] == pytest.approx(float(np.median(err)), abs=1e-3)
    assert rep["pose_acc_pi6"] == pytest.approx(float(np.mean(err < 30)))
    # the silhouette-aware error: never above the plain one, summarised the same way
    sil = P["pose_err_sil_deg"]
    assert sil.shape == err.shape and (sil <= P["pose_err_deg"] + 1e-6).all()
    assert rep["pose_sil_median_deg"] == pytest.approx(float(np.median(sil)), abs=1e-6)
    assert 0.0 <= rep["pose_sil_ambiguous_views_frac"] <= 1.0
    # the ground-truth angles are the dataset's
    from s3d_data import shards
    cams = {(v["model_id"], v["view"]): (v["azimuth"], v["elevation"])
            for v in shards.iter_views(mug_dataset, "test")}
    for m, v, a, e in zip(P["model_id"], P["view"], P["azimuth_gt"], P["elevation_gt"]):
        assert cams[(str(m), int(v))] == pytest.approx((a, e))


def test_views_are_seeded(smoke_run, mug_dataset, tmp_path):
    from s3d_model.evaluate import evaluate_run
    a = evaluate_run(smoke_run, mug_dataset, seed=0, device="cpu", n_points=256)[1]
    b = evaluate_run(smoke_run, mug_dataset, seed=0, device="cpu", n_points=256)[1]
    c = evaluate_run(smoke_run, mug_dataset, seed=5, device="cpu", n_points=256)[1]
    np.testing.assert_array_equal(a["view"], b["view"])
    np.testing.assert_array_equal(a["occupancy"], b["occupancy"])
    assert not np.array_equal(a["view"], c["view"])


def test_several_runs_give_one_table(smoke_run, mug_dataset, tmp_path):
    out = tmp_path / "both"
    code, text = _cli(smoke_run, smoke_run, "--data", mug_dataset, "--out", out, "--no-pictures",
                      "--points", 256, "--device", "cpu")
    assert code == 0, text
    rep = json.loads((out / "report.json").read_text())
    assert [r["label"] for r in rep["runs"]] == ["eval-smoke-run", "eval-smoke-run-2"]
    assert len(rep["table"]) == 2 and "iou" in rep["mean"]
    md = (out / "report.md").read_text()
    assert md.count("| eval-smoke-run") == 12            # two rows in Tables 1, 1b, 1c, 2, 2b, 2c
    assert md.count("### Table 1:") == 1 and md.count("### Table 2:") == 1
    assert md.count("### Table 1c:") == 1 and md.count("### Table 2b:") == 1
    assert md.count("### Table 2c:") == 1
    assert "Single-view visual hull" in md and "True shapes" in md
    for label in ("eval-smoke-run", "eval-smoke-run-2"):
        assert (out / label / "report.json").is_file() and (out / label / "predictions.npz").is_file()
    # again into the same REPORT_DIR: the new files replace the old ones, nothing else is left
    before = (out / "report.json").stat().st_mtime_ns
    (out / "notes.txt").write_text("mine")
    code, text = _cli(smoke_run, smoke_run, "--data", mug_dataset, "--out", out, "--no-pictures",
                      "--points", 256, "--device", "cpu", "--seed", 3)
    assert code == 0, text
    assert (out / "report.json").stat().st_mtime_ns > before
    assert json.loads((out / "report.json").read_text())["runs"][0]["seed"] == 3
    assert (out / "notes.txt").read_text() == "mine"
    assert not list(tmp_path.glob(".*tmp*"))


@pytest.mark.parametrize("case", ["missing_run", "not_a_run", "foreign_ckpt", "missing_data",
                                  "several_without_out", "size"])
def test_bad_input_gets_one_line(case, smoke_run, mug_dataset, tmp_path):
    out = tmp_path / "rep"
    args = [smoke_run, "--data", mug_dataset, "--out", out]
    if case == "missing_run":
        args[0], expect = tmp_path / "nope", "no such run directory"
    elif case == "not_a_run":
        (tmp_path / "empty").mkdir()
        args[0], expect = tmp_path / "empty", "no checkpoint.pt"
    elif case == "foreign_ckpt":
        import torch
        (tmp_path / "other").mkdir()
        torch.save({"state_dict": {}}, tmp_path / "other" / "checkpoint.pt")
        args[0], expect = tmp_path / "other", "not an s3d-train checkpoint"
    elif case == "missing_data":
        args[2], expect = tmp_path / "nodata", "no such dataset directory"
    elif case == "several_without_out":
        args, expect = [smoke_run, smoke_run, "--data", mug_dataset], "need --out"
    else:
        args += ["--size-m", "-1"]
        expect = "positive number"
    code, text = _cli(*args)
    assert code == 2, text
    assert expect in text and "Traceback" not in text
    assert len([ln for ln in text.splitlines() if "error" in ln]) == 1
    assert not out.exists()


def _fake_report(label, category, sha, iou, ms_iou, med, acc, const_med=100.0):
    return {"label": label, "category": category, "dataset_sha256": sha, "split": "test",
            "run": {"dir": f"/runs/{label}", "supervision": "silhouette", "config_name": "cpu",
                    "step": 10},
            "iou": iou, "iou_threshold": 0.4, "iou_threshold_source": "val",
            "meanshape_iou": ms_iou, "meanshape_iou_threshold": 0.3,
            "hausdorff": 0.05, "meanshape_hausdorff": 0.06, "hausdorff_mm": None,
            "pose_median_deg": med, "pose_acc_pi6": acc, "constant_pose_median_deg": const_med,
            "constant_pose_acc_pi6": 0.1, "visual_hull_iou": ms_iou + 0.01,
            "spread_iou": 0.9, "spread_iou_true": 0.3, "pose_sym_median_deg": med - 1.0,
            "pose_sym_acc_pi6": acc, "pose_symmetric_views_frac": 0.25, "mirror_plane": "x",
            "pose_sym_definition": "rotations about up, IoU >= 0.95"}


def test_combined_table_has_a_column_per_category_and_a_mean():
    from s3d_model.evaluate import tables_markdown
    reps = [_fake_report("mugs", "mug", "a" * 64, 0.5, 0.4, 20.0, 0.7),
            _fake_report("chairs", "chair", "b" * 64, 0.3, 0.2, 40.0, 0.3)]
    md = "\n".join(tables_markdown(reps))
    assert "| Method | mug | chair | Mean |" in md
    assert "| Mean shape | 0.400 | 0.200 | 0.300 |" in md
    assert "| mugs (silhouettes, cpu, step 10) | 0.500 | — | 0.500 |" in md
    assert "| chairs (silhouettes, cpu, step 10) | — | 0.300 | 0.300 |" in md
    assert "| True shapes | 0.300 | 0.300 | 0.300 |" in md
    assert ("| Method | mug Med-Err ↓ | mug Acc π/6 ↑ | chair Med-Err ↓ | chair Acc π/6 ↑ "
            "| Mean Med-Err | Mean Acc π/6 |") in md
    assert "| mugs (silhouettes, cpu, step 10) | 20.0 | 0.70 | — | — | 20.0 | 0.70 |" in md


def test_a_fixed_threshold_and_a_missing_val_split(smoke_run, mug_dataset, tmp_path):
    code, text = _cli(smoke_run, "--data", mug_dataset, "--out", tmp_path / "a", "--val-split",
                      "nosuch", "--no-pictures", "--points", 64)
    assert code == 2 and "--threshold" in text and "Traceback" not in text, text
    code, text = _cli(smoke_run, "--data", mug_dataset, "--out", tmp_path / "b", "--val-split",
                      "nosuch", "--threshold", 0.45, "--no-pictures", "--points", 64)
    assert code == 0, text
    rep = json.loads((tmp_path / "b" / "report.json").read_text())
    assert rep["iou_threshold"] == 0.45 and rep["iou_threshold_source"] == "fixed"
    assert not (tmp_path / "b" / "predictions_val.npz").exists()


def test_crop_evaluates_views_as_predict_sees_photos(smoke_run, mug_dataset, tmp_path):
    # --crop: each view goes in as s3d-predict takes a photo with its mask, so
    # the evaluation's occupancy of a view is the predictor's of that photo.
    from s3d_data import shards
    from s3d_model import load_predictor
    code, text = _cli(smoke_run, "--data", mug_dataset, "--out", tmp_path / "c", "--crop",
                      "--threshold", 0.4, "--no-pictures", "--points", 64, "--device", "cpu")
    assert code == 0, text
    rep = json.loads((tmp_path / "c" / "report.json").read_text())
    p = load_predictor(smoke_run, device="cpu")
    assert rep["crop_fill"] == pytest.approx(p.fill) and rep["input"].startswith("cropped")
    assert rep["visual_hull_iou"] is None or not np.isfinite(rep["visual_hull_iou"])
    P = np.load(tmp_path / "c" / "predictions.npz")
    views = {(v["model_id"], v["view"]): v for v in shards.iter_views(mug_dataset, "test")}
    key = (str(P["model_id"][0]), int(P["view"][0]))
    out = p.predict(views[key]["rgb"], views[key]["mask"])
    np.testing.assert_allclose(out["occupancy"], P["occupancy"][0], atol=1e-5)
    assert out["pose"]["azimuth_deg"] == pytest.approx(float(P["azimuth"][0]), abs=1e-3)



def test_pose_select_overrides_the_runs_choice(smoke_run, mug_dataset, tmp_path):
    code, text = _cli(smoke_run, "--data", mug_dataset, "--out", tmp_path / "st",
                      "--pose-select", "student", "--device", "cpu", "--no-pictures")
    assert code != 0 and "no student head" in text and "Traceback" not in text
    code, text = _cli(smoke_run, "--data", mug_dataset, "--out", tmp_path / "sil",
                      "--pose-select", "silhouette", "--device", "cpu", "--no-pictures")
    assert code == 0, text
    rep = json.loads((tmp_path / "sil" / "report.json").read_text())
    assert rep["pose_select"] == "silhouette" and rep["pose_select_source"] == "--pose-select"
    # the chosen hypothesis, before the smoke preset's test-time fit refines it
    assert rep["pose_median_deg_network"] == rep["pose_median_deg_by_choice"]["silhouette"]


def test_the_fit_is_scored_beside_the_network_alone(smoke_run, mug_dataset, tmp_path):
    before = (smoke_run / "threshold.json").read_text() \
        if (smoke_run / "threshold.json").is_file() else None
    fit = tmp_path / "fit.toml"
    # 48 does not divide the 64-px masks: the fit takes the largest size that does
    fit.write_text('base = "smoke"\n[model]\nfit_steps = 5\nfit_pose_lr = 0.5\nfit_starts = 3\n'
                   'fit_elevation_starts = 2\nfit_rank = "misfit"\n'
                   'fit_size = 48\nfit_refine_steps = 2\nfit_residual_size = 2\n'
                   'fit_warp_size = 2\nfit_warp_prior = 10.0\nfit_free_mirror = true\n')
    code, text = _cli(smoke_run, "--data", mug_dataset, "--out", tmp_path / "fit",
                      "--fit", fit, "--device", "cpu", "--no-pictures")
    assert code == 0, text
    assert "the network alone, before the fit to the mask" in text
    assert f"s3d-eval: {smoke_run.name}: predict and fit" in text   # minutes on real sets: a bar
    rep = json.loads((tmp_path / "fit" / "report.json").read_text())
    assert rep["fit_steps"] == 5 and rep["fit_pose_lr"] == 0.5 and rep["fit_starts"] == 3
    assert rep["fit_source"] == f"--fit {fit}"
    assert 0.0 <= rep["iou_network"] <= 1.0 and 0.0 <= rep["spread_iou_network"] <= 1.0
    assert rep["fit_size"] == 48 and rep["fit_px"] == 32
    md = (tmp_path / "fit" / "report.md").read_text()
    assert "Test-time fit to each input's mask" in md and "silhouettes at 32 px" in md
    assert "3 azimuths evenly around the circle and 2 elevations evenly over the range" in md
    assert rep["fit_rank"] == "misfit"
    assert "the starts ranked by their silhouette misfit alone (not the priors)" in md
    assert "fitted to the mask (5 steps, 2 more at 32 px)" in md   # the tables' row
    # both free parts of the fit, carried into its refinement, and said so
    assert rep["fit_residual_size"] == 2 and rep["fit_warp_size"] == 2
    assert "a free 2×2×2 residual beside the basis" in md
    assert "V warped by a 2×2×2 lattice of displacements (step 0.005, prior 10)" in md
    assert rep["fit_free_mirror"] and "the free parts symmetric about the category's mirror" in md
    assert f"Protocol: {rep['views_per_instance']} test view" in md
    # smoke's "auto" axes, resolved by the run's own width coupling, said in both reports
    run = load_checkpoint(smoke_run / CHECKPOINT)["run"]
    coupling, sides = run.width_coupling, run.front_side_iou
    assert rep["fit_scale_axes"] == "auto" and rep["width_coupling"] == coupling
    assert sides is not None and rep["front_side_iou"] == sides
    assert rep["fit_scale_axes_used"] == scale_axes("auto", coupling, sides)
    assert (f"auto: the category's width coupling {coupling:.2f}, front/side IoU {sides:.2f})"
            in (tmp_path / "fit" / "report.md").read_text())
    # not the run's own fit, so s3d-predict's threshold is left alone
    after = (smoke_run / "threshold.json").read_text() \
        if (smoke_run / "threshold.json").is_file() else None
    assert after == before
    # the network's answer is what an evaluation without the fit reports
    code, text = _cli(smoke_run, "--data", mug_dataset, "--out", tmp_path / "plain",
                      "--fit", "none", "--device", "cpu", "--no-pictures", "--quiet")
    plain = json.loads((tmp_path / "plain" / "report.json").read_text())
    assert code == 0 and plain["fit_steps"] == 0 and "iou_network" not in plain
    assert "s3d-eval:" not in text   # --quiet: no bar
    assert rep["iou_network"] == pytest.approx(plain["iou"], abs=1e-9)
    assert rep["pose_median_deg_network"] == pytest.approx(plain["pose_median_deg"], abs=1e-9)
    # a config that cannot be read is one line, no report
    code, text = _cli(smoke_run, "--data", mug_dataset, "--out", tmp_path / "bad",
                      "--fit", tmp_path / "nosuch.toml", "--device", "cpu", "--no-pictures")
    assert code == 2 and "nosuch.toml" in text and "Traceback" not in text
    assert not (tmp_path / "bad").exists()
    # the run's own fit given by name is the run's own: its threshold is saved
    code, text = _cli(smoke_run, "--data", mug_dataset, "--out", tmp_path / "own",
                      "--fit", "smoke", "--device", "cpu", "--no-pictures")
    own = json.loads((tmp_path / "own" / "report.json").read_text())
    assert code == 0 and own["fit_source"] == "the run's config" and "left as it was" not in text
    saved = json.loads((smoke_run / "threshold.json").read_text())
    assert saved["report"] == str((tmp_path / "own").resolve())


def test_a_mirrored_fit_needs_the_categorys_plane(smoke_run, tmp_path):
    from dataclasses import replace

    from s3d_model.evaluate import EvalError, open_run, override_test_time
    _, record, model = open_run(smoke_run)
    assert record.mirror_plane in ("x", "z")
    fit = tmp_path / "mirror.toml"
    fit.write_text('base = "smoke"\n[model]\nfit_warp_size = 2\nfit_free_mirror = true\n')
    with pytest.raises(EvalError, match="fit_free_mirror = true needs the category's mirror plane"):
        override_test_time(model, replace(record, mirror_plane=None), smoke_run, fit=str(fit))
    override_test_time(model, record, smoke_run, fit=str(fit))
    assert model.fit_warp.mirror in (0, 2) and model.fit_residual is None
    model.mirror_plane = None
    with pytest.raises(ValueError, match="fit_free_mirror"):
        model.fit_warp
