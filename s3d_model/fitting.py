"""The test-time fit of the shape and the pose to the input's silhouette
(``[model] fit_steps``).

The network reads the basis coefficients c of the shape and a pose from the
image; what it learnt across the training instances makes them a good
start but, at this budget, a loose one (docs/TRAINING.md, "The test-time
fit").  The input's mask, which the method has at test time as in training
(it chooses the pose with it), says more about this one object:
:func:`fit_to_mask` moves c -- and, with a pose step size, the azimuth and
elevation -- so that V, projected through the pose, matches the mask: the
training's silhouette L2 for one image, with the training's unit-Gaussian
prior on c -- with ``per_area``, the L2 divided by the mask's area, so
that the prior weighs as much against a thin airplane's few pixels as
against a mug's many.  With a scale step size the fit also stretches V
along each object axis (:func:`stretch`, with its own prior on the log
scales): the basis spans the catalogue's proportions only, and a stretch
lets a taller, thinner or squatter object than any there be followed
further; with a warp (:func:`warp`, a coarse lattice of displacements) the
fit can also move parts (lean a back, lower a seat) that neither the basis
nor a stretch makes.  Every image is fitted on its own (the loss is a sum over images,
so an image's answer does not depend on the batch it came in).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F

from .config import FIT_RANKS
from .projection import (at_silhouette_size, camera_translation, displacement_at,
                         project_silhouette, rotation_from_angles)

MIN_AREA = 1e-3
"""Floor of a mask's area (share of the image) in the per-area data term:
one pixel of the 32-px loss image, so that a (near) empty mask cannot blow
the term up."""


def misfit(sil, target, per_area=False):
    """The fit's data term per image: mean over pixels of (sil - target)^2,
    sil and target (B, H, W) in [0, 1]; with ``per_area`` divided by the
    target's mean (its area as a share of the image, at least
    :data:`MIN_AREA`): the squared error per unit of the object's area.
    Returns (B,)."""
    l2 = ((sil - target) ** 2).mean((-1, -2))
    return l2 / target.mean((-1, -2)).clamp_min(MIN_AREA) if per_area else l2


def stretch(V, log_scale):
    """V (B, N, N, N) in [0, 1], indexed [x, y, z], stretched about the
    cube's centre by s = exp(log_scale) (B, 3) along x, y, z:
    V'(p) = V(p / s), trilinear, zero where p / s leaves the cube (and
    what s > 1 moves past the cube's faces is cut).  log_scale = 0 gives V
    exactly (the samples fall on the cell centres).  Differentiable in both."""
    inv = torch.exp(-log_scale).flip(-1)  # grid_sample's (x, y, z) read V's last axis first
    theta = torch.cat([torch.diag_embed(inv), inv.new_zeros(len(inv), 3, 1)], -1)
    grid = F.affine_grid(theta, (len(V), 1, *V.shape[1:]), align_corners=False)
    return F.grid_sample(V[:, None], grid.to(V.dtype), mode="bilinear", padding_mode="zeros",
                         align_corners=False)[:, 0]


def warp(V, w):
    """V (B, N, N, N) in [0, 1], indexed [x, y, z], warped by the coarse
    displacement lattice w (B, 3, G, G, G) (object units along x, y, z, G
    points a side from corner to corner of the cube,
    :func:`s3d_model.projection.displacement_at`): V'(p) = V(p - D(p)),
    trilinear, zero where p - D(p) leaves the cube.  w = 0 gives V exactly.
    What :func:`s3d_model.projection.project_silhouette` projects with its
    ``warp`` (of V already stretched: ``warp(stretch(V, s), w)``)."""
    n = V.shape[-1]
    eye = torch.eye(3, 4, dtype=V.dtype, device=V.device).expand(len(V), 3, 4)
    grid = F.affine_grid(eye, (len(V), 1, n, n, n), align_corners=False)   # 2 * (z, y, x)
    grid = grid - displacement_at(w, grid)
    return F.grid_sample(V[:, None], grid, mode="bilinear", padding_mode="zeros",
                         align_corners=False)[:, 0]


class FreePart(NamedTuple):
    """A free part of the test-time fit beside the basis and the stretch
    (:func:`coarse_residual`, :func:`warp`): ``[model] fit_residual_*`` or
    ``fit_warp_*``."""

    size: int
    """G, the part's cells (residual) or lattice points (warp) a side."""
    lr: float
    """Adam's step size."""
    prior: float
    """Weight of mean(x^2) on the part x."""
    mirror: int | None = None
    """The voxel axis ([x, y, z]) that the category's mirror plane flips, the
    part made symmetric about that plane (:func:`mirrored`; ``[model]
    fit_free_mirror``), or None: free."""


