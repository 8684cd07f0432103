"""Reproduce the paper's comparison on the sample data, on one CPU.

    python -m flownav_minimal reproduce                   # about 11 hours on 2 cores; resumable
    python -m flownav_minimal reproduce --publish         # ... and update RESULTS.md, figures, checkpoints
    python -m flownav_minimal reproduce --from-releases data/sample/checkpoints   # the shipped ones, untrained
    python -m flownav_minimal demo                        # the short version: FlowNav only, ~4 minutes

Stages, each of which keeps its output under --out and is skipped when a rerun finds it (a
killed run continues where it stopped; training resumes from its last checkpoint):

0. data      the full run generates its training set, deterministically, with `make-sample`
             into OUT/data: seed 0's 192 training and 8 held-out scenes (data/sample is its
             first scenes) and seed 1's 500 training scenes, about 320,000 frames and 1.1 GB,
             10 minutes on one core, and OUT/data/data.yaml naming both (`generate_data`); the
             test split is both seeds' 8 held-out scenes, the closed loop uses seed 0's. The
             demo uses data/sample;
1. train     the four systems (NoMaD, NoMaD-with-depth, FlowNav-without-depth, FlowNav) with
             the small config (`train.Trainer`, the same code as `train`); the full run first
             trains the distance warm-up once, in OUT/goal_warmup, and every system's joint
             stage starts from its goal pathway (`Plan.shared_warmup`, `train --init-goal`),
             once the warm-up has passed its check: f_d's distance R^2 on g's token, held out,
             at least Plan.warmup_gate (`check_warmup`; a dead warm-up stops the run there);
             with Plan.dagger_scenes that run is each system's first pass (OUT/first_pass):
             it drives navigation routes in those training scenes, the simulator's expert
             takes over at the states it reaches (`collect`, OUT/dagger), and the system is
             trained again on the data plus those hand-overs, its goal pathway from the
             first pass (`train_second_pass`): DAgger's data, so that the policy learns
             what to do where it actually drives;
2. offline   trajectory metrics against K on the test split (`evaluate.evaluate_model`); from
             here on every stage takes each run's weights as its float16 release holds them
             (`load_trained`, `weights.release_rounded`), so the report measures what ships;
3. gates     the diagnostics (`evaluate.diagnose`: distance R^2, goal gain, localisation) on the
             train and test splits, printed before the closed loop with every gate a system
             fails: a closed-loop table of a system that fails them measures exploration; and
             near-miss recovery (`sim-eval --mode recover`, beside the expert's rate from the
             same starts): a system that drives on into an obstacle loses its navigation runs
             to the first near miss;
4. closed    closed-loop navigation and exploration in the held-out scenes (`closed_loop.sim_eval`):
             every system at K = 10 (Table I), the two depth systems also at K = 2 and 5
             (Tables II and III); navigation also with oracle localisation; and FlowNav's
             steadiness: navigation at K = 2 with upstream's sample choice and with this
             project's, with and without command smoothing, and with the samples' mean
             (`Plan.steadiness`); guidance: the same routes per classifier-free guidance
             weight (`Plan.guidance`);
5. latency   the control tick per K for every system, side by side in one process (Table IV);
6. report    RESULTS.md with the four tables, the diagnostics, the offline metrics, the goals
             checked against the numbers, and figures.

--from-releases DIR makes each system's run folder from its release file in DIR (`adopt_releases`;
a release records that its training finished), so that every stage after training measures
the shipped weights, with the training logs and the warm-up's check from data/sample/results/records.

--publish copies RESULTS.md to the repository root, its figures, records and the training logs
to data/sample/results/, and writes the four systems' float16 release checkpoints to
data/sample/checkpoints/ (RELEASES; see `weights.save_release`).

What the numbers can say: the full plan's 48 held-out scenes, one route each, give 48 episodes
per cell, whose 95% Wilson intervals are still about +-0.13 wide; the report prints every rate with its
interval so that a reader can tell a difference from noise. One route per scene, since a scene's
layout weighs on every route in it and more scenes sample more layouts (`Plan.full`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import torch
import yaml

from . import cli
from .bench import time_in_rounds, warmed_tick
from .cli import CommandError
from .closed_loop import EpisodeConfig, default_scene_seeds, fisher_exact, sim_eval, summarise, wilson_interval
from .data import load_data_config
from .evaluate import (
    GATES,
    Diagnostics,
    compare_k_figure,
    diagnose_splits,
    distance_r2,
    evaluate_model,
    format_diagnostics,
    goal_gain,
    goal_token_distance_r2,
    load_test_set,
)
from .model import SYSTEMS, FlowNav, FlowNavConfig, with_ddpm_spacing
from .policy import accelerate
from .runs import CHECKPOINT_DIR, latest_checkpoint, read_metrics, resolve_checkpoint, write_latest
from .train import (
    TrainConfig,
    Trainer,
    config_changes,
    load_run_config,
    setup_distributed,
    with_data_spacing,
)
from .weights import depth_fields_from_source, load_checkpoint, load_flownav, release_rounded, save_release

REPO = Path(__file__).resolve().parents[1]
RUN_NAMES = {"NoMaD": "nomad", "NoMaD-with-depth": "nomad_depth",
             "FlowNav-without-depth": "flownav_nodepth", "FlowNav": "flownav"}
# the float16 release checkpoints `publish` writes to data/sample/checkpoints/, one per system:
# the four of the paper's comparison, so that notebooks and `sim-eval` can compare them untrained
RELEASES = {"FlowNav": "flownav_small.safetensors", "NoMaD-with-depth": "nomad_depth_small.safetensors",
            "NoMaD": "nomad_small.safetensors", "FlowNav-without-depth": "flownav_nodepth_small.safetensors"}
# what a release keeps of its run's last checkpoint's meta: how far and how long it trained
# (wall seconds over every session), and on how many samples
RUN_META = ("step", "total_steps", "train_samples", "train_seconds")
RELEASE_LIMIT_BYTES = 10 * 1024 * 1024
MODES = ("navigate", "explore")
# recover gate: the share of near-miss starts a system gets out of without a collision, below
# which its navigation runs end at their first near miss (the expert recovers from 46 of 48)
RECOVER_GATE = 0.5

# The paper's published numbers (Tables I to IV), printed beside ours for comparison.
PAPER_TABLE_I = {  # system: (navigation success, navigation collisions / run, exploration collisions / run)
    "NoMaD": (0.8, 0.7, 5.0), "NoMaD-with-depth": (0.9, 0.6, 1.5),
    "FlowNav-without-depth": (1.0, 0.7, 4.5), "FlowNav": (1.0, 0.2, 1.0)}
PAPER_TABLE_II = {  # system: {K: (navigation success, collisions / run)}
    "NoMaD-with-depth": {2: (0.0, 1.0), 5: (0.25, 1.0), 10: (1.0, 0.0)},
    "FlowNav": {2: (0.75, 0.25), 5: (1.0, 0.0), 10: (1.0, 0.0)}}
PAPER_TABLE_III = {"NoMaD-with-depth": {2: 0.0, 5: 0.75, 10: 1.0}, "FlowNav": {2: 1.0, 5: 1.0, 10: 1.0}}
PAPER_TABLE_IV = {"NoMaD": {2: 17.2, 5: 26.7, 10: 44.8}, "FlowNav": {2: 19.0, 5: 26.4, 10: 48.6}}


# The demo's stages as measured from a fresh clone on a quiet 2-core machine (2026-12-22: 3 min
# 53 s from the command to its last line, `/usr/bin/time`; training 189 steps at about 0.9 s
# each). Another 2-core machine took 9 min 0 s (training 397 s): the README gives both.
DEMO_SECONDS = {"train FlowNav": 167.0, "offline FlowNav": 11.0, "diagnostics FlowNav": 24.0,
                "closed loop FlowNav navigate": 10.0, "closed loop FlowNav explore": 6.0,
                "latency": 11.0, "figures": 1.0}


class ReproduceError(CommandError):
    """The run cannot go on; the message names the folder or value at fault."""


@dataclass
class Plan:
    """Every number of a reproduce run. `Plan.full()` is the paper comparison, `Plan.demo()`
    the README's short version."""

    data: str = "data/sample/gnm"  # the training data; replaced by OUT/data/data.yaml when generated
    # (make-sample seed, train scenes, test scenes) of each part of a training set to generate
    # into OUT/data (`generate_data`); the test split is every part's. (): train on `data`
    generate: tuple[tuple[int, int, int], ...] = ()
    close_calls: float = 0.0  # make-sample --close-calls of the generated parts
    near_obstacle_repeat: int = 1  # TrainConfig.near_obstacle_repeat: samples with an obstacle just ahead
    depth_prior: str | None = "data/sample/depth_prior"  # None: random h (tests only)
    preset: str = "small"
    model_overrides: dict[str, Any] = field(default_factory=dict)
    systems: tuple[str, ...] = tuple(SYSTEMS)
    epochs: int = 10
    steps: int = 0  # TrainConfig.steps: the run's length in steps; 0 = `epochs` epochs
    batch_size: int = 32
    lr: float = 3e-4
    lr_warmup_steps: int = 0  # TrainConfig.warmup_steps; 0 = the preset's warmup_epochs
    distance_warmup_steps: int = 0  # TrainConfig.distance_warmup_steps: g and f_d alone first
    distance_warmup_lr: float | None = None  # TrainConfig.distance_warmup_lr; None: lr
    # the distance warm-up trained once, in OUT/goal_warmup, and every system's run starting its
    # joint stage from those g, f_d and f_p (`train --init-goal`): the same modules in all four
    shared_warmup: bool = False
    warmup_flip_prob: float = 0.0  # TrainConfig.flip_prob of the shared warm-up (mirrored samples)
    warmup_batch_size: int | None = None  # the shared warm-up's batch; None: batch_size
    # the least test-split distance_r2 of f_d on g's token after the shared warm-up
    # (`check_warmup`) for the joint runs to be trained from it; None: measured, not enforced
    warmup_gate: float | None = None
    flip_prob: float = 0.0  # TrainConfig.flip_prob of each system's own run (its joint stage when shared)
    # closed-loop data, the DAgger way (`collect`): each system's first run (OUT/first_pass/<run>)
    # drives navigation routes in these TRAINING scenes, the expert takes over at the states it
    # reaches (OUT/dagger/<run>), and the system's run OUT/<run> is trained again on the data
    # plus those hand-overs, its goal pathway from the first run (`train --init-goal`); (): none
    dagger_scenes: tuple[int, ...] = ()
    dagger_weight: int = 4  # goals_per_obs of the hand-over samples (DatasetSpec.goals_per_obs)
    dagger_near: float = 0.0  # CollectConfig.near: hand-overs also at every other frame this near an obstacle
    save_every: int = 500  # TrainConfig.save_every: a killed run loses at most this many steps
    table_k: int = 10  # Table I
    depth_ks: tuple[int, ...] = (2, 5, 10)  # Tables II and III: the two depth systems
    offline_ks: tuple[int, ...] = (1, 2, 5, 10)
    offline_batches: int | None = None  # None: the whole test split
    latency_ks: tuple[int, ...] = (1, 2, 5, 10)  # Table IV
    latency_repeats: int = 30
    latency_rounds: int = 3  # bench.time_in_rounds
    episodes: int = 3  # per scene and mode
    recover_episodes: int = 6  # near-miss starts per scene at K = table_k (`recover_episode`); 0: none
    scene_seeds: tuple[int, ...] = ()  # () = the held-out scenes of data/sample
    oracle: bool = True  # navigation also with oracle localisation (the true position)
    # FlowNav navigating at K = 2 in scenes no choice of the project was made on (neither
    # training, nor the held-out scenes above, nor the scenes variants were compared in), to
    # show the held-out rate generalises; (): none
    untuned_seeds: tuple[int, ...] = ()
    # steadiness: FlowNav navigating at steadiness_k with each (sample choice, smoothing_s),
    # upstream's ("first", no smoothing) first, and upstream's choice smoothed as the default
    # is, so that the table separates what the choice does from what the smoothing does, and the
    # samples' mean, smoothed (the steadiest on the tuning scenes, Navigator); (): none
    steadiness: tuple[tuple[str, float], ...] = (("first", 0.0), ("first", 0.35), ("consistent", 0.0),
                                                 ("consistent", 0.35), ("mean", 0.35))
    steadiness_k: int = 2
    # guidance: FlowNav navigating the held-out routes at steadiness_k once per classifier-free
    # guidance weight (`Navigator`, `model.guided`), 1 (none, upstream) first; (): none
    guidance: tuple[float, ...] = (1.0, 3.0, 5.0)
    diagnostics_batches: int | None = None  # batches of 16 for R^2 and goal gain; None: the whole test split
    localisation_queries: int = 400  # per split
    explore_time: float = 60.0  # s of sim time per exploration run
    time_limit_factor: float = 3.0  # navigate: limit = factor * expert time + 10 s
    workers: int = 1  # processes running the closed-loop stages' scenes side by side (sim_eval)
    title: str = "Reproducing the paper's comparison on the sample data"
    # the wall seconds each stage took when measured (stage name -> s), printed as what to
    # expect before the stage runs; a stage without an entry is announced without a time
    expected_seconds: dict[str, float] = field(default_factory=dict)

    @classmethod
    def full(cls, **overrides: Any) -> "Plan":
        # 4,000 steps of the distance warm-up (g, f_d and f_p alone, batches of 64), trained
        # once and shared by the four systems (about 2.8 steps/s here, 24 minutes), then 2,000
        # joint steps of 32 per system (about 1.1-1.3 s each on one core): most samples of the
        # 692 scenes are seen once. 692 scenes, not 192 or 48: with 48 the goal encoder fitted
        # the training scenes (distance R^2 0.6) and not the held-out ones (0.3); with 192 the
        # action skill was 16.6% on the training split, 6.6% held out.
        # The warm-up at a constant 1e-3 with mirrored samples (f_p and f_d on g's token,
        # held-out split): side R^2 0.16, 0.20, 0.24, 0.23 and distance 0.44, 0.49, 0.51, 0.52
        # after 1,000 to 4,000 steps, where a half-cosine from 1e-3 without mirroring had side
        # -0.01 after 2,000 steps, 3e-4 side 0.13 after 3,000, and 3e-3 did not learn. FlowNav's
        # 2,000 joint steps after those 4,000 (seed 0's held-out scenes): goal gain 7.9% [3.0,
        # 12.9], distance R^2 0.54 [0.44, 0.64], localisation 0.96, and navigation at K = 2 in
        # 29 of 48 runs (500-507 and 1500-1507; runs/repro15); an earlier run of the
        # same recipe 9.3%, 0.53, 32 of 48; the shipped one (runs/repro17) 8.7% [5.9, 11.4] on
        # both seeds' held-out scenes, 0.60, and 13 of 24 in 500-507 (RESULTS.md); 3,000 joint
        # steps from repro15's warm-up 7.8%, 0.54,
        # 28 of 48, so no more; 2.9-3.6%, 0.42 and 27 of 48 after the 3,000-step warm-up at 3e-4
        # and 3,500 joint steps. That warm-up had batches of 64: at
        # 32 (runs/repro13) the same 4,000 steps never left the constant plateau (L_dist 0.80
        # after 500 steps and 0.74 after 4,000, against 0.48 and 0.38), and FlowNav's joint
        # stage after it kept a dead distance head (R^2 0.00, localisation 0.34) and navigated
        # in 26 of 48 runs with 3,000 joint steps, 22 of 48 with mirrored joint samples too.
        # The warm-up gate, 0.25: f_d on g's token explained 0.45 of the held-out distance
        # variance after the warm-up of batch 64 and 0.00 after the dead one of batch 32
        # (`check_warmup`, seed 0's 1,940 held-out samples), so a warm-up under it is dead and
        # stops the run before the four joint runs (about 4 hours here) are trained from it. The
        # shipped checkpoints' warm-up: 0.60 on both seeds' 4,360 held-out samples (0.59 train),
        # 21 minutes at 3.1-3.3 steps/s alone; their joint runs took 43-57 minutes each, two at
        # a time at one thread. Offline metrics on 100 batches of 16, a seeded draw of 1,600 of the
        # 4,360 held-out samples: the whole split took NoMaD-with-depth about 29 minutes (its DDPM
        # runs under both spacings); the diagnostics that gate the closed loop keep the whole split.
        # Closed-loop data (DAgger) in seed 1's training scenes 1000-1199: the shipped FlowNav (this
        # plan's first pass) reached the goal in 100 of those 200 routes before a major collision;
        # FlowNav trained again as the first pass was, from its goal pathway, on the data plus its
        # 2,162 hand-overs (74,388 samples, 4 goals per observation; 55 minutes) navigated in 65 of
        # 96 held-out runs (500-507, 1500-1507 and the untuned 2500-2515, 3 each) against 56 of 96
        # for the same second pass without the hand-overs (paired: 15 runs only it reached, 6 only
        # the other, McNemar p = 0.08), ran into an obstacle from 20 of 48 near-miss starts
        # against 37 of 48, and passed every gate on the test split (distance R^2 0.59, goal
        # gain 10.3%, localisation 0.97), where the first pass misses the goal-gain gate (8.7%).
        # One collection: from that policy, 2,000 more steps on the same data reached 59 of the 96,
        # and a second round (its own 2,415 hand-overs in scenes 1272-1471, 2,000 steps) 64 of 96.
        # The closed loop runs in 48 held-out scenes, one route each: the first 24 of both seeds'
        # held-out ranges (500-523, 1500-1523; the diagnostics' recorded test split is 500-507 and
        # 1500-1507), 48 runs a cell. A scene's layout weighs on every route in it (two-row layouts
        # of four to six rooms fail more: 2 x 3 0.59 against 1 x 2 0.78 over 288 tuning runs), so
        # more scenes sample more layouts: 16 scenes of 3 routes gave FlowNav at K = 2 43 of 48
        # (0.90, RESULTS.md of 2026-12-25), where the same policy reached 205 of 288 in the tuning
        # scenes 2500-2695 (0.71) and 89 of 144 in the 48 scenes 4500-4547 (0.62; the first 16
        # alone 26 of 48).
        # Every closed-loop number above predates two changes: the simulator pinned a robot that
        # grazed a convex corner until it counted as stuck (D reached 77 of the 96 once it could
        # slide round), and a run that reached the goal after a major collision counted as a
        # success (71 of those 77 reached it before one).
        # The untuned scenes, 4500-4547, are seed 4's held-out scenes: no part of the data, no
        # variant and no setting was chosen on them (variants were compared in 2500-2695).
        return cls(**{**dict(generate=((0, 192, 8), (1, 500, 8)), scene_seeds=(*range(500, 524), *range(1500, 1524)),
                             episodes=1, recover_episodes=2,
                             steps=6000, lr_warmup_steps=100, distance_warmup_steps=4000,
                             distance_warmup_lr=1e-3, shared_warmup=True, warmup_flip_prob=0.5,
                             warmup_batch_size=64, warmup_gate=0.25, offline_batches=100,
                             dagger_scenes=tuple(range(1000, 1200)), untuned_seeds=tuple(range(4500, 4548))),
                          **overrides})

    @classmethod
    def demo(cls, **overrides: Any) -> "Plan":
        return cls(**{**dict(systems=("FlowNav",), epochs=3, table_k=2, depth_ks=(2,), offline_batches=8,
                             latency_repeats=15, episodes=1, recover_episodes=0, scene_seeds=(500,), oracle=False,
                             steadiness=(), guidance=(),
                             diagnostics_batches=4, localisation_queries=100,
                             title="Demo: FlowNav trained briefly on the sample data",
                             expected_seconds=DEMO_SECONDS), **overrides})

    def closed_loop_ks(self, system: str) -> list[int]:
        uses_depth = SYSTEMS[system][1]
        return sorted({self.table_k, *(self.depth_ks if uses_depth else ())})

    def episode_config(self, **fields: Any) -> EpisodeConfig:
        """The closed loop's EpisodeConfig under this plan's time limit and exploration time."""
        return EpisodeConfig(explore_time=self.explore_time, time_limit_factor=self.time_limit_factor, **fields)

    def seeds(self) -> list[int]:
        if self.scene_seeds:
            return list(self.scene_seeds)
        return default_scene_seeds()

    def model_config(self, system: str) -> FlowNavConfig:
        """The system's config, its context spacing taken from the training data."""
        objective, use_depth = SYSTEMS[system]
        depth = depth_fields_from_source(self.depth_prior) if use_depth and self.depth_prior else {}
        config = FlowNavConfig.preset(self.preset, objective=objective, use_depth=use_depth,
                                      **{**depth, **self.model_overrides})
        return with_data_spacing(config, self.data)


