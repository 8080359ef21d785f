"""``tdoa.MeasurementWindow`` messages: encoding, and the assembler of decoded windows.

The assembler checks decoded windows and stacks them (with their ground truth,
:mod:`tdoa_cli.io.codec.truth`) into :class:`~tdoa_cli.model.batch.WindowBatch` arrays.

Each grid field of a batch is converted at once when every window lists the deployment's gNBs
in its order and carries the field as K lists of N JSON numbers or null (the common case, a
measured speed-up of ``denoise``), and otherwise window by window, naming the message and field
of a malformed value. Both paths run the same checks (:func:`_stacked_grid`,
:func:`_n_nonfinite`, :meth:`WindowAssembler._drop_out_of_range`), so they give the same arrays
and counts.

Pair windows (kind ``pair``) list their columns as anchor pairs: ``dl_prs_id`` holds anchor A
and ``dl_prs_id_b`` anchor B of each column; windows with the same pairs in the same order stack
into one batch whose ``pairs`` are those columns (the per-window path).
"""

from __future__ import annotations

import bisect
import itertools
from collections.abc import Collection, Sequence
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray

from tdoa_cli.io.codec.common import (
    IGNORED,
    INT64_MAX,
    MAX_ABS_VALUE_S,
    MISSING_SUFFIX,
    NUMBER_TYPES,
    DecodeStats,
    Where,
    check_flat,
    flat_rows,
    nested_from_flat,
    schema_range,
    time_obj,
)
from tdoa_cli.io.codec.truth import attach_flat_truth, attach_truth, nested_truth
from tdoa_cli.io.schema import MEASUREMENT_WINDOW
from tdoa_cli.model.batch import MEASUREMENT_KINDS, Deployment, WindowBatch
from tdoa_cli.model.constants import MAX_INSTANCES


def windows_to_msgs(
    batch: WindowBatch, dep: Deployment, *, keep: Collection[str] = ()
) -> list[dict[str, Any]]:
    """One ``tdoa.MeasurementWindow`` dict per window of ``batch`` (columns = deployment order).

    An optional field is written when the batch has a value of it; the fields named in ``keep``
    (message names, ``nr_sfn`` and ``nr_slot`` included) are written even when it has none, so
    that a stream of batches can give the messages of one large batch.
    """
    b, _, n = batch.shape
    ids = [int(v) for v in dep.gnb_ids]
    ids_b: list[int] | None = None
    if batch.kind == "pair":
        ca, cb = batch.pair_cols
        ids, ids_b = dep.gnb_ids[ca].tolist(), dep.gnb_ids[cb].tolist()
    miss = ~batch.valid
    value = batch.value_s
    if batch.kind == "rstd":  # the reference's own column reports 0 (not a measurement)
        is_ref = np.zeros((b, 1, n), dtype=bool)
        is_ref[np.arange(b), 0, batch.ref] = True
        value_missing = miss & ~is_ref
        value = np.where(is_ref & miss, 0.0, value)
    else:
        value_missing = miss
    value_missing = value_missing | ~np.isfinite(value)
    grids: list[tuple[str, NDArray[Any], NDArray[np.bool_]]] = [
        ("value_s", value, value_missing),
    ]
    optional = [
        ("nr_rstd_code", batch.rstd_code, batch.rstd_code < 0),
        ("rstd_granularity_k", batch.granularity_k, batch.granularity_k < 0),
        ("timing_quality_value", batch.tq_value, batch.tq_value < 0),
        ("timing_quality_resolution_m", batch.tq_resolution_m, ~np.isfinite(batch.tq_resolution_m)),
        ("prs_rsrp_code", batch.rsrp_code, batch.rsrp_code < 0),
        ("prs_rsrp_dbm", batch.rsrp_dbm, ~np.isfinite(batch.rsrp_dbm)),
        ("snr_db", batch.snr_db, ~np.isfinite(batch.snr_db)),
    ]
    for name, arr, m in optional:
        if name in keep or not m.all():
            grids.append((name, arr, m))
    lists = [(name, *flat_rows(arr, m, 0)) for name, arr, m in grids]
    t_list = batch.t_ns.tolist()
    has_sfn = "nr_sfn" in keep or bool((batch.sfn >= 0).any())
    has_slot = "nr_slot" in keep or bool((batch.slot >= 0).any())
    sfn = flat_rows(batch.sfn, batch.sfn < 0, 0) if has_sfn else None
    slot = flat_rows(batch.slot, batch.slot < 0, 0) if has_slot else None
    ref_ids = dep.gnb_ids[batch.ref].tolist() if ids_b is None else [ids[0]] * b
    wid = batch.window_id.tolist()
    out = []
    for i in range(b):
        msg: dict[str, Any] = {
            "timestamp": time_obj(t_list[i][-1]),
            "window_id": wid[i],
            "kind": batch.kind,
            "reference_dl_prs_id": ref_ids[i],
            "dl_prs_id": ids,
            "instance_t_ns": t_list[i],
        }
        if ids_b is not None:
            msg["dl_prs_id_b"] = ids_b
        if sfn is not None and slot is not None:
            for name, (vals, missing) in (("nr_sfn", sfn), ("nr_slot", slot)):
                msg[name] = vals[i]
                if missing[i] is not None:
                    msg[name + MISSING_SUFFIX] = missing[i]
        for name, vals, missing in lists:
            msg[name] = vals[i]
            if missing[i] is not None:
                msg[name + MISSING_SUFFIX] = missing[i]
        out.append(msg)
    return out


