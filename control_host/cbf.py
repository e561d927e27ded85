"""CBF-QP safety filter of eq. (37): the velocity closest to V_mpc that keeps every occluder away.

For each occluder j (points eta_bar_j, target eta_bar_0, both (N,3) = (u [px], v [px], z [m])):

    h_j     = h_tilde_j - (d_min^2 + delta1 + delta2)                         # eq. (32), [px^2]
    psi_0j  = gamma h_j - W sqrt(N0 + Nj) || dF/deta S_j ||                   # eq. (33a), [px^2/s]
    psi_1j  = dF/deta J_j                                                     # eq. (33b), [px^2 per (m/s, rad/s)]
    V_cbf   = argmin ||V - V_mpc||^2  s.t.  psi_0j + psi_1j V >= Delta_j,  |V_i| <= v_max_i  (optional)

Deviation from the paper, on purpose: eq. (32) subtracts delta1^2 + delta2^2, but the proof of (34) only
bounds delta1 |alpha|^2 <= delta1 (|alpha| <= 1), so h >= 0 => d >= d_min needs delta1 + delta2; with the
squares there are configurations with h >= 0 and d < d_min (tests/test_geometry.py shows one).

Nonsmooth case (eq. 31): h_tilde is C1 (unique minimiser, eta-independent feasible set, Danskin), so all
encapsulating active sets give the same gradient and one constraint per occluder is exactly (37).

Sampled-data margin Delta_j (Remark 6): ``margin`` if > 0, else derived per occluder as
    Delta_j = T (2 gamma |theta| s_j + 2 s_j^2)                                            [px^2/s]
    s_j = max_{i,l} |Jbar_0i V_mpc - Jbar_jl V_mpc| + W (max_i |Sbar_0i|_F + max_l |Sbar_jl|_F)   [px/s]
a first-order estimate of how much hdot + gamma h can drop during one hold of length T: s_j bounds the
relative image speed of the pair (hence |theta_dot|), hdot = 2 theta . theta_dot is bounded by
2 |theta| s_j and its change over the hold by T (2 s_j^2 + ...) -- a heuristic, not a proof; the
closed-loop test checks it at 30 Hz.

Rows are normalised by |psi_1j| (so "holds to 1e-6" is in twist units). Solved with OSQP (one problem
per constraint count, set up once, then update() + warm start, eps 1e-10, polish). If OSQP does not
certify a solution whose constraints hold to 1e-7 (ill-conditioned rows; ~0.5 % of benchmark states),
quadprog settles (37) exactly (flag ``qp_fallback``); if quadprog reports inconsistent constraints the
QP is infeasible: minimum-violation velocity (slack s >= 0 on each row, penalty slack_penalty |s|^2,
bounds kept hard) flagged ``infeasible`` -- V_mpc is never passed through. Never raises on a bad state:
non-finite or malformed input -> zero velocity flagged ``nonfinite``. V_nom is returned unchanged (no QP)
when it already satisfies every constraint, which is the exact solution of (37) in that case; when it
violates exactly one row and that row's projection keeps all other rows and the bounds, the projection
is returned (again (37)'s exact solution: one active constraint, positive multiplier; ``closed_form``).

Speed (docs/benchmarks.md ``## cbf``): at this size numpy's ~1 us per call, not arithmetic, is the
cost. The usual frame (target and M occluders with as many points, last frame's supports) is one call of
the compiled kernel (control_host/cbf_kernel.py, numba): validation, the exact support check of each
relaxed distance, psi_0, psi_1, Delta_j, the normalised rows and the no-QP cases of (37). Pairs whose
supports moved are re-solved here (semismooth Newton, then cold); the OSQP step is unchanged. The plain
path below (per-pair float loops up to PAIR_LOOP_MAX occluders, vectorised beyond) computes the same
numbers (to ~1e-10) and is used for mixed point counts, when numba is missing, or with use_kernel False.
"""

from __future__ import annotations

import math
import operator
import time
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import osqp
import scipy.sparse as sp

from common.camera import CameraIntrinsics
from common.errors import InvalidArgumentError
from common.geometry import (
    check_support_pair,
    check_supports_stacked,
    projected_supports_stacked,
    solve_relaxed_batch,
)
from common.scenario import CbfSpec
from common.validation import positive
from control_host import cbf_kernel

MAX_ABS_TWIST = 1.0e3  # a nominal twist beyond this is garbage, not a command [m/s, rad/s]
PAIR_LOOP_MAX = 4  # up to this many occluders the per-pair plain-float path is faster than numpy
FEAS_TOL = 1e-9  # V_nom counts as feasible if each normalised constraint holds to this [velocity units]


