"""Probes of where a render run's seconds go, and of three levers on the
render stage that were measured and not kept: docs/BENCHMARKS.md, "Where a
30-mug run's seconds go".

    .venv/bin/python bench/render_probes.py timeline [--models 30] [--workers 2]
    .venv/bin/python bench/render_probes.py cpu [--models 30] [--repeats 3]
    .venv/bin/python bench/render_probes.py depth-pass [--models 12] [--factor 2]

``timeline``: one ``s3d-data render render_specs/mug.toml --limit MODELS``
in this process with the pipeline's stages wrapped to log their times
(the parent's imports, each worker's GL start, each model's stages, the
manifest and mean shape, the exit); prints the events, seconds from the
start of this script.

``cpu``: CPU seconds per model (``getrusage``, every thread) of
``Renderer.render_images`` on procedural mugs in one process, best of
``--repeats``, each variant in a fresh process: as it is, with PyOpenGL's
error checking off (``PYOPENGL_ERROR_CHECKING=0``), with llvmpipe on one
rasteriser thread (``LP_NUM_THREADS=1``) and none (``0``); the digest of
the images says whether a variant changes their bytes.

``depth-pass``: a prototype renderer (not the pipeline's) that shades RGB
at ``--factor`` x ``--factor`` samples a pixel and takes masks and depth
from a depth-only pass at the spec's supersampling, against
``Renderer.render_images`` (process seconds per model, alternating), with
how far its images are from the pipeline's.  It drives pyrender's
internals as the pipeline's renderer does; kept only to measure.

The machine should be otherwise quiet.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import resource
import subprocess
import sys
import time

T0 = time.time()
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _mugs(n, spec_name="mug"):
    """(spec, [(mesh, K, Rs, ts)]) of the first ``n`` models of a render spec."""
    from s3d_data.frame import normalize
    from s3d_data.meshes import load
    from s3d_data.pipeline import resolve_spec, view_cameras
    from s3d_data.sources import list_models
    from s3d_data.specs import load_spec
    spec = resolve_spec(load_spec(os.path.join(ROOT, "render_specs", f"{spec_name}.toml")),
                        limit=n)
    items = []
    for ref in list_models(spec):
        mesh = normalize(load(ref, spec)[0])[0]
        items.append((mesh, *view_cameras(spec, ref.model_id)[2:]))
    return spec, items


# --------------------------------------------------------------------------- timeline

def timeline(args):
    import tempfile

    events = []

    def ev(name, **kw):
        events.append({"t": round(time.time() - T0, 3), "pid": os.getpid(), "ev": name, **kw})
    log = tempfile.NamedTemporaryFile("w", suffix=".jsonl", delete=False).name
    from s3d_data import cli, dataset, executors
    ev("imported")

    def logged(name, **kw):   # from the workers too: one line each, appended
        with open(log, "a") as f:
            f.write(json.dumps({"t": round(time.time() - T0, 3), "pid": os.getpid(),
                                "ev": name, **kw}) + "\n")
    real_model = executors.process_model

    def process_model(ref, spec, renderer):
        start = round(time.time() - T0, 3)
        res = real_model(ref, spec, renderer)
        logged("model", start=start, times={k: round(v, 4) for k, v in res.times.items()})
        return res
    executors.process_model = process_model

    class Renderer(executors.Renderer):
        def __init__(self, *a, **k):
            logged("gl-start")
            super().__init__(*a, **k)
            logged("gl-ready")
    executors.Renderer = Renderer
    real_finalize = dataset.finalize

    def finalize(*a, **k):
        ev("finalize-start")
        out = real_finalize(*a, **k)
        ev("finalize-end")
        return out
    dataset.finalize = finalize
    with tempfile.TemporaryDirectory() as out:
        sys.argv = ["s3d-data", "render", os.path.join(ROOT, "render_specs", "mug.toml"),
                    "--out", out, "--limit", str(args.models), "--workers", str(args.workers),
                    "--quiet"]
        try:
            cli.main()
        except SystemExit:
            pass
    ev("done")
    with open(log) as f:
        events += [json.loads(line) for line in f]
    os.unlink(log)
    for e in sorted(events, key=lambda e: e.get("start", e["t"])):
        print(json.dumps(e))
    models = [e for e in events if e["ev"] == "model"]
    if models:
        stages = {k: sum(m["times"].get(k, 0.0) for m in models) / len(models)
                  for k in models[0]["times"]}
        print("per model (s):", json.dumps({k: round(v, 4) for k, v in stages.items()}))
        print(f"models from {min(m['start'] for m in models):.2f} to "
              f"{max(m['t'] for m in models):.2f} s")


# --------------------------------------------------------------------------- cpu

CPU_VARIANTS = {"as it is": {}, "PYOPENGL_ERROR_CHECKING=0": {"PYOPENGL_ERROR_CHECKING": "0"},
                "LP_NUM_THREADS=1": {"LP_NUM_THREADS": "1"},
                "LP_NUM_THREADS=0": {"LP_NUM_THREADS": "0"}}


def cpu_one(args):
    """In this process: CPU s/model of the render stage, and the images' digest."""
    from s3d_data.pipeline import render_options
    from s3d_data.render import Renderer
    spec, items = _mugs(args.models)
    renderer = Renderer(spec.image.size, spec.image.supersample, args.backend)
    opts = render_options(spec)
    renderer.render_images(*items[0], **opts)   # compile the shaders
    best, digest = float("inf"), None
    for _ in range(args.repeats):
        h = hashlib.sha256()
        u0 = resource.getrusage(resource.RUSAGE_SELF)
        for item in items:
            for a in renderer.render_images(*item, **opts):
                h.update(a.tobytes())
        u1 = resource.getrusage(resource.RUSAGE_SELF)
        best = min(best, (u1.ru_utime - u0.ru_utime + u1.ru_stime - u0.ru_stime) / len(items))
        digest = h.hexdigest()[:16]
    renderer.close()
    print(json.dumps({"cpu_s_per_model": best, "images": digest}))