GRID_FIELDS: tuple[tuple[str, str, bool], ...] = (
    # (message field, WindowBatch attribute, integer-coded)
    ("nr_rstd_code", "rstd_code", True),
    ("rstd_granularity_k", "granularity_k", True),
    ("timing_quality_value", "tq_value", True),
    ("timing_quality_resolution_m", "tq_resolution_m", False),
    ("prs_rsrp_code", "rsrp_code", True),
    ("prs_rsrp_dbm", "rsrp_dbm", False),
    ("snr_db", "snr_db", False),
)


def _item_range(key: str, depth: int) -> tuple[float, float]:
    """Return the schema's range of the items of the [K] or flat [K*N] field ``key``.

    ``depth`` is 1 for those.
    """
    return schema_range(MEASUREMENT_WINDOW, "properties", key, *(["items"] * depth))


#: the value range of each grid field: beyond it a value is ignored (counted). The LPP codes'
#: ranges are the schema's; the schema declares none for the decoded values, so they are
#: plausibility bounds
GRID_RANGES: dict[str, tuple[float, float]] = {
    "nr_rstd_code": _item_range("nr_rstd_code", 1),
    "rstd_granularity_k": _item_range("rstd_granularity_k", 1),
    "timing_quality_value": _item_range("timing_quality_value", 1),
    "timing_quality_resolution_m": (0.1, 30),
    "prs_rsrp_code": _item_range("prs_rsrp_code", 1),
    "prs_rsrp_dbm": (-200.0, 50.0),  # LPP reports -156..-31 dBm; a margin for other producers
    "snr_db": (-100.0, 100.0),  # beyond: 10^(snr/10) over/underflows the variance
}
SFN_MAX = int(_item_range("nr_sfn", 1)[1])
SLOT_MAX = int(_item_range("nr_slot", 1)[1])


def _grid_problem(rows: Any, k: int, n: int) -> str:
    """Return why one window's field ``rows`` is not K lists of N JSON numbers or null."""
    if not isinstance(rows, list) or len(rows) != k:
        got = len(rows) if isinstance(rows, list) else type(rows).__name__
        return f"must have {k} rows (one per entry of instance_t_ns), got {got}"
    if not all(isinstance(r, list) and len(r) == n for r in rows):
        return f"rows must each have {n} entries (one per dl_prs_id)"
    bad = sorted(t.__name__ for t in {type(v) for r in rows for v in r} - NUMBER_TYPES)
    if bad:
        return f"holds a value that is not a number or null ({', '.join(bad)})"
    return "holds a value that is not a number or null"  # an int beyond the float range


