"""Find the models of a spec's mesh source: a list of :class:`MeshRef`.

Source kinds (``[source] type``; ``auto`` detects one of the others from the
folder ``path``, as ``s3d-data render --source DIR`` does):

- ``procedural``: generated from (seed, category, index).
- ``shapenet-v2``: a ShapeNetCore v2 root, ``<synset>/<model>/models/model_normalized.obj``.
- ``shapenet-v1``: a ShapeNetCore v1 root, ``<synset>/<model>/model.obj``.
  For both roots the synset folder is the one of the spec's category
  (``taxonomy.json``); model ids are the ShapeNet model hashes.
- ``synset``: one synset folder of either version, ``<model>/...``.
- ``folder``: any folder, searched recursively for meshes (:data:`MESH_EXTENSIONS`);
  a model id is the file's path relative to the folder, without extension,
  made filesystem-safe (``chair/sub/model.obj`` -> ``chair-sub-model``).

A mesh source may have an orientation file (:mod:`s3d_data.orientation`):
``[source] orientation``, else ``orientation.toml`` in the source folder.
:func:`pin_orientation` records which file and its sha256 in the spec; the
scan gives each model it names its entry (``MeshRef.orientation``), which
the loader applies instead of the source kind's default rotation.

See docs/SOURCES.md.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from pathlib import Path, PurePosixPath

from . import procedural
from .files import file_sha256
from .orientation import FILE_NAME as ORIENTATION_FILE
from .orientation import Orientation, OrientationError, read_orientation


class SourceError(ValueError):
    """A source that cannot be used at all (missing, empty, unknown kind):
    reported before any work starts."""


@dataclass(frozen=True)
class MeshRef:
    """One model of a source, before loading."""

    model_id: str
    """Stable id, unique in the dataset, without dots (the shard key)."""
    category: str
    """Category name."""
    source: str
    """Source kind: ``procedural``, ``shapenet-v1``, ``shapenet-v2`` (also for
    a synset folder of that version) or ``folder``; it decides the loader's
    frame conversion."""
    index: int | None = None
    """Index of a procedural model."""
    path: str | None = None
    """File of a model on disk, relative to the source root (POSIX form)."""
    orientation: Orientation | None = None
    """Its entry in the source's orientation file: the rotation the loader
    applies instead of the source kind's default, or why it is left out."""


MESH_EXTENSIONS = (".obj", ".off", ".ply", ".stl", ".glb", ".gltf")
"""File types a plain folder is searched for (case-insensitive)."""

V2_FILE = "models/model_normalized.obj"
V1_FILE = "model.obj"
_LAYOUT_FILE = {"v2": V2_FILE, "v1": V1_FILE}
_SYNSET = re.compile(r"^\d{8}$")
_HASH = re.compile(r"^[0-9a-f]{16,64}$")
_UNSAFE = re.compile(r"[^A-Za-z0-9_-]+")


# ---------------------------------------------------------------- taxonomy

@lru_cache(maxsize=1)
def _taxonomy():
    text = resources.files(__package__).joinpath("taxonomy.json").read_text()
    rows = json.loads(text)["synsets"]
    by_name, names = {}, {}
    for row in rows:
        names[row["synset"]] = row["name"]
        for n in [row["name"], *row.get("aliases", [])]:
            by_name[n.lower()] = row["synset"]
    return by_name, names


def taxonomy() -> dict:
    """{category name: synset id} of the 55 ShapeNetCore synsets (canonical names)."""
    return {name: syn for syn, name in _taxonomy()[1].items()}


def synset_of(category: str) -> str | None:
    """Synset id (8 digits) of a category name, alias or synset id; None if unknown."""
    by_name, names = _taxonomy()
    key = category.strip().lower().replace("-", "_").replace(" ", "_")
    if key in names:
        return key
    return by_name.get(key)


def category_of(synset: str) -> str | None:
    """Canonical category name of a synset id; None if it is not a ShapeNetCore synset."""
    return _taxonomy()[1].get(synset)


def _synset_label(synset: str) -> str:
    name = category_of(synset)
    return f"{synset} ({name})" if name else synset


# ---------------------------------------------------------------- model ids

def safe_id(text: str) -> str:
    """``text`` with every run of characters other than letters, digits, '-'
    and '_' replaced by '_' (no dots: ids are WebDataset keys)."""
    out = _UNSAFE.sub("_", text).strip("_")
    return out or "_"


