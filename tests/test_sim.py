"""Tests of flownav_minimal.sim: scenes, the robot's motion and collisions, the expert, make-sample.

Most collision tests use ``room_scene``: a 4 x 4 m room whose floor spans [0.5, 4.5]^2 inside
0.5 m walls, with obstacles placed by hand, so the answers (where the robot must stop, what it
hits, how far the camera is from a wall) are known in advance. Nothing here is timed: render
speed is reported by ``python -m flownav_minimal bench``, not tested.
"""

from __future__ import annotations

import argparse
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from flownav_minimal.data import GNMDataset, TrajectoryData, load_data_config, read_split
from flownav_minimal.sim import (
    Expert,
    ExpertConfig,
    Pose,
    World,
    generate_scene,
    plan_path,
    room_scene,
)
from flownav_minimal.sim.scene import GLASS_RGBA, ROBOT_RADIUS, OccupancyGrid, Part
from flownav_minimal.sim.world import (
    CAMERA_FORWARD,
    FRONTAL_SPEED,
    RECOVER_TIME_S,
    STUCK_TIME_S,
    unicycle,
)

WALL_X = 4.5  # the inner face of the east wall of room_scene(4, 4)


def obstacle_room() -> World:
    """room_scene(4, 4) with a box, a glass panel and one thin table leg, far from each other."""
    parts = [
        Part("box", (1.5, 3.5, 0.3), (0.3, 0.3, 0.3), "box", rgba=(0.8, 0.2, 0.2, 1.0)),
        Part("box", (3.5, 3.5, 0.6), (0.01, 0.5, 0.6), "glass", rgba=GLASS_RGBA),
        Part("cylinder", (2.5, 1.5, 0.35), (0.02, 0.35), "table", rgba=(0.4, 0.3, 0.2, 1.0)),
    ]
    return World(room_scene(4.0, 4.0, parts))


def drive(world: World, v: float, w: float, seconds: float):
    """Step at (v, w) for ``seconds``; returns the list of StepResults."""
    return [world.step(v, w, render=False) for _ in range(int(round(seconds / world.dt)))]


# ---- determinism -------------------------------------------------------------------------------


def test_same_seed_gives_identical_scenes_images_and_poses() -> None:
    assert generate_scene(11) == generate_scene(11)
    assert generate_scene(11) != generate_scene(12)
    runs = []
    for _ in range(2):
        world = World(generate_scene(11, rows=1, cols=2))
        images = [world.reset(seed=3)]
        poses = [world.pose]
        for k in range(30):
            image, pose, _ = world.step(0.25, 0.8 * math.sin(0.2 * k))
            images.append(image)
            poses.append(pose)
        world.close()
        runs.append((np.stack(images), np.array(poses)))
    assert np.array_equal(runs[0][0], runs[1][0])
    assert np.array_equal(runs[0][1], runs[1][1])
    assert runs[0][0].shape == (31, 96, 96, 3) and runs[0][0].dtype == np.uint8
    assert len({img.tobytes() for img in runs[0][0][::10]}) > 1  # the view changes as it drives


def test_same_seed_gives_the_same_expert_run() -> None:
    world = World(generate_scene(5, rows=1, cols=2))
    poses = []
    for _ in range(2):
        world.reset(seed=1, render=False)
        expert = Expert(world, seed=9)
        result = expert.drive_to(expert.sample_goal(3.0), render=False)
        poses.append(result.position)
    assert result.reached
    assert np.array_equal(poses[0], poses[1])


# ---- motion ------------------------------------------------------------------------------------


def test_unicycle_drives_a_full_circle_back_to_the_start() -> None:
    start = Pose(1.0, 2.0, 0.3)
    w = 0.5
    end = unicycle(start, 0.2, w, 2 * math.pi / w)
    assert end.x == pytest.approx(1.0, abs=1e-9) and end.y == pytest.approx(2.0, abs=1e-9)
    half = unicycle(start, 0.2, w, math.pi / w)  # diameter 2 v / w = 0.8 m away
    assert math.hypot(half.x - 1.0, half.y - 2.0) == pytest.approx(0.8)


