"""Classic image-based visual servoing: V = -lambda L^+ e (Chaumette & Hutchinson; ViSP, Corke's toolboxes).

The feature vector s stacks the target's four corners (u, v) [px]; e = s - s* with s* the desired
corners. L is the (8,6) image interaction matrix of eq. (21), J_bar of every corner, evaluated at the
*measured* features with the *measured* depths (ViSP's ``vpServo::CURRENT`` interaction). The law makes
e decay exponentially, e' = -lambda e, where L L^+ = I; it knows nothing about occluders, which is why
it is the paper-independent baseline that drives occluders across the target.

Twist bounds: the result is scaled *uniformly* (direction preserved) so that every component is within
``v_max`` -- clipping components one by one would change the direction and break the decay of e.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.camera import CameraIntrinsics, image_interaction_matrix
from common.validation import as_array, positive


@dataclass(frozen=True)
class IbvsResult:
    """One IBVS step."""

    twist: np.ndarray  # (6,) camera twist (vx, vy, vz, wx, wy, wz) [m/s, rad/s]
    error_px: np.ndarray  # (8,) e = s - s* [px]
    scaled: bool  # the twist was scaled down to respect v_max
    rank: int  # numerical rank of L (6 for four non-degenerate corners)


def scale_to_bounds(twist: np.ndarray, v_max: np.ndarray | None) -> tuple[np.ndarray, bool]:
    """Scale ``twist`` uniformly so that |twist_i| <= v_max_i for all i. Returns (twist, was_scaled)."""
    if v_max is None:
        return twist, False
    ratio = np.max(np.abs(twist) / np.asarray(v_max, dtype=float))
    if ratio > 1.0:
        return twist / ratio, True
    return twist, False


class Ibvs:
    """V = -lambda L^+ (s - s*) with L from the measured corners and depths.

    Args:
        intrinsics: camera intrinsics (the interaction matrix uses fx, fy, cx, cy).
        desired_px: (4,2) desired target corners s*, TL TR BR BL [px].
        gain: lambda [1/s].
        v_max: (6,) twist bound [m/s, rad/s] or None.
    """

    def __init__(self, intrinsics: CameraIntrinsics, desired_px, gain: float, v_max=None):
        self.intrinsics = intrinsics
        self.desired = as_array(desired_px, "desired_px", (4, 2))
        self.gain = positive(gain, "gain")
        self.v_max = None if v_max is None else as_array(v_max, "v_max", (6,))

    def step(self, target_eta_bar) -> IbvsResult:
        """One control step from the target's augmented state (4,3) = (u, v, z) per corner [px, px, m]."""
        eta = as_array(target_eta_bar, "target_eta_bar", (4, 3))
        L = image_interaction_matrix(eta, self.intrinsics).reshape(8, 6)  # d s/dt = L V  [px/s]
        e = (eta[:, :2] - self.desired).reshape(8)  # [px]
        # Moore-Penrose pseudo-inverse by SVD; rcond guards the (rare) coplanar-degenerate case.
        L_pinv = np.linalg.pinv(L, rcond=1e-9)
        twist = -self.gain * (L_pinv @ e)
        twist, scaled = scale_to_bounds(twist, self.v_max)
        rank = int(np.linalg.matrix_rank(L))
        return IbvsResult(twist=twist, error_px=e, scaled=scaled, rank=rank)
