"""Offscreen rendering with pyrender on EGL or OSMesa.

PyOpenGL binds its platform when it is first imported, so the backend is
fixed per process: :func:`choose_backend` sets ``PYOPENGL_PLATFORM`` before
pyrender is imported, and one :class:`Renderer` (one GL context) serves every
model a process renders.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import types

import numpy as np
import trimesh

from .cameras import extrinsics, opengl_pose, scale_intrinsics

BACKENDS = ("egl", "osmesa")
GL_PACKAGES = "libegl1 libegl-mesa0 libgl1-mesa-dri (EGL) or libosmesa6 (OSMesa)"


class RenderError(RuntimeError):
    """No usable GL backend, or a backend failed; the message says what to do."""


_PROBE = textwrap.dedent("""
    import os, sys
    os.environ["PYOPENGL_PLATFORM"] = sys.argv[1]
    import numpy as np, trimesh, pyrender
    r = pyrender.OffscreenRenderer(16, 16)
    s = pyrender.Scene()
    s.add(pyrender.Mesh.from_trimesh(trimesh.creation.box((1, 1, 1))))
    pose = np.eye(4); pose[2, 3] = 3
    s.add(pyrender.PerspectiveCamera(yfov=0.8), pose=pose)
    _, d = r.render(s)
    assert (d > 0).any(), "rendered nothing"
    from OpenGL import GL
    print(GL.glGetString(GL.GL_RENDERER).decode())
""")


def offscreen_process() -> None:
    """Say that this process renders offscreen only (a render worker):
    pyrender, imported next, comes without its on-screen Viewer, which its
    package imports with pyglet and imageio whether or not a window is ever
    opened (about a tenth of a second of each worker's start on a CPU,
    docs/BENCHMARKS.md, and pyglet's window libraries, which a headless
    server may lack).  ``pyrender.Viewer`` then says why it is missing.
    Only for processes s3d starts; with pyrender already imported, a no-op."""
    if "pyrender" in sys.modules:
        return

    class Viewer:
        def __init__(self, *args, **kwargs):
            raise RenderError("pyrender's Viewer is not loaded in an s3d render worker "
                              "(offscreen only); open one in a process of your own")
    viewer = types.ModuleType("pyrender.viewer", "Left out by s3d_data.render.offscreen_process.")
    viewer.Viewer = Viewer
    sys.modules.setdefault("pyrender.viewer", viewer)


def probe_backend(backend: str, timeout: float = 120.0):
    """Try ``backend`` in a fresh process (a failed GL start can abort it).

    Returns (ok, message): the GL renderer's name, or why it failed.
    """
    env = dict(os.environ, PYOPENGL_PLATFORM=backend)
    try:
        proc = subprocess.run([sys.executable, "-c", _PROBE, backend], env=env,
                              capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return False, f"no answer within {timeout:.0f} s"
    if proc.returncode == 0:
        return True, proc.stdout.strip().splitlines()[-1]
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
    return False, lines[-1] if lines else f"exit status {proc.returncode}"


def backend_candidates(requested: str = "auto") -> tuple:
    """The backends to try, in order: ``egl`` or ``osmesa`` alone, or for
    ``auto`` an existing ``PYOPENGL_PLATFORM`` alone, else EGL then OSMesa."""
    if requested not in BACKENDS + ("auto",):
        raise RenderError(f"unknown backend {requested!r}; choose egl, osmesa or auto")
    if requested != "auto":
        return (requested,)
    current = os.environ.get("PYOPENGL_PLATFORM")
    return (current,) if current in BACKENDS else BACKENDS


def no_backend_error(reasons) -> RenderError:
    """The error for a run where every candidate failed; reasons: ``name: why``."""
    return RenderError("no offscreen GL backend works here (" + "; ".join(reasons) +
                       f"). Install {GL_PACKAGES}, then run `s3d-data doctor`.")


def resolve_backend(requested: str = "auto") -> str:
    """Name of the backend to use, without touching this process's GL: the
    first of :func:`backend_candidates` that a probe in a child process
    starts (no probe when there is one candidate)."""
    candidates = backend_candidates(requested)
    if len(candidates) == 1:
        return candidates[0]
    reasons = []
    for name in candidates:
        ok, msg = probe_backend(name)
        if ok:
            return name
        reasons.append(f"{name}: {msg}")
    raise no_backend_error(reasons)


def choose_backend(requested: str = "auto") -> str:
    """Fix this process's GL backend (``PYOPENGL_PLATFORM``) and return its name."""
    if "OpenGL" in sys.modules:
        current = os.environ.get("PYOPENGL_PLATFORM")
        bound = current or "default"
        if requested not in ("auto", bound):
            raise RenderError(f"OpenGL is already loaded for {bound!r} in this process; "
                              f"{requested!r} needs a new process")
        if bound not in BACKENDS:
            raise RenderError(f"OpenGL was loaded before a headless backend was chosen "
                              f"(PYOPENGL_PLATFORM={current!r}); set PYOPENGL_PLATFORM=egl "
                              "or osmesa before importing OpenGL")
        return bound
    name = resolve_backend(requested)
    os.environ["PYOPENGL_PLATFORM"] = name
    return name


