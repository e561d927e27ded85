"""Sampled-data margin Delta_j of Remark 6 as a proven bound (derivation: docs/cbf-sampled-data.md).

The filter's twist V is held for one period T. For occluder j the continuous-time condition is
c(t) = hdot_j(t) + gamma h_j(t) >= 0; the QP certifies the sampled value ψ0 + ψ1 V at t_k. These functions
bound how far c(t) can fall below that value anywhere in [t_k, t_k + T] when every point's true velocity
satisfies |w_p(t) - w_hat_p| <= W_p (w_hat_p = 0, W_p = W: the paper's model):

    c(t) >= psi_0 + psi_1 V + R_k - Drop_j        =>     Delta_j = max(0, Drop_j - R_k)     [px^2/s]

(R_k: the robust term already inside psi_0; Drop_j: pair_drop, steps (i)-(v) of the doc). Per point:

    a_p = Jbar_p (V - (w_hat_p, 0))          the known image velocity at t_k [px/s]
    e_p = A_p T + B_p                         bound on |eta_dot_p(t) - a_p| over the hold [px/s]
    B_p = W_p |Sbar_p|_2,  A_p = |d/dt a_p|   (image acceleration of the point under the held twist)

both over a region of the image and depth the point provably cannot leave during T (bootstrapped: the
speed bound on the region times T fits inside it). Plain loops over float arrays, compiled by numba when
it is installed (the kernel, control_host/cbf/kernel.py, calls them; so does the plain path).
"""

from __future__ import annotations

import math

from common.support_kkt import compiled

PT_COLS = 3  # point_hold output per point: a_u, a_v [px/s], e [px/s]
# a point's motion row: w_hat (3) [m/s], W_p [m/s], Q11, Q22, Q33, Q12, Q13, Q23 [m^2/s^2] (point_hold)
MOTION_COLS = 10
# the kernel's per-pair output row (control_host/cbf/kernel.py): h [px^2], psi_0 [px^2/s], Delta [px^2/s],
# |psi_1|, rhs, lhs, normalised row (6), psi_1 (6), robust term of psi_0 [px^2/s]
OUT_COLS = 19
H, PSI0, DELTA, NORM, RHS, LHS, ROW, PSI1, ROBUST = 0, 1, 2, 3, 4, 5, 6, 12, 18
BOOTSTRAP_ITERS = 12


