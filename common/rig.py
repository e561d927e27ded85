"""The rig model: the imperfections of the paper's hardware, one ``[rig]`` table of the scenario TOML.

The paper's loop (Section V) ran on a D435i (RGB 1280x720 at 30 Hz over USB 3), an AprilTag pipeline on a
Jetson AGX Orin sending 72-byte UDP datagrams, a workstation solving the MPC (Table I) and the CBF-QP,
and an FR3 driven through the Franka Control Interface (FCI). Each field below is one imperfection of
that chain, with the value it had there (sources in the comments and in docs/scenarios.md). The values
were fixed from these sources before any run with them was looked at; they are not tuned.

Every controller gets the same rig. Every random draw is seeded from the run seed (``Scenario.seed``):
``rig_rng(seed, stream)`` gives one independent generator per use, so a lockstep run is reproducible.

Where each field acts:
* ``edge_latency_s`` + jitter: perception_edge (the features of a frame captured at t are published at
  t + latency: lockstep stamps it, realtime really waits); the publish stamp travels in the attachment;
* ``mpc_solve``: control_host/mpc_schedule.py (a plan acts only once it exists);
* ``command_latency_s``: robot_sim/sim.py (a command stamped at t is applied at t + latency);
* ``corner_noise_px``, ``depth_noise_rel``: perception_edge/pipeline.py, on top of what the detector gives;
* ``focal_error_rel``, ``principal_point_error_px``: the controller's intrinsics (control_host/builders.py `believed_scenario`);
* ``mount_*``: the robot's belief of where the camera sits on the flange (robot_sim/sim.py);
* the FR3 velocity-tracking dynamics are ``[robot] gain`` (1/gain = 50 ms time constant by default).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from common.camera import CameraIntrinsics

RIG_PRESETS = ("hardware", "ideal")
# Table I of the paper: mean MPC computation time [s] by number of occluders (3 with a moving one: dynamic)
TABLE1_MPC_S = {0: 0.023721, 1: 0.023721, 2: 0.035311, 3: 0.041338}
TABLE1_MPC_DYNAMIC_S = 0.042515
# independent random streams of one run (rig_rng)
STREAM_EDGE_NOISE, STREAM_EDGE_LATENCY, STREAM_CALIBRATION, STREAM_MOUNT = 1, 2, 3, 4


@dataclass(frozen=True)
class RigSpec:
    # hardware | ideal: the value of every key not given. ideal = the lockstep loop without imperfections.
    preset: str = "hardware"
    # glass-to-features [s]: D435i RGB glass-to-host ~66 ms at 30 Hz on Linux (realsense-ros #2686:
    # "average RGB image latency ~66ms", latency tool; librealsense #1242: RGB has the most latency)
    # + Isaac ROS AprilTag on a Jetson AGX Orin at 720p 7.3 ms (isaac_ros_benchmark) + UDP < 1 ms
    edge_latency_s: float = 0.075
    # std of the frame-to-frame variation of that latency [s] (Isaac ROS AprilTag node: mean jitter
    # 0.55-0.69 ms, max 4.8-7.7 ms on Orin; USB transfer adds ~1 ms): Gaussian, clipped at +-3 sigma
    edge_latency_jitter_s: float = 0.002
    # MPC solve time in lockstep: "table1" = the paper's mean for the scenario's occluder count
    # (23.7 / 35.3 / 41.3 ms static, 42.5 ms dynamic), or a number [s]. Realtime: what it really takes.
    mpc_solve: float | str = "table1"
    # host-to-robot [s]: the FCI picks a new command up at its next 1 kHz cycle (<= 1 ms) and needs a
    # network round trip < 1 ms (Franka FCI requirements): 2 ms
    command_latency_s: float = 0.002
    # corner noise std added at the edge [px]: an unrefined tag36h11 detector at 1280x720 is off by
    # 0.2-0.75 px on clean images (environment notes, measured); a real RGB stream adds blur: 0.5 px
    corner_noise_px: float = 0.5
    # relative std of the PnP depth per tag and frame: corner noise propagated through the tag's side
    # (z ~ f s / side): sqrt(2) 0.5 px / 70 px (smallest occluder side in the paper's layouts) = 1 %
    depth_noise_rel: float = 0.01
    # relative std of the controller's fx, fy against the true ones (factory calibration of a D435i
    # colour stream, re-calibrated: ~1 %, an estimate)
    focal_error_rel: float = 0.01
    # std of the controller's principal point error [px] (an estimate: a few px for factory calibration)
    principal_point_error_px: float = 2.0
    # std of the hand-eye (camera mount) error per axis: rotation [deg], translation [m] (typical
    # residuals of an eye-in-hand calibration, an estimate)
    mount_rotation_error_deg: float = 0.5
    mount_translation_error_m: float = 0.002


IDEAL_RIG = RigSpec(
    preset="ideal",
    edge_latency_s=0.0,
    edge_latency_jitter_s=0.0,
    mpc_solve=0.0,
    command_latency_s=0.0,
    corner_noise_px=0.0,
    depth_noise_rel=0.0,
    focal_error_rel=0.0,
    principal_point_error_px=0.0,
    mount_rotation_error_deg=0.0,
    mount_translation_error_m=0.0,
)


def rig_preset(name: str) -> RigSpec:
    if name not in RIG_PRESETS:
        raise ValueError(f"rig preset must be one of {', '.join(RIG_PRESETS)}, got {name!r}")
    return IDEAL_RIG if name == "ideal" else RigSpec()


def rig_with_preset(explicit: dict) -> RigSpec:
    """The rig of a ``[rig]`` table: the preset's values, overridden by the keys given (already converted)."""
    preset = explicit.get("preset", "hardware")
    if preset not in RIG_PRESETS:
        return RigSpec(**explicit)  # rig_problems names the bad preset
    return dataclasses.replace(rig_preset(preset), **explicit)


