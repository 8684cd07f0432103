"""Tests of flownav_minimal.data: safe pickles, trajectories, samples, frame cache, configs.

The synthetic trajectories drive straight at a known heading, and frame t of trajectory k is a
uniform image whose channel k is 40 + 6 t (the others 20), so a returned frame tells which
trajectory and time it came from even after JPEG compression.
"""

from __future__ import annotations

import math
import os
import pickle
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from flownav_minimal.data import (
    DatasetError,
    DatasetSpec,
    GNMDataset,
    TrajectoryData,
    UnsafePickleError,
    crop_and_resize,
    frame_cache_key,
    goal_relative_pose,
    load_data_config,
    load_frame,
    make_split,
    read_split,
    robot_frame_actions,
    safe_load_pickle,
    write_trajectory,
)

FRAME_SIZE = (32, 24)  # (W, H) of written frames: already 4:3
IMAGE_SIZE = (16, 12)  # (W, H) the dataset returns
LEVEL0, LEVEL_STEP = 40, 6


def make_frame(t: int, channel: int, size: tuple[int, int] = FRAME_SIZE) -> np.ndarray:
    image = np.full((size[1], size[0], 3), 20, dtype=np.uint8)
    image[..., channel] = LEVEL0 + LEVEL_STEP * t
    return image


def frame_time(chw: torch.Tensor, channel: int) -> int:
    """Invert make_frame for one (3, H, W) frame."""
    return round((chw[channel].float().mean().item() - LEVEL0) / LEVEL_STEP)


def frame_channel(chw: torch.Tensor) -> int:
    return int(chw.float().mean(dim=(1, 2)).argmax())


def make_trajectory(
    folder: Path, length: int, channel: int = 0, yaw: float = math.pi / 2, step: float = 0.25
) -> Path:
    """A straight drive at heading ``yaw``, ``step`` metres per frame."""
    t = np.arange(length)
    position = np.stack([t * step * math.cos(yaw), t * step * math.sin(yaw)], axis=1)
    images = [make_frame(i, channel) for i in range(length)]
    return write_trajectory(folder, images, position, np.full(length, yaw))


def make_dataset(
    root: Path, lengths: dict[str, int], name: str = "toy", step: float = 0.25, **spec_args
) -> DatasetSpec:
    """Trajectories ``name -> length`` (trajectory k uses colour channel k) plus a train split."""
    for k, (traj, length) in enumerate(lengths.items()):
        make_trajectory(root / traj, length, channel=k, step=step)
    split = root / "splits" / "train"
    split.mkdir(parents=True, exist_ok=True)
    (split / "traj_names.txt").write_text("\n".join(lengths) + "\n")
    return DatasetSpec(name, root, split, metric_waypoint_spacing=step, **spec_args)


def dataset(spec: DatasetSpec | list[DatasetSpec], **kwargs) -> GNMDataset:
    return GNMDataset(spec, image_size=IMAGE_SIZE, **kwargs)


# --------------------------------------------------------------------------------------------
# Safe pickles
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("protocol", [2, 3, 4, 5])
def test_safe_load_pickle_round_trips_numeric_data(tmp_path: Path, protocol: int) -> None:
    data = {
        "position": np.arange(6, dtype=np.float64).reshape(3, 2),
        "yaw": np.array([0.5, 1.5, 2.5], dtype=np.float32),
        "ids": [np.int64(3), np.bool_(True), 1.5, "name", None, (1, 2)],
    }
    path = tmp_path / "traj_data.pkl"
    path.write_bytes(pickle.dumps(data, protocol=protocol))
    loaded = safe_load_pickle(path)
    np.testing.assert_array_equal(loaded["position"], data["position"])
    assert loaded["yaw"].dtype == np.float32
    np.testing.assert_array_equal(loaded["yaw"], data["yaw"])
    assert loaded["ids"] == data["ids"]


class _Exploit:
    """Pickles as a call of ``func(*args)``, which a plain unpickler would run."""

    def __init__(self, func: object, args: tuple) -> None:
        self.func, self.args = func, args

    def __reduce__(self) -> tuple:
        return self.func, self.args


@pytest.mark.parametrize(
    ("make", "refused"),
    [
        (lambda marker: _Exploit(os.system, (f"touch {marker}",)), "system"),
        (lambda marker: _Exploit(eval, (f"open({str(marker)!r}, 'w')",)), "builtins.eval"),
        (lambda marker: _Exploit(subprocess.Popen, (["touch", str(marker)],)), "subprocess.Popen"),
    ],
)
def test_safe_load_pickle_refuses_code(tmp_path: Path, make, refused: str) -> None:
    marker = tmp_path / "pwned"
    path = tmp_path / "traj_data.pkl"
    path.write_bytes(pickle.dumps({"position": make(marker)}))
    with pytest.raises(UnsafePickleError, match=refused) as info:
        safe_load_pickle(path)
    assert str(path) in str(info.value)
    assert not marker.exists()


def test_safe_load_pickle_refuses_object_arrays(tmp_path: Path) -> None:
    path = tmp_path / "x.pkl"
    path.write_bytes(pickle.dumps(np.array([1, "a"], dtype=object)))
    with pytest.raises(UnsafePickleError, match="not numeric"):
        safe_load_pickle(path)


