"""`sightline bench sim --json` runs and reports the documented fields (numbers are not asserted here)."""

import argparse
import json

from robot_sim import bench


def test_bench_sim_json_fields(capsys):
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    assert (
        bench.run(
            parser.parse_args(["--json", "--seconds", "0.1", "--repeats", "1", "--scenario", "one-static"])
        )
        == 0
    )
    out = json.loads(capsys.readouterr().out)
    for key in (
        "real_time_factor",
        "step_us_median",
        "step_us_p99",
        "reference_mj_step_rtf",
        "truth_message_us_median",
    ):
        assert out[key] > 0
    assert out["target"] == "sim" and isinstance(out["meets_goal"], bool)
