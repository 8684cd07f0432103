"""The robot's control loop without ROS: frames and a clock in, safe velocity commands out.

Everything a ROS node decides lives here, so that it can be tested on a fake clock with fake
messages; `ros_nodes.py` only moves messages in and out. One control tick:

    camera callback     on_frame(frame, stamp)        keep the newest frame and when it came
    timer, every 1/rate tick(now) ->
        stopped?                              -> zero  "shutdown"
        goal reached before?                  -> zero  "goal_reached"   (for good)
        no frame yet                          -> zero  "no_frame"
        newest frame older than 0.5 s         -> zero  "camera_timeout", context emptied
        a new frame: navigator.observe, then
            context not yet T_o + 1 frames    -> zero  "context_filling"
            navigator.act raises              -> zero  "inference_error", context emptied
            waypoint NaN or inf               -> zero  "non_finite_waypoint"
            closest node is the goal          -> zero  "goal_reached", reached flag latched
            else                              -> PD controller on the new waypoint, "ok"
        no new frame (camera slower than the rate): the PD controller holds the last
            waypoint until its own timeout, "holding"; zero "no_plan" if there is none
    every command, whatever produced it, is checked finite and clamped to [0, max_v] x
    [-max_w, max_w] once more (`safe_command`), behind the PD controller's own clipping.

An emptied context must refill with T_o + 1 new frames before anything moves again, so a plan
made before a camera dropout is never executed after it.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Callable

import numpy as np

from ..bags import image_to_rgb
from ..navigator import NavOutput, PDController, RobotConfig

log = logging.getLogger("flownav_minimal.deploy")

# Why a command is what it is; published on ~/status by the nodes.
OK = "ok"
HOLDING = "holding"
NO_FRAME = "no_frame"
CAMERA_TIMEOUT = "camera_timeout"
CONTEXT_FILLING = "context_filling"
NO_PLAN = "no_plan"
INFERENCE_ERROR = "inference_error"
NON_FINITE_WAYPOINT = "non_finite_waypoint"
GOAL_REACHED = "goal_reached"
SHUTDOWN = "shutdown"


@dataclass(frozen=True)
class Command:
    """A velocity command: v m/s forward, w rad/s counter-clockwise, and why."""

    v: float
    w: float
    reason: str

    @classmethod
    def zero(cls, reason: str) -> "Command":
        return cls(0.0, 0.0, reason)

    @property
    def is_zero(self) -> bool:
        return self.v == 0.0 and self.w == 0.0


def safe_command(v: float, w: float, robot: RobotConfig) -> tuple[float, float]:
    """The last line of defence: (0, 0) unless both are finite; v in [0, max_v] (the camera
    looks forward, so the robot never reverses), w in [-max_w, max_w]."""
    v, w = float(v), float(w)
    if not (math.isfinite(v) and math.isfinite(w)):
        return 0.0, 0.0
    return min(max(v, 0.0), robot.max_v), min(max(w, -robot.max_w), robot.max_w)


@dataclass
class TickResult:
    """What one tick decided, and what the node publishes."""

    command: Command
    fresh: bool = False  # a new plan was made this tick (samples and waypoint are from it)
    samples: np.ndarray | None = None  # (S, T_a, 2) metres, robot frame
    chosen: int | None = None  # index of the executed sample
    waypoint: np.ndarray | None = None  # (2,) metres, robot frame, the tracked waypoint
    closest_node: int | None = None  # navigate only
    subgoal: int | None = None
    reached: bool = False  # the goal has been reached (latched)
    frames_in_context: int = 0  # frames observed since the context was last emptied


class RobotLoop:
    """The safety-checked control loop around a `Navigator` and a `PDController`.

    navigator: anything with `observe(frame)`, `act() -> NavOutput`, `reset()`, `ready` and
    `robot` (a Navigator, or a fake in the tests). clock: seconds, monotonic (the ROS node
    passes its node clock, the bag replay the bag's time). camera_timeout_s: a frame older than
    this stops the robot and empties the context.
    """

    def __init__(self, navigator, controller: PDController | None = None,
                 clock: Callable[[], float] = time.monotonic, camera_timeout_s: float = 0.5):
        if not (math.isfinite(camera_timeout_s) and camera_timeout_s > 0):
            raise ValueError(f"camera_timeout_s={camera_timeout_s!r}: must be a positive number")
        self.navigator = navigator
        self.controller = controller or PDController(navigator.robot)
        self.robot = self.controller.robot
        self.clock = clock
        self.camera_timeout_s = camera_timeout_s
        self.reached = False
        self.stopped = False
        self._frame: np.ndarray | None = None
        self._frame_time = -math.inf
        self._frame_new = False
        self._observed = 0  # frames observed since the last reset
        self._plan = False  # the controller holds a waypoint from the current context
        self._closest: int | None = None
        self._timed_out = False

    # -- inputs ---------------------------------------------------------------------------------
    def on_frame(self, frame: np.ndarray, stamp: float | None = None) -> bool:
        """Keep the newest camera frame, uint8 (H, W, 3) RGB, received at `stamp` (default:
        now). Returns False (and drops it) when it is not such an image."""
        if not (isinstance(frame, np.ndarray) and frame.dtype == np.uint8 and frame.ndim == 3
                and frame.shape[2] == 3 and frame.shape[0] > 0 and frame.shape[1] > 0):
            log.warning("dropped a camera frame that is not a uint8 (H, W, 3) image")
            return False
        self._frame = frame
        self._frame_time = self.clock() if stamp is None else float(stamp)
        self._frame_new = True
        return True

    # -- the tick -------------------------------------------------------------------------------
    def tick(self, now: float | None = None) -> TickResult:
        """One control decision at time `now` (default: the clock)."""
        now = self.clock() if now is None else float(now)
        if self.stopped:
            return self._zero(SHUTDOWN)
        if self.reached:
            return self._zero(GOAL_REACHED)
        if self._frame is None:
            return self._zero(NO_FRAME)
        if now - self._frame_time > self.camera_timeout_s:
            if not self._timed_out:
                log.warning("no camera frame for %.2f s (> %.2f s): stopping; the context must "
                            "refill before the robot moves again", now - self._frame_time,
                            self.camera_timeout_s)
            self._timed_out = True
            self._empty_context()
            return self._zero(CAMERA_TIMEOUT)
        if self._timed_out:
            log.info("camera frames again: refilling the context")
            self._timed_out = False
        if self._frame_new:
            return self._plan_on_new_frame(now)
        if not self._plan:
            return self._zero(NO_PLAN if self.navigator.ready else CONTEXT_FILLING)
        return self._drive(now, HOLDING)

    def stop(self) -> Command:
        """Shutdown: from now on every tick is zero. Returns the zero command to publish."""
        self.stopped = True
        self._plan = False
        return Command.zero(SHUTDOWN)

    def reset(self) -> None:
        """Empty the context and forget the plan (the localisation is kept)."""
        self._empty_context()

    # -- internals ------------------------------------------------------------------------------
    def _plan_on_new_frame(self, now: float) -> TickResult:
        self._frame_new = False
        try:
            self.navigator.observe(self._frame)
            self._observed += 1
            if not self.navigator.ready:
                return self._zero(CONTEXT_FILLING)
            out: NavOutput = self.navigator.act()
        except Exception:  # keep running: the next frames get a fresh context
            log.exception("inference failed: stopping; the context must refill")
            self._empty_context()
            return self._zero(INFERENCE_ERROR)
        self._closest = out.closest_node
        waypoint = np.asarray(out.waypoint, dtype=np.float64)
        if waypoint.shape != (2,) or not np.all(np.isfinite(waypoint)):
            log.warning("the chosen waypoint is %s: stopping", waypoint)
            self._plan = False
            return self._zero(NON_FINITE_WAYPOINT, samples=out.samples, chosen=out.chosen)
        if out.reached:
            self.reached = True
            self._plan = False
            log.info("goal reached: node %s is the last node of the topological map; stopped",
                     out.closest_node)
            return self._zero(GOAL_REACHED, fresh=True, samples=out.samples, chosen=out.chosen,
                              waypoint=waypoint, subgoal=out.subgoal)
        self.controller.set_waypoint(waypoint, now)
        self._plan = True
        return self._drive(now, OK, fresh=True, samples=out.samples, chosen=out.chosen,
                           waypoint=waypoint, subgoal=out.subgoal)

    def _drive(self, now: float, reason: str, **published) -> TickResult:
        v, w = safe_command(*self.controller.command(now), self.robot)
        return self._result(Command(v, w, reason), **published)

    def _zero(self, reason: str, **published) -> TickResult:
        return self._result(Command.zero(reason), **published)

    def _result(self, command: Command, **published) -> TickResult:
        return TickResult(command, closest_node=self._closest, reached=self.reached,
                          frames_in_context=self._observed, **published)

    def _empty_context(self) -> None:
        self.navigator.reset()
        self._observed = 0
        self._plan = False


# ---------------------------------------------------------------------------------------------
# Camera messages -> RGB frames (duck-typed: rclpy and rosbags messages both fit)
# ---------------------------------------------------------------------------------------------


def is_compressed(msg: object) -> bool:
    """True for a sensor_msgs/CompressedImage (it has `format` and no `encoding`)."""
    return hasattr(msg, "format") and not hasattr(msg, "encoding")


def decode_image(msg: object) -> np.ndarray:
    """A sensor_msgs Image (rgb8, bgr8, mono8, rgba8, bgra8) or CompressedImage -> uint8
    (H, W, 3) RGB. The message needs only its fields: `.encoding .height .width .step .data`,
    or `.format .data`; `data` may be bytes, array.array (rclpy) or a numpy array (rosbags).
    Raises ValueError (bags.BagError) on an unsupported or damaged image."""
    data = msg.data if isinstance(msg.data, np.ndarray) else np.frombuffer(bytes(msg.data), np.uint8)
    if is_compressed(msg):
        return image_to_rgb(SimpleNamespace(format=msg.format, data=data), "sensor_msgs/msg/CompressedImage")
    view = SimpleNamespace(encoding=msg.encoding, height=msg.height, width=msg.width, step=msg.step, data=data)
    return image_to_rgb(view, "sensor_msgs/msg/Image")


# ---------------------------------------------------------------------------------------------
# Recording a topological map while the robot is teleoperated
# ---------------------------------------------------------------------------------------------


@dataclass
class TopomapRecorder:
    """Saves a node image every `dt` seconds into `folder`, as `TopoMap.load` reads it:
    `0.png, 1.png, ...` (lossless, the camera's own size) and `topomap.json`, rewritten after
    each node so that a map survives a crash or Ctrl-C."""

    folder: Path
    dt: float = 1.0
    meta: dict = field(default_factory=dict)
    overwrite: bool = False

    def __post_init__(self) -> None:
        self.folder = Path(self.folder)
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"topomap_dt={self.dt!r}: must be a positive number of seconds")
        old = [p for p in self.folder.glob("*") if p.name == "topomap.json"
               or (p.suffix == ".png" and p.stem.isdigit())] if self.folder.is_dir() else []
        if old and not self.overwrite:
            raise FileExistsError(f"{self.folder} holds a topological map already; choose another "
                                  "folder, remove it, or pass overwrite")
        for path in old:
            path.unlink()
        self.folder.mkdir(parents=True, exist_ok=True)
        self.nodes = 0
        self._last = -math.inf

    def due(self, stamp: float) -> bool:
        """Whether a frame at `stamp` would become the next node (to skip decoding others)."""
        return stamp - self._last >= self.dt - 1e-9

    def on_frame(self, frame: np.ndarray, stamp: float) -> int | None:
        """Save `frame` (uint8 (H, W, 3) RGB) if dt passed since the last node; its index."""
        import cv2

        if not self.due(stamp):
            return None
        path = self.folder / f"{self.nodes}.png"
        if not cv2.imwrite(str(path), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR)):
            raise OSError(f"could not write {path}")
        self.nodes += 1
        self._last = stamp
        self._write_index()
        return self.nodes - 1

    def finish(self) -> Path:
        self._write_index()
        return self.folder

    def _write_index(self) -> None:
        # The layout of TopoMap.save; a test loads the result with TopoMap.load.
        index = {"nodes": self.nodes, "dt": self.dt, "meta": self.meta, "positions": None}
        tmp = self.folder / "topomap.json.tmp"
        tmp.write_text(json.dumps(index, indent=1))
        tmp.replace(self.folder / "topomap.json")
