"""Run folders: where a training run keeps its config, checkpoints and metrics, and how a
command finds the checkpoint it is given.

A run folder holds::

    RUN_DIR/config.yaml                          model + training config, written at the start
                                                 (train.save_run_config / train.load_run_config)
    RUN_DIR/metrics.jsonl                        one JSON record a line: "start", "train", "eval",
                                                 "end" (`MetricsLog`, `read_metrics`)
    RUN_DIR/checkpoints/step_0001234.safetensors the checkpoint of optimisation step 1234
                                                 (`checkpoint_path`; its format is weights.py's)
    RUN_DIR/checkpoints/latest                   one line, the file name of the newest complete
                                                 checkpoint (`write_latest`, `latest_checkpoint`)
    RUN_DIR/train.lock, RUN_DIR/loss.png         the training process's lock and its loss curves
                                                 (train.py)

A checkpoint is written in full (a temporary file beside it, then a rename) before `latest` is
pointed at it, and `latest` itself is replaced the same way, so `latest` names a complete file
however the process ended; a killed save leaves only a hidden .tmp file, which the next run
removes (`prepare_checkpoints`).

--checkpoint, wherever a command takes it (evaluate, sim-eval, export, the deploy nodes' torch
backend), is a run folder, its checkpoints/latest, or a checkpoint file (`resolve_checkpoint`).
This module imports the model and its file formats only, never the training or evaluation
code: the robot's deploy path finds its checkpoint here.
"""

from __future__ import annotations

import json
import os
import pickle
import tempfile
from pathlib import Path
from typing import Any, Iterator, Mapping

import torch

from . import cli
from .cli import CommandError
from .model import FlowNav
from .weights import load_flownav

CONFIG_FILE = "config.yaml"
METRICS_FILE = "metrics.jsonl"
CHECKPOINT_DIR = "checkpoints"
LATEST_FILE = "latest"


class RunError(CommandError, RuntimeError):
    """A run folder, or a file in it, cannot be used; the message names the path."""


