"""Helpers shared by the benchmark scripts: machine facts, child processes with their peak RSS,
simple timers and quantiles. Nothing here is imported by the package or the tests."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from types import ModuleType
from typing import Any

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
#: Where generated logs and profiles go (never in git): override with TDOA_BENCH_DIR.
WORK = Path(os.environ.get("TDOA_BENCH_DIR", "/tmp/tdoa-bench"))


def machine_info() -> dict[str, Any]:
    """nproc, CPU model, memory, Python and library versions, BLAS environment."""
    cpu = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem_gib = float("nan")
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                mem_gib = int(line.split()[1]) / 2**20
                break
    except OSError:
        pass
    libs = {}
    for name in ("numpy", "scipy", "mcap", "zstandard", "lz4", "orjson", "tdoa-cli"):
        try:
            libs[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            libs[name] = "not installed"
    try:
        import numpy as np

        cfg = np.show_config(mode="dicts")
        blas = cfg.get("Build Dependencies", {}).get("blas", {})
        libs["numpy BLAS"] = f"{blas.get('name', '?')} {blas.get('version', '')}".strip()
    except Exception:  # pragma: no cover - informative only
        pass
    commit = ""
    try:
        commit = subprocess.run(
            ["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(REPO), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        if dirty:
            commit += " (with uncommitted changes)"
    except (OSError, subprocess.CalledProcessError):
        commit = "unknown"
    return {
        "commit": commit,
        "nproc": os.cpu_count(),
        "cpu": cpu,
        "memory_gib": round(mem_gib, 1),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "libraries": libs,
        "env": {k: os.environ.get(k, "(unset)") for k in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE")},
    }


@dataclass
class ChildResult:
    wall_s: float
    cpu_s: float  # user + system of the child and of its waited-for children
    max_rss_mib: float
    returncode: int
    stdout: str
    stderr: str


def run_child(
    cmd: Sequence[str], *, env: dict[str, str] | None = None, cwd: str | Path | None = None
) -> ChildResult:
    """Run ``cmd`` (in ``cwd``, default the repository), wait for it with ``os.wait4`` and return
    its wall time and peak RSS (the child's own ``ru_maxrss``, not that of the caller or other
    children)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        list(cmd),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=env,
        cwd=str(REPO if cwd is None else cwd),
    )
    # read the pipes before waiting (a full pipe would block the child)
    out_b = proc.stdout.read() if proc.stdout else b""
    err_b = proc.stderr.read() if proc.stderr else b""
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    return ChildResult(
        wall_s=wall,
        cpu_s=usage.ru_utime + usage.ru_stime,
        max_rss_mib=usage.ru_maxrss / 1024.0,  # Linux: kilobytes
        returncode=proc.returncode,
        stdout=out_b.decode(errors="replace"),
        stderr=err_b.decode(errors="replace"),
    )


def check(res: ChildResult, what: str) -> ChildResult:
    # tdoa exits 3 when it finished but dropped data (e.g. an unsolved window): still a run
    if res.returncode not in (0, 3):
        sys.stderr.write(res.stderr)
        raise SystemExit(f"{what} failed with exit code {res.returncode}")
    return res


def python_child(script: str, *args: str) -> list[str]:
    return [sys.executable, str(HERE / script), *args]


def child_json(res: ChildResult) -> dict[str, Any]:
    """The last line of a child's stdout, parsed as JSON (the scripts print their figures so)."""
    lines = [ln for ln in res.stdout.splitlines() if ln.strip()]
    return dict(json.loads(lines[-1]))


def best_of(fn: Callable[[], object], repeat: int) -> float:
    """Smallest wall time of ``repeat`` calls (s): the least disturbed by the noisy machine."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def quantile(values: Sequence[float], q: float) -> float:
    s = sorted(values)
    if not s:
        return float("nan")
    pos = q * (len(s) - 1)
    lo = int(pos)
    hi = min(lo + 1, len(s) - 1)
    return s[lo] + (s[hi] - s[lo]) * (pos - lo)


def emit(result: dict[str, Any]) -> None:
    """Print a script's figures as one JSON line (read by ``run.py``)."""
    sys.stdout.write(json.dumps(result) + "\n")
    sys.stdout.flush()


def load_module(path: Path, name: str) -> ModuleType:
    """Import the Python file ``path`` as the module ``name`` (e.g. another revision's module).

    Registered in ``sys.modules`` first: dataclasses look their module up by name.
    """
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise SystemExit(f"cannot load {path}")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod
