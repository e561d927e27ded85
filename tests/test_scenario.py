import pytest

from common.errors import ScenarioError
from common.scenario import scenario_from_dict


def test_minimal_scenario_defaults():
    sc = scenario_from_dict({"name": "x"})
    assert sc.control.d_min_px == 20.0
    assert sc.control.mpc.horizon == 7
    assert sc.intrinsics.fx == 910.4


def test_unknown_key_named():
    with pytest.raises(ScenarioError) as e:
        scenario_from_dict({"name": "x", "control": {"mpc": {"horizn": 3}}})
    assert e.value.key == "control.mpc.horizn"


def test_bad_value_named():
    with pytest.raises(ScenarioError) as e:
        scenario_from_dict({"name": "x", "occluders": [{"id": 1}, {"id": 2, "motion": {"type": "fly"}}]})
    assert e.value.key == "occluders[1].motion.type"


def test_wrong_type_named():
    with pytest.raises(ScenarioError) as e:
        scenario_from_dict({"name": "x", "duration_s": "long"})
    assert e.value.key == "duration_s"
