"""Benchmark of the causal EKF on realistic simulated trials (the paper's protocol).

Conditions 1-3 (static trunk / reaching hand, turning trunk / still hand, pick
and place), five seeds each, 70 s trials, 4 magnetometers, the first 10 s
skipped. Per condition: mean +- std over the trials of the position RMS [mm],
relative orientation RMS [deg] and global orientation RMS [deg], beside the
same figures with magnetometer 0 alone (the paper's single-magnetometer case),
and the mean NEES of p_tb (with the 95 % interval of a consistent filter's, given how correlated in
time the errors are) and of q_gb (3 each for a consistent filter). Speed as a ratio to
real time on a 70 s trial and on a 10-minute recording (best of a few runs,
one process: the timings of a 2-core machine running one job), with the CPU
time of the same runs and the load average (other jobs inflate the wall time).

The filter runs with its documented defaults on the recording's own /setup
(with its measurement errors) -- nothing from the simulator's truth but the
reference it is scored against.

Targets (issue #3): mean position RMS <= 20 mm in every condition, relative
orientation <= 3 deg, global <= 5 deg; >= 100 x real time.

With ``--baseline DIR`` (a checkout of another commit with its own
``.venv``, e.g. ``git worktree add DIR <commit>`` and a venv there) it times
instead the whole ``fgtrack filter`` process -- start-up, imports, reading,
filtering and writing -- of this checkout and of the baseline, alternately
(A/B/A/B after one untimed warm-up run of each, which also fills the compile
cache), on the same 10-minute 4-magnetometer recording, and prints every wall
time, the medians and their ratio.

With ``--disturbance`` it also scores the position RMS over a 10 s local
disturbance of one magnetometer of four (``fgtrack simulate --disturbance``,
30 s trials) against the same window of the clean trial, and how much of it
that magnetometer was kept out (issue #13: within 1.5 x).

Usage: ``python experiments/benchmark_ekf.py [--trials 5] [--duration 70]
[--conditions 1 2 3] [--long-minutes 10] [--no-single] [--repeats 3] [--speed-only]
[--disturbance] [--baseline DIR [--recording FILE]]``;
``--trials 1 --duration 15 --long-minutes 0`` is a quick smoke run.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from common import rms

SKIP_S = 10.0
TARGETS = {"pos_mm": 20.0, "rel_deg": 3.0, "glob_deg": 5.0}
#: Issue #13's band for the mean NEES of p_tb and q_gb (3 dof) per condition.
NEES_BAND = (2.5, 3.5)


def scores(est, rec, skip: float) -> dict:
    """Position RMS [mm], relative / global orientation RMS [deg], mean NEES of p_tb and of q_gb after ``skip`` s.

    The q_gb error is the filter's error angle (right perturbation: ``R_true = R_est Exp(θ)``, frame b),
    its NEES from the variances of ``extra["cov_diag"]`` (the estimate keeps the diagonal only).
    """
    from scipy.spatial.transform import Rotation

    from fgtrack.ekf import TH_GB
    from fgtrack.rotations import quat_angle, quat_to_rot

    from fgtrack.evaluation import effective_samples, whitened_errors

    ref = rec.reference
    m = rec.time >= skip
    d = (est.p_tb - ref.p_tb)[m]
    z = whitened_errors(d, est.cov_p_tb[m])
    z = z[np.all(np.isfinite(z), axis=1)]
    nees = np.sum(z * z, axis=1)
    R_err = np.swapaxes(quat_to_rot(est.q_gb[m]), -1, -2) @ quat_to_rot(ref.q_gb[m])
    th = Rotation.from_matrix(R_err).as_rotvec()
    nees_gb = np.sum(th**2 / est.extra["cov_diag"][m][:, TH_GB], axis=1)
    return dict(
        pos_mm=1e3 * rms(np.linalg.norm(d, axis=1)),
        rel_deg=float(np.rad2deg(rms(quat_angle(est.q_bt, ref.q_bt)[m]))),
        glob_deg=float(np.rad2deg(rms(quat_angle(est.q_gb, ref.q_gb)[m]))),
        nees=float(np.mean(nees)),
        nees_samples=effective_samples(z),
        nees_gb=float(np.mean(nees_gb)),
    )


def nees_interval(trials: list) -> tuple:
    """95 % interval of the mean over trials of each trial's mean NEES (3 dof) for a consistent filter.

    A trial's mean is worth ``K'`` independent samples (:func:`fgtrack.evaluation.effective_samples`: its
    errors are correlated in time), variance ``2 * 9 / (3 K')``; the mean of the trials' means is taken
    as a scaled chi-square with the dof of that variance's sum.
    """
    from scipy.stats import chi2

    var = sum(18.0 / (3.0 * t["nees_samples"]) for t in trials) / len(trials) ** 2
    dof = 18.0 / var
    lo, hi = 3.0 * chi2.ppf([0.025, 0.975], dof) / dof
    return float(lo), float(hi)


def run_trials(conditions, trials: int, duration: float, single: bool) -> dict:
    """Score every (condition, seed) with 4 magnetometers and, if asked, with magnetometer 0 alone."""
    from fgtrack.ekf import EkfOptions, run_ekf
    from fgtrack.simulation import SimulationOptions, simulate

    skip = min(SKIP_S, 0.5 * duration)
    out = {}
    for c in conditions:
        for seed in range(trials):
            rec = simulate(SimulationOptions(condition=c, seed=seed, duration=duration, n_mag=4))
            t0 = time.perf_counter()
            four = scores(run_ekf(rec), rec, skip)
            four["seconds"] = time.perf_counter() - t0
            out.setdefault((c, "four"), []).append(four)
            line = f"  condition {c} seed {seed}: {four['pos_mm']:6.1f} mm {four['rel_deg']:5.2f} deg " \
                   f"{four['glob_deg']:5.2f} deg NEES {four['nees']:6.1f} q_gb {four['nees_gb']:5.1f} ({four['seconds']:.2f} s)"
            if single:
                one = scores(run_ekf(rec, EkfOptions(magnetometers=(0,))), rec, skip)
                out.setdefault((c, "one"), []).append(one)
                line += f" | one magnetometer {one['pos_mm']:6.1f} mm {one['rel_deg']:6.2f} deg {one['glob_deg']:6.2f} deg"
            print(line, flush=True)
    return out


def disturbance_windows(seeds, conditions, duration: float = 30.0) -> list[float]:
    """Position RMS [mm] over a local disturbance of magnetometer 1 (10 s from a third of the trial, ramps
    included) against the same window of the same trial without it; prints one line per trial, returns the ratios."""
    from fgtrack.ekf import MAG_ACCEPTED, run_ekf
    from fgtrack.simulation import SimulationOptions, simulate
    from fgtrack.simulation.faults import FaultOptions

    index, start, length = 1, duration / 3, 10.0
    ratios = []
    for c in conditions:
        for seed in seeds:
            opts = SimulationOptions(condition=c, seed=seed, duration=duration, n_mag=4)
            clean = simulate(opts)
            faulty = simulate(SimulationOptions(condition=c, seed=seed, duration=duration, n_mag=4,
                                                faults=FaultOptions(disturbance=(index, start, length))))
            w = (clean.time >= start) & (clean.time < start + length)
            rms = []
            for rec in (clean, faulty):
                est = run_ekf(rec)
                rms.append(1e3 * rms(np.linalg.norm(est.p_tb - rec.reference.p_tb, axis=1)[w]))
            excluded = np.mean(est.extra["mag_status"][w, index] != MAG_ACCEPTED)
            back = np.mean(est.extra["mag_status"][faulty.time >= start + length + 1.0, index] == MAG_ACCEPTED)
            ratios.append(rms[1] / rms[0])
            print(f"  disturbance, condition {c} seed {seed}: {rms[0]:5.1f} -> {rms[1]:5.1f} mm over the window "
                  f"(ratio {ratios[-1]:.2f}); magnetometer {index} not used {100 * excluded:.0f} % of it, "
                  f"used {100 * back:.0f} % from 1 s after", flush=True)
    print(f"disturbance: worst ratio {max(ratios):.2f} (issue #13: <= 1.5)")
    return ratios


def _pm(values) -> str:
    return f"{np.mean(values):6.1f} +- {np.std(values):5.1f}"


def print_table(results: dict, conditions, single: bool) -> bool:
    """The per-condition summary; returns whether every 4-magnetometer target is met."""
    print()
    head = (f"{'condition':>9} | {'position [mm]':>15} {'relative [deg]':>15} {'global [deg]':>15} "
            f"{'NEES [95 % interval]':>20} {'q_gb':>6}")
    if single:
        head += f" || one magnetometer: {'position':>15} {'relative':>15} {'global':>15}"
    print(head)
    ok = True
    for c in conditions:
        four = results[(c, "four")]
        vals = {k: [t[k] for t in four] for k in ("pos_mm", "rel_deg", "glob_deg", "nees", "nees_gb")}
        met = all(np.mean(vals[k]) <= TARGETS[k] for k in TARGETS)
        ok &= met
        lo, hi = nees_interval(four)
        row = (f"{c:>9} | {_pm(vals['pos_mm']):>15} {_pm(vals['rel_deg']):>15} {_pm(vals['glob_deg']):>15} "
               f"{np.mean(vals['nees']):7.2f} [{lo:.2f}, {hi:.2f}] {np.mean(vals['nees_gb']):6.1f}")
        if single:
            one = results[(c, "one")]
            row += " || " + " " * 19 + " ".join(f"{_pm([t[k] for t in one]):>15}" for k in ("pos_mm", "rel_deg", "glob_deg"))
        print(row + ("" if met else "   <- misses a target"))
    n = len(results[(conditions[0], "four")])
    print(f"NEES: mean over the trials of each trial's mean over its samples (3 dof; consistent: 3, the issue's "
          f"band [{NEES_BAND[0]:g}, {NEES_BAND[1]:g}]; the interval: where a consistent filter's mean falls with 95 % "
          f"probability, given how correlated in time each trial's errors are); worst trial position {max(t['pos_mm'] for c in conditions for t in results[(c, 'four')]):.1f} mm "
          f"({n} trials per condition)")
    print(f"targets: position <= {TARGETS['pos_mm']:g} mm, relative <= {TARGETS['rel_deg']:g} deg, "
          f"global <= {TARGETS['glob_deg']:g} deg (means over trials): {'met' if ok else 'NOT met'}")
    return ok


def speed(duration: float, repeats: int = 3) -> tuple[float, float, float]:
    """Best wall time [s] of the EKF on one realistic recording of ``duration`` s, its ratio to real
    time, and the best CPU time of this process over the same runs [s].

    The CPU time is printed beside the wall time because on a shared machine the wall time also
    counts the time other jobs held the core (the EKF itself is single-threaded Python).
    """
    from fgtrack.ekf import run_ekf
    from fgtrack.simulation import SimulationOptions, simulate

    rec = simulate(SimulationOptions(condition=3, seed=100, duration=duration, n_mag=4))
    best = best_cpu = np.inf
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        run_ekf(rec)
        best = min(best, time.perf_counter() - t0)
        best_cpu = min(best_cpu, time.process_time() - c0)
    return best, duration / best, best_cpu


def _filter_seconds(fgtrack: Path, recording: Path, out: Path) -> float:
    """Wall time [s] of one whole ``fgtrack filter`` process."""
    t0 = time.perf_counter()
    subprocess.run([str(fgtrack), "filter", str(recording), "-o", str(out)], check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def compare_processes(baseline: Path, recording: Path | None, repeats: int) -> float:
    """A/B wall times of ``fgtrack filter`` of this checkout and of ``baseline``; returns baseline / this."""
    here = Path(__file__).resolve().parents[1]
    exe = {"this": here / ".venv" / "bin" / "fgtrack", "baseline": Path(baseline).resolve() / ".venv" / "bin" / "fgtrack"}
    for name, path in exe.items():
        if not path.exists():
            raise SystemExit(f"--baseline: {path} not found (each checkout needs its own .venv)")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if recording is None:
            from fgtrack.recording import write_recording
            from fgtrack.simulation import SimulationOptions, simulate

            recording = tmp / "c3_600.h5"
            write_recording(recording, simulate(SimulationOptions(condition=3, seed=0, duration=600.0, n_mag=4)))
        times = {name: [] for name in exe}
        for name, path in exe.items():                 # warm-up: compile caches, file cache
            _filter_seconds(path, recording, tmp / f"{name}.h5")
        for i in range(repeats):
            for name, path in exe.items():
                t = _filter_seconds(path, recording, tmp / f"{name}.h5")
                times[name].append(t)
                print(f"  run {i + 1} {name:>8}: {t:6.2f} s", flush=True)
    med = {name: float(np.median(v)) for name, v in times.items()}
    ratio = med["baseline"] / med["this"]
    print(f"whole `fgtrack filter` process on {recording.name}: this checkout {med['this']:.2f} s, "
          f"baseline {med['baseline']:.2f} s (medians of {repeats}): {ratio:.1f} x faster; "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    return ratio


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--trials", type=int, default=5, help="seeds per condition (default 5)")
    parser.add_argument("--duration", type=float, default=70.0, help="trial length in s (default 70)")
    parser.add_argument("--conditions", type=int, nargs="+", default=[1, 2, 3], choices=[1, 2, 3])
    parser.add_argument("--long-minutes", type=float, default=10.0,
                        help="length of the long recording timed for speed (0: skip; default 10)")
    parser.add_argument("--no-single", action="store_true", help="skip the single-magnetometer runs")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs of the short trial, best kept (default 3)")
    parser.add_argument("--speed-only", action="store_true", help="only the speed figures (no accuracy table)")
    parser.add_argument("--disturbance", action="store_true",
                        help="also: the error over a 10 s local disturbance of one magnetometer vs the clean trial's "
                             "(30 s trials, the same seeds and conditions)")
    parser.add_argument("--baseline", type=Path, metavar="DIR",
                        help="time the whole `fgtrack filter` process against the checkout DIR (with DIR/.venv)")
    parser.add_argument("--recording", type=Path, metavar="FILE",
                        help="with --baseline: the recording to filter (default: a simulated 10-minute one)")
    args = parser.parse_args(argv)
    if args.baseline is not None:
        compare_processes(args.baseline, args.recording, max(args.repeats, 1))
        return 0

    print(f"EKF benchmark: {args.trials} trials x conditions {args.conditions}, {args.duration:g} s, "
          f"4 magnetometers, first {min(SKIP_S, 0.5 * args.duration):g} s skipped")
    if not args.speed_only:
        results = run_trials(args.conditions, args.trials, args.duration, not args.no_single)
        print_table(results, args.conditions, not args.no_single)
    if args.disturbance:
        print()
        disturbance_windows(range(args.trials), args.conditions)

    print()
    t, ratio, cpu = speed(args.duration, repeats=args.repeats)
    print(f"speed: {args.duration:g} s trial in {t:.2f} s = {ratio:.0f} x real time (target >= 100 x); "
          f"CPU {cpu:.2f} s = {args.duration / cpu:.0f} x; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    if args.long_minutes > 0:
        t, ratio, cpu = speed(60.0 * args.long_minutes, repeats=1)
        print(f"speed: {args.long_minutes:g}-minute recording in {t:.1f} s = {ratio:.0f} x real time; "
              f"CPU {cpu:.1f} s = {60.0 * args.long_minutes / cpu:.0f} x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
