"""Closed-loop data (collect): where the expert takes over, what a hand-over trajectory holds, and
that training reads the policy's state as a supervised sample."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from flownav_minimal.closed_loop import EpisodeConfig
from flownav_minimal.collect import CollectConfig, collect, handover_frames, write_dataset
from flownav_minimal.data import GNMDataset, TrajectoryData, load_data_config
from flownav_minimal.navigator import RobotConfig
from flownav_minimal.sim.world import Pose

from .conftest import build_model

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample" / "gnm"


class _Grid:
    """Clearance from a wall along y = 0."""

    def clearance_at(self, x: float, y: float) -> float:
        return abs(y)


def test_handovers_regular_near_obstacles_and_before_a_crash():
    from flownav_minimal.sim.scene import ROBOT_RADIUS

    # 40 frames driving along x; frames 20-29 run within 0.1 m of the wall (robot's edge)
    poses = [Pose(0.05 * k, ROBOT_RADIUS + (0.1 if 20 <= k < 30 else 1.0), 0.0) for k in range(40)]
    config = CollectConfig(every=6, near=0.15)
    rng = np.random.default_rng(0)
    points = handover_frames(poses, "success", _Grid(), context=12, config=config, rng=np.random.default_rng(0))
    first = 12 + int(rng.integers(6))
    assert set(range(first, 40, 6)) <= set(points)
    assert set(range(20, 30, 2)) <= set(points)  # every other near frame
    assert min(points) >= 12 and points == sorted(set(points))
    crash = handover_frames(poses, "major", _Grid(), context=12, config=CollectConfig(every=100, near=0.0),
                            rng=np.random.default_rng(0))
    assert set(range(32, 40)) <= set(crash)
    quiet = handover_frames(poses, "success", _Grid(), 12, CollectConfig(every=100, near=0.0), np.random.default_rng(0))
    offset = int(np.random.default_rng(0).integers(100))
    assert quiet == ([12 + offset] if 12 + offset < 40 else [])  # no near frames, no crash: the regular ones only


def test_collect_config_names_the_bad_field():
    with pytest.raises(ValueError, match="CollectConfig.every=0"):
        CollectConfig(every=0)
    with pytest.raises(ValueError, match="CollectConfig.near=nan"):
        CollectConfig(near=float("nan"))


def test_write_dataset_holds_out_every_tenth_scene(tmp_path):
    spec = load_data_config(SAMPLE)["train"][0]
    entries = [{"scene": s, "outcome": "success", "trajectories": [f"scene{s}_h012"], "skipped": 0}
               for s in range(20)]
    totals = write_dataset(tmp_path, entries, spec)
    test = (tmp_path / "splits" / "test" / "traj_names.txt").read_text().split()
    assert test == ["scene9_h012", "scene19_h012"] and totals["trajectories"] == {"train": 18, "test": 2}
    config = yaml.safe_load((tmp_path / "data_config.yaml").read_text())
    assert config["metric_waypoint_spacing"] == spec.metric_waypoint_spacing
    assert config["waypoint_spacing"] == spec.waypoint_spacing
    assert config["action_stats"] == {"min": list(spec.action_stats.min), "max": list(spec.action_stats.max)}
    from flownav_minimal.cli import CommandError

    with pytest.raises(CommandError, match="no hand-over"):
        write_dataset(tmp_path / "empty", [{"scene": 0, "outcome": "major", "trajectories": [], "skipped": 3}], spec)


def test_collect_writes_handovers_that_train_from_the_policys_state(tmp_path):
    torch.manual_seed(0)
    model = build_model("tiny", image_size=(96, 96), use_depth=False)
    episode = EpisodeConfig(time_limit_factor=0.0, robot=RobotConfig(max_v=0.3, max_w=1.0, rate_hz=4.0))
    out = tmp_path / "closed_loop"
    totals = collect(model, [501], out, SAMPLE, CollectConfig(every=6, expert_frames=40), episode)
    (entry,) = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert entry["scene"] == 501 and entry["outcome"] in ("success", "major", "timeout")
    assert totals["trajectories"]["train"] == len(entry["trajectories"]) >= 1
    spec = load_data_config(out)["train"][0]
    context = model.config.context_size * spec.waypoint_spacing
    for name in entry["trajectories"]:
        traj = TrajectoryData.load(out / name)
        # the policy's frames up to the hand-over are flagged, the expert's drive is not
        assert traj.perturbed[: context + 1].all() and not traj.perturbed[context + 1:].any()
        assert len(traj) >= context + 1 + model.config.len_traj_pred * spec.waypoint_spacing
    # training reads the hand-over frame as a supervised sample, the first of its trajectory
    data = GNMDataset([spec], context_size=model.config.context_size, len_traj_pred=model.config.len_traj_pred,
                      image_size=(96, 96))
    first = [i for i in range(len(data)) if data.locate(i).curr == context]
    # its actions are the expert's: no perturbed frame masks them (a mask of 0 there comes from
    # the goal drawn, a negative or one too near, as with supervise_perturbations)
    masks = [float(data[i]["action_mask"]) for i in first]
    everything = GNMDataset([spec], context_size=model.config.context_size, len_traj_pred=model.config.len_traj_pred,
                            image_size=(96, 96), supervise_perturbations=True)
    assert first and 1.0 in masks and masks == [float(everything[i]["action_mask"]) for i in first]
    # the same command again resumes: no scene is run twice
    again = collect(model, [501], out, SAMPLE, CollectConfig(every=6, expert_frames=40), episode)
    assert again == totals and len((out / "episodes.jsonl").read_text().splitlines()) == 1


def test_a_damaged_resume_log_is_named(tmp_path):
    from flownav_minimal.cli import CommandError

    good = '{"scene": 1, "trajectories": [], "outcome": "major", "skipped": 0}'
    (tmp_path / "episodes.jsonl").write_text(good + '\n{"sce')  # a run killed while writing line 2
    with pytest.raises(CommandError, match=r"episodes.jsonl: line 2 is not a collect entry"):
        collect(build_model("tiny", use_depth=False), [1, 2], tmp_path, SAMPLE, CollectConfig())


def test_collect_in_two_worker_processes_writes_what_one_process_writes(tmp_path):
    torch.manual_seed(0)
    model = build_model("tiny", image_size=(96, 96), use_depth=False)
    episode = EpisodeConfig(time_limit_factor=0.0, robot=RobotConfig(max_v=0.3, max_w=1.0, rate_hz=4.0))
    config = CollectConfig(every=6, expert_frames=40)
    one = collect(model, [501, 502], tmp_path / "one", SAMPLE, config, episode)
    two = collect(model, [501, 502], tmp_path / "two", SAMPLE, config, episode, workers=2)

    def entries(folder):
        return sorted((json.loads(line) for line in (folder / "episodes.jsonl").read_text().splitlines()),
                      key=lambda e: e["scene"])

    assert one == two and entries(tmp_path / "one") == entries(tmp_path / "two")
    name = entries(tmp_path / "one")[0]["trajectories"][0]
    a, b = TrajectoryData.load(tmp_path / "one" / name), TrajectoryData.load(tmp_path / "two" / name)
    assert np.array_equal(a.position, b.position) and len(a) == len(b)
