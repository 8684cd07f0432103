"""Tests of flownav_minimal.evaluate: the metrics on hand-computed answers, masking, and an
end-to-end run on tiny (untrained) CFM and DDPM checkpoints that writes JSON and figures."""

from __future__ import annotations

import argparse
import json
import math
import pickle
import shutil
import warnings
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch

from flownav_minimal import evaluate
from flownav_minimal.__main__ import main as cli_main
from flownav_minimal.data import TrajectoryData
from flownav_minimal.model import FlowNav, FlowNavConfig
from flownav_minimal.runs import resolve_checkpoint
from flownav_minimal.weights import load_flownav, save_checkpoint

from .conftest import write_tiny_dataset

# ---------------------------------------------------------------------------------------------
# Metrics with known answers
# ---------------------------------------------------------------------------------------------


def line(T: int = 4) -> torch.Tensor:
    """(1, T, 2) ground truth: straight ahead, one spacing per waypoint."""
    return torch.stack([torch.arange(1.0, T + 1), torch.zeros(T)], dim=-1)[None]


def test_samples_equal_to_the_truth_score_perfectly():
    truth = line() + torch.tensor([0.0, 0.5])  # not through the origin's axis, cos still 1
    m = evaluate.trajectory_metrics(truth[:, None].repeat(1, 8, 1, 1), truth)
    for name in ("min_ade", "min_fde", "mean_ade", "diversity"):
        assert m[name].item() == pytest.approx(0.0, abs=1e-6), name
    assert m["cos_waypoints"].item() == pytest.approx(1.0) and m["cos_sequence"].item() == pytest.approx(1.0)


def test_constant_offsets_give_known_ade_fde_and_diversity():
    """Sample s is the truth shifted sideways by s + 1: ADE_s = FDE_s = s + 1, and samples s, s'
    are |s - s'| apart at every waypoint."""
    truth = line()
    offsets = torch.tensor([1.0, 2.0, 3.0])
    samples = truth[:, None] + torch.stack([torch.zeros(3), offsets], -1)[None, :, None]  # (1, 3, 4, 2)
    m = evaluate.trajectory_metrics(samples, truth)
    assert m["min_ade"].item() == pytest.approx(1.0) and m["min_fde"].item() == pytest.approx(1.0)
    assert m["mean_ade"].item() == pytest.approx(2.0)
    assert m["diversity"].item() == pytest.approx((1 + 2 + 1) / 3)  # pairs (1,2), (1,3), (2,3)


def test_growing_offset_separates_ade_from_fde():
    """An error of t spacings at waypoint t: ADE = mean(1..T) = (T + 1) / 2, FDE = T."""
    T = 4
    truth = line(T)
    samples = (truth + torch.stack([torch.zeros(T), torch.arange(1.0, T + 1)], -1))[:, None]
    m = evaluate.trajectory_metrics(samples, truth)
    assert m["min_ade"].item() == pytest.approx((T + 1) / 2) and m["min_fde"].item() == pytest.approx(T)
    assert m["diversity"].item() == 0.0  # one sample


def test_cosine_metrics_of_perpendicular_and_opposite_paths():
    truth = line()
    left = truth.flip(-1)  # (0, t): straight to the left
    back = -truth
    m = evaluate.trajectory_metrics(torch.stack([left, back], dim=1), truth)
    # sample 0: cos 0 everywhere; sample 1: cos -1; the metrics average over samples
    assert m["cos_waypoints"].item() == pytest.approx(-0.5) and m["cos_sequence"].item() == pytest.approx(-0.5)


def test_only_observations_with_action_mask_count():
    totals = evaluate.Totals()
    metrics = {name: torch.tensor([1.0, 100.0]) for name in evaluate.METRICS}
    totals.add(metrics, torch.tensor([True, False]), seconds=0.5)
    totals.dist_sq = 8.0
    record = totals.record("navigation", 5)
    assert record["n"] == 1 and all(record[name] == 1.0 for name in evaluate.METRICS)
    assert record["dist_mse"] == 4.0 and record["time_ms"] == 250.0  # over both observations
    assert totals.record("exploration", 5)["dist_mse"] is None


# ---------------------------------------------------------------------------------------------
# End to end
# ---------------------------------------------------------------------------------------------


