"""Render benchmark against Blender: Cycles on the same meshes, the same
cameras and lights, writing RGBA images only, against ``s3d-data render``
writing everything (images, masks, depth, voxels, the agreement check,
shards, manifest), in the same run.

    .venv/bin/python bench/blender.py [--models 30] [--workers 2] [--samples 16]
                                      [--blender blender] [--backend auto]
                                      [--repeats 1] [--keep]

Both sides are timed as whole commands (start-up included), in turn,
--repeats times (each pair's ratio, and their median):
- ours: ``s3d-data render render_specs/mug.toml --limit N --workers W``;
- Blender: ``blender -b --factory-startup -P bench/blender.py -- JOB``, which
  imports the N prepared meshes (the procedural mugs, normalised as ours,
  exported as OBJ before the timing), and per view sets the camera (our K,
  R, t: 52 degrees, 64 x 64 pixels), two sun lights along our key and fill
  directions and renders with Cycles on the CPU at --samples samples
  (denoising off, persistent data on, transparent film) to an RGBA PNG.

Without Blender on PATH (Debian: ``apt-get install blender``) it prints why
and exits 0.  This file is also the script Blender runs (it then finds bpy).
"""

from __future__ import annotations

import json
import sys

try:
    import bpy  # noqa: F401  (inside Blender)
except ImportError:
    bpy = None


def blender_main(job_path):
    """Inside Blender: render every view of the job."""
    import bpy
    from mathutils import Matrix
    job = json.load(open(job_path))
    scene = bpy.context.scene
    for obj in list(scene.objects):
        bpy.data.objects.remove(obj, do_unlink=True)
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = job["samples"]
    scene.cycles.use_denoising = False
    scene.render.use_persistent_data = True
    scene.render.film_transparent = True
    scene.render.resolution_x = scene.render.resolution_y = job["size"]
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = "PNG"
    scene.render.image_settings.color_mode = "RGBA"
    world = bpy.data.worlds.new("ambient")
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Strength"].default_value = job["ambient"]
    scene.world = world
    cam_data = bpy.data.cameras.new("camera")
    cam_data.sensor_fit = "HORIZONTAL"
    cam_data.angle = job["fov_rad"]
    cam_data.clip_start, cam_data.clip_end = job["znear"], job["zfar"]
    camera = bpy.data.objects.new("camera", cam_data)
    scene.collection.objects.link(camera)
    scene.camera = camera
    suns = []
    for name, strength in (("key", job["key"]), ("fill", job["fill"])):
        data = bpy.data.lights.new(name, "SUN")
        data.energy = strength
        sun = bpy.data.objects.new(name, data)
        scene.collection.objects.link(sun)
        suns.append(sun)
    for model in job["models"]:
        bpy.ops.wm.obj_import(filepath=model["obj"], forward_axis="Y", up_axis="Z")  # as written
        mesh = bpy.context.selected_objects[0]
        material = bpy.data.materials.new(model["id"])
        material.diffuse_color = model["color"]
        material.use_nodes = True
        material.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = model["color"]
        mesh.data.materials.clear()
        mesh.data.materials.append(material)
        for view in model["views"]:
            camera.matrix_world = Matrix(view["camera"])
            for sun, pose in zip(suns, view["lights"]):
                sun.matrix_world = Matrix(pose)
            scene.render.filepath = view["out"]
            bpy.ops.render.render(write_still=True)
        bpy.data.objects.remove(mesh, do_unlink=True)


