"""The render pipeline's speed levers, each measured against what it replaced,
in one run on the same meshes: docs/BENCHMARKS.md, "Levers".

    .venv/bin/python bench/levers.py [--base REV] [--models 12] [--real DIR]
                                     [--stages] [--runs] [--run-models 30]

--stages (CPU seconds per model in this process, best of --repeats, each
pair of implementations alternating; "same" says whether the outputs are
equal bit for bit):
- render: the stage as it was at --base (pyrender's render per view and
  ``downsample``), the same with our shader (the light counts as constants),
  and ours (``Renderer.render_images``); then supersampling 3 and 2 against
  4, with the masks' soft IoU against those at 4 (EGL).
- agreement: --base's silhouettes (faces one by one, a sample window per
  face) and per-view sums against ours.
- voxelize: --base's voxeliser against ours.
- encode: PNG compression levels and EXR codecs on the images of the
  models (decoded values are equal; bytes per model given).

--runs (whole ``render_dataset`` calls, wall seconds, best of --repeats,
--run-models mugs, variants alternating, 2 workers): ours against llvmpipe
rendering in the calling thread (LP_NUM_THREADS=0) and against BLAS/OpenMP
pools of 2 threads per worker instead of 1.

--base is a git revision of this repository (the code before the levers).
"""

from __future__ import annotations

import argparse
import io
import os
import subprocess
import sys
import tempfile
import time
import types
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _module_at(rev, path, name):
    """A module of this repository as it was at ``rev``."""
    src = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:{path}"], capture_output=True,
                         text=True, check=True).stdout
    mod = types.ModuleType(name)
    exec(compile(src.replace("from .", "from s3d_data."), f"{rev}:{path}", "exec"), mod.__dict__)
    return mod


def _prepared(models, real):
    from s3d_data.frame import normalize
    from s3d_data.meshes import load
    from s3d_data.pipeline import resolve_spec, view_cameras
    from s3d_data.sources import list_models
    from s3d_data.specs import load_spec
    category = Path(real).name if real else "mug"
    spec = resolve_spec(load_spec(ROOT / "render_specs" / f"{category}.toml"), limit=models, source=real)
    out = []
    for ref in list_models(spec):
        try:
            mesh, _ = load(ref, spec)
        except Exception:
            continue
        out.append((normalize(mesh)[0], view_cameras(spec, ref.model_id)))
    return spec, out


def _best(fns, repeats):
    """{name: (best CPU seconds per call of the whole list, outputs)}, alternating."""
    best, outs = {k: float("inf") for k in fns}, {}
    for _ in range(repeats):
        for name, fn in fns.items():
            t = time.process_time()
            outs[name] = fn()
            best[name] = min(best[name], time.process_time() - t)
    return best, outs


def _same(a, b):
    import numpy as np
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return np.array_equal(a, b)


