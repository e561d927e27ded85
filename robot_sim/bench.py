"""``sightline bench sim [--json]``: physics + velocity controller speed, without rendering.

Measures, in one process:
- ``sim``: Simulation.step() (watchdog, mj_step1, the torque law of robot_sim/controller.py, mj_step2)
  tracking a slowly varying camera twist command (refreshed every camera period like a controller);
- ``reference``: bare mj_step of the same model with zero torque (MuJoCo's own cost, the floor);
- ``truth``: one truth message (projection of every tag + exact distances), as the service builds it
  500 times per sim second.
Each is repeated ``--repeats`` times over ``--seconds`` of sim time; medians and p99 are over repeats for
rates and over per-step samples for step times. real_time_factor = sim seconds per wall second (median);
real_time_factor_cpu = sim seconds per CPU second of the thread (what an unloaded core would give).
"""

from __future__ import annotations

import argparse
import json
import time

import mujoco
import numpy as np

from common.scenario import load_scenario
from robot_sim.sim import Simulation


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="three-static")
    parser.add_argument("--seconds", type=float, default=2.0, help="sim time per repeat [s]")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def _sim_run(name: str, seconds: float) -> tuple[float, np.ndarray, float]:
    """(sim s per wall s, per-step wall times [s], sim s per CPU s of this thread)."""
    sim = Simulation(load_scenario(name))
    n = int(round(seconds * 1000))
    per_step = np.empty(n)
    t_all, cpu0 = time.perf_counter(), time.thread_time()
    for k in range(n):
        if k % 33 == 0:  # a new command each camera period, as the control host would send
            s = np.sin(k * 1e-3)
            sim.set_command([0.03 * s, 0.02, 0.01 * s, 0.0, 0.05 * s, 0.05])
        t0 = time.perf_counter()
        sim.step(1)
        per_step[k] = time.perf_counter() - t0
    wall, cpu = time.perf_counter() - t_all, time.thread_time() - cpu0
    return seconds / wall, per_step, seconds / max(cpu, 1e-9)


def _reference(name: str, seconds: float) -> float:
    sim = Simulation(load_scenario(name))
    m, d = sim.model, sim.data
    n = int(round(seconds * 1000))
    t0 = time.perf_counter()
    for _ in range(n):
        mujoco.mj_step(m, d)
    return seconds / (time.perf_counter() - t0)


def _truth(name: str, count: int = 500) -> np.ndarray:
    sim = Simulation(load_scenario(name))
    out = np.empty(count)
    for i in range(count):
        t0 = time.perf_counter()
        sim.truth_message()
        out[i] = time.perf_counter() - t0
    return out


def run(args: argparse.Namespace) -> int:
    rtf, rtf_cpu, steps, ref = [], [], [], []
    for _ in range(args.repeats):
        r, per_step, r_cpu = _sim_run(args.scenario, args.seconds)
        rtf.append(r)
        rtf_cpu.append(r_cpu)
        steps.append(per_step)
        ref.append(_reference(args.scenario, args.seconds))
    all_steps = np.concatenate(steps) * 1e6
    truth_us = _truth(args.scenario) * 1e6
    rtf_med = float(np.median(rtf))
    truth_share = float(np.median(truth_us)) * 500 / 1e6  # wall s per sim s spent on truth at 500 Hz
    result = {
        "target": "sim",
        "scenario": args.scenario,
        "sim_seconds": args.seconds,
        "repeats": args.repeats,
        "real_time_factor": rtf_med,
        "real_time_factor_min": float(np.min(rtf)),
        "real_time_factor_cpu": float(np.median(rtf_cpu)),  # sim s per CPU s (insensitive to load)
        "step_us_median": float(np.median(all_steps)),
        "step_us_p99": float(np.percentile(all_steps, 99)),
        "reference_mj_step_rtf": float(np.median(ref)),
        "reference_mj_step_us": 1e3 / float(np.median(ref)),
        "truth_message_us_median": float(np.median(truth_us)),
        "truth_message_us_p99": float(np.percentile(truth_us, 99)),
        "real_time_factor_with_truth_500hz": 1.0 / (1.0 / rtf_med + truth_share),
        "goal_real_time_factor": 5.0,
        "meets_goal": rtf_med >= 5.0,
    }
    if args.json:
        print(json.dumps(result))
    else:
        for k, v in result.items():
            print(f"{k:36s} {v:.4g}" if isinstance(v, float) else f"{k:36s} {v}")
    return 0
