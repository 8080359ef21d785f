"""Import field-trial tables (measurements, deployment, truth) into :mod:`tdoa_cli.model.batch` windows.

Three tables, CSV (comma), TSV (tab) or JSON lines, one header row / one object per line
(layouts in ``docs/interop.md``, an example set in ``sample_logs/tables/``):

* **measurements**: one row per measurement instance and gNB: time (``t_ns`` integer ns, or
  ``t_s`` decimal seconds), ``dl_prs_id``, the value (``toa_s`` or ``rstd_s``, seconds), the
  reference gNB ``ref_dl_prs_id`` (required for RSTD), the LPP quality fields (``tq_value``,
  ``tq_resolution_m``, ``rsrp_dbm``), optional ``snr_db``, ``sfn``, ``slot``.
* **deployment**: one row per gNB: ``dl_prs_id``, the position in WGS-84 (``lat_deg``,
  ``lon_deg``, ``h_m`` ellipsoidal) or ENU (``e_m``, ``n_m``, ``u_m``), the PRS configuration
  (``num_prb``, ``scs_hz``, ``periodicity_s``, ``carrier_frequency_hz``), ``rtd_offset_s``.
* **pair measurements** (kind ``pair``, UWB TDoA): one row per pair measurement: time,
  ``dl_prs_id_a``, ``dl_prs_id_b``, ``tdoa_s`` = ``(d_A - d_B) / c`` (or ``tdoa_m``, metres;
  ``--pair-sign b-a`` for ``d_B - d_A``); the pairs may change from row to row.
* **truth** (optional): time and WGS-84 or ENU position, optional velocity (``ve_mps`` ...),
  linearly interpolated to the instance times.

Windows of K instances are formed by time: instances are the distinct measurement times; a time
step larger than ``gap_factor`` PRS periods (or, for RSTD, a change of reference gNB) ends a run;
each run is cut into windows of K instances every ``hop`` instances (TS 37.355 Rel-17 measurement
instances, at most 32 per report). A gNB without a row in an instance is a missing (invalid)
measurement. Everything skipped is counted in :class:`ImportStats`.

Malformed tables raise :class:`~tdoa_cli.errors.TableError` with one line naming the file, the
line and the column. Geodetic conversions use :mod:`tdoa_cli.model.geodesy` (pymap3d).
"""

from __future__ import annotations

import csv
import hashlib
import itertools
import json
import math
import re
import shutil
import stat
import sys
import tempfile
import weakref
from collections.abc import Collection, Generator, Iterable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from decimal import ROUND_HALF_EVEN, Decimal, InvalidOperation
from pathlib import Path
from typing import IO, Any, Literal, cast

import numpy as np
from numpy.typing import NDArray

from tdoa_cli import __version__
from tdoa_cli.errors import ConfigError, TableError
from tdoa_cli.interop.tables import (
    DEPLOYMENT_COLUMNS,
    ENU_COLUMNS,
    GEO_COLUMNS,
    MEASUREMENT_COLUMNS,
    PAIR_SIGNS,
    TABLE_COLUMNS,
    TRUTH_COLUMNS,
    VELOCITY_COLUMNS,
)
from tdoa_cli.io.textout import note_input
from tdoa_cli.model.batch import (
    RECEIVER_SIDES,
    Deployment,
    MeasurementKind,
    Origin,
    PrsConfig,
    RangingModel,
    ReceiverSide,
    WindowBatch,
)
from tdoa_cli.model.constants import C_MPS, MAX_INSTANCES
from tdoa_cli.model.geodesy import check_origin, geodetic_to_enu
from tdoa_cli.model.interp import interpolate
from tdoa_cli.model.lpp import RESOLUTIONS_M, TQ_MAX_VALUE, rsrp_encode

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

__all__ = [
    "DEPLOYMENT_COLUMNS",
    "MEASUREMENT_COLUMNS",
    "TABLE_FORMATS",
    "TRUTH_COLUMNS",
    "ImportOptions",
    "ImportResult",
    "ImportStats",
    "import_tables",
    "import_to_log",
    "parse_column_map",
    "parse_origin",
]

TableFormat = Literal["auto", "csv", "tsv", "jsonl"]
TABLE_FORMATS: tuple[TableFormat, ...] = ("auto", "csv", "tsv", "jsonl")
TableFrame = Literal["auto", "wgs84", "enu"]
FRAMES: tuple[TableFrame, ...] = ("auto", "wgs84", "enu")
_MISSING_TEXT = frozenset({"", "nan", "na", "n/a", "null", "none"})
_NS = Decimal(1_000_000_000)


# --------------------------------------------------------------------------------------------
# Options
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ImportOptions:
    """How tables become windows (every field has a CLI option of the same name).

    Attributes
    ----------
    window : int
        K, instances per window, 1..32 (``maxMeasInstances-r17``). Default 5.
    hop : int or None
        Instances between window starts, 1..32; None = ``window`` (back-to-back windows).
    kind : MeasurementKind or None
        ``"toa"`` / ``"rstd"`` / ``"pair"``, or None: from the ``kind`` column or the value
        column present (``tdoa_s``/``tdoa_m`` or ``dl_prs_id_a``/``dl_prs_id_b``: pair).
    pair_sign : PairSign
        Pair tables: ``"a-b"`` (value = ``d_A - d_B``, the default) or ``"b-a"`` (value
        = ``d_B - d_A``, as Bitcraze LPS and UTIL write it); stored as ``a-b``.
    pair_fraction : float
        Pair tables: rows less than this share of the period (without --period-s or
        a periodicity_s column: the median interval between repeats of a pair) after the first
        row of an instance belong to it (one ranging round), in (0, 1].
    columns : Mapping of str to str
        Canonical name -> column name in the file; a key ``table.name`` (``measurements.``,
        ``deployment.``, ``truth.``) applies to one table only.
    origin : Origin or {"mean", "first"}
        WGS-84 origin of the ENU frame: an :class:`Origin`, ``"mean"`` (mean latitude,
        longitude and height of the gNBs of a WGS-84 deployment table) or ``"first"`` (the first
        gNB row). For an ENU deployment table only an explicit :class:`Origin` gives the log a
        WGS-84 origin (``"mean"`` / ``"first"`` leave it without one).
    frame : TableFrame
        ``"auto"`` (whichever full position set a table has), ``"wgs84"`` or ``"enu"`` (needed
        only when a table has both).
    period_s : float or None
        PRS period, s (> 0); None = the deployment's ``periodicity_s`` column, else the
        median step between instance times.
    gap_factor : float
        A time step larger than ``gap_factor`` periods ends a run of instances (> 1).
    max_truth_gap_s : float
        Truth samples further apart than this are not interpolated between, s (> 0).
    ranging_model, processing_gain_db : RangingModelName and float
        How ``snr_db`` maps to a ranging variance
        (:class:`~tdoa_cli.model.batch.RangingModel`), recorded in the deployment.
    table_format : TableFormat
        ``auto`` (by extension: ``.jsonl``/``.ndjson``/``.json`` JSON lines, ``.tsv``
        tab, else CSV), ``csv``, ``tsv`` or ``jsonl``; applies to all three tables.
    receiver_side : ReceiverSide
        Where the receiver is relative to the anchors (``above`` / ``below`` /
        ``either``, :data:`~tdoa_cli.model.batch.RECEIVER_SIDES`), recorded in the deployment;
        ``either`` (the default) lets the solver try both sides.
    """

    window: int = 5
    hop: int | None = None
    kind: str | None = None
    columns: Mapping[str, str] = field(default_factory=dict)
    origin: Origin | str = "mean"
    frame: str = "auto"
    period_s: float | None = None
    gap_factor: float = 1.5
    max_truth_gap_s: float = 1.0
    ranging_model: str = "textbook"
    processing_gain_db: float = 10.0
    table_format: str = "auto"
    receiver_side: str = "either"
    pair_sign: str = "a-b"
    pair_fraction: float = 0.5

    def __post_init__(self) -> None:
        if self.receiver_side not in RECEIVER_SIDES:
            raise ConfigError(
                f"receiver side must be one of {', '.join(RECEIVER_SIDES)}, got {self.receiver_side!r}"
            )
        if isinstance(self.window, bool) or not 1 <= int(self.window) <= MAX_INSTANCES:
            raise ConfigError(f"window must be in 1..{MAX_INSTANCES}, got {self.window}")
        if self.hop is not None and not 1 <= int(self.hop) <= MAX_INSTANCES:
            raise ConfigError(f"hop must be in 1..{MAX_INSTANCES}, got {self.hop}")
        if self.kind is not None and self.kind not in ("toa", "rstd", "pair"):
            raise ConfigError(f"kind must be one of toa, rstd, pair, got {self.kind!r}")
        if self.pair_sign not in PAIR_SIGNS:
            raise ConfigError(
                f"pair sign must be one of {', '.join(PAIR_SIGNS)}, got {self.pair_sign!r}"
            )
        if not (math.isfinite(self.pair_fraction) and 0 < self.pair_fraction <= 1):
            raise ConfigError(f"pair fraction must be in (0, 1], got {self.pair_fraction}")
        if isinstance(self.origin, str) and self.origin not in ("mean", "first"):
            raise ConfigError(
                f"origin must be 'mean', 'first' or LAT,LON,H (deg, deg, m), got {self.origin!r}"
            )
        if isinstance(self.origin, Origin):
            check_origin(self.origin)
        if self.frame not in FRAMES:
            raise ConfigError(f"frame must be one of {', '.join(FRAMES)}, got {self.frame!r}")
        if self.period_s is not None and not (
            math.isfinite(self.period_s) and 0 < self.period_s <= 10.24
        ):
            raise ConfigError(f"period_s must be in (0, 10.24] s, got {self.period_s}")
        if not (math.isfinite(self.gap_factor) and self.gap_factor > 1.0):
            raise ConfigError(f"gap_factor must be > 1, got {self.gap_factor}")
        if not (math.isfinite(self.max_truth_gap_s) and self.max_truth_gap_s > 0):
            raise ConfigError(f"max_truth_gap_s must be > 0 s, got {self.max_truth_gap_s}")
        if self.ranging_model not in ("textbook", "paper"):
            raise ConfigError(
                f"ranging_model must be one of textbook, paper, got {self.ranging_model!r}"
            )
        if not math.isfinite(self.processing_gain_db):
            raise ConfigError(f"processing_gain_db must be finite, got {self.processing_gain_db}")
        if self.table_format not in TABLE_FORMATS:
            raise ConfigError(
                f"table_format must be one of {', '.join(TABLE_FORMATS)}, got {self.table_format!r}"
            )
        for key in self.columns:
            table, dot, canon = key.rpartition(".")
            allowed = (
                TABLE_COLUMNS.get(table)
                if dot
                else MEASUREMENT_COLUMNS + (DEPLOYMENT_COLUMNS + TRUTH_COLUMNS)
            )
            if allowed is None:
                raise ConfigError(
                    f"column mapping {key!r}: table must be measurements, deployment or truth"
                )
            if canon not in allowed:
                raise ConfigError(
                    f"column mapping {key!r}: unknown column {canon!r}; allowed: "
                    + ", ".join(dict.fromkeys(allowed))
                )

    @property
    def effective_hop(self) -> int:
        """The hop in instances: ``hop``, or ``window`` when unset."""
        return int(self.window if self.hop is None else self.hop)

    def to_dict(self) -> dict[str, Any]:
        """Return the options as a plain dict (for provenance metadata)."""
        d = asdict(self)
        # the pair options are recorded for pair tables only (ImportResult.metadata), so that
        # the provenance of other imports stays as it was
        for key in ("pair_sign", "pair_fraction"):
            d.pop(key)
        d["columns"] = dict(self.columns)
        if isinstance(self.origin, Origin):
            d["origin"] = [
                self.origin.latitude_deg,
                self.origin.longitude_deg,
                self.origin.height_m,
            ]
        return d


