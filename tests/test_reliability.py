"""Reliability: damaged files, foreign MCAPs, bad values, nothing lost.

Interruption (signals) and pipes are in ``tests/test_reliability_signals.py`` (a file of their
own, so that the two test workers share the load evenly).

The damage campaign itself is ``tools/damage_campaign.py``; a seeded, stratified subset of it runs
here. See ``docs/reliability.md`` for the cases and how each is handled.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click
import pytest
from click.testing import CliRunner
from mcap.records import Message
from mcap.stream_reader import StreamReader
from mcap.writer import IndexType, Writer

from tdoa_cli.cli.main import main
from tdoa_cli.io.codec.common import MISSING_SUFFIX, Where
from tdoa_cli.io.codec.truth import nested_truth
from tdoa_cli.io.codec.windows import nested_window
from tdoa_cli.io.logio import OutputLog, open_input

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("damage_campaign", ROOT / "tools/damage_campaign.py")
assert _spec is not None and _spec.loader is not None
dc = importlib.util.module_from_spec(_spec)
sys.modules["damage_campaign"] = dc
_spec.loader.exec_module(dc)

M, D, T = "/tdoa/measurements", "/tdoa/deployment", "/tdoa/truth"


def cli(*args: str) -> Any:
    return CliRunner().invoke(main, list(args))


def one_line_error(res: Any, path: Path, *parts: str) -> None:
    """Exit 1, exactly one stderr line ``tdoa: error: FILE: ...`` holding every part."""
    err = res.stderr.strip()
    assert res.exit_code == 1, (res.exit_code, res.stderr)
    assert res.exception is None or isinstance(res.exception, SystemExit), res.exception
    assert err.count("\n") == 0 and err.startswith(f"tdoa: error: {path}"), err
    assert "internal error" not in err and "Traceback" not in res.output
    for p in parts:
        assert p in err, (p, err)


# --------------------------------------------------------------------------------------------
# small real logs: the ``logs`` fixture (tests/conftest.py, shared with
# tests/test_reliability_signals.py)
# --------------------------------------------------------------------------------------------
def results(path: Path) -> dict[str, Any]:
    """info (JSON), report (CSV) and a denoise output's records, without the file's name/hash."""
    info = cli("info", str(path), "--format", "json", "--scan")  # decode every message
    assert info.exit_code == 0, info.stderr
    obj = json.loads(info.stdout)
    for key in ("file", "sha256"):
        obj["summary"].pop(key)
    rep = cli("report", str(path), "--format", "csv", "--bootstrap", "50")
    assert rep.exit_code == 0, rep.stderr
    rows = [line.split(",", 1)[1] for line in rep.stdout.splitlines()[1:]]
    out = path.with_suffix(".again.mcap")
    den = cli("denoise", str(path), "-f", "es", "--name", "again", "-o", str(out), "--force")
    assert den.exit_code == 0, den.stderr
    recs = dc.fingerprint(out.read_bytes(), drop_meta_keys=("input", "input_sha256", "command"))
    out.unlink()
    return {"info": obj, "report": rows, "denoise": recs}


# --------------------------------------------------------------------------------------------
# 1. the damage campaign, a seeded subset
# --------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_damage_campaign_seeded_subset(tmp_path: Path) -> None:
    res = dc.run_campaign(
        seed=7, quick=True, jobs=1, subprocesses=1, per_family=4, folder=tmp_path / "camp"
    )
    assert res.n_cases >= 100
    kinds = res.counts()
    assert kinds["clean-error"] > 0 and kinds["ok"] > 0
    assert {o.family for o in res.outcomes} >= {
        "truncate",
        "bitflip",
        "overwrite",
        "zero",
        "header",
        "footer",
        "summary",
        "record",
        "magic",
        "bomb",
        "values",
        "concurrency",
        "signals",
    }
    assert kinds["clean-stop"] > 0  # the signal family's run stopped as documented
    assert not res.failures, "\n".join(
        f"{o.kind}: {o.command} {o.case} [{o.region}] {o.detail}" for o in res.failures[:20]
    )


def test_campaign_classifier_catches_failures(tmp_path: Path) -> None:
    """The classifier itself: a traceback, two lines, a left-over file and a missing name fail."""
    src, out = tmp_path / "in" / "log.mcap", tmp_path / "out" / "out.dat"
    src.parent.mkdir()
    out.parent.mkdir()
    src.write_bytes(b"x")

    def kind(code: int, err: str, exc: BaseException | None = None) -> str:
        return str(dc.classify("b", b"x", "info", code, "", err, exc, src, out).kind)

    assert kind(1, f"tdoa: error: {src}: bad\n") == "clean-error"
    assert kind(1, "tdoa: error: something: bad\n") == "no-file-name"
    assert kind(1, f"tdoa: error: {src}: bad\nmore\n") == "stderr-lines"
    assert kind(1, "", ValueError("x")) == "traceback"
    assert kind(1, "tdoa: error: internal error (KeyError: 1)\n") == "internal-error"
    assert kind(2, f"tdoa: error: {src}: bad\n") == "exit-code"
    (out.parent / ".tdoa-x.mcap.part").write_bytes(b"")
    assert kind(1, f"tdoa: error: {src}: bad\n") == "partial-output"
    (out.parent / ".tdoa-x.mcap.part").unlink()
    src.write_bytes(b"changed")
    assert kind(1, f"tdoa: error: {src}: bad\n") == "input-modified"


def test_campaign_hostile_checks_catch_failures(logs: dict[str, Path], tmp_path: Path) -> None:
    """The new families' checks: an accepted bomb fails; formula and control cells are caught,
    plain numbers and neutralised text are not; every bomb recipe builds a small file."""
    src, out = tmp_path / "in" / "log.mcap", tmp_path / "out" / "out.dat"
    src.parent.mkdir()
    out.parent.mkdir()
    src.write_bytes(b"x")
    o = dc.classify("b", b"x", "info", 0, "{}", "", None, src, out, must_fail=True)
    assert o.kind == "undetected-damage"
    for cell in ("=1+2", "@SUM(A1)", "+cmd", "-2+3", "-inf", "x\x1by", "a\u202eb"):
        assert dc.bad_cells(f"a,b\n1,{cell}\n", ",") == [cell], cell
    for cell in ("-1.5", "+3e-2", "-.5", "'=1+2", "'-2+3", "ages", ""):
        assert dc.bad_cells(f"a,b\n1,{cell}\n", ",") == [], cell
    assert dc.bad_cells("a\t\tb\n", "\t") == []  # an empty cell, not a tab-led one
    dc.init_worker({}, {}, 60.0, str(tmp_path))
    case = tmp_path / "case"
    (case / "in").mkdir(parents=True)
    not_a_log = case / "in" / "log.mcap"
    not_a_log.write_bytes(b"x" * 100)
    assert dc._csv_outputs_checked(not_a_log, case)[0] == "clean-error"
    hostile = case / "in" / "hostile.mcap"
    dc.hostile_text_log(logs["toa-d"], hostile, "chain_id", '=HYPERLINK("x")')
    assert dc._csv_outputs_checked(hostile, case) == ("ok", "")  # neutralised by tdoa
    assert sorted(os.listdir(case / "none")) == []
    base = logs["toa"].read_bytes()
    for recipe in ("zstd-zeros-honest", "lz4-claims-3.25GB", "zstd-more-than-claimed"):
        data = dc.build_bomb(recipe, base)
        assert data.startswith(b"\x89MCAP0\r\n") and len(data) < len(base) + 50_000, recipe
    zeros = dc.build_bomb("lz4-zero-chunk-48MB", base)  # lz4 packs zeros ~255:1
    assert zeros.startswith(b"\x89MCAP0\r\n") and len(zeros) < 48_000_000 // 200


def test_campaign_values_refuse_cells_that_are_not_numbers(
    logs: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The ``values`` family puts ``1_000``-style cells into every column of the measurement
    table; each import must be refused (before the fix they were imported as 1000)."""
    monkeypatch.setattr(dc, "HOSTILE_CELLS", ())
    monkeypatch.setattr(dc, "HOSTILE_FIELDS", ())
    dc.init_worker({}, {}, 60.0, str(tmp_path))
    outs = dc.run_values(logs, tmp_path, seed=0, quick=False)
    columns = {o.case.split("=", 1)[0] for o in outs}
    assert {"table:t_ns", "table:toa_s", "table:sfn", "table:slot", "table:rsrp_dbm"} <= columns
    assert len(outs) == len(columns) * len(dc.NOT_NUMBER_CELLS)
    accepted = [(o.case, o.detail) for o in outs if o.kind != "clean-error"]
    assert accepted == []
    assert all("cannot read" in o.detail for o in outs), [o.detail for o in outs][:3]


