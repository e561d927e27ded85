"""Problem (19) with the slack (20) as a parametric CasADi NLP, in two equivalent formulations.

Both formulations take the same parameter vector (see :func:`param_layout`): the measured centred
target points (4,2) [px], their velocity estimates w_hat (4,3) [m/s], the fixed depths z(n|k)
(N,4) [m] (after Remark 2), the desired corners (4,2) [px], and the same three blocks per occluder.

``fast`` (ours) -- the same optimum, fewer variables:
  * the states eta(n|k) are eliminated by substituting the Euler recursion (19b)-(19c) (with z fixed,
    the state is an explicit function of V(0..n-1|k); this is single shooting of the same dynamics);
  * lambda and mu are eliminated: (19e)-(19g) are equivalent to lambda = Gamma^T nu + xi 1 >= 0 and
    mu = -Lambda^T nu + zeta 1 >= 0, so they become inequality constraints on (nu, xi, zeta, V);
  * decision variables: V (N,6) and, per occluder and stage n = 1..N, (nu (2), xi, zeta, delta).
``reference`` -- the paper's straightforward transcription: every state eta(n|k), V, lambda, mu, xi,
  zeta, nu and delta are variables, dynamics and (19f)-(19g) are equality constraints.

Stages: (19d)-(19g) hold for n in [N] = 1..N; the FOV bounds (19i) for n = 1..N as well (eta(0|k) is
the measurement, a constant: bounding it would only make the problem infeasible when the target is
already near the border). Cost (19a) plus p * sum delta^2 (Remark 2).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import casadi as ca
import numpy as np

from control_host.mpc.model import image_rates_ca

N0 = 4  # target feature points (tag corners TL TR BR BL)


@dataclass(frozen=True)
class ProblemConfig:
    """Everything that is baked into a built problem (fixed for the life of an Mpc)."""

    horizon: int  # N
    dt: float  # T [s]
    fx: float  # [px]
    fy: float  # [px]
    q: float  # Q = q I_8
    q_terminal: float  # Q_N = q_terminal I_8
    r: tuple[float, ...]  # R diagonal (6,)
    slack_penalty: float  # p
    d_min: float  # [px]
    v_max: tuple[float, ...]  # (19h): -v_max <= V <= v_max [m/s, rad/s]
    fov_lo: tuple[float, float]  # (19i) lower bound, centred [px]
    fov_hi: tuple[float, float]  # (19i) upper bound, centred [px]


def param_layout(N: int, occ_points: tuple[int, ...]) -> dict[str, slice]:
    """Slices of the parameter vector: 'tgt_uv', 'tgt_w', 'tgt_z', 'desired', 'occ{j}_uv' ..."""
    sizes = [("tgt_uv", N0 * 2), ("tgt_w", N0 * 3), ("tgt_z", N * N0), ("desired", N0 * 2)]
    for j, nj in enumerate(occ_points):
        sizes += [(f"occ{j}_uv", nj * 2), (f"occ{j}_w", nj * 3), (f"occ{j}_z", N * nj)]
    out, k = {}, 0
    for name, size in sizes:
        out[name] = slice(k, k + size)
        k += size
    out["size"] = slice(0, k)
    return out


def _object_params(P, lay, name: str, npts: int, N: int):
    uv = ca.reshape(P[lay[f"{name}_uv"]], 2, npts)  # column i = point i
    w = ca.reshape(P[lay[f"{name}_w"]], 3, npts)
    z = ca.reshape(P[lay[f"{name}_z"]], npts, N)  # column n = depths at stage n
    return uv, w, z


def _step(ux, uy, zn, Vn, wi, cfg: ProblemConfig):
    du, dv = image_rates_ca(ux, uy, zn, Vn, wi, cfg.fx, cfg.fy)
    return ux + cfg.dt * du, uy + cfg.dt * dv


def _residuals(tgt_states, V, desired, cfg: ProblemConfig):
    """(19a) as a sum of squares r^T r: tgt_states[n] = (2, 4) matrix of target points at stage n."""
    N = cfg.horizon
    sqrt_r = ca.DM(np.sqrt(np.asarray(cfg.r)))
    res = [
        np.sqrt(cfg.q if n < N else cfg.q_terminal) * ca.vec(tgt_states[n] - desired) for n in range(N + 1)
    ]
    res += [sqrt_r * V[:, n] for n in range(N)]
    return ca.vertcat(*res)


def _cost_terms(tgt_states, V, desired, cfg: ProblemConfig):
    r = _residuals(tgt_states, V, desired, cfg)
    return ca.dot(r, r)


@dataclass(frozen=True)
class Built:
    """A built problem: the solver plus the index maps the runtime needs to pack and unpack."""

    solver: ca.Function
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    occ_points: tuple[int, ...]
    n_param: int
    idx_V: np.ndarray  # (N,6) indices into x
    idx_occ: np.ndarray  # (M,N,5) indices into x of (nu0, nu1, xi, zeta, delta)
    idx_g_stage: list  # per g block: (N, k) index arrays (for shifting duals); fast only
    predicted: ca.Function  # (x, p) -> target points (2, 4*(N+1)) centred
    gn: ca.Function | None = None  # fast: (x, p) -> (r_V, dr_V/dV, g_fov, dg_fov/dV) for the SQP (r_V: (19a)
    # residuals without the slack ones sqrt(p) delta)
    gb: list | None = None  # fast: per occluder (x, p) -> (g_j, dg_j/d[V, occ_j]) (its block rows)
    fr: ca.Function | None = None  # fast: (x, p) -> (r, g)
    geo: ca.Function | None = None  # fast: (x, p) -> (2, (N0 + sum Nj) N) all points at stages 1..N
    idx_states: list | None = None  # reference: per object (N+1, npts, 2) indices of the states in x
    idx_lam: list | None = None  # reference: per occluder (N, N0) indices of lambda
    idx_mu: list | None = None  # reference: per occluder (N, Nj) indices of mu
    slack_penalty: float = 0.0  # p of Remark 2 (the SQP adds the slack residuals' 2p I itself)
    cfg: ProblemConfig | None = None  # what it was built from (the SQP's merit uses the weights)


def _rollout(uv, w, z, npts: int, V, cfg: ProblemConfig) -> list:
    """The points' image positions at stages 0..N under V by the Euler step (11): list of (2, npts)."""
    states = [uv]
    cur = [(uv[0, i], uv[1, i]) for i in range(npts)]
    for n in range(cfg.horizon):
        cur = [_step(cur[i][0], cur[i][1], z[i, n], V[:, n], w[:, i], cfg) for i in range(npts)]
        states.append(ca.vertcat(*[ca.horzcat(*[c[0] for c in cur]), ca.horzcat(*[c[1] for c in cur])]))
    return states


