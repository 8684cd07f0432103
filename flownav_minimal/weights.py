"""Every file format of flownav-minimal, and the functions that build a FlowNav from one.

Formats, and the functions that write and read them:

    our checkpoints   one .safetensors file, the config as JSON in its header, no pickle:
                      save_checkpoint, load_checkpoint, load_flownav, state_hash
    release files     float16 EMA weights, h left out and named by its folder and SHA-256:
                      save_release, load_flownav
    config YAML       FlowNavConfig's fields, or an upstream nomad.yaml / flownav.yaml:
                      save_config, load_config, config_from_upstream
    upstream weights  a released NoMaD / FlowNav nomad.pth, read with weights_only=True:
                      from_upstream, upstream_to_flownav
    depth prior h     Depth-Anything-V2 (DINOv2) weights, a transformers folder or hub id or an
                      original depth_anything_v2_vits.pth: build, load_depth_backbone,
                      depth_fields_from_source

Which to call for a model:

    weights.build(config)         a new model whose h is read from config.depth_source
    weights.load_flownav(path)    a model from one of our checkpoint or release files
    weights.from_upstream(path)   a model from released NoMaD / FlowNav weights
    model.FlowNav(config)         a new model whose h, if any, has random weights (no warning),
                                  for weights that come from a file right after

The model itself is in `model.py`, which imports nothing from the package and reads no file;
this module imports it, never the reverse.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tempfile
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import torch
import torch.nn as nn
import yaml
from safetensors import safe_open
from safetensors.torch import save_file
from torch import Tensor

from .model import FlowNav, FlowNavConfig, depth_backbone_config, official_dinov2

# ---------------------------------------------------------------------------------------------
# 1. A model and its depth prior h: Depth-Anything-V2 / DINOv2 weights from a folder or a .pth
# ---------------------------------------------------------------------------------------------


def build(config: FlowNavConfig) -> FlowNav:
    """A new FlowNav whose frozen depth encoder h is read from config.depth_source
    (`load_depth_backbone`: a Depth-Anything folder or hub id, an original .pth, or "random"
    with a loud warning). The other weights are freshly initialised, drawn from the global
    torch generator in the same order whatever the source."""
    return FlowNav(config, depth_loader=load_depth_backbone)


def load_depth_backbone(config: FlowNavConfig) -> nn.Module:
    """Build h from config.depth_source. Three sources:

    1. a transformers folder or hub id (DepthAnythingForDepthEstimation.from_pretrained; its
       `.backbone` is kept, the DPT depth head is not needed for the token);
    2. an original `depth_anything_v2_vits.pth` (keys 'pretrained.*' mapped with the qkv split;
       the 'depth_head.*' keys are dropped; the backbone is loaded strictly);
    3. "random": random init, for tests, with a loud warning.

    Each comes back with DINOv2's own position-embedding resize (`model.official_dinov2`), the
    one the released weights were trained under.
    """
    from transformers import Dinov2Backbone  # lazily: transformers takes seconds to import

    source = config.depth_source
    if source == "random":
        warnings.warn(
            "\n" + "!" * 78 + "\nFlowNav depth encoder: RANDOM INIT. No depth prior is present; "
            "the depth token\ncarries no depth information. Set depth_source to a Depth-Anything "
            "folder, hub id\nor depth_anything_v2_vits.pth for real use.\n" + "!" * 78,
            UserWarning, stacklevel=4,  # the line that called build (build -> FlowNav -> here)
        )
        return official_dinov2(Dinov2Backbone(depth_backbone_config(config)))
    if source.endswith((".pth", ".pt")):
        path = Path(source)
        if not path.is_file():
            raise FileNotFoundError(f"depth_source {source!r}: no such file")
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
        ckpt = ckpt.get("state_dict", ckpt) if isinstance(ckpt, dict) else ckpt
        backbone_keys = {k[len("pretrained."):]: v for k, v in ckpt.items() if k.startswith("pretrained.")}
        other = [k for k in ckpt if not k.startswith(("pretrained.", "depth_head."))]
        if not backbone_keys or other:
            raise ValueError(f"{source}: not a Depth-Anything-V2 checkpoint (expected "
                             f"'pretrained.*' and 'depth_head.*' keys; unexpected: {other[:5]})")
        backbone = Dinov2Backbone(depth_backbone_config(config))
        _load_exact(backbone, dinov2_original_to_hf(backbone_keys), source)
        return official_dinov2(backbone)
    from transformers import DepthAnythingForDepthEstimation
    from transformers.utils import logging as hf_logging

    shown = hf_logging.is_progress_bar_enabled()
    hf_logging.disable_progress_bar()  # its "Loading weights n/n" bar, once per stage of a run
    try:
        model = DepthAnythingForDepthEstimation.from_pretrained(source)
    finally:
        if shown:
            hf_logging.enable_progress_bar()
    _check_depth_architecture(config, model.config.backbone_config, source)
    backbone = model.backbone
    backbone.config.reshape_hidden_states = False
    return official_dinov2(backbone)


def depth_fields_from_source(source: str) -> dict[str, int]:
    """Read a transformers Depth-Anything folder or hub id and return the FlowNavConfig depth
    fields that match it, e.g. FlowNavConfig.preset("small", **depth_fields_from_source(p))."""
    from transformers import AutoConfig  # lazily: transformers takes seconds to import

    bc = AutoConfig.from_pretrained(source).backbone_config
    return dict(depth_hidden_size=bc.hidden_size, depth_num_layers=bc.num_hidden_layers,
                depth_num_heads=bc.num_attention_heads, depth_patch_size=bc.patch_size,
                depth_pretrain_size=bc.image_size, depth_source=source)


def _check_depth_architecture(config: FlowNavConfig, hf_config, source: str) -> None:
    expected = {
        "depth_hidden_size": hf_config.hidden_size, "depth_num_layers": hf_config.num_hidden_layers,
        "depth_num_heads": hf_config.num_attention_heads, "depth_patch_size": hf_config.patch_size,
        "depth_pretrain_size": hf_config.image_size,
    }
    wrong = {k: v for k, v in expected.items() if getattr(config, k) != v}
    if wrong:
        raise ValueError(f"depth_source {source!r} has {wrong}, which the FlowNavConfig does not "
                         f"match; set these fields (see depth_fields_from_source)")


def dinov2_original_to_hf(state: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """Original DINOv2 keys (as in depth_anything_v2_vits.pth, minus 'pretrained.') -> the
    transformers Dinov2Backbone layout. The fused attn.qkv is split into q, k and v."""
    top = {
        "cls_token": "embeddings.cls_token",
        "mask_token": "embeddings.mask_token",
        "pos_embed": "embeddings.position_embeddings",
        "patch_embed.proj.weight": "embeddings.patch_embeddings.projection.weight",
        "patch_embed.proj.bias": "embeddings.patch_embeddings.projection.bias",
        "norm.weight": "layernorm.weight",
        "norm.bias": "layernorm.bias",
    }
    block = {
        "norm1": "norm1", "norm2": "norm2", "attn.proj": "attention.o_proj",
        "mlp.fc1": "mlp.fc1", "mlp.fc2": "mlp.fc2",
    }
    out: dict[str, Tensor] = {}
    for key, value in state.items():
        if key in top:
            out[top[key]] = value
            continue
        parts = key.split(".")
        if parts[0] != "blocks" or len(parts) < 4:
            raise KeyError(f"unexpected DINOv2 key {key!r}")
        i, rest = parts[1], ".".join(parts[2:])
        prefix = f"encoder.layer.{i}."
        if rest.startswith("attn.qkv."):
            kind = rest.rsplit(".", 1)[1]  # weight or bias
            for name, chunk in zip(("q_proj", "k_proj", "v_proj"), value.chunk(3, dim=0)):
                out[f"{prefix}attention.{name}.{kind}"] = chunk.clone()
        elif rest in ("ls1.gamma", "ls2.gamma"):
            out[f"{prefix}layer_scale{rest[2]}.lambda1"] = value
        else:
            sub, kind = rest.rsplit(".", 1)
            if sub not in block:
                raise KeyError(f"unexpected DINOv2 key {key!r}")
            out[f"{prefix}{block[sub]}.{kind}"] = value
    return out


# ---------------------------------------------------------------------------------------------
# 2. The config as YAML: ours (FlowNavConfig's field names), or an upstream nomad.yaml
# ---------------------------------------------------------------------------------------------

# Keys of an upstream nomad.yaml / flownav.yaml that configure training, data or logging rather
# than the model. They are accepted (and returned) by `config_from_upstream`, not stored in the
# model config; the training config reads them.
UPSTREAM_TRAINING_KEYS = frozenset(
    """project_name run_name train batch_size epochs gpu_ids num_workers lr optimizer clipping
    max_norm scheduler warmup warmup_epochs cyclic_period plateau_patience plateau_factor seed
    distance action datasets normalize context_type obs_type goal_type eval_fraction
    wandb_log_freq print_log_freq image_log_freq num_images_log pairwise_test_freq eval_freq
    load_run use_wandb train_subset eval_batch_size weight_decay learn_angle
    negative_mining""".split()
)
# Upstream model keys that name a choice this implementation makes only one way.
_UPSTREAM_FIXED = {
    "model_type": ("nomad", "flownav"),
    "vision_encoder": ("nomad_vint", "flownav_vint", "nomad_vint_depth"),
    "attn_unet": (False,),
}


def save_config(config: FlowNavConfig, path: str | os.PathLike) -> None:
    """Write the config as YAML, one FlowNavConfig field per key, in the fields' order."""
    Path(path).write_text(yaml.safe_dump(config.to_dict(), sort_keys=False))


