"""The ``tdoa`` command line: parse options, make one library call, render.

Exit codes: 0 ok (unsolved windows are results, counted in the summary, not failures), 1
failure, 2 usage error, 3 finished but some input could not be read (skipped or damaged records,
dropped measurements), 4 ``report --requirement``: some chain misses a target, 129 hung up (SIGHUP), 130 interrupted (Ctrl-C, SIGINT), 143 terminated
(SIGTERM); on each signal the temporary output is removed and one line is printed. Errors are
one line on stderr (``tdoa: error: ...``); ``--debug`` shows the
traceback.
"""

from __future__ import annotations

import contextlib
import functools
import io
import os
import signal
import sys
import threading
import traceback
from typing import Any, TextIO, cast

import click

from tdoa_cli import __version__
from tdoa_cli.cli.commands import COMMANDS
from tdoa_cli.cli.tools import STATE
from tdoa_cli.errors import DataLossError, LogFormatError, OutputError, TdoaError
from tdoa_cli.io.safetext import printable
from tdoa_cli.io.textout import GuardedWriter, remove_temporaries


class _Stopped(BaseException):
    """A signal stops the command.

    It unwinds like KeyboardInterrupt (every context manager removes its temporary file) but is
    not caught by click, which would print a blank line.
    """

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


#: signal -> (exit code, the one line printed)
_STOPS: dict[int, tuple[int, str]] = {
    signal.SIGINT: (130, "tdoa: interrupted"),
    signal.SIGTERM: (143, "tdoa: terminated (SIGTERM)"),
    signal.SIGHUP: (129, "tdoa: hung up (SIGHUP)"),
}


def _raise_stopped(signum: int, frame: object) -> None:
    raise _Stopped(signum)


@contextlib.contextmanager
def _stop_on_signals() -> Any:
    """SIGTERM and SIGHUP stop the command like Ctrl-C (the previous handlers come back after)."""
    old: dict[signal.Signals, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGHUP):
            with contextlib.suppress(ValueError, OSError):
                old[sig] = signal.signal(sig, _raise_stopped)
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


def _error(text: str) -> None:
    """Print the one error line on stderr.

    Control characters (a file may supply them, e.g. in a chain id or a path) are escaped, so it
    stays one line and cannot drive the terminal.
    """
    click.echo(f"tdoa: error: {printable(text)}", err=True)


#: errors of the Python runtime that hostile *data* can cause while a file is read: named with
#: the file (``tdoa_input``, set by the reader) they are that file's problem, not a bug
_DATA_LIMITS: dict[type[BaseException], str] = {
    RecursionError: "holds data nested too deeply to read",
    OverflowError: "holds a number out of range",
    MemoryError: "holds more data than fits in memory",
}


def _input_limit(e: BaseException) -> str | None:
    """``FILE: what`` when ``e`` is a runtime limit hit while reading the file ``FILE``."""
    name = getattr(e, "tdoa_input", None)
    for kind, what in _DATA_LIMITS.items():
        if name is not None and isinstance(e, kind):
            detail = str(e).strip().splitlines()[0] if str(e).strip() else ""
            return f"{name}: {what} ({type(e).__name__}{': ' + detail if detail else ''})"
    return None


class _ClosedStdout:
    """Stands in for a stdout the command was started without (``>&-``).

    Writing to it is a one-line error; a command that does not print works.
    """

    def _closed(self) -> OutputError:
        return OutputError(
            "<stdout>: is closed (started with >&-); redirect it to a file or /dev/null"
        )

    def isatty(self) -> bool:
        return False

    def write(self, data: object) -> int:
        raise self._closed()

    def flush(self) -> None:
        pass

    def fileno(self) -> int:
        raise self._closed()

    @property
    def buffer(self) -> Any:
        raise self._closed()


#: the one line of a command that reads ``-`` from a stdin it was started without (``<&-``)
STDIN_CLOSED = "stdin is closed: give a file or pipe data into tdoa"


class _ClosedStdin:
    """Stands in for a stdin the command was started without (``<&-``), or whose fd is invalid.

    Reading it is a one-line input error (exit code 1); a command that does not read stdin works.
    """

    def _closed(self) -> LogFormatError:
        return LogFormatError(STDIN_CLOSED)

    def isatty(self) -> bool:
        return False

    def read(self, *_args: object) -> str:
        raise self._closed()

    def fileno(self) -> int:
        raise self._closed()

    @property
    def buffer(self) -> Any:
        raise self._closed()


def stdin_is_closed() -> bool:
    """Return True when there is no stdin to read: ``sys.stdin`` is None or its fd is invalid."""
    if sys.stdin is None:
        return True
    try:
        os.fstat(sys.stdin.fileno())
    except (AttributeError, io.UnsupportedOperation):
        # not a real file (a test's or an embedding program's replacement): readable
        # (UnsupportedOperation is an OSError too, so it is told apart first)
        return False
    except OSError:
        return True
    except ValueError:  # a file object already closed by the program: nothing to read
        return True
    return False


