"""perception_edge/command.py: ``sightline perception``'s flags route -m/--mode by value, the camera model
comes from the right place, and a bad combination is refused before anything opens."""

from __future__ import annotations

import argparse

import pytest

from common.scenario import load_scenario
from perception_edge import command
from perception_edge.sources import SourceError, open_source

SCENARIO = load_scenario("one-static")
CAMERA_INFO = """image_width: 64
image_height: 48
camera_matrix:
  rows: 3
  cols: 3
  data: [500.0, 0.0, 32.0, 0.0, 500.0, 24.0, 0.0, 0.0, 1.0]
distortion_coefficients:
  rows: 1
  cols: 5
  data: [0.0, 0.0, 0.0, 0.0, 0.0]
"""


def _parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    command.add_arguments(parser)
    return parser.parse_args(list(argv))


def test_mode_goes_to_the_edge_or_the_zenoh_session_by_value():
    args = _parse("--mode", "synthetic")
    assert args.pipeline == "synthetic"
    args = _parse("-m", "client")
    assert args.mode == "client" and args.pipeline == "rendered"
    with pytest.raises(SystemExit):
        _parse("--mode", "stereo")


def test_camera_model_precedence(tmp_path):
    import cv2
    import numpy as np

    for k in range(2):
        cv2.imwrite(str(tmp_path / f"f{k}.png"), np.zeros((48, 64, 3), np.uint8))
    spec = f"images:{tmp_path}/*.png"
    source = open_source(spec, None, 30.0, False)  # a still-image source knows no camera model
    try:
        assert source.camera is None
        assert command.camera_model(_parse(), None, None) is None  # render: each world message has it
        assert command.camera_model(_parse("--source", spec), SCENARIO, source) == SCENARIO.intrinsics
        with pytest.raises(SourceError, match="needs a camera model"):
            command.camera_model(_parse("--source", spec), None, source)
        info = tmp_path / "cam.yaml"
        info.write_text(CAMERA_INFO)
        from_file = command.camera_model(_parse("--camera-info", str(info)), SCENARIO, source)
        assert (from_file.fx, from_file.width) == (500.0, 64)
    finally:
        source.close()


def test_a_camera_source_needs_the_detecting_edge():
    args = _parse("--source", "images:x/*.png", "--pipeline", "synthetic")
    with pytest.raises(SourceError, match="rendered"):
        command.run(args)
