"""The robot's runtime without torch: an exported FlowNav on ONNX Runtime, sampled in numpy.

A TurtleBot 4's Raspberry Pi runs this, with onnxruntime, numpy and OpenCV only. It reads
the folder that `python -m flownav_minimal export` writes (manifest.json and one ONNX graph
per piece, see export.py) and offers what `Navigator` calls:

    preprocess(frames)        uint8 (H, W, 3) or (N, H, W, 3) -> (N, 3, H, W) float32, as
                              model.preprocess: centre crop 4:3, INTER_AREA resize, ImageNet
    OnnxStreamingPolicy       StreamingPolicy's methods (observe, ready, reset, context,
                              distances, sample) on numpy arrays, each frame encoded once
    OnnxFlowNav.sample        K Euler steps (CFM, eq. 15) or K DDPM denoising steps (eq. 1),
                              the same arithmetic as FlowNav.sample / diffusers' DDPMScheduler

Random numbers come from a numpy Generator (anything with `standard_normal(size, dtype)`).
Tests check every piece against its PyTorch counterpart (tests/test_runtime.py) and run the
deploy loop with torch blocked from import.
"""

from __future__ import annotations

import json
import math
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

import cv2
import numpy as np

EXPORT_FORMAT = "flownav-minimal-export/1"
OBJECTIVES = ("cfm", "ddpm")
EULER_CONVENTIONS = ("k_evals", "upstream")
# ImageNet statistics and the 4:3 centre crop of model.py (kept equal there by a test).
IMAGENET_MEAN = np.array((0.485, 0.456, 0.406), dtype=np.float32)
IMAGENET_STD = np.array((0.229, 0.224, 0.225), dtype=np.float32)
CROP_ASPECT = 4.0 / 3.0


# ---------------------------------------------------------------------------------------------
# The exported model's configuration: the FlowNavConfig fields the runtime reads
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RuntimeConfig:
    """The fields of the exported FlowNavConfig that inference needs (manifest.json "config");
    the same names as FlowNavConfig, which this module cannot import (it imports torch)."""

    objective: str  # "cfm" (FlowNav) or "ddpm" (NoMaD)
    use_depth: bool  # the export has a depth piece
    context_size: int  # T_o; the model sees T_o + 1 frames
    len_traj_pred: int  # T_a
    image_size: tuple[int, int]  # (width, height)
    action_min: tuple[float, float]
    action_max: tuple[float, float]
    encoding_size: int  # D
    num_diffusion_iters: int  # DDPM training steps
    euler_convention: str  # "k_evals" (K evaluations) or "upstream" (K - 1)
    context_spacing: int = 1  # frames between context frames in the training data (1 if not exported)

    @classmethod
    def from_manifest(cls, config: Mapping[str, Any], source: str) -> "RuntimeConfig":
        values = {}
        for name, kind in (("objective", str), ("use_depth", bool), ("context_size", int),
                           ("len_traj_pred", int), ("image_size", tuple), ("action_min", tuple),
                           ("action_max", tuple), ("encoding_size", int),
                           ("num_diffusion_iters", int), ("euler_convention", str)):
            if name not in config:
                raise ValueError(f"{source}: config has no field {name!r}")
            value = config[name]
            if kind is tuple:
                value = tuple(value) if isinstance(value, (list, tuple)) and len(value) == 2 else None
            elif kind is int and (isinstance(value, bool) or not isinstance(value, int) or value < 0):
                value = None
            elif not isinstance(value, kind):
                value = None
            if value is None:
                raise ValueError(f"{source}: config.{name}={config[name]!r} is not a valid {kind.__name__}")
            values[name] = value
        if values["objective"] not in OBJECTIVES:
            raise ValueError(f"{source}: config.objective={values['objective']!r}: expected one of {OBJECTIVES}")
        if values["euler_convention"] not in EULER_CONVENTIONS:
            raise ValueError(f"{source}: config.euler_convention={values['euler_convention']!r}: "
                             f"expected one of {EULER_CONVENTIONS}")
        spacing = config.get("context_spacing", 1)
        if isinstance(spacing, bool) or not isinstance(spacing, int) or spacing < 1:
            raise ValueError(f"{source}: config.context_spacing={spacing!r} is not an integer >= 1")
        values["context_spacing"] = spacing
        values["image_size"] = tuple(int(v) for v in values["image_size"])
        values["action_min"] = tuple(float(v) for v in values["action_min"])
        values["action_max"] = tuple(float(v) for v in values["action_max"])
        return cls(**values)


