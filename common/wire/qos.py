"""Zenoh QoS of a run's data publishers (robot/world, truth, state, events; perception features and diag;
control diag), chosen by the run's clock.

* realtime: congestion control DROP, Zenoh's default for ``put``: a sample that cannot be queued within
  Zenoh's ``wait_before_drop`` (1 ms) is dropped, so a slow subscriber (a monitor, a recorder) never
  stalls the robot's 1 kHz loop or the edge; freshness beats completeness, and the subscribers count what
  they missed.
* lockstep: congestion control BLOCK. A lockstep run must be a function of the scenario and seed alone,
  and a dropped sample changes it: a dropped robot/truth sample changes the monitor's summary, a dropped
  frame becomes a dropout. On a loaded 2-core machine Zenoh's TX thread is off the CPU for longer than
  1 ms often enough that DROP lost samples there; BLOCK waits for it instead. Lockstep has no deadline
  to miss, so waiting costs only wall time. The wait is bounded by Zenoh's ``wait_before_close`` (5 s by
  default): a peer stalled for longer is disconnected, which the run then reports as missing samples.

control/cmd is BLOCK on both clocks (control_host/service.py): a command is never dropped on the sender.
"""

from __future__ import annotations

from common.modes import Clock


def data_qos(clock: str) -> dict:
    """Keyword arguments for ``declare_publisher`` of a data key under ``clock`` (lockstep | realtime)."""
    import zenoh

    if clock == Clock.LOCKSTEP:
        return {"congestion_control": zenoh.CongestionControl.BLOCK}
    if clock == Clock.REALTIME:
        return {"congestion_control": zenoh.CongestionControl.DROP}
    raise ValueError(f"clock must be one of {', '.join(Clock.values())}, got {clock!r}")
