"""Object permanence: every tag ever seen, kept in 3D in the world frame and re-projected while unseen.

A tag stops being detected for reasons that say nothing about it having gone: a nearer tag covers part
of it, it left the view while the camera dodged something else, or detection failed for a few frames.
The map keeps each tag as its four corners in the **world frame** (robot base, z up), anchored from its
detections through the camera pose of each frame (control_host/camera_pose.py, from ``robot/state``):

    X_world = R_wc (backproject(u, v, z)) + p_wc       (z: the corner depth from PnP)

and re-projects them through the current camera pose while the tag is unseen. Back-projection and
re-projection use the controller's own intrinsics and the same pose source, so a constant error of either
largely cancels between anchoring and re-projection (it only matters through the camera's motion).

Per tag: the rigid corner offsets from the centroid (running mean) and a constant-velocity Kalman filter
of the centroid in the world (filterpy, white acceleration ``accel_std`` [m/s^2], measurement noise from
the pixel noise across the ray and the depth noise along it). While unseen:

* **static** (estimated speed < ``static_speed``): the corners stay where they were, the polygon is not
  widened; kept until the forget rule drops it;
* **moving**: the centroid is propagated with the estimated velocity; its position std sigma grows with
  the filter's covariance and the polygon is widened by ``uncertainty_sigmas`` sigma (in pixels at its
  depth: every edge pushed out by r = k sigma f / z). Dropped after ``moving_keep_s`` unseen.

**Forget rule** (occluders; the target follows ``target_timeout_s`` in the core). Every frame an unseen
tag gets one reason: ``out_of_view`` (a predicted corner is behind the camera, outside the image, or
within the tag's quiet zone + 3 sigma corner noise of its border: :meth:`ObjectMap._border_px`),
``covered_by:<id>`` (a nearer known tag's polygon, seen or predicted, comes within its quiet zone, one
tag cell), else ``missed``. It is dropped only after ``forget_after_frames`` ``missed`` frames since it
was last detected: it should be visible, nothing known covers it, and it is not there. A tag that left
the view or is covered is kept (a moving one up to ``moving_keep_s``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter

from common.camera import CameraIntrinsics
from common.geometry import polygon_distance
from common.scenario import ObjectMapSpec
from control_host.camera_pose import CameraPose

TAG_CELLS = 8.0  # a tag36h11 black square is 8 cells wide; its white quiet zone is one more cell
REANCHOR_STD = 0.05  # std [m] (and [m/s]) added to every anchor when the map moves into the world frame
MAX_INFLATION_PX = 200.0  # widening cap: beyond this the prediction says nothing useful [px]
OUT_OF_VIEW = "out_of_view"
MISSED = "missed"
COVERED = "covered_by"


@dataclass(frozen=True)
class Prediction:
    """A tag as the map predicts it in the current frame."""

    eta_bar: np.ndarray  # (4,3) (u [px], v [px], z [m]) of the corners, widened if moving and unseen
    w: np.ndarray  # (4,3) point velocity in camera axes [m/s] (zero when static)
    age_s: float  # time since last detected [s]
    moving: bool
    inflation_px: float  # how far each edge was pushed out [px]
    reason: str  # "" when seen this frame, else out_of_view / covered_by:<id> / missed


def widen(corners: np.ndarray, r_px: float) -> np.ndarray:
    """Corners (N,2) of the convex polygon with every edge pushed out by r_px [px] (contains the r-disc
    Minkowski sum). Vertex i moves by r (n_a + n_b) / (1 + n_a . n_b), n_a, n_b its edges' outer normals."""
    if r_px <= 0.0:
        return corners.copy()
    c = corners
    e = np.roll(c, -1, axis=0) - c  # edge i: c_i -> c_{i+1}
    area2 = float(np.sum(c[:, 0] * np.roll(c[:, 1], -1) - c[:, 1] * np.roll(c[:, 0], -1)))
    sgn = 1.0 if area2 >= 0.0 else -1.0  # outward normal side depends on the winding
    n = sgn * np.column_stack((e[:, 1], -e[:, 0])) / np.maximum(np.linalg.norm(e, axis=1), 1e-9)[:, None]
    n_prev = np.roll(n, 1, axis=0)  # edge i-1 ends at c_i
    denom = np.maximum(1.0 + np.sum(n * n_prev, axis=1), 0.25)  # caps the push at 4 r for sharp corners
    return c + r_px * (n + n_prev) / denom[:, None]


