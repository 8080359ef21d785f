"""The tracker's own cost per instance, in-process: ``Tracker.run`` over a log's prepared batches.

``python benchmarks/track_step.py LOG [--model cv|imm] [--no-truth] [--repeat 2]
[--against TRACK_PY]``: reads and prepares every batch of ``LOG`` first (not timed), then runs
one chain's tracker over them ``--repeat`` times and prints the best and the median CPU time and
the CPU microseconds per instance (the posterior CRB runs along when the log has truth, as in
``denoise``). What ``track_speed.py`` measures end to end, without the reading and writing
(docs/tracking.md, Speed). ``--against``: another revision's ``tdoa_cli/estimation/track.py``
(e.g. ``git show REV:tdoa_cli/estimation/track.py > /tmp/old_track.py``), loaded as a module of
its own and run alternately with this one over the same batches; both are printed, with the
ratio of the medians.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import load_module

from tdoa_cli.estimation import track
from tdoa_cli.estimation.pipeline import PipelineConfig, prepare, tracker_inputs
from tdoa_cli.io.logio import open_input
from tdoa_cli.io.stream import LogSummary, read_segments


def _once(mod: Any, batches: list[Any], cfg: PipelineConfig, model: str, truth: bool) -> Any:
    """Run one tracker of ``mod`` over the batches; return (CPU s, counts)."""
    t0 = time.process_time()
    st = mod.TrackState("track", mod.config_for(model))
    for dep, batch, prep in batches:
        st.fixes(*tracker_inputs(batch, dep, cfg, prep)[:-1], batch.truth_pos_m if truth else None)
    return time.process_time() - t0, st.counts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("log", type=Path)
    ap.add_argument("--model", default=track.DEFAULT_MOTION_MODEL, choices=track.MOTION_MODELS)
    ap.add_argument("--no-truth", action="store_true")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--against", type=Path, default=None)
    a = ap.parse_args()
    cfg = PipelineConfig()
    batches = []
    with open_input(a.log) as log:
        for seg in read_segments(log, batch_windows=4096, summary=LogSummary(log.name)):
            for batch in seg.batches:
                assert seg.deployment is not None
                batches.append((seg.deployment, batch, prepare(batch, seg.deployment, cfg)))
    mods: dict[str, Any] = {"this": track}
    if a.against is not None:
        mods = {"against": load_module(a.against, "track_against"), "this": track}
    times: dict[str, list[float]] = {k: [] for k in mods}
    counts: dict[str, Any] = {}
    for _ in range(a.repeat):
        for name, mod in mods.items():
            cpu, counts[name] = _once(mod, batches, cfg, a.model, not a.no_truth)
            times[name].append(cpu)
    n = sum(int(b.t_ns.size) for _, b, _ in batches)
    for name, v in times.items():
        best, med = min(v), statistics.median(v)
        print(
            f"{name} {a.model}: {a.repeat} runs, best {best:.2f} s, median {med:.2f} s CPU for "
            f"{n} instances ({1e6 * best / max(n, 1):.1f} / {1e6 * med / max(n, 1):.1f} us "
            f"each); {counts[name]}"
        )
    if a.against is not None:
        ratio = statistics.median(times["this"]) / statistics.median(times["against"])
        print(f"this / against (medians): {ratio:.3f}")


if __name__ == "__main__":
    main()
