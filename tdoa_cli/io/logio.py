"""MCAP input and output: safe reading of (possibly damaged) logs, atomic writing, copy-through.

Reading is one streaming pass over the file's records (``mcap.stream_reader.StreamReader``) with
chunk CRCs validated: memory stays at about one chunk whatever the file's size, a pipe (``-``)
works like a file, and every failure of the ``mcap`` library on damaged input becomes one
:class:`~tdoa_cli.errors.LogFormatError` naming the file and the problem.

Writing goes to a temporary file beside the target (or, for ``-``, in the temp folder) which
replaces the target only when complete (``os.replace``), or is copied to stdout when complete:
a failure never leaves a partial output and never touches the input.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import io
import itertools
import operator
import os
import select
import shutil
import signal
import stat
import struct
import sys
import tempfile
import threading
import zlib
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, BinaryIO, cast

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    DataEnd,
    Footer,
    Header,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
)
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from tdoa_cli import __version__
from tdoa_cli.errors import LogFormatError, OutputError
from tdoa_cli.io.jsonenc import encode_message
from tdoa_cli.io.schema import schema_bytes
from tdoa_cli.io.textout import (
    GuardedWriter,
    check_target,
    commit_file,
    copy_into,
    create_temporary,
    note_input,
    same_file,
    set_new_file_mode,
    untrack_temporary,
)

try:
    import fcntl

    _flock: Any = fcntl.flock
    _LOCK_EX, _LOCK_NB = fcntl.LOCK_EX, fcntl.LOCK_NB
except ImportError:  # pragma: no cover - not POSIX: no locking
    _flock = None
    _LOCK_EX = _LOCK_NB = 0

#: Exceptions the mcap library (and its decompressors) raise on damaged input.
_DAMAGE_ERRORS: tuple[type[BaseException], ...] = (
    McapError,
    struct.error,
    ValueError,
    KeyError,
    IndexError,
    OverflowError,
    RuntimeError,
    EOFError,
    TypeError,
    AttributeError,
    AssertionError,
    MemoryError,
    zlib.error,
)
try:  # zstandard and lz4 are hard dependencies of mcap
    import zstandard

    _DAMAGE_ERRORS = (*_DAMAGE_ERRORS, zstandard.ZstdError)
except ImportError:  # pragma: no cover
    pass

#: Decompression limits (a "zip bomb" of a few kB must not claim gigabytes): a chunk may hold at
#: most ``MAX_CHUNK_RATIO`` times its compressed size (but always ``MIN_CHUNK_ALLOWANCE_BYTES``)
#: and never more than ``MAX_CHUNK_BYTES``; one message or attachment at most
#: ``MAX_MESSAGE_BYTES``. tdoa's own chunks are 1 MiB and compress about 5-20 times.
MAX_CHUNK_RATIO = 1000
MIN_CHUNK_ALLOWANCE_BYTES = 1 << 20
MAX_CHUNK_BYTES = 1 << 30
MAX_MESSAGE_BYTES = 64 << 20
#: MCAP channel ids are u16 and the writer numbers them from 1
MAX_CHANNELS = 65535

LIBRARY = f"tdoa {__version__}"
STDIO = "-"


def header_library(source_library: str) -> str:
    """Return the MCAP Header ``library`` of an output.

    Ours, followed by the source's when it had one (``"tdoa x.y; <source library>"``); a source
    already written by this tdoa version keeps its string, so chained runs do not grow it.
    """
    if not source_library or source_library == LIBRARY:
        return LIBRARY
    if source_library.startswith(LIBRARY + "; "):
        return source_library
    return f"{LIBRARY}; {source_library}"


def display_name(path: str | Path) -> str:
    """Return an input's name in messages (``-`` is ``<stdin>``)."""
    return "<stdin>" if str(path) == STDIO else str(path)


def output_name(path: str | Path) -> str:
    """Return an output's name in messages (``-`` is ``<stdout>``)."""
    return "<stdout>" if str(path) == STDIO else str(path)


def describe_damage(err: BaseException) -> str:
    """Return a short human description of why the mcap library failed on a file."""
    name = type(err).__name__
    text = str(err).strip().splitlines()[0] if str(err).strip() else ""
    low = f"{name} {text}".lower()
    if "endoffile" in low or "end of file" in low or isinstance(err, EOFError):
        return "file is truncated or was not finished (no complete footer)"
    if "magic" in low:
        return "not an MCAP file (bad magic bytes)"
    if "crc" in low:
        return f"CRC mismatch ({text or name}): the file is corrupted"
    if isinstance(err, MemoryError) or "limit" in low:
        return f"corrupted record length ({text or name})"
    return f"damaged MCAP data ({name}{': ' + text if text else ''})"


#: Output produced by one decompressor call: the chunk's record heads are checked piece by piece,
#: so a chunk whose records are not valid is refused after about this much output, not after all
#: of it (an lz4 chunk holds at most about 255 times its size: a few MB may decompress to 1 GiB).
_DECOMPRESS_PIECE_BYTES = 1 << 20
#: Chunks claiming at most this much are decompressed in one piece and checked by
#: :func:`chunk_records` alone (the bytes held are bounded by it; tdoa writes 1 MiB chunks, and a
#: second pass over their heads and a copy of the output would slow every reading pass).
_CHECK_HEADS_ABOVE_BYTES = 4 << 20
#: The opcodes a chunk may hold (the MCAP specification lists Schema, Channel and Message).
_CHUNK_OPCODES = frozenset((Opcode.SCHEMA, Opcode.CHANNEL, 0x05))


class ChunkDamageError(ValueError):
    """The records inside a chunk are not laid out as MCAP lays them out (the text says how)."""


def _check_heads(data: bytes | bytearray, pos: int, claimed: int) -> int:
    """Check the record heads of a chunk's records from ``pos`` on; return the next head's offset.

    Each complete head must have an opcode a chunk holds (:data:`_CHUNK_OPCODES`), a length of at
    most one :data:`MAX_MESSAGE_BYTES` message, and end within the ``claimed`` chunk size.
    """
    head = _RECORD_HEAD.unpack_from
    have = len(data)
    while pos + _RECORD_HEAD_BYTES <= have:
        opcode, length = head(data, pos)
        if opcode not in _CHUNK_OPCODES:
            raise ChunkDamageError(
                f"a chunk holds a record with opcode 0x{opcode:02x} at byte {pos} of its data "
                "(a chunk holds only schemas, channels and messages): the file is corrupted"
            )
        if length > MAX_MESSAGE_BYTES + _MESSAGE_FIXED_BYTES:
            what = "a message of" if opcode == 0x05 else "a record of"
            size = length - _MESSAGE_FIXED_BYTES if opcode == 0x05 else length
            raise LogFormatError(
                f"{what} {size} bytes exceeds the limit of {MAX_MESSAGE_BYTES} bytes; refusing it"
            )
        pos += _RECORD_HEAD_BYTES + length
        if pos > claimed:
            raise ChunkDamageError(
                f"a chunk's record runs to byte {pos}, past the {claimed} bytes the chunk claims: "
                "the file is corrupted"
            )
    return pos