def _stacked_grid(
    fields: Sequence[Any], k: int, n: int
) -> tuple[NDArray[np.float64], list[Any]] | None:
    """Stack fields (one per window) that are each K lists of N JSON numbers or null.

    Returns one ``[len(fields), K, N]`` float array (null -> NaN) and the flat list of values;
    None when any is not (:func:`_grid_problem` says why).
    """
    if set(map(type, fields)) != {list} or set(map(len, fields)) != {k}:
        return None
    inner = list(itertools.chain.from_iterable(fields))
    if set(map(type, inner)) != {list} or set(map(len, inner)) != {n}:
        return None
    values = list(itertools.chain.from_iterable(inner))
    # numpy would turn true/false and numeric strings into numbers: only JSON numbers and null
    if not set(map(type, values)) <= NUMBER_TYPES:
        return None
    try:
        full = np.array(values, dtype=np.float64).reshape(len(fields), k, n)
    except (TypeError, ValueError, OverflowError):  # an int beyond the float range
        return None
    return full, values


def _n_nonfinite(full: NDArray[np.float64], values: list[Any], ok: NDArray[np.bool_]) -> int:
    """Count NaN/inf written as numbers (JSON allows the literals; null is not counted).

    Counted in the known gNBs' columns ``ok`` [N] of ``full`` [..., N], the array of the flat
    ``values``.
    """
    bad = ~np.isfinite(full)
    all_known = bool(ok.all())
    if not all_known:
        bad &= ok
    n = int(np.count_nonzero(bad))
    if n:  # None -> NaN; an int converts finite or not at all: the rest are float NaN/inf
        if all_known:
            n -= values.count(None)
        else:
            nulls = np.fromiter((v is None for v in values), bool, len(values))
            n -= int(np.count_nonzero(nulls.reshape(full.shape) & ok))
    return n


#: the fields of a window in flat wire form, in the order they are checked: (name, per gNB)
_WIRE_FIELDS: tuple[tuple[str, bool], ...] = (
    ("nr_sfn", False),
    ("nr_slot", False),
    ("value_s", True),
    *((f, True) for f, _, _ in GRID_FIELDS),
)


def nested_window(where: Where, msg: dict[str, Any], k: int, n: int) -> dict[str, Any]:
    """Return ``msg`` with its grids (and SFN/slot) in the nested form with null.

    That is the form the assembler checks: flat wire-form fields are converted
    (:func:`~tdoa_cli.io.codec.common.nested_from_flat`), nested ones (older logs) kept.
    """
    out = msg
    for key, width in _WIRE_FIELDS:
        nested = nested_from_flat(where, msg, key, k, n if width else None)
        if nested is not None:
            if out is msg:
                out = dict(msg)
            out[key] = nested
    return out


_INT = frozenset({int})


def _flat_candidate(where: Where, msg: dict[str, Any], key: str, k: int, n: int | None) -> bool:
    """Return whether field ``key`` of ``msg`` may be stacked in the flat wire form as it is.

    Raises exactly what :func:`~tdoa_cli.io.codec.common.check_flat` raises, but scans the
    elements' types only when that decides between an error and an older log's nested form: a
    list of the flat length is a candidate without a scan, and the stacking
    (:meth:`WindowAssembler._grid_flat`, :meth:`WindowAssembler._int_rows`) checks the types of
    a whole batch at once, nesting the windows (:func:`nested_window`, the full check) when a
    value is not a JSON number or null. True where ``check_flat`` would give a list, False
    where it gives None, except a list of the flat length holding lists: True here (with valid
    ``key_missing``), nested later, with the same result.
    """
    flat = msg.get(key)
    if not isinstance(flat, list):
        return False
    size = k if n is None else k * n
    if len(flat) == size:
        miss = msg.get(key + MISSING_SUFFIX)
        if miss is None:
            return True
        if type(miss) is list and (
            not miss or (set(map(type, miss)) == _INT and min(miss) >= 0 and max(miss) < size)
        ):
            return True
    return check_flat(where, msg, key, k, n) is not None


def checked_wire(where: Where, msg: dict[str, Any], k: int, n: int) -> bool:
    """Check ``msg``'s grids (and SFN/slot) in the flat wire form, converting nothing.

    True when every grid field present is flat, so the message can be stacked as it is
    (:meth:`WindowAssembler._grid_flat`); False when some field is not (an older log's nested
    form, or not a list: :func:`nested_window` and the per-window path take those). Raises
    what :func:`nested_window` raises, in the same field order (:func:`_flat_candidate`).
    """
    flat = True
    for key, width in _WIRE_FIELDS:
        if key in msg and not _flat_candidate(where, msg, key, k, n if width else None):
            flat = False
    return flat


