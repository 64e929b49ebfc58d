"""scripts/same_behaviour.py, the before/after check of a refactoring: it
must see a changed byte or value, and only those."""

import importlib.util
import json
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "same_behaviour.py"
spec = importlib.util.spec_from_file_location("same_behaviour", SCRIPT)
same = importlib.util.module_from_spec(spec)
spec.loader.exec_module(same)


def _tree(root: Path, loss=0.5, elapsed=1.0, shard=b"tar", extra=None):
    (root / "data" / "shards").mkdir(parents=True)
    (root / "data" / "shards" / "train-00000.tar").write_bytes(shard)
    (root / "data" / "manifest.json").write_text(json.dumps({"spec": {"seed": 0},
                                                             "dataset": str(root / "data")}))
    lines = [{"step": 1, "loss": loss, "elapsed_s": elapsed, "steps_per_s": 2 / elapsed}]
    (root / "run").mkdir()
    (root / "run" / "metrics.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
    (root / "run" / "config.toml").write_text(f'steps = 6\nstarted = "{elapsed}"\n')
    (root / "run" / "report.md").write_text(f"Evaluated on cpu in {elapsed:.1f} s.\n")
    if extra:
        (root / extra).write_text("x")
    return root


def test_the_same_up_to_wall_clock_and_folder(tmp_path):
    a = _tree(tmp_path / "a")
    b = _tree(tmp_path / "b", elapsed=7.5)  # other wall times, other absolute paths
    n, problems = same.compare(a, b)
    assert n == 5 and problems == []
    assert same.main([str(a), str(b)]) == 0


def test_a_changed_value_byte_or_file_is_reported(tmp_path):
    a = _tree(tmp_path / "a")
    for name, kw in [("loss", {"loss": 0.50000001}), ("shard", {"shard": b"taR"}),
                     ("extra", {"extra": "new.txt"})]:
        b = _tree(tmp_path / name, **kw)
        _, problems = same.compare(a, b)
        assert len(problems) == 1, (name, problems)
    assert same.main([str(a), str(tmp_path / "loss")]) == 1
