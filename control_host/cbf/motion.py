"""Per-point motion for the CBF rows (33a): the paper's scalar bound or the estimator's w_hat and its error set.

"paper": w_hat = 0 and |w| <= W for every point (Theorem 3). "estimated" (issue 15): the EKF's w_hat is a
known motion and only its error is bounded, by a ball W_p (w_error, plus w_sigma sigma_p with only the std)
and, with the EKF's covariance, the w_sigma-sigma ellipsoid Q. Rows in the kernel layout
(control_host/cbf/margin.py MOTION_COLS): w_hat (3) [m/s], W_p [m/s], Q11, Q22, Q33, Q12, Q13, Q23 [m^2/s^2].
"""

from __future__ import annotations

import numpy as np

from common.errors import InvalidArgumentError
from control_host.cbf import margin as cbf_margin
from control_host.cbf.params import PointMotion
from control_host.cbf.qp import MAX_ABS_TWIST


class PointMotions:
    """Mixin of CbfFilter: needs self.params, self._paper_motions and self._paper_stacked (dicts)."""

    def _paper_motion(self, n_pts: int) -> np.ndarray:
        if n_pts not in self._paper_motions:
            m = np.zeros((n_pts, cbf_margin.MOTION_COLS))
            m[:, 3] = self.params.W
            m.flags.writeable = False
            self._paper_motions[n_pts] = m
        return self._paper_motions[n_pts]

    def _paper_motion_stacked(self, n_pts: int) -> np.ndarray:
        """The paper's rows for a whole stacked frame, writeable (the compiled kernels take writeable
        arrays; they only read it), cached per point count."""
        if n_pts not in self._paper_stacked:
            self._paper_stacked[n_pts] = self._paper_motion(n_pts).copy()
        return self._paper_stacked[n_pts]

    def _motion(self, n_pts: int, motion: PointMotion | None, name: str) -> np.ndarray:
        """(n_pts, MOTION_COLS) per point for the kernel: w_hat [m/s], the ball radius W_p [m/s] and the
        ellipsoid Q [m^2/s^2] of the error set (control_host/cbf/margin.py point_hold).

        With the EKF's covariance (w_cov): W_p = w_error, Q = w_sigma^2 cov (the w_sigma-sigma ellipsoid);
        with only its std (w_std): W_p = w_error + w_sigma sigma_p; with neither: W_p = w_error."""
        p = self.params
        out = np.zeros((n_pts, cbf_margin.MOTION_COLS))
        if p.velocity_model == "paper" or motion is None:  # nothing known: the paper's bound
            out[:, 3] = p.W
            return out
        w = np.asarray(motion.w_hat, dtype=float)
        if (
            w.shape != (n_pts, 3)
            or not np.all(np.isfinite(w))
            or float(np.abs(w).max(initial=0.0)) > MAX_ABS_TWIST
        ):
            raise InvalidArgumentError(name, f"w_hat must be finite ({n_pts},3) [m/s], got shape {w.shape}")
        out[:, :3] = w
        out[:, 3] = p.w_error
        sd = None
        if motion.w_cov is not None:
            cov = np.asarray(motion.w_cov, dtype=float)
            if cov.shape != (n_pts, 3, 3) or not np.all(np.isfinite(cov)):
                raise InvalidArgumentError(name, f"w_cov must be finite ({n_pts},3,3) [m^2/s^2]")
            cov = 0.5 * (cov + cov.transpose(0, 2, 1))
            ev = np.linalg.eigvalsh(cov)
            if float(ev.min(initial=0.0)) < -1e-12:
                raise InvalidArgumentError(name, "w_cov must be positive semidefinite")
            k2 = p.w_sigma**2
            out[:, 4], out[:, 5], out[:, 6] = k2 * cov[:, 0, 0], k2 * cov[:, 1, 1], k2 * cov[:, 2, 2]
            out[:, 7], out[:, 8], out[:, 9] = k2 * cov[:, 0, 1], k2 * cov[:, 0, 2], k2 * cov[:, 1, 2]
            sd = np.sqrt(np.maximum(ev[:, -1], 0.0))
        elif motion.w_std is not None:
            sd = np.asarray(motion.w_std, dtype=float).reshape(-1)
            if sd.shape != (n_pts,) or not np.all(np.isfinite(sd)) or float(sd.min(initial=0.0)) < 0.0:
                raise InvalidArgumentError(name, f"w_std must be ({n_pts},) finite >= 0 [m/s]")
            out[:, 3] += p.w_sigma * sd
        if sd is not None:
            # an estimate that has not converged (a new track: the EKF's prior is wide) is not used: those
            # points fall back to the paper's model (w_hat = 0, |w| <= W)
            loose = sd > p.w_trust_std
            out[loose, :] = 0.0
            out[loose, 3] = p.W
        return out
