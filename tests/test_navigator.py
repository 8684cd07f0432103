"""Navigator: PD controller limits, localisation without flicker, topological maps."""

from __future__ import annotations

import math
import types

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from flownav_minimal.deploy.params import DeployParams
from flownav_minimal.navigator import (
    CommandSmoother,
    Localizer,
    Navigator,
    PDController,
    RobotConfig,
    TopoMap,
    plan_after_tick,
)
from flownav_minimal.policy import StreamingPolicy

ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True, width=64)


@settings(max_examples=500, deadline=None)
@given(dx=ANY_FLOAT, dy=ANY_FLOAT, max_v=st.floats(0.01, 2), max_w=st.floats(0.01, 3), rate=st.floats(0.5, 30),
       controller=st.sampled_from(["arc", "pd"]), step_s=st.floats(0.01, 5), index=st.integers(0, 7))
def test_pd_output_is_always_within_limits_and_finite(dx, dy, max_v, max_w, rate, controller, step_s, index):
    pd = PDController(RobotConfig(max_v=max_v, max_w=max_w, rate_hz=rate, controller=controller,
                                  waypoint_index=index), step_s)
    v, w = pd.velocity(dx, dy)
    assert math.isfinite(v) and math.isfinite(w)
    assert 0.0 <= v <= max_v and -max_w <= w <= max_w
    if not (math.isfinite(dx) and math.isfinite(dy)):
        assert (v, w) == (0.0, 0.0)


def test_pd_known_answers():
    pd = PDController(RobotConfig(max_v=1.0, max_w=10.0, rate_hz=4.0, controller="pd"))  # DT = 0.25
    assert pd.velocity(0.1, 0.0) == pytest.approx((0.4, 0.0))
    assert pd.velocity(0.1, 0.1) == pytest.approx((0.4, math.pi / 4 / 0.25))
    assert pd.velocity(0.0, 0.2) == pytest.approx((0.0, math.pi / 2 / 0.25))  # turn in place, left
    assert pd.velocity(-0.3, 0.0) == (0.0, 0.0)  # never reverses
    clipped = PDController(RobotConfig(max_v=0.2, max_w=0.4, rate_hz=4.0, controller="pd"))
    assert clipped.velocity(1.0, -1.0) == pytest.approx((0.2, -0.4))


def test_arc_controller_drives_the_arc_through_the_waypoint_at_the_plans_pace():
    """Waypoint 2 of a plan with waypoints 1 s apart is reached after 3 s: straight ahead at
    its distance / 3 s; (1, 1) lies on the circle of radius 1 through the robot, a quarter turn
    (pi / 2 rad over an arc of pi / 2 m) in 3 s; past 60 degrees of bearing the robot only turns;
    and driving the commanded (v, w) for tau seconds ends at the waypoint."""
    robot = RobotConfig(max_v=10.0, max_w=10.0, rate_hz=4.0, waypoint_index=2)
    arc = PDController(robot, step_s=1.0)
    assert arc.velocity(0.6, 0.0) == pytest.approx((0.2, 0.0))
    assert arc.velocity(1.0, 1.0) == pytest.approx((math.pi / 2 / 3, math.pi / 2 / 3))
    assert arc.velocity(1.0, -1.0) == pytest.approx((math.pi / 2 / 3, -math.pi / 2 / 3))
    v, w = arc.velocity(0.2, 1.0)  # bearing 79 degrees: turn in place, towards it
    assert v == 0.0 and w > 0
    assert arc.velocity(-1.0, 0.0)[0] == 0.0  # never reverses
    for dx, dy in [(0.9, 0.3), (0.5, -0.4), (1.2, 0.05)]:
        v, w = arc.velocity(dx, dy)
        end = plan_after_tick(np.zeros((1, 2)), v, w, 3.0)  # the origin, seen from where it ends
        theta = 3.0 * w  # back in the start frame: the end point is -R(theta) @ end
        c, s_ = math.cos(theta), math.sin(theta)
        assert np.allclose(-np.array([[c, -s_], [s_, c]]) @ end[0], [dx, dy], atol=1e-9)
    # the pace: a twice longer step time halves both commands
    slow = PDController(robot, step_s=2.0)
    assert slow.velocity(1.0, 1.0) == pytest.approx(tuple(x / 2 for x in arc.velocity(1.0, 1.0)))


