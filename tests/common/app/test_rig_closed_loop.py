"""The paper's claim under the rig model (common/rig.py, default ``hardware`` rig: 75 ms edge latency,
Table I solve times, 2 ms command latency, 0.5 px corner noise, 1 % depth noise, calibration and mount
error), lockstep, in process (``--transport inproc``: the services' code without Zenoh, tests/common/app/test_inproc.py
shows it gives the Zenoh summary). One seed per scenario and controller, shared by the tests:

* the hierarchy keeps every occluder >= d_min - 1 px (ground truth at 500 Hz) in every paper scenario,
  converges, and its CBF demonstrably changed the MPC's command;
* the MPC alone (one-static, three-static; same seed): its margin as it honestly is (it dips below d_min);
* with the CBF switched off (``--controller mpc`` = the hierarchy without its CBF-QP) the hierarchy's
  margin check fails.
"""

from __future__ import annotations

import pytest

from common.app.launch import RunOptions, run_loop

pytestmark = pytest.mark.slow
SCENARIOS = ("one-static", "two-static", "three-static", "dynamic")
SEED = 0
_RUNS: dict[tuple[str, str], dict] = {}


def _run(scenario: str, controller: str) -> dict:
    if (scenario, controller) not in _RUNS:
        s = run_loop(
            RunOptions(
                scenario=scenario, controller=controller, transport="inproc", seed=SEED, progress=False
            )
        )
        assert s["ended_by"] == "finished" and s["counts"]["dropouts"] == 0, s["ended_by"]
        assert s["rig"]["preset"] == "hardware" and s["seed"] == SEED
        assert s["counts"]["truth_samples"] >= 500 * s["duration_s"] * 0.99  # ground truth >= 500 Hz
        _RUNS[(scenario, controller)] = s
    return _RUNS[(scenario, controller)]


def _worst(s: dict) -> float:
    return min(d for d in s["min_distance_px"].values() if d is not None)


def _margin_held(s: dict) -> bool:
    """The hierarchy's claim: every occluder stays >= d_min - 1 px over the whole run."""
    return all(d is not None and d >= s["d_min_px"] - 1.0 for d in s["min_distance_px"].values())


def _report(s: dict) -> str:
    return (
        f"{s['scenario']}/{s['controller']} seed {s['seed']}: min {s['min_distance_px']}, violation "
        f"{s['violation_s']:.2f} s, final error {s['final_feature_error_px']}, cbf changed "
        f"{s['cbf_changed_fraction']:.2f}, flags {s['counts']['flags']}"
    )


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_hierarchy_keeps_the_margin_under_the_rig(scenario):
    s = _run(scenario, "hierarchical")
    assert _margin_held(s), _report(s)
    assert s["violation_s"] == 0.0, _report(s)
    assert s["final_feature_error_px"] <= 5.0, _report(s)
    # the CBF acted: it changed the MPC's twist in a tenth of the frames or more. With the shipped
    # estimated velocity model it acts only near the margin (dynamic seed 0: 67 of 450 frames, 0.15; the
    # static ones >= 0.2); the paper's scalar-W model, shipped before, acted in 0.5-0.75 of them
    assert s["cbf_changed_fraction"] >= 0.1, _report(s)
    # the rig was really in the loop: the features arrived ~75 ms after capture, commands 2 ms later
    lat = s["latency_ms"]
    assert 70.0 <= lat["capture_to_published"]["p50"] <= 80.0 and lat["command_to_applied"]["p50"] >= 2.0


@pytest.mark.parametrize("scenario", ("one-static", "three-static"))
def test_mpc_alone_under_the_rig(scenario):
    """Measured (docs/results/montecarlo.md): the MPC alone dips below d_min in every seed of the static
    scenarios, but under this rig it does not collapse to the paper's 0 px; it converges like the hierarchy.
    (In `dynamic` whether it dips depends on the seed since the EKF is propagated with the measured camera
    twist: seeds 0-3 gave 22.4 / 28.8 / 17.2 / 12.5 px, so no single seed states a claim there.)"""
    s = _run(scenario, "mpc")
    assert _worst(s) < s["d_min_px"] and s["violation_s"] > 0.0, _report(s)
    assert _worst(s) > 5.0, _report(s)
    assert s["final_feature_error_px"] <= 5.0, _report(s)
    assert s["cbf_changed_fraction"] == 0.0  # no filter in the loop


def test_switching_the_cbf_off_fails_the_hierarchy_check():
    hier, no_cbf = _run("three-static", "hierarchical"), _run("three-static", "mpc")
    assert _margin_held(hier), _report(hier)
    assert not _margin_held(no_cbf), _report(no_cbf)