def load_config(path: str | os.PathLike) -> FlowNavConfig:
    """Load our own YAML (FlowNavConfig's field names), or an upstream nomad.yaml/flownav.yaml."""
    d = yaml.safe_load(Path(path).read_text()) or {}
    if not isinstance(d, dict):
        raise ValueError(f"{path}: expected a mapping of config keys, got {type(d).__name__}")
    fields = {f.name for f in dataclasses.fields(FlowNavConfig)}
    if set(d) <= fields:
        return FlowNavConfig.from_dict(d, source=str(path))
    return config_from_upstream(d, source=str(path))[0]


def config_from_upstream(d: Mapping[str, Any], source: str = "upstream config"
                         ) -> tuple[FlowNavConfig, dict[str, Any]]:
    """Read the model keys of an upstream nomad.yaml / flownav.yaml (as a mapping).

    Returns (config, training_keys). Training keys (batch_size, lr, ...) are handed back for
    the training config; a key that neither knows raises ValueError naming it.
    """
    fields = {f.name for f in dataclasses.fields(FlowNavConfig)}
    model: dict[str, Any] = {}
    training: dict[str, Any] = {}
    for key, value in d.items():
        if key in _UPSTREAM_FIXED:
            if value not in _UPSTREAM_FIXED[key]:
                raise ValueError(f"{source}: {key}={value!r} is not supported "
                                 f"(expected one of {_UPSTREAM_FIXED[key]})")
        elif key == "model_type":
            pass
        elif key in fields:
            model[key] = value
        elif key in UPSTREAM_TRAINING_KEYS:
            training[key] = value
        else:
            raise ValueError(f"{source}: unknown key {key!r} (neither a model key of "
                             "FlowNavConfig nor a known training key)")
    if d.get("model_type") == "nomad":
        model.setdefault("objective", "ddpm")
        model.setdefault("use_depth", False)
    elif d.get("model_type") == "flownav":
        model.setdefault("objective", "cfm")
    return FlowNavConfig(**model), training


