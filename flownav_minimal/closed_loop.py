"""Closed-loop runs in the simulator: navigation along a topological map, and exploration.

    python -m flownav_minimal sim-eval --checkpoint RUN --mode navigate --K 2,5,10 \\
        --episodes 3 --scene-seeds 500,501,502 --json OUT.json

Navigate. In each scene the expert (noise-free) drives a route from a random start to a goal
3 to 6 m away and records one topological-map node every `node_steps` waypoint steps (4, as
upstream's one node per second at 4 Hz; here 4 * context_spacing / 4 Hz seconds). The start
faces the route's path, as a map is recorded by driving off from where the robot will be put
down (and as the training routes start): a start facing away would make the first subgoals
images of what is behind the robot, which no training sample shows. The robot then starts at
the route's start, perturbed by up to 0.15 m and 15 degrees, and must come within 0.5 m of the
last node's position within the time limit and before any major collision: the paper counts a
frontal crash or being stuck for over 10 s as a collision the robot cannot recover from, so the
run ends there. Beside that rate, "stop rule" is the share the
robot's own loop would have ended within 0.5 m: it stops for good at the first decision whose
closest node is the map's last (`deploy.core.RobotLoop`, as upstream), where the simulated
run drives on until it is near the goal, out of time or at a major collision; a run that comes within 0.5 m first
drives on for up to `EpisodeConfig.after_goal_s` to see where the rule would stop it (its
outcome, collisions and time are those at 0.5 m). `--localisation oracle` picks
the closest node from the robot's true position instead of the distance head, which measures
goal-following apart from localisation.

Explore. The goal is masked; the robot drives from a random start for `explore_time` seconds.
The paper's success is a run without collision; the area covered counts the 0.25 m cells the
robot's footprint swept.

Recover. The goal is masked; the robot starts 5-15 cm short of an obstacle, facing it, its
context the frames of a straight approach, and succeeds when it has no collision in 5 s
(`recover_episode`). Beside its rate the table gives the noise-free expert's from the same
starts (`expert_recovers`), so that a low rate reads as the policy's, not the test's.

The policy runs at `policy_hz` against the sim clock (the controller, `navigator.PDController`,
at the sim's 20 Hz on the latest waypoint); the reported latency is the wall time of each navigator decision.
Results: JSON records per episode, a markdown table with 95% confidence intervals (Wilson for
rates, normal approximation for means), and top-down plots of rollouts with the sampled
trajectories at a few ticks.

Steadiness. `dw_per_tick` is the mean |w_k - w_(k-1)| (rad/s) of the angular command over
consecutive navigator decisions: how much the robot's turn changes from one decision to the
next, which a sample choice that flips sides makes large (`--choose`, `Navigator`). Navigate
records beside it `expert_dw_per_tick`, the same for the noise-free expert on the same route,
its turn rate per tick read from its heading every tick (it drives the route once more,
without rendering).
"""

from __future__ import annotations

import argparse
import io
import json
import math
import multiprocessing
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from . import cli
from .cli import CommandError
from .model import FlowNav
from .navigator import SAMPLE_CHOICES, SUBGOAL_RULES, Navigator, PositionLocalizer, RobotConfig, TopoMap
from .policy import DATA_RATE_HZ, StreamingPolicy, accelerate, context_stride, torch_threads
from .runs import check_steps, load_model, resolve_checkpoint

PERTURB_XY, PERTURB_YAW = 0.15, math.radians(15)
SUCCESS_RADIUS = 0.5  # m to the last node's position
NAV_ROUTE_DISTANCE = (3.0, 6.0)  # m, straight-line start-goal distance of a navigation route
COVER_CELL = 0.25  # m, cells for the covered area
# recover: the start's clearance beyond the robot's radius, its heading's largest angle off the
# nearest obstacle, the speed of the straight approach that fills the context, the run's length
MODES = ("navigate", "explore", "recover")
RECOVER_CLEARANCE = (0.05, 0.15)  # m
RECOVER_FACING = math.radians(30.0)
RECOVER_APPROACH_V = 0.2  # m/s
RECOVER_TIME = 5.0  # s
RECOVER_EXPERT_GOAL = (2.0, 4.0)  # m: the reference expert drives from the start to a goal this far
LOCALISATIONS = ("model", "oracle")  # navigate: f_d and the Localizer, or the true position


@dataclass
class EpisodeConfig:
    """Everything an episode's outcome depends on besides the policy and the scene."""

    policy_hz: float = 4.0  # navigator decisions per sim second (the data's frame rate)
    node_steps: float = 4.0  # waypoint steps between topological-map nodes (upstream: 1 s at 4 Hz)
    localisation: str = "model"  # "model": f_d and the Localizer; "oracle": the true position
    subgoal: str = "next"  # the Navigator's subgoal rule (SUBGOAL_RULES)
    choose: str = "consistent"  # the Navigator's sample choice (SAMPLE_CHOICES); upstream: "first"
    # navigate: the Navigator's classifier-free guidance weight; 1: none (upstream). 3: on the
    # shipped FlowNav at K = 2 in the tuning scenes, 205 arrivals in 288 paired runs against 187
    # at 1 (McNemar p 0.04; the Navigator's docstring has each set), as many as 5 at a steadier dw
    guidance: float = 3.0
    time_limit_factor: float = 3.0  # navigate: limit = factor * expert time + 10 s
    # navigate: once within SUCCESS_RADIUS the run has its outcome, and the robot drives on for
    # up to this long to see where its own goal rule stops it (`run_episode`'s "reached")
    after_goal_s: float = 5.0
    explore_time: float = 60.0  # s of sim time per exploration run
    plot_ticks: int = 4  # sampled trajectories drawn at this many ticks
    # the controller; its rate_hz is policy_hz's (a plan's waypoint step is stride / rate_hz seconds)
    robot: RobotConfig = field(default_factory=lambda: RobotConfig(max_v=0.3, max_w=1.0, rate_hz=4.0))

    def __post_init__(self):
        """One line naming the field at fault, before any episode runs; robot.rate_hz set to
        policy_hz, so that the controller paces a plan as the policy's context spacing does."""
        choices = {"localisation": LOCALISATIONS, "subgoal": SUBGOAL_RULES, "choose": SAMPLE_CHOICES}
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"EpisodeConfig.{name}={getattr(self, name)!r}: choose one of {allowed}")
        positive = ("policy_hz", "node_steps", "explore_time")
        for name in positive + ("time_limit_factor", "after_goal_s", "guidance"):
            value = getattr(self, name)
            ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
            if not ok or value < 0 or (value == 0 and name in positive):
                bound = "> 0" if name in positive else ">= 0"
                raise ValueError(f"EpisodeConfig.{name}={value!r}: must be a finite number {bound}")
        if isinstance(self.plot_ticks, bool) or not isinstance(self.plot_ticks, int) or self.plot_ticks < 0:
            raise ValueError(f"EpisodeConfig.plot_ticks={self.plot_ticks!r}: must be an integer >= 0")
        if self.robot.rate_hz != self.policy_hz:
            self.robot = replace(self.robot, rate_hz=float(self.policy_hz))


