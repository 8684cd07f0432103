"""The robot's control loop without ROS or torch: every safety rule of `RobotLoop` on a fake
clock with a scripted navigator, the inference thread and its watchdog, the camera messages,
the parameter and twist_mux files, the map recorder and the launch file. The robot's
Python 3.10 venv runs this folder (.ci/run), without torch.
"""

from __future__ import annotations

import array
import dataclasses
import importlib.util
import logging
import math
import sys
import threading
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from flownav_minimal.deploy import (
    LAUNCH_FILE,
    PARAMS_FILE,
    TWIST_MUX_FILE,
    DeployParams,
    InferenceWorker,
    TopomapRecorder,
    core,
    decode_image,
    safe_command,
)
from flownav_minimal.navigator import PDController, RobotConfig, TopoMap

from .fakes import (
    CONTEXT,
    FRAME,
    ROBOT,
    FakeNavigator,
    fill,
    frames,
    make_loop,
    moving,
    step,
)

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


def test_smoothing_ramps_the_command_and_a_safety_stop_is_immediate():
    navigator = FakeNavigator(default=(0.02, 0.01))
    navigator.robot = dataclasses.replace(ROBOT, smoothing_s=0.5)
    loop, clock, _ = make_loop(navigator)
    ticks = [step(loop, clock) for _ in range(CONTEXT + 8)][CONTEXT - 1:]
    assert ticks[0].command.is_zero and ticks[0].command.reason == core.OK  # from rest
    target = PDController(ROBOT).velocity(0.02, 0.01)
    v = [t.command.v for t in ticks]
    assert all(0 <= a < b < target[0] for a, b in zip(v, v[1:]))  # rising towards the plan's
    assert v[-1] == pytest.approx(target[0] * (1 - math.exp(-8 * 0.25 / 0.5)))
    loop.on_hazards([1])  # bump: zero at once, not a ramp down
    assert step(loop, clock).command == core.Command.zero(core.HAZARD)
    loop.clear()
    assert step(loop, clock).command.is_zero  # after the stop, from rest again
