"""A run of ``s3d-train``: its directory, its checkpoint and the run record
the checkpoint carries, so that the run predicts the same wherever it is
copied, with or without its training dataset.

Run directory::

    RUN_DIR/config.toml     the resolved config + [run]: dataset, manifest sha256,
                            versions, init checkpoint
    RUN_DIR/metrics.jsonl   one JSON object per logged step
    RUN_DIR/checkpoint.pt   the last checkpoint (full state and the run record; atomic)
    RUN_DIR/threshold.json  the voxel threshold s3d-eval chose on val (once evaluated)
    RUN_DIR/val/step-*.png  input | predicted silhouette | mask | V from a fixed view
    RUN_DIR/summary.json    the final state of the run

The run record (:class:`RunRecord`, the checkpoint's ``run``) holds what the
network needs besides its weights: the camera it sees through and projects
with (:class:`RunCamera`: image size, field of view and so K, distance,
elevation range), the mean shape, the whole training config (and with it
the silhouette size and depth samples of the test-time re-projection), and
where the run came from.  It is rebuilt into these frozen dataclasses on
load; a checkpoint lacking any part is refused with the part's name.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from s3d_data.cameras import intrinsics
from s3d_data.files import atomic_write_text
from s3d_data.settings import Settings, setting

from .config import ConfigError, TrainConfig
from .network import S3DNet, build_model

CHECKPOINT = "checkpoint.pt"
CONFIG = "config.toml"
METRICS = "metrics.jsonl"
SUMMARY = "summary.json"
THRESHOLD = "threshold.json"
CHECKPOINT_FORMAT = "s3d-train-checkpoint/4"
"""/4: the run record also holds the category's width coupling; /3: the
shape basis and the mirror plane (read still: the coupling is measured on
the training dataset where it is still there, :func:`load_checkpoint`);
/2: the checkpoint carries the run record (``run``); /1 had loose ``meta``."""
FORMAT_BEFORE_COUPLING = "s3d-train-checkpoint/3"


class RunError(ValueError):
    """A run or checkpoint that cannot be used; the message says why."""


class _Record(Settings):
    error = RunError


@dataclass(frozen=True)
class RunCamera(_Record):
    """The camera of a run (CONVENTIONS: camera): the views it was trained
    on, and the camera its network projects through at test time."""

    image_size: int = setting(lo=8, hi=4096, kind=int)
    """Side of the network's square input images, pixels."""
    fov_deg: float = setting(lo=1.0, hi=179.0)
    """Full field of view of those images, degrees: K = intrinsics(image_size, fov_deg)."""
    distance: float = setting(lo=0.0)
    """Camera distance d, object units: every view's t = (0, 0, d)."""
    elevation_min_deg: float = setting(lo=-90.0, hi=90.0)
    """Lower end of the elevation range the pose head's sigmoid maps onto, degrees."""
    elevation_max_deg: float = setting(lo=-90.0, hi=90.0)
    """Upper end of that range, degrees."""

    def check(self) -> None:
        if self.distance <= 0:
            raise RunError(f"distance = {self.distance}: must be positive")
        if self.elevation_min_deg > self.elevation_max_deg:
            raise RunError(f"elevation_min_deg = {self.elevation_min_deg} is above "
                           f"elevation_max_deg = {self.elevation_max_deg}")

    @property
    def elevation_range(self) -> tuple:
        return (self.elevation_min_deg, self.elevation_max_deg)

    def K(self) -> np.ndarray:
        """(3, 3) float64 intrinsics of an ``image_size`` image (CONVENTIONS)."""
        return intrinsics(self.image_size, self.fov_deg)


