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
record also has the tick's multiply-accumulates (counted by torch's FlopCounterMode, F's fused
kernel and the CPU attention kernel included) and the achieved MAC/s, and the run measures the
sustained float32 matmul rate of this machine at the ticks' thread count, so that every row
shows its floor (MACs at that rate) and now / floor, the distance from the hardware's limit.

Each streaming tick is also taken apart (`tick_breakdown`, `part_macs`): milliseconds and
now / floor of f, h, g, F and f_d, of each U-Net evaluation, of the sampler's own loop and of
the Python around them. `--upstream-json` reads the official code's tick times taken on the
same machine right after this run (`load_upstream`) and prints each streaming tick as a ratio
to them. All numbers of one run are taken side by side on the same machine; compare ratios,
not absolute times across machines or days.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import math
import statistics
import tempfile
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from . import cli
from .cli import CommandError
from .data import DatasetSpec, GNMDataset, make_split, write_trajectory
from .export import ExportedFlowNav, export_model
from .model import SYSTEMS, FlowNav, FlowNavConfig, count_parameters
from .policy import StreamingPolicy, accelerate, torch_threads
from .train import train_throughput

NUM_CANDIDATES = 9  # navigate: the window closest +- 4 of the topological map
PRESETS = ("paper", "small", "tiny")
MODES = ("streaming", "full")
TASKS = ("explore", "navigate")


@dataclass
class Timing:
    ms_median: float
    ms_min: float
    ms_max: float


ROUND_ROOF_S = 0.5  # s, each bench round's own matmul roof measurement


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
    """Multiply-accumulates of one call (FLOPs of matmuls, convolutions and attention / 2).

    Two kernels are hidden from torch's counter, and counted here: nn.TransformerEncoderLayer's
    fused inference kernel is switched off while counting (F's MACs would read 0), and the
    CPU's own attention kernel (h's and F's Q K^T and A V) is given the count of the other
    attention kernels."""
    from torch.utils.flop_counter import FlopCounterMode, sdpa_flop_count

    def cpu_attention(query, key, value, *args, out_shape=None, **kwargs) -> int:
        return sdpa_flop_count(query, key, value)

    fastpath = torch.backends.mha.get_fastpath_enabled()
    torch.backends.mha.set_fastpath_enabled(False)
    try:
        mapping = {torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: cpu_attention}
        with FlopCounterMode(display=False, custom_mapping=mapping) as counter:
            fn()
    finally:
        torch.backends.mha.set_fastpath_enabled(fastpath)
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


def make_tick(model: FlowNav, mode: str, task: str, K: int, num_samples: int = 8, guidance: float = 1.0):
    """A zero-argument function that runs one control tick; returns it and its setup state.
    guidance: a navigate tick's classifier-free guidance weight (the goal-masked context is
    fused too, and the U-Net runs on twice the samples); 1: none."""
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
            return policy.sample(cond, num_samples, K, generator=gen, guidance=1.0 if task == "explore" else guidance)
    elif mode == "full":
        def tick():
            if task == "explore":
                cond = model.encode(obs, None)
            else:
                cond_all = model.encode(obs.expand(NUM_CANDIDATES, -1, -1, -1), goals)
                closest = int(model.distance(cond_all).argmin())
                cond = model.encode(obs, goals[closest : closest + 1])  # upstream re-encodes
                if guidance != 1.0:
                    return model.sample(cond, num_samples, K, generator=gen, guidance=guidance,
                                        cond_masked=model.encode(obs, None))
            return model.sample(cond, num_samples, K, generator=gen)
    else:
        raise ValueError(f"unknown mode {mode!r}")
    return tick


# The networks of a streaming tick: FlowNav's method -> the paper's symbol. `sample` is timed
# around its U-Net calls, so that the sampler's own loop shows as the difference.
PARTS = {"encode_frames": "f", "encode_depth": "h", "encode_goal": "g", "fuse": "F",
         "distance": "f_d", "velocity": "U-Net", "sample": "sample"}
BREAKDOWN = ("f", "h", "g", "F", "f_d")  # summed per tick; U-Net calls are kept one by one


