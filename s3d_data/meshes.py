"""Load a :class:`~s3d_data.sources.MeshRef` into one trimesh, turned into
the object frame's orientation (:mod:`s3d_data.frame`, which also centres
and scales it).

Mesh files (ShapeNet and plain folders, see docs/SOURCES.md) go through:

1. a containment check (the file must lie inside the source tree, also after
   following links) and a format check of the raw bytes that names what is
   wrong with an empty, truncated, NaN-filled or non-mesh file;
2. trimesh's loader with a resolver that serves material libraries, textures
   and buffers only from inside the source tree (a ``../`` or absolute path
   pointing elsewhere is never read: a warning, or a rejection when the
   geometry itself is out there);
3. scene flattening: every mesh instance with its transform, merged into one
   mesh; textures (packed into one atlas when there are several), material,
   vertex and face colours are kept; parts without any colour get the
   model's colour, drawn from (seed, model id);
4. the model's rotation into the object frame: its orientation file entry
   where the source has one, else the source kind's default (ShapeNet v1 ->
   v2 frame; others unchanged);
5. zero-volume checks, then :func:`s3d_data.repair.repair` when the spec
   enables it.

Anything that makes a model unusable raises :class:`MeshError` with a
one-line reason.
"""

from __future__ import annotations

import colorsys
import io
import json
import logging
import re
import struct
import time
from pathlib import Path, PurePosixPath

import numpy as np
import trimesh
from PIL import Image

from . import procedural
from .cameras import stable_hash
from .frame import FRAMES, frame_rotation
from .repair import repair


class MeshError(ValueError):
    """A model that cannot be made: rejected with ``file`` and a one-line reason."""

    def __init__(self, reason: str, file: str | None = None):
        super().__init__(reason)
        self.reason = reason
        self.file = file


# ---------------------------------------------------------------- colours

def model_color(seed: int, model_id: str) -> np.ndarray:
    """(4,) uint8 RGBA colour of a model without colours of its own, drawn
    from (seed, model id) alone: moderate saturation and value, any hue."""
    rng = np.random.default_rng([int(seed), stable_hash("colour:" + model_id)])
    h, s, v = rng.uniform(), rng.uniform(0.35, 0.7), rng.uniform(0.55, 0.9)
    rgb = colorsys.hsv_to_rgb(h, s, v)
    return np.array([*(round(c * 255) for c in rgb), 255], dtype=np.uint8)


# ---------------------------------------------------------------- entry point

def load(ref, spec):
    """The mesh of ``ref`` in the object frame's orientation (y up; not yet
    centred or scaled: see :func:`s3d_data.frame.normalize`), and a JSON-able info dict.

    Procedural models are generated from (seed, category, index).  The info
    dict goes into the sample's ``meta.json``; its optional ``repair`` (what
    clean-up changed) and ``warnings`` (list of str) also into the manifest.
    Raises :class:`MeshError` for a model that cannot be made.
    """
    if ref.source == "procedural":
        mesh, params = procedural.generate(ref.category, spec.seed, ref.index)
        return mesh, {"source": "procedural", "params": params}
    if ref.orientation is not None and ref.orientation.skip is not None:
        raise MeshError(f"left out by the orientation file: {ref.orientation.skip}", ref.path)
    if ref.source in FRAMES:
        try:
            return load_file(ref, spec)
        except MeshError:
            raise
        except Exception as e:  # one bad model must not end the run
            raise MeshError(f"could not load: {_one_line(e)}", ref.path) from None
    raise ValueError(f"{ref.model_id}: unsupported source {ref.source!r}")


