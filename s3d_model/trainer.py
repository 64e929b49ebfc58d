"""Staged training (paper, "Training schedule") in named steps: the run's
configuration (:func:`resolve_config`), its data and their checks
(:func:`load_data`), the optimiser with one parameter group per part of the
network, addressed by name (:func:`make_optimiser`), and the loop
(:class:`Training`), with checkpoints, logs and exact resume.

Stage 1 (the first ``pose_steps`` steps) runs the decoder without
gradients, so only the encoder and the viewpoint head learn and the shape is
what the decoder gives (the mean shape for a fresh model); stage 2 trains
everything.  The losses are :mod:`s3d_model.losses` (one per supervision
type), the validation every ``val_every`` steps and the collapse checks
:mod:`s3d_model.validation`, the run directory :mod:`s3d_model.run`.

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
import random
import sys
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from s3d_data.files import DeviceError, atomic_file, atomic_write_text, package_versions
from s3d_data.files import resolve_device
from s3d_data.meanshape import align_extents, front_side_iou, shape_basis, width_coupling

from . import metrics as M
from .config import TrainConfig, load_config
from .data import (DataError, DatasetInfo, EpochSampler, ViewSet, crop_views, dataset_info,
                   load_views, stretch_draw)
from .losses import LOSSES
from .network import build_model, decoder_resolution
from .run import CHECKPOINT, CHECKPOINT_FORMAT, CONFIG, METRICS, SUMMARY, RunCamera, RunError
from .run import RunRecord, load_checkpoint
from .validation import History, check_collapse, collapse_judged, validate, validation_picture

RUN_PACKAGES = ("torch", "numpy", "s3d", "scipy", "pillow")
"""The packages whose versions a run records."""
LEARNING_RATES = {"encoder": "lr_encoder", "pose": "lr_pose", "decoder": "lr_decoder"}
"""The config field of each parameter group's rate (S3DNet.param_groups)."""


class TrainError(RunError):
    """A training run that cannot start or go on; the message says why."""


# --------------------------------------------------------------------------- configuration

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


def _resumed_config(out_dir: Path, config, steps, seed):
    """(config, checkpoint) of the run in ``out_dir`` that ``--resume`` continues."""
    ckpt_path = out_dir / CHECKPOINT
    if not ckpt_path.is_file():
        raise TrainError(f"{out_dir}: no {CHECKPOINT} to resume from"
                         + ("" if out_dir.exists() else " (the directory does not exist)"))
    ckpt = load_checkpoint(ckpt_path)
    cfg = ckpt["run"].config
    if config is not None:
        diff = _same_except(load_config(config), cfg)
        if diff:
            raise TrainError(f"{out_dir} was started with another config (differs in "
                             f"{', '.join(diff)}); resume without --config or use a new --out")
    if seed is not None and seed != cfg.seed:
        raise TrainError(f"{out_dir} was started with seed {cfg.seed}; resume without --seed")
    if steps is not None:
        if steps < ckpt["step"]:
            raise TrainError(f"--steps {steps} is below the checkpoint's step {ckpt['step']}")
        cfg = cfg.replace(steps=steps)
    return cfg, ckpt


def resolve_config(out_dir: Path, config=None, steps=None, resume=False, seed=None, init=None,
                   log=None):
    """(config, checkpoint to resume or None, checkpoint to start from or None).

    A new run takes ``config`` (default ``cpu``) with ``seed`` and ``steps``
    applied (pose_steps scaled in proportion when it no longer fits) and,
    with ``init``, the init checkpoint's ``[model]``; a resumed run takes its
    checkpoint's config (``config``, if given, must match it; ``steps`` may
    extend it) and its init.
    """
    if resume:
        cfg, ckpt = _resumed_config(out_dir, config, steps, seed)
        return cfg, ckpt, None
    if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())):
        raise TrainError(f"{out_dir} already exists and is not empty; add --resume to "
                         "continue that run, or choose another --out")
    cfg = load_config(config if config is not None else "cpu")
    if seed is not None:
        cfg = cfg.replace(seed=int(seed))
    if steps is not None:
        before = cfg.pose_steps
        cfg = _scaled_schedule(cfg, int(steps))
        if cfg.pose_steps != before and log is not None:
            log(f"s3d-train: --steps {steps}: pose_steps {before} -> {cfg.pose_steps} "
                "(scaled with the run)")
    init_ckpt = None
    if init is not None:
        init_ckpt = load_checkpoint(init)
        cfg = cfg.replace(model=init_ckpt["run"].config.model)
    return cfg, None, init_ckpt


