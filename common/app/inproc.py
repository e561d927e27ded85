"""``sightline run --transport inproc``: the lockstep loop in one process, without Zenoh (Monte Carlo).

The very service classes of a Zenoh run (robot_sim RobotNode + Simulation, perception_edge
PerceptionService + EdgePipeline, control_host ControlNode + ControlCore) and the same RunMonitor, wired
to :class:`LocalBus`, a synchronous in-process stand-in for the part of a Zenoh session they use
(``declare_publisher(...).put``, ``declare_subscriber``, liveliness tokens). A ``put`` calls every
matching subscriber before it returns, so one world message runs the edge, the control and queues the
command before the robot looks for it. Lockstep only: there is nothing to wait for. The same scenario,
seed and rig therefore give the same summary as ``--transport zenoh`` (tests/common/app/test_inproc.py), minus the
wall-clock fields, at a fraction of the cost (no processes, no sockets).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

from common.recording.keymatch import key_matches
from common.recording.monitor import RunMonitor
from common.rig import EdgeLatency
from common.scenario import scenario_for_run
from common.wire.keys import Keys

log = logging.getLogger("sightline.inproc")


class _Bytes:
    __slots__ = ("_b",)

    def __init__(self, b: bytes):
        self._b = bytes(b)

    def to_bytes(self) -> bytes:
        return self._b


class LocalSample:
    __slots__ = ("key_expr", "payload", "attachment", "timestamp")

    def __init__(self, key: str, payload: bytes, attachment: bytes | None):
        self.key_expr = key
        self.payload = _Bytes(payload)
        self.attachment = None if attachment is None else _Bytes(attachment)
        self.timestamp = None


class _Entity:
    def __init__(self, on_undeclare: Callable[[], None] | None = None):
        self._on_undeclare = on_undeclare

    def undeclare(self) -> None:
        if self._on_undeclare is not None:
            self._on_undeclare()
            self._on_undeclare = None


class _Publisher(_Entity):
    def __init__(self, bus: LocalBus, key: str):
        super().__init__()
        self.bus, self.key = bus, key

    def put(self, payload, attachment=None, **_kw) -> None:
        self.bus.deliver(self.key, payload, attachment)


class _Liveliness:
    def declare_token(self, _key) -> _Entity:
        return _Entity()


class LocalBus:
    """Synchronous in-process publish/subscribe with Zenoh's key-expression matching."""

    def __init__(self):
        self._subs: list[tuple[int, str, Callable]] = []
        self._next = 0
        self.delivered = 0

    def declare_publisher(self, key, **_qos) -> _Publisher:
        return _Publisher(self, str(key))

    def declare_subscriber(self, key, handler, **_kw) -> _Entity:
        self._next += 1
        sid = self._next
        self._subs.append((sid, str(key), handler))
        return _Entity(lambda: self._remove(sid))

    def _remove(self, sid: int) -> None:
        self._subs = [s for s in self._subs if s[0] != sid]

    def liveliness(self) -> _Liveliness:
        return _Liveliness()

    def deliver(self, key: str, payload, attachment=None) -> None:
        data = payload if isinstance(payload, (bytes, bytearray)) else bytes(payload)
        att = None if attachment is None else bytes(attachment)
        for _sid, ke, handler in list(self._subs):
            if key_matches(ke, key):
                self.delivered += 1
                handler(LocalSample(key, data, att))

    def close(self) -> None:
        self._subs.clear()


def run_inproc(opts) -> dict:
    """One lockstep run of ``opts`` (common.app.launch.RunOptions) in this process; returns the summary."""
    from control_host.core import ControlCore
    from control_host.service import ControlNode
    from perception_edge.command import make_pipeline
    from perception_edge.delay import DelayedPublisher
    from perception_edge.service import PerceptionService
    from robot_sim.service import RobotNode
    from robot_sim.sim import Simulation

    if opts.clock != "lockstep":
        raise ValueError("--transport inproc runs the lockstep clock only (realtime needs the processes)")
    scenario = scenario_for_run(opts.scenario, opts.seed, opts.rig)
    if opts.duration:
        scenario = scenario.replace(duration_s=float(opts.duration))
    keys = Keys(opts.robot_id)
    t_wall0 = time.monotonic()
    bus = LocalBus()
    monitor = RunMonitor(bus, keys, scenario, opts.controller, opts.perception, "lockstep")
    core = ControlCore(scenario, opts.controller, mpc_threaded=False)
    core.prebuild()
    edge = PerceptionService(
        bus,
        keys,
        make_pipeline(opts.perception, scenario, None),
        delay=DelayedPublisher(EdgeLatency(scenario.rig, scenario.seed), "lockstep"),
    )
    bus.declare_subscriber(keys.robot_world, lambda s: edge._process(s.payload.to_bytes()))
    node = ControlNode(bus, keys, core, "lockstep")
    bus.declare_subscriber(keys.perception_features, lambda s: node.handle(*node._q.get_nowait()))
    sim = Simulation(scenario, clock="lockstep")
    robot = RobotNode(bus, keys, sim, lockstep_timeout_s=0.05)  # answers are queued before it looks
    ended_by = "finished"
    try:
        robot.event(
            "started", {"scenario": scenario.name, "clock": "lockstep", "duration_s": scenario.duration_s}
        )
        robot.spin("lockstep")
    except KeyboardInterrupt:
        ended_by = "interrupted"
    finally:
        edge._publish_diag()
        node.close()
        robot.close()
    extra = {
        "ended_by": ended_by if monitor.finished.is_set() or ended_by != "finished" else "not_finished",
        "services": {},
        "log_dir": None,
        "recording": None,
        "transport": "inproc",
        "seed": scenario.seed,
        "rig": run_rig(scenario),
        "wall_time_s": time.monotonic() - t_wall0,
        "duration_s": scenario.duration_s,
    }
    summary = monitor.summary(extra)
    monitor.close()
    bus.close()
    if opts.summary:
        from common.app.summary_json import write_summary

        write_summary(opts.summary, summary)
    return summary


def run_rig(scenario) -> dict:
    """The rig of a run as a plain dict (summary field ``rig``)."""
    import dataclasses

    return dataclasses.asdict(scenario.rig)
