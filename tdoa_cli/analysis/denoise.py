"""``tdoa denoise``: one streaming pass that copies a log through and adds position estimates.

Per window it adds the position estimate of a filter chain and of the ``latest`` baseline, their
errors against truth, and the Foxglove views (poses, gNB sites, geodetic fixes, a flat error
message for the Plot panel).

Every input record is kept (copy-through); the new messages are merged in log-time order.
"""

from __future__ import annotations

import heapq
import math
import operator
import os
import stat
from collections import Counter
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from tdoa_cli import __version__
from tdoa_cli.analysis.cluster import map_files
from tdoa_cli.errors import ConfigError, OutputError, TdoaError
from tdoa_cli.estimation.filters import parse_step
from tdoa_cli.estimation.pipeline import (
    BASELINE,
    Chain,
    ChainResult,
    PipelineConfig,
    make_chain,
    position_bounds,
    prepare,
    run_chain,
    tracker_inputs,
)
from tdoa_cli.estimation.track import ESTIMATORS, TrackState, config_for
from tdoa_cli.io import foxglove
from tdoa_cli.io.codec import DecodeStats, errors_to_msgs, estimates_to_msgs, truth_to_msgs
from tdoa_cli.io.contents import CONTENTS, COUNTED_TOPICS, ContentsTally
from tdoa_cli.io.jsonenc import encode_messages, relaxed_gc
from tdoa_cli.io.logio import InputLog, OutputLog, open_input
from tdoa_cli.io.ros2truth import TopicTruth
from tdoa_cli.io.schema import (
    GROUND_TRUTH,
    POSITION_ERROR,
    POSITION_ESTIMATE,
    TOPIC_ERROR_PREFIX,
    TOPIC_ESTIMATE_PREFIX,
    TOPIC_FOX_FIX_PREFIX,
    TOPIC_FOX_GNBS,
    TOPIC_FOX_POSE_PREFIX,
    TOPIC_FOX_TF,
    TOPIC_FOX_TRAIL_PREFIX,
    TOPIC_TRUTH,
    UAV_FRAME_PREFIX,
)
from tdoa_cli.io.stream import LogSummary, read_segments
from tdoa_cli.model.batch import Deployment, WindowBatch

TRUTH_ID = "truth"


@dataclass
class ChainCounts:
    """Per-chain counts of a denoise run: windows, solved, per status, with an anchor excluded."""

    windows: int = 0
    solved: int = 0
    status: Counter[str] = field(default_factory=Counter)
    #: windows with at least one anchor excluded (None: the chain tests no exclusion)
    with_exclusion: int | None = None


