"""CPU seconds per test, per file and per pytest-xdist worker (docs/testing.md, "Where the time goes").

As a pytest plugin it records, for every test (set-up, call and tear-down together), the CPU time
(user + system) of the pytest process and of the child processes it waited for in that time
(``resource.getrusage``: ``RUSAGE_SELF`` and ``RUSAGE_CHILDREN``), and writes one JSON file per
process into ``$TDOA_CPU_DIR`` (default ``pytest-cpu``)::

    TDOA_CPU_DIR=/tmp/cpu python -m pytest -q -p no:cacheprovider -p tools.pytest_cpu -n 2 --dist loadfile
    python tools/pytest_cpu.py /tmp/cpu          # the summary

CPU time, unlike wall time, hardly depends on what else the machine runs, so runs on a shared
machine can be compared. The projected wall time of the run on two free cores is the larger of
the two workers' sums (each worker runs on one core), plus the collection that every worker
does before its first test (reported as the process's CPU outside its tests).

A child's CPU counts when it is waited for: a process left to a later test (a cluster torn down
at the end of a module) is counted in that test.
"""

from __future__ import annotations

import json
import os
import resource
import sys
import time
from collections import defaultdict
from collections.abc import Generator
from pathlib import Path
from typing import Any

import pytest

_ROWS: list[tuple[str, float, float, float]] = []


def _cpu() -> tuple[float, float]:
    me = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime, kids.ru_utime + kids.ru_stime


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None) -> Generator[None, None, None]:
    """Record the test's own and its children's CPU seconds, and its wall seconds."""
    own0, kids0 = _cpu()
    t0 = time.monotonic()
    yield
    own1, kids1 = _cpu()
    _ROWS.append((item.nodeid, own1 - own0, kids1 - kids0, time.monotonic() - t0))


def pytest_sessionfinish(session: pytest.Session) -> None:
    """Write this process's rows (one file per xdist worker; ``main`` without xdist)."""
    if not _ROWS:  # the xdist controller runs no test
        return
    out = Path(os.environ.get("TDOA_CPU_DIR", "pytest-cpu"))
    out.mkdir(parents=True, exist_ok=True)
    own, kids = _cpu()
    name = os.environ.get("PYTEST_XDIST_WORKER", "main")
    (out / f"{name}.json").write_text(
        json.dumps({"rows": _ROWS, "process_own_s": own, "process_children_s": kids})
    )


def summary(folder: Path, top: int = 25) -> str:
    """The per-worker, per-file and per-test CPU seconds of a run, as text."""
    lines = []
    files: dict[str, list[Any]] = defaultdict(lambda: [0.0, 0.0, 0, set()])
    tests = []
    totals = {}
    for path in sorted(folder.glob("*.json")):
        data = json.loads(path.read_text())
        rows = data["rows"]
        in_tests = sum(r[1] + r[2] for r in rows)
        outside = data["process_own_s"] + data["process_children_s"] - in_tests
        totals[path.stem] = (in_tests, outside, len(rows))
        for nodeid, own, kids, _wall in rows:
            f = files[nodeid.split("::", 1)[0]]
            f[0] += own
            f[1] += kids
            f[2] += 1
            f[3].add(path.stem)
            tests.append((own + kids, own, kids, nodeid))
    for name, (in_tests, outside, n) in totals.items():
        lines.append(
            f"{name}: {n} tests, {in_tests:.1f} CPU-s in tests, {outside:.1f} CPU-s outside "
            f"them (collection, start-up), {in_tests + outside:.1f} in all"
        )
    if totals:
        worst = max(a + b for a, b, _ in totals.values())
        lines.append(f"projected wall time on free cores: {worst:.1f} s (the busier worker)")
        lines.append(f"CPU in all tests: {sum(a for a, _, _ in totals.values()):.1f} s")
    lines.append("")
    lines.append("   CPU-s    own  child  tests worker  file")
    for name, (own, kids, n, workers) in sorted(files.items(), key=lambda x: -(x[1][0] + x[1][1])):
        lines.append(
            f"{own + kids:8.1f} {own:6.1f} {kids:6.1f} {n:6d} {','.join(sorted(workers)):6s}  {name}"
        )
    lines.append("")
    lines.append("   CPU-s    own  child  test")
    for total, own, kids, nodeid in sorted(tests, reverse=True)[:top]:
        lines.append(f"{total:8.2f} {own:6.2f} {kids:6.2f}  {nodeid}")
    return "\n".join(lines)


if __name__ == "__main__":
    if len(sys.argv) not in (2, 3):
        sys.exit("usage: python tools/pytest_cpu.py FOLDER [TOP]")
    try:
        print(summary(Path(sys.argv[1]), int(sys.argv[2]) if len(sys.argv) == 3 else 25))
    except BrokenPipeError:  # e.g. `| head`
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
