"""Text outputs are committed without clobbering, and ``export --format tables`` as one set
(issue 19, review defects D1-D3; docs/reliability.md, "Hostile conditions" items 2 and 11).

Synchronised by a pipe: the child command says when it reaches its commit (its first, or Nth,
rename onto a target) and waits there for a line on stdin; or by a half-fed stdin (the command
cannot finish before the test closes the pipe) and its ``.tdoa-*.part`` file appearing. No
sleeps decide an outcome.
"""

from __future__ import annotations

import contextlib
import errno
import os
import resource
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner
from conftest import held_at_commit

from tdoa_cli.cli.main import main
from tdoa_cli.errors import OutputError
from tdoa_cli.io import textout


def cli(*args: str) -> Any:
    return CliRunner().invoke(main, list(args))


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Two different annotated logs with truth (``a``, ``b``) and one log without truth."""
    d = tmp_path_factory.mktemp("commit")
    out: dict[str, Path] = {}
    for name, seed in (("a", 5), ("b", 6)):
        p = d / f"{name}.mcap"
        r = cli(
            "simulate",
            "--windows",
            "6",
            "-k",
            "4",
            "--gnbs",
            "5",
            "--seed",
            str(seed),
            "-o",
            str(p),
        )
        assert r.exit_code == 0, r.stderr
        r = cli("denoise", str(p), "--no-foxglove", "-f", "ages")
        assert r.exit_code == 0, r.stderr
        out[name] = p
    return out


def _tree(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def _reference_tables(log: Path, tmp_path: Path) -> dict[str, bytes]:
    ref = tmp_path / f"ref-{log.stem}"
    r = cli("export", str(log), "--format", "tables", "-o", str(ref))
    assert r.exit_code == 0, r.stderr
    return _tree(ref)


def _held_q(args: list[str], cwd: Path, nth: int = 1) -> subprocess.Popen[bytes]:
    return held_at_commit(["-q", *args], cwd, nth)


def _release(proc: subprocess.Popen[bytes]) -> tuple[int, str]:
    _, err = proc.communicate(b"go\n")
    return proc.returncode, err.decode()


def _kept(err: str, cwd: Path | None = None) -> list[Path]:
    """The kept results an error line names (relative to the command's folder ``cwd``)."""
    tail = err.strip().rsplit(" in ", 1)[1]
    return [(cwd or Path("/")) / p for p in tail.split(", ")]


# --------------------------------------------------------------------------------------------
# D1: a file created at the output path during the run is never overwritten without --force
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["out.csv", "out.geojson", "out.kml"])
def test_export_does_not_overwrite_a_file_created_during_the_run(
    logs: dict[str, Path], tmp_path: Path, name: str
) -> None:
    proc = _held_q(["export", str(logs["a"]), "-o", name], tmp_path)
    (tmp_path / name).write_text("precious\n")
    code, err = _release(proc)
    assert code == 1, err
    assert err.count("\n") == 1 and "not overwritten" in err, err
    assert (tmp_path / name).read_text() == "precious\n"
    (kept,) = _kept(err, tmp_path)
    assert kept.name.startswith(Path(name).stem + f".kept-{proc.pid}")
    assert kept.suffix == Path(name).suffix and len(kept.read_bytes()) > 100
    assert not list(tmp_path.glob(".tdoa-*"))


@pytest.mark.parametrize(
    ("args", "name"),
    [
        (["report", "{log}", "--format", "csv", "--bootstrap", "20", "-o", "r.csv"], "r.csv"),
        (["report", "{log}", "--format", "json", "--bootstrap", "20", "-o", "r.json"], "r.json"),
        (["plot", "{log}", "-o", "p.png"], "p.png"),
    ],
    ids=["report-csv", "report-json", "plot"],
)
def test_other_text_outputs_do_not_overwrite_a_file_created_during_the_run(
    logs: dict[str, Path], tmp_path: Path, args: list[str], name: str
) -> None:
    if args[0] == "plot":
        pytest.importorskip("matplotlib")
    proc = _held_q([str(logs["a"]) if a == "{log}" else a for a in args], tmp_path)
    (tmp_path / name).write_text("precious\n")
    code, err = _release(proc)
    assert code == 1 and "not overwritten" in err and err.count("\n") == 1, err
    assert (tmp_path / name).read_text() == "precious\n"
    (kept,) = _kept(err, tmp_path)
    assert len(kept.read_bytes()) > 100