def folder_model_id(rel: str) -> str:
    """Model id of a file at POSIX path ``rel`` under a folder source:
    the relative path without its extension, folders joined by '-', each
    part made safe (:func:`safe_id`)."""
    p = PurePosixPath(rel)
    return "-".join(safe_id(part) for part in [*p.parent.parts, p.stem])


def _unique_ids(rels):
    """{rel: id} with ids made unique: paths whose ids collide (``a/b-c.obj``
    and ``a-b/c.obj``, ``x.obj`` and ``x.ply``) all get ``-`` and the first 8
    hex digits of the sha256 of their relative path appended."""
    base = {r: folder_model_id(r) for r in rels}
    count = {}
    for mid in base.values():
        count[mid] = count.get(mid, 0) + 1
    out = {}
    for r, mid in base.items():
        if count[mid] > 1:
            mid = f"{mid}-{hashlib.sha256(r.encode()).hexdigest()[:8]}"
        out[r] = mid
    return out


# ---------------------------------------------------------------- detection

def _subdirs(path: Path):
    try:
        with os.scandir(path) as it:
            return sorted(e.name for e in it if e.is_dir(follow_symlinks=False)
                          and not e.name.startswith("."))
    except OSError:
        return []


def _layout(model_dir: Path):
    """'v2', 'v1' or None: which ShapeNetCore layout a model folder has."""
    if (model_dir / V2_FILE).is_file():
        return "v2"
    if (model_dir / V1_FILE).is_file():
        return "v1"
    return None


def _synset_layout(synset_dir: Path, sample=20):
    """Layout of a synset folder from (up to) ``sample`` of its model folders:
    'v2'/'v1' when at least half of them have it, else None."""
    models = _subdirs(synset_dir)[:sample]
    if not models:
        return None
    found = [_layout(synset_dir / m) for m in models]
    for version in ("v2", "v1"):
        if found.count(version) * 2 >= len(found):
            return version
    return None


def _looks_like_synset(root: Path, layout: str) -> bool:
    """Whether a folder whose model folders have ``layout`` is a ShapeNet
    synset folder and not a user's folder of ``<name>/model.obj``: v2's
    ``models/model_normalized.obj`` is taken as proof; for v1 the folder must
    be named like a synset (8 digits) or its sub-folders like model hashes."""
    if layout == "v2" or _SYNSET.match(root.resolve().name):
        return True
    models = _subdirs(root)[:20]
    return bool(models) and sum(bool(_HASH.match(m)) for m in models) * 2 >= len(models)


def _root_layout(root: Path):
    """('v2'|'v1', [synset folders]) when ``root`` is a ShapeNetCore root, else (None, [])."""
    synsets = [d for d in _subdirs(root) if _SYNSET.match(d)]
    for version in ("v2", "v1"):
        if any(_synset_layout(root / s, sample=5) == version for s in synsets):
            return version, synsets
    return None, synsets


@dataclass
class _Scan:
    kind: str          # shapenet-v1, shapenet-v2, synset, folder, procedural
    layout: str | None  # v1/v2 for ShapeNet kinds
    root: Path | None
    synset: str | None
    refs: list         # every model, sorted by id (before count)
    extra: str = ""
    orientation: str = ""  # describe()'s words on the orientation file


def _resolve_root(spec) -> Path:
    if not spec.source.path:
        raise SourceError(f"[source] type = {spec.source.type!r} needs a path "
                          "(a folder of meshes; or pass --source DIR)")
    root = Path(spec.source.path).expanduser()
    if not root.exists():
        raise SourceError(f"source folder {root} does not exist")
    if not root.is_dir():
        raise SourceError(f"source {root} is not a folder")
    return root


def _shapenet_refs(spec, root: Path, synset_dir: Path, layout: str, prefix: str):
    source = f"shapenet-{layout}"
    refs = []
    seen = {}
    for m in _subdirs(synset_dir):
        mid = safe_id(m)
        if mid in seen:
            mid = f"{mid}-{hashlib.sha256(m.encode()).hexdigest()[:8]}"
        seen[mid] = m
        rel = f"{prefix}{m}/{_LAYOUT_FILE[layout]}"
        refs.append(MeshRef(mid, spec.category, source, None, rel))
    return sorted(refs, key=lambda r: r.model_id)


