"""The network of Mees et al. (IROS 2019): one image -> viewpoint + 3D shape.

::

    rgb (B, 3, 64, 64)
      -> encoder: conv 5x5/2 x3 (64, 128, 256 ch), LeakyReLU 0.2   -> (B, 256, 8, 8)
      -> bottleneck: FC 512, 512, 256, LeakyReLU 0.2               -> code (B, 256)
      -> viewpoint head: FC pose_hidden, LeakyReLU; FC M * 3 (+ M selector logits)
           per hypothesis: (cos az, sin az) -> azimuth = atan2(sin, cos) in [0, 360)
                           elevation = lo + (hi - lo) * sigmoid(logit)  (dataset range)
      -> 3D decoder: FC 512, LeakyReLU, reshape (8, 4, 4, 4);
           up-conv 4^3/2 (256 ch), LeakyReLU; up-conv (128 ch), LeakyReLU; up-conv (1 ch)
           -> residual dV (B, 32, 32, 32)
      -> V = clamp(V^ + dV, 0, 1) (or sigmoid(logit V^ + dV)), V^ = the mean shape

All sizes except the outputs are multiplied by ``ModelConfig.width``.  The
azimuth is predicted as a point on the circle, so there is no seam at 0/360:
the projection builds R from the normalised (cos, sin) directly
(:func:`s3d_model.projection.rotation_from_cos_sin`).  The decoder's last
layer starts at zero, so an untrained decoder outputs exactly the mean shape.
Voxel grids are indexed [i, j, k] <-> (x, y, z) as CONVENTIONS.md; the
decoder's output (B, 1, D, H, W) is read with D = i, H = j, W = k.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import ModelConfig, scaled
from .fitting import (FreePart, coarse_residual, fit_from_starts, mirrored, scale_axes,
                      scale_prior, stretch, warp)
from .projection import (at_silhouette_size, camera_translation, fit_silhouette_size,
                         project_silhouette, rotation_from_angles, rotation_from_cos_sin)

_SLOPE = 0.2
_EPS = 0.01


def decoder_resolution(cfg: ModelConfig) -> int:
    """Side of the grid the decoder of ``cfg`` produces: 4 * 2^(layers)."""
    return 4 * 2 ** (len(cfg.decoder_channels) + 1)


class Encoder(nn.Module):
    """Image (B, 3, S, S) in [0, 1] -> code (B, bottleneck[-1])."""

    def __init__(self, cfg: ModelConfig, image_size: int, in_channels: int = 3):
        super().__init__()
        layers, c_in, side = [], in_channels, image_size
        for c in cfg.encoder_channels:
            c_out = scaled(c, cfg.width)
            layers += [nn.Conv2d(c_in, c_out, 5, stride=2, padding=2), nn.LeakyReLU(_SLOPE)]
            c_in, side = c_out, (side + 1) // 2
        self.conv = nn.Sequential(*layers)
        fcs, n_in = [], c_in * side * side
        for units in cfg.bottleneck:
            n_out = scaled(units, cfg.width)
            fcs += [nn.Linear(n_in, n_out), nn.LeakyReLU(_SLOPE)]
            n_in = n_out
        self.fc = nn.Sequential(*fcs)
        self.code_size = n_in

    def forward(self, rgb):
        x = self.conv(rgb * 2.0 - 1.0)
        return self.fc(x.flatten(1))


class PoseHead(nn.Module):
    """code -> M pose hypotheses (cos az, sin az, elevation logit), for
    M > 1 M selector logits, and with ``pose_student`` one student pose.
    Hypothesis m's azimuth bias starts at 360 m / M degrees and its weights
    small, so the hypotheses start spread around the circle."""

    def __init__(self, cfg: ModelConfig, code_size: int):
        super().__init__()
        self.m = cfg.pose_hypotheses
        hidden = scaled(cfg.pose_hidden, cfg.width)
        self.hidden = nn.Sequential(nn.Linear(code_size, hidden), nn.LeakyReLU(_SLOPE))
        self.out = nn.Linear(hidden, self.m * 3)
        self.select = nn.Linear(hidden, self.m) if self.m > 1 else None
        self.student = nn.Linear(hidden, 3) if cfg.pose_student else None
        with torch.no_grad():
            self.out.weight.mul_(0.1)
            ang = torch.arange(self.m, dtype=torch.float32) * (2 * math.pi / self.m)
            bias = torch.stack([torch.cos(ang), torch.sin(ang), torch.zeros(self.m)], -1)
            self.out.bias.copy_(bias.reshape(-1))
            if self.select is not None:
                self.select.weight.mul_(0.1)
                self.select.bias.zero_()

    def forward(self, code):
        """(raw (B, M, 3), selector logits (B, M) or None, student raw (B, 3) or None)."""
        h = self.hidden(code)
        raw = self.out(h).reshape(-1, self.m, 3)
        logits = self.select(h) if self.select is not None else None
        student = self.student(h) if self.student is not None else None
        return raw, logits, student


class ShapeDecoder(nn.Module):
    """code -> raw residual (B, N, N, N): FC, then up-convolutions from 4^3,
    the last to 1 channel; with ``residual_upsample`` u > 1 the last log2(u)
    up-convolutions are left out and the (N / u)^3 output is trilinearly
    upsampled to N^3."""

    def __init__(self, cfg: ModelConfig, code_size: int):
        super().__init__()
        self.n = decoder_resolution(cfg)
        fc = scaled(cfg.decoder_fc, cfg.width)
        n_up = len(cfg.decoder_channels) + 1 - int(math.log2(cfg.residual_upsample))
        self.c0 = fc // 64 if n_up else 1
        self.fc = (nn.Sequential(nn.Linear(code_size, self.c0 * 64), nn.LeakyReLU(_SLOPE))
                   if n_up else nn.Linear(code_size, 64))
        layers, c_in = [], self.c0
        for c in cfg.decoder_channels[:max(0, n_up - 1)]:
            c_out = scaled(c, cfg.width)
            layers += [nn.ConvTranspose3d(c_in, c_out, 4, stride=2, padding=1), nn.LeakyReLU(_SLOPE)]
            c_in = c_out
        if n_up:
            layers.append(nn.ConvTranspose3d(c_in, 1, 4, stride=2, padding=1))
        self.up = nn.Sequential(*layers)
        self.last = layers[-1] if n_up else self.fc
        if cfg.decoder_init == "zero":
            nn.init.zeros_(self.last.weight)
            nn.init.zeros_(self.last.bias)

    def is_zero(self):
        """True while the last layer is all zero (a fresh decoder): the
        output is then exactly 0 whatever the input."""
        return not bool(self.last.weight.any()) and not bool(self.last.bias.any())

    def forward(self, code):
        n = self.n
        if not torch.is_grad_enabled() and self.is_zero():
            return code.new_zeros(code.shape[0], n, n, n)
        x = self.up(self.fc(code).reshape(-1, self.c0, 4, 4, 4))
        if x.shape[-1] != n:
            x = F.interpolate(x, size=(n, n, n), mode="trilinear", align_corners=False)
        return x[:, 0]


class BasisHead(nn.Module):
    """code -> coefficients c (B, K) of the shape basis, starting at 0."""

    def __init__(self, code_size: int, k: int):
        super().__init__()
        self.fc = nn.Linear(code_size, k)
        nn.init.zeros_(self.fc.weight)
        nn.init.zeros_(self.fc.bias)

    def forward(self, code):
        return self.fc(code)


STRETCH_BOUND = math.log(3.0)
"""Bound of the network's log stretch per axis (``[model] stretch_head``):
1/3 to 3 times the template's size, past the 1/2 to 2 of the off-catalogue
mugs' and chairs' proportions."""


class StretchHead(nn.Module):
    """code -> log scales (B, 3) along x, y, z of the stretch of V
    (``[model] stretch_head``; ``width``: x and z one value), bounded by
    :data:`STRETCH_BOUND`, starting at 0 (no stretch)."""

    def __init__(self, code_size: int, axes: str):
        super().__init__()
        self.axes = axes
        self.fc = nn.Linear(code_size, 3 if axes == "xyz" else 2)
        nn.init.zeros_(self.fc.weight)
        nn.init.zeros_(self.fc.bias)

    def forward(self, code):
        raw = STRETCH_BOUND * torch.tanh(self.fc(code) / STRETCH_BOUND)
        return raw if self.axes == "xyz" else raw[:, [0, 1, 0]]


MIRROR_AXES = {"x": 0, "z": 2}
"""Voxel axis ([x, y, z]) that a category's mirror plane (x = 0, z = 0) flips."""


