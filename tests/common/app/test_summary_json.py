"""common/app/summary_json.py: run summaries with numpy numbers, paths and enums are written as JSON."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from common.app.summary_json import write_summary
from common.modes import Controller


def test_numpy_paths_and_enums_become_json(tmp_path):
    summary = {"rms_px": np.float64(1.5), "frames": np.int64(30), "bag": Path("a/b.mcap")}
    summary["controller"] = Controller.HIERARCHICAL
    out = write_summary(tmp_path / "deep" / "summary.json", summary)
    assert json.loads(out.read_text()) == {
        "rms_px": 1.5,
        "frames": 30.0,
        "bag": "a/b.mcap",
        "controller": "hierarchical",
    }
