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


def test_retired_occluder_keep_s_is_rejected_in_files_and_dropped_from_recorded_scenarios(tmp_path):
    import dataclasses
    import json

    from common.scenario import drop_retired_keys, load_scenario

    f = tmp_path / "old.toml"
    f.write_text('name = "x"\n[control.estimator]\noccluder_keep_s = 1.0\n')
    with pytest.raises(ScenarioError) as exc:
        load_scenario(f)
    assert exc.value.key == "control.estimator.occluder_keep_s"
    data = json.loads(json.dumps(dataclasses.asdict(load_scenario("one-static"))))
    data.pop("source")
    data["control"]["estimator"]["occluder_keep_s"] = 1.0  # as bags recorded before issue 16 hold it
    assert scenario_from_dict(drop_retired_keys(data)).control == load_scenario("one-static").control
    assert "occluder_keep_s" in data["control"]["estimator"]  # the input is not modified


def test_mpc_solver_is_checked_and_defaults_to_the_sqp():
    assert scenario_from_dict({"name": "x"}).control.mpc.solver == "sqp"
    assert (
        scenario_from_dict({"name": "x", "control": {"mpc": {"solver": "ipopt"}}}).control.mpc.solver
        == "ipopt"
    )
    with pytest.raises(ScenarioError) as e:
        scenario_from_dict({"name": "x", "control": {"mpc": {"solver": "fatrop"}}})
    assert e.value.key == "control.mpc.solver"
