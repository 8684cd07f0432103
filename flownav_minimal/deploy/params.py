"""The deployment parameters (ROS parameters of the nodes), and what they build.

`DeployParams` lists every parameter with its TurtleBot 4 (ROS 2 Humble) default. The nodes
declare exactly these fields as ROS parameters; `config/turtlebot4.yaml` sets them in ROS 2's
parameter-file layout:

    /**:                       # every node, in any namespace
      ros__parameters: {image_topic: ..., max_v: ..., ...}
    navigate:                  # one node, by name (outside a namespace); wins over /**
      ros__parameters: {topomap: ...}

`DeployParams.from_yaml(path, node)` reads such a file without ROS, with the same precedence.
`load_model` and `build_navigator` turn the parameters into the `Navigator` that `RobotLoop`
drives. Nothing here imports ROS, and nothing imports torch unless the parameters name a
PyTorch checkpoint or a TorchScript export: an ONNX export runs on `runtime.OnnxFlowNav`.

Topic names are relative, so that a node started in namespace /robot1 (launch argument
`namespace:=robot1`) talks to /robot1/cmd_vel_flownav, /robot1/oakd/..., as a namespaced
TurtleBot 4 names them.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..navigator import CONTROLLERS, SAMPLE_CHOICES, Navigator, RobotConfig, TopoMap
from .core import SafetyConfig
from .runtime import OnnxFlowNav, OnnxStreamingPolicy, read_manifest

MODES = ("create_topomap", "navigate", "explore")
IMAGE_TYPES = ("auto", "image", "compressed")
QOS = ("sensor_data", "reliable")


@dataclass
class DeployParams:
    """Every parameter of the nodes. Defaults: TurtleBot 4 on ROS 2 Humble."""

    # --- topics -------------------------------------------------------------------------------
    image_topic: str = "oakd/rgb/preview/image_raw"  # the OAK-D's RGB preview (sensor_msgs/Image)
    # "image" (sensor_msgs/Image), "compressed" (sensor_msgs/CompressedImage), or "auto":
    # compressed when the topic name ends in /compressed (image_transport's convention)
    image_type: str = "auto"
    # "sensor_data": best effort, keep last 5 (rclpy's qos_profile_sensor_data), the camera
    # default; "reliable": RELIABLE / KEEP_LAST 10, as the FlowNav ROS 2 branch subscribed
    qos: str = "sensor_data"
    # geometry_msgs/Twist on Humble: an input of twist_mux (config/twist_mux.yaml), which puts
    # teleoperation above it and writes cmd_vel; set "cmd_vel" to drive the robot directly
    cmd_vel_topic: str = "cmd_vel_flownav"
    frame_id: str = "base_link"  # frame of the published samples, path and waypoint

    # --- the robot's own inputs; "" switches one off -----------------------------------------
    enable_topic: str = "flownav/enable"  # std_msgs/Bool, the dead-man: motion only while true arrives
    clear_service: str = "flownav/clear"  # std_srvs/Trigger: the operator clears a hazard / stuck stop
    teleop_topic: str = "cmd_vel_teleop"  # geometry_msgs/Twist of the operator: this node yields
    hazard_topic: str = "hazard_detection"  # irobot_create_msgs/HazardDetectionVector (sensor-data QoS)
    dock_topic: str = "dock_status"  # irobot_create_msgs/DockStatus: no motion while docked
    odom_topic: str = "odom"  # nav_msgs/Odometry: progress for the stuck check

    # --- the controller (navigator.RobotConfig) -----------------------------------------------
    max_v: float = 0.1  # m/s; FlowNav's TurtleBot 4 branch (NoMaD's robot.yaml: 0.2)
    max_w: float = 0.2  # rad/s; FlowNav's TurtleBot 4 branch (NoMaD: 0.4)
    # Hz of the control loop. Each tick adds the newest frame to the context, so the rate is
    # also the spacing of the T_o + 1 context frames: 4 Hz is the GNM datasets' frame rate
    # (NoMaD's robot.yaml); the FlowNav branch ran 15 Hz on a laptop GPU.
    rate_hz: float = 4.0
    waypoint_index: int = 2  # which predicted waypoint the controller tracks
    # "arc": drive the arc through the waypoint at the plan's pace (waypoints context-spacing
    # frames of 4 Hz data apart); "pd": NoMaD's pd_controller, as if it were one tick ahead
    controller: str = "arc"
    # s, time constant of the low-pass on (v, w) (navigator.CommandSmoother); 0: none, as upstream
    smoothing_s: float = 0.35

    # --- safety (core.SafetyConfig; seconds of the monotonic clock) -------------------------------
    camera_timeout_s: float = 0.5  # no frame for longer: zero velocity, context refills
    plan_timeout_s: float = 0.75  # watchdog: a plan made from an older frame is not driven
    require_enable: bool = True  # no enable message for enable_timeout_s (or false): no motion
    enable_timeout_s: float = 0.5
    teleop_timeout_s: float = 0.5  # a teleop Twist keeps this node silent for this long
    max_runtime_s: float = 600.0  # stop for good after this long; 0 = no limit
    stuck_timeout_s: float = 3.0  # forward without odometry progress this long: stop; 0 = off
    stuck_distance_m: float = 0.03
    zero_repeats: int = 3  # zeros published when stopping, then silence

    # --- the policy ---------------------------------------------------------------------------
    checkpoint: str = ""  # a checkpoint file, a run directory, or an export folder (manifest.json)
    device: str = "cpu"  # "cpu", "cuda", "cuda:1"; an export runs on onnxruntime's providers
    steps: int = 2  # K: Euler steps (CFM) or denoising steps (DDPM; NoMaD used 10)
    num_samples: int = 8  # trajectories sampled per tick
    # which sample to execute: "consistent" (the one nearest the previous tick's plan), "mean"
    # (the mean of the samples), "medoid" (the middle of the samples), "random", or "first"
    # (upstream, whose turn can flip sides between ticks); SAMPLE_CHOICES
    choose: str = "consistent"
    # navigate: classifier-free guidance weight w (model.guided), v_masked + w (v_goal - v_masked)
    # at every step, from the goal-masked context of the same frames; 1: none (upstream); 3: the
    # simulator's default (closed_loop.EpisodeConfig.guidance, measured there)
    guidance: float = 3.0
    seed: int = 0  # of the sampling noise
    threads: int = 0  # CPU threads for inference; 0 = the library's default
    jit: bool = True  # on a CPU, run a checkpoint through policy.accelerate (traced, frozen)
    # ticks between two context frames (rate_hz / context_spacing is the context's frame rate);
    # 0: the model's training spacing (its context_spacing frames at 4 Hz) in ticks at rate_hz
    context_spacing: int = 0

    # --- the topological map ------------------------------------------------------------------
    topomap: str = ""  # folder: written by create_topomap, read by navigate
    topomap_dt: float = 1.0  # s between saved nodes (create_topomap)
    goal_node: int = -1  # navigate to this node; -1 = the map's last node
    radius: int = 4  # localisation window: closest +- radius nodes
    close_threshold: float = 3.0  # predicted distance under which the next node becomes the subgoal

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):  # ROS parameters and YAML may bring 1 for 1.0, etc.
            value, kind = getattr(self, f.name), type(f.default)
            try:
                if kind is bool:
                    if not isinstance(value, bool):
                        raise TypeError
                elif kind is float and not isinstance(value, bool):
                    value = float(value)
                elif kind is int and not isinstance(value, bool) and float(value) == int(value):
                    value = int(value)
                elif kind is str and value is None:
                    value = ""
                if not isinstance(value, kind):
                    raise TypeError
            except (TypeError, ValueError):
                raise ValueError(f"parameter {f.name}={value!r}: expected a {kind.__name__}") from None
            setattr(self, f.name, value)
        for name in ("max_v", "max_w", "rate_hz", "camera_timeout_s", "topomap_dt", "close_threshold"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"parameter {name}={value!r}: must be a positive number")
        for name in ("steps", "num_samples"):
            if getattr(self, name) < 1:
                raise ValueError(f"parameter {name}={getattr(self, name)!r}: must be >= 1")
        for name in ("waypoint_index", "radius", "threads", "context_spacing"):
            if getattr(self, name) < 0:
                raise ValueError(f"parameter {name}={getattr(self, name)!r}: must be >= 0")
        for name, allowed in (("image_type", IMAGE_TYPES), ("qos", QOS), ("choose", SAMPLE_CHOICES),
                              ("controller", CONTROLLERS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"parameter {name}={getattr(self, name)!r}: choose one of {allowed}")
        if not self.image_topic or not self.cmd_vel_topic:
            raise ValueError("parameters image_topic and cmd_vel_topic must not be empty")
        if self.require_enable and not self.enable_topic:
            raise ValueError("parameter enable_topic is empty but require_enable is true: "
                             "nothing could ever enable motion")
        for name in ("smoothing_s", "guidance"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ValueError(f"parameter {name}={getattr(self, name)!r}: must be a number >= 0")
        self.safety()  # validates the safety fields, naming the bad one

    @property
    def compressed(self) -> bool:
        """Subscribe sensor_msgs/CompressedImage (True) or sensor_msgs/Image (False)."""
        if self.image_type == "auto":
            return self.image_topic.rstrip("/").endswith("/compressed")
        return self.image_type == "compressed"

    def safety(self) -> SafetyConfig:
        names = {f.name for f in dataclasses.fields(SafetyConfig)}
        return SafetyConfig(**{n: getattr(self, n) for n in names})

    def robot(self) -> RobotConfig:
        return RobotConfig(max_v=self.max_v, max_w=self.max_w, rate_hz=self.rate_hz,
                           waypoint_index=self.waypoint_index, controller=self.controller,
                           smoothing_s=self.smoothing_s)

    @classmethod
    def from_dict(cls, values: dict[str, Any], source: str = "parameters") -> "DeployParams":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise ValueError(f"{source}: unknown parameter(s) {unknown}; known: {sorted(names)}")
        try:
            return cls(**values)
        except ValueError as e:
            raise ValueError(str(e) if source == "parameters" else f"{source}: {e}") from None

    @classmethod
    def from_yaml(cls, path: str | Path, node: str) -> "DeployParams":
        """The parameters a node named `node` gets from a ROS 2 parameter file: the `/**`
        section first, then the node's own section (`node` or `/node`)."""
        import yaml

        try:
            doc = yaml.safe_load(Path(path).read_text()) or {}
        except yaml.YAMLError as e:
            raise ValueError(f"{path}: invalid YAML ({' '.join(str(e).split())})") from None
        except UnicodeDecodeError as e:
            raise ValueError(f"{path}: not a UTF-8 text file ({e.reason} at byte {e.start})") from None
        if not isinstance(doc, dict):
            raise ValueError(f"{path}: expected a ROS 2 parameter file (a mapping of node sections "
                             f"such as '/**'), got a {type(doc).__name__}")
        values: dict[str, Any] = {}
        name = node.lstrip("/")
        for key in ("/**", name, "/" + name):
            section = doc.get(key)
            if section is None:
                continue
            if not isinstance(section, dict) or not isinstance(section.get("ros__parameters", {}) or {}, dict) \
                    or "ros__parameters" not in section:
                raise ValueError(f"{path}: section {key!r} needs a 'ros__parameters' mapping")
            values.update(section["ros__parameters"] or {})
        return cls.from_dict(values, source=f"{path} [{node}]")


