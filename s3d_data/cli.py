"""``s3d-data``: thin click commands over the library functions.

Exit status: 0 success, 1 some models rejected (the rest is complete),
2 bad input (spec, flags, dataset) or no usable GL backend.
"""

from __future__ import annotations

import atexit
import functools
import itertools
import os
import sys
import threading
import time
from pathlib import Path

import click

from . import procedural as catalogue
from . import shards
from .crop import DEFAULT_MARGIN, margin_of_fill
from .dataset import merge_parts, parse_part, render_dataset
from .files import atomic_write_bytes
from .images import ImageSourceError, build_images
from .inspect import contact_sheet
from .meanshape import meanshape_dataset
from .meshes import MeshError
from .orient import orient_folder
from .pipeline import resolve_spec
from .render import BACKENDS, RenderError, probe_backend
from .shards import DatasetError
from .sources import SourceError
from .specs import SpecError, load_spec


def _clean_errors(fn):
    """Known user-facing errors become one line on stderr and exit status 2."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except (SpecError, DatasetError, RenderError, SourceError, MeshError) as e:
            click.echo(f"error: {e}", err=True)
            sys.exit(2)
        except OSError as e:
            where = f"{e.filename}: " if e.filename else ""
            click.echo(f"error: {where}{e.strerror or e}", err=True)
            sys.exit(2)
        except KeyboardInterrupt:
            click.echo("interrupted; finished shards are kept, no half-written file remains", err=True)
            sys.exit(130)
    return wrapper


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="s3d")
def main():
    """Turn mesh sets into silhouette training data (CONVENTIONS.md format)."""


@main.command()
@click.argument("spec", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=Path("data"),
              show_default=True, help="Parent folder; the dataset goes to OUT/<category>/.")
@click.option("--limit", type=click.IntRange(min=1), help="Render only the first N models.")
@click.option("--workers", type=click.IntRange(min=1), default=1, show_default=True,
              help="Processes (or Ray actors), each with its own GL context.")
@click.option("--backend", type=click.Choice(BACKENDS + ("auto",)), default="auto",
              show_default=True, help="Offscreen GL: auto tries EGL, then OSMesa.")
@click.option("--seed", type=click.IntRange(min=0), help="Override the spec's seed.")
@click.option("--source", type=click.Path(path_type=Path),
              help="Folder of meshes (ShapeNetCore v1/v2 root, a synset, or any folder) "
                   "instead of the spec's source; its kind is detected.")
@click.option("--orientation", type=click.Path(dir_okay=False, path_type=Path),
              help="Orientation file for the source (docs/SOURCES.md); default: the source "
                   "folder's orientation.toml, where it has one.")
@click.option("--part", metavar="I/N",
              help="Render only the I-th of N deterministic shares of the shards "
                   "(Slurm arrays, any scheduler); join separate part folders with `merge`.")
@click.option("--executor", type=click.Choice(["local", "ray"]), default="local", show_default=True,
              help="local: worker processes here; ray: Ray actors (pip install 's3d[cluster]').")
@click.option("--address", help="Ray cluster address for --executor ray (default: local Ray).")
@click.option("--overwrite", is_flag=True, help="Replace a dataset (or unfinished run) of another spec.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@_clean_errors
def render(spec, out, limit, workers, backend, seed, source, orientation, part, executor, address,
           overwrite, quiet):
    """Render the dataset of SPEC (a render_specs/*.toml file).

    Writes OUT/<category>/ with shards, meanshape.npy and manifest.json.
    Killed at any moment, the same command again resumes where it stopped and
    gives the same bytes.  Exits 1 if any model was rejected (listed in the
    manifest with a reason), 2 for bad input, else 0.
    """
    try:
        resolved = resolve_spec(load_spec(spec), limit=limit, seed=seed, source=source,
                                orientation=orientation)
        part = parse_part(part) if part else None
        if address and executor != "ray":
            raise ValueError("--address needs --executor ray")
    except SpecError:
        raise
    except ValueError as e:
        raise SpecError(str(e)) from None
    announce = None if quiet else (lambda line: click.echo(line, err=True))
    summary = render_dataset(resolved, out, workers=workers, backend=backend, overwrite=overwrite,
                             progress=not quiet, part=part, executor=executor, address=address,
                             announce=announce)
    click.echo(summary.line())
    _report_rejected(summary)


def _report_rejected(summary):
    for r in summary.rejected:
        where = f" ({r['file']})" if r.get("file") else ""
        click.echo(f"rejected {r['model_id']}{where}: {r['reason']}", err=True)
    sys.exit(1 if summary.rejected else 0)


@main.command()
@click.argument("parts", nargs=-1, required=True, type=click.Path(file_okay=False, path_type=Path))
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=Path("data"),
              show_default=True, help="Parent folder; the dataset goes to OUT/<category>/.")
@click.option("--overwrite", is_flag=True, help="Replace a dataset of another spec there.")
@_clean_errors
def merge(parts, out, overwrite):
    """Join the part folders PARTS... (each OUT/<category> of a `render --part I/N`)
    into one dataset, identical to a single run of the whole spec."""
    summary = merge_parts(parts, out, overwrite=overwrite)
    click.echo(summary.line())
    _report_rejected(summary)


@main.command()
@click.argument("dataset_dir", type=click.Path(file_okay=False, path_type=Path))
@click.option("--backend", type=click.Choice(BACKENDS + ("auto",)), default="auto", show_default=True)
@_clean_errors
def meanshape(dataset_dir, backend):
    """Mean shape of DATASET_DIR's train split: meanshape.npy, .obj and .png."""
    entry = meanshape_dataset(dataset_dir, backend=backend)
    files = ", ".join(str(dataset_dir / entry[k]) for k in ("path", "obj", "png") if k in entry)
    click.echo(f"mean of {entry['train_models']} train models -> {files}")


@main.command()
@click.argument("dataset_dir", type=click.Path(file_okay=False, path_type=Path))
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path),
              help="PNG to write [default: DATASET_DIR/inspect.png].")
@click.option("--models", type=click.IntRange(min=1), default=8, show_default=True)
@click.option("--views", default="0,3,6,9,12,15,18,21", show_default=True,
              help="Comma-separated view indices.")
@click.option("--split", type=click.Choice(["train", "val", "test"]), help="Only this split.")
@_clean_errors
def inspect(dataset_dir, out, models, views, split):
    """Contact sheet of models x views: mask outline green, projected voxels red."""
    try:
        view_ids = tuple(int(v) for v in views.split(","))
    except ValueError:
        raise SpecError(f"--views {views!r}: expected comma-separated integers") from None
    manifest = shards.read_manifest(dataset_dir)
    ss = manifest.get("spec", {}).get("image", {}).get("supersample", 4)
    samples = list(itertools.islice(shards.iter_samples(dataset_dir, split), models))
    if not samples:
        raise DatasetError(f"{dataset_dir}: no samples{' in split ' + split if split else ''}")
    sheet = contact_sheet(samples, view_ids, supersample=ss)
    out = out or Path(dataset_dir) / "inspect.png"
    atomic_write_bytes(out, shards.encode_png(sheet))
    click.echo(f"{len(samples)} models x {len(view_ids)} views -> {out}")


@main.command()
@click.argument("category")
@click.option("--count", type=click.IntRange(min=1), default=10, show_default=True)
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True)
@click.option("--format", "fmt", type=click.Choice(["obj", "ply", "glb"]), default="obj",
              show_default=True)
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
@click.option("--raw", is_flag=True, help="Keep the generator's units instead of normalising "
                                          "(centred, longest side 1).")
@_clean_errors
def procedural(category, count, out, fmt, seed, raw):
    """Export procedural models of CATEGORY as mesh files (with colours)."""
    if category not in catalogue.categories():
        raise SpecError(f"unknown procedural category {category!r}; "
                        f"available: {', '.join(catalogue.categories())}")
    paths = catalogue.export(category, count, out, seed=seed, fmt=fmt, normalize=not raw)
    click.echo(f"{len(paths)} {category} models -> {out}/ ({paths[0].name} ... {paths[-1].name})")


@main.command()
@click.argument("folder", type=click.Path(file_okay=False, path_type=Path))
@click.option("--category", help="Category of the meshes (a procedural one, compared with) "
                                 "[default: FOLDER's name].")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path),
              help="Orientation file to write [default: FOLDER/orientation.toml, which "
                   "`render --source FOLDER` then reads].")
@click.option("--sheet", type=click.Path(dir_okay=False, path_type=Path),
              help="Contact sheet PNG [default: OUT with .png].")
@click.option("--backend", type=click.Choice(BACKENDS + ("auto",)), default="auto", show_default=True)
@click.option("--overwrite", is_flag=True, help="Replace an existing orientation file or sheet.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@_clean_errors
def orient(folder, category, out, sheet, backend, overwrite, quiet):
    """Propose an orientation file for the meshes in FOLDER, for a person to check.

    Each mesh gets the rotation (up and front, in its file's coordinates)
    under which it best matches procedural models of the category; the
    contact sheet shows every mesh so turned, front towards the viewer.
    Check it, correct the entries that are wrong, then render with
    --orientation OUT (docs/SOURCES.md).
    """
    category = category or folder.name
    announce = None if quiet else (lambda line: click.echo(line, err=True))
    summary = orient_folder(folder, category, out, sheet, overwrite=overwrite,
                            progress=not quiet, backend=backend, announce=announce)
    click.echo(summary.line())
    for mid, why in summary.failed:
        click.echo(f"not loaded {mid}: {why}", err=True)


@main.command()
def doctor():
    """Report which GL backends work here, rendering a test object with each."""
    working = []
    for name in BACKENDS:
        t = time.perf_counter()
        ok, msg = probe_backend(name)
        dt = time.perf_counter() - t
        click.echo(f"{name:7s} {'ok' if ok else 'FAILED':6s} {msg} ({dt:.1f} s)")
        if ok:
            working.append(name)
    if working:
        click.echo(f"auto picks {working[0]}")
    else:
        click.echo("no backend works: install libegl1 libegl-mesa0 libgl1-mesa-dri or libosmesa6", err=True)
        sys.exit(2)


@main.command()
@click.argument("images_dir", type=click.Path(file_okay=False, path_type=Path))
@click.option("--mask", "--masks", "masks", type=click.Path(file_okay=False, path_type=Path),
              help="Folder of object masks matched by stem: IMAGES_DIR/a/IMG.jpg <-> MASKS/a/IMG.png.")
@click.option("--category", required=True, help="Category name; the dataset goes to OUT/<category>/.")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=Path("data"),
              show_default=True, help="Parent folder; the dataset goes to OUT/<category>/.")
@click.option("--margin", type=click.FloatRange(0.0, 10.0), default=None,
              help="Crop margin on each side, as a fraction of the mask's bounding box's longer "
                   "side.  [default: 0.35]")
@click.option("--fill", type=click.FloatRange(0.05, 1.0), default=None,
              help="Or: the share of the crop's side the mask's box fills (1 / (1 + 2 margin)); "
                   "to frame photos as s3d-predict frames them for a run, give the fill it "
                   "reports in pose.json (input.fill).")
@click.option("--size", type=click.IntRange(8, 1024), default=64, show_default=True,
              help="Output images are SIZE x SIZE pixels.")
@click.option("--pix3d", "pix3d", type=click.Path(dir_okay=False, path_type=Path),
              help="Pix3D's pix3d.json; IMAGES_DIR is then the Pix3D root (img/, mask/, model/).")
@click.option("--overwrite", is_flag=True, help="Replace a rendered dataset (or unfinished render) there.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@_clean_errors
def images(images_dir, masks, category, out, margin, fill, size, pix3d, overwrite, quiet):
    """Photos with object masks (or Pix3D) -> an image-only dataset for fine-tuning.

    Each object is composited onto white by its mask, cropped to its mask's
    bounding box plus --margin (square, centred, white outside the photo; the
    crop s3d-predict makes) and rescaled to --size; its camera.json
    holds K only, the network's fixed intrinsics.  With --pix3d, the paper's
    filter applies (no truncated or occluded objects, in-plane rotation at most
    10 deg) and, where a model file is present, its voxels and the annotated pose
    are stored too (docs/IMAGES.md).  Exits 1 if any input was rejected (listed
    in the manifest with a reason), 2 for bad input or nothing usable, else 0.
    """
    if pix3d is not None and masks is not None:
        raise SpecError("--mask is not used with --pix3d (Pix3D names each mask)")
    if pix3d is None and masks is None:
        raise SpecError("give --mask MASKS_DIR (or --pix3d pix3d.json)")
    if margin is not None and fill is not None:
        raise SpecError("give --margin or --fill, not both (fill = 1 / (1 + 2 margin))")
    margin = margin_of_fill(fill) if fill is not None else (
        DEFAULT_MARGIN if margin is None else margin)
    try:
        summary = build_images(images_dir, out, category, masks_dir=masks, pix3d=pix3d,
                               margin=margin, size=size, overwrite=overwrite, progress=not quiet)
    except ImageSourceError as e:
        _echo_rejected(e.rejected)
        raise
    click.echo(summary.line())
    _echo_rejected(summary.rejected)
    sys.exit(1 if summary.rejected else 0)


def _echo_rejected(rejected):
    for r in rejected:
        who = r.get("model_id") or r.get("file")
        where = f" ({r['file']})" if r.get("file") and r.get("file") != who else ""
        click.echo(f"rejected {who}{where}: {r['reason']}", err=True)


def entry():
    """The ``s3d-data`` command: :func:`main`, then out of the interpreter
    without its teardown.  Freeing the modules of trimesh, scipy and numpy
    one by one takes a few tenths of a second of every run
    (docs/BENCHMARKS.md); the atexit handlers (temporary folders, the
    worker processes, Ray) still run and the streams are flushed first.
    Every file of a run is written whole and closed before its command
    returns, so nothing is left to the teardown.  With a thread still
    running (not a daemon) the exit is Python's own, which waits for it."""
    try:
        main()
        code = 0
    except SystemExit as e:
        code = e.code
    if any(not t.daemon for t in threading.enumerate() if t is not threading.main_thread()):
        sys.exit(code)
    if code is None:
        code = 0
    elif not isinstance(code, int):
        print(code, file=sys.stderr)
        code = 1
    atexit._run_exitfuncs()   # what Python runs at exit before the teardown
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):   # a closed pipe: nothing left to tell
            pass
    os._exit(code)


if __name__ == "__main__":
    entry()
