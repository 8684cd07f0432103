"""The bench command on the tiny config: what they compute, never how fast."""

from __future__ import annotations

import json

import pytest
import torch

from flownav_minimal import bench
from flownav_minimal.__main__ import main
from flownav_minimal.model import SYSTEMS


def test_bench_writes_records(tmp_path):
    out = tmp_path / "bench.json"
    assert main(["bench", "--configs", "tiny", "--K", "1,2", "--repeats", "1", "--eager", "--no-bf16", "--no-train",
                 "--no-export", "--no-sim", "--json", str(out)]) == 0
    records = json.loads(out.read_text())
    ticks = [r for r in records if r["kind"] == "tick"]
    assert {r["kind"] for r in records} == {"matmul_roof", "params", "tick"}
    assert len(ticks) == 4 * 2 * 2 * 2  # systems x modes x tasks x K
    keys = {"config", "objective", "use_depth", "mode", "task", "K", "ms_median", "ms_min", "ms_max"}
    assert all(keys <= set(r) for r in ticks)
    by = {(r["system"], r["mode"], r["task"], r["K"]): r["macs"] for r in ticks}
    for system in SYSTEMS:
        # Streaming encodes one frame where full re-encodes T_o + 1: strictly less work.
        assert by[(system, "streaming", "explore", 2)] < by[(system, "full", "explore", 2)]
        assert by[(system, "streaming", "navigate", 2)] < by[(system, "full", "navigate", 2)]
    # One more U-Net call per extra step, the same for every variant of a config.
    unet_macs = {by[(s, "streaming", "explore", 2)] - by[(s, "streaming", "explore", 1)] for s in SYSTEMS}
    assert len(unet_macs) == 1 and unet_macs.pop() > 0


def test_count_macs_of_a_linear_layer():
    layer = torch.nn.Linear(64, 32)
    x = torch.randn(10, 64)
    assert bench.count_macs(lambda: layer(x)) == 10 * 64 * 32


def test_bf16_record_compares_against_float32():
    rec = bench.bench_bf16("tiny", K=1, repeats=1, metric_spacing=0.5)
    assert rec["max_waypoint_diff"] > 0  # bf16 rounds: never bit-identical to float32
    assert rec["max_waypoint_diff_m"] == pytest.approx(0.5 * rec["max_waypoint_diff"], abs=1e-5)
    assert rec["counts"] == (rec["max_waypoint_diff_m"] <= 0.01)


def test_loader_bench_delivers_samples():
    (rec,) = bench.bench_loader(batch_size=4, num_workers=[0], batches=3, trajectories=3, frames=20)
    assert rec["frames"] == 60 and rec["samples_per_s"] > 0 and rec["num_workers"] == 0
