"""The default ``tdoa evaluate`` of two revisions in one run, and whether their results agree.

    python benchmarks/evaluate_side_by_side.py [--old REV] [--repeat 2] [--jobs N] [--work DIR]

``REV`` (default ``HEAD~1``) is exported with ``git archive`` into ``WORK/old`` and run with this
interpreter (``PYTHONPATH``), so both revisions share the installed libraries; the working tree
is the new one. Per repeat: old, then new ``tdoa evaluate --format json -o FILE`` (the default
study: three presets, K = 2..15, default methods, 1000 runs; default jobs unless ``--jobs``),
each a child process under ``os.wait4`` (wall, CPU of the command and its worker processes,
peak RSS), run in ``WORK``. The machine is shared: the load average is printed before and
after, the ratio old / new of the same run is the result (the best repeat of each side).

Agreement: the two JSON files compared byte for byte after removing the two lines that differ
by construction (``elapsed_s`` and ``command``); when they differ, the largest absolute and
relative difference of any number, and whether every row rounds to the same text in ``tdoa
evaluate``'s table (4 significant digits). Prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import REPO, WORK, check, emit, run_child
from side_by_side import _export

_VOLATILE = ('"elapsed_s":', '"command":')


def _best(a: dict[str, float] | None, res: Any) -> dict[str, float]:
    """The run of lower CPU time of ``a`` and ``res`` (wall, CPU, peak RSS)."""
    now = {"wall_s": res.wall_s, "cpu_s": res.cpu_s, "max_rss_mib": res.max_rss_mib}
    if a is None or now["cpu_s"] < a["cpu_s"]:
        return now
    return a


def _stable_text(path: Path) -> str:
    """The file's text without the lines that differ between any two runs."""
    lines = path.read_text().splitlines()
    return "\n".join(ln for ln in lines if not ln.strip().startswith(_VOLATILE))


def _numbers(obj: Any, prefix: str = "") -> dict[str, float]:
    out: dict[str, float] = {}
    if isinstance(obj, dict):
        for k, v in obj.items():
            out.update(_numbers(v, f"{prefix}/{k}"))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out.update(_numbers(v, f"{prefix}[{i}]"))
    elif isinstance(obj, int | float) and not isinstance(obj, bool):
        out[prefix] = float(obj)
    return out


def compare(old: Path, new: Path) -> dict[str, Any]:
    """Byte identity of the stable text, else the largest differences of the numbers."""
    if _stable_text(old) == _stable_text(new):
        return {"identical": True}
    a, b = json.loads(old.read_text()), json.loads(new.read_text())
    for d in (a, b):
        d["header"].pop("elapsed_s", None)
        d["header"].pop("command", None)
    na, nb = _numbers(a), _numbers(b)
    worst_abs, worst_rel, worst_key = 0.0, 0.0, ""
    for key in sorted(set(na) | set(nb)):
        x, y = na.get(key, math.nan), nb.get(key, math.nan)
        if x == y or (math.isnan(x) and math.isnan(y)):
            continue
        d = abs(x - y)
        rel = d / max(abs(x), abs(y), 1e-300)
        if not d <= worst_abs:
            worst_abs, worst_key = d, key
        worst_rel = max(worst_rel, rel) if math.isfinite(rel) else math.inf
    printed_same = all(
        f"{na[k]:.4g}" == f"{nb.get(k, math.nan):.4g}" for k in na if k.startswith("/rows")
    )
    return {
        "identical": False,
        "largest_abs_diff": worst_abs,
        "largest_rel_diff": worst_rel,
        "at": worst_key,
        "rows_equal_to_4_digits": printed_same,
        "same_keys": set(na) == set(nb),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old", default="HEAD~1")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--jobs", type=int, default=None, help="--jobs of both (default: theirs)")
    ap.add_argument("--work", default=str(WORK / "evaluate-side"))
    a = ap.parse_args()
    work = Path(a.work).resolve()
    old_root = work / "old"
    _export(a.old, old_root)
    envs = {
        "old": {**os.environ, "PYTHONPATH": str(old_root)},
        "new": {**os.environ, "PYTHONPATH": str(REPO)},
    }
    r: dict[str, Any] = {"old": a.old, "jobs": a.jobs, "load_before": os.getloadavg()}
    best: dict[str, Any] = {"old": None, "new": None}
    runs: dict[str, list[dict[str, float]]] = {"old": [], "new": []}
    for _ in range(a.repeat):
        for side in ("old", "new"):
            cmd = [sys.executable, "-m", "tdoa_cli", "-q", "evaluate", "--format", "json"]
            cmd += ["-o", str(work / f"evaluate-{side}.json"), "--force"]
            if a.jobs is not None:
                cmd += ["--jobs", str(a.jobs)]
            res = check(run_child(cmd, env=envs[side], cwd=work), f"evaluate {side}")
            runs[side].append({"wall_s": res.wall_s, "cpu_s": res.cpu_s})
            best[side] = _best(best[side], res)
    r["runs"] = runs
    r.update({f"evaluate_{k}": v for k, v in best.items()})
    r["load_after"] = os.getloadavg()
    r["old_over_new_cpu"] = best["old"]["cpu_s"] / best["new"]["cpu_s"]
    r["old_over_new_wall"] = best["old"]["wall_s"] / best["new"]["wall_s"]
    r["agreement"] = compare(work / "evaluate-old.json", work / "evaluate-new.json")
    emit(r)


if __name__ == "__main__":
    main()
