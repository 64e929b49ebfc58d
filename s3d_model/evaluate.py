"""``s3d-eval``: the paper's evaluation protocol for trained runs.

For a run directory of ``s3d-train`` and a dataset of ``s3d-data render``:

1. Two views per instance (``views_per_instance``), drawn from (seed, model
   id) by :func:`s3d_model.data.choose_views`, of the **val** and of the
   evaluated (**test**) split; the network predicts occupancy and pose for
   each through its one inference path (:meth:`S3DNet.infer`: the run's
   test-time choice of hypothesis, and the other choices beside it).
2. The binarisation threshold is the best of a sweep on **val** and is then
   applied unchanged to test (:func:`s3d_model.metrics.threshold_on_val`).
   The mean-shape baseline (the dataset's ``meanshape.npy``, the train
   split's mean) gets its own threshold chosen the same way on val.
3. Pose: geodesic error of R, Med-Err and Acc pi/6; the floor beside it is
   the best constant pose, chosen on val.
4. Surfaces: the paper's (mean) symmetric Hausdorff distance between point
   clouds sampled on the marching-cubes surfaces: the prediction at the
   chosen threshold against the ground-truth voxels at 0.5; in normalised
   units (longest side 1) and, given the object size, in millimetres.

Output (``REPORT_DIR``)::

    report.json          numbers, run config, dataset hashes (see :func:`evaluate_run`)
    report.md            Tables 1 (shape) and 2 (viewpoint) laid out like the paper's
    predictions.npz      per test view: model_id, view, occupancy (M, N, N, N) float
                         before thresholding, azimuth, elevation, azimuth_gt,
                         elevation_gt (degrees), R, R_gt, iou, pose_err_deg, hausdorff
                         (and the fit's stretch, scale (M, 3), where it made one)
    predictions_val.npz  the same for the val views (the threshold's sweep)
    examples.png         input | prediction | ground truth, input view and +90 deg az
    azimuth_scatter.png  predicted vs true azimuth
    elevation_hist.png   predicted and true elevations
    pose_error_hist.png  geodesic errors

With several runs, each gets a sub-directory named after it and
``REPORT_DIR/report.{json,md}`` hold the combined tables.  The threshold
chosen on val also goes into each run, ``RUN_DIR/threshold.json``
(:func:`s3d_model.run.save_threshold`), wherever REPORT_DIR is: s3d-predict
reads it from there.
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import dataclass, replace
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from s3d_data.files import (DeviceError, atomic_write_npz, atomic_write_png, atomic_write_text,
                            resolve_device, staged_dir)

from . import metrics as E
from .config import ConfigError, load_config
from . import viz
from .data import (DataError, ViewSet, batches, crop_views, dataset_info, load_views,
                   resolve_dataset_dir)
from .network import S3DNet, reprojection_choice
from .projection import extrinsics, fit_silhouette_size, project_silhouette
from .run import CHECKPOINT, RunError, RunRecord, load_run, run_dir_of, save_threshold

REPORT_FORMAT = "s3d-eval-report/1"
N_EXAMPLES = 8


class EvalError(ValueError):
    """An evaluation that cannot run; the message says why."""


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, Path):
        return str(obj)
    return obj


# --------------------------------------------------------------------------- run + data

def open_run(run_dir, device="cpu"):
    """(checkpoint dict, run record, network in eval mode) of a run directory
    (or a checkpoint file); :class:`EvalError` with a one-line reason otherwise."""
    run_dir = Path(run_dir)
    if not run_dir.exists():
        raise EvalError(f"{run_dir}: no such run directory")
    if run_dir.is_dir() and not (run_dir / CHECKPOINT).is_file():
        raise EvalError(f"{run_dir}: no {CHECKPOINT}; is it a run directory of `s3d-train`?")
    try:
        return load_run(run_dir, device)
    except RunError as e:
        raise EvalError(str(e)) from None
    except (KeyError, RuntimeError, ValueError) as e:
        raise EvalError(f"{run_dir}: the checkpoint does not match this version of s3d_model "
                        f"({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from None


def device_of(name="auto"):
    """:func:`s3d_data.files.resolve_device`, its errors as :class:`EvalError`."""
    try:
        return resolve_device(name)
    except DeviceError as e:
        raise EvalError(str(e)) from None


def dataset_for_run(data_dir, category=None):
    """The dataset directory for a run: ``data_dir`` itself, or its
    sub-directory named after the run's category (``s3d-data render --out
    data`` writes ``data/<category>``), or its only dataset."""
    data_dir = Path(data_dir)
    if category and not (data_dir / "manifest.json").is_file() \
            and (data_dir / category / "manifest.json").is_file():
        return data_dir / category
    try:
        return resolve_dataset_dir(data_dir)
    except DataError as e:
        raise EvalError(str(e)) from None


EMPTY_FILL = 0.58
"""The crop fill where the run's mean shape has no cell above the level
(about what a rendered mug fills)."""


def expected_fill(model, K, distance, level=0.3):
    """How much of the image side the run's mean shape fills in a rendered
    view: the median over 12 azimuths (elevation mid-range) of the longest
    side of the silhouette's bounding box, over the image side."""
    ms = (model.meanshape.detach().cpu().float() > level).float()
    if not ms.any():
        return EMPTY_FILL
    lo, hi = (float(x) for x in model.elevation_range.cpu())
    az = torch.arange(0.0, 360.0, 30.0)
    R, t = extrinsics(az, torch.full_like(az, 0.5 * (lo + hi)), distance)
    size = model.image_size
    Kt = torch.as_tensor(K, dtype=torch.float32).expand(len(az), 3, 3)
    with torch.no_grad():
        sil = project_silhouette(ms.expand(len(az), -1, -1, -1), Kt, R.float(), t.float(), size,
                                 2 * ms.shape[0]).numpy()
    fr = []
    for s in sil:
        ys, xs = np.nonzero(s > 0.5)
        if len(ys):
            fr.append(max(ys.max() - ys.min() + 1, xs.max() - xs.min() + 1) / size)
    return float(np.median(fr)) if fr else EMPTY_FILL


def input_fill(model, record) -> float:
    """The fill a run frames a photo at (:func:`s3d_data.crop.crop_object`):
    its ``[data] crop_fill`` when it trained on crops, else how much of a
    rendered view its mean shape fills (:func:`expected_fill`)."""
    if record.config.data.crop_fill:
        return float(record.config.data.crop_fill)
    return expected_fill(model, record.camera.K(), record.camera.distance)


def input_intrinsics(model, record, fill) -> np.ndarray:
    """(3, 3) K for a photo cropped at ``fill``, whose camera is unknown: the
    run's rendered camera zoomed about the image centre by ``fill`` over what
    the mean shape fills in a rendered view, so the mean shape at the run's
    distance fills ``fill`` of the crop (as each cropped training view's own
    K' makes its object do).  The rendered K itself for a run that trained
    on views as rendered, cropped at its default fill."""
    K = np.array(record.camera.K(), dtype=np.float64)
    zoom = float(fill) / expected_fill(model, K, record.camera.distance)
    c = record.camera.image_size / 2.0
    K[0, 0] *= zoom
    K[1, 1] *= zoom
    K[0, 2] = K[1, 2] = c
    return K


def _crop(views, fill, camera):
    if views is None:
        return None
    try:
        return crop_views(views, fill, camera)
    except DataError as e:
        raise EvalError(f"cropping the views: {e}; evaluate without --crop") from None


def _load_split(info, split, views_per_instance, seed, required=True):
    try:
        return load_views(info, split, views_per_instance, seed)
    except DataError as e:
        if not required and "is empty" in str(e):
            return None
        raise EvalError(str(e)) from None


# --------------------------------------------------------------------------- inference

