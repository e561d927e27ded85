"""CBF-QP safety filter of eq. (37): the velocity closest to V_mpc that keeps every occluder away.

For each occluder j (points eta_bar_j, target eta_bar_0, both (N,3) = (u [px], v [px], z [m])):

    h_j     = h_tilde_j - (d_min^2 + delta1 + delta2)                                 # eq. (32), [px^2]
    psi_1j  = dF/deta J_j                                          # eq. (33b), [px^2 per (m/s, rad/s)]
    psi_0j  = gamma h_j - W sqrt(N0 + Nj) || dF/deta S_j ||        # (33a), velocity_model = "paper"
    psi_0j  = gamma h_j - dF/deta S_j w_hat - sum_p |dF/deta_p Sbar_p| W_p     # velocity_model = "estimated"
    V_cbf   = argmin ||V - V_mpc||^2  s.t.  psi_0j + psi_1j V >= Delta_j(V),  L V <= l (robot limits)

"estimated" (issue 15): the EKF's w_hat of every point is a known motion (hdot = dF/deta (J V - S w_hat)
+ error); W_p = w_error + w_sigma sigma_p bounds only the estimation error of point p (sigma_p: the EKF's
velocity standard deviation). "paper": Theorem 3's scalar W for every point, as in the paper.

Deviation from the paper, on purpose: eq. (32) subtracts delta1^2 + delta2^2, but the proof of (34) only
bounds delta1 |alpha|^2 <= delta1 (|alpha| <= 1), so h >= 0 => d >= d_min needs delta1 + delta2; with the
squares there are configurations with h >= 0 and d < d_min (tests/common/test_geometry.py shows one).

Nonsmooth case (eq. 31): h_tilde is C1 (unique minimiser, eta-independent feasible set, Danskin), so all
encapsulating active sets give the same gradient and one constraint per occluder is exactly (37).

Sampled-data margin Delta_j (Remark 6), ``margin_model``: "bound" (default) -- a proven bound on how far
hdot + gamma h can fall during the zero-order hold of the *applied* twist (control_host/cbf/margin.py,
docs/cbf-sampled-data.md): the rows are built at V_nom, and a solution V != V_nom is re-checked with
Delta_j(V); if a row fails the QP is solved again with the larger margins (a few rounds), else the step is
flagged ``uncertified``. "heuristic": the old T (2 gamma |theta| s + 2 s^2) at V_nom (not a bound; kept
for the ablation). "none": 0. ``margin`` > 0 overrides with a constant.

Robot limits (control_host/limits.py): the norm balls |v| <= linear_max, |omega| <= angular_max as a
polyhedral inner approximation (26 rows each), tightened by the per-axis v_max: the twist returned keeps
them, so it is the twist the QP certified; core.py sends it unchanged (or a stop).

Incompatible rows (many occluders): when no twist keeps every row, the rows are ranked by urgency (time to
reach h = 0 at the nominal twist, then h) and the most urgent ones that can be kept together are kept
exactly while the least urgent are relaxed by the minimum (squared) amount (flag ``relaxed``; the result's
``certified`` says which rows hold). Only if not even the most urgent row alone can be kept (with the
limits) is every row relaxed (flag ``infeasible``). V_mpc is never passed through.

Rows are normalised by |psi_1j| (so "holds to 1e-6" is in twist units). Solved with OSQP (one problem
per constraint count, set up once, then update() + warm start, eps 1e-10, polish); if OSQP does not
certify a solution whose constraints hold to 1e-7, quadprog settles (37) exactly (``qp_fallback``). Never
raises on a bad state: non-finite or malformed input -> zero velocity flagged ``nonfinite``. V_nom is
returned unchanged (no QP) when it already satisfies every row and limit; when it violates one row only and
that row's projection keeps the others and the limits, the projection is returned (``closed_form``).

Speed (docs/benchmarks.md ``## cbf``): h, psi, Delta and the rows are computed by one implementation,
control_host/cbf/kernel.py (numba-compiled; plain Python if numba is missing). The usual frame (target and
M occluders with as many points, last frame's supports) is one compiled call (supports that moved are found
by the kernel's exhaustive search); pairs it cannot solve, and every pair on the reference path
(``use_kernel`` False), get their relaxed distance from common/relaxed_solver.py. Both paths check supports
with the one support KKT system, common/support_kkt.py. Two paths, no more: the kernel and that reference.
Modules: the distances control_host/cbf/distances.py, the point motions control_host/cbf/motion.py, the QP
solves and the relaxation control_host/cbf/qp.py, the margin control_host/cbf/margin.py and the re-check at
the applied twist control_host/cbf/certify.py; this one validates the input, builds the rows and certifies.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping

import numpy as np

from common.camera import CameraIntrinsics
from common.errors import InvalidArgumentError
from control_host.cbf import kernel as cbf_kernel
from control_host.cbf import margin as cbf_margin
from control_host.cbf.certify import AppliedTwistCheck, Frame
from control_host.cbf.distances import RelaxedDistances
from control_host.cbf.motion import PointMotions
from control_host.cbf.params import MARGIN_MODELS, VELOCITY_MODELS, CbfParams, CbfResult, PointMotion
from control_host.cbf.qp import CERT_TOL, MAX_ABS_TWIST, QpSolve, _Qp, _twist_reach
from control_host.limits import limit_rows

FEAS_TOL = 1e-9  # V_nom counts as feasible if each normalised constraint holds to this [velocity units]


def _check_points(a: np.ndarray, name: str) -> None:
    if a.ndim != 2 or a.shape[1] != 3 or a.shape[0] == 0:
        raise InvalidArgumentError(name, f"expected shape Nx3 (u, v, z), got {a.shape}")
    if not math.isfinite(float(np.abs(a).sum())):
        raise InvalidArgumentError(name, "contains NaN or inf")
    if float(a[:, 2].min()) <= 0.0:
        raise InvalidArgumentError(name, "depth z must be > 0")


class CbfFilter(RelaxedDistances, QpSolve, PointMotions, AppliedTwistCheck):
    """Stateful (warm starts) safety filter; one instance per controller."""

    def __init__(self, params: CbfParams, intrinsics: CameraIntrinsics):
        self.params = params
        self.intrinsics = intrinsics
        self._lim_rows, self._lim = limit_rows(params.linear_max, params.angular_max, params.v_max)
        self._twist_reach = _twist_reach(params)
        self._qps: dict[int, _Qp] = {}
        self._theta: dict[int, np.ndarray] = {}  # warm start of the distance QPs, per occluder id
        self._support: dict[int, np.ndarray] = {}  # last supports (2, N) per occluder id
        self._v_prev = np.zeros(6)
        self._paper_motions: dict[int, np.ndarray] = {}
        self._paper_stacked: dict[int, np.ndarray] = {}
        fx, fy = intrinsics.fx, intrinsics.fy
        C = np.zeros((9, 12))  # rows: features (1/z, u_x/z, u_y/z, u_x u_y, u_x^2, u_y^2, u_x, u_y, 1)
        C[0, 0], C[1, 2], C[3, 3], C[4, 4], C[8, 4], C[7, 5] = -fx, 1.0, 1.0 / fy, -1.0 / fx, -fx, fx / fy
        C[0, 7], C[2, 8], C[5, 9], C[8, 9], C[3, 10], C[6, 11] = -fy, 1.0, 1.0 / fy, fy, -1.0 / fx, -fy / fx
        self._jcoef = C  # Jbar of eq. (21) = features @ C (u-row columns 0-5, v-row 6-11)
        p = params
        self._kprm = np.array([intrinsics.cx, intrinsics.cy, p.delta1, p.delta2, p.h_offset, p.gamma, p.W,
                               p.margin, p.sample_period_s, fx, fy,
                               float(MARGIN_MODELS[::-1].index(p.margin_model)),  # none 0, heuristic 1, bound 2
                               float(VELOCITY_MODELS.index(p.velocity_model))])  # fmt: skip
        self._kbuf: dict[tuple[int, int, int], tuple] = {}
        self._ksup: dict[tuple[int, int, int], list] = {}  # support arrays last copied into the buffer
        self.use_kernel = cbf_kernel.AVAILABLE  # False: distances from common.geometry, rows uncompiled too
        cbf_kernel.warm_up()  # compile / load the kernels now, not in the first control period

    def _qp(self, n_cons: int) -> _Qp:
        if n_cons not in self._qps:
            self._qps[n_cons] = _Qp(n_cons, self._lim_rows, self._lim, self.params)
        return self._qps[n_cons]

    def filter(
        self,
        v_nominal,
        target,
        occluders: Mapping[int, np.ndarray],
        target_motion: PointMotion | None = None,
        occluder_motion: Mapping[int, PointMotion] | None = None,
    ) -> CbfResult:
        """Filter the nominal twist (6,) [m/s, rad/s] given the target (N0,3) and occluders {id: (Nj,3)}.

        target_motion / occluder_motion: the estimator's point velocities (used by velocity_model
        "estimated"; missing ones count as w_hat = 0 with the configured error bound w_error)."""
        t0 = time.perf_counter()
        try:
            v_nom = np.array(v_nominal, dtype=float).reshape(6)
            total = float(np.abs(v_nom).sum())  # one reduction: NaN, inf and absurd values all fail it
            if not (math.isfinite(total) and total <= MAX_ABS_TWIST):
                raise InvalidArgumentError("v_nominal", f"contains NaN, inf or |v| > {MAX_ABS_TWIST:g}")
            tgt = np.asarray(target, dtype=float)
            occ = {int(k): np.asarray(v, dtype=float) for k, v in dict(occluders).items()}
            ids = sorted(occ)
            parts = [tgt] + [occ[j] for j in ids]
            try:  # the usual case, checked in one pass; on failure name the offending argument
                allp = np.concatenate(parts)
                good = (
                    allp.ndim == 2 and allp.shape[1] == 3 and all(a.ndim == 2 and a.shape[0] for a in parts)
                )
                good = good and math.isfinite(float(np.abs(allp).sum())) and float(allp[:, 2].min()) > 0.0
            except ValueError:
                good = False
            if not good:
                _check_points(tgt, "target")
                for j in ids:
                    _check_points(occ[j], f"occluders[{j}]")
            if self.params.velocity_model == "paper":  # w_hat = 0, W_p = W: one array for all points
                mt = self._paper_motion(tgt.shape[0])
                mo = {j: self._paper_motion(occ[j].shape[0]) for j in ids}
            else:
                om = dict(occluder_motion or {})
                mt = self._motion(tgt.shape[0], target_motion, "target_motion")
                mo = {j: self._motion(occ[j].shape[0], om.get(j), f"occluder_motion[{j}]") for j in ids}
        except (InvalidArgumentError, ValueError, TypeError) as exc:
            reason = exc.argument if isinstance(exc, InvalidArgumentError) else "v_nominal"
            return self._zero(("nonfinite", f"bad_{reason}"), t0)
        try:
            return self._filter(v_nom, tgt, occ, ids, mt, mo, t0, allp if good else None)
        except Exception as exc:  # never raise on a bad state: a stop is the safe answer
            return self._zero(("nonfinite", f"filter_error:{type(exc).__name__}"), t0)

    # -- rows -----------------------------------------------------------------------------------------
    def _frame(self, v_nom, tgt, occ, ids, mt, mo, stacked=None) -> tuple[Frame, int]:
        """Relaxed distances and rows of every occluder at V_nom; returns the frame and the kernel's
        screen code (0 V_nom keeps all, 1 closed form in self._vout, 2 QP needed). stacked: the target
        and the occluders in ids order, already concatenated (and checked) by filter()."""
        K = cbf_kernel
        n0 = tgt.shape[0]
        shapes = {occ[j].shape[0] for j in ids}
        if len(shapes) == 1:
            parts = [ids]
        else:  # mixed point counts: one group per occluder
            parts = [[j] for j in ids]
        groups = []
        for part in parts:
            m, n = len(part), occ[part[0]].shape[0]
            if stacked is not None and len(parts) == 1:
                allp = stacked
            else:
                allp = np.concatenate([tgt] + [occ[j] for j in part])
            if self.params.velocity_model == "paper":  # the same rows for every point: one cached array
                motion = self._paper_motion_stacked(n0 + m * n)
            else:
                motion = np.concatenate([mt] + [mo[j] for j in part])
            key = (m, n0, n)
            if key not in self._kbuf:
                self._kbuf[key] = (np.empty((m, 4 + n0 + n)), np.empty((n0 + m * n, 15)),
                                   np.empty((m, 2, max(n0, n))), np.empty((n0 + m * n, cbf_margin.PT_COLS)))  # fmt: skip
                self._ksup[key] = [None] * m
            sol, jac, _sup, pt = self._kbuf[key]
            sol = sol.copy() if len(parts) > 1 else sol
            out = np.empty((m, K.OUT_COLS))
            self._distances(allp, tgt, n0, m, n, part, key, sol)
            groups.append(
                (
                    allp,
                    n0,
                    m,
                    n,
                    motion,
                    sol,
                    jac.copy() if len(parts) > 1 else jac,
                    out,
                    pt.copy() if len(parts) > 1 else pt,
                )
            )
        for allp, n0_, m, n, motion, sol, jac, out, pt in groups:
            K.rows(allp, n0_, m, n, self._jcoef, self._kprm, motion, sol, jac, out)
            K.margins(allp, n0_, m, n, v_nom, self._kprm, motion, sol, jac, out, pt)
        frame = Frame(ids, groups)
        allout = frame.out()
        code, _ = K.screen(len(ids), v_nom, allout, self._lim_rows, self._lim, self.params.closed_form,
                           FEAS_TOL, self._vout)  # fmt: skip
        if code == -1:
            raise FloatingPointError("non-finite CBF constraint")
        return frame, code

    # -- the QP ---------------------------------------------------------------------------------------
    def _filter(self, v_nom, tgt, occ, ids, mt, mo, t0, stacked=None) -> CbfResult:
        K = cbf_kernel
        flags: list[str] = []
        self._forget_gone(occ)
        self._vout = np.empty(6)
        if not ids:
            v = v_nom
            if not K.in_limits(v_nom, self._lim_rows, self._lim, 0.0):
                v = self._exact_qp(np.zeros((0, 6)), np.zeros(0), v_nom)
                flags.append("bounded")
                if v is None:
                    return self._zero(("nonfinite", "solver_failed"), t0)
            self._v_prev = v.copy()
            return CbfResult(v.copy(), {}, {}, False, False, tuple(flags), time.perf_counter() - t0)
        frame, code = self._frame(v_nom, tgt, occ, ids, mt, mo, stacked)
        out = frame.out()
        infeasible = False
        relaxed: list[int] = []
        if code == 0:
            v = v_nom.copy()
        elif code == 1:
            v = self._vout.copy()
            flags += ["closed_form"]
        else:
            v, infeasible, relaxed = self._solve_qp(out, v_nom, flags)
            if v is None:
                return self._zero(
                    ("infeasible", "solver_failed"), t0, dict(zip(ids, out[:, K.H].tolist(), strict=True))
                )
        at = out
        if code != 0 and self.params.margin <= 0.0 and self.params.margin_model == "bound":
            v, at = self._at_applied(frame, out, v, v_nom, relaxed, flags)
        rows = at[:, K.ROW : K.ROW + 6]
        resid = rows @ v - at[:, K.RHS]
        certified = dict(zip(ids, (resid >= -CERT_TOL).tolist(), strict=True))
        if not all(certified.values()) and not relaxed and not infeasible:
            flags.append("uncertified")
        if relaxed:
            flags.append("relaxed")
        if infeasible:
            flags.append("infeasible")
        tight = (out[:, K.ROW : K.ROW + 6] @ v - out[:, K.RHS] <= 1e-7) | (resid <= 1e-4)
        active = dict(zip(ids, tight.tolist(), strict=True)) if code != 0 else dict.fromkeys(ids, False)
        if True in active.values():
            flags.append("active")
        if code == 2 and bool((self._lim_rows @ v >= self._lim - 1e-9).any()):
            flags.append("bounded")
        self._v_prev = v.copy()
        cols = at.T.tolist()
        return CbfResult(
            v_cbf=v.copy(),
            h=dict(zip(ids, cols[K.H], strict=True)),
            active=active,
            infeasible=infeasible,
            nonfinite=False,
            flags=tuple(flags),
            solve_time_s=time.perf_counter() - t0,
            slack=dict(zip(ids, np.maximum(-resid, 0.0).tolist(), strict=True)),
            margin=dict(zip(ids, cols[K.DELTA], strict=True)),
            psi0=dict(zip(ids, cols[K.PSI0], strict=True)),
            psi1={j: at[k, K.PSI1 : K.PSI1 + 6].copy() for k, j in enumerate(ids)},
            certified=certified,
            robust=dict(zip(ids, cols[K.ROBUST], strict=True)),
        )

    def _zero(self, flags, t0, h=None) -> CbfResult:
        return CbfResult(
            v_cbf=np.zeros(6),
            h=h or {},
            active={},
            infeasible=False,
            nonfinite=True,
            flags=tuple(flags),
            solve_time_s=time.perf_counter() - t0,
        )
