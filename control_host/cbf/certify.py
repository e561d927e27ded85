"""Certification at the applied twist (margin model "bound", Remark 6): Delta_j depends on the twist held.

The rows of the first QP use Delta_j(V_nom); the certificate needs Delta_j(V) at the twist V returned. A kept
row that falls short at V is linearised there (a cutting plane) and (37) solved again, a few rounds
(docs/cbf-sampled-data.md, docs/cbf-ablation.md).
"""

from __future__ import annotations

import numpy as np

from control_host.cbf import kernel as cbf_kernel
from control_host.cbf import margin as cbf_margin
from control_host.cbf.qp import CERT_TOL

CERT_ROUNDS = 4  # QP re-solves with the margins of the applied twist before "uncertified"
MARGIN_BACKOFF = 0.05  # re-solves aim this fraction (+ 1 px^2/s) above the linearised Delta_j


class Frame:
    """One filter step's data in the kernel layout: groups of (target + occluders with as many points)."""

    def __init__(self, ids, groups):
        self.ids = ids  # occluder ids in row order
        self.groups = groups  # [(allp, n0, m, n, motion, sol, jac, out, pt)]

    def out(self) -> np.ndarray:
        return self.groups[0][7] if len(self.groups) == 1 else np.vstack([g[7] for g in self.groups])


class AppliedTwistCheck:
    """Mixin of CbfFilter: needs self._kprm and self._exact_qp (control_host/cbf/qp.py)."""

    def _margins_at(self, frame: Frame, v: np.ndarray) -> np.ndarray:
        """(M, OUT_COLS) copy of the rows with Delta, rhs and lhs at the twist v (the applied one)."""
        outs = []
        for allp, n0, m, n, motion, sol, jac, out, pt in frame.groups:
            o = out.copy()
            cbf_kernel.margins(allp, n0, m, n, v, self._kprm, motion, sol, jac, o, pt)
            outs.append(o)
        return outs[0] if len(outs) == 1 else np.vstack(outs)

    def _linearised(self, frame: Frame, out: np.ndarray, at: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Rows psi_0 + psi_1 V >= Delta(v) + dDelta/dV (V - v), normalised (kernel layout of out)."""
        K = cbf_kernel
        step = 1e-5  # [m/s, rad/s]
        d0 = at[:, K.DELTA]
        grad = np.empty((d0.shape[0], 6))
        e = v.copy()
        with np.errstate(invalid="ignore"):  # Delta = inf (no bootstrapped region): no slope, rhs inf
            if len(frame.groups) == 1:  # the usual frame: one scratch copy, no stacking
                allp, n0, m, n, motion, sol, jac, _out, pt = frame.groups[0]
                cbf_margin.margin_slopes(allp, n0, m, n, v, self._kprm, motion, sol, jac, out.copy(), pt,
                                         np.ascontiguousarray(d0), step, e, grad)  # fmt: skip
            else:
                for i in range(6):
                    e[i] += step
                    grad[:, i] = (self._margins_at(frame, e)[:, K.DELTA] - d0) / step
                    e[i] = v[i]
        grad = np.where(np.isfinite(grad), grad, 0.0)
        work = out.copy()
        row = out[:, K.PSI1 : K.PSI1 + 6] - grad
        nrm = np.linalg.norm(row, axis=1)
        sc = np.where(nrm > 1e-12, nrm, 1.0)
        work[:, K.ROW : K.ROW + 6] = row / sc[:, None]
        # backoff: Delta is convex-like in V, so its tangent lies below it and a solution exactly on the
        # tangent would fall short of Delta(V) by the curvature; aim MARGIN_BACKOFF above it
        work[:, K.RHS] = (d0 * (1.0 + MARGIN_BACKOFF) + 1.0 - grad @ v - out[:, K.PSI0]) / sc
        return work

    def _at_applied(self, frame, out, v, v_nom, relaxed, flags):
        """Delta_j depends on the twist held (margin model "bound"): the rows of the first solve use
        Delta_j(V_nom), the certificate needs Delta_j(V) at the twist V returned. A kept row that falls short
        at V is linearised at V (a cutting plane aimed MARGIN_BACKOFF above the tangent, because Delta is
        convex-like in V) and the QP solved again exactly with all cuts kept, up to CERT_ROUNDS; the caller
        flags ``uncertified`` if a kept row still falls short. (Lowering Delta_j(V_nom) to Delta_j(V) when the
        filter slows the camera rides ~2 px closer -- 25.1 vs 27.3 px in three-static -- but the cutting-plane
        rounds it needs cost 3.5x in the bench; docs/cbf-ablation.md.) Returns (v, rows evaluated at v)."""
        K = cbf_kernel
        keep = np.ones(out.shape[0], dtype=bool)
        keep[relaxed] = False
        at = self._margins_at(frame, v)
        cut_rows: list[np.ndarray] = []  # the kept rows, then the cuts (built only when a round runs)
        cut_rhs: list[np.ndarray] = []
        for _ in range(CERT_ROUNDS):
            short = keep & (at[:, K.ROW : K.ROW + 6] @ v - at[:, K.RHS] < -CERT_TOL)
            if not short.any():
                break
            work = self._linearised(frame, out, at, v)
            if not np.all(np.isfinite(work[short, K.RHS])):  # a margin that could not be evaluated
                break
            if not cut_rows:
                cut_rows.append(out[keep, K.ROW : K.ROW + 6])
                cut_rhs.append(out[keep, K.RHS])
            cut_rows.append(work[short, K.ROW : K.ROW + 6])
            cut_rhs.append(work[short, K.RHS])
            v2 = self._exact_qp(np.vstack(cut_rows), np.concatenate(cut_rhs), v_nom)
            if v2 is None:
                break
            flags.append("margin_resolve")
            v, at = v2, self._margins_at(frame, v2)
        return v, at
