"""The whole FlowNav model in one file, ordered as the paper explains it.

FlowNav (Gode et al., "FlowNav: Combining Flow Matching and Depth Priors for Efficient
Navigation") builds on NoMaD (Sridhar et al., "NoMaD: Goal Masked Diffusion Policies for
Navigation and Exploration"). Read this file beside the paper:

    paper Sec. III-B   NoMaD, the DDPM objective, eqs. (1)-(2)       -> DDPM objective / sampler
    paper Sec. IV-A    architecture: f, g, h, F, f_d, v_theta        -> encoders ... U-Net
    paper Sec. IV-B    conditional flow matching, eqs. (3)-(9)       -> cfm_path, in general symbols
    paper Sec. IV-C    FlowNav's path and losses, eqs. (10)-(14)     -> cfm_path, FlowNav.loss
                       the Euler update, eq. (15)                    -> Euler sampler

Symbols and their names here:

    ^iO   observation context, T_o past frames + the current one   obs      (B, 3*(T_o+1), H, W)
    ^go   goal image                                               goal     (B, 3, H, W)
    f     observation encoder (EfficientNet-B0, GroupNorm)         FlowNav.obs_encoder
    g     goal encoder on concat(^io, ^go)                         FlowNav.goal_encoder
    h     frozen depth encoder (Depth-Anything-V2 DINOv2 ViT-S)    FlowNav.depth (DepthTokenizer)
    ^id   depth token                                              FlowNav.encode_depth
    F     state transformer with goal masking (StateTransformer)   FlowNav.transformer
    ^ic   context vector                                           cond     (B, D)
    f_d   temporal-distance head                                   FlowNav.dist_head
    v_theta / eps_theta   1D conditional U-Net                      FlowNav.unet
    T_a   action horizon (8 waypoints)                             config.len_traj_pred
    K     number of integration / denoising steps                  sample(steps=K)
    alpha weight of the distance loss                              config.alpha

The model only, no file format: checkpoints, config YAML and the released NoMaD / FlowNav /
Depth-Anything weights are `weights.py`'s, which also builds a model whose h is a depth prior
(`weights.build(config)`). This module imports nothing from the package.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Callable, Mapping

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

# ---------------------------------------------------------------------------------------------
# 1. Configuration
# ---------------------------------------------------------------------------------------------

OBJECTIVES = ("cfm", "ddpm")
EULER_CONVENTIONS = ("k_evals", "upstream")
DDPM_SPACINGS = ("leading", "trailing")  # diffusers' timestep_spacing values the samplers implement
DISTANCE_ACTIVATIONS = {"relu": nn.ReLU, "gelu": nn.GELU}  # f_d's hidden activation
EFFICIENTNETS = tuple(f"efficientnet-b{i}" for i in range(8))

# The paper's four systems are four settings of FlowNavConfig: name -> (objective, use_depth).
SYSTEMS = {
    "NoMaD": ("ddpm", False),
    "NoMaD-with-depth": ("ddpm", True),
    "FlowNav-without-depth": ("cfm", False),
    "FlowNav": ("cfm", True),
}


@dataclass
class FlowNavConfig:
    """Every number that shapes the model. Build one with `FlowNavConfig.preset(name, **kw)`.

    Field names follow the upstream YAML keys where one exists; (objective, use_depth) picks one
    of the paper's four systems (`SYSTEMS`).
    """

    # --- which system -----------------------------------------------------------------------
    objective: str = "cfm"  # "cfm": flow matching (FlowNav); "ddpm": denoising diffusion (NoMaD)
    use_depth: bool = True  # add the depth token ^id from the frozen depth encoder h

    # --- observation and action space -------------------------------------------------------
    context_size: int = 3  # T_o past frames; the model sees T_o + 1 frames
    # Frames of the 4 Hz recording between consecutive context frames: the training data's
    # waypoint_spacing (train sets it from the data). The robot must feed frames this far apart.
    context_spacing: int = 1
    len_traj_pred: int = 8  # T_a waypoints predicted per sample
    image_size: tuple[int, int] = (96, 96)  # (width, height), the upstream order
    # Deltas between waypoints are mapped from [action_min, action_max] to [-1, 1] (per axis).
    action_min: tuple[float, float] = (-2.5, -4.0)
    action_max: tuple[float, float] = (5.0, 4.0)

    # --- encoders f and g -------------------------------------------------------------------
    obs_encoder: str = "efficientnet-b0"
    obs_encoder_width: float = 1.0  # EfficientNet width multiplier (1.0 is B0 as published)
    obs_encoder_depth: float = 1.0  # EfficientNet depth multiplier
    encoding_size: int = 256  # D, the size of every token and of the context ^ic
    # EfficientNet's own regularisation of f and g (efficientnet-pytorch's B0 defaults, as
    # upstream): dropout on the pooled features and stochastic depth in its blocks.
    encoder_dropout: float = 0.2
    encoder_drop_connect: float = 0.2
    # Standardise each token of f and g with running estimates (RunningStandardize): from scratch
    # their spread across samples is 0.085 per feature against the position encoding's 0.71, and
    # training drove g's tokens to a constant (spread 0.012). False: upstream.
    token_norm: bool = False

    # --- depth encoder h (a DINOv2 backbone from Depth-Anything) -----------------------------
    # "random" (tests only; loudly warned), a transformers folder or hub id such as
    # "depth-anything/Depth-Anything-V2-Small-hf", or an original depth_anything_v2_vits.pth.
    depth_source: str = "random"
    depth_hidden_size: int = 384  # ViT-S width; the depth token's input is this x depth_pool_size
    depth_num_layers: int = 12
    depth_num_heads: int = 6
    depth_patch_size: int = 14  # the image is zero-padded up to a multiple of this (96 -> 98)
    depth_pretrain_size: int = 518  # the position-embedding grid was trained at this size
    depth_pool_size: int = 64  # patch tokens are average-pooled to this many (paper: 64)

    # --- state transformer F ----------------------------------------------------------------
    mha_num_attention_heads: int = 4
    mha_num_attention_layers: int = 4
    mha_ff_dim_factor: int = 4  # feed-forward width = factor x D
    transformer_dropout: float = 0.1  # nn.TransformerEncoderLayer's default, as upstream
    # Released FlowNav weights average the unmasked tokens with NoMaD's 5/4 factor although
    # FlowNav has 6 tokens (6/5 would be exact). True reproduces that; from_upstream sets it.
    legacy_mask_scale: bool = False

    # --- U-Net v_theta / eps_theta ----------------------------------------------------------
    down_dims: tuple[int, ...] = (64, 128, 256)
    kernel_size: int = 3
    n_groups: int = 8  # GroupNorm groups in the U-Net blocks
    diffusion_step_embed_dim: int = 256
    cond_predict_scale: bool = False  # FiLM with scale and bias (True) or bias only (upstream)

    # --- objectives ---------------------------------------------------------------------------
    num_diffusion_iters: int = 10  # DDPM training timesteps (NoMaD: 10)
    alpha: float = 1e-4  # L = alpha * L_dist + (1 - alpha) * L_action
    # f_d(c) = offset + scale * MLP(c) and L_dist = (MLP(c) - (d - offset) / scale)^2: with the
    # labels' mean and spread, f_d starts at the mean and L_dist near 1, on L_action's scale.
    # Upstream: 0 and 1 (raw steps; L_dist starts near the label variance, about 35).
    distance_offset: float = 0.0
    distance_scale: float = 1.0
    # Standardise f_d's input (RunningStandardize). From scratch the context is nearly constant
    # (small FlowNav after 1,000 steps: norm 32, spread 0.27 per feature), so f_d's ReLUs die
    # (2 of 8 in its second layer fired) and it predicts the mean. False: upstream.
    distance_input_norm: bool = False
    # f_d's hidden activation. With upstream's "relu" all 8 units of the small head's second layer
    # died within 300 steps (with or without the standardisation), and L_dist's gradient with them.
    distance_activation: str = "relu"
    # beta of an auxiliary loss, not in the paper: L += beta L_pose, where a head f_p reads c and
    # predicts the goal's robot-frame (x, y) on f_d's scale and the (cos, sin) of its heading
    # change. L_dist teaches g how far the goal is, not on which side (measured in notebook 5).
    # 0: the paper and upstream (no f_p).
    goal_pose_weight: float = 0.0
    goal_mask_prob: float = 0.5  # P(goal masked) per training sample
    # What "K steps" means for the Euler sampler: "k_evals" = K velocity evaluations on
    # t = 0, 1/K, ...; "upstream" = torchdiffeq over linspace(0, 1, K), i.e. K - 1 evaluations.
    euler_convention: str = "k_evals"
    # Which of the num_diffusion_iters trained steps DDPM's K denoising steps run (diffusers'
    # timestep_spacing; an inference setting, training noises every k alike). "leading"
    # (diffusers' default, upstream NoMaD's) runs range(0, N, N // K) reversed: for K = 1 only
    # k = 0, the step trained on nearly clean actions, so one "step" returns about the clipped
    # noise. "trailing" starts from k = N - 1, where the input is pure noise: the fair few-step
    # baseline (K = 1: [9]; K = 2: [9, 4]; K = 10: both spacings run 9..0). `with_ddpm_spacing`.
    ddpm_timestep_spacing: str = "leading"

    def __post_init__(self) -> None:
        self._coerce_types()
        self.validate()

    def _coerce_types(self) -> None:
        """Bring YAML values to each float and tuple field's type, or raise ValueError naming the
        field (bools and ints are checked, never converted, by `validate`). Floats may arrive as
        strings: YAML 1.1 reads `alpha: 1e-4` (as upstream writes it) as '1e-4'.
        """
        for f in dataclasses.fields(self):
            value, default = getattr(self, f.name), f.default
            try:
                if isinstance(default, float):
                    if isinstance(value, bool):
                        raise TypeError
                    value = float(value)
                elif isinstance(default, tuple):
                    if not isinstance(value, (list, tuple)):
                        raise TypeError
                    value = tuple(float(v) if isinstance(default[0], float) else v for v in value)
            except (TypeError, ValueError):
                raise ValueError(f"FlowNavConfig.{f.name}={value!r}: expected a value like "
                                 f"{default!r}") from None
            setattr(self, f.name, value)

    # -- validation ----------------------------------------------------------------------------
    def validate(self) -> None:
        """Raise ValueError naming the first field that is wrong, and why."""

        def bad(name: str, why: str) -> None:
            raise ValueError(f"FlowNavConfig.{name}={getattr(self, name)!r}: {why}")

        def integer(name: str, least: int = 1) -> None:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < least:
                bad(name, "must be a positive integer" if least else "must be an integer >= 0")

        if self.objective not in OBJECTIVES:
            bad("objective", f"must be one of {OBJECTIVES}")
        for name in ("use_depth", "legacy_mask_scale", "cond_predict_scale", "distance_input_norm",
                     "token_norm"):
            if not isinstance(getattr(self, name), bool):
                bad(name, "must be a bool")
        integer("context_size", least=0)
        for name in ("context_spacing", "len_traj_pred", "encoding_size", "depth_hidden_size", "depth_num_layers",
                     "depth_num_heads", "depth_patch_size", "depth_pretrain_size", "depth_pool_size",
                     "mha_num_attention_heads", "mha_num_attention_layers", "mha_ff_dim_factor",
                     "kernel_size", "n_groups", "diffusion_step_embed_dim", "num_diffusion_iters"):
            integer(name)
        if len(self.image_size) != 2 or any(not isinstance(v, int) or v < 8 for v in self.image_size):
            bad("image_size", "must be (width, height), each an integer >= 8")
        if len(self.action_min) != 2 or len(self.action_max) != 2:
            bad("action_min", "action_min and action_max must each have 2 values (x, y)")
        if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in (*self.action_min, *self.action_max)):
            bad("action_min", f"action_min={self.action_min} and action_max={self.action_max} "
                "must be finite numbers")
        if any(lo >= hi for lo, hi in zip(self.action_min, self.action_max)):
            bad("action_min", f"must be below action_max={self.action_max} on both axes")
        if self.obs_encoder not in EFFICIENTNETS:
            bad("obs_encoder", f"must be one of {EFFICIENTNETS}")
        for name in ("obs_encoder_width", "obs_encoder_depth"):
            if not 0 < getattr(self, name) <= 4:
                bad(name, "must be in (0, 4]")
        if self.encoding_size % 2:
            bad("encoding_size", "must be even (sinusoidal positional encoding)")
        if self.encoding_size % self.mha_num_attention_heads:
            bad("mha_num_attention_heads", f"must divide encoding_size={self.encoding_size}")
        if self.depth_hidden_size % self.depth_num_heads:
            bad("depth_num_heads", f"must divide depth_hidden_size={self.depth_hidden_size}")
        if self.diffusion_step_embed_dim % 2:
            bad("diffusion_step_embed_dim", "must be even (sin and cos halves)")
        for name in ("transformer_dropout", "encoder_dropout", "encoder_drop_connect"):
            if not 0.0 <= getattr(self, name) < 1.0:
                bad(name, "must be in [0, 1)")
        if not self.down_dims or any(not isinstance(d, int) or d < 1 for d in self.down_dims):
            bad("down_dims", "must be a non-empty list of positive integers")
        if any(d % self.n_groups for d in self.down_dims):
            bad("n_groups", f"must divide every entry of down_dims={self.down_dims}")
        if self.kernel_size % 2 == 0:
            bad("kernel_size", "must be odd so that 'same' padding keeps T_a")
        n_down = len(self.down_dims) - 1
        if self.len_traj_pred % (2**n_down):
            bad("len_traj_pred", f"must be divisible by 2**(len(down_dims)-1)={2**n_down}, "
                "the U-Net's total downsampling")
        if not 0.0 <= self.alpha <= 1.0:
            bad("alpha", "must be in [0, 1]")
        if not math.isfinite(self.distance_offset):
            bad("distance_offset", "must be a finite number")
        if not (math.isfinite(self.distance_scale) and self.distance_scale > 0):
            bad("distance_scale", "must be a positive number")
        if not (math.isfinite(self.goal_pose_weight) and self.goal_pose_weight >= 0.0):
            bad("goal_pose_weight", "must be a finite number >= 0")
        if not 0.0 <= self.goal_mask_prob <= 1.0:
            bad("goal_mask_prob", "must be a probability in [0, 1]")
        if self.distance_activation not in DISTANCE_ACTIVATIONS:
            bad("distance_activation", f"must be one of {tuple(DISTANCE_ACTIVATIONS)}")
        if self.euler_convention not in EULER_CONVENTIONS:
            bad("euler_convention", f"must be one of {EULER_CONVENTIONS}")
        if self.ddpm_timestep_spacing not in DDPM_SPACINGS:
            bad("ddpm_timestep_spacing", f"must be one of {DDPM_SPACINGS}")
        if not isinstance(self.depth_source, str) or not self.depth_source:
            bad("depth_source", "must be 'random', a folder or hub id, or a .pth file")

    # -- presets ---------------------------------------------------------------------------
    @classmethod
    def preset(cls, name: str, **overrides: Any) -> "FlowNavConfig":
        """"paper" (REFERENCE 1, about 19M trainable parameters), "small" (CPU training and a
        TurtleBot 4's own computer) or "tiny" (tests). Keyword overrides win."""
        presets = {
            "paper": {},
            # So that f_d and g learn within a CPU budget: distance labels normalised (GNM's goals
            # are 0-20 steps, uniform: mean 10, std 6), L_dist and L_action weighted 0.5 each (AdamW
            # normalises each parameter's step, so this matters only on f, g, F, which both reach),
            # and f_p, which teaches g the goal's side: held-out goal gain 9.8% with it, 2.1%
            # without (notebook 5). Upstream: offset 0, scale 1, alpha 1e-4, no f_p.
            "small": dict(
                obs_encoder_width=0.5, obs_encoder_depth=0.5, encoding_size=128,
                depth_hidden_size=192, depth_num_layers=6, depth_num_heads=3,
                down_dims=(32, 64, 128), diffusion_step_embed_dim=128,
                alpha=0.5, distance_offset=10.0, distance_scale=6.0, distance_input_norm=True,
                distance_activation="gelu", goal_pose_weight=1.0,
            ),
            "tiny": dict(
                image_size=(32, 32), obs_encoder_width=0.25, obs_encoder_depth=0.25,
                encoding_size=32, depth_hidden_size=32, depth_num_layers=2, depth_num_heads=2,
                depth_patch_size=8, depth_pretrain_size=64, depth_pool_size=8,
                mha_num_attention_heads=2, mha_num_attention_layers=2, mha_ff_dim_factor=2,
                down_dims=(16, 32), diffusion_step_embed_dim=32, len_traj_pred=8,
            ),
        }
        if name not in presets:
            raise ValueError(f"unknown preset {name!r}; choose one of {sorted(presets)}")
        return cls.from_dict({**presets[name], **overrides}, source=f"preset {name!r}")

    # -- dict (weights.save_config and weights.load_config write it as YAML) -----------------------
    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], source: str = "config") -> "FlowNavConfig":
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - fields)
        if unknown:
            raise ValueError(f"{source}: unknown FlowNavConfig key(s) {unknown}")
        return cls(**dict(d))

    @property
    def num_tokens(self) -> int:
        """Tokens entering F: T_o + 1 observations, the depth token if used, the goal."""
        return self.context_size + 1 + int(self.use_depth) + 1


