"""The paper's protocol end to end, resumable: per category a dataset, its
mean shape, the training runs, then one evaluation of all of them and the
results tables (``s3d-reproduce``, ``make reproduce``, ``make demo``).

Layout of OUT::

    data/<category>/             s3d-data render of SPECS/<category>.toml (limit applied)
    meanshape/<category>.png     the dataset's mean shape (surface .obj and 4 rendered views)
    runs/<category>-<method>/    s3d-train runs, one per method (METHODS)
    eval/                        s3d-eval of every finished run (report.md, report.json,
                                 eval/<category>-<method>/*.png pictures)
    results.md                   Tables 1 and 2: methods as rows, categories as columns,
                                 the paper's numbers beside ours
    times.json                   wall seconds of each stage, summed over sittings

Each stage is skipped when it is complete and resumed where it stopped when
it is not (a dataset's finished shards, a run's last checkpoint), so the
same command can be run over several sittings, and several commands (for
example one per category) can fill one OUT side by side.  The evaluation is
redone at the end of every command, over every finished run in OUT.
"""

from __future__ import annotations

import fcntl
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import s3d_data
from s3d_data.files import atomic_write_bytes, atomic_write_text, machine_line

from .config import ConfigError, TrainConfig, load_config
from .evaluate import evaluate
from .run import CHECKPOINT, SUMMARY
from .trainer import train


class ReproduceError(ValueError):
    """Unusable input of the protocol (unknown category or method, missing spec)."""


@dataclass(frozen=True)
class Method:
    """One row of the results: a training configuration derived from the base one."""

    label: str
    """Row label in the tables."""
    overrides: dict
    """Keys changed from the base config (tables merge key by key)."""
    group: str
    """``main`` (the default protocol), ``ablation`` (``--ablations``: the
    paper's) or ``diagnostic`` (``--diagnostics``: rows that split pose from
    shape)."""


GROUPS = ("main", "ablation", "diagnostic")

# The true camera from the first step: no pose to learn, so there is no
# pose-first stage and the encoder keeps its rate.
_TRUE_POSE = {"pose_steps": 0, "stage2_encoder_lr_scale": 1.0, "data": {"pose": "true"}}

METHODS: dict[str, Method] = {
    "selfsup": Method("Ours: silhouettes only", {}, "main"),
    # The 3D-supervised reference: the same network, parameterised as the
    # self-supervised one (same residual, basis and decoder), trained on the
    # true voxels (BCE) and the true pose from the first step, so that the two
    # rows differ in the loss alone; the test-time pose choice is ours too (the
    # re-projection beats its selector: docs/TRAINING.md, "3D-supervised pose").
    "voxels": Method("3D supervision (voxels + pose)", {
        "supervision": "voxels", "pose_steps": 0, "stage2_encoder_lr_scale": 1.0}, "main"),
    # The paper's ablations: one factor each.  Without the mean shape the decoder
    # predicts the whole grid (sigmoid) from a free residual; a bound or penalty
    # on its output would then mean something else, so both are off, and the
    # hypotheses are judged by the predicted V, there being no mean shape; with
    # no basis there is nothing for the test-time fit to move.
    "no-meanshape": Method("Ours w/o mean shape", {
        "residual_l2": 0.0, "basis_prior": 0.0,
        "model": {"shape_prior": "none", "residual_bound": 0.0, "basis_size": 0,
                  "free_residual": True, "fit_steps": 0},
        "data": {"hypothesis_shape": "predicted"}}, "ablation"),
    "no-pose-first": Method("Ours w/o pose-first stage", {"pose_steps": 0}, "ablation"),
    "views24": Method("Ours, 24 views per instance", {"data": {"views_per_instance": 24}},
                      "ablation"),
    # Shape alone: silhouettes seen through the true camera.
    "truepose": Method("Silhouettes through the true pose", _TRUE_POSE, "diagnostic"),
    "truepose-views24": Method("Silhouettes through the true pose, 24 views per instance", {
        **_TRUE_POSE, "data": {"pose": "true", "views_per_instance": 24}}, "diagnostic"),
}