@contextlib.contextmanager
def _wrapped_parts(model, record):
    """Route every call of model's PARTS through record(symbol, fn, *args, **kwargs) while
    inside. The wrappers are instance attributes, deleted on the way out (the class's methods
    show again); FlowNav.sample reaches `self.velocity`, so it calls the wrapper too."""
    names = [name for name in PARTS if callable(getattr(model, name, None))]
    for name in names:
        fn = getattr(model, name)
        object.__setattr__(model, name, functools.partial(record, PARTS[name], fn))
    try:
        yield
    finally:
        for name in names:
            object.__delattr__(model, name)


def tick_breakdown(model, tick, repeats: int, warmup: int = 2) -> dict:
    """Median milliseconds of each part of a streaming tick, from `repeats` timed ticks:

        f, h, g, F, f_d   the networks (summed over their calls in one tick)
        unet              one entry per U-Net evaluation, in order (K of them)
        sampler           sample's time outside its U-Net calls (the Euler / DDPM loop,
                          the noise, the waypoints); with a sampler captured as one graph the
                          U-Net calls are not seen and this is the whole sampler
        other             the rest of the tick: Python, the token ring, stacking, indexing
        total             the tick as timed here (each wrapper adds about a microsecond)

    `tick` must call the networks through `model` (make_tick's streaming ticks do)."""
    log: list[tuple[str, float]] = []

    def record(symbol, fn, *args, **kwargs):
        start = time.perf_counter()
        out = fn(*args, **kwargs)
        log.append((symbol, (time.perf_counter() - start) * 1e3))
        return out

    rows = []
    with _wrapped_parts(model, record):
        for i in range(warmup + repeats):
            log.clear()
            start = time.perf_counter()
            tick()
            total = (time.perf_counter() - start) * 1e3
            if i >= warmup:
                rows.append((total, list(log)))
    out: dict = {}
    for part in BREAKDOWN:
        values = [sum(ms for s, ms in calls if s == part) for _, calls in rows]
        if any(s == part for s, _ in rows[0][1]):
            out[part] = statistics.median(values)
    unets = [[ms for s, ms in calls if s == "U-Net"] for _, calls in rows]
    out["unet"] = [statistics.median(v[k] for v in unets) for k in range(len(unets[0]))]
    samples = [sum(ms for s, ms in calls if s == "sample") for _, calls in rows]
    out["sampler"] = statistics.median(t - sum(u) for t, u in zip(samples, unets))
    out["other"] = statistics.median(
        total - sum(ms for s, ms in calls if s in BREAKDOWN or s == "sample") for total, calls in rows)
    out["total"] = statistics.median(total for total, _ in rows)
    return {k: ([round(x, 3) for x in v] if isinstance(v, list) else round(v, 3)) for k, v in out.items()}


def part_macs(model, tick) -> dict:
    """Multiply-accumulates of each part of one tick of `model` (as tick_breakdown names them);
    "unet" is one U-Net evaluation."""
    counted: dict[str, int] = {}

    def record(symbol, fn, *args, **kwargs):
        if symbol == "sample":
            return fn(*args, **kwargs)
        def call():
            nonlocal out
            out = fn(*args, **kwargs)

        out = None
        macs = count_macs(call)
        key = "unet" if symbol == "U-Net" else symbol
        counted[key] = macs if key == "unet" else counted.get(key, 0) + macs
        return out

    with _wrapped_parts(model, record), torch.inference_mode():
        tick()
    return counted


def warmed_tick(timed: FlowNav, model: FlowNav, mode: str, task: str, K: int,
                warmup: int = 3, guidance: float = 1.0) -> tuple[Callable[[], object], int]:
    """The tick of `timed` (`model` or its accelerated copy), already called `warmup` times (a
    jit graph optimises over its first calls), and its MACs, counted on the eager `model`: the
    same work. guidance: as make_tick's."""
    tick = make_tick(timed, mode, task, K, guidance=guidance)
    with torch.inference_mode():
        macs = count_macs(make_tick(model, mode, task, K, guidance=guidance))
        for _ in range(warmup):
            tick()
    return tick, macs


