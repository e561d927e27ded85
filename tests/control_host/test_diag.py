"""control_host/diag.py: the ControlDiag record encodes to exactly the control/diag fields the shipped bags
carry (names and order), with the same values the live service published for the same frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from common.recording.bag import BagReader
from control_host.diag import ControlDiag
from control_host.rerun import rerun_bag

BAG = Path(__file__).resolve().parents[2] / "bags" / "one-static-hierarchical.mcap"
WINDOW_S = 1.0  # 30 frames, 10 MPC solves: both diag shapes (with and without mpc_status)
SERVICE_FIELDS = ("counters", "v")  # added by control_host/service.py and the wire's pack()

pytestmark = pytest.mark.skipif(not BAG.exists(), reason="shipped bag missing: run `make bags`")


def test_encoded_fields_match_the_shipped_bag():
    with BagReader(BAG) as reader:
        recorded = {m["frame_stamp_ns"]: m for _meta, m in reader.decoded("/control/diag")}
        res = rerun_bag(reader, duration_s=WINDOW_S, return_diags=True)
    shapes = set()
    for cap, diag in res["diags"].items():
        rec = recorded[cap]
        wire = diag.with_latency(rec["published_ns"], rec["received_ns"], rec["command_ns"]).to_wire()
        assert list(wire) == [k for k in rec if k not in SERVICE_FIELDS], cap
        for key in ("t", "stamp_ns", "frame_stamp_ns", "controller", "seen", "known", "unseen", "active"):
            assert wire[key] == rec[key], key
        for key in ("v_mpc", "v_nominal", "v_cbf", "twist"):
            assert np.allclose(wire[key], rec[key], atol=1e-6), key
        assert wire["h"].keys() == rec["h"].keys()
        assert ("mpc_status" in wire) == (wire["mpc_ms"] is not None)
        shapes.add(tuple(wire))
    assert len(res["diags"]) >= 29 and len(shapes) == 2  # frames with and without a finished MPC solve


def test_absent_and_nil_fields():
    dropped = ControlDiag(1.0, 2, 3, "ibvs", flags=("stale_frame",), v_mpc=(0.0,) * 6, v_cbf=(0.0,) * 6)
    wire = dropped.to_wire()
    assert set(wire) == {
        "t",
        "stamp_ns",
        "frame_stamp_ns",
        "controller",
        "flags",
        "v_mpc",
        "v_cbf",
        "mpc_ms",
        "cbf_ms",
    }
    assert wire["mpc_ms"] is None and wire["flags"] == ["stale_frame"]
    answered = dropped.with_latency(None, 5, 6).to_wire()  # no attachment: published_ns is nil, not absent
    assert answered["published_ns"] is None and answered["command_ns"] == 6
    with pytest.raises(AttributeError):
        dropped.t = 0.0  # frozen