def _decompress_bounded(chunk: Chunk, name: str) -> bytes:
    """Return a chunk's records, decompressed with an output limit.

    The limit is :data:`MAX_CHUNK_BYTES`, ratio :data:`MAX_CHUNK_RATIO`: the claimed size is
    checked before any work, and the decompressor never produces more than the claim. The output
    of a chunk claiming more than :data:`_CHECK_HEADS_ABOVE_BYTES` comes in pieces of
    :data:`_DECOMPRESS_PIECE_BYTES` whose record heads are checked as they arrive
    (:func:`_check_heads`): a chunk of zeros, or one message longer than
    :data:`MAX_MESSAGE_BYTES`, is refused after the piece that shows it.
    """
    claimed = int(chunk.uncompressed_size)
    allowed = min(
        MAX_CHUNK_BYTES, max(MIN_CHUNK_ALLOWANCE_BYTES, MAX_CHUNK_RATIO * len(chunk.data))
    )
    if claimed > allowed:
        raise LogFormatError(
            f"{name}: a chunk claims {claimed} bytes uncompressed from {len(chunk.data)} bytes "
            f"(limit {allowed}: ratio {MAX_CHUNK_RATIO}, at most {MAX_CHUNK_BYTES}); refusing "
            "a possible decompression bomb"
        )
    if chunk.compression == "":
        return chunk.data
    if chunk.compression == "zstd":
        reader = zstandard.ZstdDecompressor().stream_reader(chunk.data, read_across_frames=True)

        def piece(n: int) -> bytes:
            return reader.read(n)

    elif chunk.compression == "lz4":
        import lz4.frame

        lz4d = lz4.frame.LZ4FrameDecompressor()
        pending = [chunk.data]

        def piece(n: int) -> bytes:
            if lz4d.eof:
                return b""
            return cast(bytes, lz4d.decompress(pending.pop() if pending else b"", max_length=n))

    else:
        raise LogFormatError(f"{name}: unsupported chunk compression {chunk.compression!r}")
    if claimed <= _CHECK_HEADS_ABOVE_BYTES:  # in one piece, as bytes (no copy)
        data = piece(claimed + 1)
        while len(data) <= claimed:
            more = piece(claimed + 1 - len(data))
            if not more:
                break
            data += more
    else:
        data = _decompress_checked(piece, claimed, name)
    if len(data) != claimed:
        raise LogFormatError(
            f"{name}: a chunk decompresses to {'more' if len(data) > claimed else len(data)} "
            f"bytes, not the {claimed} it claims: the file is corrupted"
        )
    return data


def _decompress_checked(piece: Callable[[int], bytes], claimed: int, name: str) -> bytes:
    """Decompress in pieces, checking the record heads as they come (:func:`_check_heads`)."""
    buf = bytearray()
    pos = 0
    try:
        while len(buf) <= claimed:
            more = piece(min(_DECOMPRESS_PIECE_BYTES, claimed + 1 - len(buf)))
            if not more:
                break
            buf += more
            pos = _check_heads(buf, pos, claimed)
    except (ChunkDamageError, LogFormatError) as err:
        raise LogFormatError(f"{name}: {err}") from err
    return bytes(buf)


_RECORD_HEAD = struct.Struct("<BQ")
_MESSAGE_HEAD = struct.Struct("<HIQQ")
_OP_MESSAGE = 0x05
#: record head (opcode u8, length u64) and a Message's fixed fields (channel u16, sequence u32,
#: log and publish time u64)
_RECORD_HEAD_BYTES = 9
_MESSAGE_FIXED_BYTES = 22


_U16_U16 = struct.Struct("<HH")
_U32 = struct.Struct("<I")


class _NotExact(Exception):
    """A field of a chunk record runs past the record (:func:`_chunk_channel` declines it)."""


def _prefixed_str(data: bytes, at: int, end: int) -> tuple[str, int]:
    """Return the u32-length-prefixed UTF-8 string at ``data[at:]`` and the offset after it.

    Raises :class:`_NotExact` when the prefix or the string runs past ``end``.
    """
    if at + 4 > end:
        raise _NotExact
    (n,) = _U32.unpack_from(data, at)
    at += 4
    if at + n > end:
        raise _NotExact
    return str(data[at : at + n], "utf-8"), at + n


def _chunk_channel(data: bytes, start: int, end: int) -> Channel | None:
    """Return the channel record in ``data[start:end]``, or None unless it is laid out exactly.

    Exactly: every field as ``mcap``'s ``Channel.read`` reads it (u16 id, u16 schema id, the
    topic and message encoding as u32-prefixed UTF-8, a u32 byte length of the metadata, then
    prefixed key and value strings while the metadata lasts) within the record, filling it to
    its last byte. Then ``Channel.read`` reads the same bytes and gives the same record; any
    other record (None) is left to it, which names the damage (:func:`chunk_records`). One
    ``struct`` unpack per field instead of the reader's stream reads.
    """
    if start + 8 > end:
        return None
    cid, sid = _U16_U16.unpack_from(data, start)
    try:
        topic, at = _prefixed_str(data, start + 4, end)
        encoding, at = _prefixed_str(data, at, end)
        if at + 4 > end:
            return None
        (n,) = _U32.unpack_from(data, at)
        at += 4
        stop = at + n
        metadata: dict[str, str] = {}
        while at < stop:
            key, at = _prefixed_str(data, at, end)
            metadata[key], at = _prefixed_str(data, at, end)
    except (UnicodeDecodeError, _NotExact):
        return None
    if at != end:
        return None
    return Channel(
        id=cid, topic=topic, message_encoding=encoding, metadata=metadata, schema_id=sid
    )


def chunk_records(chunk: Chunk) -> list[Any]:
    """Return the records of an uncompressed chunk, as ``mcap.stream_reader.breakup_chunk`` does.

    The same records (``Message``, ``Schema``, ``Channel``; other opcodes skipped) and the same
    CRC check, with the messages parsed by one ``struct`` unpack each instead of the reader's
    field-by-field stream reads (about a third of a ``report`` pass, ``docs/benchmarks.md``),
    and the channels likewise when laid out exactly (:func:`_chunk_channel`); schemas, and
    channels that are not, are parsed by ``mcap`` itself. A CRC mismatch is
    left to ``breakup_chunk``, which raises its ``CRCValidationError``. Records that are not laid
    out as the specification says (a record running past the chunk's end, a message shorter than
    its fixed fields, an opcode a chunk does not hold, e.g. the reserved 0x00 of a run of zeros, a
    schema or channel whose fields do not fill its length) raise :class:`ChunkDamageError` at
    once: ``breakup_chunk`` would skip foreign opcodes one by one, read on past a damaged length,
    and report the chunk's end as the end of the file (a false "truncated").
    """
    data = chunk.data
    if chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
        return breakup_chunk(chunk, validate_crc=True)  # raises its CRCValidationError
    end = len(data)
    if not isinstance(data, bytes):
        data = bytes(data)
    out: list[Any] = []
    append = out.append
    head = _RECORD_HEAD.unpack_from
    fixed = _MESSAGE_HEAD.unpack_from
    view: io.BytesIO | None = None
    pos = 0
    while pos < end:
        if pos + _RECORD_HEAD_BYTES > end:
            raise ChunkDamageError(
                f"a chunk ends {end - pos} bytes into a record head: the file is corrupted"
            )
        opcode, length = head(data, pos)
        start = pos + _RECORD_HEAD_BYTES
        pos = start + length
        if pos > end:
            raise ChunkDamageError(
                f"a chunk's record runs to byte {pos}, past the {end} bytes the chunk claims: "
                "the file is corrupted"
            )
        if opcode == _OP_MESSAGE:
            if length < _MESSAGE_FIXED_BYTES:
                raise ChunkDamageError(
                    f"a message of {length} bytes in a chunk is shorter than its "
                    f"{_MESSAGE_FIXED_BYTES} bytes of fixed fields: the file is corrupted"
                )
            channel_id, sequence, log_time, publish_time = fixed(data, start)
            append(
                Message(
                    channel_id, log_time, data[start + _MESSAGE_FIXED_BYTES : pos], publish_time,
                    sequence,
                )
            )
        elif opcode == Opcode.CHANNEL and (ch := _chunk_channel(data, start, pos)) is not None:
            append(ch)
        elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
            # parsed as breakup_chunk parses it: from here to the end of the chunk (its fields
            # are read one by one; a damaged inner length reads on into the next record); the
            # chunk's bytes are shared, not copied from here on (a copy per record made a chunk
            # of many channels quadratic: 0.58 s for the 23 626 channels of a 1 MB chunk)
            if view is None:
                view = io.BytesIO(data)
            view.seek(start)
            stream = ReadDataStream(view)
            try:
                rec = Schema.read(stream) if opcode == Opcode.SCHEMA else Channel.read(stream)
            except _DAMAGE_ERRORS:
                rec = None
            if rec is None or stream.count != length:  # not as the spec lays it out
                kind = "schema" if opcode == Opcode.SCHEMA else "channel"
                raise ChunkDamageError(
                    f"a {kind} record in a chunk does not fill its {length} bytes: the file is "
                    "corrupted"
                )
            append(rec)
        else:
            raise ChunkDamageError(
                f"a chunk holds a record with opcode 0x{opcode:02x} at byte {pos - length - 9} of "
                "its data (a chunk holds only schemas, channels and messages): the file is "
                "corrupted"
            )
    return out


