"""Host-stall probe for the MPC benchmark: a fixed workload timed between the solves, same process.

Why: this machine (a microVM) loses the CPU for 10-80 ms at random moments, and the lost time is
charged to the running thread (``time.thread_time`` shows it too, steal time reads 0). A raw pass of a
few hundred solves almost surely contains such a stall, whatever the solver does. Timing a workload
that never changes (about the size of one SQP iteration) between the solves shows, in the same run and
under the same load, how often and how long the host stalls: a fixed workload cannot be slow by itself,
so a probe call > ``STALL_FACTOR`` x its own median is a stall, and a solve that is slow in one pass but
fast in another (best of R) was stalled too.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

PROBE_SIZE = 80  # dense system size of the probe workload
PROBE_SOLVES = 15  # solves per probe call (~1 ms here: about one SQP iteration at M = 3)
STALL_FACTOR = 3.0  # a probe call longer than this x the median counts as a host stall


@dataclass
class StallProbe:
    """``probe()`` runs the fixed workload once and records its wall and thread-CPU time [ms]."""

    wall_ms: list = field(default_factory=list)
    cpu_ms: list = field(default_factory=list)

    def __post_init__(self) -> None:
        rng = np.random.default_rng(0)  # fixed data: every call does exactly the same arithmetic
        a = rng.standard_normal((PROBE_SIZE, PROBE_SIZE))
        self._a = a @ a.T + PROBE_SIZE * np.eye(PROBE_SIZE)
        self._b = rng.standard_normal(PROBE_SIZE)

    def probe(self) -> None:
        c0, t0 = time.thread_time(), time.perf_counter()
        for _ in range(PROBE_SOLVES):
            np.linalg.solve(self._a, self._b)
        self.wall_ms.append((time.perf_counter() - t0) * 1e3)
        self.cpu_ms.append((time.thread_time() - c0) * 1e3)

    def summary(self) -> dict:
        """median/p99/max of the probe [ms] and the calls > STALL_FACTOR x median (the host stalls)."""
        if not self.wall_ms:
            return {"calls": 0}
        w, c = np.asarray(self.wall_ms), np.asarray(self.cpu_ms)
        med = float(np.median(w))
        stalls = w > STALL_FACTOR * med
        return {
            "workload": f"{PROBE_SOLVES} dense {PROBE_SIZE}x{PROBE_SIZE} solves, one call after every solve",
            "calls": int(w.shape[0]),
            "median_ms": med,
            "p99_ms": float(np.percentile(w, 99)),
            "max_ms": float(w.max()),
            "cpu_max_ms": float(c.max()),
            "stall_factor": STALL_FACTOR,
            "calls_gt_factor_x_median": int(np.count_nonzero(stalls)),
            "stalled_ms_total": float(np.sum(w[stalls] - med)),
        }
