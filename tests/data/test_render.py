import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from s3d_data import cameras
from s3d_data.render import Renderer, downsample

from ..conftest import box_mesh, skip_or_fail

HERE = Path(__file__).parent
GOLDEN = HERE / "golden"


def _load_png(path):
    from PIL import Image
    return np.asarray(Image.open(path))


@pytest.mark.gl
@pytest.mark.parametrize("backend", ["egl", "osmesa"])
def test_golden_renders(backend, tmp_path):
    """Both backends render the golden mug within tolerance (each in its own
    process: the GL platform is fixed per process)."""
    out = tmp_path / f"{backend}.npz"
    proc = subprocess.run([sys.executable, str(HERE / "golden_render.py"), backend, str(out)],
                          capture_output=True, text=True, timeout=300)
    if proc.returncode != 0:
        skip_or_fail(f"{backend} cannot render here: {proc.stderr.strip().splitlines()[-1:]}")
    got = np.load(out)
    for i in range(2):
        rgb = _load_png(GOLDEN / f"mug_view{i}_rgb.png").astype(float)
        mask = _load_png(GOLDEN / f"mug_view{i}_mask.png") / 255.0
        assert np.abs(got["rgb"][i] - rgb).mean() < 1.5
        m = got["mask"][i]
        assert np.minimum(m, mask).sum() / np.maximum(m, mask).sum() > 0.97
        # Depth is camera z: inside the object's cube around the distance 2.
        d = got["depth"][i][m == 1]
        assert d.size and d.min() > 2 - 0.87 and d.max() < 2 + 0.87


@pytest.mark.gl
def test_depth_is_camera_z_and_mask_fractional(renderer):
    box = box_mesh([-0.25] * 3, [0.25] * 3)
    K = cameras.intrinsics(64, 52.0)
    R, t = cameras.extrinsics(0.0, 0.0, 2.0)
    color, depth = renderer.render(box, K, R[None], t[None], zfar=3.0)
    rgb, mask, depth = downsample(color, depth, 4)
    # The front face lies at z = d - 0.25 in camera space.
    assert depth[0, 32, 32] == pytest.approx(1.75, abs=2e-3)
    assert depth[0, 0, 0] == 0 and mask[0, 0, 0] == 0 and mask[0, 32, 32] == 1
    # A face-on square of side 0.5 at z = 1.75: its area in pixels is exact
    # up to the sampling of its edges.
    side = 0.5 * K[0, 0] / 1.75
    assert mask[0].sum() == pytest.approx(side**2, rel=0.03)
    frac = mask[0][(mask[0] > 0) & (mask[0] < 1)]
    assert frac.size > 0 and np.all(np.isin(np.rint(frac * 16), np.arange(1, 16)))
    # White background where the box is absent.
    assert (rgb[0, 0, 0] == 255).all()


def test_downsample_box_filter():
    color = np.zeros((1, 4, 4, 3), np.uint8)
    depth = np.zeros((1, 4, 4), np.float32)
    color[0, :2, :2] = 200
    depth[0, 0, 0], depth[0, 1, 1] = 1.5, 1.2
    rgb, mask, d = downsample(color, depth, 2)
    assert rgb.shape == (1, 2, 2, 3) and rgb[0, 0, 0, 0] == 200 and rgb[0, 1, 1, 0] == 0
    np.testing.assert_allclose(mask[0], [[0.5, 0], [0, 0]])
    np.testing.assert_allclose(d[0], [[1.2, 0], [0, 0]])


@pytest.mark.gl
def test_closing_one_renderer_leaves_the_others_working(renderer, gl_backend):
    # pyrender's EGL clean-up ends the display every renderer of a process
    # shares; a second renderer opened and closed (a mean-shape picture, say)
    # must not end the first one's context.
    box = box_mesh([-0.25] * 3, [0.25] * 3)
    K = cameras.intrinsics(64, 52.0)
    R, t = cameras.extrinsics(30.0, 20.0, 2.0)
    before = renderer.render(box, K, R[None], t[None], zfar=3.0)
    other = Renderer(64, 2, gl_backend)
    other.render(box, K, R[None], t[None], zfar=3.0)
    other.close()
    other.close()  # twice is harmless
    after = renderer.render(box, K, R[None], t[None], zfar=3.0)
    np.testing.assert_array_equal(before[0], after[0])
    np.testing.assert_array_equal(before[1], after[1])