def parse_column_map(items: Sequence[str]) -> dict[str, str]:
    """``["toa_s=my_toa", "truth.t_s=gps_time"]`` -> ``{"toa_s": "my_toa", ...}``."""
    out: dict[str, str] = {}
    for item in items:
        canon, eq, name = item.partition("=")
        if not eq or not canon.strip() or not name.strip():
            raise ConfigError(
                f"--column takes CANONICAL=NAME (e.g. toa_s=my_toa_col), got {item!r}"
            )
        out[canon.strip()] = name.strip()
    return out


def parse_origin(text: str) -> Origin | str:
    """``"mean"``, ``"first"`` or ``"LAT,LON,H"`` (degrees, degrees, metres ellipsoidal)."""
    t = text.strip()
    if t in ("mean", "first"):
        return t
    try:
        lat, lon, h = (float(x) for x in t.split(","))
    except ValueError as err:
        raise ConfigError(
            f"origin must be 'mean', 'first' or LAT,LON,H (deg, deg, m), got {text!r}"
        ) from err
    return check_origin(Origin(lat, lon, h))


# --------------------------------------------------------------------------------------------
# Reading tables
# --------------------------------------------------------------------------------------------
class _Table:
    """One table's raw cells by column, with the file line of every row (for error messages)."""

    def __init__(
        self,
        name: str,
        role: str,
        header_line: int,
        lines: list[int],
        cells: dict[str, list[Any]],
        sha256: str,
        mapping: Mapping[str, str],
    ) -> None:
        self.name = name
        self.role = role
        self.header_line = header_line
        self.lines = lines
        self.cells = cells
        self.sha256 = sha256
        self.mapping = mapping

    def __len__(self) -> int:
        return len(self.lines)

    def col(self, canon: str) -> str:
        """Return the file's column name of canonical column ``canon``."""
        return self.mapping.get(f"{self.role}.{canon}", self.mapping.get(canon, canon))

    def has(self, canon: str) -> bool:
        return self.col(canon) in self.cells

    def label(self, canon: str) -> str:
        c = self.col(canon)
        return f"'{c}'" if c == canon else f"'{c}' ({canon})"

    def error(self, row: int, canon: str, text: str) -> TableError:
        return TableError(f"{self.name}:{self.lines[row]}: column {self.label(canon)}: {text}")

    def missing(self, canon: str, hint: str = "") -> TableError:
        have = ", ".join(self.cells) or "none"
        return TableError(
            f"{self.name}:{self.header_line}: missing column {self.label(canon)}{hint} "
            f"(columns: {have}); map one with --column {canon}=NAME"
        )

    def raw(self, canon: str) -> list[Any]:
        return self.cells[self.col(canon)]


def _display(path: str) -> str:
    return "<stdin>" if path == "-" else path


#: Rows of the measurement table converted at a time (more than the largest instance can hold:
#: 32640 anchor pairs), bytes read at a time, and the longest line a table may have (characters).
_CHUNK_ROWS = 1 << 15
_READ_BYTES = 1 << 22
_MAX_LINE_CHARS = 1 << 24
#: the characters :meth:`str.splitlines` ends a line at (``\r\n`` is one break)
_BREAKS = frozenset("\n\r\v\f\x1c\x1d\x1e\x85\u2028\u2029")
_BOM = b"\xef\xbb\xbf"


class _Source:
    """A table file that can be read more than once.

    A regular file is opened again for every pass; stdin (``-``), a FIFO or ``/dev/stdin`` is
    copied to a temporary file first (in memory up to 8 MiB), so that memory stays flat.
    """

    def __init__(self, path: str) -> None:
        self.path = path
        self.name = _display(path)
        self.sha256 = ""
        self._spool: IO[bytes] | None = None
        if path == "-":
            self._spool = self._copy(sys.stdin.buffer)
            weakref.finalize(self, self._spool.close)
            return
        p = Path(path)
        if not p.exists():
            raise TableError(f"{path}: no such file")
        if p.is_dir():
            raise TableError(f"{path}: is a folder, not a table")
        try:
            st = p.stat()
            note_input(st)  # an output must never replace it
            if not stat.S_ISREG(st.st_mode):
                with p.open("rb") as f:
                    self._spool = self._copy(f)
                weakref.finalize(self, self._spool.close)
        except OSError as err:
            raise TableError(f"{path}: cannot read ({err.strerror})") from err

    @staticmethod
    def _copy(stream: IO[bytes]) -> IO[bytes]:
        spool: IO[bytes] = tempfile.SpooledTemporaryFile(max_size=8 << 20)  # noqa: SIM115
        try:
            shutil.copyfileobj(stream, spool, _READ_BYTES)
        except BaseException:
            spool.close()
            raise
        return spool

    def blocks(self) -> Iterator[bytes]:
        """Yield the file's bytes in blocks; set :attr:`sha256` at the end.

        Raises
        ------
        TableError
            The file cannot be read, or it changed since an earlier pass read it.
        """
        h = hashlib.sha256()
        try:
            if self._spool is not None:
                self._spool.seek(0)
                f: IO[bytes] = self._spool
                while block := f.read(_READ_BYTES):
                    h.update(block)
                    yield block
            else:
                with open(self.path, "rb") as f:
                    while block := f.read(_READ_BYTES):
                        h.update(block)
                        yield block
        except OSError as err:
            raise TableError(f"{self.name}: cannot read ({err.strerror})") from err
        digest = h.hexdigest()
        if self.sha256 and digest != self.sha256:
            raise TableError(f"{self.name}: the file changed while it was read; run again")
        self.sha256 = digest

    def lines(self) -> Iterator[tuple[int, str]]:
        """Yield ``(line number, text)`` of every line that is neither blank nor a ``#`` comment.

        Lines are those of :meth:`str.splitlines` on the UTF-8 text (a leading BOM dropped),
        read a block at a time.
        """
        name = self.name
        carry, pending, base, lineno, first = "", b"", 0, 0, True
        blocks = self.blocks()
        while True:
            block = next(blocks, b"")
            buf = pending + block
            if first:
                if block and len(buf) < len(_BOM) and _BOM.startswith(buf):
                    pending = buf
                    continue
                if buf.startswith(_BOM):
                    buf = buf[len(_BOM) :]
                first = False
            try:
                text, pending = buf.decode("utf-8"), b""
            except UnicodeDecodeError as err:
                if block and err.end == len(buf) and err.reason == "unexpected end of data":
                    text, pending = buf[: err.start].decode("utf-8"), buf[err.start :]
                else:
                    raise TableError(f"{name}: not UTF-8 text (byte {base + err.start})") from None
            base += len(buf) - len(pending)
            parts = (carry + text).splitlines(keepends=True)
            carry = ""
            if block and parts and (parts[-1][-1] not in _BREAKS or parts[-1][-1] == "\r"):
                carry = parts.pop()
                if len(carry) > _MAX_LINE_CHARS:
                    raise TableError(
                        f"{name}:{lineno + len(parts) + 1}: a line longer than "
                        f"{_MAX_LINE_CHARS} characters"
                    )
            for raw in parts:
                lineno += 1
                ln = raw[:-2] if raw.endswith("\r\n") else raw[:-1] if raw[-1] in _BREAKS else raw
                if ln.strip() and not ln.lstrip().startswith("#"):
                    yield lineno, ln
            if not block:
                return


def _csv_rows(
    name: str, numbered: Iterator[tuple[int, str]], delim: str
) -> Iterator[tuple[int, list[str]]]:
    """Yield the fields of each numbered line, one row per line.

    A quoted field may not span lines (the lines were numbered and filtered one by one); fields
    stay within :mod:`csv`'s limit.
    """
    started: list[int] = []  # the numbers of the lines the current row was read from

    def feed() -> Iterator[str]:
        for lineno, ln in numbered:
            started.append(lineno)
            yield ln

    reader = csv.reader(feed(), delimiter=delim)
    last = 0
    try:
        for row in reader:
            if len(started) != 1:
                raise TableError(
                    f"{name}:{started[0]}: a quoted field spans lines; put each row on one line"
                )
            last = started.pop()
            yield last, row
    except csv.Error as err:
        lineno = started[0] if started else last
        raise TableError(f"{name}:{lineno}: cannot read the row ({err})") from err


def _format_of(path: str, fmt: str) -> str:
    if fmt != "auto":
        return fmt
    low = path.lower()
    if low.endswith((".jsonl", ".ndjson", ".json")):
        return "jsonl"
    if low.endswith(".tsv"):
        return "tsv"
    return "csv"


