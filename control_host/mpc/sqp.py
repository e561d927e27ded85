"""Gauss-Newton SQP for the ``fast`` formulation of problem (19)+(20) (control_host/mpc/problem.py).

Why: IPOPT costs ~1.5 ms per iteration on this 2-core machine whatever the problem size (MUMPS and
its own bookkeeping); 10-15 warm iterations miss the 8 ms goal. Here:

* The cost (19a) + p sum delta^2 is a sum of squares r(x)^T r(x): the Gauss-Newton Hessian
  2 J_r^T J_r is positive semidefinite (J_r over V only; the slack residuals add 2p I). The only
  constraint curvature kept is that of the convex ball ||nu||^2 <= 1 (2 y_ball I, y_ball from the
  previous QP). A tiny proximal term makes the QP strictly convex in xi, zeta. Each iteration is one
  dense strictly convex QP (control_host/mpc/qp.py: hot-started from the previous QP's active set,
  KKT-checked, quadprog when the guess is wrong).
* After every step the certificates are replaced by the *exact optimal* ones for the new V
  (control_host/mpc/certificates.py), so they never violate (19e)-(19g), (20), whatever the SQP's
  accuracy. The step is accepted by backtracking on f + rho * (FOV violation).
* Screening (deliberately inactive constraints, not a different problem): (occluder, stage) pairs
  whose exact bound exceeds d_min + SCREEN_MARGIN_PX are left out of the QP (their certificates are
  feasible with delta = 0, so their multipliers are zero at a KKT point of (19)); a pair enters as
  soon as it comes within the margin, and a rejected full step that carried left-out pairs below the
  margin is solved again with them. Far-from-active FOV rows / twist bounds are left out too (full
  QP re-solved if the reduced step violates one of them: control_host/mpc/screening.py).
* Worst cases (docs/benchmarks.md ## mpc): where an occluder is being passed the Gauss-Newton steps
  shrink geometrically (linear convergence); from the 3rd iteration on a full step that continues the
  previous one is extrapolated (to the merit parabola's minimiser and twice that, merit-checked:
  control_host/mpc/extrapolation.py).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from control_host.mpc.casadi_fn import FnBuffer
from control_host.mpc.certificates import exact_certificates
from control_host.mpc.extrapolation import EXTRAPOLATE_FROM_ITER, continues, step_factors
from control_host.mpc.problem import N0, Built, param_layout
from control_host.mpc.qp import StageShift, row_keys, solve_qp
from control_host.mpc.screening import eye_rows, satisfies, screen_rows

PROX_NU = 1e-2  # proximal weight on nu [1/unit^2]
PROX_XZ = 1e-6  # proximal weight on xi, zeta [1/px^2]
SCREEN_MARGIN_PX = 3.0  # a (occluder, stage) pair enters the QP when its bound is within this of d_min [px]
RESTRICT_MIN_PAIRS = 30  # from this many (occluder, stage) pairs on, trial points search near pairs only


@dataclass(frozen=True)
class _Step:
    """One QP step of the SQP at an iterate (see GaussNewtonSqp._qp_step)."""

    d: np.ndarray  # step in the QP's variables
    var: np.ndarray  # their indices in x
    xv: np.ndarray  # their values at the iterate
    lbx: np.ndarray
    ubx: np.ndarray
    ball_mult: np.ndarray  # (K,) multipliers of ||nu||^2 <= 1 of the QP's pairs
    max_mult: float  # largest |multiplier| (penalty parameter of the merit)
    active_keys: np.ndarray  # row keys active at the QP's solution
    hot: bool  # solved by the hot-started active set
    slope: float = 0.0  # directional derivative of the cost along d (grad . d)


@dataclass(frozen=True)
class SqpOutcome:
    x: np.ndarray
    iterations: int
    converged: bool
    status: str
    ball_mult: np.ndarray  # (M,N) multipliers of ||nu||^2 <= 1 (for the next warm start)
    active_keys: np.ndarray  # row keys (control_host/mpc_qp.row_keys) active in the last QP
    qp_hot: int = 0  # QPs solved by the hot-started active set (no quadprog call)


class GaussNewtonSqp:
    """One solver per built problem (index sets and constant pieces precomputed)."""

    def __init__(self, built: Built, d_min: float, max_iter: int = 15, tol_v: float = 3e-5):
        self.b, self.d_min, self.max_iter, self.tol_v = built, d_min, max_iter, tol_v
        self.gn, self.fr, self.geo = FnBuffer(built.gn, 2), FnBuffer(built.fr, 2), FnBuffer(built.geo, 2)
        self.gb = [FnBuffer(f, 2) for f in built.gb]
        self.pred = FnBuffer(built.predicted, 2)
        self.p_slack = built.slack_penalty
        self.N = built.idx_V.shape[0]
        self.M = len(built.occ_points)
        fov = built.idx_g_stage[0].ravel()
        self.fov_rows = fov
        self.blk_rows = built.idx_g_stage[1:]  # per occluder (N, width)
        offs = np.cumsum([0, N0 * self.N] + [nj * self.N for nj in built.occ_points])
        self.geo_cols = [slice(offs[k], offs[k + 1]) for k in range(self.M + 1)]
        self.uniform = self.M > 0 and len(set(built.occ_points)) == 1
        self.n_g = built.lbg.shape[0]
        x_blocks = [built.idx_V] + [built.idx_occ[j] for j in range(self.M)]
        self.shift_keys = StageShift(built.idx_g_stage, x_blocks, self.n_g, built.lbx.shape[0])
        # merit from the polished points (see _merit): weights of the residuals of (19a) and Remark 2
        cfg, N = built.cfg, self.N
        self.w_stage = np.sqrt(np.r_[np.full(N, cfg.q), cfg.q_terminal])  # stages 0..N
        self.sqrt_r = np.tile(np.sqrt(np.asarray(cfg.r)), N)  # vec(V) is stage-major (N, 6)
        lay = param_layout(N, built.occ_points)
        self.lay_tgt, self.lay_des = lay["tgt_uv"], lay["desired"]
        self.lay_occ = [lay[f"occ{j}_uv"] for j in range(self.M)]
        self.fov_lo, self.fov_hi = built.lbg[fov], built.ubg[fov]
        self._G = None  # the points of the last polished x (2, cols) [px]

    def points(self, x: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, list]:
        """The problem's own predictions at x: target (N+1, N0, 2) and per occluder (N+1, Nj, 2),
        centred [px], stage 0 the measurement (one CasADi call instead of two numpy Euler loops)."""
        G = self.geo(x, p)[0]
        N = self.N
        tgt = np.concatenate((p[self.lay_tgt].reshape(1, N0, 2), G[:, self.geo_cols[0]].T.reshape(N, N0, 2)))
        occ = [
            np.concatenate(
                (p[self.lay_occ[j]].reshape(1, nj, 2), G[:, self.geo_cols[j + 1]].T.reshape(N, nj, 2))
            )
            for j, nj in enumerate(self.b.occ_points)
        ]
        return tgt, occ

    def _polish(self, x: np.ndarray, p: np.ndarray, full: bool = True) -> np.ndarray:
        """Replace the certificates by the exact optimal ones for x's V (in place, returns x).

        ``full=False`` (trial points inside the SQP): a pair whose bound with its current nu (scaled
        into the unit ball) is already >= d_min + SCREEN_MARGIN_PX keeps that nu (xi, zeta
        recomputed, delta = 0: a valid certificate, and the exact distance is at least
        as large, so the pair is far either way: same delta, same screening, same iterates); only the
        others get the candidate search. Why: with 70 pairs (M = 10) the search is ~140 us per call,
        with the ~13 near ones ~55 us."""
        G = self._G = self.geo(x, p)[0]  # (2, cols); _merit uses it too
        if self.M == 0:
            return x
        N, M = self.N, self.M
        gam = G[:, self.geo_cols[0]].T.reshape(N, N0, 2)
        if self.uniform:  # all occluders with the same point count: one batched call
            nj = self.b.occ_points[0]
            lam = G[:, self.geo_cols[1].start : self.geo_cols[-1].stop].T.reshape(M * N, nj, 2)
            idx = self.b.idx_occ.reshape(M * N, 5)
            x[idx] = self._certify(np.tile(gam, (M, 1, 1)), lam, x[idx[:, :2]], full)
            return x
        for j, nj in enumerate(self.b.occ_points):
            lam = G[:, self.geo_cols[j + 1]].T.reshape(N, nj, 2)
            x[self.b.idx_occ[j]] = self._certify(gam, lam, x[self.b.idx_occ[j][:, :2]], full)
        return x

    def _final(self, x: np.ndarray, p: np.ndarray) -> np.ndarray:
        """The returned iterate: all certificates exact (dual bounds = exact distances), V unchanged."""
        return self._polish(x, p) if self.M * self.N >= RESTRICT_MIN_PAIRS else x

    def _certify(self, gam, lam, nu_old, full: bool) -> np.ndarray:
        """(S, 5) certificates (nu0, nu1, xi, zeta, delta) of S pairs (see _polish)."""
        S = gam.shape[0]
        if full or S < RESTRICT_MIN_PAIRS:
            return np.column_stack(exact_certificates(gam, lam, self.d_min))
        # a pair the last QP step moved has ||nu|| slightly off 1: scaled into the ball it stays valid
        nu_old = nu_old / np.maximum(1.0, np.sqrt(np.sum(nu_old * nu_old, axis=1)))[:, None]
        lo = np.min(np.einsum("spk,sk->sp", gam, nu_old), axis=1)
        hi = np.max(np.einsum("spk,sk->sp", lam, nu_old), axis=1)
        out = np.column_stack((nu_old, -lo, hi, np.zeros(S)))
        need = np.flatnonzero(lo - hi < self.d_min + SCREEN_MARGIN_PX)
        if need.shape[0]:
            out[need] = np.column_stack(exact_certificates(gam[need], lam[need], self.d_min))
        return out

    def _extrapolate(self, x1, phi1, f1, viol1, xv, d, var, lbx, ubx, p, rho, factors):
        """Longer steps along an accepted full QP step d while the merit keeps decreasing.

        Why, and which lengths: control_host/mpc/extrapolation.py. A longer step is accepted only if
        the merit is lower and no constraint gets more violated."""
        best, phi_best, f_best, viol_best = x1, phi1, f1, viol1
        for factor in factors:
            x_try = best.copy()
            x_try[var] = np.clip(xv + factor * d, lbx, ubx)
            self._polish(x_try, p, full=False)
            phi, f, viol = self._merit(x_try, p, rho)
            if not (phi < phi_best and viol <= max(viol1, 1e-9)):
                break
            best, phi_best, f_best, viol_best = x_try, phi, f, viol
        return best, f_best, viol_best

    def _merit(self, x, p, rho):
        """(f + rho viol, f, viol) at x, which must be the last polished x: f = (19a) + p sum delta^2
        from the polished target points, viol = FOV violation (19i) [px]. The occlusion rows need no
        check: the exact certificates satisfy them by construction (twist bounds: x is clipped).
        Why not CasADi's full g: at M = 10 it is ~750 rows per trial point, all satisfied."""
        b, N = self.b, self.N
        pts = self._G[:, self.geo_cols[0]].T.reshape(N, 2 * N0)  # stages 1..N, u0 v0 u1 v1 ...
        des = p[self.lay_des]
        r0 = self.w_stage[0] * (p[self.lay_tgt] - des)
        rn = self.w_stage[1:, None] * (pts - des[None, :])
        rv = self.sqrt_r * x[: 6 * N]
        dl = x[b.idx_occ[:, :, 4]]
        f = float(r0 @ r0 + np.sum(rn * rn) + rv @ rv + self.p_slack * np.sum(dl * dl))
        g = pts.ravel()
        viol = float(np.sum(np.maximum(self.fov_lo - g, 0.0)) + np.sum(np.maximum(g - self.fov_hi, 0.0)))
        return f + rho * viol, f, viol

    def _qp_step(self, x, p, near, ball, act_keys) -> _Step | str:
        """Build and solve the QP at x with the (occluder, stage) pairs ``near`` (K, 2); the error text
        if the linearised constraints are inconsistent."""
        b, N = self.b, self.N
        nV = 6 * N
        var = np.concatenate([b.idx_V.ravel()] + [b.idx_occ[j, n] for j, n in near])
        pair_rows = [self.blk_rows[j][n] for j, n in near]
        rows = np.concatenate([self.fov_rows] + pair_rows)
        ball_pos = self.fov_rows.shape[0] + np.cumsum([0] + [r_.shape[0] for r_ in pair_rows])[1:] - 2
        r, Jr, gf, Jgf = self.gn(x, p)  # residuals of (19a) and their Jacobian in V only
        r = r.ravel()
        nf, nv = self.fov_rows.shape[0], var.shape[0]
        gs = np.empty(rows.shape[0])
        gs[:nf] = gf.ravel()
        Jg_s = np.zeros((rows.shape[0], nv))
        Jg_s[:nf, :nV] = Jgf
        evaluated = {}
        at = nf
        for k, (j, n) in enumerate(near):  # only occluders with a near stage are evaluated
            if j not in evaluated:
                gj, Jj = self.gb[j](x, p)
                evaluated[j] = (gj.ravel(), Jj)
            gj, Jj = evaluated[j]
            w = self.blk_rows[j].shape[1]
            sl = slice(n * w, (n + 1) * w)
            gs[at : at + w] = gj[sl]
            Jg_s[at : at + w, :nV] = Jj[sl, :nV]
            Jg_s[at : at + w, nV + 5 * k : nV + 5 * k + 5] = Jj[sl, nV + 5 * n : nV + 5 * n + 5]
            at += w
        H = np.zeros((nv, nv))
        H[:nV, :nV] = 2.0 * Jr.T @ Jr
        grad = np.zeros(nv)
        grad[:nV] = 2.0 * Jr.T @ r
        hd = np.zeros(nv)
        for k, (j, n) in enumerate(near):
            base = nV + 5 * k
            hd[base : base + 2] = PROX_NU + 2.0 * ball[j, n]
            hd[base + 2 : base + 4] = PROX_XZ
            hd[base + 4] = 2.0 * self.p_slack  # p delta^2: Hessian 2p, gradient 2p delta
            grad[base + 4] = 2.0 * self.p_slack * x[b.idx_occ[j, n, 4]]
        H[np.diag_indices_from(H)] += hd
        lbg, ubg = b.lbg[rows], b.ubg[rows]
        lo, hi = np.isfinite(lbg), np.isfinite(ubg)
        xv, lbx, ubx = x[var], b.lbx[var], b.ubx[var]
        blo, bhi = np.isfinite(lbx), np.isfinite(ubx)
        all_rows = (lo, hi, blo, bhi)
        keep = screen_rows(gs, lbg, ubg, lo, hi, xv, lbx, ubx, blo, bhi, nf, nV)  # screening.py
        s = 1.0 / np.sqrt(np.diag(H))  # Jacobi scaling d = s * d_s
        Hs, gs_ = H * s[:, None] * s[None, :], -grad * s
        while True:
            k_lo, k_hi, k_blo, k_bhi = keep
            C = np.vstack((Jg_s[k_lo], -Jg_s[k_hi], eye_rows(nv, k_blo), -eye_rows(nv, k_bhi)))
            c = np.concatenate(
                (lbg[k_lo] - gs[k_lo], gs[k_hi] - ubg[k_hi], lbx[k_blo] - xv[k_blo], xv[k_bhi] - ubx[k_bhi])
            )
            keys = row_keys(rows, var, keep, self.n_g)
            guess = None if act_keys is None else np.flatnonzero(np.isin(keys, act_keys))
            hot = False
            try:
                if C.shape[0]:
                    qs = solve_qp(Hs, gs_, C * s[None, :], c, guess)
                    d_s, mult, new_keys, hot = qs.x, qs.mult, keys[qs.active], qs.hot
                else:  # every row screened: the unconstrained minimiser
                    d_s, mult, new_keys = np.linalg.solve(Hs, gs_), np.zeros(0), keys
            except (ValueError, np.linalg.LinAlgError) as exc:  # inconsistent linearised constraints
                return f"qp_failed: {exc}"
            d = d_s * s
            if keep is all_rows or satisfies(d, Jg_s, gs, lbg, ubg, lo, hi, xv, lbx, ubx, blo, bhi):
                break
            keep = all_rows  # a screened row binds: the full QP
        # multipliers of the ball rows (upper-side rows of the active blocks) for the next Hessian
        n_lo = np.count_nonzero(k_lo)
        hi_idx = np.flatnonzero(k_hi)
        y_hi = np.zeros(rows.shape[0])
        y_hi[hi_idx] = mult[n_lo : n_lo + hi_idx.shape[0]]
        max_mult = float(np.max(np.abs(mult), initial=0.0))
        return _Step(d, var, xv, lbx, ubx, y_hi[ball_pos], max_mult, new_keys, hot, float(grad @ d))

    def solve(
        self,
        x0: np.ndarray,
        p: np.ndarray,
        ball_mult0: np.ndarray | None = None,
        deadline: float = float("inf"),
        active0: np.ndarray | None = None,
    ) -> SqpOutcome:
        """Iterate from x0 until the V step is below tol_v, max_iter, or time.perf_counter() > deadline.
        active0: row keys guessed active in the first QP (the previous solve's, shifted), or None."""
        b, N, M = self.b, self.N, self.M
        x = self._polish(np.clip(x0, b.lbx, b.ubx), p)
        ball = np.zeros((M, N)) if ball_mult0 is None else np.maximum(ball_mult0, 0.0)
        rho = 1e4
        _, f_x, viol_x = self._merit(x, p, rho)
        act_keys, hot = active0, 0
        d_prev = None  # the previous iteration's full QP step in V (None after a shortened step)
        for it in range(1, self.max_iter + 1):
            # screening per (occluder, stage): pairs within the margin of their constraint enter the QP
            bound = -x[b.idx_occ[:, :, 2]] - x[b.idx_occ[:, :, 3]]  # (M,N) exact distances
            in_qp = bound < self.d_min + SCREEN_MARGIN_PX
            retried = False  # a rejected full step that crossed screened pairs is re-solved once with them
            while True:
                near = np.argwhere(in_qp)
                st = self._qp_step(x, p, near, ball, act_keys)
                if isinstance(st, str):
                    return SqpOutcome(self._final(x, p), it, False, st, ball, np.zeros(0, np.intp), hot)
                rho_try = max(rho, 1.5 * st.max_mult)
                phi0 = f_x + rho_try * viol_x  # merit of the current iterate (its f, viol are cached)
                x_try = x.copy()
                x_try[st.var] = np.clip(st.xv + st.d, st.lbx, st.ubx)
                self._polish(x_try, p, full=False)
                phi, f_try, viol = self._merit(x_try, p, rho_try)
                if retried or phi <= phi0 + 1e-9 * abs(phi0):
                    break
                # the full step was rejected: if it carried screened pairs below their margin, their
                # constraints were missing from the QP -- solve it again with them (once) rather than
                # backtracking along a step that ignored them
                crossed = ~in_qp & (
                    -x_try[b.idx_occ[:, :, 2]] - x_try[b.idx_occ[:, :, 3]] < self.d_min + SCREEN_MARGIN_PX
                )
                retried = True
                if not crossed.any():
                    break
                in_qp = in_qp | crossed
            rho = rho_try
            hot += st.hot
            act_keys = st.active_keys
            for k, (j, n) in enumerate(near):
                ball[j, n] = st.ball_mult[k]
            d, var, xv, lbx, ubx = st.d, st.var, st.xv, st.lbx, st.ubx
            alpha = 1.0
            while not (phi <= phi0 + 1e-9 * abs(phi0) or alpha < 1e-3):
                alpha *= 0.5
                x_try = x.copy()
                x_try[var] = np.clip(xv + alpha * d, lbx, ubx)
                self._polish(x_try, p, full=False)
                phi, f_try, viol = self._merit(x_try, p, rho)
            dV = d[: 6 * N]
            if alpha == 1.0 and it >= EXTRAPOLATE_FROM_ITER and continues(dV, d_prev):
                factors = step_factors(phi0, phi, st.slope)
                if factors:
                    x_try, f_try, viol = self._extrapolate(
                        x_try, phi, f_try, viol, xv, d, var, lbx, ubx, p, rho, factors
                    )
            d_prev = dV if alpha == 1.0 else None
            f_x, viol_x = f_try, viol
            step = float(np.max(np.abs(x_try[b.idx_V] - x[b.idx_V]), initial=0.0))
            x = x_try
            if step <= self.tol_v:
                return SqpOutcome(self._final(x, p), it, True, "converged", ball, act_keys, hot)
            if time.perf_counter() > deadline:
                return SqpOutcome(self._final(x, p), it, False, "time_cap", ball, act_keys, hot)
        return SqpOutcome(self._final(x, p), self.max_iter, False, "max_iter", ball, act_keys, hot)
