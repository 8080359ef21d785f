"""Names ``vulture tdoa_cli`` (CI, ``--min-confidence 60``) reports that are in use after all.

Vulture reads this file as source: each line marks a name as used. Keep it short; every entry says
why. Anything that is really unused is deleted, not listed here.
"""

# ruff: noqa: F821, B018

# protocol and framework hooks, called by the standard library, mcap or rich
_.readable  # io.RawIOBase protocol of logio._HashingReader
_.readinto  # io.RawIOBase protocol of logio._HashingReader
_.on_broken_pipe  # rich.console.Console hook (cli.render)
exc_type  # __exit__ signature
tb  # __exit__ signature
_.setup  # distributed.WorkerPlugin hook (analysis.cluster), called as setup(worker=...)
_.teardown  # distributed.WorkerPlugin hook (analysis.cluster), called as teardown(worker=...)
worker  # the WorkerPlugin hooks' keyword argument

# library API used by the tests, the benchmarks and documented in docs/
posterior_crb  # estimation.track, tests/test_track.py, docs/tracking.md
stat_columns  # analysis.metrics, docs/metrics.md
distribution  # analysis.metrics, docs/metrics.md
ranging_error_stats  # analysis.metrics, docs/metrics.md
ErrorAccumulator  # analysis.metrics, docs/metrics.md
_.add_many  # analysis.metrics.ErrorAccumulator
_.as_dict  # analysis.metrics
_.n_dropped  # analysis.metrics result field
HORIZONTAL_ACCURACY_LABELS  # analysis.metrics, docs/metrics.md
RANGING_STAT_NAMES  # analysis.metrics
_.dense  # analysis.study, docs/results.md
peb_vertical_m  # estimation.bounds, docs/solvers.md
solve_one  # estimation.solve, benchmarks/bench_solver.py, docs/solvers.md
draw_rician_gain  # sim.channel, tests of the channel model
_.attachment  # io.logio.OutputLog, tools/damage_campaign.py
_.n_messages  # io.logio.OutputLog counter

# result and record fields: part of the returned records (tests, tools, simulator truth)
_.input_name  # analysis.denoise.DenoiseResult
_.input_sha256  # analysis.denoise.DenoiseResult
_.baseline_written  # analysis.denoise.DenoiseResult
_.dist_m  # sim.simulator trajectory record
_.mp_bias_m  # sim.simulator trajectory record
_.sc_prs  # sim.simulator: computed for its validation of the subcarrier spacing
_.deployment_frame  # interop.importer
_.truth_frame  # interop.importer

# owned by the io clean-up (another branch deletes them): remove these lines when it lands
_grid_list  # io.codec
is_tdoa_topic  # io.stream
_.has_topic  # io.logio.OutputLog
_.format_commands  # click.Group override: the command list from the static table