def write_text_atomic(path: Path, text: str) -> None:
    """Write a temporary file beside `path`, fsync it, then rename it over `path`."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


# ---------------------------------------------------------------------------------------------
# Checkpoints and the `latest` pointer
# ---------------------------------------------------------------------------------------------


def checkpoint_path(run_dir: str | os.PathLike, step: int) -> Path:
    """RUN_DIR/checkpoints/step_XXXXXXX.safetensors: the checkpoint of optimisation step `step`
    (seven digits, so that the names sort by step)."""
    return Path(run_dir) / CHECKPOINT_DIR / f"step_{step:07d}.safetensors"


def write_latest(checkpoint: Path) -> None:
    """Point the `latest` file beside `checkpoint` (RUN_DIR/checkpoints/latest) at it: its file
    name and a newline, replaced atomically."""
    write_text_atomic(checkpoint.parent / LATEST_FILE, checkpoint.name + "\n")


def read_latest(pointer: Path) -> Path:
    """The checkpoint a `latest` pointer file names: a file in the pointer's own folder. A
    pointer that is not text, or names no file there, raises RunError naming it."""
    try:
        name = pointer.read_text().strip()
    except UnicodeDecodeError as e:
        raise RunError(f"{pointer}: not a text file naming a checkpoint ({e.reason} at byte "
                       f"{e.start})") from None
    path = pointer.parent / name
    if not name or "/" in name or "\\" in name or not path.is_file():
        raise RunError(f"{pointer} names {name!r}, which is not a checkpoint file in {pointer.parent}")
    return path


def latest_checkpoint(run_dir: str | os.PathLike) -> Path | None:
    """The checkpoint RUN_DIR/checkpoints/latest names, or None when there is none yet."""
    pointer = Path(run_dir) / CHECKPOINT_DIR / LATEST_FILE
    return read_latest(pointer) if pointer.is_file() else None


def prepare_checkpoints(run_dir: str | os.PathLike) -> Path:
    """RUN_DIR/checkpoints, made if missing, with the temporary files of a save that a kill cut
    short (.NAME.XXXXXXXX.tmp) removed: the folder a run starts or resumes in."""
    folder = Path(run_dir) / CHECKPOINT_DIR
    folder.mkdir(parents=True, exist_ok=True)
    for stale in folder.glob(".*.tmp"):
        stale.unlink()
    return folder


# ---------------------------------------------------------------------------------------------
# A command's --checkpoint
# ---------------------------------------------------------------------------------------------


def resolve_checkpoint(run_or_file: str | os.PathLike) -> Path:
    """The checkpoint file a --checkpoint argument means: for a run folder, the one its
    checkpoints/latest names; for a `latest` pointer file, the one it names; for any other
    file, that file. Nothing found raises RunError, one line naming the path."""
    path = Path(run_or_file)
    if path.is_dir():
        latest = latest_checkpoint(path)
        if latest is None:
            raise RunError(f"{path}: a folder without checkpoints/latest (not a run directory?)")
        return latest
    if not path.is_file():
        raise RunError(f"--checkpoint {path}: no such file or run directory")
    if path.name == LATEST_FILE:
        return read_latest(path)
    return path


def load_model(path: Path, weights: str = "ema") -> FlowNav:
    """weights.load_flownav for a command: a file that cannot be read, or whose tensors do
    not fit the config its header names, or whose weights are not all finite (a diverged run),
    raises RunError naming the file."""
    try:
        model = load_flownav(path, weights=weights)
    except (ValueError, KeyError, TypeError, OSError, pickle.UnpicklingError) as e:
        message = cli.checkpoint_problem(e)
        raise RunError(message if str(path) in message else f"checkpoint {path}: {message}") from None
    bad = [name for name, t in model.state_dict().items() if t.is_floating_point() and not torch.isfinite(t).all()]
    if bad:
        raise RunError(f"checkpoint {path}: {len(bad)} {weights} weight tensor(s) hold inf or nan "
                       f"(first {bad[0]!r}); a run that diverged saved it")
    return model


def check_steps(model: FlowNav, ks: list[int], source: Path) -> None:
    """RunError naming the checkpoint and K when the model's sampler cannot run some K of
    --K (`model.Sampler.check_steps`; DDPM: K <= num_diffusion_iters)."""
    for k in ks:
        try:
            model.sampler.check_steps(k)
        except ValueError as e:
            raise RunError(f"{source}: --K {k}: {e}") from None


# ---------------------------------------------------------------------------------------------
# The metrics log
# ---------------------------------------------------------------------------------------------


class MetricsLog:
    """RUN_DIR/metrics.jsonl (one JSON object a line), mirrored to TensorBoard or W&B.

    Every record has "kind" ("start", "train", "eval", "end") and "step" (the optimisation
    steps done); a "train" record adds the losses, "lr", "epoch", "stage" and "samples_per_s".
    """

    def __init__(self, run_dir: Path, backend: str, config: Mapping[str, Any]):
        self.path = run_dir / METRICS_FILE
        self.writer: Any = None
        self.backend = backend
        if backend == "tensorboard":
            try:  # lazily: an optional package, needed only for --log tensorboard
                from torch.utils.tensorboard import SummaryWriter
            except ImportError as e:
                raise RunError(f"--log tensorboard needs the tensorboard package ({e})") from None
            self.writer = SummaryWriter(str(run_dir / "tensorboard"))
        elif backend == "wandb":
            try:  # lazily: an optional package, needed only for --log wandb
                import wandb
            except ImportError as e:
                raise RunError(f"--log wandb needs the wandb package ({e})") from None
            self.writer = wandb.init(project="flownav-minimal", name=run_dir.name, dir=str(run_dir),
                                     config=dict(config))

    def truncate(self, step: int) -> None:
        """Keep the train and eval records up to `step`: a resumed run writes again what came
        after its checkpoint, and its own start record. A line cut short by a kill is dropped."""
        if not self.path.is_file():
            return
        kept = [json.dumps(r) + "\n" for r in _records(self.path)
                if r.get("kind") in ("train", "eval") and isinstance(r.get("step"), int) and r["step"] <= step]
        write_text_atomic(self.path, "".join(kept))

    def write(self, record: Mapping[str, Any]) -> None:
        with self.path.open("a") as f:
            f.write(json.dumps(record) + "\n")
        numbers = {k: v for k, v in record.items() if isinstance(v, (int, float)) and k != "step"}
        if self.backend == "tensorboard":
            for k, v in numbers.items():
                self.writer.add_scalar(f"{record['kind']}/{k}", v, record["step"])
        elif self.backend == "wandb":
            self.writer.log({f"{record['kind']}/{k}": v for k, v in numbers.items()}, step=record["step"])

    def close(self) -> None:
        if self.backend == "tensorboard":
            self.writer.close()
        elif self.backend == "wandb":
            self.writer.finish()


def _records(metrics: Path) -> Iterator[dict[str, Any]]:
    """Every record of a metrics.jsonl, in order; a line cut short by a kill is skipped. The
    records are ASCII (json.dumps), so bytes that are not UTF-8 mean a damaged file: a
    RunError names it and the line."""
    for number, raw in enumerate(metrics.read_bytes().splitlines(), start=1):
        try:
            line = raw.decode("utf-8")
        except UnicodeDecodeError as e:
            raise RunError(f"{metrics}: line {number} is not UTF-8 text ({e.reason} at byte "
                           f"{e.start}); repair or remove the file") from None
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(record, dict):
            yield record


def read_metrics(metrics: Path, kind: str) -> list[dict[str, Any]]:
    """The records of one kind ("train", "eval", ...) of a metrics.jsonl, in order; a line cut
    short by a kill is skipped."""
    return [r for r in _records(metrics) if r.get("kind") == kind]
