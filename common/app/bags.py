"""``sightline bags regenerate`` (= ``make bags``): the small recordings shipped in ``bags/``.

Each bag is a real ``sightline run --record`` (robot, perception and control as separate processes
over Zenoh on loopback; lockstep clock, synthetic perception, hierarchical controller) of one shipped
scenario, cut to ``--duration`` seconds of sim time to keep the four bags at a few MB. The recorder
gets the scenario and run configuration as header metadata, so ``sightline rerun`` and ``sightline
report`` need nothing but the bag. ``bags/manifest.json`` lists each bag with its size, counts and the
headline numbers of its run summary.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from common.errors import SightlineError
from common.modes import Controller
from common.resources import project_dir

DEFAULT_DIR = project_dir("bags")
SCENARIOS = ("one-static", "two-static", "three-static", "dynamic")
DEFAULT_DURATION_S = 6.0  # [s] of sim time per bag (15 s runs would be ~14 MB for the four)


def bag_name(scenario: str, controller: str) -> str:
    return f"{scenario}-{controller}.mcap"


def regenerate(
    out_dir: str | Path = DEFAULT_DIR,
    scenarios: tuple[str, ...] = SCENARIOS,
    controller: str = "hierarchical",
    duration_s: float = DEFAULT_DURATION_S,
    perception: str = "synthetic",
    progress: bool = False,
) -> list[dict]:
    """Record one bag per scenario with ``sightline run --record``; returns the manifest entries."""
    from common.app.launch import RunOptions, run_loop
    from common.recording.bag import BagReader

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    entries = []
    for name in scenarios:
        path = out / bag_name(name, controller)
        meta = {"controller": controller, "perception": perception, "clock": "lockstep", "shipped": "true"}
        rec_args = ["--scenario", name] + [a for k, v in meta.items() for a in ("--meta", f"{k}={v}")]
        with tempfile.TemporaryDirectory(prefix="sightline-bags-") as logs:
            opts = RunOptions(
                scenario=name,
                controller=controller,
                perception=perception,
                clock="lockstep",
                record=str(path),
                duration=duration_s,
                log_dir=logs,
                progress=progress,
                extra_args={"record": rec_args},
            )
            summary = run_loop(opts)
        if summary.get("ended_by") != "finished":
            raise SightlineError(f"run of {name} ended by {summary.get('ended_by')}; bag {path} not usable")
        with BagReader(path) as r:
            counts = r.counts
        entries.append(
            {
                "file": path.name,
                "scenario": name,
                "controller": controller,
                "perception": perception,
                "clock": "lockstep",
                "duration_s": duration_s,
                "bytes": path.stat().st_size,
                "counts": counts,
                "min_distance_px": summary["min_distance_px"],
                "violation_s": summary["violation_s"],
                "final_feature_error_px": summary["final_feature_error_px"],
                "target_detected_fraction": summary["target_detected_fraction"],
            }
        )
        print(f"  {path} ({path.stat().st_size / 1e6:.2f} MB): min distance {summary['min_distance_px']}")
    (out / "manifest.json").write_text(json.dumps(entries, indent=1) + "\n")
    return entries


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True)
    p = sub.add_parser(
        "regenerate", help="record the shipped bags again (sightline run --record per scenario)"
    )
    p.add_argument("-o", "--output", default=str(DEFAULT_DIR), metavar="DIR", help="where (default: bags/)")
    p.add_argument("--scenarios", nargs="+", default=list(SCENARIOS), help="which scenarios")
    p.add_argument("--controller", default=Controller.HIERARCHICAL.value, choices=Controller.values())
    p.add_argument(
        "--duration", type=float, default=DEFAULT_DURATION_S, metavar="S", help="sim seconds per bag"
    )
    sub.add_parser("list", help="list the shipped bags")


def run(args: argparse.Namespace) -> int:
    if args.action == "list":
        manifest = DEFAULT_DIR / "manifest.json"
        if not manifest.exists():
            print("no shipped bags (run `sightline bags regenerate`)")
            return 0
        for e in json.loads(manifest.read_text()):
            print(f"{e['file']:36s} {e['bytes'] / 1e6:5.2f} MB  min distance {e['min_distance_px']}")
        return 0
    import sys

    entries = regenerate(
        args.output, tuple(args.scenarios), args.controller, args.duration, progress=sys.stderr.isatty()
    )
    total = sum(e["bytes"] for e in entries)
    print(f"wrote {len(entries)} bags ({total / 1e6:.2f} MB) and manifest.json to {args.output}")
    return 0
