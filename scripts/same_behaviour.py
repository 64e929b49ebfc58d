"""Are two outputs of s3d the same?  Compares two dataset directories, run
directories, report folders or single files (or trees holding any of them)
file by file, and exits 1 at the first kind of difference it lists.

    python scripts/same_behaviour.py BEFORE AFTER [--ignore KEY ...]

What counts as the same:

- ``*.jsonl`` (metrics.jsonl): the same lines, field by field, leaving out
  the wall-clock fields (``elapsed_s``, ``steps_per_s``);
- ``*.json`` (manifest.json, report.json, summary.json, pose.json): the same
  values, leaving out the wall-clock and creation-time fields;
- ``config.toml`` of a run: the same lines but for ``started =``;
- ``*.md``: the same text once wall times ("12.3 s", "1 min 02 s") are masked;
- ``checkpoint.pt``: the same step and the same weights, tensor by tensor,
  the mean shape and elevation range included wherever the format keeps
  them (the rest holds optimiser, random and provenance state);
- ``times.json`` / ``times.txt``: skipped (wall seconds); everything else
  (shards, meanshape.npy, PNGs, npz, meshes): the same bytes.

Absolute paths are compared after replacing AFTER's root by BEFORE's, so
outputs written under two folders can be compared.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

WALL_CLOCK = {"elapsed_s", "steps_per_s", "created", "started"}
SKIP = {"times.json", "times.txt"}
_TIMES = re.compile(r"\d+ min \d+ s|\d+(\.\d+)? s\b")


def _masked_json(value, ignore):
    if isinstance(value, dict):
        return {k: _masked_json(v, ignore) for k, v in value.items() if k not in ignore}
    if isinstance(value, list):
        return [_masked_json(v, ignore) for v in value]
    return value


def _diff_json(a, b, where=""):
    """The first path at which two JSON values differ, or None."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                return f"{where}.{k} only in {'after' if k in b else 'before'}"
            d = _diff_json(a[k], b[k], f"{where}.{k}")
            if d:
                return d
        return None
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return f"{where}: {len(a)} vs {len(b)} items"
        for i, (x, y) in enumerate(zip(a, b)):
            d = _diff_json(x, y, f"{where}[{i}]")
            if d:
                return d
        return None
    return None if a == b else f"{where}: {a!r} vs {b!r}"


def _weights(ckpt):
    """The network's tensors of a checkpoint: its state dict and, since
    checkpoint format /2, the buffers its run record holds instead."""
    import torch  # only for runs: datasets compare without it
    weights = dict(ckpt["model"])
    run = ckpt.get("run")
    if isinstance(run, dict):
        cam = run["camera"]
        weights.setdefault("meanshape", torch.as_tensor(run["meanshape"]))
        weights.setdefault("elevation_range", torch.tensor([cam["elevation_min_deg"],
                                                            cam["elevation_max_deg"]]))
    return weights


def _compare_checkpoints(a: Path, b: Path):
    import torch  # only for runs: datasets compare without it
    ca = torch.load(a, map_location="cpu", weights_only=False)
    cb = torch.load(b, map_location="cpu", weights_only=False)
    if ca.get("step") != cb.get("step"):
        return f"step {ca.get('step')} vs {cb.get('step')}"
    wa, wb = _weights(ca), _weights(cb)
    if set(wa) != set(wb):
        return f"weights {sorted(set(wa) ^ set(wb))} in one only"
    for k in wa:
        if not torch.equal(wa[k], wb[k]):
            return f"weights {k} differ"
    return None


def compare_files(a: Path, b: Path, roots, ignore) -> str | None:
    """None if ``a`` and ``b`` hold the same (as the module docstring says), else why not."""
    if a.suffix == ".pt":
        return _compare_checkpoints(a, b)
    ta, tb = a.read_bytes(), b.read_bytes()
    if ta == tb:
        return None
    if a.suffix not in (".json", ".jsonl", ".toml", ".md"):
        return f"bytes differ ({len(ta)} vs {len(tb)} bytes)"
    sa, sb = ta.decode(), tb.decode().replace(roots[1], roots[0])
    if a.suffix == ".jsonl":
        la, lb = sa.splitlines(), sb.splitlines()
        if len(la) != len(lb):
            return f"{len(la)} vs {len(lb)} lines"
        for i, (x, y) in enumerate(zip(la, lb)):
            d = _diff_json(_masked_json(json.loads(x), ignore), _masked_json(json.loads(y), ignore))
            if d:
                return f"line {i + 1}: {d}"
        return None
    if a.suffix == ".json":
        return _diff_json(_masked_json(json.loads(sa), ignore), _masked_json(json.loads(sb), ignore))
    if a.suffix == ".toml":
        keep = [[ln for ln in s.splitlines() if not ln.startswith("started =")] for s in (sa, sb)]
        return None if keep[0] == keep[1] else "lines differ"
    return None if _TIMES.sub("<t>", sa) == _TIMES.sub("<t>", sb) else "text differs"


def _files(root: Path):
    if root.is_file():
        return {Path(root.name): root}
    return {p.relative_to(root): p for p in sorted(root.rglob("*"))
            if p.is_file() and p.name not in SKIP}


def compare(before: Path, after: Path, ignore=WALL_CLOCK):
    """(number of files compared, [(relative path, why)] of the differences)."""
    fa, fb = _files(before), _files(after)
    roots = (str(before.resolve()), str(after.resolve()))
    if before.is_file():
        fb = {Path(before.name): after}
    problems = [(str(p), "only in " + ("before" if p in fa else "after"))
                for p in sorted(set(fa) ^ set(fb))]
    for rel in sorted(set(fa) & set(fb)):
        why = compare_files(fa[rel], fb[rel], roots, ignore)
        if why:
            problems.append((str(rel), why))
    return len(set(fa) & set(fb)), problems


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("before", type=Path)
    ap.add_argument("after", type=Path)
    ap.add_argument("--ignore", action="append", default=[],
                    help="Another JSON key to leave out (besides the wall-clock ones).")
    args = ap.parse_args(argv)
    n, problems = compare(args.before, args.after, WALL_CLOCK | set(args.ignore))
    for rel, why in problems:
        print(f"DIFFERS {rel}: {why}")
    differ = sum(1 for _, why in problems if not why.startswith("only in"))
    print(f"{n} files in both: {n - differ} the same, {differ} differ; "
          f"{len(problems) - differ} in one only")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