class _IndexSkippingReader(StreamReader):
    """A ``StreamReader`` that skips the message index records instead of parsing them.

    A pass reads every message anyway and never looks at the indexes that follow each chunk;
    parsing them (one ``read8`` per message and time) was a tenth of a ``report`` pass. Their
    bytes are still read, so the data section's CRC still covers them.
    """

    def _read_record(self, opcode: int, length: int) -> Any:
        if opcode == Opcode.MESSAGE_INDEX:
            self._stream.read(length)
            return None
        return super()._read_record(opcode, length)


_MESSAGE_RECORD_HEAD = struct.Struct("<BQHIQQ")
_INDEX_HEAD = struct.Struct("<BQHI")
_OP_MESSAGE_INDEX = 0x07

AddMessage = Callable[[int, int, bytes, int, int], None]
#: one message for :data:`AddMany`: ``(channel_id, log_time, data, publish_time, sequence)``
MessageItem = tuple[int, int, bytes, int, int]
AddMany = Callable[[Sequence[MessageItem]], None]


class _PackedIndex(MessageIndex):
    """A ``MessageIndex`` whose record is written with two ``struct`` packs.

    ``mcap``'s ``MessageIndex.write`` writes each (log time, offset) entry with two ``write8``
    calls (two Python calls and two buffer writes per message, when the writer finalises a
    chunk); this writes the same bytes (opcode 0x07, u64 record length, u16 channel id, u32
    byte length of the entries, then u64 log time and u64 offset per entry,
    [mcap.dev/spec](https://mcap.dev/spec)) at once.
    """

    def write(self, stream: Any) -> None:
        """Write the record to ``stream`` (an ``mcap`` ``RecordBuilder``)."""
        n = len(self.records)
        stream.write(_INDEX_HEAD.pack(_OP_MESSAGE_INDEX, 6 + 16 * n, self.channel_id, 16 * n))
        if n:
            stream.write(struct.pack(f"<{2 * n}Q", *itertools.chain.from_iterable(self.records)))


def _lean_state(writer: Writer) -> tuple[Any, Any, int, Callable[[], None]] | None:
    """Return the private state of ``mcap`` 1.x's ``Writer`` that the lean paths use, or None."""
    try:
        stats = writer._Writer__statistics  # type: ignore[attr-defined]
        builder = writer._Writer__chunk_builder  # type: ignore[attr-defined]
        chunk_size = int(writer._Writer__chunk_size)  # type: ignore[attr-defined]
        finalize = writer._Writer__finalize_chunk  # type: ignore[attr-defined]
        if builder is None:
            return None
        for name in ("record_writer", "message_indices", "num_messages", "message_start_time"):
            getattr(builder, name)
        builder.record_writer._buffer.tell()
        _ = stats.channel_message_counts
        _ = (stats.message_count, stats.message_start_time, stats.message_end_time)
    except AttributeError:
        return None
    return stats, builder, chunk_size, finalize


def lean_add_message(writer: Writer) -> AddMessage | None:
    """Return ``writer.add_message`` without its per-message Python overhead, or None.

    ``mcap``'s ``Writer.add_message`` builds a ``Message`` object and writes it field by field
    through the record builder (ten buffer writes and a seek back per message: 3.5 us, the
    largest cost of a ``denoise`` pass, ``benchmarks/writer_cost.py``). This does the same
    bookkeeping on the writer's own state (statistics, the open chunk's times and message
    index, the chunk size check) and writes each record with one ``struct`` pack, so the file
    is the same bytes (``tests/test_lean_writer.py`` checks it against the stock writer).
    It reads the writer's private attributes of ``mcap`` 1.x (the dependency is pinned below 2):
    when they are not there, or the writer does not chunk, None, and the stock method is used.
    Arguments are positional: ``channel_id, log_time, data, publish_time, sequence``.
    """
    state = _lean_state(writer)
    if state is None:
        return None
    stats, builder, chunk_size, finalize = state
    counts = stats.channel_message_counts
    pack = _MESSAGE_RECORD_HEAD.pack
    indices = builder.message_indices  # cleared (not replaced) when a chunk is finalised
    rec = builder.record_writer

    def add(channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int) -> None:
        if stats.message_count == 0 or log_time < stats.message_start_time:
            stats.message_start_time = log_time
        if log_time > stats.message_end_time:  # noqa: PLR1730 - an if is cheaper than max()
            stats.message_end_time = log_time
        counts[channel_id] += 1
        stats.message_count += 1
        if builder.num_messages == 0 or log_time < builder.message_start_time:
            builder.message_start_time = log_time
        if log_time > builder.message_end_time:  # noqa: PLR1730 - as above
            builder.message_end_time = log_time
        buf = rec._buffer  # a new buffer after each chunk
        index = indices.get(channel_id)
        if not index:
            index = indices[channel_id] = _PackedIndex(channel_id=channel_id, records=[])
        index.records.append((log_time, buf.tell()))
        builder.num_messages += 1
        size = _MESSAGE_FIXED_BYTES + len(data)
        buf.write(pack(_OP_MESSAGE, size, channel_id, sequence, log_time, publish_time))
        buf.write(data)
        if buf.tell() > chunk_size:
            finalize()

    return add


