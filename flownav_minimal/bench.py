"""Benchmarks: control-tick latency, multiply-accumulates and the machine's matmul roof.

`python -m flownav_minimal bench --json PATH` times one control tick of every variant, and
measures training throughput and how fast the data loader delivers samples against it:

    mode  "streaming"  what the robot runs: one new frame through f, the cached context
                       tokens, h on the current frame, g on the goal candidates (batched)
          "full"       the upstream way: all T_o + 1 frames and every goal re-encoded
    task  "explore"    goal masked, g never runs
          "navigate"   9 topological-map candidates localised with f_d, then sampling
                       conditioned on the chosen one

for the paper and small configs, the four systems and K in 1, 2, 5, 10, at 8 samples. Every
record also has the tick's multiply-accumulates (counted by torch's FlopCounterMode) and the
achieved MAC/s, and the run measures the sustained float32 matmul rate of this machine, so the
distance from the hardware's limit can be read off. All numbers of one run are taken side by
side on the same machine; compare ratios, not absolute times across machines.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import torch

from . import cli
from .cli import CommandError
from .model import SYSTEMS, FlowNav, FlowNavConfig, count_parameters
from .policy import StreamingPolicy, accelerate

NUM_CANDIDATES = 9  # navigate: the window closest +- 4 of the topological map
PRESETS = ("paper", "small", "tiny")
MODES = ("streaming", "full")
TASKS = ("explore", "navigate")


@dataclass
class Timing:
    ms_median: float
    ms_min: float
    ms_max: float


def time_call(fn, repeats: int, warmup: int = 3) -> Timing:
    """Wall-clock milliseconds of fn() over `repeats` calls, after `warmup` calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append((time.perf_counter() - start) * 1e3)
    return Timing(statistics.median(times), min(times), max(times))


