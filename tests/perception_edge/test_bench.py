"""perception_edge/bench.py ``bench_resolution``: a short run on real rendered frames reports what it
measured (detections, corner errors, both references) with one timing per measured frame."""

from __future__ import annotations

from common.scenario import PerceptionSpec
from perception_edge.bench import RESOLUTIONS, bench_resolution

FRAMES = 8  # references on frames 0 and 4


def test_bench_resolution_measures_the_detector_and_its_references():
    out = bench_resolution(RESOLUTIONS["640x480"], FRAMES, PerceptionSpec())
    assert out["frames"] == FRAMES and out["tags_expected"] >= 3 * FRAMES
    assert out["detected_fraction"] >= 0.9
    assert out["corner_error_px"]["median"] < 1.0  # [px]
    for key in ("render_ms", "detect_pnp_ms", "render_cpu_ms", "detect_pnp_cpu_ms"):
        assert 0.0 < out[key]["median"] <= out[key]["p99"], key
    full, subpix = out["reference_full_strategy"], out["reference_aruco_subpix"]
    assert full["corner_error_px"]["median"] < 1.0 and subpix["corner_error_px"]["median"] < 2.0
    assert full["detect_pnp_ms"]["median"] > 0.0 and subpix["detect_cpu_ms"]["median"] > 0.0
