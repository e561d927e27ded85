"""The transport-free control core: one feature frame in, one camera twist out (Fig. 1, control host).

Per frame (30 Hz), in this order:
  1. drop stale or out-of-order frames (older than ``estimator.stale_frame_s`` on arrival);
  2. build eta_bar = (u, v, z) per corner from each TagRecord: corners [px] and the depth of each corner
     from the PnP pose (``corner_depths`` of common/wire/features.py with the scenario's tag size) [m];
  3. EKF (Remark 1): propagate every tracked tag with the twist the camera had since the last frame
     (measured: the robot/state poses of this and the last frame, executed_twist.py; without them
     modelled: the commands sent, taking effect ``[rig] command_latency_s`` after they were sent and
     followed by the velocity loop with tau = 1/gain, command_timeline.py), then correct the tags seen
     in this frame (their point velocities w). Every detection is also anchored in the world
     frame in the object map (control_host/object_map.py) through the frame's camera pose (robot/state,
     control_host/camera_pose.py; dead-reckoned with V(k-1) when none is given). An unseen tag is the
     map's re-projection through the current pose; an unseen occluder stays until the map's forget rule
     drops it (in view, uncovered, undetected for ``forget_after_frames``; moving: ``moving_keep_s``);
     a lost target is predicted for ``target_timeout_s``, then the output is zero;
  4. delay compensation: the frame is from its capture instant, "now" is later (the edge's latency), the
     command acts later still. The CBF gets the features predicted (eq. 5; the twist model restarted
     at the frame's robot/state, so only the time after it is modelled) to
     now + command latency; the MPC to the instant its plan is first used (now + the solve time rounded up
     to the next frame + command latency; lockstep: the rig's solve time, Table I by default, and the plan
     is held until then; realtime: the 80th percentile of the recent real solve times);
  5. nominal: the MPC (19) at 10 Hz (every 3rd frame; synchronous => deterministic, or in its own process so
     that a slow solve never delays the CBF) gives V_mpc = V(0|k); or the IBVS law for the ibvs modes;
  6. CBF-QP (37) on every frame for ``hierarchical`` and ``ibvs-cbf``: V_cbf = argmin |V - V_nom|^2
     subject to (33);
  7. final guard: any non-finite value, or a twist outside the robot's limits -> zero twist + flag. The
     CBF-QP keeps the limits as rows of (37), so the twist sent is the twist it certified; nothing but a
     stop changes it after the filter.

The controller knows the scenario "as believed": its intrinsics carry the rig's seeded calibration error
(``believed_scenario``); the truth is only in the robot and the monitor.
A frame in which the target's (or an occluder's) id appears twice is ambiguous: zero twist, flagged
``duplicate_target`` (``duplicate_occluder:<id>``), counted (``duplicate_frames``), logged.

Modes: ``hierarchical`` (MPC + CBF, the paper), ``mpc`` (V(0|k) sent directly: the paper's baseline),
``ibvs`` (V = -lambda L^+ e, blind to occluders), ``ibvs-cbf`` (IBVS filtered by the same CBF-QP).
Same inputs in the same order give the same outputs (``sightline rerun`` relies on it) unless
``mpc_threaded`` is on (realtime: the MPC then runs in its own process, control_host/mpc/runner.py, and the
MPC result a frame sees depends on wall-clock solve time).

Where the pieces live: the parts built from the scenario (builders.py), the frame's measurements
(measurements.py), object permanence's poses and unseen tags (permanence.py), the MPC's timing
(mpc_schedule.py), the diag record (diag.py).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from common.modes import Controller
from common.rig import mpc_solve_s
from common.scenario import Scenario
from common.wire.features import TagRecord
from control_host.builders import believed_scenario, build_cbf, build_object_map, build_tracker, robot_limits
from control_host.camera_pose import CameraPose
from control_host.command_timeline import CommandTimeline
from control_host.diag import ControlDiag, vec
from control_host.executed_twist import MEASURED, MODELLED, executed_timeline, mean_twist
from control_host.ibvs import Ibvs
from control_host.measurements import measure, repeated_ids
from control_host.mpc.runner import MpcRequest, MpcRunner, build_mpc
from control_host.mpc_schedule import MpcSchedule
from control_host.permanence import FramePoses, occluders_now, target_now

log = logging.getLogger("sightline.control")
ZERO6 = np.zeros(6)


@dataclass(frozen=True)
class ControlOutput:
    """What the core answers to one frame."""

    twist: np.ndarray  # (6,) camera twist to command, camera frame [m/s, rad/s]
    flags: tuple[str, ...]  # what was unusual about this frame (target_lost, stale_frame, ...)
    diag: ControlDiag  # the control/diag message (docs/protocol.md; ``diag.to_wire()`` is its body)
    publish: bool = True  # False: the frame was dropped (stale/out of order); send no command


@dataclass(frozen=True)
class _Nominal:
    """Step 5's result: the nominal twist and what the MPC reported for this frame."""

    v_nom: np.ndarray  # (6,) [m/s, rad/s]
    mpc_ms: float | None = None  # a solve finished for this frame: its time [ms]
    mpc_status: str | None = None
    mpc_iterations: int | None = None


