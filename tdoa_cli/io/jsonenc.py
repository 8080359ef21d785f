"""The JSON encoding and decoding of a ``tdoa`` log's messages, and a pass's garbage-collector setting.

Shared by the writers of logs (:mod:`tdoa_cli.io.writelog`, ``denoise``) and the read passes
(:mod:`tdoa_cli.io.stream`, ``report``). Both directions use ``msgspec`` (chosen over ``orjson``
and the standard library by measurement: ``benchmarks/json_libs.py``, ``docs/benchmarks.md``),
with the standard library as the fallback wherever ``msgspec`` refuses a value, so that what is
accepted and what is refused stays what ``json`` accepts and refuses:

* Encoding: every float is written in its shortest round-trip form (``1e-05``/``1e16`` where
  ``json`` wrote ``1e-5``/``1e+16``; the value read back is the same float). NaN and infinities
  are never written: ``msgspec`` would spell them ``null``, so a message whose bytes hold
  ``null`` is checked again with the standard encoder (``allow_nan=False``), which raises
  ``ValueError`` for a NaN or an infinity (a message without ``null`` cannot hold one). Values
  ``msgspec`` does not serialise (NumPy scalars, bool or None keys) go through the standard
  encoder.
* Decoding: input ``msgspec`` rejects (the ``NaN``/``Infinity`` literals that other tools write, a
  byte-order mark, lone surrogates, numbers beyond the double range) is decoded by
  ``json.loads``, which accepts or rejects it as before, with its error texts. Integers of any
  size decode to ints and float literals to the nearest double, as with ``json``.

``orjson`` was measured too (a little faster at encoding, as fast at decoding) but reads an
integer beyond 64 bits as a float; keeping ``json``'s reading would need a scan of every message
for long digit runs, which costs more than the difference (``docs/benchmarks.md``).
"""

from __future__ import annotations

import contextlib
import gc
import itertools
import json
import operator
from collections.abc import Iterator, Sequence
from typing import Any

import msgspec

#: The standard encoder (compact separators, no NaN): the fallback of :func:`encode_message` and
#: its NaN/inf check. The messages are plain trees, never circular, so that check is skipped.
_ENCODER = json.JSONEncoder(separators=(",", ":"), allow_nan=False, check_circular=False)
_FAST_ENCODE = msgspec.json.Encoder().encode
_FAST_DECODE = msgspec.json.Decoder().decode
#: Young-generation threshold of the garbage collector during a pass (see :func:`relaxed_gc`).
GC_THRESHOLD0 = 50_000


def encode_message(message: Any) -> bytes:
    """Encode a message (a tree of dicts, lists, str, int, float, bool, None) as compact JSON bytes.

    Raises ``ValueError`` if it holds a NaN or an infinity (see the module docstring).
    """
    try:
        data = _FAST_ENCODE(message)
    except TypeError:
        return _ENCODER.encode(message).encode()
    if b"null" in data:
        _ENCODER.encode(message)  # raises ValueError for NaN/inf, which msgspec wrote as null
    return data


def encode_messages(messages: Sequence[Any]) -> list[bytes]:
    """Encode messages as :func:`encode_message` does each, with the same bytes and errors.

    The ``msgspec`` calls and the searches for ``null`` run as C loops (``map``); only when one
    holds ``null`` (or ``msgspec`` refuses a value) are the messages taken one by one.
    """
    try:
        out = list(map(_FAST_ENCODE, messages))
    except TypeError:
        return [encode_message(m) for m in messages]
    if any(map(operator.contains, out, itertools.repeat(b"null"))):
        for data, message in zip(out, messages, strict=True):
            if b"null" in data:
                _ENCODER.encode(message)  # raises ValueError for NaN/inf
    return out


def decode_message(data: bytes | bytearray | memoryview) -> Any:
    """Decode a message's JSON bytes as Python objects, accepting and refusing what ``json.loads`` does.

    Raises its ``ValueError``/``UnicodeDecodeError``/``RecursionError``.
    """
    try:
        return _FAST_DECODE(data)
    except msgspec.DecodeError:
        return json.loads(bytes(data) if isinstance(data, memoryview) else data)


@contextlib.contextmanager
def relaxed_gc() -> Iterator[None]:
    """Collect the youngest generation every :data:`GC_THRESHOLD0` allocations instead of 700.

    A pass decodes and builds millions of small dicts and lists that live for one segment; with
    the default threshold the collector traverses them again and again (13-15 % of the pass,
    ``docs/benchmarks.md``). Cycles are still collected; the previous thresholds are restored.
    """
    old = gc.get_threshold()
    gc.set_threshold(max(old[0], GC_THRESHOLD0), *old[1:])
    try:
        yield
    finally:
        gc.set_threshold(*old)
