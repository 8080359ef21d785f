"""Why the RSTD tracker is further from its posterior CRB than TOA (issue 16; docs/tracking.md).

``python benchmarks/experiments/rstd_efficiency.py [--windows 2000] [--seeds 1 2 3]
[--turn-rate-deg-s 45] [SCENARIO]`` (the turn rate: ``SimConfig.max_turn_rate_deg_s``)

For each seed, the same simulated flight (same channel, same truth) as RSTD and as TOA, tracked
with the default CV tracker, and the RSTD flight again with one thing changed at a time:

* ``gate off``: no innovation gating (is the gate rejecting good measurements?);
* ``oracle lin``: the EKF's measurement model linearised at the true position instead of the
  prediction (the bound's linearisation): what is left is the filter, not the linearisation;
* ``at truth``: the measurement errors at the truth against the ``R`` the tracker uses, as the
  mean of ``e^T R^-1 e / n`` (1 when ``R`` is right).

Printed per variant: RMSE / RMS PCRB (windows after the first 10), mean NEES, the same ratio
over the windows where the bound is largest (top 10 %) and over the others, and over the
windows whose latest instance is flown in a turn-back (the simulator's turns fly at exactly
45 deg/s: the truth's heading step into that instance at that rate) and the others.
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

from tdoa_cli.estimation import track
from tdoa_cli.estimation.pipeline import PipelineConfig, prepare
from tdoa_cli.sim.simulator import Simulation, scenario_config

FloatArray = Any


class _OracleTracker(track.Tracker):
    """The tracker with its measurement model linearised at the true position (an experiment)."""

    truth: FloatArray  # [B*K, 3] of the current batch, in instance order
    pos: int

    def _step(self, *args: Any) -> int:
        self.here = self.truth[self.pos]
        self.pos += 1
        return super()._step(*args)

    def _gate(
        self,
        meas: Any,
        w: Any,
        gthr: Any,
        sdv: Any,
        n_use: int,
        ref: int,
        ref_var: float,
        wsum: float,
        out: Any,
        w4: Any = None,
    ) -> int:
        assert self._lin is not None
        xs = np.concatenate([self.here, np.zeros(3)])
        g = self._lin.one(xs, meas, ref)
        # z - h(x) ~ z - h(p*) - H (x - p*)
        g[:, 3] -= g[:, :3] @ (self.xa[0, :3] - self.here)
        self.counts.measurements += n_use
        np.dot((g * w[:, None]).T, g, out=out[0])
        if ref_var > 0:
            s = w.dot(g)
            out[0] -= s[:, None] * (s[None, :] / (1.0 / ref_var + wsum))
        return n_use


TURN_RATE_DEG_S = [45.0]  # SimConfig.max_turn_rate_deg_s (the default; --turn-rate-deg-s)


def _flight(scenario: str, windows: int, seed: int, kind: str) -> list[Any]:
    sim = Simulation(
        scenario_config(
            scenario,
            n_windows=windows,
            seed=seed,
            kind=kind,
            max_turn_rate_deg_s=TURN_RATE_DEG_S[0],
        )
    )
    cfg = PipelineConfig()
    out = []
    for batch in sim.batches():
        out.append((sim.deployment, batch, prepare(batch, sim.deployment, cfg), cfg))
    return out


def _track(batches: list[Any], variant: str) -> dict[str, float]:
    tr: track.Tracker | None = None
    err, bnd, nees, vel = [], [], [], []
    for dep, batch, prep, cfg in batches:
        if tr is None:
            conf = track.TrackConfig(
                gate_probability=1 - 1e-15 if variant == "gate off" else track.GATE_PROBABILITY
            )
            cls = _OracleTracker if variant == "oracle lin" else track.Tracker
            tr = cls(dep.positions_m, batch.kind, conf, {**cfg.geometry_kwargs(dep)})
            tr.use_fast = variant != "oracle lin"  # the oracle replaces the general _gate
        if isinstance(tr, _OracleTracker):
            tr.truth, tr.pos = batch.truth_pos_m.reshape(-1, 3), 0
        fx, pcrb = tr.run(
            prep.meas_m, prep.var_m2, prep.valid, batch.t_ns, batch.ref, None, batch.truth_pos_m
        )
        e = fx.position_m - batch.truth_pos_m[:, -1]
        err.append(e)
        v2 = batch.truth_vel_mps[:, -2:]  # the heading step into the latest instance
        step = np.abs(
            np.angle(
                np.exp(
                    1j
                    * (np.arctan2(v2[:, 1, 1], v2[:, 1, 0]) - np.arctan2(v2[:, 0, 1], v2[:, 0, 0]))
                )
            )
        )
        vel.append(step / np.diff(batch.t_s[:, -2:], axis=1)[:, 0])
        bnd.append(pcrb)
        nees.append(np.einsum("bi,bij,bj->b", e, np.linalg.inv(fx.covariance_m2), e))
    e = np.concatenate(err)[10:]
    b = np.concatenate(bnd)[10:]
    n = np.concatenate(nees)[10:]
    e2 = np.sum(e * e, axis=1)
    big = b >= np.quantile(b, 0.9)
    rate = np.concatenate(vel)
    # the simulator's turn-backs fly at exactly max_turn_rate_deg_s (its summary's test)
    turning = np.abs(rate - np.radians(TURN_RATE_DEG_S[0])) < 1e-6
    turn = turning[10:]
    return {
        "rmse_m": float(np.sqrt(e2.mean())),
        "pcrb_m": float(np.sqrt(np.mean(b * b))),
        "ratio": float(np.sqrt(e2.mean() / np.mean(b * b))),
        "nees": float(n.mean()),
        "ratio_top10": float(np.sqrt(e2[big].mean() / np.mean(b[big] ** 2))),
        "ratio_rest": float(np.sqrt(e2[~big].mean() / np.mean(b[~big] ** 2))),
        "gated": float(tr.counts.gated) if tr else 0.0,
        "ratio_turn": float(np.sqrt(e2[turn].mean() / np.mean(b[turn] ** 2))),
        "ratio_straight": float(np.sqrt(e2[~turn].mean() / np.mean(b[~turn] ** 2))),
        "turn_share": float(turn.mean()),
        "turn_err_share": float(e2[turn].sum() / e2.sum()),
    }


def _at_truth(batches: list[Any]) -> float:
    """Mean ``e^T R^-1 e / n`` of the RSTD errors at the truth with the tracker's ``R``."""
    q, n = 0.0, 0
    for dep, batch, prep, _ in batches:
        a = dep.positions_m
        tru = batch.truth_pos_m  # [B,K,3]
        d = np.linalg.norm(tru[:, :, None, :] - a[None, None], axis=3)  # [B,K,N]
        rows = np.arange(len(batch))
        dref = d[rows, :, batch.ref]
        e = prep.meas_m - (d - dref[..., None])
        var = prep.var_m2
        vref = var[rows, :, batch.ref]
        for bi in range(len(batch)):
            for ki in range(batch.shape[1]):
                use = prep.valid[bi, ki].copy()
                use[batch.ref[bi]] = False
                use &= np.isfinite(e[bi, ki])
                if use.sum() < 1:
                    continue
                r = np.diag(var[bi, ki, use]) + vref[bi, ki]
                ee = e[bi, ki, use]
                q += float(ee @ np.linalg.solve(r, ee))
                n += int(use.sum())
    return q / n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("scenario", nargs="?", default="paper-30m-90kmh")
    ap.add_argument("--windows", type=int, default=2000)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--turn-rate-deg-s", type=float, default=45.0)
    a = ap.parse_args()
    TURN_RATE_DEG_S[0] = a.turn_rate_deg_s
    for seed in a.seeds:
        rstd = _flight(a.scenario, a.windows, seed, "rstd")
        toa = _flight(a.scenario, a.windows, seed, "toa")
        print(f"seed {seed}: RSTD e^T R^-1 e / n at the truth = {_at_truth(rstd):.3f}")
        for name, batches, variant in (
            ("toa", toa, "default"),
            ("rstd", rstd, "default"),
            ("rstd", rstd, "gate off"),
            ("rstd", rstd, "oracle lin"),
        ):
            r = _track(batches, variant)
            print(
                f"  {name:4s} {variant:10s} RMSE {r['rmse_m']:.3f} m PCRB {r['pcrb_m']:.3f} m "
                f"ratio {r['ratio']:.2f} (top-10% bound {r['ratio_top10']:.2f}, rest "
                f"{r['ratio_rest']:.2f}) NEES {r['nees']:.2f} gated {r['gated']:.0f}; turns "
                f"{r['ratio_turn']:.2f}, straight {r['ratio_straight']:.2f} (turn windows "
                f"{100 * r['turn_share']:.0f} %, {100 * r['turn_err_share']:.0f} % of the squared "
                "error)",
                flush=True,
            )


if __name__ == "__main__":
    main()
