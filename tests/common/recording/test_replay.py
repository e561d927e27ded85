"""common/recording/replay.py: replay of a recording over real Zenoh sessions on loopback.

Timing tolerance of replay at rate 1 (stated, asserted): the median error of the inter-sample intervals
is below TIMING_TOL_INTERVAL_S (2 ms) and 75 % of the intervals are reproduced within it; after removing
the constant transport latency, the median error of a sample's arrival time relative to its recorded
receive time is below TIMING_TOL_OFFSET_S (20 ms; a 2 % rate error would already exceed it over the 1.2 s
recording). No bound on the tail: this 2-core machine is shared with other jobs, and a replayer or
receiver descheduled for 40-80 ms delays every sample of that stretch (measured, idle to loaded:
interval error median 0.03-0.07 ms; arrival error median 0.05-5 ms, p95 4-50 ms, max 25-85 ms).
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from common.app import cli
from common.recording.bag import BagReader
from common.recording.replay import Replayer
from common.wire.session import free_tcp_port
from tests.common.recording.bag_session import (
    K_CMD,
    K_TRUTH,
    PREFIX,
    TIMING_TOL_INTERVAL_S,
    TIMING_TOL_OFFSET_S,
    _open,
    _receive,
)


@pytest.mark.parametrize("rate", [1.0, 0.0])
def test_replay_reproduces_samples_and_timing(recorded, rate):
    path, sent, _ = recorded
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    sub_s = _open(listen=[ep])
    rp_s = _open(connect=[ep])
    got: list = []
    try:
        sub = _receive(sub_s, f"{PREFIX}/**", got)
        with BagReader(path) as r:
            rp = Replayer(rp_s, r, rate=rate, retime=False, timeline="log")
            assert rp.wait_for_subscribers(5.0)
            time.sleep(0.2)
            stats = rp.run()
            time.sleep(0.3)
            rp.close()
            recorded_msgs = list(r.messages())
        sub.undeclare()
    finally:
        rp_s.close()
        sub_s.close()
    assert stats.published == {k: len(v) for k, v in sent.items()}
    assert len(got) == len(recorded_msgs)
    assert [(k, p, a) for _, k, p, a in got] == [(m.key, m.payload, m.attachment) for m in recorded_msgs]
    if rate == 1.0:
        rec_t = np.array([m.log_time_ns for m in recorded_msgs]) * 1e-9
        rx_t = np.array([t for t, *_ in got])
        err = (rx_t - rx_t[0]) - (rec_t - rec_t[0])
        err = np.abs(err - np.median(err))  # the constant transport latency is not a timing error
        interval_err = np.abs(np.diff(rx_t) - np.diff(rec_t))
        print(
            f"replay timing: |err| median {np.median(err) * 1e3:.3f} ms, p95 {np.percentile(err, 95) * 1e3:.2f} ms, p99 {np.percentile(err, 99) * 1e3:.2f} ms, "
            f"max {np.max(err) * 1e3:.2f} ms; median interval err {np.median(interval_err) * 1e3:.3f} ms; "
            f"replayer max lateness {stats.max_late_s * 1e3:.2f} ms"
        )
        assert np.median(interval_err) < TIMING_TOL_INTERVAL_S
        assert np.median(err) < TIMING_TOL_OFFSET_S
        assert np.mean(interval_err < TIMING_TOL_INTERVAL_S) >= 0.75


def test_replay_window_and_key_filter(recorded):
    path, sent, _ = recorded
    with BagReader(path) as r:
        all_truth = [m for m in r.messages([K_TRUTH])]
        win = list(r.messages([f"{PREFIX}/robot/*"], r.start_ns + 200_000_000, r.start_ns + 500_000_000))
    assert 0 < len(win) < len(all_truth)
    assert all(m.key == K_TRUTH for m in win)
    assert abs(len(win) - 150) < 40  # 0.3 s of 500 Hz


def test_replay_cli_and_loop(recorded, capsys):
    path, sent, _ = recorded
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    sub_s = _open(listen=[ep])
    got: list = []
    try:
        sub = _receive(sub_s, K_CMD, got)
        args = [
            "replay",
            str(path),
            "--rate",
            "0",
            "--keys",
            K_CMD,
            "-m",
            "peer",
            "-e",
            ep,
            "--wait-subscribers",
            "5",
            "--keep-stamps",
            "--timeline",
            "log",
        ]
        assert cli.main(args) == 0
        assert [p for _, _, p, _ in got] == [p for p, _ in sent[K_CMD]]
        assert f"replayed {len(sent[K_CMD])} samples on 1 keys" in capsys.readouterr().out
        got.clear()
        rp_s = _open(connect=[ep])
        with BagReader(path) as r:
            rp = Replayer(
                rp_s, r, rate=0, duration_s=0.25, keys=[K_CMD], loop=True, retime=False, timeline="log"
            )
            assert rp.wait_for_subscribers(5.0)
            per_pass = len(list(r.messages([K_CMD], r.start_ns, r.start_ns + 250_000_000)))
            stop = threading.Event()
            th = threading.Thread(target=rp.run, args=(stop,))  # the reader is the thread's alone now
            th.start()
            deadline = time.monotonic() + 5
            while len(got) < 3 * per_pass and time.monotonic() < deadline:
                time.sleep(0.01)
            stop.set()
            th.join(5)
            rp.close()
        rp_s.close()
        sub.undeclare()
    finally:
        sub_s.close()
    assert per_pass > 0 and rp.stats.passes >= 2 and len(got) >= 3 * per_pass
    assert [p for _, _, p, _ in got[: 2 * per_pass]] == [p for p, _ in sent[K_CMD][:per_pass]] * 2