def _pyrender():
    try:
        # Here, not at the top: PyOpenGL binds its platform when first imported,
        # so only after choose_backend has set it; and s3d_model loads no GL.
        import pyrender
        import pyrender.renderer
        from OpenGL import GL
    except ImportError as e:
        raise RenderError(
            f"pyrender cannot be imported ({e}). Install it with "
            "`pip install --no-deps pyrender==0.1.45` (its own pin, PyOpenGL==3.1.0, "
            "breaks OSMesa; `make install` does this).") from None

    single_sampled(pyrender.renderer, GL)
    return pyrender


def single_sampled(renderer_module, GL):
    """Make pyrender's offscreen framebuffers single-sampled: its
    ``renderer_module`` (``pyrender.renderer``) then stores with 0 samples
    the renderbuffers it would make 4x multisampled (on platforms with
    framebuffers, EGL; OSMesa draws single-sampled anyway).  GL: PyOpenGL's
    ``OpenGL.GL``, imported once the platform is bound."""
    # pyrender's depth resolve keeps a covered sample, which dilates masks by
    # half a sample.  We supersample ourselves, so single-sample buffers give
    # masks sampled exactly at sample centres (as the agreement check projects
    # voxels) and render faster; bench/render.py gives its baseline the same.
    def single_sample_storage(target, samples, internal_format, width, height):
        GL.glRenderbufferStorageMultisample(target, 0, internal_format, width, height)

    renderer_module.glRenderbufferStorageMultisample = single_sample_storage


# Our scenes hold exactly two directional lights (key and fill) and no point
# or spot lights.  pyrender's fragment shader loops over uniform light counts;
# with the counts as constants llvmpipe drops the empty loops and shades in
# about half the time, with the same pixels.  pyrender applies its shader
# "defines" as plain text substitutions, so these turn the loop bounds into
# constants.
_SCENE_LIGHTS = {"i < n_directional_lights": "i < 2", "i < n_point_lights": "i < 0",
                 "i < n_spot_lights": "i < 0"}


def _scene_shaders():
    """A pyrender shader cache whose mesh shader is specialised to our lights."""
    from pyrender.shader_program import ShaderProgramCache  # pyrender is loaded by _pyrender

    class SceneShaders(ShaderProgramCache):
        def get_program(self, vertex_shader, fragment_shader, geometry_shader=None,
                        defines=None):
            if fragment_shader == "mesh.frag":
                defines = {**(defines or {}), **_SCENE_LIGHTS}
            return super().get_program(vertex_shader, fragment_shader, geometry_shader, defines)

    return SceneShaders()