def test_pd_stops_when_waypoints_go_stale():
    pd = PDController(RobotConfig(max_v=0.2, max_w=0.4, rate_hz=4.0, timeout_s=1.0, controller="pd",
                                  smoothing_s=0.0))
    assert pd.command(now=0.0) == (0.0, 0.0)  # nothing received yet
    pd.set_waypoint((0.05, 0.0), now=10.0)
    assert pd.command(now=10.5) == pytest.approx((0.2, 0.0))
    assert pd.command(now=11.01) == (0.0, 0.0)


def test_the_smoother_is_a_first_order_low_pass_whatever_the_command_rate():
    assert CommandSmoother(0.0)(0.3, -1.0, now=5.0) == (0.3, -1.0)  # tau 0: upstream, unchanged
    for rate in (20.0, 15.0, 4.0):
        smoother = CommandSmoother(0.5)
        assert smoother(0.2, 0.4, now=1.0) == (0.0, 0.0)  # from rest
        ticks = np.arange(1, int(rate) + 1) / rate  # one second of a held command
        v, w = [smoother(0.2, 0.4, now=1.0 + t) for t in ticks][-1]
        assert (v, w) == pytest.approx((0.2 * (1 - math.exp(-2.0)), 0.4 * (1 - math.exp(-2.0))))
    smoother.reset()
    assert smoother(0.2, 0.4, now=9.0) == (0.0, 0.0)  # after a reset, from rest again
    assert smoother(0.2, 0.4, now=9.0) == (0.0, 0.0)  # no time passed: no change


def test_smoothing_damps_a_command_that_flips_sides_every_tick():
    flips = [0.4 * (-1) ** k for k in range(40)]
    raw = PDController(RobotConfig(rate_hz=4.0, smoothing_s=0.0))
    smooth = CommandSmoother(0.5)
    w = [smooth(0.1, x, now=k / 4.0)[1] for k, x in enumerate(flips)][10:]
    assert np.abs(np.diff(w)).mean() < 0.25 * 0.8  # raw: 0.8 rad/s between ticks
    assert raw.smoother(0.1, 0.4, now=0.0) == (0.1, 0.4)  # 0: upstream, passes through
    default = PDController(RobotConfig(rate_hz=4.0)).smoother
    assert default.tau == 0.35 == DeployParams().smoothing_s  # the measured default, robot and sim alike


def test_pd_smoothed_commands_reset_when_the_waypoint_goes_stale():
    pd = PDController(RobotConfig(max_v=0.2, max_w=0.4, rate_hz=4.0, controller="pd", smoothing_s=0.25))
    pd.set_waypoint((0.05, 0.0), now=10.0)
    assert pd.command(now=10.0) == (0.0, 0.0)
    assert pd.command(now=10.25) == pytest.approx((0.2 * (1 - math.exp(-1.0)), 0.0))
    assert pd.command(now=11.5) == (0.0, 0.0)  # stale: an immediate stop
    pd.set_waypoint((0.05, 0.0), now=12.0)
    assert pd.command(now=12.0) == (0.0, 0.0)  # and the next motion starts from rest


def test_robot_config_validation():
    for bad in ({"max_v": 0}, {"max_w": -1}, {"rate_hz": float("nan")}, {"waypoint_index": -1},
                {"waypoint_scale": 0.0}, {"smoothing_s": -0.1}, {"smoothing_s": float("inf")}):
        with pytest.raises(ValueError, match="RobotConfig." + next(iter(bad))):
            RobotConfig(**bad)
    with pytest.raises(ValueError, match="RobotConfig.controller='pid'"):
        RobotConfig(controller="pid")
    assert RobotConfig(controller="pd").scale(1.0) == pytest.approx(0.2 / 4.0)  # upstream: max_v / rate
    assert RobotConfig().scale(1.0) == pytest.approx(0.2 * 1.0)  # arc: max_v * seconds per waypoint
    assert RobotConfig().scale() == pytest.approx(0.2 / 4.0)  # one tick per waypoint: the same
    assert RobotConfig(waypoint_scale=0.3).scale(1.0) == 0.3
    assert RobotConfig.turtlebot4().rate_hz == 15.0


