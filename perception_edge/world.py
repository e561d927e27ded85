"""The robot's ``robot/world`` message as the edge sees it: camera pose, intrinsics and tag poses.

Every field is validated (a malformed message raises :class:`DecodeError` with a counter reason, never
anything else) and the tags are brought into the camera frame once, for the renderer and for the
synthetic mode alike:

    R_ct = R_wc^T R_wt,    p_ct = R_wc^T (p_wt - p_wc)                      # camera frame [m]
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.camera import DISTORTION_LENGTHS, CameraIntrinsics
from common.errors import DecodeError, SightlineError
from common.tags import QUIET_CELLS, TAG_CELLS, matrix_to_quat, quat_to_matrix, tag_corners_local
from common.wire.protocol import finite_floats, unpack

MAX_TAGS = 64
MAX_SIDE_PX = 4096  # larger images are refused (the renderer's buffers scale with the image)


@dataclass(frozen=True)
class CameraTag:
    """One tag in the camera frame."""

    tag_id: int
    size_m: float  # side of the black square [m]
    rotation: np.ndarray  # R_ct (3,3)
    position: np.ndarray  # p_ct, tag centre (3,) [m]
    corners: np.ndarray  # black-square corners TL TR BR BL (4,3) [m]
    printed: np.ndarray  # outer corners of the white quiet zone, same order (4,3) [m]

    @property
    def quaternion(self) -> np.ndarray:
        """R_ct as (x, y, z, w)."""
        return matrix_to_quat(self.rotation)

    @property
    def depth(self) -> float:
        """Depth of the tag centre [m] (painter's order key)."""
        return float(self.position[2])

    def faces_camera(self) -> bool:
        """The printed face (+z of the tag) points towards the camera."""
        return float(self.rotation[:, 2] @ self.position) < 0.0


@dataclass(frozen=True)
class WorldView:
    seq: int
    stamp_ns: int  # capture time of the frame rendered from this message [ns]
    intrinsics: CameraIntrinsics
    tags: tuple[CameraTag, ...]
    target_id: int = 0


def _num(msg: dict, key: str, kind=float):
    x = msg.get(key)
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise DecodeError("bad_field", f"{key} is not a number")
    if kind is int:
        if not isinstance(x, int) or x < 0 or x >= 2**64:
            raise DecodeError("bad_field", f"{key} must be a uint64 integer")
        return x
    return float(finite_floats([x], key)[0])


def _table(msg, key: str) -> dict:
    x = msg.get(key) if isinstance(msg, dict) else None
    if not isinstance(x, dict):
        raise DecodeError("bad_field", f"{key} is not a map")
    return x


def _quat(values, name: str) -> np.ndarray:
    q = np.array(finite_floats(values, name, 4))
    n = float(np.linalg.norm(q))
    if abs(n - 1.0) > 1e-3:
        raise DecodeError("bad_quaternion", f"{name}: |q| = {n:.6g}")
    return q / n


def camera_tag(tag_id: int, size_m: float, R_wt, p_wt, R_wc, p_wc) -> CameraTag:
    """A tag of world pose (R_wt, p_wt) seen by a camera of world pose (R_wc, p_wc)."""
    R_ct = R_wc.T @ R_wt
    p_ct = R_wc.T @ (np.asarray(p_wt, float) - np.asarray(p_wc, float))
    local = tag_corners_local(size_m)
    printed = tag_corners_local(size_m * (TAG_CELLS + 2 * QUIET_CELLS) / TAG_CELLS)
    return CameraTag(tag_id, size_m, R_ct, p_ct, local @ R_ct.T + p_ct, printed @ R_ct.T + p_ct)


def parse_world(message) -> WorldView:
    """Validate a world message (msgpack bytes or a decoded map). Raises DecodeError(reason)."""
    msg = (
        unpack(message, ("stamp_ns", "intrinsics", "camera", "tags"))
        if not isinstance(message, dict)
        else message
    )
    if not isinstance(msg, dict):
        raise DecodeError("not_a_map", type(msg).__name__)
    stamp_ns = _num(msg, "stamp_ns", int)
    seq = _num(msg, "seq", int) if "seq" in msg else 0
    intr_d = _table(msg, "intrinsics")
    try:
        vals = {k: _num(intr_d, k) for k in ("fx", "fy", "cx", "cy", "width", "height")}
        if (
            not (vals["width"].is_integer() and vals["height"].is_integer())
            or max(vals["width"], vals["height"]) > MAX_SIDE_PX
        ):
            raise DecodeError("bad_field", f"intrinsics width/height must be integers <= {MAX_SIDE_PX}")
        vals["width"], vals["height"] = int(vals["width"]), int(vals["height"])
        if intr_d.get("distortion") is not None:  # optional: OpenCV coefficients of the lens
            dist = intr_d["distortion"]
            if not isinstance(dist, (list, tuple)) or len(dist) not in DISTORTION_LENGTHS:
                raise DecodeError(
                    "bad_field", f"intrinsics.distortion needs {DISTORTION_LENGTHS[1:]} numbers"
                )
            vals["distortion"] = tuple(finite_floats(dist, "intrinsics.distortion", len(dist)))
        intr = CameraIntrinsics(**vals)
    except SightlineError as exc:
        if isinstance(exc, DecodeError):
            raise
        raise DecodeError("bad_field", f"intrinsics: {exc}") from None
    cam = _table(msg, "camera")
    p_wc = np.array(finite_floats(cam.get("p"), "camera.p", 3))
    R_wc = quat_to_matrix(_quat(cam.get("q"), "camera.q"))
    tags_d = _table(msg, "tags")
    if len(tags_d) > MAX_TAGS:
        raise DecodeError("bad_field", f"{len(tags_d)} tags > {MAX_TAGS}")
    tags = []
    for key, t in tags_d.items():
        try:
            tag_id = int(key)
        except (TypeError, ValueError):
            raise DecodeError("bad_field", f"tag key {key!r} is not an id") from None
        if not 0 <= tag_id <= 586 or not isinstance(t, dict):
            raise DecodeError("bad_field", f"tag {key!r}")
        size = _num(t, "size_m")
        if not 0.0 < size < 10.0:
            raise DecodeError("bad_field", f"tag {tag_id}: size_m {size}")
        p_wt = np.array(finite_floats(t.get("p"), f"tags.{key}.p", 3))
        R_wt = quat_to_matrix(_quat(t.get("q"), f"tags.{key}.q"))
        tags.append(camera_tag(tag_id, size, R_wt, p_wt, R_wc, p_wc))
    target = msg.get("target_id", 0)
    if isinstance(target, bool) or not isinstance(target, int):
        raise DecodeError("bad_field", "target_id is not an integer")
    return WorldView(int(seq), int(stamp_ns), intr, tuple(sorted(tags, key=lambda c: c.tag_id)), int(target))
