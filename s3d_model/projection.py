"""Differentiable camera geometry and silhouette projection (torch).

The torch twins of :mod:`s3d_data.cameras` (CONVENTIONS.md, "Camera"):
camera centre ``C = d (sin az cos el, sin el, cos az cos el)`` looking at the
origin with world up +y, OpenCV axes (x right, y down, z forward),
``x_cam = R @ x_obj + t`` with ``t = (0, 0, d)``, ``(u w, v w, w) = K @ x_cam``
and pixel (row v, column u) covering ``[u, u+1) x [v, v+1)``.
``tests/model/test_projection.py`` checks they agree with the numpy code.

:func:`project_silhouette` is the paper's "camera projection": for every pixel
centre it casts the ray through the object's cube [-0.5, 0.5]^3, samples
``depth_samples`` points evenly between the ray's entry into and exit from
the cube, reads the occupancy at each by trilinear interpolation of the voxel
grid (cell (i, j, k) centred at ``((i+0.5)/N - 0.5, ...)``, zero outside the
cube) and takes the maximum over depth.  Everything is a smooth function of
the voxels and of K, R, t almost everywhere, so gradients reach both the
shape and the pose.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

HALF_DIAGONAL = math.sqrt(3.0) / 2.0


def _rotation_rows(ca, sa, ce, se):
    zero = torch.zeros_like(sa)
    rows = [
        torch.stack([ca, zero, -sa], -1),
        torch.stack([se * sa, -ce, se * ca], -1),
        torch.stack([-ce * sa, -se, -ce * ca], -1),
    ]
    return torch.stack(rows, -2)


def rotation_from_angles(azimuth_deg, elevation_deg):
    """R (..., 3, 3) of the view (az, el), degrees; as
    :func:`s3d_data.cameras.rotation_from_angles`, differentiable.

    azimuth_deg, elevation_deg: tensors (...,) (or floats) of one dtype.
    """
    az = torch.deg2rad(torch.as_tensor(azimuth_deg))
    el = torch.deg2rad(torch.as_tensor(elevation_deg, dtype=az.dtype, device=az.device))
    return _rotation_rows(torch.cos(az), torch.sin(az), torch.cos(el), torch.sin(el))


def rotation_from_cos_sin(cos_az, sin_az, elevation_deg):
    """R (..., 3, 3) from an azimuth given as a (cos, sin) pair and an
    elevation in degrees.  (cos, sin) are normalised first, so any non-zero
    2-vector is a valid azimuth; this is how the network's pose head (which
    predicts the pair to avoid the 0/360 wrap) builds its camera."""
    norm = torch.sqrt(cos_az * cos_az + sin_az * sin_az).clamp_min(1e-8)
    el = torch.deg2rad(elevation_deg)
    return _rotation_rows(cos_az / norm, sin_az / norm, torch.cos(el), torch.sin(el))


def extrinsics(azimuth_deg, elevation_deg, distance):
    """(R (..., 3, 3), t (..., 3)) of the view (az, el) at ``distance``;
    as :func:`s3d_data.cameras.extrinsics`: t = (0, 0, d) for every view."""
    R = rotation_from_angles(azimuth_deg, elevation_deg)
    t = torch.zeros(R.shape[:-1], dtype=R.dtype, device=R.device)
    t[..., 2] = distance
    return R, t


def silhouette_sizes(H: int) -> list[int]:
    """The silhouette sizes (pixels a side, at least 8) an H-px mask can be
    box-filtered to by :func:`at_silhouette_size`: H's divisors."""
    return [d for d in range(8, H + 1) if H % d == 0]


def fit_silhouette_size(fit_size: int, run_size: int, H: int) -> int:
    """The test-time fit's silhouettes, pixels a side, for ``[model]
    fit_size`` on H-px masks: ``run_size`` (the run's silhouette size) for 0,
    else the largest of :func:`silhouette_sizes` (H) at most ``fit_size``
    (H itself where ``fit_size`` is H or more), so that one setting serves
    every image size: 64 is 64 on 64- and 128-px masks, 48 on 96-px ones."""
    if fit_size <= 0:
        return run_size
    sizes = silhouette_sizes(H)
    return max((d for d in sizes if d <= fit_size), default=sizes[0])


