"""perception_edge/synthetic.py + world.py: truth projection, occlusion by coverage, noise, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.camera import CameraIntrinsics
from common.errors import DecodeError
from common.scenario import PerceptionSpec
from common.tags import matrix_to_quat, quat_to_matrix, tag_corners_local
from common.wire.features import corner_depths, decode_frame, encode_frame
from common.wire.protocol import pack
from perception_edge.scene import PlacedTag, facing_rotation, four_tag_scene, rot_z, world_message
from perception_edge.synthetic import covered_fraction, synthetic_records
from perception_edge.world import parse_world

INTR = CameraIntrinsics()


def test_records_are_the_true_projection_and_pose():
    w = four_tag_scene(stamp_ns=777)
    recs = synthetic_records(w, PerceptionSpec(pixel_noise=0.0))
    assert [r.tag_id for r in recs] == [0, 1, 2, 3]
    for r in recs:
        t = w["tags"][str(r.tag_id)]
        corners_cam = tag_corners_local(t["size_m"]) @ quat_to_matrix(t["q"]).T + t["p"]
        assert np.allclose(r.corners_array, INTR.project(corners_cam), atol=1e-9)
        assert r.capture_ns == 777
        assert np.allclose(r.position, t["p"])
        assert np.allclose(corner_depths(r, t["size_m"]), corners_cam[:, 2], atol=1e-9)
    # decodable after the wire (unit quaternions, finite)
    assert len(decode_frame(encode_frame(recs), known_ids={0, 1, 2, 3})) == 4


def test_world_camera_pose_is_applied():
    # camera rotated by 90 deg about its optical axis and moved: a tag seen at the same camera pose
    R_wc = rot_z(np.pi / 2)
    p_wc = np.array([0.3, -0.2, 0.5])
    R_ct, p_ct = facing_rotation(0.3, -0.2), np.array([0.05, -0.02, 0.8])
    w = world_message([])
    w["camera"] = {"p": p_wc.tolist(), "q": matrix_to_quat(R_wc).tolist()}
    w["tags"] = {
        "0": {"size_m": 0.1, "p": (R_wc @ p_ct + p_wc).tolist(), "q": matrix_to_quat(R_wc @ R_ct).tolist()}
    }
    (r,) = synthetic_records(w)
    assert np.allclose(r.position, p_ct, atol=1e-9)
    assert np.allclose(quat_to_matrix(r.quaternion), R_ct, atol=1e-9)
    assert np.allclose(r.corners_array, INTR.project(tag_corners_local(0.1) @ R_ct.T + p_ct), atol=1e-6)


def test_pixel_noise_has_the_configured_std():
    w = world_message([PlacedTag(0, 0.1, (0, 0, 1.0))])
    rng = np.random.default_rng(1)
    exact = synthetic_records(w)[0].corners_array
    errs = np.array(
        [
            synthetic_records(w, PerceptionSpec(pixel_noise=0.5), rng)[0].corners_array - exact
            for _ in range(300)
        ]
    )
    assert errs.std() == pytest.approx(0.5, rel=0.1)
    assert abs(errs.mean()) < 0.05


@pytest.mark.parametrize(
    ("tag", "reason"),
    [
        (PlacedTag(0, 0.1, (0, 0, -1.0)), "behind the camera"),
        (PlacedTag(0, 0.1, (0.75, 0, 1.0)), "outside the image (half out)"),
        (PlacedTag(0, 0.1, (0, 0, 1.0), facing_rotation(np.pi, 0)), "back face"),
        (PlacedTag(0, 0.01, (0, 0, 2.0)), "too small to decode"),
    ],
)
def test_tags_not_in_view_are_dropped(tag, reason):
    assert synthetic_records(world_message([tag])) == [], reason


def test_occluder_hides_target_beyond_hide_fraction():
    spec = PerceptionSpec(hide_fraction=0.25)

    def ids(occluder_x):
        return [
            r.tag_id
            for r in synthetic_records(
                world_message([PlacedTag(0, 0.1, (0, 0, 1.0)), PlacedTag(1, 0.1, (occluder_x, 0, 0.7))]), spec
            )
        ]

    # occluder printed extent at 0.7 m: half width 0.0625 m -> 81 px; target half width 45.5 px
    # occluder centre u = x / 0.7 * 910 px, left edge 81 px left of it; target spans -45.5..45.5 px
    assert ids(0.20) == [0, 1]  # beside: 0 % covered
    assert ids(0.085) == [0, 1]  # left edge at 29.5 px: 17.6 % covered
    assert ids(0.070) == [1]  # left edge at 10 px: 39 % covered
    assert ids(0.060) == [1]  # 53 % covered
    # the occluder farther than the target does not hide it (it is hidden itself instead)
    far = synthetic_records(
        world_message([PlacedTag(0, 0.1, (0, 0, 0.7)), PlacedTag(1, 0.1, (0.06, 0, 1.0))]), spec
    )
    assert [r.tag_id for r in far] == [0]


def test_covered_fraction_exact_and_union():
    sq = np.array([[0, 0], [10, 0], [10, 10], [0, 10]], float)
    assert covered_fraction(sq, []) == 0.0
    assert covered_fraction(sq, [sq + [5, 0]]) == pytest.approx(0.5)
    assert covered_fraction(sq, [sq + [20, 0]]) == 0.0
    # two overlapping occluders: union, not sum (0.5 + 0.5 - 0.25 = 0.75)
    assert covered_fraction(sq, [sq + [5, 0], sq + [0, 5]]) == pytest.approx(0.75, abs=0.02)
    assert covered_fraction(sq, [sq * 2 - 5]) == pytest.approx(1.0)


@pytest.mark.parametrize(
    "mutate",
    [
        lambda w: w.pop("camera"),
        lambda w: w["camera"].__setitem__("q", [0, 0, 0, 0]),
        lambda w: w["camera"].__setitem__("p", [0, float("nan"), 0]),
        lambda w: w["tags"]["0"].__setitem__("size_m", -1),
        lambda w: w["tags"].__setitem__("x", {}),
        lambda w: w["intrinsics"].__setitem__("width", 1e9),
        lambda w: w["intrinsics"].__setitem__("fx", "a"),
        lambda w: w.__setitem__("stamp_ns", -5),
        lambda w: w.__setitem__("tags", [1, 2]),
    ],
)
def test_malformed_world_raises_decode_error(mutate):
    w = four_tag_scene()
    mutate(w)
    with pytest.raises(DecodeError):
        synthetic_records(w)
    with pytest.raises(DecodeError):
        parse_world(pack(w))


def test_parse_world_from_bytes():
    view = parse_world(pack(four_tag_scene(stamp_ns=5)))
    assert view.stamp_ns == 5 and [t.tag_id for t in view.tags] == [0, 1, 2, 3]
    with pytest.raises(DecodeError):
        parse_world(b"\xc1garbage")


_JSONISH = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=5)
    | st.binary(max_size=5),
    lambda inner: (
        st.lists(inner, max_size=5)
        | st.dictionaries(st.text(max_size=3) | st.integers(-1000, 1000), inner, max_size=5)
    ),
    max_leaves=20,
)


@settings(max_examples=300, deadline=None)
@given(
    st.fixed_dictionaries(
        {},
        optional={
            "v": st.just(1) | _JSONISH,
            "stamp_ns": _JSONISH,
            "seq": _JSONISH,
            "intrinsics": _JSONISH,
            "camera": _JSONISH | st.fixed_dictionaries({"p": _JSONISH, "q": _JSONISH}),
            "tags": _JSONISH,
            "target_id": _JSONISH,
        },
    )
)
def test_fuzz_world_messages_only_raise_decode_error(msg):
    for world in (msg, pack(msg)):
        try:
            synthetic_records(world)
        except DecodeError:
            pass


@settings(max_examples=100, deadline=None)
@given(
    st.dictionaries(
        st.sampled_from(["0", "1", "7", "x", "-1", "600"]),
        _JSONISH
        | st.fixed_dictionaries(
            {
                "size_m": _JSONISH | st.floats(0.01, 1),
                "p": _JSONISH | st.lists(st.floats(-2, 2), min_size=3, max_size=3),
                "q": _JSONISH | st.lists(st.floats(-1, 1), min_size=4, max_size=4),
            }
        ),
        max_size=4,
    )
)
def test_fuzz_tag_tables_only_raise_decode_error(tags):
    world = four_tag_scene()
    world["tags"] = tags
    try:
        synthetic_records(world)
    except DecodeError:
        pass
