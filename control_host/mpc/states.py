"""Recorded closed-loop MPC states for the benchmark (control_host/mpc/data/mpc_states_M{M}.npz).

A kinematic closed loop (control_host/mpc/sim.py: exact camera motion, model (5)/(22)) of our MPC with
a target tag 0 (0.1 m) that moves back and forth in front of the camera (~0.02-0.03 m/s) and M static
occluder tags placed around its path at 0.45-0.75 m depth, so that occlusion constraints become active
during the run. Every MPC input (target eta_bar, w_hat, occluders) is stored; the replay feeds them
to any solver in the same order, so warm starts see a realistic sequence.

Regenerate: ``python -m control_host.mpc.states`` (deterministic; takes ~1 min for all four files).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.camera import CameraIntrinsics
from control_host.mpc.sim import KinematicWorld, square_tag

DATA_DIR = Path(__file__).with_name("data")  # package data, shipped in the wheel
DESIRED = np.array([[580.0, 295.0], [716.0, 295.0], [716.0, 431.0], [580.0, 431.0]])  # [px]


def path_for(m: int) -> Path:
    return DATA_DIR / f"mpc_states_M{m}.npz"


def occluder_layout(m: int, seed: int = 0) -> list[tuple[np.ndarray, float]]:
    """(centre [m] in the initial camera frame, size [m]) of M occluders around the target's path."""
    base = [((0.0, 0.02, 0.6), 0.06), ((-0.17, 0.09, 0.65), 0.07), ((0.13, -0.10, 0.7), 0.08)]
    rng = np.random.default_rng(seed)
    out = [(np.array(c), s) for c, s in base[:m]]
    extra = m - len(out)
    for k in range(extra):  # the rest on a ring around the target's region (clutter near the image border)
        th = 2.0 * np.pi * (k + 0.5) / max(extra, 1)
        c = np.array([0.34 * np.cos(th) - 0.03, 0.19 * np.sin(th) - 0.02, rng.uniform(0.55, 0.7)])
        out.append((c, float(rng.uniform(0.04, 0.06))))
    return out


def target_velocity(t: float) -> np.ndarray:
    """Back and forth: x reverses every 6 s, y every 8 s [m/s] (world frame = initial camera frame)."""
    vx = 0.03 if (t // 6.0) % 2 == 0 else -0.03
    vy = 0.015 if (t // 8.0) % 2 == 0 else -0.015
    return np.array([vx, vy, 0.0])


def record(mpc, m: int, steps: int = 220, substeps: int = 10) -> dict:
    """Run the closed loop for ``steps`` MPC periods; return the arrays saved in the npz."""
    intr = mpc.intr
    tags = {0: square_tag([-0.12, -0.06, 0.75])}
    for k, (c, s) in enumerate(occluder_layout(m), start=1):
        tags[k] = square_tag(c, s)
    world = KinematicWorld(tags=tags, velocities={0: target_velocity(0.0)}, intr=intr)
    ids = list(range(1, m + 1))
    T, TW, O, OW, V0, ok = [], [], [], [], [], []
    dt = mpc.params.dt
    for _ in range(steps):
        tgt, tw = world.observe(0)
        occ = {k: world.observe(k) for k in ids}
        res = mpc.solve(tgt, tw, occ, DESIRED)
        T.append(tgt)
        TW.append(tw)
        O.append(np.stack([occ[k][0] for k in ids]) if ids else np.zeros((0, 4, 3)))
        OW.append(np.stack([occ[k][1] for k in ids]) if ids else np.zeros((0, 4, 3)))
        V0.append(res.v0)
        ok.append(res.success)
        for _ in range(substeps):
            world.velocities[0] = target_velocity(world.t)
            world.step(res.v0, dt / substeps)
    return {
        "target": np.array(T, np.float32),
        "target_w": np.array(TW, np.float32),
        "occ": np.array(O, np.float32),
        "occ_w": np.array(OW, np.float32),
        "occ_ids": np.array(ids, np.int32),
        "desired": DESIRED,
        "v0": np.array(V0),
        "success": np.array(ok),
        "intrinsics": np.array([intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height]),
    }


def load(m: int) -> dict:
    with np.load(path_for(m)) as z:
        return {k: z[k] for k in z.files}


def states(data: dict):
    """Yield (target (4,3), target_w (4,3), {id: (eta (4,3), w (4,3))}) per recorded step (float64)."""
    ids = [int(k) for k in data["occ_ids"]]
    for s in range(data["target"].shape[0]):
        occ = {
            k: (data["occ"][s, j].astype(float), data["occ_w"][s, j].astype(float)) for j, k in enumerate(ids)
        }
        yield data["target"][s].astype(float), data["target_w"][s].astype(float), occ


def main() -> None:
    from control_host.mpc.options import MpcParams
    from control_host.mpc.solver import Mpc

    DATA_DIR.mkdir(parents=True, exist_ok=True)
    for m in (1, 2, 3, 10):
        mpc = Mpc(MpcParams(max_occluders=max(m, 3), time_budget_s=5.0), CameraIntrinsics())
        data = record(mpc, m)
        np.savez_compressed(path_for(m), **data)
        print(
            f"M={m}: {data['target'].shape[0]} states, {int(data['success'].sum())} solved -> {path_for(m)}"
        )


if __name__ == "__main__":
    main()
