"""Training: AdamW, an EMA of the weights, four learning-rate schedules, checkpoints that resume
exactly, and DistributedDataParallel under torchrun.

    python -m flownav_minimal train --config tiny --data DATA --out runs/tiny
    python -m flownav_minimal train --config tiny --data DATA --out runs/tiny --resume
    torchrun --nproc_per_node=4 -m flownav_minimal.train --config paper --data data.yaml --out runs/p

--config is a preset ("paper", "small", "tiny"), our YAML (below) or an upstream nomad.yaml /
flownav.yaml; --data is a data YAML in the upstream style or one dataset folder (see
`data.load_data_config`). Our YAML::

    preset: tiny            # optional: start both sections from this preset
    model:                  # FlowNavConfig fields (model.py)
      objective: cfm
      use_depth: false
    training:               # TrainConfig fields (below)
      batch_size: 8
      scheduler: half_cosine

A run directory holds (the layout is runs.py's)::

    RUN_DIR/train.lock                           pid of the process training there (while it runs)
    RUN_DIR/config.yaml                          model + training config, written at the start
    RUN_DIR/metrics.jsonl                        one JSON record per logged step / evaluation
    RUN_DIR/loss.png                             loss curves, redrawn at each evaluation and save
    RUN_DIR/checkpoints/step_0001234.safetensors model, EMA, optimiser, schedule, RNG states
    RUN_DIR/checkpoints/latest                   name of the newest complete checkpoint

One process trains in a run folder at a time: it holds an advisory lock on RUN_DIR/train.lock
(fcntl.flock), which the kernel drops however the process ends; a second run on the folder is
refused, and the lock file of a process that ended is taken over (`RunLock`).

A run stops, keeping what it has, when:
  - its loss or gradient norm turns non-finite (inf, nan): the step is not applied, nothing is
    saved, and the error names the step; checkpoints/latest still names the last good
    checkpoint (`NonFiniteError`);
  - it receives SIGINT (Ctrl-C) or SIGTERM: it finishes the step it is in, saves a checkpoint
    at that step with the usual atomic write and exits with one line (exit code 128 + signal);
    --resume continues to the same weights as an uninterrupted run. A second signal acts at once.

Exact resume. A run stopped at any step (--max-steps, Ctrl-C, a crash, SIGKILL) and continued with
--resume ends with the same weights, bit for bit, as a run that was never stopped (same machine,
same number of processes). Every random draw is a function of the seed and the step, never of
the path the process took to get there:

  - data order: epoch e is the permutation drawn from (seed, e), and a resumed epoch starts at
    its saved batch (`ShardedEpochSampler`); GNMDataset draws goals from (seed, epoch, index);
  - model draws (goal masks, noise A_0, t or k, dropout): the global torch generator is
    re-seeded from (seed, step, rank) before every optimisation step (`derived_seed`);
  - state: weights, EMA weights and update count, AdamW moments, the schedule's position and
    the step are stored exactly (tensors in safetensors, everything else as JSON, no pickle);
  - evaluations use the EMA weights and put the raw ones back exactly; they draw from their own
    seed, and the next step re-seeds anyway.

The RNG states (torch, CUDA, numpy, random) are saved and restored as well, for code that draws
between steps. The kernels must be reproducible too. On CPUs, Intel MKL's multithreaded results
depend on the memory alignment of the operands (a 1 x 1 convolution's input gradient differs in
the last bit from run to run), so `main` sets MKL_CBWR=AUTO,STRICT, MKL's reproducible mode,
before anything is computed, unless it is already set. On GPUs, bit-exactness needs
deterministic kernels (torch.use_deterministic_algorithms); the tests check exactness on CPU.

Upstream defects not repeated here: the schedule is stepped once per optimisation step (NoMaD
stepped its per-epoch cosine twice per epoch, so it reached zero at half the run and, being
periodic, rose again); the EMA weights are saved beside the raw ones instead of being overwritten
by them; the EMA is our own small class (the diffusers EMAModel API changed under upstream users).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import hashlib
import math
import os
import pickle
import random
import re
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, TypeVar

import numpy as np
import torch
import torch.nn as nn
from torch import Tensor

from . import cli
from .cli import CommandError, Interrupted
from .data import GNMDataset, load_data_config
from .model import FlowNav, FlowNavConfig
from .runs import (
    CHECKPOINT_DIR,
    CONFIG_FILE,
    MetricsLog,
    RunError,
    checkpoint_path,
    latest_checkpoint,
    prepare_checkpoints,
    read_metrics,
    resolve_checkpoint,
    write_latest,
    write_text_atomic,
)
from .weights import (
    UPSTREAM_TRAINING_KEYS,
    Checkpoint,
    _load_exact,
    build,
    config_from_upstream,
    load_checkpoint,
    load_flownav,
    save_checkpoint,
    state_hash,
)

try:
    import fcntl  # POSIX; without it (Windows) RunLock falls back to checking the pid
except ImportError:  # pragma: no cover
    fcntl = None  # type: ignore[assignment]

T = TypeVar("T")

PRESETS = ("paper", "small", "tiny")
SCHEDULERS = ("cosine", "half_cosine", "onecycle", "constant")
LOGGERS = ("none", "tensorboard", "wandb")
# Training keys that only change how a run is watched or fed, not what it computes: they may
# differ when a run is resumed.
RUNTIME_KEYS = frozenset({"num_workers", "threads", "thread_probe_every", "log", "log_every", "save_every",
                          "eval_every", "eval_samples"})
SLOW_SAVE_ENV = "FLOWNAV_TEST_SLOW_SAVE"  # test hook: seconds to pause inside a checkpoint save
SLOW_STEP_ENV = "FLOWNAV_TEST_SLOW_STEP"  # test hook: seconds to pause after each optimisation step
LOCK_NAME = "train.lock"
DEVICES = ("auto", "cpu", "cuda", "cuda:N", "mps")


class TrainError(CommandError, RuntimeError):
    """A run cannot start or cannot go on; the message names the file, key, value or step."""


class NonFiniteError(TrainError):
    """The loss or the gradient norm of a step is inf or nan; the step was not applied."""


# ---------------------------------------------------------------------------------------------
# 1. The training configuration
# ---------------------------------------------------------------------------------------------


@dataclass
class TrainConfig:
    """Every number of a training run that is not part of the model. Presets via `preset`."""

    # --- optimisation -----------------------------------------------------------------------
    batch_size: int = 512  # global batch: under torchrun each of W processes takes batch_size/W
    epochs: int = 30  # the paper: 30 (FlowNav), 17 (FlowNav-without-depth)
    # The run's length in optimisation steps, the schedule spanning exactly these; 0 = epochs x
    # steps per epoch (upstream). For a data set whose epoch is longer than the budget: the
    # samples of an unfinished epoch are drawn in the same seeded order as in a whole one.
    steps: int = 0
    lr: float = 1e-4  # peak AdamW learning rate (paper)
    weight_decay: float = 0.01  # AdamW's decoupled weight decay (torch's default, as upstream)
    scheduler: str = "half_cosine"  # see `lr_factor`: cosine, half_cosine, onecycle, constant
    warmup_steps: int = 0  # linear warmup, in optimisation steps ...
    warmup_epochs: float = 0.0  # ... or in epochs (upstream's unit); set at most one of the two
    grad_clip: float | None = None  # clip the global gradient L2 norm to this; None = off
    # The first distance_warmup_steps optimisation steps train only g and f_d, on L_dist with
    # f_d reading g's goal token directly (`FlowNav.goal_distance_loss`): about a fifth of the
    # cost of a full step, and a goal encoder that already tells distances when the joint
    # stage (L of eq. 14 through F) begins. 0 = upstream (no warm-up stage).
    distance_warmup_steps: int = 0
    # the distance warm-up's peak learning rate (its steps follow the run's schedule scaled by
    # distance_warmup_lr / lr); None = lr. Measured (1,000 warm-up steps, small FlowNav, the
    # full run's data, constant schedule, held-out split): 1e-3 took the distance R^2 read from
    # g's token to 0.41 and the goal's side to 0.14, where 3e-4 gave 0.33 and 0.11.
    distance_warmup_lr: float | None = None

    # --- EMA of the weights (NoMaD: diffusers EMAModel, power 0.75) --------------------------
    ema_power: float = 0.75  # decay_n = min(ema_max_decay, 1 - (1 + n)^-ema_power)
    ema_max_decay: float = 0.9999

    # --- how samples are made (GNMDataset; upstream `distance` and `action` sections) ---------
    min_dist_cat: int = 0  # goal offsets in waypoint steps: [min_dist_cat, max_dist_cat]
    max_dist_cat: int = 20  # also the distance label of a negative
    min_action_distance: int = 3  # actions supervised where min < distance < max
    max_action_distance: int = 20
    # also supervise actions whose window holds a frame make-sample flagged `perturbed` (its
    # deliberate swerves); False trains only the recoveries. Data without the flag (the GNM
    # datasets, so upstream) are unaffected.
    supervise_perturbations: bool = False
    # P(a training sample is mirrored left to right, its waypoints' and goal pose's y negated);
    # the test split is never flipped. 0: upstream.
    flip_prob: float = 0.0
    # training samples with an obstacle at most near_obstacle_ahead metres straight ahead (the
    # "free_ahead" that make-sample records) appear near_obstacle_repeat times per epoch: with
    # close calls about 5% of the frames, and a quarter of those supervised, the states that
    # the expert's recoveries start from (GNMDataset). 1: upstream; data without free_ahead are
    # unaffected.
    near_obstacle_repeat: int = 1
    near_obstacle_ahead: float = 0.2

    # --- reproducibility, evaluation, checkpoints, logging ------------------------------------
    seed: int = 0  # model init, data order, goals and every random draw of the objectives
    eval_every: int = 0  # steps between evaluations; 0 = at the end of every epoch
    eval_samples: int = 512  # size of the fixed, seeded test subset of every evaluation; 0 = off
    save_every: int = 0  # steps between checkpoints; 0 = at the end of every epoch (and last step)
    log_every: int = 10  # steps between metrics.jsonl records
    num_workers: int = 4  # DataLoader worker processes per training process
    # torch compute threads per process on a CPU; 0 = half the cores this process may use, at
    # least 1 (see `compute_threads`: on a 2-core machine, 2 threads ran 10-20x slower than 1
    # while the data loader or anything else ran beside them).
    threads: int = 0
    # On a CPU, every this many steps (and when the stage changes) time a few steps at the
    # default thread count and at all cores, and train on with the faster (`ThreadChooser`);
    # 0 = keep `threads`. Measured on a quiet 2-core machine (small FlowNav, batch 32): 2
    # threads 0.68-0.85 s per joint step, 1 thread 1.22-1.31 s.
    thread_probe_every: int = 0
    log: str = "none"  # mirror the metrics to "tensorboard" or "wandb" (imported only then)

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the first field that is wrong, and why."""

        def bad(name: str, why: str) -> None:
            raise ValueError(f"TrainConfig.{name}={getattr(self, name)!r}: {why}")

        def is_int(v: Any) -> bool:
            return isinstance(v, int) and not isinstance(v, bool)

        def is_number(v: Any) -> bool:  # finite: inf or nan would train an all-NaN model
            return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

        for name in ("batch_size", "epochs", "log_every"):
            if not is_int(getattr(self, name)) or getattr(self, name) < 1:
                bad(name, "must be a positive integer")
        for name in ("steps", "warmup_steps", "distance_warmup_steps", "seed", "eval_every", "eval_samples",
                     "save_every", "num_workers", "threads", "thread_probe_every",
                     "min_dist_cat", "max_dist_cat", "min_action_distance", "max_action_distance"):
            if not is_int(getattr(self, name)) or getattr(self, name) < 0:
                bad(name, "must be an integer >= 0")
        for name in ("lr", "ema_power"):
            if not is_number(getattr(self, name)) or not getattr(self, name) > 0:
                bad(name, "must be a finite number > 0")
        if self.distance_warmup_lr is not None and not (is_number(self.distance_warmup_lr)
                                                        and self.distance_warmup_lr > 0):
            bad("distance_warmup_lr", "must be a finite number > 0, or null for lr")
        if self.distance_warmup_lr is not None and self.scheduler == "onecycle":
            bad("distance_warmup_lr", "needs a LambdaLR schedule (cosine, half_cosine, constant), not onecycle")
        if not is_number(self.weight_decay) or self.weight_decay < 0:
            bad("weight_decay", "must be a finite number >= 0")
        if not is_number(self.warmup_epochs) or self.warmup_epochs < 0:
            bad("warmup_epochs", "must be a finite number >= 0")
        if self.warmup_steps and self.warmup_epochs:
            bad("warmup_steps", f"and warmup_epochs={self.warmup_epochs} are both set; set one")
        if self.scheduler not in SCHEDULERS:
            bad("scheduler", f"must be one of {SCHEDULERS}")
        if self.grad_clip is not None and (not is_number(self.grad_clip) or self.grad_clip <= 0):
            bad("grad_clip", "must be a finite number > 0, or null for no clipping")
        if not is_number(self.ema_max_decay) or not 0 <= self.ema_max_decay < 1:
            bad("ema_max_decay", "must be in [0, 1)")
        if self.min_dist_cat > self.max_dist_cat:
            bad("min_dist_cat", f"must be <= max_dist_cat={self.max_dist_cat}")
        if not isinstance(self.supervise_perturbations, bool):
            bad("supervise_perturbations", "must be true or false")
        if not is_number(self.flip_prob) or not 0 <= self.flip_prob <= 1:
            bad("flip_prob", "must be a probability in [0, 1]")
        if isinstance(self.near_obstacle_repeat, bool) or not isinstance(self.near_obstacle_repeat, int) \
                or self.near_obstacle_repeat < 1:
            bad("near_obstacle_repeat", "must be an integer >= 1")
        if not is_number(self.near_obstacle_ahead) or self.near_obstacle_ahead < 0:
            bad("near_obstacle_ahead", "must be a finite number of metres >= 0")
        if self.min_action_distance >= self.max_action_distance:
            bad("min_action_distance", f"must be < max_action_distance={self.max_action_distance}")
        if self.log not in LOGGERS:
            bad("log", f"must be one of {LOGGERS}")

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> "TrainConfig":
        """The training half of a preset: "paper" (FlowNav, one H100), "small" (a CPU or a small
        GPU), "tiny" (tests: a few steps on a few synthetic trajectories)."""
        presets = {
            "paper": dict(warmup_epochs=4.0),  # upstream flownav.yaml's warmup
            "small": dict(batch_size=64, epochs=10, warmup_epochs=0.5, num_workers=2, eval_samples=256,
                          thread_probe_every=500),
            "tiny": dict(batch_size=4, epochs=2, warmup_steps=2, eval_samples=8, log_every=1,
                         num_workers=0),
        }
        if name not in presets:
            raise ValueError(f"unknown preset {name!r}; choose one of {sorted(presets)}")
        return cls.from_dict({**presets[name], **overrides}, source=f"preset {name!r}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], source: str = "config") -> "TrainConfig":
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - fields)
        if unknown:
            raise ValueError(f"{source}: unknown training key(s) {unknown}; TrainConfig has "
                             f"{sorted(fields)}")
        return cls(**dict(d))

    @classmethod
    def from_upstream(cls, keys: Mapping[str, Any], source: str = "upstream config"
                      ) -> tuple["TrainConfig", list[str]]:
        """Map the training keys of an upstream nomad.yaml / flownav.yaml (the second value of
        `weights.config_from_upstream`). Returns (config, keys ignored because they configure
        upstream logging, paths or features this trainer does not have). Keys that ask for
        something this trainer would silently do differently raise ValueError."""
        out: dict[str, Any] = {}
        ignored = []
        for key, value in keys.items():
            if key in ("batch_size", "epochs", "num_workers", "seed"):
                out[key] = value
            elif key in ("lr", "weight_decay"):
                try:
                    out[key] = float(value)
                except (TypeError, ValueError):
                    raise ValueError(f"{source}: {key}={value!r} is not a number") from None
            elif key == "optimizer":
                if str(value).lower() != "adamw":
                    raise ValueError(f"{source}: optimizer={value!r}; only 'adamw' is implemented")
            elif key == "scheduler":
                if value != "cosine":
                    raise ValueError(f"{source}: scheduler={value!r} is not implemented; "
                                     f"choose one of {SCHEDULERS} (--scheduler)")
                out["scheduler"] = "cosine"
            elif key in ("clipping", "max_norm"):
                if keys.get("clipping"):
                    out["grad_clip"] = _upstream_float(keys, "max_norm", 1.0, source)
            elif key in ("warmup", "warmup_epochs"):
                out["warmup_epochs"] = _upstream_float(keys, "warmup_epochs", 0, source) if keys.get("warmup") else 0.0
            elif key in ("distance", "action"):
                names = (("min_dist_cat", "max_dist_cat") if key == "distance"
                         else ("min_action_distance", "max_action_distance"))
                if not isinstance(value, Mapping) or set(value) - {"min_dist_cat", "max_dist_cat"}:
                    raise ValueError(f"{source}: {key} must map min_dist_cat / max_dist_cat, got {value!r}")
                out.update({n: value[k] for n, k in zip(names, ("min_dist_cat", "max_dist_cat")) if k in value})
            elif key == "train" and value is not True:
                raise ValueError(f"{source}: train={value!r}; use `evaluate` to evaluate a checkpoint")
            elif key == "learn_angle" and value:
                raise ValueError(f"{source}: learn_angle=True is not supported (actions are (x, y))")
            elif key == "load_run":
                raise ValueError(f"{source}: load_run={value!r} is not supported; continue a run of "
                                 "this trainer with --resume")
            elif key in UPSTREAM_TRAINING_KEYS:
                ignored.append(key)
            else:
                raise ValueError(f"{source}: unknown training key {key!r}")
        try:
            return cls(**out), sorted(ignored)
        except ValueError as e:
            raise ValueError(f"{source}: {e}") from None


