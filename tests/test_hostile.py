"""Hostile conditions: concurrent runs, files changing under a command, outputs that are the
input or not regular files, decompression bombs, real signals, hostile values (issue 19).

Hostile files are generated here; concurrency is synchronised by events and pipes, never by
sleeps. See ``docs/reliability.md`` ("Hostile conditions").
"""

from __future__ import annotations

import fcntl
import os
import stat
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner
from mcap.stream_reader import StreamReader

from tdoa_cli.analysis import denoise as dn
from tdoa_cli.cli.main import main
from tdoa_cli.errors import OutputError
from tdoa_cli.io import logio
from tdoa_cli.io.textout import atomic_text


def cli(*args: str) -> Any:
    return CliRunner().invoke(main, list(args))


def topics(path: Path) -> set[str]:
    with open(path, "rb") as fh:
        return {
            r.topic
            for r in StreamReader(fh).records
            if type(r).__name__ == "Channel"  # noqa: E721 - mcap's record classes
        }


@pytest.fixture(scope="module")
def raw_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("hostile") / "raw.mcap"
    r = cli(
        *("simulate", "--windows", "6", "-k", "4", "--gnbs", "5", "--seed", "5"),
        *("-o", str(path)),
    )
    assert r.exit_code == 0, r.stderr
    r = cli("denoise", str(path), "--no-foxglove", "-f", "ages")  # so that it has estimates
    assert r.exit_code == 0, r.stderr
    return path


@pytest.fixture
def log(raw_log: Path, tmp_path: Path) -> Path:
    p = tmp_path / "t.mcap"
    p.write_bytes(raw_log.read_bytes())
    return p


def _request(name: str, filt: str) -> dn.DenoiseOptions:
    return dn.plan(dn.DenoiseRequest(filters=(filt,), chain_name=name, foxglove=False))