def predict_viewset(model, views, device, batch_size, distance, size, depth_samples,
                    bar=None):
    """The network's predictions for every view of a ViewSet (numpy), through
    :meth:`S3DNet.infer` with each view's mask and K (re-projection at
    ``size`` pixels, ``depth_samples`` per ray, camera ``distance``).

    Returns dict: ``model_id`` (M,) str, ``view`` (M,) int, ``occupancy``
    (M, N, N, N) float32 (before thresholding; with ``[model] fit_steps``
    the fitted V, and the network's own in ``occupancy_network``, its chosen
    hypothesis in ``R_network``; with ``fit_scale_lr`` its stretch (M, 3)
    along x, y, z in ``scale``), ``azimuth``, ``elevation``
    (M,) degrees and ``R`` (M, 3, 3) of the run's test-time choice,
    ``hyp_R`` (M, H, 3, 3) of all hypotheses, ``R_selector``, with more
    than one hypothesis ``R_silhouette`` (the re-projection of the run's
    ``pose_select_shape``), with a student head ``R_student``; with poses also
    ``azimuth_gt``, ``elevation_gt``,
    ``R_gt``; with voxels ``gt_index`` (M,) into ``views.voxels``.
    bar: a tqdm advanced by each batch's views, or None.
    """
    sil = reprojection_choice(model.cfg)
    acc = {k: [] for k in ("occupancy", "occupancy_network", "azimuth", "elevation", "R",
                           "R_network", "hyp_R", "R_selector", "R_silhouette", "R_student",
                           "scale")}
    model.eval()
    with torch.no_grad():
        for idx in batches(len(views), batch_size):
            out = model.infer(views.rgb[idx].to(device), views.mask[idx].to(device),
                              views.K[idx].to(device), distance, size, depth_samples,
                              choices=(sil,))
            chosen = out.pose()
            if bar is not None:
                bar.update(len(idx))
            acc["occupancy"].append(out.voxels.cpu().numpy().astype(np.float32))
            if out.network_voxels is not None:
                acc["occupancy_network"].append(out.network_voxels.cpu().numpy()
                                                .astype(np.float32))
                acc["R_network"].append(out.network_pose["R"].double().cpu().numpy())
            if out.fitted_scale is not None:
                acc["scale"].append(out.fitted_scale.cpu().numpy().astype(np.float32))
            acc["azimuth"].append(chosen["azimuth"].double().cpu().numpy())
            acc["elevation"].append(chosen["elevation"].double().cpu().numpy())
            acc["R"].append(chosen["R"].double().cpu().numpy())
            acc["hyp_R"].append(out.hypotheses["R"].double().cpu().numpy())
            acc["R_selector"].append(out.pose("selector")["R"].double().cpu().numpy())
            if out.hypotheses["azimuth"].shape[1] > 1:
                acc["R_silhouette"].append(out.pose(sil)["R"].double().cpu().numpy())
            if out.student is not None:
                acc["R_student"].append(out.student["R"].double().cpu().numpy())
    out = {k: np.concatenate(v) for k, v in acc.items() if v}
    out["model_id"] = np.array([views.model_ids[i] for i in views.model_index.tolist()])
    out["view"] = views.view.numpy().astype(np.int64)
    if views.has_pose:
        out["azimuth_gt"] = views.azimuth.double().numpy()
        out["elevation_gt"] = views.elevation.double().numpy()
        out["R_gt"] = views.R.double().numpy()
    if views.has_voxels:
        out["gt_index"] = views.model_index.numpy().astype(np.int64)
    return out


def _hausdorff_all(occ, gt_voxels, gt_index, threshold, n_points, gt_cache=None):
    """Per-view mean Hausdorff of occ[i] at ``threshold`` vs gt_voxels[gt_index[i]]."""
    gt_cache = {} if gt_cache is None else gt_cache
    out = np.empty(len(occ))
    for i, (grid, g) in enumerate(zip(occ, gt_index)):
        g = int(g)
        if g not in gt_cache:
            gt_cache[g] = E.surface_points(gt_voxels[g].astype(np.float32), 0.5, n_points,
                                           seed=2 * g + 1)
        pts = E.surface_points(grid, threshold, n_points, seed=2 * i)
        out[i] = E.mean_hausdorff(pts, gt_cache[g])
    return out


def _nanmean(x):
    x = np.asarray(x, np.float64)
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else math.nan


# --------------------------------------------------------------------------- one run, in steps

@dataclass
class Subject:
    """What one evaluation looks at: the run, its network and the data."""

    run_dir: Path
    ckpt: dict
    record: RunRecord
    model: S3DNet
    info: object
    """The dataset (:class:`s3d_model.data.DatasetInfo`)."""
    same_dataset: bool
    test: ViewSet
    val: ViewSet | None
    meanshape: np.ndarray
    meanshape_source: str
    distance: float
    device: object
    crop_fill: float | None = None
    """The fill every view was cropped at (:func:`s3d_model.data.crop_views`):
    with ``--crop``, or always for a run trained on crops; None as rendered."""
    pose_select_given: bool = False
    """The test-time pose choice came from ``--pose-select``, not the run."""
    fit_given: str | None = None
    """``s3d-eval --fit``'s config, where the test-time fit is not the run's own."""
    crop_camera: str | None = None
    """``"photo"`` (``--crop``: every view given the K ``s3d-predict``
    assumes for a photo, :func:`input_intrinsics`) or ``"cropped"`` (a run
    trained on crops, without ``--crop``: K mapped through each crop, exact);
    None as rendered."""


FIT_KEYS = ("fit_steps", "fit_prior", "fit_per_area", "fit_lr", "fit_starts",
            "fit_azimuth_starts", "fit_elevation_starts", "fit_screen_steps", "fit_rank",
            "fit_pose_lr",
            "fit_scale_lr", "fit_scale_prior", "fit_scale_prior_width", "fit_scale_axes",
            "fit_size", "fit_depth_samples", "fit_refine_steps",
            "fit_residual_size", "fit_residual_lr", "fit_residual_prior",
            "fit_warp_size", "fit_warp_lr", "fit_warp_prior", "fit_free_mirror")
"""The ``[model]`` keys of the test-time fit (``s3d-eval --fit``)."""


def fit_settings(model_cfg) -> dict:
    """The test-time fit's settings of a :class:`ModelConfig`, by FIT_KEYS."""
    return {k: getattr(model_cfg, k) for k in FIT_KEYS}


def _pose_select_keys(value, option):
    return {"pose_select": value}


def _fit_keys(value, option):
    """The test-time fit's keys of config ``value`` (``"none"``: no fit)."""
    if value == "none":
        return {"fit_steps": 0}
    try:
        model = load_config(value).model
    except ConfigError as e:
        raise EvalError(f"{option} {value}: {e}") from None
    return fit_settings(model)


def override_test_time(model, record, run_dir, pose_select=None, fit=None):
    """Give ``model`` (of ``record``, the run ``run_dir``) another test-time
    pose choice (``--pose-select``: a choice's name) or test-time fit
    (``--fit``: a preset or TOML file whose ``[model] fit_*`` keys are
    taken, or ``"none"``); None keeps the run's own.  Raises
    :class:`EvalError` where the result is not a valid config of the run."""
    for option, value, keys in (("--pose-select", pose_select, _pose_select_keys),
                                ("--fit", fit, _fit_keys)):
        if value is None:
            continue
        cfg = replace(model.cfg, **keys(value, option))
        try:
            record.config.replace(model=cfg).check()
        except ConfigError as e:
            raise EvalError(f"{option} {value} does not fit {run_dir}: {e}") from None
        if cfg.fit_free_mirror and record.mirror_plane is None:
            raise EvalError(f"{option} {value}: [model] fit_free_mirror = true needs the "
                            f"category's mirror plane, and {run_dir}'s run record has none")
        model.cfg = cfg