def test_localisation_does_not_flicker_between_lookalike_nodes():
    """The robot stands still at node 2; node 5 looks almost the same, and camera noise makes
    their predicted distances swap from tick to tick. Upstream's windowed argmin then flickers
    between two nodes 3 apart; the navigator's localiser stays put."""
    n = 12
    base = np.abs(np.arange(n) - 2.0) * 2 + 4.0
    base[5] = 4.05

    def noisy(tick):
        d = base.copy()
        d[2] += 0.1 if tick % 2 else -0.1
        d[5] -= 0.1 if tick % 2 else -0.1
        return d

    closest, upstream = 2, []
    for tick in range(20):  # the planted flicker, as upstream localises
        lo, hi = max(0, closest - 4), min(n, closest + 5)
        closest = lo + int(np.argmin(noisy(tick)[lo:hi]))
        upstream.append(closest)
    assert set(upstream) == {2, 5}

    loc = Localizer(n, radius=4, start=2)
    ours = []
    for tick in range(20):
        window = loc.window()
        ours.append(loc.update(window, noisy(tick)[window.start : window.stop]))
    assert set(ours) == {2}


def test_localisation_follows_real_progress():
    loc = Localizer(20, radius=4, start=0)
    for true_node in range(20):
        window = loc.window()
        loc.update(window, np.abs(np.arange(window.start, window.stop) - true_node) * 2.0)
    assert loc.closest == 19


def test_topomap_from_stream_save_and_load(tmp_path):
    frames = [np.full((30, 40, 3), i * 10, dtype=np.uint8) for i in range(10)]
    times = np.arange(10) * 0.25  # 4 Hz
    topo = TopoMap.from_stream(frames, times, dt=1.0, positions=np.c_[np.arange(10.0), np.zeros(10)])
    assert len(topo) == 3 and [int(img[0, 0, 0]) for img in topo.images] == [0, 40, 80]
    loaded = TopoMap.load(topo.save(tmp_path / "map"))
    assert len(loaded) == 3 and loaded.dt == 1.0
    assert all(np.array_equal(a, b) for a, b in zip(loaded.images, topo.images))
    np.testing.assert_allclose(loaded.positions, [[0, 0], [4, 0], [8, 0]])
    with pytest.raises(FileNotFoundError, match="topomap.json"):
        TopoMap.load(tmp_path)


def test_topomap_from_trajectory(tmp_path):
    from flownav_minimal.data import write_trajectory

    images = [np.full((48, 64, 3), 20 * i, dtype=np.uint8) for i in range(10)]
    write_trajectory(tmp_path / "t", images, np.c_[np.arange(10.0), np.zeros(10)], np.zeros(10))
    topo = TopoMap.from_trajectory(tmp_path / "t", dt=1.0)  # every 4th frame, plus the last
    assert topo.meta["frames"] == [0, 4, 8, 9] and topo.images[0].shape == (48, 64, 3)
    np.testing.assert_allclose(topo.positions[:, 0], [0, 4, 8, 9])


def _navigator(tiny_models, mode, **kw):
    model = tiny_models[("cfm", True)]
    topo = TopoMap([np.full((40, 50, 3), 30 * i, dtype=np.uint8) for i in range(6)])
    return Navigator(StreamingPolicy(model), RobotConfig(), topo if mode == "navigate" else None, mode=mode, **kw)


def test_navigator_navigate_and_explore_shapes(tiny_models):
    frame = np.random.default_rng(0).integers(0, 255, (60, 80, 3), dtype=np.uint8)
    for mode in ("navigate", "explore"):
        nav = _navigator(tiny_models, mode)
        for _ in range(4):
            nav.observe(frame)
        out = nav.act()
        assert out.samples.shape == (8, 8, 2) and out.waypoint.shape == (2,)
        np.testing.assert_allclose(out.waypoint, out.samples[out.chosen, 2])  # the chosen sample, index 2
        if mode == "navigate":
            assert out.closest_node in range(6) and out.distances.shape == (5,)  # window [0, 4]
        else:
            assert out.closest_node is None


