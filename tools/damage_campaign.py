#!/usr/bin/env python3
"""Damage campaign: every command that reads logs, run on systematically damaged real logs.

Builds small real logs with the simulator (a TOA and an RSTD one, denoised once so estimates
exist; a third is the TOA log rewritten by a plain ``mcap`` writer without data-section CRCs, as
other tools write), damages them (truncation at every byte offset, seeded random bit flips, byte
overwrites and zeroed blocks, every bit of the header, footer and closing magic, the summary
section, record lengths and opcodes) and runs ``tdoa info``, ``tdoa denoise -o OUT``,
``tdoa report`` (and a sample of ``info`` as a table, ``report --by gnb`` and in-place
``denoise``) on each damaged file, in-process through click's CliRunner with a per-case timeout,
plus a sample as real subprocesses.

Hostile families beyond byte damage, each generating its inputs in code (issue 19):

- ``bomb``: small MCAPs whose zstd or lz4 chunk decompresses to far more than its size (an
  honest 32 MiB of zeros, a claim of 3.25 GB, a chunk holding more than it claims, an lz4 chunk
  of 48 MB of zeros within the limits), and a valid message padded with whitespace past the
  64 MiB message limit (plain, and 256 MiB in zstd and lz4):
  every command must give a clean error (exit 0 is ``undetected-damage``, the alarm ``hang``);
- ``values``: hostile cells (huge exponents, overflow, Unicode digits, control characters,
  formula prefixes) in a ``tdoa import`` measurement table, cells with a digit group separator
  (``1_000``, ``1__0``) in every column of it (must be refused: an import that accepts one is
  ``undetected-damage``), and formula / control text as a log's chain id, chain label and
  scenario: a clean error, or ``export --format csv`` and ``report --format csv|tsv`` with no
  cell starting ``= + - @``, tab or CR unless it is a plain number and no raw control
  character (else ``formula-cell``);
- ``concurrency``: two in-place ``tdoa denoise`` processes on one file at once (both chains in
  the file, or one refuses with one line and its result kept), two ``-o same`` runs at once
  without ``--force`` (exactly one wins, else ``clobbered``); a chain lost is ``lost-chain``;
- ``signals``: SIGTERM, SIGHUP, SIGINT sent to a ``tdoa denoise`` process at a synchronised
  point (its temporary output exists while it reads a half-fed pipe; or, in place, held at its
  commit): exit 143/129/130 (else ``signal-exit``), exactly the one documented stderr line, no
  file left beside the input, the input unchanged: ``clean-stop``.

Each run is classified:

- ``ok``: exit 0 (or 3 with a one-line note), the output validates, and, where the damage did not
  change what the file says (same records as the undamaged file), the results equal the
  undamaged file's;
- ``clean-error``: exit 1, exactly one stderr line ``tdoa: error: FILE: ...`` naming the file,
  no output file left, the input byte-identical;
- ``undetectable``: exit 0 on a file without data-section CRC whose unprotected bytes (metadata,
  attachments, indexes) changed: nothing can detect that; the output still validates;
- a FAILURE otherwise: ``traceback``, ``internal-error`` (a bug caught by the CLI's last-resort
  handler), ``exit-code``, ``stderr-lines``, ``no-file-name``, ``hang``, ``partial-output``,
  ``input-modified``, ``wrong-result``, ``undetected-damage``, ``invalid-output``, and for the
  hostile families ``formula-cell``, ``lost-chain``, ``clobbered``, ``signal-exit``.

Usage: ``python tools/damage_campaign.py [--quick] [--seed N] [--jobs N] [--max-cases N]
[--hostile-repeats N] [--no-docs]`` (``--max-cases``: a seeded sample of the byte-damaged
files, a budget for a loaded machine; the bombs and hostile families always run).
The full run writes its counts into ``docs/reliability.md`` (between the campaign markers).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import datetime as dt
import functools
import io
import json
import multiprocessing as mp
import os
import platform
import random
import re
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs" / "reliability.md"
BEGIN = "<!-- campaign:begin -->"
END = "<!-- campaign:end -->"

#: the commands run on every damaged file (``{in}``/``{out}`` are filled in)
CORE_COMMANDS: dict[str, list[str]] = {
    "info": ["info", "{in}", "--format", "json"],
    "denoise": ["denoise", "{in}", "-f", "es", "--name", "camp", "-o", "{out}"],
    "report": ["report", "{in}", "--format", "csv", "--bootstrap", "20"],
}
#: run on a sample (every SAMPLE_EVERY-th case)
SAMPLE_COMMANDS: dict[str, list[str]] = {
    "info-table": ["info", "{in}"],
    "report-gnb": ["report", "{in}", "--by", "gnb", "--format", "json"],
    "denoise-inplace": ["denoise", "{in}", "-f", "es", "--name", "camp"],
}
#: later commands that read logs, if present (name -> arguments); plot runs on the sample only
OPTIONAL_COMMANDS: dict[str, list[str]] = {
    "export": ["export", "{in}", "--format", "csv", "-o", "{out}"],
    "plot": ["plot", "{in}", "-o", "{out}"],
}
SAMPLE_ONLY = {*SAMPLE_COMMANDS, "plot"}
SAMPLE_EVERY = 7
TIMEOUT_S = 20.0
FAILURE_KINDS = (
    "traceback",
    "internal-error",
    "exit-code",
    "stderr-lines",
    "no-file-name",
    "hang",
    "partial-output",
    "input-modified",
    "wrong-result",
    "undetected-damage",
    "invalid-output",
    "formula-cell",
    "lost-chain",
    "clobbered",
    "signal-exit",
)


# --------------------------------------------------------------------------------------------
# the logs
# --------------------------------------------------------------------------------------------
def _cli(args: list[str]) -> tuple[int, str, str]:
    from click.testing import CliRunner

    from tdoa_cli.cli.main import main

    res = CliRunner().invoke(main, args)
    return res.exit_code, res.stdout, res.stderr


def _strip_foxglove(src: Path, dst: Path, *, chunk_size: int) -> None:
    """Copy a tdoa log without its Foxglove views (their schemas are large) in small chunks."""
    from mcap.records import Channel, Message, Schema

    from tdoa_cli.io.logio import OutputLog, open_input

    with open_input(src) as log, OutputLog(dst, force=True, chunk_size=chunk_size) as out:
        for rec in log.records():
            if isinstance(rec, Schema) and rec.name.startswith("foxglove."):
                continue
            if isinstance(rec, Channel) and rec.topic.startswith("/foxglove/"):
                continue
            if isinstance(rec, Message) and log.channels[rec.channel_id].topic.startswith(
                "/foxglove/"
            ):
                continue
            out.copy_record(rec, log)
        out.commit()


def rewrite_plain(src: Path, dst: Path, **writer_options: Any) -> None:
    """Rewrite a log record for record with the plain ``mcap`` Writer (other tools' defaults,
    no data-section CRC unless asked), e.g. ``use_chunking=False``, ``repeat_channels=False``."""
    from mcap.records import Attachment, Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import Writer

    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    with open(src, "rb") as f_in, open(dst, "wb") as f_out:
        w = Writer(f_out, **writer_options)
        w.start(profile="", library="plain-mcap-writer")
        for rec in StreamReader(f_in, validate_crcs=True).records:
            if isinstance(rec, Schema) and rec.id not in schemas:
                schemas[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel) and rec.id not in channels:
                channels[rec.id] = w.register_channel(
                    rec.topic, rec.message_encoding, schemas.get(rec.schema_id, 0), rec.metadata
                )
            elif isinstance(rec, Message):
                w.add_message(
                    channels[rec.channel_id], rec.log_time, rec.data, rec.publish_time, rec.sequence
                )
            elif isinstance(rec, Metadata):
                w.add_metadata(rec.name, rec.metadata)
            elif isinstance(rec, Attachment):
                w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
        w.finish()


def build_logs(folder: Path, *, seed: int = 1) -> dict[str, Path]:
    """The campaign's base logs: small (~25-30 kB), real, denoised once, several chunks each."""
    folder.mkdir(parents=True, exist_ok=True)
    out: dict[str, Path] = {}
    for kind in ("toa", "rstd"):
        raw, den, small = (folder / f"{kind}-{s}.mcap" for s in ("raw", "den", "small"))
        for args in (
            [
                *("simulate", "--windows", "6", "-k", "4", "--gnbs", "5", "--kind", kind),
                *("--seed", str(seed), "-o", str(raw), "--force"),
            ],
            ["denoise", str(raw), "--no-foxglove", "-o", str(den), "--force"],
        ):
            code, _, err = _cli(args)
            if code != 0:
                raise RuntimeError(f"building the campaign log failed: {args}: {err}")
        _strip_foxglove(den, small, chunk_size=3000)
        out[kind] = small
    nocrc = folder / "toa-nocrc.mcap"
    rewrite_plain(out["toa"], nocrc, chunk_size=3000)
    out["toa-nocrc"] = nocrc
    return out