def open_subject(run_dir, data_dir, split, val_split, views_per_instance, seed, threshold,
                 device, log, crop=False, pose_select=None, fit=None) -> Subject:
    """Step 1, the checks: the run, its dataset and the views of both
    splits, or an :class:`EvalError` saying what does not fit.
    pose_select: the test-time pose choice instead of the run's ``[model]
    pose_select``; fit: the test-time fit of another config (a preset name or
    TOML file: its ``[model] fit_*`` keys) or ``"none"``, instead of the
    run's (None: the run's own for both)."""
    dev = device_of(device)
    ckpt, record, model = open_run(run_dir, dev)
    own_fit = fit_settings(model.cfg)
    override_test_time(model, record, run_dir, pose_select, fit)
    if fit is not None and fit_settings(model.cfg) == own_fit:
        fit = None  # the run's own fit under another name: its threshold goes with the run
    try:
        info = dataset_info(dataset_for_run(data_dir, record.category), require_meanshape=False)
    except DataError as e:
        raise EvalError(str(e)) from None
    if info.image_only:
        raise EvalError(f"{info.path}: an image-only dataset has no voxels or poses to "
                        "evaluate against")
    if info.image_size != model.image_size:
        raise EvalError(f"{info.path}: images are {info.image_size} px but the run's network "
                        f"takes {model.image_size} px")
    ms_model = model.meanshape.cpu().numpy()
    if info.meanshape is not None and info.meanshape.shape != ms_model.shape:
        raise EvalError(f"{info.path}: voxel size {info.meanshape.shape[0]} but the run's "
                        f"network makes {ms_model.shape[0]}^3 grids")
    same = info.manifest_sha256 == record.manifest_sha256
    if not same:
        log(f"s3d-eval: note: {info.path} is not the dataset {run_dir} was trained on "
            "(manifest sha256 differs)")
    if split == val_split and threshold is None:
        log(f"s3d-eval: warning: the threshold is chosen on {val_split} and reported on the "
            "same split; the IoU is optimistic")
    log(f"s3d-eval: {run_dir}: loading {split} and {val_split} views of {info.path}")
    test = _load_split(info, split, views_per_instance, seed)
    try:
        val = _load_split(info, val_split, views_per_instance, seed, required=threshold is None)
    except EvalError as e:
        if "is empty" in str(e):
            raise EvalError(f"{e}: the threshold is chosen on {val_split}; give another "
                            "--val-split, or fix it with --threshold") from None
        raise
    for name, vs in ((split, test), (val_split, val)):
        if vs is not None and not (vs.has_voxels and vs.has_pose):
            raise EvalError(f"{info.path}: the {name} split has no voxels or cameras")
    if info.meanshape is not None:
        meanshape, ms_source = info.meanshape, "dataset meanshape.npy"
    else:
        meanshape, ms_source = ms_model, "run checkpoint"
    fill = camera = None
    if crop:
        fill, camera = input_fill(model, record), "photo"
        log(f"s3d-eval: {run_dir}: every view cropped as s3d-predict crops a photo, at the "
            f"run's fill {fill:.3f}, with the K it assumes for a photo")
        K = torch.as_tensor(input_intrinsics(model, record, fill), dtype=torch.float32)
        test, val = (None if v is None else replace(v, K=K.expand(len(v), 3, 3).clone())
                     for v in (_crop(test, fill, "kept"), _crop(val, fill, "kept")))
    elif record.config.data.crop_fill:
        # The network never saw a view as rendered: crop as training did.
        fill, camera = record.config.data.crop_fill, "cropped"
        log(f"s3d-eval: {run_dir}: trained on crops; every view cropped at its fill {fill:.3f}, "
            "K mapped through the crop")
        test, val = _crop(test, fill, camera), _crop(val, fill, camera)
    return Subject(Path(run_dir), ckpt, record, model, info, same, test, val, meanshape,
                   ms_source, record.camera.distance, dev, fill,
                   pose_select_given=pose_select is not None,
                   fit_given=fit, crop_camera=camera)


def predictions(sub: Subject, batch_size=64, progress=False):
    """Step 2: the network's predictions of the test and the val views
    (``progress``: a bar over both, the test-time fit being most of an
    evaluation's time)."""
    n = len(sub.test) + (len(sub.val) if sub.val is not None else 0)
    fitting = " and fit" if sub.model.cfg.fit_steps else ""
    with tqdm(total=n, desc=f"s3d-eval: {sub.run_dir.name}: predict{fitting}", unit="view",
              disable=not progress, leave=False) as bar:
        args = dict(distance=sub.distance, size=sub.record.silhouette_size,
                    depth_samples=sub.record.depth_samples, bar=bar)
        P = predict_viewset(sub.model, sub.test, sub.device, batch_size, **args)
        PV = predict_viewset(sub.model, sub.val, sub.device, batch_size, **args) \
            if sub.val is not None else None
    return P, PV


def shape_numbers(sub: Subject, P, PV, threshold, thresholds, val_split) -> dict:
    """Step 3, shape: each threshold (the network's, the mean shape's)
    chosen on val and applied unchanged to test; IoUs per view into P / PV."""
    gt_of_test = sub.test.voxels.numpy()[P["gt_index"]]
    if PV is not None:
        gt_val = sub.val.voxels.numpy()[PV["gt_index"]]
        if threshold is None:
            th, sweep = E.choose_threshold(PV["occupancy"], gt_val, thresholds)
            source = val_split
        else:
            th, source = float(threshold), "fixed"
            sweep = E.iou_sweep(PV["occupancy"], gt_val, thresholds)
        ms_th, ms_sweep = E.choose_threshold(np.broadcast_to(sub.meanshape, gt_val.shape),
                                             gt_val, thresholds)
        if threshold is not None:
            ms_th = float(threshold)
        PV["iou"] = E.voxel_iou(PV["occupancy"], gt_val, th)
    else:
        th, sweep, source = float(threshold), {}, "fixed"
        ms_th, ms_sweep = float(threshold), {}
    P["iou"] = E.voxel_iou(P["occupancy"], gt_of_test, th)
    ms_iou = E.voxel_iou(np.broadcast_to(sub.meanshape, gt_of_test.shape), gt_of_test, ms_th)
    return {**_hull_numbers(sub, P, PV, thresholds, threshold), **_spread_numbers(sub, P, th),
        **_network_numbers(sub, P, PV, threshold, thresholds),
        "iou": float(np.mean(P["iou"])), "iou_threshold": float(th),
        "iou_threshold_source": source, "iou_sweep_val": sweep,
        # the test sweep for reference only: never a threshold's choice
        "iou_sweep_test_for_reference": E.iou_sweep(P["occupancy"], gt_of_test, thresholds),
        "iou_at_0.5": float(np.mean(E.voxel_iou(P["occupancy"], gt_of_test, 0.5))),
        "meanshape_iou": float(np.mean(ms_iou)), "meanshape_iou_threshold": float(ms_th),
        "meanshape_iou_sweep_val": ms_sweep,
    }


def _network_numbers(sub: Subject, P, PV, threshold, thresholds) -> dict:
    """With the test-time fit (``[model] fit_steps``): the network's own
    shape before it, scored as the fitted one (threshold chosen on val)."""
    source = f"--fit {sub.fit_given}" if sub.fit_given else "the run's config"
    if "occupancy_network" not in P:
        return {"fit_steps": 0, "fit_source": source}
    gt = sub.test.voxels.numpy()[P["gt_index"]]
    if threshold is None and PV is not None:
        th, _ = E.choose_threshold(PV["occupancy_network"],
                                   sub.val.voxels.numpy()[PV["gt_index"]], thresholds)
    else:
        th = float(threshold)
    first = _first_views(P)
    cfg = sub.model.cfg
    return {**fit_settings(cfg), "fit_source": source,
            "fit_px": fit_silhouette_size(cfg.fit_size, sub.record.silhouette_size,
                                          sub.model.image_size),
            "fit_scale_axes_used": sub.model.fit_scale_axes,
            "fit_scale_prior_used": sub.model.fit_scale_prior,
            "width_coupling": sub.model.width_coupling,
            "front_side_iou": sub.model.front_side_iou,
            "iou_network": float(np.mean(E.voxel_iou(P["occupancy_network"], gt, th))),
            "iou_network_threshold": float(th),
            "spread_iou_network": E.shape_spread(P["occupancy_network"][first] > th)}


def _first_views(P) -> list:
    """Index of the first view of each instance in P (instances in id order)."""
    first = {}
    for i, g in enumerate(P["gt_index"]):
        first.setdefault(int(g), i)
    return [first[g] for g in sorted(first)]


