"""A node's parameters as a dataclass whose fields are `option()`s, as every CLI config (last_ros/options.py):
the field's name, default and help, and its `bounds` (a range, or ONE_OR_LIST). Declared with their ranges
as read-only ROS parameters, their errors, and the --help text printed from them."""

from __future__ import annotations

import dataclasses
import re
import sys
from collections.abc import Callable, Iterator


def fields(parameters) -> Iterator[tuple[str, object, str, object]]:
    """(name, default, help, bounds or None) of each field of a parameters dataclass, in order."""
    defaults = parameters()
    for f in dataclasses.fields(parameters):
        yield f.name, getattr(defaults, f.name), f.metadata["help"], f.metadata.get("bounds")


class ParameterError(ValueError):
    """A node parameter that cannot work; reported at start-up."""


def declare(node, parameters, writable=()) -> Callable[[str], object]:
    """Declare a node's PARAMETERS (a dataclass of `option(default, help, bounds=...)`); returns a getter. A range
    is part of the descriptor (ros2 param describe shows it), and a value outside it at start-up is a
    ParameterError naming the parameter and its value. A parameter is read once, at start-up, so it is
    read-only (`ros2 param set` is refused instead of answering "successful" and changing nothing), except
    the `writable` ones, which a managed node reads again at each configure."""
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
    from rclpy.exceptions import InvalidParameterValueException

    for name, default, text, bounds in fields(parameters):
        descriptor = ParameterDescriptor(description=text, read_only=name not in writable)
        if bounds == ONE_OR_LIST:
            descriptor.dynamic_typing = True  # a value or a list of them: checked by one_or_list()
        elif bounds:
            low, high = bounds
            if isinstance(default, float):
                descriptor.floating_point_range = [FloatingPointRange(from_value=float(low), to_value=float(high))]
            else:
                descriptor.integer_range = [IntegerRange(from_value=low, to_value=high, step=1)]
        try:
            node.declare_parameter(name, default, descriptor)
        except InvalidParameterValueException as exc:  # outside its range
            given = re.search(r"value \((.*?)\) for parameter", str(exc))
            raise ParameterError(f"parameter {name}{'=' + given.group(1) if given else ''}: must be "
                                 f"{within(bounds)}") from None
    return lambda name: node.get_parameter(name).value


ONE_OR_LIST = "one or a list"  # a parameter that takes a value or a list of values of one type


def one_or_list(value, kind: type, name: str) -> list:
    """An ONE_OR_LIST parameter's value as a non-empty list of `kind`."""
    values = list(value) if isinstance(value, (list, tuple)) else [value]
    if not values or not all(isinstance(v, kind) and not isinstance(v, bool) for v in values):
        raise ParameterError(f"parameter {name}={value!r}: expected a {kind.__name__} or a list of them")
    return values


INT_MAX = 2**63 - 1  # an integer parameter is an int64
ANY = (0, INT_MAX)  # a count or a seed: 0 and up
POSITIVE = (1, INT_MAX)


def within(bounds) -> str:
    if bounds == ONE_OR_LIST:
        return "one or a list"
    low, high = bounds
    return f">= {low}" if high in (INT_MAX, float("inf")) else f"in [{low}, {high}]"


def usage(node_class) -> str:
    """What --help prints: the node's summary and its parameters with their defaults."""
    doc = (sys.modules[node_class.__module__].__doc__ or "").strip()
    exe = node_class.__module__.rsplit(".", 1)[-1]
    lines = [doc.split("\n\n")[0], "", f"usage: ros2 run last_ros {exe} [--ros-args -p name:=value ...]", "",
             "parameters:"]
    for name, default, text, bounds in fields(node_class.PARAMETERS):
        limits = f", {within(bounds)}" if bounds else ""
        lines.append(f"  {name:<22} {text} (default: {default!r}{limits})")
    return "\n".join(lines)
