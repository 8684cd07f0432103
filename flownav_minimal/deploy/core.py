"""The robot's control loop without ROS: frames, safety inputs and a clock in, safe velocity
commands out.

Everything a ROS node decides lives here, so that it can be tested on a fake clock with fake
messages; `ros_nodes.py` only moves messages in and out. Two calls do the work:

    infer(now)    (the inference worker) the newest frame -> navigator.observe / act -> a plan:
                  a waypoint stamped with the receive time of the frame it was made from
    command(now)  (the command timer, at rate_hz; never waits for inference) -> a Command and
                  whether to publish it. The first rule that applies decides:

        clock NaN, not advancing or going back    -> zero  "clock_fault", plan dropped
        stopped / goal reached / max_runtime_s     -> zero  "shutdown" / "goal_reached" / "max_runtime", for good
        a bump, cliff, stall or wheel drop         -> zero  "hazard", latched until clear()
        no odometry progress while driving forward -> zero  "stuck", latched until clear()
        docked (dock_status)                       -> zero  "docked"
        teleoperation active                       -> nothing published ("teleop"): the joystick wins
        no enable message for enable_timeout_s,
            or the last one said false             -> zero  "not_enabled"
        no frame / newest frame too old            -> zero  "no_frame" / "camera_timeout" (context emptied)
        no plan (context filling, inference error,
            non-finite waypoint)                   -> zero  with that reason
        plan older than plan_timeout_s (watchdog)  -> zero  "stale_plan"
        else                                       -> controller on the plan's waypoint,
                                                      "ok" (a new plan) or "holding"

    tick(now) = infer(now) + command(now), for the bag replay and the tests.

Every command is checked finite and clamped to [0, max_v] x [-max_w, max_w] once more
(`safe_command`). Quiet when stopped: a zero is published `zero_repeats` times in a row and
then no more, until a motion command, so that teleoperation (or twist_mux's next input) takes
over; the terminal states stay quiet for good. All times are seconds of a monotonic clock
(time.monotonic in the node, the bag's receive times in the replay); every comparison fails
closed, so a NaN or a jump never keeps an old plan driving.

An emptied context must refill with T_o + 1 new frames before anything moves again, so a plan
made before a camera dropout is never executed after it.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from ..navigator import NavOutput, PDController, RobotConfig

log = logging.getLogger("flownav_minimal.deploy")

# Why a command is what it is; published on ~/status by the nodes.
OK = "ok"
HOLDING = "holding"
NO_FRAME = "no_frame"
CAMERA_TIMEOUT = "camera_timeout"
CONTEXT_FILLING = "context_filling"
NO_PLAN = "no_plan"
STALE_PLAN = "stale_plan"
INFERENCE_ERROR = "inference_error"
NON_FINITE_WAYPOINT = "non_finite_waypoint"
GOAL_REACHED = "goal_reached"
SHUTDOWN = "shutdown"
MAX_RUNTIME = "max_runtime"
CLOCK_FAULT = "clock_fault"
HAZARD = "hazard"
STUCK = "stuck"
DOCKED = "docked"
NOT_ENABLED = "not_enabled"
TELEOP = "teleop"
REASONS = (OK, HOLDING, NO_FRAME, CAMERA_TIMEOUT, CONTEXT_FILLING, NO_PLAN, STALE_PLAN, INFERENCE_ERROR,
           NON_FINITE_WAYPOINT, GOAL_REACHED, SHUTDOWN, MAX_RUNTIME, CLOCK_FAULT, HAZARD, STUCK, DOCKED,
           NOT_ENABLED, TELEOP)
FOR_GOOD = (GOAL_REACHED, SHUTDOWN, MAX_RUNTIME)

# irobot_create_msgs/HazardDetection.type values that latch a stop (BACKUP_LIMIT = 0 and
# OBJECT_PROXIMITY = 5 do not: the Create 3 handles the first, the IR sensors see every wall).
HAZARD_TYPES = {1: "bump", 2: "cliff", 3: "wheel stall", 4: "wheel drop"}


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
class SafetyConfig:
    """The loop's timeouts and limits (seconds of the monotonic clock, metres)."""

    camera_timeout_s: float = 0.5  # newest frame older than this: zero, the context refills
    plan_timeout_s: float = 0.75  # watchdog: a plan whose frame is older than this is not driven
    require_enable: bool = True  # motion only while enable messages say true (dead-man)
    enable_timeout_s: float = 0.5  # an enable message counts for this long
    teleop_timeout_s: float = 0.5  # a teleop Twist keeps this loop silent for this long
    max_runtime_s: float = 600.0  # stop for good after this long; 0 = no limit
    stuck_timeout_s: float = 3.0  # driving forward without odometry progress this long: stuck; 0 = off
    stuck_distance_m: float = 0.03  # progress = odometry moved at least this far
    zero_repeats: int = 3  # zeros published before going quiet

    def __post_init__(self) -> None:
        for name in ("camera_timeout_s", "plan_timeout_s", "enable_timeout_s", "teleop_timeout_s",
                     "stuck_distance_m"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"parameter {name}={value!r}: must be a positive number")
        for name in ("max_runtime_s", "stuck_timeout_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"parameter {name}={value!r}: must be a number >= 0 (0 = off)")
        if isinstance(self.zero_repeats, bool) or not isinstance(self.zero_repeats, int) or self.zero_repeats < 1:
            raise ValueError(f"parameter zero_repeats={self.zero_repeats!r}: must be an integer >= 1")
        if not isinstance(self.require_enable, bool):
            raise ValueError(f"parameter require_enable={self.require_enable!r}: must be true or false")


@dataclass
class TickResult:
    """What one tick decided, and what the node publishes."""

    command: Command
    publish: bool = True  # False: send nothing on cmd_vel this tick (quiet, or teleop)
    fresh: bool = False  # a new plan was made this tick (samples and waypoint are from it)
    samples: np.ndarray | None = None  # (S, T_a, 2) metres, robot frame
    chosen: int | None = None  # index of the executed sample
    waypoint: np.ndarray | None = None  # (2,) metres, robot frame, the tracked waypoint
    closest_node: int | None = None  # navigate only
    subgoal: int | None = None
    reached: bool = False  # the goal has been reached (latched)
    frames_in_context: int = 0  # frames observed since the context was last emptied


@dataclass
class _Plan:
    waypoint: np.ndarray  # (2,) metres
    frame_time: float  # receive time of the frame it was made from
    new: bool = True  # not yet driven by a command


def _age(now: float, then: float) -> float:
    """now - then, or NaN when either is not a number (every check below fails closed on NaN)."""
    return now - then if math.isfinite(now) and math.isfinite(then) else math.nan


class RobotLoop:
    """The safety-checked control loop around a `Navigator` and a `PDController`.

    navigator: anything with `observe(frame)`, `act() -> NavOutput`, `reset()`, `ready` and
    `robot` (a Navigator, or a fake in the tests). clock: seconds, monotonic. safety: the
    timeouts; keyword arguments override single fields (camera_timeout_s=..., ...).
    Thread-safe: one thread may call `infer` while others deliver inputs and call `command`.
    """

    def __init__(self, navigator, controller: PDController | None = None,
                 clock: Callable[[], float] = time.monotonic, safety: SafetyConfig | None = None,
                 **overrides):
        import dataclasses

        self.safety = dataclasses.replace(safety or SafetyConfig(), **overrides)
        self.navigator = navigator
        self.controller = controller or navigator.controller()
        self.robot = self.controller.robot
        self.clock = clock
        self.camera_timeout_s = self.safety.camera_timeout_s
        self._lock = threading.RLock()
        self.reached = False
        self.stopped = False
        self._final: str | None = None  # a reason in FOR_GOOD once latched
        self._latched: dict[str, str] = {}  # HAZARD / STUCK -> what caused it
        self._frame: np.ndarray | None = None
        self._frame_time = -math.inf
        self._frame_new = False
        self._observed = 0  # frames observed since the last reset
        self._generation = 0  # bumped whenever the context is emptied; older plans are void
        self._reset_pending = False  # the worker empties the navigator's context before its next observe
        self._plan: _Plan | None = None
        self._status: str | None = None  # the newest inference outcome, reported once
        self._fresh: dict = {}  # what the newest plan published (samples, ...), reported once
        self._closest: int | None = None
        self._timed_out = False
        self._last_now = -math.inf
        self._start: float | None = None
        self._enable = (False, -math.inf)  # (value, receive time)
        self._docked = False
        self._teleop_time: float | None = None
        self._inferring = False  # the navigator is busy in infer (another thread)
        self._odom_anchor: tuple[float, float, float] | None = None  # (x, y, time) of the last progress
        self._forward_since: float | None = None
        self._zeros_sent = 0

    # -- inputs (any thread) ----------------------------------------------------------------
    def _stamp(self, stamp: float | None) -> float:
        return self.clock() if stamp is None else float(stamp)

    def on_frame(self, frame: np.ndarray, stamp: float | None = None) -> bool:
        """Keep the newest camera frame, uint8 (H, W, 3) RGB, received at `stamp` (default:
        now). Returns False (and drops it) when it is not such an image."""
        if not (isinstance(frame, np.ndarray) and frame.dtype == np.uint8 and frame.ndim == 3
                and frame.shape[2] == 3 and frame.shape[0] > 0 and frame.shape[1] > 0):
            log.warning("dropped a camera frame that is not a uint8 (H, W, 3) image")
            return False
        with self._lock:
            self._frame = frame
            self._frame_time = self._stamp(stamp)
            self._frame_new = True
        return True

    def on_enable(self, enabled: bool, stamp: float | None = None) -> None:
        """An enable (dead-man) message: true allows motion for enable_timeout_s, false stops now."""
        with self._lock:
            self._enable = (bool(enabled), self._stamp(stamp))

    def on_hazards(self, types, stamp: float | None = None) -> None:
        """The types in one irobot_create_msgs/HazardDetectionVector; a bump, cliff, wheel
        stall or wheel drop latches a stop until `clear()`."""
        found = sorted({HAZARD_TYPES[int(t)] for t in types if int(t) in HAZARD_TYPES})
        if found:
            with self._lock:
                if HAZARD not in self._latched:
                    log.warning("hazard: %s; stopped until the operator clears it", ", ".join(found))
                self._latched[HAZARD] = ", ".join(found)
                self._plan = None

    def on_dock(self, is_docked: bool, stamp: float | None = None) -> None:
        """irobot_create_msgs/DockStatus.is_docked: no motion while docked."""
        with self._lock:
            self._docked = bool(is_docked)

    def on_odom(self, x: float, y: float, stamp: float | None = None) -> None:
        """The robot's odometry position (m): progress resets the stuck timer."""
        now = self._stamp(stamp)
        x, y = float(x), float(y)
        if not (math.isfinite(x) and math.isfinite(y)):
            return
        with self._lock:
            a = self._odom_anchor
            if a is None or math.hypot(x - a[0], y - a[1]) >= self.safety.stuck_distance_m:
                self._odom_anchor = (x, y, now)

    def on_teleop(self, v: float, w: float, stamp: float | None = None) -> None:
        """A teleoperation Twist: a non-zero one silences this loop for teleop_timeout_s."""
        if v != 0.0 or w != 0.0:  # NaN counts as non-zero: yield to the operator
            with self._lock:
                self._teleop_time = self._stamp(stamp)
                self._plan = None

    def clear(self) -> list[str]:
        """The operator clears the latched hazard / stuck stop; returns what was cleared."""
        with self._lock:
            cleared = [f"{k} ({v})" for k, v in self._latched.items()]
            self._latched.clear()
            self._forward_since = None
            self._odom_anchor = None
        if cleared:
            log.info("cleared: %s", ", ".join(cleared))
        return cleared

    def stop(self) -> Command:
        """Shutdown: from now on every tick is zero. Returns the zero command to publish."""
        with self._lock:
            self.stopped = True
            self._final = self._final or SHUTDOWN
            self._plan = None
        return Command.zero(SHUTDOWN)

    def reset(self) -> None:
        """Empty the context and forget the plan (the localisation is kept)."""
        with self._lock:
            self._empty_context()

    # -- inference (the worker) ---------------------------------------------------------------
    def infer(self, now: float | None = None) -> bool:
        """Run the navigator on the newest frame if it has not been used; True if it ran."""
        with self._lock:
            if not self._frame_new or self._final is not None:
                return False
            frame, frame_time, generation = self._frame, self._frame_time, self._generation
            self._frame_new = False
            reset = self._reset_pending
            self._reset_pending = False
            self._inferring = True
        try:
            if reset:
                self.navigator.reset()
            self.navigator.observe(frame)
            ready = self.navigator.ready
            out: NavOutput | None = self.navigator.act() if ready else None
        except Exception:  # keep running: the next frames get a fresh context
            log.exception("inference failed: stopping; the context must refill")
            with self._lock:
                self._inferring = False
                self._empty_context()
                self._status = INFERENCE_ERROR
            return True
        with self._lock:
            self._inferring = False
            if generation != self._generation:  # the context was emptied meanwhile: void
                return True
            self._observed += 1
            if out is None:
                self._status = CONTEXT_FILLING
                return True
            self._closest = out.closest_node
            waypoint = np.asarray(out.waypoint, dtype=np.float64)
            published = dict(samples=out.samples, chosen=out.chosen, subgoal=out.subgoal)
            if waypoint.shape != (2,) or not np.all(np.isfinite(waypoint)):
                log.warning("the chosen waypoint is %s: stopping", waypoint)
                self._plan, self._status, self._fresh = None, NON_FINITE_WAYPOINT, published
                return True
            self._fresh = dict(published, fresh=True, waypoint=waypoint)
            if out.reached:
                self.reached = True
                self._final = GOAL_REACHED
                self._plan = None
                log.info("goal reached: node %s is the last node of the topological map; stopped",
                         out.closest_node)
                return True
            self._plan, self._status = _Plan(waypoint, frame_time), OK
            self.controller.set_waypoint(waypoint, frame_time)
        return True

    # -- the command (the timer) --------------------------------------------------------------
    def command(self, now: float | None = None) -> TickResult:
        """The command to publish at `now` (default: the clock); never waits for inference."""
        now = self.clock() if now is None else float(now)
        with self._lock:
            result = self._decide(now)
            return self._gate(result)

    def tick(self, now: float | None = None) -> TickResult:
        """infer then command, in one call (the bag replay, the tests)."""
        now = self.clock() if now is None else float(now)
        self.infer(now)
        return self.command(now)

    def _decide(self, now: float) -> TickResult:
        s = self.safety
        last, self._last_now = self._last_now, now if math.isfinite(now) else self._last_now
        if not (math.isfinite(now) and now > last):
            self._plan = None
            self._forward_since = None
            return self._zero(CLOCK_FAULT)
        if self._start is None:
            self._start = now
        if self._final is None and s.max_runtime_s and not 0 <= now - self._start <= s.max_runtime_s:
            log.warning("max_runtime_s=%s reached: stopped for good", s.max_runtime_s)
            self._final, self._plan = MAX_RUNTIME, None
        if self._final is not None:
            return self._zero(self._final)
        if HAZARD in self._latched:
            return self._zero(HAZARD)
        if STUCK in self._latched:
            return self._zero(STUCK)
        if self._docked:
            self._plan = None
            return self._zero(DOCKED)
        if self._teleop_time is not None and not _age(now, self._teleop_time) > s.teleop_timeout_s:
            self._forward_since = None
            self.controller.smoother.reset()  # the operator drives; afterwards, from rest
            return self._result(Command.zero(TELEOP), publish=False)
        enabled, enable_time = self._enable
        if s.require_enable and not (enabled and 0 <= _age(now, enable_time) <= s.enable_timeout_s):
            self._forward_since = None
            return self._zero(NOT_ENABLED)
        if self._frame is None:
            return self._zero(NO_FRAME)
        if not 0 <= _age(now, self._frame_time) <= s.camera_timeout_s:
            if not self._timed_out:
                log.warning("no camera frame for %.2f s (> %.2f s): stopping; the context must "
                            "refill before the robot moves again", _age(now, self._frame_time),
                            s.camera_timeout_s)
            self._timed_out = True
            self._empty_context()
            return self._zero(CAMERA_TIMEOUT)
        if self._timed_out:
            log.info("camera frames again: refilling the context")
            self._timed_out = False
        status, self._status = self._status, None
        if self._plan is None:
            if status in (INFERENCE_ERROR, NON_FINITE_WAYPOINT, CONTEXT_FILLING):
                return self._zero(status)
            return self._zero(NO_PLAN if self.navigator.ready and self._observed else CONTEXT_FILLING)
        if not 0 <= _age(now, self._plan.frame_time) <= s.plan_timeout_s:
            self._forward_since = None  # the plan stays, refused, until a newer one replaces it
            return self._zero(STALE_PLAN)
        reason = OK if self._plan.new else HOLDING
        self._plan.new = False
        v, w = self.controller.velocity(*self._plan.waypoint)
        v, w = safe_command(*self.controller.smoother(v, w, now), self.robot)
        if s.stuck_timeout_s and v > 0:
            if self._forward_since is None:
                self._forward_since = now
            anchor = self._odom_anchor[2] if self._odom_anchor else -math.inf
            since = max(self._forward_since, anchor)
            if not _age(now, since) <= s.stuck_timeout_s:
                log.warning("stuck: driving forward for %.1f s without %.2f m of odometry progress; "
                            "stopped until the operator clears it", _age(now, since), s.stuck_distance_m)
                self._latched[STUCK] = f"no progress for {s.stuck_timeout_s} s"
                self._plan = None
                return self._zero(STUCK)
        elif v <= 0:
            self._forward_since = None
        return self._result(Command(v, w, reason))

    def _gate(self, result: TickResult) -> TickResult:
        """Quiet when stopped: zero_repeats zeros in a row, then nothing until motion resumes."""
        if not result.publish:
            self._zeros_sent = self.safety.zero_repeats
        elif result.command.is_zero:
            result.publish = self._zeros_sent < self.safety.zero_repeats
            self._zeros_sent += int(result.publish)
        else:
            self._zeros_sent = 0
        return result

    def _zero(self, reason: str) -> TickResult:
        self.controller.smoother.reset()  # a stop is immediate; the next motion starts from rest
        return self._result(Command.zero(reason))

    def _result(self, command: Command, publish: bool = True) -> TickResult:
        fresh, self._fresh = self._fresh, {}
        return TickResult(command, publish=publish, closest_node=self._closest, reached=self.reached,
                          frames_in_context=self._observed, **fresh)

    def _empty_context(self) -> None:
        self._generation += 1
        if self._inferring:  # the worker empties it before its next frame
            self._reset_pending = True
        else:
            self.navigator.reset()
            self._reset_pending = False
        self._observed = 0
        self._plan = None
        self._forward_since = None


class InferenceWorker:
    """Runs `loop.infer` in its own thread whenever a frame arrives, so that the command
    timer (`loop.command`) never waits for inference: a slow or hung network leaves the
    watchdog in charge, which zeros the command once the plan is older than plan_timeout_s."""

    def __init__(self, loop: RobotLoop):
        self.loop = loop
        self._cond = threading.Condition()
        self._requested = 0  # frames submitted
        self._done = 0  # of those, handled (the newest of a burst answers for the rest)
        self._stopping = False
        self.thread = threading.Thread(target=self._run, name="flownav-inference", daemon=True)

    def start(self) -> "InferenceWorker":
        self.thread.start()
        return self

    def submit(self, frame: np.ndarray, stamp: float | None = None) -> bool:
        """Hand the loop a new camera frame (see RobotLoop.on_frame) and wake the worker."""
        if not self.loop.on_frame(frame, stamp):
            return False
        with self._cond:
            self._requested += 1
            self._cond.notify_all()
        return True

    def wait_idle(self, timeout: float | None = None) -> bool:
        """Block until every submitted frame was handled (False on timeout)."""
        with self._cond:
            return self._cond.wait_for(lambda: self._done == self._requested or self._stopping, timeout)

    def stop(self, timeout: float | None = None) -> None:
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        self.thread.join(timeout)

    def _run(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._requested > self._done or self._stopping)
                if self._stopping:
                    return
                taken = self._requested
            self.loop.infer()  # logs and survives its own errors
            with self._cond:
                self._done = taken
                self._cond.notify_all()


# ---------------------------------------------------------------------------------------------
# Camera messages -> RGB frames (duck-typed: rclpy and rosbags messages both fit)
# ---------------------------------------------------------------------------------------------


# sensor_msgs/Image encodings: channels and the conversion to RGB (None: already RGB)
ENCODINGS: dict[str, tuple[int, int | None]] = {
    "rgb8": (3, None),
    "bgr8": (3, cv2.COLOR_BGR2RGB),
    "mono8": (1, cv2.COLOR_GRAY2RGB),
    "rgba8": (4, cv2.COLOR_RGBA2RGB),
    "bgra8": (4, cv2.COLOR_BGRA2RGB),
}


def is_compressed(msg: object) -> bool:
    """True for a sensor_msgs/CompressedImage (it has `format` and no `encoding`)."""
    return hasattr(msg, "format") and not hasattr(msg, "encoding")


def decode_image(msg: object) -> np.ndarray:
    """A sensor_msgs Image (rgb8, bgr8, mono8, rgba8, bgra8) or CompressedImage -> uint8
    (H, W, 3) RGB. The message needs only its fields: `.encoding .height .width .step .data`,
    or `.format .data`; `data` may be bytes, array.array (rclpy) or a numpy array (rosbags).
    Raises ValueError on an unsupported or damaged image (the same checks as bags.image_to_rgb,
    which the robot cannot import: it pulls in the training code)."""
    data = msg.data if isinstance(msg.data, np.ndarray) else np.frombuffer(bytes(msg.data), np.uint8)
    data = np.asarray(data, dtype=np.uint8).ravel()
    if is_compressed(msg):
        image = cv2.imdecode(data, cv2.IMREAD_COLOR)
        if image is None:
            raise ValueError(f"cannot decode compressed image (format {msg.format!r})")
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    encoding = str(msg.encoding).lower()
    if encoding not in ENCODINGS:
        raise ValueError(f"unsupported image encoding {msg.encoding!r} (supported: {', '.join(ENCODINGS)})")
    channels, to_rgb = ENCODINGS[encoding]
    if data.size != msg.height * msg.step or msg.step < msg.width * channels:
        raise ValueError(f"image data has {data.size} bytes for height {msg.height}, step {msg.step}, "
                         f"width {msg.width}, encoding {msg.encoding}")
    rows = data.reshape(msg.height, msg.step)[:, : msg.width * channels]  # drop row padding
    image = rows.reshape(msg.height, msg.width, channels)
    return image.copy() if to_rgb is None else cv2.cvtColor(image, to_rgb)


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