def _spread_numbers(sub: Subject, P, th) -> dict:
    """How alike the predictions are: the mean pairwise IoU of the test
    predictions at the threshold (one view per instance), beside the same of
    the true shapes (the mean shape alone would score 1.0)."""
    first = _first_views(P)
    return {"spread_iou": E.shape_spread(P["occupancy"][first] > th),
            "spread_iou_true": E.shape_spread(sub.test.voxels.numpy()),
            "spread_definition": "mean voxel IoU over all pairs of test instances (their first "
                                 "evaluated view's prediction at iou_threshold; the true voxels)"}


def _hull_numbers(sub: Subject, P, PV, thresholds, threshold) -> dict:
    """The single-view visual hull's IoU: the mean shape carved by each
    view's mask through the true camera (no network), at a threshold chosen
    on val as the network's is; not made of cropped views, whose masks the
    true camera no longer projects onto (``--crop``: a photo's assumed K)."""
    if sub.crop_camera == "photo":
        return {"visual_hull_iou": math.nan, "visual_hull_threshold": math.nan}

    def hull(views):
        return E.visual_hull(sub.meanshape, views.mask.numpy(), views.K.numpy(),
                             views.R.numpy(), views.t.numpy())

    gt_test = sub.test.voxels.numpy()[P["gt_index"]]
    test_hull = hull(sub.test)
    if PV is not None and threshold is None:
        th, _ = E.choose_threshold(hull(sub.val), sub.val.voxels.numpy()[PV["gt_index"]],
                                   thresholds)
    else:
        th = float(threshold)
    return {"visual_hull_iou": float(np.mean(E.voxel_iou(test_hull, gt_test, th))),
            "visual_hull_threshold": float(th)}


def _symmetry_numbers(sub: Subject, P) -> dict:
    """The symmetry-aware pose error: per test view the smallest geodesic
    error over the rotations the object's symmetries (its true voxels;
    rotations about the up axis, and the mirror about the category's plane)
    make equivalent to the true one; and the share of views whose object
    has a symmetry besides the identity."""
    plane = sub.info.mirror_plane
    voxels = sub.test.voxels.numpy()
    sets = {int(g): E.symmetry_set(voxels[int(g)], plane) for g in np.unique(P["gt_index"])}
    err = np.array([E.symmetric_rotation_error_deg(R, Rg, sets[int(g)], plane)
                    for R, Rg, g in zip(P["R"], P["R_gt"], P["gt_index"])])
    P["pose_err_sym_deg"] = err
    s = E.pose_summary(err)
    nontrivial = np.array([len(sets[int(g)]) > 1 for g in P["gt_index"]])
    return {"pose_sym_median_deg": s["median_deg"], "pose_sym_acc_pi6": s["acc_pi6"],
            "pose_symmetric_views_frac": float(nontrivial.mean()),
            "pose_sym_definition": f"min over the object's symmetries (voxel IoU >= "
                                   f"{E.SYMMETRY_MIN_IOU} after a rotation about +y by a multiple "
                                   f"of {E.SYMMETRY_STEP_DEG:g} deg, or after the mirror about "
                                   "the category's plane composed with one)",
            "mirror_plane": plane}


def _silhouette_numbers(sub: Subject, P) -> dict:
    """The silhouette-aware pose error: per test view the smallest geodesic
    error over the poses, rotated about the up axis, whose silhouette of the
    true object is the view's own (:func:`s3d_model.metrics.silhouette_equivalent_angles`:
    what one silhouette cannot resolve); and the share of views that have
    such a pose besides the true one.  Not for views cropped as photos,
    whose assumed K the true object does not project through."""
    if sub.crop_camera == "photo" or not sub.test.has_voxels:
        return {"pose_sil_median_deg": None, "pose_sil_acc_pi6": None,
                "pose_sil_ambiguous_views_frac": None}
    voxels, size = sub.test.voxels.numpy(), sub.test.mask.shape[-1]
    K, t = sub.test.K.numpy(), sub.test.t.numpy()
    err, ambiguous = [], []
    for i, (R, Rg, g) in enumerate(zip(P["R"], P["R_gt"], P["gt_index"])):
        angles = E.silhouette_equivalent_angles(voxels[int(g)], K[i], Rg, t[i], size)
        err.append(E.silhouette_rotation_error_deg(R, Rg, angles))
        ambiguous.append(len(angles) > 1)
    P["pose_err_sil_deg"] = np.array(err)
    s = E.pose_summary(P["pose_err_sil_deg"])
    return {"pose_sil_median_deg": s["median_deg"], "pose_sil_acc_pi6": s["acc_pi6"],
            "pose_sil_ambiguous_views_frac": float(np.mean(ambiguous)),
            "pose_sil_definition": f"min over the rotations about +y by a multiple of "
                                   f"{E.SYMMETRY_STEP_DEG:g} deg after which the true voxels' "
                                   f"silhouette through the view's camera keeps an IoU >= "
                                   f"{E.SYMMETRY_MIN_IOU} with the true pose's ({size} px)"}


def pose_numbers(sub: Subject, P, PV, split, val_split) -> dict:
    """Step 4, pose: the geodesic errors of the chosen hypothesis (per view
    into P / PV), of every test-time choice and of the best hypothesis, how
    the wrong ones are wrong, and the best constant pose chosen on val."""
    err = E.rotation_error_deg(P["R"], P["R_gt"])
    P["pose_err_deg"] = err
    pose = E.pose_summary(err)
    oracle = E.pose_summary(E.rotation_error_deg(P["hyp_R"], P["R_gt"][:, None]).min(1))
    el_range = tuple(float(x) for x in sub.model.elevation_range.cpu().tolist())
    const_src = PV if PV is not None else P
    c_az, c_el = E.best_constant_pose(const_src["R_gt"], el_range)
    const = E.pose_summary(E.rotation_error_deg(E.rotations(c_az, c_el)[None], P["R_gt"]))
    fails = E.pose_failures(err, P["azimuth"], P["azimuth_gt"])
    by = {"selector": E.pose_summary(E.rotation_error_deg(P["R_selector"], P["R_gt"]))}
    if "R_silhouette" in P:
        by["silhouette"] = E.pose_summary(E.rotation_error_deg(P["R_silhouette"], P["R_gt"]))
    if "R_student" in P:
        by["student"] = E.pose_summary(E.rotation_error_deg(P["R_student"], P["R_gt"]))
    fit = {}
    if "R_network" in P:  # the chosen hypothesis before the test-time fit
        net = E.pose_summary(E.rotation_error_deg(P["R_network"], P["R_gt"]))
        fit = {"pose_median_deg_network": net["median_deg"],
               "pose_acc_pi6_network": net["acc_pi6"]}
    if PV is not None:
        PV["pose_err_deg"] = E.rotation_error_deg(PV["R"], PV["R_gt"])
    return {
        "pose_median_deg": pose["median_deg"], "pose_acc_pi6": pose["acc_pi6"],
        "pose_mean_deg": pose["mean_deg"],
        "azimuth_median_deg": float(np.median(E.azimuth_error_deg(P["azimuth"],
                                                                  P["azimuth_gt"]))),
        "pose_oracle_median_deg": oracle["median_deg"], "pose_oracle_acc_pi6": oracle["acc_pi6"],
        "pose_select": sub.model.cfg.pose_select,
        "pose_select_source": "--pose-select" if sub.pose_select_given else "the run's config",
        "pose_median_deg_by_choice": {k: v["median_deg"] for k, v in by.items()},
        "pose_acc_pi6_by_choice": {k: v["acc_pi6"] for k, v in by.items()},
        "pose_wrong_frac": fails["wrong"], "pose_mirror_frac": fails["mirror"],
        "pose_flip_frac": fails["flip"],
        "constant_pose": {"azimuth_deg": c_az, "elevation_deg": c_el,
                          "chosen_on": val_split if PV is not None else split},
        "constant_pose_median_deg": const["median_deg"],
        "constant_pose_acc_pi6": const["acc_pi6"],
        **fit, **_symmetry_numbers(sub, P), **_silhouette_numbers(sub, P),
    }, el_range