def lean_add_many(writer: Writer) -> AddMany | None:
    """Return a function that adds a run of messages to ``writer`` as :func:`lean_add_message`.

    The same bytes as one ``add_message`` per item, in order; the bookkeeping that
    :func:`lean_add_message` does per message is done once per chunk's share of the run (the
    statistics' and the chunk's times from ``min``/``max`` of the run, the per-channel counts by
    one ``Counter``), and the records of that share are joined and written with one buffer write.
    Only the message index entries and the record heads stay per message. None when
    :func:`lean_add_message` would be None.
    """
    state = _lean_state(writer)
    if state is None:
        return None
    stats, builder, chunk_size, finalize = state
    counts = stats.channel_message_counts
    pack = _MESSAGE_RECORD_HEAD.pack
    indices = builder.message_indices
    rec = builder.record_writer
    head_bytes = _RECORD_HEAD_BYTES + _MESSAGE_FIXED_BYTES
    channel_of = operator.itemgetter(0)
    time_of = operator.itemgetter(1)

    def add_many(items: Sequence[MessageItem]) -> None:
        n = len(items)
        i = 0
        while i < n:
            buf = rec._buffer  # a new buffer after each chunk
            off = buf.tell()
            parts: list[bytes] = []
            put = parts.append
            j = i
            for channel_id, log_time, data, publish_time, sequence in itertools.islice(
                items, i, None
            ):
                index = indices.get(channel_id)
                if not index:
                    index = indices[channel_id] = _PackedIndex(channel_id=channel_id, records=[])
                index.records.append((log_time, off))
                put(pack(_OP_MESSAGE, _MESSAGE_FIXED_BYTES + len(data), channel_id, sequence,
                         log_time, publish_time))
                put(data)
                off += head_bytes + len(data)
                j += 1
                if off > chunk_size:
                    break
            run = items[i:j] if i or j < n else items
            lo = min(map(time_of, run))
            hi = max(map(time_of, run))
            if stats.message_count == 0 or lo < stats.message_start_time:
                stats.message_start_time = lo
            if hi > stats.message_end_time:  # noqa: PLR1730 - as in lean_add_message
                stats.message_end_time = hi
            for channel_id, m in Counter(map(channel_of, run)).items():
                counts[channel_id] += m
            stats.message_count += j - i
            if builder.num_messages == 0 or lo < builder.message_start_time:
                builder.message_start_time = lo
            if hi > builder.message_end_time:  # noqa: PLR1730 - as above
                builder.message_end_time = hi
            builder.num_messages += j - i
            buf.write(b"".join(parts))
            i = j
            if off > chunk_size:
                finalize()

    return add_many


def _check_size(record: Any, name: str) -> None:
    if isinstance(record, Message | Attachment) and len(record.data) > MAX_MESSAGE_BYTES:
        what = "a message" if isinstance(record, Message) else "an attachment"
        raise LogFormatError(
            f"{name}: {what} of {len(record.data)} bytes exceeds the limit of "
            f"{MAX_MESSAGE_BYTES} bytes; refusing it"
        )


class _SignalWakeup:
    """A pipe the C-level signal handler writes to (:func:`signal.set_wakeup_fd`), process-wide.

    CPython runs a Python signal handler only between bytecodes: a signal that lands just before
    the interpreter enters a blocking ``read()`` of a pipe is noted, but the read goes on
    blocking, and a half-fed pipe that never gets more data would hang the command past its
    Ctrl-C or SIGTERM. Waiting in ``select`` on the pipe *and* this wakeup fd first closes that
    window: a signal that arrived before the ``select`` has already written its byte, so the
    ``select`` returns at once and the handler runs.
    """

    fd: int | None = None

    @classmethod
    def get(cls) -> int | None:
        """Return the wakeup fd to select on (None off the main thread or where unavailable)."""
        if cls.fd is not None:
            return cls.fd
        if threading.current_thread() is not threading.main_thread() or not hasattr(
            signal, "set_wakeup_fd"
        ):
            return None
        r, w = os.pipe()
        os.set_blocking(r, False)
        os.set_blocking(w, False)
        try:
            old = signal.set_wakeup_fd(w, warn_on_full_buffer=False)
        except (ValueError, OSError):
            os.close(r)
            os.close(w)
            return None
        if old != -1:  # someone else's (e.g. an event loop): leave theirs in place
            signal.set_wakeup_fd(old)
            os.close(r)
            os.close(w)
            return None
        cls.fd = r
        return r


def _wait_readable(fd: int) -> None:
    """Block until ``fd`` is readable, or return early once a handled signal has arrived."""
    wake = _SignalWakeup.get()
    if wake is None:
        return
    ready, _, _ = select.select([fd, wake], [], [])
    if wake in ready:  # the handler runs at the next bytecode; drain so the loop cannot spin
        with contextlib.suppress(BlockingIOError):
            while os.read(wake, 512):
                pass


class _HashingReader(io.RawIOBase):
    """Wraps a binary stream: counts and hashes the bytes read (the input's digest).

    A pipe or other stream (not a regular file) is read from its file descriptor directly, each
    read first waiting in ``select`` together with the signal wakeup fd (:class:`_SignalWakeup`),
    so a stop signal is never lost while the command waits for input. The stream must not have
    been read before (``InputLog`` makes the reader before the first read).
    """

    def __init__(self, raw: BinaryIO) -> None:
        self._raw = raw
        self.sha256 = hashlib.sha256()
        self.n_bytes = 0
        self._fd: int | None = None
        with contextlib.suppress(AttributeError, OSError, ValueError, io.UnsupportedOperation):
            fd = raw.fileno()
            if not stat.S_ISREG(os.fstat(fd).st_mode):
                self._fd = fd

    def readable(self) -> bool:
        return True

    def _read_stream(self, fd: int, n: int) -> bytes:
        """At most ``n`` bytes of the stream (fewer when fewer are there; b"" at its end)."""
        _wait_readable(fd)
        return os.read(fd, n)

    def _got(self, data: bytes) -> bytes:
        self.sha256.update(data)
        self.n_bytes += len(data)
        return data

    def readinto(self, b: Any) -> int:
        fd = self._fd
        data = self._read_stream(fd, len(b)) if fd is not None else self._raw.read(len(b))
        n = len(data)
        b[:n] = data
        self._got(data)
        return n

    def read(self, size: int | None = -1) -> bytes:
        fd = self._fd
        if fd is None:
            return self._got(self._raw.read(-1 if size is None else size))
        parts: list[bytes] = []
        want = -1 if size is None or size < 0 else size
        got = 0
        while want < 0 or got < want:
            part = self._read_stream(fd, 1 << 16 if want < 0 else min(want - got, 1 << 20))
            if not part:
                break
            parts.append(part)
            got += len(part)
        return self._got(b"".join(parts))


class _SummaryCrcTap:
    """Pass reads through to the parser's stream, keeping a CRC-32 of them.

    After :meth:`start`, it keeps the CRC-32 of what was read, as it stood before the latest read.

    The mcap parser reads a Footer field by field, so when the Footer arrives the latest read was
    its ``summary_crc`` field and :attr:`crc_before_last` covers the summary section up to and
    including ``summary_offset_start`` (the span the MCAP spec's summary CRC covers).
    """

    def __init__(self, raw: IO[bytes]) -> None:
        self._raw = raw
        self._crc: int | None = None
        self.crc_before_last = 0

    def start(self) -> None:
        self._crc = 0
        self.crc_before_last = 0

    def read(self, size: int = -1) -> bytes:
        data = self._raw.read(size)
        if self._crc is not None:
            self.crc_before_last = self._crc
            self._crc = zlib.crc32(data, self._crc)
        return data


