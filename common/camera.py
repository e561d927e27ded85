"""Camera model (pinhole + OpenCV lens distortion) and the interaction matrices of eq. (4)/(21).

Conventions (OpenCV): camera frame x right, y down, z forward (optical axis) [m]; pixel u to the right,
v down [px]. A camera-frame point P = (x, y, z) projects to the *ideal* (undistorted) pixel

    u = fx x / z + cx,    v = fy y / z + cy.                                    # [px]

A real lens moves it to the *observed* pixel by OpenCV's distortion model (``distortion`` = k1, k2, p1,
p2[, k3[, k4, k5, k6[, s1..s4[, tx, ty]]]], as ``cv2.projectPoints``). The edge undistorts detected
corners back to ideal pixels before publishing, so everything downstream of the edge (features, the
controller's J and S, the truth corners) lives in ideal pixels of the same K. With no distortion (the
default) every method is the plain pinhole model, bit for bit.

The paper writes eta = f/z (x, y) relative to the principal point with one focal length f. Here the
augmented state is eta_bar = (u, v, z) in *absolute* pixels; J and S are written with the centred
coordinates ux = u - cx, uy = v - cy and the normalised coordinates xn = ux / fx, yn = uy / fy, so that
with fx = fy = f and cx = cy = 0 they reduce exactly to eq. (4):

    d/dt (u, v, z) = J(u, v, z) V - S(u, v, z) w                               # eq. (5)

with V = (v_c, omega_c) the camera twist in the camera frame [m/s, rad/s] and w the point's own
velocity in the camera frame [m/s] (so P' = -v_c - omega_c x P + w).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from common.errors import InvalidArgumentError
from common.validation import as_array, positive

DISTORTION_LENGTHS = (0, 4, 5, 8, 12, 14)  # the coefficient counts OpenCV accepts
# cv2.undistortImagePoints iterates until the step is below 1e-12 (its default is a fixed 5 iterations,
# which leaves ~0.01-0.1 px near the image corners at k1 = -0.05)
UNDISTORT_CRITERIA = (3, 50, 1e-12)  # (COUNT + EPS, max iterations, eps)


@dataclass(frozen=True)
class CameraIntrinsics:
    """Intrinsics: pinhole K plus optional OpenCV distortion. Default: RealSense D435i colour, 1280x720."""

    fx: float = 910.4  # [px]
    fy: float = 910.0  # [px]
    cx: float = 648.3  # [px]
    cy: float = 362.5  # [px]
    width: int = 1280  # [px]
    height: int = 720  # [px]
    distortion: tuple[float, ...] = ()  # OpenCV (k1, k2, p1, p2[, k3, ...]) []; all zero -> () (pinhole)

    def __post_init__(self):
        for name in ("fx", "fy", "width", "height"):
            positive(getattr(self, name), name)
        for name in ("cx", "cy"):
            if not np.isfinite(getattr(self, name)):
                raise InvalidArgumentError(name, "must be finite")
        dist = tuple(float(k) for k in self.distortion)
        if len(dist) not in DISTORTION_LENGTHS:
            raise InvalidArgumentError(
                "distortion", f"needs {DISTORTION_LENGTHS[1:]} coefficients, got {len(dist)}"
            )
        if not all(np.isfinite(dist)):
            raise InvalidArgumentError("distortion", "coefficients must be finite")
        object.__setattr__(self, "distortion", dist if any(dist) else ())

    @property
    def matrix(self) -> np.ndarray:
        """The 3x3 OpenCV camera matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def distorted(self) -> bool:
        """The lens has a (non-zero) distortion."""
        return bool(self.distortion)

    @property
    def dist_coeffs(self) -> np.ndarray | None:
        """OpenCV distortion vector, or None for a pinhole camera (what cv2 functions take)."""
        return np.asarray(self.distortion, dtype=np.float64) if self.distortion else None

    def pinhole(self) -> CameraIntrinsics:
        """The same K without distortion (the camera of the ideal pixels)."""
        return replace(self, distortion=())

    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in ("fx", "fy", "cx", "cy", "width", "height")}
        if self.distortion:  # a pinhole camera's message stays exactly as before
            d["distortion"] = list(self.distortion)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> CameraIntrinsics:
        kw = {k: d[k] for k in ("fx", "fy", "cx", "cy", "width", "height") if k in d}
        if d.get("distortion"):
            kw["distortion"] = tuple(d["distortion"])
        return cls(**kw)

    def undistort_pixels(self, pixels) -> np.ndarray:
        """Observed pixels (N,2) [px] -> ideal pixels (N,2) of the same K [px]. Identity when pinhole."""
        uv = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        if not self.distortion or uv.shape[0] == 0:
            return uv.copy()
        import cv2  # only the edge and calibration need OpenCV here

        out = cv2.undistortImagePoints(
            uv.reshape(-1, 1, 2), self.matrix, self.dist_coeffs, criteria=UNDISTORT_CRITERIA
        )
        return out.reshape(-1, 2)

    def distort_pixels(self, pixels) -> np.ndarray:
        """Ideal pixels (N,2) [px] -> observed pixels (N,2) [px] (cv2.projectPoints). Identity when pinhole."""
        uv = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        if not self.distortion or uv.shape[0] == 0:
            return uv.copy()
        import cv2

        rays = np.column_stack(
            ((uv[:, 0] - self.cx) / self.fx, (uv[:, 1] - self.cy) / self.fy, np.ones(len(uv)))
        )
        out, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), self.matrix, self.dist_coeffs)
        return out.reshape(-1, 2)

    def project(self, points_cam) -> np.ndarray:
        """Project camera-frame points (N,3) [m] to pixels (N,2) [px]. Requires z > 0."""
        p = as_array(points_cam, "points_cam", (None, 3))
        if np.any(p[:, 2] <= 0.0):
            raise InvalidArgumentError("points_cam", "every point needs z > 0 (in front of the camera)")
        return np.column_stack((self.fx * p[:, 0] / p[:, 2] + self.cx, self.fy * p[:, 1] / p[:, 2] + self.cy))

    def project_unchecked(self, points_cam: np.ndarray) -> np.ndarray:
        """Like :meth:`project` but without validation (points behind the camera give nonsense)."""
        p = np.asarray(points_cam, dtype=float)
        z = p[:, 2]
        return np.column_stack((self.fx * p[:, 0] / z + self.cx, self.fy * p[:, 1] / z + self.cy))

    def backproject(self, pixels, depth) -> np.ndarray:
        """Pixels (N,2) [px] and depths (N,) [m] back to camera-frame points (N,3) [m]."""
        uv = as_array(pixels, "pixels", (None, 2))
        z = as_array(depth, "depth", (uv.shape[0],))
        if np.any(z <= 0.0):
            raise InvalidArgumentError("depth", "depths must be > 0")
        return np.column_stack(((uv[:, 0] - self.cx) * z / self.fx, (uv[:, 1] - self.cy) * z / self.fy, z))

    def in_image(self, pixels, margin: float = 0.0) -> np.ndarray:
        """Boolean mask (N,) of pixels inside the image shrunk by ``margin`` [px]."""
        uv = np.asarray(pixels, dtype=float).reshape(-1, 2)
        return (
            (uv[:, 0] >= margin)
            & (uv[:, 0] <= self.width - margin)
            & (uv[:, 1] >= margin)
            & (uv[:, 1] <= self.height - margin)
        )


