"""The camera model of common/camera.py written for CasADi, plus the numpy helpers the MPC needs.

Same conventions as :mod:`common.camera` (read it first): eta_bar = (u, v, z) in absolute pixels and
metres, centred coordinates ux = u - cx, uy = v - cy [px], normalised xn = ux / fx, yn = uy / fy, so
fx != fy is handled exactly. Inside the optimisation problems every pixel coordinate is *centred*
(ux, uy): the dual distance bound -xi - zeta of (17) is invariant to a common translation of both
point sets, and centred numbers (|ux| < 700) condition IPOPT better than absolute ones.

Rates (eq. (5), first two rows = eq. (21), third row = depth):
    du = fx (-vx/z + xn vz/z + xn yn wx - (1+xn^2) wy + yn wz) + fx/z w_x - ux/z w_z       # [px/s]
    dv = fy (-vy/z + yn vz/z + (1+yn^2) wx - xn yn wy - xn wz) + fy/z w_y - uy/z w_z       # [px/s]
    dz = -vz - yn z wx + xn z wy + w_z                                                     # [m/s]
"""

from __future__ import annotations

import numpy as np

from common.camera import CameraIntrinsics


def image_rates_ca(ux, uy, z, V, w, fx: float, fy: float):
    """Symbolic (du, dv) [px/s] of one point: centred pixel coordinates ux, uy [px], depth z [m]
    (a constant or symbol), twist V (6,) [m/s, rad/s], point velocity w (3,) [m/s] (camera frame)."""
    xn = ux / fx
    yn = uy / fy
    du = fx * (-V[0] / z + xn * V[2] / z + xn * yn * V[3] - (1 + xn * xn) * V[4] + yn * V[5])
    dv = fy * (-V[1] / z + yn * V[2] / z + (1 + yn * yn) * V[3] - xn * yn * V[4] - xn * V[5])
    du = du + fx / z * w[0] - ux / z * w[2]
    dv = dv + fy / z * w[1] - uy / z * w[2]
    return du, dv


def rates_np(eta_c: np.ndarray, V: np.ndarray, w: np.ndarray, fx: float, fy: float) -> np.ndarray:
    """Numeric eq. (5) for P points in centred coordinates: eta_c (P,3) = (ux, uy, z), V (6,), w (P,3)
    -> (P,3) rates [px/s, px/s, m/s]. Identical to common.camera.feature_rates (shifted by cx, cy)."""
    ux, uy, z = eta_c[:, 0], eta_c[:, 1], eta_c[:, 2]
    xn, yn = ux / fx, uy / fy
    du = fx * (-V[0] / z + xn * V[2] / z + xn * yn * V[3] - (1 + xn * xn) * V[4] + yn * V[5])
    dv = fy * (-V[1] / z + yn * V[2] / z + (1 + yn * yn) * V[3] - xn * yn * V[4] - xn * V[5])
    du = du + fx / z * w[:, 0] - ux / z * w[:, 2]
    dv = dv + fy / z * w[:, 1] - uy / z * w[:, 2]
    dz = -V[2] - yn * z * V[3] + xn * z * V[4] + w[:, 2]
    return np.column_stack((du, dv, dz))


def propagate_np(
    eta_c: np.ndarray, w: np.ndarray, V_seq: np.ndarray, dt: float, intr: CameraIntrinsics
) -> np.ndarray:
    """Explicit Euler (11) of P points over the twist sequence V_seq (N,6): returns (N+1,P,3) centred
    (ux, uy, z). Used for the fixed depths z(n|k) (after Remark 2) and for fallback predictions."""
    out = np.empty((V_seq.shape[0] + 1, eta_c.shape[0], 3))
    out[0] = eta_c
    for n in range(V_seq.shape[0]):
        out[n + 1] = out[n] + dt * rates_np(out[n], V_seq[n], w, intr.fx, intr.fy)
        # a point predicted to cross the image plane would flip the model's sign: keep z positive
        out[n + 1, :, 2] = np.maximum(out[n + 1, :, 2], 0.05)
    return out


def propagate_fixed_depth_np(
    uv_c: np.ndarray, w: np.ndarray, z_seq: np.ndarray, V_seq: np.ndarray, dt: float, intr: CameraIntrinsics
) -> np.ndarray:
    """The MPC's own prediction model: Euler (19c) of the image coordinates with the depths held at the
    parameters z_seq (N,P) [m]. uv_c (P,2) centred [px] -> (N+1,P,2) centred [px]."""
    out = np.empty((V_seq.shape[0] + 1, uv_c.shape[0], 2))
    out[0] = uv_c
    for n in range(V_seq.shape[0]):
        e = np.column_stack((out[n], z_seq[n]))
        out[n + 1] = out[n] + dt * rates_np(e, V_seq[n], w, intr.fx, intr.fy)[:, :2]
    return out


def centred(eta_bar: np.ndarray, intr: CameraIntrinsics) -> np.ndarray:
    """Absolute (u, v, z) -> centred (ux, uy, z)."""
    out = np.array(eta_bar, dtype=float, copy=True)
    out[:, 0] -= intr.cx
    out[:, 1] -= intr.cy
    return out


def dual_init(gamma: np.ndarray, lam: np.ndarray) -> tuple[np.ndarray, float, float]:
    """A feasible point of the dual (18) for point sets gamma (N0,2), lam (Nj,2) [px]: nu is the unit
    direction from the occluder's centroid to the target's (shrunk to stay interior), xi and zeta the
    smallest values with lambda = Gamma^T nu + xi 1 >= 0 and mu = -Lambda^T nu + zeta 1 >= 0."""
    d = gamma.mean(axis=0) - lam.mean(axis=0)
    norm = float(np.hypot(d[0], d[1]))
    nu = 0.9 * d / norm if norm > 1e-9 else np.array([0.9, 0.0])
    xi = -float(np.min(gamma @ nu))
    zeta = float(np.max(lam @ nu))
    return nu, xi, zeta
