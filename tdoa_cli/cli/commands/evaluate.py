"""``tdoa evaluate``: the paper's Monte Carlo study (Fig. 3), reproduced and checked.

Parse the options, make one library call (:func:`tdoa_cli.analysis.study.run_study`), render.
"""

from __future__ import annotations

import math
import sys
from typing import Any

import click

from tdoa_cli.cli import registry
from tdoa_cli.cli.tools import (
    Progress,
    check_output,
    check_shared_params,
    command_line,
    emit_rows,
    filter_param_options,
    format_option,
    rstd_reference_share_option,
    say,
    scenario_names,
    sim_options,
    solver_options,
    variance_source_option,
    velocity_pair,
)
from tdoa_cli.errors import ConfigError

#: the simulator options evaluate shows as options of its own (the others: --sim KEY=VALUE)
SIM_OPTIONS: tuple[str, ...] = (
    "ranging_model",
    "processing_gain_db",
    "noise_scale",
    "path_loss",
    "nlos_bias_m",
    "low_altitude_los",
    "channel",
    "flight",
    "motion",
)


def _float_list(text: str | None, flag: str) -> list[float] | None:
    if text is None:
        return None
    try:
        out = [float(x) for x in text.split(",") if x.strip()]
    except ValueError as err:
        raise ConfigError(
            f"{flag} takes comma-separated numbers, e.g. 20,30; got {text!r}"
        ) from err
    if not out:
        raise ConfigError(f"{flag}: no value in {text!r}")
    return out


def _sim_pairs(items: tuple[str, ...]) -> dict[str, Any]:
    """``--sim key=value`` options, converted to the type of the SimConfig field."""
    import dataclasses

    from tdoa_cli.sim.config import SimConfig

    types = {f.name: f.default for f in dataclasses.fields(SimConfig)}
    out: dict[str, Any] = {}
    for item in items:
        key, eq, val = item.partition("=")
        key = key.strip().replace("-", "_")
        if not eq:
            raise ConfigError(f"--sim takes KEY=VALUE, got {item!r}")
        if key not in types:
            raise ConfigError(
                f"--sim {item}: unknown simulator option {key!r} (see tdoa simulate --help)"
            )
        default = types[key]
        val = val.strip()
        try:
            if isinstance(default, bool):
                if val.lower() not in ("true", "false", "1", "0", "yes", "no"):
                    raise ValueError(val)
                out[key] = val.lower() in ("true", "1", "yes")
            elif isinstance(default, int) or key == "hop":
                out[key] = int(val)
            elif isinstance(default, float):
                out[key] = float(val)
            else:
                out[key] = val
        except ValueError as err:
            raise ConfigError(f"--sim {item}: {key} takes a {type(default).__name__}") from err
    return out


def _render_tables(result: Any, stream: Any) -> None:
    """One rich table per scenario: methods x K, normalised error; best method per K in bold."""
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    from tdoa_cli.estimation.pipeline import BASELINE_ID

    cfg = result.config
    con = Console(file=stream, width=None if stream.isatty() else 200)
    for key, val in result.provenance().items():
        con.print(f"[dim]{key}:[/dim] {escape(str(val))}", highlight=False, soft_wrap=True)
    for sc in cfg.scenarios:
        rows = result.rows_for(sc.name)
        info = result.scenario_info.get(sc.name, {})
        title = f"{sc.name}: {sc.altitude_m:g} m, {sc.speed_kmh:g} km/h — normalised error ({cfg.statistic} 3-D error / {BASELINE_ID})"
        t = Table(title=title, header_style="bold")
        t.add_column("method", justify="left")
        for k in cfg.ks:
            t.add_column(f"K={k}", justify="right")
        by: dict[str, dict[int, dict[str, Any]]] = {}
        order: list[str] = []
        for r in rows:
            if r["method"] not in by:
                order.append(r["method"])
            by.setdefault(r["method"], {})[r["k"]] = r
        best: dict[int, str] = {}
        for k in cfg.ks:
            cands = [
                (r[k]["norm_err"], m)
                for m, r in by.items()
                if r[k]["role"] == "method" and math.isfinite(r[k]["norm_err"])
            ]
            if cands:
                best[k] = min(cands)[1]
        base = by[BASELINE_ID]
        t.add_row(
            f"{BASELINE_ID}: mean 3-D error (m)",
            *[_fmt(base[k]["mean_err_3d_m"], 3) for k in cfg.ks],
            style="dim",
        )
        for mid in order:
            if mid == BASELINE_ID:
                continue
            cells = []
            for k in cfg.ks:
                r = by[mid][k]
                txt = _fmt(r["norm_err"], 3)
                if r["n_unsolved"] and r["role"] == "method":
                    txt += "*"
                cells.append(f"[bold]{txt}[/bold]" if best.get(k) == mid else txt)
            role = by[mid][cfg.ks[0]]["role"]
            t.add_row(escape(mid), *cells, style="italic" if role == "bound" else None)
        con.print(t)
        if info:
            con.print(
                f"  simulator: median sigma_d {info.get('median_sigma_d_m', float('nan')):.3g} m, "
                f"LOS fraction {info.get('los_fraction', float('nan')):.2f}, motion "
                f"{info.get('motion_per_occasion_m', float('nan')):.3g} m per occasion",
                highlight=False,
            )
    con.print(
        f"Cells: {cfg.statistic} 3-D error of the method / of {BASELINE_ID} over the same "
        f"{cfg.runs} runs; bold = best method at that K; * = some runs unsolved; crb-* rows: "
        f"RMS PEB / {BASELINE_ID}'s RMSE over the runs where the bound is local (the height "
        "constraint cannot bind; n_runs in csv), to compare with the methods' norm_rmse (csv), "
        "not with the cells above unless the statistic is rmse. "
        f"{int(100 * cfg.ci)} % intervals and raw errors: --format csv or json.",
        highlight=False,
        soft_wrap=True,
    )


