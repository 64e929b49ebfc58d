"""The network: sizes, outputs, the mean shape + residual."""

import math

import numpy as np
import pytest
import torch

from s3d_data import cameras
from s3d_model.config import ConfigError, ModelConfig, TrainConfig, preset
from s3d_model import network
from s3d_model.network import CHOICES, decoder_resolution


def build_model(cfg, meanshape, elevation_range=(0.0, 40.0), image_size=64):
    """The network of ``cfg``; with ``[model] basis_size`` > 0 a seeded random
    basis stands in for the train split's modes."""
    cfg_model = getattr(cfg, "model", cfg)
    k, n = cfg_model.basis_size, meanshape.shape[0]
    basis = (np.random.default_rng(0).normal(0.0, 0.1, (k, n, n, n)).astype(np.float32)
             if k else None)
    return network.build_model(cfg, meanshape, elevation_range, image_size, basis=basis)


def _meanshape(n=32):
    g = (np.arange(n) + 0.5) / n - 0.5
    x, y, z = np.meshgrid(g, g, g, indexing="ij")
    return (np.clip(0.45 - np.sqrt(x ** 2 + z ** 2), 0, 1) * (np.abs(y) < 0.4) * 2).clip(0, 1).astype(np.float32)


def _images(b=3, seed=0):
    return torch.randint(0, 256, (b, 64, 64, 3), dtype=torch.uint8,
                         generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("name", ["smoke", "cpu", "paper"])
def test_output_shapes_and_ranges(name):
    torch.manual_seed(0)
    model = build_model(preset(name), _meanshape(), elevation_range=(5.0, 35.0))
    out = model(_images())
    assert out["voxels"].shape == (3, 32, 32, 32)
    assert out["residual"].shape == (3, 32, 32, 32)
    assert out["R"].shape == (3, 3, 3)
    assert ((out["azimuth"] >= 0) & (out["azimuth"] < 360)).all()
    assert ((out["elevation"] >= 5.0) & (out["elevation"] <= 35.0)).all()
    # R is the camera of (azimuth, elevation), as s3d_data builds it
    ref = cameras.rotation_from_angles(out["azimuth"].detach().double().numpy(),
                                       out["elevation"].detach().double().numpy())
    np.testing.assert_allclose(out["R"].detach().numpy(), ref, atol=1e-5)


def test_fresh_model_predicts_the_mean_shape():
    ms = _meanshape()
    model = build_model(preset("cpu"), ms)
    out = model(_images())
    torch.testing.assert_close(out["voxels"], torch.from_numpy(ms).expand(3, -1, -1, -1))
    logit = build_model(ModelConfig(width=0.25, residual="logit"), ms)(_images())["voxels"]
    assert (logit > 0).all() and (logit < 1).all()
    torch.testing.assert_close(logit, torch.from_numpy(ms).clamp(0.01, 0.99).expand(3, -1, -1, -1))


def test_residual_bound_and_gradients_reach_every_part():
    model = build_model(ModelConfig(width=0.125, residual_bound=0.3, pose_hypotheses=4), _meanshape())
    with torch.no_grad():
        model.decoder.up[-1].bias.fill_(5.0)
    assert model(_images())["residual"].abs().max() <= 0.3 + 1e-6
    with torch.no_grad():
        model.decoder.up[-1].bias.fill_(0.05)
    out = model(_images())
    (out["voxels"].mean() + out["R"].sum()).backward()
    for name, params in model.param_groups().items():
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in params), name


def test_hypotheses_start_spread_around_the_circle():
    model = build_model(ModelConfig(width=0.125, pose_hypotheses=8), _meanshape())
    pose = model.pose(model.encode(_images()))
    assert pose["azimuth"].shape == (3, 8) and pose["logits"].shape == (3, 8)
    gaps = torch.diff(torch.sort(pose["azimuth"][0]).values)
    assert gaps.min() > 20  # 45 deg apart at the start, up to the small weights