# --------------------------------------------------------------------------------------------
# 1. two in-place denoises of one file: nothing lost
# --------------------------------------------------------------------------------------------
def test_concurrent_in_place_denoises_keep_both_chains(
    log: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A holds the input (paused in its progress callback) while B starts: B waits on the lock
    (an event says so), A finishes and replaces the file, B then reads A's result and adds its
    chain. Both succeed; the file has both chains."""
    a_running, go, b_waiting = threading.Event(), threading.Event(), threading.Event()
    real = logio._flock

    def flock(fd: int, op: int) -> Any:
        if not op & fcntl.LOCK_NB and threading.current_thread().name == "b":
            b_waiting.set()
        return real(fd, op)

    monkeypatch.setattr(logio, "_flock", flock)
    errors: list[BaseException] = []

    def run(name: str, filt: str, progress: Any) -> None:
        try:
            dn.denoise(str(log), str(log), _request(name, filt), progress=progress)
        except BaseException as err:  # noqa: BLE001 - reported by the main thread
            errors.append(err)

    def pause_a(done: int, total: int | None) -> None:
        a_running.set()
        go.wait()

    ta = threading.Thread(target=run, args=("a", "es", pause_a), name="a")
    tb = threading.Thread(target=run, args=("b", "median", None), name="b")
    ta.start()
    assert a_running.wait(60)
    tb.start()
    assert b_waiting.wait(60)  # B is blocked on the lock A holds
    go.set()
    ta.join()
    tb.join()
    assert not errors, errors
    assert {"/tdoa/estimate/a", "/tdoa/estimate/b"} <= topics(log)


def test_concurrent_in_place_denoises_as_real_processes(log: Path) -> None:
    """`tdoa denoise t.mcap -f es --name a & tdoa denoise t.mcap -f median --name b & wait`:
    whatever the interleaving, both exit 0 and both chains are in the file."""
    cmd = [sys.executable, "-m", "tdoa_cli", "denoise", str(log), "--no-foxglove"]
    procs = [
        subprocess.Popen([*cmd, "-f", f, "--name", n], stderr=subprocess.PIPE, text=True)
        for f, n in (("es", "a"), ("median", "b"))
    ]
    for p in procs:
        _, err = p.communicate()
        assert p.returncode == 0, err
    assert {"/tdoa/estimate/a", "/tdoa/estimate/b"} <= topics(log)


def test_in_place_refuses_when_the_input_was_replaced_meanwhile(log: Path, tmp_path: Path) -> None:
    """Another program replaces the input while denoise runs: no replace, one error naming the
    kept result, which is a complete log."""
    other = tmp_path / "other.mcap"
    other.write_bytes(log.read_bytes())
    before = other.read_bytes()

    def swap(done: int, total: int | None) -> None:
        if not swap.done:  # type: ignore[attr-defined]
            swap.done = True  # type: ignore[attr-defined]
            os.replace(other, log)

    swap.done = False  # type: ignore[attr-defined]
    with pytest.raises(OutputError, match="changed on disk") as exc:
        dn.denoise(str(log), str(log), _request("a", "es"), progress=swap)
    assert log.read_bytes() == before  # the other program's file stands
    kept = Path(str(exc.value).rsplit("the result is in ", 1)[1])
    assert kept.parent == log.parent and kept.name.startswith("t.kept-")
    assert "/tdoa/estimate/a" in topics(kept)
    assert not list(tmp_path.glob(".tdoa-*"))


# --------------------------------------------------------------------------------------------
# 2. no clobbering at commit time
# --------------------------------------------------------------------------------------------
def test_output_created_during_the_run_is_not_clobbered(log: Path, tmp_path: Path) -> None:
    target = tmp_path / "out.mcap"

    def create(done: int, total: int | None) -> None:
        if not target.exists():
            target.write_bytes(b"someone else's")

    with pytest.raises(OutputError, match="created by another program") as exc:
        dn.denoise(str(log), str(target), _request("a", "es"), progress=create)
    assert target.read_bytes() == b"someone else's"
    kept = Path(str(exc.value).rsplit("the result is in ", 1)[1])
    assert "/tdoa/estimate/a" in topics(kept)


def test_text_output_created_during_the_run_is_not_clobbered(tmp_path: Path) -> None:
    target = tmp_path / "out.csv"
    with pytest.raises(OutputError, match="created by another program"):
        with atomic_text(str(target), force=False) as fh:
            fh.write("mine\n")
            target.write_text("theirs\n")
    assert target.read_text() == "theirs\n"
    with atomic_text(str(target), force=True) as fh:  # --force does overwrite
        fh.write("mine\n")
    assert target.read_text() == "mine\n"


# --------------------------------------------------------------------------------------------
# 3. the output is the input
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "args",
    [
        ("export", "{log}", "--format", "csv"),
        ("export", "{log}", "--format", "geojson"),
        ("report", "{log}", "--format", "csv", "--bootstrap", "20"),
        ("denoise", "{log}", "-f", "es"),
    ],
)
def test_output_equal_to_the_input_is_refused(log: Path, args: tuple[str, ...]) -> None:
    before = log.read_bytes()
    alias = f"{log.parent}/./{log.name}"  # the same file under another spelling
    r = cli(*(a.format(log=log) for a in args), "-o", alias, "--force")
    assert r.exit_code == 1, (r.exit_code, r.stderr)
    assert "is this command's input" in r.stderr and r.stderr.count("\n") == 1
    assert log.read_bytes() == before


def test_import_output_equal_to_a_table_is_refused(log: Path, tmp_path: Path) -> None:
    tables = tmp_path / "tables"
    r = cli("export", str(log), "--format", "tables", "-o", str(tables))
    assert r.exit_code == 0, r.stderr
    meas = next(tables.glob("measurements*.csv"))
    dep = next(tables.glob("deployment*.csv"))
    before = meas.read_bytes()
    r = cli("import", str(meas), "-d", str(dep), "-o", str(meas), "--force")
    assert r.exit_code == 1 and "is this command's input" in r.stderr, r.stderr
    assert meas.read_bytes() == before


def test_input_registry_is_per_command(log: Path, tmp_path: Path) -> None:
    """A file read by an earlier command may be the output of a later one."""
    out = tmp_path / "r.csv"
    r = cli("report", str(log), "--format", "csv", "--bootstrap", "20", "-o", str(out))
    assert r.exit_code == 0, r.stderr
    r = cli("simulate", "--windows", "3", "-k", "4", "--gnbs", "5", "-o", str(log), "--force")
    assert r.exit_code == 0, r.stderr


# --------------------------------------------------------------------------------------------
# 4. outputs that are not regular files
# --------------------------------------------------------------------------------------------
def test_fifo_output_is_written_to_not_replaced(log: Path, tmp_path: Path) -> None:
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    got: list[bytes] = []
    reader = threading.Thread(target=lambda: got.append(fifo.read_bytes()))
    reader.start()
    r = cli("report", str(log), "--format", "csv", "--bootstrap", "20", "-o", str(fifo), "--force")
    reader.join()
    assert r.exit_code == 0, r.stderr
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode)
    assert got[0].decode().startswith("file,")
    assert not list(tmp_path.glob(".tdoa-*"))


def test_fifo_output_of_denoise_gets_the_log(log: Path, tmp_path: Path) -> None:
    fifo = tmp_path / "pipe.mcap"
    os.mkfifo(fifo)
    copy = tmp_path / "copy.mcap"
    reader = threading.Thread(target=lambda: copy.write_bytes(fifo.read_bytes()))
    reader.start()
    r = cli("denoise", str(log), "-f", "es", "--no-foxglove", "-o", str(fifo), "--force")
    reader.join()
    assert r.exit_code == 0, r.stderr
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode)
    assert "/tdoa/estimate/es" in topics(copy)


@pytest.mark.parametrize("cmd", ["report", "denoise"])
def test_symlink_output_is_refused(log: Path, tmp_path: Path, cmd: str) -> None:
    pointee = tmp_path / "precious.txt"
    pointee.write_text("keep me")
    link = tmp_path / "link.out"
    link.symlink_to(pointee)
    extra = ("--bootstrap", "20") if cmd == "report" else ("-f", "es")
    r = cli(cmd, str(log), *extra, "-o", str(link), "--force")
    assert r.exit_code == 1 and "symbolic link" in r.stderr, r.stderr
    assert link.is_symlink() and pointee.read_text() == "keep me"


# --------------------------------------------------------------------------------------------
# 5. decompression bombs and oversized messages
# --------------------------------------------------------------------------------------------
def _one_message_log(path: Path, data: bytes, compression: str) -> Path:
    """A valid MCAP (no data CRC) with one measurements channel and one message ``data``."""
    from mcap.writer import CompressionType, Writer

    kind = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "": CompressionType.NONE}
    with open(path, "wb") as fh:
        w = Writer(fh, compression=kind[compression], chunk_size=1 << 30)
        w.start()
        sid = w.register_schema("tdoa.Measurement", "jsonschema", b"{}")
        cid = w.register_channel("/tdoa/measurements", "json", sid)
        w.add_message(channel_id=cid, log_time=1, publish_time=1, data=data)
        w.finish()
    return path


def _set_chunk_claim(path: Path, claimed: int) -> None:
    """Make the (only) chunk claim ``claimed`` bytes uncompressed (CRC zeroed)."""
    buf = bytearray(path.read_bytes())
    pos = 8
    while buf[pos] != 0x06:
        pos += 9 + int.from_bytes(buf[pos + 1 : pos + 9], "little")
    at = pos + 9 + 16  # opcode, length, start and end time
    buf[at : at + 8] = claimed.to_bytes(8, "little")
    buf[at + 8 : at + 12] = bytes(4)
    path.write_bytes(bytes(buf))


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
def test_chunk_claiming_gigabytes_is_refused(tmp_path: Path, compression: str) -> None:
    """98 kB claiming 3.25 GB: refused before any decompression, by every reading command."""
    path = _one_message_log(tmp_path / "bomb.mcap", bytes(100_000), compression)
    _set_chunk_claim(path, 3_250_000_000)
    for args in (("info",), ("report",), ("export", "--format", "csv"), ("denoise", "-o", "-")):
        r = cli(args[0], str(path), *args[1:])
        assert r.exit_code == 1, (args, r.exit_code, r.stderr)
        assert "decompression bomb" in r.stderr and r.stderr.count("\n") == 1, r.stderr
    with open(path, "rb") as fh:  # stdin too
        r = subprocess.run(
            [sys.executable, "-m", "tdoa_cli", "info", "-"],
            stdin=fh,
            capture_output=True,
            text=True,
        )
    assert r.returncode == 1 and "decompression bomb" in r.stderr, r.stderr


def test_honest_zstd_bomb_is_refused_by_its_ratio(tmp_path: Path) -> None:
    path = _one_message_log(tmp_path / "zeros.mcap", bytes(32 << 20), "zstd")
    assert path.stat().st_size < 100_000
    r = cli("info", str(path))
    assert r.exit_code == 1 and "decompression bomb" in r.stderr, r.stderr


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
def test_chunk_holding_more_than_it_claims_stops_at_the_claim(
    tmp_path: Path, compression: str
) -> None:
    path = _one_message_log(tmp_path / "liar.mcap", b" " * (8 << 20), compression)
    _set_chunk_claim(path, 1 << 20)
    r = cli("info", str(path))
    assert r.exit_code == 1 and "decompresses to more bytes" in r.stderr, r.stderr


def test_large_lz4_chunk_whose_message_runs_past_its_claim(tmp_path: Path) -> None:
    """A claim above the one-piece size (within lz4's ratio; zstd's ratio refuses it): the
    message's record head already says it runs past."""
    path = _one_message_log(tmp_path / "liar.mcap", b" " * (8 << 20), "lz4")
    _set_chunk_claim(path, 5 << 20)
    r = cli("info", str(path))
    assert r.exit_code == 1 and r.stderr.count("\n") == 1, r.stderr
    assert f"past the {5 << 20} bytes the chunk claims" in r.stderr, r.stderr


@pytest.mark.parametrize("compression", ["", "zstd"])
def test_message_padded_with_whitespace_is_refused(tmp_path: Path, compression: str) -> None:
    """A valid JSON message padded past the per-message limit (the file itself is that big
    uncompressed; compressed, the chunk's ratio gives it away)."""
    pad = logio.MAX_MESSAGE_BYTES + 1 if compression == "" else 256 << 20
    data = b'{"window_id": 0' + b" " * pad + b"}"
    path = _one_message_log(tmp_path / "padded.mcap", data, compression)
    r = cli("info", str(path))
    want = "exceeds the limit" if compression == "" else "decompression bomb"
    assert r.exit_code == 1 and want in r.stderr, r.stderr


def test_a_chunk_channel_is_read_as_mcap_reads_it() -> None:
    """``logio._chunk_channel`` (one unpack per field) against ``mcap``'s ``Channel.read`` on
    seeded damaged channel records (bytes changed, inserted, deleted; the record cut short):
    it returns a channel exactly when ``mcap`` reads one that fills the record, the same one."""
    import io
    import random

    from mcap.data_stream import ReadDataStream, RecordBuilder
    from mcap.records import Channel

    rng = random.Random(1218)
    bodies = []
    for i in range(24):
        b = RecordBuilder()
        meta = {f"k{j}" * (i % 3): "v\u00fc" * (i % 4) for j in range(i % 5)}
        Channel(id=i, topic=f"/t/{i}" + "\u00e9" * (i % 2), message_encoding="json" * (i % 2),
                metadata=meta, schema_id=i % 3).write(b)
        bodies.append(b.end()[9:])  # the record without its opcode and length
    found = {True: 0, False: 0}
    for trial in range(2000):
        body = bytearray(rng.choice(bodies))
        end = len(body)
        if trial % 10:  # the undamaged record every tenth case
            what, j = rng.randrange(4), rng.randrange(len(body))
            if what == 0:
                body[j] = rng.choice([0, 1, 0x7F, 0x80, 0xC3, 0xFF, rng.randrange(256)])
            elif what == 1:
                body[j:j] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 6)))
            elif what == 2:
                del body[j : j + rng.randint(1, 6)]
            end = len(body) if what else end
            if what == 3:
                end = j  # the record's length claims fewer bytes than its fields
        data = bytes(body) + bytes(rng.randrange(256) for _ in range(8))  # the next record
        stream = ReadDataStream(io.BytesIO(data))
        try:
            ref = Channel.read(stream)
        except Exception:  # what chunk_records names as damage
            ref = None
        exact = ref is not None and stream.count == end
        got = logio._chunk_channel(data, 0, end)
        assert (got is not None) == exact, (trial, got, ref)
        assert got is None or got == ref, trial
        if trial % 10 == 0:
            assert got is not None, trial
        found[exact] += 1
    assert found[True] > 300 and found[False] > 300, found


