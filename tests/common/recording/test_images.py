"""Images in recordings: the edge's JPEG frames (``--publish-images``) recorded by ``sightline record``
as ``foxglove.CompressedImage`` with the detections as ``foxglove.ImageAnnotations``, read back from
the MCAP, and ``sightline report`` drawing its video from the recorded frames."""

from __future__ import annotations

import base64
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader

from common.recording.report import make_report
from common.wire.session import free_tcp_port
from tests.perception_edge.test_sources import _scenario_frames

ROOT = Path(__file__).resolve().parents[3]
ENV = dict(os.environ, PYTHONPATH=str(ROOT))
N = 12


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A video through ``sightline perception --publish-images`` into ``sightline record``: (the camera's
    frames, the bag, {capture [ns]: image message}, {capture [ns]: annotations message})."""
    tmp_path = tmp_path_factory.mktemp("images")
    _sc, images, _truth = _scenario_frames("three-static", N)
    video = tmp_path / "cam.mp4"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (1280, 720), False)
    for img in images:
        w.write(img)
    w.release()
    port, bag = free_tcp_port(), tmp_path / "run.mcap"
    zenoh_args = ["-m", "peer", "--robot-id", "img"]
    rec = subprocess.Popen(
        [sys.executable, "-m", "common.app.cli", "record", "-o", str(bag), "--scenario", "three-static",
         "--flush-interval", "0.2", "-l", f"tcp/127.0.0.1:{port}", *zenoh_args],
        cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert rec.stdout.readline().startswith("recording"), rec.stderr.read()
        edge = subprocess.run(
            [sys.executable, "-m", "common.app.cli", "perception", "--source", f"video:{video}", "--scenario",
             "three-static", "--publish-images", "--image-scale", "0.5", "-e", f"tcp/127.0.0.1:{port}", *zenoh_args],
            cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert edge.returncode == 0, edge.stderr
    finally:
        rec.send_signal(signal.SIGINT)
        rec.communicate(timeout=20)
    assert rec.returncode == 0
    frames, notes = _read_images(bag)
    return images, bag, frames, notes


def _read_images(bag: Path) -> tuple[dict, dict]:
    """{capture [ns]: message} of /camera/image and /camera/annotations; checks schemas and stamps."""
    with open(bag, "rb") as f:
        reader = make_reader(f)
        schemas = {s.name for s in reader.get_summary().schemas.values()}
        assert {"foxglove.CompressedImage", "foxglove.ImageAnnotations"} <= schemas
        frames, notes = {}, {}
        for schema, channel, message in reader.iter_messages(topics=["/camera/image", "/camera/annotations"]):
            assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
            obj = json.loads(message.data)
            t = message.publish_time  # the capture time (the features' attachment, the image's stamp_ns)
            image = channel.topic == "/camera/image"
            stamps = [obj["timestamp"]] if image else [p["timestamp"] for p in obj["points"]]
            assert all(ts["sec"] * 1_000_000_000 + ts["nsec"] == t for ts in stamps)
            (frames if image else notes)[t] = obj
    return frames, notes


def _jpeg(msg: dict) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(base64.b64decode(msg["data"]), np.uint8), cv2.IMREAD_GRAYSCALE)


def test_recorded_images_are_the_camera_frames_downscaled(recorded):
    images, _bag, frames, _notes = recorded
    assert len(frames) == N
    first = frames[min(frames)]
    assert first["format"] == "jpeg" and first["frame_id"] == "camera"
    jpeg = _jpeg(first)
    assert jpeg.shape == (360, 640)
    # the recorded frame is the camera's (the video frame the edge read), downscaled
    ref = cv2.resize(images[0], (640, 360), interpolation=cv2.INTER_AREA)
    assert np.corrcoef(jpeg.ravel(), ref.ravel())[0, 1] > 0.95


def test_recorded_annotations_land_on_the_tags(recorded):
    _images, _bag, frames, notes = recorded
    # annotations paired with the images by capture time: 3 quads (target + 2 visible occluders), their zones, ids
    assert len(notes) >= N - 1 and set(notes) <= set(frames)
    t = max(notes)
    ann = notes[t]
    loops = ann["points"]
    assert all(p["type"] == 2 for p in loops) and len(ann["texts"]) >= 2
    quads = [p for p in loops if len(p["points"]) == 4]
    zones = [p for p in loops if len(p["points"]) > 4]
    assert len(zones) == len(quads) - 1  # every occluder, not the target
    # a quad's points land on the tag in the JPEG's pixels: just inside each corner is the black border
    # (one cell of eight), just outside the white quiet zone
    img = _jpeg(frames[t])
    for q in quads:
        pts = np.array([[p["x"], p["y"]] for p in q["points"]]) - 0.5  # Foxglove's origin: the pixel's corner
        centre = pts.mean(axis=0)
        inside = [img[int(round(y)), int(round(x))] for x, y in pts + 0.06 * (centre - pts)]
        outside = [img[int(round(y)), int(round(x))] for x, y in pts - 0.06 * (centre - pts)]
        assert max(inside) < 90 < 160 < min(outside), (inside, outside)


def test_the_report_video_is_drawn_on_the_recorded_frames(recorded, tmp_path):
    images, bag, _frames, _notes = recorded
    out = make_report(bag, tmp_path / "report")
    assert out["video_source"] == "recorded images"
    cap = cv2.VideoCapture(out["video"])
    ok, frame0 = cap.read()
    cap.release()
    assert ok
    grey = cv2.cvtColor(frame0, cv2.COLOR_BGR2GRAY)
    ref = cv2.resize(images[0], (grey.shape[1], grey.shape[0]), interpolation=cv2.INTER_AREA)
    assert np.corrcoef(grey.ravel(), ref.ravel())[0, 1] > 0.8  # the camera's frame under the overlay


def test_annotations_follow_the_lens_and_the_scale():
    """Ideal-pixel corners are drawn where the distorted, downscaled JPEG shows them."""
    from common.camera import CameraIntrinsics
    from common.recording.foxglove_image import ImageViews
    from common.wire.features import TagRecord, encode_attachment, encode_frame
    from perception_edge.images import ImageOptions, encode_image

    cam = CameraIntrinsics(distortion=(-0.05, 0.0, 0.0, 0.0, 0.0))
    views = ImageViews(d_min_px=20.0)
    quad = np.array([[100.0, 80.0], [180.0, 82.0], [178.0, 160.0], [98.0, 158.0]])
    rec = TagRecord.from_arrays(1, 5, quad, np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 0.0, 1.0]))
    payload, att = encode_frame([rec]), encode_attachment(0, 5)
    assert (
        views.derive("sightline/x/perception/features", payload, att) == []
    )  # no image yet: pixel space unknown
    msg = encode_image(np.zeros((720, 1280), np.uint8), 5, 0, cam, ImageOptions(scale=0.25))
    [(topic, schema, _)] = views.derive("sightline/x/perception/image", msg, None)
    assert topic == "/camera/image" and schema["title"] == "foxglove.CompressedImage"
    [(_, schema, ann)] = views.derive("sightline/x/perception/features", payload, att)
    assert schema["title"] == "foxglove.ImageAnnotations"
    outline, zone = ann["points"]
    got = np.array([[p["x"], p["y"]] for p in outline["points"]])[::8]  # the 4 corners (8 samples per edge)
    assert np.allclose(got, (cam.distort_pixels(quad) + 0.5) * 0.25, atol=1e-9)
    zpts = cam.undistort_pixels(np.array([[p["x"], p["y"]] for p in zone["points"]]) / 0.25 - 0.5)
    # back in ideal pixels, the zone is the quad grown by d_min = 20 px (16-gon: within cos(pi/16))
    assert 20.0 * np.cos(np.pi / 16) - 1e-6 <= quad[:, 0].min() - zpts[:, 0].min() <= 20.0 + 1e-6
    assert 20.0 * np.cos(np.pi / 16) - 1e-6 <= zpts[:, 1].max() - quad[:, 1].max() <= 20.0 + 1e-6