def stages(base, models, real, repeats, label):
    import numpy as np

    from s3d_data import agreement, render, shards
    from s3d_data.voxelize import voxelize
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    spec, data = _prepared(models, real)
    n = len(data)
    kw = dict(zfar=spec.camera.distance + 1.0)
    rows = []

    def row(stage, variant, seconds, ref=None, same=None, note=""):
        ratio = f"{ref / seconds:.2f}" if ref else "1.00"
        same = "" if same is None else ("yes" if same else "no")
        rows.append(f"| {label} | {stage} | {variant} | {seconds / n * 1000:.1f} | {ratio} | {same} | {note} |")
        print(rows[-1], flush=True)

    old_render = _module_at(base, "s3d_data/render.py", "render_before")
    ss = spec.image.supersample
    before = old_render.Renderer(spec.image.size, ss, "egl")
    # --base's path with only the shader's light counts made constants.
    shader = old_render.Renderer(spec.image.size, ss, "egl")
    shader._gl._renderer._program_cache = render._scene_shaders()
    ours = render.Renderer(spec.image.size, ss, "egl")

    def run(fn):
        return lambda: [fn(mesh, K, Rs, ts) for mesh, (_, _, K, Rs, ts) in data]

    def old_path(r):
        return run(lambda m, K, R, t: old_render.downsample(*r.render(m, K, R, t, **kw), ss))

    t, o = _best({
        "before": old_path(before),
        "shader": old_path(shader),
        "ours": run(lambda m, K, R, t: ours.render_images(m, K, R, t, **kw)),
    }, repeats)
    row("render", f"{base}: pyrender's render per view, downsample", t["before"])
    row("render", "shader with the light counts as constants (kept)", t["shader"], t["before"],
        _same(o["shader"], o["before"]))
    row("render", "+ one draw loop per model, images from the raw buffers (kept)", t["ours"],
        t["before"], _same(o["ours"], o["before"]))
    images = o["ours"]
    for factor in (3, 2):
        r = render.Renderer(spec.image.size, factor, "egl")
        tt, oo = _best({"ss": run(lambda m, K, R, t: r.render_images(m, K, R, t, **kw))}, repeats)
        ious = []
        for a, b in zip(images, oo["ss"]):
            m4, mf = np.rint(a[1] * 255) / 255, np.rint(b[1] * 255) / 255
            ious.append(np.minimum(m4, mf).sum() / np.maximum(m4, mf).sum())
        row("render", f"supersample {factor} instead of {ss} (not kept)", tt["ss"], t["ours"], None,
            f"mask soft IoU vs {ss}: mean {np.mean(ious):.4f}, min {np.min(ious):.4f}")
        r.close()
    ours.close()

    vox = [voxelize(m.vertices, m.faces, spec.voxels.resolution, spec.voxels.close_holes) for m, _ in data]
    masks = [(np.rint(im[1] * 255) / 255).astype(np.float32) for im in images]
    old_agree = _module_at(base, "s3d_data/agreement.py", "agreement_before")
    size = spec.image.size

    def agree_before():
        out = []
        for v, mk, (_, (_, _, K, Rs, ts)) in zip(vox, masks, data):
            sil = old_agree.voxel_silhouettes(v, K, Rs, ts, size, ss)
            out.append([old_agree.agreement(mk[i], sil[i]) for i in range(len(Rs))])
        return out

    def agree_ours():
        out = []
        for v, mk, (_, (_, _, K, Rs, ts)) in zip(vox, masks, data):
            iou, cov = agreement.agreements(mk, agreement.voxel_silhouettes(v, K, Rs, ts, size, ss))
            out.append([(float(a), float(b)) for a, b in zip(iou, cov)])
        return out

    t, o = _best({"before": agree_before, "ours": agree_ours}, repeats)
    row("agreement", f"{base}: faces one by one, per-view sums", t["before"])
    row("agreement", "merged rectangles, sample runs, all views at once (kept)", t["ours"], t["before"],
        o["ours"] == o["before"])

    old_vox = _module_at(base, "s3d_data/voxelize.py", "voxelize_before")
    res, close = spec.voxels.resolution, spec.voxels.close_holes
    t, o = _best({
        "before": lambda: [old_vox.voxelize(m.vertices, m.faces, res, close) for m, _ in data],
        "ours": lambda: [voxelize(m.vertices, m.faces, res, close) for m, _ in data],
    }, repeats)
    row("voxelize", f"{base}", t["before"])
    row("voxelize", "per-triangle constants, skipped tests, winding products (kept)", t["ours"],
        t["before"], _same(o["ours"], o["before"]))

    import OpenEXR
    from PIL import Image

    def png(level):
        def enc():
            total = 0
            for rgb, mask, _ in images:
                for v in range(len(rgb)):
                    for im in (rgb[v], np.rint(mask[v] * 255).astype(np.uint8)):
                        buf = io.BytesIO()
                        Image.fromarray(im).save(buf, format="PNG", compress_level=level)
                        total += len(buf.getvalue())
            return total
        return enc

    def exr(codec):
        def enc():
            total = 0
            for _, _, depth in images:
                for d in depth:
                    buf = io.BytesIO()
                    OpenEXR.File({"compression": codec, "type": OpenEXR.scanlineimage},
                                 {"Z": np.ascontiguousarray(d)}).write(buf)
                    total += len(buf.getvalue())
            return total
        return enc

    t, o = _best({f"png{k}": png(k) for k in (6, 1, 0)}, repeats)
    for k in (6, 1, 0):
        row("encode", f"RGB + mask PNG, compression level {k}" + (" (kept)" if k == 6 else " (not kept)"),
            t[f"png{k}"], t["png6"] if k != 6 else None, None, f"{o[f'png{k}'] / n / 1024:.1f} KiB/model")
    codecs = {"ZIP": OpenEXR.ZIP_COMPRESSION, "RLE": OpenEXR.RLE_COMPRESSION, "none": OpenEXR.NO_COMPRESSION}
    t, o = _best({k: exr(c) for k, c in codecs.items()}, repeats)
    for k in codecs:
        row("encode", f"depth EXR, {k}" + (" (kept)" if k == "ZIP" else " (not kept)"), t[k],
            t["ZIP"] if k != "ZIP" else None, None, f"{o[k] / n / 1024:.1f} KiB/model")
    _ = shards  # the encoders the pipeline uses are shards.encode_png/encode_exr (level 6, ZIP)
    return rows