# ---------------------------------------------------------------------------------------------
# Camera frames -> model input (model.preprocess in numpy)
# ---------------------------------------------------------------------------------------------


def crop_and_resize(image: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """uint8 (h, w, 3) -> centre crop to width:height = 4:3 -> INTER_AREA resize to
    image_size = (W, H): uint8 (H, W, 3). The same pixels as model.crop_and_resize."""
    h, w = image.shape[:2]
    if w > CROP_ASPECT * h:
        crop_w, crop_h = max(1, round(h * CROP_ASPECT)), h
    else:
        crop_w, crop_h = w, max(1, round(w / CROP_ASPECT))
    x0, y0 = (w - crop_w) // 2, (h - crop_h) // 2
    crop = np.ascontiguousarray(image[y0 : y0 + crop_h, x0 : x0 + crop_w])
    return cv2.resize(crop, tuple(image_size), interpolation=cv2.INTER_AREA)


def preprocess(frames: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """uint8 RGB (H, W, 3) or (N, H, W, 3) -> float32 (N, 3, height, width), ImageNet-normalised."""
    x = np.asarray(frames)
    if x.dtype != np.uint8:
        raise ValueError(f"preprocess expects uint8 RGB frames, got dtype {x.dtype}")
    if x.ndim == 3:
        x = x[None]
    if x.ndim != 4 or x.shape[-1] != 3:
        raise ValueError(f"preprocess expects (H, W, 3) or (N, H, W, 3), got {x.shape}")
    resized = np.stack([crop_and_resize(f, image_size) for f in x]).astype(np.float32) / 255.0
    return np.ascontiguousarray(((resized - IMAGENET_MEAN) / IMAGENET_STD).transpose(0, 3, 1, 2))


# ---------------------------------------------------------------------------------------------
# Samplers: Euler (CFM) and DDPM, in numpy
# ---------------------------------------------------------------------------------------------


def euler(velocity: Callable[[np.ndarray, np.ndarray], np.ndarray], x0: np.ndarray, steps: int,
          convention: str = "k_evals") -> np.ndarray:
    """dx = v(x, t) dt from t = 0 to 1, A_{t+delta} = A_t + delta v(t, A_t) (eq. 15), as
    model.euler: "k_evals" = K evaluations at t = k / K; "upstream" = K - 1 on linspace(0, 1, K).
    x0 (N, T_a, 2) float32; velocity(x (N, T_a, 2), t (N,) float32) -> (N, T_a, 2)."""
    if convention == "k_evals":
        if steps < 1:
            raise ValueError(f"Euler steps K={steps} must be >= 1")
        grid = np.linspace(0.0, 1.0, steps + 1, dtype=np.float32)
    elif convention == "upstream":
        if steps < 2:
            raise ValueError(f"the upstream convention needs K >= 2 grid points, got K={steps}")
        grid = np.linspace(0.0, 1.0, steps, dtype=np.float32)
    else:
        raise ValueError(f"unknown Euler convention {convention!r}; choose from {EULER_CONVENTIONS}")
    x = x0
    for t0, t1 in zip(grid[:-1], grid[1:]):
        x = x + (t1 - t0) * velocity(x, np.full(x.shape[0], t0, dtype=np.float32))
    return x


class DDPMSampler:
    """NoMaD's reverse process, eq. (1), with diffusers' DDPMScheduler arithmetic (the
    settings NoMaD trains with: squaredcos_cap_v2 betas, epsilon prediction, the estimate of the
    clean action A_0 clipped, fixed_small variance, "leading" timestep spacing; "trailing" too).

    scheduler: the `ddpm_scheduler` record of manifest.json (diffusers' config dict); a
    setting this class does not implement raises ValueError naming it.
    """

    SUPPORTED = {"beta_schedule": ("squaredcos_cap_v2",), "prediction_type": ("epsilon",),
                 "variance_type": ("fixed_small",), "timestep_spacing": ("leading", "trailing"),
                 "thresholding": (False,)}

    def __init__(self, scheduler: Mapping[str, Any], source: str = "ddpm_scheduler"):
        for name, allowed in self.SUPPORTED.items():
            value = scheduler.get(name, allowed[0])
            if value not in allowed:
                raise ValueError(f"{source}: {name}={value!r} is not supported (expected {allowed[0]!r})")
        self.num_train_timesteps = int(scheduler["num_train_timesteps"])
        self.clip_sample = bool(scheduler.get("clip_sample", True))
        self.clip_range = float(scheduler.get("clip_sample_range", 1.0))
        self.steps_offset = int(scheduler.get("steps_offset", 0))
        self.spacing = scheduler.get("timestep_spacing", "leading")
        N = self.num_train_timesteps
        alpha_bar = [math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2 for t in np.arange(N + 1) / N]
        betas = np.array([min(1 - alpha_bar[i + 1] / alpha_bar[i], 0.999) for i in range(N)], dtype=np.float32)
        self.alphas_cumprod = np.cumprod(np.float32(1.0) - betas, dtype=np.float32)  # abar_k

    def timesteps(self, steps: int) -> np.ndarray:
        """The K integer timesteps, descending, as diffusers' set_timesteps(K) gives them:
        "leading" k * (N // K) reversed, plus steps_offset; "trailing" round(N, N - N / K, ...)
        minus 1, which starts at the last trained step."""
        if not 1 <= steps <= self.num_train_timesteps:
            raise ValueError(f"DDPM steps K={steps} must be in 1..num_diffusion_iters={self.num_train_timesteps}")
        N = self.num_train_timesteps
        if self.spacing == "trailing":
            return np.round(np.arange(N, 0, -N / steps)).astype(np.int64) - 1
        return (np.arange(steps) * (N // steps))[::-1].astype(np.int64) + self.steps_offset

    def denoise(self, noise_pred: Callable[[np.ndarray, np.ndarray], np.ndarray], x: np.ndarray,
                steps: int, generator) -> np.ndarray:
        """From pure noise A_K (N, T_a, 2) to A_0 in K noise predictions; fresh noise for every
        step with k > 0 (diffusers' rule: every step but the last under "leading" spacing)
        comes from generator.standard_normal(shape, dtype=np.float32)."""
        timesteps = self.timesteps(steps)
        one = np.float32(1.0)
        for i, k in enumerate(timesteps):
            eps = noise_pred(x, np.full(x.shape[0], k, dtype=np.float32))
            k_prev = timesteps[i + 1] if i + 1 < len(timesteps) else -1
            abar = self.alphas_cumprod[k]
            abar_prev = self.alphas_cumprod[k_prev] if k_prev >= 0 else one
            beta_prod, beta_prod_prev = one - abar, one - abar_prev
            alpha_t = abar / abar_prev
            beta_t = one - alpha_t
            trajectory_hat = (x - beta_prod ** np.float32(0.5) * eps) / abar ** np.float32(0.5)  # A_0^, estimated
            if self.clip_sample:
                trajectory_hat = np.clip(trajectory_hat, -self.clip_range, self.clip_range)
            mean = (abar_prev ** np.float32(0.5) * beta_t / beta_prod) * trajectory_hat \
                + (alpha_t ** np.float32(0.5) * beta_prod_prev / beta_prod) * x
            if k > 0:
                variance = max(beta_prod_prev / beta_prod * beta_t, np.float32(1e-20))
                z = np.asarray(generator.standard_normal(x.shape, dtype=np.float32), dtype=np.float32)  # z_k
                mean = mean + np.float32(variance) ** np.float32(0.5) * z
            x = mean.astype(np.float32)
        return x


# ---------------------------------------------------------------------------------------------
# The exported model on ONNX Runtime
# ---------------------------------------------------------------------------------------------


def read_manifest(folder: str | Path) -> dict:
    """manifest.json of an export folder, checked for its format; one-line errors."""
    path = Path(folder) / "manifest.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not an exported model (no manifest.json); "
                                "write one with `python -m flownav_minimal export`")
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != EXPORT_FORMAT:
        got = manifest.get("format") if isinstance(manifest, dict) else None
        raise ValueError(f"{path}: format {got!r}, expected {EXPORT_FORMAT!r}")
    for name in ("backend", "config", "pieces"):
        if name not in manifest:
            raise ValueError(f"{path}: no field {name!r}")
    return manifest


class OnnxPiece:
    """One ONNX graph under onnxruntime: numpy arrays in (by the manifest's input names),
    the first output out."""

    def __init__(self, path: Path, inputs: list[str], providers=("CPUExecutionProvider",),
                 threads: int | None = None):
        import onnxruntime as ort  # the one heavy dependency of the robot runtime

        if not path.is_file():
            raise FileNotFoundError(f"{path}: piece listed in manifest.json is missing")
        options = ort.SessionOptions()
        if threads:
            options.intra_op_num_threads = int(threads)
            options.inter_op_num_threads = 1
        # onnxruntime's intra-op workers spin between the tick's many small graph calls, which on a
        # two-core robot computer starves the caller. The small FlowNav's streaming explore tick
        # (K = 2, 8 samples), spinning against not, side by side on this project's 2-core machine:
        # this runtime 46.5-54.6 against 20.7-20.8 ms at 2 threads, 19.9-21.0 against 20.1-20.2 ms
        # at 1; export.ExportedFlowNav 82.0-85.0 against 30.5-32.0 ms at 2 threads.
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        self.session = ort.InferenceSession(str(path), options, providers=list(providers))
        self.inputs = list(inputs)

    def __call__(self, *args: np.ndarray) -> np.ndarray:
        feeds = {n: np.ascontiguousarray(a) for n, a in zip(self.inputs, args)}
        return self.session.run(None, feeds)[0]


class OnnxFlowNav:
    """An exported FlowNav (ONNX backend) with FlowNav's inference methods, in numpy: what
    `OnnxStreamingPolicy` calls, as policy.PolicyNetwork is for StreamingPolicy (a depth token
    where config.use_depth).

    folder: what `export_model` wrote. providers: onnxruntime execution providers; threads:
    intra-op threads (None: onnxruntime's default, one per core).
    """

    def __init__(self, folder: str | Path, providers=("CPUExecutionProvider",), threads: int | None = None):
        self.folder = Path(folder)
        self.manifest = read_manifest(self.folder)
        source = str(self.folder / "manifest.json")
        if self.manifest["backend"] != "onnx":
            raise ValueError(f"{source}: backend {self.manifest['backend']!r}; the torch-free runtime "
                             "runs ONNX exports (export with --format onnx)")
        self.config = RuntimeConfig.from_manifest(self.manifest["config"], source)
        needed = {"obs_encoder", "goal_encoder", "fuse", "distance", "velocity"} | (
            {"depth"} if self.config.use_depth else set())
        missing = sorted(needed - set(self.manifest["pieces"]))
        if missing:
            raise ValueError(f"{source}: pieces {missing} missing")
        self.pieces = {name: OnnxPiece(self.folder / p["file"], p["inputs"], providers, threads)
                       for name, p in self.manifest["pieces"].items()}
        self.ddpm = None
        if self.config.objective == "ddpm":
            if not self.manifest.get("ddpm_scheduler"):
                raise ValueError(f"{source}: a DDPM export needs its ddpm_scheduler record")
            self.ddpm = DDPMSampler(self.manifest["ddpm_scheduler"], f"{source} ddpm_scheduler")

    # -- the pieces ------------------------------------------------------------------------------
    def encode_frames(self, frames: np.ndarray) -> np.ndarray:
        """f: (N, 3, H, W) -> (N, D)."""
        return self.pieces["obs_encoder"](frames.astype(np.float32, copy=False))

    def encode_goal(self, current: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """g on concat(^io, ^go): (N, 3, H, W) each -> (N, D)."""
        return self.pieces["goal_encoder"](current.astype(np.float32, copy=False), goal.astype(np.float32, copy=False))

    def encode_depth(self, current: np.ndarray) -> np.ndarray:
        """h and its projection: (N, 3, H, W) -> (N, D)."""
        if not self.config.use_depth:
            raise RuntimeError("this exported model has no depth encoder (use_depth=False)")
        return self.pieces["depth"](current.astype(np.float32, copy=False))

    def fuse(self, obs_tokens: np.ndarray, depth_token: np.ndarray | None, goal_token: np.ndarray | None,
             goal_mask: np.ndarray) -> np.ndarray:
        """F: (B, T_o+1, D), (B, D) or None, (B, D) or None (every goal masked), (B,) bool -> (B, D)."""
        B, _, D = obs_tokens.shape
        if goal_token is None:
            goal_token = np.zeros((B, D), dtype=np.float32)
        mask = np.broadcast_to(np.asarray(goal_mask, dtype=bool), (B,))
        if not self.config.use_depth:
            return self.pieces["fuse"](obs_tokens, goal_token, mask)
        return self.pieces["fuse"](obs_tokens, depth_token, goal_token, mask)

    def distance(self, cond: np.ndarray) -> np.ndarray:
        """f_d: (B, D) -> (B,)."""
        return self.pieces["distance"](cond)

    def velocity(self, a_t: np.ndarray, t: np.ndarray, cond: np.ndarray) -> np.ndarray:
        """v_theta (CFM, float t) or eps_theta (DDPM, integer k as float): (B, T_a, 2)."""
        t = np.broadcast_to(np.asarray(t, dtype=np.float32).reshape(-1), (a_t.shape[0],))
        return self.pieces["velocity"](a_t.astype(np.float32, copy=False), t, cond)

    # -- sampling --------------------------------------------------------------------------------
    def waypoints(self, ndeltas: np.ndarray) -> np.ndarray:
        """Normalised deltas (..., T_a, 2) -> robot-frame waypoints, as FlowNav.waypoints."""
        lo = np.asarray(self.config.action_min, dtype=np.float32)
        hi = np.asarray(self.config.action_max, dtype=np.float32)
        return np.cumsum((ndeltas + 1) / 2 * (hi - lo) + lo, axis=-2, dtype=np.float32)

    def sample(self, cond: np.ndarray, num_samples: int = 8, steps: int = 2, generator=None,
               noise: np.ndarray | None = None, guidance: float = 1.0,
               cond_masked: np.ndarray | None = None) -> np.ndarray:
        """cond (B, D) -> waypoints (B, num_samples, T_a, 2), as FlowNav.sample: `noise` (B,
        num_samples, T_a, 2), CFM's A_0 and DDPM's A_K, or drawn from generator; K Euler steps
        (CFM) or K DDPM steps to the trajectory (CFM's A_1, DDPM's A_0). guidance other than 1:
        classifier-free guidance from cond_masked (B, D), the goal-masked context, as
        model.guided: v_masked + guidance (v_goal - v_masked) at every step."""
        B, T_a = cond.shape[0], self.config.len_traj_pred
        if generator is None:
            generator = np.random.default_rng()
        if noise is None:
            noise = generator.standard_normal((B, num_samples, T_a, 2), dtype=np.float32)
        noise = np.asarray(noise, dtype=np.float32)
        if noise.shape != (B, num_samples, T_a, 2):
            raise ValueError(f"noise has shape {noise.shape}; expected {(B, num_samples, T_a, 2)}")
        c = np.repeat(cond.astype(np.float32, copy=False), num_samples, axis=0)  # (B*S, D)
        start = noise.reshape(B * num_samples, T_a, 2)  # CFM's A_0 at t = 0, DDPM's A_K (B*S, T_a, 2)
        if guidance == 1.0:
            def field(a_t: np.ndarray, t: np.ndarray) -> np.ndarray:
                return self.velocity(a_t, t, c)
        else:
            field = self._guided(c, guidance, cond, cond_masked, num_samples)
        if self.ddpm is None:
            trajectory = euler(field, start, steps, self.config.euler_convention)
        else:
            trajectory = self.ddpm.denoise(field, start, steps, generator)
        return self.waypoints(trajectory.reshape(B, num_samples, T_a, 2))


    def _guided(self, c: np.ndarray, guidance: float, cond: np.ndarray, cond_masked: np.ndarray | None,
                num_samples: int) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
        if not (isinstance(guidance, (int, float)) and math.isfinite(guidance) and guidance >= 0):
            raise ValueError(f"guidance={guidance!r}: must be a finite number >= 0 (1: no guidance)")
        if cond_masked is None or np.shape(cond_masked) != np.shape(cond):
            raise ValueError(f"guidance={guidance} needs cond_masked, the goal-masked context, of shape "
                             f"{np.shape(cond)}; got {None if cond_masked is None else np.shape(cond_masked)}")
        both = np.concatenate([c, np.repeat(cond_masked.astype(np.float32, copy=False), num_samples, axis=0)])

        def field(a_t: np.ndarray, t: np.ndarray) -> np.ndarray:
            v = self.velocity(np.concatenate([a_t, a_t]), np.concatenate([t, t]), both)
            v_goal, v_masked = v[: len(a_t)], v[len(a_t):]
            return v_masked + guidance * (v_goal - v_masked)
        return field


# ---------------------------------------------------------------------------------------------
# Streaming: StreamingPolicy's contract on numpy arrays
# ---------------------------------------------------------------------------------------------


class OnnxStreamingPolicy:
    """Encodes each camera frame once and keeps the context, as policy.StreamingPolicy.

    model: an OnnxFlowNav. context_spacing: observed frames between two context frames; the
    ring keeps context_spacing * T_o + 1 frame tokens and the model sees every
    context_spacing-th one, the newest last (1: the last T_o + 1 frames). None: the exported
    config's context_spacing (1 when the export has none).
    """

    def __init__(self, model: OnnxFlowNav, context_spacing: int | None = None):
        if context_spacing is None:
            context_spacing = model.config.context_spacing
        if isinstance(context_spacing, bool) or not isinstance(context_spacing, int) or context_spacing < 1:
            raise ValueError(f"context_spacing={context_spacing!r}: must be an integer >= 1")
        self.model = model
        self.context_spacing = context_spacing
        self.context_len = model.config.context_size + 1
        self._tokens: deque[np.ndarray] = deque(maxlen=context_spacing * model.config.context_size + 1)
        self._current: np.ndarray | None = None  # (3, H, W), the newest frame ^io
        self._depth: np.ndarray | None = None  # (D,), its depth token

    @property
    def stride(self) -> int:
        """Observed frames between context frames (`policy.StreamingPolicy.stride`)."""
        return self.context_spacing

    def preprocess(self, frames: np.ndarray) -> np.ndarray:
        """uint8 RGB frames -> (N, 3, H, W) model input (what Navigator feeds `observe`)."""
        return preprocess(frames, self.model.config.image_size)

    def reset(self) -> None:
        self._tokens.clear()
        self._current = None
        self._depth = None

    @property
    def ready(self) -> bool:
        return len(self._tokens) == self._tokens.maxlen

    def observe(self, frame: np.ndarray) -> None:
        """Encode one normalised frame (3, H, W) with f and push it into the context."""
        if frame.ndim != 3 or frame.shape[0] != 3:
            raise ValueError(f"observe expects one normalised frame (3, H, W), got {frame.shape}")
        self._tokens.append(self.model.encode_frames(frame[None])[0])
        self._current = frame
        self._depth = None

    def _context_tokens(self) -> np.ndarray:
        tokens = list(self._tokens)[:: self.context_spacing]  # oldest first, the newest last
        return np.stack(tokens)[None]  # (1, T_o+1, D)

    def context(self, goals: np.ndarray | None = None) -> np.ndarray:
        """goals (N, 3, H, W) -> cond (N, D); None (goal masked, g not run) -> cond (1, D)."""
        if not self.ready:
            raise RuntimeError(f"the context holds {len(self._tokens)} of {self._tokens.maxlen} frames; "
                               "observe more frames first")
        obs_tokens = self._context_tokens()
        if self.model.config.use_depth and self._depth is None:
            self._depth = self.model.encode_depth(self._current[None])[0]
        n = 1 if goals is None else goals.shape[0]
        obs_tokens = np.repeat(obs_tokens, n, axis=0)
        depth = None if self._depth is None else np.repeat(self._depth[None], n, axis=0)
        if goals is None:
            return self.model.fuse(obs_tokens, depth, None, np.ones(1, dtype=bool))
        current = np.repeat(self._current[None], n, axis=0)
        goal_tokens = self.model.encode_goal(current, goals)  # one batched call of g
        return self.model.fuse(obs_tokens, depth, goal_tokens, np.zeros(n, dtype=bool))

    def distances(self, cond: np.ndarray) -> np.ndarray:
        """f_d on each context: (N, D) -> (N,)."""
        return self.model.distance(cond)

    def sample(self, cond: np.ndarray, num_samples: int = 8, steps: int = 2, generator=None,
               noise: np.ndarray | None = None, guidance: float = 1.0) -> np.ndarray:
        """(B, D) -> waypoints (B, num_samples, T_a, 2); see OnnxFlowNav.sample. guidance other
        than 1: guided from this context's goal-masked one."""
        masked = None if guidance == 1.0 else np.repeat(self.context(None), cond.shape[0], axis=0)
        return self.model.sample(cond, num_samples, steps, generator=generator, noise=noise,
                                 guidance=guidance, cond_masked=masked)
