"""What limits the test-time fit's pose: the shape space, the search, or
the silhouette itself (docs/TRAINING.md, "Off the catalogue: what limits
the pose").

    .venv/bin/python scripts/fit_oracles.py RUN DATA [--split train] [--fit F]
        [--threshold T] [--views 2] [--seed 0] [--out FILE.npz]

On the same views as ``s3d-eval RUN --data DATA --split SPLIT --fit F``
(the same seed and views an instance), three fits per view:

- ``run``: the run's own test-time fit (as s3d-eval makes it);
- ``true shape``: the same starts, steps and screening, with the object's
  true voxels in place of the basis (only the pose fitted): where this
  pose is right and the run's is not, the basis and stretch could not
  make the shape that would have told the pose;
- ``true pose``: the basis and stretch fitted with the pose held at the
  true one, the same steps: its data term (the silhouette misfit per
  unit of area, at the fit's finest size) against the run's winner says
  whether the fit's objective prefers the wrong pose (true pose higher)
  or the search missed the true one (lower).

Prints the median pose error of each and the misfits, per group where
the model ids are ``off-CAT-GROUP-NNN`` (``scripts/off_catalogue.py``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from s3d_data.files import atomic_write_npz
from s3d_model.data import batches
from s3d_model.evaluate import EvalError, open_subject
from s3d_model.fitting import fit_from_starts, misfit
from s3d_model.metrics import rotation_error_deg
from s3d_model.network import reprojection_choice
from s3d_model.projection import at_silhouette_size, camera_translation, project_silhouette

sys.path.insert(0, str(Path(__file__).resolve().parent))
from off_catalogue_groups import group_of  # noqa: E402

BATCH = 16


def _true_shape_pose(model, starts, mask, K, distance, first, fine, voxels):
    """The fit's pose from ``starts`` with V held at the true ``voxels`` (B, N, N, N)."""
    cfg = model.cfg
    n3 = voxels[0].numel()
    return fit_from_starts(
        lambda r: r.clamp(0, 1), voxels.new_zeros(1, n3), voxels.new_zeros(len(voxels), 1),
        starts, mask, K, distance, *first, cfg.fit_steps, 0.0, cfg.fit_lr, cfg.fit_pose_lr,
        model.elevation_range, voxels, cfg.fit_per_area, 0.0, 0.0, "xyz",
        cfg.fit_screen_steps, cfg.fit_starts, None, cfg.fit_refine_steps, *fine).pose["R"]


def _true_pose_shape(model, rgb, mask, K, distance, size, depth_samples, true_pose):
    """V (B, N, N, N) of the run's fit (:meth:`S3DNet.fit_from`) from the
    network's answer with the pose held at ``true_pose``."""
    code = model.encode(rgb).float()
    base, log_s = model._decoder_residual(code), model.log_scale(code)
    starts = {k: v[:, None] for k, v in true_pose.items()}
    fit = model.fit_from(model.coefficients(code).float(), base, log_s, starts, mask, K,
                         distance, size, depth_samples, pose_lr=0.0)
    return model.fitted_voxels(base, fit)


def _misfit(V, R, mask, K, distance, fine, per_area):
    target, K_s = at_silhouette_size(mask.float(), K.float(), fine[0])
    sil = project_silhouette(V, K_s, R, camera_translation(len(V), distance), *fine)
    return misfit(sil, target, per_area)