@contextlib.contextmanager
def _guarded_stdout() -> Any:
    """Guard stdout: its write errors become one line naming ``<stdout>``.

    Write errors are e.g. ``> /dev/full`` (disk full) or ``ulimit -f``; a closed stdout is
    :class:`_ClosedStdout`. A closed stdin becomes :class:`_ClosedStdin` meanwhile.
    """
    real = sys.stdout
    real_in = sys.stdin
    if isinstance(real_in, _ClosedStdin) or stdin_is_closed():
        sys.stdin = cast(TextIO, _ClosedStdin())
    sys.stdout = (
        cast(TextIO, _ClosedStdout())
        if real is None
        else cast(TextIO, GuardedWriter(real, "<stdout>"))
    )
    try:
        yield
    finally:
        sys.stdout = real
        sys.stdin = real_in


def _quiet_exit_on_broken_pipe() -> None:
    """Exit 0 without a word: the consumer closed the pipe early (e.g. ``| head``)."""
    with contextlib.suppress(Exception):
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    sys.exit(0)


#: the signals that stop a command (:data:`_STOPS`)
_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


def _load_scipy_blas() -> bool:
    """Load scipy's own OpenBLAS library, without importing scipy; False if it is not found.

    A scipy wheel ships it as ``scipy.libs/libscipy_openblas*.so`` and links its extension
    modules to it by that name (its SONAME), so the dynamic loader reuses the loaded library
    when scipy is imported later: its thread pool starts here, once. Loading the library costs
    about 0.03 s of CPU, importing ``scipy.special`` for it about 0.3 s, in every command that
    never needs scipy (``info``, ``report``, ``export``).
    """
    import ctypes
    import glob
    import importlib.util

    spec = importlib.util.find_spec("scipy")
    if spec is None or spec.origin is None:
        return False
    site = os.path.dirname(os.path.dirname(spec.origin))
    found = glob.glob(os.path.join(glob.escape(site), "scipy.libs", "libscipy_openblas*.so*"))
    if len(found) != 1:
        return False
    try:
        ctypes.CDLL(found[0])
    except OSError:
        return False
    return True


#: the variables OpenBLAS takes its thread count from, the first one set wins
BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "GOTO_NUM_THREADS", "OMP_NUM_THREADS")


def blas_threads_chosen() -> str | None:
    """Return the OpenBLAS thread count the environment asks for (None: the library's default)."""
    for name in BLAS_THREAD_VARIABLES:
        if os.environ.get(name, "").strip():
            return os.environ[name].strip()
    return None


def start_library_threads() -> None:
    """Make numpy's and scipy's BLAS single-threaded, or start their pools with the stops blocked.

    tdoa's linear algebra is on small matrices (stacks of 3x3 to 13x13 systems), where a BLAS
    thread pool only costs: each OpenBLAS pool spins up at load, about 0.06 s of CPU per
    command start, and competes with the ``--jobs`` and Dask worker processes for the cores.
    So, unless the environment chooses a count (:data:`BLAS_THREAD_VARIABLES`), a command sets
    ``OPENBLAS_NUM_THREADS=1`` before numpy loads; its worker processes inherit it.

    With more than one thread, their OpenBLAS builds start a thread pool each when loaded; the
    pool threads inherit the block of the stop signals set here, so a signal is always
    delivered to the main thread. Without this, a Ctrl-C or SIGTERM could land on a pool thread
    while the main thread waits in a blocking read of a pipe (``tdoa denoise -``), and the
    command would not stop until more input came. scipy's library is loaded without importing
    scipy (:func:`_load_scipy_blas`), or, where it is not found, by importing ``scipy.special``.
    """
    if "numpy" not in sys.modules and blas_threads_chosen() is None:
        os.environ["OPENBLAS_NUM_THREADS"] = "1"
    if not hasattr(signal, "pthread_sigmask") or threading.current_thread() is not threading.main_thread():
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, _STOP_SIGNALS)
    try:
        import numpy  # noqa: F401

        if blas_threads_chosen() != "1" and not _load_scipy_blas():
            import scipy.special  # noqa: F401  (scipy's own OpenBLAS)
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _after_library_threads(callback: Any) -> Any:
    """Wrap ``callback`` to run :func:`start_library_threads` first (help stays light)."""

    @functools.wraps(callback)
    def run(*args: Any, **kwargs: Any) -> Any:
        start_library_threads()
        return callback(*args, **kwargs)

    run._threads_masked = True  # type: ignore[attr-defined]
    return run


