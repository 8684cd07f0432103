"""TurtleBot 4 deployment without ROS: every safety rule of `RobotLoop` on a fake clock with fake
messages, the parameters, the topological-map recorder, the rclpy nodes on a fake rclpy, and a
dry run of a ROS 2 bag (written here with rosbags) through the real navigator.

The fake navigator below stands in for `Navigator` where a test needs to script what the
policy answers (a waypoint, NaN, an exception, "goal reached"); the bag dry run and the node
tests run the real tiny model.
"""

from __future__ import annotations

import array
import dataclasses
import importlib.util
import logging
import math
import signal
import sys
import threading
import types
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import yaml

from flownav_minimal.deploy import (
    LAUNCH_FILE,
    PARAMS_FILE,
    TWIST_MUX_FILE,
    DeployParams,
    InferenceWorker,
    RobotLoop,
    TickResult,
    TopomapRecorder,
    build_navigator,
    decode_image,
    load_model,
    safe_command,
)
from flownav_minimal.deploy import core
from flownav_minimal.deploy.params import load_topomap
from flownav_minimal.deploy.torch_backend import DeviceFlowNav
from flownav_minimal.model import save_checkpoint
from flownav_minimal.navigator import Navigator, NavOutput, PDController, RobotConfig, TopoMap
from flownav_minimal.policy import StreamingPolicy

from .conftest import build_model

ROBOT = RobotConfig(max_v=0.1, max_w=0.2, rate_hz=4.0)  # the deploy defaults; DT = 0.25 s
CONTEXT = 4  # T_o + 1 frames
FRAME = np.full((24, 32, 3), 120, dtype=np.uint8)


class FakeClock:
    def __init__(self, t: float = 100.0):
        self.t = t

    def __call__(self) -> float:
        return self.t


class FakeNavigator:
    """Ready after CONTEXT observed frames; act() answers from `script` (a waypoint, an
    exception to raise, or ("reached", waypoint)), then repeats `default`."""

    def __init__(self, script=(), default=(0.02, 0.01)):
        self.robot = ROBOT
        self.script = list(script)
        self.default = default
        self.observed = 0  # since the last reset
        self.acts = []  # frames observed since reset at each act() call
        self.resets = 0

    @property
    def ready(self) -> bool:
        return self.observed >= CONTEXT

    def observe(self, frame) -> None:
        self.observed += 1

    def reset(self) -> None:
        self.observed = 0
        self.resets += 1

    def act(self) -> NavOutput:
        self.acts.append(self.observed)
        answer = self.script.pop(0) if self.script else self.default
        if isinstance(answer, BaseException):
            raise answer
        reached = isinstance(answer, tuple) and answer and answer[0] == "reached"
        waypoint = np.asarray(answer[1] if reached else answer, dtype=np.float64)
        samples = np.zeros((8, 8, 2))
        samples[:, 2] = waypoint
        return NavOutput(waypoint, samples, 0, closest_node=3, subgoal=4, reached=bool(reached))


def make_loop(navigator=None, **kw) -> tuple[RobotLoop, FakeClock, FakeNavigator]:
    clock = FakeClock()
    navigator = navigator or FakeNavigator()
    return RobotLoop(navigator, clock=clock, **kw), clock, navigator


def step(loop: RobotLoop, clock: FakeClock, frame: bool = True, dt: float = 0.25, enable: bool = True):
    """Advance the clock by dt, hold the enable (unless enable=False), deliver a frame (unless
    frame=False), tick."""
    clock.t += dt
    if enable:
        loop.on_enable(True)
    if frame:
        loop.on_frame(FRAME)
    return loop.tick()


def fill(loop, clock) -> list:
    return [step(loop, clock) for _ in range(CONTEXT)]


def moving(loop, clock) -> TickResult:
    """Fill the context; the last tick drives."""
    result = fill(loop, clock)[-1]
    assert result.command.reason == core.OK and not result.command.is_zero
    return result


# ---------------------------------------------------------------------------------------------
# Safety rules of RobotLoop
# ---------------------------------------------------------------------------------------------


def test_zero_until_a_frame_arrives_and_the_context_is_full():
    loop, clock, nav = make_loop()
    loop.on_enable(True)
    assert loop.tick().command == core.Command.zero(core.NO_FRAME)
    results = fill(loop, clock)
    assert [r.command.reason for r in results] == [core.CONTEXT_FILLING] * 3 + [core.OK]
    assert all(r.command.is_zero for r in results[:3])
    # The first plan: waypoint (0.02, 0.01) m, DT 0.25 s -> v = 0.08, w = atan(0.5) / 0.25 -> clipped to 0.2
    assert (results[3].command.v, results[3].command.w) == pytest.approx((0.08, 0.2))
    assert results[3].fresh and results[3].frames_in_context == CONTEXT
    assert nav.acts == [CONTEXT]


def test_camera_timeout_stops_the_robot_after_half_a_second():
    loop, clock, nav = make_loop(plan_timeout_s=2.0)
    moving(loop, clock)
    clock.t += 0.5  # exactly 0.5 s since the last frame: not yet a timeout
    loop.on_enable(True)
    assert loop.tick().command.reason == core.HOLDING
    clock.t += 0.01
    result = loop.tick()
    assert result.command == core.Command.zero(core.CAMERA_TIMEOUT)
    assert nav.resets == 1 and not nav.ready  # the context was emptied
    clock.t += 0.2
    loop.on_enable(True)
    assert loop.tick().command.reason == core.CAMERA_TIMEOUT