def surface_numbers(sub: Subject, P, th, ms_th, n_points, size_m) -> dict:
    """Step 5, surfaces: the mean symmetric Hausdorff distance of the
    prediction (per view into P) and of the mean shape, and the floor of two
    samplings of the same true surface."""
    gt_test = sub.test.voxels.numpy()
    ms = sub.meanshape
    cache = {}
    hd = _hausdorff_all(P["occupancy"], gt_test, P["gt_index"], th, n_points, cache)
    P["hausdorff"] = hd
    ms_hd = _hausdorff_all(np.broadcast_to(ms, (len(gt_test),) + ms.shape), gt_test,
                           np.arange(len(gt_test)), ms_th, n_points, cache)
    floor = [E.mean_hausdorff(cache[g], E.surface_points(gt_test[g].astype(np.float32), 0.5,
                                                         n_points, seed=10_000_019 + g))
             for g in range(len(gt_test))]
    scale_mm = 1000.0 * float(size_m) if size_m else None
    return {
        "hausdorff": _nanmean(hd), "hausdorff_empty": int(np.sum(~np.isfinite(hd))),
        "meanshape_hausdorff": _nanmean(ms_hd),
        "hausdorff_definition": "(mean_a min_b |a-b| + mean_b min_a |a-b|) / 2 of "
                                f"{n_points} points sampled by area on marching-cubes "
                                "surfaces (prediction at iou_threshold, ground truth at 0.5), "
                                "normalised object units (longest side 1)",
        "hausdorff_points": int(n_points),
        "hausdorff_sampling_floor": _nanmean(floor),
        "size_m": float(size_m) if size_m else None,
        "hausdorff_mm": _nanmean(hd) * scale_mm if scale_mm else None,
        "meanshape_hausdorff_mm": _nanmean(ms_hd) * scale_mm if scale_mm else None,
    }


def report_head(sub: Subject, P, PV, split, val_split, views_per_instance, seed) -> dict:
    """Step 6, the report's first part: what was evaluated, on what."""
    record, info = sub.record, sub.info
    return {
        "format": REPORT_FORMAT,
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "run": {"dir": str(sub.run_dir.resolve()), "step": int(sub.ckpt["step"]),
                "config_name": record.config.name, "supervision": record.config.supervision,
                "train_dataset": record.dataset,
                "train_dataset_sha256": record.manifest_sha256,
                "category": record.category, "versions": record.versions},
        "config": record.config.to_dict(),
        "dataset": {"path": str(info.path.resolve()), "category": info.category,
                    "manifest_sha256": info.manifest_sha256, "same_as_training": sub.same_dataset,
                    "meanshape": sub.meanshape_source},
        "dataset_sha256": info.manifest_sha256,
        "category": info.category,
        "split": split, "val_split": val_split if PV is not None else None,
        "views_per_instance": int(views_per_instance), "seed": int(seed),
        "view_selection": "s3d_model.data.choose_views(seed, model id)",
        "input": ("as rendered" if sub.crop_fill is None else
                  f"cropped as photos (s3d_data.crop, fill {sub.crop_fill:.3f}, K "
                  + ("as s3d-predict assumes for a photo)" if sub.crop_camera == "photo"
                     else "mapped through each crop)")),
        "crop_fill": sub.crop_fill,
        "crop_camera": sub.crop_camera,
        "n_instances": len(sub.test.model_ids), "n_views": int(len(P["iou"])),
        "n_val_instances": len(sub.val.model_ids) if sub.val is not None else 0,
        "n_val_views": int(len(PV["iou"])) if PV is not None else 0,
    }


def evaluate_run(run_dir, data_dir, *, split="test", val_split="val", views_per_instance=2,
                 seed=0, size_m=None, device="auto", threshold=None,
                 thresholds=E.DEFAULT_THRESHOLDS, n_points=E.DEFAULT_POINTS, batch_size=64,
                 crop=False, pose_select=None, fit=None, log=None, progress=False):
    """Evaluate one run; returns (report dict, predictions, val predictions or None, extras).

    The report (``report.json``) holds at least ``iou``, ``iou_threshold``,
    ``meanshape_iou``, ``pose_median_deg``, ``pose_acc_pi6``, ``hausdorff``,
    ``n_instances``, ``n_views``, the run's ``config`` and the dataset's
    manifest sha256 (``dataset.manifest_sha256``).
    threshold: fix the threshold instead of choosing it on val (recorded
      as ``iou_threshold_source = "fixed"``).
    crop: crop every view as a photo (:func:`s3d_model.data.crop_views` at the run's fill),
      the way ``s3d-predict`` feeds photos to the network.
    pose_select: the test-time pose choice instead of the run's (``selector``,
      ``silhouette``, ``student``; recorded as ``pose_select_source``).
    fit: the test-time fit to the mask of another config (a preset or TOML
      file, its ``[model] fit_*`` keys) or ``"none"``, instead of the run's
      (recorded as ``fit_source``; the network's own answer beside, as
      ``iou_network`` and ``pose_median_deg_network``).
    progress: a progress bar over the views' predictions (stderr).
    """
    log = log or (lambda msg: None)
    t0 = time.time()
    sub = open_subject(run_dir, data_dir, split, val_split, views_per_instance, seed, threshold,
                       device, log, crop, pose_select, fit)
    P, PV = predictions(sub, batch_size, progress)
    shape = shape_numbers(sub, P, PV, threshold, thresholds, val_split)
    pose, el_range = pose_numbers(sub, P, PV, split, val_split)
    log(f"s3d-eval: {run_dir}: surface distances of {len(P['iou'])} views")
    surfaces = surface_numbers(sub, P, shape["iou_threshold"], shape["meanshape_iou_threshold"],
                               n_points, size_m)
    report = {**report_head(sub, P, PV, split, val_split, views_per_instance, seed),
              **shape, **pose, **surfaces,
              "device": str(sub.device), "elapsed_s": round(time.time() - t0, 2)}
    extras = {"test_views": sub.test, "meanshape": sub.meanshape, "el_range": el_range,
              "distance": sub.distance}
    return report, P, PV, extras


# --------------------------------------------------------------------------- output

_NPZ_KEYS = ("model_id", "view", "occupancy", "azimuth", "elevation", "azimuth_gt",
             "elevation_gt", "R", "R_gt", "iou", "pose_err_deg", "pose_err_sym_deg", "pose_err_sil_deg",
             "hausdorff", "scale")


def save_predictions(path, P, threshold):
    arrays = {k: P[k] for k in _NPZ_KEYS if k in P}
    arrays["model_id"] = np.asarray(arrays["model_id"], dtype=str)
    arrays["occupancy"] = np.asarray(arrays["occupancy"], dtype=np.float32)
    arrays["threshold"] = np.float64(threshold)
    atomic_write_npz(path, **arrays)


def _example_rows(P, views, threshold, n=N_EXAMPLES):
    """Rows for the picture: the first view of up to ``n`` instances spread
    over the (id-sorted) test instances."""
    order = _first_views(P)
    if len(order) > n:
        order = [order[int(round(k * (len(order) - 1) / (n - 1)))] for k in range(n)]
    rows = []
    voxels = views.voxels.numpy()
    for i in order:
        R = P["R_gt"][i]
        R_other = E.rotations(P["azimuth_gt"][i] + 90.0, P["elevation_gt"][i])
        t = views.t[i].double().numpy()
        rows.append({"rgb": views.rgb[i].numpy(), "K": views.K[i].double().numpy(), "R": R,
                     "t": t, "R_other": R_other,
                     "pred": E.surface_mesh(P["occupancy"][i], threshold),
                     "gt": E.surface_mesh(voxels[P["gt_index"][i]].astype(np.float32), 0.5),
                     "label": f"{P['model_id'][i]} v{int(P['view'][i]):02d}\n"
                              f"IoU {P['iou'][i]:.2f}\npose {P['pose_err_deg'][i]:.0f} deg"})
    return rows


