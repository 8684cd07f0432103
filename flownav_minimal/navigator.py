"""The navigator the simulator and the TurtleBot 4 share: topological map, localisation,
sample choice and the waypoint controller. It knows nothing of ROS or MuJoCo: camera frames in,
velocity commands out.

One control tick (REFERENCE 3, with the defects it lists fixed):

    frame (H, W, 3) uint8 -> preprocess -> policy.observe          one new f encoding
    navigate: distances f_d to the nodes in [closest - r, closest + r]   one batched g call
              closest <- argmin, with hysteresis (no flicker while standing still)
              subgoal <- the node after the closest ("next"), or upstream's rule: the next
                         node once the closest is nearer than `close_threshold`
    explore:  goal masked, g never runs
    sample 8 trajectories with K steps, choose one: "consistent" (the one nearest the previous
              tick's plan, the default), "mean" (their mean), "medoid", "random", or "first"
              as upstream (`Navigator`)
    waypoint = chosen[waypoint_index] * scale -> controller ("arc" or upstream's "pd") -> (v, w)

Units: the model's waypoints are in dataset spacing units (one unit: one waypoint step of the
training data, `context_spacing` frames of 4 Hz data apart in time); `RobotConfig.scale` turns
them into metres (upstream: max_v / rate_hz, how far the robot drives in one tick; "arc":
max_v * the plan's seconds per waypoint, `Navigator.step_s`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .policy import StreamingPolicy


# ---------------------------------------------------------------------------------------------
# Robot parameters and the waypoint controller
# ---------------------------------------------------------------------------------------------


CONTROLLERS = ("arc", "pd")


@dataclass
class RobotConfig:
    """Every robot-specific number of the controller, in one place.

    Defaults are NoMaD's robot.yaml (max_v 0.2 m/s, max_w 0.4 rad/s, 4 Hz). The FlowNav
    TurtleBot 4 branch used max_v 0.1, max_w 0.2 at 15 Hz: `RobotConfig.turtlebot4()`.
    controller: "arc" (default) or "pd" (upstream's pd_controller), see `PDController`.
    """

    max_v: float = 0.2  # m/s, forward speed limit (never reverses)
    max_w: float = 0.4  # rad/s, turn-rate limit (both directions)
    rate_hz: float = 4.0  # control / policy rate; DT = 1 / rate_hz
    waypoint_index: int = 2  # which of the T_a waypoints the controller tracks
    # metres per model waypoint unit; None = what the controller assumes (`scale`)
    waypoint_scale: float | None = None
    timeout_s: float = 1.0  # stop when no fresh waypoint arrived for this long
    controller: str = "arc"
    # s, time constant of the first-order low-pass on the (v, w) commands (`CommandSmoother`);
    # 0 = none, as upstream. 0.35: the least that kept the mean |change of w| between decisions
    # within the expert's on both held-out scene sets (FlowNav K = 2, 48 routes: 0.030 against
    # 0.036; 0.25 s gave 0.038, none 0.077; reproduce's steadiness table)
    smoothing_s: float = 0.35

    def __post_init__(self) -> None:
        for name in ("max_v", "max_w", "rate_hz", "timeout_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"RobotConfig.{name}={value!r}: must be a positive number")
        if not isinstance(self.waypoint_index, int) or self.waypoint_index < 0:
            raise ValueError(f"RobotConfig.waypoint_index={self.waypoint_index!r}: must be an integer >= 0")
        if self.waypoint_scale is not None and not (math.isfinite(self.waypoint_scale) and self.waypoint_scale > 0):
            raise ValueError(f"RobotConfig.waypoint_scale={self.waypoint_scale!r}: must be positive or None")
        if self.controller not in CONTROLLERS:
            raise ValueError(f"RobotConfig.controller={self.controller!r}: choose one of {CONTROLLERS}")
        if not (isinstance(self.smoothing_s, (int, float)) and math.isfinite(self.smoothing_s)
                and self.smoothing_s >= 0):
            raise ValueError(f"RobotConfig.smoothing_s={self.smoothing_s!r}: must be a number >= 0")

    @classmethod
    def turtlebot4(cls) -> "RobotConfig":
        """The FlowNav ROS 2 branch's TurtleBot 4 settings."""
        return cls(max_v=0.1, max_w=0.2, rate_hz=15.0)

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz

    def scale(self, step_s: float | None = None) -> float:
        """Metres per model waypoint unit (one waypoint step of the training data) for a plan
        whose waypoints are `step_s` seconds apart (None: one tick, upstream's assumption).

        waypoint_scale when set; else "pd": max_v / rate_hz, as upstream (one unit is one
        tick's drive at max_v); "arc": max_v * step_s (one unit is one waypoint step's drive at
        max_v, so a plan at the data's pace is driven at max_v).
        """
        if self.waypoint_scale is not None:
            return self.waypoint_scale
        return self.max_v * (self.dt if step_s is None or self.controller == "pd" else step_s)


class PDController:
    """Waypoint (dx, dy) in metres, robot frame -> (v, w), clipped to v in [0, max_v] and
    |w| <= max_w, by one of two rules (`RobotConfig.controller`):

    "pd", NoMaD's pd_controller, which drives as if the waypoint were to be reached in one tick:

        v = dx / DT,  w = atan(dy / dx) / DT;  turn in place (v = 0, w = +-pi / (2 DT)) when
        dx is about 0.

    "arc" drives the circular arc that leaves along the robot's heading and passes through the
    waypoint, at the pace of the plan: the tracked waypoint (index i) is where the plan is
    after tau = (i + 1) * step_s seconds, so

        phi = 2 atan2(dy, dx)  (the arc's heading change),   s = its length,
        v = s / tau,  w = phi / tau;  turn in place (v = 0) when the bearing exceeds 60 deg.

    With waypoints 1 s apart (4 frames of 4 Hz data) and i = 2, "pd" turns 12 times faster
    than the plan does: every flicker of the sampled waypoint's bearing becomes a full turn
    command. step_s: seconds between the plan's waypoints (None: one tick, as "pd" assumes).

    A NaN or infinite waypoint gives (0, 0); so does a waypoint older than timeout_s.
    `command` passes the velocity through `smoother` (RobotConfig.smoothing_s; a stop is
    never smoothed); `velocity` is the raw rule.
    """

    EPS = 1e-8
    TURN_IN_PLACE = math.radians(60.0)  # "arc": bearing beyond which the robot only turns

    def __init__(self, robot: RobotConfig, step_s: float | None = None):
        self.robot = robot
        self.step_s = robot.dt if step_s is None else float(step_s)
        self.smoother = CommandSmoother(robot.smoothing_s)
        self._last_waypoint: tuple[float, float] | None = None
        self._last_time = -math.inf

    def set_waypoint(self, waypoint, now: float) -> None:
        self._last_waypoint = (float(waypoint[0]), float(waypoint[1]))
        self._last_time = now

    def command(self, now: float) -> tuple[float, float]:
        if self._last_waypoint is None or now - self._last_time > self.robot.timeout_s:
            self.smoother.reset()
            return 0.0, 0.0
        return self.smoother(*self.velocity(*self._last_waypoint), now)

    def velocity(self, dx: float, dy: float) -> tuple[float, float]:
        r = self.robot
        if not (math.isfinite(dx) and math.isfinite(dy)):
            return 0.0, 0.0
        if r.controller == "arc":
            v, w = self._arc(dx, dy)
        elif abs(dx) < self.EPS:
            v = 0.0
            w = 0.0 if abs(dy) < self.EPS else math.copysign(math.pi / (2 * r.dt), dy)
        else:
            v = dx / r.dt
            w = math.atan(dy / dx) / r.dt
        v = min(max(v, 0.0), r.max_v)
        w = min(max(w, -r.max_w), r.max_w)
        return float(v), float(w)

    def _arc(self, dx: float, dy: float) -> tuple[float, float]:
        tau = (self.robot.waypoint_index + 1) * self.step_s
        d = math.hypot(dx, dy)
        if d < self.EPS:
            return 0.0, 0.0
        bearing = math.atan2(dy, dx)
        phi = 2.0 * bearing
        length = d if abs(bearing) < 1e-6 else d * bearing / math.sin(bearing)  # chord -> arc
        v = 0.0 if abs(bearing) > self.TURN_IN_PLACE else length / tau
        return v, phi / tau


class CommandSmoother:
    """A first-order low-pass on the velocity commands, so that a plan that changes its side
    from one decision to the next turns the robot a little, not back and forth at full rate:

        y <- y + (1 - exp(-dt / tau)) (x - y)      dt: seconds since the previous command

    which is exact for a command held over dt and does not depend on the command rate (the
    sim's 20 Hz, the robot's 15 Hz timer). tau = 0 passes commands through (upstream). After
    `reset` (a stop, a safety zero) the next command starts from rest, which the robot's base
    does anyway; a stop by timeout or a safety zero is never delayed.
    """

    def __init__(self, tau: float):
        self.tau = float(tau)
        self.reset()

    def reset(self) -> None:
        self._state: tuple[float, float] | None = None
        self._time = -math.inf

    def __call__(self, v: float, w: float, now: float) -> tuple[float, float]:
        if self.tau <= 0:
            return v, w
        if self._state is None:  # from rest
            self._state, self._time = (0.0, 0.0), now
        gain = 1.0 - math.exp(-max(0.0, now - self._time) / self.tau)
        v0, w0 = self._state
        self._state, self._time = (v0 + gain * (v - v0), w0 + gain * (w - w0)), now
        return self._state


# ---------------------------------------------------------------------------------------------
# Topological map
# ---------------------------------------------------------------------------------------------


@dataclass
class TopoMap:
    """Node images taken every `dt` seconds along a route, first node = start, last = goal.

    images: list of uint8 (H, W, 3) RGB. positions: optional (N, 2) metres, for evaluation
    and plots only (the navigator never reads them).
    """

    images: list[np.ndarray]
    dt: float = 1.0
    positions: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.images:
            raise ValueError("a topological map needs at least one node image")
        for i, img in enumerate(self.images):
            if not (isinstance(img, np.ndarray) and img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3):
                raise ValueError(f"topomap node {i}: expected a uint8 (H, W, 3) image")
        if self.positions is not None:
            self.positions = np.asarray(self.positions, dtype=np.float64)
            if self.positions.shape != (len(self.images), 2):
                raise ValueError(f"topomap positions have shape {self.positions.shape}; "
                                 f"expected ({len(self.images)}, 2)")

    def __len__(self) -> int:
        return len(self.images)

    @classmethod
    def from_stream(cls, frames, timestamps, dt: float = 1.0, positions=None) -> "TopoMap":
        """Keep a frame whenever at least dt seconds passed since the last kept one.

        frames: iterable of uint8 (H, W, 3); timestamps: seconds, increasing;
        positions: optional (len(frames), 2).
        """
        images, kept_pos, last = [], [], -math.inf
        pos = None if positions is None else np.asarray(positions)
        for i, (frame, t) in enumerate(zip(frames, timestamps)):
            if t - last >= dt - 1e-9:
                images.append(np.asarray(frame))
                if pos is not None:
                    kept_pos.append(pos[i])
                last = t
        return cls(images, dt, None if pos is None else np.array(kept_pos))

    @classmethod
    def from_trajectory(cls, folder: str | Path, dt: float = 1.0, frame_rate_hz: float = 4.0) -> "TopoMap":
        """A map from a GNM trajectory folder (0.jpg ... and traj_data.pkl), one node per dt."""
        from .data import TrajectoryData

        traj = TrajectoryData.load(Path(folder))
        step = max(1, round(dt * frame_rate_hz))
        idx = list(range(0, len(traj), step))
        if idx[-1] != len(traj) - 1:
            idx.append(len(traj) - 1)  # the goal is the route's last frame
        images = [_read_rgb(traj.image_path(i)) for i in idx]  # as recorded; preprocess crops
        return cls(images, dt, traj.position[idx], {"source": str(folder), "frames": idx})

    def save(self, folder: str | Path) -> Path:
        """Write node images 0.png ... (N-1).png (lossless) and topomap.json."""
        import cv2

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        for i, img in enumerate(self.images):
            if not cv2.imwrite(str(folder / f"{i}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
                raise OSError(f"could not write {folder / f'{i}.png'}")
        meta = {"nodes": len(self.images), "dt": self.dt, "meta": self.meta,
                "positions": None if self.positions is None else self.positions.tolist()}
        (folder / "topomap.json").write_text(json.dumps(meta, indent=1))
        return folder

    @classmethod
    def load(cls, folder: str | Path) -> "TopoMap":
        folder = Path(folder)
        meta_path = folder / "topomap.json"
        if not meta_path.is_file():
            raise FileNotFoundError(f"{meta_path}: not a topological map folder (no topomap.json)")
        meta = json.loads(meta_path.read_text())
        images = [_read_rgb(folder / f"{i}.png") for i in range(int(meta["nodes"]))]
        return cls(images, float(meta["dt"]), meta.get("positions"), meta.get("meta", {}))


# ---------------------------------------------------------------------------------------------
# Localisation and the navigator
# ---------------------------------------------------------------------------------------------


class Localizer:
    """The closest topological-map node, from f_d's predicted distances over a window.

    Upstream takes argmin over [closest - r, closest + r] on every tick. When two far-apart
    nodes look alike the window shifts with each answer and the estimate flickers between
    them even while the robot stands still. Here a move away from the current node must beat
    it by `margin` times the spread (max - min) of the window's distances, so the hysteresis
    scales with what the head actually predicts (a fixed margin of 0.5 steps froze a head whose
    predictions spanned 0.04), and a jump of more than `max_jump` nodes must win `confirm`
    ticks in a row before it is taken.
    """

    def __init__(self, num_nodes: int, radius: int = 4, margin: float = 0.1, max_jump: int = 2,
                 confirm: int = 3, start: int = 0):
        self.num_nodes, self.radius = num_nodes, radius
        self.margin, self.max_jump, self.confirm = margin, max_jump, confirm
        self.closest = start
        self._pending: tuple[int, int] | None = None  # (candidate, ticks it has won)

    def window(self) -> range:
        return range(max(0, self.closest - self.radius), min(self.num_nodes, self.closest + self.radius + 1))

    def update(self, window: range, distances: np.ndarray) -> int:
        """distances (len(window),) predicted for the nodes in `window`; returns the closest."""
        best = window[int(np.argmin(distances))]
        current = distances[self.closest - window.start]
        margin = self.margin * float(np.max(distances) - np.min(distances))
        if best == self.closest or distances[best - window.start] > current - margin:
            self._pending = None
            return self.closest
        if abs(best - self.closest) <= self.max_jump:
            self.closest, self._pending = best, None
            return best
        count = self._pending[1] + 1 if self._pending and self._pending[0] == best else 1
        self._pending = (best, count)
        if count >= self.confirm:
            self.closest, self._pending = best, None
        return self.closest


class PositionLocalizer(Localizer):
    """Localisation from known positions (an oracle in simulation, or motion capture): the
    node nearest to `position` within the window, ignoring f_d. Set `position` before each
    tick. Used to measure goal-following apart from localisation."""

    def __init__(self, node_positions: np.ndarray, radius: int = 4, start: int = 0):
        super().__init__(len(node_positions), radius, start=start)
        self.node_positions = np.asarray(node_positions, dtype=np.float64)  # (N, 2)
        self.position: np.ndarray | None = None  # (2,) metres, the robot's

    def update(self, window: range, distances: np.ndarray) -> int:
        if self.position is None:
            raise RuntimeError("PositionLocalizer: set .position before each tick")
        near = np.linalg.norm(self.node_positions[window.start : window.stop] - self.position, axis=1)
        self.closest = window.start + int(np.argmin(near))
        return self.closest


SUBGOAL_RULES = ("next", "upstream")
SAMPLE_CHOICES = ("first", "random", "consistent", "medoid", "consistent_mean", "mean")
# "consistent_mean": the samples within this share of the chosen plan's length (mean waypoint
# distance) of it go the same way round everything, and their mean drives
MODE_RADIUS = 0.25


def samples_mean(samples: np.ndarray) -> np.ndarray:
    """The mean (T, 2) of the samples (S, T, 2) that hold no NaN (NaN where every one does)."""
    finite = np.isfinite(samples).all(axis=(1, 2))
    return samples[finite].mean(axis=0) if finite.any() else np.full(samples.shape[1:], np.nan)


def mode_mean(samples: np.ndarray, chosen: int, radius: float = MODE_RADIUS) -> np.ndarray:
    """The mean (T, 2) of the samples (S, T, 2) whose mean waypoint distance to sample `chosen`
    is at most `radius` times that sample's length (its last waypoint's distance from the
    robot): those that go the same way. Samples with a NaN never count."""
    ref = samples[chosen]
    gap = np.linalg.norm(samples - ref, axis=-1).mean(axis=-1)  # (S,), NaN for a NaN sample
    members = gap <= radius * float(np.linalg.norm(ref[-1]))
    members[chosen] = True
    return samples[members].mean(axis=0)


def plan_after_tick(plan: np.ndarray, v: float, w: float, dt: float) -> np.ndarray:
    """A plan (T, 2) in the robot frame of one tick, seen from the pose the robot reaches by
    driving (v, w) for dt (the exact unicycle arc): (T, 2) in the new robot frame.

    The arc ends at (v/w sin(w dt), v/w (1 - cos(w dt))) turned by w dt (a straight line of
    v dt when w is 0); each point p becomes R(-w dt) (p - that end point).
    """
    theta = w * dt
    if abs(w) < 1e-9:
        end = np.array([v * dt, 0.0])
    else:
        end = np.array([v / w * math.sin(theta), v / w * (1.0 - math.cos(theta))])
    c, s = math.cos(theta), math.sin(theta)
    rotate_back = np.array([[c, s], [-s, c]])  # R(-theta)
    return (np.asarray(plan, dtype=np.float64) - end) @ rotate_back.T


@dataclass
class NavOutput:
    """What one navigator tick decided."""

    waypoint: np.ndarray  # (2,) metres, robot frame, the tracked waypoint of the chosen sample
    samples: np.ndarray  # (S, T_a, 2) metres, all sampled trajectories
    chosen: int  # index of the chosen sample
    closest_node: int | None = None  # navigate only
    subgoal: int | None = None
    distances: np.ndarray | None = None  # f_d over the window
    reached: bool = False  # the closest node is the map's last


class Navigator:
    """Wraps a StreamingPolicy for navigation along a TopoMap or goal-masked exploration.

    mode "navigate" needs a topomap; "explore" ignores it. steps: K.

    choose, which of the samples drives (SAMPLE_CHOICES):
    - "first": sample 0, as upstream NoMaD's deployment (`naction[0]`). The noise is new on
      every tick, so this is a random sample per tick, as is
    - "random": uniform over the samples, seeded by `seed`.
      When the samples disagree about the side of an obstacle, both pick a side anew on each
      tick, and the angular command can flip sign from one tick to the next (a robot that
      shakes between left and right).
    - "consistent": the sample nearest the previous tick's plan. That plan (the chosen sample,
      (T_a, 2) metres) is moved into this tick's robot frame by the arc the robot drove on the
      command it gave (`plan_after_tick`), and advanced by one tick along its waypoints
      (dt / step_s waypoints: one when a tick is a waypoint step, as upstream); the cost of
      sample s is the mean distance ||A_s[i] - plan(i + dt / step_s)||. With no previous plan
      (the first tick, after `reset`) or a new subgoal, it falls back to "random".
    - "medoid": the sample with the least mean distance to the others, the middle of the
      samples' spread. A plan is a draw from the demonstrations' distribution, noise included;
      the medoid drives its typical path and, when the samples split into two groups (left or
      right of an obstacle), one from the larger group.
    - "consistent_mean": as "consistent", then the mean of the samples that go the same way as
      the chosen one (mean waypoint distance to it at most MODE_RADIUS of its length) drives:
      the side stays the consistent choice's, and the noise of a single draw, which moves the
      tracked waypoint from tick to tick, is averaged out. `NavOutput.chosen` is the consistent
      sample; `NavOutput.waypoint` is the mean's.
    - "mean": the mean of all the samples drives (`samples_mean`); `NavOutput.chosen` is the
      sample nearest it. Each tick's noise is new, as with "first", and its draw is averaged
      out rather than driven, so the plan moves little from tick to tick without holding on to
      the previous one. Where the samples split round an obstacle the mean goes between them
      (the risk "consistent_mean" avoids).
    Measured (the shipped small FlowNav at K = 2, smoothing 0.35 s, the same 96 navigation runs
    in the tuning scenes 2500-2547; `sim-eval --choose`): the goal reached in 66 (first), 60
    (consistent), 63 (medoid) and 62 (consistent_mean) of 96, dw 0.081, 0.041, 0.040 and 0.035
    rad/s against the expert's 0.034; "first" with 0.7 s smoothing 63, dw 0.047. No pair's
    success differs beyond chance (sign tests, p >= 0.26): the choice trades steadiness, not
    arrivals.
    The FlowNav checkpoint shipped now, on the same 96 runs (weights rounded as released):
    first 68 (dw 0.079), consistent 63 (0.042), mean 69 (0.037), expert 0.034; on 96 more
    (scenes 2548-2595): first 65 (0.079), consistent 65 (0.041), mean 63 (0.033), expert
    0.035. Over the 192, first 133, mean 132 and consistent 128 arrivals (mean against
    consistent: McNemar p 0.11 and 0.77): no success difference resolved, and the steadiest
    plan, within the expert's dw on the second set. Holding one noise for 4 ticks and driving
    its sample (a trial): 56 of the first 96, dw 0.068.
    guidance: classifier-free guidance of a navigation tick's samples (`model.guided`): every
    step integrates v_masked + guidance (v_goal - v_masked), the goal-masked velocity from
    the same frames (the policy's `context(None)`) beside the subgoal's; 1 (upstream) samples
    the goal's field alone, and exploration ticks are never guided. Goal masking trains both
    fields in one network, so guidance needs no other model; it doubles the U-Net's batch.
    Measured on the shipped FlowNav at K = 2 (consistent choice, smoothing 0.35 s, weights
    rounded; tuning scenes 2500-2547 and 2548-2595, 96 runs each): w = 1 63 and 65 arrivals,
    w = 3 67 and 69, w = 5 69 and 69; major collisions 26, 25, 15 on the first set, 29, 26,
    23 on the second; dw 0.042, 0.061, 0.099 rad/s (expert 0.034): fewer crashes, at the
    cost of a less steady plan. w = 8 arrived in 12 of the first 21 runs, where w = 1 and 5
    arrived in 15 (dw 0.1 to 0.4). w = 3 against 1 on more sets: scenes 2600-2695 (1 run
    each) 69 against 60; the held-out routes of RESULTS.md (500-507, 1500-1507, 3 each) 43
    against 35 of 48; the untuned scenes 4500-4515 26 against 31 of 48 (more crashes there:
    21 against 14). On the three tuning sets (the first set's pair as the eager sampler ran
    it, 67 against 62) 205 against 187 of 288 paired runs (42 runs only w = 3 reached, 24
    only w = 1; McNemar p = 0.04), the choice; with the held-out and untuned runs, measured
    after it, 274 against 253 of 384 (58 and 37; p = 0.04), major collisions 99 against 117.
    So the simulator's
    and the robot's default is 3 (`EpisodeConfig.guidance`, `DeployParams.guidance`); this
    class keeps 1, the paper's sampler, for a caller that sets nothing. Afterwards, on the 48
    held-out scenes of RESULTS.md (500-523, 1500-1523, one route each): w = 1 32, 3 36, 5 35
    of 48.
    subgoal: "next" conditions on the node after the closest one, always (with nodes 4 steps
    apart, 0.5 to 1.5 node spacings ahead: inside the goal range whose actions were trained);
    "upstream" on the closest node until its predicted distance falls below
    `close_threshold`, which stays on the start node for good when f_d never predicts that low.

    policy: a `policy.StreamingPolicy`, or any object with its methods and `model.config`. A
    policy with a `preprocess(frames) -> (N, 3, H, W)` method of its own is numpy throughout
    (the robot's torch-free runtime, `deploy.runtime.OnnxStreamingPolicy`): the navigator then
    seeds a numpy generator. Otherwise frames go through `model.preprocess` and the noise comes
    from a torch.Generator, as before; torch is imported only then (`_TorchOps`).
    """

    def __init__(self, policy: StreamingPolicy, robot: RobotConfig, topomap: TopoMap | None = None,
                 mode: str = "navigate", steps: int = 2, num_samples: int = 8, choose: str = "consistent",
                 radius: int = 4, close_threshold: float = 3.0, seed: int = 0, localizer: Localizer | None = None,
                 subgoal: str = "next", guidance: float = 1.0):
        if mode not in ("navigate", "explore"):
            raise ValueError(f"mode={mode!r}: choose 'navigate' or 'explore'")
        if subgoal not in SUBGOAL_RULES:
            raise ValueError(f"subgoal={subgoal!r}: choose one of {SUBGOAL_RULES}")
        self.subgoal_rule = subgoal
        if isinstance(guidance, bool) or not isinstance(guidance, (int, float)) or not math.isfinite(guidance) \
                or guidance < 0:
            raise ValueError(f"guidance={guidance!r}: must be a finite number >= 0 (1: no guidance)")
        self.guidance = float(guidance)
        if choose not in SAMPLE_CHOICES:
            raise ValueError(f"choose={choose!r}: choose one of {SAMPLE_CHOICES}")
        if mode == "navigate" and topomap is None:
            raise ValueError("mode='navigate' needs a topological map")
        self.policy, self.robot, self.mode = policy, robot, mode
        self.steps, self.num_samples, self.choose = steps, num_samples, choose
        self.close_threshold = close_threshold
        # seconds between the plan's waypoints: its context frames' spacing, in ticks
        self.step_s = getattr(policy, "stride", 1) / robot.rate_hz
        self.scale = robot.scale(self.step_s)  # metres per waypoint unit
        self._pd = self.controller()  # the command each plan gives, for "consistent"
        self._plan: tuple[np.ndarray, float, float, int | None] | None = None  # last tick's plan,
        # its (v, w) and its subgoal
        self.image_size = policy.model.config.image_size
        self._ops = _NumpyOps(policy, seed) if hasattr(policy, "preprocess") else _TorchOps(self.image_size, seed)
        self.generator = self._ops.generator
        if robot.waypoint_index >= policy.model.config.len_traj_pred:
            raise ValueError(f"RobotConfig.waypoint_index={robot.waypoint_index} is past the "
                             f"{policy.model.config.len_traj_pred} predicted waypoints")
        self.topomap = topomap
        self.nodes = None
        if topomap is not None:
            # Node images preprocessed once: (N, 3, H, W); g encodes a window of them per tick.
            self.nodes = self._ops.cat([self._ops.preprocess(img) for img in topomap.images])
            self.localizer = localizer or Localizer(len(topomap), radius)

    def controller(self) -> PDController:
        """A controller for this navigator's waypoints: the robot's rule at the plan's pace."""
        return PDController(self.robot, self.step_s)

    def reset(self) -> None:
        """Empty the context (e.g. after a camera dropout) and forget the last plan; the
        localisation is kept."""
        self.policy.reset()
        self._plan = None

    @property
    def ready(self) -> bool:
        return self.policy.ready

    def observe(self, frame: np.ndarray) -> None:
        """Feed one camera frame, uint8 (H, W, 3) RGB."""
        self.policy.observe(self._ops.preprocess(frame)[0])

    def act(self) -> NavOutput:
        """One decision from the current context (call `observe` first)."""
        out = NavOutput(np.zeros(2), np.zeros((0, 0, 2)), 0)
        if self.mode == "explore":
            cond = self.policy.context(None)  # (1, D)
        else:
            window = self.localizer.window()
            cond_all = self.policy.context(self.nodes[window.start : window.stop])  # (n, D)
            distances = _numpy(self.policy.distances(cond_all))
            closest = self.localizer.update(window, distances)
            d_closest = distances[closest - window.start]
            last = len(self.topomap) - 1
            advance = self.subgoal_rule == "next" or d_closest < self.close_threshold
            # within this tick's window (the closest may have moved to its edge)
            subgoal = min(closest + 1, last, window.stop - 1) if advance else closest
            out.closest_node, out.subgoal, out.distances = closest, subgoal, distances
            out.reached = closest == last
            cond = cond_all[subgoal - window.start : subgoal - window.start + 1]
        # the goal-masked context guides only a goal's samples; a policy is asked for guidance
        # only when it is used (1 is every policy's plain sampler)
        guide = {"guidance": self.guidance} if self.mode == "navigate" and self.guidance != 1.0 else {}
        samples = self.policy.sample(cond, self.num_samples, self.steps, generator=self.generator, **guide)[0]
        samples = _numpy(samples) * self.scale  # (S, T_a, 2) metres
        if self.choose == "mean":
            plan = samples_mean(samples)
            chosen = self._nearest(samples, plan)
        else:
            chosen = self._choose(samples, out.subgoal)
            plan = mode_mean(samples, chosen) if self.choose == "consistent_mean" else samples[chosen].copy()
        out.samples, out.chosen = samples, chosen
        out.waypoint = plan[self.robot.waypoint_index].copy()
        self._plan = (plan, *self._pd.velocity(*out.waypoint), out.subgoal)
        return out

    def _choose(self, samples: np.ndarray, subgoal: int | None) -> int:
        """The index of the sample to drive, from samples (S, T_a, 2) metres (see `choose`)."""
        if self.choose == "first":
            return 0
        finite = np.isfinite(samples).all(axis=(1, 2))  # a sample with a NaN never wins
        if self.choose == "medoid" and finite.any():
            ok = np.flatnonzero(finite)
            pair = np.linalg.norm(samples[ok, None] - samples[None, ok], axis=-1).mean(axis=-1)  # (n, n)
            return int(ok[np.argmin(pair.sum(axis=1))])
        if (self.choose in ("consistent", "consistent_mean") and self._plan is not None
                and self._plan[3] == subgoal and finite.any()):
            plan, v, w, _ = self._plan
            expected = self._advance(plan_after_tick(plan, v, w, self.robot.dt))  # (n, 2)
            cost = np.linalg.norm(samples[:, : len(expected)] - expected, axis=-1).mean(axis=1)  # (S,)
            return int(np.argmin(np.where(finite, cost, np.inf)))
        return self._ops.randint(len(samples))

    def _nearest(self, samples: np.ndarray, plan: np.ndarray) -> int:
        """"mean": the index of the sample nearest the plan (mean waypoint distance), for the
        plots; a sample with a NaN never wins, and with no finite sample a random one."""
        finite = np.isfinite(samples).all(axis=(1, 2))
        if not finite.any():
            return self._ops.randint(len(samples))
        gap = np.linalg.norm(samples - plan, axis=-1).mean(axis=-1)  # (S,)
        return int(np.argmin(np.where(finite, gap, np.inf)))

    def _advance(self, plan: np.ndarray) -> np.ndarray:
        """A plan (T_a, 2) one tick later in its own time: waypoint i of the new plan is the old
        one's at index i + dt / step_s (linearly interpolated; one index when a tick is a
        waypoint step), for every i that stays within the old plan."""
        index = np.arange(len(plan))
        at = index + self.robot.dt / self.step_s
        at = at[at <= index[-1] + 1e-9]
        return np.stack([np.interp(at, index, plan[:, j]) for j in range(plan.shape[1])], axis=1)


class _TorchOps:
    """How the navigator feeds and seeds a PyTorch policy (`policy.StreamingPolicy`). torch is
    imported here rather than at the top, so that the navigator runs without it on a robot."""

    def __init__(self, image_size: tuple[int, int], seed: int):
        import torch

        from .model import preprocess

        self._torch, self._preprocess, self.image_size = torch, preprocess, image_size
        self.generator = torch.Generator().manual_seed(seed)

    def preprocess(self, frames):  # uint8 (H, W, 3) or (N, H, W, 3) -> (N, 3, H, W) tensor
        return self._preprocess(frames, self.image_size)

    def cat(self, parts):
        return self._torch.cat(parts)

    def randint(self, n: int) -> int:
        return int(self._torch.randint(0, n, (1,), generator=self.generator))


class _NumpyOps:
    """The same for a numpy policy, which brings its own `preprocess` (deploy/runtime.py)."""

    def __init__(self, policy, seed: int):
        self.preprocess = policy.preprocess
        self.generator = np.random.default_rng(seed)

    def cat(self, parts):
        return np.concatenate(parts)

    def randint(self, n: int) -> int:
        return int(self.generator.integers(n))


def _numpy(x) -> np.ndarray:
    """A policy output (torch tensor on any device, or numpy array) as a numpy array."""
    return x.cpu().numpy() if hasattr(x, "cpu") else np.asarray(x)


def _read_rgb(path: Path) -> np.ndarray:
    """One image file as uint8 (H, W, 3) RGB, at its recorded size."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{path}: missing or unreadable image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
