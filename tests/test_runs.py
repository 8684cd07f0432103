"""Tests of flownav_minimal.runs: a run folder's file names, the `latest` pointer, what a
--checkpoint argument resolves to (a run folder, its checkpoints/latest, a file) and the one
line that names the path when it resolves to nothing, the metrics log."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from flownav_minimal import runs


@pytest.fixture
def run(tmp_path) -> Path:
    """A run folder with checkpoints of steps 5 and 10, `latest` naming step 10's. The files
    only need to exist: resolving a checkpoint does not read it."""
    for step in (5, 10):
        path = runs.checkpoint_path(tmp_path / "run", step)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"")
    runs.write_latest(path)
    return tmp_path / "run"


def test_checkpoint_names_and_the_latest_pointer(run):
    assert runs.checkpoint_path(run, 1234) == run / "checkpoints" / "step_0001234.safetensors"
    assert (run / "checkpoints" / "latest").read_text() == "step_0000010.safetensors\n"
    assert runs.latest_checkpoint(run) == run / "checkpoints" / "step_0000010.safetensors"
    runs.write_latest(runs.checkpoint_path(run, 5))
    assert runs.latest_checkpoint(run) == run / "checkpoints" / "step_0000005.safetensors"
    assert not list((run / "checkpoints").glob(".*.tmp"))  # the pointer was replaced atomically
    assert runs.latest_checkpoint(run.parent / "empty") is None


@pytest.mark.parametrize("given", ["run folder", "latest pointer", "checkpoint file"])
def test_a_checkpoint_argument_resolves_to_the_checkpoint_file(run, given):
    argument = {"run folder": run, "latest pointer": run / "checkpoints" / "latest",
                "checkpoint file": run / "checkpoints" / "step_0000010.safetensors"}[given]
    assert runs.resolve_checkpoint(argument) == run / "checkpoints" / "step_0000010.safetensors"
    assert runs.resolve_checkpoint(str(argument)) == run / "checkpoints" / "step_0000010.safetensors"


@pytest.mark.parametrize("case, message", [
    ("no such path", "no such file or run directory"),
    ("folder without a pointer", "a folder without checkpoints/latest"),
    ("pointer to a removed file", "names 'step_0000010.safetensors', which is not a checkpoint file"),
    ("pointer that is not text", "not a text file naming a checkpoint"),
    ("pointer naming another folder", "names '../step_0000005.safetensors'"),
])
def test_a_checkpoint_argument_that_finds_nothing_is_one_line_naming_the_path(run, case, message):
    pointer = run / "checkpoints" / "latest"
    if case == "pointer to a removed file":
        (run / "checkpoints" / "step_0000010.safetensors").unlink()
    elif case == "pointer that is not text":
        pointer.write_bytes(b"\xff\xfe\x00step")
    elif case == "pointer naming another folder":
        pointer.write_text("../step_0000005.safetensors\n")
    argument = {"no such path": run / "none", "folder without a pointer": run.parent}.get(case, pointer)
    for given in [pointer, run] if argument == pointer else [argument]:  # a bad pointer, given or found
        with pytest.raises(runs.RunError, match=message) as error:
            runs.resolve_checkpoint(given)
        assert str(argument) in str(error.value) and "\n" not in str(error.value)


def test_prepare_checkpoints_removes_only_the_leftovers_of_a_killed_save(run):
    leftover = run / "checkpoints" / ".step_0000015.safetensors.abc123.tmp"
    leftover.write_bytes(b"cut short")
    assert runs.prepare_checkpoints(run) == run / "checkpoints"
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == [
        "latest", "step_0000005.safetensors", "step_0000010.safetensors"]
    assert runs.prepare_checkpoints(run.parent / "new").is_dir()


METRICS = ('{"kind": "start", "step": 0}\n{"kind": "train", "step": 10, "loss": 1.0}\n'
           '{"kind": "eval", "step": 10, "loss": 0.9}\n{"kind": "train", "step": 20, "loss": 0.5}\n'
           '{"kind": "train", "st')  # the last line was cut by a kill


def test_read_metrics_keeps_one_kind_in_order_and_skips_a_cut_line(tmp_path):
    path = tmp_path / "metrics.jsonl"
    path.write_text(METRICS)
    assert [r["step"] for r in runs.read_metrics(path, "train")] == [10, 20]
    assert runs.read_metrics(path, "eval") == [{"kind": "eval", "step": 10, "loss": 0.9}]


def test_a_resumed_log_keeps_the_records_up_to_its_checkpoint_and_appends(tmp_path):
    (tmp_path / "metrics.jsonl").write_text(METRICS)
    log = runs.MetricsLog(tmp_path, "none", {})
    log.truncate(10)  # resuming from step 10: its start record and the later steps go
    assert [json.loads(line) for line in log.path.read_text().splitlines()] == [
        {"kind": "train", "step": 10, "loss": 1.0}, {"kind": "eval", "step": 10, "loss": 0.9}]
    log.write({"kind": "train", "step": 11, "loss": 0.8})
    assert [r["step"] for r in runs.read_metrics(log.path, "train")] == [10, 11]


def test_a_metrics_line_that_is_not_utf8_is_named(tmp_path):
    path = tmp_path / "metrics.jsonl"
    path.write_bytes(b'{"kind": "train", "step": 1}\n\xff\xfe not utf-8\n')
    with pytest.raises(runs.RunError, match=f"{path}: line 2 is not UTF-8"):
        runs.read_metrics(path, "train")
