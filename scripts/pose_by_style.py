"""Pose error per procedural style, from s3d-eval's predictions (docs/RESULTS.md).

    .venv/bin/python scripts/pose_by_style.py DATASET_DIR RUN_EVAL_DIR [RUN_EVAL_DIR ...] [--key back]

Groups the test views of each run by one key of the models' generator
parameters (meta.json ``params``, e.g. a chair's ``back`` style; before
stools became their own category, "none" was a stool) and prints their count, median error and Acc pi/6.
"""
import argparse
from collections import defaultdict

import numpy as np

from s3d_data import shards


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--key", default="back")
    args = ap.parse_args()
    style = {s["meta"]["model_id"]: str(s["meta"]["params"].get(args.key))
             for s in shards.iter_samples(args.dataset, "test")}
    print(f"| run | {args.key} | test views | Med-Err | Acc π/6 |")
    print("|---|---|---|---|---|")
    for run in args.runs:
        P = np.load(f"{run}/predictions.npz")
        groups = defaultdict(list)
        for mid, err in zip(P["model_id"], P["pose_err_deg"]):
            groups[style[str(mid)]].append(err)
        for g, errs in sorted(groups.items()):
            e = np.asarray(errs)
            print(f"| {run.rstrip('/').split('/')[-1]} | {g} | {len(e)} | {np.median(e):.1f}° | "
                  f"{(e < 30).mean():.2f} |")


if __name__ == "__main__":
    main()
