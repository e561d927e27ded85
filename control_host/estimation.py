"""Feature-point velocity estimators of Remark 1: a per-point EKF, a disturbance observer, a tag tracker.

Model (eq. 5, discretised): eta_bar = (u [px], v [px], z [m]) of a point, w [m/s] its own velocity in the
camera frame, V the camera twist [m/s, rad/s] (known input):

    eta_bar(k+1) = eta_bar(k) + T (J(eta_bar) V - S(eta_bar) w),    w(k+1) = w(k) + T w_dot (process noise)

The EKF linearises this with the analytic Jacobian (:func:`transition_jacobian`); long gaps are integrated
in sub-steps of at most ``MAX_STEP_S`` so the filter keeps predicting through missed frames.

DOB (Remark 1): the paper's signs give L_d S = +I, i.e. an error that grows like e^{+alpha t}. With
p = -P = -(x, y, z) (the paper's p, using fx and fy) and L_d = dp/deta_bar = S^-1 the stable observer is

    w_hat = m - alpha p,     m_dot = alpha L_d (J V - S w_hat)   =>   d/dt (w_hat - w) = -alpha (w_hat - w) - w_dot

discretised with one Euler step per measurement (stable for alpha T < 2).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from common.camera import CameraIntrinsics
from common.errors import InvalidArgumentError
from common.scenario import EstimatorSpec
from common.validation import as_array, positive

MAX_STEP_S = 0.035  # longest single Euler step of a prediction (one camera period at 30 Hz) [s]
W_PRIOR_STD = 0.2  # initial std of an unknown point velocity [m/s]


def point_rates(x: np.ndarray, twist: np.ndarray, intr: CameraIntrinsics) -> np.ndarray:
    """d eta_bar/dt = J V - S w for the state x = (u, v, z, wx, wy, wz): (3,) [px/s, px/s, m/s]."""
    u, v, z, w1, w2, w3 = x
    vx, vy, vz, ox, oy, oz = twist
    fx, fy = intr.fx, intr.fy
    ux, uy = u - intr.cx, v - intr.cy
    du = -fx * vx / z + ux * vz / z + ux * uy / fy * ox - (fx + ux * ux / fx) * oy + fx * uy / fy * oz
    dv = -fy * vy / z + uy * vz / z + (fy + uy * uy / fy) * ox - ux * uy / fx * oy - fy * ux / fx * oz
    dz = -vz - uy * z / fy * ox + ux * z / fx * oy
    return np.array([du + fx * w1 / z - ux * w3 / z, dv + fy * w2 / z - uy * w3 / z, dz + w3])


def transition_jacobian(x: np.ndarray, twist: np.ndarray, intr: CameraIntrinsics) -> np.ndarray:
    """d(point_rates)/dx: (3,6)."""
    u, v, z, w1, w2, w3 = x
    vx, vy, vz, ox, oy, oz = twist
    fx, fy = intr.fx, intr.fy
    ux, uy = u - intr.cx, v - intr.cy
    z2 = z * z
    return np.array(
        [
            [
                vz / z + uy / fy * ox - 2.0 * ux / fx * oy - w3 / z,
                ux / fy * ox + fx / fy * oz,
                (fx * vx - ux * vz - fx * w1 + ux * w3) / z2,
                fx / z,
                0.0,
                -ux / z,
            ],
            [
                -uy / fx * oy - fy / fx * oz,
                vz / z + 2.0 * uy / fy * ox - ux / fx * oy - w3 / z,
                (fy * vy - uy * vz - fy * w2 + uy * w3) / z2,
                0.0,
                fy / z,
                -uy / z,
            ],
            [z / fx * oy, -z / fy * ox, -uy / fy * ox + ux / fx * oy, 0.0, 0.0, 1.0],
        ]
    )


class _Ekf(ExtendedKalmanFilter):
    """filterpy EKF whose prior mean is the nonlinear Euler step (u = (twist, T, intrinsics))."""

    def predict_x(self, u=0):
        twist, dt, intr = u
        x = self.x[:, 0]
        self.x = (x + dt * np.r_[point_rates(x, twist, intr), 0.0, 0.0, 0.0]).reshape(6, 1)


def _h_jac(x):
    return np.hstack((np.eye(3), np.zeros((3, 3))))


def _hx(x):
    return x[:3]


class PointEkf:
    """EKF of one feature point: state (u [px], v [px], z [m], w [m/s] (3)), measurement eta_bar."""

    def __init__(self, intrinsics: CameraIntrinsics, eta_bar, t_s: float, spec: EstimatorSpec | None = None):
        spec = spec or EstimatorSpec()
        e = as_array(eta_bar, "eta_bar", (3,))
        if e[2] <= 0.0:
            raise InvalidArgumentError("eta_bar", "depth z must be > 0")
        self.intrinsics = intrinsics
        self.accel_std = positive(spec.process_noise, "process_noise")  # [m/s^2]
        self.R = np.diag([spec.pixel_noise**2, spec.pixel_noise**2, spec.depth_noise**2])
        self.model_floor = np.diag([(0.1 * spec.pixel_noise) ** 2] * 2 + [(0.1 * spec.depth_noise) ** 2])
        self.kf = _Ekf(dim_x=6, dim_z=3)
        self.kf.x = np.r_[e, 0.0, 0.0, 0.0].reshape(6, 1)
        self.kf.P = np.diag(np.r_[np.diag(self.R), np.full(3, W_PRIOR_STD**2)])
        self.kf.R = self.R
        self.t_s = float(t_s)

    @property
    def eta_bar(self) -> np.ndarray:
        return self.kf.x[:3, 0].copy()

    @property
    def w(self) -> np.ndarray:
        return self.kf.x[3:, 0].copy()

    @property
    def P(self) -> np.ndarray:
        return self.kf.P.copy()

    def predict(self, t_s: float, twist) -> None:
        """Propagate to time t_s [s] with the camera twist (6,) held constant; no-op if t_s is not later."""
        V = as_array(twist, "twist", (6,))
        total = float(t_s) - self.t_s
        if not np.isfinite(total):
            raise InvalidArgumentError("t_s", "must be finite")
        if total <= 0.0:
            return
        n = int(np.ceil(total / MAX_STEP_S))
        dt = total / n
        for _ in range(n):
            x = self.kf.x[:, 0]
            S = np.array(
                [
                    [-self.intrinsics.fx / x[2], 0, (x[0] - self.intrinsics.cx) / x[2]],
                    [0, -self.intrinsics.fy / x[2], (x[1] - self.intrinsics.cy) / x[2]],
                    [0, 0, -1.0],
                ]
            )
            L = np.vstack((-S * (0.5 * dt * dt), np.eye(3) * dt))
            F = np.eye(6)
            F[:3, :] += dt * transition_jacobian(x, V, self.intrinsics)
            self.kf.F = F
            self.kf.Q = self.accel_std**2 * (L @ L.T)
            self.kf.Q[:3, :3] += self.model_floor * (dt / MAX_STEP_S)
            self.kf.predict(u=(V, dt, self.intrinsics))
            if self.kf.x[2, 0] <= 1e-6:  # keep the depth physical through long blind predictions
                self.kf.x[2, 0] = 1e-6
        self.t_s = float(t_s)

    def update(self, eta_bar, t_s: float, twist=None) -> None:
        """Predict to t_s (with ``twist``, default zero) and fuse the measurement eta_bar (3,)."""
        e = as_array(eta_bar, "eta_bar", (3,))
        if e[2] <= 0.0:
            raise InvalidArgumentError("eta_bar", "depth z must be > 0")
        self.predict(t_s, np.zeros(6) if twist is None else twist)
        self.kf.update(e.reshape(3, 1), _h_jac, _hx)


class DisturbanceObserver:
    """DOB of Remark 1 (with the stable sign, see module doc) for one point. alpha [1/s]."""

    def __init__(self, intrinsics: CameraIntrinsics, alpha: float = 5.0):
        self.intrinsics = intrinsics
        self.alpha = positive(alpha, "alpha")
        self.m: np.ndarray | None = None
        self.w_hat = np.zeros(3)
        self._last: tuple[float, np.ndarray] | None = None

    def _p(self, e: np.ndarray) -> np.ndarray:
        i = self.intrinsics
        return -np.array([(e[0] - i.cx) * e[2] / i.fx, (e[1] - i.cy) * e[2] / i.fy, e[2]])

    def update(self, eta_bar, t_s: float, twist) -> np.ndarray:
        """Fuse a measurement at t_s [s]; ``twist`` (6,) is the camera twist held since the previous one."""
        e = as_array(eta_bar, "eta_bar", (3,))
        V = as_array(twist, "twist", (6,))
        if e[2] <= 0.0:
            raise InvalidArgumentError("eta_bar", "depth z must be > 0")
        t = float(t_s)
        if self._last is None:
            self.m = self.w_hat + self.alpha * self._p(e)
        else:
            t_prev, e_prev = self._last
            dt = t - t_prev
            if dt <= 0.0:
                return self.w_hat.copy()
            i = self.intrinsics
            z = e_prev[2]
            ux, uy = e_prev[0] - i.cx, e_prev[1] - i.cy
            Ld = np.array([[-z / i.fx, 0.0, -ux / i.fx], [0.0, -z / i.fy, -uy / i.fy], [0.0, 0.0, -1.0]])
            x = np.r_[e_prev, self.w_hat]
            self.m = self.m + dt * self.alpha * (Ld @ point_rates(x, V, i))
        self.w_hat = self.m - self.alpha * self._p(e)
        self._last = (t, e)
        return self.w_hat.copy()


@dataclass(frozen=True)
class TrackedTag:
    eta_bar: np.ndarray  # (N,3) filtered (u [px], v [px], z [m]) of the corners at the tracker's time
    w: np.ndarray  # (N,3) estimated point velocities [m/s]
    last_seen_s: float  # time of the last measurement [s]
    age_s: float  # tracker time - last_seen_s [s]
    w_std: np.ndarray | None = None  # (N,) sqrt of the largest eigenvalue of each point's w covariance [m/s]
    w_cov: np.ndarray | None = None  # (N,3,3) each point's w covariance [m^2/s^2]


class TagTracker:
    """One PointEkf per corner of every tag: the image-space state and point velocities w of seen tags.

    An unseen tag is propagated for spec.target_timeout_s, then its filters are dropped (a re-detected tag
    starts afresh). Keeping unseen tags is the object map's job (control_host/object_map.py: 3D, world
    frame); this tracker only supplies w while a tag is seen and bridges the target's short gaps.
    """

    def __init__(self, intrinsics: CameraIntrinsics, spec: EstimatorSpec | None = None, target_id: int = 0):
        self.intrinsics = intrinsics
        self.spec = spec or EstimatorSpec()
        self.target_id = int(target_id)
        self._tracks: dict[int, list[PointEkf]] = {}
        self._seen: dict[int, float] = {}
        self._twist = np.zeros(6)
        self.t_s = -np.inf

    def ids(self) -> list[int]:
        return sorted(self._tracks)

    def update(self, tag_id: int, eta_bar, t_s: float) -> None:
        """Fuse a measured tag (N,3) at time t_s [s] (predicting with the last twist given to predict_all)."""
        e = as_array(eta_bar, "eta_bar", (None, 3))
        if e.shape[0] == 0 or np.any(e[:, 2] <= 0.0):
            raise InvalidArgumentError("eta_bar", "needs >= 1 point with depth z > 0")
        t = float(t_s)
        if not np.isfinite(t):
            raise InvalidArgumentError("t_s", "must be finite")
        tid = int(tag_id)
        track = self._tracks.get(tid)
        if track is None or len(track) != e.shape[0]:
            self._tracks[tid] = [PointEkf(self.intrinsics, p, t, self.spec) for p in e]
        else:
            for f, p in zip(track, e, strict=True):
                f.update(p, t, self._twist)
        self._seen[tid] = max(t, self._seen.get(tid, -np.inf))
        self.t_s = max(self.t_s, t)

    def predict_all(self, t_s: float, twist) -> None:
        """Propagate every tag to t_s [s] with the camera twist (6,) [m/s, rad/s]; drop stale tags."""
        V = as_array(twist, "twist", (6,))
        t = float(t_s)
        if not np.isfinite(t):
            raise InvalidArgumentError("t_s", "must be finite")
        self._twist = V.copy()
        self.t_s = max(self.t_s, t)
        for tid in list(self._tracks):
            if self.t_s - self._seen[tid] > self.spec.target_timeout_s:
                self.forget(tid)
                continue
            for f in self._tracks[tid]:
                f.predict(t, V)

    def forget(self, tag_id: int) -> None:
        """Drop a tag's filters (no-op if unknown)."""
        self._tracks.pop(int(tag_id), None)
        self._seen.pop(int(tag_id), None)

    def get(self, tag_id: int) -> TrackedTag | None:
        track = self._tracks.get(int(tag_id))
        if track is None:
            return None
        seen = self._seen[int(tag_id)]
        cov = np.stack([f.kf.P[3:, 3:] for f in track])
        return TrackedTag(
            eta_bar=np.stack([f.eta_bar for f in track]),
            w=np.stack([f.w for f in track]),
            last_seen_s=seen,
            age_s=max(0.0, self.t_s - seen),
            w_std=np.sqrt(np.maximum(np.linalg.eigvalsh(cov)[:, -1], 0.0)),
            w_cov=cov,
        )
