"""Streaming inference: what the robot and the simulator run on every camera frame.

The plain `FlowNav.encode` re-encodes all T_o + 1 context frames on every call, as upstream
deployment does. A robot sees each frame T_o + 1 times, so `StreamingPolicy` encodes each new
frame once with f and keeps the last T_o + 1 observation tokens. The depth token and the goal
tokens depend on the current frame, so they are computed once per tick: the goal tokens for
all topological-map candidates in one batched call of g.

One tick, as data:

    frame (3, H, W) normalised --observe--> f once -> ring of T_o + 1 tokens (T_o+1, D)
    goals (N, 3, H, W)         --context--> g on concat(^io, goal_j), batched (N, D)
                                            h on ^io once                       (D,)
                                            F on N token sequences -> cond      (N, D)
    cond                       --distance-> f_d                                 (N,)
    cond[j]                    --sample---> K Euler / DDPM steps               (S, T_a, 2)

Its outputs equal those of `FlowNav.encode` on the same frames (a test checks it).

Context spacing. The model was trained on context frames `config.context_spacing` recorded
frames apart (the data's waypoint_spacing; GNM data is recorded at 4 Hz). A policy that observes
every frame at 4 Hz keeps the last spacing * T_o + 1 tokens and uses every spacing-th; at another
camera or control rate the stride in ticks is `context_stride(config, rate_hz)`.
"""

from __future__ import annotations

import contextlib
import copy
import logging
import math
import warnings
from collections import deque

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

from .model import FlowNav, FlowNavConfig

DATA_RATE_HZ = 4.0  # the frame rate of GNM data (and of this project's recordings)


def context_stride(config: FlowNavConfig, rate_hz: float, data_rate_hz: float = DATA_RATE_HZ) -> int:
    """Ticks between context frames for a policy observing at ``rate_hz``: the training data's
    spacing (config.context_spacing frames at data_rate_hz) in ticks, at least 1."""
    if not (rate_hz > 0 and math.isfinite(rate_hz)):
        raise ValueError(f"rate_hz={rate_hz!r}: must be a positive number")
    return max(1, round(config.context_spacing * rate_hz / data_rate_hz))


class StreamingPolicy:
    """Keeps the per-frame observation tokens of the context; encodes each frame once.

    model: a FlowNav in eval mode. Frames arrive already normalised (see model.preprocess).
    stride: observed frames between context frames (default config.context_spacing, for a
    policy that observes at the data's 4 Hz; see `context_stride`).
    """

    def __init__(self, model: FlowNav, stride: int | None = None):
        self.model = model.eval()
        self.stride = model.config.context_spacing if stride is None else int(stride)
        if self.stride < 1:
            raise ValueError(f"stride={stride!r}: must be a positive integer")
        self.context_len = model.config.context_size * self.stride + 1  # frames kept
        self._tokens: deque[Tensor] = deque(maxlen=self.context_len)  # each (D,)
        self._current: Tensor | None = None  # (3, H, W), the newest frame ^io
        self._depth: Tensor | None = None  # (D,), cached depth token of ^io

    def reset(self) -> None:
        """Forget the context, e.g. after the camera dropped out: it must refill."""
        self._tokens.clear()
        self._current = None
        self._depth = None

    @property
    def ready(self) -> bool:
        """True once T_o * stride + 1 frames have been observed."""
        return len(self._tokens) == self.context_len

    @torch.no_grad()
    def observe(self, frame: Tensor) -> None:
        """Encode one new normalised frame (3, H, W) with f and push it into the context."""
        if frame.ndim != 3 or frame.shape[0] != 3:
            raise ValueError(f"observe expects one normalised frame (3, H, W), got {tuple(frame.shape)}")
        self._tokens.append(self.model.encode_frames(frame[None])[0])
        self._current = frame
        self._depth = None

    def prime(self, frames: Tensor) -> None:
        """Observe several frames (T, 3, H, W), oldest first, in one batched call of f."""
        with torch.no_grad():
            tokens = self.model.encode_frames(frames)
        for token in tokens[-self.context_len :]:
            self._tokens.append(token)
        self._current = frames[-1]
        self._depth = None

    def _depth_token(self) -> Tensor | None:
        if self.model.depth is None:
            return None
        if self._depth is None:
            self._depth = self.model.encode_depth(self._current[None])[0]
        return self._depth

    @torch.no_grad()
    def context(self, goals: Tensor | None = None) -> Tensor:
        """The context ^ic for each goal candidate.

        goals (N, 3, H, W) normalised -> cond (N, D); goals None (exploration, goal masked,
        the goal encoder is not run) -> cond (1, D).
        """
        if not self.ready:
            raise RuntimeError(f"the context holds {len(self._tokens)} of {self.context_len} frames; "
                               "observe more frames first")
        obs_tokens = torch.stack(list(self._tokens)[:: self.stride])[None]  # (1, T_o+1, D)
        depth = self._depth_token()
        n = 1 if goals is None else goals.shape[0]
        obs_tokens = obs_tokens.expand(n, -1, -1)
        depth = None if depth is None else depth[None].expand(n, -1)
        if goals is None:
            mask = torch.ones(1, dtype=torch.bool, device=obs_tokens.device)
            return self.model.fuse(obs_tokens, depth, None, mask)
        current = self._current[None].expand(n, -1, -1, -1)
        goal_tokens = self.model.encode_goal(current, goals)  # (N, D), one batched call of g
        mask = torch.zeros(n, dtype=torch.bool, device=obs_tokens.device)
        return self.model.fuse(obs_tokens, depth, goal_tokens, mask)

    def distances(self, cond: Tensor) -> Tensor:
        """f_d on each context: (N, D) -> (N,)."""
        with torch.no_grad():
            return self.model.distance(cond)

    def sample(self, cond: Tensor, num_samples: int = 8, steps: int = 2,
               generator: torch.Generator | None = None, noise: Tensor | None = None) -> Tensor:
        """(B, D) -> waypoints (B, num_samples, T_a, 2); see FlowNav.sample."""
        return self.model.sample(cond, num_samples=num_samples, steps=steps, generator=generator,
                                 noise=noise)