def _folder_refs(spec, root: Path):
    rels = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        for name in sorted(filenames):
            if name.startswith(".") or not name.lower().endswith(MESH_EXTENSIONS):
                continue
            rel = Path(dirpath, name).relative_to(root).as_posix()
            rels.append(rel)
    ids = _unique_ids(rels)
    refs = [MeshRef(ids[r], spec.category, "folder", None, r) for r in rels]
    return sorted(refs, key=lambda r: r.model_id)


def _want_synset(spec, what: str) -> str:
    syn = synset_of(spec.category)
    if syn is None:
        raise SourceError(
            f"category {spec.category!r} has no ShapeNetCore synset, so the {what} cannot be "
            f"used; known categories: {', '.join(sorted(taxonomy()))}")
    return syn


def _scan(spec) -> _Scan:
    scan = _scan_source(spec)
    _apply_orientation(spec, scan)
    return scan


def _scan_source(spec) -> _Scan:
    src = spec.source
    if src.type == "procedural":
        if spec.category not in procedural.categories():
            raise SourceError(f"no procedural generator for category {spec.category!r}; "
                              f"available: {', '.join(procedural.categories())}")
        refs = [MeshRef(procedural.model_id(spec.category, i), spec.category, "procedural", i)
                for i in range(src.count)]
        return _Scan("procedural", None, None, None, refs)
    if src.type not in ("auto", "shapenet-v1", "shapenet-v2", "synset", "folder"):
        raise SourceError(f"unsupported source type {src.type!r}")

    root = _resolve_root(spec)
    kind = src.type
    layout = None
    if kind in ("auto", "shapenet-v1", "shapenet-v2"):
        layout, synsets = _root_layout(root)
        wanted = {"shapenet-v1": "v1", "shapenet-v2": "v2"}.get(kind)
        if layout and (wanted is None or layout == wanted):
            kind = f"shapenet-{layout}"
        else:
            single = _synset_layout(root)
            if single and wanted is None and not _looks_like_synset(root, single):
                single = None
            if single and (wanted is None or single == wanted):
                kind, layout = "synset", single
            elif wanted:
                raise SourceError(
                    f"{root} is not a ShapeNetCore {wanted} root or synset folder (expected "
                    f"<synset>/<model>/{_LAYOUT_FILE[wanted]}); use type = \"auto\" or \"folder\"")
            else:
                kind = "folder"
    elif kind == "synset":
        layout = _synset_layout(root)
        if layout is None:
            raise SourceError(f"{root} is not a ShapeNetCore synset folder (expected "
                              f"<model>/{V2_FILE} or <model>/{V1_FILE})")

    if kind.startswith("shapenet-"):
        syn = _want_synset(spec, "ShapeNetCore root")
        if syn not in synsets:
            have = ", ".join(_synset_label(s) for s in synsets) or "none"
            raise SourceError(f"ShapeNetCore {layout} root {root} has no synset folder {syn} "
                              f"(category {spec.category}); it holds: {have}")
        refs = _shapenet_refs(spec, root, root / syn, layout, f"{syn}/")
        if not refs:
            raise SourceError(f"synset folder {root / syn} holds no models")
        return _Scan(kind, layout, root, syn, refs)
    if kind == "synset":
        syn = root.resolve().name if _SYNSET.match(root.resolve().name) else None
        want = synset_of(spec.category)
        if syn and category_of(syn) and want and want != syn:
            raise SourceError(
                f"{root} is synset {_synset_label(syn)}, but the spec's category is "
                f"{spec.category} ({want}); use the spec of that category")
        refs = _shapenet_refs(spec, root, root, layout, "")
        return _Scan(kind, layout, root, syn, refs)
    refs = _folder_refs(spec, root)
    if not refs:
        raise SourceError(f"no meshes ({', '.join(e[1:] for e in MESH_EXTENSIONS)}) "
                          f"found under {root}")
    exts = {}
    for r in refs:
        e = PurePosixPath(r.path).suffix.lower()
        exts[e] = exts.get(e, 0) + 1
    extra = ", ".join(f"{n} {e[1:]}" for e, n in sorted(exts.items()))
    return _Scan("folder", None, root, None, refs, extra)


# ---------------------------------------------------------------- orientation