RUNNER = """
import sys, tempfile, time
sys.path.insert(0, {root!r})
from s3d_data import dataset
from s3d_data.pipeline import resolve_spec
from s3d_data.specs import load_spec
if __name__ == "__main__":
    spec = resolve_spec(load_spec({spec!r}), limit={models})
    t = time.perf_counter()
    dataset.render_dataset(spec, tempfile.mkdtemp(prefix="s3d-lever-"), workers={workers},
                           backend="egl", progress=False)
    print(time.perf_counter() - t)
"""
_BLAS2 = {"OMP_NUM_THREADS": "2", "OPENBLAS_NUM_THREADS": "2", "MKL_NUM_THREADS": "2"}
RUN_VARIANTS = [  # (workers, extra environment, label)
    (2, {}, "ours"), (2, {"LP_NUM_THREADS": "0"}, "LP_NUM_THREADS=0 (not kept)"),
    (2, _BLAS2, "BLAS/OpenMP pools of 2 threads per worker (ours: 1)"),
]


def runs(models, repeats):
    """Whole render_dataset calls of the RUN_VARIANTS, alternating; best wall seconds."""
    import shutil
    best = [float("inf")] * len(RUN_VARIANTS)
    for _ in range(repeats):
        for k, (w, extra, _) in enumerate(RUN_VARIANTS):
            code = RUNNER.format(root=str(ROOT), models=models, workers=w,
                                 spec=str(ROOT / "render_specs" / "mug.toml"))
            out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                                 env=dict(os.environ, **extra))
            if out.returncode != 0:
                raise RuntimeError(out.stderr[-2000:])
            best[k] = min(best[k], float(out.stdout.split()[-1]))
            print(f"# {RUN_VARIANTS[k][2]}: {float(out.stdout.split()[-1]):.2f} s", flush=True)
    for path in Path(tempfile.gettempdir()).glob("s3d-lever-*"):
        shutil.rmtree(path, ignore_errors=True)
    rows = []
    for k, (w, _, label) in enumerate(RUN_VARIANTS):
        ref = best[next(i for i, v in enumerate(RUN_VARIANTS) if v[0] == w)]
        rows.append(f"| {w} | {label} | {best[k]:.2f} | {models / best[k]:.2f} | {ref / best[k]:.2f} |")
        print(rows[-1], flush=True)
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--base", default="0c3a2f0", help="git revision before the levers")
    ap.add_argument("--models", type=int, default=12, help="models for --stages")
    ap.add_argument("--real", help="also --stages on a folder of real meshes")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--stages", action="store_true")
    ap.add_argument("--runs", action="store_true")
    ap.add_argument("--run-models", type=int, default=30)
    args = ap.parse_args()
    from s3d_data.files import cpu_model
    print(f"# levers: {os.cpu_count()} CPUs ({cpu_model()}), load average "
          f"{os.getloadavg()[0]:.2f} at the start")
    if args.stages:
        print("| meshes | stage | variant | CPU ms/model | speed-up | same output | note |")
        print("|---|---|---|---|---|---|---|")
        stages(args.base, args.models, None, args.repeats, "procedural mugs")
        if args.real:
            stages(args.base, args.models, args.real, args.repeats, f"real: {Path(args.real).name}")
    if args.runs:
        print("| workers | variant | seconds | models/s | vs ours |")
        print("|---|---|---|---|---|")
        runs(args.run_models, args.repeats)
    print(f"# load average {os.getloadavg()[0]:.2f} at the end")


if __name__ == "__main__":
    main()
