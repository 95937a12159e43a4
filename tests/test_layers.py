"""The package's layers point one way: a module imports only from its own layer or those below it, so
the science never depends on the nodes, the CLI or the experiment driver, and no import runs in a circle."""

import ast
from pathlib import Path

import last_ros

# lowest first; a module is named by its first component under last_ros
LAYERS = [{"contract", "language", "options", "outputs", "progress", "runs"}, {"envs"}, {"plots"}, {"segment"}, {"data"}, {"models"}, {"agent"},
          {"tvi"}, {"nodes"}, {"evaluate"}, {"rl"}, {"experiment"}, {"cli"}]
PACKAGE = Path(last_ros.__file__).parent


def layer_of(name: str) -> int:
    return next(i for i, names in enumerate(LAYERS) if name in names)


def imports(path: Path) -> set[str]:
    """The last_ros components (first name under last_ros) that a module imports, at any depth in it."""
    here = path.relative_to(PACKAGE).with_suffix("").parts
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolved against the module's own package
                base = list(here[:-1])[:len(here) - node.level]
                parts = base + (node.module.split(".") if node.module else [])
                if not parts:  # "from .. import x": x is a component, or a name of last_ros/__init__.py
                    found |= {a.name for a in node.names if (PACKAGE / a.name).is_dir()
                              or (PACKAGE / f"{a.name}.py").is_file()}
                else:
                    found.add(parts[0])
            elif node.module and node.module.startswith("last_ros."):
                found.add(node.module.split(".")[1])
        elif isinstance(node, ast.Import):
            found |= {a.name.split(".")[1] for a in node.names if a.name.startswith("last_ros.")}
    return found - {"__init__"}


def test_every_import_points_down_or_sideways():
    upward = []
    for path in sorted(PACKAGE.rglob("*.py")):
        own = path.relative_to(PACKAGE).with_suffix("").parts[0]
        if own == "__init__":
            continue
        for other in imports(path):
            if layer_of(other) > layer_of(own):
                upward.append(f"{path.relative_to(PACKAGE)} imports {other}")
    assert not upward, "\n".join(upward)


def test_every_component_has_a_layer():
    names = {p.relative_to(PACKAGE).with_suffix("").parts[0] for p in PACKAGE.rglob("*.py")} - {"__init__"}
    assert names == set().union(*LAYERS), names ^ set().union(*LAYERS)


def module_imports(path: Path) -> set[str]:
    """The last_ros modules (dotted names, files and package __init__s) a module imports, at any depth in it
    and under TYPE_CHECKING too: a name imported only for a type still ties the two files together."""
    modules = {_dotted(p) for p in PACKAGE.rglob("*.py")}
    own = _dotted(path)
    package = own if path.name == "__init__.py" else own.rsplit(".", 1)[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[:len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            named = {f"{target}.{a.name}" for a in node.names} & modules  # "from . import x": module x
            found |= named or ({target} & modules)
        elif isinstance(node, ast.Import):
            found |= {a.name for a in node.names} & modules
    return found - {own, package}


def _dotted(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def test_no_import_runs_in_a_circle_between_files():
    """Layers keep imports pointing down between components; inside one, files could still import each other
    in a circle (tvi's loss and metrics named train.py's TrainConfig, which imports them; issue 42). Any
    strongly connected set of more than one module is a circle."""
    graph = {_dotted(p): module_imports(p) for p in PACKAGE.rglob("*.py")}
    index, low, stack, on, circles = {}, {}, [], set(), []

    def visit(v):  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while not component or component[-1] != v:
                component.append(stack.pop())
                on.discard(component[-1])
            if len(component) > 1:
                circles.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    assert not circles, circles
