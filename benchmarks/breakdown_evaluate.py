"""Where the CPU time of one deployment of the default ``tdoa evaluate`` study goes.

    python benchmarks/breakdown_evaluate.py [--deployments 3] [--first 1]

Runs deployments ``FIRST .. FIRST+N-1`` of the default study (three presets, K = 2..15, default
methods, 1000 runs: 50 deployments of 20 windows) through the study's own per-deployment
function, exactly as one worker of ``tdoa evaluate`` does, after one warm-up deployment (imports
and caches outside the figures). A few functions are wrapped by CPU-time timers
(``time.process_time``, no profiler): the simulation (``sim_block``: every block of occasions,
also the extra pass of the simulator summary the first five deployments add), the window
estimator (``window_estimator``: ``robust_solve_window``, and ``solve_window_priors`` where the
window methods are fitted in one call), the snapshot solver
(``snapshot_solver``: ``robust_solve``), the filtered-error model of the snapshot chains
(``error_model``, mostly ``filters.latest_weights``), the chains' latest estimates
(``latest_estimates``), the bounds (``bounds``: ``position_bounds``, or ``position_bounds_priors``) and the preparation
(``prepare``). The parts do not nest, except that ``sim_block`` includes the summary pass.
Prints one JSON line: CPU seconds per deployment, total and per part.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit

from tdoa_cli.analysis import study
from tdoa_cli.estimation import filters, pipeline, robust
from tdoa_cli.sim import simulator

T: dict[str, float] = defaultdict(float)


def _timed(owner: Any, name: str, part: str) -> None:
    fn = getattr(owner, name)

    def wrapper(*args: Any, **kwargs: Any) -> Any:
        t0 = time.process_time()
        try:
            return fn(*args, **kwargs)
        finally:
            T[part] += time.process_time() - t0

    setattr(owner, name, wrapper)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--deployments", type=int, default=3)
    ap.add_argument("--first", type=int, default=1)
    args = ap.parse_args()
    _timed(simulator._Generator, "block", "sim_block")
    _timed(robust, "robust_solve_window", "window_estimator")
    if hasattr(pipeline, "solve_window_priors"):  # the window methods fitted in one call
        _timed(pipeline, "solve_window_priors", "window_estimator")
    _timed(robust, "robust_solve", "snapshot_solver")
    _timed(pipeline, "filtered_error_model", "error_model")
    _timed(filters, "latest_estimates", "latest_estimates")
    for name in ("position_bounds", "position_bounds_priors"):  # whichever the tree uses
        if hasattr(study, name):
            _timed(study, name, "bounds")
    _timed(study, "prepare", "prepare")
    cfg = study.StudyConfig()
    study._run_deployment(cfg, 0)  # warm-up
    T.clear()
    t0 = time.process_time()
    for d in range(args.first, args.first + args.deployments):
        study._run_deployment(cfg, d)
    total = time.process_time() - t0
    n = args.deployments
    emit(
        {
            "deployments": n,
            "first": args.first,
            "cpu_s_per_deployment": round(total / n, 4),
            "parts_cpu_s_per_deployment": {k: round(v / n, 4) for k, v in sorted(T.items())},
            "other_cpu_s_per_deployment": round((total - sum(T.values())) / n, 4),
        }
    )


if __name__ == "__main__":
    main()
