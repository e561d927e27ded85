"""The four shipped scenarios: they load, start sane, and a controller blind to occlusion gets occluded.

The "check it" of issue 4: a classic kinematic IBVS law V = -lambda L^+ e on the target's corners
(computed here from common.camera.image_interaction_matrix, with the true corners and depths) is run on
the in-process Simulation (physics + velocity tracking at 1 kHz, command at the camera rate). It drives at
least one occluder to within d_min of the target, while at t = 0 every tag is in view and every distance
is above d_min.
"""

from __future__ import annotations

import numpy as np
import pytest

from common.camera import image_interaction_matrix
from common.errors import ScenarioError
from common.scenario import list_scenarios, load_scenario
from robot_sim.sim import Simulation
from robot_sim.world import TagMotion

SHIPPED = ("one-static", "two-static", "three-static", "dynamic")


def test_the_four_papers_scenarios_are_shipped():
    assert set(SHIPPED) <= set(list_scenarios())
    counts = {n: len(load_scenario(n).occluders) for n in SHIPPED}
    assert counts == {"one-static": 1, "two-static": 2, "three-static": 3, "dynamic": 3}
    dyn = load_scenario("dynamic")
    assert [o.motion.type for o in dyn.occluders] == ["drag", "static", "static"]
    assert all(o.motion.type == "static" for n in SHIPPED[:3] for o in load_scenario(n).occluders)


@pytest.mark.parametrize(
    "toml, key",
    [
        ('name = "x"\n[[occluders]]\nid = 1\nsize_m = -0.1\n', "occluders[0].size_m"),
        (
            'name = "x"\n[[occluders]]\nid = 1\nmotion = { type = "drag", speed = 1.0 }\n',
            "occluders[0].motion.speed",
        ),
        ('name = "x"\n[target]\nid = 0\nposition = [1.0, 2.0]\n', "target.position"),
        ('name = "x"\n[robot]\nq0 = [0.0, 0.1]\n', "robot.q0"),
        ('name = "x"\n[control]\nd_min_px = "twenty"\n', "control.d_min_px"),
        ('name = "x"\nduraton_s = 3.0\n', "duraton_s"),
    ],
)
def test_schema_errors_name_the_key(tmp_path, toml, key):
    f = tmp_path / "bad.toml"
    f.write_text(toml)
    with pytest.raises(ScenarioError) as exc:
        load_scenario(f)
    assert exc.value.key == key
    assert key in str(exc.value)


def test_drag_motion_is_seeded_and_reproducible():
    spec = load_scenario("dynamic").occluders[0]
    a, b = TagMotion(spec.motion, spec.position), TagMotion(spec.motion, spec.position)
    pa = [a.position(t).copy() for t in np.arange(0, 5, 0.1)]
    pb = [b.position(t).copy() for t in np.arange(0, 5, 0.05)][::2]  # other query times, same path
    np.testing.assert_allclose(pa, pb, atol=1e-12)
    assert np.all(np.diff([p[1] for p in pa[20:]]) < 0.01)  # drifts toward -y (toward the target)
    assert np.ptp([p[2] for p in pa]) == 0.0  # stands slide on the floor


def ibvs_blind(sim: Simulation, gain: float) -> tuple[float, np.ndarray]:
    """Run the scenario under V = -gain L^+ e at the camera rate; (min distance [px], per-occluder minima)."""
    desired = np.asarray(sim.scenario.control.desired_px)
    v_lin, v_ang = sim.scenario.robot.max_linear_speed, sim.scenario.robot.max_angular_speed
    minima = None
    while not sim.finished:
        uv, z, dist = sim.image_truth()
        minima = np.array(dist) if minima is None else np.minimum(minima, dist)
        L = image_interaction_matrix(np.column_stack((uv[0], z[0])), sim.intr).reshape(8, 6)
        V = -gain * np.linalg.pinv(L) @ (uv[0] - desired).ravel()
        V[:3] *= min(1.0, 0.9 * v_lin / max(np.linalg.norm(V[:3]), 1e-12))
        V[3:] *= min(1.0, 0.9 * v_ang / max(np.linalg.norm(V[3:]), 1e-12))
        assert sim.set_command(V)
        sim.camera_period_step()
    return float(minima.min()), minima


@pytest.mark.parametrize("name", SHIPPED)
def test_blind_ibvs_gets_occluded_from_a_clean_start(name):
    sc = load_scenario(name)
    sim = Simulation(sc)
    d_min = sc.control.d_min_px
    uv, z, dist = sim.image_truth()
    # the start: every tag in front of the camera and fully in the image, every distance > d_min
    assert np.all(z > 0.3)
    for k in range(uv.shape[0]):
        assert np.all(sim.intr.in_image(uv[k], margin=5.0)), f"tag {sim.world.ids[k]} not in view"
    assert min(dist) > d_min
    # the target is near its desired features (side ~ 120-160 px) at 0.6-1.2 m
    side = np.linalg.norm(uv[0][1] - uv[0][0])
    assert 110 < side < 170 and 0.6 < z[0].mean() < 1.2
    lowest, minima = ibvs_blind(sim, sc.control.ibvs.gain)
    assert lowest < d_min, f"{name}: blind IBVS kept every occluder away (min {minima})"
    # it really tracked the target meanwhile (the failure is occlusion, not losing the target)
    uv, z, _ = sim.image_truth()
    err = np.abs(uv[0] - np.asarray(sc.control.desired_px)).max()
    assert err < 80.0 and sim.watchdog.state == "ok"
