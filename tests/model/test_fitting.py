import torch

from s3d_model.fitting import MIN_AREA, misfit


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
