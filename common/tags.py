"""AprilTag conventions shared by the robot (ground truth) and the edge (rendering, PnP).

Tag frame (as OpenCV's ArUco/IPPE_SQUARE): origin at the tag centre, x to the right and y up as the tag
is read, z out of the printed face (towards a camera that sees it). Corners in the *detector's order*,
TL, TR, BR, BL as seen in the image when the tag is upright and facing the camera:

    TL = (-s/2, +s/2, 0), TR = (+s/2, +s/2, 0), BR = (+s/2, -s/2, 0), BL = (-s/2, -s/2, 0)   # [m]

``s`` (size_m) is the side of the black square (the tag36h11 8x8 cell grid, border included; the white
quiet zone around it is extra, 1 cell wide).
"""

from __future__ import annotations

import numpy as np

from common.errors import InvalidArgumentError
from common.validation import positive

TAG_CELLS = 8  # 6x6 data bits + 1-cell black border on each side
QUIET_CELLS = 1  # white border width in cells, outside the black square


def tag_corners_local(size_m: float) -> np.ndarray:
    """(4,3) corners in the tag frame, TL TR BR BL [m]."""
    h = positive(size_m, "size_m") / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def quat_to_matrix(q_xyzw) -> np.ndarray:
    """Rotation matrix of a unit quaternion given as (x, y, z, w)."""
    x, y, z, w = (float(c) for c in q_xyzw)
    n = x * x + y * y + z * z + w * w
    if not np.isfinite(n) or n < 1e-12:
        raise InvalidArgumentError("q_xyzw", "not a finite non-zero quaternion")
    s = 2.0 / n
    return np.array(
        [
            [1 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w)],
            [s * (x * y + z * w), 1 - s * (x * x + z * z), s * (y * z - x * w)],
            [s * (x * z - y * w), s * (y * z + x * w), 1 - s * (x * x + y * y)],
        ]
    )


def matrix_to_quat(R) -> np.ndarray:
    """Unit quaternion (x, y, z, w) with w >= 0 of a rotation matrix."""
    R = np.asarray(R, dtype=float)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = [0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s]
    elif R[1, 1] > R[2, 2]:
        s = np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = [(R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s]
    else:
        s = np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = [(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s, (R[1, 0] - R[0, 1]) / s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def tag_corners_world(size_m: float, position, q_xyzw) -> np.ndarray:
    """(4,3) world-frame corners of a tag with the given world pose."""
    return tag_corners_local(size_m) @ quat_to_matrix(q_xyzw).T + np.asarray(position, dtype=float)


def world_to_camera(points_world, cam_position, cam_q_xyzw) -> np.ndarray:
    """(N,3) world points into the camera frame, given the camera's world pose (R_wc, p_wc)."""
    R = quat_to_matrix(cam_q_xyzw)
    return (np.asarray(points_world, dtype=float) - np.asarray(cam_position, dtype=float)) @ R
