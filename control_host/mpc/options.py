"""The MPC's options (frozen; from the scenario's ``[control.mpc]``) and the IPOPT options they give."""

from __future__ import annotations

from dataclasses import dataclass

from common.scenario import MpcSpec


@dataclass(frozen=True)
class MpcParams:
    horizon: int = 7  # N
    dt: float = 0.1  # T [s]
    q: float = 1.0  # Q = q I_8
    q_terminal: float = 5.0  # Q_N = q_terminal I_8
    r: tuple[float, ...] = (1.5e6, 1.5e6, 1.5e6, 1.0e6, 1.0e6, 1.0e6)  # R diagonal
    slack_penalty: float = 1.0e4  # p of Remark 2
    d_min: float = 20.0  # safety margin [px]
    v_max: tuple[float, ...] = (0.15, 0.15, 0.15, 0.5, 0.5, 0.5)  # (19h) [m/s, rad/s]
    fov_margin_px: float = 10.0  # (19i) target corners kept this far inside the image [px]
    max_occluders: int = 3  # more occluders than this: the nearest ones are kept (flagged)
    max_iter: int = 100  # IPOPT iterations
    time_budget_s: float = 0.08  # a solve taking longer is a fallback ("late") [s]
    formulation: str = "fast"  # "fast" (ours) | "reference" (the paper's transcription, cold)
    warm_start: bool = True  # shifted previous primal + dual (fast only)
    tol: float = 1e-6  # IPOPT tol
    solver: str = "sqp"  # fast formulation: "sqp" (Gauss-Newton SQP + quadprog, IPOPT rescue) | "ipopt"
    sqp_max_iter: int = 12  # deterministic cap: a feasible iterate is returned (flag sqp_inexact)
    sqp_accept_inexact: bool = True  # a feasible iterate after sqp_max_iter is returned (flag sqp_inexact)
    sqp_time_cap_s: float = 0.05  # SQP stops iterating after this wall time (feasible iterate, sqp_inexact)

    @classmethod
    def from_spec(cls, spec: MpcSpec, d_min: float, **overrides) -> MpcParams:
        return cls(
            horizon=spec.horizon,
            dt=spec.dt,
            q=spec.q,
            q_terminal=spec.q_terminal,
            r=tuple(spec.r),
            slack_penalty=spec.slack_penalty,
            d_min=float(d_min),
            v_max=tuple(spec.v_max),
            fov_margin_px=spec.fov_margin_px,
            max_occluders=spec.max_occluders,
            solver=spec.solver,
            max_iter=spec.max_iter,
            **overrides,
        )


def _ipopt_opts(p: MpcParams, warm: bool) -> dict:
    o = {
        "ipopt.print_level": 0,
        "print_time": False,
        "ipopt.sb": "yes",
        "ipopt.max_iter": p.max_iter,
        "ipopt.tol": p.tol,
        "ipopt.max_wall_time": p.time_budget_s,  # a longer solve is a "late" fallback anyway
        "error_on_fail": False,
    }
    if warm:
        o.update(
            {
                "ipopt.warm_start_init_point": "yes",
                "ipopt.mu_init": 1e-3,
                "ipopt.warm_start_bound_push": 1e-6,
                "ipopt.warm_start_bound_frac": 1e-6,
                "ipopt.warm_start_slack_bound_push": 1e-6,
                "ipopt.warm_start_slack_bound_frac": 1e-6,
                "ipopt.warm_start_mult_bound_push": 1e-6,
            }
        )
    return o
