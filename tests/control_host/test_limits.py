"""control_host/limits.py: the polyhedral speed limits lie inside the robot's norm balls and nearly fill them."""

import itertools

import numpy as np
from scipy.spatial import HalfspaceIntersection

from control_host.limits import INNER, limit_rows


def _vertices(rows, off):
    hs = np.hstack((rows, -off[:, None]))
    return HalfspaceIntersection(hs, np.zeros(rows.shape[1])).intersections


def test_inner_constant_is_the_polytopes_inradius_over_circumradius():
    dirs = np.array([d for d in itertools.product((-1.0, 0.0, 1.0), repeat=3) if any(d)])
    dirs /= np.linalg.norm(dirs, axis=1)[:, None]
    radius = np.linalg.norm(_vertices(dirs, np.ones(len(dirs))), axis=1).max()
    assert abs(INNER - 1.0 / radius) < 1e-12


def test_limit_polytope_is_inside_the_balls_and_reaches_88_percent_everywhere():
    rows, off = limit_rows(0.49, 1.47, None)
    assert rows.shape == (52, 6)
    lin = rows[:26, :3], off[:26]
    ang = rows[26:, 3:], off[26:]
    for (r, o), radius in ((lin, 0.49), (ang, 1.47)):
        v = _vertices(r, o)
        assert np.linalg.norm(v, axis=1).max() <= radius * (1 + 1e-12)
        rng = np.random.default_rng(0)
        d = rng.normal(size=(2000, 3))
        d /= np.linalg.norm(d, axis=1)[:, None]
        reach = (o[None, :] / np.maximum(d @ r.T, 1e-12)).min(axis=1)  # how far each direction gets
        assert reach.min() >= INNER * radius - 1e-12 and reach.max() <= radius + 1e-12


def test_axis_bounds_tighten_the_axis_rows_and_box_alone_is_a_box():
    rows, off = limit_rows(0.49, None, (0.1, 0.3, 0.3, 1.0, 1.0, 1.0))
    x_row = np.flatnonzero((rows[:, 0] == 1.0) & (np.abs(rows[:, 1:]).sum(axis=1) == 0))
    assert off[x_row] == [0.1]
    assert rows.shape == (26 + 6, 6)  # linear polytope + angular box
    assert limit_rows(None, None, None)[0].shape == (0, 6)
