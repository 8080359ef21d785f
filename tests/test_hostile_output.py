"""Hostile text and values reaching outputs (issue 19): formula injection in CSV/TSV, terminal
escapes from file text, runtime limits (nesting, overflow) on hostile data, write failures,
closed stdout, FIFO / process-substitution inputs and outputs.

Every hostile file is generated here (by rewriting a small simulated log with the plain ``mcap``
writer). See ``docs/reliability.md`` ("Hostile conditions").
"""

from __future__ import annotations

import csv
import io
import json
import os
import resource
import subprocess
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner
from mcap.reader import make_reader
from mcap.records import Channel, DataEnd
from mcap.stream_reader import StreamReader
from mcap.writer import Writer

from tdoa_cli.cli.main import main
from tdoa_cli.io.safetext import is_number_text, printable, spreadsheet_cell

ESC_CHAIN = '=HYPERLINK("x")\x1b]0;pwned\x07\x1b[2J'
ESC_LABEL = "@SUM(A1)\x1b[31m\r"
ESC_SCENARIO = "-2+3\x9b1m\u202e"
DEEP = "[" * 100_000 + "]" * 100_000


def cli(*args: str, stdin: bytes | None = None) -> Any:
    # no COLUMNS: a table to a non-terminal keeps every column (nothing folds or is left out)
    return CliRunner().invoke(main, list(args), input=stdin, env={"COLUMNS": None})


def tdoa(*args: str, **kw: Any) -> subprocess.CompletedProcess[bytes]:
    kw.setdefault("stdout", subprocess.PIPE)
    return subprocess.run([sys.executable, "-m", "tdoa_cli", *args], stderr=subprocess.PIPE, **kw)


def one_error_line(stderr: str, name: str) -> str:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert lines[0].startswith(f"tdoa: error: {name}"), stderr
    assert "internal error" not in lines[0] and "Traceback" not in stderr
    return lines[0]


def rewrite(
    src: Path,
    dst: Path,
    *,
    estimate: Callable[[dict[str, Any]], Any] | None = None,
    metadata: Callable[[str, dict[str, str]], dict[str, str]] | None = None,
    extra: Callable[[Writer], None] | None = None,
    chunk_size: int = 1024 * 1024,
) -> Path:
    """Copy ``src`` to ``dst`` through the plain mcap writer, changing each position estimate
    (``estimate(d)``: a dict, raw bytes, or None to drop it), each metadata record, and adding
    records at the end (``extra``)."""
    with open(src, "rb") as fi, open(dst, "wb") as fo:
        r = make_reader(fi)
        w = Writer(fo, chunk_size=chunk_size)
        w.start()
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
            if estimate is not None and c.topic.startswith("/tdoa/estimate"):
                new = estimate(json.loads(data))
                if new is None:
                    continue
                data = new if isinstance(new, bytes) else json.dumps(new).encode()
            w.add_message(chs[c.id], m.log_time, data, m.publish_time, m.sequence)
        for md in r.iter_metadata():
            d = dict(md.metadata)
            w.add_metadata(md.name, metadata(md.name, d) if metadata else d)
        if extra is not None:
            extra(w)
        w.finish()
    return dst


@pytest.fixture(scope="module")
def est_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("hostile_out") / "est.mcap"
    r = cli(
        *("simulate", "--windows", "6", "-k", "4", "--gnbs", "5", "--seed", "5"),
        *("-o", str(path)),
    )
    assert r.exit_code == 0, r.stderr
    r = cli("denoise", str(path), "--no-foxglove", "-f", "ages")
    assert r.exit_code == 0, r.stderr
    return path


@pytest.fixture(scope="module")
def esc_log(est_log: Path) -> Path:
    """Chain ids, labels and the scenario name carry formulas and terminal controls."""

    def est(d: dict[str, Any]) -> dict[str, Any]:
        if d["chain_id"] == "ages":
            d["chain_id"], d["chain"] = ESC_CHAIN, ESC_LABEL
        return d

    def meta(name: str, d: dict[str, str]) -> dict[str, str]:
        return {**d, "scenario": ESC_SCENARIO} if name == "tdoa.simulate" else d

    return rewrite(est_log, est_log.with_name("esc.mcap"), estimate=est, metadata=meta)


