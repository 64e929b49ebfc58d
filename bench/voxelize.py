"""Voxeliser benchmark: our solid voxels against trimesh's, measured in the
same run on the same meshes, with accuracy against an exact reference.

    .venv/bin/python bench/voxelize.py [--models 4] [--categories mug,chair,...]
                                       [--real DIR] [--real-models 8]
                                       [--repeats 3] [--json OUT.json]

Meshes: per procedural category, models 0 .. --models-1 of its render spec
(``render_specs/<category>.toml``), and with ``--real`` the first
--real-models of a folder, loaded (and repaired) by ``meshes.load`` and
normalised by ``s3d_data.frame.normalize`` as the render pipeline does: centred,
longest side 1, inside the object cube [-0.5, 0.5]^3.

- ours: ``s3d_data.voxelize.voxelize`` with the spec's ``[voxels]``
  resolution and close_holes (32 and 1), the pipeline's call.
- baseline: the straightforward way, trimesh's ``voxelized(pitch).fill()``
  (surface cells from a subdivided mesh's vertices, enclosed cavities
  filled), pitch 1/N.  trimesh centres its cells on multiples of the pitch,
  ours sit half a pitch off, so the mesh is shifted by half a pitch first and
  the cells mapped one to one onto our grid (the few past the cube's faces,
  where the surface on a face rounds outwards, are clipped into the border
  cells).
- reference: the cells touched by the closed solid, exactly: a cell's centre
  inside the solid (signed crossings of a +z ray through every triangle, the
  winding number, nonzero rule, so overlapping closed parts count once) or
  the surface meeting the cell's closed cube (a triangle meets a box iff one
  of its edges meets the box or one of the box's 12 edges meets it; a
  different test from ours, a separating-axis one).  Surfaces exactly on a
  grid plane count for the cell nearer the grid's centre (above it on the
  centre plane), the rule ours follows.  Only defined for watertight meshes:
  real ones that are not are timed but left out of the accuracy columns.

Columns: seconds per model (mean over models of the fastest of --repeats
runs, ours and the baseline alternating, since this machine's cores are
shared), models/s, speed against the baseline, mean IoU against the
reference, and the solid share: the share of models whose grid holds every
cell whose centre is inside the solid (no interior holes).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import scipy  # noqa: E402
import trimesh  # noqa: E402

from s3d_data.files import cpu_model  # noqa: E402
from s3d_data.frame import normalize  # noqa: E402
from s3d_data.meshes import MeshError, load  # noqa: E402
from s3d_data.pipeline import resolve_spec  # noqa: E402
from s3d_data.sources import list_models  # noqa: E402
from s3d_data.specs import load_spec  # noqa: E402
from s3d_data.voxelize import voxelize  # noqa: E402

CATEGORIES = ("mug", "chair", "airplane", "table", "car")
# The plane rule, in grid units (see the docstring): shrink towards the centre,
# then nudge surfaces on the centre plane upwards; both tiny against a cell (1).
_SHRINK, _NUDGE = 1e-9, 1e-10
# (triangle, cell) pairs per chunk of the reference surface test.
_CHUNK = 200_000


# --------------------------------------------------------------------------- meshes

def spec_for(category: str, count: int, source: str | None = None):
    """The category's render spec (mug's for an unknown one), limited to ``count`` models."""
    path = ROOT / "render_specs" / f"{category}.toml"
    if not path.exists():
        path = ROOT / "render_specs" / "mug.toml"
    return resolve_spec(load_spec(path), limit=count, source=source)


def prepared_meshes(spec):
    """(model id, normalised mesh) of the spec's models, and the rejected count."""
    out, rejected = [], 0
    for ref in list_models(spec):
        try:
            mesh, _ = load(ref, spec)
            mesh, _, _ = normalize(mesh)
        except (MeshError, ValueError):
            rejected += 1
            continue
        out.append((ref.model_id, mesh))
    return out, rejected


# --------------------------------------------------------------------------- methods