def test_azimuth_has_no_seam():
    """(cos, sin) -> azimuth: 359.9 and 0.1 deg are neighbours in the output space."""
    model = build_model(ModelConfig(width=0.125), _meanshape())
    code = model.encode(_images(1))
    with torch.no_grad():
        model.pose_head.out.weight.zero_()
        for deg in (0.1, 359.9, 180.0):
            model.pose_head.out.bias.copy_(torch.tensor([math.cos(math.radians(deg)),
                                                         math.sin(math.radians(deg)), 0.0]))
            az = model.pose(code)["azimuth"].item()
            assert az == pytest.approx(deg, abs=1e-3)


def test_mismatched_mean_shape_is_refused():
    assert decoder_resolution(ModelConfig()) == 32
    with pytest.raises(ValueError, match="16, 16, 16"):
        build_model(ModelConfig(), np.zeros((16, 16, 16), np.float32))
    assert build_model(ModelConfig(width=0.0625, decoder_fc=1024, decoder_channels=(8,)),
                       np.zeros((16, 16, 16), np.float32))(_images(1))["voxels"].shape == (1, 16, 16, 16)


def test_width_scales_the_parameter_count():
    n = [sum(p.numel() for p in build_model(preset(k), _meanshape()).parameters())
         for k in ("smoke", "cpu", "paper")]
    assert n[0] < n[1] < n[2]


def _asymmetric_shape(n=32):
    """A box with a bar sticking out along +x: the silhouette tells az."""
    v = np.zeros((n, n, n), np.float32)
    v[10:22, 6:26, 10:22] = 1.0
    v[22:30, 12:18, 14:18] = 1.0
    return v


def test_the_test_time_choice_picks_the_hypothesis_that_matches_the_mask():
    from s3d_model.projection import extrinsics, intrinsics, project_silhouette

    cfg = ModelConfig(width=0.125, pose_hypotheses=6, pose_select="silhouette")
    model = build_model(cfg, _asymmetric_shape())
    true_az = torch.tensor([30.0, 200.0, 300.0])
    el = torch.full((3,), 20.0)
    R, t = extrinsics(true_az, el, 2.0)
    K = intrinsics(64, 52.0).expand(3, 3, 3).clone()
    V = torch.from_numpy(_asymmetric_shape()).expand(3, -1, -1, -1)
    mask = project_silhouette(V, K, R, t, 64, 64)
    # hypotheses: 6 azimuths per image, the true one at a different slot each time
    hyp = torch.tensor([[90.0, 30.0, 150.0, 210.0, 270.0, 330.0],
                        [0.0, 60.0, 120.0, 180.0, 200.0, 300.0 - 60.0],
                        [300.0, 0.0, 60.0, 120.0, 180.0, 240.0]])
    from s3d_model.projection import rotation_from_angles
    rad = torch.deg2rad(hyp)
    pose = {"cos": torch.cos(rad), "sin": torch.sin(rad), "azimuth": hyp,
            "elevation": torch.full((3, 6), 20.0),
            "R": rotation_from_angles(hyp, torch.full((3, 6), 20.0)), "logits": torch.zeros(3, 6)}
    errors = network.silhouette_errors(V, K, pose["R"], 2.0, mask, 32, 32)
    assert errors.shape == (3, 6) and errors.argmin(1).tolist() == [1, 4, 0]
    # the one inference path, with these hypotheses: the mean shape is the same shape
    # here, so its re-projection agrees; the selector's logits choose slot 0
    model.pose = lambda code: pose
    out = model.infer(_images(3), mask, K, 2.0, 32, 32, choices=CHOICES)
    assert out.chosen == "silhouette" and torch.equal(out.pose()["azimuth"], true_az)
    assert torch.equal(out.pose("silhouette_meanshape")["azimuth"], true_az)
    assert out.pose("selector")["azimuth"].tolist() == [90.0, 0.0, 300.0]
    assert out.voxels.shape == (3, 32, 32, 32) and out.hypotheses is pose
    # without the mask (or with pose_select = "selector") the logits choose
    plain = model.infer(_images(3))
    assert plain.chosen == "selector" and set(plain.choices) == {"selector"}
    assert model(_images(3))["azimuth"].tolist() == [90.0, 0.0, 300.0]
    with pytest.raises(ValueError, match="size and depth_samples"):
        model.infer(_images(3), mask, K, 2.0)


