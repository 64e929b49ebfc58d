"""Meshes the procedural catalogue does not make, for generalisation tests
(issue 14: "chairs and mugs made apart from the catalogue").

    .venv/bin/python scripts/off_catalogue.py --out DIR [--count 24] [--seed 0]

Writes DIR/mug/*.obj and DIR/chair/*.obj (with .mtl colours), normalised
and in the object frame (y up, front -z; a mug's handle on +x), so that
``s3d-data render render_specs/mug.toml --source DIR/mug`` renders them as
it renders any folder; and DIR/off_catalogue.json with every model's
group, overrides and generator params, and the ranges of both the groups
and the catalogue.  Each group takes an equal share of ``--count``; every
model is drawn from (seed, group, index) alone, so a run gives the same
bytes.  The groups override the generators' drawn proportions
(``generate(rng, overrides=...)``) outside the catalogue's ranges:

- mugs: ``tall`` (glass-like: height 5-9 radii, the catalogue's 1.2-3.9),
  ``squat`` (height 0.45-0.9 radii, its bottom 0.08-0.15 of it), ``small_handle`` (a handle standing
  0.05-0.15 radii off the wall, 0.03-0.045 radii thick; the catalogue's
  0.35-0.65 and 0.055-0.1);
- chairs: ``bench`` (seat 1.2-1.8 wide, the catalogue's 0.38-0.6; on legs or runners),
  ``tall_back`` (back 0.9-1.4 above the seat, the catalogue's 0.28-0.62),
  ``lounge`` (seat top 0.2-0.3 high and 0.7-0.9 deep, back tilted 25-38
  degrees; the catalogue's 0.38-0.52, 0.3-0.72 and 0-18).
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from s3d_data.cameras import stable_hash
from s3d_data.files import atomic_write_text
from s3d_data.frame import normalize
from s3d_data.procedural import chair, mug, write_mesh

# group -> (module, {override: (lo, hi) or a fixed value}); ranges in the
# generator's units (params), radii-relative ones marked per radius below.
GROUPS = {
    "mug": {
        "tall": {"radius": (0.25, 0.35), "height_per_radius": (5.0, 9.0),
                 "body": ("straight", "tapered")},
        "squat": {"radius": (0.45, 0.6), "height_per_radius": (0.45, 0.9),
                  "bottom_per_height": (0.08, 0.15)},
        "small_handle": {"reach_per_radius": (0.05, 0.15), "thickness_per_radius": (0.03, 0.045)},
    },
    "chair": {
        "bench": {"seat_width": (1.2, 1.8), "seat": ("square",), "seat_depth": (0.45, 0.6),
                  "base": ("four_legs", "sled")},
        "tall_back": {"back_height": (0.9, 1.4)},
        "lounge": {"seat_height": (0.2, 0.3), "seat": ("square",), "seat_depth": (0.7, 0.9),
                   "back_tilt_deg": (25.0, 38.0), "seat_thickness": (0.04, 0.08)},
    },
}
CATALOGUE = {
    "mug": {"radius": (0.32, 0.5), "height": (0.6, 1.25), "height_per_radius": (1.2, 3.9),
            "reach_per_radius": (0.35, 0.65), "thickness_per_radius": (0.055, 0.1)},
    "chair": {"seat_width": (0.38, 0.6), "seat_depth": (0.3, 0.72), "seat_height": (0.38, 0.52),
              "back_height": (0.28, 0.62), "back_tilt_deg": (0.0, 18.0)},
}
"""The catalogue's ranges of the same quantities (the generators' draws)."""
MODULES = {"mug": mug, "chair": chair}


def draw_overrides(rng, category, group):
    """The overrides of one model of ``group``: its ranges drawn from ``rng``."""
    out = {}
    for key, rule in GROUPS[category][group].items():
        out[key] = (str(rule[int(rng.integers(len(rule)))]) if isinstance(rule[0], str)
                    else float(rng.uniform(*rule)))
    if category == "mug":
        # Radius-relative draws become the generator's absolute overrides.
        radius = out.get("radius", float(rng.uniform(0.32, 0.5)))
        out["radius"] = radius
        if "height_per_radius" in out:
            out["height"] = out.pop("height_per_radius") * radius
        if "bottom_per_height" in out:
            out["bottom"] = out.pop("bottom_per_height") * out["height"]
        if "reach_per_radius" in out:
            out["handle_reach"] = out.pop("reach_per_radius") * radius
            out["handle_thickness"] = out.pop("thickness_per_radius") * radius
    return out


def make(out_dir: Path, count: int, seed: int):
    """Write the meshes and the record; returns {category: [model ids]}."""
    record = {"seed": seed, "count": count, "groups": GROUPS, "catalogue": CATALOGUE, "models": {}}
    made = {}
    for category, groups in GROUPS.items():
        folder = out_dir / category
        folder.mkdir(parents=True, exist_ok=True)
        made[category] = []
        per = -(-count // len(groups))
        for group in groups:
            for i in range(per):
                if len(made[category]) == count:
                    break
                key = [seed, stable_hash(f"off:{category}:{group}") & 0xFFFFFFFF, i]
                overrides = draw_overrides(np.random.default_rng(key), category, group)
                mesh, params = MODULES[category].generate(np.random.default_rng(key + [1]),
                                                          overrides=overrides)
                name = f"off-{category}-{group.replace('_', '')}-{i:03d}"
                write_mesh(normalize(mesh)[0], folder, name)
                record["models"][name] = {"category": category, "group": group,
                                          "overrides": overrides, "params": params}
                made[category].append(name)
    atomic_write_text(out_dir / "off_catalogue.json", json.dumps(record, indent=1, sort_keys=True))
    return made


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--count", type=int, default=24, help="models per category")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if args.count < 1:
        print("error: --count must be at least 1", file=sys.stderr)
        return 2
    made = make(args.out, args.count, args.seed)
    for category, ids in made.items():
        print(f"{len(ids)} {category} meshes -> {args.out / category}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