def test_navigator_random_choice_is_seeded(tiny_models):
    frame = np.zeros((40, 40, 3), dtype=np.uint8)
    chosen = []
    for _ in range(2):
        nav = _navigator(tiny_models, "explore", choose="random", seed=3)
        for _ in range(4):
            nav.observe(frame)
        chosen.append([nav.act().chosen for _ in range(5)])
    assert chosen[0] == chosen[1] and len(set(chosen[0])) > 1


def test_navigator_rejects_bad_arguments(tiny_models):
    model = tiny_models[("cfm", False)]
    with pytest.raises(ValueError, match="topological map"):
        Navigator(StreamingPolicy(model), RobotConfig(), None, mode="navigate")
    with pytest.raises(ValueError, match="waypoint_index"):
        Navigator(StreamingPolicy(model), RobotConfig(waypoint_index=8), None, mode="explore")


def test_localisation_moves_with_a_head_of_small_spread():
    """A fixed margin of 0.5 froze a head whose predictions spanned 0.04 over the window; the
    margin is now a share of that spread, so the same progress moves the estimate."""
    loc = Localizer(12, radius=4, start=0)
    for true_node in range(12):
        window = loc.window()
        loc.update(window, 10.0 + 0.01 * np.abs(np.arange(window.start, window.stop) - true_node))
    assert loc.closest == 11


def test_position_localizer_picks_the_nearest_node_in_the_window():
    from flownav_minimal.navigator import PositionLocalizer

    loc = PositionLocalizer(np.c_[np.arange(10.0), np.zeros(10)], radius=2)
    with pytest.raises(RuntimeError, match="position"):
        loc.update(loc.window(), np.zeros(3))
    loc.position = np.array([1.8, 0.3])
    assert loc.update(loc.window(), np.zeros(3)) == 2
    loc.position = np.array([9.0, 0.0])  # beyond the window [0, 4]: the window's nearest
    assert loc.update(loc.window(), np.zeros(5)) == 4


class _FlatPolicy:
    """A stand-in policy whose distance head predicts 10 for every node (a head that learned
    nothing), to show where each subgoal rule leads."""

    def __init__(self, model):
        self.model = model
        self.inner = StreamingPolicy(model)

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def distances(self, cond):
        return torch.full((cond.shape[0],), 10.0)


@pytest.mark.parametrize("rule,subgoal", [("upstream", 0), ("next", 1)])
def test_subgoal_rules_with_a_flat_distance_head(tiny_models, rule, subgoal):
    model = tiny_models[("cfm", False)]
    topo = TopoMap([np.full((40, 50, 3), 30 * i, dtype=np.uint8) for i in range(6)])
    nav = Navigator(_FlatPolicy(model), RobotConfig(), topo, subgoal=rule)
    frame = np.zeros((40, 50, 3), dtype=np.uint8)
    for _ in range(4):
        nav.observe(frame)
    out = nav.act()
    assert out.closest_node == 0 and out.subgoal == subgoal  # upstream stays on the start node
    with pytest.raises(ValueError, match="subgoal"):
        Navigator(StreamingPolicy(model), RobotConfig(), topo, subgoal="nearest")


# ---------------------------------------------------------------------------------------------
# Sample choice: upstream's (a sample per tick, whichever side) and the consistent one
# ---------------------------------------------------------------------------------------------


