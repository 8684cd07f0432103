"""ROS 2 bags -> GNM dataset, with the pure-Python ``rosbags`` package (no ROS installation).

A rosbag2 folder (sqlite3 or MCAP storage) holding a camera topic (``sensor_msgs/msg/Image`` or
``sensor_msgs/msg/CompressedImage``) and an odometry topic (``nav_msgs/msg/Odometry``) becomes
trajectories in the layout :mod:`flownav_minimal.data` reads:

1. Read every odometry pose (x, y, yaw) and every image time. Times are the message header
   stamps by default (``time_source="header"``), or the bag's receive times (``"bag"``). Header
   stamps must not go backwards within a topic; receive times are sorted by the reader.
2. Resample on the grid ``t_k = t_start + k / rate_hz`` over the time range both topics cover;
   at each tick take the latest image and the latest pose at or before the tick (as upstream,
   which however restarts its clock at each kept message instead of using a fixed grid).
3. Cut where the robot stands still for longer than ``stop_duration_s`` or drives backwards
   (:func:`split_motion`); drop pieces shorter than ``min_duration_s``.
4. Write piece k as ``<out>/<bag name>_<k>/`` with :func:`flownav_minimal.data.write_trajectory`,
   then ``<out>/data_config.yaml`` and ``<out>/splits/{train,test}/traj_names.txt``.

Several bags may be converted into one folder; ``metric_waypoint_spacing`` is then measured over
all trajectories in it, and the splits are redrawn over all of them.
"""

from __future__ import annotations

import argparse
import itertools
import math
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
import yaml

from flownav_minimal import cli
from flownav_minimal.cli import CommandError
from flownav_minimal.data import ActionStats, TrajectoryData, gnm_waypoint_spacing, make_split, write_trajectory

if TYPE_CHECKING:  # rosbags is imported when a bag is read, so the package works without it
    from rosbags.highlevel import AnyReader

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
ODOM_TYPE = "nav_msgs/msg/Odometry"

# sensor_msgs/Image encodings read here: channels and the conversion to RGB (None: already RGB)
_ENCODINGS: dict[str, tuple[int, int | None]] = {
    "rgb8": (3, None),
    "bgr8": (3, cv2.COLOR_BGR2RGB),
    "mono8": (1, cv2.COLOR_GRAY2RGB),
    "rgba8": (4, cv2.COLOR_RGBA2RGB),
    "bgra8": (4, cv2.COLOR_BGRA2RGB),
}


class BagError(CommandError, ValueError):
    """A bag cannot be converted; the message names the bag and the topic, or the setting."""


# --------------------------------------------------------------------------------------------
# Messages
# --------------------------------------------------------------------------------------------


def image_to_rgb(msg: object, msgtype: str) -> np.ndarray:
    """Decode a sensor_msgs Image (rgb8, bgr8, mono8, rgba8, bgra8) or CompressedImage.

    Returns:
        (H, W, 3) uint8 RGB.

    Raises:
        BagError: unsupported encoding, wrong data size, or undecodable compressed data.
    """
    if msgtype == "sensor_msgs/msg/CompressedImage":
        image = cv2.imdecode(np.frombuffer(msg.data, dtype=np.uint8), cv2.IMREAD_COLOR)
        if image is None:
            raise BagError(f"cannot decode compressed image (format {msg.format!r})")
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    encoding = msg.encoding.lower()
    if encoding not in _ENCODINGS:
        raise BagError(
            f"unsupported image encoding {msg.encoding!r} (supported: {', '.join(_ENCODINGS)})"
        )
    channels, to_rgb = _ENCODINGS[encoding]
    data = np.asarray(msg.data, dtype=np.uint8)
    if data.size != msg.height * msg.step or msg.step < msg.width * channels:
        raise BagError(
            f"image data has {data.size} bytes for height {msg.height}, step {msg.step}, "
            f"width {msg.width}, encoding {msg.encoding}"
        )
    rows = data.reshape(msg.height, msg.step)[:, : msg.width * channels]  # drop row padding
    image = rows.reshape(msg.height, msg.width, channels)
    return image.copy() if to_rgb is None else cv2.cvtColor(image, to_rgb)


