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

import numpy as np
import trimesh

from .cameras import opengl_pose, scale_intrinsics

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


def resolve_backend(requested: str = "auto") -> str:
    """Name of the backend to use, without touching this process's GL.

    requested: ``egl``, ``osmesa`` or ``auto`` (honours an existing
    ``PYOPENGL_PLATFORM``, else probes EGL, then OSMesa, in child processes).
    """
    if requested not in BACKENDS + ("auto",):
        raise RenderError(f"unknown backend {requested!r}; choose egl, osmesa or auto")
    if requested != "auto":
        return requested
    current = os.environ.get("PYOPENGL_PLATFORM")
    if current in BACKENDS:
        return current
    reasons = []
    for name in BACKENDS:
        ok, msg = probe_backend(name)
        if ok:
            return name
        reasons.append(f"{name}: {msg}")
    raise RenderError("no offscreen GL backend works here (" + "; ".join(reasons) +
                      f"). Install {GL_PACKAGES}, then run `s3d-data doctor`.")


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

    # pyrender draws into a 4x MSAA buffer; its depth resolve keeps a covered
    # sample, which dilates masks by half a sample.  We supersample ourselves,
    # so single-sample buffers give masks sampled exactly at sample centres
    # (as the agreement check projects voxels) and render faster.
    def single_sample_storage(target, samples, internal_format, width, height):
        GL.glRenderbufferStorageMultisample(target, 0, internal_format, width, height)

    pyrender.renderer.glRenderbufferStorageMultisample = single_sample_storage
    return pyrender


def _light_pose(cam_pose, direction):
    """Pose of a directional light shining along ``direction`` (camera-local,
    OpenGL axes), attached to the camera."""
    d = np.asarray(direction, dtype=np.float64)
    z = -d / np.linalg.norm(d)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    local = np.eye(4)
    local[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    return cam_pose @ local


_KEY_DIR = (0.45, -0.6, -1.0)   # from the upper left, behind the camera
_FILL_DIR = (-0.8, 0.1, -1.0)   # from the right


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
        from OpenGL import GL  # bound by _pyrender above, after the backend was chosen
        self.gl_renderer = GL.glGetString(GL.GL_RENDERER).decode()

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
               key_intensity=2.5, fill_intensity=1.0, znear=0.05, zfar=10.0, smooth=False):
        """Render views of ``mesh`` (a trimesh in the object frame).

        K: (3, 3) intrinsics of the stored image (``image_size`` pixels).
        Rs: (V, 3, 3), ts: (V, 3) OpenCV extrinsics (CONVENTIONS: camera).
        Returns high-resolution buffers: color (V, S, S, 3) uint8 and depth
        (V, S, S) float32 camera-space z, 0 where empty; S = image_size * supersample.
        smooth: interpolate vertex normals (else flat faces).
        Use :func:`downsample` for the stored images.
        """
        pr = self._pr
        side = self.image_size * self.supersample
        Ks = scale_intrinsics(K, self.supersample)
        scene = pr.Scene(bg_color=[*background, 0.0], ambient_light=[ambient] * 3)
        scene.add(pr.Mesh.from_trimesh(mesh, smooth=smooth))
        cam = scene.add(pr.IntrinsicsCamera(Ks[0, 0], Ks[1, 1], Ks[0, 2], Ks[1, 2],
                                            znear=znear, zfar=zfar))
        key = scene.add(pr.DirectionalLight(intensity=key_intensity))
        fill = scene.add(pr.DirectionalLight(intensity=fill_intensity))
        flags = pr.RenderFlags.SKIP_CULL_FACES  # real meshes have flipped faces
        colors = np.empty((len(Rs), side, side, 3), np.uint8)
        depths = np.empty((len(Rs), side, side), np.float32)
        for i, (R, t) in enumerate(zip(Rs, ts)):
            pose = opengl_pose(R, t)
            scene.set_pose(cam, pose)
            scene.set_pose(key, _light_pose(pose, _KEY_DIR))
            scene.set_pose(fill, _light_pose(pose, _FILL_DIR))
            color, depth = self._gl.render(scene, flags=flags)
            colors[i] = color[..., :3]
            depths[i] = depth
        return colors, depths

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
        color_hi, depth_hi = self.render(mesh, np.asarray(K, np.float64), Rs, ts, zfar=zfar,
                                         smooth=smooth)
        return downsample(color_hi, depth_hi, self.supersample)[0]


def _block_sum(a, factor, dtype):
    """Sums of factor x factor pixel blocks: a (L, S, S, ...) -> (L, S/f, S/f, ...).

    Summing strided slices is several times faster than a reduction over
    the two block axes of a 6-d view.
    """
    L, S = a.shape[0], a.shape[1]
    H, rest = S // factor, a.shape[3:]
    x = a.astype(dtype, copy=False).reshape(L, H, factor, -1)
    rows = x[:, :, 0].copy()
    for i in range(1, factor):
        rows += x[:, :, i]
    y = rows.reshape(L, H, H, factor, -1)
    out = y[:, :, :, 0].copy()
    for i in range(1, factor):
        out += y[:, :, :, i]
    return out.reshape(L, H, H, *rest)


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
    mask = (_block_sum(covered, factor, np.int32) / np.float32(n)).astype(np.float32)
    rgb = ((_block_sum(color, factor, np.int32) + n // 2) // n).astype(np.uint8)
    V, S = depth.shape[0], depth.shape[1]
    H = S // factor
    near = np.where(covered, depth, np.float32(np.inf)).reshape(V, H, factor, H, factor)
    near = near.min(axis=(2, 4))
    near[~np.isfinite(near)] = 0
    return rgb, mask, near.astype(np.float32)
