"""Benchmark of the factor-graph smoother against the EKF on realistic simulated trials.

The EKF's trials (paper protocol): conditions 1-3 x seeds, 70 s, 4 magnetometers,
the first 10 s skipped. Per trial and calibration mode: position RMS [mm],
relative and global orientation RMS [deg], the calibration estimates against
the simulator's truth (moment scale, magnet offset), the smoother's wall and CPU time and the trial's peak RSS.
Each trial runs in its own process (GTSAM graphs with Python factors cannot be
pickled, and ``ru_maxrss`` is then the trial's own peak), one at a time so the
timings are those of a 2-core machine running one job. ``--long-minutes``
adds one long recording smoothed in windows.

Targets (issue #4): position <= 5 mm in every condition and <= 0.5 x the
EKF's; relative and global orientation <= 1.5 deg; moment scale within 1 %,
magnet offset within 1 mm where observable (hand rotating relative to the
trunk: conditions 1 and 3); 70 s in <= 45 s with <= 2 GB; 10 min in <= 10 x that.

Keyframe spacing (``--keyframe-spacing 1 2 3``): each trial is run with every
spacing in turn (same recording, same EKF start), and the summary adds, per
spacing, the smoother's wall time and position RMS relative to spacing 1.

Against a baseline (``--baseline DIR``: a checkout of an earlier commit with
its own ``.venv``, e.g. ``git worktree add DIR <commit>``): every trial is
smoothed by both, one process each, alternating which goes first, and the
script prints each trial's wall and CPU time of both and their ratio, then per
condition the mean position RMS of both (and the change) and the time ratio
(sum over trials of baseline / this).

Usage: ``python experiments/benchmark_smoother.py [--seeds 0 1 2 3 4]
[--conditions 1 2 3] [--calibrate none geometry full] [--keyframe-spacing 1 2 3] [--long-minutes 10]
[--baseline DIR]``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from common import rms, score

SKIP_S = 10.0


def scores(est, rec) -> dict:
    """Position RMS [mm], relative / global orientation RMS [deg] after the first 10 s (``fgtrack evaluate``'s)."""
    return {k: v for k, v in score(rec, est, SKIP_S).items() if k in ("pos_mm", "rel_deg", "glob_deg")}


def one_trial(condition: int, seed: int, calibrate: str, duration: float, spacing: int = 1) -> dict:
    """Simulate, run the EKF and the smoother; everything measured in this process."""
    import resource

    from fgtrack.ekf import run_ekf
    from fgtrack.simulation import SimulationOptions, simulate
    from fgtrack.smoother import SmootherOptions, run_smoother

    rec = simulate(SimulationOptions(condition=condition, seed=seed, duration=duration, n_mag=4))
    t0 = time.perf_counter()
    ekf = run_ekf(rec)
    t_ekf = time.perf_counter() - t0
    t0, c0 = time.perf_counter(), time.process_time()
    est = run_smoother(rec, SmootherOptions(calibrate=calibrate, keyframe_spacing=spacing), initial=ekf)
    t_smooth, c_smooth = time.perf_counter() - t0, time.process_time() - c0
    truth, setup = rec.reference.setup, rec.setup
    true_scale = np.linalg.norm(truth.magnet_moment) / np.linalg.norm(setup.magnet_moment)
    out = dict(condition=condition, seed=seed, calibrate=calibrate, duration=duration, spacing=spacing,
               ekf=scores(ekf, rec), smoother=scores(est, rec),
               ekf_s=t_ekf, smoother_s=t_smooth, smoother_cpu_s=c_smooth, total_s=t_ekf + t_smooth,
               peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
               cpu_s=resource.getrusage(resource.RUSAGE_SELF).ru_utime + resource.getrusage(resource.RUSAGE_SELF).ru_stime,
               qr_steps=est.attrs["qr_steps"],
               iterations=est.attrs["iterations"], windows=est.attrs["windows"],
               final_cost=est.attrs["final_cost"])
    if calibrate != "none":
        out.update(
            scale_err_pct=100 * (float(est.extra["calibration/moment_scale"]) - true_scale),
            scale_setup_err_pct=100 * (1.0 - true_scale),
            magnet_err_mm=1e3 * float(np.linalg.norm(est.extra["calibration/magnet_position"]
                                                     - truth.magnet_position)),
            magnet_setup_err_mm=1e3 * float(np.linalg.norm(setup.magnet_position - truth.magnet_position)),
            magpos_err_mm=1e3 * float(np.mean(np.linalg.norm(est.extra["calibration/mag_position"]
                                                             - truth.mag_position, axis=1))),
        )
    return out


def run_child(condition, seed, calibrate, duration, spacing=1, checkout: str | None = None) -> dict:
    """One trial in its own process: this script, or the same script of the checkout ``checkout`` (its .venv)."""
    args = ["--child", str(condition), str(seed), calibrate, str(duration), str(spacing)]
    if checkout is None:
        cmd, cwd = [sys.executable, __file__] + args, None
    else:
        root = Path(checkout)
        cmd, cwd = [str(root / ".venv" / "bin" / "python"), str(root / "experiments" / "benchmark_smoother.py")] + args, root
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=cwd)
    if res.returncode:
        raise RuntimeError(f"trial {condition}/{seed}/{calibrate} failed:\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def _fmt_row(r: dict) -> str:
    s, e = r["smoother"], r["ekf"]
    cal = ""
    if "scale_err_pct" in r:
        cal = (f" {r['scale_err_pct']:+6.2f} ({r['scale_setup_err_pct']:+6.2f}) "
               f"{r['magnet_err_mm']:5.2f} ({r['magnet_setup_err_mm']:5.2f}) {r['magpos_err_mm']:5.2f}")
    return (f"{r['condition']:>4} {r['seed']:>4} {r['calibrate']:>8} {r.get('spacing', 1):>3} | {e['pos_mm']:7.2f} {e['rel_deg']:6.2f} "
            f"{e['glob_deg']:6.2f} | {s['pos_mm']:7.2f} {s['rel_deg']:6.2f} {s['glob_deg']:6.2f} | "
            f"{r['iterations']:3d} {r['smoother_s']:6.1f} {r.get('smoother_cpu_s', r['cpu_s']):6.1f} {r['qr_steps']:2d} {r['peak_rss_mb']:6.0f}{cal}")


HEADER = ("cond seed  calib.  kf |  EKF mm    rel   glob |  FG mm     rel   glob | it wall s  cpu s qr   MB"
          "  scale% (setup)  magnet mm (setup) magpos mm")


def summary(rows: list[dict]) -> list[str]:
    lines = ["", "summary (RMS over trials of each condition; targets: FG <= 5 mm and <= 0.5 x EKF, "
             "<= 1.5 deg; mean s: smoother wall time)",
             "cond  calib.  kf   EKF mm   FG mm  ratio  rel deg  glob deg  worst FG mm  mean s  max MB"]
    spacings = sorted({r.get("spacing", 1) for r in rows})
    for cal in sorted({r["calibrate"] for r in rows}, key=["none", "geometry", "full"].index):
        for c in sorted({r["condition"] for r in rows}):
            for kf in spacings:
                sel = [r for r in rows if r["condition"] == c and r["calibrate"] == cal and r["windows"] == 1
                       and r.get("spacing", 1) == kf]
                if not sel:
                    continue
                e = rms([r["ekf"]["pos_mm"] for r in sel])
                s = rms([r["smoother"]["pos_mm"] for r in sel])
                lines.append(f"{c:>4} {cal:>8} {kf:>3} {e:8.2f} {s:7.2f} {s / e:6.2f} "
                             f"{rms([r['smoother']['rel_deg'] for r in sel]):8.2f} "
                             f"{rms([r['smoother']['glob_deg'] for r in sel]):9.2f} "
                             f"{max(r['smoother']['pos_mm'] for r in sel):12.2f} "
                             f"{np.mean([r['smoother_s'] for r in sel]):7.1f} "
                             f"{max(r['peak_rss_mb'] for r in sel):7.0f}")
    if len(spacings) > 1 and 1 in spacings:
        lines += ["", "keyframe spacing vs 1 (same trials; ratios per trial, then mean and range over trials)",
                  "  kf  calib.  trials  wall time ratio     CPU time ratio      peak MB ratio       "
                  "position RMS ratio   position RMS mm (kf / 1)"]
        base = {(r["condition"], r["seed"], r["calibrate"]): r for r in rows
                if r.get("spacing", 1) == 1 and r["windows"] == 1}
        for cal in sorted({r["calibrate"] for r in rows}, key=["none", "geometry", "full"].index):
            for kf in spacings:
                if kf == 1:
                    continue
                pairs = [(r, base[(r["condition"], r["seed"], cal)]) for r in rows
                         if r.get("spacing", 1) == kf and r["calibrate"] == cal and r["windows"] == 1
                         and (r["condition"], r["seed"], cal) in base]
                if not pairs:
                    continue
                ratio = lambda f: np.array([f(a) / f(b) for a, b in pairs])
                rng = lambda x: f"{x.mean():5.2f} ({x.min():4.2f}-{x.max():4.2f})"
                lines.append(f"{kf:>4} {cal:>8} {len(pairs):7d}  {rng(ratio(lambda r: r['smoother_s'])):>18}  "
                             f"{rng(ratio(lambda r: r['smoother_cpu_s'])):>18}  "
                             f"{rng(ratio(lambda r: r['peak_rss_mb'])):>18}  "
                             f"{rng(ratio(lambda r: r['smoother']['pos_mm'])):>18}   "
                             f"{rms([a['smoother']['pos_mm'] for a, _ in pairs]):6.2f} / "
                             f"{rms([b['smoother']['pos_mm'] for _, b in pairs]):6.2f}")
    return lines


def compare(args) -> None:
    """Each trial by the baseline checkout (A) and by this code (B), alternating which runs first."""
    print(f"A: baseline {args.baseline}   B: this code ({Path(__file__).resolve().parents[1]})")
    print("cond seed  calib. | A mm    B mm   | A wall  B wall  ratio | A cpu   B cpu   ratio | A it B it")
    pairs = []
    for cal in args.calibrate:
        for c in args.conditions:
            for s in args.seeds:
                kf = args.keyframe_spacing[0]
                order = ("A", "B") if len(pairs) % 2 == 0 else ("B", "A")
                run = {w: None for w in order}
                for w in order:
                    run[w] = run_child(c, s, cal, args.duration, kf, args.baseline if w == "A" else None)
                a, b = run["A"], run["B"]
                pairs.append((a, b))
                print(f"{c:>4} {s:>4} {cal:>7} | {a['smoother']['pos_mm']:6.2f} {b['smoother']['pos_mm']:6.2f} | "
                      f"{a['smoother_s']:6.1f} {b['smoother_s']:6.1f} {a['smoother_s'] / b['smoother_s']:6.2f} | "
                      f"{a['smoother_cpu_s']:6.1f} {b['smoother_cpu_s']:6.1f} "
                      f"{a['smoother_cpu_s'] / b['smoother_cpu_s']:6.2f} | {a['iterations']:4d} {b['iterations']:4d}",
                      flush=True)
    print("\nsummary per condition (mean over trials; ratio: sum of A's smoother time / sum of B's)")
    print("cond  calib. trials | A mm    B mm   change | wall ratio (min-max)  | cpu ratio (min-max)")
    for cal in args.calibrate:
        for c in args.conditions:
            sel = [(a, b) for a, b in pairs if a["condition"] == c and a["calibrate"] == cal]
            if not sel:
                continue
            pa = np.mean([a["smoother"]["pos_mm"] for a, _ in sel])
            pb = np.mean([b["smoother"]["pos_mm"] for _, b in sel])
            ratio = lambda key: (sum(a[key] for a, _ in sel) / sum(b[key] for _, b in sel),  # noqa: E731
                                 [a[key] / b[key] for a, b in sel])
            (w, ws), (u, us) = ratio("smoother_s"), ratio("smoother_cpu_s")
            print(f"{c:>4} {cal:>7} {len(sel):6d} | {pa:6.2f} {pb:6.2f} {100 * (pb / pa - 1):+6.1f}% | "
                  f"{w:5.2f} ({min(ws):4.2f}-{max(ws):4.2f})    | {u:5.2f} ({min(us):4.2f}-{max(us):4.2f})")
    tot = lambda key, i: sum(p[i][key] for p in pairs)  # noqa: E731
    print(f"all trials: wall {tot('smoother_s', 0):.1f} s / {tot('smoother_s', 1):.1f} s = "
          f"{tot('smoother_s', 0) / tot('smoother_s', 1):.2f}x, CPU {tot('smoother_cpu_s', 0):.1f} s / "
          f"{tot('smoother_cpu_s', 1):.1f} s = {tot('smoother_cpu_s', 0) / tot('smoother_cpu_s', 1):.2f}x", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump([dict(A=a, B=b) for a, b in pairs], f, indent=1)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--conditions", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--calibrate", nargs="+", default=["full", "geometry", "none"])
    parser.add_argument("--duration", type=float, default=70.0)
    parser.add_argument("--keyframe-spacing", type=int, nargs="+", default=None,
                        help="run each trial with each of these keyframe spacings (samples per keyframe)")
    parser.add_argument("--long-minutes", type=float, default=10.0,
                        help="also smooth one recording this long in windows (0: skip)")
    parser.add_argument("--json", metavar="FILE", help="write all rows as JSON")
    parser.add_argument("--baseline", metavar="DIR",
                        help="checkout of a baseline commit with its own .venv: time both, trial by trial")
    parser.add_argument("--child", nargs=5, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.keyframe_spacing is None:
        from fgtrack.smoother.options import SmootherOptions  # the smoother's default spacing

        args.keyframe_spacing = [SmootherOptions.keyframe_spacing]
    if args.child:
        c, s, cal, d, kf = args.child
        print(json.dumps(one_trial(int(c), int(s), cal, float(d), int(kf))))
        return 0
    if args.baseline:
        compare(args)
        return 0
    rows = []
    print(HEADER, flush=True)
    for cal in args.calibrate:
        for c in args.conditions:
            for s in args.seeds:
                for kf in args.keyframe_spacing:
                    rows.append(run_child(c, s, cal, args.duration, kf))
                    print(_fmt_row(rows[-1]), flush=True)
    print("\n".join(summary(rows)), flush=True)
    if args.long_minutes > 0:
        r = run_child(3, 100, "full", 60.0 * args.long_minutes, args.keyframe_spacing[0])
        rows.append(r)
        short = [x["total_s"] for x in rows if x["windows"] == 1 and x["calibrate"] == "full"
                 and x.get("spacing", 1) == r["spacing"]]
        ref = max(short) if short else float("nan")
        print(f"\nlong recording: {args.long_minutes:g} min, condition 3, {r['windows']} windows, "
              f"{r['total_s']:.1f} s ({r['total_s'] / ref:.1f} x the slowest 70 s trial), "
              f"peak RSS {r['peak_rss_mb']:.0f} MB; EKF {r['ekf']['pos_mm']:.2f} mm, "
              f"smoother {r['smoother']['pos_mm']:.2f} mm, {r['smoother']['rel_deg']:.2f} deg, "
              f"{r['smoother']['glob_deg']:.2f} deg", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
