"""The robot's torch-free runtime (deploy/runtime.py) against the PyTorch model it replaces:
preprocessing, the Euler and DDPM samplers, the streaming policy (with context_spacing), the
manifest checks, and the deploy loop on a recorded bag with torch blocked from import."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch

from flownav_minimal import model as M
from flownav_minimal.deploy import DeployParams, runtime
from flownav_minimal.export import export_model
from flownav_minimal.navigator import TopoMap
from flownav_minimal.policy import StreamingPolicy

from .conftest import build_model
from .robot.fakes import frames, write_camera_bag
from .robot.make_fixture import reference_ticks

TOL = 1e-4

# A meta-path finder that refuses torch, as if it were not installed (the robot's Pi).
BLOCK_TORCH = textwrap.dedent("""
    import sys
    class _NoTorch:
        def find_spec(self, name, path=None, target=None):
            if name == "torch" or name.startswith("torch."):
                raise ModuleNotFoundError(f"No module named {name!r} (blocked)")
            return None
    sys.meta_path.insert(0, _NoTorch())
""")


class TorchNormal:
    """`standard_normal` drawn from a torch.Generator, in the order FlowNav.sample and
    diffusers draw, so that the numpy samplers can be fed the same noise."""

    def __init__(self, seed: int):
        self.g = torch.Generator().manual_seed(seed)

    def standard_normal(self, size, dtype=np.float32):
        return torch.randn(tuple(size), generator=self.g).numpy()


@pytest.fixture(scope="module")
def onnx_exports(tiny_models, tmp_path_factory) -> dict:
    out = {}
    for key in [("cfm", True), ("ddpm", False)]:
        folder = tmp_path_factory.mktemp("_".join(map(str, key)))
        export_model(tiny_models[key], folder, "onnx")
        out[key] = runtime.OnnxFlowNav(folder, threads=1)
    return out


def test_the_constants_are_the_models():
    assert tuple(runtime.IMAGENET_MEAN.tolist()) == pytest.approx(M.IMAGENET_MEAN)
    assert tuple(runtime.IMAGENET_STD.tolist()) == pytest.approx(M.IMAGENET_STD)
    assert runtime.CROP_ASPECT == M.CROP_ASPECT
    assert runtime.EULER_CONVENTIONS == M.EULER_CONVENTIONS and runtime.OBJECTIVES == M.OBJECTIVES


@pytest.mark.parametrize("shape", [(48, 64, 3), (64, 48, 3), (100, 100, 3), (3, 5, 3), (2, 40, 50, 3)])
def test_preprocess_equals_the_models(shape):
    x = np.random.default_rng(0).integers(0, 256, shape, dtype=np.uint8)
    ours = runtime.preprocess(x, (32, 24))
    np.testing.assert_allclose(ours, M.preprocess(x, (32, 24)).numpy(), atol=1e-6)
    assert ours.dtype == np.float32 and ours.shape[1:] == (3, 24, 32)
    with pytest.raises(ValueError, match="uint8"):
        runtime.preprocess(x.astype(np.float32), (32, 24))


@pytest.mark.parametrize("convention", ["k_evals", "upstream"])
@pytest.mark.parametrize("K", [2, 3, 10])
def test_euler_is_exact_on_constant_and_linear_fields(convention, K):
    x0 = np.random.default_rng(1).standard_normal((4, 8, 2)).astype(np.float32)
    c = np.float32(0.7)
    np.testing.assert_allclose(runtime.euler(lambda x, t: np.full_like(x, c), x0, K, convention), x0 + c, atol=1e-6)
    # dx/dt = 2 t: x(1) = x0 + 1 exactly; Euler on n intervals gives x0 + (n - 1) / n
    n = K if convention == "k_evals" else K - 1
    out = runtime.euler(lambda x, t: 2 * t[:, None, None] * np.ones_like(x), x0, K, convention)
    np.testing.assert_allclose(out, x0 + (n - 1) / n, atol=1e-6)
    torch_out = M.euler(lambda x, t: torch.sin(x) + t[:, None, None], torch.from_numpy(x0), K, convention)
    np.testing.assert_allclose(runtime.euler(lambda x, t: np.sin(x) + t[:, None, None], x0, K, convention),
                               torch_out.numpy(), atol=1e-6)


def test_ddpm_schedule_equals_diffusers(tiny_models):
    scheduler = tiny_models[("ddpm", False)].noise_scheduler
    ours = runtime.DDPMSampler(dict(scheduler.config))
    np.testing.assert_allclose(ours.alphas_cumprod, scheduler.alphas_cumprod.numpy(), rtol=1e-6)
    for K in (1, 3, 5, 10):
        scheduler.set_timesteps(K)
        assert ours.timesteps(K).tolist() == scheduler.timesteps.tolist()
    trailing = M.with_ddpm_spacing(tiny_models[("ddpm", False)], "trailing").noise_scheduler
    ours = runtime.DDPMSampler(dict(trailing.config))
    for K in range(1, 11):
        trailing.set_timesteps(K)
        assert ours.timesteps(K).tolist() == trailing.timesteps.tolist()
    with pytest.raises(ValueError, match="K=11"):
        ours.timesteps(11)
    with pytest.raises(ValueError, match="prediction_type='v_prediction'"):
        runtime.DDPMSampler({**dict(scheduler.config), "prediction_type": "v_prediction"})


@pytest.mark.parametrize("K", [1, 4, 10])
def test_sampling_equals_flownav_sample(tiny_models, onnx_exports, K):
    """The same cond and the same random draws: CFM and DDPM waypoints to 1e-4."""
    for key, exported in onnx_exports.items():
        model = tiny_models[key]
        cond = torch.randn(2, model.config.encoding_size, generator=torch.Generator().manual_seed(K))
        expected = model.sample(cond, 8, K, generator=torch.Generator().manual_seed(7))
        ours = exported.sample(cond.numpy(), 8, K, generator=TorchNormal(7))
        assert ours.shape == (2, 8, 8, 2)
        np.testing.assert_allclose(ours, expected.numpy(), atol=TOL)


def test_guided_sampling_equals_flownav_sample(tiny_models, onnx_exports):
    """Classifier-free guidance on the exported runtime: the same draws, waypoints to 1e-4 of
    FlowNav.sample's; the streaming policy guides from its goal-masked context."""
    for key, exported in onnx_exports.items():
        model = tiny_models[key]
        g = torch.Generator().manual_seed(9)
        cond, masked = (torch.randn(2, model.config.encoding_size, generator=g) for _ in range(2))
        expected = model.sample(cond, 8, 2, generator=torch.Generator().manual_seed(7), guidance=2.5,
                                cond_masked=masked)
        ours = exported.sample(cond.numpy(), 8, 2, generator=TorchNormal(7), guidance=2.5, cond_masked=masked.numpy())
        np.testing.assert_allclose(ours, expected.numpy(), atol=TOL)
        with pytest.raises(ValueError, match="needs cond_masked"):
            exported.sample(cond.numpy(), 8, 2, guidance=2.5)
    exported = onnx_exports[("cfm", True)]
    policy = runtime.OnnxStreamingPolicy(exported)
    for frame in frames(policy._tokens.maxlen, seed=5):
        policy.observe(policy.preprocess(frame)[0])
    goals = policy.preprocess(np.stack(frames(2, seed=6)))
    cond = policy.context(goals)
    noise = np.random.default_rng(0).standard_normal((2, 8, 8, 2)).astype(np.float32)
    expected = exported.sample(cond, 8, 2, noise=noise, guidance=2.5,
                               cond_masked=np.repeat(policy.context(None), 2, axis=0))
    np.testing.assert_allclose(policy.sample(cond, 8, 2, noise=noise, guidance=2.5), expected, atol=1e-6)