@dataclass(frozen=True)
class CbfParams:
    d_min: float = 20.0  # safety margin [px]
    gamma: float = 5.0  # class-K gain [1/s]
    W: float = 0.015  # bound on every feature point velocity |w| [m/s]
    delta1: float = 0.1
    delta2: float = 0.1
    margin: float = 0.0  # Delta_j [px^2/s]; 0 = derived from sample_period_s and gradients
    v_max: tuple[float, ...] | None = None  # optional |V_i| bound [m/s, rad/s]
    sample_period_s: float = 1.0 / 30.0  # hold time of V between filter calls [s]
    slack_penalty: float = 1.0e4  # weight of the squared (normalised) violation when infeasible
    eps: float = 1.0e-10  # OSQP eps_abs = eps_rel
    closed_form: bool = True  # exact shortcut when V_nom violates one row only (else OSQP)

    def __post_init__(self):
        for name in ("d_min", "gamma", "delta1", "delta2", "sample_period_s", "slack_penalty", "eps"):
            positive(getattr(self, name), name)
        if not (math.isfinite(self.W) and self.W >= 0.0):
            raise InvalidArgumentError("W", f"must be finite and >= 0, got {self.W!r}")
        if not (math.isfinite(self.margin) and self.margin >= 0.0):
            raise InvalidArgumentError("margin", f"must be finite and >= 0, got {self.margin!r}")
        if self.v_max is not None:
            vm = tuple(float(x) for x in self.v_max)
            if len(vm) != 6 or not all(math.isfinite(x) and x > 0 for x in vm):
                raise InvalidArgumentError("v_max", "must be 6 finite positive bounds [m/s, rad/s]")
            object.__setattr__(self, "v_max", vm)

    @property
    def h_offset(self) -> float:
        """d_min^2 + delta1 + delta2, subtracted from h_tilde in (32) [px^2]."""
        return self.d_min**2 + self.delta1 + self.delta2

    @classmethod
    def from_spec(cls, spec: CbfSpec, d_min: float, sample_period_s: float = 1.0 / 30.0) -> CbfParams:
        return cls(
            d_min=d_min,
            gamma=spec.gamma,
            W=spec.W,
            delta1=spec.delta1,
            delta2=spec.delta2,
            margin=spec.margin,
            v_max=tuple(spec.v_max) if spec.v_max else None,
            sample_period_s=sample_period_s,
        )


@dataclass(frozen=True)
class CbfResult:
    v_cbf: np.ndarray  # (6,) safe camera twist [m/s, rad/s]
    h: dict[int, float]  # h_j of (32) [px^2]
    active: dict[int, bool]  # constraint j tight at v_cbf
    infeasible: bool  # constraints could not all hold: minimum-violation velocity
    nonfinite: bool  # bad input: zero velocity
    flags: tuple[str, ...]
    solve_time_s: float  # whole filter step [s]
    slack: dict[int, float] = field(default_factory=dict)  # normalised violation per occluder (0 if feasible)
    margin: dict[int, float] = field(default_factory=dict)  # Delta_j used [px^2/s]
    psi0: dict[int, float] = field(default_factory=dict)  # [px^2/s]
    psi1: dict[int, np.ndarray] = field(default_factory=dict)  # (6,)


def _check_points(a: np.ndarray, name: str) -> None:
    if a.ndim != 2 or a.shape[1] != 3 or a.shape[0] == 0:
        raise InvalidArgumentError(name, f"expected shape Nx3 (u, v, z), got {a.shape}")
    if not math.isfinite(float(np.abs(a).sum())):
        raise InvalidArgumentError(name, "contains NaN or inf")
    if float(a[:, 2].min()) <= 0.0:
        raise InvalidArgumentError(name, "depth z must be > 0")


def _clean_points(arr, name: str) -> np.ndarray:
    a = np.asarray(arr, dtype=float)
    _check_points(a, name)
    return a


class _Qp:
    """OSQP problem min ||V - V_nom||^2 s.t. rows V >= rhs (and |V| <= v_max), one per row count."""

    def __init__(self, n_cons: int, bounds: np.ndarray | None, params: CbfParams):
        self.n_cons = n_cons
        blocks = [np.ones((n_cons, 6))] + ([np.eye(6)] if bounds is not None else [])
        A = sp.csc_matrix(np.vstack(blocks))
        A.data[:] = 1.0  # keep the full pattern even where values later are 0
        # position of every entry of the constraint block in A.data (CSC: column-major)
        self._pos = np.zeros((n_cons, 6), dtype=int)
        for col in range(6):
            for k in range(A.indptr[col], A.indptr[col + 1]):
                if A.indices[k] < n_cons:
                    self._pos[A.indices[k], col] = k
        self.Ax = A.data.copy()
        self.l = np.full(A.shape[0], -np.inf)
        self.u = np.full(A.shape[0], np.inf)
        if bounds is not None:
            self.l[-6:] = -bounds
            self.u[-6:] = bounds
        self.solver = osqp.OSQP()
        self.solver.setup(
            sp.diags(np.full(6, 2.0), format="csc"),
            np.zeros(6),
            A,
            self.l,
            self.u,
            verbose=False,
            eps_abs=params.eps,
            eps_rel=params.eps,
            polishing=True,
            warm_starting=True,
            max_iter=2000,
            polish_refine_iter=5,
        )

    def solve(self, rows: np.ndarray, rhs: np.ndarray, v_nom: np.ndarray, v_warm: np.ndarray):
        self.Ax[self._pos] = rows
        self.l[: self.n_cons] = rhs
        self.solver.update(q=-2.0 * v_nom, l=self.l, Ax=self.Ax)  # u is constant
        self.solver.warm_start(x=v_warm)
        return self.solver.solve(raise_error=False)


