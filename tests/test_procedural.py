"""Procedural catalogue: determinism, styles, orientation (the object
frame: y up, front -z), closed parts, variety, overrides and export."""

from __future__ import annotations

import functools
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from s3d_data import procedural as P
from s3d_data.frame import normalize
from s3d_data.procedural import airplane, car, chair, mug, stool, table
from s3d_data.voxelize import voxelize

ROOT = Path(__file__).resolve().parents[1]
CATEGORIES = ("mug", "chair", "stool", "airplane", "table", "car")
# Per category: params key -> the module's tuple of style names.
STYLES = {
    "mug": {"body": mug.BODY_STYLES, "handle": mug.HANDLE_STYLES},
    "chair": {"base": chair.BASE_STYLES, "back": chair.BACK_STYLES, "arms": chair.ARM_STYLES,
              "seat": chair.SEAT_STYLES},
    "stool": {"base": stool.BASE_STYLES, "seat": stool.SEAT_STYLES},
    "airplane": {"wing": airplane.WING_STYLES, "engines": airplane.ENGINE_STYLES,
                 "tail": airplane.TAIL_STYLES},
    "table": {"top": table.TOP_STYLES, "base": table.BASE_STYLES, "shelf": table.SHELF_STYLES},
    "car": {"body": car.BODY_STYLES},
}
N_VARIETY = 50


@functools.lru_cache(maxsize=None)
def model(category, index, seed=0):
    return P.generate(category, seed, index)


@functools.lru_cache(maxsize=None)
def voxels(category, index):
    mesh = normalize(model(category, index)[0])[0]
    return voxelize(mesh.vertices, mesh.faces, 32, 1)