def orientation_path(spec) -> Path | None:
    """The orientation file of ``spec``'s mesh source, or None: ``[source]
    orientation`` (``"none"``: no file), else ``orientation.toml`` in the
    source folder where there is one.  Raises :class:`SourceError` for a
    named file that is missing, or one named for a procedural source."""
    name = spec.source.orientation
    if spec.source.type == "procedural":
        if name not in ("", "none"):
            raise SourceError(f"[source] orientation = {name!r}: an orientation file is for "
                              "mesh sources; procedural models are made in the object frame")
        return None
    if name == "none":
        return None
    if name:
        path = Path(name).expanduser()
        if not path.is_file():
            raise SourceError(f"orientation file {path} does not exist or is not a file")
        return path
    beside = Path(spec.source.path).expanduser() / ORIENTATION_FILE if spec.source.path else None
    return beside if beside is not None and beside.is_file() else None


def pin_orientation(spec):
    """``spec`` with ``[source] orientation`` and ``orientation_sha256`` set to
    the file its run uses (none: unchanged); a file whose sha256 differs from
    one the spec gives raises :class:`SourceError`."""
    path = orientation_path(spec)
    if path is None:
        return spec
    digest = file_sha256(path)
    pinned = spec.source.orientation_sha256
    if pinned and pinned != digest:
        raise SourceError(f"orientation file {path} has sha256 {digest[:12]}..., the spec "
                          f"pins {pinned[:12]}...: it was edited since")
    return dataclasses.replace(spec, source=dataclasses.replace(
        spec.source, orientation=str(path), orientation_sha256=digest))


def _apply_orientation(spec, scan: _Scan) -> None:
    """Give the scan's refs their orientation file entries (in place)."""
    path = orientation_path(spec)
    if path is None:
        return
    if spec.source.orientation_sha256:
        pin_orientation(spec)  # raises for an edited file
    try:
        entries = read_orientation(path)
    except OrientationError as e:
        raise SourceError(str(e)) from None
    ids = {r.model_id for r in scan.refs}
    unknown = sorted(set(entries) - ids)
    if unknown:
        more = f" and {len(unknown) - 5} more" if len(unknown) > 5 else ""
        raise SourceError(f"{path}: [models.{unknown[0]}]: no such model in the source "
                          f"({', '.join(unknown[:5])}{more} unknown; ids as the source names "
                          "them, e.g. " + ", ".join(sorted(ids)[:3]) + ")")
    scan.refs = [dataclasses.replace(r, orientation=entries[r.model_id])
                 if r.model_id in entries else r for r in scan.refs]
    skipped = sum(e.skip is not None for e in entries.values())
    scan.orientation = (f"; orientation file {path}: {len(entries)} of {len(ids)} models"
                        + (f" ({skipped} left out)" if skipped else ""))


def list_models(spec):
    """MeshRefs of ``spec``'s source, sorted by model id, at most
    ``spec.source.count``; raises :class:`SourceError`."""
    return _scan(spec).refs[: spec.source.count]


def list_and_describe(spec):
    """(:func:`list_models`, :func:`describe`) of ``spec`` from one scan of the source."""
    scan = _scan(spec)
    return scan.refs[: spec.source.count], describe(spec, scan)


def describe(spec, scan=None) -> str:
    """One line saying which kind of source ``spec`` reads and how many
    models it takes, e.g. ``ShapeNetCore v2 root /data/ShapeNetCore.v2,
    synset 03797390 (mug): 214 models``.  Raises :class:`SourceError`."""
    scan = scan or _scan(spec)
    total = len(scan.refs)
    n = min(total, spec.source.count)
    take = f"{total} models" if n == total else f"{total} models, taking the first {n} by id"
    if scan.kind == "procedural":
        return f"procedural {spec.category} generator (seed {spec.seed}): {n} models"
    if scan.kind.startswith("shapenet-"):
        return (f"ShapeNetCore {scan.layout} root {scan.root}, synset "
                f"{_synset_label(scan.synset)}: {take}{scan.orientation}")
    if scan.kind == "synset":
        what = f" {_synset_label(scan.synset)}" if scan.synset else ""
        return (f"ShapeNetCore {scan.layout} synset folder{what} {scan.root}: "
                f"{take}{scan.orientation}")
    return f"folder of meshes {scan.root} ({scan.extra}): {take}{scan.orientation}"
