"""The code's layout: layers that import only downwards, no import circle, modules of a size
a reader takes in at once. Read from the source with ast; nothing is imported."""

import ast
import pathlib

ROOT = pathlib.Path(__file__).resolve().parent.parent
# Each package (or folder of scripts) and the layer it stands in: a module imports only from its
# own layer's package or from lower layers. student and experiments are siblings over teacher:
# neither reads the other; the scripts and benchmarks stand on top, and nothing imports them.
LAYERS = {"pentapede": 0, "teacher": 1, "student": 2, "experiments": 2, "scripts": 3,
          "benchmarks": 3}  # fmt: skip
MAX_LINES = 500


def _module_name(path):
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules():
    return {
        _module_name(p): p for package in LAYERS for p in sorted((ROOT / package).rglob("*.py"))
    }


def _lazy_tables(modules):
    """Per package, its ``_LAZY`` table (name -> the module it loads on first use, PEP 562): a
    ``from package import name`` reaches that module, though no import statement names it."""
    tables = {}
    for name, path in modules.items():
        if path.name != "__init__.py":
            continue
        for node in ast.parse(path.read_text(), str(path)).body:
            if isinstance(node, ast.Assign) and any(
                isinstance(t, ast.Name) and t.id == "_LAZY" for t in node.targets
            ):
                tables[name] = ast.literal_eval(node.value)
    return tables


def _imports(name, path, modules, lazy):
    """The project modules that `name` imports (at any depth of its code, lazy imports too:
    imports inside functions, names a package's ``_LAZY`` table loads, and
    ``importlib.import_module`` of a constant name)."""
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
                f"{base}.{a.name}"
                if f"{base}.{a.name}" in modules
                else lazy.get(base, {}).get(a.name, base)
                for a in node.names
            ]
        elif (
            isinstance(node, ast.Call)
            and getattr(node.func, "attr", getattr(node.func, "id", None)) == "import_module"
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
        ):
            targets = [node.args[0].value]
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
    lazy = _lazy_tables(modules)
    return {name: _imports(name, path, modules, lazy) for name, path in modules.items()}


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
    # A name from a package's _LAZY table counts as an import of the module that holds it
    # (_imports), so a circle through a lazily loaded name is seen; the package node itself
    # stands for its __init__'s own imports alone, which load nothing on import.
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
    long = {
        str(p.relative_to(ROOT)): n
        for p in paths
        if (n := len(p.read_text().splitlines())) > MAX_LINES
    }
    assert not long, f"modules over {MAX_LINES} lines: {long}"