# ---------------------------------------------------------------------------------------------
# 3. Our checkpoints: one safetensors file, the config in its JSON header
# ---------------------------------------------------------------------------------------------

CHECKPOINT_FORMAT = "flownav-minimal/1"


@dataclass
class Checkpoint:
    """One checkpoint file: a safetensors file whose JSON header carries the config.

    Tensors are stored under prefixes: "model." (every weight, the frozen depth encoder
    included, so the file needs nothing else), "ema." (EMA weights, optional) and "extra."
    (anything a trainer adds: optimizer state, RNG states). `meta` is free-form JSON.
    """

    config: FlowNavConfig
    model: dict[str, Tensor]
    ema: dict[str, Tensor] = field(default_factory=dict)
    extra: dict[str, Tensor] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)


def save_checkpoint(path: str | os.PathLike, model: FlowNav, ema: Mapping[str, Tensor] | None = None,
                    extra: Mapping[str, Tensor] | None = None, meta: Mapping[str, Any] | None = None) -> Path:
    """Write a checkpoint atomically: a temporary file in the same folder, then a rename."""
    tensors = {f"model.{k}": v for k, v in model.state_dict().items()}
    tensors.update({f"ema.{k}": v for k, v in (ema or {}).items()})
    tensors.update({f"extra.{k}": v for k, v in (extra or {}).items()})
    return _write_checkpoint(Path(path), model.config, tensors, meta)


