"""The deploy nodes on PyTorch: a checkpoint on a CPU (traced) or an accelerator, or a
TorchScript export. Imported only when the parameters name one of these; an ONNX export runs
without torch (runtime.py)."""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor

from ..export import load_exported
from ..model import FlowNav, Sampler
from ..policy import SamplingMixin, accelerate
from ..runs import resolve_checkpoint
from ..weights import load_flownav


class DeviceFlowNav(SamplingMixin):
    """A FlowNav on an accelerator behind the CPU-tensor interface that `StreamingPolicy` and
    `Navigator` use (`policy.PolicyNetwork`): inputs move to the device for each network,
    results come back to the CPU, and the sampler (`model.Sampler` through `policy.SamplingMixin`,
    its loop on the CPU, each velocity call on the device) still draws its noise on the CPU from
    the navigator's generator."""

    def __init__(self, model: FlowNav, device: str | torch.device):
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.config = model.config
        scheduler = model.noise_scheduler if self.config.objective == "ddpm" else None
        self.sampler = Sampler(self.config, scheduler)

    def _run(self, fn, *args: Tensor | None) -> Tensor:
        with torch.no_grad():
            return fn(*(None if a is None else a.to(self.device) for a in args)).cpu()

    def encode_frames(self, frames: Tensor) -> Tensor:
        return self._run(self.model.encode_frames, frames)

    def encode_goal(self, current: Tensor, goal: Tensor) -> Tensor:
        return self._run(self.model.encode_goal, current, goal)

    def encode_depth(self, current: Tensor) -> Tensor:
        return self._run(self.model.encode_depth, current)

    def fuse(self, obs_tokens, depth_token, goal_token, goal_mask) -> Tensor:
        return self._run(self.model.fuse, obs_tokens, depth_token, goal_token, goal_mask)

    def distance(self, cond: Tensor) -> Tensor:
        return self._run(self.model.distance, cond)

    def velocity(self, a_t: Tensor, t: Tensor, cond: Tensor) -> Tensor:
        return self._run(self.model.velocity, a_t, t, cond)


def load_torch_model(path: Path, device: str = "cpu", threads: int = 0, jit: bool = True):
    """A TorchScript export folder -> export.ExportedFlowNav; a checkpoint file, a run
    directory or its checkpoints/latest -> FlowNav (accelerated on a CPU when jit,
    DeviceFlowNav elsewhere)."""
    if threads:
        torch.set_num_threads(threads)
    if (path / "manifest.json").is_file():
        return load_exported(path, device, threads or None)
    checkpoint = resolve_checkpoint(path)
    model = load_flownav(checkpoint)
    bad = [name for name, t in model.state_dict().items() if t.is_floating_point() and not torch.isfinite(t).all()]
    if bad:  # a diverged run's weights would drive the robot with nan commands
        raise ValueError(f"checkpoint {checkpoint}: {len(bad)} weight tensor(s) hold inf or nan (first {bad[0]!r})")
    if torch.device(device).type != "cpu":
        return DeviceFlowNav(model, device)
    return accelerate(model) if jit else model
