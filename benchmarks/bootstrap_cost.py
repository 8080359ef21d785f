"""CPU seconds of the report's paired bootstrap, this tree against an older revision, one run.

    python benchmarks/bootstrap_cost.py [--old REV] [--windows 100000] [--block 2] [--repeat 3]

``REV``'s ``tdoa_cli/analysis/metrics.py`` (default ``68ccd8b``, issue 17's baseline) is loaded
from git as a module beside this tree's. Synthetic errors (seeded): a baseline with a slow
sinusoidal part and a chain at about 0.9 x it. Per repeat, in one process: the block length
(``block_length_politis_white``), the mean interval and the median interval as the old
``tdoa report`` computed them (two ``normalised_error`` calls), and both from
``normalised_errors`` (new); also the baseline against itself. CPU time of this process
(``time.process_time``, BLAS threads included); medians of the repeats; results checked equal.
Prints one JSON line.
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import REPO, emit

sys.path.insert(0, str(REPO))
from tdoa_cli.analysis import metrics as new


def _old_module(rev: str) -> Any:
    src = subprocess.run(
        ["git", "-C", str(REPO), "show", f"{rev}:tdoa_cli/analysis/metrics.py"],
        check=True,
        capture_output=True,
    ).stdout
    path = Path(tempfile.mkdtemp()) / "old_metrics.py"
    path.write_bytes(src)
    spec = importlib.util.spec_from_file_location("old_metrics", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["old_metrics"] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def _cpu(fn: Callable[[], Any]) -> tuple[float, Any]:
    t = time.process_time()
    out = fn()
    return time.process_time() - t, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old", default="68ccd8b")
    ap.add_argument("--windows", type=int, default=100_000)
    ap.add_argument("--block", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    old = _old_module(a.old)
    rng = np.random.default_rng(5)
    n = a.windows
    base = np.abs(rng.normal(3.0, 1.0, n)) + np.abs(np.sin(np.arange(n) / 30.0))
    chain = base * np.abs(rng.normal(0.9, 0.1, n))
    infl = chain - 0.9 * base
    rows: dict[str, list[float]] = {}
    kw = {"block_windows": a.block}
    for _ in range(a.repeat):
        for name, fn in (
            ("old_block_length_cpu_s", lambda: old.block_length_politis_white(infl)),
            ("new_block_length_cpu_s", lambda: new.block_length_politis_white(infl)),
        ):
            rows.setdefault(name, []).append(_cpu(fn)[0])
        for who, c, b in (("chain", chain, base), ("self", base, base.copy())):
            t_mean, o_mean = _cpu(lambda c=c, b=b: old.normalised_error(c, b, **kw))
            t_med, o_med = _cpu(
                lambda c=c, b=b: old.normalised_error(c, b, statistic="median", **kw)
            )
            t_new, (n_mean, n_med) = _cpu(
                lambda c=c, b=b: new.normalised_errors(
                    c, b, statistics=("mean", "median"), **kw
                )
            )
            if (repr(o_mean), repr(o_med)) != (repr(n_mean), repr(n_med)):
                raise SystemExit(f"results differ ({who}): {o_mean} {n_mean} {o_med} {n_med}")
            rows.setdefault(f"old_{who}_mean_cpu_s", []).append(t_mean)
            rows.setdefault(f"old_{who}_median_cpu_s", []).append(t_med)
            rows.setdefault(f"new_{who}_mean_and_median_cpu_s", []).append(t_new)
    med = {k: statistics.median(v) for k, v in rows.items()}
    out: dict[str, Any] = {"old": a.old, "windows": n, "block": a.block, "repeat": a.repeat}
    out.update(med)
    out["all"] = rows
    out["chain_old_over_new"] = (
        med["old_chain_mean_cpu_s"] + med["old_chain_median_cpu_s"]
    ) / med["new_chain_mean_and_median_cpu_s"]
    emit(out)


if __name__ == "__main__":
    main()
