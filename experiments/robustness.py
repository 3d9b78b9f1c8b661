"""Robustness of both estimators to the simulator's faults (issue #6): a table fault x estimator.

For every fault and seed the same trial is simulated with and without the fault
(:mod:`fgtrack.simulation.faults`; everything else a seed draws is unchanged)
and both estimated; the table gives the position RMS after the skip with and
without the fault and their ratio (mean over seeds; the worst ratio too). The
out-of-reach fault is judged differently: the error while the hand is away is
reported as its maximum (bounded, not diverging), the RMS is taken outside the
excursion and its 2 s recovery, and the last column gives the largest error
from 2 s after the hand is back to the end of the trial.

Usage::

    python experiments/robustness.py                     # seeds 0-2, both estimators (minutes)
    python experiments/robustness.py --seeds 0 --estimators ekf
    python experiments/robustness.py --faults gap disturbance --json out.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass

import numpy as np

from common import ESTIMATORS, log, rms as _rms, run_estimator as estimate
from fgtrack.evaluation import evaluate, gap_oracle_error_mm
from fgtrack.models.constraints import MeasurementVolume
from fgtrack.simulation import SimulationOptions, simulate
from fgtrack.simulation.faults import FaultOptions

#: Seconds left out at the start of every trial (the filter's convergence).
SKIP_S = 5.0
#: Recovery time allowed after the hand is back within reach [s].
RECOVERY_S = 2.0


@dataclass(frozen=True)
class Scenario:
    """One fault as the issue states it, on a trial of its own length."""

    name: str
    faults: FaultOptions
    duration: float
    condition: int = 3
    #: For out-of-reach: (start, end) of the excursion, moves included.
    window: tuple | None = None


def scenarios(duration: float = 30.0) -> dict[str, Scenario]:
    """The issue's faults on a trial of ``duration`` s (out of reach: 20 s away, so at least 36 s)."""
    reach_start, reach_len = 5.0, 22.0          # 1 s out, 20 s away, 1 s back
    reach_duration = max(duration, reach_start + reach_len + RECOVERY_S + 7.0)
    return {
        "packet_loss": Scenario("packet_loss", FaultOptions(packet_loss=0.10), duration),
        "gap": Scenario("gap", FaultOptions(gap=(duration / 2, 2.0)), duration),
        "saturation": Scenario("saturation", FaultOptions(mag_range=50.0), duration),
        "out_of_reach": Scenario("out_of_reach", FaultOptions(out_of_reach=(reach_start, reach_len)),
                                 reach_duration, window=(reach_start, reach_start + reach_len)),
        "disturbance": Scenario("disturbance", FaultOptions(disturbance=(1, duration / 3, 10.0)), duration),
    }


def errors_mm(rec, est) -> tuple[np.ndarray, np.ndarray]:
    """Reference times and position errors [mm] after the skip (NaN where not covered)."""
    s = evaluate(rec, est, skip=SKIP_S).series
    return s.time, np.where(s.covered, s.pos_err_mm, np.nan)


def run_case(sc: Scenario, estimator: str, seed: int) -> dict:
    """Both trials of one seed, one estimator: the numbers of one table cell."""
    opts = SimulationOptions(condition=sc.condition, seed=seed, duration=sc.duration)
    clean = simulate(opts)
    faulty = simulate(SimulationOptions(condition=sc.condition, seed=seed, duration=sc.duration,
                                        faults=sc.faults))
    t0 = time.perf_counter()
    est_clean, est_fault = estimate(estimator, clean), estimate(estimator, faulty)
    seconds = time.perf_counter() - t0
    t, e0 = errors_mm(clean, est_clean)
    _, e1 = errors_mm(faulty, est_fault)
    finite = all(np.all(np.isfinite(getattr(est_fault, k))) for k in ("p_tb", "v_tb", "q_bt", "q_gb"))
    out = {"fault": sc.name, "estimator": estimator, "seed": seed, "finite": bool(finite), "seconds": seconds}
    if sc.window is None:
        out.update(rms_clean=_rms(e0), rms_fault=_rms(e1))
    else:
        start, back = sc.window
        keep = (t < start) | (t >= back + RECOVERY_S)
        away = (t >= start) & (t < back + RECOVERY_S)
        after = t >= back + RECOVERY_S
        volume = MeasurementVolume.around(faulty.setup.mag_position, 0.8)
        p_away = est_fault.p_tb[(faulty.time >= start) & (faulty.time < back + RECOVERY_S)]
        out.update(rms_clean=_rms(e0[keep]), rms_fault=_rms(e1[keep]), max_away=float(np.max(e1[away])),
                   max_after=float(np.max(e1[after])), max_after_clean=float(np.max(e0[after])),
                   volume_excess_m=float(np.max(np.abs(p_away - volume.center) - volume.half_size)))
    out["ratio"] = out["rms_fault"] / out["rms_clean"]
    if sc.faults.gap is not None:
        out.update(gap_bound(faulty, t, e0, e1, sc.faults.gap))
    return out


