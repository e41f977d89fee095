"""The code's layout: layers that import only downwards, no import circle, modules of a size
a reader takes in at once. Read from the source with ast; nothing is imported."""

import ast
import pathlib

ROOT = pathlib.Path(__file__).resolve().parent.parent
# Each package and the layer it stands in: a module imports only from its own layer's package or
# from lower layers. student and experiments are siblings over teacher: neither reads the other.
LAYERS = {"pentapede": 0, "teacher": 1, "student": 2, "experiments": 2}
MAX_LINES = 500


def _module_name(path):
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules():
    return {
        _module_name(p): p for package in LAYERS for p in sorted((ROOT / package).rglob("*.py"))
    }


def _imports(name, path, modules):
    """The project modules that `name` imports (at any depth of its code, lazy imports too)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            targets = [
                f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names
            ]
        else:
            continue
        for target in targets:
            while target and target not in modules:
                target = target.rpartition(".")[0]
            if target and target != name:
                found.add(target)
    return found


def _graph():
    modules = _modules()
    return {name: _imports(name, path, modules) for name, path in modules.items()}


def test_imports_run_down_the_layers_only():
    wrong = []
    for name, targets in _graph().items():
        top = name.split(".")[0]
        for target in targets:
            other = target.split(".")[0]
            if other != top and LAYERS[other] >= LAYERS[top]:
                wrong.append(f"{name} -> {target}")
    assert not wrong, "imports up or across a layer:\n" + "\n".join(sorted(wrong))


def test_the_import_graph_has_no_circle():
    graph = _graph()
    # A package's __init__ re-exporting its modules is not a circle of ideas: a module that
    # imports its own package's name reaches its siblings through it, so only edges between
    # modules count, and a package name stands for its __init__ alone.
    state, circles = {}, []

    def visit(node, trail):
        state[node] = "open"
        for nxt in sorted(graph[node]):
            if state.get(nxt) == "open":
                circles.append(" -> ".join(trail[trail.index(nxt) :] + [nxt]))
            elif nxt not in state:
                visit(nxt, trail + [nxt])
        state[node] = "done"

    for node in sorted(graph):
        if node not in state:
            visit(node, [node])
    assert not circles, "import circles:\n" + "\n".join(circles)


def test_no_module_is_over_about_500_lines():
    paths = [p for package in LAYERS for p in (ROOT / package).rglob("*.py")]
    paths += list((ROOT / "scripts").rglob("*.py")) + list((ROOT / "benchmarks").rglob("*.py"))
    long = {
        str(p.relative_to(ROOT)): n
        for p in paths
        if (n := len(p.read_text().splitlines())) > MAX_LINES
    }
    assert not long, f"modules over {MAX_LINES} lines: {long}"