# ---------------------------------------------------------------------------------------------
# Stages
# ---------------------------------------------------------------------------------------------


class Timings:
    """Wall seconds per stage, kept in OUT/timings.json across reruns: a stage skipped because
    its output exists keeps the time it took when it ran. A stage that keeps its own record
    (a training run's checkpoints count its wall seconds over every session that resumed it)
    is reported from that record. A stage whose output was made outside `reproduce` with no
    record (a training run adopted from an older `train`) gets an estimate, listed under
    "estimated" so that the report can say so. Each write merges this process's stages into
    the file as it is then, so two `reproduce --systems` over one folder keep each other's.

    timings.json: {"seconds": {stage: s}, "estimated": [stage, ...]}"""

    def __init__(self, path: Path, expected: Mapping[str, float] | None = None):
        self.path = path
        self.expected = dict(expected or {})
        self.seconds, self.estimated = self._saved()
        self._mine: set[str] = set()  # the stages this process has recorded

    def _saved(self) -> tuple[dict[str, float], list[str]]:
        saved = json.loads(self.path.read_text()) if self.path.is_file() else {}
        if saved and "seconds" not in saved:  # the first layout, {stage: s}: keep its records
            saved = {"seconds": saved}
        return saved.get("seconds", {}), saved.get("estimated", [])

    def _refresh(self) -> None:
        """The file as it is now, with the stages this process recorded as this process has them."""
        seconds, estimated = self._saved()
        seconds.update({n: self.seconds[n] for n in self._mine})
        estimated = [n for n in estimated if n not in self._mine] + [n for n in self.estimated if n in self._mine]
        self.seconds, self.estimated = seconds, estimated

    def run(self, name: str, fn: Callable[[], Any], done: bool = False,
            estimate: Callable[[], float] | None = None,
            recorded: Callable[[], float | None] | None = None) -> Any:
        """fn() once; its wall time is recorded unless `done` (the output was there already),
        where a missing record is estimated, or NaN (unknown). `recorded()`, where it gives a
        number, is the stage's own count of its seconds and replaces either (this session's
        wall time would miss the sessions before a resume). Prints the stage's name and its
        expected time before, and its time after."""
        self._refresh()
        if done:
            print(f"stage {name}: done before, reusing its output", flush=True)
        else:
            about = self.expected.get(name)
            print(f"stage {name}: running" + (f", about {_duration(about)}" if about else ""), flush=True)
        start = time.perf_counter()
        result = fn()
        if not done:
            self.seconds[name] = round(time.perf_counter() - start, 1)
            print(f"stage {name}: took {_duration(self.seconds[name])}", flush=True)
            self.estimated = [n for n in self.estimated if n != name]
        elif name not in self.seconds:
            self.seconds[name] = estimate() if estimate else float("nan")
            self.estimated.append(name)
        own = recorded() if recorded else None
        if own is not None:
            self.seconds[name] = own
            self.estimated = [n for n in self.estimated if n != name]
        self._mine.add(name)
        self._refresh()
        self.path.write_text(json.dumps({"seconds": self.seconds, "estimated": self.estimated}, indent=1))
        return result


