"""tdoa export: CSV (units in names, values as logged), GeoJSON (RFC 7946 structure), KML
(well-formed, gx:Track placemarks), from a file and from a pipe; errors."""

from __future__ import annotations

import csv
import io
import json
import math
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np
import pymap3d
import pytest
from click.testing import CliRunner

from tdoa_cli.cli.main import main
from tdoa_cli.errors import ConfigError
from tdoa_cli.interop.export import CSV_COLUMNS, iso_time, read_tracks, to_geojson, to_kml

KML = "{http://www.opengis.net/kml/2.2}"
GX = "{http://www.google.com/kml/ext/2.2}"
ORIGIN = (49.4245, 7.7526, 290.0)
N_WINDOWS = 15


def _invoke(args: list[str], **kw: Any) -> Any:
    return CliRunner().invoke(main, args, **kw)


@pytest.fixture(scope="module")
def annotated(tmp_path_factory: pytest.TempPathFactory) -> str:
    d = tmp_path_factory.mktemp("export")
    log = str(d / "run.mcap")
    r = _invoke(["simulate", "--windows", str(N_WINDOWS), "--gnbs", "6", "--seed", "4", "-o", log])
    assert r.exit_code == 0, r.stderr
    r = _invoke(["denoise", log, "-f", "ages"])
    assert r.exit_code == 0, r.stderr
    return log


def _estimates(path: str) -> dict[str, dict[int, dict[str, Any]]]:
    """Independent reader: the PositionEstimate messages by chain and window."""
    from mcap.reader import make_reader

    out: dict[str, dict[int, dict[str, Any]]] = {}
    with open(path, "rb") as fh:
        for schema, ch, msg in make_reader(fh).iter_messages():
            if schema is not None and schema.name == "tdoa.PositionEstimate":
                d = json.loads(msg.data)
                out.setdefault(d["chain_id"], {})[d["window_id"]] = d
    return out


# --------------------------------------------------------------------------------------------
# CSV
# --------------------------------------------------------------------------------------------
def test_csv_rows_hold_the_logged_estimates(annotated: str) -> None:
    r = _invoke(["export", annotated, "--format", "csv"])
    assert r.exit_code == 0, r.stderr
    rows = list(csv.DictReader(io.StringIO(r.stdout)))
    assert list(rows[0]) == list(CSV_COLUMNS)
    est = _estimates(annotated)
    assert {row["chain_id"] for row in rows} == {"latest", "ages"}
    assert len(rows) == 2 * N_WINDOWS
    for row in rows:
        d = est[row["chain_id"]][int(row["window_id"])]
        assert int(row["t_ns"]) == d["timestamp"]["sec"] * 10**9 + d["timestamp"]["nsec"]
        np.testing.assert_array_equal(
            [float(row[k]) for k in ("e_m", "n_m", "u_m")], d["position_m"]
        )
        assert float(row["err_3d_m"]) == d["err_3d_m"]
        # geodetic columns: an independent pymap3d conversion back to ENU
        e, n, u = pymap3d.geodetic2enu(
            float(row["lat_deg"]), float(row["lon_deg"]), float(row["h_m"]), *ORIGIN
        )
        np.testing.assert_allclose([e, n, u], d["position_m"], atol=1e-6)
        # truth columns: estimate - truth is the logged error
        err = [float(row[k]) - float(row[f"truth_{k}"]) for k in ("e_m", "n_m", "u_m")]
        np.testing.assert_allclose(err, [d["err_e_m"], d["err_n_m"], d["err_u_m"]], atol=1e-9)
        assert float(row["sigma_e_m"]) == pytest.approx(math.sqrt(d["covariance_m2"][0]))
        assert row["time_utc"] == iso_time(int(row["t_ns"]))


def test_csv_one_chain_to_a_file_and_refuses_to_overwrite(annotated: str, tmp_path: Path) -> None:
    out = tmp_path / "ages.csv"
    r = _invoke(["export", annotated, "--chain", "ages", "-o", str(out)])
    assert r.exit_code == 0 and r.stdout == ""
    rows = list(csv.DictReader(io.StringIO(out.read_text())))
    assert len(rows) == N_WINDOWS and {x["chain_id"] for x in rows} == {"ages"}
    r = _invoke(["export", annotated, "--chain", "ages", "-o", str(out)])
    assert r.exit_code == 1 and "already exists; use --force" in r.stderr
    r = _invoke(["export", annotated, "--chain", "ages", "-o", str(out), "--force"])
    assert r.exit_code == 0


