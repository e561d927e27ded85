"""Sub-pixel tag corners by fitting the four edges of the black square and intersecting them.

A pinhole camera maps the square's straight edges to straight image lines, so a corner is best found
as the intersection of two lines fitted to many edge points, not from the few pixels around it.

For each side (c_i -> c_{i+1}) of the coarse quad, at ``m`` stations along the middle 80 % of the
side, the grey level is sampled (bilinear, one cv2.remap for the whole tag) on a short profile
across the edge, s in [-r, r] with r ~ 0.6 cell (inside: the black border cell; outside: the white
quiet zone). The edge position on each profile is the centroid of the gradient dI/ds (the 50 %
crossing of a symmetrically blurred step; the centroid of (dI/ds)^2 was tried: it is pulled towards
the 0.4 px sample grid on sharp edges, rig p99 0.06 -> 0.24 px), a line is fitted to the edge points
(total least squares, contrast-weighted) and adjacent lines are intersected:

    corner_i = line_{i-1} x line_i   (homogeneous)                                    # [px]

A corner that moves by more than 2 px + half a cell or a side without contrast keeps the coarse value
(and flags the tag as unrefined).
"""

from __future__ import annotations

import cv2
import numpy as np

from common.tags import TAG_CELLS

_STEP = 0.4  # profile sample spacing at the largest tag of a batch [px]
_MAX_SAMPLES = 41  # samples per profile
# stations per side: many profiles average the noise and JPEG blocks of small tags (24 instead of
# side/4; realistic corpus median 0.10 -> 0.08 px); costs nothing on the rig (one remap per batch)
STATIONS = 24
# shortest profile half-length [px]: reach is ~0.6-0.9 cell, but never under 1 px (a blurred edge's
# ramp). 1 px, not 2: on tags of 12-20 px (cells 1.5-2.5 px) a 2 px profile crosses the quiet zone
# into the background (realistic corpus, those tags: p99 0.98 -> 0.57 px, AprilTag 3's own 0.60)
MIN_REACH_PX = 1.0


def _side_lines(image: np.ndarray, quads: np.ndarray, stations: int, reach: float) -> np.ndarray:
    """(T,4,3) lines a u + b v + c = 0 (unit normals) fitted to the edge points of each side of each
    of T quads (T,4,2); NaN rows for sides without contrast. ``reach``: profile half-length in cells
    (< 1: stays within the black border cell and the white quiet zone, so the only rising edge on
    the profile is the square's own edge)."""
    T = quads.shape[0]
    side = np.roll(quads, -1, axis=1) - quads  # c_{i+1} - c_i  (T,4,2)
    length = np.linalg.norm(side, axis=2)
    d = side / length[..., None]
    # outward normal: the quad is clockwise in the image (TL TR BR BL, v down), so (dv, -du) points out
    n = np.stack((d[..., 1], -d[..., 0]), axis=2)
    r = np.clip(reach * length.min(axis=1) / TAG_CELLS, MIN_REACH_PX, 16.0)  # (T,) [px]
    k = int(np.clip(2 * np.ceil(r.max() / _STEP) + 1, 7, _MAX_SAMPLES))
    s = np.linspace(-1.0, 1.0, k)[None, :] * r[:, None]  # (T,k) offsets across the edge [px]
    t = np.linspace(0.1, 0.9, stations)  # stations along the side (fraction of its length)
    base = quads[:, :, None, :] + t[None, None, :, None] * side[:, :, None, :]  # (T,4,m,2)
    pts = base[:, :, :, None, :] + s[:, None, None, :, None] * n[:, :, None, None, :]  # (T,4,m,k,2)
    pts = pts.reshape(-1, k, 2).astype(np.float32)
    prof = cv2.remap(image, pts[..., 0], pts[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    prof = prof.reshape(T, 4, stations, k).astype(np.float32)
    grad = np.clip(np.diff(prof, axis=3), 0.0, None)  # dark inside -> bright outside: rising
    w = grad.sum(axis=3)  # (T,4,m) total rise = contrast [grey levels]
    s_mid = 0.5 * (s[:, 1:] + s[:, :-1])  # (T,k-1)
    offset = np.einsum("tsmk,tk->tsm", grad, s_mid) / np.maximum(w, 1e-9)
    edge = base + offset[..., None] * n[:, :, None, :]  # (T,4,m,2) edge points [px]
    w = np.where((w > 0.25 * np.median(w, axis=2, keepdims=True)) & (w > 10.0), w, 0.0)
    wsum = w.sum(axis=2)
    mean = (edge * w[..., None]).sum(axis=2) / np.maximum(wsum, 1e-9)[..., None]  # (T,4,2)
    q = edge - mean[:, :, None, :]
    cxx = (w * q[..., 0] ** 2).sum(axis=2)
    cyy = (w * q[..., 1] ** 2).sum(axis=2)
    cxy = (w * q[..., 0] * q[..., 1]).sum(axis=2)
    theta = 0.5 * np.arctan2(2.0 * cxy, cxx - cyy)  # direction of largest spread = the line
    normal = np.stack((-np.sin(theta), np.cos(theta)), axis=2)
    lines = np.concatenate((normal, -(normal * mean).sum(axis=2, keepdims=True)), axis=2)
    lines[(w > 0).sum(axis=2) < 3] = np.nan
    return lines


def refine_quads(image: np.ndarray, quads, stations: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Refined corners (T,4,2) [px] of T coarse quads (T,4,2) (TL TR BR BL, clockwise in the
    image) and a (T,) bool of which succeeded (the others keep their coarse corners).

    ``image``: uint8 grey. A corner may move at most 2 px + half a cell from the coarse one.
    """
    q = np.asarray(quads, dtype=np.float64).reshape(-1, 4, 2)
    if q.shape[0] == 0:
        return q, np.zeros(0, bool)
    side = np.linalg.norm(q - np.roll(q, -1, axis=1), axis=2).min(axis=1)  # (T,)
    if stations is None:
        stations = STATIONS
    out = q
    # pass 1 reaches almost a whole cell (coarse corners off by a few px), pass 2 re-centres tightly
    for reach in (0.9, 0.55):
        lines = _side_lines(image, out, stations, reach)
        x = np.cross(np.roll(lines, 1, axis=1), lines)  # corner i = side (i-1) meets side i
        with np.errstate(invalid="ignore", divide="ignore"):
            out = x[..., :2] / x[..., 2:3]
        out = np.where(np.isfinite(out), out, q)
    shift = np.linalg.norm(out - q, axis=2).max(axis=1)
    ok = np.all(np.isfinite(x), axis=(1, 2)) & (shift <= 2.0 + 0.5 * side / TAG_CELLS)
    return np.where(ok[:, None, None], out, q), ok


def refine_corners(image: np.ndarray, quad, stations: int | None = None) -> tuple[np.ndarray, bool]:
    """One tag: refined (4,2) corners [px] and whether refinement succeeded (see refine_quads)."""
    out, ok = refine_quads(image, np.asarray(quad, dtype=np.float64).reshape(1, 4, 2), stations)
    return out[0], bool(ok[0])
