"""Tests of flownav_minimal.bags on real rosbag2 files written with rosbags (sqlite3 and MCAP).

The recorded drive is known in advance: 5 s forward along world +y (yaw pi/2) at 0.5 m/s, a 2 s
stop during which the robot turns in place to yaw 0, then 5 s forward along world +x. At 4 Hz
that is 21 frames 0.125 m apart on each side of the stop, so the bag becomes two trajectories.
Image message j (10 Hz) encodes j in its red and green levels (blue is 200), so a written frame
tells which image it came from.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from flownav_minimal.__main__ import main as cli_main
from flownav_minimal.bags import (
    BagError,
    add_arguments,
    bag_to_dataset,
    image_to_rgb,
    main,
    split_motion,
    yaw_from_quaternion,
)
from flownav_minimal.data import GNMDataset, TrajectoryData, load_data_config, read_split

TYPES = get_typestore(Stores.ROS2_HUMBLE)
T0 = 1_700_000_000 * 10**9  # ns; header stamps and bag times of the first messages
IMAGE_TOPIC, ODOM_TOPIC = "/oakd/rgb/preview/image_raw", "/odom"
W, H = 32, 24
SPEED = 0.5  # m/s


def drive(t: float) -> tuple[float, float, float]:
    """(x, y, yaw) of the recorded drive at time t seconds."""
    if t <= 5.0:
        return 0.0, SPEED * t, math.pi / 2
    if t < 7.0:  # stopped; turn in place between 5.5 s and 6.5 s
        turn = min(max(t - 5.5, 0.0), 1.0)
        return 0.0, 2.5, math.pi / 2 * (1.0 - turn)
    return SPEED * (t - 7.0), 2.5, 0.0


def image_rgb(j: int) -> np.ndarray:
    """A uniform (H, W, 3) RGB image: red 30 + 10 (j mod 20), green 30 + 10 (j div 20)."""
    image = np.zeros((H, W, 3), dtype=np.uint8)
    image[...] = (30 + 10 * (j % 20), 30 + 10 * (j // 20), 200)
    return image


def image_index(rgb: np.ndarray) -> int:
    """Invert image_rgb (after JPEG compression)."""
    red, green, blue = rgb.reshape(-1, 3).mean(0)
    assert abs(blue - 200) < 4  # channel order kept
    return round((red - 30) / 10) + 20 * round((green - 30) / 10)


def header(t_ns: int) -> object:
    stamp = TYPES.types["builtin_interfaces/msg/Time"](sec=t_ns // 10**9, nanosec=t_ns % 10**9)
    return TYPES.types["std_msgs/msg/Header"](stamp=stamp, frame_id="base")


def image_msg(j: int, t_ns: int, compressed: bool, encoding: str = "rgb8") -> tuple[str, object]:
    rgb = image_rgb(j)
    if compressed:
        ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        assert ok
        msgtype = "sensor_msgs/msg/CompressedImage"
        return msgtype, TYPES.types[msgtype](header=header(t_ns), format="jpeg", data=jpeg.ravel())
    data = {"rgb8": rgb, "bgr8": rgb[..., ::-1], "mono8": rgb[..., :1], "yuv422": rgb[..., :2]}
    pixels = np.ascontiguousarray(data[encoding])
    msgtype = "sensor_msgs/msg/Image"
    return msgtype, TYPES.types[msgtype](
        header=header(t_ns), height=H, width=W, encoding=encoding, is_bigendian=0,
        step=W * pixels.shape[2], data=pixels.ravel(),
    )


def odom_msg(t_ns: int, x: float, y: float, yaw: float) -> object:
    t = TYPES.types
    pose = t["geometry_msgs/msg/Pose"](
        position=t["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
        orientation=t["geometry_msgs/msg/Quaternion"](
            x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)
        ),
    )
    zero = t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
    return t["nav_msgs/msg/Odometry"](
        header=header(t_ns),
        child_frame_id="base_link",
        pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
        twist=t["geometry_msgs/msg/TwistWithCovariance"](
            twist=t["geometry_msgs/msg/Twist"](linear=zero, angular=zero), covariance=np.zeros(36)
        ),
    )


def write_bag(
    path: Path,
    storage: StoragePlugin,
    compressed: bool = False,
    duration_s: float = 12.0,
    topics: tuple[str, ...] = (IMAGE_TOPIC, ODOM_TOPIC),
    odom_stamp_offset: dict[int, int] | None = None,
) -> Path:
    """Images at 10 Hz and odometry at 20 Hz of :func:`drive`; bag time = header stamp, unless
    ``odom_stamp_offset`` shifts the header stamp of odometry message i by the given ns."""
    messages = []
    if IMAGE_TOPIC in topics:
        for j in range(int(duration_s * 10) + 1):
            t_ns = T0 + j * 100_000_000
            messages.append((t_ns, IMAGE_TOPIC, *image_msg(j, t_ns, compressed)))
    if ODOM_TOPIC in topics:
        for i in range(int(duration_s * 20) + 1):
            t_ns = T0 + i * 50_000_000
            stamp = t_ns + (odom_stamp_offset or {}).get(i, 0)
            messages.append((t_ns, ODOM_TOPIC, "nav_msgs/msg/Odometry",
                             odom_msg(stamp, *drive(i / 20))))
    messages.append((T0, "/rosout_dummy", "std_msgs/msg/String",
                     TYPES.types["std_msgs/msg/String"](data="hello")))
    with Writer(path, version=9, storage_plugin=storage) as writer:
        connections = {}
        for t_ns, topic, msgtype, msg in sorted(messages, key=lambda m: m[0]):
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=TYPES)
            writer.write(connections[topic], t_ns, TYPES.serialize_cdr(msg, msgtype))
    return path


STORAGES = [StoragePlugin.SQLITE3, StoragePlugin.MCAP]


@pytest.mark.parametrize("storage", STORAGES, ids=["sqlite3", "mcap"])
@pytest.mark.parametrize("compressed", [False, True], ids=["Image", "CompressedImage"])
def test_a_drive_with_a_stop_becomes_two_trajectories(
    tmp_path: Path, storage: StoragePlugin, compressed: bool
) -> None:
    bag = write_bag(tmp_path / "run1", storage, compressed)
    out = tmp_path / "dataset"
    summary = bag_to_dataset(bag, out, image_topic=IMAGE_TOPIC, odom_topic=ODOM_TOPIC)

    assert summary["ticks"] == 49  # 0 .. 12 s at 4 Hz
    assert [(t["name"], t["frames"], t["start_s"]) for t in summary["trajectories"]] == [
        ("run1_0", 21, 0.0), ("run1_1", 21, 7.0)]
    assert summary["frames_dropped"] == 7 and summary["short_pieces_dropped"] == 0
    assert summary["metric_waypoint_spacing"] == 0.125

    k = np.arange(21)
    first, second = TrajectoryData.load(out / "run1_0"), TrajectoryData.load(out / "run1_1")
    np.testing.assert_allclose(first.position, np.stack([0 * k, 0.125 * k], 1), atol=1e-9)
    np.testing.assert_allclose(first.yaw, np.pi / 2, atol=1e-9)
    np.testing.assert_allclose(second.position, np.stack([0.125 * k, 2.5 + 0 * k], 1), atol=1e-9)
    np.testing.assert_allclose(second.yaw, 0.0, atol=1e-9)
    # the frame at tick n (0.25 n s) is the latest image (10 Hz) at or before it: j = floor(2.5 n)
    for traj, first_tick in ((first, 0), (second, 28)):
        for t in (0, 7, 20):
            rgb = cv2.cvtColor(cv2.imread(str(traj.image_path(t))), cv2.COLOR_BGR2RGB)
            assert image_index(rgb) == math.floor(2.5 * (first_tick + t))

    config = yaml.safe_load((out / "data_config.yaml").read_text())
    # 0.125 m per frame: two frames make GNM's 0.25 m step
    assert config == {"name": "dataset", "metric_waypoint_spacing": 0.125, "waypoint_spacing": 2,
                      "action_stats": {"min": [-2.5, -4.0], "max": [5.0, 4.0]}}
    assert sorted(read_split(out / "splits" / "train") + read_split(out / "splits" / "test")) == [
        "run1_0", "run1_1"]

    # 21 frames are too few for a sample at 2 frames per step ((3 + 8) * 2 + 1 = 23): read the
    # trajectory one frame per step to check what the loader makes of it
    spec = dataclasses.replace(load_data_config(out)["train"][0], waypoint_spacing=1)
    with pytest.warns(UserWarning, match="negative mining needs two trajectories"):
        ds = GNMDataset(spec, image_size=(16, 12))
    assert len(ds) == 21 - 3 - 8  # one trajectory in train
    sample = ds[0]  # straight ahead in both trajectories: (k + 1, 0) waypoint units
    np.testing.assert_allclose(sample["actions"].numpy(), np.stack([k[1:9], 0 * k[1:9]], 1),
                               atol=1e-6)


def test_a_conversion_that_fails_leaves_no_folder_to_block_a_rerun(tmp_path: Path, monkeypatch) -> None:
    """A frame that cannot be written halfway (as cv2 refused --image-size 0 0) removes the
    trajectory folders of this bag, so the same command runs again once fixed."""
    import flownav_minimal.bags as bags

    bag, out = write_bag(tmp_path / "good", StoragePlugin.MCAP), tmp_path / "out"
    write = bags.write_trajectory
    calls = []

    def fail_on_the_second(folder, *args, **kwargs):
        calls.append(folder)
        if len(calls) == 2:
            raise OSError(f"{folder}: disk full")
        return write(folder, *args, **kwargs)

    monkeypatch.setattr(bags, "write_trajectory", fail_on_the_second)
    with pytest.raises(OSError, match="disk full"):
        bag_to_dataset(bag, out)
    assert len(calls) == 2 and not list(out.glob("good_*"))
    monkeypatch.setattr(bags, "write_trajectory", write)
    assert len(bag_to_dataset(bag, out)["trajectories"]) == 2


@pytest.mark.parametrize("setting, value, named", [
    ("rate_hz", 0.0, "rate_hz=0.0 (--rate)"), ("rate_hz", -4.0, "rate_hz=-4.0"), ("rate_hz", math.nan, "rate_hz=nan"),
    ("image_size", (0, 0), "image_size=(0, 0)"), ("min_duration_s", -1.0, "--min-duration"),
    ("train_fraction", 0.0, "--train-fraction"),
])
def test_settings_that_cannot_work_are_named_before_the_bag_is_read(tmp_path: Path, setting, value, named) -> None:
    with pytest.raises(BagError, match=re.escape(named)):
        bag_to_dataset(tmp_path / "not_read", tmp_path / "out", **{setting: value})
    assert not (tmp_path / "out").exists()


def test_several_bags_share_one_dataset_folder(tmp_path: Path) -> None:
    out = tmp_path / "dataset"
    bag_to_dataset(write_bag(tmp_path / "a", StoragePlugin.SQLITE3), out)
    summary = bag_to_dataset(write_bag(tmp_path / "b", StoragePlugin.MCAP, compressed=True), out)
    assert summary["splits"] == {"train": 3, "test": 1}
    with pytest.raises(BagError, match="a_0 exists already"):
        bag_to_dataset(tmp_path / "a", out)


def test_image_size_resizes_frames(tmp_path: Path) -> None:
    bag = write_bag(tmp_path / "run", StoragePlugin.SQLITE3)
    bag_to_dataset(bag, tmp_path / "out", image_size=(16, 12))
    assert cv2.imread(str(tmp_path / "out" / "run_0" / "0.jpg")).shape == (12, 16, 3)


def test_missing_topic_lists_the_topics_of_the_bag(tmp_path: Path) -> None:
    bag = write_bag(tmp_path / "no_odom", StoragePlugin.MCAP, topics=(IMAGE_TOPIC,))
    with pytest.raises(BagError, match="no topic /odom; the bag has:") as info:
        bag_to_dataset(bag, tmp_path / "out")
    assert str(bag) in str(info.value) and "/rosout_dummy (std_msgs/msg/String)" in str(info.value)
    assert not (tmp_path / "out").exists()


def test_out_of_order_stamps_name_the_topic_and_index(tmp_path: Path) -> None:
    bag = write_bag(tmp_path / "jumpy", StoragePlugin.SQLITE3, odom_stamp_offset={30: -200_000_000})
    with pytest.raises(BagError, match="out of order on topic /odom at message 30") as info:
        bag_to_dataset(bag, tmp_path / "out")
    assert str(bag) in str(info.value)
    # the receive times are in order, so the bag converts with them
    assert len(bag_to_dataset(bag, tmp_path / "out", time_source="bag")["trajectories"]) == 2


def test_no_overlap_between_topics_is_an_error(tmp_path: Path) -> None:
    offsets = {i: 60 * 10**9 for i in range(241)}  # odometry stamped a minute later
    bag = write_bag(tmp_path / "late", StoragePlugin.SQLITE3, odom_stamp_offset=offsets)
    with pytest.raises(BagError, match="no overlap between /oakd/rgb/preview/image_raw"):
        bag_to_dataset(bag, tmp_path / "out")


def test_missing_or_unreadable_bag_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="nothing_here: bag not found"):
        bag_to_dataset(tmp_path / "nothing_here", tmp_path / "out")
    (tmp_path / "not_a_bag").mkdir()
    (tmp_path / "not_a_bag" / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    with pytest.raises(BagError, match="not_a_bag: cannot read the bag"):
        bag_to_dataset(tmp_path / "not_a_bag", tmp_path / "out")


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "mono8"])
def test_image_encodings_decode_to_rgb(encoding: str) -> None:
    msgtype, msg = image_msg(5, T0, compressed=False, encoding=encoding)
    rgb = image_to_rgb(msg, msgtype)
    expected = np.repeat(image_rgb(5)[..., :1], 3, axis=2) if encoding == "mono8" else image_rgb(5)
    np.testing.assert_array_equal(rgb, expected)


def test_row_padding_is_dropped() -> None:
    rgb = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    padded = np.zeros((2, 12), dtype=np.uint8)
    padded[:, :9] = rgb.reshape(2, 9)
    msg = TYPES.types["sensor_msgs/msg/Image"](header=header(T0), height=2, width=3,
                                               encoding="rgb8", is_bigendian=0, step=12,
                                               data=padded.ravel())
    np.testing.assert_array_equal(image_to_rgb(msg, "sensor_msgs/msg/Image"), rgb)


def test_unsupported_encoding_is_a_clear_error(tmp_path: Path) -> None:
    msgtype, msg = image_msg(0, T0, compressed=False, encoding="yuv422")
    with pytest.raises(BagError, match="unsupported image encoding 'yuv422'"):
        image_to_rgb(msg, msgtype)


@pytest.mark.parametrize("yaw", [0.0, 0.5, math.pi / 2, -2.0, 3.0])
def test_yaw_from_quaternion(yaw: float) -> None:
    assert yaw_from_quaternion(0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)) == pytest.approx(yaw)


def test_split_motion_cuts_long_stops_and_reversals_only() -> None:
    """4 Hz, 0.1 m per frame forward, except: a 0.5 s pause (kept), a 2 s stop, a reversal."""
    steps = [0.1] * 5 + [0.0] * 2 + [0.1] * 5 + [0.0] * 8 + [0.1] * 5 + [-0.1] * 3 + [0.1] * 4
    x = np.concatenate([[0.0], np.cumsum(steps)])
    position = np.stack([x, np.zeros_like(x)], axis=1)
    pieces = split_motion(position, np.zeros(len(x)), rate_hz=4.0)
    stop_end = 5 + 2 + 5 + 8  # frame where the long stop ends
    reverse_end = stop_end + 5 + 3
    assert pieces == [
        (0, 13), *[(k, k + 1) for k in range(13, stop_end)],  # stop frames on their own
        (stop_end, stop_end + 6), *[(k, k + 1) for k in range(stop_end + 6, reverse_end)],
        (reverse_end, len(x)),
    ]


def test_cli_arguments_reach_the_conversion(tmp_path: Path, capsys) -> None:
    bag = write_bag(tmp_path / "cli", StoragePlugin.MCAP, compressed=True)
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args([str(bag), str(tmp_path / "out"), "--rate", "2", "--min-duration",
                              "3", "--image-size", "16", "12", "--name", "bot"])
    assert main(args) == 0
    assert "cli_0: 11 frames" in capsys.readouterr().out  # 0 .. 5 s at 2 Hz
    config = yaml.safe_load((tmp_path / "out" / "data_config.yaml").read_text())
    assert config["name"] == "bot" and config["metric_waypoint_spacing"] == 0.25
    assert config["waypoint_spacing"] == 1
    args = parser.parse_args([str(bag), str(tmp_path / "out"), "--odom-topic", "/wheel_odom"])
    with pytest.raises(BagError, match="no topic /wheel_odom"):
        main(args)
    assert cli_main(["bag2dataset", str(bag), str(tmp_path / "out"), "--odom-topic", "/wheel_odom"]) == 2
    assert "no topic /wheel_odom" in capsys.readouterr().err
