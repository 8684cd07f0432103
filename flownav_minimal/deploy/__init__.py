"""TurtleBot 4 deployment (ROS 2 Humble): the same `Navigator` the simulator runs.

    core.py       RobotLoop: frames + a clock -> safe velocity commands (all the safety rules);
                  TopomapRecorder; decode_image for sensor_msgs Image / CompressedImage
    params.py     DeployParams (the nodes' ROS parameters), load_model, build_navigator
    replay.py     dry run: a ROS 2 bag through RobotLoop offline (rosbags, no ROS)
    ros_nodes.py  the rclpy nodes create_topomap, navigate, explore (rclpy imported inside)
    config/turtlebot4.yaml      parameters, ROS 2 parameter-file layout
    launch/flownav.launch.py    ros2 launch ... mode:=navigate|explore|create_topomap
    README.md     quick start on a TurtleBot 4 and a laptop

Nothing imported here needs ROS; the nodes run as `python -m flownav_minimal.deploy MODE`.
"""

from pathlib import Path

from .core import Command, RobotLoop, TickResult, TopomapRecorder, decode_image, safe_command
from .params import DeployParams, build_navigator, load_model, load_topomap

PARAMS_FILE = Path(__file__).parent / "config" / "turtlebot4.yaml"
LAUNCH_FILE = Path(__file__).parent / "launch" / "flownav.launch.py"

__all__ = ["Command", "DeployParams", "LAUNCH_FILE", "PARAMS_FILE", "RobotLoop", "TickResult",
           "TopomapRecorder", "build_navigator", "decode_image", "load_model", "load_topomap",
           "safe_command"]
