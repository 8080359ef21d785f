"""``tdoa.GroundTruth`` messages: encoding, and attaching them to decoded window batches.

Every check has one implementation, applied to all of a batch's truths at once when they share
the common layout (the vectorised path) and else truth by truth; both give the same arrays and
counts.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tdoa_cli.errors import LogFormatError
from tdoa_cli.io.codec.common import (
    FLAG_TYPES,
    IGNORED,
    MAX_ABS_POSITION_M,
    MISSING_SUFFIX,
    REAL_TYPES,
    DecodeStats,
    Where,
    flat_rows,
    nested_from_flat,
    time_obj,
)
from tdoa_cli.io.schema import FRAME_ID
from tdoa_cli.model.batch import Deployment, WindowBatch

POSITION_DROPPED = (
    f"{IGNORED}truth position_m not [K][3] finite numbers within {MAX_ABS_POSITION_M:g} m"
)
VELOCITY_DROPPED = f"{IGNORED}truth velocity_mps not [K][3] finite numbers"
LOS_DROPPED = f"{IGNORED}truth los malformed"


def truth_to_msgs(batch: WindowBatch, dep: Deployment) -> list[dict[str, Any]]:
    """Return one ``tdoa.GroundTruth`` dict per window (requires ``batch.truth_pos_m``).

    Positions and velocities are flat [3K], LOS flags flat [K*N] with the unknown ones listed in
    ``los_missing``.
    """
    assert batch.truth_pos_m is not None
    b = len(batch)
    pos = batch.truth_pos_m.reshape(b, -1).tolist()
    vel = batch.truth_vel_mps.reshape(b, -1).tolist() if batch.truth_vel_mps is not None else None
    los: tuple[list[Any], list[list[int] | None]] | None = None
    if batch.truth_los is not None:
        los = flat_rows(batch.truth_los == 1, batch.truth_los < 0, False)
    ids = [int(v) for v in dep.gnb_ids]
    t_list = batch.t_ns.tolist()
    wid = batch.window_id.tolist()
    out = []
    for i in range(b):
        msg: dict[str, Any] = {
            "timestamp": time_obj(t_list[i][-1]),
            "window_id": wid[i],
            "frame_id": FRAME_ID,
            "instance_t_ns": t_list[i],
            "position_m": pos[i],
            "dl_prs_id": ids,
        }
        if vel is not None:
            msg["velocity_mps"] = vel[i]
        if los is not None:
            msg["los"] = los[0][i]
            if los[1][i] is not None:
                msg["los" + MISSING_SUFFIX] = los[1][i]
        out.append(msg)
    return out


def nested_truth(msg: dict[str, Any]) -> dict[str, Any]:
    """Return ``msg`` with its flat wire form turned into the nested form of older logs.

    The positions, velocities ([3K]) and LOS flags ([K*N], ``los_missing``) become the nested
    [K][3] and [K][N] (null unknown) of older logs, which the checks below take; a flat field of
    the wrong length is left as it is (and counted as malformed there).
    """
    out = dict(msg)
    for key in ("position_m", "velocity_mps"):
        v = msg.get(key)
        if (
            isinstance(v, list)
            and v
            and not any(isinstance(x, list) for x in v)
            and len(v) % 3 == 0
        ):
            out[key] = [v[i : i + 3] for i in range(0, len(v), 3)]
    t, ids = msg.get("instance_t_ns"), msg.get("dl_prs_id")
    if isinstance(t, list) and isinstance(ids, list) and ids:
        try:
            los = nested_from_flat(Where("", "", 0), msg, "los", len(t), len(ids))
        except LogFormatError:
            los = None
        if los is not None:
            out["los"] = los
    return out


def k_by_3(values: Sequence[Any], k: int) -> tuple[NDArray[np.float64], NDArray[np.bool_]] | None:
    """Convert values that are each a [K][3] list of JSON numbers, at once.

    Returns ``(a, ok)`` with ``a`` [m, K, 3] and ``ok`` [m] (the value is finite and within
    :data:`MAX_ABS_POSITION_M`; elsewhere ``a`` holds what was written); None unless every value
    has that form.
    """
    if set(map(type, values)) != {list} or set(map(len, values)) != {k}:
        return None
    inner = list(itertools.chain.from_iterable(values))
    if set(map(type, inner)) != {list} or set(map(len, inner)) != {3}:
        return None
    flat = list(itertools.chain.from_iterable(inner))
    if not set(map(type, flat)) <= REAL_TYPES:
        return None
    try:
        a = np.array(flat, dtype=np.float64).reshape(len(values), k, 3)
    except OverflowError:  # an integer beyond the float range
        return None
    ok: NDArray[np.bool_] = np.asarray((np.abs(a) <= MAX_ABS_POSITION_M).all(axis=(1, 2)))
    return a, ok  # NaN and inf fail the comparison


def _k_by_3_into(
    out: NDArray[np.float64],
    rows: Sequence[int],
    values: Sequence[Any],
    k: int,
    fast: bool,
    stats: DecodeStats,
    reason: str,
) -> list[int]:
    """Set ``out[rows] =`` the :func:`k_by_3` of ``values``.

    All at once when ``fast`` and they all have the form, else one by one; a malformed value is
    counted under ``reason``. Returns the rows that got a value.
    """
    got = k_by_3(values, k) if fast and values else None
    if got is None:
        good: list[int] = []
        for i, value in zip(rows, values, strict=True):
            one = k_by_3([value], k)
            if one is not None and one[1][0]:
                out[i] = one[0][0]
                good.append(i)
            else:
                stats.dropped_measurements[reason] += 1
        return good
    a, ok = got
    if not ok.all():
        stats.dropped_measurements[reason] += int((~ok).sum())
    good = np.asarray(rows)[ok].tolist()
    out[good] = a[ok]
    return good


def _los_one(
    out: NDArray[np.int8], t: dict[str, Any], k: int, col: dict[int, int], stats: DecodeStats
) -> None:
    """Write one truth's LOS flags into ``out`` [K, N].

    Its gNBs are mapped by DL-PRS ID; any JSON value: null unknown, else its truth value; a
    malformed one is counted.
    """
    try:
        cols = np.array([col.get(g, -1) for g in t["dl_prs_id"]], dtype=np.int64)
        raw = np.array(
            [[-1 if x is None else int(bool(x)) for x in row] for row in t["los"]],
            dtype=np.int8,
        )
    except (TypeError, ValueError):
        raw = np.zeros((0, 0), dtype=np.int8)
    if raw.shape == (k, len(cols)):
        ok = cols >= 0
        out[:, cols[ok]] = raw[:, ok]
    else:
        stats.dropped_measurements[LOS_DROPPED] += 1


def _los_stacked(sel: Sequence[dict[str, Any]], k: int, ids: list[int]) -> NDArray[np.int8] | None:
    """Return the LOS flags [len(sel), K, N] of the truths ``sel``, all at once.

    Only when every one lists the deployment's gNBs ``ids`` in order and carries [K][N] JSON
    true/false/null; else None (nothing counted: :func:`_los_one` of each gives the same flags and
    also takes other layouts).
    """
    n = len(ids)
    if not all(t["dl_prs_id"] == ids for t in sel):
        return None
    rows: list[Any] = [t["los"] for t in sel]
    if set(map(len, rows)) != {k}:
        return None
    inner = list(itertools.chain.from_iterable(rows))
    if set(map(type, inner)) != {list} or set(map(len, inner)) != {n}:
        return None
    values = list(itertools.chain.from_iterable(inner))
    if not set(map(type, values)) <= FLAG_TYPES:
        return None
    a = np.array(values, dtype=np.float64).reshape(len(sel), k, n)  # null -> NaN
    return np.where(np.isnan(a), -1, a).astype(np.int8)


def _flat_k3(values: Sequence[Any], k: int) -> NDArray[np.float64] | None:
    """Return values that are each a flat [3K] list of JSON numbers as one [m, K, 3] array.

    None unless every one is (what :func:`nested_truth` turns into the [K][3] lists that
    :func:`k_by_3` stacks at once: the same array).
    """
    if set(map(type, values)) != {list} or set(map(len, values)) != {3 * k}:
        return None
    flat = list(itertools.chain.from_iterable(values))
    if not set(map(type, flat)) <= REAL_TYPES:
        return None
    try:
        return np.array(flat, dtype=np.float64).reshape(len(values), k, 3)
    except OverflowError:  # an integer beyond the float range
        return None


def attach_flat_truth(
    batch: WindowBatch,
    truths: Sequence[dict[str, Any] | None],
    ids: list[int],
    stats: DecodeStats,
) -> bool:
    """Attach truths in the flat wire form to ``batch`` at once, as :func:`attach_truth` would.

    ``truths`` are the messages as decoded (not :func:`nested_truth`). Only when every one is
    in the common form this version writes: positions, and the velocities of the windows with a
    usable position, flat [3K] JSON numbers; the LOS flags of those windows flat [K*N] JSON
    true/false/null over the deployment's gNBs ``ids`` in order with valid ``los_missing``
    indices, for truths of K instances. Then the same arrays and counts as :func:`attach_truth`
    of the nested truths; else False, with nothing set or counted (the caller takes that path).
    """
    b, k, n = batch.shape
    of = {i: t for i, t in enumerate(truths) if t is not None}
    if not of:
        return True
    if n == 0:  # no gNB columns: the per-truth path
        return False
    rows = list(of)
    pos_a = _flat_k3([of[i].get("position_m") for i in rows], k)
    if pos_a is None:
        return False
    ok: NDArray[np.bool_] = np.asarray((np.abs(pos_a) <= MAX_ABS_POSITION_M).all(axis=(1, 2)))
    good = np.asarray(rows)[ok].tolist()
    with_vel = [i for i in good if of[i].get("velocity_mps") is not None]
    vel_a = _flat_k3([of[i]["velocity_mps"] for i in with_vel], k) if with_vel else None
    if with_vel and vel_a is None:
        return False
    with_los = [
        i
        for i in good
        if isinstance(of[i].get("los"), list) and isinstance(of[i].get("dl_prs_id"), list)
    ]
    flags: NDArray[np.int8] | None = None
    if with_los:
        size = k * n
        sel = [of[i] for i in with_los]
        if not all(
            t["dl_prs_id"] == ids
            and isinstance(t.get("instance_t_ns"), list)
            and len(t["instance_t_ns"]) == k
            for t in sel
        ):
            return False
        los_rows = [t["los"] for t in sel]
        if set(map(len, los_rows)) != {size}:
            return False
        values = list(itertools.chain.from_iterable(los_rows))
        if not set(map(type, values)) <= FLAG_TYPES:
            return False
        misses = [t.get("los" + MISSING_SUFFIX) for t in sel]
        for miss in misses:
            if miss is not None and not (
                type(miss) is list
                and (
                    not miss
                    or (set(map(type, miss)) == {int} and min(miss) >= 0 and max(miss) < size)
                )
            ):
                return False
        a = np.array(values, dtype=np.float64).reshape(len(sel), size)  # null -> NaN
        for j, miss in enumerate(misses):
            if miss:
                a[j, miss] = np.nan
        flags = np.where(np.isnan(a), -1, a).astype(np.int8).reshape(len(sel), k, n)
    pos = np.full((b, k, 3), np.nan)
    vel = np.full((b, k, 3), np.nan)
    los = np.full((b, k, n), -1, dtype=np.int8)
    if not ok.all():
        stats.dropped_measurements[POSITION_DROPPED] += int((~ok).sum())
    pos[good] = pos_a[ok]
    if vel_a is not None:
        vok = np.asarray((np.abs(vel_a) <= MAX_ABS_POSITION_M).all(axis=(1, 2)))
        if not vok.all():
            stats.dropped_measurements[VELOCITY_DROPPED] += int((~vok).sum())
        vel[np.asarray(with_vel)[vok].tolist()] = vel_a[vok]
    if flags is not None:
        los[with_los] = flags
    batch.truth_pos_m = pos
    batch.truth_vel_mps = vel
    batch.truth_los = los
    return True


def attach_truth(
    batch: WindowBatch,
    truths: Sequence[dict[str, Any] | None],
    ids: list[int],
    stats: DecodeStats,
    *,
    fast: bool = True,
) -> None:
    """Attach the ``tdoa.GroundTruth`` messages ``truths`` to ``batch``.

    ``truths`` has one per window of ``batch``, None where a window has none, of a deployment
    with gNBs ``ids``; they give ``truth_pos_m`` and ``truth_vel_mps`` [b, K, 3] (m, m/s; NaN
    where unknown), ``truth_los`` [b, K, N] int8 (1 LOS, 0 NLOS, -1 unknown). Nothing when no window has a truth. A malformed truth value is ignored
    and counted in ``stats``; a window whose position is unusable gets no velocity or LOS either.

    With ``fast``, positions and velocities of all windows are checked and converted at once when
    each is a [K][3] list of JSON numbers, the LOS flags when every truth lists the deployment's
    gNBs in order with [K][N] flags; otherwise window by window.
    """
    b, k, n = batch.shape
    if not any(t is not None for t in truths):
        return
    pos = np.full((b, k, 3), np.nan)
    vel = np.full((b, k, 3), np.nan)
    los = np.full((b, k, n), -1, dtype=np.int8)
    of = {i: t for i, t in enumerate(truths) if t is not None}
    rows = list(of)
    good = _k_by_3_into(
        pos, rows, [of[i].get("position_m") for i in rows], k, fast, stats, POSITION_DROPPED
    )
    # velocity, of the windows with a usable position that report one
    with_vel = [i for i in good if of[i].get("velocity_mps") is not None]
    vels = [of[i]["velocity_mps"] for i in with_vel]
    _k_by_3_into(vel, with_vel, vels, k, fast, stats, VELOCITY_DROPPED)
    # LOS flags, of the windows with a usable position that report them
    with_los = [
        i
        for i in good
        if isinstance(of[i].get("los"), list) and isinstance(of[i].get("dl_prs_id"), list)
    ]
    sel = [of[i] for i in with_los]
    flags = _los_stacked(sel, k, ids) if fast and sel else None
    if flags is None:
        col = {gid: j for j, gid in enumerate(ids)}
        for i, t in zip(with_los, sel, strict=True):
            _los_one(los[i], t, k, col, stats)
    else:
        los[with_los] = flags
    batch.truth_pos_m = pos
    batch.truth_vel_mps = vel
    batch.truth_los = los
