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
M occluders with as many points, last frame's supports) is one compiled call; pairs whose supports moved
(and every pair on the numpy reference path, ``use_kernel`` False) get their relaxed distance from
control_host/cbf/support.py (all pairs' supports checked in one vectorised pass, semismooth Newton) and
common/relaxed_distance.py (cold quadprog supports). Two paths, no more: the kernel and that reference.
Modules: the distances control_host/cbf/distances.py, the QP solves and the relaxation
control_host/cbf/qp.py, the margin control_host/cbf/margin.py; this one builds the rows and certifies.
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
from control_host.cbf.distances import RelaxedDistances
from control_host.cbf.params import MARGIN_MODELS, VELOCITY_MODELS, CbfParams, CbfResult, PointMotion
from control_host.cbf.qp import CERT_TOL, MAX_ABS_TWIST, QpSolve, _Qp, _twist_reach
from control_host.limits import limit_rows

FEAS_TOL = 1e-9  # V_nom counts as feasible if each normalised constraint holds to this [velocity units]
CERT_ROUNDS = 4  # QP re-solves with the margins of the applied twist before "uncertified"
MARGIN_BACKOFF = 0.05  # re-solves aim this fraction (+ 1 px^2/s) above the linearised Delta_j


def _check_points(a: np.ndarray, name: str) -> None:
    if a.ndim != 2 or a.shape[1] != 3 or a.shape[0] == 0:
        raise InvalidArgumentError(name, f"expected shape Nx3 (u, v, z), got {a.shape}")
    if not math.isfinite(float(np.abs(a).sum())):
        raise InvalidArgumentError(name, "contains NaN or inf")
    if float(a[:, 2].min()) <= 0.0:
        raise InvalidArgumentError(name, "depth z must be > 0")


class _Frame:
    """One filter step's data in the kernel layout: groups of (target + occluders with as many points)."""

    def __init__(self, ids, groups):
        self.ids = ids  # occluder ids in row order
        self.groups = groups  # [(allp, n0, m, n, motion, sol, jac, out, pt)]

    def out(self) -> np.ndarray:
        return self.groups[0][7] if len(self.groups) == 1 else np.vstack([g[7] for g in self.groups])


class CbfFilter(RelaxedDistances, QpSolve):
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

    # -- input ----------------------------------------------------------------------------------------
    def _paper_motion(self, n_pts: int) -> np.ndarray:
        if n_pts not in self._paper_motions:
            m = np.zeros((n_pts, cbf_margin.MOTION_COLS))
            m[:, 3] = self.params.W
            m.flags.writeable = False
            self._paper_motions[n_pts] = m
        return self._paper_motions[n_pts]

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
            return self._filter(v_nom, tgt, occ, ids, mt, mo, t0)
        except Exception as exc:  # never raise on a bad state: a stop is the safe answer
            return self._zero(("nonfinite", f"filter_error:{type(exc).__name__}"), t0)

    # -- rows -----------------------------------------------------------------------------------------
    def _frame(self, v_nom, tgt, occ, ids, mt, mo) -> tuple[_Frame, int]:
        """Relaxed distances and rows of every occluder at V_nom; returns the frame and the kernel's
        screen code (0 V_nom keeps all, 1 closed form in self._vout, 2 QP needed)."""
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
            allp = np.concatenate([tgt] + [occ[j] for j in part])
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
        frame = _Frame(ids, groups)
        allout = frame.out()
        code, _ = K.screen(len(ids), v_nom, allout, self._lim_rows, self._lim, self.params.closed_form,
                           FEAS_TOL, self._vout)  # fmt: skip
        if code == -1:
            raise FloatingPointError("non-finite CBF constraint")
        return frame, code

    def _margins_at(self, frame: _Frame, v: np.ndarray) -> np.ndarray:
        """(M, OUT_COLS) copy of the rows with Delta, rhs and lhs at the twist v (the applied one)."""
        outs = []
        for allp, n0, m, n, motion, sol, jac, out, pt in frame.groups:
            o = out.copy()
            cbf_kernel.margins(allp, n0, m, n, v, self._kprm, motion, sol, jac, o, pt)
            outs.append(o)
        return outs[0] if len(outs) == 1 else np.vstack(outs)

    def _linearised(self, frame: _Frame, out: np.ndarray, at: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Rows psi_0 + psi_1 V >= Delta(v) + dDelta/dV (V - v), normalised (kernel layout of out)."""
        K = cbf_kernel
        step = 1e-5  # [m/s, rad/s]
        d0 = at[:, K.DELTA]
        grad = np.empty((d0.shape[0], 6))
        e = v.copy()
        with np.errstate(invalid="ignore"):  # Delta = inf (no bootstrapped region): no slope, rhs inf
            if len(frame.groups) == 1:  # the usual frame: one scratch copy, no stacking
                allp, n0, m, n, motion, sol, jac, _out, pt = frame.groups[0]
                o = out.copy()
                for i in range(6):
                    e[i] += step
                    K.margins(allp, n0, m, n, e, self._kprm, motion, sol, jac, o, pt)
                    grad[:, i] = (o[:, K.DELTA] - d0) / step
                    e[i] = v[i]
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
        cut_rows, cut_rhs = [out[keep, K.ROW : K.ROW + 6]], [out[keep, K.RHS]]
        for _ in range(CERT_ROUNDS):
            short = keep & (at[:, K.ROW : K.ROW + 6] @ v - at[:, K.RHS] < -CERT_TOL)
            if not short.any():
                break
            work = self._linearised(frame, out, at, v)
            if not np.all(np.isfinite(work[short, K.RHS])):  # a margin that could not be evaluated
                break
            cut_rows.append(work[short, K.ROW : K.ROW + 6])
            cut_rhs.append(work[short, K.RHS])
            v2 = self._exact_qp(np.vstack(cut_rows), np.concatenate(cut_rhs), v_nom)
            if v2 is None:
                break
            flags.append("margin_resolve")
            v, at = v2, self._margins_at(frame, v2)
        return v, at

    # -- the QP ---------------------------------------------------------------------------------------
    def _filter(self, v_nom, tgt, occ, ids, mt, mo, t0) -> CbfResult:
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
        frame, code = self._frame(v_nom, tgt, occ, ids, mt, mo)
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