@dataclass
class DenoiseResult:
    """What a denoise run did: input, output, counts per chain, decode counts, weights used."""

    input_name: str
    output: str
    input_sha256: str = ""
    windows: int = 0
    chains: dict[str, ChainCounts] = field(default_factory=dict)
    decode: DecodeStats = field(default_factory=DecodeStats)
    baseline_written: bool = False
    #: windows per weight source really used (see :attr:`Prepared.weights_used`)
    weights_used: Counter[str] = field(default_factory=Counter)
    #: ``log`` weights: per batch, (sigma_m [N], residual count [N]) and the gNB ids
    log_sigmas: list[tuple[np.ndarray[Any, Any], np.ndarray[Any, Any]]] = field(
        default_factory=list
    )
    gnb_ids: list[int] = field(default_factory=list)
    requested_source: str = ""
    #: RSTD with timing quality: per batch, the reference share used and its windows
    reference_shares: list[tuple[float, int]] = field(default_factory=list)
    #: with a truth topic: the fixes used and left out (:meth:`TopicTruth.describe`)
    truth_note: str = ""

    def weights_metadata(self) -> dict[str, str]:
        """Return the provenance of the weights, for ``tdoa.denoise``.

        ``variance_source_used`` when it is not the source asked for (e.g. ``constant 1 m^2 (no
        snr quality reports)``), and the ``log`` estimate per gNB (``variance_sigma_m_by_gnb``:
        ``id=sigma`` pooled over batches as the residual-count weighted RMS;
        ``variance_sigma_samples_by_gnb``); RSTD with timing quality: ``rstd_reference_share_used``,
        the reference's share of the smallest reported variance (window-weighted mean over the
        batches, with their range when they differ).
        """
        out: dict[str, str] = {}
        used = [u for u, _ in self.weights_used.most_common()]
        if used and used != [self.requested_source]:
            out["variance_source_used"] = " | ".join(
                f"{u} ({self.weights_used[u]} windows)" if len(used) > 1 else u for u in used
            )
        if self.log_sigmas:
            sig = np.stack([s for s, _ in self.log_sigmas])
            cnt = np.stack([c for _, c in self.log_sigmas]).astype(float)
            w = np.where(np.isfinite(sig), cnt, 0.0)
            tot = w.sum(axis=0)
            pooled = np.sqrt(
                np.where(tot > 0, (w * np.nan_to_num(sig) ** 2).sum(axis=0) / np.maximum(tot, 1), np.nan)
            )
            out["variance_sigma_m_by_gnb"] = ",".join(
                f"{g}={s:.4g}" for g, s in zip(self.gnb_ids, pooled.tolist(), strict=True)
            )
            out["variance_sigma_samples_by_gnb"] = ",".join(
                f"{g}={int(c)}" for g, c in zip(self.gnb_ids, cnt.sum(axis=0).tolist(), strict=True)
            )
        if self.reference_shares:
            sh = np.array([q for q, _ in self.reference_shares])
            nw = np.array([n for _, n in self.reference_shares], dtype=float)
            mean = float((sh * nw).sum() / nw.sum())
            text = f"{mean:.4g}"
            if sh.min() != sh.max():
                text += f" (batches {sh.min():.4g}-{sh.max():.4g})"
            out["rstd_reference_share_used"] = text
        return out

    def notes(self) -> list[str]:
        """Warnings on how the run was weighted (for stderr), e.g. no quality reports."""
        out = []
        for u, n in self.weights_used.items():
            if u != self.requested_source and not u.startswith(self.requested_source):
                out.append(
                    f"weights: {u} in {n} window(s), not the requested {self.requested_source}"
                )
        if self.truth_note:
            out.append(f"ground truth: {self.truth_note}")
        meta = self.weights_metadata()
        if "variance_sigma_m_by_gnb" in meta:
            out.append(f"weights from the log's residuals, sigma [m] per gNB: {meta['variance_sigma_m_by_gnb']}")
        return out

    @property
    def unsolved(self) -> int:
        """The most windows any chain left unsolved."""
        return max((c.windows - c.solved for c in self.chains.values()), default=0)

    def summary_line(self) -> str:
        """Return the run's summary as one line.

        Windows, destination, each chain's solve count (with the windows where an anchor was
        excluded, for a robust chain) and the unsolved windows (a result, not a failure: they are
        in the output with their status).
        """
        parts = [
            f"{cid} {c.solved}/{c.windows} solved"
            + ("" if c.with_exclusion is None else f" ({c.with_exclusion} with an anchor excluded)")
            for cid, c in self.chains.items()
        ]
        dest = "<stdout>" if self.output == "-" else self.output
        line = f"{self.windows} windows -> {dest}: " + ", ".join(parts)
        if self.unsolved:
            line += f" ({self.unsolved} window(s) unsolved)"
        return line

    def problems(self) -> list[str]:
        """Return the input that could not be read (the output was written).

        Skipped or damaged records, dropped measurements. Unsolved windows are results, not
        problems. Empty when every record was used.
        """
        out = []
        if self.decode.n_skipped or self.decode.dropped_measurements:
            out.append(self.decode.describe())
        return out


ProgressFn = Callable[[int, int | None], None]


