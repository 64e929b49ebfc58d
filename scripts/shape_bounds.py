"""What the shape basis can represent, and what one silhouette tells through it.

    python scripts/shape_bounds.py DATASET_DIR [--ks 4,8,16,32,64,128] [--fit-k 32]
                                   [--priors 0,1e-4,1e-3] [--views 40]

Prints two tables (markdown), no network involved:

- the basis bound: the test split's true voxels projected onto the first K
  modes of the train split's (``s3d_data.meanshape.shape_basis``), the
  mean voxel IoU of the reconstruction at the best threshold, per K;
- the single-view fit: for ``--views`` test views, the K coefficients that
  make the projection through the *true* camera match that view's mask
  (silhouette L2 + prior * mean(c^2), Adam, 150 steps), the 3D IoU of the
  fitted shape, per prior.  This is what a perfect pose and a perfect
  optimiser would give one silhouette at a time, without learning across
  instances.

docs/TRAINING.md quotes both.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from s3d_data.meanshape import shape_basis  # noqa: E402
from s3d_model import metrics as E  # noqa: E402
from s3d_model.data import dataset_info, load_views  # noqa: E402
from s3d_model.projection import project_silhouette  # noqa: E402

THRESHOLDS = (0.2, 0.3, 0.4, 0.5, 0.6)


def best_iou(pred, gt):
    """(mean voxel IoU, threshold) at the best of THRESHOLDS."""
    return max((float(np.mean(E.voxel_iou(pred, gt, th))), th) for th in THRESHOLDS)


def basis_bound(train, test, meanshape, k):
    """Mean IoU of the test shapes' reconstruction from k modes."""
    B = shape_basis(train, meanshape, k).reshape(k, -1).astype(np.float64)
    X = test.reshape(len(test), -1) - meanshape.reshape(1, -1)
    c = np.linalg.lstsq(B.T, X.T, rcond=None)[0]                  # (k, M)
    V = np.clip(meanshape.reshape(1, -1) + (B.T @ c).T, 0.0, 1.0).reshape(test.shape)
    return best_iou(V, test)


def single_view_fit(batch, meanshape, basis, prior, steps=150):
    """3D IoU of the coefficients fitted to each view's mask through its true camera."""
    ms = torch.from_numpy(meanshape).float()
    Bs = torch.from_numpy(basis).float().flatten(1)
    n, size = meanshape.shape[0], batch["mask"].shape[-1]
    c = torch.zeros(len(batch["mask"]), len(Bs), requires_grad=True)
    opt = torch.optim.Adam([c], 0.05)
    for _ in range(steps):
        V = (ms + (c @ Bs).reshape(-1, n, n, n)).clamp(0, 1)
        sil = project_silhouette(V, batch["K"], batch["R"], batch["t"], size, n)
        loss = ((sil - batch["mask"]) ** 2).mean() + prior * (c ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    V = (ms + (c.detach() @ Bs).reshape(-1, n, n, n)).clamp(0, 1).numpy()
    return best_iou(V, batch["voxels"].numpy().astype(np.float32))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("--ks", default="4,8,16,32,64,128")
    ap.add_argument("--fit-k", type=int, default=32)
    ap.add_argument("--priors", default="0,1e-4,1e-3")
    ap.add_argument("--views", type=int, default=40)
    a = ap.parse_args(argv)
    torch.manual_seed(0)
    info = dataset_info(a.dataset)
    ms = info.meanshape.astype(np.float64)
    train = load_views(info, "train", 1, 0).voxels.numpy()
    te = load_views(info, "test", 2, 0)
    test = te.voxels.numpy().astype(np.float64)
    print(f"{info.category}: {len(train)} train, {len(test)} test models; mean shape "
          f"{best_iou(np.broadcast_to(ms, test.shape), test)[0]:.3f}\n")
    print("| modes K | reconstruction IoU (threshold) |\n|---|---|")
    for k in (int(x) for x in a.ks.split(",")):
        iou, th = basis_bound(train, test, ms, k)
        print(f"| {k} | {iou:.3f} ({th:g}) |")
    idx = torch.arange(0, len(te.mask), max(1, len(te.mask) // a.views))[:a.views]
    batch = te.batch(idx, "cpu", 32)
    basis = shape_basis(train, ms, a.fit_k)
    gt = batch["voxels"].numpy().astype(np.float32)
    print(f"\n| single view, K = {a.fit_k}, true camera: prior | fitted IoU | mean shape "
          f"on the same views |\n|---|---|---|")
    ms_same = best_iou(np.broadcast_to(ms, gt.shape).astype(np.float32), gt)[0]
    for prior in (float(x) for x in a.priors.split(",")):
        print(f"| {prior:g} | {single_view_fit(batch, ms.astype(np.float32), basis, prior)[0]:.3f}"
              f" | {ms_same:.3f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
