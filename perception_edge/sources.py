"""Frame sources of the edge: where the images come from when they are not rendered.

``--source`` spec                what                                      capture time
``render`` (default)             the camera emulator, one frame per robot/world message   the world's stamp
``realsense[:SERIAL]``           Intel RealSense colour 1280x720 @ 30 Hz (pyrealsense2)   the device's frame
                                                                                          timestamp (global
                                                                                          time domain)
``uvc:DEVICE``                   a V4L2 camera (index ``0`` or ``/dev/video0``), OpenCV    the driver's buffer
                                                                                          time, else grab time
``video:FILE``                   a video file (any FFmpeg codec), played at its frame rate start + stream time
``images:GLOB``                  still images in name order, at ``rate_hz``               start + k / rate

Every capture time is on the wall clock (``time.time_ns()``), the clock the control host compares
frames against in realtime. Files are *paced* (played at their rate) and never drop a frame; live
cameras keep only the newest frame (the service counts overwritten ones).

A source that cannot be opened (package missing, no device, unreadable file) raises
:class:`SourceError` with one line saying what and how to fix it. ``camera`` is the model a device
reports (RealSense: intrinsics and distortion of the stream profile), else None (the edge then needs
``--camera-info FILE`` or the scenario's ``[camera]``).
"""

from __future__ import annotations

import abc
import glob
import os
import time
from dataclasses import dataclass

import numpy as np

from common.camera import CameraIntrinsics
from common.errors import SightlineError

KINDS = ("render", "realsense", "uvc", "video", "images")
REALSENSE_SIZE, REALSENSE_RATE = (1280, 720), 30  # [px], [Hz]


class SourceError(SightlineError):
    """A frame source cannot be opened or read; the message is the one line the user sees."""


@dataclass(frozen=True)
class Frame:
    image: np.ndarray  # uint8 grey (H, W) or BGR (H, W, 3)
    capture_ns: int  # wall clock [ns]
    seq: int  # frame index in the source


def parse_source(spec: str) -> tuple[str, str]:
    """``kind[:arg]`` -> (kind, arg). Raises SourceError on an unknown kind or a missing argument."""
    kind, _, arg = spec.partition(":")
    if kind not in KINDS:
        raise SourceError(f"--source {spec!r}: unknown kind {kind!r} (one of {', '.join(KINDS)})")
    if kind in ("uvc", "video", "images") and not arg:
        raise SourceError(
            f"--source {kind}: needs an argument ({kind}:{'DEVICE' if kind == 'uvc' else 'FILE'})"
        )
    return kind, arg


class FrameSource(abc.ABC):
    """Base: ``read()`` -> next :class:`Frame` or None at the end; ``close()``."""

    live = True  # a live camera: keep the newest frame only
    camera: CameraIntrinsics | None = None
    size: tuple[int, int] | None = None  # (width, height) [px] when known before the first frame

    @abc.abstractmethod
    def read(self) -> Frame | None:
        """The next frame (blocking until it is there), or None at the end of a file source."""

    def close(self) -> None:  # noqa: B027 -- a source with nothing to release need not override it
        """Release the device or file."""


class _Paced:
    """Wall-clock pacing of a file: frame k is released at start + offset_k (never before)."""

    def __init__(self):
        self.start_ns: int | None = None

    def stamp(self, offset_ns: int, pace: bool) -> int:
        if self.start_ns is None:
            self.start_ns = time.time_ns() - offset_ns
        due = self.start_ns + offset_ns
        if pace:
            wait = (due - time.time_ns()) * 1e-9
            if wait > 0:
                time.sleep(wait)
            return due
        return max(due, time.time_ns())  # unpaced: as fast as processed, stamped when read


