"""The simulated lab, in-process: FR3 + camera + tags, velocity tracking at 1 kHz, watchdog, messages.

Usable without Zenoh (tests, benchmarks, offline experiments); robot_sim/service.py wraps it.

    sim = Simulation(load_scenario("three-static"))
    sim.set_command(twist)            # camera-frame twist [m/s, rad/s]; False (and counted) if invalid
    sim.camera_period_step()          # advance to the next camera frame (physics at 1 kHz)
    sim.world_message(); sim.truth_message(); sim.state_message()   # dicts (protocol.pack them)

Time: the sim clock counts physics steps of 1 ms; ``time_ns`` = steps * 1e6. Frame k is due at
round(k * 1e9 / rate_hz) ns of sim time; ``camera_period_step`` steps until the next one. Message
stamps (``stamp_ns``) are the sim time in the lockstep clock; in realtime the wall-clock instant the sim
time stands for (``start_wall_clock``). Commands take effect ``[rig] command_latency_s`` after their stamp
(``receive_command``), realised in the camera frame the robot believes (``[rig] mount_*``).
"""

from __future__ import annotations

import bisect
import os
import tempfile
import time
from collections.abc import Callable

import mujoco
import numpy as np

from common.errors import DecodeError
from common.modes import Clock
from common.rig import mount_error, twist_through_mount
from common.scenario import Scenario
from common.tags import matrix_to_quat
from common.wire import protocol
from robot_sim.controller import ControllerGains, VelocityController
from robot_sim.model import N_JOINTS, build_model
from robot_sim.truth import distances, project_corners
from robot_sim.watchdog import (
    STOPPED_SPEED,
    WATCHDOG_OK,
    WATCHDOG_STOPPED,
    WATCHDOG_STOPPING,
    Command,
    Watchdog,
    command_gate,
)
from robot_sim.world import World

STEP_NS = 1_000_000  # physics step [ns]


