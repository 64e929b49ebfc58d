import torch

from s3d_model.fitting import MIN_AREA, FreePart, fit_to_mask, misfit, stretch
from s3d_model.projection import (camera_translation, intrinsics, project_silhouette,
                                  rotation_from_angles)


def _square(side, size=32):
    """(1, size, size) mask of a centred square ``side`` px wide."""
    m = torch.zeros(1, size, size)
    lo = (size - side) // 2
    m[:, lo:lo + side, lo:lo + side] = 1.0
    return m


def test_the_per_area_misfit_weighs_a_thin_object_as_a_bulky_one():
    # Each silhouette misses the same share (a quarter) of its own mask.
    thin, bulky = _square(4), _square(16)
    thin_sil, bulky_sil = thin.clone(), bulky.clone()
    thin_sil[:, 14:16, 14:16] = 0.0       # 4 of 16 px
    bulky_sil[:, 8:16, 8:16] = 0.0        # 64 of 256 px
    plain = [float(misfit(s, m)) for s, m in ((thin_sil, thin), (bulky_sil, bulky))]
    per_area = [float(misfit(s, m, per_area=True)) for s, m in ((thin_sil, thin),
                                                                 (bulky_sil, bulky))]
    assert abs(plain[1] / plain[0] - 16.0) < 1e-4
    assert abs(per_area[0] - 0.25) < 1e-5 and abs(per_area[1] - 0.25) < 1e-5


def test_the_per_area_misfit_stays_finite_on_an_empty_mask():
    empty = torch.zeros(2, 8, 8)
    sil = torch.full((2, 8, 8), 0.5)
    out = misfit(sil, empty, per_area=True)
    assert torch.allclose(out, torch.full((2,), 0.25 / MIN_AREA))


def test_the_stretch_is_exact_at_one_and_halves_an_extent_at_one_half():
    V = torch.zeros(1, 32, 32, 32)
    V[0, 8:24, 8:24, 8:24] = 1.0
    assert torch.equal(stretch(V, torch.zeros(1, 3)), V)
    half = stretch(V, torch.log(torch.tensor([[1.0, 0.5, 1.0]]))) > 0.5
    ys = half[0].any(2).any(0).nonzero().flatten()
    xs = half[0].any(2).any(1).nonzero().flatten()
    assert (int(ys.min()), int(ys.max())) == (12, 19)   # 16 cells -> 8, about the centre
    assert (int(xs.min()), int(xs.max())) == (8, 23)    # x untouched


def test_the_fit_stretches_a_shape_the_basis_cannot_bend_to_the_mask():
    # The "category" is one box and its basis cannot move it (one zero mode): only
    # the stretch can follow a taller, thinner object's silhouette.
    n, size = 32, 32
    box = torch.zeros(1, n, n, n)
    box[0, 10:22, 10:22, 10:22] = 1.0
    true_log_s = torch.log(torch.tensor([[0.7, 1.5, 0.7]]))
    K = intrinsics(64, 40.0)[None]
    pose = {"azimuth": torch.tensor([30.0]), "elevation": torch.tensor([20.0])}
    pose["R"] = rotation_from_angles(pose["azimuth"], pose["elevation"])
    mask = project_silhouette(stretch(box, true_log_s), K, pose["R"],
                              camera_translation(1, 2.0), 64, 64)
    args = (lambda dv: box + dv, torch.zeros(1, n ** 3), torch.zeros(1, 1), pose, mask, K, 2.0,
            size, 64, 150, 0.0, 0.05)
    held, log_s0 = fit_to_mask(*args, per_area=True)[2:4]
    fitted, log_s = fit_to_mask(*args, per_area=True, scale_lr=0.05)[2:4]
    assert torch.equal(log_s0, torch.zeros(1, 3))
    assert float(fitted) < 0.25 * float(held)
    s = torch.exp(log_s)[0]
    assert float(s[1]) > 1.3 and float(s[0]) < 0.85 and float(s[2]) < 0.85
    # In width and height: x and z share one scale, and it still follows.
    tied, log_w = fit_to_mask(*args, per_area=True, scale_lr=0.05, scale_axes="width")[2:4]
    assert float(log_w[0, 0]) == float(log_w[0, 2]) and float(tied) < 0.25 * float(held)
    assert float(torch.exp(log_w)[0, 1]) > 1.3