def methods_of(group: str) -> list[str]:
    """The :data:`METHODS` keys of one of :data:`GROUPS`."""
    return [m for m, v in METHODS.items() if v.group == group]


# The paper's ShapeNet results (Mees et al., IROS 2019) as the targets of this
# project quote them: viewpoint median error (degrees) and Acc pi/6 of the
# silhouette-supervised method.  Its Table 1 IoU values are not quoted here
# (see docs/RESULTS.md).
PAPER_POSE = {"airplane": (7.0, 0.83), "chair": (10.7, 0.78), "mug": (14.6, 0.70)}


def method_config(base: TrainConfig, method: str) -> TrainConfig:
    """``base`` with the overrides of ``method`` (a :data:`METHODS` key)."""
    if method not in METHODS:
        raise ReproduceError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
    name = base.name if method == "selfsup" else f"{base.name}-{method}"
    try:
        return base.replace(name=name, **METHODS[method].overrides)
    except ConfigError as e:
        raise ConfigError(f"method {method} of config {base.name}: {e}") from None


def protocol_configs(base: TrainConfig, methods, steps=None) -> dict:
    """{method: config} of the runs; with ``steps``, every run is that long
    and its stages keep the base config's proportions (the cpu preset's 1000
    pose-first steps of 2500 become 600 of 1500), where ``s3d-train --steps``
    would only shrink the pose stage when it no longer fits."""
    if steps is not None:
        base = base.replace(steps=int(steps),
                            pose_steps=int(round(base.pose_steps * steps / base.steps)))
    return {m: method_config(base, m) for m in methods}


