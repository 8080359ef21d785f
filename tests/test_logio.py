"""The log format and safe I/O: round trips, copy-through, schema conformance, bad input."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from click.testing import CliRunner
from conftest import toy_batch, toy_deployment
from mcap.reader import make_reader
from mcap.writer import Writer

from tdoa_cli.cli.main import main
from tdoa_cli.errors import LogFormatError, OutputError
from tdoa_cli.io.codec import WindowAssembler, windows_to_msgs
from tdoa_cli.io.logio import OutputLog, open_input
from tdoa_cli.io.schema import TDOA_SCHEMAS, schema_bytes, schema_dict
from tdoa_cli.io.stream import read_segments
from tdoa_cli.io.writelog import write_log


def write_toy(path: Path, *, kind: str = "toa", b: int = 20, k: int = 5, **kw: object) -> Path:
    dep = toy_deployment()
    batch = toy_batch(dep, b, k, kind=kind, sigma_m=0.5)
    with OutputLog(path, **kw) as out:  # type: ignore[arg-type]
        write_log(out, dep, [batch], metadata={"tdoa.test": {"seed": "2"}})
        out.commit()
    return path


def all_records(path: Path) -> dict[str, list[tuple[object, ...]]]:
    """Every record of a file, comparable across files (ids may be renumbered)."""
    with open(path, "rb") as f:
        r = make_reader(f)
        msgs = [
            (
                ch.topic,
                sch.name if sch else "",
                ch.message_encoding,
                dict(ch.metadata),
                m.log_time,
                m.publish_time,
                m.sequence,
                m.data,
            )
            for sch, ch, m in r.iter_messages(log_time_order=False)
        ]
        meta = [(m.name, dict(m.metadata)) for m in r.iter_metadata()]
        att = [
            (a.name, a.media_type, a.log_time, a.create_time, a.data) for a in r.iter_attachments()
        ]
        summ = r.get_summary()
        assert summ is not None
        schemas = sorted((s.name, s.encoding, s.data) for s in summ.schemas.values())
    return {"messages": msgs, "metadata": meta, "attachments": att, "schemas": schemas}


def test_round_trip_field_for_field(tmp_path: Path) -> None:
    dep = toy_deployment()
    for kind in ("toa", "rstd"):
        batch = toy_batch(dep, 7, 4, kind=kind, sigma_m=0.3)
        batch.valid[2, 1, 3] = False
        batch.value_s[2, 1, 3] = np.nan
        p = tmp_path / f"{kind}.mcap"
        with OutputLog(p) as out:
            write_log(out, dep, [batch])
            out.commit()
        with open_input(p) as log:
            segs = list(read_segments(log))
        got = [b for s in segs for b in s.batches]
        assert len(got) == 1
        g = got[0]
        assert g.kind == kind
        np.testing.assert_array_equal(g.window_id, batch.window_id)
        np.testing.assert_array_equal(g.t_ns, batch.t_ns)
        np.testing.assert_array_equal(g.valid, batch.valid)
        np.testing.assert_array_equal(g.value_s[g.valid], batch.value_s[batch.valid])
        np.testing.assert_array_equal(g.snr_db, batch.snr_db)
        np.testing.assert_array_equal(g.tq_value, batch.tq_value)
        np.testing.assert_array_equal(g.ref, batch.ref)
        assert g.truth_pos_m is not None and batch.truth_pos_m is not None
        np.testing.assert_array_equal(g.truth_pos_m, batch.truth_pos_m)
        d2 = segs[-1].deployment
        assert d2 is not None
        np.testing.assert_array_equal(d2.positions_m, dep.positions_m)
        np.testing.assert_array_equal(d2.gnb_ids, dep.gnb_ids)
        assert dep.rtd_offset_s is not None and d2.rtd_offset_s is not None
        np.testing.assert_array_equal(d2.rtd_offset_s, dep.rtd_offset_s)
        assert d2.origin == dep.origin and d2.prs == dep.prs


def test_messages_validate_against_schema_files(tmp_path: Path) -> None:
    p = write_toy(tmp_path / "a.mcap", kind="rstd")
    seen = set()
    with open(p, "rb") as f:
        for sch, _ch, m in make_reader(f).iter_messages():
            assert sch is not None
            assert sch.encoding == "jsonschema"
            assert sch.data == schema_bytes(sch.name)  # registered verbatim from schemas/
            jsonschema.Draft202012Validator(json.loads(sch.data)).validate(json.loads(m.data))
            seen.add(sch.name)
    assert {"tdoa.Deployment", "tdoa.MeasurementWindow", "tdoa.GroundTruth"} <= seen


def test_schema_files_are_valid_and_documented() -> None:
    for name in TDOA_SCHEMAS:
        s = schema_dict(name)
        jsonschema.Draft202012Validator.check_schema(s)
        assert s["title"] == name and s["description"]
        for field, spec in s["properties"].items():
            assert spec.get("description") or field in {
                "timestamp",
                "window_id",
                "frame_id",
                "iterations",
                "residual_rms_m",
                "chain_id",
                "err_e_m",
                "err_n_m",
                "err_u_m",
                "err_3d_m",
                "err_h_m",
                "err_v_m",
            }, field


def test_pipe_round_trip_through_info(tmp_path: Path) -> None:
    p = write_toy(tmp_path / "a.mcap")
    data = p.read_bytes()
    r = subprocess.run(
        [sys.executable, "-m", "tdoa_cli", "info", "-", "--format", "json"],
        input=data,
        capture_output=True,
        check=False,
    )
    assert r.returncode == 0, r.stderr
    obj = json.loads(r.stdout)
    assert obj["summary"]["windows"] == 20
    assert obj["summary"]["gnbs"] == 6
    assert obj["summary"]["instances_per_window_k"] == "5"
    assert obj["summary"]["ground_truth"] is True


def test_writer_to_a_pipe(tmp_path: Path) -> None:
    code = (
        "import sys; sys.path.insert(0, %r)\n"
        "from conftest import toy_batch, toy_deployment\n"
        "from tdoa_cli.io.logio import OutputLog\n"
        "from tdoa_cli.io.writelog import write_log\n"
        "dep = toy_deployment()\n"
        "with OutputLog('-') as out:\n"
        "    write_log(out, dep, [toy_batch(dep, 9, 3)])\n"
        "    out.commit()\n"
    ) % str(Path(__file__).parent)
    p1 = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE)
    p2 = subprocess.run(
        [sys.executable, "-m", "tdoa_cli", "info", "-", "--format", "json"],
        stdin=p1.stdout,
        capture_output=True,
        check=False,
    )
    assert p1.stdout is not None
    p1.stdout.close()
    assert p1.wait() == 0
    assert p2.returncode == 0, p2.stderr
    assert json.loads(p2.stdout)["summary"]["windows"] == 9


def make_foreign(path: Path, *, with_tdoa: Path | None = None) -> Path:
    """An MCAP of 'another tool': other channels, schemaless messages, metadata, attachments."""
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="other-tool 1.0")
        sid = w.register_schema("other.Thing", "jsonschema", b'{"type":"object"}')
        c1 = w.register_channel("/other/thing", "json", sid, {"k": "v"})
        c2 = w.register_channel("/raw/bytes", "application/octet-stream", 0)
        w.add_metadata("other.meta", {"x": "1", "y": "two"})
        w.add_attachment(
            create_time=5,
            log_time=6,
            name="calib.bin",
            media_type="application/octet-stream",
            data=b"\x00\x01\x02",
        )
        for i in range(30):
            w.add_message(
                c1,
                log_time=1_000_000_000_000 + i * 10_000_000,
                data=json.dumps({"i": i}).encode(),
                publish_time=i,
                sequence=i,
            )
            w.add_message(
                c2,
                log_time=1_000_000_000_000 + i * 10_000_000,
                data=bytes([i]) * 7,
                publish_time=i,
                sequence=i,
            )
        w.finish()
    return path


def test_copy_through_keeps_every_record(tmp_path: Path) -> None:
    src = make_foreign(tmp_path / "foreign.mcap")
    dst = tmp_path / "copy.mcap"
    with open_input(src) as log, OutputLog(dst) as out:
        for rec in log.records():
            out.copy_record(rec, log)
        out.commit()
    a, b = all_records(src), all_records(dst)
    assert a == b
    assert len(a["messages"]) == 60 and a["metadata"] and a["attachments"]


def test_foreign_mcap_is_not_a_tdoa_log(tmp_path: Path) -> None:
    src = make_foreign(tmp_path / "foreign.mcap")
    r = CliRunner().invoke(main, ["info", str(src)])
    assert r.exit_code == 1
    err = r.stderr.strip()
    assert "not a tdoa log" in err and "/tdoa/measurements" in err and "/other/thing" in err
    assert "\n" not in err and "Traceback" not in r.output


def _damaged_cases(tmp_path: Path) -> dict[str, Path]:
    good = write_toy(tmp_path / "good.mcap", b=60)
    data = good.read_bytes()
    cases: dict[str, Path] = {}

    def put(name: str, content: bytes) -> None:
        p = tmp_path / f"{name}.mcap"
        p.write_bytes(content)
        cases[name] = p

    put("empty", b"")
    put("random", np.random.default_rng(3).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    for cut in (5, 9, 100, len(data) // 3, len(data) // 2, len(data) - 30, len(data) - 1):
        put(f"cut{cut}", data[:cut])
    # flip a bit inside the first chunk's compressed records
    flipped = bytearray(data)
    flipped[len(data) // 4] ^= 0x10
    put("bitflip", bytes(flipped))
    return cases


def test_bad_inputs_give_one_line_errors(tmp_path: Path) -> None:
    for name, p in _damaged_cases(tmp_path).items():
        r = CliRunner().invoke(main, ["info", str(p)])
        err = r.stderr.strip()
        assert r.exit_code == 1, (name, r.output)
        assert err.count("\n") == 0 and err.startswith("tdoa: error: "), (name, err)
        assert str(p) in err, (name, err)
        assert "Traceback" not in r.output


def test_message_missing_field_names_channel_message_and_field(tmp_path: Path) -> None:
    dep = toy_deployment()
    batch = toy_batch(dep, 3, 2)
    msgs = windows_to_msgs(batch, dep)
    del msgs[1]["instance_t_ns"]
    asm = WindowAssembler(dep, "f.mcap", "/tdoa/measurements")
    asm.add_window(msgs[0], 1)
    with pytest.raises(
        LogFormatError,
        match=r"f.mcap: channel /tdoa/measurements, message 2: missing required field 'instance_t_ns'",
    ):
        asm.add_window(msgs[1], 2)


def test_output_folder_missing_and_existing_file(tmp_path: Path) -> None:
    with pytest.raises(OutputError, match="does not exist"):
        OutputLog(tmp_path / "nope" / "x.mcap")
    p = write_toy(tmp_path / "a.mcap")
    with pytest.raises(OutputError, match="--force"):
        OutputLog(p)
    before = p.read_bytes()
    with OutputLog(p, force=True) as out:  # a failure before commit leaves the old file
        out.metadata("x", {"a": "b"})
    assert p.read_bytes() == before
    assert not [f for f in os.listdir(tmp_path) if f.startswith(".tdoa-")]


def test_help_describes_every_option() -> None:
    for args in (["--help"], ["info", "--help"]):
        r = CliRunner().invoke(main, args)
        assert r.exit_code == 0
        assert "--format" in r.output or "--quiet" in r.output
    r = CliRunner().invoke(main, ["--version"])
    assert r.exit_code == 0 and "tdoa" in r.output


def test_version_is_the_installed_distributions() -> None:
    """The package's one version literal is what pip installed and what ``--version`` prints."""
    from importlib.metadata import version

    import tdoa_cli

    assert version("tdoa-cli") == tdoa_cli.__version__
    r = CliRunner().invoke(main, ["--version"])
    assert r.exit_code == 0 and tdoa_cli.__version__ in r.output


