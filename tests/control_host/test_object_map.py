"""Object permanence (control_host/object_map.py, camera_pose.py): re-projection of unseen tags, reasons,
the forget rule, and the pose track."""

from __future__ import annotations

import numpy as np

from common.camera import CameraIntrinsics
from common.geometry import polygon_distance
from common.scenario import ObjectMapSpec
from common.tags import matrix_to_quat
from control_host.camera_pose import CameraPose, CameraPoseTrack, advance
from control_host.object_map import ObjectMap, widen

INTR = CameraIntrinsics()
FPS = 30.0
# camera looking along world +x (image right = world -y, image down = world -z), as in the scenarios
R0 = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def tag_world(center, size=0.07) -> np.ndarray:
    """(4,3) corners TL TR BR BL of a tag facing the camera (normal -x) [m]."""
    h = size / 2
    c = np.asarray(center, dtype=float)
    return c + np.array([[0, h, h], [0, -h, h], [0, -h, -h], [0, h, -h]])


def observe(pose: CameraPose, world: np.ndarray, rng, pixel_noise=0.5, depth_noise=0.005) -> np.ndarray:
    """Noisy eta_bar (4,3) of world corners seen from pose (depths coherent as from one PnP pose)."""
    cam = pose.to_camera(world)
    uv = INTR.project(cam) + rng.normal(0.0, pixel_noise, (4, 2))
    z = cam[:, 2] * (1.0 + rng.normal(0.0, depth_noise / cam[:, 2].mean()))
    return np.column_stack((uv, z))


CAMERA_SPEED = np.array([0.0, -0.02, 0.0])  # [m/s, world]


def pose_at(t: float) -> CameraPose:
    """Camera translating at CAMERA_SPEED from (0.45, 0.08, 0.5) [m] and yawing at 0.02 rad/s."""
    yaw = 0.02 * t
    Rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    return CameraPose(Rz @ R0, np.array([0.45, 0.08, 0.5]) + CAMERA_SPEED * t, int(t * 1e9), int(t * 1e9))


def test_a_static_occluder_unseen_5s_while_the_camera_moves_10cm_reprojects_within_2px():
    rng = np.random.default_rng(3)
    occ = tag_world([0.95, -0.02, 0.55])
    m = ObjectMap(INTR, ObjectMapSpec(), pixel_noise=0.5, depth_noise=0.01)
    for k in range(30):  # seen for 1 s
        t = k / FPS
        m.observe(1, observe(pose_at(t), occ, rng), pose_at(t), t)
    for k in range(30, 30 + 150):  # unseen for 5 s; camera moves 0.02 m/s * 5 s = 10 cm
        t = k / FPS
        pred = m.predict({}, pose_at(t), t)[1]
    last_seen = 29 / FPS
    travel = np.linalg.norm(pose_at(t).p_wc - pose_at(last_seen).p_wc)
    assert abs(travel - 0.10) < 1e-9
    truth = INTR.project(pose_at(t).to_camera(occ))
    moved = np.abs(truth - INTR.project(pose_at(last_seen).to_camera(occ))).max()
    assert moved > 80.0  # the image really moved (by parallax and yaw)
    assert not pred.moving and pred.inflation_px == 0.0
    assert np.abs(pred.eta_bar[:, :2] - truth).max() < 2.0
    assert pred.reason == "missed" and abs(pred.age_s - 5.0) < 1e-9


def test_a_moving_occluders_widened_polygon_contains_its_true_image_for_over_1s():
    rng = np.random.default_rng(5)
    v = np.array([0.0, -0.03, 0.0])  # [m/s] like the dragged occluder
    m = ObjectMap(INTR, ObjectMapSpec(), pixel_noise=0.5, depth_noise=0.01)
    for k in range(60):  # seen for 2 s
        t = k / FPS
        m.observe(1, observe(pose_at(t), tag_world([0.9, 0.2, 0.55]) + v * t, rng), pose_at(t), t)
    contained = 0.0
    for k in range(60, 60 + 90):  # unseen for 3 s
        t = k / FPS
        pred = m.predict({}, pose_at(t), t)[1]
        assert pred.moving
        truth = INTR.project(pose_at(t).to_camera(tag_world([0.9, 0.2, 0.55]) + v * t))
        inside = all(_inside(p, pred.eta_bar[:, :2]) for p in truth)
        if not inside:
            break
        contained = t - 2.0
    assert contained >= 1.0, f"true image left the predicted polygon after {contained:.2f} s"
    assert pred.inflation_px > 0.0


def _inside(p, poly) -> bool:
    return polygon_distance(p[None, :], poly) == 0.0