class CbfFilter:
    """Stateful (warm starts) safety filter; one instance per controller."""

    def __init__(self, params: CbfParams, intrinsics: CameraIntrinsics):
        self.params = params
        self.intrinsics = intrinsics
        self._bounds = None if params.v_max is None else np.asarray(params.v_max, dtype=float)
        self._bounds_l = None if params.v_max is None else tuple(float(x) for x in params.v_max)
        self._qps: dict[int, _Qp] = {}
        self._theta: dict[int, np.ndarray] = {}  # warm start of the distance QPs, per occluder id
        self._support: dict[int, np.ndarray] = {}  # last supports (2, N) per occluder id
        self._idx: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        self._v_prev = np.zeros(6)
        fx, fy = intrinsics.fx, intrinsics.fy
        C = np.zeros((9, 12))  # rows: features of _jbar_flat; columns: Jbar row u (0-5), row v (6-11)
        C[0, 0], C[1, 2], C[3, 3], C[4, 4], C[8, 4], C[7, 5] = -fx, 1.0, 1.0 / fy, -1.0 / fx, -fx, fx / fy
        C[0, 7], C[2, 8], C[5, 9], C[8, 9], C[3, 10], C[6, 11] = -fy, 1.0, 1.0 / fy, fy, -1.0 / fx, -fy / fx
        self._jcoef = C
        self._sfro_coef = np.array([fx * fx + fy * fy, 1.0, 1.0])
        self._features = np.zeros((0, 9))
        self._jcoef3 = C.reshape(9, 2, 6)
        self._jcoef_ext = np.zeros((9, 14))  # C | C V_nom (last two columns set per call)
        self._jcoef_ext[:, :12] = C
        # the same coefficients over the outer-product features of _jbar_ext: row of (i, k) = 3 i + k,
        # i over (1/z, u_x, u_y, 1), k over (u_x, u_y, 1); features: 1/z = (0,2), u_x/z = (0,0),
        # u_y/z = (0,1), u_x u_y = (1,1), u_x^2 = (1,0), u_y^2 = (2,1), u_x = (1,2), u_y = (2,2), 1 = (3,2)
        O = np.zeros((12, 14))
        for feat, row in enumerate((2, 0, 1, 4, 3, 7, 5, 8, 11)):
            O[row, :12] = C[feat]
        self._ocoef_ext = O
        self._ocoef3 = O[:, :12].reshape(12, 2, 6).copy()
        self._ofro_coef = np.array([1.0, 1.0, fx * fx + fy * fy])
        self._centre = np.array([intrinsics.cx, intrinsics.cy])
        self._pair_sign = np.array([1.0, -1.0])[None, :, None]  # alpha positive, beta negative
        p = params
        self._kprm = np.array([intrinsics.cx, intrinsics.cy, p.delta1, p.delta2, p.h_offset, p.gamma, p.W,
                               p.margin, p.sample_period_s])  # fmt: skip
        self._kbuf: dict[tuple[int, int, int], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._ksup: dict[tuple[int, int, int], list] = {}  # support arrays last copied into the buffer
        inf = np.full(6, np.inf)
        self._kbounds = inf if params.v_max is None else np.asarray(params.v_max, dtype=float)
        self._kflags = [
            np.array([MAX_ABS_TWIST, float(params.closed_form), FEAS_TOL, have]) for have in (0.0, 1.0)
        ]
        self.use_kernel = cbf_kernel.AVAILABLE  # False: the plain numpy/float path (the reference)
        cbf_kernel.warm_up()  # compile / load the kernels now, not in the first control period

    def _qp(self, n_cons: int) -> _Qp:
        if n_cons not in self._qps:
            self._qps[n_cons] = _Qp(n_cons, self._bounds, self.params)
        return self._qps[n_cons]

    def _min_violation(self, rows: np.ndarray, rhs: np.ndarray, v_nom: np.ndarray) -> np.ndarray | None:
        """Minimum-violation twist: min |V - V_nom|^2 + rho |s|^2, rows V + s >= rhs, s >= 0, bounds hard.

        Solved exactly by quadprog (dense Goldfarb-Idnani): OSQP needs ~1e4 iterations on this badly
        scaled problem (rho = slack_penalty), and the infeasible case is rare.
        """
        import quadprog

        m = rows.shape[0]
        n = 6 + m
        G = np.diag(np.r_[np.full(6, 2.0), np.full(m, 2.0 * self.params.slack_penalty)])
        a = np.r_[2.0 * v_nom, np.zeros(m)]
        cons = [np.hstack((rows, np.eye(m))), np.hstack((np.zeros((m, 6)), np.eye(m)))]
        b = [rhs, np.zeros(m)]
        if self._bounds is not None:
            eye = np.hstack((np.eye(6), np.zeros((6, m))))
            cons += [eye, -eye]
            b += [-self._bounds, -self._bounds]
        try:
            x = quadprog.solve_qp(G, a, np.vstack(cons).T, np.concatenate(b))[0]
        except ValueError:
            return None
        v = np.asarray(x[:6], dtype=float)
        return v if np.all(np.isfinite(v)) and n == x.shape[0] else None

    def _terms_single(self, v_nom, tgt, pts, j):
        """Generic path for one occluder with its own point count (no stacking)."""
        p = self.params
        n0, n = tgt.shape[0], pts.shape[0]
        val, al, be, th, *_ = solve_relaxed_batch(
            tgt[:, :2], pts[None, :, :2], p.delta1, p.delta2, theta0=self._theta.get(j), refine=1
        )
        self._theta[j] = th[0]
        allp = np.concatenate((tgt, pts))
        J = self._jbar_flat(allp)
        wsig = np.concatenate((al[0], -be[0]))
        G = 2.0 * wsig[:, None] * th[0][None, :]  # (P,2)
        psi1 = G.reshape(-1) @ J.reshape(-1, 6)
        gs = np.einsum("pk,pkc->pc", G, J[:, :, :3])
        h = val[0] - p.h_offset
        psi0 = p.gamma * h - p.W * math.sqrt(n0 + n) * np.linalg.norm(gs)
        if p.margin > 0.0:
            delta = p.margin
        else:
            jv = (J.reshape(-1, 6) @ v_nom).reshape(-1, 2)
            s_w = p.W * np.linalg.norm(J[:, :, :3], axis=(1, 2))
            rel = jv[:n0, None, :] - jv[None, n0:, :]
            s = np.linalg.norm(rel, axis=2).max() + s_w[:n0].max() + s_w[n0:].max()
            delta = p.sample_period_s * (2.0 * p.gamma * np.linalg.norm(th[0]) * s + 2.0 * s * s)
        return np.array([h]), np.array([psi0]), psi1[None, :], np.array([delta])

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

    def filter(self, v_nominal, target, occluders: Mapping[int, np.ndarray]) -> CbfResult:
        """Filter the nominal twist (6,) [m/s, rad/s] given the target (N0,3) and occluders {id: (Nj,3)}."""
        t0 = time.perf_counter()
        if self.use_kernel:
            try:
                res = self._filter_kernel(v_nominal, target, occluders, t0)
            except (ValueError, TypeError, AttributeError):
                res = None  # not the plain case (odd types, shapes): the general path decides
            except Exception as exc:  # never raise on a bad state: a stop is the safe answer
                return self._zero(("nonfinite", f"filter_error:{type(exc).__name__}"), t0)
            if res is not None:
                return res
        try:
            v_nom = np.asarray(v_nominal, dtype=float).reshape(6)
            total = float(np.abs(v_nom).sum())  # one reduction: NaN, inf and absurd values all fail it
            if not (math.isfinite(total) and total <= MAX_ABS_TWIST):
                raise InvalidArgumentError("v_nominal", f"contains NaN, inf or |v| > {MAX_ABS_TWIST:g}")
            tgt = np.asarray(target, dtype=float)
            occ = {int(k): np.asarray(v, dtype=float) for k, v in dict(occluders).items()}
            stacked = allp = None
            shape = tgt.shape
            if occ and len(shape) == 2 and shape[1] == 3 and all(a.shape == shape for a in occ.values()):
                # the usual case: target and occluders alike, all checked in one pass
                allp = np.concatenate([tgt] + [occ[j] for j in sorted(occ)])
                if shape[0] and math.isfinite(float(np.abs(allp).sum())) and float(allp[:, 2].min()) > 0.0:
                    stacked = allp[shape[0] :].reshape(len(occ), *shape)
                else:
                    allp = None
            if stacked is None:
                _check_points(tgt, "target")
            if stacked is None and occ and len({a.shape for a in occ.values()}) == 1:  # check all at once
                stacked = np.array([occ[j] for j in sorted(occ)])
                if stacked.ndim != 3 or stacked.shape[1] == 0 or stacked.shape[2] != 3:
                    stacked = None
                elif not math.isfinite(float(np.abs(stacked).sum())) or float(stacked[:, :, 2].min()) <= 0.0:
                    stacked = None
            if stacked is None:  # find and name the offending occluder (or accept mixed sizes)
                for k, v in occ.items():
                    _check_points(v, f"occluders[{k}]")
        except (InvalidArgumentError, ValueError, TypeError) as exc:
            reason = exc.argument if isinstance(exc, InvalidArgumentError) else "v_nominal"
            return self._zero(("nonfinite", f"bad_{reason}"), t0)
        try:
            return self._filter(v_nom, tgt, occ, stacked, t0, allp)
        except Exception as exc:  # never raise on a bad state: a stop is the safe answer
            return self._zero(("nonfinite", f"filter_error:{type(exc).__name__}"), t0)

    def _solve_qp(self, rows_n, rhs_n, v_nom, flags):
        """(37) with normalised rows: OSQP; quadprog if OSQP does not certify it; slack if infeasible.
        Returns (v, infeasible) or (None, True) when nothing could be solved."""
        res = self._qp(rows_n.shape[0]).solve(rows_n, rhs_n, v_nom, self._v_prev)
        if res.info.status_val in (1, 2):  # solved / solved inaccurate
            v = np.asarray(res.x[:6], dtype=float)
            if float((rows_n @ v - rhs_n).min()) >= -1e-7:
                return v, False
        v = self._exact_qp(rows_n, rhs_n, v_nom)  # OSQP unsure (or infeasible): settle it exactly
        if v is not None:
            flags.append("qp_fallback")
            return v, False
        v = self._min_violation(rows_n, rhs_n, v_nom)
        return v, True

    def _exact_qp(self, rows, rhs, v_nom) -> np.ndarray | None:
        """(37) by quadprog (dense dual active set, exact); None if the constraints are inconsistent."""
        import quadprog

        cons, b = [rows], [rhs]
        if self._bounds is not None:
            cons += [np.eye(6), -np.eye(6)]
            b += [-self._bounds, -self._bounds]
        try:
            x = quadprog.solve_qp(2.0 * np.eye(6), 2.0 * v_nom, np.vstack(cons).T, np.concatenate(b))[0]
        except ValueError:
            return None
        return x if np.all(np.isfinite(x)) else None

    def _jbar_flat(self, e: np.ndarray) -> np.ndarray:
        """Jbar of eq. (21) for points e (P,3) as (P,2,6); its first three columns are Sbar.

        Every entry is linear in the features (1/z, u_x/z, u_y/z, u_x u_y, u_x^2, u_y^2, u_x, u_y, 1)
        (u_x = u - cx, u_y = v - cy), so Jbar = features @ C with a constant (9,12) matrix C.
        """
        intr = self.intrinsics
        P = e.shape[0]
        F = np.empty((P, 9))
        ux = e[:, 0] - intr.cx
        uy = e[:, 1] - intr.cy
        F[:, 0] = iz = 1.0 / e[:, 2]
        F[:, 1] = ux * iz
        F[:, 2] = uy * iz
        F[:, 3] = ux * uy
        F[:, 4] = ux * ux
        F[:, 5] = uy * uy
        F[:, 6] = ux
        F[:, 7] = uy
        F[:, 8] = 1.0
        self._features = F  # reused by the margin: |Sbar|_F^2 = F[:, :3]^2 . (fx^2 + fy^2, 1, 1)
        return (F @ self._jcoef).reshape(P, 2, 6)

    def _index(self, m: int, n: int):
        key = (m, n)
        if key not in self._idx:
            rows = np.repeat(np.arange(m), n)
            cols = n + np.arange(m * n)
            self._idx[key] = (rows, cols)
        return self._idx[key]

    def _distances_vec(self, tgt, pts, ids):
        """Many occluders (M > PAIR_LOOP_MAX): relaxed distances with warm supports checked in one
        vectorised pass, the rest solved by solve_relaxed_batch. -> theta, w, value."""
        p = self.params
        m, n = pts.shape[0], pts.shape[1]
        stacked = np.empty((m, 2, n, 2))
        stacked[:, 0] = tgt[:, :2]
        stacked[:, 1] = pts[:, :, :2]
        warm = [self._support.get(j) for j in ids]
        if all(x is not None and x.shape == (2, n) for x in warm):
            mask = np.array(warm)
            theta, w, value, ok = check_supports_stacked(stacked, mask, p.delta1, p.delta2)
            self._newton_supports(stacked, ids, mask, theta, w, value, ok)
        else:
            theta, w, value = np.zeros((m, 2)), np.zeros((m, 2, n)), np.zeros(m)
            ok = np.zeros(m, dtype=bool)
        self._cold_supports(tgt, pts, ids, theta, w, value, ok)
        return theta, w, value

    def _newton_supports(self, stacked, ids, mask, theta, w, value, ok) -> None:
        """Pairs whose warm supports moved (ok False): two semismooth Newton steps from the new theta
        (local, no line search), in place; pairs that then pass keep their new supports."""
        p = self.params
        moved = ~ok
        for _ in range(2):
            if ok.all():
                break
            bad = np.flatnonzero(~ok)
            mask[bad] = projected_supports_stacked(stacked[bad], theta[bad], p.delta1, p.delta2)
            th, ww, val, okb = check_supports_stacked(stacked[bad], mask[bad], p.delta1, p.delta2)
            theta[bad], w[bad], value[bad], ok[bad] = th, ww, val, okb
        for k in np.flatnonzero(moved & ok):
            self._support[ids[k]] = mask[k]

    def _cold_supports(self, tgt, pts, ids, theta, w, value, ok) -> None:
        """New occluders or a jump (ok still False): cold solve with quadprog supports, in place."""
        if ok.all():
            return
        p = self.params
        bad = np.flatnonzero(~ok)
        val, al, be, th, s, t, *_ = solve_relaxed_batch(
            tgt[:, :2], pts[bad, :, :2], p.delta1, p.delta2, refine=1
        )
        theta[bad], w[bad, 0], w[bad, 1], value[bad] = th, al, be, val
        for k, b in enumerate(bad):
            self._support[ids[b]] = np.stack((s[k], t[k]))

    def _terms_vec(self, v_nom, tgt, pts, ids):
        """h (M,), psi_0 (M,), psi_1 (M,6), Delta (M,) of eqs. (32), (33) and Remark 6, vectorised over M
        (numpy arrays; for many occluders, where the per-pair float loops of _terms cost more)."""
        p = self.params
        m, n = pts.shape[0], pts.shape[1]
        n0 = tgt.shape[0]
        allp = np.concatenate((tgt, pts.reshape(-1, 3)))
        J = self._jbar_flat(allp)  # (P,2,6)
        theta, w, value = self._distances_vec(tgt, pts, ids)
        wm = np.zeros((m, allp.shape[0]))  # signed weights: alpha on the target, -beta on own points
        wm[:, :n0] = w[:, 0]
        rows, cols = self._index(m, n)
        wm[rows, cols] = -w[:, 1].ravel()
        G = (2.0 * wm)[:, :, None] * theta[:, None, :]  # (M,P,2) = dF/deta (eq. 30 / Danskin)
        psi1 = G.reshape(m, -1) @ J.reshape(-1, 6)  # (33b)
        gs = G.transpose(1, 0, 2) @ J[:, :, :3]  # (P,M,3) blocks of dF/deta S_j
        gs_norm = np.sqrt((gs * gs).sum(axis=(0, 2)))
        h = value - p.h_offset
        psi0 = p.gamma * h - (p.W * math.sqrt(n0 + n)) * gs_norm  # (33a)
        if p.margin > 0.0:
            delta = np.full(m, p.margin)
        else:
            jv = (J.reshape(-1, 6) @ v_nom).reshape(-1, 2)
            f3 = self._features[:, :3]
            s_w = p.W * np.sqrt((f3 * f3) @ self._sfro_coef)  # W |Sbar|_F bounds the own motion [px/s]
            rel = jv[None, :n0, None, :] - jv[n0:].reshape(m, 1, n, 2)  # (M,N0,N,2) relative rates
            s = np.sqrt((rel * rel).sum(axis=3).reshape(m, -1).max(axis=1))
            s += s_w[:n0].max() + s_w[n0:].reshape(m, n).max(axis=1)
            theta_norm = np.sqrt((theta * theta).sum(axis=1))
            delta = (2.0 * p.sample_period_s) * s * (p.gamma * theta_norm + s)  # T (2 g |th| s + 2 s^2)
        return h, psi0, psi1, delta

    def _distances_stacked(self, tgt, pts, ids, xy):
        """Relaxed distances of the target against M occluders with as many points: last frame's supports
        checked exactly pair by pair in plain floats (check_support_pair: far fewer numpy calls), the
        pairs whose supports moved get semismooth Newton steps (vectorised), the rest
        solve_relaxed_batch. xy: the (x, y) of target then occluder points as a list.
        -> theta [(x, y)] [px], weights [(alpha, beta)], value [h_tilde] [px^2], as Python lists."""
        p = self.params
        m, n = pts.shape[0], pts.shape[1]
        n0 = tgt.shape[0]
        warm = [self._support.get(j) for j in ids]
        if all(x is not None and x.shape == (2, n) for x in warm):
            tgt_xy = xy[:n0]
            theta, w, value, ok_l = [], [], [], []
            for k in range(m):
                sa, sb = warm[k].tolist()
                th, al, be, val, good = check_support_pair(
                    tgt_xy, xy[n0 + k * n : n0 + (k + 1) * n], sa, sb, p.delta1, p.delta2
                )
                theta.append(th)
                w.append((al, be))
                value.append(val)
                ok_l.append(good)
            if all(ok_l):
                return theta, w, value
            theta, w, value, ok = np.array(theta), np.array(w), np.array(value), np.array(ok_l)
            stacked = np.empty((m, 2, n, 2))
            stacked[:, 0] = tgt[:, :2]
            stacked[:, 1] = pts[:, :, :2]
            self._newton_supports(stacked, ids, np.array(warm), theta, w, value, ok)
        else:
            theta, w, value = np.zeros((m, 2)), np.zeros((m, 2, n)), np.zeros(m)
            ok = np.zeros(m, dtype=bool)
        self._cold_supports(tgt, pts, ids, theta, w, value, ok)
        return theta.tolist(), w.tolist(), value.tolist()

    def _terms(self, v_nom, tgt, pts, ids, allp):
        """h, psi_0, psi_1 (6-lists), Delta per occluder (eqs. 32, 33, Remark 6) as Python lists.

        allp (P,3): target then occluder points. One matmul gives, per point, Jbar of eq. (21) (u-row
        0-5, v-row 6-11; columns 0-2 and 6-8 are Sbar) and Jbar V_nom (12-13); the rest is plain floats
        over the few points with a nonzero Danskin weight (the supports): with g_p = theta^T Jbar_p,
        psi_1j = 2 sum_p w_p g_p and |dF/deta S_j| = 2 sqrt(sum_p w_p^2 |g_p[:3]|^2) (w_p = alpha on the
        target, -beta on own points).
        """
        p = self.params
        m, n = pts.shape[0], pts.shape[1]
        n0 = tgt.shape[0]
        JXa = self._jbar_ext(allp, v_nom)  # (P,14)
        theta, w, value = self._distances_stacked(tgt, pts, ids, allp[:, :2].tolist())
        h_off, gamma = p.h_offset, p.gamma
        w_robust = 2.0 * p.W * math.sqrt(n0 + n)
        if p.margin > 0.0:
            deltas = [p.margin] * m
        else:  # Remark 6, all occluders at once: s_j from the image rates Jbar V_nom and |Sbar|_F
            jv = JXa[:, 12:14].copy().view(complex)[:, 0]  # Jbar V_nom as u + i v [px/s]
            rel = np.abs(np.subtract.outer(jv[n0:], jv[:n0])).reshape(m, n * n0).max(axis=1)
            f3 = self._outer[:, :3]  # u_x/z, u_y/z, 1/z
            fro2 = (f3 * f3) @ self._ofro_coef  # |Sbar|_F^2 per point
            s_w = np.sqrt(fro2[n0:].reshape(m, n).max(axis=1)) + math.sqrt(fro2[:n0].max())
            two_t, W = 2.0 * p.sample_period_s, p.W
            deltas = [  # T (2 g |th| s + 2 s^2); W |Sbar|_F bounds the own motion [px/s]
                two_t * s * (gamma * math.hypot(*th) + s)
                for s, th in zip((rel + W * s_w).tolist(), theta, strict=True)
            ]
        JX = JXa[:, :9].tolist()  # Jbar u-row 0-5, v-row columns 0-2 (6-8): psi_1 needs 6, Sbar 3 + 3
        JV = JXa[:, 9:12].tolist()
        hs, psi0s, psi1s = [], [], []
        for k in range(m):
            tx, ty = theta[k]
            al, be = w[k]
            lo = n0 + k * n
            p0 = p1 = p2 = p3 = p4 = p5 = q = 0.0
            for r, rv, wt in zip(
                JX[:n0] + JX[lo : lo + n], JV[:n0] + JV[lo : lo + n], al + [-x for x in be], strict=True
            ):
                if wt:  # g = theta^T Jbar_p; psi_1 += w g; |.S|^2 += w^2 |g[:3]|^2
                    g0 = tx * r[0] + ty * r[6]
                    g1 = tx * r[1] + ty * r[7]
                    g2 = tx * r[2] + ty * r[8]
                    p0 += wt * g0
                    p1 += wt * g1
                    p2 += wt * g2
                    p3 += wt * (tx * r[3] + ty * rv[0])
                    p4 += wt * (tx * r[4] + ty * rv[1])
                    p5 += wt * (tx * r[5] + ty * rv[2])
                    q += wt * wt * (g0 * g0 + g1 * g1 + g2 * g2)
            h = value[k] - h_off  # (32)
            hs.append(h)
            psi0s.append(gamma * h - w_robust * math.sqrt(q))  # (33a)
            psi1s.append([2.0 * p0, 2.0 * p1, 2.0 * p2, 2.0 * p3, 2.0 * p4, 2.0 * p5])  # (33b)
        return hs, psi0s, psi1s, deltas

    def _jbar_ext(self, e: np.ndarray, v_nom: np.ndarray) -> np.ndarray:
        """(P,14): Jbar u-row (0-5), v-row (6-11) of eq. (21) and Jbar V_nom (12-13) for points e (P,3).

        The outer product (1/z, u_x, u_y, 1) x (u_x, u_y, 1) holds every feature of _jbar_flat (some
        twice; those rows of the coefficient matrix are zero), so Jbar is two numpy products.
        """
        P = e.shape[0]
        a = np.empty((P, 4))
        a[:, 1:3] = e[:, :2] - self._centre
        a[:, 0] = 1.0 / e[:, 2]
        a[:, 3] = 1.0
        F = (a[:, :, None] * a[:, None, 1:]).reshape(P, 12)
        self._outer = F  # reused by the margin: |Sbar|_F^2 = F[:, :3]^2 . (1, 1, fx^2 + fy^2)
        C = self._ocoef_ext
        C[:, 12:] = self._ocoef3 @ v_nom
        return F @ C

    def _filter(self, v_nom, tgt, occ, stacked, t0, allp=None) -> CbfResult:
        flags: list[str] = []
        if not occ:
            v = v_nom if self._bounds is None else np.clip(v_nom, -self._bounds, self._bounds)
            if not np.array_equal(v, v_nom):
                flags.append("bounded")
            self._v_prev = v
            return CbfResult(v, {}, {}, False, False, tuple(flags), time.perf_counter() - t0)
        ids = sorted(occ)
        self._forget_gone(occ)
        if stacked is not None and stacked.shape[1] == tgt.shape[0]:
            if allp is None:
                allp = np.concatenate((tgt, stacked.reshape(-1, 3)))
            if len(ids) <= PAIR_LOOP_MAX:
                terms = self._terms(v_nom, tgt, stacked, ids, allp)
            else:
                terms = self._terms_vec(v_nom, tgt, stacked, ids)
        else:  # mixed point counts: one pass per occluder (the stacked form needs N0 = Nj)
            parts = [self._terms_single(v_nom, tgt, occ[j], j) for j in ids]
            terms = tuple(np.concatenate([x[k] for x in parts]) for k in range(4))
        vl = v_nom.tolist()
        if isinstance(terms[0], list):  # few occluders: normalised rows in plain floats
            h_l, psi0_l, psi1_l, delta_l = terms
            psi1 = dict(zip(ids, np.array(psi1_l), strict=True))  # rows (6,)
            rows_l, rhs_l, lhs_l, norms_l = [], [], [], []
            for r, d, p0 in zip(psi1_l, delta_l, psi0_l, strict=True):
                nrm = math.hypot(*r)
                sc = nrm if nrm > 1e-12 else 1.0
                rn = [x / sc for x in r]
                b = (d - p0) / sc
                rows_l.append(rn)
                rhs_l.append(b)
                norms_l.append(nrm)
                lhs_l.append(sum(map(operator.mul, rn, vl)) - b)
        else:  # many occluders (arrays): normalised rows by numpy
            h_a, psi0_a, psi1_a, delta_a = terms
            h_l, psi0_l, delta_l = h_a.tolist(), psi0_a.tolist(), delta_a.tolist()
            psi1 = dict(zip(ids, psi1_a, strict=True))
            norms = np.sqrt((psi1_a * psi1_a).sum(axis=1))
            scale = np.where(norms > 1e-12, norms, 1.0)
            rows_n = psi1_a / scale[:, None]
            rhs_n = (delta_a - psi0_a) / scale
            rows_l, rhs_l, norms_l = rows_n.tolist(), rhs_n.tolist(), norms.tolist()
            lhs_l = (rows_n @ v_nom - rhs_n).tolist()
        hval = dict(zip(ids, h_l, strict=True))
        psi0 = dict(zip(ids, psi0_l, strict=True))
        margin = dict(zip(ids, delta_l, strict=True))
        if not math.isfinite(sum(lhs_l)):  # degenerate geometry: no constraint to trust, stop
            raise FloatingPointError("non-finite CBF constraint")
        bounds = self._bounds_l
        in_bounds = bounds is None or all(abs(x) <= b for x, b in zip(vl, bounds, strict=False))
        v = None
        lhs_min = min(lhs_l)
        if in_bounds and lhs_min >= -FEAS_TOL:
            v = v_nom  # already safe: the exact solution of (37)
            active = dict.fromkeys(ids, False)
        elif in_bounds and self.params.closed_form and sum(x < -FEAS_TOL for x in lhs_l) == 1:
            # one violated row: its projection is (37)'s exact solution if it keeps the others and the
            # bounds (KKT with a single active constraint, multiplier -lhs_j > 0); else OSQP decides
            k = lhs_l.index(lhs_min)
            cand = [x - lhs_min * y for x, y in zip(vl, rows_l[k], strict=False)]
            if (
                norms_l[k] > 1e-12
                and min(sum(map(operator.mul, r, cand)) - b for r, b in zip(rows_l, rhs_l, strict=False))
                >= -FEAS_TOL
                and (bounds is None or all(abs(x) <= b for x, b in zip(cand, bounds, strict=False)))
            ):
                v = np.array(cand)
                active = dict.fromkeys(ids, False)
                active[ids[k]] = True
                flags += ["active", "closed_form"]
        if v is None:
            rows_n, rhs_n = np.array(rows_l), np.array(rhs_l)
            active = dict.fromkeys(ids, False)
        else:
            rows_n = rhs_n = None
        return self._finish(t0, ids, v_nom, v, active, flags, rows_n, rhs_n, (hval, psi0, margin, psi1))

    def _finish(self, t0, ids, v_nom, v, active, flags, rows_n, rhs_n, terms) -> CbfResult:
        """The result of (37); v None: solve the QP with the normalised rows (rows_n V >= rhs_n)."""
        hval, psi0, margin, psi1 = terms
        infeasible = False
        slack = dict.fromkeys(ids, 0.0)
        if v is None:
            v, infeasible = self._solve_qp(rows_n, rhs_n, v_nom, flags)
            if v is None:
                return self._zero(("infeasible", "solver_failed"), t0, hval)
            resid = rows_n @ v - rhs_n
            if infeasible:
                flags.append("infeasible")
                slack = dict(zip(ids, np.maximum(-resid, 0.0).tolist(), strict=True))
            active = dict(zip(ids, (resid <= 1e-7).tolist(), strict=True))
            if True in active.values():
                flags.append("active")
            if self._bounds is not None and bool((np.abs(v) >= self._bounds - 1e-9).any()):
                flags.append("bounded")
        self._v_prev = v.copy()
        return CbfResult(
            v_cbf=v.copy(),
            h=hval,
            active=active,
            infeasible=infeasible,
            nonfinite=False,
            flags=tuple(flags),
            solve_time_s=time.perf_counter() - t0,
            slack=slack,
            margin=margin,
            psi0=psi0,
            psi1=psi1,
        )

    def _forget_gone(self, occ: Mapping[int, np.ndarray]) -> None:
        """Drop the warm starts of occluders that left the view."""
        for store in (self._theta, self._support):
            if not store.keys() <= occ.keys():
                for j in [j for j in store if j not in occ]:
                    del store[j]

    def _resolve_pairs(self, tgt, pts, ids, sol) -> None:
        """Pairs the kernel could not solve (sol[k, -1] == 0: more than SEARCH_MAX_POINTS points, or
        degenerate geometry): cold solve (common.geometry.solve_relaxed_batch), written back into sol;
        the new supports are stored as the plain path does."""
        n, n0 = pts.shape[1], tgt.shape[0]
        theta, value = sol[:, :2].copy(), sol[:, 2].copy()
        w = np.stack((sol[:, 3 : 3 + n0], sol[:, 3 + n0 : 3 + n0 + n]), axis=1)
        self._cold_supports(tgt, pts, ids, theta, w, value, sol[:, 3 + n0 + n] > 0.0)
        sol[:, :2] = theta
        sol[:, 2] = value
        sol[:, 3 : 3 + n0] = w[:, 0]
        sol[:, 3 + n0 : 3 + n0 + n] = w[:, 1]

    def _filter_kernel(self, v_nominal, target, occluders, t0) -> CbfResult | None:
        """The usual frame in one compiled call (cbf_kernel.filter_step): target and M occluders of as many
        points, last frame's supports. None when the input is not that case or fails validation: the
        general path then handles it (and names the bad argument)."""
        K = cbf_kernel
        v_nom = np.ascontiguousarray(v_nominal, dtype=float)
        tgt = np.asarray(target, dtype=float)
        if v_nom.shape != (6,) or tgt.ndim != 2 or tgt.shape[1] != 3 or not tgt.shape[0] or not occluders:
            return None
        occ = {int(k): np.asarray(a, dtype=float) for k, a in occluders.items()}
        ids = sorted(occ)
        parts = [occ[j] for j in ids]
        if any(a.shape != tgt.shape for a in parts):
            return None
        allp = np.concatenate([tgt] + parts)
        m, n0 = len(ids), tgt.shape[0]
        self._forget_gone(occ)
        key = (m, n0, n0)
        if key not in self._kbuf:
            self._kbuf[key] = (np.empty((m, 4 + 2 * n0)), np.empty((n0 + m * n0, 15)), np.empty((m, 2, n0)))
            self._ksup[key] = [None] * m
        sol, jac, sup = self._kbuf[key]
        copied = self._ksup[key]
        warm = [self._support.get(j) for j in ids]
        have = all(x is not None and x.shape == (2, n0) for x in warm)
        if have and any(a is not b for a, b in zip(warm, copied, strict=True)):
            for k, x in enumerate(warm):  # supports changed since last copied into the kernel's buffer
                sup[k] = x
            copied[:] = warm
        out = np.empty((m, K.OUT_COLS))
        vout = np.empty(6)
        code, k = K.filter_step(
            allp, n0, m, n0, sup, v_nom, self._jcoef, self._kprm, self._kbounds, self._kflags[have],
            sol, jac, out, vout,
        )  # fmt: skip
        if code == -3:
            return None
        how = sol[:, -1].tolist()  # 1: warm supports held, 2: new supports found by the kernel, 0: not solved
        for k, h in enumerate(how):
            if h == 2.0:
                copied[k] = self._support[ids[k]] = sup[k].copy()
        if code == -2:  # a pair the kernel could not solve: cold solve here, then rows and screen
            self._resolve_pairs(tgt, allp[n0:].reshape(m, n0, 3), ids, sol)
            K.rows(allp, n0, m, n0, v_nom, self._jcoef, self._kprm, sol, jac, out)
            code, k = K.screen(m, v_nom, out, self._kbounds, self.params.closed_form, FEAS_TOL, vout)
        if code == -1:
            raise FloatingPointError("non-finite CBF constraint")
        cols = out.T.tolist()
        terms = (
            dict(zip(ids, cols[K.H], strict=True)),
            dict(zip(ids, cols[K.PSI0], strict=True)),
            dict(zip(ids, cols[K.DELTA], strict=True)),
            dict(zip(ids, out[:, K.PSI1 : K.PSI1 + 6], strict=True)),  # views of this call's array
        )
        active = dict.fromkeys(ids, False)
        flags: list[str] = []
        if code == 0:
            return self._finish(t0, ids, v_nom, v_nom, active, flags, None, None, terms)
        if code == 1:
            active[ids[k]] = True
            flags += ["active", "closed_form"]
            return self._finish(t0, ids, v_nom, vout, active, flags, None, None, terms)
        rows_n = np.ascontiguousarray(out[:, K.ROW : K.ROW + 6])
        return self._finish(t0, ids, v_nom, None, active, flags, rows_n, out[:, K.RHS].copy(), terms)
