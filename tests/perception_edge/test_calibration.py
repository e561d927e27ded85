"""ChArUco calibration on board views the project renders with known intrinsics and distortion, through
``sightline calibrate`` (images folder in, camera file out) and the board files to print."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from common.camera import CameraIntrinsics
from common.camera_info import load_camera_info
from perception_edge.calibration import (
    CalibrationError,
    CharucoCalibrator,
    CharucoSpec,
    render_view,
    view_poses,
)

ROOT = Path(__file__).resolve().parents[2]
ENV = dict(os.environ, PYTHONPATH=str(ROOT))
# not the scenario default: a camera of its own, off-centre principal point, barrel lens with tangential terms
TRUE = CameraIntrinsics(935.0, 932.0, 655.0, 351.0, 1280, 720, (-0.05, 0.015, 0.0007, -0.0005, 0.0))
SPEC = CharucoSpec()


@pytest.fixture(scope="module")
def views(tmp_path_factory):
    d = tmp_path_factory.mktemp("charuco")
    for k, (R, p) in enumerate(view_poses(TRUE, SPEC, 20, seed=7)):
        cv2.imwrite(str(d / f"view{k:02d}.png"), render_view(TRUE, SPEC, R, p, noise=2.0, seed=k))
    return d


def test_calibrate_cli_recovers_the_camera(views, tmp_path):
    out = tmp_path / "camera.yaml"
    res = subprocess.run(
        [sys.executable, "-m", "common.app.cli", "calibrate", "--source", f"images:{views}/*.png", "-o", str(out)],
        cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    cam = load_camera_info(out)
    for k in ("fx", "fy", "cx", "cy"):
        assert getattr(cam, k) == pytest.approx(getattr(TRUE, k), rel=0.005), k
    rms = float(res.stdout.split("RMS reprojection error ")[1].split()[0])
    assert rms < 0.3, res.stdout
    # the recovered model maps every observed pixel to the right ray: compared as ideal pixels of the
    # true K, within 3 px everywhere (the extreme image corners are extrapolated), 15 px off without it
    vs, us = np.mgrid[20:700:40, 20:1260:40]
    observed = np.column_stack((us.ravel(), vs.ravel())).astype(float)

    def rays_px(c):
        i = c.undistort_pixels(observed)
        return np.column_stack(((i[:, 0] - c.cx) / c.fx, (i[:, 1] - c.cy) / c.fy)) * TRUE.fx

    assert np.abs(rays_px(cam) - rays_px(TRUE)).max() < 3.0
    assert np.median(np.abs(rays_px(cam) - rays_px(TRUE))) < 1.0
    assert np.abs(rays_px(cam.pinhole()) - rays_px(TRUE)).max() > 10.0


def test_without_distortion_terms_the_error_stays_high(views):
    """The same views with a pinhole fit: the reprojection error is several times higher (each view's
    pose absorbs part of the lens, so it is ~0.3 px, not pixels: the ray check above is the strict one)."""
    cal = CharucoCalibrator(SPEC)
    for f in sorted(views.glob("*.png")):
        cal.add(cv2.imread(str(f), cv2.IMREAD_GRAYSCALE))
    flags = cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST
    full = cal.calibrate().rms_px
    assert full < 0.3 and cal.calibrate(flags).rms_px > 4 * full


def test_too_few_views_is_a_clear_error():
    cal = CharucoCalibrator(SPEC)
    cal.add(np.full((720, 1280), 128, np.uint8))
    with pytest.raises(CalibrationError, match="usable views"):
        cal.calibrate()


def test_board_files(tmp_path):
    res = subprocess.run(
        [sys.executable, "-m", "common.app.cli", "calibrate", "--board-pdf", str(tmp_path / "b.pdf"), "--board-png", str(tmp_path / "b.png"), "--dpi", "100"],
        cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "b.pdf").read_bytes()[:5] == b"%PDF-"
    png = cv2.imread(str(tmp_path / "b.png"), cv2.IMREAD_GRAYSCALE)
    assert png.shape == (5 * 138, 7 * 138)  # 35 mm at 100 dpi
    corners, ids, _, _ = cv2.aruco.CharucoDetector(SPEC.board()).detectBoard(png)
    assert ids is not None and len(ids) == 24  # every inner corner of the 7x5 board