def rig_problems(rig: RigSpec) -> list[tuple[str, str]]:
    """(key, message) for every bad value (the scenario loader raises the first as a ScenarioError)."""
    out = []
    if rig.preset not in RIG_PRESETS:
        out.append(("preset", f"must be one of {', '.join(RIG_PRESETS)}, got {rig.preset!r}"))
    if isinstance(rig.mpc_solve, str):
        if rig.mpc_solve != "table1":
            out.append(("mpc_solve", f'must be "table1" or a number of seconds >= 0, got {rig.mpc_solve!r}'))
    elif isinstance(rig.mpc_solve, bool) or not isinstance(rig.mpc_solve, (int, float)):
        out.append(("mpc_solve", f'must be "table1" or a number of seconds >= 0, got {rig.mpc_solve!r}'))
    elif not (math.isfinite(rig.mpc_solve) and 0.0 <= rig.mpc_solve <= 1.0):
        out.append(("mpc_solve", "must be within 0..1 s"))
    for f in dataclasses.fields(RigSpec):
        v = getattr(rig, f.name)
        if f.name in ("preset", "mpc_solve"):
            continue
        if not (math.isfinite(v) and v >= 0.0):
            out.append((f.name, "must be a finite number >= 0"))
    if rig.edge_latency_s > 1.0 or rig.command_latency_s > 1.0:
        out.append(("edge_latency_s", "latencies above 1 s are not a rig (command_latency_s too)"))
    return out


def rig_rng(seed: int, stream: int) -> np.random.Generator:
    """The generator of one use (``STREAM_*``) of the rig for run seed ``seed``."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, 0x516, int(stream)])


def mpc_solve_s(rig: RigSpec, n_occluders: int, moving_occluders: bool) -> float:
    """The lockstep MPC solve time [s] of this rig for a scenario with ``n_occluders``."""
    if rig.mpc_solve == "table1":
        if moving_occluders:
            return TABLE1_MPC_DYNAMIC_S
        return TABLE1_MPC_S[min(max(int(n_occluders), 0), 3)]
    return float(rig.mpc_solve)


def controller_intrinsics(true: CameraIntrinsics, rig: RigSpec, seed: int) -> CameraIntrinsics:
    """The intrinsics the controller believes: the true ones with a seeded calibration error."""
    if rig.focal_error_rel == 0.0 and rig.principal_point_error_px == 0.0:
        return true
    rng = rig_rng(seed, STREAM_CALIBRATION)
    ef = rng.normal(0.0, rig.focal_error_rel, 2)
    ec = rng.normal(0.0, rig.principal_point_error_px, 2)
    return CameraIntrinsics(
        true.fx * (1.0 + ef[0]),
        true.fy * (1.0 + ef[1]),
        true.cx + ec[0],
        true.cy + ec[1],
        true.width,
        true.height,
    )


def _rotation(rotvec: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation matrix of a rotation vector [rad]."""
    th = float(np.linalg.norm(rotvec))
    if th < 1e-12:
        return np.eye(3)
    k = rotvec / th
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(th) * K + (1.0 - math.cos(th)) * (K @ K)


def mount_error(rig: RigSpec, seed: int) -> tuple[np.ndarray, np.ndarray] | None:
    """(R, p) of the frame the robot believes is the camera, in the true camera frame; None if exact."""
    if rig.mount_rotation_error_deg == 0.0 and rig.mount_translation_error_m == 0.0:
        return None
    rng = rig_rng(seed, STREAM_MOUNT)
    rv = np.radians(rng.normal(0.0, rig.mount_rotation_error_deg, 3))
    p = rng.normal(0.0, rig.mount_translation_error_m, 3)
    return _rotation(rv), p


def twist_through_mount(twist: np.ndarray, err: tuple[np.ndarray, np.ndarray] | None) -> np.ndarray:
    """The true camera twist when the robot realises ``twist`` in its believed camera frame C'.

    With (R, p) = pose of C' in the true camera frame C: omega_C = R omega', v_C = R v' + p x (R omega')
    (the rigid-body velocity of C's origin given that of C').  [m/s, rad/s]
    """
    if err is None:
        return twist
    R, p = err
    w = R @ twist[3:]
    # velocity of C's origin: v_C' + omega x (0 - p) expressed in C, i.e. R v' - w x p = R v' + p x w
    v = R @ twist[:3] + np.cross(p, w)
    return np.concatenate((v, w))


class EdgeLatency:
    """Seeded glass-to-features latency per frame [s]: latency + clipped Gaussian jitter, >= 0."""

    def __init__(self, rig: RigSpec, seed: int):
        self.mean_s = rig.edge_latency_s
        self.jitter_s = rig.edge_latency_jitter_s
        self.rng = rig_rng(seed, STREAM_EDGE_LATENCY)

    def next_s(self) -> float:
        if self.jitter_s == 0.0:
            return self.mean_s
        j = float(np.clip(self.rng.standard_normal(), -3.0, 3.0)) * self.jitter_s
        return max(0.0, self.mean_s + j)