def count_macs(fn) -> int:
    """Multiply-accumulates of one call (FLOPs of matmuls, convolutions and attention / 2)."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops() // 2


def matmul_roof(n: int = 2048, seconds: float = 2.0, dtype=torch.float32) -> float:
    """Sustained n x n matmul rate of this machine, in multiply-accumulates per second."""
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    for _ in range(3):
        a @ b
    calls, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        a @ b
        calls += 1
    return calls * n**3 / (time.perf_counter() - start)


def make_tick(model: FlowNav, mode: str, task: str, K: int, num_samples: int = 8):
    """A zero-argument function that runs one control tick; returns it and its setup state."""
    config = model.config
    width, height = config.image_size
    frames = config.context_size + 1
    gen = torch.Generator().manual_seed(0)
    frame = torch.randn(3, height, width, generator=gen)
    goals = torch.randn(NUM_CANDIDATES, 3, height, width, generator=gen)
    obs = torch.randn(1, 3 * frames, height, width, generator=gen)
    if mode == "streaming":
        policy = StreamingPolicy(model)  # keeps context_spacing * T_o + 1 frames
        policy.prime(torch.randn(policy.context_len, 3, height, width, generator=gen))

        def tick():
            policy.observe(frame)
            if task == "explore":
                cond = policy.context(None)
            else:
                cond_all = policy.context(goals)  # (9, D)
                closest = int(policy.distances(cond_all).argmin())
                cond = cond_all[closest : closest + 1]
            return policy.sample(cond, num_samples, K, generator=gen)
    elif mode == "full":
        def tick():
            if task == "explore":
                cond = model.encode(obs, None)
            else:
                cond_all = model.encode(obs.expand(NUM_CANDIDATES, -1, -1, -1), goals)
                closest = int(model.distance(cond_all).argmin())
                cond = model.encode(obs, goals[closest : closest + 1])  # upstream re-encodes
            return model.sample(cond, num_samples, K, generator=gen)
    else:
        raise ValueError(f"unknown mode {mode!r}")
    return tick


def bench_configs(configs: list[str], ks: list[int], repeats: int, modes: list[str],
                  tasks: list[str], threads: int, eager: bool = False) -> tuple[list[dict], list[dict]]:
    """Streaming ticks run on `policy.accelerate(model)` (what a robot should run) unless
    eager; full ticks run the plain model, as upstream does."""
    torch.set_num_threads(threads)
    records, params = [], []
    for name in configs:
        for system, (objective, use_depth) in SYSTEMS.items():
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # random depth weights: fine for timing
                torch.manual_seed(0)
                model = FlowNav(FlowNavConfig.preset(name, objective=objective, use_depth=use_depth)).eval()
            params.append({"config": name, "system": system, "objective": objective,
                           "use_depth": use_depth, "trainable_params": count_parameters(model, True),
                           "total_params": count_parameters(model)})
            fast = None if eager or "streaming" not in modes else accelerate(model)
            for mode in modes:
                runtime = "jit" if mode == "streaming" and fast is not None else "eager"
                for task in tasks:
                    for K in ks:
                        tick = make_tick(fast if runtime == "jit" else model, mode, task, K)
                        with torch.inference_mode():
                            macs = count_macs(make_tick(model, mode, task, K))  # same work, counted eagerly
                            t = time_call(tick, repeats)
                        rec = {"config": name, "system": system, "objective": objective,
                               "use_depth": use_depth, "mode": mode, "task": task, "K": K,
                               "runtime": runtime,
                               "ms_median": round(t.ms_median, 3), "ms_min": round(t.ms_min, 3),
                               "ms_max": round(t.ms_max, 3), "macs": macs,
                               "macs_per_s": round(macs / (t.ms_median / 1e3))}
                        records.append(rec)
                        print(f"{name:6s} {system:22s} {mode:9s} {task:8s} K={K:2d} "
                              f"{t.ms_median:8.2f} ms  ({macs / 1e9:.2f} GMAC)", flush=True)
    return records, params


def bench_bf16(name: str, K: int, repeats: int, metric_spacing: float) -> dict:
    """FlowNav's streaming explore tick in float32 and under bfloat16 autocast (AMX on CPUs
    that have it), from the same starting noise. The bf16 path counts only if its waypoints
    stay within 1 cm of float32's; `max_waypoint_diff_m` converts spacing units to metres at
    `metric_spacing` (metres between dataset frames)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.manual_seed(0)
        model = FlowNav(FlowNavConfig.preset(name, objective="cfm", use_depth=True)).eval()
    config = model.config
    width, height = config.image_size
    gen = torch.Generator().manual_seed(0)
    policy = StreamingPolicy(model)
    policy.prime(torch.randn(policy.context_len, 3, height, width, generator=gen))
    noise = torch.randn(1, 8, config.len_traj_pred, 2, generator=gen)

    def tick():
        return policy.sample(policy.context(None), 8, K, noise=noise)

    def tick_bf16():
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return tick().float()

    with torch.inference_mode():
        diff = (tick_bf16() - tick()).abs().max().item()
        t32, t16 = time_call(tick, repeats), time_call(tick_bf16, repeats)
    diff_m = diff * metric_spacing
    return {"config": name, "system": "FlowNav", "task": "explore", "mode": "streaming", "K": K,
            "ms_median_fp32": round(t32.ms_median, 3), "ms_median_bf16": round(t16.ms_median, 3),
            "max_waypoint_diff": round(diff, 5), "metric_spacing_m": metric_spacing,
            "max_waypoint_diff_m": round(diff_m, 5), "counts": diff_m <= 0.01}


def bench_training(configs: list[str], batch_size: int, steps: int) -> list[dict]:
    """Training throughput (forward, backward, AdamW, EMA) in samples/s, per config and system."""
    from .train import train_throughput

    records = []
    for name in configs:
        for system in ("NoMaD", "FlowNav"):
            objective, use_depth = SYSTEMS[system]
            config = FlowNavConfig.preset(name, objective=objective, use_depth=use_depth)
            rate = train_throughput(config, batch_size, steps)
            records.append({"config": name, "system": system, "objective": objective,
                            "use_depth": use_depth, "batch_size": batch_size,
                            "samples_per_s": round(rate, 2)})
            print(f"train  {name:6s} {system:8s} batch {batch_size}: {rate:8.1f} samples/s", flush=True)
    return records


