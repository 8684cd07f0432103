"""Fakes shared by the deploy tests: a scripted navigator, a fake clock, camera frames and a
ROS 2 bag writer (rosbags). Nothing here imports torch: the robot's Python 3.10 venv runs the
tests of this folder (see .ci/run)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from flownav_minimal.deploy import RobotLoop, TickResult, core
from flownav_minimal.navigator import NavOutput, PDController, RobotConfig

# deploy speeds, DT = 0.25 s; the PD rule's numbers
ROBOT = RobotConfig(max_v=0.1, max_w=0.2, rate_hz=4.0, controller="pd", smoothing_s=0.0)  # the raw rule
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

    def controller(self) -> PDController:
        return PDController(self.robot)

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



def frames(n: int, seed: int = 0, size=(36, 48)) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 255, (*size, 3), dtype=np.uint8) for _ in range(n)]




BAG_T0 = 1_700_000_000 * 10**9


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
