"""``python -m flownav_minimal train-depth-prior``: a small Depth-Anything trained on simulated depth.

Depth-Anything-V2 weights cannot be downloaded where this project is built, so the depth
encoder h of FlowNav gets a stand-in: a transformers ``DepthAnythingForDepthEstimation`` (a
DINOv2 backbone with the DPT head) trained from scratch on RGB-to-depth pairs rendered in the
training scenes of ``data/sample``. It is saved in the Hugging Face format, so the same code
that loads ``depth-anything/Depth-Anything-V2-Small-hf`` loads it::

    FlowNavConfig.preset("small", **weights.depth_fields_from_source("data/sample/depth_prior"))

Its backbone has exactly the sizes of the "small" preset (hidden 192, 6 layers, 3 heads, patch
14, position grid for 518 px), so that preset takes it as it is; the DPT head is narrow (neck
24-192, fusion 32). The DPT features are taken after layers 2, 3, 5 and 6 (spread over the depth
as V2-Small's 3, 6, 9, 12 are), so the last feature map, the one FlowNav's depth token uses, is
the final layer, as in V2-Small.

Pipeline (the same as FlowNav's at inference): 96 x 96 RGB -> ImageNet mean / std -> zero-pad to
98 x 98 (7 x 7 patches) -> model -> metric depth (the "metric" head: sigmoid x max_depth) ->
crop back to 96 x 96. Loss: L1 on log depth over pixels with a depth in [MIN_DEPTH, max_depth].
Pairs are rendered at random reachable poses (0.2 m from obstacles, random heading) with random
horizontal flips; ``--near-share`` makes a share of them close-range views facing an obstacle
(`render_pairs`), which random poses hardly give. Glass panels count as surfaces: MuJoCo writes
them into the depth buffer.

Reported on the held-out test scenes: AbsRel = mean |d - d*| / d* and delta < 1.25 = the share
of pixels with max(d / d*, d* / d) < 1.25, against a baseline that predicts the mean training
depth everywhere. Weights are stored as float16 (half the size) and loaded as float32; the model
is rounded to float16 values before it is evaluated, so the saved prior gives exactly the
reported numbers.
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from . import cli
from .cli import CommandError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
MIN_DEPTH = 0.05  # m; pixels nearer than this (none in practice) are not scored
DEFAULT_SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample"


def _shown(path: Path) -> str:
    """A path as metrics.json records it: relative to the repository when inside it."""
    try:
        return path.resolve().relative_to(DEFAULT_SAMPLE.parents[1]).as_posix()
    except ValueError:
        return path.as_posix()


@dataclass(frozen=True)
class PriorSizes:
    """Architecture of the prior. The backbone defaults are the "small" FlowNav preset's."""

    hidden_size: int = 192
    num_layers: int = 6
    num_heads: int = 3
    patch_size: int = 14
    pretrain_size: int = 518  # position-embedding grid (37 x 37 patches), as DINOv2
    neck_hidden_sizes: tuple[int, int, int, int] = (24, 48, 96, 192)
    fusion_hidden_size: int = 32
    head_hidden_size: int = 16
    max_depth: int = 20  # m, the metric head's range (transformers wants an int)

    def out_indices(self) -> list[int]:
        """Four layers spread over the depth, the last one the final layer (1-based)."""
        n = self.num_layers
        return sorted({max(1, math.floor(n * k / 4 + 0.5)) for k in (1, 2, 3, 4)} | {n})[-4:]


def prior_config(sizes: PriorSizes = PriorSizes()):
    """The transformers DepthAnythingConfig of the prior."""
    from transformers import DepthAnythingConfig, Dinov2Config

    out = sizes.out_indices()
    backbone = Dinov2Config(
        hidden_size=sizes.hidden_size, num_hidden_layers=sizes.num_layers,
        num_attention_heads=sizes.num_heads, patch_size=sizes.patch_size,
        image_size=sizes.pretrain_size, out_indices=out, reshape_hidden_states=False,
    )
    factors = [4, 2, 1, 0.5][-len(out):]
    return DepthAnythingConfig(
        backbone_config=backbone, reassemble_hidden_size=sizes.hidden_size,
        reassemble_factors=factors, neck_hidden_sizes=list(sizes.neck_hidden_sizes)[-len(out):],
        fusion_hidden_size=sizes.fusion_hidden_size, head_hidden_size=sizes.head_hidden_size,
        depth_estimation_type="metric", max_depth=sizes.max_depth,
    )


