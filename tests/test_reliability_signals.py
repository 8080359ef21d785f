"""Reliability: interruption by signals and consumers that close the pipe early.

Split from ``tests/test_reliability.py`` (damaged files, foreign MCAPs, bad values), whose
small real logs (the ``logs`` fixture) live in ``tests/conftest.py``. See
``docs/reliability.md``.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import click
import pytest
from click.testing import CliRunner
from conftest import held_at_commit

from tdoa_cli.cli.main import main


def cli(*args: str) -> Any:
    return CliRunner().invoke(main, list(args))


# --------------------------------------------------------------------------------------------
# 5. interruption
# --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def big(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A log whose ``export --format csv`` (476 kB) and ``denoise -o -`` (1.4 MB) outputs are
    many times a pipe's 64 KiB buffer: a consumer that closes early does so mid-write."""
    p = tmp_path_factory.mktemp("big") / "big.mcap"
    r = cli("simulate", "--windows", "500", "-k", "5", "--seed", "5", "-o", str(p))
    assert r.exit_code == 0, r.stderr
    return p


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def _start(args: list[str], cwd: Path, *, stdin: bool = False) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "tdoa_cli", *args],
        cwd=cwd,
        stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )


def _wait_started(proc: subprocess.Popen[bytes], cwd: Path) -> None:
    """Return once the command has opened its temporary output (it is writing); fail if it exits
    first."""
    while not [f for f in os.listdir(cwd) if f.startswith(".tdoa-")]:
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.005)  # polling only: the outcome does not depend on how long this takes