def _raw_chunk_log(path: Path, records: bytes, compression: str, claim: int | None = None) -> Path:
    """An MCAP whose one chunk holds ``records`` (any bytes; claimed honestly or ``claim``) and a
    footer."""
    import lz4.frame
    import zstandard
    from mcap.data_stream import RecordBuilder
    from mcap.records import Chunk, DataEnd, Footer, Header

    packed = {
        "lz4": lz4.frame.compress,
        "zstd": zstandard.ZstdCompressor().compress,
        "": bytes,
    }[compression](records)
    b = RecordBuilder()
    Header(profile="", library="test").write(b)
    Chunk(
        compression=compression,
        data=packed,
        message_start_time=0,
        message_end_time=0,
        uncompressed_crc=0,
        uncompressed_size=len(records) if claim is None else claim,
    ).write(b)
    DataEnd(data_section_crc=0).write(b)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(b)
    path.write_bytes(b"\x89MCAP0\r\n" + b.end() + b"\x89MCAP0\r\n")
    return path


class _CountingLz4:
    """Replaces ``lz4.frame.LZ4FrameDecompressor``, counting the bytes it produces."""

    real: Any = None
    produced = 0

    def __init__(self) -> None:
        self._inner = _CountingLz4.real()
        self.eof = False

    def decompress(self, data: bytes, max_length: int = -1) -> bytes:
        out: bytes = self._inner.decompress(data, max_length=max_length)
        self.eof = self._inner.eof
        _CountingLz4.produced += len(out)
        return out


