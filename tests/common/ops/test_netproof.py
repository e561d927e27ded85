"""common.ops.netproof: an impairment passes only when its injector's counters and the host's frames show it.

Plain figures (no namespaces): the shapes of the runs seen in the lab, including the one that made the
loss test flaky (the frames took the TCP link: the UDP rule matched 11 packets, 0.5 % of frames lost).
"""

from __future__ import annotations

import pytest

from common.ops.netcheck_report import exit_code
from common.ops.netproof import (
    check_cut,
    check_delay,
    check_jitter,
    check_loss,
    check_path,
    check_relay_count,
    failures,
)


def test_loss_that_happened_passes_with_the_counts_in_its_line():
    c = check_loss(10.0, 9.58, 91, 9.9, "nftables rule")
    assert c.ok and "9.58 %" in c.line and "91 packets" in c.line


@pytest.mark.parametrize(
    "lost_pct, dropped, dropped_pct, why",
    [
        (0.5, 3, 27.3, "not visible"),  # the rule dropped, but the frames went by another link
        (9.0, 0, 0.0, "not applied"),  # frames lost, the rule dropped nothing: not our impairment
        (9.0, 5, 2.0, "not applied"),  # the rule matched mostly other traffic
        (None, 0, None, "not applied"),  # nothing arrived at all
        (60.0, 400, 10.0, "far more"),  # the link lost what the rule did not drop
    ],
)
def test_loss_that_did_not_show_fails_with_a_clear_line(lost_pct, dropped, dropped_pct, why):
    c = check_loss(10.0, lost_pct, dropped, dropped_pct, "nftables rule")
    assert not c.ok and why in c.line, c.line


def test_half_the_requested_loss_is_the_visibility_threshold():
    assert check_loss(10.0, 5.0, 20, 5.0, "relay").ok
    assert not check_loss(10.0, 4.9, 20, 5.0, "relay").ok
    assert not check_loss(10.0, 6.0, 20, 4.9, "relay").ok


def test_delay_must_show_at_the_relay_and_at_the_host():
    assert check_delay(20.0, 20.4, 21.1).ok
    assert "not applied by the relay" in check_delay(20.0, 0.06, 21.0).line
    assert "bypassed the relay" in check_delay(20.0, 20.4, 0.4).line  # delayed copies, fast frames
    assert not check_delay(20.0, None, None).ok


def test_jitter_is_the_spread_of_the_relay_hold_times():
    assert check_jitter(5.0, 16.5, 24.0).ok  # uniform +-5 ms: p90 - p10 = 8 ms
    assert not check_jitter(5.0, 20.0, 20.3).ok
    assert not check_jitter(5.0, None, 20.3).ok


def test_reorder_and_duplicate_are_counted_by_the_relay():
    assert check_relay_count("duplicate", 5.0, 22, 450).ok
    c = check_relay_count("reorder", 5.0, 0, 450)
    assert not c.ok and "not applied" in c.line


def test_a_cut_that_let_frames_through_fails():
    assert check_cut(0, 40, "nftables netdev ingress").ok
    assert not check_cut(3, 40, "nftables netdev ingress").ok
    assert not check_cut(0, 0, "nftables netdev ingress").ok
    assert check_cut(0, None, "relay SIGUSR1").ok  # the relay counts its own drops


def test_frames_that_bypassed_the_relay_fail_the_path_check():
    assert check_path(462, 406).ok
    assert not check_path(12, 406).ok
    assert not check_path(None, 406).ok


def test_netcheck_exits_non_zero_when_an_impairment_did_not_apply(capsys):
    checks = [check_loss(10.0, 0.5, 3, 27.3, "nftables rule"), check_path(462, 406)]
    report = {"ended_by": "finished", "impairment_failures": failures(checks)}
    assert exit_code(report) == 1
    err = capsys.readouterr().err
    assert "netcheck: FAILED: impairment not applied: loss 10.0 % not visible" in err
    report["impairment_failures"] = failures([check_loss(10.0, 9.6, 91, 9.9, "nftables rule")])
    assert exit_code(report) == 0
    assert exit_code({"ended_by": "timeout", "impairment_failures": []}) == 1
