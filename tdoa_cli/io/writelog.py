"""Writing a ``tdoa`` log's input side: deployment, measurement windows, ground truth.

Used by ``simulate`` and ``import``; ``denoise`` adds its estimates with :mod:`tdoa_cli.analysis.denoise`; both encode
with :mod:`tdoa_cli.io.jsonenc`.
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Iterable, Mapping

from tdoa_cli.io.codec import deployment_to_msg, truth_to_msgs, windows_to_msgs
from tdoa_cli.io.contents import CONTENTS, ContentsTally
from tdoa_cli.io.foxglove import gnb_scene_update
from tdoa_cli.io.jsonenc import encode_message, relaxed_gc
from tdoa_cli.io.logio import OutputLog
from tdoa_cli.io.schema import (
    DEPLOYMENT,
    GROUND_TRUTH,
    MEASUREMENT_WINDOW,
    TOPIC_DEPLOYMENT,
    TOPIC_FOX_GNBS,
    TOPIC_MEASUREMENTS,
    TOPIC_TRUTH,
)
from tdoa_cli.model.batch import Deployment, WindowBatch
from tdoa_cli.sim.simulator import Simulation


def write_deployment(out: OutputLog, dep: Deployment, t_ns: int) -> None:
    """Write the deployment record and the gNB sites for Foxglove (``foxglove.SceneUpdate``)."""
    out.write(out.channel(TOPIC_DEPLOYMENT, DEPLOYMENT), t_ns, deployment_to_msg(dep, t_ns))
    scene = gnb_scene_update(t_ns, dep.gnb_ids, dep.positions_m)
    out.write(out.channel(TOPIC_FOX_GNBS, "foxglove.SceneUpdate"), t_ns, scene)


def write_windows(
    out: OutputLog,
    dep: Deployment,
    batch: WindowBatch,
    tally: ContentsTally | None = None,
    *,
    keep: Collection[str] = (),
) -> int:
    """Measurement windows (and their truth, when the batch has it), in time order.

    ``tally`` counts what was written (for the ``tdoa.contents`` record). ``keep``: optional
    fields written even when the batch has no value of them
    (:func:`~tdoa_cli.io.codec.windows_to_msgs`).
    """
    if tally is not None:
        tally.add(batch)
    cm = out.channel(TOPIC_MEASUREMENTS, MEASUREMENT_WINDOW)
    msgs = windows_to_msgs(batch, dep, keep=keep)
    truths = truth_to_msgs(batch, dep) if batch.truth_pos_m is not None else None
    ct = out.channel(TOPIC_TRUTH, GROUND_TRUTH) if truths is not None else 0
    t_last = batch.t_ns[:, -1].tolist()
    # encode_message: the bytes of out.write, without a new JSON encoder per message
    for i, m in enumerate(msgs):
        out.write_raw(cm, t_last[i], encode_message(m))
        if truths is not None:
            out.write_raw(ct, t_last[i], encode_message(truths[i]))
    return len(msgs)


def write_log(
    out: OutputLog,
    dep: Deployment,
    batches: Iterable[WindowBatch | tuple[WindowBatch, Collection[str]]],
    *,
    metadata: Mapping[str, Mapping[str, str]] = {},
    t0_ns: int | None = None,
    writer: str = "tdoa import",
) -> int:
    """Write a complete input log (not committed: the caller commits ``out``).

    ``batches`` may pair each batch with its ``keep`` fields (:func:`write_windows`).
    Returns the number of windows written.
    """
    for name, data in metadata.items():
        out.metadata(name, dict(data))
    n = 0
    first = True
    tally = ContentsTally(deployment=dep)
    for item in batches:
        batch, keep = item if isinstance(item, tuple) else (item, ())
        if first:
            write_deployment(out, dep, int(batch.t_ns[0, 0]) if t0_ns is None else t0_ns)
            first = False
        n += write_windows(out, dep, batch, tally, keep=keep)
    if first:
        write_deployment(out, dep, t0_ns or 0)
    write_contents(out, tally, writer)
    return n


def write_contents(out: OutputLog, tally: ContentsTally, writer: str) -> None:
    """Write the ``tdoa.contents`` record of an input log written by ``writer``.

    One deployment, the windows of ``tally``, a truth message per window with truth.
    """
    counts = {
        TOPIC_DEPLOYMENT: 1,
        TOPIC_MEASUREMENTS: tally.windows,
        TOPIC_TRUTH: tally.truth_messages,
    }
    out.metadata(CONTENTS, tally.record(writer, counts))


def simulation_metadata(sim: Simulation, scenario: str | None) -> dict[str, str]:
    """Provenance of a simulated log: every option in effect, the seed, version, run summary."""
    import json

    from tdoa_cli import __version__

    cfg = sim.config
    meta = {
        "tool": "tdoa simulate",
        "tdoa_version": __version__,
        "scenario": scenario or "",
        "seed": str(cfg.seed),
        "options": json.dumps(cfg.to_dict(), sort_keys=True),
    }
    for key, val in sim.summary().items():
        meta[f"summary.{key}"] = f"{val:.6g}" if isinstance(val, float) else str(val)
    return meta


def simulate_to_log(
    sim: Simulation,
    target: str,
    *,
    force: bool = False,
    scenario: str | None = None,
    chunk_windows: int = 4096,
    progress: Callable[[int, int], None] | None = None,
) -> int:
    """Write a simulated run as a ``tdoa`` log to ``target`` (path or ``-``), atomically.

    The ``tdoa.simulate`` record follows the data (as ``tdoa.contents`` does): its run summary
    is a by-product of the one pass that writes the windows.
    """
    with relaxed_gc(), OutputLog(target, force=force) as out:
        dep = sim.deployment
        write_deployment(out, dep, sim.config.t0_ns)
        n = 0
        tally = ContentsTally(deployment=dep)
        for batch in sim.batches(chunk_windows, summarise=True):
            n += write_windows(out, dep, batch, tally)
            if progress is not None:
                progress(n, sim.n_windows)
        out.metadata("tdoa.simulate", simulation_metadata(sim, scenario))
        write_contents(out, tally, "tdoa simulate")
        out.commit()
    return n