@pytest.fixture
def lz4_counter(monkeypatch: pytest.MonkeyPatch) -> type[_CountingLz4]:
    import lz4.frame

    _CountingLz4.real = lz4.frame.LZ4FrameDecompressor
    _CountingLz4.produced = 0
    monkeypatch.setattr(lz4.frame, "LZ4FrameDecompressor", _CountingLz4)
    return _CountingLz4


def test_lz4_chunk_of_zeros_within_the_limits_is_damage(
    tmp_path: Path, lz4_counter: type[_CountingLz4]
) -> None:
    """lz4 packs zeros only ~255:1, so 32 MB of them (~130 kB) pass the ratio and size limits.
    They are not records (opcode 0x00 is reserved): one line naming the damage, not a false
    "truncated", and refused after the first piece of output, not all 32 MB (issue 19 review:
    100 MB took 103 s and said "truncated")."""
    n = 32_000_000
    path = _raw_chunk_log(tmp_path / "zeros.mcap", bytes(n), "lz4")
    assert path.stat().st_size * logio.MAX_CHUNK_RATIO > n  # within the ratio
    for args in (("info",), ("report",), ("denoise", "-o", "-")):
        lz4_counter.produced = 0
        r = cli(args[0], str(path), *args[1:])
        assert r.exit_code == 1, (args, r.stderr)
        assert r.stderr.count("\n") == 1 and str(path) in r.stderr, r.stderr
        assert "opcode 0x00" in r.stderr and "truncated" not in r.stderr, r.stderr
        assert 0 < lz4_counter.produced <= 2 << 20, lz4_counter.produced


