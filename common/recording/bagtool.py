"""``sightline bag info|recover|diff|filter|merge``.

``diff`` is :mod:`common.recording.bagdiff`, ``filter`` and ``merge`` are :mod:`common.recording.bagedit`.

Recovery reads an unfinished file (recorder killed, disk full) sequentially with MCAP's
``StreamReader`` over the chunks already flushed, stops at the first truncated or corrupt record
(chunks are CRC-checked) and rewrites everything before it into a valid bag: same channels, schemas,
metadata and message bytes, new per-key counts and a ``sightline.recovery`` metadata record.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import MCAP0_MAGIC, CompressionType, Writer

from common.errors import BagError
from common.recording.bag import BagReader
from common.recording.format import COUNTS_METADATA, END_METADATA, ROLE_RAW

RECOVERY_METADATA = "sightline.recovery"


@dataclass(frozen=True)
class RecoveryResult:
    source: str
    output: str
    messages: int  # messages copied (all channels)
    counts: dict  # raw samples per key
    last_log_time_ns: int  # log time of the last recovered message [ns]
    stopped_by: str  # why reading stopped ("end of file", "EndOfFile", "CRCValidationError: ...")


def recover_bag(src: str | Path, dst: str | Path) -> RecoveryResult:
    """Rewrite the readable prefix of ``src`` into a finished bag ``dst``. Raises BagError if ``src``
    is not an MCAP file at all."""
    src, dst = Path(src), Path(dst)
    if not src.is_file():
        raise BagError(str(src), "no such file")
    with open(src, "rb") as f:
        if f.read(8) != MCAP0_MAGIC:
            raise BagError(str(src), "not an MCAP file (bad magic); nothing to recover")
    if src.resolve() == dst.resolve():
        raise BagError(str(dst), "output must differ from the input")
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    topics: dict[int, Channel] = {}
    counts: dict[str, int] = {}
    n = 0
    last = 0
    stopped_by = "end of file"
    with open(src, "rb") as fin, open(dst, "wb") as fout:
        w = Writer(fout, compression=CompressionType.ZSTD)
        w.start(profile="", library="sightline bag recover (mcap-python)")
        try:
            for rec in StreamReader(fin, validate_crcs=True, record_size_limit=1 << 30).records:
                if isinstance(rec, Schema):
                    if rec.id not in schemas:
                        schemas[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
                elif isinstance(rec, Channel):
                    if rec.id not in channels:
                        channels[rec.id] = w.register_channel(
                            rec.topic, rec.message_encoding, schemas.get(rec.schema_id, 0), dict(rec.metadata)
                        )
                        topics[rec.id] = rec
                elif isinstance(rec, Message):
                    if rec.channel_id not in channels:
                        continue  # a message before its channel: not a valid file, skip it
                    w.add_message(
                        channels[rec.channel_id], rec.log_time, rec.data, rec.publish_time, rec.sequence
                    )
                    ch = topics[rec.channel_id]
                    if ch.metadata.get("role", ROLE_RAW) == ROLE_RAW:
                        counts[ch.topic] = counts.get(ch.topic, 0) + 1
                    n += 1
                    last = max(last, rec.log_time)
                elif isinstance(rec, Metadata) and rec.name not in (
                    COUNTS_METADATA,
                    END_METADATA,
                    RECOVERY_METADATA,
                ):
                    w.add_metadata(rec.name, dict(rec.metadata))
        except Exception as exc:  # the truncated/corrupt tail: everything before it is kept
            stopped_by = f"{type(exc).__name__}: {exc}".rstrip(": ")
        if not counts and n == 0 and not schemas and not channels:
            stopped_by = stopped_by or "empty"
        w.add_metadata(COUNTS_METADATA, {k: str(v) for k, v in sorted(counts.items())})
        w.add_metadata(
            RECOVERY_METADATA,
            {"source": str(src), "messages": str(n), "last_log_time_ns": str(last), "stopped_by": stopped_by},
        )
        w.finish()
    return RecoveryResult(str(src), str(dst), n, counts, last, stopped_by)


def bag_info(path: str | Path) -> dict:
    """Channels, counts, duration and metadata of a bag (every chunk is CRC-checked)."""
    with BagReader(path) as r:
        total = r.verify()
        chans = [
            {
                "topic": c.topic,
                "encoding": c.message_encoding,
                "role": c.metadata.get("role", ROLE_RAW),
                "messages": r.channel_message_counts.get(c.topic, 0),
            }
            for c in sorted(r.channels.values(), key=lambda c: c.topic)
        ]
        md = {k: v for k, v in r.metadata.items()}
        if "sightline.scenario" in md:  # the full JSON/TOML is long: show the name only
            md["sightline.scenario"] = {"name": md["sightline.scenario"].get("name", "")}
        return {
            "file": str(path),
            "messages": total,
            "start_ns": r.start_ns,
            "end_ns": r.end_ns,
            "duration_s": round(r.duration_s, 6),
            "counts": r.counts,
            "channels": chans,
            "metadata": md,
        }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True)
    p = sub.add_parser("info", help="channels, counts, duration and metadata of a bag")
    p.add_argument("file")
    p.add_argument("--json", action="store_true", help="print JSON")
    p = sub.add_parser("recover", help="rewrite an unfinished (killed) recording into a valid bag")
    p.add_argument("file")
    p.add_argument("-o", "--output", default=None, help="output (default: FILE.recovered.mcap)")
    p = sub.add_parser(
        "diff", help="per-key counts and largest field differences of two bags; exit 0 = equal"
    )
    p.add_argument("a")
    p.add_argument("b")
    p.add_argument("--keys", nargs="+", default=None, metavar="GLOB", help="only these key expressions")
    p.add_argument(
        "--tolerance",
        type=float,
        default=0.0,
        metavar="X",
        help="largest |a-b| that counts as equal [field unit]",
    )
    p.add_argument(
        "--ignore",
        nargs="+",
        default=[],
        metavar="GLOB",
        help="also ignore these field paths (e.g. 'stamp_ns')",
    )
    p.add_argument(
        "--no-default-ignore", action="store_true", help="compare session, solve times and wall stamps too"
    )
    p.add_argument(
        "--verbose", "-V", action="store_true", help="list every numeric field, not only differing ones"
    )
    p.add_argument("--json", action="store_true", help="print JSON")
    p = sub.add_parser("filter", help="copy some keys and/or a time window into a new bag")
    p.add_argument("file")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--keys", nargs="+", default=None, metavar="GLOB", help="only these key expressions")
    p.add_argument("--start", type=float, default=None, metavar="S", help="from S s after the first message")
    p.add_argument("--end", type=float, default=None, metavar="S", help="up to S s after the first message")
    p = sub.add_parser("merge", help="merge several bags into one, in time order")
    p.add_argument("files", nargs="+")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--keys", nargs="+", default=None, metavar="GLOB", help="only these key expressions")


def _print_counts(out, counts: dict[str, int]) -> None:
    print(f"wrote {out}: {sum(counts.values())} samples on {len(counts)} keys")
    for k, n in sorted(counts.items()):
        print(f"  {n:8d}  {k}")


def run(args: argparse.Namespace) -> int:
    if args.action == "diff":
        from common.recording.bagdiff import diff_bags, format_diff

        d = diff_bags(args.a, args.b, args.keys, args.tolerance, args.ignore, not args.no_default_ignore)
        print(json.dumps(d.as_dict(), indent=2) if args.json else format_diff(d, args.verbose))
        return 0 if d.equal else 1
    if args.action == "filter":
        from common.recording.bagedit import filter_bag

        _print_counts(args.output, filter_bag(args.file, args.output, args.keys, args.start, args.end))
        return 0
    if args.action == "merge":
        from common.recording.bagedit import merge_bags

        _print_counts(args.output, merge_bags(args.files, args.output, args.keys))
        return 0
    if args.action == "recover":
        src = Path(args.file)
        out = Path(args.output) if args.output else src.with_suffix(".recovered.mcap")
        res = recover_bag(src, out)
        print(
            f"recovered {res.messages} messages ({sum(res.counts.values())} samples on {len(res.counts)} keys) -> {out}"
        )
        print(f"  reading stopped at: {res.stopped_by}")
        return 0
    info = bag_info(args.file)
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(f"{info['file']}: {info['messages']} messages, {info['duration_s']:.3f} s")
    for c in info["channels"]:
        print(f"  {c['messages']:8d}  {c['topic']}  [{c['encoding']}, {c['role']}]")
    for name, data in info["metadata"].items():
        print(f"  metadata {name}: " + ", ".join(f"{k}={v}" for k, v in data.items()))
    return 0
