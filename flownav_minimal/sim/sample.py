"""``python -m flownav_minimal make-sample``: expert trajectories in generated scenes, as GNM data.

What it writes (``--out``, default ``data/sample`` of this repository)::

    <out>/README.md          what the folder holds and how it was made (regenerated)
    <out>/scenes.json        the train and held-out test scene seeds, their contents, the totals
    <out>/gnm/               ONE dataset folder in the GNM format (flownav_minimal.data):
        data_config.yaml     name, metric_waypoint_spacing (measured), waypoint_spacing,
                             action_stats
        splits/train/traj_names.txt   every trajectory of the training scenes
        splits/test/traj_names.txt    every trajectory of the held-out scenes
        <split>_scene<seed>_<route|wander><k>/0.jpg ... traj_data.pkl

``load_data_config("<out>/gnm")`` gives its train and test specs. The held-out scenes have their
own seeds (from a range the training scenes never use), so their layouts are unseen in training;
the closed-loop evaluation rebuilds them with ``generate_scene(seed)``.

Each scene gets ``--routes`` goal-directed routes (a random start and a goal 3-6 m away as the
crow flies, often in another room) and ``--wanders`` exploratory runs (a chain of
``--wander-goals`` random goals, each 2-4 m from the last), driven by the
noisy :class:`~flownav_minimal.sim.expert.Expert` and recorded at 4 Hz (every 5th 20 Hz control
step). Routes the expert fails are left out and counted. Everything is drawn from ``--seed``:
the same command gives the same trajectories (poses exactly; frames exactly on the same Mesa
version, since they are rendered in software). A stopped run resumes: the same command again
keeps the scenes it finished (``<out>/.make_sample``) and records the rest. Other seeds and
scene counts make larger sets or fresh held-out sets::

    python -m flownav_minimal make-sample --out /tmp/sim_big --seed 7 --train-scenes 40 --test-scenes 10
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import yaml

from flownav_minimal import cli
from flownav_minimal.cli import CommandError
from flownav_minimal.data import ActionStats, TrajectoryData, gnm_waypoint_spacing, write_trajectory

# The simulator (MuJoCo, a GL backend) is imported when a scene is recorded, not when the
# command line is built.
if TYPE_CHECKING:
    from .expert import ExpertConfig

DATASET_NAME = "flownav_sim"
RECORD_EVERY = 5  # control steps per recorded frame: 20 Hz control, 4 Hz frames
TEST_SEED_OFFSET = 500  # test scene seeds: 1000 seed + 500 + i; training: 1000 seed + i
ROUTE_DISTANCE = (4.0, 8.0)  # m, straight-line start-goal distance of a goal-directed route
WANDER_DISTANCE = (2.0, 4.0)  # m, between the chained goals of a wandering run
DEFAULT_OUT = Path(__file__).resolve().parents[2] / "data" / "sample"


def scene_seeds(seed: int, train_scenes: int, test_scenes: int) -> tuple[list[int], list[int]]:
    """Disjoint scene seeds: training 1000 seed + i, held-out test 1000 seed + 500 + i."""
    if not (0 <= train_scenes <= TEST_SEED_OFFSET and 0 <= test_scenes <= TEST_SEED_OFFSET):
        raise ValueError(f"scene counts must be in 0 .. {TEST_SEED_OFFSET}")
    base = 1000 * seed
    return ([base + i for i in range(train_scenes)],
            [base + TEST_SEED_OFFSET + i for i in range(test_scenes)])


def _child_seed(*keys: int) -> int:
    return int(np.random.SeedSequence(list(keys)).generate_state(1)[0])


def _spread_goals(expert, count: int, candidates: int = 12) -> list[tuple[float, float]]:
    """``count`` route goals ROUTE_DISTANCE from the robot, each the candidate farthest from the
    goals already chosen, so that routes from one start head different ways."""
    goals: list[tuple[float, float]] = []
    for _ in range(count):
        options = [expert.sample_goal(*ROUTE_DISTANCE) for _ in range(candidates if goals else 1)]
        spread = [min(np.hypot(g[0] - o[0], g[1] - o[1]) for g in goals) if goals else 0.0
                  for o in options]
        goals.append(options[int(np.argmax(spread))])
    return goals


def _face(world, expert, goal: tuple[float, float], rng: np.random.Generator) -> None:
    """Turn the robot (before recording) to face its path to ``goal``, within +-10 degrees."""
    heading = expert.path_heading(goal)
    if heading is not None:
        p = world.pose
        world.reset(pose=(p.x, p.y, heading + rng.uniform(-0.17, 0.17)), render=False)


def record_scene(scene_seed: int, split: str, seed: int, out: Path, routes: int, wanders: int,
                 wander_goals: int, config: ExpertConfig | None = None, close_calls: float = 0.0) -> dict:
    """Drive and record one scene's trajectories into ``out``; return its scenes.json entry.
    config: the expert's (default ``ExpertConfig(close_call_share=close_calls)``).

    The ``routes`` goal-directed routes share one start pose and go to goals far apart, so the
    first frames of every route are alike and only the goal image tells the way; the start faces
    the first route's path. Each wandering run starts at its own random pose, facing its path.
    """
    from .expert import Expert, ExpertConfig
    from .scene import generate_scene
    from .world import World

    config = config or ExpertConfig(close_call_share=close_calls)
    scene = generate_scene(scene_seed)
    world = World(scene)
    entry = {**scene.summary(), "trajectories": [], "failed": []}
    try:
        rng = np.random.default_rng(_child_seed(seed, scene_seed, 1 << 20))
        world.reset(seed=_child_seed(seed, scene_seed), render=False)
        start = world.pose
        goals = _spread_goals(Expert(world, config, seed=_child_seed(seed, scene_seed, 1 << 21)),
                              routes)
        if goals:
            _face(world, Expert(world, config), goals[0], rng)
            start = world.pose
        jobs = [("route", k) for k in range(routes)] + [("wander", k) for k in range(wanders)]
        for j, (kind, k) in enumerate(jobs):
            name = f"{split}_scene{scene_seed:04d}_{kind}{k}"
            run_seed = _child_seed(seed, scene_seed, j)
            if kind == "route":
                world.reset(pose=start, render=False)
                expert = Expert(world, config, seed=run_seed)
                result = expert.drive_to(goals[k], record_every=RECORD_EVERY)
            else:
                world.reset(seed=run_seed, render=False)
                expert = Expert(world, config, seed=run_seed)
                first = expert.sample_goal(*WANDER_DISTANCE)
                _face(world, expert, first, rng)
                result = expert.wander(wander_goals, *WANDER_DISTANCE, record_every=RECORD_EVERY,
                                       first_goal=first)
            if not result.reached or len(result.poses) < 2:
                entry["failed"].append({"name": name, "reason": result.reason})
                continue
            write_trajectory(out / name, result.images, result.position, result.yaw, result.perturbed,
                             free_ahead=frame_free_ahead(world, result.position, result.yaw))
            entry["trajectories"].append({
                "name": name,
                "kind": kind,
                "frames": len(result.poses),
                "length_m": round(result.driven_length, 2),
                "time_s": round(result.time, 2),
                "perturbations": result.perturbations,
                **({"close_calls": result.close_calls} if config.close_call_share else {}),
                "replans": result.replans,
                "collisions": result.collisions,
            })
    finally:
        world.close()
    return entry


def frame_free_ahead(world, position: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(T,) metres the robot could drive straight on from each frame before touching an
    obstacle (at most 1 m; `OccupancyGrid.free_ahead`): traj_data's "free_ahead"
    (TrainConfig.near_obstacle_repeat)."""
    from .scene import ROBOT_RADIUS

    return np.round(world.occupancy().free_ahead(position, yaw, ROBOT_RADIUS), 3)


