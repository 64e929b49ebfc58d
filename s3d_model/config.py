"""Training configurations: frozen dataclasses, presets and TOML files.

A configuration is a :class:`TrainConfig` with two tables, ``[model]``
(:class:`ModelConfig`) and ``[data]`` (:class:`DataConfig`), and the training
schedule at the top level, declared with the settings kit
(:mod:`s3d_data.settings`): every field carries its allowed range; loading
rejects unknown keys, wrong types and values out of range with a
:class:`ConfigError` that names the key; ``cfg.replace(...)`` checks the
same way; ``cfg.to_toml(header)`` writes a file that loads back.

Presets (``smoke``, ``cpu``, ``paper``) are defined here; ``s3d_model/configs``
holds the same presets as TOML files to copy and edit, shipped as package
data (:func:`config_path` finds them; a test checks that the files and the
presets agree).  A TOML file may start from a preset with a
top-level ``base = "cpu"`` and override only some keys.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from s3d_data.settings import (Settings, SettingsError, read_toml, setting, table,
                               without_provenance)

class ConfigError(SettingsError):
    """A configuration that cannot be used; the message names the key and why."""


POSE_SELECT = ("selector", "silhouette", "student")
"""The test-time pose choices (``[model] pose_select``, ``s3d-eval --pose-select``)."""
FIT_RANKS = ("objective", "misfit")
"""What ranks the test-time fit's starts (``[model] fit_rank``,
:func:`s3d_model.fitting.fit_from_starts`)."""


class _Config(Settings):
    error = ConfigError


@dataclass(frozen=True)
class ModelConfig(_Config):
    """The network (paper, "Network architecture"); layer sizes are the
    paper's and are multiplied by ``width`` (at least 1 unit each)."""

    width: float = setting(1.0, 0.03125, 8.0)
    """Multiplier of every channel count and hidden size below (not of the
    3 outputs of the pose head or the 1 output channel of the decoder)."""
    encoder_channels: tuple = setting((64, 128, 256), 1, 4096, length=(1, 6))
    """Channels of the 2D conv layers (5x5, stride 2, padding 2, LeakyReLU
    0.2); each halves the image side (64 -> 32 -> 16 -> 8)."""
    bottleneck: tuple = setting((512, 512, 256), 1, 65536, length=(1, 6))
    """Units of the fully connected bottleneck layers (LeakyReLU 0.2); the
    last is the shared code that the pose head and the decoder read."""
    pose_hidden: int = setting(256, 1, 65536)
    """Hidden units of the 2-layer viewpoint head.  Its output layer gives
    (cos az, sin az) (azimuth = atan2, so 359 deg and 1 deg are neighbours, no
    wrap in the loss) and an elevation logit mapped by a sigmoid onto the
    dataset's elevation range (manifest spec)."""
    pose_hypotheses: int = setting(1, 1, 32)
    """Azimuth/elevation hypotheses of the viewpoint head.  1 is the paper.
    With M > 1 the head predicts M poses whose azimuth biases start evenly
    spread around the circle, the silhouette loss takes the best of them per
    image, and a selector (M logits, trained with cross-entropy to pick the
    best) chooses the one used at test time.  This is the remedy for the pose
    collapse of a single regressor (note in s3d_model/trainer.py)."""
    pose_student: bool = setting(False)
    """A student head beside the M hypotheses (as DPC): one pose regressed
    from the code, trained to match the winning hypothesis of each training
    image (``student_weight``); ``pose_select = "student"`` uses it."""
    pose_select: str = setting("selector", choices=POSE_SELECT)
    """How the test-time pose is chosen among the M > 1 hypotheses (validation,
    prediction): ``selector``, the selector's logits (from the image alone);
    ``silhouette``, the hypothesis whose projection of a shape
    (``pose_select_shape``) best matches the input's mask
    (:func:`s3d_model.network.silhouette_errors`); ``student``, the student
    head's pose (``pose_student``).  ``silhouette`` uses only the input mask,
    which a silhouette-supervised method has at test time as in training (no
    pose or 3D label); without a mask (plain ``model(rgb)``) the selector is
    used."""
    pose_select_shape: str = setting("predicted", choices=("predicted", "meanshape"))
    """The shape ``pose_select = "silhouette"`` projects: the ``predicted`` V
    or the ``meanshape``."""
    decoder_fc: int = setting(512, 64, 65536)
    """Units of the decoder's fully connected layer; it is reshaped to
    (decoder_fc / 64, 4, 4, 4) after width scaling (so it must give >= 64)."""
    decoder_channels: tuple = setting((256, 128), 1, 4096, length=(1, 4))
    """Channels of the 3D up-convolutions (4^3 kernels, stride 2, padding 1,
    LeakyReLU 0.2), each doubling the grid side; a last up-convolution to 1
    channel follows, so len + 1 layers go from 4^3 to 4 * 2^(len+1) (32^3 for
    the default 2).  The last layer starts at zero: the first prediction is
    exactly the mean shape."""
    residual: str = setting("clamp", choices=("clamp", "logit", "add"))
    """How the residual dV meets the mean shape V^: ``clamp`` is
    V = clamp(V^ + dV, 0, 1) (gradients stop where the sum is outside [0, 1]);
    ``logit`` is V = sigmoid(logit(V^) + dV) with V^ clipped to [0.01, 0.99]
    (always differentiable, dV in logit units); ``add`` is the paper's
    equation 1 as written, V = V^ + dV, unbounded."""
    residual_bound: float = setting(0.0, 0.0, 100.0)
    """When > 0, dV = residual_bound * tanh(raw): the decoder can move the mean
    shape at most this far, so it cannot absorb the pose.  0 = unbounded."""
    residual_upsample: int = setting(1, choices=(1, 2, 4, 8), kind=int)
    """The decoder makes its residual on a grid this many times coarser per
    side (fewer up-convolutions), trilinearly upsampled to the mean shape's
    N: a smooth residual that cannot carve one-voxel details, and a much
    cheaper decoder.  1 = full resolution."""
    decoder_init: str = setting("zero", choices=("zero", "default"))
    """The decoder's last layer starts at ``zero`` (the first prediction is
    exactly the mean shape) or at PyTorch's ``default`` initialisation."""
    free_residual: bool = setting(True)
    """The per-voxel residual of the 3D decoder.  With ``basis_size`` > 0 it
    is added to the basis part, or (false) left out: the shape is then the
    mean shape plus the basis alone."""
    basis_size: int = setting(0, 0, 1024, kind=int)
    """K: the residual gets a part sum_k c_k B_k in the span of the first K
    principal components B_k of the train split's voxel grids about the mean
    shape (each scaled so that the train shapes' coefficients have unit
    variance; :func:`s3d_data.meanshape.shape_basis`, computed by the trainer
    and kept in the run record), c = a linear head of the code, starting at
    0.  A low-dimensional shape space learnt from the same data that gives the
    mean shape: a silhouette moves the whole shape along the category's
    modes (a wider mug is wider in depth too) instead of carving along its
    own rays.  0 = no basis."""
    fit_steps: int = setting(0, 0, 100_000, kind=int)
    """Test time, where the input's mask is given (``s3d-eval``,
    ``s3d-predict`` with a mask or an alpha channel): the network's basis
    coefficients c and its chosen pose are the start of this many Adam steps
    that fit V, projected through the pose, to the mask -- the training's
    silhouette L2 for one image (per unit of the mask's area with
    ``fit_per_area``) plus ``fit_prior`` * mean(c^2)
    (:func:`s3d_model.fitting.fit_to_mask`).  What the network learnt across
    instances is the start; the fit adds what this one silhouette says.
    Needs ``basis_size`` > 0.  0 = the network's answer as it is (and always
    in the validation during training, which follows what the network
    learns)."""
    fit_prior: float = setting(1e-3, 0.0, 1e6)
    """Weight of the unit-Gaussian prior mean(c^2) in the test-time fit
    (``fit_steps``): it keeps the modes one silhouette cannot see near
    the mean shape."""
    fit_per_area: bool = setting(False)
    """The test-time fit's silhouette L2 divided by the mask's area (its
    share of the image): the prior then weighs the same against a thin
    object's few pixels as against a bulky one's many, so one ``fit_prior``
    suits every category (:func:`s3d_model.fitting.misfit`).  False: the
    training's L2 as it is."""
    fit_lr: float = setting(0.05, 1e-6, 10.0)
    """Adam's step size for c in the test-time fit (``fit_steps``), in units
    of c (the train shapes' coefficients have unit variance)."""
    fit_starts: int = setting(1, 1, 32, kind=int)
    """The fit starts from this many poses per image -- the chosen one and
    the next hypotheses by the re-projection error of ``pose_select_shape``'s
    shape -- and keeps the one whose fit ends with the lowest objective, so
    a wrong choice (a front/back flip) can be taken back where the fitted
    shape explains the mask better from another hypothesis.  Costs this many
    fits.  1 = the chosen pose only."""
    fit_azimuth_starts: int = setting(0, 0, 24, kind=int)
    """Further starts of the test-time fit beside ``fit_starts``: this many
    azimuths spread evenly around the circle from the chosen pose's (its
    elevation), so an object whose pose the network cannot read (proportions
    the catalogue has none like) is fitted from every side; the lowest
    objective wins as among the other starts.  Costs this many more fits.
    0 = none."""
    fit_elevation_starts: int = setting(0, 0, 12, kind=int)
    """Further starts of the test-time fit after ``fit_azimuth_starts``:
    the chosen pose's azimuth at this many elevations spread evenly over
    the run's elevation range (the centres of as many equal parts), so an
    object the network reads as seen from too high or too low (a reclined
    chair read as an upright one from above) is also fitted from the
    elevations it was not read at.  Costs this many more fits.  0 = none."""
    fit_screen_steps: int = setting(0, 0, 1000, kind=int)
    """With ``fit_azimuth_starts`` or ``fit_elevation_starts``: every start
    is first fitted this many steps, and only the ``fit_starts`` ranked
    lowest then (``fit_rank``) are fitted in full (``fit_steps``), so those
    starts cost this many steps each instead of a whole fit.  0 = every
    start fitted in full."""
    fit_rank: str = setting("objective", choices=FIT_RANKS)
    """What ranks the fit's starts, in the screening (``fit_screen_steps``)
    and in the final choice among those fitted in full: ``objective``, the
    whole fit objective (the silhouette misfit plus the prior terms on the
    coefficients, the stretch and the free parts); ``misfit``, the
    silhouette misfit alone, so that a pose whose mask needs a shape
    farther from the network's (a deep seat seen at its true, lower
    elevation) is not ranked below one the mean-like shape fits at a wrong
    pose only because its shape pays more prior."""
    fit_size: int = setting(0, 0, 256, kind=int)
    """The test-time fit's silhouettes, pixels a side, at most (the mask
    box-filtered to the largest size at most this that divides it, so 64 is
    64 on 64- and 128-px images, 48 on 96-px ones, and the mask's own past
    it; the report's ``fit_px`` says which): a finer silhouette sees a thin
    handle or leg that the training's ``silhouette_size`` blurs into a
    pixel.  0 = the run's ``silhouette_size``."""
    fit_depth_samples: int = setting(0, 0, 256, kind=int)
    """Samples per ray of the test-time fit's silhouettes (with
    ``fit_size``, as many as its pixels keeps a sample per voxel a pixel
    crosses).  0 = the run's ``depth_samples``."""
    fit_refine_steps: int = setting(0, 0, 1000, kind=int)
    """With ``fit_size``: the screening and the ``fit_steps`` steps run at
    the run's ``silhouette_size`` (and ``depth_samples``), and each kept
    start then goes on this many steps at ``fit_size`` (and
    ``fit_depth_samples``), the winner chosen by its objective there: the
    fine silhouette's detail at a fraction of the cost of the whole fit at
    ``fit_size``.  0 = the whole fit at ``fit_size``."""
    fit_pose_lr: float = setting(0.0, 0.0, 45.0)
    """Adam's step size for the azimuth and elevation in the test-time fit,
    degrees: the chosen pose is refined with the shape (the elevation kept
    in the dataset's range).  0 = the pose held as chosen."""
    fit_scale_lr: float = setting(0.0, 0.0, 10.0)
    """Adam's step size for the log scales s of V along x, y and z in the
    test-time fit (``fit_steps``; :func:`s3d_model.fitting.stretch`, about
    the cube's centre): the basis spans only the catalogue's proportions,
    and a stretch lets the fit follow a taller, thinner or squatter object
    than any there further.  0 = V is not stretched."""
    fit_scale_prior: float = setting(0.0, 0.0, 1e6)
    """Weight of mean(log(s)^2) in the test-time fit with ``fit_scale_lr``
    and three free scales (``fit_scale_axes`` ``xyz``): it keeps the stretch
    near 1 where the silhouette does not ask for one, above all along the
    view, which one silhouette does not see."""
    fit_scale_prior_width: float = setting(0.0, 0.0, 1e6)
    """The same weight where x and z are tied (``fit_scale_axes`` ``width``,
    or ``auto`` resolved to it): the depth then follows the width the
    silhouette shows, so a weaker prior lets the stretch go as far as the
    mask asks (a glass-like mug's 0.4 of the mean mug's width).  Also where
    ``auto`` frees x and z in a category whose depth follows its width (a
    chair; :func:`s3d_model.fitting.scale_prior`): ``fit_scale_prior`` would
    hold a bench at a catalogue chair's proportions."""
    fit_residual_size: int = setting(0, 0, 32, kind=int)
    """A free residual in the test-time fit beside the basis: a grid of this
    many cells a side, upsampled trilinearly to N^3 and added to dV, fitted
    with the coefficients (:func:`s3d_model.fitting.fit_to_mask`), so the
    fit can make a shape the catalogue's modes do not span (a lounge's
    reclined back).  Coarse, so it bends parts rather than carving along
    single rays.  0 = off."""
    fit_residual_lr: float = setting(0.02, 1e-6, 10.0)
    """Adam's step size for the fit's free residual (``fit_residual_size``),
    in units of occupancy."""
    fit_residual_prior: float = setting(1.0, 0.0, 1e6)
    """Weight of mean(r^2) on the fit's free residual r
    (``fit_residual_size``): it keeps the residual to what the mask asks
    for, where the basis cannot follow it."""
    fit_warp_size: int = setting(0, 0, 16, kind=int)
    """A coarse warp in the test-time fit: a lattice of this many points a
    side, corner to corner of the cube, each with a displacement along x,
    y and z, read trilinearly and applied to the (stretched) V
    (:func:`s3d_model.fitting.warp`), fitted with the coefficients.  Unlike
    the free residual it moves the shape's parts instead of adding
    occupancy (a back leaning further, a seat set lower), so thin parts stay
    thin.  1 = one displacement for the whole shape (a translation);
    0 = off."""
    fit_warp_lr: float = setting(0.005, 1e-6, 10.0)
    """Adam's step size for the fit's warp (``fit_warp_size``), in object
    units (the cube's side is 1)."""
    fit_warp_prior: float = setting(1.0, 0.0, 1e6)
    """Weight of mean(w^2) on the fit's warp displacements w
    (``fit_warp_size``), object units squared."""
    fit_free_mirror: bool = setting(False)
    """The fit's free parts (``fit_residual_size``, ``fit_warp_size``) made
    symmetric about the category's mirror plane (the run record's, as for
    ``mirror``), so that they can make a part the modes lack (a reclined
    back) but not lean the shape to one side, which is how a wrong azimuth
    fits the mask.  A run whose category has no plane refuses it."""
    fit_scale_axes: str = setting("xyz", choices=("xyz", "width", "auto"))
    """The stretch of ``fit_scale_lr``: ``xyz``, a scale per axis; ``width``,
    one scale for x and z and one for y (height), so that the depth one
    silhouette cannot see stretches as its width does; ``auto``, ``width``
    where the run's category has its depth follow its width (the run
    record's ``width_coupling``, measured on the train split's voxels, at
    least :data:`s3d_model.fitting.WIDTH_COUPLING_MIN`) and looks alike from
    the front and the side (its ``front_side_iou``, at least
    :data:`s3d_model.fitting.FRONT_SIDE_MIN`; a run recorded before it was
    measured reads the coupling alone), else ``xyz``."""
    stretch_head: str = setting("none", choices=("none", "width", "xyz", "auto"))
    """A head of the code that predicts, per image, a stretch s of V about
    the cube's centre along its axes (:func:`s3d_model.fitting.stretch`,
    log s bounded to +-log 3 by a tanh): ``width``, one scale for x and z
    and one for y; ``xyz``, one per axis; ``auto``, ``width`` where the
    run's category's width coupling reaches
    :data:`s3d_model.fitting.WIDTH_COUPLING_MIN`, else ``xyz``.  It learns with the pose, in
    stage 1 too, where the hypotheses are then scored with the mean shape
    stretched as the image asks, so that a template of the catalogue's
    proportions can fit an object of others; the test-time fit's stretch
    starts from it (its prior then about the network's stretch).  Starts at
    s = 1.  ``none``: V is the network's unstretched."""
    template: str = setting("mean", choices=("mean", "aligned"))
    """The shape the network starts from and the basis is about: ``mean``,
    the dataset's mean shape and the modes of the train split's voxels;
    ``aligned``, both of those voxels each stretched to the median size of
    their occupied box along x, y, z (:func:`s3d_data.meanshape.align_extents`),
    a template of the parts at one proportion, which ``stretch_head`` (then
    required) fits to each image's.  Kept in the run record."""
    mirror: bool = setting(False)
    """V is made symmetric about the category's mirror plane, V = (V + M V)/2
    (the plane x = 0 or z = 0 measured on the train split's voxels and
    recorded in the dataset's manifest, ``symmetry``): the mirrored view is a
    free second view.  A dataset whose category has no plane refuses it."""
    shape_prior: str = setting("meanshape", choices=("meanshape", "none"))
    """``meanshape``: V is the mean shape plus the residual (``residual``
    says how).  ``none``: the paper's ablation without the mean shape, the
    decoder predicts the whole shape, V = sigmoid(dV) (0.5 everywhere at the
    start); ``residual`` is then unused and nothing may project the mean
    shape (``pose_select_shape``, ``[data] hypothesis_shape``)."""