def test_export_with_force_replaces_a_file_created_during_the_run(
    logs: dict[str, Path], tmp_path: Path
) -> None:
    proc = _held_q(["export", str(logs["a"]), "-o", "out.csv", "--force"], tmp_path)
    (tmp_path / "out.csv").write_text("precious\n")
    code, err = _release(proc)
    assert code == 0, err
    ref = tmp_path / "ref.csv"
    assert cli("export", str(logs["a"]), "-o", str(ref)).exit_code == 0
    assert (tmp_path / "out.csv").read_bytes() == ref.read_bytes()


def test_two_concurrent_exports_to_one_file_exactly_one_wins(
    logs: dict[str, Path], tmp_path: Path
) -> None:
    """Both pass the start-up check and wait at their commit; released together, the no-replace
    rename lets exactly one in; the other keeps its result and says so."""
    procs = [_held_q(["export", str(logs[n]), "-o", "out.csv"], tmp_path) for n in ("a", "b")]
    assert not (tmp_path / "out.csv").exists()
    for p in procs:
        assert p.stdin is not None
        p.stdin.write(b"go\n")
        p.stdin.flush()
    results = [_release(p) for p in procs]
    codes = sorted(c for c, _ in results)
    assert codes == [0, 1], results
    loser = next(err for c, err in results if c == 1)
    (kept,) = _kept(loser, tmp_path)
    winner = next(n for (c, _), n in zip(results, ("a", "b"), strict=True) if c == 0)
    ref = tmp_path / "ref.csv"
    assert cli("export", str(logs[winner]), "-o", str(ref)).exit_code == 0
    assert (tmp_path / "out.csv").read_bytes() == ref.read_bytes()
    assert kept.exists() and kept.read_bytes() != b""


def test_a_file_created_before_the_write_keeps_the_result(tmp_path: Path) -> None:
    """Created after the start-up check but before the writing began (a long computation, as
    ``evaluate`` or ``report``): the result is kept, not thrown away by a late refusal."""
    from tdoa_cli.cli.tools import check_output, emit_rows

    out = tmp_path / "r.csv"
    textout.forget_inputs()
    check_output(str(out), force=False)
    out.write_text("precious\n")
    with pytest.raises(OutputError, match="not overwritten") as exc:
        emit_rows("csv", ["a", "b"], [{"a": 1, "b": 2}], output=str(out))
    assert out.read_text() == "precious\n"
    (kept,) = _kept(str(exc.value))
    assert kept.read_text() == "a,b\n1,2\n"


def test_a_file_present_from_the_start_is_refused_before_any_work(tmp_path: Path) -> None:
    out = tmp_path / "r.csv"
    out.write_text("precious\n")
    textout.forget_inputs()
    with pytest.raises(OutputError, match="already exists"):
        with textout.atomic_text(str(out)) as fh:
            fh.write("x")
    assert out.read_text() == "precious\n" and sorted(os.listdir(tmp_path)) == ["r.csv"]


@pytest.mark.parametrize("fmt", ["csv", "table", "plot"])
def test_evaluate_does_not_overwrite_a_file_created_during_the_study(
    tmp_path: Path, fmt: str
) -> None:
    if fmt == "plot":
        pytest.importorskip("matplotlib")
    name = "ev.png" if fmt == "plot" else "ev.txt"
    args = [
        "evaluate", "--scenario", "paper-30m-90kmh", "--runs", "4", "--deployments", "1",
        "-k", "2", "-m", "ages", "--bootstrap", "20", "--jobs", "1", "--no-bounds",
        *(["--format", "csv", "--plot", name] if fmt == "plot" else ["--format", fmt, "-o", name]),
    ]  # fmt: skip
    proc = _held_q(args, tmp_path)
    (tmp_path / name).write_text("precious\n")
    code, err = _release(proc)
    assert code == 1, err
    assert "not overwritten" in err and err.count("\n") == 1, err
    assert (tmp_path / name).read_text() == "precious\n"
    (kept,) = _kept(err, tmp_path)
    if fmt == "plot":
        assert kept.read_bytes().startswith(b"\x89PNG")
    else:
        assert "ages" in kept.read_text()


