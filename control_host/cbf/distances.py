"""Relaxed distances (23) of every (target, occluder) pair for one filter step (control_host/cbf/filter.py).

The compiled support check / search of control_host/cbf/kernel.py when the point counts match; else (the
reference path, use_kernel False, and pairs the kernel could not solve) last frame's supports checked by the
same support KKT system (common/support_kkt.py) and the reference solver common/relaxed_solver.py
(semismooth Newton from the failed check's theta, cold quadprog supports).
Warm starts (supports, theta) are kept per occluder id and dropped when it leaves the view.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from common.relaxed_solver import solve_relaxed_batch
from common.support_kkt import support_system
from control_host.cbf import kernel as cbf_kernel


class RelaxedDistances:
    """Mixin of CbfFilter: needs self.params, self.use_kernel, self._kbuf, self._ksup, self._support,
    self._theta."""

    def _distances(self, allp, tgt, n0, m, n, ids, key, sol) -> None:
        """sol[k] = (theta, h_tilde, alpha, beta, how) of every pair: the compiled support check / search
        when use_kernel (equal point counts), else (and for pairs it could not solve) the reference path."""
        K = cbf_kernel
        pts = allp[n0:].reshape(m, n, 3)
        if self.use_kernel and n == n0:
            _s, _j, sup, _p = self._kbuf[key]
            copied = self._ksup[key]
            warm = [self._support.get(j) for j in ids]
            have = all(x is not None and x.shape == (2, n0) for x in warm)
            if have and any(a is not b for a, b in zip(warm, copied, strict=True)):
                for k, x in enumerate(warm):
                    sup[k] = x
                copied[:] = warm
            K.supports(allp, n0, m, n, sup, have, self.params.delta1, self.params.delta2, sol)
            for k, h in enumerate(sol[:, -1].tolist()):
                if h == 2.0:
                    copied[k] = self._support[ids[k]] = sup[k].copy()
            if (sol[:, -1] == 0.0).any():
                self._resolve_pairs(tgt, pts, ids, sol)
            return
        if n == n0:
            theta, w, value = self._distances_ref(tgt, pts, ids)
        else:
            j = ids[0]
            val, al, be, th, *_ = solve_relaxed_batch(tgt[:, :2], pts[:, :, :2], self.params.delta1,
                                                      self.params.delta2, theta0=self._theta.get(j), refine=1)  # fmt: skip
            self._theta[j] = th[0]
            theta, value = th, val
            sol[:, 3 : 3 + n0], sol[:, 3 + n0 : 3 + n0 + n] = al, be
            sol[:, :2], sol[:, 2], sol[:, -1] = theta, value, 1.0
            return
        sol[:, :2], sol[:, 2] = theta, value
        sol[:, 3 : 3 + n0], sol[:, 3 + n0 : 3 + n0 + n] = w[:, 0], w[:, 1]
        sol[:, -1] = 1.0

    def _distances_ref(self, tgt, pts, ids):
        """The reference path's distances (use_kernel False): last frame's supports checked exactly
        (common.support_kkt.support_system), the rest solved by solve_relaxed_batch, from the theta of
        the failed check (semismooth Newton) or cold. -> theta (M,2), w (M,2,N), value (M,)."""
        p = self.params
        m, n = pts.shape[0], pts.shape[1]
        p0 = np.ascontiguousarray(tgt[:, :2])
        p1 = np.ascontiguousarray(pts[:, :, :2])
        theta, w, value = np.zeros((m, 2)), np.zeros((m, 2, n)), np.zeros(m)
        ok, tried = np.zeros(m, dtype=bool), np.zeros(m, dtype=bool)
        row = np.empty(3 + 2 * n)
        for k, j in enumerate(ids):
            sup = self._support.get(j)
            if sup is None or sup.shape != (2, n):
                continue
            tried[k] = True
            ok[k] = support_system(p0, p1[k], sup[0], sup[1], p.delta1, p.delta2, row)
            theta[k], value[k], w[k, 0], w[k, 1] = row[:2], row[2], row[3 : 3 + n], row[3 + n :]
        moved = np.flatnonzero(tried & ~ok)  # warm supports failed: Newton from their theta
        if moved.size:
            self._solve_into(p0, p1, ids, moved, theta[moved], theta, w, value)
        cold = np.flatnonzero(~tried)
        if cold.size:
            self._solve_into(p0, p1, ids, cold, None, theta, w, value)
        return theta, w, value

    def _solve_into(self, p0, p1, ids, rows, theta0, theta, w, value) -> None:
        """solve_relaxed_batch for pairs ``rows`` (from theta0, or cold), in place; their supports kept."""
        p = self.params
        val, al, be, th, s, t, _ = solve_relaxed_batch(
            p0, p1[rows], p.delta1, p.delta2, theta0=theta0, refine=1
        )
        theta[rows], w[rows, 0], w[rows, 1], value[rows] = th, al, be, val
        for k, b in enumerate(rows):
            self._support[ids[b]] = np.stack((s[k], t[k]))

    def _forget_gone(self, occ: Mapping[int, np.ndarray]) -> None:
        """Drop the warm starts of occluders that left the view."""
        for store in (self._theta, self._support):
            if not store.keys() <= occ.keys():
                for j in [j for j in store if j not in occ]:
                    del store[j]

    def _resolve_pairs(self, tgt, pts, ids, sol) -> None:
        """Pairs the kernel could not solve (sol[k, -1] == 0: more than SEARCH_MAX_POINTS points, or
        degenerate geometry): cold solve (common.relaxed_solver.solve_relaxed_batch), written back into
        sol; the new supports are stored as the reference path does."""
        n, n0 = pts.shape[1], tgt.shape[0]
        theta, value = sol[:, :2].copy(), sol[:, 2].copy()
        w = np.stack((sol[:, 3 : 3 + n0], sol[:, 3 + n0 : 3 + n0 + n]), axis=1)
        bad = np.flatnonzero(sol[:, 3 + n0 + n] == 0.0)
        self._solve_into(tgt[:, :2], pts[:, :, :2], ids, bad, None, theta, w, value)
        sol[:, :2] = theta
        sol[:, 2] = value
        sol[:, 3 : 3 + n0] = w[:, 0]
        sol[:, 3 + n0 : 3 + n0 + n] = w[:, 1]
