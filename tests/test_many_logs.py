"""Many-logs mode of ``denoise`` and ``report``: several files in one command, locally or one
task per file on a Dask cluster (the ``dask`` extra).

The cluster tests start tdoa's local cluster of worker processes (``dask_client``:
``LocalCluster``, HTTP on a free port), one per size for the whole module, and check that the
outputs are the bytes of the local run with 1 and with 2 workers (three files: two run at once,
and one of the two workers runs two files); skipped when dask is not installed. The cluster is
ready before the first task is sent (``Client`` waits for the workers), so nothing races with
time.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner
from mcap.reader import make_reader

from tdoa_cli.analysis import denoise as dn
from tdoa_cli.analysis.report import build_report
from tdoa_cli.cli.main import main
from tdoa_cli.errors import ConfigError, LogFormatError, MissingExtraError

ROOT = Path(__file__).resolve().parents[1]
LOGS = ("paper-20m-90kmh.mcap", "rstd-30m-90kmh-k8.mcap", "paper-30m-50kmh.mcap")


@pytest.fixture(scope="module")
def inputs(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    folder = tmp_path_factory.mktemp("in")
    out = []
    for name in LOGS:
        shutil.copy(ROOT / "sample_logs" / name, folder / name)
        out.append(folder / name)
    return out


def _opts() -> dn.DenoiseOptions:
    return dn.plan(dn.DenoiseRequest(filters=("ages",), command="tdoa denoise (test)"))


@pytest.fixture(scope="module")
def local_outputs(inputs: list[Path], tmp_path_factory: pytest.TempPathFactory) -> list[bytes]:
    """Each log annotated alone by ``denoise`` (the reference)."""
    folder = tmp_path_factory.mktemp("local")
    out = []
    for src in inputs:
        target = folder / src.name
        dn.denoise(str(src), str(target), _opts())
        out.append(target.read_bytes())
    return out


def _jobs(inputs: list[Path], folder: Path) -> list[tuple[str, str]]:
    return [(str(p), str(folder / p.name)) for p in inputs]


def test_many_logs_locally_are_the_single_runs(inputs, local_outputs, tmp_path):
    jobs = _jobs(inputs, tmp_path)
    results = list(dn.denoise_many(jobs, _opts()))
    assert [r.windows > 0 for r in results] == [True] * len(inputs)  # type: ignore[union-attr]
    assert [Path(t).read_bytes() for _, t in jobs] == local_outputs


@pytest.fixture(scope="module", params=[1, 2], ids=["1-worker", "2-workers"])
def cluster(request: pytest.FixtureRequest) -> Any:
    """tdoa's own local cluster (``dask_client(None, n)``) of 1 and of 2 worker processes.

    One cluster per size serves every test of this module that does not stop it: the
    ``--scheduler`` tests send it their tasks through its address, and the check of the workers'
    environment runs on it.
    """
    pytest.importorskip("distributed")
    from tdoa_cli.analysis.cluster import dask_client

    with pytest.MonkeyPatch.context() as mp:
        # a value exported here would reach the workers by inheritance, not from Dask's nanny
        mp.delenv("MALLOC_TRIM_THRESHOLD_", raising=False)
        with dask_client(None, request.param) as client:
            client.wait_for_workers(request.param)
            yield client


@pytest.mark.slow
def test_denoise_on_a_dask_cluster_writes_the_bytes_of_the_local_run(
    cluster, inputs, local_outputs, tmp_path
):
    jobs = _jobs(inputs, tmp_path)
    results = list(dn.denoise_many(jobs, _opts(), scheduler=cluster.scheduler.address))
    assert all(isinstance(r, dn.DenoiseResult) for r in results)
    assert [Path(t).read_bytes() for _, t in jobs] == local_outputs


@pytest.mark.slow
def test_report_on_a_dask_cluster_is_the_local_table(cluster, inputs, local_outputs, tmp_path):
    files = []
    for src, data in zip(inputs, local_outputs, strict=True):
        (tmp_path / src.name).write_bytes(data)
        files.append(str(tmp_path / src.name))
    args = ["-q", "report", *files, "--format", "json", "--bootstrap", "200"]
    local = CliRunner().invoke(main, args)
    remote = CliRunner().invoke(main, [*args, "--scheduler", cluster.scheduler.address])
    assert local.exit_code == 0 and remote.exit_code == 0, remote.output
    assert remote.output == local.output
    assert len(json.loads(local.output)["rows"]) >= 2 * len(files)


def _without_command(path: Path) -> list[Any]:
    """Every record of an MCAP as values, the metadata's ``command`` (the invocation) dropped."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        msgs = [
            (c.topic, s.name if s else "", m.log_time, m.publish_time, m.sequence, m.data)
            for s, c, m in reader.iter_messages(log_time_order=False)
        ]
        meta = [
            (r.name, {k: v for k, v in r.metadata.items() if k != "command"})
            for r in reader.iter_metadata()
        ]
    return [msgs, meta]


