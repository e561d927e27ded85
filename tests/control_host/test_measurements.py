"""control_host/measurements.py: tag records -> eta_bar = (u, v, z) per corner; unusable records and
repeated ids are found."""

from __future__ import annotations

import math

import numpy as np

from common.wire.features import TagRecord, corner_depths
from control_host.measurements import measure, repeated_ids

SIZE = 0.1  # [m]
CORNERS = ((600.0, 320.0), (680.0, 320.0), (680.0, 400.0), (600.0, 400.0))  # [px]


def _record(tag_id: int, position=(0.0, 0.0, 0.8), corners=CORNERS) -> TagRecord:
    return TagRecord(tag_id, 1, corners, position, (1.0, 0.0, 0.0, 0.0))  # tag facing the camera


def test_eta_bar_is_the_corners_and_their_depths():
    rec = _record(3)
    flags: list[str] = []
    meas, bad = measure([rec, _record(9)], {3: SIZE}, flags)
    assert not bad and list(meas) == [3] and flags == ["unknown_tag:9"]
    assert meas[3].shape == (4, 3)
    assert np.array_equal(meas[3][:, :2], np.asarray(CORNERS))
    assert np.allclose(meas[3][:, 2], corner_depths(rec, SIZE)) and np.allclose(meas[3][:, 2], 0.8)


def test_unusable_records_mark_the_frame():
    for rec in (
        _record(3, corners=((math.nan, 1.0),) + CORNERS[1:]),
        _record(3, position=(0.0, 0.0, math.inf)),
        _record(3, position=(0.0, 0.0, -0.5)),  # behind the camera
        _record(3, corners=CORNERS[:3]),  # malformed: three corners
    ):
        meas, bad = measure([rec], {3: SIZE}, [])
        assert bad and meas == {}, rec


def test_repeated_ids_are_the_known_ones_seen_twice():
    recs = [_record(1), _record(2), _record(1), _record(7), _record(7), _record(2), _record(2)]
    assert repeated_ids(recs, {1, 2, 3}) == [1, 2]  # 7 is not a scenario tag
    assert repeated_ids(recs[:2], {1, 2}) == []
