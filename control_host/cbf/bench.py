"""``sightline bench cbf --occluders M [--states N] [--json]``: the full CBF filter step, ours vs the paper.

Wall time (perf_counter) and CPU time of the calling thread (thread_time, what one core spends; the
machine is shared, so wall medians carry other processes' load) are both reported, per call.

Realistic states: episodes of a 30 Hz stream in which a target tag and M occluder tags (4 corners each,
z 0.3-0.9 m, 25-70 px half size) drift, rotate and circle the target with gaps of 25-250 px, with a smooth nominal
twist (|v| ~ 5 cm/s, |omega| ~ 0.2 rad/s); consecutive states are consecutive frames, so warm starts
behave as in operation.

Reference, run on the same states in the same process and interleaved with ours (so both see the same
machine load): the paper implemented literally -- one OSQP problem per occluder for the distance QP (23)
over z = (theta, alpha, beta) (set up once, update() per call, warm started, polished), the KKT linear
system (26)/(29) with the active set read from OSQP for the gradient (30), stacked J_j and
block-diagonal S_j from common.camera for psi (33), and OSQP for (37) on every call.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import platform
import statistics
import sys
import time

import numpy as np
import osqp
import scipy.sparse as sp

from common.camera import CameraIntrinsics, image_interaction_matrix, image_point_velocity_matrix
from common.machine import cpu_model
from common.relaxed_distance import kkt_gradient
from control_host.cbf.filter import CbfFilter
from control_host.cbf.params import CbfParams


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--occluders", type=int, default=3, help="number of occluder tags M")
    parser.add_argument("--states", type=int, default=5000, help="filter steps timed (>= 5000 for reports)")
    parser.add_argument("--episode", type=int, default=250, help="frames per episode (warm-start runs)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument(
        "--margin-model",
        choices=("bound", "heuristic"),
        default="bound",
        help="Delta_j of ours: the proven bound (shipped) or the old heuristic the reference also uses "
        "(then both must give the same twist)",
    )


# ----------------------------------------------------------------------------- states


def _square(center, half, angle):
    c, s = math.cos(angle), math.sin(angle)
    base = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]) * half
    return base @ np.array([[c, s], [-s, c]]) + center


def make_states(m: int, n: int, episode: int, seed: int):
    """List of (v_nom (6,), target (4,3), {id: (4,3)}) in frame order."""
    rng = np.random.default_rng(seed)
    dt = 1.0 / 30.0
    states = []
    while len(states) < n:
        tc0 = rng.uniform([450.0, 250.0], [830.0, 470.0])
        zt = rng.uniform(0.5, 0.9)
        th = rng.uniform(45.0, 70.0)
        occ = [
            dict(
                r0=rng.uniform(60.0, 250.0),
                r1=rng.uniform(20.0, 120.0),
                w=rng.uniform(0.2, 1.2),
                phi0=rng.uniform(0, 2 * np.pi),
                dphi=rng.uniform(-0.4, 0.4),
                half=rng.uniform(25.0, 55.0),
                z=rng.uniform(0.3, 0.6),
                spin=rng.uniform(-0.5, 0.5),
            )
            for _ in range(m)
        ]
        freqs = rng.uniform(0.1, 0.6, 6)
        phases = rng.uniform(0, 2 * np.pi, 6)
        amp = np.array([0.05, 0.05, 0.03, 0.2, 0.2, 0.2])
        for k in range(episode):
            t = k * dt
            tc = tc0 + 20.0 * np.array([math.sin(0.3 * t), math.cos(0.2 * t)])
            target = np.column_stack((_square(tc, th, 0.1 * t), np.full(4, zt)))
            occs = {}
            for j, o in enumerate(occ, start=1):
                r = o["r0"] - o["r1"] * (1.0 + math.sin(o["w"] * t))
                phi = o["phi0"] + o["dphi"] * t
                # centre distance: enough for rotated squares not to overlap, plus a gap of 25-250 px (in
                # closed loop the filter keeps d >= d_min = 20 px, so that is the range it sees)
                c = tc + (math.sqrt(2.0) * (th + o["half"]) + max(r, 25.0)) * np.array(
                    [math.cos(phi), math.sin(phi)]
                )
                occs[j] = np.column_stack((_square(c, o["half"], o["spin"] * t), np.full(4, o["z"])))
            v_nom = amp * np.sin(freqs * t + phases)
            states.append((v_nom, target, occs))
            if len(states) == n:
                break
    return states


# ----------------------------------------------------------------------------- reference


class _OsqpDistance:
    """QP (23) over z = (theta, alpha, beta) with OSQP, as written in the paper; one per occluder."""

    def __init__(self, n0: int, n1: int, d1: float, d2: float):
        self.n0, self.n1 = n0, n1
        n = 2 + n0 + n1
        P = sp.diags(np.r_[2.0, 2.0, np.full(n0, 2.0 * d1), np.full(n1, 2.0 * d2)], format="csc")
        A = np.zeros((4 + n0 + n1, n))
        A[:2, :2] = -np.eye(2)
        A[:2, 2:] = 1.0  # pattern of Gamma and -Lambda (values set per call)
        A[2, 2 : 2 + n0] = 1.0
        A[3, 2 + n0 :] = 1.0
        A[4:, 2:] = np.eye(n0 + n1)
        self.A = sp.csc_matrix(A)
        self.l = np.r_[0.0, 0.0, 1.0, 1.0, np.zeros(n0 + n1)]
        self.u = np.r_[0.0, 0.0, 1.0, 1.0, np.full(n0 + n1, np.inf)]
        self.solver = osqp.OSQP()
        self.solver.setup(
            P, np.zeros(n), self.A, self.l, self.u, verbose=False, eps_abs=1e-9, eps_rel=1e-9, polishing=True
        )

    def solve(self, target2d, occ2d):
        A = self.A.toarray()
        A[:2, 2 : 2 + self.n0] = target2d.T
        A[:2, 2 + self.n0 :] = -occ2d.T
        self.solver.update(Ax=sp.csc_matrix(A).data)
        return self.solver.solve(raise_error=False).x


class ReferenceFilter:
    """Literal implementation of (23), (26)-(30), (33), (37) for the benchmark's comparison."""

    def __init__(self, params: CbfParams, intrinsics: CameraIntrinsics):
        self.p = params
        self.intr = intrinsics
        self.dist: dict[int, _OsqpDistance] = {}
        self.qp: dict[int, osqp.OSQP] = {}

    def filter(self, v_nom, target, occluders):
        p = self.p
        rows, rhs = [], []
        for j, occ in sorted(occluders.items()):
            if j not in self.dist:
                self.dist[j] = _OsqpDistance(target.shape[0], occ.shape[0], p.delta1, p.delta2)
            z = self.dist[j].solve(target[:, :2], occ[:, :2])
            n0 = target.shape[0]
            act_a = tuple(int(i) for i in np.flatnonzero(z[2 : 2 + n0] <= 1e-7))
            act_b = tuple(int(i) for i in np.flatnonzero(z[2 + n0 :] <= 1e-7))
            value, _, grad = kkt_gradient(target[:, :2], occ[:, :2], act_a, act_b, p.delta1, p.delta2)
            g = grad.ravel()
            pts = np.vstack((target, occ))
            Jj = image_interaction_matrix(pts, self.intr).reshape(-1, 6)
            Sbar = image_point_velocity_matrix(pts, self.intr)
            npts = pts.shape[0]
            Sj = np.zeros((2 * npts, 3 * npts))
            for i in range(npts):
                Sj[2 * i : 2 * i + 2, 3 * i : 3 * i + 3] = Sbar[i]
            h = value - p.h_offset
            psi1 = g @ Jj
            psi0 = p.gamma * h - p.W * math.sqrt(npts) * np.linalg.norm(g @ Sj)
            if p.margin > 0:
                delta = p.margin
            else:
                jv = (Jj @ v_nom).reshape(-1, 2)
                s_w = p.W * np.linalg.norm(Sbar, axis=(1, 2))
                rel = np.linalg.norm(jv[:n0, None, :] - jv[None, n0:, :], axis=2).max()
                s = rel + s_w[:n0].max() + s_w[n0:].max()
                theta = z[:2]
                delta = p.sample_period_s * (2.0 * p.gamma * np.linalg.norm(theta) * s + 2.0 * s * s)
            nrm = max(np.linalg.norm(psi1), 1e-12)
            rows.append(psi1 / nrm)
            rhs.append((delta - psi0) / nrm)
        m = len(rows)
        A = np.vstack((np.array(rows), np.eye(6)))
        vmax = np.asarray(p.v_max) if p.v_max is not None else np.full(6, np.inf)
        lo = np.r_[np.array(rhs), -vmax]
        hi = np.r_[np.full(m, np.inf), vmax]
        if m not in self.qp:
            s = osqp.OSQP()
            pattern = sp.csc_matrix(np.vstack((np.ones((m, 6)), np.eye(6))))
            s.setup(sp.diags(np.full(6, 2.0), format="csc"), -2.0 * v_nom, pattern, lo, hi, verbose=False,
                    eps_abs=1e-10, eps_rel=1e-10, polishing=True)  # fmt: skip
            self.qp[m] = s
        s = self.qp[m]
        s.update(q=-2.0 * v_nom, l=lo, u=hi, Ax=sp.csc_matrix(A).data)
        return s.solve(raise_error=False).x