def test_export_from_a_pipe(annotated: str) -> None:
    data = Path(annotated).read_bytes()
    r = _invoke(["export", "-", "--format", "csv", "--chain", "latest"], input=data)
    assert r.exit_code == 0, r.stderr
    assert len(r.stdout.strip().splitlines()) == N_WINDOWS + 1


def test_iso_time_keeps_nanoseconds() -> None:
    assert iso_time(1_700_000_000_020_000_001) == "2023-11-14T22:13:20.020000001Z"


# --------------------------------------------------------------------------------------------
# GeoJSON: RFC 7946 rules checked by hand
# --------------------------------------------------------------------------------------------
def _check_position(p: Any) -> None:
    assert isinstance(p, list) and len(p) in (2, 3)
    assert all(isinstance(x, float | int) and math.isfinite(x) for x in p)
    assert -180 <= p[0] <= 180 and -90 <= p[1] <= 90  # §3.1.1: longitude, latitude


def _check_geojson(obj: Any) -> None:
    """RFC 7946 structure: FeatureCollection of Features with valid geometries, no 'crs'."""
    assert obj["type"] == "FeatureCollection" and "crs" not in obj
    assert isinstance(obj["features"], list)
    for f in obj["features"]:
        assert f["type"] == "Feature" and "crs" not in f
        assert "properties" in f and (f["properties"] is None or isinstance(f["properties"], dict))
        if "id" in f:
            assert isinstance(f["id"], str | int)
        g = f["geometry"]
        if g["type"] == "Point":
            _check_position(g["coordinates"])
        elif g["type"] == "LineString":
            assert len(g["coordinates"]) >= 2  # §3.1.4
            for p in g["coordinates"]:
                _check_position(p)
        else:
            raise AssertionError(g["type"])


def _strict_json(text: str) -> Any:
    def no_constants(name: str) -> Any:
        raise ValueError(f"not JSON: {name}")

    return json.loads(text, parse_constant=no_constants)


def test_geojson_is_valid_rfc7946(annotated: str) -> None:
    r = _invoke(["export", annotated, "--format", "geojson"])
    assert r.exit_code == 0, r.stderr
    obj = _strict_json(r.stdout)
    _check_geojson(obj)
    feats = obj["features"]
    lines = [f for f in feats if f["geometry"]["type"] == "LineString"]
    assert [f["properties"]["track"] for f in lines] == ["latest", "ages", "truth"]
    for f in lines:
        n = len(f["geometry"]["coordinates"])
        assert n == N_WINDOWS
        assert len(f["properties"]["times"]) == n == len(f["properties"]["t_ns"])
        assert f["properties"]["t_ns"] == sorted(f["properties"]["t_ns"])
    pts = [f for f in feats if f["properties"]["kind"] in ("estimate", "truth")]
    assert len(pts) == 3 * N_WINDOWS
    gnbs = [f for f in feats if f["properties"]["kind"] == "gnb"]
    assert len(gnbs) == 6
    # lon, lat order: the origin's longitude is ~7.75 deg, its latitude ~49.4 deg
    lon, lat, _ = lines[-1]["geometry"]["coordinates"][0]
    assert abs(lon - ORIGIN[1]) < 0.01 and abs(lat - ORIGIN[0]) < 0.01
    # the truth point equals the log's truth converted independently
    tracks = read_tracks(annotated)
    assert tracks.truth is not None
    e, n, u = tracks.truth.position_m[0]
    la, lo, h = pymap3d.enu2geodetic(e, n, u, *ORIGIN)
    np.testing.assert_allclose(lines[-1]["geometry"]["coordinates"][0], [lo, la, h], atol=1e-9)