def load_file(ref, spec):
    """:func:`load` for a model stored in a file under ``spec.source.path``."""
    rel = ref.path
    root = Path(spec.source.path)
    path = safe_path(root, rel)
    ext = PurePosixPath(rel).suffix.lower()
    try:
        data = path.read_bytes()
    except OSError as e:
        raise MeshError(f"cannot read file ({e.strerror or e})", rel) from None
    check_bytes(data, ext, rel)
    resolver = TreeResolver(root, path.parent)
    parts, dropped, bad_names, bad_images = _read_parts(data, ext, rel, resolver)
    color = model_color(spec.seed, ref.model_id)
    tex_names, tex_warnings = _texture_warnings(parts, resolver, skip=bad_names)
    warnings = resolver.warnings(skip=tex_names) + tex_warnings + bad_images
    mesh, visual = merge_parts(parts, color)
    rotation, origin = model_rotation(ref)
    if not np.allclose(rotation, np.eye(3)):
        T = np.eye(4)
        T[:3, :3] = rotation
        mesh.apply_transform(T)
    check_volume(mesh, rel)

    info = {
        "source": ref.source, "file": rel, "format": ext[1:],
        "parts": len(parts), "visual": visual,
        "frame": {"rotation": rotation.tolist(), "from": origin,
                  "note": "x_source = rotation @ x_file"},
    }
    if dropped:
        info["dropped_geometry"] = dropped
    if spec.repair.enabled:
        mesh = _repaired(mesh, spec.repair.merge_tolerance, rel, info)
    info["vertices"], info["faces"] = int(len(mesh.vertices)), int(len(mesh.faces))
    binvox = find_binvox(root, rel) if ref.source.startswith("shapenet") else None
    if binvox:
        info["binvox"] = binvox
    if warnings:
        info["warnings"] = warnings
    return mesh, info


def model_rotation(ref):
    """((3, 3) rotation from the file of ``ref`` into the object frame,
    where it comes from): its orientation file entry, else the source
    kind's default (:data:`s3d_data.frame.FRAMES`)."""
    if ref.orientation is not None:
        return ref.orientation.matrix(), f"orientation file {ref.orientation.origin}"
    return frame_rotation(ref.source), FRAMES[ref.source][1]


def _read_parts(data: bytes, ext: str, rel: str, resolver):
    """(mesh parts, dropped point/line geometries, names and warnings of
    unreadable images) of a file's scene; MeshError for what cannot be read."""
    log = logging.getLogger("trimesh")
    level = log.level
    log.setLevel(logging.ERROR)
    try:
        scene = trimesh.load_scene(io.BytesIO(data), file_type=ext[1:], resolver=resolver,
                                   process=False)
        bad_names, bad_images = _drop_unreadable_images(scene.geometry.values())
        parts, dropped = _scene_parts(scene)
    except MeshError:
        raise
    except MemoryError:
        raise MeshError(f"out of memory reading the {ext[1:].upper()} file", rel) from None
    except Exception as e:  # loaders fail in every way
        why = resolver.blocking_reason()
        reason = why or f"cannot read {ext[1:].upper()} file: {_one_line(e)}"
        raise MeshError(reason, rel) from None
    finally:
        log.setLevel(level)
    if not parts:
        what = f" ({dropped} point/line geometries only)" if dropped else ""
        raise MeshError(f"no triangle faces{what}", rel)
    n_bad = 0
    for p in parts:
        used = np.unique(p.faces)
        n_bad += int((~np.isfinite(p.vertices[used]).all(axis=1)).sum())
    if n_bad:
        raise MeshError(f"{n_bad} vertices have NaN or infinite coordinates", rel)
    return parts, dropped, bad_names, bad_images


def _repaired(mesh, merge_tolerance: float, rel: str, info: dict):
    """:func:`s3d_data.repair.repair` of a loaded mesh; its record and
    seconds go into ``info``."""
    t = time.perf_counter()
    try:
        mesh, record = repair(mesh, merge_tolerance)
    except Exception as e:
        raise MeshError(f"repair failed: {_one_line(e)}", rel) from None
    info["repair"] = record
    # Seconds the repair took; the pipeline pops it into its stage timings.
    info["repair_seconds"] = time.perf_counter() - t
    if not len(mesh.faces):
        raise MeshError("no faces left after repair (all degenerate or duplicate)", rel)
    check_volume(mesh, rel)
    return mesh


# ---------------------------------------------------------------- containment