def _json_rows(
    name: str, numbered: Iterator[tuple[int, str]]
) -> Iterator[tuple[int, dict[str, Any]]]:
    """Yield the object of each numbered JSON line."""
    for lineno, ln in numbered:
        try:
            obj = json.loads(ln)
        except json.JSONDecodeError as err:
            raise TableError(f"{name}:{lineno}: not valid JSON ({err.msg})") from err
        except RecursionError as err:
            raise TableError(f"{name}:{lineno}: JSON nested too deeply to read") from err
        except ValueError as err:  # an integer of more than 4300 digits
            raise TableError(
                f"{name}:{lineno}: not a usable JSON row (a number of more than "
                f"{sys.get_int_max_str_digits()} digits)"
                if "digits" in str(err)
                else f"{name}:{lineno}: not a usable JSON row ({err})"
            ) from err
        if not isinstance(obj, dict):
            raise TableError(f"{name}:{lineno}: a JSON-lines row must be an object")
        yield lineno, obj


class _Reader:
    """One table read as chunks of rows (:class:`_Table` each), as often as needed.

    The columns are the same in every chunk: a CSV/TSV header, or the keys of all JSON lines in
    order of first appearance (one pass over the file finds them).
    """

    def __init__(self, path: str, role: str, mapping: Mapping[str, str], table_format: str) -> None:
        self.source = _Source(path)
        self.name = self.source.name
        self.role = role
        self.mapping = mapping
        self.fmt = _format_of(path, table_format)
        self.header_line = 0
        self.columns: list[str] = []
        self.rows = 0
        if self.fmt == "jsonl":
            keys: dict[str, None] = {}
            for lineno, obj in _json_rows(self.name, self._numbered()):
                if not self.header_line:
                    self.header_line = lineno
                keys.update(dict.fromkeys(str(k) for k in obj))
                self.rows += 1
            self.columns = list(keys)
            if not self.rows:
                raise TableError(f"{self.name}: the table has a header but no rows")

    def _numbered(self) -> Iterator[tuple[int, str]]:
        lines = self.source.lines()
        first = next(lines, None)
        if first is None:
            raise TableError(f"{self.name}: empty table (no header row)")
        return itertools.chain([first], lines)

    def _table(self, lines: list[int], cells: dict[str, list[Any]]) -> _Table:
        return _Table(
            self.name, self.role, self.header_line, lines, cells, self.source.sha256, self.mapping
        )

    def chunks(self, size: int = 0) -> Generator[_Table, None, None]:
        """Yield the rows ``size`` (default :data:`_CHUNK_ROWS`) at a time (the last chunk shorter)."""
        size = size or _CHUNK_ROWS
        numbered = self._numbered()
        lines: list[int] = []
        if self.fmt == "jsonl":
            objs: list[dict[str, Any]] = []
            for lineno, obj in _json_rows(self.name, numbered):
                objs.append(obj)
                lines.append(lineno)
                if len(lines) == size:
                    yield self._table(lines, {k: [o.get(k) for o in objs] for k in self.columns})
                    objs, lines = [], []
            if lines:
                yield self._table(lines, {k: [o.get(k) for o in objs] for k in self.columns})
            return
        rows = _csv_rows(self.name, numbered, "\t" if self.fmt == "tsv" else ",")
        head = next(rows, None)
        assert head is not None  # _numbered has a first line
        self.header_line = head[0]
        header = [h.strip() for h in head[1]]
        if len(set(header)) != len(header):
            dup = next(h for h in header if header.count(h) > 1)
            raise TableError(
                f"{self.name}:{self.header_line}: column '{dup}' appears twice in the header"
            )
        self.columns = header
        count = 0
        cols: list[list[Any]] = [[] for _ in header]
        for lineno, row in rows:
            if len(row) != len(header):
                raise TableError(
                    f"{self.name}:{lineno}: {len(row)} fields, the header has {len(header)}"
                )
            for j, v in enumerate(row):
                cols[j].append(v)
            lines.append(lineno)
            count += 1
            if len(lines) == size:
                yield self._table(lines, dict(zip(header, cols, strict=True)))
                cols, lines = [[] for _ in header], []
        self.rows = count
        if not count:
            raise TableError(f"{self.name}: the table has a header but no rows")
        if lines:
            yield self._table(lines, dict(zip(header, cols, strict=True)))


def read_table(
    path: str, role: str, *, mapping: Mapping[str, str] = {}, table_format: TableFormat = "auto"
) -> _Table:
    """Read a whole CSV / TSV / JSON-lines table (the small ones: deployment, truth).

    Blank lines and lines starting with ``#`` are skipped;
    CSV fields must not hold line breaks (so that line numbers are those of the file).
    """
    reader = _Reader(path, role, mapping, table_format)
    parts = list(reader.chunks())
    table = _join(parts)
    table.sha256 = reader.source.sha256
    return table


def _join(parts: Sequence[_Table]) -> _Table:
    """Return the rows of consecutive chunks of one table as one table."""
    if len(parts) == 1:
        return parts[0]
    first = parts[0]
    cells = {k: [v for p in parts for v in p.cells[k]] for k in first.cells}
    lines = [ln for p in parts for ln in p.lines]
    return _Table(
        first.name, first.role, first.header_line, lines, cells, first.sha256, first.mapping
    )


def _rows(t: _Table, lo: int, hi: int | None = None) -> _Table:
    """Return rows ``lo:hi`` of a table."""
    cells = {k: v[lo:hi] for k, v in t.cells.items()}
    return _Table(t.name, t.role, t.header_line, t.lines[lo:hi], cells, t.sha256, t.mapping)


#: Largest decimal exponent a cell may have: beyond float64's range (1e308), so no valid value is
#: refused, and small enough that no conversion builds a huge integer (``1e99999999``).
_MAX_EXPONENT = 400


class _OutOfRange(ValueError):
    """A cell is a number, but too large in magnitude for any column."""


def _to_decimal(v: Any) -> Decimal | None:
    """Return a cell as a Decimal, None when missing.

    Raises
    ------
    ValueError
        The cell is not a number (ASCII digits only: Unicode digits such as ``١٢٣`` are not
        numbers; nor is a digit group separator, ``1_000``, which Python's ``int``, ``float``
        and ``Decimal`` would accept).
    _OutOfRange
        Its exponent exceeds :data:`_MAX_EXPONENT`.
    """
    if v is None:
        return None
    if isinstance(v, bool):
        raise ValueError("a boolean")
    if isinstance(v, int):
        d = Decimal(v)
    elif isinstance(v, float):
        if math.isnan(v):
            return None
        d = Decimal(repr(v))
    else:
        s = str(v).strip()
        if s.lower() in _MISSING_TEXT:
            return None
        if not s.isascii() or "_" in s:
            raise ValueError(f"{s!r}")
        try:
            d = Decimal(s)
        except InvalidOperation as err:
            raise ValueError(f"{s!r}") from err
        if d.is_nan():
            return None
    if d.is_finite() and d != 0 and abs(d.adjusted()) > _MAX_EXPONENT:
        raise _OutOfRange(f"{d:.3E}")
    return d


#: Cells that convert the same with :func:`float` as through :class:`~decimal.Decimal` and
#: :func:`_to_decimal`'s checks (ASCII digits, at most 40 of them before and after the point,
#: a decimal exponent of at most two digits: far inside float64 and the exponent bound), or
#: empty; an integer of at most 18 digits; a time in ns of at most 19 digits.
_SIMPLE_FLOAT = re.compile(
    r"(?:(?:[+-]?(?:\d{1,40}(?:\.\d{0,40})?|\.\d{1,40})(?:[eE][+-]?\d{1,2})?)?\n)*", re.ASCII
)
_SIMPLE_INT = re.compile(r"(?:[+-]?\d{1,18}\n|\n)*", re.ASCII)
_SIMPLE_NS = re.compile(r"(?:\d{1,19}\n)*", re.ASCII)


def _simple(vals: list[Any], pattern: re.Pattern[str]) -> bool:
    """Return True when every cell is a string of ``pattern``'s simple form (one regex pass)."""
    if not all(type(v) is str for v in vals):
        return False
    return pattern.fullmatch("\n".join(vals) + "\n") is not None


def _floats(t: _Table, canon: str, *, required_values: bool = False) -> FloatArray:
    """Return a numeric column as float64 (NaN where missing)."""
    raw = t.raw(canon)
    if _simple(raw, _SIMPLE_FLOAT):  # the same values as the loop below, at C speed
        fast = np.array([float(v) if v else math.nan for v in raw], dtype=np.float64)
        if not (required_values and np.isnan(fast).any()):
            return fast
    out = np.full(len(t), np.nan)
    for i, v in enumerate(t.raw(canon)):
        if isinstance(v, float) and math.isfinite(v):
            out[i] = v
            continue
        try:
            d = _to_decimal(v)
        except _OutOfRange:
            raise t.error(i, canon, f"{_shown(v)} is out of range") from None
        except ValueError:
            raise t.error(i, canon, f"cannot read {_shown(v)} as a number") from None
        if d is None:
            if required_values:
                raise t.error(i, canon, "a value is required")
            continue
        if not d.is_finite():
            raise t.error(i, canon, f"must be finite, got {_shown(v)}")
        x = float(d)
        if not math.isfinite(x):
            raise t.error(i, canon, f"{_shown(v)} is out of range (beyond 1.8e308)")
        out[i] = x
    return out


def _ints(t: _Table, canon: str, *, lo: int, hi: int, required_values: bool = False) -> IntArray:
    """Return an integer column (-1 where missing), each value checked against ``lo..hi``."""
    raw = t.raw(canon)
    if _simple(raw, _SIMPLE_INT):  # errors are left to the loop below, which names them
        have = np.array([bool(v) for v in raw], dtype=bool)
        vals = np.array([int(v) if v else lo for v in raw], dtype=np.int64)
        if (have.all() or not required_values) and ((vals >= lo) & (vals <= hi)).all():
            return np.where(have, vals, -1)
    out = np.full(len(t), -1, dtype=np.int64)
    for i, v in enumerate(t.raw(canon)):
        try:
            d = _to_decimal(v)
        except _OutOfRange:
            raise t.error(i, canon, f"must be in {lo}..{hi}, got {_shown(v)}") from None
        except ValueError:
            raise t.error(i, canon, f"cannot read {_shown(v)} as an integer") from None
        if d is None:
            if required_values:
                raise t.error(i, canon, "a value is required")
            continue
        if not d.is_finite() or d != d.to_integral_value():
            raise t.error(i, canon, f"must be an integer, got {_shown(v)}")
        x = int(d)
        if not lo <= x <= hi:
            raise t.error(i, canon, f"must be in {lo}..{hi}, got {_shown(v)}")
        out[i] = x
    return out