# ---------------------------------------------------------------------------------------------
# 2. The action space: T_a robot-frame waypoints <-> normalised deltas in [-1, 1]
# ---------------------------------------------------------------------------------------------


def waypoints_to_deltas(waypoints: Tensor) -> Tensor:
    """(..., T_a, 2) cumulative waypoints -> (..., T_a, 2) steps, the first from the origin."""
    return torch.diff(waypoints, dim=-2, prepend=torch.zeros_like(waypoints[..., :1, :]))


def deltas_to_waypoints(deltas: Tensor) -> Tensor:
    """(..., T_a, 2) steps -> (..., T_a, 2) waypoints (the running sum)."""
    return torch.cumsum(deltas, dim=-2)


def normalize_deltas(deltas: Tensor, action_min, action_max) -> Tensor:
    """Map each axis from [min, max] to [-1, 1]: 2 (x - min) / (max - min) - 1."""
    lo = torch.as_tensor(action_min, dtype=deltas.dtype, device=deltas.device)
    hi = torch.as_tensor(action_max, dtype=deltas.dtype, device=deltas.device)
    return 2 * (deltas - lo) / (hi - lo) - 1


def unnormalize_deltas(ndeltas: Tensor, action_min, action_max) -> Tensor:
    """Inverse of `normalize_deltas`."""
    lo = torch.as_tensor(action_min, dtype=ndeltas.dtype, device=ndeltas.device)
    hi = torch.as_tensor(action_max, dtype=ndeltas.dtype, device=ndeltas.device)
    return (ndeltas + 1) / 2 * (hi - lo) + lo


