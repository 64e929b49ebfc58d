"""Render benchmark: our pipeline against the plain loop a competent user
writes, measured in the same run, on the same meshes, with the same outputs.

    .venv/bin/python bench/render.py [--models 30] [--real DIR] [--backends egl,osmesa]
                                     [--workers 1,2] [--naive] [--profile] [--json OUT]

- fair baseline, one process: one pyrender ``OffscreenRenderer`` at the
  supersampled size (256² for 64² images), reused for every view; per model a
  scene with the same mesh, camera, lights and background as ours; per view a
  render, PIL box filters to 64² RGB and mask, every 4th depth sample; trimesh
  voxels (``voxelized(1/32).fill()``, mapped onto our grid as in
  bench/voxelize.py); RGB and mask PNGs, depth EXR, camera JSON and voxels
  written into one tar.  pyrender's own shaders, one sample a supersample as
  ours: pyrender's ``OffscreenRenderer`` draws into a 4-sample multisampled
  framebuffer where the platform has framebuffers (EGL) and not on OSMesa, so
  the loop as installed does four times the rasterising on EGL that it does
  on OSMesa and that ours does; the baseline turns that off (0 samples) so
  both backends compare like for like.
- pyrender as installed (``--msaa-baseline``), kept as what it is: the same
  loop with pyrender's 4-sample multisampling left on (on EGL).
- naive baseline (``--naive``), kept only as what it is: a new scene and a new
  offscreen renderer per view, one file per image.
- ours: ``s3d-data render``'s code path (``dataset.render_dataset``) with
  ``--workers`` worker processes: exact solid voxels, the voxel/mask agreement
  check the baselines do not do, shards with meta and manifest.

Everything is timed around the whole call (worker start-up, listing and the
manifest included); the baselines' and the profile's rows also give the CPU
seconds per model (user + system, llvmpipe's threads included).  The stage columns are seconds per
model: ours summed over its workers (from the run's stage timers), the
baseline's from its own timers.  ``--profile`` adds ours in one process (one
renderer, no executor) with each stage's wall and CPU seconds per model.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import resource
import shutil
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _spec(models: int, real: str | None):
    from s3d_data.pipeline import resolve_spec
    from s3d_data.specs import load_spec
    category = Path(real).name if real else "mug"
    spec_path = ROOT / "render_specs" / f"{category}.toml"
    if not spec_path.exists():
        spec_path = ROOT / "render_specs" / "mug.toml"
    return resolve_spec(load_spec(spec_path), limit=models, source=real)


def _cpu_seconds():
    """User + system seconds of this process and its finished children."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


class _Stages:
    """Wall seconds per named stage, summed over models."""

    def __init__(self):
        self.times = {}
        self._t = time.perf_counter()

    def mark(self, name):
        now = time.perf_counter()
        self.times[name] = self.times.get(name, 0.0) + now - self._t
        self._t = now


def _prepared(ref, spec):
    from s3d_data.frame import normalize
    from s3d_data.meshes import load
    mesh, _ = load(ref, spec)
    return normalize(mesh)[0]


