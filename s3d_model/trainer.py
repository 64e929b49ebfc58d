"""Staged training (paper, "Training schedule"), checkpoints, logs, collapse
detection.

Loss (``supervision = "silhouette"``): the mean over pixels of the squared
difference between the projected silhouette of V (through the predicted
camera: K of the view scaled to ``silhouette_size``, R from the predicted
(az, el), t = (0, 0, d) from the manifest) and the input's mask, box-filtered
to ``silhouette_size``.  Stage 1 (the first ``pose_steps`` steps) runs the
decoder without gradients, so only the encoder and the viewpoint head learn
and the shape is what the decoder gives (the mean shape for a fresh model);
stage 2 trains everything.  With ``pose_hypotheses`` M > 1 the silhouette
of every hypothesis is scored without gradients, the best one per image is
projected again with gradients (the gradient of the min over hypotheses),
and the selector learns to name the best (cross-entropy,
``selector_weight``); validation and prediction use the selector's choice.

``supervision = "voxels"`` is the "3D supervision" baseline: binary
cross-entropy of V against the ground-truth voxels plus the squared error
of the pose, (cos, sin) of the azimuth and elevation over its range,
against the ground-truth angles (best hypothesis, as above).

Run directory::

    RUN_DIR/config.toml     the resolved config + [run]: dataset, manifest sha256,
                            versions, init checkpoint
    RUN_DIR/metrics.jsonl   one JSON object per logged step
    RUN_DIR/checkpoint.pt   the last checkpoint (full state; written atomically)
    RUN_DIR/val/step-*.png  input | predicted silhouette | mask | V from a fixed view
    RUN_DIR/summary.json    the final state of the run

A resumed run (``resume=True``) continues from checkpoint.pt with every
random state restored; on CPU its losses equal an uninterrupted run's.

Note on the recipe (the defaults of the ``cpu`` and ``paper`` presets)
-------------------------------------------------------------------------
A single pose regressor trained through the silhouette loss collapses to a
near-constant answer (issue 7's experiments): per image the loss over the
azimuth has several basins (the true pose; its mirror az <-> -az, which for a
mug differs only by perspective and where the handle hides; flat stretches
where the handle is behind the body), and the constant predictor is a
stable compromise.  The presets therefore use ``pose_hypotheses = 8``: the
head predicts 8 poses whose azimuths start 45 deg apart; the loss takes the
best per image (scored without gradients at ``hypothesis_size``), so each
hypothesis only has to fall into the basin around it, and a selector learns
which one wins.  At test time the hypothesis whose re-projected silhouette
best fits the input mask is used (``pose_select = "silhouette"``; the mask
is the method's own input, no label).  The pose stage converges within
about 1000 steps on cpu.  Scoring at 32 px separates the mirror pair better
than 16 px.  Stage 2 trains the decoder slowly (1e-4), the encoder and pose
head at 0.1x, and bounds and penalises the residual (0.5 tanh, 1.0
mean(dV^2)), so that the shape cannot take over what the pose should
explain: with a weaker penalty the pose drifts in stage 2.

Evidence (docs/TRAINING.md; 600 procedural mugs, 462 train models x 1 view,
2 shared CPU cores): the ``cpu`` preset (run B2) trains in 28 min wall; on all
24 views of the 66 test models pose median 18.2 deg, Acc pi/6 0.73, silhouette
IoU 0.78 (mean shape through the true pose 0.61), 3D IoU 0.471 at the
threshold chosen on val against 0.462 for the mean shape.  The old preset
(4000 steps, 16 px scoring, penalty 0.1, selector) gave 27.0 deg / 0.54 and
0.479.  The ``paper`` preset was not run.
"""

from __future__ import annotations

import json
import math
import os
import platform
import random
import sys
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from s3d_data.files import atomic_write_text

from . import metrics as M
from .config import TrainConfig, config_from_dict, load_config, to_toml
from .data import DataError, EpochSampler, ViewSet, batches, dataset_info, load_views
from .network import S3DNet, build_model, decoder_resolution
from .projection import project_silhouette, rotation_from_angles

CHECKPOINT = "checkpoint.pt"
CONFIG = "config.toml"
METRICS = "metrics.jsonl"
CHECKPOINT_FORMAT = "s3d-train-checkpoint/1"
# The fixed view of the validation pictures' last column.
FIXED_VIEW = (45.0, 25.0)
VAL_BATCH = 64


class TrainError(ValueError):
    """A training run that cannot start or go on; the message says why."""


@dataclass
class History:
    """What collapse detection remembers between validations."""

    loss_ema: float | None = None
    max_spread: float = 0.0
    best_pose: float | None = None
    best_pose_step: int = 0
    loss_at_best: float | None = None
    warnings: list = field(default_factory=list)

    def state_dict(self):
        return dict(self.__dict__)

    def load_state_dict(self, d):
        self.__dict__.update(d)