def _inside(path: Path, root: Path) -> bool:
    try:
        return path.is_relative_to(root)
    except AttributeError:  # Python < 3.9
        return str(path).startswith(str(root) + "/") or path == root


def safe_path(root: Path, rel: str) -> Path:
    """``root / rel`` after checking it exists and lies inside ``root`` (links
    followed); raises :class:`MeshError`."""
    root_r = Path(root).resolve()
    path = Path(root) / rel
    try:
        real = path.resolve()
    except (OSError, RuntimeError) as e:
        raise MeshError(f"cannot resolve path ({e})", rel) from None
    if not _inside(real, root_r):
        raise MeshError(f"file points outside the source tree (to {real}); not read", rel)
    if not real.exists():
        raise MeshError("file not found", rel)
    if not real.is_file():
        raise MeshError("not a regular file", rel)
    return real


class TreeResolver(trimesh.resolvers.Resolver):
    """Serves assets (material libraries, textures, glTF buffers) from inside
    the source tree only, and records what it refused or could not find.

    A name is looked up relative to the mesh's folder; Windows separators
    are read as '/'.  A name that leads outside the tree (``../``, an
    absolute path, a link) is not read; the file of the same name beside
    the mesh is served instead where there is one.
    """

    def __init__(self, root: Path, base: Path):
        self.root = Path(root).resolve()
        self.base = Path(base).resolve()
        self.file_name = None
        self.events = []  # (kind, name, detail)
        self.texts = {}   # served .mtl texts, by name

    def _lookup(self, name: str):
        raw = str(name).strip().strip('"')
        clean = raw.replace("\\", "/")
        if re.match(r"^[A-Za-z]:/", clean) or "://" in clean:
            target = None  # a Windows drive path or a URL: never here
        else:
            target = (self.base / clean).resolve()
        if target is not None and _inside(target, self.root):
            if target.is_file():
                return target, None
            kind = "missing"
        else:
            kind = "outside"
        alt = (self.base / PurePosixPath(clean).name).resolve()
        if PurePosixPath(clean).name and _inside(alt, self.root) and alt.is_file():
            return alt, kind
        return None, kind

    def get(self, name):
        path, problem = self._lookup(name)
        if path is None:
            self.events.append((problem, str(name).strip(), None))
            raise FileNotFoundError(name)
        if problem == "outside":
            self.events.append(("redirected", str(name).strip(), path.relative_to(self.root).as_posix()))
        data = path.read_bytes()
        if path.suffix.lower() == ".mtl":
            self.texts[str(name).strip()] = data.decode("utf-8", errors="replace")
        return data

    def __getitem__(self, key):
        return self.get(key)

    def __contains__(self, key):
        return self._lookup(key)[0] is not None

    def keys(self):
        return []

    def write(self, name, data):
        raise PermissionError("the source tree is read-only")

    def namespaced(self, namespace):
        sub = TreeResolver(self.root, self.base)
        sub.base = (self.base / namespace).resolve()
        sub.events, sub.texts = self.events, self.texts
        return sub

    def warnings(self, skip=()):
        """One line per refused, missing or redirected asset (not those named in ``skip``)."""
        out = []
        for kind, name, detail in self.events:
            if name in skip and kind == "missing":
                continue
            what = "material library" if name.lower().endswith(".mtl") else "file"
            if kind == "missing":
                out.append(f"{what} '{name}' not found")
            elif kind == "outside":
                out.append(f"{what} '{name}' points outside the source tree; not read")
            elif kind == "redirected":
                out.append(f"{what} '{name}' points outside the source tree; "
                           f"read '{detail}' instead")
        return list(dict.fromkeys(out))

    def blocking_reason(self):
        """A reason for a failed load caused by an asset we refused or missed."""
        bad = [(k, n) for k, n, _ in self.events if k in ("missing", "outside")]
        if not bad:
            return None
        kind, name = bad[0]
        if kind == "outside":
            return f"'{name}' points outside the source tree; not read"
        return f"'{name}' not found"