def test_free_driving_follows_the_commanded_arc() -> None:
    world = World(room_scene(4.0, 4.0))
    world.reset(pose=(1.5, 2.5, 0.0), render=False)
    _, pose, collision = world.step(0.3, 0.5, render=False, dt=1.0)
    expected = unicycle(Pose(1.5, 2.5, 0.0), 0.3, 0.5, 1.0)
    assert collision is None
    assert np.allclose(pose, expected, atol=1e-9)
    assert world.time == pytest.approx(1.0)


# ---- collisions --------------------------------------------------------------------------------


def test_planted_overlap_is_detected_and_never_deepened() -> None:
    world = obstacle_room()
    world.reset(pose=(1.5, 3.1, math.pi / 2), render=False)  # box face y=3.2: 7 cm overlap
    assert world.in_collision()
    _, pose, collision = world.step(0.0, 0.0, render=False)
    assert collision is not None and collision.category == "box"
    for _ in range(20):  # pushing further in is refused
        _, pose, _ = world.step(0.3, 0.0, render=False)
    assert pose.y == pytest.approx(3.1)
    drive(world, -0.3, 0.0, 1.0)  # backing out is allowed
    assert not world.in_collision()
    assert world.collision_counts()["minor"] + world.collision_counts()["major"] == 1


@pytest.mark.parametrize("target, heading, category, stop", [
    ((4.0, 2.5), 0.0, "wall", WALL_X - ROBOT_RADIUS),  # stops before the east wall
    ((3.0, 3.5), 0.0, "glass", 3.49 - ROBOT_RADIUS),  # the glass panel is solid
    ((2.0, 1.5), 0.0, "table", 2.48 - ROBOT_RADIUS),  # so is a 4 cm table leg
])
def test_driving_into_an_obstacle_stops_at_it_and_is_a_frontal_crash(
    target: tuple[float, float], heading: float, category: str, stop: float
) -> None:
    world = obstacle_room()
    world.reset(pose=(target[0] - 1.0, target[1], heading), render=False)
    results = drive(world, 0.3, 0.0, 5.0)
    hits = [r.collision for r in results if r.collision is not None]
    assert hits and hits[0].category == category
    assert hits[0].major and hits[0].reason == "frontal"
    x = max(r.pose.x for r in results)
    assert stop - 0.03 < x <= stop + 1e-6  # within one 2 cm sub-step, never through
    assert world.collision_counts() == {"minor": 0, "major": 1}


def test_pushing_slowly_against_a_wall_for_more_than_10_s_is_major() -> None:
    world = World(room_scene(4.0, 4.0))
    world.reset(pose=(WALL_X - ROBOT_RADIUS - 0.002, 2.5, 0.0), render=False)  # 2 mm away
    slow = 0.5 * FRONTAL_SPEED  # too slow to be a crash
    drive(world, slow, 0.0, STUCK_TIME_S - 1.0)
    (event,) = world.events
    assert not event.major and event.end_time is None
    drive(world, slow, 0.0, 2.0)
    assert event.major and event.reason == "stuck"
    assert world.collision_counts() == {"minor": 0, "major": 1}


@pytest.mark.parametrize("offset", [0.10, 0.13])
def test_a_robot_grazing_a_corner_slides_round_it_and_on_along_the_face(offset: float) -> None:
    # obstacle_room's box spans x, y in [1.2, 1.8] x [3.2, 3.8]; driving along +x with the
    # centre `offset` below its lower face, the robot's side catches the corner (1.2, 3.2). The
    # straight slide along the contact's tangent overlaps the corner by a fraction of a mm, and
    # sliding on along the face it then touches does too; rejected, they pinned the robot there
    # until it became a "stuck" crash.
    world = obstacle_room()
    world.reset(pose=(0.8, 3.2 - offset, 0.0), render=False)
    results = drive(world, 0.25, 0.0, 6.0)
    assert any(r.collision is not None for r in results)
    assert results[-1].pose.x > 1.8 + ROBOT_RADIUS  # past the box
    assert 3.2 - offset - 0.08 < results[-1].pose.y <= 3.2 - ROBOT_RADIUS + 1e-6  # pushed aside, not through
    assert world.collision_counts()["major"] == 0


