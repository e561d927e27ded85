"""``sightline bench mpc --occluders M [--json]``: our MPC vs the paper-style reference, same process.

Replays the recorded closed-loop states control_host/mpc/data/mpc_states_M{M}.npz (>= 200 consecutive MPC inputs
of a kinematic closed loop with a moving target and M occluders; see control_host/mpc/states.py)
through

* ``ours``: formulation ``fast`` (states, lambda, mu eliminated) solved by the Gauss-Newton SQP with
  exact certificates, per-stage screening and warm start (IPOPT rescue if the SQP does not converge);
* ``reference``: the paper's transcription of (19)+(20) (states, V, lambda, mu, xi, zeta, nu, delta all
  variables; dynamics and (19f)-(19g) as equalities), IPOPT, SX, cold start every step.

Each keeps its own plan history (for the fixed depths of Remark 2), exactly as in closed loop. Prints
mean/min/max/std of the solve wall time [ms] (the columns of the paper's Table I) and of the thread CPU
time (``cpu_*``: what one core spends, robust to the machine being shared), the speedup of the means, the agreement of the two (V(0|k), objective) and the constraint satisfaction of both plans:
the worst violation of (20) and of weak duality (exact polygon distance of the predicted hulls minus
the dual bound, which must be >= 0).

JSON fields of ``ours`` besides the Table I columns: ``median_ms``, ``p99_ms``, ``cpu_*`` (thread CPU
time), ``iterations_mean/max``, ``flags`` (counts), ``best_of_repeats`` (with ``--repeat R``: the same
statistics over each state's best time of the R passes -- the solver's own cost without host stalls --
plus ``raw_max_ms_per_pass`` and ``slowest_states``), ``over_goal`` (every raw solve above GOAL_MAX_MS
with its state's best time: ``of_which_best_over`` = 0 means each was fast in another pass, i.e. the
host stalled),
``qp_hot_start_hits`` ([QPs solved by the hot-started active set, all SQP QPs], control_host/mpc/qp.py).
``host_stall_probe`` (control_host/mpc/stall_probe.py): a fixed workload (~1 ms) timed right after every
solve of ours, in every pass: ``median_ms``, ``p99_ms``, ``max_ms``, ``calls_gt_factor_x_median`` (calls
> 3x the median: stalls of the host, since the workload never changes) and ``stalled_ms_total``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np

from common.camera import CameraIntrinsics
from common.machine import cpu_model
from control_host.mpc import states as mpc_states
from control_host.mpc.stall_probe import StallProbe

GOAL_MAX_MS = 25.0  # issue 3: max solve time at M = 3 [ms]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--occluders", "-M", type=int, default=3, choices=(1, 2, 3, 10), help="recorded set")
    parser.add_argument("--states", type=int, default=0, help="replay only the first N states (0 = all)")
    parser.add_argument("--no-reference", action="store_true", help="time ours only")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument(
        "--repeat",
        type=int,
        default=1,
        help="replay ours R times (history reset in between: identical solves) and also report the "
        "statistics of each state's best time over the R passes (filters the host's scheduling stalls)",
    )
    parser.add_argument(
        "--per-state", action="store_true", help="also list every state's time, iterations and flags"
    )


def _stats(ms: np.ndarray) -> dict:
    return {
        "mean_ms": float(ms.mean()),
        "min_ms": float(ms.min()),
        "max_ms": float(ms.max()),
        "std_ms": float(ms.std()),
        "median_ms": float(np.median(ms)),
        "p99_ms": float(np.percentile(ms, 99)),
    }


def _distance(a, b) -> float:
    from common.geometry import polygon_distance

    return float(polygon_distance(a, b))


def _check(res, d_min: float) -> tuple[float, float]:
    """(worst violation of (20) [px], worst violation of weak duality d - bound >= 0 [px]) of one plan."""
    v20, vwd = 0.0, 0.0
    for k, bound in res.dual_bounds.items():
        v20 = max(v20, float(np.max(d_min - res.slack[k] - bound)))
        for n in range(1, bound.shape[0] + 1):
            d = _distance(res.predicted_target[n], res.predicted_occluders[k][n])
            vwd = max(vwd, float(bound[n - 1] - d))
    return v20, vwd


def _replay(mpc, data, n_states: int, d_min: float, probe: StallProbe | None = None) -> dict:
    times, cpu, iters, v0, obj, flags, per_state = [], [], [], [], [], {}, []
    worst20, worstwd, fallbacks = 0.0, 0.0, 0
    hot0, qps0 = getattr(mpc, "qp_hot", 0), getattr(mpc, "qp_count", 0)
    for s, (tgt, tw, occ) in enumerate(mpc_states.states(data)):
        if n_states and s >= n_states:
            break
        c0 = time.thread_time()
        res = mpc.solve(tgt, tw, occ, data["desired"])
        cpu.append((time.thread_time() - c0) * 1e3)
        if probe is not None:  # the fixed workload right after every solve: same load, same moment
            probe.probe()
        times.append(res.solve_time_s * 1e3)
        iters.append(res.iterations)
        v0.append(res.v0)
        obj.append(res.objective)
        for f in res.flags:
            flags[f] = flags.get(f, 0) + 1
        fallbacks += int(res.fallback)
        per_state.append(
            {
                "state": s,
                "ms": round(times[-1], 3),
                "cpu_ms": round(cpu[-1], 3),
                "iterations": int(res.iterations),
                "flags": list(res.flags),
                "status": res.status,
            }
        )
        if res.success:
            a, b = _check(res, d_min)
            worst20, worstwd = max(worst20, a), max(worstwd, b)
    out = _stats(np.asarray(times))
    out.update({f"cpu_{k}": v for k, v in _stats(np.asarray(cpu)).items()})  # time.thread_time: one core
    out.update(
        {
            "solves": len(times),
            "fallbacks": fallbacks,
            "iterations_mean": float(np.mean(iters)),
            "iterations_max": int(np.max(iters)),
            # SQP QPs whose hot-started active set was optimal (control_host/mpc/qp.py) / all SQP QPs
            "qp_hot_start_hits": [getattr(mpc, "qp_hot", 0) - hot0, getattr(mpc, "qp_count", 0) - qps0],
            "flags": flags,
            "max_violation_eq20_px": worst20,
            "max_weak_duality_violation_px": worstwd,
            "per_state": per_state,
        }
    )
    return out, np.asarray(v0), np.asarray(obj)


def _over_goal(ms: np.ndarray) -> dict:
    """The raw solves (passes x states, ms) above GOAL_MAX_MS, each with its state's best time over the
    passes: a solve that was fast in another pass (identical arithmetic) was slow because of the host."""
    best = ms.min(axis=0)
    over = np.argwhere(ms > GOAL_MAX_MS)
    rows = [
        {"pass": int(k), "state": int(s), "ms": float(ms[k, s]), "best_ms": float(best[s])} for k, s in over
    ]
    return {
        "goal_ms": GOAL_MAX_MS,
        "raw_solves_over": len(rows),
        "of_which_best_over": sum(r["best_ms"] > GOAL_MAX_MS for r in rows),
        "solves": rows[:20],
    }


def _repeats(ours, data, args, first: dict, v0_ours, probe) -> tuple[dict, list[list[float]]]:
    """The same sequence again from a reset history: the solves are identical (deterministic
    iterations), only the machine differs; a state's best time is its cost without host stalls.
    -> (the best_of_repeats report, the wall times [ms] of every pass)."""
    per_state = first["per_state"]
    times = [[r["ms"] for r in per_state]]
    cpu = [[r["cpu_ms"] for r in per_state]]
    repeat_dv = 0.0  # 0 unless a wall-clock cap (sqp_time_cap_s) cut a solve short in some pass
    for _ in range(args.repeat - 1):
        ours.reset()
        again, v0_again, _ = _replay(ours, data, args.states, ours.params.d_min, probe)
        repeat_dv = max(repeat_dv, float(np.max(np.abs(v0_again - v0_ours))))
        times.append([r["ms"] for r in again["per_state"]])
        cpu.append([r["cpu_ms"] for r in again["per_state"]])
    best = np.min(np.asarray(times), axis=0)
    report = {
        "repeats": args.repeat,
        **_stats(best),
        **{f"cpu_{k}": v for k, v in _stats(np.min(np.asarray(cpu), axis=0)).items()},
        "raw_max_ms_per_pass": [float(np.max(m)) for m in times],
        # the solver's own worst cases: the slowest states by best time, with their iterations
        "slowest_states": [
            {"state": int(k), "best_ms": float(best[k]), "iterations": per_state[k]["iterations"]}
            for k in np.argsort(best)[::-1][:5]
        ],
        "max_abs_v0_diff_between_passes": repeat_dv,
    }
    return report, times


def _agreement(v0_ours, obj_ours, v0_ref, obj_ref) -> dict:
    """How far our plans are from the reference transcription's, state by state."""
    ok = np.isfinite(obj_ours) & np.isfinite(obj_ref)
    dv = np.max(np.abs(v0_ours - v0_ref), axis=1)
    rel = (obj_ours - obj_ref) / np.abs(obj_ref)
    far = np.flatnonzero(ok & (dv > 1e-3))
    # (19) is non-convex: a cold solve may land in another local minimum (e.g. passing an occluder on
    # the other side) than a warm-started one; these states are listed with both objectives
    return {
        "median_abs_v0_diff": float(np.median(dv)),
        "max_abs_v0_diff": float(np.max(dv)),
        "max_rel_objective_diff": float(np.max(np.abs(rel[ok]))) if ok.any() else None,
        "states_v0_diff_gt_1e-3": int(far.shape[0]),
        "those_states": [
            {
                "state": int(k),
                "v0_diff": float(dv[k]),
                "objective_ours": float(obj_ours[k]),
                "objective_reference": float(obj_ref[k]),
            }
            for k in far[:10]
        ],
    }