def _times_ns(t: _Table) -> tuple[IntArray, str]:
    """Row times as int64 ns from ``t_ns`` (integer) or ``t_s`` (decimal seconds, exact)."""
    canon = "t_ns" if t.has("t_ns") else "t_s" if t.has("t_s") else ""
    if not canon:
        raise t.missing("t_ns", " (or t_s)")
    scale = Decimal(1) if canon == "t_ns" else _NS
    out = np.empty(len(t), dtype=np.int64)
    raw = t.raw(canon)
    ints = [int(v) for v in raw] if canon == "t_ns" and _simple(raw, _SIMPLE_NS) else None
    if ints and max(ints) < 2**63:  # the same values as the loop below
        out[:] = ints
        raw = []
    for i, v in enumerate(raw):
        try:
            d = _to_decimal(v)
        except _OutOfRange:
            raise t.error(i, canon, f"must be in 0..2^63-1 ns, got {_shown(v)}") from None
        except ValueError:
            raise t.error(i, canon, f"cannot read {_shown(v)} as a time") from None
        if d is None:
            raise t.error(i, canon, "a time is required")
        if not d.is_finite():
            raise t.error(i, canon, f"must be finite, got {_shown(v)}")
        if d != 0 and d.adjusted() > 20:  # beyond 2^63 ns whatever the unit; keeps quantize exact
            raise t.error(i, canon, f"must be in 0..2^63-1 ns, got {_shown(v)}")
        ns = (d * scale).quantize(Decimal(1), rounding=ROUND_HALF_EVEN)
        if canon == "t_ns" and ns != d:
            raise t.error(i, canon, f"must be an integer number of ns, got {_shown(v)}")
        if not 0 <= ns < 2**63:
            raise t.error(i, canon, f"must be in 0..2^63-1 ns, got {_shown(v)}")
        out[i] = int(ns)
    back = np.flatnonzero(np.diff(out) < 0)
    if back.size:
        i = int(back[0]) + 1
        raise t.error(
            i,
            canon,
            f"time {str(t.raw(canon)[i]).strip()} is before the previous row's "
            f"{str(t.raw(canon)[i - 1]).strip()} (rows must be in time order)",
        )
    return out, canon


def _shown(v: Any) -> str:
    s = (
        repr(v)
        if isinstance(v, str)
        else json.dumps(v)
        if v is None or isinstance(v, bool)
        else str(v)
    )
    return s if len(s) <= 40 else s[:37] + "..."


def _frame_of(t: _Table, frame: str) -> str:
    has_geo = all(t.has(c) for c in GEO_COLUMNS)
    has_enu = all(t.has(c) for c in ENU_COLUMNS)
    if frame == "wgs84":
        for c in GEO_COLUMNS:
            if not t.has(c):
                raise t.missing(c, " (frame wgs84)")
        return "wgs84"
    if frame == "enu":
        for c in ENU_COLUMNS:
            if not t.has(c):
                raise t.missing(c, " (frame enu)")
        return "enu"
    if has_geo and has_enu:
        raise ConfigError(
            f"{t.name}: has both lat_deg/lon_deg/h_m and e_m/n_m/u_m; choose with --frame "
            "wgs84 or --frame enu"
        )
    if has_geo:
        return "wgs84"
    if has_enu:
        return "enu"
    part = [c for c in GEO_COLUMNS if t.has(c)] or [c for c in ENU_COLUMNS if t.has(c)]
    want = GEO_COLUMNS if part and part[0] in GEO_COLUMNS else ENU_COLUMNS
    missing = next(c for c in want if not t.has(c))
    raise t.missing(missing, " (positions need lat_deg, lon_deg, h_m or e_m, n_m, u_m)")


def _positions(t: _Table, frame: str) -> FloatArray:
    cols = GEO_COLUMNS if frame == "wgs84" else ENU_COLUMNS
    p = np.stack([_floats(t, c, required_values=True) for c in cols], axis=1)
    if frame == "wgs84":
        bad = np.flatnonzero(np.abs(p[:, 0]) > 90)
        if bad.size:
            raise t.error(int(bad[0]), "lat_deg", f"must be in [-90, 90], got {p[bad[0], 0]}")
        bad = np.flatnonzero(np.abs(p[:, 1]) > 180)
        if bad.size:
            raise t.error(int(bad[0]), "lon_deg", f"must be in [-180, 180], got {p[bad[0], 1]}")
    return p


def _constant(t: _Table, canon: str, values: FloatArray) -> float | None:
    """Return the one value a per-gNB column must hold in every row (None when absent / all missing)."""
    if not t.has(canon):
        return None
    ok = np.isfinite(values)
    if not ok.any():
        return None
    first = int(np.flatnonzero(ok)[0])
    diff = np.flatnonzero(ok & (values != values[first]))
    if diff.size:
        raise t.error(
            int(diff[0]),
            canon,
            f"must be the same for every gNB ({values[first]:g} in line {t.lines[first]}), "
            f"got {values[diff[0]]:g}",
        )
    if (~ok).any():
        raise t.error(int(np.flatnonzero(~ok)[0]), canon, "a value is required")
    return float(values[first])


# --------------------------------------------------------------------------------------------
# Deployment
# --------------------------------------------------------------------------------------------
def _read_deployment(t: _Table, opts: ImportOptions) -> Deployment:
    if not t.has("dl_prs_id"):
        raise t.missing("dl_prs_id")
    ids = _ints(t, "dl_prs_id", lo=0, hi=255, required_values=True)
    seen: dict[int, int] = {}
    for i, g in enumerate(ids.tolist()):
        if g in seen:
            raise t.error(i, "dl_prs_id", f"gNB {g} is listed twice (also line {seen[g]})")
        seen[g] = t.lines[i]
    frame = _frame_of(t, opts.frame)
    pos = _positions(t, frame)
    origin: Origin | None = opts.origin if isinstance(opts.origin, Origin) else None
    if frame == "wgs84":
        if origin is None:
            if opts.origin == "first":
                origin = Origin(float(pos[0, 0]), float(pos[0, 1]), float(pos[0, 2]))
            else:
                if np.ptp(pos[:, 1]) > 180:
                    raise ConfigError(
                        f"{t.name}: the gNBs straddle the antimeridian; give --origin LAT,LON,H"
                    )
                m = pos.mean(axis=0)
                origin = Origin(float(m[0]), float(m[1]), float(m[2]))
        e, n, u = geodetic_to_enu(pos[:, 0], pos[:, 1], pos[:, 2], origin)
        enu = np.stack([e, n, u], axis=1)
    else:
        enu = pos

    def opt_float(canon: str) -> FloatArray | None:
        return _floats(t, canon) if t.has(canon) else None

    defaults = PrsConfig()
    prs_kw: dict[str, Any] = {}
    for canon, key in (
        ("scs_hz", "subcarrier_spacing_hz"),
        ("periodicity_s", "periodicity_s"),
        ("carrier_frequency_hz", "carrier_frequency_hz"),
    ):
        vals = opt_float(canon)
        val = _constant(t, canon, vals) if vals is not None else None
        if val is not None:
            if val <= 0:
                raise t.error(0, canon, f"must be > 0, got {val:g}")
            prs_kw[key] = val
    if t.has("num_prb"):
        nprb = _ints(t, "num_prb", lo=1, hi=275)
        val = _constant(t, "num_prb", nprb.astype(np.float64))
        if val is not None:
            prs_kw["num_prb"] = int(val)
    if "subcarrier_spacing_hz" in prs_kw and prs_kw["subcarrier_spacing_hz"] not in (
        15e3,
        30e3,
        60e3,
        120e3,
    ):
        raise t.error(0, "scs_hz", "must be one of 15000, 30000, 60000, 120000 Hz (TS 38.211 §4.2)")
    prs = PrsConfig(**{**asdict(defaults), **prs_kw})
    rtd = opt_float("rtd_offset_s")
    rtdq = opt_float("rtd_quality_s")
    if rtd is not None and not np.isfinite(rtd).any():
        rtd = None
    if rtd is not None and rtdq is None:
        rtdq = np.zeros(len(t))
    pci = _ints(t, "pci", lo=0, hi=1007) if t.has("pci") else None
    tx = _constant(t, "tx_power_dbm", _floats(t, "tx_power_dbm")) if t.has("tx_power_dbm") else None
    nf = (
        _constant(t, "noise_floor_dbm", _floats(t, "noise_floor_dbm"))
        if t.has("noise_floor_dbm")
        else None
    )
    return Deployment(
        gnb_ids=ids,
        positions_m=np.asarray(enu, dtype=np.float64),
        prs=prs,
        rtd_offset_s=rtd,
        rtd_quality_s=rtdq if rtd is not None else None,
        pci=pci,
        tx_power_dbm=tx,
        noise_floor_dbm=nf,
        origin=origin,
        ranging=RangingModel(
            model=cast(Any, opts.ranging_model), processing_gain_db=opts.processing_gain_db
        ),
        receiver_side=cast(ReceiverSide, opts.receiver_side),  # validated by ImportOptions
    )


# --------------------------------------------------------------------------------------------
# Measurements -> instances -> windows
# --------------------------------------------------------------------------------------------
@dataclass
class ImportStats:
    """What the import did with the tables (all counts)."""

    rows: int = 0
    instances: int = 0
    gnbs: int = 0
    windows: int = 0
    period_s: float = math.nan
    period_source: str = ""
    time_gaps: int = 0
    reference_changes: int = 0
    runs: int = 0
    instances_unused: int = 0
    measurements_missing: int = 0
    measurements_expected: int = 0
    truth_rows: int = 0
    windows_with_truth: int = 0
    windows_without_truth: int = 0
    kind: str = ""
    deployment_frame: str = ""
    truth_frame: str = ""

    def describe(self) -> str:
        """Return the one-line summary of the import (the command's note on stderr)."""
        parts = [
            f"{self.rows} rows -> {self.instances} instances -> {self.windows} windows "
            f"({self.kind}, {self.gnbs} gNBs, period {self.period_s * 1e3:.6g} ms from "
            f"{self.period_source})"
        ]
        if self.time_gaps or self.reference_changes:
            parts.append(
                f"{self.runs} runs ({self.time_gaps} time gaps, "
                f"{self.reference_changes} reference changes)"
            )
        if self.instances_unused:
            parts.append(f"{self.instances_unused} instances in no window")
        if self.measurements_missing:
            parts.append(
                f"{self.measurements_missing} of {self.measurements_expected} measurements "
                "missing (invalid)"
            )
        if self.truth_rows:
            parts.append(
                f"truth for {self.windows_with_truth} windows"
                + (f", none for {self.windows_without_truth}" if self.windows_without_truth else "")
            )
        return "; ".join(parts)


