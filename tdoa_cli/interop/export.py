"""Export a ``tdoa`` log's tracks as CSV, GeoJSON or KML, and its inputs as tables.

The tracks are the estimates per chain, the truth and the gNB sites; the inputs are the
measurement / deployment / truth tables that :mod:`tdoa_cli.interop.importer` reads.

One streaming pass over the log (file or pipe): the ``tdoa.PositionEstimate`` messages of every
chain and the ``tdoa.GroundTruth`` of every window (its latest instance, the time the estimate is
for). Positions are ENU metres about the deployment's origin; geodetic coordinates come from
:mod:`tdoa_cli.model.geodesy` (pymap3d, WGS-84, ellipsoidal heights). Formats: ``docs/interop.md``.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import re
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TextIO
from xml.etree import ElementTree as ET

import numpy as np
from mcap.records import Channel, Message, Schema
from numpy.typing import NDArray

from tdoa_cli import __version__
from tdoa_cli.errors import ConfigError, LogFormatError, OutputError
from tdoa_cli.interop.tables import (
    TABLE_FILES,
    deployment_header,
    measurement_header,
    truth_header,
)
from tdoa_cli.io.logio import display_name, open_input
from tdoa_cli.io.schema import (
    GROUND_TRUTH,
    POSITION_ESTIMATE,
    TOPIC_ESTIMATE_PREFIX,
    TOPIC_TRUTH,
    estimate_time_ns,
    range_error,
)
from tdoa_cli.io.stream import LogSummary, ProgressFn, read_segments
from tdoa_cli.model.batch import Deployment, Origin, WindowBatch
from tdoa_cli.model.geodesy import enu_to_geodetic

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

__all__ = [
    "CSV_COLUMNS",
    "EXPORT_FORMATS",
    "LogTracks",
    "Track",
    "csv_rows",
    "iso_time",
    "read_tracks",
    "to_geojson",
    "to_kml",
    "write_parquet",
    "write_tables",
]

EXPORT_FORMATS: tuple[str, ...] = ("csv", "parquet", "geojson", "kml", "tables")
TRUTH_ID = "truth"
_VALUE_KEYS = (
    "err_e_m",
    "err_n_m",
    "err_u_m",
    "err_h_m",
    "err_v_m",
    "err_3d_m",
    "residual_rms_m",
    "sigma_e_m",
    "sigma_n_m",
    "sigma_u_m",
    "n_gnbs_used",
    "cov_en_m2",
)
#: Columns of the CSV export (one row per chain and window), units in the names.
CSV_COLUMNS: tuple[str, ...] = (
    "t_ns",
    "time_utc",
    "window_id",
    "chain_id",
    "status",
    "e_m",
    "n_m",
    "u_m",
    "lat_deg",
    "lon_deg",
    "h_m",
    "sigma_e_m",
    "sigma_n_m",
    "sigma_u_m",
    "residual_rms_m",
    "n_gnbs_used",
    "truth_e_m",
    "truth_n_m",
    "truth_u_m",
    "truth_lat_deg",
    "truth_lon_deg",
    "truth_h_m",
    "err_e_m",
    "err_n_m",
    "err_u_m",
    "err_h_m",
    "err_v_m",
    "err_3d_m",
)


@dataclass
class Track:
    """One chain's fixes (or the truth), one row per window, sorted by window id.

    ``window_id`` ``[W]``, ``t_ns`` ``[W]`` (the window's latest instance, ns),
    ``position_m`` ``[W, 3]`` ENU metres (NaN where unsolved), ``status`` ``[W]`` solver status
    names (``"truth"`` for the truth track), ``values`` per-window floats ``[W]`` by name
    (``err_*_m`` as the log recorded them, ``residual_rms_m``, ``sigma_e_m`` ... from the
    covariance diagonal, ``cov_en_m2`` its east-north entry, ``n_gnbs_used``).
    """

    track_id: str
    label: str
    window_id: IntArray
    t_ns: IntArray
    position_m: FloatArray
    status: list[str]
    values: dict[str, FloatArray] = field(default_factory=dict)

    @property
    def solved(self) -> NDArray[np.bool_]:
        """Which fixes have a finite position, ``[W]``."""
        return np.asarray(np.isfinite(self.position_m).all(axis=1))


@dataclass
class LogTracks:
    """What :func:`read_tracks` found: chains (in order of appearance), truth, deployment."""

    name: str
    sha256: str
    deployment: Deployment | None
    chains: dict[str, Track]
    truth: Track | None
    metadata: list[tuple[str, dict[str, str]]]

    @property
    def origin(self) -> Origin | None:
        """The WGS-84 origin of the log's deployment (None without one)."""
        return self.deployment.origin if self.deployment is not None else None

    def require_origin(self, what: str) -> Origin:
        """Return the origin; without one raise :class:`ConfigError` saying ``what`` needs it."""
        if self.origin is None:
            raise ConfigError(
                f"{self.name}: {what} needs a WGS-84 origin, and the log's deployment has none; "
                "use --format csv, or re-import the tables with --origin LAT,LON,H"
            )
        return self.origin

    def select(self, chains: Sequence[str]) -> list[Track]:
        """Return the tracks of ``chains`` (all when empty); unknown names raise ConfigError."""
        if not self.chains:
            raise ConfigError(
                f"{self.name}: holds no position estimates; run `tdoa denoise {self.name}` first"
            )
        if not chains:
            return list(self.chains.values())
        unknown = [c for c in chains if c not in self.chains]
        if unknown:
            raise ConfigError(
                f"--chain {unknown[0]}: not in {self.name}; chains: {', '.join(self.chains)}"
            )
        return [self.chains[c] for c in dict.fromkeys(chains)]


def _num(v: Any) -> float:
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else math.nan


class _Collector:
    def __init__(self, name: str) -> None:
        self.name = name
        self.est: dict[str, dict[str, Any]] = {}
        self.truth: dict[int, tuple[int, list[float]]] = {}

    def __call__(self, msg: Message, ch: Channel, schema: Schema | None) -> None:
        if schema is None:
            return
        if schema.name == POSITION_ESTIMATE and ch.topic.startswith(TOPIC_ESTIMATE_PREFIX):
            try:
                d = json.loads(msg.data)
                cid = str(d["chain_id"])
                wid = int(d["window_id"])
                t = estimate_time_ns(d)
            except (ValueError, KeyError, TypeError):
                return
            self._check_range(msg, ch, wid, t)
            c = self.est.setdefault(
                cid,
                {"label": str(d.get("chain", cid)), "rows": {}},
            )
            c["rows"][wid] = (t, d)
        elif schema.name == GROUND_TRUTH and ch.topic == TOPIC_TRUTH:
            try:
                d = json.loads(msg.data)
                wid = int(d["window_id"])
                t = int(d["instance_t_ns"][-1])
                pos = d["position_m"]  # flat [3K] (or [K][3] in older logs)
                last = pos[-1] if isinstance(pos[-1], list) else pos[-3:]
                p = [float(v) for v in last]
            except (ValueError, KeyError, TypeError, IndexError):
                return
            self._check_range(msg, ch, wid, t)
            if len(p) == 3:
                self.truth[wid] = (t, p)

    def _check_range(self, msg: Message, ch: Channel, wid: int, t_ns: float) -> None:
        """Window ids and times are signed 64-bit integers (:func:`range_error`)."""
        for what, v in (("window_id", wid), ("time", t_ns)):
            err = range_error(what, v)
            if err:
                raise LogFormatError(
                    f"{self.name}: channel {ch.topic}, message {msg.sequence}: {err}"
                )


def _track(cid: str, label: str, rows: dict[int, tuple[int, dict[str, Any]]]) -> Track:
    wids = sorted(rows)
    w = len(wids)
    pos = np.full((w, 3), np.nan)
    vals = {k: np.full(w, np.nan) for k in _VALUE_KEYS}
    t = np.zeros(w, dtype=np.int64)
    status = []
    for i, wid in enumerate(wids):
        ti, d = rows[wid]
        t[i] = ti
        status.append(str(d.get("status", "")))
        p = d.get("position_m")
        if isinstance(p, list) and len(p) == 3:
            pos[i] = [_num(v) for v in p]
        for k in ("err_e_m", "err_n_m", "err_u_m", "err_h_m", "err_v_m", "err_3d_m"):
            vals[k][i] = _num(d.get(k))
        vals["residual_rms_m"][i] = _num(d.get("residual_rms_m"))
        vals["n_gnbs_used"][i] = _num(d.get("n_gnbs_used"))
        cov = d.get("covariance_m2")
        if isinstance(cov, list) and len(cov) == 9:
            for j, key in enumerate(("sigma_e_m", "sigma_n_m", "sigma_u_m")):
                c = _num(cov[4 * j])
                vals[key][i] = math.sqrt(c) if c >= 0 else math.nan
            vals["cov_en_m2"][i] = _num(cov[1])  # east-north covariance (track plot ellipses)
    return Track(cid, label, np.asarray(wids, dtype=np.int64), t, pos, status, vals)


def read_tracks(path: str, *, progress: ProgressFn | None = None) -> LogTracks:
    """One pass over a log (path or ``-``): every chain's estimates, the truth, the deployment.

    ``progress(done, total)``: the bytes read (:data:`tdoa_cli.io.stream.ProgressFn`).
    """
    col = _Collector(display_name(path))
    with open_input(path) as log:
        summ = LogSummary(log.name)
        for _ in read_segments(log, summary=summ, on_message=col, progress=progress):
            pass
        sha = log.sha256
    chains = {cid: _track(cid, c["label"], c["rows"]) for cid, c in col.est.items()}
    truth = None
    if col.truth:
        wids = sorted(col.truth)
        truth = Track(
            TRUTH_ID,
            "ground truth",
            np.asarray(wids, dtype=np.int64),
            np.asarray([col.truth[w][0] for w in wids], dtype=np.int64),
            np.asarray([col.truth[w][1] for w in wids], dtype=np.float64),
            [TRUTH_ID] * len(wids),
        )
    return LogTracks(display_name(path), sha, summ.deployment, chains, truth, summ.metadata)


def iso_time(t_ns: int) -> str:
    """ISO 8601 UTC time of Unix nanoseconds, nanosecond digits kept: ``2023-11-14T22:13:20.020000000Z``."""
    sec, ns = divmod(int(t_ns), 1_000_000_000)
    return datetime.fromtimestamp(sec, UTC).strftime("%Y-%m-%dT%H:%M:%S") + f".{ns:09d}Z"


def _geo(pos: FloatArray, origin: Origin | None) -> FloatArray:
    """Convert ENU ``[W, 3]`` -> ``[W, 3]`` (lat_deg, lon_deg, h_m).

    NaN rows stay NaN (all NaN when no origin).
    """
    if origin is None or pos.shape[0] == 0:
        return np.full(pos.shape, np.nan)
    lat, lon, h = enu_to_geodetic(pos[:, 0], pos[:, 1], pos[:, 2], origin)
    return np.stack([lat, lon, h], axis=1)


# --------------------------------------------------------------------------------------------
# CSV
# --------------------------------------------------------------------------------------------
def csv_rows(tracks: LogTracks, chains: Sequence[str] = ()) -> list[dict[str, Any]]:
    """One row per (chain, window) with :data:`CSV_COLUMNS` (NaN where unknown)."""
    origin = tracks.origin
    truth = tracks.truth
    t_idx: dict[int, int] = {}
    t_geo = np.zeros((0, 3))
    if truth is not None:
        t_idx = {int(w): i for i, w in enumerate(truth.window_id.tolist())}
        t_geo = _geo(truth.position_m, origin)
    rows = []
    for tr in tracks.select(chains):
        geo = _geo(tr.position_m, origin)
        vals = {k: v.tolist() for k, v in tr.values.items()}
        pos_l, geo_l = tr.position_m.tolist(), geo.tolist()
        for i, wid in enumerate(tr.window_id.tolist()):
            r: dict[str, Any] = {
                "t_ns": int(tr.t_ns[i]),
                "time_utc": iso_time(int(tr.t_ns[i])),
                "window_id": wid,
                "chain_id": tr.track_id,
                "status": tr.status[i],
            }
            for j, key in enumerate(("e_m", "n_m", "u_m")):
                r[key] = pos_l[i][j]
            for j, key in enumerate(("lat_deg", "lon_deg", "h_m")):
                r[key] = geo_l[i][j]
            for key, v in vals.items():
                r[key] = v[i]
            n_used = r.get("n_gnbs_used")
            if isinstance(n_used, float) and math.isfinite(n_used):
                r["n_gnbs_used"] = int(n_used)
            ti = t_idx.get(wid)
            if ti is not None and truth is not None:
                for j, key in enumerate(("truth_e_m", "truth_n_m", "truth_u_m")):
                    r[key] = float(truth.position_m[ti, j])
                for j, key in enumerate(("truth_lat_deg", "truth_lon_deg", "truth_h_m")):
                    r[key] = float(t_geo[ti, j])
            rows.append(r)
    return rows


# --------------------------------------------------------------------------------------------
# Parquet (the CSV columns, typed), the optional ``parquet`` extra (pyarrow)
# --------------------------------------------------------------------------------------------
#: rows per Parquet row group: the writer holds one group's columns at a time
PARQUET_ROW_GROUP_ROWS = 65_536
#: Parquet column types by :data:`CSV_COLUMNS` name: ``t_ns``/``window_id``/``n_gnbs_used``
#: int64, ``time_utc``/``chain_id``/``status`` string, every other column float64
_PARQUET_INT = ("t_ns", "window_id", "n_gnbs_used")
_PARQUET_STR = ("time_utc", "chain_id", "status")


def _pyarrow() -> Any:
    from tdoa_cli.errors import MissingExtraError

    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as err:
        raise MissingExtraError(
            "Parquet export needs pyarrow, the 'parquet' extra: pip install \"tdoa-cli[parquet]\""
        ) from err
    return pa, pq


def _parquet_columns(
    tr: Track, sl: slice, origin: Origin | None, truth: Track | None
) -> dict[str, Any]:
    """Return the :data:`CSV_COLUMNS` of rows ``sl`` of ``tr`` as arrays (NaN where unknown)."""
    pos = tr.position_m[sl]
    n = pos.shape[0]
    cols: dict[str, Any] = {
        "t_ns": tr.t_ns[sl],
        "time_utc": [iso_time(t) for t in tr.t_ns[sl].tolist()],
        "window_id": tr.window_id[sl],
        "chain_id": [tr.track_id] * n,
        "status": tr.status[sl],
    }
    geo = _geo(pos, origin)
    for j, key in enumerate(("e_m", "n_m", "u_m")):
        cols[key] = pos[:, j]
    for j, key in enumerate(("lat_deg", "lon_deg", "h_m")):
        cols[key] = geo[:, j]
    for key, v in tr.values.items():
        cols[key] = v[sl]
    tpos = np.full((n, 3), np.nan)
    if truth is not None and truth.window_id.size:
        i = np.clip(np.searchsorted(truth.window_id, tr.window_id[sl]), 0, truth.window_id.size - 1)
        hit = truth.window_id[i] == tr.window_id[sl]
        tpos[hit] = truth.position_m[i[hit]]
    tgeo = _geo(tpos, origin)
    for j, key in enumerate(("truth_e_m", "truth_n_m", "truth_u_m")):
        cols[key] = tpos[:, j]
    for j, key in enumerate(("truth_lat_deg", "truth_lon_deg", "truth_h_m")):
        cols[key] = tgeo[:, j]
    return cols


def write_parquet(
    tracks: LogTracks,
    output: str,
    chains: Sequence[str] = (),
    *,
    force: bool = False,
    row_group_rows: int = PARQUET_ROW_GROUP_ROWS,
) -> int:
    """Write the rows of :func:`csv_rows` (same columns, same order) as a Parquet file.

    Returns the number of rows.

    Types: ``t_ns``, ``window_id``, ``n_gnbs_used`` int64; ``time_utc``, ``chain_id``, ``status``
    string; the rest float64 (metres, degrees). An unknown value (an empty CSV cell: NaN, no
    truth, no origin) is null. Written in row groups of at most ``row_group_rows`` rows (one
    chain each), one group in memory at a time, atomically to ``output`` (a file: Parquet is
    binary and has its footer at the end). Needs pyarrow (the ``parquet`` extra).
    """
    pa, pq = _pyarrow()
    if output == "-":
        raise ConfigError("Parquet is a binary file format: give -o FILE.parquet, not stdout")
    if (
        isinstance(row_group_rows, bool)
        or not isinstance(row_group_rows, int)
        or row_group_rows < 1
    ):
        raise ConfigError(f"row_group_rows must be an integer >= 1, got {row_group_rows!r}")
    sel = tracks.select(chains)
    fields = [
        pa.field(
            c,
            pa.int64() if c in _PARQUET_INT else pa.string() if c in _PARQUET_STR else pa.float64(),
        )
        for c in CSV_COLUMNS
    ]
    schema = pa.schema(
        fields,
        metadata={"tdoa_version": __version__, "input": tracks.name, "input_sha256": tracks.sha256},
    )
    from tdoa_cli.io.textout import atomic_text

    rows = 0
    with atomic_text(output, force=force, binary=True) as fh:
        writer = pq.ParquetWriter(fh, schema)
        try:
            for tr in sel:
                for start in range(0, tr.window_id.size, row_group_rows):
                    cols = _parquet_columns(
                        tr, slice(start, start + row_group_rows), tracks.origin, tracks.truth
                    )
                    arrays = []
                    for f in fields:
                        v = cols[f.name]
                        if f.name in _PARQUET_STR:
                            arrays.append(pa.array(v, type=pa.string()))
                            continue
                        a = np.asarray(v)
                        if a.dtype == np.int64:  # t_ns, window_id: exact (no float64 round trip)
                            arrays.append(pa.array(a, type=pa.int64()))
                            continue
                        a = a.astype(np.float64)
                        unknown = ~np.isfinite(a)
                        if f.name in _PARQUET_INT:
                            a = np.where(unknown, 0, a).astype(np.int64)
                        arrays.append(pa.array(a, type=f.type, mask=unknown))
                    writer.write_table(
                        pa.Table.from_arrays(arrays, schema=schema), row_group_size=row_group_rows
                    )
                    rows += len(arrays[0])
        finally:
            writer.close()
    return rows


# --------------------------------------------------------------------------------------------
# GeoJSON (RFC 7946)
# --------------------------------------------------------------------------------------------
def _f(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _position(g: Sequence[float]) -> list[float]:
    """Return an RFC 7946 position: [longitude, latitude, ellipsoidal height] (§3.1.1, §4)."""
    return [float(g[1]), float(g[0]), float(g[2])]


def to_geojson(
    tracks: LogTracks, chains: Sequence[str] = (), *, gnbs: bool = True
) -> dict[str, Any]:
    """Return a GeoJSON FeatureCollection (RFC 7946) of the tracks and the gNB sites.

    Per track (each chain and the truth) one ``LineString`` through its solved fixes in time
    order, with the per-vertex times (``times``: ISO 8601 UTC, ``t_ns``) and window ids in its
    properties, then one ``Point`` per fix with its time and errors (for QGIS's temporal
    controller), then the gNB sites.

    Coordinates are [lon, lat, h] (degrees, degrees, metres above the WGS-84 ellipsoid, as RFC
    7946 §4 defines); no ``crs`` member (removed by RFC 7946). A track with fewer than two solved
    fixes gets no LineString (RFC 7946 §3.1.4 needs two positions).
    """
    origin = tracks.require_origin("GeoJSON")
    sel = tracks.select(chains)
    if tracks.truth is not None:
        sel = [*sel, tracks.truth]
    features: list[dict[str, Any]] = []
    points: list[dict[str, Any]] = []
    for tr in sel:
        ok = tr.solved
        geo = _geo(tr.position_m, origin)
        idx = np.flatnonzero(ok)
        kind = "truth" if tr.track_id == TRUTH_ID else "estimate"
        if idx.size >= 2:
            features.append(
                {
                    "type": "Feature",
                    "id": f"track/{tr.track_id}",
                    "geometry": {
                        "type": "LineString",
                        "coordinates": [_position(geo[i]) for i in idx],
                    },
                    "properties": {
                        "kind": f"{kind}_track",
                        "track": tr.track_id,
                        "chain": tr.label,
                        "times": [iso_time(int(tr.t_ns[i])) for i in idx],
                        "t_ns": [int(tr.t_ns[i]) for i in idx],
                        "window_id": [int(tr.window_id[i]) for i in idx],
                    },
                }
            )
        for i in idx:
            props: dict[str, Any] = {
                "kind": kind,
                "track": tr.track_id,
                "window_id": int(tr.window_id[i]),
                "time": iso_time(int(tr.t_ns[i])),
                "t_ns": int(tr.t_ns[i]),
                "status": tr.status[i],
            }
            for key in ("err_h_m", "err_v_m", "err_3d_m", "sigma_e_m", "sigma_n_m", "sigma_u_m"):
                if key in tr.values:
                    props[key] = _f(float(tr.values[key][i]))
            points.append(
                {
                    "type": "Feature",
                    "id": f"{tr.track_id}/{int(tr.window_id[i])}",
                    "geometry": {"type": "Point", "coordinates": _position(geo[i])},
                    "properties": props,
                }
            )
    features += points
    dep = tracks.deployment
    if gnbs and dep is not None:
        g = _geo(dep.positions_m, origin)
        for j in range(dep.n_gnbs):
            features.append(
                {
                    "type": "Feature",
                    "id": f"gnb/{int(dep.gnb_ids[j])}",
                    "geometry": {"type": "Point", "coordinates": _position(g[j])},
                    "properties": {"kind": "gnb", "dl_prs_id": int(dep.gnb_ids[j])},
                }
            )
    return {"type": "FeatureCollection", "features": features}


def write_geojson(obj: dict[str, Any], stream: TextIO) -> None:
    json.dump(obj, stream, allow_nan=False, separators=(",", ":"))
    stream.write("\n")


# --------------------------------------------------------------------------------------------
# KML 2.2 (OGC 07-147r2) with the gx:Track extension (Google Earth)
# --------------------------------------------------------------------------------------------
KML_NS = "http://www.opengis.net/kml/2.2"
GX_NS = "http://www.google.com/kml/ext/2.2"
_COLOURS = ("ff0000ff", "ffff0000", "ff00aa00", "ff00a5ff", "ffff00ff", "ffffff00", "ff7f7f7f")
TRUTH_COLOUR = "ff000000"


def _xml_id(name: str) -> str:
    """Return an XML NCName from a chain id (chain ids may hold ``+``)."""
    return re.sub(r"[^A-Za-z0-9_.\-]", "_", name)


def to_kml(
    tracks: LogTracks,
    chains: Sequence[str] = (),
    *,
    gnbs: bool = True,
    geoid_height_m: float = 0.0,
) -> ET.ElementTree:
    """Return a KML document of the tracks and the gNB sites.

    A Folder of tracks, one Placemark per chain and for the truth holding a
    ``gx:Track`` (``when`` + ``gx:coord`` per solved fix, for Google Earth's time slider), and a
    Folder of gNB sites (Placemark + Point each).

    KML altitudes (``altitudeMode absolute``) are above mean sea level; the log's are above the
    WGS-84 ellipsoid. ``geoid_height_m`` (the geoid undulation N at the site, metres, e.g. about 48
    at Kaiserslautern from EGM2008) is subtracted: altitude = h - N. The default 0 writes
    ellipsoidal heights unchanged (tracks then float N metres too high in Google Earth).
    """
    if not math.isfinite(geoid_height_m) or abs(geoid_height_m) > 150:
        raise ConfigError(f"geoid_height_m must be in [-150, 150] m, got {geoid_height_m}")
    origin = tracks.require_origin("KML")
    sel = tracks.select(chains)
    if tracks.truth is not None:
        sel = [*sel, tracks.truth]
    ET.register_namespace("", KML_NS)
    ET.register_namespace("gx", GX_NS)
    k = f"{{{KML_NS}}}"
    gx = f"{{{GX_NS}}}"
    root = ET.Element(f"{k}kml")
    doc = ET.SubElement(root, f"{k}Document")
    ET.SubElement(doc, f"{k}name").text = f"tdoa tracks: {tracks.name}"
    ET.SubElement(doc, f"{k}description").text = (
        f"tdoa {__version__}; input sha256 {tracks.sha256}; heights: WGS-84 ellipsoidal minus "
        f"geoid height {geoid_height_m:g} m"
    )
    for i, tr in enumerate(sel):
        # OGC KML 2.2 XSD, StyleType: a sequence IconStyle, LabelStyle, LineStyle, PolyStyle, ...
        style = ET.SubElement(doc, f"{k}Style", id=f"style-{_xml_id(tr.track_id)}")
        colour = TRUTH_COLOUR if tr.track_id == TRUTH_ID else _COLOURS[i % len(_COLOURS)]
        ics = ET.SubElement(style, f"{k}IconStyle")
        ET.SubElement(ics, f"{k}color").text = colour
        ET.SubElement(ics, f"{k}scale").text = "0.5"
        ls = ET.SubElement(style, f"{k}LineStyle")
        ET.SubElement(ls, f"{k}color").text = colour
        ET.SubElement(ls, f"{k}width").text = "2"
    folder = ET.SubElement(doc, f"{k}Folder")
    ET.SubElement(folder, f"{k}name").text = "tracks"
    for tr in sel:
        pm = ET.SubElement(folder, f"{k}Placemark", id=f"track-{_xml_id(tr.track_id)}")
        ET.SubElement(pm, f"{k}name").text = tr.track_id
        ET.SubElement(pm, f"{k}description").text = tr.label
        ET.SubElement(pm, f"{k}styleUrl").text = f"#style-{_xml_id(tr.track_id)}"
        trk = ET.SubElement(pm, f"{gx}Track")
        ET.SubElement(trk, f"{k}altitudeMode").text = "absolute"
        idx = np.flatnonzero(tr.solved)
        geo = _geo(tr.position_m, origin)
        for ii in idx.tolist():  # KML orders all <when> before the <gx:coord> elements
            ET.SubElement(trk, f"{k}when").text = iso_time(int(tr.t_ns[ii]))
        for ii in idx.tolist():
            lat, lon, h = geo[ii]
            ET.SubElement(trk, f"{gx}coord").text = f"{lon:.9f} {lat:.9f} {h - geoid_height_m:.4f}"
    dep = tracks.deployment
    if gnbs and dep is not None:
        sites = ET.SubElement(doc, f"{k}Folder")
        ET.SubElement(sites, f"{k}name").text = "gNB sites"
        g = _geo(dep.positions_m, origin)
        for j in range(dep.n_gnbs):
            gid = int(dep.gnb_ids[j])
            pm = ET.SubElement(sites, f"{k}Placemark", id=f"gnb-{gid}")
            ET.SubElement(pm, f"{k}name").text = f"gNB {gid}"
            pt = ET.SubElement(pm, f"{k}Point")
            ET.SubElement(pt, f"{k}altitudeMode").text = "absolute"
            lat, lon, h = g[j]
            ET.SubElement(
                pt, f"{k}coordinates"
            ).text = f"{lon:.9f},{lat:.9f},{h - geoid_height_m:.4f}"
    tree = ET.ElementTree(root)
    ET.indent(tree, space=" ")
    return tree


def write_kml(tree: ET.ElementTree, stream: TextIO) -> None:
    stream.write('<?xml version="1.0" encoding="UTF-8"?>\n')
    tree.write(stream, encoding="unicode", xml_declaration=False)
    stream.write("\n")


# --------------------------------------------------------------------------------------------
# Tables (the importer's input layout), for round trips and hand-offs
# --------------------------------------------------------------------------------------------
@dataclass
class TablesResult:
    folder: str
    files: list[str]
    windows: int
    instances: int
    rows: int
    truth_rows: int
    origin: Origin | None
    frame: str
    kind: str


def _cell(v: Any) -> Any:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ""
    return v


def _batches(
    path: str, progress: ProgressFn | None = None
) -> Iterator[tuple[WindowBatch, Deployment]]:
    with open_input(path) as log:
        for seg in read_segments(log, progress=progress):
            for b in seg.batches:
                assert seg.deployment is not None
                yield b, seg.deployment


def _table_targets(folder: str, force: bool) -> tuple[list[str], bool]:
    """Return the three files of :data:`TABLE_FILES` in ``folder`` and whether it was created.

    Each is checked as every output is (:func:`~tdoa_cli.io.textout.check_target`: existing
    ones need ``force``; links, folders, devices refused); the folder is made if missing.
    """
    from tdoa_cli.io.textout import check_target, make_output_folder

    out_dir = Path(folder)
    if out_dir.exists() and not out_dir.is_dir():
        raise OutputError(f"{folder}: is a file; --format tables writes a folder of tables")
    if not out_dir.parent.is_dir():
        raise OutputError(f"{folder}: folder {str(out_dir.parent)!r} does not exist")
    targets = [str(out_dir / f) for f in TABLE_FILES]
    if out_dir.is_dir():
        for tgt in targets:
            if check_target(tgt, force=force):
                raise OutputError(f"{tgt}: is not a regular file; --format tables writes files")
    try:
        created = make_output_folder(out_dir)
    except OSError as err:
        raise OutputError(f"{folder}: cannot create the folder ({err.strerror})") from err
    return targets, created


class _TruthSpool:
    """Truth rows (time, position, velocity) spooled to a temporary file as they come.

    The header of ``truth.csv`` (velocity columns or not) is known only after the last row, and
    memory stays bounded whatever the log's length.
    """

    def __init__(self, file: TextIO) -> None:
        self._file = file  # a temporary file, text mode, newline=""
        self._csv = csv.writer(self._file, lineterminator="\n")
        self.seen = False  # a batch had truth (even if none of its positions was usable)
        self.rows = 0
        self.with_velocity = True  # every row's velocity is finite

    def add(self, t_ns: list[int], pos: list[list[float]], vel: list[list[float]]) -> None:
        for t, pp, vv in zip(t_ns, pos, vel, strict=True):
            self.with_velocity &= all(math.isfinite(x) for x in vv)
            self._csv.writerow([t, *(_cell(x) for x in pp), *(_cell(x) for x in vv)])
        self.rows += len(t_ns)

    def write(self, stream: TextIO, geo: bool) -> None:
        """Write ``truth.csv`` to ``stream``.

        The header, then the spooled rows (without velocity unless every row has one).
        """
        self._file.seek(0)
        width = 7 if self.with_velocity else 4
        wt = csv.writer(stream, lineterminator="\n")
        wt.writerow(truth_header(geo, self.with_velocity))
        for row in csv.reader(self._file):
            wt.writerow(row[:width])


@dataclass
class _MeasurementScan:
    """What writing ``measurements.csv`` found: the log's deployment, frame and kind, counts."""

    dep: Deployment | None = None
    geo: bool = False
    kind: str = ""
    windows: int = 0
    instances: int = 0
    rows: int = 0
    last_t_ns: int = -1  # the latest instance written


def _check_same_log(scan: _MeasurementScan, batch: WindowBatch, d: Deployment, name: str) -> None:
    dep = scan.dep
    assert dep is not None
    if d is not dep and not (
        np.array_equal(d.gnb_ids, dep.gnb_ids) and np.array_equal(d.positions_m, dep.positions_m)
    ):
        raise ConfigError(f"{name}: the log changes its deployment; tables hold one")
    if batch.kind != scan.kind:
        raise ConfigError(
            f"{name}: the log mixes {scan.kind} and {batch.kind} windows; tables hold one kind"
        )


def _new_instances(batch: WindowBatch, last_t_ns: int) -> NDArray[np.int64]:
    """Return the indexes into the batch's flat [B*K] instances of the new ones, in time order.

    New are those later than ``last_t_ns`` and than every earlier instance of the batch
    (overlapping windows repeat instances).
    """
    t_flat = batch.t_ns.reshape(-1)
    seen = np.maximum.accumulate(np.concatenate([[last_t_ns], t_flat]))[:-1]
    return np.flatnonzero(t_flat > seen)


def _measurement_rows(
    batch: WindowBatch, dep: Deployment, keep: NDArray[np.int64]
) -> list[list[Any]]:
    """Return the measurement table rows of the instances ``keep``.

    In the columns of :func:`~tdoa_cli.interop.tables.measurement_header`: one row per gNB that
    was a valid measurement (and the RSTD reference, value 0); for pair logs one row per valid
    pair, its anchors A and B and ``(d_A - d_B) / c``, at its instance's time (the importer
    groups rows of one time into one instance, so the log is rebuilt as it was).
    """
    b, k, n = batch.shape
    ids = dep.gnb_ids
    is_ref = np.zeros((b, k, n), dtype=bool)
    if batch.kind == "rstd":
        is_ref[np.arange(b), :, batch.ref] = True
    write = batch.valid | is_ref
    t_flat = batch.t_ns.reshape(-1)
    bi = keep // k  # window of each kept instance
    inst, col = np.nonzero(write.reshape(b * k, n)[keep])
    flat = keep[inst] * n + col  # index into the [B*K*N] grids
    value = np.where(is_ref.reshape(-1)[flat], 0.0, batch.value_s.reshape(-1)[flat])
    tq = batch.tq_value.reshape(-1)[flat]
    tqr = batch.tq_resolution_m.reshape(-1)[flat]
    if batch.kind == "pair":
        ca, cb = batch.pair_cols
        anchors = [ids[ca[col]].tolist(), ids[cb[col]].tolist()]
    else:
        anchors = [ids[col].tolist()]
    return [
        t_flat[keep][inst].tolist(),
        anchors[0],
        *anchors[1:],
        [_cell(v) for v in value.tolist()],
        *([] if batch.kind == "pair" else [ids[batch.ref[bi[inst]]].tolist()]),
        [v if v >= 0 else "" for v in tq.tolist()],
        [_cell(r) if q >= 0 else "" for q, r in zip(tq.tolist(), tqr.tolist(), strict=True)],
        [_cell(v) for v in batch.rsrp_dbm.reshape(-1)[flat].tolist()],
        [_cell(v) for v in batch.snr_db.reshape(-1)[flat].tolist()],
        [v if v >= 0 else "" for v in batch.sfn.reshape(-1)[keep][inst].tolist()],
        [v if v >= 0 else "" for v in batch.slot.reshape(-1)[keep][inst].tolist()],
    ]


def _spool_truth(
    spool: _TruthSpool, batch: WindowBatch, dep: Deployment, geo: bool, keep: NDArray[np.int64]
) -> None:
    """Spool the truth of the instances ``keep`` (those with a usable position).

    Positions are in the table's frame.
    """
    if batch.truth_pos_m is None:
        return
    spool.seen = True
    tp = batch.truth_pos_m.reshape(-1, 3)
    p = (_geo(tp, dep.origin) if geo else tp)[keep]
    vel = (
        batch.truth_vel_mps.reshape(-1, 3)[keep]
        if batch.truth_vel_mps is not None
        else np.full((keep.size, 3), np.nan)
    )
    ok = np.isfinite(p).all(axis=1)
    t_flat = batch.t_ns.reshape(-1)
    spool.add(t_flat[keep][ok].tolist(), p[ok].tolist(), vel[ok].tolist())


def _write_measurements(
    path: str,
    frame: str,
    stream: TextIO,
    spool: _TruthSpool,
    progress: ProgressFn | None = None,
) -> _MeasurementScan:
    """One pass over the log: ``measurements.csv`` to ``stream``, the truth rows to ``spool``."""
    name = display_name(path)
    wm = csv.writer(stream, lineterminator="\n")
    scan = _MeasurementScan()
    for batch, d in _batches(path, progress):
        if scan.dep is None:
            scan.dep = d
            scan.geo = frame == "wgs84" or (frame == "auto" and d.origin is not None)
            if scan.geo and d.origin is None:
                raise ConfigError(f"{name}: frame wgs84 needs the log's origin")
            scan.kind = batch.kind
            wm.writerow(measurement_header(scan.kind))
        else:
            _check_same_log(scan, batch, d, name)
        scan.windows += len(batch)
        keep = _new_instances(batch, scan.last_t_ns)
        if keep.size == 0:
            if batch.truth_pos_m is not None:
                spool.seen = True
            continue
        scan.last_t_ns = int(batch.t_ns.reshape(-1)[keep[-1]])
        scan.instances += int(keep.size)
        columns = _measurement_rows(batch, scan.dep, keep)
        wm.writerows(zip(*columns, strict=True))
        scan.rows += len(columns[0])
        _spool_truth(spool, batch, scan.dep, scan.geo, keep)
    if scan.dep is None:
        raise ConfigError(f"{name}: holds no measurement windows")
    return scan


def _write_deployment(stream: TextIO, dep: Deployment, geo: bool) -> None:
    """``deployment.csv`` to ``stream``: one row per gNB."""
    wd = csv.writer(stream, lineterminator="\n")
    wd.writerow(deployment_header(geo))
    gpos = _geo(dep.positions_m, dep.origin) if geo else dep.positions_m
    rtd, rtdq = dep.rtd_offset_s, dep.rtd_quality_s
    for j in range(dep.n_gnbs):
        pci = int(dep.pci[j]) if dep.pci is not None and dep.pci[j] >= 0 else ""
        wd.writerow(
            [
                int(dep.gnb_ids[j]),
                *(_cell(float(x)) for x in gpos[j]),
                dep.prs.num_prb,
                _cell(dep.prs.subcarrier_spacing_hz),
                _cell(dep.prs.periodicity_s),
                _cell(dep.prs.carrier_frequency_hz),
                _cell(float(rtd[j])) if rtd is not None else "",
                _cell(float(rtdq[j])) if rtdq is not None else "",
                pci,
                _cell(dep.tx_power_dbm),
                _cell(dep.noise_floor_dbm),
            ]
        )


def write_tables(
    path: str,
    folder: str,
    *,
    frame: str = "auto",
    force: bool = False,
    progress: ProgressFn | None = None,
) -> TablesResult:
    """Write a log's deployment, measurements and truth as tables in ``folder``.

    As ``folder/{measurements,deployment,truth}.csv`` in the layout
    :func:`tdoa_cli.interop.importer.import_tables` reads (default column names, full float
    precision, times in integer ns; :mod:`tdoa_cli.interop.tables`).

    ``frame``: ``"wgs84"`` (lat/lon/h of gNBs and truth; needs the log's origin), ``"enu"``, or
    ``"auto"`` (WGS-84 when the log has an origin). Instances shared by overlapping windows are
    written once (the first window's values); a gNB that was not a valid measurement is left out
    of the instance (the RSTD reference keeps its row, value 0, for its quality fields). A
    ``tdoa import`` of the result with ``--window K --hop H`` and ``--origin`` (the log's origin)
    gives back the same windows. The files are committed as one set
    (:func:`~tdoa_cli.io.textout.commit_set`): each is written to a temporary file in ``folder``
    first, and only when all are written are they renamed into place, with the stop signals held;
    a failure or a stop before that removes the temporaries and leaves the old files (and a
    ``truth.csv`` the new set has not) untouched, and removes ``folder`` again when this call
    created it. Existing files need ``force``; without it, a file that appears at one of the
    targets while the command runs is not overwritten (the results are kept as
    ``NAME.kept-PID.csv``).
    One streaming pass: memory stays bounded whatever the log's length; ``progress(done,
    total)`` follows its bytes read.
    """
    from tdoa_cli.io import textout

    if frame not in ("auto", "wgs84", "enu"):
        raise ConfigError(f"frame must be one of auto, wgs84, enu, got {frame!r}")
    (meas_path, dep_path, truth_path), created = _table_targets(folder, force)
    temps: dict[str, str] = {}  # target -> its temporary file

    def temporary(target: str) -> Any:  # a GuardedWriter over a text file
        try:
            fd, tmp = textout.create_temporary(Path(folder), ".part")
        except OSError as err:
            raise OutputError(f"{target}: cannot write in {folder!r} ({err.strerror})") from err
        temps[target] = tmp
        textout.set_new_file_mode(tmp, target)
        return textout.GuardedWriter(os.fdopen(fd, "w", newline="", encoding="utf-8"), target)

    ok = False
    try:
        with tempfile.TemporaryFile("w+", newline="") as spool_file:
            spool = _TruthSpool(spool_file)
            with temporary(meas_path) as fm:
                scan = _write_measurements(path, frame, fm, spool, progress)
            dep = scan.dep
            assert dep is not None
            files = [meas_path, dep_path]
            if spool.seen:
                files.append(truth_path)
                with temporary(truth_path) as ft:
                    spool.write(ft, scan.geo)
        with temporary(dep_path) as fd:
            _write_deployment(fd, dep, scan.geo)
        try:
            textout.commit_set(
                [(temps[t], t) for t in files],
                force=force,
                remove=() if spool.seen else (truth_path,),
            )
        except OSError as err:
            raise textout.write_failed(folder, err) from err
        ok = True
    finally:
        for tmp in temps.values():
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            textout.untrack_temporary(tmp)
        if created:
            textout.finish_output_folder(folder, remove=not ok)
    return TablesResult(
        folder,
        files,
        scan.windows,
        scan.instances,
        scan.rows,
        spool.rows if spool.seen else 0,
        dep.origin,
        "wgs84" if scan.geo else "enu",
        scan.kind,
    )