# ----------------------------------------------------------------------------- run


def _osqp_calibration_us(n: int = 400) -> float:
    """Median wall time of a fixed 6-variable, 6-constraint OSQP update()+solve() [us]: the figure
    environment-notes quotes (20-30 us on a quiet machine), so readers can scale for machine load."""
    rng = np.random.default_rng(1)
    A = rng.normal(size=(6, 6))
    s = osqp.OSQP()
    s.setup(sp.diags(np.full(6, 2.0), format="csc"), np.zeros(6), sp.csc_matrix(A), -np.ones(6), np.ones(6),
            verbose=False, polishing=False)  # fmt: skip
    times = []
    for _ in range(n):
        q = rng.normal(size=6)
        t0 = time.perf_counter()
        s.update(q=q)
        s.solve(raise_error=False)
        times.append(time.perf_counter() - t0)
    return round(float(np.median(times)) * 1e6, 2)


def _stats(samples_s):
    us = np.asarray(samples_s) * 1e6
    return {
        "median_us": round(float(np.median(us)), 2),
        "p99_us": round(float(np.percentile(us, 99)), 2),
        "mean_us": round(float(np.mean(us)), 2),
    }


_COUNTS = ("qp", "osqp", "infeasible", "relaxed", "uncertified")


@contextlib.contextmanager
def _quiet_stdout():
    """OSQP's C code prints "Polishing not needed ..." on stdout; keep the JSON clean (fd-level redirect)."""
    sys.stdout.flush()
    saved_fd = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    try:
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved_fd, 1)
        os.close(devnull)
        os.close(saved_fd)


