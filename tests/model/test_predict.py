"""s3d-predict end to end (a smoke model trained once per session), the
photo crop, batch mode, and bad input: one line, non-zero exit, nothing
half-written."""

import json

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from s3d_model.cli import predict_main
from s3d_model.fitting import scale_axes
from s3d_model.predict import PredictError, prepare_input
from s3d_model.run import CHECKPOINT, load_checkpoint

FILES = {"voxels.npy", "mesh.obj", "mesh.ply", "points.ply", "pose.json", "preview.png"}


@pytest.fixture(scope="module")
def views(mug_dataset):
    """Two test views (rgb, mask, azimuth) of the mug fixture."""
    from s3d_data import shards
    out = [v for v in shards.iter_views(mug_dataset, "test") if v["view"] in (3, 11)]
    return out[:2]


def _cli(*args):
    result = CliRunner().invoke(predict_main, [str(a) for a in args])
    return result.exit_code, result.output


def _photo(view, tmp_path, name="photo"):
    """The view pasted, 2.5x larger, into a grey 300x400 'photo' + its mask."""
    big = np.full((300, 400, 3), 90, np.uint8)
    up = np.asarray(Image.fromarray(view["rgb"]).resize((160, 160), Image.BICUBIC))
    m = np.asarray(Image.fromarray(np.rint(view["mask"] * 255).astype(np.uint8))
                   .resize((160, 160), Image.BILINEAR))
    big[120:280, 200:360] = up
    mask = np.zeros((300, 400), np.uint8)
    mask[120:280, 200:360] = m
    Image.fromarray(big).save(tmp_path / f"{name}.jpg", quality=95)
    Image.fromarray(mask).save(tmp_path / f"{name}.mask.png")
    return tmp_path / f"{name}.jpg", tmp_path / f"{name}.mask.png"


def test_predict_from_a_rendered_view(smoke_run, views, tmp_path):
    img = tmp_path / "view.png"
    Image.fromarray(views[0]["rgb"]).save(img)
    out = tmp_path / "out"
    code, text = _cli(smoke_run, img, "--out", out, "--size-m", "0.1", "--device", "cpu")
    assert code == 0, text
    assert {p.name for p in out.iterdir()} == FILES
    vox = np.load(out / "voxels.npy")
    assert vox.shape == (32, 32, 32) and vox.dtype == np.float32 and 0 <= vox.min() <= vox.max() <= 1
    pose = json.loads((out / "pose.json").read_text())
    from s3d_data.cameras import rotation_from_angles
    R = np.array(pose["R"])
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-5)
    np.testing.assert_allclose(R, rotation_from_angles(pose["azimuth_deg"], pose["elevation_deg"]),
                               atol=1e-5)
    assert 0 <= pose["azimuth_deg"] < 360 and pose["units"] == "m" and pose["size_m"] == 0.1
    assert pose["input"]["mode"] == "as-is" and pose["threshold_source"] in ("default",
                                                                              "s3d-eval (chosen on val)")
    # meshes and points agree and are in metres (the object's longest side is 0.1 m)
    obj = (out / "mesh.obj").read_text().splitlines()
    nv = sum(ln.startswith("v ") for ln in obj)
    nf = sum(ln.startswith("f ") for ln in obj)
    assert nv == pose["n_vertices"] > 0 and nf == pose["n_faces"] > 0
    ply = (out / "mesh.ply").read_text().splitlines()
    assert f"element vertex {nv}" in ply and f"element face {nf}" in ply
    pts_lines = (out / "points.ply").read_text().splitlines()
    start = pts_lines.index("end_header") + 1
    pts = np.array([[float(x) for x in ln.split()] for ln in pts_lines[start:]])
    # (below 0.5 the surface may reach half a cell beyond the cube's faces)
    half = 0.5 if pose["threshold"] >= 0.5 else 0.5 + 0.5 / 32
    assert pts.shape == (4096, 3) and np.abs(pts).max() <= 0.1 * half + 1e-6
    with Image.open(out / "preview.png") as im:
        assert im.size[0] >= 5 * 128
    assert not list(tmp_path.glob(".*tmp*"))