def test_without_the_mean_shape_the_decoder_predicts_the_whole_grid():
    ms = _meanshape()
    model = build_model(ModelConfig(width=0.125, shape_prior="none", pose_hypotheses=2), ms)
    out = model(_images())
    # Untouched by the mean shape: 0.5 everywhere at the start, sigmoid(dV) after.
    torch.testing.assert_close(out["voxels"], torch.full((3, 32, 32, 32), 0.5))
    torch.testing.assert_close(model.compose(out["residual"] + 2.0),
                               torch.sigmoid(out["residual"] + 2.0))
    out["voxels"].sum().backward()
    assert model.decoder.up[-1].weight.grad.abs().sum() > 0


# --------------------------------------------------------------------------- shape levers

def _basis(k=3, n=32, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.standard_normal((k, n, n, n)) * 0.05).astype(np.float32)


def test_the_basis_part_is_the_coefficients_times_the_modes():
    cfg = ModelConfig(width=0.125, basis_size=3, free_residual=False)
    B = _basis()
    model = network.build_model(cfg, _meanshape(), (0.0, 40.0), 64, basis=B)
    code = model.encode(_images(2))
    c = torch.tensor([[1.0, 0.0, -2.0], [0.0, 0.5, 0.0]])
    dv = model.residual(code, c)
    want = np.einsum("bk,kxyz->bxyz", c.numpy(), B)
    np.testing.assert_allclose(dv.detach().numpy(), want, atol=1e-6)
    # a fresh head predicts c = 0: exactly the mean shape
    assert torch.equal(model.compose(model.residual(code)), torch.from_numpy(_meanshape()).expand(2, -1, -1, -1))
    with pytest.raises(ValueError, match="basis"):
        network.build_model(cfg, _meanshape(), (0.0, 40.0), 64, basis=_basis(2))


@pytest.mark.parametrize("plane,axis", [("x", 1), ("z", 3)])
def test_mirror_makes_every_shape_symmetric_about_the_plane(plane, axis):
    cfg = ModelConfig(width=0.125, decoder_init="default", mirror=True)
    torch.manual_seed(0)
    model = network.build_model(cfg, _meanshape(), (0.0, 40.0), 64, mirror_plane=plane)
    V = model(_images(2))["voxels"]
    assert not torch.equal(V, model.meanshape.expand(2, -1, -1, -1))
    torch.testing.assert_close(V, V.flip(axis))
    with pytest.raises(ValueError, match="mirror plane"):
        network.build_model(cfg, _meanshape(), (0.0, 40.0), 64, mirror_plane=None)


@pytest.mark.parametrize("up", [2, 4, 8])
def test_a_coarse_residual_is_upsampled_and_smooth(up):
    cfg = ModelConfig(width=0.125, decoder_init="default", residual="logit", residual_upsample=up)
    torch.manual_seed(0)
    model = network.build_model(cfg, _meanshape(), (0.0, 40.0), 64)
    code = model.encode(_images(1))
    dv = model.residual(code)
    assert dv.shape == (1, 32, 32, 32)
    # the trilinear upsampling of a (32 / up)^3 grid, made by fewer up-convolutions
    dec = model.decoder
    coarse = dec.up(dec.fc(code).reshape(-1, dec.c0, 4, 4, 4))
    assert coarse.shape[-1] == 32 // up
    torch.testing.assert_close(dv, torch.nn.functional.interpolate(
        coarse, size=(32, 32, 32), mode="trilinear", align_corners=False)[:, 0])
    assert len(dec.up) < len(network.ShapeDecoder(ModelConfig(width=0.125), 8).up)