def bench_loader(batch_size: int, num_workers: list[int], batches: int, trajectories: int = 24,
                 frames: int = 60) -> list[dict]:
    """Samples/s that GNMDataset + DataLoader deliver from the decoded-frame cache, on a
    synthetic GNM dataset of 96 x 96 frames written to a temporary folder."""
    import tempfile

    import numpy as np

    from .data import DatasetSpec, GNMDataset, make_split, write_trajectory

    rng = np.random.default_rng(0)
    records = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "bench_data"
        for i in range(trajectories):
            images = rng.integers(0, 256, (frames, 120, 160, 3), dtype=np.uint8)
            position = np.c_[np.arange(frames) * 0.1, np.zeros(frames)]
            write_trajectory(root / f"traj_{i}", list(images), position, np.zeros(frames))
        make_split(root, root / "splits", train_fraction=1.0)
        spec = DatasetSpec("bench", root, root / "splits" / "train", metric_waypoint_spacing=0.1)
        build = time.perf_counter()
        dataset = GNMDataset([spec], image_size=(96, 96))
        build = time.perf_counter() - build
        for workers in num_workers:
            loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=True,
                                                 num_workers=workers, drop_last=True)
            it = iter(loader)
            next(it)  # worker start-up is not timed
            start, n = time.perf_counter(), 0
            for _ in range(batches):
                try:
                    next(it)
                except StopIteration:
                    it = iter(loader)
                    next(it)
                n += batch_size
            rate = n / (time.perf_counter() - start)
            records.append({"num_workers": workers, "batch_size": batch_size, "samples_per_s": round(rate, 1),
                            "frames": trajectories * frames, "cache_build_s": round(build, 2)})
            print(f"loader num_workers={workers}: {rate:8.1f} samples/s "
                  f"(cache of {trajectories * frames} frames built in {build:.1f} s)", flush=True)
    return records


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", type=Path, help="write the records here")
    parser.add_argument("--configs", type=cli.choices_list(PRESETS), default=["paper", "small"],
                        help=f"comma-separated presets out of {','.join(PRESETS)} (default paper,small)")
    parser.add_argument("--K", type=cli.positive_ints, default=[1, 2, 5, 10], help="comma-separated step counts")
    parser.add_argument("--modes", type=cli.choices_list(MODES), default=list(MODES),
                        help=f"comma-separated, out of {','.join(MODES)}")
    parser.add_argument("--tasks", type=cli.choices_list(TASKS), default=list(TASKS),
                        help=f"comma-separated, out of {','.join(TASKS)}")
    parser.add_argument("--repeats", type=cli.positive_int, default=20)
    parser.add_argument("--threads", type=cli.positive_int, default=torch.get_num_threads())
    parser.add_argument("--eager", action="store_true", help="streaming ticks without policy.accelerate")
    parser.add_argument("--no-bf16", action="store_true", help="skip the bfloat16 comparison")
    parser.add_argument("--no-train", action="store_true", help="skip training and loader throughput")
    parser.add_argument("--no-sim", action="store_true", help="skip the simulator's render rate")
    parser.add_argument("--no-export", action="store_true",
                        help="skip the exported (ONNX) small FlowNav's latency, the robot-computer proxy")
    parser.add_argument("--train-batch", type=cli.positive_int, default=16)
    parser.add_argument("--train-steps", type=cli.positive_int, default=3)
    parser.add_argument("--metric-spacing", type=cli.positive_float, default=0.25,
                        help="metres per waypoint unit, to express the bf16 difference in metres")


