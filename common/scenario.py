"""Scenarios: TOML files describing the world, the task and every controller parameter.

A scenario is parsed into frozen dataclasses. The schema rejects unknown keys and bad values with a
:class:`ScenarioError` naming the dotted key (``occluders[1].motion.velocity``); the value ranges are in
common/scenario_checks.py. Units are in the field
comments; documented for users in docs/scenarios.md. Shipped scenarios live in ``common/scenarios``.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

from common import scenario_checks as checks
from common.camera import CameraIntrinsics
from common.errors import ScenarioError
from common.rig import RigSpec, rig_preset, rig_with_preset

SCENARIO_DIR = Path(__file__).with_name("scenarios")


_D435I = CameraIntrinsics()  # the default camera: RealSense D435i colour, 1280x720


@dataclass(frozen=True)
class CameraSpec:
    fx: float = _D435I.fx  # [px]
    fy: float = _D435I.fy  # [px]
    cx: float = _D435I.cx  # [px]
    cy: float = _D435I.cy  # [px]
    width: int = _D435I.width  # [px]
    height: int = _D435I.height  # [px]
    rate_hz: float = 30.0  # camera frame rate [Hz]
    # lens distortion, OpenCV model (k1, k2, p1, p2[, k3, ...]) []; the renderer applies it, the edge
    # undistorts the corners; empty or all zero: a pinhole camera
    distortion: tuple[float, ...] = ()

    def intrinsics(self) -> CameraIntrinsics:
        return CameraIntrinsics(self.fx, self.fy, self.cx, self.cy, self.width, self.height, self.distortion)


@dataclass(frozen=True)
class RobotSpec:
    q0: tuple[float, ...] = (0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785)  # start joint angles [rad]
    watchdog_s: float = 0.1  # no valid command for this long -> stop [s]
    max_linear_speed: float = 0.5  # commands faster than this are rejected [m/s]
    max_angular_speed: float = 1.5  # [rad/s]
    gain: float = 20.0  # Cartesian velocity-error gain K (times identity) [1/s]
    # hand-eye: T_flange_cam as (x, y, z [m], roll, pitch, yaw [deg]), R = Rz Ry Rx; empty: the built-in
    # D435i bracket of the simulated arm (robot_sim/model.py). The sim and the FR3 driver both use it.
    camera_mount: tuple[float, ...] = ()


@dataclass(frozen=True)
class MotionSpec:
    type: str = "static"  # static | linear | drag
    velocity: tuple[float, ...] = (0.0, 0.0, 0.0)  # linear: world velocity [m/s]; drag: mean drift
    start_s: float = 0.0  # motion starts [s]
    stop_s: float = math.inf  # motion stops [s]
    speed_sigma: float = 0.0  # drag: std of the random velocity perturbation [m/s]
    correlation_s: float = 1.0  # drag: time constant of the random velocity (Ornstein-Uhlenbeck) [s]
    seed: int = 0  # drag: RNG seed


@dataclass(frozen=True)
class TagSpec:
    id: int
    size_m: float = 0.1  # side of the black square [m]
    position: tuple[float, ...] = (0.0, 0.0, 0.0)  # world position of the tag centre [m]
    rpy_deg: tuple[float, ...] = (0.0, 0.0, 0.0)  # world orientation, roll-pitch-yaw (XYZ fixed axes) [deg]
    motion: MotionSpec = field(default_factory=MotionSpec)


@dataclass(frozen=True)
class MpcSpec:
    horizon: int = 7  # N
    dt: float = 0.1  # T [s]; the MPC runs at 1/dt
    q: float = 1.0  # Q = q I_8
    q_terminal: float = 5.0  # Q_N = q_terminal I_8
    r: tuple[float, ...] = (1.5e6, 1.5e6, 1.5e6, 1.0e6, 1.0e6, 1.0e6)  # R diagonal
    slack_penalty: float = 1.0e4  # p of Remark 2
    v_max: tuple[float, ...] = (0.15, 0.15, 0.15, 0.5, 0.5, 0.5)  # |V| bound (19h) [m/s, rad/s]
    fov_margin_px: float = 10.0  # (19i): target corners kept this far inside the image [px]
    max_occluders: int = 3  # occluder slots of the built problem
    solver: str = "sqp"  # "sqp" (Gauss-Newton SQP, IPOPT rescue) | "ipopt" (IPOPT alone)
    max_iter: int = 100  # IPOPT iterations


@dataclass(frozen=True)
class CbfSpec:
    gamma: float = 5.0  # class-K gain [1/s]
    W: float = 0.015  # bound on feature point velocity |w| [m/s] (Theorem 3)
    delta1: float = 0.1
    delta2: float = 0.1
    margin: float = 0.0  # Delta_j of Remark 6 [px^2/s]; 0 = margin_model
    v_max: tuple[float, ...] = (0.3, 0.3, 0.3, 1.0, 1.0, 1.0)  # optional twist bound [m/s, rad/s]
    velocity_model: str = "paper"  # "paper": scalar W (Theorem 3) | "estimated": EKF w_hat + error bound
    margin_model: str = "bound"  # Delta_j: "bound" (proven, at the applied twist) | "heuristic" | "none"
    w_error: float = 0.005  # estimated: bound on |w - w_hat| of every point [m/s]
    w_sigma: float = 0.0  # estimated: + w_sigma x the EKF's velocity std of the point [-]
    w_trust_std: float = 0.05  # estimated: a point whose EKF velocity std exceeds this uses (0, W) [m/s]


@dataclass(frozen=True)
class EstimatorSpec:
    process_noise: float = 0.05  # std of point acceleration [m/s^2]
    pixel_noise: float = 0.5  # measurement std [px]
    depth_noise: float = 0.01  # measurement std [m]
    target_timeout_s: float = 0.5  # a lost target is predicted this long, then zero velocity [s]
    stale_frame_s: float = 0.2  # frames older than this on arrival are dropped [s]


@dataclass(frozen=True)
class ObjectMapSpec:
    """Object permanence (control_host/object_map.py): unseen tags kept in 3D, and when to forget them."""

    forget_after_frames: int = 15  # an occluder in view, uncovered and undetected this many frames is dropped
    moving_keep_s: float = 3.0  # an unseen moving occluder is dropped after this [s]
    static_speed: float = 0.005  # estimated world speed below which a tag is static [m/s]
    accel_std: float = 0.02  # white acceleration of the world constant-velocity filter [m/s^2]
    uncertainty_sigmas: float = 2.0  # an unseen moving tag's polygon is widened by this many position stds


@dataclass(frozen=True)
class IbvsSpec:
    gain: float = 0.5  # lambda of V = -lambda L^+ e [1/s]


@dataclass(frozen=True)
class ControlSpec:
    d_min_px: float = 20.0  # safety margin d_min [px]
    desired_px: tuple[tuple[float, ...], ...] = (
        (580.0, 295.0),
        (716.0, 295.0),
        (716.0, 431.0),
        (580.0, 431.0),
    )  # desired target corners TL TR BR BL [px]
    mpc: MpcSpec = field(default_factory=MpcSpec)
    cbf: CbfSpec = field(default_factory=CbfSpec)
    estimator: EstimatorSpec = field(default_factory=EstimatorSpec)
    object_map: ObjectMapSpec = field(default_factory=ObjectMapSpec)
    ibvs: IbvsSpec = field(default_factory=IbvsSpec)


@dataclass(frozen=True)
class PerceptionSpec:
    pixel_noise: float = 0.0  # synthetic mode: corner noise std [px]
    # synthetic mode: a tag more than this fraction covered is not reported. 0.08: the rendered detector
    # loses a tag once 2-14 % of it is covered (median 10 %, none detected above 8 %), measured by a sweep.
    hide_fraction: float = 0.08
    image_noise: float = 2.0  # rendered mode: sensor noise std [grey levels]
    blur_px: float = 0.0  # rendered mode: Gaussian blur sigma [px]
    exposure: float = 1.0  # rendered mode: brightness gain


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str = ""
    duration_s: float = 15.0  # [s]
    seed: int = 0
    camera: CameraSpec = field(default_factory=CameraSpec)
    robot: RobotSpec = field(default_factory=RobotSpec)
    target: TagSpec = field(default_factory=lambda: TagSpec(id=0))
    occluders: tuple[TagSpec, ...] = ()
    control: ControlSpec = field(default_factory=ControlSpec)
    perception: PerceptionSpec = field(default_factory=PerceptionSpec)
    rig: RigSpec = field(default_factory=RigSpec)  # the hardware's imperfections (common/rig.py)
    source: str = ""  # file it was loaded from (not a TOML key)

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self.camera.intrinsics()

    @property
    def tags(self) -> tuple[TagSpec, ...]:
        return (self.target, *self.occluders)

    def replace(self, **changes) -> Scenario:
        return dataclasses.replace(self, **changes)

    def with_seed(self, seed: int) -> Scenario:
        """This scenario with run seed ``seed``; every random draw of a run follows from it: the rig's
        streams (common/rig.py), the edge's noise and each dragged tag's motion seed (derived per tag id)."""
        import numpy as np

        def reseed(tag: TagSpec) -> TagSpec:
            if tag.motion.type != "drag":
                return tag
            derived = int(
                np.random.SeedSequence([int(seed) & 0xFFFFFFFF, 0xD7A6, tag.id]).generate_state(1)[0]
            )
            return dataclasses.replace(tag, motion=dataclasses.replace(tag.motion, seed=derived))

        return dataclasses.replace(
            self,
            seed=int(seed),
            target=reseed(self.target),
            occluders=tuple(reseed(t) for t in self.occluders),
        )

    def with_rig(self, preset: str) -> Scenario:
        """This scenario with the whole ``[rig]`` replaced by a preset (``hardware`` or ``ideal``)."""
        return dataclasses.replace(self, rig=rig_preset(preset))

    @property
    def moving_occluders(self) -> bool:
        return any(t.motion.type != "static" for t in self.occluders)


_CHECKS = {
    CameraSpec: checks.camera,
    RobotSpec: checks.robot,
    MotionSpec: checks.motion,
    TagSpec: checks.tag,
    MpcSpec: checks.mpc,
    CbfSpec: checks.cbf,
    ObjectMapSpec: checks.object_map,
    ControlSpec: checks.control,
    RigSpec: checks.rig,
    Scenario: checks.scenario,
}  # the range checks of each spec type (common/scenario_checks.py)


def _check(obj, path: str, source: str) -> None:
    """Raise ScenarioError naming ``path.key`` when a value of ``obj`` is out of its range."""

    def bad(key: str, msg: str):
        raise ScenarioError(f"{path}.{key}" if path else key, msg, source)

    for tp, check in _CHECKS.items():
        if isinstance(obj, tp):
            check(obj, bad)
            return


def _convert(tp, value, path: str, source: str):
    """Convert a TOML value to the annotated type ``tp`` (recursively), or raise ScenarioError."""
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ScenarioError(path, f"expected a table, got {type(value).__name__}", source)
        return _build(tp, value, path, source)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list):
            raise ScenarioError(path, f"expected an array, got {type(value).__name__}", source)
        inner = args[0]
        return tuple(_convert(inner, v, f"{path}[{i}]", source) for i, v in enumerate(value))
    if origin in (typing.Union, types.UnionType):
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ScenarioError(path, f"expected a number, got {value!r}", source)
        if math.isnan(value):
            raise ScenarioError(path, "NaN is not allowed", source)
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(path, f"expected an integer, got {value!r}", source)
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ScenarioError(path, f"expected a string, got {value!r}", source)
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ScenarioError(path, f"expected true/false, got {value!r}", source)
        return value
    raise ScenarioError(path, f"unsupported type {tp}", source)


def _build(cls, data: dict, path: str, source: str):
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.name != "source"}
    for key in data:
        if key not in names:
            where = f"{path}.{key}" if path else key
            raise ScenarioError(where, f"unknown key (allowed: {', '.join(sorted(names))})", source)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name in data:
            kwargs[f.name] = _convert(
                hints[f.name], data[f.name], f"{path}.{f.name}" if path else f.name, source
            )
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ScenarioError(f"{path}.{f.name}" if path else f.name, "required key is missing", source)
    obj = rig_with_preset(kwargs) if cls is RigSpec else cls(**kwargs)
    _check(obj, path, source)
    return obj


# keys that older versions wrote and that mean nothing now: dropped from *recorded* scenarios (bag metadata),
# still rejected in scenario files (a user setting one must learn that it is gone)
RETIRED_KEYS = (("control", "estimator", "occluder_keep_s"),)  # replaced by [control.object_map] (issue 16)


def drop_retired_keys(data: dict) -> dict:
    """A copy of a parsed scenario mapping without the :data:`RETIRED_KEYS` (for recorded scenarios)."""
    out = copy.deepcopy(data)
    for path in RETIRED_KEYS:
        node = out
        for part in path[:-1]:
            node = node.get(part) if isinstance(node, dict) else None
        if isinstance(node, dict):
            node.pop(path[-1], None)
    return out


def scenario_from_dict(data: dict, source: str = "") -> Scenario:
    """Validate and build a scenario from a parsed TOML mapping."""
    sc = _build(Scenario, data, "", source)
    return dataclasses.replace(sc, source=source)


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a shipped scenario by name (``three-static``) or a TOML file by path."""
    p = Path(name_or_path)
    if not p.suffix and not p.exists():
        p = SCENARIO_DIR / f"{name_or_path}.toml"
        if not p.exists():
            raise ScenarioError(
                "scenario", f"no shipped scenario {str(name_or_path)!r} (have: {', '.join(list_scenarios())})"
            )
    try:
        text = p.read_text()
    except OSError as exc:
        raise ScenarioError("scenario", f"cannot read {p}: {exc.strerror}", str(p)) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError("toml", str(exc), str(p)) from None
    return scenario_from_dict(data, str(p))


def scenario_for_run(name_or_path: str | Path, seed: int | None = None, rig: str | None = None) -> Scenario:
    """The scenario a run uses: loaded, with ``--seed`` (run seed) and ``--rig`` (preset) applied."""
    sc = load_scenario(name_or_path)
    if seed is not None:
        sc = sc.with_seed(seed)
    if rig is not None:
        sc = sc.with_rig(rig)
    return sc


def list_scenarios() -> list[str]:
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--check", metavar="FILE", help="validate a scenario file and print its summary")


def run(args: argparse.Namespace) -> int:
    names = [args.check] if args.check else list_scenarios()
    for name in names:
        sc = load_scenario(name)
        print(f"{sc.name:<14} {sc.duration_s:5.1f} s  {len(sc.occluders)} occluder(s)  {sc.description}")
    return 0