class _IdSet:
    """A set of integers stored as sorted disjoint runs [start, end).

    A log's window ids are usually consecutive, so memory stays at a few runs however long the log
    is.
    """

    def __init__(self) -> None:
        self._starts: list[int] = []
        self._ends: list[int] = []

    def add(self, v: int) -> bool:
        """Add ``v``; False if it was there already."""
        i = bisect.bisect_right(self._starts, v) - 1
        if i >= 0 and v < self._ends[i]:
            return False
        joins_left = i >= 0 and self._ends[i] == v
        joins_right = i + 1 < len(self._starts) and self._starts[i + 1] == v + 1
        if joins_left and joins_right:
            self._ends[i] = self._ends[i + 1]
            del self._starts[i + 1], self._ends[i + 1]
        elif joins_left:
            self._ends[i] = v + 1
        elif joins_right:
            self._starts[i + 1] = v
        else:
            self._starts.insert(i + 1, v)
            self._ends.insert(i + 1, v + 1)
        return True

    def __len__(self) -> int:
        return len(self._starts)


@dataclass
class _Pending:
    msg: dict[str, Any]
    cols: NDArray[np.int64]  # deployment column of each message column (-1 unknown)
    ref_col: int
    index: int
    #: pair windows: the deployment columns (A, B) of each known column (cols >= 0), else None
    pairs: tuple[tuple[int, int], ...] | None = None
    #: ``msg`` is in the checked flat wire form (:func:`checked_wire`), else the nested form
    flat: bool = False


