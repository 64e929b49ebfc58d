"""The validation during training: metrics of the val views every
``val_every`` steps (:func:`validate`, or :func:`validate_run` of a saved
run on any split), the picture beside them, and the collapse checks that
read them.  The protocol that is reported is :mod:`s3d_model.evaluate`'s.

Note on the collapse checks: a single pose regressor trained through the
silhouette loss collapses to a near-constant answer (issue 7's experiments;
the remedy, several hypotheses, is in :mod:`s3d_model.trainer`'s note); the
checks warn when the predicted val azimuths stop spreading, or when the val
pose error rises while the training loss falls (the shape explaining the
silhouettes instead of the pose).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch

from s3d_data.files import atomic_write_png

from . import metrics as M
from .config import TrainConfig
from .data import ViewSet, batches, dataset_info, load_views
from .network import CHOICES, S3DNet
from .projection import camera_translation, project_silhouette, rotation_from_angles
from .run import load_run

FIXED_VIEW = (45.0, 25.0)
"""(azimuth, elevation) degrees of the validation picture's last column."""
VAL_BATCH = 64


@torch.no_grad()
def _batch_metrics(model: S3DNet, b, distance, size, samples, ths, baseline, acc):
    """Add one batch's per-view values to the lists of ``acc``."""
    # fit=False: validation follows what the network learns, and a fit per
    # validation would cost the training minutes.
    out = model.infer(b["rgb"], b["mask"], b["K"], distance, size, samples, choices=CHOICES,
                      fit=False)
    pose, V, sel = out.hypotheses, out.voxels, out.pose()
    n, m = pose["azimuth"].shape
    ms = model.meanshape.float().expand(n, -1, -1, -1)
    sil = project_silhouette(V, b["K"], sel["R"], camera_translation(n, distance, V.device),
                             size, samples)
    acc["sil_iou"].append(M.soft_iou(sil, b["mask"]))
    acc["az"].append(sel["azimuth"])
    if "R" in b:
        acc["az_true"].append(b["azimuth"])
        acc["pose_err"].append(M.rotation_error_deg(sel["R"], b["R"]))
        for choice, key in _CHOICE_KEYS.items():
            if choice != "student" or out.student is not None:
                acc[key].append(M.rotation_error_deg(out.pose(choice)["R"], b["R"]))
        all_err = M.rotation_error_deg(pose["R"].reshape(-1, 3, 3),
                                       b["R"].repeat_interleave(m, 0)).reshape(n, m)
        acc["oracle"].append(all_err.min(1).values)
        sil_gt = project_silhouette(V, b["K"], b["R"], b["t"], size, samples)
        acc["sil_gt"].append(M.soft_iou(sil_gt, b["mask"]))
        if baseline:
            sil_ms = project_silhouette(ms, b["K"], b["R"], b["t"], size, samples)
            acc["ms_sil"].append(M.soft_iou(sil_ms, b["mask"]))
    if "voxels" in b:
        acc["V"].append(torch.stack([M.voxel_iou(V, b["voxels"], th) for th in ths], 1))
        if baseline:
            acc["gt"].append(torch.stack([M.voxel_iou(ms, b["voxels"], th) for th in ths], 1))


_CHOICE_KEYS = {"selector": "sel_err", "silhouette": "silh_err",
                "silhouette_meanshape": "ms_err", "student": "student_err"}
"""The accumulator of each test-time choice's errors (:data:`CHOICES`)."""


def _pose_metrics(cat) -> dict:
    s = M.pose_summary(cat["pose_err"])
    out = dict(pose_err_deg=s["median_deg"], pose_acc_pi6=s["acc_pi6"])
    made = [(name, key) for name, key in _CHOICE_KEYS.items() if key in cat]
    for name, key in made:
        out[f"pose_{name}_err_deg"] = M.median(cat[key])
    for name, key in made:
        out[f"pose_{name}_acc_pi6"] = M.pose_summary(cat[key])["acc_pi6"]
    out["pose_oracle_deg"] = M.median(cat["oracle"])
    fails = M.pose_failures(cat["pose_err"], cat["az"], cat["az_true"])
    out.update({f"pose_{k}_frac": v for k, v in fails.items()})
    out["sil_iou_gtpose"] = float(cat["sil_gt"].mean())
    return out


def _shape_metrics(prefix, ious, ths, threshold) -> dict:
    sweep = dict(zip(ths, ious.double().mean(0).tolist()))
    best_th, best = M.best_threshold(sweep)
    return {prefix: sweep[float(threshold)], f"{prefix}_sweep": sweep,
            f"{prefix}_best_threshold": best_th, f"{prefix}_best": best}


