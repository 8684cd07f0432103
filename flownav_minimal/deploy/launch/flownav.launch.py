"""Launch one FlowNav node (create_topomap, navigate or explore) with its parameter file.

    ros2 launch flownav.launch.py mode:=navigate checkpoint:=/path/to/export topomap:=/path/to/map

Arguments: mode, params_file (default: the package's config/turtlebot4.yaml), checkpoint and
topomap (override the file when given), namespace (e.g. robot1 for a namespaced TurtleBot 4:
the node's relative topics become /robot1/...), python (the interpreter that has
flownav_minimal; default: the active venv's). The node runs as `python -m flownav_minimal.deploy MODE`, so the
package needs no colcon build. Imports of `launch` stay inside the functions: this file can be
read (and its command tested) without ROS.
"""

import os
import sys
from pathlib import Path

MODES = ("create_topomap", "navigate", "explore")
DEFAULT_PARAMS = str(Path(__file__).resolve().parents[1] / "config" / "turtlebot4.yaml")


def default_python() -> str:
    venv = os.environ.get("VIRTUAL_ENV")
    return str(Path(venv) / "bin" / "python") if venv else sys.executable


def node_command(mode: str, params_file: str, python: str, checkpoint: str = "", topomap: str = "",
                 namespace: str = "") -> list:
    """The command line of the node process."""
    if mode not in MODES:
        raise ValueError(f"mode:={mode!r}: choose one of {MODES}")
    if namespace.strip("/") != namespace.strip("/").replace(" ", "") or "//" in namespace:
        raise ValueError(f"namespace:={namespace!r}: a ROS namespace such as robot1")
    cmd = [python, "-m", "flownav_minimal.deploy", mode, "--ros-args", "-r", f"__node:={mode}"]
    if namespace.strip("/"):
        cmd += ["-r", f"__ns:=/{namespace.strip('/')}"]
    cmd += ["--params-file", params_file]
    for name, value in (("checkpoint", checkpoint), ("topomap", topomap)):
        if value:
            cmd += ["-p", f"{name}:={value}"]
    return cmd


def _launch_node(context):
    from launch.actions import ExecuteProcess

    def arg(name: str) -> str:
        return context.launch_configurations.get(name, "")

    cmd = node_command(arg("mode"), arg("params_file"), arg("python"), arg("checkpoint"), arg("topomap"),
                       arg("namespace"))
    # SIGINT first (the node publishes zero velocity), SIGTERM only if it has not exited.
    return [ExecuteProcess(cmd=cmd, name=arg("mode"), output="screen", emulate_tty=True,
                           sigterm_timeout="5")]


def generate_launch_description():
    from launch import LaunchDescription
    from launch.actions import DeclareLaunchArgument, OpaqueFunction

    return LaunchDescription([
        DeclareLaunchArgument("mode", default_value="navigate", choices=list(MODES),
                              description="which node to run"),
        DeclareLaunchArgument("params_file", default_value=DEFAULT_PARAMS,
                              description="ROS 2 parameter file"),
        DeclareLaunchArgument("checkpoint", default_value="",
                              description="checkpoint file, run directory or export folder"),
        DeclareLaunchArgument("topomap", default_value="", description="topological map folder"),
        DeclareLaunchArgument("namespace", default_value="",
                              description="robot namespace, e.g. robot1 (topics become /robot1/...)"),
        DeclareLaunchArgument("python", default_value=default_python(),
                              description="python with flownav_minimal installed"),
        OpaqueFunction(function=_launch_node),
    ])
