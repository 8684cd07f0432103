"""The ROS 2 (rclpy) nodes: create_topomap, navigate, explore.

They only move messages between ROS and the ROS-free logic of `core.py` (`RobotLoop`,
`TopomapRecorder`); every decision is made and tested there. rclpy and the message packages
are imported inside the functions below, so this module imports without ROS.

    python -m flownav_minimal.deploy navigate --ros-args --params-file turtlebot4.yaml

Subscribed by navigate and explore (topic parameters, relative names; "" switches one off):

    image_topic       sensor_msgs/Image or CompressedImage   sensor-data QoS by default
    enable_topic      std_msgs/Bool                       the dead-man: motion only while true arrives
    teleop_topic      geometry_msgs/Twist                 the operator: this node yields to it
    hazard_topic      irobot_create_msgs/HazardDetectionVector   sensor-data QoS; latches a stop
    dock_topic        irobot_create_msgs/DockStatus       no motion while docked
    odom_topic        nav_msgs/Odometry                   progress, for the stuck check
    clear_service     std_srvs/Trigger (a service)        the operator clears a latched stop

Published by navigate and explore:

    cmd_vel_topic     geometry_msgs/Twist                 the command; a few zeros when stopping,
                                                          then silence (twist_mux input)
    ~/samples         visualization_msgs/MarkerArray      all sampled trajectories (RViz)
    ~/path            nav_msgs/Path                       the executed sample
    ~/waypoint        geometry_msgs/PointStamped          the tracked waypoint
    ~/closest_node    std_msgs/Int32                      navigate: localised map node
    ~/reached_goal    std_msgs/Bool (transient local)     navigate: the goal is reached
    ~/status          std_msgs/String                     why the command is what it is

Inference runs in its own thread (`core.InferenceWorker`); the command timer only asks
`RobotLoop.command`, which zeros the command when the newest plan is older than
plan_timeout_s, so a slow or hung network never leaves the last Twist running. All the
loop's times are time.monotonic, never the ROS clock (which may be simulated or jump).

Ctrl-C and SIGTERM (what `ros2 launch` sends) end the spin with KeyboardInterrupt; the node
then publishes zero velocity while its ROS context is still valid (rclpy's own SIGINT handler
is switched off: it would shut the context down first, and the zero could not be sent).
"""

from __future__ import annotations

import dataclasses
import logging
import signal
import sys
import time

from .core import InferenceWorker, RobotLoop, TickResult, TopomapRecorder, decode_image
from .core import log as deploy_log
from .params import MODES, DeployParams, build_navigator

ROS_MISSING = ("rclpy is not importable: source /opt/ros/humble/setup.bash first, and run from a "
               "venv made with --system-site-packages (see flownav_minimal/deploy/README.md)")
monotonic = time.monotonic  # the nodes' clock (a test replaces it)
ZERO_REPEATS = 3  # zero Twists published at shutdown, in case one is lost
CREATE_MISSING = ("irobot_create_msgs is not importable: sudo apt install ros-humble-irobot-create-msgs, "
                  "or set hazard_topic and dock_topic to \"\" (no bump, cliff or dock checks)")


def create_topomap_main(argv: list[str] | None = None) -> int:
    """Entry point: save a node image every topomap_dt seconds while you teleoperate."""
    return run("create_topomap", argv)


def navigate_main(argv: list[str] | None = None) -> int:
    """Entry point: follow the topological map `topomap` to its goal node."""
    return run("navigate", argv)


def explore_main(argv: list[str] | None = None) -> int:
    """Entry point: drive with the goal masked."""
    return run("explore", argv)