def tiny_checkpoint(path: Path, objective: str, data: Path) -> Path:
    """An untrained tiny model saved as train.py does (EMA weights included), naming its data."""
    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = FlowNav(FlowNavConfig.preset("tiny", objective=objective, use_depth=False))
    ema = {n: p.detach() for n, p in model.named_parameters()}
    return save_checkpoint(path, model, ema=ema, meta={"data": str(data)})


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("evaluate")
    data = write_tiny_dataset(root / "data")
    run = root / "run"
    ckpt = tiny_checkpoint(run / "checkpoints" / "step_0000001.safetensors", "cfm", data)
    (run / "checkpoints" / "latest").write_text(ckpt.name + "\n")
    ddpm = tiny_checkpoint(root / "ddpm.safetensors", "ddpm", data)
    return data, run, ddpm


def parse(*argv) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    evaluate.add_arguments(parser)
    return parser.parse_args([str(a) for a in argv])


def test_end_to_end_writes_json_table_and_figures(setup, tmp_path, capsys):
    data, run, ddpm = setup
    out, figures = tmp_path / "eval.json", tmp_path / "figures"
    argv = ["--checkpoint", run, "--K", "1,2", "--num-samples", 4, "--batch-size", 4, "--max-batches", 2,
            "--json", out, "--figures", figures, "--num-figures", 2, "--compare", ddpm]
    assert evaluate.main(parse(*argv)) == 0  # --data comes from the checkpoint
    records = json.loads(out.read_text())
    assert [(r["mode"], r["K"]) for r in records] == [(m, k) for m in evaluate.MODES for k in (1, 2)]
    for r in records:
        assert r["min_ade"] <= r["mean_ade"] and r["min_fde"] >= 0 and r["diversity"] > 0
        assert -1 <= r["cos_waypoints"] <= 1 and -1 <= r["cos_sequence"] <= 1 and r["time_ms"] > 0
        assert (r["dist_mse"] is None) == (r["mode"] == "exploration")
    assert len({r["const_ade"] for r in records}) == 1 and records[0]["const_ade"] > 0  # one fixed guess
    # n = the observations with action_mask among the 8 evaluated (the seeded order's first two batches)
    dataset = evaluate.load_test_set(resolve_checkpoint(run), load_flownav(
        resolve_checkpoint(run)), str(data), seed=0)
    order = torch.randperm(len(dataset), generator=torch.Generator().manual_seed(0))[:8].tolist()
    assert records[0]["n"] == sum(int(dataset[i]["action_mask"]) for i in order) > 0
    labels = torch.tensor([float(dataset[i]["distance"]) for i in order])
    assert records[0]["dist_var"] == pytest.approx(labels.var(unbiased=False).item(), rel=1e-5, abs=1e-6)
    table = capsys.readouterr().out
    assert "min_ade" in table and "exploration" in table
    for name in ("sample_0.png", "sample_1.png", "compare_k.png"):
        assert (figures / name).stat().st_size > 10_000, name


def test_evaluation_is_reproducible(setup):
    """Order, noise A_0 and DDPM draws are all seeded: two evaluations give the same records,
    timings apart."""
    data, run, _ = setup
    model = load_flownav(resolve_checkpoint(run))
    dataset = evaluate.load_test_set(resolve_checkpoint(run), model, str(data), seed=0)
    first, _ = evaluate.evaluate_model(model, dataset, [2], num_samples=3, batch_size=5, max_batches=1)
    second, _ = evaluate.evaluate_model(model, dataset, [2], num_samples=3, batch_size=5, max_batches=1)
    for a, b in zip(first, second):
        assert {k: v for k, v in a.items() if k != "time_ms"} == {k: v for k, v in b.items() if k != "time_ms"}