def test_a_glancing_contact_the_robot_recovers_from_is_minor() -> None:
    world = World(room_scene(4.0, 4.0))
    # 60 degrees off the wall normal: the contact is outside the frontal sector, so the robot
    # slides along the wall instead of stopping
    world.reset(pose=(WALL_X - 0.4, 1.5, math.radians(60)), render=False)
    results = drive(world, 0.3, 0.0, 3.0)
    assert any(r.collision is not None for r in results)
    assert max(r.pose.x for r in results) <= WALL_X - ROBOT_RADIUS + 1e-6
    assert results[-1].pose.y > 1.5 + 0.5  # it slid along the wall
    world.step(0.0, 0.0, render=False, dt=0.1)
    drive(world, 0.0, 1.0, 2.0)  # turn in place, away from the wall ...
    drive(world, 0.0, 0.0, RECOVER_TIME_S + 0.5)  # ... and stay free for a while
    (event,) = world.events
    assert not event.major and event.end_time is not None
    assert world.collision_counts() == {"minor": 1, "major": 0}


# ---- rendering ---------------------------------------------------------------------------------


def test_depth_of_a_wall_straight_ahead_is_its_distance_from_the_camera() -> None:
    world = World(room_scene(4.0, 4.0))
    world.reset(pose=(WALL_X - 1.5, 2.5, 0.0), render=False)
    depth = world.render_depth()
    assert depth.shape == (96, 96) and depth.dtype == np.float32
    centre = depth[46:50, 46:50]
    assert np.allclose(centre, 1.5 - CAMERA_FORWARD, atol=0.02)
    assert world.render().shape == (96, 96, 3)


def test_top_down_map_has_the_scene_extent_and_shows_walls_and_obstacles() -> None:
    world = obstacle_room()
    img = world.top_down_map(pixels_per_metre=20)
    assert img.shape == (100, 100, 3) and img.dtype == np.uint8
    assert world.map_extent == (0.0, 5.0, 0.0, 5.0)

    def pixel(x: float, y: float) -> np.ndarray:  # row 0 is the top (y = 5)
        return img[int((5.0 - y) * 20), int(x * 20)]

    assert np.all(pixel(0.25, 2.5) == 90)  # wall grey
    assert np.allclose(pixel(1.5, 3.5), (204, 51, 51), atol=2)  # the red box
    assert not np.allclose(pixel(2.5, 2.5), pixel(0.25, 2.5))  # floor


# ---- occupancy and planning --------------------------------------------------------------------


def test_occupancy_grid_marks_thin_parts_and_measures_clearance() -> None:
    world = obstacle_room()
    grid = world.occupancy()
    assert grid.occupied[grid.to_cell(2.5, 1.5)]  # the 4 cm leg
    assert grid.occupied[grid.to_cell(3.5, 3.5)]  # the 2 cm glass
    assert grid.occupied[grid.to_cell(0.2, 2.5)] and not grid.occupied[grid.to_cell(1.0, 2.5)]
    assert grid.clearance_at(1.0, 2.5) == pytest.approx(0.5, abs=0.06)  # 0.5 m from the west wall
    # free_ahead: the west wall's face is 0.5 m west of (1.0, 2.5); a disc of radius 0.2 driving
    # west touches it after about 0.3 m; driving east the 1 m limit comes first
    ahead = grid.free_ahead(np.array([[1.0, 2.5], [1.0, 2.5]]), np.array([math.pi, 0.0]), radius=0.2)
    assert ahead[0] == pytest.approx(0.3, abs=0.07) and ahead[1] == 1.0


