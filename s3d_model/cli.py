"""Command lines of the model: ``s3d-train``, ``s3d-eval``, ``s3d-predict``.

``s3d-train``: train the network on a dataset of ``s3d-data render``.
Exit status: 0 done; 2 unusable input (missing dataset, bad config, existing
run directory without --resume, ...), with a one-line message and no
traceback; 3 stopped on a pose collapse (``stop_on_collapse``); 130
interrupted (a checkpoint is written; continue with --resume).

``s3d-eval`` (:mod:`s3d_model.evaluate`) and ``s3d-predict``
(:mod:`s3d_model.predict`): exit status 0 done; 2 unusable input (missing run
or dataset, bad image or mask, foreign checkpoint, ...), one line, no
traceback, nothing half-written; 1 an operating-system error (disk full,
permissions); 130 interrupted.
"""

from __future__ import annotations

import functools
import json
import os
import sys
from pathlib import Path

import click

from .config import POSE_SELECT  # no torch behind it

EXIT_USAGE = 2
EXIT_COLLAPSE = 3
EXIT_INTERRUPTED = 130

# The commands import the library inside their bodies, after _need_torch: a
# missing PyTorch then gets a message, not a traceback (``--help`` needs none).

_device = click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto",
                       show_default=True)
_quiet_only_errors = click.option("--quiet", is_flag=True, help="Only errors.")


def _fail_as(prog, msg, code=EXIT_USAGE):
    click.echo(f"{prog}: error: {msg}", err=True)
    sys.exit(code)


def _need_torch(prog):
    try:
        import torch  # noqa: F401  (the check itself: see above)
    except ImportError as e:
        _fail_as(prog, f"PyTorch cannot be imported ({e}). Install it, e.g. "
                 "`pip install torch==2.13.0` (CPU) or `make install`.", 1)


def _clean_errors(prog, known, interrupted="interrupted"):
    """The command's known errors (``known()``: a tuple of exception classes,
    imported only once torch is known to be there) become one line and exit
    2; an OS error exits 1; Ctrl-C exits 130 with ``interrupted``."""
    def deco(fn):
        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            _need_torch(prog)
            try:
                return fn(*args, **kwargs)
            except known() as e:
                _fail_as(prog, str(e))
            except OSError as e:
                _fail_as(prog, f"{e.filename or ''}: {e.strerror or e}".lstrip(": "), 1)
            except KeyboardInterrupt:
                _fail_as(prog, interrupted, EXIT_INTERRUPTED)
        return wrapper
    return deco


def _train_errors():
    # after _need_torch (see above)
    from .config import ConfigError
    from .data import DataError
    from .run import RunError
    return (ConfigError, DataError, RunError)


def _eval_errors():
    from .evaluate import EvalError  # after _need_torch (see above)
    return (EvalError,)


def _predict_errors():
    from .predict import PredictError  # after _need_torch (see above)
    return (PredictError,)


def _reproduce_errors():
    # after _need_torch (see above)
    from s3d_data import DatasetError, RenderError, SourceError, SpecError

    from .evaluate import EvalError
    from .reproduce import ReproduceError
    return (ReproduceError, EvalError, DatasetError, RenderError, SourceError, SpecError,
            *_train_errors())


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("data_dir", type=click.Path(path_type=Path))
@click.option("--out", "out", required=True, type=click.Path(path_type=Path),
              help="Run directory (config.toml, metrics.jsonl, checkpoint.pt, val/).")
@click.option("--config", "config", default=None,
              help="Preset (smoke, cpu, paper) or a TOML file.  [default: cpu]")
@click.option("--steps", type=click.IntRange(min=1), default=None,
              help="Total steps (overrides the config; pose_steps shrinks in proportion if "
                   "needed; with --resume it may extend the run).")
@click.option("--resume", is_flag=True, help="Continue the run in --out from its checkpoint.")
@_device
@click.option("--seed", type=click.IntRange(min=0), default=None, help="Override the config's seed.")
@click.option("--init", "init", type=click.Path(path_type=Path), default=None,
              help="Start from this checkpoint (file or run directory): fine-tuning, e.g. on "
                   "an image-only dataset of photographs with masks.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@click.option("--stop-after", type=click.IntRange(min=1), default=None, hidden=True,
              help="Stop after this step as if interrupted (for tests of --resume).")