class VideoSource(FrameSource):
    """A video file through OpenCV's FFmpeg backend, played at its frame rate (``pace``)."""

    live = False

    def __init__(self, path: str, pace: bool = True):
        import cv2

        self._cv2 = cv2
        self.path, self.pace = path, pace
        if not os.path.isfile(path):
            raise SourceError(f"--source video:{path}: cannot open the video: no such file")
        self._cap = cv2.VideoCapture(path, cv2.CAP_FFMPEG)
        if not self._cap.isOpened():
            raise SourceError(f"--source video:{path}: cannot open the video (missing file or unknown codec)")
        fps = self._cap.get(cv2.CAP_PROP_FPS)
        self.rate_hz = fps if np.isfinite(fps) and fps > 0 else 30.0
        self.size = (
            int(self._cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
            int(self._cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
        )
        self._k = 0
        self._clock = _Paced()

    def read(self) -> Frame | None:
        ok, img = self._cap.read()
        if not ok:
            return None
        k, self._k = self._k, self._k + 1
        offset_ns = int(round(k * 1e9 / self.rate_hz))  # the stream's own time of frame k
        return Frame(img, self._clock.stamp(offset_ns, self.pace), k)

    def close(self) -> None:
        self._cap.release()


class ImagesSource(FrameSource):
    """Still images matching a glob, in name order, at ``rate_hz``."""

    live = False

    def __init__(self, pattern: str, rate_hz: float = 30.0, pace: bool = True):
        import cv2

        self._cv2 = cv2
        self.files = sorted(glob.glob(pattern))
        if not self.files:
            raise SourceError(f"--source images:{pattern}: no file matches")
        self.rate_hz, self.pace = float(rate_hz), pace
        first = cv2.imread(self.files[0], cv2.IMREAD_GRAYSCALE)
        if first is None:
            raise SourceError(f"--source images: cannot read {self.files[0]}")
        self.size = (first.shape[1], first.shape[0])  # the stills are expected to share it
        self._k = 0
        self._clock = _Paced()

    def read(self) -> Frame | None:
        while self._k < len(self.files):
            k, self._k = self._k, self._k + 1
            # grey 8-bit is what the detector uses (colour, alpha and 16-bit files are converted)
            img = self._cv2.imread(self.files[k], self._cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise SourceError(f"--source images: cannot read {self.files[k]}")
            return Frame(img, self._clock.stamp(int(round(k * 1e9 / self.rate_hz)), self.pace), k)
        return None


class UvcSource(FrameSource):
    """A V4L2 (UVC) camera through OpenCV. ``size``/``rate_hz`` are requested from the driver."""

    def __init__(self, device: str, size: tuple[int, int] | None = None, rate_hz: float | None = None):
        import cv2

        self._cv2 = cv2
        dev = int(device) if device.isdigit() else device
        if isinstance(dev, str) and not os.path.exists(dev):
            raise SourceError(f"--source uvc:{device}: no such device (check `v4l2-ctl --list-devices`)")
        quiet = cv2.utils.logging.getLogLevel()
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)  # our error line says it once
        try:
            self._cap = cv2.VideoCapture(dev, cv2.CAP_V4L2)
        finally:
            cv2.utils.logging.setLogLevel(quiet)
        if not self._cap.isOpened():
            raise SourceError(f"--source uvc:{device}: no camera there (check `v4l2-ctl --list-devices`)")
        if size is not None:
            self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, size[0])
            self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, size[1])
        if rate_hz:
            self._cap.set(cv2.CAP_PROP_FPS, rate_hz)
        self._cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # the newest frame, not a queue of old ones
        self.size = (
            int(self._cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
            int(self._cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
        )
        self._k = 0

    def read(self) -> Frame | None:
        cv2 = self._cv2
        if not self._cap.grab():
            raise SourceError("--source uvc: the camera stopped delivering frames")
        grabbed_ns = time.time_ns()
        ok, img = self._cap.retrieve()
        if not ok:
            raise SourceError("--source uvc: cannot decode a frame")
        # V4L2 buffer timestamps are CLOCK_MONOTONIC [ms]: moved onto the wall clock when plausible
        ts_ms = self._cap.get(cv2.CAP_PROP_POS_MSEC)
        capture_ns = grabbed_ns
        if ts_ms and np.isfinite(ts_ms):
            age_ns = time.monotonic_ns() - int(ts_ms * 1e6)
            if 0 <= age_ns < 1_000_000_000:
                capture_ns = time.time_ns() - age_ns
        k, self._k = self._k, self._k + 1
        return Frame(img, capture_ns, k)

    def close(self) -> None:
        self._cap.release()


class RealSenseSource(FrameSource):
    """An Intel RealSense colour stream (1280x720 BGR at 30 Hz) through pyrealsense2."""

    def __init__(self, serial: str = ""):
        try:
            import pyrealsense2 as rs
        except ImportError as exc:  # the wheel needs libusb-1.0 at import time as well
            raise SourceError(
                f"--source realsense: pyrealsense2 is not usable ({exc}); install it with "
                "pip install -e '.[realsense]' (and the system library libusb-1.0)"
            ) from None
        self._rs = rs
        devices = rs.context().query_devices()
        serials = [d.get_info(rs.camera_info.serial_number) for d in devices]
        if not serials:
            raise SourceError("--source realsense: no RealSense device connected")
        if serial and serial not in serials:
            raise SourceError(
                f"--source realsense:{serial}: no such device (connected: {', '.join(serials)})"
            )
        config = rs.config()
        if serial:
            config.enable_device(serial)
        config.enable_stream(rs.stream.color, *REALSENSE_SIZE, rs.format.bgr8, REALSENSE_RATE)
        self._pipe = rs.pipeline()
        try:
            profile = self._pipe.start(config)
        except RuntimeError as exc:
            raise SourceError(f"--source realsense: cannot start the colour stream: {exc}") from None
        intr = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        # brown_conrady is OpenCV's model; the D4xx colour sensors report (inverse_)brown_conrady with
        # zero coefficients, the factory calibration being folded into the intrinsics
        coeffs = tuple(float(c) for c in intr.coeffs) if intr.model == rs.distortion.brown_conrady else ()
        self.camera = CameraIntrinsics(intr.fx, intr.fy, intr.ppx, intr.ppy, intr.width, intr.height, coeffs)
        self.size = (intr.width, intr.height)
        self._k = 0

    def read(self) -> Frame | None:
        rs = self._rs
        color = None
        while not color:
            try:
                color = self._pipe.wait_for_frames(1000).get_color_frame()
            except RuntimeError as exc:  # timeout: unplugged or stalled
                raise SourceError(f"--source realsense: no frame within 1 s ({exc})") from None
        arrival_ns = time.time_ns()
        domain = color.get_frame_timestamp_domain()
        # global_time / system_time are host wall-clock milliseconds; the raw hardware clock is not
        stamp_ns = (
            int(color.get_timestamp() * 1e6)
            if domain in (rs.timestamp_domain.global_time, rs.timestamp_domain.system_time)
            else arrival_ns
        )
        k, self._k = self._k, self._k + 1
        return Frame(np.asanyarray(color.get_data()).copy(), stamp_ns, k)

    def close(self) -> None:
        try:
            self._pipe.stop()
        except RuntimeError:
            pass


def open_source(
    spec: str, camera: CameraIntrinsics | None = None, rate_hz: float = 30.0, pace: bool = True
) -> FrameSource | None:
    """The source of a ``--source`` spec (None for ``render``: frames come from robot/world)."""
    kind, arg = parse_source(spec)
    if kind == "render":
        return None
    if kind == "video":
        return VideoSource(arg, pace)
    if kind == "images":
        return ImagesSource(arg, rate_hz, pace)
    if kind == "uvc":
        return UvcSource(arg, None if camera is None else (camera.width, camera.height), rate_hz)
    return RealSenseSource(arg)
