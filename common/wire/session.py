"""Zenoh session configuration shared by every service.

One argument helper, as in the zenoh-python examples: ``-m/--mode``, ``-e/--connect``, ``-l/--listen``,
``-c/--config``, plus ``--robot-id`` (the key namespace). Multicast scouting is off unless asked for:
on a shared lab network we want explicit endpoints, not discovery of whoever is around.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import socket
import threading
from collections.abc import Callable, Sequence

from common.errors import TransportError
from common.wire.keys import DEFAULT_ROBOT_ID, Keys

# Lower per-sample latency on small machines: hand rx/tx work to the app thread (measured on this
# 2-core machine: 72-byte RTT ~340 us -> ~190 us). Only set when the user has not set it.
LOW_LATENCY_RUNTIME = (
    "(rx: (handover: app), acc: (handover: app), app: (worker_threads: 1), "
    "tx: (handover: app), net: (handover: app))"
)


def add_zenoh_args(parser: argparse.ArgumentParser) -> None:
    """Add the standard Zenoh flags and ``--robot-id`` to a parser."""
    g = parser.add_argument_group("zenoh")
    g.add_argument("-m", "--mode", choices=("peer", "client", "router"), default=None, help="session mode")
    g.add_argument(
        "-e", "--connect", action="append", default=[], metavar="ENDPOINT", help="endpoint to connect to"
    )
    g.add_argument(
        "-l", "--listen", action="append", default=[], metavar="ENDPOINT", help="endpoint to listen on"
    )
    g.add_argument("-c", "--config", default=None, metavar="FILE", help="Zenoh JSON5 configuration file")
    g.add_argument("--multicast", action="store_true", help="enable multicast scouting (off by default)")
    parser.add_argument(
        "--robot-id", default=DEFAULT_ROBOT_ID, help="robot namespace: sightline/<robot-id>/..."
    )


def build_config(
    mode: str | None = None,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    config_file: str | None = None,
    multicast: bool = False,
):
    """Build a ``zenoh.Config``. Explicit arguments override the file's values."""
    import zenoh

    try:
        conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    except Exception as exc:
        raise TransportError(f"cannot load Zenoh config {config_file!r}: {exc}") from None
    try:
        if mode:
            conf.insert_json5("mode", json.dumps(mode))
        if connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
        if listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
        if not config_file or multicast:
            conf.insert_json5("scouting/multicast/enabled", "true" if multicast else "false")
    except Exception as exc:
        raise TransportError(f"bad Zenoh setting: {exc}") from None
    return conf


def config_from_args(args: argparse.Namespace):
    """``zenoh.Config`` from the parsed standard flags."""
    return build_config(args.mode, args.connect, args.listen, args.config, getattr(args, "multicast", False))


def keys_from_args(args: argparse.Namespace) -> Keys:
    return Keys(getattr(args, "robot_id", DEFAULT_ROBOT_ID))


def set_low_latency_runtime() -> None:
    """Set ZENOH_RUNTIME for low latency unless the user set it. Call before the first zenoh.open."""
    os.environ.setdefault("ZENOH_RUNTIME", LOW_LATENCY_RUNTIME)


def network_thread_callback(fn: Callable):
    """A subscriber handler that runs ``fn(sample)`` on Zenoh's network thread (no extra thread hop).

    zenoh-python runs a plain Python callable on a callback thread of its own: the network thread queues
    the sample and wakes that thread, one more wake-up per sample (15-50 us on a small VM; see
    ``sightline bench transport --receiver``). ``Callback(..., indirect=False)`` calls ``fn`` on the
    network thread instead. Costs: that thread waits for the GIL while another Python thread holds it
    (up to ``sys.getswitchinterval()``, 5 ms), which delays every other sample of the session; so ``fn``
    must be short (copy the payload, hand it on) and the process must not run long GIL-holding loops.

    The network thread is not a Python thread: without care each call creates and destroys a Python
    thread state (strace: gettid, mmap, munmap per sample). On its first call on a thread the wrapper
    takes one extra PyGILState_Ensure that is never released, so the thread state lives as long as the
    process (one per network thread).
    """
    import zenoh

    kept = threading.local()

    def on_network_thread(sample) -> None:
        if not getattr(kept, "done", False):
            ctypes.pythonapi.PyGILState_Ensure()  # balanced by nothing, on purpose: see the docstring
            kept.done = True
        fn(sample)

    return zenoh.handlers.Callback(on_network_thread, indirect=False)


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A currently free TCP port on ``host`` (for spawning local services on loopback)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]