def time_in_rounds(entries: list[tuple[dict, Callable[[], object]]], repeats: int, rounds: int) -> list[float]:
    """Time built and warmed-up ticks round-robin: each of `rounds` rounds measures the matmul
    roof (`matmul_roof`, ROUND_ROOF_S) and then every tick once (`repeats` calls). A shared
    machine's speed drifts within a run, and the roof and the ticks of one round drift together.

    Each entry is (record, tick); the record must hold the tick's "macs" and gets, in place,
    `rounds` (each round's median, min, max and roof), ms_median (the median over rounds),
    ms_min, ms_max, macs_per_s, now_over_floor (the median of the rounds' own now / floor, the
    floor being macs at that round's roof) and now_over_floor_range. Returns the roofs (MAC/s)."""
    roofs = []
    for i in range(rounds):
        roofs.append(matmul_roof(seconds=ROUND_ROOF_S))
        for rec, tick in entries:
            with torch.inference_mode():
                t = time_call(tick, repeats, warmup=1)
            rec.setdefault("rounds", []).append({"ms_median": round(t.ms_median, 3), "ms_min": round(t.ms_min, 3),
                                                 "ms_max": round(t.ms_max, 3), "macs_per_s": round(roofs[-1])})
        print(f"round {i + 1} of {rounds}: matmul {roofs[-1] / 1e9:.1f} GMAC/s, "
              + ", ".join(f"{rec.get('config', '')} {rec['system']} {rec['task']} K={rec['K']} "
                          f"{rec['rounds'][-1]['ms_median']:.1f} ms" for rec, _ in entries[:4])
              + (", ..." if len(entries) > 4 else ""), flush=True)
    for rec, _ in entries:
        ms = [r["ms_median"] for r in rec["rounds"]]
        ratios = [r["ms_median"] / (rec["macs"] / r["macs_per_s"] * 1e3) for r in rec["rounds"]]
        rec.update(ms_median=round(statistics.median(ms), 3), ms_min=min(r["ms_min"] for r in rec["rounds"]),
                   ms_max=max(r["ms_max"] for r in rec["rounds"]),
                   macs_per_s=round(rec["macs"] / (statistics.median(ms) / 1e3)),
                   now_over_floor=round(statistics.median(ratios), 2),
                   now_over_floor_range=[round(min(ratios), 2), round(max(ratios), 2)])
    return roofs


def bench_configs(configs: list[str], ks: list[int], repeats: int, modes: list[str],
                  tasks: list[str], threads: int, eager: bool = False,
                  breakdown: bool = True, rounds: int = 3) -> tuple[list[dict], list[dict], list[float]]:
    """Streaming ticks run on `policy.accelerate(model)` (what a robot should run) unless
    eager; full ticks run the plain model, as upstream does. With breakdown, every streaming
    record also has its time and MACs per part (`tick_breakdown`, `part_macs`).

    Every tick is built first, then timed in `rounds` rounds (`time_in_rounds`). Returns the
    records, the parameter counts and the rounds' roofs (MAC/s)."""
    torch.set_num_threads(threads)
    entries, params = [], []  # (record, tick, the model it runs)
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
                        timed = fast if runtime == "jit" else model
                        tick, macs = warmed_tick(timed, model, mode, task, K)
                        rec = {"config": name, "system": system, "objective": objective,
                               "use_depth": use_depth, "mode": mode, "task": task, "K": K,
                               "runtime": runtime, "macs": macs}
                        if mode == "streaming" and breakdown:
                            rec["parts_macs"] = part_macs(model, make_tick(model, mode, task, K))
                        entries.append((rec, tick, timed))
    roofs = time_in_rounds([(rec, tick) for rec, tick, _ in entries], repeats, rounds)
    records = []
    for rec, tick, timed in entries:
        if "parts_macs" in rec:
            with torch.inference_mode():
                rec["parts_ms"] = tick_breakdown(timed, tick, repeats)
        records.append(rec)
        print(f"{rec['config']:6s} {rec['system']:22s} {rec['mode']:9s} {rec['task']:8s} K={rec['K']:2d} "
              f"{rec['ms_median']:8.2f} ms  ({rec['macs'] / 1e9:.2f} GMAC)", flush=True)
    return records, params, roofs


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


