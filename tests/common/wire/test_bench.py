"""``sightline bench transport``: the output contract and the wake-up bookkeeping, on a short run."""

from __future__ import annotations

import os

import pytest

pytest.importorskip("zenoh")

from common.wire.bench import aggregate, measure  # noqa: E402


@pytest.mark.parametrize("receiver,layout", [("thread", "free"), ("direct", "same-cpu")])
def test_measure_keeps_the_output_contract(receiver, layout):
    if layout != "free" and not hasattr(os, "sched_setaffinity"):
        pytest.skip("no CPU affinity on this platform")
    r = measure(count=60, warmup=20, receiver=receiver, layout=layout, locator="udp")
    for kind in ("zenoh", "udp"):
        assert r[kind]["received"] >= 50  # best effort on loopback: nearly all
        assert 0 < r[kind]["median_us"] <= r[kind]["p99_us"]
    assert r["zenoh"]["put_median_us"] > 0
    assert r["settings"]["receiver"] == receiver and r["settings"]["layout"] == layout
    if layout == "same-cpu":  # both processes pinned to one CPU: every wake-up is a same-CPU one
        assert r["zenoh"]["same_cpu_fraction"] == 1.0 and r["udp"]["same_cpu_fraction"] == 1.0
    both = aggregate([r, r])
    assert both["zenoh"]["median_us"] == r["zenoh"]["median_us"] and both["settings"]["repeat"] == 2