# --------------------------------------------------------------------------------------------
# the helpers
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("a\x1bb", "a\\x1bb"),
        ("\x07\x00\x7f", "\\x07\\x00\\x7f"),
        ("\x9b", "\\x9b"),
        ("x\u202ey", "x\\u202ey"),
        ("line\nbreak\r", "line\\x0abreak\\x0d"),
        ("plain text ü 😀", "plain text ü 😀"),
    ],
)
def test_printable_escapes_controls(text: str, expected: str) -> None:
    assert printable(text) == expected


def test_printable_keeps_newlines_when_asked() -> None:
    assert printable("a\nb\x1b", keep_newlines=True) == "a\nb\\x1b"


@pytest.mark.parametrize(
    ("cell", "expected"),
    [
        ("=1+2", "'=1+2"),
        ("+SUM(A1)", "'+SUM(A1)"),
        ("-cmd|' /C calc'!A0", "'-cmd|' /C calc'!A0"),
        ("@A1", "'@A1"),
        ("\tx", "\\x09x"),  # a control: escaped (no longer a formula start)
        ("-1.5", "-1.5"),  # numbers stay numbers
        ("+3e-2", "+3e-2"),
        ("-.5", "-.5"),
        ("-inf", "'-inf"),  # not a plain decimal number: text
        ("ages", "ages"),
        (1.5, 1.5),
        (-2, -2),
    ],
)
def test_spreadsheet_cell(cell: Any, expected: Any) -> None:
    assert spreadsheet_cell(cell) == expected


def test_is_number_text() -> None:
    assert is_number_text("12") and is_number_text("-1.5e3") and is_number_text("1.")
    assert not is_number_text("1e") and not is_number_text("--1") and not is_number_text("")


# --------------------------------------------------------------------------------------------
# 1. formula injection: export --format csv, report --format csv/tsv
# --------------------------------------------------------------------------------------------
def _text_cells(text: str, delimiter: str) -> list[str]:
    return [c for row in csv.reader(io.StringIO(text), delimiter=delimiter) for c in row]


def test_export_csv_neutralises_formulas(esc_log: Path) -> None:
    r = cli("export", str(esc_log))
    assert r.exit_code == 0, r.stderr
    rows = list(csv.DictReader(io.StringIO(r.stdout)))
    ids = {row["chain_id"] for row in rows}
    assert "'" + printable(ESC_CHAIN) in ids and "latest" in ids
    for row in rows:  # no cell a spreadsheet would run; numbers are plain numbers
        for v in row.values():
            assert not v.startswith(("=", "+", "@", "\t", "\r")) or is_number_text(v), v
            assert not v.startswith("-") or is_number_text(v), v
            assert "\x1b" not in v
    assert any(is_number_text(row["e_m"]) and row["e_m"].startswith("-") for row in rows)


@pytest.mark.parametrize(("fmt", "delim"), [("csv", ","), ("tsv", "\t")])
def test_report_csv_tsv_neutralise_formulas(esc_log: Path, fmt: str, delim: str) -> None:
    r = cli("report", str(esc_log), "--format", fmt, "--bootstrap", "20")
    assert r.exit_code == 0, r.stderr
    cells = _text_cells(r.stdout, delim)
    assert "'" + printable(ESC_CHAIN) in cells
    assert "'" + printable(ESC_LABEL) in cells
    assert "'" + printable(ESC_SCENARIO) in cells
    assert not any(c.startswith(("=", "@")) for c in cells)
    assert not any(ch in r.stdout for ch in "\x1b\x07\x9b\u202e")


def test_json_output_is_not_altered(esc_log: Path) -> None:
    r = cli("report", str(esc_log), "--format", "json", "--bootstrap", "20")
    assert r.exit_code == 0, r.stderr
    rows = json.loads(r.stdout)["rows"]
    assert ESC_CHAIN in {row["chain_id"] for row in rows}  # the exact id, JSON-escaped