def _record_scene_job(job: tuple) -> dict:  # for multiprocessing
    return record_scene(*job)


def _mean_spacing(folder: Path, names: list[str]) -> float:
    """Mean distance between consecutive frames, metres, over the named trajectories."""
    steps = [np.linalg.norm(np.diff(TrajectoryData.load(folder / n).position, axis=0), axis=1)
             for n in names]
    return round(float(np.concatenate(steps).mean()), 4)


PROGRESS = ".make_sample"  # <out>/.make_sample: a stopped run's finished scenes (options.json, <seed>.json)


def _prepare(out: Path, overwrite: bool, options: dict | None = None) -> dict[int, dict]:
    """Make ``<out>/gnm`` ready; return the scenes.json entries of the scenes already recorded.

    Refuses a folder not made by make-sample. Its data_config.yaml is written first with the
    name alone (no metric_waypoint_spacing, so nothing loads it as a dataset) and completed at
    the end. A stopped run leaves that, and each finished scene's entry in <out>/.make_sample:
    a new run with the same ``options`` keeps those scenes and records the rest (the output is
    the same as an unstopped run's, since every scene is drawn from its own seed); with other
    options, ``overwrite``, or a finished dataset there, the folder is emptied."""
    gnm, progress = out / "gnm", out / PROGRESS
    if gnm.exists():
        config = gnm / "data_config.yaml"
        try:
            made = yaml.safe_load(config.read_text()) if config.is_file() else None
        except (yaml.YAMLError, UnicodeDecodeError):
            made = None
        ours = isinstance(made, dict) and made.get("name") == DATASET_NAME
        if not (ours or overwrite):
            raise FileExistsError(f"{gnm} exists and was not made by make-sample; remove it or "
                                  "pass --overwrite")
        if ours and not overwrite and "metric_waypoint_spacing" not in made and options is not None:
            done = _finished_scenes(progress, options)
            if done:
                return done
        shutil.rmtree(gnm)
    shutil.rmtree(progress, ignore_errors=True)
    gnm.mkdir(parents=True)
    (gnm / "data_config.yaml").write_text(yaml.safe_dump({"name": DATASET_NAME}))
    if options is not None:
        progress.mkdir()
        (progress / "options.json").write_text(json.dumps(options, sort_keys=True))
    return {}


