"""Offscreen MuJoCo rendering of the simulated lab: the eye-in-hand camera view and a third-person view.

Optional (the perception edge renders its own images from robot/world); useful for figures (the paper's
Fig. 5 third-person views) and as an end-to-end check of the model: the ``eye`` camera carries the
scenario's pinhole intrinsics, so tags detected in its images sit where robot/truth projects them.

Needs an OpenGL backend chosen *before* mujoco is imported: ``MUJOCO_GL=egl`` (headless). Build the
Simulation with ``textures=True`` to see real tag36h11 patterns.

    sim = Simulation(load_scenario("three-static"), textures=True)
    with SimRenderer(sim) as r:
        rgb = r.camera_image()          # (height, width, 3) uint8, the camera's view
        top = r.overview_image()        # third-person view of robot and tags
"""

from __future__ import annotations

import mujoco
import numpy as np

from robot_sim.sim import Simulation


class SimRenderer:
    def __init__(self, sim: Simulation, overview_size: tuple[int, int] = (960, 540)):
        self.sim = sim
        cam = sim.scenario.camera
        self._eye = mujoco.Renderer(sim.model, height=cam.height, width=cam.width)
        self._over = mujoco.Renderer(sim.model, height=overview_size[1], width=overview_size[0])
        self.overview = mujoco.MjvCamera()
        self.overview.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.overview.lookat[:] = (0.7, 0.05, 0.45)  # between robot and tags [m]
        self.overview.distance = 2.0  # [m]
        self.overview.azimuth = 135.0  # [deg] from behind-left of the robot
        self.overview.elevation = -25.0  # [deg]

    def _sync(self) -> None:
        """Tag mocap bodies to the current time and kinematics of the current state."""
        self.sim.sync_mocap()
        mujoco.mj_kinematics(self.sim.model, self.sim.data)
        mujoco.mj_camlight(self.sim.model, self.sim.data)

    def camera_image(self) -> np.ndarray:
        """RGB image (height, width, 3) uint8 of the eye-in-hand camera at the current sim time."""
        self._sync()
        self._eye.update_scene(self.sim.data, camera="eye")
        return self._eye.render()

    def overview_image(self) -> np.ndarray:
        """RGB third-person image of the robot, the camera and the tags (``self.overview`` sets the view)."""
        self._sync()
        self._over.update_scene(self.sim.data, camera=self.overview)
        return self._over.render()

    def close(self) -> None:
        self._eye.close()
        self._over.close()

    def __enter__(self) -> SimRenderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