def _timed(ours, ref, states, episode: int):
    """Every state through both filters, timed (wall and thread CPU [s]). -> (t_ours, t_ref, c_ours,
    c_ref, |V_ours - V_ref| per comparable state, counts of QP/OSQP/infeasible/relaxed/uncertified)."""
    t_ours, t_ref, c_ours, c_ref, dv = [], [], [], [], []
    n = dict.fromkeys(_COUNTS, 0)
    for k, (v, tgt, occ) in enumerate(states):
        if k % episode == 0:  # a new episode: new occluders, cold start for both
            ours._theta.clear()
            ours._support.clear()
        c0 = time.thread_time()
        t0 = time.perf_counter()
        res = ours.filter(v, tgt, occ)
        t1 = time.perf_counter()
        c1 = time.thread_time()
        v_ref = ref.filter(v, tgt, occ)
        t2 = time.perf_counter()
        c2 = time.thread_time()
        t_ours.append(t1 - t0)
        t_ref.append(t2 - t1)
        c_ours.append(c1 - c0)
        c_ref.append(c2 - c1)
        n["qp"] += int(not np.array_equal(res.v_cbf, v))
        n["osqp"] += int(not np.array_equal(res.v_cbf, v) and "closed_form" not in res.flags)
        n["infeasible"] += int(res.infeasible)
        n["relaxed"] += int("relaxed" in res.flags and not res.infeasible)
        n["uncertified"] += int("uncertified" in res.flags)
        if (
            not res.infeasible
            and "relaxed" not in res.flags
            and v_ref is not None
            and np.all(np.isfinite(v_ref))
        ):
            dv.append(float(np.max(np.abs(res.v_cbf - v_ref))))
    return t_ours, t_ref, c_ours, c_ref, dv, n


