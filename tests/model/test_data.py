"""Loading datasets: fixed views per instance, splits, the sampler."""

import numpy as np
import pytest
import torch

from s3d_model.data import (DataError, EpochSampler, choose_views, dataset_info, load_views,
                            resolve_dataset_dir)


def test_choose_views_is_fixed_per_model():
    a = choose_views(range(24), 3, 0, "proc-mug-000001")
    assert a == choose_views(list(reversed(range(24))), 3, 0, "proc-mug-000001")
    assert len(set(a)) == 3 and all(0 <= v < 24 for v in a)
    # other models and other seeds draw differently (somewhere)
    draws = {tuple(choose_views(range(24), 1, s, f"proc-mug-{i:06d}")) for i in range(10) for s in (0, 1)}
    assert len(draws) > 5


def test_sampler_state_round_trip():
    s = EpochSampler(10, 4, seed=3)
    [s.next() for _ in range(4)]
    state = s.state_dict()
    ahead = [s.next() for _ in range(5)]
    t = EpochSampler(10, 4, seed=99)
    t.load_state_dict(state)
    for x in ahead:
        assert torch.equal(t.next(), x)
    every = torch.cat([EpochSampler(10, 5, 0).next() for _ in range(1)])
    assert len(set(every.tolist())) == 5
    with pytest.raises(DataError, match="dataset changed"):
        EpochSampler(11, 4, 0).load_state_dict(state)


def test_dataset_errors(tmp_path):
    with pytest.raises(DataError, match="no such dataset"):
        resolve_dataset_dir(tmp_path / "missing")
    with pytest.raises(DataError, match="no manifest"):
        resolve_dataset_dir(tmp_path)


def test_load_views(mug_dataset):
    info = dataset_info(mug_dataset.parent)  # the --out directory works too
    assert info.path == mug_dataset and info.category == "mug" and not info.image_only
    assert info.distance == 2.0 and info.elevation_range == (0.0, 40.0)
    train = load_views(info, "train", views_per_instance=2, seed=0)
    assert len(train) == 2 * len(train.model_ids)
    assert train.voxels.shape == (len(train.model_ids), 32, 32, 32)
    assert train.rgb.dtype == torch.uint8 and train.rgb.shape[1:] == (64, 64, 3)
    again = load_views(info, "train", views_per_instance=2, seed=0)
    assert torch.equal(again.view, train.view)
    # azimuths agree with the view numbers (CONVENTIONS: az = 15 deg * v)
    np.testing.assert_allclose(train.azimuth.numpy(), 15.0 * train.view.numpy(), atol=1e-4)
    b = train.batch(torch.tensor([0, 3]), silhouette_size=32)
    assert b["mask"].shape == (2, 32, 32) and b["voxels"].shape == (2, 32, 32, 32)
    assert b["K"][0, 0, 2] == pytest.approx(16.0)
    val = load_views(info, "val", 1, 0, max_models=1)
    assert len(val.model_ids) == 1 and not set(val.model_ids) & set(train.model_ids)


def test_image_only_dataset(image_only_dataset):
    info = dataset_info(image_only_dataset)
    assert info.image_only and info.meanshape is None and info.distance is None
    views = load_views(info, "train", 1, 0)
    assert views.R is None and views.voxels is None and views.azimuth is None
    assert views.K.shape[1:] == (3, 3)


def test_load_views_decodes_only_what_it_uses(mug_dataset, monkeypatch):
    """The chosen views equal what s3d_data's reader gives, and no depth EXR
    (nor any other view's images) is decoded."""
    from s3d_data import shards

    info = dataset_info(mug_dataset)
    ref = {(v["model_id"], v["view"]): v for v in shards.iter_views(mug_dataset, "val")}
    calls = {"png": 0}
    real_png = shards.decode_png

    def no_exr(_data):
        raise AssertionError("a depth EXR was decoded")

    def count_png(data):
        calls["png"] += 1
        return real_png(data)

    monkeypatch.setattr(shards, "decode_exr", no_exr)
    monkeypatch.setattr(shards, "decode_png", count_png)
    views = load_views(info, "val", views_per_instance=2, seed=5)
    assert calls["png"] == 2 * len(views)  # rgb + mask of the chosen views only
    for i in range(len(views)):
        mid = views.model_ids[int(views.model_index[i])]
        r = ref[(mid, int(views.view[i]))]
        assert np.array_equal(views.rgb[i].numpy(), r["rgb"][..., :3])
        assert np.array_equal(views.mask[i].numpy(), r["mask"].astype(np.float32))
        for k in ("K", "R", "t"):
            assert np.array_equal(getattr(views, k)[i].numpy(), r[k].astype(np.float32)), k
        assert views.azimuth[i] == np.float32(r["azimuth"])
        assert np.array_equal(views.voxels[int(views.model_index[i])].numpy(), r["voxels"])


