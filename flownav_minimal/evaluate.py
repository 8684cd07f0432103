"""Offline evaluation: trajectory metrics against K (Euler or DDPM steps) on the test split, in
navigation (goal given, goal_mask False) and exploration (goal masked), and their figures.

    python -m flownav_minimal evaluate --checkpoint runs/tiny --data DATA --K 1,2,5,10 \\
        --json runs/tiny/eval.json --figures runs/tiny/figures [--compare runs/nomad]

--checkpoint is a run directory, its checkpoints/latest or a checkpoint file; the EMA weights
are used. Every observation gets S samples (--num-samples, 8 as upstream) from the same noise
A_0 for every mode and K, so that rows differ only in what they vary.

Metrics per (mode, K), over the observations whose action_mask is 1, in the dataset's action
units (waypoint spacings), with p_s,t the t-th waypoint of sample s and g_t the ground truth:

    min_ade        mean over observations of min_s ADE_s,   ADE_s = (1/T_a) sum_t ||p_s,t - g_t||
    min_fde        mean of min_s ||p_s,T_a - g_T_a||  (minimised separately from min_ade)
    mean_ade       mean over observations and samples of ADE_s
    path_ade       ADE of the samples' mean path (1/S) sum_s p_s: the policy's best guess of
                   where the robot goes
    const_ade      the ADE of always predicting the evaluated observations' mean ground-truth
                   path, one fixed guess; a policy whose path_ade is near it has learned next to
                   nothing from the images (recorded per row; not a sampled metric)
    cos_waypoints  upstream's "action_waypts_cos_sim": mean over t of cos(p_s,t, g_t), the cosine
                   between predicted and true cumulative action (waypoint) vectors from the
                   robot; mean over samples
    cos_sequence   upstream's "multi_action_waypts_cos_sim": cos(flat(p_s), flat(g)) of the whole
                   waypoint sequences flattened to 2 T_a numbers; mean over samples
    diversity      mean over sample pairs s != s' of (1/T_a) sum_t ||p_s,t - p_s',t||
    dist_mse       navigation only: (f_d(c) - distance)^2, over every observation (the distance
                   head is trained on all of them, negatives included)
    dist_var       navigation only: the variance of the distance labels over the same
                   observations, i.e. the dist_mse of always predicting their mean; a head
                   with dist_mse near dist_var has learned nothing from the images
    dist_mse_in_view, dist_var_in_view, n_in_view   the same over the observations whose goal
                   is at most IN_VIEW_TURN (20 degrees) of heading away, so that most of the
                   goal's view is in the current frame (`goal_turn` of the dataset)
    time_ms        sampling time per observation: wall time of `FlowNav.sample` on a batch
                   divided by its size (encoding excluded; batching makes it lower than the
                   latency of one observation)

Upstream computed the cosine metrics on one random sample; the mean over S samples has the same
expectation with less variance.

Diagnostics (`diagnose`, `--diagnostics`): three numbers that say whether the parts navigation
rests on have learned, measured on the train and the test split before any closed-loop run:

    distance_r2    1 - dist_mse / dist_var: the share of the distance labels' variance that f_d
                   explains (0 for a head that predicts the mean)
    goal_gain      (min_ade exploration - min_ade navigation) / min_ade exploration at one K:
                   how much better the best of 8 samples gets when the goal image is given
    goal_gain_mean the same with mean_ade: where the 8 samples cover every branch without the
                   goal, the best of them is good either way, and the goal shows in the mean
    goal_gain_turning  goal_gain over the supervised observations whose goal is more than
                   TURNING_GOAL (60 degrees) of heading away (not a gate): where the route turns,
                   the goal is what tells the policy which way; in closed loop the policy's
                   failures are where it drives on while the route turns
    distance_r2_in_view  distance_r2 over the goals within 20 degrees of heading (not a gate):
                   a goal around a corner shares little of its view with the current frame, so
                   two images hardly tell its distance; the gap between the two R^2 says how
                   much of a miss the route's turns explain
    action_skill   1 - path_ade / const_ade in navigation at K (not a gate): the share of the
                   fixed guess's error that the images remove; about 0 for an action head that
                   draws from the data's overall spread whatever it sees
    localisation   on every trajectory of the split, a topological map with a node every
                   `node_steps` waypoint steps (upstream: a node per second at 4 Hz, 4 steps);
                   from the context at each step, the node with the smallest predicted distance
                   among all nodes; the share within +-1 node of the true closest node

    near_miss_advance  at the split's near-miss stops (`GNMDataset.near_miss_stops`: where a
                   close call of make-sample's expert stopped 4-10 cm short of an obstacle, facing
                   it), how far ahead the waypoint the robot steers to (TRACKED_WAYPOINT) lies in
                   the goal-masked samples at K, mean over 8 samples, in waypoint steps; beside
                   the expert's (not a gate). The expert turns in place there (-0.05 steps on the
                   close-call test split of 692 scenes); a policy whose tracked waypoint lies a
                   step or more ahead drives into the obstacle (shipped FlowNav: 2.33, and 0 of
                   48 `closed_loop.recover_episode` runs recovered; 0.93 after training with
                   near_obstacle_repeat 16: 6 of 48), which recover_episode shows in minutes,
                   this in seconds

GATES holds the values a policy must reach before its closed-loop runs mean anything.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from . import cli
from .cli import CommandError
from .data import GNMDataset, load_data_config
from .model import DDPM_SPACINGS, FlowNav, normalize_images, with_ddpm_spacing
from .runs import check_steps, load_model, resolve_checkpoint
from .train import check_device
from .weights import load_checkpoint, load_flownav

MODES = ("navigation", "exploration")
# Minimum values of the diagnostics (test split) below which navigation cannot work.
GATES = {"distance_r2": 0.5, "localisation": 0.8, "goal_gain": 0.10}
IN_VIEW_TURN = math.radians(20.0)  # a goal at most this far off the current heading is "in view"
TURNING_GOAL = math.radians(60.0)  # a goal more than this far off the heading is round a turn
DIAGNOSTIC_SAMPLES = 8  # samples per observation of goal_gain's best-of (upstream's 8)
# the waypoint a robot steers to (navigator.RobotConfig.waypoint_index's default, upstream's)
TRACKED_WAYPOINT = 2
NEAR_MISS_SAMPLES = 256  # near-miss stops per split at most (a seeded draw) for near_miss_advance
NODE_STEPS = 4  # waypoint steps between topological-map nodes (a node per second at 4 Hz in GNM)
METRICS = ("min_ade", "min_fde", "mean_ade", "path_ade", "cos_waypoints", "cos_sequence", "diversity")


# ---------------------------------------------------------------------------------------------
# Metrics
# ---------------------------------------------------------------------------------------------


def trajectory_metrics(samples: Tensor, truth: Tensor) -> dict[str, Tensor]:
    """Per-observation metrics (see the module docstring).

    samples (B, S, T_a, 2) waypoints, truth (B, T_a, 2) -> {name: (B,)} for each of METRICS.
    """
    B, S = samples.shape[:2]
    target = truth[:, None].expand_as(samples)  # (B, S, T_a, 2)
    err = (samples - target).norm(dim=-1)  # (B, S, T_a)
    ade, fde = err.mean(-1), err[..., -1]  # (B, S)
    path_ade = (samples.mean(1) - truth).norm(dim=-1).mean(-1)  # (B,)
    cos_waypoints = F.cosine_similarity(samples, target, dim=-1).mean(-1)  # (B, S)
    cos_sequence = F.cosine_similarity(samples.flatten(2), target.flatten(2), dim=-1)  # (B, S)
    pairwise = (samples[:, :, None] - samples[:, None]).norm(dim=-1).mean(-1)  # (B, S, S), 0 on the diagonal
    diversity = pairwise.sum((1, 2)) / (S * (S - 1)) if S > 1 else samples.new_zeros(B)
    return {"min_ade": ade.min(1).values, "min_fde": fde.min(1).values, "mean_ade": ade.mean(1),
            "path_ade": path_ade, "cos_waypoints": cos_waypoints.mean(1), "cos_sequence": cos_sequence.mean(1),
            "diversity": diversity}


@dataclass
class Totals:
    """Running sums for one (mode, K) row."""

    sums: dict[str, float] = field(default_factory=lambda: dict.fromkeys(METRICS, 0.0))
    count: int = 0  # observations with action_mask = 1
    seconds: float = 0.0  # sampling time
    observations: int = 0  # all observations sampled
    dist_sq: float = 0.0  # navigation: sum of (f_d(c) - distance)^2 over all observations
    label_sum: float = 0.0  # navigation: sum of the distance labels, and of their squares
    label_sq: float = 0.0
    view_count: float = 0.0  # navigation: the same three sums over the goals within IN_VIEW_TURN
    view_dist_sq: float = 0.0
    view_label_sum: float = 0.0
    view_label_sq: float = 0.0
    turning_count: int = 0  # observations that count whose goal is round a turn (TURNING_GOAL)
    turning_min_ade: float = 0.0  # and the sum of their min_ade
    # per observation that counts, in evaluation order (the same in every row): its min_ade and
    # its trajectory's number, for the diagnostics' intervals
    min_ades: list[float] = field(default_factory=list)
    clusters: list[int] = field(default_factory=list)

    def add(self, metrics: dict[str, Tensor], mask: Tensor, seconds: float,
            turning: Tensor | None = None, clusters: Tensor | None = None) -> None:
        """metrics {name: (B,)}; mask (B,) bool, the observations that count; turning (B,) bool,
        the observations whose goal is round a turn; clusters (B,) int, each one's trajectory."""
        for name, values in metrics.items():
            self.sums[name] += values[mask].sum().item()
        self.count += int(mask.sum())
        self.min_ades += metrics["min_ade"][mask].tolist()
        if clusters is not None:
            self.clusters += clusters[mask.cpu()].tolist()
        if turning is not None:
            self.turning_count += int((mask & turning).sum())
            self.turning_min_ade += metrics["min_ade"][mask & turning].sum().item()
        self.seconds += seconds
        self.observations += len(mask)

    def record(self, mode: str, k: int) -> dict:
        n = self.count
        out = {"mode": mode, "K": k, "n": n}
        out.update({name: (s / n if n else None) for name, s in self.sums.items()})
        out["n_turning"] = self.turning_count
        out["min_ade_turning"] = self.turning_min_ade / self.turning_count if self.turning_count else None
        n_obs = max(1, self.observations)
        nav = mode == "navigation"
        out["dist_mse"], out["dist_var"] = (_mse_and_variance(n_obs, self.dist_sq, self.label_sum, self.label_sq)
                                            if nav else (None, None))
        out["n_in_view"] = int(self.view_count) if nav else None
        out["in_view_share"] = self.view_count / n_obs if nav else None
        out["dist_mse_in_view"], out["dist_var_in_view"] = (
            _mse_and_variance(self.view_count, self.view_dist_sq, self.view_label_sum, self.view_label_sq)
            if nav and self.view_count else (None, None))
        out["time_ms"] = 1000 * self.seconds / max(1, self.observations)
        return out