def _upstream_float(keys: Mapping[str, Any], key: str, default: float, source: str) -> float:
    try:
        return float(keys.get(key, default))
    except (TypeError, ValueError):
        raise ValueError(f"{source}: {key}={keys[key]!r} is not a number") from None


def _yaml_loader() -> type:
    """A SafeLoader that also reads 1e-4 as a float (YAML 1.1 needs 1.0e-4; upstream writes
    `lr: 1e-4`, which plain yaml.safe_load returns as a string)."""
    import yaml

    class Loader(yaml.SafeLoader):
        pass

    Loader.add_implicit_resolver(
        "tag:yaml.org,2002:float",
        re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
        list("-+0123456789"),
    )
    return Loader


def read_yaml(path: Path) -> dict[str, Any]:
    """A YAML mapping from `path`; errors name the file."""
    import yaml

    try:
        d = yaml.load(path.read_text(), Loader=_yaml_loader())
    except yaml.YAMLError as e:
        raise TrainError(f"{path}: invalid YAML ({cli.one_line(e)})") from None
    except UnicodeDecodeError as e:
        raise TrainError(f"{path}: not a UTF-8 text file ({e.reason} at byte {e.start})") from None
    if not isinstance(d, dict) or not d:
        raise TrainError(f"{path}: expected a mapping of config keys, got {type(d).__name__}")
    return d


def load_run_config(spec: str | os.PathLike) -> tuple[FlowNavConfig, TrainConfig]:
    """A preset name, our YAML (preset / model / training) or an upstream nomad.yaml ->
    (model config, training config). Errors name the file and the key."""
    if str(spec) in PRESETS:
        return FlowNavConfig.preset(str(spec)), TrainConfig.preset(str(spec))
    path = Path(spec)
    if not path.is_file():
        raise TrainError(f"--config {str(spec)!r}: neither a preset {PRESETS} nor an existing file")
    d = read_yaml(path)
    try:
        if set(d) <= {"preset", "model", "training"}:
            return _load_own_config(d, path)
        if "preset" in d or isinstance(d.get("model"), Mapping) or isinstance(d.get("training"), Mapping):
            unknown = sorted(set(d) - {"preset", "model", "training"})
            raise ValueError(f"unknown top-level key(s) {unknown}: our config has preset, model and "
                             "training (model and training keys go inside those sections)")
        model, training_keys = config_from_upstream(d, source=str(path))
        training, ignored = TrainConfig.from_upstream(training_keys, source=str(path))
    except (ValueError, TypeError) as e:
        raise TrainError(str(e) if str(path) in str(e) else f"{path}: {e}") from None
    if ignored:
        print(f"train: {path}: ignoring upstream keys {ignored} (paths, logging and features of the "
              "upstream trainer; data come from --data)", file=sys.stderr)
    return model, training