class ControlCore:
    """EKF + MPC + CBF-QP (or IBVS) for one scenario. Not thread-safe: call ``on_frame`` from one thread."""

    def __init__(self, scenario: Scenario, controller: str = "hierarchical", mpc_threaded: bool = False):
        scenario = believed_scenario(scenario)  # the controller's calibration, not the truth (rig model)
        self.scenario = scenario
        self.controller = Controller.parse(controller, "controller")
        self.intrinsics = scenario.intrinsics
        ctl = scenario.control
        self.est = ctl.estimator
        self.desired = np.asarray(ctl.desired_px, dtype=float)  # (4,2) [px]
        self.sizes = {t.id: t.size_m for t in scenario.tags}  # [m]
        self.target_id = scenario.target.id
        self.occluder_ids = tuple(t.id for t in scenario.occluders)
        self.frame_period_s = 1.0 / scenario.camera.rate_hz
        self.tracker = build_tracker(scenario)
        self.object_map = build_object_map(scenario)
        self.poses = FramePoses(self.object_map)  # the camera pose of each frame (object permanence)
        self.cbf = build_cbf(
            scenario
        )  # filters in hierarchical/ibvs-cbf; gives h_j for the diag in all modes
        self.ibvs = Ibvs(self.intrinsics, self.desired, ctl.ibvs.gain, ctl.mpc.v_max)
        self.mpc_runner = None
        if self.controller.uses_mpc:
            if mpc_threaded:
                # realtime: the MPC runs in its own process so its GIL-holding solves never delay the CBF
                from control_host.mpc.runner import MpcProcessRunner

                self.mpc_runner = MpcProcessRunner(scenario)
            else:
                self.mpc_runner = MpcRunner(build_mpc(scenario, deterministic=True))
        self._robot_limits = robot_limits(scenario)  # (linear [m/s], angular [rad/s])
        self._last_twist = ZERO6.copy()  # V(k-1): the last command sent, drives the EKF prediction
        self._last_capture_ns: int | None = None
        self._v_mpc = ZERO6.copy()
        self.frames = 0
        # delay compensation (command_timeline.py): what the commands already sent do to the camera
        rig = scenario.rig
        self.command_latency_s = rig.command_latency_s
        self.timeline = CommandTimeline(rig.command_latency_s, 1.0 / scenario.robot.gain)
        self._executed = self.timeline  # this frame's: restarted at its robot/state (executed_twist.py)
        self.mpc_threaded = mpc_threaded
        # lockstep: the plan of a solve started at t_n exists at t_n + the rig's solve time (Table I);
        # realtime: estimated from the recent real solve times (mpc_schedule.py)
        self.mpc_schedule = MpcSchedule(
            self.mpc_runner,
            mpc_threaded,
            mpc_solve_s(rig, len(scenario.occluders), scenario.moving_occluders),
            self.frame_period_s,
            ctl.mpc.dt,
        )
        self._last_t: float | None = None  # capture time of the previous frame [s]
        self.duplicate_frames = 0  # frames not servoed on: an id it uses appeared twice

    # -- public ---------------------------------------------------------------------------------------
    @property
    def last_twist(self) -> np.ndarray:
        return self._last_twist.copy()

    def prebuild(self) -> None:
        """Build the MPC problems for every occluder count now, so the first frames are not slow."""
        if self.mpc_runner is None:
            return
        if hasattr(self.mpc_runner, "wait_ready"):
            self.mpc_runner.wait_ready()
        elif hasattr(self.mpc_runner.mpc, "prebuild"):
            self.mpc_runner.mpc.prebuild()

    def close(self) -> None:
        if self.mpc_runner is not None:
            self.mpc_runner.close()

    def on_frame(
        self,
        records: Sequence[TagRecord],
        capture_ns: int,
        now_ns: int,
        camera_pose: CameraPose | None = None,
        latest_pose: CameraPose | None = None,
    ) -> ControlOutput:
        """Answer one feature frame captured at ``capture_ns`` and processed at ``now_ns`` (same clock) [ns].

        ``camera_pose``: the camera's world pose at the capture (``CameraPoseTrack.at(capture_ns)``); None:
        dead-reckoned from the last one with the last command (diag ``camera_pose_stamp_ns`` = -1).
        ``latest_pose``: the newest robot/state at ``now_ns`` (``CameraPoseTrack.newest``; realtime): the
        camera's measured motion since the capture, for the prediction to now (executed_twist.py).
        Never raises: an internal failure gives a zero twist flagged ``internal_error:<type>``.
        """
        try:
            return self._on_frame(records, int(capture_ns), int(now_ns), camera_pose, latest_pose)
        except Exception as exc:  # noqa: BLE001 -- the robot gets a stop, the diag says why
            diag = ControlDiag(capture_ns * 1e-9, int(now_ns), int(capture_ns), self.controller)
            return self._stop(diag, [f"internal_error:{type(exc).__name__}"])

    def _executed_twist(self, t: float, prev: CameraPose | None, pose: CameraPose) -> tuple[np.ndarray, str]:
        """The camera's mean twist since the last frame [m/s, rad/s] and where it comes from: measured
        (the robot/state poses of both frames, executed_twist.py: a watchdog stop or a stalled robot is
        what it really did), else modelled from the commands sent (command_timeline.py)."""
        if prev is not None and self._last_t is not None:
            got = mean_twist(prev, pose)
            if got is not None:
                return got, MEASURED
        t_prev = t - self.frame_period_s if self._last_t is None else self._last_t
        return self.timeline.mean_twist(t_prev, t), MODELLED

    def _estimate(self, t: float, meas: dict[int, np.ndarray], twist: np.ndarray) -> None:
        # Remark 1 with the twist the camera really had since the last frame (commands act late, the
        # velocity loop lags, the robot may have stopped), not the last command
        self.tracker.predict_all(t, twist)
        for tag_id, eta in meas.items():
            self.tracker.update(tag_id, eta, t)

    def _on_frame(
        self,
        records: Sequence[TagRecord],
        capture_ns: int,
        now_ns: int,
        camera_pose: CameraPose | None,
        latest_pose: CameraPose | None,
    ) -> ControlOutput:
        flags: list[str] = []
        t = capture_ns * 1e-9  # [s]
        diag = ControlDiag(t, int(now_ns), int(capture_ns), self.controller)
        if self._last_capture_ns is not None and capture_ns <= self._last_capture_ns:
            return self._dropped("out_of_order", diag)
        if (now_ns - capture_ns) * 1e-9 > self.est.stale_frame_s:
            return self._dropped("stale_frame", diag)
        self._last_capture_ns = capture_ns
        self.frames += 1

        meas, bad = measure(records, self.sizes, flags)
        diag = diag.replace(seen=tuple(sorted(meas)))
        if bad:
            return self._stop(diag, flags + ["nonfinite_input"])
        hold, diag = self._repeated_ids(records, meas, flags, diag)

        # The frame's camera pose (robot/state, or dead-reckoned) and the twist executed since the last.
        prev = self.poses.last
        pose = self.poses.pose(capture_ns, camera_pose, self._last_twist)
        executed, source = self._executed_twist(t, prev, pose)
        # predictions past the capture (measured up to the newest state where there is one)
        self._executed, motion_stamp = executed_timeline(self.timeline, pose, latest_pose)
        diag = diag.replace(
            executed_twist=vec(executed), executed_twist_source=source, motion_pose_stamp_ns=motion_stamp
        )
        # Remark 1: propagate with the twist executed over the last period, then correct.
        try:
            self._estimate(t, meas, executed)
        except Exception as exc:  # a diverged filter must not stop the loop: restart it from this frame
            flags.append(f"estimator_reset:{type(exc).__name__}")
            self.tracker = build_tracker(self.scenario)
            self._estimate(t, meas, executed)
        self._last_t = t

        # Object permanence: anchor this frame's detections in the world, re-project the unseen tags.
        for tag_id, eta in meas.items():
            self.object_map.observe(tag_id, eta, pose, t)
        preds = self.object_map.predict(meas, pose, t, exact=(self.target_id,))
        unseen: dict[str, str] = {}
        if hold:  # an id the control law uses appears twice: which tag is it? Hold still.
            self.mpc_schedule.replan()
            return self._stop(diag.replace(camera_pose_stamp_ns=int(pose.source_ns), unseen=unseen), flags)

        diag = diag.replace(camera_pose_stamp_ns=int(pose.source_ns))
        timeout_s = self.est.target_timeout_s
        target = target_now(self.target_id, meas, preds, self.tracker, timeout_s, unseen, flags)
        if target is None:
            self.mpc_schedule.replan()  # re-plan as soon as the target is back
            return self._stop(diag.replace(unseen=unseen), flags + ["target_lost"])
        target_eta, target_w = target
        occluders = occluders_now(
            self.occluder_ids, meas, preds, self.tracker, self.object_map, t, unseen, flags
        )
        diag = diag.replace(unseen=unseen)
        # the EKF's velocity covariance of the tags measured in this frame (the CBF's estimated model)
        w_std = {j: self.tracker.get(j).w_cov for j in meas if self.tracker.get(j) is not None}

        # Delay compensation: the features are from t (capture); the command computed now acts at
        # t_now + command latency, the MPC's plan only from the frame after its solve: predict to those
        # instants with the twist being applied meanwhile (eq. 5, command_timeline.py).
        t_now = now_ns * 1e-9
        t_act = t_now + self.command_latency_s
        target_eta, occluders = self._predict_all(target_eta, target_w, occluders, t, t_act)
        diag = diag.replace(
            known=tuple(self.object_map.ids()), latency_ms=1e3 * (t_now - t), predicted_ms=1e3 * (t_act - t)
        )

        nominal = self._nominal(t, t_now, t_act, target_eta, target_w, occluders, flags)
        diag = diag.replace(mpc_status=nominal.mpc_status, mpc_iterations=nominal.mpc_iterations)
        # CBF-QP (37): the filter of hierarchical / ibvs-cbf; evaluated in the other modes for h_j only.
        v_cbf, cbf_ms, diag = self._filter(nominal.v_nom, target_eta, target_w, occluders, w_std, flags, diag)
        command = v_cbf if self.controller.uses_cbf else nominal.v_nom
        return self._finish(command, nominal.v_nom, v_cbf, nominal.mpc_ms, cbf_ms, flags, diag)

    def _nominal(self, t, t_now, t_act, target_eta, target_w, occluders, flags: list[str]) -> _Nominal:
        """Step 5: V_mpc = V(0|k) of the latest usable plan (features predicted to when it is first used;
        continued from the CBF's prediction: one pass, not two), or the IBVS law."""
        if self.mpc_runner is None:
            step = self.ibvs.step(target_eta)
            if step.scaled:
                flags.append("ibvs_scaled")
            return _Nominal(step.twist)
        t_plan = t_act + self.mpc_schedule.plan_wait_s()
        m_eta, m_occ = self._predict_all(target_eta, target_w, occluders, t_act, t_plan)
        request = MpcRequest(t, m_eta.copy(), target_w.copy(), dict(m_occ), self.desired)
        result = self.mpc_schedule.step(t, t_now, request)
        if result is None:
            return _Nominal(self._v_mpc)
        if result.error:
            flags.append("mpc_error")
            self._v_mpc = ZERO6.copy()
        else:
            self._v_mpc = np.asarray(result.v0, dtype=float)
            if not result.success:
                flags.append("mpc_failed")
            if result.fallback:
                flags.append("mpc_fallback")
        return _Nominal(self._v_mpc, 1e3 * result.solve_time_s, result.status, result.iterations)

    def _filter(
        self, v_nom, target_eta, target_w, occluders: dict, w_std: dict, flags: list[str], diag: ControlDiag
    ) -> tuple[np.ndarray, float | None, ControlDiag]:
        """CBF-QP (37) on the nominal twist. -> (V_cbf, filter time [ms] or None where it is not in the
        loop, the diag with h_j and the active rows)."""
        from control_host.cbf.params import PointMotion

        res = self.cbf.filter(
            v_nom,
            target_eta,
            {j: eta for j, (eta, _w) in occluders.items()},
            # measured tags: the EKF's w_hat and sigma; predicted ones (object map): none, so the
            # estimated model uses the paper's (0, W) for them
            target_motion=PointMotion(target_w, w_cov=w_std[self.target_id])
            if self.target_id in w_std
            else None,
            occluder_motion={
                j: PointMotion(w, w_cov=w_std[j]) for j, (_eta, w) in occluders.items() if j in w_std
            },
        )
        diag = diag.replace(
            h={str(j): float(h) for j, h in res.h.items()},
            active=tuple(str(j) for j, a in res.active.items() if a),
        )
        if not self.controller.uses_cbf:  # timing and flags of the filter only where it is in the loop
            return v_nom, None, diag
        flags.extend(f"cbf_{f}" for f in res.flags)
        if res.infeasible:
            flags.append("cbf_infeasible")
        if res.nonfinite:
            flags.append("cbf_nonfinite")
        return np.asarray(res.v_cbf, dtype=float), 1e3 * float(res.solve_time_s), diag

    # -- internals ------------------------------------------------------------------------------------
    def _repeated_ids(
        self, records: Sequence[TagRecord], meas: dict, flags: list[str], diag: ControlDiag
    ) -> tuple[bool, ControlDiag]:
        """Ids reported more than once in this frame (several physical tags with one id) are ambiguous:
        they are not measured (removed from ``meas``), flagged ``duplicate_target`` /
        ``duplicate_occluder:<id>``, counted in ``duplicate_frames``. -> (True if the frame must not be
        servoed on (the target or an occluder is ambiguous), the diag with ``duplicate_ids``)."""
        repeated = repeated_ids(records, self.sizes)
        if not repeated:
            return False, diag
        for i in repeated:
            meas.pop(i, None)
        if self.target_id in repeated:
            flags.append("duplicate_target")
        flags.extend(f"duplicate_occluder:{j}" for j in repeated if j in self.occluder_ids)
        self.duplicate_frames += 1
        if self.duplicate_frames <= 5 or self.duplicate_frames % 100 == 0:
            log.warning(
                "frame with repeated tag ids %s (%d so far): holding still", repeated, self.duplicate_frames
            )
        return True, diag.replace(duplicate_ids=tuple(repeated))

    def _predict_all(self, target_eta, target_w, occluders, t0: float, t1: float):
        """Target and occluder eta_bar from t0 to t1 under the modelled twist, in one stacked call."""
        if t1 <= t0 + 1e-6:
            return target_eta, dict(occluders)
        ids = list(occluders)
        eta = np.vstack([target_eta] + [occluders[j][0] for j in ids])
        w = np.vstack([target_w] + [occluders[j][1] for j in ids])
        ahead = self._executed.predict(eta, w, t0, t1, self.intrinsics)
        out = {j: (ahead[4 * (k + 1) : 4 * (k + 2)], occluders[j][1]) for k, j in enumerate(ids)}
        return ahead[:4], out

    def _dropped(self, reason: str, diag: ControlDiag) -> ControlOutput:
        diag = diag.replace(flags=(reason,), v_mpc=vec(ZERO6), v_cbf=vec(ZERO6))
        return ControlOutput(twist=ZERO6.copy(), flags=(reason,), diag=diag, publish=False)

    def _stop(self, diag: ControlDiag, flags: list[str]) -> ControlOutput:
        """A zero twist for this frame (held, target lost, unusable input, internal error)."""
        return self._finish(ZERO6, ZERO6, ZERO6, None, None, flags, diag)

    def _finish(self, command, v_nom, v_cbf, mpc_ms, cbf_ms, flags, diag: ControlDiag) -> ControlOutput:
        """Step 7, the final guard, and the diag of an answered frame."""
        command = np.asarray(command, dtype=float)
        if not np.all(np.isfinite(command)):
            command = ZERO6.copy()
            flags.append("nonfinite_output")
        if not self._within_robot_limits(command):
            command = ZERO6.copy()  # only a stop may change the command after the filter
            flags.append("robot_limit_stop")
        self._last_twist = command.copy()
        self.timeline.record(diag.stamp_ns * 1e-9, command)
        v_nom = np.where(np.isfinite(v_nom), v_nom, 0.0)
        v_cbf = np.where(np.isfinite(v_cbf), v_cbf, 0.0)
        diag = diag.replace(
            h=diag.h if diag.h is not None else {},
            active=diag.active if diag.active is not None else (),
            v_mpc=vec(self._v_mpc if self.mpc_runner is not None else v_nom),
            v_nominal=vec(v_nom),
            v_cbf=vec(v_cbf),
            twist=vec(command),
            mpc_ms=mpc_ms,
            cbf_ms=cbf_ms,
            flags=tuple(flags),
        )
        return ControlOutput(twist=command, flags=tuple(flags), diag=diag, publish=True)

    def _within_robot_limits(self, twist: np.ndarray) -> bool:
        lin_max, ang_max = self._robot_limits
        slack = 1.0 + 1e-9  # a QP solution on a vertex of the limit polytope lies on the ball (rounding)
        return bool(
            np.linalg.norm(twist[:3]) <= lin_max * slack and np.linalg.norm(twist[3:]) <= ang_max * slack
        )