# --------------------------------------------------------------------------------------------
# Trajectories
# --------------------------------------------------------------------------------------------


def _write_pickle(folder: Path, payload: object) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "traj_data.pkl").write_bytes(pickle.dumps(payload))
    return folder


@pytest.mark.parametrize(
    ("payload", "error", "match"),
    [
        (None, FileNotFoundError, "traj_data.pkl: file not found"),
        (b"\x80\x04garbage", DatasetError, "corrupt pickle"),
        ({"position": np.zeros((5, 2)), "yaw": np.zeros(4)}, DatasetError, "5 poses but yaw has 4"),
        ({"position": np.zeros((5, 3)), "yaw": np.zeros(5)}, DatasetError, r"\(T, 2\)"),
        ({"position": np.zeros((5, 2))}, DatasetError, "missing key 'yaw'"),
    ],
)
def test_trajectory_load_errors(tmp_path: Path, payload: object, error: type, match: str) -> None:
    folder = tmp_path / "traj"
    folder.mkdir()
    if isinstance(payload, bytes):
        (folder / "traj_data.pkl").write_bytes(payload)
    elif payload is not None:
        _write_pickle(folder, payload)
    with pytest.raises(error, match=match) as info:
        TrajectoryData.load(folder)
    assert str(folder / "traj_data.pkl") in str(info.value)


@pytest.mark.parametrize("bad", ["position", "yaw"])
def test_trajectory_load_names_first_non_finite_pose(tmp_path: Path, bad: str) -> None:
    data = {"position": np.zeros((8, 2)), "yaw": np.zeros(8)}
    data[bad][5] = np.nan
    data[bad][6] = np.inf
    folder = _write_pickle(tmp_path / "traj", data)
    with pytest.raises(DatasetError, match="non-finite pose at index 5"):
        TrajectoryData.load(folder)


def test_trajectory_load_accepts_upstream_variants(tmp_path: Path) -> None:
    """Lists instead of arrays, and a (T, 1) yaw, as some upstream datasets store them."""
    folder = _write_pickle(tmp_path / "traj", {"position": [[0, 0], [1, 2]], "yaw": [[0.5], [1.0]]})
    traj = TrajectoryData.load(folder)
    assert traj.position.dtype == np.float64 and traj.yaw.shape == (2,)
    np.testing.assert_array_equal(traj.yaw, [0.5, 1.0])


def test_write_trajectory_round_trip(tmp_path: Path) -> None:
    image = np.zeros((24, 32, 3), dtype=np.uint8)
    image[...] = (200, 30, 90)  # RGB
    folder = write_trajectory(tmp_path / "t", [image, image], [[0, 0], [1, 0]], [0.0, 0.1])
    bgr = cv2.imread(str(folder / "1.jpg"))
    np.testing.assert_allclose(bgr.reshape(-1, 3).mean(0), (90, 30, 200), atol=3)
    with (folder / "traj_data.pkl").open("rb") as f:
        raw = pickle.load(f)
    assert raw["position"].dtype == np.float64 and raw["yaw"].dtype == np.float64
    with pytest.raises(ValueError, match="2 images for 3 poses"):
        write_trajectory(tmp_path / "u", [image, image], np.zeros((3, 2)), np.zeros(3))


# --------------------------------------------------------------------------------------------
# Actions and images
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("ws", [1, 2])
def test_actions_of_a_straight_drive_point_forward(ws: int) -> None:
    """Driving along world +y with yaw pi/2 is straight ahead (+x) in the robot frame."""
    step = 0.25 / ws  # metres per frame, so one waypoint is 0.25 m
    t = np.arange(40)
    position = np.stack([np.zeros(40), t * step], axis=1) + (3.0, -1.0)
    actions = robot_frame_actions(position, np.full(40, np.pi / 2), 7, 8, ws, step)
    expected = np.stack([np.arange(1, 9), np.zeros(8)], axis=1)
    assert actions.dtype == np.float32 and actions.shape == (8, 2)
    np.testing.assert_allclose(actions, expected, atol=1e-5)


def test_actions_to_the_left_are_positive_y() -> None:
    """Facing +x (yaw 0) while the path goes to +y: the waypoints lie to the left, +y."""
    position = np.stack([np.zeros(12), 0.5 * np.arange(12)], axis=1)
    actions = robot_frame_actions(position, np.zeros(12), 0, 3, 1, 0.5)
    np.testing.assert_allclose(actions, [[0, 1], [0, 2], [0, 3]], atol=1e-6)


