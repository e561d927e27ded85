"""``sightline calibrate``: ChArUco camera calibration from a video, a camera or an image folder.

    sightline calibrate --board-pdf board.pdf           # print it at 100 % (A4 landscape)
    sightline calibrate --source video:calib.mp4 -o camera.yaml
    sightline calibrate --source realsense --max-views 30 -o camera.yaml
    sightline perception --source realsense --camera-info camera.yaml ...

Prints the RMS reprojection error [px] and writes the camera file the edge reads (``--camera-info``):
ROS camera_info YAML (default) or OpenCV YAML (``--format opencv``). The board must be printed at the
size given (``--square-mm``, ``--marker-mm``; measure a printed square and pass what you measure).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from common.camera_info import save_camera_info
from common.errors import InvalidArgumentError
from perception_edge.calibration import DICTIONARIES, CalibrationError, CharucoCalibrator, CharucoSpec
from perception_edge.sources import open_source

A4_LANDSCAPE_MM = (297.0, 210.0)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--source",
        default=None,
        metavar="SPEC",
        help="realsense[:SERIAL] | uvc:DEVICE | video:FILE | images:GLOB",
    )
    parser.add_argument("-o", "--output", default="camera.yaml", metavar="FILE", help="camera file to write")
    parser.add_argument("--format", choices=("ros", "opencv"), default="ros", help="camera file format")
    parser.add_argument("--board", default="7x5", metavar="NXxNY", help="squares of the ChArUco board")
    parser.add_argument("--square-mm", type=float, default=35.0, help="printed square side [mm]")
    parser.add_argument("--marker-mm", type=float, default=26.0, help="printed marker side [mm]")
    parser.add_argument("--dictionary", choices=sorted(DICTIONARIES), default="5X5_100")
    parser.add_argument("--every", type=int, default=1, help="use every N-th frame (video / camera)")
    parser.add_argument("--max-views", type=int, default=60, help="stop after this many usable views")
    parser.add_argument(
        "--duration", type=float, default=None, metavar="S", help="live camera: stop after S s"
    )
    parser.add_argument(
        "--board-pdf", default=None, metavar="FILE", help="write the board as a PDF to print, and exit"
    )
    parser.add_argument(
        "--board-png", default=None, metavar="FILE", help="write the board as a PNG (--dpi), and exit"
    )
    parser.add_argument("--dpi", type=int, default=300, help="PNG resolution [dots per inch]")


def board_spec(args) -> CharucoSpec:
    try:
        nx, ny = (int(v) for v in args.board.lower().split("x"))
    except ValueError:
        raise InvalidArgumentError("--board", f"expected NXxNY such as 7x5, got {args.board!r}") from None
    return CharucoSpec(nx, ny, args.square_mm * 1e-3, args.marker_mm * 1e-3, args.dictionary)


def write_board(spec: CharucoSpec, pdf: str | None, png: str | None, dpi: int = 300) -> list[Path]:
    """The board at its true size: PDF on A4 landscape (centred), PNG at ``dpi``."""
    import cv2

    out = []
    w_mm, h_mm = (v * 1e3 for v in spec.size_m)
    px_per_square = max(10, round(spec.square_m * 1e3 / 25.4 * dpi))
    img = spec.image(px_per_square)
    if png:
        cv2.imwrite(png, img, [cv2.IMWRITE_PNG_COMPRESSION, 9])
        out.append(Path(png))
    if pdf:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        page_w, page_h = A4_LANDSCAPE_MM
        if w_mm > page_w - 10 or h_mm > page_h - 10:
            raise InvalidArgumentError(
                "--square-mm", f"a {w_mm:.0f} x {h_mm:.0f} mm board does not fit on A4"
            )
        fig = plt.figure(figsize=(page_w / 25.4, page_h / 25.4))
        ax = fig.add_axes(
            ((page_w - w_mm) / 2 / page_w, (page_h - h_mm) / 2 / page_h, w_mm / page_w, h_mm / page_h)
        )
        ax.imshow(img, cmap="gray", vmin=0, vmax=255, interpolation="nearest")
        ax.set_axis_off()
        fig.text(
            0.5,
            0.02,
            f"ChArUco {spec.squares_x}x{spec.squares_y}, squares {spec.square_m * 1e3:g} mm, markers "
            f"{spec.marker_m * 1e3:g} mm, DICT_{spec.dictionary}; print at 100 % and measure a square",
            ha="center",
            fontsize=8,
        )
        fig.savefig(pdf)
        plt.close(fig)
        out.append(Path(pdf))
    return out


def run(args: argparse.Namespace) -> int:
    spec = board_spec(args)
    if args.board_pdf or args.board_png:
        for p in write_board(spec, args.board_pdf, args.board_png, args.dpi):
            print(f"wrote {p} ({spec.size_m[0] * 1e3:.0f} x {spec.size_m[1] * 1e3:.0f} mm board)")
        return 0
    if not args.source:
        raise InvalidArgumentError(
            "--source", "needs a source (video:FILE, images:GLOB, uvc:DEVICE, realsense)"
        )
    source = open_source(args.source, pace=False)
    if source is None:
        raise InvalidArgumentError("--source", "render is not a camera; calibrate a real camera's frames")
    cal = CharucoCalibrator(spec)
    end = None if args.duration is None else time.monotonic() + args.duration
    frames = 0
    try:
        while len(cal.object_points) < args.max_views and (end is None or time.monotonic() < end):
            frame = source.read()
            if frame is None:
                break
            frames += 1
            if (frames - 1) % max(1, args.every) == 0:
                cal.add(frame.image)
    except KeyboardInterrupt:
        pass
    finally:
        source.close()
    if frames == 0:
        raise CalibrationError(f"--source {args.source}: no frames")
    res = cal.calibrate()
    c = res.camera
    save_camera_info(
        args.output, c, args.format, camera_name=args.source, extra={"reprojection_error_px": res.rms_px}
    )
    dist = ", ".join(f"{k:.5f}" for k in c.distortion) or "none"
    print(
        f"calibrated from {res.views_used} views ({res.views_skipped} without the board), {res.corners} corners: "
        f"RMS reprojection error {res.rms_px:.3f} px"
    )
    print(
        f"  fx {c.fx:.2f}  fy {c.fy:.2f}  cx {c.cx:.2f}  cy {c.cy:.2f} [px]  distortion (k1 k2 p1 p2 k3) {dist}"
    )
    print(
        f"wrote {args.output} ({args.format}); use it with: sightline perception --camera-info {args.output}"
    )
    return 0