def _finished_scenes(progress: Path, options: dict) -> dict[int, dict]:
    """The entries a stopped run with the same options saved (none when they differ)."""
    try:
        if json.loads((progress / "options.json").read_text()) != json.loads(json.dumps(options)):
            return {}
        return {int(f.stem): json.loads(f.read_text()) for f in progress.glob("*.json")
                if f.stem.isdigit()}
    except (OSError, ValueError):
        return {}


def _save_finished(progress: Path, entry: dict) -> None:
    tmp = progress / f"{entry['seed']}.json.tmp"
    tmp.write_text(json.dumps(entry))
    tmp.replace(progress / f"{entry['seed']}.json")


def check_options(train_scenes: int, test_scenes: int, routes: int, wanders: int,
                  wander_goals: int, workers: int, close_calls: float = 0.0) -> None:
    """CommandError naming the first option that cannot make a dataset, before any work."""
    for option, value, least in (("--train-scenes", train_scenes, 1), ("--test-scenes", test_scenes, 0),
                                 ("--routes", routes, 0), ("--wanders", wanders, 0),
                                 ("--wander-goals", wander_goals, 1), ("--workers", workers, 1)):
        if isinstance(value, bool) or not isinstance(value, int) or value < least:
            why = " (training needs at least one scene)" if option == "--train-scenes" else ""
            raise CommandError(f"{option} {value!r}: must be an integer >= {least}{why}")
    if routes + wanders < 1:
        raise CommandError(f"--routes {routes} --wanders {wanders}: a scene needs at least one run")
    if isinstance(close_calls, bool) or not isinstance(close_calls, (int, float)) or not 0 <= close_calls <= 1:
        raise CommandError(f"--close-calls {close_calls!r}: must be a share in [0, 1]")