def test_plan_path_goes_around_an_obstacle_and_reports_unreachable_goals() -> None:
    wall = Part("box", (2.5, 2.5, 0.5), (0.1, 1.5, 0.5), "box")  # 3 m long, in the middle
    grid = World(room_scene(4.0, 4.0, [wall])).occupancy()
    path = plan_path(grid, (1.5, 2.5), (3.5, 2.5))
    assert path is not None
    assert np.allclose(path[0], (1.5, 2.5)) and np.allclose(path[-1], (3.5, 2.5))
    clear = grid.clearance_at_points(path[1:-1])
    assert clear.min() >= 0.25 - 1e-6  # the inflation by the robot radius + margin
    assert np.abs(path[:, 1] - 2.5).max() > 1.5  # it went round an end of the wall
    sealed = Part("box", (2.5, 2.5, 0.5), (0.1, 2.5, 0.5), "box")  # wall to wall
    grid = World(room_scene(4.0, 4.0, [sealed])).occupancy()
    assert plan_path(grid, (1.5, 2.5), (3.5, 2.5)) is None


def test_generated_scenes_keep_every_corridor_reachable() -> None:
    for seed in range(6):
        scene = generate_scene(seed)
        grid = OccupancyGrid.from_parts(scene.parts, scene.size)
        reachable = grid.reachable(0.25)
        assert all(reachable[grid.to_cell(x, y)] for x, y in scene.waypoints), seed
        kinds = {p.category for p in scene.parts}
        assert {"floor", "wall", "poster"} <= kinds


# ---- the expert --------------------------------------------------------------------------------


def test_expert_reaches_its_goal_on_at_least_95_percent_of_routes() -> None:
    reached, routes, majors = 0, 0, 0
    for scene_seed in range(5):
        world = World(generate_scene(100 + scene_seed))
        for k in range(4):
            world.reset(seed=k, render=False)
            expert = Expert(world, seed=10 * scene_seed + k)
            result = expert.drive_to(expert.sample_goal(3.0, 8.0), render=False)
            routes += 1
            reached += result.reached
            majors += result.collisions["major"]
    assert routes == 20
    assert reached / routes >= 0.95
    assert majors == 0


def test_close_calls_stop_just_short_of_an_obstacle_and_are_flagged() -> None:
    """A close call steers at the nearest obstacle and stops a few centimetres short of it,
    which the expert's own driving never does; its frames are flagged perturbed, and the
    route still reaches its goal with no major collision."""
    closest, flagged = {}, {}
    for share in (0.0, 1.0):
        world = World(generate_scene(3, rows=1, cols=2))
        world.reset(seed=0, render=False)
        expert = Expert(world, ExpertConfig(close_call_share=share, perturb_rate=0.25), seed=1)
        result = expert.drive_to(expert.sample_goal(4.0), record_every=1, render=False)
        assert result.reached and result.collisions["major"] == 0
        assert result.close_calls == (result.perturbations if share else 0)
        clearance = expert.grid.clearance_at_points(result.position) - ROBOT_RADIUS  # (T,)
        closest[share] = float(clearance.min())
        flagged[share] = float(np.mean(result.perturbed))
    assert closest[1.0] < 0.08 < closest[0.0]
    assert flagged[1.0] > flagged[0.0]


def test_noise_makes_repeated_routes_differ_and_noiseless_ones_agree() -> None:
    world = World(generate_scene(3, rows=1, cols=2))
    world.reset(seed=0, render=False)
    start = world.pose
    goal = Expert(world, seed=0).sample_goal(4.0)
    ends = {}
    for name, config, seeds in (("noisy", ExpertConfig(), (1, 2)),
                                ("clean", ExpertConfig.noiseless(), (1, 2))):
        paths = []
        for seed in seeds:
            world.reset(pose=start, render=False)
            result = Expert(world, config, seed=seed).drive_to(goal, render=False)
            assert result.reached
            paths.append(result.position)
        ends[name] = paths
    assert np.array_equal(ends["clean"][0], ends["clean"][1])
    a, b = ends["noisy"]
    assert len(a) != len(b) or not np.allclose(a, b)
    assert ExpertConfig.noiseless().perturb_rate == 0.0


