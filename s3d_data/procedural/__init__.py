"""Procedural model catalogue: one module per category, each with
``generate(rng) -> (trimesh.Trimesh, params)`` in the object frame of
CONVENTIONS (y up, front -z; a category without a front has one fixed by
its generator, e.g. a mug's handle on +x).

Categories: mug, chair, stool, airplane, table, car (see each module's
docstring for its styles and front; mug and chair also take overrides of
their drawn proportions).  Each module lists its style names in module-level
tuples and records the drawn styles in ``params``; every model is built from
closed parts (``geometry``) with per-part face colours.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..cameras import stable_hash
from ..files import atomic_write_bytes
from ..frame import normalize as prepare
from . import airplane, car, chair, mug, stool, table

GENERATORS = {
    "mug": mug.generate,
    "chair": chair.generate,
    "stool": stool.generate,
    "airplane": airplane.generate,
    "table": table.generate,
    "car": car.generate,
}

_ID = re.compile(r"^proc-([a-z0-9_]+)-(\d{6,})$")


def categories():
    """Names of the procedural categories."""
    return sorted(GENERATORS)


def model_id(category: str, index: int) -> str:
    """Stable id of procedural model ``index``: ``proc-<category>-<index:06d>``."""
    return f"proc-{category}-{index:06d}"


def parse_model_id(mid: str):
    """(category, index) of a procedural model id; ValueError if it is not one."""
    m = _ID.match(mid)
    if not m:
        raise ValueError(f"{mid!r} is not a procedural model id (proc-<category>-<index>)")
    return m.group(1), int(m.group(2))


def generate(category: str, seed: int, index: int):
    """Model ``index`` of ``category`` for ``seed``: (trimesh, params).

    The generator is seeded from (seed, category, index) alone, so a model is
    the same whatever else is generated, on every machine.
    """
    if category not in GENERATORS:
        raise ValueError(f"unknown procedural category {category!r}; "
                         f"available: {', '.join(categories())}")
    rng = np.random.default_rng([int(seed), stable_hash(category) & 0xFFFFFFFF, int(index)])
    return GENERATORS[category](rng)


EXPORT_FORMATS = ("obj", "ply", "glb")


def export(category: str, count: int, out_dir, seed: int = 0, fmt: str = "obj", *,
           normalize: bool = True):
    """Write models 0 .. count-1 of ``category`` as mesh files with colours.

    Files are named ``<model_id>.<fmt>`` in ``out_dir`` (created if needed):
    ``obj`` writes a Wavefront OBJ plus a ``.mtl`` with one material per part
    colour, ``ply`` a binary PLY with per-face RGBA, ``glb`` a binary glTF
    with per-vertex colours.  Each file is written to a temporary name and
    renamed when complete, so ``out_dir`` never holds a half-written mesh
    under its final name.  With ``normalize`` (the default) the meshes are
    prepared as the datasets use them (CONVENTIONS: centred, longest side 1);
    otherwise they keep the generator's units.  Either way they are in the
    object frame (y up, front -z).  Returns the list of mesh paths
    (pathlib.Path), in index order; for ``obj`` each has a ``.mtl`` beside it.
    """
    if category not in GENERATORS:
        raise ValueError(f"unknown procedural category {category!r}; "
                         f"available: {', '.join(categories())}")
    if fmt not in EXPORT_FORMATS:
        raise ValueError(f"unknown mesh format {fmt!r}; choose one of {', '.join(EXPORT_FORMATS)}")
    if int(count) != count or count < 0:
        raise ValueError(f"count must be a non-negative integer, not {count!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for index in range(int(count)):
        mid = model_id(category, index)
        mesh, _ = generate(category, seed, index)
        if normalize:
            mesh = prepare(mesh)[0]
        paths.append(write_mesh(mesh, out, mid, fmt))
    return paths


def write_mesh(mesh, out_dir, name: str, fmt: str = "obj") -> Path:
    """Write ``mesh`` (with face colours) as ``out_dir/<name>.<fmt>`` (an
    ``obj`` with its ``.mtl``), each file under a temporary name until
    complete, as :func:`export` does; returns the mesh's path."""
    out = Path(out_dir)
    if fmt == "obj":
        obj, mtl = _obj_text(mesh, name)
        atomic_write_bytes(out / f"{name}.mtl", mtl.encode())
        atomic_write_bytes(out / f"{name}.obj", obj.encode())
    else:
        atomic_write_bytes(out / f"{name}.{fmt}", mesh.export(file_type=fmt))
    return out / f"{name}.{fmt}"


def _obj_text(mesh, name):
    """(obj, mtl) text of a mesh with face colours: one material per colour."""
    colors = np.asarray(mesh.visual.face_colors, dtype=np.uint8)
    uniq, first, inverse = np.unique(colors, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    order = np.argsort(first)  # materials in order of first use
    mtl = [f"# {name}: s3d procedural model\n"]
    obj = [f"# {name}: s3d procedural model (y up, front -z)\n", f"mtllib {name}.mtl\n"]
    obj.extend(f"v {x:.7f} {y:.7f} {z:.7f}\n" for x, y, z in np.asarray(mesh.vertices))
    faces = np.asarray(mesh.faces) + 1
    for m, u in enumerate(order):
        r, g, b, a = uniq[u] / 255.0
        mtl.append(f"newmtl m{m}\nKa {r:.4f} {g:.4f} {b:.4f}\nKd {r:.4f} {g:.4f} {b:.4f}\n"
                   f"Ks 0.0000 0.0000 0.0000\nd {a:.4f}\nillum 1\n")
        obj.append(f"usemtl m{m}\n")
        obj.extend(f"f {i} {j} {k}\n" for i, j, k in faces[inverse == u])
    return "".join(obj), "".join(mtl)
