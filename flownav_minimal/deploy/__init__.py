"""TurtleBot 4 deployment (ROS 2 Humble): the same `Navigator` the simulator runs.

    core.py       RobotLoop: frames, safety inputs + a monotonic clock -> safe velocity commands
                  (all the safety rules); InferenceWorker; TopomapRecorder; decode_image
    runtime.py    the torch-free runtime: an ONNX export on onnxruntime, numpy Euler / DDPM
    params.py     DeployParams (the nodes' ROS parameters), load_model, build_navigator
    torch_backend.py  a PyTorch checkpoint or TorchScript export behind the same interface
    replay.py     dry run: a ROS 2 bag through RobotLoop offline (rosbags, no ROS)
    ros_nodes.py  the rclpy nodes create_topomap, navigate, explore (rclpy imported inside)
    config/turtlebot4.yaml      parameters, ROS 2 parameter-file layout
    launch/flownav.launch.py    ros2 launch ... mode:=navigate|explore|create_topomap
    README.md     quick start on a TurtleBot 4 and a laptop

Nothing imported here needs ROS or torch; the nodes run as `python -m flownav_minimal.deploy MODE`.
"""

from pathlib import Path

from .core import (
    Command,
    InferenceWorker,
    RobotLoop,
    SafetyConfig,
    TickResult,
    TopomapRecorder,
    decode_image,
    safe_command,
)
from .params import DeployParams, build_navigator, load_model, load_topomap, make_policy

PARAMS_FILE = Path(__file__).parent / "config" / "turtlebot4.yaml"
LAUNCH_FILE = Path(__file__).parent / "launch" / "flownav.launch.py"

TWIST_MUX_FILE = Path(__file__).parent / "config" / "twist_mux.yaml"

__all__ = ["Command", "DeployParams", "InferenceWorker", "LAUNCH_FILE", "PARAMS_FILE", "RobotLoop",
           "SafetyConfig", "TWIST_MUX_FILE", "TickResult", "TopomapRecorder", "build_navigator",
           "decode_image", "load_model", "load_topomap", "make_policy", "safe_command"]
