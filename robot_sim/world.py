"""The world around the robot: the target tag on a kinematic carrier and the occluder tags on stands.

Every tag is a MuJoCo mocap body (kinematic: it moves, nothing pushes it) carrying a visual tag plate
(white quiet zone + black square of side ``size_m``) and, below it, a thin rod: the xArm's gripper for
the target, a stand down to the floor for occluders. Tag frame as common/tags.py: x right, y up as read,
z out of the printed face.

Motions (scenario ``MotionSpec``), all in the world frame, active for start_s <= t < stop_s:
- ``static``: p(t) = p0.
- ``linear``: p(t) = p0 + velocity * (clip(t, start_s, stop_s) - start_s)            # [m]
- ``drag``: "dragged by hand": v(t) = velocity + u(t), u an Ornstein-Uhlenbeck process with std
  ``speed_sigma`` [m/s] and correlation time ``correlation_s`` [s], seeded by ``seed``; integrated
  exactly on a fixed 1 ms grid, so a run is reproducible whatever the query times. The vertical
  component of u is zero (stands slide on the floor).
Orientations are constant.
"""

from __future__ import annotations

import math

import numpy as np

from common.scenario import MotionSpec, TagSpec
from common.tags import QUIET_CELLS, TAG_CELLS, matrix_to_quat, tag_corners_local

DRAG_GRID_S = 0.001  # OU integration step [s]
TEXTURE_CELL_PX = 16  # texture pixels per tag cell


def tag_texture_file(tag_id: int, directory: str) -> str:
    """Write (once) the tag36h11 image of ``tag_id`` with its 1-cell white quiet zone; return its path."""
    import os

    path = os.path.join(directory, f"tag36h11_{tag_id}_{TEXTURE_CELL_PX}.png")
    if not os.path.exists(path):
        import cv2  # only for rendering

        os.makedirs(directory, exist_ok=True)
        dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
        img = dictionary.generateImageMarker(tag_id, TAG_CELLS * TEXTURE_CELL_PX)
        b = QUIET_CELLS * TEXTURE_CELL_PX
        img = cv2.copyMakeBorder(img, b, b, b, b, cv2.BORDER_CONSTANT, value=255)
        tmp = f"{path}.{os.getpid()}.png"
        cv2.imwrite(tmp, img)
        os.replace(tmp, path)  # atomic: concurrent processes never see a partial file
    return path


