"""Settings of the test-time fit to the mask, scored on val and test, for one run.

    python scripts/fit_sweep.py RUN_DIR DATA_DIR SETTING [SETTING ...]

SETTING is ``steps:prior:lr:pose_lr[:starts[:area[:scale_lr:scale_prior[:axes]]]]``
(the ``[model]`` keys ``fit_steps``, ``fit_prior``, ``fit_lr``,
``fit_pose_lr`` (0 holds the pose), ``fit_starts`` (default 1),
``fit_per_area`` (``area``: true; ``image``, the default: false),
``fit_scale_lr`` and ``fit_scale_prior`` (default 0: no stretch; the
prior of whichever axes the fit stretches, so ``fit_scale_prior_width`` too),
``fit_scale_axes`` (``xyz``, the default, ``width`` or ``auto``)).  Every setting fits the same val and
test views (two per instance, seed 0, as ``s3d-eval``) through the one
inference path (``S3DNet.infer``, as ``s3d-eval --fit``) and prints the
val IoU (the one to choose by; each setting's threshold chosen on val),
the spread of the val shapes (beside the true val shapes', the spread
target's reference on val), the test IoU, the spread of the test shapes
and the test pose (Med-Err / Acc pi/6).  docs/TRAINING.md ("The test-time
fit") quotes it.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from s3d_model import metrics as E  # noqa: E402
from s3d_model.config import ConfigError, ModelConfig  # noqa: E402
from s3d_model.evaluate import open_subject, predict_viewset, predictions  # noqa: E402


def parse(setting):
    """The ``[model]`` fit keys of a SETTING string; ValueError naming it if bad."""
    f = setting.split(":")
    try:
        if len(f) not in (4, 5, 6, 8, 9) or (len(f) > 5 and f[5] not in ("area", "image")):
            raise ValueError
        keys = {"fit_steps": int(f[0]), "fit_prior": float(f[1]), "fit_lr": float(f[2]),
                "fit_pose_lr": float(f[3]), "fit_starts": int(f[4]) if len(f) > 4 else 1,
                "fit_per_area": len(f) > 5 and f[5] == "area",
                "fit_scale_lr": float(f[6]) if len(f) > 6 else 0.0,
                "fit_scale_prior": float(f[7]) if len(f) > 6 else 0.0,
                "fit_scale_prior_width": float(f[7]) if len(f) > 6 else 0.0,
                "fit_scale_axes": f[8] if len(f) > 8 else "xyz"}
    except ValueError:
        raise ValueError(f"setting {setting!r}: expected steps:prior:lr:pose_lr"
                         "[:starts[:area|image[:scale_lr:scale_prior[:xyz|width|auto]]]]") from None
    try:  # ranges and choices from the config's own fields, one place for them
        ModelConfig().replace(**keys)
    except ConfigError as e:
        raise ValueError(f"setting {setting!r}: {e}") from None
    return keys


def fitted(sub, views, keys):
    """(V (M, N, N, N), R (M, 3, 3)) of every view of ``views`` through the
    one inference path with the fit ``keys`` (:func:`parse`)."""
    model = sub.model
    model.cfg = model.cfg.replace(**keys)
    P = predict_viewset(model, views, sub.device, 64, sub.distance, sub.record.silhouette_size,
                        sub.record.depth_samples)
    return P["occupancy"], P["R"]


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) < 3:
        print(__doc__)
        return 2
    try:
        settings = [(a, parse(a)) for a in argv[2:]]
    except ValueError as e:
        print(f"fit_sweep: {e}", file=sys.stderr)
        return 2
    torch.manual_seed(0)
    sub = open_subject(argv[0], argv[1], "test", "val", 2, 0, None, "cpu", lambda *a: None,
                       fit="none")
    P, PV = predictions(sub)
    gt_t = sub.test.voxels.numpy()[P["gt_index"]]
    gt_v = sub.val.voxels.numpy()[PV["gt_index"]]

    def one_view_each(gt_index):  # the spread counts each instance once, as s3d-eval
        first = {}
        for i, g in enumerate(gt_index):
            first.setdefault(int(g), i)
        return [first[g] for g in sorted(first)]
    first, first_v = one_view_each(P["gt_index"]), one_view_each(PV["gt_index"])

    def line(label, Vv, Vt, R):
        th, _ = E.choose_threshold(Vv, gt_v)
        pose = E.pose_summary(E.rotation_error_deg(R, P["R_gt"]))
        return (f"{label}: val {np.mean(E.voxel_iou(Vv, gt_v, th)):.3f} (spread "
                f"{E.shape_spread(Vv[first_v] > th):.3f}) test "
                f"{np.mean(E.voxel_iou(Vt, gt_t, th)):.3f} (threshold {th:g}) spread "
                f"{E.shape_spread(Vt[first] > th):.3f} pose {pose['median_deg']:.1f}° / "
                f"{pose['acc_pi6']:.2f}")
    print(f"{argv[0]}: true spread val {E.shape_spread(sub.val.voxels.numpy()):.3f} test "
          f"{E.shape_spread(sub.test.voxels.numpy()):.3f}")
    print(line("network", PV["occupancy"], P["occupancy"], P["R"]), flush=True)
    for setting, keys in settings:
        t0 = time.time()
        Vv, _ = fitted(sub, sub.val, keys)
        Vt, R = fitted(sub, sub.test, keys)
        print(line(setting, Vv, Vt, R) + f" [{time.time() - t0:.0f} s]", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