def main():
    import argparse
    import os
    import shutil
    import subprocess
    import tempfile
    import time
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    sys.path.insert(0, str(root))
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", type=int, default=30)
    ap.add_argument("--workers", type=int, default=2, help="workers of ours")
    ap.add_argument("--repeats", type=int, default=1,
                    help="pairs of runs, ours then Blender in turn (the median ratio is printed)")
    ap.add_argument("--samples", type=int, default=16, help="Cycles samples per pixel")
    ap.add_argument("--blender", default="blender", help="the Blender executable")
    ap.add_argument("--backend", default="auto", help="GL backend of ours")
    ap.add_argument("--keep", action="store_true", help="keep both sides' outputs (printed path)")
    args = ap.parse_args()
    blender = shutil.which(args.blender)
    if blender is None:
        print(f"skipped: no Blender executable {args.blender!r} on PATH "
              "(Debian: apt-get install blender); nothing measured")
        return
    import numpy as np

    from s3d_data import cameras
    from s3d_data.frame import normalize
    from s3d_data.meshes import load
    from s3d_data.files import cpu_model
    from s3d_data.pipeline import resolve_spec, view_cameras
    from s3d_data.render import light_poses
    from s3d_data.sources import list_models
    from s3d_data.specs import load_spec

    spec_path = root / "render_specs" / "mug.toml"
    spec = resolve_spec(load_spec(spec_path), limit=args.models)
    work = Path(tempfile.mkdtemp(prefix="s3d-blender-"))
    models = []
    for ref in list_models(spec):
        mesh, _ = load(ref, spec)
        mesh = normalize(mesh)[0]
        obj = work / f"{ref.model_id}.obj"
        obj.write_text(mesh.export(file_type="obj", include_color=False, include_normals=False))
        color = list(np.asarray(mesh.visual.face_colors, float).mean(axis=0) / 255.0)
        azs, els, K, Rs, ts = view_cameras(spec, ref.model_id)
        views = []
        for v in range(len(Rs)):
            pose = cameras.opengl_pose(Rs[v], ts[v])
            views.append({"camera": pose.tolist(), "out": str(work / f"{ref.model_id}_{v:02d}.png"),
                          "lights": [p.tolist() for p in light_poses(pose, spec.lighting.frame)]})
        models.append({"id": ref.model_id, "obj": str(obj), "color": color, "views": views})
    c, light = spec.camera, spec.lighting
    job = {"samples": args.samples, "size": spec.image.size, "fov_rad": float(np.radians(c.fov_deg)),
           "znear": c.znear, "zfar": c.distance + 1.0, "ambient": light.ambient,
           "key": light.key_intensity, "fill": light.fill_intensity, "models": models}
    job_path = work / "job.json"
    job_path.write_text(json.dumps(job))
    version = subprocess.run([blender, "--version"], capture_output=True, text=True).stdout.split("\n")[0]

    def timed(cmd, **kw):
        t = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, **kw)
        if proc.returncode != 0:
            raise RuntimeError(f"{cmd[0]} failed: {(proc.stderr or proc.stdout)[-2000:]}")
        return time.perf_counter() - t

    def ours_cmd(k):
        cmd = [str(Path(sys.executable).with_name("s3d-data")), "render", str(spec_path),
               "--out", str(work / f"ours{k}"), "--limit", str(args.models), "--workers",
               str(args.workers), "--backend", args.backend, "--quiet"]
        if not Path(cmd[0]).exists():
            cmd = [sys.executable, "-m", "s3d_data.cli"] + cmd[1:]
        return cmd

    env = dict(os.environ, PYTHONPATH=str(root))
    pairs = []  # (ours, Blender) seconds, run in turn so a drifting machine moves both
    for k in range(args.repeats):
        t_ours = timed(ours_cmd(k), env=env)
        t_blender = timed([blender, "-b", "--factory-startup", "-P", __file__, "--", str(job_path)])
        pairs.append((t_ours, t_blender))
    written = len(list(work.glob("*_??.png")))
    views = sum(len(m["views"]) for m in models)
    if written != views:
        raise RuntimeError(f"Blender wrote {written} of {views} images")
    print(f"# {len(models)} procedural mugs x {views // len(models)} views, {os.cpu_count()} CPUs "
          f"({cpu_model()}), {version}, load average {os.getloadavg()[0]:.2f} at the end")
    print("| run | renderer | writes | seconds | views/s | vs Blender |")
    print("|---|---|---|---|---|---|")
    for k, (t_ours, t_blender) in enumerate(pairs, 1):
        print(f"| {k} | Blender Cycles, {args.samples} samples | RGBA PNG | {t_blender:.1f} | "
              f"{views / t_blender:.1f} | 1.00 |")
        print(f"| {k} | s3d-data render, {args.workers} workers | everything | {t_ours:.1f} | "
              f"{views / t_ours:.1f} | {t_blender / t_ours:.2f} |")
    if len(pairs) > 1:
        ratios = sorted(b / o for o, b in pairs)
        print(f"\nvs Blender, {len(pairs)} pairs: median {float(np.median(ratios)):.2f}, "
              f"min {ratios[0]:.2f}, max {ratios[-1]:.2f}")
    if args.keep:
        print(f"images and datasets kept in {work}")
    else:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    if bpy is not None:
        blender_main(sys.argv[sys.argv.index("--") + 1])
    else:
        main()