def test_the_student_head_is_a_choice():
    cfg = ModelConfig(width=0.125, pose_hypotheses=4, pose_student=True, pose_select="student")
    model = build_model(cfg, _meanshape())
    out = model.infer(_images(2))
    assert out.chosen == "student" and out.student is not None
    assert out.pose()["R"].shape == (2, 3, 3)
    torch.testing.assert_close(out.pose()["R"], out.student["R"])
    assert "student" not in network.S3DNet.select(out.hypotheses, out.choices["selector"])


def test_the_paper_residual_adds_without_bounds():
    cfg = ModelConfig(width=0.125, residual="add")
    model = build_model(cfg, _meanshape())
    dv = torch.full((1, 32, 32, 32), 0.7)
    V = model.compose(dv)
    torch.testing.assert_close(V, torch.from_numpy(_meanshape())[None] + 0.7)


# --------------------------------------------------------------------------- the test-time fit

def _cylinder(radius, half_height, n=32):
    g = (np.arange(n) + 0.5) / n - 0.5
    x, y, z = np.meshgrid(g, g, g, indexing="ij")
    return ((np.sqrt(x ** 2 + z ** 2) < radius) & (np.abs(y) < half_height)).astype(np.float32)


def _posed(model, az, el):
    """Make ``model``'s only pose hypothesis (az, el) for every image."""
    from s3d_model.projection import rotation_from_angles
    az, el = torch.as_tensor(az).float()[:, None], torch.as_tensor(el).float()[:, None]
    rad = torch.deg2rad(az)
    pose = {"cos": torch.cos(rad), "sin": torch.sin(rad), "azimuth": az, "elevation": el,
            "R": rotation_from_angles(az, el), "logits": None}
    model.pose = lambda code: {k: (v if v is None else v[:len(code)]) for k, v in pose.items()}


def _mask_of(shape, az, el, n_images=2):
    from s3d_model.projection import extrinsics, intrinsics, project_silhouette
    R, t = extrinsics(torch.full((n_images,), az), torch.full((n_images,), el), 2.0)
    K = intrinsics(64, 52.0).expand(n_images, 3, 3).clone()
    V = torch.from_numpy(shape).expand(n_images, -1, -1, -1)
    return project_silhouette(V, K, R, t, 64, 64), K


def _fit_case(steps=80, prior=0.0):
    """A model whose two modes widen and heighten a cylinder (the mean shape),
    the mask of the shape c* = (1, 1) seen from (30°, 20°), and the true pose
    given as the network's only hypothesis."""
    ms = _cylinder(0.25, 0.3)
    basis = np.stack([_cylinder(0.35, 0.3) - ms, _cylinder(0.25, 0.42) - ms])
    truth = np.clip(ms + basis.sum(0), 0, 1)
    cfg = ModelConfig(width=0.125, basis_size=2, free_residual=False, fit_steps=steps,
                      fit_prior=prior, fit_lr=0.05)
    model = network.build_model(cfg, ms, (0.0, 40.0), 64, basis=basis)
    _posed(model, [30.0, 30.0], [20.0, 20.0])
    mask, K = _mask_of(truth, 30.0, 20.0)
    return model, mask, K, basis, truth


def test_the_test_time_fit_finds_the_shape_the_mask_shows():
    model, mask, K, basis, truth = _fit_case()
    images = _images(2)
    out = model.infer(images, mask, K, 2.0, 32, 32)
    # the fresh network says the mean shape; the fit moves it to the one masked
    assert torch.equal(out.network_voxels, model.meanshape.expand(2, -1, -1, -1))
    c = np.linalg.lstsq(basis.reshape(2, -1).T, out.residual[0].detach().numpy().ravel(),
                        rcond=None)[0]
    assert (c > 0.75).all()  # above 1 the clamp makes the same shape

    def iou(v):
        a, b = v > 0.5, truth > 0.5
        return (a & b).sum() / (a | b).sum()
    assert iou(out.voxels[0].numpy()) > 0.9 > iou(model.meanshape.numpy()) + 0.2
    # the pose is held (fit_pose_lr = 0): the chosen hypothesis, exactly
    assert torch.equal(out.pose()["R"], out.network_pose["R"])
    # each image is fitted on its own: alone or in a batch, the same shape
    alone = model.infer(images[:1], mask[:1], K[:1], 2.0, 32, 32)
    torch.testing.assert_close(alone.voxels[0], out.voxels[0], atol=1e-5, rtol=0)
    # no fit without a mask, with fit=False (validation) or with 0 steps
    assert model.infer(images).network_voxels is None
    assert model.infer(images, mask, K, 2.0, 32, 32, fit=False).network_voxels is None
    for p in model.parameters():
        assert p.grad is None


