"""Build ``robot/world`` messages for a camera and tags posed directly in the camera frame.

The benchmark, the tests and the CLI's self-check need world messages without a robot. The camera sits
at the world origin with R_wc = I, so world = camera frame (OpenCV: x right, y down, z forward) and a
tag placed at camera-frame pose (R_ct, p_ct) is published with exactly that world pose.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from common.camera import CameraIntrinsics
from common.tags import matrix_to_quat

# A tag upright and facing the camera: tag x = camera x, tag y = -camera y (up), tag z = -camera z.
FACING = np.diag([1.0, -1.0, -1.0])


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def facing_rotation(tilt_x_rad: float = 0.0, tilt_y_rad: float = 0.0, roll_rad: float = 0.0) -> np.ndarray:
    """R_ct of a tag facing the camera, tilted about its own x and y axes and rolled about its normal."""
    return FACING @ rot_x(tilt_x_rad) @ rot_y(tilt_y_rad) @ rot_z(roll_rad)


@dataclass(frozen=True)
class PlacedTag:
    tag_id: int
    size_m: float  # [m]
    position: Sequence[float]  # camera frame [m]
    rotation: np.ndarray = field(default_factory=lambda: FACING.copy())  # R_ct


def world_message(
    tags: Sequence[PlacedTag], intrinsics: CameraIntrinsics | None = None, stamp_ns: int = 0, seq: int = 0
) -> dict:
    """A ``robot/world`` map (docs/protocol.md) for tags posed in the camera frame."""
    intr = intrinsics or CameraIntrinsics()
    return {
        "v": 1,
        "seq": int(seq),
        "t": stamp_ns * 1e-9,
        "stamp_ns": int(stamp_ns),
        "clock": "lockstep",
        "intrinsics": intr.to_dict(),
        "camera": {"p": [0.0, 0.0, 0.0], "q": [0.0, 0.0, 0.0, 1.0]},
        "tags": {
            str(t.tag_id): {
                "size_m": float(t.size_m),
                "p": [float(x) for x in t.position],
                "q": matrix_to_quat(t.rotation).tolist(),
            }
            for t in tags
        },
        "target_id": 0,
    }


def four_tag_scene(intrinsics: CameraIntrinsics | None = None, stamp_ns: int = 0, phase: float = 0.0) -> dict:
    """The benchmark scene: target + three occluders at 0.6-1.1 m, 84-170 px, slightly tilted."""
    a = 0.15 * np.sin(phase)
    tags = [
        PlacedTag(0, 0.10, (0.00 + 0.02 * np.sin(phase), 0.00, 0.60), facing_rotation(0.2 + a, -0.15)),
        PlacedTag(1, 0.10, (-0.28, -0.12, 0.90), facing_rotation(-0.1, 0.3 + a, 0.2)),
        PlacedTag(2, 0.10, (0.25, 0.10, 1.00), facing_rotation(0.25, 0.1, -0.3)),
        PlacedTag(3, 0.10, (0.05, 0.22, 1.10), facing_rotation(-0.3, -0.2 - a, 0.5)),
    ]
    return world_message(tags, intrinsics, stamp_ns)