def test_wander_chains_goals_without_stopping() -> None:
    world = World(generate_scene(2, rows=1, cols=2))
    world.reset(seed=4, render=False)
    result = Expert(world, seed=4).wander(goals=2, record_every=5, render=True)
    assert result.reached
    assert len(result.images) == len(result.poses) >= 12
    assert result.images[0].shape == (96, 96, 3)


# ---- make-sample -------------------------------------------------------------------------------


def test_make_sample_writes_a_dataset_that_the_data_loader_accepts(tmp_path: Path) -> None:
    from flownav_minimal.sim.sample import add_arguments, main

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--out", str(tmp_path), "--seed", "3", "--train-scenes", "1",
                              "--test-scenes", "1", "--routes", "1", "--wanders", "1",
                              "--wander-goals", "1"])
    assert main(args) == 0
    info = json.loads((tmp_path / "scenes.json").read_text())
    train_seeds = [e["seed"] for e in info["train"]]
    test_seeds = [e["seed"] for e in info["test"]]
    assert train_seeds == [3000] and test_seeds == [3500]
    specs = load_data_config(tmp_path / "gnm")
    assert specs["train"][0].metric_waypoint_spacing == info["dataset"]["metric_waypoint_spacing"]
    assert 0.02 < info["dataset"]["metric_waypoint_spacing"] < 0.1  # 0.3 m/s at 4 Hz, and turns
    train_names = read_split(specs["train"][0].split_folder)
    test_names = read_split(specs["test"][0].split_folder)
    assert all(n.startswith("train_scene3000_") for n in train_names)
    assert all(n.startswith("test_scene3500_") for n in test_names)
    for split in ("train", "test"):
        dataset = GNMDataset(specs[split], cache_dir=tmp_path / "cache")
        assert len(dataset) > 0
        sample = dataset[len(dataset) // 2]
        assert sample["obs"].shape == (12, 96, 96) and sample["actions"].shape == (8, 2)
    assert (tmp_path / "README.md").read_text().startswith("# data/sample")
    assert info["totals"]["expert_reached"] == info["totals"]["expert_routes"] == 4
    # GNM geometry: a waypoint step of about 0.25 m is several 4 Hz frames
    ws = specs["train"][0].waypoint_spacing
    assert 0.2 <= ws * info["dataset"]["metric_waypoint_spacing"] <= 0.3
    # every frame says whether a perturbation burst drove into it, matching the run's count
    flags = [TrajectoryData.load(tmp_path / "gnm" / n).perturbed for n in train_names + test_names]
    assert all(f is not None and f.dtype == bool and not f[0] for f in flags)
    runs = [t for e in info["train"] + info["test"] for t in e["trajectories"]]
    assert (sum(t["perturbations"] for t in runs) > 0) == any(f.any() for f in flags)
    # every frame records how far the robot could drive straight on (TrainConfig.near_obstacle_repeat)
    for name in train_names + test_names:
        t = TrajectoryData.load(tmp_path / "gnm" / name)
        assert t.free_ahead is not None and t.free_ahead.shape == t.yaw.shape
        assert ((0.0 <= t.free_ahead) & (t.free_ahead <= 1.0)).all()
    # a second run replaces its own output, and gives the same trajectories
    first = (tmp_path / "gnm" / train_names[0] / "traj_data.pkl").read_bytes()
    assert main(args) == 0
    assert (tmp_path / "gnm" / train_names[0] / "traj_data.pkl").read_bytes() == first


def test_routes_of_a_scene_share_their_start_and_head_different_ways(tmp_path: Path) -> None:
    from flownav_minimal.sim.sample import make_sample

    make_sample(tmp_path, seed=5, train_scenes=1, test_scenes=0, routes=3, wanders=0, quiet=True)
    routes = [TrajectoryData.load(p) for p in sorted((tmp_path / "gnm").glob("train_*_route*"))]
    assert len(routes) == 3
    starts = np.array([r.position[0] for r in routes])
    goals = np.array([r.position[-1] for r in routes])
    assert np.abs(starts - starts[0]).max() < 1e-9  # one start pose for every route
    # ROUTE_DISTANCE away where the scene allows it (this one is 12 x 6 m), far in any case
    assert all(np.linalg.norm(g - starts[0]) > 2.0 for g in goals)
    gaps = [np.linalg.norm(goals[i] - goals[j]) for i in range(3) for j in range(i)]
    assert min(gaps) > 1.0  # the goals are spread out, not one goal three times
    first_step = np.linalg.norm(routes[0].position[4] - routes[0].position[0])
    assert first_step > 0.1  # the start faces the first route: it drives at once


def test_make_sample_refuses_to_replace_a_foreign_folder(tmp_path: Path) -> None:
    from flownav_minimal.sim.sample import make_sample

    (tmp_path / "gnm").mkdir()
    (tmp_path / "gnm" / "keep.txt").write_text("not ours")
    with pytest.raises(FileExistsError):
        make_sample(tmp_path, train_scenes=1, test_scenes=0, quiet=True)
    assert (tmp_path / "gnm" / "keep.txt").is_file()


def test_make_sample_replaces_what_a_stopped_run_of_its_own_left(tmp_path: Path) -> None:
    """The dataset folder is marked as make-sample's before any scene is recorded, so a run
    stopped halfway does not block the next; options that cannot work are refused first."""
    from flownav_minimal.cli import CommandError
    from flownav_minimal.sim.sample import _prepare, make_sample

    assert _prepare(tmp_path, overwrite=False) == {}
    gnm = tmp_path / "gnm"
    (gnm / "half_written_traj").mkdir()  # what a stopped run leaves
    assert _prepare(tmp_path, overwrite=False) == {} and not (gnm / "half_written_traj").exists()
    with pytest.raises(CommandError, match="--train-scenes 0"):
        make_sample(tmp_path / "other", train_scenes=0, test_scenes=0, quiet=True)
    assert not (tmp_path / "other").exists()


def test_a_stopped_make_sample_resumes_with_the_scenes_it_finished(tmp_path: Path, monkeypatch) -> None:
    """Stopped after its first scene, make-sample run again with the same options records only
    the others, and writes what an unstopped run writes; other options start afresh."""
    from flownav_minimal.sim import sample

    kwargs = dict(seed=4, train_scenes=2, test_scenes=0, routes=1, wanders=0, quiet=True)
    whole = sample.make_sample(tmp_path / "whole", **kwargs)
    recorded = []
    real = sample.record_scene

    def stopped(scene_seed, *args):
        if recorded:
            (tmp_path / "part" / "gnm" / f"train_scene{scene_seed:04d}_route0").mkdir()  # half written
            raise KeyboardInterrupt
        recorded.append(scene_seed)
        return real(scene_seed, *args)

    monkeypatch.setattr(sample, "record_scene", stopped)
    with pytest.raises(KeyboardInterrupt):
        sample.make_sample(tmp_path / "part", **kwargs)
    assert recorded == [4000] and not (tmp_path / "part" / "scenes.json").exists()

    def counted(scene_seed, *args):
        recorded.append(scene_seed)
        return real(scene_seed, *args)

    monkeypatch.setattr(sample, "record_scene", counted)
    resumed = sample.make_sample(tmp_path / "part", **kwargs)
    assert recorded == [4000, 4001]  # the finished scene was kept
    assert resumed["train"] == whole["train"] and resumed["totals"] == whole["totals"]
    name = "train_scene4001_route0/traj_data.pkl"
    assert (tmp_path / "part" / "gnm" / name).read_bytes() == (tmp_path / "whole" / "gnm" / name).read_bytes()
    assert not (tmp_path / "part" / sample.PROGRESS).exists()
    # a finished dataset, or other options, are made again from the start
    sample.make_sample(tmp_path / "part", **{**kwargs, "train_scenes": 1})
    assert recorded == [4000, 4001, 4000]


def test_gl_backend_is_egl_or_osmesa() -> None:
    assert os.environ["MUJOCO_GL"] in ("egl", "osmesa")


# ---- the committed sample ----------------------------------------------------------------------

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample"


@pytest.mark.skipif(not (SAMPLE / "scenes.json").is_file(), reason="data/sample not generated")
def test_committed_sample_fits_its_budget_and_loads(tmp_path: Path) -> None:
    def megabytes(folder: Path) -> float:
        return sum(p.stat().st_size for p in folder.rglob("*")
                   if p.is_file() and ".flownav_cache" not in p.parts) / 1e6

    info = json.loads((SAMPLE / "scenes.json").read_text())
    budget = megabytes(SAMPLE / "gnm")
    if (SAMPLE / "depth_prior").is_dir():
        prior = megabytes(SAMPLE / "depth_prior")
        assert prior <= 12.0
        budget += prior
    assert budget <= 25.0
    assert not {e["seed"] for e in info["train"]} & {e["seed"] for e in info["test"]}
    specs = load_data_config(SAMPLE / "gnm")
    test = GNMDataset(specs["test"], cache_dir=tmp_path)
    assert len(test) > 0 and test[0]["obs"].shape == (12, 96, 96)


# ---- the depth prior ---------------------------------------------------------------------------


def test_depth_metrics_known_answers() -> None:
    from flownav_minimal.depth_prior import depth_metrics

    target = np.full((2, 4, 4), 2.0)
    assert depth_metrics(target, target) == {"abs_rel": 0.0, "delta1": 1.0}
    assert depth_metrics(2 * target, target) == {"abs_rel": 1.0, "delta1": 0.0}
    assert depth_metrics(1.2 * target, target) == pytest.approx({"abs_rel": 0.2, "delta1": 1.0})
    mixed = depth_metrics(np.concatenate([target, 2 * target]), np.concatenate([target, target]))
    assert mixed == pytest.approx({"abs_rel": 0.5, "delta1": 0.5})


def test_default_prior_has_the_small_presets_backbone() -> None:
    from flownav_minimal.depth_prior import PriorSizes, prior_config
    from flownav_minimal.model import FlowNavConfig

    small, sizes = FlowNavConfig.preset("small"), PriorSizes()
    assert (small.depth_hidden_size, small.depth_num_layers, small.depth_num_heads,
            small.depth_patch_size, small.depth_pretrain_size) == (
        sizes.hidden_size, sizes.num_layers, sizes.num_heads, sizes.patch_size,
        sizes.pretrain_size)
    backbone = prior_config(sizes).backbone_config
    assert backbone.out_indices == [2, 3, 5, 6]  # the last one, FlowNav's token, is the final layer


def test_saved_depth_prior_reloads_through_transformers_and_gives_the_same_outputs(
    tmp_path: Path,
) -> None:
    import torch
    from safetensors import safe_open

    from flownav_minimal.depth_prior import (
        PriorSizes,
        load_prior,
        pixel_values,
        predict,
        render_pairs,
        save_prior,
        train_depth_prior,
    )
    from flownav_minimal.model import FlowNavConfig
    from flownav_minimal.weights import depth_fields_from_source, load_depth_backbone

    rgb, depth = render_pairs([3], per_scene=6)
    assert rgb.shape == (6, 96, 96, 3) and depth.shape == (6, 96, 96)
    sizes = PriorSizes(hidden_size=32, num_layers=2, num_heads=2, neck_hidden_sizes=(8, 8, 16, 16),
                       fusion_hidden_size=8, head_hidden_size=8)
    model, info = train_depth_prior(rgb, depth, sizes, steps=2, batch_size=3, warmup=1, quiet=True)
    assert info["steps"] == 2
    before = predict(model, rgb)
    assert before.shape == (6, 96, 96) and torch.all(before > 0)
    folder = save_prior(model, tmp_path / "prior", {"prior": {"abs_rel": 0.0}})
    with safe_open(str(folder / "model.safetensors"), "pt") as f:  # stored as float16
        assert all(f.get_tensor(k).dtype == torch.float16 for k in f.keys())
    loaded = load_prior(folder)
    assert next(loaded.parameters()).dtype == torch.float32
    assert torch.equal(predict(loaded, rgb), before)
    from transformers import AutoImageProcessor  # the saved processor does what pixel_values does

    processor = AutoImageProcessor.from_pretrained(str(folder))
    assert torch.allclose(processor(images=rgb[0], return_tensors="pt")["pixel_values"],
                          pixel_values(rgb[:1]), atol=1e-6)
    # FlowNav's own loading path (the one that loads Depth-Anything-V2-Small-hf)
    fields = depth_fields_from_source(str(folder))
    assert fields["depth_hidden_size"] == 32 and fields["depth_patch_size"] == 14
    backbone = load_depth_backbone(FlowNavConfig.preset("tiny", **fields))
    saved = model.backbone.state_dict()
    assert all(torch.equal(v, saved[k]) for k, v in backbone.state_dict().items())


def test_close_range_pairs_face_a_near_obstacle_and_leave_the_random_ones_as_they_were() -> None:
    """near_share turns that share of a scene's pairs into views facing the nearest obstacle
    from within NEAR_BAND of it (the views before a crash); the random pairs stay the pairs
    of near_share 0, from the same random stream."""
    from flownav_minimal.depth_prior import NEAR_BAND, render_pairs

    rgb, depth = render_pairs([3], per_scene=2)
    mixed_rgb, mixed_depth = render_pairs([3], per_scene=6, near_share=2 / 3)
    assert np.array_equal(mixed_rgb[:2], rgb) and np.array_equal(mixed_depth[:2], depth)
    centre = mixed_depth[:, 40:56, 40:56].reshape(len(mixed_depth), -1)
    near_centre = np.median(centre[2:], axis=1)
    # the robot's edge within NEAR_BAND, the camera at its centre, facing within 20 degrees
    assert np.all(near_centre < (NEAR_BAND + 0.17 + 0.1) / np.cos(np.radians(20)))
    assert np.median(near_centre) < np.median(np.median(centre[:2], axis=1))
    with pytest.raises(ValueError, match="near_share"):
        render_pairs([3], per_scene=2, near_share=1.5)


def test_a_depth_priors_metrics_record_the_command_that_made_it(tmp_path: Path) -> None:
    """metrics.json's command, run again, makes the same prior: it names the sample and the
    output folder it was given, and the description loads the prior from where it was saved."""
    import argparse
    import json
    import shlex

    from flownav_minimal.depth_prior import PriorSizes, add_arguments, make_depth_prior

    sample, out = tmp_path / "sample", tmp_path / "priors" / "p1"
    sample.mkdir()
    (sample / "scenes.json").write_text(json.dumps({"train": [{"seed": 3}], "test": [{"seed": 4}]}))
    sizes = PriorSizes(hidden_size=32, num_layers=2, num_heads=2, neck_hidden_sizes=(8, 8, 16, 16),
                       fusion_hidden_size=8, head_hidden_size=8)
    make_depth_prior(sample, out, pairs_per_scene=3, eval_pairs_per_scene=2, steps=1, batch_size=3,
                     seed=5, max_minutes=None, sizes=sizes, quiet=True)
    metrics = json.loads((out / "metrics.json").read_text())
    words = shlex.split(metrics["command"])
    assert words[:4] == ["python", "-m", "flownav_minimal", "train-depth-prior"]
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(words[4:])
    assert (args.sample, args.out) == (sample, out)
    assert (args.pairs_per_scene, args.eval_pairs_per_scene, args.steps, args.batch_size, args.seed) == (3, 2, 1, 3, 5)
    assert f'depth_fields_from_source("{out.as_posix()}")' in metrics["description"]
