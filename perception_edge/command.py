"""``sightline perception``: the edge's command line: flags, the camera model, start and stop.

``-m/--mode`` takes either an edge mode (rendered|synthetic) or a Zenoh session mode (peer|client|router)
and routes the value by what it is; ``--pipeline`` is the unambiguous spelling of the edge mode. The
camera model is ``--camera-info FILE``, else the device's, else (camera sources) the scenario's; the
render source needs none (each world message carries its intrinsics). The service itself is
perception_edge/service.py.
"""

from __future__ import annotations

import argparse
import logging
import threading

from common.camera import CameraIntrinsics
from common.camera_info import load_camera_info
from common.errors import SightlineError, TransportError
from common.lifecycle import stop_on_signals
from common.modes import Perception
from common.rig import RIG_PRESETS, EdgeLatency
from common.scenario import Scenario, scenario_for_run
from common.wire.session import add_zenoh_args, config_from_args, keys_from_args, set_low_latency_runtime
from perception_edge.delay import DelayedPublisher
from perception_edge.images import ImageOptions
from perception_edge.pipeline import EdgePipeline
from perception_edge.service import PerceptionService
from perception_edge.sources import FrameSource, SourceError, open_source, parse_source

MODES = Perception.values()  # edge modes
ZENOH_MODES = ("peer", "client", "router")
log = logging.getLogger("sightline.perception")


class _ModeAction(argparse.Action):
    """``-m/--mode`` carries both the Zenoh session mode (peer|client|router, from add_zenoh_args)
    and the edge mode (rendered|synthetic): each value goes to its own destination."""

    def __call__(self, parser, namespace, value, option_string=None):
        if value in MODES:
            namespace.pipeline = value
        elif value in ZENOH_MODES:
            namespace.mode = value
        else:
            parser.error(f"--mode: {value!r} is neither an edge mode {MODES} nor a Zenoh mode {ZENOH_MODES}")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_zenoh_args(parser)
    # add_zenoh_args owns -m/--mode (Zenoh session mode); `--mode rendered|synthetic` is routed by value
    mode = parser._option_string_actions["--mode"]
    mode.__class__ = _ModeAction
    mode.choices = None
    mode.metavar = "{rendered,synthetic,peer,client,router}"
    mode.help = "edge mode (rendered: render+detect; synthetic: projected truth) or Zenoh session mode"
    parser.add_argument(
        "--pipeline",
        choices=MODES,
        default=Perception.RENDERED.value,
        help="edge mode (same as --mode rendered|synthetic)",
    )
    parser.add_argument(
        "--scenario",
        default=None,
        metavar="NAME|FILE",
        help="tag ids/sizes and [perception] settings (default: every tag of the world message, default settings)",
    )
    parser.add_argument("--seed", type=int, default=None, help="run seed (default: the scenario's)")
    parser.add_argument(
        "--rig", choices=RIG_PRESETS, default=None, help="replace the scenario's [rig] by a preset"
    )
    parser.add_argument(
        "--clock",
        choices=("lockstep", "realtime"),
        default="realtime",
        help="lockstep: the rig's latency only stamps the features; realtime: they really wait",
    )
    parser.add_argument("--diag-period", type=float, default=1.0, help="perception/diag period [s]")
    parser.add_argument(
        "--threads", type=int, default=1, help="OpenCV threads (1: leave the other core to the robot)"
    )
    parser.add_argument(
        "--source",
        default="render",
        metavar="SPEC",
        help="frames: render (from robot/world, default) | realsense[:SERIAL] | uvc:DEVICE | video:FILE | images:GLOB",
    )
    parser.add_argument(
        "--camera-info",
        default=None,
        metavar="FILE",
        help="camera model (ROS camera_info or OpenCV calibration YAML) instead of the device's / scenario's",
    )
    parser.add_argument(
        "--rate", type=float, default=30.0, help="images: frame rate; uvc: requested rate [Hz]"
    )
    parser.add_argument(
        "--no-pace",
        action="store_true",
        help="video/images: process as fast as possible (not at the file's rate)",
    )
    parser.add_argument(
        "--publish-images", action="store_true", help="publish the frames as JPEG on perception/image"
    )
    parser.add_argument(
        "--start-wait",
        type=float,
        default=5.0,
        metavar="S",
        help="video/images: wait up to S s for a subscriber",
    )
    parser.add_argument("--image-scale", type=float, default=0.5, help="published image size / camera size")
    parser.add_argument("--image-every", type=int, default=1, help="publish every N-th frame's image")
    parser.add_argument(
        "--jpeg-quality", type=int, default=80, help="JPEG quality of published images (1-100)"
    )