@click.version_option(package_name="s3d")
@_clean_errors("s3d-train", _train_errors)
def train_main(data_dir, out, config, steps, resume, device, seed, init, quiet, stop_after):
    """Train shape and viewpoint from single images on DATA_DIR (a dataset
    directory of `s3d-data render`, e.g. data/mug)."""
    from .trainer import train  # after _need_torch (see above)
    summary = train(data_dir, out, config, steps=steps, resume=resume, device=device, seed=seed,
                    init=init, progress=not quiet, stop_after=stop_after)
    if os.environ.get("RANK", "0") != "0":  # torchrun: rank 0 reports
        sys.exit(EXIT_COLLAPSE if summary["status"] == "collapsed" else 0)
    val = summary.get("val") or {}
    shown = {k: round(v, 4) for k, v in val.items() if isinstance(v, float)}
    click.echo(f"s3d-train: {summary['status']} at step {summary['step']}/{summary['steps']} "
               f"({summary['steps_per_s']:.2f} steps/s); last val: {json.dumps(shown)}", err=True)
    if summary["warnings"]:
        click.echo(f"s3d-train: {len(summary['warnings'])} collapse warning(s), see "
                   f"{Path(out) / 'metrics.jsonl'}; last: {summary['warnings'][-1]}", err=True)
    if summary["status"] == "collapsed":
        sys.exit(EXIT_COLLAPSE)
    if summary["status"] == "interrupted":
        click.echo(f"s3d-train: interrupted; continue with `s3d-train {data_dir} --out {out} "
                   "--resume`", err=True)
        sys.exit(EXIT_INTERRUPTED)


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("run_dirs", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--data", "data", multiple=True, required=True, type=click.Path(path_type=Path),
              help="Dataset directory (or a folder of datasets, picked by each run's "
                   "category); once for all runs or once per run.")
@click.option("--split", default="test", show_default=True, help="Split to report.")
@click.option("--val-split", default="val", show_default=True,
              help="Split the thresholds (and the constant-pose floor) are chosen on.")
@click.option("--out", "out", type=click.Path(path_type=Path), default=None,
              help="REPORT_DIR.  [default: RUN_DIR/eval for one run]")
@click.option("--views", "views", type=click.IntRange(1, 24), default=2, show_default=True,
              help="Random views per instance.")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True,
              help="Seed of the views' draw.")
@click.option("--size-m", "size_m", type=float, multiple=True,
              help="Object size (longest side, metres) for millimetres; once or once per run.")
@click.option("--threshold", type=click.FloatRange(0, 1, min_open=True, max_open=True),
              default=None, help="Fix the voxel threshold instead of choosing it on val.")
@click.option("--points", "n_points", type=click.IntRange(16, 100_000), default=8192,
              show_default=True, help="Points per surface for the Hausdorff distance.")
@click.option("--crop", is_flag=True,
              help="Crop every view as s3d-predict crops a photo (by its mask, at the run's "
                   "fill, with the K it assumes for a photo), to measure the network on inputs "
                   "framed as photos reach it. A run trained on crops ([data] crop_fill) is "
                   "evaluated on crops anyway, each with its exact K unless --crop.")
@_device
@click.option("--pose-select", type=click.Choice(POSE_SELECT),
              default=None, help="Test-time pose choice instead of the run's [model] "
                                 "pose_select (every choice's Med-Err is reported anyway).")
@click.option("--fit", "fit", metavar="CONFIG|none", default=None,
              help="The test-time fit to each input's mask of CONFIG (a preset: smoke, cpu, "
                   "paper, or a .toml file; its [model] fit_* keys), or none, instead of the "
                   "run's own. The network's answer before the fit is reported beside.")