# --------------------------------------------------------------------------- data

@dataclass
class RunData:
    """What a run trains on: the dataset, its views, the mean shape and the camera."""

    info: DatasetInfo
    train: ViewSet
    val: ViewSet | None
    meanshape: np.ndarray
    """(N, N, N) float32: the dataset's (the aligned template with ``[model]
    template = "aligned"``), or the checkpoint's that the run continues."""
    camera: RunCamera
    basis: np.ndarray
    """(K, N, N, N) float32 shape basis (``[model] basis_size``; K = 0 without)."""
    mirror_plane: str | None
    """The category's mirror plane (``[model] mirror``)."""
    width_coupling: float | None
    """How far the category's depth follows its width (``[model]
    fit_scale_axes = "auto"``): of the train split's voxels, or the
    checkpoint's that the run continues; None without voxels."""
    front_side_iou: float | None
    """How alike the category looks from the front and the side (``auto``
    too), of the same voxels or checkpoint; None without them."""


def _camera_and_shape(info: DatasetInfo, source):
    """(mean shape, camera as a dict) of a run: the dataset's, or the mean
    shape and pose range of the checkpoint it continues or starts from
    (``source``) with the dataset's camera where it gives one (an image-only
    dataset may not)."""
    camera = {"image_size": info.image_size, "fov_deg": info.fov_deg,
              "distance": info.distance}
    if info.elevation_range is not None:
        camera["elevation_min_deg"], camera["elevation_max_deg"] = info.elevation_range
    if source is None:
        return info.meanshape, camera
    record = source["run"]
    if info.meanshape is not None and info.meanshape.shape != record.meanshape.shape:
        raise TrainError(f"{info.path}: voxel size {info.meanshape.shape[0]} but the "
                         f"checkpoint's model makes {record.meanshape.shape[0]}^3 grids")
    c = record.camera
    camera.update(elevation_min_deg=c.elevation_min_deg, elevation_max_deg=c.elevation_max_deg,
                  fov_deg=info.fov_deg or c.fov_deg, distance=info.distance or c.distance)
    return record.meanshape, camera


def _check_sizes(info: DatasetInfo, cfg: TrainConfig, meanshape):
    n = decoder_resolution(cfg.model)
    if meanshape.shape[0] != n:
        raise TrainError(f"{info.path}: the voxel size is {meanshape.shape[0]} but [model] "
                         f"decoder_channels (length {len(cfg.model.decoder_channels)}) makes "
                         f"{n}^3 grids; use {int(round(math.log2(meanshape.shape[0] / 4))) - 1} "
                         "decoder_channels entries")
    if info.image_size % cfg.data.silhouette_size:
        raise TrainError(f"[data] silhouette_size = {cfg.data.silhouette_size} does not divide "
                         f"the dataset's image size {info.image_size}")


