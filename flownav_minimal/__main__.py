"""The command line: one subcommand per job, each a thin call into its module.

Every command reports a problem it can name (a bad argument, input file or output path) as one
line on stderr and exit code 2 (`cli.run`); --debug, or FLOWNAV_DEBUG=1, adds the traceback.
"""

from __future__ import annotations

import importlib
import sys

from . import cli

# subcommand -> (module, one-line help). Each module has add_arguments(parser) and main(args).
COMMANDS = {
    "demo": ("flownav_minimal.demo", "train FlowNav briefly on data/sample, evaluate it, write a report"),
    "reproduce": ("flownav_minimal.reproduce", "the paper's four systems on data/sample: RESULTS.md, Tables I-IV"),
    "bench": ("flownav_minimal.bench", "latency, multiply-accumulates and the machine's matmul roof"),
    "train": ("flownav_minimal.train", "train on GNM datasets (single process or torchrun)"),
    "evaluate": ("flownav_minimal.evaluate", "offline trajectory metrics against K"),
    "bag2dataset": ("flownav_minimal.bags", "convert a ROS 2 bag into a GNM dataset"),
    "export": ("flownav_minimal.export", "export a checkpoint to ONNX or TorchScript for the robot"),
    "make-sample": ("flownav_minimal.sim.sample", "generate data/sample: expert runs in MuJoCo scenes"),
    "train-depth-prior": ("flownav_minimal.depth_prior", "train the small simulated depth prior"),
    "sim-eval": ("flownav_minimal.closed_loop", "closed-loop navigation or exploration in the simulator"),
    "collect": ("flownav_minimal.collect", "closed-loop training data: the policy drives, the expert takes over"),
    "notebooks": ("flownav_minimal.course", "run the notebooks in full mode into notebooks/executed/"),
}


def main(argv: list[str] | None = None) -> int:
    parser = cli.ArgumentParser(prog="python -m flownav_minimal", description=__doc__)
    parser.add_argument("--debug", action="store_true",
                        help=f"show the traceback of an error too (or set {cli.DEBUG_ENV}=1)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    available = {}
    for name, (module_name, help_text) in COMMANDS.items():
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as e:
            if e.name != module_name:
                raise
            continue  # a module a later release adds
        available[name] = module
        module.add_arguments(sub.add_parser(name, help=help_text, description=help_text))
    args = parser.parse_args(argv)
    return cli.run(args.command, lambda: available[args.command].main(args), debug=args.debug)


if __name__ == "__main__":
    sys.exit(main())