def test_auto_stretch_axes_follow_the_categorys_width_coupling():
    from s3d_model.fitting import WIDTH_COUPLING_MIN, scale_axes
    assert scale_axes("auto", WIDTH_COUPLING_MIN) == "width"
    assert scale_axes("auto", WIDTH_COUPLING_MIN - 0.01) == "xyz"
    assert scale_axes("auto", None) == "xyz"          # not measured: nothing tied
    assert scale_axes("xyz", 0.9) == "xyz" and scale_axes("width", -0.5) == "width"


def test_auto_frees_x_and_z_where_the_side_shows_other_parts_than_the_front():
    from s3d_model.fitting import FRONT_SIDE_MIN, WIDTH_COUPLING_MIN, scale_axes
    coupled = WIDTH_COUPLING_MIN + 0.2
    assert scale_axes("auto", coupled, FRONT_SIDE_MIN) == "width"         # a mug: round
    assert scale_axes("auto", coupled, FRONT_SIDE_MIN - 0.01) == "xyz"    # a chair: seat, back
    assert scale_axes("auto", coupled, None) == "width"   # a record before it: the coupling alone
    assert scale_axes("auto", WIDTH_COUPLING_MIN - 0.01, 0.9) == "xyz"
    assert scale_axes("width", coupled, 0.1) == "width"


def test_the_stretch_prior_is_weak_where_the_categorys_depth_follows_its_width():
    from s3d_model.fitting import WIDTH_COUPLING_MIN, scale_prior
    weak, strong = 0.1, 1.0
    assert scale_prior("auto", 0.87, strong, weak) == weak      # a mug: tied
    assert scale_prior("auto", 0.78, strong, weak) == weak      # a chair: free, weak
    assert scale_prior("auto", -0.38, strong, weak) == strong   # an airplane
    assert scale_prior("auto", None, strong, weak) == strong
    assert scale_prior("xyz", 0.78, strong, weak) == strong     # as set: the xyz prior
    assert scale_prior("width", WIDTH_COUPLING_MIN - 0.5, strong, weak) == weak


def _box_fit(box, target, azimuth, elevation):
    """fit_to_mask's positional arguments for fitting ``box`` (1, n, n, n),
    which its one zero mode cannot change, to the 64-px mask of ``target``
    seen from (azimuth, elevation) degrees: 150 steps at 32 px, no prior."""
    n = box.shape[-1]
    K = intrinsics(64, 40.0)[None]
    pose = {"azimuth": torch.tensor([azimuth]), "elevation": torch.tensor([elevation])}
    pose["R"] = rotation_from_angles(pose["azimuth"], pose["elevation"])
    mask = project_silhouette(target, K, pose["R"], camera_translation(1, 2.0), 64, 64)
    return (lambda dv: (box + dv).clamp(0, 1), torch.zeros(1, n ** 3), torch.zeros(1, 1), pose,
            mask, K, 2.0, 32, 64, 150, 0.0, 0.05)


def test_the_fits_free_residual_adds_a_part_the_basis_does_not_span():
    # The basis cannot move the box (one zero mode); the mask has a block on
    # top of it, which only the free residual can add.
    from s3d_model.fitting import coarse_residual
    n = 32
    box = torch.zeros(1, n, n, n)
    box[0, 10:22, 8:18, 10:22] = 1.0
    target = box.clone()
    target[0, 12:20, 18:26, 12:20] = 1.0
    args = _box_fit(box, target, 30.0, 20.0)
    plain = fit_to_mask(*args, per_area=True)
    assert plain.residual is None and plain.warp is None and plain.winner is None
    plain = plain.loss
    fit = fit_to_mask(*args, per_area=True, residual=FreePart(8, 0.05, 0.1))
    free, r = fit.loss, fit.residual
    assert r.shape == (1, 8, 8, 8)
    assert float(free) < 0.3 * float(plain)
    # the residual grows where the block is (spread along the rays that see
    # it: one view), not below the box
    up = coarse_residual(r, n)[0]
    assert float(up[12:20, 18:26, 12:20].mean()) > 0.15
    assert float(up[:, :6].abs().mean()) < 0.05
    # and a strong prior holds it at zero
    f0 = fit_to_mask(*args, per_area=True, residual=FreePart(8, 0.05, 1e5))
    held, r0 = f0.loss, f0.residual
    assert float(r0.abs().max()) < 1e-3 and float(held) > 0.9 * float(plain)