@pytest.mark.slow
def test_cli_many_logs_with_workers(inputs, local_outputs, tmp_path):
    pytest.importorskip("distributed")
    out = tmp_path / "out"
    out.mkdir()
    res = CliRunner().invoke(
        main, ["-q", "denoise", *map(str, inputs), "-o", str(out), "-f", "ages", "--workers", "2"]
    )
    assert res.exit_code == 0, res.output
    ref = tmp_path / "ref.mcap"
    for src, data in zip(inputs, local_outputs, strict=True):
        ref.write_bytes(data)
        assert _without_command(out / src.name) == _without_command(ref)


def test_cli_many_logs_locally_into_a_folder(inputs, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    res = CliRunner().invoke(main, ["denoise", *map(str, inputs[:2]), "-o", str(out)])
    assert res.exit_code == 0, res.output
    assert "2 of 2 log(s) annotated" in res.output
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in inputs[:2])


def test_a_bad_log_among_many_fails_alone(inputs, tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap at all")
    out = tmp_path / "out"
    out.mkdir()
    res = CliRunner().invoke(main, ["denoise", str(inputs[0]), str(bad), "-o", str(out)])
    assert res.exit_code == 1, res.output
    assert (out / inputs[0].name).exists() and not (out / "bad.mcap").exists()
    assert "1 of 2 log(s) annotated" in res.output
    assert "Traceback" not in res.output
    assert res.output.count("bad.mcap") >= 1


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (["a.mcap", "b.mcap", "-o", "nofolder"], "existing folder"),
        (["a.mcap", "-", "-o", "."], "stdin"),
        (["a.mcap", "a.mcap"], "given twice"),
    ],
)
def test_many_logs_usage_errors(inputs, tmp_path, monkeypatch, args, match):
    monkeypatch.chdir(tmp_path)
    for name in ("a.mcap", "b.mcap"):
        shutil.copy(inputs[0], tmp_path / name)
    res = CliRunner().invoke(main, ["denoise", *args])
    assert res.exit_code == 2, res.output
    assert match in res.output
    assert len(res.output.strip().splitlines()) == 1


def test_same_file_names_into_one_folder_are_refused(tmp_path):
    (tmp_path / "x").mkdir()
    (tmp_path / "y").mkdir()
    with pytest.raises(ConfigError, match="two logs named a.mcap"):
        dn.many_targets([str(tmp_path / "x" / "a.mcap"), str(tmp_path / "y" / "a.mcap")], str(tmp_path))