# ---------------------------------------------------------------- byte checks

def _one_line(e) -> str:
    text = " ".join(str(e).split()) or type(e).__name__
    text = f"{type(e).__name__}: {text}" if not isinstance(e, (ValueError,)) else text
    return text[:200]


def check_bytes(data: bytes, ext: str, rel: str | None = None) -> None:
    """Raise :class:`MeshError` for a file whose bytes are not a plausible,
    complete mesh of type ``ext`` (empty, binary junk in a text format,
    truncated, wrong magic, NaN coordinates)."""
    if not data:
        raise MeshError("empty file (0 bytes)", rel)
    checks = {".obj": _check_obj, ".off": _check_off, ".ply": _check_ply,
              ".stl": _check_stl, ".glb": _check_glb, ".gltf": _check_gltf}
    if ext in checks:
        checks[ext](data, rel)


def _text(data: bytes, fmt: str, rel):
    if b"\x00" in data[:65536]:
        raise MeshError(f"binary data, not a text {fmt} file", rel)
    text = data.decode("utf-8", errors="replace")
    head = text[:4096]
    if head.count("\ufffd") > len(head) // 20 + 1:
        raise MeshError(f"not a text {fmt} file (undecodable bytes)", rel)
    return text


def _check_obj(data: bytes, rel):
    text = _text(data, "OBJ", rel)
    lines = text.splitlines()
    ends_clean = text.endswith(("\n", "\r"))
    nv = nf = nonfinite = 0
    header_v = header_f = None
    max_ref = 0
    last = len(lines) - 1
    while last >= 0 and not lines[last].strip():
        last -= 1
    bad = None
    for i, line in enumerate(lines):
        s = line.strip()
        if not s:
            continue
        c = s[0]
        if c == "#":
            m = re.match(r"#\s*(Vertices|Faces)\s*:\s*(\d+)\s*$", s)
            if m:
                if m.group(1) == "Vertices":
                    header_v = int(m.group(2))
                else:
                    header_f = int(m.group(2))
            continue
        if c == "v" and (s.startswith("v ") or s.startswith("v\t")):
            parts = s.split()
            try:
                xyz = [float(x) for x in parts[1:4]]
            except ValueError:
                xyz = []
            if len(xyz) < 3:
                bad = bad or (i, s)
                continue
            nv += 1
            if not all(np.isfinite(xyz)):
                nonfinite += 1
        elif c == "f" and (s.startswith("f ") or s.startswith("f\t")):
            parts = s.split()[1:]
            try:
                idx = [int(p.split("/")[0]) for p in parts]
            except ValueError:
                idx = []
            if len(idx) < 3 or 0 in idx:
                bad = bad or (i, s)
                continue
            for k in idx:
                if k < 0:
                    if -k > nv:
                        raise MeshError(f"line {i + 1}: face refers to vertex {k} but only "
                                        f"{nv} vertices precede it", rel)
                elif k > max_ref:
                    max_ref = k
            nf += 1
    if bad is not None:
        i, s = bad
        if i == last and not ends_clean:
            raise MeshError(f"truncated: the last line is incomplete ({s[:40]!r})", rel)
        raise MeshError(f"line {i + 1}: malformed record {s[:40]!r}", rel)
    if header_f is not None and nf < header_f or header_v is not None and nv < header_v:
        raise MeshError(f"truncated: the header announces {header_v} vertices and {header_f} "
                        f"faces, the file holds {nv} and {nf}", rel)
    if max_ref > nv:
        raise MeshError(f"face refers to vertex {max_ref} but the file has {nv} vertices "
                        "(truncated or corrupt)", rel)
    if nonfinite:
        raise MeshError(f"{nonfinite} vertices have NaN or infinite coordinates", rel)
    if nv == 0 and nf == 0:
        raise MeshError("not an OBJ mesh (no 'v' or 'f' records)", rel)
    if nf == 0:
        raise MeshError(f"no faces ({nv} vertices, no 'f' records)", rel)


