"""The training losses, one function per supervision type (``[supervision]``
of the config; :data:`LOSSES`).  Each takes the model, a batch of
:meth:`s3d_model.data.ViewSet.batch`, the config, the stage (1: pose first,
the decoder runs without gradients; 2: everything) and the camera distance,
and returns (loss, parts): the scalar to minimise and a dict of floats for
the log, plus ``azimuth`` (B,) of the hypotheses the loss used.

``silhouette`` (the method): the mean over pixels of the squared difference
between the projected silhouette of V (through the predicted camera: K of
the view scaled to ``silhouette_size``, R from the predicted (az, el),
t = (0, 0, d)) and the input's mask, box-filtered to ``silhouette_size``
(or 1 - soft IoU, ``silhouette_loss``; rays by max or DRC, ``ray``).
With ``pose_hypotheses`` M > 1 the silhouette of every hypothesis is scored
without gradients, the best one per image is projected again with gradients
(the gradient of the min over hypotheses), the selector learns to name
the best (cross-entropy, ``selector_weight``) and a student head, where
the network has one, to regress it.  ``[data] pose = "true"`` projects
through the true camera instead (a diagnostic; no pose is learnt).  In
stage 2 the shape pays its penalties (``residual_l2``, ``basis_prior``,
``smooth_weight``) and, with ``cross_weight``, each V is also scored
against the mask of the batch's image whose shape is nearest, through that
image's pose.  With ``[model] stretch_head`` every V (and, scoring the
hypotheses, the mean shape) is seen stretched by the network's per-image
stretch, in both stages, with ``stretch_prior`` on its log.

``voxels`` (the paper's "3D supervision" baseline): binary cross-entropy of
V against the ground-truth voxels (or 1 - soft IoU, ``voxel_loss``) plus
the squared error of the pose, (cos, sin) of the azimuth and elevation
over its range, against the ground-truth angles (best hypothesis, as
above).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from scipy.ndimage import distance_transform_edt

from .config import TrainConfig
from .fitting import stretch
from .network import S3DNet, silhouette_errors
from .projection import camera_translation, project_silhouette


def _shape(model: S3DNet, code, stage: int):
    """(basis coefficients or None, residual dV, V) of a code; in stage 1
    without gradients."""
    with torch.set_grad_enabled(stage == 2 and torch.is_grad_enabled()):
        coeff = model.coefficients(code) if model.basis_head is not None else None
        dv = model.residual(code, coeff)
        V = model.compose(dv)
    return coeff, dv, V.float()


def _best_hypotheses(model: S3DNet, pose, V, batch, cfg: TrainConfig, distance: float,
                     scale=None):
    """(B,) index of the hypothesis whose silhouette (at ``hypothesis_size``,
    no gradients; the shape stretched by the network's ``scale`` (B, 3)
    where it has one) best matches each mask; with ``balance_weight`` an
    over-used hypothesis (its share of recent wins, ``model.usage``, above
    1 / M) must fit better by that margin."""
    V_h = (model.meanshape.float().expand(V.shape[0], -1, -1, -1)
           if cfg.data.hypothesis_shape == "meanshape" else V.detach())
    err = silhouette_errors(V_h, batch["K"], pose["R"].detach(), distance, batch["mask"],
                            cfg.data.hypothesis_size, cfg.data.hypothesis_depth_samples,
                            None if scale is None else scale.detach())
    if cfg.balance_weight <= 0:
        return err.argmin(1)
    m = err.shape[1]
    best = (err + cfg.balance_weight * err.mean() * (model.usage * m - 1.0)).argmin(1)
    with torch.no_grad():
        model.usage.mul_(0.99).add_(0.01 * F.one_hot(best, m).float().mean(0))
    return best


def silhouette_term(sil, mask, kind: str):
    """The silhouette loss of (B, H, W) silhouettes against masks (``[train]
    silhouette_loss``): ``l2``, ``iou`` (1 - soft IoU, per image) or ``l2+iou``."""
    l2 = ((sil - mask) ** 2).mean()
    if kind == "l2":
        return l2
    iou = soft_iou_loss(sil, mask)
    return iou if kind == "iou" else l2 + 0.1 * iou


def soft_iou_loss(a, b):
    """Mean over the batch of 1 - soft IoU of (B, ...) values in [0, 1]."""
    inter = (a * b).flatten(1).sum(1)
    union = (a + b - a * b).flatten(1).sum(1).clamp_min(1e-6)
    return (1.0 - inter / union).mean()


def voxel_term(V, voxels, kind: str):
    """The 3D-supervised shape loss of (B, D, D, D) occupancies V in [0, 1]
    against true voxels (same shape, 0/1) (``[train] voxel_loss``): ``bce``,
    ``iou`` (1 - soft IoU, per shape) or ``bce+iou``."""
    if kind == "iou":
        return soft_iou_loss(V, voxels)
    bce = F.binary_cross_entropy(V.clamp(1e-6, 1 - 1e-6), voxels)
    return bce if kind == "bce" else bce + soft_iou_loss(V, voxels)


def distance_to_mask(mask):
    """(B, H, W) distance of each pixel to the mask (>= 0.5), in image sides
    (0 inside), for the distance-transform term; no gradients."""
    inside = mask.detach().cpu().numpy() >= 0.5
    d = np.stack([distance_transform_edt(~m) for m in inside]) / inside.shape[-1]
    return torch.from_numpy(d.astype(np.float32)).to(mask.device)


def _pose_terms(model: S3DNet, pose, batch, cfg: TrainConfig, distance: float, V, scale,
                parts):
    """(chosen hypothesis per image, the selector's and student's loss) of
    the silhouette supervision."""
    B, m = pose["azimuth"].shape
    loss = 0.0
    if m > 1:
        best = _best_hypotheses(model, pose, V, batch, cfg, distance, scale)
        ce = F.cross_entropy(pose["logits"], best)
        loss = loss + cfg.selector_weight * ce
        parts["selector_ce"] = float(ce.detach())
        parts["selector_acc"] = float((pose["logits"].argmax(1) == best).float().mean())
    else:
        best = torch.zeros(B, dtype=torch.long, device=V.device)
    chosen = model.select(pose, best)
    if pose["student"] is not None:
        st = _pose_error(model, pose["student"], chosen["cos"].detach(), chosen["sin"].detach(),
                         chosen["elevation"].detach()).mean()
        loss = loss + cfg.student_weight * st
        parts["student"] = float(st.detach())
    return chosen, loss


def _pose_error(model: S3DNet, pose, cos, sin, elevation):
    """Squared error of a pose's (cos, sin) of the azimuth and its elevation
    over the elevation range against target ``cos``, ``sin``, ``elevation``
    (degrees), broadcast: (B,) for one pose, (B, M) for the hypotheses
    against (B, 1) targets."""
    lo, hi = model.elevation_range
    return ((pose["cos"] - cos) ** 2 + (pose["sin"] - sin) ** 2
            + ((pose["elevation"] - elevation) / max(float(hi - lo), 1.0)) ** 2)


def _shape_penalties(coeff, dv, cfg: TrainConfig, parts):
    """Stage 2's penalties on the shape: residual_l2, basis_prior, smooth_weight."""
    loss = 0.0
    if cfg.residual_l2 > 0:
        pen = (dv.float() ** 2).mean()
        loss = loss + cfg.residual_l2 * pen
        parts["residual_l2"] = float(pen.detach())
    if cfg.basis_prior > 0:
        prior = (coeff.float() ** 2).mean()
        loss = loss + cfg.basis_prior * prior
        parts["basis_prior"] = float(prior.detach())
    if cfg.smooth_weight > 0:
        d = dv.float()
        smooth = sum(((d.narrow(a, 1, d.shape[a] - 1) - d.narrow(a, 0, d.shape[a] - 1)) ** 2).mean()
                     for a in (1, 2, 3))
        loss = loss + cfg.smooth_weight * smooth
        parts["smooth"] = float(smooth.detach())
    return loss