def test_no_stale_plan_after_the_camera_comes_back(caplog):
    """A gap of 0.6 s: longer than the camera timeout, shorter than the PD controller's own 1 s
    waypoint timeout, so the controller alone would still drive on the plan made before the
    gap. The loop must wait for T_o + 1 new frames and a new plan made from them only."""
    nav = FakeNavigator(script=[(0.02, 0.0)], default=(0.01, -0.01))
    loop, clock, _ = make_loop(nav)
    before = fill(loop, clock)[-1]
    assert before.command.v == pytest.approx(0.08) and before.command.w == 0.0
    with caplog.at_level(logging.WARNING, logger="flownav_minimal.deploy"):
        clock.t += 0.6
        loop.on_enable(True)
        assert loop.tick().command.reason == core.CAMERA_TIMEOUT
    assert "context must refill" in caplog.text
    assert loop.controller.command(clock.t) != (0.0, 0.0)  # the controller alone would still drive
    back = [step(loop, clock, dt=0.05) for _ in range(CONTEXT)]
    assert [r.command.reason for r in back] == [core.CONTEXT_FILLING] * 3 + [core.OK]
    assert all(r.command.is_zero for r in back[:3])
    assert nav.acts == [CONTEXT, CONTEXT]  # the new plan saw exactly the 4 new frames
    assert back[3].command.v == pytest.approx(0.04) and back[3].command.w < 0  # the new waypoint


@pytest.mark.parametrize("where", ["act", "observe"])
def test_inference_error_gives_zero_and_the_loop_keeps_running(caplog, where):
    nav = FakeNavigator()
    loop, clock, _ = make_loop(nav)
    fill(loop, clock)
    if where == "act":
        nav.script = [RuntimeError("CUDA out of memory")]
    else:
        nav.observe = lambda frame: (_ for _ in ()).throw(RuntimeError("CUDA out of memory"))
    with caplog.at_level(logging.ERROR, logger="flownav_minimal.deploy"):
        result = step(loop, clock)
    assert result.command == core.Command.zero(core.INFERENCE_ERROR)
    assert "inference failed" in caplog.text and "CUDA out of memory" in caplog.text
    assert step(loop, clock, frame=False).command.is_zero  # no plan is held afterwards
    nav.__dict__.pop("observe", None)  # the failure was transient
    resumed = [step(loop, clock) for _ in range(CONTEXT)]
    assert [r.command.reason for r in resumed] == [core.CONTEXT_FILLING] * 3 + [core.OK]


@pytest.mark.parametrize("bad", [(math.nan, 0.0), (0.05, math.inf), (-math.inf, 0.0), (math.nan, math.nan)])
def test_non_finite_waypoint_gives_zero_and_the_old_plan_is_dropped(bad):
    nav = FakeNavigator(script=[(0.02, 0.0), bad])
    loop, clock, _ = make_loop(nav)
    assert not fill(loop, clock)[-1].command.is_zero
    result = step(loop, clock)
    assert result.command == core.Command.zero(core.NON_FINITE_WAYPOINT)
    held = step(loop, clock, frame=False)  # the previous (finite) waypoint must not come back
    assert held.command == core.Command.zero(core.NO_PLAN)
    assert step(loop, clock).command.reason == core.OK  # the next good plan drives again


ANY = st.floats(allow_nan=True, allow_infinity=True, width=64)


@settings(max_examples=200, deadline=None)
@given(dx=ANY, dy=ANY, max_v=st.floats(0.01, 2.0), max_w=st.floats(0.01, 3.0), rate=st.floats(0.5, 30.0))
def test_every_command_is_within_the_limits(dx, dy, max_v, max_w, rate):
    nav = FakeNavigator(default=(dx, dy))
    nav.robot = RobotConfig(max_v=max_v, max_w=max_w, rate_hz=rate)
    loop, clock, _ = make_loop(nav)
    for result in fill(loop, clock) + [step(loop, clock, frame=False)]:
        v, w = result.command.v, result.command.w
        assert math.isfinite(v) and math.isfinite(w)
        assert 0.0 <= v <= max_v and -max_w <= w <= max_w


@settings(max_examples=200, deadline=None)
@given(v=ANY, w=ANY)
def test_safe_command_clamps_whatever_it_gets(v, w):
    sv, sw = safe_command(v, w, ROBOT)
    assert 0.0 <= sv <= ROBOT.max_v and -ROBOT.max_w <= sw <= ROBOT.max_w
    if not (math.isfinite(v) and math.isfinite(w)):
        assert (sv, sw) == (0.0, 0.0)


def test_commands_are_clamped_even_when_the_controller_misbehaves():
    """Defence in depth: a controller that ignores the limits (or returns NaN) is clamped."""

    class Broken(PDController):
        def __init__(self, robot, answers):
            super().__init__(robot)
            self.answers = list(answers)

        def velocity(self, dx, dy):
            return self.answers.pop(0)

    loop, clock, _ = make_loop(controller=Broken(ROBOT, [(5.0, -9.0), (math.nan, 0.1), (-1.0, 0.0)]))
    results = fill(loop, clock)[3:] + [step(loop, clock), step(loop, clock)]
    assert [(r.command.v, r.command.w) for r in results] == [(0.1, -0.2), (0.0, 0.0), (0.0, 0.0)]


def test_goal_reached_stops_for_good_and_the_node_goes_quiet(caplog):
    """At the goal: zero_repeats zeros, then nothing is published ever again, so that the
    joystick (or twist_mux's next input) has the robot."""
    nav = FakeNavigator(script=[(0.02, 0.0), ("reached", (0.02, 0.0))])
    loop, clock, _ = make_loop(nav)
    assert fill(loop, clock)[-1].command.reason == core.OK
    with caplog.at_level(logging.INFO, logger="flownav_minimal.deploy"):
        result = step(loop, clock)
    assert result.command == core.Command.zero(core.GOAL_REACHED) and result.reached and result.publish
    assert "goal reached" in caplog.text
    later = [step(loop, clock) for _ in range(20)]
    assert all(r.command == core.Command.zero(core.GOAL_REACHED) and r.reached for r in later)
    assert [r.publish for r in later] == [True, True] + [False] * 18  # 3 zeros in all, then silence
    assert len(nav.acts) == 2  # no inference after the goal


def test_stopping_publishes_a_few_zeros_then_goes_quiet_until_motion_resumes():
    loop, clock, _ = make_loop()
    moving(loop, clock)
    stopped = [step(loop, clock, enable=False, dt=0.6) for _ in range(6)]
    assert all(r.command == core.Command.zero(core.NOT_ENABLED) for r in stopped)
    assert [r.publish for r in stopped] == [True] * 3 + [False] * 3
    resumed = step(loop, clock)
    assert resumed.command.reason == core.OK and resumed.publish