class _Times:
    """OUT/times.json: wall seconds per stage, added to over sittings."""

    def __init__(self, path: Path):
        self.path = path

    def add(self, key: str, seconds: float):
        # Several commands may fill one OUT side by side: one writer at a time.
        with open(self.path.with_name(".times.lock"), "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            d = json.loads(self.path.read_text()) if self.path.exists() else {}
            d[key] = round(d.get(key, 0.0) + seconds, 1)
            atomic_write_text(self.path, json.dumps(d, indent=1) + "\n")

    def get(self) -> dict:
        return json.loads(self.path.read_text()) if self.path.exists() else {}


def _status(run_dir: Path):
    """(status, step) of a run from its summary.json, or (None, None)."""
    try:
        s = json.loads((run_dir / SUMMARY).read_text())
    except (OSError, ValueError):
        return None, None
    return s.get("status"), s.get("step")


def _spec_paths(categories, specs) -> dict:
    """{category: its render spec SPECS/<category>.toml}; ReproduceError for a missing one."""
    out = {}
    for c in categories:
        p = Path(specs) / f"{c}.toml"
        if not p.is_file():
            have = sorted(q.stem for q in Path(specs).glob("*.toml")) if Path(specs).is_dir() else []
            raise ReproduceError(f"{p}: no render spec for category {c!r}"
                                 + (f"; {specs} has {', '.join(have)}" if have else
                                    "; run from the repository root or give --specs DIR"))
        out[c] = p
    return out


def _dataset(out: Path, category: str, spec_path: Path, limit, times: _Times, log, **render):
    """OUT/data/<category> rendered (or resumed, or found complete), and its
    mean shape's picture beside it in OUT/meanshape/."""
    spec = s3d_data.resolve_spec(s3d_data.load_spec(spec_path), limit=limit)
    data_dir = out / "data" / category
    log(f"s3d-reproduce: [{category}] dataset: {spec.source.count} models -> {data_dir}")
    t = time.time()
    try:
        summary = s3d_data.render_dataset(spec, out / "data", announce=log, **render)
    except s3d_data.DatasetError as e:
        if "another spec" not in str(e):
            raise
        raise ReproduceError(
            f"{data_dir} was made from another spec or --limit than {spec_path} with "
            f"--limit {limit or 'none'}; run with the settings it was made with, choose "
            "another --out, or remove that folder to render it anew") from None
    times.add(f"{category}/render", time.time() - t)
    if summary.rejected:
        log(f"s3d-reproduce: [{category}] {len(summary.rejected)} model(s) rejected (listed in "
            f"{data_dir / 'manifest.json'}); going on with the rest")
    # The picture goes beside, not into, the dataset: rewriting its manifest
    # would make every run trained on it refuse to resume.
    picture = out / "meanshape" / f"{category}.png"
    if not picture.is_file():
        t = time.time()
        pictured = s3d_data.meanshape_surface(np.load(data_dir / "meanshape.npy"),
                                              backend=render["backend"])
        if pictured is not None:
            atomic_write_bytes(picture.with_suffix(".obj"), pictured[1])
            atomic_write_bytes(picture, pictured[2])
        times.add(f"{category}/meanshape", time.time() - t)
    return data_dir


def _train(out: Path, category: str, method: str, cfg: TrainConfig, data_dir: Path,
           times: _Times, log, **kw):
    """OUT/runs/<category>-<method> trained to the end (resumed where it stopped)."""
    run_dir = out / "runs" / f"{category}-{method}"
    if _status(run_dir) == ("finished", cfg.steps):
        log(f"s3d-reproduce: [{category}] {method}: finished ({run_dir})")
        return
    resume = (run_dir / CHECKPOINT).is_file()
    log(f"s3d-reproduce: [{category}] {method}: {'resuming' if resume else 'training'} "
        f"{cfg.name} for {cfg.steps} steps -> {run_dir}")
    t = time.time()
    # On resume the checkpoint's config rules; steps may extend it.
    result = train(data_dir, run_dir, cfg, steps=cfg.steps if resume else None, resume=resume,
                   log=log, **kw)
    times.add(f"{category}/{method}/train", time.time() - t)
    if result["status"] != "finished":
        raise ReproduceError(f"{run_dir}: training {result['status']} at step "
                             f"{result['step']}; run the same command again to resume")


def reproduce(out, categories=("mug", "chair", "airplane"), *, config="cpu",
              methods=("selfsup", "voxels"), limit=None, steps=None, specs="render_specs",
              workers=1, backend="auto", device="auto", views_per_instance=2, pictures=True,
              evaluate_runs=True, progress=True, log=None) -> dict:
    """Run the protocol into ``out`` (layout in the module docstring).

    categories: render spec names (``SPECS/<category>.toml``).
    config: base training config (preset or TOML); each method derives from it.
    methods: :data:`METHODS` keys.  limit: models per dataset (default the
    spec's count).  steps: total training steps of every run, the pose-first
    stage scaled in proportion (cpu's 1000 of 2500 -> 600 of 1500).
    views_per_instance: test views per instance of the evaluation.
    evaluate_runs: False stops after training (several commands filling one
    OUT side by side; the last one evaluates).
    Returns {"results": path of results.md, "eval": eval dir, "pictures":
    [folders of each run's PNGs], "reports": [...], "markdown": text}, or None
    without evaluation.
    """
    log = log or (lambda msg: print(msg, file=sys.stderr))
    out = Path(out)
    base = load_config(config)
    if not categories or not methods:
        raise ReproduceError("give at least one category and one method")
    for m in methods:
        if m not in METHODS:
            raise ReproduceError(f"unknown method {m!r}; choose from {', '.join(METHODS)}")
    spec_paths = _spec_paths(categories, specs)
    configs = protocol_configs(base, methods, steps)  # refuse a bad config up front
    (out / "data").mkdir(parents=True, exist_ok=True)
    (out / "runs").mkdir(exist_ok=True)
    times = _Times(out / "times.json")
    for c in categories:
        data_dir = _dataset(out, c, spec_paths[c], limit, times, log, workers=workers,
                            backend=backend, progress=progress)
        for m in methods:
            _train(out, c, m, configs[m], data_dir, times, log, device=device, progress=progress)
    if not evaluate_runs:
        return None
    runs = sorted(p for p in (out / "runs").iterdir() if _status(p)[0] == "finished")
    if not runs:
        raise ReproduceError(f"{out / 'runs'}: no finished run to evaluate")
    log(f"s3d-reproduce: evaluating {len(runs)} run(s) -> {out / 'eval'}")
    t = time.time()
    reports = evaluate(runs, [out / "data"], out / "eval", views_per_instance=views_per_instance,
                       device=device, pictures=pictures, log=log, progress=progress)
    times.add("eval", time.time() - t)
    text = results_markdown(reports, times.get(), machine_line())
    path = out / "results.md"
    atomic_write_text(path, text)
    # s3d-eval writes one run's files into eval/ itself, several runs' into eval/<run>/.
    picture_dirs = [out / "eval"] if len(runs) == 1 else [out / "eval" / r.name for r in runs]
    return {"results": path, "eval": out / "eval", "pictures": picture_dirs, "reports": reports,
            "markdown": text}


def _key(report) -> tuple[str, str]:
    """(category, method) of a report, from the run directory's name."""
    name = Path(report["run"]["dir"]).name
    cat = report["category"]
    method = name[len(cat) + 1:] if name.startswith(cat + "-") else name
    return cat, method


def _fmt(x, digits):
    return "—" if x is None else f"{x:.{digits}f}"


def _shape_lines(by, cats, order, label, first):
    """Tables 1 and 1c of :func:`results_markdown`."""
    lines = ["### Table 1: 3D shape, mean voxel IoU ↑ (test split, threshold chosen on val)", ""]
    lines.append("| Method | " + " | ".join(cats) + " |")
    lines.append("|---" * (len(cats) + 1) + "|")
    lines.append("| Mean shape | " + " | ".join(_fmt(first[c]["meanshape_iou"], 3)
                                                  for c in cats) + " |")
    lines.append("| Single-view visual hull (mean shape carved by the mask, true camera; "
                 "no network) | " + " | ".join(_fmt(first[c].get("visual_hull_iou"), 3)
                                               for c in cats) + " |")
    for m in order:
        cells = [_fmt(by[(c, m)]["iou"], 3) if (c, m) in by else "—" for c in cats]
        lines.append(f"| {label[m]} | " + " | ".join(cells) + " |")
    gains = [f"{label[m]}: " + ", ".join(
        f"{c} {by[(c, m)]['iou'] - first[c]['meanshape_iou']:+.3f}" for c in cats if (c, m) in by)
        for m in order]
    lines += ["", "Gain over the mean shape (IoU minus the mean shape's): " + "; ".join(gains)
              + "."]
    lines.append("")
    lines.append("### Table 1c: spread of the predicted shapes, mean pairwise voxel IoU of "
                 "the test instances (1.0: one shape for every input)")
    lines.append("")
    lines.append("| Method | " + " | ".join(cats) + " |")
    lines.append("|---" * (len(cats) + 1) + "|")
    lines.append("| True shapes | " + " | ".join(_fmt(first[c].get("spread_iou_true"), 3)
                                                   for c in cats) + " |")
    for m in order:
        cells = [_fmt(by[(c, m)].get("spread_iou"), 3) if (c, m) in by else "—" for c in cats]
        lines.append(f"| {label[m]} | " + " | ".join(cells) + " |")
    lines.append("")
    return lines


def _pose_lines(by, cats, order, label, first):
    """Table 2 of :func:`results_markdown`, with the symmetry- and
    silhouette-aware columns."""
    lines = []
    lines.append("### Table 2: viewpoint, median geodesic error (°) ↓ / Acc π/6 ↑ (test "
                 "split): the paper's metric, the symmetry-aware one (smallest error over "
                 "the rotations and mirror that map the object onto itself), the "
                 "silhouette-aware one (smallest error over the turns about the up axis "
                 "that leave the view's silhouette of the object as it is), the paper's "
                 "numbers")
    lines.append("")
    lines.append("| Method | " + " | ".join(f"{c} ours | {c} symmetry-aware | "
                                            f"{c} silhouette-aware | {c} paper"
                                            for c in cats) + " |")
    lines.append("|---" * (4 * len(cats) + 1) + "|")
    lines.append("| Constant pose (best on val) | " + " | ".join(
        f"{_fmt(first[c]['constant_pose_median_deg'], 1)} / "
        f"{_fmt(first[c]['constant_pose_acc_pi6'], 2)} | — | — | —" for c in cats) + " |")
    for m in order:
        cells = []
        for c in cats:
            r = by.get((c, m))
            cells.append("—" if r is None else
                         f"{_fmt(r['pose_median_deg'], 1)} / {_fmt(r['pose_acc_pi6'], 2)}")
            cells.append("—" if r is None or r.get("pose_sym_median_deg") is None else
                         f"{_fmt(r['pose_sym_median_deg'], 1)} / "
                         f"{_fmt(r['pose_sym_acc_pi6'], 2)}")
            cells.append("—" if r is None or r.get("pose_sil_median_deg") is None else
                         f"{_fmt(r['pose_sil_median_deg'], 1)} / "
                         f"{_fmt(r['pose_sil_acc_pi6'], 2)}")
            paper = PAPER_POSE.get(c) if m == "selfsup" else None
            cells.append(f"{paper[0]:.1f} / {paper[1]:.2f}" if paper else "—")
        lines.append(f"| {label[m]} | " + " | ".join(cells) + " |")
    shares = [f"{c} {100 * first[c]['pose_symmetric_views_frac']:.0f} %" for c in cats
              if first[c].get("pose_symmetric_views_frac") is not None]
    if shares:
        lines += ["", "Test views whose object has a symmetry besides the identity: "
                  + ", ".join(shares) + "."]
    shares = [f"{c} {100 * first[c]['pose_sil_ambiguous_views_frac']:.0f} %" for c in cats
              if first[c].get("pose_sil_ambiguous_views_frac") is not None]
    if shares:
        lines += ["", "Test views with another pose of the same silhouette: "
                  + ", ".join(shares) + "."]
    lines.append("")
    return lines


def results_markdown(reports, times=None, machine_line=None) -> str:
    """The results tables: shape IoU (Table 1) and viewpoint (Table 2),
    methods as rows and categories as columns, the paper's numbers beside
    ours; then what produced each run."""
    times = times or {}
    by = {_key(r): r for r in reports}
    cats = sorted({c for c, _ in by}, key=lambda c: (list(PAPER_POSE).index(c)
                                                     if c in PAPER_POSE else 99, c))
    order = [m for m in METHODS if any((c, m) in by for c in cats)]
    order += sorted({m for _, m in by} - set(order))
    label = {m: METHODS[m].label if m in METHODS else m for m in order}

    first = {c: next(by[(c, m)] for m in order if (c, m) in by) for c in cats}
    lines = _shape_lines(by, cats, order, label, first) + _pose_lines(by, cats, order, label, first)
    lines.append("### Runs")
    lines.append("")
    if machine_line:
        lines.append(f"Machine: {machine_line}.")
        lines.append("")
    lines.append("| run | config | supervision | steps (pose-first) | views per train model | "
                 "test instances / views | train wall | threshold |")
    lines.append("|---|---|---|---|---|---|---|---|")
    for r in sorted(reports, key=lambda r: (cats.index(_key(r)[0]), order.index(_key(r)[1]))):
        c, m = _key(r)
        run, cfg = r["run"], r["config"]
        wall = times.get(f"{c}/{m}/train")
        lines.append(
            f"| {c}-{m} | {run['config_name']} | {run['supervision']} | {run['step']} "
            f"({cfg['pose_steps']}) | {cfg['data']['views_per_instance']} | "
            f"{r['n_instances']} / {r['n_views']} | {_minutes(wall)} | "
            f"{r['iou_threshold']:g} |")
    render = [f"{c} {_minutes(times.get(f'{c}/render'))}" for c in cats
              if times.get(f"{c}/render") is not None]
    if render:
        lines.append("")
        lines.append("Dataset wall time (this OUT, summed over sittings; 0 where it was "
                     "already complete): " + ", ".join(render) + f"; evaluation "
                     f"{_minutes(times.get('eval'))}.")
    lines.append("")
    return "\n".join(lines)


def _minutes(seconds):
    if seconds is None:
        return "—"
    return f"{int(seconds // 60)} min {int(round(seconds % 60)):02d} s"