@dataclass(frozen=True)
class DataConfig(_Config):
    """What the trainer reads and at what resolution it compares silhouettes."""

    views_per_instance: int = setting(1, 1, 24)
    """Training views per model, drawn once per model from (seed, model id)
    and fixed for the whole run (1: the paper's one fixed view per instance)."""
    val_views_per_instance: int = setting(4, 1, 24)
    """Views per val model used for validation, fixed the same way."""
    val_models: int = setting(0, 0, 1_000_000)
    """Validate on at most this many val models (the first by id); 0 = all."""
    batch_size: int = setting(32, 1, 65536)
    """Images per training step."""
    silhouette_size: int = setting(64, 8, 1024)
    """Side of the silhouettes the loss compares: the projection renders at
    this size with K scaled to it, the masks are box-filtered down to it.
    Must divide the dataset's image size."""
    depth_samples: int = setting(64, 4, 1024)
    """Samples per ray of the differentiable projection (2 N keeps the
    spacing under a voxel on the longest chord)."""
    hypothesis_size: int = setting(16, 4, 1024)
    """Side of the silhouettes that score the pose hypotheses to pick the
    best per image (pose_hypotheses > 1; no gradients, so coarser and cheaper
    than silhouette_size, which it must divide)."""
    hypothesis_depth_samples: int = setting(16, 4, 1024)
    """Samples per ray when scoring the pose hypotheses."""
    pose: str = setting("predicted", choices=("predicted", "true"))
    """The camera the silhouette loss projects V through: the ``predicted``
    pose (the method), or the ``true`` one of each view (a diagnostic that
    splits shape from pose: what the shape learns when the pose is right;
    needs a dataset with cameras, and trains no pose)."""
    crop_fill: float = setting(0.0, 0.0, 1.0)
    """0: the views as rendered (the object at the spec's fixed distance, a
    mug filling about half the side).  In [0.05, 1]: every train and val view
    cropped by its mask as ``s3d-predict`` crops a photo, the mask's bounding
    box filling this share of the side, with K mapped through the crop so the
    silhouettes still project exactly (:func:`s3d_model.data.crop_views`).
    The network then never sees the object's apparent size or place, as with
    photos, and the loss sees the object at more pixels; ``s3d-eval`` and
    ``s3d-predict`` crop at the same fill."""
    aspect_jitter: float = setting(0.0, 0.0, 1.0)
    """Largest |log aspect| of the stretch each training image and its mask
    get at every step (:func:`s3d_model.data.stretch_images`, about the
    principal point, ``aspect_keep`` saying what is kept, K stretched with
    them so the silhouette loss stays exact): the network sees objects taller, wider and squatter
    than the catalogue makes yet is asked for their true shape and pose, so
    its pose does not hang on the catalogue's proportions.  0 = images as
    rendered; 0.69 = aspects from 1/2 to 2."""
    aspect_keep: str = setting("area", choices=("area", "longest"))
    """What ``aspect_jitter``'s stretch keeps: the image's ``area`` (one axis
    grows as the other shrinks), or its ``longest`` axis (the other only
    shrinks, as a taller or squatter mesh normalised to a longest side of 1
    looks)."""
    hypothesis_shape: str = setting("predicted", choices=("predicted", "meanshape"))
    """The shape projected to score the hypotheses in training: the
    ``predicted`` V, or the ``meanshape`` (as in stage 1, where V is the mean
    shape; in stage 2 this keeps the pose targets from following a shape
    that has adapted to a wrong pose)."""


