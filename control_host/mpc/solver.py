"""High-level MPC of Section III: problem (19) with the slack (20), on CasADi.

Per call: the fixed depths z(n|k) (after Remark 2) are forward-propagated by explicit Euler (11) from
the previous plan's V sequence (shifted by one stage), the parametric problem for the current occluder
point-count signature is taken from a pool (built once, on first use or by :meth:`Mpc.prebuild`),
warm-started from the shifted previous solution and solved. The problem is in
:mod:`control_host.mpc.problem` (formulation ``fast``: states, lambda and mu eliminated -- the same
problem as the paper's transcription ``reference``); the default solver is the Gauss-Newton SQP of
:mod:`control_host.mpc.sqp` (exact certificates, screening of inactive occluder stages), with IPOPT
as rescue when the SQP iterate is not feasible; ``solver="ipopt"`` solves the same NLP with IPOPT.

Never raises on bad state and never returns garbage: a failed, late or non-finite solve, bad input, or
a configuration in which the hard constraint (19d) cannot hold even at the next stage (an occluder
covering the target: slack saturated at delta = d_min in stage 1) returns the shifted previous plan
(zero velocity when there is none) with ``fallback=True`` and a flag saying why. More occluders than
``max_occluders``: the nearest are kept (``culled`` lists the others, flag ``occluders_truncated``).

Units: pixels [px] absolute in every input/output, depths [m], twists [m/s, rad/s] camera frame.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from common.camera import CameraIntrinsics
from control_host.mpc.casadi_fn import limit_blas_threads
from control_host.mpc.model import centred, propagate_np
from control_host.mpc.options import MpcParams, _ipopt_opts
from control_host.mpc.problem import N0, Built, ProblemConfig, build_fast, build_reference, param_layout
from control_host.mpc.sqp import GaussNewtonSqp
from control_host.mpc.warm import (
    WarmStart,
    ball_guess,
    initial_guess,
    predict_occluders,
    propagate_objects,
    shift,
)

ACCEPTED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


@dataclass(frozen=True)
class MpcResult:
    V: np.ndarray  # (N,6) planned twists V(n|k), camera frame [m/s, rad/s]
    v0: np.ndarray  # (6,) V(0|k): the nominal input of the CBF-QP
    predicted_target: np.ndarray  # (N+1,4,2) predicted target corners, absolute [px]
    dual_bounds: dict  # {occluder id: (N,)} -xi-zeta at stages 1..N: lower bounds of d(T, O_j) [px]
    slack: dict  # {occluder id: (N,)} delta_j(n|k) of (20) [px]
    status: str  # IPOPT return status, or the fallback reason
    success: bool
    fallback: bool
    iterations: int
    solve_time_s: float  # wall time of the whole call [s]
    flags: tuple[str, ...] = ()
    objective: float = float("nan")  # (19a) + p sum delta^2
    culled: tuple[int, ...] = field(default=())  # occluder ids left out (beyond max_occluders)
    predicted_occluders: dict = field(default_factory=dict)  # {id: (N+1,Nj,2)} absolute [px], same model
    depths: dict = field(default_factory=dict)  # {"target" | id: (N,Nj)} the fixed z(n|k) used [m]


@dataclass(frozen=True)
class _NlpSolution:
    """What one solve of the NLP gave (x is None when it failed)."""

    x: np.ndarray | None  # primal solution
    g: np.ndarray | None  # constraint values at x
    f: float  # objective
    lam_x: np.ndarray | None  # bound multipliers (IPOPT; zeros after the SQP)
    lam_g: np.ndarray | None  # constraint multipliers (IPOPT; zeros after the SQP)
    status: str
    iterations: int
    how: tuple[str, ...]  # which solvers ran: sqp, sqp_inexact, ipopt_rescue, ipopt


class Mpc:
    """``Mpc(params, intrinsics).solve(target, target_w, occluders, desired) -> MpcResult``."""

    def __init__(self, params: MpcParams, intrinsics: CameraIntrinsics):
        self.params = params
        self.intr = intrinsics
        m = params.fov_margin_px
        self.cfg = ProblemConfig(
            horizon=params.horizon,
            dt=params.dt,
            fx=intrinsics.fx,
            fy=intrinsics.fy,
            q=params.q,
            q_terminal=params.q_terminal,
            r=tuple(params.r),
            slack_penalty=params.slack_penalty,
            d_min=params.d_min,
            v_max=tuple(params.v_max),
            fov_lo=(m - intrinsics.cx, m - intrinsics.cy),
            fov_hi=(intrinsics.width - m - intrinsics.cx, intrinsics.height - m - intrinsics.cy),
        )
        self._pool: dict[tuple, Built] = {}
        self._prev: WarmStart | None = None  # last accepted solution (V, per-id blocks, duals)
        self._V_prev: np.ndarray | None = None  # last returned plan (N,6), also after fallbacks
        self._build_s = 0.0  # accumulated problem build time [s]
        self._sqp: dict[int, GaussNewtonSqp] = {}
        self._ball, self._active = None, None
        self.qp_hot, self.qp_count = 0, 0  # SQP QPs solved by the hot-started active set / all (diagnostics)
        if params.solver == "sqp":
            limit_blas_threads(1)

    # ----------------------------------------------------------------------------------------------
    def problem(self, occ_points: tuple[int, ...], warm: bool | None = None) -> Built:
        """The built problem for this occluder point-count signature (built once, then cached)."""
        warm = (self.params.warm_start and self.params.formulation == "fast") if warm is None else warm
        key = (occ_points, warm)
        if key not in self._pool:
            t_build = time.perf_counter()
            builder = build_fast if self.params.formulation == "fast" else build_reference
            self._pool[key] = builder(self.cfg, occ_points, _ipopt_opts(self.params, warm))
            self._build_s += time.perf_counter() - t_build  # build time is not solve time (late check)
        return self._pool[key]

    def prebuild(self, max_count: int | None = None, points: int = 4) -> None:
        """Build the problems for 0..max_count occluders of ``points`` points now (not on first use)."""
        for m in range((self.params.max_occluders if max_count is None else max_count) + 1):
            prob = self.problem((points,) * m)
            if self.params.solver == "sqp" and prob.gn is not None:
                self._sqp_for(prob)

    def _sqp_for(self, prob: Built) -> GaussNewtonSqp:
        sqp = self._sqp.get(id(prob))
        if sqp is None:
            sqp = self._sqp[id(prob)] = GaussNewtonSqp(
                prob, self.params.d_min, max_iter=self.params.sqp_max_iter
            )
        return sqp

    def reset(self) -> None:
        """Forget the previous solution (next solve is cold, depths propagated with V = 0)."""
        self._prev, self._V_prev = None, None

    # ----------------------------------------------------------------------------------------------
    def solve(self, target, target_w, occluders: Mapping, desired, warm_start: bool = True) -> MpcResult:
        """target, target_w: (4,3) eta_bar (u, v, z) [px, px, m] and w_hat [m/s]; occluders:
        {id: ((Nj,3) eta_bar, (Nj,3) w_hat)}; desired (4,2) [px]. ``warm_start=False`` solves cold
        (same problem: the depths are still propagated from the previous plan)."""
        t0 = time.perf_counter()
        self._build_s = 0.0
        try:
            state = self._validate(target, target_w, occluders, desired)
        except (ValueError, TypeError, KeyError) as exc:
            return self._fallback(f"bad_input: {exc}", t0, None)
        try:
            return self._solve(*state, warm_start, t0)
        except Exception as exc:  # noqa: BLE001 -- a solver crash must never reach the robot
            return self._fallback(f"solver_error: {type(exc).__name__}: {exc}", t0, state)

    def _validate(self, target, target_w, occluders, desired):
        def arr(x, shape, name):
            a = np.asarray(x, dtype=float)
            if a.shape != shape and not (shape[0] is None and a.ndim == 2 and a.shape[1] == shape[1]):
                raise ValueError(f"{name}: shape {a.shape}, expected {shape}")
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{name}: non-finite")
            return a

        tgt = arr(target, (N0, 3), "target")
        tw = arr(target_w, (N0, 3), "target_w")
        des = arr(desired, (N0, 2), "desired")
        occ = {}
        for oid, pair in dict(occluders or {}).items():
            e, w = pair
            e = arr(e, (None, 3), f"occluder {oid}")
            occ[int(oid)] = (e, arr(w, e.shape, f"occluder {oid} w"))
        for name, e in [("target", tgt)] + [(f"occluder {k}", v[0]) for k, v in occ.items()]:
            if np.any(e[:, 2] <= 0.0):
                raise ValueError(f"{name}: depth must be > 0")
        return tgt, tw, occ, des

    def _select(self, tgt, occ):
        """Keep at most max_occluders occluders, nearest first (min vertex distance to the target)."""
        if len(occ) <= self.params.max_occluders:
            return dict(sorted(occ.items())), ()

        def proxy(e):
            return float(np.min(np.linalg.norm(tgt[:, None, :2] - e[None, :, :2], axis=2)))

        order = sorted(occ, key=lambda k: proxy(occ[k][0]))
        keep = sorted(order[: self.params.max_occluders])
        return {k: occ[k] for k in keep}, tuple(sorted(order[self.params.max_occluders :]))

    def _parameters(self, tgt, tw, occ, des):
        """The problem's parameter vector, with the fixed depths z(n|k) by Euler (11) along the previous
        plan (Remark 2). -> (par, V_seq (N,6), objs [(centred eta, w)], preds [(N+1,Nj,3)])."""
        p, N, intr = self.params, self.params.horizon, self.intr
        V_seq = shift(self._V_prev) if self._V_prev is not None else np.zeros((N, 6))
        V_seq[-1] = 0.0
        objs = [(centred(tgt, intr), tw)] + [(centred(e, intr), w) for e, w in occ.values()]
        preds = propagate_objects(objs, V_seq, p.dt, intr)  # also the warm-start geometry
        lay = param_layout(N, tuple(e.shape[0] for e, _ in occ.values()))
        par = np.empty(lay["size"].stop)
        par[lay["tgt_uv"]] = objs[0][0][:, :2].ravel()
        par[lay["tgt_w"]] = tw.ravel()
        par[lay["tgt_z"]] = preds[0][:N, :, 2].ravel()
        par[lay["desired"]] = (des - [intr.cx, intr.cy]).ravel()
        for j in range(len(occ)):
            par[lay[f"occ{j}_uv"]] = objs[j + 1][0][:, :2].ravel()
            par[lay[f"occ{j}_w"]] = objs[j + 1][1].ravel()
            par[lay[f"occ{j}_z"]] = preds[j + 1][:N, :, 2].ravel()
        return par, V_seq, objs, preds

    def _solve(self, tgt, tw, occ_all, des, warm_start, t0) -> MpcResult:
        p, N, intr = self.params, self.params.horizon, self.intr
        occ, culled = self._select(tgt, occ_all)
        ids = list(occ)
        occ_points = tuple(occ[k][0].shape[0] for k in ids)
        par, V_seq, objs, preds = self._parameters(tgt, tw, occ, des)
        warm = warm_start and p.warm_start and p.formulation == "fast" and self._prev is not None
        prob = self.problem(
            occ_points, warm=(p.warm_start and p.formulation == "fast") if warm_start else False
        )
        preds0 = preds if warm else propagate_objects(objs, np.zeros((N, 6)), p.dt, intr)
        x0, lam_x0, lam_g0 = initial_guess(
            prob,
            ids,
            self._prev if warm else None,
            preds if warm else preds0,
            V_seq if warm else None,
            p.d_min,
        )
        same = warm and self._prev.same_layout(prob, ids)
        sol = self._run(
            prob,
            x0,
            lam_x0,
            lam_g0,
            par,
            ball_guess(self._prev, ids, N),
            self._prev.active if same else None,
        )
        elapsed = time.perf_counter() - t0 - self._build_s
        state = (tgt, tw, occ_all, des)
        x, iters = sol.x, sol.iterations
        if x is None:
            return self._fallback(f"solver_failed: {sol.status}", t0, state, iters)
        viol = max(np.max(prob.lbg - sol.g, initial=0.0), np.max(sol.g - prob.ubg, initial=0.0))
        if not np.all(np.isfinite(x)) or viol > 1e-4:
            return self._fallback(f"bad_solution: violation {viol:.3g}", t0, state, iters)
        if elapsed > p.time_budget_s:
            return self._fallback(f"late: {elapsed * 1e3:.1f} ms", t0, state, iters)
        unavoidable = [k for j, k in enumerate(ids) if x[prob.idx_occ][j, 0, 4] >= p.d_min - 0.5]
        if unavoidable:  # the hulls are predicted to touch at the very next stage whatever V does
            return self._fallback(
                f"infeasible: occlusion unavoidable at stage 1 (occluders {unavoidable})", t0, state, iters
            )
        return self._accepted(prob, sol, par, ids, objs, preds, warm, culled, t0)

    def _accepted(self, prob: Built, sol: _NlpSolution, par, ids, objs, preds, warm, culled, t0) -> MpcResult:
        """Keep an accepted solution as the next warm start and return it as an MpcResult."""
        p, N, intr = self.params, self.params.horizon, self.intr
        x = sol.x
        V = x[prob.idx_V]
        blocks = x[prob.idx_occ]  # (M,N,5)
        dual_bounds = {k: -blocks[j, :, 2] - blocks[j, :, 3] for j, k in enumerate(ids)}
        slack = {k: blocks[j, :, 4].copy() for j, k in enumerate(ids)}
        sqp = self._sqp.get(id(prob))
        c = np.array([intr.cx, intr.cy])
        if sqp is not None:  # the problem's own model, all objects in one zero-copy call
            pred_c, pred_occ = sqp.points(x, par)
            pred_abs = pred_c + c
        else:
            pred = np.asarray(prob.predicted(x, par)).reshape(2, N + 1, N0)
            pred_abs = np.stack((pred[0] + intr.cx, pred[1] + intr.cy), axis=-1)
            pred_occ = predict_occluders(objs, preds, V, p.dt, intr) if ids else []
        pred_occ = {k: pred_occ[j] + c for j, k in enumerate(ids)}
        depths = {
            "target": preds[0][:N, :, 2].copy(),
            **{k: preds[j + 1][:N, :, 2].copy() for j, k in enumerate(ids)},
        }
        self._prev = WarmStart(
            prob=prob,
            ids=tuple(ids),
            V=V.copy(),
            blocks={k: blocks[j].copy() for j, k in enumerate(ids)},
            lam_x=sol.lam_x,
            lam_g=sol.lam_g,
            ball={k: self._ball[j] for j, k in enumerate(ids)} if self._ball is not None else {},
            active=self._active,
        )
        self._V_prev = V.copy()
        flags = (("warm",) if warm else ("cold",)) + sol.how
        if culled:
            flags += ("occluders_truncated",)
        if any(np.any(s > 1e-3) for s in slack.values()):
            flags += ("slack_active",)
        return MpcResult(
            V=V,
            v0=V[0].copy(),
            predicted_target=pred_abs,
            dual_bounds=dual_bounds,
            slack=slack,
            status=sol.status,
            success=True,
            fallback=False,
            iterations=sol.iterations,
            solve_time_s=time.perf_counter() - t0 - self._build_s,
            flags=flags,
            objective=sol.f,
            culled=culled,
            predicted_occluders=pred_occ,
            depths=depths,
        )

    def _run(self, prob: Built, x0, lam_x0, lam_g0, par, ball_mult0, active_prev=None):
        """Solve: Gauss-Newton SQP (+ exact certificate polish), IPOPT if the SQP does not converge.
        x is None in the result on failure."""
        p = self.params
        iters, how = 0, ()
        self._ball, self._active = None, None
        t_start = time.perf_counter()
        if p.solver == "sqp" and prob.gn is not None:
            sqp = self._sqp_for(prob)
            active0 = None if active_prev is None else sqp.shift_keys(active_prev)
            out = sqp.solve(x0, par, ball_mult0, deadline=t_start + p.sqp_time_cap_s, active0=active0)
            self.qp_hot, self.qp_count = self.qp_hot + out.qp_hot, self.qp_count + out.iterations
            iters = out.iterations
            # not converged within sqp_max_iter but feasible (certificates are exact by construction):
            # a feasible, nearly stationary plan is what a real-time iteration would return anyway
            if out.converged or (out.status in ("max_iter", "time_cap") and p.sqp_accept_inexact):
                x = out.x
                r, g = (np.asarray(v).ravel() for v in sqp.fr(x, par))
                viol = max(np.max(prob.lbg - g, initial=0.0), np.max(g - prob.ubg, initial=0.0))
                if viol <= 1e-6:
                    self._ball, self._active = out.ball_mult, out.active_keys
                    zx, zg = np.zeros_like(x), np.zeros_like(g)
                    how = ("sqp",) if out.converged else ("sqp", "sqp_inexact")
                    return _NlpSolution(x, g, float(r @ r), zx, zg, f"sqp_{out.status}", iters, how)
            how = ("ipopt_rescue",)
            x0 = out.x  # IPOPT continues from the SQP iterate
        sol = prob.solver(
            x0=x0, p=par, lbx=prob.lbx, ubx=prob.ubx, lbg=prob.lbg, ubg=prob.ubg, lam_x0=lam_x0, lam_g0=lam_g0
        )
        stats = prob.solver.stats()
        status = str(stats.get("return_status", "unknown"))
        iters += int(stats.get("iter_count", 0))
        if status not in ACCEPTED:
            return _NlpSolution(None, None, float("nan"), None, None, status, iters, how)
        return _NlpSolution(
            np.asarray(sol["x"]).ravel(),
            np.asarray(sol["g"]).ravel(),
            float(sol["f"]),
            np.asarray(sol["lam_x"]).ravel(),
            np.asarray(sol["lam_g"]).ravel(),
            status,
            iters,
            how + ("ipopt",),
        )

    # ----------------------------------------------------------------------------------------------
    def _fallback(self, reason: str, t0: float, state, iterations: int = 0) -> MpcResult:
        p, N = self.params, self.params.horizon
        V = shift(self._V_prev) if self._V_prev is not None else np.zeros((N, 6))
        V[-1] = 0.0
        if self._V_prev is None:
            V[:] = 0.0
        self._V_prev = V.copy()
        self._prev = None
        pred = np.full((N + 1, N0, 2), np.nan)
        ids: list = []
        if state is not None:
            tgt, tw, occ, _ = state
            pt = propagate_np(centred(tgt, self.intr), tw, V, p.dt, self.intr)
            pred = np.stack((pt[:, :, 0] + self.intr.cx, pt[:, :, 1] + self.intr.cy), axis=-1)
            ids = sorted(occ)
        # 0 is always a valid lower bound of a distance; the slack is at its maximum d_min
        return MpcResult(
            V=V,
            v0=V[0].copy(),
            predicted_target=pred,
            dual_bounds={k: np.zeros(N) for k in ids},
            slack={k: np.full(N, p.d_min) for k in ids},
            status=reason,
            success=False,
            fallback=True,
            iterations=iterations,
            solve_time_s=time.perf_counter() - t0 - self._build_s,
            flags=("fallback", reason.split(":")[0]),
        )