# --------------------------------------------------------------------------------------------
# Data
# --------------------------------------------------------------------------------------------


NEAR_BAND = 0.3  # m beyond the robot's radius: a "near" pair's camera is at most this far from an obstacle
NEAR_YAW = math.radians(20.0)  # and faces the nearest obstacle within this


def render_pairs(scene_seeds: list[int], per_scene: int, seed: int = 0,
                 clearance: float = 0.2, near_share: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """RGB and depth at random reachable poses of each scene.

    near_share of each scene's pairs (rounded) are close-range views instead: the robot's edge
    within NEAR_BAND of an obstacle, facing the nearest one within NEAR_YAW, the views a policy
    has just before it crashes. Random poses hardly give them: on a prior trained on random
    poses alone, the centre of such views read 0.52 m where the median true depth was 0.26
    (AbsRel 1.15, against 0.51 at random poses; held-out scenes 500-507). Those pairs come
    from their own random stream, so near_share 0 renders the pairs it always did.

    Returns:
        rgb (N, 96, 96, 3) uint8 and depth (N, 96, 96) float32 metres, N = per_scene x scenes.
    """
    from flownav_minimal.sim import World  # lazily: MuJoCo only when frames are rendered
    from flownav_minimal.sim.scene import ROBOT_RADIUS

    if not 0.0 <= near_share <= 1.0:
        raise ValueError(f"near_share={near_share!r}: must be within [0, 1]")
    near = round(near_share * per_scene)
    rgbs, depths = [], []
    for scene_seed in scene_seeds:
        world = World(scene_seed)
        rng = np.random.default_rng([seed, scene_seed])
        near_rng = np.random.default_rng([seed, scene_seed, 1])
        grid = world.occupancy()
        try:
            for k in range(per_scene):
                if k < per_scene - near:
                    x, y = grid.sample_point(rng, clearance)
                    yaw = float(rng.uniform(-math.pi, math.pi))
                else:
                    x, y = _near_point(grid, near_rng, ROBOT_RADIUS, scene_seed)
                    yaw = grid.obstacle_direction(x, y) + float(near_rng.uniform(-NEAR_YAW, NEAR_YAW))
                world.reset(pose=(x, y, yaw), render=False)
                rgbs.append(world.render())
                depths.append(world.render_depth())
        finally:
            world.close()
    return np.stack(rgbs), np.stack(depths)


def _near_point(grid, rng: np.random.Generator, radius: float, scene_seed: int,
                tries: int = 10_000) -> tuple[float, float]:
    """A reachable point whose clearance beyond `radius` is within [0, NEAR_BAND]."""
    for _ in range(tries):
        x, y = grid.sample_point(rng, radius + 0.01)
        if grid.clearance_at(x, y) - radius <= NEAR_BAND:
            return x, y
    raise ValueError(f"scene {scene_seed}: no reachable point within {NEAR_BAND} m of an obstacle "
                     f"in {tries} draws")


def pixel_values(rgb: np.ndarray | torch.Tensor, patch_size: int = 14) -> torch.Tensor:
    """(B, H, W, 3) uint8 RGB -> (B, 3, H', W') normalised and zero-padded to a multiple of the
    patch size, as FlowNav's depth encoder sees a frame (96 -> 98)."""
    x = torch.as_tensor(rgb).permute(0, 3, 1, 2).float() / 255.0
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    x = (x - mean) / std
    h, w = x.shape[-2:]
    ph, pw = (-h) % patch_size, (-w) % patch_size
    return F.pad(x, (pw // 2, pw - pw // 2, ph // 2, ph - ph // 2))


def predict(model, rgb: np.ndarray | torch.Tensor, batch: int = 64) -> torch.Tensor:
    """(B, H, W, 3) uint8 -> (B, H, W) predicted metric depth (the padding cropped off)."""
    patch = model.config.backbone_config.patch_size
    h, w = rgb.shape[1:3]
    out = []
    with torch.no_grad():
        for k in range(0, len(rgb), batch):
            x = pixel_values(rgb[k:k + batch], patch)
            d = model(pixel_values=x).predicted_depth  # (b, H', W')
            top, left = (d.shape[-2] - h) // 2, (d.shape[-1] - w) // 2
            out.append(d[:, top:top + h, left:left + w])
    return torch.cat(out)


def depth_metrics(pred: np.ndarray | torch.Tensor, target: np.ndarray | torch.Tensor,
                  max_depth: float = math.inf) -> dict[str, float]:
    """AbsRel and delta < 1.25 over the pixels with a target depth in [MIN_DEPTH, max_depth]."""
    pred = torch.as_tensor(pred, dtype=torch.float64)
    target = torch.as_tensor(target, dtype=torch.float64)
    valid = (target >= MIN_DEPTH) & (target <= max_depth)
    p, t = pred[valid].clamp_min(1e-6), target[valid]
    ratio = torch.maximum(p / t, t / p)
    return {"abs_rel": float(((p - t).abs() / t).mean()), "delta1": float((ratio < 1.25).double().mean())}


# --------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------


def _log_l1(pred: torch.Tensor, target: torch.Tensor, max_depth: float) -> torch.Tensor:
    valid = (target >= MIN_DEPTH) & (target <= max_depth)
    return (pred.clamp_min(1e-4).log() - target.clamp_min(MIN_DEPTH).log()).abs()[valid].mean()


def _round_to_half(model) -> None:
    """Make every parameter and buffer exactly representable in float16 (the saved format)."""
    with torch.no_grad():
        for tensor in list(model.parameters()) + list(model.buffers()):
            if tensor.is_floating_point():
                tensor.copy_(tensor.half().float())


def train_depth_prior(train_rgb: np.ndarray, train_depth: np.ndarray,
                      sizes: PriorSizes = PriorSizes(), steps: int = 4000, batch_size: int = 16,
                      lr: float = 4e-4, warmup: int = 100, seed: int = 0,
                      max_minutes: float | None = None, log_every: int = 250,
                      quiet: bool = False):
    """Train the prior on (N, H, W, 3) uint8 RGB and (N, H, W) depth; returns (model, info).

    AdamW with a linear warm-up and a cosine decay over ``steps``; with ``max_minutes`` the
    schedule runs on the larger of step and time progress, so training anneals and stops in
    time on a slower machine (then it is no longer bit-for-bit reproducible).
    """
    from transformers import DepthAnythingForDepthEstimation

    torch.manual_seed(seed)
    model = DepthAnythingForDepthEstimation(prior_config(sizes)).train()
    optimiser = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=0.01)
    rgb_t = torch.from_numpy(train_rgb)  # (N, H, W, 3) uint8
    depth_t = torch.from_numpy(train_depth)  # (N, H, W)
    h, w = train_depth.shape[1:]
    patch = sizes.patch_size
    g = torch.Generator().manual_seed(seed)
    start = time.perf_counter()
    losses, step = [], 0
    while step < steps:
        elapsed = (time.perf_counter() - start) / 60.0
        progress = step / steps
        if max_minutes is not None:
            if elapsed >= max_minutes:
                break
            progress = max(progress, elapsed / max_minutes)
        scale = min(1.0, (step + 1) / warmup) * 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))
        for group in optimiser.param_groups:
            group["lr"] = lr * scale
        idx = torch.randint(len(rgb_t), (batch_size,), generator=g)
        rgb, depth = rgb_t[idx], depth_t[idx]
        flip = torch.rand(batch_size, generator=g) < 0.5
        rgb = torch.where(flip[:, None, None, None], rgb.flip(2), rgb)
        depth = torch.where(flip[:, None, None], depth.flip(2), depth)
        pred = model(pixel_values=pixel_values(rgb, patch)).predicted_depth
        top, left = (pred.shape[-2] - h) // 2, (pred.shape[-1] - w) // 2
        loss = _log_l1(pred[:, top:top + h, left:left + w], depth, sizes.max_depth)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimiser.step()
        losses.append(loss.item())
        step += 1
        if not quiet and (step % log_every == 0 or step == steps):
            print(f"  step {step:5d}/{steps}  log-L1 {np.mean(losses[-log_every:]):.4f}  "
                  f"lr {lr * scale:.2e}  [{time.perf_counter() - start:.0f} s]", flush=True)
    model.eval()
    _round_to_half(model)
    info = {"steps": step, "planned_steps": steps, "batch_size": batch_size, "lr": lr,
            "final_loss": float(np.mean(losses[-50:])) if losses else None,
            "seconds": round(time.perf_counter() - start, 1)}
    return model, info