def rpy_matrix(rpy_deg) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll) (XYZ fixed axes) from degrees."""
    r, p, y = (math.radians(a) for a in rpy_deg)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


class TagMotion:
    """Position of one tag over time [m]; velocity [m/s]."""

    def __init__(self, spec: MotionSpec, p0):
        self.spec = spec
        self.p0 = np.asarray(p0, dtype=float)
        self.v_mean = np.asarray(spec.velocity, dtype=float)
        if spec.type == "drag":
            self._rng = np.random.default_rng(spec.seed)
            self._k = 0  # grid steps integrated
            self._p = self.p0.copy()
            self._u = np.zeros(3)
            a = math.exp(-DRAG_GRID_S / spec.correlation_s)
            self._a = a
            self._b = spec.speed_sigma * math.sqrt(1.0 - a * a)

    def _active_time(self, t: float) -> float:
        return min(max(t, self.spec.start_s), self.spec.stop_s) - self.spec.start_s

    def position(self, t: float) -> np.ndarray:
        kind = self.spec.type
        if kind == "static":
            return self.p0
        if kind == "linear":
            return self.p0 + self.v_mean * self._active_time(t)
        # drag: advance the grid up to t (queries must not go backwards in time)
        k_target = int(self._active_time(t) / DRAG_GRID_S + 1e-9)
        while self._k < k_target:
            self._u *= self._a
            self._u[:2] += self._b * self._rng.standard_normal(2)
            self._p += (self.v_mean + self._u) * DRAG_GRID_S
            self._k += 1
        return self._p

    def velocity(self, t: float) -> np.ndarray:
        kind = self.spec.type
        moving = self.spec.start_s <= t < self.spec.stop_s
        if kind == "static" or not moving:
            return np.zeros(3)
        if kind == "linear":
            return self.v_mean
        self.position(t)
        return self.v_mean + self._u


class World:
    """All tags of a scenario: poses at time t, MJCF bodies, and the mocap update."""

    def __init__(self, tags: tuple[TagSpec, ...]):
        self.specs = tags
        self.ids = [t.id for t in tags]
        self.sizes = np.array([t.size_m for t in tags])
        self.R = [rpy_matrix(t.rpy_deg) for t in tags]
        self.q = [matrix_to_quat(R) for R in self.R]  # (x, y, z, w)
        self.motions = [TagMotion(t.motion, t.position) for t in tags]
        self.local_corners = np.stack([tag_corners_local(t.size_m) for t in tags])  # (T,4,3)
        self._corners = np.empty((len(tags), 4, 3))

    def positions(self, t: float) -> np.ndarray:
        """(T,3) tag centre positions [m] at time t [s]."""
        return np.stack([mo.position(t) for mo in self.motions])

    def velocities(self, t: float) -> np.ndarray:
        """(T,3) tag velocities [m/s] in the world frame."""
        return np.stack([mo.velocity(t) for mo in self.motions])

    def corners(self, t: float) -> np.ndarray:
        """(T,4,3) world corners TL TR BR BL of every tag [m]."""
        P = self.positions(t)
        for i, R in enumerate(self.R):
            np.matmul(self.local_corners[i], R.T, out=self._corners[i])
            self._corners[i] += P[i]
        return self._corners

    def mjcf_assets(self, texture_dir: str | None) -> str:
        """<texture>/<material> of every tag's tag36h11 image (files written to ``texture_dir``)."""
        if texture_dir is None:
            return ""
        return "\n".join(
            f'<texture name="tex{i}" type="2d" file="{tag_texture_file(i, texture_dir)}"/>'
            f'<material name="mat{i}" texture="tex{i}" texrepeat="1 1" texuniform="false"/>'
            for i in self.ids
        )

    def mjcf(self, textured: bool = False) -> str:
        """MJCF bodies (mocap) of every tag with its plate and rod/stand.

        ``textured``: the face is a plane carrying the real tag36h11 image (quiet zone included; materials
        from :meth:`mjcf_assets`), else a black square on a white plate.
        """
        out = []
        for spec, R in zip(self.specs, self.R, strict=True):
            s = spec.size_m
            quiet = s * (TAG_CELLS + 2 * QUIET_CELLS) / TAG_CELLS
            q = matrix_to_quat(R)
            quat = f"{q[3]:.10g} {q[0]:.10g} {q[1]:.10g} {q[2]:.10g}"
            p = spec.position
            # rod direction: straight down in the world, expressed in the tag frame
            down = R.T @ np.array([0.0, 0.0, -1.0])
            rod_len = max(p[2] - quiet / 2.0, 0.01) if spec.id != 0 else 0.25
            start = down * (quiet / 2.0)
            end = down * (quiet / 2.0 + rod_len)
            rgba_rod = "0.35 0.35 0.38 1" if spec.id else "0.8 0.8 0.85 1"
            if textured:  # a plane shows its texture once, image top = +y, image left = -x (tag frame)
                face = f'<geom type="plane" size="{quiet / 2:.6g} {quiet / 2:.6g} 0.01" material="mat{spec.id}"/>'
            else:
                face = f'<geom type="box" size="{s / 2:.6g} {s / 2:.6g} 0.0005" rgba="0.05 0.05 0.05 1"/>'
            out.append(
                f'<body name="tag{spec.id}" mocap="true" pos="{p[0]:.10g} {p[1]:.10g} {p[2]:.10g}" quat="{quat}">'
                f'<geom type="box" size="{quiet / 2:.6g} {quiet / 2:.6g} 0.002" pos="0 0 -0.0025" rgba="1 1 1 1"/>'
                + face
                + f'<geom type="capsule" fromto="{start[0]:.6g} {start[1]:.6g} {start[2] - 0.01:.6g} '
                f'{end[0]:.6g} {end[1]:.6g} {end[2] - 0.01:.6g}" size="0.012" rgba="{rgba_rod}"/>'
                "</body>"
            )
        return "\n".join(out)

    def tag_message(self, t: float) -> dict:
        """{"id": {size_m, p, q}} for the world message (q = (x, y, z, w) of R_world_tag)."""
        P = self.positions(t)
        return {
            str(i): {"size_m": float(s), "p": P[k].tolist(), "q": self.q[k].tolist()}
            for k, (i, s) in enumerate(zip(self.ids, self.sizes, strict=True))
        }
