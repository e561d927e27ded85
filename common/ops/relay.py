"""A user-space relay that impairs a link: delay, jitter, reordering, duplication, loss (UDP or TCP).

The kernel here has no netem, so the feature path of the namespaced hosts goes through this relay:
the edge connects to the relay, the relay to the control host. Forward direction (client -> upstream)
is impaired; the reverse direction (keep-alives, replies) is passed through at once.

UDP: each datagram is scheduled at ``now + delay + U(-jitter, +jitter)`` [ms] independently, so jitter
larger than the packet spacing reorders; ``reorder_pct`` additionally holds a packet back by an extra
``delay`` so it lands after its successors; ``duplicate_pct`` sends a second copy 1 ms later.
TCP: a byte stream cannot be reordered, so each chunk is delivered at ``max(previous, now + delay +
jitter)`` (delay and jitter only).

Run as ``python -m common.ops.relay --proto udp --listen IP:PORT --upstream IP:PORT --delay-ms 20 --jitter-ms 5``.
SIGUSR1 toggles a full cut of the forward direction (everything dropped) for fault injection.
"""

from __future__ import annotations

import argparse
import heapq
import json
import random
import selectors
import signal
import socket
import statistics
import sys
import threading
import time
from dataclasses import dataclass


@dataclass(frozen=True)
class Impairment:
    """What the relay does to the forward direction. Times in [ms], probabilities in [%]."""

    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    reorder_pct: float = 0.0
    duplicate_pct: float = 0.0
    loss_pct: float = 0.0

    def __post_init__(self):
        for name in ("delay_ms", "jitter_ms", "reorder_pct", "duplicate_pct", "loss_pct"):
            v = getattr(self, name)
            if not (v >= 0.0):
                raise ValueError(f"{name} must be >= 0, got {v}")
        if self.jitter_ms > self.delay_ms:
            raise ValueError("jitter_ms must not exceed delay_ms (a packet cannot leave before it arrived)")


