"""``tdoa denoise`` and ``tdoa report`` of two revisions, and the I/O floor, in one run.

    python benchmarks/side_by_side.py INPUT.mcap [--old REV] [--repeat 2] [--work DIR]

``REV`` (default ``HEAD~1``) is exported with ``git archive`` into ``WORK/old`` and run with this
interpreter (``PYTHONPATH``), so both revisions share the installed libraries; the working tree
is the new one. Per repeat, in this order: old denoise, new denoise, ``io_floor.py`` (stdlib
floor, template: the new denoise's output), old report, new report (each report on its own
revision's denoise output, ``--format json`` to a file), run in ``WORK`` so that neither
revision's folder comes first on ``sys.path`` by accident. Every figure is a child process under
``os.wait4`` (wall, CPU, peak RSS); the median of the repeats is kept (and each repeat's
figures). The machine is shared: the figures are printed with the load average before and
after, and the ratios (old / new, new / floor, per repeat and of the medians) are the result.
Prints one JSON line after each repeat (the figures so far; the last line is the result).

``--report-only``: ``tdoa report`` alone, both revisions on the *same* annotated log (the new
revision's ``tdoa denoise`` of INPUT, made once and not timed, or INPUT itself with
``--annotated``): per repeat old report, new report; the result is their CPU and wall ratio.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import REPO, WORK, check, child_json, emit, python_child, run_child


def _export(rev: str, dest: Path) -> None:
    dest.mkdir(parents=True, exist_ok=True)
    tar = subprocess.run(
        ["git", "-C", str(REPO), "archive", rev, "tdoa_cli", "schemas"],
        check=True,
        capture_output=True,
    ).stdout
    subprocess.run(["tar", "-x", "-C", str(dest)], input=tar, check=True)
    # the package maps tdoa_cli.schemas to schemas/ at install time: do the same here
    schemas = dest / "tdoa_cli" / "schemas"
    if not schemas.exists():
        schemas.symlink_to(dest / "schemas")


def _fig(res: Any) -> dict[str, float]:
    return {"wall_s": res.wall_s, "cpu_s": res.cpu_s, "max_rss_mib": res.max_rss_mib}


def _median(rows: list[dict[str, float]]) -> dict[str, float]:
    return {k: statistics.median(r[k] for r in rows) for k in rows[0]}


def _ratios(d_old: Any, d_new: Any, floor: Any, p_old: Any, p_new: Any) -> dict[str, float]:
    return {
        "denoise_old_over_new_cpu": d_old["cpu_s"] / d_new["cpu_s"],
        "denoise_new_over_floor_cpu": d_new["cpu_s"] / floor["floor_cpu_s"],
        "denoise_new_over_floor_wall": d_new["wall_s"] / floor["floor_s"],
        "report_old_over_new_cpu": p_old["cpu_s"] / p_new["cpu_s"],
        "report_old_over_new_wall": p_old["wall_s"] / p_new["wall_s"],
    }


def _report_only(
    a: argparse.Namespace, work: Path, tdoa: list[str], env_old: Any, env_new: Any
) -> None:
    """Old and new ``tdoa report`` on one annotated log, ``a.repeat`` times (see the top)."""
    log = Path(a.input)
    if not a.annotated:
        log = work / "den-report.mcap"
        cmd = [*tdoa, "denoise", a.input, "-o", str(log), "--force"]
        check(run_child(cmd, env=env_new, cwd=work), "denoise (untimed)")
    r: dict[str, Any] = {"old": a.old, "mode": "report-only", "log": str(log)}
    r["load_before"] = os.getloadavg()
    figs: dict[str, list[dict[str, float]]] = {"report_old": [], "report_new": []}
    per_repeat: list[dict[str, float]] = []
    for rep in range(a.repeat):
        for side, env in (("old", env_old), ("new", env_new)):
            cmd = [*tdoa, "report", str(log), "--format", "json"]
            cmd += ["-o", str(work / f"report-{side}.json"), "--force"]
            res = check(run_child(cmd, env=env, cwd=work), f"report {side}")
            figs[f"report_{side}"].append(_fig(res))
        o, n = figs["report_old"][-1], figs["report_new"][-1]
        per_repeat.append(
            {
                "report_old_over_new_cpu": o["cpu_s"] / n["cpu_s"],
                "report_old_over_new_wall": o["wall_s"] / n["wall_s"],
            }
        )
        med = {k: _median(v) for k, v in figs.items()}
        out_r = dict(r)
        out_r.update(med)
        out_r["repeats_done"] = rep + 1
        out_r["per_repeat"] = per_repeat
        out_r["all"] = figs
        out_r["load_after"] = os.getloadavg()
        out_r["report_old_over_new_cpu"] = (
            med["report_old"]["cpu_s"] / med["report_new"]["cpu_s"]
        )
        out_r["report_old_over_new_wall"] = (
            med["report_old"]["wall_s"] / med["report_new"]["wall_s"]
        )
        emit(out_r)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("input")
    ap.add_argument("--old", default="HEAD~1")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--work", default=str(WORK / "side"))
    ap.add_argument("--windows", type=int, default=0, help="windows of INPUT (for windows/s)")
    ap.add_argument("--report-only", action="store_true", help="time tdoa report alone")
    ap.add_argument(
        "--annotated", action="store_true", help="INPUT is already annotated (--report-only)"
    )
    a = ap.parse_args()
    work = Path(a.work).resolve()
    a.input = str(Path(a.input).resolve())
    old_root = work / "old"
    _export(a.old, old_root)
    env_old = {**os.environ, "PYTHONPATH": str(old_root)}
    env_new = {**os.environ, "PYTHONPATH": str(REPO)}
    tdoa = [sys.executable, "-m", "tdoa_cli", "-q"]
    if a.report_only:
        _report_only(a, work, tdoa, env_old, env_new)
        return
    r: dict[str, Any] = {"old": a.old, "load_before": os.getloadavg()}
    names = ("denoise_old", "denoise_new", "report_old", "report_new")
    figs: dict[str, list[dict[str, float]]] = {k: [] for k in names}
    floors: list[dict[str, Any]] = []
    per_repeat: list[dict[str, float]] = []
    for rep in range(a.repeat):
        for side, env in (("old", env_old), ("new", env_new)):
            out = work / f"den-{side}.mcap"
            cmd = [*tdoa, "denoise", a.input, "-o", str(out), "--force"]
            res = check(run_child(cmd, env=env, cwd=work), f"denoise {side}")
            figs[f"denoise_{side}"].append(_fig(res))
        res = check(
            run_child(
                python_child(
                    "io_floor.py", a.input, str(work / "den-new.mcap"), str(work / "floor.mcap")
                )
            ),
            "io_floor",
        )
        floors.append(child_json(res))
        for side, env in (("old", env_old), ("new", env_new)):
            cmd = [*tdoa, "report", str(work / f"den-{side}.mcap"), "--format", "json"]
            cmd += ["-o", str(work / f"report-{side}.json"), "--force"]
            res = check(run_child(cmd, env=env, cwd=work), f"report {side}")
            figs[f"report_{side}"].append(_fig(res))
        per_repeat.append(
            _ratios(*(figs[k][-1] for k in ("denoise_old", "denoise_new")), floors[-1],
                    *(figs[k][-1] for k in ("report_old", "report_new")))
        )
        med = {k: _median(v) for k, v in figs.items()}
        floor = {
            k: statistics.median(f[k] for f in floors)
            for k in ("floor_s", "floor_cpu_s", "encode_s", "decode_s")
            if k in floors[0]
        }
        out_r = dict(r)
        out_r.update(med)
        out_r["floor"] = {**floors[-1], **floor}
        out_r["repeats_done"] = rep + 1
        out_r["per_repeat"] = per_repeat
        out_r["all"] = figs
        out_r["load_after"] = os.getloadavg()
        out_r.update(
            _ratios(med["denoise_old"], med["denoise_new"], floor, med["report_old"],
                    med["report_new"])
        )
        windows = a.windows
        if windows:
            out_r["denoise_new_windows_per_cpu_s"] = windows / med["denoise_new"]["cpu_s"]
            out_r["denoise_new_windows_per_wall_s"] = windows / med["denoise_new"]["wall_s"]
        emit(out_r)


if __name__ == "__main__":
    main()