def test_broken_shard_is_a_data_error(mug_dataset, tmp_path):
    import shutil

    copy = tmp_path / "mug"
    shutil.copytree(mug_dataset, copy)
    shard = sorted((copy / "shards").glob("val-*.tar"))[0]
    shard.write_bytes(shard.read_bytes()[:2000])
    with pytest.raises(DataError, match="val-"):
        load_views(dataset_info(copy), "val", 1, 0)


def _projection_iou(views, size=64):
    from s3d_model.projection import project_silhouette
    sil = project_silhouette(views.voxels[views.model_index].float(), views.K, views.R, views.t,
                             size, 64)
    m = views.mask
    return float(((sil * m).sum() / (sil + m - sil * m).sum()))


def test_crop_views_maps_K_so_the_true_camera_projects_onto_the_crop(mug_dataset):
    from s3d_model.data import crop_views
    views = load_views(dataset_info(mug_dataset), "test", 2, 0)
    as_rendered = _projection_iou(views)
    cropped = crop_views(views, 0.8, camera="cropped")
    kept = crop_views(views, 0.8, camera="kept")
    assert torch.equal(cropped.rgb, kept.rgb) and torch.equal(cropped.mask, kept.mask)
    assert torch.equal(kept.K, views.K) and not torch.equal(cropped.K, views.K)
    # the object fills more of the crop: more mask pixels than as rendered
    assert cropped.mask.sum() > 1.5 * views.mask.sum()
    assert as_rendered > 0.85
    assert _projection_iou(cropped) > as_rendered - 0.03
    assert _projection_iou(kept) < as_rendered - 0.2


def test_crop_views_refuses_a_view_with_an_empty_mask(mug_dataset):
    from dataclasses import replace
    from s3d_model.data import crop_views
    views = load_views(dataset_info(mug_dataset), "test", 1, 0)
    views = replace(views, mask=views.mask.clone())
    views.mask[0] = 0.0
    with pytest.raises(DataError, match="empty mask"):
        crop_views(views, 0.5)


def test_stretch_images_keeps_the_true_camera_exact(mug_dataset):
    from dataclasses import replace
    from s3d_model.data import stretch_images
    views = load_views(dataset_info(mug_dataset), "test", 2, 0)
    n = len(views)
    rgb, mask, K = stretch_images(views.rgb, views.mask, views.K, torch.ones(n, 2))
    assert torch.equal(rgb, views.rgb) and torch.allclose(mask, views.mask, atol=1e-6)
    assert torch.equal(K, views.K)
    as_rendered = _projection_iou(views)
    s = torch.tensor([[0.75, 1.33], [1.3, 0.77]]).repeat(n, 1)[:n]
    rgb, mask, K = stretch_images(views.rgb, views.mask, views.K, s)
    assert rgb.dtype == torch.uint8 and rgb.shape == views.rgb.shape
    assert torch.allclose(K[:, 0, 0], views.K[:, 0, 0] * s[:, 0])
    assert torch.allclose(K[:, 1, 1], views.K[:, 1, 1] * s[:, 1])
    assert torch.equal(K[:, :2, 2], views.K[:, :2, 2])      # about the principal point
    stretched = replace(views, rgb=rgb, mask=mask, K=K)
    assert _projection_iou(stretched) > as_rendered - 0.03  # K' projects onto the new mask
    assert _projection_iou(replace(views, rgb=rgb, mask=mask)) < as_rendered - 0.1
    # taller: the mask's rows grow, its columns shrink
    rows = lambda m: int((m >= 0.5).any(dim=1).sum())
    cols = lambda m: int((m >= 0.5).any(dim=0).sum())
    assert rows(mask[0]) > rows(views.mask[0]) and cols(mask[0]) < cols(views.mask[0])


def test_stretch_draw_is_seeded_and_keeps_the_area():
    from s3d_model.data import stretch_draw
    a = stretch_draw(500, 0.69, np.random.default_rng(1))
    assert torch.equal(a, stretch_draw(500, 0.69, np.random.default_rng(1)))
    assert torch.allclose(a.prod(dim=1), torch.ones(500))
    aspect = (a[:, 1] / a[:, 0]).log()
    assert aspect.abs().max() <= 0.69 + 1e-5 and aspect.min() < -0.6 and aspect.max() > 0.6
    b = stretch_draw(500, 0.69, np.random.default_rng(1), keep="longest")
    assert torch.allclose((b[:, 1] / b[:, 0]).log(), aspect, atol=1e-5)  # the same aspects
    assert torch.equal(b.max(dim=1).values, torch.ones(500)) and b.min() >= 0.5