@dataclass(frozen=True)
class DenoiseOptions:
    """The validated options of a denoise run (:func:`plan`): chains, pipeline, batch size."""

    chains: Sequence[Chain]
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    batch_windows: int = 4096
    foxglove: bool = True
    command: str = ""
    #: the ROS 2 topic of ``sensor_msgs/msg/NavSatFix`` fixes that gives the truth (None: the
    #: log's ``tdoa.GroundTruth``); the truth is then written as ``tdoa.GroundTruth`` too
    truth_topic: str | None = None

    def __post_init__(self) -> None:
        if not self.chains:
            raise ConfigError("denoise needs at least one filter chain")
        ids = [c.chain_id for c in self.chains]
        if len(set(ids)) != len(ids):
            raise ConfigError(f"two chains share the name {ids}; give each a different --name")
        if self.batch_windows < 1:
            raise ConfigError(f"batch size must be >= 1 window, got {self.batch_windows}")


@dataclass(frozen=True)
class DenoiseRequest:
    """A denoise run as the command line states it, before validation (:func:`plan`).

    ``filters``: chain steps ``NAME[:p=v,...]`` (empty: ``ages``); ``shared_params``: values of
    ``alpha``/``beta``/``window``/``order``/``q`` for every step that has the parameter (None =
    not given); ``estimator``: ``snapshot`` or ``window`` (which replaces the filters);
    ``solver_options``: only the options given (``gd_step``, ``gd_max_iter``, ``gd_tol_m``,
    ``max_iter``); ``robust``: outlier-robust solving of every chain (none, huber, cauchy,
    fde; :mod:`tdoa_cli.estimation.robust`).
    """

    filters: Sequence[str] = ()
    chain_name: str | None = None
    shared_params: Mapping[str, object] = field(default_factory=dict)
    estimator: str = "snapshot"
    velocity_prior_sigma_mps: tuple[float, float] | None = None
    #: track/smooth: the motion model (None: the default)
    motion_model: str | None = None
    variance_source: str = "snr"
    sigma_m: float | None = None
    no_report_weights: str = "log"
    rstd_reference_share: str = "estimate"
    ranging_model: str | None = None
    processing_gain_db: float | None = None
    rtd_correction: bool = True
    solver: str = "gn"
    solver_options: Mapping[str, Any] = field(default_factory=dict)
    robust: str = "none"
    gate_m: float | None = None
    #: where the receiver is (None: as the deployment declares) and explicit height bounds (m)
    receiver_side: str | None = None
    z_min_m: float | None = None
    z_max_m: float | None = None
    max_speed_mps: float = 100.0
    batch_windows: int = 4096
    foxglove: bool = True
    command: str = ""
    truth_topic: str | None = None


DEFAULT_FILTER = "ages"


def output_target(source: str, output: str | None) -> str:
    """Where a run writes: ``output``, or ``source`` itself (in place) when no output is given.

    Raises
    ------
    OutputError
        ``output`` names ``source`` itself (the same file, whatever the spelling): only a run
        without an output rewrites its input.
    """
    if output is None:
        if source == "-":
            raise ConfigError(
                "reading stdin needs -o FILE or -o - (there is no file to annotate in place)"
            )
        return source
    _refuse_output_is_input(source, output)
    return output


def _refuse_output_is_input(source: str, target: str) -> None:
    """Refuse ``-o`` naming the input file (same device and inode, :func:`os.path.samefile`)."""
    if source == "-" or target == "-":
        return
    try:
        same = os.path.samefile(source, target)
    except (OSError, ValueError):  # one of them does not exist (the reader says so)
        return
    if same:
        raise OutputError(
            f"{target}: is this command's input; drop -o to annotate {source} in place, or "
            "write the output to another file"
        )