def write_pictures(out_dir, report, P, extras):
    """The report's PNGs; returns what drew the surfaces (viz.renderer_name)."""
    out_dir = Path(out_dir)
    rows = _example_rows(P, extras["test_views"], report["iou_threshold"])
    title = (f"{report['category']} {report['split']}: input | prediction (threshold "
             f"{report['iou_threshold']:g}) | ground truth; surfaces from the input view "
             "and +90 deg")
    atomic_write_png(out_dir / "examples.png", viz.prediction_grid(rows, title=title))
    atomic_write_png(out_dir / "azimuth_scatter.png",
                     viz.azimuth_scatter(P["azimuth"], P["azimuth_gt"]))
    atomic_write_png(out_dir / "elevation_hist.png",
                     viz.elevation_histogram(P["elevation"], P["elevation_gt"], extras["el_range"]))
    atomic_write_png(out_dir / "pose_error_hist.png", viz.error_histogram(P["pose_err_deg"]))
    return viz.renderer_name()


# --------------------------------------------------------------------------- markdown

def _f(x, digits=3):
    return "—" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{digits}f}"


def _columns(reports):
    """Datasets as table columns: [(key, label)], key = manifest sha."""
    cols, seen = [], {}
    for r in reports:
        key = r["dataset_sha256"]
        if key in dict(cols):
            continue
        cat = r["category"]
        seen[cat] = seen.get(cat, 0) + 1
        cols.append((key, cat if seen[cat] == 1 else f"{cat} ({seen[cat]})"))
    return cols


def _row(label, cols, values):
    """values: {column key: str}; the mean over the filled numeric columns."""
    return "| " + " | ".join([label] + [values.get(k, "—") for k, _ in cols]) + " |"


def _mean_of(values):
    v = [x for x in values if x is not None and math.isfinite(x)]
    return sum(v) / len(v) if v else None


def _method(r):
    sup = {"silhouette": "silhouettes", "voxels": "3D supervision"}.get(r["run"]["supervision"],
                                                                         r["run"]["supervision"])
    fit = ""
    if r.get("fit_steps"):
        more = (f", {r['fit_refine_steps']} more at {r.get('fit_px') or r.get('fit_size')} px"
                if r.get("fit_refine_steps") else "")
        fit = f", fitted to the mask ({r['fit_steps']} steps{more})"
    return f"{r.get('label', Path(r['run']['dir']).name)} ({sup}, {r['run']['config_name']}, " \
           f"step {r['run']['step']}{fit})"


def _value_table(cols, rows_spec, digits=3):
    """A table of rows_spec [(label, {column key: value})], a Mean column
    when there are several columns."""
    multi = len(cols) > 1
    out = ["| Method | " + " | ".join(lab for _, lab in cols) + (" | Mean |" if multi else " |"),
           "|---" * (len(cols) + 1 + (1 if multi else 0)) + "|"]
    for label, per_col in rows_spec:
        line = _row(label, cols, {k: _f(v, digits) for k, v in per_col.items()})
        if multi:
            line += f" {_f(_mean_of(per_col.values()), digits)} |"
        out.append(line)
    return out


def _shape_tables(reports, cols, first):
    split = reports[0]["split"]
    lines = [f"### Table 1: 3D shape, mean voxel IoU ↑ ({split} split; each threshold "
             "chosen on val)", ""]
    spec = [("Mean shape", {k: r["meanshape_iou"] for k, r in first.items()}),
            ("Single-view visual hull (mean shape carved by the mask through the true "
             "camera; no network)", {k: r["visual_hull_iou"] for k, r in first.items()})]
    spec += [(_method(r), {r["dataset_sha256"]: r["iou"]}) for r in reports]
    lines += _value_table(cols, spec)
    thr = ", ".join(f"{r.get('label')}: {r['iou_threshold']:g}" for r in reports)
    ms_thr = ", ".join(f"{lab}: {first[k]['meanshape_iou_threshold']:g}" for k, lab in cols)
    lines += ["", f"Thresholds ({reports[0]['iou_threshold_source']}): {thr}; mean shape "
                  f"{ms_thr}.", ""]
    has_mm = all(r.get("hausdorff_mm") is not None for r in reports)
    unit = "mm" if has_mm else "normalised units, longest side = 1"
    key, ms_key = ("hausdorff_mm", "meanshape_hausdorff_mm") if has_mm else \
        ("hausdorff", "meanshape_hausdorff")
    lines += [f"### Table 1b: surface distance, symmetric mean Hausdorff ↓ ({unit})", ""]
    spec = [("Mean shape", {k: r[ms_key] for k, r in first.items()})]
    spec += [(_method(r), {r["dataset_sha256"]: r[key]}) for r in reports]
    lines += _value_table(cols, spec, 2 if has_mm else 4)
    lines += ["", "### Table 1c: spread of the shapes, mean pairwise voxel IoU of the test "
                  "instances (1.0: the same shape for every input)", ""]
    spec = [("True shapes", {k: r["spread_iou_true"] for k, r in first.items()}),
            ("Mean shape", {k: 1.0 for k in first})]
    spec += [(_method(r), {r["dataset_sha256"]: r["spread_iou"]}) for r in reports]
    lines += _value_table(cols, spec)
    if has_mm:
        sizes = ", ".join(f"{lab}: {first[k]['size_m']:g} m" for k, lab in cols)
        lines.append("")
        lines.append(f"Object sizes (longest side): {sizes}; in normalised units: "
                     + ", ".join(f"{r.get('label')}: {_f(r['hausdorff'], 4)}" for r in reports)
                     + ".")
    lines.append("")
    return lines


def _pose_table(reports, cols, first):
    """Table 2: pose, two columns per category."""
    multi = len(cols) > 1
    head = "| Method | " + " | ".join(f"{lab} Med-Err ↓ | {lab} Acc π/6 ↑" for _, lab in cols)
    head += (" | Mean Med-Err | Mean Acc π/6 |" if multi else " |")
    sep = "|---" * (2 * len(cols) + 1 + (2 if multi else 0)) + "|"
    lines = [f"### Table 2: viewpoint ({reports[0]['split']} split; geodesic error of R, "
             "degrees)", "", head, sep]

    def pose_row(label, per_col):
        cells = []
        for k, _ in cols:
            if k in per_col:
                med, acc = per_col[k]
                cells += [_f(med, 1), _f(acc, 2)]
            else:
                cells += ["—", "—"]
        line = "| " + " | ".join([label] + cells) + " |"
        if multi:
            line += (f" {_f(_mean_of([v[0] for v in per_col.values()]), 1)} |"
                     f" {_f(_mean_of([v[1] for v in per_col.values()]), 2)} |")
        return line

    lines.append(pose_row("Constant pose (best on val)",
                          {k: (r["constant_pose_median_deg"], r["constant_pose_acc_pi6"])
                           for k, r in first.items()}))
    for r in reports:
        lines.append(pose_row(_method(r), {r["dataset_sha256"]: (r["pose_median_deg"],
                                                                 r["pose_acc_pi6"])}))

    def aware_table(title, over, rows, key):
        """A pose table of ``rows`` by ``pose_<key>_median_deg`` / ``_acc_pi6``."""
        return ([f"### {title} ({reports[0]['split']} split; the smallest geodesic error "
                 f"over {over})", "", head, sep]
                + [pose_row(_method(r), {r["dataset_sha256"]: (r[f"pose_{key}_median_deg"],
                                                               r[f"pose_{key}_acc_pi6"])})
                   for r in rows])

    lines += [""] + aware_table("Table 2b: viewpoint, symmetry-aware",
                                "the rotations the object's symmetries make equivalent",
                                reports, "sym")
    shares = ", ".join(f"{lab} {_f(100 * first[k]['pose_symmetric_views_frac'], 0)} % "
                       f"(mirror plane: {first[k]['mirror_plane'] or 'none'})" for k, lab in cols)
    lines += ["", f"Views whose object has a symmetry besides the identity: {shares} "
                  f"({first[cols[0][0]]['pose_sym_definition']}).", ""]
    sil = [r for r in reports if r.get("pose_sil_median_deg") is not None]
    if sil:
        lines += aware_table("Table 2c: viewpoint, silhouette-aware",
                             "the poses whose silhouette of the true object is the view's own",
                             sil, "sil")
        shares = ", ".join(f"{lab} {_f(100 * first[k]['pose_sil_ambiguous_views_frac'], 0)} %"
                           for k, lab in cols
                           if first[k].get("pose_sil_ambiguous_views_frac") is not None)
        lines += ["", f"Views with another pose of the same silhouette: {shares} "
                      f"({sil[0]['pose_sil_definition']}).", ""]
    return lines