@settings(max_examples=50, deadline=None)
@given(
    theta=st.floats(-math.pi, math.pi),
    shift=st.tuples(st.floats(-100, 100), st.floats(-100, 100)),
    seed=st.integers(0, 2**16),
)
def test_actions_do_not_depend_on_the_world_frame(theta: float, shift: tuple, seed: int) -> None:
    """Rotating and shifting the world (poses and headings alike) leaves the actions unchanged."""
    rng = np.random.default_rng(seed)
    position, yaw = rng.normal(size=(12, 2)), rng.uniform(-math.pi, math.pi, 12)
    c, s = math.cos(theta), math.sin(theta)
    moved = position @ np.array([[c, s], [-s, c]]) + shift  # rows rotated by +theta
    expected = robot_frame_actions(position, yaw, 2, 4, 2, 0.3)
    actual = robot_frame_actions(moved, yaw + theta, 2, 4, 2, 0.3)
    np.testing.assert_allclose(actual, expected, atol=1e-3)


def test_goal_relative_pose_is_the_goal_seen_from_the_robot() -> None:
    """Facing +y at the origin, a goal frame 1 m ahead and 0.5 m to the right (world (0.5, 1)),
    taken facing -x (a left turn of pi/2), in 0.25 m steps: x = 4, y = -2, (cos, sin) = (0, 1)."""
    position = np.array([[0.0, 0.0], [0.5, 1.0]])
    yaw = np.array([np.pi / 2, np.pi])
    pose = goal_relative_pose(position, yaw, 0, 1, 0.25)
    np.testing.assert_allclose(pose, [4.0, -2.0, 0.0, 1.0], atol=1e-6)
    assert pose.dtype == np.float32


