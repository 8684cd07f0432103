"""``python -m flownav_minimal collect``: closed-loop training data, the DAgger way.

A policy trained on the expert's demonstrations drifts, in closed loop, into states that the
demonstrations never show: too near a wall, off the route, facing a box. There it has no
label to learn from, and a near miss ends the run. This command lets a checkpoint drive
navigation routes in *training* scenes (a topological map recorded by the expert, as
`sim-eval --mode navigate` does) and, at states the policy reached, hands the robot to the
simulator's expert (`sim.Expert`), which drives on to the goal. Each hand-over is one GNM
trajectory (`data.write_trajectory`)::

    frames 0 .. C - 1   the policy's last C frames before the hand-over (C = context_size x
                        the data's waypoint_spacing): context only, flagged ``perturbed`` so that no action
                        window containing them is supervised
    frame  C            the hand-over: the policy's state, the first supervised sample
    frames C + 1 ...    the expert's drive on (at most ``expert_frames``), unflagged

so the sample at frame C is the policy's own state with the expert's way out as its label,
and its context is what the policy saw getting there. Hand-overs are placed every ``every``
frames along the policy's run, at every other frame within ``near`` metres of an obstacle,
and at the last 8 frames before a major collision. Mixed into the training data
(`train --data` with a ``datasets:`` YAML, ``goals_per_obs`` to weight it), these samples
teach the policy what to do where it actually goes.

What it writes (``--out``)::

    <out>/data_config.yaml            metric spacing, waypoint spacing and action_stats of
                                      ``--like``, the dataset the policy was trained on
    <out>/splits/{train,test}/traj_names.txt   every 10th scene's hand-overs are the test split
    <out>/episodes.jsonl              one line per scene: outcome, hand-overs (resume log)
    <out>/<scene>_h<frame>/           0.jpg ... traj_data.pkl

The same command again skips the scenes in episodes.jsonl and rewrites the splits.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import yaml

from . import cli, closed_loop
from .cli import CommandError
from .closed_loop import EpisodeConfig
from .data import load_data_config, write_trajectory
from .model import FlowNav
from .policy import accelerate, torch_threads
from .runs import check_steps, load_model, resolve_checkpoint

TEST_EVERY = 10  # every 10th collected scene is the test split
BEFORE_CRASH = 8  # hand-overs at the last frames before a major collision


@dataclass(frozen=True)
class CollectConfig:
    """Where the expert takes over, and how much of its drive is kept."""

    K: int = 2  # the policy's integration steps
    every: int = 6  # frames (at the data's 4 Hz) between regular hand-overs
    near: float = 0.15  # m between the robot's edge and an obstacle that make a state "near"
    expert_frames: int = 40  # frames of the expert's drive kept after a hand-over

    def __post_init__(self) -> None:
        for name in ("K", "every", "expert_frames"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"CollectConfig.{name}={value!r}: must be an integer >= 1")
        if not (isinstance(self.near, (int, float)) and math.isfinite(self.near) and self.near >= 0):
            raise ValueError(f"CollectConfig.near={self.near!r}: must be a finite number >= 0 (m)")


def policy_run(model: FlowNav, world, config: CollectConfig, episode: EpisodeConfig, rng: np.random.Generator):
    """The expert records a route (its topological map) and the policy drives it from a
    perturbed start, as `closed_loop.navigate_episode`, up to the goal, the first major
    collision or the time limit. Returns (goal, frames, poses, outcome) with a frame and pose
    every record step (the data's rate) up to the end: "success", "major", "timeout", or None
    when the expert found no route."""
    from .sim.sample import RECORD_EVERY

    nav_route = closed_loop.navigation_route(model, world, episode, rng)
    if not nav_route.route.reached:
        return nav_route.goal, [], [], None
    frames, poses = [], []

    def keep(step: int, image: np.ndarray, pose) -> None:
        if step % RECORD_EVERY == 0:
            frames.append(image)
            poses.append(pose)

    run = closed_loop.drive_route(model, world, nav_route, config.K, replace(episode, after_goal_s=0.0), rng,
                                  on_step=keep, stop_on_major=True)
    outcome, _ = closed_loop.route_outcome(run, nav_route.topomap.positions[-1])
    return nav_route.goal, frames, poses, outcome


def handover_frames(poses: list, outcome: str, grid, context: int, config: CollectConfig,
                    rng: np.random.Generator) -> list[int]:
    """The frames of a policy run where the expert takes over (see the module docstring); each
    has `context` frames before it."""
    from .sim.scene import ROBOT_RADIUS

    points = set(range(context + int(rng.integers(config.every)), len(poses), config.every))
    if outcome == "major":
        points |= set(range(max(context, len(poses) - BEFORE_CRASH), len(poses)))
    if config.near > 0:
        near = [k for k in range(context, len(poses))
                if grid.clearance_at(poses[k].x, poses[k].y) - ROBOT_RADIUS < config.near]
        points |= set(near[::2])
    return sorted(points)


def collect_scene(model: FlowNav, scene_seed: int, out: Path, config: CollectConfig, spacing: int,
                  episode: EpisodeConfig | None = None, world=None) -> dict:
    """One policy run in scene `scene_seed` and its hand-overs, written under `out`; returns
    the scene's episodes.jsonl entry. spacing: the training data's waypoint_spacing (frames per
    context and action step), which sets how many frames a hand-over needs before and after."""
    from .sim import Expert, ExpertConfig, World
    from .sim.sample import RECORD_EVERY, frame_free_ahead

    episode = episode or EpisodeConfig()
    own = world is None
    world = world or World(scene_seed)
    rng = np.random.default_rng([scene_seed, 77])
    entry = {"scene": scene_seed, "trajectories": [], "skipped": 0}
    try:
        goal, frames, poses, outcome = policy_run(model, world, config, episode, rng)
        entry.update(outcome=outcome or "no_route", policy_frames=len(frames))
        context = model.config.context_size * spacing
        grid = world.occupancy()
        for k in handover_frames(poses, outcome, grid, context, config, rng) if outcome else []:
            world.reset(pose=poses[k], render=False)
            drive = Expert(world, ExpertConfig(perturb_rate=0.0), seed=int(rng.integers(1 << 31))).drive_to(
                goal, record_every=RECORD_EVERY)
            keep = slice(1, config.expert_frames + 1)  # the hand-over frame itself is the policy's
            after_images, after_poses = drive.images[keep], drive.poses[keep]
            # an action window needs len_traj_pred x spacing frames after the hand-over
            if drive.collisions["major"] or len(after_poses) < model.config.len_traj_pred * spacing:
                entry["skipped"] += 1
                continue
            ps = poses[k - context:k + 1] + after_poses
            position, yaw = np.array([[p.x, p.y] for p in ps]), np.array([p.yaw for p in ps])
            name = f"scene{scene_seed:04d}_h{k:03d}"
            write_trajectory(out / name, frames[k - context:k + 1] + after_images, position, yaw,
                             perturbed=np.arange(len(ps)) <= context,
                             free_ahead=frame_free_ahead(world, position, yaw))
            entry["trajectories"].append(name)
    finally:
        if own:
            world.close()
    return entry


def _worker_collect(scene_seed: int, out: Path, config: CollectConfig, spacing: int, episode: EpisodeConfig) -> dict:
    return collect_scene(closed_loop.worker_model(), scene_seed, out, config, spacing, episode)


def collect(model: FlowNav, scene_seeds: list[int], out: Path, like: Path, config: CollectConfig,
            episode: EpisodeConfig | None = None, workers: int = 1) -> dict:
    """Collect every scene not yet in ``out/episodes.jsonl`` (side by side in `workers`
    processes, one torch thread each; with one, here at one thread too), then write the splits
    and data_config.yaml; returns the totals."""
    episode = episode or EpisodeConfig()
    spec = load_data_config(like)["train"][0]
    out.mkdir(parents=True, exist_ok=True)
    log_path = out / "episodes.jsonl"
    done = {e["scene"] for e in _read_log(log_path)}
    todo = [s for s in scene_seeds if s not in done]
    start = time.time()
    with log_path.open("a") as log:
        def record(i: int, entry: dict) -> None:
            log.write(json.dumps(entry) + "\n")
            log.flush()
            print(f"collect {i + 1}/{len(todo)} scene {entry['scene']}: {entry['outcome']}, "
                  f"{len(entry['trajectories'])} hand-overs ({time.time() - start:.0f} s)", flush=True)

        if workers > 1 and len(todo) > 1:
            with closed_loop.worker_pool(model, min(workers, len(todo))) as pool:
                jobs = [pool.submit(_worker_collect, s, out, config, spec.waypoint_spacing, episode) for s in todo]
                for i, job in enumerate(jobs):
                    record(i, job.result())
        else:
            with torch_threads(1):  # as its worker processes run
                fast = accelerate(model)
                for i, s in enumerate(todo):
                    record(i, collect_scene(fast, s, out, config, spec.waypoint_spacing, episode))
    return write_dataset(out, _read_log(log_path), spec)


def _read_log(path: Path) -> list[dict]:
    """The entries of an episodes.jsonl ([] when there is none); a damaged line is refused with
    one line naming it (a run killed while writing: delete that line and run again)."""
    if not path.is_file():
        return []
    entries = []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        try:
            entry = json.loads(line)
            entry["scene"], entry["trajectories"], entry["outcome"], entry["skipped"]
        except (ValueError, TypeError, KeyError):
            raise CommandError(f"{path}: line {i} is not a collect entry ({line[:60]!r}); "
                               "delete it to collect that scene again") from None
        entries.append(entry)
    return entries


def write_dataset(out: Path, entries: list[dict], spec) -> dict:
    """splits/{train,test}/traj_names.txt (every TEST_EVERY-th scene in order is test) and a
    data_config.yaml with `spec`'s spacing and action_stats; returns the totals."""
    scenes = sorted(e["scene"] for e in entries)
    test_scenes = set(scenes[TEST_EVERY - 1::TEST_EVERY])
    splits = {"train": [], "test": []}
    for e in sorted(entries, key=lambda e: e["scene"]):
        splits["test" if e["scene"] in test_scenes else "train"] += e["trajectories"]
    if not splits["train"]:
        raise CommandError(f"{out}: no hand-over was recorded; nothing to train on")
    for split, names in splits.items():
        folder = out / "splits" / split
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "traj_names.txt").write_text("".join(f"{n}\n" for n in names))
    stats = spec.action_stats
    (out / "data_config.yaml").write_text(yaml.safe_dump({
        "name": f"{spec.name}_closed_loop", "metric_waypoint_spacing": spec.metric_waypoint_spacing,
        "waypoint_spacing": spec.waypoint_spacing,
        "action_stats": {"min": [float(v) for v in stats.min], "max": [float(v) for v in stats.max]}},
        sort_keys=False))
    outcomes: dict[str, int] = {}
    for e in entries:
        outcomes[e["outcome"]] = outcomes.get(e["outcome"], 0) + 1
    return {"scenes": len(entries), "outcomes": dict(sorted(outcomes.items())),
            "trajectories": {k: len(v) for k, v in splits.items()},
            "skipped": sum(e["skipped"] for e in entries)}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, help="a run folder, its checkpoints/latest or a checkpoint file")
    parser.add_argument("--scene-seeds", type=cli.int_list(0, ranges=True), required=True,
                        help="TRAINING scene seeds, comma-separated, A-B for a span (make-sample: 1000 seed + i)")
    parser.add_argument("--out", type=Path, required=True, help="the dataset folder to write (or resume)")
    parser.add_argument("--like", type=Path, default=Path(__file__).resolve().parents[1] / "data" / "sample" / "gnm",
                        help="the GNM dataset folder whose spacing and action_stats the data shares "
                        "(default: data/sample/gnm)")
    parser.add_argument("--K", type=cli.positive_int, default=CollectConfig.K)
    parser.add_argument("--every", type=cli.positive_int, default=CollectConfig.every,
                        help="frames between regular hand-overs")
    parser.add_argument("--near", type=cli.nonnegative_float, default=CollectConfig.near,
                        help="m from the robot's edge to an obstacle where every other frame is a hand-over; 0: none")
    parser.add_argument("--expert-frames", type=cli.positive_int, default=CollectConfig.expert_frames)
    parser.add_argument("--workers", type=cli.positive_int, default=1,
                        help="processes side by side, one torch thread each (at most one per core); 1: "
                        "this process, at one thread too")


def main(args: argparse.Namespace) -> int:
    cli.check_output_folder(args.out, "--out")
    try:
        load_data_config(args.like)
    except (OSError, ValueError) as e:
        raise CommandError(f"--like {args.like}: {cli.one_line(e)}") from None
    checkpoint = resolve_checkpoint(args.checkpoint)
    model = load_model(checkpoint)
    check_steps(model, [args.K], checkpoint)
    config = CollectConfig(K=args.K, every=args.every, near=args.near, expert_frames=args.expert_frames)
    totals = collect(model, args.scene_seeds, args.out, args.like, config, workers=args.workers)
    print(f"collect: {json.dumps(totals)}; train on it beside the expert's data with a datasets: YAML "
          f"(data_folder: {args.out})")
    return 0