def test_shutdown_gives_zero_from_then_on():
    loop, clock, _ = make_loop()
    moving(loop, clock)
    assert loop.stop() == core.Command.zero(core.SHUTDOWN)
    assert step(loop, clock).command == core.Command.zero(core.SHUTDOWN)


def test_frames_that_are_not_images_are_dropped():
    loop, clock, _ = make_loop()
    loop.on_enable(True)
    assert not loop.on_frame(np.zeros((4, 4), dtype=np.uint8))
    assert not loop.on_frame(np.zeros((4, 4, 3), dtype=np.float32))
    assert loop.tick().command.reason == core.NO_FRAME


# -- the enable (dead-man) topic ------------------------------------------------------------------


def test_no_enable_no_motion():
    loop, clock, nav = make_loop()
    results = [step(loop, clock, enable=False) for _ in range(CONTEXT + 3)]
    assert all(r.command == core.Command.zero(core.NOT_ENABLED) for r in results)
    assert len(nav.acts) == 4  # inference ran; only the motion was refused


def test_the_enable_times_out_and_false_stops_at_once():
    loop, clock, _ = make_loop()
    moving(loop, clock)
    clock.t += 0.5
    loop.on_frame(FRAME)  # no enable message for 0.5 s: exactly the limit, still driving
    assert not loop.tick().command.is_zero
    clock.t += 0.01
    loop.on_frame(FRAME)
    assert loop.tick().command == core.Command.zero(core.NOT_ENABLED)
    assert step(loop, clock).command.reason == core.OK
    loop.on_enable(False)
    clock.t += 0.01
    assert loop.command().command == core.Command.zero(core.NOT_ENABLED)
    loop_off, clock_off, _ = make_loop(require_enable=False)
    assert [step(loop_off, clock_off, enable=False).command.reason for _ in range(4)][-1] == core.OK


# -- the robot's own sensors ----------------------------------------------------------------------


def test_a_hazard_latches_a_stop_until_the_operator_clears_it(caplog):
    loop, clock, _ = make_loop()
    moving(loop, clock)
    loop.on_hazards([0, 5])  # backup limit, object proximity: not a stop
    assert step(loop, clock).command.reason == core.OK
    with caplog.at_level(logging.WARNING, logger="flownav_minimal.deploy"):
        loop.on_hazards([1])  # bump
    assert "bump" in caplog.text
    later = [step(loop, clock) for _ in range(8)]  # the bumper released long ago: still latched
    assert all(r.command == core.Command.zero(core.HAZARD) for r in later)
    assert loop.clear() == ["hazard (bump)"]
    assert step(loop, clock).command.reason == core.OK
    for kind, name in ((2, "cliff"), (3, "wheel stall"), (4, "wheel drop")):
        loop.on_hazards([kind])
        assert step(loop, clock).command.reason == core.HAZARD
        assert loop.clear() == [f"hazard ({name})"]
        step(loop, clock)


def test_docked_means_no_motion():
    loop, clock, _ = make_loop()
    loop.on_dock(True)
    assert all(r.command == core.Command.zero(core.DOCKED) for r in fill(loop, clock) + fill(loop, clock))
    loop.on_dock(False)  # undocked
    assert step(loop, clock).command.reason == core.OK


def test_max_runtime_stops_for_good():
    loop, clock, _ = make_loop(max_runtime_s=2.0)
    moving(loop, clock)  # the first tick at t0 + 0.25 starts the runtime
    while clock.t < 100.0 + 0.25 + 2.0:
        assert step(loop, clock).command.reason == core.OK
    results = [step(loop, clock) for _ in range(5)]
    assert all(r.command == core.Command.zero(core.MAX_RUNTIME) for r in results)
    assert [r.publish for r in results] == [True] * 3 + [False] * 2


def test_no_odometry_progress_while_driving_forward_is_stuck():
    """Forward commands for 3 s while odometry moves 1 cm: stuck, latched; odometry that moves
    keeps it driving; turning in place (v = 0) never counts."""
    loop, clock, _ = make_loop()
    loop.on_odom(1.0, 2.0)
    moving(loop, clock)
    x = 1.0
    for _ in range(30):  # 7.5 s with progress: 5 cm per tick
        x += 0.05
        loop.on_odom(x, 2.0)
        assert step(loop, clock).command.reason == core.OK
    reasons = []
    for _ in range(16):  # pushing against a wall: 1 mm per tick
        x += 0.001
        loop.on_odom(x, 2.0)
        reasons.append(step(loop, clock).command.reason)
    assert reasons[:11] == [core.OK] * 11 and set(reasons[12:]) == {core.STUCK}
    assert loop.clear() == ["stuck (no progress for 3.0 s)"]
    assert step(loop, clock).command.reason == core.OK
    turning, clock_t, _ = make_loop(navigator=FakeNavigator(default=(0.0, 0.02)))
    assert all(step(turning, clock_t).command.reason != core.STUCK for _ in range(40))


def test_teleop_wins_arbitration():
    """A teleop Twist silences the loop (nothing published, not even zeros) for
    teleop_timeout_s; then the loop drives again on a new plan."""
    loop, clock, _ = make_loop()
    moving(loop, clock)
    loop.on_teleop(0.0, 0.0)  # a zero teleop message (an idle joystick) does not take over
    assert step(loop, clock).publish
    loop.on_teleop(0.2, 0.0)
    during = step(loop, clock)
    assert during.command.reason == core.TELEOP and not during.publish
    clock.t += 0.25
    loop.on_teleop(0.0, 0.3)
    assert not step(loop, clock, dt=0.0001).publish
    after = step(loop, clock, dt=0.5)
    assert after.command.reason == core.OK and after.publish


