"""Sampled-data margin Delta_j of Remark 6 as a proven bound (derivation: docs/cbf-sampled-data.md).

The filter's twist V is held for one period T. For occluder j the continuous-time condition is
c(t) = hdot_j(t) + gamma h_j(t) >= 0; the QP certifies the sampled value ψ0 + ψ1 V at t_k. These functions
bound how far c(t) can fall below that value anywhere in [t_k, t_k + T] when every point's true velocity
satisfies |w_p(t) - w_hat_p| <= W_p (w_hat_p = 0, W_p = W: the paper's model):

    c(t) >= psi_0 + psi_1 V + R_k - Drop_j        =>     Delta_j = max(0, Drop_j - R_k)     [px^2/s]

(R_k: the robust term already inside psi_0). Drop_j = 2 gamma sqrt(h~) s T + 2 (sqrt(h~) + s T)(e_0 + e_j)
+ 2 s T r + 2 rho_theta r + K_switch (steps (i)-(v) of the doc). Per point (point_hold):

    a_p = Jbar_p (V - (w_hat_p, 0))          the known image velocity at t_k [px/s]
    e_p = A_p T + B_p                         bound on |eta_dot_p(t) - a_p| over the hold [px/s]
    B_p = W_p |Sbar_p|_2,  A_p = |d/dt a_p|   (image acceleration of the point under the held twist)

both over a region of the image and depth the point provably cannot leave during T (bootstrapped: the
speed bound on the region times T fits inside it). Written as plain loops over float arrays so numba
compiles the same code for the kernel (control_host/cbf_kernel.py); called as Python by the plain path.
"""

from __future__ import annotations

import math

PT_COLS = 3  # point_hold output per point: a_u, a_v [px/s], e [px/s]
BOOTSTRAP_ITERS = 12


def point_hold(allp, v, motion, fx, fy, cx, cy, period, pt):
    """Per point p of allp (P,3) (u [px], v [px], z [m]): pt[p] = (a_u, a_v, e_p) for the held twist v (6,)
    [m/s, rad/s], estimated point velocity motion[p, :3] [m/s] and its error bound motion[p, 3] [m/s].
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
            au = fx * av1 * izl + xx * av3 * izl + xx * yy * ao1 / fy + (fx + xx * xx / fx) * ao2 + fx / fy * yy * ao3
            avv = fy * av2 * izl + yy * av3 * izl + (fy + yy * yy / fy) * ao1 + xx * yy * ao2 / fx + fy / fx * xx * ao3
            sa, sc = fx * fx + xx * xx, fy * fy + yy * yy  # Sbar Sbar^T z^2 = [[sa, sb], [sb, sc]]
            bb = wb * math.sqrt(0.5 * (sa + sc) + math.hypot(0.5 * (sa - sc), xx * yy)) * izl  # |Sbar|_2 W_p
            sx = au + bb  # |u_dot| on the region [px/s]
            sy = avv + bb
            sz = av3 + yy * zh * ao1 / fy + xx * zh * ao2 / fx + wb  # |z_dot| [m/s]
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


def pair_drop(allp, n0, lo, n, pt, sol, k, d1, d2, gamma, period):
    """Drop_j of pair k (target = allp[:n0], occluder = allp[lo:lo+n]) from its relaxed solution
    sol[k] = (theta_x, theta_y, h_tilde, alpha (n0), beta (n), ...) and the point bounds pt [px^2/s]."""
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
    s = rel + e0 + ej  # bound on every pair's relative speed during the hold [px/s]
    st = s * period
    eps = 4.0 * st * rt + 4.0 * st * st  # near-minimiser tolerance of step (v) [px^2]
    dd = d1 + d2
    rho = math.sqrt(dd + eps) + math.sqrt(dd)  # |theta_a - theta_k| for near minimisers [px]
    drop = 2.0 * gamma * rt * st + 2.0 * (rt + st) * (e0 + ej) + 2.0 * st * rel
    nth = math.hypot(thx, thy)
    if nth == 0.0:
        return drop + 2.0 * rho * rel
    nx, ny = thx / nth, thy / nth
    rel_n = rel_t = 0.0  # normal / tangential parts of the pairs' known relative velocities [px/s]
    for l in range(n):
        for i in range(n0):
            dx, dy = pt[lo + l, 0] - pt[i, 0], pt[lo + l, 1] - pt[i, 1]
            rel_n = max(rel_n, abs(nx * dx + ny * dy))
            rel_t = max(rel_t, abs(ny * dx - nx * dy))
    if True:  # support switch (v): weights that can become optimal during the hold
        m0 = math.inf
        mj = -math.inf
        for i in range(n0):
            m0 = min(m0, nx * allp[i, 0] + ny * allp[i, 1])
        for l in range(n):
            mj = max(mj, nx * allp[lo + l, 0] + ny * allp[lo + l, 1])
        reach = math.sqrt(max(ht, 0.0) + eps)  # |theta_a| of every near minimiser is below this [px]
        gap = max(reach - (m0 - mj), 0.0)  # G: sum of weighted gaps allowed [px]
        # (iv): theta_a - theta_k has normal part in [D_n - |theta_k|, reach - |theta_k|] (plus the
        # relaxation's sqrt(d1 + d2) either side) and tangential part <= rho
        dn = max(reach - nth, nth - (m0 - mj)) + math.sqrt(dd)
        drop += 2.0 * (min(rho, dn) * rel_n + rho * rel_t)
        qk = 0.0  # n . (sum alpha a) at t_k
        qmin = math.inf
        for i in range(n0):
            q = nx * pt[i, 0] + ny * pt[i, 1]
            qk += sol[k, 3 + i] * q
            if nx * allp[i, 0] + ny * allp[i, 1] - m0 <= gap:
                qmin = min(qmin, q)
        low = qmin
        for i in range(n0):
            g = nx * allp[i, 0] + ny * allp[i, 1] - m0
            if g > gap:
                q = nx * pt[i, 0] + ny * pt[i, 1]
                low = min(low, qmin - gap / g * max(qmin - q, 0.0))
        qj = 0.0
        qmax = -math.inf
        for l in range(n):
            q = nx * pt[lo + l, 0] + ny * pt[lo + l, 1]
            qj += sol[k, 3 + n0 + l] * q
            if mj - (nx * allp[lo + l, 0] + ny * allp[lo + l, 1]) <= gap:
                qmax = max(qmax, q)
        high = qmax
        for l in range(n):
            g = mj - (nx * allp[lo + l, 0] + ny * allp[lo + l, 1])
            if g > gap:
                q = nx * pt[lo + l, 0] + ny * pt[lo + l, 1]
                high = max(high, qmax + gap / g * max(q - qmax, 0.0))
        drop += 2.0 * nth * (max(qk - low, 0.0) + max(high - qj, 0.0))
    return drop
