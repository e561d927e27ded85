"""Lens distortion for the camera emulator: an ideal (pinhole) image -> the image a distorted lens sees.

For every pixel (u_d, v_d) of the observed image, its ideal pixel is

    (u_i, v_i) = K undistort(K^-1 (u_d, v_d))              # cv2.undistortImagePoints, converged [px]

so the observed image is ``remap(ideal, u_i, v_i)``. A barrel lens (k1 < 0) sees beyond the ideal
image's border, so the ideal image is rendered on a larger *canvas* (same fx, fy; cx, cy shifted by
the padding) that covers every ideal pixel the observed image needs. The maps are computed once per
camera (~0.1-0.3 s at 1280x720) and converted to OpenCV's fixed-point form (remap ~2-4 ms a frame).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from common.camera import CameraIntrinsics

PAD_PX = 3  # extra canvas pixels beyond the farthest ideal pixel (bilinear support + blur) [px]


class LensWarp:
    """Maps an ideal image on :attr:`canvas` to the observed image of ``camera`` (distorted)."""

    def __init__(self, camera: CameraIntrinsics):
        self.camera = camera
        w, h = camera.width, camera.height
        vs, us = np.mgrid[0:h, 0:w].astype(np.float64)
        ideal = camera.undistort_pixels(np.column_stack((us.ravel(), vs.ravel())))
        x0 = math.floor(min(0.0, ideal[:, 0].min())) - PAD_PX
        y0 = math.floor(min(0.0, ideal[:, 1].min())) - PAD_PX
        x1 = math.ceil(max(w - 1.0, ideal[:, 0].max())) + PAD_PX
        y1 = math.ceil(max(h - 1.0, ideal[:, 1].max())) + PAD_PX
        #: the pinhole camera the ideal image is rendered at: same focal lengths, shifted principal point
        self.canvas = CameraIntrinsics(
            camera.fx, camera.fy, camera.cx - x0, camera.cy - y0, int(x1 - x0 + 1), int(y1 - y0 + 1)
        )
        map_x = (ideal[:, 0] - x0).reshape(h, w).astype(np.float32)
        map_y = (ideal[:, 1] - y0).reshape(h, w).astype(np.float32)
        self._map1, self._map2 = cv2.convertMaps(map_x, map_y, cv2.CV_16SC2)

    def apply(self, ideal: np.ndarray) -> np.ndarray:
        """Ideal image on :attr:`canvas` -> observed image (camera.height, camera.width)."""
        return cv2.remap(ideal, self._map1, self._map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