@dataclass
class Episode:
    """One closed-loop run, as written to the JSON."""

    mode: str
    scene_seed: int
    episode: int
    K: int
    success: bool
    minor_collisions: int
    major_collisions: int
    path_length_m: float
    time_s: float
    latency_ms_median: float
    route_length_m: float | None = None  # navigate: the expert's route
    final_distance_m: float | None = None  # navigate: to the last node
    area_m2: float | None = None  # explore
    localisation: str | None = None  # navigate: "model" or "oracle"
    dw_per_tick: float | None = None  # rad/s, mean |change of w| between decisions
    expert_dw_per_tick: float | None = None  # navigate: the same for the expert on the route
    expert_success: bool | None = None  # recover: the noise-free expert's drive from the start is collision-free
    choose: str | None = None  # the sample choice
    guidance: float | None = None  # navigate: the classifier-free guidance weight (1: none)
    hits: dict[str, int] | None = None  # collision events by what was hit first (`collision_hits`)
    majors: dict[str, int] | None = None  # major collision events by reason, frontal or stuck (`major_reasons`)
    # navigate: when the closest node first was the map's last, where the robot's own loop stops
    # for good (`run_episode`), and the distance to the goal then; None if it never was
    reached_s: float | None = None
    reached_distance_m: float | None = None
    trace: dict = field(default_factory=dict)  # poses and sampled trajectories, for plots

    def record(self) -> dict:
        d = asdict(self)
        d.pop("trace")
        return d


def collision_hits(world) -> dict[str, int]:
    """The world's collision events so far by what each hit first (wall, chamfer, box, sofa,
    table, chair, low_contrast, glass: `sim.world.CollisionEvent.category`), minor and major."""
    return dict(sorted(Counter(event.category for event in world.events).items()))


def major_reasons(world) -> dict[str, int]:
    """The world's major collision events so far by what made each major: "frontal" (a
    crash at speed) or "stuck" (blocked too long; `sim.world.CollisionEvent.reason`)."""
    return dict(sorted(Counter(event.reason for event in world.events if event.major).items()))