def test_the_twist_mux_file_puts_teleop_above_this_node():
    mux = yaml.safe_load(TWIST_MUX_FILE.read_text())["twist_mux"]["ros__parameters"]
    topics = {entry["topic"]: entry for entry in mux["topics"].values()}
    defaults = DeployParams()
    ours, teleop = topics[defaults.cmd_vel_topic], topics[defaults.teleop_topic]
    assert teleop["priority"] > ours["priority"]
    assert ours["timeout"] <= 2 * defaults.camera_timeout_s  # the mux drops a silent input soon
    assert not any(t.startswith("/") for t in topics)  # relative: works in a namespace


# -- the clock and the watchdog -------------------------------------------------------------------


@pytest.mark.parametrize("fault", ["frozen", "backward", "nan"])
def test_a_broken_clock_never_keeps_an_old_plan_driving(fault):
    loop, clock, _ = make_loop()
    moving(loop, clock)
    bad = {"frozen": clock.t, "backward": clock.t - 5.0, "nan": math.nan}[fault]
    loop.on_enable(True, bad)
    results = [loop.command(bad) for _ in range(400)]
    assert all(r.command == core.Command.zero(core.CLOCK_FAULT) for r in results)
    clock.t += 0.25  # the clock works again: the old plan is gone, a new frame plans anew
    loop.on_enable(True)
    assert loop.command().command.reason in (core.NO_PLAN, core.CAMERA_TIMEOUT)
    assert step(loop, clock).command.reason == core.OK


def test_the_watchdog_zeros_the_command_when_inference_hangs():
    """Inference in its own thread hangs inside act(); the command timer keeps its rate and
    publishes zero once the newest plan is older than plan_timeout_s (0.75 s)."""
    release = threading.Event()
    entered = threading.Event()

    class Hanging(FakeNavigator):
        def act(self):
            if len(self.acts) >= 1:
                entered.set()
                release.wait()
            return super().act()

    nav = Hanging()
    loop, clock, _ = make_loop(nav)
    worker = InferenceWorker(loop).start()
    try:
        reasons = []
        for i in range(12):
            clock.t += 0.25
            loop.on_enable(True)
            assert worker.submit(FRAME, clock.t)
            if i < CONTEXT:
                worker.wait_idle(10.0)
            else:
                assert entered.wait(10.0)  # the worker is stuck in act()
            reasons.append(loop.command().command.reason)
        assert reasons[3] == core.OK  # the one plan made before the hang
        # 0.25, 0.5, 0.75 s after its frame: held; later: the watchdog
        assert reasons[4:6] == [core.HOLDING] * 2 and set(reasons[7:]) == {core.STALE_PLAN}
        assert loop.command(clock.t + 1).command.is_zero
    finally:
        release.set()
        worker.stop(10.0)
    assert not worker.thread.is_alive()


# ---------------------------------------------------------------------------------------------
# The real navigator behind the loop
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory) -> Path:
    model = build_model("tiny", objective="cfm", use_depth=True)
    return save_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.safetensors", model)


def frames(n: int, seed: int = 0, size=(36, 48)) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 255, (*size, 3), dtype=np.uint8) for _ in range(n)]


def test_a_one_node_map_is_reached_at_once_with_the_real_navigator(tiny_models):
    model = tiny_models[("cfm", True)]
    nav = Navigator(StreamingPolicy(model), ROBOT, TopoMap(frames(1)), mode="navigate")
    loop = RobotLoop(nav, clock=FakeClock())
    results = []
    for i, frame in enumerate(frames(6, seed=1)):
        loop.on_enable(True, 100.0 + 0.25 * i)
        loop.on_frame(frame, 100.0 + 0.25 * i)
        results.append(loop.tick(100.0 + 0.25 * i))
    assert [r.command.reason for r in results] == [core.CONTEXT_FILLING] * 3 + [core.GOAL_REACHED] * 3
    assert all(r.command.is_zero for r in results) and results[-1].closest_node == 0


def test_build_navigator_from_parameters(tiny_checkpoint, tmp_path):
    TopoMap(frames(5)).save(tmp_path / "map")
    params = DeployParams(checkpoint=str(tiny_checkpoint), topomap=str(tmp_path / "map"), goal_node=2,
                          jit=False, steps=3, num_samples=4)
    nav = build_navigator(params, "navigate")
    assert len(nav.topomap) == 3 and nav.steps == 3 and nav.num_samples == 4
    assert nav.robot.max_v == 0.1 and nav.robot.rate_hz == 4.0
    assert build_navigator(params, "explore").topomap is None
    with pytest.raises(ValueError, match="goal_node"):
        load_topomap(tmp_path / "map", goal_node=5)
    with pytest.raises(ValueError, match="checkpoint is empty"):
        load_model("")


def test_device_wrapper_computes_what_the_model_computes(tiny_models):
    model = tiny_models[("ddpm", True)]
    wrapped = DeviceFlowNav(model, "cpu")
    outs = []
    for m in (model, wrapped):
        nav = Navigator(StreamingPolicy(m), ROBOT, TopoMap(frames(4)), mode="navigate", seed=5)
        for frame in frames(4, seed=2):
            nav.observe(frame)
        outs.append(nav.act())
    np.testing.assert_allclose(outs[0].samples, outs[1].samples, atol=1e-6)
    np.testing.assert_allclose(outs[0].distances, outs[1].distances, atol=1e-6)


# ---------------------------------------------------------------------------------------------
# Messages, parameters, the map recorder, the launch file
# ---------------------------------------------------------------------------------------------

RGB = np.random.default_rng(3).integers(0, 255, (5, 7, 3), dtype=np.uint8)


def image_msg(encoding: str, pad: int = 0, container=bytes):
    pixels = {"rgb8": RGB, "bgr8": RGB[..., ::-1], "mono8": RGB[..., :1],
              "rgba8": np.dstack([RGB, np.full(RGB.shape[:2], 255, np.uint8)])}[encoding]
    rows = np.ascontiguousarray(pixels).reshape(RGB.shape[0], -1)
    rows = np.hstack([rows, np.zeros((rows.shape[0], pad), np.uint8)])  # row padding (step > width * channels)
    return SimpleNamespace(encoding=encoding, height=RGB.shape[0], width=RGB.shape[1], step=rows.shape[1],
                           data=container("B", rows.tobytes()) if container is array.array else rows.tobytes())


