"""Object permanence in the closed loop over real Zenoh (robot, perception, control as processes, lockstep).

* ``four-static``: occluder 3 hides behind the nearer occluder 1 from ~1.2 s and, still hidden, drifts
  toward the target. The hierarchy keeps every occluder, the hidden one included, at >= d_min - 1 px by
  ground truth, with synthetic and with rendered perception (real rendering + AprilTag detection + PnP).
  With the old rule (an unseen occluder dropped after 1 s) the target slides under occluder 3 (this test
  run on the code before the object map: 11.5 px, 4.65 s of violation), so the margin assertion fails.
* ``leave-reenter``: occluder 2 leaves the view while the camera centres the target and re-enters as it
  follows; it is kept (``out_of_view``) all the while and detected again.
"""

from __future__ import annotations

import pytest

from common.app.launch import RunOptions, run_loop
from common.ops.procs import pid_alive

pytestmark = pytest.mark.slow
_RUNS: dict[tuple, dict] = {}


def _run(tmp_path_factory, scenario: str, perception: str) -> dict:
    key = (scenario, perception)
    if key not in _RUNS:
        d = tmp_path_factory.mktemp(f"{scenario}-{perception}")
        opts = RunOptions(
            scenario=scenario,
            controller="hierarchical",
            perception=perception,
            clock="lockstep",
            summary=str(d / "summary.json"),
            log_dir=str(d / "logs"),
            progress=False,
            lockstep_timeout=10.0,  # a dropout changes the run; under CI load 3 s was seen to be too short
        )
        s = run_loop(opts)
        assert not {n: v["pid"] for n, v in s["services"].items() if pid_alive(v["pid"])}
        _RUNS[key] = s
    return _RUNS[key]


@pytest.mark.parametrize("name", ["four-static", "leave-reenter"])
def test_every_tag_is_seen_at_the_start(name):
    """Object permanence needs a first sighting: at t = 0 every tag is in view, uncovered (the synthetic
    edge reports it) and farther than d_min from the target."""
    from common.scenario import load_scenario
    from perception_edge.synthetic import synthetic_records
    from robot_sim.sim import Simulation

    sc = load_scenario(name)
    sim = Simulation(sc)
    seen = {r.tag_id for r in synthetic_records(sim.world_message(), sc.perception)}
    assert seen == {t.id for t in sc.tags}
    assert min(sim.image_truth()[2]) > sc.control.d_min_px


def _report(s: dict) -> str:
    return (
        f"{s['scenario']}/{s['perception']}: min distance {s['min_distance_px']} (d_min {s['d_min_px']}), "
        f"violation {s['violation_s']:.2f} s, unseen {s.get('unseen_frames')}, flags {s['counts']['flags']}"
    )


@pytest.mark.parametrize("perception", ["synthetic", "rendered"])
def test_four_static_keeps_the_hidden_occluder_out_of_the_target(tmp_path_factory, perception):
    s = _run(tmp_path_factory, "four-static", perception)
    assert s["ended_by"] == "finished" and s["counts"]["dropouts"] == 0, _report(s)
    for occ, d in s["min_distance_px"].items():  # ground truth, hidden occluders included
        assert d is not None and d >= s["d_min_px"] - 1.0, f"occluder {occ}: " + _report(s)
    # occluder 3 really was hidden behind occluder 1 for most of the run, and never forgotten
    covered = s["unseen_frames"]["3"].get("covered_by:1", 0)
    assert covered >= 0.6 * s["counts"]["frames_answered"], _report(s)
    assert not any(f.startswith("occluder_forgotten") for f in s["counts"]["flags"]), _report(s)
    assert s["counts"]["frames_pose_dead_reckoned"] == 0, _report(s)  # every pose from robot/state
    assert s["target_detected_fraction"] >= 0.99, _report(s)


def test_leave_reenter_keeps_the_occluder_while_out_of_view(tmp_path_factory):
    s = _run(tmp_path_factory, "leave-reenter", "synthetic")
    assert s["ended_by"] == "finished" and s["counts"]["dropouts"] == 0, _report(s)
    for occ, d in s["min_distance_px"].items():
        assert d is not None and d >= s["d_min_px"] - 1.0, f"occluder {occ}: " + _report(s)
    out = s["unseen_frames"]["2"].get("out_of_view", 0)
    assert 90 <= out <= s["counts"]["frames_answered"] - 90, _report(s)  # out for >= 3 s, back for >= 3 s
    assert "occluder_forgotten:2" not in s["counts"]["flags"], _report(s)
    # avoided at its re-projection in every frame it was unseen (out of view, or a missed detection at
    # the image border)
    assert s["counts"]["flags"]["occluder_predicted:2"] == sum(s["unseen_frames"]["2"].values()), _report(s)
    assert s["final_feature_error_px"] <= 5.0, _report(s)