def _read_all(path: str) -> None:
    with open_input(path) as log:
        for _ in log.records():
            pass


@pytest.mark.parametrize("data", [b"hello world, not an MCAP log\n", b"PK\x03\x04" + bytes(60)])
def test_not_mcap_says_no_magic(tmp_path: Path, data: bytes) -> None:
    p = tmp_path / "x.mcap"
    p.write_bytes(data)
    with pytest.raises(LogFormatError, match=r"x.mcap: not an MCAP file \(no MCAP magic"):
        _read_all(str(p))


@pytest.mark.parametrize("cut_fraction", [0.0001, 0.3, 0.999])
def test_truncated_says_where_the_data_ends(tmp_path: Path, cut_fraction: float) -> None:
    full = write_toy(tmp_path / "full.mcap", b=40).read_bytes()
    n = max(3, int(len(full) * cut_fraction))
    p = tmp_path / "cut.mcap"
    p.write_bytes(full[:n])
    with pytest.raises(LogFormatError, match=rf"cut.mcap: truncated at byte {n} "):
        _read_all(str(p))
    r = subprocess.run(
        [sys.executable, "-m", "tdoa_cli", "info", "-"], input=full[:n], capture_output=True
    )
    assert r.returncode == 1
    assert f"<stdin>: truncated at byte {n} " in r.stderr.decode()