def mirrored(x, axis, vector=False):
    """x (B, G, G, G), or with ``vector`` (B, 3, G, G, G) displacements along
    x, y, z, indexed [x, y, z] on a grid symmetric about the cube's centre,
    made symmetric about the plane that flips voxel ``axis``: (x + M x) / 2,
    M the reflection (for displacements it also negates their component
    along ``axis``).  axis None: x as it is."""
    if axis is None:
        return x
    lead = 2 if vector else 1
    m = x.flip(lead + axis)
    if vector:
        sign = torch.ones(3, dtype=x.dtype, device=x.device)
        sign[axis] = -1.0
        m = m * sign.view(1, 3, 1, 1, 1)
    return 0.5 * (x + m)


class Fit(NamedTuple):
    """What a fit to the mask returns, every tensor detached."""

    c: torch.Tensor
    """(B, K) float32 basis coefficients."""
    pose: dict
    """``azimuth`` (in [0, 360)), ``elevation`` (B,) degrees, ``cos``,
    ``sin`` (B,) and ``R`` (B, 3, 3) where the pose was fitted; else the
    start pose as given."""
    loss: torch.Tensor
    """(B,) each image's objective at the end (data term + prior terms)."""
    log_scale: torch.Tensor
    """(B, 3) the log scales along x, y, z (the start's, or zeros, where
    the stretch is not fitted)."""
    residual: torch.Tensor | None = None
    """(B, G, G, G) the free residual (:func:`coarse_residual`), or None."""
    warp: torch.Tensor | None = None
    """(B, 3, G, G, G) the displacement lattice (:func:`warp`), or None."""
    winner: torch.Tensor | None = None
    """(B,) long: :func:`fit_from_starts`' index of the start kept, else None."""
    misfit: torch.Tensor | None = None
    """(B,) the data term alone at the end (:func:`misfit`), ``loss``
    without the prior terms."""


WIDTH_COUPLING_MIN = 0.5
"""``[model] fit_scale_axes = "auto"`` ties x and z where the training
category's width coupling (:func:`s3d_data.meanshape.width_coupling` of its
train split, the run record's ``width_coupling``) reaches this: mugs 0.87,
chairs 0.78, airplanes -0.38 on the 600-model catalogue (docs/TRAINING.md)."""


FRONT_SIDE_MIN = 0.6
"""``auto`` ties x and z only where, besides the coupling, how alike the
category looks from the front and the side
(:func:`s3d_data.meanshape.front_side_iou` of its train split, the run
record's ``front_side_iou``) reaches this: mugs 0.76, chairs 0.40,
airplanes 0.43 on the 600-model catalogue.  Where the side shows other
parts than the front (a chair's seat, legs and back), one view shows the
depth apart from the width, and the fit's x and z stay free: a bench wider
than any catalogue chair is then not made as deep as it is wide
(docs/TRAINING.md, "The fit's x and z free for chairs")."""


def scale_axes(setting: str, coupling: float | None, front_side: float | None = None) -> str:
    """The stretch ``"xyz"`` or ``"width"`` of ``setting`` (``[model]
    fit_scale_axes`` or ``stretch_head``) for a run whose category's width
    coupling is ``coupling`` and front/side IoU ``front_side`` (None: not
    measured, e.g. a dataset with masks only, or a run recorded before it
    was): ``"auto"`` is ``"width"`` where the coupling reaches
    :data:`WIDTH_COUPLING_MIN` (depth follows width in that category) and
    the front/side IoU, where given, reaches :data:`FRONT_SIDE_MIN` (one
    view cannot tell depth from width, so the depth it cannot see follows
    the width it does), else ``"xyz"``."""
    if setting != "auto":
        return setting
    tied = _coupled(coupling) and (front_side is None or front_side >= FRONT_SIDE_MIN)
    return "width" if tied else "xyz"


def scale_prior(setting: str, coupling: float | None, prior: float, prior_width: float) -> float:
    """The weight of the fit's stretch prior for ``[model] fit_scale_axes``
    = ``setting`` (``fit_scale_prior`` = ``prior``, ``fit_scale_prior_width``
    = ``prior_width``): ``prior_width`` where x and z are tied (``width``),
    and with ``auto`` wherever the category's depth follows its width, tied
    (a mug) or freed by :func:`scale_axes` (a chair: the strong ``xyz`` prior
    would hold a bench at the catalogue's depth and width, docs/TRAINING.md);
    else ``prior`` (an airplane, or ``xyz`` as set)."""
    return prior_width if setting == "width" or (setting == "auto" and _coupled(coupling)) else prior