def const_ade(truths: Tensor) -> float | None:
    """The ADE of always guessing the mean of the paths `truths` (N, T_a, 2); None for N = 0."""
    return float((truths - truths.mean(0)).norm(dim=-1).mean()) if len(truths) else None


def _mse_and_variance(n: float, dist_sq: float, label_sum: float, label_sq: float) -> tuple[float, float]:
    """(mean squared error, variance of the labels) from the running sums of n observations."""
    return dist_sq / n, label_sq / n - (label_sum / n) ** 2


# ---------------------------------------------------------------------------------------------
# Running a model over a dataset
# ---------------------------------------------------------------------------------------------


@dataclass
class Example:
    """One observation for the figures: frames uint8 (3, H, W), waypoints (S, T_a, 2) / (T_a, 2)."""

    current: Tensor
    goal: Tensor
    truth: Tensor
    samples: dict[str, Tensor]  # mode -> samples at the figures' K


def _synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def evaluate_model(model: FlowNav, dataset, ks: list[int], num_samples: int = 8, batch_size: int = 16,
                   max_batches: int | None = None, seed: int = 0, num_examples: int = 0
                   ) -> tuple[list[dict], list[Example]]:
    """Metrics records for every (mode, K), and up to num_examples observations with their
    samples at max(ks) for figures. The observations are a seeded shuffle of the dataset; the
    first max_batches batches are used (all when None)."""
    run = _run(model, dataset, ks, num_samples, batch_size, max_batches, seed, num_examples)
    return run.records, run.examples