def _kind_and_value(
    t: _Table, opts: ImportOptions, first: tuple[int, str] | None = None
) -> tuple[str, str]:
    """Return the measurement kind and the canonical name of the value column.

    ``first`` is the line and kind of the table's first row when ``t`` is a later chunk of it.
    """
    kind = opts.kind
    if kind is None and t.has("kind"):
        vals = [str(v).strip().lower() if v is not None else "" for v in t.raw("kind")]
        line0, kind0 = first if first is not None else (t.lines[0], vals[0])
        for i, v in enumerate(vals):
            if v not in ("toa", "rstd", "pair"):
                raise t.error(
                    i, "kind", f"must be toa, rstd or pair, got {_shown(t.raw('kind')[i])}"
                )
            if v != kind0:
                raise t.error(i, "kind", f"one table holds one kind; line {line0} is {kind0}")
        kind = kind0
    if kind is None and any(t.has(c) for c in ("dl_prs_id_a", "dl_prs_id_b", "tdoa_s", "tdoa_m")):
        kind = "pair"
    if kind == "pair":
        for own in ("tdoa_s", "tdoa_m", "value_s"):
            if t.has(own):
                return kind, own
        raise t.missing("tdoa_s", " (or tdoa_m: a pair's difference)")
    if kind is None:
        has_toa, has_rstd = t.has("toa_s"), t.has("rstd_s")
        if has_toa and has_rstd:
            raise ConfigError(f"{t.name}: has both toa_s and rstd_s; choose one with --kind")
        if not (has_toa or has_rstd):
            if t.has("value_s"):
                raise ConfigError(f"{t.name}: value_s needs the kind: give --kind toa|rstd")
            raise t.missing("toa_s", " (or rstd_s)")
        kind = "toa" if has_toa else "rstd"
    own = f"{kind}_s"
    if t.has(own):
        return kind, own
    if t.has("value_s"):
        return kind, "value_s"
    raise t.missing(own)


@dataclass
class _Instances:
    """Consecutive instances of the measurement table (its distinct times) of ``N`` columns.

    ``[M]`` per instance, ``[M, N]`` grids (missing: NaN / -1 / False); the columns are the
    deployment's gNBs, or for pair tables the anchor pairs. Without grids (a counting pass)
    ``value_s``, ``valid`` and ``quality`` are empty and ``count`` holds the number of valid
    measurements of each instance.
    """

    kind: MeasurementKind
    t_ns: IntArray
    ref_col: IntArray  # deployment column of the reference gNB (0 when the table has none)
    sfn: IntArray  # -1 unknown
    slot: IntArray
    value_s: FloatArray
    valid: BoolArray
    #: the optional quality grids the table has, by WindowBatch attribute (snr_db, rsrp_dbm,
    #: tq_value, tq_resolution_m)
    quality: dict[str, NDArray[Any]]
    count: IntArray

    def __len__(self) -> int:
        return int(self.t_ns.size)

    def part(self, lo: int, hi: int | None = None) -> _Instances:
        """Return instances ``lo:hi``."""
        s = slice(lo, hi)
        return _Instances(
            self.kind,
            self.t_ns[s],
            self.ref_col[s],
            self.sfn[s],
            self.slot[s],
            self.value_s[s],
            self.valid[s],
            {k: v[s] for k, v in self.quality.items()},
            self.count[s],
        )

    def then(self, other: _Instances) -> _Instances:
        """Return these instances followed by ``other``."""

        def cat(a: NDArray[Any], b: NDArray[Any]) -> NDArray[Any]:
            return np.concatenate([a, b])

        return _Instances(
            self.kind,
            cat(self.t_ns, other.t_ns),
            cat(self.ref_col, other.ref_col),
            cat(self.sfn, other.sfn),
            cat(self.slot, other.slot),
            cat(self.value_s, other.value_s),
            cat(self.valid, other.valid),
            {k: cat(v, other.quality[k]) for k, v in self.quality.items()},
            cat(self.count, other.count),
        )


def _no_grid(m: int) -> tuple[FloatArray, BoolArray]:
    return np.empty((m, 0)), np.empty((m, 0), dtype=bool)


def _instances(
    t: _Table,
    dep: Deployment,
    opts: ImportOptions,
    dep_name: str,
    first_kind: tuple[int, str] | None,
    *,
    grids: bool,
) -> tuple[_Instances, IntArray]:
    """Rows of whole instances -> per-instance arrays, and the first row of each instance.

    Without ``grids`` only what the rows' values and the instances' structure need is checked
    and counted (the quality fields are checked when the grids are made).
    """
    kind, vcol = _kind_and_value(t, opts, first_kind)
    t_ns, _ = _times_ns(t)
    if not t.has("dl_prs_id"):
        raise t.missing("dl_prs_id")
    gid = _ints(t, "dl_prs_id", lo=0, hi=255, required_values=True)
    col_of = np.full(256, -1, dtype=np.int64)
    col_of[dep.gnb_ids] = np.arange(dep.n_gnbs)
    cols = col_of[gid]
    bad = np.flatnonzero(cols < 0)
    if bad.size:
        raise t.error(
            int(bad[0]), "dl_prs_id", f"gNB {gid[bad[0]]} is not in the deployment table {dep_name}"
        )
    if t.has("ref_dl_prs_id"):
        ref = _ints(t, "ref_dl_prs_id", lo=0, hi=255, required_values=(kind == "rstd"))
        rbad = np.flatnonzero((ref >= 0) & (col_of[np.maximum(ref, 0)] < 0))
        if rbad.size:
            raise t.error(
                int(rbad[0]),
                "ref_dl_prs_id",
                f"gNB {ref[rbad[0]]} is not in the deployment table {dep_name}",
            )
    elif kind == "rstd":
        raise t.missing("ref_dl_prs_id", " (RSTD needs the reference gNB)")
    else:
        ref = np.full(len(t), -1, dtype=np.int64)
    value = _floats(t, vcol)
    new = np.ones(len(t), dtype=bool)
    new[1:] = np.diff(t_ns) != 0
    inst = np.cumsum(new) - 1
    first = np.flatnonzero(new)
    m, n = first.size, dep.n_gnbs
    # one row per instance and gNB
    key = inst * n + cols
    order = np.argsort(key, kind="stable")
    dup = np.flatnonzero(np.diff(key[order]) == 0)
    if dup.size:
        i = int(order[dup[0] + 1])
        raise t.error(
            i,
            "dl_prs_id",
            f"gNB {gid[i]} appears twice at time {t_ns[i]} ns (also line "
            f"{t.lines[int(order[dup[0]])]})",
        )
    # one reference per instance
    ref_inst = ref[first]
    rdiff = np.flatnonzero(ref != ref_inst[inst])
    if rdiff.size:
        i = int(rdiff[0])
        raise t.error(
            i,
            "ref_dl_prs_id",
            f"reference gNB {ref[i]} differs from {ref_inst[inst[i]]} of the same instance "
            f"(line {t.lines[int(first[inst[i]])]})",
        )
    # an RSTD row of the reference itself carries its quality fields, not a measurement
    is_ref_row = (ref >= 0) & (gid == ref) & (kind == "rstd")
    if kind == "rstd":
        nz = np.flatnonzero(is_ref_row & np.isfinite(value) & (value != 0))
        if nz.size:
            raise t.error(int(nz[0]), vcol, "the reference gNB's own RSTD must be 0 or empty")

    def grid(vals: NDArray[Any], fill: Any) -> NDArray[Any]:
        g = np.full((m, n), fill, dtype=vals.dtype)
        g[inst, cols] = vals
        return g

    present = ~is_ref_row & np.isfinite(value)
    count = np.bincount(inst, weights=present, minlength=m).astype(np.int64)
    ref_col = np.where(ref_inst >= 0, col_of[np.maximum(ref_inst, 0)], 0).astype(np.int64)
    quality = _quality_grids(t, grid if grids else _Flags(m, inst))
    sfn = _ints(t, "sfn", lo=0, hi=1023) if t.has("sfn") else np.full(len(t), -1, np.int64)
    slot = _ints(t, "slot", lo=0, hi=79) if t.has("slot") else np.full(len(t), -1, np.int64)
    if not grids:
        vg, okg = _no_grid(m)
        out = _Instances(
            cast(MeasurementKind, kind),
            t_ns[first],
            ref_col,
            sfn[first],
            slot[first],
            vg,
            okg,
            quality,
            count,
        )
        return out, first
    out = _Instances(
        kind=cast(MeasurementKind, kind),
        t_ns=t_ns[first],
        ref_col=ref_col,
        sfn=sfn[first],
        slot=slot[first],
        value_s=grid(np.where(present, value, np.nan), np.nan),
        valid=grid(present, False),
        quality=quality,
        count=count,
    )
    return out, first


def _quality_grids(t: _Table, grid: Any) -> dict[str, NDArray[Any]]:
    """Return the optional quality columns of a measurement table as instance grids.

    ``grid`` places one value per row.
    """
    quality: dict[str, NDArray[Any]] = {}

    def put(name: str, vals: NDArray[Any], fill: Any) -> None:
        quality[name] = grid(vals, fill)

    if t.has("snr_db"):
        put("snr_db", _floats(t, "snr_db"), np.nan)
    if t.has("rsrp_dbm"):
        put("rsrp_dbm", _floats(t, "rsrp_dbm"), np.nan)
    if t.has("tq_value"):
        tqv = _ints(t, "tq_value", lo=0, hi=TQ_MAX_VALUE)
        if t.has("tq_resolution_m"):
            tqr = _floats(t, "tq_resolution_m")
            okr = ~np.isfinite(tqr) | np.isin(tqr, RESOLUTIONS_M)
            if not okr.all():
                i = int(np.flatnonzero(~okr)[0])
                raise t.error(
                    i, "tq_resolution_m", f"must be one of 0.1, 1, 10, 30 m, got {tqr[i]:g}"
                )
        else:
            tqr = np.full(len(t), np.nan)
        known = (tqv >= 0) & np.isfinite(tqr)
        put("tq_value", np.where(known, tqv, -1), -1)
        put("tq_resolution_m", np.where(known, tqr, np.nan), np.nan)
    return quality