def load_data(data_dir, cfg: TrainConfig, ckpt=None, init_ckpt=None) -> RunData:
    """The dataset of a run, checked against the config and the checkpoint
    the run continues (``ckpt``) or starts from (``init_ckpt``), and the
    views it trains and validates on."""
    source = ckpt or init_ckpt
    info = dataset_info(data_dir, require_meanshape=source is None)
    if ckpt is not None and info.manifest_sha256 != ckpt["run"].manifest_sha256:
        raise TrainError(f"{info.path}: the dataset changed since this run started (manifest "
                         "sha256 differs); start a new run")
    meanshape, camera = _camera_and_shape(info, source)
    if camera["distance"] is None:
        raise TrainError(f"{info.path}: the manifest gives no camera distance "
                         "(spec.camera.distance); an image-only dataset needs --init CKPT")
    for key, what in (("fov_deg", "field of view (spec.camera.fov_deg)"),
                      ("elevation_min_deg", "elevation range (spec.camera.elevation_*_deg)")):
        if camera.get(key) is None:
            raise TrainError(f"{info.path}: the manifest gives no {what}")
    camera = RunCamera.from_dict(camera, origin=f"{info.path}: the run's camera")
    _check_sizes(info, cfg, meanshape)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed & 0xFFFFFFFF)
    random.seed(cfg.seed)
    train_set = load_views(info, "train", cfg.data.views_per_instance, cfg.seed)
    try:
        val_set = load_views(info, "val", cfg.data.val_views_per_instance, 0, cfg.data.val_models)
    except DataError as e:
        if "is empty" not in str(e):
            raise
        val_set = None
    if cfg.data.crop_fill:
        try:
            train_set = crop_views(train_set, cfg.data.crop_fill, camera="cropped")
            if val_set is not None:
                val_set = crop_views(val_set, cfg.data.crop_fill, camera="cropped")
        except DataError as e:
            raise TrainError(f"{info.path}: [data] crop_fill: {e}") from None
    if cfg.supervision == "voxels" and not (train_set.has_voxels and train_set.has_pose):
        raise TrainError(f"{info.path}: supervision = \"voxels\" needs a dataset with voxels "
                         "and cameras; this one has masks only")
    if cfg.data.pose == "true" and not train_set.has_pose:
        raise TrainError(f'{info.path}: [data] pose = "true" needs a dataset with cameras; '
                         "this one has masks only")
    grids = train_set.voxels.numpy() if train_set.has_voxels else None
    if source is None and cfg.model.template == "aligned":
        if grids is None:
            raise TrainError(f'{info.path}: [model] template = "aligned" needs the train '
                             "split's voxels; this dataset has masks only")
        grids = align_extents(grids)
        meanshape = grids.mean(0).astype(np.float32)
    basis, plane = _basis_and_plane(info, cfg, train_set, meanshape, source, grids)
    if source is not None:
        coupling, sides = source["run"].width_coupling, source["run"].front_side_iou
    elif train_set.has_voxels:
        voxels = train_set.voxels.numpy()
        coupling, sides = width_coupling(voxels), front_side_iou(voxels)
    else:
        coupling = sides = None
    return RunData(info, train_set, val_set, meanshape, camera, basis, plane, coupling, sides)


def _basis_and_plane(info: DatasetInfo, cfg: TrainConfig, train_set: ViewSet, meanshape, source,
                     grids):
    """(shape basis, mirror plane) of a run: the checkpoint's it continues or
    starts from, else the basis of the train split's voxels ``grids`` (M, N,
    N, N; aligned with ``[model] template = "aligned"``) about ``meanshape``
    and the plane of the dataset's manifest."""
    if source is not None:
        return source["run"].basis, source["run"].mirror_plane
    k = cfg.model.basis_size
    n = meanshape.shape[0]
    basis = np.zeros((0, n, n, n), np.float32)
    if k:
        if not train_set.has_voxels:
            raise TrainError(f"{info.path}: [model] basis_size = {k} needs the train split's "
                             "voxels; this dataset has masks only (start from a run with --init)")
        if k > len(train_set.model_ids):
            raise TrainError(f"{info.path}: [model] basis_size = {k} but the train split has "
                             f"only {len(train_set.model_ids)} models")
        basis = shape_basis(grids, meanshape, k)
    plane = info.mirror_plane
    key = "mirror" if cfg.model.mirror else "fit_free_mirror" if cfg.model.fit_free_mirror else None
    if key and plane is None:
        why = ("records no mirror plane (render it again, or run `s3d-data meanshape` on it)"
               if info.symmetry is None else
               f"has none: its mean shape's mirror IoU is {info.symmetry['mirror_iou']}, under "
               f"{info.symmetry['min_iou']}")
        raise TrainError(f"{info.path}: [model] {key} = true needs the category's mirror "
                         f"plane; the dataset {why}")
    return basis, plane


# --------------------------------------------------------------------------- optimiser

def _lr_factors(cfg: TrainConfig) -> dict:
    """{parameter group: its learning-rate factor as a function of the step}."""
    def base(step):  # step = optimiser steps done so far (0-based index of the next)
        w = min(1.0, (step + 1) / cfg.warmup_steps) if cfg.warmup_steps else 1.0
        if cfg.lr_schedule == "cosine":
            w *= 0.5 * (1.0 + math.cos(math.pi * min(1.0, step / max(1, cfg.steps))))
        return w

    def encoder(step):  # the encoder and the viewpoint head slow down in stage 2
        return base(step) * (cfg.stage2_encoder_lr_scale if step >= cfg.pose_steps else 1.0)

    def decoder(step):  # frozen in stage 1
        return base(step) * (0.0 if step < cfg.pose_steps else 1.0)

    return {"encoder": encoder, "pose": encoder, "decoder": decoder}