def test_report_a_bad_file_is_the_error_of_the_local_run(inputs, tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n garbage")
    with pytest.raises(LogFormatError, match="bad.mcap"):
        build_report([str(inputs[0]), str(bad)])


def test_without_dask_the_cluster_options_name_the_extra(inputs, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "dask.distributed", None)
    jobs = _jobs(inputs[:1], tmp_path)
    with pytest.raises(MissingExtraError, match=r"tdoa-cli\[dask\]"):
        list(dn.denoise_many(jobs, _opts(), workers=1))
    res = CliRunner().invoke(main, ["report", str(inputs[0]), "--workers", "1"])
    assert res.exit_code == 1 and "tdoa-cli[dask]" in res.output
    assert not (tmp_path / inputs[0].name).exists()


def test_stdin_stays_local(inputs):
    res = CliRunner().invoke(main, ["denoise", "-", "-o", "-", "--workers", "1"], input=b"")
    assert res.exit_code == 2 and "stay local" in res.output


@pytest.mark.slow
def test_local_cluster_workers_do_not_trim_memory_at_every_free(cluster):
    """Dask's MALLOC_TRIM_THRESHOLD_=65536 made every deployment 1.5x dearer: tdoa's local
    cluster spawns its workers without it (the thread settings of Dask stay). The module's
    cluster is started with the variable unset here, so a value in a worker could only come
    from Dask's nanny; every worker of the 1- and the 2-worker cluster is asked."""
    import os

    envs = cluster.run(lambda: os.environ.get("MALLOC_TRIM_THRESHOLD_"))
    assert len(envs) == len(cluster.scheduler_info()["workers"]) >= 1
    assert list(envs.values()) == [None] * len(envs)


@pytest.mark.slow
def test_local_cluster_workers_run_without_the_dashboard_samplers(cluster):
    """No statistical profiler in the workers, the event-loop health check every second (not
    every 20 ms), in every worker and the scheduler: ``LOCAL_CLUSTER_CONFIG`` reached them."""

    def probe(dask_worker: Any) -> tuple[bool, float]:  # pickled by value (nested)
        return "profile" in dask_worker.periodic_callbacks, dask_worker._tick_interval

    got = cluster.run(probe)
    assert len(got) == len(cluster.scheduler_info()["workers"]) >= 1
    assert list(got.values()) == [(False, 1.0)] * len(got)
    assert cluster.run_on_scheduler(lambda dask_scheduler: dask_scheduler._tick_interval) == 1.0


@pytest.mark.slow
def test_a_local_cluster_left_by_an_error_ends_its_busy_worker_at_once(monkeypatch, tmp_path):
    """Leaving ``dask_client``'s local cluster by an exception (a signal that stops the command)
    does not wait for the running task: the worker gets SIGTERM at once, removes its temporary
    and exits 143, where Dask's graceful close would wait for the task (here: forever, a FIFO
    nobody writes) and SIGKILL the worker after its timeout (exit -9)."""
    distributed = pytest.importorskip("distributed")
    import os
    import signal
    import time

    from tdoa_cli.analysis.cluster import dask_client

    made: list[Any] = []

    class Recorded(distributed.LocalCluster):  # type: ignore[misc]
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            made.append(self)

    monkeypatch.setattr("dask.distributed.LocalCluster", Recorded)
    started = tmp_path / "started"
    never = tmp_path / "never-written"
    os.mkfifo(never)

    def busy(folder: str, started: str, never: str) -> None:  # pickled by value (nested)
        from tdoa_cli.io import textout

        textout.create_temporary(folder, ".part")
        open(started, "w").close()
        with open(never):  # blocks: no writer ever opens the FIFO
            pass

    with pytest.raises(RuntimeError, match="the command stops"):
        with dask_client(None, 1) as client:
            fut = client.submit(busy, str(tmp_path), str(started), str(never), pure=False)
            hang_guard = time.monotonic() + 120.0  # turns a hang into a failure, nothing more
            while not started.exists():  # synchronisation point: the task holds its temporary
                assert not fut.done(), fut.exception()
                assert time.monotonic() < hang_guard, "the task never started"
                time.sleep(0.01)  # polling only: the outcome does not depend on how long this takes
            (nanny,) = made[0].workers.values()
            worker = nanny.process.process
            raise RuntimeError("the command stops")
    assert worker.exitcode == 128 + signal.SIGTERM
    assert sorted(p.name for p in tmp_path.iterdir()) == ["never-written", "started"]