def test_predict_from_a_photo_with_its_mask(smoke_run, views, tmp_path):
    img, mask = _photo(views[0], tmp_path)
    code, text = _cli(smoke_run, img, "--mask", mask, "--out", tmp_path / "p", "--device", "cpu",
                      "--no-preview")
    assert code == 0, text
    pose = json.loads((tmp_path / "p" / "pose.json").read_text())
    assert pose["input"]["mode"] == "cropped" and pose["units"].startswith("normalised")
    x0, y0, x1, y1 = pose["input"]["bbox_xyxy"]
    assert 200 <= x0 and x1 <= 360 and 120 <= y0 and y1 <= 280
    assert not (tmp_path / "p" / "preview.png").exists()


def test_the_crop_centres_and_scales_the_mask():
    rgb = np.zeros((100, 200, 3), np.uint8)
    mask = np.zeros((100, 200), np.float32)
    mask[10:50, 150:170] = 1.0                        # 20 wide, 40 high
    net, net_mask, info = prepare_input(rgb, mask, 64, fill=0.5)
    assert net.shape == (64, 64, 3) and net_mask.shape == (64, 64)
    ys, xs = np.nonzero(net_mask > 0.5)
    assert ys.max() - ys.min() + 1 == pytest.approx(32, abs=1)   # 40 px -> half of 64
    assert (ys.min() + ys.max() + 1) / 2 == pytest.approx(32, abs=1)
    assert (xs.min() + xs.max() + 1) / 2 == pytest.approx(32, abs=1)
    assert (net[net_mask == 0] == 255).all()         # background (and padding) white
    assert info["crop_xywh"] == [120, -10, 80, 80]
    with pytest.raises(PredictError, match="needs --mask"):
        prepare_input(rgb, None, 64)


def test_fine_tuning_images_are_framed_as_predict_frames_them(tmp_path):
    # One crop for both commands: the image-only dataset's view of a photo is
    # the network input s3d-predict makes of it, at the same fill.
    from s3d_data import build_images, iter_views
    from s3d_data.crop import margin_of_fill
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)   # a busy background
    mask = np.zeros((120, 160), np.float32)
    mask[30:90, 100:130] = 1.0
    (tmp_path / "photos").mkdir()
    (tmp_path / "masks").mkdir()
    Image.fromarray(rgb).save(tmp_path / "photos" / "a.png")
    Image.fromarray((mask * 255).astype(np.uint8)).save(tmp_path / "masks" / "a.png")
    build_images(tmp_path / "photos", tmp_path / "out", "mug", masks_dir=tmp_path / "masks",
                 margin=margin_of_fill(0.55), progress=False)
    (view,) = list(iter_views(tmp_path / "out" / "mug"))
    net, net_mask, info = prepare_input(rgb, mask, 64, fill=0.55)
    assert np.array_equal(view["rgb"], net)
    assert np.array_equal(view["mask"], net_mask)
    assert (view["rgb"][view["mask"] == 0] == 255).all()       # the background is gone


def test_batch_mode_over_a_folder(smoke_run, views, tmp_path):
    folder = tmp_path / "imgs"
    folder.mkdir()
    _photo(views[0], folder, "a")
    Image.fromarray(views[1]["rgb"]).save(folder / "b.png")          # a rendered view, no mask
    out = tmp_path / "out"
    code, text = _cli(smoke_run, folder, "--out", out, "--device", "cpu", "--no-preview",
                      "--points", 64)
    assert code == 0, text
    assert sorted(p.name for p in out.iterdir()) == ["a", "b"]
    a = json.loads((out / "a" / "pose.json").read_text())
    b = json.loads((out / "b" / "pose.json").read_text())
    assert a["input"]["mode"] == "cropped" and a["input"]["mask"].endswith("a.mask.png")
    assert b["input"]["mode"] == "as-is" and b["input"]["mask"] is None