# ---------------------------------------------------------------------------------------------
# The model behind the navigator
# ---------------------------------------------------------------------------------------------


def load_model(checkpoint: str | Path, device: str = "cpu", threads: int = 0, jit: bool = True):
    """What the navigator runs: an ONNX export folder (manifest.json) -> `runtime.OnnxFlowNav`
    (no torch); a TorchScript export -> `export.ExportedFlowNav`; a checkpoint file, a run
    directory or its checkpoints/latest (`runs.resolve_checkpoint`) -> FlowNav (on a CPU
    through `policy.accelerate` when jit, on another device through
    `torch_backend.DeviceFlowNav`). The last two import torch."""
    if not str(checkpoint):
        raise ValueError("parameter checkpoint is empty: give a checkpoint file, a run directory "
                         "or an export folder")
    path = Path(checkpoint).expanduser()
    providers = ("CUDAExecutionProvider", "CPUExecutionProvider") if str(device).startswith("cuda") \
        else ("CPUExecutionProvider",)
    if (path / "manifest.json").is_file() and read_manifest(path)["backend"] == "onnx":
        return OnnxFlowNav(path, providers, threads or None)
    from .torch_backend import load_torch_model  # a PyTorch checkpoint or TorchScript export

    return load_torch_model(path, device, threads, jit)


