"""Shared fixtures for the model and checkpoint tests.

Models are built from the "tiny" preset wherever the test does not need real sizes. The tiny
preset's depth encoder comes from depth_source="random", which warns loudly on purpose (see
`test_random_depth_warns_loudly`); `build_model` silences that one warning, nothing else.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from flownav_minimal.data import write_trajectory
from flownav_minimal.model import FlowNav, FlowNavConfig
from flownav_minimal.weights import build

# The paper's four systems as (objective, use_depth).
VARIANTS = [("cfm", True), ("cfm", False), ("ddpm", True), ("ddpm", False)]
VARIANT_IDS = ["flownav", "flownav-no-depth", "nomad-depth", "nomad"]

# Key/shape manifests of the official NoMaD and FlowNav checkpoints (no weights; see the README
# in that folder), committed so that every clone runs the tests that compare against them.
UPSTREAM_DIR = Path(__file__).resolve().parent / "fixtures" / "upstream"

RANDOM_DEPTH_WARNING = r"(?s).*RANDOM INIT"  # matched against the start of the message


def pytest_configure(config):
    """One intra-op thread by default: the test models are tiny, and on a busy 2-core machine
    torch's spinning worker threads made them up to 10x slower. FLOWNAV_TEST_THREADS overrides."""
    torch.set_num_threads(int(os.environ.get("FLOWNAV_TEST_THREADS", "1")))


def build_model(preset: str = "tiny", seed: int | None = 0, **overrides) -> FlowNav:
    """FlowNav from a preset (h from its depth_source, `weights.build`), seeded, in eval mode,
    with the random-depth warning silenced."""
    config = FlowNavConfig.preset(preset, **overrides)
    if seed is not None:
        torch.manual_seed(seed)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=RANDOM_DEPTH_WARNING, category=UserWarning)
        model = build(config)
    return model.eval()


def make_inputs(config: FlowNavConfig, batch: int = 2, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Seeded normalised-looking inputs: obs (B, 3*(T_o+1), H, W), goal (B, 3, H, W)."""
    g = torch.Generator().manual_seed(seed)
    width, height = config.image_size
    obs = torch.randn(batch, 3 * (config.context_size + 1), height, width, generator=g)
    goal = torch.randn(batch, 3, height, width, generator=g)
    return obs, goal


@pytest.fixture(scope="session")
def tiny_models() -> dict[tuple[str, bool], FlowNav]:
    """One tiny model per variant, seeded, eval mode. Tests must not modify their weights."""
    return {(obj, depth): build_model("tiny", objective=obj, use_depth=depth) for obj, depth in VARIANTS}


@pytest.fixture
def model_factory():
    """`build_model` as a fixture, for tests that want a fresh model they may change."""
    return build_model


@pytest.fixture(scope="session")
def upstream_dir() -> Path:
    """The folder with manifest_{nomad,flownav}.json and manifest_summary.json (tests/fixtures)."""
    needed = ["manifest_nomad.json", "manifest_flownav.json", "manifest_summary.json"]
    missing = [name for name in needed if not (UPSTREAM_DIR / name).is_file()]
    assert not missing, f"{UPSTREAM_DIR} lacks {missing}: they are committed with the tests"
    return UPSTREAM_DIR


def write_tiny_dataset(folder: Path, n_traj: int = 6, length: int = 16, size: int = 32, seed: int = 0) -> Path:
    """A GNM dataset folder (layout b of data.load_data_config): gently curving drives at
    0.25 m per frame with random-noise frames; the seeded 80/20 split gives 4 train, 2 test."""
    rng = np.random.default_rng(seed)
    for i in range(n_traj):
        yaw = np.cumsum(np.full(length, rng.uniform(-0.3, 0.3)))
        position = np.cumsum(0.25 * np.stack([np.cos(yaw), np.sin(yaw)], axis=1), axis=0)
        frames = [rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for _ in range(length)]
        write_trajectory(folder / f"traj_{i}", frames, position, yaw)
    config = {"name": "synthetic", "metric_waypoint_spacing": 0.25}
    (folder / "data_config.yaml").write_text(yaml.safe_dump(config))
    return folder


def write_tiny_depth_anything(folder: Path, seed: int = 123) -> Path:
    """A tiny DepthAnythingForDepthEstimation matching the tiny preset's depth fields, saved
    with save_pretrained (what `from_pretrained` reads, as for Depth-Anything-V2-Small)."""
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config

    backbone = Dinov2Config(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, patch_size=8,
                            image_size=64, out_indices=[1, 2], reshape_hidden_states=False)
    config = DepthAnythingConfig(backbone_config=backbone, reassemble_hidden_size=32,
                                 reassemble_factors=[2, 1], neck_hidden_sizes=[16, 32],
                                 fusion_hidden_size=16, head_hidden_size=8)
    torch.manual_seed(seed)
    DepthAnythingForDepthEstimation(config).eval().save_pretrained(folder)
    return folder


def load_depth_backbone_state(folder: Path) -> dict:
    """The backbone weights of a saved Depth-Anything folder."""
    from transformers import DepthAnythingForDepthEstimation

    backbone = DepthAnythingForDepthEstimation.from_pretrained(folder).backbone
    return {k: v.clone() for k, v in backbone.state_dict().items()}
