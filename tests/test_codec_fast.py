"""The vectorised stacking of ``codec.WindowAssembler`` against its per-window path.

``WindowAssembler.fast_path`` off runs only the per-window path (the reference: it checks every
message on its own and names message and field on failure). Both must give the same batches
(every array, NaN-aware, same dtype), the same ``DecodeStats`` (every count and reason) and the
same error message, on the sample logs, on the bad-value cases of ``tests/test_reliability.py``
and on seeded random damage.
"""

from __future__ import annotations

import dataclasses
import json
import pickle
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner
from mcap.records import Message
from test_reliability import BAD_VALUES, legacy_form

from tdoa_cli.cli.main import main
from tdoa_cli.errors import LogFormatError
from tdoa_cli.io.codec import GRID_FIELDS, DecodeStats, Where, WindowAssembler, msg_to_deployment
from tdoa_cli.io.logio import open_input
from tdoa_cli.io.stream import LogSummary, read_segments
from tdoa_cli.model.batch import Deployment, WindowBatch

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = sorted((ROOT / "sample_logs").glob("*.mcap"))
M, D, T = "/tdoa/measurements", "/tdoa/deployment", "/tdoa/truth"
GRID_KEYS = ["value_s", *(key for key, _, _ in GRID_FIELDS)]


def assert_same_batches(got: list[WindowBatch], ref: list[WindowBatch]) -> None:
    assert len(got) == len(ref)
    for g, r in zip(got, ref, strict=True):
        for f in dataclasses.fields(WindowBatch):
            u, v = getattr(g, f.name), getattr(r, f.name)
            if isinstance(u, np.ndarray) or isinstance(v, np.ndarray):
                assert isinstance(u, np.ndarray) and isinstance(v, np.ndarray), f.name
                assert u.dtype == v.dtype and u.shape == v.shape, f.name
                assert np.array_equal(u, v, equal_nan=u.dtype.kind == "f"), f.name
            else:
                assert u == v, f.name


def clone(x: Any) -> Any:
    """A deep copy of a (possibly damaged) decoded JSON value, as ``copy.deepcopy`` gives it
    (an object held twice stays shared), through pickle: on 16 windows of a sample log 0.60 ms,
    against 0.92 ms for copying the lists and dicts in Python and 2.8 ms for ``copy.deepcopy``."""
    return pickle.loads(pickle.dumps(x, protocol=pickle.HIGHEST_PROTOCOL))


def stats_items(s: DecodeStats) -> tuple[int, list[tuple[str, int]], list[tuple[str, int]]]:
    """Every count with its reason (a zero count would show in ``describe``: compared too)."""
    return s.windows, sorted(s.skipped.items()), sorted(s.dropped_measurements.items())


# --------------------------------------------------------------------------------------------
# (a) the sample logs, through the streaming reader
# --------------------------------------------------------------------------------------------
def decode_log(
    path: Path, fast: bool, monkeypatch: pytest.MonkeyPatch, batch_windows: int
) -> tuple[list[WindowBatch], DecodeStats]:
    monkeypatch.setattr(WindowAssembler, "fast_path", fast)
    out: list[WindowBatch] = []
    with open_input(path) as log:
        summ = LogSummary(log.name)
        for seg in read_segments(log, summary=summ, batch_windows=batch_windows):
            out.extend(seg.batches)
    return out, summ.stats