def test_plan_after_tick_known_answers():
    from flownav_minimal.navigator import plan_after_tick

    plan = np.array([[1.0, 0.0], [2.0, 0.5]])
    # straight ahead for dt: every point comes v dt nearer
    np.testing.assert_allclose(plan_after_tick(plan, 0.4, 0.0, 0.25), plan - [0.1, 0.0])
    # turning in place by +90 degrees: a point ahead is now on the right
    np.testing.assert_allclose(plan_after_tick([[1.0, 0.0]], 0.0, math.pi / 2, 1.0), [[0.0, -1.0]], atol=1e-12)
    # the end of the arc itself is the new origin, and the arc's tangent there its x axis
    v, w, dt = 0.3, 0.8, 0.5
    r, th = v / w, w * dt
    end, ahead = [r * math.sin(th), r * (1 - math.cos(th))], [r * math.sin(th) + math.cos(th),
                                                               r * (1 - math.cos(th)) + math.sin(th)]
    np.testing.assert_allclose(plan_after_tick([end, ahead], v, w, dt), [[0.0, 0.0], [1.0, 0.0]], atol=1e-12)


class _ScriptedPolicy:
    """A numpy stand-in policy (it has `preprocess`, so the navigator seeds a numpy generator)
    whose sampler returns what the test scripts: `next_samples` (S, T_a, 2) in waypoint units,
    and whose distance head puts the robot at node `at`."""

    def __init__(self, horizon: int = 8):
        self.model = types.SimpleNamespace(config=types.SimpleNamespace(image_size=(8, 8), len_traj_pred=horizon))
        self.ready, self.at, self.next_samples = True, 0, None

    def preprocess(self, frames):
        frames = np.asarray(frames)
        return np.zeros((1 if frames.ndim == 3 else len(frames), 3, 8, 8), np.float32)

    def reset(self):
        pass

    def observe(self, x):
        pass

    def context(self, goals):
        return np.arange(1 if goals is None else len(goals), dtype=np.float32)[:, None]  # (n, 1)

    def distances(self, cond):
        return np.abs(np.arange(len(cond)) - self.at) * 2.0  # window starts at node 0 here

    def sample(self, cond, num_samples, steps, generator=None):
        return self.next_samples[None]  # (1, S, T_a, 2)


def _arc(side: float, horizon: int = 8) -> np.ndarray:
    """(T_a, 2) waypoint units: one unit per step ahead, curving to the left (+1) or right (-1)."""
    i = np.arange(1, horizon + 1, dtype=np.float64)
    return np.c_[i, side * 0.15 * i ** 2]


def _sides_chosen(choose: str, ticks: int = 12, seed: int = 0) -> list[float]:
    """Each tick, four samples (two turning left, two right, in an order shuffled anew); returns
    the sign of the commanded turn w on each tick."""
    policy, robot = _ScriptedPolicy(), RobotConfig()
    nav = Navigator(policy, robot, None, mode="explore", choose=choose, seed=seed)
    order = np.random.default_rng(100)
    signs = []
    for _ in range(ticks):
        arcs = np.stack([_arc(+1), _arc(+1) * [1, 0.9], _arc(-1), _arc(-1) * [1, 0.9]])
        policy.next_samples = arcs[order.permutation(4)]
        out = nav.act()
        signs.append(math.copysign(1.0, nav.controller().velocity(*out.waypoint)[1]))
    return signs


@pytest.mark.parametrize("choose", ["first", "random"])
def test_upstream_choice_changes_side_between_ticks(choose):
    """Upstream drives one of the samples, whichever it is: when they disagree about the side,
    the turn flips sign from tick to tick."""
    signs = _sides_chosen(choose)
    assert {+1.0, -1.0} <= set(signs)
    assert sum(a != b for a, b in zip(signs, signs[1:])) >= 3


def test_consistent_choice_keeps_to_the_side_it_took():
    for seed in range(4):
        signs = _sides_chosen("consistent", seed=seed)
        assert len(set(signs)) == 1, seed