# --------------------------------------------------------------------------------------------
# D1/D2: --format tables is committed as one set
# --------------------------------------------------------------------------------------------
def test_tables_file_created_during_the_run_is_not_overwritten(
    logs: dict[str, Path], tmp_path: Path
) -> None:
    """A truth.csv appears while the set is committed (held at its first rename): nothing of
    the set is put in place (no mixed folder), the three results are kept and named."""
    proc = _held_q(["export", str(logs["a"]), "--format", "tables", "-o", "TT"], tmp_path)
    (tmp_path / "TT" / "truth.csv").write_text("precious\n")
    code, err = _release(proc)
    assert code == 1, err
    assert err.count("\n") == 1 and "not overwritten" in err, err
    kept = _kept(err, tmp_path)
    left = sorted(p.name for p in (tmp_path / "TT").iterdir())
    assert left == sorted(["truth.csv", *(k.name for k in kept)]), left
    assert (tmp_path / "TT" / "truth.csv").read_text() == "precious\n"
    ref = _reference_tables(logs["a"], tmp_path)
    assert {k.name.split(".kept-")[0] + ".csv": k.read_bytes() for k in kept} == ref


def test_tables_with_force_stopped_between_renames_is_never_mixed(
    logs: dict[str, Path], tmp_path: Path
) -> None:
    """SIGTERM delivered while the set is being renamed into place (held at the second rename):
    the folder holds one log's tables, never a mix (the stop waits for the set)."""
    folder = tmp_path / "TT"
    old = _reference_tables(logs["a"], tmp_path)
    new = _reference_tables(logs["b"], tmp_path)
    assert old.keys() == new.keys() and all(old[k] != new[k] for k in old)
    folder.mkdir()
    for k, v in old.items():
        (folder / k).write_bytes(v)
    args = ["export", str(logs["b"]), "--format", "tables", "-o", "TT", "--force"]
    proc = _held_q(args, tmp_path, nth=2)
    proc.send_signal(signal.SIGTERM)
    code, err = _release(proc)
    assert code == 143 and err == "tdoa: terminated (SIGTERM)\n", (code, err)
    got = _tree(folder)
    assert got in (old, new), {k: (v == old.get(k), v == new.get(k)) for k, v in got.items()}


def _fail_writes_of(monkeypatch: pytest.MonkeyPatch, name: str, err: int) -> None:
    """Make every write to the output ``name`` fail with ``err`` (disk full, ``ulimit -f``)."""
    real = textout.GuardedWriter.write

    def write(self: Any, data: Any) -> Any:
        if str(self._name).endswith(name):
            return self._guard(_raise_oserror, err)
        return real(self, data)

    monkeypatch.setattr(textout.GuardedWriter, "write", write)


def _raise_oserror(err: int) -> None:
    raise OSError(err, os.strerror(err))


@pytest.mark.parametrize("failing", ["truth.csv", "deployment.csv"])
def test_tables_failure_with_force_leaves_the_old_set(
    logs: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch, failing: str
) -> None:
    """Disk full while writing a later file of the set: every old file stays as it was."""
    folder = tmp_path / "TT"
    old = _reference_tables(logs["a"], tmp_path)
    folder.mkdir()
    for k, v in old.items():
        (folder / k).write_bytes(v)
    _fail_writes_of(monkeypatch, failing, errno.ENOSPC)
    r = cli("export", str(logs["b"]), "--format", "tables", "-o", str(folder), "--force")
    assert r.exit_code == 1
    assert f"{failing}: write failed (No space left on device)" in r.stderr, r.stderr
    assert _tree(folder) == old