def test_geojson_skips_unsolved_fixes_and_short_tracks(annotated: str) -> None:
    tracks = read_tracks(annotated)
    tr = tracks.chains["ages"]
    tr.position_m[3] = np.nan
    tracks.chains["latest"].position_m[1:] = np.nan
    obj = to_geojson(tracks, gnbs=False)
    _check_geojson(obj)
    lines = {
        f["properties"]["track"]: f
        for f in obj["features"]
        if f["geometry"]["type"] == "LineString"
    }
    assert "latest" not in lines  # one solved fix: no LineString (RFC 7946 needs two)
    assert len(lines["ages"]["geometry"]["coordinates"]) == N_WINDOWS - 1
    assert 3 not in lines["ages"]["properties"]["window_id"]
    assert not any(f["properties"]["kind"] == "gnb" for f in obj["features"])
    json.dumps(obj, allow_nan=False)


# --------------------------------------------------------------------------------------------
# KML
# --------------------------------------------------------------------------------------------
def test_kml_is_well_formed_with_track_placemarks(annotated: str, tmp_path: Path) -> None:
    out = tmp_path / "run.kml"
    r = _invoke(
        ["export", annotated, "--format", "kml", "--geoid-height-m", "47.5", "-o", str(out)]
    )
    assert r.exit_code == 0, r.stderr
    root = ET.parse(out).getroot()
    assert root.tag == f"{KML}kml"
    pms = list(root.iter(f"{KML}Placemark"))
    tracks = [p for p in pms if p.find(f"{GX}Track") is not None]
    assert [p.findtext(f"{KML}name") for p in tracks] == ["latest", "ages", "truth"]
    assert len(pms) == 3 + 6  # tracks + gNB sites
    est = read_tracks(annotated)
    for p in tracks:
        trk = p.find(f"{GX}Track")
        assert trk is not None
        whens = [w.text for w in trk.findall(f"{KML}when")]
        coords = [c.text for c in trk.findall(f"{GX}coord")]
        assert len(whens) == len(coords) == N_WINDOWS
        assert whens[0] is not None and whens[0].endswith("Z")
        name = p.findtext(f"{KML}name")
        src = est.truth if name == "truth" else est.chains[str(name)]
        assert src is not None
        lon, lat, alt = (float(x) for x in str(coords[0]).split())
        la, lo, h = pymap3d.enu2geodetic(*src.position_m[0], *ORIGIN)
        assert lon == pytest.approx(lo, abs=1e-8) and lat == pytest.approx(la, abs=1e-8)
        assert alt == pytest.approx(h - 47.5, abs=1e-3)  # mean sea level = ellipsoidal - N
    site = next(p for p in pms if p.findtext(f"{KML}name") == "gNB 0")
    assert len(str(site.findtext(f"{KML}Point/{KML}coordinates")).split(",")) == 3


def test_kml_ids_are_xml_names(annotated: str) -> None:
    tracks = read_tracks(annotated)
    tracks.chains["median+ages"] = tracks.chains.pop("ages")
    tracks.chains["median+ages"].track_id = "median+ages"
    tree = to_kml(tracks)
    ids = [e.get("id") for e in tree.getroot().iter() if e.get("id")]
    assert "track-median_ages" in ids and all("+" not in str(i) for i in ids)


# --------------------------------------------------------------------------------------------
# Errors
# --------------------------------------------------------------------------------------------
def test_geo_formats_need_an_origin(annotated: str) -> None:
    tracks = read_tracks(annotated)
    assert tracks.deployment is not None
    from dataclasses import replace

    tracks.deployment = replace(tracks.deployment, origin=None)
    with pytest.raises(ConfigError, match="GeoJSON needs a WGS-84 origin"):
        to_geojson(tracks)
    with pytest.raises(ConfigError, match="KML needs a WGS-84 origin"):
        to_kml(tracks)


def test_unknown_chain_and_no_estimates(annotated: str, tmp_path: Path) -> None:
    r = _invoke(["export", annotated, "--chain", "nope"])
    assert r.exit_code == 2
    assert r.stderr.strip() == (
        f"tdoa: error: --chain nope: not in {annotated}; chains: latest, ages"
    )
    raw = str(tmp_path / "raw.mcap")
    assert _invoke(["simulate", "--windows", "3", "-o", raw]).exit_code == 0
    r = _invoke(["export", raw])
    assert r.exit_code == 2 and "holds no position estimates; run `tdoa denoise" in r.stderr
    r = _invoke(["export", raw, "--format", "tables"])
    assert r.exit_code == 2 and "give -o FOLDER" in r.stderr