def test_diagnostics_from_the_offline_run_equal_their_own(setup):
    """evaluate --diagnostics reuses the offline table's evaluation of the test split: the
    diagnostics from a run over K = 1, 2 equal those of diagnose's own run at K = 2, for CFM
    (shared noise) and DDPM (its draws seeded per batch and K)."""
    data, run, ddpm = setup
    for path in (resolve_checkpoint(run), ddpm):
        model = load_flownav(path)
        dataset = evaluate.load_test_set(path, model, str(data), seed=0)
        offline = evaluate._run(model, dataset, [1, 2], evaluate.DIAGNOSTIC_SAMPLES, 5, 2, 0, 1)
        reused = evaluate.diagnose(model, dataset, "test", 2, 5, 2, run=offline)
        own = evaluate.diagnose(model, dataset, "test", 2, 5, 2)
        assert json.dumps(asdict(reused)) == json.dumps(asdict(own))  # NaN (no goal in view) reads alike
        assert reused.goal_observations > 0 and reused.goal_gain_interval is not None


def test_near_miss_advance_reads_the_tracked_waypoint_at_the_stops(setup, tmp_path):
    """Each drive of a copy of the tiny data gets a close call stopping 0.1 m short at frame 6:
    the expert's advance is the mean forward coordinate of waypoint TRACKED_WAYPOINT of the
    recorded drives there, the model's that of its 8 goal-masked samples (seeded noise, so
    the same twice); diagnose reports both; data without close calls gives (None, None, 0)."""
    data, run, _ = setup
    path = resolve_checkpoint(run)
    model = load_flownav(path).eval()
    assert evaluate.near_miss_advance(model, evaluate.load_test_set(path, model, str(data), seed=0), 2) \
        == (None, None, 0)
    copy = tmp_path / "data"
    shutil.copytree(data, copy, ignore=shutil.ignore_patterns(".flownav_cache"))
    for folder in sorted(copy.glob("traj_*")):
        traj = TrajectoryData.load(folder)
        flags, ahead = np.zeros(len(traj), bool), np.ones(len(traj))
        flags[4:7], ahead[6] = True, 0.1
        with (folder / "traj_data.pkl").open("wb") as f:
            pickle.dump({"position": traj.position, "yaw": traj.yaw, "perturbed": flags, "free_ahead": ahead}, f)
    dataset = evaluate.load_test_set(path, model, str(copy), seed=0)
    stops = dataset.near_miss_stops()
    assert stops and {dataset.locate(i).curr for i in stops} == {6}
    advance, expert, n = evaluate.near_miss_advance(model, dataset, 2)
    assert n == len(stops)
    truth = torch.stack([dataset[i]["actions"][evaluate.TRACKED_WAYPOINT, 0] for i in stops])
    assert expert == pytest.approx(float(truth.mean())) and expert > 2.0  # about 3 steps of a straight drive
    assert advance == evaluate.near_miss_advance(model, dataset, 2)[0] and math.isfinite(advance)
    diag = evaluate.diagnose(model, dataset, "test", 2, 5, 2, localise=False)
    assert (diag.near_miss_advance, diag.expert_near_miss_advance, diag.near_misses) == (advance, expert, n)
    assert diag.near_miss_cell() == f"{advance:.2f} / {expert:.2f} ({n})"


def test_the_warmup_check_measures_what_the_warmup_minimises(setup):
    """goal_token_distance_r2 is 1 - L_dist / Var(labels) of `goal_distance_loss` (f_d on g's
    token, in the head's units, where R^2 is the same) over the same observations; max_samples
    takes the first of the seeded shuffle."""
    data, run, _ = setup
    path = resolve_checkpoint(run)
    model = load_flownav(path).eval()
    model.dist_head.offset, model.dist_head.scale = 3.0, 2.0  # R^2 does not depend on the units
    dataset = evaluate.load_test_set(path, model, str(data), seed=0)
    r2, n = evaluate.goal_token_distance_r2(model, dataset, batch_size=3)
    assert n == len(dataset)
    batch = torch.utils.data.default_collate([dataset[i] for i in range(len(dataset))])
    with torch.no_grad():
        loss = model.goal_distance_loss(batch).dist_loss.item()
    labels = (batch["distance"].double() - 3.0) / 2.0
    assert r2 == pytest.approx(1.0 - loss / labels.var(unbiased=False).item(), rel=1e-5)
    assert evaluate.goal_token_distance_r2(model, dataset, max_samples=4)[1] == 4


