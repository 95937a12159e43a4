"""What the launch files (launch_scripts/*.launch.py) share. Imports `launch` only when called, so
the package stays usable where ros2launch is not installed."""

from __future__ import annotations


def fail_on_error(node):
    """A node that exits non-zero fails the whole launch (and so stops the others). ros2 launch returns
    non-zero only for an exception, so the handler raises one."""
    from launch.actions import RegisterEventHandler
    from launch.event_handlers import OnProcessExit

    def on_exit(event, _):
        if event.returncode:
            raise RuntimeError(f"{event.action.name} exited with status {event.returncode}")
    return RegisterEventHandler(OnProcessExit(target_action=node, on_exit=on_exit))


def description(arguments: dict, nodes):
    """A LaunchDescription of the declared `arguments` ({name: (default, help)}) and `nodes(arg)`, where
    `arg(name)` is an argument's value as text."""
    from launch import LaunchDescription
    from launch.actions import DeclareLaunchArgument, OpaqueFunction
    from launch.substitutions import LaunchConfiguration

    def opaque(context):
        return nodes(lambda name: LaunchConfiguration(name).perform(context))

    return LaunchDescription(
        [DeclareLaunchArgument(name, default_value=default, description=text)
         for name, (default, text) in arguments.items()]
        + [OpaqueFunction(function=opaque)])