@pytest.mark.gl
def test_render_images_equal_downsampled_buffers(renderer, mug):
    # The pipeline's path (block sums of the raw GL buffers, camera z of the
    # nearest window depth) gives what downsample makes of render's buffers.
    K = cameras.intrinsics(64, 52.0)
    Rs, ts = zip(*(cameras.extrinsics(a, e, 2.0) for a, e in [(0, 0), (75, 30), (200, 12)]))
    Rs, ts = np.stack(Rs), np.stack(ts)
    expected = downsample(*renderer.render(mug, K, Rs, ts, zfar=3.0), 4)
    got = renderer.render_images(mug, K, Rs, ts, zfar=3.0)
    for e, g in zip(expected, got):
        assert e.dtype == g.dtype and e.shape == g.shape
        np.testing.assert_array_equal(e, g)


def test_views_in_batches_equal_views_one_by_one(renderer, mug, monkeypatch):
    # Views drawn into framebuffers of their own and read back in batches
    # (any size) are the views drawn and read back one at a time.
    from s3d_data import render
    K = cameras.intrinsics(64, 52.0)
    Rs, ts = zip(*(cameras.extrinsics(15.0 * v, 3.0 * v, 2.0) for v in range(7)))
    Rs, ts = np.stack(Rs), np.stack(ts)
    one_by_one = [renderer.render_images(mug, K, Rs[v:v + 1], ts[v:v + 1], zfar=3.0)
                  for v in range(7)]
    view_bytes = 8 * (64 * 4) ** 2
    for batch in (1, 3, 7):
        monkeypatch.setattr(render, "_TARGET_BYTES", batch * view_bytes)
        got = renderer.render_images(mug, K, Rs, ts, zfar=3.0)
        for k in range(3):
            np.testing.assert_array_equal(got[k], np.concatenate([o[k] for o in one_by_one]))
    assert got[1].sum() > 0 and len(renderer._targets) >= 7


def test_lights_fixed_to_the_object_tell_the_front_from_the_back(renderer):
    # A cube: every view from az and az + 180 at the same elevation shows the
    # same silhouette; lit by the camera they also look alike, lit from the
    # object's front (-z) the view from behind is darker.
    cube = box_mesh((-0.3, -0.3, -0.3), (0.3, 0.3, 0.3))
    K = cameras.intrinsics(64, 52.0)
    Rs, ts = zip(*(cameras.extrinsics(a, 20.0, 2.0) for a in (180.0, 0.0)))
    Rs, ts = np.stack(Rs), np.stack(ts)

    def brightness(frame):
        rgb, mask, _ = renderer.render_images(cube, K, Rs, ts, zfar=3.0, light_frame=frame)
        return [float(rgb[i][mask[i] > 0.99].mean()) for i in range(2)]

    front, back = brightness("camera")
    assert abs(front - back) < 1.0
    front, back = brightness("object")
    assert front > back + 20.0
    # the view LIGHTS_FRONT_VIEW is lit as its camera lights it, bit for bit
    from s3d_data.render import LIGHTS_FRONT_VIEW
    R, t = cameras.extrinsics(*LIGHTS_FRONT_VIEW, 2.0)
    cam = renderer.render_images(cube, K, R[None], t[None], zfar=3.0)[0]
    obj = renderer.render_images(cube, K, R[None], t[None], zfar=3.0, light_frame="object")[0]
    np.testing.assert_array_equal(cam, obj)


_OFFSCREEN = """
import sys
from s3d_data.render import RenderError, Renderer, choose_backend, offscreen_process
from tests.conftest import box_mesh
offscreen_process()
r = Renderer(32, 2, choose_backend("auto"))
from s3d_data import cameras
K = cameras.intrinsics(32, 52.0)
R, t = cameras.extrinsics(30.0, 20.0, 2.0)
rgb, mask, depth = r.render_images(box_mesh((-0.3, -0.3, -0.3), (0.3, 0.3, 0.3)), K, R[None], t[None])
assert mask.sum() > 0
import pyrender
try:
    pyrender.Viewer(None)
except RenderError as e:
    print("viewer:", e)
print("pyglet" in sys.modules, "imageio" in sys.modules)
"""


@pytest.mark.gl
def test_a_render_worker_renders_without_pyrenders_viewer():
    """A worker (:func:`s3d_data.render.offscreen_process`) renders with
    pyrender loaded without its Viewer, pyglet and imageio, and a Viewer
    asked for there says why there is none."""
    proc = subprocess.run([sys.executable, "-c", _OFFSCREEN], capture_output=True, text=True,
                          timeout=300, cwd=HERE.parents[1])
    if proc.returncode != 0 and "no offscreen GL backend" in proc.stderr:
        skip_or_fail(proc.stderr.strip().splitlines()[-1])
    assert proc.returncode == 0, proc.stderr
    assert "viewer: pyrender's Viewer is not loaded" in proc.stdout
    assert proc.stdout.strip().splitlines()[-1] == "False False"