def run(args: argparse.Namespace) -> int:
    if args.occluders < 1 or args.states < 1:
        raise SystemExit("--occluders and --states must be >= 1")
    intr = CameraIntrinsics()
    params = CbfParams(d_min=20.0, v_max=(0.3, 0.3, 0.3, 1.0, 1.0, 1.0), margin_model=args.margin_model)
    states = make_states(args.occluders, args.states, args.episode, args.seed)
    ours = CbfFilter(params, intr)
    ref = ReferenceFilter(params, intr)  # always the paper-literal filter with the heuristic Delta
    with _quiet_stdout():
        calibration = _osqp_calibration_us()
        for v, tgt, occ in states[:50]:  # warm-up (imports, OSQP setup), not timed
            ours.filter(v, tgt, occ)
            ref.filter(v, tgt, occ)
        ours = CbfFilter(params, intr)
        t_ours, t_ref, c_ours, c_ref, dv, n = _timed(ours, ref, states, args.episode)
    qp_used, osqp_used, infeasible, relaxed, uncertified = (n[k] for k in _COUNTS)
    mine = _stats(t_ours)
    reference = _stats(t_ref)
    mine["cpu_median_us"] = round(float(np.median(c_ours)) * 1e6, 2)
    reference["cpu_median_us"] = round(float(np.median(c_ref)) * 1e6, 2)
    out = {
        "target": "cbf",
        "occluders": args.occluders,
        "states": len(states),
        **mine,
        "qp_fraction": round(qp_used / len(states), 3),
        "osqp_fraction": round(osqp_used / len(states), 3),
        "margin_model": args.margin_model,
        "infeasible_fraction": round(infeasible / len(states), 4),  # no row could be kept
        "relaxed_fraction": round(relaxed / len(states), 4),  # incompatible: least urgent rows relaxed
        "uncertified_fraction": round(uncertified / len(states), 4),
        "reference": {
            **reference,
            "impl": "OSQP per distance QP (23) + KKT system (29) + OSQP for (37), same process",
        },
        "speedup": round(reference["median_us"] / mine["median_us"], 2),
        "speedup_cpu": round(reference["cpu_median_us"] / max(mine["cpu_median_us"], 1e-9), 2),
        # same rows only with --margin-model heuristic (the reference has no bound): else None
        "max_abs_dv_vs_reference": float(np.max(dv)) if dv else None,
        "median_abs_dv_vs_reference": float(statistics.median(dv)) if dv else None,
        "machine": {
            "nproc": os.cpu_count(),
            "cpu": cpu_model(),
            "loadavg_1min": round(os.getloadavg()[0], 2),
            "osqp_6var_calibration_us": calibration,
            "python": platform.python_version(),
        },
    }
    if args.json:
        print(json.dumps(out))
    else:
        print(f"cbf filter step, M={args.occluders}, {len(states)} states:")
        print(f"  ours      median {mine['median_us']:8.1f} us  p99 {mine['p99_us']:8.1f} us")
        print(f"  reference median {reference['median_us']:8.1f} us  p99 {reference['p99_us']:8.1f} us")
        print(f"  speedup {out['speedup']}x, QP needed in {out['qp_fraction']:.1%} of states")
    return 0