def test_data_section_crc_catches_metadata_damage(logs: dict[str, Path], tmp_path: Path) -> None:
    """Our writer sets the data-section CRC: a flip in a metadata record (outside any chunk) is
    an error, not a silently changed provenance."""
    data = bytearray(logs["toa"].read_bytes())
    start, end, kind = next(r for r in dc.record_map(bytes(data)) if r[2] == "metadata")
    data[(start + end) // 2] ^= 0x04
    p = tmp_path / "meta-flip.mcap"
    p.write_bytes(bytes(data))
    one_line_error(cli("info", str(p)), p, "CRC mismatch")


def test_skipped_chunk_is_caught_by_statistics(logs: dict[str, Path], tmp_path: Path) -> None:
    """A chunk whose opcode became an unknown one is skipped by MCAP readers (as the spec says for
    unknown records); without a data CRC only the summary's statistics reveal the loss."""
    plain = tmp_path / "plain.mcap"
    dc.rewrite_plain(logs["toa"], plain, chunk_size=2000)
    data = bytearray(plain.read_bytes())
    start = [r[0] for r in dc.record_map(bytes(data)) if r[2] == "chunk"][-1]
    data[start] = 0x7F
    p = tmp_path / "chunk-gone.mcap"
    p.write_bytes(bytes(data))
    one_line_error(cli("info", str(p)), p, "the summary counts", "messages")


# --------------------------------------------------------------------------------------------
# 2. foreign but valid MCAP files
# --------------------------------------------------------------------------------------------
def _foreign(path: Path, *, schemaless: bool) -> Path:
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="other-tool")
        sid = 0 if schemaless else w.register_schema("x.Y", "jsonschema", b"{}")
        cid = w.register_channel("/other", "json", sid)
        for i in range(5):
            w.add_message(cid, i, b'{"a": 1}', i)
        w.finish()
    return path


