"""The local Dask cluster: its idle cost, and how fast a stopped many-logs ``denoise`` exits.

    python benchmarks/cluster_stop.py [--idle-s 20] [--windows 2000] [--repeat 2]

Needs the ``dask`` extra. Two figures (docs/cluster.md):

* **idle**: tdoa's local cluster of 2 workers (``analysis.cluster.dask_client(None, 2)``) left
  idle for ``--idle-s`` seconds; CPU seconds of the calling process (the scheduler and the
  nannies) and of each worker process (``/proc/PID/stat``) over that time;
* **stop**: ``tdoa denoise A B C -f ages -o DIR --workers 2`` on three ``--windows``-window
  logs, SIGTERM to the command as soon as the first worker starts writing (its ``.part``
  temporary appears); seconds from the signal to the exit and CPU seconds of the whole run
  (``os.wait4``: the command and every process it waited for).

Prints one JSON line with every run's figures.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit

_CLK_TCK = os.sysconf("SC_CLK_TCK")


def _proc_cpu_s(pid: int) -> float:
    """User + system CPU seconds of a live process (Linux ``/proc``)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / _CLK_TCK


def idle(seconds: float) -> dict[str, object]:
    """CPU seconds of an idle local cluster of two workers over ``seconds``."""
    import resource

    from tdoa_cli.analysis.cluster import dask_client

    with dask_client(None, 2) as client:
        pids = sorted(client.run(os.getpid).values())
        me0 = resource.getrusage(resource.RUSAGE_SELF)
        w0 = [_proc_cpu_s(p) for p in pids]
        time.sleep(seconds)
        me1 = resource.getrusage(resource.RUSAGE_SELF)
        w1 = [_proc_cpu_s(p) for p in pids]
    caller = (me1.ru_utime + me1.ru_stime) - (me0.ru_utime + me0.ru_stime)
    return {
        "idle_s": seconds,
        "caller_cpu_s": round(caller, 3),
        "worker_cpu_s": [round(b - a, 3) for a, b in zip(w0, w1, strict=True)],
    }


def stop(logs: list[Path], work: Path) -> dict[str, object]:
    """Stop a many-logs denoise on 2 local workers once a worker writes; time to exit, CPU."""
    out_dir = Path(tempfile.mkdtemp(dir=work))
    cmd = [sys.executable, "-m", "tdoa_cli", "denoise", *map(str, logs), "-f", "ages"]
    cmd += ["-o", str(out_dir), "--workers", "2"]
    proc = subprocess.Popen(
        cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    while not any(p.name.endswith(".part") for p in out_dir.iterdir()):
        if proc.poll() is not None:
            raise SystemExit("the run ended before a worker wrote: use longer logs (--windows)")
        time.sleep(0.005)
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    _, status, usage = os.wait4(proc.pid, 0)
    waited = time.monotonic() - t0
    assert proc.stderr is not None
    err = proc.stderr.read().decode().strip()
    proc.returncode = os.waitstatus_to_exitcode(status)
    return {
        "signal_to_exit_s": round(waited, 3),
        "cpu_s": round(usage.ru_utime + usage.ru_stime, 3),
        "exit": proc.returncode,
        "stderr": err,
        "left": sorted(p.name for p in out_dir.iterdir()),
    }


def main() -> None:
    """Run both measurements and print their figures."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--idle-s", type=float, default=20.0)
    ap.add_argument("--windows", type=int, default=2000)
    ap.add_argument("--repeat", type=int, default=2)
    a = ap.parse_args()
    out: dict[str, object] = {"idle": [idle(a.idle_s) for _ in range(a.repeat)]}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        logs = []
        for seed in (1, 2, 3):
            log = work / f"log{seed}.mcap"
            subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "tdoa_cli",
                    "--quiet",
                    "simulate",
                    "--windows",
                    str(a.windows),
                    "--seed",
                    str(seed),
                    "-o",
                    str(log),
                ],
                check=True,
            )
            logs.append(log)
        out["stop"] = [stop(logs, work) for _ in range(a.repeat)]
    emit(out)


if __name__ == "__main__":
    main()
