"""Realtime, rendered, three-static, hierarchical, the default rig, over real Zenoh (robot, edge, control as
processes): the loop converges under its own delays (control_host/command_timeline.py) instead of the
delay-driven limit cycle it had (final error 33-55 px, camera still moving at 0.1-0.15 m/s).

Realtime on a shared 2-core machine: a starved robot process shows up as watchdog trips and realtime
slips; the summary printed on failure says which. The same check by hand: ``make realtime-check``.
"""

from __future__ import annotations

import pytest

from common.app.launch import RunOptions, run_loop
from common.scenario import load_scenario

pytestmark = pytest.mark.slow


def test_realtime_rendered_three_static_converges(tmp_path):
    s = run_loop(
        RunOptions(
            scenario="three-static",
            controller="hierarchical",
            perception="rendered",
            clock="realtime",
            summary=str(tmp_path / "summary.json"),
            log_dir=str(tmp_path / "logs"),
            progress=False,
        )
    )
    info = (
        f"final error {s['final_feature_error_px']}, speed {s['final_camera_speed_mps']}, trips "
        f"{s['counts']['watchdog_trips']}, slipped {s['counts']['realtime_slipped_ms']} ms, min "
        f"{s['min_distance_px']}, latency {s['latency_ms']}, mpc {s['timing_ms']['mpc']}, flags {s['counts']['flags']}"
    )
    assert s["ended_by"] == "finished", info
    assert s["final_feature_error_px"] is not None and s["final_feature_error_px"] <= 5.0, info
    assert s["final_camera_speed_mps"] < 0.005, info  # at rest
    # No watchdog trip, unless this VM took the CPU away for longer than the watchdog period (the robot
    # counts it: realtime_slipped_ms; the 2-core VM loses it for 10-110 ms at random, docs/benchmarks.md):
    # a trip is then the right reaction of the robot, not a fault of the loop, and the loop must still
    # converge and keep the margin (asserted above and below).
    if s["counts"]["watchdog_trips"]:
        watchdog_ms = 1e3 * load_scenario("three-static").robot.watchdog_s
        assert (s["counts"]["realtime_slipped_ms"] or 0.0) >= watchdog_ms, info
    assert all(d >= s["d_min_px"] - 1.0 for d in s["min_distance_px"].values()), info
    # the rig's edge latency was really there: the edge held each frame until capture + 75 ms
    assert s["latency_ms"]["capture_to_published"]["p50"] >= 74.0, info
