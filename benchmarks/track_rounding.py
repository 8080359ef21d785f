"""How far this tracker's outputs are from another revision's, over the same prepared batches.

``python benchmarks/track_rounding.py LOG --against TRACK_PY [--models cv,imm]``: reads and
prepares every batch of ``LOG`` once, runs ``track`` and ``smooth`` of each motion model with this
``tdoa_cli/estimation/track.py`` and with ``TRACK_PY`` (another revision's file, e.g. ``git show
REV:tdoa_cli/estimation/track.py > /tmp/old_track.py``, loaded as a module of its own), and
prints per chain whether the counts, statuses and used counts are equal, and for the positions,
covariances, velocities and posterior-CRB values whether they are bit-identical, the largest
absolute and the largest element-wise relative difference (covariances also relative to the
entry's scale ``sqrt(C_ii C_jj)`` and velocities relative to the speed ``|dv| / |v|``, since an
off-diagonal entry or a velocity component can be near zero), and both CPU times.
docs/tracking.md (Speed) records the figures of the general-step change.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import load_module

from tdoa_cli.estimation import track
from tdoa_cli.estimation.pipeline import PipelineConfig, prepare, tracker_inputs
from tdoa_cli.io.logio import open_input
from tdoa_cli.io.stream import LogSummary, read_segments


def _run(mod: Any, batches: list[Any], cfg: PipelineConfig, est: str, model: str) -> Any:
    """The chain's outputs over all batches (concatenated), its counts and CPU seconds."""
    st = mod.TrackState(est, mod.config_for(model))
    t0 = time.process_time()

    def args(dep: Any, b: Any, prep: Any) -> tuple[Any, ...]:
        return tracker_inputs(b, dep, cfg, prep)

    if est == "smooth":
        for x in batches:
            st.prepass(*args(*x))
        st.finish()
    out = []
    for x in batches:
        f = st.fixes(*args(*x))
        out.append(
            (f.position_m, f.covariance_m2, f.velocity_mps, st.last_pcrb_m, f.status, f.n_used)
        )
    cpu = time.process_time() - t0
    return [np.concatenate([o[i] for o in out]) for i in range(6)], st.counts, cpu


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("log", type=Path)
    ap.add_argument("--against", type=Path, required=True)
    ap.add_argument("--models", default="cv,imm")
    a = ap.parse_args()
    cfg = PipelineConfig()
    batches = []
    with open_input(a.log) as log:
        for seg in read_segments(log, batch_windows=4096, summary=LogSummary(log.name)):
            assert seg.deployment is not None
            for b in seg.batches:
                batches.append((seg.deployment, b, prepare(b, seg.deployment, cfg)))
    other = load_module(a.against, "track_against")
    for est in ("track", "smooth"):
        for model in a.models.split(","):
            old, c_old, t_old = _run(other, batches, cfg, est, model)
            new, c_new, t_new = _run(track, batches, cfg, est, model)
            print(
                f"{est} {model}: CPU against {t_old:.2f} s, this {t_new:.2f} s; counts equal "
                f"{c_old.__dict__ == c_new.__dict__}, status equal "
                f"{np.array_equal(old[4], new[4])}, n_used equal {np.array_equal(old[5], new[5])}"
            )
            for name, x, y in zip(
                ("position", "covariance", "velocity", "pcrb"), old[:4], new[:4], strict=True
            ):
                ok = np.isfinite(x) & np.isfinite(y)
                d = np.abs(x - y)[ok]
                rel = d / np.maximum(np.abs(x[ok]), 1e-300)
                line = (
                    f"  {name}: finite where equal {np.array_equal(np.isfinite(x), np.isfinite(y))}"
                    f", bit-identical {np.array_equal(x[ok], y[ok])}, max abs "
                    f"{d.max() if d.size else 0.0:.2e}, max rel {rel.max() if rel.size else 0.0:.2e}"
                )
                if name == "covariance":  # against the entry's scale sqrt(C_ii C_jj)
                    row = np.isfinite(x).all(axis=(1, 2)) & np.isfinite(y).all(axis=(1, 2))
                    sd = np.sqrt(np.abs(np.diagonal(x[row], axis1=1, axis2=2)))
                    scale = np.maximum(sd[:, :, None] * sd[:, None, :], 1e-300)
                    dc = np.abs(x[row] - y[row]) / scale
                    line += f", max |dC_ij|/sqrt(C_ii C_jj) {dc.max() if dc.size else 0.0:.2e}"
                if name == "velocity":
                    row = np.isfinite(x).all(axis=1) & np.isfinite(y).all(axis=1)
                    sp = np.linalg.norm(x[row], axis=1)
                    dv = np.linalg.norm(x[row] - y[row], axis=1)
                    line += f", max |dv|/|v| {(dv / np.maximum(sp, 1e-300)).max():.2e}"
                print(line, flush=True)


if __name__ == "__main__":
    main()