@click.option("--no-pictures", is_flag=True, help="Skip the PNG pictures.")
@_quiet_only_errors
@click.version_option(package_name="s3d")
@_clean_errors("s3d-eval", _eval_errors)
def eval_main(run_dirs, data, split, val_split, out, views, seed, size_m, threshold, n_points,
              crop, pose_select, fit, device, no_pictures, quiet):
    """Evaluate trained runs (RUN_DIR of `s3d-train`) with the paper's protocol:
    voxel IoU at a threshold chosen on val, the mean-shape baseline, pose
    Med-Err and Acc pi/6, mean symmetric Hausdorff.  Writes report.json,
    report.md, predictions*.npz and pictures to REPORT_DIR."""
    from .evaluate import evaluate  # after _need_torch (see above)
    log = (lambda msg: None) if quiet else (lambda msg: click.echo(msg, err=True))
    reports = evaluate(list(run_dirs), list(data), out, split=split, val_split=val_split,
                       views_per_instance=views, seed=seed, size_m=list(size_m) or None,
                       device=device, threshold=threshold, n_points=n_points,
                       pictures=not no_pictures, crop=crop, pose_select=pose_select,
                       fit=fit, log=log, progress=not quiet)
    out_dir = out if out is not None else Path(run_dirs[0]) / "eval"
    for r in reports:
        mm = f", {r['hausdorff_mm']:.2f} mm" if r.get("hausdorff_mm") is not None else ""
        click.echo(f"{r['label']}: {r['category']} {r['split']} ({r['n_instances']} instances, "
                   f"{r['n_views']} views): IoU {r['iou']:.3f} at {r['iou_threshold']:g} "
                   f"(mean shape {r['meanshape_iou']:.3f}); pose Med-Err "
                   f"{r['pose_median_deg']:.1f} deg, Acc pi/6 {r['pose_acc_pi6']:.2f}; "
                   f"Hausdorff {r['hausdorff']:.4f}{mm}"
                   + (f"; the network alone, before the fit to the mask: IoU "
                      f"{r['iou_network']:.3f}, pose Med-Err "
                      f"{r['pose_median_deg_network']:.1f} deg, Acc pi/6 "
                      f"{r['pose_acc_pi6_network']:.2f}" if r.get("fit_steps") else ""))
    if not quiet:
        click.echo(f"s3d-eval: report in {out_dir / 'report.md'}", err=True)


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("run_dir", type=click.Path(path_type=Path))
@click.argument("image", type=click.Path(path_type=Path))
@click.option("--mask", "--masks", "mask", type=click.Path(path_type=Path), default=None,
              help="Mask of the object (same size as IMAGE; white = object); with a folder "
                   "of images, a folder of masks (MASKS/<stem>.png, as `s3d-data images "
                   "--mask`); `auto`: from the colour of the image's border, for an object "
                   "on a plain background.  Without it a PNG's alpha is used, if any.")
@click.option("--out", "out", type=click.Path(path_type=Path), default=None,
              help="Output directory (a folder of images: one sub-directory per image).  "
                   "[default: ./<IMAGE stem>.s3d]")
@click.option("--size-m", "size_m", type=float, default=None,
              help="Object size (longest side) in metres: meshes and points in metres.")
@click.option("--threshold", type=float, default=None,
              help="Voxel threshold of the surface.  [default: s3d-eval's choice on val, "
                   "else 0.5]")
@click.option("--fill", type=float, default=None,
              help="Share of the crop side the mask's box fills (photos).  [default: as the "
                   "run's mean shape in a rendered view]")
@click.option("--points", "n_points", type=int, default=4096, show_default=True,
              help="Points in points.ply.")
@_device
@click.option("--fit", "fit", metavar="CONFIG|none", default=None,
              help="The test-time fit to the mask of CONFIG (a preset: smoke, cpu, paper, or "
                   "a .toml file; its [model] fit_* keys), or none (the network's answer "
                   "alone: faster, and what a run without a mask gets), instead of the run's "
                   "own.")
@click.option("--no-preview", is_flag=True, help="Skip preview.png.")
@_quiet_only_errors
@click.version_option(package_name="s3d")
@_clean_errors("s3d-predict", _predict_errors)
def predict_main(run_dir, image, mask, out, size_m, threshold, fill, n_points, device,
                 fit, no_preview, quiet):
    """Predict 3D shape and viewpoint from IMAGE (a rendered 64x64 view, a photo
    with --mask, or a folder of images) with the run RUN_DIR; writes
    voxels.npy, mesh.obj, mesh.ply, points.ply, pose.json and preview.png."""
    from .predict import predict  # after _need_torch (see above)
    log = (lambda msg: None) if quiet else (lambda msg: click.echo(msg, err=True))
    if mask is not None and str(mask) == "auto":
        mask = "auto"
    done, failed = predict(run_dir, image, mask, out, size_m=size_m, threshold=threshold,
                           fill=fill, n_points=n_points, device=device,
                           preview=not no_preview, progress=not quiet, log=log, fit=fit)
    if not quiet:
        for d, pose in done:
            click.echo(f"{pose['input']['image']} -> {d}: az {pose['azimuth_deg']:.1f} deg, "
                       f"el {pose['elevation_deg']:.1f} deg; surface at {pose['threshold']:g} "
                       f"({pose['threshold_source']}), {pose['n_faces']} faces, "
                       f"{pose['n_points']} points in {pose['units']}")
    for _, reason in failed:
        click.echo(f"s3d-predict: {reason}", err=True)
    if Path(image).is_dir():
        click.echo(f"s3d-predict: {len(done)} of {len(done) + len(failed)} images predicted"
                   + (f"; {len(failed)} could not be (listed above)" if failed else ""),
                   err=True)
    if failed:
        sys.exit(1)