# --------------------------------------------------------------------------------------------
# the damage
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Case:
    base: str
    family: str  # truncate, bitflip, overwrite, zero, header, footer, summary, record
    op: str  # cut, flip, set
    offset: int
    arg: bytes | int = 0  # flip: bit; set: the bytes written
    sample: bool = False
    note: str = ""  # bomb: the recipe (the file is built from it, not from ``data``)

    def apply(self, data: bytes) -> bytes:
        if self.op == "bomb":
            return build_bomb(self.note, data)
        if self.op == "cut":
            return data[: self.offset]
        buf = bytearray(data)
        if self.op == "flip":
            assert isinstance(self.arg, int)
            buf[self.offset] ^= 1 << self.arg
        else:
            assert isinstance(self.arg, bytes)
            buf[self.offset : self.offset + len(self.arg)] = self.arg
            del buf[len(data) :]
        return bytes(buf)

    def label(self) -> str:
        if self.op == "bomb":
            return f"{self.family}:{self.note}"
        a = self.arg.hex() if isinstance(self.arg, bytes) else self.arg
        return f"{self.base}:{self.family}:{self.op}@{self.offset}:{a}"


OPCODES = {
    0x01: "header",
    0x02: "footer",
    0x03: "schema",
    0x04: "channel",
    0x05: "message",
    0x06: "chunk",
    0x07: "message-index",
    0x08: "chunk-index",
    0x09: "attachment",
    0x0A: "attachment-index",
    0x0B: "statistics",
    0x0C: "metadata",
    0x0D: "metadata-index",
    0x0E: "summary-offset",
    0x0F: "data-end",
}


def record_map(data: bytes) -> list[tuple[int, int, str]]:
    """(start, end, kind) of the file's top-level records (and the two magics)."""
    out = [(0, 8, "magic-start")]
    pos = 8
    summary = False
    while pos + 9 <= len(data) - 8:
        op = data[pos]
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        end = pos + 9 + length
        kind = OPCODES.get(op, f"op{op:#x}")
        out.append((pos, end, ("summary:" if summary and kind != "footer" else "") + kind))
        if kind == "data-end":
            summary = True
        pos = end
    out.append((len(data) - 8, len(data), "magic-end"))
    return out


def region_of(rmap: list[tuple[int, int, str]], offset: int) -> str:
    for start, end, kind in rmap:
        if start <= offset < end:
            return kind
    return "beyond"


def make_cases(bases: dict[str, bytes], *, seed: int, quick: bool) -> list[Case]:
    rng = random.Random(seed)
    cases: list[Case] = []
    n_flip, n_over, n_zero = (150, 60, 10) if quick else (1500, 500, 60)
    for name, data in bases.items():
        size = len(data)
        rmap = record_map(data)
        # every offset of the TOA log; a stride over the others (their prefixes parse alike)
        step = 29 if quick else {"toa": 1, "rstd": 5}.get(name, 7)
        cases += [Case(name, "truncate", "cut", off) for off in range(0, size, step)]
        for _ in range(n_flip):
            cases.append(Case(name, "bitflip", "flip", rng.randrange(size), rng.randrange(8)))
        for _ in range(n_over):
            n = rng.randint(1, 16)
            off = rng.randrange(size - n)
            cases.append(Case(name, "overwrite", "set", off, rng.randbytes(n)))
        for _ in range(n_zero):
            n = rng.choice((64, 512, 4096))
            off = rng.randrange(max(1, size - n))
            cases.append(Case(name, "zero", "set", off, bytes(min(n, size - off))))
        header_end = next(e for s, e, k in rmap if k == "header")
        footer_start = next(s for s, e, k in rmap if k == "footer")
        summary = [(s, e) for s, e, k in rmap if k.startswith("summary:")]
        bits = range(8) if not quick else (0, 7)
        for off in range(0, header_end):
            cases += [Case(name, "header", "flip", off, b) for b in bits]
        for off in range(footer_start, size):
            cases += [Case(name, "footer", "flip", off, b) for b in bits]
        if summary:
            s0, s1 = summary[0][0], summary[-1][1]
            for _ in range(40 if quick else 400):
                cases.append(Case(name, "summary", "flip", rng.randrange(s0, s1), rng.randrange(8)))
            cases.append(Case(name, "summary", "set", s0, bytes(s1 - s0)))
        # every record: opcode to an unknown one, to a chunk; length to 0, huge, +1, -1
        for start, end, kind in rmap:
            if kind.startswith("magic"):
                continue
            length = end - start - 9
            cases.append(Case(name, "record", "set", start, b"\x7f"))
            cases.append(Case(name, "record", "set", start, b"\x06"))
            for new in (0, length + 1, max(length - 1, 0), 2**63, 2**64 - 1):
                cases.append(Case(name, "record", "set", start + 1, struct.pack("<Q", new)))
        cases.append(Case(name, "magic", "set", 0, b"\x00" * 8))
        cases.append(Case(name, "magic", "set", size - 8, b"\x00" * 8))
        cases.append(Case(name, "magic", "set", 0, b"PK\x03\x04xxxx"))
    cases = [dataclasses.replace(c, sample=(i % SAMPLE_EVERY == 0)) for i, c in enumerate(cases)]
    # bombs: every command on each (they are few); --quick leaves out the padded messages
    # (64 MiB written per run, 256 MiB built: seconds each), which tests/test_hostile.py covers
    bombs = [r for r in BOMBS if not (quick and r.startswith("pad-"))]
    cases += [Case("toa", "bomb", "bomb", 0, sample=True, note=r) for r in bombs]
    return cases


# --------------------------------------------------------------------------------------------
# the bombs: small files that decompress to far more than their size
# --------------------------------------------------------------------------------------------
#: recipe -> (compression, message bytes, the chunk's claimed uncompressed size or None: honest)
BOMBS: dict[str, tuple[str, bytes | str, int | None]] = {
    # 32 MiB of zeros in one zstd chunk (~1 kB): honest claim, refused by its ratio
    "zstd-zeros-honest": ("zstd", "zeros:33554432", None),
    # 100 kB of zeros claiming 3.25 GB (issue 19's 98 kB file)
    "zstd-claims-3.25GB": ("zstd", "zeros:100000", 3_250_000_000),
    "lz4-claims-3.25GB": ("lz4", "zeros:100000", 3_250_000_000),
    # 8 MiB of spaces claiming 1 MiB: the decompressor must stop at the claim
    "zstd-more-than-claimed": ("zstd", "spaces:8388608", 1 << 20),
    "lz4-more-than-claimed": ("lz4", "spaces:8388608", 1 << 20),
    # lz4 compresses zeros at most ~255:1: 16 MiB of zeros is within the ratio, not a message
    "lz4-zeros-honest": ("lz4", "zeros:16777216", None),
    # a chunk whose records are 48 MB of zeros (not records: opcode 0x00), honestly claimed:
    # within the ratio and size limits for lz4 (~190 kB); damage, refused at its first piece
    "lz4-zero-chunk-48MB": ("lz4", "chunk-zeros:48000000", None),
    # a valid measurement message padded with whitespace past the 64 MiB message limit
    "pad-plain-64MiB": ("", "pad:67108865", None),
    "pad-zstd-256MiB": ("zstd", "pad:268435456", None),
    # in lz4 the ratio does not give it away (~1 MB): its record length does
    "pad-lz4-256MiB": ("lz4", "pad:268435456", None),
}