def oracles(run, data, split="train", fit=None, threshold=None, views=2, seed=0, log=print):
    """Per view of ``split``: ``model_id``, ``view``, the pose errors (degrees)
    ``err_run``, ``err_true_shape``, and the data terms ``misfit_run``,
    ``misfit_true_pose`` (see the module's docstring)."""
    sub = open_subject(run, data, split, "val", views, seed, threshold, "cpu", log, fit=fit)
    model, v = sub.model, sub.test
    if not model.cfg.fit_steps:
        raise EvalError(f"{run}: the run has no test-time fit (fit_steps = 0); give --fit")
    model.eval()
    dist, size, ds = sub.distance, sub.record.silhouette_size, sub.record.depth_samples
    sil = reprojection_choice(model.cfg)
    acc = {k: [] for k in ("err_run", "err_true_shape", "misfit_run", "misfit_true_pose")}
    for idx in batches(len(v), BATCH):
        rgb, mask, K, R_gt = v.rgb[idx], v.mask[idx], v.K[idx], v.R[idx].float()
        first, fine = model.fit_projections(size, ds, mask.shape[-1])
        with torch.no_grad():
            out = model.infer(rgb, mask, K, dist, size, ds, choices=(sil,))
            net = model.infer(rgb, mask, K, dist, size, ds, choices=(sil,), fit=False)
            starts = model._fit_starts(net, {}, net.voxels, mask, K, dist, size, ds)
        R_shape = _true_shape_pose(model, starts, mask, K, dist, first, fine,
                                   v.voxels[v.model_index[idx]].float())
        true_pose = {"azimuth": v.azimuth[idx].float(), "elevation": v.elevation[idx].float(),
                     "R": R_gt}
        V_true_pose = _true_pose_shape(model, rgb, mask, K, dist, size, ds, true_pose)
        R_run = out.pose()["R"].float()
        with torch.no_grad():
            per_area = model.cfg.fit_per_area
            acc["misfit_run"].append(_misfit(out.voxels.float(), R_run, mask, K, dist, fine,
                                             per_area).numpy())
            acc["misfit_true_pose"].append(_misfit(V_true_pose, R_gt, mask, K, dist, fine,
                                                   per_area).numpy())
        acc["err_run"].append(rotation_error_deg(R_run.double().numpy(), R_gt.double().numpy()))
        acc["err_true_shape"].append(rotation_error_deg(R_shape.double().numpy(),
                                                        R_gt.double().numpy()))
        log(f"fit_oracles: {sum(map(len, acc['err_run']))} / {len(v)} views")
    res = {k: np.concatenate(x) for k, x in acc.items()}
    res["model_id"] = np.array([v.model_ids[i] for i in v.model_index.tolist()])
    res["view"] = v.view.numpy().astype(np.int64)
    return res


def _group(model_id) -> str:
    """The off-catalogue group of a model id, or "-" for any other model."""
    try:
        return group_of(model_id)
    except ValueError:
        return "-"


def table(res) -> str:
    """Markdown: per group (and all views) the median pose errors and misfits."""
    groups = np.array([_group(m) for m in res["model_id"]])
    lines = ["| group | views | run: Med-Err / Acc π/6 | true shape: Med-Err / Acc π/6 | "
             "misfit: run | true pose | true pose lower |", "|---|---|---|---|---|---|---|"]
    for g in ["all", *sorted(set(groups) - {"-"})]:
        s = np.ones(len(groups), bool) if g == "all" else groups == g
        er, es = res["err_run"][s], res["err_true_shape"][s]
        mr, mt = res["misfit_run"][s], res["misfit_true_pose"][s]
        lines.append(f"| {g} | {int(s.sum())} | {np.median(er):.1f}° / {np.mean(er < 30):.2f} | "
                     f"{np.median(es):.1f}° / {np.mean(es < 30):.2f} | {np.median(mr):.4f} | "
                     f"{np.median(mt):.4f} | {np.mean(mt < mr):.2f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", type=Path)
    p.add_argument("data", type=Path)
    p.add_argument("--split", default="train", help="the split to read (default: train, as "
                   "off-catalogue datasets have nothing else)")
    p.add_argument("--fit", default=None, help="the test-time fit of this config (s3d-eval --fit)")
    p.add_argument("--threshold", type=float, default=None)
    p.add_argument("--views", type=int, default=2, help="views an instance (s3d-eval --views)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None, help="write the per-view numbers here (.npz)")
    a = p.parse_args(argv)
    torch.manual_seed(0)
    try:
        res = oracles(a.run, a.data, a.split, a.fit, a.threshold, a.views, a.seed,
                      log=lambda m: print(m, file=sys.stderr))
    except EvalError as e:
        print(f"fit_oracles: {e}", file=sys.stderr)
        return 2
    if a.out is not None:
        atomic_write_npz(a.out, **res)
    print(table(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