def make_policy(model, context_spacing: int = 0, rate_hz: float = 4.0):
    """The streaming policy for `model`: numpy for an OnnxFlowNav, policy.StreamingPolicy else.

    context_spacing: ticks between context frames; 0 = the spacing the model was trained on
    (config.context_spacing frames of 4 Hz data) in ticks at `rate_hz`, the rule of
    `policy.context_stride` (written out here: that module needs torch).
    """
    ticks = context_spacing or max(1, round(getattr(model.config, "context_spacing", 1) * rate_hz / 4.0))
    if isinstance(model, OnnxFlowNav):
        return OnnxStreamingPolicy(model, ticks)
    from ..policy import StreamingPolicy  # torch: the model is a PyTorch one

    return StreamingPolicy(model, stride=ticks)


def load_topomap(folder: str | Path, goal_node: int = -1) -> TopoMap:
    """The map in `folder`, cut after `goal_node` (-1: keep every node) so that the goal is its
    last node, which is where the navigator reports `reached`."""
    if not str(folder):
        raise ValueError("parameter topomap is empty: give the folder create_topomap wrote")
    topomap = TopoMap.load(Path(folder).expanduser())
    if goal_node == -1:
        return topomap
    if not 0 <= goal_node < len(topomap):
        raise ValueError(f"parameter goal_node={goal_node}: the map has nodes 0..{len(topomap) - 1}")
    positions = None if topomap.positions is None else topomap.positions[: goal_node + 1]
    return TopoMap(topomap.images[: goal_node + 1], topomap.dt, positions, topomap.meta)


def build_navigator(params: DeployParams, mode: str, model=None, topomap: TopoMap | None = None) -> Navigator:
    """The Navigator of a node in `mode` ("navigate" or "explore"); model and topomap are
    loaded from the parameters unless given."""
    if mode not in ("navigate", "explore"):
        raise ValueError(f"mode={mode!r}: the navigator runs 'navigate' or 'explore'")
    model = model if model is not None else load_model(params.checkpoint, params.device, params.threads, params.jit)
    if mode == "navigate" and topomap is None:
        topomap = load_topomap(params.topomap, params.goal_node)
    return Navigator(make_policy(model, params.context_spacing, params.rate_hz), params.robot(),
                     topomap if mode == "navigate" else None,
                     mode=mode, steps=params.steps, num_samples=params.num_samples,
                     choose=params.choose, radius=params.radius,
                     close_threshold=params.close_threshold, seed=params.seed, guidance=params.guidance)
