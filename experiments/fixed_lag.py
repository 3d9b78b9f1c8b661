"""Fixed-lag smoother against the batch smoother: position RMS per 10-s stretch and the time ratio.

Per trial (simulated, paper protocol, 4 magnetometers, full calibration by
default): the EKF (the initial guess of both), the batch smoother and the
fixed-lag smoother (``--lag``), each timed in the same process (CPU and wall
time of the smoother alone). Prints, per trial, the position RMS [mm] of each
10-s stretch for EKF, batch and fixed-lag, the worst ratio fixed-lag / batch
over the stretches, and the time ratio fixed-lag / batch.

Targets (issue 13 item 5): fixed-lag within 1.5x of the batch RMS over every
10-s stretch, in every condition, at no more than half the batch smoother's time.
Every stretch is scored, the first 10 s included; the summary also gives the
worst ratio from ``--skip`` seconds on (default 10: the paper's protocol leaves
out the first 10 s of each trial). Before anything is timed, both smoothers run
once on the trial's first seconds, so that loading compiled kernels is in
neither figure.

``--causal-batch [S]`` adds, over the first S seconds (default 10: the first
stretch; ``--causal-from`` for a later start), the batch smoother of only the data the fixed-lag smoother has for
each sample: each fixed-lag window's output given by the batch smoother of all
the data up to that window's end (at most the sample's time + lag), nothing
marginalised. It is what the data available with that lag allow, the
yardstick of a near-causal estimate (it costs a batch solve per window).

Usage: ``python experiments/fixed_lag.py [--conditions 1 2 3] [--seeds 0 1 2]
[--lag 2] [--lag-step S] [--lag-margin S] [--duration 70] [--skip 10] [--cache DIR]
[--causal-batch [S]] [--causal-from S]`` (``--cache``: keep each trial's batch result there and reuse it, for repeated runs of the fixed-lag side only).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

STRETCH_S = 10.0


def stretch_rms(time_s: np.ndarray, p: np.ndarray, ref: np.ndarray) -> list[float]:
    """Position error RMS [mm] over each 10-s stretch (the last one may be shorter)."""
    err = np.linalg.norm(p - ref, axis=1)
    idx = np.floor((time_s - time_s[0]) / STRETCH_S + 1e-9).astype(int)
    return [1e3 * float(np.sqrt(np.mean(err[idx == i] ** 2))) for i in range(int(idx[-1]) + 1)]


def _timed(fn):
    w0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w0, time.process_time() - c0


def one_trial(condition: int, seed: int, lag: float, duration: float, calibrate: str, cache: str | None,
              causal: float = 0.0, lag_step: float | None = None, lag_margin: float | None = None,
              causal_from: float = 0.0) -> dict:
    from fgtrack.ekf import run_ekf
    from fgtrack.simulation import SimulationOptions, simulate
    from fgtrack.smoother import SmootherOptions, run_smoother

    rec = simulate(SimulationOptions(condition=condition, seed=seed, duration=duration, n_mag=4))
    ekf = run_ekf(rec)
    ref = rec.reference.p_tb
    out = dict(condition=condition, seed=seed, lag=lag, ekf=stretch_rms(rec.time, ekf.p_tb, ref))
    lag_opts = SmootherOptions(calibrate=calibrate, lag=lag, lag_step=lag_step)
    if lag_margin is not None:
        lag_opts.lag_margin = lag_margin
    # Warm-up (compiled kernels loaded from their cache), outside both timings.
    from fgtrack.smoother.initial import from_estimate
    from fgtrack.smoother.run import slice_recording

    guess = from_estimate(ekf, rec.n)
    k_warm = int(np.searchsorted(rec.time - rec.time[0], 3 * lag))
    for opts in (SmootherOptions(calibrate=calibrate), lag_opts):
        run_smoother(slice_recording(rec, 0, k_warm), opts, initial=guess.slice(0, k_warm))
    path = None if cache is None else Path(cache) / f"batch_{condition}_{seed}_{duration:g}_{calibrate}.json"
    if path is not None and path.exists():
        out.update(json.loads(path.read_text()))
    else:
        est, wall, cpu = _timed(lambda: run_smoother(rec, SmootherOptions(calibrate=calibrate), initial=ekf))
        batch = dict(batch=stretch_rms(rec.time, est.p_tb, ref), batch_wall=wall, batch_cpu=cpu)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(batch))
        out.update(batch)
    if causal:
        # What the data the fixed-lag smoother has for each sample allow: each window's output given by the batch
        # smoother of all the data up to that window's end (the samples up to k + lag at most), no marginalisation.
        from fgtrack.smoother.fixed_lag import windows

        err = np.full(rec.n, np.nan)
        for k0, k1, out0, out1 in windows(rec, lag_opts):
            t_out = rec.time[out0] - rec.time[0]
            if t_out < causal_from:
                continue
            if t_out >= causal:
                break
            est = run_smoother(slice_recording(rec, 0, k1), SmootherOptions(calibrate=calibrate),
                               initial=guess.slice(0, k1))
            err[out0:out1] = np.linalg.norm(est.p_tb[out0:out1] - ref[out0:out1], axis=1)
        stretch = np.floor((rec.time - rec.time[0]) / STRETCH_S + 1e-9).astype(int)
        # Per stretch; NaN where the yardstick was not computed.
        out["causal_batch"] = [1e3 * float(np.sqrt(np.mean(err[stretch == i] ** 2)))
                               for i in range(int(stretch[-1]) + 1)]
    est, wall, cpu = _timed(lambda: run_smoother(rec, lag_opts, initial=ekf))
    out.update(fixed_lag=stretch_rms(rec.time, est.p_tb, ref), lag_wall=wall, lag_cpu=cpu,
               lag_iterations=est.attrs["iterations"], lag_windows=est.attrs["lag_windows"])
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--conditions", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--lag", type=float, default=2.0)
    parser.add_argument("--duration", type=float, default=70.0)
    parser.add_argument("--calibrate", default="full")
    parser.add_argument("--lag-step", type=float, help="SmootherOptions.lag_step (default: its default)")
    parser.add_argument("--lag-margin", type=float, help="SmootherOptions.lag_margin (default: its default)")
    parser.add_argument("--cache", metavar="DIR")
    parser.add_argument("--causal-batch", type=float, nargs="?", const=STRETCH_S, default=0.0, metavar="S",
                        help="also the batch smoother of the data up to each window's end, on that window's output, "
                             "over the first S seconds (default: the first stretch)")
    parser.add_argument("--causal-from", type=float, default=0.0, metavar="S",
                        help="... from S seconds on (the stretches it covers whole)")
    parser.add_argument("--skip", type=float, default=STRETCH_S,
                        help="the summary's second worst ratio leaves out the stretches before this (s)")
    parser.add_argument("--child", nargs=2, type=int, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        print(json.dumps(one_trial(*args.child, args.lag, args.duration, args.calibrate, args.cache,
                                   args.causal_batch, args.lag_step, args.lag_margin, args.causal_from)))
        return 0
    worst, worst_skip, cpu_b, cpu_l, wall_b, wall_l = [], [], 0.0, 0.0, 0.0, 0.0
    first = int(round(args.skip / STRETCH_S))
    fmt = lambda xs: " ".join(f"{x:6.2f}" for x in xs)  # noqa: E731
    print(f"lag {args.lag:g} s; position RMS [mm] per {STRETCH_S:g}-s stretch; ratio = fixed-lag / batch")
    for c in args.conditions:
        for s in args.seeds:
            cmd = [sys.executable, __file__, "--child", str(c), str(s), "--lag", str(args.lag),
                   "--duration", str(args.duration), "--calibrate", args.calibrate]
            if args.cache:
                cmd += ["--cache", args.cache]
            if args.causal_batch:
                cmd += ["--causal-batch", str(args.causal_batch), "--causal-from", str(args.causal_from)]
            for flag, v in (("--lag-step", args.lag_step), ("--lag-margin", args.lag_margin)):
                if v is not None:
                    cmd += [flag, str(v)]
            res = subprocess.run(cmd, capture_output=True, text=True)
            if res.returncode:
                print(f"condition {c} seed {s} failed:\n{res.stderr[-3000:]}", flush=True)
                continue
            r = json.loads(res.stdout.strip().splitlines()[-1])
            lag_rms, batch_rms = np.array(r["fixed_lag"]), np.array(r["batch"])
            ratio = lag_rms / batch_rms
            worst.append(float(ratio.max()))
            worst_skip.append(float(ratio[first:].max()) if ratio.size > first else 0.0)
            cpu_b, cpu_l = cpu_b + r["batch_cpu"], cpu_l + r["lag_cpu"]
            wall_b, wall_l = wall_b + r["batch_wall"], wall_l + r["lag_wall"]
            causal = ""
            if "causal_batch" in r:
                cb = np.array(r["causal_batch"])
                causal = (f"  batch of the data each fixed-lag window has\n            {fmt(cb)}\n"
                          f"  that / batch  {fmt(cb / batch_rms)}\n"
                          f"  fixed-lag / that {fmt(lag_rms / cb)}\n")
            print(f"condition {c} seed {s}: {r['lag_windows']} windows, {r['lag_iterations']} iterations\n"
                  f"  EKF       {fmt(r['ekf'])}\n  batch     {fmt(batch_rms)}\n  fixed-lag {fmt(lag_rms)}\n"
                  f"  ratio     {fmt(ratio)}   worst {ratio.max():.2f}\n" + causal +
                  f"  time fixed-lag / batch: CPU {r['lag_cpu']:.1f} / {r['batch_cpu']:.1f} s = "
                  f"{r['lag_cpu'] / r['batch_cpu']:.2f}, wall {r['lag_wall']:.1f} / {r['batch_wall']:.1f} s = "
                  f"{r['lag_wall'] / r['batch_wall']:.2f}", flush=True)
    if worst:
        print(f"\nall trials: worst stretch ratio {max(worst):.2f}, from {args.skip:g} s on {max(worst_skip):.2f} "
              f"(target <= 1.5); time fixed-lag / batch: CPU {cpu_l / cpu_b:.2f}, wall {wall_l / wall_b:.2f} "
              f"(target <= 0.5)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