def _duration(seconds: float) -> str:
    """'45 s', '4 min 15 s' or '1 h 38 min'."""
    s = round(seconds)
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60} s" if s % 60 else f"{s // 60} min"
    return f"{s // 3600} h {s % 3600 // 60} min"


def cached(path: Path, compute: Callable[[], Any]) -> Any:
    """The JSON at path if a previous run wrote it, else compute() written there (atomically)."""
    if path.is_file():
        return json.loads(path.read_text())
    obj = compute()
    _write_json(path, obj)
    return obj


def _write_json(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


WARMUP_RUN = "goal_warmup"  # OUT/goal_warmup: the shared distance warm-up (Plan.shared_warmup)
WARMUP_STAGE = "warm-up (shared)"  # its stage's name in the timings


def training_stages(system: str) -> tuple[str, str, str]:
    """The stage names of a system's training: its first pass, its closed-loop collection, and
    its run (the second pass where there is closed-loop data)."""
    return f"train {system} (first pass)", f"collect {system}", f"train {system}"


def shares_warmup(plan: Plan) -> bool:
    return plan.shared_warmup and plan.distance_warmup_steps > 0


def train_system(plan: Plan, system: str, out: Path) -> Path:
    """Train (or resume, or find finished) one system; returns its run directory. With a
    shared warm-up (Plan.shared_warmup) the run is the joint stage alone, its goal pathway
    from OUT/goal_warmup (`train_warmup`), which must be finished. With Plan.dagger_scenes
    this is the system's first run, OUT/first_pass/<run> (`train_second_pass` trains OUT/<run>)."""
    shared = shares_warmup(plan)
    run_dir = first_pass_dir(plan, system, out)
    init_goal = resolve_checkpoint(out / WARMUP_RUN) if shared and not training_done(run_dir) else None
    return _train(plan, plan.model_config(system), run_dir, init_goal, **joint_steps(plan))


def joint_steps(plan: Plan) -> dict[str, int]:
    """TrainConfig overrides of a run that starts from a trained goal pathway: with a shared
    warm-up, the joint stage's steps alone (Plan.steps counts the warm-up's too)."""
    if not shares_warmup(plan):
        return {}
    if not plan.steps:
        raise ReproduceError("Plan.shared_warmup needs Plan.steps (the warm-up's steps are counted in them)")
    return dict(steps=plan.steps - plan.distance_warmup_steps, distance_warmup_steps=0)


FIRST_PASS = "first_pass"  # OUT/first_pass/<run>: a system's run before its closed-loop data
DAGGER = "dagger"  # OUT/dagger/<run>: its hand-overs (`collect`); OUT/dagger/<run>.yaml the data with them


def first_pass_dir(plan: Plan, system: str, out: Path) -> Path:
    """The run that the system's closed-loop data is collected with; without closed-loop data,
    the system's run itself."""
    return out / FIRST_PASS / RUN_NAMES[system] if plan.dagger_scenes else out / RUN_NAMES[system]


def collect_handovers(plan: Plan, system: str, out: Path) -> dict:
    """The first run drives Plan.dagger_scenes (training scenes) at its smallest closed-loop K
    and the expert takes over at its states (`collect.collect`, resumable): OUT/dagger/<run>.
    Returns the totals (scenes, outcomes of the first run's drives, hand-overs)."""
    from .collect import CollectConfig, collect

    model = load_trained(first_pass_dir(plan, system, out))
    config = CollectConfig(K=min(plan.closed_loop_ks(system)), near=plan.dagger_near)
    episode = plan.episode_config()
    return collect(model, list(plan.dagger_scenes), out / DAGGER / RUN_NAMES[system], Path(plan.data), config,
                   episode, workers=plan.workers)


def dagger_data(plan: Plan, system: str, out: Path) -> Path:
    """OUT/dagger/<run>.yaml: every dataset of Plan.data (each by its folder, absolute) and the
    system's hand-overs with Plan.dagger_weight goals per observation."""
    specs = load_data_config(plan.data)
    handovers = out / DAGGER / RUN_NAMES[system]
    datasets: dict[str, dict] = {}
    for split, split_specs in specs.items():
        for spec in split_specs:
            entry = datasets.setdefault(spec.name, {
                "data_folder": str(spec.data_folder.resolve()), "metric_waypoint_spacing": spec.metric_waypoint_spacing,
                "waypoint_spacing": spec.waypoint_spacing, "negative_mining": spec.negative_mining,
                "end_slack": spec.end_slack, "goals_per_obs": spec.goals_per_obs})
            entry[split] = str(spec.split_folder.resolve())
    like = specs["train"][0]
    entry = {"data_folder": str(handovers.resolve()), "waypoint_spacing": like.waypoint_spacing,
             "goals_per_obs": plan.dagger_weight}
    for split in ("train", "test"):  # fewer than collect.TEST_EVERY scenes hold none out
        folder = (handovers / "splits" / split).resolve()
        if (folder / "traj_names.txt").is_file() and (folder / "traj_names.txt").read_text().strip():
            entry[split] = str(folder)
    datasets[f"{DAGGER}_{RUN_NAMES[system]}"] = entry
    path = out / DAGGER / f"{RUN_NAMES[system]}.yaml"
    path.write_text(yaml.safe_dump({"datasets": datasets}, sort_keys=False))
    return path


def train_second_pass(plan: Plan, system: str, out: Path) -> Path:
    """The system's run OUT/<run>: as the first, on the data with its hand-overs
    (`dagger_data`), its goal pathway (g, f_d, f_p) from the first run and the rest fresh."""
    run_dir = out / RUN_NAMES[system]
    done = training_done(run_dir)  # (a release's folder, say): its settings are still checked
    init_goal = None if done else resolve_checkpoint(first_pass_dir(plan, system, out))
    data = None if done else str(dagger_data(plan, system, out))
    return _train(plan, plan.model_config(system), run_dir, init_goal, data=data,
                  **{**joint_steps(plan), "distance_warmup_steps": 0})


def train_warmup(plan: Plan, out: Path) -> Path:
    """The shared distance warm-up (g, f_d and f_p on L_dist and L_pose, every goal visible):
    Plan.distance_warmup_steps steps of its own run, OUT/goal_warmup, the model without depth
    (the warm-up does not run h), at a constant rate (Plan.distance_warmup_lr, or lr) after the
    preset's short ramp: the schedule measured (the systems' joint runs have their own)."""
    return _train(plan, plan.model_config("FlowNav-without-depth"), out / WARMUP_RUN, None,
                  steps=plan.distance_warmup_steps, distance_warmup_steps=plan.distance_warmup_steps,
                  flip_prob=plan.warmup_flip_prob, scheduler="constant",
                  batch_size=plan.warmup_batch_size or plan.batch_size)


WARMUP_CHECK = "warmup_check.json"  # in OUT/goal_warmup: `check_warmup`'s record


def check_warmup(plan: Plan, out: Path) -> dict:
    """f_d's distance_r2 on g's token after the shared warm-up (`goal_token_distance_r2`), on
    the test split whole and on as many samples of the train split: whether the warm-up
    learned the distance (train) and whether it carries to held-out scenes (test, the gate)."""
    checkpoint = resolve_checkpoint(out / WARMUP_RUN)
    model = load_trained(out / WARMUP_RUN)
    test = load_test_set(checkpoint, model, plan.data, seed=0, split="test")
    test_r2, n_test = goal_token_distance_r2(model, test)
    train = load_test_set(checkpoint, model, plan.data, seed=0, split="train")
    train_r2, n_train = goal_token_distance_r2(model, train, max_samples=n_test)
    return {"step": load_checkpoint(checkpoint).meta["step"], "train_r2": train_r2, "n_train": n_train,
            "test_r2": test_r2, "n_test": n_test}


def warmup_gate_failure(plan: Plan, out: Path, check: Mapping[str, float]) -> str | None:
    """Why the joint runs must not start from this warm-up, in one line; None when they may."""
    if plan.warmup_gate is None or check["test_r2"] >= plan.warmup_gate:
        return None
    return (f"{out / WARMUP_RUN}: after {check['step']:,} warm-up steps f_d on g's token explains "
            f"{check['test_r2']:.2f} of the test split's distance variance (train {check['train_r2']:.2f}), "
            f"under Plan.warmup_gate {plan.warmup_gate:g}: a dead goal pathway the joint runs would "
            f"keep; remove {out / WARMUP_RUN} and train it again (a larger warm-up batch or more steps)")


def _train(plan: Plan, model_config: FlowNavConfig, run_dir: Path, init_goal: Path | None,
           data: str | None = None, **overrides: Any) -> Path:
    warmup = dict(warmup_steps=plan.lr_warmup_steps, warmup_epochs=0.0) if plan.lr_warmup_steps else {}
    train_config = TrainConfig.preset(plan.preset, **{**dict(
        batch_size=plan.batch_size, epochs=plan.epochs, steps=plan.steps, lr=plan.lr,
        distance_warmup_steps=plan.distance_warmup_steps, distance_warmup_lr=plan.distance_warmup_lr,
        num_workers=0, save_every=plan.save_every, near_obstacle_repeat=plan.near_obstacle_repeat,
        flip_prob=plan.flip_prob, **warmup), **overrides})
    saved = run_dir / "config.yaml"
    if saved.is_file():
        changed = config_changes(saved, model_config, train_config)
        if changed:
            raise ReproduceError(f"{run_dir} holds a run with other settings ({', '.join(changed)}); "
                                 "remove it or choose another --out")
    if training_done(run_dir):  # finished (perhaps a release file's folder): nothing to build
        return run_dir
    trainer = Trainer(model_config, train_config, data or plan.data, run_dir, setup_distributed("cpu"), resume=True,
                      init_goal=init_goal)
    if trainer.step < trainer.total_steps:
        trainer.run()
    return run_dir


def training_length(plan: Plan) -> str:
    """ "6,500 steps" or "3 epochs", as the plan sets it."""
    return f"{plan.steps:,} steps" if plan.steps else f"{plan.epochs} epochs"


def training_done(run_dir: Path) -> bool:
    latest = latest_checkpoint(run_dir)
    if latest is None:
        return False
    meta = load_checkpoint(latest).meta
    return meta.get("step") is not None and meta.get("step") >= meta.get("total_steps", math.inf)


def load_trained(run_dir: Path) -> FlowNav:
    """The run's EMA weights as its release checkpoint holds them (`release_rounded`): every
    stage measures the policy that `publish` ships."""
    return release_rounded(load_flownav(resolve_checkpoint(run_dir)))


def training_samples(run_dir: Path) -> int:
    """How many training samples the run's data gave (recorded in its checkpoint)."""
    return int(load_checkpoint(resolve_checkpoint(run_dir)).meta["train_samples"])


def offline_metrics(plan: Plan, model: FlowNav, run_dir: Path) -> list[dict]:
    """evaluate_model's records at plan.offline_ks; a DDPM system's twice, under its own
    ("leading", upstream's) timestep spacing and again under "trailing", the fair few-step
    baseline (records carry "ddpm_spacing"; the baseline's also "spacing_baseline")."""
    test = load_test_set(resolve_checkpoint(run_dir), model, plan.data, seed=0)
    records, _ = evaluate_model(model, test, list(plan.offline_ks), max_batches=plan.offline_batches)
    if model.config.objective == "ddpm" and model.config.ddpm_timestep_spacing != "trailing":
        trailing, _ = evaluate_model(with_ddpm_spacing(model, "trailing"), test, list(plan.offline_ks),
                                     max_batches=plan.offline_batches)
        records += [{**r, "spacing_baseline": True} for r in trailing]
    return records


def own_spacing(records: list[dict]) -> list[dict]:
    """A system's offline records under its own sampler (every CFM record), without the
    trailing-spacing baseline that `offline_metrics` adds for DDPM."""
    return [r for r in records if not r.get("spacing_baseline")]


def diagnostics(plan: Plan, model: FlowNav, run_dir: Path) -> list[dict]:
    """`evaluate.diagnose` on the train and the test split, at the table's K."""
    checkpoint = resolve_checkpoint(run_dir)
    return [dataclasses.asdict(d) for d in diagnose_splits(
        model, lambda split: load_test_set(checkpoint, model, plan.data, seed=0, split=split), plan.table_k,
        max_batches=plan.diagnostics_batches, max_queries=plan.localisation_queries)]


def print_gates(system: str, records: list[dict]) -> list[str]:
    """Print a system's diagnostics and the gates its test split fails; returns those."""
    diags = [Diagnostics(**r) for r in records]
    failed = diags[-1].failed_gates()
    print(f"diagnostics {system}:\n{format_diagnostics(diags)}", flush=True)
    print(f"gates {system}: " + (f"FAILS {'; '.join(failed)}: its closed-loop navigation measures "
                                 "exploration, not goal-following" if failed else "passes every gate"),
          flush=True)
    return failed


def closed_loop_runs(plan: Plan, system: str, model: FlowNav, mode: str, plot_dir: Path | None,
                     localisation: str = "model") -> list[dict]:
    config = plan.episode_config(localisation=localisation)
    if mode == "recover":
        return sim_eval(model, mode, [plan.table_k], plan.recover_episodes, plan.seeds(), config,
                        system=system, plot_dir=plot_dir, workers=plan.workers)
    return sim_eval(model, mode, plan.closed_loop_ks(system), plan.episodes, plan.seeds(), config,
                    system=system, plot_dir=plot_dir, workers=plan.workers)


UNTUNED_K = 2  # the K of the navigation goal (FlowNav at K = 2)


def untuned_runs(plan: Plan, model: FlowNav) -> list[dict]:
    """FlowNav navigating at UNTUNED_K in Plan.untuned_seeds, as in the held-out scenes."""
    config = plan.episode_config()
    return sim_eval(model, "navigate", [UNTUNED_K], plan.episodes, list(plan.untuned_seeds), config,
                    system="FlowNav", workers=plan.workers)


def steadiness_runs(plan: Plan, model: FlowNav) -> list[dict]:
    """FlowNav navigating the held-out routes at plan.steadiness_k once per (sample choice,
    smoothing_s) of plan.steadiness: the same starts and routes for each."""
    records = []
    for choose, smoothing in plan.steadiness:
        config = plan.episode_config(choose=choose)
        config.robot = dataclasses.replace(config.robot, smoothing_s=smoothing)
        records += sim_eval(model, "navigate", [plan.steadiness_k], plan.episodes, plan.seeds(), config,
                            system="FlowNav", workers=plan.workers)
    return records


def guidance_runs(plan: Plan, model: FlowNav) -> list[dict]:
    """FlowNav navigating the held-out routes at plan.steadiness_k once per guidance weight of
    plan.guidance: the same starts and routes for each."""
    records = []
    for weight in plan.guidance:
        records += sim_eval(model, "navigate", [plan.steadiness_k], plan.episodes, plan.seeds(),
                            plan.episode_config(guidance=weight), system="FlowNav", workers=plan.workers)
    return records


def guidance_lines(records: list[dict]) -> list[str]:
    """The guidance table: per weight success, collisions, major collisions and dw."""
    default = EpisodeConfig().guidance
    groups: dict[float, list[dict]] = {}
    for r in records:
        groups.setdefault(r["guidance"], []).append(r)
    L = ["", "## Classifier-free guidance", "",
         f"FlowNav navigating the held-out routes at K = {records[0]['K']}, the same starts for every row, "
         "each step integrating v_masked + w (v_goal - v_masked): the velocity from the goal-masked "
         "context of the same frames, moved w times its difference to the subgoal's (`model.guided`; "
         "`sim-eval --guidance`, the deploy parameter `guidance`). w = 1 is the paper's sampler. "
         "Goal masking trains both velocities in the one network.", "",
         "| w | episodes | success [95% CI] | collisions / run [95% CI] | major collisions | dw / tick (rad/s) | "
         "expert's dw | default |", "|---" * 8 + "|"]
    for weight, rs in groups.items():
        r = summarise(rs)[0]
        majors = sum(bool(x["major_collisions"]) for x in rs)
        L.append(f"| {weight:g} | {r['episodes']} | {_ci(r, 'success')} | {_ci(r, 'collisions_per_run')} | "
                 f"{majors} of {len(rs)} | {r['dw_per_tick']:.3f} | {r['expert_dw_per_tick']:.3f} | "
                 f"{'yes' if weight == default else ''} |")
    return L


def steadiness_lines(records: list[dict]) -> list[str]:
    """The steadiness table: per (sample choice, smoothing) success, collisions and the mean
    |change of w| between decisions beside the expert's on the same routes."""
    default = (EpisodeConfig().choose, EpisodeConfig().robot.smoothing_s)
    groups: dict[tuple[str, float], list[dict]] = {}
    for r in records:
        groups.setdefault((r["choose"], r["smoothing_s"]), []).append(r)
    L = ["", "## Steadiness: the sample choice and command smoothing", "",
         f"FlowNav navigating the held-out routes at K = {records[0]['K']}, the same starts for every row. "
         "dw is the mean |change of the angular command| between consecutive decisions (rad/s), the "
         "expert's from its heading on the same routes: a robot that shakes between left and right "
         "has a large dw. \"first\" is upstream's choice (sample 0, a new random draw each tick); "
         "\"consistent\" takes the sample nearest the previous tick's plan; \"mean\" drives the mean of "
         "the samples; smoothing is the time "
         "constant of a first-order low-pass on (v, w) (`RobotConfig.smoothing_s`, the deploy "
         "parameter `smoothing_s`, `sim-eval --smoothing`)."
         + (f" Every row samples with the default guidance, w = {EpisodeConfig().guidance:g} (the next table "
            "varies it), so no row is upstream's sampler as a whole." if EpisodeConfig().guidance != 1.0 else ""),
         "",
         "| sample choice | smoothing (s) | episodes | success [95% CI] | collisions / run [95% CI] | "
         "dw / tick (rad/s) | expert's dw | default |", "|---" * 8 + "|"]
    rows = {setting: summarise(rs)[0] for setting, rs in groups.items()}
    for (choose, smoothing), r in rows.items():
        L.append(f"| {choose} | {smoothing:g} | {r['episodes']} | {_ci(r, 'success')} | "
                 f"{_ci(r, 'collisions_per_run')} | {r['dw_per_tick']:.3f} | {r['expert_dw_per_tick']:.3f} | "
                 f"{'yes' if (choose, smoothing) == default else ''} |")
    if default in rows:
        r = rows[default]
        steady = r["dw_per_tick"] <= r["expert_dw_per_tick"]
        L += ["", f"With the default ({default[0]}, smoothing {default[1]:g} s) dw is {r['dw_per_tick']:.3f} "
              f"against the expert's {r['expert_dw_per_tick']:.3f}: "
              + ("no larger." if steady else "LARGER: the robot turns back and forth more than the "
                 "demonstrations do.")]
    return L


def print_recovery(system: str, records: list[dict]) -> bool:
    """Print a system's near-miss recovery beside the expert's; returns whether it passes
    RECOVER_GATE."""
    row = summarise(records)[0]
    passed = row["success"] >= RECOVER_GATE
    print(f"recover {system}: {_ci(row, 'success')} of {row['episodes']} near-miss starts without a "
          f"collision (the expert: {row['expert_success']:.2f}); "
          + ("passes" if passed else f"FAILS (< {RECOVER_GATE:g}): its navigation runs end at their first "
             "near miss"), flush=True)
    return passed


def latency_table(plan: Plan, models: dict[str, FlowNav]) -> list[dict]:
    """Median control tick (ms) of every system and K on the accelerated streaming policy, the
    way the robot runs it, with its MACs and now / floor: every tick is built first, then all
    are timed round-robin in plan.latency_rounds rounds, each with its own matmul roof, as
    `bench` does (`bench.time_in_rounds`)."""
    entries = []
    for system, model in models.items():
        fast = accelerate(model)
        for task in MODES:
            for K in plan.latency_ks:
                # warm-up 10: the JIT's profiling executor re-optimises over the first calls
                # navigate: guided as the closed loop's default (EpisodeConfig.guidance)
                guidance = EpisodeConfig().guidance if task == "navigate" else 1.0
                tick, macs = warmed_tick(fast, model, "streaming", task, K, warmup=10, guidance=guidance)
                entries.append(({"system": system, "task": task, "K": K, "macs": macs,
                                 "threads": torch.get_num_threads()}, tick))
    time_in_rounds(entries, plan.latency_repeats, plan.latency_rounds)
    for rec, _ in entries:
        print(f"latency {rec['system']:22s} {rec['task']:8s} K={rec['K']:2d} {rec['ms_median']:7.2f} ms "
              f"({rec['now_over_floor']:.1f}x its floor)", flush=True)
    return [rec for rec, _ in entries]


def run(plan: Plan, out: Path, report_name: str = "RESULTS.md") -> Path:
    """Every stage, skipping those whose output exists; returns the report's path."""
    out.mkdir(parents=True, exist_ok=True)
    timings = Timings(out / "timings.json", plan.expected_seconds)
    if plan.generate:
        data = out / "data"
        timings.run("data", lambda: generate_data(data, plan.generate, plan.close_calls),
                    done=(data / "data.yaml").is_file())
        plan = dataclasses.replace(plan, data=str(data / "data.yaml"))
    _write_json(out / "plan.json", dataclasses.asdict(plan))
    check_path = out / WARMUP_RUN / WARMUP_CHECK
    check = None
    # with every system trained (run folders made from release files, say) the warm-up feeds
    # nothing more: it is not trained again, and its check is reported where kept; with
    # closed-loop data it feeds the first passes alone
    feeds = not all(training_done(first_pass_dir(plan, s, out)) or training_done(out / RUN_NAMES[s])
                    for s in plan.systems)
    if shares_warmup(plan) and (feeds or training_done(out / WARMUP_RUN)):
        timings.run(WARMUP_STAGE, lambda: train_warmup(plan, out), done=training_done(out / WARMUP_RUN),
                    estimate=lambda: estimated_training_seconds(out / WARMUP_RUN),
                    recorded=lambda: training_seconds(out / WARMUP_RUN))
        check = timings.run("warm-up check", lambda: cached(check_path, lambda: check_warmup(plan, out)),
                            done=check_path.is_file())
    elif shares_warmup(plan) and check_path.is_file():
        check = json.loads(check_path.read_text())
    if check is not None:
        print(f"warm-up check: f_d on g's token, distance R^2 train {check['train_r2']:.2f} "
              f"({check['n_train']} samples), test {check['test_r2']:.2f} ({check['n_test']})", flush=True)
        failure = warmup_gate_failure(plan, out, check)
        if failure and feeds:
            raise ReproduceError(failure)
    run_dirs: dict[str, Path] = {}
    handovers: dict[str, dict] = {}
    for system in plan.systems:
        run_dir, first = out / RUN_NAMES[system], first_pass_dir(plan, system, out)
        totals = out / DAGGER / RUN_NAMES[system] / "totals.json"
        first_stage, collect_stage, train_stage = training_stages(system)
        if first != run_dir and not training_done(run_dir):  # its first pass and closed-loop data feed it
            timings.run(first_stage, lambda s=system: train_system(plan, s, out),
                        done=training_done(first), estimate=lambda d=first: estimated_training_seconds(d),
                        recorded=lambda d=first: training_seconds(d))
            handovers[system] = timings.run(collect_stage, lambda s=system, p=totals: cached(
                p, lambda: collect_handovers(plan, s, out)), done=totals.is_file())
            print(f"closed-loop data {system}: {json.dumps(handovers[system])}", flush=True)
        elif totals.is_file():  # trained before (a release's folder, say): its record, where kept
            handovers[system] = json.loads(totals.read_text())
        train = train_second_pass if first != run_dir else train_system
        run_dirs[system] = timings.run(train_stage, lambda s=system, t=train: t(plan, s, out),
                                       done=training_done(run_dir),
                                       estimate=lambda d=run_dir: estimated_training_seconds(d),
                                       recorded=lambda d=run_dir: training_seconds(d))
    models = {system: load_trained(run_dir) for system, run_dir in run_dirs.items()}

    def per_system(stage: str, compute: Callable[[FlowNav, Path], list[dict]]) -> dict[str, list[dict]]:
        """compute(model, run_dir) of every system, cached in OUT/<stage>/<run name>.json."""
        results = {}
        for system, model in models.items():
            path = out / stage / f"{RUN_NAMES[system]}.json"
            results[system] = timings.run(
                f"{stage} {system}", lambda m=model, p=path, d=run_dirs[system]: cached(
                    p, lambda: compute(m, d)), done=path.is_file())
        return results

    offline = per_system("offline", lambda m, d: offline_metrics(plan, m, d))
    diags = per_system("diagnostics", lambda m, d: diagnostics(plan, m, d))
    for system, records in diags.items():
        print_gates(system, records)
    recover: list[dict] = []
    if plan.recover_episodes:
        for system, model in models.items():
            path = out / "closed_loop" / f"{RUN_NAMES[system]}_recover.json"
            records = timings.run(f"recover {system}", lambda s=system, m=model, p=path: cached(
                p, lambda: closed_loop_runs(plan, s, m, "recover", None)), done=path.is_file())
            print_recovery(system, records)
            recover += records

    steadiness: list[dict] = []
    if plan.steadiness and "FlowNav" in models:
        path = out / "closed_loop" / "flownav_steadiness.json"
        steadiness = timings.run("steadiness FlowNav", lambda: cached(
            path, lambda: steadiness_runs(plan, models["FlowNav"])), done=path.is_file())

    guided: list[dict] = []
    if plan.guidance and "FlowNav" in models:
        path = out / "closed_loop" / "flownav_guidance.json"
        guided = timings.run("guidance FlowNav", lambda: cached(
            path, lambda: guidance_runs(plan, models["FlowNav"])), done=path.is_file())

    closed: list[dict] = []
    for system, model in models.items():
        runs = [(mode, "model") for mode in MODES] + ([("navigate", "oracle")] if plan.oracle else [])
        for mode, localisation in runs:
            name = f"{RUN_NAMES[system]}_{mode}" + ("_oracle" if localisation == "oracle" else "")
            path = out / "closed_loop" / f"{name}.json"
            plots = out / "closed_loop" / "plots" / RUN_NAMES[system] / localisation
            closed += timings.run(
                f"closed loop {system} {mode}" + (" (oracle)" if localisation == "oracle" else ""),
                lambda s=system, m=model, mo=mode, p=path, d=plots, lo=localisation: cached(
                    p, lambda: closed_loop_runs(plan, s, m, mo, d, lo)), done=path.is_file())

    untuned: list[dict] = []
    if plan.untuned_seeds and "FlowNav" in models and UNTUNED_K in plan.closed_loop_ks("FlowNav"):
        path = out / "closed_loop" / "flownav_navigate_untuned.json"
        untuned = timings.run("closed loop FlowNav navigate (untuned scenes)", lambda: cached(
            path, lambda: untuned_runs(plan, models["FlowNav"])), done=path.is_file())

    path = out / "latency.json"  # measured again whenever the systems change: side by side
    if path.is_file() and {r["system"] for r in json.loads(path.read_text())} != set(models):
        path.unlink()
    latency = timings.run("latency", lambda: cached(path, lambda: latency_table(plan, models)),
                          done=path.is_file())

    figures = out / "figures"
    timings.run("figures", lambda: make_figures(plan, out, figures, models, run_dirs, offline, latency))
    report = out / report_name
    samples = training_samples(next(iter(run_dirs.values())))
    report.write_text(write_report(plan, timings, offline, closed, latency, figures.name, samples, diags,
                                   recover, steadiness, check, handovers, untuned, guided))
    print(f"wrote {report}")
    return report


def generate_data(folder: Path, parts: tuple[tuple[int, int, int], ...], close_calls: float = 0.0) -> Path:
    """The full run's training set: for each (seed, train scenes, test scenes) part,
    `make-sample --seed SEED --close-calls CLOSE_CALLS` into FOLDER/seedSEED (a part already
    there is kept, and must have been made with the same options), and
    FOLDER/data.yaml, the upstream `datasets:` layout naming every part's train and test
    split (16 held-out scenes in the full run). Seed 0's scenes begin with the committed
    data/sample's; each seed has at most 500 training scenes (`sample.scene_seeds`), so more
    scenes take more seeds."""
    from .sim.sample import make_sample

    datasets = {}
    for seed, train_scenes, test_scenes in parts:
        part = folder / f"seed{seed}"
        if (part / "scenes.json").is_file():
            options = json.loads((part / "scenes.json").read_text()).get("options", {})
            made = (options.get("train_scenes"), options.get("test_scenes"), options.get("close_calls", 0.0))
            if made != (train_scenes, test_scenes, close_calls):
                raise ReproduceError(f"{part} was made with train_scenes, test_scenes, close_calls = "
                                     f"{made}, this plan asks for {(train_scenes, test_scenes, close_calls)}; "
                                     "remove it or choose another --out")
        else:
            make_sample(part, seed=seed, train_scenes=train_scenes, test_scenes=test_scenes,
                        workers=min(2, os.cpu_count() or 1), close_calls=close_calls)
        spacing = load_data_config(part / "gnm")["train"][0].waypoint_spacing
        entry = {"data_folder": f"seed{seed}/gnm", "waypoint_spacing": spacing,
                 "train": f"seed{seed}/gnm/splits/train"}
        if test_scenes:
            entry["test"] = f"seed{seed}/gnm/splits/test"
        datasets[f"sim_seed{seed}"] = entry
    path = folder / "data.yaml"
    path.write_text(yaml.safe_dump({"datasets": datasets}, sort_keys=False))
    return path


def training_seconds(run_dir: Path) -> float | None:
    """The wall seconds a finished run's last checkpoint counts over all its sessions (None
    where it was written before checkpoints kept them)."""
    return load_checkpoint(resolve_checkpoint(run_dir)).meta.get("train_seconds")


def estimated_training_seconds(run_dir: Path) -> float:
    """For a run trained outside `reproduce` (e.g. by `train` with the same settings): its
    steps times batch over the median logged throughput."""
    log, config = run_dir / "metrics.jsonl", run_dir / "config.yaml"
    train = [r for r in read_metrics(log, "train") if r.get("samples_per_s")] if log.is_file() else []
    if not train or not config.is_file():
        return float("nan")
    batch = load_run_config(config)[1].batch_size
    return round(train[-1]["step"] * batch / float(np.median([r["samples_per_s"] for r in train])), 1)


# ---------------------------------------------------------------------------------------------
# Figures
# ---------------------------------------------------------------------------------------------


def make_figures(plan: Plan, out: Path, figures: Path, models: dict[str, FlowNav], run_dirs: dict[str, Path],
                 offline: dict[str, list[dict]], latency: list[dict]) -> None:
    from matplotlib.figure import Figure  # no pyplot: a notebook's own figures keep its backend

    figures.mkdir(parents=True, exist_ok=True)
    # Training losses.
    fig = Figure(figsize=(7, 4))
    ax = fig.subplots()
    for system, run_dir in run_dirs.items():
        if not (run_dir / "metrics.jsonl").is_file():  # a release adopted without its training log
            continue
        train = read_metrics(run_dir / "metrics.jsonl", "train")
        evals = [r for r in read_metrics(run_dir / "metrics.jsonl", "eval") if "loss" in r]
        line, = ax.plot([r["step"] for r in train], [r["loss"] for r in train], lw=1, label=f"{system} (train)")
        if evals:
            ax.plot([r["step"] for r in evals], [r["loss"] for r in evals], "o--", color=line.get_color(),
                    ms=3, lw=1, label=f"{system} (test)")
    ax.set_yscale("log")
    ax.set_xlabel("optimisation step")
    ax.set_ylabel("loss")
    ax.set_title("Training loss (CFM: velocity MSE; DDPM: noise MSE)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(figures / "losses.png", dpi=90)

    # Quality against K, and against milliseconds.
    fig = Figure(figsize=(10, 4))
    axes = fig.subplots(1, 2)
    ms = {(r["system"], r["K"]): r["ms_median"] for r in latency if r["task"] == "explore"}
    for system, records in offline.items():
        baseline = [r for r in records if r["mode"] == "navigation" and r.get("spacing_baseline")]
        if baseline:
            axes[0].plot([r["K"] for r in baseline], [r["min_ade"] for r in baseline], "x--",
                         label=f"{system}, trailing spacing")
        nav = [r for r in own_spacing(records) if r["mode"] == "navigation"]
        axes[0].plot([r["K"] for r in nav], [r["min_ade"] for r in nav], "o-", label=system)
        pts = [(ms[(system, r["K"])], r["min_ade"]) for r in nav if (system, r["K"]) in ms]
        if pts:
            axes[1].plot(*zip(*pts), "o-", label=system)
            for (x, y), r in zip(pts, [r for r in nav if (system, r["K"]) in ms]):
                axes[1].annotate(f"K={r['K']}", (x, y), fontsize=7, xytext=(3, 3), textcoords="offset points")
    axes[0].set_xlabel("K (integration / denoising steps)")
    axes[0].set_ylabel("min ADE over 8 samples (waypoint spacings)")
    axes[0].set_xscale("log")
    axes[0].set_title("Navigation: trajectory error against K")
    axes[1].set_xlabel("control tick (ms, explore, this CPU)")
    axes[1].set_ylabel("min ADE (waypoint spacings)")
    axes[1].set_title("Quality against latency")
    for ax in axes:
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(figures / "quality_vs_K.png", dpi=90)

    # Fig. 5 of the paper: FlowNav against NoMaD-with-depth at the same observation and noise.
    if "FlowNav" in models and "NoMaD-with-depth" in models:
        test = load_test_set(resolve_checkpoint(run_dirs["FlowNav"]), models["FlowNav"], plan.data, seed=0)
        compare_k_figure(models["FlowNav"], models["NoMaD-with-depth"], test, figures / "compare_K.png",
                         ks=(2, 5, 10))

    # Rollouts: the first scene's first episode of each system at its smallest and largest K.
    for system in models:
        name = RUN_NAMES[system]
        ks = plan.closed_loop_ks(system)
        for mode in MODES:
            for K in sorted({ks[0], ks[-1]}):
                src = out / "closed_loop" / "plots" / name / "model" / f"{mode}_scene{plan.seeds()[0]}_K{K}.png"
                if src.is_file():
                    shutil.copyfile(src, figures / f"rollout_{name}_{mode}_K{K}.png")


# ---------------------------------------------------------------------------------------------
# The report
# ---------------------------------------------------------------------------------------------


def _rate(rows: list[dict], system: str, mode: str, K: int) -> dict | None:
    return next((r for r in rows if r["system"] == system and r["mode"] == mode and r["K"] == K), None)


def _ci(r: dict | None, key: str, digits: int = 2) -> str:
    if r is None:
        return "-"
    lo, hi = r[f"{key}_ci"]
    fmt = f"{{:.{digits}f}}"
    inner = "n/a" if not (math.isfinite(lo) and math.isfinite(hi)) else f"{fmt.format(lo)}, {fmt.format(hi)}"
    return f"{fmt.format(r[key])} [{inner}]"


def _paper(value: float | None) -> str:
    return "-" if value is None else f"{value:g}"


def write_report(plan: Plan, timings: Timings, offline: dict[str, list[dict]], closed: list[dict],
                 latency: list[dict], figures: str, train_samples: int,
                 diags: dict[str, list[dict]] | None = None, recover: list[dict] | None = None,
                 steadiness: list[dict] | None = None, warmup_check: Mapping[str, float] | None = None,
                 handovers: Mapping[str, dict] | None = None, untuned: list[dict] | None = None,
                 guidance: list[dict] | None = None) -> str:
    rows = summarise(closed)
    scenes = plan.seeds()
    n_episodes = plan.episodes * len(scenes)
    seconds = timings.seconds
    total = sum(v for v in seconds.values() if math.isfinite(v))
    L: list[str] = [f"# {plan.title}", ""]
    L += [f"Generated by `python -m flownav_minimal {'demo' if plan.systems == ('FlowNav',) else 'reproduce'}` "
          f"on {time.strftime('%Y-%m-%d')} ({platform.machine()}, {os.cpu_count()} cores, torch "
          f"{torch.__version__}). Every number below comes from that run's folder, each stage's from when the stage "
          "ran (a rerun keeps the stages it finds done; the wall-time table says how long each took); the paper's "
          "published numbers are quoted beside ours where the paper has them.", ""]
    missing = [s for s in SYSTEMS if s not in plan.systems]
    L += ["## Setup", "",
          f"- Systems: {', '.join(plan.systems)}"
          + (f" (not in this run: {', '.join(missing)})." if missing else "."),
          f"- Data: `{plan.data}` (simulated GNM-format trajectories; see data/sample/README.md).",
          f"- Model: the `{plan.preset}` config{' with ' + str(plan.model_overrides) if plan.model_overrides else ''}"
          f"; depth prior `{plan.depth_prior}` (frozen).",
          f"- Training: {training_length(plan)}, batch {plan.batch_size}, AdamW lr {plan.lr:g} with the "
          "half-cosine schedule and EMA weights (the `small` training preset otherwise)"
          + (f"; the first {plan.distance_warmup_steps:,} steps are the distance warm-up (g, f_d and f_p "
             "alone, on L_dist and L_pose" + (f", lr {plan.distance_warmup_lr:g}" if plan.distance_warmup_lr else "")
             + (f", batch {plan.warmup_batch_size}" if shares_warmup(plan) and plan.warmup_batch_size else "")
             + ")" + (", trained once and shared by every system's run (`train --init-goal`)"
                      if shares_warmup(plan) else "") + "." if plan.distance_warmup_steps else ".")
          + (f" After the warm-up, f_d on g's token explained {warmup_check['test_r2']:.2f} of the test "
             f"split's distance variance ({warmup_check['n_test']:,} samples; train "
             f"{warmup_check['train_r2']:.2f})" + (f", against the gate of {plan.warmup_gate:g}"
                                                   if plan.warmup_gate is not None else "") + "."
             if warmup_check else ""),
          *dagger_lines(plan, handovers or {}),
          f"- Closed loop: held-out scenes {scene_span(scenes)}, {plan.episodes} episode(s) per scene and mode "
          f"({n_episodes} per cell). Navigate: the expert drives a 3-6 m route and records a node "
          f"every 4 waypoint steps (upstream's node per second at 4 Hz); the robot starts within 0.15 m "
          f"and 15 degrees of the route's start and must "
          f"come within 0.5 m of the last node within {plan.time_limit_factor:g} x the expert's time "
          f"+ 10 s and before any major collision (frontal, or stuck over 10 s: one the paper counts as "
          f"unrecoverable), where the run ends. Explore: {plan.explore_time:g} s with the goal masked; "
          "success is a run without "
          f"collision (the paper's measure). Policy at 4 Hz on the sim clock, the {EpisodeConfig().robot.controller!r} "
          "controller (RobotConfig.controller) at 20 Hz, v <= 0.3 m/s, w <= 1 rad/s; the "
          f"{EpisodeConfig().choose!r} sample choice, commands smoothed over {EpisodeConfig().robot.smoothing_s:g} s, "
          + (f"navigation samples guided with w = {EpisodeConfig().guidance:g} (classifier-free guidance, "
             "the table below)." if EpisodeConfig().guidance != 1.0 else "no guidance."),
          "- Intervals: 95% Wilson intervals for rates, normal-approximation intervals for means.", "",
          "Wall time of each stage (s):", "", "| stage | seconds |", "|---|---|"]
    estimated = " (estimated: made outside this run and adopted; steps x batch / median logged throughput)"
    L += [f"| {k} | {v:.0f}{estimated if k in timings.estimated else ''} |" for k, v in seconds.items()]
    L += [f"| **total** | **{total:.0f}** ({total / 3600:.2f} h) |", ""]
    L += training_cost_lines(plan, seconds)

    # Table I.
    K = plan.table_k
    L += [f"## Table I: navigation and exploration at K = {K}", "",
          "| system | nav. success | nav. collisions / run | expl. collisions / run | expl. success (no collision) "
          "| expl. area (m^2) | paper: success / coll. / expl. coll. |", "|---" * 7 + "|"]
    for system in plan.systems:
        nav, exp = _rate(rows, system, "navigate", K), _rate(rows, system, "explore", K)
        paper = PAPER_TABLE_I.get(system)
        L.append(f"| {system} | {_ci(nav, 'success')} | {_ci(nav, 'collisions_per_run')} | "
                 f"{_ci(exp, 'collisions_per_run')} | {_ci(exp, 'success')} | {_ci(exp, 'area_m2', 1)} | "
                 f"{' / '.join(map(_paper, paper)) if paper and K == 10 else '-'} |")
    L.append("")
    if any(r["mode"] == "navigate (oracle)" for r in rows):
        L += ["Navigation with oracle localisation (the closest node from the robot's true position, "
              "so the subgoal is always the next node of the map): goal-following apart from the "
              "distance head.", "",
              "| system | K | nav. success (oracle) | nav. success (distance head) | collisions / run (oracle) |",
              "|---" * 5 + "|"]
        for system in plan.systems:
            for k in plan.closed_loop_ks(system):
                oracle, real = _rate(rows, system, "navigate (oracle)", k), _rate(rows, system, "navigate", k)
                if oracle is not None:
                    L.append(f"| {system} | {k} | {_ci(oracle, 'success')} | {_ci(real, 'success')} | "
                             f"{_ci(oracle, 'collisions_per_run')} |")
        L.append("")

    stops = [(system, k, r) for system in plan.systems for k in plan.closed_loop_ks(system)
             if (r := _rate(rows, system, "navigate", k)) and math.isfinite(r.get("stop_rule_success", math.nan))]
    if stops:
        L += ["The robot's own goal rule stops for good at the first decision whose closest node is the map's "
              "last (`deploy`, as upstream's navigate.py); the simulated runs above drive on until within 0.5 m "
              "of the goal, out of time or at a major collision. Under the robot's rule the share of runs "
              "ending within 0.5 m (a run "
              f"that came within 0.5 m first drove on for up to {EpisodeConfig().after_goal_s:g} s to see where "
              "the rule would stop it, and counts as a miss if it did not stop within 0.5 m): "
              + "; ".join(f"{system} K={k} {r['stop_rule_success']:.2f} (success above {r['success']:.2f})"
                          for system, k, r in stops) + ".", ""]
    L += hits_lines(plan, closed)

    depth_systems = [s for s in plan.systems if SYSTEMS[s][1]]
    ks = list(plan.depth_ks)
    L += ["## Table II: navigation against K (depth systems)", "",
          "| system | " + " | ".join(f"K={k} success | K={k} coll. / run" for k in ks) + " | paper (SR, #C per K) |",
          "|---" * (2 + 2 * len(ks)) + "|"]
    for system in depth_systems:
        cells = []
        for k in ks:
            r = _rate(rows, system, "navigate", k)
            cells += [_ci(r, "success"), _ci(r, "collisions_per_run")]
        paper = PAPER_TABLE_II.get(system, {})
        L.append(f"| {system} | " + " | ".join(cells) + " | "
                 + ", ".join(f"K={k}: {paper[k][0]:g}, {paper[k][1]:g}" for k in ks if k in paper) + " |")
    L += ["", "## Table III: exploration success (no collision) against K (depth systems)", "",
          "| system | " + " | ".join(f"K={k}" for k in ks) + " | paper |", "|---" * (2 + len(ks)) + "|"]
    for system in depth_systems:
        paper = PAPER_TABLE_III.get(system, {})
        L.append(f"| {system} | " + " | ".join(_ci(_rate(rows, system, "explore", k), "success") for k in ks)
                 + " | " + ", ".join(f"K={k}: {paper[k]:g}" for k in ks if k in paper) + " |")

    lks = list(plan.latency_ks)
    L += ["", "## Table IV: control tick (ms) against K", "",
          "Median of the accelerated streaming tick (`policy.accelerate`: one new frame encoded, the "
          "context fused, 8 samples drawn), every system measured one after the other in one process "
          "on this CPU. Explore: goal masked; navigate: 9 topological-map candidates scored by the "
          "distance head, then sampling for the closest"
          + (f", guided with w = {EpisodeConfig().guidance:g} as the closed loop is (the goal-masked context "
             "fused too, the U-Net on twice the samples)" if EpisodeConfig().guidance != 1.0 else "")
          + ". The paper ran its inference on an NVIDIA RTX "
          "A500 laptop GPU with the paper-sized model, so only the ratios between K carry over. "
          "In brackets, now / floor: the tick over its floor, its multiply-accumulates at the "
          "float32 matmul rate of this CPU (as `bench` measures both: every tick timed "
          f"round-robin in {plan.latency_rounds} rounds, each after its own matmul measurement, the "
          "median of the rounds' ratios).", "",
          "| system | task | " + " | ".join(f"K={k}" for k in lks) + " | paper (K=2, 5, 10) |",
          "|---" * (3 + len(lks)) + "|"]
    by = {(r["system"], r["task"], r["K"]): r for r in latency}

    def tick(r: dict | None) -> str:
        if r is None:
            return "-"
        return f"{r['ms_median']:.1f}" + (f" ({r['now_over_floor']:.1f}x)" if "now_over_floor" in r else "")

    for system in plan.systems:
        for task in MODES:
            paper = PAPER_TABLE_IV.get(system, {}) if task == "explore" else {}
            L.append(f"| {system} | {task} | " + " | ".join(tick(by.get((system, task, k))) for k in lks)
                     + " | " + (", ".join(f"{paper[k]:g}" for k in (2, 5, 10)) if paper else "-") + " |")

    spec = load_data_config(plan.data)["train"][0]
    step_m = spec.metric_waypoint_spacing * spec.waypoint_spacing
    L += ["", "## Offline metrics on the test split", "",
          f"In waypoint steps ({step_m:.3f} m: {spec.waypoint_spacing} frames of "
          f"{spec.metric_waypoint_spacing} m); 8 samples per observation from the same "
          "noise for every K (see `evaluate.py` for the definitions).", "",
          "The distance column gives the head's MSE and, after the slash, the MSE of always "
          "predicting the mean label (`dist_var`): equal numbers mean the head learned nothing.", ""]
    if any(r.get("spacing_baseline") for records in offline.values() for r in records):
        L += ["The DDPM systems run K of their 10 trained steps as diffusers' default \"leading\" "
              "spacing chooses them, as upstream NoMaD does: K = 1 runs only k = 0, the step trained on "
              "nearly clean actions, and K = 2 runs [5, 0], so neither starts from noise. The rows "
              "\"trailing spacing\" sample the same networks from k = 9 down ([9] at K = 1, [9, 4] at "
              "K = 2; at K = 10 both run 9..0): the fair few-step DDPM baseline. The closed-loop tables "
              "use the leading spacing, the paper's setting.", ""]
    L += ["| system | mode | K | min ADE | min FDE | mean ADE | cos (sequence) | diversity | distance MSE / constant |",
          "|---" * 9 + "|"]
    for system, records in offline.items():
        for r in records:
            dist = "-" if r["dist_mse"] is None else f"{r['dist_mse']:.2f} / {r.get('dist_var', float('nan')):.2f}"
            name = f"{system}, trailing spacing" if r.get("spacing_baseline") else system
            L.append(f"| {name} | {r['mode']} | {r['K']} | {r['min_ade']:.3f} | {r['min_fde']:.3f} | "
                     f"{r['mean_ade']:.3f} | {r['cos_sequence']:.3f} | {r['diversity']:.3f} | {dist} |")

    if diags:
        L += ["", "## Diagnostics: what navigation rests on", "",
              "Measured before the closed loop (`evaluate.diagnose`): the share of the distance "
              "labels' variance the head explains, how much lower the best-of-8 error gets with the "
              f"goal image (K = {plan.table_k}), and the share of steps along each trajectory's own "
              "topological map (a node every 4 steps) at which the node of smallest predicted "
              "distance is within one node of the true one.", ""]
        L += diagnostics_lines(diags)
        if plan.systems == ("FlowNav",) and any(Diagnostics(**r[-1]).failed_gates() for r in diags.values()):
            L += ["", f"{training_length(plan)} are too few for the distance head and the goal pathway "
                  "to learn, so the closed-loop rows above measure exploration. The full run "
                  "(`python -m flownav_minimal reproduce`) trains longer on more scenes; its "
                  "policies ship in data/sample/checkpoints/ and RESULTS.md reports them."]
    if recover:
        L += ["", "## Near-miss recovery", "",
              "The robot starts 5-15 cm short of an obstacle, facing it within 30 degrees, its context "
              "the frames of a straight 0.2 m/s approach, the goal masked (`sim-eval --mode recover`); a "
              "start is recovered when the next 5 s have no collision. The expert column is the "
              "noise-free expert's drive from the same starts to a goal 2-4 m away. A navigation run "
              "that meets a near miss its policy cannot get out of ends in a collision.", "",
              "| system | K | starts | recovered [95% CI] | expert | collisions / run [95% CI] | gate |",
              "|---" * 7 + "|"]
        for r in summarise(recover):
            L.append(f"| {r['system']} | {r['K']} | {r['episodes']} | {_ci(r, 'success')} | "
                     f"{r['expert_success']:.2f} | {_ci(r, 'collisions_per_run')} | "
                     f"{'passes' if r['success'] >= RECOVER_GATE else 'FAILS'} (>= {RECOVER_GATE:g}) |")
    if steadiness:
        L += steadiness_lines(steadiness)
    if guidance:
        L += guidance_lines(guidance)
    L += ["", "## The goals, checked against these numbers", ""]
    L += goal_lines(plan, rows, train_samples, miss_lines(closed, diags or {}, recover=recover or []),
                    untuned=summarise(untuned)[0] if untuned else None,
                    untuned_why=untuned_comparison(untuned, navigation_runs(closed, "FlowNav", UNTUNED_K))
                    if untuned else "")
    L += ["", "## Figures", ""]
    for name, caption in (("losses.png", "Training and test loss of each system."),
                          ("quality_vs_K.png", "Offline navigation error against K, and against the "
                                               "measured control tick."),
                          ("compare_K.png", "FlowNav and NoMaD-with-depth from the same observation and "
                                            "noise at K = 2, 5, 10 (the paper's Fig. 5).")):
        if name != "compare_K.png" or len(depth_systems) == 2:
            L += [f"![{caption}]({figures}/{name})", "", f"*{caption}*", ""]
    for system in plan.systems:
        cks = plan.closed_loop_ks(system)
        for mode in MODES:
            for k in sorted({cks[0], cks[-1]}):
                L += [f"![{system} {mode} K={k}]({figures}/rollout_{RUN_NAMES[system]}_{mode}_K{k}.png)", ""]
    return "\n".join(L) + "\n"


def training_cost_lines(plan: Plan, seconds: Mapping[str, float]) -> list[str]:
    """What training each system took, from the stage table: its first pass, closed-loop
    collection and second pass (or its one run), against the aim of about 1.5 hours on 2 cores;
    the shared warm-up once for all. Nothing when no training stage has a time."""
    def hours(stage: str) -> float | None:
        value = seconds.get(stage)
        return value / 3600 if value is not None and math.isfinite(value) else None

    parts = []
    for system in plan.systems:
        names = ("first pass", "collect", "second pass" if plan.dagger_scenes else "training")
        stages = [(name, hours(stage)) for name, stage in zip(names, training_stages(system))]
        known = [(name, h) for name, h in stages if h is not None]
        if known:
            parts.append(f"{system} {sum(h for _, h in known):.1f} h ("
                         + ", ".join(f"{name} {h:.2f}" for name, h in known) + ")")
    if not parts:
        return []
    warmup = hours(WARMUP_STAGE)
    return [f"Training per system (the wall time of its stages above): {'; '.join(parts)}"
            + (f"; and the warm-up shared by all, {warmup:.2f} h" if warmup is not None else "")
            + (". The aim is about 1.5 h per system on 2 cores." if len(plan.systems) > 1 else "."), ""]


def scene_span(seeds) -> str:
    """Scene seeds as the report names them: runs of consecutive seeds as first-last, in
    order ([500, ..., 507, 1500, ..., 1507] -> "500-507, 1500-1507"; [3, 5] -> "3, 5")."""
    runs: list[list[int]] = []
    for seed in sorted(set(seeds)):
        if runs and seed == runs[-1][-1] + 1:
            runs[-1].append(seed)
        else:
            runs.append([seed])
    return ", ".join(f"{r[0]}-{r[-1]}" if len(r) > 2 else ", ".join(map(str, r)) for r in runs)


def dagger_lines(plan: Plan, handovers: Mapping[str, dict]) -> list[str]:
    """The report's setup line on the closed-loop data (Plan.dagger_scenes): what each
    system's first run did in the training scenes and how many hand-overs it gave."""
    if not plan.dagger_scenes:
        return []
    per = [f"{system}: reached the goal in {t['outcomes'].get('success', 0)} of {t['scenes']}, "
           f"{t['trajectories']['train']:,} hand-overs ({t['trajectories'].get('test', 0):,} held out)"
           for system, t in handovers.items()]
    return [f"- Closed-loop data (DAgger, `collect`): each system's first run drove a navigation route in "
            f"each of {len(plan.dagger_scenes)} training scenes ({scene_span(plan.dagger_scenes)}) at its "
            "smallest closed-loop K, and "
            "the expert took over at the states it reached (every 6 frames"
            + (f", every other frame within {plan.dagger_near:g} m of an obstacle" if plan.dagger_near else "")
            + " and the 8 frames before a major collision); the system's run was then trained again, as "
            f"the first, on the data plus those hand-overs ({plan.dagger_weight} goals per observation), "
            "its goal pathway from the first run" + (": " + "; ".join(per) if per else "") + "."]


def hits_lines(plan: Plan, closed: list[dict]) -> list[str]:
    """What each system ran into at Table I's K: collision events per run by what each hit
    first (`closed_loop.collision_hits`), navigation (distance head) and exploration. Records
    made before the count existed are left out; no table when none has it."""
    K, cells = plan.table_k, {}
    for system in plan.systems:
        for mode in ("navigate", "explore"):
            rs = [r for r in closed if r["system"] == system and r["mode"] == mode and r["K"] == K
                  and r.get("localisation", "model") in ("model", None) and r.get("hits") is not None]
            if rs:
                cells[(system, mode)] = rs
    if not cells:
        return []
    categories = sorted({c for rs in cells.values() for r in rs for c in r["hits"]})
    if not categories:
        return [f"No collision events at K = {K} in these runs.", ""]
    L = [f"What the robots ran into at K = {K}: collision events per run, by what each hit first. In the "
         "simulator glass is drawn nearly transparent but written into the depth buffer, so the simulated "
         "depth prior sees glass panels that the camera hardly shows (a real monocular depth model does "
         "not); low_contrast parts share the floor's or the walls' colour.", "",
         "| system | mode | runs | " + " | ".join(categories) + " |", "|---" * (3 + len(categories)) + "|"]
    for (system, mode), rs in cells.items():
        per_run = [sum(r["hits"].get(c, 0) for r in rs) / len(rs) for c in categories]
        L.append(f"| {system} | {mode} | {len(rs)} | " + " | ".join(f"{v:.2f}" for v in per_run) + " |")
    return L + [""]


def diagnosis_lines(offline: dict[str, list[dict]]) -> list[str]:
    """What the offline records alone say about the two things navigation needs beyond
    exploration: a distance head that localises, and actions that depend on the goal image
    (`diagnostics_lines` adds the localisation accuracy and the train split)."""
    out = []
    for system, records in offline.items():
        records = own_spacing(records)
        nav = {r["K"]: r for r in records if r["mode"] == "navigation"}
        k = max(nav)
        if nav[k].get("dist_var"):
            learned = distance_r2(nav[k])
            out.append(f"- {system}: the distance head explains {100 * learned:.0f}% of the label variance "
                       f"(MSE {nav[k]['dist_mse']:.2f} against {nav[k]['dist_var']:.2f} for a constant); "
                       + ("it has learned next to nothing, so the topological localisation is blind."
                          if learned < 0.1 else "it localises to that extent."))
        gain = goal_gain(records, k)
        out.append(f"- {system}: with the goal image the best-of-8 error at K={k} is {100 * gain:.1f}% "
                   "lower than with the goal masked"
                   + ("; the policy barely uses the goal, so it explores rather than navigates."
                      if gain < 0.05 else "."))
    return out


def diagnostics_lines(diags: dict[str, list[dict]]) -> list[str]:
    """The diagnostics table of every system and split, with the gates, and per system the
    gates its test split fails and what that means for its closed-loop rows."""
    out = ["| system | split | distance R^2 [95%] | goal gain [95%] of observations | localisation (+-1 node) "
           "| goal gain, mean ADE "
           "| distance R^2, goal within 20 deg (share) | action skill | goal gain, goal turned > 60 deg (share) "
           "| near-miss stops: tracked waypoint ahead, model / expert (stops) |",
           "|---" * 10 + "|"]
    verdicts = []
    for system, records in diags.items():
        for r in records:
            d = Diagnostics(**r)
            loc = "-" if d.localisation is None else f"{d.localisation:.2f}"
            out.append(f"| {system} | {d.split} | {d.distance_cell()} | {d.goal_gain_cell()} | {loc} "
                       f"| {d.goal_gain_mean_cell()} | {d.in_view_cell()} | {d.action_skill_cell()} "
                       f"| {d.turning_cell()} | {d.near_miss_cell()} |")
        failed = Diagnostics(**records[-1]).failed_gates()
        verdicts.append(f"- {system}: " + (f"fails {'; '.join(failed)} on the test split: its navigation "
                                            "rows rest on a goal pathway weaker than the gates ask."
                                            if failed else "passes every gate on the test split."))
    out.append(f"| gate (test split) | | >= {GATES['distance_r2']:g} | >= {100 * GATES['goal_gain']:.0f}% | "
               f">= {GATES['localisation']:g} | | | | | |")
    return out + [""] + verdicts


def _fewer(a: dict, b: dict, key: str) -> str:
    """Whether row a has fewer or more of `key` than row b, or neither beyond the intervals."""
    if _overlap(a, b, key):
        return "the intervals overlap: not resolved"
    return "fewer" if a[key] < b[key] else "more"


def _overlap(a: dict, b: dict, key: str = "success") -> bool:
    """Whether the 95% intervals of `key` in two summary rows overlap."""
    return a[f"{key}_ci"][0] <= b[f"{key}_ci"][1] and b[f"{key}_ci"][0] <= a[f"{key}_ci"][1]


def navigation_runs(closed: list[dict], system: str, K: int, localisation: str = "model") -> list[dict]:
    """`system`'s navigation records at K that localised with `localisation`: "model" (its
    distance head; records without the field are the model's) or "oracle"."""
    return [r for r in closed if r["system"] == system and r["mode"] == "navigate" and r["K"] == K
            and (r.get("localisation") or "model") == localisation]


def miss_lines(closed: list[dict], diags: Mapping[str, list[dict]], system: str = "FlowNav", K: int = 2,
               target: float = 0.75, recover: list[dict] = ()) -> list[str]:
    """Why `system`'s navigation at K misses `target`, from this run's records: its failed runs'
    major collisions and what they hit first, its near-miss recovery (`recover` records), its
    rate with oracle localisation, and its test split's goal gain, overall and round a turn.
    Nothing when it meets the target."""
    real = navigation_runs(closed, system, K)
    oracle = navigation_runs(closed, system, K, "oracle")
    failed = [r for r in real if not r["success"]]
    if not real or len(failed) <= (1 - target) * len(real):
        return []
    rate = 1 - len(failed) / len(real)
    out = [f"{system} at K={K} succeeds in {len(real) - len(failed)} of {len(real)} navigation runs, "
           f"{target - rate:.2f} short of {target:g}. Of its {len(failed)} failed runs, "
           f"{sum(r['major_collisions'] > 0 for r in failed)} had a major collision (frontal at 0.15 m/s or "
           "more, or blocked for over 10 s)"]
    hits: dict[str, int] = {}
    for r in failed:
        for category, n in (r.get("hits") or {}).items():
            hits[category] = hits.get(category, 0) + n
    if hits:
        out[-1] += ("; their collision events by what was hit: "
                    + ", ".join(f"{c} {n}" for c, n in sorted(hits.items(), key=lambda kv: -kv[1])))
    out[-1] += ";"
    starts = [r for r in recover if r["system"] == system]
    if starts:
        wins = sum(r["success"] for r in starts)
        expert = sum(bool(r.get("expert_success")) for r in starts)
        out.append(f"from near-miss starts (5-15 cm short of an obstacle, facing it) it gets away without a "
                   f"collision in {wins} of {len(starts)} at K={starts[0]['K']}, the expert in {expert} of "
                   f"{len(starts)}" + (": a near miss ends its run in a collision;" if wins <= len(starts) / 2
                                       else ";"))
    if oracle:
        wins = sum(r["success"] for r in oracle)
        lo, _ = wilson_interval(wins, len(oracle))
        _, hi = wilson_interval(len(real) - len(failed), len(real))
        out.append(f"with the subgoal chosen from the true position (oracle) it succeeds in {wins} of "
                   f"{len(oracle)}: " + ("better beyond the intervals, so localisation costs it runs;" if lo > hi
                                         else "not better beyond the intervals, so localisation is not what "
                                              "it mainly lacks;"))
    test = next((Diagnostics(**r) for r in diags.get(system, []) if r["split"] == "test"), None)
    if test is not None:
        line = f"on the test split the goal lowers its best-of-8 error by {test.goal_gain_cell()} (the gate asks 10%)"
        if test.goal_gain_turning is not None and math.isfinite(test.goal_gain_turning):
            line += f", and by {100 * test.goal_gain_turning:.1f}% where the goal lies round a turn of over 60 degrees"
        out.append(line + ";")
    return out


def untuned_comparison(untuned: list[dict], held: list[dict]) -> str:
    """What tells the untuned scenes' navigation runs from the held-out ones (FlowNav at
    UNTUNED_K, records of both): the two rates' Fisher test, the routes' lengths, the share
    ending at a major collision, and the rates on routes no longer than the held-out median."""
    def count(rs):
        return sum(bool(r["success"]) for r in rs), len(rs)

    (k1, n1), (k2, n2) = count(held), count(untuned)
    if not n1 or not n2:
        return ""
    length = {name: [r["route_length_m"] for r in rs] for name, rs in (("held", held), ("untuned", untuned))}
    median = float(np.median(length["held"]))
    short = [count([r for r in rs if r["route_length_m"] <= median]) for rs in (held, untuned)]
    crashed = [sum(r["major_collisions"] > 0 for r in rs) for rs in (held, untuned)]
    return (f"{k2} of {n2} against {k1} of {n1} held out (Fisher's exact test p = "
            f"{fisher_exact(k1, n1, k2, n2):.2f}); its routes are {np.mean(length['untuned']):.2f} m long on "
            f"average against {np.mean(length['held']):.2f} m, {crashed[1]} of its runs against {crashed[0]} end "
            f"at a major collision, and on routes up to the held-out median ({median:.2f} m) it reaches "
            f"{short[1][0]} of {short[1][1]} against {short[0][0]} of {short[0][1]}.")


def goal_lines(plan: Plan, rows: list[dict], train_samples: int, measured: list[str] = (),
               untuned: dict | None = None, untuned_why: str = "") -> list[str]:
    """The issue's three goals and the paper's claims, each stated with the numbers that decide
    it, and where they disagree, the likely reasons: `measured` (`miss_lines`) first, then the
    differences from the paper's setting. `untuned`: `summarise`'s row of FlowNav's navigation
    in the untuned scenes, checked against the held-out interval; `untuned_why`
    (`untuned_comparison`) follows the check."""
    out: list[str] = []
    reasons = [*measured,
        "a navigating policy needs a distance head that localises and actions that follow the goal "
        "image; the diagnostics above measure both on the test split, and where they are missing, "
        "navigation reduces to exploring until the time runs out;",
        "the policy is the `small` config trained for "
        f"{training_length(plan)} on the {train_samples:,} training samples of `{plan.data}`"
        + (" and its first pass's hand-overs (after that first pass on the data alone)" if plan.dagger_scenes else "")
        + ", against the paper's full model trained for 30 epochs on the GNM datasets plus their own data;",
        "the frozen depth encoder is a 3.7M-parameter prior trained on the simulator's own depth "
        "(held-out AbsRel 0.50, data/sample/README.md), far weaker than Depth-Anything-V2-Small;",
        f"{plan.episodes * len(plan.seeds())} episode(s) per cell leave 95% intervals tens of points wide, "
        "so differences smaller than that are not resolved.",
    ]
    fk2 = _rate(rows, "FlowNav", "navigate", 2)
    nd10 = _rate(rows, "NoMaD-with-depth", "navigate", 10)
    disagreements = 0
    if fk2 is not None:
        met = fk2["success"] >= 0.75
        disagreements += not met
        out.append(f"- FlowNav at K=2 reaches a navigation success of {_ci(fk2, 'success')}: the goal of "
                   f"at least 0.75 is **{'met' if met else 'not met'}** (paper: 0.75).")
    if fk2 is not None and untuned is not None:
        lo, hi = fk2["success_ci"]
        inside = lo <= untuned["success"] <= hi
        disagreements += not inside
        seeds = list(plan.untuned_seeds)
        n = untuned["episodes"]
        out.append(f"- In {len(seeds)} scene{'s' * (len(seeds) != 1)} no setting was chosen on ({scene_span(seeds)}, "
                   f"{n} run{'s' * (n != 1)}), "
                   f"FlowNav at K=2 reaches {_ci(untuned, 'success')}: "
                   + (f"inside the held-out interval [{lo:.2f}, {hi:.2f}], so the held-out rate carries to new scenes."
                      if inside else f"OUTSIDE the held-out interval [{lo:.2f}, {hi:.2f}], "
                      + (f"{lo - untuned['success']:.2f} under its lower end" if untuned["success"] < lo
                         else f"{untuned['success'] - hi:.2f} over its upper end")
                      + ": the held-out rate does not carry to new scenes.")
                   + (f" {untuned_why}" if untuned_why else ""))
    if fk2 is not None and nd10 is not None:
        same = _overlap(fk2, nd10)
        both_fail = max(fk2["success"], nd10["success"]) < 0.5
        disagreements += (not same and fk2["success"] < nd10["success"]) or both_fail
        if same and both_fail:
            verdict = ("the intervals overlap, but both fail most runs: they match at a level the paper's "
                       "claim is not about")
        elif same:
            verdict = ("the intervals overlap: no difference is resolved, consistent with the paper's claim that "
                       "FlowNav at K=2 matches NoMaD-with-depth at K=10")
        elif fk2["success"] > nd10["success"]:
            verdict = "FlowNav at K=2 is better"
        else:
            verdict = "FlowNav at K=2 is worse, against the paper's claim"
        out.append(f"- FlowNav at K=2 ({_ci(fk2, 'success')}) against NoMaD-with-depth at K=10 "
                   f"({_ci(nd10, 'success')}): {verdict}.")
    K = plan.table_k
    for with_depth, without in (("NoMaD-with-depth", "NoMaD"), ("FlowNav", "FlowNav-without-depth")):
        parts = []
        for mode in MODES:
            a, b = _rate(rows, with_depth, mode, K), _rate(rows, without, mode, K)
            if a is None or b is None:
                continue
            verdict = _fewer(a, b, "collisions_per_run")
            disagreements += verdict != "fewer"
            part = f"{mode} {_ci(a, 'collisions_per_run')} against {_ci(b, 'collisions_per_run')} ({verdict})"
            if not _overlap(a, b, "collisions_per_run"):  # fewer collisions, or less driving?
                part += (f", over {a['path_length_m']:.1f} against {b['path_length_m']:.1f} m driven a run: "
                         f"per metre {_ci(a, 'collisions_per_metre')} against {_ci(b, 'collisions_per_metre')} "
                         f"({_fewer(a, b, 'collisions_per_metre')})")
            parts.append(part)
        if parts:
            out.append(f"- Collisions per run at K={K}, {with_depth} against {without}: " + "; ".join(parts) + ".")
    if disagreements:
        out += ["", "Where these numbers disagree with the paper, the likely reasons are:", ""]
        out += [f"- {r}" for r in reasons]
    elif out:
        out += ["", "Every goal checked here agrees with the paper, within the intervals above."]
    return out


# ---------------------------------------------------------------------------------------------
# Publishing and the command line
# ---------------------------------------------------------------------------------------------


def publish(out: Path, report: Path, repo: Path = REPO, releases: bool = True) -> list[Path]:
    """RESULTS.md to the repository root; its figures, the records behind its tables and the
    training logs (records/metrics_<run>.jsonl) to data/sample/results/; and, with `releases`,
    the release checkpoints to data/sample/checkpoints/ (each must fit in 10 MB). Without it
    (a run of `--from-releases`) the release files stay as they are: they are what was
    evaluated, and writing them again would only put this run's folders in their headers."""
    written = []
    results = repo / "data" / "sample" / "results"
    if results.is_dir():
        shutil.rmtree(results)
    shutil.copytree(out / "figures", results)
    records = results / "records"  # what the tables are computed from (notebook 7 reads them)
    records.mkdir()
    for src in [*(out / "closed_loop").glob("*.json"), *(out / "offline").glob("*.json"),
                *(out / "diagnostics").glob("*.json"), out / "latency.json", out / "timings.json",
                out / "plan.json"]:
        stage = src.parent.name
        shutil.copyfile(src, records / (f"{stage}_{src.name}" if stage in ("offline", "diagnostics") else src.name))
    for run in [WARMUP_RUN, *RUN_NAMES.values()]:  # the training logs behind the shipped checkpoints
        if (out / run / "metrics.jsonl").is_file():
            shutil.copyfile(out / run / "metrics.jsonl", records / f"metrics_{run}.jsonl")
        if (out / FIRST_PASS / run / "metrics.jsonl").is_file():  # a first pass before closed-loop data
            shutil.copyfile(out / FIRST_PASS / run / "metrics.jsonl", records / f"metrics_{run}_first_pass.jsonl")
        if (out / DAGGER / run / "totals.json").is_file():
            shutil.copyfile(out / DAGGER / run / "totals.json", records / f"dagger_{run}.json")
    if (out / WARMUP_RUN / WARMUP_CHECK).is_file():
        shutil.copyfile(out / WARMUP_RUN / WARMUP_CHECK, records / WARMUP_CHECK)
    text = report.read_text().replace("](figures/", "](data/sample/results/")
    (repo / "RESULTS.md").write_text(text)
    written += [repo / "RESULTS.md", results]
    return written + (write_releases(out, repo) if releases else [])


def write_releases(out: Path, repo: Path = REPO) -> list[Path]:
    """The float16 release checkpoint of every system of the run whose training is done, in
    data/sample/checkpoints/ (RELEASES; each must fit in 10 MB), with the run's RUN_META."""
    written = []
    plan = json.loads((out / "plan.json").read_text())
    for system, filename in RELEASES.items():
        run_dir = out / RUN_NAMES[system]
        if system not in plan["systems"] or not training_done(run_dir):
            continue
        run_meta = load_checkpoint(resolve_checkpoint(run_dir)).meta
        model = load_trained(run_dir)
        path = save_release(repo / "data" / "sample" / "checkpoints" / filename, model, meta={
            "system": system, "trained_by": "python -m flownav_minimal reproduce",
            "epochs": plan["epochs"], "steps": plan.get("steps", 0), "batch_size": plan["batch_size"],
            "lr": plan["lr"], "data": plan["data"], "weights": "EMA, float16",
            **{k: run_meta[k] for k in RUN_META if k in run_meta}})
        size = path.stat().st_size
        if size > RELEASE_LIMIT_BYTES:
            path.unlink()
            raise ReproduceError(f"{path}: {size / 2**20:.1f} MB, over the 10 MB limit for a shipped checkpoint")
        print(f"wrote {path} ({size / 2**20:.2f} MB)")
        written.append(path)
    return written


PUBLISHED_RECORDS = REPO / "data" / "sample" / "results" / "records"


def adopt_releases(folder: Path, out: Path, systems: tuple[str, ...], records: Path = PUBLISHED_RECORDS) -> None:
    """Run folders OUT/<run> holding the release files in FOLDER (RELEASES, as `publish`
    writes them), so that `run` evaluates the shipped checkpoints without training: a release
    keeps its run's RUN_META, so it is a finished run. Beside each goes its training log from
    RECORDS (records/metrics_<run>.jsonl, the report's loss figure), and the shared warm-up's
    check and log (records/warmup_check.json, metrics_goal_warmup.jsonl) where published. A run
    folder with a checkpoint is kept."""
    for system in systems:
        run_dir = out / RUN_NAMES[system]
        if latest_checkpoint(run_dir) is not None:
            continue
        source = folder / RELEASES[system]
        if not source.is_file():
            raise ReproduceError(f"--from-releases: {source}: no such file (the release of {system})")
        meta = load_checkpoint(source).meta
        missing = [k for k in ("step", "total_steps") if k not in meta]
        if missing:
            raise ReproduceError(f"--from-releases: {source}: its header has no {missing}, so it does not say "
                                 "that its training finished; publish it again")
        target = run_dir / CHECKPOINT_DIR / source.name
        save_release(target, load_flownav(source), meta=meta)  # beside the depth prior it names
        write_latest(target)
        log = records / f"metrics_{RUN_NAMES[system]}.jsonl"
        if log.is_file():
            shutil.copyfile(log, run_dir / "metrics.jsonl")
    warmup = out / WARMUP_RUN  # its check, and its training log for `publish` to keep
    for src, dst in ((records / WARMUP_CHECK, warmup / WARMUP_CHECK),
                     (records / f"metrics_{WARMUP_RUN}.jsonl", warmup / "metrics.jsonl")):
        if src.is_file() and not dst.is_file():
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, dst)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("runs/reproduce"), help="working folder (resumable)")
    parser.add_argument("--publish", action="store_true",
                        help="copy RESULTS.md and figures into the repository and write the release checkpoints")
    parser.add_argument("--systems", help=f"comma-separated subset of {list(SYSTEMS)}")
    parser.add_argument("--from-releases", type=Path, metavar="DIR",
                        help="evaluate the release checkpoints in DIR (e.g. data/sample/checkpoints) instead of "
                             "training: every stage after training, on the shipped weights")
    parser.add_argument("--epochs", type=cli.positive_int)
    parser.add_argument("--episodes", type=cli.positive_int, help="per scene and mode")
    parser.add_argument("--scene-seeds", type=cli.int_list(0, ranges=True),
                        help="comma-separated, A-B for a span (default: the held-out scenes of data/sample)")
    parser.add_argument("--workers", type=cli.positive_int, default=1,
                        help="processes running the closed-loop scenes side by side, one torch thread "
                        "each (at most one per core)")


def plan_from_args(args: argparse.Namespace, base: Callable[..., Plan]) -> Plan:
    kw: dict[str, Any] = {}
    if args.systems:
        systems = tuple(s.strip() for s in args.systems.split(",") if s.strip())
        unknown = [s for s in systems if s not in SYSTEMS]
        if unknown:
            raise ReproduceError(f"--systems: unknown {unknown}; choose from {list(SYSTEMS)}")
        kw["systems"] = systems
    if args.epochs is not None:
        kw["epochs"] = args.epochs
    if args.episodes is not None:
        kw["episodes"] = args.episodes
    if args.scene_seeds:
        kw["scene_seeds"] = tuple(args.scene_seeds)
    if args.workers != 1:
        kw["workers"] = args.workers
    return base(**kw)


def main(args: argparse.Namespace) -> int:
    try:
        plan = plan_from_args(args, Plan.full)
        if args.from_releases:
            adopt_releases(args.from_releases, args.out, plan.systems)
        report = run(plan, args.out)
        if args.publish:
            publish(args.out, report, releases=not args.from_releases)
    except ReproduceError as e:
        print(f"reproduce: {e}", file=sys.stderr)
        return 2
    return 0
