"""One streaming pass over a ``tdoa`` log, in segments of a bounded number of windows.

A :class:`Segment` holds the input records of a stretch of the file (for copy-through, in file
order) and the windows decoded from them as :class:`~tdoa_cli.model.batch.WindowBatch` es. Memory
stays at about ``batch_windows`` windows whatever the file's size.
"""

from __future__ import annotations

import os
import stat
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

from mcap.records import Attachment, Channel, Message, Metadata, Schema

from tdoa_cli.errors import ConfigError, LogFormatError
from tdoa_cli.io.codec import DecodeStats, Where, WindowAssembler, msg_to_deployment
from tdoa_cli.io.jsonenc import decode_message
from tdoa_cli.io.logio import InputLog
from tdoa_cli.io.ros2truth import TopicTruth
from tdoa_cli.io.schema import (
    DEPLOYMENT,
    GROUND_TRUTH,
    MEASUREMENT_WINDOW,
    TOPIC_DEPLOYMENT,
    TOPIC_MEASUREMENTS,
    TOPIC_TRUTH,
)
from tdoa_cli.model.batch import Deployment, WindowBatch

Record = Schema | Channel | Message | Metadata | Attachment

#: ``progress(done, total)``: bytes of the input read so far and the input's size (None for a
#: pipe); called with non-decreasing ``done``, last with everything read. The library's commands
#: take one; the command line draws it (``tdoa_cli.cli.tools.Progress``).
ProgressFn = Callable[[int, int | None], None]

#: messages between two progress calls of :func:`read_segments`
PROGRESS_EVERY_MESSAGES = 4096


def file_progress(
    paths: Sequence[str], progress: ProgressFn | None
) -> list[ProgressFn | None]:
    """Split one ``progress`` over several inputs read one after the other.

    Returns one :data:`ProgressFn` per path, each reporting the bytes read of all the inputs so
    far against their total size (None when one of them is a pipe or stdin).
    """
    if progress is None:
        return [None] * len(paths)
    sizes: list[int | None] = []
    for p in paths:
        try:
            st = os.stat(p) if p != "-" else None
        except OSError:
            st = None
        sizes.append(st.st_size if st is not None and stat.S_ISREG(st.st_mode) else None)
    total = None if any(z is None for z in sizes) else sum(z for z in sizes if z is not None)
    state = {"finished": 0, "last": 0}

    def one(first: bool) -> ProgressFn:
        started = [False]

        def report(done: int, _total: int | None) -> None:
            if not started[0]:  # a new input: the ones before it are read
                started[0] = True
                state["finished"] += 0 if first else state["last"]
            state["last"] = done
            progress(state["finished"] + done, total)

        return report

    return [one(i == 0) for i in range(len(paths))]


@dataclass
class Segment:
    """A stretch of the file: its input records (file order) and the windows decoded from them."""

    records: list[Record]
    batches: list[WindowBatch]
    deployment: Deployment | None


@dataclass
class LogSummary:
    """What one pass learned about a log besides its windows."""

    name: str
    deployment: Deployment | None = None
    metadata: list[tuple[str, dict[str, str]]] = field(default_factory=list)
    n_attachments: int = 0
    messages_per_topic: Counter[str] = field(default_factory=Counter)
    stats: DecodeStats = field(default_factory=DecodeStats)
    first_ns: int | None = None
    last_ns: int | None = None


def _json(data: bytes, where: Where) -> Any:
    try:
        return decode_message(data)
    except (ValueError, UnicodeDecodeError) as err:
        raise where.error(f"not valid JSON ({err})") from err
    except RecursionError as err:
        raise where.error("not valid JSON (nested too deeply)") from err


#: what :func:`read_segments` does with a channel's messages (decided once per channel)
_OTHER, _SKIP, _WINDOW, _TRUTH, _DEPLOYMENT = range(5)