def point_hold(allp, v, motion, fx, fy, cx, cy, period, pt):
    """Per point p of allp (P,3) (u [px], v [px], z [m]): pt[p] = (a_u, a_v, e_p) for the held twist v (6,)
    [m/s, rad/s] and the motion row of the point (MOTION_COLS): estimated velocity w_hat [m/s], the
    error set {b + q : |b| <= W_p, q^T Q^-1 q <= 1} (ball radius W_p [m/s] plus the ellipsoid of shape Q
    [m^2/s^2], e.g. k^2 the EKF's velocity covariance; Q = 0: the ball alone).
    Returns False (and e_p = inf) if some point's region cannot be bootstrapped (depth would reach 0)."""
    ok = True
    for p in range(allp.shape[0]):
        x = allp[p, 0] - cx
        y = allp[p, 1] - cy
        z = allp[p, 2]
        v1 = v[0] - motion[p, 0]
        v2 = v[1] - motion[p, 1]
        v3 = v[2] - motion[p, 2]
        o1, o2, o3 = v[3], v[4], v[5]
        iz = 1.0 / z
        # the known image velocity at t_k: Jbar of eq. (21) applied to V - (w_hat, 0)
        pt[p, 0] = -fx * v1 * iz + x * v3 * iz + x * y * o1 / fy - (fx + x * x / fx) * o2 + fx / fy * y * o3
        pt[p, 1] = -fy * v2 * iz + y * v3 * iz + (fy + y * y / fy) * o1 - x * y * o2 / fx - fy / fx * x * o3
        wb = motion[p, 3]
        q11, q22, q33 = motion[p, 4], motion[p, 5], motion[p, 6]
        q12, q13, q23 = abs(motion[p, 7]), abs(motion[p, 8]), abs(motion[p, 9])
        wz = wb + math.sqrt(max(q33, 0.0))  # |e_z| <= W_p + sqrt(Q33) [m/s]
        av1, av2, av3, ao1, ao2, ao3 = abs(v1), abs(v2), abs(v3), abs(o1), abs(o2), abs(o3)
        r_px = 0.0  # region half-width in u and v [px]
        r_z = 0.0  # in depth [m]
        held = False
        sx = sy = sz = bb = xx = yy = zl = 0.0
        for _ in range(BOOTSTRAP_ITERS):
            xx = abs(x) + r_px
            yy = abs(y) + r_px
            zl = z - r_z
            zh = z + r_z
            if zl <= 0.0:
                break
            izl = 1.0 / zl
            au = (
                fx * av1 * izl
                + xx * av3 * izl
                + xx * yy * ao1 / fy
                + (fx + xx * xx / fx) * ao2
                + fx / fy * yy * ao3
            )
            avv = (
                fy * av2 * izl
                + yy * av3 * izl
                + (fy + yy * yy / fy) * ao1
                + xx * yy * ao2 / fx
                + fy / fx * xx * ao3
            )
            sa, sc = fx * fx + xx * xx, fy * fy + yy * yy  # Sbar Sbar^T z^2 = [[sa, sb], [sb, sc]]
            bb = wb * math.sqrt(0.5 * (sa + sc) + math.hypot(0.5 * (sa - sc), xx * yy)) * izl  # |Sbar|_2 W_p
            # ellipsoid: |Sbar q| <= sqrt(lambda_max(Sbar Q Sbar^T)), Sbar = M / z, M = [[-fx, 0, x], [0, -fy, y]];
            # M Q M^T's entries bounded by absolute values on the region (E11, E22 >= diagonal, E12 >= |off|)
            # and lambda_max(A) = max_u u^T A u <= lambda_max(E) (u -> (|u1|, |u2|)) for such bounds
            e11 = fx * fx * q11 + 2.0 * fx * xx * q13 + xx * xx * q33
            e22 = fy * fy * q22 + 2.0 * fy * yy * q23 + yy * yy * q33
            e12 = fx * fy * q12 + fx * yy * q13 + fy * xx * q23 + xx * yy * q33
            bb += math.sqrt(max(0.5 * (e11 + e22) + math.hypot(0.5 * (e11 - e22), e12), 0.0)) * izl
            sx = au + bb  # |u_dot| on the region [px/s]
            sy = avv + bb
            sz = av3 + yy * zh * ao1 / fy + xx * zh * ao2 / fx + wz  # |z_dot| [m/s]
            if period * max(sx, sy) <= r_px and period * sz <= r_z:
                held = True
                break
            r_px = max(r_px, 1.25 * period * max(sx, sy)) + 1e-9
            r_z = max(r_z, 1.25 * period * sz) + 1e-12
        if not held:
            pt[p, 2] = math.inf
            ok = False
            continue
        izl = 1.0 / zl
        # |partial a / partial (x, y, z)| on the region (a_u, a_v above differentiated)
        pux = av3 * izl + yy * ao1 / fy + 2.0 * xx * ao2 / fx
        puy = xx * ao1 / fy + fx / fy * ao3
        puz = (fx * av1 + xx * av3) * izl * izl
        pvx = yy * ao2 / fx + fy / fx * ao3
        pvy = av3 * izl + 2.0 * yy * ao1 / fy + xx * ao2 / fx
        pvz = (fy * av2 + yy * av3) * izl * izl
        acc = math.hypot(pux * sx + puy * sy + puz * sz, pvx * sx + pvy * sy + pvz * sz)  # |a_dot| [px/s^2]
        pt[p, 2] = acc * period + bb
    return ok


def extreme_mix(allp, pt, lo, n, nx, ny, ref, gap, sign):
    """Over convex weights on points lo..lo+n with sum(weight x gap_i) <= gap (gap_i = sign (ref - n.eta_i)
    >= 0): the (min, max) of sum(weight x q_i), q_i = n . a_i. A basic optimum mixes at most one point
    beyond the gap with the near ones, hence the closed form."""
    qlo = math.inf
    qhi = -math.inf
    for i in range(lo, lo + n):
        if sign * (nx * allp[i, 0] + ny * allp[i, 1] - ref) <= gap:
            q = nx * pt[i, 0] + ny * pt[i, 1]
            qlo = min(qlo, q)
            qhi = max(qhi, q)
    low, high = qlo, qhi
    for i in range(lo, lo + n):
        g = sign * (nx * allp[i, 0] + ny * allp[i, 1] - ref)
        if g > gap:
            q = nx * pt[i, 0] + ny * pt[i, 1]
            low = min(low, qlo - gap / g * max(qlo - q, 0.0))
            high = max(high, qhi + gap / g * max(q - qhi, 0.0))
    return low, high


