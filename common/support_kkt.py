"""The support-restricted KKT system of the relaxed distance (23), written once for every solver of it.

For a fixed support S of alpha (target points eta_0^i) and T of beta (occluder points eta_j^l), the KKT
system of (23) reduces, after eliminating the multipliers, to one 2x2 SPD system in theta [px]:

    A theta = c_S - c_T,        A = I + Sigma_S / delta1 + Sigma_T / delta2,

with c_S, Sigma_S the centroid [px] and scatter matrix sum_{i in S} (eta_i - c_S)(eta_i - c_S)^T [px^2] of
the support points. Then

    alpha_i = 1/|S| - (eta_0^i - c_S).theta / delta1,    beta_l = 1/|T| + (eta_j^l - c_T).theta / delta2;

evaluated off the support these formulas are minus the scaled multipliers of alpha_i >= 0, so the KKT
conditions are "formula >= -KKT_TOL on the support and <= KKT_TOL off it"; supports that pass give the
unique minimiser (the QP is strictly convex), and the dual identity
h_tilde = (c_S - c_T).theta + delta1/|S| + delta2/|T| [px^2] its value.

Users: the reference solver common/relaxed_solver.py (Newton and quadprog supports, then refinement) and
the compiled CBF kernel control_host/cbf/kernel.py (warm supports, exhaustive search). The functions here are
plain Python on small arrays, compiled by numba when it is installed (:func:`compiled`); numba's on-disk
cache does not notice a change of a callee in another file, so every compiled caller of
:func:`support_system` lives in this file.
"""

from __future__ import annotations

try:  # numba is a declared dependency; without it these functions run as plain Python
    from numba import njit
except ImportError:  # pragma: no cover - exercised only where numba cannot be installed
    njit = None

NUMBA = njit is not None  # whether compiled() compiles
KKT_TOL = 1e-9  # accepted KKT violation of the support formulas (dimensionless weights)
SEARCH_MAX_POINTS = 5  # exhaustive support search up to this many points per set (31 x 31 systems)


def compiled(fn):
    """numba.njit with the on-disk cache (without it where no cache directory is writable: a read-only
    install without NUMBA_CACHE_DIR compiles once per process); fn unchanged if numba is missing."""
    if njit is None:
        return fn
    try:
        return njit(cache=True)(fn)
    except RuntimeError:  # "cannot cache function ...: no locator available"
        return njit(fn)


def support_system(p0, p1, sa, sb, d1, d2, out):
    """Solve the support system of (23) for supports sa (N0,), sb (N,) (0/1) and check its KKT conditions.

    p0 (N0, >=2) target points, p1 (N, >=2) occluder points (u, v first) [px]; d1, d2 = delta1, delta2.
    Writes out[0:2] = theta [px] always; if the check passes also out[2] = h_tilde [px^2], out[3:3+N0] =
    alpha and out[3+N0:3+N0+N] = beta (clipped at 0) and returns True (then out holds the unique solution).
    Returns False at the first violated formula (most candidate supports of a search fail early) or for an
    empty support."""
    n0, n = p0.shape[0], p1.shape[0]
    i1, i2 = 1.0 / d1, 1.0 / d2
    ns = nt = 0.0
    sx = sy = tx = ty = 0.0
    for i in range(n0):
        if sa[i] > 0.0:
            ns += 1.0
            sx += p0[i, 0]
            sy += p0[i, 1]
    for l in range(n):
        if sb[l] > 0.0:
            nt += 1.0
            tx += p1[l, 0]
            ty += p1[l, 1]
    if ns == 0.0 or nt == 0.0:
        return False
    sx /= ns
    sy /= ns
    tx /= nt
    ty /= nt
    axx = ayy = 1.0
    axy = 0.0
    for i in range(n0):
        if sa[i] > 0.0:
            rx, ry = p0[i, 0] - sx, p0[i, 1] - sy
            axx += rx * rx * i1
            axy += rx * ry * i1
            ayy += ry * ry * i1
    for l in range(n):
        if sb[l] > 0.0:
            rx, ry = p1[l, 0] - tx, p1[l, 1] - ty
            axx += rx * rx * i2
            axy += rx * ry * i2
            ayy += ry * ry * i2
    bx, by = sx - tx, sy - ty
    det = axx * ayy - axy * axy
    thx = (ayy * bx - axy * by) / det
    thy = (axx * by - axy * bx) / det
    out[0] = thx
    out[1] = thy
    a0, b0 = 1.0 / ns, 1.0 / nt
    for i in range(n0):
        f = a0 - ((p0[i, 0] - sx) * thx + (p0[i, 1] - sy) * thy) * i1
        if sa[i] > 0.0:
            if not f >= -KKT_TOL:  # also False for NaN
                return False
            out[3 + i] = f if f > 0.0 else 0.0
        else:
            if not f <= KKT_TOL:
                return False
            out[3 + i] = 0.0
    for l in range(n):
        f = b0 + ((p1[l, 0] - tx) * thx + (p1[l, 1] - ty) * thy) * i2
        if sb[l] > 0.0:
            if not f >= -KKT_TOL:
                return False
            out[3 + n0 + l] = f if f > 0.0 else 0.0
        else:
            if not f <= KKT_TOL:
                return False
            out[3 + n0 + l] = 0.0
    out[2] = bx * thx + by * thy + d1 / ns + d2 / nt  # dual identity, exact at the support solution
    return True


def support_search(p0, p1, sa, sb, d1, d2, out):
    """Exhaustive support search: every nonempty (S, T) until one passes :func:`support_system` (the
    supports of the unique minimiser always do). Cost (2^N0 - 1)(2^N - 1) systems at most (225 for two
    tags); sa, sb end holding the winner, out its solution. Returns False if none passed (degenerate)."""
    n0, n = p0.shape[0], p1.shape[0]
    for ms in range(1, 1 << n0):
        for i in range(n0):
            sa[i] = 1.0 if (ms >> i) & 1 else 0.0
        for mt in range(1, 1 << n):
            for l in range(n):
                sb[l] = 1.0 if (mt >> l) & 1 else 0.0
            if support_system(p0, p1, sa, sb, d1, d2, out):
                return True
    return False


def stacked_supports(allp, n0, m, n, sup, have, d1, d2, sol):
    """Relaxed distance (23) of a target and M occluders stacked in allp (P, >=2) [px] (rows 0..N0 the
    target, then N rows per occluder): last frame's supports sup (M,2,>=max(N0,N)) checked exactly when
    ``have``, else (or if they moved) :func:`support_search` when N0, N <= SEARCH_MAX_POINTS.
    sol (M, 4+N0+N): the solution of :func:`support_system`, then sol[k, -1] = 1 (warm supports held),
    2 (new supports written to sup[k]) or 0 (not solved: the caller re-solves). Returns the count of 0s."""
    bad = 0
    p0 = allp[:n0]
    small = n0 <= SEARCH_MAX_POINTS and n <= SEARCH_MAX_POINTS
    for k in range(m):
        lo = n0 + k * n
        p1 = allp[lo : lo + n]
        sa, sb, row = sup[k, 0, :n0], sup[k, 1, :n], sol[k]
        if have and support_system(p0, p1, sa, sb, d1, d2, row):
            row[3 + n0 + n] = 1.0
        elif small and support_search(p0, p1, sa, sb, d1, d2, row):
            row[3 + n0 + n] = 2.0
        else:
            row[3 + n0 + n] = 0.0
            bad += 1
    return bad


support_system = compiled(support_system)
support_search = compiled(support_search)
stacked_supports = compiled(stacked_supports)