def test_tables_export_refuses_existing_files(annotated: str, tmp_path: Path) -> None:
    out = tmp_path / "t"
    assert _invoke(["export", annotated, "--format", "tables", "-o", str(out)]).exit_code == 0
    assert sorted(p.name for p in out.iterdir()) == [
        "deployment.csv",
        "measurements.csv",
        "truth.csv",
    ]
    r = _invoke(["export", annotated, "--format", "tables", "-o", str(out)])
    assert r.exit_code == 1 and "already exists; use --force" in r.stderr
    r = _invoke(
        ["export", annotated, "--format", "tables", "--frame", "enu", "-o", str(out), "--force"]
    )
    assert r.exit_code == 0
    head = (out / "deployment.csv").read_text().splitlines()[0].split(",")
    assert head[:4] == ["dl_prs_id", "e_m", "n_m", "u_m"]


# --------------------------------------------------------------------------------------------
# the format follows the output's name
# --------------------------------------------------------------------------------------------
def test_format_from_the_extension(annotated: str, tmp_path: Path) -> None:
    gj, kml, csv_out = tmp_path / "track.geojson", tmp_path / "track.kml", tmp_path / "t.csv"
    for out in (gj, kml, csv_out):
        r = _invoke(["export", annotated, "-o", str(out)])
        assert r.exit_code == 0, r.stderr
    assert json.loads(gj.read_text())["type"] == "FeatureCollection"
    assert ET.fromstring(kml.read_bytes()).tag == f"{KML}kml"
    assert csv_out.read_text().splitlines()[0].split(",") == list(CSV_COLUMNS)


def test_format_contradicting_the_extension_is_refused(annotated: str, tmp_path: Path) -> None:
    out = tmp_path / "track.geojson"
    r = _invoke(["export", annotated, "--format", "csv", "-o", str(out)])
    assert r.exit_code == 2
    assert "names a geojson file but --format is csv" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not out.exists()


# OGC KML 2.2 schema (ogckml22.xsd, OGC 07-147r2): the xsd:sequence of kml:StyleType, and of the
# ColorStyleType children (color, colorMode) followed by each style's own elements
KML_STYLE_SEQUENCE = [
    "IconStyle",
    "LabelStyle",
    "LineStyle",
    "PolyStyle",
    "BalloonStyle",
    "ListStyle",
]
KML_CHILD_SEQUENCE = {
    "IconStyle": ["color", "colorMode", "scale", "heading", "Icon", "hotSpot"],
    "LineStyle": ["color", "colorMode", "width"],
}


def _in_sequence(children: list[str], sequence: list[str]) -> bool:
    pos = [sequence.index(c) for c in children]  # ValueError: an element the type does not have
    return pos == sorted(pos)


def test_kml_styles_follow_the_xsd_sequence(annotated: str) -> None:
    tree = to_kml(read_tracks(annotated), ())
    styles = list(tree.iter(f"{KML}Style"))
    assert styles
    for st in styles:
        names = [c.tag.removeprefix(KML) for c in st]
        assert names == ["IconStyle", "LineStyle"]
        assert _in_sequence(names, KML_STYLE_SEQUENCE), names
        for child in st:
            name = child.tag.removeprefix(KML)
            sub = [c.tag.removeprefix(KML) for c in child]
            assert _in_sequence(sub, KML_CHILD_SEQUENCE[name]), (name, sub)


def test_the_sequence_check_catches_the_old_order() -> None:
    assert not _in_sequence(["LineStyle", "IconStyle"], KML_STYLE_SEQUENCE)


# --------------------------------------------------------------------------------------------
# Parquet
# --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def gated(tmp_path_factory: pytest.TempPathFactory) -> str:
    """A denoised log where a tight plausibility gate leaves some windows unsolved (NaN cells)."""
    d = tmp_path_factory.mktemp("gated")
    log = str(d / "run.mcap")
    r = _invoke(["simulate", "--windows", str(N_WINDOWS), "--gnbs", "6", "--seed", "4", "-o", log])
    assert r.exit_code == 0, r.stderr
    r = _invoke(["denoise", log, "--gate-m", "30"])
    assert r.exit_code == 0, r.stderr
    return log