def test_tables_without_truth_removes_the_old_truth_only_on_success(
    logs: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A log without truth over a folder with truth.csv: on failure truth.csv stays (with the
    old measurements it belongs to); on success it goes, with --force only."""
    src = tmp_path / "src"
    assert cli("export", str(logs["b"]), "--format", "tables", "-o", str(src)).exit_code == 0
    raw = tmp_path / "notruth.mcap"
    r = cli(
        "import", str(src / "measurements.csv"), "-d", str(src / "deployment.csv"), "-o", str(raw)
    )
    assert r.exit_code == 0, r.stderr
    folder = tmp_path / "TT"
    old = _reference_tables(logs["a"], tmp_path)
    folder.mkdir()
    for k, v in old.items():
        (folder / k).write_bytes(v)
    _fail_writes_of(monkeypatch, "deployment.csv", errno.ENOSPC)
    assert (
        cli("export", str(raw), "--format", "tables", "-o", str(folder), "--force").exit_code == 1
    )
    assert _tree(folder) == old
    monkeypatch.undo()
    assert (
        cli("export", str(raw), "--format", "tables", "-o", str(folder), "--force").exit_code == 0
    )
    assert sorted(_tree(folder)) == ["deployment.csv", "measurements.csv"]


# --------------------------------------------------------------------------------------------
# D3: a folder the command created is removed again when it fails or is stopped
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("err", [errno.ENOSPC, errno.EFBIG], ids=["ENOSPC", "EFBIG"])
def test_tables_failure_into_a_new_folder_removes_it(
    logs: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch, err: int
) -> None:
    _fail_writes_of(monkeypatch, "truth.csv", err)
    r = cli("export", str(logs["a"]), "--format", "tables", "-o", str(tmp_path / "new"))
    assert r.exit_code == 1 and "write failed" in r.stderr, r.stderr
    assert os.listdir(tmp_path) == []


def _limit_file_size() -> None:
    resource.setrlimit(resource.RLIMIT_FSIZE, (2000, 2000))


def test_tables_under_ulimit_f_into_a_new_folder_removes_it(
    logs: dict[str, Path], tmp_path: Path
) -> None:
    """`(ulimit -f ...; tdoa export LOG --format tables -o new)`: the measurement table is
    larger than the limit; one line, exit 1, no folder."""
    p = subprocess.run(
        [sys.executable, "-m", "tdoa_cli", "-q", "export", str(logs["a"]), "--format", "tables",
         "-o", "new"],
        cwd=tmp_path, capture_output=True, text=True, preexec_fn=_limit_file_size, check=False,
    )  # fmt: skip
    assert p.returncode == 1, p.stderr
    assert p.stderr.count("\n") == 1 and "write failed (File too large)" in p.stderr, p.stderr
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize(
    ("sig", "want"),
    [(signal.SIGINT, 130), (signal.SIGTERM, 143), (signal.SIGHUP, 129)],
    ids=["SIGINT", "SIGTERM", "SIGHUP"],
)
def test_tables_stopped_into_a_new_folder_removes_it(
    logs: dict[str, Path], tmp_path: Path, sig: int, want: int
) -> None:
    """Stopped mid-pass (a half-fed stdin: it cannot have finished) once its first temporary
    exists in the new folder: exit code and one line, no folder left."""
    data = logs["a"].read_bytes()
    proc = subprocess.Popen(
        [sys.executable, "-m", "tdoa_cli", "-q", "export", "-", "--format", "tables", "-o", "new"],
        cwd=tmp_path, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip
    assert proc.stdin is not None

    def feed() -> None:
        assert proc.stdin is not None
        with contextlib.suppress(BrokenPipeError):
            proc.stdin.write(data[: len(data) // 2])
            proc.stdin.flush()

    feeder = threading.Thread(target=feed)
    feeder.start()
    new = tmp_path / "new"
    while not (new.is_dir() and [f for f in os.listdir(new) if f.startswith(".tdoa-")]):
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.005)  # polling only: the outcome does not depend on how long this takes
    proc.send_signal(sig)
    proc.wait()
    feeder.join()
    with contextlib.suppress(BrokenPipeError):
        proc.stdin.close()
    assert proc.stderr is not None and proc.stdout is not None
    err = proc.stderr.read().decode()
    proc.stderr.close()
    proc.stdout.close()
    assert proc.returncode == want, err
    assert err.count("\n") == 1, err
    assert os.listdir(tmp_path) == []


def test_tables_written_whole_leave_no_temporaries(logs: dict[str, Path], tmp_path: Path) -> None:
    """The plain path: three files, no hidden temporaries or backups, same bytes twice (with
    --force over the first)."""
    out = tmp_path / "T"
    assert cli("export", str(logs["a"]), "--format", "tables", "-o", str(out)).exit_code == 0
    first = _tree(out)
    assert sorted(first) == ["deployment.csv", "measurements.csv", "truth.csv"]
    r = cli("export", str(logs["a"]), "--format", "tables", "-o", str(out), "--force")
    assert r.exit_code == 0, r.stderr
    assert _tree(out) == first