def _load_own_config(d: Mapping[str, Any], path: Path) -> tuple[FlowNavConfig, TrainConfig]:
    for section in ("model", "training"):
        if not isinstance(d.get(section) or {}, Mapping):
            raise ValueError(f"section {section!r} must be a mapping, got {d[section]!r}")
    model, training = dict(d.get("model") or {}), dict(d.get("training") or {})
    preset = d.get("preset")
    if preset is None:
        return FlowNavConfig.from_dict(model, source=str(path)), TrainConfig.from_dict(training, str(path))
    if preset not in PRESETS:
        raise ValueError(f"preset={preset!r}: choose one of {PRESETS}")
    return FlowNavConfig.preset(preset, **model), TrainConfig.preset(preset, **training)


def save_run_config(path: Path, model: FlowNavConfig, training: TrainConfig) -> None:
    """RUN_DIR/config.yaml: both sections in full, loadable with `load_run_config`."""
    import yaml

    text = yaml.safe_dump({"model": model.to_dict(), "training": training.to_dict()}, sort_keys=False)
    write_text_atomic(path, "# flownav-minimal run config (python -m flownav_minimal train)\n" + text)


# ---------------------------------------------------------------------------------------------
# 2. Learning-rate schedules: one step per optimisation step
# ---------------------------------------------------------------------------------------------


def lr_factor(scheduler: str, step: int, total_steps: int, warmup_steps: int) -> float:
    """lr(step) / lr for the LambdaLR schedules; `step` = 0 .. total_steps-1 is the index of the
    optimisation step the rate is used for, W = warmup_steps, N = total_steps:

        warmup       step < W:  (step + 1) / W                     (linear, reaches 1 at W - 1)
        then p = (step - W) / (N - W) in [0, 1):
        cosine       0.5 (1 + cos(pi p))                           1 -> 0, cosine with warmup
        half_cosine  0.75 + 0.25 cos(pi p)                         1 -> 1/2: the same half period
                                                                   of a cosine, decaying only to
                                                                   half the peak rate
        constant     1

    The paper reports cosine-with-warmup unstable for CFM, and half-cosine with warmup or 1cycle
    stable; "half-cosine" is not defined there and this is our reading. onecycle is torch's
    OneCycleLR (see `make_scheduler`).
    """
    if step < warmup_steps:
        return (step + 1) / warmup_steps
    p = (step - warmup_steps) / max(1, total_steps - warmup_steps)
    if scheduler == "cosine":
        return 0.5 * (1 + math.cos(math.pi * p))
    if scheduler == "half_cosine":
        return 0.75 + 0.25 * math.cos(math.pi * p)
    if scheduler == "constant":
        return 1.0
    raise ValueError(f"lr_factor: unknown scheduler {scheduler!r}")


def warmup_length(config: TrainConfig, steps_per_epoch: int) -> int:
    """Warmup in optimisation steps: warmup_steps, or round(warmup_epochs x steps_per_epoch)."""
    return config.warmup_steps or round(config.warmup_epochs * steps_per_epoch)


def make_scheduler(optimizer: torch.optim.Optimizer, config: TrainConfig, total_steps: int,
                   warmup_steps: int) -> torch.optim.lr_scheduler.LRScheduler:
    """The schedule, to be stepped exactly once after every optimizer.step().

    onecycle: torch.optim.lr_scheduler.OneCycleLR with max_lr = lr over total_steps, the rise
    lasting the warmup (30 % of the run when no warmup is set), cosine annealing, lr/25 at the
    start and lr/25/1e4 at the end, and AdamW's beta1 cycled 0.95 -> 0.85 -> 0.95 (torch's
    defaults, Smith & Topin 2019). The others are `lr_factor` through LambdaLR, times
    distance_warmup_lr / lr over the distance warm-up's steps.
    """
    if warmup_steps >= total_steps:
        raise ValueError(f"warmup of {warmup_steps} steps is not shorter than the run "
                         f"({total_steps} steps)")
    if config.scheduler == "onecycle":
        if warmup_steps == 1:
            raise ValueError("onecycle needs a warmup of 0 (30 % of the run) or at least 2 steps: its "
                             "rise runs from step 0 to step warmup - 1")
        return torch.optim.lr_scheduler.OneCycleLR(
            optimizer, max_lr=config.lr, total_steps=total_steps,
            pct_start=warmup_steps / total_steps if warmup_steps else 0.3, anneal_strategy="cos")
    warmup_scale = (config.distance_warmup_lr or config.lr) / config.lr  # the distance warm-up's steps
    return torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda step: lr_factor(config.scheduler, step, total_steps, warmup_steps)
        * (warmup_scale if step < config.distance_warmup_steps else 1.0))


# ---------------------------------------------------------------------------------------------
# 3. EMA of the weights
# ---------------------------------------------------------------------------------------------


class EMA:
    """Exponential moving average of the trainable weights, as NoMaD's (power 0.75):

        decay_n = min(max_decay, 1 - (1 + n)^-power),   n = 0, 1, 2, ... the number of updates so far
        shadow <- decay_n shadow + (1 - decay_n) weights

    so the first update (decay 0) copies the weights, and the average forgets its start quickly
    (decay 0.41, 0.56, 0.65, ... 0.99 after about 460 updates). Only parameters that require
    gradients are averaged; frozen ones (the depth encoder h) are stored once, in the model.
    The floating-point buffers that a checkpoint stores (the running estimates of
    `RunningStandardize`) are averaged the same way, as timm's ModelEma does for BatchNorm
    statistics: estimates that describe the raw weights' features mis-scale the averaged
    weights' (measured: held-out distance R^2 -0.96 against 0.21 raw, 1,500 steps into a run).
    `shadow` is keyed like model.state_dict(), so weights.load_flownav(weights="ema") loads it.
    """

    def __init__(self, model: nn.Module, power: float = 0.75, max_decay: float = 0.9999):
        self.power, self.max_decay = power, max_decay
        self.params = {name: p for name, p in model.named_parameters() if p.requires_grad}
        stored = model.state_dict(keep_vars=True)
        self.buffers = {name: b for name, b in model.named_buffers()
                        if name in stored and b.is_floating_point()}
        self.shadow = {name: t.detach().clone() for name, t in {**self.params, **self.buffers}.items()}
        self.updates = 0

    def decay(self) -> float:
        """The decay of the next update."""
        return min(self.max_decay, 1.0 - (1.0 + self.updates) ** -self.power)

    @torch.no_grad()
    def update(self) -> None:
        d = self.decay()
        for name, t in {**self.params, **self.buffers}.items():
            self.shadow[name].mul_(d).add_(t.detach(), alpha=1.0 - d)
        self.updates += 1

    def load(self, shadow: Mapping[str, Tensor], updates: int, source: str) -> None:
        """A checkpoint's EMA. One written before buffers were averaged has parameters only:
        its buffers' averages start from the model's buffers."""
        missing = sorted(set(self.params) - set(shadow))
        extra = sorted(set(shadow) - set(self.shadow))
        if missing or extra:
            raise ValueError(f"{source}: EMA weights do not match the trainable parameters "
                             f"(missing {missing[:5]}, unexpected {extra[:5]})")
        for name, value in shadow.items():
            self.shadow[name].copy_(value)
        for name in set(self.buffers) - set(shadow):
            self.shadow[name].copy_(self.buffers[name])
        self.updates = updates

    @contextlib.contextmanager
    def applied(self) -> Iterator[None]:
        """Within the block the model holds the EMA weights (and buffers); afterwards its own
        again, exactly."""
        live = {**self.params, **self.buffers}
        backup = {name: t.detach().clone() for name, t in live.items()}
        with torch.no_grad():
            for name, t in live.items():
                t.copy_(self.shadow[name])
        try:
            yield
        finally:
            with torch.no_grad():
                for name, t in live.items():
                    t.copy_(backup[name])


# ---------------------------------------------------------------------------------------------
# 4. Training state <-> tensors + JSON (no pickle in checkpoints)
# ---------------------------------------------------------------------------------------------


def pack_state(obj: Any, prefix: str, tensors: dict[str, Tensor]) -> Any:
    """Split a nested state (optimizer.state_dict(), RNG states) into tensors and JSON.

    Tensors go into `tensors` under "prefix.path.to.it" and leave {"__tensor__": key} behind;
    numpy arrays likewise ({"__ndarray__": key, "dtype": ...}); tuples become {"__tuple__": [...]}
    and dicts with non-string keys {"__items__": [[k, v], ...]}, so `unpack_state` gives back the
    same types, int keys and tuples included.
    """
    if isinstance(obj, Tensor):
        tensors[prefix] = obj.detach().cpu().clone()
        return {"__tensor__": prefix}
    if isinstance(obj, np.ndarray):
        tensors[prefix] = torch.from_numpy(obj.astype(np.int64) if obj.dtype == np.uint32 else obj.copy())
        return {"__ndarray__": prefix, "dtype": str(obj.dtype)}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, tuple):
        return {"__tuple__": [pack_state(v, f"{prefix}.{i}", tensors) for i, v in enumerate(obj)]}
    if isinstance(obj, list):
        return [pack_state(v, f"{prefix}.{i}", tensors) for i, v in enumerate(obj)]
    if isinstance(obj, Mapping):
        if all(isinstance(k, str) for k in obj):
            return {k: pack_state(v, f"{prefix}.{k}", tensors) for k, v in obj.items()}
        return {"__items__": [[k, pack_state(v, f"{prefix}.{k}", tensors)] for k, v in obj.items()]}
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise TypeError(f"pack_state: cannot store {type(obj).__name__} at {prefix!r}")


def unpack_state(obj: Any, tensors: Mapping[str, Tensor]) -> Any:
    """Inverse of `pack_state`."""
    if isinstance(obj, list):
        return [unpack_state(v, tensors) for v in obj]
    if not isinstance(obj, dict):
        return obj
    if "__tensor__" in obj:
        return tensors[obj["__tensor__"]].clone()
    if "__ndarray__" in obj:
        return tensors[obj["__ndarray__"]].numpy().astype(obj["dtype"])
    if "__tuple__" in obj:
        return tuple(unpack_state(v, tensors) for v in obj["__tuple__"])
    if "__items__" in obj:
        return {k: unpack_state(v, tensors) for k, v in obj["__items__"]}
    return {k: unpack_state(v, tensors) for k, v in obj.items()}