def test_the_checkpoint_may_be_the_runs_latest_pointer(setup, tmp_path):
    """--checkpoint RUN/checkpoints/latest evaluates the checkpoint the pointer names: the
    records of RUN's, timings apart."""
    data, run, _ = setup
    argv = ["--data", data, "--K", "2", "--num-samples", 3, "--batch-size", 5, "--max-batches", 1]
    records = []
    for checkpoint, out in ((run, tmp_path / "run.json"), (run / "checkpoints" / "latest", tmp_path / "latest.json")):
        assert evaluate.main(parse("--checkpoint", checkpoint, "--json", out, *argv)) == 0
        records.append([{k: v for k, v in r.items() if k != "time_ms"} for r in json.loads(out.read_text())])
    assert records[0] == records[1] and len(records[0]) == 2

def test_compare_k_figure_accepts_models_and_paths(setup, tmp_path):
    data, run, ddpm = setup
    model = load_flownav(resolve_checkpoint(run))
    dataset = evaluate.load_test_set(resolve_checkpoint(run), model, str(data), seed=0)
    out = evaluate.compare_k_figure(model, ddpm, dataset, tmp_path / "k.png", ks=(1, 10), num_samples=3,
                                    mode="exploration")
    assert out.stat().st_size > 10_000


@pytest.mark.parametrize("case", ["no run dir", "bad K", "K above the DDPM steps"])
def test_refuses_to_start_naming_the_problem(case, setup, tmp_path, capsys):
    data, run, ddpm = setup
    checkpoint, ks = {"no run dir": (tmp_path, "1"), "bad K": (run, "1,two"),
                      "K above the DDPM steps": (ddpm, "2,20")}[case]
    with pytest.raises(evaluate.EvaluateError):
        evaluate.main(parse("--checkpoint", checkpoint, "--data", data, "--K", ks))
    capsys.readouterr()
    assert cli_main(["evaluate", "--checkpoint", str(checkpoint), "--data", str(data), "--K", ks]) == 2
    err = capsys.readouterr().err
    assert "cannot start" in err
    assert {"no run dir": str(tmp_path), "bad K": "1,two", "K above the DDPM steps": "--K 20"}[case] in err
    if case == "K above the DDPM steps":
        assert str(ddpm) in err and "num_diffusion_iters" in err


# ---------------------------------------------------------------------------------------------
# Diagnostics
# ---------------------------------------------------------------------------------------------


def test_distance_r2_and_goal_gain_known_values():
    nav = {"mode": "navigation", "K": 2, "min_ade": 0.8, "mean_ade": 1.0, "dist_mse": 9.0, "dist_var": 36.0}
    explore = {"mode": "exploration", "K": 2, "min_ade": 1.0, "mean_ade": 2.0, "dist_mse": None, "dist_var": None}
    assert evaluate.distance_r2(nav) == pytest.approx(0.75)
    assert evaluate.goal_gain([nav, explore], 2) == pytest.approx(0.2)
    assert evaluate.goal_gain([nav, explore], 2, "mean_ade") == pytest.approx(0.5)
    d = evaluate.Diagnostics("test", 0.75, 0.05, 0.5, 2, 10, 10, 0.5, 0.9, 0.4)
    assert d.failed_gates() == ["localisation 0.50 < 0.8", "goal_gain 0.05 < 0.1"]
    assert "| test | 0.75 | 5.0% | 0.50 (10 queries) | 50.0% | 0.90 (40%) |" in evaluate.format_diagnostics([d])
    view = dict(nav, dist_mse_in_view=1.0, dist_var_in_view=4.0)
    assert evaluate.distance_r2(view, "_in_view") == pytest.approx(0.75)
    turning = [dict(nav, min_ade_turning=0.9), dict(explore, min_ade_turning=1.0)]
    assert evaluate.goal_gain(turning, 2, "min_ade_turning") == pytest.approx(0.1)
    d = evaluate.Diagnostics("test", 0.75, 0.05, 0.5, 2, 10, 10, 0.5, 0.9, 0.4, None, 0.1, 0.25)
    assert "| - | 10.0% (25%) |" in evaluate.format_diagnostics([d])
    assert d.failed_gates() == ["localisation 0.50 < 0.8", "goal_gain 0.05 < 0.1"]  # not a gate