@dataclass
class _Run:
    """What `_run` measured: the records, the figures' examples, the per-(mode, K) Totals and,
    per observation (all of them, in evaluation order), f_d's squared error, the distance label
    and the trajectory's number."""

    records: list[dict]
    examples: list[Example]
    totals: dict[tuple[str, int], Totals]
    dist_err: np.ndarray
    dist_label: np.ndarray
    dist_cluster: np.ndarray


@torch.no_grad()
def _run(model: FlowNav, dataset, ks: list[int], num_samples: int, batch_size: int,
         max_batches: int | None, seed: int, num_examples: int) -> _Run:
    model.eval()
    device = next(model.parameters()).device
    order = torch.randperm(len(dataset), generator=torch.Generator().manual_seed(seed)).tolist()
    loader = torch.utils.data.DataLoader(torch.utils.data.Subset(dataset, order), batch_size=batch_size)
    totals = {(mode, k): Totals() for mode in MODES for k in ks}
    noise_gen = torch.Generator().manual_seed(seed)
    examples: list[Example] = []
    truths: list[Tensor] = []  # (n_b, T_a, 2) per batch, the ground truths that count
    distances: list[Tensor] = []  # (3, B) per batch: f_d's squared error, label, trajectory
    cluster_of = _trajectory_numbers(dataset)
    T_a = model.config.len_traj_pred
    for b, batch in enumerate(loader):
        if max_batches is not None and b >= max_batches:
            break
        clusters = torch.as_tensor(cluster_of(order[b * batch_size: b * batch_size + len(batch["obs"])]))
        obs = normalize_images(batch["obs"].to(device))  # (B, 3(T_o+1), H, W)
        goal = normalize_images(batch["goal"].to(device))  # (B, 3, H, W)
        truth = batch["actions"].to(device)  # (B, T_a, 2)
        mask = batch["action_mask"].to(device) > 0.5  # (B,)
        goal_turn = batch["goal_turn"].to(device) if "goal_turn" in batch else None  # (B,) radians
        turning = goal_turn > TURNING_GOAL if goal_turn is not None else None
        truths.append(truth[mask].cpu())
        B = len(obs)
        noise = torch.randn((B, num_samples, T_a, 2), generator=noise_gen).to(device)  # A_0, shared
        figure_samples: dict[str, Tensor] = {}
        for mode in MODES:
            cond = model.encode(obs, goal, torch.full((B,), mode == "exploration", device=device))  # (B, D)
            if mode == "navigation":
                labels = batch["distance"].to(device)
                err = (model.distance(cond) - labels) ** 2  # (B,)
                distances.append(torch.stack([err.cpu(), labels.cpu().float(), clusters.float()]))
                dist_sq = err.sum().item()
                label_sum, label_sq = labels.sum().item(), (labels ** 2).sum().item()
                view = (goal_turn <= IN_VIEW_TURN if goal_turn is not None
                        else torch.zeros(B, dtype=torch.bool, device=device))
                view_sums = (float(view.sum()), err[view].sum().item(), labels[view].sum().item(),
                             (labels[view] ** 2).sum().item())
                for k in ks:
                    t = totals[(mode, k)]
                    t.dist_sq += dist_sq
                    t.label_sum += label_sum
                    t.label_sq += label_sq
                    t.view_count += view_sums[0]
                    t.view_dist_sq += view_sums[1]
                    t.view_label_sum += view_sums[2]
                    t.view_label_sq += view_sums[3]
            for k in ks:
                gen = torch.Generator(device=device).manual_seed(seed + 1000 * b + k)  # DDPM's noise
                _synchronize(device)
                start = time.perf_counter()
                samples = model.sample(cond, num_samples, k, generator=gen, noise=noise)  # (B, S, T_a, 2)
                _synchronize(device)
                totals[(mode, k)].add(trajectory_metrics(samples, truth), mask, time.perf_counter() - start,
                                      turning, clusters)
                if k == max(ks):
                    figure_samples[mode] = samples.cpu()
        for i in mask.nonzero().flatten().tolist()[: num_examples - len(examples)]:
            examples.append(Example(batch["obs"][i, -3:], batch["goal"][i], batch["actions"][i],
                                    {mode: s[i] for mode, s in figure_samples.items()}))
    constant = const_ade(torch.cat(truths)) if truths else None  # the same for every row
    records = [{**totals[(mode, k)].record(mode, k), "const_ade": constant} for mode in MODES for k in ks]
    if model.config.objective == "ddpm":  # which trained steps each K ran (with_ddpm_spacing)
        records = [{**r, "ddpm_spacing": model.config.ddpm_timestep_spacing} for r in records]
    dist = torch.cat(distances, dim=1).numpy() if distances else np.zeros((3, 0))
    return _Run(records, examples, totals, dist[0], dist[1], dist[2].astype(int))


def _trajectory_numbers(dataset: GNMDataset) -> Callable[[list[int]], list[int]]:
    """indices -> a number per sample that is the same for samples of one trajectory
    (`GNMDataset.locate`)."""
    numbers: dict[tuple[int, str], int] = {}

    def of(indices: list[int]) -> list[int]:
        out = []
        for i in indices:
            ref = dataset.locate(i)
            out.append(numbers.setdefault((ref.dataset_index, ref.trajectory), len(numbers)))
        return out
    return of