@pytest.mark.parametrize("which", ["annotated", "gated"])
def test_parquet_matches_the_csv_export(
    which: str, request: pytest.FixtureRequest, tmp_path: Path
) -> None:
    pq = pytest.importorskip("pyarrow.parquet")
    pa = pytest.importorskip("pyarrow")
    log = request.getfixturevalue(which)
    out = tmp_path / "track.parquet"
    r = _invoke(["export", log, "-o", str(out)])  # format from the extension
    assert r.exit_code == 0, r.stderr
    assert f"rows -> {out}" in r.stderr
    table = pq.read_table(out)
    assert table.column_names == list(CSV_COLUMNS)
    types = dict(zip(table.column_names, table.schema.types, strict=True))
    assert types["t_ns"] == types["window_id"] == types["n_gnbs_used"] == pa.int64()
    assert types["chain_id"] == types["status"] == types["time_utc"] == pa.string()
    assert types["e_m"] == types["err_h_m"] == types["truth_lat_deg"] == pa.float64()
    r = _invoke(["export", log, "--format", "csv"])
    assert r.exit_code == 0, r.stderr
    rows = list(csv.DictReader(io.StringIO(r.stdout)))
    got = table.to_pylist()
    assert len(got) == len(rows) == 2 * N_WINDOWS
    nulls = 0
    for want, have in zip(rows, got, strict=True):
        for col in CSV_COLUMNS:
            cell, v = want[col], have[col]
            if cell == "":
                assert v is None, (col, v)
                nulls += 1
            elif types[col] == pa.int64():
                assert v == int(cell), col
            elif types[col] == pa.float64():
                assert v == float(cell), col  # CSV holds repr(float): exact
            else:
                assert v == cell, col
    if which == "gated":
        assert nulls > 0  # unsolved windows: null positions and errors, as empty CSV cells
        assert any(row["status"] == "outside_gate" for row in rows)


def test_parquet_streams_row_groups(annotated: str, tmp_path: Path) -> None:
    pq = pytest.importorskip("pyarrow.parquet")
    from tdoa_cli.interop.export import write_parquet

    out = tmp_path / "t.parquet"
    n = write_parquet(read_tracks(annotated), str(out), row_group_rows=4)
    meta = pq.ParquetFile(out).metadata
    sizes = [meta.row_group(i).num_rows for i in range(meta.num_row_groups)]
    # one chain per group, at most 4 rows each: 15 windows -> 4+4+4+3 per chain
    assert sizes == [4, 4, 4, 3] * 2 and n == sum(sizes) == 2 * N_WINDOWS
    with pytest.raises(ConfigError, match="row_group_rows"):
        write_parquet(read_tracks(annotated), str(tmp_path / "u.parquet"), row_group_rows=0)


def test_parquet_refuses_stdout_and_existing_files(annotated: str, tmp_path: Path) -> None:
    pytest.importorskip("pyarrow")
    r = _invoke(["export", annotated, "--format", "parquet", "-o", "-"])
    assert r.exit_code == 2 and "give -o FILE.parquet" in r.stderr
    out = tmp_path / "x.parquet"
    out.write_bytes(b"keep")
    r = _invoke(["export", annotated, "-o", str(out)])
    assert r.exit_code != 0 and out.read_bytes() == b"keep"
    assert len(r.stderr.strip().splitlines()) == 1


def test_parquet_without_pyarrow_names_the_extra(
    annotated: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import sys

    monkeypatch.setitem(sys.modules, "pyarrow", None)  # import pyarrow -> ImportError
    monkeypatch.setitem(sys.modules, "pyarrow.parquet", None)
    out = tmp_path / "x.parquet"
    r = _invoke(["export", annotated, "-o", str(out)])
    assert r.exit_code != 0 and not out.exists()
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and 'pip install "tdoa-cli[parquet]"' in lines[0], lines
    assert "Traceback" not in r.output
