"""Pause, resume and step a running replay: the shared state, the terminal keys and a Zenoh queryable.

:class:`ReplayControl` is what the replay loop consults between samples; two front ends drive it:

- :class:`KeyboardControl`: on a terminal (stdin is a TTY), ``space`` pauses/resumes, ``s`` (or ``.``)
  publishes the next sample while paused, ``q`` stops. The terminal is put in cbreak mode and restored.
- :class:`QueryableControl`: the Zenoh queryable ``sightline/<robot_id>/replay/control``; the selector's
  ``cmd`` parameter (or the query payload) is ``pause``, ``resume``, ``toggle``, ``step`` (``n=<k>``
  samples, default 1), ``stop`` or ``status``; every reply is the JSON status
  ``{paused, published, total, position_s, stopped}``.
"""

from __future__ import annotations

import json
import select
import sys
import threading
from dataclasses import dataclass

from common.errors import InvalidArgumentError

COMMANDS = ("pause", "resume", "toggle", "step", "stop", "status")


@dataclass
class ReplayProgress:
    published: int = 0  # samples published so far in this pass
    total: int = 0  # samples in the pass
    position_s: float = 0.0  # timeline position of the last published sample from the window start [s]


class ReplayControl:
    """Thread-safe pause/step/stop state. ``wait(timeout)`` sleeps until the timeout or a change."""

    def __init__(self, start_paused: bool = False, stop: threading.Event | None = None):
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self.paused = bool(start_paused)
        self.stop_event = stop or threading.Event()
        self._steps = 0
        self.progress = ReplayProgress()

    @property
    def stopped(self) -> bool:
        return self.stop_event.is_set()

    def command(self, cmd: str, n: int = 1) -> dict:
        """Apply one of :data:`COMMANDS`; returns the status. Raises InvalidArgumentError."""
        if cmd not in COMMANDS:
            raise InvalidArgumentError("cmd", f"expected one of {', '.join(COMMANDS)}, got {cmd!r}")
        if cmd == "step" and n < 1:
            raise InvalidArgumentError("n", f"step count must be >= 1, got {n}")
        with self._lock:
            if cmd == "pause":
                self.paused = True
            elif cmd == "resume":
                self.paused = False
            elif cmd == "toggle":
                self.paused = not self.paused
            elif cmd == "step":
                self.paused = True
                self._steps += n
            elif cmd == "stop":
                self.stop_event.set()
        self._wake.set()
        return self.status()

    def take_step(self) -> bool:
        """True (and one step used) if a step was requested while paused."""
        with self._lock:
            if self._steps > 0:
                self._steps -= 1
                return True
            return False

    def wait(self, timeout_s: float) -> bool:
        """Sleep up to ``timeout_s`` [s]; True if woken by a command or stop."""
        woke = self._wake.wait(timeout_s)
        self._wake.clear()
        return woke or self.stopped

    def wake(self) -> None:
        self._wake.set()

    def status(self) -> dict:
        p = self.progress
        return {
            "paused": self.paused,
            "published": p.published,
            "total": p.total,
            "position_s": round(p.position_s, 6),
            "stopped": self.stopped,
        }


class QueryableControl:
    """The Zenoh queryable front end of a :class:`ReplayControl` (see the module doc)."""

    def __init__(self, session, key: str, control: ReplayControl):
        self.key, self.control = key, control
        self._q = session.declare_queryable(key, self._on_query)

    def _on_query(self, query) -> None:
        params = query.parameters
        cmd = params.get("cmd") if params is not None else None
        if not cmd and query.payload is not None:
            cmd = query.payload.to_bytes().decode("utf-8", "replace").strip()
        try:
            n = int(params.get("n", "1") or 1) if params is not None else 1
            status = self.control.command(cmd or "status", n)
        except (InvalidArgumentError, ValueError) as exc:
            query.reply_err(json.dumps({"error": str(exc)}))
            return
        query.reply(self.key, json.dumps(status))

    def close(self) -> None:
        try:
            self._q.undeclare()
        except Exception:  # already gone with the session
            pass


class KeyboardControl:
    """Terminal keys for a :class:`ReplayControl`; does nothing unless stdin is a TTY."""

    HELP = "keys: space = pause/resume, s = step one sample (paused), q = stop"

    def __init__(self, control: ReplayControl, stream=None):
        self.control = control
        self.stream = stream or sys.stdin
        self._thread: threading.Thread | None = None
        self._saved = None
        self._done = threading.Event()

    def start(self) -> bool:
        try:
            if not self.stream.isatty():
                return False
            import termios
            import tty

            fd = self.stream.fileno()
            self._saved = termios.tcgetattr(fd)
            tty.setcbreak(fd)
        except (OSError, ValueError, ImportError):  # no terminal control here: the queryable remains
            return False
        self._thread = threading.Thread(target=self._read, name="replay-keys", daemon=True)
        self._thread.start()
        print(self.HELP, file=sys.stderr, flush=True)
        return True

    def _read(self) -> None:
        fd = self.stream.fileno()
        import os

        while not self._done.is_set() and not self.control.stopped:
            ready, _, _ = select.select([fd], [], [], 0.1)
            if not ready:
                continue
            ch = os.read(fd, 1).decode("utf-8", "replace")
            if ch == " ":
                self.control.command("toggle")
            elif ch in ("s", "."):
                self.control.command("step")
            elif ch in ("q", "\x03"):
                self.control.command("stop")

    def close(self) -> None:
        self._done.set()
        if self._thread is not None:
            self._thread.join(1.0)
        if self._saved is not None:
            import termios

            termios.tcsetattr(self.stream.fileno(), termios.TCSADRAIN, self._saved)
            self._saved = None