def test_consistent_choice_picks_the_sample_nearest_the_previous_plan():
    """Tick 2 offers, among random samples, exactly the plan of tick 1 as seen one tick later
    (moved by the arc of tick 1's command, shifted by a waypoint), and the same 5 cm to the
    side: the exact one is chosen; without it, the one 5 cm off."""
    from flownav_minimal.navigator import plan_after_tick

    robot = RobotConfig()

    def second_choice(drop_exact: bool) -> int:
        policy = _ScriptedPolicy()
        nav = Navigator(policy, robot, None, mode="explore", choose="consistent", seed=1)
        rng = np.random.default_rng(7)
        policy.next_samples = rng.normal(size=(8, 8, 2)) * 3
        first = nav.act()
        v, w = nav.controller().velocity(*first.waypoint)
        moved = plan_after_tick(first.samples[first.chosen], v, w, robot.dt)[1:]  # (T_a - 1, 2) m
        expected = np.vstack([moved, moved[-1:]]) / nav.scale  # waypoint units; the last is free
        samples = rng.normal(size=(8, 8, 2)) * 3
        samples[5], samples[2] = expected, expected + [0.0, 0.05 / nav.scale]
        policy.next_samples = np.delete(samples, 5, axis=0) if drop_exact else samples
        return nav.act().chosen

    assert second_choice(drop_exact=False) == 5
    assert second_choice(drop_exact=True) == 2


def test_consistent_choice_advances_the_plan_by_a_tick_not_a_waypoint():
    """With context frames 4 ticks apart (a policy stride of 4) the plan's waypoints are 4 ticks
    apart: one tick later the previous plan has advanced a quarter of a waypoint, so the sample
    that continues it is the one interpolated there, not the one shifted by a whole waypoint."""
    policy = _ScriptedPolicy()
    policy.stride = 4
    robot = RobotConfig(rate_hz=4.0)
    nav = Navigator(policy, robot, None, mode="explore", choose="consistent", seed=1)
    assert nav.step_s == pytest.approx(1.0) and nav.scale == pytest.approx(robot.max_v * 1.0)
    straight = np.c_[np.arange(1.0, 9.0), np.zeros(8)]  # one unit per waypoint, straight ahead
    policy.next_samples = np.stack([straight] * 8)
    nav.act()
    v = nav.controller().velocity(*(straight[robot.waypoint_index] * nav.scale))[0]
    advanced = straight - [v * robot.dt / nav.scale, 0.0]  # driven v * dt straight on
    quarter = np.c_[advanced[:, 0] + 0.25, advanced[:, 1]]
    whole = np.c_[advanced[:, 0] + 1.0, advanced[:, 1]]
    policy.next_samples = np.stack([whole, quarter] + [whole + [0, 0.5]] * 6)
    assert nav.act().chosen == 1


def test_medoid_choice_drives_the_middle_of_the_samples_and_skips_nan():
    policy = _ScriptedPolicy()
    nav = Navigator(policy, RobotConfig(), None, mode="explore", choose="medoid", seed=0)
    spread = np.stack([_arc(+1) * [1, s] for s in (-1.0, -0.4, 0.1, 0.5, 1.0)])  # lateral order
    policy.next_samples = spread
    assert nav.act().chosen == 2
    spread[2] = np.nan
    policy.next_samples = spread
    assert nav.act().chosen in (1, 3)


def test_mean_choice_drives_the_mean_of_the_samples_whatever_their_order():
    """"mean": the plan is the mean of the samples that hold no NaN, so shuffling them changes
    nothing; `chosen` is the sample nearest it. Unlike "first", the order of the draws never
    moves the command."""
    policy = _ScriptedPolicy()
    nav = Navigator(policy, RobotConfig(), None, mode="explore", choose="mean", seed=0)
    spread = np.stack([_arc(+1) * [1, s] for s in (-1.0, -0.2, 0.3, 0.9)])  # lateral order
    commands = []
    for order in ([0, 1, 2, 3], [3, 1, 0, 2]):
        policy.next_samples = spread[order]
        out = nav.act()
        np.testing.assert_allclose(out.waypoint, spread.mean(0)[2] * nav.scale, atol=1e-12)
        assert order[out.chosen] == 1  # lateral -0.2 is the nearest to the mean's 0.0
        commands.append(nav.controller().velocity(*out.waypoint))
    np.testing.assert_allclose(commands[0], commands[1], atol=1e-12)
    with_nan = spread.copy()
    with_nan[0] = np.nan
    policy.next_samples = with_nan
    out = nav.act()
    np.testing.assert_allclose(out.waypoint, spread[1:].mean(0)[2] * nav.scale, atol=1e-12)
    assert out.chosen != 0


