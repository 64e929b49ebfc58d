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
against a mug's many.  Every image is fitted on its own (the loss is a sum over
images, so an image's answer does not depend on the batch it came in).
"""

from __future__ import annotations

import torch

from .projection import (at_silhouette_size, camera_translation, project_silhouette,
                         rotation_from_angles)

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


def fit_to_mask(compose, basis, coefficients, pose, mask, K, distance, size, depth_samples,
                steps, prior, lr, pose_lr=0.0, elevation_range=None, base=None,
                per_area=False):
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
    area (:func:`misfit`).

    Returns (c (B, K), pose, loss (B,)): c float32; with ``pose_lr`` > 0 the
    fitted ``cos``, ``sin``, ``azimuth`` (in [0, 360)), ``elevation`` (B,)
    and ``R`` (B, 3, 3), else ``pose`` as given; each image's objective at
    the end (data term + prior term).  Everything detached.  Runs with gradients even inside
    ``torch.no_grad()``; only c and the angles are optimised, never a weight
    of the network.
    """
    n = round(basis.shape[1] ** (1 / 3))
    with torch.enable_grad():
        target, K_s = at_silhouette_size(mask.float(), K.float(), size)
        t = camera_translation(len(target), distance, target.device)
        basis = basis.detach().float()
        c = coefficients.detach().float().clone().requires_grad_(True)
        az = pose["azimuth"].detach().float().clone().requires_grad_(pose_lr > 0)
        el = pose["elevation"].detach().float().clone().requires_grad_(pose_lr > 0)
        groups = [{"params": [c], "lr": lr}]
        if pose_lr > 0:
            groups.append({"params": [az, el], "lr": pose_lr})
        opt = torch.optim.Adam(groups)

        def objective():
            dv = (c @ basis).reshape(-1, n, n, n)
            V = compose(dv if base is None else base.detach() + dv)
            R = rotation_from_angles(az, el) if pose_lr > 0 else pose["R"].detach().float()
            sil = project_silhouette(V, K_s, R, t, size, depth_samples)
            return misfit(sil, target, per_area) + prior * (c ** 2).mean(-1)

        for _ in range(steps):
            loss = objective().sum()
            opt.zero_grad()
            loss.backward()
            opt.step()
            if pose_lr > 0 and elevation_range is not None:
                with torch.no_grad():
                    el.clamp_(float(elevation_range[0]), float(elevation_range[1]))
        with torch.no_grad():
            final = objective()
    if pose_lr <= 0:
        return c.detach(), pose, final
    az, el = torch.remainder(az.detach(), 360.0), el.detach()
    return c.detach(), _pose(az, el, rotation_from_angles(az, el)), final


def _pose(az, el, R):
    """The pose dict of :meth:`s3d_model.network.Inference.pose` from angles and R."""
    rad = torch.deg2rad(az)
    return {"cos": torch.cos(rad), "sin": torch.sin(rad), "azimuth": az, "elevation": el, "R": R}


def fit_from_starts(compose, basis, coefficients, starts, mask, K, distance, size,
                    depth_samples, steps, prior, lr, pose_lr=0.0, elevation_range=None,
                    base=None, per_area=False):
    """:func:`fit_to_mask` from S start poses per image, keeping for each
    image the start whose fit ends with the lowest objective.

    starts: ``azimuth``, ``elevation`` (B, S) degrees and ``R`` (B, S, 3, 3);
    the other arguments as :func:`fit_to_mask` (per image; they are repeated
    S times).  Returns (c (B, K), pose (B,), winner (B,) long index into
    S); pose has ``cos``, ``sin``, ``azimuth``, ``elevation`` (B,), ``R``
    (B, 3, 3).  With S = 1 this is :func:`fit_to_mask` from that start.
    """
    B, S = starts["azimuth"].shape

    def rep(x):
        return None if x is None else x.repeat_interleave(S, 0)

    flat = {k: starts[k].reshape(B * S, *starts[k].shape[2:]) for k in ("azimuth", "elevation",
                                                                       "R")}
    c, pose, final = fit_to_mask(compose, basis, rep(coefficients), flat, rep(mask), rep(K),
                                 distance, size, depth_samples, steps, prior, lr, pose_lr,
                                 elevation_range, rep(base), per_area)
    winner = final.reshape(B, S).argmin(1)
    pick = torch.arange(B, device=winner.device) * S + winner
    return c[pick], _pose(pose["azimuth"][pick], pose["elevation"][pick], pose["R"][pick]), winner