def _fmt(v: float, digits: int) -> str:
    return f"{v:.{digits}f}" if math.isfinite(v) else ""


def _kinds() -> tuple[str, ...]:
    import dataclasses

    from tdoa_cli.sim.config import SimConfig

    return next(f.metadata["choices"] for f in dataclasses.fields(SimConfig) if f.name == "kind")


_METHOD_HELP = (
    f"Method to compare: NAME[:p=v,...] of a filter ({', '.join(registry.FILTER_PARAMS)}), steps "
    f"joined by + for a chain (median:window=3+ages), or {registry.WINDOW_CHAIN_ID}[:sigma_h=30,"
    f"sigma_v=3] (the window estimator), or {' / '.join(registry.FLIGHT_ESTIMATORS)}[:model=imm] "
    "(the tracker / RTS smoother over each deployment's flight, with the posterior CRB row "
    "pcrb-NAME; docs/tracking.md). Repeat.  "
    f"[default: {', '.join(registry.DEFAULT_METHOD_SPECS)}]"
)


def _speed_help() -> str:
    from tdoa_cli.sim.config import SimConfig

    d = SimConfig()
    return (
        "UAV speeds [km/h]; a missing --alt or --speed takes the simulator default "
        f"({d.altitude_m:g} m, {d.speed_kmh:g} km/h)."
    )


