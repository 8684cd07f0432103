"""Dry run: replay a ROS 2 bag's camera topic through `RobotLoop` offline, no ROS needed.

The node's timer is simulated on the bag's clock: ticks at t_0 + k / rate_hz; before each tick
every image that arrived by then is handed to `on_frame` with its receive time, exactly as the
camera callback would. The result is the command stream the robot would have published,
so a checkpoint, a topological map and the parameters can be checked before anything moves:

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


def replay_bag(bag: str | Path, loop: RobotLoop, image_topic: str, rate_hz: float) -> list[ReplayTick]:
    """Run `loop` over the image messages of `bag` (sqlite3 or MCAP), ticking at rate_hz from
    the first image to the last. Returns one ReplayTick per tick; times are bag receive times."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    bag = Path(bag)
    if not bag.exists():
        raise FileNotFoundError(f"{bag}: bag not found")
    ticks: list[ReplayTick] = []
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        connections = [c for c in reader.connections if c.topic == image_topic]
        if not connections:
            topics = ", ".join(sorted(reader.topics)) or "no topics"
            raise ValueError(f"{bag}: no topic {image_topic}; the bag has: {topics}")
        if connections[0].msgtype not in IMAGE_TYPES:
            raise ValueError(f"{bag}: {image_topic} is {connections[0].msgtype}, not an image topic")
        messages = [(t, raw, c.msgtype) for c, t, raw in reader.messages(connections=connections)]
        if not messages:
            raise ValueError(f"{bag}: {image_topic} has no messages")
        start, end = messages[0][0], messages[-1][0]
        i, k = 0, 0
        while (now_ns := start + round(k * 1e9 / rate_hz)) <= end:  # integer ns: exact ticks
            while i < len(messages) and messages[i][0] <= now_ns:
                t, raw, msgtype = messages[i]
                loop.on_frame(decode_image(reader.deserialize(raw, msgtype)), t / 1e9)
                i += 1
            ticks.append(ReplayTick((now_ns - start) / 1e9, loop.tick(now_ns / 1e9)))
            k += 1
    return ticks