@pytest.mark.parametrize("schemaless", [False, True])
def test_foreign_channels_are_not_a_tdoa_log(tmp_path: Path, schemaless: bool) -> None:
    p = _foreign(tmp_path / "f.mcap", schemaless=schemaless)
    for args in (["info", str(p)], ["report", str(p)], ["denoise", str(p), "-o", "x.mcap"]):
        one_line_error(cli(*args), p, "not a tdoa log", "/tdoa/measurements", "/other")
    assert not (tmp_path / "x.mcap").exists()


def test_empty_mcap_and_tdoa_topics_without_schema(tmp_path: Path, logs: dict[str, Path]) -> None:
    p = tmp_path / "empty.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        w.start()
        w.finish()
    one_line_error(cli("info", str(p)), p, "not a tdoa log", "no channels")
    # the tdoa topics, but schemaless: not recognised as tdoa messages
    q = tmp_path / "noschema.mcap"
    with open(logs["toa"], "rb") as f_in, open(q, "wb") as f_out:
        w = Writer(f_out)
        w.start()
        chans: dict[int, int] = {}
        reader = StreamReader(f_in)
        topics: dict[int, str] = {}
        for rec in reader.records:
            if type(rec).__name__ == "Channel":
                topics[rec.id] = rec.topic  # type: ignore[attr-defined]
            if isinstance(rec, Message):
                if rec.channel_id not in chans:
                    chans[rec.channel_id] = w.register_channel(topics[rec.channel_id], "json", 0)
                w.add_message(chans[rec.channel_id], rec.log_time, rec.data, rec.publish_time)
        w.finish()
    one_line_error(cli("info", str(q)), q, "not a tdoa log", "/tdoa/measurements")


VARIANTS: dict[str, dict[str, Any]] = {
    "unchunked": {"use_chunking": False},
    "no-summary": {
        "repeat_channels": False,
        "repeat_schemas": False,
        "use_statistics": False,
        "use_summary_offsets": False,
        "index_types": IndexType.NONE,
    },
    "summary-without-channels": {"repeat_channels": False, "repeat_schemas": False},
    "no-crcs": {"enable_crcs": False},
    "data-crc": {"enable_data_crcs": True},
    "lz4-small-chunks": {
        "compression": __import__("mcap.writer").writer.CompressionType.LZ4,
        "chunk_size": 500,
    },
    "uncompressed": {"compression": __import__("mcap.writer").writer.CompressionType.NONE},
}


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_tdoa_log_rewritten_by_other_writers_reads_identically(
    logs: dict[str, Path], tmp_path: Path, variant: str
) -> None:
    ref = results(logs["toa-d"])
    p = tmp_path / f"{variant}.mcap"
    dc.rewrite_plain(logs["toa-d"], p, **VARIANTS[variant])
    assert results(p) == ref


def test_no_summary_file_has_summary_start_zero(logs: dict[str, Path], tmp_path: Path) -> None:
    """The no-summary variant really has none (so the test above means what it says)."""
    p = tmp_path / "ns.mcap"
    dc.rewrite_plain(logs["toa-d"], p, **VARIANTS["no-summary"])
    kinds = [k for _, _, k in dc.record_map(p.read_bytes())]
    assert not [k for k in kinds if k.startswith("summary:")]
    assert "chunk-index" not in kinds and "message-index" not in kinds