def test_the_fit_to_the_mask_is_the_runs_own_unless_told(smoke_run, views, tmp_path):
    img, mask = _photo(views[0], tmp_path)
    steps, stretch, axes = {}, {}, {}
    for name, extra in (("own", []), ("none", ["--fit", "none"])):
        code, text = _cli(smoke_run, img, "--mask", mask, "--out", tmp_path / name,
                          "--device", "cpu", "--no-preview", *extra)
        assert code == 0, text
        pose = json.loads((tmp_path / name / "pose.json").read_text())
        steps[name], stretch[name] = pose["fit_steps"], pose["fit_stretch"]
        axes[name] = pose["fit_stretch_axes"]
    run = load_checkpoint(smoke_run / CHECKPOINT)["run"]
    assert axes == {"own": scale_axes("auto", run.width_coupling, run.front_side_iou),
                    "none": None}
    assert steps == {"own": 3, "none": 0}     # the smoke preset fits 3 steps
    assert len(stretch["own"]) == 3 and stretch["own"] != [1.0, 1.0, 1.0]  # and stretches
    assert stretch["none"] is None
    own, none = (np.load(tmp_path / n / "voxels.npy") for n in ("own", "none"))
    assert not np.array_equal(own, none)


@pytest.mark.parametrize("case", ["unreadable", "mask_size", "empty_mask", "foreign_ckpt",
                                  "missing_run", "no_mask_photo", "missing_image", "bad_fit"])
def test_bad_input_gets_one_line_and_writes_nothing(case, smoke_run, views, tmp_path):
    img = tmp_path / "view.png"
    Image.fromarray(views[0]["rgb"]).save(img)
    run, extra = smoke_run, []
    if case == "unreadable":
        img.write_bytes(b"\x89PNG\r\n\x1a\n this is not a png")
        expect = "cannot read the image"
    elif case == "mask_size":
        Image.fromarray(np.full((32, 32), 255, np.uint8)).save(tmp_path / "m.png")
        extra, expect = ["--mask", tmp_path / "m.png"], "must be the same size"
    elif case == "empty_mask":
        Image.fromarray(np.zeros((64, 64), np.uint8)).save(tmp_path / "m.png")
        extra, expect = ["--mask", tmp_path / "m.png"], "the mask is empty"
    elif case == "foreign_ckpt":
        import torch
        run = tmp_path / "other"
        run.mkdir()
        torch.save({"weights": [1, 2, 3]}, run / "checkpoint.pt")
        expect = "not an s3d-train checkpoint"
    elif case == "missing_run":
        run, expect = tmp_path / "no_run", "no such run directory"
    elif case == "bad_fit":
        extra, expect = ["--fit", tmp_path / "nosuch.toml"], "nosuch.toml"
    elif case == "no_mask_photo":
        Image.fromarray(np.zeros((40, 60, 3), np.uint8)).save(img)
        expect = "needs --mask"
    else:
        img, expect = tmp_path / "nothing.png", "no such image file"
    out = tmp_path / "out"
    code, text = _cli(run, img, "--out", out, "--device", "cpu", *extra)
    assert code == 2, text
    assert expect in text and "Traceback" not in text
    assert len(text.strip().splitlines()) == 1, text
    assert not out.exists()
    assert not list(tmp_path.glob(".*tmp*"))


def test_a_folder_reports_every_bad_pair_and_completes_the_rest(smoke_run, views, tmp_path):
    photos, masks = tmp_path / "photos", tmp_path / "masks"
    photos.mkdir()
    masks.mkdir()
    for name in ("good1", "good2", "nomask", "empty", "small", "junkmask"):
        _photo(views[0], photos, name)
        (photos / f"{name}.mask.png").rename(masks / f"{name}.png")
    (masks / "nomask.png").unlink()
    Image.fromarray(np.zeros((300, 400), np.uint8)).save(masks / "empty.png")
    Image.fromarray(np.full((30, 40), 255, np.uint8)).save(masks / "small.png")
    (masks / "junkmask.png").write_bytes(b"junk")
    (photos / "unreadable.jpg").write_bytes(b"junk")
    out = tmp_path / "out"
    code, text = _cli(smoke_run, photos, "--mask", masks, "--out", out, "--device", "cpu",
                      "--no-preview", "--points", 64)
    assert code == 1, text
    assert "Traceback" not in text
    assert sorted(p.name for p in out.iterdir()) == ["good1", "good2"]
    for name, why in [("nomask", "no mask in"), ("empty", "the mask is empty"),
                      ("small", "must be the same size"), ("junkmask", "cannot read the mask"),
                      ("unreadable", "cannot read the image")]:
        assert any(name in line and why in line for line in text.splitlines()), (name, text)
    assert "2 of 7 images predicted; 5 could not be" in text


