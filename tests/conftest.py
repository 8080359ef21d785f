"""Shared fixtures and helpers: small deployments and windows built in memory (no binaries
committed), small simulated logs (`logs`), and a command held at its commit rename
(`held_at_commit`)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from tdoa_cli.cli.main import main
from tdoa_cli.model.batch import Deployment, Origin, PrsConfig, WindowBatch
from tdoa_cli.model.constants import C_MPS


def toy_deployment(
    n: int = 6, seed: int = 1, *, rtd: bool = True, origin: bool = True
) -> Deployment:
    rng = np.random.default_rng(seed)
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False) + rng.uniform(0, 0.3, n)
    rad = rng.uniform(60, 120, n)
    pos = np.stack([rad * np.cos(ang), rad * np.sin(ang), rng.uniform(0, 5, n)], axis=1)
    return Deployment(
        gnb_ids=np.arange(10, 10 + n, dtype=np.int64),
        positions_m=pos,
        prs=PrsConfig(),
        rtd_offset_s=rng.normal(0, 1e-6, n) if rtd else None,
        rtd_quality_s=np.zeros(n) if rtd else None,
        pci=np.arange(n, dtype=np.int64),
        tx_power_dbm=15.0,
        noise_floor_dbm=-91.0,
        origin=Origin(49.4401, 7.7491, 250.0) if origin else None,
    )


def toy_batch(
    dep: Deployment,
    b: int = 20,
    k: int = 5,
    *,
    kind: str = "toa",
    seed: int = 2,
    sigma_m: float = 0.0,
    t0_ns: int = 1_000_000_000_000,
) -> WindowBatch:
    """Windows of a constant-velocity flight at 30 m, exact or with white noise ``sigma_m``."""
    rng = np.random.default_rng(seed)
    n = dep.n_gnbs
    batch = WindowBatch.empty(b, k, n, kind)  # type: ignore[arg-type]
    period_ns = 20_000_000
    occ = np.arange(b)[:, None] * k + np.arange(k)[None, :]
    batch.t_ns = t0_ns + occ * period_ns
    vel = np.array([20.0, 10.0, 0.0])
    p0 = np.array([-40.0, -20.0, 30.0])
    t_s = (batch.t_ns - t0_ns) * 1e-9
    pos = p0 + t_s[..., None] * vel
    d = np.linalg.norm(pos[:, :, None, :] - dep.positions_m[None, None], axis=-1)
    noise = rng.normal(0, sigma_m, d.shape) if sigma_m > 0 else np.zeros_like(d)
    off = dep.rtd_offset_s if dep.rtd_offset_s is not None else np.zeros(n)
    toa = (d + noise) / C_MPS + off
    batch.window_id = np.arange(b, dtype=np.int64)
    batch.snr_db = rng.uniform(10, 30, (b, k, n))
    batch.valid = np.ones((b, k, n), dtype=bool)
    if kind == "rstd":
        batch.ref = np.zeros(b, dtype=np.int64)
        batch.value_s = toa - toa[:, :, :1]
        batch.valid[:, :, 0] = False
        batch.value_s[:, :, 0] = np.nan
    else:
        batch.value_s = toa
    batch.tq_value = np.full((b, k, n), 5, dtype=np.int64)
    batch.tq_resolution_m = np.full((b, k, n), 0.1)
    batch.truth_pos_m = pos
    batch.truth_vel_mps = np.broadcast_to(vel, pos.shape).copy()
    batch.truth_los = np.ones((b, k, n), dtype=np.int8)
    return batch


@pytest.fixture
def dep() -> Deployment:
    return toy_deployment()


@pytest.fixture(autouse=True)
def _no_terminal_width(monkeypatch: pytest.MonkeyPatch) -> None:
    """Tables off a terminal follow ``COLUMNS`` when it is set; a shell's COLUMNS must not
    narrow the tables tests read (tests of the narrow layout set it themselves)."""
    monkeypatch.delenv("COLUMNS", raising=False)


# --------------------------------------------------------------------------------------------
# the order in which two worker processes take the files (docs/testing.md, "Scheduling")
# --------------------------------------------------------------------------------------------
def pytest_configure(config: pytest.Config) -> None:
    """Set up the run: SIGINT's default action, and the order of the files on two workers.

    A shell without job control starts a background command (``pytest ... &``, a CI step run
    that way) with SIGINT ignored, and the tests' children inherit that: the tests that send
    Ctrl-C to a ``tdoa`` process would see it ignored (which is right for ``tdoa``: it keeps
    an ignored SIGINT ignored) and fail for a reason outside the code under test. So SIGINT
    gets its default action back. On pytest-xdist's controller the files are handed out in the
    collection's order (below).
    """
    import signal

    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    if not hasattr(config, "workerinput") and hasattr(config.option, "loadscopereorder"):
        # xdist's own order (most tests first) puts the few-but-long files last, where one
        # worker may run one alone while the other is idle
        config.option.loadscopereorder = False


@pytest.hookimpl(trylast=True)
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """On an xdist worker: the files with ``slow`` tests first (most of them first), then the
    others by number of tests; within a file the order is pytest's. Every worker collects the
    same files, so all compute the same order; a run in one process keeps the file order."""
    if not hasattr(config, "workerinput"):
        return
    files: dict[str, list[pytest.Item]] = {}
    for item in items:
        files.setdefault(item.nodeid.split("::", 1)[0], []).append(item)

    def weight(name: str) -> tuple[int, int]:
        group = files[name]
        return -sum(1 for i in group if i.get_closest_marker("slow") is not None), -len(group)

    items[:] = [item for name in sorted(files, key=weight) for item in files[name]]


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Simulated TOA and RSTD logs (raw) and their denoised versions (with estimates)."""
    d = tmp_path_factory.mktemp("logs")
    out = {}
    for kind in ("toa", "rstd"):
        raw, den = d / f"{kind}.mcap", d / f"{kind}-d.mcap"
        r = CliRunner().invoke(
            main,
            [
                *("simulate", "--windows", "12", "-k", "4", "--gnbs", "6", "--kind", kind),
                *("--seed", "3", "-o", str(raw)),
            ],
        )
        assert r.exit_code == 0, r.stderr
        r = CliRunner().invoke(main, ["denoise", str(raw), "--no-foxglove", "-o", str(den)])
        assert r.exit_code == 0, r.stderr
        out[kind], out[f"{kind}-d"] = raw, den
    return out


