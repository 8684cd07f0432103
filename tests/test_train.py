"""Tests of flownav_minimal.train: config loading, schedules, EMA, state packing, exact resume,
a SIGKILL inside a checkpoint save, torchrun with gloo, and the errors of a run that cannot start.

Runs use the tiny preset without depth on a synthetic GNM dataset of 32 x 32 frames: 4 train
(and 2 test) trajectories of 16 frames give 20 samples, 5 steps per epoch at batch 4, 10 steps in
all. Runs whose weights are compared bit for bit each have their own process (`run_cli`), as a
user's would; runs that must fail before training are called in-process (`train.main`).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from flownav_minimal import runs, train
from flownav_minimal.__main__ import main as cli_main
from flownav_minimal.model import FlowNavConfig
from flownav_minimal.weights import load_checkpoint, state_hash

from .conftest import write_tiny_dataset, write_tiny_depth_anything

REPO = Path(__file__).resolve().parents[1]
VENV_BIN = Path(sys.executable).parent


def train_main(*argv) -> int:
    """`python -m flownav_minimal train ARGV` in this process: the exit code, the errors on
    stderr (one line each, as a user sees them)."""
    return cli_main(["train", *map(str, argv)])


# The run every exact-resume check compares against: onecycle (whose state includes AdamW's
# cycled beta1), an evaluation every 3 steps.
RUN_ARGS = ("--config", "tiny", "--no-depth", "--scheduler", "onecycle", "--eval-every", "3")


def env_for_subprocess(**extra: str) -> dict[str, str]:
    """The package importable, one thread per process (bit-exact comparisons between processes
    need the same thread count; train.main sets MKL's reproducible mode, MKL_CBWR)."""
    return {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", **extra}


def run_cli(*argv, **env: str) -> subprocess.CompletedProcess:
    """`python -m flownav_minimal.train ARGV` in a fresh process; fails the test if it fails."""
    result = subprocess.run([sys.executable, "-m", "flownav_minimal.train", *map(str, argv)],
                            env=env_for_subprocess(**env), capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    return result


@pytest.fixture(autouse=True)
def restore_mkl_mode(monkeypatch):
    """train.main sets MKL_CBWR in os.environ; this puts it back after each test."""
    if "MKL_CBWR" in os.environ:
        monkeypatch.setenv("MKL_CBWR", os.environ["MKL_CBWR"])
    else:
        monkeypatch.delenv("MKL_CBWR", raising=False)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return write_tiny_dataset(tmp_path_factory.mktemp("data") / "synthetic")


@pytest.fixture(scope="module")
def reference_run(dataset, tmp_path_factory) -> Path:
    """The uninterrupted run, in its own process (exactness across runs in one process would
    depend on where its tensors happen to be allocated: see train.main on MKL_CBWR)."""
    out = tmp_path_factory.mktemp("reference") / "run"
    run_cli(*RUN_ARGS, "--data", dataset, "--out", out)
    return out


def records(run: Path, kind: str) -> list[dict]:
    lines = (run / "metrics.jsonl").read_text().splitlines()
    return [r for r in map(json.loads, lines) if r["kind"] == kind]


def assert_same_checkpoint(a: Path, b: Path) -> None:
    """Every tensor of the two checkpoints (weights, EMA, optimizer, RNG) is bit-identical."""
    ca, cb = load_checkpoint(a), load_checkpoint(b)
    for part in ("model", "ema", "extra"):
        ta, tb = getattr(ca, part), getattr(cb, part)
        assert ta.keys() == tb.keys(), part
        different = [k for k in ta if not torch.equal(ta[k], tb[k])]
        assert not different, f"{part}: {different[:5]}"
    for key in ("step", "ema_updates", "optimizer", "scheduler"):
        assert ca.meta[key] == cb.meta[key], key


# ---------------------------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------------------------


def test_presets_validate_and_tiny_is_small():
    for name in train.PRESETS:
        train.TrainConfig.preset(name)
    tiny = train.TrainConfig.preset("tiny")
    assert (tiny.batch_size, tiny.num_workers, tiny.lr, tiny.ema_power) == (4, 0, 1e-4, 0.75)


@pytest.mark.parametrize("field, value, message", [
    ("batch_size", 0, "positive integer"),
    ("scheduler", "cyclic", "must be one of"),
    ("grad_clip", -1.0, "> 0"),
    ("ema_max_decay", 1.0, "[0, 1)"),
    ("warmup_steps", 5, "both set"),
])
def test_train_config_names_the_bad_field(field, value, message):
    kw = {field: value, **({"warmup_epochs": 1.0} if field == "warmup_steps" else {})}
    with pytest.raises(ValueError, match=f"TrainConfig.{field}=.*{re.escape(message)}"):
        train.TrainConfig(**kw)


def test_upstream_nomad_yaml_maps_training_keys(tmp_path):
    """An upstream nomad.yaml (abridged; its lr: 1e-4 is a string to plain YAML) loads into both
    configs; keys for upstream logging and paths are ignored, not errors."""
    path = tmp_path / "nomad.yaml"
    path.write_text(
        "project_name: nomad\nrun_name: nomad\nuse_wandb: True\ntrain: True\nbatch_size: 256\n"
        "epochs: 100\ngpu_ids: [0]\nnum_workers: 12\nlr: 1e-4\noptimizer: adamw\nclipping: True\n"
        "max_norm: 1.\nscheduler: cosine\nwarmup: True\nwarmup_epochs: 4\ncyclic_period: 10\n"
        "plateau_patience: 3\nplateau_factor: 0.5\nseed: 0\nmodel_type: nomad\nvision_encoder: nomad_vint\n"
        "encoding_size: 256\nobs_encoder: efficientnet-b0\nattn_unet: False\ncond_predict_scale: False\n"
        "mha_num_attention_heads: 4\nmha_num_attention_layers: 4\nmha_ff_dim_factor: 4\n"
        "down_dims: [64, 128, 256]\nnum_diffusion_iters: 10\ngoal_mask_prob: 0.5\nnormalize: True\n"
        "context_type: temporal\ncontext_size: 3\nalpha: 1e-4\n"
        "distance: {min_dist_cat: 0, max_dist_cat: 20}\naction: {min_dist_cat: 3, max_dist_cat: 20}\n"
        "len_traj_pred: 8\nlearn_angle: False\nimage_size: [96, 96]\n"
        "datasets: {recon: {data_folder: /home/x/recon}}\nprint_log_freq: 100\neval_freq: 1\n")
    model, training = train.load_run_config(path)
    assert (model.objective, model.use_depth, model.alpha) == ("ddpm", False, 1e-4)
    assert (training.batch_size, training.epochs, training.lr) == (256, 100, 1e-4)
    assert (training.scheduler, training.warmup_epochs, training.grad_clip) == ("cosine", 4.0, 1.0)
    assert (training.min_action_distance, training.max_dist_cat) == (3, 20)


def test_run_config_yaml_round_trips(tmp_path):
    path = tmp_path / "run.yaml"
    path.write_text("preset: tiny\nmodel: {objective: ddpm, use_depth: false}\ntraining: {lr: 3e-4}\n")
    model, training = train.load_run_config(path)
    assert (model.objective, model.image_size, training.lr, training.batch_size) == ("ddpm", (32, 32), 3e-4, 4)
    train.save_run_config(tmp_path / "config.yaml", model, training)
    assert train.load_run_config(tmp_path / "config.yaml") == (model, training)


# ---------------------------------------------------------------------------------------------
# Learning-rate schedules
# ---------------------------------------------------------------------------------------------

N, W, LR = 20, 4, 1e-3  # steps, warmup steps, peak rate


def expected_lr(scheduler: str, s: int) -> float:
    """The documented curves, written out independently of train.lr_factor."""
    if scheduler == "onecycle":  # OneCycleLR, pct_start = W / N: peak at step W - 1
        start, peak, end = LR / 25, LR, LR / 25 / 1e4
        if s <= W - 1:
            return peak + (start - peak) / 2 * (1 + math.cos(math.pi * s / (W - 1)))
        return end + (peak - end) / 2 * (1 + math.cos(math.pi * (s - (W - 1)) / (N - 1 - (W - 1))))
    if s < W:
        return LR * (s + 1) / W
    p = (s - W) / (N - W)
    return LR * {"cosine": 0.5 * (1 + math.cos(math.pi * p)),
                 "half_cosine": 0.75 + 0.25 * math.cos(math.pi * p), "constant": 1.0}[scheduler]


def lr_curve(scheduler: str, **config) -> list[float]:
    p = torch.nn.Parameter(torch.zeros(2))
    optimizer = torch.optim.AdamW([p], lr=LR)
    sched = train.make_scheduler(optimizer, train.TrainConfig(scheduler=scheduler, lr=LR, **config), N, W)
    curve = []
    for _ in range(N):
        curve.append(optimizer.param_groups[0]["lr"])
        p.grad = torch.ones(2)
        optimizer.step()
        sched.step()
    return curve


def test_lr_schedules_follow_their_formulas(tmp_path):
    """Known answers at the landmarks, the whole curve against the formula, and a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = {s: lr_curve(s) for s in train.SCHEDULERS}
    for s, curve in curves.items():
        assert curve == pytest.approx([expected_lr(s, i) for i in range(N)], rel=1e-9, abs=1e-15), s
    assert curves["cosine"][0] == pytest.approx(LR / 4)  # warmup: (0 + 1) / 4
    assert curves["cosine"][W - 1] == curves["cosine"][W] == pytest.approx(LR)
    assert curves["cosine"][W + (N - W) // 2] == pytest.approx(LR / 2)  # half way down: p = 1/2
    assert curves["half_cosine"][W + (N - W) // 2] == pytest.approx(0.75 * LR)
    assert curves["half_cosine"][-1] > LR / 2 > curves["cosine"][-1]
    assert curves["onecycle"][0] == pytest.approx(LR / 25) and max(curves["onecycle"]) == pytest.approx(LR)
    assert curves["onecycle"][-1] == pytest.approx(LR / 25 / 1e4)
    fig, ax = plt.subplots()
    for s, curve in curves.items():
        ax.plot(curve, label=s)
    ax.legend()
    fig.savefig(tmp_path / "lr_curves.png")
    plt.close(fig)
    assert (tmp_path / "lr_curves.png").stat().st_size > 0


@pytest.mark.parametrize("scheduler", ["cosine", "half_cosine", "constant"])
def test_the_distance_warmup_has_its_own_peak_rate(scheduler):
    """distance_warmup_lr scales the schedule over the warm-up's steps only: 3 x lr before
    step D, the plain curve from D on; None leaves the curve as it was."""
    D = N // 3
    plain = lr_curve(scheduler, distance_warmup_steps=D)
    scaled = lr_curve(scheduler, distance_warmup_steps=D, distance_warmup_lr=3 * LR)
    assert scaled[:D] == pytest.approx([3 * v for v in plain[:D]]) and scaled[D:] == pytest.approx(plain[D:])
    assert plain == pytest.approx([expected_lr(scheduler, i) for i in range(N)])
    with pytest.raises(ValueError, match="distance_warmup_lr.*onecycle"):
        train.TrainConfig(scheduler="onecycle", distance_warmup_lr=1e-3)
    with pytest.raises(ValueError, match="distance_warmup_lr=0"):
        train.TrainConfig(distance_warmup_lr=0)


def test_training_loop_steps_the_schedule_once_per_step(reference_run):
    """The lr recorded for step k (1-based) of the real loop is the schedule's value at index
    k - 1; stepping it twice per step (as upstream did) would shift the curve."""
    steps, warmup = 10, 2  # the tiny preset on the test dataset: 5 steps/epoch x 2, warmup_steps 2
    logged = [r["lr"] for r in records(reference_run, "train")]
    assert len(logged) == steps
    peak, start, end = 1e-4, 1e-4 / 25, 1e-4 / 25 / 1e4
    want = [peak + (start - peak) / 2 * (1 + math.cos(math.pi * s / (warmup - 1))) if s < warmup
            else end + (peak - end) / 2 * (1 + math.cos(math.pi * (s - warmup + 1) / (steps - warmup)))
            for s in range(steps)]
    assert logged == pytest.approx(want, rel=1e-9)


def test_steps_sets_the_runs_length_and_the_schedule_spans_it(dataset, tmp_path):
    """--steps 7 on 5 steps per epoch: the run ends at step 7, in its second epoch, and the lr
    of every step is the schedule's over 7 steps (not over 2 epochs' 10)."""
    out = tmp_path / "run"
    assert train_main("--config", "tiny", "--no-depth", "--data", dataset, "--out", out, "--steps", "7",
                      "--lr", "1e-3", "--log-every", "1") == 0
    logged = [r["lr"] for r in records(out, "train")]
    assert [r["step"] for r in records(out, "train")] == list(range(1, 8))
    assert logged == pytest.approx([1e-3 * train.lr_factor("half_cosine", s, 7, 2) for s in range(7)], rel=1e-9)
    assert (out / "checkpoints" / "step_0000007.safetensors").is_file()


def test_distance_warmup_trains_g_and_f_d_alone_then_everything(dataset, tmp_path):
    """--distance-warmup-steps 2: steps 1-2 change only the goal encoder g and the distance
    head f_d (L_dist on g's token); step 3 is a joint step (resumed across the switch) that
    changes f and the U-Net too; metrics.jsonl names the stage of every step."""
    out = tmp_path / "run"
    args = ("--config", "tiny", "--no-depth", "--data", dataset, "--out", out, "--save-every", "1",
            "--distance-warmup-steps", "2", "--log-every", "1")
    assert train_main(*args, "--max-steps", "2") == 0
    assert train_main(*args, "--resume", "--max-steps", "3") == 0
    step = {s: load_checkpoint(out / "checkpoints" / f"step_{s:07d}.safetensors").model for s in (1, 2, 3)}

    def changed(a: int, b: int) -> set[str]:
        return {k.split(".")[0] for k in step[a] if not torch.equal(step[a][k], step[b][k])}

    assert changed(1, 2) == {"goal_encoder", "dist_head"}
    assert {"obs_encoder", "transformer", "unet"} <= changed(2, 3)
    assert [r["stage"] for r in records(out, "train")] == ["distance warm-up"] * 2 + ["joint"]
    assert [r["action_loss"] for r in records(out, "train")][:2] == [0.0, 0.0]


# ---------------------------------------------------------------------------------------------
# EMA and state packing
# ---------------------------------------------------------------------------------------------


def test_ema_decay_sequence_and_average():
    """decay_n = 1 - (1 + n)^-0.75 capped at max_decay; the first update copies the weights."""
    lin = torch.nn.Linear(1, 1, bias=False)
    frozen = torch.nn.Linear(1, 1, bias=False).requires_grad_(False)
    model = torch.nn.Sequential(lin, frozen)
    ema = train.EMA(model, power=0.75, max_decay=0.6)
    assert set(ema.shadow) == {"0.weight"}  # frozen weights are not averaged
    shadow, decays = 0.0, []
    for n, w in enumerate([1.0, 2.0, 3.0, 4.0]):
        lin.weight.data.fill_(w)
        d = ema.decay()
        decays.append(d)
        ema.update()
        shadow = d * shadow + (1 - d) * w
        assert ema.shadow["0.weight"].item() == pytest.approx(shadow)
    # 1 - 4^-0.75 = 0.646 is above the cap
    assert decays == pytest.approx([0.0, 1 - 2 ** -0.75, 1 - 3 ** -0.75, 0.6])
    with ema.applied():
        assert lin.weight.item() == pytest.approx(shadow)
    assert lin.weight.item() == 4.0


def test_ema_averages_running_estimates_and_puts_them_back():
    """The running estimates of RunningStandardize (float buffers in the state dict) are
    averaged like the weights; integer counts are not; applied() swaps both and restores them;
    an EMA saved with weights only (older checkpoints) loads, its buffers from the model."""
    from flownav_minimal.model import RunningStandardize

    model = torch.nn.Sequential(torch.nn.Linear(2, 2), RunningStandardize(2))
    ema = train.EMA(model, power=0.75, max_decay=0.5)
    assert set(ema.shadow) == {"0.weight", "0.bias", "1.mean", "1.var"}
    for value in (1.0, 3.0):
        model[1].mean.fill_(value)
        ema.update()  # decays 0, then 1 - 2^-0.75 = 0.405
    want = 0.405 * 1.0 + 0.595 * 3.0
    assert ema.shadow["1.mean"][0].item() == pytest.approx(want, abs=1e-3)
    with ema.applied():
        assert model[1].mean[0].item() == pytest.approx(want, abs=1e-3)
    assert model[1].mean[0].item() == 3.0
    fresh = train.EMA(model)
    fresh.load({k: v for k, v in ema.shadow.items() if not k.startswith("1.")}, 2, "old.safetensors")
    assert torch.equal(fresh.shadow["1.mean"], model[1].mean)


def test_pack_state_round_trips_optimizer_and_rng():
    p = torch.nn.Parameter(torch.randn(3))
    optimizer = torch.optim.AdamW([p], lr=1e-3, betas=(0.9, 0.99))
    p.grad = torch.randn(3)
    optimizer.step()
    for obj in (optimizer.state_dict(), train.rng_states()):
        tensors: dict[str, torch.Tensor] = {}
        packed = json.loads(json.dumps(train.pack_state(obj, "x", tensors)))  # JSON-safe
        assert _same(train.unpack_state(packed, tensors), obj)
    rng = train.unpack_state(packed, tensors)  # the last one: tuples and numpy dtypes come back
    assert isinstance(rng["python"], tuple) and rng["numpy"][1].dtype == np.uint32


def _same(a, b) -> bool:
    if isinstance(a, torch.Tensor):
        return torch.equal(a, b)
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and np.array_equal(a, b)
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(map(_same, a, b))
    return a == b


def test_sampler_shards_global_batches_and_resumes_mid_epoch():
    whole = train.ShardedEpochSampler(20, 4, seed=0)
    whole.set_epoch(1)
    order = list(whole)
    shards = []
    for rank in range(2):
        s = train.ShardedEpochSampler(20, 4, seed=0, rank=rank, world_size=2)
        s.set_epoch(1)
        shards.append(list(s))
    # Global batch b is the same 4 samples whatever the number of processes.
    for b in range(5):
        assert shards[0][2 * b:2 * b + 2] + shards[1][2 * b:2 * b + 2] == order[4 * b:4 * b + 4]
    whole.set_epoch(1, start_batch=3)
    assert list(whole) == order[12:] and len(whole) == 8
    whole.set_epoch(2)
    assert sorted(whole) == sorted(order) and list(whole) != order


# ---------------------------------------------------------------------------------------------
# Runs
# ---------------------------------------------------------------------------------------------


def test_run_directory_contents(reference_run):
    assert (reference_run / "loss.png").stat().st_size > 0
    model, training = train.load_run_config(reference_run / "config.yaml")
    assert (model.use_depth, training.scheduler) == (False, "onecycle")
    assert (reference_run / "checkpoints" / "latest").read_text().strip() == "step_0000010.safetensors"
    ckpt = load_checkpoint(runs.latest_checkpoint(reference_run))
    assert ckpt.meta["step"] == 10 and ckpt.meta["epoch"] == 2 and ckpt.meta["ema_updates"] == 10
    assert set(ckpt.ema) <= set(ckpt.model)
    assert any(k.startswith("optimizer.state.") for k in ckpt.extra) and "rng.torch" in ckpt.extra
    train_records = records(reference_run, "train")
    assert [r["step"] for r in train_records] == list(range(1, 11))
    assert {"loss", "action_loss", "dist_loss", "lr", "samples_per_s", "epoch"} <= set(train_records[0])
    evals = records(reference_run, "eval")
    assert [r["step"] for r in evals] == [3, 6, 9] and all(math.isfinite(r["loss"]) for r in evals)


def test_killed_and_interrupted_run_resumes_to_identical_weights(dataset, reference_run, tmp_path):
    """Three processes continue one run: the first is SIGKILLed between writing a checkpoint and
    naming it in `latest`; the second resumes and stops at --max-steps 7 (batch 2 of epoch 1);
    the third resumes to step 10. `latest` always names a complete checkpoint, and the end
    result equals the uninterrupted run in every tensor and every logged loss."""
    out = tmp_path / "run"
    ckpts, latest = out / "checkpoints", out / "checkpoints" / "latest"
    log = (tmp_path / "killed_stderr.txt").open("w")
    proc = subprocess.Popen([sys.executable, "-m", "flownav_minimal.train", *RUN_ARGS, "--data", str(dataset),
                             "--out", str(out), "--save-every", "1"],
                            env=env_for_subprocess(**{train.SLOW_SAVE_ENV: "1"}),
                            stdout=subprocess.DEVNULL, stderr=log)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            named = latest.read_text().strip() if latest.is_file() else None
            written = sorted(p.name for p in ckpts.glob("step_*.safetensors")) if ckpts.is_dir() else []
            if named and written and written[-1] > named:  # inside the pause of the second save
                break
            time.sleep(0.02)
        assert proc.poll() is None, f"the run ended before it was killed (see {log.name})"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        proc.kill()
        log.close()
    named = latest.read_text().strip()
    assert written[-1] > named  # the newest checkpoint was complete but not yet named
    assert load_checkpoint(ckpts / named).meta["step"] == int(named[5:12])

    run_cli("--data", dataset, "--out", out, "--resume", "--max-steps", 7)  # config from the run dir
    assert not list(ckpts.glob(".*.tmp"))
    at_step_7 = load_checkpoint(runs.latest_checkpoint(out)).meta
    assert at_step_7["batch_in_epoch"] == 2
    run_cli("--data", dataset, "--out", out, "--resume", "--save-every", 0)
    assert_same_checkpoint(runs.latest_checkpoint(out), runs.latest_checkpoint(reference_run))
    # the wall seconds count on from the checkpoint resumed, over all three processes
    assert load_checkpoint(runs.latest_checkpoint(out)).meta["train_seconds"] > at_step_7["train_seconds"] > 0

    def without_speed(run: Path) -> list[dict]:
        return [{k: v for k, v in r.items() if k != "samples_per_s"} for r in records(run, "train")]

    assert without_speed(out) == without_speed(reference_run)
    assert [r["loss"] for r in records(out, "eval")] == [r["loss"] for r in records(reference_run, "eval")]


def test_torchrun_two_processes_end_with_identical_changed_weights(dataset, tmp_path):
    out = tmp_path / "run"
    cmd = [str(VENV_BIN / "torchrun"), "--standalone", "--nproc_per_node=2", "-m", "flownav_minimal.train",
           "--config", "tiny", "--no-depth", "--data", str(dataset), "--out", str(out), "--max-steps", "3",
           "--device", "cpu"]
    result = subprocess.run(cmd, env=env_for_subprocess(), capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    (start,), (end,) = records(out, "start"), records(out, "end")
    assert start["world_size"] == 2 and end["step"] == 3
    hashes = end["weights_sha256"]
    assert len(hashes) == 2 and hashes[0] == hashes[1] != start["weights_sha256"]
    ckpt = load_checkpoint(runs.latest_checkpoint(out))
    assert state_hash(ckpt.model) == hashes[0] and ckpt.meta["world_size"] == 2


def test_gradient_clipping_bounds_the_global_norm():
    lin = torch.nn.Linear(3, 1)

    class Loss(torch.nn.Module):  # stands in for train.LossForward: batch -> three losses
        def forward(self, batch):
            loss = (lin(batch["x"]) ** 2).sum()
            return loss, loss, loss

    optimizer = torch.optim.AdamW(lin.parameters(), lr=1e-3)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: 1.0)
    batch = {"x": torch.full((4, 3), 100.0)}
    for clip, bounded in ((None, False), (0.5, True)):
        train.optimisation_step(Loss(), batch, optimizer, scheduler, train.EMA(lin), clip)
        norm = torch.cat([p.grad.flatten() for p in lin.parameters()]).norm().item()
        assert (norm <= 0.5 + 1e-6) == bounded, (clip, norm)


def test_a_missing_logging_package_is_named(dataset, tmp_path, capsys):
    if importlib.util.find_spec("tensorboard") is not None:
        pytest.skip("tensorboard is installed")
    assert train_main("--config", "tiny", "--data", dataset, "--out", tmp_path / "run",
                      "--log", "tensorboard") == 2
    assert "tensorboard" in capsys.readouterr().err


def test_train_throughput_is_positive():
    assert train.train_throughput(FlowNavConfig.preset("tiny", use_depth=False), batch_size=2, steps=1) > 0


# ---------------------------------------------------------------------------------------------
# Runs that cannot start
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("case", ["missing data folder", "unknown training key"])
def test_cli_refuses_to_start_naming_the_file(case, dataset, tmp_path):
    config, data = "tiny", tmp_path / "no_such_dataset"
    if case == "unknown training key":
        config, data = tmp_path / "run.yaml", dataset
        config.write_text("preset: tiny\ntraining: {bacth_size: 4}\n")
    result = subprocess.run([sys.executable, "-m", "flownav_minimal.train", "--config", str(config),
                             "--data", str(data), "--out", str(tmp_path / "run")],
                            env=env_for_subprocess(), capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    named = data if case == "missing data folder" else config
    assert "cannot start" in result.stderr and str(named) in result.stderr, result.stderr
    if case == "unknown training key":
        assert "bacth_size" in result.stderr


@pytest.mark.parametrize("case", ["bad yaml", "unknown model key", "unknown preset", "bad value"])
def test_bad_config_files_are_named(case, dataset, tmp_path, capsys):
    path = tmp_path / "run.yaml"
    path.write_text({"bad yaml": "model: [unclosed\n", "unknown model key": "model: {objektive: cfm}\n",
                     "unknown preset": "preset: huge\n", "bad value": "preset: tiny\ntraining: {lr: -1}\n"}[case])
    assert train_main("--config", path, "--data", dataset, "--out", tmp_path / "run") == 2
    err = capsys.readouterr().err
    assert str(path) in err
    assert {"bad yaml": "invalid YAML", "unknown model key": "objektive", "unknown preset": "huge",
            "bad value": "TrainConfig.lr"}[case] in err


def test_existing_run_needs_resume_and_resume_keeps_the_config(dataset, reference_run, capsys):
    assert train_main(*RUN_ARGS, "--data", dataset, "--out", reference_run) == 2
    assert "--resume" in capsys.readouterr().err
    assert train_main(*RUN_ARGS, "--lr", "1e-3", "--data", dataset, "--out", reference_run,
                      "--resume") == 2
    assert "training.lr" in capsys.readouterr().err


def test_init_fine_tunes_from_another_runs_weights(tmp_path):
    """--init starts a new run (step 0, fresh optimiser) from a checkpoint's EMA weights."""
    dataset = write_tiny_dataset(tmp_path / "data")
    run_cli(*RUN_ARGS, "--data", dataset, "--out", tmp_path / "a", "--max-steps", "3", "--batch-size", "8")
    first = runs.latest_checkpoint(tmp_path / "a")
    ckpt = load_checkpoint(first)
    args = argparse.Namespace(config="tiny", data=str(dataset), out=tmp_path / "b", max_steps=None,
                              resume=False, device="cpu", objective=None, use_depth=False,
                              depth_source=None, batch_size=8, epochs=None, lr=None,
                              scheduler="onecycle", warmup_steps=None, warmup_epochs=None,
                              grad_clip=None, seed=1, eval_every=3, save_every=None,
                              log_every=None, num_workers=None, threads=None, log=None, init=first)
    model_config, config = train.resolve_configs(args)
    trainer = train.Trainer(model_config, config, str(dataset), tmp_path / "b",
                            train.setup_distributed("cpu"), init=tmp_path / "a")  # a run folder
    assert trainer.step == 0
    state = trainer.model.state_dict()
    expected = {**ckpt.model, **ckpt.ema}
    assert all(torch.equal(state[k], expected[k]) for k in state)
    pointer = train.Trainer(model_config, config, str(dataset), tmp_path / "b2", train.setup_distributed("cpu"),
                            init=tmp_path / "a" / "checkpoints" / "latest")  # the latest pointer file
    assert all(torch.equal(pointer.model.state_dict()[k], expected[k]) for k in state)
    (tmp_path / "empty").mkdir()
    with pytest.raises(train.TrainError, match=r"^--init: .*empty: a folder without checkpoints/latest"):
        train.Trainer(model_config, config, str(dataset), tmp_path / "b3", train.setup_distributed("cpu"),
                      init=tmp_path / "empty")
    with pytest.raises(train.TrainError, match="--init"):
        train.Trainer(FlowNavConfig.preset("tiny", use_depth=False, encoding_size=64), config, str(dataset),
                      tmp_path / "c", train.setup_distributed("cpu"), init=first)
    # adding the auxiliary goal-pose head f_p to a model trained without it: f_p starts fresh
    with_pose = dataclasses.replace(model_config, goal_pose_weight=1.0)
    trainer = train.Trainer(with_pose, config, str(dataset), tmp_path / "d", train.setup_distributed("cpu"),
                            max_steps=2, init=first)
    state = trainer.model.state_dict()
    assert any(k.startswith("pose_head.") for k in state)
    assert all(torch.equal(state[k], expected[k]) for k in state if not k.startswith("pose_head."))
    trainer.run()
    records = runs.read_metrics(tmp_path / "d" / "metrics.jsonl", "train")
    assert records and all(math.isfinite(r["pose_loss"]) for r in records)


def test_init_goal_takes_the_goal_pathway_of_another_system_and_leaves_the_rest_fresh(tmp_path, capsys):
    """--init-goal: g, f_d and f_p from a warm-up run of another system (CFM without depth into
    DDPM with depth), every other module as a fresh run of the same seed has it; the heads'
    input statistics start anew; with --init it is refused, and a goal encoder of another
    size is named."""
    dataset = write_tiny_dataset(tmp_path / "data")
    source_config = FlowNavConfig.preset("tiny", use_depth=False, goal_pose_weight=1.0, distance_input_norm=True)
    config = train.TrainConfig.preset("tiny", batch_size=8, steps=4, distance_warmup_steps=2, num_workers=0)
    train.Trainer(source_config, config, str(dataset), tmp_path / "warmup", train.setup_distributed("cpu")).run()
    source = load_checkpoint(runs.latest_checkpoint(tmp_path / "warmup"))
    warm = {**source.model, **source.ema}
    assert int(warm["dist_head.input_norm.count"]) > 0  # its joint steps estimated c's statistics
    prior = write_tiny_depth_anything(tmp_path / "prior")
    target_config = FlowNavConfig.preset("tiny", objective="ddpm", use_depth=True, goal_pose_weight=1.0,
                                         distance_input_norm=True, depth_source=str(prior))
    joint = dataclasses.replace(config, distance_warmup_steps=0)
    plain = train.Trainer(target_config, joint, str(dataset), tmp_path / "plain", train.setup_distributed("cpu"))
    fresh = plain.model.state_dict()
    plain.close()
    trainer = train.Trainer(target_config, joint, str(dataset), tmp_path / "joint", train.setup_distributed("cpu"),
                            init_goal=tmp_path / "warmup")
    state = trainer.model.state_dict()
    goal = [k for k in state if k.split(".", 1)[0] in train.GOAL_MODULES]
    assert goal and all(k.startswith(("goal_encoder.", "dist_head.", "pose_head.")) for k in goal)
    for k in state:
        if k.endswith("input_norm.count"):
            assert int(state[k]) == 0  # f_d and f_p estimate c's statistics anew
        elif k in goal:
            assert torch.equal(state[k], warm[k]), k
        else:
            assert torch.equal(state[k], fresh[k]), k
    trainer.run()
    trainer.close()
    with pytest.raises(train.TrainError, match="--init and --init-goal"):
        train.Trainer(target_config, joint, str(dataset), tmp_path / "both", train.setup_distributed("cpu"),
                      init=tmp_path / "warmup", init_goal=tmp_path / "warmup")
    wider = dataclasses.replace(target_config, encoding_size=64)
    with pytest.raises(train.TrainError, match=r"^--init-goal: .*\(goal_encoder\) does not fit"):
        train.Trainer(wider, joint, str(dataset), tmp_path / "wider", train.setup_distributed("cpu"),
                      init_goal=tmp_path / "warmup")



def test_init_with_a_depth_source_puts_a_new_h_under_the_trained_policy(tmp_path, capsys):
    """`train --init RUN --depth-source NEW`: h (frozen) from NEW, every other module, h's
    projection included, from RUN's checkpoint; without --depth-source h is RUN's own."""
    from flownav_minimal.weights import build

    dataset = write_tiny_dataset(tmp_path / "data")
    old, new = write_tiny_depth_anything(tmp_path / "old", seed=1), write_tiny_depth_anything(tmp_path / "new", seed=2)
    assert train_main("--config", "tiny", "--use-depth", "--depth-source", old, "--data", dataset,
                      "--out", tmp_path / "a", "--steps", "2", "--batch-size", "8", "--num-workers", "0",
                      "--warmup-steps", "0", "--eval-every", "2") == 0
    source = load_checkpoint(runs.latest_checkpoint(tmp_path / "a"))
    trained = {**source.model, **source.ema}
    own_h = {k: v for k, v in trained.items() if k.startswith(train.DEPTH_BACKBONE)}
    new_h = {train.DEPTH_BACKBONE + k: v for k, v in
             build(FlowNavConfig.preset("tiny", depth_source=str(new))).depth.backbone.state_dict().items()}
    assert own_h.keys() == new_h.keys() and any(not torch.equal(own_h[k], new_h[k]) for k in own_h)
    assert any(k.startswith("depth.proj.") for k in trained)
    capsys.readouterr()

    assert train_main("--config", "tiny", "--use-depth", "--depth-source", new, "--data", dataset,
                      "--out", tmp_path / "b", "--steps", "1", "--batch-size", "8", "--num-workers", "0",
                      "--warmup-steps", "0", "--eval-every", "1", "--init", tmp_path / "a") == 0
    assert "h from the depth source" in capsys.readouterr().err
    swapped = load_checkpoint(runs.latest_checkpoint(tmp_path / "b")).model
    assert all(torch.equal(swapped[k], new_h[k]) for k in new_h)  # frozen: still NEW's after a step

    config = FlowNavConfig.preset("tiny", use_depth=True, depth_source=str(new))
    training = train.TrainConfig.preset("tiny", batch_size=8, steps=1, warmup_steps=0, num_workers=0)
    trainer = train.Trainer(config, training, str(dataset), tmp_path / "c", train.setup_distributed("cpu"),
                            init=tmp_path / "a", new_depth=True)
    state = trainer.model.state_dict()
    trainer.close()
    assert all(torch.equal(state[k], new_h[k] if k in new_h else trained[k]) for k in state)
    kept = train.Trainer(config, training, str(dataset), tmp_path / "d", train.setup_distributed("cpu"),
                         init=tmp_path / "a")  # no new depth source: the checkpoint's h
    assert all(torch.equal(kept.model.state_dict()[k], trained[k]) for k in state)
    kept.close()

# ---------------------------------------------------------------------------------------------
# Runs that lose nothing: one run per folder, finite training, Ctrl-C that saves
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("field, value", [("lr", math.inf), ("lr", math.nan), ("grad_clip", math.nan),
                                          ("grad_clip", math.inf), ("warmup_epochs", math.inf),
                                          ("warmup_epochs", math.nan), ("weight_decay", math.inf),
                                          ("ema_power", math.nan)])
def test_non_finite_config_values_are_refused_by_name(field, value):
    with pytest.raises(ValueError, match=f"TrainConfig.{field}={value}: must be a finite number"):
        train.TrainConfig(**{field: value})


@pytest.mark.parametrize("value", [1.5, -0.1, math.nan, "often"])
def test_flip_prob_outside_zero_one_is_refused_by_name(value):
    with pytest.raises(ValueError, match=r"TrainConfig.flip_prob=.*: must be a probability in \[0, 1\]"):
        train.TrainConfig(flip_prob=value)


@pytest.mark.parametrize("field, value", [("near_obstacle_repeat", 0), ("near_obstacle_repeat", 2.0),
                                          ("near_obstacle_repeat", True), ("near_obstacle_ahead", -0.1),
                                          ("near_obstacle_ahead", math.nan)])
def test_near_obstacle_settings_are_refused_by_name(field, value):
    with pytest.raises(ValueError, match=f"TrainConfig.{field}="):
        train.TrainConfig(**{field: value})


def test_a_second_run_on_one_folder_is_refused_and_the_first_keeps_its_files(dataset, reference_run, tmp_path):
    """While a run trains (slowed down), a second one on its folder, with or without --resume,
    is refused naming the first's process and its lock; the first ends as if alone: the same
    weights and metrics as the reference run, its lock gone."""
    out = tmp_path / "run"
    lock = out / train.LOCK_NAME
    first = subprocess.Popen([sys.executable, "-m", "flownav_minimal.train", *RUN_ARGS, "--data", str(dataset),
                              "--out", str(out)], env=env_for_subprocess(**{train.SLOW_STEP_ENV: "0.6"}),
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and first.poll() is None and not (
                lock.is_file() and lock.read_text().strip()):
            time.sleep(0.02)
        assert lock.read_text().strip() == str(first.pid)
        second = [subprocess.Popen([sys.executable, "-m", "flownav_minimal", "train", *RUN_ARGS, "--data",
                                    str(dataset), "--out", str(out), *extra], env=env_for_subprocess(),
                                   stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
                  for extra in ([], ["--resume"])]
        for proc in second:
            err = proc.communicate(timeout=120)[1]
            assert proc.returncode == 2, err
            assert err.count("\n") == 1 and f"process {first.pid} is training there" in err and str(lock) in err, err
        assert first.poll() is None, "the first run ended before the second was refused: slow it down more"
        assert first.wait(timeout=240) == 0, first.stderr.read()[-3000:]
    finally:
        first.kill()
    assert not lock.exists()
    assert_same_checkpoint(runs.latest_checkpoint(out), runs.latest_checkpoint(reference_run))
    assert [r["step"] for r in records(out, "train")] == list(range(1, 11))
    assert len(records(out, "start")) == 1 and len(records(out, "end")) == 1


def test_a_lock_left_by_a_process_that_ended_is_taken_over(tmp_path):
    ended = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                           text=True, check=True)
    dead_pid = int(ended.stdout)
    (tmp_path / train.LOCK_NAME).write_text(f"{dead_pid}\n")
    lock = train.RunLock(tmp_path).acquire()
    assert lock.stale_pid == dead_pid and (tmp_path / train.LOCK_NAME).read_text() == f"{os.getpid()}\n"
    with pytest.raises(train.TrainError, match=f"process {os.getpid()} is training there"):
        train.RunLock(tmp_path).acquire()  # a second open file description: refused like a second process
    lock.release()
    assert not (tmp_path / train.LOCK_NAME).exists()
    train.RunLock(tmp_path).acquire().release()  # free again


def test_a_loss_that_turns_nan_stops_the_run_at_the_last_good_checkpoint(dataset, tmp_path, capsys):
    """An absurd learning rate (finite, so allowed) blows the weights up after step 1: step 2's
    loss is nan. The run stops there, names the step, does not apply or save it, and leaves the
    checkpoint of step 1 as checkpoints/latest."""
    out = tmp_path / "run"
    assert train_main("--config", "tiny", "--no-depth", "--data", dataset, "--out", out, "--lr", "1e30",
                      "--scheduler", "constant", "--warmup-steps", "0", "--save-every", "1") == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line.startswith("train: step 2: loss nan") and "step_0000001.safetensors is the last good" in line
    assert (out / "checkpoints" / "latest").read_text().strip() == "step_0000001.safetensors"
    assert sorted(p.name for p in (out / "checkpoints").glob("step_*")) == ["step_0000001.safetensors"]
    ckpt = load_checkpoint(runs.latest_checkpoint(out))
    assert ckpt.meta["step"] == 1
    assert all(torch.isfinite(t).all() for t in [*ckpt.model.values(), *ckpt.ema.values()] if t.is_floating_point())
    assert not (out / train.LOCK_NAME).exists()
    assert [r["step"] for r in records(out, "train")] == [1]


def test_sigint_mid_epoch_saves_that_step_and_resumes_to_identical_weights(dataset, reference_run, tmp_path):
    """Ctrl-C during step 3 or so of the reference run: it finishes the step, saves a checkpoint at
    it (not an epoch end: epochs end at 5 and 10) and exits 130 with one line; --resume then ends
    with the reference run's weights, losses and evaluations."""
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "flownav_minimal.train", *RUN_ARGS, "--data", str(dataset),
                             "--out", str(out)], env=env_for_subprocess(**{train.SLOW_STEP_ENV: "0.5"}),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            if (out / "metrics.jsonl").is_file() and len(records(out, "train")) >= 2:
                break
            time.sleep(0.05)
        proc.send_signal(signal.SIGINT)
        err = proc.communicate(timeout=120)[1]
    finally:
        proc.kill()
    assert proc.returncode == 128 + signal.SIGINT, err[-3000:]
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    step = int(re.match(r"train: SIGINT at step (\d+) of 10: saved ", last).group(1))
    assert 2 <= step < 5, last  # mid-epoch
    named = (out / "checkpoints" / "latest").read_text().strip()
    assert named == f"step_{step:07d}.safetensors" and named in last and "--resume" in last
    assert load_checkpoint(out / "checkpoints" / named).meta["step"] == step
    assert not (out / train.LOCK_NAME).exists()
    run_cli("--data", dataset, "--out", out, "--resume")
    assert_same_checkpoint(runs.latest_checkpoint(out), runs.latest_checkpoint(reference_run))

    def without_speed(run: Path) -> list[dict]:
        return [{k: v for k, v in r.items() if k != "samples_per_s"} for r in records(run, "train")]

    assert without_speed(out) == without_speed(reference_run)
    assert [r["loss"] for r in records(out, "eval")] == [r["loss"] for r in records(reference_run, "eval")]


def test_stop_signals_only_set_a_flag_and_a_second_one_acts():
    """Within the training loop SIGTERM and SIGINT set a flag; the first puts the previous
    handler back, so that a second signal acts as it would have."""
    before, before_int = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    one = train.Distributed(0, 1, torch.device("cpu"))
    with train._StopSignals() as signals:
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.05)
        assert signals.received(one) == signal.SIGTERM
        assert signal.getsignal(signal.SIGTERM) == before
        assert signal.getsignal(signal.SIGINT) == signals._handle
    assert signal.getsignal(signal.SIGINT) == before_int


def test_context_spacing_comes_from_the_data_and_a_mismatch_is_named(tmp_path, capsys):
    import yaml

    data = write_tiny_dataset(tmp_path / "spaced", length=40)
    config_file = data / "data_config.yaml"
    config_file.write_text(yaml.safe_dump({**yaml.safe_load(config_file.read_text()), "waypoint_spacing": 2}))
    tiny = FlowNavConfig.preset("tiny", use_depth=False)
    assert train.with_data_spacing(tiny, data).context_spacing == 2  # adopted from the data
    assert train.with_data_spacing(tiny, tmp_path / "missing").context_spacing == 1
    chosen = dataclasses.replace(tiny, context_spacing=3)
    assert train.with_data_spacing(chosen, data).context_spacing == 3  # an explicit value is kept
    yaml_file = tmp_path / "run.yaml"
    yaml_file.write_text("preset: tiny\nmodel: {use_depth: false, context_spacing: 3}\n")
    assert train_main("--config", yaml_file, "--data", data, "--out", tmp_path / "run") == 2
    err = capsys.readouterr().err
    assert "waypoint_spacing 2" in err and "context_spacing is 3" in err


def test_compute_threads_is_half_the_cores_and_at_least_one(monkeypatch):
    one = train.Distributed(0, 1, torch.device("cpu"))
    assert train.compute_threads(3, one) == 3
    monkeypatch.setattr(train.os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    monkeypatch.delenv("LOCAL_WORLD_SIZE", raising=False)
    assert train.compute_threads(0, one) == 1
    monkeypatch.setattr(train.os, "sched_getaffinity", lambda pid: set(range(16)), raising=False)
    assert train.compute_threads(0, one) == 8
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "4")
    assert train.compute_threads(0, train.Distributed(0, 4, torch.device("cpu"))) == 2


def test_thread_candidates_are_the_default_and_all_cores(monkeypatch):
    one = train.Distributed(0, 1, torch.device("cpu"))
    monkeypatch.delenv("LOCAL_WORLD_SIZE", raising=False)
    monkeypatch.setattr(train.os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    assert train.thread_candidates(0, one) == (1, 2)
    monkeypatch.setattr(train.os, "sched_getaffinity", lambda pid: set(range(16)), raising=False)
    assert train.thread_candidates(0, one) == (8, 16) and train.thread_candidates(16, one) == (16,)
    monkeypatch.setattr(train.os, "sched_getaffinity", lambda pid: {0}, raising=False)
    assert train.thread_candidates(0, one) == (1,)


def test_a_run_with_thread_probes_logs_its_thread_counts(dataset, tmp_path, monkeypatch):
    monkeypatch.setattr(train.os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    monkeypatch.delenv("LOCAL_WORLD_SIZE", raising=False)
    out = tmp_path / "run"
    try:
        assert train_main("--config", "tiny", "--no-depth", "--data", dataset, "--out", out, "--steps", "8",
                          "--log-every", "1", "--thread-probe-every", "7") == 0
    finally:
        torch.set_num_threads(int(os.environ.get("FLOWNAV_TEST_THREADS", "1")))
    used = [r["threads"] for r in records(out, "train")]
    assert used[:6] == [1, 1, 1, 2, 2, 2] and set(used) <= {1, 2}
    (end,) = records(out, "end")
    assert [step for step, _ in end["thread_choices"]] == [6]  # the probe at step 7 ran one step


def test_thread_chooser_keeps_the_faster_count_and_measures_again():
    """Steps take 1.0 s at 1 thread and 0.6 s at 2 (one slow first step at 2, which the median
    ignores); after `every` steps the machine gets busy and 2 threads take 5 s: the next probe
    goes back to 1. A new stage probes at once."""
    chooser = train.ThreadChooser((1, 2), every=10, probe=3)
    cost = {1: [1.0, 1.0, 1.0], 2: [3.0, 0.6, 0.6]}
    used = []
    for step in range(6):
        n = chooser.threads_for(step, "joint")
        used.append(n)
        chooser.record(cost[n].pop(0))
    assert used == [1, 1, 1, 2, 2, 2] and chooser.current == 2 and chooser.choices == [(6, 2)]
    for step in range(6, 10):  # between probes: the chosen count
        assert chooser.threads_for(step, "joint") == 2
        chooser.record(0.7)
    busy = {1: 1.0, 2: 5.0}
    for step in range(10, 16):
        n = chooser.threads_for(step, "joint")
        chooser.record(busy[n])
    assert chooser.current == 1 and chooser.choices[-1] == (16, 1)
    assert chooser.threads_for(16, "warm-up") == 1 and chooser._plan == [1, 1, 2, 2, 2]  # a new stage
    slowing = train.ThreadChooser((1, 2), every=1000, probe=3)
    for step in range(6):
        slowing.record({1: 1.0, 2: 0.5}[slowing.threads_for(step, "joint")])
    for step in range(6, 10):  # 2 threads slow to 1.2 s (more than 1.5 times their 0.5 s) ...
        assert slowing.threads_for(step, "joint") == 2
        slowing.record(1.2)
    assert not slowing._plan and slowing.threads_for(10, "joint") == 2
    slowing.record(1.2)  # ... for 5 steps: the next step begins a probe
    assert slowing.threads_for(11, "joint") == 1 and len(slowing._plan) == 5
    quieting = train.ThreadChooser((1, 2), every=1000, probe=3)
    for step in range(6):  # chosen beside other work: 1 thread 3 s, 2 threads 6 s
        quieting.record({1: 3.0, 2: 6.0}[quieting.threads_for(step, "joint")])
    assert quieting.current == 1
    for step in range(6, 11):  # the other work ends: 1 thread now takes 1.5 s, half its probe time
        assert quieting.threads_for(step, "joint") == 1
        quieting.record(1.5)
    assert quieting.threads_for(11, "joint") == 1 and len(quieting._plan) == 5  # measured again
    with pytest.raises(ValueError, match="two or more candidates"):
        train.ThreadChooser((2,), every=10)