def export_latency(model: FlowNav, repeats: int = 20, K: int = 2, num_samples: int = 8,
                   threads: int | None = None, jit: bool = True) -> dict:
    """Milliseconds of one streaming explore tick (one new frame through f, h, F, K velocity
    calls for num_samples samples) on the ONNX export under onnxruntime, against PyTorch eager
    and (if jit) `policy.accelerate`, side by side on this CPU. threads: torch's and
    onnxruntime's intra-op threads (default: torch's current setting)."""
    threads = threads or torch.get_num_threads()
    c = model.config
    width, height = c.image_size
    g = torch.Generator().manual_seed(0)
    start = torch.randn(c.context_spacing * c.context_size + 1, 3, height, width, generator=g)  # a full context
    frame = torch.randn(3, height, width, generator=g)
    noise = torch.randn(1, num_samples, c.len_traj_pred, 2, generator=g)
    with tempfile.TemporaryDirectory() as tmp:
        export_model(model, tmp, "onnx")
        exported = ExportedFlowNav(tmp, threads=threads)
        runtimes = {"onnxruntime": exported, "torch_eager": model.eval()}
        if jit:
            runtimes["torch_jit"] = accelerate(model)
        with torch_threads(threads):
            result = {"config_encoding_size": c.encoding_size, "objective": c.objective,
                      "use_depth": c.use_depth, "task": "explore", "K": K, "num_samples": num_samples,
                      "threads": threads, "repeats": repeats}
            waypoints = {}
            for name, runtime in runtimes.items():
                policy = StreamingPolicy(runtime)
                policy.prime(start)

                def tick():
                    policy.observe(frame)
                    return policy.sample(policy.context(None), num_samples, K, noise=noise,
                                         generator=torch.Generator().manual_seed(0))

                with torch.inference_mode():
                    waypoints[name] = tick()
                    result[f"ms_{name}"] = round(time_call(tick, repeats).ms_median, 3)
            result["max_waypoint_diff"] = float((waypoints["onnxruntime"] - waypoints["torch_eager"]).abs().max())
            result["speedup_vs_eager"] = round(result["ms_torch_eager"] / result["ms_onnxruntime"], 2)
    return result


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", type=Path, help="write the records here")
    parser.add_argument("--configs", type=cli.choices_list(PRESETS), default=["paper", "small"],
                        help=f"comma-separated presets out of {','.join(PRESETS)} (default paper,small)")
    parser.add_argument("--K", type=cli.positive_ints, default=[1, 2, 5, 10], help="comma-separated step counts")
    parser.add_argument("--modes", type=cli.choices_list(MODES), default=list(MODES),
                        help=f"comma-separated, out of {','.join(MODES)}")
    parser.add_argument("--tasks", type=cli.choices_list(TASKS), default=list(TASKS),
                        help=f"comma-separated, out of {','.join(TASKS)}")
    parser.add_argument("--repeats", type=cli.positive_int, default=20, help="timed calls of a tick per round")
    parser.add_argument("--rounds", type=cli.positive_int, default=3,
                        help="rounds over every tick, each with its own matmul roof (a tick's now / floor is "
                             "the median over rounds)")
    parser.add_argument("--threads", type=cli.positive_int, default=torch.get_num_threads())
    parser.add_argument("--eager", action="store_true", help="streaming ticks without policy.accelerate")
    parser.add_argument("--no-breakdown", action="store_true",
                        help="skip timing each streaming tick's parts (f, h, g, F, f_d, each U-Net call)")
    parser.add_argument("--upstream-json", type=Path,
                        help="the official code's tick times on this machine (see bench.load_upstream): "
                             "prints this run's ticks as ratios to them")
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
    upstream = load_upstream(args.upstream_json) if args.upstream_json else []
    ticks, params, roofs = bench_configs(args.configs, ks, args.repeats, args.modes, args.tasks, args.threads,
                                         args.eager, not args.no_breakdown, args.rounds)
    roof = statistics.median(roofs)  # at the threads the ticks ran on
    print(f"sustained float32 matmul: {roof / 1e9:.1f} GMAC/s ({args.threads} threads; median of "
          f"{len(roofs)} rounds, {min(roofs) / 1e9:.1f} to {max(roofs) / 1e9:.1f})")
    for rec in ticks:
        rec["fraction_of_roof"] = round(rec["macs_per_s"] / roof, 4)
        rec["floor_ms"] = round(rec["macs"] / roof * 1e3, 3)
    print_table(ticks, roof)
    print_breakdown(ticks, roof)
    ratios = upstream_ratios(ticks, upstream, args.threads)
    if upstream:
        print_upstream(ratios)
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
        from .sim import render_fps  # lazily: MuJoCo (and its GL context) only when the simulator is timed

        sim.append({"image_size": 96, "frames_per_s": round(render_fps(seconds=2.0), 1)})
        print(f"simulator: {sim[-1]['frames_per_s']:.0f} frames/s at 96 x 96", flush=True)
    exported = []
    if not args.no_export:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.manual_seed(0)
            small = FlowNav(FlowNavConfig.preset("small", objective="cfm", use_depth=True)).eval()
        with torch.inference_mode():
            macs = count_macs(make_tick(small, "streaming", "explore", 2))  # the tick export_latency times
        for threads in sorted({1, args.threads}):  # a robot's computer may give the policy one core
            torch.set_num_threads(threads)
            rate = roof if threads == args.threads else matmul_roof()
            rec = {"config": "small", "system": "FlowNav", "macs": macs, "matmul_macs_per_s": round(rate),
                   **export_latency(small, args.repeats, K=2, threads=threads)}
            floor = macs / rate * 1e3
            rec["floor_ms"] = round(floor, 3)
            for name in ("onnxruntime", "torch_eager", "torch_jit"):
                rec[f"now_over_floor_{name}"] = round(rec[f"ms_{name}"] / floor, 2)
            rec["onnx_over_jit"] = round(rec["ms_onnxruntime"] / rec["ms_torch_jit"], 2)
            exported.append(rec)
            print(f"export (small FlowNav, explore, K=2, {threads} thread(s), floor {floor:.2f} ms at "
                  f"{rate / 1e9:.1f} GMAC/s): "
                  + ", ".join(f"{name} {rec[f'ms_{name}']:.1f} ms ({rec[f'now_over_floor_{name}']:.1f}x)"
                              for name in ("onnxruntime", "torch_eager", "torch_jit"))
                  + f"; onnxruntime / torch_jit {rec['onnx_over_jit']:.2f}", flush=True)
        torch.set_num_threads(args.threads)
    records = ([{"kind": "matmul_roof", "dtype": "float32", "threads": args.threads,
                 "macs_per_s": round(roof), "rounds_macs_per_s": [round(r) for r in roofs]}]
               + [{"kind": "params", **p} for p in params] + [{"kind": "tick", **t} for t in ticks]
               + [{"kind": "bf16", **b} for b in bf16]
               + [{"kind": "train", **t} for t in training] + [{"kind": "loader", **r} for r in loading]
               + [{"kind": "export", **e} for e in exported] + [{"kind": "sim_render", **r} for r in sim]
               + [{"kind": "upstream_ratio", **r} for r in ratios])
    if args.json:
        args.json.write_text(json.dumps(records, indent=1))
        print(f"wrote {len(records)} records to {args.json}")
    return 0