def test_the_fits_prior_holds_the_shape_towards_the_mean():
    free = _fit_case(prior=0.0)
    held = _fit_case(prior=1.0)
    c_free, c_held = (np.abs(m.infer(_images(2), mask, K, 2.0, 32, 32).residual.detach()
                             .numpy()).sum() for m, mask, K, *_ in (free, held))
    assert c_held < 0.8 * c_free


# a mug, a mug of a record before the front/side IoU, a chair, an airplane, a masks-only set
@pytest.mark.parametrize("coupling, sides, tied, prior", [
    (0.87, 0.76, True, 0.1), (0.87, None, True, 0.1), (0.78, 0.40, False, 0.1),
    (-0.38, 0.43, False, 1.0), (None, None, False, 1.0)])
def test_auto_ties_the_fits_width_where_the_categorys_depth_follows_it(coupling, sides, tied,
                                                                       prior):
    ms = _cylinder(0.25, 0.3)
    cfg = ModelConfig(width=0.125, basis_size=2, free_residual=False, fit_steps=30,
                      fit_lr=0.05, fit_scale_lr=0.05, fit_scale_axes="auto",
                      fit_scale_prior=1.0, fit_scale_prior_width=0.1)
    basis = np.stack([_cylinder(0.35, 0.3) - ms, _cylinder(0.25, 0.42) - ms])
    model = network.build_model(cfg, ms, (0.0, 40.0), 64, basis=basis, width_coupling=coupling,
                                front_side_iou=sides)
    _posed(model, [30.0, 30.0], [20.0, 20.0])
    assert model.fit_scale_axes == ("width" if tied else "xyz")
    assert model.fit_scale_prior == prior    # weak where the category's depth follows its width
    thin = np.zeros_like(ms)
    thin[12:20, 4:28, 8:24] = 1.0  # narrower in x than in z: a free stretch makes them differ
    mask, K = _mask_of(thin, 30.0, 20.0)
    s = model.infer(_images(2), mask, K, 2.0, 32, 32).fitted_scale
    assert (torch.equal(s[:, 0], s[:, 2]) if tied else
            not torch.allclose(s[:, 0], s[:, 2], atol=1e-3))


def test_the_test_time_fit_refines_the_pose_within_the_elevation_range():
    from s3d_model import metrics as M
    from s3d_model.projection import rotation_from_angles
    shape = _asymmetric_shape()
    cfg = ModelConfig(width=0.125, basis_size=1, free_residual=False, fit_steps=60,
                      fit_lr=1e-6, fit_pose_lr=1.0)
    model = network.build_model(cfg, shape, (0.0, 40.0), 64,
                                basis=np.zeros((1,) + shape.shape, np.float32))
    mask, K = _mask_of(shape, 60.0, 25.0)
    _posed(model, [72.0, 50.0], [18.0, 39.0])    # 12° and 10° off in azimuth
    out = model.infer(_images(2), mask, K, 2.0, 32, 32)
    truth = rotation_from_angles(torch.full((2,), 60.0), torch.full((2,), 25.0))
    before = M.rotation_error_deg(out.network_pose["R"], truth)
    after = M.rotation_error_deg(out.pose()["R"], truth)
    assert (before > 9.0).all() and (after < 3.0).all(), (before, after)
    assert ((out.pose()["elevation"] >= 0.0) & (out.pose()["elevation"] <= 40.0)).all()
    # the chosen hypothesis itself is unchanged: only the chosen pose is refined
    assert torch.equal(out.pose(out.chosen)["R"], out.network_pose["R"])


