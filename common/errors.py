"""Exception hierarchy. Every error says what failed; catch :class:`SightlineError` for all of them."""

from __future__ import annotations


class SightlineError(Exception):
    """Base of every error Sightline raises on purpose."""


class InvalidArgumentError(SightlineError, ValueError):
    """A public function got an argument of the wrong shape, type or value.

    Attributes:
        argument: name of the offending argument.
        reason: what is wrong with it.
    """

    def __init__(self, argument: str, reason: str):
        self.argument = argument
        self.reason = reason
        super().__init__(f"invalid argument {argument!r}: {reason}")


class DecodeError(SightlineError, ValueError):
    """A wire message could not be decoded. ``reason`` is a short counter key (e.g. ``bad_length``)."""

    def __init__(self, reason: str, detail: str = ""):
        self.reason = reason
        self.detail = detail
        super().__init__(f"decode error [{reason}]" + (f": {detail}" if detail else ""))


class ScenarioError(SightlineError, ValueError):
    """A scenario/configuration file is invalid. ``key`` is the dotted path of the offending key."""

    def __init__(self, key: str, reason: str, source: str = ""):
        self.key = key
        self.reason = reason
        self.source = source
        where = f"{source}: " if source else ""
        super().__init__(f"{where}{key}: {reason}")


class BagError(SightlineError, OSError):
    """An MCAP recording is missing, truncated, corrupt or not a Sightline bag."""

    def __init__(self, path: str, reason: str):
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{path}: {reason}")


class TransportError(SightlineError, RuntimeError):
    """Zenoh session/configuration problems (bad endpoint, bad config file)."""