def check_in_place(source: str, *, force: bool = False) -> None:
    """Refuse an in-place rewrite of ``source`` that would do harm, before any work.

    Refused: a symbolic link (its target would be replaced by a regular file, or the link by
    one) and anything that is not a regular file (a FIFO, a device, ``/dev/stdin``); unless
    ``force``, a file without any write permission bit (read-only) and a file with more than
    one hard link (the new file would leave the other names with the old content). A missing
    file or a folder is left to the reader's own error. docs/reliability.md (hostile
    conditions, item 15) gives the reasons.

    Raises
    ------
    OutputError
        One line naming the file and what to do instead.
    """
    try:
        st = os.lstat(source)
    except OSError:
        return
    if stat.S_ISLNK(st.st_mode):
        raise OutputError(
            f"{source}: is a symbolic link; it is not rewritten in place: give -o FILE, or the "
            "path of the file it points to"
        )
    if stat.S_ISDIR(st.st_mode):
        return
    if not stat.S_ISREG(st.st_mode):
        raise OutputError(
            f"{source}: is not a regular file (a pipe or device); it cannot be rewritten in "
            "place: give -o FILE"
        )
    if force:
        return
    if st.st_mode & 0o222 == 0:
        raise OutputError(
            f"{source}: is read-only; make it writable (chmod u+w), pass --force, or give -o FILE"
        )
    if st.st_nlink > 1:
        raise OutputError(
            f"{source}: has {st.st_nlink} hard links; rewriting it in place would detach it "
            "from its other names (they keep the old content): pass --force, or give -o FILE"
        )


def many_targets(sources: Sequence[str], output: str | None) -> list[str]:
    """Where a run over several logs writes: each in place, or ``output/<file name>``.

    Raises
    ------
    ConfigError
        stdin among them, a log given twice, ``output`` not an existing folder, or two logs
        of the same file name into one folder.
    """
    if "-" in sources:
        raise ConfigError("several logs are read from files: stdin (-) goes alone")
    seen: set[str] = set()
    for s in sources:
        key = os.path.realpath(s)
        if key in seen:
            raise ConfigError(f"{s}: given twice")
        seen.add(key)
    if output is None:
        return list(sources)
    if output == "-" or not os.path.isdir(output):
        raise ConfigError(
            f"-o {output}: with several logs -o names an existing folder (each log is written "
            "there under its own file name)"
        )
    targets = [os.path.join(output, os.path.basename(s)) for s in sources]
    names = [os.path.basename(s) for s in sources]
    dup = next((n for n in names if names.count(n) > 1), None)
    if dup is not None:
        raise ConfigError(f"two logs named {dup} would be written to {output}; rename one")
    for s, t in zip(sources, targets, strict=True):
        _refuse_output_is_input(s, t)
    return targets


def _denoise_job(job: tuple[str, str], *, opts: DenoiseOptions, force: bool) -> DenoiseResult:
    """One file of :func:`denoise_many` (a Dask task: module level, picklable arguments)."""
    source, target = job
    return denoise(source, target, opts, force=force)


def denoise_many(
    jobs: Sequence[tuple[str, str]],
    opts: DenoiseOptions,
    *,
    force: bool = False,
    scheduler: str | None = None,
    workers: int | None = None,
) -> Iterator[DenoiseResult | TdoaError]:
    """Run :func:`denoise` on each ``(source, target)``, yielding the results in that order.

    One after another here, or one Dask task per file (``scheduler``, ``workers``:
    :func:`tdoa_cli.analysis.cluster.map_files`); each output is the bytes the local run writes.
    A file's :class:`TdoaError` is yielded in its place and the other files go on.
    """
    yield from map_files(
        _denoise_job, list(jobs), scheduler=scheduler, workers=workers, opts=opts, force=force
    )


