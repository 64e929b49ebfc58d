"""s3d model: shape and viewpoint from single images (Mees et al., IROS 2019).

Public API (imported lazily, so ``import s3d_model`` works without PyTorch
and a missing PyTorch is reported with what to install):

- :func:`project_silhouette`, :func:`rotation_from_angles`,
  :func:`rotation_from_cos_sin`, :func:`extrinsics`, :func:`intrinsics` —
  differentiable camera projection (``s3d_model.projection``);
- :func:`build_model`, :class:`S3DNet` — the network (``s3d_model.network``);
- :class:`TrainConfig`, :class:`ModelConfig`, :class:`DataConfig`,
  :func:`load_config`, :func:`preset`, :class:`ConfigError` (``s3d_model.config``);
- :func:`train`, :class:`TrainError` (``s3d_model.trainer``; the module is not
  called ``train`` so that ``s3d_model.train`` is the function);
- :func:`load_checkpoint`, :func:`model_from_checkpoint`, :class:`RunError`
  (``s3d_model.run``);
- :func:`validate`, :func:`validate_run` — the validation during training
  (``s3d_model.validation``);
- :func:`evaluate`, :func:`evaluate_run`, :class:`EvalError` — the protocol
  (``s3d_model.evaluate``);
- :func:`predict`, :func:`load_predictor`, :class:`PredictError` (``s3d_model.predict``);
- :func:`load_views`, :func:`dataset_info`, :class:`DataError` (``s3d_model.data``).
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "project_silhouette": "projection", "rotation_from_angles": "projection",
    "rotation_from_cos_sin": "projection", "extrinsics": "projection",
    "intrinsics": "projection",
    "build_model": "network", "S3DNet": "network",
    "TrainConfig": "config", "ModelConfig": "config", "DataConfig": "config",
    "load_config": "config", "preset": "config", "ConfigError": "config",
    "train": "trainer", "TrainError": "trainer",
    "load_checkpoint": "run", "model_from_checkpoint": "run", "RunError": "run",
    "validate": "validation", "validate_run": "validation",
    "evaluate": "evaluate", "evaluate_run": "evaluate", "EvalError": "evaluate",
    "predict": "predict", "load_predictor": "predict", "PredictError": "predict",
    "load_views": "data", "dataset_info": "data", "DataError": "data",
}

__all__ = sorted(_EXPORTS)
_TORCH_FREE = {"config"}


def __getattr__(name):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 's3d_model' has no attribute {name!r}")
    if module not in _TORCH_FREE:
        try:
            import torch  # noqa: F401  (is PyTorch there? the message below says what to do)
        except ImportError as e:
            raise ImportError(f"s3d_model.{name} needs PyTorch ({e}); install it, e.g. "
                              "`pip install torch==2.13.0` or `make install`") from None
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return __all__