def silhouette_errors(voxels, K, R, distance, mask, size, depth_samples, scale=None):
    """How well each pose hypothesis explains a mask: (B, M) mean squared
    difference between the silhouette of ``voxels[b]`` (B, N, N, N) seen
    through each rotation ``R[b, m]`` (B, M, 3, 3) -- K (B, 3, 3) of the
    mask's image, t = (0, 0, ``distance``) -- rendered at ``size`` pixels
    with ``depth_samples`` per ray, and ``mask[b]`` (B, H, H) box-filtered
    to ``size`` (which must divide H); ``scale`` (B, 3) or None: each V
    stretched along x, y, z by it (:func:`project_silhouette`).  The
    training's best hypothesis and the test-time re-projection choice are
    both its argmin; no gradients."""
    B, m = R.shape[:2]
    with torch.no_grad():
        mask_s, K_s = at_silhouette_size(mask, K.float(), size)
        mask_s = mask_s[:, None]                                 # (B, 1, s, s)
        t = camera_translation(B * m, distance, voxels.device)
        sil = project_silhouette(voxels.float().repeat_interleave(m, 0),
                                 K_s.repeat_interleave(m, 0), R.float().reshape(B * m, 3, 3), t,
                                 size, depth_samples,
                                 scale=None if scale is None else
                                 scale.float().repeat_interleave(m, 0))
        return ((sil.reshape(B, m, size, size) - mask_s) ** 2).mean((-1, -2))