def read_segments(
    log: InputLog,
    *,
    batch_windows: int = 4096,
    summary: LogSummary | None = None,
    on_message: Callable[[Message, Channel, Schema | None], None] | None = None,
    on_message_if: Callable[[Channel, Schema | None], bool] | None = None,
    keep_records: bool = True,
    progress: ProgressFn | None = None,
    truth: TopicTruth | None = None,
) -> Iterator[Segment]:
    """Yield the log as segments. Raises LogFormatError for a file that is not a ``tdoa`` log.

    ``on_message`` sees every message (e.g. to collect estimates for ``report``), or with
    ``on_message_if`` only the messages of the channels for which that returns True (asked once
    per channel). ``keep_records`` False: the segments' ``records`` stay empty (a pass that
    copies nothing). ``progress`` (:data:`ProgressFn`) is told the bytes read every
    :data:`PROGRESS_EVERY_MESSAGES` messages and once at the end of the pass.

    ``truth`` (:class:`~tdoa_cli.io.ros2truth.TopicTruth`, its fixes collected by a first pass,
    :meth:`~tdoa_cli.io.ros2truth.TopicTruth.collect`): the windows' ground truth comes from the
    fixes of that topic, interpolated to the instance times. A log that also carries
    ``tdoa.GroundTruth`` messages is then refused (two truths). Without ``truth``, the truth is
    that of the ``tdoa.GroundTruth`` messages.
    """
    summ = summary if summary is not None else LogSummary(log.name)
    records: list[Record] = []
    assembler: WindowAssembler | None = None
    deployment: Deployment | None = None
    last_window_time = -1
    counts: Counter[int] = Counter()
    n_windows_seen = 0
    n_messages = 0
    per_topic = summ.messages_per_topic
    # per channel id (a channel's first record is the one kept, InputLog.records): the channel,
    # its schema, what to do with its messages, whether on_message sees them
    channels: dict[int, tuple[Channel, Schema | None, int, bool]] = {}
    first_ns, last_ns = summ.first_ns, summ.last_ns

    def flush() -> Segment:
        nonlocal records
        summ.first_ns, summ.last_ns = first_ns, last_ns
        batches = assembler.flush() if assembler is not None else []
        if truth is not None:
            truth.attach(batches, deployment)
        seg = Segment(records, batches, deployment)
        records = []
        return seg

    for rec in log.records():
        if isinstance(rec, Message):
            info = channels.get(rec.channel_id)
            if info is None:
                ch = log.channels[rec.channel_id]
                schema = log.schemas.get(ch.schema_id)
                sname = schema.name if schema is not None else ""
                if truth is not None and ch.topic == truth.topic:
                    role = _SKIP  # read by truth.collect before this pass
                elif sname == MEASUREMENT_WINDOW and ch.topic == TOPIC_MEASUREMENTS:
                    role = _WINDOW
                elif sname == GROUND_TRUTH and ch.topic == TOPIC_TRUTH:
                    role = _TRUTH
                elif sname == DEPLOYMENT and ch.topic == TOPIC_DEPLOYMENT:
                    role = _DEPLOYMENT
                else:
                    role = _OTHER
                seen = on_message is not None and (
                    on_message_if is None or on_message_if(ch, schema)
                )
                info = channels[rec.channel_id] = (ch, schema, role, seen)
            ch, schema, role, seen = info
            counts[rec.channel_id] += 1
            n_messages += 1
            if progress is not None and n_messages % PROGRESS_EVERY_MESSAGES == 0:
                progress(log.bytes_read, log.size_bytes)
            per_topic[ch.topic] += 1
            t = int(rec.log_time)
            if first_ns is None:
                first_ns = last_ns = t
            elif t < first_ns:
                first_ns = t
            elif t > last_ns:  # type: ignore[operator]  # set together with first_ns
                last_ns = t
            if t > last_window_time and assembler is not None and len(assembler) >= batch_windows:
                yield flush()
            if keep_records:
                records.append(rec)
            if seen:
                on_message(rec, ch, schema)  # type: ignore[misc]  # seen: on_message is set
            if role in (_OTHER, _SKIP):
                continue
            if role == _WINDOW:
                where = Where(log.name, ch.topic, counts[rec.channel_id])
                if assembler is None:
                    raise where.error(
                        f"measurement window before any deployment record on {TOPIC_DEPLOYMENT}: "
                        "the log cannot be solved"
                    )
                n_windows_seen += 1
                if assembler.add_window(_json(rec.data, where), counts[rec.channel_id]) is not None:
                    last_window_time = max(last_window_time, t)
            elif role == _TRUTH:
                where = Where(log.name, ch.topic, counts[rec.channel_id])
                if truth is not None:
                    raise ConfigError(
                        f"{log.name}: holds its own ground truth on {TOPIC_TRUTH}; "
                        f"--truth-topic {truth.topic} would be a second one: leave it out"
                    )
                if assembler is not None:
                    assembler.add_truth(_json(rec.data, where), counts[rec.channel_id], ch.topic)
            else:
                where = Where(log.name, ch.topic, counts[rec.channel_id])
                new = msg_to_deployment(_json(rec.data, where), where)
                if assembler is not None:
                    yield flush()
                    summ.stats.merge(assembler.stats)
                deployment = new
                summ.deployment = new
                assembler = WindowAssembler(new, log.name, TOPIC_MEASUREMENTS)
        else:
            if isinstance(rec, Metadata):
                summ.metadata.append((rec.name, dict(rec.metadata)))
            elif isinstance(rec, Attachment):
                summ.n_attachments += 1
            if keep_records:
                records.append(rec)
    summ.first_ns, summ.last_ns = first_ns, last_ns
    if progress is not None:
        progress(log.bytes_read, log.size_bytes)
    yield flush()
    if assembler is not None:
        summ.stats.merge(assembler.stats)
    if deployment is None or n_windows_seen == 0:
        found = sorted({c.topic for c in log.channels.values()})
        want = f"{TOPIC_DEPLOYMENT} ({DEPLOYMENT}) and {TOPIC_MEASUREMENTS} ({MEASUREMENT_WINDOW})"
        if not found:
            raise LogFormatError(
                f"{log.name}: not a tdoa log: it has no channels (expected {want})"
            )
        if deployment is None and n_windows_seen == 0:
            shown = ", ".join(found[:8]) + (" ..." if len(found) > 8 else "")
            raise LogFormatError(
                f"{log.name}: not a tdoa log: expected channels {want}, found {shown}"
            )
        if deployment is None:
            raise LogFormatError(
                f"{log.name}: tdoa log without a deployment record on {TOPIC_DEPLOYMENT}"
            )
