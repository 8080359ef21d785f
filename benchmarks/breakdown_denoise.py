"""Where the time of ``tdoa denoise`` goes, without a profiler's distortion: the library call
:func:`tdoa_cli.analysis.denoise.denoise` with a few functions wrapped by wall-clock timers.

    python benchmarks/breakdown_denoise.py INPUT.mcap OUTPUT.mcap [--filter ages]

Phases (exclusive where nested, see ``EXCLUSIVE``): reading records (``InputLog.records`` minus
what the callers do between yields is not separable, so ``read`` is the whole
``read_segments`` generator minus JSON decoding and batch assembly), ``json_decode``
(``stream._json``), ``assemble`` (``WindowAssembler.add_window`` + ``flush``), ``pipeline``
(``prepare``, ``run_chain``, ``position_bounds``), ``build`` (message dicts), ``encode``
(``encode_messages`` of the added messages), ``write`` (``OutputLog.copy_merged`` and
``write_many``, older trees ``write_raw``: the ``mcap`` writer
incl. compression and the copied messages), ``copy`` (``OutputLog.copy_record``: in older
trees every input record, now only the records other than messages), ``commit`` (finish, fsync,
rename).
Prints one JSON line of seconds per phase and the total.
"""

from __future__ import annotations

import argparse
import functools
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit

import tdoa_cli.analysis.denoise as A
import tdoa_cli.io.codec as C
import tdoa_cli.io.logio as L
import tdoa_cli.io.stream as ST
from tdoa_cli.estimation.pipeline import make_chain

T: dict[str, float] = defaultdict(float)
_stack: list[str] = []


def timed(phase: str, fn: Any) -> Any:
    """Wrap ``fn`` so its time counts for ``phase`` and not for an enclosing timed phase."""

    @functools.wraps(fn)
    def wrapper(*a: Any, **k: Any) -> Any:
        _stack.append(phase)
        t0 = time.perf_counter()
        try:
            return fn(*a, **k)
        finally:
            dt = time.perf_counter() - t0
            _stack.pop()
            T[phase] += dt
            if _stack:
                T[_stack[-1]] -= dt  # exclusive times

    return wrapper


def install() -> None:
    ST._json = timed("json_decode", ST._json)
    C.WindowAssembler.add_window = timed("assemble", C.WindowAssembler.add_window)
    C.WindowAssembler.flush = timed("assemble", C.WindowAssembler.flush)
    C.WindowAssembler.add_truth = timed("assemble", C.WindowAssembler.add_truth)
    for name in ("prepare", "run_chain", "position_bounds"):
        setattr(A, name, timed("pipeline", getattr(A, name)))
    for name in ("estimates_to_msgs", "errors_to_msgs"):
        setattr(A, name, timed("build", getattr(A, name)))
    for name in ("pose_in_frame_batch", "location_fix_batch", "gnb_scene_update"):
        setattr(A.foxglove, name, timed("build", getattr(A.foxglove, name)))
    # writing: the merged runs of copied and added messages (copy_merged, write_many), or,
    # in older trees, write_raw per added message and copy_record per input record
    for name in ("copy_merged", "write_many", "write_raw", "copy_record"):
        if hasattr(L.OutputLog, name):
            phase = "copy" if name == "copy_record" else "write"
            setattr(L.OutputLog, name, timed(phase, getattr(L.OutputLog, name)))
    L.OutputLog.commit = timed("commit", L.OutputLog.commit)
    # encoding: whatever the annotator uses to turn message dicts into bytes
    for name in ("encode_messages", "encode_message"):
        if hasattr(A, name):
            setattr(A, name, timed("encode", getattr(A, name)))
    ST.read_segments = timed("read", ST.read_segments)
    A.read_segments = ST.read_segments


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("input")
    ap.add_argument("output")
    ap.add_argument("--filter", default="ages")
    a = ap.parse_args()
    install()
    opts = A.DenoiseOptions(chains=[make_chain([(a.filter, {})])])
    t0 = time.perf_counter()
    # read_segments is a generator: its body runs inside next(), which the wrapper does not
    # see; time the generator's steps instead
    orig = ST.read_segments.__wrapped__

    def gen(*args: Any, **kw: Any) -> Any:
        it = orig(*args, **kw)
        while True:
            _stack.append("read")
            t1 = time.perf_counter()
            try:
                seg = next(it)
            except StopIteration:
                return
            finally:
                dt = time.perf_counter() - t1
                _stack.pop()
                T["read"] += dt
            yield seg

    A.read_segments = gen
    res = A.denoise(a.input, a.output, opts, force=True)
    total = time.perf_counter() - t0
    phases = {k: round(v, 3) for k, v in sorted(T.items())}
    phases["other"] = round(total - sum(T.values()), 3)
    emit({"windows": res.windows, "total_s": total, "phases_s": phases})


if __name__ == "__main__":
    main()