@pytest.mark.parametrize("container", [bytes, array.array])
@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8"])
def test_decode_raw_images(encoding, container):
    np.testing.assert_array_equal(decode_image(image_msg(encoding, pad=3, container=container)), RGB)


def test_decode_mono_compressed_and_bad_images():
    mono = decode_image(image_msg("mono8"))
    assert mono.shape == RGB.shape and np.array_equal(mono[..., 0], RGB[..., 0])
    ok, png = cv2.imencode(".png", cv2.cvtColor(RGB, cv2.COLOR_RGB2BGR))
    compressed = SimpleNamespace(format="png", data=array.array("B", png.tobytes()))  # as rclpy gives it
    np.testing.assert_array_equal(decode_image(compressed), RGB)
    with pytest.raises(ValueError, match="unsupported image encoding"):
        decode_image(SimpleNamespace(encoding="yuv422", height=1, width=1, step=2, data=b"\0\0"))
    with pytest.raises(ValueError, match="cannot decode"):
        decode_image(SimpleNamespace(format="jpeg", data=b"not a jpeg"))


@pytest.mark.parametrize("node", ["create_topomap", "navigate", "explore"])
def test_the_shipped_parameter_file(node):
    params = DeployParams.from_yaml(PARAMS_FILE, node)
    defaults = DeployParams()
    assert params.image_topic == "oakd/rgb/preview/image_raw" == defaults.image_topic
    assert params.cmd_vel_topic == "cmd_vel_flownav" and params.qos == "sensor_data" and not params.compressed
    assert params == dataclasses.replace(defaults, topomap=params.topomap)  # the file states the defaults
    topics = [getattr(params, f.name) for f in dataclasses.fields(params) if f.name.endswith(("_topic", "_service"))]
    assert len(topics) == 8 and all(t and not t.startswith("/") for t in topics)  # relative: namespaces work