def at_silhouette_size(mask, K, size):
    """A mask and its camera as the silhouette loss compares them:
    ``mask`` (B, H, H) in [0, 1] box-filtered to (B, size, size) and K
    (B, 3, 3) scaled to it; ``size`` must divide H (a ValueError says so)."""
    H = mask.shape[-1]
    if H % size:
        raise ValueError(f"silhouette size {size} must divide the mask's {H} px")
    K = K.clone()
    if size != H:
        mask = F.avg_pool2d(mask.float()[:, None], H // size)[:, 0]
        K[:, :2] *= size / H
    return mask, K


def camera_translation(n, distance, device=None, dtype=torch.float32):
    """t (n, 3) = (0, 0, ``distance``): every camera of CONVENTIONS looks at
    the origin from that distance, so its translation is the same."""
    t = torch.zeros(n, 3, dtype=dtype, device=device)
    t[:, 2] = distance
    return t


def intrinsics(image_size, fov_deg, dtype=torch.float32, device=None):
    """K (3, 3) of a square image of ``image_size`` pixels whose full field of
    view is ``fov_deg``; as :func:`s3d_data.cameras.intrinsics`."""
    f = (image_size / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
    c = image_size / 2.0
    return torch.tensor([[f, 0.0, c], [0.0, f, c], [0.0, 0.0, 1.0]], dtype=dtype, device=device)


def scale_intrinsics(K, factor):
    """K of the same camera on an image ``factor`` times larger per side
    (``factor`` < 1 for a smaller image): f and c scale together, so pixel
    (u, v) of the small image covers the block of the large one it should."""
    S = torch.tensor([factor, factor, 1.0], dtype=K.dtype, device=K.device)
    return K * S[:, None]


def project_points(points, K, R, t):
    """Project object-frame points: points (B, M, 3), K/R (B, 3, 3), t (B, 3).
    Returns uv (B, M, 2) (u = column, v = row, continuous) and z (B, M)."""
    cam = points @ R.transpose(-1, -2) + t[:, None, :]
    hom = cam @ K.transpose(-1, -2)
    return hom[..., :2] / hom[..., 2:3], cam[..., 2]


def pixel_rays(K, R, t, image_size):
    """Object-frame rays through the pixel centres.

    K, R: (B, 3, 3); t: (B, 3); image_size: H = W.
    Returns origins (B, 3) (the camera centres, ``-R^T t``) and directions
    (B, H*W, 3), scaled so that ``origin + s * direction`` has camera depth
    z = s; pixels in row-major order (row v, column u), centres at +0.5.
    """
    H = W = int(image_size)
    dtype, device = R.dtype, R.device
    v, u = torch.meshgrid(torch.arange(H, dtype=dtype, device=device) + 0.5,
                          torch.arange(W, dtype=dtype, device=device) + 0.5, indexing="ij")
    pix = torch.stack([u.reshape(-1), v.reshape(-1), torch.ones(H * W, dtype=dtype, device=device)], -1)
    d_cam = pix @ torch.linalg.inv(K).transpose(-1, -2)           # (B, P, 3), z = 1
    d_obj = d_cam @ R                                             # rows @ R == R^T @ d
    origin = -(R.transpose(-1, -2) @ t[..., None])[..., 0]        # (B, 3)
    return origin, d_obj


def _cube_interval(origin, direction):
    """Ray parameters (s_in, s_out) (B, P) where the rays enter and leave the
    cube [-0.5, 0.5]^3 (slab method); s_out = s_in for rays that miss."""
    o = origin[:, None, :]
    safe = torch.where(direction.abs() < 1e-9,
                       torch.full_like(direction, 1e-9) * torch.where(direction < 0, -1.0, 1.0),
                       direction)
    a = (-0.5 - o) / safe
    b = (0.5 - o) / safe
    s_in = torch.minimum(a, b).amax(-1).clamp_min(0.0)
    s_out = torch.maximum(a, b).amin(-1)
    return s_in, torch.maximum(s_out, s_in)


def sample_occupancy(voxels, points):
    """Trilinear occupancy of ``voxels`` (B, N, N, N) at object points
    (B, ..., 3); 0 outside the cube.  Returns (B, ...).

    ``grid_sample``'s grid (x, y, z) indexes the volume's (W, H, D) = its
    last dimension first, so point (x, y, z) of voxels[b, i, j, k] (i <-> x)
    is passed as (z, y, x) scaled to [-1, 1] (align_corners=False: -1 and +1
    are the outer faces of the first and last cells, i.e. x = -0.5, 0.5).
    """
    return _sample_grid(voxels, 2.0 * points.flip(-1))


def _sample_grid(voxels, grid):
    """grid_sample at points already in grid order and scale (2 * (z, y, x))."""
    B = voxels.shape[0]
    lead = grid.shape[1:-1]
    occ = F.grid_sample(voxels[:, None], grid.reshape(B, 1, 1, -1, 3).to(voxels.dtype),
                        mode="bilinear", padding_mode="zeros", align_corners=False)
    return occ.reshape(B, *lead)


def displacement_at(warp, grid):
    """A coarse displacement lattice read at sample points, in grid order and
    scale: warp (B, 3, G, G, G) object-unit displacements along (x, y, z) at
    G points a side from corner to corner of the cube, indexed [x, y, z]
    like the voxels; grid (B, ..., 3) points as 2 * (z, y, x).  Returns (B,
    ..., 3) the trilinear displacement there, also as 2 * (z, y, x) (the
    lattice's edge beyond the cube).  Differentiable in both."""
    B, lead = grid.shape[0], grid.shape[1:-1]
    d = F.grid_sample(warp.to(grid.dtype), grid.reshape(B, 1, 1, -1, 3), mode="bilinear",
                      padding_mode="border", align_corners=True)        # (B, 3, 1, 1, P)
    return 2.0 * d.reshape(B, 3, -1).transpose(1, 2).flip(-1).reshape(B, *lead, 3)


RAYS = ("max", "drc")
"""How a ray's samples make its silhouette value (:func:`project_silhouette`)."""


def project_silhouette(voxels, K, R, t, image_size, depth_samples, chunk_pixels=None, ray="max",
                       scale=None, warp=None):
    """Differentiable silhouettes of voxel grids.

    voxels: (B, N, N, N) float occupancy in [0, 1], indexed [i, j, k] <->
      (x, y, z) as CONVENTIONS.
    K, R: (B, 3, 3); t: (B, 3): the cameras (CONVENTIONS), K for an image of
      ``image_size`` pixels (use :func:`scale_intrinsics` for another size).
    image_size: H = W of the output.
    depth_samples: points per ray, evenly spaced from the ray's entry into the
      cube [-0.5, 0.5]^3 to its exit (a ray crossing the full diagonal gets a
      spacing of sqrt(3)/depth_samples; 2 N keeps it under a cell).
    chunk_pixels: process this many pixels at a time (bounds memory); None = all.
    ray: ``max``, the paper's maximum occupancy along each pixel's ray (only
      the largest sample gets a gradient), or ``drc``, the probability that
      the ray stops in the cube, 1 - prod_s (1 - v_s) (Tulsiani et al.'s
      differentiable ray consistency: every sample gets one).
    scale: (B, 3) or None: project V stretched about the cube's centre by
      this much along x, y, z (:func:`s3d_model.fitting.stretch`: each sample
      point p reads V at p / scale, zero outside the cube) without resampling
      the grid.
    warp: (B, 3, G, G, G) or None: project V warped by this coarse
      displacement lattice (:func:`displacement_at`; each sample point p
      reads V at p - D(p), then divided by ``scale``: the warp of the
      stretched V, :func:`s3d_model.fitting.warp`) without resampling the grid.
    Returns (B, H, W) in [0, 1] (0 for rays that miss the cube).
    Differentiable w.r.t. voxels, K, R, t.
    """
    if voxels.dim() != 4 or voxels.shape[1] != voxels.shape[2] or voxels.shape[2] != voxels.shape[3]:
        raise ValueError(f"project_silhouette: voxels must be (B, N, N, N), got {tuple(voxels.shape)}")
    if ray not in RAYS:
        raise ValueError(f"project_silhouette: ray {ray!r} is not one of {', '.join(RAYS)}")
    with torch.autocast(device_type=voxels.device.type, enabled=False):
        return _project(voxels, K, R, t, int(image_size), int(depth_samples), chunk_pixels, ray,
                        scale, warp)


def _project(voxels, K, R, t, image_size, depth_samples, chunk_pixels, ray, scale=None,
             warp=None):
    if voxels.dtype not in (torch.float32, torch.float64):
        voxels = voxels.float()
    B = voxels.shape[0]
    dtype = voxels.dtype
    K, R, t = K.to(dtype), R.to(dtype), t.to(dtype)
    origin, direction = pixel_rays(K, R, t, image_size)
    P = direction.shape[1]
    frac = (torch.arange(depth_samples, dtype=dtype, device=voxels.device) + 0.5) / depth_samples
    step = chunk_pixels or P
    out = []
    for start in range(0, P, step):
        d = direction[:, start:start + step]
        s_in, s_out = _cube_interval(origin, d)
        s = s_in[..., None] + (s_out - s_in)[..., None] * frac           # (B, p, S)
        # Points straight in grid_sample's order and scale: 2 * (z, y, x).
        o_g, d_g = 2.0 * origin.flip(-1), 2.0 * d.flip(-1)
        grid = o_g[:, None, None, :] + s[..., None] * d_g[:, :, None, :]  # (B, p, S, 3)
        if warp is not None:
            grid = grid - displacement_at(warp, grid)
        if scale is not None:
            grid = grid / scale.to(dtype).flip(-1)[:, None, None, :]
        occ = _sample_grid(voxels, grid)
        if ray == "drc":
            out.append(1.0 - torch.exp(torch.log1p(-occ.clamp(0.0, 1.0 - 1e-6)).sum(-1)))
        else:
            out.append(occ.amax(-1))
    return torch.cat(out, 1).reshape(B, image_size, image_size)
