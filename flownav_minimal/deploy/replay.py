"""Dry run: replay a ROS 2 bag's camera topic through `RobotLoop` offline, no ROS needed.

The node's timer is simulated on the bag's clock: ticks at t_0 + k / rate_hz; before each tick
every image that arrived by then is handed to `on_frame` with its receive time, exactly as the
camera callback would, and so is every odometry message (`odom_topic`, for the stuck check)
and every enable message (`enable_topic`) the bag holds. A bag without enable messages is
replayed as if the operator held the enable the whole time; a bag without odometry is
replayed with the stuck check off. The result is the command stream the robot would have
published, so a checkpoint, a topological map and the parameters can be checked before
anything moves:

    python -m flownav_minimal.deploy dry-run BAG --checkpoint runs/small --mode explore
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .core import RobotLoop, TickResult, decode_image

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")


@dataclass
class ReplayTick:
    time_s: float  # since the bag's first image
    result: TickResult


def replay_bag(bag: str | Path, loop: RobotLoop, image_topic: str, rate_hz: float,
               odom_topic: str = "odom", enable_topic: str = "flownav/enable") -> list[ReplayTick]:
    """Run `loop` over the image messages of `bag` (sqlite3 or MCAP), ticking at rate_hz from
    the first image to the last. Returns one ReplayTick per tick; times are bag receive times.
    Topic names match with or without the leading slash (and namespace) a recording adds."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    bag = Path(bag)
    if not bag.exists():
        raise FileNotFoundError(f"{bag}: bag not found")
    ticks: list[ReplayTick] = []
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        def named(topic: str) -> list:
            return [c for c in reader.connections
                    if topic and (c.topic == topic or c.topic.endswith("/" + topic.lstrip("/")))]

        connections = named(image_topic)
        if not connections:
            topics = ", ".join(sorted(reader.topics)) or "no topics"
            raise ValueError(f"{bag}: no topic {image_topic}; the bag has: {topics}")
        if connections[0].msgtype not in IMAGE_TYPES:
            raise ValueError(f"{bag}: {image_topic} is {connections[0].msgtype}, not an image topic")
        odom = [c for c in named(odom_topic) if c.msgtype == "nav_msgs/msg/Odometry"]
        enable = [c for c in named(enable_topic) if c.msgtype == "std_msgs/msg/Bool"]
        images = {c.id for c in connections[:1]}
        messages = [(t, raw, c) for c, t, raw in reader.messages(connections=connections[:1] + odom + enable)]
        frames = [t for t, _, c in messages if c.id in images]
        if not frames:
            raise ValueError(f"{bag}: {image_topic} has no messages")
        if not odom:
            loop.safety.stuck_timeout_s = 0.0  # no odometry recorded: nothing to judge progress by
        start, end = frames[0], frames[-1]
        i, k = 0, 0
        while (now_ns := start + round(k * 1e9 / rate_hz)) <= end:  # integer ns: exact ticks
            while i < len(messages) and messages[i][0] <= now_ns:
                t, raw, c = messages[i]
                msg = reader.deserialize(raw, c.msgtype)
                if c.id in images:
                    loop.on_frame(decode_image(msg), t / 1e9)
                elif c in odom:
                    loop.on_odom(msg.pose.pose.position.x, msg.pose.pose.position.y, t / 1e9)
                else:
                    loop.on_enable(msg.data, t / 1e9)
                i += 1
            if not enable:
                loop.on_enable(True, now_ns / 1e9)  # the operator holds the enable
            ticks.append(ReplayTick((now_ns - start) / 1e9, loop.tick(now_ns / 1e9)))
            k += 1
    return ticks