def _print_text(result: dict) -> None:
    for name in ("ours", "reference"):
        if name in result:
            r = result[name]
            print(
                f"{name:<10} mean {r['mean_ms']:7.2f}  min {r['min_ms']:7.2f}  max {r['max_ms']:7.2f}  "
                f"std {r['std_ms']:6.2f} ms (CPU mean {r['cpu_mean_ms']:.2f} max {r['cpu_max_ms']:.2f})  iters {r['iterations_mean']:.1f}  fallbacks {r['fallbacks']}"
            )
            if "best_of_repeats" in r:
                b = r["best_of_repeats"]
                print(
                    f"  best of {b['repeats']} per state: mean {b['mean_ms']:7.2f}  min {b['min_ms']:7.2f}  "
                    f"max {b['max_ms']:7.2f}  std {b['std_ms']:6.2f} ms  (raw max per pass {b['raw_max_ms_per_pass']})"
                )
        for row in result.get(name, {}).get("per_state", []) if name in result else []:
            print(
                f"  {name:<9} state {row['state']:4d} {row['ms']:8.2f} ms (CPU {row['cpu_ms']:7.2f}) "
                f"iters {row['iterations']:3d}  {','.join(row['flags'])}  {row['status']}"
            )
    if "host_stall_probe" in result:
        h, o = result["host_stall_probe"], result["ours"]["over_goal"]
        print(
            f"host stall probe: {h['calls']} calls, median {h['median_ms']:.2f} p99 {h['p99_ms']:.2f} "
            f"max {h['max_ms']:.1f} ms, {h['calls_gt_factor_x_median']} calls > {h['stall_factor']:.0f}x median; "
            f"raw solves > {o['goal_ms']:.0f} ms: {o['raw_solves_over']} (best-of-R also over: {o['of_which_best_over']})"
        )
    if "speedup" in result:
        print(f"speedup {result['speedup']:.1f}x  agreement {result['agreement']}")


