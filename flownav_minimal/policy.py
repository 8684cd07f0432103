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
"""

from __future__ import annotations

from collections import deque

import torch
from torch import Tensor

from .model import FlowNav


class StreamingPolicy:
    """Keeps the per-frame observation tokens of the context; encodes each frame once.

    model: a FlowNav in eval mode. Frames arrive already normalised (see model.preprocess).
    """

    def __init__(self, model: FlowNav):
        self.model = model.eval()
        self.context_len = model.config.context_size + 1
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
        """True once T_o + 1 frames have been observed."""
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
        obs_tokens = torch.stack(list(self._tokens))[None]  # (1, T_o+1, D)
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