@dataclass
class InputLog:
    """One pass over an MCAP log's data-section records, in file order.

    Use as a context manager; iterate :meth:`records`. Schemas and channels are collected as they
    come (``schemas``, ``channels``); after the pass, ``sha256`` is the digest of the input bytes.
    """

    path: str
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    #: ids of the channels only the summary section defines (yielded after the data section)
    summary_only: set[int] = field(default_factory=set)
    header: Header | None = None
    _stream: BinaryIO | None = None
    _hasher: _HashingReader | None = None
    _size: int | None = None
    _stat: os.stat_result | None = None

    @property
    def name(self) -> str:
        """The input's name in messages (``-`` is ``<stdin>``)."""
        return display_name(self.path)

    def __enter__(self) -> InputLog:
        if self.path == STDIO:
            raw: BinaryIO = sys.stdin.buffer
        else:
            p = Path(self.path)
            if not p.exists():
                raise LogFormatError(f"{self.name}: no such file")
            if p.is_dir():
                raise LogFormatError(f"{self.name}: is a folder, not an MCAP file")
            try:
                raw = open(p, "rb")
            except OSError as err:
                raise LogFormatError(f"{self.name}: cannot open ({err.strerror})") from err
            self._stat = os.fstat(raw.fileno())
            # a FIFO, /dev/stdin, <(cmd) or a device: a stream of unknown length, read as ``-``
            self._size = self._stat.st_size if stat.S_ISREG(self._stat.st_mode) else None
            note_input(self._stat)
            _OPEN_INPUTS.append(self)
        self._stream = raw
        self._hasher = _HashingReader(raw)
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        if isinstance(exc, RecursionError | OverflowError | MemoryError):
            # a runtime limit hit by this file's data: the CLI names the file (not a bug)
            with contextlib.suppress(AttributeError):
                exc.tdoa_input = self.name  # type: ignore[union-attr]
        if self._stream is not None and self.path != STDIO:
            self._stream.close()  # also releases the lock of lock_for_rewrite
            with contextlib.suppress(ValueError):
                _OPEN_INPUTS.remove(self)

    def lock_for_rewrite(self) -> os.stat_result:
        """Lock the input for an in-place rewrite and return the stat of the locked file.

        The lock is a ``flock``, exclusive; it waits for another tdoa command rewriting it.

        When the path no longer is the opened file once the lock is held (another command
        replaced it meanwhile) and nothing was read yet, the new file is opened instead, so
        concurrent in-place runs apply one after the other and none is lost.
        """
        assert self._stream is not None and self._stat is not None
        if not stat.S_ISREG(self._stat.st_mode):
            raise OutputError(
                f"{self.name}: is not a regular file (a pipe or device); it cannot be rewritten "
                "in place: give -o FILE"
            )
        while True:
            fd = self._stream.fileno()
            if _flock is not None:
                try:
                    _flock(fd, _LOCK_EX | _LOCK_NB)
                except BlockingIOError:
                    _flock(fd, _LOCK_EX)  # another command rewrites it: wait for it
            try:
                now = os.stat(self.path)
            except FileNotFoundError:
                raise OutputError(
                    f"{self.name}: was removed while waiting to rewrite it; nothing written"
                ) from None
            locked = os.fstat(fd)
            if same_file(now, locked) and same_file(locked, self._stat):
                return locked
            if self.bytes_read:
                raise OutputError(
                    f"{self.name}: changed on disk before it could be locked; nothing written, "
                    "run the command again"
                )
            self._stream.close()
            try:
                self._stream = open(self.path, "rb")  # noqa: SIM115 - closed in __exit__
            except OSError as err:
                raise LogFormatError(f"{self.name}: cannot open ({err.strerror})") from err
            self._stat = os.fstat(self._stream.fileno())
            self._size = self._stat.st_size
            note_input(self._stat)
            self._hasher = _HashingReader(self._stream)

    @property
    def sha256(self) -> str:
        """The SHA-256 (hex) of the input bytes read so far."""
        assert self._hasher is not None
        return self._hasher.sha256.hexdigest()

    @property
    def bytes_read(self) -> int:
        """Bytes of the input read so far (for progress)."""
        return self._hasher.n_bytes if self._hasher is not None else 0

    @property
    def size_bytes(self) -> int | None:
        """The input file's size; None for a pipe (or before the log is opened)."""
        return self._size

    def records(self) -> Iterator[Schema | Channel | Message | Metadata | Attachment]:
        """Yield the data section's schemas, channels, messages, metadata and attachments.

        Reads on through the summary to the footer so that a truncated file is an error (after
        its complete records were yielded: callers must not commit output before the pass ends).
        Then the schemas and channels that only the summary section defines (ids in
        :attr:`summary_only`), so that a copy keeps them.
        """
        assert self._hasher is not None
        if self._size == 0:
            raise LogFormatError(f"{self.name}: empty file, not an MCAP log")
        limit = self._size if self._size is not None else 1 << 30
        buffered = io.BufferedReader(self._hasher, buffer_size=1 << 16)
        tap = _SummaryCrcTap(buffered)
        reader = _IndexSkippingReader(
            cast(IO[bytes], tap),
            validate_crcs=True,
            record_size_limit=max(limit, 1 << 16),
            emit_chunks=True,
        )
        head = buffered.peek(len(_MAGIC))[: len(_MAGIC)]
        if head and not (head.startswith(_MAGIC) or _MAGIC.startswith(head)):
            raise LogFormatError(f"{self.name}: not an MCAP file (no MCAP magic at the start)")
        in_data = True
        n_records = 0
        got_footer = False
        seen: Counter[type] = Counter()
        stats: Statistics | None = None
        summary_only: list[Schema | Channel] = []
        channels = self.channels
        try:
            for record in self._unchunked(reader.records):
                n_records += 1
                if in_data and type(record) is Message:  # the common case first
                    seen[Message] += 1
                    if record.channel_id not in channels:
                        raise LogFormatError(
                            f"{self.name}: message on unknown channel id {record.channel_id}: "
                            "the file is corrupted"
                        )
                    yield record
                    continue
                if isinstance(record, Header):
                    self.header = record
                    continue
                if isinstance(record, DataEnd):
                    in_data = False
                    tap.start()
                    continue
                if isinstance(record, Footer):
                    if not in_data and record.summary_crc not in (0, tap.crc_before_last):
                        raise LogFormatError(
                            f"{self.name}: CRC mismatch in the summary section: the file is "
                            "corrupted"
                        )
                    if stats is not None:
                        self._check_statistics(stats, seen)
                    got_footer = True  # the reader goes on to check the closing magic
                    # schemas and channels only the summary holds (a writer registers a channel
                    # in the next chunk, so one with no message after it is in the summary only)
                    yield from self._summary_only(summary_only)
                    continue
                if not in_data:
                    if isinstance(record, Statistics):
                        stats = record
                    elif isinstance(record, Schema | Channel):
                        summary_only.append(record)
                    continue
                seen[type(record)] += 1
                if isinstance(record, Schema):
                    self.schemas.setdefault(record.id, record)
                elif isinstance(record, Channel):
                    if record.schema_id != 0 and record.schema_id not in self.schemas:
                        raise LogFormatError(
                            f"{self.name}: channel {record.topic!r} refers to schema "
                            f"{record.schema_id}, which the file does not define"
                        )
                    if record.id in self.channels:
                        continue
                    self.channels[record.id] = record
                elif isinstance(record, Message):
                    if record.channel_id not in self.channels:
                        raise LogFormatError(
                            f"{self.name}: message on unknown channel id {record.channel_id}: "
                            "the file is corrupted"
                        )
                elif not isinstance(record, Metadata | Attachment):
                    continue
                yield record
        except LogFormatError:
            raise
        except _DAMAGE_ERRORS as err:
            if n_records == 0 and (self._hasher.n_bytes == 0):
                raise LogFormatError(f"{self.name}: empty input, not an MCAP log") from err
            if self._truncated(err):
                raise LogFormatError(f"{self.name}: {self._truncated_at()}") from err
            raise LogFormatError(f"{self.name}: {describe_damage(err)}") from err
        if not got_footer:
            raise LogFormatError(f"{self.name}: {self._truncated_at()}")

    def data_channels(self) -> list[Channel]:
        """Return the channels read so far that the data section defines (not :attr:`summary_only`).

        A summary-only channel carries no message: it never counts as a topic the input has.
        """
        return [ch for cid, ch in self.channels.items() if cid not in self.summary_only]

    def _summary_only(self, records: list[Schema | Channel]) -> Iterator[Schema | Channel]:
        """Yield the summary's schemas and channels that the data section did not define.

        Schemas first, whatever their order in the summary. A summary-only channel that refers
        to a schema defined nowhere carries no message and cannot be copied: it is left out
        (a file whose data section is intact stays readable).
        """
        for record in records:
            if isinstance(record, Schema) and record.id not in self.schemas:
                self.schemas[record.id] = record
                yield record
        for record in records:
            if not isinstance(record, Channel) or record.id in self.channels:
                continue
            if record.schema_id != 0 and record.schema_id not in self.schemas:
                continue
            self.channels[record.id] = record
            self.summary_only.add(record.id)
            yield record

    def _truncated_at(self) -> str:
        end = self._size if self._size is not None else self.bytes_read
        return f"truncated at byte {end} (the data ends before the MCAP footer)"

    def _truncated(self, err: BaseException) -> bool:
        """Tell whether the reader failed because the data ran out.

        That is a short read (``EndOfFile``, a short ``struct`` unpack) or, in a regular file
        without its closing magic, a record longer than the rest of the file (with the closing
        magic it is a damaged length).
        """
        low = f"{type(err).__name__} {err}".lower()
        if isinstance(err, EOFError) or "endoffile" in low or "unpack requires" in low:
            return True
        if "limit" not in low or self._size is None or self._stream is None:
            return False
        try:
            with open(self.path, "rb") as f:
                f.seek(max(0, self._size - len(_MAGIC)))
                return f.read(len(_MAGIC)) != _MAGIC
        except OSError:
            return False

    def _unchunked(self, records: Iterator[Any]) -> Iterator[Any]:
        """Yield the reader's records with each chunk replaced by its records.

        Chunks are decompressed within the limits of :func:`_decompress_bounded`; messages and
        attachments within :data:`MAX_MESSAGE_BYTES`.
        """
        name = self.name
        for record in records:
            if isinstance(record, Chunk):
                data = _decompress_bounded(record, name)
                plain = dataclasses.replace(record, compression="", data=data)
                try:
                    inner = chunk_records(plain)
                except ChunkDamageError as err:
                    raise LogFormatError(f"{name}: {err}") from err
                if len(data) <= MAX_MESSAGE_BYTES:  # no record in it can be larger
                    yield from inner
                    continue
                for rec in inner:
                    _check_size(rec, name)
                    yield rec
            else:
                _check_size(record, name)
                yield record

    def _check_statistics(self, stats: Statistics, seen: Counter[type]) -> None:
        """Check that the summary's record counts match the data section.

        A skipped record, e.g. a chunk whose opcode was damaged into an unknown one, would
        otherwise go unnoticed.
        """
        for kind, claimed, what in (
            (Message, stats.message_count, "messages"),
            (Metadata, stats.metadata_count, "metadata records"),
            (Attachment, stats.attachment_count, "attachments"),
        ):
            if seen[kind] != claimed:
                raise LogFormatError(
                    f"{self.name}: the summary counts {claimed} {what} but the data section holds "
                    f"{seen[kind]}: the file is damaged"
                )


