"""The package declares what it imports: setup.py's install_requires names every third-party module the
code imports (ROS 2 aside: package.xml holds it), and the pinned versions ./last installs fall inside
those ranges."""

import ast
import sys
from pathlib import Path

from packaging.requirements import Requirement

import last_ros

ROOT = Path(last_ros.__file__).parent.parent
# modules that come with ROS 2 (a ROS install or the ros-jazzy wheels), declared in package.xml
ROS = {"rclpy", "launch", "launch_ros", "ament_index_python", "rcl_interfaces", "lifecycle_msgs", "std_msgs", "sensor_msgs",
       "builtin_interfaces", "last_ros_msgs"}
DISTRIBUTION = {"yaml": "pyyaml", "mcap_ros2": "mcap-ros2-support", "PIL": "pillow"}  # import name -> distribution, where they differ


def _setup_call() -> ast.Call:
    tree = ast.parse((ROOT / "setup.py").read_text())
    return next(n for n in ast.walk(tree) if isinstance(n, ast.Call) and getattr(n.func, "id", "") == "setup")


def _requires() -> dict[str, Requirement]:
    keyword = next(k for k in _setup_call().keywords if k.arg == "install_requires")
    return {(r := Requirement(ast.literal_eval(e))).name.lower(): r for e in keyword.value.elts}


def _imported() -> set[str]:
    found = set()
    for path in (ROOT / "last_ros").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                found |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
                found.add(node.module.split(".")[0])
    return found - set(sys.stdlib_module_names) - ROS - {"last_ros"}


def test_install_requires_names_every_third_party_import():
    wanted = {DISTRIBUTION.get(m, m).replace("_", "-").lower() for m in _imported()}
    declared = set(_requires())
    assert wanted <= declared, f"imported but not in install_requires: {sorted(wanted - declared)}"
    assert declared - {"setuptools"} <= wanted, f"declared but never imported: {sorted(declared - wanted - {'setuptools'})}"


def test_package_xml_declares_every_ros_package_imported():
    """The ROS 2 packages the code and the launch files import are package.xml's exec_depends (it imported
    `launch` without declaring it)."""
    import re

    found = set()
    for path in [*(ROOT / "last_ros").rglob("*.py"), *(ROOT / "launch_scripts").glob("*.py")]:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                found |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
                found.add(node.module.split(".")[0])
    declared = set(re.findall(r"<exec_depend>([\w-]+)</exec_depend>", (ROOT / "package.xml").read_text()))
    assert found & ROS <= declared, f"imported but not in package.xml: {sorted((found & ROS) - declared)}"


def test_the_pinned_versions_satisfy_the_declared_ranges():
    pins = {}
    for line in (ROOT / "requirements" / "base.txt").read_text().splitlines():
        line = line.split("#")[0].strip()
        if "==" in line:
            name, version = line.split("==")
            pins[name.lower()] = version
    for name, req in _requires().items():
        if name == "setuptools":
            continue
        assert name in pins, f"{name}: required by setup.py, not pinned in requirements/base.txt"
        assert req.specifier.contains(pins[name], prereleases=True), f"{name}=={pins[name]} is outside {req}"


def test_the_foxglove_layout_names_topics_and_fields_the_eval_team_publishes():
    """viewers/foxglove_eval_layout.json is for a team in /e0 (eval.launch.py namespace:=e0, eval_plain.py --namespace e0): every
    topic a panel names is a contract topic there and every field it plots is in that topic's message (a renamed
    field fails here, not in a viewer). viewers/check_bag.mjs checks the same against a real bag with Foxglove's
    own decoder (npm, not run here)."""
    import importlib
    import json

    from last_ros import contract

    def get_message(name):  # "pkg/msg/Name" -> the generated class
        pkg, _, cls = name.split("/")
        return getattr(importlib.import_module(f"{pkg}.msg"), cls)

    layout = json.loads((ROOT / "viewers" / "foxglove_eval_layout.json").read_text())
    named = []
    for panel, config in layout["configById"].items():
        named += [config["imageMode"]["imageTopic"]] if "imageMode" in config else []
        named += [config["topicPath"]] if "topicPath" in config else []
        named += [p["value"] for p in config.get("paths", [])]
    assert len(named) >= 6 and contract.IMAGE in {n.split(".")[0].rsplit("/", 1)[1] for n in named}
    for value in named:
        topic, *fields = value.split(".")
        ns, name = topic.rsplit("/", 1)
        assert ns == "/e0" and name in contract.TYPES, value
        msg = get_message(contract.TYPES[name])
        for f in fields:
            types = msg.get_fields_and_field_types()
            assert f in types, f"{value}: {msg.__name__} has no field {f} ({', '.join(types)})"
            msg = get_message(types[f].replace("/", "/msg/", 1)) if "/" in types[f] else None
    # the layout's panels are all placed
    placed, stack = set(), [layout["layout"]]
    while stack:
        node = stack.pop()
        if isinstance(node, str):
            placed.add(node)
        else:
            stack += [node["first"], node["second"]]
    assert placed == set(layout["configById"])


def test_every_repository_path_the_docs_cite_exists():
    """pretrained/README.md cited a folder the repository does not hold (issue 40, point 7), and the README
    a module that had moved: every `path` in backticks under one of the repository's own folders exists."""
    import re

    roots = ("docs/", "pretrained/", "launch_scripts/", "tests/", "last_ros/", "viewers/", "bench/", "msg_schemas/")
    docs = [ROOT / "README.md", ROOT / "pretrained" / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    missing = []
    for doc in docs:
        for m in re.finditer(r"`([^`\s]+)`", doc.read_text()):
            path = m.group(1).split(":")[0].rstrip(".,)")
            if path.startswith(roots) and not any(c in path for c in "*<>{}$") and not (ROOT / path).exists():
                missing.append(f"{doc.relative_to(ROOT)}: {path}")
    assert not missing, missing