def plan(request: DenoiseRequest) -> DenoiseOptions:
    """Return the validated :class:`DenoiseOptions` of ``request`` (raises :class:`ConfigError`)."""
    steps = [parse_step(t, request.shared_params) for t in (request.filters or (DEFAULT_FILTER,))]
    if request.estimator != "snapshot" and request.filters:
        raise ConfigError(f"--estimator {request.estimator} replaces the filters; drop --filter")
    prior = request.velocity_prior_sigma_mps
    chain = make_chain(
        steps,
        estimator=request.estimator,
        chain_id=request.chain_name,
        velocity_prior_sigma_mps=prior,
        motion_model=request.motion_model,
    )
    cfg = PipelineConfig(
        variance_source=request.variance_source,
        sigma_m=request.sigma_m,
        no_report_weights=request.no_report_weights,
        rstd_reference_share=request.rstd_reference_share,
        ranging_model=request.ranging_model,
        processing_gain_db=request.processing_gain_db,
        rtd_correction=request.rtd_correction,
        solver=request.solver,
        solver_options=dict(request.solver_options),
        robust=request.robust,
        velocity_prior_sigma_mps=prior,
        gate_m=request.gate_m,
        receiver_side=request.receiver_side,
        z_min_m=request.z_min_m,
        z_max_m=request.z_max_m,
        max_speed_mps=request.max_speed_mps,
    )
    return DenoiseOptions(
        chains=[chain],
        pipeline=cfg,
        batch_windows=request.batch_windows,
        foxglove=request.foxglove,
        command=request.command,
        truth_topic=request.truth_topic,
    )