# ---------------------------------------------------------------------------------------------
# Diagnostics: does f_d measure distance, does the goal matter, does localisation work
# ---------------------------------------------------------------------------------------------


@dataclass
class Diagnostics:
    """The diagnostics of one split (see the module docstring); None where not measured."""

    split: str
    distance_r2: float
    goal_gain: float
    localisation: float | None
    K: int  # the step count of goal_gain
    observations: int  # observations of distance_r2
    queries: int  # localisation queries
    goal_gain_mean: float | None = None  # goal_gain on mean_ade (not a gate)
    distance_r2_in_view: float | None = None  # distance_r2 over goals within IN_VIEW_TURN (not a gate)
    in_view_share: float | None = None  # the share of observations with such a goal
    action_skill: float | None = None  # 1 - path_ade / const_ade, navigation (not a gate)
    goal_gain_turning: float | None = None  # goal_gain over goals round a turn (not a gate)
    turning_share: float | None = None  # the share of supervised observations with such a goal
    # 95% intervals of distance_r2 and goal_gain, whole trajectories resampled (`cluster_interval`),
    # and the number of supervised observations goal_gain was measured on
    distance_r2_interval: tuple[float, float] | None = None
    goal_gain_interval: tuple[float, float] | None = None
    goal_observations: int | None = None
    # near_miss_advance (not a gate): the model's and the expert's, and the stops measured
    near_miss_advance: float | None = None
    expert_near_miss_advance: float | None = None
    near_misses: int | None = None

    def near_miss_cell(self) -> str:
        """The tracked waypoint's advance at near-miss stops, model against expert, as a table cell."""
        if not self.near_misses:
            return "-"
        return f"{self.near_miss_advance:.2f} / {self.expert_near_miss_advance:.2f} ({self.near_misses})"

    def distance_cell(self) -> str:
        return f"{self.distance_r2:.2f}" + ("" if self.distance_r2_interval is None else
                                            " [{:.2f}, {:.2f}]".format(*self.distance_r2_interval))

    def goal_gain_cell(self) -> str:
        cell = f"{100 * self.goal_gain:.1f}%"
        if self.goal_gain_interval is not None:
            cell += " [{:.1f}, {:.1f}]".format(*(100 * v for v in self.goal_gain_interval))
        return cell + ("" if self.goal_observations is None else f" of {self.goal_observations}")

    def action_skill_cell(self) -> str:
        return "-" if self.action_skill is None else f"{100 * self.action_skill:.1f}%"

    def goal_gain_mean_cell(self) -> str:
        return "-" if self.goal_gain_mean is None else f"{100 * self.goal_gain_mean:.1f}%"

    def turning_cell(self) -> str:
        """The goal gain for goals round a turn and the share of such goals, as a table cell."""
        if self.goal_gain_turning is None or math.isnan(self.goal_gain_turning):
            return "-"
        return f"{100 * self.goal_gain_turning:.1f}% ({100 * self.turning_share:.0f}%)"

    def in_view_cell(self) -> str:
        """The in-view R^2 and the share of such goals, as a table cell."""
        if self.distance_r2_in_view is None or math.isnan(self.distance_r2_in_view):
            return "-"
        return f"{self.distance_r2_in_view:.2f} ({100 * self.in_view_share:.0f}%)"

    def failed_gates(self) -> list[str]:
        """The GATES this split misses, as "name value < gate" strings."""
        out = []
        for name, gate in GATES.items():
            value = getattr(self, name)
            if value is not None and not value >= gate:
                interval = getattr(self, f"{name}_interval", None)
                out.append(f"{name} {value:.2f} < {gate:g}" + ("" if interval is None else
                                                               " (95% interval {:.2f} to {:.2f})".format(*interval)))
        return out


def distance_r2(record: dict, subset: str = "") -> float:
    """1 - dist_mse / dist_var of a navigation record of `evaluate_model`; subset "_in_view":
    over the goals within IN_VIEW_TURN of heading."""
    var = record.get(f"dist_var{subset}")
    return 1.0 - record[f"dist_mse{subset}"] / var if var else float("nan")


def goal_gain(records: list[dict], k: int, metric: str = "min_ade") -> float:
    """Relative drop of `metric` (min_ade, mean_ade or min_ade_turning) at K when the goal is
    given instead of masked."""
    by_mode = {r["mode"]: r for r in records if r["K"] == k}
    masked, given = by_mode["exploration"][metric], by_mode["navigation"][metric]
    return (masked - given) / masked if masked and given is not None else float("nan")


@torch.no_grad()
def localisation_accuracy(model: FlowNav, dataset, node_steps: int = NODE_STEPS,
                          max_queries: int | None = None, tolerance: int = 1) -> tuple[float, int]:
    """(share of queries localised within ``tolerance`` nodes, number of queries).

    Each trajectory of ``dataset`` becomes a map with a node every node_steps * ws frames (its
    last frame the last node); each step t from the first full context on is a query whose true
    node is the one nearest in time, and whose estimate is argmin_j f_d(c(O_t, node_j)).
    With ``max_queries``, each trajectory gets an equal share of them, spread evenly along it;
    where there are more trajectories than queries, an evenly spaced max_queries of them get
    one each.
    """
    model.eval()
    device = next(model.parameters()).device
    C = model.config.context_size
    n_traj = dataset.num_trajectories
    per_trajectory = None if max_queries is None else max(1, math.ceil(max_queries / max(1, n_traj)))
    trajectories = range(n_traj)
    if max_queries is not None and n_traj > max_queries:
        trajectories = sorted(set(np.linspace(0, n_traj - 1, max_queries).round().astype(int).tolist()))
    hits, queries = 0, 0
    for tid in trajectories:
        _, _, frames, ws = dataset.trajectory(tid)
        T = len(frames)
        node_frames = list(range(0, T, node_steps * ws))
        if node_frames[-1] != T - 1:
            node_frames.append(T - 1)
        if len(node_frames) < 3:
            continue
        frames = np.array(frames)  # (T, H, W, 3) uint8, copied once from the frame cache
        nodes = normalize_images(torch.from_numpy(frames[node_frames]).permute(0, 3, 1, 2).to(device))
        N = len(node_frames)
        steps = list(range(C * ws, T, ws))
        if per_trajectory is not None and len(steps) > per_trajectory:  # evenly along the trajectory
            steps = [steps[i] for i in np.linspace(0, len(steps) - 1, per_trajectory).round().astype(int)]
        for t in steps:
            context = torch.from_numpy(frames[t - C * ws : t + 1 : ws]).permute(0, 3, 1, 2)  # (C+1, 3, H, W)
            obs = normalize_images(context.reshape(1, -1, *context.shape[2:]).to(device))
            cond = model.encode(obs.expand(N, -1, -1, -1), nodes,
                                torch.zeros(N, dtype=torch.bool, device=device))  # (N, D)
            estimate = int(model.distance(cond).argmin())
            truth = min(range(N), key=lambda j: abs(node_frames[j] - t))
            hits += abs(estimate - truth) <= tolerance
            queries += 1
    return hits / max(1, queries), queries


