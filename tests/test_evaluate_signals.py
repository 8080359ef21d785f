"""`tdoa evaluate --jobs 2` (and `--workers 2`, Dask) stops at once on a signal; its workers die with it.

A signal to the parent (SIGTERM, SIGHUP) or Ctrl-C to the whole process group (SIGINT) cancels
the pending deployments, ends the worker processes and exits with the signal's code and one
line; a parent killed outright (SIGKILL) takes its workers with it (``PR_SET_PDEATHSIG``). On a
local Dask cluster (``--workers 2``, the ``dask`` extra) Ctrl-C to the group and SIGTERM give the
same one line: the workers never see Ctrl-C (they are born with it blocked) and print nothing.

Synchronised by observing /proc: the signal is sent once the worker processes exist, while the
default study (three scenarios, K 2-15, 1000 runs: well over 30 s) still runs. The polling loops
only observe; their generous bound turns a hang into a failure and never decides the outcome.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

pytestmark = [
    pytest.mark.skipif(
        not sys.platform.startswith("linux"), reason="reads /proc and relies on PR_SET_PDEATHSIG"
    ),
    pytest.mark.slow,  # each test waits for a study's worker processes to start
]

#: guards against a hang only (the outcome never depends on it) [s]
_HANG_GUARD_S = 120.0
_POLL_S = 0.02


def _stat(pid: int) -> tuple[str, int, int] | None:
    """(state, parent pid, start time) of process ``pid``, None when it does not exist."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text.rsplit(")", 1)[1].split()
    return fields[0], int(fields[1]), int(fields[19])


def _children(pid: int) -> dict[int, tuple[int, str]]:
    """Child processes of ``pid``: pid -> (start time, command line)."""
    found: dict[int, tuple[int, str]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        st = _stat(int(entry))
        if st is None or st[1] != pid:
            continue
        try:
            cmd = Path(f"/proc/{entry}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        found[int(entry)] = (st[2], cmd)
    return found


def _alive(pid: int, start: int) -> bool:
    """Whether the process ``pid`` started at ``start`` still runs (a zombie has ended)."""
    st = _stat(pid)
    return st is not None and st[2] == start and st[0] not in ("Z", "X")


def _start_study(
    tmp_path: Path, pool: str = "--jobs"
) -> tuple[subprocess.Popen[bytes], dict[int, tuple[int, str]]]:
    """Start the default study with two worker processes; return it once both workers exist.

    ``pool`` is ``--jobs`` (the local process pool) or ``--workers`` (a local Dask cluster).
    """
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tdoa_cli",
            "evaluate",
            pool,
            "2",
            "--format",
            "csv",
            "-o",
            str(tmp_path / "study.csv"),
        ],
        cwd=tmp_path,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,  # its own process group, like a job in a terminal
    )
    deadline = time.monotonic() + _HANG_GUARD_S
    while True:
        kids = _children(proc.pid)
        workers = {p: v for p, v in kids.items() if "spawn_main" in v[1]}
        if len(workers) == 2:
            break
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            out, err = proc.communicate()
            pytest.fail(f"the workers never appeared (exit {proc.returncode}): {err.decode()!r}")
        time.sleep(_POLL_S)
    assert proc.poll() is None, "the study ended before the signal: it must be bigger"
    return proc, kids


def _wait_ended(kids: dict[int, tuple[int, str]]) -> list[str]:
    """Wait (bounded) for every process of ``kids`` to end; the command lines still running."""
    deadline = time.monotonic() + _HANG_GUARD_S
    while time.monotonic() < deadline:
        left = [cmd for pid, (start, cmd) in kids.items() if _alive(pid, start)]
        if not left:
            return []
        time.sleep(_POLL_S)
    left = [cmd for pid, (start, cmd) in kids.items() if _alive(pid, start)]
    for pid, (start, _) in kids.items():  # do not leave them running after a failure
        if _alive(pid, start):
            os.kill(pid, signal.SIGKILL)
    return left


def _signal_and_wait(
    proc: subprocess.Popen[bytes], sig: signal.Signals, group: bool, what: str
) -> tuple[bytes, bytes]:
    """Send ``sig`` to ``proc`` (its whole process group when ``group``); its stdout and stderr.

    A command that does not stop within the hang guard is killed and the test fails.
    """
    if group:
        os.killpg(proc.pid, sig)
    else:
        os.kill(proc.pid, sig)
    try:
        return proc.communicate(timeout=_HANG_GUARD_S)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        pytest.fail(f"{what} did not stop on {sig.name}")