def fair(backend: str, models: int, real: str | None, msaa: bool = False) -> dict:
    """The fair baseline (see the module docstring); run in its own process.
    msaa: leave pyrender's multisampling on (pyrender as installed)."""
    os.environ["PYOPENGL_PLATFORM"] = backend
    import numpy as np
    import pyrender
    from PIL import Image
    if not msaa:
        # the same 0-sample framebuffers as ours (see the module docstring)
        import pyrender.renderer
        from OpenGL import GL

        from s3d_data.render import single_sampled
        single_sampled(pyrender.renderer, GL)

    from s3d_data import cameras, shards
    from s3d_data.pipeline import view_cameras
    from s3d_data.sources import list_models
    sys.path.insert(0, str(ROOT / "bench"))
    from voxelize import baseline as trimesh_voxels

    spec = _spec(models, real)
    img, c, light = spec.image, spec.camera, spec.lighting
    size, ss = img.size, img.supersample
    out = Path(tempfile.mkdtemp(prefix="s3d-fair-")) / "shard.tar"
    cpu0, start = _cpu_seconds(), time.perf_counter()
    refs = list_models(spec)
    renderer = pyrender.OffscreenRenderer(size * ss, size * ss)
    # Lights placed as ours are (the spec's [lighting] frame).
    from s3d_data.render import light_poses
    stages, views, done = _Stages(), 0, 0
    with tarfile.open(out, "w") as tar:
        def add(name, data):
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))

        for ref in refs:
            try:
                mesh = _prepared(ref, spec)
            except Exception:  # the baseline skips what it cannot load
                continue
            stages.mark("load")
            vox = trimesh_voxels(mesh, spec.voxels.resolution)
            stages.mark("voxelize")
            azs, els, K, Rs, ts = view_cameras(spec, ref.model_id)
            Ks = cameras.scale_intrinsics(K, ss)
            scene = pyrender.Scene(bg_color=[*img.background, 0.0], ambient_light=[light.ambient] * 3)
            scene.add(pyrender.Mesh.from_trimesh(mesh, smooth=False))
            cam = scene.add(pyrender.IntrinsicsCamera(Ks[0, 0], Ks[1, 1], Ks[0, 2], Ks[1, 2],
                                                      znear=c.znear, zfar=c.distance + 1.0))
            key = scene.add(pyrender.DirectionalLight(intensity=light.key_intensity))
            fill = scene.add(pyrender.DirectionalLight(intensity=light.fill_intensity))
            files = {"voxels.npy": shards.encode_npy(vox)}
            for v in range(len(Rs)):
                pose = cameras.opengl_pose(Rs[v], ts[v])
                scene.set_pose(cam, pose)
                key_pose, fill_pose = light_poses(pose, light.frame)  # as ours
                scene.set_pose(key, key_pose)
                scene.set_pose(fill, fill_pose)
                color, depth = renderer.render(scene, flags=pyrender.RenderFlags.SKIP_CULL_FACES)
                stages.mark("render")
                rgb = Image.fromarray(color).resize((size, size), Image.BOX)
                mask = Image.fromarray(((depth > 0) * 255).astype(np.uint8)).resize((size, size), Image.BOX)
                near = np.ascontiguousarray(depth[ss // 2::ss, ss // 2::ss], dtype=np.float32)
                stages.mark("downsample")
                for name, im in (("rgb", rgb), ("mask", mask)):
                    buf = io.BytesIO()
                    im.save(buf, format="PNG")
                    files[f"{v:02d}.{name}.png"] = buf.getvalue()
                files[f"{v:02d}.depth.exr"] = shards.encode_exr(near)
                files[f"{v:02d}.camera.json"] = json.dumps(
                    {"azimuth_deg": float(azs[v]), "elevation_deg": float(els[v]), "K": K.tolist(),
                     "R": Rs[v].tolist(), "t": ts[v].tolist()}).encode()
                stages.mark("encode")
                views += 1
            for name, data in files.items():
                add(f"{ref.model_id}.{name}", data)
            stages.mark("write")
            done += 1
    renderer.delete()
    seconds, cpu = time.perf_counter() - start, _cpu_seconds() - cpu0
    shutil.rmtree(out.parent, ignore_errors=True)
    return {"models": done, "views": views, "seconds": seconds, "cpu": cpu, "times": stages.times}


def naive(backend: str, models: int, real: str | None) -> dict:
    """The earlier baseline: a new scene and offscreen renderer per view."""
    os.environ["PYOPENGL_PLATFORM"] = backend
    import numpy as np
    import pyrender
    from PIL import Image

    from s3d_data import cameras, shards
    from s3d_data.pipeline import view_cameras
    from s3d_data.sources import list_models

    spec = _spec(models, real)
    out = Path(tempfile.mkdtemp(prefix="s3d-naive-"))
    size, ss = spec.image.size, spec.image.supersample
    cpu0, start = _cpu_seconds(), time.perf_counter()
    views = done = 0
    for ref in list_models(spec):
        try:
            mesh = _prepared(ref, spec)
        except Exception:
            continue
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
        done += 1
    seconds, cpu = time.perf_counter() - start, _cpu_seconds() - cpu0
    shutil.rmtree(out, ignore_errors=True)
    return {"models": done, "views": views, "seconds": seconds, "cpu": cpu, "times": {}}


def profile(backend: str, models: int, real: str | None) -> dict:
    """Ours in this process: one renderer, ``process_model``'s two halves per
    model, then the shard write.  Stage wall seconds, and the CPU seconds of
    each half (the GL half includes llvmpipe's threads)."""
    from s3d_data import pipeline, shards
    from s3d_data.render import Renderer
    from s3d_data.sources import list_models
    spec = _spec(models, real)
    refs = list_models(spec)
    renderer = Renderer(spec.image.size, spec.image.supersample, backend)
    pipeline.process_model(refs[0], spec, renderer)  # shaders compiled outside the timing
    times, cpu, files = {}, {"load + render": 0.0, "voxelize + agreement + encode": 0.0}, []
    start, cpu0 = time.perf_counter(), _cpu_seconds()
    for ref in refs:
        c = _cpu_seconds()
        rendered = pipeline.render_model(ref, spec, renderer)
        c1 = _cpu_seconds()
        res = pipeline.finish_model(rendered)
        cpu["load + render"] += c1 - c
        cpu["voxelize + agreement + encode"] += _cpu_seconds() - c1
        for k, v in res.times.items():
            times[k] = times.get(k, 0.0) + v
        if res.error is None:
            files.append(res.files)
    t = time.perf_counter()
    out = Path(tempfile.mkdtemp(prefix="s3d-profile-"))
    shards.write_shard(out / "shard.tar", files)
    times["write"] = time.perf_counter() - t
    shutil.rmtree(out, ignore_errors=True)
    renderer.close()
    return {"models": len(files), "views": len(files) * spec.camera.n_views,
            "seconds": time.perf_counter() - start, "cpu": _cpu_seconds() - cpu0,
            "times": times, "cpu_times": cpu}


def ours(backend: str, models: int, real: str | None, workers: int) -> dict:
    from s3d_data.dataset import render_dataset
    spec = _spec(models, real)
    out = Path(tempfile.mkdtemp(prefix="s3d-ours-"))
    start = time.perf_counter()
    s = render_dataset(spec, out, workers=workers, backend=backend, progress=False)
    seconds = time.perf_counter() - start
    shutil.rmtree(out, ignore_errors=True)
    # The workers are children of multiprocessing's fork server, not of this
    # process: their CPU time is not this process's to count.
    return {"models": s.models, "views": s.views, "seconds": seconds, "cpu": None, "times": s.times,
            "rejected": len(s.rejected)}


CHILDREN = {"fair": fair, "fair-msaa": lambda *a: fair(*a, msaa=True), "naive": naive,
            "profile": profile}


def _in_child(kind, backend, models, real):
    """Run ``kind`` in a fresh process (the GL platform is fixed per process,
    and the baselines load pyrender in full, as a user's loop does)."""
    cmd = [sys.executable, __file__, "--child", kind, "--backends", backend, "--models", str(models)]
    if real:
        cmd += ["--real", real]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"{kind} failed on {backend}: {proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _stages(r):
    per = max(1, r["models"])
    return ", ".join(f"{k} {v / per:.3f}" for k, v in r["times"].items() if v)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", type=int, default=30, help="models per row")
    ap.add_argument("--real", help="also a folder of real meshes (e.g. ../shared/meshes/chair)")
    ap.add_argument("--backends", default="egl,osmesa")
    ap.add_argument("--workers", default="1,2", help="worker counts of ours, comma-separated")
    ap.add_argument("--naive", action="store_true", help="also the naive baseline (a renderer per view)")
    ap.add_argument("--msaa-baseline", action="store_true",
                    help="also the plain loop with pyrender's 4-sample multisampling left on (EGL)")
    ap.add_argument("--profile", action="store_true", help="also ours in one process, per stage")
    ap.add_argument("--json", help="write every row's figures to this file")
    ap.add_argument("--child", choices=sorted(CHILDREN), help=argparse.SUPPRESS)
    args = ap.parse_args()
    backends = args.backends.split(",")
    if args.child:
        print(json.dumps(CHILDREN[args.child](backends[0], args.models, args.real)))
        return
    import platform

    from s3d_data.files import cpu_model
    print(f"# render benchmark: {args.models} models per row, {os.cpu_count()} CPUs ({cpu_model()}), "
          f"python {platform.python_version()}, load average {os.getloadavg()[0]:.2f} at the start")
    print("| meshes | backend | pipeline | models/s | views/s | vs fair baseline | CPU s/model | s/model by stage |")
    print("|---|---|---|---|---|---|---|---|")
    rows = []

    def row(label, backend, name, r, base):
        rate = r["models"] / r["seconds"]
        ratio = rate / (base["models"] / base["seconds"]) if base else 1.0
        cpu = f"{r['cpu'] / max(1, r['models']):.3f}" if r["cpu"] is not None else "–"
        rows.append({"meshes": label, "backend": backend, "pipeline": name, "ratio": ratio, **r})
        print(f"| {label} | {backend} | {name} | {rate:.3f} | {r['views'] / r['seconds']:.1f} | "
              f"{ratio:.2f} | {cpu} | {_stages(r)} |", flush=True)

    sets = [("procedural mugs", None)] + ([(f"real: {Path(args.real).name}", args.real)] if args.real else [])
    for label, real in sets:
        for backend in backends:
            base = _in_child("fair", backend, args.models, real)
            row(label, backend, "fair baseline (1 process)", base, None)
            if args.msaa_baseline:
                row(label, backend, "plain loop, pyrender as installed (4x MSAA on EGL)",
                    _in_child("fair-msaa", backend, args.models, real), base)
            if args.naive:
                row(label, backend, "naive baseline (a renderer per view)",
                    _in_child("naive", backend, args.models, real), base)
            for workers in map(int, args.workers.split(",")):
                r = ours(backend, args.models, real, workers)
                name = f"s3d, {workers} worker{'s' if workers > 1 else ''}"
                if r["rejected"]:
                    name += f" ({r['rejected']} rejected)"
                row(label, backend, name, r, base)
            if args.profile:
                p = _in_child("profile", backend, args.models, real)
                row(label, backend, "s3d in one process (profile)", p, base)
                per = max(1, p["models"])
                print("|  |  | profile: CPU s/model by stage |  |  |  |  | " + ", ".join(
                    f"{k} {v / per:.3f}" for k, v in p["cpu_times"].items() if v) + " |", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