@torch.no_grad()
def goal_token_distance_r2(model: FlowNav, dataset, max_samples: int | None = None, batch_size: int = 64,
                           seed: int = 0) -> tuple[float, int]:
    """(distance_r2 of f_d reading g's token, number of observations): what the distance
    warm-up trains (`FlowNav.goal_distance_loss`), on every observation (negatives included,
    as there) of a seeded shuffle of ``dataset``, its first max_samples (all when None). Only
    g and f_d run, so it costs a small share of `diagnose`: a check of the warm-up before the
    joint stage is trained from it (`reproduce`'s warm-up gate)."""
    model.eval()
    device = next(model.parameters()).device
    order = torch.randperm(len(dataset), generator=torch.Generator().manual_seed(seed)).tolist()[:max_samples]
    loader = torch.utils.data.DataLoader(torch.utils.data.Subset(dataset, order), batch_size=batch_size)
    errors, labels = [], []
    for batch in loader:
        obs = normalize_images(batch["obs"][:, -3:].to(device))  # (B, 3, H, W): the current frame
        token = model.encode_goal(obs, normalize_images(batch["goal"].to(device)))  # (B, D)
        label = batch["distance"].to(device).float()  # (B,)
        errors.append(((model.distance(token) - label) ** 2).cpu())
        labels.append(label.cpu())
    err, label = torch.cat(errors).double(), torch.cat(labels).double()
    var = label.var(unbiased=False).item()
    return (1.0 - err.mean().item() / var if var else float("nan")), len(label)


def diagnose(model: FlowNav, dataset, split: str, k: int, batch_size: int = 16,
             max_batches: int | None = None, localise: bool = True, max_queries: int | None = 400,
             seed: int = 0, run: "_Run | None" = None) -> Diagnostics:
    """The diagnostics of ``model`` on one split (a GNMDataset), on its first max_batches
    batches of a seeded shuffle (None: all of it), with 95% intervals for the gated numbers.
    ``run``: that evaluation already made (`_run` with 8 samples, K among its Ks, the same
    batches and seed), which gives the same numbers as running it again.

    Why all of it: 16 batches of 16 held 89 supervised observations of the full run's 8
    held-out scenes, and gave one checkpoint's goal_gain as 0.5%; all 666 gave 2.9%, with an
    interval still about +-4 points wide."""
    run = run or _run(model, dataset, [k], DIAGNOSTIC_SAMPLES, batch_size, max_batches, seed, 0)
    records = run.records
    nav = next(r for r in records if r["mode"] == "navigation" and r["K"] == k)
    loc, queries = localisation_accuracy(model, dataset, max_queries=max_queries) if localise else (None, 0)
    given, masked = run.totals[("navigation", k)], run.totals[("exploration", k)]
    gain_interval = cluster_interval(
        np.array(given.clusters), lambda w: _weighted_gain(w, np.array(masked.min_ades), np.array(given.min_ades)),
        seed=seed) if given.count else None
    r2_interval = cluster_interval(
        run.dist_cluster, lambda w: _weighted_r2(w, run.dist_err, run.dist_label), seed=seed) \
        if len(run.dist_err) else None
    advance, expert_advance, stops = near_miss_advance(model, dataset, k, seed=seed)
    return Diagnostics(split, distance_r2(nav), goal_gain(records, k), loc, k, nav["n"], queries,
                       goal_gain(records, k, "mean_ade"), distance_r2(nav, "_in_view"),
                       nav["in_view_share"], action_skill(nav),
                       goal_gain(records, k, "min_ade_turning") if nav["n_turning"] else None,
                       nav["n_turning"] / nav["n"] if nav["n"] else None,
                       r2_interval, gain_interval, given.count, advance, expert_advance, stops)


@torch.no_grad()
def near_miss_advance(model: FlowNav, dataset, k: int, max_samples: int = NEAR_MISS_SAMPLES,
                      waypoint: int = TRACKED_WAYPOINT, seed: int = 0, batch_size: int = 64,
                      ) -> tuple[float | None, float | None, int]:
    """(model's advance, expert's advance, stops): the mean forward coordinate of waypoint
    ``waypoint`` (robot frame, waypoint steps) at the dataset's near-miss stops, over 8
    goal-masked samples at K = k (noise seeded) for the model and the recorded drive for the
    expert; at most max_samples stops, a seeded draw. (None, None, 0) without such stops."""
    stops = dataset.near_miss_stops()
    if len(stops) > max_samples:
        stops = sorted(np.random.default_rng(seed).choice(stops, size=max_samples, replace=False).tolist())
    if not stops:
        return None, None, 0
    model.eval()
    device = next(model.parameters()).device
    gen = torch.Generator(device=device).manual_seed(seed)
    advances, expert = [], []
    for start in range(0, len(stops), batch_size):
        batch = torch.utils.data.default_collate([dataset[i] for i in stops[start:start + batch_size]])
        obs = normalize_images(batch["obs"].to(device))
        cond = model.encode(obs, None)  # goal masked
        samples = model.sample(cond, DIAGNOSTIC_SAMPLES, k, generator=gen)  # (B, S, T_a, 2)
        advances.append(samples[:, :, waypoint, 0].mean(1).cpu())
        expert.append(batch["actions"][:, waypoint, 0])
    return float(torch.cat(advances).mean()), float(torch.cat(expert).mean()), len(stops)


