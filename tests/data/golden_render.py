"""Render the golden scenes with one backend (run as a script, one backend per
process).  ``python tests/data/golden_render.py BACKEND OUT.npz`` writes the
images; ``--update`` also rewrites the golden PNGs in tests/data/golden/."""

import os
import sys
from pathlib import Path

import numpy as np

GOLDEN = Path(__file__).with_name("golden")
VIEWS = [(30.0, 20.0), (200.0, 35.0)]


def render(backend):
    from s3d_data import cameras, procedural
    from s3d_data.frame import normalize
    from s3d_data.render import Renderer, downsample
    mesh = normalize(procedural.generate("mug", 0, 1)[0])[0]
    K = cameras.intrinsics(64, 52.0)
    Rs, ts = zip(*(cameras.extrinsics(a, e, 2.0) for a, e in VIEWS))
    r = Renderer(64, 4, backend)
    color, depth = r.render(mesh, K, np.stack(Rs), np.stack(ts), zfar=3.0)
    rgb, mask, depth = downsample(color, depth, 4)
    return {"rgb": rgb, "mask": mask, "depth": depth, "gl_renderer": r.gl_renderer}


if __name__ == "__main__":
    backend, out = sys.argv[1], sys.argv[2]
    os.environ["PYOPENGL_PLATFORM"] = backend
    images = render(backend)
    np.savez(out, **images)
    if "--update" in sys.argv:
        from PIL import Image
        GOLDEN.mkdir(exist_ok=True)
        for i in range(len(VIEWS)):
            Image.fromarray(images["rgb"][i]).save(GOLDEN / f"mug_view{i}_rgb.png")
            Image.fromarray(np.rint(images["mask"][i] * 255).astype(np.uint8)).save(
                GOLDEN / f"mug_view{i}_mask.png")