def make_optimiser(model, cfg: TrainConfig):
    """(Adam, its LambdaLR schedule): one group per part of the network
    (``model.param_groups()``), each named (``group["name"]``) and learning
    at its config rate (:data:`LEARNING_RATES`) times its factor."""
    groups = [{"params": params, "lr": getattr(cfg, LEARNING_RATES[name]), "name": name}
              for name, params in model.param_groups().items()]
    opt = torch.optim.Adam(groups, weight_decay=cfg.weight_decay)
    factors = _lr_factors(cfg)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, [factors[g["name"]] for g in opt.param_groups])
    return opt, sched


def learning_rates(opt) -> dict:
    """{group name: its current learning rate}."""
    return {g["name"]: g["lr"] for g in opt.param_groups}


# --------------------------------------------------------------------------- state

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


def _distributed():
    """(rank, world_size) under torchrun, else (0, 1).

    Several processes (``torchrun --nproc-per-node G -m s3d_model.cli ...``)
    draw the same global batches and each takes its share; gradients are
    averaged with all-reduce; rank 0 alone writes the run directory."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1
    dist = torch.distributed
    if not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return dist.get_rank(), world


def _tensorboard(out_dir: Path):
    try:
        # Optional, and slow to load: only where it is installed.
        from torch.utils.tensorboard import SummaryWriter
    except Exception:  # tensorboard is optional
        return None
    try:
        return SummaryWriter(str(out_dir / "tensorboard"))
    except Exception:
        return None


# --------------------------------------------------------------------------- the loop

class Training:
    """One run while it trains: the model, optimiser, sampler and history,
    the step loop, validation, logs and checkpoints."""

    def __init__(self, record: RunRecord, data: RunData, out_dir: Path, device, init_ckpt=None,
                 rank=0, world=1):
        cfg = record.config
        self.record, self.cfg, self.data, self.out_dir, self.dev = record, cfg, data, out_dir, device
        self.distance = record.camera.distance
        self.rank, self.world = rank, world
        self.model = build_model(cfg.model, record.meanshape, record.camera.elevation_range,
                                 record.camera.image_size, record.basis,
                                 record.mirror_plane, record.width_coupling,
                                 record.front_side_iou).to(device)
        if init_ckpt is not None:
            self.model.load_state_dict(init_ckpt["model"])
        self.opt, self.sched = make_optimiser(self.model, cfg)
        self.sampler = EpochSampler(len(data.train), cfg.data.batch_size, cfg.seed)
        self.hist = History()
        self.step = 0
        self.loss_fn = LOSSES[cfg.supervision]
        self.use_amp = cfg.amp and device.type == "cuda"
        self.consistent = True
        """False while the optimiser steps: a checkpoint then would mix two steps."""

    def restore(self, ckpt):
        """Continue from a checkpoint: weights, optimiser, schedule, sampler,
        history, random states."""
        self.model.load_state_dict(ckpt["model"])
        self.opt.load_state_dict(ckpt["optimizer"])
        self.sched.load_state_dict(ckpt["scheduler"])
        factors = _lr_factors(self.cfg)
        for g in self.opt.param_groups:
            g["lr"] = g["initial_lr"] * factors[g["name"]](self.sched.last_epoch)
        self.sampler.load_state_dict(ckpt["sampler"])
        self.hist.load_state_dict(ckpt["history"])
        self.step = int(ckpt["step"])
        _set_rng_state(ckpt["rng"])

    def save(self):
        if self.rank != 0:
            return
        with atomic_file(self.out_dir / CHECKPOINT) as f:
            torch.save({
                "format": CHECKPOINT_FORMAT, "step": self.step, "run": self.record.to_dict(),
                "model": self.model.state_dict(),
                "optimizer": self.opt.state_dict(), "scheduler": self.sched.state_dict(),
                "sampler": self.sampler.state_dict(), "history": self.hist.state_dict(),
                "rng": _rng_state(self.dev)}, f)

    def optimise(self, stage: int):
        """One optimiser step; returns (loss, the loss's parts, the learning
        rates it used)."""
        cfg = self.cfg
        idx = self.sampler.next()
        if self.world > 1:
            idx = idx[self.rank::self.world]
        stretch = None
        if cfg.data.aspect_jitter > 0:
            # Drawn from (seed, step), so a resumed run draws the same.
            rng = np.random.default_rng([cfg.seed, self.step, 0xA5EC7])
            stretch = stretch_draw(len(idx), cfg.data.aspect_jitter, rng, cfg.data.aspect_keep)
        batch = self.data.train.batch(idx, self.dev, cfg.data.silhouette_size, stretch=stretch)
        with torch.autocast("cuda", dtype=torch.bfloat16, enabled=self.use_amp):
            loss, parts = self.loss_fn(self.model, batch, cfg, stage, self.distance)
        loss_value = float(loss.detach())
        if not math.isfinite(loss_value):
            raise TrainError(f"step {self.step + 1}: the loss is {loss_value}; lower the "
                             "learning rates (the last checkpoint is kept)")
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        if self.world > 1:
            for p in self.model.parameters():
                if p.grad is not None:
                    torch.distributed.all_reduce(p.grad)
                    p.grad /= self.world
        if cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg.grad_clip)
        lrs = learning_rates(self.opt)
        self.consistent = False
        self.opt.step()
        self.sched.step()
        self.step += 1
        h = self.hist
        h.loss_ema = loss_value if h.loss_ema is None else 0.9 * h.loss_ema + 0.1 * loss_value
        self.consistent = True
        return loss_value, parts, lrs

    def log_line(self, stage, loss_value, parts, lrs, elapsed, steps_done) -> dict:
        """The metrics.jsonl line of a step."""
        az = parts.pop("azimuth")
        return {"step": self.step, "loss": loss_value, "stage": stage, "lr": lrs["encoder"],
                "lr_pose": lrs["pose"], "lr_decoder": lrs["decoder"], **parts,
                "batch_az_spread_deg": M.circular_spread_deg(az.cpu()),
                "elapsed_s": round(elapsed, 3),
                "steps_per_s": round(steps_done / max(elapsed, 1e-9), 4)}

    def validate(self, record: dict, bar) -> dict:
        """Validate, add the results and new collapse warnings to ``record``,
        draw the picture; returns the metrics."""
        val = validate(self.model, self.data.val, self.cfg, self.distance, self.dev)
        record.update({f"val_{k}": v for k, v in val.items()})
        new = check_collapse(self.hist, val, self.step, self.cfg)
        record["warnings"] = new
        if self.rank == 0:
            for w in new:
                bar.write(f"s3d-train: warning: {w}", file=sys.stderr)
            validation_picture(self.model, self.data.val, self.distance,
                               self.out_dir / "val" / f"step-{self.step:07d}.png", device=self.dev)
        return val

    def write(self, record: dict, tb):
        if self.rank != 0:
            return
        with open(self.out_dir / METRICS, "a") as f:
            f.write(json.dumps(record) + "\n")
        if tb is not None:
            for k, v in record.items():
                if isinstance(v, (int, float)) and k != "step":
                    tb.add_scalar(k, v, self.step)

    def loop(self, progress=True, stop_after=None):
        """Train to ``cfg.steps`` (or ``stop_after``); returns (status, last
        validation, last loss, seconds, steps done)."""
        cfg, model = self.cfg, self.model
        tb = _tensorboard(self.out_dir) if self.rank == 0 else None
        model.train()
        status, last_val, loss_value = "finished", {}, None
        t0, step0 = time.time(), self.step
        bar = tqdm(total=cfg.steps, initial=self.step, disable=not progress or self.rank != 0,
                   desc=f"s3d-train {cfg.name}", dynamic_ncols=True, file=sys.stderr)
        try:
            while self.step < cfg.steps:
                stage = 1 if self.step < cfg.pose_steps else 2
                loss_value, parts, lrs = self.optimise(stage)
                step = self.step
                record = None
                validate_now = self.data.val is not None and (step % cfg.val_every == 0
                                                              or step == cfg.steps)
                if step % cfg.log_every == 0 or step == cfg.steps or validate_now:
                    record = self.log_line(stage, loss_value, parts, lrs, time.time() - t0,
                                           step - step0)
                if validate_now:
                    last_val = self.validate(record, bar)
                    if record["warnings"] and cfg.stop_on_collapse:
                        status = "collapsed"
                if record is not None:
                    self.write(record, tb)
                bar.update(1)
                if step % cfg.log_every == 0 or validate_now:
                    post = {"loss": f"{loss_value:.4f}", "stage": stage}
                    if validate_now and "pose_err_deg" in last_val:
                        post["val_pose"] = f"{last_val['pose_err_deg']:.0f}"
                    bar.set_postfix(post)
                stop_now = stop_after is not None and step >= stop_after
                if (step % cfg.checkpoint_every == 0 or step == cfg.steps or stop_now
                        or status == "collapsed"):
                    self.save()
                if status == "collapsed":
                    break
                if stop_now and step < cfg.steps:
                    status = "stopped"
                    break
        except KeyboardInterrupt:
            status = "interrupted"
            if self.consistent:
                self.save()
        finally:
            bar.close()
            if tb is not None:
                tb.close()
        return status, last_val, loss_value, time.time() - t0, self.step - step0


# --------------------------------------------------------------------------- the run

def _start_run_dir(training: Training, resumed: bool, header: dict):
    """config.toml (the resolved config and the run's provenance); on resume,
    metrics.jsonl without the lines logged after the checkpoint."""
    out_dir = training.out_dir
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out_dir / CONFIG, training.cfg.to_toml(header))
    metrics_path = out_dir / METRICS
    if resumed and metrics_path.exists():
        keep = [ln for ln in metrics_path.read_text().splitlines()
                if ln.strip() and json.loads(ln).get("step", 0) <= training.step]
        metrics_path.write_text("".join(ln + "\n" for ln in keep))


def _announce(training: Training, resumed: bool, load_seconds: float, log):
    cfg, data = training.cfg, training.data
    n_params = sum(p.numel() for p in training.model.parameters())
    val = data.val
    log(f"s3d-train: {cfg.name} config, {n_params / 1e6:.2f} M parameters, {training.dev}; "
        f"{data.info.category}: {len(data.train)} train views of "
        f"{len(data.train.model_ids)} models"
        + (f", {len(val)} val views of {len(val.model_ids)} models" if val else ", no val split")
        + f" (loaded in {load_seconds:.1f} s)"
        + (f"; resuming at step {training.step}" if resumed else ""))
    if val is None:
        log("s3d-train: warning: the dataset has no val split; no validation")
    elif collapse_judged(cfg):
        log(f"s3d-train: note: {collapse_judged(cfg)}")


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
    log = log or (lambda msg: print(msg, file=sys.stderr))
    rank, world = _distributed()
    try:
        dev = resolve_device(device, int(os.environ.get("LOCAL_RANK", "0")))
    except DeviceError as e:
        raise TrainError(str(e)) from None
    out_dir = Path(out_dir)
    cfg, ckpt, init_ckpt = resolve_config(out_dir, config, steps, resume, seed, init,
                                          log if rank == 0 else None)
    init = ckpt["run"].init if ckpt is not None else init
    t_load = time.time()
    data = load_data(data_dir, cfg, ckpt, init_ckpt)
    record = RunRecord(camera=data.camera, config=cfg, meanshape=data.meanshape,
                       basis=data.basis, mirror_plane=data.mirror_plane,
                       width_coupling=data.width_coupling, front_side_iou=data.front_side_iou,
                       category=data.info.category, dataset=str(data.info.path.resolve()),
                       manifest_sha256=data.info.manifest_sha256,
                       init=str(init) if init is not None else None,
                       versions=package_versions(RUN_PACKAGES))
    training = Training(record, data, out_dir, dev, init_ckpt=init_ckpt, rank=rank, world=world)
    if ckpt is not None:
        training.restore(ckpt)
    if world > 1:  # every rank has checked --out before rank 0 writes into it
        torch.distributed.barrier()
    if rank == 0:
        _start_run_dir(training, ckpt is not None, {
            "dataset": record.dataset, "category": record.category,
            "manifest_sha256": record.manifest_sha256, "init": record.init or "",
            "device": str(dev), "world_size": world,
            "started": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "versions": record.versions})
        _announce(training, ckpt is not None, time.time() - t_load, log)
    status, last_val, loss, seconds, done = training.loop(progress, stop_after)
    summary = {"status": status, "step": training.step, "steps": cfg.steps, "config": cfg.name,
               "loss": loss, "loss_ema": training.hist.loss_ema, "val": last_val,
               "warnings": training.hist.warnings, "collapse_note": collapse_judged(cfg),
               "elapsed_s": round(seconds, 2),
               "steps_per_s": round(done / max(seconds, 1e-9), 4),
               "run_dir": str(out_dir), "device": str(dev)}
    if rank == 0:
        atomic_write_text(out_dir / SUMMARY, json.dumps(summary, indent=1) + "\n")
    return summary
