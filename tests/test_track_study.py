"""The flight methods in the study: ``-m track:model=imm``, and the posterior-CRB bound rows
``pcrb-<method>`` beside the tracker's rows (docs/tracking.md, "In the study")."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tdoa_cli.analysis import study as ev
from tdoa_cli.errors import ConfigError

SC30 = ev.paper_scenarios()[1]


def test_model_parameter_of_the_flight_methods() -> None:
    m = ev.parse_method("track:model=imm")
    assert m.id == "track-imm" and m.chain.motion_model == "imm"
    assert m.label.startswith("imm-cv2(")
    assert ev.parse_method("smooth:model=cv").id == "smooth-cv"
    assert ev.parse_method("track").chain.motion_model == "cv"
    for bad in ("track:model=ca", "track:q=3", "smooth+ages"):
        with pytest.raises(ConfigError):
            ev.parse_method(bad)


@pytest.fixture(scope="module")
def result() -> ev.StudyResult:
    cfg = ev.StudyConfig(
        scenarios=(SC30,),
        ks=(5,),
        methods=(ev.parse_method("track"), ev.parse_method("track:model=imm")),
        runs=40,
        deployments=4,
        n_boot=0,
        seed=5,
    )
    return ev.run_study(cfg)


def _row(res: ev.StudyResult, method: str) -> dict[str, object]:
    (row,) = [r for r in res.rows if r["method"] == method]
    return row


def test_pcrb_rows_sit_beside_the_tracker_rows(result: ev.StudyResult) -> None:
    for mid in ("track", "track-imm"):
        b = _row(result, "pcrb-" + mid)
        assert b["role"] == "bound" and b["statistic"] == "rmse"
        assert "posterior CRB" in str(b["label"])
        # the same windows as the other bound rows (where the height constraint cannot bind)
        assert b["n_runs"] == _row(result, "crb-snapshot")["n_runs"] > 0
        bound = result.errors[(SC30.name, "pcrb-" + mid, 5)]
        snap = result.errors[(SC30.name, "crb-snapshot", 5)]
        np.testing.assert_array_equal(np.isfinite(bound), np.isfinite(snap))
        # a bound of the CV model, not of the simulated flights: near the tracker's RMSE
        # (1.01 measured at 300 runs, docs/tracking.md), far from the window bounds
        ratio = float(_row(result, mid)["norm_rmse"]) / float(b["norm_err"])  # type: ignore[arg-type]
        assert math.isfinite(ratio) and 0.6 < ratio < 1.6, ratio
    # one bound for both motion models: the CV model's (computed by the one-mode fast path for
    # CV and by the stacked path for the IMM, so equal to rounding)
    np.testing.assert_allclose(
        result.errors[(SC30.name, "pcrb-track", 5)],
        result.errors[(SC30.name, "pcrb-track-imm", 5)],
        rtol=1e-12,
    )