class TdoaGroup(click.Group):
    """The command group.

    Commands load lazily from :data:`~tdoa_cli.cli.commands.COMMANDS` (``tdoa --help`` imports
    none), and every library error becomes one line and an exit code, in one place, by its type
    (:attr:`TdoaError.exit_code`).
    """

    def list_commands(self, ctx: click.Context) -> list[str]:
        """Return the command names, from the static table (no command module is imported)."""
        return sorted({*COMMANDS, *self.commands})

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        """Return the command ``cmd_name``, importing its module on first use (None if unknown)."""
        if cmd_name in self.commands:
            return self.commands[cmd_name]
        if cmd_name not in COMMANDS:
            return None
        import importlib

        mod = importlib.import_module(f"tdoa_cli.cli.commands.{COMMANDS[cmd_name][0]}")
        cmd: click.Command = mod.COMMAND
        if cmd.callback is not None and not getattr(cmd.callback, "_threads_masked", False):
            cmd.callback = _after_library_threads(cmd.callback)
        self.commands[cmd_name] = cmd
        return cmd

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        """Write the command list from the static table (no command module is imported)."""
        rows = [(name, COMMANDS[name][1]) for name in sorted(COMMANDS)]
        with formatter.section("Commands"):
            formatter.write_dl(rows)

    def invoke(self, ctx: click.Context) -> Any:
        """Invoke the command; a closed pipe exits quietly, Ctrl-C unwinds as a signal stop."""
        # click's own main turns EPIPE into exit status 1; catch it first
        try:
            return super().invoke(ctx)
        except BrokenPipeError:
            _quiet_exit_on_broken_pipe()
        except KeyboardInterrupt:  # before click's main, which prints a blank line first
            raise _Stopped(signal.SIGINT) from None

    def main(self, *args: Any, **kwargs: Any) -> Any:
        """Run the command line: every error becomes one line on stderr and an exit code."""
        kwargs["standalone_mode"] = False
        argv = kwargs.get("args", args[0] if args else None)
        STATE.argv = [str(a) for a in (sys.argv[1:] if argv is None else argv)]
        from tdoa_cli.io.textout import forget_inputs

        forget_inputs()
        try:
            with _stop_on_signals(), _guarded_stdout():
                rv = super().main(*args, **kwargs)
            sys.exit(rv if isinstance(rv, int) else 0)
        except click.exceptions.Exit as e:
            sys.exit(e.exit_code)
        except click.UsageError as e:
            where = e.ctx.command_path if e.ctx is not None else "tdoa"
            _error(f"{e.format_message()} (see '{where} --help')")
            sys.exit(e.exit_code)
        except click.ClickException as e:
            _error(e.format_message())
            sys.exit(e.exit_code)
        except click.exceptions.Abort:
            remove_temporaries()
            click.echo("tdoa: interrupted", err=True)
            sys.exit(130)
        except _Stopped as e:
            remove_temporaries()
            code, line = _STOPS[e.signum]
            click.echo(line, err=True)
            sys.exit(code)
        except DataLossError as e:
            click.echo(f"tdoa: {printable(e)}", err=True)
            sys.exit(e.exit_code)
        except TdoaError as e:
            if STATE.debug:
                traceback.print_exc()
            _error(str(e))
            sys.exit(e.exit_code)
        except KeyboardInterrupt:
            remove_temporaries()
            click.echo("tdoa: interrupted", err=True)
            sys.exit(130)
        except BrokenPipeError:
            _quiet_exit_on_broken_pipe()
        except Exception as e:  # MemoryError and RecursionError included
            if STATE.debug:
                traceback.print_exc()
            limit = _input_limit(e)
            if limit is not None:  # hostile data in a named input: the file's problem
                _error(limit)
                sys.exit(1)
            # a bug: say so in one line, traceback with --debug
            _error(f"internal error ({type(e).__name__}: {e}); rerun with --debug and report it")
            sys.exit(1)


@click.group(
    cls=TdoaGroup,
    context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100},
)
@click.version_option(__version__, "--version", prog_name="tdoa")
@click.option(
    "--quiet", "-q", is_flag=True, help="No progress bars or notes on stderr (errors still show)."
)
@click.option("--debug", is_flag=True, help="Show the traceback of an error.")
def main(quiet: bool, debug: bool) -> None:
    """Denoise, solve and report 5G-NR DL-TDOA positioning logs of UAVs (MCAP).

    \b
    A typical session:
      tdoa simulate --alt 30 --speed 90 -o run.mcap
      tdoa denoise run.mcap --filter ages --alpha 0.8
      tdoa report run.mcap
    Every FILE argument takes - for stdin/stdout, so the steps chain in a pipe.

    Exit codes: 0 ok (unsolved windows are results, counted, not failures), 1 failure, 2 usage
    error, 3 some input could not be read (skipped or damaged records, dropped measurements),
    4 some chain misses a `report --requirement` target, 129 SIGHUP, 130 interrupted, 143
    SIGTERM.
    """  # noqa: D301 (click's \b, a backspace, marks a paragraph it must not rewrap)
    STATE.quiet = quiet
    STATE.debug = debug


if __name__ == "__main__":  # pragma: no cover
    main()