def _fast_bounds(cfg: ProblemConfig, M: int, nx: int):
    """Box bounds of the fast formulation's x = (V, per occluder (nu, xi, zeta, delta) per stage):
    (19h) on V, 0 <= delta <= d_min. -> (lbx, ubx, idx_V (N,6), idx_occ (M,N,5))."""
    N = cfg.horizon
    lbx, ubx = np.full(nx, -np.inf), np.full(nx, np.inf)
    idx_V = np.arange(6 * N).reshape(N, 6)
    lbx[idx_V] = -np.asarray(cfg.v_max)
    ubx[idx_V] = np.asarray(cfg.v_max)
    idx_occ = (6 * N + np.arange(5 * N * M)).reshape(M, N, 5) if M else np.zeros((0, N, 5), int)
    if M:
        lbx[idx_occ[:, :, 4]] = 0.0
        ubx[idx_occ[:, :, 4]] = cfg.d_min
    return lbx, ubx, idx_V, idx_occ


def _sqp_functions(x, P, V, occ, tgt, desired, fov, occ_g, occ_states, gvec, cfg: ProblemConfig):
    """The CasADi functions the Gauss-Newton SQP evaluates: (gn, gb, fr, geo)."""
    M = len(occ)
    deltas = [occ[j][4, :].T for j in range(M)]
    r = ca.vertcat(_residuals(tgt, V, desired, cfg), *[np.sqrt(cfg.slack_penalty) * d for d in deltas])
    g_fov = ca.vertcat(*fov)
    # Gauss-Newton pieces in V only: the slack residuals sqrt(p) delta are linear in x (their block of
    # J^T J is 2p I, added by the SQP), so a Jacobian over all of x would be mostly zeros (M = 10:
    # 176 x 392 instead of 106 x 42) and J^T J ten times the flops
    r_v = _residuals(tgt, V, desired, cfg)
    gn = ca.Function(
        "gn",
        [x, P],
        [r_v, ca.densify(ca.jacobian(r_v, ca.vec(V))), g_fov, ca.densify(ca.jacobian(g_fov, ca.vec(V)))],
    )
    gb = [
        ca.Function(
            f"gb{j}", [x, P], [gj, ca.densify(ca.jacobian(gj, ca.vertcat(ca.vec(V), ca.vec(occ[j]))))]
        )
        for j, gj in enumerate(occ_g)
    ]
    fr = ca.Function("fr", [x, P], [r, gvec])
    geo = ca.Function("geo", [x, P], [ca.horzcat(*tgt[1:], *[ca.horzcat(*s[1:]) for s in occ_states])])
    return gn, gb, fr, geo