# --------------------------------------------------------------------------------------------
# 3. schema-level bad values in otherwise valid logs
# --------------------------------------------------------------------------------------------
def rewrite(
    src: Path, dst: Path, topic: str, mutate: Callable[[Any], Any], which: tuple[int, ...] = (3,)
) -> Path:
    """Copy ``src`` with the messages number ``which`` (1-based) of ``topic`` changed.

    Like any tool that edits messages and copies metadata, it carries the ``tdoa.contents``
    record of ``src`` over unchanged: ``tdoa info`` without ``--scan`` would answer from it, so the
    tests below that look for what decoding finds run ``info --scan``.
    """
    n = 0
    with open_input(src) as log, OutputLog(dst, force=True) as out:
        for rec in log.records():
            if isinstance(rec, Message) and log.channels[rec.channel_id].topic == topic:
                n += 1
                if n in which:
                    m = legacy_form(topic, json.loads(rec.data))
                    new = mutate(m)
                    data = new if isinstance(new, bytes) else json.dumps(m).encode()
                    rec = dataclasses.replace(rec, data=data)
            out.copy_record(rec, log)
        out.commit()
    return dst


def legacy_form(topic: str, m: Any) -> Any:
    """A window or truth message in the nested [K][N]-with-null form of logs written before the
    flat Foxglove-compatible form (the decoder reads both): the mutations below are written for
    it. Other messages unchanged."""
    if topic == M and isinstance(m, dict):
        k, n = len(m["instance_t_ns"]), len(m["dl_prs_id"])
        m = nested_window(Where("t", topic, 0), m, k, n)
        return {key: v for key, v in m.items() if not key.endswith(MISSING_SUFFIX)}
    if topic == T and isinstance(m, dict):
        return {key: v for key, v in nested_truth(m).items() if not key.endswith(MISSING_SUFFIX)}
    return m


def _set(field: str, value: Any, i: int = 1, j: int = 2) -> Callable[[Any], None]:
    def f(m: Any) -> None:
        m[field][i][j] = value

    return f


def _upd(**kw: Any) -> Callable[[Any], None]:
    return lambda m: m.update(kw)


def _per_instance(field: str, value: Any) -> Callable[[Any], None]:
    return lambda m: m.__setitem__(field, [value] * len(m["instance_t_ns"]))


