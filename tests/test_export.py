"""Export for the robot's computer: the ONNX (and TorchScript) pieces compute what PyTorch
computes, to 1e-4, piece by piece and end to end, and the navigator runs on them unchanged."""

from __future__ import annotations

import json
import types

import numpy as np
import pytest
import torch

from flownav_minimal.__main__ import main
from flownav_minimal.deploy import load_model
from flownav_minimal.deploy.runtime import OnnxFlowNav
from flownav_minimal.deploy.torch_backend import DeviceFlowNav
from flownav_minimal.export import (
    ExportedFlowNav,
    PoolAsMatmul,
    compare,
    export_model,
)
from flownav_minimal.model import FlowNav, FlowNavConfig, sinusoidal_positions
from flownav_minimal.navigator import Navigator, RobotConfig, TopoMap
from flownav_minimal.policy import PolicyNetwork, StreamingPolicy, accelerate
from flownav_minimal.runs import checkpoint_path, write_latest
from flownav_minimal.weights import load_flownav, save_checkpoint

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


@pytest.mark.parametrize("key", EXPORTED, ids=IDS)
def test_every_policy_network_keeps_one_contract(tiny_models, exports, key):
    """FlowNav, its accelerated copy, its export and the device wrapper (on the CPU) each are a
    policy.PolicyNetwork, and a StreamingPolicy over each gives FlowNav's distances and
    waypoints for the same frames, goals, noise and seed (1e-4), with and without a goal. The
    export and the device wrapper sample with their own model.Sampler: no attribute of theirs
    is one of FlowNav's functions, and neither has FlowNav's `depth`."""
    objective, depth, _ = key
    model = tiny_models[(objective, depth)]
    networks = {"flownav": model, "accelerated": accelerate(model), "exported": exports[key],
                "device": DeviceFlowNav(model, "cpu")}
    flownav_functions = [v for v in vars(FlowNav).values() if callable(v)]
    for name in ("exported", "device"):
        cls = type(networks[name])
        borrowed = [n for n, v in vars(cls).items() if any(v is f for f in flownav_functions)]
        assert not borrowed and not hasattr(networks[name], "depth"), (cls.__name__, borrowed)
    assert not isinstance(types.SimpleNamespace(config=model.config), PolicyNetwork)
    config = model.config
    width, height = config.image_size
    g = torch.Generator().manual_seed(6)
    frames = torch.randn(config.context_size + 2, 3, height, width, generator=g)
    goals = torch.randn(3, 3, height, width, generator=g)
    noise = torch.randn(3, 4, config.len_traj_pred, 2, generator=g)
    results = {}
    for name, network in networks.items():
        assert isinstance(network, PolicyNetwork), name
        policy = StreamingPolicy(network)
        policy.prime(frames)
        cond = policy.context(goals)
        explore = policy.context(None)
        results[name] = [cond, policy.distances(cond),
                         policy.sample(cond, 4, 2, noise=noise, generator=torch.Generator().manual_seed(1)),
                         policy.sample(explore, 4, 3, generator=torch.Generator().manual_seed(2))]
    for name, got in results.items():
        for a, b in zip(got, results["flownav"]):
            torch.testing.assert_close(a, b, atol=TOL, rtol=0, msg=lambda m: f"{name}: {m}")


def test_export_command_and_loading_it_for_the_robot(tiny_models, tmp_path, capsys):
    ckpt = save_checkpoint(checkpoint_path(tmp_path / "run", 1), tiny_models[("cfm", False)])
    write_latest(ckpt)
    out = tmp_path / "exported"
    pointer = tmp_path / "run" / "checkpoints" / "latest"  # --checkpoint may be the pointer
    assert main(["export", "--checkpoint", str(pointer), "--format", "onnx", "--out", str(out)]) == 0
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
    config = FlowNavConfig.preset("tiny", use_depth=True).to_dict()  # use_depth: a depth piece is needed
    (tmp_path / "manifest.json").write_text(json.dumps({"format": "flownav-minimal-export/1", "backend": "onnx",
                                                        "config": config, "pieces": {}}))
    with pytest.raises(ValueError, match=r"pieces \['depth', 'distance'"):
        ExportedFlowNav(tmp_path)


# Our names -> the upstream (visualnav-transformer) names of a released nomad.pth.
NOMAD_PREFIXES = [("obs_encoder.net.", "vision_encoder.obs_encoder."),
                  ("goal_encoder.net.", "vision_encoder.goal_encoder."),
                  ("obs_encoder.proj.", "vision_encoder.compress_obs_enc."),
                  ("goal_encoder.proj.", "vision_encoder.compress_goal_enc."),
                  ("transformer.", "vision_encoder.sa_encoder."),
                  ("unet.", "noise_pred_net."), ("dist_head.", "dist_pred_net.")]


def test_released_nomad_weights_convert_export_and_run_the_dry_run(tmp_path, capsys):
    """A nomad.pth in the upstream layout (paper size, random weights, the unused classifier
    and template-layer tensors included) -> `export --upstream` -> our checkpoint and an ONNX
    export -> the dry run of a bag with steps:=10, on the torch-free runtime."""
    from .robot.fakes import frames, write_camera_bag

    torch.manual_seed(0)
    nomad = FlowNav(FlowNavConfig.preset("paper", objective="ddpm", use_depth=False)).eval()
    state = {}
    for key, value in nomad.state_dict().items():
        ours, theirs = next(p for p in NOMAD_PREFIXES if key.startswith(p[0]))
        state[theirs + key[len(ours):]] = value
    state["vision_encoder.positional_encoding.pos_enc"] = sinusoidal_positions(5, 256)
    state["vision_encoder.obs_encoder._fc.weight"] = torch.randn(1000, 1280)  # unused upstream
    state["vision_encoder.sa_layer.linear1.weight"] = torch.randn(1024, 256)
    torch.save(state, tmp_path / "nomad.pth")

    out = tmp_path / "nomad"
    assert main(["export", "--upstream", str(tmp_path / "nomad.pth"), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "upstream layout, ddpm, use_depth=False" in printed and "steps: 10" in printed
    converted = load_flownav(out / "checkpoint.safetensors")
    for key, value in nomad.state_dict().items():
        assert torch.equal(converted.state_dict()[key], value), key
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["meta"]["upstream"] == str(tmp_path / "nomad.pth") and manifest["config"]["objective"] == "ddpm"

    from flownav_minimal.deploy.__main__ import main as deploy_main

    topic = "oakd/rgb/preview/image_raw"
    write_camera_bag(tmp_path / "bag", frames(8, seed=5, size=(120, 160)), [0.25 * k for k in range(8)],
                     "/" + topic + "/compressed")
    assert deploy_main(["dry-run", str(tmp_path / "bag"), "--mode", "explore", "--checkpoint", str(out),
                        "-p", "steps:=10", "-p", f"image_topic:={topic}/compressed", "-p", "threads:=1"]) == 0
    rows = [r.split(",") for r in capsys.readouterr().out.strip().splitlines()[1:]]
    assert [r[3] for r in rows] == ["context_filling"] * 3 + ["ok"] * 5
    assert all(0.0 <= float(r[1]) <= 0.1 and abs(float(r[2])) <= 0.2 for r in rows)
    assert main(["export", "--upstream", str(tmp_path / "missing.pth"), "--out", str(tmp_path / "x")]) == 2
    assert "missing.pth" in capsys.readouterr().err