class _Object:
    """One tag in the world: centroid filter + rigid corner offsets."""

    def __init__(self, corners_world: np.ndarray, R_meas: np.ndarray, t_s: float, spec: ObjectMapSpec):
        self.spec = spec
        c = corners_world.mean(axis=0)
        self.offsets = corners_world - c  # (4,3) [m]
        self.n_seen = 1
        self.kf = KalmanFilter(dim_x=6, dim_z=3)
        self.kf.x = np.r_[c, 0.0, 0.0, 0.0].reshape(6, 1)
        self.kf.P = np.diag(np.r_[np.diag(R_meas), np.full(3, 0.05**2)])  # prior speed std 5 cm/s
        self.kf.H = np.hstack((np.eye(3), np.zeros((3, 3))))
        self.t_s = t_s  # filter time [s]
        self.last_seen_s = t_s
        self.missed_frames = 0
        self.size_m = float(np.linalg.norm(self.offsets[0] - self.offsets[1]))

    def _predict_to(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(x (6,), P (6,6)) at t_s without changing the filter."""
        dt = max(0.0, t_s - self.t_s)
        F = np.eye(6)
        F[:3, 3:] = dt * np.eye(3)
        q = self.spec.accel_std**2
        Q = np.zeros((6, 6))
        Q[:3, :3] = q * dt**4 / 4 * np.eye(3)
        Q[:3, 3:] = Q[3:, :3] = q * dt**3 / 2 * np.eye(3)
        Q[3:, 3:] = q * dt**2 * np.eye(3)
        return F @ self.kf.x[:, 0], F @ self.kf.P @ F.T + Q

    def update(self, corners_world: np.ndarray, R_meas: np.ndarray, t_s: float) -> None:
        x, P = self._predict_to(t_s)
        self.kf.x, self.kf.P = x.reshape(6, 1), P
        self.kf.update(corners_world.mean(axis=0).reshape(3, 1), R=R_meas)
        self.t_s = t_s
        self.n_seen += 1
        gain = max(1.0 / self.n_seen, 0.05)  # running mean, then a 20-frame memory (a turning tag)
        self.offsets += gain * (corners_world - corners_world.mean(axis=0) - self.offsets)
        self.last_seen_s = t_s
        self.missed_frames = 0

    def velocity(self) -> np.ndarray:
        return self.kf.x[3:, 0].copy()

    def moving(self) -> bool:
        """Moving iff the speed estimate exceeds ``static_speed`` and three of its own stds."""
        sigma_v = float(np.sqrt(max(np.linalg.eigvalsh(self.kf.P[3:, 3:]).max(), 0.0)))
        return bool(np.linalg.norm(self.velocity()) > max(self.spec.static_speed, 3.0 * sigma_v))

    def corners_at(self, t_s: float, always_propagate: bool = False) -> tuple[np.ndarray, float]:
        """World corners (4,3) [m] at t_s and the position std [m] (0 for a static tag). A static tag stays
        put (a noisy speed must not walk it away) unless ``always_propagate`` (the target: its best guess)."""
        if not (always_propagate or self.moving()):
            return self.kf.x[:3, 0] + self.offsets, 0.0
        x, P = self._predict_to(t_s)
        sigma = float(np.sqrt(max(np.linalg.eigvalsh(P[:3, :3]).max(), 0.0)))
        return x[:3] + self.offsets, sigma


class ObjectMap:
    """Every tag ever seen, in the world frame; predictions and unseen reasons per frame."""

    def __init__(
        self, intrinsics: CameraIntrinsics, spec: ObjectMapSpec, pixel_noise: float, depth_noise: float
    ):
        self.intr = intrinsics
        self.spec = spec
        self.pixel_noise = float(pixel_noise)  # [px]
        self.depth_noise = float(depth_noise)  # [m]
        self._objects: dict[int, _Object] = {}
        self.forgotten: list[tuple[float, int, str]] = []  # (t [s], id, why) of every drop

    def ids(self) -> list[int]:
        return sorted(self._objects)

    def __contains__(self, tag_id: int) -> bool:
        return int(tag_id) in self._objects

    def _measurement_cov(self, pose: CameraPose, centroid_cam: np.ndarray) -> np.ndarray:
        """World covariance (3,3) [m^2] of a centroid X = z d (d = X / z, the ray scaled to unit depth):
        linearised, dX = dz d + z K^-1 (du, dv, 0), so the depth noise acts **along the ray** (sigma_z^2 d d^T)
        and the pixel noise across the image axes ((sigma_px z / f)^2 in x and y). An off-axis tag's depth
        error moves it sideways too (a tag 30 deg off-axis: half the depth error): modelling it along the
        optical axis instead made a static tag's lateral measurements look 10 sigma apart, and the filter
        read the depth noise as a velocity of ~0.2 m/s (a static occluder then timed out as moving)."""
        z = max(float(centroid_cam[2]), 1e-3)
        d = centroid_cam / z
        lateral = self.pixel_noise * z / self.intr.fx
        cam = self.depth_noise**2 * np.outer(d, d) + np.diag([lateral**2, lateral**2, 0.0])
        return pose.R_wc @ cam @ pose.R_wc.T + 1e-8 * np.eye(3)

    def observe(self, tag_id: int, eta_bar: np.ndarray, pose: CameraPose, t_s: float) -> None:
        """Fuse a detection: eta_bar (4,3) (u [px], v [px], z [m]) at t_s [s] seen from ``pose``."""
        e = np.asarray(eta_bar, dtype=float)
        cam = self.intr.backproject(e[:, :2], e[:, 2])
        world = pose.to_world(cam)
        R = self._measurement_cov(pose, cam.mean(axis=0))
        obj = self._objects.get(int(tag_id))
        if obj is None or obj.offsets.shape != world.shape:
            self._objects[int(tag_id)] = _Object(world, R, t_s, self.spec)
        else:
            obj.update(world, R, t_s)

    def forget(self, tag_id: int, t_s: float, why: str) -> None:
        if self._objects.pop(int(tag_id), None) is not None:
            self.forgotten.append((t_s, int(tag_id), why))

    def reanchor(self, R: np.ndarray, p: np.ndarray) -> None:
        """Move every object by x -> R x + p (the map's frame changed: dead-reckoned -> robot/state).

        The dead-reckoned anchors carry the odometry's drift, so their covariance is widened by
        ``REANCHOR_STD``: the next detections in the true frame take over at once."""
        for obj in self._objects.values():
            obj.kf.x[:3, 0] = R @ obj.kf.x[:3, 0] + p
            obj.kf.x[3:, 0] = R @ obj.kf.x[3:, 0]
            obj.kf.P = obj.kf.P + np.diag([REANCHOR_STD**2] * 3 + [(REANCHOR_STD / 1.0) ** 2] * 3)
            obj.offsets = obj.offsets @ R.T
            obj.n_seen = 1  # the offsets' running mean restarts too

    def _project(self, obj: _Object, pose: CameraPose, t_s: float, widen_unseen: bool):
        world, sigma = obj.corners_at(t_s, always_propagate=not widen_unseen)
        cam = pose.to_camera(world)
        moving = obj.moving() or not widen_unseen
        w = np.tile(pose.vector_to_camera(obj.velocity()) if moving else np.zeros(3), (4, 1))
        if np.any(cam[:, 2] <= 1e-3):
            return cam, None, w, moving, 0.0
        uv = self.intr.project_unchecked(cam)
        r_px = 0.0
        if widen_unseen and sigma > 0.0:
            r_px = min(
                self.spec.uncertainty_sigmas * sigma * self.intr.fx / float(cam[:, 2].min()), MAX_INFLATION_PX
            )
            uv = widen(uv, r_px)
        return cam, uv, w, moving, r_px

    def predict(
        self, seen: dict[int, np.ndarray], pose: CameraPose, t_s: float, exact: tuple[int, ...] = ()
    ) -> dict[int, Prediction]:
        """Predictions at t_s for every known tag not in ``seen`` ({id: measured eta_bar (4,3)}), with its
        reason unseen (counts ``missed`` frames for :meth:`expired`). Tags in ``exact`` (the target) are
        always propagated with their velocity estimate and never widened: their polygon is what the
        features are regulated on, not a keep-out zone."""
        out: dict[int, Prediction] = {}
        projected = {}
        for j, obj in self._objects.items():
            if j in seen:
                continue
            cam, uv, w, moving, r_px = self._project(obj, pose, t_s, widen_unseen=j not in exact)
            projected[j] = (cam, uv, w, moving, r_px)
        # polygons and depths of everything known this frame, for the cover test
        polys = {j: (e[:, :2], float(e[:, 2].mean())) for j, e in seen.items()}
        for j, (cam, uv, _w, _m, _r) in projected.items():
            if uv is not None:
                polys[j] = (uv, float(cam[:, 2].mean()))
        for j, (cam, uv, w, moving, r_px) in projected.items():
            obj = self._objects[j]
            age = max(0.0, t_s - obj.last_seen_s)
            if uv is None or not np.all(self.intr.in_image(uv, self._border_px(obj, cam))):
                reason = OUT_OF_VIEW
            else:
                reason = self._cover(j, uv, float(cam[:, 2].mean()), obj.size_m, polys) or MISSED
            if reason == MISSED:
                obj.missed_frames += 1
            if uv is None:
                continue  # behind the camera: kept, but nothing to hand the controller
            eta = np.column_stack((uv, cam[:, 2]))
            out[j] = Prediction(eta, w, age, moving, r_px, reason)
        return out

    def _border_px(self, obj: _Object, cam: np.ndarray) -> float:
        """How far inside the image [px] a predicted tag must lie to count as "should be detected": its
        quiet zone (one tag cell at its depth: a detector finds the tag by that white border, so a tag
        whose border is cut by the image edge is not found) + 3 sigma of the corner noise. Under the
        rig's calibration error a tag re-projected 0-1 px inside the border is truly just outside it; a
        ``missed`` there (four-static: 12 such frames of tag 4) would count toward forgetting a tag that
        simply sits at the edge of the view."""
        quiet_px = obj.size_m / TAG_CELLS * self.intr.fx / max(float(cam[:, 2].min()), 1e-3)
        return quiet_px + 3.0 * self.pixel_noise

    def expired(self, j: int, t_s: float) -> str | None:
        """Why an unseen occluder should be dropped now ("missed" / "moving_timeout"), or None to keep it."""
        obj = self._objects.get(int(j))
        if obj is None:
            return None
        if obj.missed_frames >= self.spec.forget_after_frames:
            return "missed"
        if obj.moving() and t_s - obj.last_seen_s > self.spec.moving_keep_s:
            return "moving_timeout"
        return None

    def _cover(self, j: int, uv: np.ndarray, z: float, size_m: float, polys: dict) -> str | None:
        """``covered_by:<k>`` for the nearest-depth known tag k in front of j whose polygon reaches j's
        quiet zone (one tag cell, in pixels at j's depth), else None."""
        quiet_px = size_m / TAG_CELLS * self.intr.fx / max(z, 1e-3)
        best = None
        for k, (poly_k, z_k) in polys.items():
            if k == j or z_k >= z:
                continue
            if polygon_distance(uv, poly_k) <= quiet_px and (best is None or z_k < best[1]):
                best = (k, z_k)
        return None if best is None else f"{COVERED}:{best[0]}"
