"""``sightline report FILE [-o DIR]``: common/recording/report.py's report, with the camera view of bags
without recorded images re-rendered by the perception edge's camera emulator (the application wires the
service into the recording layer, which never imports one)."""

from __future__ import annotations

import argparse

from common.recording.report import make_report


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", help="recording (.mcap)")
    parser.add_argument(
        "-o", "--output", default=None, metavar="DIR", help="output directory (default: <FILE>-report)"
    )
    parser.add_argument("--scenario", default=None, help="scenario if the bag has none in its metadata")
    parser.add_argument("--no-video", action="store_true", help="skip the MP4")
    parser.add_argument(
        "--plain-canvas", action="store_true", help="video on a plain canvas, not emulated images"
    )
    parser.add_argument(
        "--video-scale", type=float, default=0.5, help="video size relative to the camera image"
    )


def run(args: argparse.Namespace) -> int:
    import sys

    render_world = None
    if not args.plain_canvas:  # the edge's emulator re-renders frames of bags without recorded images
        try:
            from perception_edge.render import world_renderer

            render_world = world_renderer()
        except ImportError:  # a build without the edge: plain canvas
            pass
    res = make_report(
        args.file,
        args.output,
        args.scenario,
        not args.no_video,
        args.video_scale,
        sys.stderr.isatty(),
        args.plain_canvas,
        render_world,
    )
    s = res.pop("summary_data")
    mins = ", ".join(f"{k}: {'-' if v is None else f'{v:.2f}'}" for k, v in s["min_distance_px"].items())
    print(
        f"{s['scenario']} / {s['controller']}: min distance [px] {mins} (d_min {s['d_min_px']:g}); "
        f"violation {s['violation_s']:.3f} s"
    )
    for name, p in res.items():
        print(f"  {name:10s} {p}")
    return 0
