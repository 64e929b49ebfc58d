"""The protocol driver (s3d_model.reproduce, s3d-reproduce): derived method
configs, an end-to-end run on the small mug dataset, resuming, and clean
errors."""

import json
import shutil

import pytest
from click.testing import CliRunner

from s3d_model.cli import reproduce_main
from s3d_model.config import preset
from s3d_model.reproduce import (METHODS, ReproduceError, method_config, protocol_configs,
                                 reproduce)
from s3d_model.run import load_checkpoint
from s3d_model.trainer import train

from .conftest import N_MUGS, REPO


def test_each_method_changes_only_its_factor():
    base = preset("cpu")
    cfgs = {m: method_config(base, m) for m in METHODS}
    assert cfgs["selfsup"].to_dict() == base.to_dict()
    assert cfgs["voxels"].supervision == "voxels" and cfgs["voxels"].pose_steps == 0
    # The 3D-supervised row differs from ours in the loss alone: same network,
    # same test-time pose choice.
    assert cfgs["voxels"].model == base.model
    assert cfgs["voxels"].residual_l2 == base.residual_l2
    assert cfgs["voxels"].basis_prior == base.basis_prior
    tp, tp24 = cfgs["truepose"], cfgs["truepose-views24"]
    assert tp.data.pose == "true" and tp.pose_steps == 0 and tp.model == base.model
    assert tp.supervision == "silhouette" and tp.data.views_per_instance == 1
    assert tp24.data.pose == "true" and tp24.data.views_per_instance == 24
    assert cfgs["no-pose-first"].pose_steps == 0
    assert cfgs["no-pose-first"].replace(pose_steps=base.pose_steps,
                                         name="cpu").to_dict() == base.to_dict()
    assert cfgs["views24"].data.views_per_instance == 24
    nm = cfgs["no-meanshape"]
    assert nm.model.shape_prior == "none" and nm.steps == base.steps
    assert nm.pose_steps == base.pose_steps
    assert {c.name for c in cfgs.values()} == {"cpu"} | {f"cpu-{m}" for m in METHODS
                                                       if m != "selfsup"}
    with pytest.raises(ReproduceError, match="unknown method 'nope'"):
        method_config(base, "nope")


def test_shortened_runs_keep_the_stage_proportions():
    cfgs = protocol_configs(preset("cpu"), ["selfsup", "voxels", "no-pose-first"], steps=1500)
    assert (cfgs["selfsup"].steps, cfgs["selfsup"].pose_steps) == (1500, 600)
    assert (cfgs["voxels"].steps, cfgs["voxels"].pose_steps) == (1500, 0)
    assert cfgs["no-pose-first"].pose_steps == 0
    assert protocol_configs(preset("cpu"), ["selfsup"])["selfsup"] == preset("cpu")


def _copy_dataset(mug_dataset, out):
    (out / "data").mkdir(parents=True)
    shutil.copytree(mug_dataset, out / "data" / "mug")


