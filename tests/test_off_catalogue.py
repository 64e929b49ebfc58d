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
