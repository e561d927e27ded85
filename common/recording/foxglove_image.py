"""The camera view in Foxglove: ``perception/image`` as ``foxglove.CompressedImage`` and the feature
frames as ``foxglove.ImageAnnotations`` (JSON encoding, the schemas' published field names).

| topic | schema | from | content |
|---|---|---|---|
| ``/camera/image`` | ``foxglove.CompressedImage`` | perception/image | ``{timestamp, frame_id, data (base64 JPEG), format}`` |
| ``/camera/annotations`` | ``foxglove.ImageAnnotations`` | perception/features | each tag's quad (target green, occluders red), each occluder's d_min zone (yellow: the quad's Minkowski sum with a d_min disk), the ids |

Both carry the frame's capture time as ``timestamp``, so Foxglove's Image panel pairs them. Feature
corners are ideal pixels of the full-size camera (common/camera.py); the annotations are drawn in the
JPEG's pixels: distorted with the camera model of the last image message, times its ``scale``, and
shifted by 1/2 px (Foxglove's origin is the top-left corner of the top-left pixel, ours its centre).
Until the first image arrives, no annotations are derived (their pixel space is unknown).
"""

from __future__ import annotations

import base64
import math

import msgpack
import numpy as np

from common.camera import CameraIntrinsics
from common.wire.features import RECORD, RECORD_SIZE, attachment_fields

IMAGE_TOPIC, ANNOTATIONS_TOPIC = "/camera/image", "/camera/annotations"
FRAME_ID = "camera"
ZONE_SAMPLES = 16  # disk samples per corner of a d_min zone
EDGE_SAMPLES = 8  # points per quad edge when the lens is distorted (straight edges become curves)

_TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
_COLOR = {"type": "object", "properties": {k: {"type": "number"} for k in "rgba"}}
_POINT2 = {"type": "object", "properties": {"x": {"type": "number"}, "y": {"type": "number"}}}
COMPRESSED_IMAGE_SCHEMA = {
    "title": "foxglove.CompressedImage",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"},
        "format": {"type": "string"},
    },
}
IMAGE_ANNOTATIONS_SCHEMA = {
    "title": "foxglove.ImageAnnotations",
    "type": "object",
    "properties": {
        "circles": {"type": "array", "items": {"type": "object"}},
        "points": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {
                    "timestamp": _TIME,
                    "type": {"type": "integer"},  # 2 = LINE_LOOP
                    "points": {"type": "array", "items": _POINT2},
                    "outline_color": _COLOR,
                    "outline_colors": {"type": "array", "items": _COLOR},
                    "fill_color": _COLOR,
                    "thickness": {"type": "number"},
                },
            },
        },
        "texts": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {
                    "timestamp": _TIME,
                    "position": _POINT2,
                    "text": {"type": "string"},
                    "font_size": {"type": "number"},
                    "text_color": _COLOR,
                    "background_color": _COLOR,
                },
            },
        },
    },
}
LINE_LOOP = 2
GREEN, RED, YELLOW = (0.0, 0.85, 0.0, 1.0), (0.95, 0.1, 0.1, 1.0), (1.0, 0.85, 0.0, 1.0)
CLEAR = (0.0, 0.0, 0.0, 0.0)