NAN, INF = float("nan"), float("inf")
#: (topic, mutation, expected): ("error", [words]) stops with a one-line error naming channel,
#: message and field; ("note", words) finishes with exit 3 and a one-line note
BAD_VALUES: dict[str, tuple[str, Callable[[Any], Any], tuple[str, str]]] = {
    "value_s NaN": (M, _set("value_s", NAN), ("note", "non-finite value_s")),
    "value_s +inf": (M, _set("value_s", INF), ("note", "non-finite value_s")),
    "value_s -inf": (M, _set("value_s", -INF), ("note", "non-finite value_s")),
    "value_s 1e300": (M, _set("value_s", 1e300), ("note", "|value_s| above")),
    "value_s true": (
        M,
        _set("value_s", True),
        ("error", "'value_s' holds a value that is not a number"),
    ),
    "value_s string": (
        M,
        _set("value_s", "1e-7"),
        ("error", "'value_s' holds a value that is not a number"),
    ),
    "value_s nested list": (
        M,
        _set("value_s", [1.0]),
        ("error", "'value_s' holds a value that is not a number"),
    ),
    "snr_db NaN": (M, _set("snr_db", NAN), ("note", "non-finite 'snr_db'")),
    "snr_db 1e4 (variance 0)": (M, _set("snr_db", 1e4), ("note", "'snr_db' out of range")),
    "snr_db -1e4 (variance inf)": (M, _set("snr_db", -1e4), ("note", "'snr_db' out of range")),
    "prs_rsrp_dbm inf": (M, _set("prs_rsrp_dbm", INF), ("note", "non-finite 'prs_rsrp_dbm'")),
    "timing quality 40": (
        M,
        _set("timing_quality_value", 40),
        ("note", "'timing_quality_value' out of range"),
    ),
    "timing quality -1": (
        M,
        _set("timing_quality_value", -1),
        ("note", "'timing_quality_value' out of range"),
    ),
    "timing quality 1.5": (
        M,
        _set("timing_quality_value", 1.5),
        ("note", "'timing_quality_value' out of range"),
    ),
    "timing resolution 0": (
        M,
        _set("timing_quality_resolution_m", 0),
        ("note", "'timing_quality_resolution_m' out of range"),
    ),
    "timing resolution -1": (
        M,
        _set("timing_quality_resolution_m", -1.0),
        ("note", "'timing_quality_resolution_m' out of range"),
    ),
    "row shorter than N": (
        M,
        lambda m: m["value_s"][1].pop(),
        ("error", "'value_s' rows must each have"),
    ),
    "fewer rows than K": (M, lambda m: m["value_s"].pop(), ("error", "'value_s' must have 4 rows")),
    "snr_db fewer rows than K": (
        M,
        lambda m: m["snr_db"].pop(),
        ("error", "'snr_db' must have 4 rows"),
    ),
    "K = 36 > 32": (
        M,
        lambda m: m.update(instance_t_ns=m["instance_t_ns"] * 9),
        ("error", "1..32 instances"),
    ),
    "K = 0": (M, _upd(instance_t_ns=[]), ("error", "1..32 instances")),
    "unknown gNB id": (
        M,
        lambda m: m["dl_prs_id"].__setitem__(2, 77),
        ("note", "gNB not in the deployment"),
    ),
    "gNB id 300": (
        M,
        lambda m: m["dl_prs_id"].__setitem__(2, 300),
        ("note", "gNB not in the deployment"),
    ),
    "gNB id twice": (
        M,
        lambda m: m["dl_prs_id"].__setitem__(2, m["dl_prs_id"][1]),
        ("note", "a dl_prs_id listed twice"),
    ),
    "unknown reference": (
        M,
        _upd(reference_dl_prs_id=99),
        ("note", "reference gNB not in the deployment"),
    ),
    "unknown kind": (M, _upd(kind="tdoa"), ("error", "field 'kind' must be one of")),
    "kind wrong type": (M, _upd(kind=3), ("error", "field 'kind' has the wrong type")),
    "window_id string": (M, _upd(window_id="3"), ("error", "field 'window_id' has the wrong type")),
    "window_id negative": (M, _upd(window_id=-5), ("note", "window_id out of range")),
    "window_id 2^70": (M, _upd(window_id=2**70), ("note", "window_id out of range")),
    "window_id duplicate": (M, _upd(window_id=0), ("note", "window_id used by an earlier window")),
    "instance time 2^70": (
        M,
        lambda m: m["instance_t_ns"].__setitem__(3, 2**70),
        ("note", "instance time out of range"),
    ),
    "instance time float": (
        M,
        lambda m: m["instance_t_ns"].__setitem__(3, 1.5e18),
        ("error", "'instance_t_ns' must hold non-negative integers"),
    ),
    "instance times out of order": (
        M,
        lambda m: m["instance_t_ns"].reverse(),
        ("note", "instance times out of order"),
    ),
    "timestamp wrong type": (
        M,
        _upd(timestamp="x"),
        ("error", "field 'timestamp' has the wrong type"),
    ),
    "value_s missing": (
        M,
        lambda m: m.pop("value_s"),
        ("error", "missing required field 'value_s'"),
    ),
    "value_s null": (M, _upd(value_s=None), ("error", "field 'value_s' has the wrong type")),
    "nr_sfn wrong length": (M, _upd(nr_sfn=[1]), ("note", "'nr_sfn' is not a list of 4")),
    "nr_sfn 5000": (
        M,
        _per_instance("nr_sfn", 5000),
        ("note", "'nr_sfn' not an integer in 0..1023"),
    ),
    "nr_slot string": (
        M,
        _per_instance("nr_slot", "x"),
        ("note", "'nr_slot' not an integer in 0..79"),
    ),
    "message not an object": (M, lambda m: b"[1, 2]", ("error", "message is not a JSON object")),
    "message not JSON": (M, lambda m: b"{nope", ("error", "not valid JSON")),
    "message not UTF-8": (M, lambda m: b"\xff\xfe", ("error", "not valid JSON")),
    "message empty": (M, lambda m: b"", ("error", "not valid JSON")),
    "message nested 100000 deep": (
        M,
        lambda m: b"[" * 100000 + b"]" * 100000,
        ("error", "nested too deeply"),
    ),
    "truth NaN": (
        T,
        lambda m: m["position_m"][0].__setitem__(0, NAN),
        ("note", "truth position_m"),
    ),
    "truth 1e300": (
        T,
        lambda m: m["position_m"][0].__setitem__(0, 1e300),
        ("note", "truth position_m"),
    ),
    "truth string": (
        T,
        lambda m: m["position_m"][0].__setitem__(0, "x"),
        ("note", "truth position_m"),
    ),
    "truth fewer rows": (T, lambda m: m["position_m"].pop(), ("note", "truth position_m")),
    "truth velocity string": (T, _upd(velocity_mps="x"), ("note", "truth velocity_mps")),
    "truth window_id string": (
        T,
        _upd(window_id="x"),
        ("error", "channel /tdoa/truth, message 3: field 'window_id'"),
    ),
    "deployment gNB NaN": (
        D,
        lambda m: m["gnbs"][0]["position_m"].__setitem__(0, NAN),
        ("error", "gnbs[0]: position_m must be 3 finite"),
    ),
    "deployment gNB 1e300": (
        D,
        lambda m: m["gnbs"][0]["position_m"].__setitem__(0, 1e300),
        ("error", "gnbs[0]: position_m must be 3 finite"),
    ),
    "deployment RTD 1e300": (
        D,
        lambda m: m["gnbs"][0].__setitem__("rtd_offset_s", 1e300),
        ("error", "gnbs[0]: rtd_offset_s must be within"),
    ),
    "deployment RTD quality < 0": (
        D,
        lambda m: m["gnbs"][0].__setitem__("rtd_quality_s", -1.0),
        ("error", "rtd_quality_s must be >= 0"),
    ),
    "deployment gNB id twice": (
        D,
        lambda m: m["gnbs"][1].__setitem__("dl_prs_id", m["gnbs"][0]["dl_prs_id"]),
        ("error", "lists a dl_prs_id twice"),
    ),
    "deployment gNB id 256": (
        D,
        lambda m: m["gnbs"][1].__setitem__("dl_prs_id", 256),
        ("error", "dl_prs_id must be in 0..255"),
    ),
    "deployment no gNBs": (D, _upd(gnbs=[]), ("error", "field 'gnbs' is empty")),
    "deployment num_prb 10^30": (
        D,
        lambda m: m["prs"].__setitem__("num_prb", 10**30),
        ("error", "num_prb must be in 1..275"),
    ),
    "deployment num_prb 0": (
        D,
        lambda m: m["prs"].__setitem__("num_prb", 0),
        ("error", "num_prb must be in 1..275"),
    ),
    "deployment periodicity NaN": (
        D,
        lambda m: m["prs"].__setitem__("periodicity_s", NAN),
        ("error", "'periodicity_s' must be a finite number"),
    ),
    "deployment tx power 1e5": (
        D,
        _upd(tx_power_dbm=1e5),
        ("error", "'tx_power_dbm' must be within"),
    ),
    "deployment gain string": (
        D,
        lambda m: m["ranging_model"].__setitem__("processing_gain_db", "x"),
        ("error", "ranging_model: field 'processing_gain_db'"),
    ),
    "deployment latitude 95": (
        D,
        lambda m: m["origin"].__setitem__("latitude_deg", 95.0),
        ("error", "latitude_deg must be in"),
    ),
}