def _world_samples(pose, samples: np.ndarray) -> np.ndarray:
    """Robot-frame samples (S, T, 2) metres -> world frame at pose (x, y, yaw)."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    rot = np.array([[c, -s], [s, c]])
    return samples @ rot.T + np.array(pose[:2])


def run_episode(world, navigator: Navigator, config: EpisodeConfig, duration: float,
                goal_xy: np.ndarray | None = None, on_step=None, stop_on_major: bool = False) -> dict:
    """Drive the world with the navigator for at most `duration` sim seconds.

    The run ends on reaching goal_xy (within SUCCESS_RADIUS), at `duration`, or, with
    `stop_on_major`, at the first major collision. `on_step(step, image, pose)`, where given,
    sees every physics step's camera frame and pose before the step is decided and driven
    (`collect` keeps the data's frames from it). Returns, up to
    that end: poses, latencies, the angular command w of each decision interval (the mean of
    the commands sent over it, as the expert's is read from its heading), the sampled
    trajectories of `plot_ticks` evenly spread decisions, and "end": the sim time, the
    collision counts and what was hit (`collision_hits`) then. Also "reached": (sim time,
    distance to goal_xy) at the first decision whose closest node was the map's last, where the
    robot's own loop stops for good (`deploy.core.RobotLoop`, as upstream's navigate.py), or
    None; to find it the robot drives on after reaching goal_xy for up to
    `config.after_goal_s`, a drive that counts for nothing else.
    """
    pd = navigator.controller()
    decide_every = _decide_every(world, config)
    image = world.render()
    poses, latencies, ticks, w_commands, step = [world.pose], [], [], [], 0
    tick_w: list[float] = []  # the commands sent since the last decision
    reached = None  # (time, distance to goal_xy) of the first decision at the map's last node
    plot_every = max(1, int(duration * config.policy_hz) // max(1, config.plot_ticks))
    end = None  # the run's outcome, taken when it reaches goal_xy: the drive after it only looks for "reached"
    while world.time < duration - 1e-9 and not (end is not None and reached is not None):
        if on_step is not None:
            on_step(step, image, world.pose)
        if step % decide_every == 0:
            navigator.observe(image)
            if isinstance(getattr(navigator, "localizer", None), PositionLocalizer):
                navigator.localizer.position = np.array([world.pose.x, world.pose.y])
            if tick_w:
                w_commands.append(float(np.mean(tick_w)))
            tick_w = []
            if navigator.ready:
                start = time.perf_counter()
                out = navigator.act()
                latencies.append((time.perf_counter() - start) * 1e3)
                pd.set_waypoint(out.waypoint, world.time)
                if out.reached and reached is None and goal_xy is not None:
                    reached = (world.time, float(np.hypot(world.pose.x - goal_xy[0], world.pose.y - goal_xy[1])))
                if len(latencies) % plot_every == 1 or plot_every == 1:
                    ticks.append({"step": step, "pose": list(world.pose),
                                  "samples": _world_samples(world.pose, out.samples).tolist(),
                                  "chosen": out.chosen})
        v, w = pd.command(world.time)
        if latencies:
            tick_w.append(w)
        image, pose, _ = world.step(v, w)
        poses.append(pose)
        step += 1
        if end is None and goal_xy is not None and np.hypot(pose.x - goal_xy[0], pose.y - goal_xy[1]) < SUCCESS_RADIUS:
            end = _run_end(world, poses, latencies, ticks, w_commands, tick_w)
            duration = min(duration, world.time + config.after_goal_s)
        if stop_on_major and end is None and world.events and world.events[-1].major:
            end = _run_end(world, poses, latencies, ticks, w_commands, tick_w)
            break
    if end is None:
        end = _run_end(world, poses, latencies, ticks, w_commands, tick_w)
    xy = np.array([[p.x, p.y] for p in end.pop("poses")])
    return {"poses": xy.tolist(), **end, "path_length": float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum()),
            "reached": reached}


def _run_end(world, poses: list, latencies: list, ticks: list, w_commands: list, tick_w: list) -> dict:
    """run_episode's record at the moment the run's outcome is decided: copies of what it has
    logged so far (the open decision interval's commands `tick_w` closed into one more w), and
    the world's time and collisions then."""
    counts = world.collision_counts()
    w = w_commands + ([float(np.mean(tick_w))] if tick_w else [])
    return {"poses": list(poses), "latencies": list(latencies), "ticks": list(ticks), "w": w,
            "end": {"time": world.time, "minor": counts["minor"], "major": counts["major"],
                    "hits": collision_hits(world), "majors": major_reasons(world)}}


def mean_abs_change(values) -> float | None:
    """Mean |x_k - x_(k-1)| of a sequence; None with fewer than two values."""
    values = np.asarray(values, dtype=np.float64)
    return float(np.abs(np.diff(values)).mean()) if len(values) > 1 else None


def expert_dw_per_tick(world, start, goal, seed: int, tick_steps: int) -> float | None:
    """Mean |change of w| (rad/s) between ticks of `tick_steps` sim steps for the noise-free
    expert driving from `start` to `goal` (no rendering). w per tick is its heading change over
    the tick / the tick's length, the mean of its 20 Hz commands over the tick. The world is
    left at the route's end."""
    from .sim import Expert, ExpertConfig
    from .sim.world import wrap_angle

    world.reset(pose=start, render=False)
    route = Expert(world, ExpertConfig.noiseless(), seed=seed).drive_to(goal, record_every=tick_steps,
                                                                        render=False)
    yaw = route.yaw
    w = [wrap_angle(b - a) / (tick_steps * world.dt) for a, b in zip(yaw[:-1], yaw[1:])]
    return mean_abs_change(w)


def covered_area(xy: np.ndarray, radius: float = 0.17, cell: float = COVER_CELL) -> float:
    """m^2 of the cell grid swept by a round footprint of `radius` along the path xy (N, 2)."""
    cells = set()
    r = int(math.ceil(radius / cell))
    for x, y in xy:
        i0, j0 = int(x // cell), int(y // cell)
        for di in range(-r, r + 1):
            for dj in range(-r, r + 1):
                cx, cy = (i0 + di + 0.5) * cell, (j0 + dj + 0.5) * cell
                if math.hypot(cx - x, cy - y) <= radius + cell / 2:
                    cells.add((i0 + di, j0 + dj))
    return len(cells) * cell * cell


@dataclass
class NavigationRoute:
    """A navigation episode's route: where it starts, where it goes, the noise-free expert's
    drive there and the topological map recorded on that drive."""

    start: object  # sim.world.Pose
    goal: tuple[float, float]
    route: object  # sim.expert.RouteResult
    topomap: TopoMap
    expert_seed: int


def navigation_route(model: FlowNav, world, config: EpisodeConfig, rng: np.random.Generator) -> NavigationRoute:
    """A random start and a goal NAV_ROUTE_DISTANCE away; the expert drives there recording a
    node every `config.node_steps` waypoint steps. Draws from `rng` in a fixed order."""
    from .sim import Expert, ExpertConfig

    world.reset(seed=int(rng.integers(1 << 31)), render=False)
    expert_seed = int(rng.integers(1 << 31))
    expert = Expert(world, ExpertConfig.noiseless(), seed=expert_seed)
    goal = expert.sample_goal(*NAV_ROUTE_DISTANCE)
    heading = expert.path_heading(goal)
    if heading is not None:  # the map is recorded driving off from the start, as on a robot
        world.reset(pose=(world.pose.x, world.pose.y, heading), render=False)
    start = world.pose
    node_dt = config.node_steps * model.config.context_spacing / DATA_RATE_HZ
    route = expert.drive_to(goal, record_every=max(1, round(node_dt / world.dt)))
    topo = TopoMap(route.images + [world.render()], node_dt,
                   np.vstack([route.position, [world.pose.x, world.pose.y]]))
    return NavigationRoute(start, goal, route, topo, expert_seed)


def reset_near(world, start, rng: np.random.Generator) -> None:
    """Put the robot up to PERTURB_XY / PERTURB_YAW off `start` (exactly at it where that
    lands in an obstacle)."""
    perturbed = (start.x + rng.uniform(-PERTURB_XY, PERTURB_XY), start.y + rng.uniform(-PERTURB_XY, PERTURB_XY),
                 start.yaw + rng.uniform(-PERTURB_YAW, PERTURB_YAW))
    world.reset(pose=perturbed, render=False)
    if world.in_collision():
        world.reset(pose=start, render=False)


def drive_route(model: FlowNav, world, nav_route: NavigationRoute, K: int, config: EpisodeConfig,
                rng: np.random.Generator, **run_options) -> dict:
    """The policy follows the route's topological map from near its start (`reset_near`) under
    `config` (localisation, subgoal rule, sample choice) within the navigation time limit;
    returns `run_episode`'s record (run_options: its on_step, stop_on_major)."""
    reset_near(world, nav_route.start, rng)
    topo = nav_route.topomap
    localizer = PositionLocalizer(topo.positions) if config.localisation == "oracle" else None
    nav = Navigator(_policy(model, config), config.robot, topo, mode="navigate", steps=K,
                    seed=int(rng.integers(1 << 31)), localizer=localizer, subgoal=config.subgoal,
                    choose=config.choose, guidance=config.guidance)
    limit = config.time_limit_factor * nav_route.route.time + 10.0
    return run_episode(world, nav, config, limit, topo.positions[-1], **run_options)


def route_outcome(run: dict, goal_xy) -> tuple[str, float]:
    """A navigation run's outcome and its final distance (m) to goal_xy: "success" within
    SUCCESS_RADIUS and before any major collision, else "major" after one, else "timeout"."""
    final = float(np.hypot(*(np.array(run["poses"][-1]) - goal_xy)))
    if run["end"]["major"]:
        return "major", final
    return ("success" if final < SUCCESS_RADIUS else "timeout"), final


def navigate_episode(model: FlowNav, scene_seed: int, episode: int, K: int, config: EpisodeConfig,
                     world=None) -> Episode:
    """Expert route -> topological map -> the robot follows it from a perturbed start.

    Success: within SUCCESS_RADIUS of the last node before the time limit and before any major
    collision, a collision the paper counts as one the robot cannot recover from (a frontal
    crash, or stuck for over 10 s); the run ends at its first major collision."""
    from .sim import World

    world = world or World(scene_seed)
    rng = np.random.default_rng([scene_seed, episode])
    nav_route = navigation_route(model, world, config, rng)
    start, goal, route, topo = nav_route.start, nav_route.goal, nav_route.route, nav_route.topomap
    expert_dw = expert_dw_per_tick(world, start, goal, nav_route.expert_seed, _decide_every(world, config))
    run = drive_route(model, world, nav_route, K, config, rng, stop_on_major=True)
    outcome, final = route_outcome(run, topo.positions[-1])
    end = run["end"]
    return Episode("navigate", scene_seed, episode, K, outcome == "success", end["minor"],
                   end["major"], run["path_length"], end["time"], _median(run["latencies"]),
                   route_length_m=route.driven_length, final_distance_m=final,
                   localisation=config.localisation, dw_per_tick=mean_abs_change(run["w"]),
                   expert_dw_per_tick=expert_dw, choose=config.choose, guidance=config.guidance,
                   hits=end["hits"], majors=end["majors"],
                   reached_s=run["reached"][0] if run["reached"] else None,
                   reached_distance_m=run["reached"][1] if run["reached"] else None,
                   trace={"route": topo.positions.tolist(), **run})


def explore_episode(model: FlowNav, scene_seed: int, episode: int, K: int, config: EpisodeConfig,
                    world=None) -> Episode:
    """Goal-masked driving from a random start for `explore_time` seconds."""
    from .sim import World

    world = world or World(scene_seed)
    rng = np.random.default_rng([scene_seed, episode, 1])
    world.reset(seed=int(rng.integers(1 << 31)), render=False)
    nav = Navigator(_policy(model, config), config.robot, None, mode="explore", steps=K,
                    seed=int(rng.integers(1 << 31)), choose=config.choose)
    run = run_episode(world, nav, config, config.explore_time)
    end = run["end"]
    return Episode("explore", scene_seed, episode, K, end["minor"] + end["major"] == 0,
                   end["minor"], end["major"], run["path_length"], end["time"],
                   _median(run["latencies"]), area_m2=covered_area(np.array(run["poses"])),
                   dw_per_tick=mean_abs_change(run["w"]), choose=config.choose, hits=end["hits"],
                   majors=end["majors"], trace=run)


def near_miss_start(world, rng: np.random.Generator, frames: int, frame_dt: float):
    """A start RECOVER_CLEARANCE from an obstacle facing it within RECOVER_FACING, and the
    `frames` poses (oldest first, `frame_dt` s apart, the last the start) of a straight
    approach to it at RECOVER_APPROACH_V through free space; None when 5,000 draws find none."""
    from .sim.scene import ROBOT_RADIUS
    from .sim.world import Pose

    grid = world.occupancy()
    back = RECOVER_APPROACH_V * frame_dt * np.arange(frames - 1, -1, -1)  # (frames,) m behind the start
    for _ in range(5000):
        x, y = grid.sample_point(rng, ROBOT_RADIUS + RECOVER_CLEARANCE[0])
        if not grid.clearance_at(x, y) - ROBOT_RADIUS <= RECOVER_CLEARANCE[1]:
            continue
        yaw = grid.obstacle_direction(x, y) + rng.uniform(-RECOVER_FACING, RECOVER_FACING)
        poses = [Pose(x - d * math.cos(yaw), y - d * math.sin(yaw), yaw) for d in back]
        if min(grid.clearance_at(p.x, p.y) for p in poses[:-1]) >= ROBOT_RADIUS + 0.04:
            return poses
    return None


def recover_episode(model: FlowNav, scene_seed: int, episode: int, K: int, config: EpisodeConfig,
                    world=None) -> Episode:
    """Near-miss recovery, goal masked: the context holds a straight approach that ends 5-15 cm
    short of an obstacle, facing it (`near_miss_start`); success is no collision in
    RECOVER_TIME s. The expert's data shows such states only with close calls
    (`sim.ExpertConfig.close_call_share`): a policy that never saw one drives on into the
    obstacle, and a collision it cannot get out of ends a navigation run."""
    from .sim import World

    world = world or World(scene_seed)
    rng = np.random.default_rng([scene_seed, episode, 2])
    policy = _policy(model, config)
    approach = near_miss_start(world, rng, model.config.context_size * policy.stride + 1, 1.0 / config.policy_hz)
    if approach is None:
        raise ValueError(f"scene {scene_seed}: no near-miss start found")
    expert_success = expert_recovers(world, approach[-1], seed=int(np.random.default_rng([scene_seed, episode, 3])
                                                                    .integers(1 << 31)))
    nav = Navigator(policy, config.robot, None, mode="explore", steps=K, seed=int(rng.integers(1 << 31)),
                    choose=config.choose)
    for pose in approach[:-1]:  # the start's own frame is the run's first observation
        world.reset(pose=pose, render=False)
        nav.observe(world.render())
    world.reset(pose=approach[-1], render=False)
    run = run_episode(world, nav, config, RECOVER_TIME)
    end = run["end"]
    return Episode("recover", scene_seed, episode, K, end["minor"] + end["major"] == 0,
                   end["minor"], end["major"], run["path_length"], end["time"],
                   _median(run["latencies"]), dw_per_tick=mean_abs_change(run["w"]), choose=config.choose,
                   expert_success=expert_success, hits=end["hits"], majors=end["majors"], trace=run)


def expert_recovers(world, start, seed: int) -> bool:
    """The reference for a recover start: does the noise-free expert, planning from `start` to
    a goal RECOVER_EXPERT_GOAL away, drive there without a collision? (Its whole drive counts,
    not only RECOVER_TIME s, so it is the stricter test.) On the held-out scenes 500-507 it
    does from 46 of 48 starts: the test asks for what the expert's data can teach."""
    from .sim import Expert, ExpertConfig

    world.reset(pose=start, render=False)
    expert = Expert(world, ExpertConfig.noiseless(), seed=seed)
    expert.drive_to(expert.sample_goal(*RECOVER_EXPERT_GOAL), record_every=None, render=False)
    counts = world.collision_counts()
    return counts["minor"] + counts["major"] == 0


def _decide_every(world, config: EpisodeConfig) -> int:
    """Sim steps per navigator decision."""
    return max(1, round(1.0 / (config.policy_hz * world.dt)))


def _policy(model: FlowNav, config: EpisodeConfig) -> StreamingPolicy:
    """The streaming policy, its context frames spaced as in the training data."""
    return StreamingPolicy(model, context_stride(model.config, config.policy_hz))


def _median(values: list[float]) -> float:
    return float(np.median(values)) if values else float("nan")


# ---------------------------------------------------------------------------------------------
# Statistics and the table
# ---------------------------------------------------------------------------------------------


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a rate; (0, 1) for n = 0."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def fisher_exact(k1: int, n1: int, k2: int, n2: int) -> float:
    """Two-sided p of Fisher's exact test that two rates, k1 of n1 and k2 of n2, are one: the
    probability, with the margins fixed, of a split no likelier than the observed one."""
    if not (0 <= k1 <= n1 and 0 <= k2 <= n2):
        raise ValueError(f"fisher_exact: {k1} of {n1} and {k2} of {n2} are not counts")
    total, n = k1 + k2, n1 + n2

    def weight(a: int) -> float:  # hypergeometric probability of a successes in the first group
        return math.comb(n1, a) * math.comb(n2, total - a) / math.comb(n, total)

    observed = weight(k1)
    splits = range(max(0, total - n2), min(n1, total) + 1)
    return min(1.0, sum(w for w in map(weight, splits) if w <= observed * (1 + 1e-9)))


def mean_interval(values: list[float], z: float = 1.96) -> tuple[float, float, float]:
    """Mean and its 95% normal-approximation interval."""
    if not values:
        return float("nan"), float("nan"), float("nan")
    m = float(np.mean(values))
    if len(values) < 2:
        return m, float("nan"), float("nan")
    half = z * float(np.std(values, ddof=1)) / math.sqrt(len(values))
    return m, m - half, m + half


def ratio_interval(numerators: list[float], denominators: list[float],
                   z: float = 1.96) -> tuple[float, float, float]:
    """sum(numerators) / sum(denominators), pooled over runs, and its 95% interval by the
    delta method (the ratio estimator's variance, var(n - R d) / (N mean(d)^2)): collisions per
    metre driven, where runs drive different distances."""
    num, den = np.asarray(numerators, float), np.asarray(denominators, float)
    if not len(num) or den.sum() <= 0:
        return float("nan"), float("nan"), float("nan")
    ratio = float(num.sum() / den.sum())
    if len(num) < 2:
        return ratio, float("nan"), float("nan")
    half = z * float(np.std(num - ratio * den, ddof=1)) / (math.sqrt(len(num)) * float(den.mean()))
    return ratio, ratio - half, ratio + half


def summarise(records: list[dict]) -> list[dict]:
    """One row per (system, mode, K): success rate with its Wilson interval, collisions per
    run, collisions per metre driven (pooled), the path driven and the mode's extra metric
    (explore: the area covered), each with a 95% interval; the mean dw_per_tick (and the
    expert's) over the episodes that have one (nan when none do: records written before)."""
    groups: dict[tuple, list[dict]] = {}
    for r in records:
        mode = r["mode"] + (" (oracle)" if r.get("localisation") == "oracle" else "")
        groups.setdefault((r.get("system", ""), mode, r["K"]), []).append(r)
    rows = []
    for (system, mode, K), rs in sorted(groups.items()):
        n, wins = len(rs), sum(r["success"] for r in rs)
        lo, hi = wilson_interval(wins, n)
        collisions = [r["minor_collisions"] + r["major_collisions"] for r in rs]
        coll = mean_interval(collisions)
        per_metre = ratio_interval(collisions, [r["path_length_m"] for r in rs])
        path = mean_interval([r["path_length_m"] for r in rs])
        extra_key = "area_m2" if mode == "explore" else "path_length_m"
        extra = path if extra_key == "path_length_m" else mean_interval([r[extra_key] for r in rs])
        rows.append({"system": system, "mode": mode, "K": K, "episodes": n, "success": wins / n,
                     "success_ci": (lo, hi), "collisions_per_run": coll[0], "collisions_per_run_ci": coll[1:],
                     "collisions_per_metre": per_metre[0], "collisions_per_metre_ci": per_metre[1:],
                     "path_length_m": path[0], "path_length_m_ci": path[1:],
                     extra_key: extra[0], f"{extra_key}_ci": extra[1:],
                     "latency_ms": float(np.median([r["latency_ms_median"] for r in rs])),
                     "dw_per_tick": _mean_of(rs, "dw_per_tick"),
                     "expert_dw_per_tick": _mean_of(rs, "expert_dw_per_tick"),
                     "expert_success": _mean_of(rs, "expert_success"),
                     "stop_rule_success": stop_rule_success(rs)})
    return rows


def stop_rule_success(records: list[dict]) -> float:
    """The share of navigate episodes the robot's own goal rule would have ended within
    SUCCESS_RADIUS of the goal: the first decision at the map's last node came there
    (`run_episode`'s "reached"); nan for other modes and for records made before the field. A
    run that came within the radius before any such decision drove on for `after_goal_s`
    (recorded with it) to find one, and counts as a miss when it found none there."""
    rs = [r for r in records if "reached_distance_m" in r and r["mode"] == "navigate"]
    if not rs or len(rs) < len(records):
        return float("nan")
    return sum(r["reached_distance_m"] is not None and r["reached_distance_m"] < SUCCESS_RADIUS
               for r in rs) / len(rs)


def _mean_of(records: list[dict], key: str) -> float:
    values = [r[key] for r in records if r.get(key) is not None]
    return float(np.mean(values)) if values else float("nan")


def markdown_table(rows: list[dict]) -> str:
    lines = ["| system | mode | K | episodes | success [95% CI] | collisions / run [95% CI] | "
             "path (m) or area (m^2) [95% CI] | latency (ms) | mean abs dw / tick (rad/s; expert) |",
             "|---" * 9 + "|"]
    for r in rows:
        key = "area_m2" if r["mode"] == "explore" else "path_length_m"
        lines.append(
            f"| {r['system']} | {r['mode']} | {r['K']} | {r['episodes']} | {r['success']:.2f} "
            f"[{r['success_ci'][0]:.2f}, {r['success_ci'][1]:.2f}]"
            + (f" (expert {r['expert_success']:.2f})" if math.isfinite(r.get("expert_success", math.nan)) else "")
            + (f" (stop rule {r['stop_rule_success']:.2f})"
               if math.isfinite(r.get("stop_rule_success", math.nan)) else "")
            + f" | {r['collisions_per_run']:.2f} "
            f"[{_f(r['collisions_per_run_ci'][0])}, {_f(r['collisions_per_run_ci'][1])}] | {r[key]:.1f} "
            f"[{_f(r[key + '_ci'][0], 1)}, {_f(r[key + '_ci'][1], 1)}] | {r['latency_ms']:.1f} | "
            f"{_f(r.get('dw_per_tick', math.nan), 3)}"
            + (f" ({_f(r['expert_dw_per_tick'], 3)})" if math.isfinite(r.get("expert_dw_per_tick", math.nan)) else "")
            + " |")
    return "\n".join(lines)


def _f(v: float, digits: int = 2) -> str:
    return "n/a" if not math.isfinite(v) else f"{v:.{digits}f}"


def plot_episode(episode: Episode, world, path: Path) -> Path:
    """Top-down plot: the map, the route's nodes (navigate), the driven path, and the 8
    sampled trajectories (blue, the chosen one yellow) at a few ticks."""
    from matplotlib.figure import Figure  # no pyplot: a notebook's own figures keep its backend

    fig = Figure(figsize=(6, 6))
    ax = fig.subplots()
    ax.imshow(world.top_down_map(), extent=world.map_extent)
    trace = episode.trace
    if "route" in trace:
        route = np.array(trace["route"])
        ax.plot(route[:, 0], route[:, 1], "o--", color="white", ms=3, lw=1, label="topological map")
    xy = np.array(trace["poses"])
    ax.plot(xy[:, 0], xy[:, 1], "-", color="tab:red", lw=2, label="robot")
    for tick in trace["ticks"]:
        for i, s in enumerate(np.array(tick["samples"])):
            ax.plot(s[:, 0], s[:, 1], "-", color="gold" if i == tick["chosen"] else "tab:blue",
                    lw=1.5 if i == tick["chosen"] else 0.8, alpha=0.9)
    ax.plot(*xy[0], "k^", ms=8)
    ax.set_title(f"{episode.mode} scene {episode.scene_seed} ep {episode.episode} K={episode.K}: "
                 f"{'success' if episode.success else 'failure'}, "
                 f"{episode.minor_collisions + episode.major_collisions} collision(s)")
    ax.legend(loc="lower right", fontsize=7)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80, bbox_inches="tight")
    return path


def plot_ticks(episode: Episode, world, path: Path, panels: int = 4, radius: float = 2.0) -> Path:
    """Up to `panels` of an episode's plotted ticks, evenly spread (a larger
    `EpisodeConfig.plot_ticks` records more), each up close and centred on the robot then: the
    sampled trajectories (blue, the chosen one yellow), the path before the tick (red) and
    after it (faint), and the map's nodes. `plot_episode` shows the whole scene, where samples
    spanning a metre or two are a few pixels; here they can be read."""
    from matplotlib.figure import Figure  # no pyplot: a notebook's own figures keep its backend

    ticks = episode.trace["ticks"]
    ticks = [ticks[i] for i in sorted({round(v) for v in np.linspace(0, len(ticks) - 1, min(panels, len(ticks)))})]
    if not ticks:
        raise ValueError(f"plot_ticks: episode {episode.mode} scene {episode.scene_seed} has no plotted ticks "
                         "(EpisodeConfig.plot_ticks = 0?)")
    plan, xy = world.top_down_map(pixels_per_metre=80.0), np.array(episode.trace["poses"])
    fig = Figure(figsize=(4.5 * len(ticks), 4.8))
    axes = fig.subplots(1, len(ticks), squeeze=False)
    for ax, tick in zip(axes[0], ticks):
        x, y = tick["pose"][:2]
        now = min(tick["step"], len(xy) - 1)  # poses[step] is the pose at the tick
        ax.imshow(plan, extent=world.map_extent)
        if "route" in episode.trace:
            route = np.array(episode.trace["route"])
            ax.plot(route[:, 0], route[:, 1], "o--", color="white", ms=5, lw=1)
        ax.plot(xy[now:, 0], xy[now:, 1], "-", color="tab:red", lw=1.5, alpha=0.35)
        ax.plot(xy[:now + 1, 0], xy[:now + 1, 1], "-", color="tab:red", lw=2)
        for i, s in enumerate(np.array(tick["samples"])):
            chosen = i == tick["chosen"]
            ax.plot(s[:, 0], s[:, 1], ".-", color="gold" if chosen else "tab:blue", lw=2.5 if chosen else 1.2,
                    ms=4, zorder=3 if chosen else 2)
        ax.plot(x, y, "k^", ms=9, zorder=4)
        ax.set_xlim(x - radius, x + radius)
        ax.set_ylim(y - radius, y + radius)
        ax.set_title(f"t = {now * world.dt:.1f} s, {len(tick['samples'])} samples", fontsize=9)
    fig.suptitle(f"{episode.mode} scene {episode.scene_seed} ep {episode.episode} K={episode.K}: the samples at "
                 f"{len(ticks)} ticks, {2 * radius:g} m across", fontsize=10)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80, bbox_inches="tight")
    return path


# ---------------------------------------------------------------------------------------------
# sim-eval
# ---------------------------------------------------------------------------------------------


def sim_eval(model: FlowNav, mode: str, ks: list[int], episodes: int, scene_seeds: list[int],
             config: EpisodeConfig, system: str = "", plot_dir: Path | None = None,
             fast: bool = True, workers: int = 1) -> list[dict]:
    """Every (scene, episode, K) of one mode; the same starts and routes for every K.

    workers > 1 runs the scenes in that many processes side by side (spawned, one torch thread
    each), as the cores allow; the records come back in the order one process gives them. One
    worker runs them here, at one torch thread too. Each episode draws from its
    own (scene, episode) seeds, so a scene's records do not depend on which process ran it or
    after what."""
    from .sim import World  # chooses MUJOCO_GL here, which spawned workers inherit

    scene_seeds = list(scene_seeds)
    if workers > 1 and len(scene_seeds) > 1:
        with worker_pool(model, min(workers, len(scene_seeds)), fast) as pool:
            jobs = [pool.submit(_worker_scene, mode, ks, episodes, seed, config, system, plot_dir)
                    for seed in scene_seeds]
            return [record for job in jobs for record in job.result()]
    records = []
    # one thread here too, as in every worker_pool process: the records are the same for any
    # number of workers (float32 sums depend on the threads' split), and a run beside other
    # work keeps its pace (beside a training run on 2 cores, the small FlowNav's navigate tick
    # took 195-725 ms at 2 threads, 17-23 at one)
    with torch_threads(1):
        policy_model = accelerate(model) if fast else model
        for scene_seed in scene_seeds:
            world = World(scene_seed)
            try:
                records += scene_records(policy_model, mode, ks, episodes, world, scene_seed, config, system, plot_dir)
            finally:
                world.close()
    return records


def scene_records(model: FlowNav, mode: str, ks: list[int], episodes: int, world, scene_seed: int,
                  config: EpisodeConfig, system: str = "", plot_dir: Path | None = None) -> list[dict]:
    """The records of every (episode, K) of one mode in one scene's world, printed as they end."""
    run = {"navigate": navigate_episode, "explore": explore_episode, "recover": recover_episode}[mode]
    records = []
    for e in range(episodes):
        for K in ks:
            ep = run(model, scene_seed, e, K, config, world)
            # smoothing_s: RobotConfig's low-pass on (v, w), which dw_per_tick depends on;
            # after_goal_s: how long a run near the goal looked for the stop rule
            records.append({"system": system, **ep.record(), "smoothing_s": config.robot.smoothing_s,
                            "after_goal_s": config.after_goal_s})
            print(f"{system or 'policy'} {mode} scene {scene_seed} ep {e} K={K}: "
                  f"success={ep.success} collisions={ep.minor_collisions}+{ep.major_collisions} "
                  f"time={ep.time_s:.1f}s latency={ep.latency_ms_median:.1f}ms "
                  f"dw/tick={_f(ep.dw_per_tick if ep.dw_per_tick is not None else math.nan, 3)}"
                  + (f" (expert {ep.expert_dw_per_tick:.3f})" if ep.expert_dw_per_tick is not None else "")
                  + (f" expert_success={ep.expert_success}" if ep.expert_success is not None else ""),
                  flush=True)
            if plot_dir is not None and e == 0:
                plot_episode(ep, world, plot_dir / f"{mode}_scene{scene_seed}_K{K}.png")
    return records


_WORKER_MODEL: FlowNav | None = None  # a sim_eval worker's policy, loaded once per process


@contextmanager
def worker_pool(model: FlowNav, workers: int, fast: bool = True):
    """`workers` spawned processes, one torch thread each, every one holding the model, its
    `worker_model()` (accelerated where `fast`): sim_eval's and collect's scenes side by side."""
    blob = io.BytesIO()  # config and weights, not the module: its forward hooks need not pickle
    torch.save({"config": model.config, "state": model.state_dict()}, blob)
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                             initializer=_start_worker, initargs=(blob.getvalue(), fast)) as pool:
        yield pool


