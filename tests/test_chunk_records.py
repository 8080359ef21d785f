"""``logio.chunk_records`` against ``mcap``'s own ``breakup_chunk`` (the reference).

The fast parser must give the same records for every chunk of the sample logs and of a denoised
log, and, on seeded random damage of chunk contents (CRC cleared, so that the bytes are parsed),
either the same records as ``breakup_chunk`` or a ``ChunkDamageError`` (stricter than mcap: a record
a chunk does not hold, or one that runs past the chunk, is damage named as such).
"""

from __future__ import annotations

import dataclasses
import io
import random
import struct
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner
from mcap.records import Chunk
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from tdoa_cli.cli.main import main
from tdoa_cli.io.logio import ChunkDamageError, _decompress_bounded, chunk_records

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = sorted((ROOT / "sample_logs").glob("*.mcap"))


def plain_chunks(path: Path) -> list[Chunk]:
    """Every chunk of ``path``, decompressed (compression "", data the records)."""
    out = []
    with open(path, "rb") as f:
        for rec in StreamReader(f, emit_chunks=True).records:
            if isinstance(rec, Chunk):
                data = _decompress_bounded(rec, str(path))
                out.append(dataclasses.replace(rec, compression="", data=data))
    return out


def outcome(fn: Any, chunk: Chunk) -> Any:
    try:
        return ("ok", fn(chunk))
    except Exception as err:  # noqa: BLE001 - the outcome compared is the exception itself
        return ("error", type(err), str(err))


@pytest.fixture(scope="module")
def denoised(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("chunks") / "den.mcap"
    res = CliRunner().invoke(main, ["-q", "denoise", str(SAMPLES[0]), "-o", str(out)])
    assert res.exit_code == 0, res.output
    return out


def test_same_records_as_mcap_on_real_chunks(denoised: Path) -> None:
    n_chunks = n_records = 0
    for path in [*SAMPLES, denoised]:
        for chunk in plain_chunks(path):
            ref = breakup_chunk(chunk, validate_crc=True)
            assert chunk_records(chunk) == ref
            n_chunks += 1
            n_records += len(ref)
    assert n_chunks > 5 and n_records > 1000


def _chunk_with_schema_and_channel() -> Chunk:
    """A chunk that holds a schema and a channel record besides messages (mcap's writer)."""
    buf = io.BytesIO()
    w = Writer(buf, chunk_size=1 << 20, compression=CompressionType.NONE)
    w.start()
    sid = w.register_schema("s", "jsonschema", b"{}")
    cid = w.register_channel("/t", "json", sid, {"k": "v"})
    for i in range(20):
        w.add_message(cid, log_time=i, data=b"x" * i, publish_time=i + 1, sequence=i)
    w.finish()
    buf.seek(0)
    return next(r for r in StreamReader(buf, emit_chunks=True).records if isinstance(r, Chunk))


def test_schemas_and_channels_in_a_chunk() -> None:
    chunk = _chunk_with_schema_and_channel()
    got = chunk_records(chunk)
    assert got == breakup_chunk(chunk, validate_crc=True)
    assert {type(r).__name__ for r in got} == {"Schema", "Channel", "Message"}


def test_a_crc_mismatch_is_mcaps_error() -> None:
    chunk = _chunk_with_schema_and_channel()
    data = bytearray(chunk.data)
    data[-1] ^= 0xFF
    bad = dataclasses.replace(chunk, data=bytes(data))
    got, ref = outcome(chunk_records, bad), outcome(
        lambda c: breakup_chunk(c, validate_crc=True), bad
    )
    assert got == ref and got[0] == "error" and "crc" in got[2].lower()


def test_random_damage_same_outcome_as_mcap() -> None:
    rng = random.Random(17)
    base = plain_chunks(SAMPLES[0])[0]
    extra = _chunk_with_schema_and_channel()
    differ = damaged = strict = 0
    for trial in range(400):
        src = base if trial % 2 else extra
        data = bytearray(src.data[: 4000 if src is base else None])
        for _ in range(rng.randint(1, 4)):
            what = rng.random()
            pos = rng.randrange(len(data))
            if what < 0.5:
                data[pos] = rng.randrange(256)
            elif what < 0.8:  # a record length: the most telling damage
                struct.pack_into("<Q", data, min(pos, len(data) - 8), rng.randrange(1 << 12))
            else:
                del data[pos:]
        chunk = dataclasses.replace(src, data=bytes(data), uncompressed_crc=0)
        got = outcome(chunk_records, chunk)
        ref = outcome(lambda c: breakup_chunk(c, validate_crc=True), chunk)
        if got[0] == "ok":  # what we read, mcap reads the same way
            assert got == ref, trial
        else:  # damage is ours to name, never mcap's EndOfFile (a false "truncated")
            assert got[1] is ChunkDamageError, (trial, got)
            strict += ref[0] == "ok"  # mcap skipped a foreign opcode or read on past a length
        differ += got[0] == "ok" and got[1] != breakup_chunk(src, validate_crc=True)
        damaged += got[0] == "error"
    assert differ > 50 and damaged > 50  # the damage reached the parser
    assert strict < damaged  # most damage mcap also refuses


def test_zeros_and_foreign_opcodes_are_damage_at_once() -> None:
    """A run of zeros is 9-byte records of the reserved opcode 0x00: mcap's reader skips them
    one by one (100 MB: 103 s) and then reports the chunk's end as the file's; ours stops at the
    first."""
    zeros = dataclasses.replace(
        _chunk_with_schema_and_channel(), data=bytes(1 << 20), uncompressed_crc=0
    )
    with pytest.raises(ChunkDamageError, match="opcode 0x00 at byte 0 "):
        chunk_records(zeros)
    private = bytes([0x80]) + bytes(8)
    with pytest.raises(ChunkDamageError, match="opcode 0x80"):
        chunk_records(dataclasses.replace(zeros, data=private))
    assert breakup_chunk(dataclasses.replace(zeros, data=private), validate_crc=True) == []


@pytest.mark.parametrize("compression", [CompressionType.LZ4, CompressionType.ZSTD])
def test_large_valid_chunk_reads_in_checked_pieces(compression: CompressionType) -> None:
    """A chunk above the one-piece size goes through the piecewise, head-checked path and gives
    the records mcap gives (messages straddle the 1 MiB pieces)."""
    rng = random.Random(5)
    buf = io.BytesIO()
    w = Writer(buf, chunk_size=1 << 30, compression=compression)
    w.start()
    sid = w.register_schema("s", "jsonschema", b"{}")
    cid = w.register_channel("/t", "json", sid)
    for i in range(40_000):
        w.add_message(cid, log_time=i, data=rng.randbytes(rng.randrange(200)), publish_time=i)
    w.finish()
    buf.seek(0)
    chunk = next(r for r in StreamReader(buf, emit_chunks=True).records if isinstance(r, Chunk))
    assert chunk.uncompressed_size > 4 << 20
    plain = dataclasses.replace(chunk, compression="", data=_decompress_bounded(chunk, "x"))
    assert chunk_records(plain) == breakup_chunk(chunk, validate_crc=True)
