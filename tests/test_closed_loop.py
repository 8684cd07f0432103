"""Closed-loop evaluation: statistics with known answers, and short episodes in the simulator."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from flownav_minimal.closed_loop import (
    EpisodeConfig,
    covered_area,
    explore_episode,
    markdown_table,
    mean_abs_change,
    mean_interval,
    navigate_episode,
    plot_ticks,
    ratio_interval,
    route_outcome,
    summarise,
    wilson_interval,
)
from flownav_minimal.navigator import RobotConfig

from .conftest import build_model


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(8, 10)
    assert lo == pytest.approx(0.4902, abs=1e-3) and hi == pytest.approx(0.9433, abs=1e-3)
    assert wilson_interval(0, 5)[0] == 0.0 and wilson_interval(5, 5)[1] == 1.0
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_mean_interval_known_values():
    m, lo, hi = mean_interval([1.0, 2.0, 3.0])
    assert m == 2.0 and hi - m == pytest.approx(1.96 / math.sqrt(3), abs=1e-9)
    assert math.isnan(mean_interval([4.0])[1])


def test_ratio_interval_pools_the_runs():
    ratio, lo, hi = ratio_interval([2.0, 0.0], [1.0, 1.0])  # residuals 1, -1: std sqrt(2)
    assert ratio == 1.0 and hi - ratio == pytest.approx(1.96) and ratio - lo == pytest.approx(1.96)
    assert ratio_interval([1.0, 2.0, 3.0], [1.0, 2.0, 3.0]) == (1.0, 1.0, 1.0)  # every run at the same rate
    assert math.isnan(ratio_interval([], [])[0]) and math.isnan(ratio_interval([1.0], [0.0])[0])
    assert math.isnan(ratio_interval([1.0], [2.0])[1])


def test_covered_area_of_a_straight_drive():
    xy = np.c_[np.linspace(1.0, 3.0, 200), np.full(200, 1.0)]  # 2 m straight
    area = covered_area(xy, radius=0.17, cell=0.25)
    assert 2.0 * 0.25 <= area <= 2.5 * 1.0  # at least one row of cells, at most a few


def test_summary_table_counts_and_rates():
    recs = [{"system": "s", "mode": "navigate", "K": 2, "success": s, "minor_collisions": c,
             "major_collisions": 0, "path_length_m": 3.0, "latency_ms_median": 5.0}
            for s, c in [(True, 0), (True, 1), (False, 2), (True, 0)]]
    (row,) = summarise(recs)
    assert row["episodes"] == 4 and row["success"] == 0.75 and row["collisions_per_run"] == 0.75
    assert row["collisions_per_metre"] == pytest.approx(3 / 12) and row["path_length_m"] == 3.0
    long_and_short = [{**recs[0], "minor_collisions": 2, "path_length_m": 10.0},
                      {**recs[0], "minor_collisions": 2, "path_length_m": 2.0}]
    assert summarise(long_and_short)[0]["collisions_per_metre"] == pytest.approx(4 / 12)  # pooled, not 0.6
    assert "| s | navigate | 2 | 4 | 0.75" in markdown_table([row])
    assert math.isnan(row["dw_per_tick"]) and markdown_table([row]).endswith("| n/a |")  # older records
    recs = [{**r, "dw_per_tick": dw, "expert_dw_per_tick": 0.1} for r, dw in zip(recs, [0.2, 0.4, None, 0.6])]
    (row,) = summarise(recs)
    assert row["dw_per_tick"] == pytest.approx(0.4) and markdown_table([row]).endswith("| 0.400 (0.100) |")


def test_mean_abs_change_known_answers():
    assert mean_abs_change([0.0, 1.0, -1.0, -1.0]) == pytest.approx(1.0)  # (1 + 2 + 0) / 3
    assert mean_abs_change([0.4, -0.4] * 3) == pytest.approx(0.8)  # a command that flips sign
    assert mean_abs_change([0.3]) is None and mean_abs_change([]) is None


@pytest.fixture(scope="module")
def sim_model():
    torch.manual_seed(0)
    return build_model("tiny", image_size=(96, 96), use_depth=False)


def test_recover_episode_starts_short_of_an_obstacle_facing_it(sim_model):
    from flownav_minimal.closed_loop import RECOVER_CLEARANCE, RECOVER_TIME, near_miss_start, recover_episode
    from flownav_minimal.sim import World
    from flownav_minimal.sim.scene import ROBOT_RADIUS

    world = World(501)
    try:
        approach = near_miss_start(world, np.random.default_rng(0), frames=13, frame_dt=0.25)
        grid, start = world.occupancy(), approach[-1]
        clearance = grid.clearance_at(start.x, start.y) - ROBOT_RADIUS
        assert RECOVER_CLEARANCE[0] - 0.01 <= clearance <= RECOVER_CLEARANCE[1]
        ahead = grid.clearance_at(start.x + 0.1 * math.cos(start.yaw), start.y + 0.1 * math.sin(start.yaw))
        assert ahead < clearance + ROBOT_RADIUS  # facing the obstacle: driving on gets closer
        assert len(approach) == 13 and math.dist(approach[0][:2], start[:2]) == pytest.approx(0.2 * 12 * 0.25)
        config = EpisodeConfig(robot=RobotConfig(max_v=0.3, max_w=1.0, rate_hz=4.0))
        ep = recover_episode(sim_model, 501, 0, K=1, config=config, world=world)
    finally:
        world.close()
    assert ep.mode == "recover" and ep.time_s <= RECOVER_TIME + 1e-9
    assert len(ep.trace["latencies"]) == RECOVER_TIME * 4  # the context is full from the first decision
    assert ep.success == (ep.minor_collisions + ep.major_collisions == 0)
    assert ep.expert_success is True  # the noise-free expert gets out of this start: the test is fair
    row = summarise([ep.record()])[0]
    assert row["expert_success"] == 1.0 and "(expert 1.00)" in markdown_table([row])


def test_explore_episode_runs_in_the_simulator(sim_model):
    config = EpisodeConfig(explore_time=3.0, robot=RobotConfig(max_v=0.3, max_w=1.0, rate_hz=4.0))
    ep = explore_episode(sim_model, scene_seed=501, episode=0, K=1, config=config)
    assert ep.mode == "explore" and ep.time_s == pytest.approx(3.0)
    assert ep.success == (ep.minor_collisions + ep.major_collisions == 0)
    assert ep.area_m2 > 0 and len(ep.trace["latencies"]) == 3 * 4 - 3  # decisions once the context is full
    assert len(ep.trace["w"]) == len(ep.trace["latencies"]) and ep.choose == "consistent"
    assert ep.dw_per_tick == pytest.approx(mean_abs_change(ep.trace["w"])) and ep.expert_dw_per_tick is None


def test_the_sample_choice_reaches_the_navigator(sim_model, monkeypatch):
    from flownav_minimal import closed_loop

    built = []
    original = closed_loop.Navigator

    def spy(*args, **kwargs):
        built.append(kwargs["choose"])
        return original(*args, **kwargs)

    monkeypatch.setattr(closed_loop, "Navigator", spy)
    config = EpisodeConfig(explore_time=1.5, time_limit_factor=0.0, choose="consistent",
                           robot=RobotConfig(max_v=0.3, max_w=1.0, rate_hz=4.0))
    ep = explore_episode(sim_model, scene_seed=501, episode=0, K=1, config=config)
    assert built == ["consistent"] and ep.record()["choose"] == "consistent"


def test_navigate_episode_builds_a_map_and_records(sim_model):
    # at 5 cm/s the untrained model can neither crash (frontal: 0.15 m/s) nor be stuck for 10 s,
    # so its run lasts the whole limit
    config = EpisodeConfig(time_limit_factor=0.0, robot=RobotConfig(max_v=0.05, max_w=1.0, rate_hz=4.0))
    ep = navigate_episode(sim_model, scene_seed=501, episode=0, K=1, config=config)
    assert ep.mode == "navigate" and ep.route_length_m > 2.0
    assert ep.time_s == pytest.approx(10.0)  # limit = 0 * route time + 10 s
    assert len(ep.trace["route"]) >= 3 and ep.final_distance_m >= 0
    assert ep.success == (ep.final_distance_m < 0.5)
    # the noise-free expert on the same route turns, and changes its turn, less than 1 rad/s per tick
    assert 0.0 < ep.expert_dw_per_tick < 1.0 and ep.dw_per_tick >= 0.0
    # where the robot's own loop would have stopped: never, or within the run and the drive after it
    assert (ep.reached_s is None) == (ep.reached_distance_m is None)
    assert ep.reached_s is None or (0.0 < ep.reached_s <= ep.time_s + config.after_goal_s
                                    and ep.reached_distance_m >= 0.0)
    assert {"reached_s", "reached_distance_m"} <= set(ep.record())


def test_a_navigation_run_ends_as_a_failure_at_its_first_major_collision(sim_model):
    """The paper's major collisions are ones the robot cannot recover from: the untrained tiny
    model drives into a wall of scene 501 after about 3 s, and its run ends there, long before
    the time limit (3 x the expert's time + 10 s)."""
    config = EpisodeConfig(robot=RobotConfig(max_v=0.3, max_w=1.0, rate_hz=4.0))
    ep = navigate_episode(sim_model, scene_seed=501, episode=0, K=1, config=config)
    assert ep.major_collisions == 1 and not ep.success
    assert ep.time_s < 10.0 and ep.hits == {"wall": 1}


def test_the_ticks_close_up_has_one_panel_per_plotted_tick(sim_model, tmp_path):
    import matplotlib.pyplot as plt

    from flownav_minimal.sim import World

    config = EpisodeConfig(time_limit_factor=0.0, plot_ticks=3, robot=RobotConfig(max_v=0.05, max_w=1.0, rate_hz=4.0))
    ep = navigate_episode(sim_model, scene_seed=501, episode=0, K=1, config=config)  # 10 s, no crash
    assert len(ep.trace["ticks"]) == 3 and all(len(t["pose"]) == 3 for t in ep.trace["ticks"])
    world = World(501)
    try:
        png = plot_ticks(ep, world, tmp_path / "ticks.png")
        height, width = plt.imread(png).shape[:2]
        assert width > 2.5 * height  # three square panels side by side
        ep.trace["ticks"] = []
        with pytest.raises(ValueError, match="no plotted ticks"):
            plot_ticks(ep, world, tmp_path / "none.png")
    finally:
        world.close()


def test_oracle_localisation_follows_the_true_position(sim_model):
    config = EpisodeConfig(time_limit_factor=0.0, localisation="oracle",
                           robot=RobotConfig(max_v=0.3, max_w=1.0, rate_hz=4.0))
    ep = navigate_episode(sim_model, scene_seed=501, episode=0, K=1, config=config)
    assert ep.localisation == "oracle" and ep.record()["localisation"] == "oracle"
    (row,) = summarise([{**ep.record(), "system": "s"}])
    assert row["mode"] == "navigate (oracle)"


def test_topological_map_nodes_are_node_steps_apart(sim_model):
    """Nodes every 4 waypoint steps: with context_spacing 4 (a step is 4 frames at 4 Hz), one
    node every 4 s of the expert's route."""
    import dataclasses

    spaced = build_model("tiny", image_size=(96, 96), use_depth=False)
    spaced.config = dataclasses.replace(spaced.config, context_spacing=4)
    config = EpisodeConfig(time_limit_factor=0.0, robot=RobotConfig(max_v=0.3, max_w=1.0, rate_hz=4.0))
    dense = navigate_episode(sim_model, scene_seed=501, episode=0, K=1, config=config)
    sparse = navigate_episode(spaced, scene_seed=501, episode=0, K=1, config=config)
    n_dense, n_sparse = len(dense.trace["route"]), len(sparse.trace["route"])
    assert n_sparse == pytest.approx(n_dense / 4, abs=1.5)


def test_scenes_run_side_by_side_give_the_records_of_one_process(monkeypatch):
    """sim_eval(workers=2) spawns two processes, one torch thread each, and returns the records
    of the same scenes run one after the other in this process (at one thread too, whatever
    torch's setting, which it keeps), in that order (the latency, a wall time, aside). The
    model's depth prior has run before, so its transformers backbone carries forward hooks,
    which a pickled module cannot."""
    from flownav_minimal import closed_loop
    from flownav_minimal.closed_loop import sim_eval

    sim_model = build_model("tiny", image_size=(96, 96), use_depth=True)
    config = EpisodeConfig(explore_time=2.0, robot=RobotConfig(max_v=0.3, max_w=1.0, rate_hz=4.0))
    threads_seen, scene_records = [], closed_loop.scene_records

    def counted(*args, **kwargs):
        threads_seen.append(torch.get_num_threads())
        return scene_records(*args, **kwargs)

    monkeypatch.setattr(closed_loop, "scene_records", counted)
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        alone = sim_eval(sim_model, "explore", [1, 2], 1, [502, 501], config, system="tiny")
        assert threads_seen == [1, 1] and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(threads)
    side_by_side = sim_eval(sim_model, "explore", [1, 2], 1, [502, 501], config, system="tiny", workers=2)

    def without_time(records):
        return [{k: v for k, v in r.items() if k != "latency_ms_median"} for r in records]

    assert [(r["scene_seed"], r["K"]) for r in side_by_side] == [(502, 1), (502, 2), (501, 1), (501, 2)]
    assert without_time(side_by_side) == without_time(alone)


def test_collision_hits_count_events_by_what_was_hit_first():
    from types import SimpleNamespace

    from flownav_minimal.closed_loop import collision_hits

    world = SimpleNamespace(events=[SimpleNamespace(category=c) for c in ("wall", "glass", "wall")])
    assert collision_hits(world) == {"glass": 1, "wall": 2}
    assert collision_hits(SimpleNamespace(events=[])) == {}


def test_major_reasons_count_major_events_by_what_made_them_major():
    from types import SimpleNamespace

    from flownav_minimal.closed_loop import major_reasons

    events = [SimpleNamespace(major=m, reason=r) for m, r in
              ((True, "stuck"), (False, ""), (True, "frontal"), (True, "stuck"))]
    assert major_reasons(SimpleNamespace(events=events)) == {"frontal": 1, "stuck": 2}
    assert major_reasons(SimpleNamespace(events=events[1:2])) == {}


def test_an_episode_records_its_hits(sim_model):
    config = EpisodeConfig(explore_time=2.0, robot=RobotConfig(max_v=0.3, max_w=1.0, rate_hz=4.0))
    ep = explore_episode(sim_model, scene_seed=501, episode=0, K=1, config=config)
    assert sum(ep.record()["hits"].values()) == ep.minor_collisions + ep.major_collisions
    assert sum(ep.record()["majors"].values()) == ep.major_collisions


def test_the_stop_rule_success_counts_first_declarations_within_the_radius():
    """stop_rule_success: the share of navigate episodes whose first decision at the map's last
    node came within SUCCESS_RADIUS; never declared counts as a miss; nan where any record
    predates the field, and for other modes. markdown_table shows it beside the success."""
    from flownav_minimal.closed_loop import stop_rule_success

    base = dict(system="s", mode="navigate", K=2, success=True, minor_collisions=0, major_collisions=0,
                path_length_m=3.0, latency_ms_median=30.0)
    records = [{**base, "reached_s": 20.0, "reached_distance_m": 0.3},
               {**base, "reached_s": 12.0, "reached_distance_m": 1.4},  # stopped short
               {**base, "success": False, "reached_s": None, "reached_distance_m": None},
               {**base, "reached_s": 25.0, "reached_distance_m": 0.1}]
    assert stop_rule_success(records) == pytest.approx(0.5)
    assert math.isnan(stop_rule_success(records + [dict(base)]))  # one made before the field
    assert math.isnan(stop_rule_success([{**base, "mode": "explore", "reached_distance_m": None, "area_m2": 1.0}]))
    row = summarise(records)[0]
    assert row["stop_rule_success"] == pytest.approx(0.5) and "0.75 [" in markdown_table([row])
    assert "(stop rule 0.50)" in markdown_table([row])


class _LineWorld:
    """A world on a line: the robot drives along x at the commanded v, and a collision counts
    once it is past `wall_x`."""

    dt = 0.05

    def __init__(self, wall_x: float):
        self.time, self.x, self.wall_x, self.events = 0.0, 0.0, wall_x, []

    @property
    def pose(self):
        from flownav_minimal.sim.world import Pose

        return Pose(self.x, 0.0, 0.0)

    def render(self):
        return np.zeros((4, 4, 3), np.uint8)

    def step(self, v, w):
        self.time += self.dt
        self.x += v * self.dt
        if self.x > self.wall_x and not self.events:
            from flownav_minimal.sim.world import CollisionEvent

            self.events.append(CollisionEvent(self.time, "wall", self.pose, major=True, reason="frontal"))
        return self.render(), self.pose, None

    def collision_counts(self):
        return {"minor": 0, "major": int(self.x > self.wall_x)}


class _StraightNavigator:
    """Drives at 0.25 m/s and declares the map's last node once the robot is past `reached_x`."""

    ready = True

    def __init__(self, world: _LineWorld, reached_x: float):
        self.world, self.reached_x = world, reached_x

    def controller(self):
        from types import SimpleNamespace

        return SimpleNamespace(set_waypoint=lambda waypoint, t: None, command=lambda t: (0.25, 0.0))

    def observe(self, image):
        pass

    def act(self):
        from types import SimpleNamespace

        return SimpleNamespace(waypoint=np.zeros(2), reached=self.world.x > self.reached_x,
                               samples=np.zeros((1, 2, 2)), chosen=0)


@pytest.mark.parametrize("reached_x, stop_within", [(2.1, True), (4.0, None)])
def test_a_run_near_the_goal_drives_on_only_to_find_where_the_stop_rule_fires(reached_x, stop_within):
    """The outcome is taken at 0.5 m from the goal (x = 1.5 for a goal at x = 2, after 6 s at
    0.25 m/s); then the robot drives on for up to after_goal_s = 5 s until the map's last node
    is declared, and a wall it hits in that drive counts for nothing."""
    from flownav_minimal.closed_loop import run_episode

    world = _LineWorld(wall_x=2.2)
    config = EpisodeConfig(after_goal_s=5.0)
    run = run_episode(world, _StraightNavigator(world, reached_x), config, 60.0, np.array([2.0, 0.0]))
    assert run["end"]["time"] == pytest.approx(6.0, abs=0.06) and run["end"]["major"] == 0
    assert run["poses"][-1][0] == pytest.approx(1.5, abs=0.02) and run["path_length"] == pytest.approx(1.5, abs=0.02)
    assert len(run["latencies"]) == len(run["w"]) == pytest.approx(6.0 * config.policy_hz, abs=1)
    if stop_within:  # declared at the first decision past x = 2.1: 0.1-0.2 m from the goal
        assert 0.09 < run["reached"][1] < 0.5 and world.collision_counts()["major"] == 0
    else:  # never declared: the drive on ended 5 s after the outcome, at x = 2.75, past the wall
        assert run["reached"] is None and world.time == pytest.approx(11.0, abs=0.06) and world.x > world.wall_x


def test_a_run_can_end_at_its_first_major_collision_and_show_every_step():
    """`collect` drives with stop_on_major: the run ends at the step that hit the wall at
    x = 1, 4 s in at 0.25 m/s, not at the duration; on_step saw each step's pose before it."""
    from flownav_minimal.closed_loop import run_episode

    world, seen = _LineWorld(wall_x=1.0), []
    run = run_episode(world, _StraightNavigator(world, 99.0), EpisodeConfig(), 60.0, np.array([5.0, 0.0]),
                      on_step=lambda step, image, pose: seen.append((step, pose.x)), stop_on_major=True)
    assert run["end"]["major"] == 1 and run["end"]["time"] == pytest.approx(4.0, abs=0.06)
    assert [step for step, _ in seen] == list(range(len(seen))) and len(seen) == len(run["poses"]) - 1
    assert seen[-1][1] <= 1.0 < run["poses"][-1][0]
    unstopped = run_episode(w := _LineWorld(wall_x=1.0), _StraightNavigator(w, 99.0), EpisodeConfig(), 10.0)
    assert unstopped["end"]["time"] == pytest.approx(10.0, abs=0.06) and unstopped["end"]["major"] == 1


@pytest.mark.parametrize("field, value", [("localisation", "gps"), ("subgoal", "last"), ("choose", "best"),
                                          ("policy_hz", 0.0), ("node_steps", -1.0), ("explore_time", float("nan")),
                                          ("time_limit_factor", -0.5), ("after_goal_s", -1.0),
                                          ("after_goal_s", "5"), ("plot_ticks", -1), ("plot_ticks", 2.5)])
def test_a_bad_episode_config_is_refused_in_one_line_naming_the_field(field, value):
    with pytest.raises(ValueError, match=rf"^EpisodeConfig\.{field}=") as err:
        EpisodeConfig(**{field: value})
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("policy_hz", [2.0, 4.0, 8.0])
def test_the_controller_paces_a_plan_at_the_policy_rate(policy_hz):
    """A policy deciding at policy_hz keeps its context frames the data's 1 s apart (stride
    ticks), and the controller reads a waypoint step as those same stride / rate_hz = 1 s: at
    8 Hz a controller left at 4 Hz would read 2 s and turn at half the plan's rate."""
    from flownav_minimal.closed_loop import _policy
    from flownav_minimal.navigator import Navigator

    model = build_model("tiny", objective="cfm", use_depth=False, context_spacing=4)  # the data's 4 frames

    def navigator(hz: float) -> Navigator:
        config = EpisodeConfig(policy_hz=hz)
        assert config.robot.rate_hz == hz
        return Navigator(_policy(model, config), config.robot, None, mode="explore", steps=1)

    nav = navigator(policy_hz)
    assert nav.step_s == pytest.approx(1.0)
    assert nav.controller().velocity(0.6, 0.3) == pytest.approx(navigator(4.0).controller().velocity(0.6, 0.3))


def test_route_outcome_is_success_only_within_the_radius_and_before_a_major_collision():
    """collect's outcome and navigate's success are one rule: a run that ends inside the radius
    at its first major collision is "major", not "success"."""
    def run(x: float, major: int) -> dict:
        return {"poses": [(0.0, 0.0), (x, 0.0)], "end": {"major": major}}

    goal = np.array([2.0, 0.0])
    assert route_outcome(run(1.6, 0), goal) == ("success", pytest.approx(0.4))
    assert route_outcome(run(1.6, 1), goal)[0] == "major"
    assert route_outcome(run(1.0, 1), goal)[0] == "major"
    assert route_outcome(run(1.0, 0), goal) == ("timeout", pytest.approx(1.0))
