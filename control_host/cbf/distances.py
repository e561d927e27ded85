"""Relaxed distances (23) of every (target, occluder) pair for one filter step (control_host/cbf/filter.py).

The compiled support check / search of control_host/cbf/kernel.py when the point counts match; the numpy
reference (warm supports checked in one vectorised pass, semismooth Newton, control_host/cbf/support.py)
and cold quadprog supports (common/relaxed_distance.py) otherwise, and for pairs the kernel could not solve.
Warm starts (supports, theta) are kept per occluder id and dropped when it leaves the view.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from common.relaxed_distance import solve_relaxed_batch
from control_host.cbf import kernel as cbf_kernel
from control_host.cbf.support import check_supports_stacked, projected_supports_stacked


class RelaxedDistances:
    """Mixin of CbfFilter: needs self.params, self.use_kernel, self._kbuf, self._ksup, self._support,
    self._theta."""

    def _distances(self, allp, tgt, n0, m, n, ids, key, sol) -> None:
        """sol[k] = (theta, h_tilde, alpha, beta, how) of every pair: the compiled support check / search
        when use_kernel (equal point counts), else (and for pairs it could not solve) common.geometry."""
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
            theta, w, value = self._distances_vec(tgt, pts, ids)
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

    def _distances_vec(self, tgt, pts, ids):
        """The numpy reference of the compiled kernel's distances: relaxed distances with warm supports checked in one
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
