"""The edge's camera frames on ``perception/image``: JPEG, optionally downscaled, for recordings.

Message (msgpack map):

| field | type | unit | meaning |
|---|---|---|---|
| ``v`` | int | | 1 |
| ``stamp_ns`` | uint64 | ns | capture time, the same as the frame's feature records |
| ``seq`` | uint64 | | the feature frame's seq (attachment) |
| ``format`` | str | | ``jpeg`` |
| ``width``, ``height`` | int | px | size of the JPEG |
| ``scale`` | float | | JPEG size / camera size (a feature corner (u, v) is at scale (u, v) in the JPEG, after distortion) |
| ``camera`` | map or nil | px | the camera model of the frame (``fx fy cx cy width height [distortion]``) |
| ``data`` | bytes | | the JPEG |

Optional and best effort (congestion control DROP): the features never wait for an image.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from common.camera import CameraIntrinsics
from common.errors import InvalidArgumentError
from common.wire.protocol import pack


@dataclass(frozen=True)
class ImageOptions:
    scale: float = 0.5  # JPEG size / camera size
    every: int = 1  # every N-th frame
    quality: int = 80  # JPEG quality 1..100

    def __post_init__(self):
        if not 0.05 <= self.scale <= 1.0:
            raise InvalidArgumentError("image_scale", f"must be in [0.05, 1], got {self.scale}")
        if not 1 <= self.quality <= 100:
            raise InvalidArgumentError("jpeg_quality", f"must be in 1..100, got {self.quality}")


def encode_image(
    image: np.ndarray, capture_ns: int, seq: int, camera: CameraIntrinsics | None, opts: ImageOptions
) -> bytes:
    """One ``perception/image`` message (msgpack bytes)."""
    h, w = image.shape[:2]
    if opts.scale != 1.0:
        image = cv2.resize(
            image,
            (max(1, round(w * opts.scale)), max(1, round(h * opts.scale))),
            interpolation=cv2.INTER_AREA,
        )
    ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(opts.quality)])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return pack(
        {
            "v": 1,
            "stamp_ns": int(capture_ns),
            "seq": int(seq),
            "format": "jpeg",
            "width": int(image.shape[1]),
            "height": int(image.shape[0]),
            "scale": float(image.shape[1] / w),
            "camera": None if camera is None else camera.to_dict(),
            "data": jpeg.tobytes(),
        }
    )