def diagnose_splits(model: FlowNav, load_split: Callable[[str], object], k: int, batch_size: int = 16,
                    max_batches: int | None = None, max_queries: int | None = 400, seed: int = 0,
                    test_run: "_Run | None" = None) -> list[Diagnostics]:
    """`diagnose` on the train and the test split (load_split("train" | "test") -> dataset):
    the test split whole (or its first max_batches batches; test_run: its evaluation already
    made, see `diagnose`), the train split on as many batches as the test split had, so that
    both rows rest on samples of one size."""
    test_set = load_split("test")
    test = diagnose(model, test_set, "test", k, batch_size, max_batches, max_queries=max_queries, seed=seed,
                    run=test_run)
    batches = math.ceil(len(test_set) / batch_size) if max_batches is None else max_batches
    train = diagnose(model, load_split("train"), "train", k, batch_size, batches, max_queries=max_queries,
                     seed=seed)
    return [train, test]


def cluster_interval(clusters: np.ndarray, statistic: Callable[[np.ndarray], np.ndarray],
                     draws: int = 2000, seed: int = 0) -> tuple[float, float]:
    """The 95% percentile interval of a statistic under the cluster bootstrap: whole clusters
    (trajectories: the frames of one drive are far from independent) drawn with replacement.

    clusters (n,) int, one per observation; statistic maps weights (draws, n), the number of
    times each observation's cluster was drawn, to (draws,) values."""
    _, index = np.unique(clusters, return_inverse=True)
    n_clusters = index.max() + 1
    counts = np.random.default_rng(seed).multinomial(n_clusters, np.full(n_clusters, 1 / n_clusters),
                                                     size=draws)  # (draws, C)
    values = statistic(counts[:, index].astype(float))
    values = values[np.isfinite(values)]
    if not len(values):
        return float("nan"), float("nan")
    lo, hi = np.percentile(values, [2.5, 97.5])
    return float(lo), float(hi)


def _weighted_gain(w: np.ndarray, masked: np.ndarray, given: np.ndarray) -> np.ndarray:
    """goal_gain of the weighted observations: (mean masked - mean given) / mean masked."""
    m, g = w @ masked, w @ given
    with np.errstate(divide="ignore", invalid="ignore"):
        return (m - g) / m


def _weighted_r2(w: np.ndarray, err: np.ndarray, label: np.ndarray) -> np.ndarray:
    """distance_r2 of the weighted observations: 1 - mean error / variance of the labels."""
    n = w.sum(1)
    mean = w @ label / n
    var = w @ label ** 2 / n - mean ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        return 1.0 - (w @ err / n) / var


def action_skill(record: dict) -> float | None:
    """1 - path_ade / const_ade of a record of `evaluate_model` (None without both)."""
    path, const = record.get("path_ade"), record.get("const_ade")
    return 1.0 - path / const if path is not None and const else None