def _built(name, x, P, J, g, lbg, ubg, bounds, predicted, occ_points, solver_opts: dict) -> Built:
    """IPOPT on the NLP min J(x; P) s.t. lbg <= g <= ubg, ``bounds`` = (lbx, ubx, idx_V, idx_occ), and
    the target's predicted points (the stage matrices ``predicted``) as a function of (x, p): the part of
    a Built both transcriptions share."""
    lbx, ubx, idx_V, idx_occ = bounds
    solver = ca.nlpsol(name, "ipopt", {"x": x, "p": P, "f": J, "g": g}, solver_opts)
    pred = ca.Function("pred", [x, P], [ca.horzcat(*predicted)])
    lbg, ubg = np.concatenate(lbg), np.concatenate(ubg)
    return Built(solver, lbx, ubx, lbg, ubg, occ_points, P.shape[0], idx_V, idx_occ, [], pred)


def build_fast(cfg: ProblemConfig, occ_points: tuple[int, ...], solver_opts: dict) -> Built:
    N, M = cfg.horizon, len(occ_points)
    lay = param_layout(N, occ_points)
    P = ca.SX.sym("p", lay["size"].stop)
    V = ca.SX.sym("V", 6, N)
    occ = [ca.SX.sym(f"o{j}", 5, N) for j in range(M)]  # rows: nu0 nu1 xi zeta delta

    tgt_uv, tgt_w, tgt_z = _object_params(P, lay, "tgt", N0, N)
    tgt = _rollout(tgt_uv, tgt_w, tgt_z, N0, V, cfg)
    desired = ca.reshape(P[lay["desired"]], 2, N0)
    J = _cost_terms(tgt, V, desired, cfg)

    g, lbg, ubg, g_blocks = [], [], [], []
    k = 0
    fov = [ca.vec(tgt[n]) for n in range(1, N + 1)]  # (8,) per stage, rows u0 v0 u1 v1 ...
    g += fov
    lbg += [np.tile(cfg.fov_lo, N0)] * N
    ubg += [np.tile(cfg.fov_hi, N0)] * N
    g_blocks.append(np.arange(k, k + 8 * N).reshape(N, 8))
    k += 8 * N
    occ_states, occ_g = [], []
    for j, nj in enumerate(occ_points):
        uv, w, z = _object_params(P, lay, f"occ{j}", nj, N)
        states = _rollout(uv, w, z, nj, V, cfg)
        occ_states.append(states)
        width = N0 + nj + 2
        g_first = len(g)
        for n in range(N):
            nu, xi, zeta, delta = occ[j][0:2, n], occ[j][2, n], occ[j][3, n], occ[j][4, n]
            lam = ca.mtimes(tgt[n + 1].T, nu) + xi  # lambda = Gamma^T nu + xi 1 >= 0
            mu = -ca.mtimes(states[n + 1].T, nu) + zeta  # mu = -Lambda^T nu + zeta 1 >= 0
            g += [lam, mu, ca.dot(nu, nu), -xi - zeta + delta]
            lbg += [np.zeros(N0), np.zeros(nj), [-np.inf], [cfg.d_min]]
            ubg += [np.full(N0, np.inf), np.full(nj, np.inf), [1.0], [np.inf]]
            J += cfg.slack_penalty * delta**2
        g_blocks.append(np.arange(k, k + width * N).reshape(N, width))
        k += width * N
        occ_g.append(ca.vertcat(*g[g_first:]))

    x = ca.vertcat(ca.vec(V), *[ca.vec(o) for o in occ])
    gvec = ca.vertcat(*g)
    built = _built(
        "mpc_fast", x, P, J, gvec, lbg, ubg, _fast_bounds(cfg, M, x.shape[0]), tgt, occ_points, solver_opts
    )
    gn, gb, fr, geo = _sqp_functions(x, P, V, occ, tgt, desired, fov, occ_g, occ_states, gvec, cfg)
    return dataclasses.replace(
        built, idx_g_stage=g_blocks, gn=gn, gb=gb, fr=fr, geo=geo, slack_penalty=cfg.slack_penalty, cfg=cfg
    )