def test_the_goal_pose_is_the_waypoint_at_the_goal(tmp_path: Path) -> None:
    """Where the goal lies within the action horizon at a whole step, its (x, y) is that
    waypoint of the sample's own actions; a negative's goal pose is zeros."""
    spec = make_dataset(tmp_path / "toy", {"a": 30, "b": 30}, step=0.125, waypoint_spacing=2)
    ds = dataset(spec)
    checked = 0
    for epoch in range(3):
        ds.set_epoch(epoch)
        for i in range(len(ds)):
            ref, s = ds.locate(i), ds[i]
            if s["negative"]:
                assert not s["goal_pose"].any()
                continue
            offset = frame_time(s["goal"], 0 if ref.trajectory == "a" else 1) - ref.curr
            if offset % 2 == 0 and 1 <= offset // 2 <= 8:
                torch.testing.assert_close(s["goal_pose"][:2], s["actions"][offset // 2 - 1])
                checked += 1
    assert checked > 10


def test_a_flipped_sample_is_the_mirrored_drive(tmp_path: Path) -> None:
    """flip_prob 1: the same sample with every frame mirrored along its width and the y of the
    waypoints and of the goal pose (and the heading change's sine) negated; flip_prob 0 leaves
    every draw as it was, and flip_prob outside [0, 1] is refused by value."""
    yaw = np.linspace(0.0, 1.5, 24)  # a left arc: every waypoint and goal has y > 0
    position = np.cumsum(0.25 * np.stack([np.cos(yaw), np.sin(yaw)], 1), 0)
    write_trajectory(tmp_path / "toy" / "a", [make_frame(t, 0) for t in range(24)], position, yaw)
    (tmp_path / "toy" / "splits" / "train").mkdir(parents=True)
    (tmp_path / "toy" / "splits" / "train" / "traj_names.txt").write_text("a\n")
    spec = DatasetSpec("toy", tmp_path / "toy", tmp_path / "toy" / "splits" / "train", metric_waypoint_spacing=0.25)
    plain, flipped = dataset(spec), dataset(spec, flip_prob=1.0)
    assert (plain[0]["actions"][:, 1] > 0).all() and (flipped[0]["actions"][:, 1] < 0).all()
    assert all(torch.equal(plain[i]["goal"], dataset(spec, flip_prob=0.0)[i]["goal"]) for i in range(len(plain)))
    for i in range(len(plain)):
        p, f = plain[i], flipped[i]
        assert torch.equal(f["obs"], p["obs"].flip(-1)) and torch.equal(f["goal"], p["goal"].flip(-1))
        torch.testing.assert_close(f["actions"], p["actions"] * torch.tensor([1.0, -1.0]))
        torch.testing.assert_close(f["goal_pose"], p["goal_pose"] * torch.tensor([1.0, -1.0, 1.0, -1.0]))
        assert f["distance"] == p["distance"] and f["action_mask"] == p["action_mask"]
    with pytest.raises(ValueError, match="flip_prob 1.5"):
        dataset(spec, flip_prob=1.5)


def test_actions_are_padded_with_the_last_pose() -> None:
    position = np.stack([np.arange(6.0), np.zeros(6)], axis=1)
    actions = robot_frame_actions(position, np.zeros(6), 3, 4, 1, 1.0)
    np.testing.assert_allclose(actions, [[1, 0], [2, 0], [2, 0], [2, 0]])


def test_crop_keeps_the_centre_of_a_wide_odd_sized_image() -> None:
    """161 x 97: the 4:3 crop is 129 wide, starting at column 16."""
    image = np.zeros((97, 161, 3), dtype=np.uint8)
    image[:, :16] = 255
    image[:, 145:] = 255
    out = crop_and_resize(image, (20, 15))
    assert out.shape == (15, 20, 3) and out.max() == 0
    image[:, 16] = 255  # first kept column
    assert crop_and_resize(image, (20, 15)).max() > 0


def test_crop_keeps_the_centre_of_a_tall_image() -> None:
    """40 x 100: the 4:3 crop is 30 high, rows 35 to 64."""
    image = np.full((100, 40, 3), 255, dtype=np.uint8)
    image[35:65] = 0
    assert crop_and_resize(image, (8, 6)).max() == 0


# --------------------------------------------------------------------------------------------
# Samples
# --------------------------------------------------------------------------------------------


def test_samples_have_the_documented_layout_and_values(tmp_path: Path) -> None:
    spec = make_dataset(tmp_path / "toy", {"a": 20, "b": 16})
    ds = dataset(spec)
    assert len(ds) == (20 - 3 - 8) + (16 - 3 - 8)
    seen_negative = seen_positive = False
    for epoch in range(3):
        ds.set_epoch(epoch)
        for i in range(len(ds)):
            ref, s = ds.locate(i), ds[i]
            channel = 0 if ref.trajectory == "a" else 1
            assert s["obs"].shape == (12, 12, 16) and s["obs"].dtype == torch.uint8
            assert s["goal"].shape == (3, 12, 16) and s["goal"].dtype == torch.uint8
            assert s["actions"].shape == (8, 2) and s["actions"].dtype == torch.float32
            assert s["distance"].shape == () and s["distance"].dtype == torch.float32
            assert s["action_mask"].dtype == torch.float32 and s["negative"].dtype == torch.bool
            assert s["dataset_index"].dtype == torch.int64 and s["dataset_index"] == 0
            frames = s["obs"].reshape(4, 3, 12, 16)
            assert [frame_time(f, channel) for f in frames] == [ref.curr - 3 + k for k in range(4)]
            expected = torch.stack([torch.arange(1.0, 9.0), torch.zeros(8)], dim=1)
            torch.testing.assert_close(s["actions"], expected, atol=1e-5, rtol=0)
            distance = int(s["distance"])
            if s["negative"]:
                seen_negative = True
                assert frame_channel(s["goal"]) == 1 - channel  # the other trajectory
                assert distance == 20 and s["action_mask"] == 0
            else:
                seen_positive = True
                assert frame_channel(s["goal"]) == channel
                assert frame_time(s["goal"], channel) == ref.curr + distance
                assert 0 < distance <= min(20, (20 if channel == 0 else 16) - ref.curr - 1)
                assert s["action_mask"] == float(3 < distance < 20)
    assert seen_negative and seen_positive


def test_waypoint_spacing_strides_context_and_counts_distance_in_steps(tmp_path: Path) -> None:
    spec = make_dataset(tmp_path / "toy", {"a": 30, "b": 30}, step=0.125, waypoint_spacing=2)
    ds = dataset(spec)
    assert [ds.locate(i).curr for i in range(len(ds) // 2)] == list(range(6, 30 - 16))
    for i in range(len(ds)):
        ref, s = ds.locate(i), ds[i]
        channel = 0 if ref.trajectory == "a" else 1
        frames = s["obs"].reshape(4, 3, 12, 16)
        assert [frame_time(f, channel) for f in frames] == [ref.curr - 6, ref.curr - 4,
                                                            ref.curr - 2, ref.curr]
        # 0.125 m per frame, 2 frames per waypoint, so 1 unit = 0.25 m
        torch.testing.assert_close(s["actions"][:, 0], torch.arange(1.0, 9.0), atol=1e-5, rtol=0)
        if not s["negative"]:
            offset = frame_time(s["goal"], channel) - ref.curr
            assert int(s["distance"]) == offset // 2


def test_actions_over_a_perturbation_are_not_supervised_unless_asked(tmp_path: Path) -> None:
    """A trajectory whose frame 15 was reached under a perturbation burst: every sample whose
    action window (the 8 frames after curr, ws = 1) holds frame 15 keeps its distance label but
    loses its action supervision, unless supervise_perturbations; a trajectory without the
    flag (GNM data) is unchanged."""
    spec = make_dataset(tmp_path / "toy", {"a": 30, "b": 30})
    folder = tmp_path / "toy" / "a"
    traj = TrajectoryData.load(folder)
    flags = np.zeros(30, bool)
    flags[15] = True
    write_trajectory(folder, [make_frame(i, 0) for i in range(30)], traj.position, traj.yaw, flags)
    np.testing.assert_array_equal(TrajectoryData.load(folder).perturbed, flags)
    assert TrajectoryData.load(tmp_path / "toy" / "b").perturbed is None
    masked, kept = dataset(spec), dataset(spec, supervise_perturbations=True)
    seen = 0
    for i in range(len(masked)):
        ref, s, t = masked.locate(i), masked[i], kept[i]
        assert s["distance"] == t["distance"]
        swerve = ref.trajectory == "a" and ref.curr + 1 <= 15 <= ref.curr + 8
        assert s["action_mask"] == (0.0 if swerve else t["action_mask"])
        seen += swerve and bool(t["action_mask"])
    assert seen > 0
    with pytest.raises(DatasetError, match="perturbed must be"):
        with (folder / "traj_data.pkl").open("wb") as f:
            pickle.dump({"position": traj.position, "yaw": traj.yaw, "perturbed": np.zeros(29, bool)}, f)
        TrajectoryData.load(folder)
    with pytest.raises(ValueError, match="perturbed has shape"):
        write_trajectory(tmp_path / "c", [make_frame(0, 0)] * 2, np.zeros((2, 2)), np.zeros(2), [True])
    assert not (tmp_path / "c").exists()  # refused before anything was written


def test_near_miss_stops_are_the_frames_where_a_close_call_stopped(tmp_path: Path) -> None:
    """Frames 8-10 of trajectory a are a close call's approach (perturbed), ending 0.08 m short
    of an obstacle at frame 10: that frame is the one near-miss stop, listed once even when
    near_obstacle_repeat repeats it; frame 9 (still perturbed after it) and a frame with an
    obstacle ahead but no close call (14) are not, nor the stop once another perturbation
    falls in its action window (unless supervised); data without the flags has none."""
    spec = make_dataset(tmp_path / "toy", {"a": 30, "b": 30})
    folder = tmp_path / "toy" / "a"
    traj = TrajectoryData.load(folder)
    ahead, flags = np.ones(30), np.zeros(30, bool)
    flags[8:11] = True
    ahead[9:11], ahead[14] = 0.15, 0.08
    ahead[10] = 0.08
    write_trajectory(folder, [make_frame(i, 0) for i in range(30)], traj.position, traj.yaw, perturbed=flags,
                     free_ahead=ahead)
    for ds in (dataset(spec), dataset(spec, near_obstacle_repeat=3)):
        stops = ds.near_miss_stops()
        assert [(ds.locate(i).trajectory, ds.locate(i).curr) for i in stops] == [("a", 10)]
    assert dataset(spec, near_obstacle_ahead=0.05).near_miss_stops() == []
    flags[13] = True  # another perturbation inside the stop's action window: its actions are not the recovery
    write_trajectory(folder, [make_frame(i, 0) for i in range(30)], traj.position, traj.yaw, perturbed=flags,
                     free_ahead=ahead)
    assert dataset(spec).near_miss_stops() == []
    ds = dataset(spec, supervise_perturbations=True)
    assert [ds.locate(i).curr for i in ds.near_miss_stops()] == [10]
    assert dataset(make_dataset(tmp_path / "plain", {"c": 30})).near_miss_stops() == []


def test_samples_with_an_obstacle_just_ahead_are_repeated_when_asked(tmp_path: Path) -> None:
    """A trajectory whose frames 10-12 record an obstacle 0.1 m ahead (free_ahead): with
    near_obstacle_repeat 3 each of those currs is 3 samples, with their own goal draws; other
    frames, a trajectory without the key (GNM data) and repeat 1 are as before."""
    spec = make_dataset(tmp_path / "toy", {"a": 30, "b": 30})
    folder = tmp_path / "toy" / "a"
    traj = TrajectoryData.load(folder)
    ahead = np.ones(30)
    ahead[10:13] = 0.1
    write_trajectory(folder, [make_frame(i, 0) for i in range(30)], traj.position, traj.yaw, free_ahead=ahead)
    np.testing.assert_array_equal(TrajectoryData.load(folder).free_ahead, ahead)
    assert TrajectoryData.load(tmp_path / "toy" / "b").free_ahead is None
    plain, repeated = dataset(spec), dataset(spec, near_obstacle_repeat=3)
    assert len(repeated) == len(plain) + 2 * 3
    assert repeated.summary()["near_obstacle_samples"] == 9 and plain.summary()["near_obstacle_samples"] == 0
    refs = [repeated.locate(i) for i in range(len(repeated))]
    counts = {}
    for ref in refs:
        counts[(ref.trajectory, ref.curr)] = counts.get((ref.trajectory, ref.curr), 0) + 1
    assert {k for k, n in counts.items() if n == 3} == {("a", 10), ("a", 11), ("a", 12)}
    assert set(counts.values()) == {1, 3}
    copies = [i for i, ref in enumerate(refs) if (ref.trajectory, ref.curr) == ("a", 11)]
    goals = [int(repeated[i]["distance"]) for i in copies] + [bool(repeated[i]["negative"]) for i in copies]
    assert len(set(goals)) > 1  # three draws of the goal, not one sample three times
    assert len(dataset(spec, near_obstacle_repeat=3, near_obstacle_ahead=0.05)) == len(plain)
    with pytest.raises(ValueError, match="near_obstacle_repeat 0"):
        dataset(spec, near_obstacle_repeat=0)
    with pytest.raises(DatasetError, match="free_ahead must be"):
        with (folder / "traj_data.pkl").open("wb") as f:
            pickle.dump({"position": traj.position, "yaw": traj.yaw, "free_ahead": np.full(30, np.nan)}, f)
        TrajectoryData.load(folder)


def test_samples_are_reproducible_and_change_with_the_epoch(tmp_path: Path) -> None:
    spec = make_dataset(tmp_path / "toy", {"a": 30, "b": 30})
    ds, again = dataset(spec), dataset(spec)
    goals = [ds[i]["goal"] for i in range(len(ds))]
    assert all(torch.equal(g, again[i]["goal"]) for i, g in enumerate(goals))
    assert all(torch.equal(g, ds[i]["goal"]) for i, g in enumerate(goals))
    ds.set_epoch(1)
    assert not all(torch.equal(g, ds[i]["goal"]) for i, g in enumerate(goals))
    ds.set_epoch(0)
    assert all(torch.equal(g, ds[i]["goal"]) for i, g in enumerate(goals))
    reseeded = dataset(spec, seed=1)
    assert not all(torch.equal(g, reseeded[i]["goal"]) for i, g in enumerate(goals))


def test_several_datasets_are_concatenated(tmp_path: Path) -> None:
    first = make_dataset(tmp_path / "one", {"a": 14, "b": 14}, name="one")
    second = make_dataset(tmp_path / "two", {"c": 20, "d": 20}, name="two", step=0.5)
    ds = dataset([first, second])
    assert len(ds) == 3 + 3 + 9 + 9
    assert [int(ds[i]["dataset_index"]) for i in (0, 5, 6, 23)] == [0, 0, 1, 1]
    assert ds.locate(6).dataset_name == "two" and ds.locate(6).trajectory == "c"
    summary = ds.summary()
    assert summary["samples"] == 24 and summary["trajectories"] == 4
    assert [d["samples"] for d in summary["datasets"]] == [6, 18]


def test_dataset_pickles_without_its_frames(tmp_path: Path) -> None:
    """DataLoader workers get a small pickle and reopen the memmap themselves."""
    ds = dataset(make_dataset(tmp_path / "toy", {"a": 20, "b": 20}))
    first = ds[3]
    clone = pickle.loads(pickle.dumps(ds))
    assert len(pickle.dumps(ds)) < 20_000
    assert all(torch.equal(first[k], clone[3][k]) for k in first)


# --------------------------------------------------------------------------------------------
# Frame cache
# --------------------------------------------------------------------------------------------


def test_cache_holds_the_decoded_frames_and_is_reused(tmp_path: Path) -> None:
    spec = make_dataset(tmp_path / "toy", {"a": 14, "b": 15})
    ds = dataset(spec)
    info = ds.summary()["datasets"][0]
    cache = Path(info["cache_file"])
    assert info["cache"] == "built" and cache.parent == tmp_path / "toy" / ".flownav_cache"
    frames = np.load(cache, mmap_mode="r")
    assert isinstance(frames, np.memmap) and frames.shape == (29, 12, 16, 3)
    paths = [tmp_path / "toy" / n / f"{t}.jpg" for n, T in (("a", 14), ("b", 15)) for t in range(T)]
    for row, path in enumerate(paths):
        np.testing.assert_array_equal(frames[row], load_frame(path, IMAGE_SIZE)[0])
    again = dataset(spec).summary()["datasets"][0]
    assert again["cache"] == "reused" and again["cache_file"] == str(cache)
    assert {p.name for p in cache.parent.iterdir()} == {cache.name, cache.stem + ".json"}


def test_cache_file_changes_with_every_setting(tmp_path: Path) -> None:
    root = tmp_path / "toy"
    spec = make_dataset(root, {"a": 14, "b": 14, "c": 14})
    cache_dir = tmp_path / "cache"

    def cache_file(spec: DatasetSpec, **kwargs) -> str:
        ds = GNMDataset(spec, cache_dir=cache_dir, **{"image_size": IMAGE_SIZE, **kwargs})
        return ds.summary()["datasets"][0]["cache_file"]

    base = cache_file(spec)
    assert cache_file(spec, image_size=(20, 15)) != base
    (root / "splits" / "train" / "traj_names.txt").write_text("a\nb\n")
    fewer = cache_file(spec)
    assert fewer != base
    spacing = DatasetSpec("toy", root, spec.split_folder, 0.25, waypoint_spacing=2)
    assert cache_file(spacing, context_size=1, len_traj_pred=2) != fewer
    image = root / "a" / "3.jpg"
    st = image.stat()
    os.utime(image, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))
    assert cache_file(spec) != fewer


def test_interrupted_cache_build_leaves_nothing_behind(tmp_path: Path) -> None:
    spec = make_dataset(tmp_path / "toy", {"a": 14, "b": 14})
    bad = tmp_path / "toy" / "b" / "5.jpg"
    good = bad.read_bytes()
    bad.write_bytes(b"not a jpeg at all")
    with pytest.raises(DatasetError, match="5.jpg: cannot decode"):
        dataset(spec)
    assert list((tmp_path / "toy" / ".flownav_cache").iterdir()) == []
    bad.write_bytes(good)
    assert dataset(spec).summary()["datasets"][0]["cache"] == "built"


def test_frame_cache_key_names_a_missing_frame(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="7.jpg"):
        frame_cache_key([tmp_path / "7.jpg"], IMAGE_SIZE, 1)


# --------------------------------------------------------------------------------------------
# Bad input
# --------------------------------------------------------------------------------------------


def test_missing_frame_is_an_error_naming_the_jpg(tmp_path: Path) -> None:
    spec = make_dataset(tmp_path / "toy", {"a": 14, "b": 14})
    (tmp_path / "toy" / "a" / "6.jpg").unlink()
    with pytest.raises(FileNotFoundError, match=r"a/6\.jpg: frame not found"):
        dataset(spec)


def test_empty_frame_is_an_error_naming_the_jpg(tmp_path: Path) -> None:
    spec = make_dataset(tmp_path / "toy", {"a": 14, "b": 14})
    (tmp_path / "toy" / "b" / "0.jpg").write_bytes(b"")
    with pytest.raises(DatasetError, match=r"b/0\.jpg: empty image file"):
        dataset(spec)


def test_short_trajectories_are_skipped_and_counted(tmp_path: Path) -> None:
    spec = make_dataset(tmp_path / "toy", {"a": 14, "b": 11, "c": 12})
    with pytest.warns(UserWarning, match="skipped 1 of 3 trajectories shorter than 12 frames"):
        ds = dataset(spec)
    assert ds.summary()["skipped_short"] == 1 and ds.summary()["trajectories"] == 2
    assert len(ds) == 3 + 1


def test_only_short_trajectories_is_an_error(tmp_path: Path) -> None:
    spec = make_dataset(tmp_path / "toy", {"a": 5, "b": 11})
    with pytest.warns(UserWarning), pytest.raises(DatasetError, match="all 2 trajectories"):
        dataset(spec)


def test_split_errors_name_the_split_file(tmp_path: Path) -> None:
    spec = make_dataset(tmp_path / "toy", {"a": 14, "b": 14})
    names = spec.split_folder / "traj_names.txt"
    names.write_text("a\nmissing_run\n")
    with pytest.raises(FileNotFoundError, match="entry 'missing_run' has no folder") as info:
        dataset(spec)
    assert str(names) in str(info.value)
    names.write_text("\n  \n")
    with pytest.raises(DatasetError, match="lists no trajectories"):
        dataset(spec)
    names.unlink()
    with pytest.raises(FileNotFoundError, match="split file not found"):
        dataset(spec)


def test_grayscale_frames_become_rgb_with_a_counted_warning(tmp_path: Path) -> None:
    spec = make_dataset(tmp_path / "toy", {"a": 14, "b": 14})
    cv2.imwrite(str(tmp_path / "toy" / "a" / "2.jpg"), np.full((24, 32), 130, np.uint8))
    with pytest.warns(UserWarning, match="converted 1 grayscale frames"):
        ds = dataset(spec)
    assert ds.summary()["grayscale_frames"] == 1
    frame = ds[0]["obs"].reshape(4, 3, 12, 16)[2]  # sample 0 has curr 3: frames 0 .. 3
    assert torch.all((frame.float() - 130).abs() <= 2)


def test_frames_of_odd_and_differing_sizes_are_cropped_and_resized(tmp_path: Path) -> None:
    spec = make_dataset(tmp_path / "toy", {"a": 14, "b": 14})
    for t, size in ((0, (161, 97)), (1, (50, 90)), (2, (7, 5))):
        rgb = make_frame(t, 0, size)
        cv2.imwrite(str(tmp_path / "toy" / "a" / f"{t}.jpg"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    frames = dataset(spec)[0]["obs"].reshape(4, 3, 12, 16)
    assert [frame_time(f, 0) for f in frames] == [0, 1, 2, 3]


# --------------------------------------------------------------------------------------------
# Splits and configs
# --------------------------------------------------------------------------------------------


def test_make_split_is_a_seeded_partition(tmp_path: Path) -> None:
    for k in range(10):
        _write_pickle(tmp_path / f"run{k}", {"position": np.zeros((1, 2)), "yaw": np.zeros(1)})
    (tmp_path / "not_a_trajectory").mkdir()
    splits = make_split(tmp_path, tmp_path / "splits", train_fraction=0.8, seed=3)
    assert len(splits["train"]) == 8 and len(splits["test"]) == 2
    assert sorted(splits["train"] + splits["test"]) == [f"run{k}" for k in range(10)]
    assert read_split(tmp_path / "splits" / "train") == splits["train"]
    assert make_split(tmp_path, tmp_path / "again", seed=3) == splits
    assert make_split(tmp_path, tmp_path / "other", seed=4) != splits


def test_load_data_config_reads_an_upstream_style_yaml(tmp_path: Path) -> None:
    (tmp_path / "data_config.yaml").write_text(
        "action_stats: {min: [-1, -2], max: [3, 2]}\nscand: {metric_waypoint_spacing: 0.38}\n"
    )
    config = tmp_path / "nomad.yaml"
    config.write_text(
        yaml.safe_dump({
            "batch_size": 256,  # trainer keys are ignored
            "datasets": {
                "recon": {"data_folder": "data/recon", "train": "splits/recon/train",
                          "test": "splits/recon/test", "metric_waypoint_spacing": 0.25,
                          "end_slack": 3, "goals_per_obs": 1, "negative_mining": True},
                "scand": {"data_folder": "/abs/scand", "train": "/abs/splits/scand/train",
                          "waypoint_spacing": 2},
            },
        })
    )
    specs = load_data_config(config)
    recon, scand = specs["train"]
    assert [s.name for s in specs["test"]] == ["recon"]
    assert recon.data_folder == tmp_path / "data" / "recon"
    assert recon.split_folder == tmp_path / "splits" / "recon" / "train"
    assert recon.metric_waypoint_spacing == 0.25 and recon.end_slack == 3
    assert scand.metric_waypoint_spacing == 0.38 and scand.waypoint_spacing == 2
    assert scand.action_stats.min == (-1.0, -2.0) and scand.action_stats.max == (3.0, 2.0)


@pytest.mark.parametrize(
    ("entry", "match"),
    [
        ({"data_folder": "d", "train": "t", "metric_waypoint_spacing": 1, "typo": 1},
         "unknown key 'typo' in datasets.recon"),
        ({"train": "t", "metric_waypoint_spacing": 1}, "missing required key 'data_folder'"),
        ({"data_folder": "d", "metric_waypoint_spacing": 1}, "missing required key 'train' or"),
        ({"data_folder": "d", "train": "t"}, "missing required key 'metric_waypoint_spacing'"),
        ({"data_folder": "d", "train": "t", "metric_waypoint_spacing": 1, "waypoint_spacing": 0},
         "invalid waypoint_spacing 0"),
    ],
)
def test_load_data_config_names_the_file_and_key(tmp_path: Path, entry: dict, match: str) -> None:
    config = tmp_path / "data.yaml"
    config.write_text(yaml.safe_dump({"datasets": {"recon": entry}}))
    with pytest.raises(ValueError, match=match) as info:
        load_data_config(config)
    assert str(config) in str(info.value)


def test_load_data_config_of_a_dataset_folder_writes_missing_splits(tmp_path: Path) -> None:
    for k in range(5):
        make_trajectory(tmp_path / f"run{k}", 14, step=0.1)
    (tmp_path / "data_config.yaml").write_text(
        "name: mybot\nmetric_waypoint_spacing: 0.1\nwaypoint_spacing: 1\n"
        "action_stats: {min: [-2.5, -4], max: [5, 4]}\n"
    )
    specs = load_data_config(tmp_path)
    (train,), (test,) = specs["train"], specs["test"]
    assert train.name == "mybot" and train.split_folder == tmp_path / "splits" / "train"
    assert len(read_split(train.split_folder)) == 4 and len(read_split(test.split_folder)) == 1
    assert len(dataset(train)) == 4 * 3


def test_load_data_config_of_a_folder_rejects_unknown_keys(tmp_path: Path) -> None:
    path = tmp_path / "data_config.yaml"
    path.write_text("name: x\nmetric_waypoint_spacing: 0.1\nspacing: 2\n")
    with pytest.raises(ValueError, match="unknown key 'spacing'") as info:
        load_data_config(tmp_path)
    assert str(path) in str(info.value)
    path.write_text("name: x\n")
    with pytest.raises(ValueError, match="missing required key 'metric_waypoint_spacing'"):
        load_data_config(tmp_path)
    path.write_text("name: 123\nmetric_waypoint_spacing: 0.1\n")
    (tmp_path / "splits" / "train").mkdir(parents=True)
    (tmp_path / "splits" / "train" / "traj_names.txt").write_text("run0\n")
    with pytest.raises(ValueError, match="invalid name 123") as info:
        load_data_config(tmp_path)
    assert str(path) in str(info.value)


def test_a_dataset_folder_without_a_name_is_named_after_the_folder(tmp_path: Path) -> None:
    folder = tmp_path / "hallway_bot"
    for k in range(2):
        make_trajectory(folder / f"run{k}", 14, step=0.1)
    (folder / "data_config.yaml").write_text("metric_waypoint_spacing: 0.1\n")
    specs = load_data_config(folder)
    assert {spec.name for split in specs.values() for spec in split} == {"hallway_bot"}


def test_load_data_config_takes_spacing_from_the_data_folder(tmp_path: Path) -> None:
    """A datasets YAML may point at a folder written by bag2dataset, with its own config."""
    (tmp_path / "bot").mkdir()
    (tmp_path / "bot" / "data_config.yaml").write_text(
        "name: bot\nmetric_waypoint_spacing: 0.12\naction_stats: {min: [-1, -1], max: [1, 1]}\n"
    )
    config = tmp_path / "data.yaml"
    config.write_text("datasets:\n  bot: {data_folder: bot, test: bot/splits/test}\n")
    (spec,) = load_data_config(config)["test"]
    assert spec.metric_waypoint_spacing == 0.12 and spec.action_stats.max == (1.0, 1.0)


@pytest.mark.parametrize("frame_spacing,frames", [(0.25, 1), (0.125, 2), (0.0579, 4), (0.05, 5), (0.4, 1)])
def test_gnm_waypoint_spacing_makes_steps_of_about_a_quarter_metre(frame_spacing, frames):
    from flownav_minimal.data import gnm_waypoint_spacing

    assert gnm_waypoint_spacing(frame_spacing) == frames
    with pytest.raises(ValueError, match="frame spacing"):
        gnm_waypoint_spacing(0.0)
