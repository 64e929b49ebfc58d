"""An s3d-eval report on off-catalogue models, per group: does the shape
follow the input's proportions where the catalogue has none like them?

    .venv/bin/python scripts/off_catalogue_groups.py REPORT_DIR DATA_DIR [REPORT_DIR ...]

REPORT_DIR is ``s3d-eval RUN --data DATA_DIR --split train --out
REPORT_DIR`` on a dataset rendered from ``scripts/off_catalogue.py``'s
meshes (model ids ``off-CATEGORY-GROUP-NNN``); DATA_DIR gives the true
voxels.  Prints one markdown row per group: views, mean IoU, the median
height / width of the occupied box (y extent over the larger of the x and
z extents, in cells) of the predictions (at the report's threshold) and of
the true shapes, the spread of both (mean pairwise IoU, one view per
model), pose Med-Err / Acc pi/6, the silhouette-aware pose where the
report has it (``pose_err_sil_deg``: the error over the poses whose
silhouette of the true object is the view's) and, where the fit stretched V
(``[model] fit_scale_lr``), the median stretch along x, y, z.  Where the
report's run is still there (report.json's ``run.dir``), also the height /
width of the run's mean shape at the same threshold and how far the
predictions went from it towards the truth: log(predicted / mean) over
log(true / mean), 0 for the mean shape's proportions, 1 for the true ones.
docs/TRAINING.md ("Generalisation", "The fit's stretch") quotes it.
"""

from __future__ import annotations

import json
import sys
import zipfile
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from s3d_data.meanshape import occupied_extent  # noqa: E402
from s3d_model import metrics as E  # noqa: E402
from s3d_model.data import DataError, dataset_info, load_views  # noqa: E402
from s3d_model.run import RunError, load_checkpoint  # noqa: E402


def height_over_width(grid) -> float:
    """y extent over the larger of the x and z extents of the occupied cells
    of ``grid`` (N, N, N) bool, indexed [x, y, z]; nan when it is empty."""
    ext = occupied_extent(grid)
    return float("nan") if ext is None else float(ext[1] / max(ext[0], ext[2]))


def group_of(model_id: str) -> str:
    """``off-mug-tall-003`` -> ``tall``; ValueError for an id not made by
    scripts/off_catalogue.py."""
    parts = str(model_id).split("-")
    if len(parts) != 4 or parts[0] != "off":
        raise ValueError(f"model id {model_id!r} is not off-CATEGORY-GROUP-NNN "
                         "(scripts/off_catalogue.py)")
    return parts[2]


def followed(pred, true, mean) -> float:
    """How far a proportion ``pred`` went from the mean shape's ``mean``
    towards the ``true`` one, in log terms: 0 at the mean, 1 at the truth;
    nan where the truth is the mean's."""
    span = np.log(true / mean)
    return float(np.log(pred / mean) / span) if abs(span) > 1e-9 else float("nan")


def group_rows(P, true_voxels, meanshape=None) -> list[dict]:
    """Per group, the numbers of the table.  P: predictions.npz's arrays
    (``model_id``, ``occupancy`` (M, N, N, N), ``iou``, ``pose_err_deg``
    (M,), ``threshold``, optionally ``scale`` (M, 3)); true_voxels: {model
    id: (N, N, N) bool}; meanshape: (N, N, N) float in [0, 1], the run's,
    or None.  Groups in the order they first appear."""
    th = float(P["threshold"])
    hw_mean = None if meanshape is None else height_over_width(np.asarray(meanshape) > th)
    groups = defaultdict(list)
    for i, m in enumerate(P["model_id"]):
        groups[group_of(m)].append(i)
    rows = []
    for g, ix in groups.items():
        pred = np.asarray(P["occupancy"])[ix] > th
        gt = np.stack([true_voxels[str(P["model_id"][i])] for i in ix])
        first = {}  # the spread counts each model once, as s3d-eval
        for j, i in enumerate(ix):
            first.setdefault(str(P["model_id"][i]), j)
        first = list(first.values())
        pose = E.pose_summary(np.asarray(P["pose_err_deg"])[ix])
        row = {"group": g, "views": len(ix), "iou": float(np.mean(np.asarray(P["iou"])[ix])),
               "hw_pred": float(np.nanmedian([height_over_width(p) for p in pred])),
               "hw_true": float(np.nanmedian([height_over_width(t) for t in gt])),
               "spread_pred": E.shape_spread(pred[first]), "spread_true": E.shape_spread(gt[first]),
               "pose_median_deg": pose["median_deg"], "pose_acc_pi6": pose["acc_pi6"]}
        if "pose_err_sil_deg" in P:
            sil = E.pose_summary(np.asarray(P["pose_err_sil_deg"])[ix])
            row["pose_sil_median_deg"], row["pose_sil_acc_pi6"] = sil["median_deg"], sil["acc_pi6"]
        if hw_mean is not None:
            row["hw_mean"] = hw_mean
            row["followed"] = followed(row["hw_pred"], row["hw_true"], hw_mean)
        if "scale" in P:
            row["stretch"] = [float(v) for v in np.median(np.asarray(P["scale"])[ix], 0)]
        rows.append(row)
    return rows