def format_diagnostics(diagnostics: list[Diagnostics]) -> str:
    """A markdown table of the diagnostics, one row per split, with the gates."""
    k = diagnostics[0].K if diagnostics else "-"
    lines = [f"| split | distance R^2 [95%] | goal gain (K = {k}) [95%] of observations | localisation (+-1 node) "
             "| goal gain, mean ADE "
             "| distance R^2, goal within 20 deg (share) | action skill | goal gain, goal turned > 60 deg "
             "(share) | near-miss stops: tracked waypoint ahead, model / expert (stops) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for d in diagnostics:
        loc = "-" if d.localisation is None else f"{d.localisation:.2f} ({d.queries} queries)"
        mean, view = d.goal_gain_mean_cell(), d.in_view_cell()
        lines.append(f"| {d.split} | {d.distance_cell()} | {d.goal_gain_cell()} | {loc} | {mean} | {view} "
                     f"| {d.action_skill_cell()} | {d.turning_cell()} | {d.near_miss_cell()} |")
    lines.append(f"| gate (test) | >= {GATES['distance_r2']:g} | >= {100 * GATES['goal_gain']:.0f}% | "
                 f">= {GATES['localisation']:g} | (no gate) | (no gate) | (no gate) | (no gate) | (no gate) |")
    return "\n".join(lines)


def format_table(records: list[dict]) -> str:
    """The records as a fixed-width text table."""
    columns = ["mode", "K", "n", *METRICS, "const_ade", "dist_mse", "dist_var", "time_ms"]
    rows = [[("-" if r[c] is None else f"{r[c]:.4g}" if isinstance(r[c], float) else str(r[c]))
             for c in columns] for r in records]
    widths = [max(len(c), *(len(row[i]) for row in rows)) for i, c in enumerate(columns)]
    lines = ["  ".join(c.rjust(w) for c, w in zip(columns, widths))]
    lines += ["  ".join(v.rjust(w) for v, w in zip(row, widths)) for row in rows]
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# Figures
# ---------------------------------------------------------------------------------------------


def plot_trajectories(ax, samples: Tensor, truth: Tensor | None = None, title: str = "") -> None:
    """Top-down in the robot frame, x (forward) up and y (left) to the left: samples (S, T_a, 2)
    in blue, the chosen one (sample 0, as upstream) in yellow, the ground truth (T_a, 2) in green."""

    def draw(waypoints: Tensor, **style) -> None:
        path = torch.cat([waypoints.new_zeros(1, 2), waypoints.float().cpu()])  # from the robot
        ax.plot(-path[:, 1], path[:, 0], marker=".", markersize=3, **style)

    for s in samples[1:]:
        draw(s, color="tab:blue", alpha=0.6, lw=1)
    draw(samples[0], color="gold", lw=2.5, label="chosen")
    if truth is not None:
        draw(truth, color="tab:green", lw=2, label="ground truth")
    ax.plot([0], [0], marker="^", color="black", markersize=8)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set(title=title, xlabel="-y (to the right)", ylabel="x (forward)")
    ax.grid(alpha=0.3)


def _image(ax, frame: Tensor, title: str) -> None:
    ax.imshow(frame.permute(1, 2, 0).cpu().numpy())  # (3, H, W) uint8 -> (H, W, 3)
    ax.set(title=title, xticks=[], yticks=[])


def sample_figure(example: Example, k: int, out_png: Path) -> None:
    """Observation, goal, and the samples of both modes at K = k, side by side."""
    from matplotlib.figure import Figure  # no pyplot: a notebook's own figures keep its backend

    fig = Figure(figsize=(14, 3.8))
    axes = fig.subplots(1, 4)
    _image(axes[0], example.current, "observation")
    _image(axes[1], example.goal, "goal")
    for ax, mode in zip(axes[2:], MODES):
        plot_trajectories(ax, example.samples[mode], example.truth, f"{mode}, K={k}")
    axes[2].legend(loc="lower right", fontsize=7)
    fig.tight_layout()
    fig.savefig(out_png, dpi=100)


def _as_model(model_or_path: FlowNav | str | Path, device: torch.device) -> FlowNav:
    model = model_or_path if isinstance(model_or_path, FlowNav) else load_flownav(
        resolve_checkpoint(model_or_path))
    return model.to(device).eval()


@torch.no_grad()
def compare_k_figure(cfm_ckpt: FlowNav | str | Path, ddpm_ckpt: FlowNav | str | Path, dataset, out_png: Path,
                     ks: tuple[int, ...] = (1, 2, 5, 10), index: int | None = None, num_samples: int = 8,
                     mode: str = "navigation", seed: int = 0) -> Path:
    """A grid like the paper's Fig. 5: one row per model (checkpoint path, run dir or FlowNav),
    one column per K, the same observation and the same noise A_0 everywhere. The first column
    shows the observation and the goal. index: the dataset sample (default: the first with
    action_mask = 1). The two models may be any pair; the titles say which objective each has."""
    from matplotlib.figure import Figure  # no pyplot: a notebook's own figures keep its backend

    device = torch.device("cpu")
    models = [_as_model(m, device) for m in (cfm_ckpt, ddpm_ckpt)]
    for model in models:
        c = model.config
        if (c.context_size, c.len_traj_pred, tuple(c.image_size)) != (
                dataset.context_size, dataset.len_traj_pred, dataset.image_size):
            raise ValueError(f"compare_k_figure: a {c.objective} model with context_size {c.context_size}, "
                             f"len_traj_pred {c.len_traj_pred}, image_size {c.image_size} does not fit "
                             f"the dataset's {dataset.context_size}, {dataset.len_traj_pred}, "
                             f"{dataset.image_size}")
    if index is None:
        index = next((i for i in range(len(dataset)) if dataset[i]["action_mask"] > 0.5), 0)
    item = dataset[index]
    obs, goal = normalize_images(item["obs"][None]), normalize_images(item["goal"][None])
    T_a = models[0].config.len_traj_pred
    noise = torch.randn((1, num_samples, T_a, 2), generator=torch.Generator().manual_seed(seed))
    fig = Figure(figsize=(3.2 * (1 + len(ks)), 6.6))
    axes = fig.subplots(2, 1 + len(ks), squeeze=False)
    _image(axes[0, 0], item["obs"][-3:], "observation")
    _image(axes[1, 0], item["goal"], "goal" if mode == "navigation" else "goal (masked)")
    for row, model in enumerate(models):
        cond = model.encode(obs, goal, torch.tensor([mode == "exploration"]))
        name = {"cfm": "CFM (FlowNav)", "ddpm": "DDPM (NoMaD)"}[model.config.objective]
        for col, k in enumerate(ks, start=1):
            gen = torch.Generator().manual_seed(seed + k)
            samples = model.sample(cond, num_samples, k, generator=gen, noise=noise)[0]  # (S, T_a, 2)
            plot_trajectories(axes[row, col], samples, item["actions"], f"{name}, K={k}")
    axes[0, 1].plot([], [], color="tab:blue", lw=1, label="the other samples")
    axes[0, 1].legend(fontsize=7, loc="best")
    fig.suptitle(f"{mode}: sample {index}, the same noise A_0 in every panel")
    fig.tight_layout()
    out_png = Path(out_png)
    fig.savefig(out_png, dpi=100)
    return out_png


# ---------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------


class EvaluateError(CommandError, RuntimeError):
    """The evaluation cannot start; the message names the file or value at fault."""


def parse_ks(text: str) -> list[int]:
    try:
        ks = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise EvaluateError(f"--K {text!r}: expected comma-separated integers such as 1,2,5,10") from None
    if not ks or min(ks) < 1:
        raise EvaluateError(f"--K {text!r}: every K must be >= 1")
    return sorted(set(ks))


def load_test_set(checkpoint: Path, model: FlowNav, data: str | None, seed: int, split: str = "test"):
    """The test split (or ``split``) of --data (default: the data the checkpoint was trained
    on), made for the model's context, horizon and image size, with the sample settings (goal
    and action distance ranges) the checkpoint was trained with."""
    meta = load_checkpoint(checkpoint).meta
    data = data or meta.get("data")
    if data is None:
        raise EvaluateError(f"{checkpoint}: records no training data; pass --data")
    try:
        specs = load_data_config(data)[split]
    except (ValueError, OSError) as e:
        raise EvaluateError(str(e) if str(data) in str(e) else f"--data {data}: {e}") from None
    if not specs:
        raise EvaluateError(f"--data {data}: no {split} split")
    c = model.config
    sample_keys = ("min_dist_cat", "max_dist_cat", "min_action_distance", "max_action_distance",
                   "supervise_perturbations")
    training = meta.get("train_config", {})
    return GNMDataset(specs, context_size=c.context_size, len_traj_pred=c.len_traj_pred,
                      image_size=c.image_size, seed=seed,
                      **{k: training[k] for k in sample_keys if k in training})


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True,
                        help="a run directory, its checkpoints/latest or a checkpoint file")
    parser.add_argument("--data", help="data YAML or dataset folder (default: the checkpoint's training data)")
    parser.add_argument("--K", default="1,2,5,10", help="comma-separated step counts (default 1,2,5,10)")
    parser.add_argument("--json", type=Path, help="write the records here")
    parser.add_argument("--num-samples", type=cli.positive_int, default=8, help="samples per observation")
    parser.add_argument("--batch-size", type=cli.positive_int, default=16)
    parser.add_argument("--max-batches", type=cli.positive_int, help="evaluate only this many batches")
    parser.add_argument("--figures", type=Path, help="folder for sample_*.png (and compare_k.png)")
    parser.add_argument("--num-figures", type=cli.nonnegative_int, default=4,
                        help="observations drawn with --figures")
    parser.add_argument("--compare", help="a second checkpoint: --figures DIR/compare_k.png, this "
                        "checkpoint in the first row and that one in the second")
    parser.add_argument("--diagnostics", action="store_true",
                        help="also the distance R^2, goal gain and localisation accuracy on the "
                        "train and test splits, against GATES")
    parser.add_argument("--weights", choices=("ema", "raw"), default="ema")
    parser.add_argument("--ddpm-spacing", choices=DDPM_SPACINGS,
                        help="DDPM checkpoints: which trained steps K denoising steps run (default: the "
                             "checkpoint's, upstream's \"leading\"; \"trailing\" starts from pure noise at "
                             "every K, the fair few-step baseline)")
    parser.add_argument("--seed", type=cli.nonnegative_int, default=0)
    parser.add_argument("--device", default="auto", help="auto (cuda if available), cpu, cuda, cuda:N")