def make_pipeline(
    mode: str, scenario: Scenario | None, seed: int | None, camera: CameraIntrinsics | None = None
) -> EdgePipeline:
    if scenario is None:
        return EdgePipeline(mode, seed=seed or 0, camera=camera)
    return EdgePipeline.from_scenario(scenario, mode, seed, camera)


def camera_model(args, scenario: Scenario | None, source: FrameSource | None) -> CameraIntrinsics | None:
    """The edge's camera model: --camera-info, else the device's, else (camera sources) the scenario's;
    None for the render source (each world message carries its intrinsics)."""
    if args.camera_info:
        return load_camera_info(args.camera_info)
    if source is None:
        return None
    if source.camera is not None:
        return source.camera
    if scenario is not None:
        return scenario.intrinsics
    raise SourceError(f"--source {args.source}: needs a camera model: --camera-info FILE or --scenario")


def run(args: argparse.Namespace) -> int:
    import zenoh

    scenario = scenario_for_run(args.scenario, args.seed, args.rig) if args.scenario else None
    kind, _ = parse_source(args.source)
    if kind != "render" and args.pipeline != Perception.RENDERED:
        raise SourceError(f"--source {args.source}: a camera source needs the rendered (detecting) edge mode")
    if args.pipeline == Perception.RENDERED:
        import cv2

        cv2.setNumThreads(max(1, int(args.threads)))
    camera = load_camera_info(args.camera_info) if args.camera_info else None
    source = open_source(
        args.source, camera or (scenario.intrinsics if scenario else None), args.rate, not args.no_pace
    )
    try:
        camera = camera_model(args, scenario, source)
        if source is not None and source.size is not None and source.size != (camera.width, camera.height):
            raise SourceError(
                f"--source {args.source}: frames are {source.size[0]}x{source.size[1]}, "
                f"the camera model {camera.width}x{camera.height}"
            )
    except SightlineError:
        if source is not None:
            source.close()
        raise
    images = (
        ImageOptions(args.image_scale, max(1, args.image_every), args.jpeg_quality)
        if args.publish_images
        else None
    )
    pipeline = make_pipeline(args.pipeline, scenario, args.seed, camera)
    set_low_latency_runtime()
    keys = keys_from_args(args)
    stop = threading.Event()

    stop_on_signals(stop, log)
    try:
        session = zenoh.open(config_from_args(args))
    except Exception as exc:  # zenoh.ZError: bad endpoint, port in use, ...
        raise TransportError(f"cannot open the Zenoh session: {exc}") from None
    delay = DelayedPublisher(
        EdgeLatency(scenario.rig, scenario.seed) if scenario is not None else None, args.clock
    )
    service = PerceptionService(
        session, keys, pipeline, args.diag_period, source, images, args.start_wait, delay
    ).start()
    log.info("perception (%s, source %s) up: -> %s", args.pipeline, args.source, keys.perception_features)
    try:
        while not stop.wait(0.1):
            if service.source_done.is_set():  # a file source is finished
                break
    finally:
        service.close()
        session.close()
    log.info(
        "perception stopped: %d frames, %d dropped, malformed %s",
        service.frames,
        service.frames_dropped,
        dict(service.malformed),
    )
    if service.source_error:
        raise SourceError(service.source_error)
    return 0