def _leaning_box(n=32, lean=6):
    """A box whose upper half is moved ``lean`` cells along z: a part the
    box's basis cannot make.  (box, target) (1, n, n, n)."""
    box = torch.zeros(1, n, n, n)
    box[0, 10:22, 8:24, 10:22] = 1.0
    target = torch.zeros_like(box)
    target[0, 10:22, 8:16, 10:22] = 1.0
    target[0, 10:22, 16:24, 10 + lean:22 + lean] = 1.0
    return box, target


def test_a_zero_warp_is_no_warp_and_the_projection_reads_the_warped_grid():
    from s3d_model.fitting import warp
    box, _ = _leaning_box()
    K = intrinsics(64, 40.0)[None]
    R = rotation_from_angles(torch.tensor([60.0]), torch.tensor([20.0]))
    t = camera_translation(1, 2.0)
    zero = torch.zeros(1, 3, 3, 3, 3)
    assert torch.allclose(warp(box, zero), box, atol=1e-5)
    plain = project_silhouette(box, K, R, t, 64, 64)
    assert torch.allclose(project_silhouette(box, K, R, t, 64, 64, warp=zero), plain, atol=1e-5)
    # the top of the lattice moved 0.15 along z: the projection of the warp
    # equals the projection of the warped grid, and both differ from the box's
    w = zero.clone()
    w[:, 2, :, 2] = 0.15
    warped = project_silhouette(box, K, R, t, 64, 64, warp=w)
    assert float((warped - plain).abs().mean()) > 0.01
    resampled = project_silhouette(warp(box, w), K, R, t, 64, 64)
    assert float((warped - resampled).abs().mean()) < 0.01
    # with a stretch: the warp of the stretched grid
    s = torch.tensor([[1.2, 0.8, 1.0]])
    both = project_silhouette(box, K, R, t, 64, 64, scale=s, warp=w)
    assert float((both - project_silhouette(warp(stretch(box, torch.log(s)), w), K, R, t, 64, 64)
                  ).abs().mean()) < 0.01


def test_the_fits_warp_moves_a_part_the_basis_does_not_and_a_strong_prior_holds_it():
    box, target = _leaning_box()
    args = _box_fit(box, target, 80.0, 15.0)
    plain = fit_to_mask(*args, per_area=True).loss
    fit = fit_to_mask(*args, per_area=True, warp=FreePart(3, 0.01, 0.1))
    assert fit.warp.shape == (1, 3, 3, 3, 3)
    assert float(fit.loss) < 0.3 * float(plain)
    # the top layer of the lattice moved along +z, the bottom stayed
    dz = fit.warp[0, 2]
    assert float(dz[:, 2].mean()) > 0.05 and float(dz[:, 0].mean()) < float(dz[:, 2].mean()) / 2
    held = fit_to_mask(*args, per_area=True, warp=FreePart(3, 0.01, 1e5))
    assert float(held.warp.abs().max()) < 1e-3 and float(held.loss) > 0.9 * float(plain)


def test_mirrored_parts_are_symmetric_and_a_symmetric_part_is_kept():
    from s3d_model.fitting import mirrored
    g = torch.Generator().manual_seed(0)
    r = torch.randn(2, 4, 4, 4, generator=g)
    w = torch.randn(2, 3, 3, 3, 3, generator=g)
    assert mirrored(r, None) is r
    for axis in (0, 2):
        rs = mirrored(r, axis)
        assert torch.equal(rs, rs.flip(1 + axis)) and torch.equal(mirrored(rs, axis), rs)
        ws = mirrored(w, axis, vector=True)
        flipped = ws.flip(2 + axis)
        # a displacement along the plane's normal changes sign in the mirror, the others not
        assert torch.allclose(flipped[:, axis], -ws[:, axis])
        others = [a for a in range(3) if a != axis]
        assert torch.allclose(flipped[:, others], ws[:, others])
        assert torch.allclose(mirrored(ws, axis, vector=True), ws)