def _split(eta_bar, intr: CameraIntrinsics):
    e = as_array(eta_bar, "eta_bar", (None, 3))
    z = e[:, 2]
    if np.any(z <= 0.0):
        raise InvalidArgumentError("eta_bar", "depth z must be > 0")
    ux = e[:, 0] - intr.cx
    uy = e[:, 1] - intr.cy
    return ux, uy, z


def interaction_matrix(eta_bar, intr: CameraIntrinsics) -> np.ndarray:
    """J(eta_bar) of eq. (4b) for N points: (N,3,6). Rows: du/dt [px/s], dv/dt [px/s], dz/dt [m/s].

    With xn = ux/fx, yn = uy/fy:
        du = fx (-vx/z + xn vz/z + xn yn wx - (1+xn^2) wy + yn wz)
        dv = fy (-vy/z + yn vz/z + (1+yn^2) wx - xn yn wy - xn wz)
        dz = -vz - yn z wx + xn z wy
    """
    ux, uy, z = _split(eta_bar, intr)
    fx, fy = intr.fx, intr.fy
    xn, yn = ux / fx, uy / fy
    n = ux.shape[0]
    J = np.zeros((n, 3, 6))
    J[:, 0, 0] = -fx / z
    J[:, 0, 2] = ux / z
    J[:, 0, 3] = fx * xn * yn
    J[:, 0, 4] = -fx * (1.0 + xn * xn)
    J[:, 0, 5] = fx * yn
    J[:, 1, 1] = -fy / z
    J[:, 1, 2] = uy / z
    J[:, 1, 3] = fy * (1.0 + yn * yn)
    J[:, 1, 4] = -fy * xn * yn
    J[:, 1, 5] = -fy * xn
    J[:, 2, 2] = -1.0
    J[:, 2, 3] = -yn * z
    J[:, 2, 4] = xn * z
    return J


def point_velocity_matrix(eta_bar, intr: CameraIntrinsics) -> np.ndarray:
    """S(eta_bar) of eq. (4a) for N points: (N,3,3), entering as -S w (w: point velocity [m/s])."""
    ux, uy, z = _split(eta_bar, intr)
    n = ux.shape[0]
    S = np.zeros((n, 3, 3))
    S[:, 0, 0] = -intr.fx / z
    S[:, 0, 2] = ux / z
    S[:, 1, 1] = -intr.fy / z
    S[:, 1, 2] = uy / z
    S[:, 2, 2] = -1.0
    return S


def image_interaction_matrix(eta_bar, intr: CameraIntrinsics) -> np.ndarray:
    """J_bar of eq. (21): the first two rows of J, (N,2,6)."""
    return interaction_matrix(eta_bar, intr)[:, :2, :]


def image_point_velocity_matrix(eta_bar, intr: CameraIntrinsics) -> np.ndarray:
    """S_bar of eq. (21): the first two rows of S, (N,2,3)."""
    return point_velocity_matrix(eta_bar, intr)[:, :2, :]


def feature_rates(eta_bar, twist, point_velocity, intr: CameraIntrinsics) -> np.ndarray:
    """Right-hand side of eq. (5) for N points: (N,3) = J V - S w."""
    V = as_array(twist, "twist", (6,))
    e = as_array(eta_bar, "eta_bar", (None, 3))
    w = as_array(point_velocity, "point_velocity", (e.shape[0], 3))
    return interaction_matrix(e, intr) @ V - np.einsum("nij,nj->ni", point_velocity_matrix(e, intr), w)
