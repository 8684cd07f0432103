"""python -m flownav_minimal.deploy MODE [--ros-args ...]

    create_topomap | navigate | explore      run that ROS 2 node (needs rclpy)
    dry-run BAG --checkpoint C [-p N:=V]     replay a bag's camera through the navigator, no ROS
    bench EXPORT [--threads N ...]           milliseconds of one tick of an ONNX export on this
                                             computer (the robot's own), no ROS, no torch

A problem these can name (an argument, a parameter, the checkpoint, the bag, the parameter file)
is one line on stderr and exit code 2 (`flownav_minimal.cli`); FLOWNAV_DEBUG=1 adds the traceback.
"""

from __future__ import annotations

import pickle
import sys

from .. import cli
from ..cli import CommandError

# Each mode imports what it runs inside its function, so that none loads another's packages:
# a node rclpy, a dry run rosbags (and torch for a checkpoint), bench onnxruntime only.
NODES = ("create_topomap", "navigate", "explore")
# What a wrong input raises on its way in: a missing or damaged file, a parameter value.
INPUT_ERRORS = (ValueError, OSError)


def _checkpoint_error(checkpoint: str, error: BaseException) -> CommandError:
    if isinstance(error, pickle.UnpicklingError):
        return CommandError(cli.unpickling_refusal(f"checkpoint {checkpoint}", error))
    message = cli.checkpoint_problem(error)
    return CommandError(message if checkpoint and checkpoint in message else f"checkpoint {checkpoint}: {message}")


def _is_bag_error(error: BaseException) -> bool:
    """rosbags' reader errors (AnyReaderError, ReaderError, ...), without importing rosbags."""
    return type(error).__module__.startswith("rosbags") and type(error).__name__.endswith("Error")


def dry_run(argv: list[str]) -> int:
    """Print the commands the robot would have sent while the bag was recorded."""
    from .core import RobotLoop
    from .params import build_navigator, load_model
    from .replay import replay_bag

    parser = cli.ArgumentParser(prog="python -m flownav_minimal.deploy dry-run",
                                description=dry_run.__doc__)
    parser.add_argument("bag", help="rosbag2 folder (sqlite3 or MCAP)")
    parser.add_argument("--mode", choices=("navigate", "explore"), default="explore")
    parser.add_argument("--checkpoint", help="checkpoint file, run directory or export folder")
    parser.add_argument("--topomap", help="topological map folder (navigate)")
    parser.add_argument("--params-file", help="ROS 2 parameter file (default: the TurtleBot 4 one)")
    parser.add_argument("-p", "--param", action="append", default=[], metavar="NAME:=VALUE",
                        help="override one parameter, e.g. -p checkpoint:=runs/small (repeatable)")
    args = parser.parse_args(argv)
    try:
        params = _params(args)
    except INPUT_ERRORS as e:
        raise CommandError(cli.one_line(e)) from None
    try:
        model = load_model(params.checkpoint, params.device, params.threads, params.jit)
    except (*INPUT_ERRORS, KeyError, pickle.UnpicklingError) as e:
        raise _checkpoint_error(params.checkpoint, e) from None
    try:
        navigator = build_navigator(params, args.mode, model=model)
    except INPUT_ERRORS as e:
        raise CommandError(cli.one_line(e)) from None
    loop = RobotLoop(navigator, safety=params.safety())
    try:
        ticks = replay_bag(args.bag, loop, params.image_topic, params.rate_hz, params.odom_topic,
                           params.enable_topic)
    except Exception as e:  # rosbags' reader errors are plain Exceptions: matched by module
        if _is_bag_error(e):
            raise CommandError(f"{args.bag}: not a readable ROS 2 bag ({cli.one_line(e)})") from None
        if not isinstance(e, INPUT_ERRORS):
            raise
        message = cli.one_line(e)
        raise CommandError(message if message.startswith(str(args.bag)) else f"{args.bag}: {message}") from None
    print("time_s,v,w,reason,closest_node,reached,published")
    for t in ticks:
        c = t.result.command
        closest = "" if t.result.closest_node is None else t.result.closest_node
        print(f"{t.time_s:.3f},{c.v:.6f},{c.w:.6f},{c.reason},{closest},{int(t.result.reached)},"
              f"{int(t.result.publish)}")
    return 0


