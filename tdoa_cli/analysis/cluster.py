"""Independent per-file tasks on a Dask cluster (the optional ``dask`` extra): many-logs mode.

``tdoa denoise`` and ``tdoa report`` over many logs run one task per file. Locally the files are
done one after another in this process; with ``scheduler`` (an address such as
``tcp://host:8786``) or ``workers`` (a local cluster of that many single-threaded processes)
each file is a task of a Dask distributed cluster (docs/cluster.md). The results come back in
the order of the files, whatever the order in which the tasks finished, so the outputs are
those of the local run byte for byte: a task computes one file from its own bytes alone.

Dask is imported only here and only when a cluster is asked for, so the default install (no
extra) and the local path never import it. A task's expected failures (:class:`TdoaError`) come
back as values, so that one bad file does not cancel the others.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
from collections.abc import Callable, Collection, Iterator, Sequence
from typing import Any, TypeVar

from tdoa_cli import __version__
from tdoa_cli.errors import ConfigError, MissingExtraError, TdoaError

#: How long a ``scheduler`` is given to answer, s.
CONNECT_TIMEOUT_S = 10

T = TypeVar("T")
R = TypeVar("R")


def check_cluster_options(scheduler: str | None, workers: int | None) -> None:
    """Refuse ``scheduler`` with ``workers`` and a worker count outside 1..4096.

    Raises
    ------
    ConfigError
        Both are given, or ``workers`` is not an integer in 1..4096.
    """
    if scheduler is not None and workers is not None:
        raise ConfigError(
            "--scheduler and --workers exclude each other: a remote cluster has its own workers",
            option="workers",
        )
    if workers is not None and (
        isinstance(workers, bool) or not isinstance(workers, int) or not 1 <= workers <= 4096
    ):
        raise ConfigError(f"--workers must be an integer in 1..4096, got {workers!r}", option="workers")


def _worker_version() -> str:
    return __version__


@contextlib.contextmanager
def spawn_with_signals_blocked(signals: Collection[int]) -> Iterator[None]:
    """Block ``signals`` in this thread while worker processes (and threads) are started here.

    Threads created meanwhile and the processes they or this thread spawn inherit the block (a
    blocked mask survives ``fork`` and ``exec``), so a signal a terminal sends to the whole
    process group (Ctrl-C) never reaches a newborn worker before it is set up: the parent alone
    handles it. A signal arriving meanwhile stays pending and is handled as soon as the block
    is lifted, so it is never lost. multiprocessing starts its resource tracker with SIGINT and
    SIGTERM blocked and then *unblocks* them in the calling thread (CPython 3.11,
    ``multiprocessing/resource_tracker.py``); it is started here first, before the block, so it
    is not started again under it. Only in the main thread of a POSIX system; elsewhere nothing
    is blocked.
    """
    if not hasattr(signal, "pthread_sigmask") or (
        threading.current_thread() is not threading.main_thread()
    ):
        yield  # pragma: no cover - Windows, or a caller in another thread
        return
    from multiprocessing import resource_tracker

    resource_tracker.ensure_running()
    old = signal.pthread_sigmask(signal.SIG_BLOCK, signals)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _temporaries_plugin() -> Any:
    """Return a Dask worker plugin by which a worker that is shut down removes its temporaries.

    A task writes its output to a ``.tdoa-*.part`` file and renames it at the end. A shut-down
    (the command stopped by Ctrl-C, SIGTERM or SIGHUP) ends a worker mid-task without running
    the task's clean-up, so the worker removes what its tasks left: on a graceful close (the
    plugin's ``teardown``) and on SIGTERM, which the nanny sends to a worker that does not close
    in time. Only files this process created and has not committed are touched
    (:func:`tdoa_cli.io.textout.remove_temporaries`).
    """
    import os

    from distributed import WorkerPlugin

    from tdoa_cli.io.textout import remove_temporaries

    def _on_sigterm(signum: int, frame: object) -> None:
        remove_temporaries()
        os._exit(128 + signum)

    class RemoveTemporaries(WorkerPlugin):
        name = "tdoa-remove-temporaries"

        def setup(self, worker: Any) -> None:
            if threading.current_thread() is threading.main_thread():
                signal.signal(signal.SIGTERM, _on_sigterm)

        def teardown(self, worker: Any) -> None:
            remove_temporaries()

    return RemoveTemporaries()


#: Dask settings of tdoa's local cluster (its scheduler, nannies and workers). Every Dask server
#: checks its event loop's health every 20 ms and samples system metrics every 500 ms, and every
#: worker samples its threads' stacks every 10 ms for the dashboard's profile: about 3 % of a core
#: per process while idle, for a dashboard tdoa does not serve (measured on this machine, an idle
#: cluster of 2 workers over 8 s: 0.26 CPU-s in the calling process and 0.2 per worker by default,
#: 0.04 and 0.05 with these). Heartbeats, the memory monitor and the scheduling are untouched.
LOCAL_CLUSTER_CONFIG: dict[str, Any] = {
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "1s",
    "distributed.admin.system-monitor.interval": "5s",
}

#: environment variables Dask's nanny sets in a worker it spawns that tdoa's local cluster drops
DROPPED_WORKER_ENVIRON = ("MALLOC_TRIM_THRESHOLD_",)


def worker_environ() -> dict[str, Any]:
    """Return Dask's pre-spawn environment of a worker without :data:`DROPPED_WORKER_ENVIRON`.

    Dask sets ``MALLOC_TRIM_THRESHOLD_=65536`` so that a worker hands freed memory back to the
    system at once. The study's NumPy code allocates and frees arrays of a few hundred kB by
    the thousand; with that setting each one is a fresh ``mmap`` and its page faults, and a
    deployment took 1.5-1.7x the CPU of the same task in a plain process (0.75-0.85 against
    0.48-0.52 s, ``docs/cluster.md``). The BLAS and OpenMP thread settings (1) are kept; a value
    the user exports still reaches the workers by inheritance.
    """
    import dask

    env = dict(dask.config.get("distributed.nanny.pre-spawn-environ", default={}) or {})
    for name in DROPPED_WORKER_ENVIRON:
        env.pop(name, None)
    return env


#: how long :func:`end_local_workers` waits for the cluster's event loop to tell the nannies, s
_NANNY_NOTICE_TIMEOUT_S = 5.0


def end_local_workers(cluster: Any) -> None:
    """End the worker processes of the local ``cluster`` now, by SIGTERM, without restarts.

    A command stopped by a signal (or left by an error) abandons its running tasks. Dask's
    graceful close would let each worker finish the task it is running first (up to 4 s of a
    whole file's ``denoise`` or a deployment, before the nanny kills it): CPU spent on results
    nobody reads. Each nanny is first told that its worker is going away on purpose (so it
    starts no new one); then each worker gets SIGTERM, on which the worker plugin removes its
    temporaries and exits (:func:`_temporaries_plugin`; a worker that has not set the plugin up
    yet has no task and ends by SIGTERM's default action). The cluster's close that follows
    then only joins processes that have ended.
    """
    import os

    nannies = list(getattr(cluster, "workers", {}).values())

    async def _closing() -> None:
        for nanny in nannies:
            with contextlib.suppress(AttributeError):
                nanny.close_gracefully(reason="tdoa-stopped")

    with contextlib.suppress(Exception):  # a loop that does not answer: SIGTERM them anyway
        cluster.sync(_closing, callback_timeout=_NANNY_NOTICE_TIMEOUT_S)
    for nanny in nannies:
        pid = getattr(nanny, "pid", None)
        if isinstance(pid, int) and pid > 0:
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGTERM)


@contextlib.contextmanager
def _dask_log_off() -> Iterator[None]:
    """Keep Dask's log handlers (the ``distributed`` logger's stream handlers) off meanwhile.

    ``LocalCluster(silence_logs=...)`` turns them off only until its own close ends; the
    connections that ended workers leave behind can still be reported after that (a
    "Batched Comm Closed" traceback on stderr, seen once in the signal tests after the workers
    were ended by :func:`end_local_workers`). Kept off until the cluster and its event loop
    are closed, then restored. Left by an exception (a signal that stops the command) the log
    stays off: a cluster that the signal interrupted while it started is closed only when the
    process exits (Dask's ``atexit`` hook), and its close must stay quiet too.
    """
    handlers = [
        h for h in logging.getLogger("distributed").handlers if isinstance(h, logging.StreamHandler)
    ]
    old = [h.level for h in handlers]
    for h in handlers:
        h.setLevel(logging.CRITICAL)
    yield
    for h, level in zip(handlers, old, strict=True):
        h.setLevel(level)


@contextlib.contextmanager
def dask_client(scheduler: str | None, workers: int | None) -> Iterator[Any]:
    """Yield a ``dask.distributed.Client`` of the cluster at ``scheduler`` or a local one.

    The local cluster has ``workers`` single-threaded worker processes (its HTTP port free); it is
    shut down on leaving. A remote cluster must answer within :data:`CONNECT_TIMEOUT_S` and
    run this ``tdoa`` version on every worker.

    Raises
    ------
    MissingExtraError
        dask or distributed is not installed.
    ConfigError
        The scheduler does not answer, or its workers run another ``tdoa`` version.
    """
    check_cluster_options(scheduler, workers)
    try:
        import dask
        from dask.distributed import Client, LocalCluster
    except ImportError as err:
        raise MissingExtraError(
            "a Dask cluster needs dask and distributed, the 'dask' extra: "
            "pip install 'tdoa-cli[dask]'"
        ) from err
    with contextlib.ExitStack() as stack:
        if scheduler is not None:
            try:
                client = stack.enter_context(Client(scheduler, timeout=CONNECT_TIMEOUT_S))
            except (OSError, TimeoutError, ValueError) as err:
                raise ConfigError(
                    f"--scheduler {scheduler}: cannot connect to a Dask scheduler there "
                    f"({type(err).__name__}); check the address (tcp://HOST:8786) and that the "
                    "scheduler runs",
                    option="scheduler",
                ) from err
            found = set(client.run(_worker_version).values())
            if found - {__version__}:
                raise ConfigError(
                    f"--scheduler {scheduler}: the Dask workers run tdoa "
                    f"{', '.join(sorted(found))}, this is {__version__}: install the same "
                    "version on every worker",
                    option="scheduler",
                )
        else:
            stack.enter_context(_dask_log_off())  # left last: after the cluster's own close
            # Ctrl-C never reaches a worker (it would print a traceback each): the parent
            # handles it and shuts the cluster down. SIGTERM and SIGHUP stay unblocked: they
            # end a worker silently by their default action.
            with (
                spawn_with_signals_blocked({signal.SIGINT}),
                dask.config.set(
                    {**LOCAL_CLUSTER_CONFIG, "distributed.nanny.pre-spawn-environ": worker_environ()}
                ),
            ):
                cluster = stack.enter_context(
                    LocalCluster(
                        n_workers=workers,
                        threads_per_worker=1,
                        processes=True,
                        dashboard_address="127.0.0.1:0",  # no fixed port (8787 may be taken)
                        # no Dask log on stderr: a shut-down after Ctrl-C cancels running
                        # tasks and breaks heartbeats, which Dask reports as warnings and
                        # errors; a task's own failure still reaches the caller as its result
                        silence_logs=logging.CRITICAL,
                    )
                )
            client = stack.enter_context(Client(cluster))
            client.register_plugin(_temporaries_plugin())
            try:
                yield client
            except BaseException:
                end_local_workers(cluster)
                raise
            return
        yield client


def _guarded(fn: Callable[..., R], item: Any, kwargs: dict[str, Any]) -> R | TdoaError:
    """Run ``fn(item, **kwargs)``; a :class:`TdoaError` is returned, not raised."""
    try:
        return fn(item, **kwargs)
    except TdoaError as err:
        return err


def map_files(
    fn: Callable[..., R],
    items: Sequence[T],
    *,
    scheduler: str | None = None,
    workers: int | None = None,
    **kwargs: Any,
) -> Iterator[R | TdoaError]:
    """Yield ``fn(item, **kwargs)`` for every item, in the order of ``items``.

    Locally (neither ``scheduler`` nor ``workers``) one after another in this process; else one
    Dask task per item (``fn`` and ``kwargs`` must pickle; ``fn`` a module-level function). A
    :class:`TdoaError` of an item is yielded in its place; any other exception propagates.
    """
    if scheduler is None and workers is None:
        for item in items:
            yield _guarded(fn, item, kwargs)
        return
    with dask_client(scheduler, workers) as client:
        futures = [
            client.submit(_guarded, fn, item, kwargs, pure=False) for item in items
        ]
        for fut in futures:  # in the order of the files, not of completion
            yield fut.result()
            fut.release()
