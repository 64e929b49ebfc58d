"""The render stage alone, in one process: seconds per model of
``Renderer.render_images`` on procedural models, and a digest of the
images, so two checkouts can be compared for speed and for bytes.

    .venv/bin/python bench/render_stage.py [--category mug] [--models 30]
                                           [--backend egl] [--repeats 3]
    # another checkout, with this repository's venv:
    cd OTHER && /path/to/.venv/bin/python -c "import runpy, sys; \\
        sys.argv = ['x', '--models', '30']; \\
        runpy.run_path('/path/to/bench/render_stage.py', run_name='__main__')"

(Run the other checkout's code from its own folder as above: the venv's
editable install points at this repository, the current folder comes first.)
Meshes: models 0 .. --models-1 of ``render_specs/<category>.toml``, made and
normalised before the clock starts; cameras as the pipeline draws them
(``pipeline.view_cameras``).  Each repeat renders them all once with one
renderer; the first model of the first repeat (shader compiles) is left out.
The digest is sha256 over every model's rgb, mask and depth bytes; equal
digests are equal images.  The machine should be otherwise quiet: with one
worker llvmpipe's threads use every core.
"""

from __future__ import annotations

import argparse
import hashlib
import time

import s3d_data
from s3d_data import procedural
from s3d_data.frame import normalize
from s3d_data.pipeline import render_options, view_cameras
from s3d_data.render import Renderer
from s3d_data.specs import load_spec


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--category", default="mug")
    ap.add_argument("--models", type=int, default=30)
    ap.add_argument("--backend", default="egl", choices=("egl", "osmesa"))
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)

    spec = load_spec(f"render_specs/{args.category}.toml")
    ids = [procedural.model_id(args.category, i) for i in range(args.models)]
    meshes = [normalize(procedural.generate(args.category, spec.seed, i)[0])[0]
              for i in range(args.models)]
    cams = [view_cameras(spec, mid) for mid in ids]
    renderer = Renderer(spec.image.size, spec.image.supersample, args.backend)
    kw = render_options(spec)
    renderer.render_images(meshes[0], *cams[0][2:], **kw)  # compile the shaders
    times, digest = [], None
    for _ in range(args.repeats):
        h = hashlib.sha256()
        t = time.perf_counter()
        for mesh, (_, _, K, Rs, ts) in zip(meshes, cams):
            for a in renderer.render_images(mesh, K, Rs, ts, **kw):
                h.update(a.tobytes())
        times.append((time.perf_counter() - t) / args.models)
        digest = h.hexdigest()[:16]
    renderer.close()
    print(f"{s3d_data.__file__.rsplit('/', 2)[0]}: {args.category}, {args.models} models, "
          f"{args.backend} ({renderer.gl_renderer}): render s/model "
          f"{' '.join(f'{x:.4f}' for x in times)} (best {min(times):.4f}); images {digest}")


if __name__ == "__main__":
    main()