def _time(stamp_ns: int) -> dict:
    return {"sec": int(stamp_ns // 1_000_000_000), "nsec": int(stamp_ns % 1_000_000_000)}


def _color(c) -> dict:
    return dict(zip("rgba", c, strict=True))


def zone_polygon(quad: np.ndarray, d_min_px: float) -> np.ndarray:
    """The d_min zone of a convex quad: the hull of its corners' d_min disks (ideal px), CCW in the image."""
    import cv2

    a = np.linspace(0.0, 2.0 * math.pi, ZONE_SAMPLES, endpoint=False)
    disk = d_min_px * np.column_stack((np.cos(a), np.sin(a)))
    pts = (quad[:, None, :] + disk[None, :, :]).reshape(-1, 2).astype(np.float32)
    return cv2.convexHull(pts).reshape(-1, 2).astype(np.float64)


class ImageViews:
    """Derives the two views; keeps the camera model and scale of the last image (per robot prefix)."""

    def __init__(self, d_min_px: float = 20.0, target_id: int = 0):
        self.d_min_px = float(d_min_px)
        self.target_id = int(target_id)
        self._space: dict[str, tuple[CameraIntrinsics | None, float]] = {}

    def derive(self, key: str, payload: bytes, attachment: bytes | None) -> list[tuple[str, dict, dict]]:
        try:
            if key.endswith("/perception/image"):
                return self._image(key[: -len("/perception/image")], payload)
            if key.endswith("/perception/features"):
                return self._annotations(key[: -len("/perception/features")], payload, attachment)
        except (ValueError, TypeError, KeyError, AttributeError):  # a malformed sample gets no view
            return []
        return []

    def _image(self, prefix: str, payload: bytes):
        m = msgpack.unpackb(payload, raw=False, strict_map_key=False)
        if not isinstance(m, dict) or not isinstance(m.get("data"), bytes):
            return []
        cam = CameraIntrinsics.from_dict(m["camera"]) if isinstance(m.get("camera"), dict) else None
        self._space[prefix] = (cam, float(m.get("scale", 1.0)))
        obj = {
            "timestamp": _time(int(m["stamp_ns"])),
            "frame_id": FRAME_ID,
            "data": base64.b64encode(m["data"]).decode("ascii"),
            "format": str(m.get("format", "jpeg")),
        }
        return [(IMAGE_TOPIC, COMPRESSED_IMAGE_SCHEMA, obj)]

    def _to_image(self, cam: CameraIntrinsics | None, scale: float, pts: np.ndarray) -> list[dict]:
        if cam is not None and cam.distorted:
            pts = cam.distort_pixels(pts)
        return [{"x": float((u + 0.5) * scale), "y": float((v + 0.5) * scale)} for u, v in pts]

    def _annotations(self, prefix: str, payload: bytes, attachment: bytes | None):
        if prefix not in self._space or len(payload) % RECORD_SIZE:
            return []
        cam, scale = self._space[prefix]
        fields = attachment_fields(attachment) if attachment is not None else None
        if fields is None:
            return []
        capture_ns = fields[1]
        ts = _time(capture_ns)
        points, texts = [], []
        for k in range(len(payload) // RECORD_SIZE):
            f = RECORD.unpack_from(payload, k * RECORD_SIZE)
            quad = np.asarray(f[2:10], dtype=float).reshape(4, 2)
            if not np.all(np.isfinite(quad)):
                continue
            tag_id = int(f[0])
            outline = quad
            if cam is not None and cam.distorted:  # sample the edges: they are curves in the image
                t = np.linspace(0.0, 1.0, EDGE_SAMPLES, endpoint=False)[:, None]
                outline = np.vstack([quad[i] + t * (quad[(i + 1) % 4] - quad[i]) for i in range(4)])
            color = GREEN if tag_id == self.target_id else RED
            points.append(self._loop(ts, self._to_image(cam, scale, outline), color, 2.0))
            if tag_id != self.target_id:
                zone = zone_polygon(quad, self.d_min_px)
                points.append(self._loop(ts, self._to_image(cam, scale, zone), YELLOW, 1.5))
            c = self._to_image(cam, scale, quad.mean(axis=0, keepdims=True))[0]
            texts.append(
                {
                    "timestamp": ts,
                    "position": c,
                    "text": str(tag_id),
                    "font_size": 14.0,
                    "text_color": _color(color),
                    "background_color": _color((0.0, 0.0, 0.0, 0.5)),
                }
            )
        return [
            (ANNOTATIONS_TOPIC, IMAGE_ANNOTATIONS_SCHEMA, {"circles": [], "points": points, "texts": texts})
        ]

    @staticmethod
    def _loop(ts: dict, pts: list[dict], color, thickness: float) -> dict:
        return {
            "timestamp": ts,
            "type": LINE_LOOP,
            "points": pts,
            "outline_color": _color(color),
            "outline_colors": [],
            "fill_color": _color(CLEAR),
            "thickness": thickness,
        }
