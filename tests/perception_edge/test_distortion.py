"""Lens distortion end to end: the camera model, calibration files, the renderer's lens, the edge's
undistorted corners and distortion-aware PnP, and the closed loop with a distorted camera."""

from __future__ import annotations

import numpy as np
import pytest

from common.app.launch import RunOptions, run_loop
from common.camera import CameraIntrinsics
from common.camera_info import CameraInfoError, load_camera_info, save_camera_info
from common.errors import InvalidArgumentError
from common.scenario import SCENARIO_DIR, load_scenario
from perception_edge.pipeline import EdgePipeline
from perception_edge.scene import four_tag_scene
from perception_edge.world import parse_world

BARREL = (-0.05, 0.0, 0.0, 0.0, 0.0)
FULL = (-0.05, 0.02, 0.0008, -0.0006, -0.004)


def test_zero_distortion_is_the_pinhole_camera():
    pin = CameraIntrinsics()
    zero = CameraIntrinsics(distortion=(0.0, 0.0, 0.0, 0.0, 0.0))
    assert zero == pin and not zero.distorted and zero.dist_coeffs is None
    assert zero.to_dict() == pin.to_dict() and "distortion" not in pin.to_dict()
    uv = np.array([[10.0, 20.0], [640.0, 360.0]])
    assert np.array_equal(pin.undistort_pixels(uv), uv) and np.array_equal(pin.distort_pixels(uv), uv)
    with pytest.raises(InvalidArgumentError, match="distortion"):
        CameraIntrinsics(distortion=(0.1, 0.2, 0.3))


@pytest.mark.parametrize("dist", [BARREL, FULL])
def test_undistort_inverts_distort_over_the_image(dist):
    cam = CameraIntrinsics(distortion=dist)
    vs, us = np.mgrid[0:720:37, 0:1280:41]
    uv = np.column_stack((us.ravel(), vs.ravel())).astype(float)
    observed = cam.distort_pixels(uv)
    assert np.abs(observed - uv).max() > 10.0  # a real lens effect at the corners
    assert np.abs(cam.undistort_pixels(observed) - uv).max() < 1e-6


WEBCAM = CameraIntrinsics(615.0, 615.0, 319.5, 239.5, 640, 480, (-0.2, 0.05, 0.0, 0.0, 0.0))  # wide, 640x480


@pytest.mark.parametrize(
    "cam",
    [CameraIntrinsics(distortion=BARREL), CameraIntrinsics(distortion=FULL), WEBCAM],
    ids=["d435-k1", "d435-full", "webcam-k1-0.2"],
)
def test_distorted_render_gives_undistorted_corners_within_0_3px(cam):
    pipe = EdgePipeline("rendered", seed=2)
    errors, lens_shift = [], []
    for k in range(8):
        msg = four_tag_scene(cam, stamp_ns=k, phase=0.4 * k)
        view = parse_world(msg)
        assert view.intrinsics == cam  # the world message carries the distortion
        truth = {t.tag_id: cam.pinhole().project(t.corners) for t in view.tags}
        res = pipe.process(msg)
        assert sorted(r.tag_id for r in res.records) == [0, 1, 2, 3]
        for r in res.records:
            errors.append(np.abs(r.corners_array - truth[r.tag_id]).max())
            lens_shift.append(np.abs(cam.distort_pixels(truth[r.tag_id]) - truth[r.tag_id]).max())
            # PnP with the distortion: the tag centre within 0.5 % of its depth
            true_p = next(t.position for t in view.tags if t.tag_id == r.tag_id)
            assert np.linalg.norm(np.asarray(r.position) - true_p) < 0.005 * true_p[2]
    assert max(lens_shift) > 2.0  # without undistortion the corners would be pixels off
    assert max(errors) < 0.3, f"worst undistorted corner error {max(errors):.3f} px"


@pytest.mark.parametrize("fmt", ["ros", "opencv"])
def test_camera_file_round_trip(tmp_path, fmt):
    cam = CameraIntrinsics(905.5, 904.25, 641.75, 359.5, 1280, 720, FULL)
    path = save_camera_info(tmp_path / f"cam-{fmt}.yaml", cam, fmt, extra={"reprojection_error_px": 0.12})
    assert load_camera_info(path) == cam


def test_bad_camera_files_name_the_field(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("image_width: 640\nimage_height: 480\ncamera_matrix: {rows: 3, cols: 3, data: [1, 2]}\n")
    with pytest.raises(CameraInfoError, match="camera_matrix"):
        load_camera_info(p)
    p.write_text(
        "image_width: 640\ncamera_matrix: {rows: 3, cols: 3, data: [500, 0, 320, 0, 500, 240, 0, 0, 1]}\n"
    )
    with pytest.raises(CameraInfoError, match="image_height"):
        load_camera_info(p)
    p.write_text(": : :\n  - [")
    with pytest.raises(CameraInfoError, match="not YAML"):
        load_camera_info(p)
    with pytest.raises(CameraInfoError, match="cannot read"):
        load_camera_info(tmp_path / "missing.yaml")


@pytest.mark.slow
def test_closed_loop_with_a_distorted_camera_keeps_the_margin(tmp_path):
    """three-static, hierarchical, rendered perception through a k1 = -0.05 lens (lockstep)."""
    text = (SCENARIO_DIR / "three-static.toml").read_text()
    path = tmp_path / "three-static-barrel.toml"
    path.write_text(
        text.replace('name = "three-static"', 'name = "three-static-barrel"')
        + f"\n[camera]\ndistortion = {list(BARREL)}\n"
    )
    assert load_scenario(path).intrinsics.distortion == BARREL
    s = run_loop(
        RunOptions(
            scenario=str(path),
            controller="hierarchical",
            perception="rendered",
            clock="lockstep",
            summary=str(tmp_path / "summary.json"),
            log_dir=str(tmp_path / "logs"),
            progress=False,
        )
    )
    dropouts = [e for e in s["events"] if e["event"] == "dropout"]
    assert s["ended_by"] == "finished" and s["counts"]["dropouts"] == 0, (s["ended_by"], dropouts)
    for occ, d in s["min_distance_px"].items():
        assert d >= s["d_min_px"] - 1.0, f"occluder {occ}: {s['min_distance_px']}"
    assert s["target_detected_fraction"] >= 0.99, s["target_detected_fraction"]
    assert s["final_feature_error_px"] <= 5.0, s["final_feature_error_px"]