def _reference_indices(N: int, occ_points: tuple[int, ...]):
    """Where the states, lambda and mu of the reference transcription sit in x (V and the occluder
    blocks are :func:`build_reference`'s). -> (idx_states [(N+1,Nj,2)], idx_lam [(N,N0)], idx_mu [(N,Nj)])."""
    idx_states, k = [], 0
    for n_o in (N0, *occ_points):  # object-major, then stage, then column-major (u0 v0 u1 v1 ...)
        idx_states.append((k + np.arange(2 * n_o * (N + 1))).reshape(N + 1, n_o, 2))
        k += 2 * n_o * (N + 1)
    k += 6 * N
    idx_lam, idx_mu = [], []
    for _ in occ_points:
        idx_lam.append((k + np.arange(N0 * N)).reshape(N, N0))
        k += N0 * N
    for nj in occ_points:
        idx_mu.append((k + np.arange(nj * N)).reshape(N, nj))
        k += nj * N
    return idx_states, idx_lam, idx_mu


def _reference_bounds(cfg: ProblemConfig, occ_points: tuple[int, ...], nx: int):
    """Box bounds of the reference x = (states, V, lambda, mu, occluder blocks): (19h) on V, (19e)
    lambda, mu >= 0, 0 <= delta <= d_min. -> (lbx, ubx, idx_V (N,6), idx_occ (M,N,5))."""
    N, M = cfg.horizon, len(occ_points)
    n_states = sum(2 * k * (N + 1) for k in (N0, *occ_points))
    lbx, ubx = np.full(nx, -np.inf), np.full(nx, np.inf)
    idx_V = (n_states + np.arange(6 * N)).reshape(N, 6)
    lbx[idx_V], ubx[idx_V] = -np.asarray(cfg.v_max), np.asarray(cfg.v_max)
    k = n_states + 6 * N
    n_lm = N * (N0 * M + sum(occ_points))
    lbx[k : k + n_lm] = 0.0  # (19e): lambda >= 0, mu >= 0
    k += n_lm
    idx_occ = (k + np.arange(5 * N * M)).reshape(M, N, 5) if M else np.zeros((0, N, 5), int)
    if M:
        lbx[idx_occ[:, :, 4]], ubx[idx_occ[:, :, 4]] = 0.0, cfg.d_min
    return lbx, ubx, idx_V, idx_occ