class WindowAssembler:
    """Collects decoded window (and truth) messages; :meth:`flush` stacks them into batches.

    Windows are grouped by (kind, K): each yielded batch has one kind and one K.
    """

    #: vectorised stacking of the common case (off: the per-window path only; same results)
    fast_path: bool = True

    def __init__(self, deployment: Deployment, source: str, topic: str) -> None:
        self.dep = deployment
        self.source = source
        self.topic = topic
        self._ids = [int(v) for v in deployment.gnb_ids]
        self._identity = np.arange(len(self._ids), dtype=np.int64)
        self._all_known = np.ones(len(self._ids), dtype=bool)
        self._col = {gid: i for i, gid in enumerate(self._ids)}
        self._pending: list[_Pending] = []
        self._truth: dict[int, dict[str, Any]] = {}
        self._seen_ids = _IdSet()
        self.stats = DecodeStats()

    def __len__(self) -> int:
        return len(self._pending)

    def add_window(self, msg: Any, index: int) -> int | None:
        """Check one ``tdoa.MeasurementWindow`` message; returns its window_id (None if skipped)."""
        where = Where(self.source, self.topic, index)
        wid = where.need(msg, "window_id", int)
        kind = where.need(msg, "kind", str)
        if kind not in MEASUREMENT_KINDS:
            raise where.error(
                f"field 'kind' must be one of {', '.join(MEASUREMENT_KINDS)}, got {kind!r}"
            )
        where.need(msg, "timestamp", dict)
        ids = where.need(msg, "dl_prs_id", list)
        t = where.need(msg, "instance_t_ns", list)
        ref = where.need(msg, "reference_dl_prs_id", int)
        where.need(msg, "value_s", list)
        k = len(t)
        if not 1 <= k <= MAX_INSTANCES:
            raise where.error(
                f"a window holds 1..{MAX_INSTANCES} instances, got {k} in 'instance_t_ns'"
            )
        # the element checks on the set of types first (C loops); other types one by one
        if not (set(map(type, t)) == _INT and min(t) >= 0) and not all(
            isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in t
        ):
            raise where.error("field 'instance_t_ns' must hold non-negative integers (ns)")
        if not ids or (
            set(map(type, ids)) != _INT
            and not all(isinstance(v, int) and not isinstance(v, bool) for v in ids)
        ):
            raise where.error("field 'dl_prs_id' must be a non-empty list of integers")
        self.stats.windows += 1
        if not 0 <= wid <= INT64_MAX:
            self.stats.skipped["window_id out of range (0..2^63-1)"] += 1
            return None
        if max(t) > INT64_MAX:
            self.stats.skipped["instance time out of range (above 2^63-1 ns)"] += 1
            return None
        if t != sorted(t):
            self.stats.skipped["instance times out of order"] += 1
            return None
        if kind == "pair":
            return self._add_pair_window(msg, where, wid, ids, index)
        if len(set(ids)) != len(ids):
            self.stats.skipped["a dl_prs_id listed twice"] += 1
            return None
        if ids == self._ids:
            cols = self._identity
        else:
            cols = np.array([self._col.get(g, -1) for g in ids], dtype=np.int64)
            unknown = int((cols < 0).sum())
            if unknown:
                self.stats.dropped_measurements["gNB not in the deployment"] += unknown * k
        ref_col = self._col.get(ref, -1)
        if ref_col < 0 or ref not in ids:
            self.stats.skipped["reference gNB not in the deployment or the window"] += 1
            return None
        if not self._seen_ids.add(wid):
            self.stats.skipped["window_id used by an earlier window"] += 1
            return None
        self._pending.append(self._pending_window(where, msg, k, len(ids), cols, ref_col, index))
        return int(wid)

    def _add_pair_window(
        self, msg: Any, where: Where, wid: int, ids: list[Any], index: int
    ) -> int | None:
        """Run the pair-specific checks of :meth:`add_window` (columns are anchor pairs)."""
        ids_b = where.need(msg, "dl_prs_id_b", list)
        if len(ids_b) != len(ids) or not all(
            isinstance(v, int) and not isinstance(v, bool) for v in ids_b
        ):
            raise where.error(
                "field 'dl_prs_id_b' must list one integer (anchor B) per entry of 'dl_prs_id'"
            )
        k = len(msg["instance_t_ns"])
        ab = list(zip(ids, ids_b, strict=True))
        if len(set(ab)) != len(ab):
            self.stats.skipped["an anchor pair listed twice"] += 1
            return None
        if any(a == b for a, b in ab):
            self.stats.skipped["a pair of an anchor with itself"] += 1
            return None
        ca = [self._col.get(a, -1) for a, _ in ab]
        cb = [self._col.get(b, -1) for _, b in ab]
        known = [x >= 0 and y >= 0 for x, y in zip(ca, cb, strict=True)]
        unknown = known.count(False)
        if unknown:
            self.stats.dropped_measurements["pair anchor not in the deployment"] += unknown * k
        if not any(known):
            self.stats.skipped["no pair of anchors in the deployment"] += 1
            return None
        cols = np.cumsum(known, dtype=np.int64) - 1
        cols = np.where(known, cols, -1)
        pairs = tuple((x, y) for x, y, ok in zip(ca, cb, known, strict=True) if ok)
        if not self._seen_ids.add(wid):
            self.stats.skipped["window_id used by an earlier window"] += 1
            return None
        self._pending.append(self._pending_window(where, msg, k, len(ids), cols, 0, index, pairs))
        return int(wid)

    @staticmethod
    def _pending_window(
        where: Where,
        msg: dict[str, Any],
        k: int,
        n: int,
        cols: NDArray[np.int64],
        ref_col: int,
        index: int,
        pairs: tuple[tuple[int, int], ...] | None = None,
    ) -> _Pending:
        """Keep a checked window: as it is when in flat wire form, else in the nested form."""
        if checked_wire(where, msg, k, n):
            return _Pending(msg, cols, ref_col, index, pairs, flat=True)
        return _Pending(nested_window(where, msg, k, n), cols, ref_col, index, pairs)

    def _nest(self, ps: Sequence[_Pending], k: int) -> None:
        """Turn the flat windows of ``ps`` into the nested form (for the other stacking paths)."""
        for p in ps:
            if p.flat:
                where = Where(self.source, self.topic, p.index)
                p.msg = nested_window(where, p.msg, k, len(p.cols))
                p.flat = False

    def _short_row(self, p: _Pending, key: str, k: int) -> Any:
        """Return the [K] field ``key`` (SFN, slot) of window ``p`` in the nested form."""
        if p.flat:
            got = nested_from_flat(Where(self.source, self.topic, p.index), p.msg, key, k, None)
            if got is not None:
                return got
        return p.msg.get(key)

    def add_truth(self, msg: Any, index: int, topic: str) -> None:
        """Check and keep the ``tdoa.GroundTruth`` message ``msg`` for its window.

        Kept as decoded; :meth:`_stack` attaches the truths of a batch in the flat wire form at
        once (:func:`~tdoa_cli.io.codec.truth.attach_flat_truth`), others in the nested form.
        """
        where = Where(self.source, topic, index)
        wid = where.need(msg, "window_id", int)
        where.need(msg, "position_m", list)
        self._truth[int(wid)] = msg  # as decoded: converted at the stacking

    def flush(self) -> list[WindowBatch]:
        """Stack the pending windows into batches (one per kind and K) and forget them."""
        groups: dict[tuple[str, int, Any], list[_Pending]] = {}
        for p in self._pending:
            key = (p.msg["kind"], len(p.msg["instance_t_ns"]), p.pairs)
            groups.setdefault(key, []).append(p)
        out = [self._stack(kind, k, ps, pairs) for (kind, k, pairs), ps in groups.items()]
        used = {int(p.msg["window_id"]) for p in self._pending}
        self._truth = {w: m for w, m in self._truth.items() if w not in used}
        self._pending = []
        return [b for b in out if len(b)]

    def _stack(
        self,
        kind: str,
        k: int,
        ps: Sequence[_Pending],
        pairs: tuple[tuple[int, int], ...] | None = None,
    ) -> WindowBatch:
        """Stack ``b`` windows of one kind and K into a ``[b, K, N]`` batch.

        N = deployment gNBs; pair windows: ``N`` = their ``pairs``, stacked by the per-window path.

        Each grid field takes the vectorised path (:meth:`_grid_fast`) when every window lists the
        deployment's gNBs in its order and carries the field as K lists of N JSON numbers/null;
        otherwise (or with :attr:`fast_path` off) the per-window path (:meth:`_grid_slow`), which
        names the message and field of a malformed value. Both give the same arrays and counts.
        """
        n = len(self._ids) if pairs is None else len(pairs)
        b = len(ps)
        batch = WindowBatch.empty(b, k, n, cast(Any, kind), pairs)
        batch.window_id = np.array([int(p.msg["window_id"]) for p in ps], dtype=np.int64)
        batch.t_ns = np.array([p.msg["instance_t_ns"] for p in ps], dtype=np.int64)
        batch.ref = np.array([p.ref_col for p in ps], dtype=np.int64)
        fast = self.fast_path and all(p.cols is self._identity for p in ps)
        flat = fast and all(p.flat for p in ps)
        if not flat:
            self._nest(ps, k)
        value = np.empty(0)
        for key, attr, is_int in [("value_s", "value_s", False), *GRID_FIELDS]:
            got = None
            if flat:
                got = self._grid_flat(kind, key, is_int, k, ps)
                if got is None:  # this field is not in the common form: the nested paths
                    flat = False
                    self._nest(ps, k)
            if got is None and fast:
                got = self._grid_fast(kind, key, is_int, k, ps)
            full, present, nonfinite = got or self._grid_slow(kind, key, is_int, k, ps, n)
            # NaN/inf that the message wrote as numbers (not null) are counted
            if key == "value_s":
                value = full
                if nonfinite:
                    self.stats.dropped_measurements["non-finite value_s"] += nonfinite
                continue
            if nonfinite:
                self.stats.dropped_measurements[f"{IGNORED}non-finite '{key}'"] += nonfinite
            if present:
                if is_int:
                    setattr(batch, attr, np.where(np.isfinite(full), full, -1).astype(np.int64))
                else:
                    setattr(batch, attr, full)
        valid = np.isfinite(value)
        if kind == "rstd":
            valid[np.arange(b), :, batch.ref] = False
        # a measurement whose reported quality is unusable stays valid: its variance is filled in
        batch.value_s = np.where(valid, value, np.nan)
        batch.valid = valid
        batch.sfn = self._int_rows(ps, "nr_sfn", k, SFN_MAX)
        batch.slot = self._int_rows(ps, "nr_slot", k, SLOT_MAX)
        raw = [self._truth.get(int(p.msg["window_id"])) for p in ps]
        if (
            pairs is not None
            or not self.fast_path
            or not attach_flat_truth(batch, raw, self._ids, self.stats)
        ):
            truths = [None if t is None else nested_truth(t) for t in raw]
            if pairs is not None:  # LOS flags are per gNB; a pair column has none
                truths = [None if t is None else {**t, "los": None} for t in truths]
            attach_truth(batch, truths, self._ids, self.stats, fast=self.fast_path)
        if pairs is not None:
            batch.truth_los = None
        return batch

    def _drop_out_of_range(
        self, kind: str, key: str, is_int: bool, g: NDArray[np.float64], ok: NDArray[np.bool_]
    ) -> NDArray[np.float64]:
        """Return ``g`` (any shape, gNBs last) with out-of-range values of known gNBs set to NaN.

        Known gNBs are ``ok`` [N]; such values are counted. The ranges are those of
        :data:`GRID_RANGES`, ``|value_s|`` within :data:`MAX_ABS_VALUE_S`.
        """
        if key in GRID_RANGES:
            lo, hi = GRID_RANGES[key]
            bad = np.isfinite(g) & ((g < lo) | (g > hi))
            if is_int:
                bad |= np.isfinite(g) & (g != np.round(g))
            bad &= ok  # unknown gNBs' columns are counted as dropped already
            if bad.any():
                self.stats.dropped_measurements[f"{IGNORED}'{key}' out of range"] += int(bad.sum())
                g = np.where(bad, np.nan, g)
        elif key == "value_s":
            lim = MAX_ABS_VALUE_S[kind]
            bad = np.isfinite(g) & (np.abs(g) > lim) & ok
            if bad.any():
                self.stats.dropped_measurements[
                    f"|value_s| above {lim:g} s (implausible for {kind})"
                ] += int(bad.sum())
                g = np.where(bad, np.nan, g)
        return g

    def _grid_fast(
        self, kind: str, key: str, is_int: bool, k: int, ps: Sequence[_Pending]
    ) -> tuple[NDArray[np.float64], bool, int] | None:
        """Stack field ``key`` of windows that all list the deployment's gNBs in order, at once.

        Returns one ``[b, K, N]`` array, True (present), and the count of NaN/inf written as
        numbers; None (nothing counted) unless every window carries it as K lists of N JSON
        numbers or null.
        """
        got = _stacked_grid([p.msg.get(key) for p in ps], k, len(self._ids))
        if got is None:
            return None
        full, values = got
        nonfinite = _n_nonfinite(full, values, self._all_known)
        return self._drop_out_of_range(kind, key, is_int, full, self._all_known), True, nonfinite

    def _grid_flat(
        self, kind: str, key: str, is_int: bool, k: int, ps: Sequence[_Pending]
    ) -> tuple[NDArray[np.float64], bool, int] | None:
        """Stack field ``key`` of flat windows (:func:`checked_wire`) in the deployment's order.

        The same array and counts as :meth:`_grid_fast` of the nested form, without building it:
        one float array of every window's flat list, the missing entries (``key_missing``) set to
        NaN by index; not present when no window carries it. None (nothing counted) unless every
        window carries the field or none does, and all its entries are JSON numbers or null.
        """
        n = len(self._ids)
        size = k * n
        fields: list[Any] = [p.msg.get(key) for p in ps]
        kinds = set(map(type, fields))
        if kinds == {type(None)}:  # no window carries it (an optional field)
            return np.full((len(ps), k, n), np.nan), False, 0
        if kinds != {list} or set(map(len, fields)) != {size}:
            return None
        values = list(itertools.chain.from_iterable(fields))
        types = set(map(type, values))
        if not types <= NUMBER_TYPES:
            return None
        b = len(ps)
        try:
            full = np.array(values, dtype=np.float64).reshape(b, size)
        except (TypeError, ValueError, OverflowError):  # an int beyond the float range
            return None
        misses = [p.msg.get(key + MISSING_SUFFIX) or () for p in ps]
        missing = np.zeros((b, size), dtype=bool)
        rows = [i for i, m in enumerate(misses) if m]
        if rows:
            lengths = [len(misses[i]) for i in rows]
            cols = np.fromiter(
                itertools.chain.from_iterable(misses[i] for i in rows), np.int64, sum(lengths)
            )
            missing[np.repeat(rows, lengths), cols] = True
        # NaN/inf written as numbers where reported; null (None -> NaN) is not counted
        bad = ~np.isfinite(full) & ~missing
        nonfinite = int(np.count_nonzero(bad))
        if nonfinite and type(None) in types:
            nulls = np.fromiter((v is None for v in values), bool, len(values)).reshape(b, size)
            nonfinite -= int(np.count_nonzero(nulls & ~missing))
        full[missing] = np.nan
        grid = full.reshape(b, k, n)
        return self._drop_out_of_range(kind, key, is_int, grid, self._all_known), True, nonfinite

    def _grid_slow(
        self, kind: str, key: str, is_int: bool, k: int, ps: Sequence[_Pending], n: int
    ) -> tuple[NDArray[np.float64], bool, int]:
        """Stack field ``key`` window by window.

        Any gNB columns; raises naming message and field when malformed. Returns the ``[b, K, n]``
        array (``n`` batch columns), whether any window carries the field, and the count of
        NaN/inf written as numbers in the known gNBs' columns.
        """
        b = len(ps)
        full = np.full((b, k, n), np.nan)
        present = False
        nonfinite = 0
        for i, p in enumerate(ps):
            rows = p.msg.get(key)
            if rows is None:
                continue
            got = _stacked_grid([rows], k, len(p.cols))
            if got is None:
                where = Where(self.source, self.topic, p.index)
                raise where.error(f"field '{key}' {_grid_problem(rows, k, len(p.cols))}")
            g, values = got[0][0], got[1]
            ok = p.cols >= 0
            nonfinite += _n_nonfinite(g, values, ok)
            g = self._drop_out_of_range(kind, key, is_int, g, ok)
            full[i][:, p.cols[ok]] = g[:, ok]
            present = True
        return full, present, nonfinite

    def _int_rows(self, ps: Sequence[_Pending], key: str, k: int, hi: int) -> NDArray[np.int64]:
        """Return the optional [K] small-integer field ``key`` (SFN, slot) of ``ps`` as [b, K].

        -1 where unknown. Flat windows that all carry it as K JSON integers (or all lack it) are
        converted at once, with the counts :meth:`_int_row` of each would give; else window by
        window.
        """
        b = len(ps)
        if self.fast_path and all(p.flat for p in ps):
            rows: list[Any] = [p.msg.get(key) for p in ps]
            kinds = set(map(type, rows))
            if kinds == {type(None)}:
                return np.full((b, k), -1, dtype=np.int64)
            same = kinds == {list} and set(map(len, rows)) == {k}
            values = list(itertools.chain.from_iterable(rows)) if same else []
            if same and set(map(type, values)) == _INT:
                try:
                    a = np.array(values, dtype=np.int64).reshape(b, k)
                except OverflowError:  # beyond 64 bits: out of range, window by window
                    a = None
                if a is not None:
                    bad = (a < 0) | (a > hi)
                    for i, miss in enumerate(p.msg.get(key + MISSING_SUFFIX) for p in ps):
                        if miss:  # the unknown entries (checked indices): -1, not counted
                            a[i, miss] = -1
                            bad[i, miss] = False
                    n_bad = int(np.count_nonzero(bad))
                    if n_bad:
                        self.stats.dropped_measurements[
                            f"{IGNORED}'{key}' not an integer in 0..{hi}"
                        ] += n_bad
                        a[bad] = -1
                    return a
        return np.array(
            [self._int_row(self._short_row(p, key, k), k, key, hi) for p in ps], dtype=np.int64
        ).reshape(b, k)

    def _int_row(self, row: Any, k: int, key: str, hi: int) -> list[int]:
        """Read an optional [K] list of small integers (SFN, slot); -1 where unknown.

        A malformed one is ignored and counted.
        """
        if row is None:
            return [-1] * k
        if not isinstance(row, list) or len(row) != k:
            self.stats.dropped_measurements[f"{IGNORED}'{key}' is not a list of {k} entries"] += k
            return [-1] * k
        out = [
            v if isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= hi else -1
            for v in row
        ]
        bad = sum(1 for v, o in zip(row, out, strict=True) if o < 0 and v is not None)
        if bad:
            self.stats.dropped_measurements[f"{IGNORED}'{key}' not an integer in 0..{hi}"] += bad
        return out
