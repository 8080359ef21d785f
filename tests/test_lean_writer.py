"""``logio.lean_add_message`` against ``mcap``'s stock ``Writer.add_message`` (the reference).

The same seeded sequence of messages (several channels, log times out of order, sizes that
cross chunk boundaries, schemas and metadata between them) written by both must give the same
file, byte for byte, for each compression; and the lean path must be the one ``OutputLog``
takes with the installed ``mcap``.
"""

from __future__ import annotations

import io
import random

import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from tdoa_cli.io.logio import OutputLog, lean_add_many, lean_add_message


def _write(ops: list[tuple], compression: CompressionType, lean: bool) -> bytes:
    buf = io.BytesIO()
    w = Writer(buf, chunk_size=4096, compression=compression, enable_data_crcs=True)
    add = lean_add_message(w) if lean else w.add_message
    assert add is not None
    w.start(profile="p", library="test")
    for op in ops:
        if op[0] == "channel":
            sid = w.register_schema(f"s{op[1]}", "jsonschema", b"{}")
            w.register_channel(f"/t{op[1]}", "json", sid, {})
        elif op[0] == "meta":
            w.add_metadata("m", {"k": str(op[1])})
        else:
            _, cid, t, data, pt, seq = op
            add(cid, t, data, pt, seq)
    w.finish()
    return buf.getvalue()


def _ops(seed: int) -> list[tuple]:
    rng = random.Random(seed)
    ops: list[tuple] = [("channel", 1)]
    n_channels = 1
    t = 1_000_000_000
    for i in range(3000):
        r = rng.random()
        if r < 0.003:
            n_channels += 1
            ops.append(("channel", n_channels))
        elif r < 0.005:
            ops.append(("meta", i))
        else:
            t += rng.randint(-5_000, 20_000)  # sometimes earlier than the last: out of order
            size = rng.choice([0, 1, 30, 400, 2500, 9000])
            data = bytes(rng.randrange(256) for _ in range(min(size, 64))) * (size // 64 + 1)
            ops.append(("msg", rng.randint(1, n_channels), t, data[:size], t + 7, i))
    return ops


def _write_runs(ops: list[tuple], compression: CompressionType, seed: int) -> bytes:
    """Write ``ops`` with ``lean_add_many``: the messages between other ops in seeded runs."""
    rng = random.Random(seed)
    buf = io.BytesIO()
    w = Writer(buf, chunk_size=4096, compression=compression, enable_data_crcs=True)
    add_many = lean_add_many(w)
    assert add_many is not None
    w.start(profile="p", library="test")
    run: list[tuple] = []

    def flush() -> None:
        while run:  # runs of 1 to 300 messages, an empty run now and then
            cut = rng.choice([0, 1, 2, 7, 50, 300])
            add_many(run[:cut])
            del run[:cut]

    for op in ops:
        if op[0] == "msg":
            run.append(op[1:])
            continue
        flush()
        if op[0] == "channel":
            sid = w.register_schema(f"s{op[1]}", "jsonschema", b"{}")
            w.register_channel(f"/t{op[1]}", "json", sid, {})
        else:
            w.add_metadata("m", {"k": str(op[1])})
    flush()
    w.finish()
    return buf.getvalue()


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.NONE])
@pytest.mark.parametrize("seed", [1, 2])
def test_runs_give_the_same_bytes_as_the_stock_writer(compression, seed):
    """``lean_add_many`` (runs of messages at once) writes what one ``add_message`` each does."""
    ops = _ops(seed)
    ref = _write(ops, compression, lean=False)
    assert _write_runs(ops, compression, seed) == ref
    # one run of everything between the other records: the chunk boundaries fall inside runs
    assert _write_runs(ops, compression, seed + 100) == ref


def test_runs_first_message_later_than_the_next():
    """A run's start time is its smallest log time, in the statistics and in the chunk."""
    ops = [("channel", 1), ("msg", 1, 50, b"a", 50, 1), ("msg", 1, 10, b"b", 10, 2)]
    assert _write_runs(ops, CompressionType.NONE, 0) == _write(ops, CompressionType.NONE, False)


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.NONE])
@pytest.mark.parametrize("seed", [1, 2])
def test_same_bytes_as_the_stock_writer(compression, seed):
    ops = _ops(seed)
    ref = _write(ops, compression, lean=False)
    got = _write(ops, compression, lean=True)
    assert got == ref
    reader = make_reader(io.BytesIO(got))
    stats = reader.get_summary().statistics
    assert stats.message_count == sum(op[0] == "msg" for op in ops)
    assert stats.chunk_count > 10  # the chunk boundaries were crossed


def test_first_message_later_than_the_next():
    """The statistics' start time is the smallest log time, not the first one."""
    ops = [("channel", 1), ("msg", 1, 50, b"a", 50, 1), ("msg", 1, 10, b"b", 10, 2)]
    got = _write(ops, CompressionType.NONE, lean=True)
    assert got == _write(ops, CompressionType.NONE, lean=False)
    stats = make_reader(io.BytesIO(got)).get_summary().statistics
    assert (stats.message_start_time, stats.message_end_time) == (10, 50)


def test_output_log_takes_the_lean_path(tmp_path):
    with OutputLog(tmp_path / "x.mcap") as out:
        assert out._add_message is not out._writer.add_message
        assert out._add_message.__qualname__.startswith("lean_add_message")
        out.abort()


def test_a_writer_without_the_internals_gets_none():
    class Other:
        pass

    assert lean_add_message(Other()) is None  # type: ignore[arg-type]
    assert lean_add_many(Other()) is None  # type: ignore[arg-type]
    w = Writer(io.BytesIO(), use_chunking=False)
    assert lean_add_message(w) is None
    assert lean_add_many(w) is None