def test_cluster_interval_resamples_whole_trajectories():
    """The interval of a mean over 40 observations: observations of one trajectory that share
    their value make the interval as wide as 4 independent ones would (trajectories are the
    unit resampled), not as narrow as 40; with one trajectory it has no width at all; a
    statistic's interval holds its point value."""
    import numpy as np

    values = np.repeat([0.0, 1.0, 2.0, 3.0], 10)  # 4 trajectories of 10 identical observations
    mean = lambda w: w @ values / w.sum(1)  # noqa: E731
    by_trajectory = evaluate.cluster_interval(np.repeat(np.arange(4), 10), mean)
    by_observation = evaluate.cluster_interval(np.arange(40), mean)
    assert by_trajectory[0] < 1.5 < by_trajectory[1]
    assert by_trajectory[1] - by_trajectory[0] > 2 * (by_observation[1] - by_observation[0])
    assert evaluate.cluster_interval(np.zeros(40, int), mean) == pytest.approx((1.5, 1.5))
    masked, given = np.full(40, 2.0), values / 3  # gain 1 - mean(given) / 2 = 0.75
    lo, hi = evaluate.cluster_interval(np.repeat(np.arange(4), 10),
                                       lambda w: evaluate._weighted_gain(w, masked, given))
    assert lo < 0.75 < hi
    label = np.tile([0.0, 2.0], 20)  # a perfect head: R^2 1 in every draw; predicting the mean: 0 in the point
    r2 = lambda err: evaluate.cluster_interval(np.arange(40), lambda w: evaluate._weighted_r2(w, err, label))  # noqa: E731
    assert r2(np.zeros(40)) == pytest.approx((1.0, 1.0))
    lo, hi = r2(np.ones(40))
    assert lo < 0.0 <= hi


def test_diagnostics_cells_show_intervals_and_their_sample():
    d = evaluate.Diagnostics("test", 0.45, 0.03, 0.9, 2, 100, 10, distance_r2_interval=(0.38, 0.51),
                             goal_gain_interval=(-0.01, 0.06), goal_observations=666)
    assert "| test | 0.45 [0.38, 0.51] | 3.0% [-1.0, 6.0] of 666 | 0.90 (10 queries) |" in \
        evaluate.format_diagnostics([d])
    assert d.failed_gates() == ["distance_r2 0.45 < 0.5 (95% interval 0.38 to 0.51)",
                                "goal_gain 0.03 < 0.1 (95% interval -0.01 to 0.06)"]


def test_turning_goals_are_counted_apart():
    """Totals sums min_ade over the supervised observations whose goal is round a turn, and
    only those: an unsupervised turning observation does not count."""
    t = evaluate.Totals()
    metrics = {name: torch.tensor([1.0, 2.0, 4.0]) for name in evaluate.METRICS}
    mask, turning = torch.tensor([True, True, False]), torch.tensor([False, True, True])
    t.add(metrics, mask, 0.0, turning)
    record = t.record("navigation", 2)
    assert record["n_turning"] == 1 and record["min_ade_turning"] == pytest.approx(2.0)
    assert record["min_ade"] == pytest.approx(1.5)
    assert evaluate.Totals().record("exploration", 2)["min_ade_turning"] is None


def test_action_skill_compares_the_mean_path_with_one_fixed_guess():
    """Two samples 1 unit either side of the truth: their mean path is the truth (path_ade 0)
    while each is 1 off (mean_ade 1). Two observations whose truths are 2 units apart: always
    guessing their mean path is 1 off (const_ade 1). A policy at path_ade 0.5 has skill 50%."""
    truth = torch.zeros(1, 8, 2)
    samples = torch.stack([truth[0] + torch.tensor([0.0, 1.0]), truth[0] - torch.tensor([0.0, 1.0])])[None]
    m = evaluate.trajectory_metrics(samples, truth)
    assert m["path_ade"].item() == pytest.approx(0.0) and m["mean_ade"].item() == pytest.approx(1.0)
    truths = torch.stack([torch.zeros(8, 2), torch.full((8, 2), 2.0 / 2 ** 0.5)])  # 2 units apart
    record = {"path_ade": 0.5, "const_ade": evaluate.const_ade(truths)}
    assert record["const_ade"] == pytest.approx(1.0) and evaluate.const_ade(truths[:0]) is None
    assert evaluate.action_skill(record) == pytest.approx(0.5)
    d = evaluate.Diagnostics("test", 0.75, 0.05, 0.5, 2, 10, 10, 0.5, 0.9, 0.4, evaluate.action_skill(record))
    assert "| 0.90 (40%) | 50.0% |" in evaluate.format_diagnostics([d])
    assert evaluate.action_skill({"path_ade": 1.0}) is None


