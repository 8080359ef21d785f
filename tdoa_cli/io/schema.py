"""The JSON Schemas in ``schemas/`` (package ``tdoa_cli.schemas``).

They are the single source of truth of the ``tdoa`` log format, registered verbatim as MCAP schema
data (encoding ``jsonschema``).

Topics of a ``tdoa`` log are named here too.
"""

from __future__ import annotations

import json
import math
from functools import cache
from importlib import resources
from pathlib import Path
from typing import Any

DEPLOYMENT = "tdoa.Deployment"
MEASUREMENT_WINDOW = "tdoa.MeasurementWindow"
GROUND_TRUTH = "tdoa.GroundTruth"
POSITION_ESTIMATE = "tdoa.PositionEstimate"
POSITION_ERROR = "tdoa.PositionError"
TDOA_SCHEMAS: tuple[str, ...] = (
    DEPLOYMENT,
    MEASUREMENT_WINDOW,
    GROUND_TRUTH,
    POSITION_ESTIMATE,
    POSITION_ERROR,
)

#: window ids and times in ns are signed 64-bit integers for every reader (numpy int64 columns)
_INT64_MIN, _INT64_MAX = -(1 << 63), (1 << 63) - 1


def estimate_time_ns(d: Any) -> int | float:
    """Return a PositionEstimate's time in ns, ``timestamp.sec * 1e9 + timestamp.nsec``.

    Each part is truncated to an integer, as the readers have always taken it; an infinite
    part is returned as that infinity, for :func:`range_error` to name.

    Raises
    ------
    KeyError, TypeError, ValueError
        The record has no readable time (missing, not a number, NaN).
    """
    parts = []
    for key in ("sec", "nsec"):
        v = d["timestamp"][key]
        if isinstance(v, float) and math.isinf(v):
            return v
        parts.append(int(v))
    return parts[0] * 1_000_000_000 + parts[1]


def range_error(what: str, v: float) -> str | None:
    """Return the end of the error line for a value a signed 64-bit integer cannot hold.

    ``what`` is ``window_id`` or ``time`` (ns); None when the value fits.
    """
    if _INT64_MIN <= v <= _INT64_MAX:
        return None
    if isinstance(v, int) and abs(v) >= 10**300:  # beyond float: not formattable with .3g
        shown = f"{'-' if v < 0 else ''}1e+{len(str(abs(v))) - 1}"
    else:
        shown = f"{v:.3g}"
    if what == "window_id":
        return f"window_id {shown} is out of range (a window's number: -2^63..2^63-1)"
    return (
        f"time {shown} ns is out of range (ns since 1970-01-01: -2^63..2^63-1, "
        "the years 1677 to 2262)"
    )


TOPIC_DEPLOYMENT = "/tdoa/deployment"
TOPIC_MEASUREMENTS = "/tdoa/measurements"
TOPIC_TRUTH = "/tdoa/truth"
TOPIC_ESTIMATE_PREFIX = "/tdoa/estimate/"
TOPIC_ERROR_PREFIX = "/tdoa/error/"
TOPIC_FOX_POSE_PREFIX = "/foxglove/pose/"
TOPIC_FOX_FIX_PREFIX = "/foxglove/fix/"
TOPIC_FOX_GNBS = "/foxglove/gnbs"
#: PosesInFrame trail per chain (and the truth): the last ``foxglove.TRAIL_POSES`` fixes
TOPIC_FOX_TRAIL_PREFIX = "/foxglove/trail/"
#: FrameTransform ``enu`` -> ``uav/<chain>`` (and ``uav/truth``) at every fix
TOPIC_FOX_TF = "/tf"
FRAME_ID = "enu"
#: the frame a chain's fixes locate: ``uav/<chain>`` (``uav/truth`` for the truth)
UAV_FRAME_PREFIX = "uav/"


def _source_dir() -> Path:
    return Path(__file__).resolve().parents[2] / "schemas"


@cache
def schema_bytes(name: str) -> bytes:
    """Return the schema file of ``name`` (``tdoa.X`` or ``foxglove.X``) as bytes, exactly as shipped."""
    rel = f"{name}.json" if name.startswith("tdoa.") else f"foxglove/{name}.json"
    try:
        res = resources.files("tdoa_cli.schemas").joinpath(rel)
        if res.is_file():
            return res.read_bytes()
    except (ModuleNotFoundError, FileNotFoundError):  # pragma: no cover - source tree fallback
        pass
    path = _source_dir() / rel
    if not path.is_file():
        raise KeyError(f"no schema file for {name!r}")
    return path.read_bytes()


@cache
def schema_dict(name: str) -> dict[str, Any]:
    """Return the schema of ``name`` (``tdoa.X`` or ``foxglove.X``) parsed from JSON."""
    out: dict[str, Any] = json.loads(schema_bytes(name))
    return out