class _Annotator:
    def __init__(self, out: OutputLog, opts: DenoiseOptions, result: DenoiseResult) -> None:
        self.out = out
        self.opts = opts
        self.result = result
        self.in_topics: set[str] = set()
        self.gnbs_written = False
        self._chains: list[Chain] | None = None
        self._seq = 0
        #: the last fixes of each chain (and the truth) for its PosesInFrame trail
        self.trails: dict[str, np.ndarray[Any, Any]] = {}
        self.trail_seen: dict[str, int] = {}
        #: ``tdoa.GroundTruth`` messages written (the truth of ``--truth-topic``)
        self.truth_written = 0
        #: the input log, whose ``/tf`` channel (of an earlier run) takes this run's transforms
        self.source: InputLog | None = None
        #: the tracker state of each track/smooth chain, carried from batch to batch
        self.track_states: dict[str, TrackState] = {
            c.chain_id: TrackState(c.estimator, config_for(c.motion_model or None))
            for c in opts.chains
            if c.estimator in ESTIMATORS
        }

    def active_chains(self) -> list[Chain]:
        """Return the chains to compute.

        The user's, plus the baseline unless the input has it already.
        """
        if self._chains is None:
            chains = list(self.opts.chains)
            for c in chains:
                if TOPIC_ESTIMATE_PREFIX + c.chain_id in self.in_topics:
                    raise ConfigError(
                        f"the log already holds a chain named {c.chain_id!r} "
                        f"({TOPIC_ESTIMATE_PREFIX}{c.chain_id}); name this one with --name"
                    )
            if TOPIC_ESTIMATE_PREFIX + BASELINE.chain_id not in self.in_topics and all(
                c.chain_id != BASELINE.chain_id for c in chains
            ):
                chains.insert(0, BASELINE)
                self.result.baseline_written = True
            self._chains = chains
            for c in chains:
                self.result.chains[c.chain_id] = ChainCounts()
        return self._chains

    def chain_config(self, chain: Chain) -> PipelineConfig:
        """Return the options ``chain`` is solved with.

        The run's, except that the ``latest`` baseline this run adds is always solved plainly
        (``robust=none``), so it stays the reference the report normalises by.
        """
        cfg = self.opts.pipeline
        if self.result.baseline_written and chain.chain_id == BASELINE.chain_id:
            return replace(cfg, robust="none")
        return cfg

    def channel_meta(self, chain: Chain) -> dict[str, str]:
        return {
            "chain": chain.label,
            "tdoa_version": __version__,
            **self.chain_config(chain).as_metadata(),
        }

    def messages(
        self, batch: WindowBatch, dep: Deployment
    ) -> list[tuple[int, int, int, dict[str, Any]]]:
        """(log_time, order, channel, message) of every annotation of ``batch``."""
        out = self.out
        cfg = self.opts.pipeline
        prep = prepare(batch, dep, cfg)
        self.result.weights_used[prep.weights_used] += len(batch)
        if prep.reference_share is not None:
            self.result.reference_shares.append((prep.reference_share, len(batch)))
        if prep.sigma_by_gnb_m is not None and prep.sigma_samples is not None:
            self.result.log_sigmas.append((prep.sigma_by_gnb_m, prep.sigma_samples))
            self.result.gnb_ids = [int(g) for g in dep.gnb_ids]
        t_last = batch.t_ns[:, -1]
        items: list[tuple[int, int, int, dict[str, Any]]] = []

        def add(cid: int, times: np.ndarray[Any, Any], msgs: list[dict[str, Any]]) -> None:
            for t, m in zip(times.tolist(), msgs, strict=True):
                self._seq += 1
                items.append((int(t), self._seq, cid, m))

        if not self.gnbs_written and TOPIC_FOX_GNBS not in self.in_topics and self.opts.foxglove:
            cid = out.channel(TOPIC_FOX_GNBS, "foxglove.SceneUpdate")
            add(
                cid,
                t_last[:1],
                [foxglove.gnb_scene_update(int(t_last[0]), dep.gnb_ids, dep.positions_m)],
            )
        self.gnbs_written = True
        if self.opts.truth_topic is not None and batch.truth_pos_m is not None:
            has = np.asarray(np.isfinite(batch.truth_pos_m).all(axis=(1, 2)), dtype=bool)
            if has.any():
                cid = out.channel(TOPIC_TRUTH, GROUND_TRUTH, {"source": self.opts.truth_topic})
                add(cid, t_last[has], truth_to_msgs(batch.take(has), dep))
                self.truth_written += int(has.sum())
        if (
            self.opts.foxglove
            and batch.truth_pos_m is not None
            and TOPIC_FOX_POSE_PREFIX + TRUTH_ID not in self.in_topics
        ):
            ok = np.isfinite(batch.truth_pos_m[:, -1]).all(axis=1)
            if ok.any():
                self._views(add, TRUTH_ID, t_last[ok], batch.truth_pos_m[ok, -1], None, dep, {})
        results = [
            run_chain(
                batch,
                dep,
                chain,
                self.chain_config(chain),
                prep,
                self.track_states.get(chain.chain_id),
            )
            for chain in self.active_chains()
        ]
        pbounds = position_bounds(batch, dep, prep, results[0].fixes.position_m)
        for res in results:
            chain = res.chain
            self._count(chain, res)
            meta = self.channel_meta(chain)
            cid = out.channel(TOPIC_ESTIMATE_PREFIX + chain.chain_id, POSITION_ESTIMATE, meta)
            msgs = estimates_to_msgs(
                batch,
                dep,
                res.fixes,
                chain_id=chain.chain_id,
                chain=chain.label,
                denoised_m=res.denoised_m,
                errors=res.errors,
                bounds=pbounds,
            )
            st = self.track_states.get(chain.chain_id)
            if st is not None and len(st.last_pcrb_m) == len(msgs):
                for m, pc in zip(msgs, st.last_pcrb_m.tolist(), strict=True):
                    if math.isfinite(pc):
                        m["pcrb_m"] = pc
            add(cid, t_last, msgs)
            solved = res.fixes.solved
            if res.errors is not None:
                ok = solved & np.isfinite(res.errors["err_3d_m"])
                cid = out.channel(TOPIC_ERROR_PREFIX + chain.chain_id, POSITION_ERROR, meta)
                sub = {k: v[ok] for k, v in res.errors.items()}
                add(cid, t_last[ok], errors_to_msgs(batch.take(ok), chain.chain_id, sub))
            if self.opts.foxglove and solved.any():
                self._views(
                    add,
                    chain.chain_id,
                    t_last[solved],
                    res.fixes.position_m[solved],
                    res.fixes.covariance_m2[solved],
                    dep,
                    meta,
                )
        return items

    def _views(
        self,
        add: Callable[[int, np.ndarray[Any, Any], list[dict[str, Any]]], None],
        track_id: str,
        t_ns: np.ndarray[Any, Any],
        pos_m: np.ndarray[Any, Any],
        cov_m2: np.ndarray[Any, Any] | None,
        dep: Deployment,
        meta: dict[str, str],
    ) -> None:
        """Add the Foxglove views of one track's fixes (finite ``pos_m`` ``[B, 3]`` at ``t_ns``).

        PoseInFrame, the PosesInFrame trail, the ``enu`` -> ``uav/<track>`` FrameTransform on
        ``/tf``, and (with an origin) the LocationFix located at ``uav/<track>``.
        """
        out = self.out
        cid = out.channel(TOPIC_FOX_POSE_PREFIX + track_id, "foxglove.PoseInFrame", meta)
        add(cid, t_ns, foxglove.pose_in_frame_batch(t_ns, pos_m))
        cid = out.channel(TOPIC_FOX_TRAIL_PREFIX + track_id, "foxglove.PosesInFrame", meta)
        trail, self.trails[track_id] = foxglove.poses_trail_batch(
            t_ns, pos_m, self.trails.get(track_id)
        )
        # one trail every TRAIL_EVERY fixes (the view updates a few times a second; a trail per
        # fix doubled the time of a denoise pass)
        first = self.trail_seen.get(track_id, 0)
        pick = np.flatnonzero((first + np.arange(len(trail)) + 1) % foxglove.TRAIL_EVERY == 0)
        self.trail_seen[track_id] = first + len(trail)
        add(cid, t_ns[pick], [trail[i] for i in pick.tolist()])
        frame = UAV_FRAME_PREFIX + track_id
        if self.source is not None:  # one /tf channel, also when the input has one already
            for ch in self.source.data_channels():
                if ch.topic == TOPIC_FOX_TF:
                    out.copy_channel(ch, self.source.schemas)
        cid = out.channel(TOPIC_FOX_TF, "foxglove.FrameTransform")
        add(cid, t_ns, foxglove.frame_transform_batch(t_ns, "enu", frame, pos_m))
        if dep.origin is not None:
            cid = out.channel(TOPIC_FOX_FIX_PREFIX + track_id, "foxglove.LocationFix", meta)
            add(
                cid,
                t_ns,
                foxglove.location_fix_batch(t_ns, pos_m, cov_m2, dep.origin, frame_id=frame),
            )

    def _count(self, chain: Chain, res: ChainResult) -> None:
        c = self.result.chains[chain.chain_id]
        c.windows += len(res.fixes)
        c.solved += int(res.fixes.solved.sum())
        if res.fixes.excluded is not None:
            c.with_exclusion = (c.with_exclusion or 0) + int(res.fixes.excluded.any(axis=1).sum())
        from tdoa_cli.model.batch import STATUS_NAMES

        for code, n in zip(*np.unique(res.fixes.status, return_counts=True), strict=True):
            c.status[STATUS_NAMES.get(int(code), "failed")] += int(n)