def run_meanshape(report_dir: Path):
    """(N, N, N) the mean shape of the run a report was made with (its
    report.json's ``run.dir``), or None where that run cannot be read."""
    try:
        run = json.loads((report_dir / "report.json").read_text())["run"]["dir"]
        return load_checkpoint(run)["run"].meanshape
    except (OSError, ValueError, KeyError, TypeError, RunError) as e:
        print(f"off_catalogue_groups: {report_dir}: no run's mean shape ({e}); its "
              "proportions are left out", file=sys.stderr)
        return None


def read_predictions(path) -> dict:
    """The arrays of an s3d-eval predictions.npz; ValueError saying why
    where the file cannot be read or lacks what :func:`group_rows` needs."""
    try:
        P = dict(np.load(path))
    except (OSError, ValueError, zipfile.BadZipFile) as e:
        raise ValueError(f"not a readable .npz ({e})") from None
    absent = [k for k in ("model_id", "occupancy", "iou", "pose_err_deg", "threshold")
              if k not in P]
    if absent:
        raise ValueError(f"no {', '.join(absent)}: not an s3d-eval predictions.npz")
    return P


def markdown(rows) -> list[str]:
    stretch = any("stretch" in r for r in rows)
    mean = all("hw_mean" in r for r in rows)
    sil = all("pose_sil_median_deg" in r for r in rows)
    head = ("| group | views | IoU | height/width: predicted | true |"
            + (" mean shape | of the way |" if mean else "")
            + " spread: predicted | true | pose Med-Err / Acc π/6 |"
            + (" silhouette-aware |" if sil else "")
            + (" stretch x / y / z |" if stretch else ""))
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        line = (f"| {r['group']} | {r['views']} | {r['iou']:.3f} | {r['hw_pred']:.2f} | "
                f"{r['hw_true']:.2f} |"
                + (f" {r['hw_mean']:.2f} | {r['followed']:.2f} |" if mean else "")
                + f" {r['spread_pred']:.3f} | {r['spread_true']:.3f} | "
                f"{r['pose_median_deg']:.1f}° / {r['pose_acc_pi6']:.2f} |")
        if sil:
            line += f" {r['pose_sil_median_deg']:.1f}° / {r['pose_sil_acc_pi6']:.2f} |"
        if stretch:
            line += " " + " / ".join(f"{v:.2f}" for v in r.get("stretch", [])) + " |"
        lines.append(line)
    return lines


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) < 2 or argv[0] in ("-h", "--help"):
        print(__doc__)
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    reports, data = [argv[0], *argv[2:]], argv[1]
    try:
        views = load_views(dataset_info(data, require_meanshape=False), "train")
    except DataError as e:
        print(f"off_catalogue_groups: {data}: {e}", file=sys.stderr)
        return 2
    true = {m: views.voxels[i].numpy() > 0.5 for i, m in enumerate(views.model_ids)}
    for d in reports:
        path = Path(d) / "predictions.npz"
        if not path.is_file():
            print(f"off_catalogue_groups: {path}: not found (run s3d-eval RUN --data {data} "
                  f"--split train --out {d} first)", file=sys.stderr)
            return 2
        try:
            P = read_predictions(path)
            missing = sorted({str(m) for m in P["model_id"]} - set(true))
            if missing:
                raise ValueError(f"{len(missing)} models not in {data}'s train split "
                                 f"(first {missing[0]}): another dataset's report?")
            rows = group_rows(P, true, run_meanshape(Path(d)))
        except ValueError as e:
            print(f"off_catalogue_groups: {path}: {e}", file=sys.stderr)
            return 2
        print(f"{d} (threshold {float(P['threshold']):g}; all views: IoU "
              f"{float(np.mean(P['iou'])):.3f})")
        print("\n".join(markdown(rows)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