@dataclass(frozen=True)
class TrainConfig(_Config):
    """A training run: the network, the data and the schedule."""

    name: str = setting("custom")
    """Name of the configuration (the preset's name, or the file's)."""
    seed: int = setting(0, 0, 2**63 - 1)
    """Seed of the initial weights, the fixed views and the batch order."""
    supervision: str = setting("silhouette", choices=("silhouette", "voxels"))
    """``silhouette``: the method (masks only, no 3D or pose labels).
    ``voxels``: the paper's "3D supervision" baseline: binary cross-entropy of
    V against the ground-truth voxels and a loss on the ground-truth pose
    (needs a dataset with voxels and cameras)."""
    steps: int = setting(2000, 1, 100_000_000)
    """Total optimiser steps (both stages)."""
    pose_steps: int = setting(500, 0, 100_000_000)
    """Stage 1: the first ``pose_steps`` steps train only the encoder and the
    viewpoint head, the decoder is frozen (so the shape is the mean shape);
    stage 2 trains everything.  0 skips stage 1."""
    lr_encoder: float = setting(1e-3, 0.0, 10.0)
    """Adam learning rate of the encoder and bottleneck."""
    lr_pose: float = setting(1e-3, 0.0, 10.0)
    """Adam learning rate of the viewpoint head."""
    lr_decoder: float = setting(1e-3, 0.0, 10.0)
    """Adam learning rate of the shape decoder (stage 2)."""
    stage2_encoder_lr_scale: float = setting(1.0, 0.0, 10.0)
    """In stage 2 the encoder and viewpoint head learn at their rate times
    this (< 1 keeps the pose learned in stage 1 from drifting)."""
    lr_schedule: str = setting("constant", choices=("constant", "cosine"))
    """``constant``, or ``cosine`` decay to 0 over all steps (after warm-up)."""
    warmup_steps: int = setting(0, 0, 100_000_000)
    """Linear learning-rate warm-up from 0 at the start of the run."""
    weight_decay: float = setting(0.0, 0.0, 1.0)
    """Adam L2 weight decay, all parameters."""
    grad_clip: float = setting(0.0, 0.0, 1e6)
    """Clip the global gradient norm to this; 0 = no clipping."""
    residual_l2: float = setting(0.0, 0.0, 1e6)
    """Weight of the penalty mean(dV^2) on the decoder's residual (stage 2)."""
    basis_prior: float = setting(0.0, 0.0, 1e6)
    """Weight of the Gaussian prior mean(c^2) on the basis coefficients
    (``[model] basis_size``; unit variance over the train shapes), stage 2:
    what a silhouette leaves free falls back towards the category's typical
    shapes."""
    silhouette_loss: str = setting("l2", choices=("l2", "iou", "l2+iou"))
    """The silhouette term: ``l2``, the paper's mean squared difference;
    ``iou``, 1 - soft IoU per image (scale-free: a small object counts as
    much as a large one); ``l2+iou``, l2 + 0.1 iou."""
    voxel_loss: str = setting("bce", choices=("bce", "iou", "bce+iou"))
    """The shape term of ``supervision = "voxels"``: ``bce``, the paper's
    binary cross-entropy per voxel; ``iou``, 1 - soft IoU of V and the true
    voxels per shape (the metric's own form: thin parts count as much as
    the bulk); ``bce+iou``, their sum."""
    ray: str = setting("max", choices=("max", "drc"))
    """How a ray's samples make its silhouette value: ``max`` (the paper:
    only the largest sample gets a gradient) or ``drc``, the probability that
    the ray stops, 1 - prod(1 - v) (DRC: every sample gets one)."""
    smooth_weight: float = setting(0.0, 0.0, 1e6)
    """Weight of a smoothness term on dV (mean squared difference of
    neighbouring cells), stage 2."""
    stretch_prior: float = setting(0.0, 0.0, 1e6)
    """Weight of mean(log(s)^2) of the network's stretch (``[model]
    stretch_head``) in the loss, both stages: it keeps the stretch near 1
    where the silhouette does not ask for one."""
    cross_weight: float = setting(0.0, 0.0, 1e6)
    """Weight of cross-instance consistency (as UNICORN), stage 2: each
    image's V is also projected through the pose of the batch's image whose
    predicted shape is nearest, against that image's mask."""
    dt_weight: float = setting(0.0, 0.0, 1e6)
    """Weight of a distance-transform term, mean(S * D), D the distance of
    each pixel to the mask in image sides: silhouette mass far from the mask
    costs in proportion, which pulls a wrong pose from afar."""
    balance_weight: float = setting(0.0, 0.0, 1e6)
    """Balanced use of the hypotheses (as UNICORN's): when the best
    hypothesis per image is picked, each one's error is raised by this times
    the batch's mean error times (its recent share of wins * M - 1), so an
    over-used hypothesis must fit clearly better to win again."""
    student_weight: float = setting(1.0, 0.0, 1e6)
    """Weight of the student head's regression (``[model] pose_student``)."""
    selector_weight: float = setting(0.1, 0.0, 100.0)
    """Weight of the selector's cross-entropy (pose_hypotheses > 1)."""
    log_every: int = setting(10, 1, 100_000_000)
    """Write a line to metrics.jsonl every this many steps."""
    val_every: int = setting(200, 1, 100_000_000)
    """Validate every this many steps (and at the last step)."""
    checkpoint_every: int = setting(200, 1, 100_000_000)
    """Write RUN_DIR/checkpoint.pt every this many steps (and at the end)."""
    collapse_min_steps: int = setting(100, 0, 100_000_000)
    """No collapse check before this step, and the narrow-spread check only
    after max(pose_steps, this) steps: an untrained or barely trained head
    predicts a narrow spread and the first validations are noise, so a run
    whose pose stage is too short to judge (the smoke preset's 3 steps) is
    not judged, and the log says so instead of warning."""
    collapse_min_spread_deg: float = setting(30.0, 0.0, 180.0)
    """Collapse warning when the circular spread (degrees) of the azimuths
    predicted on the val views falls below this, although the true ones cover
    the circle."""
    collapse_pose_rise_deg: float = setting(15.0, 0.0, 180.0)
    """Collapse warning when the val median pose error rises this far above
    its best while the training loss keeps falling."""
    stop_on_collapse: bool = setting(False)
    """Stop training at the first collapse warning (otherwise warn and go on)."""
    amp: bool = setting(False)
    """bfloat16 autocast on CUDA (ignored on CPU)."""
    model: ModelConfig = table(ModelConfig)
    data: DataConfig = table(DataConfig)

    def check(self) -> None:
        if self.pose_steps > self.steps:
            raise ConfigError(f"pose_steps = {self.pose_steps} is more than steps = {self.steps}")
        d = self.data
        if d.hypothesis_size > d.silhouette_size or d.silhouette_size % d.hypothesis_size:
            raise ConfigError(f"[data] hypothesis_size = {d.hypothesis_size} must divide "
                              f"silhouette_size = {d.silhouette_size}")
        if 0.0 < d.crop_fill < 0.05:
            raise ConfigError(f"[data] crop_fill = {d.crop_fill:g}: 0 (views as rendered) or "
                              "between 0.05 and 1")
        m = self.model
        if m.shape_prior == "none":
            for key, value in (("[model] pose_select_shape", m.pose_select_shape),
                               ("[data] hypothesis_shape", d.hypothesis_shape)):
                if value == "meanshape":
                    raise ConfigError(f'{key} = "meanshape" needs [model] shape_prior = '
                                      f'"meanshape", not "none"')
        if m.pose_select == "student" and not m.pose_student:
            raise ConfigError('[model] pose_select = "student" needs [model] pose_student = true '
                              '(the network has no student head)')
        if m.basis_size == 0 and not m.free_residual:
            raise ConfigError("[model] free_residual = false needs basis_size > 0 (else the "
                              "network has no shape output)")
        if m.shape_prior == "none" and m.basis_size:
            raise ConfigError('[model] basis_size needs shape_prior = "meanshape" (the basis '
                              "is about the mean shape)")
        if m.template == "aligned" and m.stretch_head == "none":
            raise ConfigError('[model] template = "aligned" needs stretch_head = "width", "xyz" '
                              'or "auto" (the template has one proportion; the stretch gives '
                              "each image its own)")
        if self.stretch_prior and m.stretch_head == "none":
            raise ConfigError('stretch_prior needs [model] stretch_head = "width" or "xyz"')
        if self.basis_prior and not m.basis_size:
            raise ConfigError("basis_prior needs [model] basis_size > 0")
        if m.fit_steps and not m.basis_size:
            raise ConfigError(f"[model] fit_steps = {m.fit_steps} needs basis_size > 0 (the "
                              "test-time fit moves the basis coefficients); without a basis "
                              "set fit_steps = 0")
        if m.fit_refine_steps and not (m.fit_size or m.fit_depth_samples):
            raise ConfigError(f"[model] fit_refine_steps = {m.fit_refine_steps} needs fit_size "
                              "or fit_depth_samples (the finer projection it refines at)")
        if 4 * 2 ** (len(m.decoder_channels) + 1) < 4 * m.residual_upsample:
            raise ConfigError(f"[model] residual_upsample = {m.residual_upsample} is coarser "
                              "than the decoder's first grid (4^3)")
        if scaled(m.decoder_fc, m.width) < 64:
            raise ConfigError(f"[model] decoder_fc = {m.decoder_fc} at width = {m.width:g} "
                              f"gives {scaled(m.decoder_fc, m.width)} units; it must give at "
                              "least 64 (reshaped to (C, 4, 4, 4))")