def baseline(mesh, n):
    """trimesh's ``voxelized(1/n).fill()`` on our (n, n, n) grid."""
    shifted = mesh.copy()
    shifted.apply_translation([0.5 / n] * 3)
    vox = shifted.voxelized(pitch=1.0 / n).fill()
    # After the shift our cell i is centred on trimesh's multiple i - n/2 + 1.
    idx = np.clip(np.round(vox.points * n).astype(np.int64) + n // 2 - 1, 0, n - 1)
    grid = np.zeros((n, n, n), dtype=bool)
    grid[tuple(idx.T)] = True
    return grid


def _grid_triangles(mesh, n):
    """(F, 3, 3) triangles in grid units (cell i spans [i, i + 1]), plane rule applied."""
    tri = (np.asarray(mesh.triangles, dtype=np.float64) + 0.5) * n
    return n / 2 + (tri - n / 2) * (1 - _SHRINK) + _NUDGE


def inside_centres(tri, n):
    """(n, n, n) bool: cell centres with a nonzero winding number, counted as
    the signed crossings of a +z ray from each centre."""
    g = tri - 0.5  # cell i centred at i
    # Rays a hair off the centres, so none runs exactly along a triangle edge.
    g[..., :2] += np.array([np.sqrt(2), np.sqrt(3)]) * 1e-7
    x, y, z = g[..., 0], g[..., 1], g[..., 2]
    ex1, ey1 = x[:, 1] - x[:, 0], y[:, 1] - y[:, 0]
    ex2, ey2 = x[:, 2] - x[:, 0], y[:, 2] - y[:, 0]
    det = ex1 * ey2 - ex2 * ey1  # the normal's z: the crossing's sign
    lo = np.clip(np.ceil(g[..., :2].min(axis=1)), 0, n).astype(np.int64)
    hi = np.clip(np.floor(g[..., :2].max(axis=1)), -1, n - 1).astype(np.int64)
    span = np.maximum(hi - lo + 1, 0)
    counts = span.prod(axis=1) * (det != 0)  # faces seen edge-on: no crossing
    t = np.repeat(np.arange(len(g)), counts)
    local = np.arange(len(t)) - np.repeat(np.cumsum(counts) - counts, counts)
    a = lo[t, 0] + local // span[t, 1]
    b = lo[t, 1] + local % span[t, 1]
    px, py = a - x[t, 0], b - y[t, 0]
    u = (px * ey2[t] - py * ex2[t]) / det[t]
    v = (ex1[t] * py - ey1[t] * px) / det[t]
    hit = (u >= 0) & (v >= 0) & (u + v <= 1)
    zc = z[t, 0] + u * (z[t, 1] - z[t, 0]) + v * (z[t, 2] - z[t, 0])
    t, a, b, zc = t[hit], a[hit], b[hit], zc[hit]
    # A crossing at height zc counts for every centre k < zc of its column.
    top = np.clip(np.ceil(zc) - 1, -1, n - 1).astype(np.int64)
    hist = np.zeros((n, n, n + 1), dtype=np.int64)
    np.add.at(hist, (a, b, top + 1), np.sign(det[t]).astype(np.int64))
    winding = np.cumsum(hist[..., :0:-1], axis=-1)[..., ::-1]
    return winding != 0


def _segments_meet_box(p, d, h):
    """(P,) bool: segments p + s d, s in [0, 1], meet the box [-h, h]^3 (slabs)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-h - p) / d, (h - p) / d
    flat = d == 0
    enter = np.where(flat, -np.inf, np.minimum(t1, t2)).max(axis=1)
    leave = np.where(flat, np.inf, np.maximum(t1, t2)).min(axis=1)
    within = (~flat | (np.abs(p) <= h)).all(axis=1)
    return within & (enter <= leave) & (leave >= 0) & (enter <= 1)


def _box_edges_meet(tri, h):
    """(P,) bool: one of the box's 12 edges meets the triangle."""
    v0, v1, v2 = tri[:, 0], tri[:, 1], tri[:, 2]
    normal = np.cross(v1 - v0, v2 - v0)
    offset = np.einsum("ij,ij->i", normal, v0)
    hit = np.zeros(len(tri), dtype=bool)
    for axis in range(3):
        u_ax, w_ax = [a for a in range(3) if a != axis]
        na = normal[:, axis]
        # 2D edge functions of the triangle projected along the edge's axis.
        pu, pw = tri[:, :, u_ax], tri[:, :, w_ax]
        for u in (-h, h):
            for w in (-h, h):
                with np.errstate(divide="ignore", invalid="ignore"):
                    q = (offset - normal[:, u_ax] * u - normal[:, w_ax] * w) / na
                on_edge = (na != 0) & (np.abs(q) <= h)
                e = [(pu[:, (k + 1) % 3] - pu[:, k]) * (w - pw[:, k])
                     - (pw[:, (k + 1) % 3] - pw[:, k]) * (u - pu[:, k]) for k in range(3)]
                inside = (((e[0] >= 0) & (e[1] >= 0) & (e[2] >= 0))
                          | ((e[0] <= 0) & (e[1] <= 0) & (e[2] <= 0)))
                hit |= on_edge & inside
    return hit


def surface_cells(tri, n):
    """(n, n, n) bool: cells whose closed cube the triangles meet."""
    grid = np.zeros((n, n, n), dtype=bool)
    lo = np.clip(np.floor(tri.min(axis=1)), 0, n - 1).astype(np.int64)
    hi = np.clip(np.ceil(tri.max(axis=1)) - 1, 0, n - 1).astype(np.int64)
    span = np.maximum(hi, lo) - lo + 1
    counts = span.prod(axis=1)
    pairs_t = np.repeat(np.arange(len(tri)), counts)
    local = np.arange(len(pairs_t)) - np.repeat(np.cumsum(counts) - counts, counts)
    for s in range(0, len(pairs_t), _CHUNK):
        t, k = pairs_t[s:s + _CHUNK], local[s:s + _CHUNK]
        sy, sz = span[t, 1], span[t, 2]
        cells = lo[t] + np.stack([k // (sy * sz), (k // sz) % sy, k % sz], axis=1)
        rel = tri[t] - (cells + 0.5)[:, None, :]
        meet = _box_edges_meet(rel, 0.5)
        for i in range(3):
            meet |= _segments_meet_box(rel[:, i], rel[:, (i + 1) % 3] - rel[:, i], 0.5)
        c = cells[meet]
        grid[c[:, 0], c[:, 1], c[:, 2]] = True
    return grid


def reference(mesh, n):
    """(cells touched by the solid, cells whose centre is inside), or None
    for a mesh that is not watertight."""
    if not mesh.is_watertight:
        return None
    tri = _grid_triangles(mesh, n)
    interior = inside_centres(tri, n)
    return surface_cells(tri, n) | interior, interior


# --------------------------------------------------------------------------- timing

def fastest_pair(a, b, repeats):
    """Fastest seconds of ``a()`` and of ``b()``, run alternately, and their results."""
    best, results = [float("inf")] * 2, [None, None]
    for _ in range(repeats):
        for i, f in enumerate((a, b)):
            t0 = time.perf_counter()
            results[i] = f()
            best[i] = min(best[i], time.perf_counter() - t0)
    return best, results


def bench_models(meshes, spec, repeats):
    """Per-model times and, for watertight meshes, accuracy of both methods."""
    n, close = spec.voxels.resolution, spec.voxels.close_holes
    records = []
    for model_id, mesh in meshes:
        (t_ours, t_base), (v_ours, v_base) = fastest_pair(
            lambda: voxelize(mesh.vertices, mesh.faces, n, close),
            lambda: baseline(mesh, n), repeats)
        rec = {"model": model_id, "faces": len(mesh.faces), "ours_s": t_ours, "baseline_s": t_base}
        ref = reference(mesh, n)
        if ref is not None:
            touched, interior = ref
            for name, v in (("ours", v_ours), ("baseline", v_base)):
                rec[f"{name}_iou"] = float((v & touched).sum() / (v | touched).sum())
                rec[f"{name}_solid"] = bool((interior <= v).all())
                rec[f"{name}_missing"] = int((touched & ~v).sum())
                rec[f"{name}_extra"] = int((v & ~touched).sum())
        records.append(rec)
    return records


def table_rows(label, records, close_holes):
    """The baseline and ours rows of one mesh set (means over its models)."""
    exact = [r for r in records if "ours_iou" in r]
    base_s = float(np.mean([r["baseline_s"] for r in records]))
    rows = []
    for name, method in (("baseline", "trimesh voxelized().fill()"),
                         ("ours", f"s3d voxelize (close_holes={close_holes})")):
        s = float(np.mean([r[f"{name}_s"] for r in records]))
        rows.append({"meshes": label, "method": method, "models": len(records),
                     "reference_models": len(exact), "s_per_model": s, "models_per_s": 1 / s,
                     "vs_baseline": base_s / s,
                     "mean_iou": float(np.mean([r[f"{name}_iou"] for r in exact])) if exact else None,
                     "solid_share": float(np.mean([r[f"{name}_solid"] for r in exact])) if exact else None})
    return rows


def print_row(r):
    acc = (f"{r['mean_iou']:.4f} | {r['solid_share']:.2f}" if r["mean_iou"] is not None
           else "n/a | n/a")
    print(f"| {r['meshes']} | {r['method']} | {r['s_per_model']:.3f} | {r['models_per_s']:.2f} | "
          f"{r['vs_baseline']:.2f} | {acc} |", flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", type=int, default=4, help="procedural models per category")
    ap.add_argument("--categories", default=",".join(CATEGORIES))
    ap.add_argument("--real", help="a folder of real meshes (e.g. ../shared/meshes/chair)")
    ap.add_argument("--real-models", type=int, default=8, help="meshes taken from --real")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per model and method")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows and per-model records here")
    args = ap.parse_args()
    t_start = time.perf_counter()
    load_start = os.getloadavg()
    print(f"# voxeliser benchmark, {cpu_model()}, {os.cpu_count()} CPUs, python "
          f"{platform.python_version()}, numpy {np.__version__}, scipy {scipy.__version__}, "
          f"trimesh {trimesh.__version__}")
    print(f"# load average at start {load_start[0]:.2f} {load_start[1]:.2f} {load_start[2]:.2f}; "
          f"times: fastest of {args.repeats}, ours and the baseline alternating")
    print("# reference: cells touched by the solid (centre inside or surface meets the cube), "
          "exact, watertight meshes only")
    print()
    print("| meshes | method | s/model | models/s | vs baseline | mean IoU vs reference | solid share |")
    print("|---|---|---|---|---|---|---|")
    records, rows = [], []

    def run_set(label, meshes, spec):
        recs = [dict(r, set=label) for r in bench_models(meshes, spec, args.repeats)]
        records.extend(recs)
        emit(table_rows(label, recs, spec.voxels.close_holes))

    def emit(new_rows):
        rows.extend(new_rows)
        for r in new_rows:
            print_row(r)

    categories = args.categories.split(",")
    for category in categories:
        spec = spec_for(category, args.models)
        meshes, _ = prepared_meshes(spec)
        run_set(f"procedural {category} ({len(meshes)})", meshes, spec)
    if len(categories) > 1:
        # Means over all procedural models, not over the category means.
        emit(table_rows(f"procedural, all ({len(records)})", list(records),
                        spec.voxels.close_holes))
    if args.real:
        spec = spec_for(Path(args.real).name, args.real_models, source=args.real)
        meshes, rejected = prepared_meshes(spec)
        watertight = sum(m.is_watertight for _, m in meshes)
        note = f", {rejected} rejected" if rejected else ""
        run_set(f"real: {args.real} ({len(meshes)}, {watertight} watertight{note})", meshes, spec)
    load_end = os.getloadavg()
    print()
    print(f"# load average at end {load_end[0]:.2f} {load_end[1]:.2f} {load_end[2]:.2f}; "
          f"bench took {time.perf_counter() - t_start:.0f} s")
    if args.json:
        args.json.write_text(json.dumps({"cpu": cpu_model(), "cpus": os.cpu_count(),
                                         "load_start": load_start, "load_end": load_end,
                                         "repeats": args.repeats, "rows": rows,
                                         "models": records}, indent=1))


if __name__ == "__main__":
    main()