@pytest.mark.parametrize("in_place", [True, False])
def test_denoise_keeps_header_profile_and_library(tmp_path: Path, in_place: bool) -> None:
    from tdoa_cli.io.logio import LIBRARY

    tdoa_log = write_toy(tmp_path / "t.mcap", b=10)
    foreign = tmp_path / "f.mcap"
    # the same records under a foreign Header (profile and library)
    with open_input(str(tdoa_log)) as src, open(foreign, "wb") as f:
        w = Writer(f)
        w.start(profile="ros1", library="other-recorder 2.1")
        ch: dict[int, int] = {}
        sc: dict[int, int] = {}
        for rec in src.records():
            if type(rec).__name__ == "Schema":
                sc[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
            elif type(rec).__name__ == "Channel":
                ch[rec.id] = w.register_channel(
                    rec.topic, rec.message_encoding, sc[rec.schema_id], rec.metadata
                )
            elif type(rec).__name__ == "Message":
                w.add_message(ch[rec.channel_id], rec.log_time, rec.data, rec.publish_time)
        w.finish()
    out = foreign if in_place else tmp_path / "o.mcap"
    args = ["denoise", str(foreign)] + ([] if in_place else ["-o", str(out)])
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 0, r.stderr
    with open(out, "rb") as f:
        head = make_reader(f).get_header()
    assert head.profile == "ros1"
    assert head.library == f"{LIBRARY}; other-recorder 2.1"
    # a second run does not grow the library string; a tdoa log keeps tdoa's alone
    again = tmp_path / "again.mcap"
    assert (
        CliRunner()
        .invoke(main, ["denoise", str(out), "--name", "second", "-o", str(again)])
        .exit_code
        == 0
    )
    with open(again, "rb") as f:
        assert make_reader(f).get_header().library == f"{LIBRARY}; other-recorder 2.1"
    plain = tmp_path / "plain.mcap"
    assert CliRunner().invoke(main, ["denoise", str(tdoa_log), "-o", str(plain)]).exit_code == 0
    with open(plain, "rb") as f:
        head = make_reader(f).get_header()
    assert (head.profile, head.library) == ("", LIBRARY)


def _schema_records(path: Path) -> list[tuple[str, str, bytes]]:
    """The Schema records of the data section (the summary repeats them)."""
    from mcap.records import DataEnd, Schema
    from mcap.stream_reader import StreamReader

    out = []
    with open(path, "rb") as f:
        for rec in StreamReader(f).records:
            if isinstance(rec, DataEnd):
                break
            if isinstance(rec, Schema):
                out.append((rec.name, rec.encoding, bytes(rec.data)))
    return out


def test_chained_denoise_writes_each_schema_once(tmp_path: Path) -> None:
    raw, one, two = tmp_path / "raw.mcap", tmp_path / "one.mcap", tmp_path / "two.mcap"
    r = CliRunner().invoke(main, ["simulate", "--windows", "15", "--seed", "2", "-o", str(raw)])
    assert r.exit_code == 0, r.stderr
    for src, dst, filt in ((raw, one, "ages"), (one, two, "median")):
        r = CliRunner().invoke(
            main, ["denoise", str(src), "-f", filt, "--name", filt, "-o", str(dst)]
        )
        assert r.exit_code == 0, r.stderr
    schemas = _schema_records(two)
    assert len(schemas) == len(set(schemas))
    names = [n for n, _, _ in schemas]
    assert {"tdoa.PositionEstimate", "tdoa.MeasurementWindow", "foxglove.PoseInFrame"} <= set(names)
    # every schema of the chain's input is there, and nothing else but the same set
    assert set(_schema_records(one)) == set(schemas)


def test_identical_input_schemas_are_merged(tmp_path: Path) -> None:
    src = tmp_path / "dup.mcap"
    with open(src, "wb") as f:
        w = Writer(f)
        w.start()
        a = w.register_schema("x.Y", "jsonschema", b"{}")
        b = w.register_schema("x.Y", "jsonschema", b"{}")
        c = w.register_schema("x.Y", "jsonschema", b'{"type": "object"}')
        for i, sid in enumerate((a, b, c)):
            cid = w.register_channel(f"/c{i}", "json", sid)
            w.add_message(cid, i, b"{}", i)
        w.finish()
    out = tmp_path / "out.mcap"
    with open_input(str(src)) as log, OutputLog(out, source=log) as o:
        for rec in log.records():
            o.copy_record(rec, log)
        o.commit()
    got = _schema_records(out)
    assert len(got) == 2
    assert set(got) == {("x.Y", "jsonschema", b"{}"), ("x.Y", "jsonschema", b'{"type": "object"}')}
