"""The closed loop over real Zenoh (robot, perception and control as separate processes, lockstep clock).

One run per (scenario, controller, perception), shared by the tests through a module-level cache:
  * synthetic perception, the four scenarios: ``hierarchical`` keeps every occluder at >= d_min - 1 px
    and ends within 5 px of the desired corners; ``ibvs`` (blind to occluders) does not keep d_min;
  * rendered perception (real rendering + AprilTag detection + PnP), three-static, hierarchical: the
    same margins and the target stays detected;
  * SIGKILL of the control process mid-run: the robot's watchdog stops the robot and the run says so;
  * after every run no service process is left.
"""

from __future__ import annotations

import math

import pytest

from common.app.launch import RunOptions, run_loop
from common.ops.procs import pid_alive

pytestmark = pytest.mark.slow
SCENARIOS = ("one-static", "two-static", "three-static", "dynamic")
_RUNS: dict[tuple, dict] = {}


def _run(tmp_path_factory, scenario: str, controller: str, perception: str = "synthetic", **kw) -> dict:
    key = (scenario, controller, perception, tuple(sorted(kw.items())))
    if key not in _RUNS:
        d = tmp_path_factory.mktemp(f"{scenario}-{controller}-{perception}")
        opts = RunOptions(
            scenario=scenario,
            controller=controller,
            perception=perception,
            clock="lockstep",
            summary=str(d / "summary.json"),
            log_dir=str(d / "logs"),
            progress=False,
            **kw,
        )
        summary = run_loop(opts)
        # no process left behind, whatever happened in the run
        leftovers = {n: s["pid"] for n, s in summary["services"].items() if pid_alive(s["pid"])}
        assert not leftovers, f"services still running after the run: {leftovers}"
        _RUNS[key] = summary
    return _RUNS[key]


def _margin_report(s: dict) -> str:
    return (
        f"{s['scenario']}/{s['controller']}: min distance {s['min_distance_px']} (d_min {s['d_min_px']}), "
        f"violation {s['violation_s']:.2f} s, final error {s['final_feature_error_px']}, "
        f"ended by {s['ended_by']}, flags {s['counts']['flags']}"
        + "".join(
            f"\n--- {n} (rc {v['returncode_before_stop']}):\n{v['log_tail']}"
            for n, v in s.get("services", {}).items()
            if v.get("log_tail")
        )
    )


def _assert_complete(s: dict) -> None:
    assert s["ended_by"] == "finished", _margin_report(s)
    assert s["counts"]["dropouts"] == 0, _margin_report(s)
    # every frame is answered and every command that reached the robot before the end was applied; under
    # the rig model a frame's command acts edge latency + command latency after its capture, so the last
    # frames' commands are still in flight when the run ends (not applied, not rejected)
    rig = s["rig"]
    in_flight_s = rig["edge_latency_s"] + 4.0 * rig["edge_latency_jitter_s"] + rig["command_latency_s"]
    in_flight = math.ceil(in_flight_s * s["counts"]["frames"] / s["duration_s"])
    assert s["counts"]["commands"] == s["counts"]["frames"] > 0
    assert s["counts"]["commands_rejected"] == {}, _margin_report(s)
    assert s["counts"]["frames"] - in_flight <= s["counts"]["commands_accepted"] <= s["counts"]["frames"]
    assert s["counts"]["truth_samples"] >= 500 * s["duration_s"] * 0.99  # >= 500 Hz of sim time


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_hierarchical_keeps_the_margin_and_converges(tmp_path_factory, scenario):
    s = _run(tmp_path_factory, scenario, "hierarchical")
    _assert_complete(s)
    assert len(s["min_distance_px"]) >= 1
    for occ, d in s["min_distance_px"].items():
        assert d is not None and d >= s["d_min_px"] - 1.0, f"occluder {occ}: " + _margin_report(s)
    assert s["final_feature_error_px"] is not None and s["final_feature_error_px"] <= 5.0, _margin_report(s)
    assert s["timing_ms"]["mpc"]["n"] >= 10 * s["duration_s"] * 0.95  # MPC at 10 Hz
    assert s["timing_ms"]["cbf"]["n"] == s["counts"]["frames"]  # CBF on every frame


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_ibvs_lets_an_occluder_cover_the_margin(tmp_path_factory, scenario):
    s = _run(tmp_path_factory, scenario, "ibvs")
    _assert_complete(s)
    assert min(d for d in s["min_distance_px"].values() if d is not None) < s["d_min_px"], _margin_report(s)
    assert s["violation_s"] > 0.0
    assert s["timing_ms"]["mpc"]["n"] == 0  # no MPC in this mode


def test_rendered_three_static_keeps_margin_and_target_detected(tmp_path_factory):
    s = _run(tmp_path_factory, "three-static", "hierarchical", "rendered")
    _assert_complete(s)
    for occ, d in s["min_distance_px"].items():
        assert d >= s["d_min_px"] - 1.0, f"occluder {occ}: " + _margin_report(s)
    assert s["target_detected_fraction"] >= 0.99, _margin_report(s)
    assert s["final_feature_error_px"] <= 5.0, _margin_report(s)


def test_killing_the_control_stops_the_robot(tmp_path_factory):
    s = _run(tmp_path_factory, "one-static", "hierarchical", kill_control_at=2.0, lockstep_timeout=0.25)
    assert s["ended_by"] == "watchdog_stopped_after_control_kill", _margin_report(s)
    kill_t = s["control_killed_at_s"]
    wd = s["watchdog"]
    assert wd["tripped"] and wd["final_state"] == "stopped"
    # the watchdog trips ~watchdog_s after the last command, and the robot is at rest shortly after
    assert 0.0 < wd["trip_t_s"] - kill_t <= 0.1 + 0.1
    assert wd["stopped_t_s"] - wd["trip_t_s"] <= 0.5
    assert max(abs(x) for x in wd["final_camera_twist"]) < 0.01
    assert s["counts"]["watchdog_trips"] >= 1 and s["counts"]["dropouts"] >= 1
    assert s["services"]["control"]["returncode_before_stop"] == -9


def test_terminating_sightline_run_stops_every_service(tmp_path):
    """SIGTERM (as Ctrl-C) to `sightline run` mid-run: summary written, every service gone."""
    import json
    import signal
    import subprocess
    import sys
    import time

    summary, logs = tmp_path / "summary.json", tmp_path / "logs"
    argv = [
        sys.executable,
        "-m",
        "common.app.cli",
        "run",
        "--scenario",
        "one-static",
        "--controller",
        "ibvs",
        "--summary",
        str(summary),
        "--log-dir",
        str(logs),
        "--no-progress",
    ]
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    end = time.monotonic() + 120
    while not (logs / "robot.log").exists() and time.monotonic() < end:
        time.sleep(0.1)
    time.sleep(1.0)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=90) == 1
    s = json.loads(summary.read_text())
    assert s["ended_by"] == "interrupted" and 0 < s["sim_time_s"] < s["duration_s"]
    assert set(s["services"]) == {"perception", "control", "robot"}
    assert not [n for n, v in s["services"].items() if pid_alive(v["pid"])]