def _numbers(line):
    out = []
    for w in line.split():
        try:
            out.append(float(w))
        except ValueError:
            break
    return out


def _check_off(data: bytes, rel):
    text = _text(data, "OFF", rel)
    lines = [ln.split("#", 1)[0].strip() for ln in text.splitlines()]
    lines = [ln for ln in lines if ln]
    if not lines or not re.match(r"^[A-Z0-9]*OFF", lines[0]):
        raise MeshError("not an OFF file (no 'OFF' header)", rel)
    rest = re.sub(r"^[A-Z0-9]*OFF", "", lines[0]).strip()
    body = lines[1:]
    if not rest:
        if not body:
            raise MeshError("truncated: no element counts after 'OFF'", rel)
        rest, body = body[0], body[1:]
    counts = _numbers(rest)
    if len(counts) < 2 or any(c < 0 or c != int(c) for c in counts[:2]):
        raise MeshError(f"bad OFF counts line {rest[:40]!r}", rel)
    nv, nf = int(counts[0]), int(counts[1])
    if len(body) < nv + nf:
        raise MeshError(f"truncated: the header announces {nv} vertices and {nf} faces, "
                        f"the file has {len(body)} data lines", rel)
    verts = [_numbers(ln)[:3] for ln in body[:nv]]
    if any(len(v) < 3 for v in verts):
        raise MeshError("malformed OFF vertex line", rel)
    v = np.array(verts, dtype=np.float64).reshape(-1, 3)
    if not np.isfinite(v).all():
        raise MeshError(f"{int((~np.isfinite(v).all(axis=1)).sum())} vertices have NaN or "
                        "infinite coordinates", rel)
    for ln in body[nv:nv + nf]:
        nums = _numbers(ln)
        if not nums or len(nums) < int(nums[0]) + 1 or any(
                k < 0 or k >= nv for k in nums[1:int(nums[0]) + 1]):
            raise MeshError(f"malformed OFF face line {ln[:40]!r}", rel)
    if nf == 0:
        raise MeshError(f"no faces ({nv} vertices)", rel)


_PLY_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2,
              "int16": 2, "uint16": 2, "int": 4, "uint": 4, "int32": 4, "uint32": 4,
              "float": 4, "float32": 4, "double": 8, "float64": 8}


def _check_ply(data: bytes, rel):
    if not data.startswith(b"ply"):
        raise MeshError("not a PLY file (no 'ply' header)", rel)
    end = data.find(b"end_header")
    if end < 0:
        raise MeshError("truncated or corrupt PLY: no 'end_header'", rel)
    nl = data.find(b"\n", end)
    body = data[nl + 1:] if nl >= 0 else b""
    header = data[:end].decode("ascii", errors="replace").splitlines()
    fmt = None
    elements = []  # [name, count, fixed_bytes, [list (count_size, item_size)]]
    for line in header:
        w = line.split()
        if not w:
            continue
        if w[0] == "format" and len(w) > 1:
            fmt = w[1]
        elif w[0] == "element" and len(w) >= 3:
            try:
                elements.append([w[1], int(w[2]), 0, []])
            except ValueError:
                raise MeshError(f"bad PLY header line {line.strip()!r}", rel) from None
        elif w[0] == "property" and elements:
            if len(w) >= 5 and w[1] == "list":
                if w[2] not in _PLY_SIZES or w[3] not in _PLY_SIZES:
                    raise MeshError(f"bad PLY property {line.strip()!r}", rel)
                elements[-1][3].append((_PLY_SIZES[w[2]], _PLY_SIZES[w[3]]))
            elif len(w) >= 3 and w[1] in _PLY_SIZES:
                elements[-1][2] += _PLY_SIZES[w[1]]
            else:
                raise MeshError(f"bad PLY property {line.strip()!r}", rel)
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise MeshError(f"bad PLY format {fmt!r}", rel)
    counts = {e[0]: e[1] for e in elements}
    if counts.get("vertex", 0) == 0:
        raise MeshError("PLY declares no vertices", rel)
    if counts.get("face", 0) == 0:
        raise MeshError(f"no faces (PLY with {counts['vertex']} vertices only: a point cloud)", rel)
    if fmt == "ascii":
        rows = sum(1 for ln in body.splitlines() if ln.strip())
        need = sum(e[1] for e in elements)
        if rows < need:
            raise MeshError(f"truncated: the header announces {need} rows, the file has {rows}", rel)
    else:
        # Lists hold at least 3 items (a triangle) per face.
        need = sum(e[1] * (e[2] + sum(c + 3 * s for c, s in e[3])) for e in elements)
        if len(body) < need:
            raise MeshError(f"truncated: the header announces {counts['vertex']} vertices and "
                            f"{counts['face']} faces (at least {need} bytes), the file has "
                            f"{len(body)}", rel)


