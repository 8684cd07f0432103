"""The bench's accounting on the tiny config: MACs per part, the breakdown's structure, the
official code's ratios and the exported tick's record. What they compute, never how fast."""

from __future__ import annotations

import json
import statistics

import pytest
import torch

from flownav_minimal import bench
from flownav_minimal.__main__ import main
from flownav_minimal.policy import accelerate


def test_count_macs_sees_the_state_transformer(tiny_models):
    """F's MACs, known in advance: per layer and sequence, N tokens through the q, k, v and
    output projections (4 D^2 each) and the feed-forward (2 D ff), plus attention's Q K^T and
    A V (2 N^2 D). The fused inference kernel hides them from the counter; count_macs must not."""
    model = tiny_models[("cfm", True)]
    c = model.config
    B, N, D = 3, c.num_tokens, c.encoding_size
    ff = c.mha_ff_dim_factor * D
    tokens = torch.randn(B, c.context_size + 1, D)
    token = torch.randn(B, D)
    mask = torch.tensor([False, True, False])
    expected = B * c.mha_num_attention_layers * (N * (4 * D * D + 2 * D * ff) + 2 * N * N * D)
    with torch.inference_mode():  # where the fused kernel runs
        assert bench.count_macs(lambda: model.fuse(tokens, token, token, mask)) == expected


@pytest.mark.parametrize("task", bench.TASKS)
def test_part_macs_add_up_to_the_tick(tiny_models, task):
    """Every multiply-accumulate of a streaming tick belongs to one part: f, h, g, F, f_d or one
    of the K U-Net evaluations (all of the same size)."""
    model = tiny_models[("cfm", True)]
    K = 3
    parts = bench.part_macs(model, bench.make_tick(model, "streaming", task, K))
    with torch.inference_mode():
        whole = bench.count_macs(bench.make_tick(model, "streaming", task, K))
    assert set(parts) == ({"f", "h", "F", "unet"} | ({"g", "f_d"} if task == "navigate" else set()))
    assert sum(v for k, v in parts.items() if k != "unet") + K * parts["unet"] == whole


@pytest.mark.parametrize("variant", [("cfm", True), ("ddpm", False)], ids=["flownav", "nomad"])
@pytest.mark.parametrize("accelerated", [False, True], ids=["eager", "jit"])
def test_breakdown_names_every_part_and_restores_the_model(tiny_models, variant, accelerated):
    model = tiny_models[variant]
    if accelerated:
        model = accelerate(model)
    K = 2
    with torch.inference_mode():
        parts = bench.tick_breakdown(model, bench.make_tick(model, "streaming", "navigate", K), repeats=2)
    expected = {"f", "g", "F", "f_d", "unet", "sampler", "other", "total"}
    expected |= {"h"} if model.config.use_depth else set()
    assert set(parts) == expected
    # K U-Net evaluations, each seen, unless the sampler runs them inside one captured graph.
    assert len(parts["unet"]) in ((0,) if getattr(model, "captures_sampler", False) else (K,))
    assert all(v >= 0 for k, v in parts.items() if k not in ("unet", "other"))
    # The wrappers are gone: the class's own methods answer again.
    assert not any(name in vars(model) for name in bench.PARTS)


def test_upstream_ratios_pair_ticks_of_the_same_config_and_task():
    paper_flownav = {"config": "paper", "system": "FlowNav", "K": 2}
    ticks = [{"mode": "streaming", "task": "explore", **paper_flownav, "ms_median": 99.0},
             {"mode": "full", "task": "explore", **paper_flownav, "ms_median": 300.0},
             {"mode": "streaming", "task": "navigate", **paper_flownav, "ms_median": 150.0}]
    upstream = [{"system": "NoMaD", "config": "paper", "task": "explore", "K": 10, "ms_median": 330.0}]
    (r,) = bench.upstream_ratios(ticks, upstream, threads=2)
    assert r["ratio"] == pytest.approx(0.3) and r["upstream_system"] == "NoMaD" and r["K"] == 2


