"""``sightline perception``: the edge computer. robot/world in, perception/features out.

One feature frame per world message: capture time = the world message's ``stamp_ns`` (in the 16-byte
attachment and in every 72-byte record). Features go out like the paper's UDP datagrams: express (no
batching), priority REAL_TIME, congestion control DROP, reliability BEST_EFFORT.

If processing falls behind, only the newest world message is kept; the overwritten ones are counted
as ``frames_dropped``. A malformed world message is counted by reason, logged and skipped, never
fatal. ``perception/diag`` (msgpack, ~1 Hz) reports frames, detect/render time medians, tags seen,
drops and rejections. A liveliness token ``alive/perception`` lives as long as the service.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from collections import Counter, deque

import numpy as np

from common.errors import DecodeError, TransportError
from common.features_wire import encode_attachment, encode_frame
from common.procs import stop_on_signals
from common.protocol import now_ns, pack
from common.rig import RIG_PRESETS, EdgeLatency
from common.scenario import Scenario, scenario_for_run
from common.transport import add_zenoh_args, config_from_args, keys_from_args, set_low_latency_runtime
from perception_edge.delay import DelayedPublisher
from perception_edge.pipeline import MODES, EdgePipeline

ZENOH_MODES = ("peer", "client", "router")
log = logging.getLogger("sightline.perception")
DIAG_WINDOW = 300  # frames kept for the time medians


class PerceptionService:
    """Runs an :class:`EdgePipeline` on a Zenoh session (already open). ``start()``, ``close()``."""

    def __init__(
        self,
        session,
        keys,
        pipeline: EdgePipeline,
        diag_period_s: float = 1.0,
        delay: DelayedPublisher | None = None,
    ):
        import zenoh

        self.session, self.keys, self.pipeline = session, keys, pipeline
        # rig model: the frame's features go out at capture + glass-to-features latency (perception_edge/delay.py)
        self.delay = delay or DelayedPublisher(None, "realtime")
        self.diag_period_s = diag_period_s
        self._cond = threading.Condition()
        self._pending: bytes | None = None
        self._stop = threading.Event()
        self.frames = 0
        self.frames_dropped = 0
        self.malformed: Counter[str] = Counter()
        self.tags_seen: Counter[int] = Counter()
        self._detect_ms: deque[float] = deque(maxlen=DIAG_WINDOW)
        self._render_ms: deque[float] = deque(maxlen=DIAG_WINDOW)
        self._last_stamp_ns = 0
        self._pub = session.declare_publisher(
            keys.perception_features,
            express=True,
            priority=zenoh.Priority.REAL_TIME,
            congestion_control=zenoh.CongestionControl.DROP,
            reliability=zenoh.Reliability.BEST_EFFORT,
        )
        self._diag_pub = session.declare_publisher(keys.perception_diag)
        self._worker = threading.Thread(target=self._work, name="perception-worker", daemon=True)
        self._sub = None
        self._token = None

    # -- zenoh thread: keep it short ---------------------------------------------------------------
    def _on_world(self, sample) -> None:
        try:
            payload = sample.payload.to_bytes()
        except Exception:  # never let a bad sample kill the subscriber
            payload = b""
        with self._cond:
            if self._pending is not None:
                self.frames_dropped += 1  # stale: a newer world message replaces it
            self._pending = payload
            self._cond.notify()

    # -- worker thread -------------------------------------------------------------------------------
    def _work(self) -> None:
        next_diag = time.monotonic() + self.diag_period_s
        while not self._stop.is_set():
            with self._cond:
                if self._pending is None:
                    self._cond.wait(timeout=max(0.0, min(0.1, next_diag - time.monotonic())))
                payload, self._pending = self._pending, None
            if payload is not None:
                self._process(payload)
            if time.monotonic() >= next_diag:
                next_diag = time.monotonic() + self.diag_period_s
                self._publish_diag()

    def _process(self, payload: bytes) -> None:
        try:
            result = self.pipeline.process(payload)
        except DecodeError as exc:
            self._reject(exc.reason, str(exc))
            return
        except Exception as exc:  # a bug must not stop the edge: count, log, go on
            log.exception("processing a world message failed")
            self._reject("internal_error", repr(exc))
            return
        payload, seq, capture_ns = encode_frame(result.records), self.frames, result.capture_ns

        def send(published_ns: int) -> None:
            self._pub.put(
                payload, attachment=encode_attachment(seq, capture_ns, max(published_ns, capture_ns))
            )

        self.delay.submit(capture_ns, send)
        self.frames += 1
        self._last_stamp_ns = result.capture_ns
        self._detect_ms.append(result.detect_s * 1e3)
        if self.pipeline.mode == "rendered":
            self._render_ms.append(result.render_s * 1e3)
        for r in result.records:
            self.tags_seen[r.tag_id] += 1

    def _reject(self, reason: str, detail: str) -> None:
        self.malformed[reason] += 1
        n = sum(self.malformed.values())
        if n <= 5 or n % 100 == 0:
            log.warning("skipped world message #%d: %s", n, detail)

    def diag_message(self) -> dict:
        def median(d):
            return float(np.median(d)) if d else None

        return {
            "stamp_ns": self._last_stamp_ns,  # capture time of the last frame (the frames' clock) [ns]
            "wall_ns": now_ns(),
            "mode": self.pipeline.mode,
            "frames": self.frames,
            "detect_ms_median": median(self._detect_ms),
            "render_ms_median": median(self._render_ms),
            "tags_seen": {str(k): v for k, v in sorted(self.tags_seen.items())},
            "frames_dropped": self.frames_dropped,
            "malformed": dict(self.malformed),
            "decode_errors": sum(self.malformed.values()),
            "publish_late_ms_max": self.delay.max_late_ms,
            "detector": self._detector_counts(),
        }

    def _detector_counts(self) -> dict:
        det = self.pipeline.detector
        if det is None:
            return {}
        st = det.stats
        return {
            "full_searches": st.full_searches,
            "roi_searches": st.roi_searches,
            "unknown_ids": st.unknown_ids,
            "unrefined": st.unrefined,
            "pnp_failures": st.pnp_failures,
        }

    def _publish_diag(self) -> None:
        try:
            self._diag_pub.put(pack(self.diag_message()))
        except Exception:
            log.exception("diag publish failed")

    # -- lifecycle -----------------------------------------------------------------------------------
    def start(self) -> PerceptionService:
        self._worker.start()
        self._sub = self.session.declare_subscriber(self.keys.robot_world, self._on_world)
        self._token = self.session.liveliness().declare_token(self.keys.liveliness("perception"))
        return self

    def close(self) -> None:
        self._stop.set()
        self.delay.close()
        with self._cond:
            self._cond.notify()
        for entity in (self._sub, self._token):
            if entity is not None:
                try:
                    entity.undeclare()
                except Exception:
                    pass
        if self._worker.is_alive():
            self._worker.join(timeout=5.0)
        self._publish_diag()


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
        "--pipeline", choices=MODES, default="rendered", help="edge mode (same as --mode rendered|synthetic)"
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


def make_pipeline(mode: str, scenario: Scenario | None, seed: int | None) -> EdgePipeline:
    if scenario is None:
        return EdgePipeline(mode, seed=seed or 0)
    return EdgePipeline.from_scenario(scenario, mode, seed)


def run(args: argparse.Namespace) -> int:
    import zenoh

    scenario = scenario_for_run(args.scenario, args.seed, args.rig) if args.scenario else None
    if args.pipeline == "rendered":
        import cv2

        cv2.setNumThreads(max(1, int(args.threads)))
    pipeline = make_pipeline(args.pipeline, scenario, args.seed)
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
    service = PerceptionService(session, keys, pipeline, args.diag_period, delay).start()
    log.info("perception (%s) up: %s -> %s", args.pipeline, keys.robot_world, keys.perception_features)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        service.close()
        session.close()
    log.info(
        "perception stopped: %d frames, %d dropped, malformed %s",
        service.frames,
        service.frames_dropped,
        dict(service.malformed),
    )
    return 0