# --------------------------------------------------------------------------------------------
# 2. terminal escapes: tables, info metadata, errors, notes
# --------------------------------------------------------------------------------------------
def test_report_table_escapes_controls(esc_log: Path) -> None:
    r = cli("report", str(esc_log), "--bootstrap", "20")
    assert r.exit_code == 0, r.stderr
    assert not any(ch in r.stdout for ch in "\x1b\x07\x9b\u202e\r")
    assert "\\x1b]0;pwned\\x07" in r.stdout  # shown, visibly
    assert "\\x9b1m" in r.stdout  # the scenario in the header line


def test_info_metadata_escapes_controls(esc_log: Path) -> None:
    r = cli("info", str(esc_log))
    assert r.exit_code == 0, r.stderr
    assert "\x1b" not in r.stdout and "\x9b" not in r.stdout
    assert printable(ESC_SCENARIO) in r.stdout


def test_error_line_escapes_controls(esc_log: Path) -> None:
    r = cli("export", str(esc_log), "--chain", "no\x1b[2Jsuch")
    assert r.exit_code != 0
    line = r.stderr.strip()
    assert "\n" not in line and "\x1b" not in line and "\x07" not in line
    assert "\\x1b" in line  # the available chains (one is hostile) are listed, escaped


def test_error_line_from_a_hostile_path_is_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "a\nb\x1b[31m.mcap"
    bad.write_bytes(b"not mcap")
    r = cli("info", str(bad))
    assert r.exit_code == 1
    assert len(r.stderr.splitlines()) == 1 and "\x1b" not in r.stderr


def test_say_escapes_controls(esc_log: Path, tmp_path: Path) -> None:
    r = cli("export", str(esc_log), "-o", str(tmp_path / "a\x1b[2J.csv"))
    assert r.exit_code == 0, r.stderr
    assert "\x1b" not in r.stderr and "a\\x1b[2J.csv" in r.stderr


# --------------------------------------------------------------------------------------------
# 3. hostile values: one line naming the file, never "internal error"
# --------------------------------------------------------------------------------------------
def _big_time(d: dict[str, Any]) -> dict[str, Any]:
    d["timestamp"]["sec"] = 10**30
    return d


def _inf_time(d: dict[str, Any]) -> bytes:
    d["timestamp"]["sec"] = 1700000000
    return json.dumps(d).replace('"sec": 1700000000', '"sec": 1e400').encode()


def _big_window(d: dict[str, Any]) -> dict[str, Any]:
    d["window_id"] = 10**30 + d["window_id"]
    return d


def _deep(d: dict[str, Any]) -> bytes:
    return json.dumps(d)[:-1].encode() + b', "x": ' + DEEP.encode() + b"}"


@pytest.mark.parametrize("edit", [_big_time, _inf_time, _big_window, _deep])
@pytest.mark.parametrize("command", ["export", "plot"])
def test_hostile_estimates_are_one_line_errors(
    est_log: Path, tmp_path: Path, edit: Callable[..., Any], command: str
) -> None:
    bad = rewrite(est_log, tmp_path / "bad.mcap", estimate=edit)
    out = tmp_path / ("o.png" if command == "plot" else "o.csv")
    r = cli(command, str(bad), "-o", str(out))
    assert r.exit_code == 1
    one_error_line(r.stderr, str(bad))
    assert not out.exists()


