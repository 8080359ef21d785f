"""The messages' JSON encoding and decoding (tdoa_cli.io.jsonenc): every float round-trips
exactly, NaN/inf are never written, and decoding accepts and refuses what the standard library's
json.loads does (the oracle here is the standard library, not the code under test)."""

from __future__ import annotations

import json
import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tdoa_cli.io.jsonenc import decode_message, encode_message, encode_messages


def _strict_loads(data: bytes):
    def refuse(name: str):
        raise AssertionError(f"invalid JSON literal {name} written")

    return json.loads(data, parse_constant=refuse)


def _leaves(obj):
    if isinstance(obj, dict):
        return [x for v in obj.values() for x in _leaves(v)]
    if isinstance(obj, list):
        return [x for v in obj for x in _leaves(v)]
    return [obj]


def _bits(x: float) -> bytes:
    return struct.pack("<d", x)


@settings(max_examples=2000, derandomize=True)
@given(st.floats(allow_nan=False, allow_infinity=False))
def test_every_finite_float_round_trips_bit_exactly(x):
    data = encode_message({"v": x, "l": [x, -x]})
    back = _strict_loads(data)
    assert _bits(back["v"]) == _bits(x)
    assert _bits(back["l"][1]) == _bits(-x)
    assert _bits(decode_message(data)["v"]) == _bits(x)


json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**80), max_value=2**80)
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=8),
    lambda kids: (
        st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=5), kids, max_size=4)
    ),
    max_leaves=20,
)


@settings(max_examples=500, derandomize=True)
@given(json_values)
def test_encode_decode_agree_with_the_standard_library(obj):
    data = encode_message(obj)
    assert _strict_loads(data) == obj
    text = json.dumps(obj)
    got, want = decode_message(text.encode()), json.loads(text)
    assert got == want
    assert [type(x) for x in _leaves(got)] == [type(x) for x in _leaves(want)]


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize(
    "wrap",
    [
        lambda v: {"x": v},
        lambda v: {"a": None, "b": [1.0, {"c": v}]},  # a null beside the bad value
        lambda v: {"a": [np.float64(1.0), v]},  # the standard-encoder path (a NumPy scalar)
    ],
)
def test_nan_and_infinity_are_never_written(bad, wrap):
    with pytest.raises(ValueError):
        encode_message(wrap(bad))


def test_values_the_fast_encoder_refuses_are_encoded_as_the_standard_library_does():
    msg = {"f": np.float64(0.1), "k": {True: 1}, "big": 2**70}
    assert _strict_loads(encode_message(msg)) == {"f": 0.1, "k": {"true": 1}, "big": 2**70}


def test_a_string_spelled_null_is_not_mistaken_for_a_nan():
    assert _strict_loads(encode_message({"label": "null", "x": 1.5})) == {"label": "null", "x": 1.5}


@settings(max_examples=200, derandomize=True)
@given(st.lists(json_values, max_size=6))
def test_encode_messages_is_encode_message_of_each(objs):
    assert encode_messages(objs) == [encode_message(o) for o in objs]


@pytest.mark.parametrize("bad", [math.nan, math.inf])
@pytest.mark.parametrize("at", [0, 2])
def test_encode_messages_refuses_a_nan_anywhere(bad, at):
    msgs = [{"a": 1.0}, {"b": None}, {"c": [2.0]}]  # a null beside: the bytes hold null already
    msgs[at] = {"x": {"y": [1.0, bad]}}
    with pytest.raises(ValueError):
        encode_messages(msgs)
    msgs[at] = {"f": np.float64(bad)}  # the standard-encoder path (a NumPy scalar)
    with pytest.raises(ValueError):
        encode_messages(msgs)


@pytest.mark.parametrize(
    "text",
    [
        b'{"toa":NaN,"b":Infinity,"c":-Infinity}',  # other tools' literals: accepted as json does
        b"1e400",  # beyond the double range: inf, as json does
        b"\xef\xbb\xbf[1]",  # a UTF-8 byte-order mark
        b'"\\ud800"',  # a lone surrogate
        b'{"a":1,"a":2}',  # duplicate keys: the last wins
        b'{"t":1234567890123456789012,"u":-9223372036854775809,"v":18446744073709551615}',
        b"[0.1000000000000000055511151231257827021181583404541015625]",  # long literal
    ],
)
def test_decode_accepts_what_json_accepts(text):
    want = json.loads(text)
    got = decode_message(text)
    assert json.dumps(got) == json.dumps(want)
    assert [type(x) for x in _leaves(got)] == [type(x) for x in _leaves(want)]
    assert decode_message(memoryview(text)) is not None or want is None


@pytest.mark.parametrize("text", [b"{", b'{"a":}', b"nul", b'"a\x01b"', b"[1,]", b"\xff"])
def test_decode_refuses_what_json_refuses(text):
    with pytest.raises(ValueError) as want:
        json.loads(text)
    with pytest.raises(ValueError) as got:
        decode_message(text)
    assert str(got.value) == str(want.value)


def test_nesting_too_deep_fails_as_json_does():
    text = b"[" * 5000 + b"]" * 5000
    with pytest.raises(RecursionError):
        json.loads(text)
    with pytest.raises(RecursionError):
        decode_message(text)