def test_goal_turn_is_the_heading_change_to_the_goal(tmp_path):
    """A trajectory that turns 90 degrees left over its frames: the goal_turn of every sample is
    |yaw[goal] - yaw[curr]|, what evaluate's in-view R^2 selects on."""
    import numpy as np

    from flownav_minimal.data import DatasetSpec, GNMDataset, write_trajectory

    T = 60
    yaw = np.linspace(0.0, np.pi / 2, T)
    position = np.cumsum(0.25 * np.stack([np.cos(yaw), np.sin(yaw)], 1), 0)
    frames = np.zeros((T, 24, 24, 3), np.uint8)
    write_trajectory(tmp_path / "d" / "t0", frames, position, yaw)
    (tmp_path / "split").mkdir()
    (tmp_path / "split" / "traj_names.txt").write_text("t0\n")
    spec = DatasetSpec(name="d", data_folder=tmp_path / "d", split_folder=tmp_path / "split",
                       metric_waypoint_spacing=0.25, waypoint_spacing=1, negative_mining=False)
    ds = GNMDataset(spec, context_size=1, len_traj_pred=2, image_size=(24, 24), max_dist_cat=10)
    for i in range(len(ds)):
        item, ref = ds[i], ds.locate(i)
        offset = int(item["distance"])  # ws = 1: the label is the offset in frames
        assert float(item["goal_turn"]) == pytest.approx(abs(yaw[ref.curr + offset] - yaw[ref.curr]), abs=1e-6)


class _BrightnessModel(torch.nn.Module):
    """A stand-in with a known distance head: f_d = |mean(goal) - mean(current)|, so on frames
    that brighten along the trajectory the nearest node in time has the smallest distance."""

    def __init__(self, flat: bool = False):
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(1))
        self.config = FlowNavConfig.preset("tiny")
        self.flat = flat

    def encode(self, obs, goal, goal_mask):
        current = obs[:, -3:].mean(dim=(1, 2, 3))
        return (goal.mean(dim=(1, 2, 3)) - current).abs()[:, None]

    def distance(self, cond):
        return torch.zeros(len(cond)) if self.flat else cond[:, 0]


def test_localisation_accuracy_known_answers(tmp_path):
    import numpy as np
    import yaml

    from flownav_minimal.data import GNMDataset, load_data_config, write_trajectory

    T = 40
    for i in range(2):
        frames = [np.full((32, 32, 3), 5 * t + i, dtype=np.uint8) for t in range(T)]
        write_trajectory(tmp_path / f"traj_{i}", frames, np.c_[np.arange(T) * 0.25, np.zeros(T)], np.zeros(T))
    (tmp_path / "data_config.yaml").write_text(yaml.safe_dump(
        {"name": "bright", "metric_waypoint_spacing": 0.25, "waypoint_spacing": 1}))
    specs = load_data_config(tmp_path)
    dataset = GNMDataset(specs["train"] + specs["test"], image_size=(32, 32))
    acc, queries = evaluate.localisation_accuracy(_BrightnessModel(), dataset)
    assert queries == 2 * (T - 3) and acc == 1.0
    acc, queries = evaluate.localisation_accuracy(_BrightnessModel(), dataset, max_queries=10)
    assert queries == 10 and acc == 1.0  # 5 per trajectory, spread along it
    acc, queries = evaluate.localisation_accuracy(_BrightnessModel(), dataset, max_queries=1)
    assert queries == 1 and acc == 1.0  # fewer queries than trajectories: one trajectory asked once
    # A head that learned nothing always says node 0: right only within one node of the start.
    acc, _ = evaluate.localisation_accuracy(_BrightnessModel(flat=True), dataset)
    truth = [min(range(11), key=lambda j: abs(min(4 * j, T - 1) - t)) for t in range(3, T)]
    assert acc == pytest.approx(sum(n <= 1 for n in truth) / len(truth))
