"""``sightline bench <target> [options]``: each target is a module with add_arguments(parser), run(args).

Only the chosen target's module is imported, so one benchmark never loads another's dependencies.
"""

from __future__ import annotations

import argparse
import importlib

TARGETS = {
    "cbf": "control_host.cbf.bench",
    "mpc": "control_host.mpc.bench",
    "sim": "robot_sim.bench",
    "perception": "perception_edge.bench",
    "transport": "common.wire.bench",
    "recording": "common.recording.bench",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("target", choices=sorted(TARGETS), help="what to benchmark")
    parser.add_argument("options", nargs=argparse.REMAINDER, help="the target's own options (see --help)")


def run(args: argparse.Namespace) -> int:
    module = importlib.import_module(TARGETS[args.target])
    sub = argparse.ArgumentParser(prog=f"sightline bench {args.target}")
    module.add_arguments(sub)
    return int(module.run(sub.parse_args(args.options)) or 0)
