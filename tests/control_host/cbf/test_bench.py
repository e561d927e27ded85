"""control_host/cbf/bench.py: ``sightline bench cbf`` prints its JSON and agrees with the paper-literal reference."""

from __future__ import annotations

import argparse
import json

from control_host.cbf import bench as bench_cbf


def test_bench_cbf_reports_json_and_agrees_with_the_literal_reference(capfd):
    parser = argparse.ArgumentParser()
    bench_cbf.add_arguments(parser)
    assert (
        bench_cbf.run(
            parser.parse_args(
                [
                    "--occluders",
                    "2",
                    "--states",
                    "120",
                    "--episode",
                    "60",
                    "--json",
                    "--margin-model",
                    "heuristic",
                ]
            )
        )
        == 0
    )
    out = json.loads(capfd.readouterr().out.strip().splitlines()[-1])
    assert out["states"] == 120 and out["occluders"] == 2
    for key in ("median_us", "p99_us", "speedup"):
        assert out[key] > 0.0
    assert out["reference"]["median_us"] > 0.0
    assert out["median_abs_dv_vs_reference"] < 1e-6  # same answer as OSQP + KKT (29) + OSQP (37)