#: The inputs open in this process (an in-place :class:`OutputLog` finds and locks its own).
_OPEN_INPUTS: list[InputLog] = []


def _inherit_owner_and_mode(tmp: str, old: os.stat_result) -> None:
    """Give an in-place rewrite's new file the replaced file's owner, group and permissions.

    Owner and group are kept when the process may set them (root; or the group alone, for an
    owner in that group), else the new file is the running user's (as gawk's ``inplace``).
    The setuid, setgid and sticky bits are never kept (docs/reliability.md, hostile
    conditions item 15).
    """
    try:
        os.chown(tmp, old.st_uid, old.st_gid)
    except PermissionError:
        with contextlib.suppress(OSError):
            os.chown(tmp, -1, old.st_gid)
    except OSError:
        pass
    with contextlib.suppress(OSError):
        os.chmod(tmp, stat.S_IMODE(old.st_mode) & 0o777)


def _open_input_at(path: str) -> InputLog | None:
    for log in reversed(_OPEN_INPUTS):
        if log.path == path:
            return log
    return None


def open_input(path: str | Path) -> InputLog:
    """Return an :class:`InputLog` for a path or ``-`` (stdin, a pipe is fine)."""
    return InputLog(str(path))


class OutputLog:
    """An MCAP being written: atomic, refuses to overwrite, copies records through unchanged.

    ``target`` is a path or ``-`` (stdout). ``replace_input`` allows the target to be the
    command's own input (in-place annotation): the complete new file replaces it at
    :meth:`commit`. Use as a context manager: leaving it with an exception removes the temporary
    file and leaves the target untouched.

    ``source`` (in place: the input, found by itself) is the log copied through: the output's
    Header keeps its ``profile`` and has the ``library`` of :func:`header_library`. The Header is
    written at the first record, when the source's Header has been read.
    """

    def __init__(
        self,
        target: str | Path,
        *,
        force: bool = False,
        replace_input: bool = False,
        chunk_size: int = 1 << 20,
        compression: CompressionType = CompressionType.ZSTD,
        source: InputLog | None = None,
    ) -> None:
        self.target = str(target)
        self._source = source
        self._to_stdout = self.target == STDIO
        self._force = force
        self._special = False
        self._expect: os.stat_result | None = None
        self._lock_file: IO[bytes] | None = None
        if self._to_stdout:
            if sys.stdout.isatty():
                raise OutputError(
                    "refusing to write binary MCAP to a terminal: give -o FILE or pipe the output"
                )
            folder = Path(tempfile.gettempdir())
        else:
            p = Path(self.target)
            folder = p.parent if str(p.parent) else Path(".")
            if not folder.is_dir():
                raise OutputError(
                    f"{self.target}: folder {str(folder)!r} does not exist; create it or choose "
                    "another output path"
                )
            if p.is_dir():
                raise OutputError(f"{self.target}: is a folder; give a file name")
            if replace_input:
                self._expect = self._lock_input()
                if self._source is None:
                    self._source = _open_input_at(self.target)
            else:
                self._special = check_target(self.target, force=force)
                if self._special:  # a pipe or device (maybe /dev/fd/N): spool in the temp folder
                    folder = Path(tempfile.gettempdir())
        try:
            fd, tmp = create_temporary(folder, ".mcap.part")
        except OSError as err:
            raise OutputError(
                f"{self.target}: cannot write in {str(folder)!r} ({err.strerror})"
            ) from err
        self._tmp = Path(tmp)
        # Until __init__ returns no ``with`` block owns the temporary file: anything raised here
        # (a signal that stops the command included) removes it before going on.
        try:
            if self._expect is not None:
                _inherit_owner_and_mode(tmp, self._expect)
            elif not (self._to_stdout or self._special):
                set_new_file_mode(tmp, self.target)
            # write errors during the pass (disk full, ulimit -f) name the output
            self._file: IO[bytes] = cast(
                IO[bytes], GuardedWriter(os.fdopen(fd, "wb"), output_name(self.target))
            )
            # data-section CRC on: every byte before the summary is covered by a checksum
            # (chunks alone would leave metadata, attachments and message indexes unprotected)
            self._writer = Writer(
                self._file, chunk_size=chunk_size, compression=compression, enable_data_crcs=True
            )
        except BaseException:
            with contextlib.suppress(OSError):
                if hasattr(self, "_file"):
                    self._file.close()
                else:
                    os.close(fd)
            with contextlib.suppress(FileNotFoundError):
                self._tmp.unlink()
            self._unlock()
            raise
        self._add_message = lean_add_message(self._writer) or self._writer.add_message
        self._add_many: AddMany = lean_add_many(self._writer) or self._add_each
        self._schema_map: dict[int, int] = {}
        self._channel_map: dict[int, int] = {}
        #: schema ids by content (name, encoding, data): an identical schema is written once
        self._schema_ids: dict[tuple[str, str, bytes], int] = {}
        self._topics: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self._n_channels = 0
        self._done = False
        self._started = False
        self.n_messages = 0

    def _start(self) -> None:
        """Write the MCAP Header, at the first record (the source's Header is known by then)."""
        if self._started:
            return
        self._started = True
        head = self._source.header if self._source is not None else None
        profile, library = (head.profile, head.library) if head is not None else ("", "")
        self._writer.start(profile=profile, library=header_library(library))

    def _lock_input(self) -> os.stat_result:
        """In place: lock the input being read (see :meth:`InputLog.lock_for_rewrite`)."""
        source = _open_input_at(self.target)
        if source is not None:
            return source.lock_for_rewrite()
        try:  # no InputLog open on it (a library caller): lock the target itself
            self._lock_file = open(self.target, "rb")  # noqa: SIM115 - closed by _unlock
        except OSError as err:
            raise OutputError(f"{self.target}: cannot open ({err.strerror})") from err
        if _flock is not None:
            _flock(self._lock_file.fileno(), _LOCK_EX)
        return os.fstat(self._lock_file.fileno())

    # -- context manager -------------------------------------------------------------------
    def __enter__(self) -> OutputLog:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        if not self._done:
            self.abort()

    def abort(self) -> None:
        """Drop the temporary file; the target is left as it was."""
        self._done = True
        with contextlib.suppress(Exception):
            self._file.close()
        with contextlib.suppress(FileNotFoundError):
            self._tmp.unlink()
        untrack_temporary(str(self._tmp))
        self._unlock()

    def _unlock(self) -> None:
        if self._lock_file is not None:
            self._lock_file.close()
            self._lock_file = None

    # -- copy-through ----------------------------------------------------------------------
    def copy_schema(self, schema: Schema) -> int:
        """Register an input schema unchanged (once) and return its id in the output."""
        self._start()
        if schema.id not in self._schema_map:
            self._schema_map[schema.id] = self._schema_id(
                schema.name, schema.encoding, bytes(schema.data)
            )
        return self._schema_map[schema.id]

    def _schema_id(self, name: str, encoding: str, data: bytes) -> int:
        """Return the id of this schema in the output, registered on first use.

        Identical schemas of the input, or of the input and tdoa's own, share one record.
        """
        key = (name, encoding, data)
        if key not in self._schema_ids:
            self._schema_ids[key] = self._writer.register_schema(name, encoding, data)
        return self._schema_ids[key]

    def copy_channel(self, channel: Channel, schemas: dict[int, Schema]) -> int:
        """Register an input channel and its schema unchanged (once); return its output id."""
        self._start()
        if channel.id not in self._channel_map:
            schema_id = 0
            if channel.schema_id != 0:
                schema_id = self.copy_schema(schemas[channel.schema_id])
            self._check_channel_count()
            new = self._writer.register_channel(
                channel.topic, channel.message_encoding, schema_id, dict(channel.metadata)
            )
            self._channel_map[channel.id] = new
            self._topics.setdefault(channel.topic, new)
        return self._channel_map[channel.id]

    def _check_channel_count(self) -> None:
        """MCAP channel ids are 16-bit: at most :data:`MAX_CHANNELS` channels in one file."""
        self._n_channels += 1
        if self._n_channels > MAX_CHANNELS:
            raise OutputError(
                f"{output_name(self.target)}: would need more than {MAX_CHANNELS} channels (the "
                "input's plus tdoa's own; MCAP channel ids are 16-bit): drop unused channels "
                "from the input first (e.g. with `mcap filter`)"
            )

    def copy_message(
        self, message: Message, channels: dict[int, Channel], schemas: dict[int, Schema]
    ) -> None:
        """Copy an input message unchanged (times, sequence, data) to its copied channel."""
        cid = self._channel_map.get(message.channel_id)
        if cid is None:
            cid = self.copy_channel(channels[message.channel_id], schemas)
        self._add_message(
            cid, message.log_time, message.data, message.publish_time, message.sequence
        )
        self.n_messages += 1

    def copy_record(self, record: Any, source: InputLog) -> None:
        """Copy one record yielded by :meth:`InputLog.records` unchanged."""
        if isinstance(record, Message):
            self.copy_message(record, source.channels, source.schemas)
        elif isinstance(record, Schema):
            self.copy_schema(record)
        elif isinstance(record, Channel):
            if record.id in source.summary_only and record.topic in self._topics:
                # a message-less channel of a topic the output has: one channel, nothing lost
                self._channel_map[record.id] = self._topics[record.topic]
            else:
                self.copy_channel(record, source.schemas)
        elif isinstance(record, Metadata):
            self._start()
            self._writer.add_metadata(record.name, dict(record.metadata))
        elif isinstance(record, Attachment):
            self._start()
            self._writer.add_attachment(
                create_time=record.create_time,
                log_time=record.log_time,
                name=record.name,
                media_type=record.media_type,
                data=record.data,
            )

    # -- tdoa's own messages ---------------------------------------------------------------
    def channel(self, topic: str, schema_name: str, metadata: dict[str, str] | None = None) -> int:
        """Return the channel id of ``topic`` (JSON messages of schema ``schema_name``).

        The channel is made on first use.
        """
        if topic in self._topics:
            return self._topics[topic]
        self._start()
        schema_id = self._schema_id(schema_name, "jsonschema", schema_bytes(schema_name))
        self._check_channel_count()
        cid = self._writer.register_channel(topic, "json", schema_id, metadata or {})
        self._topics[topic] = cid
        return cid

    def write(self, channel_id: int, log_time_ns: int, message: dict[str, Any]) -> None:
        """Write one JSON message; ``log_time = publish_time =`` the measurement time (ns)."""
        self.write_raw(channel_id, log_time_ns, encode_message(message))

    def write_raw(self, channel_id: int, log_time_ns: int, data: bytes) -> None:
        """Write one encoded message; ``log_time = publish_time =`` ``log_time_ns`` (ns)."""
        # the hot path of every writer: positional arguments, a cached bound method (what tdoa
        # adds per message is < 0.1 us beside the mcap writer's 3.5 us: benchmarks/writer_cost.py)
        seq = self._seq[channel_id] = self._seq.get(channel_id, 0) + 1
        t = int(log_time_ns)
        self._add_message(channel_id, t, data, t, seq)
        self.n_messages += 1

    def _add_each(self, items: Sequence[MessageItem]) -> None:
        """Add ``items`` one by one (the writer without the lean paths)."""
        add = self._add_message
        for channel_id, log_time, data, publish_time, sequence in items:
            add(channel_id, log_time, data, publish_time, sequence)

    def copy_merged(
        self, records: Sequence[Any], source: InputLog, added: Sequence[tuple[int, int, bytes]]
    ) -> int:
        """Copy ``records`` unchanged, with encoded messages ``added`` merged in by log time.

        ``added`` holds ``(log_time_ns, channel_id, data)`` sorted by log time; each is written
        as :meth:`write_raw` writes it, before the first input message of ``records`` with a
        later log time (ties: the input message first). Returns how many of ``added`` were
        written (the rest are later than every input message here; write them with a later
        call). The same records in the same order as :meth:`write_raw` and :meth:`copy_record`
        one at a time; the messages between two other records go to the writer in one run.
        """
        seqs = self._seq
        cmap = self._channel_map
        items: list[MessageItem] = []
        put = items.append
        i = 0
        n_added = len(added)
        n_copied = 0
        for rec in records:
            if not isinstance(rec, Message):
                if items:
                    self._add_many(items)
                    items = []
                    put = items.append
                self.copy_record(rec, source)
                continue
            t = rec.log_time
            while i < n_added and added[i][0] < t:
                ta, cid, data = added[i]
                seq = seqs[cid] = seqs.get(cid, 0) + 1
                put((cid, ta, data, ta, seq))
                i += 1
            out_id = cmap.get(rec.channel_id)
            if out_id is None:  # a channel first seen here: its record goes before the message
                if items:
                    self._add_many(items)
                    items = []
                    put = items.append
                out_id = self.copy_channel(source.channels[rec.channel_id], source.schemas)
            put((out_id, t, rec.data, rec.publish_time, rec.sequence))
            n_copied += 1
        if items:
            self._add_many(items)
        self.n_messages += n_copied + i
        return i

    def write_many(self, added: Sequence[tuple[int, int, bytes]]) -> None:
        """Write encoded messages ``(log_time_ns, channel_id, data)`` as :meth:`write_raw` does."""
        seqs = self._seq
        items: list[MessageItem] = []
        for t, cid, data in added:
            seq = seqs[cid] = seqs.get(cid, 0) + 1
            items.append((cid, t, data, t, seq))
        self._add_many(items)
        self.n_messages += len(items)

    def metadata(self, name: str, data: dict[str, str]) -> None:
        """Write a metadata record ``name`` (keys and values as strings)."""
        self._start()
        self._writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    def attachment(self, name: str, media_type: str, data: bytes, log_time_ns: int = 0) -> None:
        """Write an attachment, created and logged at ``log_time_ns`` (ns)."""
        self._start()
        self._writer.add_attachment(
            create_time=log_time_ns,
            log_time=log_time_ns,
            name=name,
            media_type=media_type,
            data=data,
        )

    # -- finish ----------------------------------------------------------------------------
    def commit(self) -> None:
        """Finish the MCAP and put it in place (rename over the target, or copy to stdout)."""
        try:
            self._start()
            self._writer.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()
            if self._to_stdout:
                with open(self._tmp, "rb") as src:
                    out = sys.stdout.buffer
                    shutil.copyfileobj(src, out, 1 << 20)
                    out.flush()
                self._tmp.unlink()
            elif self._special:
                copy_into(self._tmp, self.target)
            else:
                commit_file(self._tmp, self.target, force=self._force, expect=self._expect)
        except BrokenPipeError:
            self.abort()
            raise
        except OSError as err:
            self.abort()
            raise OutputError(
                f"{output_name(self.target)}: write failed ({err.strerror or err})"
            ) from err
        except BaseException:
            self.abort()
            raise
        self._done = True
        untrack_temporary(str(self._tmp))
        self._unlock()