def bench(argv: list[str]) -> int:
    """Time one control tick of an ONNX export with the robot's runtime (numpy + onnxruntime):
    a new frame through f (and h), F, and K sampler steps for the samples; navigate adds g and
    f_d on the map nodes of the localisation window (radius + 1 at the start of a map of
    2 radius + 1 nodes). Prints one JSON line per thread count."""
    import json
    import statistics
    import time

    import numpy as np

    from ..navigator import Navigator, RobotConfig, TopoMap
    from .runtime import OnnxFlowNav, OnnxStreamingPolicy

    parser = cli.ArgumentParser(prog="python -m flownav_minimal.deploy bench", description=bench.__doc__)
    parser.add_argument("export", help="an ONNX export folder (manifest.json)")
    parser.add_argument("--threads", type=cli.positive_int, nargs="+", default=[1],
                        help="onnxruntime intra-op threads")
    parser.add_argument("--mode", choices=("explore", "navigate"), default="explore")
    parser.add_argument("--steps", type=cli.positive_int, default=2, help="K")
    parser.add_argument("--num-samples", type=cli.positive_int, default=8)
    parser.add_argument("--radius", type=cli.nonnegative_int, default=4)
    parser.add_argument("--repeats", type=cli.positive_int, default=50)
    args = parser.parse_args(argv)
    rng = np.random.default_rng(0)
    for threads in args.threads:
        try:
            model = OnnxFlowNav(args.export, threads=threads)
        except (*INPUT_ERRORS, KeyError) as e:
            message = cli.one_line(e)
            raise CommandError(message if args.export in message else f"{args.export}: {message}") from None
        topomap = TopoMap([rng.integers(0, 256, (120, 160, 3), dtype=np.uint8) for _ in range(2 * args.radius + 1)])
        nav = Navigator(OnnxStreamingPolicy(model), RobotConfig(), topomap if args.mode == "navigate" else None,
                        mode=args.mode, steps=args.steps, num_samples=args.num_samples, radius=args.radius)
        frame = rng.integers(0, 256, (250, 250, 3), dtype=np.uint8)  # the OAK-D preview's size
        while not nav.ready:
            nav.observe(frame)
        times, goals = [], 0
        for i in range(args.repeats + 5):  # 5 warm-up ticks
            start = time.perf_counter()
            nav.observe(frame)
            out = nav.act()
            goals = 0 if out.distances is None else len(out.distances)
            if i >= 5:
                times.append((time.perf_counter() - start) * 1e3)
        print(json.dumps({"export": str(args.export), "mode": args.mode, "K": args.steps,
                          "num_samples": args.num_samples, "goals": goals, "threads": threads,
                          "repeats": args.repeats, "ms_median": round(statistics.median(times), 2),
                          "ms_p90": round(sorted(times)[int(0.9 * len(times))], 2),
                          "max_rate_hz": round(1e3 / statistics.median(times), 1)}))
    return 0


def _params(args):
    import dataclasses
    from pathlib import Path

    import yaml

    from . import PARAMS_FILE
    from .params import DeployParams

    path = args.params_file or PARAMS_FILE
    if args.params_file and not Path(path).is_file():
        raise CommandError(f"--params-file {path}: no such file")
    values = dataclasses.asdict(DeployParams.from_yaml(path, args.mode))
    for item in args.param:
        name, sep, value = item.partition(":=")
        if not sep or not name:
            raise CommandError(f"-p {item!r}: write NAME:=VALUE")
        try:
            values[name] = yaml.safe_load(value) if value else ""
        except yaml.YAMLError:
            raise CommandError(f"-p {item!r}: {value!r} is not a value (a number, true/false or a "
                               "string)") from None
    for name in ("checkpoint", "topomap"):
        if getattr(args, name):
            values[name] = getattr(args, name)
    return DeployParams.from_dict(values)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in (*NODES, "dry-run", "bench"):
        print(__doc__.strip())
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    if argv[0] == "dry-run":
        return cli.run("dry-run", lambda: dry_run(argv[1:]))
    if argv[0] == "bench":
        return cli.run("deploy bench", lambda: bench(argv[1:]))
    from .ros_nodes import run

    return run(argv[0], [sys.argv[0], *argv[1:]])


if __name__ == "__main__":
    sys.exit(main())
