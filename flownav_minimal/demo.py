"""A first run that needs no data: train the tiny FlowNav on synthetic corridors and forks.

Each synthetic observation is a corridor whose colour tells where it leads:

    red    the corridor bends left                      (one mode)
    blue   the corridor bends right                     (one mode)
    green  a fork: left or right with equal probability (two modes)

The policy must learn that green images have a bimodal action distribution, the situation of
a robot at an intersection. The demo trains for a few hundred steps with the goal masked
(exploration), prints the loss as it falls, and saves a figure of sampled trajectories for
each corridor at K = 1, 2, 5 and 10 Euler steps.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import torch
from torch import Tensor

from .model import FlowNav, FlowNavConfig, normalize_images

KINDS = ("left", "right", "fork")
COLOURS = {"left": (200, 40, 40), "right": (40, 60, 200), "fork": (40, 180, 60)}


def arc(turn: Tensor, steps: int) -> Tensor:
    """Waypoints (N, steps, 2) of unit-speed arcs; turn (N,) is the total heading change."""
    k = torch.arange(1, steps + 1, dtype=torch.float32)  # (steps,)
    heading = turn[:, None] * k / steps  # (N, steps)
    dx, dy = torch.cos(heading), torch.sin(heading)
    return torch.stack([dx.cumsum(1), dy.cumsum(1)], dim=-1)



def synthetic_batch(config: FlowNavConfig, batch_size: int, generator: torch.Generator,
                    kinds: list[str] | None = None) -> dict[str, Tensor]:
    """A batch in the layout FlowNav.loss expects, goal masked (exploration)."""
    if kinds is None:
        idx = torch.randint(0, len(KINDS), (batch_size,), generator=generator)
        kinds = [KINDS[i] for i in idx]
    width, height = config.image_size
    frames = config.context_size + 1
    obs = torch.zeros(batch_size, 3 * frames, height, width, dtype=torch.uint8)
    side = torch.ones(batch_size)
    for i, kind in enumerate(kinds):
        colour = torch.tensor(COLOURS[kind], dtype=torch.float32).view(3, 1, 1).repeat(frames, 1, 1)
        noise = torch.randn(3 * frames, height, width, generator=generator) * 20
        obs[i] = (colour + noise).clamp(0, 255).to(torch.uint8)
        if kind == "right":
            side[i] = -1
        elif kind == "fork":
            side[i] = 1 if torch.rand((), generator=generator) < 0.5 else -1
    turn = side * math.pi / 2 * (0.8 + 0.4 * torch.rand(batch_size, generator=generator))
    return {
        "obs": obs,
        "goal": torch.zeros(batch_size, 3, height, width, dtype=torch.uint8),
        "goal_mask": torch.ones(batch_size, dtype=torch.bool),
        "actions": arc(turn, config.len_traj_pred) * 0.8,
        "distance": torch.zeros(batch_size),
        "action_mask": torch.ones(batch_size),
    }


def train_demo(steps: int = 300, batch_size: int = 32, seed: int = 0, log_every: int = 25,
               objective: str = "cfm") -> tuple[FlowNav, list[float]]:
    torch.manual_seed(seed)
    config = FlowNavConfig.preset("tiny", objective=objective, use_depth=False)
    model = FlowNav(config)
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-3, weight_decay=1e-4)
    generator = torch.Generator().manual_seed(seed)
    losses = []
    start = time.perf_counter()
    for step in range(1, steps + 1):
        loss = model.loss(synthetic_batch(config, batch_size, generator)).loss
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
        if step % log_every == 0 or step == 1:
            recent = sum(losses[-log_every:]) / len(losses[-log_every:])
            print(f"step {step:4d}  loss {recent:.4f}  ({time.perf_counter() - start:.0f} s)", flush=True)
    return model.eval(), losses


def plot(model: FlowNav, losses: list[float], out: Path, ks=(1, 2, 5, 10), num_samples: int = 16) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    config = model.config
    fig, axes = plt.subplots(len(KINDS), len(ks) + 1, figsize=(3 * (len(ks) + 1), 3 * len(KINDS)))
    generator = torch.Generator().manual_seed(1)
    for r, kind in enumerate(KINDS):
        batch = synthetic_batch(config, 1, generator, kinds=[kind])
        cond = model.encode(normalize_images(batch["obs"]), None)  # (1, D), goal masked
        noise = torch.randn(1, num_samples, config.len_traj_pred, 2, generator=generator)
        ax = axes[r, 0]
        ax.imshow(batch["obs"][0, -3:].permute(1, 2, 0).numpy())
        ax.set_title(f"{kind}")
        ax.axis("off")
        for c, k in enumerate(ks, start=1):
            samples = model.sample(cond, num_samples, steps=k, noise=noise)[0]  # (S, T_a, 2)
            ax = axes[r, c]
            for s in samples:
                ax.plot(-s[:, 1], s[:, 0], "-", color="tab:blue", alpha=0.5)  # x forward = up
            ax.plot(0, 0, "k^")
            ax.set_xlim(-8, 8)
            ax.set_ylim(-2, 9)
            ax.set_aspect("equal")
            ax.set_title(f"K = {k}")
    fig.suptitle("Tiny FlowNav on synthetic corridors: sampled trajectories (robot at the triangle)")
    fig.tight_layout()
    out.mkdir(parents=True, exist_ok=True)
    path = out / "demo_samples.png"
    fig.savefig(path, dpi=80)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(5, 3))
    ax.plot(losses)
    ax.set_xlabel("step")
    ax.set_ylabel("CFM loss" if config.objective == "cfm" else "DDPM loss")
    ax.set_yscale("log")
    fig.tight_layout()
    fig.savefig(out / "demo_loss.png", dpi=80)
    plt.close(fig)
    return path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--objective", choices=("cfm", "ddpm"), default="cfm")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("outputs/demo"))


def main(args: argparse.Namespace) -> int:
    model, losses = train_demo(args.steps, args.batch_size, args.seed, objective=args.objective)
    first, last = sum(losses[:20]) / 20, sum(losses[-20:]) / 20
    print(f"loss: first 20 steps {first:.4f} -> last 20 steps {last:.4f}")
    path = plot(model, losses, args.out)
    print(f"figures: {path} and {args.out / 'demo_loss.png'}")
    return 0
