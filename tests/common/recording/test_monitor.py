"""RunMonitor summary arithmetic, fed over a real Zenoh session with messages of known content."""

import time

import numpy as np
import pytest

from common.recording.monitor import RunMonitor, timing_stats
from common.scenario import load_scenario
from common.wire import protocol
from common.wire.keys import Keys
from common.wire.session import build_config

SCENARIO = load_scenario("one-static")
KEYS = Keys("montest")


@pytest.fixture()
def session():
    import zenoh

    s = zenoh.open(build_config("peer"))
    yield s
    s.close()


def _wait(pred, timeout=5.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end and not pred():
        time.sleep(0.01)
    return pred()


def test_summary_from_known_truth_diag_and_events(session):
    mon = RunMonitor(session, KEYS, SCENARIO, "hierarchical", "synthetic", "lockstep")
    desired = np.asarray(SCENARIO.control.desired_px)
    truth = session.declare_publisher(KEYS.robot_truth)
    n = 1501  # 3 s at 500 Hz: d(t) = 30 - 10 t px -> below d_min = 20 for t > 1 s
    for i in range(n):
        t = i * 0.002
        corners = desired + np.array([3.0, 4.0]) if t >= 2.0 else desired + 50.0
        truth.put(
            protocol.pack(
                {
                    "t": t,
                    "stamp_ns": int(t * 1e9),
                    "tags": {"0": corners.tolist()},
                    "distances": {"1": 30.0 - 10.0 * t},
                    "target_id": 0,
                }
            )
        )
    diag = session.declare_publisher(KEYS.control_diag)
    for k in range(90):
        diag.put(
            protocol.pack(
                {
                    "t": k / 30,
                    "seen": [0, 1] if k % 3 else [1],
                    "flags": ["cbf_active"],
                    "mpc_ms": 10.0 + k if k % 3 == 0 else None,
                    "cbf_ms": 0.5,
                    "counters": {"commands": k + 1},
                }
            )
        )
    events = session.declare_publisher(KEYS.robot_events)
    events.put(protocol.pack({"t": 3.0, "event": "finished", "detail": {}}))
    assert mon.finished.wait(5.0)
    assert _wait(
        lambda: mon.summary()["counts"]["truth_samples"] == n and mon.summary()["counts"]["frames"] == 90
    )
    s = mon.summary({"ended_by": "finished"})
    mon.close()
    assert s["min_distance_px"]["1"] == pytest.approx(0.0, abs=1e-9)
    assert s["min_distance_t_s"]["1"] == pytest.approx(3.0)
    assert s["violation_s"] == pytest.approx(2.0, abs=0.005)  # d < 20 from t = 1 s to 3 s
    assert s["final_feature_error_px"] == pytest.approx(5.0)  # last second: every corner off by (3, 4) px
    assert s["target_detected_fraction"] == pytest.approx(60 / 90)
    assert s["timing_ms"]["mpc"]["n"] == 30 and s["timing_ms"]["mpc"]["min"] == 10.0
    assert s["timing_ms"]["cbf"]["mean"] == pytest.approx(0.5) and s["timing_ms"]["cbf"]["std"] == 0.0
    assert s["counts"]["flags"] == {"cbf_active": 90} and s["counts"]["commands"] == 90
    assert s["finished"] and s["ended_by"] == "finished"
    assert len(s["series"]["t"]) == pytest.approx(301, abs=1)  # 100 Hz decimation of the distances


def test_malformed_messages_are_counted_not_fatal(session):
    mon = RunMonitor(session, KEYS, SCENARIO, "ibvs")
    pub = session.declare_publisher(KEYS.robot_truth)
    pub.put(b"\xc1 not msgpack")
    pub.put(protocol.pack({"stamp_ns": 1}))  # no "t"
    assert _wait(lambda: sum(mon.summary()["counts"]["monitor_decode_errors"].values()) == 2)
    mon.close()


def test_timing_stats_of_nothing_and_of_values():
    assert timing_stats([])["n"] == 0 and timing_stats([])["mean"] is None
    st = timing_stats([1.0, 2.0, 3.0, None, float("nan")])
    assert (st["n"], st["mean"], st["min"], st["max"]) == (3, 2.0, 1.0, 3.0)
    assert st["std"] == pytest.approx(np.std([1.0, 2.0, 3.0]))


def test_diags_missing_counts_the_frames_of_a_finished_run_without_their_diag(session):
    mon = RunMonitor(session, KEYS, SCENARIO, "hierarchical", "synthetic", "lockstep")
    diag, events = session.declare_publisher(KEYS.control_diag), session.declare_publisher(KEYS.robot_events)
    diag.put(protocol.pack({"t": 0.0, "counters": {"commands": 1}}))
    assert _wait(lambda: mon.summary()["counts"]["frames"] == 1)
    assert mon.diags_missing() == 0  # the robot has not finished: nothing is known to be missing
    events.put(
        protocol.pack({"t": 0.1, "event": "finished", "detail": {"t": 0.1, "counters": {}, "frames": 3}})
    )
    assert mon.finished.wait(5.0)
    assert mon.frames_published == 3 and mon.diags_missing() == 2
    for k in (1, 2):  # the last diags arrive after the robot's finished event
        diag.put(protocol.pack({"t": k / 30, "counters": {"commands": k + 1}}))
    assert _wait(lambda: mon.diags_missing() == 0)
    mon.close()
