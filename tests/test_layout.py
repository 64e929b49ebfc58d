"""The house rules that a reader of the code relies on, checked from the
source: no import circle between modules, no function over 80 lines (the
procedural generators' straight-line recipes aside), and every import made
inside a function says why (a comment on its line or above its run of imports)."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("s3d_data", "s3d_model")
MAX_LINES = 80


def _modules():
    out = {}
    for pkg in PACKAGES:
        for p in sorted((ROOT / pkg).rglob("*.py")):
            parts = p.relative_to(ROOT).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = p
    return out


MODULES = _modules()


def _imported(name, path):
    """The package modules that module ``name`` imports, anywhere in its file."""
    base = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            prefix = base[:len(base) - node.level + 1] if node.level else []
            mod = ".".join(prefix + ([node.module] if node.module else []))
            targets = [mod] + [f"{mod}.{a.name}" for a in node.names]
        else:
            continue
        found |= {t for t in targets if t in MODULES and t != name}
    return found


def import_cycles(graph):
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, cycles, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return cycles


def test_import_cycle_finder_finds_one():
    assert import_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert import_cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_circle():
    graph = {name: _imported(name, path) for name, path in MODULES.items()}
    assert import_cycles(graph) == []


def _functions():
    for name, path in MODULES.items():
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                yield name, path, node


def test_no_function_over_80_lines():
    long = [f"{name}.{node.name}: {node.end_lineno - node.lineno + 1} lines"
            for name, _, node in _functions()
            if node.end_lineno - node.lineno + 1 > MAX_LINES
            # A procedural generator is one recipe: split, it would only scatter.
            and not (name.startswith("s3d_data.procedural.") and node.name == "generate")]
    assert long == []


def test_imports_inside_functions_say_why():
    silent = set()
    for name, path, fn in _functions():
        lines = path.read_text().splitlines()
        for node in ast.walk(fn):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                here = lines[node.lineno - 1]
                j = node.lineno - 2  # a comment above a run of imports covers the run
                while j >= 0 and (not lines[j].strip()
                                  or lines[j].strip().startswith(("import ", "from "))):
                    j -= 1
                if "#" not in here and not lines[j].strip().startswith("#"):
                    silent.add(f"{path.relative_to(ROOT)}:{node.lineno}")
    assert sorted(silent) == []