def test_a_mirrored_warp_leans_along_the_plane_but_not_across_it():
    from s3d_model.fitting import mirrored, warp
    box, along = _leaning_box()                     # the top leans along z: in the plane x = 0
    across = along.permute(0, 3, 2, 1).contiguous()  # the same lean along x: across it
    assert torch.equal(box.permute(0, 3, 2, 1), box)
    for target, leans in ((along, True), (across, False)):
        args = _box_fit(box, target, 80.0 if leans else -10.0, 15.0)
        plain = fit_to_mask(*args, per_area=True).loss
        free = fit_to_mask(*args, per_area=True, warp=FreePart(3, 0.01, 0.1))
        sym = fit_to_mask(*args, per_area=True, warp=FreePart(3, 0.01, 0.1, mirror=0))
        assert float(free.loss) < 0.3 * float(plain)
        assert torch.allclose(mirrored(sym.warp, 0, vector=True), sym.warp, atol=1e-7)
        V = warp(box, sym.warp)
        assert torch.allclose(V, V.flip(1), atol=1e-5)  # the fitted shape stays symmetric
        if leans:
            assert float(sym.loss) < 0.3 * float(plain)
        else:
            assert float(sym.loss) > 2 * float(free.loss)


def test_the_fits_misfit_is_its_objective_without_the_priors():
    box = torch.zeros(1, 32, 32, 32)
    box[0, 10:22, 8:18, 10:22] = 1.0
    target = box.clone()
    target[0, 12:20, 18:26, 12:20] = 1.0
    args = list(_box_fit(box, target, 30.0, 20.0))
    args[9] = 20
    free = fit_to_mask(*args, per_area=True, residual=FreePart(8, 0.05, 0.1))
    assert float(free.misfit) > 0.0
    prior = 0.1 * float((free.residual ** 2).mean())
    assert abs(float(free.loss) - float(free.misfit) - prior) < 1e-6
    held = fit_to_mask(*args, per_area=True)
    assert float(held.loss) == float(held.misfit)


def test_the_starts_are_ranked_by_the_objective_or_by_the_misfit_alone(monkeypatch):
    # Start s ends with misfit m[s] and objective m[s] + p[s]: the objective
    # ranks start 2 first, the misfit alone start 0, in the screening too.
    import pytest

    from s3d_model import fitting
    m, p = torch.tensor([0.1, 0.3, 0.2, 0.4]), torch.tensor([0.5, 0.05, 0.0, 0.0])
    seen = []

    def fake(compose, basis, c, pose, *a, **k):
        s = pose["azimuth"].long()
        seen.append(s.tolist())
        return fitting.Fit(c, pose, m[s] + p[s], torch.zeros(len(s), 3), misfit=m[s])
    monkeypatch.setattr(fitting, "fit_to_mask", fake)
    az = torch.arange(4.0)[None]
    starts = {"azimuth": az, "elevation": torch.zeros(1, 4), "R": torch.eye(3).expand(1, 4, 3, 3)}
    args = (None, None, torch.zeros(1, 1), starts, None, None, 2.0, 32, 32, 10, 0.0, 0.05)
    for rank, kept, won in (("objective", [1, 2], 2), ("misfit", [0, 2], 0)):
        seen.clear()
        fit = fitting.fit_from_starts(*args, screen_steps=2, keep=2, rank=rank)
        assert seen == [[0, 1, 2, 3], kept] and fit.winner.tolist() == [won]
        assert fit.misfit.tolist() == pytest.approx([float(m[won])])
    with pytest.raises(ValueError, match="misfit"):
        fitting.fit_from_starts(*args, rank="prior")
