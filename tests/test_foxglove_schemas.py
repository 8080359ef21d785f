"""Every schema a ``tdoa`` log carries opens in Foxglove / Lichtblick, and every message validates
against its schema.

Foxglove and Lichtblick turn a ``jsonschema`` channel's schema into message definitions with
``parseJsonSchema`` (``packages/mcap-support/src/parseJsonSchema.ts`` of foxglove/studio and
lichtblick-suite/lichtblick); a schema it throws on leaves the channel unreadable. Its rules, as
that source implements them (:func:`parser_problems` restates them, it shares no code with the
tool):

* the schema it parses (the root, and each nested object) has ``"type": "object"`` exactly and a
  ``properties`` object (it iterates ``Object.entries(schema.properties)``);
* a property with a ``oneOf`` array is an enum only when every alternative has a numeric
  ``const`` (its ``title`` names the constant); any other ``oneOf`` throws;
* otherwise the property's ``type`` is one string: ``boolean``, ``string`` (``contentEncoding``
  absent or ``base64``), ``number``, ``integer``, ``object`` (parsed recursively) or ``array``;
  a list of types (``["number", "null"]``), ``"null"`` or no ``type`` (a bare ``enum``, a
  ``$ref``) throws;
* an ``array``'s ``items`` is one schema whose ``type`` is ``boolean``, ``string`` (without
  ``contentEncoding``), ``number``, ``integer`` or ``object`` (recursive): an array of arrays
  throws, and so does a missing ``items``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner
from jsonschema import Draft202012Validator
from mcap.reader import make_reader

from tdoa_cli.cli.main import main
from tdoa_cli.io import foxglove as fg
from tdoa_cli.io.schema import TDOA_SCHEMAS, schema_dict

SCALARS = ("boolean", "number", "integer")


def parser_problems(schema: Any, path: str = "<root>") -> list[str]:
    """What ``parseJsonSchema`` would throw on for the object schema ``schema`` (empty: none)."""
    if not isinstance(schema, dict) or schema.get("type") != "object":
        return [f'{path}: needs "type": "object"']
    props = schema.get("properties")
    if not isinstance(props, dict):
        return [f'{path}: an object needs "properties"']
    out: list[str] = []
    for name, field in props.items():
        where = f"{path}.{name}"
        if isinstance(field.get("oneOf"), list):
            alts = field["oneOf"]
            if not all(
                isinstance(a, dict)
                and isinstance(a.get("const"), int | float)
                and not isinstance(a.get("const"), bool)
                and isinstance(a.get("title"), str)
                for a in alts
            ):
                out.append(f"{where}: oneOf alternatives must be numeric consts with titles")
            continue
        t = field.get("type")
        if t in SCALARS:
            continue
        if t == "string":
            if field.get("contentEncoding") not in (None, "base64"):
                out.append(f"{where}: contentEncoding must be absent or base64")
        elif t == "object":
            out += parser_problems(field, where)
        elif t == "array":
            items = field.get("items")
            if not isinstance(items, dict):
                out.append(f"{where}: an array needs one items schema")
                continue
            it = items.get("type")
            if it == "object":
                out += parser_problems(items, where + "[]")
            elif it == "string":
                if "contentEncoding" in items:
                    out.append(f"{where}[]: no contentEncoding on array items")
            elif it not in SCALARS:
                out.append(f"{where}[]: unsupported array item type {it!r}")
        else:
            out.append(f"{where}: unsupported type {t!r}")
    return out


# --- the rule check can fail: each pattern the parser rejects is caught --------------------
REJECTED = {
    "string enum without type": {"kind": {"enum": ["rstd", "toa"]}},
    "nullable object": {"origin": {"type": ["object", "null"], "properties": {}}},
    "nullable number": {"x": {"type": ["number", "null"]}},
    "array of arrays": {"p": {"type": "array", "items": {"type": "array", "items": {}}}},
    "array without items": {"p": {"type": "array"}},
    "nullable items": {"p": {"type": "array", "items": {"type": ["number", "null"]}}},
    "object without properties": {"o": {"type": "object"}},
    "null type": {"n": {"type": "null"}},
    "ref": {"r": {"$ref": "#/$defs/X"}},
    "string oneOf": {"s": {"oneOf": [{"const": "a", "title": "A"}]}},
    "utf8 content encoding": {"s": {"type": "string", "contentEncoding": "utf8"}},
}


@pytest.mark.parametrize("case", REJECTED)
def test_parser_rules_reject(case: str) -> None:
    assert parser_problems({"type": "object", "properties": REJECTED[case]})


def test_parser_rules_accept_the_supported_forms() -> None:
    ok = {
        "type": "object",
        "properties": {
            "b": {"type": "boolean"},
            "s": {"type": "string", "enum": ["a", "b"]},
            "raw": {"type": "string", "contentEncoding": "base64"},
            "n": {"type": "integer"},
            "e": {"oneOf": [{"const": 0, "title": "A"}, {"const": 1, "title": "B"}]},
            "o": {"type": "object", "properties": {"x": {"type": "number"}}},
            "a": {"type": "array", "items": {"type": "number"}},
            "ao": {"type": "array", "items": {"type": "object", "properties": {}}},
        },
    }
    assert parser_problems(ok) == []


# --- the shipped schema files ---------------------------------------------------------------
ALL_NAMES = (*TDOA_SCHEMAS, *fg.SCHEMA_NAMES)


@pytest.mark.parametrize("name", ALL_NAMES)
def test_shipped_schema_opens_in_foxglove(name: str) -> None:
    schema = schema_dict(name)
    Draft202012Validator.check_schema(schema)
    assert parser_problems(schema) == []


# --- what the tool writes -------------------------------------------------------------------
def _write_logs(tmp: Path) -> list[Path]:
    """A simulated RSTD and TOA log (with truth, origin, SNR, LPP codes), each denoised with two
    chains and the Foxglove views: every channel kind the tool writes."""
    out = []
    for kind in ("rstd", "toa"):
        raw, ann = tmp / f"{kind}.mcap", tmp / f"{kind}-d.mcap"
        for args in (
            [
                "simulate",
                "--windows",
                "30",
                "-k",
                "4",
                "--kind",
                kind,
                "--seed",
                "5",
                "-o",
                str(raw),
            ],
            ["denoise", str(raw), "-f", "ages", "-f", "latest", "-o", str(ann)],
            ["denoise", str(raw), "--estimator", "window", "-o", str(tmp / f"{kind}-w.mcap")],
        ):
            r = CliRunner().invoke(main, args)
            assert r.exit_code == 0, r.output
        out += [raw, ann, tmp / f"{kind}-w.mcap"]
    return out


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    return _write_logs(tmp_path_factory.mktemp("fox"))


def test_every_channel_written_opens_in_foxglove_and_validates(written: list[Path]) -> None:
    seen: set[str] = set()
    for path in written:
        with path.open("rb") as f:
            reader = make_reader(f)
            validators: dict[int, Draft202012Validator] = {}
            for schema, channel, message in reader.iter_messages():
                assert schema is not None and schema.encoding == "jsonschema", channel.topic
                assert channel.message_encoding == "json"
                if schema.id not in validators:
                    doc = json.loads(schema.data)
                    assert parser_problems(doc) == [], (schema.name, parser_problems(doc))
                    validators[schema.id] = Draft202012Validator(doc)
                    seen.add(schema.name)
                data = json.loads(message.data)  # strict JSON: no NaN (JSON.parse rejects it)
                json.dumps(data, allow_nan=False)
                errs = list(validators[schema.id].iter_errors(data))
                assert not errs, (channel.topic, [e.message for e in errs[:3]])
    # every tdoa schema and the Foxglove views are among what was checked
    assert set(TDOA_SCHEMAS) <= seen
    assert set(fg.SCHEMA_NAMES) <= seen  # PoseInFrame, PosesInFrame, FrameTransform, ...


# --- older logs (nested grids with null) are still read --------------------------------------
def _to_old_form(topic: str, m: dict[str, Any]) -> dict[str, Any]:
    """A window/truth message in the form written before the flat one: [K][N] lists with null,
    [K][3] positions (written out here independently of the codec)."""
    if topic not in ("/tdoa/measurements", "/tdoa/truth"):
        return m
    k, n = len(m["instance_t_ns"]), len(m["dl_prs_id"])
    out = {key: v for key, v in m.items() if not key.endswith("_missing")}
    for key, v in m.items():
        if (
            key.endswith("_missing")
            or not isinstance(v, list)
            or key in ("dl_prs_id", "instance_t_ns")
        ):
            continue
        vals = [None if j in set(m.get(key + "_missing", [])) else x for j, x in enumerate(v)]
        width = 3 if key in ("position_m", "velocity_mps") else (None if len(v) == k else n)
        out[key] = (
            vals if width is None else [vals[i : i + width] for i in range(0, len(vals), width)]
        )
    return out


def test_older_nested_logs_decode_as_the_flat_ones(written: list[Path], tmp_path: Path) -> None:
    import dataclasses

    from mcap.records import Message
    from test_codec_fast import assert_same_batches

    from tdoa_cli.io.logio import OutputLog, open_input
    from tdoa_cli.io.stream import LogSummary, read_segments

    used_missing: list[bool] = []
    for src in (written[0], written[3]):  # the raw rstd and toa logs
        old = tmp_path / f"old-{src.name}"
        with open_input(src) as log, OutputLog(old, force=True) as out:
            for rec in log.records():
                if isinstance(rec, Message):
                    topic = log.channels[rec.channel_id].topic
                    data = json.dumps(_to_old_form(topic, json.loads(rec.data))).encode()
                    rec = dataclasses.replace(rec, data=data)
                out.copy_record(rec, log)
            out.commit()

        def decode(p: Path) -> tuple[list[Any], str]:
            with open_input(p) as log:
                summ = LogSummary(log.name)
                got = [b for seg in read_segments(log, summary=summ) for b in seg.batches]
            return got, summ.stats.describe()

        with open_input(src) as log:
            flat = [json.loads(r.data) for r in log.records() if isinstance(r, Message)]
        used_missing.append(any(key.endswith("_missing") for m in flat for key in m))
        (new_b, new_s), (old_b, old_s) = decode(src), decode(old)
        assert sum(len(b) for b in new_b) == 30
        assert new_b[0].truth_pos_m is not None and new_b[0].truth_los is not None
        assert (new_b[0].truth_los >= 0).any()
        assert_same_batches(old_b, new_b)
        assert old_s == new_s
    assert any(used_missing)  # the <name>_missing form was exercised (RSTD reference column)
