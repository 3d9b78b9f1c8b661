"""The EKF against what the data up to each sample allow: the batch smoother of exactly those data.

A causal estimate of sample k may use the data up to k only. The batch smoother of
exactly those data (everything from the recording's start to sample k, solved as a
whole, nothing marginalised) gives at k the maximum a posteriori estimate of the
same measurement models, with every earlier sample relinearised. Its initial guess is
the EKF's estimate of the same samples (nothing from after k). It is a yardstick, not a
bound: where the data so far say little (a far magnet, one magnetometer) a MAP
estimate of all the calibration from them can be worse than the filter, and from a
wrong guess it can stop in a wrong minimum. It costs one batch solve per sample, so it
is taken at sample times ``--every`` seconds apart from ``--skip`` seconds on; the EKF
is scored at the same samples.

Per trial it prints the position error RMS [mm] at those samples of the EKF and of the
yardstick, their ratio, and over every sample from ``--skip`` on that of the EKF and of
the batch smoother of the whole recording (the figures of the other tables). Where the
yardstick converges, a ratio near 1 says the EKF gives about what the data so far allow,
and an EKF above a bound that the yardstick also misses cannot meet it with these models.

Usage: ``python experiments/causal_yardstick.py [FILE ...] [--conditions 1 2 3] [--seeds 0 1]
[--duration 70] [--every 1] [--skip 10]``. FILEs are recordings with a reference (e.g. those
``experiments/independent_check.py --out DIR`` writes); without FILEs, fgtrack's simulator
gives each condition and seed (4 magnetometers).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

import numpy as np


def yardstick(rec, every: float, skip: float, initial=None) -> dict:
    """Position errors [mm] of the EKF and of the causal batch smoother at samples ``every`` s apart.

    Parameters
    ----------
    rec : fgtrack.types.Recording
        With a reference holding p_tb.
    every, skip : float, s
        The yardstick's samples: the first at or after ``skip`` seconds, then ``every`` seconds apart
        (the recording's last sample included).
    initial : fgtrack.types.Estimate, optional
        The EKF estimate (default: run here with its default options); also the smoother's initial guess.

    Returns
    -------
    dict
        ``time`` (J,) s from the start; ``ekf``, ``causal`` and ``smoother`` (the batch smoother of the
        whole recording) (J,) mm at those samples, NaN where the reference is missing; ``ekf_rms`` and
        ``causal_rms`` over them; ``ekf_all`` and ``smoother_all``: RMS over every sample from ``skip`` on
        (``common.score``, as the other tables); ``n`` the samples scored.
    """
    from common import score
    from fgtrack.ekf import run_ekf
    from fgtrack.evaluation import interpolate_linear
    from fgtrack.smoother import SmootherOptions, run_smoother
    from fgtrack.smoother.initial import from_estimate
    from fgtrack.smoother.run import slice_recording

    if rec.reference is None or rec.reference.p_tb is None:
        raise ValueError("the recording has no reference of the hand's position (/reference/p_tb)")
    ekf = initial if initial is not None else run_ekf(rec)
    t = rec.time - rec.time[0]
    if t[-1] < skip:
        raise ValueError(f"the recording lasts {t[-1]:.1f} s, not beyond --skip {skip:g} s")
    ref = rec.reference
    p_ref = interpolate_linear(ref.time, ref.p_tb, rec.time)
    if ref.valid is not None:
        # A sample counts where the reference sample at or after it is valid.
        after = np.clip(np.searchsorted(ref.time, rec.time), 0, len(ref.time) - 1)
        p_ref[~np.asarray(ref.valid, dtype=bool)[after]] = np.nan
    ks = np.unique(np.r_[np.searchsorted(t, np.arange(skip, t[-1], every)), rec.n - 1])
    e_ekf, e_causal = np.full(ks.size, np.nan), np.full(ks.size, np.nan)
    for j, k in enumerate(ks.tolist()):
        if not np.all(np.isfinite(p_ref[k])):
            continue
        # The smoother of the samples 0..k alone (it measures the magnetometer noise from them too), started
        # from the EKF's estimate of those samples: from_estimate fills samples without a fix from the
        # nearest fix, which must not come after k.
        guess = from_estimate(_samples_up_to(ekf, k + 1), k + 1)
        est = run_smoother(slice_recording(rec, 0, k + 1), SmootherOptions(), initial=guess)
        e_causal[j] = 1e3 * np.linalg.norm(est.p_tb[k] - p_ref[k])
        e_ekf[j] = 1e3 * np.linalg.norm(ekf.p_tb[k] - p_ref[k])
    ok = np.isfinite(e_ekf) & np.isfinite(e_causal)
    if not np.any(ok):
        raise ValueError("no yardstick sample has a reference position")
    rms = lambda e: float(np.sqrt(np.mean(e[ok] ** 2)))
    smoother = run_smoother(rec, SmootherOptions(), initial=ekf)
    e_smoother = 1e3 * np.linalg.norm(smoother.p_tb[ks] - p_ref[ks], axis=1)
    return dict(time=t[ks], ekf=e_ekf, causal=e_causal, smoother=e_smoother, ekf_rms=rms(e_ekf),
                causal_rms=rms(e_causal), ekf_all=score(rec, ekf, skip)["pos_mm"],
                smoother_all=score(rec, smoother, skip)["pos_mm"], n=int(np.count_nonzero(ok)))


def _samples_up_to(estimate, n: int):
    """The estimate of the first n samples: every per-sample array (its extras too) cut to n rows."""
    N = len(estimate.time)
    cut = lambda v: v[:n] if isinstance(v, np.ndarray) and v.ndim >= 1 and v.shape[0] == N else v
    fields = {f.name: cut(getattr(estimate, f.name)) for f in dataclasses.fields(estimate)}
    fields["extra"] = {k: cut(v) for k, v in (estimate.extra or {}).items()}
    return dataclasses.replace(estimate, **fields)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("files", nargs="*", help="recordings with a reference (default: simulate --conditions x --seeds)")
    ap.add_argument("--conditions", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--duration", type=float, default=70.0)
    ap.add_argument("--every", type=float, default=1.0, help="seconds between the yardstick's samples")
    ap.add_argument("--skip", type=float, default=10.0, help="seconds left out at the start (the paper's 10)")
    args = ap.parse_args(argv)
    if args.every <= 0:
        ap.error(f"--every {args.every:g}: expected a positive number of seconds")
    from fgtrack.recording import read_recording

    trials = [(os.path.basename(f), lambda f=f: read_recording(f)) for f in args.files]
    if not args.files:
        from fgtrack.simulation import SimulationOptions, simulate

        trials = [(f"c{c} s{s}", lambda c=c, s=s: simulate(SimulationOptions(condition=c, seed=s,
                                                                             duration=args.duration)))
                  for c in args.conditions for s in args.seeds]
    print(f"position error RMS [mm]; at the yardstick's samples ({args.every:g} s apart from {args.skip:g} s on) "
          f"and over all samples from {args.skip:g} s on")
    print("| trial | samples | EKF | causal batch | EKF / causal | EKF, all samples | batch smoother, all samples |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name, load in trials:
        try:
            r = yardstick(load(), args.every, args.skip)
        except ValueError as exc:
            print(f"{name}: {exc}", file=sys.stderr)
            return 2
        print(f"| {name} | {r['n']} | {r['ekf_rms']:.1f} | {r['causal_rms']:.1f} | "
              f"{r['ekf_rms'] / r['causal_rms']:.2f} | {r['ekf_all']:.1f} | {r['smoother_all']:.1f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