def run(mode: str, argv: list[str] | None = None) -> int:
    """Start the node for `mode`, spin until Ctrl-C / SIGTERM / shutdown, stop the robot."""
    if mode not in MODES:
        raise ValueError(f"mode={mode!r}: choose one of {MODES}")
    try:
        import rclpy
        from rclpy.executors import ExternalShutdownException
        from rclpy.logging import get_logger
        from rclpy.signals import SignalHandlerOptions
    except ImportError as err:
        raise ImportError(ROS_MISSING) from err

    # rclpy's own SIGINT handler shuts the context down before a finally block runs, and a
    # publisher can no longer send the zero Twist; a plain KeyboardInterrupt keeps it usable.
    rclpy.init(args=argv if argv is not None else sys.argv, signal_handler_options=SignalHandlerOptions.NO)
    signal.signal(signal.SIGTERM, _interrupt)
    navigation, topomap = _node_classes()
    # RobotLoop's log messages ("goal reached", "camera timeout", ...) go to the ROS log.
    handler, saved = _RosLogHandler(get_logger(mode)), (deploy_log.level, deploy_log.propagate)
    deploy_log.addHandler(handler)
    deploy_log.setLevel(logging.INFO)
    deploy_log.propagate = False
    node = None
    code = 0
    try:
        node = topomap() if mode == "create_topomap" else navigation(mode)
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception as err:  # a bad parameter, a missing checkpoint: say so and stop
        print(f"{mode}: {type(err).__name__}: {err}", file=sys.stderr)
        code = 1
    finally:
        # `ros2 launch` and the terminal may both deliver SIGINT: a second one must not
        # interrupt the zero velocity.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        if node is not None:
            node.close()
            node.destroy_node()
        rclpy.try_shutdown()
        deploy_log.removeHandler(handler)
        deploy_log.setLevel(saved[0])
        deploy_log.propagate = saved[1]
    return code


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def declare_params(node) -> DeployParams:
    """Declare every DeployParams field as a ROS parameter (its default as the default) and
    read them back, validated. dynamic_typing lets a YAML `max_v: 1` fill a float field."""
    from rcl_interfaces.msg import ParameterDescriptor

    values = {}
    for f in dataclasses.fields(DeployParams):
        node.declare_parameter(f.name, f.default, ParameterDescriptor(dynamic_typing=True))
        values[f.name] = node.get_parameter(f.name).value
    return DeployParams.from_dict(values, source=f"ROS parameters of {node.get_name()}")


def camera_qos(params: DeployParams):
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

    if params.qos == "sensor_data":
        return qos_profile_sensor_data  # BEST_EFFORT, KEEP_LAST 5: take what arrives, never wait
    return QoSProfile(depth=10, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE)


class _RosLogHandler(logging.Handler):
    """Forwards the deploy logger (core.RobotLoop's messages) to a ROS logger."""

    def __init__(self, ros_logger):
        super().__init__()
        self.ros_logger = ros_logger

    def emit(self, record: logging.LogRecord) -> None:
        message = self.format(record)
        if record.levelno >= logging.ERROR:
            self.ros_logger.error(message)
        elif record.levelno >= logging.WARNING:
            self.ros_logger.warning(message)
        else:
            self.ros_logger.info(message)


_CLASSES: tuple | None = None