# ---------------------------------------------------------------------------------------------
# 3. Images: uint8 camera frames -> normalised tensors
# ---------------------------------------------------------------------------------------------

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def normalize_images(images: Tensor) -> Tensor:
    """uint8 (..., 3k, H, W) -> float, per frame ImageNet mean/std (the upstream convention)."""
    x = images.float() / 255.0
    c = x.shape[-3]
    if c % 3:
        raise ValueError(f"image tensor has {c} channels; expected a multiple of 3 (RGB frames)")
    mean = torch.tensor(IMAGENET_MEAN, device=x.device).repeat(c // 3).view(c, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=x.device).repeat(c // 3).view(c, 1, 1)
    return (x - mean) / std


CROP_ASPECT = 4.0 / 3.0  # width : height of the centre crop (GNM datasets, upstream deployment)


def crop_and_resize(image, image_size: tuple[int, int]):
    """Centre-crop one uint8 (h, w, 3) frame to width:height = 4:3, resize to image_size =
    (W, H) with area interpolation. The one image pipeline: the dataset builds its training
    frames with it and `preprocess` feeds the robot's camera through it.

    Returns a numpy uint8 (H, W, 3) array.
    """
    import cv2
    import numpy as np

    image = np.asarray(image)
    h, w = image.shape[:2]
    if w > CROP_ASPECT * h:  # too wide: cut the sides
        crop_w, crop_h = max(1, round(h * CROP_ASPECT)), h
    else:  # too tall (or exact): cut top and bottom
        crop_w, crop_h = w, max(1, round(w / CROP_ASPECT))
    x0, y0 = (w - crop_w) // 2, (h - crop_h) // 2
    crop = np.ascontiguousarray(image[y0 : y0 + crop_h, x0 : x0 + crop_w])
    return cv2.resize(crop, tuple(image_size), interpolation=cv2.INTER_AREA)


def preprocess(frames, image_size: tuple[int, int] = (96, 96)) -> Tensor:
    """Camera frames -> model input, exactly as the GNM training frames were made.

    frames: uint8 (H, W, 3) or (N, H, W, 3), RGB, numpy or torch.
    Centre-crop to 4:3, resize to image_size = (width, height), ImageNet-normalise.
    Returns float (N, 3, height, width).
    """
    x = torch.as_tensor(frames)
    if x.dtype != torch.uint8:
        raise ValueError(f"preprocess expects uint8 RGB frames, got dtype {x.dtype}")
    if x.ndim == 3:
        x = x[None]
    if x.ndim != 4 or x.shape[-1] != 3:
        raise ValueError(f"preprocess expects (H, W, 3) or (N, H, W, 3), got {tuple(x.shape)}")
    resized = [torch.from_numpy(crop_and_resize(f.numpy(), image_size)) for f in x.cpu()]
    return normalize_images(torch.stack(resized).permute(0, 3, 1, 2))


# ---------------------------------------------------------------------------------------------
# 4. Encoders f and g: EfficientNet with GroupNorm
# ---------------------------------------------------------------------------------------------


def _replace_batchnorm(module: nn.Module, features_per_group: int = 16) -> nn.Module:
    """Swap every BatchNorm2d for GroupNorm(C // 16, C), as NoMaD does (batch-size independent).

    B0 at full width always has C divisible by 16. Narrower networks (width < 1) can have
    channel counts that are not: they get the largest group count <= C // 16 that divides C.
    """
    for name, child in module.named_children():
        if isinstance(child, nn.BatchNorm2d):
            c = child.num_features
            groups = max(1, c // features_per_group)
            while c % groups:
                groups -= 1
            setattr(module, name, nn.GroupNorm(groups, c))
        else:
            _replace_batchnorm(child, features_per_group)
    return module


class RunningStandardize(nn.Module):
    """(x - mean) / sqrt(var + eps) per feature, with running estimates of mean and var that
    training batches update (a cumulative average over the first 100 batches, then an
    exponential one with weight 0.01) and that are constants to the gradient. Unlike BatchNorm
    it normalises a batch with the running estimates, not the batch's own, so training and
    evaluation compute the same function and any batch size works."""

    def __init__(self, dim: int, eps: float = 1e-5):
        super().__init__()
        self.eps = eps
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("var", torch.ones(dim))
        self.register_buffer("count", torch.zeros(1, dtype=torch.long))  # (1,): state_hash views bytes

    def forward(self, x: Tensor) -> Tensor:  # (B, D) -> (B, D)
        if self.training and x.shape[0] > 1:
            with torch.no_grad():
                w = max(0.01, 1.0 / float(self.count + 1))
                self.mean.lerp_(x.mean(0), w)
                self.var.lerp_(x.var(0, unbiased=False), w)
                self.count += 1
        return (x - self.mean) / torch.sqrt(self.var + self.eps)

    def restart(self) -> None:
        """Estimate again from the next training batch on (a cumulative average first)."""
        self.count.zero_()


class ImageEncoder(nn.Module):
    """An EfficientNet trunk without its classifier: (N, C_in, H, W) -> (N, D) after pooling and
    a projection. Two speed-ups leave the function as it is (to float rounding, about 1e-6):
    efficientnet-pytorch's hand-written swish becomes the fused nn.SiLU (the same x * sigmoid(x)),
    and images enter channels-last, which oneDNN's depthwise convolutions prefer. Together they
    make a training step of the small config's encoders about 1.8x faster on a CPU.
    """

    def __init__(self, config: FlowNavConfig, in_channels: int):
        super().__init__()
        from efficientnet_pytorch import EfficientNet

        net = EfficientNet.from_name(
            config.obs_encoder, in_channels=in_channels,
            width_coefficient=config.obs_encoder_width, depth_coefficient=config.obs_encoder_depth,
            dropout_rate=config.encoder_dropout, drop_connect_rate=config.encoder_drop_connect,
        )
        del net._fc
        for module in net.modules():
            if hasattr(module, "_swish"):
                module._swish = nn.SiLU()
        self.net = _replace_batchnorm(net)
        self.proj = nn.Linear(net._conv_head.out_channels, config.encoding_size)
        self.norm = RunningStandardize(config.encoding_size) if config.token_norm else None

    def forward(self, x: Tensor) -> Tensor:
        x = x.contiguous(memory_format=torch.channels_last)
        x = self.net.extract_features(x)  # (N, 1280, H/32, W/32)
        x = self.net._avg_pooling(x).flatten(1)  # (N, 1280)
        x = self.net._dropout(x)
        x = self.proj(x)  # (N, D)
        return x if self.norm is None else self.norm(x)


# ---------------------------------------------------------------------------------------------
# 5. Depth encoder h: the frozen DINOv2 backbone of Depth-Anything, and its depth token ^id
# ---------------------------------------------------------------------------------------------

DINOV2_INTERPOLATE_OFFSET = 0.1  # DINOv2's `interpolate_offset`, as Depth-Anything-V2 builds it


def dinov2_position_embeddings(position_embeddings: Tensor, height: int, width: int, patch_size: int,
                               offset: float = DINOV2_INTERPOLATE_OFFSET) -> Tensor:
    """h's position embeddings for a (height, width) input, resized the way DINOv2 does it.

    position_embeddings (1, 1 + N, C): the class token's, then a sqrt(N) x sqrt(N) grid (37 x 37
    for 518-pixel pretraining at patch 14). Returns (1, 1 + h0 * w0, C), h0 = height // patch_size
    and w0 = width // patch_size (7 x 7 for a 98 x 98 frame).

    This is `DinoVisionTransformer.interpolate_pos_encoding` of DINOv2 and of Depth-Anything-V2's
    copy (depth_anything_v2/dinov2.py), with which the released FlowNav weights were trained: the
    grid as it is for a square input of N patches, otherwise resized bicubic, antialias=False,
    with scale_factor ((h0 + offset) / sqrt_N, (w0 + offset) / sqrt_N), offset = 0.1, the class
    token's embedding kept in front (the official code unpacks `B, nc, w, h = x.shape`, so its
    `w` is the height and its scale_factor=(sx, sy) is this (rows, columns) one). That reads the
    grid at (i + 0.5) * sqrt_N / (h0 + offset) - 0.5, i = 0 .. h0 - 1, floor(h0 + offset) = h0
    rows. transformers' Dinov2Embeddings asks for size=(h0, w0) instead, which reads it at
    (i + 0.5) * sqrt_N / h0 - 0.5: other points. For a 98 x 98 frame and ViT-S weights the two
    differ by up to 0.06, and the depth token by 0.03.
    """
    n = position_embeddings.shape[1] - 1
    dim = position_embeddings.shape[-1]
    # Python ints, also while tracing or exporting (where a shape is a tensor): the result
    # depends on the frame size only, so a trace holds it as a constant of that size.
    height, width = int(height), int(width)
    h0, w0 = height // patch_size, width // patch_size
    if h0 * w0 == n and height == width:
        return position_embeddings
    side = math.isqrt(n)
    if side * side != n:
        raise ValueError(f"position embeddings for {n} patches are not a square grid")
    pos = position_embeddings.float()
    grid = pos[:, 1:].reshape(1, side, side, dim).permute(0, 3, 1, 2)  # (1, C, sqrt_N, sqrt_N)
    grid = F.interpolate(grid, scale_factor=((h0 + offset) / side, (w0 + offset) / side),
                         mode="bicubic", antialias=False)  # (1, C, h0, w0)
    if grid.shape[-2:] != (h0, w0):
        raise ValueError(f"resized {side} x {side} positions to {tuple(grid.shape[-2:])}, not {(h0, w0)}")
    patches = grid.permute(0, 2, 3, 1).reshape(1, h0 * w0, dim)  # (1, h0 * w0, C), row-major
    return torch.cat([pos[:, :1], patches], dim=1).to(position_embeddings.dtype)


class DINOv2Embeddings(nn.Module):
    """h's input tokens: [CLS, patch embeddings] + position embeddings, as DINOv2 computes them.

    It takes the place of a transformers Dinov2Backbone's `embeddings` (see `official_dinov2`)
    and adopts that module's parameters, so the state-dict keys stay those of transformers
    (`embeddings.cls_token`, `embeddings.mask_token`, `embeddings.position_embeddings`,
    `embeddings.patch_embeddings.projection.*`) and the backbone's encoder runs as before.
    The one difference is the resize of the position grid: `dinov2_position_embeddings`
    (DINOv2's scale factor (h0 + 0.1) / sqrt_N) instead of transformers' fixed size (h0, w0).
    """

    def __init__(self, embeddings: nn.Module, offset: float = DINOV2_INTERPOLATE_OFFSET):
        super().__init__()
        self.cls_token = embeddings.cls_token  # (1, 1, C)
        self.mask_token = embeddings.mask_token  # (1, C) or None
        self.position_embeddings = embeddings.position_embeddings  # (1, 1 + N, C)
        self.patch_embeddings = embeddings.patch_embeddings  # Conv2d(p, stride p): (B, h0 * w0, C)
        self.dropout = embeddings.dropout
        self.patch_size = embeddings.patch_size
        self.offset = offset

    def interpolate_pos_encoding(self, embeddings: Tensor, height: int, width: int) -> Tensor:
        """(1, 1 + h0 * w0, C) for tokens `embeddings` (B, 1 + h0 * w0, C) of a (height, width) input."""
        pos = dinov2_position_embeddings(self.position_embeddings, height, width, self.patch_size, self.offset)
        return pos.to(embeddings.dtype)

    def forward(self, pixel_values: Tensor, bool_masked_pos: Tensor | None = None) -> Tensor:
        height, width = pixel_values.shape[-2:]
        x = self.patch_embeddings(pixel_values)  # (B, h0 * w0, C)
        if bool_masked_pos is not None:  # (B, h0 * w0): masked patches become the mask token
            x = torch.where(bool_masked_pos[..., None], self.mask_token.to(x.dtype)[None], x)
        x = torch.cat([self.cls_token.expand(x.shape[0], -1, -1), x], dim=1)  # (B, 1 + h0 * w0, C)
        return self.dropout(x + self.interpolate_pos_encoding(x, height, width))


def official_dinov2(backbone: nn.Module) -> nn.Module:
    """A transformers Dinov2Backbone with DINOv2's own position-embedding resize: its `embeddings`
    become `DINOv2Embeddings` (same parameters, same keys). Every h that FlowNav builds or loads
    goes through here (`DepthTokenizer`, `weights.load_depth_backbone`); a second call changes
    nothing. h has no loss, and is told so (`loss_function = None` on each PreTrainedModel in it):
    otherwise transformers guesses one and logs "`loss_type=None` was set in the config but it is
    unrecognized. Using the default loss: `ForCausalLMLoss`" whenever torch.jit.trace's scan of
    every attribute of every submodule reads the property."""
    from transformers import PreTrainedModel

    if not isinstance(backbone.embeddings, DINOv2Embeddings):
        backbone.embeddings = DINOv2Embeddings(backbone.embeddings)
    for module in backbone.modules():
        if isinstance(module, PreTrainedModel):
            module.loss_function = None  # the property's setter: from now on it returns None, silently
    return backbone


def depth_backbone_config(config: FlowNavConfig):
    """The transformers Dinov2Config of h, from the FlowNav config's depth fields."""
    from transformers import Dinov2Config

    n = config.depth_num_layers
    return Dinov2Config(
        hidden_size=config.depth_hidden_size, num_hidden_layers=n,
        num_attention_heads=config.depth_num_heads, patch_size=config.depth_patch_size,
        image_size=config.depth_pretrain_size, out_indices=[n], reshape_hidden_states=False,
        attn_implementation="sdpa",
    )


class DepthTokenizer(nn.Module):
    """h plus its projection: current frame (B, 3, H, W) -> depth token ^id (B, D).

    The frame is zero-padded up to a multiple of the patch size (96 -> 98: 7 x 7 = 49 patches).
    The patch tokens of h's last layer (B, 49, 384) are average-pooled along the token axis to
    depth_pool_size = 64, flattened to 384 * 64 = 24576 and projected to D.
    h is frozen: no gradients, always in eval mode. Its position embeddings are resized as
    DINOv2 resizes them (`official_dinov2`, `dinov2_position_embeddings`), whatever the source.
    """

    def __init__(self, config: FlowNavConfig, backbone: nn.Module):
        super().__init__()
        self.backbone = official_dinov2(backbone).requires_grad_(False).eval()
        self.patch = config.depth_patch_size
        self.pool = nn.AdaptiveAvgPool1d(config.depth_pool_size)
        self.proj = nn.Linear(config.depth_hidden_size * config.depth_pool_size, config.encoding_size)

    def train(self, mode: bool = True) -> "DepthTokenizer":
        super().train(mode)
        self.backbone.eval()
        return self

    def forward(self, frame: Tensor) -> Tensor:
        h, w = frame.shape[-2:]
        ph, pw = (-h) % self.patch, (-w) % self.patch
        x = F.pad(frame, (pw // 2, pw - pw // 2, ph // 2, ph - ph // 2))  # (B, 3, 98, 98)
        with torch.no_grad():
            tokens = self.backbone(pixel_values=x).feature_maps[-1][:, 1:]  # (B, 49, C), CLS dropped
        pooled = self.pool(tokens.transpose(1, 2))  # (B, C, 64)
        return self.proj(pooled.flatten(1))  # (B, D)


# ---------------------------------------------------------------------------------------------
# 6. State transformer F with goal masking
# ---------------------------------------------------------------------------------------------


def sinusoidal_positions(num_tokens: int, dim: int) -> Tensor:
    """(1, N, dim): sin on even channels, cos on odd ones (Vaswani et al.)."""
    position = torch.arange(num_tokens, dtype=torch.float32)[:, None]
    freq = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(10000.0) / dim))
    pe = torch.zeros(num_tokens, dim)
    pe[:, 0::2] = torch.sin(position * freq)
    pe[:, 1::2] = torch.cos(position * freq)
    return pe[None]


class StateTransformer(nn.Module):
    """F: tokens -> context ^ic, with NoMaD's goal masking (paper Sec. IV-A, Sec. IV-C).

        ^ic = F(f(^iO), g(^go, ^io), ^id)      Sec. IV-A (written inline, without a number)

    The T_o + 1 observation tokens, the depth token ^id (when config.use_depth) and the goal
    token, in that order, N = config.num_tokens in all, get sinusoidal positions and pass
    through mha_num_attention_layers pre-norm encoder layers of mha_num_attention_heads heads
    (the paper's four and four, as NoMaD's); ^ic is the mean of the N outputs.

    Goal masking: in exploration the goal token is masked (Sec. IV-C, "as described in NoMaD").
    A masked goal token is removed from attention (key padding) and from the average, so it
    has no influence at all; the other tokens are then averaged over N - 1.

    The layers sit in `layers` and run in nn.TransformerEncoder's loop (which adds nothing else
    with norm=None and no nested tensors), so checkpoints from when F was an nn.TransformerEncoder
    load as they are (keys `transformer.layers.{i}.*`).
    """

    def __init__(self, config: FlowNavConfig):
        super().__init__()
        D, T, N = config.encoding_size, config.context_size, config.num_tokens
        # Computed from the config, not learned: not in the state dict (persistent=False).
        self.register_buffer("pos_enc", sinusoidal_positions(N, D), persistent=False)  # (1, N, D)
        layer = nn.TransformerEncoderLayer(
            d_model=D, nhead=config.mha_num_attention_heads,
            dim_feedforward=config.mha_ff_dim_factor * D, dropout=config.transformer_dropout,
            activation="gelu", batch_first=True, norm_first=True,
        )
        # Copies of one layer, as nn.TransformerEncoder makes them: every layer starts from the
        # same weights, and a seeded model draws the weights it drew when F was one.
        self.layers = nn.ModuleList(copy.deepcopy(layer) for _ in range(config.mha_num_attention_layers))
        # The weight of each kept token in the mean when the goal is masked: N / (N - 1), so that
        # mean(x * w) over N is the mean over the N - 1 others. legacy_mask_scale keeps NoMaD's
        # (T_o+2)/(T_o+1) = 5/4 with 6 tokens.
        self.masked_goal_scale = (T + 2) / (T + 1) if config.legacy_mask_scale else N / (N - 1)

    def forward(self, obs_tokens: Tensor, depth_token: Tensor | None, goal_token: Tensor | None,
                goal_mask: Tensor) -> Tensor:
        """obs_tokens (B, T_o+1, D); depth_token (B, D) or None; goal_token (B, D), or None when
        every goal is masked; goal_mask (B,) bool, True = goal masked. Returns ^ic (B, D)."""
        B, _, D = obs_tokens.shape
        if goal_token is None:
            goal_token = obs_tokens.new_zeros(B, D)
        else:
            goal_token = torch.where(goal_mask[:, None], torch.zeros_like(goal_token), goal_token)
        parts = [obs_tokens] + ([depth_token[:, None]] if depth_token is not None else []) + [goal_token[:, None]]
        x = torch.cat(parts, dim=1) + self.pos_enc  # (B, N, D)
        N = x.shape[1]
        padding = torch.zeros(B, N, dtype=torch.bool, device=x.device)  # (B, N), True = no key
        padding[:, -1] = goal_mask
        for layer in self.layers:
            x = layer(x, src_key_padding_mask=padding)  # (B, N, D)
        # Mean over the unmasked tokens: mean(x * w) with w = 0 for a masked goal and
        # masked_goal_scale for the others; w = 1 everywhere when the goal is visible.
        scale = torch.where(goal_mask, self.masked_goal_scale, 1.0).to(x.dtype)[:, None]  # (B, 1)
        weights = torch.ones(B, N, device=x.device, dtype=x.dtype) * scale  # (B, N)
        weights[:, -1] = (~goal_mask).to(x.dtype)
        return (x * weights[..., None]).mean(dim=1)  # (B, D)


# ---------------------------------------------------------------------------------------------
# 7. Distance head f_d
# ---------------------------------------------------------------------------------------------


class ContextHead(nn.Module):
    """An MLP `network` on the context c (B, D), or on its running standardisation (input_norm)."""

    def __init__(self, dim: int, network: nn.Module, input_norm: bool):
        super().__init__()
        self.input_norm = RunningStandardize(dim) if input_norm else None
        self.network = network

    def mlp(self, cond: Tensor) -> Tensor:
        return self.network(cond if self.input_norm is None else self.input_norm(cond))

    def restart_statistics(self) -> None:
        """When the head's input changes meaning (after the distance warm-up stage)."""
        if self.input_norm is not None:
            self.input_norm.restart()


class DistanceHead(ContextHead):
    """f_d: context (B, D) -> temporal distance (B,), offset + scale * MLP(c), where the MLP is
    D -> D/4 -> D/16 -> 1, optionally on the standardised context (upstream: offset 0, scale 1,
    no standardisation)."""

    def __init__(self, dim: int, offset: float = 0.0, scale: float = 1.0, input_norm: bool = False,
                 activation: str = "relu"):
        act = DISTANCE_ACTIVATIONS[activation]
        super().__init__(dim, nn.Sequential(nn.Linear(dim, dim // 4), act(), nn.Linear(dim // 4, dim // 16),
                                            act(), nn.Linear(dim // 16, 1)), input_norm)
        self.offset, self.scale = float(offset), float(scale)

    def normalized(self, cond: Tensor) -> Tensor:
        """MLP(c): (B, D) -> (B,), the distance in units of (d - offset) / scale."""
        return self.mlp(cond).squeeze(-1)

    def forward(self, cond: Tensor) -> Tensor:
        return self.offset + self.scale * self.normalized(cond)

    def squared_error(self, cond: Tensor, distance: Tensor) -> Tensor:
        """L_dist's error, eq. (13), in the MLP's units: (B, D), (B,) labels -> (B,)
        (MLP(c) - (d - offset) / scale)^2, the raw squared error for upstream's offset 0, scale 1."""
        return (self.normalized(cond) - (distance - self.offset) / self.scale) ** 2


class GoalPoseHead(ContextHead):
    """f_p (training only, not in the paper): context (B, D) -> (B, 4), the goal's robot-frame
    (x, y) divided by `scale` and the (cos, sin) of its heading change; an MLP D -> D/4 -> 4 with
    GELU, optionally on the standardised context (as f_d). See FlowNavConfig.goal_pose_weight."""

    def __init__(self, dim: int, scale: float = 1.0, input_norm: bool = False):
        super().__init__(dim, nn.Sequential(nn.Linear(dim, dim // 4), nn.GELU(), nn.Linear(dim // 4, 4)), input_norm)
        self.scale = float(scale)

    def forward(self, cond: Tensor) -> Tensor:
        return self.mlp(cond)

    def target(self, goal_pose: Tensor) -> Tensor:
        """(B, 4) GNMDataset "goal_pose" (x, y in waypoint-spacing units, cos, sin) -> f_p's units."""
        return torch.cat([goal_pose[:, :2] / self.scale, goal_pose[:, 2:]], dim=1)


# ---------------------------------------------------------------------------------------------
# 8. The 1D conditional U-Net v_theta(t, A_t, c) (CFM) or eps_theta(A_k, c, k) (DDPM)
#    Layout of diffusion_policy's ConditionalUnet1D, so that released weights load by name.
# ---------------------------------------------------------------------------------------------


class SinusoidalTimeEmbedding(nn.Module):
    """(B,) time -> (B, dim). CFM feeds float t in [0, 1]; DDPM the integer step k."""

    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, t: Tensor) -> Tensor:
        half = self.dim // 2
        freq = torch.exp(torch.arange(half, device=t.device) * (-math.log(10000.0) / (half - 1)))
        angle = t.float()[:, None] * freq[None]
        return torch.cat([angle.sin(), angle.cos()], dim=-1)


class Conv1dBlock(nn.Module):
    """Conv1d -> GroupNorm -> Mish, length-preserving."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int, n_groups: int):
        super().__init__()
        self.block = nn.Sequential(
            nn.Conv1d(c_in, c_out, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, c_out), nn.Mish(),
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.block(x)


class ConditionalResBlock1D(nn.Module):
    """Two conv blocks with FiLM conditioning in between, plus a residual connection.

    x (B, C_in, L), cond (B, C_cond) -> (B, C_out, L). FiLM: out = scale * out + bias when
    cond_predict_scale, else out + bias (NoMaD's choice).
    """

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel_size: int, n_groups: int,
                 cond_predict_scale: bool):
        super().__init__()
        self.blocks = nn.ModuleList([
            Conv1dBlock(c_in, c_out, kernel_size, n_groups),
            Conv1dBlock(c_out, c_out, kernel_size, n_groups),
        ])
        self.c_out = c_out
        self.cond_predict_scale = cond_predict_scale
        film = 2 * c_out if cond_predict_scale else c_out
        self.cond_encoder = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, film))
        self.residual_conv = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        out = self.blocks[0](x)  # (B, C_out, L)
        film = self.cond_encoder(cond)[..., None]  # (B, C_out or 2 C_out, 1)
        if self.cond_predict_scale:
            scale, bias = film[:, : self.c_out], film[:, self.c_out :]
            out = scale * out + bias
        else:
            out = out + film
        out = self.blocks[1](out)
        return out + self.residual_conv(x)


class Downsample1d(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.conv = nn.Conv1d(dim, dim, 3, 2, 1)

    def forward(self, x: Tensor) -> Tensor:
        return self.conv(x)


class Upsample1d(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.conv = nn.ConvTranspose1d(dim, dim, 4, 2, 1)

    def forward(self, x: Tensor) -> Tensor:
        return self.conv(x)


class ConditionalUnet1D(nn.Module):
    """(B, T_a, 2) action sample, (B,) time, (B, D) context -> (B, T_a, 2) velocity or noise.

    The time embedding (sinusoidal -> Linear 4x -> Mish -> Linear) is concatenated with the
    context into the FiLM condition of every residual block.
    """

    def __init__(self, input_dim: int, global_cond_dim: int, down_dims: tuple[int, ...],
                 step_embed_dim: int, kernel_size: int, n_groups: int, cond_predict_scale: bool):
        super().__init__()
        dims = [input_dim, *down_dims]
        in_out = list(zip(dims[:-1], dims[1:]))
        cond_dim = step_embed_dim + global_cond_dim

        def res(c_in: int, c_out: int) -> ConditionalResBlock1D:
            return ConditionalResBlock1D(c_in, c_out, cond_dim, kernel_size, n_groups, cond_predict_scale)

        self.diffusion_step_encoder = nn.Sequential(
            SinusoidalTimeEmbedding(step_embed_dim), nn.Linear(step_embed_dim, 4 * step_embed_dim),
            nn.Mish(), nn.Linear(4 * step_embed_dim, step_embed_dim),
        )
        self.down_modules = nn.ModuleList()
        for i, (c_in, c_out) in enumerate(in_out):
            last = i == len(in_out) - 1
            self.down_modules.append(nn.ModuleList([
                res(c_in, c_out), res(c_out, c_out), nn.Identity() if last else Downsample1d(c_out),
            ]))
        mid = dims[-1]
        self.mid_modules = nn.ModuleList([res(mid, mid), res(mid, mid)])
        self.up_modules = nn.ModuleList()
        for c_in, c_out in reversed(in_out[1:]):  # every level upsamples (diffusion_policy's `last` never holds)
            self.up_modules.append(nn.ModuleList([res(2 * c_out, c_in), res(c_in, c_in), Upsample1d(c_in)]))
        start = down_dims[0]
        self.final_conv = nn.Sequential(
            Conv1dBlock(start, start, kernel_size, n_groups), nn.Conv1d(start, input_dim, 1)
        )

    def forward(self, sample: Tensor, t: Tensor, global_cond: Tensor) -> Tensor:
        x = sample.transpose(1, 2)  # (B, 2, T_a)
        t = t.reshape(-1).expand(x.shape[0]) if t.numel() == 1 else t.reshape(x.shape[0])  # (B,)
        cond = torch.cat([self.diffusion_step_encoder(t), global_cond], dim=-1)  # (B, E + D)
        skips = []
        for res1, res2, down in self.down_modules:
            x = res2(res1(x, cond), cond)
            skips.append(x)
            x = down(x)
        for block in self.mid_modules:
            x = block(x, cond)
        for res1, res2, up in self.up_modules:
            x = torch.cat([x, skips.pop()], dim=1)
            x = up(res2(res1(x, cond), cond))
        return self.final_conv(x).transpose(1, 2)  # (B, T_a, 2)


# ---------------------------------------------------------------------------------------------
# 9. FlowNav: encode -> (distance, sample), and the two objectives
# ---------------------------------------------------------------------------------------------
# Notation clash. In CFM (FlowNav, eqs. (10)-(12)) A_0 is the noise at t = 0 and A_1 the data at
# t = 1. In DDPM (NoMaD, eqs. (1)-(2)) A_0 is the data and A_k the data after k noising steps.
# So the code names what a tensor is: `trajectory` is the clean, normalised action sequence
# (CFM's A_1, DDPM's A_0), `eps` or `noise` is N(0, I) noise (CFM's A_0, DDPM's eps).


def cfm_path(noise: Tensor, trajectory: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
    """FlowNav's conditional path and target velocity, with sigma = 0, written out:

        A_t = t A_1 + (1 - t) A_0            eq. (11): eq. (9) written for actions
        u_t(A_t | A_0, A_1) = A_1 - A_0      eq. (10): eq. (8) written for actions

    noise A_0 ~ N(0, I) (B, T_a, 2); trajectory A_1, the normalised actions (B, T_a, 2);
    t (B,) in [0, 1]. Returns (A_t, u_t), each (B, T_a, 2).

    `FlowNav.loss` gets the same two tensors from torchcfm's ConditionalFlowMatcher(sigma=0),
    which also draws t ~ U(0, 1); tests/test_model.py checks that the two agree for the same t.
    """
    t = t.reshape(-1, *([1] * (trajectory.dim() - 1)))  # (B, 1, 1): one time per sample
    a_t = t * trajectory + (1 - t) * noise  # A_t, the point on the straight line at time t
    u_t = trajectory - noise  # u_t, the line's constant velocity
    return a_t, u_t


@dataclass
class Losses:
    """What `FlowNav.loss` returns: the total and its parts (scalars)."""

    loss: Tensor  # alpha * dist_loss + (1 - alpha) * action_loss (+ beta * pose_loss)
    action_loss: Tensor  # CFM: ||v_theta - u_t||^2; DDPM: ||eps_theta - eps||^2; masked mean
    dist_loss: Tensor  # (MLP(c) - (distance - offset) / scale)^2 where the goal is visible
    pose_loss: Tensor  # ||f_p(c) - goal pose||^2 where the goal is visible; 0 without f_p

    def as_dict(self) -> dict[str, Tensor]:
        # Not dataclasses.asdict: it deep-copies, which tensors inside an autograd graph refuse.
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    def __getitem__(self, key: str) -> Tensor:
        return getattr(self, key)


class FlowNav(nn.Module):
    """FlowNav (objective="cfm") or NoMaD (objective="ddpm"), with or without the depth token.

    `FlowNav(config)` gives h (with config.use_depth) random weights, silently: for weights that a
    checkpoint supplies right after (`weights.load_flownav`, `weights.from_upstream`). A new model
    whose h is the depth prior config.depth_source names comes from `weights.build(config)`, which
    passes depth_loader=`weights.load_depth_backbone`: a function config -> h (a transformers
    Dinov2Backbone), called where h is built, after f and g, before F, f_d and the U-Net, so that
    seeded alike, `FlowNav(config)` and `weights.build(config)` with depth_source="random" draw
    the same weights.
    """

    def __init__(self, config: FlowNavConfig,
                 depth_loader: Callable[[FlowNavConfig], nn.Module] | None = None):
        super().__init__()
        config.validate()
        self.config = config
        D = config.encoding_size
        self.obs_encoder = ImageEncoder(config, in_channels=3)  # f
        self.goal_encoder = ImageEncoder(config, in_channels=6)  # g
        self.depth = None
        if config.use_depth:
            if depth_loader is not None:
                backbone = depth_loader(config)
            else:
                from transformers import Dinov2Backbone

                backbone = Dinov2Backbone(depth_backbone_config(config))
            self.depth = DepthTokenizer(config, backbone)  # h and its projection
        self.transformer = StateTransformer(config)  # F
        self.dist_head = DistanceHead(D, config.distance_offset, config.distance_scale,
                                      config.distance_input_norm, config.distance_activation)  # f_d
        self.pose_head = GoalPoseHead(D, config.distance_scale, config.distance_input_norm) \
            if config.goal_pose_weight > 0 else None  # f_p, training only
        self.unet = ConditionalUnet1D(  # v_theta / eps_theta
            input_dim=2, global_cond_dim=D, down_dims=config.down_dims,
            step_embed_dim=config.diffusion_step_embed_dim, kernel_size=config.kernel_size,
            n_groups=config.n_groups, cond_predict_scale=config.cond_predict_scale,
        )
        if config.objective == "cfm":
            from torchcfm.conditional_flow_matching import ConditionalFlowMatcher

            self.flow_matcher = ConditionalFlowMatcher(sigma=0.0)  # built once
            self.sampler = Sampler(config)  # eq. (15)
        else:
            from diffusers import DDPMScheduler

            self.noise_scheduler = DDPMScheduler(
                num_train_timesteps=config.num_diffusion_iters, beta_schedule="squaredcos_cap_v2",
                clip_sample=True, prediction_type="epsilon", timestep_spacing=config.ddpm_timestep_spacing,
            )
            self.sampler = Sampler(config, self.noise_scheduler)  # eq. (1)

    # -- perception: ^iO, ^go -> ^ic ----------------------------------------------------------
    def encode_frames(self, frames: Tensor) -> Tensor:
        """f on single frames: (N, 3, H, W) -> (N, D) observation tokens."""
        return self.obs_encoder(frames)

    def encode_goal(self, current: Tensor, goal: Tensor) -> Tensor:
        """g on concat(^io, ^go): (N, 3, H, W) each -> (N, D) goal tokens."""
        return self.goal_encoder(torch.cat([current, goal], dim=1))

    def encode_depth(self, current: Tensor) -> Tensor:
        """h and the depth projection: (N, 3, H, W) -> (N, D) depth tokens ^id."""
        return self.depth(current)

    def fuse(self, obs_tokens: Tensor, depth_token: Tensor | None, goal_token: Tensor | None,
             goal_mask: Tensor) -> Tensor:
        """F (`StateTransformer`): (B, T_o+1, D), (B, D) or None, (B, D) or None (every goal
        masked), (B,) bool, True = goal masked -> ^ic (B, D)."""
        return self.transformer(obs_tokens, depth_token, goal_token, goal_mask)

    def encode(self, obs: Tensor, goal: Tensor | None, goal_mask: Tensor | None = None) -> Tensor:
        """^ic = F(f(^iO), g(^go, ^io), ^id).

        obs (B, 3*(T_o+1), H, W), frames oldest first, ImageNet-normalised; goal (B, 3, H, W)
        or None (exploration); goal_mask (B,) bool, True = masked (default: masked iff goal is
        None). Rows with a masked goal never run the goal encoder. Returns cond (B, D).
        """
        B = obs.shape[0]
        T = self.config.context_size + 1
        if obs.shape[1] != 3 * T:
            raise ValueError(f"obs has {obs.shape[1]} channels; expected 3*(context_size+1)={3 * T}")
        if goal_mask is None:
            goal_mask = torch.full((B,), goal is None, dtype=torch.bool, device=obs.device)
        if goal is None and not bool(goal_mask.all()):
            raise ValueError("goal is None but goal_mask leaves some goals unmasked")
        frames = obs.reshape(B * T, 3, *obs.shape[2:])  # (B*T, 3, H, W), per sample in time order
        obs_tokens = self.encode_frames(frames).view(B, T, -1)  # (B, T, D)
        current = obs[:, -3:]  # ^io (B, 3, H, W)
        depth_token = self.encode_depth(current) if self.config.use_depth else None
        goal_token = None
        keep = ~goal_mask
        if bool(keep.any()):
            goal_token = obs_tokens.new_zeros(B, obs_tokens.shape[-1])
            goal_token[keep] = self.encode_goal(current[keep], goal[keep])
        return self.fuse(obs_tokens, depth_token, goal_token, goal_mask)

    def distance(self, cond: Tensor) -> Tensor:
        """f_d: (B, D) -> (B,) predicted temporal distance to the goal."""
        return self.dist_head(cond)

    def velocity(self, a_t: Tensor, t: Tensor, cond: Tensor) -> Tensor:
        """v_theta(t, A_t, c) (CFM) or eps_theta(A_k, c, k) (DDPM): (B, T_a, 2)."""
        return self.unet(a_t, t, cond)

    # -- objectives --------------------------------------------------------------------------
    def loss(self, batch: Mapping[str, Tensor]) -> Losses:
        """L = alpha L_dist + (1 - alpha) L_action, + beta L_pose where goal_pose_weight = beta > 0
        (an auxiliary loss, not in the paper).

        The paper writes L = L_CFM + L_dist with L_dist = lambda MSE(distance, f_d(c)), eqs.
        (12)-(14); alpha weights the two parts as NoMaD does, which is (1 - alpha) times the
        paper's L with lambda = alpha / (1 - alpha). L_action is L_CFM, eq. (12), for CFM and
        NoMaD's noise-prediction loss, eq. (2), for DDPM.

        batch:
            "obs":         (B, 3*(T_o+1), H, W) uint8 frames (normalised here) or normalised floats
            "goal":        (B, 3, H, W), same
            "actions":     (B, T_a, 2) robot-frame waypoints, in waypoint-spacing units
            "distance":    (B,) temporal distance label
            "action_mask": (B,) 1 where the actions count (not a negative, distance in range)
            "goal_mask":   (B,) bool, optional; default Bernoulli(goal_mask_prob) per sample
            "goal_pose":   (B, 4) the goal's robot-frame (x, y) and (cos, sin) of its heading
                           change; read only with f_p ("negative" (B,) bool, optional, drops rows)
        """
        obs, goal = batch["obs"], batch["goal"]
        if obs.dtype == torch.uint8:
            obs, goal = normalize_images(obs), normalize_images(goal)
        B = obs.shape[0]
        goal_mask = batch.get("goal_mask")
        if goal_mask is None:
            goal_mask = torch.rand(B, device=obs.device) < self.config.goal_mask_prob
        goal_mask = goal_mask.to(torch.bool)
        cond = self.encode(obs, goal, goal_mask)  # (B, D)

        # L_dist, eq. (13), only where the goal was visible: f_d runs on those rows only, so that
        # a standardised head's running estimates describe contexts with a goal, the only ones
        # it is asked about.
        visible = ~goal_mask
        dist_err = self.dist_head.squared_error(cond[visible], batch["distance"].float()[visible])  # (V,)
        dist_loss = dist_err.sum() / visible.sum().clamp_min(1)
        pose_loss = self._pose_loss(cond, batch, visible)

        # The clean action and the noise (mind the clash of notations, above cfm_path).
        trajectory = self.normalized_actions(batch["actions"].float())  # CFM's A_1, DDPM's A_0 (B, T_a, 2)
        eps = torch.randn_like(trajectory)  # N(0, I): CFM's A_0, DDPM's eps (B, T_a, 2)
        if self.config.objective == "cfm":
            # FlowNav's CFM objective with sigma = 0, eqs. (10)-(12):
            #   t ~ U(0, 1)
            #   A_t = t A_1 + (1 - t) A_0                                           (11)
            #   u_t = A_1 - A_0                                                     (10)
            #   L_CFM = E_{t, A_0, A_1} || v_theta(t, A_t, c) - u_t ||^2            (12)
            # torchcfm draws t and returns (t, A_t, u_t); for that t, (A_t, u_t) is exactly
            # cfm_path(eps, trajectory, t) (tests/test_model.py checks it). At sigma = 0 torchcfm
            # also draws an N(0, I) sample that it multiplies by 0; calling it rather than
            # cfm_path keeps the random numbers that training draws as they were.
            t, a_t, u_t = self.flow_matcher.sample_location_and_conditional_flow(eps, trajectory)
            target = u_t  # (B, T_a, 2)
            prediction = self.velocity(a_t, t, cond)  # v_theta(t, A_t, c) (B, T_a, 2)
        else:
            # NoMaD's DDPM objective, eq. (2): k ~ U{0..N-1}, the data noised k steps
            # A_k = sqrt(abar_k) A_0 + sqrt(1 - abar_k) eps, and the network predicts eps.
            k = torch.randint(0, self.config.num_diffusion_iters, (B,), device=trajectory.device)
            a_k = self.noise_scheduler.add_noise(trajectory, eps, k)  # A_k (B, T_a, 2)
            target = eps  # (B, T_a, 2)
            prediction = self.velocity(a_k, k, cond)  # eps_theta(A_k, c, k) (B, T_a, 2)
        # The squared error of eq. (12) (CFM) or eq. (2) (DDPM), averaged over T_a x 2, per sample.
        per_sample = ((prediction - target) ** 2).mean(dim=(1, 2))  # (B,)
        mask = batch["action_mask"].float()
        action_loss = (per_sample * mask).sum() / mask.sum().clamp_min(1.0)
        alpha, beta = self.config.alpha, self.config.goal_pose_weight
        total = alpha * dist_loss + (1 - alpha) * action_loss
        if self.pose_head is not None:
            total = total + beta * pose_loss
        return Losses(total, action_loss, dist_loss, pose_loss)

    def _pose_loss(self, features: Tensor, batch: Mapping[str, Tensor], rows: Tensor) -> Tensor:
        """L_pose = ||f_p(features) - goal pose||^2 (mean over the 4 outputs) over `rows` that
        are not negatives (whose goal lies on another trajectory); 0 without f_p."""
        if self.pose_head is None:
            return features.new_zeros(())
        if "goal_pose" not in batch:
            raise ValueError("goal_pose_weight > 0 needs the batch's 'goal_pose' (B, 4), which "
                             "GNMDataset gives")
        negative = batch.get("negative")
        if negative is not None:
            rows = rows & ~negative.to(torch.bool)
        head = self.pose_head
        target = head.target(batch["goal_pose"].float()[rows])  # (V, 4)
        err = ((head(features[rows]) - target) ** 2).mean(dim=1)  # (V,)
        return err.sum() / rows.sum().clamp_min(1)

    def goal_distance_loss(self, batch: Mapping[str, Tensor]) -> Losses:
        """L_dist with f_d reading the goal token g(^io, ^go) directly: f, h, F and the U-Net
        do not run. The distance warm-up stage of training (TrainConfig.distance_warmup_steps)
        minimises it, every goal visible; the action loss is not computed and reads 0. With f_p
        (goal_pose_weight = beta > 0), beta L_pose on the same token is added.

        Why: through F, the goal token is one of T_o + 3 tokens averaged into c, and at
        initialisation F's output hardly varies across samples, so f_d and g learn slowly and
        at the price of a full step; g alone learns the distance several times faster."""
        obs, goal = batch["obs"], batch["goal"]
        if obs.dtype == torch.uint8:
            obs, goal = normalize_images(obs), normalize_images(goal)
        token = self.encode_goal(obs[:, -3:], goal)  # (B, D)
        dist_loss = self.dist_head.squared_error(token, batch["distance"].float()).mean()
        if self.pose_head is None:
            return Losses(dist_loss, dist_loss.new_zeros(()), dist_loss, dist_loss.new_zeros(()))
        pose_loss = self._pose_loss(token, batch, torch.ones_like(batch["distance"], dtype=torch.bool))
        return Losses(dist_loss + self.config.goal_pose_weight * pose_loss, dist_loss.new_zeros(()),
                      dist_loss, pose_loss)

    def normalized_actions(self, waypoints: Tensor) -> Tensor:
        """(B, T_a, 2) waypoints -> normalised deltas A_1 in [-1, 1]."""
        return normalize_deltas(waypoints_to_deltas(waypoints), self.config.action_min, self.config.action_max)

    def waypoints(self, ndeltas: Tensor) -> Tensor:
        """Normalised deltas (..., T_a, 2) -> robot-frame waypoints (..., T_a, 2)."""
        return self.sampler.waypoints(ndeltas)

    # -- sampling: the Sampler of section 10 on this model's v_theta / eps_theta ----------------
    def sample(self, cond: Tensor, num_samples: int = 8, steps: int = 10,
               generator: torch.Generator | None = None, noise: Tensor | None = None,
               euler_convention: str | None = None, return_normalized: bool = False,
               guidance: float = 1.0, cond_masked: Tensor | None = None) -> Tensor:
        """Draw num_samples action sequences per context.

        cond (B, D); noise: optional starting noise (B, num_samples, T_a, 2), CFM's A_0 and
        DDPM's A_K. CFM is deterministic given the noise; DDPM also draws fresh noise at every
        denoising step, so for an exact reproduction pass a seeded `generator` as well.
        Returns waypoints (B, num_samples, T_a, 2) in the robot frame (waypoint-spacing units):
        the normalised deltas are mapped back with action_min/max and summed up.
        CFM integrates with `euler`, DDPM denoises with `ddpm_denoise`; see both for what
        `steps` (K) means. The loop is `Sampler`'s (section 10), run on `self.velocity`.
        guidance, cond_masked: classifier-free guidance towards the goal (`guided`), from the
        goal-masked context of the same observation (B, D); 1.0 (the paper's sampler) needs none.
        """
        return self.sampler(self.velocity, cond, num_samples, steps, generator, noise,
                            euler_convention, return_normalized, guidance, cond_masked)


# ---------------------------------------------------------------------------------------------
# 10. Samplers: K Euler steps (CFM, eq. (15)) or K DDPM denoising steps (eq. (1)), for any network
# ---------------------------------------------------------------------------------------------


def euler(velocity, x0: Tensor, steps: int, convention: str = "k_evals") -> Tensor:
    """Integrate dx = v(x, t) dt from t = 0 to 1 with the Euler update, eq. (15):

        A_{t+delta} = A_t + delta * v_theta(t, A_t, c).

    convention="k_evals" (this project's K): exactly K velocity evaluations, at t = k/K for
    k = 0..K-1, delta = 1/K. convention="upstream": torchdiffeq's Euler over
    linspace(0, 1, K), which is K - 1 evaluations with delta = 1/(K-1) (K >= 2).
    x0 (N, T_a, 2), the start at t = 0 (for FlowNav the noise A_0); returns x at t = 1 (A_1).
    velocity(x (N, T_a, 2), t (N,)) -> (N, T_a, 2).
    """
    grid = euler_grid(steps, convention, x0.device)
    x = x0
    for t0, t1 in zip(grid[:-1], grid[1:]):
        x = x + (t1 - t0) * velocity(x, t0.expand(x.shape[0]))
    return x


def euler_grid(steps: int, convention: str = "k_evals", device=None) -> Tensor:
    """The t grid of `euler` for K = steps: K + 1 points for "k_evals", K for "upstream"."""
    if convention == "k_evals":
        if steps < 1:
            raise ValueError(f"Euler steps K={steps} must be >= 1")
        return torch.linspace(0.0, 1.0, steps + 1, device=device)
    if convention == "upstream":
        if steps < 2:
            raise ValueError(f"the upstream convention needs K >= 2 grid points, got K={steps}")
        return torch.linspace(0.0, 1.0, steps, device=device)
    raise ValueError(f"unknown Euler convention {convention!r}; choose from {EULER_CONVENTIONS}")


def ddpm_denoise(noise_pred, x: Tensor, scheduler, generator: torch.Generator | None = None) -> Tensor:
    """Run the reverse process over a diffusers scheduler's timesteps, eq. (1):

        A_{k-1} = alpha (A_k - gamma eps_theta(A_k, c, k) + N(0, sigma^2 I)).

    x (N, ...) starts as pure noise A_K; noise_pred(x, k (N,)) -> eps_theta (N, ...). Each step
    removes the predicted noise and adds fresh noise of the scheduled variance (drawn from
    `generator`); the last one returns A_0, DDPM's clean action (CFM calls it A_1).
    """
    for k in scheduler.timesteps:
        eps = noise_pred(x, k.expand(x.shape[0]).to(x.device))
        x = scheduler.step(eps, k, x, generator=generator).prev_sample
    return x


def guided(velocity: Callable[[Tensor, Tensor, Tensor], Tensor], cond: Tensor, cond_masked: Tensor,
           guidance: float) -> Callable[[Tensor, Tensor], Tensor]:
    """Classifier-free guidance (Ho & Salimans, 2022; for flow matching, Zheng et al., 2023,
    "Guided Flows"): the field the sampler integrates becomes

        v_w(A_t, t) = v(A_t, t, c_masked) + w (v(A_t, t, c) - v(A_t, t, c_masked)),

    the same for DDPM's eps. Goal masking (goal_mask_prob) trains one network on both the
    goal's context c and the goal-masked context of the same observation, so both velocities
    come from it, in one batched call. w = 1 is the plain conditional field (the paper's
    sampler), w = 0 exploration's, w > 1 moves each step further from what the observation
    alone suggests towards what the goal adds. cond, cond_masked (N, D), one per row of A_t.
    """
    both = torch.cat([cond, cond_masked])

    def field(a_t: Tensor, t: Tensor) -> Tensor:
        v_goal, v_masked = velocity(torch.cat([a_t, a_t]), torch.cat([t, t]), both).chunk(2)
        return v_masked + guidance * (v_goal - v_masked)
    return field


def check_guidance(guidance: float, cond: Tensor, cond_masked: Tensor | None) -> Tensor:
    """cond_masked, checked against cond (B, D) for a guidance weight other than 1."""
    if not (isinstance(guidance, (int, float)) and math.isfinite(guidance) and guidance >= 0):
        raise ValueError(f"guidance={guidance!r}: must be a finite number >= 0 (1: no guidance)")
    if cond_masked is None or tuple(cond_masked.shape) != tuple(cond.shape):
        shape = None if cond_masked is None else tuple(cond_masked.shape)
        raise ValueError(f"guidance={guidance} needs cond_masked, the goal-masked context, of shape "
                         f"{tuple(cond.shape)}; got {shape}")
    return cond_masked


class Sampler:
    """Action sequences from a network's v_theta / eps_theta: what `FlowNav.sample` runs, and what
    the exported and device models run on their own velocity (policy.SamplingMixin), so that
    none of them borrows FlowNav's methods.

        sampler = Sampler(config, noise_scheduler)      # noise_scheduler: DDPM only
        waypoints = sampler(model.velocity, cond, num_samples=8, steps=K)

    config: a FlowNavConfig (objective, len_traj_pred, action_min / max, euler_convention,
    num_diffusion_iters). noise_scheduler: DDPM's training scheduler (a diffusers
    DDPMScheduler); the K-step inference schedulers are made from its config, once per K.
    """

    def __init__(self, config: FlowNavConfig, noise_scheduler: Any = None):
        if config.objective == "ddpm" and noise_scheduler is None:
            raise ValueError("a DDPM sampler needs the noise_scheduler its network was trained with")
        self.config = config
        self.noise_scheduler = noise_scheduler
        self._inference_schedulers: dict[int, Any] = {}  # K -> the scheduler after set_timesteps(K)

    @torch.no_grad()
    def __call__(self, velocity: Callable[[Tensor, Tensor, Tensor], Tensor], cond: Tensor,
                 num_samples: int, steps: int, generator: torch.Generator | None = None,
                 noise: Tensor | None = None, euler_convention: str | None = None,
                 return_normalized: bool = False, guidance: float = 1.0,
                 cond_masked: Tensor | None = None) -> Tensor:
        """velocity(a_t (N, T_a, 2), t (N,), cond (N, D)) -> (N, T_a, 2): v_theta (CFM) or
        eps_theta (DDPM, t the integer step k). cond (B, D); the rest as `FlowNav.sample`.
        Returns waypoints (B, num_samples, T_a, 2), or with return_normalized the normalised
        deltas (CFM's A_1, DDPM's A_0)."""
        B, T_a = cond.shape[0], self.config.len_traj_pred
        start = self.start_noise(cond, num_samples, generator, noise)  # CFM's A_0, DDPM's A_K (B*S, T_a, 2)
        c = cond.repeat_interleave(num_samples, dim=0)  # (B*S, D), samples of one context adjacent
        if guidance == 1.0:
            def field(a: Tensor, t: Tensor) -> Tensor:
                return velocity(a, t, c)
        else:
            field = guided(velocity, c, check_guidance(guidance, cond, cond_masked)
                           .repeat_interleave(num_samples, dim=0), guidance)
        if self.config.objective == "cfm":
            trajectory = euler(field, start, steps, euler_convention or self.config.euler_convention)  # A_1
        else:
            trajectory = ddpm_denoise(field, start, self.inference_scheduler(steps), generator)  # DDPM's A_0
        trajectory = trajectory.view(B, num_samples, T_a, 2)  # normalised deltas
        return trajectory if return_normalized else self.waypoints(trajectory)

    def check_steps(self, steps: int, euler_convention: str | None = None) -> None:
        """ValueError when this sampler cannot run K = steps (CFM: the Euler grid's least K;
        DDPM: 1..num_diffusion_iters), before any sampling."""
        if self.config.objective == "cfm":
            euler_grid(steps, euler_convention or self.config.euler_convention)
        elif not 1 <= steps <= self.config.num_diffusion_iters:
            raise ValueError(f"DDPM steps K={steps} must be in 1..num_diffusion_iters="
                             f"{self.config.num_diffusion_iters}")

    def start_noise(self, cond: Tensor, num_samples: int, generator: torch.Generator | None = None,
                    noise: Tensor | None = None) -> Tensor:
        """The sampler's start, N(0, I) (CFM's A_0 at t = 0, DDPM's A_K): `noise` (B, num_samples,
        T_a, 2), checked, or drawn from `generator` on cond's device and dtype. Returned as
        (B*num_samples, T_a, 2), the samples of one context adjacent."""
        B, T_a = cond.shape[0], self.config.len_traj_pred
        if noise is None:
            noise = torch.randn((B, num_samples, T_a, 2), generator=generator, device=cond.device,
                                dtype=cond.dtype)
        if noise.shape != (B, num_samples, T_a, 2):
            raise ValueError(f"noise has shape {tuple(noise.shape)}; expected {(B, num_samples, T_a, 2)}")
        return noise.reshape(B * num_samples, T_a, 2)

    def inference_scheduler(self, steps: int):
        """DDPM's scheduler for K = steps denoising steps: diffusers' set_timesteps(K) spaces
        them over the training schedule by the scheduler's timestep_spacing (the config's
        ddpm_timestep_spacing). Made once per K."""
        self.check_steps(steps)
        if steps not in self._inference_schedulers:
            scheduler = type(self.noise_scheduler).from_config(self.noise_scheduler.config)
            scheduler.set_timesteps(steps)
            self._inference_schedulers[steps] = scheduler
        return self._inference_schedulers[steps]

    def waypoints(self, ndeltas: Tensor) -> Tensor:
        """Normalised deltas (..., T_a, 2) -> robot-frame waypoints (..., T_a, 2)."""
        return deltas_to_waypoints(unnormalize_deltas(ndeltas, self.config.action_min, self.config.action_max))


def with_ddpm_spacing(model: "FlowNav", spacing: str) -> "FlowNav":
    """The same DDPM policy sampling with another timestep spacing ("leading" or "trailing",
    FlowNavConfig.ddpm_timestep_spacing): a shallow copy sharing model's weights, its config,
    noise scheduler and sampler made anew. Training is unaffected by the spacing, so a network
    trained under one samples under the other."""
    if model.config.objective != "ddpm":
        raise ValueError(f"ddpm_timestep_spacing is a DDPM setting; this model's objective is "
                         f"{model.config.objective!r}")
    config = dataclasses.replace(model.config, ddpm_timestep_spacing=spacing)  # validated
    twin = copy.copy(model)
    twin.config = config
    twin.noise_scheduler = type(model.noise_scheduler).from_config(model.noise_scheduler.config,
                                                                   timestep_spacing=spacing)
    twin.sampler = Sampler(config, twin.noise_scheduler)
    return twin


def count_parameters(module: nn.Module, trainable_only: bool = False) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)