def gap_bound(rec, t: np.ndarray, e_clean: np.ndarray, e_fault: np.ndarray, gap) -> dict:
    """The gap row's extra figures: RMS inside the gap, outside it and its recovery, the oracles'
    RMS inside (:func:`fgtrack.evaluation.gap_oracle_error_mm`, offline and causal), and the
    whole-trial ratio that the offline oracle's bridge with the clean errors elsewhere would give."""
    start, length = gap
    inside = (t >= start) & (t < start + length)
    outside = (t < start) | (t >= start + length + RECOVERY_S)
    oracle = gap_oracle_error_mm(rec.reference, t, start, length)
    best = np.where(inside, oracle, e_clean)
    return {"rms_in_gap": _rms(e_fault[inside]), "rms_outside_gap": _rms(e_fault[outside]),
            "rms_outside_clean": _rms(e_clean[outside]), "rms_oracle_in_gap": _rms(oracle[inside]),
            "rms_hold_in_gap": _rms(gap_oracle_error_mm(rec.reference, t, start, length, causal=True)[inside]),
            "ratio_oracle": _rms(best) / _rms(e_clean)}


def table(rows: list[dict]) -> str:
    """Fault x estimator: mean RMS without and with the fault, mean and worst ratio (over seeds)."""
    head = (f"{'fault':<14}{'estimator':<10}{'seeds':>6}{'RMS clean':>11}{'RMS fault':>11}{'ratio':>7}"
            f"{'worst':>7}{'max away':>10}{'max after':>11}  finite")
    lines = [head, "-" * len(head)]
    keys = sorted({(r["fault"], r["estimator"]) for r in rows}, key=lambda k: (list(scenarios()).index(k[0]), k[1]))
    for fault, est in keys:
        rs = [r for r in rows if r["fault"] == fault and r["estimator"] == est]
        away = f"{max(r['max_away'] for r in rs):10.0f}" if "max_away" in rs[0] else f"{'':>10}"
        after = f"{max(r['max_after'] for r in rs):11.1f}" if "max_after" in rs[0] else f"{'':>11}"
        lines.append(
            f"{fault:<14}{est:<10}{len(rs):>6}{np.mean([r['rms_clean'] for r in rs]):11.1f}"
            f"{np.mean([r['rms_fault'] for r in rs]):11.1f}{np.mean([r['ratio'] for r in rs]):7.2f}"
            f"{max(r['ratio'] for r in rs):7.2f}{away}{after}  {all(r['finite'] for r in rs)}")
        if "rms_in_gap" in rs[0]:
            m = lambda k: np.mean([r[k] for r in rs])  # noqa: E731
            lines.append(f"{'':<24}in the gap {m('rms_in_gap'):.1f} mm (oracle bridge {m('rms_oracle_in_gap'):.1f} mm, "
                         f"held {m('rms_hold_in_gap'):.1f} mm, "
                         f"oracle ratio {m('ratio_oracle'):.2f}, worst {max(r['ratio_oracle'] for r in rs):.2f}); "
                         f"outside it and {RECOVERY_S:g} s after {m('rms_outside_gap'):.1f} mm "
                         f"(clean {m('rms_outside_clean'):.1f})")
        if "max_after" in rs[0]:
            lines.append(f"{'':<24}clean max after {max(r['max_after_clean'] for r in rs):.1f} mm; estimate at most "
                         f"{max(r['volume_excess_m'] for r in rs):.3f} m outside the measurement volume while away")
    lines.append(f"(position errors in mm after the first {SKIP_S:g} s; out_of_reach: RMS outside the excursion "
                 f"and its {RECOVERY_S:g} s recovery, 'max away' during them, 'max after' from then on)")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--duration", type=float, default=30.0, help="trial length in s (default 30)")
    parser.add_argument("--faults", nargs="+", choices=list(scenarios()), default=list(scenarios()))
    parser.add_argument("--estimators", nargs="+", choices=ESTIMATORS, default=list(ESTIMATORS))
    parser.add_argument("--json", metavar="FILE", help="also write every case as JSON")
    args = parser.parse_args(argv)
    scs = scenarios(args.duration)
    rows = []
    for fault in args.faults:
        for est in args.estimators:
            for seed in args.seeds:
                row = run_case(scs[fault], est, seed)
                rows.append(row)
                log(f"  {fault} {est} seed {seed}: {row['rms_clean']:.1f} -> {row['rms_fault']:.1f} mm "
                    f"({row['seconds']:.0f} s)")
    print(table(rows))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
