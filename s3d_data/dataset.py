"""Dataset runs: plan shards, render them (resumably, in parts), merge parts,
and write the mean shape and the manifest.

A dataset is planned as *slots*: per split, consecutive runs of
``models_per_shard`` models in model-id order, each slot one shard file.  A
slot is finished when its shard (if any of its models succeeded) and its
record ``.partial/<shard>.json`` have been renamed into place, so a run
killed at any moment — SIGKILL included — resumes by skipping finished slots.
The manifest is built from the slot records alone, so a resumed run, a run
with any number of workers, and merged parts give byte-identical datasets.
:func:`finalize` is the closing step of every dataset, rendered or made from
photographs (:mod:`s3d_data.images`).
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from . import shards, sources
from .executors import make_executor
from .files import atomic_write_bytes, file_sha256, package_versions
from .meanshape import MEANSHAPE, MeanShapeAccumulator, write_meanshape
from .pipeline import STAGES, split_of
from .specs import RenderSpec, spec_from_dict

PARTIAL = ".partial"
DATA_PACKAGES = ("s3d", "numpy", "scipy", "trimesh", "pyrender", "PyOpenGL", "OpenEXR",
                 "pillow", "scikit-image")
"""The packages whose versions shape the data (each manifest's ``versions``)."""


@dataclass(frozen=True)
class Slot:
    """One planned shard: its split, index and items (in id order): MeshRefs
    of a render, samples of a photographs dataset."""

    split: str
    index: int
    items: tuple

    @property
    def name(self) -> str:
        return shards.shard_name(self.split, self.index)


def chunk_slots(items, per_shard: int) -> list:
    """Slots of ``items``, (split, id, item) triples: per split, consecutive
    runs of ``per_shard`` items in id order; ordered by shard name."""
    per_split = {s: [] for s in shards.SPLITS}
    for split, _, item in sorted(items, key=lambda t: t[1]):
        per_split[split].append(item)
    slots = [Slot(s, i // per_shard, tuple(its[i:i + per_shard]))
             for s, its in per_split.items() for i in range(0, len(its), per_shard)]
    return sorted(slots, key=lambda sl: sl.name)


def plan_slots(spec: RenderSpec, refs) -> list:
    """Slots of all ``refs`` (MeshRefs), ordered by shard name."""
    return chunk_slots([(split_of(r.model_id, spec.splits), r.model_id, r) for r in refs],
                       spec.shards.models_per_shard)


def parse_part(text: str):
    """``"I/N"`` -> (I, N) with 1 <= I <= N; ValueError otherwise."""
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise ValueError(f"--part {text!r}: expected I/N, e.g. 1/4") from None
    if not 1 <= i <= n:
        raise ValueError(f"--part {text!r}: need 1 <= I <= N")
    return i, n


def part_of(slots, part):
    """The deterministic share of ``slots`` for ``part = (I, N)``: every N-th slot."""
    i, n = part
    return [sl for k, sl in enumerate(slots) if k % n == i - 1]


# ---------------------------------------------------------------- slot records

def _record_path(dataset_dir: Path, slot_name: str) -> Path:
    return dataset_dir / PARTIAL / f"{slot_name}.json"


def _read_records(dataset_dir: Path, digest: str, verified=frozenset()):
    """Valid finished-slot records {slot name: record} of the run ``digest``.

    A record counts if its shard exists with the recorded sha256; slots in
    ``verified`` (checked or written by this process) are not hashed again.
    """
    out = {}
    folder = dataset_dir / PARTIAL
    if not folder.is_dir():
        return out
    for path in sorted(folder.glob("*.tar.json")):
        try:
            rec = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        if rec.get("spec_sha256") != digest:
            continue
        entry = rec.get("shard")
        if entry is not None:
            tar = dataset_dir / entry["path"]
            if not tar.is_file() or (rec["slot"] not in verified
                                     and file_sha256(tar) != entry["sha256"]):
                continue
        out[rec["slot"]] = rec
    return out


def _foreign_run(dataset_dir: Path, digest: str) -> bool:
    """True if ``.partial`` holds records or a spec of another spec's run."""
    folder = dataset_dir / PARTIAL
    spec_file = folder / "spec.json"
    if spec_file.is_file():
        try:
            return json.loads(spec_file.read_text()).get("spec_sha256") != digest
        except (OSError, json.JSONDecodeError):
            return True
    return False


# ---------------------------------------------------------------- summary

@dataclass
class RenderSummary:
    """Outcome of :func:`render_dataset` (or :func:`merge_parts`)."""

    dataset_dir: Path
    models: int
    views: int
    rejected: list
    flagged: list
    median_iou: float | None
    median_coverage: float | None
    seconds: float
    backend: str
    skipped_models: int = 0
    complete: bool = True
    """False for a part whose other parts are still missing."""
    missing_slots: int = 0
    up_to_date: bool = False
    times: dict = field(default_factory=dict)
    """Seconds per stage summed over the models rendered now."""

    def line(self) -> str:
        if self.up_to_date:
            return f"{self.dataset_dir}: already complete for this spec; nothing to do"
        rate = self.models / self.seconds if self.seconds else 0.0
        vpm = self.views / self.models if self.models else 0.0
        head = f"{self.dataset_dir.name}: {self.models} models, {self.views} views"
        if self.skipped_models:
            head += f" ({self.skipped_models} more were already done)"
        iou = f"{self.median_iou:.3f}" if self.median_iou is not None else "n/a"
        cov = f"{self.median_coverage:.3f}" if self.median_coverage is not None else "n/a"
        tail = (f"{len(self.rejected)} rejected, {len(self.flagged)} flagged, median agreement "
                f"IoU {iou} / coverage {cov}, {self.seconds:.1f} s "
                f"({rate:.2f} models/s, {rate * vpm:.1f} views/s), {self.backend} -> {self.dataset_dir}")
        line = f"{head}, {tail}"
        if not self.complete:
            line += (f"; this part is done, {self.missing_slots} shards belong to other parts: "
                     "join the part folders with `s3d-data merge`")
        return line


# ---------------------------------------------------------------- render

def _prepare(dataset_dir: Path, spec: RenderSpec, overwrite: bool) -> bool:
    """Check the output folder; True if it already holds this exact dataset."""
    digest = spec.digest()
    manifest_path = dataset_dir / shards.MANIFEST
    if manifest_path.exists():
        try:
            old = shards.read_manifest(dataset_dir)
        except shards.DatasetError:
            old = {}
        if old.get("spec_sha256") == digest and not overwrite:
            if all((dataset_dir / s["path"]).is_file() for s in old.get("shards", [])):
                return True
        if not overwrite:
            raise shards.DatasetError(
                f"{dataset_dir} already holds a dataset made from another spec; pass "
                "--overwrite (make ... OVERWRITE=1) to replace it, or choose another --out")
        # From here on the folder must not look like a finished dataset.
        manifest_path.unlink()
    if _foreign_run(dataset_dir, digest):
        if not overwrite:
            raise shards.DatasetError(
                f"{dataset_dir} holds an unfinished run of another spec; pass --overwrite "
                "to discard it, or choose another --out")
        shutil.rmtree(dataset_dir / PARTIAL)
    elif overwrite and (dataset_dir / PARTIAL).is_dir():
        shutil.rmtree(dataset_dir / PARTIAL)
    (dataset_dir / shards.SHARD_DIR).mkdir(parents=True, exist_ok=True)
    (dataset_dir / PARTIAL).mkdir(exist_ok=True)
    for stale in list((dataset_dir / shards.SHARD_DIR).glob(".*.tmp-*")) + \
            list((dataset_dir / PARTIAL).glob(".*.tmp-*")):
        stale.unlink(missing_ok=True)
    spec_file = dataset_dir / PARTIAL / "spec.json"
    if not spec_file.exists():
        atomic_write_bytes(spec_file, shards.encode_json(
            {"spec_sha256": digest, "spec": spec.to_dict()}))
    return False


def render_dataset(spec: RenderSpec, out_dir, *, workers: int = 1, backend: str = "auto",
                   overwrite: bool = False, progress: bool = True, part=None,
                   executor: str = "local", address: str | None = None,
                   announce=None) -> RenderSummary:
    """Render ``spec`` into ``out_dir/<category>/`` (see the module docstring).

    part: (I, N) renders only the I-th of N deterministic shares of the
    shards; parts may write into one shared folder (the last to finish
    writes the manifest) or into separate ones joined by :func:`merge_parts`.
    executor: ``local`` (``workers`` processes) or ``ray`` (at ``address``).
    announce: callable taking a line to show before work starts.
    """
    dataset_dir = Path(out_dir) / spec.category
    spec = sources.pin_orientation(spec)
    refs, description = sources.list_and_describe(spec)
    if announce is not None:
        announce(description)
    slots = plan_slots(spec, refs)
    mine = part_of(slots, part) if part else slots
    if _prepare(dataset_dir, spec, overwrite):
        return RenderSummary(dataset_dir, 0, 0, [], [], None, None, 0.0, "", up_to_date=True)
    digest = spec.digest()
    done = _read_records(dataset_dir, digest)
    todo = [sl for sl in mine if sl.name not in done]
    skipped = sum(len(sl.items) for sl in mine if sl.name in done)

    start = time.perf_counter()
    stage_times = dict.fromkeys(STAGES, 0.0)
    rendered = rejected_now = 0
    backend_name = ""
    # The workers stop as the last results come in and are waited for after
    # the manifest, so their exit runs beside the closing step.
    runner = make_executor(executor, spec, backend, workers, address) if todo else None
    try:
        if todo:
            flat = [ref for sl in todo for ref in sl.items]
            bar = _progress(len(flat), spec.category, progress, initial=0)
            results = runner.map(flat)
            try:
                for sl in todo:
                    batch = []
                    for _ in sl.items:
                        res = next(results)
                        batch.append(res)
                        for k, v in res.times.items():
                            stage_times[k] = stage_times.get(k, 0.0) + v
                        bar.update(1)
                    t = time.perf_counter()
                    backend_name = runner.backend
                    _finish_slot(dataset_dir, spec, sl, batch, backend_name, runner.gl_renderer)
                    stage_times["write"] += time.perf_counter() - t
                    rendered += sum(r.error is None for r in batch)
                    rejected_now += sum(r.error is not None for r in batch)
            finally:
                bar.close()
                results.close()
        # Re-read for the slots other parts may have finished meanwhile; those
        # already verified or just written here are not hashed again.
        done = _read_records(dataset_dir, digest, verified=set(done) | {sl.name for sl in todo})
        missing = [sl for sl in slots if sl.name not in done]
        seconds = time.perf_counter() - start
        if missing:
            recs = [done[sl.name] for sl in mine if sl.name in done]
            agg = _aggregate(recs)
            return RenderSummary(dataset_dir, rendered, rendered * spec.camera.n_views,
                                 agg["rejected"], agg["flagged"], agg["median_iou"],
                                 agg["median_coverage"], seconds, backend_name or _backend_of(recs),
                                 skipped_models=skipped, complete=False, missing_slots=len(missing),
                                 times=stage_times)
        records = [done[sl.name] for sl in slots]
        manifest = finalize(dataset_dir, records, spec.voxels.resolution,
                            _render_fields(spec, records))
        agreement = manifest["agreement"]
        return RenderSummary(dataset_dir, rendered, rendered * spec.camera.n_views,
                             manifest["rejected"], manifest["flagged"], agreement["median_iou"],
                             agreement["median_coverage"], seconds, manifest["backend"],
                             skipped_models=skipped, times=stage_times)
    finally:
        if runner is not None:
            runner.close()


def _backend_of(records):
    return records[0].get("backend", "") if records else ""


def write_slot(dataset_dir: Path, slot: Slot, samples) -> dict | None:
    """Write a slot's shard of ``samples`` (their shard members) and return
    its manifest entry; with no samples, remove the shard (None)."""
    rel = f"{shards.SHARD_DIR}/{slot.name}"
    if not samples:
        (dataset_dir / rel).unlink(missing_ok=True)
        return None
    digest = shards.write_shard(dataset_dir / rel, samples)
    return {"path": rel, "split": slot.split, "models": len(samples), "sha256": digest}


def _finish_slot(dataset_dir: Path, spec: RenderSpec, slot: Slot, results, backend, gl_renderer):
    """Write a slot's shard (if any model succeeded) and then its record."""
    ok = [r for r in results if r.error is None]
    entry = write_slot(dataset_dir, slot, [r.files for r in ok])
    models = {}
    for r in ok:
        info = {"split": r.split, "shard": slot.name, "iou": r.iou, "coverage": r.coverage,
                "flagged": r.flagged}
        if r.repair is not None:
            info["repair"] = r.repair
        if r.warnings:
            info["warnings"] = r.warnings
        if r.binvox is not None:
            info["binvox"] = r.binvox
        if r.frame is not None:
            info["frame"] = r.frame
        models[r.model_id] = info
    record = {
        "spec_sha256": spec.digest(), "slot": slot.name, "split": slot.split,
        "shard": entry, "models": models, "backend": backend, "gl_renderer": gl_renderer,
        "rejected": [{"model_id": r.model_id, "file": r.file, "reason": r.error}
                     for r in results if r.error is not None],
    }
    atomic_write_bytes(_record_path(dataset_dir, slot.name), shards.encode_json(record))


def _aggregate(records):
    ious, covs, flagged, rejected, binvox = [], [], [], [], []
    for rec in records:
        for mid, info in rec["models"].items():
            ious.extend(info["iou"])
            covs.extend(info["coverage"])
            if info["flagged"]:
                flagged.append(mid)
            if "iou" in info.get("binvox", {}):
                binvox.append(info["binvox"]["iou"])
        rejected.extend(rec["rejected"])
    return {
        "binvox": ({"models": len(binvox), "median_iou": float(np.median(binvox))}
                   if binvox else None),
        "median_iou": float(np.median(ious)) if ious else None,
        "median_coverage": float(np.median(covs)) if covs else None,
        "flagged": sorted(flagged),
        "rejected": sorted(rejected, key=lambda r: r["model_id"]),
    }


def _render_fields(spec: RenderSpec, records) -> dict:
    """What a rendered dataset's manifest holds besides :func:`finalize`'s part."""
    agg = _aggregate(records)
    fields = {
        "category": spec.category,
        "seed": spec.seed,
        "spec": spec.to_dict(),
        "spec_sha256": spec.digest(),
        "backend": _backend_of(records),
        "gl_renderer": next((r["gl_renderer"] for r in records if r.get("gl_renderer")), None),
        "views_per_model": spec.camera.n_views,
        "rejected": agg["rejected"],
        "flagged": agg["flagged"],
        "agreement": {
            "median_iou": agg["median_iou"], "median_coverage": agg["median_coverage"],
            "min_iou": spec.agreement.min_iou, "min_coverage": spec.agreement.min_coverage,
            "definition": "per view, soft IoU sum(min)/sum(max) and coverage sum(min)/sum(mask) "
                          "between the stored mask and the projected stored voxels",
        },
    }
    if agg["binvox"] is not None:
        fields["binvox_agreement"] = agg["binvox"]
    return fields


def finalize(dataset_dir: Path, records, resolution: int, fields: dict) -> dict:
    """The closing step of a dataset, from its finished slot records (all
    slots; each with its ``shard`` entry or None and its ``models``): the
    mean shape of the train shards' voxels (``meanshape.npy``, or none where
    no train sample has voxels), the shards no longer listed removed, and
    the manifest: format, versions, counts, shards, meanshape and models,
    with ``fields`` (spec, category, rejected and flagged inputs, ... of the
    kind of dataset).  Returns the manifest."""
    entries = [rec["shard"] for rec in records if rec["shard"] is not None]
    counts = dict.fromkeys(shards.SPLITS, 0)
    models = {}
    for rec in records:
        for mid, info in rec["models"].items():
            counts[info["split"]] += 1
            models[mid] = info
    mean = MeanShapeAccumulator(resolution)
    for entry in entries:
        if entry["split"] == "train":
            for _, members in shards.iter_members(dataset_dir / entry["path"]):
                if "voxels.npy" in members:
                    mean.add(shards.decode_npy(members["voxels.npy"]))
    meanshape = write_meanshape(dataset_dir, mean) if mean.count else None
    if meanshape is None:
        for old in (MEANSHAPE, "meanshape.obj", "meanshape.png"):
            (dataset_dir / old).unlink(missing_ok=True)
    manifest = {"format": shards.FORMAT, "versions": package_versions(DATA_PACKAGES),
                "counts": counts, "shards": sorted(entries, key=lambda e: e["path"]),
                "meanshape": meanshape, "models": models, **fields}
    # Shards no longer planned (an earlier, larger run) go before the manifest lands.
    listed = {Path(e["path"]).name for e in entries}
    for old in (dataset_dir / shards.SHARD_DIR).glob("*.tar"):
        if old.name not in listed:
            old.unlink()
    shards.write_manifest(dataset_dir, manifest)
    shutil.rmtree(dataset_dir / PARTIAL, ignore_errors=True)
    return manifest


class _Bar(tqdm):
    # No monitor thread: a process with only its main thread can fork its
    # render workers (executors._context).
    monitor_interval = 0


def _progress(total, desc, enabled, initial=0):
    return _Bar(total=total, initial=initial, desc=desc, unit="model", disable=not enabled,
                dynamic_ncols=True, file=sys.stderr)


# ---------------------------------------------------------------- merge

def merge_parts(part_dirs, out_dir, overwrite: bool = False) -> RenderSummary:
    """Join part folders (``render --part I/N`` outputs of one spec) into
    ``out_dir/<category>/`` and finish the dataset.

    Every part folder must hold an unfinished run (its ``.partial`` records)
    of the same spec; shards are copied, never moved, so the parts stay intact.
    """
    start = time.perf_counter()
    specs, records = {}, {}
    for d in map(Path, part_dirs):
        spec_file = d / PARTIAL / "spec.json"
        if not spec_file.is_file():
            hint = " (it is already a finished dataset)" if (d / shards.MANIFEST).is_file() else ""
            raise shards.DatasetError(f"{d}: not a part folder of `s3d-data render --part`{hint}")
        info = json.loads(spec_file.read_text())
        specs[info["spec_sha256"]] = info["spec"]
        for name, rec in _read_records(d, info["spec_sha256"]).items():
            records.setdefault(name, (d, rec))
    if len(specs) != 1:
        raise shards.DatasetError("the part folders come from different specs; merge parts of one run")
    (digest, spec_dict), = specs.items()
    spec = spec_from_dict(spec_dict)
    slots = plan_slots(spec, sources.list_models(spec))
    missing = [sl.name for sl in slots if sl.name not in records]
    if missing:
        raise shards.DatasetError(f"{len(missing)} of {len(slots)} shards are missing from the "
                                  f"parts (first: {missing[0]}); render the missing parts first")
    dataset_dir = Path(out_dir) / spec.category
    if _prepare(dataset_dir, spec, overwrite):
        return RenderSummary(dataset_dir, 0, 0, [], [], None, None, 0.0, "", up_to_date=True)
    final = []
    for sl in slots:
        src_dir, rec = records[sl.name]
        if rec["shard"] is not None and src_dir.resolve() != dataset_dir.resolve():
            atomic_write_bytes(dataset_dir / rec["shard"]["path"],
                               (src_dir / rec["shard"]["path"]).read_bytes())
        final.append(rec)
    manifest = finalize(dataset_dir, final, spec.voxels.resolution, _render_fields(spec, final))
    n = sum(manifest["counts"].values())
    a = manifest["agreement"]
    return RenderSummary(dataset_dir, n, n * spec.camera.n_views, manifest["rejected"],
                         manifest["flagged"], a["median_iou"], a["median_coverage"],
                         time.perf_counter() - start, manifest["backend"])
