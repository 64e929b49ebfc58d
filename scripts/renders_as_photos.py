"""The views of a rendered dataset as photo and mask files, as a robot's
camera and a segmenter would give them: the input of ``s3d-data images``
for an image-only fine-tuning set (issue 15, item 5: fine-tune on real
meshes' silhouettes only, no voxels, no pose).

    .venv/bin/python scripts/renders_as_photos.py DATASET_DIR --out DIR [--split train --split val]

Writes DIR/photos/<model>_<view>.png (the render's RGB as it is) and
DIR/masks/<model>_<view>.png (its mask, 8-bit), for every view of the
chosen splits (default: train and val, so that the dataset's test split stays
unseen).  Then, e.g.:

    s3d-data images DIR/photos --mask DIR/masks --category chair --fill F --out IMGS

with F the fill ``s3d-predict`` uses for the run to fine-tune (pose.json,
``input.fill``), and ``s3d-train IMGS/chair --init RUN``.
"""

import argparse
import sys
from pathlib import Path

import numpy as np

from s3d_data import DatasetError, iter_views
from s3d_data.files import atomic_write_bytes, png_bytes


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset", type=Path, help="a rendered dataset (manifest.json, shards)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--split", action="append", choices=("train", "val", "test"),
                    help="splits to write (repeat; default train and val)")
    args = ap.parse_args(argv)
    splits = args.split or ["train", "val"]
    photos, masks = args.out / "photos", args.out / "masks"
    photos.mkdir(parents=True, exist_ok=True)
    masks.mkdir(parents=True, exist_ok=True)
    n = 0
    try:
        for split in splits:
            for v in iter_views(args.dataset, split):
                name = f"{v['model_id']}_{int(v['view']):02d}.png"
                atomic_write_bytes(photos / name, png_bytes(v["rgb"]))
                m8 = np.rint(np.clip(v["mask"], 0, 1) * 255).astype(np.uint8)
                atomic_write_bytes(masks / name, png_bytes(m8))
                n += 1
    except DatasetError as e:
        print(f"renders_as_photos: {e}", file=sys.stderr)
        return 2
    print(f"{n} views of {', '.join(splits)} -> {photos}, {masks}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
