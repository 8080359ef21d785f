"""Shared pieces of the command line: state, notes, the --format option, rendering, progress.

Command modules (``tdoa_cli/cli/commands/*.py``) import from here, never from
:mod:`tdoa_cli.cli.main`.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Mapping, Sequence
from typing import Any, TypeVar

import click

from tdoa_cli.cli import registry
from tdoa_cli.cli.registry import filters_with, param_default_text
from tdoa_cli.cli.render import FORMATS, write_rows
from tdoa_cli.errors import ConfigError, OutputError
from tdoa_cli.io.safetext import printable

F = TypeVar("F", bound=Callable[..., Any])


class _State:
    quiet = False
    debug = False
    argv: list[str] = []  # noqa: RUF012 - the arguments of this invocation (for provenance)


STATE = _State()


def say(text: str) -> None:
    """Print a one-line note on stderr (suppressed by --quiet).

    Control characters (which a file may supply, e.g. in a chain id) are escaped.
    """
    if not STATE.quiet:
        click.echo(f"tdoa: {printable(text)}", err=True)


def format_option(default: str = "table") -> Callable[[F], F]:
    """Return the shared ``--format`` option of every command that prints data."""
    return click.option(
        "--format",
        "fmt",
        type=click.Choice(FORMATS),
        default=default,
        show_default=True,
        help="Output format: table (for people) or csv/tsv/json/jsonl (for pipelines: header row, "
        "stable columns, units in names, NaN as empty / null).",
    )


def progress_enabled() -> bool:
    """Return whether to show progress: not --quiet and stderr is a terminal."""
    return not STATE.quiet and sys.stderr.isatty()


def emit_rows(
    fmt: str,
    columns: Sequence[str],
    rows: Sequence[dict[str, Any]],
    *,
    title: str = "",
    header: dict[str, Any] | None = None,
    notes: Sequence[str] = (),
    output: str | None = None,
    labels: dict[str, str] | None = None,
    header_lines: Sequence[str] = (),
    force: bool = False,
    drop_order: Sequence[str] = (),
) -> None:
    """Render rows to stdout, or atomically to ``output``.

    An existing ``output`` is refused unless ``force``. ``drop_order``: the table's columns to
    leave out first on a narrow terminal.
    """
    kw: dict[str, Any] = dict(
        title=title,
        header=header,
        notes=notes,
        labels=labels,
        header_lines=header_lines,
        drop_order=drop_order,
    )
    if output and output != "-":
        from tdoa_cli.io.textout import atomic_text

        with atomic_text(output, force=force) as fh:
            write_rows(fh, fmt, columns, rows, **kw)
    else:
        write_rows(sys.stdout, fmt, columns, rows, **kw)
        sys.stdout.flush()


class Progress:
    """A rich progress bar on stderr when it is a terminal (and not --quiet); else nothing."""

    def __init__(self, label: str) -> None:
        self.label = label
        self._bar: Any = None
        self._task: Any = None

    def __enter__(self) -> Progress:
        if progress_enabled():
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                Progress,
                TaskProgressColumn,
                TextColumn,
                TimeRemainingColumn,
            )

            self._bar = Progress(
                TextColumn(self.label),
                BarColumn(),
                TaskProgressColumn(),
                TimeRemainingColumn(),
                console=Console(stderr=True),
                transient=True,
            )
            self._bar.__enter__()
            self._task = self._bar.add_task(self.label, total=None)
        return self

    def __call__(self, done: int, total: int | None) -> None:
        """Show ``done`` of ``total`` (None: unknown) on the bar, if there is one."""
        if self._bar is not None:
            self._bar.update(self._task, completed=done, total=total)

    def __exit__(self, *exc: object) -> None:
        if self._bar is not None:
            self._bar.__exit__(*exc)


def check_output(output: str, *, force: bool = True, flag: str = "-o") -> None:
    """Run the one output-safety check of every command, before any work.

    ``output`` (``-`` is stdout) must not be a folder, and must not exist unless ``force``
    (:class:`OutputError`, exit code 1, whichever the command); a link to a pipe (``-o >(cmd)``)
    needs no ``force``.
    """
    if output == "-":
        return
    if os.path.isdir(output):
        raise ConfigError(f"{flag} {output}: is a folder; give a file name")
    from tdoa_cli.io.textout import is_stream_link, note_output_absent

    if not force and os.path.exists(output) and not is_stream_link(output):
        raise OutputError(f"{output}: already exists; use --force to overwrite it")
    if not force:  # a file that appears there later was created during the run: keep the result
        note_output_absent(output)


def stdin_is_terminal() -> bool:
    """Return whether stdin is a terminal."""
    return sys.stdin.isatty()


def complete_filter(ctx: click.Context, _param: click.Parameter, incomplete: str) -> list[Any]:
    """Complete ``-f NAME[:p=v,...]`` in the shell.

    The filter names of the registry, and after ``NAME:`` the parameters of that filter
    (``_TDOA_COMPLETE=bash_source tdoa``).
    """
    from click.shell_completion import CompletionItem

    name, colon, _ = incomplete.partition(":")
    if colon:
        return [
            CompletionItem(f"{name}:{p}=", help=f"default {v}")
            for p, v in registry.FILTER_PARAMS.get(name, {}).items()
        ]
    return [
        CompletionItem(f, help=", ".join(f"{p}={v}" for p, v in params.items()) or None)
        for f, params in registry.FILTER_PARAMS.items()
        if f.startswith(incomplete)
    ]


def check_stdin(*paths: str) -> None:
    """Refuse ``-`` (stdin) when stdin is a terminal.

    A command would wait silently for a log nobody types (:class:`ConfigError`, exit code 2), as the
    output side refuses a terminal.
    """
    if "-" in paths and stdin_is_terminal():
        raise ConfigError(
            "stdin (-) is a terminal, not an MCAP log: pipe a log in "
            "(tdoa simulate -o - | tdoa CMD -) or give a FILE"
        )


def stdout_reader_gone() -> bool:
    """Return True when stdout is a pipe whose reader has closed it (``| head -c 100``).

    The write may have looked complete (the data went into the pipe or the error got lost in a
    buffered write), yet nobody read it all, so a command must not claim it was written.
    """
    import select

    try:
        fd = sys.stdout.fileno()
        poller = select.poll()
        poller.register(fd, select.POLLOUT)
        return any(ev & select.POLLERR for _, ev in poller.poll(0))
    except (AttributeError, OSError, ValueError):  # no real stdout, or no poll on this system
        return False


def velocity_pair(text: str | None, flag: str) -> tuple[float, float] | None:
    """``H,V`` velocity-prior sigmas in m/s (both > 0), or None when the option is not given."""
    if text is None:
        return None
    try:
        h, v = (float(x) for x in text.split(","))
    except ValueError as err:
        raise ConfigError(f"{flag} takes H,V in m/s (e.g. 30,3), got {text!r}") from err
    if not (h > 0 and v > 0):
        raise ConfigError(f"{flag} sigmas must be > 0 m/s, got {text!r}")
    return (h, v)


def command_line() -> str:
    """Return this invocation as a shell-quoted ``tdoa ...`` command line (for provenance)."""
    import shlex

    return "tdoa " + " ".join(shlex.quote(a) for a in STATE.argv)


# ------------------------------------------------------------------------------------------
# options shared by the commands that run the pipeline (denoise, evaluate)
# ------------------------------------------------------------------------------------------
def _stack(*decorators: Callable[[F], F]) -> Callable[[F], F]:
    def apply(func: F) -> F:
        for dec in reversed(decorators):
            func = dec(func)
        return func

    return apply


#: ``--alpha --beta --window --order --q``: values for every filter of a chain that has the
#: parameter (a filter's inline ``NAME:p=v`` wins)
filter_param_options = _stack(
    click.option(
        "--alpha",
        type=float,
        default=None,
        help=f"Forgetting / smoothing factor of {filters_with('alpha')} (0, 1]."
        + param_default_text("alpha"),
    ),
    click.option(
        "--beta",
        type=float,
        default=None,
        help=f"Trend factor of {filters_with('beta')} (0, 1]." + param_default_text("beta"),
    ),
    click.option(
        "--window",
        type=int,
        default=None,
        help=f"Samples used by {filters_with('window')} (0 = whole window)."
        + param_default_text("window"),
    ),
    click.option(
        "--order",
        type=int,
        default=None,
        help=f"Polynomial order of {filters_with('order')}." + param_default_text("order"),
    ),
    click.option(
        "--q",
        type=float,
        default=None,
        help=f"Process noise of {filters_with('q')}: white-acceleration spectral density "
        "[m^2/s^3]." + param_default_text("q"),
    ),
)

def check_shared_params(
    steps: Sequence[str], shared: Mapping[str, object], *, option: str = "--filter"
) -> None:
    """Refuse a shared filter parameter (``--alpha`` ...) that no step takes.

    That is, no step of ``steps`` (``NAME[:p=v,...]``, or chains ``a+b`` with ``option="--method"``)
    takes without setting it inline: it would do nothing. A usage error (exit 2) naming the option
    and the filters that take it. Steps with names the registry does not know are left to the
    library's message.
    """
    names: list[str] = []
    users: dict[str, list[str]] = {k: [] for k in shared}
    for spec in steps:
        for step in spec.split("+") if option == "--method" else [spec]:
            name, _, rest = step.partition(":")
            name = name.strip()
            if name == registry.WINDOW_CHAIN_ID and option == "--method":
                names.append(name)
                continue
            if name not in registry.FILTER_PARAMS:
                return
            names.append(name)
            inline = {part.partition("=")[0].strip() for part in rest.split(",") if part.strip()}
            for k, takers in users.items():
                if k in registry.FILTER_PARAMS[name] and k not in inline:
                    takers.append(name)
    for k, v in shared.items():
        if v is not None and not users[k]:
            raise click.UsageError(
                f"--{k} does nothing here: no step of {option} {', '.join(names)} takes it "
                f"(or each sets its own {k}=); filters with {k}: {filters_with(k)}",
                ctx=click.get_current_context(silent=True),
            )


#: ``--variance-source``: which quality report weights AGES, Kalman, the solvers and the bounds
variance_source_option = click.option(
    "--variance-source",
    type=click.Choice(registry.WEIGHT_SOURCES),
    default="snr",
    show_default=True,
    help="Where each measurement's variance comes from: a quality report (SNR + bandwidth through "
    "the CRB, the paper; LPP timing quality; PRS-RSRP with the noise floor), one constant sigma "
    "(--sigma-m), or log: each anchor's sigma estimated from the log's own residuals (TOA). A "
    "log without the chosen report gets --no-report-weights, with a warning.",
)

#: ``--no-report-weights``: the weights of a log that has none of the chosen quality reports
no_report_weights_option = click.option(
    "--no-report-weights",
    type=click.Choice(registry.NO_REPORT_FALLBACKS),
    default=registry.NO_REPORT_FALLBACKS[0],
    show_default=True,
    help="Weights of a log without the chosen quality report: log (TOA: each anchor's sigma from "
    "the log's own residuals; other kinds: constant) or constant (1 m^2 each). The weights used "
    "are named in a warning and in the provenance.",
)

#: ``--rstd-reference-share``: how the reference's share of an RSTD's timing quality is found
rstd_reference_share_option = click.option(
    "--rstd-reference-share",
    type=click.Choice(registry.RSTD_REFERENCE_SHARES),
    default=registry.RSTD_REFERENCE_SHARES[0],
    show_default=True,
    help="RSTD logs weighted by timing quality (which gives each difference's total only): the "
    "reference's share of each instance's smallest reported variance, estimated from the "
    "covariance between neighbours' RSTDs (estimate) or one half (half-min, the earlier "
    "reading). See docs/solvers.md.",
)

#: ``--sigma-m``: one constant ranging sigma for every anchor (overrides a quality source)
sigma_option = click.option(
    "--sigma-m",
    type=float,
    default=None,
    help="Constant ranging sigma of every anchor [m]; implies --variance-source constant.  "
    "[default: 1 with constant]",
)

#: :data:`tdoa_cli.estimation.robust.METHODS` (a NumPy-free copy; ``tests/test_robust.py`` checks it)
ROBUST_METHODS: tuple[str, ...] = ("none", "huber", "cauchy", "fde")

#: ``--robust``: outlier-robust solving (denoise; recorded in the provenance)
robust_option = click.option(
    "--robust",
    type=click.Choice(ROBUST_METHODS),
    default="none",
    show_default=True,
    help="Outlier-robust solving (NLOS, multipath), for every chain this run solves: huber / "
    "cauchy reweight each measurement by its normalised residual (IRLS); fde tests the residual "
    "chi-square (false-alarm probability 1e-3) and excludes the anchor whose removal lowers it "
    "most, up to 3, reporting them (excluded_dl_prs_id). See docs/solvers.md.",
)

#: ``--solver --max-iter --gd-step --gd-iterations``
solver_options = _stack(
    click.option(
        "--solver",
        type=click.Choice(registry.SOLVERS),
        default="gn",
        show_default=True,
        help="gn: weighted Gauss-Newton/Levenberg-Marquardt; gd: the paper's fixed-step gradient descent.",
    ),
    click.option(
        "--max-iter", type=int, default=None, help="Gauss-Newton iteration limit.  [default: 20]"
    ),
    click.option(
        "--gd-step",
        type=float,
        default=None,
        help="Gradient descent step, in (0, 2) (see docs/solvers.md).  [default: 1]",
    ),
    click.option(
        "--gd-iterations",
        type=int,
        default=None,
        help="Gradient descent iteration limit.  [default: 50000]",
    ),
    click.option(
        "--clock-bias/--no-clock-bias",
        default=False,
        show_default=True,
        help="TOA logs: estimate the UE's unknown clock bias with every fix (pseudo-ranges: "
        "one more unknown, needs 4 gNBs; a real DL-TDOA UE's TOAs carry it). Snapshot "
        "methods only; RSTD needs none.",
    ),
)


# ------------------------------------------------------------------------------------------
# simulator options, generated from the SimConfig metadata (simulate, evaluate)
# ------------------------------------------------------------------------------------------
_SIM_ALIASES: dict[str, list[str]] = {
    "altitude_m": ["--alt"],
    "speed_kmh": ["--speed"],
    "n_windows": ["--windows", "-n"],
    "k": ["-k"],
    "n_gnbs": ["--gnbs"],
}


def geometry_options(func: F) -> F:
    """Add the options of where the receiver may be and which fixes are plausible.

    For denoise; recorded in the provenance.
    """
    return _stack(
        click.option(
            "--gate-m",
            type=float,
            default=None,
            help="Plausibility gate: fixes farther than this horizontally from the anchors' "
            "centroid, or this far above the highest / below the lowest anchor, are reported "
            "unsolved (outside_gate) [m].  [default: 3 x the site's extent (its horizontal "
            "radius or the anchors' height spread); upwards at least 500 m when the receiver "
            "is declared above the anchors]",
        ),
        click.option(
            "--receiver-side",
            type=click.Choice(registry.RECEIVER_SIDES),
            default=None,
            help="Where the receiver is relative to the anchors: above every anchor (the height "
            "is bounded at the highest one), below every anchor, or either (both sides are "
            "tried; the side below must fit clearly better).  [default: as the log's "
            "deployment declares; 'either' when it does not]",
        ),
        click.option(
            "--z-min-m",
            type=float,
            default=None,
            help="Lowest admissible receiver height [m, ENU up]; replaces the bound of "
            "--receiver-side on that side (-inf: none). Fixes that end on it are 'on_bound'.",
        ),
        click.option(
            "--z-max-m",
            type=float,
            default=None,
            help="Highest admissible receiver height [m, ENU up] (inf: none).",
        ),
        click.option(
            "--max-speed-mps",
            type=click.FloatRange(min=0.0, min_open=True),
            default=registry.DEFAULT_MAX_SPEED_MPS,
            show_default=True,
            help="Window estimator: a fitted speed beyond this (by 5 sigma of the fit) is not "
            "determined by the window; the window is refitted with a velocity prior of this "
            "sigma and reported 'velocity_unobservable' [m/s].",
        ),
    )(func)


def sim_flag(name: str) -> str:
    """Return the command-line flag of SimConfig field ``name`` (its short alias if it has one)."""
    return _SIM_ALIASES.get(name, [f"--{name.replace('_', '-')}"])[0]


def sim_options(
    names: Sequence[str] | None = None, *, aliases: bool = True, prefix: str = ""
) -> Callable[[F], F]:
    """Return a decorator adding one option per :class:`~tdoa_cli.sim.config.SimConfig` field.

    Or per field of ``names``, with help, unit, range and default from the field's metadata; every
    default is None (= not given). ``prefix`` starts each help line (e.g. "Simulator: ").
    """

    def apply(func: F) -> F:
        import dataclasses

        from tdoa_cli.sim.config import SimConfig

        fields = [f for f in dataclasses.fields(SimConfig) if names is None or f.name in names]
        for f in reversed(fields):
            meta = f.metadata
            flag = f"--{f.name.replace('_', '-')}"
            decls = [*_SIM_ALIASES.get(f.name, []), flag] if aliases else [flag]
            unit = meta.get("unit")
            rng = ""
            if "choices" in meta:
                rng = "one of " + ", ".join(str(c) for c in meta["choices"])
            elif "min" in meta or "max" in meta:
                rng = f"{meta.get('min', '-inf')}..{meta.get('max', 'inf')}"
            default = f.default
            shown = "k (back-to-back)" if f.name == "hop" else default
            helptext = (
                prefix
                + f"{meta.get('help', '')}"
                + (f" [{unit}]" if unit else "")
                + (f" ({rng})" if rng and not isinstance(default, bool) else "")
                + f"  [default: {shown}]"
            )
            if isinstance(default, bool):
                decl = [f"{flag}/--no-{f.name.replace('_', '-')}"]
                func = click.option(*decl, f.name, default=None, help=helptext)(func)
                continue
            if "choices" in meta and all(isinstance(c, str) for c in meta["choices"]):
                typ: Any = click.Choice(meta["choices"])
            elif isinstance(default, int) or f.name == "hop":
                typ = int
            else:
                typ = float
            func = click.option(*decls, f.name, type=typ, default=None, help=helptext)(func)
        return func

    return apply


def scenario_names() -> list[str]:
    """Return the paper scenarios of the simulator (NumPy-free: :mod:`tdoa_cli.sim.config`)."""
    from tdoa_cli.sim.config import SCENARIOS

    return list(SCENARIOS)