#: MCAP magic (start and end of a file) and the Footer record's size (opcode, length, 20 bytes)
_MAGIC = b"\x89MCAP0\r\n"
_FOOTER_BYTES = 1 + 8 + 8 + 8 + 4
#: the DataEnd record's size (opcode, length, data_section_crc)
_DATA_END_BYTES = 1 + 8 + 4


@dataclass
class McapSummary:
    """What an MCAP file's summary section (and its Header) says, without reading the data."""

    header: Header
    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    statistics: Statistics
    metadata: list[Metadata]
    sha256: str
    #: the data section's CRC-32 was present and matched (every byte before the summary)
    data_crc_checked: bool = False


def read_summary(
    path: str | Path, progress: Callable[[int, int | None], None] | None = None
) -> McapSummary | None:
    """Return the summary section of the MCAP file ``path`` when it is intact, else None.

    Intact means: a regular file (not ``-``, a pipe or a device) with MCAP magic at both ends, a
    Footer pointing at a summary section whose CRC-32 is present (not 0) and matches, and a
    Statistics record in it, a DataEnd record right before the summary, and, when that DataEnd
    holds a data-section CRC-32 (not 0), a matching CRC of every byte before it
    (``data_crc_checked``). The metadata records are read at the offsets of the summary's metadata
    indexes. The data section's records are not parsed: the caller trades the full validation of
    a scan for speed. ``sha256`` is the digest of the whole file, read once for it and the CRC;
    ``progress(done, total)`` is told the bytes read (every 64 MiB and at the end).
    """
    if str(path) == STDIO:
        return None
    try:
        # stat before opening: opening a FIFO (or <(cmd)) would take the stream from the scan
        if not stat.S_ISREG(os.stat(path).st_mode):
            return None
        with open(path, "rb") as f:
            st = os.fstat(f.fileno())
            size = st.st_size
            if not stat.S_ISREG(st.st_mode) or size < 2 * len(_MAGIC) + _FOOTER_BYTES:
                return None
            if f.read(len(_MAGIC)) != _MAGIC:
                return None
            f.seek(size - len(_MAGIC) - _FOOTER_BYTES)
            tail = f.read(_FOOTER_BYTES + len(_MAGIC))
            if tail[-len(_MAGIC) :] != _MAGIC or tail[0] != 0x02:
                return None
            (length,) = struct.unpack_from("<Q", tail, 1)
            start, _offsets, crc = struct.unpack_from("<QQI", tail, 9)
            end_crc = size - len(_MAGIC) - 4  # the summary CRC covers up to summary_offset_start
            if length != 20 or start == 0 or crc == 0 or not 16 <= start < end_crc:
                return None
            f.seek(start)
            blob = f.read(end_crc - start)
            if zlib.crc32(blob) != crc:
                return None
            # emit_chunks: a chunk here is not decompressed by mcap (without our limits)
            summary = StreamReader(io.BytesIO(blob + tail[-12:]), skip_magic=True, emit_chunks=True)
            records = list(summary.records)
            f.seek(len(_MAGIC))
            head = next(iter(StreamReader(f, skip_magic=True, emit_chunks=True).records))
            if not isinstance(head, Header):
                return None
            stats = next((r for r in records if isinstance(r, Statistics)), None)
            if stats is None:
                return None
            metadata: list[Metadata] = []
            for idx in (r for r in records if isinstance(r, MetadataIndex)):
                f.seek(idx.offset)
                rec = next(iter(StreamReader(f, skip_magic=True, emit_chunks=True).records))
                if not isinstance(rec, Metadata):
                    return None
                metadata.append(rec)
            if len(metadata) != stats.metadata_count:
                return None
            # the DataEnd record right before the summary: the data section's CRC-32 (0: none)
            data_end = start - _DATA_END_BYTES
            f.seek(data_end)
            rec_end = f.read(_DATA_END_BYTES)
            if (
                len(rec_end) != _DATA_END_BYTES
                or rec_end[0] != 0x0F
                or struct.unpack_from("<Q", rec_end, 1)[0] != 4  # its length: the CRC alone
            ):
                return None
            (data_crc,) = struct.unpack_from("<I", rec_end, 9)
            f.seek(0)
            digest = hashlib.sha256()
            crc = 0
            done = 0
            while block := f.read(1 << 20):
                digest.update(block)
                if done < data_end:
                    crc = zlib.crc32(block[: data_end - done], crc)
                done += len(block)
                if progress is not None and done % (64 << 20) == 0:
                    progress(done, size)
            if progress is not None:
                progress(done, size)
            if data_crc not in (0, crc):
                return None
    except OSError:
        return None
    except _DAMAGE_ERRORS:
        return None
    return McapSummary(
        header=head,
        schemas={r.id: r for r in records if isinstance(r, Schema)},
        channels={r.id: r for r in records if isinstance(r, Channel)},
        statistics=stats,
        metadata=metadata,
        sha256=digest.hexdigest(),
        data_crc_checked=data_crc != 0,
    )
