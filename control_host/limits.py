"""The robot's speed limits as linear rows of the CBF-QP (37): a polyhedral inner approximation.

The robot rejects a twist with |v| > max_linear_speed or |omega| > max_angular_speed (norm balls); the QP
is linear, so each ball of radius r is replaced by the polytope {x : n_k . x <= c r} over the 26 unit
directions n_k of the 3x3x3 grid (faces, edges and corners of a cube). Its circumradius is r exactly for
c = INNER = 0.88645...: every vertex lies on the sphere, so the polytope is inside the ball and reaches
at least 88.6 % of r in every direction (a box alone reaches 57.7 %). The configured per-axis bound
|V_i| <= v_max_i tightens the six axis rows. The twist the QP returns therefore satisfies the robot's
limits by construction: nothing rescales it afterwards (control_host/core.py).
"""

from __future__ import annotations

import itertools
import math

import numpy as np

# inradius / circumradius of the polytope with the 26 grid normals at equal offsets (computed from its
# vertices; tests/control_host/test_limits.py checks it): offset INNER r keeps the polytope inside the ball of radius r
INNER = 0.8864518862828913
_DIRS = np.array([d for d in itertools.product((-1.0, 0.0, 1.0), repeat=3) if any(d)])
_DIRS /= np.linalg.norm(_DIRS, axis=1)[:, None]


def limit_rows(
    linear_max: float | None, angular_max: float | None, v_max: tuple[float, ...] | None
) -> tuple[np.ndarray, np.ndarray]:
    """(K,6) rows and (K,) offsets of rows . V <= offsets [m/s, rad/s]; K = 0 when nothing is bounded."""
    rows, off = [], []
    for part, radius in ((0, linear_max), (1, angular_max)):
        box = None if v_max is None else np.asarray(v_max[3 * part : 3 * part + 3], dtype=float)
        if radius is not None and math.isfinite(radius):
            for d in _DIRS:
                r = np.zeros(6)
                r[3 * part : 3 * part + 3] = d
                c = INNER * radius
                axis = np.flatnonzero(np.abs(d) == 1.0)
                if box is not None and axis.size:
                    c = min(c, float(box[axis[0]]))
                rows.append(r)
                off.append(c)
        elif box is not None:
            for i in range(3):
                for sign in (1.0, -1.0):
                    r = np.zeros(6)
                    r[3 * part + i] = sign
                    rows.append(r)
                    off.append(float(box[i]))
    if not rows:
        return np.zeros((0, 6)), np.zeros(0)
    return np.ascontiguousarray(rows, dtype=float), np.asarray(off, dtype=float)