CHOICES = ("selector", "silhouette", "silhouette_meanshape", "student")
"""The test-time choices of the pose: one of the M hypotheses by the
selector's logits (from the image alone), or the one whose re-projection of
the predicted V, or of the mean shape, best matches the input's mask; or
the student head's pose (where the network has one)."""


def reprojection_choice(cfg: ModelConfig) -> str:
    """The re-projection choice (:data:`CHOICES`) of ``[model]
    pose_select_shape``: by the mean shape's or the predicted V's silhouette."""
    return "silhouette_meanshape" if cfg.pose_select_shape == "meanshape" else "silhouette"


def test_time_choice(cfg: ModelConfig) -> str:
    """The choice (:data:`CHOICES`) of ``[model] pose_select`` / ``pose_select_shape``."""
    if cfg.pose_select in ("selector", "student"):
        return cfg.pose_select
    return reprojection_choice(cfg)


@dataclass
class Inference:
    """What the network makes of B images (:meth:`S3DNet.infer`)."""

    voxels: torch.Tensor
    """(B, N, N, N) V in [0, 1], indexed [x, y, z]."""
    residual: torch.Tensor
    """(B, N, N, N) dV."""
    hypotheses: dict
    """All M pose hypotheses (:meth:`S3DNet.pose`): cos, sin, azimuth,
    elevation (B, M) degrees, R (B, M, 3, 3), logits (B, M) or None."""
    choices: dict
    """{choice (:data:`CHOICES`): (B,) long index of its hypothesis}: the
    selector's always, the re-projection choices where a mask was given."""
    chosen: str
    """The test-time choice: the run's, where a mask was given (or it needs
    none), else the selector."""
    student: dict | None = None
    """The student head's pose (cos, sin, azimuth, elevation (B,), R (B, 3, 3)), or None."""
    network_voxels: torch.Tensor | None = None
    """(B, N, N, N) the network's V before the test-time fit to the mask
    (``[model] fit_steps``), where one was made; ``voxels`` is then the
    fitted V.  None without a fit."""
    network_pose: dict | None = None
    """The chosen hypothesis before the fit (as :meth:`pose`), or None without one."""
    fitted_pose: dict | None = None
    """The pose after the fit (the chosen one, refined with ``fit_pose_lr``),
    which :meth:`pose` then returns; None without a fit."""
    fitted_scale: torch.Tensor | None = None
    """(B, 3) the stretch of V along x, y, z that ``voxels`` has (the fit's,
    ``[model] fit_scale_lr``, from the network's; else the network's,
    ``stretch_head``); ``residual`` is not stretched.  None without either."""
    network_scale: torch.Tensor | None = None
    """(B, 3) the network's stretch (``[model] stretch_head``), which
    ``network_voxels`` (or, without a fit, ``voxels``) has; None without one."""

    def pose(self, choice: str | None = None) -> dict:
        """The pose of ``choice`` per image: cos, sin, azimuth, elevation (B,),
        R (B, 3, 3); by default the chosen one (after the test-time fit,
        where one was made)."""
        if choice is None and self.fitted_pose is not None:
            return self.fitted_pose
        choice = choice or self.chosen
        if choice == "student":
            return self.student
        return S3DNet.select(self.hypotheses, self.choices[choice])


