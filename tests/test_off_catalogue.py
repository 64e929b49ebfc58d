"""scripts/off_catalogue.py: meshes outside the catalogue's ranges, the same
bytes on every run, in a folder the loader reads in the object frame."""

import hashlib
import importlib.util
import json
from pathlib import Path

import numpy as np

from s3d_data import meshes, sources
from s3d_data.specs import RenderSpec, SourceSpec

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "off_catalogue.py"
spec = importlib.util.spec_from_file_location("off_catalogue", SCRIPT)
off = importlib.util.module_from_spec(spec)
spec.loader.exec_module(off)


def digests(root):
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_off_catalogue_meshes(tmp_path):
    assert off.main(["--out", str(tmp_path / "a"), "--count", "6"]) == 0
    off.make(tmp_path / "b", 6, 0)
    assert digests(tmp_path / "a") == digests(tmp_path / "b")
    record = json.loads((tmp_path / "a" / "off_catalogue.json").read_text())
    by_group = {}
    for mid, m in record["models"].items():
        by_group.setdefault(m["group"], []).append(m["params"])
    cat = off.CATALOGUE
    assert all(p["height"] / p["radius"] > 5 > cat["mug"]["height_per_radius"][1]
               for p in by_group["tall"])
    assert all(p["height"] / p["radius"] < 1 < cat["mug"]["height_per_radius"][0]
               for p in by_group["squat"])
    assert all(p["handle_reach"] / p["radius"] < cat["mug"]["reach_per_radius"][0]
               for p in by_group["small_handle"])
    assert all(p["seat_width"] > 2 * cat["chair"]["seat_width"][1] for p in by_group["bench"])
    assert all(p["back_height"] > cat["chair"]["back_height"][1] for p in by_group["tall_back"])
    assert all(p["seat_height"] < cat["chair"]["seat_height"][0] for p in by_group["lounge"])
    for category in ("mug", "chair"):
        src = RenderSpec(category=category,
                         source=SourceSpec(type="auto", path=str(tmp_path / "a" / category)))
        refs = sources.list_models(src)
        assert len(refs) == 6 and {r.source for r in refs} == {"folder"}
        mesh, info = meshes.load(refs[0], src)
        assert np.allclose(info["frame"]["rotation"], np.eye(3))
        assert np.isclose(np.ptp(mesh.vertices, axis=0).max(), 1.0, atol=1e-5)


GROUPS_SCRIPT = SCRIPT.with_name("off_catalogue_groups.py")
gspec = importlib.util.spec_from_file_location("off_catalogue_groups", GROUPS_SCRIPT)
groups = importlib.util.module_from_spec(gspec)
gspec.loader.exec_module(groups)


def _box(lo, hi, n=16):
    g = np.zeros((n, n, n), bool)
    g[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] = True
    return g


def test_off_catalogue_groups_reads_proportions_per_group():
    tall, squat = _box((6, 0, 6), (10, 16, 10)), _box((0, 6, 0), (16, 10, 16))
    true = {"off-mug-tall-000": tall, "off-mug-squat-000": squat}
    # The tall mug predicted as the squat one, the squat one as itself; two views each.
    P = {"model_id": np.array(["off-mug-tall-000"] * 2 + ["off-mug-squat-000"] * 2),
         "occupancy": np.stack([squat, squat, squat, squat]).astype(np.float32),
         "iou": np.array([0.0, 0.0, 1.0, 1.0]), "pose_err_deg": np.array([10.0, 50.0, 5, 5]),
         "threshold": np.float64(0.5), "scale": np.ones((4, 3), np.float32)}
    rows = {r["group"]: r for r in groups.group_rows(P, true)}
    assert rows["tall"]["hw_true"] == 4.0 and rows["tall"]["hw_pred"] == 0.25
    assert rows["squat"]["hw_pred"] == rows["squat"]["hw_true"] == 0.25
    assert rows["tall"]["views"] == 2 and rows["tall"]["pose_acc_pi6"] == 0.5
    assert rows["squat"]["stretch"] == [1.0, 1.0, 1.0]
    assert len(groups.markdown(list(rows.values()))) == 4
    # beside the mean shape (as tall as wide): the tall one went the wrong way, the squat all of it
    cube = _box((4, 4, 4), (12, 12, 12)).astype(np.float32)
    rows = {r["group"]: r for r in groups.group_rows(P, true, cube)}
    assert rows["tall"]["hw_mean"] == 1.0 and rows["tall"]["followed"] == -1.0
    assert rows["squat"]["followed"] == 1.0
    assert "of the way" in groups.markdown(list(rows.values()))[0]
    assert "silhouette-aware" not in groups.markdown(list(rows.values()))[0]
    # with the silhouette-aware errors: their own column, per group
    P["pose_err_sil_deg"] = np.array([10.0, 5.0, 5.0, 5.0])
    rows = {r["group"]: r for r in groups.group_rows(P, true)}
    assert rows["tall"]["pose_sil_acc_pi6"] == 1.0 and rows["tall"]["pose_sil_median_deg"] == 7.5
    md = groups.markdown(list(rows.values()))
    assert "silhouette-aware" in md[0] and "7.5° / 1.00" in md[2]
    assert np.isnan(groups.height_over_width(np.zeros((4, 4, 4), bool)))


def test_off_catalogue_groups_refuses_ids_it_did_not_make(tmp_path):
    try:
        groups.group_of("mug-0003")
    except ValueError as e:
        assert "off-CATEGORY-GROUP-NNN" in str(e)
    else:
        raise AssertionError("a catalogue id was taken for an off-catalogue one")
    assert groups.main([str(tmp_path / "no-report"), str(tmp_path / "no-data")]) == 2


def test_off_catalogue_groups_names_a_bad_predictions_file(tmp_path):
    bad = tmp_path / "predictions.npz"
    bad.write_bytes(b"not a zip")
    other = tmp_path / "other.npz"
    np.savez(other, model_id=np.array(["off-mug-tall-000"]))
    for path, why in ((bad, "not a readable .npz"), (other, "no occupancy")):
        try:
            groups.read_predictions(path)
        except ValueError as e:
            assert why in str(e)
        else:
            raise AssertionError(f"{path.name} was taken for a report")
