"""ROS 2 message definitions as MCAP `ros2msg` schemas, without importing ROS.

A schema is the type's .msg text followed, for each nested type, by a line of
80 '=', 'MSG: pkg/Type' and that type's .msg text (the rosbag2 convention).
The .msg files are found under `<prefix>/share/<pkg>/msg/` for each prefix of
AMENT_PREFIX_PATH (colcon's install prefixes, the ROS install or the venv).
"""

from __future__ import annotations

import os
import re
from pathlib import Path

PRIMITIVES = {
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
    "int32", "uint32", "int64", "uint64", "string", "wstring",
}
SEPARATOR = "=" * 80


class SchemaNotFound(FileNotFoundError):
    pass


def find_msg(type_name: str, prefixes: list[str] | None = None) -> Path:
    """The .msg file of 'pkg/msg/Type' (or 'pkg/Type')."""
    pkg, _, name = type_name.replace("/msg/", "/").partition("/")
    if prefixes is None:
        prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    for prefix in prefixes:
        path = Path(prefix) / "share" / pkg / "msg" / f"{name}.msg"
        if path.is_file():
            return path
    raise SchemaNotFound(
        f"no definition of {type_name} under share/{pkg}/msg/ in AMENT_PREFIX_PATH "
        f"({os.pathsep.join(prefixes) or 'unset'}); source the workspace's install/setup.bash"
    )


def _dependencies(pkg: str, text: str) -> list[str]:
    deps = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        ftype = line.split()[0]  # constants are always primitive, so need no case
        base = re.sub(r"\[.*\]$", "", ftype)
        base = re.sub(r"<=\d+$", "", base)
        if base in PRIMITIVES:
            continue
        if base == "Header":
            base = "std_msgs/Header"
        deps.append(base if "/" in base else f"{pkg}/{base}")
    return deps


def ros2msg_schema(type_name: str, prefixes: list[str] | None = None) -> str:
    """The full ros2msg schema text of `type_name`, every nested definition included."""
    pkg = type_name.split("/", 1)[0]
    text = find_msg(type_name, prefixes).read_text()
    parts, seen = [text.rstrip("\n")], set()
    queue = _dependencies(pkg, text)
    while queue:
        dep = queue.pop(0)
        if dep in seen:
            continue
        seen.add(dep)
        dep_text = find_msg(dep, prefixes).read_text()
        parts.append(f"{SEPARATOR}\nMSG: {dep}\n{dep_text.rstrip(chr(10))}")
        queue.extend(_dependencies(dep.split("/", 1)[0], dep_text))
    return "\n".join(parts) + "\n"
