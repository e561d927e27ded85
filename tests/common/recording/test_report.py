"""``sightline report``: the summary from a shipped bag equals the live run's summary (bags/manifest.json,
written by ``sightline run`` while the bag was recorded); figures, timing table and video are produced;
the Fig. 5 overlay marks the occlusion zones with the d_min margin and boxes the target only when detected."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from common.recording.overlay import YELLOW, blank_canvas, draw_overlay
from common.recording.report import make_report
from perception_edge.render import world_renderer

BAGS = Path(__file__).resolve().parents[3] / "bags"
BAG = BAGS / "one-static-hierarchical.mcap"


@pytest.mark.skipif(not BAG.exists(), reason="shipped bag missing: run `make bags`")
def test_report_from_a_shipped_bag_matches_the_live_summary(tmp_path):
    live = {e["file"]: e for e in json.loads((BAGS / "manifest.json").read_text())}[BAG.name]
    files = make_report(BAG, tmp_path, video=True, video_scale=0.25, render_world=world_renderer())
    s = files.pop("summary_data")
    assert s["scenario"] == live["scenario"] and s["controller"] == live["controller"]
    assert s["min_distance_px"] == pytest.approx(live["min_distance_px"], abs=1e-9)
    assert s["violation_s"] == pytest.approx(live["violation_s"], abs=1e-9)
    assert s["final_feature_error_px"] == pytest.approx(live["final_feature_error_px"], abs=1e-9)
    assert s["target_detected_fraction"] == pytest.approx(live["target_detected_fraction"], abs=1e-9)
    assert s["timing_ms"]["cbf"]["n"] > 0 and s["timing_ms"]["mpc"]["n"] > 0
    assert json.loads(Path(files["summary"]).read_text())["min_distance_px"] == s["min_distance_px"]
    for name in ("distances", "features"):
        img = cv2.imread(files[name])
        assert img is not None and img.shape[0] > 200 and img.std() > 5
    table = Path(files["timing"]).read_text()
    assert "| MPC |" in table and "| CBF-QP |" in table
    cap = cv2.VideoCapture(files["video"])
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == s["counts"]["frames"]  # one video frame per feature frame
    assert files["video_source"] == "camera emulator"  # no recorded images: re-rendered from robot/world


def _square(cx, cy, half):
    return np.array(
        [[cx - half, cy - half], [cx + half, cy - half], [cx + half, cy + half], [cx - half, cy + half]],
        float,
    )


def test_overlay_zone_is_the_d_min_margin_and_target_box_only_when_detected():
    d_min = 20.0
    occ = _square(400, 300, 50)
    target = _square(150, 300, 40)

    def is_yellowish(img, u, v):
        b, g, r = (int(x) for x in img[v, u])
        return r > g > b + 30  # blended towards YELLOW (BGR 0, 215, 255)

    img = draw_overlay(blank_canvas(640, 480), {0: target, 1: occ}, {0: target, 1: occ}, d_min, None)
    assert YELLOW == (0, 215, 255)
    assert is_yellowish(img, 450 + 15, 300)  # inside the margin (15 px from the edge)
    assert not is_yellowish(img, 450 + 26, 300)  # beyond it
    green = (img[:, :, 1] > 150) & (img[:, :, 0] < 60) & (img[:, :, 2] < 60)
    assert green[200:400, 90:210].sum() > 100  # the target box
    img2 = draw_overlay(blank_canvas(640, 480), {0: target, 1: occ}, {1: occ}, d_min, None)
    green2 = (img2[:, :, 1] > 150) & (img2[:, :, 0] < 60) & (img2[:, :, 2] < 60)
    assert green2.sum() == 0  # target not detected: no box


def test_bag_without_scenario_metadata_is_matched_by_its_world(tmp_path):
    import msgpack

    from common.errors import BagError
    from common.recording.bag import BagReader, BagWriter
    from common.recording.summary import bag_scenario
    from common.scenario import load_scenario

    sc = load_scenario("two-static")
    tags = {
        str(t.id): {"size_m": t.size_m, "p": list(t.position), "q": [0.0, 0.0, 0.0, 1.0]} for t in sc.tags
    }
    for name, change in (("same", None), ("other", 0.5)):
        world = {"v": 1, "seq": 0, "t": 0.0, "stamp_ns": 0, "tags": json.loads(json.dumps(tags))}
        if change:
            world["tags"]["1"]["size_m"] = change
        path = tmp_path / f"{name}.mcap"
        with BagWriter(path, {"robot_id": "fr3"}) as w:  # no scenario: like `sightline run --record`
            w.write("sightline/fr3/robot/world", msgpack.packb(world), 1)
        with BagReader(path) as r:
            if change:
                with pytest.raises(BagError, match="pass --scenario"):
                    bag_scenario(r)
            else:
                assert bag_scenario(r).name == "two-static"


@pytest.mark.skipif(not (BAGS / "manifest.json").exists(), reason="shipped bags missing: run `make bags`")
def test_shipped_bags_match_their_manifest():
    from common.app.bags import SCENARIOS
    from common.recording.bag import BagReader

    entries = json.loads((BAGS / "manifest.json").read_text())
    assert sorted(e["scenario"] for e in entries) == sorted(SCENARIOS)
    total = 0
    for e in entries:
        path = BAGS / e["file"]
        assert path.stat().st_size == e["bytes"]
        total += e["bytes"]
        with BagReader(path) as r:
            assert r.counts == e["counts"]
            assert r.scenario().name == e["scenario"]
            assert r.info["controller"] == e["controller"] and r.info["shipped"] == "true"
            assert r.verify() > sum(e["counts"].values())  # raw + attachment + Foxglove channels, CRC-checked
    assert total < 10e6  # "a few MB in all"


def test_report_cli_errors_clearly_on_an_unfinished_bag(tmp_path, capsys):
    from common.app import cli

    path = tmp_path / "cut.mcap"
    path.write_bytes(BAG.read_bytes()[:100_000] if BAG.exists() else b"\x89MCAP0\r\n" + bytes(100))
    assert cli.main(["report", str(path), "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and "recover" in err
