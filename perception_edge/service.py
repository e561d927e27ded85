"""The perception edge service: robot/world (or a camera) in, perception/features out (its command line,
``sightline perception``: perception_edge/command.py).

``--source render`` (default): one feature frame per world message: capture time = the world message's
``stamp_ns`` (in the 16-byte attachment and in every 72-byte record). A camera source (sources.py:
RealSense, UVC, video file, images) runs the same detector, PnP and publisher on its frames, with the
source's capture time and frame index; the camera model is ``--camera-info FILE``, the device's or
the scenario's ``[camera]``, and corners of a distorted lens are undistorted before they go out.
``--publish-images``: every N-th frame also goes out as JPEG on ``perception/image`` (images.py).
Features go out like the paper's UDP datagrams: express (no batching), priority REAL_TIME, congestion
control DROP, reliability BEST_EFFORT.

If processing falls behind, only the newest world message is kept; the overwritten ones are counted
as ``frames_dropped``. A malformed world message is counted by reason, logged and skipped, never
fatal. ``perception/diag`` (msgpack, ~1 Hz) reports frames, detect/render time medians, tags seen,
drops and rejections. A liveliness token ``alive/perception`` lives as long as the service.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter, deque

import numpy as np

from common.errors import DecodeError, SightlineError
from common.modes import Perception
from common.wire.features import encode_attachment, encode_frame
from common.wire.protocol import now_ns, pack
from common.wire.qos import data_qos
from perception_edge.delay import DelayedPublisher
from perception_edge.images import ImageOptions, encode_image
from perception_edge.pipeline import EdgePipeline
from perception_edge.sources import Frame, FrameSource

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
        source: FrameSource | None = None,
        images: ImageOptions | None = None,
        start_wait_s: float = 5.0,
        delay: DelayedPublisher | None = None,
    ):
        import zenoh

        self.session, self.keys, self.pipeline = session, keys, pipeline
        # rig model: the frame's features go out at capture + glass-to-features latency (perception_edge/delay.py)
        self.delay = delay or DelayedPublisher(None, "realtime")
        self.diag_period_s = diag_period_s
        self.source = source  # None: frames are rendered from robot/world messages
        self.images = images
        self.start_wait_s = start_wait_s  # file sources: wait this long for a features subscriber [s]
        self.source_done = threading.Event()  # a file source reached its end (and was processed)
        self.images_sent = 0
        self._cond = threading.Condition()
        self._pending: bytes | Frame | None = None
        self._pending_end = False
        self.source_error: str | None = None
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
            reliability=zenoh.Reliability.BEST_EFFORT,
            **data_qos(self.delay.clock),  # DROP as deployed; lockstep: BLOCK (common/wire/qos.py)
        )
        self._diag_pub = session.declare_publisher(keys.perception_diag, **data_qos(self.delay.clock))
        self._image_pub = (
            None
            if images is None
            else session.declare_publisher(
                keys.perception_image, congestion_control=zenoh.CongestionControl.DROP
            )
        )
        self._worker = threading.Thread(target=self._work, name="perception-worker", daemon=True)
        self._reader = (
            None
            if source is None
            else threading.Thread(target=self._read, name="perception-source", daemon=True)
        )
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

    # -- source thread (camera sources): a live camera overwrites, a file waits for the worker ------
    def _read(self) -> None:
        src = self.source
        if not src.live:  # a file plays for a listener: wait (bounded) for a subscriber of the features
            end = time.monotonic() + self.start_wait_s
            while (
                time.monotonic() < end and not self._stop.is_set() and not self._pub.matching_status.matching
            ):
                time.sleep(0.02)
        try:
            while not self._stop.is_set():
                frame = src.read()
                if frame is None:
                    break
                with self._cond:
                    while not src.live and self._pending is not None and not self._stop.is_set():
                        self._cond.wait(0.1)
                    if self._pending is not None:
                        self.frames_dropped += 1
                    self._pending = frame
                    self._cond.notify_all()
        except SightlineError as exc:  # reported once, as the exit line of run()
            self.source_error = str(exc)
        with self._cond:  # the end: once the last frame is processed, source_done is set
            self._pending_end = True
            self._cond.notify_all()

    # -- worker thread -------------------------------------------------------------------------------
    def _work(self) -> None:
        next_diag = time.monotonic() + self.diag_period_s
        while not self._stop.is_set():
            with self._cond:
                if self._pending is None:
                    if self._pending_end:
                        self.source_done.set()
                    self._cond.wait(timeout=max(0.0, min(0.1, next_diag - time.monotonic())))
                payload, self._pending = self._pending, None
                self._cond.notify_all()  # a paced file source may hand over its next frame
            if payload is not None:
                self._process(payload)
            if time.monotonic() >= next_diag:
                next_diag = time.monotonic() + self.diag_period_s
                self._publish_diag()

    def _process(self, payload) -> None:
        try:
            if isinstance(payload, Frame):
                result = self.pipeline.process_image(payload.image, payload.capture_ns, payload.seq)
            else:
                result = self.pipeline.process(payload)
        except DecodeError as exc:
            self._reject(exc.reason, str(exc))
            return
        except Exception as exc:  # a bug must not stop the edge: count, log, go on
            log.exception("processing a world message failed")
            self._reject("internal_error", repr(exc))
            return
        seq = result.seq if isinstance(payload, Frame) else self.frames  # a camera's own frame index
        data, capture_ns = encode_frame(result.records), result.capture_ns

        def send(published_ns: int) -> None:
            self._pub.put(data, attachment=encode_attachment(seq, capture_ns, max(published_ns, capture_ns)))

        if isinstance(payload, Frame):  # a real camera: its latency is real, nothing to model
            send(now_ns())
        else:  # emulated frames: published at capture + the rig's glass-to-features latency
            self.delay.submit(capture_ns, send)
        if self._image_pub is not None and self.frames % self.images.every == 0:
            self._publish_image(result, seq)
        self.frames += 1
        self._last_stamp_ns = result.capture_ns
        self._detect_ms.append(result.detect_s * 1e3)
        if self.pipeline.mode == Perception.RENDERED:
            self._render_ms.append(result.render_s * 1e3)
        for r in result.records:
            self.tags_seen[r.tag_id] += 1

    def _publish_image(self, result, seq: int) -> None:
        image = self.pipeline.last_image
        if image is None:
            return
        camera = self.pipeline.camera or self.pipeline.last_camera
        try:
            msg = encode_image(image, result.capture_ns, seq, camera, self.images)
        except Exception:  # an encoder failure costs the image, never the features
            log.exception("image encoding failed")
            return
        self._image_pub.put(msg)
        self.images_sent += 1

    def _reject(self, reason: str, detail: str) -> None:
        self.malformed[reason] += 1
        n = sum(self.malformed.values())
        if n <= 5 or n % 100 == 0:
            log.warning("skipped %s #%d: %s", "world message" if self.source is None else "frame", n, detail)

    def diag_message(self) -> dict:
        def median(d):
            return float(np.median(d)) if d else None

        return {
            "stamp_ns": self._last_stamp_ns,  # capture time of the last frame (the frames' clock) [ns]
            "wall_ns": now_ns(),
            "mode": self.pipeline.mode,
            "source": self.source.__class__.__name__ if self.source is not None else "render",
            "frames": self.frames,
            "images_sent": self.images_sent,
            "detect_ms_median": median(self._detect_ms),
            "render_ms_median": median(self._render_ms),
            "tags_seen": {str(k): v for k, v in sorted(self.tags_seen.items())},
            "frames_dropped": self.frames_dropped,
            "malformed": dict(self.malformed),
            "decode_errors": sum(self.malformed.values()),
            "publish_late_ms_max": self.delay.max_late_ms,
            "detector": self._detector_counts(),
            # frames in which one tag id was reported more than once (several physical tags)
            "duplicate_id": self._detector_counts().get("duplicate_id_frames", 0),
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
            "new_tag_searches": st.new_tag_searches,
            "roi_apriltag": st.roi_apriltag,
            "apriltag_corners": st.apriltag_corners,
            "duplicate_id_frames": st.duplicate_id_frames,
            "duplicate_records": st.duplicate_records,
        }

    def _publish_diag(self) -> None:
        try:
            self._diag_pub.put(pack(self.diag_message()))
        except Exception:
            log.exception("diag publish failed")

    # -- lifecycle -----------------------------------------------------------------------------------
    def start(self) -> PerceptionService:
        self._worker.start()
        if self._reader is not None:
            self._reader.start()
        else:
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
        if self._reader is not None:
            self._reader.join(timeout=2.0)
            self.source.close()
        self._publish_diag()
