"""``--transport inproc`` (common/app/inproc.py): the same services' code in one process gives the same run
summary as separate processes over Zenoh, for one scenario and seed (lockstep, rig model on)."""

from __future__ import annotations

import pytest

from common.app.inproc import LocalBus
from common.app.launch import RunOptions, run_loop

pytestmark = pytest.mark.slow
WALL_CLOCK_FIELDS = {"timing_ms", "perception_diag", "services", "log_dir", "transport", "wall_time_s"}


def test_inproc_and_zenoh_give_identical_summaries(tmp_path):
    runs = {
        tr: run_loop(
            RunOptions(
                scenario="dynamic",
                controller="hierarchical",
                transport=tr,
                duration=3.0,
                seed=3,
                progress=False,
                log_dir=str(tmp_path / tr),
            )
        )
        for tr in ("inproc", "zenoh")
    }
    a, b = runs["inproc"], runs["zenoh"]
    assert a["ended_by"] == b["ended_by"] == "finished"
    assert a["counts"]["frames"] == 90 and a["counts"]["truth_samples"] >= 1500
    assert a["seed"] == 3 and a["rig"]["preset"] == "hardware"
    assert a["latency_ms"]["capture_to_published"]["p50"] == pytest.approx(75.0, abs=7.0)
    diff = {k for k in set(a) | set(b) if k not in WALL_CLOCK_FIELDS and a.get(k) != b.get(k)}
    assert not diff, {k: (str(a.get(k))[:300], str(b.get(k))[:300]) for k in diff}
    assert a["timing_ms"]["mpc"]["n"] == b["timing_ms"]["mpc"]["n"] > 0


def test_local_bus_matches_key_expressions_and_undeclares():
    bus = LocalBus()
    got = []
    sub = bus.declare_subscriber("sightline/fr3/**", lambda s: got.append((s.key_expr, s.payload.to_bytes())))
    pub = bus.declare_publisher("sightline/fr3/robot/state")
    pub.put(b"x", attachment=b"a")
    bus.declare_publisher("sightline/other/robot/state").put(b"y")
    sub.undeclare()
    pub.put(b"z")
    assert got == [("sightline/fr3/robot/state", b"x")]


def test_local_bus_liveliness_reports_tokens_up_and_gone():
    import zenoh

    bus = LocalBus()
    seen, later = [], []
    token = bus.liveliness().declare_token("sightline/fr3/alive/robot")
    sub = bus.liveliness().declare_subscriber(
        "sightline/fr3/alive/*", lambda s: seen.append((s.key_expr, s.kind)), history=True
    )
    bus.liveliness().declare_subscriber("sightline/fr3/alive/*", lambda s: later.append(s.kind))
    token.undeclare()
    sub.undeclare()
    bus.liveliness().declare_token("sightline/fr3/alive/control")
    robot = "sightline/fr3/alive/robot"
    assert seen == [(robot, zenoh.SampleKind.PUT), (robot, zenoh.SampleKind.DELETE)]
    assert later == [zenoh.SampleKind.DELETE, zenoh.SampleKind.PUT]  # no history: only what came after