def make_sample(out: str | Path = DEFAULT_OUT, seed: int = 0, train_scenes: int = 8,
                test_scenes: int = 4, routes: int = 3, wanders: int = 1, wander_goals: int = 2,
                workers: int = 1, overwrite: bool = False, quiet: bool = False,
                close_calls: float = 0.0) -> dict:
    """Generate the dataset; returns the scenes.json content (see the module docstring).

    ``workers`` > 1 records scenes in parallel processes; the output does not depend on it.
    ``close_calls``: the share of the expert's perturbations that are close calls
    (`expert.ExpertConfig.close_call_share`; 0, the default, records what earlier versions did).
    """
    check_options(train_scenes, test_scenes, routes, wanders, wander_goals, workers, close_calls)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise CommandError(f"--out {out}: exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    options = dict(train_scenes=train_scenes, test_scenes=test_scenes, routes=routes,
                   wanders=wanders, wander_goals=wander_goals,
                   **({"close_calls": close_calls} if close_calls else {}))
    done = _prepare(out, overwrite, {"seed": seed, **options})
    gnm, progress = out / "gnm", out / PROGRESS
    train_seeds, test_seeds = scene_seeds(seed, train_scenes, test_scenes)
    seeds = [(s, "train") for s in train_seeds] + [(s, "test") for s in test_seeds]
    jobs = [(s, split, seed, gnm, routes, wanders, wander_goals, None, close_calls)
            for s, split in seeds if s not in done]
    for s, split, *_ in jobs:  # what a stopped run left of an unfinished scene
        for folder in gnm.glob(f"{split}_scene{s:04d}_*"):
            shutil.rmtree(folder)
    if done and not quiet:
        print(f"make-sample: {len(seeds) - len(jobs)} of {len(seeds)} scenes were recorded by a "
              f"stopped run with the same options; recording the other {len(jobs)}", flush=True)
    start = time.perf_counter()
    if workers > 1 and len(jobs) > 1:
        import multiprocessing

        with multiprocessing.get_context("spawn").Pool(workers) as pool:
            for entry in pool.imap(_record_scene_job, jobs):
                _save_finished(progress, entry)
                done[entry["seed"]] = entry
                _progress(entry, len(done), len(seeds), start, quiet)
    else:
        for job in jobs:
            entry = record_scene(*job)
            _save_finished(progress, entry)
            done[entry["seed"]] = entry
            _progress(entry, len(done), len(seeds), start, quiet)
    entries = [done[s] for s, _ in seeds]
    by_split = {"train": entries[:len(train_seeds)], "test": entries[len(train_seeds):]}
    names = {split: [t["name"] for e in es for t in e["trajectories"]]
             for split, es in by_split.items()}
    if not names["train"]:
        raise CommandError(f"no training trajectory was recorded in {len(train_seeds)} scene(s) "
                           "(every expert run failed); try another --seed")
    for split, split_names in names.items():
        folder = gnm / "splits" / split
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "traj_names.txt").write_text("".join(f"{n}\n" for n in split_names))
    spacing = _mean_spacing(gnm, names["train"] + names["test"])
    stats = ActionStats()
    (gnm / "data_config.yaml").write_text(yaml.safe_dump({
        "name": DATASET_NAME,
        "metric_waypoint_spacing": spacing,
        "waypoint_spacing": gnm_waypoint_spacing(spacing),
        "action_stats": {"min": list(stats.min), "max": list(stats.max)},
    }, sort_keys=False))
    summary = _summary(out, gnm, seed, by_split, spacing, options)
    (out / "scenes.json").write_text(json.dumps(summary, indent=1) + "\n")
    write_readme(out)
    shutil.rmtree(progress)
    if not quiet:
        t = summary["totals"]
        print(f"make-sample: {t['trajectories']} trajectories, {t['frames']} frames, "
              f"{t['size_mb']} MB in {gnm} ({time.perf_counter() - start:.0f} s); expert reached "
              f"{t['expert_reached']} of {t['expert_routes']} routes", flush=True)
    return summary


def _progress(entry: dict, done: int, total: int, start: float, quiet: bool) -> None:
    if not quiet:
        frames = sum(t["frames"] for t in entry["trajectories"])
        print(f"  scene {entry['seed']:5d} ({done}/{total}): {len(entry['trajectories'])} "
              f"trajectories, {frames} frames, {len(entry['failed'])} failed "
              f"[{time.perf_counter() - start:.0f} s]", flush=True)


def _folder_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file()
               and ".flownav_cache" not in p.parts)


def _summary(out: Path, gnm: Path, seed: int, by_split: dict, spacing: float,
             options: dict) -> dict:
    from .expert import ExpertConfig
    from .world import CAMERA_FOVY, CAMERA_HEIGHT, CONTROL_DT, IMAGE_SIZE, ROBOT_RADIUS

    trajectories = [t for es in by_split.values() for e in es for t in e["trajectories"]]
    failed = [f for es in by_split.values() for e in es for f in e["failed"]]
    command = "python -m flownav_minimal make-sample" + "".join(
        f" --{k.replace('_', '-')} {v}" for k, v in {"seed": seed, **options}.items())
    return {
        "command": command,
        "seed": seed,
        "options": options,
        "dataset": {"folder": "gnm", "name": DATASET_NAME, "metric_waypoint_spacing": spacing,
                    "frame_rate_hz": 1.0 / (RECORD_EVERY * CONTROL_DT)},
        "robot": {"radius_m": ROBOT_RADIUS, "camera_height_m": CAMERA_HEIGHT,
                  "camera_fovy_deg": CAMERA_FOVY, "image_size": IMAGE_SIZE,
                  "expert_max_v": ExpertConfig().max_v, "expert_max_w": ExpertConfig().max_w},
        "train": by_split["train"],
        "test": by_split["test"],
        "totals": {
            "trajectories": len(trajectories),
            "frames": sum(t["frames"] for t in trajectories),
            "length_m": round(sum(t["length_m"] for t in trajectories), 1),
            "expert_routes": len(trajectories) + len(failed),
            "expert_reached": len(trajectories),
            "collisions": {k: sum(t["collisions"][k] for t in trajectories)
                           for k in ("minor", "major")},
            "size_mb": round(_folder_bytes(gnm) / 1e6, 2),
        },
    }