@pytest.mark.parametrize("batch_windows", [4096, 37])
@pytest.mark.parametrize("path", SAMPLES, ids=[p.name for p in SAMPLES])
def test_sample_logs_fast_equals_slow(
    path: Path, batch_windows: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    ref, ref_stats = decode_log(path, False, monkeypatch, batch_windows)
    got, got_stats = decode_log(path, True, monkeypatch, batch_windows)
    assert sum(len(b) for b in ref) > 0
    assert all(b.truth_pos_m is not None for b in ref)
    assert_same_batches(got, ref)
    assert stats_items(got_stats) == stats_items(ref_stats)


def test_fast_path_is_taken_on_the_sample_logs(monkeypatch: pytest.MonkeyPatch) -> None:
    """The sample logs are the common case: no field of theirs falls back to the slow path."""
    calls: list[str] = []
    orig = WindowAssembler._grid_slow

    def spy(self: WindowAssembler, kind: str, key: str, *args: Any) -> Any:
        calls.append(key)
        return orig(self, kind, key, *args)

    monkeypatch.setattr(WindowAssembler, "_grid_slow", spy)
    for path in SAMPLES:
        decode_log(path, True, monkeypatch, 4096)
    # fields a log does not carry (TOA: no RSTD codes) take the slow path, which skips them
    with open_input(SAMPLES[0]) as log:
        msg = next(
            json.loads(r.data)
            for r in log.records()
            if isinstance(r, Message) and log.channels[r.channel_id].topic == M
        )
    assert set(calls) <= set(GRID_KEYS) - set(msg)


def test_flat_wire_windows_are_stacked_without_the_nested_form(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Logs written by this version are in the flat wire form: no window of theirs is nested.

    The comparison with the per-window path (above) checks that the flat stacking gives the same
    batches; this checks that it is the path taken (the speed of ``denoise`` and ``report``).
    """
    nested: list[int] = []
    orig = WindowAssembler._nest

    def spy(self: WindowAssembler, ps: Any, k: int) -> None:
        nested.extend(p.index for p in ps)
        orig(self, ps, k)

    monkeypatch.setattr(WindowAssembler, "_nest", spy)
    flat_logs = 0
    for path in SAMPLES:
        with open_input(path) as log:
            first = next(
                json.loads(r.data)
                for r in log.records()
                if isinstance(r, Message) and log.channels[r.channel_id].topic == M
            )
        if first["kind"] == "pair" or any(isinstance(v, list) for v in first["value_s"]):
            continue  # pair windows stack window by window; nested: an older log
        flat_logs += 1
        nested.clear()
        batches, _ = decode_log(path, True, monkeypatch, 4096)
        assert batches and not nested, path.name
    assert flat_logs >= 2


# --------------------------------------------------------------------------------------------
# (b) bad values and random damage, straight into the assembler
# --------------------------------------------------------------------------------------------
@dataclasses.dataclass
class Sample:
    dep: Deployment
    windows: list[dict[str, Any]]
    truths: list[dict[str, Any]]


def load_sample(path: Path, limit: int = 40, *, legacy: bool = True) -> Sample:
    dep: Deployment | None = None
    wins: list[dict[str, Any]] = []
    truths: list[dict[str, Any]] = []
    with open_input(path) as log:
        for rec in log.records():
            if not isinstance(rec, Message):
                continue
            topic = log.channels[rec.channel_id].topic
            msg = json.loads(rec.data)
            if topic == D and dep is None:
                dep = msg_to_deployment(msg, Where(path.name, D, 1))
            elif topic == M and len(wins) < limit:
                wins.append(legacy_form(topic, msg) if legacy else msg)
            elif topic == T and len(truths) < limit:
                truths.append(legacy_form(topic, msg) if legacy else msg)
            if len(wins) >= limit and len(truths) >= limit:
                break
    assert dep is not None and wins and truths
    return Sample(dep, wins, truths)


@pytest.fixture(scope="module")
def samples(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Sample]:
    """The sample logs, and the simulated logs the bad-value table of ``test_reliability`` was
    written for (``rel-toa``, ``rel-rstd``: 12 windows, K = 4, 6 gNBs, seed 3)."""
    out = {p.name: load_sample(p) for p in SAMPLES}
    d = tmp_path_factory.mktemp("rel")
    for kind in ("toa", "rstd"):
        path = d / f"{kind}.mcap"
        r = CliRunner().invoke(
            main,
            [
                *("simulate", "--windows", "12", "-k", "4", "--gnbs", "6", "--kind", kind),
                *("--seed", "3", "-o", str(path)),
            ],
        )
        assert r.exit_code == 0, r.stderr
        out[f"rel-{kind}"] = load_sample(path)
    return out


Outcome = tuple[str, Any, Any]


def assemble(
    dep: Deployment,
    wins: list[Any],
    truths: list[Any],
    *,
    fast: bool,
    flushes: int = 1,
    copy: bool = True,
) -> Outcome:
    """Feed copies of the messages to an assembler; ("ok", batches, stats) or ("error", text,
    stats). ``copy=False`` hands over the messages themselves (the caller's last use of them:
    the assembler may change them)."""
    asm = WindowAssembler(dep, "f.mcap", M)
    asm.fast_path = fast
    if copy:
        wins, truths = clone(wins), clone(truths)
    out: list[WindowBatch] = []
    step = max(1, -(-len(wins) // flushes))
    try:
        for i, t in enumerate(truths):
            asm.add_truth(t, i + 1, T)
        for start in range(0, len(wins), step):
            for i, w in enumerate(wins[start : start + step], start=start):
                asm.add_window(w, i + 1)
            out.extend(asm.flush())
    except LogFormatError as err:
        return "error", str(err), stats_items(asm.stats)
    return "ok", out, stats_items(asm.stats)


def assert_same_outcome(dep: Deployment, wins: list[Any], truths: list[Any], **kw: Any) -> str:
    return same_outcome(dep, wins, truths, **kw)[0]


def same_outcome(
    dep: Deployment, wins: list[Any], truths: list[Any], *, last_use: bool = False, **kw: Any
) -> Outcome:
    """Assert that both paths give the same outcome; return the per-window path's.

    ``last_use``: the caller no longer needs the messages, so the second assembler takes them
    as they are (the first still gets copies: it must not change what the second sees)."""
    ref = assemble(dep, wins, truths, fast=False, **kw)
    got = assemble(dep, wins, truths, fast=True, copy=not last_use, **kw)
    assert got[0] == ref[0], (got[1], ref[1])
    if ref[0] == "error":
        assert got[1] == ref[1]
    else:
        assert_same_batches(got[1], ref[1])
    assert got[2] == ref[2]
    return ref


_MUTATIONS = sorted(n for n, (topic, _, _) in BAD_VALUES.items() if topic in (M, T))


@pytest.mark.parametrize("name", _MUTATIONS)
@pytest.mark.parametrize("sample", ["rel-toa", "rel-rstd", *(p.name for p in SAMPLES)])
def test_bad_values_of_the_reliability_table(
    samples: dict[str, Sample], sample: str, name: str
) -> None:
    """Each window/truth case of ``test_reliability.BAD_VALUES``, on message 3 as there."""
    topic, mutate, (how, words) = BAD_VALUES[name]
    s = samples[sample]
    wins, truths = clone(s.windows[:12]), clone(s.truths[:12])
    target = wins if topic == M else truths
    if isinstance(mutate(target[2]), bytes):
        return  # a bytes-level case (not JSON, not an object): decided before the assembler
    ref = same_outcome(s.dep, wins, truths)
    outcome = ref[0]
    if sample == "rel-toa":  # the log the table was written for: its outcome and words
        if how == "error":
            assert outcome == "error" and words in ref[1]
        else:
            assert outcome == "ok"
            assert any(words in why for why, _ in ref[2][1] + ref[2][2]), ref[2]


# values that JSON (or a damaged producer) can put in a grid cell or truth coordinate
_ODD: list[Any] = [
    float("nan"),
    float("inf"),
    -float("inf"),
    1e300,
    -1e300,
    None,
    True,
    False,
    "1e-7",
    "x",
    [1.0],
    {},
    10**400,
    -(10**400),
    2**70,
    0,
    -1,
    1.5,
    5.0,
    40,
    0.05,
    1e4,
    -1e4,
    5e-4,
    2e-3,
    2e7,
]


def _cell(rng: np.random.Generator, grid: Any) -> tuple[list[Any], int] | None:
    if not isinstance(grid, list) or not grid:
        return None
    row = grid[int(rng.integers(len(grid)))]
    if not isinstance(row, list) or not row:
        return None
    return row, int(rng.integers(len(row)))


def _odd(rng: np.random.Generator) -> Any:
    return clone(_ODD[int(rng.integers(len(_ODD)))])


def _permuted(rows: Any, perm: list[int]) -> Any:
    """The columns of a [K][N] grid in the order ``perm``; damaged rows stay as they are."""
    if not isinstance(rows, list):
        return rows
    return [
        [r[p] for p in perm] if isinstance(r, list) and len(r) == len(perm) else r for r in rows
    ]


def damage_window(rng: np.random.Generator, w: dict[str, Any], ids: list[int]) -> None:
    """One random change of a window message."""
    keys = [key for key in GRID_KEYS if key in w] or ["value_s"]
    key = keys[int(rng.integers(len(keys)))]
    what = int(rng.integers(16))
    if what <= 5:  # an odd value in one cell (the most common damage)
        c = _cell(rng, w[key])
        if c is not None:
            c[0][c[1]] = _odd(rng)
    elif what == 6:
        w[key] = [None, "x", 3, {}][int(rng.integers(4))]
    elif what == 7:
        w.pop(key)
    elif what == 8:  # a row shorter, longer, missing or not a list
        rows = w[key]
        if not isinstance(rows, list) or not rows:
            return
        j = int(rng.integers(len(rows)))
        choice = int(rng.integers(4))
        if choice <= 1 and not (isinstance(rows[j], list) and rows[j]):
            rows[j] = []
        elif choice == 0:
            rows[j].pop()
        elif choice == 1:
            rows[j].append(0.0)
        elif choice == 2:
            rows.pop(j)
        else:
            rows[j] = None
    elif what == 9:  # the gNBs in another order (consistently), or one unknown or twice
        n = len(w["dl_prs_id"])
        choice = int(rng.integers(3))
        if choice == 0:
            perm = rng.permutation(n).tolist()
            w["dl_prs_id"] = [w["dl_prs_id"][p] for p in perm]
            for g in GRID_KEYS:
                if g in w:
                    w[g] = _permuted(w[g], perm)
        elif choice == 1:
            w["dl_prs_id"][int(rng.integers(n))] = 77
        else:
            w["dl_prs_id"][int(rng.integers(n))] = w["dl_prs_id"][0]
    elif what == 10:
        w["reference_dl_prs_id"] = [99, ids[int(rng.integers(len(ids)))]][int(rng.integers(2))]
    elif what == 11:
        w["window_id"] = [0, -5, 2**70, int(w["window_id"]) + 10_000][int(rng.integers(4))]
    elif what == 12:  # fewer instances (another K group), consistently, or out of order
        if rng.integers(2) and len(w["instance_t_ns"]) > 1:
            kk = int(rng.integers(1, len(w["instance_t_ns"])))
            for g in [*GRID_KEYS, "instance_t_ns", "nr_sfn", "nr_slot"]:
                if isinstance(w.get(g), list):
                    w[g] = w[g][:kk]
        else:
            w["instance_t_ns"].reverse()
    elif what == 13:
        w["kind"] = "rstd" if w["kind"] == "toa" else "toa"
    elif what == 14:
        g = "nr_sfn" if rng.integers(2) else "nr_slot"
        if isinstance(w.get(g), list) and w[g]:
            w[g][int(rng.integers(len(w[g])))] = [5000, -1, "x", None, 1.5, True][
                int(rng.integers(6))
            ]
        else:
            w[g] = [1]
    else:  # a whole grid of odd but well-formed numbers
        if isinstance(w.get(key), list):
            w[key] = [
                [_odd(rng) if rng.random() < 0.3 else v for v in r] if isinstance(r, list) else r
                for r in w[key]
            ]


def damage_truth(rng: np.random.Generator, t: dict[str, Any]) -> None:
    """One random change of a truth message."""
    key = ["position_m", "velocity_mps", "los", "dl_prs_id"][int(rng.integers(4))]
    what = int(rng.integers(6))
    if key == "dl_prs_id":
        ids, los = t.get("dl_prs_id"), t.get("los")
        if not isinstance(ids, list) or not ids or not isinstance(los, list):
            t["dl_prs_id"] = "x"
            return
        n = len(ids)
        choice = int(rng.integers(4))
        if choice == 0:
            perm = rng.permutation(n).tolist()
            t["dl_prs_id"] = [ids[p] for p in perm]
            t["los"] = _permuted(los, perm)
        elif choice <= 1:
            t["dl_prs_id"][int(rng.integers(n))] = 77
        elif choice == 2:
            t["dl_prs_id"], t["los"] = [], [[] for _ in t["los"]]
        else:
            t["dl_prs_id"] = [None, "x", 3][int(rng.integers(3))]
    elif what <= 2:
        c = _cell(rng, t.get(key))
        if c is not None:
            c[0][c[1]] = _odd(rng)
    elif what == 3:
        t[key] = [None, "x", 3, [], {}][int(rng.integers(5))]
    elif what == 4:
        t.pop(key, None)
    else:
        rows = t.get(key)
        if isinstance(rows, list) and rows:
            j = int(rng.integers(len(rows)))
            if rng.integers(2) and isinstance(rows[j], list) and rows[j]:
                rows[j].pop()
            else:
                rows.pop(j)


@pytest.mark.slow
def test_random_damage_fast_equals_slow(samples: dict[str, Sample]) -> None:
    rng = np.random.default_rng(20261212)
    names = sorted(samples)
    seen = {"ok": 0, "error": 0}
    changed_stats = 0
    for _ in range(700):
        s = samples[names[int(rng.integers(len(names)))]]
        ids = [int(v) for v in s.dep.gnb_ids]
        b = int(rng.integers(1, min(16, len(s.windows)) + 1))
        start = int(rng.integers(0, len(s.windows) - b + 1))
        wins = clone(s.windows[start : start + b])
        truths = clone(s.truths[start : start + b])
        for _ in range(int(rng.integers(1, 4))):
            if rng.random() < 0.7:
                damage_window(rng, wins[int(rng.integers(b))], ids)
            elif rng.random() < 0.85:
                damage_truth(rng, truths[int(rng.integers(len(truths)))])
            else:
                truths.pop(int(rng.integers(len(truths))))
                if not truths:
                    break
        # some windows only with null quality fields (absent everywhere, or in some windows)
        if rng.random() < 0.1:
            key = GRID_KEYS[1 + int(rng.integers(len(GRID_KEYS) - 1))]
            for w in wins[: int(rng.integers(1, b + 1))]:
                w[key] = None
        flushes = int(rng.integers(1, 3))
        ref = same_outcome(s.dep, wins, truths, flushes=flushes, last_use=True)
        seen[ref[0]] += 1
        # the counts of an assembly that ends ok do not depend on where the flushes fall (each
        # is counted per window or per entry as it is added or stacked; a flush only groups the
        # pending windows): those of two flushes are those of one
        # (test_where_the_flushes_fall_does_not_change_the_counts)
        changed_stats += ref[0] == "ok" and bool(ref[2][1] or ref[2][2])
    # the damage reached both outcomes and the counted (not raised) cases
    assert seen["ok"] > 140 and seen["error"] > 45, seen
    assert changed_stats > 140, changed_stats


def test_where_the_flushes_fall_does_not_change_the_counts(samples: dict[str, Sample]) -> None:
    """The premise of the fuzz tests' counts: an assembly that ends ok counts the same damage in
    one flush as in two (each count is made per window or entry as it is added or stacked; a
    flush only groups the pending windows), on seeded damaged windows."""
    rng = np.random.default_rng(20261218)
    names = sorted(samples)
    compared = counted = 0
    for _ in range(150):
        s = samples[names[int(rng.integers(len(names)))]]
        ids = [int(v) for v in s.dep.gnb_ids]
        b = int(rng.integers(2, min(16, len(s.windows)) + 1))
        start = int(rng.integers(0, len(s.windows) - b + 1))
        wins = clone(s.windows[start : start + b])
        truths = clone(s.truths[start : start + b])
        for _ in range(int(rng.integers(1, 4))):
            damage_window(rng, wins[int(rng.integers(b))], ids)
        one = assemble(s.dep, wins, truths, fast=True, flushes=1)
        two = assemble(s.dep, wins, truths, fast=True, flushes=2)
        if one[0] == two[0] == "ok":
            assert one[2] == two[2]
            compared += 1
            counted += bool(one[2][1] or one[2][2])
    assert compared > 40 and counted > 20, (compared, counted)


def test_undamaged_windows_mixed_kinds_and_orders(samples: dict[str, Sample]) -> None:
    """Several (kind, K) groups in one flush; a group where one window lists its gNBs in
    another order takes the per-window path for the whole group, with the same result."""
    rng = np.random.default_rng(7)
    toa = samples["paper-20m-90kmh.mcap"]
    rstd = samples["rstd-30m-90kmh-k8.mcap"]
    assert [int(v) for v in toa.dep.gnb_ids] == [int(v) for v in rstd.dep.gnb_ids]
    wins = clone(toa.windows[:10]) + clone(rstd.windows[10:20])
    for w in wins[10:]:
        w["window_id"] += 1000
    truths = clone(toa.truths[:10])
    w = wins[3]
    perm = rng.permutation(len(w["dl_prs_id"])).tolist()
    w["dl_prs_id"] = [w["dl_prs_id"][p] for p in perm]
    for g in GRID_KEYS:
        if g in w:
            w[g] = _permuted(w[g], perm)
    assert assert_same_outcome(toa.dep, wins, truths) == "ok"
    got = assemble(toa.dep, wins, truths, fast=True)[1]
    assert sorted((b.kind, b.shape[1], len(b)) for b in got) == [("rstd", 8, 10), ("toa", 5, 10)]
    # the permuted window decodes to the same arrays as the original
    plain = assemble(toa.dep, toa.windows[:10], truths, fast=True)[1][0]
    toa_batch = next(b for b in got if b.kind == "toa")
    assert_same_batches([toa_batch], [plain])


@pytest.mark.parametrize(
    ("key", "value", "attr", "reason"),
    [
        ("value_s", float("nan"), "value_s", "non-finite value_s"),
        ("value_s", 2.0e6, "value_s", "|value_s| above 1e+06 s (implausible for toa)"),
        ("snr_db", float("inf"), "snr_db", "ignored: non-finite 'snr_db'"),
        ("timing_quality_value", 1.5, "tq_value", "ignored: 'timing_quality_value' out of range"),
        ("prs_rsrp_code", 127, "rsrp_code", "ignored: 'prs_rsrp_code' out of range"),
    ],
)
def test_one_bad_value_is_counted_once(
    samples: dict[str, Sample], key: str, value: Any, attr: str, reason: str
) -> None:
    """An oracle for the counts (not the slow path): one bad cell, one count, unknown in its
    place, every other value as in the undamaged windows."""
    s = samples["paper-20m-90kmh.mcap"]
    wins = clone(s.windows[:6])
    wins[4][key][1][2] = value
    status, batches, (_, skipped, dropped) = assemble(s.dep, wins, s.truths[:6], fast=True)
    assert status == "ok" and skipped == [] and dropped == [(reason, 1)]
    arr = getattr(batches[0], attr)
    assert not np.isfinite(arr[4, 1, 2]) if arr.dtype.kind == "f" else arr[4, 1, 2] == -1
    if attr == "value_s":
        assert not batches[0].valid[4, 1, 2]
    clean = getattr(assemble(s.dep, s.windows[:6], s.truths[:6], fast=True)[1][0], attr)
    mask = np.ones(arr.shape, dtype=bool)
    mask[4, 1, 2] = False
    assert np.array_equal(arr[mask], clean[mask], equal_nan=arr.dtype.kind == "f")


@pytest.mark.parametrize("fast", [True, False])
def test_truth_damage_that_used_to_crash_is_counted(samples: dict[str, Sample], fast: bool) -> None:
    """An integer beyond the float range in a truth position or velocity, and an LOS table
    for an empty gNB list, are ignored (counted for the first two), not an internal error."""
    s = samples["paper-20m-90kmh.mcap"]
    truths = clone(s.truths[:5])
    truths[1]["position_m"][0][0] = 10**400
    truths[2]["velocity_mps"][1][2] = -(10**400)
    truths[3]["dl_prs_id"] = []
    truths[3]["los"] = [[] for _ in truths[3]["los"]]
    status, batches, (_, skipped, dropped) = assemble(s.dep, s.windows[:5], truths, fast=fast)
    assert status == "ok" and skipped == []
    assert dropped == [
        ("ignored: truth position_m not [K][3] finite numbers within 1e+07 m", 1),
        ("ignored: truth velocity_mps not [K][3] finite numbers", 1),
    ]
    b = batches[0]
    assert b.truth_pos_m is not None and b.truth_vel_mps is not None and b.truth_los is not None
    assert np.isnan(b.truth_pos_m[1]).all() and (b.truth_los[1] == -1).all()
    assert np.isnan(b.truth_vel_mps[2]).all() and np.isfinite(b.truth_pos_m[2]).all()
    assert (b.truth_los[3] == -1).all() and (b.truth_los[[0, 2, 4]] >= 0).all()


# --------------------------------------------------------------------------------------------
# (c) random damage of the flat wire form (what this version writes), against the checks of
#     the flat form as they were before the batched checks: every field through check_flat at
#     add time (the reference), the truths nested at add time, SFN/slot window by window
# --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def flat_samples(samples: dict[str, Sample]) -> dict[str, Sample]:
    out = {}
    for p in SAMPLES:
        s = load_sample(p, legacy=False)
        if s.windows[0]["kind"] != "pair" and not isinstance(s.windows[0]["value_s"][0], list):
            out[p.name] = s
    assert len(out) >= 2
    return out


def assemble_reference(
    dep: Deployment, wins: list[Any], truths: list[Any], monkeypatch: pytest.MonkeyPatch
) -> Outcome:
    """The per-window path with every flat field checked by ``check_flat`` at add time."""
    from tdoa_cli.io.codec import common as CC
    from tdoa_cli.io.codec import windows as CW

    with monkeypatch.context() as m:
        m.setattr(CW, "_flat_candidate", lambda w, msg, key, k, n: (
            CC.check_flat(w, msg, key, k, n) is not None
        ))
        return assemble(dep, wins, truths, fast=False)


_FLAT_KEYS = [*GRID_KEYS, "nr_sfn", "nr_slot"]


def damage_flat_window(rng: np.random.Generator, w: dict[str, Any]) -> None:
    """One random change of a window message in the flat wire form."""
    keys = [key for key in _FLAT_KEYS if key in w] or ["value_s"]
    key = keys[int(rng.integers(len(keys)))]
    flat = w.get(key)
    what = int(rng.integers(10))
    if what <= 3 and isinstance(flat, list) and flat:  # an odd value in one entry
        v = _odd(rng) if key not in ("nr_sfn", "nr_slot") else [
            5000, -1, "x", None, 1.5, True, [1], 2**70, 1023, 0
        ][int(rng.integers(10))]
        flat[int(rng.integers(len(flat)))] = v
    elif what == 4:  # missing indices: odd, out of range, repeated, not a list
        size = len(flat) if isinstance(flat, list) else 1
        if isinstance(flat, list) and flat and rng.integers(2):  # an odd value, listed missing
            j = int(rng.integers(len(flat)))
            flat[j] = [-1, 5000, 2**70, None, "x", 1.5, float("nan")][int(rng.integers(7))]
            w[key + "_missing"] = [j]
            return
        w[key + "_missing"] = [
            [0], [size - 1], [size], [-1], [True], ["1"], [1.0], [0, 0], [], None, 3, [[0]],
            [2**70],
        ][int(rng.integers(13))]
    elif what == 5 and isinstance(flat, list) and flat:  # shorter or longer
        if rng.integers(2):
            flat.pop()
        else:
            flat.append(0)
    elif what == 6:
        w[key] = [None, "x", 3, {}, []][int(rng.integers(5))]
    elif what == 7:
        w.pop(key, None)
    elif what == 8 and isinstance(flat, list) and flat:  # the nested form (an older log)
        k = len(w["instance_t_ns"])
        if len(flat) % k == 0:
            n = len(flat) // k
            w[key] = [flat[i * n : (i + 1) * n] for i in range(k)]
    elif isinstance(flat, list):  # every entry odd but well formed
        w[key] = [_odd(rng) if rng.random() < 0.3 else v for v in flat]


def damage_flat_truth(rng: np.random.Generator, t: dict[str, Any]) -> None:
    """One random change of a truth message in the flat wire form."""
    key = ["position_m", "velocity_mps", "los", "los_missing", "dl_prs_id", "instance_t_ns"][
        int(rng.integers(6))
    ]
    v = t.get(key)
    what = int(rng.integers(5))
    if key == "los_missing":
        size = len(t["los"]) if isinstance(t.get("los"), list) else 1
        t[key] = [[0], [size], [-1], [True], [0, 0], None, "x", [[1]], []][int(rng.integers(9))]
    elif key == "dl_prs_id":
        t[key] = [[], "x", [3, 2, 1, 0, 4, 5, 6, 7], [0, 1]][int(rng.integers(4))]
    elif key == "instance_t_ns" and isinstance(v, list) and v:
        v.pop()
    elif what <= 1 and isinstance(v, list) and v:
        v[int(rng.integers(len(v)))] = _odd(rng) if key != "los" else [
            None, 1, "x", True, False, [True], 0.0
        ][int(rng.integers(7))]
    elif what == 2 and isinstance(v, list) and v:
        v.pop()
    elif what == 3:
        t[key] = [None, "x", 3, [], {}][int(rng.integers(5))]
    else:
        t.pop(key, None)


@pytest.mark.slow
def test_random_damage_of_the_flat_form_equals_the_reference(
    flat_samples: dict[str, Sample], monkeypatch: pytest.MonkeyPatch
) -> None:
    rng = np.random.default_rng(20261218)
    names = sorted(flat_samples)
    seen = {"ok": 0, "error": 0}
    changed = 0
    for _ in range(800):
        s = flat_samples[names[int(rng.integers(len(names)))]]
        b = int(rng.integers(1, min(16, len(s.windows)) + 1))
        start = int(rng.integers(0, len(s.windows) - b + 1))
        wins = clone(s.windows[start : start + b])
        truths = clone(s.truths[start : start + b])
        for _ in range(int(rng.integers(1, 4))):
            if rng.random() < 0.6:
                damage_flat_window(rng, wins[int(rng.integers(b))])
            else:
                damage_flat_truth(rng, truths[int(rng.integers(len(truths)))])
        ref = assemble_reference(s.dep, wins, truths, monkeypatch)
        got = assemble(s.dep, wins, truths, fast=True, copy=False)  # their last use
        assert got[0] == ref[0], (got[1], ref[1])
        if ref[0] == "error":
            assert got[1] == ref[1]
        else:
            assert_same_batches(got[1], ref[1])
        assert got[2] == ref[2]
        seen[ref[0]] += 1
        changed += ref[0] == "ok" and bool(ref[2][1] or ref[2][2])
    assert seen["ok"] > 150 and seen["error"] > 40, seen
    assert changed > 150, changed