def _stretch_terms(model: S3DNet, code, cfg: TrainConfig, parts):
    """(the network's log stretch log(s) (B, 3) or None, its prior's loss):
    ``[model] stretch_head``, ``stretch_prior``."""
    log_s = model.log_scale(code)
    if log_s is None:
        return None, 0.0
    parts["stretch_abs_log"] = float(log_s.detach().abs().mean())
    loss = cfg.stretch_prior * (log_s ** 2).mean() if cfg.stretch_prior > 0 else 0.0
    return log_s, loss


def _cross_instance(V, scale, R, batch, t, cfg: TrainConfig, parts):
    """Each V (stretched by its ``scale``, or None) against the mask of the
    batch's other image whose V is nearest, through that image's pose (no
    gradient to the pose)."""
    with torch.no_grad():
        flat = V.detach().flatten(1)
        dist = torch.cdist(flat, flat)
        dist.fill_diagonal_(float("inf"))
        j = dist.argmin(1)
    sil = project_silhouette(V, batch["K"][j], R[j].detach(), t, cfg.data.silhouette_size,
                             cfg.data.depth_samples, ray=cfg.ray, scale=scale)
    cross = silhouette_term(sil, batch["mask"][j], cfg.silhouette_loss)
    parts["loss_cross"] = float(cross.detach())
    return cfg.cross_weight * cross