@dataclass(frozen=True)
class RunRecord:
    """Everything a trained network needs besides its weights, and where it
    came from (provenance only: nothing is read from the training dataset)."""

    camera: RunCamera
    config: TrainConfig
    meanshape: np.ndarray
    """(N, N, N) float32 in [0, 1], indexed [x, y, z]: the V^ of the network."""
    basis: np.ndarray
    """(K, N, N, N) float32: the shape basis of ``[model] basis_size`` = K
    (:func:`s3d_data.meanshape.shape_basis` of the training dataset's train
    split; K = 0 without one)."""
    mirror_plane: str | None
    """``"x"``, ``"z"`` or None: the category's mirror plane (the training
    dataset's manifest), which ``[model] mirror`` imposes on V."""
    width_coupling: float | None
    """How far the category's depth follows its width, in [-1, 1]
    (:func:`s3d_data.meanshape.width_coupling` of the training dataset's
    train split), which ``[model] fit_scale_axes = "auto"`` reads; None
    where it was not measured (a dataset with masks only)."""
    category: str
    dataset: str
    """The training dataset's folder, as it was when the run started."""
    manifest_sha256: str
    """sha256 of that dataset's manifest.json (resume refuses another)."""
    init: str | None
    """The checkpoint the run started from (--init), or None."""
    versions: dict
    """Package versions of the training."""
    threshold: float | None = None
    """The voxel threshold s3d-eval chose on val (RUN_DIR/threshold.json), or None."""
    front_side_iou: float | None = None
    """How alike the category looks from the front and the side, in [0, 1]
    (:func:`s3d_data.meanshape.front_side_iou` of the training dataset's
    train split), which ``[model] fit_scale_axes = "auto"`` reads too; None
    where it was not measured (masks only, or a run recorded before it was:
    ``auto`` then reads the width coupling alone, as it did)."""

    KEYS = ("camera", "config", "meanshape", "basis", "mirror_plane", "width_coupling",
            "category", "dataset", "manifest_sha256", "init", "versions")

    @property
    def silhouette_size(self) -> int:
        """Side of the silhouettes compared (training and test-time re-projection)."""
        return self.config.data.silhouette_size

    @property
    def depth_samples(self) -> int:
        """Samples per ray of those projections."""
        return self.config.data.depth_samples

    def to_dict(self) -> dict:
        """What the checkpoint stores (the threshold lives beside it)."""
        return {"camera": self.camera.to_dict(), "config": self.config.to_dict(),
                "meanshape": torch.from_numpy(np.ascontiguousarray(self.meanshape)),
                "basis": torch.from_numpy(np.ascontiguousarray(self.basis)),
                "mirror_plane": self.mirror_plane, "width_coupling": self.width_coupling,
                "front_side_iou": self.front_side_iou,
                "category": self.category, "dataset": self.dataset,
                "manifest_sha256": self.manifest_sha256, "init": self.init,
                "versions": dict(self.versions)}

    @classmethod
    def from_dict(cls, data, origin: str) -> "RunRecord":
        """The record of a checkpoint's ``run``; :class:`RunError` naming the
        first missing or unusable part."""
        if not isinstance(data, dict):
            raise RunError(f"{origin}: the checkpoint has no run record ('run')")
        missing = [k for k in cls.KEYS if k not in data]
        if missing:
            raise RunError(f"{origin}: the run record has no {missing[0]!r}")
        camera = RunCamera.from_dict(data["camera"], origin=f"{origin}: run record [camera]")
        try:
            config = TrainConfig.from_dict(data["config"], origin=f"{origin}: run record config")
        except ConfigError as e:
            raise RunError(str(e)) from None
        ms = np.asarray(torch.as_tensor(data["meanshape"]).cpu(), dtype=np.float32)
        if ms.ndim != 3 or len(set(ms.shape)) != 1:
            raise RunError(f"{origin}: the run record's meanshape is {ms.shape}, not (N, N, N)")
        basis = np.asarray(torch.as_tensor(data["basis"]).cpu(), dtype=np.float32)
        want = (config.model.basis_size,) + ms.shape
        if basis.shape != want:
            raise RunError(f"{origin}: the run record's basis is {basis.shape}, not {want} "
                           "([model] basis_size)")
        plane = data["mirror_plane"]
        if plane not in (None, "x", "z") or (config.model.mirror and plane is None):
            raise RunError(f"{origin}: the run record's mirror_plane {plane!r} is not x, z or "
                           "None (and [model] mirror needs one)")
        coupling = _statistic(data, "width_coupling", -1.0, origin)
        sides = _statistic(data, "front_side_iou", 0.0, origin)
        return cls(camera, config, ms, basis, plane, coupling, str(data["category"]),
                   str(data["dataset"]), str(data["manifest_sha256"]), data["init"],
                   dict(data["versions"]), front_side_iou=sides)


def _statistic(data: dict, key: str, low: float, origin: str) -> float | None:
    """A category statistic of a run record (a number in [low, 1], or None
    where absent or unmeasured); :class:`RunError` naming it otherwise."""
    value = data.get(key)
    if value is not None and not (isinstance(value, (int, float)) and low <= value <= 1.0):
        raise RunError(f"{origin}: the run record's {key} {value!r} is not a number in "
                       f"[{low:g}, 1] or None")
    return None if value is None else float(value)