def test_consistent_mean_keeps_the_side_and_averages_its_group():
    """Two samples bend left and two right; the mean of the chosen side's pair drives, never
    the mean of all four (which would go straight between them), and it keeps to its side."""
    from flownav_minimal.navigator import mode_mean

    left = np.stack([_arc(+1) * [1, 0.9], _arc(+1) * [1, 1.1]])
    samples = np.concatenate([left, -left * [-1, 1]])  # (4, T_a, 2): 0, 1 left; 2, 3 right
    np.testing.assert_allclose(mode_mean(samples, 1), left.mean(0))
    samples[0] = np.nan  # a NaN sample never counts
    np.testing.assert_allclose(mode_mean(samples, 1), left[1])
    for seed in range(4):
        signs = _sides_chosen("consistent_mean", seed=seed)
        assert len(set(signs)) == 1, seed
    policy = _ScriptedPolicy()
    nav = Navigator(policy, RobotConfig(), None, mode="explore", choose="consistent_mean", seed=0)
    policy.next_samples = np.concatenate([left, -left * [-1, 1]])
    out = nav.act()
    side = left if out.chosen < 2 else -left * [-1, 1]
    np.testing.assert_allclose(out.waypoint, side.mean(0)[RobotConfig().waypoint_index] * nav.scale)


def test_consistent_choice_is_random_first_after_reset_and_on_a_new_subgoal():
    """With no previous plan the consistent choice is the random one: the same seeded draws as
    choose="random". reset() (a new episode, a camera dropout) forgets the plan, and so does a
    change of subgoal."""
    policy = _ScriptedPolicy()
    topo = TopoMap([np.zeros((8, 8, 3), np.uint8) for _ in range(6)])
    nav = Navigator(policy, RobotConfig(), topo, mode="navigate", choose="consistent", seed=5)
    draws = np.random.default_rng(5)  # what the navigator's generator gives, in order
    policy.next_samples = np.stack([_arc(+1) * [1, s] for s in np.linspace(-1, 1, 8)])
    assert nav.act().chosen == int(draws.integers(8))  # first tick: random
    kept = [nav.act().chosen for _ in range(3)]  # same subgoal: the nearest, no draw
    assert len(set(kept)) == 1
    nav.reset()
    assert nav.act().chosen == int(draws.integers(8))  # after reset: random again
    nav.act()
    policy.at = 1  # the robot reaches node 1: subgoal 1 -> 2
    out = nav.act()
    assert out.subgoal == 2 and out.chosen == int(draws.integers(8))


def test_choose_is_validated(tiny_models):
    with pytest.raises(ValueError, match="choose='nearest'.*consistent"):
        Navigator(_ScriptedPolicy(), RobotConfig(), None, mode="explore", choose="nearest")


def test_guidance_reaches_the_policy_when_navigating_only():
    """Navigator(guidance=w) asks the policy for guided samples of the subgoal's context; an
    exploration tick (goal masked: nothing to guide by) and w = 1 call the plain sampler, so a
    policy without the argument still works; a bad weight is named."""
    calls = []

    class _Recording(_ScriptedPolicy):
        def sample(self, cond, num_samples, steps, generator=None, **guide):
            calls.append(guide)
            return super().sample(cond, num_samples, steps, generator)

    topo = TopoMap([np.zeros((8, 8, 3), np.uint8) for _ in range(6)])
    for mode, guidance in (("navigate", 3.0), ("navigate", 1.0), ("explore", 3.0)):
        policy = _Recording()
        policy.next_samples = np.stack([_arc(+1)] * 4)
        Navigator(policy, RobotConfig(), topo, mode=mode, guidance=guidance).act()
    assert calls == [{"guidance": 3.0}, {}, {}]
    for bad in (-0.5, math.nan, "2"):
        with pytest.raises(ValueError, match="guidance="):
            Navigator(_ScriptedPolicy(), RobotConfig(), topo, guidance=bad)