def main(args: argparse.Namespace) -> int:
    """Run the benchmarks; raises CommandError (one line, exit code 2) before any of them when
    an argument or the --json path is wrong."""
    ks = args.K
    for name in args.configs:  # every variant runs, NoMaD's DDPM sampler included
        iters = FlowNavConfig.preset(name).num_diffusion_iters
        if max(ks) > iters:
            raise CommandError(f"--K {max(ks)}: the DDPM systems of the {name} config take K <= "
                               f"num_diffusion_iters = {iters}")
    cli.check_output_file(args.json, "--json")
    roof = matmul_roof()
    print(f"sustained float32 matmul: {roof / 1e9:.1f} GMAC/s ({args.threads} threads)")
    ticks, params = bench_configs(args.configs, ks, args.repeats, args.modes, args.tasks, args.threads,
                                  args.eager)
    for rec in ticks:
        rec["fraction_of_roof"] = round(rec["macs_per_s"] / roof, 4)
    print_table(ticks)
    bf16 = []
    if not args.no_bf16:
        for name in args.configs:
            bf16.append(bench_bf16(name, 2, args.repeats, args.metric_spacing))
            b = bf16[-1]
            print(f"bf16 {name}: {b['ms_median_bf16']:.1f} ms vs fp32 {b['ms_median_fp32']:.1f} ms, "
                  f"waypoints within {100 * b['max_waypoint_diff_m']:.2f} cm "
                  f"({'counts' if b['counts'] else 'does NOT count: over 1 cm'})")
    training, loading = [], []
    if not args.no_train:
        training = bench_training(args.configs, args.train_batch, args.train_steps)
        loading = bench_loader(args.train_batch, [0, 2], batches=20)
        consume = max(r["samples_per_s"] for r in training)
        for r in loading:
            r["ratio_to_fastest_training"] = round(r["samples_per_s"] / consume, 2)
    sim = []
    if not args.no_sim:
        from .sim import render_fps

        sim.append({"image_size": 96, "frames_per_s": round(render_fps(seconds=2.0), 1)})
        print(f"simulator: {sim[-1]['frames_per_s']:.0f} frames/s at 96 x 96", flush=True)
    exported = []
    if not args.no_export:
        from .export import export_latency

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.manual_seed(0)
            small = FlowNav(FlowNavConfig.preset("small", objective="cfm", use_depth=True)).eval()
        exported.append({"config": "small", "system": "FlowNav",
                         **export_latency(small, args.repeats, K=2, threads=args.threads)})
        print("export (small FlowNav, explore, K=2): "
              + ", ".join(f"{k} {v:.1f}" for k, v in exported[-1].items() if k.startswith("ms_")), flush=True)
    records = ([{"kind": "matmul_roof", "dtype": "float32", "threads": args.threads,
                 "macs_per_s": round(roof)}]
               + [{"kind": "params", **p} for p in params] + [{"kind": "tick", **t} for t in ticks]
               + [{"kind": "bf16", **b} for b in bf16]
               + [{"kind": "train", **t} for t in training] + [{"kind": "loader", **r} for r in loading]
               + [{"kind": "export", **e} for e in exported] + [{"kind": "sim_render", **r} for r in sim])
    if args.json:
        args.json.write_text(json.dumps(records, indent=1))
        print(f"wrote {len(records)} records to {args.json}")
    return 0


def print_table(ticks: list[dict]) -> None:
    """Median ms per tick: one row per (config, system, mode, task), one column per K."""
    ks = sorted({t["K"] for t in ticks})
    rows: dict[tuple, dict[int, float]] = {}
    for t in ticks:
        rows.setdefault((t["config"], t["system"], t["mode"], t["task"]), {})[t["K"]] = t["ms_median"]
    print("\n| config | system | mode | task | " + " | ".join(f"K={k} ms" for k in ks) + " |")
    print("|---" * (4 + len(ks)) + "|")
    for key, by_k in rows.items():
        print("| " + " | ".join(key) + " | " + " | ".join(f"{by_k.get(k, float('nan')):.1f}" for k in ks) + " |")