def _on_plain_background(view, colour=(40, 120, 200), noise=0.0, seed=0):
    """The view's object on a plain coloured 200x300 photo, and its true mask."""
    rng = np.random.default_rng(seed)
    big = np.empty((200, 300, 3), np.float32)
    big[:] = colour
    big += rng.normal(0.0, noise, big.shape)
    m = np.asarray(Image.fromarray(np.rint(view["mask"] * 255).astype(np.uint8))
                   .resize((128, 128), Image.BILINEAR)) / 255.0
    up = np.asarray(Image.fromarray(view["rgb"]).resize((128, 128), Image.BICUBIC))
    sl = (slice(40, 168), slice(100, 228))
    big[sl] = big[sl] * (1 - m[..., None]) + up * m[..., None]
    mask = np.zeros((200, 300), np.float32)
    mask[sl] = m
    return np.clip(np.rint(big), 0, 255).astype(np.uint8), mask


def test_auto_mask_finds_an_object_on_a_plain_background_and_refuses_a_busy_one(views):
    from s3d_model.predict import auto_mask
    rgb, truth = _on_plain_background(views[0], noise=2.0)
    m = auto_mask(rgb)
    t = truth > 0.5
    assert (m > 0.5).sum() > 0
    assert np.logical_and(m > 0.5, t).sum() / np.logical_or(m > 0.5, t).sum() > 0.85
    busy, _ = _on_plain_background(views[0], noise=40.0)
    with pytest.raises(PredictError, match="not a plain background"):
        auto_mask(busy)
    with pytest.raises(PredictError, match="stands out"):
        auto_mask(np.full((50, 60, 3), 128, np.uint8))


def test_the_python_api_gives_what_the_command_writes(smoke_run, views, tmp_path):
    from s3d_model import load_predictor
    rgb, _ = _on_plain_background(views[0])
    Image.fromarray(rgb).save(tmp_path / "photo.png")
    out = tmp_path / "out"
    code, text = _cli(smoke_run, tmp_path / "photo.png", "--mask", "auto", "--out", out,
                      "--device", "cpu", "--no-preview", "--points", 64)
    assert code == 0, text
    pose = json.loads((out / "pose.json").read_text())
    assert pose["input"]["mask"].startswith("auto")
    p = load_predictor(smoke_run, device="cpu")
    res = p.predict(rgb, "auto", n_points=64)
    assert np.array_equal(res["occupancy"], np.load(out / "voxels.npy"))
    assert res["pose"]["azimuth_deg"] == pose["azimuth_deg"]
    assert res["points"].shape == (64, 3) and res["network_input"].shape == (64, 64, 3)
    with pytest.raises(PredictError, match="uint8"):
        p.predict(rgb.astype(np.float32))


def test_a_failed_write_leaves_no_partial_directory(smoke_run, views, tmp_path, monkeypatch):
    import os

    from s3d_model import predict as P
    img = tmp_path / "view.png"
    Image.fromarray(views[0]["rgb"]).save(img)
    calls = {"n": 0}
    real = os.fsync

    def failing(fd):
        calls["n"] += 1
        if calls["n"] == 3:
            raise OSError(28, "No space left on device")
        return real(fd)

    monkeypatch.setattr(os, "fsync", failing)
    with pytest.raises(OSError):
        P.predict(smoke_run, img, out=tmp_path / "out", device="cpu", preview=False)
    assert not (tmp_path / "out").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["view.png"]
