"""Export for the robot's computer: the ONNX (and TorchScript) pieces compute what PyTorch
computes, to 1e-4, piece by piece and end to end, and the navigator runs on them unchanged."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from flownav_minimal.__main__ import main
from flownav_minimal.deploy import load_model
from flownav_minimal.deploy.runtime import OnnxFlowNav
from flownav_minimal.export import (
    ExportedFlowNav,
    PoolAsMatmul,
    compare,
    export_latency,
    export_model,
)
from flownav_minimal.model import save_checkpoint
from flownav_minimal.navigator import Navigator, RobotConfig, TopoMap
from flownav_minimal.policy import StreamingPolicy

TOL = 1e-4
EXPORTED = [("cfm", True, "onnx"), ("ddpm", False, "onnx"), ("cfm", False, "torchscript")]
IDS = ["flownav-onnx", "nomad-onnx", "flownav-torchscript"]


@pytest.fixture(scope="module")
def exports(tiny_models, tmp_path_factory) -> dict:
    """(objective, use_depth, format) -> the loaded export of that tiny model."""
    out = {}
    for objective, depth, fmt in EXPORTED:
        folder = tmp_path_factory.mktemp(f"{objective}_{depth}_{fmt}")
        export_model(tiny_models[(objective, depth)], folder, fmt)
        out[(objective, depth, fmt)] = ExportedFlowNav(folder, threads=1)
    return out


@pytest.mark.parametrize(("in_len", "out_len"), [(16, 8), (49, 64), (10, 3), (7, 7)])
def test_pool_as_matmul_is_adaptive_average_pooling(in_len, out_len):
    x = torch.randn(2, 5, in_len)
    torch.testing.assert_close(PoolAsMatmul(in_len, out_len)(x), torch.nn.AdaptiveAvgPool1d(out_len)(x))


@pytest.mark.parametrize("key", EXPORTED, ids=IDS)
def test_exported_pieces_match_pytorch(tiny_models, exports, key):
    objective, depth, fmt = key
    diffs = compare(tiny_models[(objective, depth)], exports[key], batch=3)  # exported at batch 2
    expected = {"encode_frames", "encode_goal", "fuse", "distance", "velocity", "encode", "sample"}
    assert set(diffs) == expected | ({"encode_depth"} if depth else set())
    assert max(diffs.values()) < TOL, diffs


def test_onnx_graphs_are_valid_and_have_a_dynamic_batch(exports):
    import onnx

    exported = exports[("cfm", True, "onnx")]
    manifest = exported.manifest
    assert manifest["backend"] == "onnx" and manifest["config"]["use_depth"] is True
    assert set(manifest["pieces"]) == {"obs_encoder", "goal_encoder", "depth", "fuse", "distance", "velocity"}
    for piece in manifest["pieces"].values():
        graph = onnx.load(str(exported.folder / piece["file"]))
        onnx.checker.check_model(graph)
        assert [i.name for i in graph.graph.input] == piece["inputs"]
        assert all(i.type.tensor_type.shape.dim[0].dim_param == "batch" for i in graph.graph.input)


@pytest.mark.parametrize(("objective", "depth", "mode"), [("cfm", True, "navigate"), ("ddpm", False, "explore")])
def test_the_navigator_runs_on_the_export(tiny_models, exports, objective, depth, mode):
    """The same frames, map and seed through a Navigator on PyTorch and on onnxruntime: the
    same distances, closest nodes, samples and waypoints, tick after tick."""
    rng = np.random.default_rng(0)
    topo = TopoMap([rng.integers(0, 255, (36, 48, 3), dtype=np.uint8) for _ in range(7)])
    camera = [rng.integers(0, 255, (48, 64, 3), dtype=np.uint8) for _ in range(7)]
    runs = []
    for model in (tiny_models[(objective, depth)], exports[(objective, depth, "onnx")]):
        nav = Navigator(StreamingPolicy(model), RobotConfig(), topo if mode == "navigate" else None,
                        mode=mode, steps=3, seed=2)
        outs = []
        for frame in camera:
            nav.observe(frame)
            if nav.ready:
                outs.append(nav.act())
        runs.append(outs)
    assert len(runs[0]) == 4
    for torch_out, onnx_out in zip(*runs):
        np.testing.assert_allclose(onnx_out.samples, torch_out.samples, atol=TOL)
        np.testing.assert_allclose(onnx_out.waypoint, torch_out.waypoint, atol=TOL)
        assert onnx_out.closest_node == torch_out.closest_node
        if mode == "navigate":
            np.testing.assert_allclose(onnx_out.distances, torch_out.distances, atol=TOL)


def test_export_command_and_loading_it_for_the_robot(tiny_models, tmp_path, capsys):
    ckpt = save_checkpoint(tmp_path / "tiny.safetensors", tiny_models[("cfm", False)])
    out = tmp_path / "exported"
    assert main(["export", "--checkpoint", str(ckpt), "--format", "onnx", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "max |exported - pytorch|" in printed and "sample" in printed
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["meta"]["checkpoint"] == str(ckpt) and manifest["format"] == "flownav-minimal-export/1"
    model = load_model(out)  # what the deploy nodes do with checkpoint:=<export folder>
    assert isinstance(model, OnnxFlowNav)  # the torch-free runtime (deploy/runtime.py)
    assert model.config.len_traj_pred == 8 and model.config.objective == "cfm" and not model.config.use_depth
    assert main(["export", "--checkpoint", str(tmp_path / "missing"), "--out", str(out)]) == 2
    assert "no such file" in capsys.readouterr().err


def test_loading_refuses_what_is_not_an_export(tmp_path):
    with pytest.raises(FileNotFoundError, match="manifest.json"):
        ExportedFlowNav(tmp_path)
    (tmp_path / "manifest.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(ValueError, match="format"):
        ExportedFlowNav(tmp_path)
    with pytest.raises(ValueError, match="format"):
        export_model(None, tmp_path, "tflite")


def test_export_latency_record(tiny_models):
    record = export_latency(tiny_models[("cfm", False)], repeats=2, threads=1, jit=False)
    assert record["K"] == 2 and record["task"] == "explore" and record["threads"] == 1
    assert record["ms_onnxruntime"] > 0 and record["ms_torch_eager"] > 0 and "ms_torch_jit" not in record
    assert record["max_waypoint_diff"] < TOL