def _start_worker(blob: bytes, fast: bool) -> None:
    global _WORKER_MODEL
    torch.set_num_threads(1)
    saved = torch.load(io.BytesIO(blob), map_location="cpu", weights_only=False)
    model = FlowNav(saved["config"])
    model.load_state_dict(saved["state"])
    model.eval()
    _WORKER_MODEL = accelerate(model) if fast else model


def worker_model() -> FlowNav:
    """The model of this `worker_pool` process (a job's function reads it here)."""
    if _WORKER_MODEL is None:
        raise RuntimeError("worker_model: not inside a worker_pool process")
    return _WORKER_MODEL


def _worker_scene(mode: str, ks: list[int], episodes: int, scene_seed: int, config: EpisodeConfig,
                  system: str, plot_dir: Path | None) -> list[dict]:
    from .sim import World

    world = World(scene_seed)
    try:
        return scene_records(worker_model(), mode, ks, episodes, world, scene_seed, config, system, plot_dir)
    finally:
        world.close()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True,
                        help="a run folder, its checkpoints/latest or a checkpoint file")
    parser.add_argument("--mode", choices=MODES, required=True,
                        help="recover: 5 s from 5-15 cm short of an obstacle, facing it (recover_episode)")
    parser.add_argument("--K", type=cli.positive_ints, default=[2, 5, 10], help="comma-separated step counts")
    parser.add_argument("--episodes", type=cli.positive_int, default=3)
    parser.add_argument("--scene-seeds", type=cli.int_list(0, ranges=True), default=None,
                        help="scene seeds, comma-separated, A-B for a span: 4500-4515 (default: the held-out "
                             "scenes of data/sample)")
    parser.add_argument("--json", type=Path, required=True)
    parser.add_argument("--policy-hz", type=cli.positive_float, default=4.0)
    parser.add_argument("--localisation", choices=LOCALISATIONS, default="model",
                        help="navigate: localise with the distance head (model) or from the true "
                        "position (oracle), to measure goal-following alone")
    parser.add_argument("--subgoal", choices=SUBGOAL_RULES, default="next",
                        help="the node after the closest (next), or upstream's threshold rule")
    parser.add_argument("--choose", choices=SAMPLE_CHOICES, default="consistent",
                        help="which sample drives: consistent (the one nearest the previous tick's "
                        "plan), mean (the mean of the samples), consistent_mean (the mean of the "
                        "samples going its way), medoid "
                        "(the middle of the samples), random, or first (upstream)")
    parser.add_argument("--guidance", type=cli.nonnegative_float, default=EpisodeConfig().guidance,
                        help="navigate: classifier-free guidance weight w, v_masked + w (v_goal - "
                        "v_masked) at every step (model.guided; default %(default)g); 1: none, as upstream")
    parser.add_argument("--explore-time", type=cli.positive_float, default=60.0)
    parser.add_argument("--plots", type=Path, default=None, help="folder for top-down rollout plots")
    parser.add_argument("--smoothing", type=cli.nonnegative_float, default=EpisodeConfig().robot.smoothing_s,
                        help="s, time constant of the low-pass on (v, w) (RobotConfig.smoothing_s); 0: none")
    parser.add_argument("--eager", action="store_true", help="run the policy without policy.accelerate")
    parser.add_argument("--workers", type=cli.positive_int, default=1,
                        help="processes running the scenes side by side, one torch thread each (at most "
                        "one per core); 1: this process at one thread; the records are the same either way")


