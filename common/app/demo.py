"""``sightline demo`` (what ``make demo`` runs): three-static, hierarchical, rendered perception, lockstep,
recorded, reported. Prints where the summary, the Fig. 6-style figure and the recording are."""

from __future__ import annotations

import argparse
import importlib.util
import subprocess
from pathlib import Path

from common.app.experiments import figure
from common.app.launch import RunOptions, run_loop
from common.modes import Controller, Perception
from common.ops.procs import sightline_command


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-o", "--output", default="runs/demo", metavar="DIR", help="output directory")
    parser.add_argument("--scenario", default="three-static")
    parser.add_argument("--controller", default=Controller.HIERARCHICAL.value, choices=Controller.values())
    parser.add_argument("--perception", choices=Perception.values(), default=Perception.RENDERED.value)
    parser.add_argument("--no-report", action="store_true", help="skip `sightline report` on the recording")


def run(args: argparse.Namespace) -> int:
    out = Path(args.output).resolve()
    out.mkdir(parents=True, exist_ok=True)
    stem = f"{args.scenario}_{args.controller}"
    bag = out / f"{stem}.mcap"
    opts = RunOptions(
        scenario=args.scenario,
        controller=args.controller,
        perception=args.perception,
        clock="lockstep",
        record=str(bag),
        summary=str(out / f"{stem}.json"),
        log_dir=str(out / "logs"),
    )
    s = run_loop(opts)
    fig = out / f"fig6_{args.scenario}.png"
    figure(args.scenario, {args.controller: s}, fig)
    report_dir = None
    if not args.no_report and s.get("recording") and importlib.util.find_spec("common.app.report"):
        report_dir = out / "report"
        rc = subprocess.call(sightline_command("report", [str(bag), "-o", str(report_dir)]))
        if rc != 0:
            print(f"sightline report exited with {rc}; the run's own summary and figure are still there")
            report_dir = None
    mins = ", ".join(f"O{k}: {v:.1f}" for k, v in s["min_distance_px"].items() if v is not None)
    print(
        f"\n{args.scenario} / {args.controller} ({args.perception} perception, lockstep): ended by {s['ended_by']}"
    )
    print(
        f"  min distance [px] {mins} (d_min {s['d_min_px']:.0f}); violation {s['violation_s']:.2f} s; "
        f"final error {s['final_feature_error_px'] or float('nan'):.2f} px; "
        f"target detected {100 * s['target_detected_fraction']:.1f} %"
    )
    print(f"  summary:   {opts.summary}")
    print(f"  figure:    {fig}")
    print(f"  recording: {s['recording'] or '(not recorded: sightline record unavailable)'}")
    if report_dir:
        print(f"  report:    {report_dir}")
    print(f"  logs:      {out / 'logs'}")
    return 0 if s["ended_by"] == "finished" else 1