def yaw_from_quaternion(x: float, y: float, z: float, w: float) -> float:
    """Rotation about z of the quaternion (x, y, z, w): atan2(2 (w z + x y), 1 - 2 (y^2 + z^2))."""
    return float(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


def _stamp_ns(msg: object) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


# --------------------------------------------------------------------------------------------
# Resampling and splitting
# --------------------------------------------------------------------------------------------


def resample_ticks(times_a: np.ndarray, times_b: np.ndarray, rate_hz: float) -> np.ndarray:
    """Tick times ``t_start + round(k 1e9 / rate_hz)`` ns over the overlap of two time series.

    Args:
        times_a, times_b: (N_a,), (N_b,) int64 ns, non-decreasing.

    Returns:
        (N_ticks,) int64 ns; empty when the two ranges do not overlap.
    """
    start = max(times_a[0], times_b[0])
    stop = min(times_a[-1], times_b[-1])
    if start > stop:
        return np.zeros(0, dtype=np.int64)
    count = int((stop - start) * rate_hz // 1_000_000_000) + 1
    return start + np.round(np.arange(count) * (1e9 / rate_hz)).astype(np.int64)


def latest_at_or_before(times: np.ndarray, ticks: np.ndarray) -> np.ndarray:
    """(N_ticks,) index of the last entry of ``times`` at or before each tick.

    Every tick must be at or after ``times[0]`` (true for :func:`resample_ticks`).
    """
    return np.searchsorted(times, ticks, side="right") - 1


def split_motion(
    position: np.ndarray,
    yaw: np.ndarray,
    rate_hz: float,
    min_speed: float = 0.03,
    stop_duration_s: float = 1.0,
    reverse_speed: float = 0.02,
) -> list[tuple[int, int]]:
    """Cut a resampled path where the robot stands still too long or drives backwards.

    Step k joins frames k and k + 1, with displacement d_k = p_{k+1} - p_k; its speed is
    |d_k| rate_hz and its forward velocity d_k . (cos yaw_k, sin yaw_k) rate_hz. A step is cut
    when its forward velocity is below ``-reverse_speed``, or when it lies in a run of
    consecutive steps slower than ``min_speed`` lasting longer than ``stop_duration_s``
    (shorter pauses stay in the trajectory).

    Args:
        position: (N, 2) metres.  yaw: (N,) radians.

    Returns:
        (start, stop) frame ranges, stop exclusive, of the pieces between cuts, in order; frames
        inside a long stop or a reversal come back as one-frame pieces.
    """
    d = np.diff(position, axis=0)  # (N - 1, 2)
    speed = np.linalg.norm(d, axis=1) * rate_hz
    forward = (d[:, 0] * np.cos(yaw[:-1]) + d[:, 1] * np.sin(yaw[:-1])) * rate_hz
    cut = forward < -reverse_speed
    slow = speed < min_speed
    k = 0
    while k < len(slow):
        end = k
        while end < len(slow) and slow[end]:
            end += 1
        if (end - k) / rate_hz > stop_duration_s:
            cut[k:end] = True
        k = max(end, k + 1)
    bounds = [0, *(np.flatnonzero(cut) + 1), len(position)]
    return [(int(a), int(b)) for a, b in itertools.pairwise(bounds)]


# --------------------------------------------------------------------------------------------
# Conversion
# --------------------------------------------------------------------------------------------


def _check_topics(reader: AnyReader, bag: Path, image_topic: str, odom_topic: str) -> None:
    topics = reader.topics
    available = ", ".join(f"{name} ({info.msgtype})" for name, info in topics.items())
    for topic, allowed in ((image_topic, IMAGE_TYPES), (odom_topic, (ODOM_TYPE,))):
        if topic not in topics:
            raise BagError(f"{bag}: no topic {topic}; the bag has: {available or 'no topics'}")
        if topics[topic].msgtype not in allowed:
            raise BagError(
                f"{bag}: topic {topic} has type {topics[topic].msgtype}, expected "
                f"{' or '.join(allowed)}"
            )
        if topics[topic].msgcount == 0:
            raise BagError(f"{bag}: topic {topic} has no messages")


def _check_order(times: np.ndarray, bag: Path, topic: str, time_source: str) -> None:
    back = np.flatnonzero(np.diff(times) < 0)
    if len(back):
        i = int(back[0]) + 1
        raise BagError(
            f"{bag}: {time_source} timestamps out of order on topic {topic} at message {i}: "
            f"{times[i]} ns after {times[i - 1]} ns"
        )
    if time_source == "header" and times[0] == 0:
        raise BagError(f"{bag}: topic {topic} has zero header stamps; use time_source='bag'")


def _read_times_and_poses(
    reader: AnyReader, bag: Path, image_topic: str, odom_topic: str, time_source: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Image times (N_img,) ns, odometry times (N_odom,) ns and poses (N_odom, 3) = x, y, yaw.

    Also decodes the first image, so an unsupported encoding fails before anything is written.
    """
    connections = [c for c in reader.connections if c.topic in (image_topic, odom_topic)]
    image_times, odom_times, poses = [], [], []
    for conn, bag_time, raw in reader.messages(connections=connections):
        is_image = conn.topic == image_topic
        if is_image and time_source == "bag" and image_times:
            image_times.append(bag_time)  # no need to deserialise the image
            continue
        msg = reader.deserialize(raw, conn.msgtype)
        t = bag_time if time_source == "bag" else _stamp_ns(msg)
        if is_image:
            if not image_times:
                try:
                    image_to_rgb(msg, conn.msgtype)
                except BagError as err:
                    raise BagError(f"{bag}: topic {image_topic}: {err}") from None
            image_times.append(t)
        else:
            p, q = msg.pose.pose.position, msg.pose.pose.orientation
            poses.append((p.x, p.y, yaw_from_quaternion(q.x, q.y, q.z, q.w)))
            odom_times.append(t)
    image_t = np.asarray(image_times, dtype=np.int64)
    odom_t = np.asarray(odom_times, dtype=np.int64)
    _check_order(image_t, bag, image_topic, time_source)
    _check_order(odom_t, bag, odom_topic, time_source)
    return image_t, odom_t, np.asarray(poses, dtype=np.float64)


def _frames(
    reader: AnyReader,
    bag: Path,
    image_topic: str,
    wanted: np.ndarray,
    image_size: tuple[int, int] | None,
) -> Iterator[np.ndarray]:
    """Yield the decoded (H, W, 3) RGB image for each message index in ``wanted`` (sorted)."""
    connections = [c for c in reader.connections if c.topic == image_topic]
    messages = enumerate(reader.messages(connections=connections))
    j, frame = -1, None
    for w in wanted:
        if w != j:
            for j, (conn, _, raw) in messages:
                if j == w:
                    break
            try:
                frame = image_to_rgb(reader.deserialize(raw, conn.msgtype), conn.msgtype)
            except BagError as err:
                raise BagError(f"{bag}: topic {image_topic}, message {j}: {err}") from None
            if image_size is not None:
                frame = cv2.resize(frame, tuple(image_size), interpolation=cv2.INTER_AREA)
        yield frame


def _mean_spacing(out_folder: Path) -> float:
    """Mean distance between consecutive frames over all trajectories in ``out_folder``."""
    steps = [
        np.linalg.norm(np.diff(TrajectoryData.load(p.parent).position, axis=0), axis=1)
        for p in sorted(out_folder.glob("*/traj_data.pkl"))
    ]
    return round(float(np.concatenate(steps).mean()), 3)


def bag_to_dataset(
    bag_path: str | Path,
    out_folder: str | Path,
    image_topic: str = "/oakd/rgb/preview/image_raw",
    odom_topic: str = "/odom",
    rate_hz: float = 4.0,
    image_size: tuple[int, int] | None = None,
    min_speed: float = 0.03,
    stop_duration_s: float = 1.0,
    reverse_speed: float = 0.02,
    min_duration_s: float = 2.0,
    time_source: str = "header",
    name: str | None = None,
    train_fraction: float = 0.8,
    seed: int = 0,
) -> dict:
    """Convert one rosbag2 folder into GNM trajectories under ``out_folder``.

    Args:
        bag_path: the rosbag2 folder (with metadata.yaml and .db3 or .mcap files).
        out_folder: dataset folder; trajectories go to ``<out_folder>/<bag name>_<k>/``.
        image_topic / odom_topic: Image or CompressedImage topic, and Odometry topic.
        rate_hz: frame rate of the dataset (GNM uses 4 Hz).
        image_size: (W, H) to resize frames to before writing; None keeps the camera size
            (the dataset crops and resizes when it loads).
        min_speed: m/s below which a step counts as standing still.
        stop_duration_s: standing still longer than this cuts the trajectory.
        reverse_speed: m/s of backward motion that cuts the trajectory.
        min_duration_s: pieces spanning less than this are dropped (and counted).
        time_source: "header" (message stamps) or "bag" (receive times).
        name: dataset name in data_config.yaml; default the name of ``out_folder``.
        train_fraction / seed: the split drawn over all trajectories in ``out_folder``.

    Returns:
        Summary: {"bag", "out_folder", "ticks", "trajectories": [{"name", "frames", "start_s",
        "length_m"}], "short_pieces_dropped", "frames_dropped", "metric_waypoint_spacing",
        "splits": {"train": n, "test": n}}.

    Raises:
        FileNotFoundError: no bag at ``bag_path``.
        BagError: missing topic (the bag's topics are listed), timestamps out of order, no
            overlap of image and odometry times, unsupported encoding, nothing left after
            splitting, or an output trajectory folder that exists already.
    """
    bag = Path(bag_path)
    out = Path(out_folder)
    _check_settings(rate_hz, image_size, min_speed, stop_duration_s, reverse_speed, min_duration_s,
                    name, train_fraction)
    if not bag.exists():
        raise FileNotFoundError(f"{bag}: bag not found")
    if time_source not in ("header", "bag"):
        raise ValueError(f"time_source must be 'header' or 'bag', got {time_source!r}")
    if out.exists() and not out.is_dir():
        raise BagError(f"{out}: exists and is not a folder")
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.typesys import Stores, get_typestore

    try:
        with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
            ticks, image_idx, pose = _resample(reader, bag, image_topic, odom_topic, rate_hz,
                                               time_source)
            pieces = split_motion(pose[:, :2], pose[:, 2], rate_hz, min_speed, stop_duration_s,
                                  reverse_speed)
            min_frames = int(np.ceil(min_duration_s * rate_hz - 1e-9)) + 1
            kept = [(a, b) for a, b in pieces if b - a >= min_frames]
            if not kept:
                raise BagError(
                    f"{bag}: no piece of at least {min_duration_s} s of motion in {len(ticks)} "
                    f"ticks at {rate_hz} Hz (min_speed {min_speed} m/s)"
                )
            trajectories = _write_pieces(reader, bag, out, image_topic, image_size, ticks,
                                         image_idx, pose, kept)
    except AnyReaderError as err:
        raise BagError(f"{bag}: cannot read the bag: {err}") from None
    spacing = _write_data_config(out, name or out.resolve().name)
    splits = make_split(out, out / "splits", train_fraction, seed)
    return {
        "bag": str(bag),
        "out_folder": str(out),
        "ticks": len(ticks),
        "trajectories": trajectories,
        "short_pieces_dropped": sum(1 for a, b in pieces if 1 < b - a < min_frames),
        "frames_dropped": len(ticks) - sum(b - a for a, b in kept),
        "metric_waypoint_spacing": spacing,
        "splits": {split: len(names) for split, names in splits.items()},
    }


def _check_settings(rate_hz: float, image_size: tuple[int, int] | None, min_speed: float,
                    stop_duration_s: float, reverse_speed: float, min_duration_s: float,
                    name: str | None, train_fraction: float) -> None:
    """BagError naming the first setting that cannot work, before the bag is opened."""

    def number(value: object) -> bool:
        return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)

    if not (number(rate_hz) and rate_hz > 0):
        raise BagError(f"rate_hz={rate_hz!r} (--rate): must be a positive number of frames per second")
    for key, option, value in (("min_speed", "--min-speed", min_speed),
                               ("stop_duration_s", "--stop-duration", stop_duration_s),
                               ("reverse_speed", "--reverse-speed", reverse_speed),
                               ("min_duration_s", "--min-duration", min_duration_s)):
        if not (number(value) and value >= 0):
            raise BagError(f"{key}={value!r} ({option}): must be a finite number >= 0")
    if image_size is not None and (len(image_size) != 2 or not all(
            isinstance(v, int) and not isinstance(v, bool) and v >= 8 for v in image_size)):
        raise BagError(f"image_size={image_size!r} (--image-size W H): two integers >= 8")
    if not (number(train_fraction) and 0 < train_fraction <= 1):
        raise BagError(f"train_fraction={train_fraction!r} (--train-fraction): must be in (0, 1]")
    if name is not None and (not isinstance(name, str) or not name.strip()):
        raise BagError(f"name={name!r} (--name): must be a non-empty string")


def _resample(
    reader: AnyReader, bag: Path, image_topic: str, odom_topic: str, rate_hz: float,
    time_source: str,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ticks (N,) ns, the image message index at each tick (N,), and the pose (N, 3)."""
    _check_topics(reader, bag, image_topic, odom_topic)
    image_t, odom_t, poses = _read_times_and_poses(reader, bag, image_topic, odom_topic,
                                                   time_source)
    ticks = resample_ticks(image_t, odom_t, rate_hz)
    if len(ticks) == 0:
        raise BagError(
            f"{bag}: no overlap between {image_topic} [{image_t[0]}, {image_t[-1]}] ns and "
            f"{odom_topic} [{odom_t[0]}, {odom_t[-1]}] ns"
        )
    return ticks, latest_at_or_before(image_t, ticks), poses[latest_at_or_before(odom_t, ticks)]


def _write_pieces(
    reader: AnyReader, bag: Path, out: Path, image_topic: str, image_size: tuple[int, int] | None,
    ticks: np.ndarray, image_idx: np.ndarray, pose: np.ndarray, kept: list[tuple[int, int]],
) -> list[dict]:
    """Write the tick ranges ``kept`` as ``<out>/<bag name>_<k>``; one summary dict each."""
    folders = [out / f"{bag.name}_{k}" for k in range(len(kept))]
    for folder in folders:
        if folder.exists():
            raise BagError(f"{folder} exists already; remove it or choose another folder")
    wanted = np.concatenate([image_idx[a:b] for a, b in kept])
    frames = _frames(reader, bag, image_topic, wanted, image_size)
    trajectories = []
    try:
        for folder, (a, b) in zip(folders, kept):
            write_trajectory(folder, itertools.islice(frames, b - a), pose[a:b, :2], pose[a:b, 2])
            length = np.linalg.norm(np.diff(pose[a:b, :2], axis=0), axis=1).sum()
            trajectories.append({
                "name": folder.name,
                "frames": b - a,
                "start_s": round(float(ticks[a] - ticks[0]) / 1e9, 3),
                "length_m": round(float(length), 3),
            })
    except BaseException:  # a conversion that fails leaves no folder that would block a rerun
        for folder in folders:
            shutil.rmtree(folder, ignore_errors=True)
        raise
    return trajectories


def _write_data_config(out: Path, name: str) -> float:
    """Write ``<out>/data_config.yaml``; returns its metric_waypoint_spacing."""
    spacing = _mean_spacing(out)
    stats = ActionStats()
    config = {
        "name": name,
        "metric_waypoint_spacing": spacing,
        "waypoint_spacing": gnm_waypoint_spacing(spacing),  # a step of about 0.25 m, as in GNM
        "action_stats": {"min": list(stats.min), "max": list(stats.max)},
    }
    (out / "data_config.yaml").write_text(yaml.safe_dump(config, sort_keys=False))
    return spacing


# --------------------------------------------------------------------------------------------
# Command line (wired into ``python -m flownav_minimal bag2dataset`` by the package CLI)
# --------------------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``bag2dataset BAG OUT`` arguments to ``parser``."""
    parser.add_argument("bag", type=Path, help="rosbag2 folder (sqlite3 or MCAP)")
    parser.add_argument("out", type=Path, help="dataset folder to write trajectories into")
    parser.add_argument("--image-topic", default="/oakd/rgb/preview/image_raw",
                        help="sensor_msgs Image or CompressedImage topic")
    parser.add_argument("--odom-topic", default="/odom", help="nav_msgs Odometry topic")
    parser.add_argument("--rate", type=cli.positive_float, default=4.0, help="dataset frame rate in Hz")
    parser.add_argument("--image-size", type=cli.positive_int, nargs=2, metavar=("W", "H"), default=None,
                        help="resize frames before writing (default: keep the camera size)")
    parser.add_argument("--min-speed", type=cli.nonnegative_float, default=0.03,
                        help="m/s below which the robot counts as standing still")
    parser.add_argument("--stop-duration", type=cli.nonnegative_float, default=1.0,
                        help="seconds of standing still that cut a trajectory")
    parser.add_argument("--reverse-speed", type=cli.nonnegative_float, default=0.02,
                        help="m/s of backward motion that cuts a trajectory")
    parser.add_argument("--min-duration", type=cli.nonnegative_float, default=2.0,
                        help="drop pieces shorter than this many seconds")
    parser.add_argument("--time-source", choices=("header", "bag"), default="header",
                        help="message header stamps or bag receive times")
    parser.add_argument("--name", default=None, help="dataset name (default: OUT's name)")
    parser.add_argument("--train-fraction", type=cli.positive_float, default=0.8)
    parser.add_argument("--seed", type=int, default=0, help="seed of the train/test split")


def main(args: argparse.Namespace) -> int:
    """Run ``bag2dataset``; 0 with a summary on stdout. A bag, setting or output folder that
    cannot work raises BagError (one line, exit code 2), and leaves no trajectory folder."""
    try:
        summary = _convert(args)
    except BagError:
        raise
    except (ValueError, OSError) as err:  # a bag the reader or the decoder cannot read
        raise BagError(cli.one_line(err)) from None
    for traj in summary["trajectories"]:
        print(f"{traj['name']}: {traj['frames']} frames, {traj['length_m']} m, "
              f"from {traj['start_s']} s")
    print(
        f"{summary['bag']}: {summary['ticks']} ticks, {len(summary['trajectories'])} "
        f"trajectories, {summary['frames_dropped']} frames dropped "
        f"({summary['short_pieces_dropped']} short pieces); metric_waypoint_spacing "
        f"{summary['metric_waypoint_spacing']} m; splits {summary['splits']}"
    )
    return 0


def _convert(args: argparse.Namespace) -> dict:
    return bag_to_dataset(
        args.bag,
        args.out,
        image_topic=args.image_topic,
        odom_topic=args.odom_topic,
        rate_hz=args.rate,
        image_size=None if args.image_size is None else tuple(args.image_size),
        min_speed=args.min_speed,
        stop_duration_s=args.stop_duration,
        reverse_speed=args.reverse_speed,
        min_duration_s=args.min_duration,
        time_source=args.time_source,
        name=args.name,
        train_fraction=args.train_fraction,
        seed=args.seed,
    )
