"""common/recording/bagtool.py: bad files get a clear error, a truncated file is recovered."""

from __future__ import annotations

import os
from pathlib import Path

import msgpack
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from common.app import cli
from common.errors import BagError
from common.recording.bag import BagReader, BagWriter
from tests.common.recording.bag_session import K_TRUTH


def _finished_bag(path: Path) -> Path:
    with BagWriter(path, {"scenario": "unit"}, flush_interval_s=0.0) as w:
        for i in range(400):
            w.write(K_TRUTH, msgpack.packb({"v": 1, "i": i, "pad": os.urandom(64)}), 10_000 + i)
    return path


@pytest.mark.parametrize("kind", ["truncated", "corrupt", "foreign", "not_mcap", "missing"])
def test_bad_files_get_a_clear_error(tmp_path, kind, capsys):
    path = tmp_path / f"{kind}.mcap"
    if kind == "truncated":
        data = _finished_bag(tmp_path / "ok.mcap").read_bytes()
        path.write_bytes(data[: len(data) // 2])
        expect = "truncated or unfinished"
    elif kind == "corrupt":
        ok = _finished_bag(tmp_path / "ok.mcap")
        with open(ok, "rb") as f:
            chunks = make_reader(f).get_summary().chunk_indexes
        ci = chunks[len(chunks) // 2]
        end = ci.chunk_start_offset + ci.chunk_length
        data = bytearray(ok.read_bytes())
        data[end - 16 : end] = bytes(16)  # the tail of a chunk's zstd data (CRC-checked when read)
        path.write_bytes(bytes(data))
        expect = "corrupt"
    elif kind == "foreign":
        with open(path, "wb") as f:
            w = Writer(f)
            w.start(profile="ros2", library="someone else")
            cid = w.register_channel("/chatter", "json", 0)
            w.add_message(cid, 1, b"{}", 1)
            w.finish()
        expect = "not a Sightline bag"
    elif kind == "not_mcap":
        path.write_text("hello, I am a text file\n")
        expect = "not an MCAP file"
    else:
        expect = "no such file"
    with pytest.raises(BagError) as ei:
        with BagReader(path) as r:
            r.verify()
    msg = str(ei.value)
    assert str(path) in msg and expect in msg, msg
    assert cli.main(["bag", "info", str(path)]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and expect in err


def test_recover_cli_on_truncated_file(tmp_path, capsys):
    data = _finished_bag(tmp_path / "ok.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.4)])
    assert cli.main(["bag", "recover", str(cut), "-o", str(tmp_path / "back.mcap")]) == 0
    with BagReader(tmp_path / "back.mcap") as r:
        idx = [msgpack.unpackb(m.payload)["i"] for m in r.messages()]
        assert r.metadata["sightline"]["scenario"] == "unit"
    assert idx == list(range(len(idx))) and 50 < len(idx) < 400
    assert cli.main(["bag", "info", str(tmp_path / "back.mcap")]) == 0
    assert "sightline.recovery" in capsys.readouterr().out