def pair_drop(allp, n0, lo, n, pt, sol, k, d1, d2, gamma, period):
    """Drop_j of pair k (target = allp[:n0], occluder = allp[lo:lo+n]) from its relaxed solution
    sol[k] = (theta_x, theta_y, h_tilde, alpha (n0), beta (n), ...) and the point bounds pt [px^2/s]:
    c(t) >= gamma h_k + hdot_k - Drop_j over the hold, hdot_k = dF/deta (a) the known rate at t_k."""
    thx, thy, ht = sol[k, 0], sol[k, 1], sol[k, 2]
    rt = math.sqrt(max(ht, 0.0))  # sqrt(h_tilde) >= |theta| [px]
    rel = 0.0  # r: max relative known image speed of a (target, occluder) pair [px/s]
    e0 = ej = 0.0
    for i in range(n0):
        e0 = max(e0, pt[i, 2])
    for l in range(n):
        ej = max(ej, pt[lo + l, 2])
        for i in range(n0):
            rel = max(rel, math.hypot(pt[lo + l, 0] - pt[i, 0], pt[lo + l, 1] - pt[i, 1]))
    if not (math.isfinite(e0) and math.isfinite(ej)):
        return math.inf
    e = e0 + ej
    s = rel + e  # bound on every pair's relative speed during the hold [px/s]
    st = s * period
    eps = (
        4.0 * st * rt + 4.0 * st * st
    )  # (v): f_a(eta_k) <= h_tilde + eps for every weight optimal in the hold
    reach = math.sqrt(max(ht, 0.0) + eps)  # |theta_a(eta_k)| of those weights is below this [px]
    # (ii) the unknown part of the velocities and (iii) the motion of theta_a during the hold
    d_rate = 2.0 * (rt + st) * e + 2.0 * period * e * rel
    nth = math.hypot(thx, thy)
    if nth == 0.0:  # no direction: bound theta_a . u_a by reach x rel
        d_rate += 2.0 * reach * rel
        return d_rate + gamma * period * d_rate
    nx, ny = thx / nth, thy / nth
    m0 = math.inf
    mj = -math.inf
    for i in range(n0):
        m0 = min(m0, nx * allp[i, 0] + ny * allp[i, 1])
    for l in range(n):
        mj = max(mj, nx * allp[lo + l, 0] + ny * allp[lo + l, 1])
    dn = m0 - mj  # D_n: n . theta_a >= D_n for every weight a [px]
    gap = max(reach - dn, 0.0)  # G: the weighted gaps of those weights sum to at most this [px]
    lo0, hi0 = extreme_mix(allp, pt, 0, n0, nx, ny, m0, gap, 1.0)
    loj, hij = extreme_mix(allp, pt, lo, n, nx, ny, mj, gap, -1.0)
    y_lo, y_hi = lo0 - hij, hi0 - loj  # n . u_a over those weights [px/s]
    yk = 0.0  # n . u at t_k (the solution's weights)
    for i in range(n0):
        yk += sol[k, 3 + i] * (nx * pt[i, 0] + ny * pt[i, 1])
    for l in range(n):
        yk -= sol[k, 3 + n0 + l] * (nx * pt[lo + l, 0] + ny * pt[lo + l, 1])
    hdot_k = 2.0 * nth * yk  # the known part of hdot at t_k [px^2/s]
    # (iv)+(v) normal part: 2 (n . theta_a)(n . u_a) with n . theta_a in [D_n, reach]
    prod = min(dn * y_lo, dn * y_hi, reach * y_lo, reach * y_hi)
    d_rate += max(hdot_k - 2.0 * prod, 0.0)
    # tangential part: |n_perp . theta_a| <= sqrt(reach^2 - D_n^2), |n_perp . u_a| <= max over the pairs
    rel_t = 0.0
    for l in range(n):
        for i in range(n0):
            dx, dy = pt[i, 0] - pt[lo + l, 0], pt[i, 1] - pt[lo + l, 1]
            rel_t = max(rel_t, abs(ny * dx - nx * dy))
    tmax = math.sqrt(max(reach * reach - max(dn, 0.0) ** 2, 0.0))
    d_rate += 2.0 * tmax * rel_t
    # (i): h(t) >= h_k + tau min hdot, min hdot >= hdot_k - d_rate
    return d_rate + gamma * period * max(d_rate - hdot_k, 0.0)