def test_onnxruntime_workers_do_not_spin(onnx_exports):
    """Spinning intra-op workers made the 2-thread tick 2.8x slower on 2 cores (OnnxPiece)."""
    for exported in onnx_exports.values():
        for name, piece in exported.pieces.items():
            entry = piece.session.get_session_options().get_session_config_entry(
                "session.intra_op.allow_spinning")
            assert entry == "0", name


@pytest.mark.parametrize("spacing", [1, 2])
def test_streaming_policy_equals_the_pytorch_one(tiny_models, onnx_exports, spacing):
    """context_spacing s: the ring keeps s T_o + 1 frames and the model sees every s-th, the
    newest last; equal to a PyTorch StreamingPolicy that observed only those frames."""
    model, exported = tiny_models[("cfm", True)], onnx_exports[("cfm", True)]
    camera = frames(9, seed=3)
    ours = runtime.OnnxStreamingPolicy(exported, context_spacing=spacing)
    needed = spacing * model.config.context_size + 1
    for i, frame in enumerate(camera):
        assert ours.ready == (i >= needed)
        ours.observe(ours.preprocess(frame)[0])
    seen = camera[-needed::spacing]
    reference = StreamingPolicy(model)
    for frame in seen:
        reference.observe(M.preprocess(frame, model.config.image_size)[0])
    goals = ours.preprocess(np.stack(frames(3, seed=4)))
    np.testing.assert_allclose(ours.context(goals), reference.context(torch.from_numpy(goals)).numpy(), atol=TOL)
    np.testing.assert_allclose(ours.context(None), reference.context(None).numpy(), atol=TOL)
    ours.reset()
    assert not ours.ready
    with pytest.raises(ValueError, match="context_spacing=0"):
        runtime.OnnxStreamingPolicy(exported, context_spacing=0)


