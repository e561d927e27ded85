"""Camera calibration with a ChArUco board (OpenCV's own ChArUco API), and a renderer of board views.

Board: ``cv2.aruco.CharucoBoard((squares_x, squares_y), square_m, marker_m, dictionary)``; board
frame: origin at the top-left outer corner, x right, y down, z into the board [m]. Per view,
``CharucoDetector.detectBoard`` finds the markers and interpolates the chessboard corners (sub-pixel),
``CharucoBoard.matchImagePoints`` pairs them with their board points, and ``cv2.calibrateCamera``
fits K and the distortion (OpenCV model, k1 k2 p1 p2 k3 by default) over all views, minimising

    rms = sqrt( sum_views sum_corners |u_observed - project(K, dist, R_v, t_v, X)|^2 / n )   # [px]

Views with fewer than ``min_corners`` corners or whose corners are collinear are skipped (they do not
constrain the pose).

:func:`render_view` draws a board seen by a (distorted) camera, like perception_edge/render.py draws
tags: the exact plane homography of an ideal image, then the lens (lens.py), blur and noise. It is how
the calibration is tested: images with known intrinsics and distortion.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from common.camera import CameraIntrinsics
from common.errors import InvalidArgumentError, SightlineError
from perception_edge.lens import LensWarp

DICTIONARIES = {
    name: getattr(cv2.aruco, f"DICT_{name}") for name in ("4X4_50", "5X5_100", "6X6_250", "APRILTAG_36h11")
}


class CalibrationError(SightlineError):
    pass


@dataclass(frozen=True)
class CharucoSpec:
    squares_x: int = 7  # squares along x
    squares_y: int = 5  # squares along y
    square_m: float = 0.035  # side of a chessboard square [m]
    marker_m: float = 0.026  # side of a marker inside a white square [m]
    dictionary: str = "5X5_100"  # not tag36h11: the board must not look like the servo tags

    def __post_init__(self):
        if self.squares_x < 3 or self.squares_y < 3:
            raise InvalidArgumentError("board", "needs at least 3x3 squares")
        if not 0 < self.marker_m < self.square_m:
            raise InvalidArgumentError("marker_m", "must be > 0 and smaller than the square")
        if self.dictionary not in DICTIONARIES:
            raise InvalidArgumentError("dictionary", f"one of {', '.join(DICTIONARIES)}")

    @property
    def size_m(self) -> tuple[float, float]:
        return self.squares_x * self.square_m, self.squares_y * self.square_m

    def board(self) -> cv2.aruco.CharucoBoard:
        d = cv2.aruco.getPredefinedDictionary(DICTIONARIES[self.dictionary])
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_m, self.marker_m, d)

    def image(self, px_per_square: int, margin_px: int = 0) -> np.ndarray:
        """The board as a grey image (texture pixel of board point (x, y): (x, y) * ppm - 1/2)."""
        w, h = self.squares_x * px_per_square, self.squares_y * px_per_square
        # the margin is added afterwards: generateImage with a margin asserts for some sizes (OpenCV 5.1)
        img = self.board().generateImage((w, h), marginSize=0, borderBits=1)
        m = int(margin_px)
        return cv2.copyMakeBorder(img, m, m, m, m, cv2.BORDER_CONSTANT, value=255) if m else img


@dataclass(frozen=True)
class CalibrationResult:
    camera: CameraIntrinsics
    rms_px: float  # RMS reprojection error over every corner of every used view [px]
    views_used: int
    views_skipped: int
    corners: int  # corners used in total


class CharucoCalibrator:
    """Collects views (``add``) and calibrates (``calibrate``)."""

    def __init__(self, spec: CharucoSpec = CharucoSpec(), min_corners: int = 8):
        self.spec = spec
        self.board = spec.board()
        self.detector = cv2.aruco.CharucoDetector(self.board)
        self.min_corners = int(min_corners)
        self.object_points: list[np.ndarray] = []
        self.image_points: list[np.ndarray] = []
        self.skipped = 0
        self.image_size: tuple[int, int] | None = None

    def add(self, image: np.ndarray) -> int:
        """Detect the board in one frame; returns the corners kept (0: view skipped)."""
        grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
        size = (grey.shape[1], grey.shape[0])
        if self.image_size is None:
            self.image_size = size
        elif size != self.image_size:
            raise CalibrationError(f"frame size {size} differs from the first frame's {self.image_size}")
        corners, ids, _, _ = self.detector.detectBoard(grey)
        if ids is None or len(ids) < self.min_corners or self.board.checkCharucoCornersCollinear(ids):
            self.skipped += 1
            return 0
        corners = self._refine(grey, corners)
        obj, img = self.board.matchImagePoints(corners, ids)
        self.object_points.append(obj.reshape(-1, 3).astype(np.float32))
        self.image_points.append(img.reshape(-1, 2).astype(np.float32))
        return len(ids)

    @staticmethod
    def _refine(grey: np.ndarray, corners: np.ndarray) -> np.ndarray:
        """cornerSubPix with a window of ~1/15 of the on-screen square (2-4 px half-width).

        detectBoard's own refinement left 0.2 px RMS (up to 0.7 px) on rendered views with 40-80 px
        squares; a window this size gives 0.04 px RMS on the same views (a larger one reaches the
        markers' edges inside the squares and is pulled off the saddle point)."""
        pts = corners.reshape(-1, 2).astype(np.float64)
        d = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=2)
        np.fill_diagonal(d, np.inf)
        square_px = float(np.median(d.min(axis=1)))
        half = int(np.clip(square_px / 15.0, 2, 4))
        criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
        return cv2.cornerSubPix(grey, corners.astype(np.float32).copy(), (half, half), (-1, -1), criteria)

    def calibrate(self, flags: int = 0) -> CalibrationResult:
        if len(self.object_points) < 4:
            raise CalibrationError(
                f"only {len(self.object_points)} usable views of the board ({self.skipped} skipped); need >= 4, "
                "better 15-30 from different angles covering the whole image"
            )
        w, h = self.image_size
        rms, K, dist, _, _ = cv2.calibrateCamera(
            self.object_points, self.image_points, (w, h), None, None, flags=flags
        )
        cam = CameraIntrinsics(K[0, 0], K[1, 1], K[0, 2], K[1, 2], w, h, tuple(np.ravel(dist)[:5]))
        n = int(sum(len(p) for p in self.image_points))
        return CalibrationResult(cam, float(rms), len(self.object_points), self.skipped, n)