def write_readme(out: str | Path) -> Path:
    """(Re)write ``<out>/README.md`` from scenes.json and, if present, the depth prior's
    ``depth_prior/metrics.json``."""
    out = Path(out)
    info = json.loads((out / "scenes.json").read_text())
    t = info["totals"]
    per_split = {}
    for split in ("train", "test"):
        entries = info[split]
        per_split[split] = (len(entries), sum(len(e["trajectories"]) for e in entries),
                            sum(tr["frames"] for e in entries for tr in e["trajectories"]),
                            ", ".join(str(e["seed"]) for e in entries))
    depth = ""
    metrics_file = out / "depth_prior" / "metrics.json"
    if metrics_file.is_file():
        m = json.loads(metrics_file.read_text())
        depth = (
            "\n## The depth prior (`depth_prior/`)\n\n"
            f"{m.get('description', 'A small Depth-Anything model trained on simulated depth.')}\n\n"
            "Held-out scenes, metric depth:\n\n"
            "| predictor | AbsRel | delta < 1.25 |\n| --- | --- | --- |\n"
            f"| this prior | {m['prior']['abs_rel']:.3f} | {m['prior']['delta1']:.3f} |\n"
            f"| mean-depth baseline | {m['baseline']['abs_rel']:.3f} | "
            f"{m['baseline']['delta1']:.3f} |\n\n"
            f"Made by `{m.get('command', 'python -m flownav_minimal train-depth-prior')}`.\n"
        )
    text = f"""# data/sample

The sample data set of flownav-minimal: expert trajectories recorded in procedurally generated
MuJoCo scenes, in the GNM format, with held-out test scenes whose layouts are unseen in
training. The notebooks, the demo and the closed-loop evaluation use it.

Made by one deterministic command:

    {info['command']}

## Contents

| path | what |
| --- | --- |
| `gnm/` | one GNM dataset folder: `data_config.yaml`, `splits/{{train,test}}/traj_names.txt`, and one folder per trajectory (`0.jpg ...`, `traj_data.pkl`) |
| `scenes.json` | the scene seeds of each split, what each scene holds, every trajectory, the totals |
| `depth_prior/` | a small Depth-Anything model trained on simulated depth (by `train-depth-prior`) |
| `checkpoints/` | trained policies, if any (not part of the size budget) |

| split | scenes | trajectories | frames | scene seeds |
| --- | --- | --- | --- | --- |
| train | {per_split['train'][0]} | {per_split['train'][1]} | {per_split['train'][2]} | {per_split['train'][3]} |
| test (held out) | {per_split['test'][0]} | {per_split['test'][1]} | {per_split['test'][2]} | {per_split['test'][3]} |

- In all: {t['trajectories']} trajectories, {t['frames']} frames, {t['length_m']} m of driving,
  {t['size_mb']} MB.
- Frames: {info['dataset']['frame_rate_hz']:g} Hz, 96 x 96 RGB, from a
  {info['robot']['camera_fovy_deg']:g} degree camera {info['robot']['camera_height_m']} m above
  the floor on a 0.34 m round differential-drive robot (expert speed at most
  {info['robot']['expert_max_v']} m/s, {info['robot']['expert_max_w']} rad/s).
- `metric_waypoint_spacing`: {info['dataset']['metric_waypoint_spacing']} m, measured (the mean
  distance between consecutive frames; turns in place pull it down).
- The expert reached {t['expert_reached']} of its {t['expert_routes']} routes (failed ones would
  be left out), with {t['collisions']['minor']} minor and {t['collisions']['major']} major
  collisions.

Load it with

```python
from flownav_minimal.data import GNMDataset, load_data_config
specs = load_data_config("data/sample/gnm")   # {{"train": [DatasetSpec], "test": [DatasetSpec]}}
train = GNMDataset(specs["train"])
```

and rebuild a held-out scene for closed-loop evaluation with
`flownav_minimal.sim.World(seed)` (seeds in `scenes.json`).

## How it was made

Scenes (`flownav_minimal/sim/scene.py`) are rooms joined by corridors with tight 90 degree
and soft (chamfered) turns; every room and corridor has its own floor and wall pattern and
colours, and rooms carry posters, so places can be told apart. Obstacles: boxes and sofas
(easy); tables and chairs whose thin legs are all the robot can hit, objects coloured like the
floor or walls, and glass panels (hard). The expert (`flownav_minimal/sim/expert.py`) plans with
A* on the occupancy grid inflated by the robot radius and follows the path with pure pursuit;
it drives goal-directed routes and exploratory wandering, and injects noise (a random cost
field per route, so obstacles are passed on different sides; Ornstein-Uhlenbeck noise on v and
w; short random turns it then recovers from), so the actions are multimodal and show
recoveries.

The frames are rendered in software (Mesa llvmpipe through EGL or OSMesa); poses are
reproducible everywhere, frames bit for bit on the same Mesa version.

## Depth: a simulated prior, not Depth-Anything-V2

Depth-Anything-V2 weights cannot be downloaded where this project is built, so **the sample
experiments use a depth prior trained on this simulator's depth images** (`depth_prior/`, made
by `python -m flownav_minimal train-depth-prior`), loaded through the same transformers code path
as the real model. Its backbone has the "small" preset's sizes, so

    FlowNavConfig.preset("small", depth_source="data/sample/depth_prior")

takes it as it is. The real Depth-Anything-V2-Small is one config value away when its weights
are at hand: `depth_source="depth-anything/Depth-Anything-V2-Small-hf"` (or a local copy) with
the "paper" preset, whose depth fields are V2-Small's (`depth_fields_from_source` reads the
fields of any other source). Trained from scratch in minutes on one CPU, the simulated prior is
far weaker than Depth-Anything-V2; in its depth targets glass panels count as surfaces.
{depth}
## Trained policies (`checkpoints/`) and their results (`results/`)

`checkpoints/` holds the small FlowNav and NoMaD-with-depth published by
`python -m flownav_minimal reproduce --publish` (EMA weights in float16, under 10 MB each; they
load the frozen depth encoder from `../depth_prior` and check its SHA-256), and `results/` the
figures of RESULTS.md and, in `results/records/`, the JSON records its tables are computed from.
RESULTS.md says which data, settings and time each checkpoint was trained with.
"""  # noqa: E501 (the table rows of the README it writes)
    path = out / "README.md"
    path.write_text(text)
    return path


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT,
                        help="output folder (default: data/sample of this repository)")
    parser.add_argument("--seed", type=cli.nonnegative_int, default=0, help="seed of everything (default 0)")
    parser.add_argument("--train-scenes", type=cli.positive_int, default=8, help="training scenes (default 8)")
    parser.add_argument("--test-scenes", type=cli.nonnegative_int, default=4,
                        help="held-out test scenes, layouts unseen in training (default 4)")
    parser.add_argument("--routes", type=cli.nonnegative_int, default=3,
                        help="goal-directed routes per scene, from one shared start (default 3)")
    parser.add_argument("--wanders", type=cli.nonnegative_int, default=1,
                        help="exploratory wandering runs per scene (default 1)")
    parser.add_argument("--wander-goals", type=cli.positive_int, default=2,
                        help="random goals chained in one wandering run (default 2)")
    parser.add_argument("--workers", type=cli.positive_int, default=1,
                        help="parallel processes, one scene each (the output does not change)")
    parser.add_argument("--close-calls", type=cli.nonnegative_float, default=0.0,
                        help="share of the expert's perturbations that steer at an obstacle and stop "
                             "just short of it, so that the data shows recoveries from near misses (default 0)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing <out>/gnm not made by make-sample")


def main(args: argparse.Namespace) -> int:
    """Make the sample; CommandError (one line, exit code 2) for an option that cannot work or
    an output folder it may not replace."""
    try:
        make_sample(args.out, args.seed, args.train_scenes, args.test_scenes, args.routes,
                    args.wanders, args.wander_goals, args.workers, args.overwrite,
                    close_calls=args.close_calls)
    except (FileExistsError, ValueError) as err:
        raise CommandError(cli.one_line(err)) from None
    return 0