def print_table(ticks: list[dict], roof: float) -> None:
    """One row per tick: its MACs, median ms, the floor (MACs at this run's sustained matmul
    rate) and now / floor, the distance from the hardware's limit: the median over the rounds
    of each round's own now / floor, with the rounds' range."""
    print(f"\nfloor = MACs / {roof / 1e9:.1f} GMAC/s (this run's sustained float32 matmul); now / floor: "
          "median of the rounds' [range]")
    print("| config | system | mode | task | K | runtime | MACs | now ms | floor ms | now / floor |")
    print("|---" * 10 + "|")
    for t in ticks:
        low, high = t["now_over_floor_range"]
        print(f"| {t['config']} | {t['system']} | {t['mode']} | {t['task']} | {t['K']} | {t['runtime']} "
              f"| {t['macs'] / 1e9:.3f} G | {t['ms_median']:.1f} | {t['floor_ms']:.2f} "
              f"| {t['now_over_floor']:.1f}x [{low:.1f}, {high:.1f}] |")


def print_breakdown(ticks: list[dict], roof: float) -> None:
    """Where each streaming tick's time goes: median ms per part, with that part's now / floor."""
    rows = [t for t in ticks if "parts_ms" in t]
    if not rows:
        return
    print("\nper part: median ms (now / floor); U-Net: each evaluation; sampler: its loop outside "
          "the U-Net, or the whole sampler with its K U-Net evaluations where one graph runs them "
          "(U-Net: in sampler); other: the tick's Python outside the networks")
    print("| config | system | task | K | f | h | g | F | f_d | U-Net | sampler | other | total |")
    print("|---" * 13 + "|")
    for t in rows:
        ms, macs = t["parts_ms"], t["parts_macs"]

        def cell(part: str) -> str:
            if part not in ms:
                return "-"
            floor = macs.get(part, 0) / roof * 1e3
            return f"{ms[part]:.2f} ({ms[part] / floor:.0f}x)" if floor > 0 else f"{ms[part]:.2f}"

        unet = ms["unet"]
        floor = macs.get("unet", 0) / roof * 1e3
        unet_cell = "in sampler" if not unet else (
            " + ".join(f"{u:.2f}" for u in unet)
            + (f" ({statistics.median(unet) / floor:.0f}x)" if floor > 0 else ""))
        sampler_cell = f"{ms['sampler']:.2f}"
        if not unet and floor > 0:  # one captured graph: its K U-Net evaluations are its floor
            sampler_cell += f" ({ms['sampler'] / (t['K'] * floor):.0f}x)"
        print(f"| {t['config']} | {t['system']} | {t['task']} | {t['K']} | "
              + " | ".join(cell(p) for p in BREAKDOWN)
              + f" | {unet_cell} | {sampler_cell} | {ms['other']:.2f} | {ms['total']:.1f} |")