def _coupled(coupling: float | None) -> bool:
    """Whether a category's depth follows its width (a measured width
    coupling of at least :data:`WIDTH_COUPLING_MIN`)."""
    return coupling is not None and coupling >= WIDTH_COUPLING_MIN


def fit_to_mask(compose, basis, coefficients, pose, mask, K, distance, size, depth_samples,
                steps, prior, lr, pose_lr=0.0, elevation_range=None, base=None,
                per_area=False, scale_lr=0.0, scale_prior=0.0, scale_axes="xyz",
                scale_start=None, scale_init=None, residual=None, residual_init=None,
                warp=None, warp_init=None) -> Fit:
    """Basis coefficients (and a pose) fitted to each image's mask.

    compose: dV (B, N, N, N) -> V (B, N, N, N) in [0, 1] (the network's
    :meth:`~s3d_model.network.S3DNet.compose`); basis: (K, N^3) float, the
    modes; coefficients: (B, K) the start (the network's c); pose: the start
    pose, ``azimuth``, ``elevation`` (B,) degrees and ``R`` (B, 3, 3);
    mask: (B, H, H) in [0, 1], the input's, with its K (B, 3, 3), seen from
    camera ``distance``; size, depth_samples: the projection's (the run's
    silhouette size, which must divide H, and samples per ray); steps,
    prior, lr: Adam steps, weight of mean(c^2) and step size of c; pose_lr:
    step size of the angles, degrees (0: the pose is held, R as given);
    elevation_range: (lo, hi) degrees the elevation is kept in; base:
    (B, N, N, N) a residual held fixed beside the basis part (the
    decoder's), or None; per_area: the data term per unit of the mask's
    area (:func:`misfit`); scale_lr: step size of the log scales of
    :func:`stretch` (0: no stretch), scale_prior: weight of mean(log(s)^2)
    over x, y, z; scale_axes: ``"xyz"`` (three scales apart) or
    ``"width"`` (one for x and z, one for y: the depth the silhouette cannot
    see stretches as its width does); scale_start: (B, 3) log scales the
    stretch starts from and its prior is about (the network's, ``[model]
    stretch_head``; with scale_lr = 0 V is stretched by them as they are),
    or None: zeros; scale_init: (B, 3) log scales to start from instead
    (an earlier fit's, which this one goes on from), or None; residual:
    a :class:`FreePart` (size G, step size, prior weight, mirror axis) of a
    free residual r (B, G, G, G) fitted beside c (:func:`coarse_residual`:
    upsampled and added to dV, with ``prior`` * mean(r^2)), or None; warp:
    the same of a displacement
    lattice w (B, 3, G, G, G) (:func:`warp`: V, stretched, warped by it,
    with ``prior`` * mean(w^2)), or None; residual_init, warp_init: r and w
    to start from (an earlier fit's), or None: zeros.

    Returns a :class:`Fit` (``winner`` None).  Runs with gradients even
    inside ``torch.no_grad()``; only c, the angles, the log scales and the
    free parts are optimised, never a weight of the network.
    """
    n = round(basis.shape[1] ** (1 / 3))
    with torch.enable_grad():
        target, K_s = at_silhouette_size(mask.float(), K.float(), size)
        t = camera_translation(len(target), distance, target.device)
        basis = basis.detach().float()
        c = coefficients.detach().float().clone().requires_grad_(True)
        az = pose["azimuth"].detach().float().clone().requires_grad_(pose_lr > 0)
        el = pose["elevation"].detach().float().clone().requires_grad_(pose_lr > 0)
        free, moved, log_scales = _log_scales(len(c), scale_axes, scale_lr, scale_start, c,
                                              scale_init)
        stretched = scale_lr > 0 or scale_start is not None
        r, w, used = _free_parts(len(c), residual, residual_init, warp, warp_init, c)
        opt = torch.optim.Adam([{"params": ps, "lr": rate} for ps, rate in (
            ([c], lr), ([r], residual and residual.lr), ([w], warp and warp.lr),
            ([az, el], pose_lr), ([free], scale_lr)) if ps[0] is not None and rate])

        def objective():
            dv = (c @ basis).reshape(-1, n, n, n)
            r_used, w_used = used()
            if r is not None:
                dv = dv + coarse_residual(r_used, n)
            V = compose(dv if base is None else base.detach() + dv)
            log_s = log_scales()
            R = rotation_from_angles(az, el) if pose_lr > 0 else pose["R"].detach().float()
            # the stretch and the warp read at the rays' samples: no grid resampled per step
            sil = project_silhouette(V, K_s, R, t, size, depth_samples,
                                     scale=torch.exp(log_s) if stretched else None, warp=w_used)
            data = misfit(sil, target, per_area)
            return data, (data + prior * (c ** 2).mean(-1) + scale_prior * (moved() ** 2).mean(-1)
                          + _free_prior(r_used, residual) + _free_prior(w_used, warp))

        _descend(lambda: objective()[1], opt, steps, el if pose_lr else None, elevation_range)
        with torch.no_grad():
            data, final = objective()
            log_s = log_scales()
            parts = [None if x is None else x.detach() for x in used()]
    if pose_lr > 0:
        az, el = torch.remainder(az.detach(), 360.0), el.detach()
        pose = _pose(az, el, rotation_from_angles(az, el))
    return Fit(c.detach(), pose, final, log_s.detach(), *parts, misfit=data)


