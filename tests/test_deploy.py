"""TurtleBot 4 deployment with the real (tiny) model, without ROS: the navigator behind the loop,
the rclpy nodes on a fake rclpy, and a dry run of a ROS 2 bag (written here with rosbags).
The safety rules themselves are tested with a scripted navigator in tests/robot/test_loop.py.
"""

from __future__ import annotations

import array
import math
import signal
import sys
import types
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from flownav_minimal.deploy import (
    DeployParams,
    RobotLoop,
    build_navigator,
    core,
    decode_image,
    load_model,
)
from flownav_minimal.deploy.params import load_topomap
from flownav_minimal.deploy.torch_backend import DeviceFlowNav
from flownav_minimal.navigator import Navigator, TopoMap
from flownav_minimal.policy import StreamingPolicy
from flownav_minimal.weights import save_checkpoint

from .conftest import build_model
from .robot.fakes import ROBOT, FakeClock, frames, jpeg, write_camera_bag

# ---------------------------------------------------------------------------------------------
# The real navigator behind the loop
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory) -> Path:
    model = build_model("tiny", objective="cfm", use_depth=True)
    return save_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.safetensors", model)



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


def test_the_sample_choice_is_a_parameter(tiny_checkpoint):
    """choose: "consistent" by default, upstream's "first" one parameter away (in the
    parameter file too); anything else is refused by name. The controller likewise: "arc" by
    default, upstream's "pd" one parameter away."""
    assert DeployParams().choose == "consistent" and DeployParams().controller == "arc"
    nav = build_navigator(DeployParams(checkpoint=str(tiny_checkpoint), jit=False, choose="first",
                                       controller="pd"), "explore")
    assert nav.choose == "first" and nav.controller().robot.controller == "pd"
    with pytest.raises(ValueError, match="parameter controller='pid': choose one of"):
        DeployParams(controller="pid")
    with pytest.raises(ValueError, match="parameter choose='nearest': choose one of .*consistent"):
        DeployParams(choose="nearest")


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
                return SimpleNamespace(now=lambda: SimpleNamespace(nanoseconds=int(t * 1e9),
                                                                   to_msg=lambda: Msg(sec=int(t))))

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
                                "jit": False, "max_v": 1.0, "max_w": 1.5, "smoothing_s": 0.0,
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
    widths = sorted(m.scale.x for m in markers)
    assert markers[0].header.frame_id == "base_link" and widths[-1] > widths[-2]  # the chosen one, thicker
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

GAP = (1.9, 2.8)  # the last frame before the gap, the first after it (s)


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

    params = DeployParams(checkpoint=str(tiny_checkpoint), jit=False, image_topic=topic, max_v=0.3, max_w=0.6,
                          smoothing_s=0.0)  # the raw rule, recomputed below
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
    v, w = fresh.controller().velocity(*waypoint)
    assert (first.command.v, first.command.w) == pytest.approx((v, w))

    # The same through the command line.
    from flownav_minimal.deploy.__main__ import main

    assert main(["dry-run", str(tmp_path / "bag"), "--mode", "explore", "--checkpoint", str(tiny_checkpoint),
                 "-p", "jit:=false", "-p", f"image_topic:={topic}", "-p", "max_v:=0.3", "-p", "max_w:=0.6"]) == 0
    rows = capsys.readouterr().out.strip().splitlines()
    assert rows[0] == "time_s,v,w,reason,closest_node,reached,published" and len(rows) == 1 + len(ticks)
    assert [row.split(",")[3] for row in rows[1:]] == reasons
