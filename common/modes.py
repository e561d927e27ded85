"""The mode names every service and command shares: controllers, clocks, perception modes.

One definition each; the command lines offer ``X.values()`` as their choices and the code compares
with the members (a ``StrEnum`` member equals its string, so JSON, msgpack and the recorded metadata
carry the same names as before).
"""

from __future__ import annotations

from enum import StrEnum


class _Names(StrEnum):
    @classmethod
    def values(cls) -> tuple[str, ...]:
        """The names as plain strings (argparse choices, error messages)."""
        return tuple(m.value for m in cls)

    @classmethod
    def parse(cls, value: str, what: str = ""):
        """The member called ``value``; ValueError naming the valid ones otherwise."""
        try:
            return cls(value)
        except ValueError:
            raise ValueError(
                f"{what or cls.__name__.lower()} must be one of {', '.join(cls.values())}, got {value!r}"
            ) from None


class Controller(_Names):
    """What the control host runs (Fig. 1): the hierarchy, the paper's MPC baseline, IBVS with or without the CBF."""

    HIERARCHICAL = "hierarchical"  # MPC (19) nominal, CBF-QP (37) filter: the paper
    MPC = "mpc"  # V(0|k) of the MPC sent directly: the paper's baseline
    IBVS = "ibvs"  # V = -lambda L^+ e, blind to occluders
    IBVS_CBF = "ibvs-cbf"  # IBVS filtered by the same CBF-QP

    @property
    def uses_mpc(self) -> bool:
        return self in (Controller.HIERARCHICAL, Controller.MPC)

    @property
    def uses_cbf(self) -> bool:
        """The CBF-QP filters the command (in the other modes h_j is still reported)."""
        return self in (Controller.HIERARCHICAL, Controller.IBVS_CBF)


class Clock(_Names):
    """How time advances: lockstep (sim time, one frame answered before the next) or wall clock."""

    LOCKSTEP = "lockstep"
    REALTIME = "realtime"


class Perception(_Names):
    """What the edge publishes: detections in rendered camera frames, or exact projections of the truth."""

    RENDERED = "rendered"
    SYNTHETIC = "synthetic"