@dataclass
class _PairRows:
    """The checked rows of a pair table: time, pair key ``256 A + B`` (A < B), the value."""

    t_ns: IntArray
    key: IntArray
    lo_id: IntArray
    hi_id: IntArray
    value: FloatArray


def _pair_rows(
    t: _Table,
    dep: Deployment,
    dep_t: _Table,
    opts: ImportOptions,
    first_kind: tuple[int, str] | None,
) -> _PairRows:
    """Check the rows of a pair table and return them with each pair stored once.

    Anchor A is the lower DL-PRS ID: a row ``(B, A, x)`` is the pair ``(A, B)`` with ``-x``.
    """
    _, vcol = _kind_and_value(t, opts, first_kind)
    t_ns, _ = _times_ns(t)
    for c in ("dl_prs_id_a", "dl_prs_id_b"):
        if not t.has(c):
            raise t.missing(c, " (a pair table names anchors A and B of every row)")
    ga = _ints(t, "dl_prs_id_a", lo=0, hi=255, required_values=True)
    gb = _ints(t, "dl_prs_id_b", lo=0, hi=255, required_values=True)
    col_of = np.full(256, -1, dtype=np.int64)
    col_of[dep.gnb_ids] = np.arange(dep.n_gnbs)
    for canon, g in (("dl_prs_id_a", ga), ("dl_prs_id_b", gb)):
        bad = np.flatnonzero(col_of[g] < 0)
        if bad.size:
            raise t.error(
                int(bad[0]),
                canon,
                f"anchor {g[bad[0]]} is not in the deployment table {dep_t.name}",
            )
    same = np.flatnonzero(ga == gb)
    if same.size:
        i = int(same[0])
        raise t.error(i, "dl_prs_id_b", f"anchor B is anchor A ({ga[i]}): a pair needs two anchors")
    value = _floats(t, vcol)
    if vcol == "tdoa_m":
        value = value / C_MPS
    if opts.pair_sign == "b-a":
        value = -value
    swap = ga > gb
    lo_id, hi_id = np.where(swap, gb, ga), np.where(swap, ga, gb)
    value = np.where(swap, -value, value)
    return _PairRows(t_ns, lo_id * 256 + hi_id, lo_id, hi_id, value)


@dataclass
class _PairState:
    """Where the grouping of pair rows into instances stands (carried from chunk to chunk)."""

    cur: int = -1
    start: int = 0
    #: pair key -> (time, line) of its row in the current instance
    rows_of: dict[int, tuple[int, int]] = field(default_factory=dict)


def _assign_pairs(
    t: _Table, rows: _PairRows, limit_ns: float, state: _PairState
) -> tuple[IntArray, int, _PairState]:
    """Give each row its instance (global numbering, ``state`` advanced).

    Rows less than ``limit_ns`` after the first row of an instance belong to it (one ranging
    round), unless their pair is in it already; the instance's time is its first row's. Also
    returns the first row of the last instance and the state before that row.
    """
    key = rows.key.tolist()
    times = rows.t_ns.tolist()
    inst = np.empty(len(t), dtype=np.int64)
    cur, start, rows_of = state.cur, state.start, state.rows_of
    last_row, before = 0, _PairState(cur, start, rows_of)
    for i, (ti, ki) in enumerate(zip(times, key, strict=True)):
        j = rows_of.get(ki)
        if j is not None and j[0] == ti:
            raise t.error(
                i,
                "dl_prs_id_b",
                f"pair ({rows.lo_id[i]}, {rows.hi_id[i]}) appears twice at time {ti} ns (also "
                f"line {j[1]})",
            )
        if cur < 0 or ti - start >= limit_ns or j is not None:
            last_row, before = i, _PairState(cur, start, rows_of)
            cur, start, rows_of = cur + 1, ti, {}
        rows_of[ki] = (ti, t.lines[i])
        inst[i] = cur
    return inst, last_row, before


def _pair_blocks(
    reader: _Reader,
    dep: Deployment,
    dep_t: _Table,
    opts: ImportOptions,
    limit_ns: float,
    first_kind: tuple[int, str] | None,
    uniq: IntArray | None,
) -> Iterator[tuple[_Instances, IntArray]]:
    """Yield the pair table's instances a chunk at a time, with the pair keys of each chunk.

    The rows of the last instance of a chunk are read again with the next one (an instance
    holds at most 32640 pairs, fewer than a chunk's rows), so instances at chunk borders are
    those of the whole table. ``uniq`` (the sorted keys of all pairs, the columns) gives the
    grids; without it only the valid measurements are counted.
    """
    state = _PairState()
    carry: _Table | None = None
    for chunk, last in _with_last(reader.chunks()):
        t = chunk if carry is None else _join([carry, chunk])
        rows = _pair_rows(t, dep, dep_t, opts, first_kind)
        inst, last_row, before = _assign_pairs(t, rows, limit_ns, state)
        inst = inst - inst[0]
        done = int(inst[-1]) + 1 if last else int(inst[last_row])
        keys = rows.key if last else rows.key[:last_row]
        if last:
            carry = None
        else:
            carry, state = _rows(t, last_row), before
        first = np.flatnonzero(np.r_[True, np.diff(inst) != 0])
        m = first.size
        present = np.isfinite(rows.value)
        count = np.bincount(inst, weights=present, minlength=m).astype(np.int64)
        zeros = np.zeros(m, dtype=np.int64)
        grid: Any = (
            _Flags(m, inst)
            if uniq is None
            else _Grid(m, uniq.size, inst, np.searchsorted(uniq, rows.key))
        )
        quality = _quality_grids(t, grid)
        sfn = _ints(t, "sfn", lo=0, hi=1023) if t.has("sfn") else np.full(len(t), -1, np.int64)
        slot = _ints(t, "slot", lo=0, hi=79) if t.has("slot") else np.full(len(t), -1, np.int64)
        if uniq is None:
            vg, okg = _no_grid(m)
            out = _Instances(
                "pair", rows.t_ns[first], zeros, sfn[first], slot[first], vg, okg, quality, count
            )
        else:
            out = _Instances(
                kind="pair",
                t_ns=rows.t_ns[first],
                ref_col=zeros,
                sfn=sfn[first],
                slot=slot[first],
                value_s=grid(np.where(present, rows.value, np.nan), np.nan),
                valid=grid(present, False),
                quality=quality,
                count=count,
            )
        yield out.part(0, done), keys


class _Grid:
    """Places one value per row in an ``[M, N]`` grid (instance, column)."""

    def __init__(self, m: int, n: int, inst: IntArray, cols: IntArray) -> None:
        self.shape, self.inst, self.cols = (m, n), inst, cols

    def __call__(self, vals: NDArray[Any], fill: Any) -> NDArray[Any]:
        g = np.full(self.shape, fill, dtype=vals.dtype)
        g[self.inst, self.cols] = vals
        return g


class _Flags:
    """Like :class:`_Grid`, but returns per instance whether any row has a value (not ``fill``)."""

    def __init__(self, m: int, inst: IntArray) -> None:
        self.m, self.inst = m, inst

    def __call__(self, vals: NDArray[Any], fill: Any) -> BoolArray:
        has = np.isfinite(vals) if isinstance(fill, float) and math.isnan(fill) else vals != fill
        return np.asarray(np.bincount(self.inst, weights=has, minlength=self.m) > 0)


#: the message fields (``tdoa.MeasurementWindow``) of each optional quality grid
_FIELDS_OF: dict[str, tuple[str, ...]] = {
    "tq_value": ("timing_quality_value",),
    "tq_resolution_m": ("timing_quality_resolution_m",),
    "rsrp_dbm": ("prs_rsrp_dbm", "prs_rsrp_code"),
    "snr_db": ("snr_db",),
}


