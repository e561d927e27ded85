"""Camera calibration files: read and write the camera model the edge uses (``--camera-info FILE``).

Two formats, each read by its own library:

- **ROS camera_info YAML** (``camera_calibration``/``camera_info_manager``): ``image_width``,
  ``image_height``, ``camera_matrix: {rows: 3, cols: 3, data: [9]}``, ``distortion_model:
  plumb_bob | rational_polynomial``, ``distortion_coefficients: {rows: 1, cols: N, data: [N]}``
  (plus rectification/projection matrices, written for ROS tools, ignored on reading). PyYAML.
- **OpenCV calibration YAML/XML** (``%YAML:1.0``, ``!!opencv-matrix``, as OpenCV's calibration sample
  writes it): ``image_width``, ``image_height``, ``camera_matrix``, ``distortion_coefficients``.
  ``cv2.FileStorage``.

Distortion coefficients follow OpenCV's order (k1, k2, p1, p2[, k3[, k4, k5, k6]]) in both. A file
that is missing a field, has a non-finite value or a skewed K raises :class:`CameraInfoError` naming
the file and the field.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from common.camera import CameraIntrinsics
from common.errors import InvalidArgumentError, SightlineError

ROS_MODELS = {4: "plumb_bob", 5: "plumb_bob", 8: "rational_polynomial"}


class CameraInfoError(SightlineError):
    def __init__(self, path, detail: str):
        self.path, self.detail = str(path), detail
        super().__init__(f"camera file {path}: {detail}")


def _intrinsics(path, K, dist, width, height) -> CameraIntrinsics:
    K = np.asarray(K, dtype=float).reshape(-1)
    if K.size != 9 or not np.all(np.isfinite(K)):
        raise CameraInfoError(path, "camera_matrix needs 9 finite numbers")
    if abs(K[1]) > 1e-9 or abs(K[3]) > 1e-9 or abs(K[6]) + abs(K[7]) > 1e-12 or abs(K[8] - 1.0) > 1e-9:
        raise CameraInfoError(path, "camera_matrix must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew)")
    try:
        return CameraIntrinsics(
            float(K[0]), float(K[4]), float(K[2]), float(K[5]), int(width), int(height),
            tuple(float(x) for x in np.asarray(dist, dtype=float).reshape(-1)),
        )  # fmt: skip
    except (InvalidArgumentError, TypeError, ValueError) as exc:
        raise CameraInfoError(path, str(exc)) from None


def _is_opencv(path: Path, text: str) -> bool:
    return path.suffix.lower() == ".xml" or text.lstrip().startswith("%YAML") or "!!opencv-matrix" in text


def load_camera_info(path: str | Path) -> CameraIntrinsics:
    """The camera model of a ROS camera_info YAML or an OpenCV calibration YAML/XML file."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise CameraInfoError(path, f"cannot read: {getattr(exc, 'strerror', None) or exc}") from None
    return _load_opencv(path) if _is_opencv(path, text) else _load_ros(path, text)


def _load_ros(path: Path, text: str) -> CameraIntrinsics:
    import yaml

    try:
        d = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise CameraInfoError(path, f"not YAML: {exc}") from None
    if not isinstance(d, dict):
        raise CameraInfoError(path, "expected a camera_info map")

    def matrix(key):
        m = d.get(key)
        data = m.get("data") if isinstance(m, dict) else None
        if not isinstance(data, list) or not all(isinstance(x, (int, float)) for x in data):
            raise CameraInfoError(path, f"{key}.data is missing or not a list of numbers")
        return data

    for key in ("image_width", "image_height"):
        if not isinstance(d.get(key), int):
            raise CameraInfoError(path, f"{key} is missing or not an integer")
    model = d.get("distortion_model", "plumb_bob")
    if model not in ("plumb_bob", "rational_polynomial"):
        raise CameraInfoError(
            path, f"distortion_model {model!r} is not supported (plumb_bob, rational_polynomial)"
        )
    dist = matrix("distortion_coefficients") if "distortion_coefficients" in d else []
    return _intrinsics(path, matrix("camera_matrix"), dist, d["image_width"], d["image_height"])


def _load_opencv(path: Path) -> CameraIntrinsics:
    import cv2

    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except cv2.error as exc:
        raise CameraInfoError(path, f"OpenCV cannot parse it: {exc.err}") from None
    try:
        if not fs.isOpened():
            raise CameraInfoError(path, "OpenCV cannot open it")
        K = fs.getNode("camera_matrix").mat()
        dist = fs.getNode("distortion_coefficients").mat()
        w, h = fs.getNode("image_width"), fs.getNode("image_height")
        if K is None:
            raise CameraInfoError(path, "camera_matrix is missing")
        if w.empty() or h.empty() or not (w.isInt() or w.isReal()):
            raise CameraInfoError(path, "image_width / image_height are missing")
        width, height = w.real(), h.real()
        if not (math.isfinite(width) and math.isfinite(height)):
            raise CameraInfoError(path, "image_width / image_height are not finite")
        return _intrinsics(path, K, [] if dist is None else dist, width, height)
    finally:
        fs.release()


def save_camera_info(
    path: str | Path, camera: CameraIntrinsics, fmt: str = "ros", camera_name: str = "camera", extra=None
) -> Path:
    """Write ``camera`` as ROS camera_info YAML (``fmt="ros"``) or OpenCV YAML (``"opencv"``).
    ``extra``: {name: number} written beside (e.g. ``reprojection_error_px``)."""
    path = Path(path)
    dist = list(camera.distortion) or [0.0] * 5
    K = camera.matrix
    if fmt == "ros":
        import yaml

        P = np.hstack((K, np.zeros((3, 1))))
        doc = {
            "image_width": camera.width,
            "image_height": camera.height,
            "camera_name": camera_name,
            "camera_matrix": {"rows": 3, "cols": 3, "data": K.ravel().tolist()},
            "distortion_model": ROS_MODELS.get(len(dist), "rational_polynomial"),
            "distortion_coefficients": {"rows": 1, "cols": len(dist), "data": dist},
            "rectification_matrix": {"rows": 3, "cols": 3, "data": np.eye(3).ravel().tolist()},
            "projection_matrix": {"rows": 3, "cols": 4, "data": P.ravel().tolist()},
        }
        doc.update({str(k): float(v) for k, v in (extra or {}).items()})
        path.write_text(yaml.safe_dump(doc, sort_keys=False, default_flow_style=None))
    elif fmt == "opencv":
        import cv2

        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
        fs.write("image_width", camera.width)
        fs.write("image_height", camera.height)
        fs.write("camera_matrix", K)
        fs.write("distortion_coefficients", np.asarray(dist, dtype=float).reshape(1, -1))
        for k, v in (extra or {}).items():
            fs.write(str(k), float(v))
        fs.release()
    else:
        raise InvalidArgumentError("fmt", f"must be ros or opencv, got {fmt!r}")
    return path
