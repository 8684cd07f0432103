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

What it calls on its model is written down as `PolicyNetwork`: FlowNav, its accelerated copy
(`accelerate`), an export (export.ExportedFlowNav) and a FlowNav on an accelerator
(deploy.torch_backend.DeviceFlowNav) each implement it, and sample with their own
`model.Sampler` (the last two through `SamplingMixin`). deploy/runtime.py's OnnxFlowNav is its
numpy counterpart.

Context spacing. The model was trained on context frames `config.context_spacing` recorded
frames apart (the data's waypoint_spacing; GNM data is recorded at 4 Hz). A policy that observes
every frame at 4 Hz keeps the last spacing * T_o + 1 tokens and uses every spacing-th; at another
camera or control rate the stride in ticks is `context_stride(config, rate_hz)`.
"""

from __future__ import annotations

import contextlib
import copy
import math
import warnings
from collections import deque
from typing import Protocol, runtime_checkable

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

from .model import (
    ConditionalUnet1D,
    Downsample1d,
    FlowNav,
    FlowNavConfig,
    Sampler,
    Upsample1d,
    check_guidance,
    euler_grid,
)

DATA_RATE_HZ = 4.0  # the frame rate of GNM data (and of this project's recordings)


def context_stride(config: FlowNavConfig, rate_hz: float, data_rate_hz: float = DATA_RATE_HZ) -> int:
    """Ticks between context frames for a policy observing at ``rate_hz``: the training data's
    spacing (config.context_spacing frames at data_rate_hz) in ticks, at least 1."""
    if not (rate_hz > 0 and math.isfinite(rate_hz)):
        raise ValueError(f"rate_hz={rate_hz!r}: must be a positive number")
    return max(1, round(config.context_spacing * rate_hz / data_rate_hz))


@runtime_checkable
class PolicyNetwork(Protocol):
    """The members `StreamingPolicy` uses, and nothing else (N frames, B contexts, D tokens):

        config                 a FlowNavConfig: context_size T_o, context_spacing, use_depth
                               (whether there is a depth token ^id; the one place it is asked)
        eval()                 the network in inference mode (returned)
        encode_frames(frames)  f: (N, 3, H, W) -> (N, D) observation tokens
        encode_goal(current, goal)
                               g on concat(^io, ^go): (N, 3, H, W) each -> (N, D) goal tokens
        encode_depth(current)  h: (N, 3, H, W) -> (N, D) depth tokens; called only with use_depth
        fuse(obs_tokens, depth_token, goal_token, goal_mask)
                               F: (B, T_o+1, D), (B, D) or None (no depth), (B, D) or None
                               (every goal masked), (B,) bool, True = masked -> ^ic (B, D)
        distance(cond)         f_d: (B, D) -> (B,)
        sample(cond, num_samples, steps, generator, noise)
                               (B, D), S, K, torch.Generator or None, (B, S, T_a, 2) or None
                               -> waypoints (B, S, T_a, 2); see FlowNav.sample

    Tensors are torch tensors on the CPU (FlowNav: on its own device).
    """

    config: FlowNavConfig

    def eval(self) -> PolicyNetwork: ...

    def encode_frames(self, frames: Tensor) -> Tensor: ...

    def encode_goal(self, current: Tensor, goal: Tensor) -> Tensor: ...

    def encode_depth(self, current: Tensor) -> Tensor: ...

    def fuse(self, obs_tokens: Tensor, depth_token: Tensor | None, goal_token: Tensor | None,
             goal_mask: Tensor) -> Tensor: ...

    def distance(self, cond: Tensor) -> Tensor: ...

    def sample(self, cond: Tensor, num_samples: int, steps: int, generator: torch.Generator | None = None,
               noise: Tensor | None = None, guidance: float = 1.0,
               cond_masked: Tensor | None = None) -> Tensor: ...


class SamplingMixin:
    """`eval`, `sample` and `waypoints` for a `PolicyNetwork` that is no FlowNav module but has
    FlowNav's `velocity` (export.ExportedFlowNav, deploy.torch_backend.DeviceFlowNav): it sets
    `self.sampler`, its own `model.Sampler`, whose Euler / DDPM loop runs on `self.velocity`."""

    config: FlowNavConfig
    sampler: Sampler

    def eval(self) -> SamplingMixin:
        return self  # inference only: there is no training mode to leave

    def sample(self, cond: Tensor, num_samples: int = 8, steps: int = 10,
               generator: torch.Generator | None = None, noise: Tensor | None = None,
               euler_convention: str | None = None, return_normalized: bool = False,
               guidance: float = 1.0, cond_masked: Tensor | None = None) -> Tensor:
        """(B, D) -> waypoints (B, num_samples, T_a, 2), as FlowNav.sample."""
        return self.sampler(self.velocity, cond, num_samples, steps, generator, noise,
                            euler_convention, return_normalized, guidance, cond_masked)

    def waypoints(self, ndeltas: Tensor) -> Tensor:
        """Normalised deltas (..., T_a, 2) -> robot-frame waypoints (..., T_a, 2)."""
        return self.sampler.waypoints(ndeltas)


class StreamingPolicy:
    """Keeps the per-frame observation tokens of the context; encodes each frame once.

    model: a `PolicyNetwork` (a FlowNav, an accelerated or exported one), put in eval mode.
    Frames arrive already normalised (see model.preprocess).
    stride: observed frames between context frames (default config.context_spacing, for a
    policy that observes at the data's 4 Hz; see `context_stride`).
    """

    def __init__(self, model: PolicyNetwork, stride: int | None = None):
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
        if not self.model.config.use_depth:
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
               generator: torch.Generator | None = None, noise: Tensor | None = None,
               guidance: float = 1.0) -> Tensor:
        """(B, D) -> waypoints (B, num_samples, T_a, 2); see FlowNav.sample. guidance other
        than 1: classifier-free guidance (`model.guided`) from this context's goal-masked one."""
        masked = None if guidance == 1.0 else self.context(None).expand(cond.shape[0], -1)
        return self.model.sample(cond, num_samples=num_samples, steps=steps, generator=generator,
                                 noise=noise, guidance=guidance, cond_masked=masked)


# ---------------------------------------------------------------------------------------------
# Faster CPU inference: the same weights, fewer and cheaper kernel launches
# ---------------------------------------------------------------------------------------------


class MatmulConv1d(nn.Module):
    """A Conv1d (any kernel, stride and padding; no groups or dilation) on length-major
    activations (B, L, C), computed as one addmm over the unfolded input: the same numbers.

    On the U-Net's short sequences (T_a = 8 and below) a convolution kernel costs far more than
    its arithmetic (oneDNN's took 80-140 us per call at these sizes); a pad, an unfold (a
    view), one copy and one addmm cost a few microseconds each. `length` is the input's L, so
    that every size is a constant of the traced graph rather than shape arithmetic at run time.
    x (B, L, C_in) -> (B, L_out, C_out).
    """

    def __init__(self, conv: nn.Conv1d, length: int):
        super().__init__()
        if conv.dilation != (1,) or conv.groups != 1 or not isinstance(conv.padding[0], int):
            raise ValueError("MatmulConv1d replaces undilated, ungrouped convolutions with numeric padding")
        self.kernel_size, self.stride, self.padding = conv.kernel_size[0], conv.stride[0], conv.padding[0]
        self.c_in, self.c_out = conv.in_channels, conv.out_channels
        self.length_out = (length + 2 * self.padding - self.kernel_size) // self.stride + 1
        # (C_out, C_in, k) -> (C_in * k, C_out), the layout of the unfolded rows below.
        self.register_buffer("weight", conv.weight.detach().reshape(self.c_out, -1).t().contiguous())
        bias = conv.bias.detach().clone() if conv.bias is not None else torch.zeros(self.c_out)
        self.register_buffer("bias", bias)

    def forward(self, x: Tensor) -> Tensor:  # (B, L, C_in) -> (B, L_out, C_out)
        if self.kernel_size == 1 and self.stride == 1 and self.padding == 0:
            rows = x.reshape(-1, self.c_in)  # (B*L, C_in)
        else:
            x = F.pad(x, (0, 0, self.padding, self.padding))  # (B, L + 2p, C_in)
            rows = x.unfold(1, self.kernel_size, self.stride).reshape(-1, self.c_in * self.kernel_size)
        return torch.addmm(self.bias, rows, self.weight).view(-1, self.length_out, self.c_out)


class MatmulUpsample1d(nn.Module):
    """The U-Net's ConvTranspose1d(C, C, 4, stride 2, padding 1) on length-major activations, as
    one addmm: output 2m is x[m-1] W_3 + x[m] W_1, output 2m+1 is x[m] W_2 + x[m+1] W_0, so
    the rows (x[m-1], x[m], x[m+1]) times one (3 C_in, 2 C_out) matrix give both.
    x (B, L, C_in) -> (B, 2L, C_out).
    """

    def __init__(self, conv: nn.ConvTranspose1d, length: int):
        super().__init__()
        layout = (conv.kernel_size, conv.stride, conv.padding, conv.output_padding, conv.groups)
        if layout != ((4,), (2,), (1,), (0,), 1):
            raise ValueError("MatmulUpsample1d replaces ConvTranspose1d(kernel 4, stride 2, padding 1) only")
        w = conv.weight.detach()  # (C_in, C_out, 4)
        self.c_in, self.c_out, self.length = w.shape[0], w.shape[1], length
        self.length_out = 2 * length
        zero = torch.zeros_like(w[:, :, 0])
        self.register_buffer("weight", torch.cat([
            torch.cat([w[:, :, 3], zero], dim=1),  # x[m-1]: even outputs only
            torch.cat([w[:, :, 1], w[:, :, 2]], dim=1),  # x[m]: both
            torch.cat([zero, w[:, :, 0]], dim=1),  # x[m+1]: odd outputs only
        ], dim=0))  # (3 C_in, 2 C_out)
        bias = conv.bias.detach() if conv.bias is not None else torch.zeros(self.c_out)
        self.register_buffer("bias", torch.cat([bias, bias]))

    def forward(self, x: Tensor) -> Tensor:  # (B, L, C_in) -> (B, 2L, C_out)
        x = F.pad(x, (0, 0, 1, 1))  # (B, L + 2, C_in)
        rows = x.unfold(1, 3, 1).transpose(2, 3).reshape(-1, 3 * self.c_in)  # (B*L, 3 C_in)
        return torch.addmm(self.bias, rows, self.weight).view(-1, 2 * self.length, self.c_out)


class _MatmulConvBlock(nn.Module):
    """Conv1dBlock (conv -> GroupNorm -> Mish) on length-major activations (B, L, C)."""

    def __init__(self, block: nn.Module, length: int):
        super().__init__()
        conv, self.norm, _ = block.block
        self.conv = MatmulConv1d(conv, length)

    def forward(self, x: Tensor) -> Tensor:  # (B, L, C_in) -> (B, L, C_out)
        x = self.conv(x).transpose(1, 2)  # (B, C_out, L), GroupNorm's layout
        n = self.norm
        return F.mish(F.group_norm(x, n.num_groups, n.weight, n.bias, n.eps)).transpose(1, 2)


class _MatmulResBlock(nn.Module):
    """ConditionalResBlock1D on length-major activations, its FiLM computed outside (film: the
    block's slice of MatmulUnet1D.film, (B, C_out) or (B, 2 C_out) with cond_predict_scale)."""

    def __init__(self, res: nn.Module, length: int):
        super().__init__()
        self.first = _MatmulConvBlock(res.blocks[0], length)
        self.second = _MatmulConvBlock(res.blocks[1], length)
        conv = res.residual_conv
        self.residual = MatmulConv1d(conv, length) if isinstance(conv, nn.Conv1d) else nn.Identity()
        self.c_out, self.predict_scale = res.c_out, res.cond_predict_scale

    def forward(self, x: Tensor, film: Tensor) -> Tensor:  # (B, L, C_in), (B, F_i) -> (B, L, C_out)
        out = self.first(x)
        if self.predict_scale:
            out = film[:, None, : self.c_out] * out + film[:, None, self.c_out :]
        else:
            out = out + film[:, None]
        return self.second(out) + self.residual(x)


class MatmulUnet1D(nn.Module):
    """ConditionalUnet1D for inference at one action length T_a: the same weights and numbers
    (float32 rounding apart), in fewer and cheaper kernels.

    - activations stay length-major, (B, L, C), so that every convolution is one addmm
      (`MatmulConv1d`, `MatmulUpsample1d`) with no transposes around it;
    - the FiLM conditions of all residual blocks are one matrix product: each block's
      Mish -> Linear reads the same [time embedding, c], so their weights are stacked into one
      (E + D, sum of F_i) matrix; with the rows split by what they read,
      film = Mish(emb(t)) W_t + Mish(c) W_c + b, and a sampler whose c is fixed across steps
      computes Mish(c) W_c once (`film_context`) and one row per step (`film_time`).

    velocity(a_t, t, cond) = forward(a_t, t, cond) = body(a_t, film(t, cond)).
    """

    def __init__(self, unet: ConditionalUnet1D, length: int):
        super().__init__()
        self.time_embedding = unet.diffusion_step_encoder
        step_dim = unet.diffusion_step_encoder[1].in_features  # E
        blocks, L = [], length  # (original block, its length), in the order body reads the FiLM
        self.down = nn.ModuleList()
        for res1, res2, down in unet.down_modules:
            sample = self._resample(down.conv, L) if isinstance(down, Downsample1d) else nn.Identity()
            self.down.append(nn.ModuleList([self._res(res1, L), self._res(res2, L), sample]))
            blocks += [(res1, L), (res2, L)]
            L = getattr(sample, "length_out", L)
        self.mid = nn.ModuleList([self._res(res, L) for res in unet.mid_modules])
        blocks += [(res, L) for res in unet.mid_modules]
        self.up = nn.ModuleList()
        for res1, res2, up in unet.up_modules:
            sample = self._resample(up.conv, L) if isinstance(up, Upsample1d) else nn.Identity()
            self.up.append(nn.ModuleList([self._res(res1, L), self._res(res2, L), sample]))
            blocks += [(res1, L), (res2, L)]
            L = getattr(sample, "length_out", L)
        if L != length:
            raise ValueError(f"T_a={length} does not come back to itself through the U-Net's levels (got {L})")
        self.length = length
        self._final(unet.final_conv, L)
        # each block's Mish -> Linear(E + D, F_i), its outputs repeated `_film_repeat(L)` times
        linears = [(res.cond_encoder[1], self._film_repeat(n)) for res, n in blocks]
        weight = torch.cat([lin.weight.detach().repeat_interleave(r, dim=0) for lin, r in linears]).t()
        self.register_buffer("film_w_time", weight[:step_dim].contiguous())  # (E, sum F_i)
        self.register_buffer("film_w_cond", weight[step_dim:].contiguous())  # (D, sum F_i)
        self.register_buffer("film_b", torch.cat([lin.bias.detach().repeat_interleave(r) for lin, r in linears]))
        self.film_sizes = [lin.out_features * r for lin, r in linears]

    # the layout's parts: length-major (B, L, C) here, channel-major flattened in DenseUnet1D
    concat_dim = 2  # where a skip's channels join

    def _res(self, res: nn.Module, length: int) -> nn.Module:
        return _MatmulResBlock(res, length)

    def _resample(self, conv: nn.Module, length: int) -> nn.Module:
        return MatmulConv1d(conv, length) if isinstance(conv, nn.Conv1d) else MatmulUpsample1d(conv, length)

    def _final(self, final_conv: nn.Sequential, length: int) -> None:
        self.final = _MatmulConvBlock(final_conv[0], length)
        self.final_out = MatmulConv1d(final_conv[1], length)

    def _film_repeat(self, length: int) -> int:
        return 1  # a block's FiLM broadcasts over its positions

    def _enter(self, sample: Tensor) -> Tensor:
        return sample

    def _leave(self, x: Tensor) -> Tensor:
        return self.final_out(self.final(x))

    def film_time(self, t: Tensor) -> Tensor:
        """(N,) time -> (N, sum F_i): the time embedding's part of every FiLM, bias included."""
        return torch.addmm(self.film_b, F.mish(self.time_embedding(t)), self.film_w_time)

    def film_context(self, cond: Tensor) -> Tensor:
        """(N, D) context -> (N, sum F_i): the context's part of every FiLM."""
        return F.mish(cond) @ self.film_w_cond

    def body(self, sample: Tensor, film: Tensor) -> Tensor:
        """A_t (N, T_a, 2) and the FiLM of every block (N or 1, sum F_i) -> (N, T_a, 2)."""
        films = iter(film.split(self.film_sizes, dim=1))
        x, skips = self._enter(sample), []
        for res1, res2, down in self.down:
            x = res2(res1(x, next(films)), next(films))
            skips.append(x)
            x = down(x)
        for res in self.mid:
            x = res(x, next(films))
        for res1, res2, up in self.up:
            x = torch.cat([x, skips.pop()], dim=self.concat_dim)
            x = up(res2(res1(x, next(films)), next(films)))
        return self._leave(x)

    def forward(self, sample: Tensor, t: Tensor, cond: Tensor) -> Tensor:
        """(N, T_a, 2), (N,) or one time, (N, D) -> (N, T_a, 2), as ConditionalUnet1D."""
        t = t.reshape(-1).expand(sample.shape[0]) if t.numel() == 1 else t.reshape(sample.shape[0])
        return self.body(sample, self.film_time(t) + self.film_context(cond))


def sequence_matrix(conv: nn.Conv1d | nn.ConvTranspose1d, length: int) -> tuple[Tensor, Tensor, int]:
    """A convolution over a sequence of `length` positions as one dense matrix: on inputs
    flattened channel-major, x (N, C_in * L) -> x @ matrix + bias (N, C_out * L_out), the same
    numbers as `conv` (float32 rounding apart). The matrix is the convolution of the identity
    basis, so any kernel, stride, padding or transposition comes out right by construction.
    Returns (matrix (C_in * L, C_out * L_out), bias (C_out * L_out,), L_out)."""
    c_in = conv.in_channels
    with torch.no_grad():
        basis = torch.eye(c_in * length, dtype=conv.weight.dtype).view(c_in * length, c_in, length)
        out = conv._conv_forward(basis, conv.weight, None) if isinstance(conv, nn.Conv1d) else \
            F.conv_transpose1d(basis, conv.weight, None, conv.stride, conv.padding, conv.output_padding)
        c_out, l_out = out.shape[1:]
        bias = conv.bias.detach() if conv.bias is not None else torch.zeros(c_out, dtype=out.dtype)
        return out.reshape(c_in * length, c_out * l_out).contiguous(), bias.repeat_interleave(l_out), l_out


class _DenseResBlock(nn.Module):
    """ConditionalResBlock1D on channel-major flattened activations (N, C * L): each
    convolution one addmm (`sequence_matrix`), GroupNorm on the (N, C, L) view with no copy,
    and its FiLM already repeated over the L positions (film: (N or 1, C_out * L), twice that
    with cond_predict_scale)."""

    def __init__(self, res: nn.Module, length: int):
        super().__init__()
        (conv1, self.norm1, _), (conv2, self.norm2, _) = res.blocks[0].block, res.blocks[1].block
        self.c_out, self.length, self.predict_scale = res.c_out, length, res.cond_predict_scale
        self.width = res.c_out * length
        for name, conv in (("first", conv1), ("second", conv2), ("residual", res.residual_conv)):
            if isinstance(conv, nn.Conv1d):
                weight, bias, _ = sequence_matrix(conv, length)
                self.register_buffer(f"{name}_w", weight)
                self.register_buffer(f"{name}_b", bias)
        self.projects = isinstance(res.residual_conv, nn.Conv1d)

    def norm_mish(self, x: Tensor, norm: nn.GroupNorm) -> Tensor:
        # unflatten / flatten rather than view(-1, C, L): torch.jit.freeze mis-sized the -1
        # of the latter here (torch 2.13)
        x = F.group_norm(x.unflatten(1, (self.c_out, self.length)), norm.num_groups, norm.weight, norm.bias, norm.eps)
        return F.mish(x).flatten(1)

    def forward(self, x: Tensor, film: Tensor) -> Tensor:  # (N, C_in * L), film -> (N, C_out * L)
        out = self.norm_mish(torch.addmm(self.first_b, x, self.first_w), self.norm1)
        if self.predict_scale:
            out = torch.addcmul(film[:, self.width:], film[:, : self.width], out)
        else:
            out = out + film
        out = self.norm_mish(torch.addmm(self.second_b, out, self.second_w), self.norm2)
        return out + (torch.addmm(self.residual_b, x, self.residual_w) if self.projects else x)


class _DenseConv(nn.Module):
    """One convolution (`sequence_matrix`) on channel-major flattened activations."""

    def __init__(self, conv: nn.Conv1d | nn.ConvTranspose1d, length: int):
        super().__init__()
        weight, bias, self.length_out = sequence_matrix(conv, length)
        self.register_buffer("weight", weight)
        self.register_buffer("bias", bias)

    def forward(self, x: Tensor) -> Tensor:
        return torch.addmm(self.bias, x, self.weight)


class DenseUnet1D(MatmulUnet1D):
    """ConditionalUnet1D for inference at one action length T_a, as MatmulUnet1D (the same
    levels, FiLM and interface) but with every convolution over the whole sequence as one
    dense matrix (`sequence_matrix`) on channel-major flattened activations (N, C * L), and
    each block's FiLM repeated over its positions (channel c's at c * L .. c * L + L - 1).

    At T_a = 8 and below a sequence is a few hundred numbers per channel block, so a dense
    matrix replaces the pad, unfold, copy and transposes around each convolution and the copy
    inside GroupNorm; it costs more multiply-accumulates (at L = 8 a 3-tap convolution's matrix
    is 8 / 3 times its kernel) and more weight memory. Measured side by side on this project's
    2-core CPU (one thread, beside a training run; fastest of 25): one U-Net evaluation of 8
    samples took 0.73 of MatmulUnet1D's time with the small config's widths (32, 64, 128; 8.5 MB
    of matrices) and 1.23 with the paper's (64, 128, 256), so `accelerate` takes it while its
    weights stay within DENSE_UNET_BYTES. In whole streaming ticks (fastest of 30): the small
    NoMaD at K = 10 0.64 of the time (median 0.78); the small FlowNav at K = 2, with two
    evaluations, the same within the noise (0.97, median 1.07).
    """

    concat_dim = 1  # channel-major: the skip's channels follow

    def _res(self, res: nn.Module, length: int) -> nn.Module:
        return _DenseResBlock(res, length)

    def _resample(self, conv: nn.Module, length: int) -> nn.Module:
        return _DenseConv(conv, length)

    def _final(self, final_conv: nn.Sequential, length: int) -> None:
        conv, self.final_norm, _ = final_conv[0].block
        self.final, self.final_out = _DenseConv(conv, length), _DenseConv(final_conv[1], length)
        self.final_channels = conv.out_channels

    def _film_repeat(self, length: int) -> int:
        return length

    def _enter(self, sample: Tensor) -> Tensor:
        return sample.transpose(1, 2).flatten(1)  # (N, 2 T_a), channel-major

    def _leave(self, x: Tensor) -> Tensor:
        n = self.final_norm
        x = F.group_norm(self.final(x).unflatten(1, (self.final_channels, self.length)), n.num_groups,
                         n.weight, n.bias, n.eps)
        return self.final_out(F.mish(x).flatten(1)).unflatten(1, (-1, self.length)).transpose(1, 2)

    def weight_bytes(self) -> int:
        return sum(b.numel() * b.element_size() for b in self.buffers())


DENSE_UNET_BYTES = 16 * 2**20  # DenseUnet1D's weights up to this (the small config's: 8.5 MB);
# chosen on a CPU with 32 MB of L3 cache: one with far less (a Raspberry Pi's 1 MB L2) may
# read the matrices from memory on every evaluation, and may be faster with a lower bound


class EulerGraph(nn.Module):
    """The whole CFM sampler of one tick, eq. (15) K times, as one module to trace: the
    context's FiLM part once, then per step the time's part (a constant of the graph: t is on
    the fixed grid) and one U-Net body. The same arithmetic as `model.euler` on the U-Net.

    x0 (B*S, T_a, 2), cond (B, D) -> A_1 (B*S, T_a, 2); the S samples of a context adjacent.
    """

    def __init__(self, unet: MatmulUnet1D, grid: Tensor, num_samples: int):
        super().__init__()
        self.unet, self.num_samples = unet, num_samples
        self.register_buffer("grid", grid.clone())  # (K + 1,) or (K,) Euler grid points

    def forward(self, x0: Tensor, cond: Tensor) -> Tensor:
        film_c = self.unet.film_context(cond).repeat_interleave(self.num_samples, dim=0)  # (B*S, sum F_i)
        x = x0
        for i in range(self.grid.shape[0] - 1):
            t0, t1 = self.grid[i], self.grid[i + 1]
            film = film_c + self.unet.film_time(t0.reshape(1))  # (B*S, sum F_i)
            x = x + (t1 - t0) * self.unet.body(x, film)
        return x


class GuidedEulerGraph(EulerGraph):
    """EulerGraph with classifier-free guidance (`model.guided`): per step one U-Net body on
    the goal's and the goal-masked context's rows together, v_masked + w (v_goal - v_masked).

    x0 (B*S, T_a, 2), cond and cond_masked (B, D) -> A_1 (B*S, T_a, 2).
    """

    def __init__(self, unet: MatmulUnet1D, grid: Tensor, num_samples: int, guidance: float):
        super().__init__(unet, grid, num_samples)
        self.guidance = float(guidance)

    def forward(self, x0: Tensor, cond: Tensor, cond_masked: Tensor) -> Tensor:
        film_c = self.unet.film_context(torch.cat([cond, cond_masked])).repeat_interleave(self.num_samples, dim=0)
        x = x0
        for i in range(self.grid.shape[0] - 1):
            t0, t1 = self.grid[i], self.grid[i + 1]
            v_goal, v_masked = self.unet.body(torch.cat([x, x]), film_c + self.unet.film_time(t0.reshape(1))).chunk(2)
            x = x + (t1 - t0) * (v_masked + self.guidance * (v_goal - v_masked))
        return x


class DDPMGraph(nn.Module):
    """The whole DDPM sampler of one tick, eq. (1) K times, as one module to trace: diffusers'
    DDPMScheduler.step (epsilon prediction, clipped A_0, "fixed_small" variance) with its
    per-step scalars computed once from the scheduler, and the noise of every step drawn
    beforehand in the scheduler's order (so a seeded generator gives the same samples).

        A_0^ = clip((A_k - sqrt(1 - abar_k) eps) / sqrt(abar_k))
        A_{k-1} = c0_k A_0^ + c1_k A_k + sigma_k z_k

    x (B*S, T_a, 2) = A_K, cond (B, D), z (K, B*S, T_a, 2) -> A_0 (B*S, T_a, 2).
    """

    def __init__(self, unet: MatmulUnet1D, scheduler, num_samples: int):
        super().__init__()
        self.unet, self.num_samples = unet, num_samples
        self.clip = float(scheduler.config.clip_sample_range) if scheduler.config.clip_sample else None
        abar = scheduler.alphas_cumprod
        rows = []
        for t in scheduler.timesteps:
            prev = scheduler.previous_timestep(t)
            a_t = abar[t]
            a_prev = abar[prev] if prev >= 0 else scheduler.one
            beta_t, beta_prev = 1 - a_t, 1 - a_prev
            alpha_cur = a_t / a_prev
            variance = torch.clamp((1 - a_prev) / (1 - a_t) * (1 - alpha_cur), min=1e-20)
            rows.append([float(t), beta_t ** 0.5, a_t ** 0.5, a_prev ** 0.5 * (1 - alpha_cur) / beta_t,
                         alpha_cur ** 0.5 * beta_prev / beta_t, variance ** 0.5 if t > 0 else 0.0])
        self.register_buffer("steps", torch.tensor([[float(v) for v in r] for r in rows]))  # (K, 6)

    @staticmethod
    def supports(scheduler) -> bool:
        c = scheduler.config
        return c.prediction_type == "epsilon" and c.variance_type == "fixed_small" and not c.thresholding

    def forward(self, x: Tensor, cond: Tensor, z: Tensor) -> Tensor:
        film_c = self.unet.film_context(cond).repeat_interleave(self.num_samples, dim=0)  # (B*S, sum F_i)
        for k in range(self.steps.shape[0]):
            t, s_beta, s_alpha, c0, c1, sigma = self.steps[k]
            eps = self.unet.body(x, film_c + self.unet.film_time(t.reshape(1)))  # eps_theta(A_k, c, k)
            a0_hat = (x - s_beta * eps) / s_alpha  # A_0^, the clean action as now estimated
            if self.clip is not None:
                a0_hat = a0_hat.clamp(-self.clip, self.clip)
            x = c0 * a0_hat + c1 * x + sigma * z[k]  # A_{k-1}
        return x


class AcceleratedFlowNav(FlowNav):
    """What `accelerate` returns: a FlowNav whose networks are traced and frozen, and whose
    sampler runs all K steps in one traced graph (`EulerGraph` for CFM, `DDPMGraph` for DDPM
    with diffusers' epsilon / fixed_small scheduler, otherwise FlowNav's own loop)."""

    @property
    def captures_sampler(self) -> bool:
        """True where `sample` does not call `velocity`: K U-Net evaluations in one graph."""
        return self.config.objective == "cfm" or DDPMGraph.supports(self.sampler.noise_scheduler)

    @torch.no_grad()
    def sample(self, cond: Tensor, num_samples: int = 8, steps: int = 10,
               generator: torch.Generator | None = None, noise: Tensor | None = None,
               euler_convention: str | None = None, return_normalized: bool = False,
               guidance: float = 1.0, cond_masked: Tensor | None = None) -> Tensor:
        """FlowNav.sample: (B, D) -> waypoints (B, num_samples, T_a, 2), the same noise drawn.
        Guided DDPM (guidance other than 1) runs FlowNav's own loop."""
        if not self.captures_sampler or (guidance != 1.0 and self.config.objective != "cfm"):
            return super().sample(cond, num_samples, steps, generator, noise, euler_convention, return_normalized,
                                  guidance, cond_masked)
        B, T_a = cond.shape[0], self.config.len_traj_pred
        N = B * num_samples
        start = self.sampler.start_noise(cond, num_samples, generator, noise)  # CFM's A_0, DDPM's A_K (N, T_a, 2)
        if self.config.objective == "cfm":
            convention = euler_convention or self.config.euler_convention
            guided = guidance != 1.0
            args = (start, cond, check_guidance(guidance, cond, cond_masked)) if guided else (start, cond)
            key = ("cfm", B, num_samples, steps, convention, cond.dtype, float(guidance))
            if key not in self._sampler_graphs:
                grid = euler_grid(steps, convention, cond.device)
                graph = GuidedEulerGraph(self._matmul_unet, grid, num_samples, guidance) if guided else \
                    EulerGraph(self._matmul_unet, grid, num_samples)
                self._sampler_graphs[key] = _freeze_trace(graph, args)
        else:
            scheduler = self.sampler.inference_scheduler(steps)
            # diffusers draws one (N, T_a, 2) noise per step with k > 0, in this order.
            z = torch.stack([torch.randn((N, T_a, 2), generator=generator, device=cond.device, dtype=cond.dtype)
                             if k > 0 else torch.zeros((N, T_a, 2), device=cond.device, dtype=cond.dtype)
                             for k in scheduler.timesteps])  # (K, N, T_a, 2)
            key = ("ddpm", B, num_samples, steps, cond.dtype)
            args = (start, cond, z)
            if key not in self._sampler_graphs:
                self._sampler_graphs[key] = _freeze_trace(DDPMGraph(self._matmul_unet, scheduler, num_samples), args)
        # CFM's A_1, DDPM's A_0: the normalised deltas (B, num_samples, T_a, 2)
        trajectory = self._sampler_graphs[key](*args).view(B, num_samples, T_a, 2)
        return trajectory if return_normalized else self.waypoints(trajectory)


@contextlib.contextmanager
def torch_threads(threads: int):
    """torch's intra-op thread count set to `threads` inside, and back to what it was after."""
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def accelerate(model: FlowNav) -> AcceleratedFlowNav:
    """An inference-only copy of `model` that runs the same computation faster on a CPU.

    - the U-Net becomes `DenseUnet1D` (every convolution over the short sequence one dense
      matrix) or, where those matrices would exceed DENSE_UNET_BYTES, `MatmulUnet1D`
      (length-major activations, every convolution one addmm); either way all FiLM conditions
      are one matrix product;
    - CFM sampling runs its K Euler steps in one traced graph (`EulerGraph`, one per K);
    - f, g, h, F and the U-Net are traced with torch.jit and frozen (constants folded, fewer
      Python calls per tick), once per input shape (and, for F, per absent token).
    Outputs match the original to float32 rounding (a test checks 1e-4). The original model
    is not changed.
    """
    fast = copy.deepcopy(model).eval().requires_grad_(False)
    fast.__class__ = AcceleratedFlowNav  # the same module tree; only `sample` differs
    dense = DenseUnet1D(fast.unet, fast.config.len_traj_pred).eval()
    fast._matmul_unet = dense if dense.weight_bytes() <= DENSE_UNET_BYTES else \
        MatmulUnet1D(fast.unet, fast.config.len_traj_pred).eval()
    fast._sampler_graphs = {}
    fast.obs_encoder = _TracedPerShape(fast.obs_encoder)
    fast.goal_encoder = _TracedPerShape(fast.goal_encoder)
    if fast.depth is not None:
        embeddings = getattr(fast.depth.backbone, "embeddings", None)
        positions = getattr(embeddings, "position_embeddings", None)
        if hasattr(embeddings, "interpolate_pos_encoding") and positions is not None:
            width, height = fast.config.image_size
            p = fast.config.depth_patch_size
            embeddings.interpolate_pos_encoding = _FixedPositions(embeddings, height + (-height) % p,
                                                                  width + (-width) % p)
        fast.depth = _TracedPerShape(fast.depth)
    fast.transformer = _TracedPerShape(fast.transformer)
    fast.unet = _TracedPerShape(fast._matmul_unet)
    return fast


class _FixedPositions:
    """h's position embeddings for the one padded frame size the policy feeds it, computed once.

    h's embeddings (`model.DINOv2Embeddings`) resize its 37 x 37 grid of pretraining positions
    to the frame's 7 x 7 patches by bicubic interpolation (DINOv2's) on every call; held here
    once, a traced h does not repeat it on every tick. The result depends on the frame size
    only; other sizes still go to the original method."""

    def __init__(self, embeddings: nn.Module, height: int, width: int):
        self.original = embeddings.interpolate_pos_encoding
        patch_h, patch_w = embeddings.patch_embeddings.patch_size
        patches = (height // patch_h) * (width // patch_w)
        probe = torch.zeros(1, patches + 1, embeddings.position_embeddings.shape[-1])  # CLS + patches
        with torch.no_grad():
            self.value = self.original(probe, height, width).detach()  # (1, 1 + patches, C)
        self.size = (height, width)

    def __call__(self, embeddings: Tensor, height: int, width: int) -> Tensor:
        if (height, width) == self.size:
            return self.value
        return self.original(embeddings, height, width)


def _freeze_trace(module: nn.Module, args: tuple) -> torch.jit.ScriptModule:
    with torch.no_grad(), warnings.catch_warnings(), quiet_attribute_scan():
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        return torch.jit.freeze(torch.jit.trace(module.eval(), args, check_trace=False))


class _TracedPerShape(nn.Module):
    """Calls a module through a frozen torch.jit trace made for each new set of input shapes.

    An input given as None (F's depth token without depth, its goal token when every goal is
    masked) is left out of the trace, which takes tensors only: one trace per absent input."""

    def __init__(self, module: nn.Module):
        super().__init__()
        self.module = module
        self._traces: dict[tuple, torch.jit.ScriptModule] = {}

    def forward(self, *args: Tensor | None) -> Tensor:
        key = tuple(None if a is None else (tuple(a.shape), a.dtype) for a in args)
        given = tuple(a for a in args if a is not None)
        if key not in self._traces:
            self._traces[key] = _freeze_trace(_GivenOnly(self.module, [a is not None for a in args]), given)
        return self._traces[key](*given)


class _GivenOnly(nn.Module):
    """`module` called with the given tensors in their places and None in the others'."""

    def __init__(self, module: nn.Module, given: list[bool]):
        super().__init__()
        self.module, self.given = module, given

    def forward(self, *tensors: Tensor) -> Tensor:
        tensors = iter(tensors)
        return self.module(*(next(tensors) if given else None for given in self.given))


@contextlib.contextmanager
def quiet_attribute_scan():
    """Silence transformers' `is_gradient_checkpointing` FutureWarning while a module is traced
    or exported, and nothing else.

    torch.jit.trace (and the TorchScript ONNX exporter) read every attribute of every submodule
    (torch._jit_internal.module_has_exports: getattr over dir(module)). On h, a transformers
    Dinov2Backbone, that reads the deprecated alias `is_gradient_checkpointing`, a property that
    warns on every read; nothing here uses it, and a newcomer reads the warning as an error.
    The read is torch's, not ours, so the warning can only be silenced, here, around the scan.
    (The scan's other notice, `loss_function`'s "`loss_type=None` ... unrecognized" line, is
    removed at its cause: `model.official_dinov2` tells h that it has no loss.)
    """
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="`is_gradient_checkpointing` is deprecated",
                                category=FutureWarning)
        yield