def cpu(args):
    rows = []
    for name, env in CPU_VARIANTS.items():
        cmd = [sys.executable, os.path.abspath(__file__), "cpu-one", "--models", str(args.models),
               "--repeats", str(args.repeats), "--backend", args.backend]
        out = subprocess.run(cmd, env={**os.environ, **env}, capture_output=True, text=True,
                             check=True, cwd=ROOT).stdout
        rows.append((name, json.loads(out.strip().splitlines()[-1])))
    base = rows[0][1]
    print(f"render stage, {args.models} mugs, {args.backend}, CPU s/model (best of {args.repeats}):")
    for name, r in rows:
        same = "the same bytes" if r["images"] == base["images"] else "other bytes"
        print(f"  {name:28s} {r['cpu_s_per_model']:.4f}  x{base['cpu_s_per_model'] / r['cpu_s_per_model']:.2f}"
              f"  images {r['images']} ({same})")


# --------------------------------------------------------------------------- depth-pass

def _targets(r, store, key, n, side):
    """``n`` framebuffers of side ``side``, made once per ``key``: the
    renderer's own ``_view_targets``, pointed at a list of this probe's."""
    saved, r._targets = r._targets, store.setdefault(key, [])
    try:
        return r._view_targets(n, side)
    finally:
        r._targets = saved


def _draw_two_passes(r, factor, store, mesh, K, Rs, ts, *, background, ambient, key_intensity,
                     fill_intensity, znear, zfar, light_frame, smooth=False):
    """(colours (V, f s, f s, 4) uint8 at ``factor``, depth window (V, S, S)
    float at the renderer's supersampling) of every view."""
    import numpy as np
    import pyrender as pr
    from OpenGL import GL
    from pyrender.constants import ProgramFlags

    from s3d_data import render as R
    from s3d_data.cameras import opengl_pose, scale_intrinsics
    side, cside = r.image_size * r.supersample, r.image_size * factor
    scene = pr.Scene(bg_color=[*background, 0.0], ambient_light=[ambient] * 3)
    node = scene.add(pr.Mesh.from_trimesh(mesh, smooth=smooth))
    Ks, Kc = scale_intrinsics(K, r.supersample), scale_intrinsics(K, factor)
    cam = pr.IntrinsicsCamera(Ks[0, 0], Ks[1, 1], Ks[0, 2], Ks[1, 2], znear=znear, zfar=zfar)
    camc = pr.IntrinsicsCamera(Kc[0, 0], Kc[1, 1], Kc[0, 2], Kc[1, 2], znear=znear, zfar=zfar)
    scene.add(cam)
    flags = pr.RenderFlags.SKIP_CULL_FACES | pr.RenderFlags.OFFSCREEN
    dflags = flags | pr.RenderFlags.DEPTH_ONLY
    colors = np.empty((len(Rs), cside, cside, 4), np.uint8)
    window = np.empty((len(Rs), side, side), np.float32)
    platform, gl = r._gl._platform, r._gl._renderer
    platform.make_current()
    try:
        gl.viewport_width = gl.viewport_height = side
        gl._update_context(scene, flags)
        gl._configure_forward_pass_viewport(flags)
        P = cam.get_projection_matrix(width=side, height=side)
        Pc = camc.get_projection_matrix(width=cside, height=cside)
        model = scene.get_pose(node)
        prims = node.mesh.primitives
        programs = [gl._get_primitive_program(p, flags, ProgramFlags.USE_MATERIAL) for p in prims]
        dprograms = [gl._get_primitive_program(p, dflags, ProgramFlags.NONE) for p in prims]
        for program in set(programs):
            program._bind()
            program.set_uniform("ambient_light", scene.ambient_light)
            for k, it in enumerate((float(key_intensity), float(fill_intensity))):
                program.set_uniform(f"directional_lights[{k}].color", np.ones(3))
                program.set_uniform(f"directional_lights[{k}].intensity", it)
        GL.glClearColor(*scene.bg_color)
        n = len(Rs)
        dt, ct = _targets(r, store, "depth", n, side), _targets(r, store, "color", n, cside)
        GL.glViewport(0, 0, side, side)
        for i in range(n):
            V = np.linalg.inv(opengl_pose(Rs[i], ts[i]))
            GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, dt[i])
            GL.glClear(GL.GL_COLOR_BUFFER_BIT | GL.GL_DEPTH_BUFFER_BIT)
            for prim, program in zip(prims, dprograms):
                program._bind()
                program.set_uniform("V", V)
                program.set_uniform("P", P)
                gl._bind_and_draw_primitive(primitive=prim, pose=model, program=program,
                                            flags=dflags)
        GL.glViewport(0, 0, cside, cside)
        for i in range(n):
            pose = opengl_pose(Rs[i], ts[i])
            GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, ct[i])
            GL.glClear(GL.GL_COLOR_BUFFER_BIT | GL.GL_DEPTH_BUFFER_BIT)
            for prim, program in zip(prims, programs):
                program._bind()
                program.set_uniform("V", np.linalg.inv(pose))
                program.set_uniform("P", Pc)
                program.set_uniform("cam_pos", pose[:3, 3])
                for k, light in enumerate(R.light_poses(pose, light_frame)):
                    program.set_uniform(f"directional_lights[{k}].direction", -light[:3, 2])
                gl._bind_and_draw_primitive(primitive=prim, pose=model, program=program,
                                            flags=flags)
                gl._reset_active_textures()
        for i in range(n):
            GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, dt[i])
            GL.glReadPixels(0, 0, side, side, GL.GL_DEPTH_COMPONENT, GL.GL_FLOAT, window[i])
            GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, ct[i])
            GL.glReadPixels(0, 0, cside, cside, GL.GL_RGBA, GL.GL_UNSIGNED_BYTE, colors[i])
        GL.glUseProgram(0)
    finally:
        platform.make_uncurrent()
    return colors, window


