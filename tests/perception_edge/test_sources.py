"""Camera sources of the edge: a project-rendered video (lossy codec) through ``sightline perception
--source video:FILE`` as a real process over Zenoh, stills through ``images:GLOB``, and the one-line
errors of missing hardware."""

from __future__ import annotations

import os
import queue
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import zenoh

from common.scenario import load_scenario
from common.wire.features import decode_attachment, decode_frame
from common.wire.keys import Keys
from common.wire.session import build_config, free_tcp_port
from perception_edge.render import TagRenderer
from perception_edge.sources import ImagesSource, SourceError, parse_source
from perception_edge.world import parse_world
from robot_sim.sim import Simulation

ROOT = Path(__file__).resolve().parents[2]
ENV = dict(os.environ, PYTHONPATH=str(ROOT), MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
N_FRAMES = 24


def _scenario_frames(name: str, n: int):
    """n camera frames of a scenario with the arm moving (a constant twist), and their true corners."""
    sc = load_scenario(name)
    sim = Simulation(sc)
    renderer = TagRenderer(sc.perception, seed=3)
    images, truth = [], []
    for _ in range(n):
        sim.set_command([0.03, -0.02, 0.02, 0.0, 0.05, 0.02])
        world = sim.world_message()
        uv, z, _ = sim.image_truth()
        images.append(renderer.render(parse_world(world)))
        truth.append({tag_id: uv[i] for i, tag_id in enumerate(sim.world.ids) if np.all(z[i] > 0)})
        sim.camera_period_step()
    return sc, images, truth


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    sc, images, truth = _scenario_frames("three-static", N_FRAMES)
    path = tmp_path_factory.mktemp("video") / "three-static.mp4"
    writer = cv2.VideoWriter(
        str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (sc.camera.width, sc.camera.height), False
    )
    assert writer.isOpened()
    for img in images:
        writer.write(img)
    writer.release()
    return path, images, truth


def _run_edge(source: str, extra=(), timeout=60.0):
    """Run the edge on a file source until it exits; returns ({seq: records}, process result)."""
    keys = Keys("src")
    port = free_tcp_port()
    cmd = [sys.executable, "-m", "common.app.cli", "perception", "--source", source, *extra]
    cmd += ["-m", "peer", "-l", f"tcp/127.0.0.1:{port}", "--robot-id", keys.robot_id]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    frames: queue.Queue = queue.Queue()
    session = zenoh.open(build_config("peer", connect=[f"tcp/127.0.0.1:{port}"]))
    try:
        session.declare_subscriber(
            keys.perception_features, lambda s: frames.put((s.payload.to_bytes(), s.attachment.to_bytes()))
        )
        out, err = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
        session.close()
    got = {}
    while not frames.empty():
        payload, att = frames.get()
        seq, capture = decode_attachment(att)
        got[seq] = (capture, decode_frame(payload))
    return got, proc.returncode, err


def test_video_file_features_within_1px_of_truth(video):
    path, images, truth = video
    # the codec is lossy: the decoded frames differ from the rendered ones
    cap = cv2.VideoCapture(str(path))
    ok, first = cap.read()
    cap.release()
    assert ok and np.abs(first[:, :, 0].astype(int) - images[0]).max() > 5
    got, code, err = _run_edge(f"video:{path}", ["--scenario", "three-static"])
    assert code == 0, err[-2000:]
    assert sorted(got) == list(range(N_FRAMES)), f"missing frames: {set(range(N_FRAMES)) - set(got)}"
    errors, captures = [], []
    for seq, (capture, records) in got.items():
        ids = {r.tag_id for r in records}
        assert 0 in ids, f"target not detected in frame {seq}"
        captures.append(capture)
        for r in records:
            errors.append(np.abs(r.corners_array - truth[seq][r.tag_id]).max())
    assert max(errors) < 1.0, f"worst corner error {max(errors):.3f} px"
    # capture times: the file's own time (30 Hz) on the wall clock
    steps = np.diff(sorted(captures)) * 1e-9
    assert np.allclose(steps, 1 / 30, atol=1e-4)


def test_images_source_reads_stills_in_order(tmp_path):
    for k in range(3):
        cv2.imwrite(str(tmp_path / f"f{k:02d}.png"), np.full((48, 64), 40 * k, np.uint8))
    src = ImagesSource(str(tmp_path / "*.png"), rate_hz=100.0, pace=False)
    frames = [src.read() for _ in range(4)]
    assert frames[3] is None
    assert [int(f.image[0, 0]) for f in frames[:3]] == [0, 40, 80] and [f.seq for f in frames[:3]] == [
        0,
        1,
        2,
    ]
    assert frames[0].capture_ns <= frames[1].capture_ns <= frames[2].capture_ns
    with pytest.raises(SourceError, match="no file matches"):
        ImagesSource(str(tmp_path / "*.jpg"))
    with pytest.raises(SourceError, match="unknown kind"):
        parse_source("webcam:0")


def _one_line_error(args) -> str:
    res = subprocess.run(
        [sys.executable, "-m", "common.app.cli", *args],
        cwd=ROOT,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=60,
    )
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.returncode == 2, res.stderr
    assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    return lines[0]


def test_realsense_without_camera_is_one_clear_line():
    line = _one_line_error(["perception", "--source", "realsense"])
    assert "realsense" in line.lower() and ("pyrealsense2" in line or "no RealSense device" in line)


def test_video_source_errors_are_one_line(tmp_path):
    assert "cannot open the video" in _one_line_error(
        ["perception", "--source", f"video:{tmp_path}/none.mp4"]
    )
    assert "no such device" in _one_line_error(
        ["perception", "--source", "uvc:/dev/video-none", "--scenario", "one-static"]
    )
    # a calibration file that does not fit the frames, and one that is broken
    from common.camera import CameraIntrinsics
    from common.camera_info import save_camera_info

    cv2.imwrite(str(tmp_path / "still.png"), np.zeros((48, 64), np.uint8))
    info = save_camera_info(tmp_path / "cam.yaml", CameraIntrinsics(500, 500, 320, 240, 640, 480))
    line = _one_line_error(
        ["perception", "--source", f"images:{tmp_path}/still.png", "--camera-info", str(info)]
    )
    assert "64x48" in line and "640x480" in line
    (tmp_path / "bad.yaml").write_text("image_width: 640\n")
    assert "camera file" in _one_line_error(["perception", "--camera-info", str(tmp_path / "bad.yaml")])
    # a camera source without a camera model
    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((8, 8), np.uint8))
    assert "--camera-info" in _one_line_error(["perception", "--source", f"images:{tmp_path}/*.png"])


def test_a_source_must_implement_read():
    from perception_edge.sources import FrameSource

    class NoRead(FrameSource):
        pass

    with pytest.raises(TypeError, match="read"):
        NoRead()
