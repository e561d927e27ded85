"""``sightline experiments --seeds N --jobs J``: every scenario x controller over N run seeds.

Each (scenario, controller, seed) is one lockstep run (``--transport inproc`` by default: the same
services' code in one process, see common/app/inproc.py) under the scenario's rig model (common/rig.py); the
seed draws the rig's noise, calibration and latency jitter and the dragged occluder's motion. Per cell
the distribution over seeds of:

* ``min_distance_px``: the ground-truth minimum over time and occluders of d(T, O_j) (>= 500 Hz): min,
  5th percentile, median;
* ``violation_s`` (time with any d_j < d_min), ``final_error_px``, ``cbf_changed_fraction``: median
  and worst.

Outputs in ``-o DIR``: ``runs/<scenario>_<controller>_s<seed>.json`` (summaries, reused with ``--reuse``),
``montecarlo.md`` (the table, the paper's Fig. 6 numbers beside it, the command and the wall time),
``montecarlo.json`` and ``montecarlo.png`` (one panel per scenario: each seed's minimum distance per
controller, medians, d_min, the paper's numbers).
"""

from __future__ import annotations

import json
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

# Paper, Fig. 6 (hardware): minimum distance of the MPC alone per scenario [px] (two-static: the lower of
# 7.43 / 11.25); the hierarchy stays "near or above" d_min = 20 px (single-pixel deviations).
PAPER_MPC_MIN_PX = {"one-static": 12.87, "two-static": 7.43, "three-static": 0.0, "dynamic": 0.0}
PAPER_HIERARCHICAL_PX = 20.0
MC_CONTROLLERS = ("hierarchical", "mpc")


def _one(job: dict) -> dict:
    """Worker: one run (a fresh process per job keeps runs independent; MUJOCO_GL for rendering)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from common.app.launch import RunOptions, run_loop

    path = Path(job["summary"])
    if job["reuse"] and path.exists():
        return json.loads(path.read_text())
    opts = RunOptions(
        scenario=job["scenario"],
        controller=job["controller"],
        perception=job["perception"],
        clock="lockstep",
        summary=str(path),
        seed=job["seed"],
        rig=job["rig"],
        transport=job["transport"],
        progress=False,
        log_dir=job.get("log_dir"),
    )
    return run_loop(opts)


def worst_distance(s: dict) -> float:
    """The minimum over occluders of a run's minimum distance [px] (nan if none was ever seen)."""
    vals = [v for v in s["min_distance_px"].values() if v is not None]
    return float(min(vals)) if vals else math.nan


def cell_stats(runs: list[dict]) -> dict:
    d = np.array([worst_distance(s) for s in runs], dtype=float)
    viol = np.array([s["violation_s"] for s in runs], dtype=float)
    err = np.array(
        [math.nan if s["final_feature_error_px"] is None else s["final_feature_error_px"] for s in runs]
    )
    chg = np.array([s.get("cbf_changed_fraction", 0.0) for s in runs], dtype=float)
    ok = d[np.isfinite(d)]
    return {
        "n": len(runs),
        "seeds": [s.get("seed") for s in runs],
        "min_distance_px": {
            "min": float(ok.min()) if ok.size else None,
            "p5": float(np.percentile(ok, 5)) if ok.size else None,
            "median": float(np.median(ok)) if ok.size else None,
            "per_seed": [None if not math.isfinite(x) else round(float(x), 3) for x in d],
        },
        "violation_s": {"median": float(np.median(viol)), "max": float(viol.max())},
        "final_error_px": {"median": float(np.nanmedian(err)), "max": float(np.nanmax(err))},
        "cbf_changed_fraction": {"median": float(np.median(chg)), "min": float(chg.min())},
        "ended_by": sorted({s["ended_by"] for s in runs}),
    }


def run_montecarlo(
    scenarios,
    controllers,
    seeds: int,
    jobs: int,
    out: Path,
    perception="synthetic",
    rig=None,
    transport="inproc",
    reuse=False,
    seed_base: int = 0,
) -> dict:
    """Run the matrix; returns {"cells": {(scenario, controller): stats}, "wall_s": ...}."""
    (out / "runs").mkdir(parents=True, exist_ok=True)
    jobs_list = [
        {
            "scenario": sc,
            "controller": ctl,
            "seed": seed_base + k,
            "perception": perception,
            "rig": rig,
            "transport": transport,
            "reuse": reuse,
            "summary": str(out / "runs" / f"{sc}_{ctl}_s{seed_base + k}.json"),
            "log_dir": str(out / "logs" / f"{sc}_{ctl}_s{seed_base + k}") if transport == "zenoh" else None,
        }
        for sc in scenarios
        for ctl in controllers
        for k in range(seeds)
    ]
    t0 = time.monotonic()
    results: dict[tuple[str, str], list[dict]] = {(sc, ctl): [] for sc in scenarios for ctl in controllers}
    import multiprocessing as mp

    with ProcessPoolExecutor(max_workers=max(1, jobs), mp_context=mp.get_context("spawn")) as ex:
        for job, s in zip(jobs_list, ex.map(_one, jobs_list), strict=True):
            results[(job["scenario"], job["controller"])].append(s)
            print(
                f"{job['scenario']:>13} {job['controller']:>12} seed {job['seed']:>3}: min d "
                f"{worst_distance(s):6.2f} px, violation {s['violation_s']:.2f} s, final error "
                f"{s['final_feature_error_px'] if s['final_feature_error_px'] is None else round(s['final_feature_error_px'], 2)} px",
                flush=True,
            )
    wall = time.monotonic() - t0
    return {"cells": {k: cell_stats(v) for k, v in results.items()}, "wall_s": wall, "runs": len(jobs_list)}


