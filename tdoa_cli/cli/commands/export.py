"""``tdoa export``: a log's tracks as CSV / GeoJSON / KML, or its inputs as tables."""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import TextIO

import click

from tdoa_cli.cli.tools import Progress, check_output, say
from tdoa_cli.errors import ConfigError


@click.command(
    "export", short_help="Export tracks as CSV, GeoJSON or KML, or the inputs as tables."
)
@click.argument("file", metavar="FILE|-")
@click.option(
    "--format",
    "fmt",
    type=click.Choice(["csv", "parquet", "geojson", "kml", "tables"]),
    default=None,
    help="[default: from the -o extension (.csv, .parquet, .geojson/.json, .kml), else csv; a --format that contradicts the extension is refused] csv: one row per chain and window (units in column names); parquet: the csv columns typed (int64 t_ns, float64 metres, string chain_id; unknown = null), needs the parquet extra (pyarrow); geojson (RFC 7946) and kml (Google Earth gx:Track): tracks with per-point times, need a WGS-84 origin; tables: the measurement / deployment / truth tables `tdoa import` reads (-o names a folder).",
)
@click.option(
    "--chain",
    "chains",
    multiple=True,
    metavar="NAME",
    help="Chain to export (repeatable).  [default: every chain in the log]",
)
@click.option(
    "-o",
    "--output",
    default="-",
    show_default=True,
    metavar="FILE|-",
    help="Output file (- for stdout); a folder for --format tables.",
)
@click.option("--force", is_flag=True, help="Overwrite an existing output.")
@click.option("--no-gnbs", is_flag=True, help="GeoJSON / KML: leave out the gNB sites.")
@click.option(
    "--geoid-height-m",
    type=float,
    default=0.0,
    show_default=True,
    help="KML: geoid height N above the WGS-84 ellipsoid at the site [m]; KML altitude = h - N (mean sea level). GeoJSON keeps ellipsoidal heights (RFC 7946).",
)
@click.option(
    "--frame",
    type=click.Choice(["auto", "wgs84", "enu"]),
    default="auto",
    show_default=True,
    help="--format tables: positions as lat/lon/h or e/n/u (auto: WGS-84 when the log has an origin).",
)
def export_command(
    file: str,
    fmt: str | None,
    chains: tuple[str, ...],
    output: str,
    force: bool,
    no_gnbs: bool,
    geoid_height_m: float,
    frame: str,
) -> None:
    """Export each chain's estimates, the truth and the gNB sites; or the log's inputs as tables.

    The tracks are for QGIS, Google Earth, pandas or MATLAB.

    \b
    Examples:
      tdoa export run.mcap --chain ages -o ages.csv
      tdoa export run.mcap -o track.parquet
      tdoa export run.mcap --format geojson -o run.geojson
      tdoa export run.mcap --format kml --geoid-height-m 47.5 -o run.kml
      tdoa simulate -o - | tdoa denoise - -f ages -o - | tdoa export - --format csv
      tdoa export run.mcap --format tables -o run-tables/
    """  # noqa: D301 (click's \b keeps the examples' lines)
    from tdoa_cli.interop import export as ex

    fmt = format_for_output(fmt, output)
    if fmt == "tables":
        if output == "-":
            raise ConfigError("--format tables writes a folder of tables: give -o FOLDER")
        with Progress("export") as bar:
            res = ex.write_tables(file, output, frame=frame, force=force, progress=bar)
        o = res.origin
        hint = (
            f" --origin {o.latitude_deg!r},{o.longitude_deg!r},{o.height_m!r}"
            if o is not None and res.frame == "wgs84"
            else ""
        )
        say(
            f"{res.windows} windows -> {res.instances} instances, {res.rows} measurement rows, "
            f"{res.truth_rows} truth rows in {output} ({res.kind}, {res.frame}); import back with: "
            f"tdoa import {res.files[0]} -d {res.files[1]}"
            + (f" -t {res.files[2]}" if len(res.files) > 2 else "")
            + hint
            + " -o OUT.mcap"
        )
        return
    check_output(output, force=force)
    with Progress("export") as bar:
        tracks = ex.read_tracks(file, progress=bar)
    if fmt == "csv":
        from tdoa_cli.cli.tools import emit_rows

        rows = ex.csv_rows(tracks, chains)
        emit_rows("csv", list(ex.CSV_COLUMNS), rows, output=output, force=force)
        n = len(rows)
    elif fmt == "parquet":
        n = ex.write_parquet(tracks, output, chains, force=force)
    elif fmt == "geojson":
        obj = ex.to_geojson(tracks, chains, gnbs=not no_gnbs)
        _write_text(output, force, lambda fh: ex.write_geojson(obj, fh))
        n = len(obj["features"])
    else:
        tree = ex.to_kml(tracks, chains, gnbs=not no_gnbs, geoid_height_m=geoid_height_m)
        _write_text(output, force, lambda fh: ex.write_kml(tree, fh))
        n = sum(1 for _ in tree.iter("{http://www.opengis.net/kml/2.2}Placemark"))
    what = {"csv": "rows", "parquet": "rows", "geojson": "features", "kml": "placemarks"}[fmt]
    if output != "-":
        say(f"{n} {what} -> {output}")


#: file extension -> the --format it names
EXTENSION_FORMATS = {
    ".csv": "csv",
    ".parquet": "parquet",
    ".geojson": "geojson",
    ".json": "geojson",
    ".kml": "kml",
}


def format_for_output(fmt: str | None, output: str) -> str:
    """Return the export format: ``fmt`` when given, else the one ``output``'s extension names.

    csv for stdout or another extension. A ``fmt`` that contradicts a known extension is a
    one-line ``ConfigError``: the file would not hold what its name says.
    """
    from pathlib import Path

    named = EXTENSION_FORMATS.get(Path(output).suffix.lower()) if output != "-" else None
    if fmt is None:
        return named or "csv"
    if named is not None and named != fmt:
        raise ConfigError(
            f"-o {output} names a {named} file but --format is {fmt}: "
            f"rename the output or drop --format"
        )
    return fmt


def _write_text(output: str, force: bool, fn: Callable[[TextIO], None]) -> None:
    if output == "-":
        fn(sys.stdout)
        sys.stdout.flush()
        return
    from tdoa_cli.io.textout import atomic_text

    with atomic_text(output, force=force) as fh:
        fn(fh)


COMMAND = export_command