def _addr(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    return host, int(port)


class UdpRelay:
    """Relay datagrams from clients on ``listen`` to ``upstream`` with an :class:`Impairment`."""

    def __init__(self, listen: tuple[str, int], upstream: tuple[str, int], imp: Impairment, seed: int = 0):
        self.imp = imp
        self.upstream = upstream
        self.rng = random.Random(seed)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(listen)
        self.listen = self.sock.getsockname()
        self.sel = selectors.DefaultSelector()
        self.sel.register(self.sock, selectors.EVENT_READ, None)
        self._up: dict[tuple[str, int], socket.socket] = {}  # client address -> its upstream socket
        self._heap: list[tuple[float, int, socket.socket, bytes, float]] = []  # (due, n, sock, data, arrived)
        self.held_s: list[float] = []  # per forwarded datagram: arrival -> sent on [s] (the delay it added)
        self._n = 0
        self.cut = False
        self.stats = {"forwarded": 0, "dropped": 0, "duplicated": 0, "reordered": 0, "returned": 0}
        self._stop = threading.Event()

    def _schedule(self, sock: socket.socket, data: bytes, now: float) -> None:
        imp = self.imp
        if self.cut or (imp.loss_pct and self.rng.random() * 100.0 < imp.loss_pct):
            self.stats["dropped"] += 1
            return
        due = now + (imp.delay_ms + self.rng.uniform(-imp.jitter_ms, imp.jitter_ms)) * 1e-3
        if imp.reorder_pct and self.rng.random() * 100.0 < imp.reorder_pct:
            due += max(imp.delay_ms, 1.0) * 1e-3
            self.stats["reordered"] += 1
        copies = [due]
        if imp.duplicate_pct and self.rng.random() * 100.0 < imp.duplicate_pct:
            copies.append(due + 1e-3)
            self.stats["duplicated"] += 1
        for t in copies:
            self._n += 1
            heapq.heappush(self._heap, (t, self._n, sock, data, now))

    def _upstream_for(self, client: tuple[str, int]) -> socket.socket:
        up = self._up.get(client)
        if up is None:
            up = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            up.connect(self.upstream)
            self.sel.register(up, selectors.EVENT_READ, client)
            self._up[client] = up
        return up

    def serve(self) -> None:
        while not self._stop.is_set():
            now = time.monotonic()
            while self._heap and self._heap[0][0] <= now:
                _, _, sock, data, arrived = heapq.heappop(self._heap)
                try:
                    sock.send(data)
                    self.stats["forwarded"] += 1
                    self.held_s.append(time.monotonic() - arrived)
                except OSError:
                    self.stats["dropped"] += 1
            timeout = 0.05 if not self._heap else max(0.0, self._heap[0][0] - time.monotonic())
            for key, _ in self.sel.select(timeout):
                sock, client = key.fileobj, key.data
                try:
                    if client is None:  # from a client: impaired, towards upstream
                        data, src = sock.recvfrom(65536)
                        self._schedule(self._upstream_for(src), data, time.monotonic())
                    else:  # from upstream: straight back to its client
                        data = sock.recv(65536)
                        self.sock.sendto(data, client)
                        self.stats["returned"] += 1
                except OSError:
                    continue

    def report(self) -> dict:
        """Counters plus the delay the relay really added: hold time per forwarded datagram [ms]."""
        return {**self.stats, "held_ms": held_stats_ms(self.held_s)}

    def stop(self) -> None:
        self._stop.set()

    def close(self) -> None:
        for s in [self.sock, *self._up.values()]:
            s.close()


class TcpRelay:
    """Relay TCP connections on ``listen`` to ``upstream``, delaying the forward byte stream."""

    def __init__(self, listen: tuple[str, int], upstream: tuple[str, int], imp: Impairment, seed: int = 0):
        self.imp, self.upstream, self.rng = imp, upstream, random.Random(seed)
        self.server = socket.create_server(listen)
        self.listen = self.server.getsockname()
        self.cut = False
        self._stop = threading.Event()

    def serve(self) -> None:
        self.server.settimeout(0.2)
        while not self._stop.is_set():
            try:
                client, _ = self.server.accept()
            except TimeoutError:
                continue
            try:
                up = socket.create_connection(self.upstream, timeout=5.0)
            except OSError:
                client.close()
                continue
            for s in (client, up):
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            threading.Thread(target=self._forward, args=(client, up, True), daemon=True).start()
            threading.Thread(target=self._forward, args=(up, client, False), daemon=True).start()

    def _forward(self, src: socket.socket, dst: socket.socket, impaired: bool) -> None:
        last_due = 0.0
        try:
            while True:
                data = src.recv(65536)
                if not data:
                    break
                if impaired:
                    if self.cut:
                        continue
                    due = (
                        time.monotonic()
                        + (self.imp.delay_ms + self.rng.uniform(-self.imp.jitter_ms, self.imp.jitter_ms))
                        * 1e-3
                    )
                    last_due = max(last_due, due)
                    time.sleep(max(0.0, last_due - time.monotonic()))
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass

    def stop(self) -> None:
        self._stop.set()

    def close(self) -> None:
        self.server.close()


def held_stats_ms(held_s: list[float]) -> dict:
    """min / p10 / p50 / p90 / max of hold times given in [s], in [ms] (None when nothing was held)."""
    if not held_s:
        return {"n": 0, "min": None, "p10": None, "p50": None, "p90": None, "max": None}
    ms = sorted(1e3 * h for h in held_s)
    q = statistics.quantiles(ms, n=10, method="inclusive") if len(ms) > 1 else [ms[0]] * 9
    return {
        "n": len(ms),
        "min": round(ms[0], 3),
        "p10": round(q[0], 3),
        "p50": round(statistics.median(ms), 3),
        "p90": round(q[8], 3),
        "max": round(ms[-1], 3),
    }


def read_report(log_path) -> dict | None:
    """The ``relay stats`` line a relay process printed on exit (its :meth:`UdpRelay.report`), or None."""
    try:
        lines = open(log_path).read().splitlines()
    except OSError:
        return None
    for line in reversed(lines):
        if line.startswith("relay stats "):
            try:
                return json.loads(line[len("relay stats ") :])
            except ValueError:
                return None
    return None


def start_in_thread(relay) -> threading.Thread:
    """Run a relay's ``serve`` loop in a daemon thread (tests); stop it with ``relay.stop()``."""
    t = threading.Thread(target=relay.serve, daemon=True)
    t.start()
    return t


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m common.ops.relay", description=__doc__.splitlines()[0])
    p.add_argument("--proto", choices=("udp", "tcp"), default="udp")
    p.add_argument("--listen", required=True, metavar="IP:PORT")
    p.add_argument("--upstream", required=True, metavar="IP:PORT")
    p.add_argument("--delay-ms", type=float, default=0.0)
    p.add_argument("--jitter-ms", type=float, default=0.0)
    p.add_argument("--reorder-pct", type=float, default=0.0)
    p.add_argument("--duplicate-pct", type=float, default=0.0)
    p.add_argument("--loss-pct", type=float, default=0.0)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    imp = Impairment(a.delay_ms, a.jitter_ms, a.reorder_pct, a.duplicate_pct, a.loss_pct)
    cls = UdpRelay if a.proto == "udp" else TcpRelay
    relay = cls(_addr(a.listen), _addr(a.upstream), imp, a.seed)

    def toggle_cut(*_):
        relay.cut = not relay.cut
        print(f"relay cut={relay.cut}", flush=True)

    signal.signal(signal.SIGUSR1, toggle_cut)
    signal.signal(signal.SIGTERM, lambda *_: relay.stop())
    print(f"relay {a.proto} {relay.listen} -> {a.upstream} {imp}", flush=True)
    try:
        relay.serve()
    except KeyboardInterrupt:
        pass
    finally:
        relay.close()
        if isinstance(relay, UdpRelay):
            print(f"relay stats {json.dumps(relay.report())}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
