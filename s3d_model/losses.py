"""The training losses, one function per supervision type (``[supervision]``
of the config; :data:`LOSSES`).  Each takes the model, a batch of
:meth:`s3d_model.data.ViewSet.batch`, the config, the stage (1: pose first,
the decoder runs without gradients; 2: everything) and the camera distance,
and returns (loss, parts): the scalar to minimise and a dict of floats for
the log, plus ``azimuth`` (B,) of the hypotheses the loss used.

``silhouette`` (the method): the mean over pixels of the squared difference
between the projected silhouette of V (through the predicted camera: K of
the view scaled to ``silhouette_size``, R from the predicted (az, el),
t = (0, 0, d)) and the input's mask, box-filtered to ``silhouette_size``.
With ``pose_hypotheses`` M > 1 the silhouette of every hypothesis is scored
without gradients, the best one per image is projected again with gradients
(the gradient of the min over hypotheses), and the selector learns to name
the best (cross-entropy, ``selector_weight``).

``voxels`` (the paper's "3D supervision" baseline): binary cross-entropy of
V against the ground-truth voxels plus the squared error of the pose, (cos,
sin) of the azimuth and elevation over its range, against the ground-truth
angles (best hypothesis, as above).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .config import TrainConfig
from .network import S3DNet, silhouette_errors
from .projection import camera_translation, project_silhouette


def _shape(model: S3DNet, code, stage: int):
    """(residual dV, V) of a code; in stage 1 without gradients."""
    with torch.set_grad_enabled(stage == 2 and torch.is_grad_enabled()):
        dv = model.residual(code)
        V = model.compose(dv)
    return dv, V.float()


def _best_hypotheses(model: S3DNet, pose, V, batch, cfg: TrainConfig, distance: float):
    """(B,) index of the hypothesis whose silhouette (at ``hypothesis_size``,
    no gradients) best matches each mask."""
    V_h = (model.meanshape.float().expand(V.shape[0], -1, -1, -1)
           if cfg.data.hypothesis_shape == "meanshape" else V.detach())
    return silhouette_errors(V_h, batch["K"], pose["R"].detach(), distance, batch["mask"],
                             cfg.data.hypothesis_size,
                             cfg.data.hypothesis_depth_samples).argmin(1)


def silhouette_loss(model: S3DNet, batch, cfg: TrainConfig, stage: int, distance: float):
    """Loss of a batch (supervision = silhouette) and its parts."""
    code = model.encode(batch["rgb"])
    dv, V = _shape(model, code, stage)
    pose = model.pose(code.float())
    B, m = pose["azimuth"].shape
    parts = {}
    loss = 0.0
    if m > 1:
        best = _best_hypotheses(model, pose, V, batch, cfg, distance)
        ce = F.cross_entropy(pose["logits"], best)
        loss = loss + cfg.selector_weight * ce
        parts["selector_ce"] = float(ce.detach())
        parts["selector_acc"] = float((pose["logits"].argmax(1) == best).float().mean())
    else:
        best = torch.zeros(B, dtype=torch.long, device=V.device)
    chosen = model.select(pose, best)
    sil = project_silhouette(V, batch["K"], chosen["R"], camera_translation(B, distance, V.device),
                             cfg.data.silhouette_size, cfg.data.depth_samples)
    loss_sil = ((sil - batch["mask"]) ** 2).mean()
    loss = loss + loss_sil
    parts["loss_sil"] = float(loss_sil.detach())
    if stage == 2 and cfg.residual_l2 > 0:
        pen = (dv.float() ** 2).mean()
        loss = loss + cfg.residual_l2 * pen
        parts["residual_l2"] = float(pen.detach())
    parts["azimuth"] = chosen["azimuth"].detach()
    return loss, parts


def voxel_loss(model: S3DNet, batch, cfg: TrainConfig, stage: int, distance: float):
    """Loss of a batch (supervision = voxels): BCE on V + pose error."""
    code = model.encode(batch["rgb"])
    _, V = _shape(model, code, stage)
    bce = F.binary_cross_entropy(V.clamp(1e-6, 1 - 1e-6), batch["voxels"].float())
    pose = model.pose(code.float())
    lo, hi = model.elevation_range
    az = torch.deg2rad(batch["azimuth"])[:, None]
    err = ((pose["cos"] - torch.cos(az)) ** 2 + (pose["sin"] - torch.sin(az)) ** 2
           + ((pose["elevation"] - batch["elevation"][:, None]) / max(float(hi - lo), 1.0)) ** 2)
    best = err.detach().argmin(1)
    ar = torch.arange(err.shape[0], device=err.device)
    loss_pose = err[ar, best].mean()
    loss = (bce if stage == 2 else 0.0) + loss_pose
    parts = {"loss_bce": float(bce.detach()), "loss_pose": float(loss_pose.detach())}
    if pose["logits"] is not None:
        ce = F.cross_entropy(pose["logits"], best)
        loss = loss + cfg.selector_weight * ce
        parts["selector_ce"] = float(ce.detach())
    parts["azimuth"] = model.select(pose, best)["azimuth"].detach()
    return loss, parts


LOSSES = {"silhouette": silhouette_loss, "voxels": voxel_loss}
"""The loss of each ``supervision`` value of :class:`~s3d_model.config.TrainConfig`."""
