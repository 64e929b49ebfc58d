"""Camera geometry of CONVENTIONS.md, in numpy.

Object frame: right-handed, y up.  Cameras follow OpenCV: x right, y down,
z forward; ``x_cam = R @ x_obj + t`` and ``(u*w, v*w, w) = K @ x_cam``.
``s3d_model.projection`` holds the torch twin of :func:`rotation_from_angles`;
a test checks they agree.
"""

from __future__ import annotations

import hashlib
import math

import numpy as np


def camera_center(azimuth_deg, elevation_deg, distance):
    """Camera centre in the object frame.

    azimuth_deg, elevation_deg: scalars or arrays (...,), degrees.
    distance: camera distance d, object units.
    Returns (..., 3) float64: ``d * (sin(az)cos(el), sin(el), cos(az)cos(el))``.
    """
    az = np.radians(np.asarray(azimuth_deg, dtype=np.float64))
    el = np.radians(np.asarray(elevation_deg, dtype=np.float64))
    return distance * np.stack(
        [np.sin(az) * np.cos(el), np.sin(el), np.cos(az) * np.cos(el)], axis=-1)


def look_at(center, target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0)):
    """OpenCV extrinsics of a camera at ``center`` looking at ``target``.

    center, target, up: (3,) object-frame points/direction.
    Returns R (3, 3) float64 whose rows are the camera x (right), y (down) and
    z (forward) axes in object coordinates, and t (3,) = -R @ center.
    """
    center = np.asarray(center, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - center
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=np.float64))
    norm = np.linalg.norm(x)
    if norm < 1e-9:
        raise ValueError(f"look_at: viewing direction {z.tolist()} is parallel to up {list(up)}")
    x /= norm
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ center


def rotation_from_angles(azimuth_deg, elevation_deg):
    """Closed form of ``look_at(camera_center(az, el, d))[0]`` (independent of d).

    azimuth_deg, elevation_deg: scalars or arrays (...,), degrees.
    Returns (..., 3, 3) float64.
    """
    az = np.radians(np.asarray(azimuth_deg, dtype=np.float64))
    el = np.radians(np.asarray(elevation_deg, dtype=np.float64))
    sa, ca, se, ce = np.sin(az), np.cos(az), np.sin(el), np.cos(el)
    zero = np.zeros_like(sa)
    rows = [
        np.stack([ca, zero, -sa], -1),
        np.stack([se * sa, -ce, se * ca], -1),
        np.stack([-ce * sa, -se, -ce * ca], -1),
    ]
    return np.stack(rows, -2)


def extrinsics(azimuth_deg, elevation_deg, distance):
    """R (3, 3) and t (3,) float64 of the view (az, el) at ``distance``.

    Since the camera looks at the origin, t = (0, 0, d) for every view.
    """
    R = rotation_from_angles(azimuth_deg, elevation_deg)
    t = -R @ camera_center(azimuth_deg, elevation_deg, distance)
    return R, t


def view_radius(distance, fov_deg):
    """Radius (object units) of the largest sphere about the object's centre
    that every view at ``distance`` with full field of view ``fov_deg``
    (degrees) sees whole: d sin(fov / 2).  A point inside it is within fov/2
    of the optical axis, so inside the image's inscribed circle."""
    return float(distance) * math.sin(math.radians(fov_deg) / 2.0)


def fov_for_radius(distance, radius):
    """The smallest full field of view (degrees) whose :func:`view_radius` at
    ``distance`` is ``radius`` (radius < distance)."""
    return 2.0 * math.degrees(math.asin(min(1.0, radius / float(distance))))


def intrinsics(image_size, fov_deg):
    """K (3, 3) float64 for a square image of ``image_size`` pixels whose full
    field of view is ``fov_deg``; principal point at the image centre."""
    f = (image_size / 2.0) / np.tan(np.radians(fov_deg) / 2.0)
    c = image_size / 2.0
    return np.array([[f, 0.0, c], [0.0, f, c], [0.0, 0.0, 1.0]])


def scale_intrinsics(K, factor):
    """K of the same camera on an image ``factor`` times larger per side.

    Pixel (u, v) of the small image covers [u, u+1) and maps onto the block
    [factor*u, factor*(u+1)) of the large one, so both f and c scale by factor.
    """
    S = np.diag([factor, factor, 1.0])
    return S @ np.asarray(K, dtype=np.float64)


def project_points(points, K, R, t):
    """Project object-frame points.

    points: (M, 3); K, R: (3, 3); t: (3,).
    Returns uv (M, 2) pixel coordinates (u = column, v = row, continuous) and
    z (M,) camera-space depth.
    """
    cam = np.asarray(points, dtype=np.float64) @ np.asarray(R).T + np.asarray(t)
    hom = cam @ np.asarray(K).T
    z = hom[:, 2]
    return hom[:, :2] / z[:, None], cam[:, 2]


def opengl_pose(R, t):
    """4x4 camera-to-world pose in OpenGL's camera convention (x right, y up,
    looking down -z), as pyrender expects, for OpenCV extrinsics R, t."""
    R = np.asarray(R, dtype=np.float64)
    pose = np.eye(4)
    pose[:3, :3] = R.T @ np.diag([1.0, -1.0, -1.0])
    pose[:3, 3] = -R.T @ np.asarray(t, dtype=np.float64)
    return pose


def stable_hash(text: str) -> int:
    """64-bit integer from sha256 of ``text``: equal on every machine and run."""
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "little")


def view_angles(seed, model_id, n_views=24, azimuth_step_deg=15.0,
                elevation_range_deg=(0.0, 40.0)):
    """Azimuths and elevations of a model's views, in degrees.

    View v has azimuth ``v * azimuth_step_deg`` (mod 360) and an elevation drawn
    uniformly from ``elevation_range_deg`` by a generator seeded with
    (seed, model_id, v) alone, so a re-run, any worker and any subset of models
    draw the same.
    Returns azimuth (n_views,), elevation (n_views,) float64.
    """
    h = stable_hash(model_id)
    lo, hi = elevation_range_deg
    els = np.array([
        np.random.default_rng([int(seed), h & 0xFFFFFFFF, h >> 32, v]).uniform(lo, hi)
        for v in range(n_views)
    ])
    azs = np.mod(np.arange(n_views) * float(azimuth_step_deg), 360.0)
    return azs, els