@pytest.mark.parametrize(
    ("sig", "group", "code", "line"),
    [
        (signal.SIGTERM, False, 143, "tdoa: terminated (SIGTERM)"),
        (signal.SIGHUP, False, 129, "tdoa: hung up (SIGHUP)"),
        (signal.SIGINT, True, 130, "tdoa: interrupted"),  # Ctrl-C: the whole group
    ],
    ids=["SIGTERM-parent", "SIGHUP-parent", "SIGINT-group"],
)
def test_signal_stops_evaluate_and_its_workers(
    tmp_path: Path, sig: signal.Signals, group: bool, code: int, line: str
) -> None:
    proc, kids = _start_study(tmp_path)
    out, err = _signal_and_wait(proc, sig, group, "tdoa evaluate")
    assert proc.returncode == code
    assert err.decode().splitlines() == [line]
    assert out == b""
    assert _wait_ended(kids) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # no output, no temporary left


@pytest.mark.parametrize(
    ("sig", "group", "code", "line"),
    [
        (signal.SIGTERM, False, 143, "tdoa: terminated (SIGTERM)"),
        (signal.SIGINT, True, 130, "tdoa: interrupted"),  # Ctrl-C: the whole group
    ],
    ids=["SIGTERM-parent", "SIGINT-group"],
)
def test_signal_stops_evaluate_on_a_local_dask_cluster(
    tmp_path: Path, sig: signal.Signals, group: bool, code: int, line: str
) -> None:
    pytest.importorskip("distributed")
    proc, kids = _start_study(tmp_path, "--workers")
    out, err = _signal_and_wait(proc, sig, group, "tdoa evaluate --workers 2")
    assert proc.returncode == code
    assert err.decode().splitlines() == [line]  # no worker traceback, no Dask log
    assert out == b""
    assert _wait_ended(kids) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_workers_die_with_a_killed_parent(tmp_path: Path) -> None:
    proc, kids = _start_study(tmp_path)
    workers = {p: v for p, v in kids.items() if "spawn_main" in v[1]}
    os.kill(proc.pid, signal.SIGKILL)  # no handler runs: only the kernel can end the workers
    proc.wait()  # not communicate(): workers that outlive it would hold its pipes open
    assert proc.returncode == -signal.SIGKILL
    left = _wait_ended(workers)
    proc.communicate()
    assert left == []


@pytest.fixture(scope="module")
def three_logs(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Three copies of one simulated log, each long enough that its denoise outlasts the signal."""
    folder = tmp_path_factory.mktemp("logs")
    first = folder / "a.mcap"
    subprocess.run(
        [sys.executable, "-m", "tdoa_cli", "simulate", "--windows", "2000", "-o", str(first)],
        check=True,
        capture_output=True,
    )
    for name in ("b.mcap", "c.mcap"):
        shutil.copy(first, folder / name)
    return [folder / n for n in ("a.mcap", "b.mcap", "c.mcap")]


@pytest.mark.parametrize(
    ("sig", "group", "code", "line"),
    [
        (signal.SIGTERM, False, 143, "tdoa: terminated (SIGTERM)"),
        (signal.SIGINT, True, 130, "tdoa: interrupted"),
    ],
    ids=["SIGTERM-parent", "SIGINT-group"],
)
def test_signal_stops_many_logs_denoise_on_a_local_dask_cluster(
    tmp_path: Path,
    three_logs: list[Path],
    sig: signal.Signals,
    group: bool,
    code: int,
    line: str,
) -> None:
    """The workers are stopped mid-file and remove their ``.part`` files; committed files stay."""
    pytest.importorskip("distributed")
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    proc = subprocess.Popen(
        [sys.executable, "-m", "tdoa_cli", "denoise", *map(str, three_logs), "-f", "ages"]
        + ["-o", str(out_dir), "--workers", "2"],
        cwd=tmp_path,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    deadline = time.monotonic() + _HANG_GUARD_S
    # synchronisation point: a worker is writing a file (its temporary exists)
    while not any(p.name.endswith(".part") for p in out_dir.iterdir()):
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            _, err = proc.communicate()
            pytest.fail(f"no worker started writing (exit {proc.returncode}): {err.decode()!r}")
        time.sleep(_POLL_S)
    kids = _children(proc.pid)
    assert proc.poll() is None, "the run ended before the signal: the logs must be longer"
    out, err = _signal_and_wait(proc, sig, group, "tdoa denoise --workers 2")
    assert proc.returncode == code
    assert err.decode().splitlines() == [line]
    assert out == b""
    assert _wait_ended(kids) == []
    left = sorted(p.name for p in out_dir.iterdir())
    assert [n for n in left if not n.endswith(".mcap")] == []  # no temporary left
    for name in left:  # a file committed before the signal is whole
        with (out_dir / name).open("rb") as fh:
            assert sum(1 for _ in make_reader(fh).iter_messages()) > 0