def _fit_model(shape, hypotheses_az, **fit):
    """A 2-hypothesis model of ``shape`` whose pose head always answers
    ``hypotheses_az`` at 25° elevation (the selector picks the first), with
    the test-time fit of ``fit`` (ModelConfig keys)."""
    from s3d_model.projection import rotation_from_angles
    cfg = ModelConfig(width=0.125, basis_size=1, free_residual=False, pose_hypotheses=2,
                      pose_select="selector", fit_steps=60, fit_lr=1e-6, fit_pose_lr=1.0, **fit)
    model = network.build_model(cfg, shape, (0.0, 40.0), 64,
                                basis=np.zeros((1,) + shape.shape, np.float32))
    az = torch.tensor([hypotheses_az] * 2)
    el = torch.full((2, 2), 25.0)
    rad = torch.deg2rad(az)
    pose = {"cos": torch.cos(rad), "sin": torch.sin(rad), "azimuth": az, "elevation": el,
            "R": rotation_from_angles(az, el), "logits": torch.tensor([[1.0, 0.0]] * 2)}
    model.pose = lambda code, pose=pose: pose
    return model


def test_several_starts_take_a_wrong_choice_back():
    from s3d_model import metrics as M
    from s3d_model.projection import rotation_from_angles
    shape = _asymmetric_shape()
    mask, K = _mask_of(shape, 60.0, 25.0)
    truth = rotation_from_angles(torch.full((2,), 60.0), torch.full((2,), 25.0))
    errors = {}
    for starts in (1, 2):
        # the selector picks the wrong one
        model = _fit_model(shape, [210.0, 68.0], fit_starts=starts)
        out = model.infer(_images(2), mask, K, 2.0, 32, 32)
        assert out.chosen == "selector" and out.network_pose["azimuth"].tolist() == [210.0] * 2
        errors[starts] = M.rotation_error_deg(out.pose()["R"], truth)
    assert (errors[1] > 90.0).all() and (errors[2] < 3.0).all(), errors


def test_azimuth_starts_find_a_pose_no_hypothesis_has():
    from s3d_model import metrics as M
    from s3d_model.projection import rotation_from_angles
    shape = _asymmetric_shape()
    mask, K = _mask_of(shape, 60.0, 25.0)
    truth = rotation_from_angles(torch.full((2,), 60.0), torch.full((2,), 25.0))
    errors = {}
    for extra in (0, 3):
        # both hypotheses half a turn off: only starts from around the circle reach the truth
        model = _fit_model(shape, [240.0, 250.0], fit_starts=2, fit_azimuth_starts=extra)
        out = model.infer(_images(2), mask, K, 2.0, 32, 32)
        fitted, out.fitted_pose = out.fitted_pose, None   # the starts as infer made them, before the fit
        starts = model._fit_starts(out, {}, out.network_voxels, mask, K, 2.0, 32, 32)
        out.fitted_pose = fitted
        assert starts["azimuth"].shape == (2, 2 + extra)
        if extra:   # 240 + 90, + 180, + 270: evenly around the circle, at the chosen elevation
            assert starts["azimuth"][0, 2:].tolist() == pytest.approx([330.0, 60.0, 150.0])
            assert (starts["elevation"][:, 2:] == 25.0).all()
        errors[extra] = M.rotation_error_deg(out.pose()["R"], truth)
    assert (errors[0] > 90.0).all() and (errors[3] < 3.0).all(), errors