def scaled(units: int, width: float) -> int:
    """``units * width``, rounded, at least 1: a layer's size at ``width``."""
    return max(1, int(round(units * width)))


# --------------------------------------------------------------------------- presets

PRESETS: dict[str, dict] = {
    # A few steps in seconds: the test suite's end-to-end run, with the cpu
    # recipe's shape parameterisation (a small basis) so the tests exercise it.
    "smoke": {
        "name": "smoke", "steps": 6, "pose_steps": 3, "log_every": 1, "val_every": 3,
        "checkpoint_every": 3, "lr_decoder": 1e-3, "residual_l2": 0.0, "basis_prior": 1e-3,
        "model": {"width": 0.0625, "decoder_fc": 1024, "pose_hypotheses": 4,
                  "residual_bound": 0.0, "basis_size": 4, "free_residual": False,
                  "fit_steps": 3, "fit_starts": 2, "fit_azimuth_starts": 3,
                  "fit_screen_steps": 1, "fit_pose_lr": 0.5, "fit_per_area": True, "fit_scale_lr": 0.02, "fit_scale_prior": 0.1,
                  "fit_scale_prior_width": 0.1, "fit_scale_axes": "auto"},
        "data": {"batch_size": 4, "silhouette_size": 16, "depth_samples": 16,
                 "hypothesis_size": 8, "hypothesis_depth_samples": 8,
                 "val_views_per_instance": 1, "val_models": 4, "aspect_jitter": 0.69},
    },
    # The default recipe, on 2 CPU cores (one thread per run, two runs at once:
    # 37 to 57 min for 600 procedural models, as busy as the machine was).  The
    # shape is the mean shape plus 32 modes of the train split's voxels (a PCA
    # basis) with a unit-Gaussian prior on their coefficients, in place of the
    # paper's per-voxel residual: evidence and the runs behind every value in
    # docs/TRAINING.md.
    "cpu": {
        "name": "cpu", "steps": 2500, "pose_steps": 1000, "log_every": 10, "val_every": 250,
        "checkpoint_every": 250, "lr_encoder": 1e-3, "lr_pose": 1e-3, "lr_decoder": 1e-3,
        "stage2_encoder_lr_scale": 0.1, "residual_l2": 0.0, "basis_prior": 1e-3,
        # a per-image stretch of the template learnt with the pose, the fit's
        # start ("A per-image stretch learnt with the pose")
        "stretch_prior": 0.01,
        "model": {"width": 0.25, "pose_hypotheses": 8, "residual_bound": 0.0,
                  "stretch_head": "auto",
                  "basis_size": 32, "free_residual": False, "pose_select": "silhouette",
                  # fit shape and pose to the input's mask at test time, from the
                  # 3 best hypotheses, the L2 per unit of mask area (docs/TRAINING.md,
                  # "The test-time fit", "The fit per unit of mask area")
                  "fit_steps": 100, "fit_prior": 0.05, "fit_per_area": True, "fit_lr": 0.05,
                  "fit_starts": 3, "fit_pose_lr": 0.5,
                  # and from 7 more azimuths around the circle, each screened by a
                  # 20-step fit, so a pose the network cannot read is found
                  # (docs/TRAINING.md, "Pose no image can tell, and fits from
                  # around the circle")
                  "fit_azimuth_starts": 7, "fit_screen_steps": 20,
                  # and stretched, so it can follow proportions the basis does not
                  # span ("The fit's stretch"): x and z tied where the category's
                  # depth follows its width, with a weaker prior ("The fit's axes
                  # per category")
                  "fit_scale_lr": 0.02, "fit_scale_prior": 1.0,
                  "fit_scale_prior_width": 0.1, "fit_scale_axes": "auto",
                  # then 30 steps more at the masks' 64 px, where a thin handle or
                  # leg is more than a blur ("The fit at 32 px, then refined at 64")
                  "fit_size": 64, "fit_refine_steps": 30},
        "data": {"batch_size": 32, "silhouette_size": 32, "depth_samples": 32,
                 "hypothesis_size": 32, "hypothesis_depth_samples": 16,
                 "val_views_per_instance": 2, "val_models": 64,
                 # the mean shape judges the hypotheses: a V bent to a wrong
                 # pose cannot win it (pose better on all three categories)
                 "hypothesis_shape": "meanshape",
                 # every training view stretched to aspects 1/2 to 2, K with it, so
                 # the pose does not hang on the catalogue's proportions ("Aspect
                 # jitter": mug and chair better, airplane a little worse, no
                 # stage-2 drift on any)
                 "aspect_jitter": 0.69},
    },
    # The paper's recipe as the authors' released inference code
    # (mees/self-supervised-3D, ss3d/imageTo3D.py) builds it: FC 1024/1024/512
    # after the LeakyReLU encoder (the paper's text says 512/512/256), a decoder
    # FC of 4x4x4x512 units (the text: 512), one pose regressor, the residual
    # added to the mean shape (eq. 1), the silhouette L2 alone, 300K pose-first
    # steps: a GPU run, kept so that the reproduction is honest (docs/TRAINING.md
    # lists where `cpu` departs from it).
    "paper": {
        "name": "paper", "steps": 400_000, "pose_steps": 300_000, "log_every": 50,
        "val_every": 2000, "checkpoint_every": 2000, "lr_encoder": 1e-4, "lr_pose": 1e-4,
        "lr_decoder": 1e-4, "stage2_encoder_lr_scale": 1.0, "residual_l2": 0.0,
        "model": {"width": 1.0, "bottleneck": (1024, 1024, 512), "decoder_fc": 32768,
                  "pose_hypotheses": 1, "residual": "add", "residual_bound": 0.0},
        "data": {"batch_size": 64, "silhouette_size": 64, "depth_samples": 64,
                 "hypothesis_size": 32, "hypothesis_depth_samples": 32},
    },
}


