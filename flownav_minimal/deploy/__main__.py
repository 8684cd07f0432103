"""python -m flownav_minimal.deploy MODE [--ros-args ...]

    create_topomap | navigate | explore      run that ROS 2 node (needs rclpy)
    dry-run BAG --checkpoint C [-p N:=V]     replay a bag's camera through the navigator, no ROS
"""

from __future__ import annotations

import argparse
import sys

NODES = ("create_topomap", "navigate", "explore")


def dry_run(argv: list[str]) -> int:
    """Print the commands the robot would have sent while the bag was recorded."""
    from .core import RobotLoop
    from .params import build_navigator
    from .replay import replay_bag

    parser = argparse.ArgumentParser(prog="python -m flownav_minimal.deploy dry-run",
                                     description=dry_run.__doc__)
    parser.add_argument("bag", help="rosbag2 folder (sqlite3 or MCAP)")
    parser.add_argument("--mode", choices=("navigate", "explore"), default="explore")
    parser.add_argument("--checkpoint", help="checkpoint file, run directory or export folder")
    parser.add_argument("--topomap", help="topological map folder (navigate)")
    parser.add_argument("--params-file", help="ROS 2 parameter file (default: the TurtleBot 4 one)")
    parser.add_argument("-p", "--param", action="append", default=[], metavar="NAME:=VALUE",
                        help="override one parameter, e.g. -p checkpoint:=runs/small (repeatable)")
    args = parser.parse_args(argv)
    params = _params(args)
    navigator = build_navigator(params, args.mode)
    loop = RobotLoop(navigator, safety=params.safety())
    print("time_s,v,w,reason,closest_node,reached,published")
    for t in replay_bag(args.bag, loop, params.image_topic, params.rate_hz, params.odom_topic,
                        params.enable_topic):
        c = t.result.command
        closest = "" if t.result.closest_node is None else t.result.closest_node
        print(f"{t.time_s:.3f},{c.v:.6f},{c.w:.6f},{c.reason},{closest},{int(t.result.reached)},"
              f"{int(t.result.publish)}")
    return 0


def _params(args):
    import dataclasses

    import yaml

    from . import PARAMS_FILE
    from .params import DeployParams

    path = args.params_file or PARAMS_FILE
    values = dataclasses.asdict(DeployParams.from_yaml(path, args.mode))
    for item in args.param:
        name, sep, value = item.partition(":=")
        if not sep:
            raise SystemExit(f"-p {item!r}: write NAME:=VALUE")
        values[name] = yaml.safe_load(value) if value else ""
    for name in ("checkpoint", "topomap"):
        if getattr(args, name):
            values[name] = getattr(args, name)
    return DeployParams.from_dict(values)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in (*NODES, "dry-run"):
        print(__doc__.strip())
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    if argv[0] == "dry-run":
        return dry_run(argv[1:])
    from .ros_nodes import run

    return run(argv[0], [sys.argv[0], *argv[1:]])


if __name__ == "__main__":
    sys.exit(main())