def _bomb_payload(spec: str) -> bytes:
    kind, n = spec.split(":")
    size = int(n)
    if kind == "zeros":
        return bytes(size)
    if kind == "spaces":
        return b" " * size
    return b'{"window_id": 0' + b" " * size + b"}"


def _zero_chunk_file(compression: str, size: int) -> bytes:
    """An MCAP (header, one chunk, footer) whose chunk holds ``size`` zero bytes, claimed."""
    import lz4.frame
    import zstandard
    from mcap.data_stream import RecordBuilder
    from mcap.records import Chunk, DataEnd, Footer, Header

    pack = {"lz4": lz4.frame.compress, "zstd": zstandard.ZstdCompressor().compress}[compression]
    b = RecordBuilder()
    Header(profile="", library="damage-campaign-bomb").write(b)
    Chunk(
        compression=compression,
        data=pack(bytes(size)),
        message_start_time=0,
        message_end_time=0,
        uncompressed_crc=0,
        uncompressed_size=size,
    ).write(b)
    DataEnd(data_section_crc=0).write(b)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(b)
    magic = b"\x89MCAP0\r\n"
    return magic + b.end() + magic


@functools.lru_cache(maxsize=2)
def build_bomb(recipe: str, base: bytes) -> bytes:
    """The bytes of one bomb file: the real log ``base`` rewritten into one chunk with the
    recipe's compression, plus one hostile measurement message (built, never stored)."""
    from mcap.records import Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import CompressionType, Writer

    compression, payload, claim = BOMBS[recipe]
    assert isinstance(payload, str)
    if payload.startswith("chunk-zeros:"):
        return _zero_chunk_file(compression, int(payload.split(":")[1]))
    kinds = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "": CompressionType.NONE}
    fh = io.BytesIO()
    w = Writer(
        fh, compression=kinds[compression], chunk_size=1 << 30, use_chunking=bool(compression)
    )
    w.start(profile="", library="damage-campaign-bomb")
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    topics: dict[str, int] = {}
    last = 0
    for rec in StreamReader(io.BytesIO(base)).records:
        if isinstance(rec, Schema) and rec.id not in schemas:
            schemas[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
        elif isinstance(rec, Channel) and rec.id not in channels:
            channels[rec.id] = w.register_channel(
                rec.topic, rec.message_encoding, schemas.get(rec.schema_id, 0), rec.metadata
            )
            topics[rec.topic] = channels[rec.id]
        elif isinstance(rec, Message):
            w.add_message(
                channels[rec.channel_id], rec.log_time, rec.data, rec.publish_time, rec.sequence
            )
            last = max(last, rec.log_time)
        elif isinstance(rec, Metadata):
            w.add_metadata(rec.name, rec.metadata)
    data = _bomb_payload(payload)
    w.add_message(topics["/tdoa/measurements"], last + 1, data, last + 1, 0)
    w.finish()
    buf = bytearray(fh.getvalue())
    if claim is not None:  # the (only) chunk claims ``claim`` bytes uncompressed, CRC zeroed
        pos = 8
        while buf[pos] != 0x06:
            pos += 9 + int.from_bytes(buf[pos + 1 : pos + 9], "little")
        at = pos + 9 + 16  # opcode, length, start and end time
        buf[at : at + 8] = claim.to_bytes(8, "little")
        buf[at + 8 : at + 12] = bytes(4)
    return bytes(buf)


# --------------------------------------------------------------------------------------------
# running and classifying
# --------------------------------------------------------------------------------------------
class CaseTimeout(BaseException):
    """Raised by the alarm in a worker: the command hung."""


def _alarm(signum: int, frame: object) -> None:
    raise CaseTimeout


def fingerprint(data: bytes, *, drop_meta_keys: tuple[str, ...] = ()) -> Any:
    """What a file says: its data-section records, comparable across files (ids renumbered)."""
    from mcap.records import Attachment, Channel, DataEnd, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader

    schemas: dict[int, Any] = {}
    channels: dict[int, Any] = {}
    msgs, meta, att = [], [], []
    for rec in StreamReader(io.BytesIO(data), validate_crcs=False).records:
        if isinstance(rec, DataEnd):
            break
        if isinstance(rec, Schema):
            schemas.setdefault(rec.id, (rec.name, rec.encoding, rec.data))
        elif isinstance(rec, Channel):
            channels.setdefault(
                rec.id,
                (rec.topic, rec.message_encoding, schemas.get(rec.schema_id), dict(rec.metadata)),
            )
        elif isinstance(rec, Message):
            msgs.append(
                (
                    channels.get(rec.channel_id),
                    rec.log_time,
                    rec.publish_time,
                    rec.sequence,
                    rec.data,
                )
            )
        elif isinstance(rec, Metadata):
            meta.append(
                (rec.name, {k: v for k, v in rec.metadata.items() if k not in drop_meta_keys})
            )
        elif isinstance(rec, Attachment):
            att.append((rec.name, rec.media_type, rec.log_time, rec.create_time, rec.data))
    return msgs, meta, att


_OUT_META = ("input", "input_sha256", "command")


def normalise(name: str, stdout: str, out_bytes: bytes | None) -> Any:
    """The comparable result of one command (raises on output that does not validate)."""
    if name == "info":
        obj = json.loads(stdout)
        obj["summary"].pop("file")
        obj["summary"].pop("sha256")
        # where the figures were read from (the summary record or a scan) is not a result: a
        # damaged summary is rightly scanned instead, with the same figures
        obj["summary"].pop("read_from", None)
        obj["summary"].pop("read_from_note", None)
        return obj
    if name == "report":
        rows = list(csv.DictReader(io.StringIO(stdout)))
        if not rows:
            raise ValueError("empty report")
        for r in rows:
            r.pop("file")
        return rows
    if name == "report-gnb":
        obj = json.loads(stdout)
        for r in obj["rows"]:
            r.pop("file")
        return obj["rows"]
    if name == "plot":
        assert out_bytes is not None
        if not out_bytes.startswith(b"\x89PNG"):
            raise ValueError("not a PNG")
        return "png"
    if name == "export":
        assert out_bytes is not None
        rows = list(csv.DictReader(io.StringIO(out_bytes.decode())))
        if not rows:
            raise ValueError("empty export")
        return rows
    if name in ("denoise", "denoise-inplace"):
        assert out_bytes is not None
        from tdoa_cli.analysis.info import log_info

        with tempfile.NamedTemporaryFile(suffix=".mcap") as f:
            f.write(out_bytes)
            f.flush()
            log_info(f.name)  # the output must read back as a tdoa log
        return fingerprint(out_bytes, drop_meta_keys=_OUT_META)
    if name == "info-table":
        if "windows" not in stdout:
            raise ValueError("table without windows")
        return None
    raise KeyError(name)


@dataclass
class Outcome:
    case: str
    family: str
    region: str
    command: str
    kind: str  # ok, ok-note, clean-error, undetectable, or a failure kind
    detail: str = ""


@dataclass
class _Worker:
    bases: dict[str, bytes] = field(default_factory=dict)
    has_data_crc: dict[str, bool] = field(default_factory=dict)
    rmaps: dict[str, list[tuple[int, int, str]]] = field(default_factory=dict)
    prints: dict[str, Any] = field(default_factory=dict)
    refs: dict[tuple[str, str], Any] = field(default_factory=dict)
    commands: dict[str, list[str]] = field(default_factory=dict)
    work: Path = Path()
    timeout_s: float = TIMEOUT_S


_W = _Worker()


def _has_data_crc(data: bytes) -> bool:
    from mcap.records import DataEnd
    from mcap.stream_reader import StreamReader

    for rec in StreamReader(io.BytesIO(data)).records:
        if isinstance(rec, DataEnd):
            return rec.data_section_crc != 0
    return False


def _scratch_root() -> Path:
    shm = Path("/dev/shm")  # a RAM disk where there is one: the campaign writes many small files
    return Path(tempfile.mkdtemp(prefix="tdoa-campaign-", dir=shm if shm.is_dir() else None))


def init_worker(
    paths: dict[str, str],
    commands: dict[str, list[str]],
    timeout_s: float,
    work_root: str | None = None,
) -> None:
    """Load the base logs and compute the undamaged results of every command."""
    os.environ.setdefault("COLUMNS", "100")
    root = Path(work_root) if work_root else _scratch_root()
    _W.work = Path(tempfile.mkdtemp(prefix="worker-", dir=root))
    _W.commands = commands
    _W.timeout_s = timeout_s
    signal.signal(signal.SIGALRM, _alarm)
    for name, p in paths.items():
        data = Path(p).read_bytes()
        _W.bases[name] = data
        _W.has_data_crc[name] = _has_data_crc(data)
        _W.rmaps[name] = record_map(data)
        _W.prints[name] = fingerprint(data)
        for cmd in commands:
            o = _run_one(name, data, cmd, reference=True)
            if o.kind != "ok":
                raise RuntimeError(f"{name} {cmd} on the undamaged log: {o.kind} {o.detail}")


def _fresh_dirs(case_dir: Path, cmd: str = "") -> tuple[Path, Path]:
    """Empty ``in/`` and ``out/`` folders (files removed, folders kept: rmdir is slow on some
    file systems); returns the input and output paths."""
    for sub in ("in", "out"):
        d = case_dir / sub
        d.mkdir(parents=True, exist_ok=True)
        for f in os.listdir(d):
            p = d / f
            if p.is_dir():
                shutil.rmtree(p)
            else:
                p.unlink()
    name = "out.png" if cmd == "plot" else "out.dat"  # plot takes its format from the name
    return case_dir / "in" / "log.mcap", case_dir / "out" / name


def _fill(args: list[str], src: Path, out: Path) -> list[str]:
    return [str(src) if a == "{in}" else str(out) if a == "{out}" else a for a in args]


def _listing(folder: Path) -> list[str]:
    return sorted(os.listdir(folder))


def _run_one(
    base: str,
    data: bytes,
    cmd: str,
    *,
    reference: bool = False,
    label: str = "",
    must_fail: bool = False,
) -> Outcome:
    from click.testing import CliRunner

    from tdoa_cli.cli.main import main

    src, out = _fresh_dirs(_W.work / "case", cmd)
    src.write_bytes(data)
    args = _fill(_W.commands[cmd], src, out)
    signal.setitimer(signal.ITIMER_REAL, _W.timeout_s)
    try:
        res = CliRunner().invoke(main, args)
    except CaseTimeout:
        return Outcome(label, "", "", cmd, "hang", f"no answer within {_W.timeout_s} s")
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
    return classify(
        base,
        data,
        cmd,
        res.exit_code,
        res.stdout,
        res.stderr,
        res.exception,
        src,
        out,
        reference,
        must_fail=must_fail,
    )


def classify(
    base: str,
    data: bytes,
    cmd: str,
    code: int,
    stdout: str,
    stderr: str,
    exception: BaseException | None,
    src: Path,
    out: Path,
    reference: bool = False,
    *,
    must_fail: bool = False,
) -> Outcome:
    """Classify one run (``must_fail``: a hostile file that no command may accept)."""

    def o(kind: str, detail: str = "") -> Outcome:
        return Outcome("", "", "", cmd, kind, detail[:300])

    inplace = cmd == "denoise-inplace"
    if exception is not None and not isinstance(exception, SystemExit):
        return o("traceback", f"{type(exception).__name__}: {exception}")
    if "Traceback" in stderr or "Traceback" in stdout:
        return o("traceback", stderr[-300:])
    if "internal error" in stderr:
        return o("internal-error", stderr.strip())
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    leftovers = [f for f in _listing(src.parent) if f != src.name] + _listing(out.parent)
    if code in (0, 3):
        # exit 0: at most the command's one-line summary; exit 3: plus the one-line note
        if len(lines) > (2 if code == 3 else 1) or not all(ln.startswith("tdoa: ") for ln in lines):
            return o("stderr-lines", stderr)
        if [f for f in leftovers if f.startswith(".tdoa-")]:
            return o("partial-output", f"temporary file left: {leftovers}")
        if not inplace and src.read_bytes() != data:
            return o("input-modified")
        if must_fail:
            return o("undetected-damage", "a hostile file was accepted")
        out_bytes = None
        if cmd in ("denoise", "export", "plot"):
            if not out.exists():
                return o("invalid-output", "exit 0 without an output file")
            out_bytes = out.read_bytes()
        elif inplace:
            out_bytes = src.read_bytes()
        try:
            got = normalise(cmd, stdout, out_bytes)
        except Exception as err:  # the output does not validate
            return o("invalid-output", f"{type(err).__name__}: {err}")
        if reference:
            _W.refs[(base, cmd)] = got
            return o("ok")
        try:
            fp = fingerprint(data)
        except Exception as err:
            return o("undetected-damage", f"tdoa read a file mcap cannot parse ({err})")
        if fp == _W.prints[base]:
            if got != _W.refs[(base, cmd)]:
                return o("wrong-result", "the file says the same as the undamaged one")
            return o("ok" if code == 0 else "ok-note")
        if fp[0] != _W.prints[base][0]:
            return o("undetected-damage", "messages changed and no error was raised")
        if _W.has_data_crc[base]:
            return o("undetected-damage", "a CRC-protected file changed and no error was raised")
        return o("undetectable")
    if code != 1:
        return o("exit-code", f"exit {code}: {stderr.strip()}")
    if len(lines) != 1:
        return o("stderr-lines", stderr)
    if not lines[0].startswith("tdoa: error: "):
        return o("stderr-lines", lines[0])
    if str(src) not in lines[0]:
        return o("no-file-name", lines[0])
    if leftovers:
        return o("partial-output", f"left after a failure: {leftovers}")
    if src.read_bytes() != data:
        return o("input-modified")
    return o("clean-error", lines[0][len("tdoa: error: ") + len(str(src)) + 2 :][:80])


def run_cases(cases: list[Case]) -> list[Outcome]:
    return [o for c in cases for o in run_case(c)]


def run_case(case: Case) -> list[Outcome]:
    data = case.apply(_W.bases[case.base])
    region = case.note or region_of(_W.rmaps[case.base], case.offset)
    outs = []
    for cmd in _W.commands:
        if cmd in SAMPLE_ONLY and not case.sample:
            continue
        o = _run_one(case.base, data, cmd, label=case.label(), must_fail=case.family == "bomb")
        o.case, o.family, o.region = case.label(), case.family, region
        outs.append(o)
    return outs


def run_subprocess_sample(
    cases: list[Case],
    paths: dict[str, str],
    n: int,
    seed: int,
    timeout_s: float,
    work_root: str | None = None,
) -> list[Outcome]:
    """A few cases as real processes (``python -m tdoa_cli``), classified the same way."""
    init_worker(paths, dict(CORE_COMMANDS), timeout_s, work_root)
    rng = random.Random(seed + 1)
    picked = rng.sample(cases, min(n, len(cases)))
    outs = []
    for case in picked:
        data = case.apply(_W.bases[case.base])
        for cmd in ("info", "denoise", "report"):
            src, out = _fresh_dirs(_W.work / "sub", cmd)
            src.write_bytes(data)
            args = [sys.executable, "-m", "tdoa_cli", *_fill(CORE_COMMANDS[cmd], src, out)]
            try:
                p = subprocess.run(args, capture_output=True, text=True, timeout=60, check=False)
                o = classify(
                    *(case.base, data, cmd, p.returncode, p.stdout, p.stderr, None, src, out),
                    must_fail=case.family == "bomb",
                )
            except subprocess.TimeoutExpired:
                o = Outcome("", "", "", cmd, "hang", "subprocess timed out (60 s)")
            o.case, o.family = case.label(), case.family
            o.region = case.note or region_of(_W.rmaps[case.base], case.offset)
            o.command = f"{cmd} (subprocess)"
            outs.append(o)
    shutil.rmtree(_W.work, ignore_errors=True)
    return outs


# --------------------------------------------------------------------------------------------
# hostile families: hostile values, concurrency, signals (real processes where it matters)
# --------------------------------------------------------------------------------------------
#: cells written into an imported measurement table (column, value): each must be a one-line
#: error, or be imported and come out neutralised
HOSTILE_CELLS: tuple[tuple[str, str], ...] = tuple(
    (col, val)
    for col in ("dl_prs_id", "t_ns", "toa_s", "snr_db", "sfn")
    for val in (
        "1e99999999",  # was a 10^8-digit integer (a hang)
        "-1e99999999",
        "1e400",  # overflows float64
        "-1e400",
        "1e-99999999",
        "\u0661",  # ARABIC-INDIC DIGIT ONE
        "\uff11.5e-6",  # FULLWIDTH DIGIT ONE
        "=1+2",
        "@SUM(A1)",
        "+cmd|' /C calc'!A0",
        "-2+3",
        "\x1b[31m1",
    )
)
#: cells that are not numbers (a digit group separator: Python's int(), float() and Decimal()
#: read ``1_000`` as 1000), written into every column of the measurement table: each must be
#: refused; an import that accepts one is ``undetected-damage``
NOT_NUMBER_CELLS: tuple[str, ...] = ("1_000", "1__0", "_1", "1_", "1e1_0", "-1.5_0")
#: text put into a log's chain id, chain label and scenario name
HOSTILE_TEXTS: tuple[str, ...] = (
    '=HYPERLINK("http://x")',
    "@SUM(A1)",
    "+1+cmd",
    "-2+3",
    "\t=1",
    "\r=1",
    "=1\x1b]0;pwned\x07",
    "x\x9b1m\u202e",
)
HOSTILE_FIELDS = ("chain_id", "chain", "scenario")
SIGNALS = (
    ("SIGTERM", 143, "tdoa: terminated (SIGTERM)"),
    ("SIGHUP", 129, "tdoa: hung up (SIGHUP)"),
    ("SIGINT", 130, "tdoa: interrupted"),
)
PROCESS_TIMEOUT_S = 120.0
#: the in-place run stopped at its commit (the base log already holds the default chains)
SIGNAL_INPLACE = ("denoise", "in.mcap", "--no-foxglove", "-f", "es", "--name", "sig")
_NUMBER = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?")
_CONTROL = re.compile("[\x00-\x1f\x7f-\x9f\u202a-\u202e\u2066-\u2069\u2028\u2029]")


def bad_cells(text: str, delimiter: str) -> list[str]:
    """Cells a spreadsheet would run as a formula (``= + - @``, tab, CR first and not a plain
    decimal number) or that hold raw control characters."""
    cells = [c for row in csv.reader(io.StringIO(text), delimiter=delimiter) for c in row]
    return [
        c
        for c in cells
        if (c[:1] in ("=", "+", "-", "@", "\t", "\r") and not _NUMBER.fullmatch(c))
        or _CONTROL.search(c)
    ]


def hostile_text_log(src: Path, dst: Path, field_name: str, text: str) -> None:
    """``src`` rewritten by the plain writer with ``text`` as every estimate's chain id or
    label, or as the simulation's scenario name."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(src, "rb") as fi, open(dst, "wb") as fo:
        r = make_reader(fi)
        w = Writer(fo)
        w.start(profile="", library="damage-campaign-text")
        sch: dict[int, int] = {}
        chs: dict[int, int] = {}
        for s, c, m in r.iter_messages():
            if s.id not in sch:
                sch[s.id] = w.register_schema(s.name, s.encoding, s.data)
            if c.id not in chs:
                chs[c.id] = w.register_channel(
                    c.topic, c.message_encoding, sch[s.id], dict(c.metadata)
                )
            data = m.data
            if field_name != "scenario" and c.topic.startswith("/tdoa/estimate"):
                d = json.loads(data)
                d[field_name] = text
                data = json.dumps(d).encode()
            w.add_message(chs[c.id], m.log_time, data, m.publish_time, m.sequence)
        for md in r.iter_metadata():
            d = dict(md.metadata)
            if field_name == "scenario" and md.name == "tdoa.simulate":
                d["scenario"] = text
            w.add_metadata(md.name, d)
        w.finish()


def _invoke(args: list[str]) -> tuple[int, str, str, BaseException | None] | None:
    """In-process, under the case alarm; None on a hang."""
    from click.testing import CliRunner

    from tdoa_cli.cli.main import main

    signal.setitimer(signal.ITIMER_REAL, _W.timeout_s)
    try:
        res = CliRunner().invoke(main, args)
    except CaseTimeout:
        return None
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
    return res.exit_code, res.stdout, res.stderr, res.exception


def _success_checks(code: int, stderr: str, src: Path, data: bytes, out: Path | None) -> str | None:
    """The exit-0 rules of :func:`classify` that apply to any command (None: they hold)."""
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    if len(lines) > (2 if code == 3 else 1) or not all(ln.startswith("tdoa: ") for ln in lines):
        return "stderr-lines"
    left = [f for f in _listing(src.parent) + (_listing(out.parent) if out else [])]
    if [f for f in left if f.startswith(".tdoa-")]:
        return "partial-output"
    if src.read_bytes() != data:
        return "input-modified"
    return None


def _csv_outputs_checked(log: Path, folder: Path) -> tuple[str, str]:
    """``export --format csv`` and ``report --format csv|tsv`` of ``log``: (kind, detail).

    They write to stdout; ``folder`` gets an empty ``none/`` for the classifier's output
    check (nothing may appear there)."""
    empty = folder / "none"
    empty.mkdir(exist_ok=True)
    refused = ""
    for args, delim in (
        (["export", str(log), "--format", "csv"], ","),
        (["report", str(log), "--format", "csv", "--bootstrap", "20"], ","),
        (["report", str(log), "--format", "tsv", "--bootstrap", "20"], "\t"),
    ):
        before = log.read_bytes()
        got = _invoke(args)
        if got is None:
            return "hang", f"{args[0]}: no answer within {_W.timeout_s} s"
        code, stdout, stderr, exc = got
        if code not in (0, 3):
            o = classify("toa", before, args[0], code, stdout, stderr, exc, log, empty / "x")
            if o.kind != "clean-error":
                return o.kind, f"{' '.join(args[:1] + args[2:])}: {o.detail}"
            refused = f"{args[0]}: {o.detail}"
            continue
        if exc is not None and not isinstance(exc, SystemExit):
            return "traceback", f"{type(exc).__name__}: {exc}"
        bad = _success_checks(code, stderr, log, before, None)
        if bad:
            return bad, f"{args[0]}: {stderr[:200]}"
        cells = bad_cells(stdout, delim)
        if cells:
            return "formula-cell", f"{' '.join(args[:1] + args[2:4])}: {cells[:3]!r}"
    return ("clean-error", refused) if refused else ("ok", "")


def run_values(logs: dict[str, Path], work: Path, *, seed: int, quick: bool) -> list[Outcome]:
    """Hostile cells in imported tables, hostile text in a log's ids, labels and scenario."""
    rng = random.Random(seed + 2)
    outs: list[Outcome] = []
    tables = work / "tables"
    got = _invoke(["export", str(logs["toa"]), "--format", "tables", "-o", str(tables)])
    if got is None or got[0] != 0:
        raise RuntimeError(f"exporting the campaign's tables failed: {got}")
    header, *rows = (tables / "measurements.csv").read_text().splitlines()
    columns = header.split(",")
    cells = list(HOSTILE_CELLS) + [(c, v) for c in columns for v in NOT_NUMBER_CELLS]
    if quick:
        cells = rng.sample(cells, 3)
    for column, value in cells:
        case_dir = work / "values"
        src, out = _fresh_dirs(case_dir)
        src = src.with_name("measurements.csv")
        dep = case_dir / "dep" / "deployment.csv"
        dep.parent.mkdir(exist_ok=True)
        shutil.copyfile(tables / "deployment.csv", dep)
        j = columns.index(column)
        row = rows[0].split(",")
        row[j] = value
        data = "\n".join([header, ",".join(row), *rows[1:]]).encode() + b"\n"
        src.write_bytes(data)
        out = out.with_name("out.mcap")
        label = f"table:{column}={value.encode('unicode_escape').decode()}"
        o = Outcome(label, "values", "import", "import", "ok")
        r = _invoke(["import", str(src), "-d", str(dep), "-o", str(out)])
        if r is None:
            o.kind, o.detail = "hang", f"no answer within {_W.timeout_s} s"
        elif r[0] in (0, 3):
            bad = _success_checks(r[0], r[2], src, data, out)
            if value in NOT_NUMBER_CELLS:
                o.kind, o.detail = "undetected-damage", "a cell that is not a number was imported"
            elif bad:
                o.kind, o.detail = bad, r[2][:200]
            elif not out.exists():
                o.kind, o.detail = "invalid-output", "exit 0 without an output file"
            else:  # imported: its text must come out neutralised
                o.kind, o.detail = _csv_outputs_checked(out, case_dir)
        else:
            c = classify("toa", data, "import", r[0], r[1], r[2], r[3], src, out)
            o.kind, o.detail = c.kind, c.detail
        outs.append(o)
    combos = [(f, t) for f in HOSTILE_FIELDS for t in HOSTILE_TEXTS]
    if quick:
        combos = rng.sample(combos, 2)
    for field_name, text in combos:
        case_dir = work / "texts"
        src, out = _fresh_dirs(case_dir)
        hostile_text_log(logs["toa"], src, field_name, text)
        label = f"log:{field_name}={text.encode('unicode_escape').decode()}"
        kind, detail = _csv_outputs_checked(src, case_dir)
        outs.append(Outcome(label, "values", field_name, "export/report csv", kind, detail))
    return outs


def _tdoa(args: list[str], cwd: Path, **kw: Any) -> subprocess.Popen[bytes]:
    kw.setdefault("stdin", subprocess.DEVNULL)
    return subprocess.Popen(
        [sys.executable, "-m", "tdoa_cli", *args],
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        **kw,
    )


def _finish(procs: list[subprocess.Popen[bytes]]) -> list[tuple[int, str]] | None:
    """Wait for every process ((returncode, stderr) each); None if one hangs (all killed)."""
    res = []
    for p in procs:
        try:
            _, err = p.communicate(timeout=PROCESS_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
                q.communicate()
            return None
        res.append((p.returncode, err.decode(errors="replace")))
    return res


def _topics(path: Path) -> set[str] | None:
    """The log's channel topics, or None if it does not read as a tdoa log."""
    from tdoa_cli.analysis.info import log_info

    try:
        log_info(str(path))
        with open(path, "rb") as fh:
            return set(fingerprint_topics(fh.read()))
    except Exception:  # any failure to read is the answer
        return None


def fingerprint_topics(data: bytes) -> list[str]:
    msgs, _, _ = fingerprint(data)
    return sorted({m[0][0] for m in msgs if m[0] is not None})


def _one_error(err: str) -> bool:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    return len(lines) == 1 and lines[0].startswith("tdoa: error: ") and "internal" not in lines[0]


def run_concurrency(
    logs: dict[str, Path], work: Path, *, seed: int, quick: bool, repeats: int
) -> list[Outcome]:
    """Two in-place denoises of one file at once; two ``-o same`` runs at once (no --force).

    ``quick``: one run of one of the two scenarios (seeded), as each costs two processes."""
    outs: list[Outcome] = []
    base = logs["toa"].read_bytes()
    chains = {"a": ("es", "/tdoa/estimate/a"), "b": ("median", "/tdoa/estimate/b")}
    runs = [(m, r) for m in ("in-place", "same-output") for r in range(repeats)]
    if quick:
        runs = random.Random(seed + 4).sample(runs, 1)
    for mode, rep in runs:
        d = work / "conc" / f"{mode}-{rep}"
        d.mkdir(parents=True)
        (d / "t.mcap").write_bytes(base)
        extra = [] if mode == "in-place" else ["-o", "out.mcap"]
        procs = [
            _tdoa(["denoise", "t.mcap", "--no-foxglove", "-f", f, "--name", n, *extra], d)
            for n, (f, _) in chains.items()
        ]
        res = _finish(procs)
        o = Outcome(f"{mode}#{rep}", "concurrency", mode, "denoise x2", "ok")
        outs.append(o)
        if res is None:
            o.kind, o.detail = "hang", f"no exit within {PROCESS_TIMEOUT_S} s"
            continue
        target = d / ("t.mcap" if mode == "in-place" else "out.mcap")
        final = _topics(target) or set()
        left = sorted(os.listdir(d))
        codes = [c for c, _ in res]
        o.detail = f"exits {codes}"
        if any("Traceback" in e for _, e in res):
            o.kind, o.detail = "traceback", " | ".join(e for _, e in res)[-300:]
        elif [f for f in left if f.startswith(".tdoa-")]:
            o.kind, o.detail = "partial-output", f"left: {left}"
        elif any(c not in (0, 1) for c in codes):
            o.kind = "exit-code"
        elif any(c == 1 and not _one_error(e) for c, e in res):
            o.kind, o.detail = "stderr-lines", " | ".join(e for _, e in res)[-300:]
        elif mode == "same-output" and codes.count(0) != 1:
            # both 0: one result replaced the other without --force; both 1: none won
            o.kind = "clobbered" if codes.count(0) == 2 else "exit-code"
        elif mode == "same-output" and (d / "t.mcap").read_bytes() != base:
            o.kind = "input-modified"
        else:
            for (code, err), (name, (_, topic)) in zip(res, chains.items(), strict=True):
                if code == 0 and topic not in final:
                    o.kind, o.detail = "lost-chain", f"{name} exited 0, chain missing"
                if code == 1 and mode == "in-place":  # refused: kept beside the input
                    kept = [d / f for f in left if ".kept-" in f and f in err]
                    if not any(topic in (_topics(k) or ()) for k in kept):
                        o.kind, o.detail = "lost-chain", f"{name} refused: {err.strip()}"
            if o.kind == "ok" and 1 in codes:
                o.kind, o.detail = "clean-error", f"exits {codes}: one refused loudly"
    return outs


# held at its commit: says so on the fd given first, then waits for a line on stdin
_HOLD_AT_COMMIT = """
import os, runpy, sys
fd = int(sys.argv[1])
def held(real):
    def call(*args, **kwargs):
        os.write(fd, b"commit\\n")
        os.close(fd)
        sys.stdin.readline()
        return real(*args, **kwargs)
    return call
os.replace, os.rename = held(os.replace), held(os.rename)
sys.argv = ["tdoa", *sys.argv[2:]]
runpy.run_module("tdoa_cli", run_name="__main__")
"""


def _signal_once(sig_name: str, mode: str, data: bytes, d: Path) -> tuple[int, str] | str:
    """One run stopped by a signal at a synchronised point; (returncode, stderr), or a failure
    kind if the synchronisation point was never reached."""
    sig = getattr(signal, sig_name)
    if mode == "at-commit":
        # in place, the complete new file written, held just before it replaces the input
        r, w = os.pipe()
        p = subprocess.Popen(
            [sys.executable, "-c", _HOLD_AT_COMMIT, str(w), *SIGNAL_INPLACE],
            cwd=d,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            pass_fds=(w,),
        )
        os.close(w)
        with os.fdopen(r, "rb") as said:
            line = said.readline()  # b"" if it exited without reaching the commit
        if line != b"commit\n":
            p.kill()
            _, err = p.communicate()
            return f"exit-code: exit {p.returncode} before its commit: {err.decode()[-200:]}"
        p.send_signal(sig)
        try:
            _, err = p.communicate(timeout=PROCESS_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            p.kill()
            p.communicate()
            return "hang"
        return p.returncode, err.decode(errors="replace")
    # half-fed: reading its log from a pipe of which only the first half was written; its
    # temporary output exists, so it is provably in the middle of its pass
    p = _tdoa(["denoise", "-", "--no-foxglove", "-o", "out.mcap"], d, stdin=subprocess.PIPE)
    assert p.stdin is not None
    stdin = p.stdin

    def feed() -> None:
        with contextlib.suppress(BrokenPipeError):
            stdin.write(data[: len(data) // 2])
            stdin.flush()

    feeder = threading.Thread(target=feed)
    feeder.start()
    t0 = time.monotonic()
    while not [f for f in os.listdir(d) if f.startswith(".tdoa-")]:
        if p.poll() is not None or time.monotonic() - t0 > PROCESS_TIMEOUT_S:
            p.kill()
            feeder.join()
            p.communicate()
            return "exit-code" if p.returncode is not None else "hang"
        time.sleep(0.005)  # polling only: the outcome does not depend on how long it takes
    p.send_signal(sig)
    try:
        p.wait(timeout=PROCESS_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait()
        feeder.join()
        return "hang"
    feeder.join()
    with contextlib.suppress(BrokenPipeError):
        stdin.close()
    assert p.stderr is not None and p.stdout is not None
    err = p.stderr.read().decode(errors="replace")
    p.stderr.close()
    p.stdout.close()
    return p.returncode, err


def run_signals(
    logs: dict[str, Path], work: Path, *, seed: int, quick: bool, repeats: int
) -> list[Outcome]:
    """SIGTERM, SIGHUP and SIGINT to a real ``tdoa denoise`` mid-pass and at its commit."""
    data = logs["toa"].read_bytes()
    combos = [(s, m) for s in SIGNALS for m in ("half-fed", "at-commit")] * repeats
    if quick:
        combos = random.Random(seed + 3).sample(combos, 1)
    outs: list[Outcome] = []
    for i, ((sig_name, want_code, want_line), mode) in enumerate(combos):
        d = work / "sig" / str(i)
        d.mkdir(parents=True)
        (d / "in.mcap").write_bytes(data)
        o = Outcome(
            f"{sig_name}:{mode}#{i}", "signals", mode, f"denoise ({sig_name})", "clean-stop"
        )
        outs.append(o)
        got = _signal_once(sig_name, mode, data, d)
        if isinstance(got, str):
            kind, _, why = got.partition(": ")
            o.kind, o.detail = kind, f"the synchronisation point was not reached {why}"
            continue
        code, err = got
        left = sorted(os.listdir(d))
        if "Traceback" in err:
            o.kind, o.detail = "traceback", err[-300:]
        elif code != want_code:
            o.kind, o.detail = "signal-exit", f"exit {code}, wanted {want_code}: {err.strip()}"
        elif err != want_line + "\n":
            o.kind, o.detail = "stderr-lines", repr(err[:300])
        elif left != ["in.mcap"]:
            o.kind, o.detail = "partial-output", f"left: {left}"
        elif (d / "in.mcap").read_bytes() != data:
            o.kind = "input-modified"
        else:
            o.detail = f"exit {code}"
    return outs


def run_hostile(
    logs: dict[str, Path],
    *,
    seed: int,
    quick: bool,
    repeats: int,
    scratch: Path,
    timeout_s: float = TIMEOUT_S,
) -> list[Outcome]:
    """The families beyond byte damage (bombs are ordinary cases): values, concurrency, signals."""
    init_worker({k: str(v) for k, v in logs.items()}, {}, timeout_s, str(scratch))
    work = _W.work
    outs = run_values(logs, work, seed=seed, quick=quick)
    outs += run_concurrency(logs, work, seed=seed, quick=quick, repeats=repeats)
    outs += run_signals(logs, work, seed=seed, quick=quick, repeats=1 if quick else repeats)
    shutil.rmtree(work, ignore_errors=True)
    return outs


def available_commands() -> tuple[dict[str, list[str]], list[str]]:
    """The commands to run, and the names of log-reading commands the campaign does not know."""
    import click

    from tdoa_cli.cli.main import main

    # the group loads its commands lazily: ``main.commands`` is empty, list_commands is not
    present = set(main.list_commands(click.Context(main)))
    cmds = {**CORE_COMMANDS, **SAMPLE_COMMANDS}
    for name, args in OPTIONAL_COMMANDS.items():
        if name in present:
            cmds[name] = args
    # simulate, evaluate and import read no log
    known = {"info", "denoise", "report", "simulate", "evaluate", "import", *OPTIONAL_COMMANDS}
    unknown = sorted(present - known)
    return cmds, unknown


@dataclass
class Results:
    outcomes: list[Outcome]
    n_cases: int
    seconds: float
    bases: dict[str, int]
    unknown_commands: list[str]

    @property
    def failures(self) -> list[Outcome]:
        return [o for o in self.outcomes if o.kind in FAILURE_KINDS]

    def counts(self) -> Counter[str]:
        return Counter(o.kind for o in self.outcomes)


def run_campaign(
    *,
    seed: int = 0,
    quick: bool = False,
    jobs: int | None = None,
    folder: Path | None = None,
    subprocesses: int = 10,
    timeout_s: float = TIMEOUT_S,
    max_cases: int | None = None,
    per_family: int | None = None,
    progress: bool = False,
    hostile: bool = True,
    hostile_repeats: int = 3,
) -> Results:
    """Build the logs, damage them, run every command on every case, classify.

    ``per_family`` keeps a seeded sample of that many cases per base log and damage family (the
    test suite's subset); ``max_cases`` a seeded sample of that many byte-damaged files (the
    bombs are always all run). ``hostile`` adds the hostile values, concurrency and signal
    families (``hostile_repeats`` runs of each concurrency and signal scenario; one in
    ``quick``).
    """
    t0 = time.monotonic()
    tmp = Path(tempfile.mkdtemp(prefix="tdoa-campaign-logs-")) if folder is None else folder
    try:
        logs = build_logs(tmp)
        paths = {k: str(v) for k, v in logs.items()}
        bases = {k: v.read_bytes() for k, v in logs.items()}
        cases = make_cases(bases, seed=seed, quick=quick)
        if per_family is not None:
            groups: dict[tuple[str, str], list[Case]] = {}
            for c in cases:
                groups.setdefault((c.base, c.family), []).append(c)
            pick = random.Random(seed)
            cases = [
                dataclasses.replace(c, sample=True)
                for g in groups.values()
                for c in pick.sample(g, min(per_family, len(g)))
            ]
        if max_cases is not None:
            # a budget for the byte damage, stratified: 3 cases of every base log and family
            # first (the magic family has 3 per log), the rest a seeded sample; every bomb kept
            bombs = [c for c in cases if c.family == "bomb"]
            strata: dict[tuple[str, str], list[Case]] = {}
            for c in cases:
                if c.family != "bomb":
                    strata.setdefault((c.base, c.family), []).append(c)
            pick = random.Random(seed)
            first = [c for g in strata.values() for c in pick.sample(g, min(3, len(g)))]
            taken = set(map(id, first))
            rest = [c for g in strata.values() for c in g if id(c) not in taken]
            n_rest = max(0, min(max_cases - len(first), len(rest)))
            cases = first + pick.sample(rest, n_rest) + bombs
        commands, unknown = available_commands()
        outcomes: list[Outcome] = []
        jobs = jobs or os.cpu_count() or 1
        scratch = _scratch_root()
        if jobs == 1:
            previous = signal.getsignal(signal.SIGALRM)
            try:
                init_worker(paths, commands, timeout_s, str(scratch))
                for i, c in enumerate(cases):
                    outcomes += run_case(c)
                    if progress and i % 2000 == 0:
                        print(f"  {i}/{len(cases)} cases", file=sys.stderr)
            finally:
                signal.signal(signal.SIGALRM, previous)
        else:
            ctx = mp.get_context("fork")
            with ctx.Pool(
                jobs, initializer=init_worker, initargs=(paths, commands, timeout_s, str(scratch))
            ) as pool:
                chunks = [cases[i : i + 64] for i in range(0, len(cases), 64)]
                it = pool.imap_unordered(run_cases, chunks)
                for i in range(len(chunks)):
                    try:
                        outcomes += it.next(timeout=600)
                    except mp.TimeoutError:
                        outcomes.append(
                            Outcome("pool", "", "", "*", "hang", "a worker stopped answering")
                        )
                        pool.terminate()
                        break
                    if progress and i % 100 == 0:
                        print(f"  {i * 64}/{len(cases)} cases", file=sys.stderr)
        n_hostile = 0
        if hostile:
            previous = signal.getsignal(signal.SIGALRM)
            try:
                more = run_hostile(
                    logs,
                    seed=seed,
                    quick=quick,
                    repeats=hostile_repeats,
                    scratch=scratch,
                    timeout_s=timeout_s,
                )
            finally:
                signal.signal(signal.SIGALRM, previous)
            n_hostile = len(more)
            outcomes += more
        if subprocesses:
            previous = signal.getsignal(signal.SIGALRM)
            try:
                outcomes += run_subprocess_sample(
                    cases, paths, subprocesses, seed, timeout_s, str(scratch)
                )
            except RuntimeError as err:  # e.g. the tree changed under a long run
                outcomes.append(Outcome("subprocess", "", "", "*", "exit-code", str(err)))
            finally:
                signal.signal(signal.SIGALRM, previous)
        shutil.rmtree(scratch, ignore_errors=True)
        return Results(
            outcomes,
            len(cases) + n_hostile,
            time.monotonic() - t0,
            {k: len(v) for k, v in bases.items()},
            unknown,
        )
    finally:
        if folder is None:
            shutil.rmtree(tmp, ignore_errors=True)


# --------------------------------------------------------------------------------------------
# reporting
# --------------------------------------------------------------------------------------------
def machine() -> str:
    return (
        f"{platform.node()}, {platform.platform()}, Python {platform.python_version()}, "
        f"{os.cpu_count()} CPUs"
    )


def summary_markdown(res: Results, command: str) -> str:
    cnt = res.counts()
    fails = Counter(o.kind for o in res.failures)
    lines = [
        BEGIN,
        f"Command: `{command}`  ",
        f"Date: {dt.datetime.now(dt.UTC).strftime('%Y-%m-%d %H:%M UTC')}  ",
        f"Machine: {machine()}  ",
        f"Wall time: {res.seconds:.0f} s",
        "",
        "Base logs (simulated, denoised once, Foxglove views dropped, 3 kB chunks): "
        + ", ".join(f"`{k}` {v} bytes" for k, v in res.bases.items()),
        "",
        "| quantity | count |",
        "|---|---:|",
        f"| cases (damaged and hostile files, concurrent and signalled runs) | {res.n_cases} |",
        f"| command runs | {len(res.outcomes)} |",
        f"| clean errors (exit 1, one line naming the file) | {cnt['clean-error']} |",
        f"| successes with identical results | {cnt['ok']} |",
        f"| successes with a one-line note (exit 3) | {cnt['ok-note']} |",
        f"| undetectable changes (no data CRC; output validates) | {cnt['undetectable']} |",
        f"| stopped by a signal as documented (exit 143/129/130, one line, nothing left) | {cnt['clean-stop']} |",
        f"| **failures** | **{len(res.failures)}** |",
    ]
    for kind in FAILURE_KINDS:
        lines.append(f"| {kind} | {fails.get(kind, 0)} |")
    lines += [
        "",
        "Outcomes per damage family:",
        "",
        "| family | runs | clean error | ok | ok (exit 3) | undetectable | clean stop | failures |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    fam: dict[str, Counter[str]] = {}
    for o in res.outcomes:
        fam.setdefault(o.family or "?", Counter())[o.kind] += 1
    for f, c in sorted(fam.items()):
        nf = sum(v for k, v in c.items() if k in FAILURE_KINDS)
        lines.append(
            f"| {f} | {sum(c.values())} | {c['clean-error']} | {c['ok']} | {c['ok-note']} | {c['undetectable']} | {c['clean-stop']} | {nf} |"
        )
    lines += ["", "Error messages seen (first words after the file name):", ""]
    msgs = Counter(  # numbers as N: "truncated at byte 8015" and "... 490" are one message
        re.sub(r"\d+", "N", o.detail.split("(")[0].strip())[:60]
        for o in res.outcomes
        if o.kind == "clean-error"
    )
    for m, n in msgs.most_common(20):
        lines.append(f"- {n} × `{m}`")
    cmds = sorted({o.command for o in res.outcomes})
    lines += ["", "Commands run: " + ", ".join(f"`{c}`" for c in cmds)]
    if res.unknown_commands:
        lines.append("Commands present but not covered: " + ", ".join(res.unknown_commands))
    lines.append(END)
    return "\n".join(lines)


def write_docs(md: str) -> None:
    text = DOCS.read_text() if DOCS.exists() else f"# Reliability\n\n{BEGIN}\n{END}\n"
    if BEGIN in text and END in text:
        head, rest = text.split(BEGIN, 1)
        _, tail = rest.split(END, 1)
        text = head + md + tail
    else:
        text += "\n" + md + "\n"
    DOCS.write_text(text)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="a sampled subset (about a minute)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the random damage [default: 0]")
    ap.add_argument("--jobs", type=int, default=None, help="worker processes [default: CPUs]")
    ap.add_argument("--subprocesses", type=int, default=10, help="cases also run as real processes")
    ap.add_argument("--no-docs", action="store_true", help="do not update docs/reliability.md")
    ap.add_argument("--show", type=int, default=20, help="failures to print")
    ap.add_argument(
        "--max-cases",
        type=int,
        default=None,
        help="budget: a stratified seeded sample of this many damaged files [default: all]",
    )
    ap.add_argument(
        "--hostile-repeats",
        type=int,
        default=3,
        help="runs of each concurrency and signal scenario [default: 3]",
    )
    args = ap.parse_args(argv)
    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
        # started in the background by a shell without job control: the signal family's
        # children would inherit the ignored SIGINT (and rightly keep ignoring it)
        signal.signal(signal.SIGINT, signal.default_int_handler)
    res = run_campaign(
        seed=args.seed,
        quick=args.quick,
        jobs=args.jobs,
        subprocesses=args.subprocesses,
        progress=True,
        max_cases=args.max_cases,
        hostile_repeats=args.hostile_repeats,
    )
    cnt = res.counts()
    print(f"cases tried: {res.n_cases}, command runs: {len(res.outcomes)}, {res.seconds:.0f} s")
    print(
        f"clean errors: {cnt['clean-error']}, successes: {cnt['ok']} (+{cnt['ok-note']} exit 3), undetectable: {cnt['undetectable']}"
    )
    fails = Counter(o.kind for o in res.failures)
    print(f"failures: {len(res.failures)} " + json.dumps(dict(fails)))
    for o in res.failures[: args.show]:
        print(f"  FAIL {o.kind}: {o.command} {o.case} [{o.region}] {o.detail}")
    if not args.no_docs and not args.quick:
        command = "python tools/damage_campaign.py" + (f" --seed {args.seed}" if args.seed else "")
        if args.jobs is not None:
            command += f" --jobs {args.jobs}"
        if args.max_cases is not None:
            command += f" --max-cases {args.max_cases}"
        if args.hostile_repeats != 3:
            command += f" --hostile-repeats {args.hostile_repeats}"
        write_docs(summary_markdown(res, command))
        print(f"wrote the counts into {DOCS.relative_to(ROOT)}")
    return 1 if res.failures else 0


if __name__ == "__main__":
    with contextlib.suppress(KeyboardInterrupt):
        sys.exit(main())