def _light_local(direction):
    """Pose, relative to the camera (OpenGL axes), of a directional light
    shining along ``direction``: (4, 4) float64."""
    d = np.asarray(direction, dtype=np.float64)
    z = -d / np.linalg.norm(d)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    local = np.eye(4)
    local[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    return local


# Both lights are attached to the camera: from the upper left, behind the
# camera (key), and from the right (fill).
_KEY_LOCAL = _light_local((0.45, -0.6, -1.0))
_FILL_LOCAL = _light_local((-0.8, 0.1, -1.0))


LIGHTS_FRONT_VIEW = (180.0, 30.0)
"""(azimuth, elevation) degrees of the view whose camera lights
``[lighting] frame = "object"`` fixes to the object: from the front (−z)."""


def light_poses(camera_pose, frame="camera"):
    """(4, 4) world poses of the key and the fill light for a camera pose
    (:func:`s3d_data.cameras.opengl_pose`); each shines along its -z.
    frame: ``"camera"``, the lights move with the camera; ``"object"``, they
    stay where they are for the view :data:`LIGHTS_FRONT_VIEW` (directional
    lights: only their direction counts, so the distance is 1)."""
    if frame == "object":
        camera_pose = opengl_pose(*extrinsics(*LIGHTS_FRONT_VIEW, 1.0))
    elif frame != "camera":
        raise ValueError(f"light_poses: frame {frame!r}")
    return camera_pose @ _KEY_LOCAL, camera_pose @ _FILL_LOCAL


# Open renderers of this process per backend (see Renderer.close).
_LIVE = {"egl": 0, "osmesa": 0}


def _egl_destroy_only(platform):
    """A replacement of pyrender's EGLPlatform.delete_context that frees the
    context but leaves the shared display initialised."""
    def delete_context():
        # EGL only exists on an EGL process: imported when one closes its context.
        from OpenGL.EGL import (EGL_NO_CONTEXT, EGL_NO_SURFACE, eglDestroyContext,
                                eglMakeCurrent)
        if platform._egl_context is not None:
            eglMakeCurrent(platform._egl_display, EGL_NO_SURFACE, EGL_NO_SURFACE, EGL_NO_CONTEXT)
            eglDestroyContext(platform._egl_display, platform._egl_context)
            platform._egl_context = None
        platform._egl_display = None
    return delete_context


# GPU memory the per-view framebuffers of one batch may hold (RGBA8 and
# 24-bit depth, 8 bytes a sample): 512 views of 256 x 256.
_TARGET_BYTES = 256 * 2**20


class Renderer:
    """One offscreen GL context that renders views of meshes.

    image_size: side of the stored images, pixels; supersample: samples per
    pixel side (the GL framebuffer is ``image_size * supersample`` square).
    """

    def __init__(self, image_size=64, supersample=4, backend="auto"):
        self.backend = choose_backend(backend)
        self.image_size = int(image_size)
        self.supersample = int(supersample)
        self._pr = _pyrender()
        side = self.image_size * self.supersample
        try:
            self._gl = self._pr.OffscreenRenderer(side, side)
        except Exception as e:  # GL start failures come in many types
            raise RenderError(f"could not start a {self.backend} GL context: {e}. "
                              f"Check {GL_PACKAGES} and run `s3d-data doctor`.") from None
        _LIVE[self.backend] += 1
        self._targets = []  # per-view framebuffers (_view_targets)
        self._gl._renderer._program_cache = _scene_shaders()
        from OpenGL import GL  # bound by _pyrender above, after the backend was chosen
        self.gl_renderer = GL.glGetString(GL.GL_RENDERER).decode()

    def _view_targets(self, n, side):
        """n framebuffers of side x side pixels, RGBA8 colour and 24-bit depth
        (pyrender's formats, single-sample), made once and kept; the GL
        context must be current."""
        from OpenGL import GL  # bound by _pyrender, after the backend was chosen
        while len(self._targets) < n:
            color, depth = GL.glGenRenderbuffers(2)
            GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, color)
            GL.glRenderbufferStorage(GL.GL_RENDERBUFFER, GL.GL_RGBA, side, side)
            GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, depth)
            GL.glRenderbufferStorage(GL.GL_RENDERBUFFER, GL.GL_DEPTH_COMPONENT24, side, side)
            fb = GL.glGenFramebuffers(1)
            GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, fb)
            GL.glFramebufferRenderbuffer(GL.GL_DRAW_FRAMEBUFFER, GL.GL_COLOR_ATTACHMENT0,
                                         GL.GL_RENDERBUFFER, color)
            GL.glFramebufferRenderbuffer(GL.GL_DRAW_FRAMEBUFFER, GL.GL_DEPTH_ATTACHMENT,
                                         GL.GL_RENDERBUFFER, depth)
            self._targets.append(fb)
        return self._targets[:n]

    def close(self):
        gl = getattr(self, "_gl", None)
        if gl is None:
            return
        self._gl = None
        _LIVE[self.backend] -= 1
        if self.backend == "egl" and _LIVE["egl"] > 0:
            # pyrender's delete ends in eglTerminate, and the display is shared by
            # every renderer of this process: it would end their contexts too.
            gl._platform.delete_context = _egl_destroy_only(gl._platform)
        gl.delete()

    def render(self, mesh, K, Rs, ts, *, background=(1.0, 1.0, 1.0), ambient=0.35,
               key_intensity=2.5, fill_intensity=1.0, znear=0.05, zfar=10.0, smooth=False,
               light_frame="camera"):
        """Render views of ``mesh`` (a trimesh in the object frame).

        K: (3, 3) intrinsics of the stored image (``image_size`` pixels).
        Rs: (V, 3, 3), ts: (V, 3) OpenCV extrinsics (CONVENTIONS: camera).
        Returns high-resolution buffers: color (V, S, S, 3) uint8 and depth
        (V, S, S) float32 camera-space z, 0 where empty; S = image_size * supersample.
        smooth: interpolate vertex normals (else flat faces).
        light_frame: where the lights are fixed (:func:`light_poses`).
        Use :func:`downsample` for the stored images, or :meth:`render_images`.
        """
        colors, window = self._draw(mesh, K, Rs, ts, background, ambient, key_intensity,
                                    fill_intensity, znear, zfar, smooth, light_frame)
        return (np.ascontiguousarray(colors[:, ::-1, :, :3]),
                _camera_depth(window[:, ::-1], znear, zfar))

    def render_images(self, mesh, K, Rs, ts, *, background=(1.0, 1.0, 1.0), ambient=0.35,
                      key_intensity=2.5, fill_intensity=1.0, znear=0.05, zfar=10.0,
                      smooth=False, light_frame="camera"):
        """The stored images of views of ``mesh``: what :func:`downsample` makes
        of :meth:`render`'s buffers, bit for bit, without building them.

        Arguments as :meth:`render`.  Returns rgb (V, H, H, 3) uint8, mask
        (V, H, H) float32 in [0, 1] and depth (V, H, H) float32; H = image_size.
        """
        colors, window = self._draw(mesh, K, Rs, ts, background, ambient, key_intensity,
                                    fill_intensity, znear, zfar, smooth, light_frame)
        f = self.supersample
        n = f * f
        rgb = ((block_sum(colors, f, np.uint16) + n // 2) // n)[:, ::-1, :, :3]
        covered = block_sum(window < 1.0, f, _count_dtype(n))[:, ::-1]
        mask = (covered / np.float32(n)).astype(np.float32)
        # Camera z grows with window depth, so the nearest sample's camera z is
        # the camera z of the smallest window depth (1 where nothing was drawn).
        near = _block_min(window, f)[:, ::-1]
        return rgb.astype(np.uint8), mask, _camera_depth(near, znear, zfar)

    def surface_views(self, vertices, faces, color, K, Rs, ts, *, smooth=False, zfar=10.0):
        """Views of a surface in one colour, at the stored size: rgb
        (V, image_size, image_size, 3) uint8 on white.

        vertices (N, 3), faces (F, 3): a mesh in the object frame; color:
        RGB in 0..255; K (3, 3), Rs (V, 3, 3), ts (V, 3) as :meth:`render`;
        smooth: interpolated normals (else flat faces).
        """
        rgba = np.append(np.round(np.asarray(color, np.float64)), 255).astype(np.uint8)
        mesh = trimesh.Trimesh(np.asarray(vertices), np.asarray(faces), process=False,
                               vertex_colors=np.tile(rgba, (len(vertices), 1)))
        return self.render_images(mesh, np.asarray(K, np.float64), Rs, ts, zfar=zfar,
                                  smooth=smooth)[0]

    def _draw(self, mesh, K, Rs, ts, background, ambient, key_intensity, fill_intensity,
              znear, zfar, smooth, light_frame):
        """Draw the views and read back what the images need, one view at a time.

        Returns color (V, S, S, 4) uint8 RGBA and window depth (V, S, S)
        float32 in [0, 1] (1 where nothing was drawn), both in GL row order
        (bottom row first).  pyrender's scene, shaders and lighting are used
        as its ``render`` uses them; its per-call scene walk, the copy between
        framebuffers and the per-view depth conversion are left out.
        """
        # Bound by _pyrender, after the backend was chosen.
        from OpenGL import GL
        from pyrender.constants import ProgramFlags
        pr = self._pr
        side = self.image_size * self.supersample
        Ks = scale_intrinsics(K, self.supersample)
        scene = pr.Scene(bg_color=[*background, 0.0], ambient_light=[ambient] * 3)
        node = scene.add(pr.Mesh.from_trimesh(mesh, smooth=smooth))
        camera = pr.IntrinsicsCamera(Ks[0, 0], Ks[1, 1], Ks[0, 2], Ks[1, 2], znear=znear, zfar=zfar)
        scene.add(camera)
        intensities = (float(key_intensity), float(fill_intensity))
        # real meshes have flipped faces: no culling
        flags = pr.RenderFlags.SKIP_CULL_FACES | pr.RenderFlags.OFFSCREEN
        colors = np.empty((len(Rs), side, side, 4), np.uint8)
        window = np.empty((len(Rs), side, side), np.float32)
        platform, gl = self._gl._platform, self._gl._renderer
        platform.make_current()
        try:
            gl.viewport_width = gl.viewport_height = side
            gl._update_context(scene, flags)
            gl._configure_forward_pass_viewport(flags)  # binds the (single-sample) framebuffer
            P = camera.get_projection_matrix(width=side, height=side)
            model = scene.get_pose(node)
            programs = [gl._get_primitive_program(p, flags, ProgramFlags.USE_MATERIAL)
                        for p in node.mesh.primitives]
            for program in set(programs):
                # What pyrender's _bind_lighting sets that is equal in every view
                # (the light counts are constants of the shader: _SCENE_LIGHTS).
                program._bind()
                program.set_uniform("ambient_light", scene.ambient_light)
                for k, intensity in enumerate(intensities):
                    program.set_uniform(f"directional_lights[{k}].color", np.ones(3))
                    program.set_uniform(f"directional_lights[{k}].intensity", intensity)
            GL.glClearColor(*scene.bg_color)
            GL.glEnable(GL.GL_MULTISAMPLE)
            # Each view into a framebuffer of its own, a batch read back
            # together: llvmpipe rasterises view i while view i + 1 is set
            # up, instead of stopping for two readbacks per view.  Each is
            # drawn at the origin as before, so the samples are the same.
            batch = max(1, min(len(Rs), _TARGET_BYTES // (8 * side * side)))
            targets = self._view_targets(batch, side)
            for first in range(0, len(Rs), batch):
                views = range(first, min(first + batch, len(Rs)))
                for i in views:
                    pose = opengl_pose(Rs[i], ts[i])
                    V = np.linalg.inv(pose)
                    GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, targets[i - first])
                    GL.glClear(GL.GL_COLOR_BUFFER_BIT | GL.GL_DEPTH_BUFFER_BIT)
                    for primitive, program in zip(node.mesh.primitives, programs):
                        program._bind()
                        program.set_uniform("V", V)
                        program.set_uniform("P", P)
                        program.set_uniform("cam_pos", pose[:3, 3])
                        for k, light in enumerate(light_poses(pose, light_frame)):
                            program.set_uniform(f"directional_lights[{k}].direction",
                                                -light[:3, 2])
                        gl._bind_and_draw_primitive(primitive=primitive, pose=model,
                                                    program=program, flags=flags)
                        gl._reset_active_textures()
                for i in views:
                    GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, targets[i - first])
                    GL.glReadPixels(0, 0, side, side, GL.GL_RGBA, GL.GL_UNSIGNED_BYTE,
                                    colors[i])
                    GL.glReadPixels(0, 0, side, side, GL.GL_DEPTH_COMPONENT, GL.GL_FLOAT,
                                    window[i])
            GL.glUseProgram(0)
        finally:
            platform.make_uncurrent()
        return colors, window


def _camera_depth(window, znear, zfar):
    """Camera-space z from window depth, as pyrender converts it (float32,
    same operations, so the same bits); 0 where the window depth is 1 (empty)."""
    empty = window == 1.0
    ndc = 2.0 * window - 1.0
    z = (2.0 * znear * zfar) / (zfar + znear - ndc * (zfar - znear))
    z[empty] = 0.0
    return z.astype(np.float32, copy=False)


def block_sum(a, factor, dtype):
    """Sums of factor x factor pixel blocks: a (L, S, S, ...) -> (L, S/f, S/f, ...).

    Rows are summed by one reduction, columns by adding strided slices:
    both several times faster than a reduction over the two block axes of a
    6-d view.
    """
    L, S = a.shape[0], a.shape[1]
    H, rest = S // factor, a.shape[3:]
    rows = np.add.reduce(a.reshape(L, H, factor, -1), axis=2, dtype=dtype)
    y = rows.reshape(L, H, H, factor, -1)
    out = y[:, :, :, 0].copy()
    for i in range(1, factor):
        out += y[:, :, :, i]
    return out.reshape(L, H, H, *rest)


def _count_dtype(n):
    """Smallest unsigned type that counts up to n samples (colour sums of up
    to 16 x 16 samples of 255 fit in uint16)."""
    return np.uint8 if n < 256 else np.uint16


def _block_min(a, factor):
    """Minima of factor x factor pixel blocks: a (L, S, S) -> (L, S/f, S/f)."""
    L, S = a.shape[0], a.shape[1]
    H = S // factor
    x = a.reshape(L, H, factor, S)
    rows = x[:, :, 0].copy()
    for i in range(1, factor):
        np.minimum(rows, x[:, :, i], out=rows)
    y = rows.reshape(L, H, H, factor)
    out = y[..., 0].copy()
    for i in range(1, factor):
        np.minimum(out, y[..., i], out=out)
    return out


def downsample(color, depth, factor):
    """Stored images from supersampled buffers.

    color: (V, S, S, 3) uint8; depth: (V, S, S) float32, 0 where empty;
    factor: samples per pixel side, S = H * factor.
    Returns rgb (V, H, H, 3) uint8 (box filter, rounded half up), mask
    (V, H, H) float32 in [0, 1] (fraction of covered samples) and depth
    (V, H, H) float32 (nearest covered sample, 0 where the pixel is empty).
    """
    n = factor * factor
    covered = depth > 0
    mask = (block_sum(covered, factor, _count_dtype(n)) / np.float32(n)).astype(np.float32)
    rgb = ((block_sum(color, factor, np.uint16) + n // 2) // n).astype(np.uint8)
    near = _block_min(np.where(covered, depth, np.float32(np.inf)), factor)
    near[~np.isfinite(near)] = 0
    return rgb, mask, near.astype(np.float32)