def save_prior(model, folder: str | Path, metrics: dict | None = None) -> Path:
    """Save in the Hugging Face format: float16 ``model.safetensors`` (a float32 config, so
    ``from_pretrained`` loads float32), ``config.json``, ``preprocessor_config.json`` and, if
    given, ``metrics.json``."""
    try:  # transformers >= 5 without torchvision: the PIL backend (same settings, no warning)
        from transformers import DPTImageProcessorPil as DPTImageProcessor
    except ImportError:
        from transformers import DPTImageProcessor

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().half().contiguous() if v.is_floating_point() else v
             for k, v in model.state_dict().items()}
    model.config.dtype = "float32"
    model.save_pretrained(folder, state_dict=state)
    # the processor does what pixel_values() does: normalise, then zero-pad to the patch size
    DPTImageProcessor(do_resize=False, do_pad=True,
                      size_divisor=model.config.backbone_config.patch_size, do_normalize=True,
                      image_mean=list(IMAGENET_MEAN),
                      image_std=list(IMAGENET_STD)).save_pretrained(folder)
    if metrics is not None:
        (folder / "metrics.json").write_text(json.dumps(metrics, indent=1) + "\n")
    return folder


def load_prior(folder: str | Path):
    """The prior through the transformers path FlowNav uses (float32, eval mode)."""
    from transformers import DepthAnythingForDepthEstimation

    return DepthAnythingForDepthEstimation.from_pretrained(str(folder)).eval()