def test_parameter_sections_coercion_and_validation(tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text("/**:\n  ros__parameters:\n    max_v: 1\n    steps: 5.0\n"
                    "navigate:\n  ros__parameters:\n    max_v: 0.3\n"
                    "    image_topic: /oakd/rgb/preview/image_raw/compressed\n")
    nav, explore = DeployParams.from_yaml(path, "navigate"), DeployParams.from_yaml(path, "explore")
    assert nav.max_v == 0.3 and explore.max_v == 1.0 and isinstance(explore.max_v, float)
    assert explore.steps == 5 and nav.compressed and not explore.compressed
    assert DeployParams(image_type="compressed").compressed
    with pytest.raises(ValueError, match="unknown parameter.*max_speed"):
        DeployParams.from_dict({"max_speed": 1.0})
    for bad in ({"max_v": 0.0}, {"max_w": float("nan")}, {"steps": 0}, {"qos": "fast"},
                {"steps": 2.5}, {"jit": "yes"}, {"image_type": "raw"}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            DeployParams(**bad)


def test_topomap_recorder_writes_a_map_that_topomap_load_reads(tmp_path):
    recorder = TopomapRecorder(tmp_path / "map", dt=1.0, meta={"image_topic": "/cam"})
    images = frames(36, seed=4)
    saved = [recorder.on_frame(img, 50.0 + 0.1 * i) for i, img in enumerate(images)]  # 10 Hz, 3.5 s
    assert [i for i, s in enumerate(saved) if s is not None] == [0, 10, 20, 30]
    topo = TopoMap.load(recorder.finish())
    assert len(topo) == 4 and topo.dt == 1.0 and topo.meta == {"image_topic": "/cam"}
    assert all(np.array_equal(a, images[i]) for a, i in zip(topo.images, [0, 10, 20, 30]))  # lossless
    with pytest.raises(FileExistsError):
        TopomapRecorder(tmp_path / "map")
    assert len(TopoMap.load(tmp_path / "map")) == 4  # a refused recorder changed nothing
    TopomapRecorder(tmp_path / "map", overwrite=True).on_frame(images[0], 0.0)
    assert len(TopoMap.load(tmp_path / "map")) == 1


def test_launch_file_builds_the_node_command_without_ros():
    spec = importlib.util.spec_from_file_location("flownav_launch", LAUNCH_FILE)
    launch = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(launch)  # imports nothing from ROS at module level
    assert Path(launch.DEFAULT_PARAMS) == PARAMS_FILE
    cmd = launch.node_command("navigate", "p.yaml", "/venv/bin/python", checkpoint="ck", topomap="")
    assert cmd == ["/venv/bin/python", "-m", "flownav_minimal.deploy", "navigate", "--ros-args",
                   "-r", "__node:=navigate", "--params-file", "p.yaml", "-p", "checkpoint:=ck"]
    with pytest.raises(ValueError, match="mode"):
        launch.node_command("drive", "p.yaml", "python")


def test_ros_nodes_import_without_rclpy_and_say_what_is_missing(monkeypatch):
    monkeypatch.setitem(sys.modules, "rclpy", None)  # `import rclpy` now fails as if not installed
    from flownav_minimal.deploy import ros_nodes

    importlib.reload(ros_nodes)
    for entry in (ros_nodes.navigate_main, ros_nodes.explore_main, ros_nodes.create_topomap_main):
        with pytest.raises(ImportError, match="source /opt/ros/humble/setup.bash"):
            entry([])


# ---------------------------------------------------------------------------------------------
# The rclpy nodes on a fake rclpy
# ---------------------------------------------------------------------------------------------


class Msg:
    """A ROS message stand-in: keyword fields; nested fields appear when first read."""

    _lists: tuple = ()

    def __init__(self, **fields):
        for name in self._lists:
            setattr(self, name, [])
        self.__dict__.update(fields)

    def __getattr__(self, name):
        if name.startswith("_"):
            raise AttributeError(name)
        child = Msg()
        object.__setattr__(self, name, child)
        return child


class FakeRos:
    """Installs fake rclpy and message modules; records what the node publishes."""

    def __init__(self, monkeypatch, params: dict, script):
        self.params, self.script = params, script
        self.time = 1000.0
        self.published: dict[str, list] = {}
        self.subscriptions: dict[str, tuple] = {}
        self.services: dict = {}
        self.node = None
        self.timers: list = []
        self.logs: list[tuple[str, str]] = []
        self.init_kwargs: dict = {}
        self.handled: list = []  # (signal, handler) as installed
        self.shut_down = False
        ros = self

        class Node:
            def __init__(self, name):
                self._name, self._params = name, {}

            def declare_parameter(self, name, value, descriptor=None):
                assert descriptor.dynamic_typing
                self._params[name] = ros.params.get(name, value)

            def get_parameter(self, name):
                return SimpleNamespace(value=self._params[name])

            def get_name(self):
                return self._name

            def create_publisher(self, msgtype, topic, qos):
                messages = ros.published.setdefault(topic, [])
                return SimpleNamespace(publish=messages.append)

            def create_subscription(self, msgtype, topic, callback, qos):
                ros.subscriptions[topic] = (msgtype.__name__, callback, qos)

            def create_service(self, srvtype, name, callback):
                ros.services[name] = callback

            def create_timer(self, period, callback):
                ros.timers.append((period, callback))

            def get_logger(self):
                def logger(level):
                    return lambda message, **kw: ros.logs.append((level, message))

                return SimpleNamespace(info=logger("info"), warning=logger("warning"), error=logger("error"))

            def get_clock(self):
                t = ros.time
                return SimpleNamespace(now=lambda: SimpleNamespace(nanoseconds=int(t * 1e9), to_msg=lambda: Msg(sec=int(t))))

            def destroy_node(self):
                ros.destroyed = True

        def module(name, **attrs):
            mod = types.ModuleType(name)
            mod.__dict__.update(attrs)
            monkeypatch.setitem(sys.modules, name, mod)
            return mod

        def msgs(*names, **special):
            out = {n: type(n, (Msg,), {}) for n in names}
            out.update(special)
            return out

        def spin(node):
            self.node = node
            self.script(self, node)

        module("rclpy", init=self._init, spin=spin,
               try_shutdown=lambda: setattr(self, "shut_down", True))
        module("rclpy.logging", get_logger=lambda name: SimpleNamespace(
            **{level: (lambda lv: lambda message, **kw: ros.logs.append((lv, message)))(level)
               for level in ("info", "warning", "error")}))
        module("rclpy.executors", ExternalShutdownException=type("ExternalShutdownException", (Exception,), {}))
        module("rclpy.signals", SignalHandlerOptions=SimpleNamespace(NO="NO", ALL="ALL"))
        module("rclpy.node", Node=Node)
        module("rclpy.duration", Duration=lambda seconds: SimpleNamespace(to_msg=lambda: Msg(sec=seconds)))
        module("rclpy.qos", qos_profile_sensor_data="SENSOR_DATA", QoSProfile=lambda **kw: kw,
               DurabilityPolicy=SimpleNamespace(TRANSIENT_LOCAL="TRANSIENT_LOCAL"),
               HistoryPolicy=SimpleNamespace(KEEP_LAST="KEEP_LAST"),
               ReliabilityPolicy=SimpleNamespace(RELIABLE="RELIABLE"))
        module("rcl_interfaces")
        module("rcl_interfaces.msg", ParameterDescriptor=lambda **kw: SimpleNamespace(**kw))
        for pkg, names in {"geometry_msgs": ("Twist", "Point", "PointStamped", "PoseStamped"),
                           "std_msgs": ("Bool", "Int32", "String", "Header"),
                           "sensor_msgs": ("Image", "CompressedImage")}.items():
            module(pkg)
            module(pkg + ".msg", **msgs(*names))
        module("nav_msgs")
        module("nav_msgs.msg", Path=type("Path", (Msg,), {"_lists": ("poses",)}), Odometry=type("Odometry", (Msg,), {}))
        module("std_srvs")
        module("std_srvs.srv", Trigger=type("Trigger", (Msg,), {}))
        module("irobot_create_msgs")
        module("irobot_create_msgs.msg", **msgs("DockStatus", "HazardDetectionVector"))
        module("visualization_msgs")
        module("visualization_msgs.msg",
               Marker=type("Marker", (Msg,), {"LINE_STRIP": 4, "ADD": 0, "_lists": ("points",)}),
               MarkerArray=type("MarkerArray", (Msg,), {"_lists": ("markers",)}))
        from flownav_minimal.deploy import ros_nodes

        monkeypatch.setattr(ros_nodes, "_CLASSES", None)
        monkeypatch.setattr(ros_nodes, "monotonic", lambda: self.time)
        monkeypatch.setattr(ros_nodes.signal, "signal", lambda sig, handler: self.handled.append((sig, handler)))
        self.ros_nodes = ros_nodes

    def _init(self, **kwargs):
        self.init_kwargs = kwargs

    # what a spin script uses
    def camera(self, msg) -> None:
        topic = next(t for t in self.subscriptions if t.startswith("oakd/"))
        self.send(topic, msg)
        worker = getattr(self.node, "worker", None)
        if worker is not None:
            assert worker.wait_idle(60.0)  # the inference thread handled the frame

    def send(self, topic: str, msg) -> None:
        self.subscriptions[topic][1](msg)

    def tick(self, dt: float = 0.25, enable: bool = True) -> None:
        """Advance the (monotonic) clock by dt and run the timers; hold the enable."""
        self.time += dt
        if enable and "flownav/enable" in self.subscriptions:
            self.send("flownav/enable", Msg(data=True))
        for _, callback in self.timers:
            callback()

    def twists(self) -> list[tuple[float, float]]:
        return [(m.linear.x, m.angular.z) for m in self.published["cmd_vel_flownav"]]


def jpeg_msg(frame: np.ndarray):
    return SimpleNamespace(format="jpeg", data=array.array("B", jpeg(frame).tobytes()))


def test_navigate_node_publishes_and_stops_on_ctrl_c(monkeypatch, tiny_checkpoint, tmp_path):
    TopoMap(frames(6)).save(tmp_path / "map")
    camera = frames(8, seed=7)

    def script(ros, node):
        for frame in camera:
            ros.camera(jpeg_msg(frame))
            ros.tick()
        raise KeyboardInterrupt  # Ctrl-C

    ros = FakeRos(monkeypatch, {"checkpoint": str(tiny_checkpoint), "topomap": str(tmp_path / "map"),
                                "jit": False, "max_v": 1.0, "max_w": 1.5,
                                "image_topic": "oakd/rgb/preview/image_raw/compressed"}, script)
    assert ros.ros_nodes.navigate_main(["navigate"]) == 0
    assert ros.init_kwargs["signal_handler_options"] == "NO"  # Ctrl-C reaches our finally block
    # SIGTERM was Ctrl-C while spinning; both are ignored while the zeros go out
    assert ros.handled[0] == (signal.SIGTERM, ros.ros_nodes._interrupt)
    with pytest.raises(KeyboardInterrupt):
        ros.handled[0][1](signal.SIGTERM, None)
    assert ros.handled[1:] == [(signal.SIGINT, signal.SIG_IGN), (signal.SIGTERM, signal.SIG_IGN)]
    msgtype, _, qos = ros.subscriptions["oakd/rgb/preview/image_raw/compressed"]
    assert msgtype == "CompressedImage" and qos == "SENSOR_DATA"
    subscribed = {topic: entry[0] for topic, entry in ros.subscriptions.items()}
    assert subscribed == {"oakd/rgb/preview/image_raw/compressed": "CompressedImage", "flownav/enable": "Bool",
                          "cmd_vel_teleop": "Twist", "odom": "Odometry",
                          "hazard_detection": "HazardDetectionVector", "dock_status": "DockStatus"}
    assert ros.subscriptions["hazard_detection"][2] == "SENSOR_DATA" and set(ros.services) == {"flownav/clear"}
    status = [m.data for m in ros.published["~/status"]]
    assert status[:3] == [core.CONTEXT_FILLING] * 3 and set(status[3:]) <= {core.OK, core.HOLDING, core.GOAL_REACHED}
    twists = ros.twists()
    # one zero before the model loads, the three filling ticks, the motion, three zeros at Ctrl-C
    driven = sum(s in (core.OK, core.HOLDING) for s in status)
    assert driven >= 1 and twists[:4] == [(0.0, 0.0)] * 4 and twists[-3:] == [(0.0, 0.0)] * 3
    assert len(twists) == 4 + driven + 3 * (core.GOAL_REACHED in status) + 3
    assert all(0.0 <= v <= 1.0 and -1.5 <= w <= 1.5 for v, w in twists)
    plans = len(ros.published["~/samples"])
    assert plans == len(ros.published["~/path"]) == len(ros.published["~/waypoint"]) >= 1
    markers = ros.published["~/samples"][0].markers
    assert len(markers) == 8 and all(len(m.points) == 9 for m in markers)  # origin + T_a waypoints
    assert markers[0].header.frame_id == "base_link" and markers[0].scale.x > markers[1].scale.x  # chosen
    assert len(ros.published["~/path"][0].poses) == 8
    assert all(0 <= m.data < 6 for m in ros.published["~/closest_node"])
    assert len(ros.published["~/reached_goal"]) == len(camera)
    assert ros.shut_down and ros.destroyed and not ros.node.worker.thread.is_alive()


def test_explore_node_safety_inputs_and_the_clear_service(monkeypatch, tiny_checkpoint):
    """Through the node's subscriptions: no enable -> zeros then silence; a bump latches a
    stop that the clear service lifts; docked -> zero; a teleop Twist -> nothing published."""
    log = []

    def script(ros, node):
        camera = iter(frames(40, seed=8))

        def run(n, reason, enable=True):
            for _ in range(n):
                frame = next(camera)
                ros.camera(SimpleNamespace(encoding="rgb8", height=frame.shape[0], width=frame.shape[1],
                                           step=frame.shape[1] * 3, data=array.array("B", frame.tobytes())))
                before = len(ros.published["cmd_vel_flownav"])
                ros.tick(enable=enable)
                log.append((reason, ros.published["~/status"][-1].data,
                            len(ros.published["cmd_vel_flownav"]) - before))

        run(6, "no enable", enable=False)
        run(5, "enabled")
        ros.send("hazard_detection", Msg(detections=[Msg(type=1)]))  # bump
        run(5, "bump")
        response = ros.services["flownav/clear"](Msg(), Msg())
        assert response.success and response.message == "cleared hazard (bump)"
        run(2, "cleared")
        ros.send("dock_status", Msg(is_docked=True))
        run(2, "docked")
        ros.send("dock_status", Msg(is_docked=False))
        ros.send("cmd_vel_teleop", Msg(linear=Msg(x=0.2), angular=Msg(z=0.0)))
        run(1, "teleop", enable=True)
        ros.tick(0.6)  # the camera went quiet
        raise RuntimeError("executor failure")

    ros = FakeRos(monkeypatch, {"checkpoint": str(tiny_checkpoint), "jit": False, "max_v": 1.0, "max_w": 1.5},
                  script)
    assert ros.ros_nodes.explore_main(["explore"]) == 1
    assert ros.subscriptions["oakd/rgb/preview/image_raw"][0] == "Image"
    by = {}
    for reason, status, published in log:
        by.setdefault(reason, []).append((status, published))
    assert [s for s, _ in by["no enable"]] == [core.NOT_ENABLED] * 6
    assert [p for _, p in by["no enable"]] == [1, 1, 1, 0, 0, 0]  # three zeros, then quiet
    assert [s for s, _ in by["enabled"]][-1] == core.OK
    assert {s for s, _ in by["bump"]} == {core.HAZARD}
    assert by["cleared"][-1][0] == core.OK
    assert {s for s, _ in by["docked"]} == {core.DOCKED}
    assert by["teleop"] == [(core.TELEOP, 0)]
    assert ros.published["~/status"][-1].data == core.CAMERA_TIMEOUT
    assert any(level == "warning" and "no camera frame" in message for level, message in ros.logs)
    assert ros.twists()[-3:] == [(0.0, 0.0)] * 3  # shutdown
    assert "~/closest_node" in ros.published and not ros.published["~/closest_node"]  # explore: no map


def test_create_topomap_node_saves_nodes_every_dt(monkeypatch, tmp_path):
    camera = frames(25, seed=9)

    def script(ros, node):
        for frame in camera:  # 10 Hz for 2.5 s
            ros.time += 0.1
            ros.camera(SimpleNamespace(encoding="rgb8", height=frame.shape[0], width=frame.shape[1],
                                       step=frame.shape[1] * 3, data=frame.tobytes()))
        raise KeyboardInterrupt

    ros = FakeRos(monkeypatch, {"topomap": str(tmp_path / "route"), "topomap_dt": 1.0}, script)
    assert ros.ros_nodes.create_topomap_main(["create_topomap"]) == 0
    topo = TopoMap.load(tmp_path / "route")
    assert len(topo) == 3 and all(np.array_equal(a, camera[i]) for a, i in zip(topo.images, [0, 10, 20]))
    assert "/cmd_vel" not in ros.published  # the robot is teleoperated: never commanded here
    assert any("saved 3 nodes" in message for _, message in ros.logs)


# ---------------------------------------------------------------------------------------------
# Dry run: a ROS 2 bag through the navigator offline
# ---------------------------------------------------------------------------------------------

BAG_T0 = 1_700_000_000 * 10**9
GAP = (1.9, 2.8)  # the last frame before the gap, the first after it (s)


def write_camera_bag(path: Path, images: list[np.ndarray], times_s: list[float], topic: str) -> None:
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    types_ = get_typestore(Stores.ROS2_HUMBLE)
    msgtype = "sensor_msgs/msg/CompressedImage"
    with Writer(path, version=9, storage_plugin=StoragePlugin.SQLITE3) as writer:
        conn = writer.add_connection(topic, msgtype, typestore=types_)
        for image, t in zip(images, times_s):
            ns = BAG_T0 + round(t * 1e9)
            stamp = types_.types["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
            header = types_.types["std_msgs/msg/Header"](stamp=stamp, frame_id="oakd_rgb_camera_optical_frame")
            msg = types_.types[msgtype](header=header, format="jpeg", data=jpeg(image))
            writer.write(conn, ns, types_.serialize_cdr(msg, msgtype))


def jpeg(image: np.ndarray) -> np.ndarray:
    ok, data = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    assert ok
    return data.ravel()


def test_dry_run_of_a_bag_with_a_camera_gap(tiny_checkpoint, tmp_path, capsys):
    """A 10 Hz camera for 5 s with no frames between 1.9 s and 2.8 s, replayed through the
    real navigator (tiny model) at 4 Hz on the bag's clock. Known in advance, tick by tick:

        0.00-0.50  context filling (1, 2, 3 frames)     zero
        0.75-2.00  plans                                 ok
        2.25       last frame 0.35 s old: holds the plan  holding
        2.50-2.75  last frame > 0.5 s old                zero, context emptied
        3.00-3.50  refilling with frames after the gap   zero
        3.75-5.00  plans again                           ok

    and the first command equals what a fresh navigator and PD controller compute on the four
    frames the loop had seen."""
    topic = "/oakd/rgb/preview/image_raw/compressed"
    times = [round(0.1 * k, 1) for k in range(51) if not GAP[0] + 1e-9 < 0.1 * k < GAP[1] - 1e-9]
    images = frames(len(times), seed=11, size=(48, 64))
    write_camera_bag(tmp_path / "bag", images, times, topic)

    from flownav_minimal.deploy.replay import replay_bag

    params = DeployParams(checkpoint=str(tiny_checkpoint), jit=False, image_topic=topic, max_v=0.3, max_w=0.6)
    loop = RobotLoop(build_navigator(params, "explore"), camera_timeout_s=params.camera_timeout_s)
    ticks = replay_bag(tmp_path / "bag", loop, topic, params.rate_hz)
    assert [t.time_s for t in ticks] == [0.25 * k for k in range(21)]
    F, T = core.CONTEXT_FILLING, core.CAMERA_TIMEOUT
    expected = [F] * 3 + [core.OK] * 6 + [core.HOLDING] + [T] * 2 + [F] * 3 + [core.OK] * 6
    reasons = [t.result.command.reason for t in ticks]
    assert reasons == expected
    for t in ticks:
        c = t.result.command
        assert math.isfinite(c.v) and math.isfinite(c.w)
        assert 0.0 <= c.v <= 0.3 and -0.6 <= c.w <= 0.6
        if c.reason in (F, T):
            assert c.is_zero
    assert any(not t.result.command.is_zero for t in ticks)

    # The first command, recomputed: the newest frame at each of the ticks 0, 0.25, 0.5, 0.75 s.
    fresh = build_navigator(params, "explore")
    for t in (0.0, 0.2, 0.5, 0.7):
        fresh.observe(decode_image(SimpleNamespace(format="jpeg", data=jpeg(images[times.index(t)]))))
    waypoint = fresh.act().waypoint
    first = ticks[3].result
    np.testing.assert_allclose(first.waypoint, waypoint, atol=1e-6)
    v, w = PDController(params.robot()).velocity(*waypoint)
    assert (first.command.v, first.command.w) == pytest.approx((v, w))

    # The same through the command line.
    from flownav_minimal.deploy.__main__ import main

    assert main(["dry-run", str(tmp_path / "bag"), "--mode", "explore", "--checkpoint", str(tiny_checkpoint),
                 "-p", "jit:=false", "-p", f"image_topic:={topic}", "-p", "max_v:=0.3", "-p", "max_w:=0.6"]) == 0
    rows = capsys.readouterr().out.strip().splitlines()
    assert rows[0] == "time_s,v,w,reason,closest_node,reached,published" and len(rows) == 1 + len(ticks)
    assert [row.split(",")[3] for row in rows[1:]] == reasons