def silhouette_loss(model: S3DNet, batch, cfg: TrainConfig, stage: int, distance: float):
    """Loss of a batch (supervision = silhouette) and its parts."""
    code = model.encode(batch["rgb"])
    coeff, dv, V = _shape(model, code, stage)
    pose = model.pose(code.float())
    B = V.shape[0]
    parts = {}
    log_s, loss = _stretch_terms(model, code.float(), cfg, parts)
    scale = None if log_s is None else torch.exp(log_s)
    if cfg.data.pose == "true":
        R, azimuth = batch["R"], batch["azimuth"]
    else:
        chosen, pose_loss = _pose_terms(model, pose, batch, cfg, distance, V, scale, parts)
        loss = loss + pose_loss
        R, azimuth = chosen["R"], chosen["azimuth"]
    t = camera_translation(B, distance, V.device)
    sil = project_silhouette(V, batch["K"], R, t, cfg.data.silhouette_size,
                             cfg.data.depth_samples, ray=cfg.ray, scale=scale)
    loss_sil = silhouette_term(sil, batch["mask"], cfg.silhouette_loss)
    loss = loss + loss_sil
    parts["loss_sil"] = float(loss_sil.detach())
    if cfg.dt_weight > 0:
        dt = (sil * distance_to_mask(batch["mask"])).mean()
        loss = loss + cfg.dt_weight * dt
        parts["loss_dt"] = float(dt.detach())
    if stage == 2:
        loss = loss + _shape_penalties(coeff, dv, cfg, parts)
        if cfg.cross_weight > 0 and B > 1:
            loss = loss + _cross_instance(V, scale, R, batch, t, cfg, parts)
    parts["azimuth"] = azimuth.detach()
    return loss, parts


def voxel_loss(model: S3DNet, batch, cfg: TrainConfig, stage: int, distance: float):
    """Loss of a batch (supervision = voxels): BCE on V + pose error (and
    the student head's, where the network has one, on the true pose)."""
    code = model.encode(batch["rgb"])
    _, _, V = _shape(model, code, stage)
    parts = {}
    log_s, loss = _stretch_terms(model, code.float(), cfg, parts)
    if log_s is not None:   # stage 1 too: the stretch learns with the pose
        V = stretch(V, log_s)
    shape = voxel_term(V, batch["voxels"].float(), cfg.voxel_loss)
    pose = model.pose(code.float())
    az = torch.deg2rad(batch["azimuth"])
    truth = (torch.cos(az), torch.sin(az), batch["elevation"])
    err = _pose_error(model, pose, *(x[:, None] for x in truth))
    best = err.detach().argmin(1)
    ar = torch.arange(err.shape[0], device=err.device)
    loss_pose = err[ar, best].mean()
    loss = loss + (shape if stage == 2 or log_s is not None else 0.0) + loss_pose
    parts.update(loss_voxels=float(shape.detach()), loss_pose=float(loss_pose.detach()))
    if pose["logits"] is not None:
        ce = F.cross_entropy(pose["logits"], best)
        loss = loss + cfg.selector_weight * ce
        parts["selector_ce"] = float(ce.detach())
    if pose["student"] is not None:
        st = _pose_error(model, pose["student"], *truth).mean()
        loss = loss + cfg.student_weight * st
        parts["student"] = float(st.detach())
    parts["azimuth"] = model.select(pose, best)["azimuth"].detach()
    return loss, parts


LOSSES = {"silhouette": silhouette_loss, "voxels": voxel_loss}
"""The loss of each ``supervision`` value of :class:`~s3d_model.config.TrainConfig`."""
