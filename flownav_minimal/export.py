"""Export FlowNav for a robot's computer: ONNX (onnxruntime) or TorchScript, and run it.

    python -m flownav_minimal export --checkpoint runs/small --format onnx --out exported/small
    python -m flownav_minimal export --upstream nomad.pth --out exported/nomad      # released weights

The model is exported as the pieces `StreamingPolicy` calls, one graph each, so that the
navigator runs on the exported model unchanged and each camera frame is still encoded once:

    piece         method it computes                    inputs -> outputs
    obs_encoder   FlowNav.encode_frames  (f)            frames (N, 3, H, W) -> tokens (N, D)
    goal_encoder  FlowNav.encode_goal    (g)            current, goal (N, 3, H, W) -> tokens (N, D)
    depth         FlowNav.encode_depth   (h, ^id)       frames (N, 3, H, W) -> tokens (N, D)  [use_depth]
    fuse          FlowNav.fuse           (F, ^ic)       obs_tokens (B, T_o+1, D), depth_token (B, D),
                                                        goal_token (B, D), goal_mask (B,) bool -> cond (B, D)
    distance      FlowNav.distance       (f_d)          cond (B, D) -> distance (B,)
    velocity      FlowNav.velocity       (v / eps)      a_t (B, T_a, 2), t (B,) float, cond (B, D) -> (B, T_a, 2)

Every batch axis is dynamic. `manifest.json` beside them holds the FlowNavConfig, the file of
each piece, and DDPM's scheduler config. `ExportedFlowNav(folder)` loads them and implements
`policy.PolicyNetwork`, what `StreamingPolicy` and `Navigator` use; it samples with its own
`model.Sampler` (FlowNav's Euler / DDPM loop), on the velocity of the exported U-Net.

One change is made on a copy of the model before export, changing the numbers by no more than
float32 rounding: the depth token's AdaptiveAvgPool1d becomes the equal fixed matrix product
(the ONNX exporter cannot export adaptive pooling over a dynamic batch). EfficientNet's swish
needs no change: `model.ImageEncoder` already builds it as nn.SiLU, which both exporters trace.
While tracing, nn.TransformerEncoderLayer's fused inference kernel is switched off (it has no
ONNX form), so F is exported as its plain ops.
The ONNX graphs come from torch's TorchScript-based exporter (`dynamo=False`), which needs no
extra package.
"""

from __future__ import annotations

import argparse
import copy
import json
import pickle
import warnings
from pathlib import Path

import torch
import torch.nn as nn
from torch import Tensor

from . import cli
from .cli import CommandError
from .model import FlowNav, FlowNavConfig, Sampler
from .policy import SamplingMixin, quiet_attribute_scan
from .runs import load_model, resolve_checkpoint
from .weights import from_upstream, load_config, save_checkpoint

EXPORT_FORMAT = "flownav-minimal-export/1"
FORMATS = ("onnx", "torchscript")
OPSET = 17  # LayerNormalization is an ONNX op from 17 on; onnxruntime >= 1.14 runs it


# ---------------------------------------------------------------------------------------------
# The pieces: small modules whose forward is exactly one FlowNav method
# ---------------------------------------------------------------------------------------------


class _Piece(nn.Module):
    def __init__(self, model: FlowNav):
        super().__init__()
        self.model = model


class _EncodeFrames(_Piece):
    def forward(self, frames: Tensor) -> Tensor:  # (N, 3, H, W) -> (N, D)
        return self.model.encode_frames(frames)


class _EncodeGoal(_Piece):
    def forward(self, current: Tensor, goal: Tensor) -> Tensor:  # (N, 3, H, W) x 2 -> (N, D)
        return self.model.encode_goal(current, goal)


class _EncodeDepth(_Piece):
    def forward(self, frames: Tensor) -> Tensor:  # (N, 3, H, W) -> (N, D)
        return self.model.encode_depth(frames)


class _Fuse(_Piece):
    def forward(self, obs_tokens: Tensor, depth_token: Tensor | None, goal_token: Tensor,
                goal_mask: Tensor) -> Tensor:  # (B, T_o+1, D), (B, D), (B, D), (B,) -> (B, D)
        return self.model.fuse(obs_tokens, depth_token, goal_token, goal_mask)


class _FuseNoDepth(_Piece):
    def forward(self, obs_tokens: Tensor, goal_token: Tensor, goal_mask: Tensor) -> Tensor:
        return self.model.fuse(obs_tokens, None, goal_token, goal_mask)


