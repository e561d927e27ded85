"""MuJoCo renders the lab consistently with robot/truth: tags detected in the eye camera's image sit where
the truth projects them (real rendering, real tag36h11 textures, real OpenCV detector).

Runs in a child process: MuJoCo picks its OpenGL backend when it is imported, and MUJOCO_GL=egl (headless)
must be set before that.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

SCRIPT = r"""
import json, cv2, numpy as np
from common.scenario import load_scenario
from robot_sim.sim import Simulation
from robot_sim.render import SimRenderer
sim = Simulation(load_scenario("three-static"), textures=True)
for _ in range(15):  # move a little first: the check must hold away from the start pose too
    sim.set_command([0.02, 0.01, -0.01, 0.0, 0.03, 0.05])
    sim.camera_period_step()
with SimRenderer(sim) as r:
    img, over = r.camera_image(), r.overview_image()
det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11))
corners, ids, _ = det.detectMarkers(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY))
uv, z, dist = sim.image_truth()
out = {"shape": list(img.shape), "over_std": float(over.std()), "detected": {},
       "truth": {str(i): uv[k].tolist() for k, i in enumerate(sim.world.ids)},
       "depth": {str(i): float(z[k].mean()) for k, i in enumerate(sim.world.ids)}}
for c, i in zip(corners, [] if ids is None else ids.ravel()):
    out["detected"][str(int(i))] = c[0].tolist()
print(json.dumps(out))
"""


def test_rendered_tags_are_where_the_truth_projects_them():
    env = dict(os.environ, MUJOCO_GL="egl", PYTHONPATH=str(REPO))
    res = subprocess.run(
        [sys.executable, "-c", SCRIPT], cwd=REPO, env=env, capture_output=True, text=True, timeout=120
    )
    assert res.returncode == 0, res.stderr[-2000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["shape"] == [720, 1280, 3] and out["over_std"] > 10.0
    det, truth = out["detected"], out["truth"]
    assert "0" in det, f"target not detected: {sorted(det)}"
    assert len(det) >= 3
    for key, corners in det.items():
        # OpenCV ArUco corners without refinement: within ~1.5 px (incl. its +-0.5 px pixel convention)
        err = max(
            abs(a - b) for c, t in zip(corners, truth[key], strict=True) for a, b in zip(c, t, strict=True)
        )
        assert err < 2.0, f"tag {key}: corner error {err:.2f} px"
