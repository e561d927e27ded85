"""Spawn ``sightline <service>`` subprocesses and stop them cleanly: no orphans, also on Ctrl-C.

Each service runs in its own session (its own process group), so that

* a Ctrl-C on the launcher's terminal is not delivered to the services directly: the launcher decides the
  shutdown order and every service gets SIGTERM (then SIGKILL after a grace period);
* stopping a service stops everything *it* spawned too (``killpg`` on its group);
* if the launcher itself dies (even by SIGKILL) the kernel sends each child SIGTERM
  (``PR_SET_PDEATHSIG``, Linux), so nothing is left running.

Output of each service goes to ``<log_dir>/<name>.log`` (never a pipe: a full pipe would block it).
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:  # runs in the child between fork and exec
    with contextlib.suppress(Exception):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


def sightline_command(service: str, args: Sequence[str] = ()) -> list[str]:
    """argv of ``sightline <service> <args>`` run with this interpreter (no PATH lookup)."""
    return [sys.executable, "-m", "common.app.cli", service, *map(str, args)]


@dataclass
class Service:
    """One spawned service process."""

    name: str
    argv: list[str]
    popen: subprocess.Popen
    log_path: Path
    started_s: float = field(default_factory=time.monotonic)

    @property
    def pid(self) -> int:
        return self.popen.pid

    def alive(self) -> bool:
        return self.popen.poll() is None

    def returncode(self) -> int | None:
        return self.popen.poll()

    def log_tail(self, n_lines: int = 20) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n_lines:])
        except OSError:
            return ""

    def signal_group(self, sig: int) -> None:
        """Send ``sig`` to the service's whole process group (it is its own group leader)."""
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.popen.pid, sig)

    def kill(self) -> None:
        """SIGKILL the service now (used to simulate a crash)."""
        self.signal_group(signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.popen.wait(timeout=5.0)

    def stop(self, grace_s: float = 5.0) -> int | None:
        """SIGTERM, wait up to ``grace_s``, then SIGKILL. Returns the exit code."""
        if self.alive():
            self.signal_group(signal.SIGTERM)
            try:
                self.popen.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                self.signal_group(signal.SIGKILL)
                with contextlib.suppress(subprocess.TimeoutExpired):
                    self.popen.wait(timeout=5.0)
        # reap anything left in the group (a grandchild that ignored SIGTERM)
        self.signal_group(signal.SIGKILL)
        return self.popen.poll()


class ProcessGroup:
    """A set of services started together and stopped together (a context manager).

    ``with ProcessGroup(log_dir) as pg: pg.spawn("robot", [...])`` -- on exit (normal, exception or
    KeyboardInterrupt) every service is stopped in reverse start order.
    """

    def __init__(self, log_dir: str | Path, env: dict[str, str] | None = None):
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.env = {**os.environ, **(env or {})}
        self.services: dict[str, Service] = {}

    def spawn(self, name: str, argv: Sequence[str], env: dict[str, str] | None = None) -> Service:
        if name in self.services and self.services[name].alive():
            raise RuntimeError(f"service {name!r} is already running (pid {self.services[name].pid})")
        log_path = self.log_dir / f"{name}.log"
        log = open(log_path, "ab")  # noqa: SIM115 -- handed to the child; closed right after fork
        try:
            popen = subprocess.Popen(
                list(argv),
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                env={**self.env, **(env or {})},
                start_new_session=True,
                preexec_fn=_die_with_parent,
            )
        finally:
            log.close()
        svc = Service(name, list(argv), popen, log_path)
        self.services[name] = svc
        return svc

    def __getitem__(self, name: str) -> Service:
        return self.services[name]

    def dead(self) -> list[Service]:
        """Services that have exited (for whatever reason)."""
        return [s for s in self.services.values() if not s.alive()]

    def stop_all(self, grace_s: float = 5.0) -> dict[str, int | None]:
        codes = {}
        # Ignore Ctrl-C while stopping so that a second Ctrl-C cannot leave half of them running.
        old = signal.signal(signal.SIGINT, signal.SIG_IGN) if _main_thread() else None
        try:
            for name, svc in reversed(list(self.services.items())):
                codes[name] = svc.stop(grace_s)
        finally:
            if old is not None:
                signal.signal(signal.SIGINT, old)
        return codes

    def __enter__(self) -> ProcessGroup:
        return self

    def __exit__(self, *exc) -> None:
        self.stop_all()


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def pid_alive(pid: int) -> bool:
    """True if a process with this pid exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            state = f.read().rsplit(")", 1)[1].split()[0]
        return state != "Z"
    except (OSError, IndexError):
        return False