def _check_stl(data: bytes, rel):
    n = len(data)
    if n >= 84:
        (tris,) = struct.unpack("<I", data[80:84])
        if 84 + 50 * tris == n:
            if tris == 0:
                raise MeshError("STL with no triangles", rel)
            v = np.frombuffer(data, dtype=np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)),
                                                     ("a", "<u2")]), offset=84)
            bad = int((~np.isfinite(v["v"]).all(axis=(1, 2))).sum())
            if bad:
                raise MeshError(f"{bad} triangles have NaN or infinite coordinates", rel)
            return
    if data[:5].lower() == b"solid" and b"\x00" not in data[:4096]:
        tail = data[-256:].lower()
        if b"endsolid" not in tail:
            raise MeshError("truncated: ASCII STL without 'endsolid'", rel)
        if b"facet" not in data[:65536].lower():
            raise MeshError("ASCII STL without facets", rel)
        return
    if n >= 84:
        (tris,) = struct.unpack("<I", data[80:84])
        if 84 + 50 * tris > n and 84 + 50 * tris < 100 * n:
            raise MeshError(f"truncated: binary STL header announces {tris} triangles "
                            f"({84 + 50 * tris} bytes), the file has {n}", rel)
    raise MeshError("not an STL file (neither ASCII 'solid' nor a binary STL of matching size)",
                    rel)


def _check_glb(data: bytes, rel):
    if len(data) < 12 or data[:4] != b"glTF":
        raise MeshError("not a GLB file (no 'glTF' magic)", rel)
    version, length = struct.unpack("<II", data[4:12])
    if version != 2:
        raise MeshError(f"GLB version {version}; only glTF 2 is read", rel)
    if length > len(data):
        raise MeshError(f"truncated: GLB header announces {length} bytes, the file has "
                        f"{len(data)}", rel)


def _check_gltf(data: bytes, rel):
    try:
        doc = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise MeshError(f"not a glTF file (invalid JSON: {_one_line(e)})", rel) from None
    if not isinstance(doc, dict) or "asset" not in doc:
        raise MeshError("not a glTF file (no 'asset')", rel)


# ---------------------------------------------------------------- scenes

def _scene_parts(scene):
    """Every Trimesh instance of ``scene`` with its transform applied, in
    node-name order; and how many non-mesh (or faceless) geometries there were."""
    parts, dropped = [], 0
    graph = scene.graph
    for node in sorted(graph.nodes_geometry):
        transform, name = graph[node]
        geom = scene.geometry.get(name)
        if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
            dropped += 1
            continue
        g = geom.copy()
        if not np.allclose(transform, np.eye(4)):
            g.apply_transform(transform)
        g.metadata["name"] = name
        parts.append(g)
    return parts, dropped


def _material_image(material):
    for attr in ("image", "baseColorTexture"):
        img = getattr(material, attr, None)
        if img is not None:
            return img
    return None


