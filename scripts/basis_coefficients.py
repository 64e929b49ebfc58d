"""How well a run's network reads the shape basis from the image.

    python scripts/basis_coefficients.py RUN_DIR DATA_DIR [--split test] [--modes 8]

For one view per instance of the split: the basis coefficients c the
network predicts against the true shape's (its voxels projected on the same
modes about the mean shape), per mode -- the spread of each (the train
shapes' have unit variance), their correlation, the slope of true on
predicted (below 1: the predictions vary more than what they get right) --,
R^2 over all modes, and the IoU and spread of the truth projected on the
basis (the basis's ceiling) beside the network's.  docs/TRAINING.md ("The
test-time fit") quotes it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from s3d_model import metrics as E  # noqa: E402
from s3d_model.evaluate import open_subject  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run")
    ap.add_argument("data")
    ap.add_argument("--split", default="test")
    ap.add_argument("--modes", type=int, default=8)
    a = ap.parse_args(argv)
    sub = open_subject(a.run, a.data, a.split, "val", 1, 0, None, "cpu", lambda *m: None,
                       fit="none")
    m = sub.model
    if m.basis_head is None:
        print(f"{a.run}: the network has no shape basis")
        return 2
    B = m.basis.cpu().numpy().astype(np.float64)                      # (K, N^3)
    ms = m.meanshape.cpu().numpy().reshape(-1).astype(np.float64)
    with torch.no_grad():
        c = m.coefficients(m.encode(sub.test.rgb)).cpu().numpy().astype(np.float64)
    T = sub.test.voxels[sub.test.model_index].reshape(len(c), -1).numpy()
    ct = (T - ms) @ B.T / (B ** 2).sum(1)
    print(f"{a.run} ({a.split}, {len(c)} views)\n\n| mode | std predicted | std true | "
          "correlation | slope true ~ predicted |\n|---|---|---|---|---|")
    for k in range(min(a.modes, len(B))):
        slope = np.cov(c[:, k], ct[:, k])[0, 1] / max(c[:, k].var(), 1e-12)
        print(f"| {k} | {c[:, k].std():.2f} | {ct[:, k].std():.2f} | "
              f"{np.corrcoef(c[:, k], ct[:, k])[0, 1]:+.2f} | {slope:.2f} |")
    r2 = 1 - ((c - ct) ** 2).sum() / ((ct - ct.mean(0)) ** 2).sum()
    print(f"\nR^2 of the predicted coefficients, all {len(B)} modes: {r2:.3f}")
    gt = T > 0.5
    for name, coeffs in (("truth projected on the basis", ct), ("network", c)):
        V = np.clip(ms + coeffs @ B, 0, 1).reshape(-1, *sub.test.voxels.shape[1:])
        th, _ = E.choose_threshold(V, gt.reshape(V.shape))
        print(f"{name}: IoU {np.mean(E.voxel_iou(V, gt.reshape(V.shape), th)):.3f} "
              f"(threshold {th:g}, on this split), spread {E.shape_spread(V > th):.3f}")
    print(f"true shapes: spread {E.shape_spread(gt.reshape(V.shape)):.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
