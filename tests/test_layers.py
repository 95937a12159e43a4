"""The package's layers point one way: a module imports only from its own layer or those below it, so
the science never depends on the nodes, the CLI or the experiment driver, and no import runs in a circle."""

import ast
from pathlib import Path

import last_ros

# lowest first; a module is named by its first component under last_ros
LAYERS = [{"contract", "language", "options", "outputs", "progress"}, {"envs"}, {"plots"}, {"segment"}, {"data"}, {"models"}, {"agent"},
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
