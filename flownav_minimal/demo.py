"""The README's first run: FlowNav trained briefly on the sample data, evaluated offline and in
one closed-loop episode per mode, with a report and figures.

    python -m flownav_minimal demo                 # about 4 minutes on 2 cores
    python -m flownav_minimal demo --epochs 1      # shorter, rougher

It is `reproduce` cut down (`reproduce.Plan.demo`): one system (FlowNav, small config, the
shipped depth prior), 3 epochs instead of 10, K = 2, one held-out scene. It writes
OUT/REPORT.md (the tables and figures of RESULTS.md for this one system) and keeps every stage's
output, so a rerun with the same --out reuses the trained model. Three epochs give a policy
that drives but is far from the full run's; RESULTS.md holds those numbers.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .reproduce import Plan, ReproduceError, run


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("outputs/demo"), help="working folder (resumable)")
    parser.add_argument("--epochs", type=int, default=3, help="training epochs over data/sample")
    parser.add_argument("--data", default="data/sample/gnm")
    parser.add_argument("--depth-prior", default="data/sample/depth_prior")


def main(args: argparse.Namespace) -> int:
    plan = Plan.demo(epochs=args.epochs, data=args.data, depth_prior=args.depth_prior)
    try:
        report = run(plan, args.out, report_name="REPORT.md")
    except ReproduceError as e:
        print(f"demo: {e}", file=sys.stderr)
        return 2
    print(f"open {report} for the tables and figures")
    return 0