class _MedianCounter:
    """The exact median of many int64 values, kept as distinct values with their counts.

    The result is NumPy's :func:`numpy.median` of all the values (for an even count the mean of
    the two middle ones, computed as NumPy does), in memory that grows with the number of
    distinct values only.
    """

    def __init__(self) -> None:
        self._vals: list[IntArray] = []
        self._counts: list[IntArray] = []
        self.n = 0

    def add(self, values: IntArray) -> None:
        """Count ``values``."""
        if values.size:
            u, c = np.unique(values, return_counts=True)
            self._vals.append(u.astype(np.int64))
            self._counts.append(c.astype(np.int64))
            self.n += int(values.size)
            if len(self._vals) > 32:
                self._merge()

    def _merge(self) -> tuple[IntArray, IntArray]:
        if not self._vals:
            return np.empty(0, np.int64), np.empty(0, np.int64)
        u, inv = np.unique(np.concatenate(self._vals), return_inverse=True)
        c = np.zeros(u.size, dtype=np.int64)
        np.add.at(c, inv.reshape(-1), np.concatenate(self._counts))
        self._vals, self._counts = [u], [c]
        return u, c

    def median(self) -> float | None:
        """Return the median, None when nothing was counted."""
        if not self.n:
            return None
        u, c = self._merge()
        cum = np.cumsum(c)
        mid = [self.n // 2] if self.n % 2 else [self.n // 2 - 1, self.n // 2]
        picks = u[np.searchsorted(cum, np.asarray(mid), side="right")]
        return float(np.median(picks))


def _pair_period(
    reader: _Reader,
    dep: Deployment,
    dep_t: _Table,
    opts: ImportOptions,
    first_kind: tuple[int, str] | None,
) -> tuple[float, str]:
    """Return the PRS period of a pair table (with where it came from), one pass if needed.

    Without ``--period-s`` or a ``periodicity_s`` column: the median interval between repeats
    of a pair (how often a ranging round comes back), or when no pair repeats the median step
    between distinct row times.
    """
    known = _period_s(dep_t, dep, opts, None, steps_known=False)
    if known is not None:
        return known
    steps, revisit = _MedianCounter(), _MedianCounter()
    last_of: dict[int, int] = {}  # pair key -> its last row's time
    carry: _Table | None = None  # the previous chunk's last row (its time order is checked)
    prev_t: int | None = None
    for chunk in reader.chunks():
        t = chunk if carry is None else _join([carry, chunk])
        rows = _pair_rows(t, dep, dep_t, opts, first_kind)
        skip = 0 if carry is None else 1
        tt, kk = rows.t_ns[skip:], rows.key[skip:]
        u = np.unique(tt)
        steps.add(np.diff(u))
        if prev_t is not None and u.size and u[0] != prev_t:
            steps.add(np.asarray([u[0] - prev_t], dtype=np.int64))
        if u.size:
            prev_t = int(u[-1])
        order = np.lexsort((tt, kk))
        ks, ts = kk[order], tt[order]
        head = np.r_[True, ks[1:] != ks[:-1]]
        d = np.diff(ts)[ks[1:] == ks[:-1]]
        gaps = [d]
        for i in np.flatnonzero(head).tolist():
            k0 = int(ks[i])
            if k0 in last_of:
                gaps.append(np.asarray([int(ts[i]) - last_of[k0]], dtype=np.int64))
        tail = np.r_[ks[1:] != ks[:-1], True]
        last_of.update(zip(ks[tail].tolist(), ts[tail].tolist(), strict=True))
        g = np.concatenate(gaps)
        revisit.add(g[g > 0])
        carry = _rows(t, len(t) - 1)
    median_step = steps.median()
    if median_step is None:
        return float(dep.prs.periodicity_s), "the default PRS period (one instance only)"
    r = revisit.median()
    if r is not None:
        # rows of one round measure different pairs: the round is how often a pair comes back
        return r * 1e-9, "the median interval between repeats of a pair"
    return median_step * 1e-9, "the median step between instances"


def _period_s(
    dep_t: _Table,
    dep: Deployment,
    opts: ImportOptions,
    median_step_ns: float | None,
    *,
    steps_known: bool = True,
) -> tuple[float, str] | None:
    """Return the PRS period in effect and where it came from.

    ``median_step_ns`` is the median step between instance times (None: one instance only).
    With ``steps_known`` False, returns None when the period needs that median.
    """
    if opts.period_s is not None:
        return float(opts.period_s), "--period-s"
    if dep_t.has("periodicity_s") and np.isfinite(_floats(dep_t, "periodicity_s")).any():
        return float(dep.prs.periodicity_s), "the deployment's periodicity_s"
    if not steps_known:
        return None
    if median_step_ns is None:
        return float(dep.prs.periodicity_s), "the default PRS period (one instance only)"
    return median_step_ns * 1e-9, "the median step between instances"


def _window_starts(
    t_ns: IntArray, breaks: BoolArray, k: int, hop: int
) -> tuple[IntArray, IntArray]:
    """Start index of every window, and the run id of each instance.

    ``breaks[i]`` True: instance i starts a new run (i = 0 always). A window of ``k`` instances
    starts at every ``hop``-th instance of a run whose remaining length is at least ``k``.
    """
    m = t_ns.size
    run = np.cumsum(breaks) - 1
    run_start = np.flatnonzero(breaks)
    run_end = np.append(run_start[1:], m)  # exclusive
    i = np.arange(m)
    offset = i - run_start[run]
    ok = (offset % hop == 0) & (i + k <= run_end[run])
    return np.flatnonzero(ok).astype(np.int64), run.astype(np.int64)


def _read_truth(
    t: _Table, dep: Deployment, opts: ImportOptions, stats: ImportStats
) -> tuple[IntArray, FloatArray, FloatArray | None]:
    tt, canon = _times_ns(t)
    dup = np.flatnonzero(np.diff(tt) == 0)
    if dup.size:
        i = int(dup[0]) + 1
        raise t.error(i, canon, f"time {tt[i]} ns appears twice (also line {t.lines[i - 1]})")
    frame = _frame_of(t, opts.frame)
    stats.truth_frame = frame
    p = _positions(t, frame)
    if frame == "wgs84":
        if dep.origin is None:
            raise ConfigError(
                f"{t.name}: WGS-84 truth needs a WGS-84 origin, but the deployment is in ENU: "
                "give --origin LAT,LON,H"
            )
        e, n, u = geodetic_to_enu(p[:, 0], p[:, 1], p[:, 2], dep.origin)
        p = np.stack([e, n, u], axis=1)
    vel = None
    vcols = VELOCITY_COLUMNS
    if any(t.has(c) for c in vcols):
        for c in vcols:
            if not t.has(c):
                raise t.missing(c, " (velocity needs ve_mps, vn_mps, vu_mps)")
        vel = np.stack([_floats(t, c, required_values=True) for c in vcols], axis=1)
    stats.truth_rows = len(t)
    return tt, p, vel


@dataclass
class ImportResult:
    """The deployment, the windows (batches in time order) and what happened on the way."""

    deployment: Deployment
    batches: list[WindowBatch]
    stats: ImportStats
    options: ImportOptions
    inputs: dict[str, tuple[str, str]]  # role -> (name, sha256)

    def _options_record(self) -> dict[str, Any]:
        d = self.options.to_dict()
        if self.stats.kind == "pair":
            d["pair_sign"] = self.options.pair_sign
            d["pair_fraction"] = self.options.pair_fraction
        return d

    def metadata(self, command: str = "") -> dict[str, str]:
        """Return the ``tdoa.import`` provenance record (MCAP metadata)."""
        meta = {
            "tool": "tdoa import",
            "tdoa_version": __version__,
            "command": command,
            "options": json.dumps(self._options_record(), sort_keys=True),
            "stats": json.dumps(asdict(self.stats), sort_keys=True),
        }
        for role, (name, digest) in self.inputs.items():
            meta[f"{role}"] = name
            meta[f"{role}_sha256"] = digest
        return meta


def _with_last(items: Iterable[_Table]) -> Iterator[tuple[_Table, bool]]:
    """Yield each item with True for the last one."""
    it = iter(items)
    prev = next(it, None)
    while prev is not None:
        nxt = next(it, None)
        yield prev, nxt is None
        prev = nxt


def _toa_blocks(
    reader: _Reader,
    dep: Deployment,
    opts: ImportOptions,
    dep_name: str,
    first_kind: tuple[int, str] | None,
    *,
    grids: bool,
) -> Iterator[_Instances]:
    """Yield a TOA / RSTD table's instances a chunk at a time.

    The rows of a chunk's last instance are read again with the next chunk (an instance has at
    most 256 rows), so instances at chunk borders are those of the whole table.
    """
    carry: _Table | None = None
    for chunk, last in _with_last(reader.chunks()):
        t = chunk if carry is None else _join([carry, chunk])
        inst, first = _instances(t, dep, opts, dep_name, first_kind, grids=grids)
        if last:
            yield inst
        else:
            carry = _rows(t, int(first[-1]))
            yield inst.part(0, len(inst) - 1)


def _first_kind(reader: _Reader, opts: ImportOptions) -> tuple[tuple[int, str] | None, str]:
    """Return the line and kind of the first row (None without a ``kind`` column), and the kind."""
    chunks = reader.chunks(1)
    try:
        t = next(chunks)
    finally:
        chunks.close()
    kind = _kind_and_value(t, opts)[0]
    if opts.kind is None and t.has("kind"):
        return (t.lines[0], kind), kind
    return None, kind


def _concat(batches: Sequence[WindowBatch]) -> WindowBatch:
    """Return consecutive batches of windows as one."""
    if len(batches) == 1:
        return batches[0]
    kw: dict[str, Any] = {}
    for name in WindowBatch.__dataclass_fields__:
        vals = [getattr(b, name) for b in batches]
        kw[name] = np.concatenate(vals) if isinstance(vals[0], np.ndarray) else vals[0]
    return replace(batches[0], **kw)


class _Plan:
    """The measurement table scanned: the statistics, and the windows to make from it.

    :meth:`batches` reads the table once more and yields the windows a chunk at a time.
    """

    def __init__(
        self,
        measurements: str,
        deployment: str,
        truth: str | None,
        opts: ImportOptions,
    ) -> None:
        if [measurements, deployment, truth].count("-") > 1:
            raise ConfigError("stdin (-) can be given for one table only")
        self.opts = opts
        kw = {"mapping": opts.columns, "table_format": opts.table_format}
        dep_t = read_table(deployment, "deployment", **kw)  # type: ignore[arg-type]
        dep = _read_deployment(dep_t, opts)
        self.dep_t = dep_t
        stats = self.stats = ImportStats()
        stats.deployment_frame = _frame_of(dep_t, opts.frame)
        reader = self.reader = _Reader(
            measurements, "measurements", opts.columns, opts.table_format
        )
        self.first_kind, kind = _first_kind(reader, opts)
        stats.kind = kind
        self.pairs: tuple[tuple[int, int], ...] | None = None
        self.uniq: IntArray | None = None
        self.limit_ns = 0.0
        col_of = np.full(256, -1, dtype=np.int64)
        col_of[dep.gnb_ids] = np.arange(dep.n_gnbs)
        if kind == "pair":
            period_s, source = _pair_period(reader, dep, dep_t, opts, self.first_kind)
            self.limit_ns = opts.pair_fraction * period_s * 1e9
            keys: set[int] = set()
            parts = []
            for blk, blk_keys in _pair_blocks(
                reader, dep, dep_t, opts, self.limit_ns, self.first_kind, None
            ):
                parts.append(blk)
                keys.update(np.unique(blk_keys).tolist())
            self.uniq = np.array(sorted(keys), dtype=np.int64)
            self.pairs = tuple(
                (int(col_of[u // 256]), int(col_of[u % 256])) for u in self.uniq.tolist()
            )
            n = len(self.pairs)
        else:
            parts = list(_toa_blocks(reader, dep, opts, dep_t.name, self.first_kind, grids=False))
            n = dep.n_gnbs
        t_inst = np.concatenate([p.t_ns for p in parts])
        ref_col = np.concatenate([p.ref_col for p in parts])
        count = np.concatenate([p.count for p in parts])
        # per instance: whether it has a value of each optional message field
        flags = {"nr_sfn": np.concatenate([p.sfn for p in parts]) >= 0}
        flags["nr_slot"] = np.concatenate([p.slot for p in parts]) >= 0
        for name, fields in _FIELDS_OF.items():
            if name in parts[0].quality:
                f = np.concatenate([p.quality[name] for p in parts])
                flags.update(dict.fromkeys(fields, f))
        del parts
        stats.rows = reader.rows
        m = int(t_inst.size)
        stats.instances = m
        stats.gnbs = dep.n_gnbs
        if kind != "pair":
            steps = np.diff(t_inst)
            known = _period_s(dep_t, dep, opts, float(np.median(steps)) if steps.size else None)
            assert known is not None
            period_s, source = known
        self.inputs = {
            "measurements": (reader.name, reader.source.sha256),
            "deployment": (dep_t.name, dep_t.sha256),
        }
        self.truth_t = read_table(truth, "truth", **kw) if truth is not None else None  # type: ignore[arg-type]
        stats.period_s, stats.period_source = period_s, source
        # the deployment record carries the period in effect (the column, the option, or the
        # estimate)
        self.dep = dep = replace(dep, prs=replace(dep.prs, periodicity_s=period_s))
        self.kind = cast(MeasurementKind, kind)
        self.n = n
        k, hop = int(opts.window), opts.effective_hop
        breaks = np.zeros(m, dtype=bool)
        breaks[0] = True
        gap = np.diff(t_inst) > opts.gap_factor * period_s * 1e9
        breaks[1:] |= gap
        stats.time_gaps = int(gap.sum())
        if kind == "rstd":
            refchange = np.diff(ref_col) != 0
            stats.reference_changes = int((refchange & ~gap).sum())
            breaks[1:] |= refchange
        starts, run = _window_starts(t_inst, breaks, k, hop)
        stats.runs = int(breaks.sum())
        if starts.size == 0:
            longest = int(np.max(np.bincount(run))) if m else 0
            raise ConfigError(
                f"--window {k}: {reader.name} has no run of {k} instances without a gap "
                f"(longest run: {longest} instances, period {period_s * 1e3:.6g} ms); lower "
                "--window or raise --gap-factor"
            )
        self.starts = starts
        cover = np.zeros(m + 1, dtype=np.int64)
        np.add.at(cover, starts, 1)
        np.add.at(cover, starts + k, -1)
        stats.instances_unused = int((np.cumsum(cover[:m]) == 0).sum())
        b = starts.size
        stats.windows = b
        per_window = k * n - (k if kind == "rstd" else 0)
        stats.measurements_expected = b * per_window
        cs = np.concatenate([[0], np.cumsum(count)])
        stats.measurements_missing = int(b * per_window - (cs[starts + k] - cs[starts]).sum())
        self.truth: tuple[IntArray, FloatArray, FloatArray | None] | None = None
        has = np.ones(b, dtype=bool)
        if self.truth_t is not None:
            self.inputs["truth"] = (self.truth_t.name, self.truth_t.sha256)
            self.truth = _read_truth(self.truth_t, dep, opts, stats)
            tt, tp, _ = self.truth
            max_gap = round(opts.max_truth_gap_s * 1e9)
            bad = np.zeros(m + 1, dtype=np.int64)
            step = 1 << 16
            for lo in range(0, m, step):
                _, ok = interpolate(tt, tp, t_inst[lo : lo + step], max_gap)
                bad[lo + 1 : lo + 1 + ok.size] = ~ok
            cb = np.cumsum(bad)
            has = (cb[starts + k] - cb[starts]) == 0
            stats.windows_with_truth = int(has.sum())
            stats.windows_without_truth = int((~has).sum())
        self._keep_fields(flags, has)

    def _keep_fields(self, flags: dict[str, BoolArray], has: BoolArray) -> None:
        """Find the optional fields of each run of windows with / without truth.

        :func:`import_tables` makes each run one batch, whose messages have a field when any of
        its windows has a value of it; the streamed batches name those fields in ``keep``, so
        that their messages are the same.
        """
        k, starts = int(self.opts.window), self.starts
        change = np.r_[True, has[1:] != has[:-1]]
        run_start = np.flatnonzero(change)
        self._run_of = np.cumsum(change) - 1
        self._keep: list[set[str]] = [set() for _ in run_start.tolist()]
        for name, f in flags.items():
            cs = np.concatenate([[0], np.cumsum(f)])
            in_window = (cs[starts + k] - cs[starts]) > 0
            for r in np.flatnonzero(np.logical_or.reduceat(in_window, run_start)).tolist():
                self._keep[r].add(name)

    def _blocks(self) -> Iterator[_Instances]:
        if self.kind == "pair":
            for blk, _ in _pair_blocks(
                self.reader,
                self.dep,
                self.dep_t,
                self.opts,
                self.limit_ns,
                self.first_kind,
                self.uniq,
            ):
                yield blk
        else:
            yield from _toa_blocks(
                self.reader, self.dep, self.opts, self.dep_t.name, self.first_kind, grids=True
            )

    def batches(self) -> Iterator[tuple[WindowBatch, Collection[str]]]:
        """Read the table again and yield its windows in time order, a chunk at a time.

        Windows with and without truth are in separate batches. A window is made when all its
        instances are read, from those of this chunk and the ones kept from the last. With each
        batch: the optional fields its messages must have (``keep`` of
        :func:`~tdoa_cli.io.writelog.write_windows`).
        """
        k = int(self.opts.window)
        starts, nwin = self.starts, self.starts.size
        buf: _Instances | None = None
        lo = 0  # the table's index of buf's first instance
        w = 0  # the next window to make
        for blk in self._blocks():
            buf = blk if buf is None else buf.then(blk)
            hi = lo + len(buf)
            w1 = int(np.searchsorted(starts, hi - k, side="right"))
            if w1 > w:
                yield from self._windows(buf, starts[w:w1] - lo, w)
                w = w1
            keep = min(int(starts[w]), hi) if w < nwin else hi
            buf = buf.part(keep - lo)
            lo = keep
        if w != nwin or self.reader.source.sha256 != self.inputs["measurements"][1]:
            raise TableError(f"{self.reader.name}: the file changed while it was read; run again")

    def _windows(
        self, inst: _Instances, starts: IntArray, w0: int
    ) -> list[tuple[WindowBatch, Collection[str]]]:
        k = int(self.opts.window)
        b = starts.size
        idx = starts[:, None] + np.arange(k)[None, :]  # [B, K]
        batch = WindowBatch.empty(b, k, self.n, self.kind, self.pairs)
        batch.window_id = np.arange(w0, w0 + b, dtype=np.int64)
        batch.t_ns = inst.t_ns[idx]
        batch.ref = inst.ref_col[starts]
        batch.value_s = inst.value_s[idx]
        batch.valid = inst.valid[idx]
        for name, g in inst.quality.items():
            setattr(batch, name, g[idx])
        batch.rsrp_code = rsrp_encode(batch.rsrp_dbm)
        batch.sfn = inst.sfn[idx]
        batch.slot = inst.slot[idx]
        if self.truth is None:
            return [(batch, self._keep[0])]
        tt, tp, tv = self.truth
        max_gap = round(self.opts.max_truth_gap_s * 1e9)
        pos, ok = interpolate(tt, tp, batch.t_ns, max_gap)
        has = np.asarray(ok.all(axis=1), dtype=bool)
        batch.truth_pos_m = pos
        if tv is not None:
            vel, _ = interpolate(tt, tv, batch.t_ns, max_gap)
            batch.truth_vel_mps = vel
        parts = _split_by_truth(batch, has)
        return [(p, self._keep[int(self._run_of[int(p.window_id[0])])]) for p in parts]

    def result(self, batches: list[WindowBatch]) -> ImportResult:
        """Return the import's result with these batches."""
        return ImportResult(self.dep, batches, self.stats, self.opts, self.inputs)


def import_tables(
    measurements: str,
    deployment: str,
    *,
    truth: str | None = None,
    options: ImportOptions | None = None,
) -> ImportResult:
    """Read the three tables (paths or ``-`` for stdin) and form the windows.

    Returns an :class:`ImportResult`; its batches hold ``B`` windows of ``K = options.window``
    instances and ``N`` gNBs (deployment table order) each, as
    :class:`~tdoa_cli.model.batch.WindowBatch`: ``t_ns [B, K]`` int ns, ``value_s [B, K, N]`` seconds
    as reported (RTD not removed), ``valid [B, K, N]``; ``truth_pos_m [B, K, 3]`` (ENU m) for
    windows whose every instance lies within the truth samples (windows without are in separate
    batches, so that consecutive batches stay in time order). All windows are held in memory:
    :func:`import_to_log` streams them to a log instead.
    """
    plan = _Plan(measurements, deployment, truth, options or ImportOptions())
    runs: list[list[WindowBatch]] = []
    for batch, _ in plan.batches():
        if runs and runs[-1][0].has_truth == batch.has_truth:
            runs[-1].append(batch)
        else:
            runs.append([batch])
    return plan.result([_concat(r) for r in runs])


def _split_by_truth(batch: WindowBatch, has: BoolArray) -> list[WindowBatch]:
    """Consecutive runs of windows with / without truth, each a batch (time order kept)."""
    cuts = np.flatnonzero(np.diff(has.astype(np.int8)) != 0) + 1
    bounds = [0, *cuts.tolist(), len(batch)]
    out = []
    for lo, hi in itertools.pairwise(bounds):
        part = batch.take(slice(lo, hi))
        if not has[lo]:
            part.truth_pos_m = None
            part.truth_vel_mps = None
            part.truth_los = None
        out.append(part)
    return out


def import_to_log(
    measurements: str,
    deployment: str,
    target: str,
    *,
    truth: str | None = None,
    options: ImportOptions | None = None,
    force: bool = False,
    command: str = "",
) -> ImportResult:
    """Import the tables and write the ``tdoa`` log to ``target``, in memory flat in table size.

    ``target`` is a path or ``-``; it is written atomically with
    :func:`tdoa_cli.io.writelog.write_log` and a ``tdoa.import`` metadata record. The windows
    are those of :func:`import_tables`, made and written a chunk of rows at a time (the
    measurement table is read twice, a pair table three times, stdin spooled to a temporary
    file); the result's ``batches`` is empty.
    """
    from tdoa_cli.io.logio import OutputLog
    from tdoa_cli.io.writelog import write_log

    plan = _Plan(measurements, deployment, truth, options or ImportOptions())
    res = plan.result([])
    with OutputLog(target, force=force) as out:
        write_log(
            out, res.deployment, plan.batches(), metadata={"tdoa.import": res.metadata(command)}
        )
        out.commit()
    return res
