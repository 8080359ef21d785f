"""``tdoa denoise``: denoise each gNB's measurements, solve every window, annotate the log."""

from __future__ import annotations

from typing import TYPE_CHECKING

import click

from tdoa_cli.cli import registry
from tdoa_cli.cli.tools import (
    Progress,
    check_output,
    check_shared_params,
    check_stdin,
    command_line,
    complete_filter,
    filter_param_options,
    geometry_options,
    no_report_weights_option,
    robust_option,
    rstd_reference_share_option,
    say,
    sigma_option,
    solver_options,
    variance_source_option,
    velocity_pair,
)

if TYPE_CHECKING:
    from tdoa_cli.analysis.denoise import DenoiseResult


@click.command(
    "denoise",
    short_help="Denoise each gNB's measurements, solve every window's position, annotate the log.",
)
@click.argument("files", nargs=-1, required=True, metavar="FILE|- [FILE ...]")
@click.option(
    "-o",
    "--output",
    default=None,
    metavar="FILE|-|DIR",
    help="Write here instead of annotating FILE in place (- for stdout); with several FILEs, "
    "an existing folder that gets each under its own file name.",
)
@click.option(
    "--force",
    is_flag=True,
    help="Overwrite an existing -o file; without -o, also rewrite a read-only or hard-linked FILE in place.",
)
@click.option(
    "--filter",
    "-f",
    "filters_",
    multiple=True,
    metavar="NAME[:p=v,...]",
    shell_complete=complete_filter,
    help="Denoising filter; repeat to chain (applied in order). Names: "
    + ", ".join(registry.FILTER_PARAMS)
    + f".  [default: {registry.DEFAULT_FILTER}]",
)
@click.option(
    "--name",
    "chain_name",
    default=None,
    help="Name of this chain in the output (topic /tdoa/estimate/NAME).  [default: the filter names joined by +]",
)
@filter_param_options
@click.option(
    "--estimator",
    type=click.Choice(registry.ESTIMATORS),
    default="snapshot",
    show_default=True,
    help="snapshot: filter each gNB, then solve the latest instance; window: fit position and velocity to all K x N measurements (window-ls, replaces the filters); track: causal EKF across windows (position, velocity; docs/tracking.md); smooth: the same smoothed over the whole log (RTS; reads FILE twice, not stdin).",
)
@click.option(
    "--motion-model",
    type=click.Choice(registry.MOTION_MODELS),
    default=None,
    help="Track/smooth: cv (one constant-velocity model) or imm (two CV modes, cruise and manoeuvre, interacting; docs/tracking.md).  "
    f"[default: {registry.DEFAULT_MOTION_MODEL}]",
)
@click.option(
    "--velocity-prior",
    default=None,
    metavar="H,V",
    help="Window estimator: zero-mean velocity prior sigma, horizontal,vertical [m/s] (e.g. 30,3).  [default: none]",
)
@variance_source_option
@sigma_option
@no_report_weights_option
@rstd_reference_share_option
@click.option(
    "--lmf-ranging-model",
    "ranging_model",
    type=click.Choice(registry.RANGING_MODELS),
    default=None,
    help="The LMF's SNR-to-variance model for the snr/rsrp sources.  [default: the log's recorded model]",
)
@click.option(
    "--ranging-model",
    "ranging_model_old",
    type=click.Choice(registry.RANGING_MODELS),
    default=None,
    hidden=True,
    help="Deprecated spelling of --lmf-ranging-model.",
)
@click.option(
    "--processing-gain-db",
    type=float,
    default=None,
    help="Processing gain of the textbook model [dB].  [default: the log's]",
)
@click.option(
    "--no-rtd",
    "no_rtd",
    is_flag=True,
    help="Do not remove the RTD offsets (shows why the LMF must).",
)
@solver_options
@robust_option
@click.option(
    "--gd-tol-m", type=float, default=None, help="Gradient descent stopping tolerance [m]."
)
@geometry_options
@click.option(
    "--no-foxglove",
    is_flag=True,
    help="Do not add the Foxglove views (poses, gNB sites, LocationFix).",
)
@click.option(
    "--truth-topic",
    default=None,
    metavar="TOPIC",
    help="Take the ground truth from the sensor_msgs/msg/NavSatFix fixes (ROS 2, CDR) on TOPIC "
    "of the same log, e.g. /fix: WGS-84 to the deployment's ENU frame, linearly interpolated to "
    "each instance (not across gaps > 1 s); written to the output as tdoa.GroundTruth on "
    "/tdoa/truth. Needs the ros2 extra (mcap-ros2-support). See docs/interop.md.",
)
@click.option(
    "--batch-windows",
    type=click.IntRange(1, 1_000_000),
    default=4096,
    show_default=True,
    help="Windows processed per batch (bounds memory).",
)
@click.option(
    "--scheduler",
    default=None,
    metavar="ADDRESS",
    help="Annotate the FILEs as tasks of the Dask cluster whose scheduler is at ADDRESS, one "
    "per file (tcp://HOST:8786; needs the dask extra, the same tdoa version on every worker "
    "and the files at the same paths; docs/cluster.md). Outputs are the same as a local run.",
)
@click.option(
    "--workers",
    type=click.IntRange(1, 4096),
    default=None,
    help="Annotate the FILEs on a local Dask cluster of N single-threaded worker processes, one "
    "task per file (needs the dask extra). Outputs are the same as a local run.",
)
def denoise(
    files: tuple[str, ...],
    output: str | None,
    force: bool,
    filters_: tuple[str, ...],
    chain_name: str | None,
    alpha: float | None,
    beta: float | None,
    window: int | None,
    order: int | None,
    q: float | None,
    estimator: str,
    motion_model: str | None,
    velocity_prior: str | None,
    variance_source: str,
    sigma_m: float | None,
    no_report_weights: str,
    rstd_reference_share: str,
    ranging_model: str | None,
    ranging_model_old: str | None,
    processing_gain_db: float | None,
    no_rtd: bool,
    solver: str,
    gd_step: float | None,
    gd_iterations: int | None,
    robust: str,
    gd_tol_m: float | None,
    max_iter: int | None,
    clock_bias: bool,
    gate_m: float | None,
    receiver_side: str | None,
    z_min_m: float | None,
    z_max_m: float | None,
    max_speed_mps: float,
    no_foxglove: bool,
    truth_topic: str | None,
    batch_windows: int,
    scheduler: str | None,
    workers: int | None,
) -> None:
    """Denoise each gNB's measurements, solve the UAV position of every window, annotate the log.

    Without -o, FILE is annotated in place: the complete new file replaces it only when done,
    and still holds every original record. The output adds, per window, the estimate of this
    chain and of the unfiltered `latest` baseline, their errors against truth, and Foxglove views.
    Several FILEs are done one by one (or one task each with --workers/--scheduler); a file that
    fails is reported and the others go on.

    \b
    Examples:
      tdoa denoise run.mcap --filter ages --alpha 0.8
      tdoa denoise run.mcap -f median -f ages --name median+ages -o both.mcap
      tdoa denoise run.mcap --filter ages -o - | tdoa denoise - --filter es -o both.mcap
      tdoa denoise run.mcap --estimator window --velocity-prior 30,3
      tdoa denoise run.mcap --estimator smooth -o smoothed.mcap
      tdoa denoise run.mcap -f latest --robust fde --name latest-fde
      tdoa denoise ros2-flight.mcap --truth-topic /fix -o annotated.mcap
      tdoa denoise flights/*.mcap -o annotated/ --workers 4
    """  # noqa: D301 (click's \b keeps the examples' lines)
    from tdoa_cli.analysis import denoise as dn
    from tdoa_cli.errors import ConfigError, DataLossError, TdoaError

    check_stdin(*files)

    if ranging_model_old is not None:
        if ranging_model is not None and ranging_model != ranging_model_old:
            raise ConfigError("give --lmf-ranging-model once (--ranging-model is its old name)")
        say("--ranging-model of denoise is deprecated: use --lmf-ranging-model")
        ranging_model = ranging_model_old
    shared = {"alpha": alpha, "beta": beta, "window": window, "order": order, "q": q}
    if motion_model is not None and estimator not in registry.FLIGHT_ESTIMATORS:
        raise click.UsageError(
            f"--motion-model does nothing with --estimator {estimator}; use it with track or smooth",
            ctx=click.get_current_context(silent=True),
        )
    if estimator == "snapshot":
        check_shared_params(filters_ or (registry.DEFAULT_FILTER,), shared)
    elif not filters_ and any(v is not None for v in shared.values()):
        given = next(k for k, v in shared.items() if v is not None)
        raise click.UsageError(
            f"--{given} does nothing with --estimator {estimator}, which uses no filter",
            ctx=click.get_current_context(silent=True),
        )
    on_cluster = scheduler is not None or workers is not None
    many = len(files) > 1 or on_cluster
    targets = (
        dn.many_targets(files, output)
        if len(files) > 1
        else [dn.output_target(files[0], output)]
    )
    if on_cluster and "-" in (*files, *targets):
        raise ConfigError(
            "a Dask worker reads and writes files: stdin and stdout (-) stay local; "
            "leave out --scheduler/--workers"
        )
    for src, target in zip(files, targets, strict=True):
        if target == src:  # in place: --force allows a read-only or hard-linked file
            dn.check_in_place(src, force=force)
        else:
            check_output(target, force=force)
    solver_opts = {
        key: val
        for key, val in (
            ("gd_step", gd_step),
            ("gd_max_iter", gd_iterations),
            ("gd_tol_m", gd_tol_m),
            ("max_iter", max_iter),
        )
        if val is not None
    }
    if clock_bias:
        solver_opts["clock_bias"] = True
    request = dn.DenoiseRequest(
        filters=filters_,
        chain_name=chain_name,
        shared_params=shared,
        estimator=estimator,
        velocity_prior_sigma_mps=velocity_pair(velocity_prior, "--velocity-prior"),
        motion_model=motion_model,
        variance_source=variance_source,
        sigma_m=sigma_m,
        no_report_weights=no_report_weights,
        rstd_reference_share=rstd_reference_share,
        ranging_model=ranging_model,
        processing_gain_db=processing_gain_db,
        rtd_correction=not no_rtd,
        solver=solver,
        solver_options=solver_opts,
        robust=robust,
        gate_m=gate_m,
        receiver_side=receiver_side,
        z_min_m=z_min_m,
        z_max_m=z_max_m,
        max_speed_mps=max_speed_mps,
        batch_windows=batch_windows,
        foxglove=not no_foxglove,
        command=command_line(),
        truth_topic=truth_topic,
    )
    opts = dn.plan(request)
    if not many:
        with Progress("denoise") as bar:
            res = dn.denoise(files[0], targets[0], opts, force=force, progress=bar)
        _say_result(res)
        problems = res.problems()
        if problems:
            raise DataLossError("; ".join(problems) + " (output written; exit code 3)")
        return
    jobs = list(zip(files, targets, strict=True))
    failed: list[TdoaError] = []
    lost: list[str] = []
    for src, got in zip(
        files, dn.denoise_many(jobs, opts, force=force, scheduler=scheduler, workers=workers),
        strict=True,
    ):
        if isinstance(got, TdoaError):
            failed.append(got)
            say(f"{src}: failed: {got}")
            continue
        _say_result(got)
        lost += [f"{src}: {p}" for p in got.problems()]
    say(f"{len(files) - len(failed)} of {len(files)} log(s) annotated")
    if failed:  # the first failure's exit code (bad input 1, usage 2, ...)
        raise failed[0]
    if lost:
        raise DataLossError("; ".join(lost) + " (outputs written; exit code 3)")


def _say_result(res: DenoiseResult) -> None:
    """Print a run's notes and summary line on stderr."""
    for note in res.notes():
        say(note)
    say(res.summary_line())


COMMAND = denoise