class _Distance(_Piece):
    def forward(self, cond: Tensor) -> Tensor:  # (B, D) -> (B,)
        return self.model.distance(cond)


class _Velocity(_Piece):
    def forward(self, a_t: Tensor, t: Tensor, cond: Tensor) -> Tensor:  # -> (B, T_a, 2)
        return self.model.velocity(a_t, t, cond)


class PoolAsMatmul(nn.Module):
    """AdaptiveAvgPool1d(out_len) over a fixed input length, as one matrix product.

    Bin p averages inputs floor(p L / P) .. ceil((p + 1) L / P) - 1, as torch's adaptive
    pooling does; M (L, P) holds 1 / bin size there. x (B, C, L) -> (B, C, P).
    """

    def __init__(self, in_len: int, out_len: int):
        super().__init__()
        m = torch.zeros(in_len, out_len)
        for p in range(out_len):
            lo, hi = (p * in_len) // out_len, -((-(p + 1) * in_len) // out_len)
            m[lo:hi, p] = 1.0 / (hi - lo)
        self.register_buffer("matrix", m)

    def forward(self, x: Tensor) -> Tensor:
        return x @ self.matrix


def exportable_copy(model: FlowNav) -> FlowNav:
    """An eval-mode copy with the export-friendly pooling (see the module docstring)."""
    fast = copy.deepcopy(model).eval().requires_grad_(False)
    if fast.depth is not None:
        config = fast.config
        width, height = config.image_size
        p = config.depth_patch_size
        patches = -(-height // p) * -(-width // p)  # the frame is zero-padded up to multiples of p
        fast.depth.pool = PoolAsMatmul(patches, config.depth_pool_size)
    return fast


def _pieces(model: FlowNav, batch: int = 2) -> dict[str, tuple[nn.Module, tuple, list[str], list[str]]]:
    """name -> (module, example inputs, input names, output names), for `model` (exportable)."""
    c = model.config
    width, height = c.image_size
    D, T, T_a = c.encoding_size, c.context_size + 1, c.len_traj_pred
    g = torch.Generator().manual_seed(0)
    frames = torch.randn(batch, 3, height, width, generator=g)
    tokens = torch.randn(batch, T, D, generator=g)
    token = torch.randn(batch, D, generator=g)
    mask = torch.tensor([False, True] * (batch // 2) + [False] * (batch % 2))
    pieces = {
        "obs_encoder": (_EncodeFrames(model), (frames,), ["frames"], ["tokens"]),
        "goal_encoder": (_EncodeGoal(model), (frames, frames.flip(0)), ["current", "goal"], ["tokens"]),
        "distance": (_Distance(model), (token,), ["cond"], ["distance"]),
        "velocity": (_Velocity(model), (torch.randn(batch, T_a, 2, generator=g), torch.rand(batch, generator=g), token),
                     ["a_t", "t", "cond"], ["velocity"]),
    }
    if c.use_depth:
        pieces["depth"] = (_EncodeDepth(model), (frames,), ["frames"], ["tokens"])
        pieces["fuse"] = (_Fuse(model), (tokens, token, token, mask),
                          ["obs_tokens", "depth_token", "goal_token", "goal_mask"], ["cond"])
    else:
        pieces["fuse"] = (_FuseNoDepth(model), (tokens, token, mask),
                          ["obs_tokens", "goal_token", "goal_mask"], ["cond"])
    return {name: (module.eval(), *rest) for name, (module, *rest) in pieces.items()}


# ---------------------------------------------------------------------------------------------
# Export
# ---------------------------------------------------------------------------------------------


def export_model(model: FlowNav, out_dir: str | Path, fmt: str = "onnx", opset: int = OPSET,
                 meta: dict | None = None) -> Path:
    """Write every piece of `model` and manifest.json into out_dir; returns the manifest path.

    fmt "onnx" (legacy TorchScript-based torch.onnx exporter, dynamo=False) or "torchscript"
    (torch.jit.trace + freeze). The model is not changed.
    """
    if fmt not in FORMATS:
        raise ValueError(f"format {fmt!r}: choose one of {FORMATS}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fast = exportable_copy(model)
    files = {}
    fastpath = torch.backends.mha.get_fastpath_enabled()
    # nn.TransformerEncoderLayer's fused inference kernel has no ONNX export: trace the plain ops.
    torch.backends.mha.set_fastpath_enabled(False)
    try:
        for name, (module, args, inputs, outputs) in _pieces(fast).items():
            files[name] = _export_piece(module, args, inputs, outputs, out / name, fmt, opset)
    finally:
        torch.backends.mha.set_fastpath_enabled(fastpath)
    scheduler = None
    if model.config.objective == "ddpm":
        scheduler = {k: v for k, v in dict(model.noise_scheduler.config).items() if not k.startswith("_")}
    manifest = {
        "format": EXPORT_FORMAT, "backend": fmt, "opset": opset if fmt == "onnx" else None,
        "config": model.config.to_dict(), "pieces": files, "ddpm_scheduler": scheduler,
        "torch": torch.__version__, "meta": dict(meta or {}),
    }
    path = out / "manifest.json"
    path.write_text(json.dumps(manifest, indent=1))
    return path


def _export_piece(module: nn.Module, args: tuple, inputs: list[str], outputs: list[str], stem: Path,
                  fmt: str, opset: int) -> dict:
    path = stem.with_suffix(".onnx" if fmt == "onnx" else ".pt")
    with torch.no_grad(), warnings.catch_warnings(), quiet_attribute_scan():
        warnings.simplefilter("ignore")  # tracer warnings on shape arithmetic
        if fmt == "onnx":
            axes = {n: {0: "batch"} for n in inputs + outputs}
            torch.onnx.export(module, args, str(path), dynamo=False, opset_version=opset,
                              input_names=inputs, output_names=outputs, dynamic_axes=axes)
        else:
            torch.jit.save(torch.jit.freeze(torch.jit.trace(module, args, check_trace=False)), str(path))
    return {"file": path.name, "inputs": inputs, "outputs": outputs}


# ---------------------------------------------------------------------------------------------
# Running an exported model
# ---------------------------------------------------------------------------------------------


class _OrtPiece:
    """One ONNX graph under onnxruntime (the robot runtime's `OnnxPiece`): torch tensors in,
    torch tensors out (CPU)."""

    def __init__(self, path: Path, inputs: list[str], providers, threads: int | None):
        from .deploy.runtime import OnnxPiece

        self.piece = OnnxPiece(path, inputs, providers, threads)

    def __call__(self, *args: Tensor) -> Tensor:
        return torch.from_numpy(self.piece(*(a.detach().cpu().numpy() for a in args)))


class _ScriptPiece:
    def __init__(self, path: Path):
        self.module = torch.jit.load(str(path), map_location="cpu")

    def __call__(self, *args: Tensor) -> Tensor:
        with torch.no_grad():
            return self.module(*[a.cpu() for a in args])


class ExportedFlowNav(SamplingMixin):
    """An exported FlowNav: a `policy.PolicyNetwork` with `velocity` besides; `eval`, `sample` and
    `waypoints` are `policy.SamplingMixin`'s, on the exported velocity.

    folder: what `export_model` wrote. providers: onnxruntime execution providers (e.g.
    ("CUDAExecutionProvider", "CPUExecutionProvider") on a GPU); threads: intra-op threads
    (None: onnxruntime's default). Tensors go in and come out on the CPU, as torch tensors.
    """

    def __init__(self, folder: str | Path, providers=("CPUExecutionProvider",), threads: int | None = None):
        folder = Path(folder)
        path = folder / "manifest.json"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: not an exported model (no manifest.json); "
                                    "write one with `python -m flownav_minimal export`")
        manifest = json.loads(path.read_text())
        if manifest.get("format") != EXPORT_FORMAT:
            raise ValueError(f"{path}: format {manifest.get('format')!r}, expected {EXPORT_FORMAT!r}")
        self.folder, self.manifest = folder, manifest
        self.config = FlowNavConfig.from_dict(manifest["config"], source=str(path))
        self.backend = manifest["backend"]
        needed = {"obs_encoder", "goal_encoder", "fuse", "distance", "velocity"} | (
            {"depth"} if self.config.use_depth else set())
        missing = sorted(needed - set(manifest["pieces"]))
        if missing:
            raise ValueError(f"{path}: pieces {missing} missing")
        self._pieces = {}
        for name, piece in manifest["pieces"].items():
            file = folder / piece["file"]
            if self.backend == "onnx":
                self._pieces[name] = _OrtPiece(file, piece["inputs"], providers, threads)
            else:
                self._pieces[name] = _ScriptPiece(file)
        scheduler = None
        if self.config.objective == "ddpm":
            from diffusers import DDPMScheduler  # DDPM exports only

            scheduler = DDPMScheduler.from_config(manifest["ddpm_scheduler"])
        self.sampler = Sampler(self.config, scheduler)

    # -- the pieces, with FlowNav's signatures ------------------------------------------------
    def encode_frames(self, frames: Tensor) -> Tensor:
        """f: (N, 3, H, W) -> (N, D)."""
        return self._pieces["obs_encoder"](frames)

    def encode_goal(self, current: Tensor, goal: Tensor) -> Tensor:
        """g on concat(^io, ^go): (N, 3, H, W) each -> (N, D)."""
        return self._pieces["goal_encoder"](current, goal)

    def encode_depth(self, current: Tensor) -> Tensor:
        """h and its projection: (N, 3, H, W) -> (N, D)."""
        if not self.config.use_depth:
            raise RuntimeError("this exported model has no depth encoder (use_depth=False)")
        return self._pieces["depth"](current)

    def fuse(self, obs_tokens: Tensor, depth_token: Tensor | None, goal_token: Tensor | None,
             goal_mask: Tensor) -> Tensor:
        """F: (B, T_o+1, D), (B, D) or None, (B, D) or None, (B,) bool -> (B, D)."""
        B, _, D = obs_tokens.shape
        if goal_token is None:  # every goal masked; FlowNav.fuse zeroes masked goal tokens too
            goal_token = obs_tokens.new_zeros(B, D)
        goal_mask = goal_mask.to(torch.bool).expand(B)
        if not self.config.use_depth:
            return self._pieces["fuse"](obs_tokens, goal_token, goal_mask)
        return self._pieces["fuse"](obs_tokens, depth_token, goal_token, goal_mask)

    def distance(self, cond: Tensor) -> Tensor:
        """f_d: (B, D) -> (B,)."""
        return self._pieces["distance"](cond)

    def velocity(self, a_t: Tensor, t: Tensor, cond: Tensor) -> Tensor:
        """v_theta / eps_theta: (B, T_a, 2), (B,) (float t or integer k), (B, D) -> (B, T_a, 2)."""
        t = t.to(torch.float32).reshape(-1).expand(a_t.shape[0])
        return self._pieces["velocity"](a_t, t, cond)


def load_exported(folder: str | Path, device: str = "cpu", threads: int | None = None) -> ExportedFlowNav:
    """ExportedFlowNav with onnxruntime providers picked from a torch-style device name."""
    providers = ("CPUExecutionProvider",)
    if str(device).startswith("cuda"):
        providers = ("CUDAExecutionProvider", "CPUExecutionProvider")
    return ExportedFlowNav(folder, providers, threads)


# ---------------------------------------------------------------------------------------------
# Parity and latency
# ---------------------------------------------------------------------------------------------


def compare(model: FlowNav, exported: ExportedFlowNav, batch: int = 3, seed: int = 0) -> dict[str, float]:
    """Largest absolute difference of every piece, of `encode` and of `sample`, between the
    PyTorch model and its export, on seeded random inputs (batch differs from the export's
    example batch, so the dynamic axes are exercised)."""
    c = model.config
    width, height = c.image_size
    T = c.context_size + 1
    g = torch.Generator().manual_seed(seed)
    frames = torch.randn(batch, 3, height, width, generator=g)
    goals = torch.randn(batch, 3, height, width, generator=g)
    tokens = torch.randn(batch, T, c.encoding_size, generator=g)
    token = torch.randn(batch, c.encoding_size, generator=g)
    mask = torch.arange(batch) % 2 == 1
    noise = torch.randn(batch, 8, c.len_traj_pred, 2, generator=g)

    def diff(a: Tensor, b: Tensor) -> float:
        return float((a.float() - b.float()).abs().max())

    out = {}
    with torch.no_grad():
        out["encode_frames"] = diff(model.encode_frames(frames), exported.encode_frames(frames))
        out["encode_goal"] = diff(model.encode_goal(frames, goals), exported.encode_goal(frames, goals))
        depth = None
        if c.use_depth:
            depth = model.encode_depth(frames)
            out["encode_depth"] = diff(depth, exported.encode_depth(frames))
        out["fuse"] = diff(model.fuse(tokens, depth, token, mask), exported.fuse(tokens, depth, token, mask))
        out["distance"] = diff(model.distance(token), exported.distance(token))
        a_t, t = noise[:, 0], torch.rand(batch, generator=g)
        if c.objective == "ddpm":
            t = torch.randint(0, c.num_diffusion_iters, (batch,), generator=g)
        out["velocity"] = diff(model.velocity(a_t, t, token), exported.velocity(a_t, t, token))
        # End to end: full encode (through the pieces) and K = 2 sampling from the same noise.
        obs = torch.randn(batch, 3 * T, height, width, generator=g)
        cond = model.encode(obs, goals, mask)
        frames_t = obs.reshape(batch * T, 3, height, width)
        cond_x = exported.fuse(exported.encode_frames(frames_t).view(batch, T, -1),
                               exported.encode_depth(obs[:, -3:]) if c.use_depth else None,
                               exported.encode_goal(obs[:, -3:], goals), mask)
        out["encode"] = diff(cond, cond_x)
        out["sample"] = diff(model.sample(cond, 8, 2, noise=noise, generator=torch.Generator().manual_seed(1)),
                             exported.sample(cond, 8, 2, noise=noise, generator=torch.Generator().manual_seed(1)))
    return out


# ---------------------------------------------------------------------------------------------
# Command line: python -m flownav_minimal export
# ---------------------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--checkpoint", help="a checkpoint file, a run directory or its checkpoints/latest")
    source.add_argument("--upstream", type=Path,
                        help="released weights in the upstream layout (NoMaD's nomad.pth, or a FlowNav "
                             "checkpoint): converted into OUT/checkpoint.safetensors, then exported")
    parser.add_argument("--upstream-config", type=Path,
                        help="the upstream model YAML (nomad.yaml / flownav.yaml) of --upstream "
                             "weights not of the paper's size (default: the paper configuration)")
    parser.add_argument("--format", choices=FORMATS, default="onnx")
    parser.add_argument("--out", required=True, type=Path, help="folder for the pieces and manifest.json")
    parser.add_argument("--weights", choices=("ema", "raw"), default="ema")
    parser.add_argument("--opset", type=cli.positive_int, default=OPSET, help="ONNX opset")
    parser.add_argument("--no-check", action="store_true",
                        help="skip comparing the export with PyTorch on random inputs")


def main(args: argparse.Namespace) -> int:
    """Export; 0 with the parity check on stdout. Raises CommandError (one line, exit code 2)
    when an input or --out cannot be used, the export fails or does not match PyTorch."""
    cli.check_output_folder(args.out, "--out")
    try:
        if args.upstream is not None:
            config = load_config(args.upstream_config) if args.upstream_config else None
            model = from_upstream(args.upstream, config)
            args.out.mkdir(parents=True, exist_ok=True)
            path = save_checkpoint(args.out / "checkpoint.safetensors", model,
                                   meta={"converted_from": str(args.upstream)})
            print(f"export: {args.upstream} (upstream layout, {model.config.objective}, "
                  f"use_depth={model.config.use_depth}) -> {path}")
            meta = {"checkpoint": str(path), "upstream": str(args.upstream)}
        else:
            if args.upstream_config:
                raise ValueError("--upstream-config goes with --upstream")
            path = resolve_checkpoint(args.checkpoint)
            model = load_model(path, weights=args.weights)
            meta = {"checkpoint": str(path)}
        manifest = export_model(model, args.out, args.format, args.opset, meta=meta)
    except CommandError:
        raise
    except pickle.UnpicklingError as err:
        raise CommandError(cli.unpickling_refusal(args.upstream, err)) from None
    except (ValueError, OSError, RuntimeError, KeyError) as err:
        raise CommandError(cli.one_line(err)) from None
    print(f"export: {path} -> {manifest.parent} ({args.format})")
    if model.config.objective == "ddpm":
        print("export: a DDPM (NoMaD) model: run it with steps: 10 (-p steps:=10)")
    if args.no_check:
        return 0
    diffs = compare(model, ExportedFlowNav(manifest.parent))
    worst = max(diffs.values())
    print("max |exported - pytorch|: " + ", ".join(f"{k} {v:.1e}" for k, v in diffs.items()))
    if worst > 1e-4:
        raise CommandError(f"the export in {manifest.parent} differs from PyTorch by {worst:.1e} > 1e-4")
    return 0

