"""`tdoa denoise`: annotation end to end (records kept, chains, baseline, errors, Foxglove)."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from click.testing import CliRunner
from conftest import toy_batch, toy_deployment
from mcap.reader import make_reader

from tdoa_cli.cli.main import main
from tdoa_cli.estimation.pipeline import BASELINE, PipelineConfig, prepare, run_chain
from tdoa_cli.io.logio import OutputLog
from tdoa_cli.io.writelog import simulate_to_log, write_log
from tdoa_cli.sim.simulator import Simulation, config_from_dict


def sim_log(path: Path, **opts: object) -> Path:
    scenario = opts.pop("scenario", None)
    cfg = config_from_dict({"n_windows": 60, **opts}, scenario=scenario)  # type: ignore[arg-type]
    simulate_to_log(Simulation(cfg), str(path), scenario=scenario)  # type: ignore[arg-type]
    return path


def invoke(*args: str) -> tuple[int, str, str]:
    r = CliRunner().invoke(main, list(args))
    return r.exit_code, r.stdout, r.stderr


def records(
    path: Path,
) -> tuple[list[tuple[object, ...]], list[tuple[object, ...]], list[tuple[object, ...]]]:
    with open(path, "rb") as f:
        r = make_reader(f)
        msgs = [
            (c.topic, s.name if s else "", m.log_time, m.publish_time, m.data)
            for s, c, m in r.iter_messages(log_time_order=False)
        ]
        meta = [(m.name, tuple(sorted(m.metadata.items()))) for m in r.iter_metadata()]
        att = [(a.name, a.data) for a in r.iter_attachments()]
    return msgs, meta, att


def by_topic(path: Path) -> dict[str, list[dict[str, object]]]:
    out: dict[str, list[dict[str, object]]] = {}
    with open(path, "rb") as f:
        for _s, c, m in make_reader(f).iter_messages():
            out.setdefault(c.topic, []).append(json.loads(m.data))
    return out


def test_in_place_annotation_keeps_every_original_record(tmp_path: Path) -> None:
    p = sim_log(tmp_path / "run.mcap")
    before = records(p)
    code, _, err = invoke("denoise", str(p), "--filter", "ages", "--alpha", "0.8")
    assert code == 0, err
    after = records(p)
    for kind_before, kind_after in zip(before, after, strict=True):
        missing = [r for r in kind_before if r not in kind_after]
        assert not missing
    topics = {t for t, *_ in after[0]}
    assert {
        "/tdoa/estimate/ages",
        "/tdoa/estimate/latest",
        "/tdoa/error/ages",
        "/foxglove/pose/ages",
        "/foxglove/pose/truth",
        "/foxglove/fix/ages",
    } <= topics
    meta = dict(after[1])
    assert "tdoa.denoise" in meta and "tdoa.simulate" in meta
    d = dict(meta["tdoa.denoise"])
    assert "ages(alpha=0.8)" in d["chains"] and d["input_sha256"] and d["tdoa_version"]


def test_piped_two_chain_example_holds_both_chains_and_baseline(tmp_path: Path) -> None:
    src = sim_log(tmp_path / "run.mcap")
    both = tmp_path / "both.mcap"
    p1 = subprocess.Popen(
        [sys.executable, "-m", "tdoa_cli", "denoise", str(src), "--filter", "ages", "-o", "-"],
        stdout=subprocess.PIPE,
    )
    p2 = subprocess.run(
        [sys.executable, "-m", "tdoa_cli", "denoise", "-", "--filter", "es", "-o", str(both)],
        stdin=p1.stdout,
        capture_output=True,
        check=False,
    )
    assert p1.stdout is not None
    p1.stdout.close()
    assert p1.wait() == 0 and p2.returncode == 0, p2.stderr
    t = by_topic(both)
    for chain in ("latest", "ages", "es"):
        assert len(t[f"/tdoa/estimate/{chain}"]) == 60
    assert len(t["/tdoa/estimate/latest"]) == 60  # the baseline is not duplicated by the second run
    src_msgs = records(src)[0]
    out_msgs = records(both)[0]
    assert all(m in out_msgs for m in src_msgs)


def test_chain_name_conflict_is_an_error(tmp_path: Path) -> None:
    p = sim_log(tmp_path / "run.mcap")
    assert invoke("denoise", str(p), "-f", "ages")[0] == 0
    before = p.read_bytes()
    code, _, err = invoke("denoise", str(p), "-f", "ages")
    assert code == 2 and "--name" in err and err.count("\n") == 1
    assert p.read_bytes() == before
    assert invoke("denoise", str(p), "-f", "ages:alpha=0.5", "--name", "ages05")[0] == 0
    assert "/tdoa/estimate/ages05" in by_topic(p)


def test_ages_lowers_mean_error_on_a_paper_preset(tmp_path: Path) -> None:
    p = sim_log(tmp_path / "run.mcap", scenario="paper-30m-50kmh", n_windows=400, seed=11)
    assert invoke("denoise", str(p), "-f", "ages")[0] == 0
    t = by_topic(p)
    e = {
        c: np.array([m["err_3d_m"] for m in t[f"/tdoa/estimate/{c}"]], dtype=float)
        for c in ("ages", "latest")
    }
    assert np.nanmean(e["ages"]) < 0.9 * np.nanmean(e["latest"])


def test_recorded_errors_match_an_independent_recomputation(tmp_path: Path) -> None:
    p = sim_log(tmp_path / "run.mcap", kind="rstd", n_windows=50)
    assert invoke("denoise", str(p), "-f", "median")[0] == 0
    t = by_topic(p)
    truth = {m["window_id"]: np.array(m["position_m"][-3:]) for m in t["/tdoa/truth"]}
    n = 0
    for m in t["/tdoa/estimate/median"]:
        if "position_m" not in m:  # unsolved
            continue
        d = np.array(m["position_m"]) - truth[m["window_id"]]
        assert m["err_3d_m"] == pytest.approx(np.linalg.norm(d), abs=1e-9)
        assert m["err_h_m"] == pytest.approx(np.hypot(d[0], d[1]), abs=1e-9)
        assert m["err_v_m"] == pytest.approx(abs(d[2]), abs=1e-9)
        n += 1
    assert n >= 45
    err_msgs = {m["window_id"]: m for m in t["/tdoa/error/median"]}
    assert all(
        err_msgs[m["window_id"]]["err_3d_m"] == m["err_3d_m"]
        for m in t["/tdoa/estimate/median"]
        if m["position_m"] is not None
    )


def test_every_written_message_validates_against_its_schema(tmp_path: Path) -> None:
    p = sim_log(tmp_path / "run.mcap", n_windows=20)
    out = tmp_path / "o.mcap"
    assert invoke("denoise", str(p), "-f", "kalman", "-o", str(out))[0] == 0
    names = set()
    with open(out, "rb") as f:
        for s, _c, m in make_reader(f).iter_messages():
            assert s is not None
            jsonschema.Draft202012Validator(json.loads(s.data)).validate(json.loads(m.data))
            names.add(s.name)
    assert {
        "tdoa.PositionEstimate",
        "tdoa.PositionError",
        "foxglove.PoseInFrame",
        "foxglove.LocationFix",
        "foxglove.SceneUpdate",
    } <= names


@pytest.mark.parametrize("kind", ["toa", "rstd"])
@pytest.mark.parametrize("solver", ["gn", "gd"])
def test_noise_free_windows_solve_to_the_truth(kind: str, solver: str) -> None:
    # a UAV above its gNBs, declared as the simulator does (one start instead of two: the
    # fixed-step descent from the mirror side below is what made this test slow)
    dep = replace(toy_deployment(8, seed=4), receiver_side="above")
    batch = toy_batch(dep, 30, 4, kind=kind, sigma_m=0.0)
    cfg = PipelineConfig(solver=solver)
    # the baseline only: a filter on noise-free values of a moving UAV lags (its fixes are not
    # the truth), so an AGES run here checked nothing and took half the time
    res = run_chain(batch, dep, BASELINE, cfg, prepare(batch, dep, cfg))
    assert res.fixes.solved.all()
    assert res.errors is not None
    assert np.nanmax(res.errors["err_3d_m"]) < 1e-3


def test_unsolvable_windows_are_results_exit_0(tmp_path: Path) -> None:
    dep = toy_deployment(5, seed=4)
    batch = toy_batch(dep, 10, 3)
    batch.valid[:4, -1, 1:] = False  # the latest instance of 4 windows has one gNB only
    src = tmp_path / "few.mcap"
    with OutputLog(src) as out:
        write_log(out, dep, [batch])
        out.commit()
    out = tmp_path / "o.mcap"
    code, _, err = invoke("denoise", str(src), "-f", "latest", "--name", "raw", "-o", str(out))
    assert code == 0, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "raw 6/10 solved (4 window(s) unsolved)" in lines[0]  # no note
    assert out.exists()


def test_stdin_needs_an_output_and_bad_filter_names(tmp_path: Path) -> None:
    code, _, err = invoke("denoise", "-")
    assert code == 2 and "-o" in err
    p = sim_log(tmp_path / "run.mcap", n_windows=5)
    code, _, err = invoke("denoise", str(p), "-f", "agess")
    assert code == 2 and "unknown filter" in err and "ages" in err
    code, _, err = invoke("denoise", str(p), "-f", "ages", "--alpha", "1.5")
    assert code == 2 and "alpha" in err and "(0, 1]" in err


def test_implausible_far_field_fixes_are_reported_unsolved() -> None:
    from tdoa_cli.estimation.solve import gate_radius_m
    from tdoa_cli.estimation.solve import reject_implausible as gate_fixes
    from tdoa_cli.model.batch import STATUS_FAILED, STATUS_OUTSIDE_GATE, Fixes

    dep = toy_deployment(6, seed=1)
    limit = gate_radius_m(dep.positions_m)
    xy = dep.positions_m[:, :2]
    radius = np.linalg.norm(xy - xy.mean(axis=0), axis=1).max()
    spread = np.ptp(dep.positions_m[:, 2])
    assert limit == pytest.approx(3.0 * max(radius, spread))  # scales with the site, no floor
    top = dep.positions_m[:, 2].max()
    pos = np.array(
        [[10.0, 5.0, 30.0], [limit * 2, 0.0, 30.0], [0.0, 0.0, top + 1.5 * limit], [np.nan] * 3]
    )
    fixes = Fixes(
        pos.copy(),
        np.ones((4, 3, 3)),
        np.zeros(4),
        np.ones(4, dtype=np.int64),
        np.zeros(4, dtype=np.int64),
        np.full(4, 6),
    )
    assert gate_fixes(fixes, dep.positions_m) == 3  # far, too high, and a NaN called converged
    np.testing.assert_array_equal(
        fixes.status, [0, STATUS_OUTSIDE_GATE, STATUS_OUTSIDE_GATE, STATUS_FAILED]
    )
    assert np.isnan(fixes.position_m[1]).all() and np.isnan(fixes.covariance_m2[2]).all()
    np.testing.assert_array_equal(fixes.position_m[0], pos[0])
    assert (
        gate_fixes(
            Fixes(
                pos.copy(),
                np.ones((4, 3, 3)),
                np.zeros(4),
                np.ones(4, dtype=np.int64),
                np.zeros(4, dtype=np.int64),
                np.full(4, 6),
            ),
            dep.positions_m,
            1e6,
        )
        == 1  # only the NaN one
    )


def test_lmf_ranging_model_and_its_deprecated_old_spelling(tmp_path: Path) -> None:
    src = sim_log(tmp_path / "in.mcap", n_windows=20, seed=5)

    def lmf_model(path: Path) -> str:
        meta = dict(records(path)[1])
        return dict(meta["tdoa.denoise"])["ranging_model"]

    new, old = tmp_path / "new.mcap", tmp_path / "old.mcap"
    code, _, err = invoke("denoise", str(src), "--lmf-ranging-model", "paper", "-o", str(new))
    assert code == 0, err
    assert "deprecated" not in err
    code, _, err = invoke("denoise", str(src), "--ranging-model", "paper", "-o", str(old))
    assert code == 0 and "deprecated: use --lmf-ranging-model" in err
    assert lmf_model(new) == lmf_model(old) == "paper"
    assert by_topic(new)["/tdoa/estimate/ages"] == by_topic(old)["/tdoa/estimate/ages"]
    code, _, err = invoke(
        "denoise", str(src), "--ranging-model", "paper", "--lmf-ranging-model", "textbook"
    )
    assert code == 2 and "once" in err
    help_text = invoke("denoise", "--help")[1]
    assert "--lmf-ranging-model" in help_text
    assert "--ranging-model" not in help_text.replace("--lmf-ranging-model", "")


def test_existing_output_without_force_is_exit_1_in_every_command(tmp_path: Path) -> None:
    src = sim_log(tmp_path / "in.mcap", n_windows=10, seed=2)
    assert invoke("denoise", str(src), "-f", "ages")[0] == 0
    taken = tmp_path / "taken"
    taken.write_text("keep me")
    for args in (
        ["simulate", "--windows", "3"],
        ["denoise", str(src)],
        ["report", str(src), "--bootstrap", "0"],
        ["export", str(src)],
        ["evaluate", "--runs", "4", "-k", "2", "-m", "ages", "--no-bounds"],
    ):
        code, _, err = invoke(*args, "-o", str(taken))
        assert code == 1 and "already exists; use --force" in err, (args, code, err)
        assert taken.read_text() == "keep me"
