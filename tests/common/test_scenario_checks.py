"""common/scenario_checks.py: each section's range check names the bad key, and passes good sections."""

from __future__ import annotations

import dataclasses

import pytest

from common import scenario_checks as checks
from common.errors import ScenarioError
from common.scenario import load_scenario, scenario_from_dict

SCENARIO = load_scenario("two-static")


def _complaints(check, obj) -> list[str]:
    keys = []

    def bad(key: str, msg: str):
        keys.append(key)

    check(obj, bad)
    return keys


def test_shipped_sections_pass():
    sc = SCENARIO
    for check, obj in (
        (checks.camera, sc.camera),
        (checks.robot, sc.robot),
        (checks.tag, sc.target),
        (checks.motion, sc.occluders[0].motion),
        (checks.mpc, sc.control.mpc),
        (checks.cbf, sc.control.cbf),
        (checks.object_map, sc.control.object_map),
        (checks.control, sc.control),
        (checks.rig, sc.rig),
        (checks.scenario, sc),
    ):
        assert _complaints(check, obj) == [], check.__name__


@pytest.mark.parametrize(
    ("check", "section", "change", "key"),
    [
        (checks.camera, "camera", {"fx": 0.0}, "fx"),
        (checks.camera, "camera", {"distortion": (0.1, 0.2, 0.3)}, "distortion"),
        (checks.tag, "target", {"id": checks.TAG36H11_IDS}, "id"),
        (checks.mpc, "control.mpc", {"solver": "osqp"}, "solver"),
        (checks.cbf, "control.cbf", {"margin_model": "guess"}, "margin_model"),
        (checks.object_map, "control.object_map", {"forget_after_frames": 0}, "forget_after_frames"),
    ],
)
def test_a_bad_value_names_its_key(check, section, change, key):
    obj = SCENARIO
    for part in section.split("."):
        obj = getattr(obj, part)
    assert _complaints(check, dataclasses.replace(obj, **change)) == [key]


def test_the_schema_raises_with_the_dotted_key():
    data = {"name": "x", "duration_s": 1.0, "target": {"id": 0, "size_m": 0.1, "position": [0, 0, 1]}}
    data["occluders"] = [{"id": 1, "size_m": 0.1, "position": [0, 0, 1], "motion": {"type": "spin"}}]
    with pytest.raises(ScenarioError, match=r"occluders\[0\]\.motion\.type"):
        scenario_from_dict(data)