@click.command(
    name="evaluate",
    short_help="The paper's Monte Carlo study (Fig. 3): normalised error of each method vs K.",
)
@click.option(
    "--scenario",
    "scenarios",
    multiple=True,
    type=click.Choice(scenario_names()),
    help="A paper scenario (Fig. 3 a-c); repeat for several.  [default: all three, unless "
    "--alt/--speed are given]",
)
@click.option(
    "--alt",
    default=None,
    metavar="M[,M...]",
    help="UAV altitudes [m]; with --speed, every altitude x speed is a scenario.",
)
@click.option("--speed", default=None, metavar="KMH[,KMH...]", help=_speed_help())
@click.option(
    "-k",
    "k_text",
    default="2-15",
    show_default=True,
    metavar="LIST",
    help="Window lengths K (PRS occasions per window, 1..32): 2-15, 2,3,5 or 2-5,8.",
)
@click.option("--method", "-m", "methods", multiple=True, metavar="SPEC", help=_METHOD_HELP)
@filter_param_options
@click.option(
    "--runs",
    type=click.IntRange(1, 10_000_000),
    default=1000,
    show_default=True,
    help="Monte Carlo runs (windows) per scenario and K.",
)
@click.option(
    "--deployments",
    type=click.IntRange(1, 1_000_000),
    default=None,
    help="Independent gNB layouts (each with its own flight); must divide --runs.  [default: "
    "the largest divisor of --runs up to 50]",
)
@click.option(
    "--stride",
    type=click.IntRange(1, 1000),
    default=None,
    help="Use every STRIDE-th back-to-back window of each flight.  [default: as many as keep a "
    "flight within 2048 occasions, at most 8]",
)
@click.option(
    "--seed", type=click.IntRange(0, 2**63 - 1), default=0, show_default=True, help="Master seed."
)
@click.option(
    "--kind",
    type=click.Choice(_kinds()),
    default="toa",
    show_default=True,
    help="Measurement kind: per-gNB TOA (the paper) or RSTD (LPP).",
)
@solver_options
@variance_source_option
@rstd_reference_share_option
@click.option(
    "--velocity-prior",
    default=None,
    metavar="H,V",
    help="Velocity prior of window-ls, horizontal,vertical sigma [m/s].  [default: none]",
)
@click.option(
    "--bound-prior",
    default=None,
    metavar="H,V",
    help="Velocity prior sigma of the crb-window-prior bound [m/s].  [default: "
    + ",".join(f"{x:g}" for x in registry.DEFAULT_BOUND_PRIOR_MPS)
    + "]",
)
@click.option("--no-bounds", is_flag=True, help="Skip the Cramér-Rao bound rows.")
@sim_options(SIM_OPTIONS, aliases=False, prefix="Simulator: ")
@click.option(
    "--sim",
    "sim_items",
    multiple=True,
    metavar="KEY=VALUE",
    help="Any other simulator option (names as in tdoa simulate, e.g. n_gnbs=12); repeat.",
)
@click.option(
    "--statistic",
    type=click.Choice(registry.NORMALISED_STATISTICS),
    default="mean",
    show_default=True,
    help="Aggregation of the normalised error (mean: ratio of mean 3-D errors, the paper's).",
)
@click.option(
    "--bootstrap",
    "n_boot",
    type=click.IntRange(0, 100_000),
    default=2000,
    show_default=True,
    help="Paired bootstrap replicates of the interval (0: none).",
)
@click.option(
    "--ci", type=float, default=0.95, show_default=True, help="Interval level, in (0, 1)."
)
@click.option(
    "--ci-unit",
    type=click.Choice(registry.CI_UNITS),
    default=None,
    help="Bootstrap unit: single runs, or whole deployments (a cluster bootstrap, for the "
    "correlation of one flight's windows; mean, rmse, mean-of-ratios).  [default: deployment, "
    "window for median/p90]",
)
@click.option(
    "--jobs",
    "-j",
    type=click.IntRange(1, 256),
    default=None,
    help="Worker processes (results do not depend on it).  [default: the number of CPUs, at "
    "most "
    f"{registry.AUTO_MAX_JOBS}; 1 for small studies]",
)
@click.option(
    "--scheduler",
    default=None,
    metavar="ADDRESS",
    help="Run the deployments as tasks of the Dask cluster whose scheduler is at ADDRESS "
    "(tcp://HOST:8786; needs the dask extra and the same tdoa version on every worker; "
    "docs/cluster.md). Results are the same as a local run.",
)
@click.option(
    "--workers",
    type=click.IntRange(1, 4096),
    default=None,
    help="Run the deployments on a local Dask cluster of N single-threaded worker processes "
    "(needs the dask extra). Results are the same as a local run.",
)
@format_option()
@click.option(
    "-o",
    "--output",
    default=None,
    metavar="FILE",
    help="Write the table/rows to FILE (atomically).",
)
@click.option(
    "--plot",
    "plot_path",
    default=None,
    metavar="FILE.png",
    help="Also draw the Fig. 3 panels to FILE (.png, .svg, .pdf or .jpg: the format follows the extension; needs matplotlib: the plot extra).",
)
@click.option("--force", is_flag=True, help="Overwrite existing -o / --plot files.")
def evaluate(
    scenarios: tuple[str, ...],
    alt: str | None,
    speed: str | None,
    k_text: str,
    methods: tuple[str, ...],
    alpha: float | None,
    beta: float | None,
    window: int | None,
    order: int | None,
    q: float | None,
    runs: int,
    deployments: int | None,
    stride: int | None,
    seed: int,
    kind: str,
    solver: str,
    max_iter: int | None,
    gd_step: float | None,
    gd_iterations: int | None,
    clock_bias: bool,
    variance_source: str,
    rstd_reference_share: str,
    velocity_prior: str | None,
    bound_prior: str | None,
    no_bounds: bool,
    ranging_model: str | None,
    processing_gain_db: float | None,
    noise_scale: float | None,
    path_loss: str | None,
    nlos_bias_m: float | None,
    low_altitude_los: str | None,
    channel: str | None,
    flight: str | None,
    motion: str | None,
    sim_items: tuple[str, ...],
    statistic: str,
    n_boot: int,
    ci: float,
    ci_unit: str | None,
    jobs: int | None,
    scheduler: str | None,
    workers: int | None,
    fmt: str,
    output: str | None,
    plot_path: str | None,
    force: bool,
) -> None:
    """Run the paper's Monte Carlo study (Fig. 3).

    The normalised error of each denoising method against the window length K, per scenario,
    with the Cramér-Rao bounds as reference lines.

    Every run's window goes through every method and through the `latest` baseline (paired);
    each scenario's deployments simulate their windows once with the largest K and every K uses
    the last K instances. Same code path as `tdoa denoise` (filters, solver, quality reports).
    Method, design and the measured results: docs/results.md.

    \b
    Examples:
      tdoa evaluate
      tdoa evaluate --runs 200 -k 2-8 -m ages -m kalman -m window-ls --format csv
      tdoa evaluate --alt 20,30,60 --speed 50,90 --kind rstd --plot fig3.png
      tdoa evaluate --scenario paper-30m-50kmh -m ages:alpha=0.6 -m ages:alpha=0.9
    """  # noqa: D301 (click's \b keeps the examples' lines)
    from tdoa_cli.analysis import study as ev
    from tdoa_cli.errors import require_matplotlib
    from tdoa_cli.estimation.pipeline import PipelineConfig

    if output is not None:
        check_output(output, force=force)
    if plot_path is not None:
        from tdoa_cli.io.textout import image_format

        image_format(plot_path, "--plot")  # the format follows the name: refuse others now
        check_output(plot_path, force=force, flag="--plot")
        require_matplotlib("--plot")
    sc = ev.select_scenarios(
        scenarios,
        None if alt is None else _float_list(alt, "--alt"),
        None if speed is None else _float_list(speed, "--speed"),
    )
    shared = {"alpha": alpha, "beta": beta, "window": window, "order": order, "q": q}
    specs = methods or ev.DEFAULT_METHOD_SPECS
    check_shared_params(specs, shared, option="--method")
    meths = tuple(ev.parse_method(s, shared) for s in specs)
    sim_opts = _sim_pairs(sim_items)
    given = {
        "ranging_model": ranging_model,
        "processing_gain_db": processing_gain_db,
        "noise_scale": noise_scale,
        "path_loss": path_loss,
        "nlos_bias_m": nlos_bias_m,
        "low_altitude_los": low_altitude_los,
        "channel": channel,
        "flight": flight,
        "motion": motion,
    }
    sim_opts.update({k: v for k, v in given.items() if v is not None})
    solver_options: dict[str, Any] = {}
    for key, sval in (("max_iter", max_iter), ("gd_step", gd_step), ("gd_max_iter", gd_iterations)):
        if sval is not None:
            solver_options[key] = sval
    pipe = PipelineConfig(
        variance_source=variance_source,
        rstd_reference_share=rstd_reference_share,
        solver=solver,
        solver_options=solver_options,
        clock_bias=clock_bias,
        velocity_prior_sigma_mps=velocity_pair(velocity_prior, "--velocity-prior"),
    )
    bprior = velocity_pair(bound_prior, "--bound-prior")
    cfg = ev.StudyConfig(
        scenarios=sc,
        ks=ev.parse_k_list(k_text),
        methods=meths,
        runs=runs,
        deployments=deployments,
        stride=stride,
        seed=seed,
        kind=kind,
        sim_options=sim_opts,
        pipeline=pipe,
        statistic=statistic,
        n_boot=n_boot,
        ci=ci,
        ci_unit=ci_unit,
        with_bounds=not no_bounds,
        bound_prior_sigma_mps=ev.DEFAULT_BOUND_PRIOR_MPS if bprior is None else bprior,
    )
    on_cluster = scheduler is not None or workers is not None
    if on_cluster and jobs is not None:
        raise ConfigError("--jobs counts local processes: leave it out with --scheduler/--workers")
    n_jobs = 1 if on_cluster else jobs if jobs is not None else ev.auto_jobs(cfg)
    with Progress("evaluate") as bar:
        result = ev.run_study(cfg, progress=bar, jobs=n_jobs, scheduler=scheduler, workers=workers)
    where = (
        f"Dask scheduler {scheduler}"
        if scheduler is not None
        else f"local Dask cluster of {workers} worker(s)"
        if workers is not None
        else f"{n_jobs} job(s)"
    )
    say(
        f"{len(cfg.scenarios)} scenario(s) x {len(cfg.ks)} K x {len(meths)} method(s), "
        f"{cfg.runs} runs each, in {result.elapsed_s:.1f} s ({where})"
    )
    header = {
        **result.provenance(),
        "command": command_line(),
        "scenario_info": {
            name: {k: (v if math.isfinite(v) else None) for k, v in vals.items()}
            for name, vals in result.scenario_info.items()
        },
    }
    if fmt == "table":
        if output and output != "-":
            from tdoa_cli.io.textout import atomic_text

            with atomic_text(output, force=force) as fh:
                _render_tables(result, fh)
        else:
            _render_tables(result, sys.stdout)
            sys.stdout.flush()
    else:
        emit_rows(
            fmt,
            list(ev.ROW_COLUMNS),
            result.rows,
            title="tdoa evaluate: normalised error by scenario, K and method",
            header=header if fmt == "json" else None,
            output=output,
            force=force,
        )
    if plot_path is not None:
        ev.plot_study(result, plot_path, force=force)
        say(f"wrote {plot_path}")


COMMAND = evaluate
