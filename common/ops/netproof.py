"""Proof that a requested network impairment really applied: checks on what the injectors counted.

A loss run in which no frame was lost looks, from the safety numbers alone, like a run that
"held the margin under loss". So every impairment of ``sightline netcheck`` (and the netns tests) is
checked against the figures of the things that did it:

* loss: frames lost as the receiving host counted them (frame_seq gaps) and the packets the
  injector dropped (the nftables rule's drop counter, or the relay's when there is no nftables);
* delay / jitter: how long the relay held each datagram, and the capture -> receive latency at the
  receiving host (the frames that arrived were the delayed ones);
* cut: no frame reached the host after the cut, and the cut rule dropped packets;
* path: the frames went through the relay (its forwarded count covers the frames received).

"Visible" means at least half of what was asked (``VISIBLE_FRACTION``): with ~100-500 frames
per run the sampling error of a 10 % loss is ~1.5-3 %, so half is far outside chance, and a run
that missed the impaired path entirely (0 % lost) fails. Loss far above the request
(``> 2 x requested + 10 %``) fails too: then something other than the injector lost the frames.
Plain Python: no transport, no namespaces (tests/common/ops/test_netproof.py).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

VISIBLE_FRACTION = 0.5  # an impairment is visible when at least this share of the request shows


@dataclass(frozen=True)
class Check:
    """One impairment checked against its figures; ``line`` says what was asked and what was seen."""

    impairment: str  # "loss", "delay", "jitter", "cut", "path", "link"
    ok: bool
    line: str

    def as_dict(self) -> dict:
        return asdict(self)


def check_loss(
    requested_pct: float,
    frames_lost_pct: float | None,
    injector_dropped: int | None,
    injector_dropped_pct: float | None,
    injector: str,
) -> Check:
    """Loss [%] requested vs frames lost at the host [%] and packets the injector dropped."""
    want = VISIBLE_FRACTION * requested_pct
    seen = f"frames lost {frames_lost_pct} %, {injector} dropped {injector_dropped} packets ({injector_dropped_pct} %)"
    if frames_lost_pct is None:
        return Check("loss", False, f"loss {requested_pct} % not applied: no frame reached the host ({seen})")
    if not injector_dropped or injector_dropped_pct is None or injector_dropped_pct < want:
        return Check(
            "loss",
            False,
            f"loss {requested_pct} % not applied: the {injector} dropped less than {want:g} % of the "
            f"packets it matched ({seen}): the frames took another path",
        )
    if frames_lost_pct < want:
        return Check("loss", False, f"loss {requested_pct} % not visible: {seen}, fewer than {want:g} %")
    if frames_lost_pct > 2.0 * requested_pct + 10.0:
        return Check(
            "loss",
            False,
            f"loss {requested_pct} %: {seen}: far more than asked, something else loses frames",
        )
    return Check("loss", True, f"loss {requested_pct} % applied: {seen}")


def check_delay(requested_ms: float, relay_held_p50_ms: float | None, latency_p50_ms: float | None) -> Check:
    """Delay [ms] requested vs the relay's median hold time and the host's median capture -> receive."""
    want = VISIBLE_FRACTION * requested_ms
    seen = f"relay held p50 {relay_held_p50_ms} ms, capture->host p50 {latency_p50_ms} ms"
    if relay_held_p50_ms is None or relay_held_p50_ms < want:
        return Check("delay", False, f"delay {requested_ms} ms not applied by the relay: {seen}")
    if latency_p50_ms is None or latency_p50_ms < want:
        return Check(
            "delay",
            False,
            f"delay {requested_ms} ms not visible at the host: {seen}: frames bypassed the relay",
        )
    return Check("delay", True, f"delay {requested_ms} ms applied: {seen}")


def check_jitter(
    requested_ms: float, relay_held_p10_ms: float | None, relay_held_p90_ms: float | None
) -> Check:
    """Jitter +-J [ms] requested vs the spread p90 - p10 of the relay's hold times (1.6 J for uniform)."""
    spread = (
        None
        if relay_held_p10_ms is None or relay_held_p90_ms is None
        else round(relay_held_p90_ms - relay_held_p10_ms, 3)
    )
    want = VISIBLE_FRACTION * requested_ms
    line = f"jitter +-{requested_ms} ms: relay hold p90 - p10 = {spread} ms"
    if spread is None or spread < want:
        return Check("jitter", False, f"{line}, less than {want:g} ms: not applied")
    return Check("jitter", True, f"{line}: applied")


def check_relay_count(
    impairment: str, requested_pct: float, count: int | None, forwarded: int | None
) -> Check:
    """Reordering / duplication [%] requested vs the relay's count of packets it did that to."""
    pct = round(100.0 * count / forwarded, 2) if count is not None and forwarded else None
    want = VISIBLE_FRACTION * requested_pct
    line = f"{impairment} {requested_pct} %: the relay {impairment}d {count} of {forwarded} packets ({pct} %)"
    ok = pct is not None and pct >= want
    return Check(impairment, ok, f"{line}: {'applied' if ok else 'not applied'}")


def check_cut(frames_after_cut: int, cut_dropped: int | None, method: str) -> Check:
    """A cut: no frame may reach the host after it, and the cutting rule must have dropped packets."""
    line = (
        f"cut ({method}): {frames_after_cut} frames reached the host after it, {cut_dropped} packets dropped"
    )
    if frames_after_cut > 0:
        return Check("cut", False, f"{line}: the frames took another path")
    if cut_dropped is not None and cut_dropped == 0:
        return Check("cut", False, f"{line}: the cut dropped nothing")
    return Check("cut", True, f"{line}: applied")


def check_path(relay_forwarded: int | None, frames_received: int) -> Check:
    """Every frame the host received went through the relay (one datagram per frame, express)."""
    line = (
        f"path: the relay forwarded {relay_forwarded} datagrams, the host received {frames_received} frames"
    )
    ok = relay_forwarded is not None and relay_forwarded >= 0.9 * frames_received
    return Check("path", ok, f"{line}: {'all through the relay' if ok else 'frames bypassed the relay'}")


def failures(checks: list[Check]) -> list[str]:
    """The lines of the checks that failed (empty: every impairment applied)."""
    return [c.line for c in checks if not c.ok]
