"""The tracker's own cost per instance, in-process: ``Tracker.run`` over a log's prepared batches.

``python benchmarks/track_step.py LOG [--model cv|imm] [--no-truth] [--repeat 2]``: reads and
prepares every batch of ``LOG`` first (not timed), then runs one chain's tracker over them
``--repeat`` times and prints the best CPU time and the CPU microseconds per instance (the
posterior CRB runs along when the log has truth, as in ``denoise``). What ``track_speed.py``
measures end to end, without the reading and writing (docs/tracking.md, Speed).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from tdoa_cli.estimation import track
from tdoa_cli.estimation.pipeline import PipelineConfig, prepare, tracker_solver_kwargs
from tdoa_cli.io.logio import open_input
from tdoa_cli.io.stream import LogSummary, read_segments


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("log", type=Path)
    ap.add_argument("--model", default=track.DEFAULT_MOTION_MODEL, choices=track.MOTION_MODELS)
    ap.add_argument("--no-truth", action="store_true")
    ap.add_argument("--repeat", type=int, default=2)
    a = ap.parse_args()
    cfg = PipelineConfig()
    batches = []
    with open_input(a.log) as log:
        for seg in read_segments(log, batch_windows=4096, summary=LogSummary(log.name)):
            for batch in seg.batches:
                assert seg.deployment is not None
                batches.append((seg.deployment, batch, prepare(batch, seg.deployment, cfg)))
    best = float("inf")
    counts = None
    for _ in range(a.repeat):
        t0 = time.process_time()
        st = track.TrackState("track", track.config_for(a.model))
        for dep, batch, prep in batches:
            st.fixes(
                dep.positions_m,
                batch.kind,
                prep,
                batch.t_ns,
                batch.ref,
                tracker_solver_kwargs(dep, cfg),
                batch.pair_cols if batch.kind == "pair" else None,
                None if a.no_truth else batch.truth_pos_m,
            )
        best = min(best, time.process_time() - t0)
        counts = st.counts
    assert counts is not None
    n = counts.instances + counts.skipped_instances
    print(
        f"{a.model}: best of {a.repeat}: {best:.2f} s CPU for {n} instances "
        f"({1e6 * best / max(n, 1):.1f} us each); {counts}"
    )


if __name__ == "__main__":
    main()
