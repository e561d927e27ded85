"""Separate hosts on one machine: network namespaces, veth pairs and a bridge (Linux, root).

``NetnsLab(("edge", "control", "robot"))`` makes one namespace per role, each with one interface
``eth0`` (a veth pair whose other end is on a bridge in the root namespace) and its own IP; the root
namespace gets the bridge's IP (it hosts the user-space relay of common/ops/relay.py and the monitor).
A service runs inside its host with :meth:`NetnsLab.exec_argv` (``ip netns exec NS ...``) and can only
talk over the veth links (each namespace has its own loopback).

Impairments: the kernel here has no netem, so loss is nftables on the **netdev ingress** hook of the
receiving host's eth0 (dropping on output makes the sender's ``sendto()`` fail with EPERM and Zenoh closes
the link); delay/jitter/reordering/duplication are the relay's job. Each rule (:class:`IngressRule`)
counts the packets it matched and those it dropped (:meth:`NetnsLab.ingress_counts`): the proof that a
loss applied to the traffic it was meant for.

Cleanup is unconditional: ``__exit__`` deletes every namespace (which destroys its veth end, hence the
pair) and the bridge, and kills what still runs inside; :func:`cleanup_stale` removes labs left behind
by a process that died (their names carry the owner's pid).
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass

from common.errors import SightlineError

NS_PREFIX = "sightline"
_NS_RE = re.compile(rf"^{NS_PREFIX}(\d+)-")


class NetnsError(SightlineError, RuntimeError):
    """A namespace/veth/nftables command failed. ``command`` is what was run."""

    def __init__(self, command: Sequence[str], detail: str):
        self.command = list(command)
        super().__init__(f"{' '.join(command)}: {detail.strip()}")


def _run(
    cmd: Sequence[str], check: bool = True, input_text: str | None = None
) -> subprocess.CompletedProcess:
    p = subprocess.run(list(cmd), capture_output=True, text=True, input=input_text)
    if check and p.returncode != 0:
        raise NetnsError(cmd, p.stderr or p.stdout)
    return p


def netns_unavailable_reason() -> str | None:
    """None if namespaces can be made here; otherwise why not (for pytest.skip)."""
    if not hasattr(os, "geteuid") or os.geteuid() != 0:
        return "network namespaces need root (ip netns add)"
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2)"
    name = f"{NS_PREFIX}{os.getpid()}-probe"
    p = subprocess.run(["ip", "netns", "add", name], capture_output=True, text=True)
    if p.returncode != 0:
        return f"ip netns add is not permitted here: {p.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", name], capture_output=True)
    p = subprocess.run(
        ["ip", "link", "add", f"slprobe{os.getpid() % 1000}", "type", "bridge"],
        capture_output=True,
        text=True,
    )
    if p.returncode != 0:
        return f"cannot create a bridge: {p.stderr.strip()}"
    subprocess.run(["ip", "link", "del", f"slprobe{os.getpid() % 1000}"], capture_output=True)
    return None


def nft_unavailable_reason() -> str | None:
    """None if nftables can drop packets on the netdev ingress hook; otherwise why not."""
    if shutil.which("nft") is None:
        return "nftables is not installed (Debian: apt-get install -y nftables)"
    return None


@dataclass(frozen=True)
class Host:
    """One namespaced host: its namespace, IP and the root-side veth end on the bridge."""

    role: str
    ns: str
    ip: str
    veth_root: str


class NetnsLab:
    """Namespaces + veth + bridge for ``roles``; a context manager that always cleans up."""

    def __init__(self, roles: Sequence[str] = ("edge", "control", "robot"), subnet_id: int | None = None):
        self.roles = tuple(roles)
        self.owner = os.getpid()
        tag = self.owner % 0xFFFF
        self.subnet_id = subnet_id if subnet_id is not None else _free_subnet_id(10 + self.owner % 240)
        self.prefix = f"10.201.{self.subnet_id}"
        self.bridge = f"slb{tag:x}"
        self.bridge_ip = f"{self.prefix}.1"
        self.hosts = {
            role: Host(role, f"{NS_PREFIX}{self.owner}-{role}", f"{self.prefix}.{10 + i}", f"sl{tag:x}{i}")
            for i, role in enumerate(self.roles)
        }
        self._up = False
        self._rules: dict[str, list[IngressRule]] = {}  # role -> its ingress rules, in order

    # ------------------------------------------------------------ lifecycle
    def __enter__(self) -> NetnsLab:
        cleanup_stale()  # labs of processes that died without cleaning up (SIGKILL, power loss)
        try:
            self.create()
        except BaseException:
            self.destroy()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.destroy()

    def create(self) -> None:
        _run(["ip", "link", "add", self.bridge, "type", "bridge"])
        _run(["ip", "addr", "add", f"{self.bridge_ip}/24", "dev", self.bridge])
        _run(["ip", "link", "set", self.bridge, "up"])
        for h in self.hosts.values():
            peer = h.veth_root + "p"
            _run(["ip", "netns", "add", h.ns])
            _run(["ip", "link", "add", h.veth_root, "type", "veth", "peer", "name", peer])
            _run(["ip", "link", "set", peer, "netns", h.ns])
            _run(["ip", "link", "set", h.veth_root, "master", self.bridge])
            _run(["ip", "link", "set", h.veth_root, "up"])
            self.ns_run(h.role, ["ip", "link", "set", peer, "name", "eth0"])
            self.ns_run(h.role, ["ip", "addr", "add", f"{h.ip}/24", "dev", "eth0"])
            self.ns_run(h.role, ["ip", "link", "set", "eth0", "up"])
            self.ns_run(h.role, ["ip", "link", "set", "lo", "up"])
        self._up = True

    def destroy(self) -> None:
        """Kill what runs in the namespaces, delete them and the bridge. Safe to call twice."""
        for h in self.hosts.values():
            _kill_ns_pids(h.ns)
            _run(["ip", "netns", "del", h.ns], check=False)
            _run(["ip", "link", "del", h.veth_root], check=False)
        _run(["ip", "link", "del", self.bridge], check=False)
        self._up = False

    # ------------------------------------------------------------ running things
    def ip(self, role: str) -> str:
        return self.hosts[role].ip

    def exec_argv(self, role: str, argv: Sequence[str]) -> list[str]:
        """argv that runs ``argv`` inside the host of ``role``."""
        return ["ip", "netns", "exec", self.hosts[role].ns, *map(str, argv)]

    def ns_run(self, role: str, argv: Sequence[str], check: bool = True, input_text: str | None = None):
        return _run(self.exec_argv(role, argv), check=check, input_text=input_text)

    # ------------------------------------------------------------ impairments (nftables, netdev ingress)
    def _table(self) -> str:
        return "sightline_impair"

    def set_ingress_drop(self, role: str, percent: float, match: str | Sequence[str]) -> None:
        """Drop ``percent`` % of the packets matching ``match`` arriving at ``role``'s eth0 (replaces
        any previous rule). ``match`` is an nft expression, e.g. ``udp dport 7448`` or ``ip saddr 10.0.0.2``;
        percent 100 cuts the link.
        """
        matches = [match] if isinstance(match, str) else match
        self.set_ingress_rules(role, [IngressRule(m, percent) for m in matches])

    def set_ingress_rules(self, role: str, rules: Sequence[IngressRule | tuple[str, float]]) -> None:
        """Replace ``role``'s ingress table by ``rules``, evaluated in order (counters start at 0).

        Each rule counts the packets it matched and, separately, the packets it dropped (see
        :meth:`ingress_counts`): the proof that an impairment applied to the traffic it was meant for.
        """
        reason = nft_unavailable_reason()
        if reason:
            raise NetnsError(["nft"], reason)
        rules = [r if isinstance(r, IngressRule) else IngressRule(*r) for r in rules]
        body = "".join(f"    {r.nft()}\n" for r in rules)
        script = (
            f"table netdev {self._table()} {{\n"
            f"  chain ingress {{ type filter hook ingress device eth0 priority 0; policy accept;\n"
            f"{body}  }}\n}}\n"
        )
        self.clear_ingress_drop(role)
        self.ns_run(role, ["nft", "-f", "-"], input_text=script)
        self._rules[role] = rules

    def clear_ingress_drop(self, role: str) -> None:
        if shutil.which("nft") is not None:
            self.ns_run(role, ["nft", "delete", "table", "netdev", self._table()], check=False)
        self._rules.pop(role, None)

    def ingress_counts(self, role: str) -> list[RuleCount]:
        """Packets each ingress rule of ``role`` matched and dropped so far ([] without rules)."""
        rules = self._rules.get(role)
        if not rules:
            return []
        p = self.ns_run(role, ["nft", "-j", "list", "table", "netdev", self._table()], check=False)
        if p.returncode != 0:
            return []
        listed = [x["rule"]["expr"] for x in json.loads(p.stdout)["nftables"] if "rule" in x]
        listed = [e for e in listed if any("counter" in x for x in e)]  # not the accept_rest lines
        if len(listed) != len(rules):
            raise NetnsError(["nft", "list"], f"{len(listed)} rules listed, {len(rules)} set")
        out = []
        for rule, expr in zip(rules, listed, strict=True):
            # the first counter sits after the match (packets matched), the last before the drop
            counters = [e["counter"] for e in expr if "counter" in e]
            matched, dropped = (
                counters[0],
                (counters[-1] if rule.drop_pct > 0 else {"packets": 0, "bytes": 0}),
            )
            out.append(
                RuleCount(rule, matched["packets"], dropped["packets"], matched["bytes"], dropped["bytes"])
            )
        return out

    def dropped_packets(self, role: str) -> int | None:
        """Packets the ingress rules of ``role`` have dropped so far (None without a rule)."""
        counts = self.ingress_counts(role)
        return sum(c.dropped for c in counts) if counts else None


@dataclass(frozen=True)
class IngressRule:
    """One nftables rule on a host's netdev ingress: drop ``drop_pct`` % of the packets matching ``match``.

    ``match`` is an nft expression (``udp dport 7448``, ``ip saddr 10.0.0.2``); ``name`` says what the
    rule is for (an nft comment, and the key of its counters in reports); with ``accept_rest`` the
    packets it matches but does not drop are accepted at once, so later rules never see them.
    """

    match: str
    drop_pct: float  # [%], in steps of 0.01 %; 0 only counts, 100 cuts
    name: str = ""
    accept_rest: bool = False

    def __post_init__(self):
        if not 0.0 <= self.drop_pct <= 100.0:
            raise ValueError(f"drop_pct must be in [0, 100], got {self.drop_pct}")
        if '"' in self.name:
            raise ValueError(f"rule name must not contain quotes: {self.name!r}")

    def nft(self) -> str:
        threshold = int(round(self.drop_pct * 100))  # numgen random mod 10000 < N: N / 100 %
        if threshold >= 10000:
            verdict = "counter drop"
        elif threshold > 0:
            verdict = f"numgen random mod 10000 < {threshold} counter drop"
        else:
            verdict = ""
        comment = f' comment "{self.name}"' if self.name else ""
        text = f"{self.match} counter {verdict}{comment}".replace("  ", " ")
        if self.accept_rest:
            text += f"\n    {self.match} accept"
        return text


@dataclass(frozen=True)
class RuleCount:
    """What one ingress rule did: packets (and bytes) that matched it, and those it dropped.

    Packets are not frames: a sender that falls behind batches queued messages into one datagram
    (Zenoh does, express or not, when its tx thread runs late), so compare frames with bytes.
    """

    rule: IngressRule
    matched: int  # [packets]
    dropped: int  # [packets]
    matched_bytes: int = 0  # [B], IP packets as they arrived
    dropped_bytes: int = 0  # [B]

    @property
    def dropped_pct(self) -> float | None:
        return round(100.0 * self.dropped / self.matched, 2) if self.matched else None

    def as_dict(self) -> dict:
        return {
            "match": self.rule.match,
            "drop_pct": self.rule.drop_pct,
            "matched_packets": self.matched,
            "dropped_packets": self.dropped,
            "dropped_pct": self.dropped_pct,
            "matched_bytes": self.matched_bytes,
            "dropped_bytes": self.dropped_bytes,
        }


def _free_subnet_id(first: int) -> int:
    """The first of 10.201.<first..249, then 10..> that no interface of this namespace uses: two labs
    at once (a test's lab and a ``sightline netcheck`` it runs) must not share a subnet (routes clash)."""
    used = set(re.findall(r"inet 10\.201\.(\d+)\.", _run(["ip", "-o", "-4", "addr"], check=False).stdout))
    for k in range(240):
        sid = 10 + (first - 10 + k) % 240
        if str(sid) not in used:
            return sid
    raise NetnsError(["ip", "-o", "-4", "addr"], "every 10.201.10-249.0/24 subnet is in use")


def _ns_pids(ns: str) -> list[int]:
    p = _run(["ip", "netns", "pids", ns], check=False)
    return [int(x) for x in p.stdout.split()] if p.returncode == 0 else []


def _kill_ns_pids(ns: str) -> None:
    for pid in _ns_pids(ns):
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(pid, signal.SIGKILL)


def list_lab_namespaces() -> list[str]:
    p = _run(["ip", "netns", "list"], check=False)
    return [line.split()[0] for line in p.stdout.splitlines() if line.startswith(NS_PREFIX)]


def cleanup_stale() -> list[str]:
    """Delete namespaces (and their bridge) of labs whose owner process is gone. Returns their names."""
    removed = []
    for ns in list_lab_namespaces():
        m = _NS_RE.match(ns)
        if not m:
            continue
        owner = int(m.group(1))
        if _pid_exists(owner):
            continue
        _kill_ns_pids(ns)
        _run(["ip", "netns", "del", ns], check=False)
        _run(["ip", "link", "del", f"slb{owner % 0xFFFF:x}"], check=False)
        removed.append(ns)
    return removed


def _pid_exists(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