def load_upstream(path: Path) -> list[dict]:
    """The official code's tick times, measured on this machine right after this bench:

        [{"system": "NoMaD", "config": "paper", "task": "explore", "K": 10, "ms_median": 330.5,
          "threads": 2}, ...]

    system, config, task, K and ms_median are required, threads optional. Raises CommandError
    naming the file, the record and the field at fault."""
    try:
        records = json.loads(path.read_text())
    except OSError as err:
        raise CommandError(f"--upstream-json {path}: {err.strerror or err}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CommandError(f"--upstream-json {path}: not valid JSON ({cli.one_line(err)})") from None
    if not isinstance(records, list) or not records:
        raise CommandError(f"--upstream-json {path}: expected a non-empty list of tick records")
    checks = {"system": lambda v: v in SYSTEMS, "config": lambda v: v in PRESETS,
              "task": lambda v: v in TASKS,
              "K": lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 1,
              "ms_median": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)
              and math.isfinite(v) and v > 0}
    for i, rec in enumerate(records):
        if not isinstance(rec, dict):
            raise CommandError(f"--upstream-json {path}: record {i} is not an object")
        for field, ok in checks.items():
            if field not in rec:
                raise CommandError(f"--upstream-json {path}: record {i} has no field {field!r}")
            if not ok(rec[field]):
                raise CommandError(f"--upstream-json {path}: record {i} {field}={rec[field]!r} is not valid")
        threads = rec.get("threads")
        if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
            raise CommandError(f"--upstream-json {path}: record {i} threads={threads!r} is not valid")
    return records


def upstream_ratios(ticks: list[dict], upstream: list[dict], threads: int) -> list[dict]:
    """Each streaming tick's time over each official tick of the same config and task."""
    out = []
    for u in upstream:
        for t in ticks:
            if t["mode"] == "streaming" and t["config"] == u["config"] and t["task"] == u["task"]:
                out.append({"config": t["config"], "task": t["task"], "system": t["system"], "K": t["K"],
                            "ms_median": t["ms_median"], "upstream_system": u["system"],
                            "upstream_K": u["K"], "upstream_ms_median": u["ms_median"],
                            "upstream_threads": u.get("threads"), "threads": threads,
                            "ratio": round(t["ms_median"] / u["ms_median"], 3)})
    return out


def print_upstream(ratios: list[dict]) -> None:
    if not ratios:
        print("\n--upstream-json: no official tick has a config and task that this run timed")
        return
    print("\nratio to the official code (this tick's ms / the official tick's ms, same machine)")
    print("| config | task | ours | official | ratio |")
    print("|---" * 5 + "|")
    for r in ratios:
        note = ("" if r["upstream_threads"] in (None, r["threads"])
                else f" (official at {r['upstream_threads']} threads, ours at {r['threads']})")
        print(f"| {r['config']} | {r['task']} | {r['system']} K={r['K']} | "
              f"{r['upstream_system']} K={r['upstream_K']} | {r['ratio']:.2f}{note} |")
