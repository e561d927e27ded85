"""``sightline router``: a Zenoh router for sites that want one (a Python session in router mode).

There is no ``zenohd`` from pip or apt, so the router is this process. It logs who connects and leaves
(transport events: Zenoh id, mode, link, TLS certificate name) and which Sightline services come alive
or go away (liveliness tokens under ``sightline/*/alive/*``). With no ``-l`` and no ``-c`` it listens on
``tcp/0.0.0.0:7447`` and ``udp/0.0.0.0:7447`` (commands and the best-effort feature link).
"""

from __future__ import annotations

import argparse
import logging
import threading
import time

from common.errors import TransportError
from common.lifecycle import stop_on_signals
from common.wire.session import add_zenoh_args, build_config

log = logging.getLogger("sightline.router")

DEFAULT_LISTEN = ("tcp/0.0.0.0:7447", "udp/0.0.0.0:7447")
ALIVE_KEYS = "sightline/*/alive/*"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_zenoh_args(parser)
    parser.add_argument(
        "--duration", type=float, default=None, metavar="S", help="exit after S seconds (tests)"
    )


def _link_text(session, zid) -> str:
    links = [lk for lk in session.info.links() if str(lk.zid) == str(zid)]
    parts = []
    for lk in links:
        who = f" cert={lk.auth_identifier}" if lk.auth_identifier else ""
        parts.append(f"from {lk.dst} on {lk.src}{who}")
    return ", ".join(parts) or "no link"


def open_router(args: argparse.Namespace):
    """Open the router session from the standard flags (mode forced to router)."""
    import zenoh

    listen = list(args.listen) or ([] if args.config else list(DEFAULT_LISTEN))
    conf = build_config("router", args.connect, listen, args.config, getattr(args, "multicast", False))
    try:
        return zenoh.open(conf)
    except Exception as exc:
        raise TransportError(f"cannot start the router: {exc}") from None


def run(args: argparse.Namespace) -> int:
    import zenoh

    if log.getEffectiveLevel() > logging.INFO:
        log.setLevel(logging.INFO)  # who connects is the router's output, not debug noise
    stop = threading.Event()
    stop_on_signals(stop)
    session = open_router(args)
    try:

        def on_transport(event) -> None:
            t = event.transport
            what = "connected" if event.kind == zenoh.SampleKind.PUT else "disconnected"
            log.info("%s: %s %s (%s)", what, t.whatami, t.zid, _link_text(session, t.zid))

        def on_alive(sample) -> None:
            state = "alive" if sample.kind == zenoh.SampleKind.PUT else "gone"
            log.info("service %s: %s", state, sample.key_expr)

        listener = session.info.declare_transport_events_listener(on_transport, history=True)
        alive = session.liveliness().declare_subscriber(ALIVE_KEYS, on_alive, history=True)
        print(f"sightline router {session.zid()} up; listening as configured", flush=True)
        deadline = None if args.duration is None else time.monotonic() + args.duration
        while not stop.is_set():
            if deadline is not None and time.monotonic() >= deadline:
                break
            stop.wait(0.2)
        alive.undeclare()
        listener.undeclare()
    finally:
        session.close()
    return 0