def _texture_warnings(parts, resolver, skip=()):
    """(texture names, warnings) for materials whose declared texture was not loaded."""
    declared = {}
    for text in resolver.texts.values():
        current = None
        for line in text.splitlines():
            w = line.strip().split(None, 1)
            if len(w) == 2 and w[0].lower() == "newmtl":
                current = w[1].strip()
            elif len(w) == 2 and w[0].lower() == "map_kd" and current is not None:
                declared[current] = w[1].strip()
    out, names = [], set()
    for p in parts:
        mat = getattr(p.visual, "material", None)
        name = getattr(mat, "name", None)
        if name in declared and _material_image(mat) is None and declared[name] not in skip:
            names.add(declared[name])
            out.append(f"texture '{declared[name]}' of material '{name}' not loaded; "
                       "rendered with the material colour")
    return names, list(dict.fromkeys(out))


def _drop_unreadable_images(geometries):
    """Decode every texture now (PIL opens lazily); one that fails to decode
    is dropped with a warning, so the part falls back to its material colour."""
    out, names = [], set()
    for p in geometries:
        mat = getattr(p.visual, "material", None)
        for attr in ("image", "baseColorTexture"):
            img = getattr(mat, attr, None)
            if img is None:
                continue
            try:
                img.load()
            except Exception as e:
                name = getattr(img, "info", {}).get("file_path") or getattr(mat, "name", None)
                names.add(name)
                out.append(f"texture '{name}' unreadable ({_one_line(e)}); "
                           "rendered with the material colour")
                setattr(mat, attr, None)
    return names, list(dict.fromkeys(out))


MAX_TEXTURE = 1024
"""Textures are downscaled to at most this many pixels a side (renders are
256 pixels)."""


def _usable_texture(part):
    """RGB PIL image of a textured part, or None (no UVs, no image, unreadable
    or a uniform image, which is just a colour)."""
    v = part.visual
    if getattr(v, "kind", None) != "texture" or v.uv is None or len(v.uv) != len(part.vertices):
        return None
    img = _material_image(v.material)
    if img is None:
        return None
    try:
        img = img.convert("RGB")
    except Exception:
        return None
    if all(e[0] == e[1] for e in img.getextrema()):
        return None
    if max(img.size) > MAX_TEXTURE:
        f = MAX_TEXTURE / max(img.size)
        img = img.resize((max(1, round(img.size[0] * f)), max(1, round(img.size[1] * f))),
                         Image.LANCZOS)
    return img


_DEFAULT_GREY = (100, 102)  # trimesh's fill-in material colours


def _part_color(part):
    """('vertex'|'face', colours) of an untextured part, or None when it has
    no colour of its own (alpha forced to 255)."""
    v = part.visual
    kind = getattr(v, "kind", None)
    if kind == "vertex":
        c = np.array(v.vertex_colors, dtype=np.uint8, copy=True)
        c[:, 3] = 255
        return "vertex", c
    if kind == "face":
        c = np.array(v.face_colors, dtype=np.uint8, copy=True)
        c[:, 3] = 255
        return "face", c
    if kind == "texture":
        mat = v.material
        img = _material_image(mat)
        if img is not None:
            try:
                ext = img.convert("RGB").getextrema()
                if all(e[0] == e[1] for e in ext):  # a uniform image: its colour
                    rgb = [e[0] for e in ext]
                    if getattr(mat, "name", None) or rgb[0] not in _DEFAULT_GREY or len(set(rgb)) > 1:
                        return "face", np.tile([*rgb, 255], (len(part.faces), 1)).astype(np.uint8)
                    return None
            except Exception:
                pass
        main = getattr(mat, "main_color", None)
        if main is None or (getattr(mat, "name", None) is None
                            and tuple(np.asarray(main)[:3]) in ((100,) * 3, (102,) * 3)):
            return None
        c = np.asarray(main, dtype=np.uint8)[:4].copy()
        if len(c) == 3:
            c = np.append(c, 255)
        c[3] = 255
        return "face", np.tile(c, (len(part.faces), 1))
    return None


