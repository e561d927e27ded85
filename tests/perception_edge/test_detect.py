"""perception_edge render -> detect -> PnP on real rendered tag36h11 images, against ground truth."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from common.camera import CameraIntrinsics
from common.scenario import PerceptionSpec
from common.wire.features import corner_depths, decode_frame, encode_frame
from perception_edge.bench import bench_realistic
from perception_edge.detect import TagDetector
from perception_edge.pipeline import EdgePipeline
from perception_edge.refine import refine_corners
from perception_edge.render import TagRenderer
from perception_edge.scene import PlacedTag, facing_rotation, four_tag_scene, world_message
from perception_edge.synthetic import synthetic_records, tag_visibility
from perception_edge.world import WorldView, camera_tag, parse_world

SPEC = PerceptionSpec()  # sensor noise 2 grey levels, no blur, exposure 1
DEG = np.pi / 180
POSES = [  # (tilt about tag x, tilt about tag y, roll) [rad]
    (0, 0, 0),
    (30 * DEG, 0, 0.4),
    (0, 45 * DEG, 0),
    (60 * DEG, 0, 0),
    (0, 60 * DEG, 0.4),
    (40 * DEG, -40 * DEG, 0.2),
]
DISTANCES = (0.3, 0.5, 1.0, 1.5, 2.0)  # [m]


@pytest.fixture(scope="module")
def renderer():
    return TagRenderer(SPEC, seed=3)


def _view(tags):
    return parse_world(world_message(tags))


def _truth(view):
    return {v.tag.tag_id: v.corners_px for v in tag_visibility(view)}


@pytest.mark.parametrize("strategy", ["full", "tracked"])
def test_corner_accuracy_over_distance_and_angle(renderer, strategy):
    errors, missed = [], []
    for d in DISTANCES:
        for ax, ay, roll in POSES:
            view = _view([PlacedTag(0, 0.1, (0.03, -0.02, d), facing_rotation(ax, ay, roll))])
            det = TagDetector({0: 0.1}, strategy=strategy)
            frames = 1 if strategy == "full" else 3  # tracked: frames 2 and 3 search only the ROI
            for _ in range(frames):
                dets = det.detect(renderer.render(view), view.intrinsics)
            if [x.tag_id for x in dets] != [0]:
                missed.append((d, ax, ay))
                continue
            errors += list(np.linalg.norm(dets[0].corners - _truth(view)[0], axis=1))
    errors = np.array(errors)
    assert not missed
    assert errors.max() <= 0.5, errors.max()
    assert np.median(errors) <= 0.2, np.median(errors)


@pytest.mark.parametrize(("ax", "ay"), [(0, 0), (45 * DEG, 0), (0, 60 * DEG)])
def test_pnp_depth_within_one_percent_at_one_metre(renderer, ax, ay):
    view = _view([PlacedTag(0, 0.1, (0.05, 0.03, 1.0), facing_rotation(ax, ay, 0.3))])
    (det,) = TagDetector({0: 0.1}).detect(renderer.render(view), view.intrinsics)
    true_tag = view.tags[0]
    assert det.position[2] == pytest.approx(true_tag.position[2], rel=0.01)
    assert np.linalg.norm(det.position - true_tag.position) < 0.01 * 1.0
    assert np.allclose(det.corner_depths, true_tag.corners[:, 2], rtol=0.01)
    # through the wire: corner depths from the record's pose agree too
    (rec,) = decode_frame(encode_frame([det.to_record(5)]))
    assert np.allclose(corner_depths(rec, 0.1), true_tag.corners[:, 2], rtol=0.01)
    assert det.reprojection_px < 0.5


def _occlusion_scene(occluder_x: float, occluder_z: float = 0.7):
    # target at 1 m; occluder's printed half width at 0.7 m = 81 px, target's half width 45.5 px
    return world_message([PlacedTag(0, 0.1, (0, 0, 1.0)), PlacedTag(1, 0.1, (occluder_x, 0, occluder_z))])


@pytest.mark.parametrize(
    ("occluder_x", "reported"), [(0.25, True), (0.15, True), (0.07, False), (0.0, False)]
)
def test_covered_target_is_not_reported_rendered_and_synthetic(renderer, occluder_x, reported):
    world = _occlusion_scene(occluder_x)
    covered = tag_visibility(parse_world(world))[0].covered
    assert (covered == 0.0) == reported  # the cases: uncovered, or covered >= 39 %
    for mode in ("rendered", "synthetic"):
        pipe = EdgePipeline(mode, SPEC, {0: 0.1, 1: 0.1})
        ids = [r.tag_id for r in pipe.process(world).records]
        assert (0 in ids) == reported, (mode, occluder_x, covered)
        assert 1 in ids  # the occluder itself is in plain view


def test_nearer_tag_hides_the_farther_one(renderer):
    # same layout with the depths swapped: now tag 1 is behind tag 0 and is the hidden one
    world = _occlusion_scene(0.06, occluder_z=1.3)
    view = parse_world(world)
    ids = [d.tag_id for d in TagDetector({0: 0.1, 1: 0.1}).detect(renderer.render(view), view.intrinsics)]
    assert ids == [0]
    assert [r.tag_id for r in synthetic_records(world, SPEC)] == [0]


def test_partly_outside_image_not_reported_inside_near_border_is(renderer):
    intr = CameraIntrinsics()
    z = 1.0
    half = 0.05 * intr.fx / z  # 45.5 px
    # 3/4 in the image at the right border, then fully inside 6 px from the left border
    cut = _view([PlacedTag(0, 0.1, ((intr.width - intr.cx - half / 2) * z / intr.fx, 0, z))])
    assert TagDetector({0: 0.1}).detect(renderer.render(cut), intr) == []
    assert synthetic_records(cut) == []
    inside = _view([PlacedTag(0, 0.1, ((6 + half - intr.cx) * z / intr.fx, 0, z))])
    (det,) = TagDetector({0: 0.1}).detect(renderer.render(inside), intr)
    assert np.abs(det.corners - _truth(inside)[0]).max() < 0.5


def test_unknown_ids_are_filtered(renderer):
    view = _view([PlacedTag(0, 0.1, (-0.15, 0, 1.0)), PlacedTag(42, 0.1, (0.15, 0, 1.0))])
    det = TagDetector({0: 0.1})
    assert [d.tag_id for d in det.detect(renderer.render(view), view.intrinsics)] == [0]
    assert det.stats.unknown_ids == 1
    # without a known set every decoded id is reported (sizes given per call)
    anyid = TagDetector(None).detect(renderer.render(view), view.intrinsics, {0: 0.1, 42: 0.1})
    assert [d.tag_id for d in anyid] == [0, 42]


def test_tracking_follows_motion_and_finds_a_new_tag(renderer):
    det = TagDetector({0: 0.1, 1: 0.1, 2: 0.1, 3: 0.1}, full_every=5)
    intr = CameraIntrinsics()
    for k in range(12):
        world = four_tag_scene(intr, phase=0.3 * k)  # ~6 px of motion per frame
        if k < 4:
            del world["tags"]["3"]  # tag 3 appears at frame 4
        view = parse_world(world)
        dets = det.detect(renderer.render(view), intr)
        truth = _truth(view)
        for d in dets:
            assert np.abs(d.corners - truth[d.tag_id]).max() < 0.5
        ids = [d.tag_id for d in dets]
        assert ids[:3] == [0, 1, 2]
        if k >= 4 + 5:  # found by the next whole-image search
            assert ids == [0, 1, 2, 3]
    # one whole-image search (frame 0); tag 3 was found by a periodic search for new tags
    assert det.stats.roi_searches > 0 and det.stats.full_searches == 1 and det.stats.new_tag_searches >= 1


def test_small_new_tag_is_found_by_the_banded_search(renderer):
    from perception_edge.apriltag import AprilTag3
    from perception_edge.detect import BANDS

    intr = CameraIntrinsics()
    det = TagDetector({0: 0.1, 5: 0.012}, full_every=2)
    big = PlacedTag(0, 0.1, (-0.2, 0.0, 0.8))
    # 11 px, low in the image: found at full resolution, not at half (checked below)
    small = PlacedTag(5, 0.012, (0.25, 0.25, 1.0))
    both = renderer.render(_view([big, small]))
    assert [i for i, _q in AprilTag3(quad_decimate=2.0).detect_quads(both)] == [0]
    det.detect(renderer.render(_view([big])), intr)  # frame 0: whole image, tag 0 tracked from now on
    seen = []
    for _ in range(4 * BANDS + 1):  # one band every second periodic search
        view = _view([big, small])
        dets = det.detect(renderer.render(view), intr)
        seen.append(5 in [d.tag_id for d in dets])
    assert seen[-1] and sum(seen) >= 2  # found within 2 x BANDS periodic searches, then tracked
    assert det.stats.full_searches == 1  # by the periodic half-resolution + band search, not a whole one
    d5 = next(d for d in dets if d.tag_id == 5)
    assert np.abs(d5.corners - _truth(view)[5]).max() < 0.5


def test_renderer_sensor_model():
    view = parse_world(world_message([]))  # background only
    clean = TagRenderer(PerceptionSpec(image_noise=0.0)).render(view).astype(float)
    noisy = TagRenderer(PerceptionSpec(image_noise=3.0)).render(view).astype(float)
    assert np.std(noisy - clean) == pytest.approx(3.0, rel=0.1)
    bright = TagRenderer(PerceptionSpec(image_noise=0.0, exposure=1.3)).render(view).astype(float)
    assert np.mean(bright) == pytest.approx(min(255, 1.3 * np.mean(clean)), rel=0.03)
    blurred = TagRenderer(PerceptionSpec(image_noise=0.0, blur_px=2.0)).render(view).astype(float)
    assert np.abs(np.diff(blurred, axis=1)).mean() < 0.8 * np.abs(np.diff(clean, axis=1)).mean()


def test_rendered_pattern_is_the_real_tag36h11(renderer):
    # decode with a plain ArUco detector, independent of TagDetector
    view = _view([PlacedTag(17, 0.1, (0, 0, 0.8))])
    aruco = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11))
    _, ids, _ = aruco.detectMarkers(renderer.render(view))
    assert ids is not None and ids.ravel().tolist() == [17]


def test_refine_recovers_from_a_coarse_quad(renderer):
    view = _view([PlacedTag(0, 0.1, (0, 0, 0.8), facing_rotation(0.3, 0.2, 0.1))])
    truth = _truth(view)[0]
    img = renderer.render(view)
    rng = np.random.default_rng(0)
    coarse = truth + rng.uniform(-2.5, 2.5, size=(4, 2))
    refined, ok = refine_corners(img, coarse)
    assert ok and np.abs(refined - truth).max() < 0.3
    _, ok = refine_corners(np.full_like(img, 128), coarse)  # no edges: keeps the coarse quad
    assert not ok


def test_blur_and_noise_degrade_gracefully():
    renderer = TagRenderer(PerceptionSpec(image_noise=4.0, blur_px=1.0, exposure=0.8), seed=5)
    errors = []
    for d in (0.5, 1.0, 2.0):
        for ax, ay, roll in POSES[::2]:
            view = _view([PlacedTag(0, 0.1, (0.03, -0.02, d), facing_rotation(ax, ay, roll))])
            (det,) = TagDetector({0: 0.1}).detect(renderer.render(view), view.intrinsics)
            assert det.refined
            errors += list(np.linalg.norm(det.corners - _truth(view)[0], axis=1))
    assert np.median(errors) <= 0.2 and max(errors) <= 1.0


def test_target_reemerging_from_occlusion_is_found_at_once(renderer):
    det = TagDetector({0: 0.1, 1: 0.1}, full_every=1000)  # no periodic whole-image search
    path = [0.25, 0.20, 0.10, 0.05, 0.0, 0.0, 0.05, 0.10, 0.15, 0.20]  # occluder x [m]: over and back
    seen = []
    for x in path:
        view = parse_world(_occlusion_scene(x))
        seen.append(0 in [d.tag_id for d in det.detect(renderer.render(view), view.intrinsics)])
        covered = tag_visibility(view)[0].covered
        if covered == 0.0:
            assert seen[-1], (x, "uncovered target must be reported")
        elif covered > 0.15:
            assert not seen[-1], (x, covered)
    assert seen[0] and not seen[4] and seen[-1]
    # the first frame, and the frames where a tracked tag left its box (the occluder moves 65 px a frame)
    assert det.stats.full_searches < len(path)


def test_random_worlds_never_raise():
    # edge-on, huge, tiny, behind/at the camera, odd intrinsics: the edge must survive all of them
    from common.tags import quat_to_matrix

    rng = np.random.default_rng(0)
    pipe = EdgePipeline("rendered")
    for k in range(40):
        tags = []
        for i in range(int(rng.integers(0, 5))):
            q = rng.normal(size=4)
            p = rng.normal(size=3) * [0.5, 0.5, 1.0] + [0, 0, rng.choice([0.0, 0.5, 1.0])]
            if k % 7 == 0:
                p[2] = rng.uniform(-0.01, 0.05)
            tags.append(
                PlacedTag(i, float(rng.uniform(0.005, 1.0)), p, quat_to_matrix(q / np.linalg.norm(q)))
            )
        w, h = int(rng.integers(16, 800)), int(rng.integers(16, 600))
        intr = CameraIntrinsics(
            float(rng.uniform(50, 2000)),
            float(rng.uniform(50, 2000)),
            float(rng.uniform(-100, w + 100)),
            float(rng.uniform(-100, h + 100)),
            w,
            h,
        )
        result = pipe.process(world_message(tags, intr, stamp_ns=k))
        assert result.capture_ns == k
        for r in result.records:
            assert np.all(np.isfinite(r.corners_array)) and r.position[2] > 0


def test_same_seed_same_features():
    # lockstep runs must be reproducible: render noise is seeded and the detector's state is deterministic
    def run(seed):
        pipe = EdgePipeline("rendered", SPEC, {0: 0.1, 1: 0.1, 2: 0.1, 3: 0.1}, seed=seed)
        return [pipe.process(four_tag_scene(stamp_ns=k, phase=0.2 * k)).records for k in range(6)]

    a, b, c = run(7), run(7), run(8)
    assert a == b
    assert a != c  # a different noise seed moves the sub-pixel corners


def _dup_view(shift_px: float = 0.0):
    """Two tags with id 0 and one with id 1, 0.9-1.2 m ahead, tilted (built directly: a world message
    keys its tags by id, so it cannot hold two id-0 tags)."""
    intr = CameraIntrinsics()
    dx = shift_px * 1.0 / intr.fx
    tags = [
        camera_tag(0, 0.1, facing_rotation(0.3, 0.1, 0.2), (-0.25 + dx, 0.0, 1.0), np.eye(3), np.zeros(3)),
        camera_tag(0, 0.1, facing_rotation(-0.2, 0.4, -0.3), (0.22 + dx, 0.05, 1.2), np.eye(3), np.zeros(3)),
        camera_tag(1, 0.1, facing_rotation(0.1, -0.3, 0.5), (0.0 + dx, -0.18, 0.9), np.eye(3), np.zeros(3)),
    ]
    return WorldView(0, 0, intr, tuple(tags))


@pytest.mark.parametrize("strategy", ["full", "tracked"])
def test_repeated_ids_are_all_reported_and_counted(renderer, strategy):
    det = TagDetector({0: 0.1, 1: 0.1}, strategy=strategy)
    for k in range(6):  # tracked: frame 0 searches the image, frames 1-5 only the boxes
        view = _dup_view(shift_px=4.0 * k)
        truth = [view.intrinsics.project_unchecked(t.corners) for t in view.tags]
        dets = det.detect(renderer.render(view), view.intrinsics)
        assert [d.tag_id for d in dets] == [0, 0, 1]
        for d in dets:  # each detection is one of the true tags of its id, to sub-pixel accuracy
            err = min(
                np.abs(d.corners - t).max()
                for t, tag in zip(truth, view.tags, strict=True)
                if tag.tag_id == d.tag_id
            )
            assert err < 0.3
        assert (
            abs(dets[0].corners[:, 0].mean() - dets[1].corners[:, 0].mean()) > 100
        )  # two tags, not one twice
    assert det.stats.duplicate_id_frames == 6 and det.stats.duplicate_records == 6
    if strategy == "tracked":
        assert det.stats.full_searches == 1 and det.stats.roi_searches >= 15


def test_realistic_corpus_recall_and_corners_match_the_reference_library():
    # the bar, on the seeded corpus (48 images, ~480 tags of 12-60 px, blur, JPEG, gradients,
    # noise, tilt to 70 deg) with the AprilTag 3 library in the same run
    r = bench_realistic(48)
    ours, ref = r["ours"], r["reference_apriltag3"]
    assert r["tags"] > 400
    assert ours["recall"] >= 0.98 * ref["recall"]
    assert ours["corner_error_px"]["median"] <= ref["corner_error_px"]["median"]
    assert ours["corner_error_px"]["p99"] <= ref["corner_error_px"]["p99"]
    assert ours["false_positives"] == 0
    # the tags the old detector never found (all under 21 px in photographs): most are found now
    small = ours["by_size"]["12-20px"]
    assert small["tags"] > 100 and small["recall"] >= 0.98 * ref["by_size"]["12-20px"]["recall"]
    assert small["recall"] > 0.6
    assert ours["by_size"]["30-45px"]["recall"] == 1.0 and ours["by_size"]["45-61px"]["recall"] == 1.0