def digest(mesh):
    h = hashlib.sha256()
    for a in (mesh.vertices, mesh.faces, mesh.visual.face_colors):
        a = np.ascontiguousarray(a)
        h.update(str(a.dtype).encode() + str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def role_faces(mesh, params, role):
    start, stop = params["parts"][role]
    return mesh.vertices[mesh.faces[start:stop]]  # (F, 3, 3)


def role_centroid(mesh, params, role):
    return role_faces(mesh, params, role).reshape(-1, 3).mean(axis=0)


# ---------------------------------------------------------------- registry

def test_registry_and_ids():
    assert P.categories() == sorted(CATEGORIES)
    assert set(P.GENERATORS) == set(CATEGORIES)
    assert P.model_id("car", 42) == "proc-car-000042"
    assert P.parse_model_id(P.model_id("airplane", 7)) == ("airplane", 7)
    with pytest.raises(ValueError, match="unknown procedural category"):
        P.generate("bottle", 0, 0)


@pytest.mark.parametrize("category", CATEGORIES)
def test_render_spec_uses_procedural_source(category):
    from s3d_data.specs import load_spec
    spec = load_spec(ROOT / "render_specs" / f"{category}.toml")
    assert spec.category == category
    assert spec.source.type == "procedural"
    assert spec.source.count >= 1000


# ---------------------------------------------------------------- determinism

@pytest.mark.parametrize("category", CATEGORIES)
def test_deterministic(category):
    a, pa = P.generate(category, 0, 3)
    # Other models in between must not matter: the rng is seeded per model.
    P.generate(category, 0, 4)
    P.generate(category, 1, 3)
    b, pb = P.generate(category, 0, 3)
    assert digest(a) == digest(b)
    assert json.dumps(pa, sort_keys=True) == json.dumps(pb, sort_keys=True)
    c, _ = P.generate(category, 0, 4)
    d, _ = P.generate(category, 1, 3)
    assert len({digest(a), digest(c), digest(d)}) == 3


@pytest.mark.parametrize("category", CATEGORIES)
def test_params_are_json(category):
    for i in range(5):
        mesh, params = model(category, i)
        json.dumps(params)
        if "parts" in params:
            ranges = sorted(params["parts"].values())
            assert ranges[0][0] == 0 and ranges[-1][1] == len(mesh.faces)
            assert all(a[1] == b[0] for a, b in zip(ranges[:-1], ranges[1:]))


# ---------------------------------------------------------------- styles

@pytest.mark.parametrize("category", CATEGORIES)
def test_every_style_reachable(category):
    want = {(key, s) for key, names in STYLES[category].items() for s in names}
    seen = set()
    for i in range(200):
        params = model(category, i)[1]
        seen |= {(key, params[key]) for key in STYLES[category]}
        assert seen <= want, f"unlisted style in {params}"
        if seen == want:
            break
    assert seen == want, f"not reached within 200 draws: {sorted(want - seen)}"


def test_style_combinations():
    # Every chair has a back, no stool has one; pickups are the only cars with a bed.
    for i in range(60):
        assert "back" in model("chair", i)[1]["parts"]
        assert set(model("stool", i)[1]["parts"]) == {"seat", "base"}
        q = model("car", i)[1]
        assert ("bed_height" in q) == (q["body"] == "pickup")


# ---------------------------------------------------------------- closed parts

@pytest.mark.parametrize("category", CATEGORIES)
def test_parts_closed_and_colored(category):
    for i in range(12):
        mesh = model(category, i)[0]
        parts = mesh.split(only_watertight=False)
        assert len(parts) >= 2
        for part in parts:
            assert part.is_watertight and part.is_winding_consistent
            assert part.volume > 0  # outward oriented
            # One colour per part.
            assert len(np.unique(part.visual.face_colors, axis=0)) == 1
        if category != "mug":  # a mug's handle often has the body's colour
            assert len(np.unique(mesh.visual.face_colors, axis=0)) >= 2


def test_parts_overlap_into_one_solid():
    from scipy import ndimage
    for category in CATEGORIES:
        for i in range(8):
            _, n = ndimage.label(voxels(category, i), np.ones((3, 3, 3)))
            assert n == 1, f"{P.model_id(category, i)} has {n} separate pieces"


# ---------------------------------------------------------------- orientation

def test_chair_orientation():
    for i in range(30):
        mesh, p = model("chair", i)
        seat = role_centroid(mesh, p, "seat")
        base_y = role_faces(mesh, p, "base")[..., 1]
        assert seat[1] > np.median(base_y)
        assert role_faces(mesh, p, "seat")[..., 1].max() == pytest.approx(p["seat_height"])
        assert mesh.vertices[:, 1].min() == pytest.approx(base_y.min())
        assert abs(mesh.vertices[:, 1].min()) < 0.02  # stands on the floor y = 0
        back = role_centroid(mesh, p, "back")
        assert back[2] > seat[2]           # back on +z, the front on -z
        assert back[1] > seat[1]           # back above the seat
        if p["arms"] != "none":
            arms = role_faces(mesh, p, "arms")
            assert arms[..., 0].max() > 0 > arms[..., 0].min()


def test_airplane_orientation():
    for i in range(30):
        mesh, p = model("airplane", i)
        wings = role_faces(mesh, p, "wings")
        ext = np.ptp(wings.reshape(-1, 3), axis=0)
        assert ext[0] > ext[2] and ext[0] > 4 * ext[1]    # wings span x
        assert np.ptp(mesh.vertices[:, 0]) == pytest.approx(p["wingspan"], rel=0.01)
        fus = role_faces(mesh, p, "fuselage").reshape(-1, 3)
        assert np.ptp(fus[:, 2]) == pytest.approx(p["fuselage_length"])  # fuselage along z
        nose = fus[np.argmin(fus[:, 2])]
        assert abs(nose[0]) < 1e-9                          # a pointed nose on -z
        tail = role_faces(mesh, p, "tail").reshape(-1, 3)
        assert tail[:, 2].mean() > wings[..., 2].mean()     # tail behind the wing (+z)
        assert tail[:, 1].max() > fus[:, 1].max()           # fin points up (+y)
        assert mesh.vertices[:, 0].max() == pytest.approx(-mesh.vertices[:, 0].min())


def test_table_orientation():
    for i in range(30):
        mesh, p = model("table", i)
        top = role_faces(mesh, p, "top")
        base = role_faces(mesh, p, "base")
        assert top[..., 1].max() == pytest.approx(mesh.vertices[:, 1].max())
        assert top[..., 1].max() == pytest.approx(p["height"])
        assert top[..., 1].mean() > base[..., 1].mean()
        assert base[..., 1].min() == pytest.approx(mesh.vertices[:, 1].min(), abs=1e-9)
        assert abs(mesh.vertices[:, 1].min()) < 0.02
        if p["top"] == "rectangular":
            assert np.ptp(top[..., 0]) > np.ptp(top[..., 2])  # long side along x
        if p.get("back_panel"):
            assert base[..., 2].mean() > 0.01                 # the back panel on +z


def test_stool_orientation():
    for i in range(30):
        mesh, p = model("stool", i)
        v = mesh.vertices
        seat = role_faces(mesh, p, "seat")
        assert seat[..., 1].max() == pytest.approx(p["seat_height"]) == pytest.approx(v[:, 1].max())
        assert abs(v[:, 1].min()) < 0.02                       # stands on the floor y = 0
        assert np.abs(seat.reshape(-1, 3).mean(axis=0)[[0, 2]]).max() < 1e-6  # seat on the y axis
        if p["base"] == "three_legs":
            feet = role_faces(mesh, p, "base").reshape(-1, 3)
            feet = feet[feet[:, 1] < 1e-6]
            front = feet[np.argmin(feet[:, 2])]
            assert abs(front[0]) < 0.06 and front[2] < -0.05   # a leg at the front, -z


def test_car_orientation():
    for i in range(30):
        mesh, p = model("car", i)
        v = mesh.vertices
        wheels = role_faces(mesh, p, "wheels")
        assert wheels[..., 1].min() == pytest.approx(v[:, 1].min())
        assert abs(v[:, 1].min()) < 1e-9                     # wheels on y = 0
        head = role_centroid(mesh, p, "headlights")
        tail = role_centroid(mesh, p, "taillights")
        assert head[2] < 0 < tail[2]                         # front towards -z
        cabin = role_centroid(mesh, p, "cabin")
        assert cabin[1] > role_centroid(mesh, p, "body")[1] > 0  # y up
        assert v[:, 0].max() == pytest.approx(-v[:, 0].min())  # mirror-symmetric in x
        assert np.ptp(v[:, 2]) > np.ptp(v[:, 0])             # long along z


def test_mug_orientation_and_cavity():
    for i in range(10):
        mesh, p = model("mug", i)
        v = mesh.vertices
        assert v[:, 0].max() > -v[:, 0].min() + 0.1 * p["radius"]   # handle on +x
        assert v[:, 1].min() == pytest.approx(0.0) and v[:, 1].max() == pytest.approx(p["height"])
        lo, hi = v.min(axis=0), v.max(axis=0)
        scale = (hi - lo).max()
        vox = voxels("mug", i)

        def cell(point):
            q = (np.asarray(point) - (lo + hi) / 2) / scale
            return tuple(np.floor((q + 0.5) * 32).astype(int))

        inside = [0.0, p["bottom"] + 0.3 * (p["height"] - p["bottom"]), 0.0]
        assert not vox[cell(inside)], "the mug's cavity is filled"
        wall = [0.0, 0.97 * p["height"], p["radius"] - p["wall"] / 2]  # the rim has radius R
        assert vox[cell(wall)]


# ---------------------------------------------------------------- variety

@pytest.mark.parametrize("category", CATEGORIES)
def test_variety(category):
    grids = np.stack([voxels(category, i).ravel() for i in range(N_VARIETY)]).astype(np.float32)
    sizes = grids.sum(axis=1)
    assert (sizes > 0).all()
    inter = grids @ grids.T
    iou = inter / (sizes[:, None] + sizes[None, :] - inter)
    iu = np.triu_indices(N_VARIETY, 1)
    assert iou[iu].mean() < 0.7
    assert (iou[iu] < 1.0).all()
    hashes = {digest(model(category, i)[0]) for i in range(N_VARIETY)}
    assert len(hashes) == N_VARIETY


# ---------------------------------------------------------------- overrides

def test_mug_overrides_replace_drawn_values():
    rng = lambda: np.random.default_rng(7)  # noqa: E731
    plain, p0 = mug.generate(rng())
    same, p1 = mug.generate(rng(), overrides={})
    assert digest(plain) == digest(same) and p0 == p1
    tall, p2 = mug.generate(rng(), overrides={"height": 3.0, "radius": 0.3, "body": "straight"})
    assert p2["height"] == 3.0 and p2["radius"] == 0.3 and p2["body"] == "straight"
    assert np.ptp(tall.vertices[:, 1]) == pytest.approx(3.0)
    # Values drawn as fractions follow: the handle's ends scale with the height.
    assert p2["handle_top"] / 3.0 == pytest.approx(p0["handle_top"] / p0["height"])
    assert p2["handle_reach"] / 0.3 == pytest.approx(p0["handle_reach"] / p0["radius"])
    small, p3 = mug.generate(rng(), overrides={"handle_reach": 0.02, "handle_thickness": 0.01})
    assert p3["handle_reach"] == 0.02 and p3["handle_thickness"] == 0.01
    assert small.vertices[:, 0].max() < plain.vertices[:, 0].max()
    for part in small.split(only_watertight=False):
        assert part.is_watertight and part.volume > 0


@pytest.mark.parametrize("overrides, words", [
    ({"heigth": 1.0}, "unknown override 'heigth'"),
    ({"height": "tall"}, "expected a number"),
    ({"height": True}, "expected a number"),
    ({"height": -1.0}, "out of range"),
    ({"radius": float("nan")}, "out of range"),
    ({"body": "cone"}, "allowed values are"),
    ({"wall": 0.4, "radius": 0.4}, "thicker than half the radius"),
    ({"handle_top": 0.2, "handle_bottom": 0.5}, "handle's ends"),
    ({"taper": 0.5, "body": "straight"}, "taper not used by this model"),
])
def test_mug_overrides_refused(overrides, words):
    with pytest.raises(ValueError, match=words):
        mug.generate(np.random.default_rng(0), overrides=overrides)


def test_chair_overrides_replace_drawn_values():
    rng = lambda: np.random.default_rng(11)  # noqa: E731
    plain, p0 = chair.generate(rng())
    assert digest(chair.generate(rng(), overrides={})[0]) == digest(plain)
    bench, p1 = chair.generate(rng(), overrides={"seat_width": 1.6, "seat": "square",
                                                 "back_height": 1.1, "arms": "none"})
    assert p1["seat_width"] == 1.6 and p1["back_height"] == 1.1
    assert np.ptp(bench.vertices[:, 0]) == pytest.approx(1.6, abs=0.02)
    assert bench.vertices[:, 1].max() > p1["seat_height"] + 1.0
    assert p1["back_width"] / 1.6 == pytest.approx(p0["back_width"] / p0["seat_width"])
    back = role_centroid(bench, p1, "back")
    assert back[2] > role_centroid(bench, p1, "seat")[2]  # still facing -z
    for part in bench.split(only_watertight=False):
        assert part.is_watertight and part.volume > 0
    with pytest.raises(ValueError, match="allowed values are 'solid', 'slatted'"):
        chair.generate(rng(), overrides={"back": "none"})
    with pytest.raises(ValueError, match="seat_depth not used"):
        chair.generate(rng(), overrides={"seat": "round", "seat_depth": 0.5})
    with pytest.raises(ValueError, match="seat_thickness"):
        chair.generate(rng(), overrides={"seat_height": 0.1, "seat_thickness": 0.2})


# ---------------------------------------------------------------- export

@pytest.mark.parametrize("fmt", P.EXPORT_FORMATS)
def test_export(tmp_path, fmt):
    paths = P.export("chair", 2, tmp_path / "out", seed=0, fmt=fmt)
    assert paths == [tmp_path / "out" / f"{P.model_id('chair', i)}.{fmt}" for i in range(2)]
    names = sorted(p.name for p in (tmp_path / "out").iterdir())
    want = sorted(p.name for p in paths)
    if fmt == "obj":
        want = sorted(want + [p.with_suffix(".mtl").name for p in paths])
    assert names == want  # no temporary files left behind
    src = normalize(model("chair", 0)[0])[0]
    colors = np.unique(src.visual.face_colors, axis=0)
    if fmt == "obj":
        text = paths[0].read_text()
        assert text.count("\nv ") == len(src.vertices)
        assert text.count("\nf ") == len(src.faces)
        mtl = paths[0].with_suffix(".mtl").read_text()
        assert mtl.count("newmtl") == len(colors) == text.count("usemtl")
        kd = np.array([[float(x) for x in ln.split()[1:]] for ln in mtl.splitlines()
                       if ln.startswith("Kd")])
        assert np.allclose(np.sort(kd, axis=0), np.sort(colors[:, :3] / 255, axis=0), atol=1e-3)
    else:
        loaded = trimesh.load(paths[0], force="mesh", process=False)
        assert len(loaded.faces) == len(src.faces)
        assert np.allclose(np.ptp(loaded.vertices, axis=0).max(), 1.0)
        got = loaded.visual.face_colors if fmt == "ply" else loaded.visual.vertex_colors
        assert {tuple(c) for c in np.unique(got, axis=0)} == {tuple(c) for c in colors}


def test_export_rejects_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="unknown procedural category 'bottle'"):
        P.export("bottle", 1, tmp_path)
    with pytest.raises(ValueError, match="unknown mesh format 'stl'"):
        P.export("mug", 1, tmp_path, fmt="stl")
    with pytest.raises(ValueError, match="count"):
        P.export("mug", -1, tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_export_keeps_units_when_asked(tmp_path):
    (path,) = P.export("table", 1, tmp_path, fmt="ply", normalize=False)
    loaded = trimesh.load(path, force="mesh", process=False)
    assert np.allclose(loaded.vertices, model("table", 0)[0].vertices, atol=1e-6)
