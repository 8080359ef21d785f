"""A closed stdin, and what `denoise` without -o may rewrite (docs/reliability.md, hostile
conditions items 3, 11, 12 and 15): links, non-regular files, read-only and hard-linked files,
owner, group and setuid bits, and an -o that names the input."""

from __future__ import annotations

import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner

from tdoa_cli.cli.main import main

DENOISE = ("-f", "median", "--name", "m", "--no-foxglove")


def cli(*args: str) -> Any:
    return CliRunner().invoke(main, list(args), env={"COLUMNS": None})


def one_error_line(stderr: str, name: str) -> str:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert lines[0].startswith(f"tdoa: error: {name}"), stderr
    assert "internal error" not in lines[0] and "Traceback" not in stderr
    return lines[0]


@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("in_place")
    path = folder / "sim.mcap"
    r = cli(
        *("simulate", "--windows", "6", "-k", "4", "--gnbs", "5", "--seed", "7"),
        *("-o", str(path)),
    )
    assert r.exit_code == 0, r.stderr
    r = cli("export", str(path), "--format", "tables", "-o", str(folder / "tables"))
    assert r.exit_code == 0, r.stderr
    return path


@pytest.fixture
def log(sim: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "run.mcap"
    shutil.copyfile(sim, dst)
    return dst


def _annotated(path: Path) -> bool:
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        return any(
            c.topic == "/tdoa/estimate/m" for c in make_reader(fh).get_summary().channels.values()
        )


def _no_leftovers(folder: Path) -> None:
    names = sorted(p.name for p in folder.iterdir())
    assert not [n for n in names if ".kept-" in n or n.endswith(".part")], names


# -- D5: a closed stdin ---------------------------------------------------------------------


@pytest.mark.parametrize(
    "args",
    [
        ("info", "-"),
        ("report", "-"),
        ("denoise", "-", *DENOISE, "-o", "{tmp}/o.mcap"),
        ("import", "-", "-d", "{tables}/deployment.csv", "-o", "{tmp}/o.mcap"),
        ("export", "-", "-o", "{tmp}/o.csv"),
        ("plot", "-", "-o", "{tmp}/o.png"),
    ],
)
def test_closed_stdin_is_one_line(sim: Path, tmp_path: Path, args: tuple[str, ...]) -> None:
    fill = {"tmp": str(tmp_path), "tables": str(sim.parent / "tables")}
    p = subprocess.run(
        [sys.executable, "-m", "tdoa_cli", *(a.format(**fill) for a in args)],
        capture_output=True,
        preexec_fn=lambda: os.close(0),
    )
    assert p.returncode == 1
    line = one_error_line(p.stderr.decode(), "stdin is closed")
    assert line == "tdoa: error: stdin is closed: give a file or pipe data into tdoa"
    assert not list(tmp_path.iterdir())


def test_stdin_with_an_invalid_fd_counts_as_closed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from tdoa_cli.cli.main import stdin_is_closed

    fh = open(tmp_path / "x", "w")  # noqa: SIM115 - its fd is closed under it
    monkeypatch.setattr(sys, "stdin", fh)
    assert not stdin_is_closed()
    os.close(fh.fileno())
    try:
        assert stdin_is_closed()
    finally:
        monkeypatch.undo()
        try:
            fh.close()
        except OSError:
            pass  # its fd was closed above
    monkeypatch.setattr(sys, "stdin", None)
    assert stdin_is_closed()


# -- D6: links and non-regular files are not rewritten in place ---------------------------


def test_in_place_on_a_symbolic_link_is_refused(log: Path) -> None:
    link = log.with_name("l.mcap")
    link.symlink_to(log.name)
    before = log.read_bytes()
    r = cli("denoise", str(link), *DENOISE)
    assert r.exit_code == 1
    assert "is a symbolic link" in one_error_line(r.stderr, str(link))
    assert link.is_symlink() and os.readlink(link) == log.name
    assert log.read_bytes() == before
    _no_leftovers(log.parent)
    r = cli("denoise", str(log), *DENOISE)  # the link's target path is fine
    assert r.exit_code == 0, r.stderr
    assert _annotated(link)


def test_in_place_on_dev_stdin_writes_nothing_anywhere(sim: Path) -> None:
    p = subprocess.run(
        [sys.executable, "-m", "tdoa_cli", "denoise", "/dev/stdin", *DENOISE],
        input=sim.read_bytes(),
        capture_output=True,
    )
    assert p.returncode == 1
    assert "is a symbolic link" in one_error_line(p.stderr.decode(), "/dev/stdin")
    assert not [n for n in os.listdir("/dev") if n.startswith("stdin.kept-")]


def test_in_place_on_a_device_is_refused_before_reading(tmp_path: Path) -> None:
    r = cli("denoise", os.devnull, *DENOISE)
    assert r.exit_code == 1
    assert "is not a regular file" in one_error_line(r.stderr, os.devnull)


# -- D7: metadata of the rewritten file ----------------------------------------------------


def test_hard_linked_file_is_refused_in_place_unless_force(log: Path) -> None:
    other = log.with_name("other.mcap")
    os.link(log, other)
    before = log.read_bytes()
    r = cli("denoise", str(log), *DENOISE)
    assert r.exit_code == 1
    assert "has 2 hard links" in one_error_line(r.stderr, str(log))
    assert log.read_bytes() == before and os.path.samefile(log, other)
    _no_leftovers(log.parent)
    r = cli("denoise", str(log), *DENOISE, "--force")
    assert r.exit_code == 0, r.stderr
    assert _annotated(log) and other.read_bytes() == before  # detached, as documented
    assert os.stat(log).st_nlink == 1


def test_read_only_file_is_refused_in_place_unless_force(log: Path) -> None:
    log.chmod(0o444)
    before = log.read_bytes()
    r = cli("denoise", str(log), *DENOISE)
    assert r.exit_code == 1
    assert "is read-only" in one_error_line(r.stderr, str(log))
    assert log.read_bytes() == before
    _no_leftovers(log.parent)
    r = cli("denoise", str(log), *DENOISE, "--force")
    assert r.exit_code == 0, r.stderr
    assert _annotated(log) and stat.S_IMODE(os.stat(log).st_mode) == 0o444


@pytest.mark.parametrize("mode", [0o4755, 0o2750, 0o1644, 0o6640], ids=oct)
def test_in_place_clears_setuid_setgid_and_sticky_bits(log: Path, mode: int) -> None:
    log.chmod(mode)
    r = cli("denoise", str(log), *DENOISE)
    assert r.exit_code == 0, r.stderr
    assert _annotated(log) and stat.S_IMODE(os.stat(log).st_mode) == mode & 0o777


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() != 0, reason="chown needs root")
def test_in_place_keeps_owner_and_group(log: Path) -> None:
    os.chown(log, 1234, 5678)
    r = cli("denoise", str(log), *DENOISE)
    assert r.exit_code == 0, r.stderr
    st = os.stat(log)
    assert _annotated(log) and (st.st_uid, st.st_gid) == (1234, 5678)