def _f(v, digits=2) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def table(mc: dict, d_min: float = 20.0) -> str:
    lines = [
        "| scenario | controller | min distance [px]: worst seed / 5th pct / median | paper (Fig. 6) [px] | "
        "violation [s]: median / worst | final error [px]: median / worst | CBF changed the command "
        "(median of frames) | seeds |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for (sc, ctl), c in mc["cells"].items():
        md = c["min_distance_px"]
        paper = (
            PAPER_MPC_MIN_PX.get(sc)
            if ctl == "mpc"
            else (PAPER_HIERARCHICAL_PX if ctl == "hierarchical" else None)
        )
        paper_s = "-" if paper is None else (f"{paper:.2f}" if ctl == "mpc" else "~20 (near or above)")
        lines.append(
            f"| {sc} | {ctl} | {_f(md['min'])} / {_f(md['p5'])} / {_f(md['median'])} | {paper_s} | "
            f"{_f(c['violation_s']['median'])} / {_f(c['violation_s']['max'])} | "
            f"{_f(c['final_error_px']['median'])} / {_f(c['final_error_px']['max'])} | "
            f"{100 * c['cbf_changed_fraction']['median']:.0f} % | {c['n']} |"
        )
    return "\n".join(lines) + f"\n\nd_min = {d_min:.0f} px.\n"


def figure(mc: dict, path: Path, d_min: float = 20.0) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenarios = list(dict.fromkeys(k[0] for k in mc["cells"]))
    controllers = list(dict.fromkeys(k[1] for k in mc["cells"]))
    fig, axes = plt.subplots(
        1, len(scenarios), figsize=(3.4 * len(scenarios), 3.4), squeeze=False, sharey=True
    )
    for ax, sc in zip(axes[0], scenarios, strict=True):
        for i, ctl in enumerate(controllers):
            c = mc["cells"][(sc, ctl)]
            ys = [y for y in c["min_distance_px"]["per_seed"] if y is not None]
            xs = i + np.linspace(-0.15, 0.15, max(1, len(ys)))[: len(ys)]
            ax.scatter(xs, ys, s=14, alpha=0.75, label="seeds" if i == 0 else None)
            if c["min_distance_px"]["median"] is not None:
                ax.hlines(c["min_distance_px"]["median"], i - 0.3, i + 0.3, color="k", lw=1.5)
            paper = PAPER_MPC_MIN_PX.get(sc) if ctl == "mpc" else PAPER_HIERARCHICAL_PX
            ax.scatter(
                [i + 0.38],
                [paper],
                marker="*",
                s=90,
                color="tab:red",
                zorder=3,
                label="paper (Fig. 6)" if i == 0 else None,
            )
        ax.axhline(d_min, color="k", ls="--", lw=1)
        ax.set_xticks(range(len(controllers)), controllers)
        ax.set_xlim(-0.6, len(controllers) - 0.4)
        ax.set_title(sc)
        ax.grid(alpha=0.3, axis="y")
    axes[0][0].set_ylabel("min over time, occluders of d(T, O_j) [px]")
    axes[0][0].legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_reports(mc: dict, out: Path, command: str) -> dict[str, Path]:
    md = (
        "# Monte Carlo under the rig model\n\n"
        f"`{command}`: {mc['runs']} runs in {mc['wall_s']:.0f} s wall.\n\n"
        "Minimum distance = the ground-truth minimum over the whole run and all occluders of d(T, O_j) "
        "(robot/truth at 500 Hz). Paper: Fig. 6 of the paper (hardware); MPC alone 12.87 px (one-static), "
        "7.43 / 11.25 px (two-static), 0 px (three-static, dynamic).\n\n" + table(mc)
    )
    paths = {
        "table": out / "montecarlo.md",
        "json": out / "montecarlo.json",
        "figure": out / "montecarlo.png",
    }
    paths["table"].write_text(md)
    paths["json"].write_text(
        json.dumps(
            {
                "command": command,
                "wall_s": mc["wall_s"],
                "runs": mc["runs"],
                "cells": {f"{sc}/{ctl}": c for (sc, ctl), c in mc["cells"].items()},
            },
            indent=1,
        )
    )
    figure(mc, paths["figure"])
    return paths