def _names(text):
    return [t for t in text.replace(",", " ").split() if t]


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--out", "out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Folder of the whole protocol (data/, runs/, eval/, results.md); the same "
                   "command again resumes it.")
@click.option("--categories", default="mug chair airplane", show_default=True,
              help="Render specs (SPECS/<category>.toml), separated by spaces or commas.")
@click.option("--config", default="cpu", show_default=True,
              help="Base training config (smoke, cpu, paper or a TOML file); every method "
                   "derives from it.")
@click.option("--methods", default="selfsup voxels", show_default=True,
              help="Runs per category: selfsup (silhouettes only), voxels (3D supervision), "
                   "no-meanshape, no-pose-first, views24, truepose, truepose-views24.")
@click.option("--ablations", is_flag=True,
              help="Add the paper's ablations: no-meanshape, no-pose-first, views24.")
@click.option("--diagnostics", is_flag=True,
              help="Add the rows that split pose from shape: truepose, truepose-views24 "
                   "(silhouettes through the true camera, one view and 24 per instance).")
@click.option("--limit", type=click.IntRange(min=1), default=None,
              help="Models per dataset.  [default: the spec's count]")
@click.option("--steps", type=click.IntRange(min=1), default=None,
              help="Training steps of every run (the pose-first stage scaled with them).  "
                   "[default: the config's]")
@click.option("--specs", type=click.Path(file_okay=False, path_type=Path),
              default=Path("render_specs"), show_default=True, help="Folder of render specs.")
@click.option("--workers", type=click.IntRange(min=1), default=os.cpu_count() or 1,
              show_default="all cores", help="Render worker processes.")
@click.option("--backend", type=click.Choice(["auto", "egl", "osmesa"]), default="auto",
              show_default=True)
@_device
@click.option("--views", type=click.IntRange(1, 24), default=2, show_default=True,
              help="Test views per instance in the evaluation.")
@click.option("--no-pictures", is_flag=True, help="Skip the evaluation's PNG pictures.")
@click.option("--no-eval", is_flag=True,
              help="Stop after training (commands filling one --out side by side; the last "
                   "one, without this flag, evaluates every finished run).")
@click.option("--quiet", is_flag=True, help="No progress bars.")
@click.version_option(package_name="s3d")
@_clean_errors("s3d-reproduce", _reproduce_errors,
               "interrupted; run the same command again to resume")
def reproduce_main(out, categories, config, methods, ablations, diagnostics, limit, steps, specs, workers,
                   backend, device, views, no_pictures, no_eval, quiet):
    """The paper's protocol per category: dataset, mean shape, the self-supervised
    run and the 3D-supervised baseline (and the ablations), one evaluation of
    all, and results.md with Tables 1 and 2 beside the paper's numbers.
    Resumable: run the same command again after an interruption."""
    from .reproduce import methods_of, reproduce  # after _need_torch (see above)
    chosen = (_names(methods) + (methods_of("ablation") if ablations else [])
              + (methods_of("diagnostic") if diagnostics else []))
    chosen = list(dict.fromkeys(chosen))
    done = reproduce(out, _names(categories), config=config, methods=chosen, limit=limit,
                     steps=steps, specs=specs, workers=workers, backend=backend, device=device,
                     views_per_instance=views, pictures=not no_pictures,
                     evaluate_runs=not no_eval, progress=not quiet,
                     log=lambda msg: click.echo(msg, err=True))
    if done is None:
        click.echo("s3d-reproduce: trained; evaluate with the same command without --no-eval", err=True)
        return
    click.echo(done["markdown"])
    click.echo(f"results: {done['results']}")
    if not no_pictures:
        click.echo("pictures (examples.png, azimuth_scatter.png, elevation_hist.png, "
                   "pose_error_hist.png): " + ", ".join(map(str, done["pictures"])))


def main():  # python -m s3d_model.cli
    train_main()


if __name__ == "__main__":
    main()