class _HalfFed:
    """``tdoa ... -`` reading a log from a pipe of which the test has written only the first half:
    until the test closes the pipe the command is provably in the middle of its pass (it cannot
    have finished, nor committed any output)."""

    def __init__(self, args: list[str], cwd: Path, log: bytes) -> None:
        self.proc = _start(args, cwd, stdin=True)
        assert self.proc.stdin is not None
        stdin = self.proc.stdin

        def feed() -> None:  # in a thread: the half may be more than the pipe holds
            with contextlib.suppress(BrokenPipeError):
                stdin.write(log[: len(log) // 2])
                stdin.flush()

        self._feeder = threading.Thread(target=feed)
        self._feeder.start()
        _wait_started(self.proc, cwd)

    def finish(self) -> tuple[int, str]:
        """After a signal: wait for the exit, then close the pipe; ``(returncode, stderr)``."""
        self.proc.wait()
        self._feeder.join()
        assert self.proc.stdin is not None and self.proc.stderr is not None
        with contextlib.suppress(BrokenPipeError):
            self.proc.stdin.close()
        err = self.proc.stderr.read().decode()
        self.proc.stderr.close()
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        return self.proc.returncode, err


def test_a_signal_as_the_temporary_is_created_leaves_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Ctrl-C handled just as ``os.open`` returns (the file exists, its descriptor is lost): the
    temporary is removed and forgotten. Seen under load in the signal tests below."""
    from tdoa_cli.io import textout

    real_open = os.open

    def open_then_interrupted(path: str, flags: int, mode: int = 0o777) -> int:
        os.close(real_open(path, flags, mode))
        raise KeyboardInterrupt

    before = set(textout._LIVE_TEMPORARIES)  # earlier tests of this process may have left some
    monkeypatch.setattr(textout.os, "open", open_then_interrupted)
    with pytest.raises(KeyboardInterrupt):
        textout.create_temporary(tmp_path, ".part")
    monkeypatch.undo()
    assert os.listdir(tmp_path) == []
    assert textout._LIVE_TEMPORARIES == before


@pytest.mark.parametrize("mode", ["new", "overwrite", "in-place"])
def test_sigkill_leaves_no_output_and_the_input_intact(
    logs: dict[str, Path], tmp_path: Path, mode: str
) -> None:
    """new/overwrite: killed in the middle of reading its input; in-place: killed with the complete
    new file written, just before it would replace the input."""
    src = tmp_path / "in.mcap"
    src.write_bytes(logs["toa"].read_bytes())
    before = _sha(src)
    out = tmp_path / "out.mcap"
    old = b"previous output"
    if mode == "in-place":
        proc = held_at_commit(["denoise", "in.mcap"], tmp_path)
        proc.send_signal(signal.SIGKILL)
        proc.communicate()
        code = proc.returncode
    else:
        args = ["denoise", "-", "-o", "out.mcap"]
        if mode == "overwrite":
            out.write_bytes(old)
            args.append("--force")
        run = _HalfFed(args, tmp_path, src.read_bytes())
        run.proc.send_signal(signal.SIGKILL)
        code, _ = run.finish()
    assert code == -signal.SIGKILL
    assert _sha(src) == before
    if mode == "new":
        assert not out.exists()
    elif mode == "overwrite":
        assert out.read_bytes() == old
    # SIGKILL cannot be caught: the hidden temporary file may remain (never at the target)
    left = [f for f in os.listdir(tmp_path) if f not in ("in.mcap", "out.mcap")]
    assert len(left) == 1 and left[0].startswith(".tdoa-") and left[0].endswith(".part"), left


@pytest.mark.parametrize(
    ("sig", "want_code", "want_line"),
    [
        (signal.SIGINT, 130, "tdoa: interrupted"),
        (signal.SIGTERM, 143, "tdoa: terminated (SIGTERM)"),
        (signal.SIGHUP, 129, "tdoa: hung up (SIGHUP)"),
    ],
    ids=["SIGINT", "SIGTERM", "SIGHUP"],
)
@pytest.mark.parametrize("mode", ["new", "in-place"])
def test_sigint_exits_130_and_removes_the_temporary_file(
    logs: dict[str, Path], tmp_path: Path, mode: str, sig: int, want_code: int, want_line: str
) -> None:
    """new: interrupted in the middle of reading its input; in-place: interrupted with the complete
    new file written, just before it would replace the input. SIGTERM and SIGHUP like SIGINT,
    with their own exit codes; exactly one stderr line (no blank line before it)."""
    src = tmp_path / "in.mcap"
    src.write_bytes(logs["toa"].read_bytes())
    before = _sha(src)
    if mode == "new":
        run = _HalfFed(["denoise", "-", "-o", "out.mcap"], tmp_path, src.read_bytes())
        run.proc.send_signal(sig)
        code, err = run.finish()
    else:
        proc = held_at_commit(["denoise", "in.mcap"], tmp_path)
        proc.send_signal(sig)
        _, errb = proc.communicate()
        code, err = proc.returncode, errb.decode()
    assert code == want_code, err
    assert err == want_line + "\n"
    assert sorted(os.listdir(tmp_path)) == ["in.mcap"]
    assert _sha(src) == before


# --------------------------------------------------------------------------------------------
# 6. pipes
# --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def big_denoised(big: Path) -> Path:
    out = big.with_name("big-d.mcap")
    r = cli("denoise", str(big), "--no-foxglove", "-o", str(out))
    assert r.exit_code == 0, r.stderr
    return out


@pytest.mark.parametrize(
    "args",
    [
        ["report", "{f}", "--format", "csv"],
        ["report", "{f}", "--by", "gnb", "--format", "tsv"],
        ["info", "{f}"],
        ["info", "{f}", "--format", "jsonl"],
        ["export", "{f}", "--format", "csv"],
        ["denoise", "{f}", "-f", "es", "--name", "x", "-o", "-"],
    ],
    ids=lambda a: " ".join(a[:3:2]) if isinstance(a, list) else str(a),
)
@pytest.mark.parametrize("consumer", ["head -1", "closed at once"])
def test_consumer_closing_the_pipe_early_is_quiet(
    big_denoised: Path, logs: dict[str, Path], args: list[str], consumer: str
) -> None:
    """``export`` and ``denoise -o -`` read the 500-window log: their output (476 kB and 1.4 MB)
    is far larger than a pipe's buffer, so the close lands while they still write. ``report``
    and ``info`` print a few kB whatever the log's length (less than the buffer): they read the
    small denoised log, as a long log would only make them compute longer before that write."""
    if args[0] not in main.list_commands(click.Context(main)):
        pytest.skip(f"no {args[0]} command")
    log = big_denoised if args[0] in ("export", "denoise") else logs["toa-d"]
    argv = [
        sys.executable,
        "-m",
        "tdoa_cli",
        *(str(log) if a == "{f}" else a for a in args),
    ]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert proc.stdout is not None and proc.stderr is not None
    if consumer == "head -1":
        proc.stdout.readline()
    proc.stdout.close()
    err = proc.stderr.read().decode()
    proc.stderr.close()
    proc.wait(timeout=120)
    assert "Traceback" not in err and "Exception ignored" not in err, err
    assert "error" not in err, err
    assert proc.returncode == 0, (proc.returncode, err)  # a broken pipe exits 0, quietly


def test_report_head_through_a_real_shell_pipe(logs: dict[str, Path]) -> None:
    small = logs["toa-d"]  # report and info print less than a pipe's buffer, whatever the log
    p = subprocess.run(
        f"{sys.executable} -m tdoa_cli report {small} --format csv | head -1",
        shell=True,
        capture_output=True,
        text=True,
        check=False,
    )
    assert p.returncode == 0 and p.stderr == "", p.stderr  # the shell reports head's status
    assert p.stdout.startswith("file,scenario,chain_id")
    q = subprocess.run(
        f"set -o pipefail; {sys.executable} -m tdoa_cli info {small} | head -1",
        shell=True,
        executable="/bin/bash",
        capture_output=True,
        text=True,
        check=False,
    )
    assert q.stderr == "" and q.returncode == 0, (q.returncode, q.stderr)
