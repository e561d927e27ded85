"""The recorded session (one per test package run) of tests/common/recording."""

from __future__ import annotations

import time

import pytest

from common.recording.bag import BagWriter
from common.recording.record import Recorder
from common.wire.session import free_tcp_port
from tests.common.recording.bag_session import PREFIX, _open, _publish


@pytest.fixture(scope="package")
def recorded(tmp_path_factory):
    """A bag recorded in-process from a second Zenoh session: (path, what was sent)."""
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    path = tmp_path_factory.mktemp("rec") / "run.mcap"
    rec_s = _open(listen=[ep])
    pub_s = _open(connect=[ep])
    try:
        rec = Recorder(
            rec_s, BagWriter(path, {"scenario": "unit"}), [f"{PREFIX}/**"], f"{PREFIX}/alive/recorder"
        ).start()
        sent = _publish(pub_s, 1.2)
        time.sleep(0.3)
        counts = rec.stop()
    finally:
        pub_s.close()
        rec_s.close()
    return path, sent, counts
