"""What the camera does between a frame's capture and the instant a command acts (delay compensation).

A frame captured at t_c reaches the host at t_n = t_c + edge latency; a command published at t_n takes
effect at t_n + L (host-to-robot latency); the FR3 velocity loop then follows it with a first-order lag
tau = 1/gain (robot_sim/controller.py: the twist error decays as e^(-gain t)). So the features the
controller sees are old, and the twist it computes acts later still. :class:`CommandTimeline` keeps the
commands sent and models the camera twist they produce:

    u(t) = the last command with t_pub + L <= t (zero before the first)            # [m/s, rad/s]
    dv/dt = (u - v) / tau   =>   v(t) = u_i + (v_i - u_i) exp(-(t - a_i) / tau)     # exact per piece

and predicts eta_bar forward with eq. (5), d eta/dt = J(eta) V - S(eta) w, in Euler sub-steps of at most
``step_s`` using the exact mean of v over each sub-step. Beyond the last command the latest one is assumed
to continue (the twist "being applied meanwhile"). Used by ControlCore: the EKF is propagated with the
modelled twist over each frame interval, the CBF acts on features predicted to t_n + L, the MPC on
features predicted to the instant its plan will first be used.
"""

from __future__ import annotations

import bisect
import math

import numpy as np

from common.camera import CameraIntrinsics, feature_rates

KEEP_S = 2.0  # history kept [s] (frames older than ~0.2 s are dropped anyway)
# longest prediction sub-step [s]: features move < ~5 px in 25 ms at the speeds of these runs, and the
# Euler error of a sub-step is second order in it (tests/control_host/test_command_timeline.py checks against the arm)
STEP_S = 0.025


class CommandTimeline:
    def __init__(self, command_latency_s: float, tracking_tau_s: float, step_s: float = STEP_S):
        self.latency_s = float(command_latency_s)
        self.tau_s = float(tracking_tau_s)
        self.step_s = float(step_s)
        # pieces: apply time a_i [s], command u_i (6,), modelled velocity v_i at a_i (6,)
        self._a: list[float] = []
        self._u: list[np.ndarray] = []
        self._v: list[np.ndarray] = []

    def record(self, t_pub_s: float, twist) -> None:
        """A command published at ``t_pub_s`` [s] (frame clock)."""
        a = float(t_pub_s) + self.latency_s
        u = np.asarray(twist, dtype=float).reshape(6).copy()
        if self._a and a < self._a[-1]:
            a = self._a[-1]  # published out of order (cannot happen from one core): keep time monotonic
        v = self.velocity_at(a)
        if self._a and a == self._a[-1]:
            self._u[-1], self._v[-1] = u, v
        else:
            self._a.append(a)
            self._u.append(u)
            self._v.append(v)
        while len(self._a) > 2 and self._a[1] < a - KEEP_S:
            del self._a[0], self._u[0], self._v[0]

    def anchored(self, t_s: float, v_s, u_s=None) -> CommandTimeline:
        """This model restarted from a measured robot state at ``t_s`` [s]: the twist there is ``v_s``
        (measured), the robot tracks ``u_s`` (what it reported applying: zero after a watchdog stop;
        None: the command this model has in effect at t_s), and the commands recorded to take effect
        after t_s follow as modelled. Only the gap after the state is modelled."""
        out = CommandTimeline(self.latency_s, self.tau_s, self.step_s)
        if u_s is None:
            i = self._piece(t_s)
            u_s = self._u[i] if i >= 0 else np.zeros(6)
        out._a = [float(t_s)]
        out._u = [np.asarray(u_s, dtype=float).reshape(6).copy()]
        out._v = [np.asarray(v_s, dtype=float).reshape(6).copy()]
        for a, u in zip(self._a, self._u, strict=True):
            if a > t_s:
                out._v.append(out.velocity_at(a))
                out._a.append(a)
                out._u.append(u)
        return out

    def after_measured(self, t0_s: float, mean_twist) -> CommandTimeline:
        """This model with a measured piece in front: from ``t0_s`` [s] to this model's first piece the
        camera moved with ``mean_twist`` (6,) [m/s, rad/s], the mean the robot's states give."""
        out = CommandTimeline(self.latency_s, self.tau_s, self.step_s)
        m = np.asarray(mean_twist, dtype=float).reshape(6).copy()
        keep = [i for i, a in enumerate(self._a) if a > t0_s]
        out._a = [float(t0_s)] + [self._a[i] for i in keep]
        out._u = [m] + [self._u[i] for i in keep]
        out._v = [m.copy()] + [self._v[i] for i in keep]
        return out

    def _piece(self, t: float) -> int:
        """Index of the piece in effect at t (-1: before the first command)."""
        return bisect.bisect_right(self._a, t) - 1

    def _decay(self, dt: float) -> float:
        return math.exp(-dt / self.tau_s) if self.tau_s > 0.0 else 0.0

    def velocity_at(self, t: float) -> np.ndarray:
        """Modelled camera twist at time t [m/s, rad/s]."""
        i = self._piece(t)
        if i < 0:
            return np.zeros(6)
        u, v = self._u[i], self._v[i]
        return u + (v - u) * self._decay(t - self._a[i])

    def mean_twist(self, t0: float, t1: float) -> np.ndarray:
        """Exact mean of the modelled camera twist over [t0, t1] (the twist at t0 if t1 <= t0)."""
        if t1 <= t0:
            return self.velocity_at(t0)
        total = np.zeros(6)
        t = t0
        while t < t1:
            i = self._piece(t)
            end = t1 if i + 1 >= len(self._a) else min(t1, self._a[i + 1])
            if i < 0:  # before the first command: the camera is still
                t = end
                continue
            u = self._u[i]
            v0 = self.velocity_at(t)
            dt = end - t
            if self.tau_s > 0.0:
                total += u * dt + (v0 - u) * self.tau_s * (1.0 - self._decay(dt))
            else:
                total += u * dt
            t = end
        return total / (t1 - t0)

    def predict(
        self, eta: np.ndarray, w: np.ndarray, t0: float, t1: float, intr: CameraIntrinsics
    ) -> np.ndarray:
        """eta_bar (N,3) [px, px, m] at t1 from its value at t0 under the modelled twist, eq. (5).

        Unchanged if t1 <= t0; unchanged (the measurement kept) if the prediction is not finite or a
        depth turns non-positive on the way.
        """
        if t1 <= t0:
            return eta
        n = max(1, math.ceil((t1 - t0) / self.step_s - 1e-9))
        h = (t1 - t0) / n
        out = np.asarray(eta, dtype=float)
        for k in range(n):
            a = t0 + k * h
            out = out + h * feature_rates(out, self.mean_twist(a, a + h), w, intr)
            if not (np.all(np.isfinite(out)) and np.all(out[:, 2] > 0.0)):
                return eta
        return out
