"""``tdoa denoise --estimator smooth`` and ``--motion-model imm`` of two source trees, side by side.

``python benchmarks/track_general.py LOG --against TREE [--repeat 2]``: runs ``tdoa denoise LOG
--estimator smooth`` and ``tdoa denoise LOG --estimator track --motion-model imm`` of this
repository and of ``TREE`` (another revision's source tree, e.g. ``mkdir /tmp/base && git archive
REV | tar -x -C /tmp/base``) alternately, ``--repeat`` times, and prints the CPU and wall time of
each run, the medians and the ratio this / against of the medians (CPU). The tracker's general
step (the IMM) and the smoother (its recording pass and the RTS pass); docs/tracking.md, Speed,
and docs/benchmarks.md record the figures. The log of those figures: ``tdoa simulate --windows
20000 -k 5 --gnbs 8 --seed 1``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
from pathlib import Path

from _common import REPO, run_child

TDOA = [sys.executable, "-m", "tdoa_cli", "-q"]
CASES = {
    "smooth": ["--estimator", "smooth"],
    "imm": ["--estimator", "track", "--motion-model", "imm"],
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("log", type=Path)
    ap.add_argument("--against", type=Path, required=True)
    ap.add_argument("--repeat", type=int, default=2)
    a = ap.parse_args()
    trees = {"against": a.against.resolve(), "this": REPO}
    times: dict[tuple[str, str], list[tuple[float, float]]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(a.repeat):
            for case, opts in CASES.items():
                for name, tree in trees.items():
                    env = dict(os.environ, PYTHONPATH=str(tree))
                    out = Path(tmp) / f"{name}-{case}.mcap"
                    cmd = [*TDOA, "denoise", str(a.log.resolve()), *opts, "-o", str(out), "--force"]
                    r = run_child(cmd, env=env, cwd=tree)  # -m: the tree's own package first
                    if r.returncode not in (0, 3):
                        raise SystemExit(f"{name} {case} failed: {r.stderr.strip()}")
                    times.setdefault((case, name), []).append((r.cpu_s, r.wall_s))
                    print(f"{case} {name}: {r.cpu_s:.1f} s CPU, {r.wall_s:.1f} s wall", flush=True)
    for case in CASES:
        med = {n: statistics.median(c for c, _ in times[(case, n)]) for n in trees}
        print(
            f"{case}: median of {a.repeat} CPU: against {med['against']:.1f} s, this "
            f"{med['this']:.1f} s; this / against {med['this'] / med['against']:.2f}"
        )


if __name__ == "__main__":
    main()