def tables_markdown(reports):
    """Tables 1 (shape: IoU, surface distance) and 2 (viewpoint) of the
    paper's layout: methods as rows, categories as columns, and a mean."""
    cols = _columns(reports)
    first = {}
    for r in reports:
        first.setdefault(r["dataset_sha256"], r)
    return _shape_tables(reports, cols, first) + _pose_table(reports, cols, first)


def _fit_line(r) -> str:
    """details_markdown's line on the test-time fit of report ``r``."""
    pose = (f"the pose refined with it at {r['fit_pose_lr']:g}° a step"
            if r.get("fit_pose_lr") else "the pose held")
    pose += f", from the {r['fit_starts']} best hypotheses" if r.get("fit_starts", 1) > 1 \
        else ""
    if r.get("fit_azimuth_starts"):
        pose += f" and {r['fit_azimuth_starts']} azimuths evenly around the circle"
    if r.get("fit_elevation_starts"):
        pose += f" and {r['fit_elevation_starts']} elevations evenly over the range"
    if r.get("fit_azimuth_starts") or r.get("fit_elevation_starts"):
        if r.get("fit_screen_steps"):
            pose += (f" (each fitted {r['fit_screen_steps']} steps, the "
                     f"{r['fit_starts']} best then in full)")
    several = (r.get("fit_starts", 1) > 1 or r.get("fit_azimuth_starts")
               or r.get("fit_elevation_starts"))
    if several and r.get("fit_rank", "objective") == "misfit":
        pose += ", the starts ranked by their silhouette misfit alone (not the priors)"
    if r.get("fit_scale_lr"):
        used = r.get("fit_scale_axes_used", r.get("fit_scale_axes", "xyz"))
        axes = ("along each axis" if used == "xyz" else
                "in width (x and z together) and height")
        if r.get("fit_scale_axes") == "auto":
            wc, fs = r.get("width_coupling"), r.get("front_side_iou")
            axes += (f" (auto: the category's width coupling "
                     f"{'unmeasured' if wc is None else format(wc, '.2f')}"
                     + ("" if fs is None else f", front/side IoU {fs:.2f}") + ")")
        prior = r.get("fit_scale_prior_used", r.get(
            "fit_scale_prior_width" if used == "width" else "fit_scale_prior", r["fit_scale_prior"]))
        pose += (f", V stretched {axes} (step {r['fit_scale_lr']:g}, prior "
                 f"{prior:g} on the log scales)")
    if r.get("fit_residual_size"):
        g = r["fit_residual_size"]
        pose += (f", a free {g}×{g}×{g} residual beside the basis (step "
                 f"{r['fit_residual_lr']:g}, prior {r['fit_residual_prior']:g})")
    if r.get("fit_warp_size"):
        g = r["fit_warp_size"]
        pose += (f", V warped by a {g}×{g}×{g} lattice of displacements (step "
                 f"{r['fit_warp_lr']:g}, prior {r['fit_warp_prior']:g})")
    if r.get("fit_free_mirror") and (r.get("fit_residual_size") or r.get("fit_warp_size")):
        pose += ", the free parts symmetric about the category's mirror plane"
    if r.get("fit_size") or r.get("fit_depth_samples"):
        fine = (f"silhouettes at {r.get('fit_px') or r.get('fit_size') or 'the run’s'} px and "
                f"{r.get('fit_depth_samples') or 'the run’s'} samples a ray")
        pose += (f", then {r['fit_refine_steps']} steps more with {fine}"
                 if r.get("fit_refine_steps") else f", {fine}")
    return (f"- Test-time fit to each input's mask from the network's answer "
            f"({r['fit_steps']} Adam steps, step size {r['fit_lr']:g}, prior "
            f"{r['fit_prior']:g}{' per unit of mask area' if r.get('fit_per_area') else ''}"
            f", {pose}; {r['fit_source']}): the network alone "
            f"scores IoU {r['iou_network']:.3f} (threshold "
            f"{r['iou_network_threshold']:g}), spread {r['spread_iou_network']:.3f}, "
            f"pose Med-Err {_f(r['pose_median_deg_network'], 1)}° / Acc π/6 "
            f"{_f(r['pose_acc_pi6_network'], 2)}.")


def details_markdown(r):
    """The protocol and the numbers behind Tables 1 and 2 for one run."""
    L = [f"### {r.get('label')}: details", ""]
    L.append(f"- Run: `{r['run']['dir']}` (config `{r['run']['config_name']}`, "
             f"supervision {r['run']['supervision']}, step {r['run']['step']}).")
    same = "the training dataset" if r["dataset"]["same_as_training"] else \
        "**not** the dataset the run was trained on"
    L.append(f"- Data: `{r['dataset']['path']}` ({same}), manifest sha256 "
             f"`{r['dataset_sha256'][:16]}…`; {r['split']}: {r['n_instances']} instances, "
             f"{r['n_views']} views; {r['val_split']}: {r['n_val_instances']} instances, "
             f"{r['n_val_views']} views; {r['views_per_instance']} views per instance drawn "
             f"with seed {r['seed']}.")
    if r.get("crop_fill") is not None:
        why = ("no visual hull: the true camera does not project onto a crop"
               if r.get("crop_camera", "photo") == "photo" else
               "the run trained on crops, so it is evaluated on crops")
        L.append(f"- Input: {r['input']}: every view cropped by its mask as s3d-predict crops "
                 f"a photo ({why}).")
    sweep = r["iou_sweep_val"]
    if sweep:
        L.append(f"- Threshold: {r['iou_threshold']:g}, chosen on {r['iou_threshold_source']} "
                 f"(val IoU {sweep.get(r['iou_threshold'], sweep.get(str(r['iou_threshold']), float('nan'))):.3f}); "
                 f"the mean shape's: {r['meanshape_iou_threshold']:g}. At 0.5 the {r['split']} "
                 f"IoU would be {r['iou_at_0.5']:.3f}.")
        L.append("")
        ths = list(sweep)
        show = [t for t in ths if round(float(t) * 20) % 2 == 0 or float(t) == r["iou_threshold"]]
        L.append("  | threshold | " + " | ".join(f"{float(t):g}" for t in show) + " |")
        L.append("  |" + "---|" * (len(show) + 1))
        L.append("  | val IoU | " + " | ".join(f"{sweep[t]:.3f}" for t in show) + " |")
        ms = r["meanshape_iou_sweep_val"]
        L.append("  | mean shape val IoU | " + " | ".join(f"{ms[t]:.3f}" for t in show) + " |")
        L.append("")
    if r.get("fit_steps"):
        L.append(_fit_line(r))
    L.append(f"- Pose: Med-Err {_f(r['pose_median_deg'], 1)}°, Acc π/6 "
             f"{_f(r['pose_acc_pi6'], 2)}, mean {_f(r['pose_mean_deg'], 1)}°, azimuth "
             f"median error {_f(r['azimuth_median_deg'], 1)}°; best hypothesis (oracle) "
             f"{_f(r['pose_oracle_median_deg'], 1)}°; hypothesis chosen by "
             f"{r['pose_select']} (Med-Err / Acc π/6 by each way: "
             + ", ".join(f"{k} {_f(v, 1)}° / {_f(r.get('pose_acc_pi6_by_choice', {}).get(k), 2)}"
                         for k, v in r["pose_median_deg_by_choice"].items())
             + f"). Wrong (≥ 30°): {_f(100 * r['pose_wrong_frac'], 0)} % of views, of which "
             f"mirror az → −az {_f(100 * r['pose_mirror_frac'], 0)} %, front/back flip "
             f"{_f(100 * r['pose_flip_frac'], 0)} % (shares of all views). Constant pose "
             f"floor: az {r['constant_pose']['azimuth_deg']:g}°, el "
             f"{r['constant_pose']['elevation_deg']:g}° (chosen on "
             f"{r['constant_pose']['chosen_on']}).")
    if r.get("pose_sil_median_deg") is not None:
        L.append(f"- Pose an image cannot resolve: symmetry-aware Med-Err "
                 f"{_f(r['pose_sym_median_deg'], 1)}° / {_f(r['pose_sym_acc_pi6'], 2)} "
                 f"({_f(100 * r['pose_symmetric_views_frac'], 0)} % of views with a "
                 f"symmetry), silhouette-aware {_f(r['pose_sil_median_deg'], 1)}° / "
                 f"{_f(r['pose_sil_acc_pi6'], 2)} ({_f(100 * r['pose_sil_ambiguous_views_frac'], 0)}"
                 f" % of views with another pose of the same silhouette: "
                 f"{r['pose_sil_definition']}).")
    L.append(f"- Surfaces: {r['hausdorff_definition']}; views without a predicted surface "
             f"(left out of the mean): {r['hausdorff_empty']}; sampling floor (two samplings "
             f"of the same true surface): {_f(r['hausdorff_sampling_floor'], 4)}.")
    L.append(f"- Files: `predictions.npz`, `predictions_val.npz`, `examples.png`, "
             f"`azimuth_scatter.png`, `elevation_hist.png`, `pose_error_hist.png`"
             + (f" (surfaces drawn with {r['renderer']})" if r.get("renderer") else "") + ".")
    L.append(f"- Evaluated on {r['device']} in {r['elapsed_s']:.1f} s.")
    L.append("")
    return L