# --- rendering board views (tests, self-checks) ------------------------------------------------------
@functools.lru_cache(maxsize=2)
def _lens(camera: CameraIntrinsics) -> LensWarp:
    return LensWarp(camera)  # ~0.5 s to build: once per camera, not per view


def render_view(
    camera: CameraIntrinsics,
    spec: CharucoSpec,
    R_cb: np.ndarray,
    p_cb,
    noise: float = 2.0,
    blur_px: float = 0.7,
    seed: int = 0,
    background: int = 128,
) -> np.ndarray:
    """The grey image of the board at camera-frame pose (R_cb, p_cb) [m] seen by ``camera`` (uint8)."""
    warp = _lens(camera) if camera.distorted else None
    canvas = warp.canvas if warp else camera
    R_cb = np.asarray(R_cb, dtype=float)
    p_cb = np.asarray(p_cb, dtype=float)
    bw, bh = spec.size_m
    corners = np.array([[0, 0, 0], [bw, 0, 0], [bw, bh, 0], [0, bh, 0]], float) @ R_cb.T + p_cb
    if np.any(corners[:, 2] <= 0.05):
        raise InvalidArgumentError("p_cb", "the board must be in front of the camera")
    on_screen = canvas.project(corners)
    sides = np.linalg.norm(on_screen - np.roll(on_screen, -1, axis=0), axis=1)  # top, right, bottom, left
    squares = np.array([spec.squares_x, spec.squares_y, spec.squares_x, spec.squares_y])
    # texels no smaller than pixels along the most foreshortened side (no aliasing), at least 8 per square
    ppsq = int(np.clip(np.floor((sides / squares).min()), 9, 200))
    try:
        tex = spec.image(ppsq, ppsq // 2)
    except cv2.error:  # generateImage asserts for a few square sizes (8, 60, 130, 200 px at 26/35)
        ppsq -= 1
        tex = spec.image(ppsq, ppsq // 2)
    margin = ppsq // 2  # white border around the board (the outer squares need contrast)
    ppm = ppsq / spec.square_m
    A = np.array([[ppm, 0.0, margin - 0.5], [0.0, ppm, margin - 0.5], [0.0, 0.0, 1.0]])
    H = canvas.matrix @ np.column_stack((R_cb[:, 0], R_cb[:, 1], p_cb)) @ np.linalg.inv(A)
    img = np.full((canvas.height, canvas.width), background, np.uint8)
    cv2.warpPerspective(
        tex,
        H,
        (canvas.width, canvas.height),
        dst=img,
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_TRANSPARENT,
    )
    if warp is not None:
        img = warp.apply(img)
    if blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_px)
    if noise > 0:
        rng = np.random.default_rng(seed)
        img = np.clip(img + rng.normal(0.0, noise, img.shape), 0, 255).astype(np.uint8)
    return img


def view_poses(
    camera: CameraIntrinsics, spec: CharucoSpec, n: int = 20, seed: int = 0
) -> list[tuple[np.ndarray, np.ndarray]]:
    """n board poses spread over the whole image (centres on a 4x3 grid from 10 % to 90 % of the image, so
    the outer corners reach the image's corners, where the distortion is), 0.45-0.8 m away, tilted up to
    ~35 deg; boards partly outside the image keep the corners they show."""
    rng = np.random.default_rng(seed)
    bw, bh = spec.size_m
    centre_local = np.array([bw / 2, bh / 2, 0.0])
    poses = []
    grid = [(gx, gy) for gy in (0.12, 0.5, 0.88) for gx in (0.1, 0.37, 0.63, 0.9)]
    for k in range(n):
        gx, gy = grid[k % len(grid)]
        z = rng.uniform(0.3, 0.55)
        u, v = gx * camera.width, gy * camera.height
        centre = np.array([(u - camera.cx) / camera.fx * z, (v - camera.cy) / camera.fy * z, z])
        ax, ay, az = rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), rng.uniform(-0.3, 0.3)
        R, _ = cv2.Rodrigues(np.array([ax, ay, az]))
        poses.append((R, centre - R @ centre_local))
    return poses