# --------------------------------------------------------------------------- helpers

def versions() -> dict:
    """Versions of the packages a run depends on."""
    from importlib import metadata

    out = {"python": platform.python_version(), "torch": torch.__version__,
           "numpy": np.__version__}
    for pkg in ("s3d", "scipy", "pillow"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            pass
    return out


def _atomic_torch_save(obj, path: Path):
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        torch.save(obj, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    try:
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError:
        pass


def load_checkpoint(path, map_location="cpu") -> dict:
    """A checkpoint written by :func:`train`; :class:`TrainError` if it is not one."""
    path = Path(path)
    if path.is_dir():
        path = path / CHECKPOINT
    if not path.is_file():
        raise TrainError(f"{path}: no such checkpoint")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as e:  # unpickling errors come in many types
        raise TrainError(f"{path}: not a readable checkpoint ({e})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise TrainError(f"{path}: not an s3d-train checkpoint")
    return ckpt


def model_from_checkpoint(ckpt, device="cpu") -> S3DNet:
    """The trained network of a checkpoint (dict or path), in eval mode."""
    if not isinstance(ckpt, dict):
        ckpt = load_checkpoint(ckpt)
    cfg = config_from_dict(ckpt["config"], origin="checkpoint config")
    meta = ckpt["meta"]
    model = build_model(cfg.model, ckpt["model"]["meanshape"], meta["elevation_range"],
                        meta["image_size"])
    model.load_state_dict(ckpt["model"])
    return model.to(device).eval()


def _rng_state(device):
    state = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(),
             "python": random.getstate()}
    if torch.cuda.is_available() and str(device).startswith("cuda"):
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state):
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _lr_lambdas(cfg: TrainConfig):
    def base(step):  # step = optimiser steps done so far (0-based index of the next)
        w = min(1.0, (step + 1) / cfg.warmup_steps) if cfg.warmup_steps else 1.0
        if cfg.lr_schedule == "cosine":
            w *= 0.5 * (1.0 + math.cos(math.pi * min(1.0, step / max(1, cfg.steps))))
        return w

    def enc(step):
        return base(step) * (cfg.stage2_encoder_lr_scale if step >= cfg.pose_steps else 1.0)

    def dec(step):
        return base(step) * (0.0 if step < cfg.pose_steps else 1.0)

    return [enc, enc, dec]


def _camera_t(n, distance, device, dtype=torch.float32):
    t = torch.zeros(n, 3, dtype=dtype, device=device)
    t[:, 2] = distance
    return t


# --------------------------------------------------------------------------- losses

def silhouette_loss(model: S3DNet, batch, cfg: TrainConfig, stage: int, distance: float):
    """Loss of a batch (supervision = silhouette) and its parts (floats)."""
    size, samples = cfg.data.silhouette_size, cfg.data.depth_samples
    code = model.encode(batch["rgb"])
    if stage == 1:
        with torch.no_grad():
            dv = model.residual(code)
            V = model.compose(dv)
    else:
        dv = model.residual(code)
        V = model.compose(dv)
    V = V.float()
    pose = model.pose(code.float())
    B, m = pose["azimuth"].shape
    t = _camera_t(B, distance, V.device)
    parts = {}
    loss = 0.0
    if m > 1:
        with torch.no_grad():
            hs = cfg.data.hypothesis_size
            K_h = batch["K"].clone()
            K_h[:, :2] *= hs / size
            mask_h = F.avg_pool2d(batch["mask"][:, None], size // hs)
            V_h = (model.meanshape.float().expand(B, -1, -1, -1)
                   if cfg.data.hypothesis_shape == "meanshape" else V.detach())
            sil_all = project_silhouette(
                V_h.repeat_interleave(m, 0), K_h.repeat_interleave(m, 0),
                pose["R"].detach().reshape(B * m, 3, 3), t.repeat_interleave(m, 0), hs,
                cfg.data.hypothesis_depth_samples)
            err = ((sil_all.reshape(B, m, hs, hs) - mask_h) ** 2).mean((-1, -2))
            best = err.argmin(1)
        ce = F.cross_entropy(pose["logits"], best)
        loss = loss + cfg.selector_weight * ce
        parts["selector_ce"] = float(ce.detach())
        parts["selector_acc"] = float((pose["logits"].argmax(1) == best).float().mean())
    else:
        best = torch.zeros(B, dtype=torch.long, device=V.device)
    chosen = model.select(pose, best)
    sil = project_silhouette(V, batch["K"], chosen["R"], t, size, samples)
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
    if stage == 1:
        with torch.no_grad():
            V = model.compose(model.residual(code))
    else:
        V = model.compose(model.residual(code))
    V = V.float()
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


# --------------------------------------------------------------------------- validation

IOU_THRESHOLDS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7)


@torch.no_grad()
def evaluate_views(model: S3DNet, views: ViewSet, cfg: TrainConfig, distance: float,
                   device="cpu", baseline=True, threshold=0.5) -> dict:
    """Validation metrics of ``model`` on ``views`` (at ``silhouette_size``).

    The pose used is the test-time choice of ``[model] pose_select``
    (:meth:`S3DNet.choose`; ``silhouette`` uses the input masks only).
    Always: ``sil_iou`` (soft IoU of the projection of V through the
    predicted pose vs the mask) and ``az_spread_deg``.  With poses:
    ``pose_err_deg`` (median geodesic error), ``pose_acc_pi6``,
    ``pose_selector_err_deg``, ``pose_silhouette_err_deg`` and
    ``pose_silhouette_meanshape_err_deg`` (the median with each test-time
    choice: the selector, re-projection of V, of the mean shape; and
    ``*_acc_pi6`` of each),
    ``pose_oracle_deg`` (best hypothesis),
    ``pose_mirror_frac`` / ``pose_flip_frac`` (share of views wrong by more
    than 30 deg whose azimuth is the mirror -az / az + 180 of the truth),
    ``sil_iou_gtpose`` (V through the true pose) and, with ``baseline``,
    ``meanshape_sil_iou`` (the mean shape through the true pose).
    With voxels: ``iou`` (V > ``threshold`` vs the voxels), ``meanshape_iou``
    (at ``threshold``), and per threshold of IOU_THRESHOLDS ``iou_sweep`` /
    ``meanshape_iou_sweep`` (dicts) with the best of each (``iou_best``,
    ``iou_best_threshold``, ``meanshape_iou_best``, ...).
    """
    was_training = model.training
    model.eval()
    size, samples = cfg.data.silhouette_size, cfg.data.depth_samples
    keys = ("sil_iou", "az", "az_true", "pose_err", "sel_err", "silh_err", "ms_err", "oracle",
            "sil_gt", "ms_sil", "V", "gt")
    acc = {k: [] for k in keys}
    ms = model.meanshape.float()
    ths = tuple(sorted(set(IOU_THRESHOLDS) | {float(threshold)}))
    for idx in batches(len(views), VAL_BATCH):
        b = views.batch(idx, device, size)
        code = model.encode(b["rgb"]).float()
        pose = model.pose(code)
        V = model.compose(model.residual(code)).float()
        n, m = pose["azimuth"].shape
        by_selector = model.select(pose)
        by_silhouette, by_meanshape = by_selector, by_selector
        if m > 1:
            by_silhouette = model.select(pose, model.select_by_silhouette(
                pose, V, b["mask"], b["K"], distance, size, samples, shape="predicted"))
            by_meanshape = model.select(pose, model.select_by_silhouette(
                pose, V, b["mask"], b["K"], distance, size, samples, shape="meanshape"))
        if model.cfg.pose_select == "selector":
            sel = by_selector
        else:
            sel = by_meanshape if model.cfg.pose_select_shape == "meanshape" else by_silhouette
        t = _camera_t(n, distance, V.device)
        sil = project_silhouette(V, b["K"], sel["R"], t, size, samples)
        acc["sil_iou"].append(M.soft_iou(sil, b["mask"]))
        acc["az"].append(sel["azimuth"])
        if "R" in b:
            acc["az_true"].append(b["azimuth"])
            acc["pose_err"].append(M.rotation_error_deg(sel["R"], b["R"]))
            acc["sel_err"].append(M.rotation_error_deg(by_selector["R"], b["R"]))
            acc["silh_err"].append(M.rotation_error_deg(by_silhouette["R"], b["R"]))
            acc["ms_err"].append(M.rotation_error_deg(by_meanshape["R"], b["R"]))
            all_err = M.rotation_error_deg(pose["R"].reshape(-1, 3, 3),
                                           b["R"].repeat_interleave(m, 0)).reshape(n, m)
            acc["oracle"].append(all_err.min(1).values)
            sil_gt = project_silhouette(V, b["K"], b["R"], b["t"], size, samples)
            acc["sil_gt"].append(M.soft_iou(sil_gt, b["mask"]))
            if baseline:
                sil_ms = project_silhouette(ms.expand(n, -1, -1, -1), b["K"], b["R"], b["t"],
                                            size, samples)
                acc["ms_sil"].append(M.soft_iou(sil_ms, b["mask"]))
        if "voxels" in b:
            acc["V"].append(torch.stack([M.voxel_iou(V, b["voxels"], th) for th in ths], 1))
            if baseline:
                acc["gt"].append(torch.stack([M.voxel_iou(ms.expand(n, -1, -1, -1), b["voxels"], th)
                                              for th in ths], 1))
    model.train(was_training)
    cat = {k: torch.cat(v).cpu() for k, v in acc.items() if v}
    out = {"sil_iou": float(cat["sil_iou"].mean()),
           "az_spread_deg": M.circular_spread_deg(cat["az"])}
    if "pose_err" in cat:
        s = M.pose_summary(cat["pose_err"])
        out.update(pose_err_deg=s["median_deg"], pose_acc_pi6=s["acc_pi6"],
                   pose_selector_err_deg=float(cat["sel_err"].median()),
                   pose_silhouette_err_deg=float(cat["silh_err"].median()),
                   pose_silhouette_meanshape_err_deg=float(cat["ms_err"].median()),
                   pose_selector_acc_pi6=M.pose_summary(cat["sel_err"])["acc_pi6"],
                   pose_silhouette_acc_pi6=M.pose_summary(cat["silh_err"])["acc_pi6"],
                   pose_silhouette_meanshape_acc_pi6=M.pose_summary(cat["ms_err"])["acc_pi6"],
                   pose_oracle_deg=float(cat["oracle"].median()),
                   **M.pose_failures(cat["pose_err"], cat["az"], cat["az_true"]),
                   sil_iou_gtpose=float(cat["sil_gt"].mean()))
        if views.azimuth is not None:
            out["true_az_spread_deg"] = M.circular_spread_deg(views.azimuth)
    if "ms_sil" in cat:
        out["meanshape_sil_iou"] = float(cat["ms_sil"].mean())
    if "V" in cat:
        sweep = dict(zip(ths, cat["V"].double().mean(0).tolist()))
        out["iou"] = sweep[float(threshold)]
        out["iou_sweep"] = sweep
        out["iou_best_threshold"], out["iou_best"] = M.best_threshold(sweep)
        if "gt" in cat:
            msw = dict(zip(ths, cat["gt"].double().mean(0).tolist()))
            out["meanshape_iou"] = msw[float(threshold)]
            out["meanshape_iou_sweep"] = msw
            out["meanshape_iou_best_threshold"], out["meanshape_iou_best"] = M.best_threshold(msw)
    return out


def evaluate_run(run, split="val", views_per_instance=24, max_models=0, threshold=0.5,
                 device="cpu", data_dir=None, pose_select=None, pose_select_shape=None) -> dict:
    """:func:`evaluate_views` of a run's checkpoint (run directory or file) on
    ``views_per_instance`` views (fixed from seed 0 and the model id) of every
    model of ``split`` (at most ``max_models``) of its dataset (or
    ``data_dir``), at the run's silhouette size; adds ``views``, ``models``
    and ``split``.  The 3D IoU is at ``threshold``; pick one on val
    (``iou_best_threshold``) and pass it for the test split.
    ``pose_select`` / ``pose_select_shape`` override the run's test-time
    choice (``[model]``; they do not change training)."""
    import dataclasses

    ckpt = load_checkpoint(run)
    cfg = config_from_dict(ckpt["config"], origin="checkpoint config")
    model = model_from_checkpoint(ckpt, device)
    change = {k: v for k, v in (("pose_select", pose_select),
                                ("pose_select_shape", pose_select_shape)) if v is not None}
    if change:
        model.cfg = dataclasses.replace(model.cfg, **change)
    info = dataset_info(data_dir or ckpt["meta"]["dataset"], require_meanshape=False)
    views = load_views(info, split, views_per_instance, 0, max_models)
    out = evaluate_views(model, views, cfg, ckpt["meta"]["distance"], device, threshold=threshold)
    out.update(views=len(views), models=len(views.model_ids), split=split,
               step=int(ckpt["step"]))
    return out


@torch.no_grad()
def validation_picture(model: S3DNet, views: ViewSet, distance: float, path: Path,
                       n=8, device="cpu", depth_samples=64):
    """PNG grid, one row per val view: input | predicted silhouette (predicted
    pose) | mask | V projected from the fixed view FIXED_VIEW."""
    from PIL import Image

    was_training = model.training
    model.eval()
    idx = torch.arange(min(n, len(views)))
    b = views.batch(idx, device)
    out = model(b["rgb"])
    H = b["mask"].shape[-1]
    V = out["voxels"].float()
    k = len(idx)
    t = _camera_t(k, distance, V.device)
    sil = project_silhouette(V, b["K"], out["R"].float(), t, H, depth_samples)
    R_fix = rotation_from_angles(torch.full((k,), FIXED_VIEW[0]), torch.full((k,), FIXED_VIEW[1]))
    fixed = project_silhouette(V, b["K"], R_fix.to(V.device), t, H, depth_samples)
    model.train(was_training)

    def grey(x):
        return (x.clamp(0, 1)[..., None].expand(-1, -1, -1, 3) * 255).round().to(torch.uint8).cpu()

    rows = torch.cat([b["rgb"].cpu(), grey(sil), grey(b["mask"]), grey(fixed)], 2)  # (k, H, 4H, 3)
    grid = rows.reshape(k * H, 4 * H, 3).numpy()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    Image.fromarray(grid).save(tmp, format="PNG")
    os.replace(tmp, path)


def collapse_judged(cfg: TrainConfig) -> str | None:
    """None when the collapse checks can judge this run, else a note saying
    why not (the run, or its pose stage, is shorter than collapse_min_steps)."""
    if cfg.steps < cfg.collapse_min_steps:
        return (f"no collapse check: the run has {cfg.steps} steps and its pose stage "
                f"{cfg.pose_steps}, too few to judge one (collapse_min_steps = "
                f"{cfg.collapse_min_steps})")
    return None


def check_collapse(hist: History, val: dict, step: int, cfg: TrainConfig) -> list:
    """New collapse warnings from a validation (and update ``hist``).  Nothing
    is judged before step ``collapse_min_steps``."""
    found = []
    if step < cfg.collapse_min_steps:  # too early to judge (see collapse_judged)
        return found
    spread, true_spread = val.get("az_spread_deg"), val.get("true_az_spread_deg")
    # A narrow spread is a collapse once the pose stage is over (and it had
    # collapse_min_steps steps to spread the azimuths), or earlier when the
    # azimuths had already spread out (an untrained head starts narrow).
    was_spread = hist.max_spread > 2 * cfg.collapse_min_spread_deg
    hist.max_spread = max(hist.max_spread, spread or 0.0)
    if (spread is not None and spread < cfg.collapse_min_spread_deg
            and (step >= max(cfg.pose_steps, cfg.collapse_min_steps) or was_spread)
            and (true_spread is None or true_spread > 2 * cfg.collapse_min_spread_deg)):
        found.append(f"step {step}: pose collapse: the predicted val azimuths spread only "
                     f"{spread:.1f} deg (circular std"
                     + (f"; the true ones {true_spread:.0f} deg)" if true_spread else ")"))
    err = val.get("pose_err_deg")
    if err is not None and hist.loss_ema is not None:
        if hist.best_pose is None or err < hist.best_pose:
            hist.best_pose, hist.best_pose_step, hist.loss_at_best = err, step, hist.loss_ema
        elif (err > hist.best_pose + cfg.collapse_pose_rise_deg
              and hist.loss_ema < hist.loss_at_best):
            found.append(f"step {step}: pose collapse: the val median pose error rose from "
                         f"{hist.best_pose:.1f} deg (step {hist.best_pose_step}) to {err:.1f} deg "
                         f"while the training loss fell ({hist.loss_at_best:.4f} -> "
                         f"{hist.loss_ema:.4f}): the shape is explaining the silhouettes "
                         "instead of the pose")
    iou, ms_iou = val.get("iou"), val.get("meanshape_iou")
    if iou is not None and ms_iou is not None and step > cfg.pose_steps and iou < ms_iou - 0.02:
        found.append(f"step {step}: the val IoU {iou:.3f} is below the mean shape's {ms_iou:.3f}")
    hist.warnings.extend(found)
    return found


# --------------------------------------------------------------------------- the run

def _distributed():
    """(rank, world_size) under torchrun, else (0, 1).

    Several processes (``torchrun --nproc-per-node G -m s3d_model.cli ...``)
    draw the same global batches and each takes its share; gradients are
    averaged with all-reduce; rank 0 alone writes the run directory."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1
    import torch.distributed as dist
    if not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return dist.get_rank(), world


def _resolve_device(name: str, local_rank: int = 0) -> torch.device:
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cpu":
        return torch.device("cpu")
    if name == "cuda":
        if not torch.cuda.is_available():
            built = torch.version.cuda
            raise TrainError("--device cuda: no CUDA device is available"
                             + (f" (torch {torch.__version__} is built with CUDA {built})" if built
                                else f" (torch {torch.__version__} is a CPU-only build)")
                             + "; use --device cpu")
        torch.cuda.set_device(local_rank)
        return torch.device(f"cuda:{local_rank}")
    raise TrainError(f"unknown device {name!r}; choose cpu, cuda or auto")


def _same_except(a: TrainConfig, b: TrainConfig, keys=("steps", "pose_steps", "name")) -> list:
    da, db = a.to_dict(), b.to_dict()
    return sorted(k for k in set(da) | set(db) if k not in keys and da.get(k) != db.get(k))


def _scaled_schedule(cfg: TrainConfig, steps: int) -> TrainConfig:
    """``cfg`` with ``steps`` total; pose_steps scaled in proportion if it
    would not fit (``--steps`` shortens the whole schedule)."""
    pose = cfg.pose_steps
    if pose > steps:
        pose = int(round(cfg.pose_steps * steps / cfg.steps))
    return cfg.replace(steps=steps, pose_steps=min(pose, steps))


def _tensorboard(out_dir: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except Exception:  # tensorboard is optional
        return None
    try:
        return SummaryWriter(str(out_dir / "tensorboard"))
    except Exception:
        return None


def train(data_dir, out_dir, config=None, *, steps=None, resume=False, device="cpu", seed=None,
          init=None, progress=True, stop_after=None, log=None) -> dict:
    """Train a model; returns the run's summary (also RUN_DIR/summary.json).

    data_dir: a dataset directory (``<out>/<category>`` of ``s3d-data render``).
    out_dir: the run directory; must not exist (or be empty) unless ``resume``.
    config: preset name, TOML path or :class:`TrainConfig` (default ``cpu``;
      with ``resume`` the run's own config is used and ``config`` must match it).
    steps: total steps (overrides the config; with ``resume`` it may extend
      the run; pose_steps is scaled in proportion when it no longer fits).
    device: ``cpu``, ``cuda`` or ``auto``.  seed: overrides the config's seed.
    init: checkpoint (file or run directory) whose weights, mean shape and
      architecture start the run (fine-tuning, e.g. on an image-only dataset).
    stop_after: stop after this step as if interrupted (a checkpoint is written).
    log: callable(str) for messages (default: stderr).

    Raises :class:`TrainError`, :class:`~s3d_model.config.ConfigError` or
    :class:`~s3d_model.data.DataError` (all ValueError) for unusable input.
    """
    from tqdm import tqdm

    log = log or (lambda msg: print(msg, file=sys.stderr))
    rank, world = _distributed()
    dev = _resolve_device(device, int(os.environ.get("LOCAL_RANK", "0")))
    out_dir = Path(out_dir)
    ckpt_path = out_dir / CHECKPOINT

    # ---- configuration
    ckpt = None
    if resume:
        if not ckpt_path.is_file():
            raise TrainError(f"{out_dir}: no {CHECKPOINT} to resume from"
                             + ("" if out_dir.exists() else " (the directory does not exist)"))
        ckpt = load_checkpoint(ckpt_path)
        cfg = config_from_dict(ckpt["config"], origin=f"{ckpt_path} (config)")
        if config is not None:
            wanted = load_config(config)
            diff = _same_except(wanted, cfg)
            if diff:
                raise TrainError(f"{out_dir} was started with another config (differs in "
                                 f"{', '.join(diff)}); resume without --config or use a new --out")
        if seed is not None and seed != cfg.seed:
            raise TrainError(f"{out_dir} was started with seed {cfg.seed}; resume without --seed")
        if steps is not None:
            if steps < ckpt["step"]:
                raise TrainError(f"--steps {steps} is below the checkpoint's step {ckpt['step']}")
            cfg = cfg.replace(steps=steps)
        init = ckpt["meta"].get("init")
    else:
        if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())):
            raise TrainError(f"{out_dir} already exists and is not empty; add --resume to "
                             "continue that run, or choose another --out")
        cfg = load_config(config if config is not None else "cpu")
        if seed is not None:
            cfg = cfg.replace(seed=int(seed))
        if steps is not None:
            before = cfg.pose_steps
            cfg = _scaled_schedule(cfg, int(steps))
            if cfg.pose_steps != before and rank == 0:
                log(f"s3d-train: --steps {steps}: pose_steps {before} -> {cfg.pose_steps} "
                    "(scaled with the run)")

    # ---- dataset, mean shape, camera
    init_ckpt = None
    if init is not None and ckpt is None:
        init_ckpt = load_checkpoint(init)
        cfg = config_from_dict({**cfg.to_dict(), "model": init_ckpt["config"]["model"]},
                               origin="config with the --init checkpoint's [model]")
    source = ckpt or init_ckpt
    info = dataset_info(data_dir, require_meanshape=source is None)
    if ckpt is not None and info.manifest_sha256 != ckpt["meta"]["manifest_sha256"]:
        raise TrainError(f"{info.path}: the dataset changed since this run started (manifest "
                         "sha256 differs); start a new run")
    if source is not None:
        meanshape = source["model"]["meanshape"].cpu().numpy()
        el_range = tuple(source["meta"]["elevation_range"])
        distance = info.distance or source["meta"]["distance"]
        if info.meanshape is not None and info.meanshape.shape != meanshape.shape:
            raise TrainError(f"{info.path}: voxel size {info.meanshape.shape[0]} but the "
                             f"checkpoint's model makes {meanshape.shape[0]}^3 grids")
    else:
        meanshape = info.meanshape
        el_range = info.elevation_range or (0.0, 40.0)
        distance = info.distance
    if distance is None:
        raise TrainError(f"{info.path}: the manifest gives no camera distance "
                         "(spec.camera.distance); an image-only dataset needs --init CKPT")
    n = decoder_resolution(cfg.model)
    if meanshape.shape[0] != n:
        raise TrainError(f"{info.path}: the voxel size is {meanshape.shape[0]} but [model] "
                         f"decoder_channels (length {len(cfg.model.decoder_channels)}) makes "
                         f"{n}^3 grids; use {int(round(math.log2(meanshape.shape[0] / 4))) - 1} "
                         "decoder_channels entries")
    if info.image_size % cfg.data.silhouette_size:
        raise TrainError(f"[data] silhouette_size = {cfg.data.silhouette_size} does not divide "
                         f"the dataset's image size {info.image_size}")

    # ---- data
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed & 0xFFFFFFFF)
    random.seed(cfg.seed)
    t_load = time.time()
    train_set = load_views(info, "train", cfg.data.views_per_instance, cfg.seed)
    try:
        val_set = load_views(info, "val", cfg.data.val_views_per_instance, 0, cfg.data.val_models)
    except DataError as e:
        if "is empty" not in str(e):
            raise
        val_set = None
    if cfg.supervision == "voxels" and not (train_set.has_voxels and train_set.has_pose):
        raise TrainError(f"{info.path}: supervision = \"voxels\" needs a dataset with voxels "
                         "and cameras; this one has masks only")

    # ---- model, optimiser, state
    model = build_model(cfg.model, meanshape, el_range, info.image_size).to(dev)
    if init_ckpt is not None:
        model.load_state_dict(init_ckpt["model"])
    groups = model.param_groups()
    opt = torch.optim.Adam([{"params": groups["encoder"], "lr": cfg.lr_encoder},
                            {"params": groups["pose"], "lr": cfg.lr_pose},
                            {"params": groups["decoder"], "lr": cfg.lr_decoder}],
                           weight_decay=cfg.weight_decay)
    lambdas = _lr_lambdas(cfg)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambdas)
    sampler = EpochSampler(len(train_set), cfg.data.batch_size, cfg.seed)
    hist = History()
    step = 0
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        sched.load_state_dict(ckpt["scheduler"])
        for g, lam, base in zip(opt.param_groups, lambdas, sched.base_lrs):
            g["lr"] = base * lam(sched.last_epoch)
        sampler.load_state_dict(ckpt["sampler"])
        hist.load_state_dict(ckpt["history"])
        step = int(ckpt["step"])
        _set_rng_state(ckpt["rng"])

    meta = {"manifest_sha256": info.manifest_sha256, "dataset": str(info.path.resolve()),
            "category": info.category, "distance": float(distance),
            "elevation_range": [float(el_range[0]), float(el_range[1])],
            "image_size": info.image_size, "init": str(init) if init is not None else None,
            "versions": versions()}

    def save(at_step):
        if rank != 0:
            return
        _atomic_torch_save({
            "format": CHECKPOINT_FORMAT, "step": at_step, "config": cfg.to_dict(), "meta": meta,
            "model": model.state_dict(), "optimizer": opt.state_dict(),
            "scheduler": sched.state_dict(), "sampler": sampler.state_dict(),
            "history": hist.state_dict(), "rng": _rng_state(dev)}, ckpt_path)

    metrics_path = out_dir / METRICS
    if world > 1:  # every rank has checked --out before rank 0 writes into it
        import torch.distributed as dist
        dist.barrier()
    if rank == 0:
        out_dir.mkdir(parents=True, exist_ok=True)
        header = {"dataset": meta["dataset"], "category": info.category,
                  "manifest_sha256": info.manifest_sha256, "init": meta["init"] or "",
                  "device": str(dev), "world_size": world,
                  "started": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                  "versions": meta["versions"]}
        atomic_write_text(out_dir / CONFIG, to_toml(cfg, header))
        if ckpt is not None and metrics_path.exists():  # drop lines logged after the checkpoint
            keep = [ln for ln in metrics_path.read_text().splitlines()
                    if ln.strip() and json.loads(ln).get("step", 0) <= step]
            metrics_path.write_text("".join(ln + "\n" for ln in keep))
    tb = _tensorboard(out_dir) if rank == 0 else None

    n_params = sum(p.numel() for p in model.parameters())
    if rank == 0:
        log(f"s3d-train: {cfg.name} config, {n_params / 1e6:.2f} M parameters, {dev}; "
            f"{info.category}: {len(train_set)} train views of {len(train_set.model_ids)} models"
            + (f", {len(val_set)} val views of {len(val_set.model_ids)} models" if val_set
               else ", no val split")
            + f" (loaded in {time.time() - t_load:.1f} s)"
            + (f"; resuming at step {step}" if ckpt is not None else ""))
        if val_set is None:
            log("s3d-train: warning: the dataset has no val split; no validation")
        elif collapse_judged(cfg):
            log(f"s3d-train: note: {collapse_judged(cfg)}")

    loss_fn = voxel_loss if cfg.supervision == "voxels" else silhouette_loss
    use_amp = cfg.amp and dev.type == "cuda"

    def amp():
        return torch.autocast("cuda", dtype=torch.bfloat16, enabled=use_amp)

    model.train()
    status, last_val, loss_value = "finished", {}, None
    t0, step0 = time.time(), step
    bar = tqdm(total=cfg.steps, initial=step, disable=not progress or rank != 0,
               desc=f"s3d-train {cfg.name}", dynamic_ncols=True, file=sys.stderr)
    consistent = True
    try:
        while step < cfg.steps:
            stage = 1 if step < cfg.pose_steps else 2
            idx = sampler.next()
            if world > 1:
                idx = idx[rank::world]
            batch = train_set.batch(idx, dev, cfg.data.silhouette_size)
            with amp():
                loss, parts = loss_fn(model, batch, cfg, stage, distance)
            loss_value = float(loss.detach())
            if not math.isfinite(loss_value):
                raise TrainError(f"step {step + 1}: the loss is {loss_value}; lower the "
                                 "learning rates (the last checkpoint is kept)")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if world > 1:
                import torch.distributed as dist
                for p in model.parameters():
                    if p.grad is not None:
                        dist.all_reduce(p.grad)
                        p.grad /= world
            if cfg.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            lrs = [g["lr"] for g in opt.param_groups]
            consistent = False
            opt.step()
            sched.step()
            step += 1
            hist.loss_ema = loss_value if hist.loss_ema is None else 0.9 * hist.loss_ema + 0.1 * loss_value
            consistent = True

            record = None
            validate = val_set is not None and (step % cfg.val_every == 0 or step == cfg.steps)
            if step % cfg.log_every == 0 or step == cfg.steps or validate:
                elapsed = time.time() - t0
                az = parts.pop("azimuth")
                record = {"step": step, "loss": loss_value, "stage": stage, "lr": lrs[0],
                          "lr_pose": lrs[1], "lr_decoder": lrs[2], **parts,
                          "batch_az_spread_deg": M.circular_spread_deg(az.cpu()),
                          "elapsed_s": round(elapsed, 3),
                          "steps_per_s": round((step - step0) / max(elapsed, 1e-9), 4)}
            if validate:
                val = evaluate_views(model, val_set, cfg, distance, dev)
                last_val = val
                record.update({f"val_{k}": v for k, v in val.items()})
                new = check_collapse(hist, val, step, cfg)
                record["warnings"] = new
                if rank == 0:
                    for w in new:
                        bar.write(f"s3d-train: warning: {w}", file=sys.stderr)
                    validation_picture(model, val_set, distance,
                                       out_dir / "val" / f"step-{step:07d}.png", device=dev)
                if new and cfg.stop_on_collapse:
                    status = "collapsed"
            if record is not None and rank == 0:
                with open(metrics_path, "a") as f:
                    f.write(json.dumps(record) + "\n")
                if tb is not None:
                    for k, v in record.items():
                        if isinstance(v, (int, float)) and k != "step":
                            tb.add_scalar(k, v, step)
            bar.update(1)
            if step % cfg.log_every == 0 or validate:
                post = {"loss": f"{loss_value:.4f}", "stage": stage}
                if validate and "pose_err_deg" in last_val:
                    post["val_pose"] = f"{last_val['pose_err_deg']:.0f}"
                bar.set_postfix(post)
            stop_now = stop_after is not None and step >= stop_after
            if (step % cfg.checkpoint_every == 0 or step == cfg.steps or stop_now
                    or status == "collapsed"):
                save(step)
            if status == "collapsed":
                break
            if stop_now and step < cfg.steps:
                status = "stopped"
                break
    except KeyboardInterrupt:
        status = "interrupted"
        if consistent:
            save(step)
    finally:
        bar.close()
        if tb is not None:
            tb.close()

    elapsed = time.time() - t0
    summary = {"status": status, "step": step, "steps": cfg.steps, "config": cfg.name,
               "loss": loss_value, "loss_ema": hist.loss_ema, "val": last_val,
               "warnings": hist.warnings, "collapse_note": collapse_judged(cfg),
               "elapsed_s": round(elapsed, 2),
               "steps_per_s": round((step - step0) / max(elapsed, 1e-9), 4),
               "run_dir": str(out_dir), "device": str(dev)}
    if rank == 0:
        atomic_write_text(out_dir / "summary.json", json.dumps(summary, indent=1) + "\n")
    return summary