def main(args: argparse.Namespace) -> int:
    """Evaluate; raises EvaluateError (one line, exit code 2) when it cannot start. The
    arguments, checkpoints, data and output paths are all checked before the evaluation."""
    try:
        ks = parse_ks(args.K)
        check_device(args.device)
        cli.check_output_file(args.json, "--json")
        cli.check_output_folder(args.figures, "--figures")
        checkpoint = resolve_checkpoint(args.checkpoint)
        device = torch.device("cuda" if args.device == "auto" and torch.cuda.is_available()
                              else "cpu" if args.device == "auto" else args.device)
        model = load_model(checkpoint, args.weights).to(device)
        if args.ddpm_spacing:
            if model.config.objective != "ddpm":
                raise EvaluateError(f"--ddpm-spacing: {checkpoint} is a {model.config.objective} "
                                    "checkpoint, not DDPM")
            model = with_ddpm_spacing(model, args.ddpm_spacing)
        check_steps(model, ks, checkpoint)
        compare = None
        if args.compare:
            if args.figures is None:
                raise EvaluateError("--compare draws DIR/compare_k.png: pass --figures DIR")
            compare_path = resolve_checkpoint(args.compare)
            compare = load_model(compare_path, args.weights)
            check_steps(compare, ks, compare_path)
        dataset = load_test_set(checkpoint, model, args.data, args.seed)
    except (ValueError, OSError, CommandError) as e:
        raise EvaluateError(f"cannot start: {cli.one_line(e)}") from None
    num_examples = args.num_figures if args.figures else 0
    run = _run(model, dataset, ks, args.num_samples, args.batch_size, args.max_batches, args.seed, num_examples)
    records, examples = run.records, run.examples
    spacing = f", {model.config.ddpm_timestep_spacing} spacing" if model.config.objective == "ddpm" else ""
    print(f"evaluate: {checkpoint} ({model.config.objective}{spacing}, {args.weights} weights) on "
          f"{records[0]['n']} observations with action_mask of the test split")
    print(format_table(records))
    not_finite = sorted({f"{r['mode']} K={r['K']}" for r in records
                         if any(isinstance(r[m], float) and not math.isfinite(r[m]) for m in METRICS)})
    if not_finite:
        print(f"evaluate: warning: metrics are nan or inf for {', '.join(not_finite)} (the samples "
              "are not finite numbers)", file=sys.stderr)
    diagnostics = []
    if args.diagnostics:
        k = 2 if 2 in ks else max(ks)
        diagnostics = diagnose_splits(
            model, lambda split: dataset if split == "test" else load_test_set(checkpoint, model, args.data,
                                                                               args.seed, split),
            k, args.batch_size, args.max_batches, seed=args.seed,
            test_run=run if args.num_samples == DIAGNOSTIC_SAMPLES else None)
        print(format_diagnostics(diagnostics))
        failed = diagnostics[-1].failed_gates()
        print("evaluate: the test split " + (f"fails the gates: {'; '.join(failed)}" if failed
                                             else "passes every gate"))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        payload = records if not diagnostics else {"records": records,
                                                   "diagnostics": [asdict(d) for d in diagnostics]}
        args.json.write_text(json.dumps(payload, indent=1))
    if args.figures:
        args.figures.mkdir(parents=True, exist_ok=True)
        for i, example in enumerate(examples):
            sample_figure(example, max(ks), args.figures / f"sample_{i}.png")
        if compare is not None:
            compare_k_figure(model.cpu(), compare, dataset, args.figures / "compare_k.png", tuple(ks),
                             num_samples=args.num_samples, seed=args.seed)
    return 0


if __name__ == "__main__":
    _parser = cli.ArgumentParser(prog="python -m flownav_minimal.evaluate", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(_parser)
    _args = _parser.parse_args()
    sys.exit(cli.run("evaluate", lambda: main(_args)))
