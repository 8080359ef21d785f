"""Per-message cost of the ``mcap`` writer and of what ``tdoa``'s :class:`OutputLog` adds on top.

    python benchmarks/writer_cost.py [--messages 200000] [--bytes 400] [--repeat 3] [--run 1000]

Writes the same ``--messages`` messages of ``--bytes`` bytes each (a fixed pseudo-random JSON-ish
payload, one channel) to a file in the temp folder, CPU time, best of ``--repeat``:

* ``writer_us``: ``mcap.writer.Writer.add_message`` as ``tdoa`` configures it (zstd, 1 MiB
  chunks, data CRCs);
* ``writer_nocompress_us``: the same without compression (the writer's Python code alone plus
  the CRCs);
* ``outputlog_us``: ``OutputLog.write_raw`` (sequence numbers, counter, atomic temp file, then
  ``commit``: finish, fsync, rename).

* ``lean_us``: the same ``Writer`` through ``tdoa_cli.io.logio.lean_add_message`` (the writer's
  bookkeeping, one ``struct`` pack per record; the same bytes);
* ``lean_many_us``: the same through ``tdoa_cli.io.logio.lean_add_many``, the messages handed
  over in runs of ``--run`` (the bookkeeping once per chunk's share of a run, one buffer write;
  the same bytes);
* ``outputlog_many_us``: ``OutputLog.write_many`` in runs of ``--run`` (what ``denoise`` does
  through ``OutputLog.copy_merged``), then ``commit``;
* ``foxglove_sdk_us`` (when the ``foxglove-sdk`` package happens to be installed; no
  dependency of ``tdoa``): its Rust MCAP writer (``foxglove.open_mcap``, zstd, 1 MiB chunks),
  ``Channel.log(data, log_time=...)``. It sets the sequence and publish time itself, so it
  cannot copy a log's messages through unchanged; measured to decide with numbers.

``outputlog_us - lean_us`` is what ``tdoa`` adds per message. Prints one JSON line.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

from mcap.writer import CompressionType, Writer

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit

from tdoa_cli.io.logio import OutputLog, lean_add_many, lean_add_message
from tdoa_cli.io.schema import POSITION_ESTIMATE


def _payloads(n: int, size: int) -> list[bytes]:
    base = b'{"t":{"sec":1700000000,"nsec":123456789},"x_m":12.3456789,"y_m":-98.7654321}'
    blob = (base * (size // len(base) + 1))[:size]
    return [blob[:-8] + f"{i:08d}".encode() for i in range(n)]


def _raw_writer(path: str, data: list[bytes], compression: CompressionType) -> float:
    t0 = time.process_time()
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=1 << 20, compression=compression, enable_data_crcs=True)
        w.start(profile="", library="bench")
        sid = w.register_schema("s", "jsonschema", b"{}")
        cid = w.register_channel("/t", "json", sid, {})
        for i, d in enumerate(data):
            t = 1_700_000_000_000_000_000 + i
            w.add_message(channel_id=cid, log_time=t, data=d, publish_time=t, sequence=i + 1)
        w.finish()
    return time.process_time() - t0


def _lean_writer(path: str, data: list[bytes]) -> float:
    t0 = time.process_time()
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=1 << 20, compression=CompressionType.ZSTD, enable_data_crcs=True)
        add = lean_add_message(w)
        assert add is not None
        w.start(profile="", library="bench")
        sid = w.register_schema("s", "jsonschema", b"{}")
        cid = w.register_channel("/t", "json", sid, {})
        for i, d in enumerate(data):
            t = 1_700_000_000_000_000_000 + i
            add(cid, t, d, t, i + 1)
        w.finish()
    return time.process_time() - t0


def _lean_many(path: str, data: list[bytes], run: int) -> float:
    items = [(1, 1_700_000_000_000_000_000 + i, d, 1_700_000_000_000_000_000 + i, i + 1)
             for i, d in enumerate(data)]  # built untimed: the caller's tuples
    t0 = time.process_time()
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=1 << 20, compression=CompressionType.ZSTD, enable_data_crcs=True)
        add_many = lean_add_many(w)
        assert add_many is not None
        w.start(profile="", library="bench")
        sid = w.register_schema("s", "jsonschema", b"{}")
        cid = w.register_channel("/t", "json", sid, {})
        assert cid == 1
        for lo in range(0, len(items), run):
            add_many(items[lo : lo + run])
        w.finish()
    return time.process_time() - t0


def _output_log_many(path: str, data: list[bytes], run: int) -> float:
    t0 = time.process_time()
    with OutputLog(path, force=True) as out:
        cid = out.channel("/t", POSITION_ESTIMATE)
        added = [(1_700_000_000_000_000_000 + i, cid, d) for i, d in enumerate(data)]
        for lo in range(0, len(added), run):
            out.write_many(added[lo : lo + run])
        out.commit()
    return time.process_time() - t0


def _foxglove_sdk(path: str, data: list[bytes]) -> float | None:
    try:
        import foxglove
        from foxglove.mcap import MCAPCompression, MCAPWriteOptions
    except ImportError:
        return None
    Path(path).unlink(missing_ok=True)
    t0 = time.process_time()
    ctx = foxglove.Context()
    opts = MCAPWriteOptions(
        compression=MCAPCompression.Zstd, chunk_size=1 << 20, compression_threads=0
    )
    w = foxglove.open_mcap(path, context=ctx, writer_options=opts)
    ch = foxglove.Channel(
        "/t",
        message_encoding="json",
        schema=foxglove.Schema(name="s", encoding="jsonschema", data=b"{}"),
        context=ctx,
    )
    log = ch.log
    for i, d in enumerate(data):
        log(d, log_time=1_700_000_000_000_000_000 + i)
    w.close()
    return time.process_time() - t0


def _output_log(path: str, data: list[bytes]) -> float:
    t0 = time.process_time()
    with OutputLog(path, force=True) as out:
        cid = out.channel("/t", POSITION_ESTIMATE)
        for i, d in enumerate(data):
            out.write_raw(cid, 1_700_000_000_000_000_000 + i, d)
        out.commit()
    return time.process_time() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--messages", type=int, default=200_000)
    ap.add_argument("--bytes", type=int, default=400)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--run", type=int, default=1000, help="messages per write_many/add_many run")
    a = ap.parse_args()
    data = _payloads(a.messages, a.bytes)
    fd, path = tempfile.mkstemp(suffix=".mcap")
    os.close(fd)
    best = {
        "writer": 1e9,
        "writer_nocompress": 1e9,
        "lean": 1e9,
        "lean_many": 1e9,
        "outputlog": 1e9,
        "outputlog_many": 1e9,
    }
    fox: float | None = None
    try:
        for _ in range(a.repeat):
            best["writer"] = min(best["writer"], _raw_writer(path, data, CompressionType.ZSTD))
            best["writer_nocompress"] = min(
                best["writer_nocompress"], _raw_writer(path, data, CompressionType.NONE)
            )
            best["lean"] = min(best["lean"], _lean_writer(path, data))
            best["lean_many"] = min(best["lean_many"], _lean_many(path, data, a.run))
            best["outputlog"] = min(best["outputlog"], _output_log(path, data))
            best["outputlog_many"] = min(
                best["outputlog_many"], _output_log_many(path, data, a.run)
            )
            got = _foxglove_sdk(path, data)
            if got is not None:
                fox = got if fox is None else min(fox, got)
    finally:
        Path(path).unlink(missing_ok=True)
    if fox is not None:
        best["foxglove_sdk"] = fox
    out = {f"{k}_us": 1e6 * v / a.messages for k, v in best.items()}
    out["added_by_tdoa_us"] = out["outputlog_us"] - out["lean_us"]
    out["stock_over_lean"] = out["writer_us"] / out["lean_us"]
    out["stock_over_lean_many"] = out["writer_us"] / out["lean_many_us"]
    out.update(run=a.run)
    out.update(messages=a.messages, bytes=a.bytes, load=os.getloadavg())
    emit(out)


if __name__ == "__main__":
    main()