def report_markdown(reports, title=None):
    L = [f"# {title or 's3d-eval report'}", ""]
    views = sorted({r.get("views_per_instance", 2) for r in reports})
    plural = "s" if views != [1] else ""
    L.append(f"Protocol: {' or '.join(map(str, views))} test view{plural} per instance "
             "(seeded); the voxel threshold of every method is the best of a sweep on val, "
             "applied unchanged to the reported split; pose error "
             "arccos((tr(R_pred^T R_gt) − 1)/2); Acc π/6 = share under 30°; mean shape = the "
             "train split's mean grid.")
    L.append("")
    L += tables_markdown(reports)
    L.append("## Details")
    L.append("")
    for r in reports:
        L += details_markdown(r)
    return "\n".join(L).rstrip() + "\n"


# --------------------------------------------------------------------------- several runs

def _labels(run_dirs):
    labels = []
    for p in run_dirs:
        p = Path(p).resolve()
        name = p.name if p.name != "checkpoint.pt" else p.parent.name
        lab, k = name, 2
        while lab in labels:
            lab, k = f"{name}-{k}", k + 1
        labels.append(lab)
    return labels


def _pair(values, n, what):
    values = list(values or [])
    if not values:
        return [None] * n
    if len(values) == 1:
        return values * n
    if len(values) != n:
        raise EvalError(f"{len(values)} {what} values for {n} runs: give one, or one per run "
                        "(in the order of the runs)")
    return values


def _write_all(stage, results, single, split, pictures):
    for report, P, PV, extras in results:
        d = stage if single else stage / report["label"]
        save_predictions(d / "predictions.npz", P, report["iou_threshold"])
        if PV is not None:
            save_predictions(d / "predictions_val.npz", PV, report["iou_threshold"])
        if pictures:
            report["renderer"] = write_pictures(d, report, P, extras)
        if not single:
            atomic_write_text(d / "report.json", json.dumps(_jsonable(report), indent=1) + "\n")
            atomic_write_text(d / "report.md", report_markdown([report],
                                                               f"s3d-eval: {report['label']}"))
    reports = [r for r, *_ in results]
    if single:
        body = _jsonable(reports[0])
    else:
        keys = ("iou", "iou_threshold", "meanshape_iou", "pose_median_deg", "pose_acc_pi6",
                "hausdorff", "hausdorff_mm", "n_instances", "n_views")
        body = {"format": REPORT_FORMAT, "runs": _jsonable(reports),
                "table": [{"label": r["label"], "category": r["category"],
                           **{k: _jsonable(r.get(k)) for k in keys}} for r in reports],
                "mean": {k: _jsonable(_mean_of([r.get(k) for r in reports]))
                         for k in ("iou", "meanshape_iou", "pose_median_deg", "pose_acc_pi6",
                                   "hausdorff")}}
    atomic_write_text(stage / "report.json", json.dumps(body, indent=1) + "\n")
    title = f"s3d-eval: {', '.join(r['label'] for r in reports)} ({split} split)"
    atomic_write_text(stage / "report.md", report_markdown(reports, title))


def evaluate(run_dirs, data_dirs, out_dir=None, *, split="test", val_split="val",
             views_per_instance=2, seed=0, size_m=None, device="auto", threshold=None,
             n_points=E.DEFAULT_POINTS, pictures=True, crop=False, pose_select=None,
             fit=None, log=None, progress=False):
    """Evaluate runs and write the report(s); returns the list of reports.

    data_dirs: one dataset (or a directory of datasets, chosen by each run's
    category) for all runs, or one per run.  size_m: one value or one per
    run (object's longest side in metres, for millimetres).
    out_dir: REPORT_DIR (default ``RUN_DIR/eval`` for a single run).
    progress: a progress bar per run over its views' predictions.
    """
    log = log or (lambda msg: print(msg, file=sys.stderr))
    run_dirs = [Path(p) for p in run_dirs]
    if not run_dirs:
        raise EvalError("no run directory given")
    if out_dir is None:
        if len(run_dirs) > 1:
            raise EvalError("several runs need --out REPORT_DIR for the combined report")
        out_dir = run_dirs[0] / "eval"
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise EvalError(f"{out_dir}: exists and is not a directory")
    datas = _pair(data_dirs, len(run_dirs), "--data")
    if any(d is None for d in datas):
        raise EvalError("give the dataset with --data DATA_DIR")
    sizes = _pair(size_m, len(run_dirs), "--size-m")
    for s in sizes:
        if s is not None and not (s > 0 and math.isfinite(s)):
            raise EvalError(f"--size-m {s}: must be a positive number of metres")
    for r in run_dirs:  # fail on a missing run before minutes of work on the others
        if not r.exists():
            raise EvalError(f"{r}: no such run directory")
    labels = _labels(run_dirs)
    results = []
    for run, data, size, label in zip(run_dirs, datas, sizes, labels):
        report, P, PV, extras = evaluate_run(
            run, data, split=split, val_split=val_split, views_per_instance=views_per_instance,
            seed=seed, size_m=size, device=device, threshold=threshold, n_points=n_points,
            crop=crop, pose_select=pose_select, fit=fit, log=log, progress=progress)
        report["label"] = label
        results.append((report, P, PV, extras))
    single = len(results) == 1
    # An interrupted evaluation leaves no mix of old and new files in REPORT_DIR.
    with staged_dir(out_dir) as stage:
        _write_all(stage, results, single, split, pictures)
    for run, (report, *_) in zip(run_dirs, results):
        if report.get("fit_source", "the run's config") != "the run's config":
            # s3d-predict fits as the run's config says: this threshold is not its.
            log(f"s3d-eval: {run}: threshold.json left as it was ({report['fit_source']} is "
                "not the run's own test-time fit)")
        elif report["iou_threshold_source"] != "fixed":  # chosen on val: it goes with the run
            save_threshold(run_dir_of(run), report["iou_threshold"],
                           chosen_on=report["iou_threshold_source"],
                           dataset_sha256=report["dataset_sha256"],
                           report=str(out_dir.resolve()))
    return [r for r, *_ in results]