@pytest.mark.parametrize(
    ("edit", "want"),
    [
        (_big_time, "time 1e+39 ns is out of range (ns since 1970-01-01: -2^63..2^63-1"),
        (_inf_time, "time inf ns is out of range (ns since 1970-01-01: -2^63..2^63-1"),
        (_big_window, "window_id 1e+30 is out of range (a window's number: -2^63..2^63-1)"),
    ],
)
def test_out_of_range_estimates_are_the_same_error_in_report_export_and_plot(
    est_log: Path, tmp_path: Path, edit: Callable[..., Any], want: str
) -> None:
    """report never prints an estimate's time, but it refuses the record export and plot
    refuse (it exited 0 with no note for an infinite or 1e30 s time), with the same line."""
    bad = rewrite(est_log, tmp_path / "bad.mcap", estimate=edit)
    lines = []
    for args in (
        ("report", str(bad), "--bootstrap", "20"),
        ("report", str(bad), "--format", "csv", "--bootstrap", "20"),
        ("export", str(bad), "-o", str(tmp_path / "o.csv")),
        ("plot", str(bad), "-o", str(tmp_path / "o.png")),
    ):
        r = cli(*args)
        assert r.exit_code == 1, (args, r.exit_code, r.stderr)
        lines.append(one_error_line(r.stderr, str(bad)))
        assert r.stdout == "", args
    assert len(set(lines)) == 1, lines
    assert ": channel /tdoa/estimate/" in lines[0] and ", message " in lines[0], lines[0]
    assert want in lines[0], lines[0]
    assert not list(tmp_path.glob("o.*"))


def test_range_error_of_an_integer_beyond_float() -> None:
    """A JSON integer of hundreds of digits cannot be formatted as a float: still one line."""
    from tdoa_cli.io.schema import range_error

    assert range_error("time", 10**400) == (
        "time 1e+400 ns is out of range (ns since 1970-01-01: -2^63..2^63-1, "
        "the years 1677 to 2262)"
    )
    assert range_error("window_id", -(10**350)).startswith("window_id -1e+350 is out")  # type: ignore[union-attr]
    assert range_error("time", (1 << 63) - 1) is None and range_error("time", -(1 << 63)) is None
    assert range_error("time", 1 << 63) is not None and range_error("window_id", float("-inf"))


def test_deeply_nested_provenance_is_left_out_of_report(est_log: Path, tmp_path: Path) -> None:
    bad = rewrite(est_log, tmp_path / "deep.mcap", metadata=lambda n, d: {**d, "options": DEEP})
    r = cli("report", str(bad), "--format", "json", "--bootstrap", "20")
    assert r.exit_code == 0, r.stderr
    sim = json.loads(r.stdout)["header"]["files"][0]["simulate"]
    assert "options" not in sim and sim["seed"] == "5"
    r = cli("report", str(bad), "--bootstrap", "20")
    assert r.exit_code == 0, r.stderr


@pytest.mark.slow
def test_too_many_channels_for_the_output(est_log: Path, tmp_path: Path) -> None:
    with open(est_log, "rb") as fh:
        n_in = len(make_reader(fh).get_summary().channels)  # type: ignore[union-attr]

    def extra(w: Writer) -> None:  # the input is valid: 65535 channels in all
        sid = w.register_schema("junk", "jsonschema", b"{}")
        for i in range(65535 - n_in):  # channels without messages are kept too (copied)
            w.register_channel(f"/junk/{i}", "json", sid, {})

    big = rewrite(est_log, tmp_path / "many.mcap", extra=extra)
    out = tmp_path / "out.mcap"
    r = cli("denoise", str(big), "-f", "es", "--name", "z", "--no-foxglove", "-o", str(out))
    assert r.exit_code == 1
    line = one_error_line(r.stderr, str(out))
    assert "65535 channels" in line and "16-bit" in line
    assert not out.exists() and not list(tmp_path.glob(".tdoa-*"))