def test_reasons_and_the_forget_rule():
    spec = ObjectMapSpec(forget_after_frames=5)
    m = ObjectMap(INTR, spec, pixel_noise=0.5, depth_noise=0.01)
    rng = np.random.default_rng(0)
    pose = pose_at(0.0)
    near = tag_world([0.90, -0.01, 0.57])  # 0.45 m from the camera
    far = tag_world([1.05, -0.05, 0.56], 0.08)  # 0.60 m, partly behind `near` in the image
    gone = tag_world([1.0, 0.05, 0.45])
    for k in range(10):
        t = k / FPS
        for j, w in ((1, near), (2, far), (3, gone)):
            m.observe(j, observe(pose, w, rng), pose, t)
    seen = {1: observe(pose, near, rng)}
    for k in range(10, 30):
        t = k / FPS
        pred = m.predict(seen, pose, t)
        assert pred[2].reason == "covered_by:1"
        assert pred[3].reason == "missed"
        if k - 10 + 1 < 5:
            assert m.expired(3, t) is None
    assert m.expired(3, t) == "missed"  # in view, uncovered, undetected for 5 frames: gone
    assert m.expired(2, t) is None  # covered: kept however long
    # out of view: the camera turns away; kept
    turned = CameraPose(R0 @ np.array([[0, 0, -1.0], [0, 1, 0], [1.0, 0, 0]]), pose.p_wc, 0, 0)
    assert all(p.reason == "out_of_view" for p in m.predict({}, turned, 2.0).values())
    m.forget(3, t, "missed")
    assert m.ids() == [1, 2] and m.forgotten[-1][1:] == (3, "missed")


def test_widen_pushes_every_edge_out_by_r():
    sq = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    for poly in (sq, sq[::-1]):  # both windings
        out = widen(poly, 2.0)
        assert np.allclose(np.sort(out[:, 0]), [-2, -2, 12, 12]) and np.allclose(
            np.sort(out[:, 1]), [-2, -2, 12, 12]
        )


def test_pose_track_uses_the_latest_state_at_or_before_the_capture_and_extrapolates():
    track = CameraPoseTrack()
    twist = [0.1, 0.0, 0.0, 0.0, 0.0, 0.2]
    for k in range(5):
        msg = {"stamp_ns": k * 10_000_000, "camera": {"p": [0.0, 0.0, float(k)], "q": [0, 0, 0, 1.0]}}
        msg["camera_twist"] = twist
        assert track.add_state(msg)
    assert not track.add_state({"stamp_ns": 1, "camera": {"p": [np.nan, 0, 0], "q": [0, 0, 0, 1]}})
    assert not track.add_state({"stamp_ns": 1})
    assert track.rejected == 2
    assert track.at(-1) is None
    p = track.at(33_000_000)
    assert p.source_ns == 30_000_000
    R, pos = advance(np.eye(3), np.array([0.0, 0.0, 3.0]), twist, 0.003)
    np.testing.assert_allclose(p.p_wc, pos)
    np.testing.assert_allclose(p.R_wc, R)
    assert track.at(33_000_000, source_ns=10_000_000).source_ns == 10_000_000
    assert track.at(33_000_000, source_ns=11).__class__ is type(None)
    assert track.at(40_000_000 + 200_000_000) is None  # too old to extrapolate
    assert track.wait_for(45_000_000, 0.01) and not track.wait_for(60_000_000, 0.01)
    assert np.allclose(matrix_to_quat(np.eye(3)), [0, 0, 0, 1])


def test_an_off_axis_static_tag_under_1pc_depth_noise_is_not_read_as_moving():
    """The rig's depth noise scales a tag's PnP translation: the error runs along the ray, so sideways too
    for an off-axis tag (leave-reenter's tag 2, ~30 deg off-axis, 0.6 m deep, seen for half a second
    while the camera pans at 0.1 m/s and 0.1 rad/s before it leaves the view). With that noise modelled
    along the optical axis 47 of these 200 runs called the static tag moving (it is then dropped after
    moving_keep_s out of view, and propagated meanwhile)."""
    occ = tag_world([1.05, -0.25, 0.50], 0.08)
    moving = 0
    for seed in range(200):
        rng = np.random.default_rng(seed)
        m = ObjectMap(INTR, ObjectMapSpec(), pixel_noise=0.5, depth_noise=0.01)
        for k in range(15):
            pose = pose_at(5.0 * k / FPS)  # 5x pose_at's speed
            m.observe(2, observe(pose, occ, rng, depth_noise=0.006), pose, k / FPS)
        moving += m.predict({}, pose, 15 / FPS)[2].moving
    assert moving <= 2, moving  # <= 1 % (a 3-sigma test)


def test_a_tag_predicted_within_its_quiet_zone_of_the_border_is_out_of_view_not_missed():
    """A detector needs the tag's white border in the image, and a re-projection under calibration error
    is off by pixels: a tag predicted just inside the border does not count toward forgetting it."""
    pose = CameraPose(pose_at(0.0).R_wc, pose_at(0.0).p_wc, 0, 0)
    depth, size = 0.55, 0.07
    quiet_px = size / 8 * INTR.fx / depth
    m = ObjectMap(INTR, ObjectMapSpec(), pixel_noise=0.5, depth_noise=0.01)
    rng = np.random.default_rng(1)
    for tag_id, inside_px in ((1, 0.5), (2, quiet_px + 5.0)):
        # image left = world +y: the left edge (y = c + size/2) projects inside_px right of u = 0
        x_cam = (inside_px - INTR.cx) * depth / INTR.fx
        tag = tag_world([0.45 + depth, 0.08 - x_cam - size / 2, 0.65 - 0.1 * tag_id], size)
        assert abs(INTR.project(pose.to_camera(tag))[:, 0].min() - inside_px) < 1e-6
        m.observe(tag_id, observe(pose, tag, rng, pixel_noise=0.0, depth_noise=0.0), pose, 0.0)
    pred = m.predict({}, pose, 1 / FPS)
    assert pred[1].reason == "out_of_view"
    assert pred[2].reason == "missed"