def _descend(objective, opt, steps, el, elevation_range):
    """``steps`` Adam steps on objective().sum(), the elevation ``el`` (or
    None: not fitted) kept in ``elevation_range`` (or None)."""
    for _ in range(steps):
        loss = objective().sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if el is not None and elevation_range is not None:
            with torch.no_grad():
                el.clamp_(float(elevation_range[0]), float(elevation_range[1]))


def coarse_residual(r, n):
    """The fit's free residual r (B, G, G, G) as a dV (B, n, n, n):
    trilinear upsampling (align_corners False: each coarse cell covers n / G
    cells).  Differentiable."""
    return F.interpolate(r[:, None], size=(n, n, n), mode="trilinear", align_corners=False)[:, 0]


def _free_part(B, spec, lead, init, like):
    """A free part of the fit (B, *lead, G, G, G) for spec (a
    :class:`FreePart`), zeros or ``init`` (made symmetric where spec is);
    None where spec is None or G is 0."""
    if spec is None or spec.size <= 0:
        return None
    g = int(spec.size)
    x = like.new_zeros(B, *lead, g, g, g) if init is None else init.detach().float().clone()
    return _symmetric(x, spec).detach().requires_grad_(True)


def _free_parts(B, residual, residual_init, warp, warp_init, like):
    """(r, w, used): the fit's free residual and warp (:func:`_free_part`,
    each None where off) and used() -> (r, w) as the objective uses them
    (:func:`_symmetric`)."""
    r = _free_part(B, residual, (), residual_init, like)
    w = _free_part(B, warp, (3,), warp_init, like)

    def used():
        return _symmetric(r, residual), _symmetric(w, warp)
    return r, w, used


def _symmetric(x, spec):
    """The free part x as the fit uses it: :func:`mirrored` where spec says
    so.  A symmetric start then stays symmetric (its gradient is too), so
    the part the prior weighs is the part used."""
    return None if x is None else mirrored(x, spec.mirror, vector=x.dim() == 5)


def _free_prior(x, spec):
    """spec's prior weight * mean(x^2) per image (B,), or 0 without the part."""
    return 0.0 if x is None else spec.prior * (x ** 2).reshape(len(x), -1).mean(-1)


def _log_scales(B, scale_axes, scale_lr, scale_start, like, scale_init=None):
    """The fit's stretch: (its free parameters (B, 3 or 2), moved() -> (B, 3)
    the fit's own part of the log scales, which its prior weighs,
    log_scales() -> (B, 3) the log scales, scale_start plus that part);
    with scale_init (B, 3), the free parameters start where the log scales
    are scale_init."""
    free = like.new_zeros(B, 3 if scale_axes == "xyz" else 2)
    start = None if scale_start is None else scale_start.detach().float()
    if scale_init is not None:
        part = scale_init.detach().float() - (0.0 if start is None else start)
        free = part.clone() if scale_axes == "xyz" else part[:, :2].clone()
    free.requires_grad_(scale_lr > 0)

    def moved():
        return free if scale_axes == "xyz" else free[:, [0, 1, 0]]

    def log_scales():
        return moved() if start is None else start + moved()
    return free, moved, log_scales


def _pose(az, el, R):
    """The pose dict of :meth:`s3d_model.network.Inference.pose` from angles and R."""
    rad = torch.deg2rad(az)
    return {"cos": torch.cos(rad), "sin": torch.sin(rad), "azimuth": az, "elevation": el, "R": R}


