"""Make the robot tests' recorded drive: a tiny FlowNav (with depth) exported to ONNX, a 4 Hz
camera bag, a topological map, and the commands the PyTorch model gives on them.

    .venv/bin/python -m tests.robot.make_fixture DIR

.ci/run makes it with the main venv (torch) for the robot's Python 3.10 venv (no torch), whose
tests/robot/test_export_replay.py replays it. Under the main venv that test makes it itself.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import torch

from flownav_minimal import model as M
from flownav_minimal.deploy import DeployParams, RobotLoop, build_navigator
from flownav_minimal.deploy.replay import replay_bag
from flownav_minimal.export import export_model
from flownav_minimal.navigator import Navigator, TopoMap
from flownav_minimal.policy import StreamingPolicy

from ..conftest import build_model
from .fakes import frames, write_camera_bag

TOPIC = "oakd/rgb/preview/image_raw/compressed"


class TorchReference:
    """A PyTorch StreamingPolicy with numpy at its boundary and the runtime's noise draws, so
    that a Navigator runs it tick for tick as it runs the ONNX policy."""

    def __init__(self, model):
        self.policy = StreamingPolicy(model)
        self.model = model

    def preprocess(self, frames):
        return M.preprocess(frames, self.model.config.image_size).numpy()

    ready = property(lambda self: self.policy.ready)

    def reset(self):
        self.policy.reset()

    def observe(self, frame):
        self.policy.observe(torch.from_numpy(frame))

    def context(self, goals=None):
        return self.policy.context(None if goals is None else torch.from_numpy(goals)).numpy()

    def distances(self, cond):
        return self.policy.distances(torch.from_numpy(cond)).numpy()

    def sample(self, cond, num_samples=8, steps=2, generator=None, guidance=1.0):
        T_a = self.model.config.len_traj_pred
        noise = generator.standard_normal((cond.shape[0], num_samples, T_a, 2), dtype=np.float32)
        return self.policy.sample(torch.from_numpy(cond), num_samples, steps, noise=torch.from_numpy(noise),
                                  guidance=guidance).numpy()


def reference_ticks(model, folder: Path, params: DeployParams, mode: str = "navigate") -> list:
    """The replay of folder/bag through a Navigator on the PyTorch `model`, as the node runs it."""
    onnx_nav = build_navigator(params, mode)  # the map and settings the exported run gets
    nav = Navigator(TorchReference(model), params.robot(), onnx_nav.topomap, mode=mode, steps=params.steps,
                    num_samples=params.num_samples, close_threshold=params.close_threshold, seed=params.seed,
                    guidance=params.guidance)
    return replay_bag(folder / "bag", RobotLoop(nav, safety=params.safety()), params.image_topic, params.rate_hz)


def make_fixture(folder: Path, preset: str = "tiny", n_frames: int = 24) -> Path:
    folder = Path(folder)
    model = build_model(preset, objective="cfm", use_depth=True)
    export_model(model, folder / "export", "onnx")
    camera = frames(n_frames, seed=21, size=(120, 160))
    write_camera_bag(folder / "bag", camera, [0.25 * k for k in range(n_frames)], "/" + TOPIC)
    TopoMap(camera[::4]).save(folder / "map")
    overrides = {"image_topic": TOPIC, "max_v": 0.5, "max_w": 1.0, "close_threshold": 1e3, "threads": 1}
    params = DeployParams(checkpoint=str(folder / "export"), topomap=str(folder / "map"), **overrides)
    ticks = reference_ticks(model, folder, params)
    rows = [[t.result.command.reason, f"{t.result.command.v:.9f}", f"{t.result.command.w:.9f}"] for t in ticks]
    (folder / "reference.json").write_text(json.dumps({"overrides": overrides, "commands": rows}, indent=1))
    return folder


if __name__ == "__main__":
    print(make_fixture(Path(sys.argv[1])))