def _bad(logs: dict[str, Path], tmp_path: Path, name: str) -> tuple[Path, str, str]:
    topic, mutate, (how, words) = BAD_VALUES[name]
    p = tmp_path / "bad.mcap"
    rewrite(logs["toa-d"], p, topic, mutate, which=(1,) if topic == D else (3,))
    return p, how, words


def _where(topic: str) -> str:
    return f"channel {topic}, message {1 if topic == D else 3}"


@pytest.mark.parametrize("name", sorted(BAD_VALUES))
def test_bad_value_denoise(logs: dict[str, Path], tmp_path: Path, name: str) -> None:
    p, how, words = _bad(logs, tmp_path, name)
    before = p.read_bytes()
    out = tmp_path / "out.mcap"
    r = cli("denoise", str(p), "-f", "es", "--name", "x", "-o", str(out))
    assert p.read_bytes() == before
    if how == "error":
        one_line_error(r, p, _where(BAD_VALUES[name][0]), words)
        assert not out.exists()
        return
    assert r.exit_code == 3, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 2 and "solved" in lines[0], r.stderr  # the summary, then the note
    assert lines[1].startswith("tdoa: ") and words in lines[1] and "exit code 3" in lines[1]
    assert results_ok(out)
    assert [f for f in os.listdir(tmp_path) if f.startswith(".tdoa-")] == []


def results_ok(out: Path) -> bool:
    r = cli("info", str(out), "--format", "json", "--scan")
    return r.exit_code == 3 and json.loads(r.stdout)["summary"]["windows"] > 0


def _note_kind(name: str) -> str:
    return (
        "skip"
        if "window" in _note_words(name)
        or _note_words(name)
        in (
            "a dl_prs_id listed twice",
            "reference gNB not in the deployment",
            "instance time out of range",
            "instance times out of order",
        )
        else "drop"
    )


def _note_words(name: str) -> str:
    return BAD_VALUES[name][2][1]


_NOTES = sorted(n for n, v in BAD_VALUES.items() if v[2][0] == "note")
_ERRORS = sorted(n for n, v in BAD_VALUES.items() if v[2][0] == "error")


