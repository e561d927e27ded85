"""What every service process shares about its lifecycle: stop cleanly on SIGTERM/SIGINT."""

from __future__ import annotations

import signal


def stop_on_signals(stop, log=None) -> None:
    """Make SIGTERM (systemd, the launcher) and SIGINT (Ctrl-C) set ``stop`` (a threading.Event): every
    service polls it and shuts down cleanly instead of dying mid-message."""

    def on_signal(signum, _frame):
        if log is not None:
            log.info("signal %d: stopping", signum)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