def default_scene_seeds() -> list[int]:
    scenes = Path(__file__).resolve().parents[1] / "data" / "sample" / "scenes.json"
    if not scenes.is_file():
        raise CommandError(f"{scenes}: no sample data; pass --scene-seeds")
    try:
        return [int(scene["seed"]) for scene in json.loads(scenes.read_text())["test"]]
    except (ValueError, KeyError, TypeError) as e:
        raise CommandError(f"{scenes}: not a make-sample scenes.json ({cli.one_line(e)}); "
                           "pass --scene-seeds") from None


def main(args: argparse.Namespace) -> int:
    """Run the episodes; raises CommandError (one line, exit code 2) before any episode when
    an argument, the checkpoint or an output path is wrong."""
    for path in (args.json, args.json.with_suffix(".md")):
        cli.check_output_file(path, "--json")
    cli.check_output_folder(args.plots, "--plots")
    checkpoint = resolve_checkpoint(args.checkpoint)
    model = load_model(checkpoint)
    check_steps(model, args.K, checkpoint)
    seeds = args.scene_seeds or default_scene_seeds()
    config = EpisodeConfig(policy_hz=args.policy_hz, explore_time=args.explore_time,
                           localisation=args.localisation, subgoal=args.subgoal, choose=args.choose,
                           guidance=args.guidance)
    config.robot = replace(config.robot, smoothing_s=args.smoothing)
    records = sim_eval(model, args.mode, args.K, args.episodes, seeds, config,
                       system=f"{model.config.objective}{'+depth' if model.config.use_depth else ''}",
                       plot_dir=args.plots, fast=not args.eager, workers=args.workers)
    args.json.write_text(json.dumps(records, indent=1))
    table = markdown_table(summarise(records))
    args.json.with_suffix(".md").write_text(table + "\n")
    print(table)
    print(f"wrote {args.json} and {args.json.with_suffix('.md')}")
    return 0