@pytest.mark.parametrize("name", _ERRORS)
@pytest.mark.parametrize("command", ["info", "report"])
def test_bad_value_errors_of_info_and_report(
    logs: dict[str, Path], tmp_path: Path, name: str, command: str
) -> None:
    p, _, words = _bad(logs, tmp_path, name)
    args = ("--scan",) if command == "info" else ()
    one_line_error(cli(command, str(p), *args), p, _where(BAD_VALUES[name][0]), words)


@pytest.mark.parametrize("name", _NOTES)
def test_bad_value_note_is_shown_by_info_and_report(
    logs: dict[str, Path], tmp_path: Path, name: str
) -> None:
    """Counted and shown: in info's notes, and as one line on report's stderr."""
    p, _, words = _bad(logs, tmp_path, name)
    r = cli("info", str(p), "--format", "json", "--scan")
    assert r.exit_code == 3 and words in " ".join(json.loads(r.stdout)["notes"])
    r = cli("report", str(p), "--format", "csv")
    assert r.exit_code == 3 and r.stdout.startswith("file,")
    assert r.stderr.count("\n") == 1 and words in r.stderr, r.stderr


@pytest.mark.parametrize(
    "name",
    _NOTES,
)
def test_bad_value_note_info_exit_3(logs: dict[str, Path], tmp_path: Path, name: str) -> None:
    p, _, words = _bad(logs, tmp_path, name)
    r = cli("info", str(p), "--format", "json", "--scan")
    assert r.exit_code == 3 and r.stderr.count("\n") == 1 and words in r.stderr, r.stderr


@pytest.mark.parametrize(
    "name",
    _NOTES,
)
def test_bad_value_note_report_exit_3(logs: dict[str, Path], tmp_path: Path, name: str) -> None:
    p, _, _ = _bad(logs, tmp_path, name)
    assert cli("report", str(p), "--format", "csv").exit_code == 3


def test_report_counts_malformed_estimates(logs: dict[str, Path], tmp_path: Path) -> None:
    """A PositionEstimate that is not JSON / has a wrong type is skipped by report.py silently."""
    p = rewrite(logs["toa-d"], tmp_path / "est.mcap", "/tdoa/estimate/ages", lambda m: b"{")
    r = cli("report", str(p), "--format", "csv")
    assert r.exit_code == 3  # one window fewer for the chain, counted (see next test)
    rows = {line.split(",")[2]: line.split(",") for line in r.stdout.splitlines()[1:]}
    assert rows["ages"][4] == "11" and rows["latest"][4] == "12"


def test_report_malformed_estimate_gives_a_note(logs: dict[str, Path], tmp_path: Path) -> None:
    p = rewrite(logs["toa-d"], tmp_path / "est.mcap", "/tdoa/estimate/ages", lambda m: b"{")
    r = cli("report", str(p), "--format", "csv")
    assert r.exit_code == 3 and "/tdoa/estimate/ages" in r.stderr


def test_report_deeply_nested_estimate(logs: dict[str, Path], tmp_path: Path) -> None:
    p = rewrite(
        logs["toa-d"], tmp_path / "est.mcap", "/tdoa/estimate/ages", lambda m: b"[" * 100000
    )
    r = cli("report", str(p))
    assert "internal error" not in r.stderr


def _retime(src: Path, dst: Path, fn: Callable[[Message, str], int | None]) -> Path:
    with open_input(src) as log, OutputLog(dst, force=True) as out:
        for rec in log.records():
            if isinstance(rec, Message):
                t = fn(rec, log.channels[rec.channel_id].topic)
                if t is not None:
                    rec = dataclasses.replace(rec, log_time=t, publish_time=t)
            out.copy_record(rec, log)
        out.commit()
    return dst


@pytest.mark.parametrize("order", ["equal", "reversed", "deployment-last"])
def test_message_times_equal_or_out_of_order(
    logs: dict[str, Path], tmp_path: Path, order: str
) -> None:
    """log_time is not used for the science (instance_t_ns is): windows decode and solve the same,
    and denoise keeps every input message."""
    t_end = 1_900_000_000_000_000_000
    fns: dict[str, Callable[[Message, str], int | None]] = {
        "equal": lambda r, t: 1_700_000_000_000_000_000,
        "reversed": lambda r, t: t_end - r.log_time,
        "deployment-last": lambda r, t: t_end if t == D else None,
    }
    p = _retime(logs["toa"], tmp_path / f"{order}.mcap", fns[order])
    out = tmp_path / "out.mcap"
    r = cli("denoise", str(p), "-o", str(out))
    assert r.exit_code == 0, r.stderr
    a = json.loads(cli("report", str(out), "--format", "json").stdout)["rows"]
    ref_out = tmp_path / "ref.mcap"
    assert cli("denoise", str(logs["toa"]), "-o", str(ref_out)).exit_code == 0
    b = json.loads(cli("report", str(ref_out), "--format", "json").stdout)["rows"]
    key = ["chain_id", "windows", "solved", "err_3d_m_mean"]
    assert [[x[k] for k in key] for x in a] == [[x[k] for k in key] for x in b]
    assert_all_input_records_kept(p, out)


