"""The BLAS thread pools start with the stop signals blocked, so a signal reaches the main thread.

``start_library_threads`` (``tdoa_cli.cli.main``) runs before every command body. It starts
numpy's and scipy's OpenBLAS pools with SIGINT, SIGTERM and SIGHUP blocked; scipy's library is
loaded without importing scipy. The check is deterministic: a fresh interpreter calls it, then
imports the scipy modules the commands use and runs BLAS work, and reads every thread's blocked
set (``SigBlk`` in ``/proc/self/task/*/status``). A pool started later, outside the block (as a
scipy import would start it if the library had not been loaded first), is a thread more and
one without the block: both fail.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

_BLAS_VARS = ("OPENBLAS_NUM_THREADS", "GOTO_NUM_THREADS", "OMP_NUM_THREADS")

_CHILD = """
import json, os, signal
from tdoa_cli.cli.main import start_library_threads

def masks():
    out = {}
    for tid in os.listdir("/proc/self/task"):
        with open(f"/proc/self/task/{tid}/status") as f:
            line = next(x for x in f if x.startswith("SigBlk:"))
        out[int(tid)] = int(line.split()[1], 16)
    return out

start_library_threads()
before = masks()
import numpy as np
import scipy.linalg, scipy.optimize, scipy.signal, scipy.special, scipy.stats
a = np.random.default_rng(1).random((300, 300))
scipy.linalg.inv(a @ a.T + np.eye(300))
after = masks()
stops = [int(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)]
print(json.dumps({"main": os.getpid(), "before": sorted(before), "after": after, "stops": stops}))
"""

# the same without the heavy scipy imports: the BLAS of numpy and scipy.linalg at work
_LIGHT = _CHILD.replace(
    "import scipy.linalg, scipy.optimize, scipy.signal, scipy.special, scipy.stats", "import scipy.linalg"
).replace('"stops": stops}', '"stops": stops, "blas": os.environ.get("OPENBLAS_NUM_THREADS")}')


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="needs Linux /proc")
def test_blas_pools_start_once_with_the_stop_signals_blocked() -> None:
    # a user who asks for two BLAS threads: each OpenBLAS starts a pool (tdoa's default is one
    # thread, no pool: test_blas_is_single_threaded_unless_the_user_chooses)
    env = {k: v for k, v in os.environ.items() if k not in _BLAS_VARS}
    env["OPENBLAS_NUM_THREADS"] = "2"
    r = subprocess.run(
        [sys.executable, "-c", _CHILD], capture_output=True, text=True, check=False, env=env
    )
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout)
    after = {int(k): v for k, v in got["after"].items()}
    # no thread started after start_library_threads (scipy's pool was started by it)
    assert sorted(after) == got["before"], (got["before"], sorted(after))
    if (os.cpu_count() or 1) > 1:  # both pools exist (a 1-core machine starts none)
        assert len(after) >= 3, after
    need = sum(1 << (s - 1) for s in got["stops"])
    for tid, blocked in after.items():
        if tid != got["main"]:
            assert blocked & need == need, (tid, hex(blocked))


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="needs Linux /proc")
@pytest.mark.parametrize("chosen", [None, "OMP_NUM_THREADS"])
def test_blas_is_single_threaded_unless_the_user_chooses(chosen: str | None) -> None:
    """By default a command runs OpenBLAS on one thread: no pool thread exists after numpy,
    scipy and BLAS work; a count the user chose (any of the variables) is left alone."""
    env = {k: v for k, v in os.environ.items() if k not in _BLAS_VARS}
    if chosen is not None:
        env[chosen] = "2"
    r = subprocess.run(
        [sys.executable, "-c", _LIGHT], capture_output=True, text=True, check=False, env=env
    )
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout)
    if chosen is None:
        assert got["blas"] == "1"
        assert list(got["after"]) == [str(got["main"])], got["after"]  # the main thread only
    else:
        assert got["blas"] is None  # not set over the user's choice
        if (os.cpu_count() or 1) > 1:
            assert len(got["after"]) >= 3, got["after"]
