"""Why the tracker and smoother are far above their posterior CRB at 20 m (issue 16).

``python benchmarks/experiments/low_altitude_bound.py [--scenario S] [--speed-kmh V]
[--runs 1000] [--seed 0] [--deployments N] [--variant V ...] [--trace FLIGHT] [OPT=VALUE ...]``
(OPT: a :class:`SimConfig` field given to every deployment's simulation; ``--trace FLIGHT``:
every window of that one flight with the default tracker, instead of the summary)

The flights are those of ``tdoa evaluate -k 5 -m track -m smooth --runs RUNS --seed SEED`` (the
study's deployments, flight length and stride, :func:`tdoa_cli.analysis.study.sim_config`); the
study's windows are every ``stride``-th, and the ratio is RMSE / RMS PCRB over the study's
windows where the bounds are local (the windows of the study's bound rows), as in ``evaluate``.

Variants (the tracker changed one thing at a time, on the same flights):

* ``default``: the CV tracker as ``evaluate`` runs it;
* ``gate off``: no innovation gating;
* ``oracle lin``: the measurement model linearised at the true position (the bound's);
* ``no proj``: no projection of the height onto the receiver side's bound;
* ``iekf``: the update iterated (Gauss-Newton on each instance's MAP, relinearised at the iterate;
  Bell & Cathey 1993);
* ``2nd``: the predicted range with its second-order term over the prior, ``tr(P_perp) / 2r``;
* ``qz3``, ``qz4``: the vertical white-acceleration PSD ``(a_z)^2 * 1 s`` with ``a_z`` = 3 or
  4 m/s^2 (PX4's ``MPC_ACC_DOWN_MAX``, ``MPC_ACC_UP_MAX``) instead of the horizontal one, in the
  tracker and in its bound.

``--speed-kmh V`` flies the scenario's altitude at another speed (with ``max_turn_rate_deg_s=R``:
turn-backs inside or beyond the tracker's motion model).

Printed: the measurement errors at the truth (LOS and NLOS links: share, mean, ``e^2 / var``),
the local windows and the vertical snapshot PEB; per variant, for track and smooth: the ratio,
RMSE, mean error, RMS bound, mean and median NEES, the vertical share of the squared error, the
share carried by the top 1 % and 5 % of windows, the gated measurements, the (re)starts, the
ratio over the turn-back windows and the others; for ``default`` also the flights with the
most squared error and the worst windows (error, bound, vertical PEB, NEES, gated links).
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from typing import Any

import numpy as np

from tdoa_cli.analysis import study
from tdoa_cli.estimation import bounds, track
from tdoa_cli.estimation.pipeline import PipelineConfig, position_bounds, prepare
from tdoa_cli.estimation.solve import height_limits
from tdoa_cli.sim.simulator import Simulation

FloatArray = Any
VARIANTS = ("default", "gate off", "oracle lin", "no proj", "iekf", "2nd", "qz3", "qz4")


class _Probe(track.Tracker):
    """The general-step tracker, recording each instance's gate decisions (an experiment).

    ``truth`` [I, 3] the true positions of the flight's instances in order; ``oracle``: the
    measurement model linearised there; ``project``: False skips the height projection.
    """

    truth: FloatArray
    oracle = False
    project = True
    mode = ""

    def start(self, truth: FloatArray, n: int) -> None:
        self.truth = truth
        self.pos = -1
        self.rejected = np.zeros((truth.shape[0], n), dtype=bool)
        self.seen = np.zeros((truth.shape[0], n), dtype=bool)
        self.nis = np.full(truth.shape[0], np.nan)

    def _step(self, *args: Any) -> int:
        self.pos += 1
        return super()._step(*args)

    def _fq_of(self, dt: float) -> Any:
        kt, ft, qs, pi = super()._fq_of(dt)
        if self.mode.startswith("qz"):  # vertical PSD (a_z)^2 * 1 s, a_z = 3 or 4 m/s^2
            f = np.ones(6)
            f[[2, 5]] = float(self.mode[2:]) / track.MULTIROTOR_ACCEL_MPS2
            qs = qs * f[None, :, None] * f[None, None, :]
        return kt, ft, qs, pi

    def _project(self) -> None:
        if self.project:
            super()._project()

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
        assert self._lin is not None and self.m == 1
        i = self.pos
        if self.oracle:
            here = self.truth[i]
            g = self._lin.one(np.concatenate([here, np.zeros(3)]), meas, ref)
            g[:, 3] -= g[:, :3] @ (self.xa[0, :3] - here)  # z - h(p*) - H (x - p*)
        else:
            g = self._lin.one(self.xa[0], meas, ref)
        nu2 = g[:, 3] ** 2
        h = g[:, :3]
        sd = ((h @ self.Pa[0, :3, :3]) * h).sum(axis=1) + sdv
        keep = (nu2 <= self.gate * sd) & (w > 0)
        self.seen[i] = w > 0
        self.nis[i] = float(np.sum(np.where(w > 0, nu2 / sd, 0.0)) / max(n_use, 1))
        self.rejected[i] = (w > 0) & ~keep
        n_keep = int(np.count_nonzero(keep))
        self.counts.measurements += n_use
        self.counts.gated += n_use - n_keep
        if n_keep:
            w = np.where(keep, w, 0.0)
            if self.mode == "2nd":  # the range's second-order term over the prior's spread
                d = self.xa[0, :3] - self.anchors
                r = np.sqrt((d * d).sum(axis=1))
                u = d / r[:, None]
                p3 = self.Pa[0, :3, :3]
                g[:, 3] -= (np.trace(p3) - np.einsum("ni,ij,nj->n", u, p3, u)) / (2 * r)
            if self.mode == "iekf":  # Gauss-Newton on the step's MAP (Bell & Cathey 1993)
                x0, p = self.xa[0], self.Pa[0]
                xi = x0
                for _ in range(10):
                    y = (g * w[:, None]).T @ g
                    dx = p[:, :3] @ np.linalg.solve(np.eye(3) + y[:3, :3] @ p[:3, :3], y[:3, 3])
                    xn = x0 + dx
                    if np.max(np.abs(xn[:3] - xi[:3])) < 1e-4:
                        break
                    xi = xn
                    g = self._lin.one(xi, meas, ref)
                    g[:, 3] -= g[:, :3] @ (x0[:3] - xi[:3])
            np.dot((g * w[:, None]).T, g, out=out[0])
        return n_keep


def _flight(cfg: study.StudyConfig, sc: study.Scenario, index: int) -> dict[str, Any]:
    sim = Simulation(study.sim_config(cfg, sc, index))
    dep = sim.deployment
    fl = study.concat_batches(list(sim.batches()))
    pc = cfg.pipeline
    prep = prepare(fl, dep, pc)
    used = np.arange(0, len(fl), cfg.effective_stride)
    # the windows of the study's bound rows (study._run_batch)
    took = fl.take(used)
    tprep = prepare(took, dep, pc)
    lo, hi = height_limits(dep.positions_m, pc.side_of(dep), pc.z_min_m, pc.z_max_m)
    sv = bounds.peb_vertical_m(position_bounds(took, dep, tprep).snapshot)
    z = took.truth_pos_m[:, -1, 2]
    local = (z - lo > study.LOCAL_BOUND_SIGMAS * sv) & (hi - z > study.LOCAL_BOUND_SIGMAS * sv)
    # windows whose latest instance is flown in a turn-back: the simulator turns at exactly
    # max_turn_rate_deg_s (the heading step into the latest instance at that rate)
    v2 = took.truth_vel_mps[:, -2:]
    hd = np.arctan2(v2[:, :, 1], v2[:, :, 0])
    rate = (
        np.abs(np.angle(np.exp(1j * (hd[:, 1] - hd[:, 0]))))
        / np.diff(took.t_s[:, -2:], axis=1)[:, 0]
    )
    turn = np.abs(rate - np.radians(sim.config.max_turn_rate_deg_s)) < 1e-6
    return {
        "dep": dep,
        "fl": fl,
        "prep": prep,
        "used": used,
        "local": local,
        "sv": sv,
        "pc": pc,
        "turn": turn,
    }


def _run(f: dict[str, Any], variant: str, smooth: bool) -> dict[str, Any]:
    dep, fl, prep, pc = f["dep"], f["fl"], f["prep"], f["pc"]
    conf = track.TrackConfig(
        gate_probability=1 - 1e-15 if variant == "gate off" else track.GATE_PROBABILITY
    )
    from tdoa_cli.estimation.pipeline import tracker_solver_kwargs

    tr = _Probe(dep.positions_m, fl.kind, conf, tracker_solver_kwargs(dep, pc), record=smooth)
    tr.use_fast = False
    tr.oracle = variant == "oracle lin"
    tr.project = variant != "no proj"
    tr.mode = variant
    b, k, n = fl.shape
    tr.start(fl.truth_pos_m.reshape(-1, 3), n)
    fx, pcrb = tr.run(prep.meas_m, prep.var_m2, prep.valid, fl.t_ns, fl.ref, None, fl.truth_pos_m)
    if smooth:
        fx, pcrb = track.smoothed_fixes(tr)
    u = f["used"]
    e = fx.position_m[u] - fl.truth_pos_m[u, -1]
    cov = fx.covariance_m2[u]
    ok = np.all(np.isfinite(e), axis=1)
    nees = np.full(u.size, np.nan)
    nees[ok] = np.einsum("bi,bij,bj->b", e[ok], np.linalg.inv(cov[ok]), e[ok])
    return {
        "e": e,
        "pcrb": pcrb[u],
        "nees": nees,
        "counts": tr.counts,
        "rejected": tr.rejected.reshape(b, k, n),
        "seen": tr.seen.reshape(b, k, n),
        "inits": tr.segment + 1,
        "nis": tr.nis.reshape(b, k),
    }


def _ratio(e: FloatArray, b: FloatArray, m: FloatArray) -> float:
    m = m & np.isfinite(b) & np.all(np.isfinite(e), axis=1)
    return float(np.sqrt(np.sum(e[m] ** 2) / m.sum() / np.mean(b[m] ** 2)))


def _trace(f: dict[str, Any]) -> None:
    """Print every window of one flight: truth, error, bound, vertical PEB, NEES, NIS, gating."""
    fl, dep = f["fl"], f["dep"]
    every = dict(f, used=np.arange(len(fl)))
    r = _run(every, "default", False)
    sv = bounds.peb_vertical_m(position_bounds(fl, dep, f["prep"]).snapshot)
    for w in range(len(fl)):
        e, p = r["e"][w], fl.truth_pos_m[w, -1]
        nis = r["nis"][w]
        nis_s = f"{np.nanmean(nis):5.2f}" if np.isfinite(nis).any() else "  nan"
        print(
            f"window {w:4d} truth ({p[0]:+7.1f}, {p[1]:+7.1f}) m err ({e[0]:+6.2f}, {e[1]:+6.2f}, "
            f"{e[2]:+6.2f}) m PCRB {r['pcrb'][w]:.2f} m vertical PEB {sv[w]:5.1f} m NEES "
            f"{r['nees'][w]:9.1f} mean nu^2/S {nis_s} gated {int(r['rejected'][w].sum()):3d}/"
            f"{int(r['seen'][w].sum())}{' study' if w % (f['used'][1] - f['used'][0]) == 0 else ''}"
        )


def main() -> None:
    """Run the experiment and print its figures."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scenario", default="paper-20m-90kmh")
    ap.add_argument("--runs", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--deployments", type=int, default=None, help="only the first N")
    ap.add_argument("--variant", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    ap.add_argument("--no-smooth", action="store_true")
    ap.add_argument("--speed-kmh", type=float, default=None, help="the scenario's at another speed")
    ap.add_argument(
        "--trace",
        type=int,
        default=None,
        help="print every window of this flight (default tracker)",
    )
    ap.add_argument("opts", nargs="*")
    a = ap.parse_args()
    sim_opts: dict[str, object] = {}
    for o in a.opts:
        key, val = o.split("=", 1)
        sim_opts[key] = val
        for conv in (int, float):
            try:
                sim_opts[key] = conv(val)
                break
            except ValueError:
                pass
    sc = next(s for s in study.paper_scenarios() if s.name == a.scenario)
    if a.speed_kmh is not None:
        sc = study.Scenario(f"{sc.altitude_m:g}m-{a.speed_kmh:g}kmh", sc.altitude_m, a.speed_kmh)
    cfg = study.StudyConfig(
        scenarios=(sc,), ks=(5,), runs=a.runs, seed=a.seed, sim_options=sim_opts
    )
    cfg = replace(cfg, pipeline=PipelineConfig())
    n_dep = cfg.effective_deployments if a.deployments is None else a.deployments
    if a.trace is not None:
        _trace(_flight(cfg, sc, a.trace))
        return
    flights = [_flight(cfg, sc, i) for i in range(n_dep)]
    # measurements at the truth (TOA: range minus the true distance), latest instance of the
    # study windows and every instance of the flight
    los_e, nlos_e, los_q, nlos_q, nlos_share = [], [], [], [], []
    for f in flights:
        fl, prep, dep = f["fl"], f["prep"], f["dep"]
        d = np.linalg.norm(fl.truth_pos_m[:, :, None, :] - dep.positions_m[None, None], axis=3)
        err = prep.meas_m - d
        ok = prep.valid & np.isfinite(err)
        los = fl.truth_los.astype(bool)
        q = err * err / prep.var_m2
        los_e.append(err[ok & los])
        nlos_e.append(err[ok & ~los])
        los_q.append(q[ok & los])
        nlos_q.append(q[ok & ~los])
        nlos_share.append(float(np.mean(~los[ok])))
    le, ne = np.concatenate(los_e), np.concatenate(nlos_e)
    print(
        f"{sc.name}, {n_dep} flights of {len(flights[0]['fl'])} windows (stride "
        f"{cfg.effective_stride}), sim {sim_opts or 'defaults'}: links NLOS "
        f"{100 * ne.size / (ne.size + le.size):.1f} % (per flight {min(nlos_share):.2f}-"
        f"{max(nlos_share):.2f}); error at the truth LOS mean {le.mean():+.3f} m, e^2/var "
        f"{np.concatenate(los_q).mean():.3f}; NLOS mean {ne.mean():+.3f} m, e^2/var "
        f"{np.concatenate(nlos_q).mean():.3f}"
    )
    nlos_all = float(
        np.mean([np.mean(~f["fl"].truth_los[f["used"]].astype(bool)) for f in flights])
    )
    local = np.concatenate([f["local"] for f in flights])
    z = np.concatenate([f["fl"].truth_pos_m[f["used"], -1, 2] for f in flights])
    sv = np.concatenate([f["sv"] for f in flights])
    turn = np.concatenate([f["turn"] for f in flights])
    dep_of = np.concatenate([np.full(f["used"].size, i) for i, f in enumerate(flights)])
    print(
        f"  local windows {local.sum()} / {local.size}; snapshot vertical PEB median "
        f"{np.median(sv):.2f} m (local {np.median(sv[local]):.2f}, non-local "
        f"{np.median(sv[~local]) if (~local).any() else float('nan'):.2f}); truth z "
        f"{z.min():.1f}-{z.max():.1f} m"
    )
    for variant in a.variant:
        for smooth in (False, True) if not a.no_smooth else (False,):
            rs = [_run(f, variant, smooth) for f in flights]
            e = np.concatenate([r["e"] for r in rs])
            b = np.concatenate([r["pcrb"] for r in rs])
            nees = np.concatenate([r["nees"] for r in rs])
            name = "smooth" if smooth else "track"
            fin = np.all(np.isfinite(e), axis=1)
            e2 = np.where(fin, np.sum(e * e, axis=1), 0.0)
            loc = local & fin
            e2l = e2[loc]
            order = np.sort(e2l)[::-1]
            top1 = order[: max(1, order.size // 100)].sum() / e2l.sum()
            top5 = order[: max(1, order.size // 20)].sum() / e2l.sum()
            vz = np.sum(e[loc, 2] ** 2) / e2l.sum()
            rmse = np.sqrt(e2l.mean())
            mean = np.sqrt(e2[loc]).mean()
            c = [r["counts"] for r in rs]
            rej = sum(int(r["rejected"].sum()) for r in rs)
            seen = sum(int(r["seen"].sum()) for r in rs)
            print(
                f"  {name:6s} {variant:10s} RMSE/PCRB {_ratio(e, b, local):.2f} (RMSE "
                f"{rmse:.3f} m, mean {mean:.3f} m, RMS PCRB {np.sqrt(np.mean(b[loc] ** 2)):.3f} m)"
                f" all-window RMSE {np.sqrt(e2[fin].mean()):.3f} m; NEES mean "
                f"{np.nanmean(nees[local]):.2f} median {np.nanmedian(nees[local]):.2f}; vertical "
                f"share of e^2 {100 * vz:.0f} %; top 1 % / 5 % of windows carry "
                f"{100 * top1:.0f} / {100 * top5:.0f} % of e^2; gated {rej} / {seen}; "
                f"inits {sum(r['inits'] for r in rs)} (gap {sum(x.reinit_gap for x in c)}, "
                f"divergence {sum(x.reinit_divergence for x in c)})",
                flush=True,
            )
            print(
                f"    turn-back windows {100 * np.mean(turn[local]):.0f} % of the local ones, "
                f"{100 * e2[loc & turn].sum() / e2l.sum():.0f} % of e^2; ratio turns "
                f"{_ratio(e, b, local & turn):.2f}, straight {_ratio(e, b, local & ~turn):.2f}"
            )
            if variant == "default":
                per = np.array(
                    [e2[loc & (dep_of == i)].sum() / max(e2l.sum(), 1e-300) for i in range(n_dep)]
                )
                top = np.argsort(per)[::-1][:5]
                ratios = []
                for i in top:
                    m = local & (dep_of == i)
                    ratios.append(f"{i}: {100 * per[i]:.0f} % (ratio {_ratio(e, b, m):.2f})")
                print(f"    flights with most e^2 (local windows): {', '.join(ratios)}")
                rest = local & ~np.isin(dep_of, top[:3])
                print(f"    ratio without the top 3 flights: {_ratio(e, b, rest):.2f}")
                # the worst windows: vertical error, bound, rejected links there
                widx = np.flatnonzero(loc)[np.argsort(e2l)[::-1][:8]]
                for j in widx:
                    i = dep_of[j]
                    w = j - np.flatnonzero(dep_of == i)[0]
                    wi = flights[i]["used"][w]
                    r = rs[i]
                    print(
                        f"    window dep {i} #{wi}: err ({e[j, 0]:+.2f}, {e[j, 1]:+.2f}, "
                        f"{e[j, 2]:+.2f}) m, PCRB {b[j]:.2f} m, snapshot vertical PEB "
                        f"{sv[j]:.1f} m, NEES {nees[j]:.1f}, rejected links in its window "
                        f"{int(r['rejected'][wi].sum())} / {int(r['seen'][wi].sum())}, NLOS "
                        f"{100 * np.mean(~flights[i]['fl'].truth_los[wi].astype(bool)):.0f} %"
                    )
                # the NLOS share of the links over the flights' first excursion windows
                worst = np.flatnonzero(loc)[np.argsort(e2l)[::-1][: max(1, e2l.size // 100)]]
                share = [
                    np.mean(
                        ~flights[dep_of[j]]["fl"]
                        .truth_los[
                            flights[dep_of[j]]["used"][j - np.flatnonzero(dep_of == dep_of[j])[0]]
                        ]
                        .astype(bool)
                    )
                    for j in worst
                ]
                print(
                    f"    NLOS share of the links in the top 1 % windows {100 * np.mean(share):.0f} %"
                    f" (all study windows: {100 * nlos_all:.0f} %)"
                )


if __name__ == "__main__":
    main()