def read_scene_seeds(sample: Path) -> tuple[list[int], list[int]]:
    """The (train, test) scene seeds of a make-sample folder's scenes.json; CommandError names
    the file when it is missing or not what make-sample writes."""
    path = Path(sample) / "scenes.json"
    if not path.is_file():
        raise CommandError(f"--sample {sample}: no scenes.json (make it with python -m "
                           "flownav_minimal make-sample --out FOLDER)")
    try:
        scenes = json.loads(path.read_text())
        train, test = ([int(e["seed"]) for e in scenes[split]] for split in ("train", "test"))
    except (ValueError, KeyError, TypeError) as e:
        raise CommandError(f"{path}: not a make-sample scenes.json ({cli.one_line(e)})") from None
    if not train or not test:
        raise CommandError(f"{path}: needs training and held-out scenes, has {len(train)} and {len(test)}")
    return train, test


def make_depth_prior(sample: str | Path = DEFAULT_SAMPLE, out: str | Path | None = None,
                     pairs_per_scene: int = 400, eval_pairs_per_scene: int = 200,
                     steps: int = 4000, batch_size: int = 16, lr: float = 4e-4, seed: int = 0,
                     max_minutes: float | None = 25.0, sizes: PriorSizes = PriorSizes(),
                     threads: int | None = None, quiet: bool = False, near_share: float = 0.0) -> dict:
    """Render pairs from the sample's training scenes, train, evaluate on its held-out scenes,
    save to ``out`` (default ``<sample>/depth_prior``) and refresh the sample's README.
    near_share: the share of close-range pairs in both sets (`render_pairs`)."""
    sample = Path(sample)
    out = Path(out) if out is not None else sample / "depth_prior"
    train_seeds, test_seeds = read_scene_seeds(sample)
    cli.check_output_folder(out, "--out")
    if threads:
        torch.set_num_threads(threads)
    t0 = time.perf_counter()
    train_rgb, train_depth = render_pairs(train_seeds, pairs_per_scene, seed, near_share=near_share)
    test_rgb, test_depth = render_pairs(test_seeds, eval_pairs_per_scene, seed + 1, near_share=near_share)
    if not quiet:
        print(f"train-depth-prior: rendered {len(train_rgb)} training pairs ({len(train_seeds)} "
              f"scenes) and {len(test_rgb)} held-out pairs ({len(test_seeds)} scenes) in "
              f"{time.perf_counter() - t0:.0f} s", flush=True)
    model, info = train_depth_prior(train_rgb, train_depth, sizes, steps, batch_size, lr,
                                    seed=seed, max_minutes=max_minutes, quiet=quiet)
    valid = (train_depth >= MIN_DEPTH) & (train_depth <= sizes.max_depth)
    mean_depth = float(train_depth[valid].mean())
    prior = depth_metrics(predict(model, test_rgb), test_depth, sizes.max_depth)
    baseline = depth_metrics(np.full_like(test_depth, mean_depth), test_depth, sizes.max_depth)
    n_params = sum(p.numel() for p in model.parameters())
    metrics = {
        "description": (
            f"A transformers DepthAnythingForDepthEstimation ({n_params / 1e6:.1f}M parameters; "
            f"DINOv2 backbone hidden {sizes.hidden_size}, {sizes.num_layers} layers, "
            f"{sizes.num_heads} heads, patch {sizes.patch_size}, the \"small\" preset's sizes), "
            f"trained from scratch for {info['steps']} steps on {len(train_rgb)} rendered "
            f"RGB-depth pairs of the {len(train_seeds)} training scenes, and scored on "
            f"{len(test_rgb)} pairs of the {len(test_seeds)} held-out scenes. Load it with "
            f"`FlowNavConfig.preset(\"small\", **depth_fields_from_source(\"{_shown(out)}\"))`."
        ),
        "command": (f"python -m flownav_minimal train-depth-prior --sample {shlex.quote(_shown(sample))}"
                    f" --out {shlex.quote(_shown(out))}"
                    f" --pairs-per-scene {pairs_per_scene} --eval-pairs-per-scene {eval_pairs_per_scene}"
                    f" --steps {steps} --batch-size {batch_size} --lr {lr:g} --seed {seed}"
                    f" --max-minutes {max_minutes or 0:g}"
                    + (f" --near-share {near_share:g}" if near_share else "")),
        "prior": prior,
        "baseline": {**baseline, "what": f"the mean training depth, {mean_depth:.3f} m, everywhere"},
        "train_scenes": train_seeds,
        "test_scenes": test_seeds,
        "pairs": {"train": len(train_rgb), "test": len(test_rgb)},
        "max_depth_m": sizes.max_depth,
        "parameters": n_params,
        "training": info,
    }
    save_prior(model, out, metrics)
    if (sample / "README.md").is_file() and out.resolve() == (sample / "depth_prior").resolve():
        from flownav_minimal.sim.sample import write_readme  # lazily, as World above

        write_readme(sample)
    if not quiet:
        print(f"train-depth-prior: held-out AbsRel {prior['abs_rel']:.3f}, delta<1.25 "
              f"{prior['delta1']:.3f} (mean-depth baseline {baseline['abs_rel']:.3f}, "
              f"{baseline['delta1']:.3f}); saved to {out} "
              f"({sum(f.stat().st_size for f in out.iterdir()) / 1e6:.1f} MB)", flush=True)
    return metrics


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--sample", type=Path, default=DEFAULT_SAMPLE,
                        help="the make-sample folder whose scenes.json names the scenes "
                             "(default: data/sample of this repository)")
    parser.add_argument("--out", type=Path, default=None,
                        help="output folder (default: <sample>/depth_prior)")
    parser.add_argument("--pairs-per-scene", type=cli.positive_int, default=400,
                        help="RGB-depth pairs rendered per training scene (default 400)")
    parser.add_argument("--eval-pairs-per-scene", type=cli.positive_int, default=200,
                        help="pairs per held-out scene for the reported metrics (default 200)")
    parser.add_argument("--steps", type=cli.positive_int, default=4000, help="optimiser steps (default 4000)")
    parser.add_argument("--batch-size", type=cli.positive_int, default=16, help="(default 16)")
    parser.add_argument("--lr", type=cli.positive_float, default=4e-4, help="peak AdamW learning rate (default 4e-4)")
    parser.add_argument("--seed", type=cli.nonnegative_int, default=0)
    parser.add_argument("--max-minutes", type=cli.nonnegative_float, default=25.0,
                        help="stop training after this long, annealing the schedule to fit "
                             "(default 25; 0 for no limit)")
    parser.add_argument("--threads", type=cli.positive_int, default=None, help="torch CPU threads")
    parser.add_argument("--near-share", type=cli.nonnegative_float, default=0.0,
                        help="share of each scene's pairs taken facing the nearest obstacle from within "
                             f"{NEAR_BAND} m of it, in training and held-out pairs (default 0)")


def main(args: argparse.Namespace) -> int:
    if args.near_share > 1:
        raise CommandError(f"--near-share {args.near_share:g}: must be within [0, 1]")
    make_depth_prior(args.sample, args.out, args.pairs_per_scene, args.eval_pairs_per_scene,
                     args.steps, args.batch_size, args.lr, args.seed,
                     args.max_minutes or None, threads=args.threads, near_share=args.near_share)
    return 0
