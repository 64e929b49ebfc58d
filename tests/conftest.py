"""Shared fixtures: a GL backend for in-process renders, small meshes."""

import os

import numpy as np
import pytest
import trimesh

# CI sets this so that a missing GL backend fails the run instead of skipping.
REQUIRE_GL = os.environ.get("S3D_REQUIRE_GL") == "1"


def skip_or_fail(reason):
    if REQUIRE_GL:
        pytest.fail(f"S3D_REQUIRE_GL=1 but {reason}")
    pytest.skip(reason)


@pytest.fixture(scope="session")
def gl_backend():
    """The backend this test process renders with (EGL first, then OSMesa)."""
    from s3d_data.render import RenderError, choose_backend
    try:
        return choose_backend("auto")
    except RenderError as e:
        skip_or_fail(f"no offscreen GL backend: {e}")


@pytest.fixture(scope="session")
def renderer(gl_backend):
    from s3d_data.render import Renderer
    r = Renderer(64, 4, gl_backend)
    yield r
    r.close()


@pytest.fixture
def mug():
    """Procedural mug proc-mug-000001 (seed 0) in the object frame."""
    from s3d_data import procedural
    from s3d_data.frame import normalize
    mesh, _ = procedural.generate("mug", 0, 1)
    return normalize(mesh)[0]


def box_mesh(lo, hi):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    m = trimesh.creation.box(extents=hi - lo)
    m.apply_translation((lo + hi) / 2)
    return m
