"""The one entry point: ``sightline <subcommand>``.

Subcommands are imported lazily so that ``sightline --help`` is instant and a heavy dependency of one
service (MuJoCo, OpenCV, CasADi) is never loaded by another. Each subcommand module defines
``add_arguments(parser)`` and ``run(args) -> int``.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from common import __version__
from common.errors import SightlineError

# name -> (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "demo": (
        "common.app.demo",
        "install-free main job: three-static, hierarchical, rendered, recorded, reported",
    ),
    "run": (
        "common.app.launch",
        "run a scenario with robot, perception and control as separate processes over Zenoh",
    ),
    "experiments": (
        "common.app.experiments",
        "the paper's four scenarios x four controllers, figures and tables",
    ),
    "scenarios": ("common.scenario", "list the shipped scenarios (or validate a scenario file)"),
    "robot": ("robot_sim.service", "the MuJoCo FR3 robot service"),
    "perception": (
        "perception_edge.command",
        "the perception edge: render/detect or synthetic, publish features",
    ),
    "calibrate": (
        "perception_edge.calibrate",
        "ChArUco camera calibration (and the board to print) -> camera file",
    ),
    "control": ("control_host.service", "the control host: EKF, MPC (10 Hz), CBF-QP (30 Hz)"),
    "record": ("common.recording.record", "record Zenoh samples into MCAP"),
    "replay": ("common.recording.replay", "publish a recording back onto Zenoh"),
    "rerun": ("control_host.rerun", "feed a recording's feature frames through a fresh control core offline"),
    "report": ("common.app.report", "summary, figures and video from a recording"),
    "bag": ("common.recording.bagtool", "bag utilities (info, recover, diff, filter, merge)"),
    "bags": ("common.app.bags", "regenerate the small recordings shipped in bags/"),
    "router": ("common.ops.router", "a Zenoh router (a session in router mode)"),
    "certs": ("common.ops.certs", "create a development CA and per-role TLS certificates"),
    "netcheck": ("common.ops.netcheck", "run a scenario across network-namespace hosts with impairments"),
    "bench": ("common.app.bench", "benchmarks: cbf, mpc, sim, perception, transport (JSON output)"),
}


def _top_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sightline",
        description="Sightline: hierarchical occlusion-free visual servoing over Zenoh.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="subcommands:\n" + "\n".join(f"  {k:<12} {h}" for k, (_, h) in SUBCOMMANDS.items()),
    )
    p.add_argument("--version", action="version", version=f"sightline {__version__}")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv for debug)")
    p.add_argument("subcommand", nargs="?", choices=sorted(SUBCOMMANDS), metavar="SUBCOMMAND")
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    top = _top_parser()
    # split: global options, subcommand, the subcommand's own arguments
    idx = next((i for i, a in enumerate(argv) if a in SUBCOMMANDS), None)
    head, rest = (argv, []) if idx is None else (argv[: idx + 1], argv[idx + 1 :])
    ns = top.parse_args(head)
    if ns.subcommand is None:
        top.print_help()
        return 0
    logging.basicConfig(
        level=logging.WARNING - 10 * min(ns.verbose, 2),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    module_name, help_text = SUBCOMMANDS[ns.subcommand]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        print(f"sightline {ns.subcommand}: not available in this build ({exc})", file=sys.stderr)
        return 2
    sub = argparse.ArgumentParser(prog=f"sightline {ns.subcommand}", description=help_text)
    module.add_arguments(sub)
    args = sub.parse_args(rest)
    args.verbose = ns.verbose
    try:
        return int(module.run(args) or 0)
    except SightlineError as exc:
        print(f"sightline {ns.subcommand}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # `sightline bag info F | head`: the reader left; stop quietly
        _silence_stdout()
        return 141  # 128 + SIGPIPE, what a shell tool killed by the pipe reports


def _silence_stdout() -> None:
    """Point stdout at /dev/null so the interpreter's final flush does not raise again."""
    import os

    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):  # no real stdout (captured in tests): nothing to flush
        pass


if __name__ == "__main__":
    sys.exit(main())