def margins(allp, n0, m, n, v, prm, motion, sol, jac, out, pt):
    """Delta_j for the held twist v (6,) and the rows' rhs / lhs (row . v - rhs) at v.

    prm[11] (margin model): 0 none; 1 the old heuristic T (2 gamma |theta| s + 2 s^2); 2 the proven bound
    of control_host/cbf/margin.py (docs/cbf-sampled-data.md). prm[7] > 0: that fixed margin instead.
    Returns False if the bound could not be evaluated (then Delta = inf: no twist is certified)."""
    cx, cy, d1, d2, gamma, w_bound, margin, period = (
        prm[0],
        prm[1],
        prm[2],
        prm[3],
        prm[5],
        prm[6],
        prm[7],
        prm[8],
    )
    fx, fy, model = prm[9], prm[10], prm[11]
    ok = True
    if margin <= 0.0 and model == 1.0:
        for p in range(allp.shape[0]):
            ju = jv = 0.0
            for c in range(6):
                ju += jac[p, c] * v[c]
                jv += jac[p, 6 + c] * v[c]
            jac[p, 12] = ju
            jac[p, 13] = jv
    if margin <= 0.0 and model == 2.0:
        ok = point_hold(allp, v, motion, fx, fy, cx, cy, period, pt)
    fro_t = 0.0
    for i in range(n0):
        fro_t = max(fro_t, jac[i, 14])
    for k in range(m):
        lo = n0 + k * n
        if margin > 0.0:
            delta = margin
        elif model == 2.0:
            delta = max(0.0, pair_drop(allp, n0, lo, n, pt, sol, k, d1, d2, gamma, period) - out[k, ROBUST])
        elif model == 1.0:  # the heuristic: s_j bounds the relative image speed of the pair [px/s]
            rel = 0.0
            fro_o = 0.0
            for l in range(n):
                pl = lo + l
                fro_o = max(fro_o, jac[pl, 14])
                for i in range(n0):
                    rel = max(rel, math.hypot(jac[pl, 12] - jac[i, 12], jac[pl, 13] - jac[i, 13]))
            s = rel + w_bound * (math.sqrt(fro_o) + math.sqrt(fro_t))
            delta = 2.0 * period * s * (gamma * math.hypot(sol[k, 0], sol[k, 1]) + s)
        else:
            delta = 0.0
        out[k, DELTA] = delta
        nrm = out[k, NORM]
        sc = nrm if nrm > 1e-12 else 1.0
        rhs = (delta - out[k, PSI0]) / sc
        lhs = -rhs
        for c in range(6):
            lhs += out[k, ROW + c] * v[c]
        out[k, RHS] = rhs
        out[k, LHS] = lhs
    return ok


def margin_slopes(allp, n0, m, n, v, prm, motion, sol, jac, out, pt, d0, step, e, grad):
    """Forward differences grad[k, i] = (Delta_k(v + step e_i) - d0[k]) / step [px^2/s per (m/s, rad/s)] of
    :func:`margins` (d0 = Delta at v), all six in one compiled call. out is scratch (its Delta, rhs and lhs
    columns are overwritten), e (6,) scratch; a Delta of inf gives a NaN slope (the caller zeroes it)."""
    for i in range(6):
        e[i] = v[i]
    for i in range(6):
        e[i] += step
        margins(allp, n0, m, n, e, prm, motion, sol, jac, out, pt)
        for k in range(m):
            grad[k, i] = (out[k, DELTA] - d0[k]) / step
        e[i] = v[i]


# compiled like control_host/cbf/kernel.py (cached: every compiled callee is in this file)
extreme_mix = compiled(extreme_mix)
point_hold = compiled(point_hold)
pair_drop = compiled(pair_drop)
margins = compiled(margins)
margin_slopes = compiled(margin_slopes)