def test_upstream_json_is_read_and_checked(tmp_path):
    good = tmp_path / "upstream.json"
    good.write_text(json.dumps([{"system": "NoMaD", "config": "paper", "task": "explore", "K": 10,
                                 "ms_median": 330.5, "threads": 2}]))
    assert bench.load_upstream(good)[0]["ms_median"] == 330.5


@pytest.mark.parametrize("content, words", [
    ("{", "not valid JSON"),
    ("{}", "non-empty list"),
    ('[{"system": "NoMaD", "config": "paper", "task": "explore", "K": 10}]', "record 0 has no field 'ms_median'"),
    ('[{"system": "NoMaD", "config": "paper", "task": "explore", "K": 10, "ms_median": -1}]', "record 0 ms_median=-1"),
    ('[{"system": "GNM", "config": "paper", "task": "explore", "K": 10, "ms_median": 5}]', "record 0 system='GNM'"),
    ('[{"system": "NoMaD", "config": "paper", "task": "explore", "K": 0, "ms_median": 5}]', "record 0 K=0"),
    ('[{"system": "NoMaD", "config": "paper", "task": "explore", "K": 2, "ms_median": 5, "threads": "two"}]',
     "record 0 threads='two'"),
])
def test_a_bad_upstream_json_is_one_line_before_any_timing(tmp_path, capsys, content, words):
    bad = tmp_path / "upstream.json"
    bad.write_text(content)
    argv = ["bench", "--configs", "tiny", "--no-bf16", "--no-train", "--no-sim", "--no-export",
            "--upstream-json", str(bad)]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(bad) in err and words in err


def test_bench_records_carry_the_floor_and_the_breakdown(tmp_path):
    out = tmp_path / "bench.json"
    upstream = tmp_path / "upstream.json"
    upstream.write_text(json.dumps([{"system": "NoMaD", "config": "tiny", "task": "explore", "K": 2,
                                     "ms_median": 100.0}]))
    assert main(["bench", "--configs", "tiny", "--K", "2", "--repeats", "1", "--rounds", "2", "--modes", "streaming",
                 "--no-bf16", "--no-train", "--no-export", "--no-sim", "--threads", "1",
                 "--upstream-json", str(upstream), "--json", str(out)]) == 0
    records = json.loads(out.read_text())
    (roof,) = [r for r in records if r["kind"] == "matmul_roof"]
    ticks = [r for r in records if r["kind"] == "tick"]
    assert roof["threads"] == 1 and len(ticks) == 4 * 2 and len(roof["rounds_macs_per_s"]) == 2
    assert roof["macs_per_s"] == pytest.approx(statistics.median(roof["rounds_macs_per_s"]), abs=1)
    for t in ticks:
        assert t["floor_ms"] == pytest.approx(t["macs"] / roof["macs_per_s"] * 1e3, rel=1e-3, abs=1e-3)
        # each round against its own roof, the median over rounds
        assert [r["macs_per_s"] for r in t["rounds"]] == roof["rounds_macs_per_s"]
        ratios = [r["ms_median"] * r["macs_per_s"] / t["macs"] / 1e3 for r in t["rounds"]]
        assert t["now_over_floor"] == pytest.approx(statistics.median(ratios), rel=1e-2)
        assert t["now_over_floor_range"] == pytest.approx([min(ratios), max(ratios)], rel=1e-2)
        assert t["ms_median"] == pytest.approx(statistics.median(r["ms_median"] for r in t["rounds"]), abs=1e-3)
        assert "parts_ms" in t and "parts_macs" in t
    ratios = [r for r in records if r["kind"] == "upstream_ratio"]
    assert len(ratios) == 4  # the four systems' explore ticks against the one official tick


def test_export_latency_record(tiny_models):
    """The exported tick's record: onnxruntime and eager PyTorch timed, the same waypoints."""
    record = bench.export_latency(tiny_models[("cfm", False)], repeats=2, threads=1, jit=False)
    assert record["K"] == 2 and record["task"] == "explore" and record["threads"] == 1
    assert record["ms_onnxruntime"] > 0 and record["ms_torch_eager"] > 0 and "ms_torch_jit" not in record
    assert record["max_waypoint_diff"] < 1e-4