# The command with its commit held: at the Nth rename onto a target (os.replace, os.rename, or
# the no-replace rename of tdoa_cli.io.textout) it says so on the file descriptor given first,
# then waits for a line on stdin before going on. Later renames go on at once.
_HOLD_AT_COMMIT = """
import os, runpy, sys
fd, nth = int(sys.argv[1]), int(sys.argv[2])
calls = [0]
def held(real):
    def call(*args, **kwargs):
        calls[0] += 1
        if calls[0] == nth:
            os.write(fd, b"commit\\n")
            os.close(fd)
            sys.stdin.readline()
        return real(*args, **kwargs)
    return call
os.replace, os.rename = held(os.replace), held(os.rename)
from tdoa_cli.io import textout
if hasattr(textout, "rename_noreplace"):
    textout.rename_noreplace = held(textout.rename_noreplace)
sys.argv = ["tdoa", *sys.argv[3:]]
runpy.run_module("tdoa_cli", run_name="__main__")
"""


def held_at_commit(args: list[str], cwd: Path, nth: int = 1) -> subprocess.Popen[bytes]:
    """Start ``tdoa ARGS`` and return it once it waits at its ``nth`` commit rename.

    Every rename that commits an output (``os.replace``, ``os.rename``, the no-clobber
    ``textout.rename_noreplace``) is counted; at the ``nth`` the command says so on a pipe and
    waits for a line on its stdin (``proc.communicate(b"go\\n")`` lets it go on). An
    interruption sent meanwhile lands after the complete pass and before that rename.
    """
    r, w = os.pipe()
    proc = subprocess.Popen(
        [sys.executable, "-c", _HOLD_AT_COMMIT, str(w), str(nth), *args],
        cwd=cwd,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        pass_fds=(w,),
    )
    os.close(w)
    with os.fdopen(r, "rb") as said:
        line = said.readline()  # b"" if the command exited without reaching that commit
    assert line == b"commit\n", proc.communicate()
    return proc