def depth_pass(args):
    import numpy as np

    from s3d_data import render as R
    from s3d_data.pipeline import render_options
    spec, items = _mugs(args.models)
    r = R.Renderer(spec.image.size, spec.image.supersample, args.backend)
    opts = render_options(spec)
    store, cf, f = {}, args.factor, r.supersample

    def two_passes(mesh, K, Rs, ts):
        colors, window = _draw_two_passes(r, cf, store, mesh, K, Rs, ts, **opts)
        rgb = ((R.block_sum(colors, cf, np.uint16) + cf * cf // 2) // (cf * cf))[:, ::-1, :, :3]
        covered = R.block_sum(window < 1.0, f, R._count_dtype(f * f))[:, ::-1]
        near = R._block_min(window, f)[:, ::-1]
        return (rgb.astype(np.uint8), (covered / np.float32(f * f)).astype(np.float32),
                R._camera_depth(near, opts["znear"], opts["zfar"]))
    r.render_images(*items[0], **opts)   # compile both sets of shaders
    two_passes(*items[0])
    for _ in range(args.repeats):
        t = time.process_time()
        A = [r.render_images(*x, **opts) for x in items]
        ta = time.process_time() - t
        t = time.process_time()
        B = [two_passes(*x) for x in items]
        tb = time.process_time() - t
        print(f"render_images {ta / len(items) * 1000:.1f} ms/model, two passes (RGB at "
              f"{cf}x{cf}) {tb / len(items) * 1000:.1f} ms/model: x{ta / tb:.2f}")
    d = np.concatenate([np.abs(a[0].astype(int) - b[0].astype(int)).ravel() for a, b in zip(A, B)])
    print("masks the same bytes:", all(np.array_equal(a[1], b[1]) for a, b in zip(A, B)),
          "; depth the same bytes:", all(np.array_equal(a[2], b[2]) for a, b in zip(A, B)),
          f"; RGB mean |diff| {d.mean():.2f} of 255, share > 8: {(d > 8).mean():.3f}")
    r.close()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="what", required=True)
    for name, models in (("timeline", 30), ("cpu", 30), ("cpu-one", 30), ("depth-pass", 12)):
        p = sub.add_parser(name)
        p.add_argument("--models", type=int, default=models)
        p.add_argument("--repeats", type=int, default=3)
        p.add_argument("--backend", default="egl", choices=("egl", "osmesa"))
        if name == "timeline":
            p.add_argument("--workers", type=int, default=2)
        if name == "depth-pass":
            p.add_argument("--factor", type=int, default=2, choices=(1, 2, 3))
    args = ap.parse_args(argv)
    {"timeline": timeline, "cpu": cpu, "cpu-one": cpu_one, "depth-pass": depth_pass}[args.what](args)


if __name__ == "__main__":
    main()