class Simulation:
    def __init__(self, scenario: Scenario, clock: str = "lockstep", textures: bool = False):
        if clock not in Clock.values():
            raise ValueError(f"clock must be lockstep or realtime, got {clock!r}")
        self.scenario = scenario
        self.clock = clock
        self.intr = scenario.intrinsics
        self.world = World(scenario.tags)
        cam = scenario.camera
        # textures (real tag36h11 images on the tags) only matter for MuJoCo rendering (robot_sim/render.py)
        tex_dir = os.path.join(tempfile.gettempdir(), "sightline-tag-textures") if textures else None
        self.model = build_model(
            self.world.mjcf(textured=textures),
            self.intr,
            assets=self.world.mjcf_assets(tex_dir),
            offscreen=(max(cam.width, 1280), max(cam.height, 720)),
            mount=scenario.robot.camera_mount,
        )
        self.data = mujoco.MjData(self.model)
        q0 = np.asarray(scenario.robot.q0, dtype=float)
        self.data.qpos[:N_JOINTS] = q0
        mujoco.mj_forward(self.model, self.data)
        self.controller = VelocityController(
            self.model, self.data, gains=ControllerGains(gain=scenario.robot.gain), posture=q0
        )
        self.controller.hold(q0)
        r = scenario.robot
        self.gate, self.watchdog = command_gate(r), Watchdog(r.watchdog_s)
        self.steps = 0
        self.frame_index = 0  # frames published so far
        self.dropouts = 0
        self.events: list[dict] = []  # pending robot/events bodies (service drains them)
        self._mocap = [int(self.model.body(f"tag{i}").mocapid[0]) for i in self.world.ids]
        self._site = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, "camera")
        self._kin_step = -1
        self._target_index = self.world.ids.index(0)
        self.duration_ns = int(round(scenario.duration_s * 1e9))
        # rig model (common/rig.py): a command stamped t reaches the robot at t + command latency, and the
        # robot realises it in the camera frame it *believes* (hand-eye calibration error)
        self.command_latency_ns = int(round(scenario.rig.command_latency_s * 1e9))
        self.mount_error = mount_error(scenario.rig, scenario.seed)
        self._in_flight: list[tuple[int, int, dict]] = []  # (due stamp_ns, arrival order, message)
        self._wall_epoch_ns: int | None = None  # realtime: wall time of sim time 0 (start_wall_clock)
        self.realtime_slips = 0  # realtime: times the sim fell too far behind the wall clock
        self.realtime_slipped_ns = 0
        self._arrivals = 0
        self.last_applied: dict | None = (
            None  # {seq, stamp_ns, frame_stamp_ns, applied_ns} of the last command
        )

    # --- clocks --------------------------------------------------------------------------------
    @property
    def time_ns(self) -> int:
        return self.steps * STEP_NS

    @property
    def time_s(self) -> float:
        return self.steps * 1e-3

    @property
    def finished(self) -> bool:
        return self.time_ns >= self.duration_ns

    def stamp_ns(self) -> int:
        """The stamp of the current sim instant [ns]: sim time (lockstep); realtime: the wall-clock instant
        it stands for (wall time at the start of pacing + sim time), so a robot that fell behind and
        catches up stamps, and applies commands at, the instants they belong to."""
        if self.clock == Clock.LOCKSTEP:
            return self.time_ns
        return time.time_ns() if self._wall_epoch_ns is None else self._wall_epoch_ns + self.time_ns

    def start_wall_clock(self) -> None:
        """Realtime: from now on sim time t stands for wall time (now + t - current sim time)."""
        self._wall_epoch_ns = time.time_ns() - self.time_ns

    def slip_wall_clock(self, slip_ns: int) -> None:
        """Realtime: the sim could not keep up; ``slip_ns`` of wall time pass without sim time (counted)."""
        if self._wall_epoch_ns is not None:
            self._wall_epoch_ns += int(slip_ns)
        self.realtime_slips += 1
        self.realtime_slipped_ns += int(slip_ns)

    def frame_due_ns(self, k: int) -> int:
        return int(round(k * 1e9 / self.scenario.camera.rate_hz))

    # --- commands ------------------------------------------------------------------------------
    def set_command(self, twist, now: float | None = None) -> bool:
        """Apply a camera-frame twist [m/s, rad/s] (in-process path). Invalid ones are counted, not applied."""
        reason = self.gate.check_twist(list(np.asarray(twist, dtype=float).ravel()))
        if reason is not None:
            self.gate.count(f"rejected_{reason}")
            self._event("command_rejected", reason)
            return False
        self.gate.counters["accepted"] += 1
        self._apply(np.asarray(twist, dtype=float), self.time_s if now is None else now)
        return True

    def handle_command(
        self, payload: bytes | dict, now_ns: int | None = None
    ) -> tuple[Command | None, str | None]:
        """Validate a control/cmd message (raw msgpack or decoded map) and apply it if valid."""
        now = self.stamp_ns() if now_ns is None else now_ns
        if isinstance(payload, dict):
            cmd, reason = self.gate.accept(payload, now)
        else:
            cmd, reason = self.gate.accept_payload(payload, now)
        if cmd is None:
            self._event("command_rejected", reason)
            return None, reason
        self._apply(np.asarray(cmd.twist), self.time_s)
        self.last_applied = {
            "seq": cmd.seq,
            "stamp_ns": cmd.stamp_ns,
            "frame_stamp_ns": cmd.frame_stamp_ns,
            "applied_ns": self.stamp_ns(),
        }
        return cmd, None

    def receive_command(self, payload: bytes | dict) -> None:
        """A control/cmd message arrived: it takes effect ``command_latency`` after its stamp (at once if
        that has passed, or if it has no usable stamp: then it is validated, and rejected, right now)."""
        msg = payload
        if not isinstance(msg, dict):
            try:
                msg = protocol.unpack(payload)
            except DecodeError:
                self.handle_command(payload)  # counted as malformed
                return
        stamp = msg.get("stamp_ns") if isinstance(msg, dict) else None
        if not isinstance(msg, dict):
            self.handle_command(payload)  # not a command map: rejected (bad_field) and counted
            return
        if not isinstance(stamp, int) or isinstance(stamp, bool):
            self.handle_command(msg)
            return
        if self.command_latency_ns == 0 and self.clock == Clock.LOCKSTEP:
            self.handle_command(msg)
            return
        # realtime: never before its stamp either (a robot catching up applies it at its own instant)
        due = stamp + self.command_latency_ns
        if due <= self.stamp_ns():
            self.handle_command(msg)
            return
        self._arrivals += 1
        bisect.insort(self._in_flight, (due, self._arrivals, msg), key=lambda e: (e[0], e[1]))

    def _deliver_due(self) -> None:
        now = self.stamp_ns()
        while self._in_flight and self._in_flight[0][0] <= now:
            due, _, msg = self._in_flight.pop(0)
            self.handle_command(msg, now_ns=due)

    def _apply(self, twist: np.ndarray, t_s: float) -> None:
        self.watchdog.feed(t_s)
        self.controller.track(twist_through_mount(twist, self.mount_error))

    def count_dropout(self) -> None:
        self.dropouts += 1
        self._event("dropout", f"no command for frame {self.frame_index - 1}")

    def _event(self, name: str, detail) -> None:
        self.events.append({"t": self.time_s, "stamp_ns": self.stamp_ns(), "event": name, "detail": detail})

    # --- stepping ------------------------------------------------------------------------------
    def step(self, n: int = 1) -> None:
        """Advance n physics steps of 1 ms (watchdog checked every step)."""
        m, d, ctl, wd = self.model, self.data, self.controller, self.watchdog
        for _ in range(n):
            if self._in_flight:
                self._deliver_due()
            if wd.state == WATCHDOG_OK:
                if wd.expired(self.time_s):
                    ctl.brake()
                    self._event("watchdog_trip", f"no valid command for {wd.timeout_s:.3f} s")
            elif wd.state == WATCHDOG_STOPPING and float(np.max(np.abs(d.qvel[:N_JOINTS]))) < STOPPED_SPEED:
                wd.mark_stopped()
                ctl.hold()
            mujoco.mj_step1(m, d)
            d.ctrl[:N_JOINTS] = ctl.compute()
            mujoco.mj_step2(m, d)
            self.steps += 1

    def camera_period_step(self, on_step: Callable[[Simulation], None] | None = None) -> int:
        """Step to the next camera frame time; ``on_step(sim)`` after each physics step. Returns steps."""
        k = int(self.time_ns * self.scenario.camera.rate_hz // 1e9)
        while self.frame_due_ns(k) <= self.time_ns:
            k += 1
        due = self.frame_due_ns(k)
        n = 0
        while self.time_ns < due:
            self.step(1)
            n += 1
            if on_step is not None:
                on_step(self)
        return n

    # --- state snapshots -----------------------------------------------------------------------
    def _kinematics(self) -> None:
        """Site poses of the *current* qpos (after mj_step2 they lag one step)."""
        if self._kin_step != self.steps:
            mujoco.mj_kinematics(self.model, self.data)
            self._kin_step = self.steps

    def camera_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """(p_world_cam [m], R_world_cam) of the camera (OpenCV axes)."""
        self._kinematics()
        return self.data.site_xpos[self._site].copy(), self.data.site_xmat[self._site].reshape(3, 3).copy()

    def sync_mocap(self) -> None:
        """Move the tag mocap bodies to their poses at the current time (for rendering)."""
        P = self.world.positions(self.time_s)
        for k, mid in enumerate(self._mocap):
            self.data.mocap_pos[mid] = P[k]

    def image_truth(self) -> tuple[np.ndarray, np.ndarray, list[float]]:
        """((T,4,2) px, (T,4) depth m, distances px per occluder) at the current time."""
        p, R = self.camera_pose()
        i = self.intr
        uv, z = project_corners(self.world.corners(self.time_s), p, R, i.fx, i.fy, i.cx, i.cy)
        return uv, z, distances(uv, z, self._target_index)

    # --- messages (dicts; the service packs them) ----------------------------------------------
    def world_message(self) -> dict:
        """robot/world: what the edge renders. Counts as frame ``seq``."""
        p, R = self.camera_pose()
        self.sync_mocap()
        msg = {
            "seq": self.frame_index,
            "t": self.time_s,
            "stamp_ns": self.stamp_ns(),
            "clock": self.clock,
            "intrinsics": self.intr.to_dict(),
            "camera": {"p": p.tolist(), "q": matrix_to_quat(R).tolist()},
            "tags": self.world.tag_message(self.time_s),
            "target_id": 0,
        }
        self.frame_index += 1
        return msg

    def truth_message(self) -> dict:
        uv, z, dist = self.image_truth()
        ids = [str(i) for i in self.world.ids]
        occ = [i for i in ids if i != "0"]
        return {
            "t": self.time_s,
            "stamp_ns": self.stamp_ns(),
            "tags": {i: uv[k].tolist() for k, i in enumerate(ids)},
            "depth": {i: z[k].tolist() for k, i in enumerate(ids)},
            "distances": dict(zip(occ, dist, strict=True)),
            "target_id": 0,
        }

    def counters(self) -> dict:
        c = dict(self.gate.counters)
        c["watchdog_trips"] = self.watchdog.trips
        c["dropouts"] = self.dropouts
        if self.clock == "realtime":
            c["realtime_slips"] = self.realtime_slips
            c["realtime_slipped_ms"] = round(self.realtime_slipped_ns * 1e-6, 3)
        return c

    def state_message(self) -> dict:
        p, R = self.camera_pose()
        d, ctl = self.data, self.controller
        tracking = self.watchdog.state == WATCHDOG_OK
        return {
            "t": self.time_s,
            "stamp_ns": self.stamp_ns(),
            "q": d.qpos[:N_JOINTS].tolist(),
            "dq": d.qvel[:N_JOINTS].tolist(),
            "tau": ctl.tau.tolist(),
            "camera": {"p": p.tolist(), "q": matrix_to_quat(R).tolist()},
            "camera_twist": ctl.measured_cam.tolist(),
            "applied_twist": ctl.twist_cam.tolist() if tracking else [0.0] * 6,
            "watchdog": self.watchdog.state,
            "counters": self.counters(),
            "last_command": self.last_applied,
        }


__all__ = ["Simulation", "STEP_NS", "WATCHDOG_OK", "WATCHDOG_STOPPED", "WATCHDOG_STOPPING"]
