"""Start-up bench: what ``s3d-data render`` pays before and after its models.

    .venv/bin/python bench/startup.py [--models 30] [--workers 2] [--repeats 2]

Each variant is a fresh process that imports the pipeline and calls
``dataset.render_dataset`` on the first ``--models`` procedural mugs, one
after another, alternating, ``--repeats`` times:

- ``probe + fork server``: ``--backend auto`` before commit 11aa502: the
  backend probe (``render.resolve_backend("auto")``, a child process), then
  workers from the fork server (a second thread runs in the process, which
  makes it unsafe to fork);
- ``fork server``: ``--backend egl``, workers from the fork server;
- ``fork``: ``--backend egl``, workers forked;
- ``auto``: ``--backend auto`` as ``s3d-data render`` runs it now (forked
  workers that resolve the backend themselves).

Columns (seconds): the process's imports, the call until the first model's
result, the whole call, the whole process.  Prints a markdown table.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

RUNNER = """
import json, shutil, sys, tempfile, threading, time
t0 = time.perf_counter()
sys.path.insert(0, {root!r})
from s3d_data import dataset, executors, render
from s3d_data.pipeline import resolve_spec
from s3d_data.specs import load_spec
t_import = time.perf_counter() - t0
marks = {{}}
_map = executors.LocalExecutor.map

def timed_map(self, refs):
    for k, res in enumerate(_map(self, refs)):
        if k == 0:
            marks["first"] = time.perf_counter() - marks["start"]
        yield res

executors.LocalExecutor.map = timed_map
if __name__ == "__main__":
    variant = {variant!r}
    if "fork server" in variant:
        threading.Thread(target=time.sleep, args=(600,), daemon=True).start()
    out = tempfile.mkdtemp(prefix="s3d-startup-")
    spec = resolve_spec(load_spec({spec!r}), limit={models})
    marks["start"] = time.perf_counter()
    backend = ("auto" if variant == "auto" else
               render.resolve_backend("auto") if variant.startswith("probe") else "egl")
    dataset.render_dataset(spec, out, workers={workers}, backend=backend, progress=False)
    call = time.perf_counter() - marks["start"]
    shutil.rmtree(out, ignore_errors=True)
    print(json.dumps({{"import": t_import, "first": marks["first"], "call": call}}))
"""

VARIANTS = ("probe + fork server", "fork server", "fork", "auto")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", type=int, default=30)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    rows = {v: [] for v in VARIANTS}
    spec = str(ROOT / "render_specs" / "mug.toml")
    for _ in range(args.repeats):
        for v in VARIANTS:
            code = RUNNER.format(root=str(ROOT), variant=v, spec=spec, models=args.models,
                                 workers=args.workers)
            path = Path(tempfile.mkdtemp(prefix="s3d-startup-")) / "run.py"
            path.write_text(code)
            t = time.perf_counter()
            proc = subprocess.run([sys.executable, str(path)], capture_output=True, text=True)
            total = time.perf_counter() - t
            if proc.returncode != 0:
                raise SystemExit(f"{v}: {proc.stderr[-2000:]}")
            rec = json.loads(proc.stdout.strip().splitlines()[-1])
            rec["total"] = total
            rows[v].append(rec)
            print(f"# {v}: " + ", ".join(f"{k} {x:.2f}" for k, x in rec.items()), flush=True)
    print(f"\n{args.models} procedural mugs, {args.workers} workers, seconds (each run):\n")
    print("| workers start | imports | first result | whole call | whole process |")
    print("|---|---|---|---|---|")
    for v in VARIANTS:
        cells = [", ".join(f"{r[k]:.2f}" for r in rows[v]) for k in ("import", "first", "call", "total")]
        print(f"| {v} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