@pytest.mark.parametrize("compression", ["", "zstd", "lz4"])
def test_chunk_records_running_past_its_end_are_damage_not_truncation(
    tmp_path: Path, compression: str
) -> None:
    """A message whose length runs past its chunk's end, in a file with its footer."""
    head = bytes([0x05]) + (5000).to_bytes(8, "little")
    path = _raw_chunk_log(tmp_path / "long.mcap", head + bytes(100), compression)
    r = cli("info", str(path))
    assert r.exit_code == 1 and r.stderr.count("\n") == 1, r.stderr
    assert str(path) in r.stderr and "runs to byte 5009" in r.stderr, r.stderr
    assert "truncated" not in r.stderr, r.stderr


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
def test_valid_records_followed_by_more_than_the_claim(tmp_path: Path, compression: str) -> None:
    """The claim ends exactly after a valid message; the decompressor has more: one byte past the
    claim is enough to tell."""
    message = (1).to_bytes(2, "little") + bytes(20) + b"{}"
    record = bytes([0x05]) + len(message).to_bytes(8, "little") + message
    path = _raw_chunk_log(tmp_path / "more.mcap", record + bytes(1 << 20), compression, len(record))
    r = cli("info", str(path))
    assert r.exit_code == 1 and r.stderr.count("\n") == 1, r.stderr
    assert f"decompresses to more bytes, not the {len(record)} it claims" in r.stderr, r.stderr