def test_elevation_starts_spread_over_the_range_at_the_chosen_azimuth():
    from s3d_model import metrics as M
    from s3d_model.projection import rotation_from_angles
    shape = _asymmetric_shape()
    mask, K = _mask_of(shape, 60.0, 5.0)
    truth = rotation_from_angles(torch.full((2,), 60.0), torch.full((2,), 5.0))
    model = _fit_model(shape, [60.0, 250.0], fit_starts=2, fit_azimuth_starts=1,
                       fit_elevation_starts=4)
    out = model.infer(_images(2), mask, K, 2.0, 32, 32)
    fitted, out.fitted_pose = out.fitted_pose, None   # the starts as infer made them
    starts = model._fit_starts(out, {}, out.network_voxels, mask, K, 2.0, 32, 32)
    out.fitted_pose = fitted
    # the 2 hypotheses, the azimuth start (60 + 180), then 4 elevations over (0, 40) at 60
    assert starts["azimuth"].shape == (2, 7)
    assert starts["azimuth"][:, 2].tolist() == pytest.approx([240.0, 240.0])
    assert (starts["azimuth"][:, 3:] == 60.0).all()
    assert starts["elevation"][0, 3:].tolist() == pytest.approx([5.0, 15.0, 25.0, 35.0])
    want = rotation_from_angles(torch.full((4,), 60.0), torch.tensor([5.0, 15.0, 25.0, 35.0]))
    assert torch.allclose(starts["R"][0, 3:], want.to(starts["R"].dtype), atol=1e-6)
    assert (M.rotation_error_deg(out.pose()["R"], truth) < 3.0).all()


@pytest.mark.parametrize("refine, calls", [
    ({}, [(10, 5, 32, 32), (4, 60, 32, 32)]),
    # screened and fitted at the run's 32 px, then the 2 kept of each image 10 steps at 64
    ({"fit_size": 64, "fit_refine_steps": 10},
     [(10, 5, 32, 32), (4, 60, 32, 32), (4, 10, 64, 32)])])
def test_screened_azimuth_starts_fit_only_the_best_in_full(refine, calls):
    from s3d_model import metrics as M
    from s3d_model import fitting
    from s3d_model.projection import rotation_from_angles
    shape = _asymmetric_shape()
    mask, K = _mask_of(shape, 60.0, 25.0)   # 64-px masks
    truth = rotation_from_angles(torch.full((2,), 60.0), torch.full((2,), 25.0))
    model = _fit_model(shape, [240.0, 250.0], fit_starts=2, fit_azimuth_starts=3,
                       fit_screen_steps=5, **refine)
    seen = []
    real = fitting.fit_to_mask

    def counted(*a, **k):
        seen.append((a[3]["azimuth"].shape[0], a[9], a[7], a[8]))   # fits, steps, size, depth
        return real(*a, **k)
    fitting.fit_to_mask = counted
    try:
        out = model.infer(_images(2), mask, K, 2.0, 32, 32)
    finally:
        fitting.fit_to_mask = real
    # 2 images x 5 starts screened for 5 steps, then the 2 best of each fitted in full
    assert seen == calls
    assert (M.rotation_error_deg(out.pose()["R"], truth) < 3.0).all()


def test_the_fit_projects_at_its_own_size_the_choice_at_the_runs():
    from s3d_model import fitting
    shape = _asymmetric_shape()
    mask, K = _mask_of(shape, 60.0, 25.0)   # 64-px masks
    seen = {}
    real_fit, real_err = fitting.fit_to_mask, network.silhouette_errors

    def fit(*a, **k):
        seen.setdefault("fit", set()).add((a[7], a[8]))   # size, depth_samples
        return real_fit(*a, **k)

    def err(*a, **k):
        seen.setdefault("choice", set()).add((a[5], a[6]))
        return real_err(*a, **k)
    fitting.fit_to_mask, network.silhouette_errors = fit, err
    try:
        for fit_size, depth in ((0, 0), (64, 48), (128, 0)):
            seen.clear()
            model = _fit_model(shape, [60.0, 250.0], fit_size=fit_size, fit_depth_samples=depth)
            model.infer(_images(2), mask, K, 2.0, 32, 32, choices=("silhouette",))
            # a fit size past the mask's is the mask's; 0 is the run's own
            assert seen["fit"] == {({0: 32, 64: 64, 128: 64}[fit_size], depth or 32)}
            assert seen["choice"] == {(32, 32)}
    finally:
        fitting.fit_to_mask, network.silhouette_errors = real_fit, real_err