def build_reference(cfg: ProblemConfig, occ_points: tuple[int, ...], solver_opts: dict) -> Built:
    """The paper's transcription of (19)+(20): states, V, lambda, mu, xi, zeta, nu, delta all variables."""
    N, M = cfg.horizon, len(occ_points)
    lay = param_layout(N, occ_points)
    P = ca.SX.sym("p", lay["size"].stop)
    npts = [N0, *occ_points]
    S = [[ca.SX.sym(f"s{o}_{n}", 2, npts[o]) for n in range(N + 1)] for o in range(M + 1)]
    V = ca.SX.sym("V", 6, N)
    lam = [ca.SX.sym(f"lam{j}", N0, N) for j in range(M)]
    mu = [ca.SX.sym(f"mu{j}", occ_points[j], N) for j in range(M)]
    occ = [ca.SX.sym(f"o{j}", 5, N) for j in range(M)]  # nu0 nu1 xi zeta delta (same as fast)
    g, lbg, ubg = [], [], []

    def eq(expr):
        g.append(ca.vec(expr))
        lbg.append(np.zeros(expr.numel()))
        ubg.append(np.zeros(expr.numel()))

    desired = ca.reshape(P[lay["desired"]], 2, N0)
    for o in range(M + 1):
        name = "tgt" if o == 0 else f"occ{o - 1}"
        uv, w, z = _object_params(P, lay, name, npts[o], N)
        eq(S[o][0] - uv)  # (19b)
        for n in range(N):  # (19c)
            nxt = [
                _step(S[o][n][0, i], S[o][n][1, i], z[i, n], V[:, n], w[:, i], cfg) for i in range(npts[o])
            ]
            eq(S[o][n + 1] - ca.vertcat(ca.horzcat(*[a for a, _ in nxt]), ca.horzcat(*[b for _, b in nxt])))
    J = _cost_terms(S[0], V, desired, cfg)
    for n in range(1, N + 1):  # (19i)
        g.append(ca.vec(S[0][n]))
        lbg.append(np.tile(cfg.fov_lo, N0))
        ubg.append(np.tile(cfg.fov_hi, N0))
    for j in range(M):
        for n in range(N):
            nu, xi, zeta, delta = occ[j][0:2, n], occ[j][2, n], occ[j][3, n], occ[j][4, n]
            eq(ca.mtimes(S[0][n + 1].T, nu) - lam[j][:, n] + xi)  # (19f)
            eq(-ca.mtimes(S[j + 1][n + 1].T, nu) - mu[j][:, n] + zeta)  # (19g)
            g += [ca.dot(nu, nu), -xi - zeta + delta]  # (19e) norm, (20)
            lbg += [[-np.inf], [cfg.d_min]]
            ubg += [[1.0], [np.inf]]
            J += cfg.slack_penalty * delta**2
    parts = [ca.vec(s) for obj in S for s in obj] + [ca.vec(V)]
    parts += [ca.vec(a) for a in lam] + [ca.vec(b) for b in mu] + [ca.vec(o) for o in occ]
    x = ca.vertcat(*parts)
    bounds = _reference_bounds(cfg, occ_points, x.shape[0])
    built = _built("mpc_reference", x, P, J, ca.vertcat(*g), lbg, ubg, bounds, S[0], occ_points, solver_opts)
    idx_states, idx_lam, idx_mu = _reference_indices(N, occ_points)
    return dataclasses.replace(built, idx_states=idx_states, idx_lam=idx_lam, idx_mu=idx_mu)
