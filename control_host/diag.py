"""The control/diag message of one feature frame (docs/protocol.md, "control"): what the core did and why.

A frozen record the core fills once per frame and ``to_wire`` turns into the msgpack map the service
publishes. The wire fields and their order are a contract (the monitor, the summary, the Foxglove
export, ``sightline rerun`` and the shipped bags read them): a field that is ``None`` here and is not in
``ALWAYS`` is absent on the wire (e.g. ``seen`` of a dropped frame, ``mpc_status`` of a frame that got
no new MPC solve), as it was before this record existed.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields, replace

import numpy as np

# present on every core diag, even when None (``mpc_ms``/``cbf_ms``: nil = no solve for this frame)
ALWAYS = frozenset({"t", "stamp_ns", "frame_stamp_ns", "controller", "mpc_ms", "cbf_ms", "flags"})
# present together once the service has sent a command (``published_ns`` may then be nil: no attachment)
LATENCY = ("published_ns", "received_ns", "command_ns")


def vec(x) -> tuple[float, ...]:
    """A twist or any array as plain floats (msgpack/JSON)."""
    return tuple(float(v) for v in np.asarray(x, dtype=float).reshape(-1))


@dataclass(frozen=True)
class ControlDiag:
    """One frame's diagnostics; the field order is the wire order."""

    t: float  # capture time of the frame [s]
    stamp_ns: int  # "now": when the core answered (lockstep: sim time) [ns]
    frame_stamp_ns: int  # capture time of the frame [ns]
    controller: str  # hierarchical | mpc | ibvs | ibvs-cbf
    seen: tuple[int, ...] | None = None  # tag ids measured in the frame (None: dropped before that)
    duplicate_ids: tuple[int, ...] | None = None  # scenario ids reported twice (None: none)
    camera_pose_stamp_ns: int | None = None  # robot/state stamp of the pose used [ns]; -1: dead-reckoned
    executed_twist: tuple[float, ...] | None = None  # camera twist the EKF was propagated with [m/s, rad/s]
    executed_twist_source: str | None = None  # measured (robot/state poses) | modelled (commands sent)
    # newest robot/state at answer time whose measured motion since the capture the prediction used [ns]
    motion_pose_stamp_ns: int | None = None
    unseen: Mapping[str, str] | None = None  # {tag id: covered_by:<id> | out_of_view | missed}
    known: tuple[int, ...] | None = None  # ids in the object map
    latency_ms: float | None = None  # now - capture [ms]
    predicted_ms: float | None = None  # how far past the capture the CBF's features were predicted [ms]
    mpc_status: str | None = None  # status of the MPC solve that finished for this frame
    mpc_iterations: int | None = None  # its iterations
    h: Mapping[str, float] | None = None  # h_j of eq. (32) per tracked occluder [px^2]
    active: tuple[str, ...] | None = None  # occluder ids whose CBF row is tight
    v_mpc: tuple[float, ...] | None = None  # latest V(0|k) (no MPC: the nominal) [m/s, rad/s]
    v_nominal: tuple[float, ...] | None = None  # nominal twist [m/s, rad/s]
    v_cbf: tuple[float, ...] | None = None  # CBF-QP output [m/s, rad/s]
    twist: tuple[float, ...] | None = None  # command sent [m/s, rad/s]
    mpc_ms: float | None = None  # MPC solve time if a solve finished for this frame [ms]
    cbf_ms: float | None = None  # CBF-QP time where the filter is in the loop [ms]
    flags: tuple[str, ...] = ()  # as control/cmd's flags (stale_frame / out_of_order when dropped)
    published_ns: int | None = None  # the edge's publish time (attachment) [ns]
    received_ns: int | None = None  # when the frame reached the service [ns]
    command_ns: int | None = None  # when the command was published [ns]

    def replace(self, **changes) -> ControlDiag:
        return replace(self, **changes)

    def with_latency(self, published_ns: int | None, received_ns: int, command_ns: int) -> ControlDiag:
        """The service's latency breakdown of an answered frame (the monitor's ``latency_ms``)."""
        return replace(
            self, published_ns=published_ns, received_ns=int(received_ns), command_ns=int(command_ns)
        )

    def to_wire(self) -> dict:
        """The msgpack/JSON map: plain lists, dicts and numbers, fields as documented in docs/protocol.md."""
        out: dict = {}
        latency = self.command_ns is not None
        for f in fields(self):
            value = getattr(self, f.name)
            if value is None and f.name not in ALWAYS and not (latency and f.name in LATENCY):
                continue
            if isinstance(value, tuple):
                value = list(value)
            elif isinstance(value, Mapping):
                value = dict(value)
            out[f.name] = value
        return out