def test_bad_manifests_are_named(onnx_exports, tmp_path):
    source = onnx_exports[("cfm", True)].folder
    manifest = json.loads((source / "manifest.json").read_text())
    for piece in manifest["pieces"].values():
        (tmp_path / piece["file"]).write_bytes((source / piece["file"]).read_bytes())
    cases = [({"config": {**manifest["config"], "context_size": "3"}}, "config.context_size='3'"),
             ({"config": {k: v for k, v in manifest["config"].items() if k != "objective"}}, "no field 'objective'"),
             ({"backend": "torchscript"}, "backend 'torchscript'"),
             ({"pieces": {k: v for k, v in manifest["pieces"].items() if k != "depth"}}, r"pieces \['depth'\] missing"),
             ({"format": "other/1"}, "format 'other/1'")]
    for change, message in cases:
        (tmp_path / "manifest.json").write_text(json.dumps({**manifest, **change}))
        with pytest.raises(ValueError, match=message):
            runtime.OnnxFlowNav(tmp_path)
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    (tmp_path / manifest["pieces"]["velocity"]["file"]).unlink()
    with pytest.raises(FileNotFoundError, match="velocity.onnx"):
        runtime.OnnxFlowNav(tmp_path)


# ---------------------------------------------------------------------------------------------
# Acceptance: the deploy loop with torch blocked, against the PyTorch model
# ---------------------------------------------------------------------------------------------


def test_deploy_loop_without_torch_gives_the_pytorch_commands(tmp_path):
    """The small FlowNav (with depth), exported to ONNX, navigates a recorded 4 Hz bag along a
    topological map in a subprocess that cannot import torch; its commands equal those of the
    PyTorch model run through the same loop, to 1e-4, tick by tick."""
    model = build_model("small", objective="cfm", use_depth=True)
    export_model(model, tmp_path / "export", "onnx")
    camera = frames(24, seed=21, size=(120, 160))
    times = [0.25 * k for k in range(len(camera))]
    topic = "oakd/rgb/preview/image_raw/compressed"
    write_camera_bag(tmp_path / "bag", camera, times, "/" + topic)
    TopoMap(camera[::4]).save(tmp_path / "map")
    overrides = {"image_topic": topic, "max_v": 0.5, "max_w": 1.0, "close_threshold": 1e3, "threads": 1}
    args = ["dry-run", str(tmp_path / "bag"), "--mode", "navigate", "--checkpoint", str(tmp_path / "export"),
            "--topomap", str(tmp_path / "map")] + [a for k, v in overrides.items() for a in ("-p", f"{k}:={v}")]
    script = BLOCK_TORCH + textwrap.dedent(f"""
        from flownav_minimal.deploy.__main__ import main
        code = main({args!r})
        assert "torch" not in sys.modules and "onnxruntime" in sys.modules, sorted(sys.modules)
        sys.exit(code)
    """)
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    rows = [line.split(",") for line in run.stdout.strip().splitlines()]
    assert rows[0] == ["time_s", "v", "w", "reason", "closest_node", "reached", "published"]

    params = DeployParams(checkpoint=str(tmp_path / "export"), topomap=str(tmp_path / "map"), **overrides)
    ticks = reference_ticks(model, tmp_path, params)
    assert len(rows) - 1 == len(ticks) == len(camera)
    moving = 0
    for row, tick in zip(rows[1:], ticks):
        c = tick.result.command
        closest = "" if tick.result.closest_node is None else str(tick.result.closest_node)
        assert row[3] == c.reason and row[4] == closest
        assert abs(float(row[1]) - c.v) <= TOL and abs(float(row[2]) - c.w) <= TOL, (row, c)
        moving += not c.is_zero
    assert moving >= 15  # the commands compared are real motion, not zeros


def test_bench_prints_a_record_per_thread_count(onnx_exports, capsys):
    """The robot-side latency command runs on an ONNX export without torch's help (the numbers
    themselves are the robot's; only the record is checked)."""
    from flownav_minimal.deploy.__main__ import main

    folder = str(onnx_exports[("cfm", True)].folder)
    assert main(["bench", folder, "--threads", "1", "2", "--repeats", "2", "--mode", "navigate", "--radius", "2"]) == 0
    records = [json.loads(line) for line in capsys.readouterr().out.strip().splitlines()]
    assert [r["threads"] for r in records] == [1, 2] and all(r["goals"] == 3 and r["ms_median"] > 0 for r in records)
    assert records[0]["max_rate_hz"] == pytest.approx(1e3 / records[0]["ms_median"], rel=0.01)