@pytest.mark.parametrize("where", ["first record", "summary"])
def test_summary_fast_path_never_lets_mcap_decompress_a_chunk(
    tmp_path: Path, where: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`info`'s summary shortcut reads the first record and the summary with mcap's reader: a
    chunk there (CRC-valid summary) was decompressed by mcap without our limits (800 MB of zeros:
    184 s, 826 MB). mcap's own chunk decompression must never run."""
    import zlib

    import mcap.stream_reader
    import zstandard
    from mcap.data_stream import RecordBuilder
    from mcap.records import Chunk, DataEnd, Header, Statistics

    calls: list[int] = []

    def refuse(*_: Any, **__: Any) -> Any:  # errors are caught: the call is recorded
        calls.append(1)
        raise ValueError("mcap decompressed a chunk")

    monkeypatch.setattr(mcap.stream_reader, "breakup_chunk", refuse)
    n = 8_000_000
    chunk = Chunk(
        compression="zstd",
        data=zstandard.ZstdCompressor().compress(bytes(n)),
        message_start_time=0,
        message_end_time=0,
        uncompressed_crc=0,
        uncompressed_size=n,
    )
    data, summary = RecordBuilder(), RecordBuilder()
    if where == "summary":
        Header(profile="", library="test").write(data)
        chunk.write(summary)
    else:
        chunk.write(data)
    DataEnd(data_section_crc=0).write(data)
    Statistics(
        message_count=0,
        schema_count=0,
        channel_count=0,
        attachment_count=0,
        metadata_count=0,
        chunk_count=0,
        message_start_time=0,
        message_end_time=0,
        channel_message_counts={},
    ).write(summary)
    magic = b"\x89MCAP0\r\n"
    head = magic + data.end()
    tail = summary.end() + bytes([0x02]) + (20).to_bytes(8, "little")
    tail += len(head).to_bytes(8, "little") + bytes(8)
    path = tmp_path / "sum.mcap"
    path.write_bytes(head + tail + zlib.crc32(tail).to_bytes(4, "little") + magic)
    r = cli("info", str(path))
    assert r.exit_code == 1 and r.stderr.count("\n") == 1 and str(path) in r.stderr, r.stderr
    assert "decompression bomb" in r.stderr, r.stderr
    assert calls == []


def test_message_padded_with_whitespace_in_lz4_is_refused_early(
    tmp_path: Path, lz4_counter: type[_CountingLz4], monkeypatch: pytest.MonkeyPatch
) -> None:
    """lz4's ratio does not give a padded message away (256 MiB peaked at 848 MB): its record
    length does, in the first piece of output. The limit is lowered to keep the test small."""
    monkeypatch.setattr(logio, "MAX_MESSAGE_BYTES", 1 << 20)
    pad = 16 << 20
    data = b'{"window_id": 0' + b" " * pad + b"}"
    path = _one_message_log(tmp_path / "padded.mcap", data, "lz4")
    assert path.stat().st_size * logio.MAX_CHUNK_RATIO > pad  # within the ratio
    r = cli("info", str(path))
    assert r.exit_code == 1 and r.stderr.count("\n") == 1, r.stderr
    assert f"a message of {len(data)} bytes exceeds the limit of {1 << 20}" in r.stderr, r.stderr
    assert str(path) in r.stderr
    assert 0 < lz4_counter.produced <= 2 << 20, lz4_counter.produced


# --------------------------------------------------------------------------------------------
# 6. hostile numbers in imported tables
# --------------------------------------------------------------------------------------------
@pytest.fixture
def tables(log: Path, tmp_path: Path) -> Path:
    out = tmp_path / "tables"
    r = cli("export", str(log), "--format", "tables", "-o", str(out))
    assert r.exit_code == 0, r.stderr
    return out


def _set_cell(table: Path, column: str, value: str) -> None:
    lines = table.read_text().splitlines()
    j = lines[0].split(",").index(column)
    row = lines[1].split(",")
    row[j] = value
    lines[1] = ",".join(row)
    table.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize(
    ("column", "value", "want"),
    [
        ("dl_prs_id", "1e99999999", "must be in"),  # was a 10^8-digit integer: a hang
        ("sfn", "-1e99999999", "must be in"),
        ("t_ns", "1e99999999", "must be in 0..2^63-1 ns"),
        ("t_ns", "1e300", "must be in 0..2^63-1 ns"),
        ("toa_s", "1e400", "is out of range"),  # was inf, then silently missing
        ("snr_db", "-1e400", "is out of range"),
        ("toa_s", "1e-99999999", "is out of range"),
        ("dl_prs_id", "\u0661", "cannot read"),  # ARABIC-INDIC DIGIT ONE
        ("toa_s", "\uff11.5e-6", "cannot read"),  # FULLWIDTH DIGIT ONE
    ],
)
def test_hostile_numbers_are_one_line_errors(
    tables: Path, tmp_path: Path, column: str, value: str, want: str
) -> None:
    meas = tables / "measurements.csv"
    _set_cell(meas, column, value)
    out = tmp_path / "imported.mcap"
    r = cli("import", str(meas), "-d", str(tables / "deployment.csv"), "-o", str(out))
    assert r.exit_code == 1, (r.exit_code, r.stderr)
    err = r.stderr.strip()
    assert err.count("\n") == 0 and f"{meas}:" in err and column in err and want in err, err
    assert not out.exists()


#: a digit group separator: Python's int(), float() and Decimal() read ``1_000`` as 1000
UNDERSCORE_CELLS = ("1_000", "1__0", "_1", "1_", "1e1_0", "1.5_0")
MEASUREMENT_COLUMNS = (
    "t_ns", "dl_prs_id", "toa_s", "ref_dl_prs_id", "tq_value", "tq_resolution_m", "rsrp_dbm",
    "snr_db", "sfn", "slot",
)  # fmt: skip
DEPLOYMENT_COLUMNS = (
    "dl_prs_id", "lat_deg", "lon_deg", "h_m", "num_prb", "scs_hz", "periodicity_s",
    "carrier_frequency_hz", "rtd_offset_s", "rtd_quality_s", "pci", "tx_power_dbm",
    "noise_floor_dbm",
)  # fmt: skip


@pytest.mark.parametrize("value", UNDERSCORE_CELLS)
@pytest.mark.parametrize(
    ("table", "column"),
    [("measurements.csv", c) for c in MEASUREMENT_COLUMNS]
    + [("deployment.csv", c) for c in DEPLOYMENT_COLUMNS],
)
def test_underscores_are_not_numbers(
    tables: Path, tmp_path: Path, table: str, column: str, value: str
) -> None:
    """Only ASCII digits are numbers: ``1_000`` was imported as 1000 (D8)."""
    path = tables / table
    header = path.read_text().splitlines()[0].split(",")
    assert column in header, header  # the test follows the exported tables' columns
    _set_cell(path, column, value)
    out = tmp_path / "imported.mcap"
    meas, dep = tables / "measurements.csv", tables / "deployment.csv"
    r = cli("import", str(meas), "-d", str(dep), "-o", str(out))
    assert r.exit_code == 1, (r.exit_code, r.stderr)
    err = r.stderr.strip()
    assert err.count("\n") == 0 and f"{path}:2: column '{column}'" in err, err
    assert f"cannot read {value!r} as a" in err, err
    assert not out.exists()


@pytest.mark.parametrize(
    ("column", "value", "shown"),
    [
        ("dl_prs_id", "1e400", "'1e400'"),  # was the 401-digit integer
        ("sfn", "-1e400", "'-1e400'"),
        ("tq_value", "1" + "0" * 400, "'" + "1" + "0" * 35 + "..."),
        ("slot", "80", "'80'"),
    ],
)
def test_integer_range_errors_show_the_cell_as_written(
    tables: Path, tmp_path: Path, column: str, value: str, shown: str
) -> None:
    meas = tables / "measurements.csv"
    _set_cell(meas, column, value)
    out = tmp_path / "imported.mcap"
    r = cli("import", str(meas), "-d", str(tables / "deployment.csv"), "-o", str(out))
    assert r.exit_code == 1, (r.exit_code, r.stderr)
    err = r.stderr.strip()
    assert err.count("\n") == 0 and f"column '{column}': must be in " in err, err
    assert err.endswith(f", got {shown}") and len(err) < len(str(meas)) + 120, err