def merge_parts(parts, color):
    """One mesh from ``parts`` keeping textures and colours; parts with no
    colour of their own get ``color`` ((4,) uint8).  Returns (mesh, kind):
    kind is ``texture``, ``vertex colours``, ``face colours`` or ``model colour``."""
    textures = [_usable_texture(p) for p in parts]
    colors = [None if t is not None else _part_color(p) for p, t in zip(parts, textures)]
    out = []
    if any(t is not None for t in textures):
        for p, t, c in zip(parts, textures, colors):
            if t is not None:
                mat = trimesh.visual.material.SimpleMaterial(image=t, diffuse=[255, 255, 255, 255])
                q = trimesh.Trimesh(p.vertices, p.faces, process=False,
                                    visual=trimesh.visual.TextureVisuals(uv=p.visual.uv,
                                                                         material=mat))
            elif c is not None and c[0] == "vertex":
                q = trimesh.Trimesh(p.vertices, p.faces, vertex_colors=c[1], process=False)
            else:
                fc = c[1] if c is not None else np.tile(color, (len(p.faces), 1))
                q = trimesh.Trimesh(p.vertices, p.faces, face_colors=fc, process=False)
            out.append(q)
        mesh = out[0] if len(out) == 1 else trimesh.util.concatenate(out)
        if getattr(mesh.visual, "kind", None) != "texture":
            raise MeshError("could not combine the textured parts")
        return mesh, "texture"
    kinds = {c[0] for c in colors if c is not None}
    if not kinds:
        faces = np.concatenate([p.faces + off for p, off in zip(parts, _offsets(parts))])
        verts = np.concatenate([p.vertices for p in parts])
        return trimesh.Trimesh(verts, faces, face_colors=np.tile(color, (len(faces), 1)),
                               process=False), "model colour"
    kind = "vertex" if kinds == {"vertex"} else "face"
    for p, c in zip(parts, colors):
        if c is None:
            n = len(p.vertices) if kind == "vertex" else len(p.faces)
            arr = np.tile(color, (n, 1))
        elif c[0] == kind:
            arr = c[1]
        else:  # vertex colours into face colours
            arr = c[1][p.faces].mean(axis=1).round().astype(np.uint8)
        out.append((p, arr))
    verts = np.concatenate([p.vertices for p, _ in out])
    faces = np.concatenate([p.faces + off for (p, _), off in zip(out, _offsets([p for p, _ in out]))])
    arr = np.concatenate([a for _, a in out])
    key = "vertex_colors" if kind == "vertex" else "face_colors"
    mesh = trimesh.Trimesh(verts, faces, process=False, **{key: arr})
    return mesh, f"{kind} colours"


def _offsets(parts):
    n = np.cumsum([0] + [len(p.vertices) for p in parts])
    return n[:-1]


# ---------------------------------------------------------------- checks

FLAT = 1e-6
"""A mesh thinner than this fraction of its size in every direction is flat."""


def check_volume(mesh, rel=None):
    """Raise :class:`MeshError` for a mesh that cannot enclose any volume:
    all vertices at one point, all faces of zero area, or all vertices in
    one plane."""
    if not len(mesh.faces):
        raise MeshError("no faces", rel)
    v = np.asarray(mesh.vertices)[np.unique(mesh.faces)]
    size = float(np.ptp(v, axis=0).max())
    if size <= 0:
        raise MeshError("zero size: all vertices coincide", rel)
    tri = np.asarray(mesh.vertices)[mesh.faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if area.sum() <= 1e-12 * size * size:
        raise MeshError(f"degenerate: all {len(mesh.faces)} faces have zero area", rel)
    c = v - v.mean(axis=0)
    _, _, vt = np.linalg.svd(c.T @ c)
    thickness = float(np.ptp(c @ vt[-1]))
    if thickness <= FLAT * size:
        raise MeshError("flat: all vertices lie in one plane (zero volume)", rel)


def find_binvox(root: Path, rel: str):
    """Relative path of a ``*.solid.binvox`` beside a ShapeNet model file, or None."""
    folder = (Path(root) / rel).parent
    try:
        found = sorted(p.name for p in folder.iterdir() if p.name.endswith(".solid.binvox"))
    except OSError:
        return None
    if not found:
        return None
    return (PurePosixPath(rel).parent / found[0]).as_posix()