def rng_states() -> dict[str, Any]:
    """The process-wide generators: torch CPU, every CUDA device, numpy, Python's random."""
    return {"torch": torch.get_rng_state(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
            "numpy": np.random.get_state(), "python": random.getstate()}


def set_rng_states(state: Mapping[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    if state["cuda"] and torch.cuda.is_available() and len(state["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(state["cuda"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


def derived_seed(*parts: Any) -> int:
    """A 63-bit seed from its parts, e.g. derived_seed(seed, "step", step, rank)."""
    digest = hashlib.sha256("/".join(map(str, parts)).encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1


def read_checkpoint(path: str | os.PathLike) -> Checkpoint:
    """`load_checkpoint`, with every way a file can be damaged (a truncated file, a header
    whose JSON or config is wrong) reported as a TrainError that names the file."""
    try:
        return load_checkpoint(path)
    except (ValueError, KeyError, TypeError, OSError) as e:
        message = cli.checkpoint_problem(e)
        raise TrainError(message if str(path) in message else f"checkpoint {path}: {message}") from None


class RunLock:
    """RUN_DIR/train.lock: one training process per run folder.

    The file holds the pid of the process training in the folder, and that process holds an
    advisory lock on it (fcntl.flock) for as long as it runs. The kernel drops the lock when the
    process ends, however it ends (SIGKILL included), so a lock file whose lock nobody holds is
    stale, left by a process that ended, and `acquire` takes it over. Without fcntl, a lock file
    whose pid is not a running process counts as stale.
    """

    def __init__(self, run_dir: Path):
        self.path = Path(run_dir) / LOCK_NAME
        self.stale_pid: int | None = None  # the pid a taken-over lock file named
        self._file: Any = None

    def acquire(self) -> "RunLock":
        """Hold the lock, or raise TrainError naming the process that holds it."""
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            while self._file is None:
                f = self.path.open("a+")
                if not self._lock(f):
                    owner = self._pid(f)
                    f.close()
                    raise TrainError(f"{self.path.parent} is in use: process {owner} is training there "
                                     f"(it holds {self.path}); wait for it to end or stop it, or "
                                     "choose another --out")
                try:  # the owner may have removed the file between our open and lock: retry
                    current = os.stat(self.path).st_ino == os.fstat(f.fileno()).st_ino
                except FileNotFoundError:
                    current = False
                if current:
                    self._file = f
                else:
                    f.close()
            previous = self._pid(self._file)
            self._file.seek(0)
            self._file.truncate()
            self._file.write(f"{os.getpid()}\n")
            self._file.flush()
        except OSError as e:
            raise TrainError(f"--out {self.path.parent}: cannot write {self.path.name} there "
                             f"({e.strerror or e})") from None
        self.stale_pid = previous if previous not in (None, os.getpid()) else None
        return self

    def _lock(self, f: Any) -> bool:
        if fcntl is None:
            pid = self._pid(f)
            return pid is None or pid == os.getpid() or not _process_alive(pid)
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return False
        return True

    @staticmethod
    def _pid(f: Any) -> int | None:
        f.seek(0)
        text = f.read().strip()
        return int(text) if text.isdigit() else None

    def release(self) -> None:
        """Remove the file, then drop the lock (a process that opened it meanwhile retries)."""
        if self._file is None:
            return
        try:
            self.path.unlink(missing_ok=True)
        finally:
            self._file.close()
            self._file = None

    def __del__(self) -> None:
        self.release()


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


# ---------------------------------------------------------------------------------------------
# 5. Data order: sharded across processes, resumable mid-epoch
# ---------------------------------------------------------------------------------------------


class ShardedEpochSampler(torch.utils.data.Sampler):
    """Sample indices of one process for one epoch, from a given batch on.

    Epoch e is the permutation of range(num_samples) drawn from (seed, e). Global batch b is
    perm[b B : (b + 1) B] (B = batch_size, the global batch); process r of W takes the r-th
    contiguous B / W of it. The incomplete last batch is dropped, so every step sees B samples.
    This is what DistributedSampler does, except that it can start in the middle of an epoch
    (resume) and the samples of a global batch do not depend on W.
    """

    def __init__(self, num_samples: int, batch_size: int, seed: int, rank: int = 0, world_size: int = 1):
        if batch_size % world_size:
            raise ValueError(f"batch_size={batch_size} is not divisible by the {world_size} processes")
        self.num_samples, self.batch_size, self.seed = num_samples, batch_size, seed
        self.rank, self.world_size = rank, world_size
        self.steps_per_epoch = num_samples // batch_size
        self.epoch, self.start_batch = 0, 0

    @property
    def local_batch_size(self) -> int:
        return self.batch_size // self.world_size

    def set_epoch(self, epoch: int, start_batch: int = 0) -> None:
        self.epoch, self.start_batch = epoch, start_batch

    def __iter__(self) -> Iterator[int]:
        g = torch.Generator().manual_seed(derived_seed(self.seed, "epoch", self.epoch))
        perm = torch.randperm(self.num_samples, generator=g)
        b_local = self.local_batch_size
        for b in range(self.start_batch, self.steps_per_epoch):
            start = b * self.batch_size + self.rank * b_local
            yield from perm[start:start + b_local].tolist()

    def __len__(self) -> int:
        return (self.steps_per_epoch - self.start_batch) * self.local_batch_size


# what FlowNav.loss reads (the last two only with the auxiliary f_p)
BATCH_KEYS = ("obs", "goal", "actions", "distance", "action_mask", "negative", "goal_pose")


def _ignore_sigint(worker_id: int) -> None:
    """DataLoader workers leave Ctrl-C to the training process, which saves and stops them."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def to_device(batch: Mapping[str, Tensor], device: torch.device) -> dict[str, Tensor]:
    return {k: batch[k].to(device, non_blocking=True) for k in BATCH_KEYS if k in batch}


# ---------------------------------------------------------------------------------------------
# 6. One optimisation step
# ---------------------------------------------------------------------------------------------


class LossForward(nn.Module):
    """FlowNav.loss as a forward(), because DistributedDataParallel synchronises gradients only
    for what runs through forward. batch -> (loss, action_loss, dist_loss, pose_loss), scalars."""

    def __init__(self, model: FlowNav):
        super().__init__()
        self.model = model

    def forward(self, batch: Mapping[str, Tensor], warmup: bool = False) -> tuple[Tensor, ...]:
        losses = self.model.goal_distance_loss(batch) if warmup else self.model.loss(batch)
        return losses.loss, losses.action_loss, losses.dist_loss, losses.pose_loss


def optimisation_step(forward: nn.Module, batch: Mapping[str, Tensor], optimizer: torch.optim.Optimizer,
                      scheduler: torch.optim.lr_scheduler.LRScheduler, ema: EMA,
                      grad_clip: float | None, warmup: bool = False) -> tuple[Tensor, ...]:
    """Forward, backward, optional clipping, AdamW, one schedule step, one EMA update.
    Returns the detached parts (loss, action_loss, dist_loss, ...) of the batch, as `forward`
    gives them. warmup: a step of the distance warm-up stage (`LossForward`).

    Raises NonFiniteError, before anything is updated, when the loss or the global gradient
    L2 norm is inf or nan (under DDP the gradients are already averaged, so every process
    sees the same norm and stops at the same step)."""
    parts = forward(batch, warmup=warmup) if warmup else forward(batch)
    loss, action_loss, dist_loss = parts[:3]
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    grads = [p.grad for p in ema.params.values() if p.grad is not None]
    if grad_clip is not None:  # returns the norm before clipping
        norm = torch.nn.utils.clip_grad_norm_(ema.params.values(), grad_clip)
    else:
        norm = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads])) \
            if grads else torch.zeros(())
    if not bool(torch.isfinite(loss) & torch.isfinite(norm)):
        raise NonFiniteError(f"loss {loss.item():.4g} (action {action_loss.item():.4g}, distance "
                             f"{dist_loss.item():.4g}), gradient norm {norm.item():.4g}")
    optimizer.step()
    scheduler.step()
    ema.update()
    return tuple(part.detach() for part in parts)


# ---------------------------------------------------------------------------------------------
# 7. The trainer
# ---------------------------------------------------------------------------------------------


@dataclass
class Distributed:
    """Where this process runs: rank r of world_size, on device."""

    rank: int
    world_size: int
    device: torch.device

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.world_size > 1:
            torch.distributed.barrier()


def setup_distributed(device: str) -> Distributed:
    """Single process, or torchrun's environment: NCCL on GPUs, gloo on CPU."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    dev = torch.device(device)
    if dev.type == "cuda" and world_size > 1:
        dev = torch.device("cuda", local_rank)
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    if world_size > 1:
        torch.distributed.init_process_group("nccl" if dev.type == "cuda" else "gloo")
        return Distributed(torch.distributed.get_rank(), world_size, dev)
    return Distributed(0, 1, dev)


def plot_losses(metrics: Path, out_png: Path) -> None:
    """Training loss (and action loss) per step and evaluation loss, log scale, from metrics.jsonl."""
    from matplotlib.figure import Figure  # no pyplot: a notebook's own figures keep its backend

    train, evals = read_metrics(metrics, "train"), read_metrics(metrics, "eval")
    fig = Figure(figsize=(7, 4))
    ax = fig.subplots()
    if train:
        ax.plot([r["step"] for r in train], [r["loss"] for r in train], lw=0.8, label="train loss")
        joint = [r for r in train if r.get("stage") != "distance warm-up"]  # no action loss before
        ax.plot([r["step"] for r in joint], [r["action_loss"] for r in joint], lw=0.8, alpha=0.6,
                label="train action loss")
        warm = [r["step"] for r in train if r.get("stage") == "distance warm-up"]
        if warm:
            ax.axvspan(0, max(warm), color="0.5", alpha=0.15, label="distance warm-up (L_dist only)")
    if evals:
        ax.plot([r["step"] for r in evals], [r["loss"] for r in evals], "o-", label="test loss (EMA)")
    ax.set(xlabel="optimisation step", ylabel="loss", yscale="log")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    tmp = out_png.with_name(f".{out_png.name}.tmp.png")
    fig.savefig(tmp, dpi=100)
    os.replace(tmp, out_png)


class _StopSignals:
    """Within the block, SIGINT and SIGTERM only set a flag: the loop finishes its step, saves
    and stops. The first signal puts back the handler that was there before, so a second acts
    at once (Ctrl-C twice: KeyboardInterrupt; SIGTERM twice: the process ends). Outside the
    main thread (no signal handlers there) the block does nothing."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.signum = 0
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> "_StopSignals":
        if threading.current_thread() is threading.main_thread():
            for signum in self.SIGNALS:
                self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def _handle(self, signum: int, frame: Any) -> None:
        self.signum = self.signum or signum
        signal.signal(signum, self._previous.get(signum, signal.SIG_DFL))
        print(f"\ntrain: {signal.Signals(signum).name}: saving at the end of this step "
              "(again to stop at once)", file=sys.stderr, flush=True)

    def __exit__(self, *exc: Any) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)

    def received(self, dist: "Distributed") -> int:
        """The signal any process received (0: none); under DDP every process agrees."""
        if dist.world_size == 1:
            return self.signum
        flag = torch.tensor([self.signum], device=dist.device)
        torch.distributed.all_reduce(flag, op=torch.distributed.ReduceOp.MAX)
        return int(flag.item())


def _slow_step_pause() -> None:
    """Test hook: with FLOWNAV_TEST_SLOW_STEP=seconds, pause after each optimisation step, so
    that a test can send a signal in the middle of an epoch."""
    seconds = float(os.environ.get(SLOW_STEP_ENV, "0") or 0)
    if seconds > 0:
        time.sleep(seconds)


def _slow_save_pause() -> None:
    """Test hook: with FLOWNAV_TEST_SLOW_SAVE=seconds, pause between writing a checkpoint and
    naming it in `latest`, so a test can kill the process there."""
    seconds = float(os.environ.get(SLOW_SAVE_ENV, "0") or 0)
    if seconds > 0:
        time.sleep(seconds)


class Trainer:
    """Everything one training process holds. `run()` trains to the end or to max_steps.

    Rank 0 logs, evaluates and saves; the other ranks wait for it at barriers. Rank 0 holds the
    run folder's lock from construction until `run()` returns or `close()` is called.
    """

    def __init__(self, model_config: FlowNavConfig, config: TrainConfig, data: str, run_dir: Path,
                 dist: Distributed, resume: bool = False, max_steps: int | None = None,
                 init: Path | None = None, init_goal: Path | None = None, new_depth: bool = False):
        model_config = with_data_spacing(model_config, data)  # what the data's frames need
        self.model_config, self.config, self.dist = model_config, config, dist
        self.data, self.run_dir, self.max_steps = data, run_dir, max_steps
        self.ckpt_dir = run_dir / CHECKPOINT_DIR
        self.log: MetricsLog | None = None
        self.lock = _rank0_first(lambda: RunLock(run_dir).acquire() if dist.main else None, dist)
        if self.lock is not None and self.lock.stale_pid is not None:
            print(f"train: {self.lock.path}: took over the lock of process {self.lock.stale_pid}, "
                  "which has ended", file=sys.stderr)
        try:
            if init is not None and init_goal is not None:
                raise TrainError("--init and --init-goal: choose one (--init loads every module)")
            self._setup(resume, init, init_goal, new_depth)
        except BaseException:
            self.close()
            raise

    def _setup(self, resume: bool, init: Path | None, init_goal: Path | None, new_depth: bool) -> None:
        model_config, config, dist, data, run_dir = (self.model_config, self.config, self.dist,
                                                      self.data, self.run_dir)
        resume_from = self._check_run_dir(resume)
        self.log = MetricsLog(run_dir, config.log, {"model": model_config.to_dict(),
                                                    "training": config.to_dict()}) if dist.main else None
        self.train_set, self.test_set = self._datasets()
        self.sampler = ShardedEpochSampler(len(self.train_set), config.batch_size, config.seed,
                                           dist.rank, dist.world_size)
        self.steps_per_epoch = self.sampler.steps_per_epoch
        if self.steps_per_epoch == 0:
            raise TrainError(f"{data}: the train split has {len(self.train_set)} samples, fewer than "
                             f"one batch (batch_size={config.batch_size})")
        self.total_steps = config.steps or config.epochs * self.steps_per_epoch
        self.warmup = warmup_length(config, self.steps_per_epoch)

        self.threads = compute_threads(config.threads, dist)
        self.thread_chooser: ThreadChooser | None = None
        if dist.device.type == "cpu":
            torch.set_num_threads(self.threads)
            candidates = thread_candidates(config.threads, dist)
            if config.thread_probe_every and len(candidates) > 1:
                self.thread_chooser = ThreadChooser(candidates, config.thread_probe_every)
        torch.manual_seed(config.seed)  # the same initial weights in every process and run
        np.random.seed(derived_seed(config.seed, "numpy") % 2**32)  # for code outside our draws
        random.seed(derived_seed(config.seed, "python"))
        # A new run reads h from depth_source; resuming or fine-tuning loads h from a checkpoint,
        # except a fine-tune given a new depth source (new_depth): h from there, the rest from init.
        new_depth = new_depth and init is not None and resume_from is None and model_config.use_depth
        fresh = resume_from is None and init is None
        try:
            self.model = build(model_config) if fresh or new_depth else FlowNav(model_config)
        except (ValueError, OSError, pickle.UnpicklingError) as e:
            raise TrainError(_depth_source_error(model_config.depth_source, e)) from None
        if init is not None and resume_from is None:  # fine-tuning: start from another run's weights
            self.model = _initialised(self.model, init, keep=DEPTH_BACKBONE if new_depth else None)
            if new_depth and dist.main:
                print(f"train: --init {init} with --depth-source {model_config.depth_source}: h from "
                      "the depth source, every other module from the checkpoint", file=sys.stderr)
        if init_goal is not None and resume_from is None:  # g, f_d and f_p from another run
            self.model = _initialised(self.model, init_goal, GOAL_MODULES)
        self.model = self.model.to(dist.device).train()
        self.ema = EMA(self.model, config.ema_power, config.ema_max_decay)
        self.optimizer = torch.optim.AdamW(list(self.ema.params.values()), lr=config.lr,
                                           weight_decay=config.weight_decay)
        try:
            self.scheduler = make_scheduler(self.optimizer, config, self.total_steps, self.warmup)
        except ValueError as e:
            length = (f"steps={config.steps}" if config.steps
                      else f"{self.steps_per_epoch} steps per epoch x {config.epochs} epochs")
            raise TrainError(f"{e} ({length})") from None
        self.forward: nn.Module = LossForward(self.model)
        if dist.world_size > 1:
            # Rows with a masked goal skip the goal encoder, so some batches leave it unused.
            self.forward = nn.parallel.DistributedDataParallel(
                self.forward, device_ids=[dist.device.index] if dist.device.type == "cuda" else None,
                find_unused_parameters=True)
        self.step = 0
        # Wall seconds spent reaching self.step, over every session that trained this run
        # (None when resumed from a checkpoint that did not record them): the checkpoints'
        # "train_seconds", which `reproduce` reports.
        self.seconds_before: float | None = 0.0
        self.session_start = time.perf_counter()
        if resume_from is not None:
            self._restore(resume_from)
        if dist.main:
            self.log.truncate(self.step)
            save_run_config(run_dir / CONFIG_FILE, model_config, config)
            if resume_from is not None:
                print(f"train: resumed from {resume_from} at step {self.step}", file=sys.stderr)

    def close(self) -> None:
        """Let go of the run folder (its lock) and the loggers; `run()` ends with this."""
        if self.log is not None:
            self.log.close()
            self.log = None
        if self.lock is not None:
            self.lock.release()
            self.lock = None

    # -- setup ------------------------------------------------------------------------------
    def _check_run_dir(self, resume: bool) -> Path | None:
        """Create the folders; return the checkpoint to resume from (None: start at step 0)."""
        latest = latest_checkpoint(self.run_dir)
        if latest is not None and not resume:
            raise TrainError(f"{self.run_dir} already holds checkpoints ({latest}); pass --resume "
                             "to continue that run, or choose another --out")
        self.dist.barrier()  # every rank has read `latest` before rank 0 may change the folder
        if self.dist.main:
            prepare_checkpoints(self.run_dir)
        if resume and latest is None and self.dist.main:
            print(f"train: --resume: no checkpoint in {self.ckpt_dir} yet; starting at step 0",
                  file=sys.stderr)
        return latest

    def _datasets(self) -> tuple[GNMDataset, GNMDataset | None]:
        """(train, test or None) GNMDatasets. Rank 0 builds the frame caches, then the others
        load them; a failure on rank 0 stops every rank."""
        def build() -> tuple[GNMDataset, GNMDataset | None]:
            try:
                specs = load_data_config(self.data)
            except (ValueError, OSError) as e:
                raise TrainError(str(e) if str(self.data) in str(e) else f"--data {self.data}: {e}") from None
            if not specs["train"]:
                raise TrainError(f"--data {self.data}: no train split")
            c = self.model_config
            for spec in specs["train"] + specs["test"]:
                if spec.waypoint_spacing != c.context_spacing:
                    raise TrainError(f"--data {self.data}: dataset {spec.name!r} has waypoint_spacing "
                                     f"{spec.waypoint_spacing}, but the model's context_spacing is "
                                     f"{c.context_spacing}; the robot would feed frames at another "
                                     "spacing than the model was trained on (set model.context_spacing)")
                stats = (tuple(spec.action_stats.min), tuple(spec.action_stats.max))
                if stats != (c.action_min, c.action_max):
                    raise TrainError(f"--data {self.data}: dataset {spec.name!r} has action_stats "
                                     f"min {stats[0]} max {stats[1]}, but the model normalises with "
                                     f"action_min {c.action_min} action_max {c.action_max}; set those "
                                     "in the model config")
            t = self.config
            kw = dict(context_size=c.context_size, len_traj_pred=c.len_traj_pred, image_size=c.image_size,
                      min_dist_cat=t.min_dist_cat, max_dist_cat=t.max_dist_cat,
                      min_action_distance=t.min_action_distance, max_action_distance=t.max_action_distance,
                      supervise_perturbations=t.supervise_perturbations)
            try:
                train = GNMDataset(specs["train"], seed=t.seed, flip_prob=t.flip_prob,
                                   near_obstacle_repeat=t.near_obstacle_repeat,
                                   near_obstacle_ahead=t.near_obstacle_ahead, **kw)
                test = GNMDataset(specs["test"], seed=t.seed + 1, **kw) if specs["test"] else None
            except (ValueError, OSError) as e:
                raise TrainError(f"--data {self.data}: {e}") from None
            return train, test

        return _rank0_first(build, self.dist)

    # -- checkpoints ------------------------------------------------------------------------
    def _restore(self, path: Path) -> None:
        ckpt = read_checkpoint(path)  # on the CPU: RNG states must stay there
        meta = ckpt.meta
        if ckpt.config != self.model_config:
            raise TrainError(f"{path}: its model config differs from this run's config.yaml")
        missing = [k for k in ("step", "ema_updates", "optimizer", "scheduler", "rng") if k not in meta]
        if missing:
            raise TrainError(f"{path}: not a training checkpoint (its header has no {missing}); "
                             "fine-tune from it with --init in a new run folder")
        if meta.get("train_samples") != len(self.train_set):
            raise TrainError(f"{path}: the run started with {meta.get('train_samples')} training "
                             f"samples, --data {self.data} now gives {len(self.train_set)}; the data "
                             "order would differ")
        if meta.get("world_size") != self.dist.world_size and self.dist.main:
            print(f"train: {path} was written by {meta.get('world_size')} processes, resuming with "
                  f"{self.dist.world_size}: the result will not match an uninterrupted run bit for bit",
                  file=sys.stderr)
        try:  # tensors of another shape than the header's config says are named, not loaded
            _load_exact(self.model, ckpt.model, str(path))
            self.ema.load(ckpt.ema, meta["ema_updates"], str(path))
            self.optimizer.load_state_dict(unpack_state(meta["optimizer"], ckpt.extra))
            self.scheduler.load_state_dict(unpack_state(meta["scheduler"], ckpt.extra))
            set_rng_states(unpack_state(meta["rng"], ckpt.extra))
        except (ValueError, KeyError, TypeError, RuntimeError) as e:
            message = cli.one_line(e)
            raise TrainError(message if str(path) in message else f"{path}: {message}") from None
        self.step = meta["step"]
        self.seconds_before = meta.get("train_seconds")

    def save(self) -> Path:
        """Rank 0: write checkpoints/step_XXXXXXX.safetensors, then point `latest` at it."""
        extra: dict[str, Tensor] = {}
        epoch, batch = divmod(self.step, self.steps_per_epoch)
        meta = {
            "step": self.step, "epoch": epoch, "batch_in_epoch": batch,
            "steps_per_epoch": self.steps_per_epoch, "total_steps": self.total_steps,
            "train_samples": len(self.train_set), "world_size": self.dist.world_size,
            "ema_updates": self.ema.updates, "data": str(Path(self.data).resolve()),
            "train_config": self.config.to_dict(),
            "sampler": {"seed": self.config.seed, "epoch": epoch, "start_batch": batch,
                        "batch_size": self.config.batch_size},
            "optimizer": pack_state(self.optimizer.state_dict(), "optimizer", extra),
            "scheduler": pack_state(self.scheduler.state_dict(), "scheduler", extra),
            "rng": pack_state(rng_states(), "rng", extra),
            "train_seconds": None if self.seconds_before is None else
            round(self.seconds_before + time.perf_counter() - self.session_start, 1),
        }
        path = checkpoint_path(self.run_dir, self.step)
        save_checkpoint(path, self.model, ema=self.ema.shadow, extra=extra, meta=meta)
        _slow_save_pause()
        write_latest(path)
        return path

    # -- evaluation -------------------------------------------------------------------------
    @torch.no_grad()
    def evaluate(self) -> dict[str, float] | None:
        """Loss of the EMA weights on a fixed, seeded subset of the test split (same goal masks
        and noise every time, so evaluations are comparable). None without a test split. Until
        the distance warm-up stage is over, the loss is that stage's (`in_warmup`)."""
        n = min(self.config.eval_samples, len(self.test_set) if self.test_set is not None else 0)
        if n == 0:
            return None
        g = torch.Generator().manual_seed(derived_seed(self.config.seed, "eval subset"))
        subset = torch.randperm(len(self.test_set), generator=g)[:n].tolist()
        loader = torch.utils.data.DataLoader(torch.utils.data.Subset(self.test_set, subset),
                                             batch_size=self.sampler.local_batch_size)
        torch.manual_seed(derived_seed(self.config.seed, "eval draws"))
        sums = dict.fromkeys(self._loss_names(), 0.0)
        self.model.eval()
        with self.ema.applied():
            for batch in loader:
                batch = to_device(batch, self.dist.device)
                losses = self.model.goal_distance_loss(batch) if self.in_warmup() else self.model.loss(batch)
                for k in sums:
                    sums[k] += losses[k].item() * len(batch["obs"])
        self.model.train()
        return {k: v / n for k, v in sums.items()}

    def _loss_names(self) -> tuple[str, ...]:
        """The losses a record holds: pose_loss only for a model with f_p."""
        names = ("loss", "action_loss", "dist_loss")
        return names + ("pose_loss",) if self.model.pose_head is not None else names

    def in_warmup(self) -> bool:
        """Whether every step so far was a step of the distance warm-up stage."""
        return 0 < self.step <= self.config.distance_warmup_steps

    # -- the loop ---------------------------------------------------------------------------
    def epoch_loader(self, epoch: int, start_batch: int) -> torch.utils.data.DataLoader:
        self.sampler.set_epoch(epoch, start_batch)
        self.train_set.set_epoch(epoch)
        return torch.utils.data.DataLoader(
            self.train_set, batch_size=self.sampler.local_batch_size, sampler=self.sampler,
            num_workers=self.config.num_workers, pin_memory=self.dist.device.type == "cuda",
            worker_init_fn=_ignore_sigint if self.config.num_workers else None,
            generator=torch.Generator().manual_seed(derived_seed(self.config.seed, "workers", epoch)))

    def _due(self, every: int) -> bool:
        if every:
            return self.step % every == 0
        return self.step % self.steps_per_epoch == 0

    def run(self) -> None:
        """Train to the end (or max_steps), then let go of the run folder. Raises Interrupted
        after saving when SIGINT / SIGTERM arrived, NonFiniteError at a non-finite step."""
        try:
            with _StopSignals() as signals:
                self._run(signals)
        finally:
            self.close()

    def _run(self, signals: "_StopSignals") -> None:
        from tqdm import tqdm

        c, dist = self.config, self.dist
        stop = min(self.total_steps, self.max_steps) if self.max_steps else self.total_steps
        if dist.main:
            print(f"train: {len(self.train_set)} train / {len(self.test_set or [])} test samples, "
                  f"{self.steps_per_epoch} steps per epoch, {self.total_steps} steps in all, "
                  f"{dist.world_size} process(es) on {dist.device}; run dir {self.run_dir}", file=sys.stderr)
            self.log.write({"kind": "start", "step": self.step, "world_size": dist.world_size,
                            "threads": torch.get_num_threads(),
                            "weights_sha256": state_hash(self.model.state_dict())})
        bar = tqdm(total=stop, initial=self.step, unit="step", disable=not dist.main, dynamic_ncols=True)
        window_start, window_steps = time.perf_counter(), 0
        while self.step < stop:
            epoch, start_batch = divmod(self.step, self.steps_per_epoch)
            for batch in self.epoch_loader(epoch, start_batch):
                torch.manual_seed(derived_seed(c.seed, "step", self.step, dist.rank))
                lr = self.optimizer.param_groups[0]["lr"]
                warmup = self.step < c.distance_warmup_steps
                if self.step == c.distance_warmup_steps > 0:
                    # f_d read g's tokens until now and F's contexts from now on: its input
                    # standardisation starts its estimates again (a no-op without one).
                    self.model.dist_head.restart_statistics()
                    if self.model.pose_head is not None:
                        self.model.pose_head.restart_statistics()
                chooser = self.thread_chooser
                if chooser is not None:
                    torch.set_num_threads(chooser.threads_for(self.step, "warm-up" if warmup else "joint"))
                step_start = time.perf_counter()
                try:
                    losses = optimisation_step(self.forward, to_device(batch, dist.device), self.optimizer,
                                               self.scheduler, self.ema, c.grad_clip, warmup)
                except NonFiniteError as e:
                    bar.close()
                    raise NonFiniteError(self._non_finite_message(e)) from None
                if chooser is not None:
                    chooser.record(time.perf_counter() - step_start)
                _slow_step_pause()
                self.step += 1
                window_steps += 1
                bar.update(1)
                if dist.main and (self.step % c.log_every == 0 or self.step == stop):
                    elapsed = time.perf_counter() - window_start
                    record = {"kind": "train", "step": self.step, "epoch": epoch,
                              "stage": "distance warm-up" if warmup else "joint",
                              **{k: v.item() for k, v in zip(self._loss_names(), losses)},
                              "lr": lr, "samples_per_s": window_steps * c.batch_size / elapsed,
                              "threads": torch.get_num_threads()}
                    self.log.write(record)
                    bar.set_postfix(loss=f"{record['loss']:.4f}", samples_per_s=f"{record['samples_per_s']:.1f}")
                    window_start, window_steps = time.perf_counter(), 0
                saved = self._due(c.save_every) or self.step == stop
                if self._due(c.eval_every) or saved:
                    if dist.main:
                        self._evaluate_and_save(epoch, stop)
                    dist.barrier()
                    window_start = time.perf_counter()
                signum = signals.received(dist)
                if signum and self.step < stop:
                    bar.close()
                    self._stop_on_signal(signum, saved)
                if self.step == stop:
                    break
        bar.close()
        self._finish()

    def _non_finite_message(self, error: NonFiniteError) -> str:
        latest = latest_checkpoint(self.run_dir) if self.dist.main else None
        kept = (f"{latest} is the last good checkpoint" if latest is not None
                else "no checkpoint was saved before it")
        return (f"step {self.step + 1}: {error}; the run stopped without applying the step, and {kept} "
                "(a smaller --lr or --grad-clip in a new run, or --init from that checkpoint, may train on)")

    def _stop_on_signal(self, signum: int, saved: bool) -> None:
        """Save at this step (unless the step just did), then raise Interrupted."""
        path = None
        if self.dist.main:
            path = latest_checkpoint(self.run_dir) if saved else self.save()
            if not saved:
                plot_losses(self.log.path, self.run_dir / "loss.png")
        self.dist.barrier()
        name = signal.Signals(signum).name
        raise Interrupted(f"{name} at step {self.step} of {self.total_steps}: saved {path}; the same "
                          "command continues from it (train: add --resume)", signum)

    def _evaluate_and_save(self, epoch: int, stop: int) -> None:
        """Rank 0, after a step: evaluate and / or save as due (always save the last step),
        then redraw loss.png."""
        if self._due(self.config.eval_every):
            result = self.evaluate()
            if result is not None:
                self.log.write({"kind": "eval", "step": self.step, "epoch": epoch,
                                "stage": "distance warm-up" if self.in_warmup() else "joint", **result})
        if self._due(self.config.save_every) or self.step == stop:
            self.save()
        plot_losses(self.log.path, self.run_dir / "loss.png")

    def _finish(self) -> None:
        """Record every rank's weight hash (they must agree under DDP) and close the logs."""
        own = state_hash(self.model.state_dict())
        hashes = [own]
        if self.dist.world_size > 1:
            hashes = [None] * self.dist.world_size
            torch.distributed.all_gather_object(hashes, own)
        if self.dist.main:
            end = {"kind": "end", "step": self.step, "weights_sha256": hashes}
            if self.thread_chooser is not None:  # [step, threads] after each probe
                end["thread_choices"] = [list(c) for c in self.thread_chooser.choices]
            self.log.write(end)
            print(f"train: finished at step {self.step}; checkpoint {latest_checkpoint(self.run_dir)}",
                  file=sys.stderr)
        if len(set(hashes)) > 1:
            raise RuntimeError(f"processes ended with different weights: {hashes}")


def _depth_source_error(source: str, error: BaseException) -> str:
    """One line for a depth_source that cannot be loaded; a .pth that holds Python objects is
    refused by torch.load(weights_only=True) and never unpickled. The line names the field; the
    value too, where the loader's own message does not already hold it."""
    if isinstance(error, pickle.UnpicklingError):
        return cli.unpickling_refusal(f"depth_source {source!r}", error)
    message = cli.one_line(error)
    return f"depth_source: {message}" if source in message else f"depth_source {source!r}: {message}"


def _rank0_first(fn: Callable[[], T], dist: Distributed) -> T:
    """Run fn on rank 0, then on the other ranks; an error on rank 0 stops every rank."""
    if dist.world_size == 1:
        return fn()
    result, error = None, None
    if dist.main:
        try:
            result = fn()
        except Exception as e:  # handed to the other ranks, then re-raised here
            error = e
    status = [None if error is None else str(error)]
    torch.distributed.broadcast_object_list(status, src=0)
    if error is not None:
        raise error
    if status[0] is not None:
        raise TrainError(f"rank 0 could not start: {status[0]}")
    return result if dist.main else fn()


# ---------------------------------------------------------------------------------------------
# 8. Throughput (for bench.py)
# ---------------------------------------------------------------------------------------------


# The goal pathway: g and the heads that read the goal, f_d and f_p; the same modules in every
# system of a preset (`--init-goal`).
GOAL_MODULES = ("goal_encoder", "dist_head", "pose_head")
DEPTH_BACKBONE = "depth.backbone."  # h itself; its projection depth.proj is trained


def _initialised(model: FlowNav, init: Path, modules: tuple[str, ...] | None = None,
                 keep: str | None = None) -> FlowNav:
    """Load a checkpoint's weights (its EMA where it has them) into a fresh model, for
    fine-tuning; the optimiser, schedule and step start anew. The architectures must match,
    except that f_p (FlowNavConfig.goal_pose_weight > 0) may be new: it then starts fresh.

    keep: a key prefix whose weights the model keeps (DEPTH_BACKBONE: a new depth model h under
    a trained policy, `--init` with `--depth-source`), whatever the checkpoint's are; the other
    modules must fit, so a new h must keep depth_hidden_size.

    modules: only these top-level modules (`--init-goal`: GOAL_MODULES, e.g. from a distance
    warm-up run shared by several systems); the others keep their fresh weights, and the other
    model may be of another system (objective, depth) as long as these modules fit. f_d's and
    f_p's running input statistics start anew: from here on they read c."""
    option = "--init" if modules is None else "--init-goal"
    try:  # a run folder or its checkpoints/latest: the checkpoint it names
        init = resolve_checkpoint(init)
    except RunError as e:
        raise TrainError(f"{option}: {e}".replace("--checkpoint ", "")) from None
    read_checkpoint(init)  # a damaged file is named here
    try:  # the tensors must fit the config the file's own header names, as when it is evaluated
        with torch.random.fork_rng(devices=[]):  # building it draws; the run's draws stay as they were
            source = load_flownav(init, weights="ema")
    except (ValueError, KeyError, TypeError, OSError) as e:
        raise TrainError(f"{option}: {cli.checkpoint_problem(e)}") from None
    state = source.state_dict()
    own = model.state_dict()
    if modules is not None:
        chosen = tuple(m for m in modules if getattr(model, m) is not None)
        state = {k: v for k, v in state.items() if k.split(".", 1)[0] in chosen}
        own = {k: v for k, v in own.items() if k.split(".", 1)[0] in chosen}
    if keep is not None:
        state = {k: v for k, v in state.items() if not k.startswith(keep)}
        state.update({k: v for k, v in own.items() if k.startswith(keep)})
    fresh = [k for k in own if k.startswith("pose_head.") and k not in state]
    if fresh:  # adding the auxiliary f_p to a model trained without it: f_p starts fresh
        state.update({k: own[k] for k in fresh})
        print(f"train: {option} {init} has no f_p (goal_pose_weight was 0); f_p starts fresh", file=sys.stderr)
    try:
        if modules is None:
            _load_exact(model, state, str(init))
        else:
            for name in chosen:
                prefix = name + "."
                _load_exact(getattr(model, name), {k[len(prefix):]: v for k, v in state.items()
                                                   if k.startswith(prefix)}, f"{init} ({name})")
    except ValueError as e:
        raise TrainError(f"{option}: {cli.one_line(e)}") from None
    if modules is not None:
        model.dist_head.restart_statistics()
        if model.pose_head is not None:
            model.pose_head.restart_statistics()
    return model


def train_throughput(config: FlowNavConfig, batch_size: int, steps: int) -> float:
    """Samples per second of `optimisation_step` (forward, backward, AdamW, schedule, EMA) on
    synthetic uint8 batches, on the GPU when there is one; two warm-up steps are not timed."""
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    torch.manual_seed(0)
    model = FlowNav(config).to(device).train()
    ema = EMA(model)
    optimizer = torch.optim.AdamW(list(ema.params.values()), lr=1e-4)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: 1.0)
    width, height = config.image_size
    g = torch.Generator().manual_seed(0)
    batch = {
        "obs": torch.randint(0, 256, (batch_size, 3 * (config.context_size + 1), height, width),
                             dtype=torch.uint8, generator=g),
        "goal": torch.randint(0, 256, (batch_size, 3, height, width), dtype=torch.uint8, generator=g),
        "actions": torch.randn(batch_size, config.len_traj_pred, 2, generator=g).cumsum(1),
        "distance": torch.randint(0, 20, (batch_size,), generator=g).float(),
        "action_mask": torch.ones(batch_size),
        "goal_pose": torch.randn(batch_size, 4, generator=g),
    }
    batch = to_device(batch, device)
    forward = LossForward(model)

    def run(n: int) -> None:
        for _ in range(n):
            optimisation_step(forward, batch, optimizer, scheduler, ema, None)
        if device.type == "cuda":
            torch.cuda.synchronize()

    run(2)
    start = time.perf_counter()
    run(steps)
    return steps * batch_size / (time.perf_counter() - start)


# ---------------------------------------------------------------------------------------------
# 9. Command line
# ---------------------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", help=f"a preset {PRESETS}, our YAML (preset/model/training) or "
                        "an upstream nomad.yaml / flownav.yaml; optional with --resume")
    parser.add_argument("--data", required=True,
                        help="a data YAML (upstream `datasets:` layout) or one dataset folder")
    parser.add_argument("--out", required=True, type=Path, help="run directory")
    parser.add_argument("--max-steps", type=cli.positive_int, help="stop after this global step (resume later)")
    parser.add_argument("--resume", action="store_true", help="continue from RUN_DIR/checkpoints/latest")
    parser.add_argument("--init", type=Path, help="fine-tune: start from this checkpoint's (EMA) weights "
                        "with a fresh optimiser and schedule; --config must describe the same model")
    parser.add_argument("--init-goal", type=Path, help="start g, f_d and f_p (the goal pathway) from this "
                        "checkpoint's (EMA) weights, e.g. a distance warm-up run's, and the other modules "
                        "fresh; the checkpoint may be of another system of the same size")
    parser.add_argument("--device", default="auto", help="auto (cuda if available), cpu, cuda, cuda:N, mps")
    model = parser.add_argument_group("model overrides")
    model.add_argument("--objective", choices=("cfm", "ddpm"))
    model.add_argument("--use-depth", dest="use_depth", action="store_true", default=None)
    model.add_argument("--no-depth", dest="use_depth", action="store_false")
    model.add_argument("--depth-source", help="Depth-Anything folder, hub id or .pth (model.py); with "
                       "--init, h comes from here and every other module from the checkpoint")
    train = parser.add_argument_group("training overrides (TrainConfig fields)")
    train.add_argument("--batch-size", type=cli.positive_int, help="global batch size")
    train.add_argument("--epochs", type=cli.positive_int)
    train.add_argument("--steps", type=cli.nonnegative_int,
                       help="the run's length in optimisation steps (0 = epochs x steps per epoch)")
    train.add_argument("--lr", type=cli.positive_float)
    train.add_argument("--scheduler", choices=SCHEDULERS)
    train.add_argument("--warmup-steps", type=cli.nonnegative_int)
    train.add_argument("--warmup-epochs", type=cli.nonnegative_float)
    train.add_argument("--grad-clip", type=cli.nonnegative_float, help="max gradient norm; 0 turns clipping off")
    train.add_argument("--distance-warmup-steps", type=cli.nonnegative_int,
                       help="first steps train only g and f_d on the distance (0 = upstream)")
    train.add_argument("--distance-warmup-lr", type=cli.positive_float,
                       help="the distance warm-up's peak learning rate (default: --lr)")
    train.add_argument("--near-obstacle-repeat", type=cli.positive_int,
                       help="training samples with an obstacle within near_obstacle_ahead (0.2 m) "
                       "straight ahead appear this many times (data that record free_ahead; 1 = upstream)")
    train.add_argument("--seed", type=cli.nonnegative_int)
    train.add_argument("--eval-every", type=cli.nonnegative_int, help="steps; 0 = every epoch")
    train.add_argument("--save-every", type=cli.nonnegative_int, help="steps; 0 = every epoch")
    train.add_argument("--log-every", type=cli.positive_int, help="steps between metrics.jsonl records")
    train.add_argument("--num-workers", type=cli.nonnegative_int)
    train.add_argument("--threads", type=cli.nonnegative_int,
                       help="torch compute threads on a CPU (default: half the cores, at least 1)")
    train.add_argument("--thread-probe-every", type=cli.nonnegative_int,
                       help="steps between timing the default thread count against all cores "
                       "(the faster trains on); 0 = off")
    train.add_argument("--log", choices=LOGGERS)


def config_changes(saved: Path, model: FlowNavConfig, training: TrainConfig) -> list[str]:
    """The fields ("model.x", "training.y") where a run's saved config.yaml differs from these
    configs, RUNTIME_KEYS excepted: what a resumed run may not change."""
    saved_model, saved_training = load_run_config(saved)
    return sorted(
        [f"model.{k}" for k, v in model.to_dict().items() if saved_model.to_dict()[k] != v]
        + [f"training.{k}" for k, v in training.to_dict().items()
           if k not in RUNTIME_KEYS and saved_training.to_dict()[k] != v])


def with_data_spacing(model: FlowNavConfig, data: str | os.PathLike) -> FlowNavConfig:
    """The model config with context_spacing taken from the data: where it is left at 1 and
    every dataset of ``data`` has the same waypoint_spacing, that spacing. (Data that cannot be
    read is reported by the Trainer, with the file at fault.)"""
    if model.context_spacing != 1:
        return model
    try:
        specs = load_data_config(data)
    except (ValueError, OSError):
        return model
    spacings = {spec.waypoint_spacing for split in specs.values() for spec in split}
    if len(spacings) == 1 and spacings != {1}:
        return dataclasses.replace(model, context_spacing=spacings.pop())
    return model


class ThreadChooser:
    """torch's CPU thread count during a run (TrainConfig.thread_probe_every): at the first
    step, every `every` steps after it, whenever the stage changes and as soon as the median of
    the last `probe` + 2 steps leaves [1/DRIFT, DRIFT] times what the chosen count took in its
    probe (the machine got busier, or quieter: a count chosen beside other work stays slower
    than the other once the work is gone), the next `probe` steps run at each of `candidates`
    in turn, and the run goes on with the one whose median step time was the least.

    Why measure rather than choose once: on a quiet 2-core machine 2 threads ran a joint step
    1.6x faster than 1, and 10-20x slower while other work ran beside them (each spinning
    worker thread waits for a core), so the faster count depends on what else the machine
    does, and changes while a run lasts. A probe's steps are training steps; only their thread
    count differs. The thread count changes the order of floating-point sums, so a resumed run
    matches an uninterrupted one to rounding, not bit for bit.

        chooser = ThreadChooser((1, 2), every=500)
        torch.set_num_threads(chooser.threads_for(step, stage))  # before each step
        chooser.record(seconds)  # after it
    """

    # Within a stage, step times of one count vary by about +-15% (joint steps of the small
    # preset at 2 threads: 19-25 samples/s); a drift beyond 1.5x is the machine changing. Once,
    # 1 thread chosen while a CI run shared the cores then ran 1.8x slower than 2 threads would
    # have after the CI run ended (13 against 24 samples/s), for 250 steps under a rule that
    # re-measured only when the chosen count got slower.
    DRIFT = 1.5

    def __init__(self, candidates: tuple[int, ...], every: int, probe: int = 3):
        if len(candidates) < 2 or every < 1 or probe < 1:
            raise ValueError(f"ThreadChooser needs two or more candidates, every >= 1 and probe >= 1; "
                             f"got {candidates}, {every}, {probe}")
        self.candidates, self.every, self.probe = tuple(candidates), every, probe
        self.current = self.candidates[0]
        self.choices: list[tuple[int, int]] = []  # (step, thread count) after each probe
        self._plan: list[int] = []  # the thread counts of the probe's remaining steps
        self._times: dict[int, list[float]] = {}
        self._probing: int | None = None  # this step's count, while probing
        self._stage: str | None = None
        self._next_probe = 0
        self._step = 0
        self._chosen_seconds = math.inf  # the chosen count's median step time in its probe
        self._recent: list[float] = []  # step times since the probe

    def threads_for(self, step: int, stage: str) -> int:
        """The thread count for `step` of `stage`."""
        if not self._plan and (stage != self._stage or step >= self._next_probe):
            self._plan = [n for n in self.candidates for _ in range(self.probe)]
            self._times = {n: [] for n in self.candidates}
            self._stage, self._next_probe = stage, step + self.every
        self._probing = self._plan.pop(0) if self._plan else None
        self._step = step
        return self.current if self._probing is None else self._probing

    def record(self, seconds: float) -> None:
        """The wall time of the step `threads_for` was last asked about."""
        if self._probing is None:
            self._recent = (self._recent + [seconds])[-(self.probe + 2):]
            full = len(self._recent) == self.probe + 2
            ratio = float(np.median(self._recent)) / self._chosen_seconds if full else 1.0
            if not 1.0 / self.DRIFT <= ratio <= self.DRIFT:
                self._next_probe = self._step + 1  # the machine changed: measure again now
            return
        self._times[self._probing].append(seconds)
        if not self._plan:
            medians = {n: float(np.median(t)) for n, t in self._times.items()}
            self.current = min(self.candidates, key=medians.__getitem__)
            self._chosen_seconds, self._recent = medians[self.current], []
            self.choices.append((self._step + 1, self.current))
            self._probing = None


def thread_candidates(threads: int, dist: Distributed) -> tuple[int, ...]:
    """The counts a ThreadChooser compares: `compute_threads`'s and every core this process
    may use (split between the processes on this machine); one count where they agree."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    local_processes = int(os.environ.get("LOCAL_WORLD_SIZE", dist.world_size))
    return tuple(sorted({compute_threads(threads, dist), max(1, cores // local_processes)}))


def compute_threads(threads: int, dist: Distributed) -> int:
    """torch threads for one training process: ``threads``, or for 0 half of the cores this
    process may use, split between the processes on this machine, at least 1."""
    if threads:
        return threads
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    local_processes = int(os.environ.get("LOCAL_WORLD_SIZE", dist.world_size))
    return max(1, cores // (2 * local_processes))


def resolve_configs(args: argparse.Namespace) -> tuple[FlowNavConfig, TrainConfig]:
    """--config (or, on --resume, RUN_DIR/config.yaml) plus the command-line overrides. On
    --resume the result must match RUN_DIR/config.yaml except for RUNTIME_KEYS."""
    saved = args.out / CONFIG_FILE
    if args.config is None and not (args.resume and saved.is_file()):
        raise TrainError(f"--config is required (a preset {PRESETS} or a YAML file) unless --resume "
                         f"finds {saved}")
    model, training = load_run_config(args.config or saved)
    model_kw = {k: getattr(args, k) for k in ("objective", "use_depth", "depth_source")
                if getattr(args, k) is not None}
    train_kw = {k: getattr(args, k) for k in ("batch_size", "epochs", "steps", "lr", "scheduler", "warmup_steps",
                                              "warmup_epochs", "distance_warmup_steps", "distance_warmup_lr",
                                              "near_obstacle_repeat", "seed",
                                              "eval_every", "save_every",
                                              "log_every", "num_workers", "threads", "thread_probe_every",
                                              "log")
                if getattr(args, k, None) is not None}
    if args.grad_clip is not None:
        train_kw["grad_clip"] = args.grad_clip or None
    if "warmup_steps" in train_kw:
        train_kw.setdefault("warmup_epochs", 0.0)
    if "warmup_epochs" in train_kw:
        train_kw.setdefault("warmup_steps", 0)
    try:
        model = dataclasses.replace(model, **model_kw)
        training = dataclasses.replace(training, **train_kw)
    except ValueError as e:
        raise TrainError(f"command-line override: {e}") from None
    model = with_data_spacing(model, args.data)
    if args.resume and saved.is_file():
        changed = config_changes(saved, model, training)
        if changed:
            raise TrainError(f"--resume: {changed} differ from {saved}; a resumed run must keep its "
                             "config (edit that file, or start a new run)")
    return model, training


def check_device(device: str) -> str:
    """--device (of train and evaluate), checked before anything runs: a name torch knows, and
    present on this machine."""
    if device == "auto":
        return device
    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError):
        raise CommandError(f"--device {device!r}: choose one of {', '.join(DEVICES)}") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise CommandError(f"--device {device}: CUDA is not available here (torch "
                               f"{torch.__version__}, torch.cuda.is_available() is False); use --device cpu")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise CommandError(f"--device {device}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    elif dev.type == "mps":
        if not torch.backends.mps.is_available():
            raise CommandError(f"--device {device}: MPS is not available here")
    elif dev.type != "cpu":
        raise CommandError(f"--device {device!r}: choose one of {', '.join(DEVICES)}")
    return device


def main(args: argparse.Namespace) -> int:
    """Train. Raises TrainError (a CommandError: one line, exit code 2) when the run cannot
    start or stops at a non-finite step, Interrupted after a signal and its checkpoint."""
    # Alignment-independent MKL results, for exact resume; takes effect before MKL's first call.
    os.environ.setdefault("MKL_CBWR", "AUTO,STRICT")
    try:
        try:
            check_device(args.device)
            if args.out.exists() and not args.out.is_dir():
                raise TrainError(f"--out {args.out}: exists and is not a folder")
            model_config, config = resolve_configs(args)
            trainer = Trainer(model_config, config, args.data, args.out, setup_distributed(args.device),
                              args.resume, args.max_steps, args.init, args.init_goal,
                              new_depth=args.depth_source is not None)
        except (ValueError, OSError) as e:
            raise TrainError(f"cannot start: {cli.one_line(e)}") from None
        except CommandError as e:
            raise TrainError(f"cannot start: {cli.one_line(e)}") from None
        trainer.run()
        return 0
    finally:
        if torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()


if __name__ == "__main__":
    _parser = cli.ArgumentParser(prog="python -m flownav_minimal.train", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(_parser)
    _args = _parser.parse_args()
    sys.exit(cli.run("train", lambda: main(_args)))
