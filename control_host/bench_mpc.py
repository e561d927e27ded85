"""``sightline bench mpc --occluders M [--json]``: our MPC vs the paper-style reference, same process.

Replays the recorded closed-loop states tests/data/mpc_states_M{M}.npz (>= 200 consecutive MPC inputs
of a kinematic closed loop with a moving target and M occluders; see control_host/mpc_states.py)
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
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np

from common.bench import cpu_model
from common.camera import CameraIntrinsics
from control_host import mpc_states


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


def _replay(mpc, data, n_states: int, d_min: float) -> dict:
    times, cpu, iters, v0, obj, flags, per_state = [], [], [], [], [], {}, []
    worst20, worstwd, fallbacks = 0.0, 0.0, 0
    for s, (tgt, tw, occ) in enumerate(mpc_states.states(data)):
        if n_states and s >= n_states:
            break
        c0 = time.thread_time()
        res = mpc.solve(tgt, tw, occ, data["desired"])
        cpu.append((time.thread_time() - c0) * 1e3)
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
            "flags": flags,
            "max_violation_eq20_px": worst20,
            "max_weak_duality_violation_px": worstwd,
            "per_state": per_state,
        }
    )
    return out, np.asarray(v0), np.asarray(obj)


def run(args: argparse.Namespace) -> int:
    from control_host.mpc import Mpc, MpcParams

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
    result["ours"], v0_ours, obj_ours = _replay(ours, data, args.states, ours.params.d_min)
    if args.repeat > 1:
        # the same sequence again from a reset history: the solves are identical (deterministic
        # iterations), only the machine differs; a state's best time is its cost without host stalls
        ms = [[r["ms"] for r in result["ours"]["per_state"]]]
        cpu = [[r["cpu_ms"] for r in result["ours"]["per_state"]]]
        repeat_dv = 0.0  # 0 unless a wall-clock cap (sqp_time_cap_s) cut a solve short in some pass
        for _ in range(args.repeat - 1):
            ours.reset()
            again, v0_again, _ = _replay(ours, data, args.states, ours.params.d_min)
            repeat_dv = max(repeat_dv, float(np.max(np.abs(v0_again - v0_ours))))
            ms.append([r["ms"] for r in again["per_state"]])
            cpu.append([r["cpu_ms"] for r in again["per_state"]])
        best = np.min(np.asarray(ms), axis=0)
        result["ours"]["best_of_repeats"] = {
            "repeats": args.repeat,
            **_stats(best),
            **{f"cpu_{k}": v for k, v in _stats(np.min(np.asarray(cpu), axis=0)).items()},
            "raw_max_ms_per_pass": [float(np.max(m)) for m in ms],
            "max_abs_v0_diff_between_passes": repeat_dv,
        }
    if not args.no_reference:
        ref = Mpc(MpcParams(**common, formulation="reference", warm_start=False, solver="ipopt"), intr)
        ref.prebuild(m)
        result["reference"], v0_ref, obj_ref = _replay(ref, data, args.states, ref.params.d_min)
        result["speedup"] = result["reference"]["mean_ms"] / result["ours"]["mean_ms"]
        result["speedup_cpu"] = result["reference"]["cpu_mean_ms"] / result["ours"]["cpu_mean_ms"]
        ok = np.isfinite(obj_ours) & np.isfinite(obj_ref)
        dv = np.max(np.abs(v0_ours - v0_ref), axis=1)
        rel = (obj_ours - obj_ref) / np.abs(obj_ref)
        far = np.flatnonzero(ok & (dv > 1e-3))
        # (19) is non-convex: a cold solve may land in another local minimum (e.g. passing an occluder on
        # the other side) than a warm-started one; these states are listed with both objectives
        result["agreement"] = {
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
    if not args.per_state:
        for name in ("ours", "reference"):
            result.get(name, {}).pop("per_state", None)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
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
        if "speedup" in result:
            print(f"speedup {result['speedup']:.1f}x  agreement {result['agreement']}")
    return 0