def test_protocol_end_to_end_then_resumed(mug_dataset, tmp_path):
    out = tmp_path / "repro"
    _copy_dataset(mug_dataset, out)
    # An interrupted run: the next command must continue it, not start over.
    cfg = method_config(preset("smoke"), "no-pose-first")
    part = train(out / "data" / "mug", out / "runs" / "mug-no-pose-first", cfg,
                 progress=False, stop_after=3, log=lambda m: None)
    assert part["status"] == "stopped" and part["step"] == 3

    methods = ["selfsup", "voxels", "no-meanshape", "no-pose-first", "truepose"]
    done = reproduce(out, ["mug"], config="smoke", methods=methods, limit=N_MUGS,
                     specs=REPO / "render_specs", views_per_instance=1, progress=False,
                     log=lambda m: None)
    for m in methods:
        s = json.loads((out / "runs" / f"mug-{m}" / "summary.json").read_text())
        assert s["status"] == "finished" and s["step"] == 6, m
    steps = [json.loads(line)["step"] for line in
             (out / "runs" / "mug-no-pose-first" / "metrics.jsonl").read_text().splitlines()]
    assert steps == sorted(set(steps)) and steps[-1] == 6  # continued from step 3

    text = (out / "results.md").read_text()
    assert text == done["markdown"]
    report = json.loads((out / "eval" / "report.json").read_text())
    by_label = {r["label"]: r for r in report["runs"]}
    assert set(by_label) == {f"mug-{m}" for m in methods}
    for m in methods:
        r = by_label[f"mug-{m}"]
        table1 = text.split("### Table 2")[0]
        row = next(line for line in table1.splitlines()
                   if line.startswith(f"| {METHODS[m].label} |"))
        assert row.split("|")[2].strip() == f"{r['iou']:.3f}"
        assert (out / "eval" / f"mug-{m}" / "examples.png").is_file()
    assert done["pictures"] == [out / "eval" / f"mug-{m}" for m in sorted(methods)]
    ms = by_label["mug-selfsup"]["meanshape_iou"]
    assert f"| Mean shape | {ms:.3f} |" in text
    gain = by_label["mug-selfsup"]["iou"] - ms
    assert f"Ours: silhouettes only: mug {gain:+.3f}" in text.split("### Table 1c")[0]
    assert "| Ours: silhouettes only | " in text and "14.6 / 0.70" in text
    sel = by_label["mug-selfsup"]
    assert "mug silhouette-aware" in text and "Test views with another pose of the same" in text
    row = next(line for line in text.split("### Table 2")[1].splitlines()
               if line.startswith("| Ours: silhouettes only |"))
    assert row.split("|")[4].strip() == (f"{sel['pose_sil_median_deg']:.1f} / "
                                         f"{sel['pose_sil_acc_pi6']:.2f}")
    assert (out / "meanshape" / "mug.png").is_file() and (out / "meanshape" / "mug.obj").is_file()
    assert not (out / "data" / "mug" / "meanshape.png").exists()  # the dataset is untouched
    times = json.loads((out / "times.json").read_text())
    assert {f"mug/{m}/train" for m in methods} <= set(times) and "eval" in times

    # Again: nothing is re-rendered or retrained, the evaluation is redone.
    mtimes = {m: (out / "runs" / f"mug-{m}" / "checkpoint.pt").stat().st_mtime_ns
              for m in methods}
    again = reproduce(out, ["mug"], config="smoke", methods=methods, limit=N_MUGS,
                      specs=REPO / "render_specs", views_per_instance=1, pictures=False,
                      progress=False, log=lambda m: None)
    assert {m: (out / "runs" / f"mug-{m}" / "checkpoint.pt").stat().st_mtime_ns
            for m in methods} == mtimes
    times2 = json.loads((out / "times.json").read_text())
    assert all(times2[f"mug/{m}/train"] == times[f"mug/{m}/train"] for m in methods)
    assert again["markdown"].split("### Runs")[0] == text.split("### Runs")[0]
    ck = load_checkpoint(out / "runs" / "mug-no-meanshape" / "checkpoint.pt")
    assert ck["run"].config.model.shape_prior == "none"

    # Another --limit into the same OUT: a message, and the dataset kept as it was.
    manifest = (out / "data" / "mug" / "manifest.json").read_bytes()
    result = CliRunner().invoke(reproduce_main, ["--out", str(out), "--categories", "mug",
                                                 "--limit", str(N_MUGS - 1), "--specs",
                                                 str(REPO / "render_specs"), "--quiet"])
    assert result.exit_code == 2, result.output
    assert "was made from another spec or --limit" in result.output
    assert "Traceback" not in result.output
    assert (out / "data" / "mug" / "manifest.json").read_bytes() == manifest


@pytest.mark.parametrize("args, message", [
    (["--categories", "spoon"], "no render spec for category 'spoon'"),
    (["--methods", "selfsup magic"], "unknown method 'magic'"),
    (["--config", "nonesuch"], "unknown config 'nonesuch'"),
    (["--categories", " , "], "at least one category"),
])
def test_user_mistakes_get_one_line(args, message, tmp_path):
    result = CliRunner().invoke(reproduce_main, ["--out", str(tmp_path / "o"), "--specs",
                                                 str(REPO / "render_specs"), *args])
    assert result.exit_code == 2, result.output
    assert message in result.output and "Traceback" not in result.output
    assert not (tmp_path / "o").exists()