def test_a_refined_fit_goes_on_from_the_fitted_stretch():
    from s3d_model import fitting
    # its prior still about the network's stretch
    start = torch.tensor([[0.1, -0.2, 0.1]])
    free, moved, log_scales = fitting._log_scales(1, "width", 0.02, start, start,
                                                  torch.tensor([[0.3, 0.0, 0.3]]))
    assert log_scales()[0].tolist() == pytest.approx([0.3, 0.0, 0.3])
    assert moved()[0].tolist() == pytest.approx([0.2, 0.2, 0.2])
    with pytest.raises(ConfigError, match="fit_refine_steps"):
        TrainConfig(model=ModelConfig(fit_refine_steps=10)).check()


def _say_stretch(model, *scales):
    """Make a fresh stretch head answer ``scales`` for every image (through its tanh bound)."""
    b = network.STRETCH_BOUND
    with torch.no_grad():
        model.stretch_head.fc.bias.copy_(b * torch.atanh(torch.log(torch.tensor(scales)) / b))


def test_the_stretch_head_starts_at_one_and_stretches_what_the_network_returns():
    from s3d_model.fitting import stretch
    ms = _cylinder(0.25, 0.3)
    cfg = ModelConfig(width=0.125, basis_size=1, free_residual=False, stretch_head="width")
    model = network.build_model(cfg, ms, (0.0, 40.0), 64, basis=np.zeros((1,) + ms.shape,
                                                                            np.float32))
    # it learns with the pose (stage 1 too), not with the frozen shape
    assert {id(p) for p in model.stretch_head.parameters()} <= {id(p) for p in
                                                                model.param_groups()["pose"]}
    out = model.infer(_images(2))
    assert torch.equal(out.voxels, model.meanshape.expand(2, -1, -1, -1))
    assert torch.equal(out.network_scale, torch.ones(2, 3))
    _say_stretch(model, 0.8, 1.5)   # width (x and z) 0.8, height 1.5
    out = model.infer(_images(2))
    torch.testing.assert_close(out.network_scale, torch.tensor([[0.8, 1.5, 0.8]] * 2))
    log_s = torch.log(out.network_scale)
    torch.testing.assert_close(out.voxels, stretch(model.meanshape.expand(2, -1, -1, -1), log_s))
    with torch.no_grad():   # bounded: never past 3 times
        model.stretch_head.fc.bias.copy_(torch.tensor([-50.0, 50.0]))
    s = model.infer(_images(1)).network_scale
    assert (s[0, 0] >= 1 / 3 - 1e-6) and (s[0, 1] <= 3 + 1e-6)


def test_the_fit_starts_from_the_networks_stretch():
    """A cylinder 1.5 times as tall as the mean shape's: the network's
    stretch says so, and a fit that may not stretch (fit_scale_lr = 0)
    keeps it; one that may, with its prior about the network's, stays near it."""
    ms = _cylinder(0.25, 0.2)
    truth = _cylinder(0.25, 0.3)
    mask, K = _mask_of(truth, 30.0, 20.0)
    for scale_lr in (0.0, 0.02):
        cfg = ModelConfig(width=0.125, basis_size=1, free_residual=False, stretch_head="width",
                          fit_steps=30, fit_lr=1e-6, fit_scale_lr=scale_lr,
                          fit_scale_prior_width=10.0, fit_scale_axes="width")
        model = network.build_model(cfg, ms, (0.0, 40.0), 64,
                                    basis=np.zeros((1,) + ms.shape, np.float32))
        _posed(model, [30.0, 30.0], [20.0, 20.0])
        _say_stretch(model, 1.0, 1.5)
        out = model.infer(_images(2), mask, K, 2.0, 32, 32)
        torch.testing.assert_close(out.network_scale, torch.tensor([[1.0, 1.5, 1.0]] * 2))
        def iou(v):
            a, b = v > 0.5, truth > 0.5
            return (a & b).sum() / (a | b).sum()
        assert iou(out.voxels[0].numpy()) > 0.85 > iou(ms) + 0.15
        if scale_lr == 0:
            torch.testing.assert_close(out.fitted_scale, out.network_scale)
        else:
            torch.testing.assert_close(out.fitted_scale, out.network_scale, atol=0.05, rtol=0)
