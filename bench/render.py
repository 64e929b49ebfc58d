"""Render benchmark: our pipeline against a naive baseline, measured in the
same run on the same models.

    .venv/bin/python bench/render.py [--models 16] [--real DIR] [--backends egl,osmesa]

The naive baseline is what a straightforward script does: per model,
trimesh's voxeliser (``voxelized(pitch).fill()``); per view, a new pyrender
scene and offscreen renderer, a render at the supersampled size, a resize,
and one PNG/EXR/JSON file per image.  Ours is ``s3d-data render``'s code path
(``dataset.render_dataset``) with 1 and 2 worker processes.  Printed: models/s,
views/s, the ratio to the baseline, and seconds per model by stage.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def naive(backend: str, models: int, real: str | None) -> dict:
    """Run in its own process (the GL platform is fixed per process)."""
    os.environ["PYOPENGL_PLATFORM"] = backend
    import numpy as np
    import pyrender
    import trimesh
    from PIL import Image

    from s3d_data import cameras, shards
    from s3d_data.dataset import Slot  # noqa: F401  (same package import cost as ours)
    from s3d_data.frame import normalize
    from s3d_data.meshes import load
    from s3d_data.pipeline import view_cameras
    from s3d_data.sources import list_models

    spec = _spec(models, real)
    refs = list_models(spec)
    out = Path(tempfile.mkdtemp(prefix="s3d-naive-"))
    size, ss = spec.image.size, spec.image.supersample
    start = time.perf_counter()
    views = 0
    for ref in refs:
        mesh, _ = load(ref, spec)
        mesh, _, _ = normalize(mesh)
        vox = mesh.voxelized(pitch=1.0 / spec.voxels.resolution).fill()
        np.save(out / f"{ref.model_id}_voxels.npy", vox.matrix)
        azs, els, K, Rs, ts = view_cameras(spec, ref.model_id)
        Ks = cameras.scale_intrinsics(K, ss)
        for v in range(len(Rs)):
            scene = pyrender.Scene(bg_color=[1, 1, 1, 0], ambient_light=[0.35] * 3)
            scene.add(pyrender.Mesh.from_trimesh(mesh, smooth=False))
            pose = cameras.opengl_pose(Rs[v], ts[v])
            scene.add(pyrender.IntrinsicsCamera(Ks[0, 0], Ks[1, 1], Ks[0, 2], Ks[1, 2],
                                                znear=0.05, zfar=3.0), pose=pose)
            scene.add(pyrender.DirectionalLight(intensity=2.5), pose=pose)
            r = pyrender.OffscreenRenderer(size * ss, size * ss)
            color, depth = r.render(scene)
            r.delete()
            rgb = Image.fromarray(color).resize((size, size), Image.BOX)
            mask = Image.fromarray(((depth > 0) * 255).astype(np.uint8)).resize((size, size), Image.BOX)
            rgb.save(out / f"{ref.model_id}_{v:02d}_rgb.png")
            mask.save(out / f"{ref.model_id}_{v:02d}_mask.png")
            (out / f"{ref.model_id}_{v:02d}_depth.exr").write_bytes(
                shards.encode_exr(depth[::ss, ::ss].astype(np.float32)))
            (out / f"{ref.model_id}_{v:02d}_camera.json").write_text(json.dumps(
                {"K": K.tolist(), "R": Rs[v].tolist(), "t": ts[v].tolist()}))
            views += 1
    seconds = time.perf_counter() - start
    return {"models": len(refs), "views": views, "seconds": seconds}


def ours(backend: str, models: int, real: str | None, workers: int) -> dict:
    from s3d_data.dataset import render_dataset
    spec = _spec(models, real)
    out = Path(tempfile.mkdtemp(prefix="s3d-ours-"))
    s = render_dataset(spec, out, workers=workers, backend=backend, progress=False)
    return {"models": s.models, "views": s.views, "seconds": s.seconds, "times": s.times,
            "rejected": len(s.rejected)}


def _spec(models: int, real: str | None):
    from s3d_data.pipeline import resolve_spec
    from s3d_data.specs import load_spec
    if real:
        category = Path(real).name
        spec_path = ROOT / "render_specs" / f"{category}.toml"
        if not spec_path.exists():
            spec_path = ROOT / "render_specs" / "mug.toml"
        return resolve_spec(load_spec(spec_path), limit=models, source=real)
    return resolve_spec(load_spec(ROOT / "render_specs" / "mug.toml"), limit=models)


def _naive_subprocess(backend, models, real):
    cmd = [sys.executable, __file__, "--naive-only", "--backends", backend, "--models", str(models)]
    if real:
        cmd += ["--real", real]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"naive baseline failed on {backend}: {proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", type=int, default=16, help="models per configuration")
    ap.add_argument("--real", help="a folder of real meshes (e.g. ../shared/meshes/chair)")
    ap.add_argument("--backends", default="egl,osmesa")
    ap.add_argument("--naive-only", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    backends = args.backends.split(",")
    if args.naive_only:
        print(json.dumps(naive(backends[0], args.models, args.real)))
        return
    sets = [("procedural mugs", None)]
    if args.real:
        sets.append((f"real: {args.real}", args.real))
    import platform
    print(f"# render benchmark, {args.models} models per row, {os.cpu_count()} CPUs, "
          f"{platform.processor() or platform.machine()}, python {platform.python_version()}")
    print("| meshes | backend | pipeline | models/s | views/s | vs naive | s/model by stage |")
    print("|---|---|---|---|---|---|---|")
    for label, real in sets:
        for backend in backends:
            base = _naive_subprocess(backend, args.models, real)
            rate0 = base["models"] / base["seconds"]
            print(f"| {label} | {backend} | naive baseline | {rate0:.3f} | "
                  f"{base['views'] / base['seconds']:.1f} | 1.00 | |", flush=True)
            for workers in (1, 2):
                r = ours(backend, args.models, real, workers)
                rate = r["models"] / r["seconds"]
                stages = ", ".join(f"{k} {v / max(1, r['models']):.3f}" for k, v in r["times"].items() if v)
                note = f" ({r['rejected']} rejected)" if r["rejected"] else ""
                print(f"| {label} | {backend} | s3d, {workers} worker{'s' if workers > 1 else ''}{note} | "
                      f"{rate:.3f} | {r['views'] / r['seconds']:.1f} | {rate / rate0:.2f} | {stages} |",
                      flush=True)


if __name__ == "__main__":
    main()
