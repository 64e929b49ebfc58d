"""A run directory of ``s3d-train`` and its checkpoint, as the trainer, the
evaluation and the prediction read them.

Run directory::

    RUN_DIR/config.toml     the resolved config + [run]: dataset, manifest sha256,
                            versions, init checkpoint
    RUN_DIR/metrics.jsonl   one JSON object per logged step
    RUN_DIR/checkpoint.pt   the last checkpoint (full state; written atomically)
    RUN_DIR/val/step-*.png  input | predicted silhouette | mask | V from a fixed view
    RUN_DIR/summary.json    the final state of the run
"""

from __future__ import annotations

from pathlib import Path

import torch

from .config import TrainConfig
from .network import S3DNet, build_model

CHECKPOINT = "checkpoint.pt"
CONFIG = "config.toml"
METRICS = "metrics.jsonl"
SUMMARY = "summary.json"
CHECKPOINT_FORMAT = "s3d-train-checkpoint/1"


class RunError(ValueError):
    """A run or checkpoint that cannot be used; the message says why."""


def load_checkpoint(path, map_location="cpu") -> dict:
    """A checkpoint written by :func:`s3d_model.trainer.train` (a file or a
    run directory); :class:`RunError` if it is not one."""
    path = Path(path)
    if path.is_dir():
        path = path / CHECKPOINT
    if not path.is_file():
        raise RunError(f"{path}: no such checkpoint")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as e:  # unpickling errors come in many types
        raise RunError(f"{path}: not a readable checkpoint ({e})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise RunError(f"{path}: not an s3d-train checkpoint")
    return ckpt


def model_from_checkpoint(ckpt, device="cpu") -> S3DNet:
    """The trained network of a checkpoint (dict or path), in eval mode."""
    if not isinstance(ckpt, dict):
        ckpt = load_checkpoint(ckpt)
    cfg = TrainConfig.from_dict(ckpt["config"], origin="checkpoint config")
    meta = ckpt["meta"]
    model = build_model(cfg.model, ckpt["model"]["meanshape"], meta["elevation_range"],
                        meta["image_size"])
    model.load_state_dict(ckpt["model"])
    return model.to(device).eval()