# ---------------------------------------------------------------------------------------------
# Faster CPU inference: the same weights, fewer and cheaper kernel launches
# ---------------------------------------------------------------------------------------------


class MatmulConv1d(nn.Module):
    """A stride-1 Conv1d computed as unfold + one matmul (the same numbers).

    On the U-Net's short sequences (T_a = 8 and below) a convolution kernel launch costs more
    than the arithmetic; one addmm over the unfolded input is about twice as fast on a CPU.
    """

    def __init__(self, conv: nn.Conv1d):
        super().__init__()
        if conv.stride != (1,) or conv.dilation != (1,) or conv.groups != 1:
            raise ValueError("MatmulConv1d replaces stride-1, undilated, ungrouped convolutions only")
        self.kernel_size = conv.kernel_size[0]
        self.padding = conv.padding[0]
        c_out = conv.out_channels
        # (C_out, C_in, k) -> (k * C_in, C_out), matching the unfolded layout below.
        self.register_buffer("weight", conv.weight.detach().permute(2, 1, 0).reshape(-1, c_out).clone())
        bias = conv.bias.detach().clone() if conv.bias is not None else torch.zeros(c_out)
        self.register_buffer("bias", bias)

    def forward(self, x: Tensor) -> Tensor:
        B, C, L = x.shape  # (B, C_in, L)
        x = F.pad(x, (self.padding, self.padding)).transpose(1, 2)  # (B, L + 2p, C_in)
        L_out = x.shape[1] - self.kernel_size + 1
        cols = torch.cat([x[:, i : i + L_out] for i in range(self.kernel_size)], dim=2)  # (B, L_out, k*C_in)
        out = torch.addmm(self.bias, cols.reshape(B * L_out, -1), self.weight)  # (B*L_out, C_out)
        return out.view(B, L_out, -1).transpose(1, 2)  # (B, C_out, L_out)


def _swap_convs(module: nn.Module) -> None:
    for name, child in module.named_children():
        if isinstance(child, nn.Conv1d) and child.stride == (1,) and child.groups == 1:
            setattr(module, name, MatmulConv1d(child))
        else:
            _swap_convs(child)


def accelerate(model: FlowNav) -> FlowNav:
    """An inference-only copy of `model` that runs the same computation faster on a CPU.

    - the U-Net's convolutions become unfold + matmul (`MatmulConv1d`);
    - EfficientNet's memory-efficient Swish (a custom autograd function, useful only when
      training) becomes the plain one;
    - f, g, h and the U-Net are traced with torch.jit and frozen (constants folded, fewer
      Python calls per tick), once per input shape.
    Outputs match the original to float32 rounding (a test checks 1e-4). The original model
    is not changed.
    """
    fast = copy.deepcopy(model).eval().requires_grad_(False)
    _swap_convs(fast.unet)
    for encoder in (fast.obs_encoder, fast.goal_encoder):
        encoder.net.set_swish(memory_efficient=False)
    fast.obs_encoder = _TracedPerShape(fast.obs_encoder)
    fast.goal_encoder = _TracedPerShape(fast.goal_encoder)
    if fast.depth is not None:
        fast.depth = _TracedPerShape(fast.depth)
    fast.unet = _TracedPerShape(fast.unet)
    return fast


class _TracedPerShape(nn.Module):
    """Calls a module through a frozen torch.jit trace made for each new set of input shapes."""

    def __init__(self, module: nn.Module):
        super().__init__()
        self.module = module
        self._traces: dict[tuple, torch.jit.ScriptModule] = {}

    def forward(self, *args: Tensor) -> Tensor:
        key = tuple((tuple(a.shape), a.dtype) for a in args)
        if key not in self._traces:
            with torch.no_grad(), warnings.catch_warnings(), quiet_attribute_scan():
                warnings.simplefilter("ignore", torch.jit.TracerWarning)
                traced = torch.jit.trace(self.module, args, check_trace=False)
                self._traces[key] = torch.jit.freeze(traced)
        return self._traces[key](*args)


class _NotLossType(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return not record.getMessage().startswith("`loss_type=")


@contextlib.contextmanager
def quiet_attribute_scan():
    """Silence the two notices that torch.jit's attribute scan draws from transformers while a
    module is traced or exported, and nothing else.

    torch.jit.trace (and the TorchScript ONNX exporter) read every attribute of every submodule
    (torch._jit_internal.module_has_exports: getattr over dir(module)). On h, a transformers
    Dinov2Backbone, that reads two properties nothing here uses: the deprecated alias
    `is_gradient_checkpointing` (a FutureWarning) and `loss_function`, which logs "`loss_type=None`
    was set in the config but it is unrecognized" (a backbone has no loss). Neither is about
    this model, and a newcomer reads both as errors.
    """
    logger, notice = logging.getLogger("transformers.modeling_utils"), _NotLossType()
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="`is_gradient_checkpointing` is deprecated",
                                category=FutureWarning)
        logger.addFilter(notice)
        try:
            yield
        finally:
            logger.removeFilter(notice)
