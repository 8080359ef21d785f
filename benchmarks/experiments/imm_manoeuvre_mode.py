"""An IMM whose manoeuvre mode follows the simulated turn-backs, against the CV bound (issue 16).

``python benchmarks/experiments/imm_manoeuvre_mode.py [--scenario S] [--deployments N]
[--runs 1000] [--seed 0] [--accel-g A ...]``

The flights are those of ``tdoa evaluate -k 5 -m track -m smooth --runs RUNS --seed SEED`` (built
by ``low_altitude_bound._flight``: the study's deployments, flight length, stride and the windows
whose bounds are local). Each flight is tracked (and smoothed) by the default CV tracker, by the
default IMM (manoeuvre mode = the CV model's ``q``, 0.58 g), and by IMMs whose manoeuvre mode has
the white-acceleration PSD ``(A g)^2 * 1 s`` (cruise mode unchanged, 0.1 g). The simulated
turn-backs fly 45 deg/s, about 2 g at 90 km/h (docs/simulator.md), beyond a multirotor's 30 deg
lean; ``A = 2`` is the mode that matches them.

Every variant's RMSE is divided by the same reference: the RMS posterior CRB of the default CV
model over the same windows (the bound ``evaluate`` prints), so a lower ratio is a lower error,
not a looser bound. Printed per variant: RMSE, mean 3-D error, the reference bound, the ratio,
and the CPU seconds of the variant.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import low_altitude_bound as lab

from tdoa_cli.analysis import study
from tdoa_cli.estimation import track
from tdoa_cli.estimation.pipeline import PipelineConfig, tracker_solver_kwargs

G_MPS2 = 9.80665


def _run(f: dict[str, Any], conf: track.TrackConfig, smooth: bool) -> tuple[Any, Any]:
    dep, fl, prep, pc = f["dep"], f["fl"], f["prep"], f["pc"]
    tr = track.Tracker(
        dep.positions_m, fl.kind, conf, tracker_solver_kwargs(dep, pc), record=smooth
    )
    fx, pcrb = tr.run(prep.meas_m, prep.var_m2, prep.valid, fl.t_ns, fl.ref, None, fl.truth_pos_m)
    if smooth:
        fx, pcrb = track.smoothed_fixes(tr)
    u = f["used"]
    return fx.position_m[u] - fl.truth_pos_m[u, -1], pcrb[u]


def main() -> None:
    """Run the experiment and print its figures."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scenario", default="paper-20m-90kmh")
    ap.add_argument("--runs", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--deployments", type=int, default=None, help="only the first N")
    ap.add_argument("--accel-g", type=float, nargs="+", default=[2.0, 3.0])
    a = ap.parse_args()
    sc = next(s for s in study.paper_scenarios() if s.name == a.scenario)
    cfg = study.StudyConfig(scenarios=(sc,), ks=(5,), runs=a.runs, seed=a.seed, sim_options={})
    cfg = replace(cfg, pipeline=PipelineConfig())
    n_dep = cfg.effective_deployments if a.deployments is None else a.deployments
    flights = [lab._flight(cfg, sc, i) for i in range(n_dep)]
    local = np.concatenate([f["local"] for f in flights])
    cruise = track.CRUISE_ACCEL_MPS2**2 * track.MANOEUVRE_TIME_S
    variants = {"cv": track.TrackConfig(), "imm default": track.TrackConfig(motion_model="imm")}
    for acc in a.accel_g:
        variants[f"imm {acc:g} g"] = track.TrackConfig(
            motion_model="imm",
            imm_accel_psd_m2ps3=(cruise, (acc * G_MPS2) ** 2 * track.MANOEUVRE_TIME_S),
        )
    print(f"{sc.name}: {n_dep} flights, {local.sum()} local windows of {local.size}")
    for smooth in (False, True):
        ref = None
        for name, conf in variants.items():
            t0 = time.process_time()
            rs = [_run(f, conf, smooth) for f in flights]
            e = np.concatenate([r[0] for r in rs])
            if ref is None:  # the default CV model's bound: the one reference of every row
                ref = np.concatenate([r[1] for r in rs])
            m = local & np.all(np.isfinite(e), axis=1) & np.isfinite(ref)
            rmse = float(np.sqrt(np.sum(e[m] ** 2) / m.sum()))
            bound = float(np.sqrt(np.mean(ref[m] ** 2)))
            mean = float(np.mean(np.linalg.norm(e[m], axis=1)))
            print(
                f"  {'smooth' if smooth else 'track':6s} {name:12s} RMSE {rmse:.3f} m, mean "
                f"{mean:.3f} m, CV PCRB {bound:.3f} m, RMSE / PCRB {rmse / bound:.2f} "
                f"({time.process_time() - t0:.0f} CPU s)",
                flush=True,
            )


if __name__ == "__main__":
    main()
