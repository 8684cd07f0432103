"""The expert driver: a global planner on the occupancy grid and a path follower, with noise.

Planner. A* on the 8-connected occupancy grid (0.1 m cells) over the cells whose clearance is
at least ``clearance`` (the robot radius 0.17 m plus a 0.08 m margin: the grid inflated by the
robot's radius). A step from cell a to a neighbour b costs its length times

    c(b) = (1 + w_clear * max(0, 1 - clearance(b) / d_pref)) * exp(sigma * n(b)),

so the path keeps to the middle of corridors and gives obstacles a wide berth; n is a smooth
Gaussian random field (unit variance, correlation length ``cost_noise_scale``) drawn anew for
every route, so that repeated routes go around an obstacle on different sides. The heuristic is
the octile distance, admissible since c >= exp(-3 sigma) is used as its lower bound.

Follower. Pure pursuit: the target is the farthest path point at most ``lookahead`` metres
along the path from the closest one that the robot can reach in a straight line keeping 4 cm
more than its radius from everything (a fixed look-ahead would cut corners into the walls);
w = k_w * heading error (clipped to max_w); v = max_v cos^2(error), zero when the error exceeds
60 degrees (the robot turns in place), slowed near the goal and where clearance is low.
A short look-ahead check on the grid stops forward motion that would bring the robot within
2 cm of an obstacle. The robot replans when it strays more than ``replan_distance`` from the
path.

Noise, so the data shows recoveries and more than one way around an obstacle: the random cost
field above; Ornstein-Uhlenbeck noise on v and w; and perturbations, short bursts (0.8-2 s) of
a random turn that pull the robot off its path (cancelled when they would lead into an
obstacle), after which the follower steers back or replans.

Close calls (``close_call_share``, off by default): a share of the perturbations instead steer
at the nearest obstacle and end only a few centimetres short of it, never touching it. The
approach is flagged ``perturbed`` like any swerve, so it is not learnt; what follows is: the
follower turning away from a wall the robot nearly hit, a state the clean expert never visits
and a policy that drifted towards a wall must recover from.

Routes are goal-directed (a start and a goal in another place, :meth:`Expert.drive_to`) or
exploratory (:meth:`Expert.wander`: a chain of random goals with no particular destination).
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from .scene import PLAN_CLEARANCE, ROBOT_RADIUS, OccupancyGrid
from .world import Pose, World, unicycle, wrap_angle

_SQRT2 = math.sqrt(2.0)
_SEGMENT_T = np.linspace(0.0, 1.0, 12)[1:, None, None]  # (n, 1, 1)
_NEIGHBOURS = [(-1, -1, _SQRT2), (-1, 0, 1.0), (-1, 1, _SQRT2), (0, -1, 1.0), (0, 1, 1.0),
               (1, -1, _SQRT2), (1, 0, 1.0), (1, 1, _SQRT2)]


# ================================================================================================
# Planner
# ================================================================================================


def cost_map(grid: OccupancyGrid, clearance_weight: float = 3.0, preferred_clearance: float = 0.6,
             noise: float = 0.0, noise_scale: float = 1.0,
             rng: np.random.Generator | None = None) -> np.ndarray:
    """(H, W) float64 per-cell cost factor c >= 0 of the module docstring."""
    clear = grid.clearance().astype(np.float64)
    cost = 1.0 + clearance_weight * np.clip(1.0 - clear / preferred_clearance, 0.0, 1.0)
    if noise > 0.0:
        rng = rng or np.random.default_rng()
        field_ = rng.standard_normal(grid.shape)
        sigma = max(noise_scale / grid.resolution, 0.5)
        field_ = cv2.GaussianBlur(field_, (0, 0), sigma)
        field_ /= field_.std() + 1e-12
        cost *= np.exp(noise * np.clip(field_, -3.0, 3.0))
    return cost


def _nearest(mask: np.ndarray, cell: tuple[int, int]) -> tuple[int, int] | None:
    """The True cell of ``mask`` nearest to ``cell`` (itself if True)."""
    if mask[cell]:
        return cell
    cells = np.argwhere(mask)
    if len(cells) == 0:
        return None
    k = int(np.argmin(((cells - np.array(cell)) ** 2).sum(axis=1)))
    return int(cells[k, 0]), int(cells[k, 1])


def plan_path(grid: OccupancyGrid, start: tuple[float, float], goal: tuple[float, float],
              clearance: float = PLAN_CLEARANCE, cost: np.ndarray | None = None,
              min_cost: float | None = None) -> np.ndarray | None:
    """A* from ``start`` to ``goal`` (metres) over the cells with clearance >= ``clearance``.

    A start or goal off those cells (the robot brushed past something) is moved to the nearest
    free cell first.

    Args:
        cost: (H, W) per-cell cost factor (default 1 everywhere; see :func:`cost_map`).
        min_cost: a lower bound of ``cost`` for the heuristic (default its minimum).

    Returns:
        (N, 2) waypoints in metres from start to goal (the exact start and goal points at the
        ends), or None where the goal cannot be reached.
    """
    free = grid.free(clearance)
    s = _nearest(free, grid.to_cell(*start))
    g = _nearest(free, grid.to_cell(*goal))
    if s is None or g is None:
        return None
    h, w = free.shape
    cost = np.ones(free.shape) if cost is None else cost
    floor = float(cost.min()) if min_cost is None else float(min_cost)
    free_flat, cost_flat = free.ravel(), cost.ravel()
    gi, gj = g
    start_id, goal_id = s[0] * w + s[1], gi * w + gj

    def heuristic(i: int, j: int) -> float:
        di, dj = abs(i - gi), abs(j - gj)
        return floor * (max(di, dj) + (_SQRT2 - 1.0) * min(di, dj))

    best = {start_id: 0.0}
    parent = {start_id: -1}
    frontier = [(heuristic(*s), 0.0, start_id)]
    closed = set()
    while frontier:
        _, g_cost, node = heapq.heappop(frontier)
        if node == goal_id:
            break
        if node in closed:
            continue
        closed.add(node)
        i, j = divmod(node, w)
        for di, dj, length in _NEIGHBOURS:
            ni, nj = i + di, j + dj
            if not (0 <= ni < h and 0 <= nj < w):
                continue
            nid = ni * w + nj
            if not free_flat[nid] or nid in closed:
                continue
            new = g_cost + length * cost_flat[nid]
            if new < best.get(nid, math.inf):
                best[nid] = new
                parent[nid] = node
                heapq.heappush(frontier, (new + heuristic(ni, nj), new, nid))
    if goal_id not in parent:
        return None
    cells = []
    node = goal_id
    while node != -1:
        cells.append(divmod(node, w))
        node = parent[node]
    cells.reverse()
    points = np.array([grid.to_world(i, j) for i, j in cells])
    points = _smooth(points, grid, clearance)
    points[0], points[-1] = start, goal
    return points


def _smooth(points: np.ndarray, grid: OccupancyGrid, clearance: float,
            window: int = 5) -> np.ndarray:
    """Moving average of a grid path (its ends kept), to take out the 45-degree zigzags; a
    point that the average would pull closer to an obstacle than ``clearance`` stays put (an
    average cuts corners)."""
    if len(points) <= window:
        return points.copy()
    kernel = np.ones(window) / window
    padded = np.pad(points, ((window // 2, window // 2), (0, 0)), mode="edge")
    out = np.stack([np.convolve(padded[:, d], kernel, mode="valid") for d in range(2)], axis=1)
    for k, (x, y) in enumerate(out):
        if grid.clearance_at(x, y) < clearance:
            out[k] = points[k]
    out[0], out[-1] = points[0], points[-1]
    return out


def path_length(points: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum()) if len(points) > 1 else 0.0


# ================================================================================================
# Expert
# ================================================================================================


@dataclass(frozen=True)
class ExpertConfig:
    """Planner, follower and noise settings (speeds TurtleBot-like)."""

    max_v: float = 0.3  # m/s cruise speed
    max_w: float = 1.0  # rad/s
    lookahead: float = 0.45  # m, pure-pursuit look-ahead distance
    k_w: float = 1.8  # 1/s, turn rate per radian of heading error
    turn_in_place: float = math.radians(60.0)  # heading error above which v = 0
    goal_tolerance: float = 0.2  # m
    clearance: float = PLAN_CLEARANCE  # m, the grid inflation (robot radius + margin)
    clearance_weight: float = 3.0  # w_clear: extra cost near obstacles
    preferred_clearance: float = 0.6  # d_pref, m
    cost_noise: float = 1.0  # sigma of the random cost field (0: no noise)
    cost_noise_scale: float = 1.5  # m, its correlation length
    replan_distance: float = 0.35  # m off the path that triggers a replan
    v_noise: float = 0.03  # m/s, OU noise std on v
    w_noise: float = 0.2  # rad/s, OU noise std on w
    noise_tau: float = 1.0  # s, OU correlation time
    perturb_rate: float = 1.0 / 12.0  # perturbations per second of driving
    perturb_duration: tuple[float, float] = (0.8, 2.0)  # s
    perturb_turn: tuple[float, float] = (0.5, 1.0)  # rad/s, turn rate of a perturbation
    time_limit_factor: float = 3.0  # a route may take factor * planned length / max_v + 20 s
    # close calls (see the module docstring): the share of perturbations that steer at the
    # nearest obstacle within close_call_range and stop at a clearance of ROBOT_RADIUS plus a
    # margin drawn from close_call_margin; 0 = none
    close_call_share: float = 0.0
    close_call_margin: tuple[float, float] = (0.04, 0.10)  # m
    close_call_range: float = 1.2  # m, the largest clearance a close call starts from
    close_call_time: float = 6.0  # s, the longest approach

    @classmethod
    def noiseless(cls, **overrides) -> ExpertConfig:
        """No cost field, action noise or perturbations (a clean expert)."""
        values = dict(cost_noise=0.0, v_noise=0.0, w_noise=0.0, perturb_rate=0.0, close_call_share=0.0)
        values.update(overrides)
        return cls(**values)


@dataclass
class RouteResult:
    """A driven route and what was recorded along it.

    Frames are recorded every ``record_every`` control steps (4 Hz at the defaults), the first
    at the start pose.
    """

    reached: bool
    reason: str  # "reached", "timeout", "no_path" or "stuck"
    images: list[np.ndarray] = field(default_factory=list)  # (H, W, 3) uint8 each
    poses: list[Pose] = field(default_factory=list)  # one per recorded frame
    # per recorded frame: a perturbation burst drove the robot since the previous frame
    perturbed: list[bool] = field(default_factory=list)
    time: float = 0.0  # s of sim time driven
    planned_length: float = 0.0  # m, the first plan (summed over the goals of a wander)
    driven_length: float = 0.0  # m
    replans: int = 0
    perturbations: int = 0
    close_calls: int = 0  # of the perturbations, those that steered at an obstacle
    collisions: dict[str, int] = field(default_factory=lambda: {"minor": 0, "major": 0})

    @property
    def position(self) -> np.ndarray:
        """(T, 2) recorded positions."""
        return np.array([[p.x, p.y] for p in self.poses]).reshape(-1, 2)

    @property
    def yaw(self) -> np.ndarray:
        """(T,) recorded headings."""
        return np.array([p.yaw for p in self.poses])


class Expert:
    """Drives a :class:`World` along planned routes, with the noise of :class:`ExpertConfig`.

    Args:
        world: the world to drive (its current pose is the start).
        config: planner, follower and noise settings.
        seed: seeds the cost fields, action noise and perturbations.
    """

    def __init__(self, world: World, config: ExpertConfig | None = None, seed: int | None = None):
        self.world = world
        self.config = config or ExpertConfig()
        self.rng = np.random.default_rng(seed)
        self.grid = world.occupancy()

    # ---- goals --------------------------------------------------------------------------------

    def sample_goal(self, min_distance: float = 3.0, max_distance: float = math.inf,
                    tries: int = 200) -> tuple[float, float]:
        """A reachable point 0.4 m clear of obstacles whose straight-line distance from the
        robot is in [min_distance, max_distance] (the nearest to that range if none is found in
        ``tries`` draws)."""
        here = np.array(self.world.pose[:2])
        best, best_miss = None, math.inf
        for _ in range(tries):
            p = self.grid.sample_point(self.rng, 0.4)
            d = float(np.linalg.norm(np.array(p) - here))
            miss = max(min_distance - d, d - max_distance, 0.0)
            if miss == 0.0:
                return p
            if miss < best_miss:
                best, best_miss = p, miss
        return best

    def path_heading(self, goal: tuple[float, float], ahead: float = 0.5) -> float | None:
        """Heading (radians) from the robot to the point ``ahead`` metres along the
        noise-free plan to ``goal``; None when there is no path. A route that starts facing its
        path begins by driving, not by turning in place."""
        path = plan_path(self.grid, self.world.pose[:2], goal, self.config.clearance)
        if path is None or len(path) < 2:
            return None
        along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
        x, y = path[min(int(np.searchsorted(along, ahead)), len(path) - 1)]
        return math.atan2(y - self.world.pose.y, x - self.world.pose.x)

    # ---- driving ------------------------------------------------------------------------------

    def drive_to(self, goal: tuple[float, float], record_every: int | None = 5,
                 render: bool = True) -> RouteResult:
        """Drive from the current pose to ``goal``; record a frame every ``record_every`` steps
        (None: record nothing), rendering it if ``render``."""
        result = RouteResult(False, "timeout")
        self._drive(goal, result, record_every, render, step0=0)
        self._finish(result)
        return result

    def wander(self, goals: int = 3, min_distance: float = 2.0, max_distance: float = 4.0,
               record_every: int | None = 5, render: bool = True,
               first_goal: tuple[float, float] | None = None) -> RouteResult:
        """Exploratory wandering: drive to ``goals`` random goals (each ``min_distance`` to
        ``max_distance`` from the last; the first may be given) one after the other, with no
        stop in between. ``reached`` is True if every goal was reached."""
        result = RouteResult(False, "timeout")
        steps = 0
        for k in range(goals):
            goal = first_goal if k == 0 and first_goal is not None else \
                self.sample_goal(min_distance, max_distance)
            steps = self._drive(goal, result, record_every, render, step0=steps)
            if not result.reached:
                break
        self._finish(result)
        return result

    def _finish(self, result: RouteResult) -> None:
        result.collisions = self.world.collision_counts()
        if len(result.poses) > 1:
            result.driven_length = path_length(result.position)

    def _drive(self, goal: tuple[float, float], result: RouteResult, record_every: int | None,
               render: bool, step0: int) -> int:
        """One leg to ``goal``, appended to ``result``; returns the running step count."""
        cfg, world = self.config, self.world
        goal = (float(goal[0]), float(goal[1]))
        cost = self._new_cost()
        floor = float(np.exp(-3.0 * cfg.cost_noise))
        path = plan_path(self.grid, world.pose[:2], goal, cfg.clearance, cost, floor)
        result.reached = False
        if path is None:
            result.reason = "no_path"
            return step0
        result.planned_length += path_length(path)
        limit = cfg.time_limit_factor * path_length(path) / cfg.max_v + 20.0
        t_start = world.time
        index = 0
        v_noise = w_noise = 0.0
        perturb_left, perturb_w, perturb_v = 0.0, 0.0, 0.0
        close_call: float | None = None  # the clearance at which the ongoing close call ends
        step = step0
        dt = world.dt
        swerved = False  # a perturbation drove since the last recorded frame
        if step0 == 0 and record_every:
            self._record(result, render, swerved)
        while True:
            pose = world.pose
            if math.hypot(goal[0] - pose.x, goal[1] - pose.y) < cfg.goal_tolerance:
                result.reached, result.reason = True, "reached"
                break
            if world.time - t_start > limit:
                result.reason = "timeout"
                break
            if world.events and world.events[-1].major and world.events[-1].reason == "stuck":
                result.reason = "stuck"
                break
            # follow the path; replan when far from it
            index, off = _closest(path, pose, index)
            if off > cfg.replan_distance and perturb_left <= 0.0:
                new = plan_path(self.grid, pose[:2], goal, cfg.clearance, cost, floor)
                if new is not None:
                    path, index = new, 0
                    result.replans += 1
            v, w = self._pursuit(path, index, pose, goal)
            # noise: OU on v and w, and perturbation bursts
            a = dt / cfg.noise_tau
            v_noise += -a * v_noise + cfg.v_noise * math.sqrt(2 * a) * self.rng.standard_normal()
            w_noise += -a * w_noise + cfg.w_noise * math.sqrt(2 * a) * self.rng.standard_normal()
            if perturb_left <= 0.0 and self.rng.random() < cfg.perturb_rate * dt:
                perturb_left = float(self.rng.uniform(*cfg.perturb_duration))
                perturb_w = float(self.rng.choice([-1, 1]) * self.rng.uniform(*cfg.perturb_turn))
                perturb_v = float(self.rng.uniform(0.4, 0.9) * cfg.max_v)
                result.perturbations += 1
                close_call = None
                if cfg.close_call_share > 0.0 and self.rng.random() < cfg.close_call_share:
                    margin = float(self.rng.uniform(*cfg.close_call_margin))
                    if self.grid.clearance_at(pose.x, pose.y) < cfg.close_call_range:
                        close_call, perturb_left = ROBOT_RADIUS + margin, cfg.close_call_time
                        result.close_calls += 1
            if perturb_left > 0.0 and close_call is not None:
                v, w = self._approach(pose, perturb_v)
                perturb_left -= dt
                swerved = True
                ahead = unicycle(pose, v, w, 0.2)
                if self.grid.clearance_at(ahead.x, ahead.y) <= close_call:  # the near miss: stop short
                    perturb_left, close_call = 0.0, None
                    v, w = self._pursuit(path, index, pose, goal)
            elif perturb_left > 0.0:
                v, w = perturb_v, perturb_w
                perturb_left -= dt
                swerved = True
                if not self._safe(pose, v, w, horizon=0.8):
                    perturb_left = 0.0
                    v, w = self._pursuit(path, index, pose, goal)
            approaching = perturb_left > 0.0 and close_call is not None
            v = float(np.clip(v + (0.0 if approaching else v_noise), 0.0, cfg.max_v))
            w = float(np.clip(w + w_noise, -cfg.max_w, cfg.max_w))
            if not self._safe(pose, v, w, horizon=0.1 if approaching else 0.5):
                v = 0.0  # turning in place is always safe for a round robot
            world.step(v, w, render=False)
            step += 1
            if record_every and step % record_every == 0:
                self._record(result, render, swerved)
                swerved = False
        result.time += world.time - t_start
        return step

    def _new_cost(self) -> np.ndarray:
        cfg = self.config
        return cost_map(self.grid, cfg.clearance_weight, cfg.preferred_clearance, cfg.cost_noise,
                        cfg.cost_noise_scale, self.rng)

    def _record(self, result: RouteResult, render: bool, perturbed: bool = False) -> None:
        result.poses.append(self.world.pose)
        result.perturbed.append(perturbed)
        if render:
            result.images.append(self.world.render())

    def _pursuit(self, path: np.ndarray, index: int, pose: Pose,
                 goal: tuple[float, float]) -> tuple[float, float]:
        """Pure-pursuit (v, w) towards the point ``lookahead`` ahead of path[index]."""
        cfg = self.config
        target = self._target(path, index, pose)
        error = wrap_angle(math.atan2(target[1] - pose.y, target[0] - pose.x) - pose.yaw)
        w = float(np.clip(cfg.k_w * error, -cfg.max_w, cfg.max_w))
        if abs(error) > cfg.turn_in_place:
            return 0.0, w
        v = cfg.max_v * math.cos(error) ** 2
        to_goal = math.hypot(goal[0] - pose.x, goal[1] - pose.y)
        v = min(v, max(0.6 * to_goal, 0.05))  # slow down on the last metre
        clear = self.grid.clearance_at(pose.x, pose.y)
        v *= float(np.clip((clear - ROBOT_RADIUS) / 0.3, 0.35, 1.0))  # and close to obstacles
        return v, w

    def _approach(self, pose: Pose, v: float) -> tuple[float, float]:
        """A close call's (v, w): towards the nearest obstacle, down the clearance field's
        gradient, turning in place first when it lies more than turn_in_place off the heading."""
        cfg = self.config
        error = wrap_angle(self.grid.obstacle_direction(pose.x, pose.y) - pose.yaw)
        w = float(np.clip(cfg.k_w * error, -cfg.max_w, cfg.max_w))
        return (0.0 if abs(error) > cfg.turn_in_place else v * math.cos(error) ** 2), w

    def _target(self, path: np.ndarray, index: int, pose: Pose) -> np.ndarray:
        """The farthest path point within ``lookahead`` along the path that the robot can reach
        in a straight line keeping ``ROBOT_RADIUS + 4 cm`` clear (or as clear as it is now): a
        fixed look-ahead would cut corners into the walls."""
        steps = np.linalg.norm(np.diff(path[index:], axis=0), axis=1)
        k_end = index + 1 + int(np.searchsorted(np.cumsum(steps), self.config.lookahead))
        candidates = path[index + 1:min(k_end + 1, len(path))]  # (K, 2)
        if len(candidates) == 0:
            return path[-1]
        here = np.array(pose[:2])
        need = min(ROBOT_RADIUS + 0.04, self.grid.clearance_at(*here))
        samples = here + _SEGMENT_T * (candidates - here)  # (n, K, 2) points along each segment
        clear = self.grid.clearance_at_points(samples.reshape(-1, 2)).reshape(samples.shape[:2])
        ok = np.flatnonzero(clear.min(axis=0) >= need)
        return candidates[ok[-1]] if len(ok) else candidates[0]

    def _safe(self, pose: Pose, v: float, w: float, horizon: float) -> bool:
        """False if driving (v, w) for ``horizon`` seconds comes within 2 cm of an obstacle,
        closer than the robot is now (moving away from something it brushed is allowed)."""
        now = self.grid.clearance_at(pose.x, pose.y)
        p = pose
        for _ in range(max(1, int(round(horizon / 0.1)))):
            p = unicycle(p, v, w, 0.1)
            clear = self.grid.clearance_at(p.x, p.y)
            if clear < ROBOT_RADIUS + 0.02 and clear < now:
                return False
        return True


def _closest(path: np.ndarray, pose: Pose, index: int, window: int = 40) -> tuple[int, float]:
    """Index of the path point closest to the robot, searched forward from ``index``, and the
    robot's distance from it."""
    seg = path[index:index + window]
    d = np.hypot(seg[:, 0] - pose.x, seg[:, 1] - pose.y)
    k = int(np.argmin(d))
    return index + k, float(d[k])


__all__ = ["Expert", "ExpertConfig", "RouteResult", "cost_map", "path_length",
           "plan_path"]