def test_a_channel_only_in_the_summary_is_kept(est_log: Path, tmp_path: Path) -> None:
    """The mcap writer puts a channel registered after the last message in the summary only
    (its chunk never gets a message): the annotated log keeps it, with its schema."""

    def late(w: Writer) -> None:
        w.register_channel("/late", "json", w.register_schema("late", "jsonschema", b"{}"), {})

    src = rewrite(est_log, tmp_path / "late.mcap", extra=late, chunk_size=1)
    where, section = [], "data"
    with open(src, "rb") as fh:  # the precondition: /late is in the summary section only
        for rec in StreamReader(fh).records:
            if isinstance(rec, DataEnd):
                section = "summary"
            elif isinstance(rec, Channel) and rec.topic == "/late":
                where.append(section)
    assert where == ["summary"]
    out = tmp_path / "out.mcap"
    r = cli("denoise", str(src), "-f", "es", "--name", "z", "--no-foxglove", "-o", str(out))
    assert r.exit_code == 0, r.stderr
    with open(out, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    (ch,) = [c for c in summary.channels.values() if c.topic == "/late"]
    assert summary.schemas[ch.schema_id].name == "late"


@pytest.mark.parametrize("batch", ["1000", "2"])
def test_summary_only_channels_of_tdoa_topics_change_nothing(
    tmp_path: Path, batch: str
) -> None:
    """Message-less channels on topics tdoa writes, in the summary only, neither suppress a
    chain nor double a topic, however many segments the pass has (they are merged into the
    output's channel of that topic; a summary-only /late is still kept)."""
    raw = tmp_path / "raw.mcap"
    r = cli(*("simulate", "--windows", "6", "-k", "4", "--gnbs", "5", "--seed", "5"), "-o", str(raw))
    assert r.exit_code == 0, r.stderr

    def late(w: Writer) -> None:
        sid = w.register_schema("tdoa.PositionEstimate", "jsonschema", b"{}")
        w.register_channel("/tdoa/estimate/z", "json", sid, {})
        w.register_channel("/tdoa/estimate/latest", "json", sid, {})
        tf = w.register_schema("foxglove.FrameTransform", "jsonschema", b"{}")
        w.register_channel("/tf", "json", tf, {})
        w.register_channel("/late", "json", w.register_schema("late", "jsonschema", b"{}"), {})

    src = rewrite(raw, tmp_path / "late.mcap", extra=late, chunk_size=1)
    out = tmp_path / "out.mcap"
    r = cli("denoise", str(src), "-f", "es", "--name", "z", "--batch-windows", batch, "-o", str(out))
    assert r.exit_code == 0, r.stderr
    assert "latest 6/6 solved, z 6/6 solved" in r.stderr
    with open(out, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    topics = [c.topic for c in summary.channels.values()]
    assert sorted(set(topics)) == sorted(topics)  # one channel per topic
    assert {"/late", "/tf", "/tdoa/estimate/latest", "/tdoa/estimate/z"} <= set(topics)


def test_runtime_limit_on_a_named_input_names_the_file(
    est_log: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The safety net: a RecursionError / OverflowError / MemoryError while a named file is
    read is that file's error; the same error elsewhere stays an internal error."""
    from tdoa_cli.analysis import info as info_mod

    real = info_mod.read_segments

    def boom(*a: Any, **kw: Any) -> Any:
        yield from real(*a, **kw)
        raise MemoryError

    monkeypatch.setattr(info_mod, "read_segments", boom)
    r = cli("info", str(est_log), "--scan")  # the default would answer from the summary
    assert r.exit_code == 1
    assert "more data than fits in memory" in one_error_line(r.stderr, str(est_log))

    def bug(*a: Any, **kw: Any) -> Any:
        raise OverflowError("a bug")

    monkeypatch.setattr(info_mod, "log_info", bug)
    r = cli("info", str(est_log))
    assert r.exit_code == 1 and "internal error (OverflowError: a bug)" in r.stderr


# -- import ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tables(est_log: Path) -> Path:
    folder = est_log.with_name("tabs")
    r = cli("export", str(est_log), "--format", "tables", "-o", str(folder))
    assert r.exit_code == 0, r.stderr
    return folder


def _import(tables: Path, meas: Path, out: Path) -> Any:
    return cli(
        *("import", str(meas), "-d", str(tables / "deployment.csv")),
        *("--origin", "49.4245,7.7526,290.0", "-o", str(out)),
    )


def _jsonl(tables: Path) -> list[str]:
    with open(tables / "measurements.csv") as fh:
        rows = list(csv.DictReader(fh))
    return [json.dumps({k: float(v) if v else None for k, v in r.items()}) for r in rows]


@pytest.mark.parametrize(
    ("kind", "ext", "bad_line", "expected"),
    [
        ("quoted", "csv", '1700000000000000000,"2\n3",1e-7,0,9,0.1,-105,13,0,0', "spans lines"),
        ("big-field", "csv", "1700000000000000000," + "1" * (200 << 10) + ",1e-7", "field limit"),
        ("t-1e30", "csv", "1e30,2,1e-7,0,9,0.1,-105,13,0,0", "t_ns"),
        ("deep", "jsonl", '{"t_ns": ' + DEEP + "}", "nested too deeply"),
        ("big-int", "jsonl", '{"t_ns": ' + "9" * 5000 + "}", "more than 4300 digits"),
        ("huge", "jsonl", '{"t_ns": "' + "x" * (300 << 10) + '"}', "t_ns"),
    ],
)
def test_hostile_import_tables_are_one_line_errors(
    tables: Path, tmp_path: Path, kind: str, ext: str, bad_line: str, expected: str
) -> None:
    lines = (
        (tables / "measurements.csv").read_text().splitlines()
        if ext == "csv"
        else ["", *_jsonl(tables)]
    )
    lines = [*lines[:3], bad_line, *lines[3:]]
    meas = tmp_path / f"m.{ext}"
    meas.write_text("\n".join(x for x in lines if x) + "\n")
    out = tmp_path / "o.mcap"
    r = _import(tables, meas, out)
    assert r.exit_code == 1
    line = one_error_line(r.stderr, f"{meas}:")
    assert expected in line and len(line) < 400
    assert not out.exists()


def test_tables_into_a_folder_that_cannot_be_made(
    est_log: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def refuse(self: Path, *a: Any, **kw: Any) -> None:
        raise PermissionError(13, "Permission denied", str(self))

    monkeypatch.setattr(Path, "mkdir", refuse)
    r = cli("export", str(est_log), "--format", "tables", "-o", str(tmp_path / "t"))
    assert r.exit_code == 1
    assert "cannot create the folder (Permission denied)" in one_error_line(r.stderr, str(tmp_path))


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_tables_into_a_read_only_folder(est_log: Path, tmp_path: Path) -> None:
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        r = cli("export", str(est_log), "--format", "tables", "-o", str(ro / "t"))
        assert r.exit_code == 1
        one_error_line(r.stderr, str(ro))
    finally:
        ro.chmod(0o700)


# -- write failures ----------------------------------------------------------------------------
@pytest.mark.parametrize(
    "args",
    [
        ("report", "{log}", "--bootstrap", "20"),
        ("report", "{log}", "--format", "csv", "--bootstrap", "20"),
        ("info", "{log}", "--format", "json"),
        ("export", "{log}"),
        ("denoise", "{log}", "-f", "es", "--name", "q", "--no-foxglove", "-o", "-"),
    ],
)
def test_disk_full_on_stdout_names_stdout(est_log: Path, args: tuple[str, ...]) -> None:
    with open("/dev/full", "wb") as full:
        p = tdoa(*(a.format(log=est_log) for a in args), stdout=full)
    assert p.returncode == 1
    assert one_error_line(p.stderr.decode(), "<stdout>: write failed") == (
        "tdoa: error: <stdout>: write failed (No space left on device)"
    )


@pytest.mark.parametrize(
    "args",
    [
        ("report", "{log}", "--bootstrap", "20"),
        ("export", "{log}"),
        ("denoise", "{log}", "-f", "es", "--name", "q", "--no-foxglove", "-o", "-"),
    ],
)
def test_closed_stdout_is_one_line(est_log: Path, args: tuple[str, ...]) -> None:
    p = subprocess.run(
        [sys.executable, "-m", "tdoa_cli", *(a.format(log=est_log) for a in args)],
        capture_output=False,
        stdout=None,
        stderr=subprocess.PIPE,
        preexec_fn=lambda: os.close(1),
    )
    assert p.returncode == 1
    assert "<stdout>: is closed" in one_error_line(p.stderr.decode(), "<stdout>")


def _limit_file_size(n_bytes: int) -> Callable[[], None]:
    return lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (n_bytes, n_bytes))


@pytest.mark.parametrize(
    ("args", "name"),
    [
        (("denoise", "{log}", "-f", "es", "--name", "q", "--no-foxglove", "-o", "{out}"), "o.mcap"),
        (("export", "{log}", "-o", "{out}"), "o.csv"),
    ],
)
def test_file_size_limit_during_a_pass(
    est_log: Path, tmp_path: Path, args: tuple[str, ...], name: str
) -> None:
    """``ulimit -f``: the write fails during the pass (EFBIG; Python ignores SIGXFSZ)."""
    out = tmp_path / name
    p = tdoa(*(a.format(log=est_log, out=out) for a in args), preexec_fn=_limit_file_size(2000))
    assert p.returncode == 1
    line = one_error_line(p.stderr.decode(), str(out))
    assert line.endswith("write failed (File too large)")
    assert not out.exists() and not list(tmp_path.glob(".tdoa-*"))


def test_mcap_to_stdout_failure_says_stdout(est_log: Path) -> None:
    with open("/dev/full", "wb") as full:
        p = tdoa("denoise", str(est_log), "-f", "es", "--name", "q", "-o", "-", stdout=full)
    assert "<stdin>" not in p.stderr.decode() and "<stdout>" in p.stderr.decode()


# --------------------------------------------------------------------------------------------
# 4. FIFO, /dev/stdin, <(cmd) inputs; -o >(cmd)
# --------------------------------------------------------------------------------------------
def _summary(stdout: bytes | str) -> dict[str, Any]:
    text = stdout.decode() if isinstance(stdout, bytes) else stdout
    return dict(json.loads(text.splitlines()[0]))


def test_fifo_input_is_read_as_a_stream(est_log: Path, tmp_path: Path) -> None:
    fifo = tmp_path / "in.mcap"
    os.mkfifo(fifo)
    writer = threading.Thread(target=lambda: fifo.write_bytes(est_log.read_bytes()))
    writer.start()
    r = cli("info", str(fifo), "--format", "jsonl")
    writer.join()
    assert r.exit_code == 0, r.stderr
    want = _summary(cli("info", str(est_log), "--format", "jsonl").stdout)
    got = _summary(r.stdout)
    assert got["windows"] == want["windows"] == 6 and got["sha256"] == want["sha256"]


def test_dev_stdin_pipe_and_process_substitution(est_log: Path) -> None:
    data = est_log.read_bytes()
    p = tdoa("info", "/dev/stdin", "--format", "jsonl", input=data)
    assert p.returncode == 0, p.stderr
    assert _summary(p.stdout)["windows"] == 6
    q = subprocess.run(
        [
            "bash",
            "-c",
            '"$0" -m tdoa_cli info <(cat "$1") --format jsonl',
            sys.executable,
            est_log,
        ],
        capture_output=True,
    )
    assert q.returncode == 0, q.stderr
    assert _summary(q.stdout)["sha256"] == _summary(p.stdout)["sha256"]


def test_in_place_denoise_of_a_pipe_is_refused(est_log: Path) -> None:
    p = tdoa("denoise", "/dev/stdin", "-f", "es", "--name", "z", input=est_log.read_bytes())
    assert p.returncode == 1
    assert "is a symbolic link" in one_error_line(p.stderr.decode(), "/dev/stdin")


def test_output_to_process_substitution(est_log: Path, tmp_path: Path) -> None:
    got = tmp_path / "got.csv"
    script = '"$0" -m tdoa_cli export "$1" -o >(cat > "$2"); rc=$?; wait $!; exit $rc'
    q = subprocess.run(["bash", "-c", script, sys.executable, est_log, got], capture_output=True)
    assert q.returncode == 0, q.stderr
    assert got.read_text() == cli("export", str(est_log)).stdout
    assert len(got.read_text().splitlines()) == 13
