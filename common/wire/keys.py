"""Zenoh key expressions. Everything lives under ``sightline/<robot_id>/``."""

from __future__ import annotations

import re
from dataclasses import dataclass

from common.errors import InvalidArgumentError

DEFAULT_ROBOT_ID = "fr3"
ROOT = "sightline"
_ID_RE = re.compile(r"^[A-Za-z0-9_\-]+$")


@dataclass(frozen=True)
class Keys:
    """The key expressions of one robot's namespace."""

    robot_id: str = DEFAULT_ROBOT_ID

    def __post_init__(self):
        if not _ID_RE.match(self.robot_id):
            raise InvalidArgumentError("robot_id", f"must match {_ID_RE.pattern}, got {self.robot_id!r}")

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.robot_id}"

    # robot_sim -> everyone
    @property
    def robot_state(self) -> str:  # msgpack, >= 100 Hz
        return f"{self.prefix}/robot/state"

    @property
    def robot_world(self) -> str:  # msgpack, every camera period: what the edge renders
        return f"{self.prefix}/robot/world"

    @property
    def robot_truth(self) -> str:  # msgpack, >= 500 Hz: projected corners + exact distances
        return f"{self.prefix}/robot/truth"

    @property
    def robot_events(self) -> str:  # msgpack, watchdog trips, rejections, run end
        return f"{self.prefix}/robot/events"

    # control_host -> robot_sim
    @property
    def control_cmd(self) -> str:  # msgpack camera twist
        return f"{self.prefix}/control/cmd"

    @property
    def control_diag(self) -> str:  # msgpack diagnostics per CBF step
        return f"{self.prefix}/control/diag"

    # perception_edge -> control_host
    @property
    def perception_features(self) -> str:  # binary: concatenated 72-byte tag records
        return f"{self.prefix}/perception/features"

    @property
    def perception_image(self) -> str:  # msgpack: JPEG camera frames (optional, `--publish-images`)
        return f"{self.prefix}/perception/image"

    @property
    def perception_diag(self) -> str:  # msgpack, ~1 Hz
        return f"{self.prefix}/perception/diag"

    # sightline record / replay
    @property
    def record_trigger(self) -> str:  # any payload: a black-box recorder (--snapshot) writes its buffer
        return f"{self.prefix}/record/trigger"

    @property
    def replay_control(self) -> str:  # queryable of a running replay: ?cmd=pause|resume|step|status
        return f"{self.prefix}/replay/control"

    def liveliness(self, service: str) -> str:
        """Liveliness token key of a service (``robot``, ``perception``, ``control``, ``recorder``)."""
        return f"{self.prefix}/alive/{service}"

    @property
    def all(self) -> str:
        return f"{self.prefix}/**"