def fit_from_starts(compose, basis, coefficients, starts, mask, K, distance, size,
                    depth_samples, steps, prior, lr, pose_lr=0.0, elevation_range=None,
                    base=None, per_area=False, scale_lr=0.0, scale_prior=0.0,
                    scale_axes="xyz", screen_steps=0, keep=0, scale_start=None,
                    refine_steps=0, refine_size=None, refine_depth_samples=None,
                    residual=None, warp=None, rank="objective") -> Fit:
    """:func:`fit_to_mask` from S start poses per image, keeping for each
    image the start whose fit ends lowest by ``rank``.

    starts: ``azimuth``, ``elevation`` (B, S) degrees and ``R`` (B, S, 3, 3);
    the other arguments as :func:`fit_to_mask` (per image; they are repeated
    S times).  screen_steps, keep: with both > 0 and keep < S, every start
    is first fitted ``screen_steps`` steps and only the ``keep`` lowest by
    ``rank`` then (in the order of ``starts`` among equals) are
    fitted in full from their start poses; scale_start (B, 3) or None as
    :func:`fit_to_mask`'s.  refine_steps, refine_size,
    refine_depth_samples: with refine_steps > 0, every fitted start goes on
    that many steps with silhouettes at refine_size pixels and
    refine_depth_samples a ray (a finer projection than ``size``'s), and
    the fits there are the ones ranked; residual, warp:
    :func:`fit_to_mask`'s free parts (each a :class:`FreePart`), or None;
    rank: what orders the starts, in the screening and in the choice (one
    of :data:`s3d_model.config.FIT_RANKS`): ``"objective"`` (``Fit.loss``,
    the data term and the priors) or ``"misfit"`` (``Fit.misfit``, the data
    term alone).  Returns the kept start's :class:`Fit` per image, pose
    with ``cos``, ``sin``, ``azimuth``, ``elevation`` (B,), ``R`` (B, 3, 3)
    and ``winner`` its (B,) index into S.  With S = 1 this is
    :func:`fit_to_mask` from that start.
    """
    B, S = starts["azimuth"].shape
    args = (prior, lr, pose_lr, elevation_range)
    rest = (per_area, scale_lr, scale_prior, scale_axes)

    def rep(x, s):
        return None if x is None else x.repeat_interleave(s, 0)

    def run(index, n_steps):
        """The fits of starts ``index`` (B, s) for ``n_steps``: flat (B * s) results."""
        s = index.shape[1]
        ar = torch.arange(B, device=index.device)[:, None]
        flat = {k: starts[k][ar, index].reshape(B * s, *starts[k].shape[2:])
                for k in ("azimuth", "elevation", "R")}
        return fit_to_mask(compose, basis, rep(coefficients, s), flat, rep(mask, s), rep(K, s),
                           distance, size, depth_samples, n_steps, *args, rep(base, s), *rest,
                           rep(scale_start, s), residual=residual, warp=warp)

    index = torch.arange(S, device=starts["azimuth"].device).expand(B, S)
    if screen_steps > 0 and 0 < keep < S:
        screened = _ranked(run(index, screen_steps), rank).reshape(B, S)
        index = screened.argsort(dim=1, stable=True)[:, :keep].sort(1).values
    fit = run(index, steps)
    if refine_steps > 0:
        s = index.shape[1]
        fit = fit_to_mask(
            compose, basis, fit.c, fit.pose, rep(mask, s), rep(K, s), distance, refine_size,
            refine_depth_samples, refine_steps, *args, rep(base, s), *rest,
            rep(scale_start, s), fit.log_scale, residual, fit.residual, warp, fit.warp)
    best = _ranked(fit, rank).reshape(B, index.shape[1]).argmin(1)
    pick = torch.arange(B, device=best.device) * index.shape[1] + best
    winner = index[torch.arange(B, device=best.device), best]
    pose = fit.pose

    def kept(x):
        return None if x is None else x[pick]
    return Fit(fit.c[pick], _pose(pose["azimuth"][pick], pose["elevation"][pick], pose["R"][pick]),
               fit.loss[pick], fit.log_scale[pick], kept(fit.residual), kept(fit.warp), winner,
               fit.misfit[pick])


def _ranked(fit, rank):
    """The (B,) numbers ``rank`` (one of FIT_RANKS) orders ``fit``'s starts by."""
    if rank not in FIT_RANKS:
        raise ValueError(f"rank {rank!r}: one of {', '.join(FIT_RANKS)}")
    return fit.loss if rank == "objective" else fit.misfit