def preset(name: str) -> TrainConfig:
    """The preset ``smoke``, ``cpu`` or ``paper``."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; choose {', '.join(PRESETS)} or a .toml file")
    return TrainConfig.from_dict(PRESETS[name], origin=f"preset {name}")


def config_from_dict(data: dict, origin: str = "<config>") -> TrainConfig:
    """A :class:`TrainConfig` from nested plain data, every value checked.

    A top-level ``base`` names a preset to start from; the other keys
    override it (tables merge key by key).  A ``[run]`` table (the
    provenance the trainer writes into RUN_DIR/config.toml) is skipped.
    origin: named in error messages.
    """
    if not isinstance(data, dict):
        raise ConfigError(f"{origin}: expected a table, got {data!r}")
    data = without_provenance(data)
    base = data.pop("base", None)
    if base is None:
        return TrainConfig.from_dict(data, origin)
    try:
        if base not in PRESETS:
            raise ConfigError(f"base = {base!r}: allowed values are "
                              f"{', '.join(map(repr, PRESETS))}")
        return preset(base).replace(**data)
    except ConfigError as e:
        raise ConfigError(f"{origin}: {e}") from None


def config_path(name: str) -> Path:
    """Path of the example TOML file of preset ``name``, shipped with the
    package (``s3d_model/configs/<name>.toml``, package data): a file to copy
    and edit."""
    res = resources.files("s3d_model").joinpath("configs", f"{name}.toml")
    if name not in PRESETS or not res.is_file():
        raise ConfigError(f"no example config {name!r}; the package ships "
                          f"{', '.join(PRESETS)}")
    return Path(str(res))


def load_config(source: str | Path | TrainConfig) -> TrainConfig:
    """A preset name (``smoke``, ``cpu``, ``paper``), a TOML file path, or a
    :class:`TrainConfig` (returned as is).  A file's ``name`` defaults to its
    stem.

    Raises :class:`ConfigError` naming the file and key for a missing file,
    bad TOML, unknown keys, wrong types or values out of range.
    """
    if isinstance(source, TrainConfig):
        return source
    text_source = str(source)
    if text_source in PRESETS:
        return preset(text_source)
    path = Path(text_source)
    if path.suffix != ".toml" and not path.exists():
        raise ConfigError(f"unknown config {text_source!r}: choose {', '.join(PRESETS)} "
                          "or a .toml file")
    data = read_toml(path, ConfigError, "config")
    data.setdefault("name", path.stem)
    return config_from_dict(data, origin=str(path))