# --------------------------------------------------------------------------------------------
# 7. nothing lost
# --------------------------------------------------------------------------------------------
def records_of(path: Path) -> dict[str, Any]:
    """Every data-section record, with channel and schema contents instead of ids."""
    msgs, meta, att = dc.fingerprint(path.read_bytes())
    return {"messages": msgs, "metadata": meta, "attachments": att}


def assert_all_input_records_kept(src: Path, out: Path) -> None:
    a, b = records_of(src), records_of(out)
    # every input message, in the same order per channel, unchanged (ids may be renumbered)
    per_channel: dict[Any, list[Any]] = {}
    for m in b["messages"]:
        per_channel.setdefault(repr(m[0]), []).append(m[1:])
    for ch in {repr(m[0]) for m in a["messages"]}:
        want = [m[1:] for m in a["messages"] if repr(m[0]) == ch]
        assert per_channel.get(ch) == want, f"channel {ch[:80]} changed"
    for rec in a["metadata"]:
        assert rec in b["metadata"]
    assert a["attachments"] == b["attachments"]


def _with_foreign_records(src: Path, dst: Path) -> Path:
    """``src`` plus channels, schemaless messages, metadata and attachments of other tools."""
    with open_input(src) as log, OutputLog(dst, force=True) as out:
        w = out._writer
        sid = w.register_schema("other.Pose", "jsonschema", b'{"type": "object"}')
        c1 = w.register_channel("/other/pose", "json", sid, {"frame": "map"})
        c2 = w.register_channel("/other/raw", "application/octet-stream", 0)
        out.metadata("other.calibration", {"gain": "1.5", "note": "ünïcode"})
        out.attachment("calib.bin", "application/octet-stream", bytes(range(256)), 5)
        n = 0
        for rec in log.records():
            out.copy_record(rec, log)
            if isinstance(rec, Message):
                n += 1
                w.add_message(c1, rec.log_time, json.dumps({"n": n}).encode(), rec.log_time, n)
                w.add_message(c2, rec.log_time + 1, bytes([n % 256]) * 3, 7, n)
        out.metadata("other.trailer", {"k": "v"})
        out.attachment("notes.txt", "text/plain", b"hello", 9)
        out.commit()
    return dst


def test_denoise_keeps_every_input_record(logs: dict[str, Path], tmp_path: Path) -> None:
    src = _with_foreign_records(logs["toa-d"], tmp_path / "mixed.mcap")
    out = tmp_path / "out.mcap"
    r = cli("denoise", str(src), "-f", "es", "--name", "es", "-o", str(out))
    assert r.exit_code == 0, r.stderr
    assert_all_input_records_kept(src, out)
    b = records_of(out)
    assert {m[0][0] for m in b["messages"]} >= {"/tdoa/estimate/es", "/tdoa/estimate/ages"}
    assert any(name == "tdoa.denoise" for name, _ in b["metadata"])


def test_denoise_in_place_and_through_pipes_keeps_every_record(
    logs: dict[str, Path], tmp_path: Path
) -> None:
    src = _with_foreign_records(logs["rstd"], tmp_path / "mixed.mcap")
    copy = tmp_path / "inplace.mcap"
    copy.write_bytes(src.read_bytes())
    assert cli("denoise", str(copy), "-f", "es", "--name", "es").exit_code == 0
    assert_all_input_records_kept(src, copy)
    p = subprocess.run(
        [sys.executable, "-m", "tdoa_cli", "denoise", "-", "-o", "-"],
        input=src.read_bytes(),
        capture_output=True,
        check=False,
    )
    assert p.returncode == 0, p.stderr
    piped = tmp_path / "piped.mcap"
    piped.write_bytes(p.stdout)
    assert_all_input_records_kept(src, piped)


def test_import_has_no_mcap_input() -> None:
    """`import` writes MCAP from tables (there is no input record to keep); it is covered by its
    own tests. If another command that writes MCAP appears, this list must grow."""
    writers = {"simulate", "denoise", "import"}
    ctx = click.Context(main)
    # every command: ``main.commands`` holds only those loaded so far in this process (lazily)
    for name in main.list_commands(ctx):
        cmd = main.get_command(ctx, name)
        assert cmd is not None, name
        params = {p.name for p in cmd.params}
        if "output" in params and name not in writers | {"report", "export", "evaluate", "plot"}:
            pytest.fail(f"new command {name!r} may write MCAP: add it to the nothing-lost tests")