def load_checkpoint(path, map_location="cpu") -> dict:
    """A checkpoint written by :func:`s3d_model.trainer.train` (a file or a
    run directory); :class:`RunError` if it is not one, or an older one."""
    path = Path(path)
    if path.is_dir():
        path = path / CHECKPOINT
    if not path.is_file():
        raise RunError(f"{path}: no such checkpoint")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as e:  # unpickling errors come in many types
        raise RunError(f"{path}: not a readable checkpoint ({e})") from None
    if not isinstance(ckpt, dict) or not str(ckpt.get("format", "")).startswith(
            "s3d-train-checkpoint/"):
        raise RunError(f"{path}: not an s3d-train checkpoint")
    if ckpt["format"] == FORMAT_BEFORE_COUPLING and isinstance(ckpt.get("run"), dict):
        ckpt["run"] = {**ckpt["run"], "width_coupling": _coupling_of_dataset(ckpt["run"])}
    elif ckpt["format"] != CHECKPOINT_FORMAT:
        raise RunError(f"{path}: a checkpoint of format {ckpt['format']}, without the run record "
                       f"('run': camera, mean shape, config) that {CHECKPOINT_FORMAT} carries; "
                       "train the run again with this version of s3d")
    ckpt["run"] = RunRecord.from_dict(ckpt.get("run"), str(path))
    return ckpt


def _coupling_of_dataset(run: dict) -> float | None:
    """The width coupling of a /3 run record's training dataset, measured as
    training measures it now, where that dataset is still at its recorded
    path with the same manifest (sha256); else None (``auto`` then stretches
    along x, y, z as before)."""
    # only for /3 records: meanshape imports trimesh and the renderer
    from s3d_data.meanshape import width_coupling

    from .data import DataError, dataset_info, load_voxels
    try:
        info = dataset_info(run.get("dataset", ""), require_meanshape=False)
        if info.manifest_sha256 != run.get("manifest_sha256"):
            return None
        voxels = load_voxels(info, "train")
    except (DataError, OSError, ValueError):
        return None
    return None if voxels is None else width_coupling(voxels)


def read_threshold(run_dir) -> float | None:
    """The threshold s3d-eval stored in ``run_dir`` (:func:`save_threshold`), or None."""
    try:
        data = json.loads((Path(run_dir) / THRESHOLD).read_text())
    except (OSError, ValueError):
        return None
    th = data.get("threshold") if isinstance(data, dict) else None
    return float(th) if isinstance(th, (int, float)) and 0 < th < 1 else None


def save_threshold(run_dir, threshold: float, **how):
    """Store the voxel threshold chosen on val with the run (RUN_DIR/threshold.json),
    with ``how`` it was chosen (split, dataset, report)."""
    atomic_write_text(Path(run_dir) / THRESHOLD,
                      json.dumps({"threshold": float(threshold), **how}, indent=1) + "\n")


def run_dir_of(path) -> Path:
    """The run directory of a run directory or of its checkpoint file."""
    path = Path(path)
    return path if path.is_dir() else path.parent


def model_from_record(record: RunRecord, weights: dict, device="cpu") -> S3DNet:
    """The network of a run record with ``weights`` (a state dict), in eval mode."""
    c = record.camera
    model = build_model(record.config.model, record.meanshape, c.elevation_range, c.image_size,
                        record.basis, record.mirror_plane, record.width_coupling,
                        record.front_side_iou)
    model.load_state_dict(weights)
    return model.to(device).eval()


def model_from_checkpoint(ckpt, device="cpu") -> S3DNet:
    """The trained network of a checkpoint (dict of :func:`load_checkpoint`,
    or a path), in eval mode."""
    if not isinstance(ckpt, dict):
        ckpt = load_checkpoint(ckpt)
    return model_from_record(ckpt["run"], ckpt["model"], device)


def load_run(path, device="cpu"):
    """(checkpoint, its record with the stored threshold, network in eval
    mode) of a run directory or checkpoint file."""
    ckpt = load_checkpoint(path)
    record = replace(ckpt["run"], threshold=read_threshold(run_dir_of(path)))
    return ckpt, record, model_from_record(record, ckpt["model"], device)