@torch.no_grad()
def validate(model: S3DNet, views: ViewSet, cfg: TrainConfig, distance: float,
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
    (at ``threshold``), and per threshold of
    :data:`~s3d_model.metrics.VALIDATION_THRESHOLDS` ``iou_sweep`` /
    ``meanshape_iou_sweep`` (dicts) with the best of each (``iou_best``,
    ``iou_best_threshold``, ``meanshape_iou_best``, ...).
    """
    was_training = model.training
    model.eval()
    size, samples = cfg.data.silhouette_size, cfg.data.depth_samples
    acc = {k: [] for k in ("sil_iou", "az", "az_true", "pose_err", *_CHOICE_KEYS.values(),
                           "oracle", "sil_gt", "ms_sil", "V", "gt")}
    ths = tuple(sorted(set(M.VALIDATION_THRESHOLDS) | {float(threshold)}))
    for idx in batches(len(views), VAL_BATCH):
        _batch_metrics(model, views.batch(idx, device, size), distance, size, samples, ths,
                       baseline, acc)
    model.train(was_training)
    cat = {k: torch.cat(v).cpu() for k, v in acc.items() if v}
    out = {"sil_iou": float(cat["sil_iou"].mean()),
           "az_spread_deg": M.circular_spread_deg(cat["az"])}
    if "pose_err" in cat:
        out.update(_pose_metrics(cat))
        if views.azimuth is not None:
            out["true_az_spread_deg"] = M.circular_spread_deg(views.azimuth)
    if "ms_sil" in cat:
        out["meanshape_sil_iou"] = float(cat["ms_sil"].mean())
    if "V" in cat:
        out.update(_shape_metrics("iou", cat["V"], ths, threshold))
        if "gt" in cat:
            out.update(_shape_metrics("meanshape_iou", cat["gt"], ths, threshold))
    return out


def validate_run(run, split="val", views_per_instance=24, max_models=0, threshold=0.5,
                 device="cpu", data_dir=None, pose_select=None, pose_select_shape=None) -> dict:
    """:func:`validate` of a saved run (run directory or checkpoint file) on
    ``views_per_instance`` views (fixed from seed 0 and the model id) of every
    model of ``split`` (at most ``max_models``) of its dataset (or
    ``data_dir``), at the run's silhouette size; adds ``views``, ``models``,
    ``split`` and ``step``.  The 3D IoU is at ``threshold``; pick one on val
    (``iou_best_threshold``) and pass it for the test split.
    ``pose_select`` / ``pose_select_shape`` override the run's test-time
    choice (``[model]``; they do not change training)."""
    ckpt, record, model = load_run(run, device)
    change = {k: v for k, v in (("pose_select", pose_select),
                                ("pose_select_shape", pose_select_shape)) if v is not None}
    if change:
        model.cfg = model.cfg.replace(**change)
    info = dataset_info(data_dir or record.dataset, require_meanshape=False)
    views = load_views(info, split, views_per_instance, 0, max_models)
    out = validate(model, views, record.config, record.camera.distance, device,
                   threshold=threshold)
    out.update(views=len(views), models=len(views.model_ids), split=split,
               step=int(ckpt["step"]))
    return out


@torch.no_grad()
def validation_picture(model: S3DNet, views: ViewSet, distance: float, path: Path, n=8,
                       device="cpu"):
    """PNG grid, one row per val view: input | predicted silhouette (predicted
    pose) | mask | V projected from the fixed view FIXED_VIEW (2 N samples
    per ray for an N^3 grid)."""
    was_training = model.training
    model.eval()
    idx = torch.arange(min(n, len(views)))
    b = views.batch(idx, device)
    out = model(b["rgb"])
    H = b["mask"].shape[-1]
    V = out["voxels"].float()
    k = len(idx)
    samples = 2 * V.shape[-1]
    t = camera_translation(k, distance, V.device)
    sil = project_silhouette(V, b["K"], out["R"].float(), t, H, samples)
    R_fix = rotation_from_angles(torch.full((k,), FIXED_VIEW[0]), torch.full((k,), FIXED_VIEW[1]))
    fixed = project_silhouette(V, b["K"], R_fix.to(V.device), t, H, samples)
    model.train(was_training)

    def grey(x):
        return (x.clamp(0, 1)[..., None].expand(-1, -1, -1, 3) * 255).round().to(torch.uint8).cpu()

    rows = torch.cat([b["rgb"].cpu(), grey(sil), grey(b["mask"]), grey(fixed)], 2)  # (k, H, 4H, 3)
    atomic_write_png(path, rows.reshape(k * H, 4 * H, 3).numpy())


# --------------------------------------------------------------------------- collapse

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


def collapse_judged(cfg: TrainConfig) -> str | None:
    """None when the collapse checks can judge this run, else a note saying
    why not (the run, or its pose stage, is shorter than collapse_min_steps)."""
    if cfg.steps < cfg.collapse_min_steps:
        return (f"no collapse check: the run has {cfg.steps} steps and its pose stage "
                f"{cfg.pose_steps}, too few to judge one (collapse_min_steps = "
                f"{cfg.collapse_min_steps})")
    return None


def _pose_rise(hist: History, err, step: int, cfg: TrainConfig) -> list:
    if err is None or hist.loss_ema is None:
        return []
    if hist.best_pose is None or err < hist.best_pose:
        hist.best_pose, hist.best_pose_step, hist.loss_at_best = err, step, hist.loss_ema
    elif err > hist.best_pose + cfg.collapse_pose_rise_deg and hist.loss_ema < hist.loss_at_best:
        return [f"step {step}: pose collapse: the val median pose error rose from "
                f"{hist.best_pose:.1f} deg (step {hist.best_pose_step}) to {err:.1f} deg "
                f"while the training loss fell ({hist.loss_at_best:.4f} -> "
                f"{hist.loss_ema:.4f}): the shape is explaining the silhouettes "
                "instead of the pose"]
    return []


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
    found += _pose_rise(hist, val.get("pose_err_deg"), step, cfg)
    iou, ms_iou = val.get("iou"), val.get("meanshape_iou")
    if iou is not None and ms_iou is not None and step > cfg.pose_steps and iou < ms_iou - 0.02:
        found.append(f"step {step}: the val IoU {iou:.3f} is below the mean shape's {ms_iou:.3f}")
    hist.warnings.extend(found)
    return found