def _node_classes():
    """(NavigationNode, TopomapNode), defined on first use: their base class is rclpy's Node."""
    global _CLASSES
    if _CLASSES is not None:
        return _CLASSES
    from rclpy.duration import Duration
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, QoSProfile

    class _Base(Node):
        def __init__(self, name: str):
            super().__init__(name)
            self.params = declare_params(self)

        def now_s(self) -> float:
            return monotonic()  # every timeout in RobotLoop: never the ROS clock

        def image_subscription(self, callback):
            from sensor_msgs.msg import CompressedImage, Image

            p = self.params
            msgtype = CompressedImage if p.compressed else Image
            self.get_logger().info(f"camera: {p.image_topic} ({msgtype.__name__}, {p.qos} QoS)")
            return self.create_subscription(msgtype, p.image_topic, callback, camera_qos(p))

        def close(self) -> None:
            pass

    class NavigationNode(_Base):
        """navigate / explore: camera -> RobotLoop -> cmd_vel, plus what RViz shows."""

        def __init__(self, mode: str):
            from geometry_msgs.msg import PointStamped, Twist
            from nav_msgs.msg import Path
            from std_msgs.msg import Bool, Int32, String
            from visualization_msgs.msg import MarkerArray

            super().__init__(mode)
            p = self.params
            self.mode = mode
            self.cmd_pub = self.create_publisher(Twist, p.cmd_vel_topic, 10)
            self.publish_twist(0.0, 0.0)  # stand still while the model loads
            latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)
            self.samples_pub = self.create_publisher(MarkerArray, "~/samples", 1)
            self.path_pub = self.create_publisher(Path, "~/path", 1)
            self.waypoint_pub = self.create_publisher(PointStamped, "~/waypoint", 1)
            self.closest_pub = self.create_publisher(Int32, "~/closest_node", 1)
            self.reached_pub = self.create_publisher(Bool, "~/reached_goal", latched)
            self.status_pub = self.create_publisher(String, "~/status", 10)
            navigator = build_navigator(p, mode)
            self.loop = RobotLoop(navigator, clock=self.now_s, safety=p.safety())
            self.worker = InferenceWorker(self.loop).start()
            self.period = 1.0 / p.rate_hz
            self._last_reason = None
            self.image_subscription(self.on_image)
            self.safety_inputs()
            self.create_timer(self.period, self.on_timer)
            where = f"map {p.topomap} ({len(navigator.topomap)} nodes)" if mode == "navigate" else "goal masked"
            self.get_logger().info(f"{mode}: {p.checkpoint}, {where}, K={p.steps}, "
                                   f"{p.num_samples} samples, {p.rate_hz} Hz, max_v {p.max_v} m/s, "
                                   f"max_w {p.max_w} rad/s -> {p.cmd_vel_topic}")

        def safety_inputs(self) -> None:
            """Subscribe the enable, teleop, hazard, dock and odometry topics; the clear service."""
            from geometry_msgs.msg import Twist
            from nav_msgs.msg import Odometry
            from rclpy.qos import qos_profile_sensor_data
            from std_msgs.msg import Bool
            from std_srvs.srv import Trigger

            p, loop = self.params, self.loop
            if p.enable_topic:
                self.create_subscription(Bool, p.enable_topic, lambda m: loop.on_enable(m.data), 10)
            if p.teleop_topic:
                self.create_subscription(Twist, p.teleop_topic,
                                         lambda m: loop.on_teleop(m.linear.x, m.angular.z), 10)
            if p.odom_topic:
                self.create_subscription(Odometry, p.odom_topic, lambda m: loop.on_odom(
                    m.pose.pose.position.x, m.pose.pose.position.y), qos_profile_sensor_data)
            if p.hazard_topic or p.dock_topic:
                try:
                    from irobot_create_msgs.msg import DockStatus, HazardDetectionVector
                except ImportError as err:
                    raise ImportError(CREATE_MISSING) from err
                if p.hazard_topic:  # the Create 3 publishes hazards best effort
                    self.create_subscription(HazardDetectionVector, p.hazard_topic, lambda m: loop.on_hazards(
                        [d.type for d in m.detections]), qos_profile_sensor_data)
                if p.dock_topic:
                    self.create_subscription(DockStatus, p.dock_topic, lambda m: loop.on_dock(m.is_docked),
                                             qos_profile_sensor_data)
            if p.clear_service:
                self.create_service(Trigger, p.clear_service, self.on_clear)

        def on_clear(self, request, response):
            cleared = self.loop.clear()
            response.success = True
            response.message = "cleared " + ", ".join(cleared) if cleared else "nothing was latched"
            self.get_logger().info(response.message)
            return response

        def on_image(self, msg) -> None:
            try:
                frame = decode_image(msg)
            except ValueError as err:
                self.get_logger().warning(f"cannot decode a camera frame: {err}", throttle_duration_sec=5.0)
                return
            self.worker.submit(frame, self.now_s())

        def on_timer(self) -> None:
            # Never waits for inference (the worker thread): the watchdog lives in command().
            self.publish(self.loop.command())

        def publish(self, r: TickResult) -> None:
            from std_msgs.msg import Bool, Int32, String

            if r.publish:
                self.publish_twist(r.command.v, r.command.w)
            self.status_pub.publish(String(data=r.command.reason))
            if r.command.reason != self._last_reason:
                self.get_logger().info(f"status: {r.command.reason}")
                self._last_reason = r.command.reason
            if self.mode == "navigate":
                self.reached_pub.publish(Bool(data=bool(r.reached)))
                if r.closest_node is not None:
                    self.closest_pub.publish(Int32(data=int(r.closest_node)))
            if r.fresh and r.samples is not None:
                self.publish_plan(r)

        def publish_plan(self, r: TickResult) -> None:
            from geometry_msgs.msg import Point, PointStamped, PoseStamped
            from nav_msgs.msg import Path
            from std_msgs.msg import Header
            from visualization_msgs.msg import Marker, MarkerArray

            header = Header(stamp=self.get_clock().now().to_msg(), frame_id=self.params.frame_id)
            lifetime = Duration(seconds=3 * self.period).to_msg()
            markers = MarkerArray()
            for i, sample in enumerate(r.samples):
                chosen = i == r.chosen
                m = Marker(header=header, ns="flownav_samples", id=i, type=Marker.LINE_STRIP,
                           action=Marker.ADD, lifetime=lifetime)
                m.pose.orientation.w = 1.0
                m.scale.x = 0.02 if chosen else 0.01
                m.color.r, m.color.g, m.color.b, m.color.a = (0.1, 0.9, 0.1, 1.0) if chosen else (0.2, 0.4, 1.0, 0.5)
                m.points = [Point(x=0.0, y=0.0, z=0.0)] + [Point(x=float(x), y=float(y), z=0.0) for x, y in sample]
                markers.markers.append(m)
            self.samples_pub.publish(markers)
            path = Path(header=header)
            for x, y in r.samples[r.chosen]:
                pose = PoseStamped(header=header)
                pose.pose.position.x, pose.pose.position.y = float(x), float(y)
                pose.pose.orientation.w = 1.0
                path.poses.append(pose)
            self.path_pub.publish(path)
            point = PointStamped(header=header)
            point.point.x, point.point.y = float(r.waypoint[0]), float(r.waypoint[1])
            self.waypoint_pub.publish(point)

        def publish_twist(self, v: float, w: float) -> None:
            from geometry_msgs.msg import Twist

            msg = Twist()
            msg.linear.x, msg.angular.z = float(v), float(w)
            self.cmd_pub.publish(msg)

        def publish_zero(self) -> None:
            try:
                for i in range(ZERO_REPEATS):
                    self.publish_twist(0.0, 0.0)
                    time.sleep(0.05 if i < ZERO_REPEATS - 1 else 0.0)  # spread them out a little
            except Exception:  # the context may already be gone; nothing else can be done
                pass

        def close(self) -> None:
            if hasattr(self, "loop"):
                self.loop.stop()
            if hasattr(self, "worker"):
                self.worker.stop(timeout=2.0)
            self.publish_zero()
            self.get_logger().info("stopped: zero velocity published")
            super().close()

    class TopomapNode(_Base):
        """create_topomap: a node image every topomap_dt seconds; the robot is teleoperated."""

        def __init__(self):
            super().__init__("create_topomap")
            p = self.params
            if not p.topomap:
                raise ValueError("parameter topomap is empty: give the folder to write the map into")
            self.recorder = TopomapRecorder(p.topomap, p.topomap_dt, meta={"image_topic": p.image_topic})
            self._last_frame = None
            self.image_subscription(self.on_image)
            self.create_timer(1.0, self.watchdog)
            self.get_logger().info(f"create_topomap: a node every {p.topomap_dt} s into {p.topomap}; "
                                   "drive the route with teleop, Ctrl-C at the goal")

        def on_image(self, msg) -> None:
            now = self.now_s()
            self._last_frame = now
            if not self.recorder.due(now):
                return
            try:
                index = self.recorder.on_frame(decode_image(msg), now)
            except ValueError as err:
                self.get_logger().warning(f"cannot decode a camera frame: {err}", throttle_duration_sec=5.0)
                return
            self.get_logger().info(f"node {index}")

        def watchdog(self) -> None:
            if self._last_frame is None or self.now_s() - self._last_frame > 2 * self.params.topomap_dt:
                self.get_logger().warning(f"no frames on {self.params.image_topic}", throttle_duration_sec=5.0)

        def close(self) -> None:
            if hasattr(self, "recorder"):
                folder = self.recorder.finish()
                self.get_logger().info(f"saved {self.recorder.nodes} nodes to {folder}")
            super().close()

    _CLASSES = (NavigationNode, TopomapNode)
    return _CLASSES