def run(args: argparse.Namespace) -> int:
    from control_host.mpc.options import MpcParams
    from control_host.mpc.solver import Mpc

    data = mpc_states.load(args.occluders)
    fx, fy, cx, cy, w, h = data["intrinsics"]
    intr = CameraIntrinsics(fx, fy, cx, cy, int(w), int(h))
    m = args.occluders
    common = {"max_occluders": max(m, 3), "time_budget_s": 10.0}
    ours = Mpc(MpcParams(**common), intr)
    ours.prebuild(m)
    result = {
        "target": "mpc",
        "occluders": m,
        "states": int(args.states or data["target"].shape[0]),
        "machine": {"nproc": os.cpu_count(), "cpu": cpu_model(), "python": platform.python_version()},
        "paper_table_i_ms": {
            "1": [23.721, 16.450, 33.102, 3.145],
            "2": [35.311, 31.220, 40.895, 1.988],
            "3": [41.338, 29.550, 58.112, 4.875],
        }.get(str(m)),
    }
    probe = StallProbe()
    result["ours"], v0_ours, obj_ours = _replay(ours, data, args.states, ours.params.d_min, probe)
    ms = [[r["ms"] for r in result["ours"]["per_state"]]]
    if args.repeat > 1:
        result["ours"]["best_of_repeats"], ms = _repeats(ours, data, args, result["ours"], v0_ours, probe)
    result["host_stall_probe"] = probe.summary()
    result["ours"]["over_goal"] = _over_goal(np.asarray(ms))
    if not args.no_reference:
        ref = Mpc(MpcParams(**common, formulation="reference", warm_start=False, solver="ipopt"), intr)
        ref.prebuild(m)
        result["reference"], v0_ref, obj_ref = _replay(ref, data, args.states, ref.params.d_min)
        result["speedup"] = result["reference"]["mean_ms"] / result["ours"]["mean_ms"]
        result["speedup_cpu"] = result["reference"]["cpu_mean_ms"] / result["ours"]["cpu_mean_ms"]
        result["agreement"] = _agreement(v0_ours, obj_ours, v0_ref, obj_ref)
    if not args.per_state:
        for name in ("ours", "reference"):
            result.get(name, {}).pop("per_state", None)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        _print_text(result)
    return 0