# -- D9: an -o that names the input --------------------------------------------------------


@pytest.mark.parametrize("spelling", ["same", "dot", "absolute", "symlink", "hardlink"])
def test_output_naming_the_input_is_refused(
    log: Path, monkeypatch: pytest.MonkeyPatch, spelling: str
) -> None:
    monkeypatch.chdir(log.parent)
    if spelling == "symlink":
        Path("l.mcap").symlink_to(log.name)
    if spelling == "hardlink":
        os.link(log.name, "h.mcap")
    out = {
        "same": log.name,
        "dot": f"./{log.name}",
        "absolute": str(log),
        "symlink": "l.mcap",
        "hardlink": "h.mcap",
    }[spelling]
    before = log.read_bytes()
    for force in ((), ("--force",)):
        r = cli("denoise", log.name, *DENOISE, "-o", out, *force)
        assert r.exit_code == 1
        line = one_error_line(r.stderr, out)
        assert "is this command's input; drop -o to annotate" in line
        assert log.read_bytes() == before
    _no_leftovers(log.parent)


def test_output_folder_of_several_inputs_that_holds_them_is_refused(log: Path) -> None:
    second = log.with_name("second.mcap")
    shutil.copyfile(log, second)
    before = log.read_bytes()
    r = cli("denoise", str(log), str(second), *DENOISE, "-o", str(log.parent))
    assert r.exit_code == 1
    assert "is this command's input" in one_error_line(r.stderr, str(log))
    assert log.read_bytes() == before == second.read_bytes()