def _write_checkpoint(path: Path, config: FlowNavConfig, tensors: Mapping[str, Tensor],
                      meta: Mapping[str, Any] | None) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().contiguous().cpu() for k, v in tensors.items()}
    header = {"format": CHECKPOINT_FORMAT, "config": json.dumps(config.to_dict()),
              "meta": json.dumps(dict(meta or {}))}
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        save_file(_unshare(tensors), tmp, metadata=header)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        if path.is_file() and _same_content(Path(tmp), path):
            Path(tmp).unlink()  # leave the file's bytes as they are (see _same_content)
        else:
            os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _same_content(a: Path, b: Path) -> bool:
    """Do two safetensors files hold the same metadata and tensors? safetensors writes the
    metadata keys in hash-map order, which changes from process to process, so equal content
    can come out as different bytes; comparing content keeps a rewritten release file unchanged."""
    with safe_open(str(a), "pt") as fa, safe_open(str(b), "pt") as fb:
        if fa.metadata() != fb.metadata() or set(fa.keys()) != set(fb.keys()):
            return False
        for key in fa.keys():
            x, y = fa.get_tensor(key), fb.get_tensor(key)
            if x.dtype != y.dtype or x.shape != y.shape or not torch.equal(x, y):
                return False
    return True


def _unshare(tensors: dict[str, Tensor]) -> dict[str, Tensor]:
    """safetensors refuses tensors sharing memory; clone the second and later views."""
    seen: set[int] = set()
    out = {}
    for k, v in tensors.items():
        ptr = v.untyped_storage().data_ptr() if v.numel() else -1
        out[k] = v.clone() if ptr in seen else v
        seen.add(ptr)
    return out


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> Checkpoint:
    """Read a checkpoint written by `save_checkpoint` (no pickle involved)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path}: no such file")
    try:
        with safe_open(str(path), framework="pt", device=str(map_location)) as f:
            header = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except Exception as e:  # safetensors raises its own error types for a damaged file
        raise ValueError(f"checkpoint {path}: not a readable safetensors file ({e})") from e
    if header.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"checkpoint {path}: format {header.get('format')!r}, expected "
                         f"{CHECKPOINT_FORMAT!r}")
    parts: dict[str, dict[str, Tensor]] = {"model": {}, "ema": {}, "extra": {}}
    for key, value in tensors.items():
        prefix, _, rest = key.partition(".")
        if prefix not in parts:
            raise ValueError(f"checkpoint {path}: tensor {key!r} is outside model./ema./extra.")
        parts[prefix][rest] = value
    try:
        config_dict, meta = json.loads(header["config"]), json.loads(header.get("meta", "{}"))
    except KeyError as e:
        raise ValueError(f"checkpoint {path}: its header lacks the entry {e}") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"checkpoint {path}: its header holds damaged JSON ({e.msg} at character "
                         f"{e.pos})") from None
    config = FlowNavConfig.from_dict(config_dict, source=str(path))
    return Checkpoint(config, parts["model"], parts["ema"], parts["extra"], meta)


def load_flownav(path: str | os.PathLike, weights: str = "ema",
                 map_location: str | torch.device = "cpu") -> FlowNav:
    """Rebuild a model, in eval mode, from one of our checkpoint files alone, or from a release
    file and the depth prior it names. weights="ema" takes the EMA weights where the checkpoint
    has them, "raw" the optimised ones."""
    ckpt = load_checkpoint(path, map_location)
    state = dict(ckpt.model)
    if weights == "ema" and ckpt.ema:
        state.update(ckpt.ema)
    elif weights not in ("ema", "raw"):
        raise ValueError(f"weights={weights!r}: choose 'ema' or 'raw'")
    if "depth_backbone" in ckpt.meta:  # a release file: h comes from the shipped prior
        model = build(_release_depth_config(ckpt, Path(path)))
        _check_release_backbone(model, ckpt.meta["depth_backbone"], Path(path))
        state.update({f"depth.backbone.{k}": v for k, v in model.depth.backbone.state_dict().items()})
    else:
        model = FlowNav(ckpt.config)
    _load_exact(model, state, str(path))
    return model.eval()


def state_hash(state: Mapping[str, Tensor]) -> str:
    """SHA-256 over the names, dtypes, shapes and bytes of a state dict (name order)."""
    h = hashlib.sha256()
    for name in sorted(state):
        t = state[name].detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def _load_exact(module: nn.Module, state: Mapping[str, Tensor], source: str) -> None:
    """load_state_dict(strict=True), with one error that lists every mismatching key."""
    own = module.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shapes = sorted(f"{k}: checkpoint {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
                    for k in set(own) & set(state) if state[k].shape != own[k].shape)
    if missing or unexpected or shapes:
        def show(keys: list[str]) -> str:
            return ", ".join(keys[:3]) + (f", ... ({len(keys)} in all)" if len(keys) > 3 else "")

        lines = [f"{source} does not fit this model (is it another variant or size?)"]
        if missing:
            lines.append(f"  missing from the checkpoint: {show(missing)}")
        if unexpected:
            lines.append(f"  not in the model: {show(unexpected)}")
        if shapes:
            lines.append(f"  shape mismatches: {show(shapes)}")
        raise ValueError("\n".join(lines))
    module.load_state_dict(state, strict=True)


# ---------------------------------------------------------------------------------------------
# 4. Release files: float16 weights to ship, h referenced by its folder and SHA-256
# ---------------------------------------------------------------------------------------------


RELEASE_SKIPS = "depth.backbone."  # the frozen h: a release names its folder instead of holding it


def release_rounded(model: FlowNav) -> FlowNav:
    """`model`, in place, with the weights its release file would hold: every floating tensor
    but h's rounded to float16 and back, as `save_release` writes and `load_flownav` reads them,
    so that an evaluation of it is one of the shipped checkpoint. The rounding moves a waypoint
    by well under a millimetre, but a closed loop amplifies any change: the small FlowNav of
    `reproduce` reached the goal in 31 of 48 untuned navigation runs at float32 and in 26 rounded."""
    with torch.no_grad():
        for name, tensor in model.state_dict().items():
            if tensor.is_floating_point() and not name.startswith(RELEASE_SKIPS):
                tensor.copy_(tensor.half())
    return model


def save_release(path: str | os.PathLike, model: FlowNav, weights: Mapping[str, Tensor] | None = None,
                 meta: Mapping[str, Any] | None = None) -> Path:
    """A small file to ship: float16 weights (`weights`, e.g. the EMA state, over the model's
    own), no optimizer or EMA copy, and without the frozen depth encoder h when it comes from
    a folder (the depth prior ships once, beside the checkpoints, instead of inside each).

    The file records h's folder relative to its own, and the SHA-256 of h's weights, so that
    `load_flownav` loads the very encoder the policy was trained with, or says why not.
    Loading casts back to float32; the float16 rounding moves a waypoint by well under a
    millimetre on the small config (tests/test_checkpoints.py)."""
    path = Path(path)
    state = {**model.state_dict(), **dict(weights or {})}
    meta = dict(meta or {})
    if model.config.use_depth:
        source = Path(model.config.depth_source)
        if not source.is_dir():
            raise ValueError(f"save_release: depth_source {model.config.depth_source!r} is not a folder; "
                             "a release file leaves h out and needs its folder to ship beside it")
        backbone = {k[len(RELEASE_SKIPS):]: v for k, v in state.items() if k.startswith(RELEASE_SKIPS)}
        state = {k: v for k, v in state.items() if not k.startswith(RELEASE_SKIPS)}
        meta["depth_backbone"] = {
            "folder": os.path.relpath(source.resolve(), path.parent.resolve()),
            "sha256": state_hash(backbone),
        }
    half = {f"model.{k}": v.half() if v.is_floating_point() else v for k, v in state.items()}
    return _write_checkpoint(path, model.config, half, meta)


def _release_depth_config(ckpt: Checkpoint, path: Path) -> FlowNavConfig:
    folder = (path.parent / ckpt.meta["depth_backbone"]["folder"]).resolve()
    if not folder.is_dir():
        raise FileNotFoundError(f"checkpoint {path}: its depth encoder h lives in {folder}, which "
                                "does not exist (the release file leaves h out; keep the folder beside it)")
    return dataclasses.replace(ckpt.config, depth_source=str(folder))


def _check_release_backbone(model: FlowNav, record: Mapping[str, str], path: Path) -> None:
    got = state_hash(model.depth.backbone.state_dict())
    if got != record["sha256"]:
        raise ValueError(f"checkpoint {path}: the depth encoder in {model.config.depth_source} is not "
                         f"the one this policy was trained with (SHA-256 {got[:12]}..., expected "
                         f"{record['sha256'][:12]}...)")


# ---------------------------------------------------------------------------------------------
# 5. Released NoMaD / FlowNav weights (visualnav-transformer's key layout)
# ---------------------------------------------------------------------------------------------

# Upstream (visualnav-transformer NoMaD / FlowNav) names -> names here, by prefix.
_UPSTREAM_PREFIXES = [
    ("vision_encoder.obs_encoder.", "obs_encoder.net."),
    ("vision_encoder.goal_encoder.", "goal_encoder.net."),
    ("vision_encoder.compress_obs_enc.", "obs_encoder.proj."),
    ("vision_encoder.compress_goal_enc.", "goal_encoder.proj."),
    ("vision_encoder.compress_depth_enc.2.", "depth.proj."),
    ("vision_encoder.sa_encoder.", "transformer."),
    ("noise_pred_net.", "unet."),
    ("dist_pred_net.", "dist_head."),
]
# Saved upstream but never used in the forward pass.
_UPSTREAM_UNUSED = ("vision_encoder.obs_encoder._fc.", "vision_encoder.goal_encoder._fc.",
                    "vision_encoder.sa_layer.")
# Upstream's sinusoidal positional encoding (1, N, D), saved with the weights; here a buffer
# that the config computes (F's `StateTransformer.pos_enc`), so it is checked, not loaded.
_UPSTREAM_POS_ENC = "vision_encoder.positional_encoding.pos_enc"


def from_upstream(source: str | os.PathLike | Mapping[str, Tensor],
                  config: FlowNavConfig | None = None) -> FlowNav:
    """Load a released NoMaD `nomad.pth` or FlowNav checkpoint (path or state dict), in eval mode.

    Without a config, the paper preset is used: NoMaD (ddpm, no depth) when the weights
    have no depth encoder, else FlowNav (cfm, depth). FlowNav weights switch on
    legacy_mask_scale so they compute what they computed upstream. Unused upstream tensors
    (the EfficientNet classifiers, the template layer `sa_layer`) are checked and dropped;
    every parameter of the model must be assigned.
    """
    state = source
    name = "state dict"
    if not isinstance(source, Mapping):
        name = str(source)
        state = torch.load(source, map_location="cpu", weights_only=True)
    for wrapper in ("state_dict", "model"):
        if wrapper in state and isinstance(state[wrapper], Mapping):
            state = state[wrapper]
    has_depth = any(k.startswith("vision_encoder.depth_encoder.") for k in state)
    if config is None:
        config = FlowNavConfig.preset("paper", objective="cfm" if has_depth else "ddpm",
                                      use_depth=has_depth)
    if config.use_depth != has_depth:
        raise ValueError(f"{name}: the weights {'have' if has_depth else 'have no'} a depth "
                         f"encoder but config.use_depth={config.use_depth}")
    if has_depth and not config.legacy_mask_scale:
        config = dataclasses.replace(config, legacy_mask_scale=True)
    mapped = upstream_to_flownav(state, name)
    pos = mapped.pop("pos_enc", None)
    model = FlowNav(config)
    if pos is not None:
        _check_positional_encoding(pos, model.transformer.pos_enc, name)
    _load_exact(model, mapped, name)
    return model.eval()


def upstream_to_flownav(state: Mapping[str, Tensor], source: str = "state dict") -> dict[str, Tensor]:
    """Rename an upstream NoMaD / FlowNav state dict to this model's keys.

    The depth encoder, saved upstream in the original DINOv2 layout, goes through
    `dinov2_original_to_hf`. The positional encoding comes back as "pos_enc" for checking.
    A key that is neither mapped nor known to be unused raises ValueError.
    """
    out: dict[str, Tensor] = {}
    depth: dict[str, Tensor] = {}
    unknown = []
    for key, value in state.items():
        if key.startswith(_UPSTREAM_UNUSED):
            continue
        if key == _UPSTREAM_POS_ENC:
            out["pos_enc"] = value
            continue
        if key.startswith("vision_encoder.depth_encoder."):
            depth[key[len("vision_encoder.depth_encoder."):]] = value
            continue
        for old, new in _UPSTREAM_PREFIXES:
            if key.startswith(old):
                out[new + key[len(old):]] = value
                break
        else:
            unknown.append(key)
    if unknown:
        raise ValueError(f"{source}: unknown upstream keys {unknown[:10]}")
    if depth:
        out.update({f"depth.backbone.{k}": v for k, v in dinov2_original_to_hf(depth).items()})
    return out


def _check_positional_encoding(pos: Tensor, ours: Tensor, source: str) -> None:
    """Upstream saves its sinusoidal positional encoding (1, N, D) with the weights, under
    `_UPSTREAM_POS_ENC`; it must be the one this config computes (`model.sinusoidal_positions`),
    to 1e-5. The error, one line, names the key and says whether the shapes or the values
    differ, and for values by how much (the max absolute difference) and where."""
    key = _UPSTREAM_POS_ENC
    if pos.shape != ours.shape:
        raise ValueError(f"{source}: {key} has shape {tuple(pos.shape)}, but this config's positional "
                         f"encoding is {tuple(ours.shape)} (1, num_tokens, encoding_size)")
    pos = pos.to(ours.dtype)
    if not torch.allclose(pos, ours, atol=1e-5):
        diff = (pos - ours).abs()  # (1, N, D)
        token, channel = divmod(int(diff.flatten().argmax()), ours.shape[-1])
        raise ValueError(f"{source}: {key}: the shapes agree, {tuple(pos.shape)}, but the values differ "
                         f"from this config's sinusoidal positional encoding: max |difference| "
                         f"{float(diff.max()):.3g} at token {token}, channel {channel}; "
                         f"{int((diff > 1e-5).sum())} of {diff.numel()} values differ by more than 1e-5")
