"""``tdoa denoise --estimator track`` against ``tdoa denoise -f ages`` on one log, in one run.

``python benchmarks/track_speed.py [--windows 100000] [--repeat 1] [--log PATH]``: simulates the
benchmark log (``tdoa simulate --windows N -k 5 --gnbs 8 --seed 1``, as ``benchmarks/run.py``)
unless ``--log`` names one, then runs the two commands alternately ``--repeat`` times and prints
the CPU and wall time of each, the ratios track / ages of the best runs, the medians, and the
ratio of each pair of runs (the target of issue 16: <= 1.5).
docs/benchmarks.md records the figures.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
from pathlib import Path

from _common import run_child

TDOA = [sys.executable, "-m", "tdoa_cli", "-q"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--windows", type=int, default=100_000)
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--log", type=Path, default=None)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        log = a.log
        if log is None:
            log = Path(tmp) / "big.mcap"
            sim = [*TDOA, "simulate", "--windows", str(a.windows), "-k", "5", "--gnbs", "8"]
            r = run_child([*sim, "--seed", "1", "-o", str(log), "--force"])
            if r.returncode:
                raise SystemExit(f"simulate failed: {r.stderr.strip()}")
        runs = {
            "ages": [*TDOA, "denoise", str(log), "-f", "ages"],
            "track": [*TDOA, "denoise", str(log), "--estimator", "track"],
        }
        times: dict[str, list[tuple[float, float]]] = {k: [] for k in runs}
        for _ in range(a.repeat):
            for name, cmd in runs.items():
                out = Path(tmp) / f"{name}.mcap"
                r = run_child([*cmd, "-o", str(out), "--force"])
                if r.returncode not in (0, 3):
                    raise SystemExit(f"{name} failed: {r.stderr.strip()}")
                times[name].append((r.cpu_s, r.wall_s))
                print(f"{name}: {r.cpu_s:.1f} s CPU, {r.wall_s:.1f} s wall", flush=True)
        best = {k: (min(c for c, _ in v), min(w for _, w in v)) for k, v in times.items()}
        print(
            f"best of {a.repeat}: ages {best['ages'][0]:.1f} s CPU / {best['ages'][1]:.1f} s wall, "
            f"track {best['track'][0]:.1f} s CPU / {best['track'][1]:.1f} s wall; "
            f"track/ages {best['track'][0] / best['ages'][0]:.2f}x CPU, "
            f"{best['track'][1] / best['ages'][1]:.2f}x wall"
        )
        pairs = [t[0] / g[0] for g, t in zip(times["ages"], times["track"], strict=True)]
        med = {k: statistics.median(c for c, _ in v) for k, v in times.items()}
        print(
            f"median of {a.repeat}: ages {med['ages']:.1f} s CPU, track {med['track']:.1f} s CPU, "
            f"track/ages {med['track'] / med['ages']:.2f}x CPU; each pair "
            + ", ".join(f"{x:.2f}" for x in pairs)
            + f" (median {statistics.median(pairs):.2f})"
        )


if __name__ == "__main__":
    main()