class S3DNet(nn.Module):
    """The whole model.  ``meanshape`` (N, N, N) in [0, 1]; ``elevation_range``
    (lo, hi) degrees maps the elevation logit; ``image_size`` is the input
    side; ``basis`` (K, N, N, N) the shape basis of ``[model] basis_size``;
    ``mirror_plane`` (``"x"``, ``"z"``) the category's plane for ``[model]
    mirror``; ``width_coupling`` how far its depth follows its width
    (:func:`s3d_data.meanshape.width_coupling`, or None) and
    ``front_side_iou`` how alike it looks from the front and the side
    (:func:`s3d_data.meanshape.front_side_iou`, or None), which ``[model]
    fit_scale_axes = "auto"`` reads (``stretch_head = "auto"`` the coupling
    alone: a head with x and z apart does not learn them apart,
    docs/TRAINING.md).  The mean shape, basis and range are buffers, not saved with
    the weights: the run record (:mod:`s3d_model.run`) holds them."""

    def __init__(self, cfg: ModelConfig, meanshape, elevation_range, image_size, basis=None,
                 mirror_plane=None, width_coupling=None, front_side_iou=None):
        super().__init__()
        meanshape = torch.as_tensor(meanshape, dtype=torch.float32)
        n = decoder_resolution(cfg)
        if tuple(meanshape.shape) != (n, n, n):
            raise ValueError(f"the mean shape is {tuple(meanshape.shape)} but the decoder of this "
                             f"config makes {n}^3 grids (decoder_channels has "
                             f"{len(cfg.decoder_channels)} entries: 4 * 2^(entries + 1) = {n})")
        k = cfg.basis_size
        basis = torch.zeros(0, n, n, n) if basis is None else torch.as_tensor(basis).float()
        if tuple(basis.shape) != (k, n, n, n):
            raise ValueError(f"[model] basis_size = {k} needs a ({k}, {n}, {n}, {n}) shape "
                             f"basis, got {tuple(basis.shape)}")
        if cfg.mirror and mirror_plane not in MIRROR_AXES:
            raise ValueError(f"[model] mirror = true needs the category's mirror plane "
                             f"(x or z), got {mirror_plane!r}")
        self.cfg = cfg
        self.image_size = int(image_size)
        self.mirror_axis = MIRROR_AXES[mirror_plane] if cfg.mirror else None
        self.mirror_plane = mirror_plane
        self.width_coupling = None if width_coupling is None else float(width_coupling)
        self.front_side_iou = None if front_side_iou is None else float(front_side_iou)
        self.register_buffer("meanshape", meanshape.clone(), persistent=False)
        self.register_buffer("basis", basis.reshape(k, n ** 3).clone(), persistent=False)
        self.register_buffer("elevation_range", torch.tensor([float(elevation_range[0]),
                                                              float(elevation_range[1])]),
                             persistent=False)
        m = cfg.pose_hypotheses
        # Each hypothesis's recent share of wins in training ([train] balance_weight);
        # saved with the weights so that a resumed run picks as an uninterrupted one.
        self.register_buffer("usage", torch.full((m,), 1.0 / m))
        self.encoder = Encoder(cfg, image_size)
        self.pose_head = PoseHead(cfg, self.encoder.code_size)
        self.decoder = ShapeDecoder(cfg, self.encoder.code_size) if cfg.free_residual else None
        self.basis_head = BasisHead(self.encoder.code_size, k) if k else None
        self.stretch_head = (StretchHead(self.encoder.code_size,
                                         scale_axes(cfg.stretch_head, self.width_coupling))
                             if cfg.stretch_head != "none" else None)

    def param_groups(self):
        """{part name: its parameters}, for per-part learning rates and the
        frozen stage: the shape's parts (decoder, basis head) are ``decoder``;
        the stretch head learns with the pose (``pose``), in stage 1 too."""
        shape = [p for part in (self.decoder, self.basis_head) if part is not None
                 for p in part.parameters()]
        pose = [p for part in (self.pose_head, self.stretch_head) if part is not None
                for p in part.parameters()]
        return {"encoder": list(self.encoder.parameters()), "pose": pose, "decoder": shape}

    def encode(self, rgb):
        """rgb (B, H, W, 3) uint8 or (B, 3, H, W) float in [0, 1] -> code."""
        if rgb.dtype == torch.uint8:
            rgb = rgb.permute(0, 3, 1, 2).float() / 255.0
        return self.encoder(rgb)

    def _angles(self, raw):
        """(cos, sin, azimuth, elevation, R) of raw (..., 3) pose outputs."""
        c, s = raw[..., 0], raw[..., 1]
        norm = torch.sqrt(c * c + s * s).clamp_min(1e-8)
        c, s = c / norm, s / norm
        lo, hi = self.elevation_range[0], self.elevation_range[1]
        el = lo + (hi - lo) * torch.sigmoid(raw[..., 2])
        az = torch.remainder(torch.rad2deg(torch.atan2(s, c)), 360.0)
        return {"cos": c, "sin": s, "azimuth": az, "elevation": el,
                "R": rotation_from_cos_sin(c, s, el)}

    def pose(self, code):
        """Hypotheses of the viewpoint: dict with ``cos``, ``sin`` (B, M)
        (normalised), ``azimuth`` (B, M) degrees in [0, 360), ``elevation``
        (B, M) degrees, ``R`` (B, M, 3, 3), ``logits`` (B, M) or None, and
        ``student``: the student head's pose (the same keys, (B,)) or None."""
        raw, logits, student = self.pose_head(code)
        return {**self._angles(raw), "logits": logits,
                "student": self._angles(student) if student is not None else None}

    def log_scale(self, code):
        """(B, 3) log stretch of V along x, y, z (``[model] stretch_head``),
        or None without the head."""
        return None if self.stretch_head is None else self.stretch_head(code)

    def coefficients(self, code):
        """Basis coefficients c (B, K) (``[model] basis_size`` > 0)."""
        return self.basis_head(code)

    def residual(self, code, coefficients=None):
        """The residual dV (B, N, N, N): the decoder's (bounded when
        residual_bound > 0) plus sum_k c_k B_k of the basis coefficients
        (given, or computed from ``code``)."""
        dv = self._decoder_residual(code)
        if self.basis_head is not None:
            c = self.coefficients(code) if coefficients is None else coefficients
            dv = self._plus_basis(dv, c)
        return dv

    def _decoder_residual(self, code):
        """The 3D decoder's part of dV (B, N, N, N), or None without one."""
        if self.decoder is None:
            return None
        raw = self.decoder(code)
        b = self.cfg.residual_bound
        return b * torch.tanh(raw / b) if b > 0 else raw

    def _plus_basis(self, dv, c):
        """dV (or None) plus sum_k c_k B_k of coefficients c (B, K)."""
        n = self.meanshape.shape[0]
        part = (c @ self.basis).reshape(-1, n, n, n)
        return part if dv is None else dv + part

    def compose(self, residual):
        """V (B, N, N, N) from the residual and the mean shape (or, with
        ``shape_prior = "none"``, from the residual alone), made symmetric
        about the mirror plane with ``[model] mirror``; in [0, 1] but for
        ``residual = "add"``."""
        if self.cfg.shape_prior == "none":
            V = torch.sigmoid(residual)
        elif self.cfg.residual == "logit":
            m = self.meanshape.clamp(_EPS, 1 - _EPS)
            V = torch.sigmoid(torch.log(m / (1 - m)) + residual)
        elif self.cfg.residual == "add":
            V = self.meanshape + residual
        else:
            V = (self.meanshape + residual).clamp(0.0, 1.0)
        return mirrored(V, self.mirror_axis)

    @staticmethod
    def selector_index(pose):
        """(B,) the selector's hypothesis per image (hypothesis 0 when M = 1)."""
        logits = pose["logits"]
        if logits is not None:
            return logits.argmax(-1)
        return torch.zeros(pose["azimuth"].shape[0], dtype=torch.long,
                           device=pose["azimuth"].device)

    @staticmethod
    def select(pose, index=None):
        """One hypothesis per image: ``index`` (B,) long, or the selector's
        choice.  Returns a dict of (B, ...) tensors."""
        if index is None:
            index = S3DNet.selector_index(pose)
        ar = torch.arange(index.shape[0], device=index.device)
        return {k: v[ar, index] for k, v in pose.items()
                if k not in ("logits", "student") and v is not None}

    def _reprojection_errors(self, cache, name, V, scale, pose, mask, K, distance, size,
                             depth_samples):
        """(B, M) :func:`silhouette_errors` of the hypotheses with the shape of
        choice ``name`` (``silhouette``: V; ``silhouette_meanshape``: the mean
        shape), both stretched by the network's ``scale`` (B, 3) where it has
        one, computed once per :meth:`infer` call and kept in ``cache`` (the
        choice and the fit's starts both read them)."""
        if name not in cache:
            shape = V if name == "silhouette" else self.meanshape.expand(len(V), -1, -1, -1)
            cache[name] = silhouette_errors(shape, K, pose["R"], distance, mask, size,
                                            depth_samples, scale)
        return cache[name]

    def infer(self, rgb, mask=None, K=None, distance=None, size=None, depth_samples=None,
              choices=(), fit=True) -> Inference:
        """The one inference path: images (B, H, W, 3) uint8 -> voxels and a pose.

        Without a mask the selector chooses the pose.  With the input's
        ``mask`` (B, H, W) in [0, 1], its ``K`` (B, 3, 3) and the camera
        ``distance``, the run's test-time choice (``[model] pose_select``;
        re-projection at ``size`` pixels and ``depth_samples`` per ray, the
        run's silhouette size and depth samples) is made, and so are the
        other ``choices`` asked for (for a report of every way to choose);
        then, with ``[model] fit_steps`` and ``fit``, the shape (and with
        ``fit_pose_lr`` the pose) is fitted to the mask from there
        (:func:`s3d_model.fitting.fit_from_starts`).
        """
        code = self.encode(rgb).float()
        base = self._decoder_residual(code)
        coeff = self.coefficients(code).float() if self.basis_head is not None else None
        dv = base if coeff is None else self._plus_basis(base, coeff)
        V = self.compose(dv).float()
        log_s = self.log_scale(code)
        scale = None if log_s is None else torch.exp(log_s)
        pose = self.pose(code)
        B = pose["azimuth"].shape[0]
        made = {"selector": self.selector_index(pose)}
        errors = {}   # re-projection errors per choice, shared by the choice and the fit
        chosen = "student" if self.cfg.pose_select == "student" else "selector"
        if mask is not None and K is not None and distance is not None:
            if size is None or depth_samples is None:
                raise ValueError("infer: a mask needs the re-projection's size and depth_samples")
            size = min(int(size), mask.shape[-1])
            chosen = test_time_choice(self.cfg)
            for name in dict.fromkeys((chosen, *choices)):
                if name not in ("selector", "student"):
                    made[name] = (torch.zeros(B, dtype=torch.long, device=mask.device)
                                  if pose["azimuth"].shape[1] == 1 else
                                  self._reprojection_errors(errors, name, V, scale, pose,
                                                            mask, K, distance, size,
                                                            depth_samples).argmin(1))
        out = Inference(V if log_s is None else stretch(V, log_s), dv, pose, made, chosen,
                        pose.get("student"), fitted_scale=scale, network_scale=scale)
        cfg = self.cfg
        if fit and cfg.fit_steps and coeff is not None and mask is not None and K is not None \
                and distance is not None:
            starts = self._fit_starts(out, errors, V, mask, K, distance, size, depth_samples)
            fit = self.fit_from(coeff, base, log_s, starts, mask, K, distance, size,
                                depth_samples)
            out.network_voxels, out.network_pose = out.voxels, out.pose()
            out.residual = self.fitted_residual(base, fit.c, fit.residual)
            out.voxels = self.fitted_voxels(base, fit, log_s is not None)
            if self.fit_stretches(log_s is not None):
                out.fitted_scale = torch.exp(fit.log_scale)
            out.fitted_pose = fit.pose
        return out

    def fitted_voxels(self, base, fit, stretched=True):
        """V (B, N, N, N) in [0, 1] of a fit's answer (a
        :class:`~s3d_model.fitting.Fit` from the decoder's part ``base``):
        composed, stretched by its log scales where the fit or the network
        stretches (``[model] fit_scale_lr``, or ``stretched``: the network's
        own stretch), warped by its lattice where it has one."""
        V = self.compose(self.fitted_residual(base, fit.c, fit.residual)).float()
        if self.fit_stretches(stretched):
            V = stretch(V, fit.log_scale)
        return V if fit.warp is None else warp(V, fit.warp)

    def fit_stretches(self, network_stretches):
        """Whether a fit's answer is stretched by its log scales: where the
        fit stretches (``[model] fit_scale_lr``) or the network does
        (``network_stretches``: it has a stretch head)."""
        return self.cfg.fit_scale_lr > 0 or network_stretches

    def fit_projections(self, size, depth_samples, H):
        """The test-time fit's projections, ((size, depth samples) of its
        main steps, (size, depth samples) of its refinement): the run's
        ``size`` and ``depth_samples`` then ``[model] fit_size`` (at most, for
        masks of H px) and ``fit_depth_samples`` with ``fit_refine_steps``,
        else the latter for the whole fit."""
        cfg = self.cfg
        fine = (fit_silhouette_size(cfg.fit_size, size, H), cfg.fit_depth_samples or depth_samples)
        return ((size, depth_samples) if cfg.fit_refine_steps else fine), fine

    def fit_from(self, coeff, base, log_s, starts, mask, K, distance, size, depth_samples,
                 pose_lr=None):
        """The run's test-time fit (:func:`s3d_model.fitting.fit_from_starts`
        with every ``[model] fit_*`` setting) of the network's coefficients
        ``coeff`` (B, K), decoder part ``base`` and stretch ``log_s`` (B, 3)
        or None, from ``starts`` (B, S); pose_lr: the pose's step size
        instead of ``fit_pose_lr`` (0: held at the starts).  Returns
        fit_from_starts' :class:`~s3d_model.fitting.Fit`."""
        cfg = self.cfg
        first, fine = self.fit_projections(size, depth_samples, mask.shape[-1])
        return fit_from_starts(
            self.compose, self.basis, coeff, starts, mask, K, distance, *first,
            cfg.fit_steps, cfg.fit_prior, cfg.fit_lr,
            cfg.fit_pose_lr if pose_lr is None else pose_lr, self.elevation_range,
            base, cfg.fit_per_area, cfg.fit_scale_lr, self.fit_scale_prior, self.fit_scale_axes,
            cfg.fit_screen_steps, cfg.fit_starts, log_s, cfg.fit_refine_steps, *fine,
            self.fit_residual, self.fit_warp, cfg.fit_rank)

    def _fit_starts(self, out, errors, V, mask, K, distance, size, depth_samples):
        """The test-time fit's start poses (B, S) (``[model] fit_starts``): the
        chosen pose, then the other hypotheses by the re-projection error of
        ``pose_select_shape``'s shape (from ``errors``, the choice's cache,
        where the choice already made them), then ``fit_azimuth_starts``
        azimuths evenly around the circle from the chosen one, at its
        elevation, then ``fit_elevation_starts`` elevations evenly over the
        run's range, at its azimuth."""
        first = out.pose()
        hyp = out.hypotheses
        B, m = hyp["azimuth"].shape
        S = min(self.cfg.fit_starts, m + (0 if out.chosen in out.choices else 1))
        starts = {k: first[k][:, None] for k in ("azimuth", "elevation", "R")}
        if S > 1:
            starts = self._hypothesis_starts(starts, out, errors, V, mask, K, distance, size,
                                             depth_samples, S)
        n, e = self.cfg.fit_azimuth_starts, self.cfg.fit_elevation_starts
        like = {"device": first["azimuth"].device, "dtype": first["azimuth"].dtype}
        grids = []
        if n:
            grids.append((torch.remainder(first["azimuth"][:, None] + 360.0 / (n + 1)
                                          * torch.arange(1, n + 1, **like), 360.0),
                          first["elevation"][:, None].expand(B, n)))
        if e:
            lo, hi = self.elevation_range.tolist()
            grids.append((first["azimuth"][:, None].expand(B, e),
                          (lo + (hi - lo) * (torch.arange(e, **like) + 0.5) / e).expand(B, e)))
        for az, el in grids:
            R = rotation_from_angles(az.reshape(-1), el.reshape(-1)).reshape(*az.shape, 3, 3)
            grid = {"azimuth": az, "elevation": el, "R": R.to(first["R"].dtype)}
            starts = {k: torch.cat([starts[k], grid[k]], 1) for k in starts}
        return starts

    def _hypothesis_starts(self, starts, out, errors, V, mask, K, distance, size, depth_samples,
                           S):
        """``starts`` (the chosen pose) and the next S - 1 hypotheses by the
        re-projection error of ``pose_select_shape``'s shape."""
        hyp = out.hypotheses
        B, m = hyp["azimuth"].shape
        name = reprojection_choice(self.cfg)
        order = self._reprojection_errors(errors, name, V, out.network_scale, hyp, mask, K,
                                          distance, size, depth_samples).argsort(1)
        if out.chosen in out.choices:  # a hypothesis: it is the first start already
            order = order[order != out.choices[out.chosen][:, None]].reshape(B, m - 1)
        take = order[:, :S - 1]
        ar = torch.arange(B, device=take.device)[:, None]
        return {k: torch.cat([starts[k], hyp[k][ar, take]], 1) for k in starts}

    @property
    def fit_residual(self):
        """The test-time fit's free residual, a
        :class:`~s3d_model.fitting.FreePart` of ``[model] fit_residual_*``
        for :func:`s3d_model.fitting.fit_to_mask`, or None (off)."""
        c = self.cfg
        return self._free_part(c.fit_residual_size, c.fit_residual_lr, c.fit_residual_prior)

    @property
    def fit_warp(self):
        """The test-time fit's warp, a :class:`~s3d_model.fitting.FreePart`
        of ``[model] fit_warp_*``, or None (off)."""
        c = self.cfg
        return self._free_part(c.fit_warp_size, c.fit_warp_lr, c.fit_warp_prior)

    def _free_part(self, size, lr, prior):
        """A FreePart of these settings, symmetric about the category's
        plane with ``[model] fit_free_mirror``; None where size is 0."""
        if not size:
            return None
        if self.cfg.fit_free_mirror and self.mirror_plane not in MIRROR_AXES:
            raise ValueError(f"[model] fit_free_mirror = true needs the category's mirror "
                             f"plane (x or z), got {self.mirror_plane!r}")
        return FreePart(size, lr, prior,
                        MIRROR_AXES[self.mirror_plane] if self.cfg.fit_free_mirror else None)

    def fitted_residual(self, base, c, r=None):
        """dV (B, N, N, N) of a fit's answer: the decoder's part ``base`` (or
        None), the basis coefficients c (B, K) and the free residual r (B, G,
        G, G) or None."""
        dv = self._plus_basis(base, c)
        return dv if r is None else dv + coarse_residual(r, dv.shape[-1])

    @property
    def fit_scale_axes(self) -> str:
        """The stretch of the test-time fit, ``"xyz"`` or ``"width"``: ``[model]
        fit_scale_axes`` with ``auto`` resolved by the category's width coupling
        and front/side IoU."""
        return scale_axes(self.cfg.fit_scale_axes, self.width_coupling, self.front_side_iou)

    @property
    def fit_scale_prior(self) -> float:
        """The weight of the stretch's prior (:func:`s3d_model.fitting.scale_prior`)."""
        c = self.cfg
        return scale_prior(c.fit_scale_axes, self.width_coupling, c.fit_scale_prior,
                           c.fit_scale_prior_width)

    def forward(self, rgb, mask=None, K=None, distance=None, size=None, depth_samples=None):
        """:meth:`infer` as a dict: ``voxels`` (B, N, N, N), ``residual`` and
        the chosen pose (``cos``, ``sin``, ``azimuth``, ``elevation`` degrees, ``R``)."""
        out = self.infer(rgb, mask, K, distance, size, depth_samples)
        return {**out.pose(), "voxels": out.voxels, "residual": out.residual}


def build_model(cfg: ModelConfig, meanshape, elevation_range, image_size, basis=None,
                mirror_plane=None, width_coupling=None, front_side_iou=None) -> S3DNet:
    """The network of ``cfg`` (a :class:`ModelConfig`, or a TrainConfig whose
    ``model`` is used) around ``meanshape`` (N, N, N) (and ``basis``,
    ``mirror_plane``, ``width_coupling``, ``front_side_iou``: :class:`S3DNet`)."""
    cfg = getattr(cfg, "model", cfg)
    return S3DNet(cfg, meanshape, elevation_range, image_size, basis, mirror_plane,
                  width_coupling, front_side_iou)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