#: the order of the added messages: log time, then the order they were made in
_TIME_ORDER = operator.itemgetter(0, 1)
#: added messages encoded at once (their dicts are released block by block)
ENCODE_BLOCK = 4096


def denoise(
    source: str,
    target: str,
    opts: DenoiseOptions,
    *,
    force: bool = False,
    progress: ProgressFn | None = None,
) -> DenoiseResult:
    """Annotate ``source`` (path or ``-``) into ``target`` (path, ``-``, or ``source`` itself).

    ``target == source`` is the in-place mode: the complete annotated file replaces the input only
    when it is finished (:func:`check_in_place` first; ``force`` also allows a read-only or
    hard-linked input). Raises TdoaError subclasses; the output is committed only on success.
    """
    in_place = target == source and source != "-"
    if in_place:
        check_in_place(source, force=force)
    result = DenoiseResult(
        input_name=source, output=target, requested_source=opts.pipeline.source_in_force
    )
    smooth = [c for c in opts.chains if c.estimator == "smooth"]
    if smooth and source == "-":
        raise ConfigError(
            "--estimator smooth reads the log twice (a first pass for the smoother); "
            "give a file instead of stdin"
        )
    truth = TopicTruth(opts.truth_topic) if opts.truth_topic is not None else None
    if truth is not None:
        truth.collect(source)
    with (
        relaxed_gc(),
        open_input(source) as log,
        OutputLog(target, force=force, replace_input=in_place, source=log) as out,
    ):
        ann = _Annotator(out, opts, result)
        ann.source = log
        if smooth:
            _smoother_pass(source, opts, [ann.track_states[c.chain_id] for c in smooth])
        summ = LogSummary(log.name)

        pending: list[tuple[int, int, int, bytes]] = []
        tally = ContentsTally()
        for seg in read_segments(log, batch_windows=opts.batch_windows, summary=summ, truth=truth):
            # every channel so far (a superset of the channels of the messages read so far)
            ann.in_topics.update(ch.topic for ch in log.data_channels())
            new: list[tuple[int, int, int, dict[str, Any]]] = []
            for batch in seg.batches:
                assert seg.deployment is not None
                new.extend(ann.messages(batch, seg.deployment))
                result.windows += len(batch)
                tally.add(batch)
            new.sort(key=_TIME_ORDER)
            # encoded in blocks (each message's dict replaced by its bytes, so the dicts go as
            # they are encoded), then merged by log time with the copied records and written
            # in runs (OutputLog.copy_merged)
            enc: list[tuple[int, int, int, bytes]] = []
            while new:
                block = new[:ENCODE_BLOCK]
                del new[:ENCODE_BLOCK]
                data = encode_messages([m for _, _, _, m in block])
                enc.extend((t, o, cid, d) for (t, o, cid, _), d in zip(block, data, strict=True))
            block, data = [], []
            pending = list(heapq.merge(pending, enc, key=_TIME_ORDER))
            enc = []
            i = out.copy_merged(seg.records, log, [(t, cid, d) for t, _, cid, d in pending])
            pending = pending[i:]
            if progress is not None:
                progress(log.bytes_read, log.size_bytes)
        out.write_many([(t, cid, d) for t, _, cid, d in pending])
        result.decode = summ.stats
        result.input_sha256 = log.sha256
        tally.deployment = summ.deployment
        counts = {t: summ.messages_per_topic.get(t, 0) for t in COUNTED_TOPICS}
        counts[TOPIC_TRUTH] += ann.truth_written
        if truth is not None:
            result.truth_note = truth.describe()
        out.metadata(
            CONTENTS,
            tally.record(
                "tdoa denoise",
                counts,
                windows_skipped=summ.stats.n_skipped,
                notes=result.problems(),
            ),
        )
        out.metadata(
            "tdoa.denoise",
            {
                "tool": "tdoa denoise",
                "tdoa_version": __version__,
                "command": opts.command,
                "input": log.name,
                "input_sha256": log.sha256,
                "chains": " | ".join(f"{c.chain_id}={c.label}" for c in ann.active_chains()),
                **opts.pipeline.as_metadata(),
                **result.weights_metadata(),
                **{
                    f"track_counts.{cid}": ",".join(
                        f"{k}={v}" for k, v in st.counts.as_metadata().items()
                    )
                    for cid, st in ann.track_states.items()
                },
            },
        )
        out.commit()
    return result


def _smoother_pass(source: str, opts: DenoiseOptions, states: Sequence[TrackState]) -> None:
    """First pass of the smoother: track the whole log, keep the state history, smooth it.

    The smoother needs every later measurement before it can give a window's fix, so the fixes
    come from this pass and the second (the copy-through) writes them in log order, as every
    other chain's. Memory: the history (27 floats per instance, ~0.22 kB) of the whole log.
    """
    cfg = opts.pipeline
    with open_input(source) as log:
        for seg in read_segments(
            log, batch_windows=opts.batch_windows, summary=LogSummary(log.name)
        ):
            for batch in seg.batches:
                assert seg.deployment is not None
                dep = seg.deployment
                prep = prepare(batch, dep, cfg)
                for st in states:
                    st.prepass(*tracker_inputs(batch, dep, cfg, prep))
    for st in states:
        st.finish()
