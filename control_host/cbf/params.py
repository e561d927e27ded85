"""The CBF-QP's parameters (frozen; from the scenario's ``[control.cbf]``), the objects' motion it is
given, and what one filter step returns (control_host/cbf/filter.py)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from common.errors import InvalidArgumentError
from common.scenario import CbfSpec
from common.validation import positive

VELOCITY_MODELS = ("paper", "estimated")
MARGIN_MODELS = ("bound", "heuristic", "none")


@dataclass(frozen=True)
class CbfParams:
    d_min: float = 20.0  # safety margin [px]
    gamma: float = 5.0  # class-K gain [1/s]
    W: float = 0.015  # paper model: bound on every feature point velocity |w| [m/s]
    delta1: float = 0.1
    delta2: float = 0.1
    margin: float = 0.0  # Delta_j [px^2/s]; 0 = margin_model
    v_max: tuple[float, ...] | None = None  # optional |V_i| bound [m/s, rad/s]
    sample_period_s: float = 1.0 / 30.0  # hold time of V between filter calls [s]
    slack_penalty: float = 1.0e4  # weight of the squared (normalised) violation of a relaxed row
    eps: float = 1.0e-10  # OSQP eps_abs = eps_rel
    closed_form: bool = True  # exact shortcut when V_nom violates one row only (else OSQP)
    velocity_model: str = "paper"  # "paper" (scalar W) | "estimated" (w_hat known, W_p bounds its error)
    margin_model: str = "bound"  # "bound" | "heuristic" | "none"
    w_error: float = 0.005  # estimated model: configured bound on |w - w_hat| of every point [m/s]
    w_sigma: float = 0.0  # estimated model: + the w_sigma-sigma ellipsoid of the EKF's velocity covariance
    w_trust_std: float = 0.05  # estimated model: points whose EKF velocity std exceeds this use (0, W) [m/s]
    linear_max: float | None = None  # robot limit |v| [m/s] (inner polytope in the QP)
    angular_max: float | None = None  # robot limit |omega| [rad/s]

    def __post_init__(self):
        for name in ("d_min", "gamma", "delta1", "delta2", "sample_period_s", "slack_penalty", "eps"):
            positive(getattr(self, name), name)
        for name in ("W", "margin", "w_error", "w_sigma", "w_trust_std"):
            x = getattr(self, name)
            if not (math.isfinite(x) and x >= 0.0):
                raise InvalidArgumentError(name, f"must be finite and >= 0, got {x!r}")
        if self.velocity_model not in VELOCITY_MODELS:
            raise InvalidArgumentError(
                "velocity_model", f"must be one of {VELOCITY_MODELS}, got {self.velocity_model!r}"
            )
        if self.margin_model not in MARGIN_MODELS:
            raise InvalidArgumentError(
                "margin_model", f"must be one of {MARGIN_MODELS}, got {self.margin_model!r}"
            )
        for name in ("linear_max", "angular_max"):
            x = getattr(self, name)
            if x is not None and not (math.isfinite(x) and x > 0.0):
                raise InvalidArgumentError(name, f"must be finite and > 0, got {x!r}")
        if self.v_max is not None:
            vm = tuple(float(x) for x in self.v_max)
            if len(vm) != 6 or not all(math.isfinite(x) and x > 0 for x in vm):
                raise InvalidArgumentError("v_max", "must be 6 finite positive bounds [m/s, rad/s]")
            object.__setattr__(self, "v_max", vm)

    @property
    def h_offset(self) -> float:
        """d_min^2 + delta1 + delta2, subtracted from h_tilde in (32) [px^2]."""
        return self.d_min**2 + self.delta1 + self.delta2

    @classmethod
    def from_spec(
        cls,
        spec: CbfSpec,
        d_min: float,
        sample_period_s: float = 1.0 / 30.0,
        linear_max: float | None = None,
        angular_max: float | None = None,
    ) -> CbfParams:
        return cls(
            d_min=d_min,
            gamma=spec.gamma,
            W=spec.W,
            delta1=spec.delta1,
            delta2=spec.delta2,
            margin=spec.margin,
            v_max=tuple(spec.v_max) if spec.v_max else None,
            sample_period_s=sample_period_s,
            velocity_model=spec.velocity_model,
            margin_model=spec.margin_model,
            w_error=spec.w_error,
            w_sigma=spec.w_sigma,
            w_trust_std=spec.w_trust_std,
            linear_max=linear_max,
            angular_max=angular_max,
        )


@dataclass(frozen=True)
class PointMotion:
    """What the estimator knows about the motion of an object's points (estimated velocity model)."""

    w_hat: np.ndarray  # (N,3) estimated point velocity, camera frame [m/s]
    w_std: np.ndarray | None = None  # (N,) standard deviation of that estimate [m/s]
    w_cov: np.ndarray | None = None  # (N,3,3) its covariance [m^2/s^2] (the EKF's; preferred to w_std)


@dataclass(frozen=True)
class CbfResult:
    v_cbf: np.ndarray  # (6,) safe camera twist [m/s, rad/s]
    h: dict[int, float]  # h_j of (32) [px^2]
    active: dict[int, bool]  # constraint j tight at v_cbf
    infeasible: bool  # not even the most urgent row could be kept: every row relaxed
    nonfinite: bool  # bad input: zero velocity
    flags: tuple[str, ...]
    solve_time_s: float  # whole filter step [s]
    slack: dict[int, float] = field(default_factory=dict)  # normalised violation per occluder (0 if kept)
    margin: dict[int, float] = field(default_factory=dict)  # Delta_j at the returned twist [px^2/s]
    psi0: dict[int, float] = field(default_factory=dict)  # [px^2/s]
    psi1: dict[int, np.ndarray] = field(default_factory=dict)  # (6,)
    certified: dict[int, bool] = field(default_factory=dict)  # psi0 + psi1 v_cbf >= margin holds
    robust: dict[int, float] = field(default_factory=dict)  # robust (W) term inside psi0 [px^2/s]
